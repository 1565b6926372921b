"""The fused batch-norm layer computes what Keras' BatchNormalization computes, and swaps with it."""

import keras
import numpy as np
import pytest
import tensorflow as tf

from rmd_tf.model import build_relative_depthnet
from rmd_tf.model.fused_batch_norm import FusedBatchNormalization


@pytest.fixture
def policy(request):
    keras.mixed_precision.set_global_policy(request.param)
    yield request.param
    keras.mixed_precision.set_global_policy("float32")


def run(layer, x, weight, training):
    """Output, gradients (input, gamma, beta) and the moving statistics after one call."""
    with tf.GradientTape() as tape:
        tape.watch(x)
        y = layer(x, training=training)
        loss = tf.reduce_sum(tf.cast(y, tf.float32) * weight)
    gradients = tape.gradient(loss, [x, layer.gamma, layer.beta])
    as_numpy = lambda t: np.asarray(tf.cast(t, tf.float32))
    return [as_numpy(y), *(as_numpy(g) for g in gradients),
            layer.moving_mean.numpy(), layer.moving_variance.numpy()], y.dtype


@pytest.mark.parametrize("policy", ["float32", "mixed_bfloat16"], indirect=True)
@pytest.mark.parametrize("training", [True, False])
def test_the_fused_layer_matches_keras(policy, training):
    x = tf.random.normal([3, 5, 7, 16], 2.0, 3.0, seed=1)
    weight = tf.random.normal([3, 5, 7, 16], seed=2)
    results = []
    for cls in (keras.layers.BatchNormalization, FusedBatchNormalization):
        layer = cls(momentum=0.9, epsilon=1e-3)
        layer.build(x.shape)
        layer.gamma.assign(tf.linspace(0.5, 2.0, 16))
        layer.beta.assign(tf.linspace(-1.0, 1.0, 16))
        layer.moving_mean.assign(tf.fill([16], 0.5))
        layer.moving_variance.assign(tf.fill([16], 4.0))
        results.append(run(layer, x, weight, training))
    (keras_values, keras_dtype), (fused_values, fused_dtype) = results
    assert keras_dtype == fused_dtype == (tf.float32 if policy == "float32" else tf.bfloat16)
    tolerance = 1e-5 if policy == "float32" else 1e-2
    names = ["output", "input gradient", "gamma gradient", "beta gradient", "moving mean", "moving variance"]
    for name, expected, actual in zip(names, keras_values, fused_values):
        np.testing.assert_allclose(actual, expected, rtol=tolerance, atol=tolerance, err_msg=name)
    if training:  # the update happened, with the population variance (Keras' convention)
        seen = tf.cast(tf.cast(x, layer.compute_dtype), tf.float32).numpy()  # bfloat16 rounds x
        batch_variance = np.var(seen, axis=(0, 1, 2))
        np.testing.assert_allclose(fused_values[5], 0.9 * 4.0 + 0.1 * batch_variance, rtol=1e-4)


def test_synchronized_layer_on_one_replica_is_the_fused_layer():
    """With one replica the global statistics are the local ones: the fused training kernel, no
    all-reduce (several replicas: tests/train/test_collectives.py); masks fall back to Keras."""
    layer = FusedBatchNormalization(synchronized=True)
    x = tf.random.normal([2, 4, 4, 8], seed=3)
    assert layer._fusable(x, None)
    assert not layer._fusable(x, tf.ones([2, 4, 4]))
    assert not FusedBatchNormalization()._fusable(tf.zeros([2, 8]), None)
    np.testing.assert_allclose(layer(x, training=True), keras.layers.BatchNormalization()(x, training=True), atol=1e-5)
    np.testing.assert_allclose(layer.moving_variance.numpy(), 0.99 + 0.01 * np.var(x.numpy(), axis=(0, 1, 2)),
                               rtol=1e-5)


def test_the_networks_with_either_layer_compute_the_same_and_share_checkpoints(tmp_path):
    keras.utils.set_random_seed(5)
    fused = build_relative_depthnet((64, 64))
    keras.utils.set_random_seed(6)
    plain = build_relative_depthnet((64, 64), fused_batch_norm=False)
    kinds = {type(layer) for layer in fused.get_layer("resnet50_encoder").layers}
    assert FusedBatchNormalization in kinds and keras.layers.BatchNormalization not in kinds
    assert not any(isinstance(layer, FusedBatchNormalization) for layer in plain.get_layer("resnet50_encoder").layers)
    path = tf.train.Checkpoint(model=fused).write(str(tmp_path / "fused"))
    tf.train.Checkpoint(model=plain).read(path).assert_consumed()
    for a, b in zip(fused.weights, plain.weights):
        np.testing.assert_array_equal(a.numpy(), b.numpy())
    images = tf.random.uniform([2, 64, 64, 3], seed=4)
    for training in (False, True):
        for a, b in zip(fused(images, training=training), plain(images, training=training)):
            np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-4)
