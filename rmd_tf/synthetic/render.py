"""Rendering of synthetic scenes: one view, calibrated stereo pairs and moving-camera sequences.

Two captures are offered, as in the paper's training data: calibrated stereo pairs
(KITTI-like rig, right camera translated by +B along x) and moving-camera sequences with
rotation and translation (Mannequin-Challenge-like).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from rmd_tf.errors import InputError
from rmd_tf.poses import pose_matrix
from rmd_tf.synthetic.raycast import cast, check_size, default_intrinsics, pixel_rays
from rmd_tf.synthetic.scenes import Scene, Surface, make_scene

# KITTI's stereo baseline outdoors; indoors a narrower rig keeps the
# disparities of surfaces 1 m away within the image.
DEFAULT_BASELINE = {"indoor": 0.25, "outdoor": 0.54}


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
        radial_k1: the lens' SIMPLE_RADIAL distortion (`raycast.pixel_rays`); 0: pinhole. The
            depth of a pixel is the z of the point its distorted ray hits.
    """

    images: np.ndarray
    depths: np.ndarray
    K: np.ndarray
    cam_from_world: np.ndarray
    kind: str
    seed: int
    radial_k1: float = 0.0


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
    radial_k1: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Renders one view of a scene.

    Args:
        scene: from `make_scene`.
        K: intrinsics [3, 3] (integer pixel coordinates are pixel centres).
        cam_from_world: world -> camera pose [4, 4].
        height, width: image size in pixels.
        supersampling: the image averages supersampling x supersampling rays
            per pixel (anti-aliasing); depth always comes from the pixel centre.
        radial_k1: lens distortion (`raycast.pixel_rays`); 0: pinhole.

    Returns:
        image: float32 RGB [H, W, 3] in [0, 1].
        depth: float32 z-depth [H, W] of the ray through each pixel centre, in metres.

    Raises:
        InputError: on a bad size or pose, or if a ray escapes the scene
            (a camera placed outside it).
    """
    check_size(height, width)
    if supersampling < 1:
        raise InputError(f"supersampling must be >= 1, got {supersampling}")
    K = np.asarray(K, np.float64)
    cam_from_world = np.asarray(cam_from_world, np.float64)
    if K.shape != (3, 3) or cam_from_world.shape != (4, 4):
        raise InputError(
            f"K must be [3, 3] and cam_from_world [4, 4], got {K.shape}, {cam_from_world.shape}"
        )

    directions, centre = pixel_rays(K, cam_from_world, height, width, [0.0], radial_k1)
    depth, _ = cast(scene.surfaces, centre, directions)
    offsets = (np.arange(supersampling) + 0.5) / supersampling - 0.5
    directions, centre = pixel_rays(K, cam_from_world, height, width, offsets, radial_k1)
    nearest, index = cast(scene.surfaces, centre, directions)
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

    Returns:
        The rendered views with their depth, intrinsics and poses.

    Raises:
        InputError: on an unknown kind, a bad size or a baseline that is not positive.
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
    kind: str, seed: int, num_frames: int = 12, height: int = 240, width: int = 320, radial_k1: float = 0.0
) -> Sequence:
    """Renders a moving-camera sequence (walk with pan and tilt) of a scene drawn from `seed`.

    Args:
        kind: "indoor" (0.1-0.3 m per frame) or "outdoor" (0.5-1.2 m per frame).
        seed: scene seed.
        num_frames: N >= 2 frames; long sequences walk slower to stay in free space.
        height, width: image size in pixels.
        radial_k1: lens distortion of every frame (`raycast.pixel_rays`; phone and action
            cameras: about 0.1-0.2); 0: pinhole.

    Returns:
        The rendered frames with their depth, intrinsics and poses.

    Raises:
        InputError: on an unknown kind, a bad size or fewer than 2 frames.
    """
    if num_frames < 2:
        raise InputError(f"num_frames must be >= 2, got {num_frames}")
    scene = make_scene(kind, seed)
    K = default_intrinsics(height, width)
    poses = np.stack([scene.path.cam_from_world(i, num_frames) for i in range(num_frames)])
    views = [render(scene, K, pose, height, width, radial_k1=radial_k1) for pose in poses]
    images = np.stack([image for image, _ in views])
    depths = np.stack([depth for _, depth in views])
    return Sequence(images, depths, K, poses, kind, int(seed), float(radial_k1))
