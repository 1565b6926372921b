"""A small workspace holding a good copy of every kind of file the tools read, and the damages done
to one file of it (tests/fuzz/test_damaged_files.py).

    <root>/run/        a training run: flags.json, checkpoints/ (a Relative DepthNet at 64 x 64)
    <root>/export/     an rmd-export SavedModel (the serving wrapper around a one-layer network)
    <root>/onnx/, <root>/tflite/   the same network exported as ONNX and TFLite (rmd-export --format)
    <root>/photos/     a.png, b.jpg;  <root>/sparse/a.npy  sparse depth for a.png
    <root>/data/       a synthetic stereo manifest and its images
    <root>/bench/      one data folder per benchmark: folder, nyu, make3d, tum, kitti_eigen
    <root>/mannequin/  a released-poses clip and its frames
    <root>/flags.txt   a flag file
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import h5py
import numpy as np
import scipy.io

IMAGE_H, IMAGE_W = 24, 32
TUM_SEQUENCE = "rgbd_dataset_freiburg3_walking_xyz"
KITTI_DRIVE = "2011_09_26/2011_09_26_drive_0002_sync"
KITTI_FRAME = "0000000069"
#: the damages: keep the first half (less a byte), random bytes of the same length, a valid
#: header with random bytes after it, a file of another type (JSON for an image, a PNG otherwise)
DAMAGES = ("truncated", "random", "garbage_after_header", "wrong_type")
HEADER_BYTES = 128  # a MAT-file v5 header; HDF5's superblock and PNG's first chunks fit too


def damaged(path: Path, damage: str) -> None:
    """Replaces `path` by its damaged version (a new file: a hard link to the good copy stays good)."""
    data = path.read_bytes()
    rng = np.random.default_rng(len(data))
    noise = rng.integers(0, 256, max(len(data), 64), dtype=np.uint8).tobytes()
    if damage == "truncated":
        new = data[: max(1, len(data) // 2 - 1)]
    elif damage == "random":
        new = noise[: max(len(data), 64)]
    elif damage == "garbage_after_header":
        keep = min(HEADER_BYTES, len(data) // 2)
        new = data[:keep] + noise[keep: max(len(data), 64)]
    elif damage == "wrong_type":
        if path.suffix.lower() in (".png", ".jpg", ".jpeg"):
            new = json.dumps({"format": "rmd_tf.manifest", "pairs": []}).encode()
        else:
            new = cv2.imencode(".png", np.full((8, 8, 3), 128, np.uint8))[1].tobytes()
    elif damage == "names_a_missing_checkpoint":
        new = b'model_checkpoint_path: "ckpt-9"\nall_model_checkpoint_paths: "ckpt-9"\n'
    elif damage == "other_aspect_ratio":  # a 10 x 10 depth map for the folder benchmark's 24 x 32 image
        np.save(path.with_suffix(".tmp.npy"), np.full((10, 10), 3.0, np.float32))
        new = path.with_suffix(".tmp.npy").read_bytes()
        path.with_suffix(".tmp.npy").unlink()
    else:
        raise ValueError(f"unknown damage {damage!r}")
    path.unlink()
    path.write_bytes(new)


def image(seed: int, shape=(IMAGE_H, IMAGE_W)) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (*shape, 3), dtype=np.uint8)


def depth(seed: int, shape=(IMAGE_H, IMAGE_W)) -> np.ndarray:
    return np.random.default_rng(seed).uniform(1.0, 9.0, shape).astype(np.float32)


def write_image(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1]))


def write_models(root: Path) -> None:
    """run/ (Relative DepthNet at 64 x 64, one checkpoint), export/ (a served one-layer network) and
    onnx/, tflite/ (the same network as rmd-export's ONNX and TFLite exports)."""
    import keras
    import tensorflow as tf

    from rmd_tf.config_flags import override
    from rmd_tf.export.saved_model import export_saved_model
    from rmd_tf.model import build_relative_depthnet
    from rmd_tf.run_dir import RunDir
    from rmd_tf.train.config import TrainConfig, write_run_config

    keras.utils.set_random_seed(5)
    run = RunDir(root / "run")
    write_run_config(run, override(TrainConfig(), height=64, width=64, manifests=[str(root / "data/manifest.json")],
                                   encoder_weights="none"))
    model = build_relative_depthnet((64, 64))
    tf.train.CheckpointManager(tf.train.Checkpoint(model=model), str(run.checkpoints), 1).save(1)
    images = keras.Input((32, 32, 3))
    log_depth = keras.layers.Conv2D(1, 3, padding="same", name="log_depth")(images)
    network = keras.Model(images, [log_depth, log_depth])  # called as the DepthNet: a list, D_rel first
    export_saved_model(network, root / "export", 32, 32)
    from rmd_tf.export.deploy import export_fixed_size

    for model_format in ("onnx", "tflite"):
        export_fixed_size(network, root / model_format, 32, 32, model_format)


def write_inputs(root: Path) -> None:
    """photos/, sparse/, data/ (a manifest), mannequin/ and flags.txt."""
    from rmd_tf.synthetic import write_stereo_dataset

    write_image(root / "photos" / "a.png", image(1))
    write_image(root / "photos" / "b.jpg", image(2))
    sparse = np.zeros((IMAGE_H, IMAGE_W), np.float32)
    sparse[::4, ::4] = 2.5
    (root / "sparse").mkdir()
    np.save(root / "sparse" / "a.npy", sparse)
    write_stereo_dataset(root / "data", "indoor", [0], 64, 64)
    clip = root / "mannequin" / "clips" / "clip_a.txt"
    clip.parent.mkdir(parents=True)
    lines = ["https://www.youtube.com/watch?v=xxxxxxxxxxx"]
    for index in range(3):
        stamp = 33366667 * (index + 1)
        lines.append(f"{stamp} 0.5 0.9 0.5 0.5 0 0 1 0 0 {0.1 * index} 0 1 0 0 0 0 1 0")
        write_image(root / "mannequin" / "frames" / "clip_a" / f"{stamp}.png", image(10 + index, (48, 64)))
    clip.write_text("\n".join(lines) + "\n")
    (root / "flags.txt").write_text("--batch_size=2\n")


def write_benchmarks(root: Path) -> None:
    """bench/<key>/ for folder, nyu, make3d, tum and kitti_eigen, each evaluating cleanly."""
    bench = root / "bench"
    folder = bench / "folder"
    for stem, seed in (("a", 1), ("b", 2), ("c", 3)):
        write_image(folder / "image" / f"{stem}.png", image(seed))
    (folder / "depth").mkdir()
    np.save(folder / "depth" / "a.npy", depth(1))
    assert cv2.imwrite(str(folder / "depth" / "b.png"), np.round(depth(2) * 1000).astype(np.uint16))
    from rmd_tf.image_io import pfm_bytes

    (folder / "depth" / "c.pfm").write_bytes(pfm_bytes(depth(3, (IMAGE_H // 2, IMAGE_W // 2))))
    (folder / "intrinsics.txt").write_text("30 30 15.5 11.5\n")

    nyu = bench / "nyu"
    nyu.mkdir(parents=True)
    with h5py.File(nyu / "nyu_depth_v2_labeled.mat", "w") as labeled:
        labeled["images"] = image(4, (480, 640)).transpose(2, 1, 0)[None]
        labeled["depths"] = depth(4, (480, 640)).T[None]
    scipy.io.savemat(nyu / "splits.mat", {"testNdxs": np.array([[1.0]]), "trainNdxs": np.array([[1.0]])})

    make3d = bench / "make3d"
    write_image(make3d / "Test134" / "img-op1.jpg", image(5, (60, 40)))
    grid = np.zeros((55, 305, 4))
    grid[:, :, 3] = np.random.default_rng(5).uniform(2.0, 60.0, (55, 305))
    (make3d / "Gridlaserdata").mkdir()
    scipy.io.savemat(make3d / "Gridlaserdata" / "depth_sph_corr-op1.mat", {"Position3DGrid": grid})

    tum = bench / "tum" / TUM_SEQUENCE
    write_image(tum / "rgb" / "1.000000.png", image(6))
    (tum / "depth").mkdir()
    assert cv2.imwrite(str(tum / "depth" / "1.001000.png"), np.round(depth(6) * 5000).astype(np.uint16))
    (tum / "rgb.txt").write_text("# colour images\n1.000000 rgb/1.000000.png\n")
    (tum / "depth.txt").write_text("# depth maps\n1.001000 depth/1.001000.png\n")
    write_kitti(bench / "kitti_eigen")


def write_kitti(root: Path) -> None:
    """A raw root of one frame at 128 x 40: calibration, both images, a Velodyne scan, the split file."""
    date = root / KITTI_DRIVE.split("/")[0]
    date.mkdir(parents=True)
    (date / "calib_cam_to_cam.txt").write_text(
        "calib_time: 09-Jan-2012 13:57:47\ncorner_dist: 9.950000e-02\nS_rect_02: 1.280000e+02 4.000000e+01\n"
        "R_rect_00: 1 0 0 0 1 0 0 0 1\nP_rect_02: 60 0 64 0 0 60 20 0 0 0 1 0\n"
        "P_rect_03: 60 0 64 -32.4 0 60 20 0 0 0 1 0\n")
    (date / "calib_velo_to_cam.txt").write_text(
        "calib_time: 15-Mar-2012 11:37:16\n"
        "R: 7.533745e-03 -9.999714e-01 -6.166020e-04 1.480249e-02 7.280733e-04 -9.998902e-01 "
        "9.998621e-01 7.523790e-03 1.480755e-02\nT: -4.069766e-03 -7.631618e-02 -2.717806e-01\n")
    drive = root / KITTI_DRIVE
    for camera in (2, 3):
        write_image(drive / f"image_0{camera}" / "data" / f"{KITTI_FRAME}.png", image(7 + camera, (40, 128)))
    rng = np.random.default_rng(7)
    points = np.stack([rng.uniform(5, 40, 4000), rng.uniform(-5, 5, 4000), rng.uniform(-1.6, 0.5, 4000),
                       rng.uniform(0, 1, 4000)], axis=1).astype("<f4")
    scan = drive / "velodyne_points" / "data" / f"{KITTI_FRAME}.bin"
    scan.parent.mkdir(parents=True)
    points.tofile(scan)
    (root / "eigen_test_files.txt").write_text(f"{KITTI_DRIVE} {int(KITTI_FRAME)} l\n")


def write_workspace(root: Path) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    write_inputs(root)
    write_benchmarks(root)
    write_models(root)
    return root
