"""Batch-norm statistics recomputed for the final weights ("precise BN").

Training normalises with each batch's statistics and keeps moving averages (momentum 0.99)
for inference. Those averages mix statistics of many past weights; while the weights still
change quickly (early, or at a high learning rate) they no longer fit the current network,
and inference-mode depth goes wrong even when training-mode depth is good. Measured on the
demo (313 steps, lr 1e-3, random encoder): inference-mode relative depth spread over
[-14, 55] with 32% of the pixels at the ±20 clip, against [-0.5, 1.5] in training mode; after
recalibration inference mode gave [-0.5, 1.0] and no clipped pixel.

`recalibrate_batch_norm` runs the network in training mode (no gradient, no weight update)
over N batches and sets every moving mean and variance to the average of the batch
statistics, as if computed with the final weights from the start.

The trainer does this before every checkpoint it writes (`rmd_tf.train.trainer`), so that any
checkpoint a user exports, predicts with or evaluates has statistics that fit its weights. The
moving averages only serve inference: training normalises with each batch's own statistics,
so replacing them changes no loss and no gradient of the run.
"""

from __future__ import annotations

import numpy as np
import tensorflow as tf

from rmd_tf.model.depth_net import batch_norm_layers
from rmd_tf.train.step import view_count


class BatchNormRecalibrator:
    """`recalibrate_batch_norm` for one model, its forward pass traced once for every call (a
    trainer recomputes the statistics before each checkpoint)."""

    def __init__(self, model, strategy: tf.distribute.Strategy):
        self.model, self.layers = model, batch_norm_layers(model)

        def forward(batch):
            # Every view of the sample, un-jittered, as training runs them (`step.network_input`).
            model(tf.concat([batch[f"image{n}"] for n in range(1, view_count(batch) + 1)], axis=0), training=True)

        self.step = tf.function(lambda batch: strategy.run(forward, args=(batch,)), autograph=False)

    def __call__(self, batches, count: int) -> int:
        """Sets the moving statistics of every BN layer to their mean over `count` batches of `batches`;
        returns the number used (fewer if the iterator ran out; 0 leaves the model unchanged)."""
        layers = self.layers
        momenta = [layer.momentum for layer in layers]
        for layer in layers:
            layer.momentum = 0.0  # each forward pass stores exactly that batch's statistics
        before = [(layer.moving_mean.numpy(), layer.moving_variance.numpy()) for layer in layers]
        sums = [[np.zeros(layer.moving_mean.shape), np.zeros(layer.moving_variance.shape)] for layer in layers]
        used = 0
        try:
            for batch in batches:
                if used >= count:
                    break
                self.step(batch)
                for total, layer in zip(sums, layers):
                    total[0] += layer.moving_mean.numpy()
                    total[1] += layer.moving_variance.numpy()
                used += 1
        except BaseException:
            for layer, (mean, variance) in zip(layers, before):  # never half-recomputed statistics
                layer.moving_mean.assign(mean)
                layer.moving_variance.assign(variance)
            raise
        finally:
            for layer, momentum in zip(layers, momenta):
                layer.momentum = momentum
        if used:  # no batch ran no forward pass: the statistics are as they were
            for (mean, variance), layer in zip(sums, layers):
                layer.moving_mean.assign(mean / used)
                layer.moving_variance.assign(variance / used)
        return used


def recalibrate_batch_norm(model, strategy: tf.distribute.Strategy, batches, count: int) -> int:
    """Sets the moving statistics of every BN layer to their mean over `count` batches.

    Args:
        batches: an iterator of (distributed) pair batches with "image1" and "image2".
        count: how many batches to use.

    Returns:
        The number of batches used (fewer if the iterator ran out; 0 leaves the model unchanged).
    """
    return BatchNormRecalibrator(model, strategy)(batches, count)


def distinct_batches(pairs: int, batch_size: int) -> int:
    """Batches of an epoch of `pairs` pairs: more would repeat pairs, adding nothing to the statistics."""
    return max(1, -(-pairs // batch_size))
