"""Synthetic scenes: furnished rooms and streets of textured rectangles, with a camera path.

A scene is a set of textured axis-aligned rectangles (room walls, ground, facades, the faces
of boxes), closed so that every pixel's ray hits a surface (a room, or a street inside a far
box). The floor or ground is the plane y = 0 and "up" is -y.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from rmd_tf.errors import InputError
from rmd_tf.synthetic.raycast import Rectangle, cast, default_intrinsics, look_pose, pixel_rays
from rmd_tf.synthetic.textures import distinct_textures

KINDS = ("indoor", "outdoor")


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


def _coverage(rectangles, path: CameraPath) -> np.ndarray:
    """Pixels [S] each rectangle covers in small previews along 12- and 30-frame walks."""
    height, width = 60, 80
    K = default_intrinsics(height, width)
    views = [(0, 12), (5, 12), (11, 12), (15, 30), (22, 30), (29, 30)]
    counts = np.zeros(len(rectangles), np.int64)
    for frame, num_frames in views:
        directions, centre = pixel_rays(K, path.cam_from_world(frame, num_frames), height, width, [0.0])
        _, index = cast(rectangles, centre, directions)
        counts += np.bincount(index[index >= 0], minlength=len(rectangles))
    return counts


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
    textures = distinct_textures(_coverage(rectangles, path), rng)
    surfaces = tuple(
        Surface(r.lower, r.upper, r.axis, r.facing, texture, float(rng.uniform(0.75, 1.0)))
        for r, texture in zip(rectangles, textures)
    )
    return Scene(kind, int(seed), surfaces, path)
