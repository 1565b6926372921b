"""KITTI raw calibration files `calib_cam_to_cam.txt` and `calib_velo_to_cam.txt` (NumPy only).

One `KEY: numbers...` per line, except `calib_time: 09-Jan-2012 13:57:47`. The rectified
projection of camera i is P_rect_0i = K [I | t_i]: it maps points in the rectified camera-0
frame (after R_rect_00) to pixels of image i, so t_i = K^-1 P_rect_0i[:, 3] is where that
frame's origin lies in camera i. Pixel coordinates follow `rmd_tf.geometry` (integer = pixel
centre).
"""

from __future__ import annotations

import dataclasses
import os
import re
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from rmd_tf.devkits.parsing import parse_numbers, rotation_problem
from rmd_tf.errors import FormatError
from rmd_tf.fileio import read_text_lines
from rmd_tf.poses import pose_matrix

CAM_TO_CAM = "calib_cam_to_cam.txt"
VELO_TO_CAM = "calib_velo_to_cam.txt"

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

CalibValues = Mapping[str, np.ndarray | str]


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
class CameraCalibration:
    """What projecting a Velodyne scan into one rectified colour camera needs.

    Attributes:
        K: intrinsics [3, 3], P_rect_0k[:, :3].
        P_image_from_velo: [3, 4] = P_rect_0k · R_rect_00 (as 4x4) · T_cam0_from_velo.
        image_size: (width, height) from S_rect_02.
    """

    K: np.ndarray
    P_image_from_velo: np.ndarray
    image_size: tuple[int, int]


def read_kitti_calib(path: str | os.PathLike) -> dict[str, np.ndarray | str]:
    """Reads a KITTI raw calibration file into {key: float64 values [n]}, `calib_time` as a str.

    Blank lines are skipped. Keys KITTI documents must have their usual number of values.

    Raises:
        FormatError: naming the file and line for a line that is not `KEY: numbers`, a
            non-finite or non-numeric value, a wrong count, a duplicate key, or an empty file.
    """
    path = Path(path)
    values: dict[str, np.ndarray | str] = {}
    for number, line in enumerate(read_text_lines(path), start=1):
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
        numbers = parse_numbers(rest.split(), f"{where}: {key}")
        expected = _kitti_count(key)
        if expected is not None and numbers.size != expected:
            raise FormatError(f"{where}: {key} needs {expected} numbers, got {numbers.size}")
        values[key] = numbers
    if not values:
        raise FormatError(f"{path}: no calibration entries")
    return values


def kitti_array(values: CalibValues, key: str, shape: tuple[int, ...], where: str) -> np.ndarray:
    """The values of `key` as a float64 array of `shape` (row-major, as KITTI writes matrices).

    Args:
        values: what `read_kitti_calib` returned.
        key: e.g. 'P_rect_02'.
        shape: e.g. (3, 4).
        where: prefixes the error message (e.g. 'file: ').

    Raises:
        FormatError: for a missing key (listing the keys found) or a wrong number of values.
    """
    if key not in values:
        found = ", ".join(sorted(values)) or "none"
        raise FormatError(f"{where}missing key {key!r} (found: {found})")
    value = values[key]
    size = int(np.prod(shape))
    if isinstance(value, str) or np.size(value) != size:
        raise FormatError(f"{where}{key} needs {size} numbers, got {value!r}")
    return np.asarray(value, dtype=np.float64).reshape(shape)


def kitti_stereo_calibration(cam_to_cam: CalibValues, source: str | os.PathLike | None = None) -> KittiStereo:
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
    P2 = kitti_array(cam_to_cam, "P_rect_02", (3, 4), where)
    P3 = kitti_array(cam_to_cam, "P_rect_03", (3, 4), where)
    width, height = kitti_array(cam_to_cam, "S_rect_02", (2,), where)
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


def _kitti_numbers(values) -> str:
    return " ".join(f"{v:.9e}" for v in np.ravel(values))


def rectified_rig_calibration_text(K: np.ndarray, baseline: float, width: int, height: int) -> str:
    """calib_cam_to_cam.txt of an ideal rectified rig: P_rect_02 = K [I | 0], P_rect_03 = K [I | (-B, 0, 0)].

    Args:
        K: the intrinsics [3, 3] of both rectified cameras.
        baseline: the distance between the cameras (camera 3 sits at +B along x).
        width, height: the rectified image size.
    """
    P2 = np.hstack([K, np.zeros((3, 1))])
    P3 = np.hstack([K, (K @ np.array([-baseline, 0.0, 0.0]))[:, None]])
    lines = [
        "calib_time: 01-Jan-2011 00:00:00",
        f"corner_dist: {_kitti_numbers([0.0])}",
        f"S_rect_00: {_kitti_numbers([width, height])}",
        f"R_rect_00: {_kitti_numbers(np.eye(3))}",
        f"P_rect_00: {_kitti_numbers(P2)}",
        f"S_rect_02: {_kitti_numbers([width, height])}",
        f"R_rect_02: {_kitti_numbers(np.eye(3))}",
        f"P_rect_02: {_kitti_numbers(P2)}",
        f"S_rect_03: {_kitti_numbers([width, height])}",
        f"R_rect_03: {_kitti_numbers(np.eye(3))}",
        f"P_rect_03: {_kitti_numbers(P3)}",
    ]
    return "\n".join(lines) + "\n"


def read_kitti_velo_to_cam(path: str | os.PathLike) -> np.ndarray:
    """T_cam0_from_velo [4, 4] from `calib_velo_to_cam.txt` (`R:` 9 values row-major, `T:` 3).

    It maps Velodyne points to the unrectified camera-0 frame; R_rect_00 and P_rect_0i follow.

    Raises:
        FormatError: naming the file for a missing `R` or `T`, or an R that is not a rotation.
    """
    values = read_kitti_calib(path)
    rotation = kitti_array(values, "R", (3, 3), f"{path}: ")
    translation = kitti_array(values, "T", (3,), f"{path}: ")
    problem = rotation_problem(rotation)
    if problem:
        raise FormatError(f"{path}: R {problem}")
    return pose_matrix(rotation, translation)


def read_camera_calibration(date_dir: Path, camera: int) -> CameraCalibration:
    """Camera 2 or 3 of `<date_dir>/calib_cam_to_cam.txt` with `calib_velo_to_cam.txt`.

    Args:
        date_dir: the raw root's folder of one drive day.
        camera: 2 (left) or 3 (right).

    Raises:
        FormatError: naming the file that is missing or malformed.
    """
    cam_path = date_dir / CAM_TO_CAM
    values = read_kitti_calib(cam_path)
    stereo = kitti_stereo_calibration(values, source=cam_path)
    P_rect = kitti_array(values, f"P_rect_0{camera}", (3, 4), f"{cam_path}: ")
    R_rect = np.eye(4)
    R_rect[:3, :3] = kitti_array(values, "R_rect_00", (3, 3), f"{cam_path}: ")
    T_cam0_from_velo = read_kitti_velo_to_cam(date_dir / VELO_TO_CAM)
    return CameraCalibration(
        K=stereo.K_left if camera == 2 else stereo.K_right,
        P_image_from_velo=P_rect @ R_rect @ T_cam0_from_velo,
        image_size=stereo.image_size,
    )


def _kitti_count(key: str) -> int | None:
    for pattern, count in _KITTI_COUNTS:
        if pattern.fullmatch(key):
            return count
    return None
