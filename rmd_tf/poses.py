"""Rigid poses on the NumPy side (float64), free of TensorFlow: devkits, preprocessing, rendering.

Conventions as in `rmd_tf.geometry` (which re-exports these): a pose T_b_from_a [4, 4] maps
points of frame a to frame b, x_b = R x_a + t.
"""

from __future__ import annotations

import numpy as np


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid poses [..., 4, 4] (NumPy, float64)."""
    T = np.asarray(T, np.float64)
    R, t = T[..., :3, :3], T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def relative_pose(cam2_from_world: np.ndarray, cam1_from_world: np.ndarray) -> np.ndarray:
    """T_2_from_1 [4, 4] from two world -> camera poses (COLMAP's cam_from_world)."""
    return np.asarray(cam2_from_world, np.float64) @ invert_pose(cam1_from_world)


def pose_matrix(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """A [4, 4] pose from a [3, 3] rotation and a [3] translation."""
    T = np.eye(4)
    T[:3, :3] = rotation
    T[:3, 3] = np.reshape(translation, 3)
    return T
