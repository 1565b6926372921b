"""Camera conventions, projection and the differentiable warp.

This is the one module that knows the conventions; everything else calls it.

* Images are float32 RGB in [0, 1], NHWC.
* Pixel coordinates: integer (u, v) is the centre of column u / row v, and the
  intrinsics K [3, 3] map camera coordinates to these coordinates.
* Cameras use OpenCV axes: x right, y down, z forward. Depth is z-depth.
* A pose `T_b_from_a` [4, 4] maps points in camera a to camera b:
  X_b = R X_a + t. COLMAP's `cam_from_world` is world -> camera, so
  T_2_from_1 = cam2_from_world @ inverse(cam1_from_world).
* Resizing by s with half-pixel centres (as `tf.image.resize`):
  fx' = s fx, cx' = s (cx + 0.5) - 0.5 (same for y).
* Cropping at (x0, y0): cx' = cx - x0, cy' = cy - y0.
* Flipping both views horizontally (width W): cx' = W - 1 - cx, and the
  relative pose is conjugated by F = diag(-1, 1, 1): R' = F R F, t' = F t.

The bilinear sampler has the semantics of tensorflow-addons' `resampler`
(absolute pixel coordinates, corners outside the image contribute zero), which
this project replaces because tensorflow-addons no longer runs on TF 2.21.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import tensorflow as tf

from rmd_tf.errors import InputError
from rmd_tf.poses import invert_pose, pose_matrix, relative_pose  # noqa: F401  (re-exported)

# Points closer than this to the camera plane (in the scene's units) cannot be
# projected; they are marked invalid instead of dividing by ~0.
MIN_DEPTH = 1e-6
# Projections within this many pixels outside the image still count as inside,
# so round-off on the border pixels of an identity warp does not drop them.
BORDER_TOLERANCE = 1e-3


# ----------------------------------------------------------------- validation
def check_shape(name: str, tensor, rank: int, trailing: tuple = ()) -> tf.Tensor:
    """Converts `tensor` to float32 and checks its rank and trailing dimensions.

    Raises:
        InputError: naming `name`, when the static rank or trailing dims differ.
    """
    tensor = tf.convert_to_tensor(tensor)
    if not tensor.dtype.is_floating:
        raise InputError(f"{name} must be a floating tensor, got dtype {tensor.dtype.name}")
    shape = tensor.shape
    if shape.rank is not None:
        if shape.rank != rank:
            raise InputError(f"{name} must have rank {rank}, got shape {shape}")
        for expected, actual in zip(reversed(trailing), reversed(shape.as_list())):
            if expected is not None and actual is not None and expected != actual:
                raise InputError(
                    f"{name} must have trailing dimensions {trailing}, got shape {shape}"
                )
    return tensor


def _is_eager(tensor) -> bool:
    return tf.executing_eagerly() and hasattr(tensor, "numpy")


def check_intrinsics(name: str, K) -> tf.Tensor:
    """Checks a batch of intrinsics [B, 3, 3].

    Shapes are always checked; values (finite, fx and fy non-zero, last row
    [0, 0, 1], no K[1, 0]) only in eager mode. Inside a compiled graph value
    checks would cost a host round-trip on every step; the manifest validator
    checks the data once instead.
    """
    K = check_shape(name, K, 3, (3, 3))
    if _is_eager(K):
        values = K.numpy().astype(np.float64)
        if not np.all(np.isfinite(values)):
            raise InputError(f"{name} has non-finite entries")
        if np.any(np.abs(values[:, 0, 0]) < 1e-12) or np.any(np.abs(values[:, 1, 1]) < 1e-12):
            raise InputError(f"{name} is singular (fx or fy is 0)")
        if not np.allclose(values[:, 2], [0.0, 0.0, 1.0]) or np.any(values[:, 1, 0] != 0):
            raise InputError(f"{name} must be upper triangular with last row [0, 0, 1]")
    return K


def check_pose(name: str, T) -> tf.Tensor:
    """Checks a batch of rigid poses [B, 4, 4] (values only in eager mode)."""
    T = check_shape(name, T, 3, (4, 4))
    if _is_eager(T):
        values = T.numpy().astype(np.float64)
        if not np.all(np.isfinite(values)):
            raise InputError(f"{name} has non-finite entries")
        if not np.allclose(values[:, 3], [0.0, 0.0, 0.0, 1.0]):
            raise InputError(f"{name} must have last row [0, 0, 0, 1]")
    return T


def check_image(name: str, image, channels: int | None = None) -> tf.Tensor:
    """Checks an NHWC batch [B, H, W, C]."""
    return check_shape(name, image, 4, (channels,) if channels else ())


# ------------------------------------------------------------------ intrinsics
def invert_intrinsics(K: tf.Tensor) -> tf.Tensor:
    """Closed-form inverse of upper-triangular intrinsics [..., 3, 3].

    Closed form rather than `tf.linalg.inv`: exact to float round-off and cheap
    under XLA.
    """
    fx, skew, cx = K[..., 0, 0], K[..., 0, 1], K[..., 0, 2]
    fy, cy = K[..., 1, 1], K[..., 1, 2]
    zero, one = tf.zeros_like(fx), tf.ones_like(fx)
    rows = [
        tf.stack([1.0 / fx, -skew / (fx * fy), (skew * cy - cx * fy) / (fx * fy)], -1),
        tf.stack([zero, 1.0 / fy, -cy / fy], -1),
        tf.stack([zero, zero, one], -1),
    ]
    return tf.stack(rows, -2)


def scale_intrinsics(K: tf.Tensor, scale_x, scale_y) -> tf.Tensor:
    """Intrinsics [..., 3, 3] of the image resized by (scale_x, scale_y), half-pixel centres."""
    K = tf.convert_to_tensor(K)
    sx = tf.cast(scale_x, K.dtype)
    sy = tf.cast(scale_y, K.dtype)
    row0 = tf.stack([K[..., 0, 0] * sx, K[..., 0, 1] * sx, sx * (K[..., 0, 2] + 0.5) - 0.5], -1)
    row1 = tf.stack([K[..., 1, 0] * sy, K[..., 1, 1] * sy, sy * (K[..., 1, 2] + 0.5) - 0.5], -1)
    return tf.stack([row0, row1, K[..., 2, :]], -2)


def crop_intrinsics(K: tf.Tensor, x0, y0) -> tf.Tensor:
    """Intrinsics [..., 3, 3] of the crop whose top-left pixel is (x0, y0)."""
    K = tf.convert_to_tensor(K)
    shift = tf.stack([tf.cast(x0, K.dtype), tf.cast(y0, K.dtype), tf.zeros((), K.dtype)])
    offset = tf.pad(shift[:, None], [[0, 0], [2, 0]])  # [3, 3], only column 2 non-zero
    return K - offset


def flip_intrinsics(K: tf.Tensor, width) -> tf.Tensor:
    """Intrinsics [..., 3, 3] of the horizontally flipped image of width `width`.

    Pixels map as u' = W - 1 - u; together with mirrored camera points
    (X' = F X, F = diag(-1, 1, 1)) that gives cx' = W - 1 - cx, skew' = -skew.
    """
    K = tf.convert_to_tensor(K)
    w = tf.cast(width, K.dtype)
    row0 = tf.stack([K[..., 0, 0], -K[..., 0, 1], w - 1.0 - K[..., 0, 2]], -1)
    return tf.stack([row0, K[..., 1, :], K[..., 2, :]], -2)


def flip_pose(T: tf.Tensor) -> tf.Tensor:
    """Relative pose [..., 4, 4] between two views that were both flipped horizontally."""
    T = tf.convert_to_tensor(T)
    mirror = tf.constant([-1.0, 1.0, 1.0, 1.0], T.dtype)
    return T * mirror[:, None] * mirror[None, :]


# --------------------------------------------------------- projection in TF
def inverse_pose(T: tf.Tensor) -> tf.Tensor:
    """Inverse of rigid poses [..., 4, 4]: [R^T, -R^T t] (closed form, XLA-friendly)."""
    T = tf.convert_to_tensor(T)
    rotation_t = tf.linalg.matrix_transpose(T[..., :3, :3])
    translation = -tf.linalg.matvec(rotation_t, T[..., :3, 3])
    top = tf.concat([rotation_t, translation[..., None]], -1)
    return tf.concat([top, T[..., 3:, :]], -2)


def pixel_grid(height: int, width: int, dtype=tf.float32) -> tf.Tensor:
    """Pixel centres [H, W, 2] as (u, v)."""
    u = tf.range(width, dtype=dtype)
    v = tf.range(height, dtype=dtype)
    uu, vv = tf.meshgrid(u, v)
    return tf.stack([uu, vv], -1)


def backproject(depth: tf.Tensor, K: tf.Tensor) -> tf.Tensor:
    """Camera points [B, H, W, 3] of every pixel: depth * K^-1 [u, v, 1]^T.

    Args:
        depth: z-depth [B, H, W, 1].
        K: intrinsics of that image [B, 3, 3].
    """
    shape = tf.shape(depth)
    grid = pixel_grid(shape[1], shape[2], depth.dtype)
    homogeneous = tf.concat([grid, tf.ones_like(grid[..., :1])], -1)  # [H, W, 3]
    rays = tf.einsum("bij,hwj->bhwi", invert_intrinsics(K), homogeneous)
    return rays * depth


def transform_points(points: tf.Tensor, T_b_from_a: tf.Tensor) -> tf.Tensor:
    """Moves camera-a points [B, H, W, 3] into camera b with T_b_from_a [B, 4, 4]."""
    rotation = T_b_from_a[:, :3, :3]
    translation = T_b_from_a[:, None, None, :3, 3]
    return tf.einsum("bij,bhwj->bhwi", rotation, points) + translation


def project(points: tf.Tensor, K: tf.Tensor) -> tuple[tf.Tensor, tf.Tensor]:
    """Projects camera points [B, H, W, 3] with K [B, 3, 3].

    Returns:
        pixels [B, H, W, 2] as (u, v), and z [B, H, W, 1]. Points with
        z <= MIN_DEPTH get pixel (-1e4, -1e4), far outside any image, and
        finite gradients (double-where pattern).
    """
    camera = tf.einsum("bij,bhwj->bhwi", K, points)
    z = camera[..., 2:3]
    in_front = z > MIN_DEPTH
    safe_z = tf.where(in_front, z, tf.ones_like(z))
    pixels = tf.where(in_front, camera[..., :2] / safe_z, tf.fill(tf.shape(camera[..., :2]), -1e4))
    return pixels, z


def inside_image(pixels: tf.Tensor, height, width) -> tf.Tensor:
    """Boolean [B, H, W, 1]: pixel (u, v) lies within [0, W-1] x [0, H-1]."""
    w = tf.cast(width, pixels.dtype) - 1.0
    h = tf.cast(height, pixels.dtype) - 1.0
    u, v = pixels[..., 0:1], pixels[..., 1:2]
    tol = BORDER_TOLERANCE
    return (u >= -tol) & (u <= w + tol) & (v >= -tol) & (v <= h + tol)


def bilinear_sample(image: tf.Tensor, pixels: tf.Tensor) -> tf.Tensor:
    """Samples `image` [B, H, W, C] at absolute pixel coordinates [B, h, w, 2].

    Integer coordinates are pixel centres; each of the four corners that falls
    outside the image contributes zero (tensorflow-addons `resampler`
    semantics). Differentiable with respect to both arguments.

    Returns:
        [B, h, w, C] in the dtype of `image`.
    """
    shape = tf.shape(image)
    batch, height, width, channels = shape[0], shape[1], shape[2], shape[3]
    pixels = tf.cast(pixels, image.dtype)
    x, y = pixels[..., 0], pixels[..., 1]
    x0, y0 = tf.floor(x), tf.floor(y)
    wx1, wy1 = x - x0, y - y0
    wx0, wy0 = 1.0 - wx1, 1.0 - wy1
    flat = tf.reshape(image, [batch, -1, channels])
    out_shape = tf.concat([tf.shape(pixels)[:-1], [channels]], 0)
    w_max = tf.cast(width - 1, image.dtype)
    h_max = tf.cast(height - 1, image.dtype)

    def corner(xc, yc, weight):
        inside = (xc >= 0.0) & (xc <= w_max) & (yc >= 0.0) & (yc <= h_max)
        col = tf.cast(tf.clip_by_value(xc, 0.0, w_max), tf.int32)
        row = tf.cast(tf.clip_by_value(yc, 0.0, h_max), tf.int32)
        index = tf.reshape(row * width + col, [batch, -1])
        values = tf.reshape(tf.gather(flat, index, batch_dims=1), out_shape)
        return values * (weight * tf.cast(inside, image.dtype))[..., None]

    return (
        corner(x0, y0, wx0 * wy0)
        + corner(x0 + 1.0, y0, wx1 * wy0)
        + corner(x0, y0 + 1.0, wx0 * wy1)
        + corner(x0 + 1.0, y0 + 1.0, wx1 * wy1)
    )


class WarpResult(NamedTuple):
    """What warping a source view into the target view gives, all at target resolution.

    Attributes:
        image: source image sampled at the projected pixels [B, H, W, C].
        projected_depth: z of the target points in the source camera [B, H, W, 1].
        sampled_depth: source depth sampled at the projected pixels [B, H, W, 1]
            (None when no source depth was given).
        mask: 1.0 where the projection lands inside the source image with
            z > 0 and the target depth is positive and finite, else 0.0 [B, H, W, 1].
        pixels: projected pixel coordinates (u, v) in the source image [B, H, W, 2].
    """

    image: tf.Tensor
    projected_depth: tf.Tensor
    sampled_depth: tf.Tensor | None
    mask: tf.Tensor
    pixels: tf.Tensor


def warp(
    target_depth,
    source_image,
    K_target,
    K_source,
    T_source_from_target,
    source_depth=None,
) -> WarpResult:
    """Reconstructs the target view from the source view (paper eq. 2 and the sampling after it).

    Every target pixel is back-projected with its depth and K_target^-1, moved
    by T_source_from_target and projected with K_source; the source image (and
    depth, for the geometric consistency loss) is bilinearly sampled there.

    Args:
        target_depth: z-depth of the target view [B, H, W, 1].
        source_image: the other view [B, Hs, Ws, C].
        K_target, K_source: intrinsics [B, 3, 3] at the resolution of each tensor.
        T_source_from_target: relative pose [B, 4, 4].
        source_depth: optional z-depth of the source view [B, Hs, Ws, 1].

    Raises:
        InputError: on a wrong rank or shape, singular K or non-finite pose.
    """
    target_depth = check_image("target_depth", target_depth, 1)
    source_image = check_image("source_image", source_image)
    K_target = check_intrinsics("K_target", K_target)
    K_source = check_intrinsics("K_source", K_source)
    T_source_from_target = check_pose("T_source_from_target", T_source_from_target)
    if source_depth is not None:
        source_depth = check_image("source_depth", source_depth, 1)

    dtype = tf.float32
    target_depth = tf.cast(target_depth, dtype)
    valid_target = tf.math.is_finite(target_depth) & (target_depth > 0.0)
    # Unknown depth (0, inf, NaN in ground truth) must not turn into NaN pixels.
    target_depth = tf.where(valid_target, target_depth, tf.zeros_like(target_depth))
    points = backproject(target_depth, tf.cast(K_target, dtype))
    moved = transform_points(points, tf.cast(T_source_from_target, dtype))
    pixels, projected_depth = project(moved, tf.cast(K_source, dtype))

    source_shape = tf.shape(source_image)
    mask = inside_image(pixels, source_shape[1], source_shape[2])
    mask = mask & (projected_depth > MIN_DEPTH) & valid_target
    image = bilinear_sample(tf.cast(source_image, dtype), pixels)
    sampled = None
    if source_depth is not None:
        sampled = bilinear_sample(tf.cast(source_depth, dtype), pixels)
    return WarpResult(image, projected_depth, sampled, tf.cast(mask, dtype), pixels)
