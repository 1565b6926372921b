"""The demo's workspace: synthetic raw data as real tools expect it, then the real preprocessing.

    datasets/synthetic_stereo/       KITTI raw layout: one rig per range (a date folder with its
                                     calib_cam_to_cam.txt), left/right PNGs in image_02/image_03
    datasets/synthetic_stereo_gt/    rendered depth of every stereo view (<kind>/<frame>.npy)
    datasets/synthetic_video/        one folder of frames per moving-camera scene (what rmd-sfm reads)
    datasets/synthetic_video_gt/     rendered depth and poses per scene (cameras.json)
    datasets/benchmarks/synthetic_<kind>/{image,depth}/   held-out scenes, folder-benchmark layout
    manifests/stereo/                rmd-kitti on the stereo rigs: calibrated triangulation -> μ
    manifests/video/                 rmd-sfm on the sequences: COLMAP (global mapper) -> poses, μ

The raw data are rendered by `rmd_tf.synthetic` (indoor rooms ≈ 1-10 m, streets ≈ 2-150 m,
textures from scikit-image photographs); the preprocessing runs the same command-line jobs a
user runs on KITTI and on their own videos. Each step is skipped when its output is complete,
so a rerun continues where an interrupted one stopped.
"""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from absl import logging

from rmd_tf import synthetic
from rmd_tf.devkits.kitti_calibration import CAM_TO_CAM, rectified_rig_calibration_text
from rmd_tf.errors import RmdError
from rmd_tf.fileio import write_text_atomic

KINDS = ("indoor", "outdoor")
#: one KITTI "date" (rig) per range: the two rigs have different baselines
RIG_DATES = {"indoor": "2011_01_01", "outdoor": "2011_01_02"}
TEST_SEED_OFFSET = 10_000
VIDEO_SEED_OFFSET = 5_000
DONE_FILE = ".complete"
#: lines kept out of the console (still in the job's log): COLMAP's glog lines, TensorFlow's start-up
NOISE = re.compile(r"[IW]\d{8} |I0000 |.*oneDNN custom operations|WARNING: All log messages before absl")


@dataclasses.dataclass(frozen=True)
class DataSize:
    """How much synthetic data the demo renders, and at what size."""

    stereo_pairs: int = 24  # per range
    sequences: int = 3  # per range
    sequence_frames: int = 10
    test_scenes: int = 6  # per range
    height: int = 192  # rendered (and preprocessed) size
    width: int = 256


def _done(folder: Path) -> bool:
    return (folder / DONE_FILE).is_file()


def _mark_done(folder: Path, info: dict) -> None:
    write_text_atomic(folder / DONE_FILE, json.dumps(info, indent=1))


def _fresh(folder: Path) -> Path:
    """`folder`, emptied: a step that did not finish is redone from scratch."""
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    return folder


def write_stereo_rigs(root: Path, size: DataSize, seed: int) -> dict:
    """Renders `size.stereo_pairs` pairs per range into a KITTI raw tree (one drive per range)."""
    datasets = root / "datasets"
    stereo, truth = datasets / "synthetic_stereo", datasets / "synthetic_stereo_gt"
    if _done(stereo):
        return json.loads((stereo / DONE_FILE).read_text())
    _fresh(stereo)
    _fresh(truth)
    for kind in KINDS:
        date = RIG_DATES[kind]
        drive = f"{date}/{date}_drive_0001_sync"
        for frame in range(size.stereo_pairs):
            pair = synthetic.render_stereo_pair(kind, seed + frame, size.height, size.width)
            name = f"{frame:010d}"
            synthetic.write_kitti_frame(stereo, drive, frame, pair)
            (truth / kind).mkdir(parents=True, exist_ok=True)
            np.save(truth / kind / f"{name}_left.npy", pair.depth1.astype(np.float32))
            np.save(truth / kind / f"{name}_right.npy", pair.depth2.astype(np.float32))
        calibration = rectified_rig_calibration_text(pair.K, pair.baseline, size.width, size.height)
        write_text_atomic(stereo / date / CAM_TO_CAM, calibration)
        logging.info("rendered %d %s stereo pairs", size.stereo_pairs, kind)
    info = {"pairs_per_range": size.stereo_pairs, "rigs": RIG_DATES, "size": [size.height, size.width]}
    _mark_done(stereo, info)
    return info


def write_videos(root: Path, size: DataSize, seed: int) -> dict:
    """Renders `size.sequences` moving-camera scenes per range: frames for rmd-sfm, ground truth beside."""
    datasets = root / "datasets"
    videos, truth = datasets / "synthetic_video", datasets / "synthetic_video_gt"
    if _done(videos):
        return json.loads((videos / DONE_FILE).read_text())
    _fresh(videos)
    _fresh(truth)
    K = None
    for kind in KINDS:
        for number in range(size.sequences):
            scene_seed = seed + VIDEO_SEED_OFFSET + number
            sequence = synthetic.render_sequence(kind, scene_seed, size.sequence_frames, size.height, size.width)
            scene = f"{kind}_{scene_seed}"
            synthetic.write_sequence(truth / scene, sequence)
            shutil.copytree(truth / scene / "images", videos / scene)
            K = sequence.K
        logging.info("rendered %d %s sequences of %d frames", size.sequences, kind, size.sequence_frames)
    info = {"scenes_per_range": size.sequences, "frames": size.sequence_frames,
            "intrinsics": [K[0, 0], K[1, 1], K[0, 2], K[1, 2]], "size": [size.height, size.width]}
    _mark_done(videos, info)
    return info


def write_test_scenes(root: Path, size: DataSize, seed: int) -> dict[str, Path]:
    """Held-out scenes (other seeds than training) per range, as folder benchmarks."""
    folders = {}
    for kind in KINDS:
        folder = root / "datasets" / "benchmarks" / f"synthetic_{kind}"
        folders[kind] = folder
        if _done(folder):
            continue
        _fresh(folder)
        (folder / "depth").mkdir()
        for number in range(size.test_scenes):
            scene_seed = seed + TEST_SEED_OFFSET + number
            pair = synthetic.render_stereo_pair(kind, scene_seed, size.height, size.width)
            synthetic.write_png(folder / "image" / f"{kind}_{scene_seed}.png", pair.image1)
            np.save(folder / "depth" / f"{kind}_{scene_seed}.npy", pair.depth1.astype(np.float32))
        K = pair.K
        (folder / "intrinsics.txt").write_text(f"{K[0, 0]} {K[1, 1]} {K[0, 2]} {K[1, 2]}\n")
        _mark_done(folder, {"scenes": size.test_scenes})
    return folders


def _run_job(module: str, args: list[str], log_path: Path) -> None:
    """Runs a preprocessing job's command line; its output goes to the console and `log_path`."""
    command = [sys.executable, "-m", module, *args]
    logging.info("running %s", " ".join(["python", "-m", module, *args]))
    with open(log_path, "w", encoding="utf-8") as log:
        process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        for line in process.stdout:
            log.write(line)
            if not NOISE.match(line):
                sys.stderr.write(f"  | {line}")
        code = process.wait()
    if code not in (0, 1):  # 1: some scenes failed, which report.json records
        raise RmdError(f"{module} failed with exit status {code}; its log is {log_path}")


def preprocess(root: Path, video_info: dict) -> dict[str, Path]:
    """rmd-kitti on the stereo rigs and rmd-sfm on the sequences; returns the two manifests."""
    manifests = root / "manifests"
    manifests.mkdir(parents=True, exist_ok=True)
    stereo_out, video_out = manifests / "stereo", manifests / "video"
    datasets = root / "datasets"
    start = time.monotonic()
    # The demo's jobs are a few small scenes: Beam's start-up and a process per unit would cost
    # more than two workers save, so they run inline (--num_workers=0), all cores per scene.
    _run_job("preprocess.kitti", [f"--kitti_root={datasets / 'synthetic_stereo'}", f"--output_dir={stereo_out}",
                                  "--dataset=synthetic_stereo", "--num_workers=0"], manifests / "stereo.log")
    fx, fy, cx, cy = video_info["intrinsics"]
    _run_job("preprocess.sfm", [f"--input_dir={datasets / 'synthetic_video'}", f"--output_dir={video_out}",
                                f"--intrinsics={fx},{fy},{cx},{cy}", "--dataset=sfm", "--matcher=exhaustive",
                                "--num_workers=0"],
             manifests / "video.log")
    logging.info("preprocessing took %.0f s", time.monotonic() - start)
    paths = {"stereo": stereo_out / "manifest.json", "video": video_out / "manifest.json"}
    for name, path in paths.items():
        if not path.is_file():
            raise RmdError(f"the {name} preprocessing wrote no manifest ({path}); see {path.parent}/report.json")
    return paths


def preprocessing_summary(root: Path) -> dict:
    """What preprocessing achieved, checked against the rendered ground truth.

    Stereo: μ (median of the triangulated points) against the median rendered depth at
    all pixels, per image. SfM: COLMAP's units are arbitrary, so per scene the spread
    (coefficient of variation) of μ / median rendered depth across frames shows whether
    μ is consistent within the scene.
    """
    summary = {}
    for name in ("stereo", "video"):
        report = json.loads((root / "manifests" / name / "report.json").read_text())
        summary[name] = {key: report[key] for key in ("scenes", "scenes_done", "images", "images_used")}
    stereo = json.loads((root / "manifests" / "stereo" / "manifest.json").read_text())["pairs"]
    ratios = []
    for record in stereo:
        kind = "indoor" if RIG_DATES["indoor"] in record["image1"] else "outdoor"
        frame = Path(record["image1"]).stem
        truth = np.load(root / "datasets" / "synthetic_stereo_gt" / kind / f"{frame}_left.npy")
        ratios.append(record["median_depth1"] / float(np.median(truth)))
    if ratios:
        summary["stereo"]["mu_over_dense_median"] = [float(np.min(ratios)), float(np.median(ratios)),
                                                     float(np.max(ratios))]
    spreads = {}
    video = json.loads((root / "manifests" / "video" / "manifest.json").read_text())["pairs"]
    for scene in sorted({r["scene"] for r in video}):
        truth_dir = root / "datasets" / "synthetic_video_gt" / scene / "depths"
        per_frame = {}
        for record in (r for r in video if r["scene"] == scene):
            for key, mu in (("image1", record["median_depth1"]), ("image2", record["median_depth2"])):
                stem = Path(record[key]).stem
                per_frame[stem] = mu / float(np.median(np.load(truth_dir / f"{stem}.npy")))
        values = np.array(list(per_frame.values()))
        spreads[scene] = float(values.std() / values.mean())
    summary["video"]["mu_ratio_cv_per_scene"] = spreads
    return summary
