"""One full training step (forward, all losses, gradients, Adam) at 64x128, traced and under XLA."""

import keras
import numpy as np
import pytest
import tensorflow as tf

from rmd_tf import geometry
from rmd_tf.model import build_relative_depthnet
from rmd_tf.train.step import TrainStep, compute_loss

B, H, W = 2, 64, 128


def make_batch(rng, median=3.0):
    K = np.array([[60.0, 0.0, 63.5], [0.0, 60.0, 31.5], [0.0, 0.0, 1.0]], np.float32)
    T = geometry.pose_matrix(np.eye(3), [-0.2, 0.0, 0.0]).astype(np.float32)
    image1 = rng.random((B, H, W, 3), np.float32)
    batch = {
        "image1": image1,
        "image2": np.roll(image1, -4, axis=2),
        "K1": np.repeat(K[None], B, 0),
        "K2": np.repeat(K[None], B, 0),
        "T_2_from_1": np.repeat(T[None], B, 0),
        "median_depth1": np.full(B, median, np.float32),
        "median_depth2": np.full(B, median, np.float32),
    }
    return {key: tf.constant(value) for key, value in batch.items()}


def snapshot(variables):
    return [np.array(v.numpy()) for v in variables]


def make_step(jit_compile: bool) -> TrainStep:
    keras.utils.set_random_seed(3)
    return TrainStep(build_relative_depthnet(), keras.optimizers.Adam(1e-4), jit_compile=jit_compile)


@pytest.fixture(scope="module")
def compiled_step():
    """The traced step (tf.function, no XLA: compiling adds minutes on 2 cores; see the slow test)."""
    return make_step(jit_compile=False)


def test_one_step_updates_the_weights(compiled_step, rng):
    check_one_step_updates_the_weights(compiled_step, rng)


@pytest.mark.slow
def test_one_xla_step_updates_the_weights(rng):
    check_one_step_updates_the_weights(make_step(jit_compile=True), rng)


def check_one_step_updates_the_weights(compiled_step, rng):
    model = compiled_step.model
    before = snapshot(model.trainable_variables)
    logs = compiled_step(make_batch(rng))
    assert bool(logs["finite"])
    assert np.isfinite(logs["loss"].numpy())
    for name in ("photometric", "ssim", "smoothness", "geometric"):
        assert np.isfinite(logs[name].numpy()) and logs[name].numpy() > 0
    after = snapshot(model.trainable_variables)
    changed = sum(not np.array_equal(a, b) for a, b in zip(before, after))
    assert changed == len(before)
    assert int(compiled_step.optimizer.iterations.numpy()) == 1


def nan_median(batch):
    return {**batch, "median_depth1": batch["median_depth1"] * np.nan}


def zero_median(batch):
    return {**batch, "median_depth2": batch["median_depth2"] * 0.0}


def nan_pose(batch):
    return {**batch, "T_2_from_1": batch["T_2_from_1"] * np.nan}


def infinite_pixel(batch):
    image = batch["image1"].numpy()
    image[0, 3, 5, 1] = np.inf
    return {**batch, "image1": tf.constant(image)}


# What slipped past validation. A zero μ gives a finite loss (the warp clamps depths): only the
# step's own check of its inputs stops that update.
@pytest.mark.parametrize("corrupt", [nan_median, zero_median, nan_pose, infinite_pixel],
                         ids=["NaN mu", "zero mu", "NaN pose", "inf pixel"])
def test_a_bad_batch_changes_nothing(compiled_step, rng, corrupt):
    model = compiled_step.model
    compiled_step(make_batch(rng))
    trainable = snapshot(model.trainable_variables)
    statistics = snapshot(model.non_trainable_variables)
    iterations = int(compiled_step.optimizer.iterations.numpy())
    logs = compiled_step(corrupt(make_batch(rng)))
    assert not bool(logs["finite"])
    for before, variable in zip(trainable, model.trainable_variables):
        np.testing.assert_array_equal(before, variable.numpy())
    for before, variable in zip(statistics, model.non_trainable_variables):
        np.testing.assert_array_equal(before, variable.numpy())
    assert int(compiled_step.optimizer.iterations.numpy()) == iterations


def test_missing_batch_keys_are_named(compiled_step, rng):
    batch = make_batch(rng)
    del batch["K2"], batch["median_depth1"]
    with pytest.raises(KeyError, match="K2.*median_depth1"):
        compiled_step(batch)


def test_the_two_stage_gradient_with_the_xla_loss_is_the_plain_gradient(compiled_step, rng):
    """The step's network gradient, through the XLA-compiled loss's output gradients, equals
    one tape over the network and the uncompiled loss."""
    assert compiled_step._loss_and_output_gradients._jit_compile
    batch = make_batch(rng)
    model = compiled_step.model
    _, staged, _, _ = compiled_step._gradients(batch)

    @tf.function(autograph=False)
    def plain():
        with tf.GradientTape() as tape:
            loss = tf.reduce_mean(compute_loss(model, batch, compiled_step.config, training=True).total)
        return tape.gradient(loss, model.trainable_variables)

    expected = [g.numpy() for g in plain()]
    # The convolution biases in front of batch norm get a zero gradient up to round-off, so
    # every difference is measured against the largest gradient entry, and each kernel's
    # difference against that kernel's gradient norm (measured: 2e-6 and 2e-4).
    top = max(np.abs(g).max() for g in expected)
    for variable, a, b in zip(model.trainable_variables, staged, expected):
        assert np.abs(a.numpy() - b).max() < 1e-4 * top, variable.path
        if variable.path.endswith("kernel"):
            assert np.linalg.norm(a.numpy() - b) < 1e-2 * np.linalg.norm(b), variable.path
