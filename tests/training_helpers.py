"""Shared by the training, export and distribution tests: a tiny synthetic run and its evaluation."""

import keras
import numpy as np
import tensorflow as tf

from rmd_tf.config_flags import override
from rmd_tf.data.manifest import read_manifest
from rmd_tf.evaluation.metrics import evaluate_image
from rmd_tf.image_io import read_rgb
from rmd_tf.losses import LossConfig
from rmd_tf.model.depth_net import HEAD_STDDEV, synchronize_batch_norm
from rmd_tf.model.fused_batch_norm import FusedBatchNormalization
from rmd_tf.synthetic import ground_truth_depth
from rmd_tf.train.config import TrainConfig
from rmd_tf.train.step import compute_loss
from rmd_tf.train.trainer import Trainer

HEIGHT, WIDTH = 96, 128


def tiny_config(manifest, model_dir, **changes) -> TrainConfig:
    settings = dict(
        manifests=[str(manifest)],
        model_dir=str(model_dir),
        height=HEIGHT,
        width=WIDTH,
        batch_size=2,
        max_steps=4,
        learning_rate=1e-3,
        encoder_weights="none",
        precision="float32",
        augment=False,
        summary_every_steps=2,
        image_summary_every_steps=4,
        checkpoint_every_steps=2,
        log_every_seconds=0.0,
        bn_recalibration_batches=2,
        # These tests check the trainer's logic, not the loss's compilation: XLA compiling the
        # loss costs 10-20 s per trainer on 2 cores and gains nothing at this size. The compiled
        # loss (rmd-train's default) is tested in test_train_step.py and by the demo test.
        loss_jit_compile=False,
        # The loss's two shared functions are traced once per test process, not once per trainer.
        shared_loss_parts=True,
    )
    settings.update(changes)
    return override(TrainConfig(), **settings)


def small_depthnet() -> keras.Model:
    """Relative depth at 1, 1/2, 1/4 and 1/8 resolution from conv + batch norm + ReLU blocks.

    A stand-in for the ResNet50 U-Net where a test checks the step, not the network (tracing
    ResNet50 costs 30-60 s on 2 cores), with its kinds of layer: fused batch norm, and depth heads
    in float32 (under mixed precision the outputs and the loss are float32) that start near zero.
    """
    images = keras.Input((None, None, 3))
    x, depths = images, []
    for level in range(4):
        x = keras.layers.Conv2D(8, 3, strides=1 if level == 0 else 2, padding="same", use_bias=False)(x)
        x = keras.layers.ReLU()(FusedBatchNormalization()(x))
        head = keras.initializers.RandomNormal(stddev=HEAD_STDDEV)
        depths.append(keras.layers.Conv2D(1, 3, padding="same", kernel_initializer=head, dtype="float32")(x))
    return keras.Model(images, depths)


def small_net_and_sgd(strategy: tf.distribute.Strategy, loss_scaled: bool = False):
    """`small_depthnet` (seed 1) and SGD(0.1) in `strategy`'s scope, batch norm synchronised when replicated.

    SGD: the update is linear in the gradient (Adam's first step is ±lr wherever a gradient is
    float noise, which would hide or fake a difference between strategies).
    """
    with strategy.scope():
        keras.utils.set_random_seed(1)
        model = small_depthnet()
        if strategy.num_replicas_in_sync > 1:
            synchronize_batch_norm(model)
        optimizer = keras.optimizers.SGD(0.1)
        if loss_scaled:
            optimizer = keras.optimizers.LossScaleOptimizer(optimizer)
    return model, optimizer


def manifest_batch(manifest_path) -> dict:
    """Every pair of a synthetic manifest as one batch (images stored at the training size)."""
    manifest = read_manifest(manifest_path)
    root = manifest.root
    batch = {
        "image1": np.stack([read_rgb(root / r.image1) for r in manifest.pairs]),
        "image2": np.stack([read_rgb(root / r.image2) for r in manifest.pairs]),
        "K1": np.stack([r.K1 for r in manifest.pairs]).astype(np.float32),
        "K2": np.stack([r.K2 for r in manifest.pairs]).astype(np.float32),
        "T_2_from_1": np.stack([r.T_2_from_1 for r in manifest.pairs]).astype(np.float32),
        "median_depth1": np.array([r.median_depth1 for r in manifest.pairs], np.float32),
        "median_depth2": np.array([r.median_depth2 for r in manifest.pairs], np.float32),
    }
    return {key: tf.constant(value) for key, value in batch.items()}


def evaluate(model: keras.Model, manifest_path, training: bool = False) -> dict:
    """Photometric loss (scale 1, inference mode) and median-scaled Abs Rel of view 1."""
    batch = manifest_batch(manifest_path)
    result = compute_loss(model, batch, LossConfig(), training=training)
    depth = result.outputs["depth1"].numpy()[..., 0]
    manifest = read_manifest(manifest_path)
    abs_rel = [
        evaluate_image(depth[i], ground_truth_depth(manifest_path, r.image1))["abs_rel"]
        for i, r in enumerate(manifest.pairs)
    ]
    return {"photometric": float(np.mean(result.terms["photometric/scale1"])), "abs_rel": float(np.mean(abs_rel))}


def stop_after(trainer: Trainer, steps: int) -> Trainer:
    """Makes `trainer` stop after `steps` steps, as SIGTERM would (checkpoint, then exit)."""
    build = trainer._build

    def build_then_wrap():
        build()
        step_fn = trainer.step_fn

        def counted(batch):
            logs = step_fn(batch)
            trainer.stop_requested = trainer.step >= steps
            return logs

        trainer.step_fn = counted

    trainer._build = build_then_wrap
    return trainer
