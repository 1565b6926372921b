"""What a training run writes to TensorBoard (the run folder's train/): losses, learning rate, speed,
skipped steps, and images of the depth, the reconstruction and the mask."""

from __future__ import annotations

import keras
import tensorflow as tf

from rmd_tf.losses import LossConfig
from rmd_tf.train.step import loss_from_outputs, network_input, split_views


def _normalise(image: tf.Tensor) -> tf.Tensor:
    low = tf.reduce_min(image, axis=[1, 2, 3], keepdims=True)
    high = tf.reduce_max(image, axis=[1, 2, 3], keepdims=True)
    return tf.math.divide_no_nan(image - low, high - low)


def write_scalars(writer, step: int, logs: dict, learning_rate, nonfinite_steps, steps_per_second: float | None,
                  images_per_step: int) -> None:
    """loss/<name> for the total and every term (and each per scale), the learning rate, the
    counter of skipped steps and, after the first step, steps and images per second."""
    with writer.as_default(step=step):
        for name, value in logs.items():  # "loss", every term of `TERMS` and each per scale
            if name != "finite":
                tf.summary.scalar(f"loss/{name}", value)
        tf.summary.scalar("learning_rate", learning_rate)
        if steps_per_second is not None:
            tf.summary.scalar("speed/steps_per_second", steps_per_second)
            tf.summary.scalar("speed/images_per_second", steps_per_second * images_per_step)
        tf.summary.scalar("nonfinite_steps", nonfinite_steps)


def write_images(writer, step: int, model: keras.Model, batch: dict, loss: LossConfig) -> None:
    """The first two samples of one replica's `batch`: input, D_rel, real depth (log, normalised),
    the reconstruction of view 1 and its mask."""
    outputs = model(network_input(batch), training=False)
    relative = split_views(outputs, batch)[0]
    result = loss_from_outputs(batch, outputs, loss)
    with writer.as_default(step=step):
        tf.summary.image("input", batch["image1"], max_outputs=2)
        tf.summary.image("relative_depth", _normalise(tf.cast(relative[0], tf.float32)), max_outputs=2)
        tf.summary.image("real_depth", _normalise(tf.math.log(result.outputs["depth1"])), max_outputs=2)
        tf.summary.image("reconstruction", tf.clip_by_value(result.outputs["reconstruction1"], 0, 1), max_outputs=2)
        tf.summary.image("mask", result.outputs["mask1"], max_outputs=2)
