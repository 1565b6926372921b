"""rmd-train on synthetic stereo: learning, resuming, settings, summaries, distribution."""

import json
import logging
import shutil
import subprocess
import sys
from pathlib import Path

import keras
import numpy as np
import pytest
import tensorflow as tf
from training_helpers import HEIGHT, WIDTH, evaluate, stop_after, tiny_config

from rmd_tf.errors import InputError, RmdError
from rmd_tf.model import build_relative_depthnet
from rmd_tf.run_dir import RunDir
from rmd_tf.synthetic import write_stereo_dataset
from rmd_tf.train.restore import load_trained_model
from rmd_tf.train.config import write_run_config
from rmd_tf.train.schedule import paper_learning_rate
from rmd_tf.train.trainer import Trainer, TrainingError

TESTS = Path(__file__).parent


@pytest.fixture(scope="module")
def manifest(tmp_path_factory):
    return write_stereo_dataset(tmp_path_factory.mktemp("synthetic"), "indoor", [0, 1, 2, 3], HEIGHT, WIDTH)


@pytest.mark.parametrize("step", [0, 500, 1000])
def test_learning_rate_is_the_papers_formula(step):
    schedule = paper_learning_rate(1e-4, 1000, 0.9)
    assert float(schedule(step)) == pytest.approx(1e-4 * (1 - step / 1000) ** 0.9, rel=1e-6, abs=1e-12)


@pytest.mark.slow
def test_training_reduces_the_loss_and_abs_rel(manifest, tmp_path):
    """60 steps at 96x128, batch 2, lr 1e-3 (measured: photometric 0.108 -> 0.046, Abs Rel 0.250 -> 0.072).

    Batch norm uses batch statistics in the main check: after 60 steps its moving
    averages (momentum 0.99) still hold mostly their initial values, so the
    inference-mode network lags (measured Abs Rel 0.255 -> 0.196); it must improve too.
    """
    keras.utils.set_random_seed(0)
    initial = build_relative_depthnet((HEIGHT, WIDTH))
    before, before_inference = evaluate(initial, manifest, training=True), evaluate(initial, manifest)
    config = tiny_config(manifest, tmp_path / "run", max_steps=60, checkpoint_every_steps=1000)
    result = Trainer(config).run()
    assert result["step"] == 60 and result["nonfinite_steps"] == 0
    trained, _ = load_trained_model(tmp_path / "run")
    after, after_inference = evaluate(trained, manifest, training=True), evaluate(trained, manifest)
    assert after["photometric"] < 0.6 * before["photometric"]
    assert after["abs_rel"] < 0.6 * before["abs_rel"]
    assert after_inference["abs_rel"] < 0.9 * before_inference["abs_rel"]


@pytest.mark.slow  # minutes on 2 cores; docs/structure.md's Tests section lists the slow tests
def test_a_rerun_resumes_where_the_run_stopped(manifest, tmp_path, caplog):
    config = tiny_config(manifest, tmp_path / "run", max_steps=6, checkpoint_every_steps=100)
    stopped = stop_after(Trainer(config), 4).run()
    assert stopped["stopped"] and stopped["step"] == 4 and stopped["checkpoint"].endswith("ckpt-4")

    resumed = Trainer(config)
    with caplog.at_level(logging.WARNING):
        assert resumed.run()["step"] == 6
    assert resumed.resumed_from.endswith("ckpt-4") and resumed.start_step == 4
    assert "changed since this run started" not in caplog.text
    assert int(resumed.batches_seen.numpy()) == 6  # the data continued: no batch repeated or skipped
    assert int(resumed.optimizer.iterations.numpy()) == 6
    assert_summaries_written(tmp_path / "run")


@pytest.mark.slow
def test_a_resumed_run_equals_an_uninterrupted_one(manifest, tmp_path):
    """Step counter, learning rate, Adam moments and data position all continue exactly."""
    config = tiny_config(manifest, tmp_path / "run", max_steps=6, checkpoint_every_steps=100)
    stop_after(Trainer(config), 4).run()
    resumed = Trainer(config)
    resumed.run()
    straight = Trainer(tiny_config(manifest, tmp_path / "straight", max_steps=6))
    straight.run()
    for a, b in zip(resumed.model.weights, straight.model.weights):
        np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=1e-4, atol=1e-6)


def test_a_changed_setting_is_reported_on_resume(manifest, tmp_path, caplog, monkeypatch):
    write_run_config(RunDir(tmp_path / "run"), tiny_config(manifest, tmp_path / "run"))
    monkeypatch.chdir(Path(manifest).parent)  # the same manifest, named from elsewhere: no change
    with caplog.at_level(logging.WARNING):
        Trainer(tiny_config(Path(manifest).name, tmp_path / "run", learning_rate=5e-4))._report_changed_settings()
    assert "setting learning_rate changed since this run started: was 0.001, now 0.0005" in caplog.text
    assert "setting manifests changed" not in caplog.text


def test_a_refused_run_leaves_no_run_folder(manifest, tmp_path):
    with pytest.raises(InputError, match="manifest .*missing.json does not exist"):
        Trainer(tiny_config(tmp_path / "missing.json", tmp_path / "run")).run()
    assert not (tmp_path / "run").exists()


def test_a_refused_rerun_leaves_the_runs_settings_as_they_were(manifest, tmp_path):
    """A bad record is found after the model is built; the existing run's flags.json is untouched."""
    data = tmp_path / "data"
    shutil.copytree(Path(manifest).parent, data)
    next(data.glob("*/images/*.png")).unlink()
    run = RunDir(tmp_path / "run")
    write_run_config(run, tiny_config(manifest, run.path))
    before = run.flags_file.read_bytes()
    with pytest.raises(RmdError, match="missing|does not exist|not found"):
        Trainer(tiny_config(data / Path(manifest).name, run.path, learning_rate=5e-4)).run()
    assert run.flags_file.read_bytes() == before
    assert sorted(p.name for p in run.path.iterdir()) == ["flags.json"]


def assert_summaries_written(run_dir):
    tags = set()
    for events in (run_dir / "train").glob("events.out.tfevents.*"):
        for event in tf.compat.v1.train.summary_iterator(str(events)):
            tags.update(value.tag for value in event.summary.value)
    for tag in ("loss/loss", "loss/photometric/scale1", "learning_rate", "speed/images_per_second",
                "input", "relative_depth", "real_depth", "reconstruction", "mask"):
        assert tag in tags
    saved = json.loads((run_dir / "flags.json").read_text())
    assert saved["max_steps"] == 6 and saved["photometric_weight"] == 0.15


# (loss, update) tolerances, relative. Measured: float32 1e-7 and 1.8e-5; mixed_float16, where the
# synchronised batch norm's statistics come from per-replica sums that another order rounds
# differently before the activations are rounded to float16, 6.6e-6 and 1.0e-4.
MIRRORED_TOLERANCES = {"float32": (1e-5, 1e-3), "mixed_float16": (1e-4, 1e-3)}


@pytest.mark.slow
@pytest.mark.parametrize("precision", list(MIRRORED_TOLERANCES))
def test_mirrored_strategy_gives_the_default_strategys_loss(precision):
    """Two logical CPU devices, one batch: the same loss and the same update as one device (under
    mixed_float16 with loss scaling too)."""
    result = subprocess.run(
        [sys.executable, str(TESTS / "distributed_check.py"), precision], capture_output=True, text=True, timeout=900
    )
    assert result.returncode == 0, result.stderr[-3000:]
    values = json.loads(result.stdout.strip().splitlines()[-1])
    assert values["replicas"] == 2 and values["precision"] == precision
    loss_tolerance, update_tolerance = MIRRORED_TOLERANCES[precision]
    assert values["mirrored_loss"] == pytest.approx(values["default_loss"], rel=loss_tolerance)
    assert values["relative_update_difference"] < update_tolerance


def test_repeated_non_finite_steps_stop_the_run(manifest, tmp_path):
    """Every step non-finite (as a corrupted batch would make it): the run stops, nothing is saved."""
    trainer = Trainer(tiny_config(manifest, tmp_path / "run", max_steps=10, max_consecutive_nonfinite=3))
    build = trainer._build

    def build_with_failing_steps():
        build()
        trainer.step_fn = lambda batch: {"finite": tf.constant(False), "loss": tf.constant(np.nan)}

    trainer._build = build_with_failing_steps
    with pytest.raises(TrainingError, match="3 consecutive skipped steps"):
        trainer.run()
    assert int(trainer.nonfinite_steps.numpy()) == 3
    assert trainer.step == 0
    assert not list((tmp_path / "run" / "checkpoints").glob("ckpt-*"))
