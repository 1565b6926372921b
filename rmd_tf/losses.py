"""The self-supervised loss of RealMonoDepth (paper eq. 3-7), every term in float32.

Per scale s and view k (target k, source the other view):

    L = Σ_s Σ_k λ_ph L_ph + λ_ssim L_ssim + λ_gc L_gc + (λ_s / s) L_smooth

Each term is declared once in the registry `TERMS` (`rmd_tf.loss_config`, free of TensorFlow so
the flags can be defined without it): its name, its paper weight and the help of its
`--<name>_weight` flag. Its function, from a `Reconstruction` (one view rebuilt from the other at
one scale) to a per-sample value, is the entry of the same name in `TERM_FUNCTIONS` here.
`total_loss` loops over the registry, so a new term is one function here and one entry in each
of the two dicts (the README's "Adding a loss term").

Choices the paper leaves open, decided here:

* Multi-scale: the relative depth of every scale is upsampled (bilinear) to
  full resolution before the scale transform and the warp, as in Monodepth2,
  so every scale is supervised by the full-resolution images. Smoothness is
  taken on each scale's own D_rel against the image resized to that scale.
* Masked means divide by the number of valid pixels (zero when none is valid).
* SSIM: the loss map is (1 - SSIM) clipped to [0, 2], per eq. (4), not
  Monodepth2's (1 - SSIM) / 2; it is masked like the L1 term.
* Adaptive smoothness weight α(p) = exp(-c L_ph(p) / σ), σ = 1 / mean L_ph
  (mean over valid pixels), held constant (stop-gradient): letting gradients
  flow into α would reward a larger photometric error with less smoothing.
* Sobel filters are divided by 8, so a unit ramp has gradient 1 and the edge
  weight exp(-|∂I|) has the scale of the usual finite differences.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import tensorflow as tf

from rmd_tf.loss_config import MAX_SCALES, TERMS, LossConfig, LossTerm  # noqa: F401  (re-exported)
from rmd_tf.geometry import WarpResult, check_image, check_pose, inverse_pose, warp
from rmd_tf.model.scale import scale_transform

SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2


class View(NamedTuple):
    """One view of a pair, as the loss sees it.

    Attributes:
        image: I [B, H, W, 3] float32 in [0, 1] (un-jittered).
        relative_depths: D_rel per output scale: [B, H/s, W/s, 1] for s = 1, 2, 4, 8.
        median_depth: μ [B] (unused without the scale transform).
        K: full-resolution intrinsics [B, 3, 3].
    """

    image: tf.Tensor
    relative_depths: list
    median_depth: tf.Tensor | None
    K: tf.Tensor


class Reconstruction(NamedTuple):
    """The target view rebuilt from the source view at one output scale: what a term reads.

    Attributes:
        target: the target view.
        scale: s (1, 2, 4, 8); the depths were upsampled from 1/s to full resolution.
        relative_depth: the target's D_rel at scale s [B, H/s, W/s, 1] float32.
        warped: the source image and depth warped into the target, full resolution.
        photometric: the L1 photometric map L_ph [B, H, W, 1] (eq. 3).
    """

    target: View
    scale: int
    relative_depth: tf.Tensor
    warped: WarpResult
    photometric: tf.Tensor


class LossOutput(NamedTuple):
    """Result of `total_loss`.

    Attributes:
        total: weighted loss per sample [B].
        terms: unweighted terms per sample [B], keyed by the names of `TERMS`
            (summed over scales and views) and "<term>/scale<s>" (summed over views).
        outputs: tensors for summaries: "depth1" (real depth of view 1 at full
            resolution, scale 1), "reconstruction1" and "mask1".
    """

    total: tf.Tensor
    terms: dict
    outputs: dict


# ------------------------------------------------------------------ helpers
def masked_mean(values: tf.Tensor, mask: tf.Tensor) -> tf.Tensor:
    """Mean of `values` [B, H, W, C] over pixels where `mask` [B, H, W, 1] is 1, per sample [B]."""
    channels = tf.cast(tf.shape(values)[-1], values.dtype)
    total = tf.reduce_sum(values * mask, axis=[1, 2, 3])
    count = tf.reduce_sum(mask, axis=[1, 2, 3]) * channels
    return tf.math.divide_no_nan(total, count)


def _reflect_pad(x: tf.Tensor) -> tf.Tensor:
    return tf.pad(x, [[0, 0], [1, 1], [1, 1], [0, 0]], mode="REFLECT")


# Both 3x3 filters are separable, and are computed as two 1-D passes. Measured on
# 2 x 256 x 512 x 3, forward and backward, under XLA (the loss is compiled with it by default)
# on the 2-core CPU: SSIM with a 3x3 average pool 67 ms, with a 3x1 and a 1x3 pool 34 ms;
# the smoothness term with a depthwise-convolution Sobel 144 ms, with sums of shifted slices
# 9.8 ms (XLA fuses slices and adds with the element-wise ops around them; its depthwise
# convolution and that op's gradient run as separate slow loops). Sums of shifted slices were
# slower than pooling for SSIM's box filter (147 ms): its five filtered maps do not fuse.
def _rows3(padded: tf.Tensor, weights: tuple[float, float, float]) -> tf.Tensor:
    """Σ_a w_a x[i + a, :] over a padded [B, H + 2, W', C]: [B, H, W', C]."""
    height = tf.shape(padded)[1] - 2
    return (weights[0] * padded[:, :height] + weights[1] * padded[:, 1 : height + 1]
            + weights[2] * padded[:, 2 : height + 2])


def _cols3(padded: tf.Tensor, weights: tuple[float, float, float]) -> tf.Tensor:
    """Σ_b w_b x[:, j + b] over a padded [B, H', W + 2, C]: [B, H', W, C]."""
    width = tf.shape(padded)[2] - 2
    return (weights[0] * padded[:, :, :width] + weights[1] * padded[:, :, 1 : width + 1]
            + weights[2] * padded[:, :, 2 : width + 2])


def _box3(x: tf.Tensor) -> tf.Tensor:
    """Mean over each 3x3 neighbourhood, reflect padding, same size as x."""
    rows = tf.nn.avg_pool2d(_reflect_pad(x), [3, 1], 1, "VALID")
    return tf.nn.avg_pool2d(rows, [1, 3], 1, "VALID")


def ssim(x: tf.Tensor, y: tf.Tensor) -> tf.Tensor:
    """SSIM map [B, H, W, C] on 3x3 patches (average pooling, reflect padding)."""
    mu_x, mu_y = _box3(x), _box3(y)
    sigma_x = _box3(x * x) - mu_x * mu_x
    sigma_y = _box3(y * y) - mu_y * mu_y
    sigma_xy = _box3(x * y) - mu_x * mu_y
    numerator = (2.0 * mu_x * mu_y + SSIM_C1) * (2.0 * sigma_xy + SSIM_C2)
    denominator = (mu_x * mu_x + mu_y * mu_y + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
    return numerator / denominator


def sobel_gradients(x: tf.Tensor) -> tuple[tf.Tensor, tf.Tensor]:
    """Sobel derivatives (∂x, ∂y) of every channel of x [B, H, W, C], divided by 8.

    ∂x = [1, 2, 1]^T [-1, 0, 1] / 8 (cross-correlation, as a convolution layer), ∂y its
    transpose, on the reflect-padded input.
    """
    padded = _reflect_pad(x)
    smooth, difference = (0.125, 0.25, 0.125), (-1.0, 0.0, 1.0)
    return _rows3(_cols3(padded, difference), smooth), _cols3(_rows3(padded, difference), smooth)


# -------------------------------------------------------------------- terms
def photometric_map(target: tf.Tensor, reconstructed: tf.Tensor, mask: tf.Tensor) -> tf.Tensor:
    """L_k,ph(p) = |I_k(p) - I'_k(p)| M_k(p), mean over channels [B, H, W, 1] (eq. 3)."""
    return tf.reduce_mean(tf.abs(target - reconstructed), -1, keepdims=True) * mask


def ssim_loss(target: tf.Tensor, reconstructed: tf.Tensor, mask: tf.Tensor) -> tf.Tensor:
    """Masked mean of 1 - SSIM per sample [B] (eq. 4)."""
    dissimilarity = tf.clip_by_value(1.0 - ssim(target, reconstructed), 0.0, 2.0)
    return masked_mean(dissimilarity, mask)


def adaptive_weight(photometric: tf.Tensor, mask: tf.Tensor, c: float) -> tf.Tensor:
    """α(p) = exp(-c L_ph(p) / σ), σ = 1 / mean L_ph, as a constant [B, H, W, 1]."""
    mean_residual = masked_mean(photometric, mask)[:, None, None, None]
    return tf.stop_gradient(tf.exp(-c * photometric * mean_residual))


def smoothness_loss(relative_depth: tf.Tensor, image: tf.Tensor, alpha: tf.Tensor) -> tf.Tensor:
    """Edge-aware Sobel smoothness of D_rel weighted by α, mean per sample [B] (eq. 5).

    All three arguments share one resolution: D_rel [B, h, w, 1], image [B, h, w, 3],
    α [B, h, w, 1].
    """
    depth_dx, depth_dy = sobel_gradients(relative_depth)
    image_dx, image_dy = sobel_gradients(image)
    weight_x = tf.exp(-tf.reduce_mean(tf.abs(image_dx), -1, keepdims=True))
    weight_y = tf.exp(-tf.reduce_mean(tf.abs(image_dy), -1, keepdims=True))
    smooth = alpha * (tf.abs(depth_dx) * weight_x + tf.abs(depth_dy) * weight_y)
    return tf.reduce_mean(smooth, axis=[1, 2, 3])


def geometric_consistency_loss(
    projected_depth: tf.Tensor, sampled_depth: tf.Tensor, mask: tf.Tensor
) -> tf.Tensor:
    """Masked mean of |D - D'| / (D + D') per sample [B] (eq. 7, Bian et al.)."""
    denominator = projected_depth + sampled_depth
    usable = (mask > 0.0) & (denominator > 0.0)
    safe = tf.where(usable, denominator, tf.ones_like(denominator))
    difference = tf.where(usable, tf.abs(projected_depth - sampled_depth) / safe, 0.0)
    return masked_mean(difference, tf.cast(usable, mask.dtype))


def photometric_term(reconstruction: Reconstruction, config: LossConfig) -> tf.Tensor:
    """Masked mean of L_ph per sample [B] (eq. 3)."""
    return masked_mean(reconstruction.photometric, reconstruction.warped.mask)


def ssim_term(reconstruction: Reconstruction, config: LossConfig) -> tf.Tensor:
    """Masked mean of 1 - SSIM per sample [B] (eq. 4)."""
    warped = reconstruction.warped
    return ssim_loss(reconstruction.target.image, warped.image, warped.mask)


def geometric_term(reconstruction: Reconstruction, config: LossConfig) -> tf.Tensor:
    """|D - D'| / (D + D') per sample [B] (eq. 7)."""
    warped = reconstruction.warped
    return geometric_consistency_loss(warped.projected_depth, warped.sampled_depth, warped.mask)


def smoothness_term(reconstruction: Reconstruction, config: LossConfig) -> tf.Tensor:
    """Adaptive edge-aware smoothness per sample [B] (eq. 5-6), at the scale's own resolution.

    D_rel at 1/s against the target image and α, both area-downsampled to 1/s.
    """
    warped, scale = reconstruction.warped, reconstruction.scale
    alpha = adaptive_weight(reconstruction.photometric, warped.mask, config.smoothness_c)
    return smoothness_loss(
        reconstruction.relative_depth,
        _downsample(reconstruction.target.image, scale),
        _downsample(alpha, scale),
    )


# ----------------------------------------------------------------- registry
# The function of each term of `TERMS` (rmd_tf.loss_config): its per-sample value [B] of one
# direction at one scale.
TERM_FUNCTIONS: dict[str, Callable[[Reconstruction, LossConfig], tf.Tensor]] = {
    "photometric": photometric_term,
    "ssim": ssim_term,
    "geometric": geometric_term,
    "smoothness": smoothness_term,
}
if set(TERM_FUNCTIONS) != set(TERMS):
    raise ImportError(f"rmd_tf.losses: TERM_FUNCTIONS {sorted(TERM_FUNCTIONS)} must match TERMS {sorted(TERMS)}")


# ------------------------------------------------------------------- totals
def _upsample_to(x: tf.Tensor, like: tf.Tensor) -> tf.Tensor:
    return tf.image.resize(x, tf.shape(like)[1:3], method="bilinear")


def _downsample(x: tf.Tensor, factor: int) -> tf.Tensor:
    """Area downsampling by an integer factor (average pooling: XLA has no ResizeArea)."""
    return x if factor == 1 else tf.nn.avg_pool2d(x, factor, factor, "VALID")


def real_depth(view: View, scale_index: int, config: LossConfig) -> tf.Tensor:
    """D of a view from its D_rel at one scale, upsampled to full resolution first [B, H, W, 1]."""
    relative = _upsample_to(tf.cast(view.relative_depths[scale_index], tf.float32), view.image)
    return scale_transform(relative, view.median_depth, config.scale_transform)


def reconstruct(
    target: View, source: View, depths: tuple[tf.Tensor, tf.Tensor], T_source_from_target: tf.Tensor,
    scale_index: int,
) -> Reconstruction:
    """Warps the source view into the target (eq. 2) with the real depths (target, source)."""
    warped = warp(depths[0], source.image, target.K, source.K, T_source_from_target, depths[1])
    return Reconstruction(
        target=target,
        scale=2**scale_index,
        relative_depth=tf.cast(target.relative_depths[scale_index], tf.float32),
        warped=warped,
        photometric=photometric_map(target.image, warped.image, warped.mask),
    )


def total_loss(
    image1,
    image2,
    relative_depths1,
    relative_depths2,
    K1,
    K2,
    T_2_from_1,
    median_depth1=None,
    median_depth2=None,
    config: LossConfig = LossConfig(),
) -> LossOutput:
    """The full multi-scale loss of one batch of view pairs (paper eq. 8): Σ over `TERMS`.

    Args:
        image1, image2: the un-jittered views [B, H, W, 3] in [0, 1].
        relative_depths1, relative_depths2: D_rel of each view, a list of
            [B, H/s, W/s, 1] for s = 1, 2, 4, 8 (the network's outputs).
        K1, K2: full-resolution intrinsics [B, 3, 3].
        T_2_from_1: pose [B, 4, 4] from camera 1 to camera 2.
        median_depth1, median_depth2: μ of each view [B] (unused without the
            scale transform).
        config: loss weights and options.

    Returns:
        The per-sample total, every term (per scale too) and tensors for summaries.
    """
    views = (
        View(tf.cast(check_image("image1", image1, 3), tf.float32), relative_depths1, median_depth1, K1),
        View(tf.cast(check_image("image2", image2, 3), tf.float32), relative_depths2, median_depth2, K2),
    )
    T_2_from_1 = tf.cast(check_pose("T_2_from_1", T_2_from_1), tf.float32)
    T_source_from_target = (T_2_from_1, inverse_pose(T_2_from_1))  # target view 1, then view 2
    batch = tf.shape(views[0].image)[0]
    terms = {name: tf.zeros([batch]) for name in TERMS}
    total = tf.zeros([batch])
    outputs = {}
    for scale_index in range(config.num_scales):
        scale = 2**scale_index
        depths = [real_depth(view, scale_index, config) for view in views]
        scale_terms = {name: tf.zeros([batch]) for name in TERMS}
        for k in (0, 1):
            reconstruction = reconstruct(
                views[k], views[1 - k], (depths[k], depths[1 - k]), T_source_from_target[k], scale_index
            )
            for name in TERMS:
                scale_terms[name] += TERM_FUNCTIONS[name](reconstruction, config)
            if scale_index == 0 and k == 0:
                warped = reconstruction.warped
                outputs = {"depth1": depths[0], "reconstruction1": warped.image, "mask1": warped.mask}
        weighted = [term.weight_at(config.weights[name], scale) * scale_terms[name] for name, term in TERMS.items()]
        total += sum(weighted[1:], start=weighted[0])
        for name in TERMS:
            terms[name] += scale_terms[name]
            terms[f"{name}/scale{scale}"] = scale_terms[name]
    return LossOutput(total, terms, outputs)
