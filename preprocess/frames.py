"""Frames of a scene (image folders and videos, read by `rmd_tf.devkits.frames`) copied into the
workspace at a working size."""

from __future__ import annotations

import shutil
from pathlib import Path, PurePosixPath

import cv2
import numpy as np

from preprocess import storage
from rmd_tf.devkits.frames import IMAGE_SUFFIXES, VIDEO_SUFFIXES, image_files, is_video, read_bgr, video_frames
from rmd_tf.errors import FormatError


def find_scenes(input_dir: str | Path) -> dict[str, Path | str]:
    """Scene name -> folder of frames or video file (a str for a remote `input_dir`).

    Each sub-folder holding images and each video file is a scene; a folder
    that holds images itself is one scene named after it.
    """
    if storage.is_remote(input_dir):
        return _find_remote_scenes(input_dir)
    input_dir = Path(input_dir)
    if not input_dir.is_dir():
        raise FormatError(f"{input_dir}: input folder does not exist")
    if image_files(input_dir):
        return {input_dir.name: input_dir}
    scenes = {}
    for entry in sorted(input_dir.iterdir()):
        if entry.is_dir() and image_files(entry):
            scenes[entry.name] = entry
        elif is_video(entry):
            scenes[entry.stem] = entry
    return scenes


def _find_remote_scenes(input_dir: str) -> dict[str, str]:
    """`find_scenes` for a bucket, from the names of the files under `input_dir`."""
    storage.require_dir(input_dir, "input folder")
    files = storage.list_files(input_dir)
    top = [f for f in files if "/" not in f]
    if any(PurePosixPath(f).suffix.lower() in IMAGE_SUFFIXES for f in top):
        return {storage.name(input_dir): input_dir}
    scenes = {}
    for file in files:
        path = PurePosixPath(file)
        if len(path.parts) == 1 and path.suffix.lower() in VIDEO_SUFFIXES:
            scenes[path.stem] = storage.join(input_dir, file)
        elif len(path.parts) == 2 and path.suffix.lower() in IMAGE_SUFFIXES:
            scenes.setdefault(path.parts[0], storage.join(input_dir, path.parts[0]))
    return dict(sorted(scenes.items()))


def working_scale(width: int, height: int, max_size: int) -> float:
    """Factor that brings the longer side to at most `max_size` (1 when it already is; 0: keep)."""
    if max_size <= 0:
        return 1.0
    return min(1.0, max_size / max(width, height))


def _resize(image: np.ndarray, scale: float) -> np.ndarray:
    if scale == 1.0:
        return image
    size = (round(image.shape[1] * scale), round(image.shape[0] * scale))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def copy_frames(source: Path, destination: Path, max_size: int, fps: float) -> tuple[list[str], float]:
    """Writes the scene's frames into `destination`, scaled to the working size.

    Image files that need no scaling are copied byte for byte under their own
    names (an imported COLMAP model refers to them by name); everything else is
    written as PNG.

    Returns:
        The written file names in order, and the scale factor applied (the same
        for every frame; the first frame decides it).
    """
    destination.mkdir(parents=True, exist_ok=True)
    if is_video(source):
        frames = ((f"{index:06d}.png", frame) for index, frame in video_frames(source, fps))
    else:
        frames = ((path.name, path) for path in image_files(source))
    names, scale = [], None
    for name, frame in frames:
        if isinstance(frame, Path):
            path, frame = frame, read_bgr(frame)
        else:
            path = None
        if scale is None:
            scale = working_scale(frame.shape[1], frame.shape[0], max_size)
        if path is not None and scale == 1.0:
            shutil.copyfile(path, destination / name)
        else:
            name = f"{Path(name).stem}.png"
            if not cv2.imwrite(str(destination / name), _resize(frame, scale)):
                raise FormatError(f"{destination / name}: cannot write the frame")
        names.append(name)
    if not names:
        raise FormatError(f"{source}: no frames")
    return names, scale
