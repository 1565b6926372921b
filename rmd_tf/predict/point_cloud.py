"""Coloured point clouds (binary PLY) from a depth map and its intrinsics, in NumPy only.

The conventions are those of `rmd_tf.geometry`, restated here because that module imports
TensorFlow and this one must not:

* integer pixel (u, v) is the centre of column u / row v, and K [3, 3] maps camera coordinates
  to these pixel coordinates;
* cameras use OpenCV axes: x right, y down, z forward; depth is z-depth, not the ray's length,
  so the point of pixel (u, v) is X = depth * K^-1 [u, v, 1]^T (`geometry.backproject`).

The points keep the units of the depth map: relative unless the depth was scaled.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from rmd_tf.errors import FormatError, InputError

#: Horizontal field of view assumed when an image comes with no intrinsics (a phone's wide lens).
DEFAULT_FIELD_OF_VIEW_DEG = 60.0
INTRINSICS_FLAG = "--intrinsics"
AXES_COMMENT = "rmd_tf camera frame: OpenCV axes (x right, y down, z forward); units: those of the depth map"
VERTEX = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
_FORMAT_LINE = "format binary_little_endian 1.0"
_PROPERTY_LINES = tuple(
    f"property {'float' if VERTEX[name].kind == 'f' else 'uchar'} {name}" for name in VERTEX.names
)


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """Pinhole intrinsics K [3, 3] float64 (no skew) from focal lengths and principal point, in pixels."""
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], np.float64)
    return check_intrinsics(K)


def intrinsics_from_field_of_view(
    height: int, width: int, fov_deg: float = DEFAULT_FIELD_OF_VIEW_DEG
) -> np.ndarray:
    """Intrinsics K [3, 3] float64 with square pixels and the principal point at the image centre.

    fx = fy = (W / 2) / tan(fov / 2), cx = (W - 1) / 2, cy = (H - 1) / 2 (integer pixel = centre),
    the formula of `rmd_tf.synthetic.raycast.default_intrinsics`.

    Args:
        height, width: image size in pixels, integers >= 1.
        fov_deg: horizontal field of view in degrees, in (0, 180).

    Raises:
        InputError: on a size below 1 or not an integer, or a field of view outside (0, 180).
    """
    if int(height) != height or int(width) != width or height < 1 or width < 1:
        raise InputError(f"image size must be integers >= 1, got {height} x {width}")
    if not 0.0 < fov_deg < 180.0:
        raise InputError(f"horizontal field of view must lie in (0, 180) degrees, got {fov_deg}")
    focal = 0.5 * width / math.tan(math.radians(fov_deg) / 2.0)
    return intrinsics_matrix(focal, focal, (width - 1) / 2.0, (height - 1) / 2.0)


def parse_intrinsics(text: str) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) in pixels from the `--intrinsics` flag's value "fx,fy,cx,cy".

    Raises:
        InputError: naming the flag, unless `text` is four finite numbers with fx, fy > 0.
    """
    expected = f"{INTRINSICS_FLAG} must be fx,fy,cx,cy: four finite numbers in pixels with fx, fy > 0"
    parts = str(text).split(",")
    try:
        values = tuple(float(part) for part in parts)
    except ValueError:
        raise InputError(f"{expected}, got {text!r}") from None
    if len(values) != 4 or not all(math.isfinite(value) for value in values):
        raise InputError(f"{expected}, got {text!r}")
    if values[0] <= 0.0 or values[1] <= 0.0:
        raise InputError(f"{expected}, got {text!r} (a focal length is not positive)")
    return values


def check_intrinsics(K) -> np.ndarray:
    """K as float64 [3, 3], checked: finite, upper triangular, last row [0, 0, 1], fx, fy > 0.

    Raises:
        InputError: naming K and what is wrong with it.
    """
    K = np.asarray(K)
    if K.shape != (3, 3) or not np.issubdtype(K.dtype, np.number) or np.iscomplexobj(K):
        raise InputError(f"intrinsics K must be a real [3, 3] matrix, got shape {K.shape}, "
                         f"dtype {K.dtype}")
    K = K.astype(np.float64)
    if not np.all(np.isfinite(K)):
        raise InputError(f"intrinsics K has non-finite entries: {K.tolist()}")
    if K[2].tolist() != [0.0, 0.0, 1.0] or K[1, 0] != 0.0:
        raise InputError(f"intrinsics K must have last row [0, 0, 1] and K[1, 0] = 0, "
                         f"got {K.tolist()}")
    if not (K[0, 0] > 0.0 and K[1, 1] > 0.0):
        raise InputError(f"intrinsics K must have fx, fy > 0, got fx={K[0, 0]}, fy={K[1, 1]}")
    return K


def points_from_depth(depth, K) -> tuple[np.ndarray, np.ndarray]:
    """Camera points of every pixel with a valid depth: X = depth * K^-1 [u, v, 1]^T.

    Args:
        depth: z-depth [H, W]; pixels whose depth is not finite or not > 0 are dropped.
        K: intrinsics [3, 3] of that depth map.

    Returns:
        points: float32 [N, 3] in the camera frame, in the units of `depth`.
        pixel_index: int64 [N], flat index (row * W + column) of each point's pixel, increasing.

    Raises:
        InputError: if depth is not a real 2-D array, or on bad intrinsics (`check_intrinsics`).
    """
    depth = np.asarray(depth)
    if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.number) or np.iscomplexobj(depth):
        raise InputError(f"depth must be a real [H, W] array, got shape {depth.shape}, dtype {depth.dtype}")
    K = check_intrinsics(K)
    flat = depth.ravel().astype(np.float64)
    with np.errstate(invalid="ignore"):
        pixel_index = np.flatnonzero(np.isfinite(flat) & (flat > 0.0))
    row, column = np.divmod(pixel_index, depth.shape[1])
    z = flat[pixel_index]
    # Closed-form inverse of the upper-triangular K, as geometry.invert_intrinsics.
    y = (row - K[1, 2]) / K[1, 1]
    x = (column - K[0, 2] - K[0, 1] * y) / K[0, 0]
    with np.errstate(over="ignore"):  # a depth beyond float32 gives inf; ply_bytes refuses it
        points = np.stack([x * z, y * z, z], axis=-1).astype(np.float32)
    return points, pixel_index


def ply_bytes(points, colours, comments: Sequence[str] = ()) -> bytes:
    """A binary little-endian PLY 1.0 file of coloured points.

    Args:
        points: finite [N, 3] (stored as float32 x, y, z), OpenCV camera axes.
        colours: uint8 RGB [N, 3] (stored as uchar red, green, blue).
        comments: extra one-line `comment`s after the axes-and-units one (e.g. the depth's scale).

    Returns:
        The file's bytes; N = 0 gives a valid file with no vertices.

    Raises:
        InputError: on wrong shapes or dtypes, non-finite points, or a comment with a line break.
    """
    points, colours = np.asarray(points), np.asarray(colours)
    if points.ndim != 2 or points.shape[1] != 3 or not np.issubdtype(points.dtype, np.floating):
        raise InputError(f"points must be a float [N, 3] array, got shape {points.shape}, dtype {points.dtype}")
    if colours.shape != points.shape or colours.dtype != np.uint8:
        raise InputError(f"colours must be uint8 [N, 3] with N = {len(points)}, "
                         f"got shape {colours.shape}, dtype {colours.dtype}")
    vertices = np.empty(len(points), VERTEX)
    with np.errstate(over="ignore"):
        for axis, name in enumerate(VERTEX.names):
            vertices[name] = points[:, axis] if axis < 3 else colours[:, axis - 3]
    if not all(np.all(np.isfinite(vertices[name])) for name in "xyz"):
        raise InputError("points must be finite (as float32)")
    for comment in comments:
        if "\n" in comment or "\r" in comment or not comment.isascii():
            raise InputError(f"a PLY comment must be one line of ASCII, got {comment!r}")
    lines = ["ply", _FORMAT_LINE, *(f"comment {c}" for c in (AXES_COMMENT, *comments)),
             f"element vertex {len(points)}", *_PROPERTY_LINES, "end_header"]
    return ("\n".join(lines) + "\n").encode("ascii") + vertices.tobytes()


def point_cloud_ply(image_rgb, depth, K, comments: Sequence[str] = ()) -> bytes:
    """The PLY file of `points_from_depth(depth, K)`, each point coloured by its pixel of the image.

    Args:
        image_rgb: uint8 RGB [H, W, 3], the image the depth was predicted from.
        depth: z-depth [H, W]; K: intrinsics [3, 3]; comments: as `ply_bytes`.

    Raises:
        InputError: if the image is not uint8 [H, W, 3] of the depth's size, or as `points_from_depth`.
    """
    image_rgb, depth = np.asarray(image_rgb), np.asarray(depth)
    if image_rgb.dtype != np.uint8 or image_rgb.ndim != 3 or image_rgb.shape[2] != 3:
        raise InputError(f"image must be uint8 RGB [H, W, 3], got shape {image_rgb.shape}, "
                         f"dtype {image_rgb.dtype}")
    if image_rgb.shape[:2] != depth.shape:
        raise InputError(f"image {image_rgb.shape[:2]} and depth {depth.shape} must have the same size [H, W]")
    points, pixel_index = points_from_depth(depth, K)
    return ply_bytes(points, image_rgb.reshape(-1, 3)[pixel_index], comments)


def read_ply(data: bytes, name: str = "PLY data") -> tuple[np.ndarray, np.ndarray]:
    """Points float32 [N, 3] and colours uint8 [N, 3] of a file written by `ply_bytes`.

    Args:
        data: the file's bytes; name: what to call it in errors (its path).

    Raises:
        FormatError: naming `name`, for any other layout (ASCII, other elements or properties),
            or a payload that is not exactly N vertices long.
    """
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise FormatError(f"{name}: not a PLY file (no 'ply' magic line or no 'end_header')")
    lines = [line for line in data[:end].decode("ascii", "replace").split("\n")[1:-1]
             if not line.startswith(("comment", "obj_info"))]
    count_line = lines[1].split() if len(lines) == 8 else []
    if (len(count_line) != 3 or lines[0] != _FORMAT_LINE or count_line[:2] != ["element", "vertex"]
            or not count_line[2].isdigit() or tuple(lines[2:]) != _PROPERTY_LINES):
        raise FormatError(
            f"{name}: expected a {_FORMAT_LINE!r} PLY of one 'element vertex N' with properties "
            f"{', '.join(p.split(maxsplit=1)[1] for p in _PROPERTY_LINES)}; got header lines {lines}"
        )
    count, payload = int(count_line[2]), data[end + len(b"end_header\n"):]
    if len(payload) != count * VERTEX.itemsize:
        raise FormatError(f"{name}: {count} vertices need {count * VERTEX.itemsize} bytes, got {len(payload)}")
    vertices = np.frombuffer(payload, VERTEX)
    points = np.stack([vertices[axis] for axis in "xyz"], axis=-1).astype(np.float32)
    return points, np.stack([vertices[c] for c in ("red", "green", "blue")], axis=-1).astype(np.uint8)
