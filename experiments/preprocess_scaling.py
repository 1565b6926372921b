"""Throughput of `rmd-kitti` on Apache Beam with 1 and N local workers, in one run.

    python experiments/preprocess_scaling.py --work_dir=/tmp/scaling --workers=1,2 --repeats=2

The workload is a KITTI raw tree at KITTI's size (375 x 1242): --drives drives of
--frames_per_drive stereo frames, each a copy of one of a few rendered synthetic pairs (the
triangulation costs the same on a copy; rendering every frame would take longer than the
measurement). Each configuration runs `python -m preprocess.kitti` into a fresh output folder;
the variants alternate within each repeat (the machine is shared) and the table shows the median
wall time. The projections assume the measured per-worker rate holds for more workers (no shared
bottleneck such as one file server), which the 1-vs-N speed-up here tests only up to N.
"""

from __future__ import annotations

import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
from absl import app, flags

from rmd_tf import synthetic
from rmd_tf.devkits import kitti
from rmd_tf.devkits.kitti_calibration import CAM_TO_CAM, rectified_rig_calibration_text

FLAGS = flags.FLAGS
flags.DEFINE_string("work_dir", None, "Folder for the workload and the outputs (created).")
flags.DEFINE_integer("drives", 8, "Drives (units of work).", lower_bound=1)
flags.DEFINE_integer("frames_per_drive", 12, "Stereo frames per drive.", lower_bound=1)
flags.DEFINE_integer("distinct_pairs", 4, "Rendered pairs the frames are copies of.", lower_bound=1)
flags.DEFINE_list("workers", ["1", "2"], "--num_workers values to compare.")
flags.DEFINE_integer("repeats", 2, "Runs per configuration (alternating).", lower_bound=1)
flags.mark_flag_as_required("work_dir")

HEIGHT, WIDTH = 375, 1242
DATE = "2011_09_26"
PAPER_KITTI_PAIRS = 23_488


def write_rgb(path: Path, image: np.ndarray) -> None:
    """A rendered float RGB image in [0, 1] as an 8-bit PNG."""
    pixels = np.round(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(pixels, cv2.COLOR_RGB2BGR)):
        raise OSError(f"cannot write {path}")


def write_workload(root: Path) -> int:
    """The KITTI tree (reused when present); returns the number of stereo pairs."""
    marker = root / "workload.json"
    wanted = {"drives": FLAGS.drives, "frames": FLAGS.frames_per_drive, "distinct": FLAGS.distinct_pairs}
    if marker.is_file() and json.loads(marker.read_text()) == wanted:
        return FLAGS.drives * FLAGS.frames_per_drive
    shutil.rmtree(root, ignore_errors=True)
    pairs = [synthetic.render_stereo_pair("outdoor" if i % 2 else "indoor", 100 + i, HEIGHT, WIDTH)
             for i in range(FLAGS.distinct_pairs)]
    for d in range(FLAGS.drives):
        drive = f"{DATE}/{DATE}_drive_{d + 1:04d}_sync"
        for frame in range(FLAGS.frames_per_drive):
            pair = pairs[(d * FLAGS.frames_per_drive + frame) % len(pairs)]
            for camera, image in ((kitti.LEFT_CAMERA, pair.image1), (kitti.RIGHT_CAMERA, pair.image2)):
                write_rgb(root / kitti.frame_path(drive, kitti.image_folder(camera), frame, ".png"), image)
    first = pairs[0]
    (root / DATE / CAM_TO_CAM).write_text(rectified_rig_calibration_text(first.K, first.baseline, WIDTH, HEIGHT))
    marker.write_text(json.dumps(wanted))
    return FLAGS.drives * FLAGS.frames_per_drive


def run_once(kitti_root: Path, output: Path, workers: int) -> float:
    shutil.rmtree(output, ignore_errors=True)
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "preprocess.kitti", f"--kitti_root={kitti_root}",
                           f"--output_dir={output}", f"--num_workers={workers}"],
                          capture_output=True, text=True, check=False)
    seconds = time.perf_counter() - start
    if done.returncode != 0:
        raise RuntimeError(f"--num_workers={workers} failed: {done.stderr[-2000:]}")
    return seconds


def cpu_description() -> str:
    model = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                  if line.startswith("model name")), "unknown CPU")
    flags_line = next((line for line in Path("/proc/cpuinfo").read_text().splitlines()
                       if line.startswith("flags")), "")
    features = [f for f in ("avx512f", "avx512_bf16", "amx_bf16") if f" {f}" in flags_line]
    return f"{os.cpu_count()} x {model} ({', '.join(features) or 'no AVX-512'})"


def main(argv) -> None:
    del argv
    work = Path(FLAGS.work_dir)
    kitti_root = work / "kitti_raw"
    pairs = write_workload(kitti_root)
    workers = [int(w) for w in FLAGS.workers]
    seconds = {w: [] for w in workers}
    for repeat in range(FLAGS.repeats):
        for w in workers if repeat % 2 == 0 else workers[::-1]:
            seconds[w].append(run_once(kitti_root, work / f"out_{w}", w))
            print(f"repeat {repeat + 1}: --num_workers={w}: {seconds[w][-1]:.1f} s", flush=True)
    base = statistics.median(seconds[workers[0]])
    print(f"\n{pairs} KITTI-size stereo pairs ({2 * pairs} images) in {FLAGS.drives} units; {cpu_description()}\n")
    print("| --num_workers | wall s (median) | units/s | images/s | speed-up | paper's 23,488 pairs here |")
    print("|---|---|---|---|---|---|")
    for w in workers:
        wall = statistics.median(seconds[w])
        hours = PAPER_KITTI_PAIRS / (pairs / wall) / 3600
        print(f"| {w} | {wall:.1f} | {FLAGS.drives / wall:.3f} | {2 * pairs / wall:.2f} | {base / wall:.2f}x | "
              f"{hours:.1f} h |")
    one = statistics.median(seconds[1]) if 1 in seconds else base
    per_worker = pairs / one
    print(f"\nProjected on 100 workers at the 1-worker rate ({per_worker:.2f} pairs/s each): "
          f"{PAPER_KITTI_PAIRS / (100 * per_worker) / 60:.1f} min for the paper's KITTI pairs.")


if __name__ == "__main__":
    app.run(main)
