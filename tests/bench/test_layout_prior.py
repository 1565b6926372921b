"""experiments/layout_prior.py: the average training layout scores 0 on a test scene with that layout."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

SCRIPT = Path(__file__).resolve().parents[2] / "experiments" / "layout_prior.py"


def write_workspace(root: Path, depth: dict[str, np.ndarray]) -> None:
    datasets = root / "datasets"
    for kind, values in depth.items():
        (datasets / "synthetic_stereo_gt" / kind).mkdir(parents=True)
        (datasets / "benchmarks" / f"synthetic_{kind}" / "depth").mkdir(parents=True)
        for number, scale in enumerate((1.0, 3.0)):  # the layout is scale-free (depth / its median)
            np.save(datasets / "synthetic_stereo_gt" / kind / f"{number:010d}_left.npy", scale * values)
        np.save(datasets / "benchmarks" / f"synthetic_{kind}" / "depth" / f"{kind}_0.npy", 7.0 * values)


def test_the_layout_of_identical_scenes_scores_zero_and_a_flat_prediction_does_not(tmp_path):
    rows = np.linspace(1.0, 4.0, 12, dtype=np.float32)[:, None] * np.ones((1, 16), np.float32)
    write_workspace(tmp_path, {"indoor": rows, "outdoor": rows[::-1].copy()})
    done = subprocess.run([sys.executable, str(SCRIPT), f"--workspace={tmp_path}", "--vertical=0.5"],
                          capture_output=True, text=True, timeout=300, check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    table = json.loads(done.stdout.strip().splitlines()[-1])
    for kind in ("indoor", "outdoor"):
        row = table[f"held-out {kind}"]
        assert row["images"] == 1 and row[f"{kind} layout"] < 1e-6 < 0.1 < row["constant"]
    middlebury = table["Middlebury"]
    assert {"constant", "indoor layout", "outdoor layout", "vertical 0.5"} <= set(middlebury)
    assert 0.15 < middlebury["constant"] < 0.3  # a flat depth map on the Motorcycle


def test_a_workspace_without_rendered_data_is_named(tmp_path):
    done = subprocess.run([sys.executable, str(SCRIPT), f"--workspace={tmp_path}"],
                          capture_output=True, text=True, timeout=300, check=False)
    assert done.returncode != 0 and "no rendered indoor training depth" in done.stderr
