"""Epipolar geometry: the essential-matrix relative pose, and the rig self-check (numpy + OpenCV).

**Essential-matrix pose** between two left images (:func:`essential_pose`): OpenCV's 5-point
solver in a RANSAC loop (``findEssentialMat``, USAC_ACCURATE by default) and the cheirality test
(``recoverPose``) give the rotation and the unit translation of ``T_prev_cur`` (the current left
camera in the previous one, optical axes x right, y down, z forward). The monocular pair has no
scale: :func:`stereo_scale` takes it from the stereo depths of both frames. Near points carry the
scale, so each point is weighted by the inverse variance of its depth (``1 / z^4``).

**Rig self-check** (:func:`rig_check`): in a well rectified pair a left feature and its right
match lie on the same row and the right camera is only translated along the left x axis. From the
left-right matches it reports the median row offset (px), the rotation of the left-right
essential matrix (deg) and the share of negative disparities; a vertical offset points at a
mis-rectification (e.g. a rotated camera after a knock), negative disparities at a wrong
baseline sign or a yaw error.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import numpy.typing as npt

from mvg_ros.core.lie import make_pose, rotation_angle_rad

__all__ = [
    'ESSENTIAL_METHODS',
    'EssentialPose',
    'essential_pose',
    'stereo_scale',
    'pose_difference_deg',
    'RigCheck',
    'rig_check',
]

F64 = npt.NDArray[np.float64]
Mask = npt.NDArray[np.bool_]

ESSENTIAL_METHODS = {
    'ransac': cv2.RANSAC,
    'lmeds': cv2.LMEDS,
    'usac_accurate': cv2.USAC_ACCURATE,
    'usac_default': cv2.USAC_DEFAULT,
    'usac_magsac': cv2.USAC_MAGSAC,
}


@dataclasses.dataclass(frozen=True)
class EssentialPose:
    """Result of :func:`essential_pose`: ``R_prev_cur``, unit ``t_prev_cur`` and the inliers."""

    R_prev_cur: F64
    t_dir_prev_cur: F64
    inliers: Mask
    n_inliers: int
    inlier_ratio: float

    def pose(self, scale_m: float) -> F64:
        """``T_prev_cur`` with the translation scaled to ``scale_m`` metres."""
        return make_pose(self.R_prev_cur, self.t_dir_prev_cur * scale_m)


def essential_pose(
    uv_prev: npt.NDArray[np.floating],
    uv_cur: npt.NDArray[np.floating],
    K: F64,
    threshold_px: float = 0.5,
    method: str = 'usac_accurate',
    confidence: float = 0.999,
    min_inliers: int = 8,
) -> EssentialPose | None:
    """Relative pose of the current left camera in the previous one from matched pixels, or None.

    None when there are fewer than ``min_inliers`` matches or inliers, or OpenCV finds no
    essential matrix (e.g. no motion at all).
    """
    n = len(uv_prev)
    if n < max(min_inliers, 5):
        return None
    p0 = np.ascontiguousarray(uv_prev, np.float64).reshape(-1, 2)
    p1 = np.ascontiguousarray(uv_cur, np.float64).reshape(-1, 2)
    E, mask = cv2.findEssentialMat(
        p0, p1, K, method=ESSENTIAL_METHODS[method], prob=confidence, threshold=threshold_px
    )
    if E is None or mask is None or E.shape != (3, 3):
        return None
    n_good, R, t, mask2 = cv2.recoverPose(E, p0, p1, K, mask=mask.copy())
    inliers = mask2.ravel() > 0
    if n_good < min_inliers:
        return None
    # recoverPose gives x_cur = R x_prev + t, i.e. T_cur_prev; invert for T_prev_cur
    R_pc = np.asarray(R, np.float64).T
    t_pc = -(R_pc @ np.asarray(t, np.float64).reshape(3))
    norm = float(np.linalg.norm(t_pc))
    if not norm > 0:
        return None
    return EssentialPose(R_pc, t_pc / norm, inliers, int(inliers.sum()), float(inliers.sum()) / n)


def stereo_scale(R_prev_cur: F64, t_dir: F64, X_prev: F64, X_cur: F64) -> float:
    """Length (m) of the translation along ``t_dir`` that best maps current points onto previous ones.

    ``X_prev``, ``X_cur`` (N, 3): the same features triangulated in each frame (NaN rows
    ignored). Each feature gives ``s_i = t_dir . (X_prev - R X_cur)``; the result is their
    weighted mean with weights ``1 / (z_prev^2 z_cur^2)`` (inverse depth variance), NaN when no
    feature has both.
    """
    ok = np.isfinite(X_prev).all(axis=1) & np.isfinite(X_cur).all(axis=1)
    if not ok.any():
        return math.nan
    a, b = X_prev[ok], X_cur[ok]
    s = (a - b @ R_prev_cur.T) @ t_dir
    w = 1.0 / (a[:, 2] ** 2 * b[:, 2] ** 2)
    # a robust pass: drop features whose scale is far from the weighted median
    order = np.argsort(s)
    cw = np.cumsum(w[order])
    median = float(s[order][np.searchsorted(cw, 0.5 * cw[-1])])
    spread = 3.0 * float(np.median(np.abs(s - median))) + 1e-3
    keep = np.abs(s - median) <= spread
    return float(np.sum(w[keep] * s[keep]) / np.sum(w[keep]))


def pose_difference_deg(T_a: F64, T_b: F64, min_translation_m: float = 1e-3) -> tuple[float, float]:
    """(rotation angle between the two rotations, angle between the two translations) in degrees.

    The translation angle is NaN when either translation is shorter than ``min_translation_m``.
    """
    rot = math.degrees(rotation_angle_rad(T_a[:3, :3].T @ T_b[:3, :3]))
    ta, tb = T_a[:3, 3], T_b[:3, 3]
    na, nb = float(np.linalg.norm(ta)), float(np.linalg.norm(tb))
    if na < min_translation_m or nb < min_translation_m:
        return rot, math.nan
    c = float(np.clip(ta @ tb / (na * nb), -1.0, 1.0))
    s = float(np.linalg.norm(np.cross(ta, tb))) / (na * nb)
    return rot, math.degrees(math.atan2(s, c))


@dataclasses.dataclass(frozen=True)
class RigCheck:
    """What the left-right matches say about the rectification of one stereo pair.

    ``vertical_offset_px``: median ``v_right - v_left``; ``rotation_deg``: rotation of the right
    camera relative to the left one about the optical x (pitch) and z (roll) axes, from the
    left-right essential matrix (NaN with too few matches); ``rotation_xyz_deg``: its components
    about the left optical x, y, z axes (y, the yaw, is 0: see :func:`rig_check`);
    ``negative_disparity_share``: share of matches with disparity < 0; ``matches``: how many
    matches were used.
    """

    vertical_offset_px: float
    rotation_deg: float
    rotation_xyz_deg: tuple[float, float, float]
    negative_disparity_share: float
    matches: int


def rig_check(
    uv_left: npt.NDArray[np.floating],
    uv_right: npt.NDArray[np.floating],
    K: F64,
    min_matches: int = 30,
) -> RigCheck:
    """Check a rectified pair from matched features (left pixels, right pixels; see :class:`RigCheck`).

    The essential matrix of the pair is fitted with its translation fixed along the baseline,
    ``E = [x]_x (I + [w]_x)`` for a small rotation ``w``: the epipolar constraint is then linear
    in ``w``, ``y_l - y_r = w_x (1 + y_l y_r) - w_y x_l y_r - w_z x_l`` in normalised coordinates,
    solved for the pitch ``w_x`` and the roll ``w_z`` by least squares, with a second pass
    without the matches beyond 3 median absolute deviations. The yaw ``w_y`` is left out: it
    moves matches along the rows, which the unknown depths absorb, and its only vertical trace
    (the ``x y`` term) is second order and confounded with lens residuals (on the KITTI excerpt a
    free 5-point essential matrix, and this fit with ``w_y``, both reported 0.55 deg of yaw for a
    rig whose disparities are consistent to 0.3 px, i.e. 0.02 deg). A yaw shows as a constant
    disparity offset instead, which the odometry estimates from motion
    (:class:`mvg_ros.core.motion.OffsetEstimate`).
    """
    n = len(uv_left)
    nan3 = (math.nan, math.nan, math.nan)
    if n == 0:
        return RigCheck(math.nan, math.nan, nan3, math.nan, 0)
    dy = uv_right[:, 1] - uv_left[:, 1]
    share_negative = float(np.mean(uv_left[:, 0] - uv_right[:, 0] < 0))
    if n < min_matches:
        return RigCheck(float(np.median(dy)), math.nan, nan3, share_negative, n)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    xl = (uv_left[:, 0] - cx) / fx
    yl = (uv_left[:, 1] - cy) / fy
    yr = (uv_right[:, 1] - cy) / fy
    A = np.column_stack([1.0 + yl * yr, -xl])
    b = yl - yr
    keep = np.ones(n, bool)
    w = np.zeros(2)
    for _ in range(2):
        w, *_ = np.linalg.lstsq(A[keep], b[keep], rcond=None)
        r = b - A @ w
        mad = float(np.median(np.abs(r - np.median(r)))) + 1e-12
        keep = np.abs(r - np.median(r)) <= 3.0 * 1.4826 * mad
    pitch, roll = (-math.degrees(float(v)) for v in w)  # w rotates the right rays into the left: invert
    return RigCheck(float(np.median(dy)), math.hypot(pitch, roll), (pitch, 0.0, roll), share_negative, n)
