"""Sparse points from two views with known calibration: SIFT matches, epipolar check, triangulation.

This is how μ is obtained where the poses are known (KITTI's calibrated rig, the
Mannequin Challenge's released poses): features are matched, matches that
violate the known epipolar geometry are dropped (along rectified rows for a
rectified rig), and the rest are triangulated with the known projection
matrices. NumPy and OpenCV only; conventions as in `rmd_tf.geometry`.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from rmd_tf.errors import InputError

# Lowe's ratio test threshold, chosen on the Middlebury pair.
RATIO = 0.8


@dataclasses.dataclass(frozen=True)
class TwoViewPoints:
    """Triangulated correspondences of one view pair.

    Attributes:
        pixels1, pixels2: matched keypoints (u, v) [N, 2] in each image.
        depth1, depth2: z of each point in camera 1 and camera 2 [N].
        error: the larger reprojection error of the two views, pixels [N].
    """

    pixels1: np.ndarray
    pixels2: np.ndarray
    depth1: np.ndarray
    depth2: np.ndarray
    error: np.ndarray

    def __len__(self) -> int:
        return len(self.depth1)


def _gray_uint8(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim not in (2, 3):
        raise InputError(f"image must be [H, W] or [H, W, C], got shape {image.shape}")
    if image.dtype != np.uint8:
        image = np.clip(np.asarray(image, np.float64) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    if image.ndim == 3:
        image = cv2.cvtColor(image[..., :3], cv2.COLOR_RGB2GRAY)
    return image


def sift_matches(image1: np.ndarray, image2: np.ndarray, ratio: float = RATIO):
    """SIFT keypoints matched with Lowe's ratio test.

    Args:
        image1, image2: RGB (uint8, or float in [0, 1]) or grayscale images.

    Returns:
        pixels1, pixels2 [N, 2] float64 (u, v), pixel-centre coordinates.
    """
    sift = cv2.SIFT_create()
    keys1, desc1 = sift.detectAndCompute(_gray_uint8(image1), None)
    keys2, desc2 = sift.detectAndCompute(_gray_uint8(image2), None)
    if desc1 is None or desc2 is None or len(keys1) < 2 or len(keys2) < 2:
        return np.zeros((0, 2)), np.zeros((0, 2))
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(desc1, desc2, k=2)
    good = [m for m, n in (p for p in pairs if len(p) == 2) if m.distance < ratio * n.distance]
    pixels1 = np.array([keys1[m.queryIdx].pt for m in good], np.float64).reshape(-1, 2)
    pixels2 = np.array([keys2[m.trainIdx].pt for m in good], np.float64).reshape(-1, 2)
    # OpenCV keypoint coordinates already put integer values at pixel centres.
    return pixels1, pixels2


def _skew(vector: np.ndarray) -> np.ndarray:
    x, y, z = vector
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def fundamental_matrix(K1: np.ndarray, K2: np.ndarray, T_2_from_1: np.ndarray) -> np.ndarray:
    """F with x2^T F x1 = 0 for matching homogeneous pixels x1, x2."""
    R, t = T_2_from_1[:3, :3], T_2_from_1[:3, 3]
    essential = _skew(t) @ R
    return np.linalg.inv(K2).T @ essential @ np.linalg.inv(K1)


def epipolar_distance(pixels1, pixels2, K1, K2, T_2_from_1) -> np.ndarray:
    """Symmetric point-to-epipolar-line distance in pixels [N]."""
    F = fundamental_matrix(np.asarray(K1, float), np.asarray(K2, float), np.asarray(T_2_from_1, float))
    x1 = np.concatenate([pixels1, np.ones((len(pixels1), 1))], 1)
    x2 = np.concatenate([pixels2, np.ones((len(pixels2), 1))], 1)
    lines2 = x1 @ F.T  # epipolar lines in image 2
    lines1 = x2 @ F  # epipolar lines in image 1
    residual = np.abs(np.sum(x2 * lines2, 1))
    d2 = residual / np.maximum(np.hypot(lines2[:, 0], lines2[:, 1]), 1e-12)
    d1 = residual / np.maximum(np.hypot(lines1[:, 0], lines1[:, 1]), 1e-12)
    return np.maximum(d1, d2)


def triangulate(pixels1, pixels2, K1, K2, T_2_from_1) -> TwoViewPoints:
    """Linear (DLT) triangulation with camera 1 as the reference frame."""
    K1, K2, T = (np.asarray(a, np.float64) for a in (K1, K2, T_2_from_1))
    P1 = K1 @ np.eye(4)[:3]
    P2 = K2 @ T[:3]
    if len(pixels1) == 0:
        empty = np.zeros(0)
        return TwoViewPoints(np.zeros((0, 2)), np.zeros((0, 2)), empty, empty, empty)
    homogeneous = cv2.triangulatePoints(P1, P2, pixels1.T, pixels2.T)
    with np.errstate(divide="ignore", invalid="ignore"):
        points1 = (homogeneous[:3] / homogeneous[3]).T
    points2 = points1 @ T[:3, :3].T + T[:3, 3]
    errors = []
    for K, points, pixels in ((K1, points1, pixels1), (K2, points2, pixels2)):
        with np.errstate(divide="ignore", invalid="ignore"):
            projected = points @ K.T
            projected = projected[:, :2] / projected[:, 2:3]
        errors.append(np.linalg.norm(projected - pixels, axis=1))
    return TwoViewPoints(
        pixels1, pixels2, points1[:, 2], points2[:, 2], np.maximum(errors[0], errors[1])
    )


def calibrated_pair_points(
    image1: np.ndarray,
    image2: np.ndarray,
    K1: np.ndarray,
    K2: np.ndarray,
    T_2_from_1: np.ndarray,
    max_epipolar_px: float = 1.0,
    max_reprojection_px: float = 1.0,
    ratio: float = RATIO,
) -> TwoViewPoints:
    """Matched, epipolar-consistent, triangulated points in front of both cameras.

    For a rectified rig the epipolar check is |Δy| < max_epipolar_px, the
    "features matched along rectified rows" of the paper's KITTI preprocessing.
    """
    pixels1, pixels2 = sift_matches(image1, image2, ratio)
    if len(pixels1):
        keep = epipolar_distance(pixels1, pixels2, K1, K2, T_2_from_1) < max_epipolar_px
        pixels1, pixels2 = pixels1[keep], pixels2[keep]
    points = triangulate(pixels1, pixels2, K1, K2, T_2_from_1)
    good = (
        np.isfinite(points.depth1)
        & np.isfinite(points.depth2)
        & (points.depth1 > 0)
        & (points.depth2 > 0)
        & (points.error < max_reprojection_px)
    )
    return TwoViewPoints(*(np.asarray(field)[good] for field in dataclasses.astuple(points)))
