"""Synthetic scenes with exact z-depth, intrinsics and poses, for tests and the demo.

A scene is a set of textured axis-aligned rectangles (room walls, ground,
facades, the faces of boxes). Every pixel's ray is intersected with every
rectangle and the nearest hit wins, so depth is exact and every pixel hits a
surface because each scene is closed (a room, or a street inside a far box).

World axes follow the camera convention of `rmd_tf.geometry` (x right, y down,
z forward): the floor or ground is the plane y = 0 and "up" is -y. Each
surface is covered by its own scikit-image photograph, or by a distinct
quadrant of one, stretched once over the surface: structure from motion needs
textures that do not repeat.

Two captures are offered, as in the paper's training data: calibrated stereo
pairs (KITTI-like rig, right camera translated by +B along x) and moving-camera
sequences with rotation and translation (Mannequin-Challenge-like).
"""

from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path

import cv2
import numpy as np
import skimage.data

from rmd_tf.errors import InputError
from rmd_tf.geometry import invert_pose, pose_matrix

KINDS = ("indoor", "outdoor")
# KITTI's stereo baseline outdoors; indoors a narrower rig keeps the
# disparities of surfaces 1 m away within the image.
DEFAULT_BASELINE = {"indoor": 0.25, "outdoor": 0.54}
DEFAULT_FOV_DEG = 60.0
# Real photographs scikit-image ships with its wheel (no download needed).
# Left out: synthetic or binary images (checkerboard, horse, colorwheel) and
# photos too smooth for SIFT (moon, clock, cell, retina: under 200 keypoints;
# rocket: its sky quadrants under 30), and the Middlebury motorcycle, which is a test image
# (rmd_tf.evaluation.benchmarks.middlebury) and must not appear in training data.
PHOTOS = (
    "astronaut", "coffee", "chelsea", "brick", "grass", "gravel",
    "camera", "coins", "page", "text", "immunohistochemistry",
    "hubble_deep_field",
)
# Hits closer than this (metres) along a ray are ignored: the ray's own origin.
_MIN_HIT = 1e-6
# Tolerance (metres) on a rectangle's bounds, so rays through the shared edge
# of two abutting rectangles never slip between them.
_EDGE_TOLERANCE = 1e-5


# ------------------------------------------------------------------ scene data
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


@dataclasses.dataclass(frozen=True)
class Surface(Rectangle):
    """A textured rectangle.

    Attributes:
        texture: float32 RGB [h, w, 3] in [0, 1], stretched once over the rectangle.
        brightness: factor applied to the texture, so neighbouring surfaces differ.
    """

    texture: np.ndarray
    brightness: float


@dataclasses.dataclass(frozen=True)
class CameraPath:
    """Where the cameras of a scene go: a straight walk with a slow pan and tilt.

    Attributes:
        start: position [3] of the first camera in world coordinates.
        yaw_deg, pitch_deg: heading of the first camera (yaw turns right, pitch looks up).
        direction: unit walking direction [3] (horizontal).
        speed: metres walked per frame.
        free_length: metres that are free of obstacles along `direction`;
            long sequences walk slower so they stay within it.
        yaw_swing_deg, pitch_swing_deg: amplitude of the pan and tilt over a sequence.
        phase: phase (radians) of the pan; the tilt runs a quarter turn behind it.
    """

    start: np.ndarray
    yaw_deg: float
    pitch_deg: float
    direction: np.ndarray
    speed: float
    free_length: float
    yaw_swing_deg: float
    pitch_swing_deg: float
    phase: float

    def cam_from_world(self, frame: int, num_frames: int) -> np.ndarray:
        """World -> camera pose [4, 4] of frame `frame` of a `num_frames`-frame walk."""
        span = max(num_frames - 1, 1)
        step = min(self.speed, self.free_length / span)
        progress = np.pi * frame / span
        yaw = self.yaw_deg + self.yaw_swing_deg * np.sin(self.phase + progress)
        pitch = self.pitch_deg + self.pitch_swing_deg * np.cos(self.phase + progress)
        return look_pose(self.start + frame * step * self.direction, yaw, pitch)


@dataclasses.dataclass(frozen=True)
class Scene:
    """A closed synthetic scene and the camera path that suits it.

    Attributes:
        kind: "indoor" or "outdoor".
        seed: the seed it was drawn from.
        surfaces: the textured rectangles.
        path: where cameras go.
    """

    kind: str
    seed: int
    surfaces: tuple[Surface, ...]
    path: CameraPath


@dataclasses.dataclass(frozen=True)
class StereoPair:
    """A rendered calibrated stereo pair (view 1 = left, view 2 = right).

    Attributes:
        image1, image2: float32 RGB [H, W, 3] in [0, 1].
        depth1, depth2: float32 z-depth [H, W] in metres.
        K: intrinsics [3, 3] of both views.
        T_2_from_1: pose [4, 4] mapping view-1 camera points to view 2;
            translation (-baseline, 0, 0), no rotation.
        cam_from_world1, cam_from_world2: world -> camera poses [4, 4].
        baseline: metres between the two camera centres.
        kind, seed: what was rendered.
    """

    image1: np.ndarray
    image2: np.ndarray
    depth1: np.ndarray
    depth2: np.ndarray
    K: np.ndarray
    T_2_from_1: np.ndarray
    cam_from_world1: np.ndarray
    cam_from_world2: np.ndarray
    baseline: float
    kind: str
    seed: int


@dataclasses.dataclass(frozen=True)
class Sequence:
    """A rendered moving-camera sequence.

    Attributes:
        images: float32 RGB [N, H, W, 3] in [0, 1].
        depths: float32 z-depth [N, H, W] in metres.
        K: intrinsics [3, 3] of every frame.
        cam_from_world: world -> camera poses [N, 4, 4];
            T_j_from_i = cam_from_world[j] @ inverse(cam_from_world[i]).
        kind, seed: what was rendered.
    """

    images: np.ndarray
    depths: np.ndarray
    K: np.ndarray
    cam_from_world: np.ndarray
    kind: str
    seed: int


# ---------------------------------------------------------------------- cameras
def default_intrinsics(height: int, width: int, fov_deg: float = DEFAULT_FOV_DEG) -> np.ndarray:
    """Pinhole intrinsics [3, 3] with square pixels and the principal point at the centre.

    Args:
        height, width: image size in pixels.
        fov_deg: horizontal field of view in degrees.

    Returns:
        K with fx = fy = (W / 2) / tan(fov / 2), cx = (W - 1) / 2, cy = (H - 1) / 2.
    """
    _check_size(height, width)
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


# --------------------------------------------------------------------- textures
@functools.lru_cache(maxsize=None)
def _photo(name: str) -> np.ndarray:
    """A scikit-image photograph as float32 RGB [h, w, 3] in [0, 1] (read-only)."""
    image = getattr(skimage.data, name)()
    image = np.asarray(image, np.float32) / 255.0
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=-1)
    image = np.ascontiguousarray(image[..., :3])
    image.setflags(write=False)
    return image


def _quadrants(name: str) -> list[np.ndarray]:
    """The four disjoint quadrants [h/2, w/2, 3] of a photo."""
    photo = _photo(name)
    h, w = photo.shape[0] // 2, photo.shape[1] // 2
    return [photo[:h, :w], photo[:h, w:], photo[h:, :w], photo[h:, w:]]


def _textures(coverage: np.ndarray, rng: np.random.Generator) -> list[np.ndarray]:
    """One texture per surface, distinct for every surface the cameras see.

    Photos are cut into disjoint quadrants. The surfaces that cover the most
    pixels get whole photos for as long as enough quadrants of the remaining
    photos are left for every other seen surface; surfaces no camera sees (and
    any beyond 4 x len(PHOTOS)) get mirrored quadrants, whose SIFT
    descriptors differ from the originals'.

    Args:
        coverage: pixel count of each surface in the scene's preview views [S].
    """
    seen = int(np.count_nonzero(coverage))
    names = [PHOTOS[i] for i in rng.permutation(len(PHOTOS))]
    whole = int(np.clip((4 * len(names) - seen) // 3, 0, len(names)))
    quadrants = [_quadrants(name) for name in names]
    distinct = [q for four in quadrants[whole:] for q in four]
    distinct = [distinct[i] for i in rng.permutation(len(distinct))]
    mirrored = [q[:, ::-1] for four in quadrants for q in four]
    mirrored = [mirrored[i] for i in rng.permutation(len(mirrored))]
    pool = [_photo(name) for name in names[:whole]] + distinct[: max(seen - whole, 0)]
    while len(pool) < len(coverage):
        pool += mirrored
    textures: list[np.ndarray] = [np.empty(0)] * len(coverage)
    # Stable sort: ties (unseen surfaces) keep the scene's own order.
    for rank, surface in enumerate(np.argsort(-coverage, kind="stable")):
        textures[surface] = pool[rank]
    return textures


def _coverage(rectangles, path: CameraPath) -> np.ndarray:
    """Pixels [S] each rectangle covers in small previews along 12- and 30-frame walks."""
    height, width = 60, 80
    K = default_intrinsics(height, width)
    views = [(0, 12), (5, 12), (11, 12), (15, 30), (22, 30), (29, 30)]
    counts = np.zeros(len(rectangles), np.int64)
    for frame, num_frames in views:
        directions, centre = _rays(K, path.cam_from_world(frame, num_frames), height, width, [0.0])
        _, index = _cast(rectangles, centre, directions)
        counts += np.bincount(index[index >= 0], minlength=len(rectangles))
    return counts


# ----------------------------------------------------------------- scene making
def _face(lower, upper, axis: int, at_upper: bool, facing: int) -> Rectangle:
    lower, upper = np.array(lower, np.float64), np.array(upper, np.float64)
    if at_upper:
        lower[axis] = upper[axis]
    else:
        upper[axis] = lower[axis]
    return Rectangle(lower, upper, axis, facing)


def _box_faces(lower, upper, skip: tuple[tuple[int, int], ...] = ()) -> list[Rectangle]:
    """Outward-facing faces of a box, except the (axis, side) pairs in `skip` (side -1 = lower)."""
    faces = []
    for axis in range(3):
        for side in (-1, 1):
            if (axis, side) not in skip:
                faces.append(_face(lower, upper, axis, side > 0, side))
    return faces


def _room_faces(lower, upper) -> list[Rectangle]:
    """Inward-facing faces of a room (a box seen from inside)."""
    return [
        _face(lower, upper, axis, side > 0, -side) for axis in range(3) for side in (-1, 1)
    ]


def _overlaps(a_lower, a_upper, b_lower, b_upper, margin: float) -> bool:
    """Whether two boxes, projected on the ground (x, z), come closer than `margin`."""
    for axis in (0, 2):
        if a_lower[axis] > b_upper[axis] + margin or b_lower[axis] > a_upper[axis] + margin:
            return False
    return True


def _place_boxes(
    rng: np.random.Generator, count: int, sizes, region, keep_out, margin: float
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Up to `count` ground-standing boxes in `region`, clear of `keep_out` and of each other.

    Args:
        sizes: ((min_x, max_x), (min_y, max_y), (min_z, max_z)) extents in metres.
        region: ((x_lo, x_hi), (z_lo, z_hi)) where box footprints may lie.
        keep_out: boxes (lower, upper) to stay `margin` metres away from.
    """
    boxes: list[tuple[np.ndarray, np.ndarray]] = []
    for _ in range(50 * count):
        if len(boxes) == count:
            break
        size = np.array([rng.uniform(*extent) for extent in sizes])
        x = rng.uniform(region[0][0], region[0][1] - size[0])
        z = rng.uniform(region[1][0], region[1][1] - size[2])
        lower = np.array([x, -size[1], z])
        upper = np.array([x + size[0], 0.0, z + size[2]])
        if not any(_overlaps(lower, upper, lo, up, margin) for lo, up in keep_out + boxes):
            boxes.append((lower, upper))
    return boxes


def _walk(
    rng: np.random.Generator,
    corridor: tuple[np.ndarray, np.ndarray],
    eye_height: tuple[float, float],
    max_heading_deg: float,
    speed: tuple[float, float],
    max_yaw_deg: float,
    pitch_deg: tuple[float, float],
    pitch_swing_deg: tuple[float, float],
) -> CameraPath:
    """A camera path that starts at the back of `corridor` and stays inside it.

    Args:
        corridor: box (lower, upper) of free space; the walk starts near
            x = 0 at its lower z and ends before it leaves the box.
        eye_height, speed, pitch_deg, pitch_swing_deg: (low, high) ranges drawn from.
        max_heading_deg, max_yaw_deg: walking direction and camera yaw are
            drawn within plus or minus these.
    """
    lower, upper = corridor
    x = rng.uniform(0.6 * lower[0], 0.6 * upper[0])
    start = np.array([x, -rng.uniform(*eye_height), lower[2]])
    heading = np.radians(rng.uniform(-max_heading_deg, max_heading_deg))
    direction = np.array([np.sin(heading), 0.0, np.cos(heading)])
    side = upper[0] - start[0] if direction[0] > 0 else start[0] - lower[0]
    free_length = min((upper[2] - start[2]) / direction[2], side / max(abs(direction[0]), 1e-9))
    return CameraPath(
        start=start,
        yaw_deg=rng.uniform(-max_yaw_deg, max_yaw_deg),
        pitch_deg=rng.uniform(*pitch_deg),
        direction=direction,
        speed=rng.uniform(*speed),
        free_length=free_length,
        yaw_swing_deg=rng.uniform(2.0, 5.0),
        pitch_swing_deg=rng.uniform(*pitch_swing_deg),
        phase=rng.uniform(0.0, 2.0 * np.pi),
    )


def _indoor(rng: np.random.Generator) -> tuple[list[Rectangle], CameraPath]:
    """A room 5-8 m wide, 6-10 m deep, ~3 m high with 1-3 pieces of furniture."""
    width, depth, height = rng.uniform(5.0, 8.0), rng.uniform(6.0, 10.0), rng.uniform(2.7, 3.2)
    room_lower, room_upper = np.array([-width / 2, -height, 0.0]), np.array([width / 2, 0.0, depth])
    start_z, far_clearance = 1.0, 3.0
    # Cameras walk inside this corridor; furniture keeps 1 m away from it.
    corridor = (np.array([-0.5, -height, start_z]), np.array([0.5, 0.0, depth - far_clearance]))
    # Furniture stands ahead of the first camera, where its parallax helps SfM.
    furniture = _place_boxes(
        rng,
        count=int(rng.integers(1, 4)),
        sizes=((0.5, 1.4), (0.5, 2.0), (0.5, 1.4)),
        region=((-width / 2 + 0.05, width / 2 - 0.05), (start_z + 2.0, depth - 0.05)),
        keep_out=[corridor],
        margin=1.0,
    )
    rectangles = _room_faces(room_lower, room_upper)
    for lower, upper in furniture:
        rectangles += _box_faces(lower, upper, skip=((1, 1),))  # bottom rests on the floor
    path = _walk(
        rng, corridor, eye_height=(1.4, 1.7), max_heading_deg=15.0, speed=(0.1, 0.3),
        max_yaw_deg=8.0, pitch_deg=(-8.0, 2.0), pitch_swing_deg=(1.0, 3.0),
    )
    return rectangles, path


def _facades(
    rng: np.random.Generator, side: int, street_half: float, z_start: float, z_end: float
) -> list[Rectangle]:
    """Building blocks along one side (side -1 left, +1 right) of the street.

    Blocks stand at different offsets from the kerb; each shows its front and
    its two ends (the returns where the offset changes), never its back or top.
    """
    faces = []
    z = z_start
    while z < z_end:
        length = rng.uniform(15.0, 35.0)
        front = street_half + rng.uniform(0.0, 3.0)
        height = rng.uniform(6.0, 25.0)
        near, far = sorted((side * front, side * (front + 15.0)))
        lower, upper = np.array([near, -height, z]), np.array([far, 0.0, z + length])
        back = (0, side)
        faces += _box_faces(lower, upper, skip=(back, (1, -1), (1, 1)))
        z += length
    return faces


def _outdoor(rng: np.random.Generator) -> tuple[list[Rectangle], CameraPath]:
    """A street: ground, facades on both sides, parked boxes, a far background plane."""
    far = rng.uniform(120.0, 150.0)
    street_half = rng.uniform(5.0, 9.0)
    behind, sky = -30.0, -60.0
    ground_half = street_half + 4.0
    buildings_end = rng.uniform(60.0, 100.0)

    rectangles = [
        _face([-far, sky, far], [far, 0.0, far], 2, False, -1),  # background plane
        _face([-far, sky, behind], [far, 0.0, far], 1, False, 1),  # sky
    ]
    rectangles += _facades(rng, -1, street_half, -20.0, buildings_end)
    rectangles += _facades(rng, 1, street_half, -20.0, buildings_end)
    # Street ground in segments that lengthen with distance: near ground keeps
    # enough texels per metre, far ground needs few.
    z, length = -10.0, 6.0
    while z < far:
        end = min(z + length, far)
        rectangles.append(_face([-ground_half, 0.0, z], [ground_half, 0.0, end], 1, True, -1))
        z, length = end, length * 1.5
    corridor = (np.array([-1.5, -2.0, 0.0]), np.array([1.5, 0.0, 25.0]))
    cars = _place_boxes(
        rng,
        count=int(rng.integers(2, 5)),
        sizes=((1.7, 2.2), (1.4, 2.6), (2.0, 4.6)),
        region=((-street_half + 0.3, street_half - 0.3), (6.0, 60.0)),
        keep_out=[corridor],
        margin=1.0,
    )
    for lower, upper in cars:
        rectangles += _box_faces(lower, upper, skip=((1, 1),))
    # Closure: ground beyond the street, the ends of the world and behind the cameras.
    rectangles += [
        _face([-far, 0.0, behind], [-ground_half, 0.0, far], 1, True, -1),
        _face([ground_half, 0.0, behind], [far, 0.0, far], 1, True, -1),
        _face([-ground_half, 0.0, behind], [ground_half, 0.0, -10.0], 1, True, -1),
        _face([-far, sky, behind], [-far, 0.0, far], 0, False, 1),
        _face([far, sky, behind], [far, 0.0, far], 0, False, -1),
        _face([-far, sky, behind], [far, 0.0, behind], 2, False, 1),
    ]
    path = _walk(
        rng, corridor, eye_height=(1.5, 1.8), max_heading_deg=3.0, speed=(0.5, 1.2),
        max_yaw_deg=5.0, pitch_deg=(-4.0, 2.0), pitch_swing_deg=(1.0, 2.5),
    )
    return rectangles, path


def make_scene(kind: str, seed: int) -> Scene:
    """Draws a closed scene of the given kind from `seed` (deterministic).

    Args:
        kind: "indoor" (a furnished room, depth ~1-10 m) or "outdoor" (a street,
            depth ~2-150 m).
        seed: any integer; the same seed gives the same scene.

    Raises:
        InputError: for an unknown kind.
    """
    if kind not in KINDS:
        raise InputError(f"kind must be one of {KINDS}, got {kind!r}")
    rng = np.random.default_rng(seed)
    rectangles, path = (_indoor if kind == "indoor" else _outdoor)(rng)
    textures = _textures(_coverage(rectangles, path), rng)
    surfaces = tuple(
        Surface(r.lower, r.upper, r.axis, r.facing, texture, float(rng.uniform(0.75, 1.0)))
        for r, texture in zip(rectangles, textures)
    )
    return Scene(kind, int(seed), surfaces, path)


# -------------------------------------------------------------------- rendering
def _rays(
    K: np.ndarray, cam_from_world: np.ndarray, height: int, width: int, offsets
) -> tuple[np.ndarray, np.ndarray]:
    """World ray directions [3, M] for the pixels' sample points, and the camera centre [3].

    Directions are R^T K^-1 [u, v, 1]: camera z = 1 along each, so the ray
    parameter of a hit is its z-depth.
    """
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    samples = [(u + du, v + dv) for dv in offsets for du in offsets]
    us = np.stack([s[0] for s in samples], -1).ravel()
    vs = np.stack([s[1] for s in samples], -1).ravel()
    pixels = np.stack([us, vs, np.ones_like(us)])
    rotation, translation = cam_from_world[:3, :3], cam_from_world[:3, 3]
    directions = rotation.T @ np.linalg.solve(K, pixels)
    centre = -rotation.T @ translation
    return directions.astype(np.float32), centre


def _cast(
    rectangles, centre: np.ndarray, directions: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit of every ray: ray parameter [M] (inf for none) and rectangle index [M]."""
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


def _texture_axes(surface: Surface) -> tuple[tuple[int, int], tuple[int, int]]:
    """(axis, sign) of the texture's column and row directions on the surface.

    Rows run down (+y) on walls and towards the viewer on floors; columns run
    to the viewer's right, so photos are never seen mirrored.
    """
    normal = np.zeros(3)
    normal[surface.axis] = surface.facing
    down = np.array([0.0, 0.0, -1.0]) if surface.axis == 1 else np.array([0.0, 1.0, 0.0])
    right = np.cross(down, -normal)
    column_axis = int(np.argmax(np.abs(right)))
    row_axis = int(np.argmax(np.abs(down)))
    column = (column_axis, int(np.sign(right[column_axis])))
    return column, (row_axis, int(np.sign(down[row_axis])))


def _surface_coordinate(
    surface: Surface, points_axis: np.ndarray, axis: int, sign: int
) -> np.ndarray:
    """Position in [0, 1] across the surface along a world axis, in the direction `sign`."""
    lo, hi = surface.lower[axis], surface.upper[axis]
    fraction = (points_axis - lo) / (hi - lo)
    return np.clip(fraction if sign > 0 else 1.0 - fraction, 0.0, 1.0)


def _bilinear(texture: np.ndarray, column: np.ndarray, row: np.ndarray) -> np.ndarray:
    """Samples a texture [h, w, 3] at fractional pixel coordinates [M] (clamped)."""
    h, w = texture.shape[:2]
    c0 = np.clip(np.floor(column).astype(np.int64), 0, w - 2)
    r0 = np.clip(np.floor(row).astype(np.int64), 0, h - 2)
    fc = (column - c0)[:, None].astype(np.float32)
    fr = (row - r0)[:, None].astype(np.float32)
    top = texture[r0, c0] * (1.0 - fc) + texture[r0, c0 + 1] * fc
    bottom = texture[r0 + 1, c0] * (1.0 - fc) + texture[r0 + 1, c0 + 1] * fc
    return top * (1.0 - fr) + bottom * fr


def _shade(
    surfaces, centre: np.ndarray, directions: np.ndarray, nearest: np.ndarray, index: np.ndarray
) -> np.ndarray:
    """Colour [M, 3] of every ray's hit, from its surface's texture."""
    colours = np.zeros((directions.shape[1], 3), np.float32)
    for k in np.unique(index):
        surface = surfaces[k]
        rays = np.flatnonzero(index == k)
        (column_axis, column_sign), (row_axis, row_sign) = _texture_axes(surface)
        t = nearest[rays].astype(np.float64)
        across = centre[column_axis] + t * directions[column_axis, rays]
        down = centre[row_axis] + t * directions[row_axis, rays]
        h, w = surface.texture.shape[:2]
        column = _surface_coordinate(surface, across, column_axis, column_sign) * (w - 1)
        row = _surface_coordinate(surface, down, row_axis, row_sign) * (h - 1)
        colours[rays] = _bilinear(surface.texture, column, row) * surface.brightness
    return colours


def render(
    scene: Scene,
    K: np.ndarray,
    cam_from_world: np.ndarray,
    height: int,
    width: int,
    supersampling: int = 2,
) -> tuple[np.ndarray, np.ndarray]:
    """Renders one view of a scene.

    Args:
        scene: from `make_scene`.
        K: intrinsics [3, 3] (integer pixel coordinates are pixel centres).
        cam_from_world: world -> camera pose [4, 4].
        height, width: image size in pixels.
        supersampling: the image averages supersampling x supersampling rays
            per pixel (anti-aliasing); depth always comes from the pixel centre.

    Returns:
        image: float32 RGB [H, W, 3] in [0, 1].
        depth: float32 z-depth [H, W] of the ray through each pixel centre, in metres.

    Raises:
        InputError: on a bad size or pose, or if a ray escapes the scene
            (a camera placed outside it).
    """
    _check_size(height, width)
    if supersampling < 1:
        raise InputError(f"supersampling must be >= 1, got {supersampling}")
    K = np.asarray(K, np.float64)
    cam_from_world = np.asarray(cam_from_world, np.float64)
    if K.shape != (3, 3) or cam_from_world.shape != (4, 4):
        raise InputError(
            f"K must be [3, 3] and cam_from_world [4, 4], got {K.shape}, {cam_from_world.shape}"
        )

    directions, centre = _rays(K, cam_from_world, height, width, [0.0])
    depth, _ = _cast(scene.surfaces, centre, directions)
    offsets = (np.arange(supersampling) + 0.5) / supersampling - 0.5
    directions, centre = _rays(K, cam_from_world, height, width, offsets)
    nearest, index = _cast(scene.surfaces, centre, directions)
    if not (np.all(np.isfinite(depth)) and np.all(index >= 0)):
        raise InputError("some rays hit no surface: the camera is outside the scene")
    colours = _shade(scene.surfaces, centre, directions, nearest, index)
    samples = supersampling * supersampling
    image = colours.reshape(height, width, samples, 3).mean(axis=2)
    return np.clip(image, 0.0, 1.0).astype(np.float32), depth.reshape(height, width)


def render_stereo_pair(
    kind: str,
    seed: int,
    height: int = 240,
    width: int = 320,
    baseline: float | None = None,
) -> StereoPair:
    """Renders a calibrated, rectified stereo pair of a scene drawn from `seed`.

    The left camera (view 1) stands at the start of the scene's camera path;
    the right camera (view 2) is the left one moved by `baseline` along its own x axis.

    Args:
        kind: "indoor" or "outdoor".
        seed: scene seed.
        height, width: image size in pixels.
        baseline: metres between the cameras; None gives DEFAULT_BASELINE[kind]
            (KITTI's 0.54 m outdoors).
    """
    baseline = DEFAULT_BASELINE.get(kind, 0.0) if baseline is None else float(baseline)
    scene = make_scene(kind, seed)
    if not baseline > 0.0:
        raise InputError(f"baseline must be positive, got {baseline}")
    K = default_intrinsics(height, width)
    cam_from_world1 = scene.path.cam_from_world(0, 1)
    T_2_from_1 = pose_matrix(np.eye(3), [-baseline, 0.0, 0.0])
    cam_from_world2 = T_2_from_1 @ cam_from_world1
    image1, depth1 = render(scene, K, cam_from_world1, height, width)
    image2, depth2 = render(scene, K, cam_from_world2, height, width)
    return StereoPair(
        image1, image2, depth1, depth2, K, T_2_from_1, cam_from_world1, cam_from_world2,
        baseline, kind, int(seed),
    )


def render_sequence(
    kind: str, seed: int, num_frames: int = 12, height: int = 240, width: int = 320
) -> Sequence:
    """Renders a moving-camera sequence (walk with pan and tilt) of a scene drawn from `seed`.

    Args:
        kind: "indoor" (0.1-0.3 m per frame) or "outdoor" (0.5-1.2 m per frame).
        seed: scene seed.
        num_frames: N >= 2 frames; long sequences walk slower to stay in free space.
        height, width: image size in pixels.
    """
    if num_frames < 2:
        raise InputError(f"num_frames must be >= 2, got {num_frames}")
    scene = make_scene(kind, seed)
    K = default_intrinsics(height, width)
    poses = np.stack([scene.path.cam_from_world(i, num_frames) for i in range(num_frames)])
    views = [render(scene, K, pose, height, width) for pose in poses]
    images = np.stack([image for image, _ in views])
    depths = np.stack([depth for _, depth in views])
    return Sequence(images, depths, K, poses, kind, int(seed))


# ---------------------------------------------------------------------- writing
def write_stereo_pair(directory: str | Path, pair: StereoPair) -> Path:
    """Writes a stereo pair as images/left.png, images/right.png, depths/*.npy, cameras.json.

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
        metadata={"capture": "sequence", "kind": sequence.kind, "seed": sequence.seed},
    )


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
        pixels = np.round(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8)
        if not cv2.imwrite(str(directory / image_path), cv2.cvtColor(pixels, cv2.COLOR_RGB2BGR)):
            raise OSError(f"could not write {directory / image_path}")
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


def _check_size(height: int, width: int) -> None:
    if int(height) != height or int(width) != width or height < 2 or width < 2:
        raise InputError(f"height and width must be integers >= 2, got {height} x {width}")
