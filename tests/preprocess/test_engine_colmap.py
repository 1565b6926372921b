"""rmd-sfm (COLMAP) on Beam: one worker or two give the same records, μ, K and poses, bit for bit.

The bound is zero, and it holds because each unit runs COLMAP on one thread. Measured with
pycolmap 4.2.1 on the synthetic sequences, the same scene run in separate processes, same seed:

- One thread (extraction, matching, mapping): μ, K, poses and point counts bit-identical in every
  repeat (4 runs of 8 frames at 160x120, 3 of 12 frames at 320x240, 3 engine runs of 4 scenes).
- Two threads: every run differs from the others. Per-image μ apart by 2e-4 to 3e-3 indoors
  (focal length given), 3e-2 to 7e-1 outdoors (focal length estimated, and the bimodal depths let
  a median jump between near facades and the far plane); relative rotations between frames by
  0.01 to 0.3°; estimated focal lengths by up to 19 px of 140. Three sources, each seen alone: the
  extraction threads store the images in the order they finish, so image ids and the direction of
  every pair change (the features do not); the matching threads verify pairs in whatever order
  they get them, each drawing RANSAC samples from its own random stream, so inlier sets change by
  a few matches; the mapper's parallel Ceres solves sum in varying order (alone, on one database:
  1e-15 to 1e-11 relative). The mapper amplifies the first two.

The engine's default --threads_per_unit is the cores divided by --num_workers: on two cores one
worker would give COLMAP two threads and two workers one, and the test would measure COLMAP's
threads, not the engine (with the default it fails here: other pairs, μ apart by 11%). Every run
here fixes --threads_per_unit=1, so a difference is the engine's: a flag that does not reach the
unit, a record lost or doubled in the merge, a unit that ignores the thread limit.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from manifest_helpers import sorted_manifest
from rmd_tf.demo.workspace import DataSize, write_videos


def sfm_outputs(input_dir: Path, output: Path, workers: int) -> dict:
    """rmd-sfm's manifest, report and every scene's views.json (K, pose, μ of each registered image)."""
    done = subprocess.run([sys.executable, "-m", "preprocess.sfm", f"--input_dir={input_dir}",
                           f"--output_dir={output}", f"--num_workers={workers}", "--threads_per_unit=1"],
                          capture_output=True, text=True, timeout=300, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    views = {path.parent.name: json.loads(path.read_text()) for path in output.glob("scenes/*/views.json")}
    return {"manifest": sorted_manifest(output / "manifest.json"),
            "report": json.loads((output / "report.json").read_text()), "views": views}


def test_one_or_two_workers_give_the_same_colmap_results(tmp_path):
    # One indoor and one outdoor scene; no --intrinsics, so COLMAP estimates K as well.
    write_videos(tmp_path, DataSize(sequences=1, sequence_frames=8, height=120, width=160), 0)
    input_dir = tmp_path / "datasets" / "synthetic_video"
    outputs = {workers: sfm_outputs(input_dir, tmp_path / f"out{workers}", workers) for workers in (1, 2)}
    report = outputs[1]["report"]
    assert report["scenes_done"] == 2 and report["pairs"] > 0 and len(outputs[1]["views"]) == 2  # something to compare
    # Exact equality, per the module docstring: same pairs, images used, dropped, point counts, μ, K, poses.
    assert outputs[1] == outputs[2]
