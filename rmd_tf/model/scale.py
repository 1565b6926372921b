"""The scale transform (paper eq. 1): real depth D = μ · exp(D_rel)."""

from __future__ import annotations

import numpy as np
import tensorflow as tf

from rmd_tf.errors import InputError
from rmd_tf.geometry import check_shape

# exp() overflows float32 past ~88; ±20 already spans a depth ratio of e^40.
RELATIVE_DEPTH_LIMIT = 20.0


def check_median_depth(name: str, median_depth) -> tf.Tensor:
    """Checks μ [B]: rank 1, floating, and (in eager mode) finite and positive."""
    median_depth = check_shape(name, median_depth, 1)
    if tf.executing_eagerly() and hasattr(median_depth, "numpy"):
        values = median_depth.numpy()
        if not np.all(np.isfinite(values)) or np.any(values <= 0):
            raise InputError(f"{name} must be finite and > 0, got {values.tolist()}")
    return median_depth


def scale_transform(relative_depth, median_depth=None, enabled: bool = True) -> tf.Tensor:
    """Turns relative depth into real depth.

    Args:
        relative_depth: D_rel [B, H, W, 1] (network output).
        median_depth: μ [B], the median sparse-point depth of each image; required
            when `enabled`.
        enabled: False gives the paper's ablation "w/o ST": D = exp(D_rel).

    Returns:
        Real depth D [B, H, W, 1] float32, > 0.
    """
    relative_depth = check_shape("relative_depth", relative_depth, 4, (1,))
    relative_depth = tf.clip_by_value(
        tf.cast(relative_depth, tf.float32), -RELATIVE_DEPTH_LIMIT, RELATIVE_DEPTH_LIMIT
    )
    depth = tf.exp(relative_depth)
    if not enabled:
        return depth
    if median_depth is None:
        raise InputError("median_depth is required when the scale transform is enabled")
    median_depth = tf.cast(check_median_depth("median_depth", median_depth), tf.float32)
    return depth * median_depth[:, None, None, None]
