"""The model's measurements of `rmd-bench`: training step, SavedModel inference, tf.data pipeline.

Each is timed as `rmd_tf.bench.timing` describes, on the device of `rmd_tf.bench.device`; the
device's own peaks are measured there.
"""

from __future__ import annotations

import dataclasses
import itertools
import statistics
import tempfile
import time
from pathlib import Path

import keras
import numpy as np
import tensorflow as tf

from rmd_tf.bench.device import compute_device, cpu_model  # noqa: F401  (cpu_model: re-exported)
from rmd_tf.bench.flops import model_forward_flops
from rmd_tf.bench.timing import Rate, time_calls
from rmd_tf.data.pipeline import PipelineConfig, make_dataset
from rmd_tf.errors import InputError
from rmd_tf.export.saved_model import export_saved_model
from rmd_tf.losses import LossConfig
from rmd_tf.model import build_relative_depthnet
from rmd_tf.synthetic import write_stereo_dataset
from rmd_tf.train.components import build_optimizer
from rmd_tf.train.config import OptimizerConfig
from rmd_tf.train.step import TrainStep


# ------------------------------------------------------------ training step
def network_pass(model: keras.Model, images: tf.Tensor) -> tf.Tensor:
    """The network's forward and backward pass alone: the loss is the mean of its outputs, no
    update. Returns the loss, with every gradient tied to it (times 0) so none is pruned."""
    with tf.GradientTape() as tape:
        outputs = model(images, training=True)
        loss = tf.add_n([tf.reduce_mean(tf.cast(o, tf.float32)) for o in outputs])
    gradients = tape.gradient(loss, model.trainable_variables)
    return loss + tf.add_n([tf.reduce_sum(tf.cast(g, tf.float32)) for g in gradients]) * 0.0


def random_batch(pairs: int, height: int, width: int) -> dict:
    """A fixed random training batch for `rmd_tf.train.step.TrainStep` (keys: its docstring).

    View 2 is view 1 shifted 8 px left, 0.5 m of baseline, μ = 10 for both views.
    """
    rng = np.random.default_rng(0)
    K = np.array([[0.6 * width, 0, (width - 1) / 2], [0, 0.6 * width, (height - 1) / 2], [0, 0, 1]], np.float32)
    T = np.eye(4, dtype=np.float32)
    T[0, 3] = -0.5
    image1 = rng.random((pairs, height, width, 3), np.float32)
    batch = {
        "image1": image1,
        "image2": np.roll(image1, -8, axis=2),
        "K1": np.repeat(K[None], pairs, 0),
        "K2": np.repeat(K[None], pairs, 0),
        "T_2_from_1": np.repeat(T[None], pairs, 0),
        "median_depth1": np.full(pairs, 10.0, np.float32),
        "median_depth2": np.full(pairs, 10.0, np.float32),
    }
    return {key: tf.constant(value) for key, value in batch.items()}


@dataclasses.dataclass
class TrainSetup:
    """`rmd-train`'s training step on fresh random weights and a fixed random batch.

    Attributes:
        size: (height, width) of the batch and the model.
        pairs: view pairs per step.
        build_seconds: "model_build_seconds" (the network) and "step_build_seconds" (the
            optimizer and the TrainStep, the optimizer's variables included).
    """

    model: keras.Model
    step: TrainStep
    batch: dict
    size: tuple[int, int]
    pairs: int
    build_seconds: dict[str, float]

    def run(self) -> bool:
        """One step with its loss fetched to the host; whether its update was applied (finite)."""
        logs = self.step(self.batch)
        logs["loss"].numpy()
        return bool(logs["finite"].numpy())


def build_train_step(
    height: int, width: int, precision: str, jit_compile: bool, pairs: int, max_steps: int
) -> TrainSetup:
    """The model, optimizer and TrainStep as `rmd-train` builds them (`rmd_tf.train.components`).

    Sets the global Keras policy to `precision`; the caller restores it.

    Args:
        jit_compile: XLA for the whole step (the loss alone is XLA-compiled either way, as
            `rmd-train`'s default --loss_jit_compile).
        max_steps: the length of the learning-rate schedule.
    """
    keras.mixed_precision.set_global_policy(precision)
    keras.utils.set_random_seed(0)
    start = time.perf_counter()
    model = build_relative_depthnet((height, width))
    built = time.perf_counter()
    optimizer = build_optimizer(OptimizerConfig(), max_steps, precision, tf.distribute.get_strategy())
    step = TrainStep(model, optimizer, LossConfig(), global_batch_size=pairs, jit_compile=jit_compile)
    stepped = time.perf_counter()
    with tf.device(compute_device()):
        batch = {key: tf.identity(value) for key, value in random_batch(pairs, height, width).items()}
    seconds = {"model_build_seconds": built - start, "step_build_seconds": stepped - built}
    return TrainSetup(model, step, batch, (height, width), pairs, seconds)


def train_rate(setup: TrainSetup, warmup: int, repeats: int) -> dict:
    """Images/s (2 per pair) of the step of `setup`, after `warmup` more untimed steps."""
    skipped = []

    def call():
        skipped.append(not setup.run())

    rate = Rate.from_times(2 * setup.pairs, time_calls(call, warmup, repeats))
    return {
        **_rate_fields(rate, "images/s"),
        # Steps whose loss or gradient was not finite skip the update (normal for the first
        # steps of loss scaling under mixed_float16), so they are slightly cheaper.
        "nonfinite_timed_steps": sum(skipped[warmup:]),
        "model_flops": model_flops_summary(setup.model, *setup.size),
    }


def model_flops_summary(model: keras.Model, height: int, width: int) -> dict:
    """`model_forward_flops` without the per-layer records."""
    counted = model_forward_flops(model, height, width)
    return {key: value for key, value in counted.items() if key != "layers"}


def _rate_fields(rate: Rate, unit: str) -> dict:
    return {"rate": rate.median, "rate_low": rate.low, "rate_high": rate.high, "unit": unit,
            "seconds_median": rate.seconds_median}


# ------------------------------------------------------------------ inference
def inference_rate(
    height: int, width: int, precision: str, batch_size: int, warmup: int, repeats: int
) -> dict:
    """Images/s of the exported SavedModel's serving_default signature, loaded with plain TF.

    The model (random weights, built under `precision`) is exported by
    `rmd_tf.export.saved_model.export_saved_model` at height x width into a temporary
    folder. The signature includes its resize to the trained size and back (here the same
    size) and exp(); it runs as exported, without XLA.
    """
    keras.mixed_precision.set_global_policy(precision)
    keras.utils.set_random_seed(0)
    model = build_relative_depthnet((height, width))
    with tempfile.TemporaryDirectory() as folder:
        path = export_saved_model(model, Path(folder) / "model", height, width)
        serve = tf.saved_model.load(str(path)).signatures["serving_default"]
        with tf.device(compute_device()):
            images = tf.random.uniform([batch_size, height, width, 3], seed=0)

        def call():
            serve(images=images)["relative_depth"][0, 0, 0, 0].numpy()

        rate = Rate.from_times(batch_size, time_calls(call, warmup, repeats))
    return {**_rate_fields(rate, "images/s"), "model_flops": model_flops_summary(model, height, width)}


# ------------------------------------------------------------------- pipeline
def pipeline_pairs_per_second(dataset: tf.data.Dataset, num_batches: int, warmup_batches: int = 2) -> float:
    """Pairs per second that `dataset` delivers, timed over `num_batches` after a warm-up.

    Args:
        dataset: batches with an "image1" entry [B, H, W, 3] (`rmd_tf.data.pipeline.make_dataset`).
        num_batches: batches timed, on a fresh iterator.
        warmup_batches: batches drawn first and not timed.

    Raises:
        InputError: when num_batches < 1 or the dataset ends before one timed batch.
    """
    if num_batches < 1:
        raise InputError(f"num_batches must be >= 1, got {num_batches}")
    iterator = iter(dataset)
    for _ in range(warmup_batches):
        next(iterator, None)
    pairs, start = 0, time.perf_counter()
    for batch in itertools.islice(iterator, num_batches):
        pairs += int(batch["image1"].shape[0])
    elapsed = time.perf_counter() - start
    if pairs == 0:
        raise InputError("the dataset ended before the timed batches")
    return pairs / elapsed


def pipeline_rate(
    height: int,
    width: int,
    pairs: int,
    synthetic_pairs: int,
    batches: int,
    warmup: int,
    repeats: int,
    augment: bool = True,
    source_size: tuple[int, int] | None = None,
    manifests: tuple[str, ...] = (),
) -> dict:
    """Pairs/s of the tf.data pipeline (`rmd_tf.data.pipeline`) in batches of `pairs` at height x width.

    Renders `synthetic_pairs` synthetic outdoor stereo pairs as PNG files (cycled by the
    pipeline), writes their manifest, and times `pipeline_pairs_per_second` over `batches`
    batches, `repeats` times, each on a fresh iterator after `warmup` batches.

    Args:
        augment: whether the pipeline augments (flip, scale and crop, colour jitter).
        source_size: (height, width) the PNGs are rendered at, which the pipeline decodes and
            resizes; None: height x width.
        manifests: manifest files to read (mixed with equal weights) instead of rendering
            synthetic pairs; `synthetic_pairs` and `source_size` are then unused.
    """
    config = PipelineConfig(height=height, width=width, batch_size=pairs, augment=augment)

    def timed(paths: list) -> list[float]:
        dataset = make_dataset(paths, config=config)
        return sorted(pipeline_pairs_per_second(dataset, batches, warmup) for _ in range(repeats))

    if manifests:
        rates, source = timed(list(manifests)), {"manifests": list(manifests), "source_size": "-"}
    else:
        if synthetic_pairs < 1:
            raise InputError(f"synthetic_pairs must be >= 1, got {synthetic_pairs}")
        source_height, source_width = source_size or (height, width)
        with tempfile.TemporaryDirectory() as folder:
            seeds = list(range(synthetic_pairs))
            rates = timed([write_stereo_dataset(folder, "outdoor", seeds, source_height, source_width)])
        source = {"source_size": f"{source_height}x{source_width}"}
    return {"rate": statistics.median(rates), "rate_low": rates[0], "rate_high": rates[-1],
            "unit": "pairs/s", "batches_per_repeat": batches, "augment": augment, **source}
