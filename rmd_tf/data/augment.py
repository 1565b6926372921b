"""Geometry-consistent augmentation of a view pair (paper, "Implementation Details").

Each pair is flipped horizontally with some probability; then it is either scaled up and cropped
(50% of pairs by default) or, for the other pairs, colour-jittered. Geometric operations change
both views the same way and update K1, K2 and T_2_from_1 exactly with `rmd_tf.geometry`'s
helpers, so warping one augmented view into the other still reconstructs it. Colour jitter
(Monodepth2's ranges) produces the network's inputs only: the losses compare un-jittered images.

`resize_view`, which brings a view to the training size, lives here too: like the geometric
augmentation it relies on `tf.image.resize`'s half-pixel centres to keep K exact.

Everything here is pure TF on single (unbatched) pairs, so it runs inside a `tf.data` map.
Randomness is stateless: the parameters of a pair follow from a seed alone.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import NamedTuple

import tensorflow as tf

from rmd_tf.data.config import AugmentationConfig
from rmd_tf.errors import InputError
from rmd_tf.geometry import crop_intrinsics, flip_intrinsics, flip_pose, scale_intrinsics

# The stateless RNG algorithm, fixed so a seed gives the same pairs on every device.
RNG_ALGORITHM = "philox"


class GeometryParams(NamedTuple):
    """Geometric augmentation of one pair (scalar tensors, or Python values in tests).

    Attributes:
        flip: bool, flip both views horizontally (done first).
        scale: float32 upscaling factor s >= 1; 1 means no scale + crop.
        crop_x, crop_y: float32 in [0, 1], where the crop lies within the margin the upscaling
            opened: 0 keeps the left/top edge, 1 the right/bottom edge.
    """

    flip: tf.Tensor
    scale: tf.Tensor
    crop_x: tf.Tensor
    crop_y: tf.Tensor


class ColourParams(NamedTuple):
    """Colour jitter of one pair; both views get the same jitter, as in Monodepth2.

    Attributes:
        apply: bool, jitter this pair at all.
        brightness, contrast, saturation: float32 blend factors (1 = unchanged).
        hue: float32 hue rotation as a fraction of the colour circle.
    """

    apply: tf.Tensor
    brightness: tf.Tensor
    contrast: tf.Tensor
    saturation: tf.Tensor
    hue: tf.Tensor


def identity_geometry() -> GeometryParams:
    """Parameters that leave a pair unchanged."""
    return GeometryParams(tf.constant(False), tf.constant(1.0), tf.constant(0.0), tf.constant(0.0))


def sample_augmentation(
    seed: tf.Tensor, config: AugmentationConfig
) -> tuple[GeometryParams, ColourParams]:
    """Draws the augmentation of one pair from a stateless seed.

    Args:
        seed: int32 or int64 [2], e.g. from `tf.random.experimental.stateless_fold_in`.
        config: probabilities and ranges.
    """
    u = tf.random.stateless_uniform([9], seed, alg=RNG_ALGORITHM)

    def within(value, bounds):
        return bounds[0] + value * (bounds[1] - bounds[0])

    scale_crop = u[1] < config.scale_crop_probability
    geometry = GeometryParams(
        flip=u[0] < config.flip_probability,
        scale=tf.where(scale_crop, within(u[2], config.scale_range), 1.0),
        crop_x=u[3],
        crop_y=u[4],
    )
    colour = ColourParams(
        apply=tf.logical_not(scale_crop),
        brightness=within(u[5], config.brightness_range),
        contrast=within(u[6], config.contrast_range),
        saturation=within(u[7], config.saturation_range),
        hue=within(u[8], (-config.hue_delta, config.hue_delta)),
    )
    return geometry, colour


def augment_geometry(
    views: Mapping[str, tf.Tensor],
    K1: tf.Tensor,
    K2: tf.Tensor,
    T_2_from_1: tf.Tensor,
    params: GeometryParams,
) -> tuple[dict[str, tf.Tensor], tf.Tensor, tf.Tensor, tf.Tensor]:
    """Flips, scales and crops every tensor of a pair alike and updates the cameras to match.

    The same operation applies to every entry of `views` (both images, and in tests the
    depth maps too), so the output keeps the training size. Resizing is bilinear with
    half-pixel centres, which is what `geometry.scale_intrinsics` assumes; both views are
    cropped at the same offset, and each keeps its own K.

    Args:
        views: name -> float tensor [H, W, C] (static H, W, shared by all entries).
        K1, K2: intrinsics [3, 3] of view 1 and view 2 at [H, W].
        T_2_from_1: relative pose [4, 4].
        params: from `sample_augmentation` (or `identity_geometry`).

    Returns:
        (views [H, W, C] each, K1, K2, T_2_from_1) after the augmentation.
    """
    views, (K1, K2), (T_2_from_1,) = augment_views(views, [K1, K2], [T_2_from_1], params)
    return views, K1, K2, T_2_from_1


def augment_views(
    views: Mapping[str, tf.Tensor], Ks: Sequence[tf.Tensor], poses: Sequence[tf.Tensor], params: GeometryParams,
) -> tuple[dict[str, tf.Tensor], list[tf.Tensor], list[tf.Tensor]]:
    """`augment_geometry` for any number of views: every camera's K [3, 3] and every relative
    pose [4, 4] between two of them (T_k_from_1) updated alike."""
    views = {name: tf.convert_to_tensor(view, tf.float32) for name, view in views.items()}
    height, width = _static_size(views)
    Ks = [tf.convert_to_tensor(K, tf.float32) for K in Ks]
    poses = [tf.convert_to_tensor(T, tf.float32) for T in poses]
    flip = tf.convert_to_tensor(params.flip, tf.bool)

    def flipped() -> dict[str, tf.Tensor]:
        return {name: tf.reverse(view, [1]) for name, view in views.items()}

    # tf.cond, not tf.where: a select broadcast over whole images costs ~4x a reverse.
    views = tf.cond(flip, flipped, lambda: dict(views))
    Ks = [tf.where(flip, flip_intrinsics(K, width), K) for K in Ks]
    # Mirroring both cameras conjugates their relative pose by diag(-1, 1, 1).
    poses = [tf.where(flip, flip_pose(T), T) for T in poses]

    scale = tf.convert_to_tensor(params.scale, tf.float32)
    scaled_height = tf.cast(tf.round(scale * height), tf.int32)
    scaled_width = tf.cast(tf.round(scale * width), tf.int32)
    # The exact factors of the integer-sized resize, not s itself, define the new K.
    scale_x = tf.cast(scaled_width, tf.float32) / width
    scale_y = tf.cast(scaled_height, tf.float32) / height
    x0 = _offset(params.crop_x, scaled_width - width)
    y0 = _offset(params.crop_y, scaled_height - height)
    scaled = scale > 1.0

    def scale_and_crop() -> dict[str, tf.Tensor]:
        out = {}
        for name, view in views.items():
            resized = tf.image.resize(view, tf.stack([scaled_height, scaled_width]))
            out[name] = tf.slice(resized, tf.stack([y0, x0, 0]), [height, width, view.shape[-1]])
        return out

    views = tf.cond(scaled, scale_and_crop, lambda: dict(views))
    Ks = [tf.where(scaled, crop_intrinsics(scale_intrinsics(K, scale_x, scale_y), x0, y0), K) for K in Ks]
    return views, Ks, poses


def resize_view(
    image: tf.Tensor, K: tf.Tensor, size: tuple[int, int]
) -> tuple[tf.Tensor, tf.Tensor]:
    """Resizes one view [h, w, C] to `size` (H, W) and its intrinsics [3, 3] with it.

    Bilinear with half-pixel centres (as `geometry.scale_intrinsics` assumes) and antialiasing,
    which only matters when shrinking. x and y scale separately (W / w, H / h), so the aspect
    ratio may change: fx and fy absorb it.
    """
    stored = tf.cast(tf.shape(image)[:2], tf.float32)
    resized = tf.image.resize(image, size, antialias=True)
    return resized, scale_intrinsics(K, size[1] / stored[1], size[0] / stored[0])


def jitter_colour(image: tf.Tensor, params: ColourParams) -> tf.Tensor:
    """Brightness, contrast, saturation and hue jitter of one image [H, W, 3] in [0, 1].

    Brightness, contrast and saturation are torchvision's blends (with black, the mean grey
    level, the grey image), clipped to [0, 1] after each step as torchvision does; the hue
    rotation is `tf.image.adjust_hue`. When `params.apply` is false the image is returned as is.
    """

    def jittered() -> tf.Tensor:
        out = tf.clip_by_value(image * params.brightness, 0.0, 1.0)
        mean = tf.reduce_mean(tf.image.rgb_to_grayscale(out))
        out = tf.clip_by_value(mean + params.contrast * (out - mean), 0.0, 1.0)
        grey = tf.image.rgb_to_grayscale(out)
        out = tf.clip_by_value(grey + params.saturation * (out - grey), 0.0, 1.0)
        return tf.clip_by_value(tf.image.adjust_hue(out, params.hue), 0.0, 1.0)

    return tf.cond(tf.convert_to_tensor(params.apply, tf.bool), jittered, lambda: image)


def _static_size(views: Mapping[str, tf.Tensor]) -> tuple[int, int]:
    sizes = {tuple(view.shape[:2]) for view in views.values()}
    if len(sizes) != 1 or None in next(iter(sizes)):
        raise InputError(f"views must share one static [H, W], got sizes {sorted(sizes, key=str)}")
    height, width = next(iter(sizes))
    return int(height), int(width)


def _offset(fraction, margin: tf.Tensor) -> tf.Tensor:
    """Integer crop offset in [0, margin] at `fraction` of the margin."""
    fraction = tf.convert_to_tensor(fraction, tf.float32)
    return tf.cast(tf.round(fraction * tf.cast(margin, tf.float32)), tf.int32)
