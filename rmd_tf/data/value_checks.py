"""The value rules of a manifest record (names, image size, image paths, K, pose, μ, point counts,
partners): for one record, and the same rules over all records at once.

`pair_value_problems` and `view_value_problems` say what is wrong with one record, in the
messages the validator reports. At the paper's scale (≈250k views) calling them for every record
takes minutes, so `passing_pairs` and `passing_views` first apply the same rules to all records
in a few numpy passes. They are conservative: a record they pass has no value problem (its fields
are exactly Python ints, floats, strings and float64 matrices, inside every rule, the rotation
inside its tolerance by a margin for rounding); every other record gets the per-record check,
which names its problems. The validator (`rmd_tf.data.manifest_validation`) uses both;
`pair_checks` and `view_tables` use its path helpers. This module imports the format module only.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import PurePosixPath, PureWindowsPath

import numpy as np

from rmd_tf.data.manifest import PairRecord, ViewRecord

# Largest accepted max |R^T R - I| of a pose rotation; poses printed with ~6 digits pass.
ROTATION_TOLERANCE = 1e-3
# How far inside the tolerance a rotation computed in bulk must be (batched products round differently).
_ROUNDING_MARGIN = 1e-9
# Sizes and counts at most this large are held exactly as float64 in the bulk checks.
_INT_LIMIT = 2**31
_POINT_COUNT_FIELDS = ("num_points1", "num_points2")


# ------------------------------------------------------------------- one record
def pair_value_problems(record: PairRecord) -> list[tuple[str, str]]:
    """(field, message) of each value problem of a pair record (its image paths apart)."""
    found = _name_and_size_problems(record)
    for name in ("K1", "K2"):
        found += [(name, message) for message in _intrinsics_problems(getattr(record, name), record.height,
                                                                      record.width)]
    found += [("T_2_from_1", m) for m in _pose_problems(record.T_2_from_1)]
    for name in ("median_depth1", "median_depth2"):
        found += _depth_problems(name, getattr(record, name))
    for name in _POINT_COUNT_FIELDS:
        found += _count_problems(name, getattr(record, name))
    return found


def view_value_problems(view: ViewRecord, position: int, count: int) -> list[tuple[str, str]]:
    """(field, message) of each value problem of a view (its image path apart), the view being at
    `position` among the `count` views of its scene."""
    found = _name_and_size_problems(view)
    found += [("K", m) for m in _intrinsics_problems(view.K, view.height, view.width)]
    found += [("cam_from_world", m) for m in _pose_problems(view.cam_from_world)]
    found += _depth_problems("median_depth", view.median_depth)
    found += _count_problems("num_points", view.num_points)
    wrong = [p for p in view.partners if not (is_int(p, minimum=0) and p < count) or p == position]
    if wrong:
        found.append(("partners", f"{wrong} name no other of the scene's {count} view(s) (positions 0.."
                                  f"{count - 1}, this view is {position})"))
    return found


def path_problem(relative: object) -> str | None:
    """What is wrong with an image path of a record (None when it is a relative POSIX path inside
    the manifest's directory)."""
    if type(relative) is str and is_plain_relative(relative):
        return None  # the common case, decided without pathlib
    if not isinstance(relative, str) or not relative:
        return "must be a non-empty relative POSIX path"
    if "\\" in relative:
        return f"{relative!r} contains '\\'; use '/' as the separator"
    pure = PurePosixPath(relative)
    if pure.is_absolute() or PureWindowsPath(relative).drive:
        return f"{relative!r} is absolute; paths must be relative to the manifest's directory"
    depth = 0
    for part in pure.parts:
        depth += -1 if part == ".." else 1
        if depth < 0:
            return f"{relative!r} escapes the manifest's directory"
    return None


def is_plain_relative(relative: str) -> bool:
    """Whether `relative` is a relative path of plain names only (no empty, '.' or '..' part, no
    '\\', no drive), so that a join appends it unchanged and normalising leaves it as it is."""
    return (relative != "" and relative[0] not in "/." and relative[-1] != "/" and relative[1:2] != ":"
            and "//" not in relative and "/." not in relative and "\\" not in relative)


def fast_join(join: Callable[[str], str]) -> Callable[[str], str]:
    """`join` (a relative path under one directory, as a string) by string concatenation for plain
    relative paths, which every join appends to what it puts before a name ("x"): pathlib's and
    `os.path`'s joins cost microseconds each, too much for a million paths."""
    prefix = join("x")[:-1]
    return lambda relative: prefix + relative if is_plain_relative(relative) else join(relative)


def _name_and_size_problems(record: PairRecord | ViewRecord) -> list[tuple[str, str]]:
    """Scene and data-set names, and the stored image size, of a pair or a view."""
    found = []
    for name in ("scene", "dataset"):
        if not isinstance(getattr(record, name), str) or not getattr(record, name):
            found.append((name, "must be a non-empty string"))
    for name in ("height", "width"):
        if not is_int(getattr(record, name)):
            found.append((name, f"must be a positive integer, got {getattr(record, name)!r}"))
    return found


def _intrinsics_problems(K: np.ndarray, height: object, width: object) -> list[str]:
    if np.shape(K) != (3, 3):
        return [f"must be 3x3, got shape {np.shape(K)}"]
    if not np.all(np.isfinite(K)):
        return ["has non-finite entries"]
    found = []
    # Exact zeros, as rmd_tf.geometry.check_intrinsics requires.
    if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        found.append(f"must have the form [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        found.append(f"fx and fy must be > 0, got fx={K[0, 0]}, fy={K[1, 1]}")
    if is_int(height) and is_int(width):
        if not (-0.5 <= K[0, 2] <= width - 0.5 and -0.5 <= K[1, 2] <= height - 0.5):
            found.append(
                f"principal point ({K[0, 2]}, {K[1, 2]}) lies outside the {width}x{height} image "
                "(intrinsics of another image size?)"
            )
    return found


def _pose_problems(T: np.ndarray) -> list[str]:
    if np.shape(T) != (4, 4):
        return [f"must be 4x4, got shape {np.shape(T)}"]
    if not np.all(np.isfinite(T)):
        return ["has non-finite entries"]
    found = []
    if np.max(np.abs(T[3] - [0.0, 0.0, 0.0, 1.0])) > 1e-9:
        found.append(f"last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    rotation = T[:3, :3]
    error = float(np.max(np.abs(rotation.T @ rotation - np.eye(3))))
    if error > ROTATION_TOLERANCE:
        found.append(f"rotation is not orthonormal (max |R^T R - I| = {error:.3g})")
    elif np.linalg.det(rotation) < 0:
        found.append("rotation is a reflection (det R < 0)")
    return found


def _depth_problems(name: str, value: object) -> list[tuple[str, str]]:
    if _is_number(value) and math.isfinite(value) and value > 0:
        return []
    return [(name, f"must be a finite number > 0, got {value!r}")]


def _count_problems(name: str, value: object) -> list[tuple[str, str]]:
    if value is None or is_int(value, minimum=0):
        return []
    return [(name, f"must be a non-negative integer, got {value!r}")]


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)


def is_int(value: object, minimum: int = 1) -> bool:
    """Whether `value` is an integer (not a bool) >= `minimum`."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value >= minimum


# ------------------------------------------------------------------- all records at once
def passing_pairs(pairs: Sequence[PairRecord]) -> list[bool]:
    """Whether each pair record certainly has no value problem (False: ask `pair_value_problems`)."""
    if not pairs:
        return []
    passing, height, width = _names_and_sizes_pass(pairs)
    for name in ("K1", "K2"):
        passing &= _intrinsics_pass(*stacked_matrices([getattr(p, name) for p in pairs], 3), height, width)
    passing &= _poses_pass(*stacked_matrices([p.T_2_from_1 for p in pairs], 4))
    for name in ("median_depth1", "median_depth2"):
        depth = plain_floats([getattr(p, name) for p in pairs])
        passing &= np.isfinite(depth) & (depth > 0)
    for name in _POINT_COUNT_FIELDS:
        passing &= np.array([v is None or _plain_int(v, 0) for v in (getattr(p, name) for p in pairs)], bool)
    return passing.tolist()


def passing_views(views: Sequence[ViewRecord], position: Sequence[int], count: dict) -> list[bool]:
    """Whether each view certainly has no value problem (False: ask `view_value_problems`), view i
    being at `position[i]` among the `count[scene]` views of its scene."""
    if not views:
        return []
    passing, height, width = _names_and_sizes_pass(views)
    passing &= _intrinsics_pass(*stacked_matrices([v.K for v in views], 3), height, width)
    passing &= _poses_pass(*stacked_matrices([v.cam_from_world for v in views], 4))
    depth = plain_floats([v.median_depth for v in views])
    passing &= np.isfinite(depth) & (depth > 0)
    passing &= np.array([v.num_points is None or _plain_int(v.num_points, 0) for v in views], bool)
    passing &= np.array([_partners_pass(v.partners, count.get(v.scene, 0), at) for v, at in zip(views, position)],
                        bool)
    return passing.tolist()


def stacked_matrices(matrices: Sequence, size: int) -> tuple[np.ndarray, np.ndarray]:
    """`matrices` as one float64 array [N, size, size], and whether each was a float64 array of
    that shape (those that were not are zeros in it)."""
    shaped = [type(m) is np.ndarray and m.shape == (size, size) and m.dtype == np.float64 for m in matrices]
    zeros = np.zeros((size, size))
    stack = np.array([m if ok else zeros for m, ok in zip(matrices, shaped)], np.float64).reshape(-1, size, size)
    return stack, np.array(shaped, bool)


def plain_floats(values: Sequence) -> np.ndarray:
    """`values` as float64 [N], NaN for each that is not a Python float."""
    return np.array([v if type(v) is float else math.nan for v in values], np.float64)


def _plain_int(value: object, minimum: int) -> bool:
    return type(value) is int and minimum <= value < _INT_LIMIT


def _names_and_sizes_pass(records: Sequence) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Whether each record's scene and data set are non-empty strings and its height and width
    positive ints, and its height and width as float64 [N] (0 where they fail)."""
    names = [type(r.scene) is str and r.scene != "" and type(r.dataset) is str and r.dataset != "" for r in records]
    sizes = np.array([(r.height, r.width) if _plain_int(r.height, 1) and _plain_int(r.width, 1) else (0, 0)
                      for r in records], np.float64)
    return np.array(names, bool) & (sizes[:, 0] > 0), sizes[:, 0], sizes[:, 1]


def _intrinsics_pass(K: np.ndarray, shaped: np.ndarray, height: np.ndarray, width: np.ndarray) -> np.ndarray:
    """`_intrinsics_problems` finds nothing, for each of K [N, 3, 3] (the comparisons are exact)."""
    finite = np.isfinite(K).all(axis=(1, 2))
    form = (K[:, 1, 0] == 0) & (K[:, 2, 0] == 0) & (K[:, 2, 1] == 0) & (K[:, 2, 2] == 1)
    focal = (K[:, 0, 0] > 0) & (K[:, 1, 1] > 0)
    cx, cy = K[:, 0, 2], K[:, 1, 2]
    inside = (-0.5 <= cx) & (cx <= width - 0.5) & (-0.5 <= cy) & (cy <= height - 0.5)
    return shaped & finite & form & focal & inside


def _poses_pass(T: np.ndarray, shaped: np.ndarray) -> np.ndarray:
    """`_pose_problems` finds nothing, for each of T [N, 4, 4]."""
    finite = np.isfinite(T).all(axis=(1, 2))
    T = np.where(finite[:, None, None], T, 0.0)
    last_row = np.abs(T[:, 3] - [0.0, 0.0, 0.0, 1.0]).max(axis=1) <= 1e-9
    rotation = T[:, :3, :3]
    error = np.abs(np.swapaxes(rotation, 1, 2) @ rotation - np.eye(3)).max(axis=(1, 2))
    rigid = error <= ROTATION_TOLERANCE - _ROUNDING_MARGIN
    proper = np.linalg.det(rotation) > 0.5  # a rotation within the tolerance has det within 0.01 of ±1
    return shaped & finite & last_row & rigid & proper


def _partners_pass(partners: object, count: int, position: int) -> bool:
    """Whether every partner is a Python int naming another of the scene's `count` views."""
    if type(partners) is not list:
        return False
    return not partners or (set(map(type, partners)) <= {int} and min(partners) >= 0 and max(partners) < count
                            and position not in partners)

