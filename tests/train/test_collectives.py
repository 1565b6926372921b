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


def test_synchronized_batch_norm_is_keras_bit_for_bit(result):
    """One all-reduce per layer instead of Keras' three: the same outputs, gradients and statistics."""
    differences = result["batch_norm"]
    for name in ("output", "input_gradient", "gamma_gradient", "beta_gradient", "moving_mean", "moving_variance"):
        assert differences[name] == 0.0, name
    # and the statistics are the whole batch's: float32 rounding of E[x^2] - E[x]^2 at mean 3, std 2
    assert differences["output_vs_whole_batch"] < 2e-5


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
