"""Rigid-motion helpers on 4x4 poses (pure numpy, OpenCV for Rodrigues).

Tangent vectors follow GTSAM's ``Pose3`` order ``xi = [rx, ry, rz, tx, ty, tz]`` (rad, m) and a
right perturbation ``T @ Exp(xi)``; :func:`adjoint` maps such a perturbation across frames:
``T @ Exp(xi) = Exp(adjoint(T) @ xi) @ T``.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import numpy.typing as npt

__all__ = [
    'inv_pose',
    'skew',
    'exp_so3',
    'log_so3',
    'exp_se3',
    'rotation_angle_rad',
    'adjoint',
    'make_pose',
]

FloatArray = npt.NDArray[np.float64]


def make_pose(R: npt.ArrayLike, t: npt.ArrayLike) -> FloatArray:
    """4x4 pose from a 3x3 rotation and a translation (m)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64)
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def inv_pose(T: FloatArray) -> FloatArray:
    """Inverse of rigid 4x4 pose(s), shape (..., 4, 4)."""
    R = T[..., :3, :3]
    Rt = np.swapaxes(R, -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum('...ij,...j->...i', Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def skew(w: npt.ArrayLike) -> FloatArray:
    """The 3x3 cross-product matrix of w, or (N, 3, 3) of (N, 3): ``skew(w) @ x = cross(w, x)``."""
    a = np.asarray(w, dtype=np.float64)
    out = np.zeros((*a.shape[:-1], 3, 3))
    out[..., 0, 1], out[..., 0, 2] = -a[..., 2], a[..., 1]
    out[..., 1, 0], out[..., 1, 2] = a[..., 2], -a[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -a[..., 1], a[..., 0]
    return out


def exp_so3(w: npt.ArrayLike) -> FloatArray:
    """Rotation matrix of a rotation vector (rad)."""
    R, _ = cv2.Rodrigues(np.asarray(w, dtype=np.float64).reshape(3, 1))
    return np.asarray(R, dtype=np.float64)


def log_so3(R: npt.ArrayLike) -> FloatArray:
    """Rotation vector (rad) of a rotation matrix."""
    w, _ = cv2.Rodrigues(np.asarray(R, dtype=np.float64))
    return np.asarray(w, dtype=np.float64).reshape(3)


def exp_se3(xi: npt.ArrayLike) -> FloatArray:
    """4x4 pose of a tangent vector ``[rx, ry, rz, tx, ty, tz]`` (SE(3) exponential)."""
    v = np.asarray(xi, dtype=np.float64).reshape(6)
    w, u = v[:3], v[3:]
    theta = float(np.linalg.norm(w))
    W = skew(w)
    if theta < 1e-9:
        V = np.eye(3) + 0.5 * W
    else:
        V = np.eye(3) + (1 - math.cos(theta)) / theta**2 * W + (theta - math.sin(theta)) / theta**3 * (W @ W)
    return make_pose(exp_so3(w), V @ u)


def rotation_angle_rad(R: npt.ArrayLike) -> float:
    """Rotation angle (rad) of a 3x3 rotation: atan2(|vee(R - R^T)| / 2, (trace - 1) / 2).

    Equal to arccos((trace - 1) / 2) for exact rotations but well conditioned near 0.
    """
    m = np.asarray(R, dtype=np.float64)
    w = np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])
    return math.atan2(0.5 * float(np.linalg.norm(w)), 0.5 * (float(np.trace(m[:3, :3])) - 1.0))


def adjoint(T: FloatArray) -> FloatArray:
    """6x6 adjoint of a pose in ``[rotation, translation]`` tangent order."""
    R, t = T[:3, :3], T[:3, 3]
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[3:, 3:] = R
    A[3:, :3] = skew(t) @ R
    return A
