"""Rendered views on disk: PNG images, float32 depth and cameras.json, ready for COLMAP; a
sequence also as a Mannequin Challenge clip (the released txt format plus extracted frames)."""

from __future__ import annotations

import errno
import json
from pathlib import Path

import cv2
import numpy as np

from rmd_tf.devkits import kitti
from rmd_tf.synthetic.render import Sequence, StereoPair


def write_stereo_pair(directory: str | Path, pair: StereoPair) -> Path:
    """Writes a stereo pair as images/left.png, images/right.png, depths/*.npy, cameras.json.

    Args:
        directory: created if missing.
        pair: from `render_stereo_pair`.

    Returns:
        The path of cameras.json (format: see `_write_views`).
    """
    return _write_views(
        Path(directory),
        names=("left", "right"),
        images=(pair.image1, pair.image2),
        depths=(pair.depth1, pair.depth2),
        K=pair.K,
        cam_from_world=(pair.cam_from_world1, pair.cam_from_world2),
        metadata={
            "capture": "stereo", "kind": pair.kind, "seed": pair.seed, "baseline": pair.baseline,
        },
    )


def write_sequence(directory: str | Path, sequence: Sequence) -> Path:
    """Writes a sequence as images/000000.png ..., depths/000000.npy ..., cameras.json.

    Measured with pycolmap 4.2.1 on 12-frame 320x240 sequences (PINHOLE, the
    intrinsics given): `global_mapping` recovered every tested scene, while
    `incremental_mapping` with default options found no initial pair in some
    outdoor ones and converged to wrong poses.

    Args:
        directory: created if missing.
        sequence: from `render_sequence`.

    Returns:
        The path of cameras.json (format: see `_write_views`).
    """
    return _write_views(
        Path(directory),
        names=tuple(f"{i:06d}" for i in range(len(sequence.images))),
        images=tuple(sequence.images),
        depths=tuple(sequence.depths),
        K=sequence.K,
        cam_from_world=tuple(sequence.cam_from_world),
        metadata={"capture": "sequence", "kind": sequence.kind, "seed": sequence.seed,
                  "radial_k1": sequence.radial_k1},
    )


#: microseconds between frames of a written Mannequin Challenge clip (30000/1001 frames per second)
MANNEQUIN_FRAME_INTERVAL_US = 33_366_667


def write_png(path: str | Path, image: np.ndarray) -> Path:
    """Writes a float RGB image [H, W, 3] in [0, 1] as an 8-bit PNG (folders created); returns the path.

    Raises:
        OSError: naming the file, when OpenCV could not write it.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    pixels = np.round(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8)
    if not cv2.imwrite(str(path), cv2.cvtColor(pixels, cv2.COLOR_RGB2BGR)):
        raise OSError(errno.EIO, "could not write the image", str(path))
    return path


def write_kitti_frame(root: str | Path, drive: str, frame: int, pair: StereoPair) -> None:
    """Writes a stereo pair as frame `frame` of KITTI raw drive `drive` ('<date>/<date>_drive_NNNN_sync')
    under `root`: the left view into image_02, the right into image_03, as PNGs."""
    for camera, image in ((kitti.LEFT_CAMERA, pair.image1), (kitti.RIGHT_CAMERA, pair.image2)):
        write_png(Path(root) / kitti.frame_path(drive, kitti.image_folder(camera), frame, ".png"), image)


def mannequin_clip_text(sequence: Sequence, url: str = "https://www.youtube.com/watch?v=synthetic") -> str:
    """The sequence's cameras in the released Mannequin Challenge txt format (`rmd_tf.devkits.mannequin`).

    Frame i has timestamp i * MANNEQUIN_FRAME_INTERVAL_US, its intrinsics normalised by the
    image size (the principal point as continuous coordinates, (c + 0.5) / size), zero
    distortion (as the released clips; a distorted sequence's `radial_k1` is not written) and its
    world -> camera pose [3, 4].
    """
    height, width = sequence.images.shape[1:3]
    K = sequence.K
    intrinsics = [K[0, 0] / width, K[1, 1] / height, (K[0, 2] + 0.5) / width, (K[1, 2] + 0.5) / height]
    lines = [url]
    for index, pose in enumerate(sequence.cam_from_world):
        values = [*intrinsics, 0.0, 0.0, *np.asarray(pose)[:3].ravel()]
        lines.append(" ".join([str(index * MANNEQUIN_FRAME_INTERVAL_US), *(repr(float(v)) for v in values)]))
    return "\n".join(lines) + "\n"


def write_mannequin_clip(clips_dir: str | Path, frames_dir: str | Path, name: str, sequence: Sequence) -> Path:
    """Writes a sequence as clip `name` the way `rmd-mannequin` reads one.

    Args:
        clips_dir: gets <name>.txt (`mannequin_clip_text`); created if missing.
        frames_dir: gets <name>/<timestamp>.png, one extracted frame per txt line.
        name: the clip's name.
        sequence: from `render_sequence`.

    Returns:
        The clip's txt file.
    """
    clips_dir, frames_dir = Path(clips_dir), Path(frames_dir)
    clips_dir.mkdir(parents=True, exist_ok=True)
    for index, image in enumerate(sequence.images):
        write_png(frames_dir / name / f"{index * MANNEQUIN_FRAME_INTERVAL_US}.png", image)
    path = clips_dir / f"{name}.txt"
    path.write_text(mannequin_clip_text(sequence))
    return path


def _write_views(
    directory: Path, names, images, depths, K: np.ndarray, cam_from_world, metadata: dict
) -> Path:
    """Writes views and their ground truth; images/ holds only images, ready for COLMAP.

    cameras.json holds the metadata plus "height", "width", "K" (this project's
    convention, integer = pixel centre), "colmap_pinhole_params" [fx, fy, cx, cy]
    (COLMAP puts the top-left pixel centre at (0.5, 0.5), so cx, cy are 0.5 larger)
    and "frames": a list of {"image", "depth" (paths relative to `directory`),
    "cam_from_world" [4, 4] (world -> camera)}. Depth files are float32 [H, W]
    z-depth in metres.
    """
    (directory / "images").mkdir(parents=True, exist_ok=True)
    (directory / "depths").mkdir(parents=True, exist_ok=True)
    frames = []
    for name, image, depth, pose in zip(names, images, depths, cam_from_world):
        image_path, depth_path = f"images/{name}.png", f"depths/{name}.npy"
        write_png(directory / image_path, image)
        np.save(directory / depth_path, np.asarray(depth, np.float32))
        frames.append(
            {"image": image_path, "depth": depth_path, "cam_from_world": np.asarray(pose).tolist()}
        )
    height, width = np.shape(images[0])[:2]
    cameras = dict(metadata)
    cameras.update(
        height=int(height),
        width=int(width),
        K=np.asarray(K).tolist(),
        colmap_pinhole_params=[
            float(K[0, 0]), float(K[1, 1]), float(K[0, 2]) + 0.5, float(K[1, 2]) + 0.5
        ],
        frames=frames,
    )
    path = directory / "cameras.json"
    path.write_text(json.dumps(cameras, indent=2))
    return path
