"""Shared fixtures. TensorFlow's C++ logging is quietened before it is imported."""

import os

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import numpy as np  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture(scope="session")
def depthnet():
    """One Relative DepthNet for any input size (random weights), built once per run."""
    import keras

    from rmd_tf.model import build_relative_depthnet

    keras.utils.set_random_seed(0)
    return build_relative_depthnet()


@pytest.fixture(scope="session")
def motorcycle():
    from rmd_tf.data.middlebury import load_motorcycle

    return load_motorcycle()


@pytest.fixture
def rng():
    return np.random.default_rng(1234)
