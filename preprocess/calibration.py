"""Parsers for KITTI raw calibration files and Mannequin Challenge clip files (NumPy only).

KITTI raw (`calib_cam_to_cam.txt`, `calib_velo_to_cam.txt`): one `KEY: numbers...` per line,
except `calib_time: 09-Jan-2012 13:57:47`. The rectified projection of camera i is
P_rect_0i = K [I | t_i]: it maps points in the rectified camera-0 frame (after R_rect_00)
to pixels of image i, so t_i = K^-1 P_rect_0i[:, 3] is where that frame's origin lies in
camera i. Pixel coordinates follow `rmd_tf.geometry` (integer = pixel centre).

Mannequin Challenge (one txt per clip): line 1 the YouTube URL, then one line per frame of
19 numbers: timestamp (µs), fx fy cx cy normalised by the image width/height, two distortion
values (0 in the released data) and the row-major 3x4 world -> camera pose.
"""

from __future__ import annotations

import dataclasses
import os
import re
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from rmd_tf.errors import FormatError, InputError
from rmd_tf.fileio import read_text_lines
from rmd_tf.geometry import pose_matrix

# Largest accepted max |R^T R - I| of a rotation read from a file (values have ~7 digits).
ROTATION_TOLERANCE = 1e-3
MANNEQUIN_VALUES_PER_FRAME = 19

_KITTI_KEY = re.compile(r"[A-Za-z][A-Za-z0-9_]*")
# How many numbers each known KITTI key has, so a wrong count is reported with its line.
_KITTI_COUNTS = (
    (re.compile(r"corner_dist"), 1),
    (re.compile(r"S(_rect)?_\d\d"), 2),
    (re.compile(r"(K|R|R_rect)_\d\d|R"), 9),
    (re.compile(r"D_\d\d"), 5),
    (re.compile(r"T(_\d\d)?"), 3),
    (re.compile(r"P_rect_\d\d"), 12),
    (re.compile(r"delta_[fc]"), 2),
)


@dataclasses.dataclass(frozen=True, eq=False)
class KittiStereo:
    """The rectified left (image_02) / right (image_03) colour camera pair of a KITTI drive day.

    Attributes:
        K_left, K_right: pixel intrinsics [3, 3] of the rectified images.
        baseline: B = (P2[0, 3] - P3[0, 3]) / P2[0, 0] in metres (≈ 0.54).
        T_right_from_left: [4, 4] identity rotation, translation t_3 - t_2 (see
            `kitti_stereo_calibration`); maps left-camera points to the right camera.
        image_size: (width, height) of the rectified images, from S_rect_02.
    """

    K_left: np.ndarray
    K_right: np.ndarray
    baseline: float
    T_right_from_left: np.ndarray
    image_size: tuple[int, int]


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


# --------------------------------------------------------------------- KITTI
def read_kitti_calib(path: str | os.PathLike) -> dict[str, np.ndarray | str]:
    """Reads a KITTI raw calibration file into {key: float64 values [n]}, `calib_time` as a str.

    Blank lines are skipped. Keys KITTI documents must have their usual number of values.

    Raises:
        FormatError: naming the file and line for a line that is not `KEY: numbers`, a
            non-finite or non-numeric value, a wrong count, a duplicate key, or an empty file.
    """
    path = Path(path)
    values: dict[str, np.ndarray | str] = {}
    for number, line in enumerate(_read_lines(path), start=1):
        text = line.strip()
        if not text:
            continue
        key, colon, rest = text.partition(":")
        where = f"{path}:{number}"
        if not colon or not _KITTI_KEY.fullmatch(key.strip()):
            raise FormatError(f"{where}: expected 'KEY: values', got {text[:60]!r}")
        key = key.strip()
        if key in values:
            raise FormatError(f"{where}: duplicate key {key!r}")
        if key == "calib_time":
            values[key] = rest.strip()
            continue
        numbers = _parse_numbers(rest.split(), f"{where}: {key}")
        expected = _kitti_count(key)
        if expected is not None and numbers.size != expected:
            raise FormatError(f"{where}: {key} needs {expected} numbers, got {numbers.size}")
        values[key] = numbers
    if not values:
        raise FormatError(f"{path}: no calibration entries")
    return values


def kitti_stereo_calibration(
    cam_to_cam: Mapping[str, np.ndarray | str], source: str | os.PathLike | None = None
) -> KittiStereo:
    """The rectified stereo pair image_02 (left) / image_03 (right) from `calib_cam_to_cam.txt`.

    P_rect_0i = K_i [I | t_i] with t_i = K_i^-1 P_rect_0i[:, 3]. The offsets t_i have small
    non-zero y and z parts (P[1, 3], P[2, 3]); for 2011_09_26, t_3 - t_2 = (-0.53271,
    0.00275, -0.000016) m. `T_right_from_left` keeps them (translation t_3 - t_2, identity
    rotation), so warping with it reproduces P_rect_03 exactly, and left-image depth is the
    z that P_rect_02 gives (as the Velodyne ground truth uses). Its x part equals -baseline to
    ~1e-5 m; `baseline` is the usual x-only value for disparity <-> depth.

    Args:
        cam_to_cam: what `read_kitti_calib` returned for `calib_cam_to_cam.txt`.
        source: the file name, used in error messages.

    Raises:
        FormatError: for a missing key or wrong count (naming the key), intrinsics that are
            not upper triangular, a pair that is not rectified or has the right camera not
            to the right.
    """
    where = f"{source}: " if source is not None else ""
    P2 = _kitti_array(cam_to_cam, "P_rect_02", (3, 4), where)
    P3 = _kitti_array(cam_to_cam, "P_rect_03", (3, 4), where)
    width, height = _kitti_array(cam_to_cam, "S_rect_02", (2,), where)
    K_left, K_right = P2[:, :3].copy(), P3[:, :3].copy()
    for key, K in (("P_rect_02", K_left), ("P_rect_03", K_right)):
        if K[1, 0] != 0 or np.any(K[2] != [0.0, 0.0, 1.0]) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise FormatError(f"{where}{key}[:, :3] is not an intrinsics matrix: {K.tolist()}")
    # Rows line up only if both rectified cameras share fy and cy; the baseline needs one fx.
    shared = ([0, 1, 1], [0, 1, 2])  # fx, fy, cy
    if not np.allclose(K_left[shared], K_right[shared], rtol=1e-9, atol=0):
        raise FormatError(f"{where}P_rect_02 and P_rect_03 differ in fx, fy or cy: not rectified")
    baseline = float((P2[0, 3] - P3[0, 3]) / P2[0, 0])
    if not baseline > 0:
        raise FormatError(f"{where}baseline {baseline} m <= 0: image_03 is not right of image_02")
    if width != int(width) or height != int(height) or width <= 0 or height <= 0:
        raise FormatError(f"{where}S_rect_02 must be two positive integers, got {[width, height]}")
    translation = np.linalg.solve(K_right, P3[:, 3]) - np.linalg.solve(K_left, P2[:, 3])
    return KittiStereo(
        K_left=K_left,
        K_right=K_right,
        baseline=baseline,
        T_right_from_left=pose_matrix(np.eye(3), translation),
        image_size=(int(width), int(height)),
    )


def read_kitti_stereo(path: str | os.PathLike) -> KittiStereo:
    """`kitti_stereo_calibration` of the file at `path` (errors name the file)."""
    return kitti_stereo_calibration(read_kitti_calib(path), source=path)


def read_kitti_velo_to_cam(path: str | os.PathLike) -> np.ndarray:
    """T_cam0_from_velo [4, 4] from `calib_velo_to_cam.txt` (`R:` 9 values row-major, `T:` 3).

    It maps Velodyne points to the unrectified camera-0 frame; R_rect_00 and P_rect_0i follow.

    Raises:
        FormatError: naming the file for a missing `R` or `T`, or an R that is not a rotation.
    """
    values = read_kitti_calib(path)
    rotation = _kitti_array(values, "R", (3, 3), f"{path}: ")
    translation = _kitti_array(values, "T", (3,), f"{path}: ")
    problem = _rotation_problem(rotation)
    if problem:
        raise FormatError(f"{path}: R {problem}")
    return pose_matrix(rotation, translation)


def _kitti_count(key: str) -> int | None:
    for pattern, count in _KITTI_COUNTS:
        if pattern.fullmatch(key):
            return count
    return None


def _kitti_array(
    values: Mapping[str, np.ndarray | str], key: str, shape: tuple[int, ...], where: str
) -> np.ndarray:
    if key not in values:
        found = ", ".join(sorted(values)) or "none"
        raise FormatError(f"{where}missing key {key!r} (found: {found})")
    value = values[key]
    size = int(np.prod(shape))
    if isinstance(value, str) or np.size(value) != size:
        raise FormatError(f"{where}{key} needs {size} numbers, got {value!r}")
    return np.asarray(value, dtype=np.float64).reshape(shape)


# -------------------------------------------------------- Mannequin Challenge
def read_mannequin_clip(path: str | os.PathLike) -> MannequinClip:
    """Reads one Mannequin Challenge clip file (blank lines after the URL are skipped).

    Raises:
        FormatError: naming the file and line for a missing URL, a frame line without exactly
            19 numbers, a non-integer timestamp, a non-numeric or non-finite value,
            fx or fy <= 0, or a pose whose rotation is not orthonormal; also for no frames.
    """
    path = Path(path)
    lines = _read_lines(path)
    url = lines[0].strip() if lines else ""
    if not url or len(url.split()) != 1 or _is_number(url):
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
    values = _parse_numbers(tokens[1:], where)
    if values[0] <= 0 or values[1] <= 0:
        raise FormatError(f"{where}: fx and fy must be > 0, got {values[0]}, {values[1]}")
    problem = _rotation_problem(values[6:].reshape(3, 4)[:, :3])
    if problem:
        raise FormatError(f"{where}: pose {problem}")
    return timestamp, values


# ------------------------------------------------------------------- shared
def _read_lines(path: Path) -> list[str]:
    return read_text_lines(path)


def _parse_numbers(tokens: list[str], where: str) -> np.ndarray:
    if not tokens:
        raise FormatError(f"{where}: no values")
    numbers = []
    for token in tokens:
        try:
            numbers.append(float(token))
        except ValueError:
            raise FormatError(f"{where}: {token!r} is not a number") from None
    numbers = np.array(numbers, dtype=np.float64)
    if not np.all(np.isfinite(numbers)):
        raise FormatError(f"{where}: non-finite value in {' '.join(tokens)[:80]!r}")
    return numbers


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _rotation_problem(rotation: np.ndarray) -> str | None:
    error = float(np.max(np.abs(rotation.T @ rotation - np.eye(3))))
    if error > ROTATION_TOLERANCE:
        return f"rotation is not orthonormal (max |R^T R - I| = {error:.3g})"
    if np.linalg.det(rotation) < 0:
        return "rotation is a reflection (det R < 0)"
    return None
