"""rmd-train's start-up on a manifest the size of the paper's union, measured.

The paper's data as the flag files mix it: Mannequin Challenge scenes drawn at 40 views each plus
the 23,488 KITTI Eigen training pairs, about 122,000 pairs an epoch. This writes a synthetic
version-2 "mannequin" manifest of --scenes scenes of --views views (each view a candidate partner of
its neighbours) and a version-1 "kitti" manifest of --kitti_pairs pairs; every record names its
own image path, and the paths are symbolic links to a few real images (so the image checks see
real JPEG/PNG files while nothing large is written). Then it runs

    rmd-train --manifests=mc.json,kitti.json --max_steps=1 (small size, random encoder)

and prints the start-up from rmd-train's result line: TensorFlow's import and the flags; the rest
before the first step (the data's checks: every record's values and a sample of the image files;
the model, optimizer, data pipeline and step); the first batch; the first step (the trace included).

    python experiments/startup_at_scale.py --work=/tmp/startup          # the paper's size
    python experiments/startup_at_scale.py --work=/tmp/startup --scenes=50 --kitti_pairs=500  # quick
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from absl import app, flags

from rmd_tf.data.manifest import Manifest, PairRecord, ViewRecord, write_manifest
from rmd_tf.poses import relative_pose
from rmd_tf.bench.device import cpu_line
from rmd_tf.synthetic import render_stereo_pair, write_png

FLAGS = flags.FLAGS
flags.DEFINE_string("work", "", "Folder for the manifests, image links and the run (created; reused when there).")
flags.DEFINE_integer("scenes", 2463, "Mannequin-like scenes (2,463 x 40 views + 23,488 KITTI pairs = 122k pairs).")
flags.DEFINE_integer("views", 100, "Views per scene in the manifest (extracted frames with a pose).")
flags.DEFINE_integer("kitti_pairs", 23488, "KITTI-like stereo pairs (the Eigen training split).")
flags.DEFINE_integer("real_images", 8, "Real image files per data set that the links point to.")
flags.DEFINE_integer("repeats", 1, "Runs of rmd-train (each a fresh process and run folder).")
flags.DEFINE_list("train_flags", [], "More rmd-train flags, e.g. --train_flags=--startup_image_checks=-1.")

MC_SIZE, KITTI_SIZE = (96, 160), (96, 320)  # (H, W) of the real files


def _real_images(folder: Path, size: tuple[int, int], count: int, suffix: str) -> tuple[list[str], np.ndarray]:
    import cv2  # noqa: PLC0415

    folder.mkdir(parents=True, exist_ok=True)
    names = []
    for i in range(count):
        pair = render_stereo_pair("indoor" if suffix == ".jpg" else "outdoor", i, size[0], size[1])
        path = folder / f"real_{i}{suffix}"
        if suffix == ".jpg":
            cv2.imwrite(str(path), cv2.cvtColor((pair.image1 * 255).astype(np.uint8), cv2.COLOR_RGB2BGR))
        else:
            write_png(path, (pair.image1 * 255).astype(np.uint8))
        names.append(path.name)
    return names, pair.K


def _link(folder: Path, relative: str, target: str) -> None:
    path = folder / relative
    if not path.is_symlink():
        path.parent.mkdir(parents=True, exist_ok=True)
        os.symlink(os.path.relpath(folder / target, path.parent), path)


def _pose(scene: int, position: int) -> np.ndarray:
    T = np.eye(4)
    angle = 0.01 * position
    T[:3, :3] = [[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]]
    T[:3, 3] = [0.05 * position, 0.01 * (scene % 7), 0.02 * position]
    return T


def write_manifests(work: Path) -> list[Path]:
    mc, kitti = work / "mc.json", work / "kitti.json"
    if mc.is_file() and kitti.is_file():
        return [mc, kitti]
    started = time.monotonic()
    real, K = _real_images(work / "mc", MC_SIZE, FLAGS.real_images, ".jpg")
    views, pairs = [], []
    for s in range(FLAGS.scenes):
        first = len(views)
        for p in range(FLAGS.views):
            image = f"mc/scene{s:05d}/{p:04d}.jpg"
            _link(work, image, f"mc/{real[(s + p) % len(real)]}")
            partners = [q for q in (p - 3, p - 2, p + 2, p + 3) if 0 <= q < FLAGS.views]
            views.append(ViewRecord(f"scene{s:05d}", image, K, _pose(s, p), 2.0 + 0.01 * p, MC_SIZE[0], MC_SIZE[1],
                                    "mannequin", partners, 500))
        a, b = views[first], views[first + 2]
        pairs.append(PairRecord(a.scene, a.image, b.image, K, K, relative_pose(b.cam_from_world, a.cam_from_world),
                                a.median_depth, b.median_depth, MC_SIZE[0], MC_SIZE[1], "mannequin", 500, 500))
    write_manifest(mc, Manifest("mannequin", pairs, views=views))
    real, K = _real_images(work / "kitti", KITTI_SIZE, FLAGS.real_images, ".png")
    stereo = np.eye(4)
    stereo[0, 3] = -0.54
    records = []
    for i in range(FLAGS.kitti_pairs):
        left, right = f"kitti/drive{i // 1000:03d}/{i:06d}_l.png", f"kitti/drive{i // 1000:03d}/{i:06d}_r.png"
        _link(work, left, f"kitti/{real[i % len(real)]}")
        _link(work, right, f"kitti/{real[(i + 1) % len(real)]}")
        records.append(PairRecord(f"drive{i // 1000:03d}", left, right, K, K, stereo, 12.0, 12.0, KITTI_SIZE[0],
                                  KITTI_SIZE[1], "kitti", 800, 800))
    write_manifest(kitti, Manifest("kitti_eigen_train", records))
    print(f"wrote {len(views)} views ({FLAGS.scenes} scenes) and {len(records)} KITTI pairs in "
          f"{time.monotonic() - started:.0f} s", flush=True)
    return [mc, kitti]


def run_once(work: Path, manifests: list[Path], index: int) -> dict:
    run = work / f"run{index}_{int(time.time())}"
    command = ["rmd-train", f"--manifests={','.join(map(str, manifests))}", f"--model_dir={run}", "--max_steps=1",
               "--height=64", "--width=128", "--batch_size=12", "--encoder_weights=none", "--precision=float32",
               "--loss_jit_compile=false", "--bn_recalibration_batches=0", *FLAGS.train_flags]
    started = time.monotonic()
    done = subprocess.run(command, capture_output=True, text=True)
    wall = time.monotonic() - started
    if done.returncode:
        sys.exit(f"rmd-train failed ({done.returncode}):\n{done.stderr[-3000:]}")
    result = json.loads(done.stdout.strip().splitlines()[-1])
    result["wall_seconds"] = wall
    return result


def main(argv) -> None:
    del argv
    if not FLAGS.work:
        sys.exit("give --work=FOLDER")
    work = Path(FLAGS.work)
    manifests = write_manifests(work)
    print(f"CPU: {cpu_line()}")
    print("| TensorFlow's import + flags (s) | start-up without the import: checks, model, data, step (s) "
          "| first batch (s) | first step, trace included (s) | whole command (s) |")
    print("| --- | --- | --- | --- | --- |")
    for index in range(FLAGS.repeats):
        r = run_once(work, manifests, index)
        without = r["check_seconds"] + r["setup_seconds"]
        print(f"| {r['import_seconds']:.1f} | {without:.1f} | {r['first_batch_seconds']:.1f} "
              f"| {r['first_step_seconds']:.1f} | {r['wall_seconds']:.1f} |", flush=True)


if __name__ == "__main__":
    app.run(main)
