"""The step's all-reduces across replicas: few, packed, and computing what one device computes.

Across workers every all-reduce is a network round trip the step waits for (README, "Training on
several machines": the scaling table). Run in a child process (collectives_check.py), which splits
the CPU into two devices joined by the collective all-reduce MultiWorkerMirroredStrategy uses.
"""

import json
import subprocess
import sys
from pathlib import Path

import pytest

CHECK = Path(__file__).with_name("collectives_check.py")


@pytest.fixture(scope="module")
def result() -> dict:
    done = subprocess.run([sys.executable, str(CHECK)], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_synchronized_batch_norm_is_keras_synchronized_layer(result):
    """The fused kernels with one all-reduce each way, against Keras' layer with three forward and
    two backward: the statistics bit for bit (the same formula and order), the outputs and the
    gradients to float32 rounding (the kernels order their sums otherwise: measured ~5e-6 on a
    gamma gradient summing 60 terms of a few units; dropping the gradient's path through the
    global statistics would be off by ~1)."""
    differences = result["batch_norm"]
    for name in ("moving_mean", "moving_variance"):
        assert differences[name] == 0.0, name
    for name in ("output", "input_gradient"):
        assert differences[name] < 1e-5, name
    for name in ("gamma_gradient", "beta_gradient"):
        assert differences[name] < 5e-5, name
    # and the statistics are the whole batch's: float32 rounding of E[x^2] - E[x]^2 at mean 3, std 2
    assert differences["output_vs_whole_batch"] < 2e-5


def test_synchronized_batch_norm_in_bfloat16_is_keras_synchronized_layer(result):
    """mixed_bfloat16: bfloat16 activations in and out, float32 statistics; within one bfloat16
    step of Keras' layer (values up to ~4: a step is 2^-7 to 2^-5)."""
    differences = result["batch_norm_bfloat16"]
    for name in ("moving_mean", "moving_variance"):
        assert differences[name] == 0.0, name
    for name in ("output", "input_gradient"):
        assert differences[name] <= 2.0 ** -5, name
    for name in ("gamma_gradient", "beta_gradient"):
        assert differences[name] < 1e-3, name
    assert differences["output_vs_whole_batch"] <= 2.0 ** -5


def test_the_step_makes_one_all_reduce_per_batch_norm_layer_each_way_and_one_for_the_rest(result):
    """Per replica: the forward and backward all-reduce of each batch-norm layer, and one pack for
    the gradients, loss, terms and validity (all float32); the unpacked step made 40 here."""
    assert result["replicas"] == 2
    assert result["trainable_weights"] == 20 and result["batch_norm_layers"] == 4
    assert result["collective_ops"] == result["replicas"] * (2 * result["batch_norm_layers"] + 1)


def test_the_packed_step_computes_the_one_device_step(result):
    """Loss and update as one device on the whole batch (float32 sums in another order: 1e-5)."""
    assert result["collective_loss"] == pytest.approx(result["default_loss"], rel=1e-6)
    assert result["relative_update_difference"] < 1e-4
