"""Precise batch norm: the moving statistics become the mean of the batch statistics for the final weights."""

import keras
import numpy as np
import tensorflow as tf

from rmd_tf.train.batch_norm import recalibrate_batch_norm


def test_moving_statistics_become_the_mean_of_the_batch_statistics(rng):
    inputs = keras.Input((4, 4, 3))
    model = keras.Model(inputs, keras.layers.BatchNormalization(momentum=0.99)(inputs))
    layer = model.layers[-1]
    batches = [{"image1": rng.normal(m, s, (2, 4, 4, 3)).astype(np.float32),
                "image2": rng.normal(m, s, (2, 4, 4, 3)).astype(np.float32)} for m, s in ((1, 1), (5, 2), (-3, 3))]
    used = recalibrate_batch_norm(model, tf.distribute.get_strategy(), iter(batches + batches), count=3)
    assert used == 3 and layer.momentum == 0.99
    both = [np.concatenate([b["image1"], b["image2"]]) for b in batches]
    np.testing.assert_allclose(layer.moving_mean.numpy(), np.mean([x.mean(axis=(0, 1, 2)) for x in both], 0),
                               rtol=1e-5)
    np.testing.assert_allclose(layer.moving_variance.numpy(), np.mean([x.var(axis=(0, 1, 2)) for x in both], 0),
                               rtol=1e-4)


def test_no_batch_leaves_the_statistics_alone():
    inputs = keras.Input((2, 2, 1))
    model = keras.Model(inputs, keras.layers.BatchNormalization()(inputs))
    assert recalibrate_batch_norm(model, tf.distribute.get_strategy(), iter([]), count=5) == 0
    np.testing.assert_array_equal(model.layers[-1].moving_variance.numpy(), [1.0])
