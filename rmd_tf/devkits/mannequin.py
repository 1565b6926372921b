"""Mannequin Challenge camera tracks: one txt file per clip.

Line 1 is the YouTube URL, then one line per frame of 19 numbers: timestamp (µs), fx fy cx cy
normalised by the image width/height, two distortion values (0 in the released data) and the
row-major 3x4 world -> camera pose. The frames themselves are not distributed: each user
extracts them from their own copy of the video.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np

from rmd_tf.devkits.parsing import is_number, parse_numbers, rotation_problem
from rmd_tf.errors import FormatError, InputError
from rmd_tf.fileio import read_text_lines

MANNEQUIN_VALUES_PER_FRAME = 19


@dataclasses.dataclass(frozen=True, eq=False)
class MannequinClip:
    """The camera track of one Mannequin Challenge clip (N frames).

    Attributes:
        url: the YouTube URL of the clip (line 1).
        timestamps_us: frame times in microseconds [N], int64.
        intrinsics_normalised: (fx, fy, cx, cy) divided by width/height [N, 4].
        cam_from_world: world -> camera poses [N, 4, 4].
        distortion: the two distortion values of each frame [N, 2] (kept so they can be checked).
    """

    url: str
    timestamps_us: np.ndarray
    intrinsics_normalised: np.ndarray
    cam_from_world: np.ndarray
    distortion: np.ndarray


def read_mannequin_clip(path: str | os.PathLike) -> MannequinClip:
    """Reads one Mannequin Challenge clip file (blank lines after the URL are skipped).

    Args:
        path: the clip's txt file.

    Returns:
        The clip's URL, timestamps, normalised intrinsics, poses and distortion values.

    Raises:
        FormatError: naming the file and line for a missing URL, a frame line without exactly
            19 numbers, a non-integer timestamp, a non-numeric or non-finite value,
            fx or fy <= 0, or a pose whose rotation is not orthonormal; also for no frames.
    """
    path = Path(path)
    lines = read_text_lines(path)
    url = lines[0].strip() if lines else ""
    if not url or len(url.split()) != 1 or is_number(url):
        raise FormatError(f"{path}:1: line 1 must be the clip's video URL, got {url[:60]!r}")
    frames = [
        _mannequin_frame(line, f"{path}:{number}")
        for number, line in enumerate(lines[1:], start=2)
        if line.strip()
    ]
    if not frames:
        raise FormatError(f"{path}: no frame lines after the URL")
    timestamps, values = zip(*frames)
    values = np.stack(values)
    poses = np.zeros((len(frames), 4, 4))
    poses[:, :3, :] = values[:, 6:].reshape(-1, 3, 4)
    poses[:, 3, 3] = 1.0
    return MannequinClip(
        url=url,
        timestamps_us=np.array(timestamps, dtype=np.int64),
        intrinsics_normalised=values[:, :4],
        cam_from_world=poses,
        distortion=values[:, 4:6],
    )


def mannequin_pixel_intrinsics(normalised: np.ndarray, width: int, height: int) -> np.ndarray:
    """Pixel intrinsics [[W fx, 0, W cx - 0.5], [0, H fy, H cy - 0.5], [0, 0, 1]] of a W x H frame.

    Args:
        normalised: (fx, fy, cx, cy) [4] or [N, 4], as in `MannequinClip.intrinsics_normalised`.
        width, height: size in pixels of the frames extracted from the video.

    Returns:
        K [3, 3] or [N, 3, 3].

    Raises:
        InputError: for a wrong shape or a size that is not positive.
    """
    values = np.asarray(normalised, dtype=np.float64)
    if values.ndim not in (1, 2) or values.shape[-1] != 4:
        raise InputError(f"normalised intrinsics must have shape [4] or [N, 4], got {values.shape}")
    if not (width > 0 and height > 0):
        raise InputError(f"width and height must be positive, got {width}x{height}")
    K = np.zeros(values.shape[:-1] + (3, 3))
    K[..., 0, 0] = width * values[..., 0]
    K[..., 1, 1] = height * values[..., 1]
    # Normalised (cx, cy) are continuous coordinates (0.5 = image centre); an integer pixel is a
    # pixel centre here, so the continuous x = W cx lies at pixel W cx - 0.5.
    K[..., 0, 2] = width * values[..., 2] - 0.5
    K[..., 1, 2] = height * values[..., 3] - 0.5
    K[..., 2, 2] = 1.0
    return K


def _mannequin_frame(line: str, where: str) -> tuple[int, np.ndarray]:
    """(timestamp, the 18 other values) of one frame line."""
    tokens = line.split()
    if len(tokens) != MANNEQUIN_VALUES_PER_FRAME:
        raise FormatError(
            f"{where}: a frame line has {MANNEQUIN_VALUES_PER_FRAME} numbers (timestamp, "
            f"fx fy cx cy, 2 distortion, 12 pose), got {len(tokens)}"
        )
    try:
        timestamp = int(tokens[0])
    except ValueError:
        message = f"timestamp {tokens[0]!r} is not an integer (microseconds)"
        raise FormatError(f"{where}: {message}") from None
    values = parse_numbers(tokens[1:], where)
    if values[0] <= 0 or values[1] <= 0:
        raise FormatError(f"{where}: fx and fy must be > 0, got {values[0]}, {values[1]}")
    problem = rotation_problem(values[6:].reshape(3, 4)[:, :3])
    if problem:
        raise FormatError(f"{where}: pose {problem}")
    return timestamp, values
