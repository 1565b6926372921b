"""Pinhole cameras and their rays, cast against axis-aligned rectangles with exact hits.

Every pixel's ray is intersected with every rectangle and the nearest hit wins, so the
ray parameter of a hit is the pixel's exact z-depth. World axes follow the camera
convention of `rmd_tf.geometry` (x right, y down, z forward).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from rmd_tf.errors import InputError
from rmd_tf.poses import invert_pose, pose_matrix

DEFAULT_FOV_DEG = 60.0
# Hits closer than this (metres) along a ray are ignored: the ray's own origin.
_MIN_HIT = 1e-6
# Tolerance (metres) on a rectangle's bounds, so rays through the shared edge
# of two abutting rectangles never slip between them.
_EDGE_TOLERANCE = 1e-5


@dataclasses.dataclass(frozen=True)
class Rectangle:
    """An axis-aligned rectangle, seen from one side.

    Attributes:
        lower, upper: opposite corners [3] in world coordinates (metres);
            they are equal along `axis`.
        axis: index (0, 1, 2) of the world axis the rectangle is normal to.
        facing: +1 or -1, the side of the plane it is seen from: cameras with
            facing * (C[axis] - plane) <= 0 look at its back and skip it.
    """

    lower: np.ndarray
    upper: np.ndarray
    axis: int
    facing: int

    @property
    def plane(self) -> float:
        return float(self.lower[self.axis])


def default_intrinsics(height: int, width: int, fov_deg: float = DEFAULT_FOV_DEG) -> np.ndarray:
    """Pinhole intrinsics [3, 3] with square pixels and the principal point at the centre.

    Args:
        height, width: image size in pixels.
        fov_deg: horizontal field of view in degrees.

    Returns:
        K with fx = fy = (W / 2) / tan(fov / 2), cx = (W - 1) / 2, cy = (H - 1) / 2.
    """
    check_size(height, width)
    if not 0.0 < fov_deg < 180.0:
        raise InputError(f"fov_deg must lie in (0, 180), got {fov_deg}")
    focal = 0.5 * width / np.tan(np.radians(fov_deg) / 2.0)
    return np.array(
        [[focal, 0.0, (width - 1) / 2.0], [0.0, focal, (height - 1) / 2.0], [0.0, 0.0, 1.0]]
    )


def look_pose(centre: np.ndarray, yaw_deg: float, pitch_deg: float) -> np.ndarray:
    """World -> camera pose [4, 4] of a camera at `centre` [3] turned by yaw, then pitch.

    Yaw turns the optical axis (+z) towards +x (right); pitch raises it towards -y (up).
    """
    yaw, pitch = np.radians(yaw_deg), np.radians(pitch_deg)
    turn = np.array(
        [[np.cos(yaw), 0.0, np.sin(yaw)], [0.0, 1.0, 0.0], [-np.sin(yaw), 0.0, np.cos(yaw)]]
    )
    tilt = np.array(
        [[1.0, 0.0, 0.0], [0.0, np.cos(pitch), -np.sin(pitch)], [0.0, np.sin(pitch), np.cos(pitch)]]
    )
    world_from_cam = pose_matrix(turn @ tilt, centre)
    return invert_pose(world_from_cam)


def undistort_normalised(points: np.ndarray, radial_k1: float) -> np.ndarray:
    """Inverts COLMAP's SIMPLE_RADIAL distortion: the (x, y) [2, M] whose x (1 + k1 r²) is `points`.

    Newton's method on the radius, r + k1 r³ = r_d (monotone for k1 >= 0, and for the small
    negative k1 of real lenses within the image).
    """
    if radial_k1 == 0.0:
        return points
    distorted = np.hypot(points[0], points[1])
    radius = distorted.copy()
    for _ in range(20):
        radius -= (radius + radial_k1 * radius**3 - distorted) / (1.0 + 3.0 * radial_k1 * radius**2)
    with np.errstate(invalid="ignore", divide="ignore"):
        scale = np.where(distorted > 0, radius / distorted, 1.0)
    return points * scale


def pixel_rays(
    K: np.ndarray, cam_from_world: np.ndarray, height: int, width: int, offsets, radial_k1: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """World ray directions [3, M] for the pixels' sample points, and the camera centre [3].

    Directions are R^T [x, y, 1] with (x, y) = K^-1 [u, v, 1], undistorted when `radial_k1` is
    set: camera z = 1 along each, so the ray parameter of a hit is its z-depth.

    Args:
        K: intrinsics [3, 3] (integer pixel coordinates are pixel centres).
        cam_from_world: world -> camera pose [4, 4].
        height, width: image size in pixels.
        offsets: sub-pixel offsets; each pixel gets len(offsets)² sample points
            (u + du, v + dv), pixel-major, so M = H * W * len(offsets)².
        radial_k1: COLMAP's SIMPLE_RADIAL k (a lens whose pixel of the normalised point (x, y)
            is K [x (1 + k1 r²), y (1 + k1 r²), 1], r² = x² + y²); 0: pinhole.

    Returns:
        directions: float32 [3, M]; centre: float64 [3].
    """
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    samples = [(u + du, v + dv) for dv in offsets for du in offsets]
    us = np.stack([s[0] for s in samples], -1).ravel()
    vs = np.stack([s[1] for s in samples], -1).ravel()
    pixels = np.stack([us, vs, np.ones_like(us)])
    rotation, translation = cam_from_world[:3, :3], cam_from_world[:3, 3]
    normalised = np.linalg.solve(K, pixels)
    normalised[:2] = undistort_normalised(normalised[:2], radial_k1)
    directions = rotation.T @ normalised
    centre = -rotation.T @ translation
    return directions.astype(np.float32), centre


def cast(
    rectangles, centre: np.ndarray, directions: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit of every ray from `centre` against every rectangle's visible side.

    Args:
        rectangles: `Rectangle`s (or anything with their fields and `plane`) [S].
        centre: the rays' common origin [3] in world coordinates.
        directions: ray directions [3, M] (from `pixel_rays`).

    Returns:
        nearest: ray parameter [M] of the nearest hit (the z-depth for `pixel_rays`), inf for none.
        index: index [M] into `rectangles` of the surface hit, -1 for none.
    """
    count = directions.shape[1]
    nearest = np.full(count, np.inf, np.float32)
    index = np.full(count, -1, np.int32)
    with np.errstate(divide="ignore"):
        inverse = 1.0 / directions
    for k, surface in enumerate(rectangles):
        axis = surface.axis
        gap = surface.plane - centre[axis]
        if surface.facing * gap >= 0.0:
            continue  # the camera sees the back of this surface
        with np.errstate(invalid="ignore", over="ignore"):
            t = float(gap) * inverse[axis]
            hit = (t > _MIN_HIT) & (t < nearest)
            for other in {0, 1, 2} - {axis}:
                # Python floats keep the comparisons in float32 (NumPy 2 promotion).
                coordinate = float(centre[other]) + t * directions[other]
                hit &= coordinate >= float(surface.lower[other]) - _EDGE_TOLERANCE
                hit &= coordinate <= float(surface.upper[other]) + _EDGE_TOLERANCE
        nearest[hit] = t[hit]
        index[hit] = k
    return nearest, index


def check_size(height: int, width: int) -> None:
    """Raises InputError unless height and width are integers >= 2."""
    if int(height) != height or int(width) != width or height < 2 or width < 2:
        raise InputError(f"height and width must be integers >= 2, got {height} x {width}")
