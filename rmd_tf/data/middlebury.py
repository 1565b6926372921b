"""The Middlebury 2014 "Motorcycle" stereo pair that scikit-image ships: real data, offline.

scikit-image stores it downsampled by exactly 4 (741 x 500) with the left
ground-truth disparity in quarter-resolution pixels (inf where unknown).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from rmd_tf.poses import pose_matrix

# Full-resolution calibration of Motorcycle (Middlebury 2014, calib.txt).
FOCAL = 3979.911
CX_LEFT = 1244.772
CX_RIGHT = 1369.115
CY = 1019.507
BASELINE_M = 0.193001
DOWNSAMPLE = 4


@dataclasses.dataclass(frozen=True)
class StereoSample:
    """A calibrated stereo pair with ground truth for the left view.

    Attributes:
        left, right: RGB float32 [H, W, 3] in [0, 1].
        disparity: left disparity in pixels [H, W], NaN where unknown.
        depth: left z-depth in metres [H, W], 0 where unknown.
        valid: where the depth is known [H, W] bool.
        K_left, K_right: intrinsics [3, 3] at this resolution.
        T_right_from_left: pose [4, 4], translation (-B, 0, 0).
        baseline: B in metres.
    """

    left: np.ndarray
    right: np.ndarray
    disparity: np.ndarray
    depth: np.ndarray
    valid: np.ndarray
    K_left: np.ndarray
    K_right: np.ndarray
    T_right_from_left: np.ndarray
    baseline: float


def _quarter_intrinsics(cx: float) -> np.ndarray:
    f = FOCAL / DOWNSAMPLE
    # Half-pixel-centre resize (see rmd_tf.geometry): c' = s (c + 0.5) - 0.5.
    scale = 1.0 / DOWNSAMPLE
    return np.array(
        [
            [f, 0.0, scale * (cx + 0.5) - 0.5],
            [0.0, f, scale * (CY + 0.5) - 0.5],
            [0.0, 0.0, 1.0],
        ]
    )


def load_motorcycle() -> StereoSample:
    """Loads Motorcycle from scikit-image with its calibration and metric depth."""
    from skimage import data  # noqa: PLC0415  (scikit-image is slow to import)

    left, right, disparity = data.stereo_motorcycle()
    disparity = np.where(np.isfinite(disparity), disparity, np.nan).astype(np.float32)
    K_left = _quarter_intrinsics(CX_LEFT)
    K_right = _quarter_intrinsics(CX_RIGHT)
    doffs = K_right[0, 2] - K_left[0, 2]
    with np.errstate(invalid="ignore"):
        depth = BASELINE_M * K_left[0, 0] / (disparity + doffs)
    valid = np.isfinite(depth) & (depth > 0)
    return StereoSample(
        left=left.astype(np.float32) / 255.0,
        right=right.astype(np.float32) / 255.0,
        disparity=disparity,
        depth=np.where(valid, depth, 0.0).astype(np.float32),
        valid=valid,
        K_left=K_left,
        K_right=K_right,
        T_right_from_left=pose_matrix(np.eye(3), [-BASELINE_M, 0.0, 0.0]),
        baseline=BASELINE_M,
    )
