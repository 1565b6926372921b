"""μ: the median depth of the sparse points an image observes (the scale transform's input).

An image without enough good points gets no μ and is dropped with the reason;
a made-up μ would silently mis-scale every loss term of its pairs.
"""

from __future__ import annotations

import dataclasses

import numpy as np

MIN_POINTS = 20
MAX_REPROJECTION_ERROR_PX = 2.0


@dataclasses.dataclass(frozen=True)
class MedianDepth:
    """μ of one image, or the reason there is none.

    Attributes:
        value: the median z of the kept points, None when there are too few.
        num_points: how many points were kept.
        reason: empty when `value` is set, else why the image is dropped.
    """

    value: float | None
    num_points: int
    reason: str = ""


def median_depth(
    depths: np.ndarray,
    errors: np.ndarray | None = None,
    min_points: int = MIN_POINTS,
    max_reprojection_error: float = MAX_REPROJECTION_ERROR_PX,
) -> MedianDepth:
    """Median of the positive, finite depths whose reprojection error is under the threshold.

    Args:
        depths: z of the sparse points in this image's camera [N].
        errors: their reprojection errors in pixels [N] (None: all kept).
        min_points: fewer kept points than this gives no μ.
        max_reprojection_error: outlier threshold in pixels.
    """
    depths = np.asarray(depths, np.float64).ravel()
    keep = np.isfinite(depths) & (depths > 0)
    if errors is not None:
        errors = np.asarray(errors, np.float64).ravel()
        keep &= np.isfinite(errors) & (errors <= max_reprojection_error)
    count = int(keep.sum())
    if count < min_points:
        return MedianDepth(None, count, f"only {count} good sparse points (need {min_points})")
    return MedianDepth(float(np.median(depths[keep])), count)
