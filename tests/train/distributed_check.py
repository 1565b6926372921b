"""Run by test_training.py in its own process: the CPU must be split before TensorFlow starts.

Prints one JSON line: the loss of one training step on the same batch under the
default strategy and under MirroredStrategy over two logical CPUs, and how much
the two weight updates differ. The network is a small 4-scale conv net with
batch norm rather than the ResNet50 U-Net: what is checked is the step's
distribution (per-replica losses, gradient reduction, synchronised batch norm,
one update), and tracing ResNet50 four times would cost minutes.
"""

import json

import keras
import numpy as np
import tensorflow as tf

from rmd_tf.model import synchronize_batch_norm
from rmd_tf.train.components import split_cpu
from rmd_tf.train.step import TrainStep
from test_train_step import B, make_batch  # the same batch as the single-device step test

split_cpu(2)


def small_depthnet() -> keras.Model:
    """Relative depth at 1, 1/2, 1/4 and 1/8 resolution from conv + batch norm + ReLU blocks."""
    images = keras.Input((None, None, 3))
    x, depths = images, []
    for level in range(4):
        x = keras.layers.Conv2D(8, 3, strides=1 if level == 0 else 2, padding="same", use_bias=False)(x)
        x = keras.layers.ReLU()(keras.layers.BatchNormalization()(x))
        depths.append(keras.layers.Conv2D(1, 3, padding="same")(x))
    return keras.Model(images, depths)


def one_step(strategy):
    with strategy.scope():
        keras.utils.set_random_seed(1)
        model = small_depthnet()
        if strategy.num_replicas_in_sync > 1:
            synchronize_batch_norm(model)
        # SGD: the update is linear in the gradient (Adam's first step is ±lr wherever
        # a gradient is float noise, which would hide or fake a difference).
        optimizer = keras.optimizers.SGD(0.1)
    before = [w.numpy() for w in model.trainable_weights]
    step = TrainStep(model, optimizer, global_batch_size=B, strategy=strategy)
    dataset = tf.data.Dataset.from_tensors(make_batch(np.random.default_rng(0)))
    if strategy.num_replicas_in_sync > 1:
        dataset = strategy.experimental_distribute_dataset(dataset)
    logs = [step(b) for b in dataset][0]
    return float(logs["loss"]), [w.numpy() - b for w, b in zip(model.trainable_weights, before)]


default_loss, default_update = one_step(tf.distribute.get_strategy())
mirrored = tf.distribute.MirroredStrategy([d.name for d in tf.config.list_logical_devices("CPU")])
mirrored_loss, mirrored_update = one_step(mirrored)
largest = max(float(np.max(np.abs(u))) for u in default_update)
difference = max(float(np.max(np.abs(a - b))) for a, b in zip(default_update, mirrored_update)) / largest
print(json.dumps({
    "replicas": mirrored.num_replicas_in_sync,
    "default_loss": default_loss,
    "mirrored_loss": mirrored_loss,
    "relative_update_difference": difference,
}))
