"""rmd-demo end to end: a tiny run checks every artefact; a slow run checks that training helps."""

import json
import re
import subprocess
import sys

import cv2
import numpy as np
import pytest
import tensorflow as tf

TINY = ["--max_steps=2", "--minutes=0", "--height=64", "--width=96", "--batch_size=2", "--stereo_pairs=2",
        "--sequences=1", "--sequence_frames=8", "--test_scenes=1", "--examples=1",
        "--bn_recalibration_batches=2"]


def demo(workspace, *args):
    return subprocess.run([sys.executable, "-m", "rmd_tf.demo.main", f"--workspace={workspace}", *args],
                          check=False, capture_output=True, text=True, timeout=1800)


def test_a_bad_training_size_is_refused_before_anything_is_rendered(tmp_path):
    workspace = tmp_path / "demo"
    done = demo(workspace, "--height=70")
    assert done.returncode == 2, done.stderr[-3000:]
    assert "error: flag --height=70: must be a multiple of 32" in done.stderr  # refused when parsed
    assert "Traceback" not in done.stderr and not workspace.exists()


def test_tiny_demo_writes_every_artefact(tmp_path):
    done = demo(tmp_path, *TINY)
    assert done.returncode == 0, done.stderr[-3000:]
    assert f"report:      {tmp_path / 'report.md'}" in done.stdout
    for manifest in ("stereo", "video"):
        pairs = json.loads((tmp_path / "manifests" / manifest / "manifest.json").read_text())["pairs"]
        assert pairs and all(p["median_depth1"] > 0 for p in pairs)
    report = (tmp_path / "report.md").read_text()
    for kind in ("indoor", "outdoor"):
        assert f"| Held-out synthetic {kind} scenes | trained | 1 |" in report
        assert f"| Held-out synthetic {kind} scenes | untrained | 1 |" in report
    assert "| Middlebury 2014 Motorcycle | trained | 1 |" in report
    summary = json.loads((tmp_path / "results" / "summary.json").read_text())
    assert summary["training"]["step"] == 2
    # How many steps ran and how long start-up took, in the report.
    training = summary["training"]
    # Building ResNet50 and the data pipeline takes seconds; the first step more (its trace).
    assert 0.5 < training["setup_seconds"] and 0.5 < training["first_step_seconds"] < training["seconds"]
    assert f"step took {training['setup_seconds']:.0f} s, " in report
    assert "- 2 steps at 96×64" in report
    assert f"the first step {training['first_step_seconds']:.0f} s (tracing and compiling" in report
    assert re.search(r"precision `auto` \(here (float32|mixed_bfloat16): (no )?AMX or AVX512-BF16", report)
    for model in ("trained", "untrained"):
        assert set(summary[model]) == {"synthetic_indoor", "synthetic_outdoor", "middlebury"}
        assert all(np.isfinite(m["abs_rel"]) and m["abs_rel"] > 0 for m in summary[model].values())
    examples = cv2.imread(str(tmp_path / "figures" / "examples.png"))
    assert examples is not None and examples.shape[0] > 3 * 64 and examples.shape[1] == 3 * 256
    assert cv2.imread(str(tmp_path / "figures" / "loss.png")) is not None
    # The learning curve: untrained (step 0) and the end, on every test set, in the report too.
    assert cv2.imread(str(tmp_path / "figures" / "curve.png")).shape[1] == 3 * 420
    assert summary["curve"]["middlebury"] == {
        "0": pytest.approx(summary["untrained"]["middlebury"]["abs_rel"], rel=1e-5),
        "2": pytest.approx(summary["trained"]["middlebury"]["abs_rel"], rel=1e-5)}
    curve_rows = (tmp_path / "results" / "curve.csv").read_text().splitlines()
    assert curve_rows[0].startswith("run,step,benchmark,images,abs_rel") and len(curve_rows) == 1 + 2 * 3
    assert "## Learning curve" in report and "| 2 | " in report and "![learning curve](figures/curve.png)" in report
    loaded = tf.saved_model.load(summary["export"])
    depth = loaded.signatures["serve_uint8"](images=tf.zeros([1, 50, 70, 3], tf.uint8))["relative_depth"]
    assert depth.shape == (1, 50, 70, 1) and np.all(np.isfinite(depth.numpy()))
    rows = (tmp_path / "results" / "trained" / "synthetic_outdoor" / "per_image.csv").read_text().splitlines()
    assert len(rows) == 2 and ",ok," in rows[1]


@pytest.mark.slow
def test_demo_training_beats_the_untrained_network(tmp_path):
    """The default demo (10 minutes of training on 2 cores): median-scaled Abs Rel drops on held-out scenes.

    The margin is small at this size (a run with the CPU shared, 96 steps: indoor 0.205 against
    0.231, outdoor 0.887 against 0.927), so the test asks for a strict improvement only.
    """
    done = demo(tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    summary = json.loads((tmp_path / "results" / "summary.json").read_text())
    for test_set in ("synthetic_indoor", "synthetic_outdoor"):
        trained, untrained = summary["trained"][test_set], summary["untrained"][test_set]
        assert trained["abs_rel"] < untrained["abs_rel"], (test_set, trained, untrained)
