"""Metric stereo motion between two frames: PnP RANSAC, then a robust stereo refinement (numpy + OpenCV).

Frames: ``ref`` is the earlier camera (a keyframe), ``cur`` the current one; both are left
optical frames (x right, y down, z forward, metres). The result is ``T_ref_cur``, the pose of the
current camera in the reference one. A stereo observation is ``[u_left, v, u_right]`` in pixels
of the rectified pair; ``u_right = u_left - fx * baseline / z - delta_cx``.

1. :func:`pnp_ransac`: OpenCV's ``solvePnPRansac`` (AP3P minimal sets) on reference points
   against current left pixels: the inliers and a first pose.
2. :func:`refine_stereo`: Gauss-Newton with Huber weights on stereo reprojection errors in
   *both* directions: points triangulated in the reference pair projected into the current pair
   and points triangulated in the current pair projected into the reference pair. Using both
   images of both frames constrains the scale by both frames' disparities; the Huber weights
   keep the remaining outliers from pulling. The covariance of ``T_ref_cur`` (right
   perturbation, ``[rx, ry, rz, tx, ty, tz]``) is the inverse of the weighted normal matrix
   times the residual variance.

   Optionally it also estimates a correction of ``delta_cx`` (the effective principal-point
   difference of the pair, i.e. a constant disparity offset, which a right camera yawed by
   ``atan(offset / fx)`` produces): a disparity offset distorts triangulated depths non-rigidly,
   so two views of the same points at other depths reveal it. One frame says little; the
   frontend fuses the estimates over frames (:class:`OffsetEstimate`).
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import numpy.typing as npt

from mvg_ros.core.lie import exp_se3, inv_pose, make_pose, skew

__all__ = [
    'Pinhole',
    'StereoMotion',
    'pnp_ransac',
    'refine_stereo',
    'project_stereo',
    'triangulate_obs',
    'OffsetEstimate',
    'OFFSET_MODELS',
    'with_offset',
]

F64 = npt.NDArray[np.float64]
Mask = npt.NDArray[np.bool_]
_MIN_OFFSET_PRIOR = 0.01  # 1/px^2: the offset estimate of a frame never leaves +-10 px unobserved


@dataclasses.dataclass(frozen=True)
class Pinhole:
    """A rectified stereo pair: left intrinsics (px), baseline (m), ``delta_cx`` = left cx - right cx (px).

    ``yaw_px``: a right camera turned about its vertical axis by a small angle ``yaw_px / fx`` (rad)
    that the calibration does not know. It shifts a right pixel of column ``u_r`` by
    ``yaw_px * (1 + ((u_r - cx_right) / fx)^2)`` px along the row: a disparity offset of ``yaw_px``
    at the image centre, half as much again at the edge of a 90 deg field of view. The disparity
    of a match is ``u_left - u_right - offset_at(u_right)``.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    baseline_m: float
    delta_cx: float = 0.0
    yaw_px: float = 0.0

    @property
    def K(self) -> F64:  # noqa: N802 - the usual name of the intrinsic matrix
        """3x3 intrinsic matrix of the left camera."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def yaw_shape(self, u_right: npt.NDArray[np.floating]) -> F64:
        """``1 + ((u_r - cx_right) / fx)^2``: how much of ``yaw_px`` a right pixel of column u_r sees."""
        a = (np.asarray(u_right, np.float64) - (self.cx - self.delta_cx)) / self.fx
        return 1.0 + a * a

    def offset_at(self, u_right: npt.NDArray[np.floating]) -> F64:
        """Disparity offset (px) at right columns ``u_right``: ``delta_cx`` plus the yaw's share."""
        if not self.yaw_px:
            return np.full(np.shape(u_right), self.delta_cx)
        return self.delta_cx + self.yaw_px * self.yaw_shape(u_right)

    def disparity(self, u_left: npt.NDArray[np.floating], u_right: npt.NDArray[np.floating]) -> F64:
        """Disparity (px) of matches: ``u_left - u_right - offset_at(u_right)``."""
        return np.asarray(u_left, np.float64) - np.asarray(u_right, np.float64) - self.offset_at(u_right)


#: how a disparity offset the calibration does not know varies over the image (see Pinhole): the
#: parameters each model estimates, in order
OFFSET_MODELS: dict[str, tuple[str, ...]] = {
    'both': ('delta_cx', 'yaw_px'),
    'yaw': ('yaw_px',),
    'constant': ('delta_cx',),
}


def with_offset(cam: Pinhole, offset_px: npt.ArrayLike, model: str) -> Pinhole:
    """``cam`` with the offset correction ``offset_px`` (one value per parameter of ``model``) added."""
    values = np.atleast_1d(np.asarray(offset_px, np.float64))
    return dataclasses.replace(
        cam,
        **{name: getattr(cam, name) + float(v) for name, v in zip(OFFSET_MODELS[model], values, strict=True)},
    )


def _offset_shares(cam: Pinhole, u_right: F64, model: str) -> F64:
    """(N, k): how much of each offset parameter of ``model`` the right columns ``u_right`` see."""
    names = OFFSET_MODELS[model]
    cols = [np.ones(len(u_right)) if name == 'delta_cx' else cam.yaw_shape(u_right) for name in names]
    return np.stack(cols, axis=1)


def project_stereo(X: F64, cam: Pinhole) -> F64:
    """(N, 3) points of the left optical frame -> (N, 3) ``[u_left, v, u_right]`` pixels."""
    z = X[:, 2]
    u = cam.fx * X[:, 0] / z + cam.cx
    v = cam.fy * X[:, 1] / z + cam.cy
    ur = u - cam.fx * cam.baseline_m / z - cam.delta_cx
    if cam.yaw_px:  # the yaw's share at the right column it gives (one fixed-point step: what
        # triangulate_obs reads from an observed column, to 1e-8 px for a 0.1 deg yaw)
        ur = ur - cam.yaw_px * cam.yaw_shape(ur - cam.yaw_px * cam.yaw_shape(ur))
    return np.stack([u, v, ur], axis=1)


def triangulate_obs(obs: F64, cam: Pinhole) -> F64:
    """(N, 3) ``[u_left, v, u_right]`` -> points (N, 3) of the left optical frame; NaN rows where d <= 0."""
    d = cam.disparity(obs[:, 0], obs[:, 2])
    with np.errstate(divide='ignore', invalid='ignore'):
        k = np.where(d > 0, cam.baseline_m / d, np.nan)
    return np.stack(
        [(obs[:, 0] - cam.cx) * k, (obs[:, 1] - cam.cy) * (cam.fx / cam.fy) * k, cam.fx * k], axis=1
    )


def _stereo_jacobian(X: F64, cam: Pinhole) -> F64:
    """(N, 3, 3) derivative of ``[u_left, v, u_right]`` with respect to the point X."""
    x, y, z = X[:, 0], X[:, 1], X[:, 2]
    iz = 1.0 / z
    J = np.zeros((len(X), 3, 3))
    J[:, 0, 0] = cam.fx * iz
    J[:, 0, 2] = -cam.fx * x * iz * iz
    J[:, 1, 1] = cam.fy * iz
    J[:, 1, 2] = -cam.fy * y * iz * iz
    J[:, 2, 0] = cam.fx * iz
    J[:, 2, 2] = -cam.fx * (x - cam.baseline_m) * iz * iz
    return J


@dataclasses.dataclass(frozen=True)
class StereoMotion:
    """Result of :func:`refine_stereo`.

    ``T_ref_cur`` (4x4), its 6x6 ``covariance`` (right perturbation, rad and m), ``inliers``
    over the input rows, ``rms_px`` of the inliers' residuals, ``iterations`` run;
    ``offset_px`` (k,) / ``offset_information`` (k x k, 1/px^2): the estimated correction of the
    offset model's parameters and the information this frame adds about them (empty when not
    estimated).
    """

    T_ref_cur: F64
    covariance: F64
    inliers: Mask
    rms_px: float
    iterations: int
    offset_px: F64 = dataclasses.field(default_factory=lambda: np.zeros(0))
    offset_information: F64 = dataclasses.field(default_factory=lambda: np.zeros((0, 0)))


def pnp_ransac(
    X_ref: F64,
    uv_cur: npt.NDArray[np.floating],
    cam: Pinhole,
    threshold_px: float,
    iterations: int,
    confidence: float = 0.999,
) -> tuple[F64, Mask] | None:
    """First ``T_ref_cur`` and inlier mask from reference points and current left pixels; None if it fails."""
    if len(X_ref) < 6:
        return None
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        X_ref.astype(np.float64).reshape(-1, 1, 3),
        np.asarray(uv_cur, np.float64).reshape(-1, 1, 2),
        cam.K,
        None,
        iterationsCount=iterations,
        reprojectionError=threshold_px,
        confidence=confidence,
        flags=cv2.SOLVEPNP_AP3P,
    )
    if not ok or inl is None or len(inl) < 6:
        return None
    R, _ = cv2.Rodrigues(rvec)
    mask = np.zeros(len(X_ref), bool)
    mask[inl.ravel()] = True
    return inv_pose(make_pose(R, tvec.reshape(3))), mask


class _Side:
    """One direction of the two-way residual: points of frame A seen in frame B."""

    def __init__(self, obs_a: F64, obs_b: F64) -> None:
        self.rows: Mask = np.asarray(np.isfinite(obs_a).all(axis=1) & np.isfinite(obs_b[:, :2]).all(axis=1))
        self.mask = np.isfinite(obs_b) & self.rows[:, None]  # residual components that exist
        self.obs_a = np.where(np.isfinite(obs_a), obs_a, 0.0)
        self.obs_b = np.where(np.isfinite(obs_b), obs_b, 0.0)
        self._cam: Pinhole | None = None  # the calibration _X (and _static) were made with
        self._X = np.zeros((0, 3))
        self._static: F64 | None = None  # the part of _dY_dxi that depends on _X only

    def residuals(self, R: F64, t: F64, cam: Pinhole, offset_model: str | None) -> tuple[F64, F64, Mask]:
        """Residuals (N, 3), Jacobians (N, 3, 6 + k) and the rows in front of camera B.

        The points of A are moved into B by ``X_b = R X_a + t``, where R, t are such that the
        pose perturbation ``xi`` enters as in :func:`refine_stereo`; with an ``offset_model`` the k
        last columns are the derivatives with respect to its offset parameters.
        """
        if cam != self._cam:  # A's points change only with the calibration (the offset estimate)
            X = triangulate_obs(self.obs_a, cam)
            self._X = np.where(self.rows[:, None] & np.isfinite(X), X, np.array([0.0, 0.0, 1.0]))
            self._cam, self._static = cam, None
        X = self._X
        Y = X @ R.T + t
        front = self.rows & (Y[:, 2] > 1e-6)
        Y[:, 2] = np.where(front, Y[:, 2], 1.0)
        proj = project_stereo(Y, cam)
        res = np.where(self.mask, proj - self.obs_b, 0.0)
        Jp = _stereo_jacobian(Y, cam)
        cols = [Jp @ self._dY_dxi(Y, X, R)]
        if offset_model is not None:
            d = cam.disparity(self.obs_a[:, 0], self.obs_a[:, 2])
            share_a = _offset_shares(cam, self.obs_a[:, 2], offset_model)
            share_b = _offset_shares(cam, proj[:, 2], offset_model)
            dXR = (X / np.where(d > 0, d, 1.0)[:, None]) @ R.T  # d X / d offset = X / d: X = b (u, v, f) / d
            dr = np.einsum('nij,nj->ni', Jp, dXR)[:, :, None] * share_a[:, None, :]
            dr[:, 2, :] -= share_b  # u_right = u - f b / z - offset
            cols.append(dr)
        J = (np.concatenate(cols, axis=2) if len(cols) > 1 else cols[0]) * self.mask[:, :, None]
        return res, J, front

    def _dY_dxi(self, Y: F64, X: F64, R: F64) -> F64:  # noqa: N802
        raise NotImplementedError


class _Forward(_Side):
    """Reference points into the current frame: ``X_c = T^-1 X_r``, ``d X_c / d xi = [skew(X_c), -I]``."""

    def _dY_dxi(self, Y: F64, X: F64, R: F64) -> F64:  # noqa: N802
        out = np.empty((len(Y), 3, 6))
        out[:, :, :3] = skew(Y)
        out[:, :, 3:] = -np.eye(3)
        return out


class _Backward(_Side):
    """Current points into the reference frame: ``X_r = T X_c``, ``d X_r / d xi = R [-skew(X_c), I]``."""

    def _dY_dxi(self, Y: F64, X: F64, R: F64) -> F64:  # noqa: N802
        if self._static is None:  # X (= self._X) is constant while the calibration is
            self._static = np.concatenate([-skew(X), np.broadcast_to(np.eye(3), (len(X), 3, 3))], axis=2)
        return R @ self._static


def _residual_variance(res: F64, valid: Mask, mask: Mask, inlier_px: float, n_par: int) -> float:
    """Doubled variance (px^2) of the residual components of rows within ``inlier_px`` (see refine_stereo)."""
    rows = valid & (np.abs(res).max(axis=1) <= inlier_px)
    n = int(mask[rows].sum())
    if n <= n_par:
        return 2.0
    return 2.0 * max(float((res[rows] ** 2).sum()) / (n - n_par), 1e-4)


def _offset_information(res: F64, J: F64, valid: Mask, huber_px: float, prior: F64, var: float) -> F64:
    """The offset's marginal information (k x k, 1/px^2) the frame adds beyond ``prior``.

    From the curvature of the Huber cost (residuals beyond ``huber_px`` have none along their
    direction), not from the reweighted normal matrix, whose down-weighted residuals still count:
    the estimate is the stationary point of that cost, so an offset combined with a prior moves as
    the cost's curvature says (with the reweighted matrix a prior equal to the reported information
    pulled the estimate 64 % of the way to it instead of half, on 0.3 px noise).
    """
    n_par = J.shape[-1]
    k = n_par - 6
    inside = (np.linalg.norm(res, axis=1) <= huber_px) & valid
    Jin = J[inside].reshape(-1, n_par)
    H = Jin.T @ Jin
    H[6:, 6:] += prior * var
    try:
        cov = np.linalg.inv(H + 1e-9 * np.eye(n_par)) * var
        info = np.linalg.inv(cov[6:, 6:]) - prior
    except np.linalg.LinAlgError:
        return np.zeros((k, k))
    return np.asarray(0.5 * (info + info.T))


def refine_stereo(
    T_ref_cur: F64,
    obs_ref: F64,
    obs_cur: F64,
    cam: Pinhole,
    huber_px: float = 1.0,
    inlier_px: float = 3.0,
    iterations: int = 10,
    estimate_offset: bool = False,
    offset_prior_information: npt.ArrayLike = 0.0,
    offset_model: str = 'constant',
    step_tolerance: float = 1e-6,
) -> StereoMotion:
    """Robust two-way stereo refinement of ``T_ref_cur`` (see module doc).

    ``obs_ref`` / ``obs_cur`` (N, 3): the features' ``[u_left, v, u_right]`` in the reference and
    the current pair; NaN ``u_right`` = no stereo match there (the feature then only gives
    residuals in the direction where it has one). A feature is an inlier when its worst
    residual component (either direction) is at most ``inlier_px``. With ``estimate_offset`` a
    seventh unknown, the disparity-offset correction of ``offset_model`` (:func:`with_offset`: of
    ``cam.yaw_px``, 'yaw', or of ``cam.delta_cx``, 'constant'), is solved for too, with a prior of
    zero and ``offset_prior_information`` (1/px^2; at least 0.01, i.e. 10 px) that keeps it bounded
    when the motion does not observe it (no translation); the pose covariance is then the marginal one, and
    ``offset_information`` the information the frame adds beyond the prior. The iterations stop
    when no component of a step exceeds ``step_tolerance`` (rad, m, px).

    The covariance is the weighted normal matrix's inverse times the variance of the inliers'
    residuals, doubled:
    every feature enters twice (once per direction) from the same four measurements, so the two
    residual sets are not independent (Monte-Carlo on synthetic pairs: without the factor 2 the
    normalised squared error averaged 10.7-12.5 instead of 6).
    """
    model = offset_model if estimate_offset else None
    k = len(OFFSET_MODELS[offset_model]) if model is not None else 0
    prior = _floor_information(np.atleast_2d(np.asarray(offset_prior_information, np.float64)), k)
    fwd, bwd = _Forward(obs_ref, obs_cur), _Backward(obs_cur, obs_ref)
    T = T_ref_cur.copy()
    n_par = 6 + k
    offset = np.zeros(k)
    H = np.eye(n_par)
    var = 2.0

    def linearise(T: F64, c: Pinhole) -> tuple[F64, F64, Mask]:
        R, t = T[:3, :3], T[:3, 3]
        Rt = R.T
        rf, Jf, ff = fwd.residuals(Rt, -Rt @ t, c, model)
        rb, Jb, fb = bwd.residuals(R, t, c, model)
        return np.concatenate([rf, rb]), np.concatenate([Jf, Jb]), np.concatenate([ff, fb])

    def calibrated(offset: F64) -> Pinhole:
        return with_offset(cam, offset, offset_model) if k else cam

    masks = np.concatenate([fwd.mask, bwd.mask])
    it = 0
    for it in range(1, iterations + 1):  # noqa: B007 - the count is reported
        res, J, valid = linearise(T, calibrated(offset))
        norm = np.linalg.norm(res, axis=1)
        w = np.where(norm <= huber_px, 1.0, huber_px / np.maximum(norm, 1e-12)) * valid
        Jw = J * w[:, None, None]
        H = Jw.reshape(-1, n_par).T @ J.reshape(-1, n_par)
        g = Jw.reshape(-1, n_par).T @ res.reshape(-1)
        if k:  # H is in units of var: the prior (1/px^2) enters scaled by it
            var = _residual_variance(res, valid, masks, inlier_px, n_par)
            H[6:, 6:] += prior * var
            g[6:] += prior @ offset * var
        try:
            dx = -np.linalg.solve(H + 1e-9 * np.eye(n_par), g)
        except np.linalg.LinAlgError:
            break
        T = T @ exp_se3(dx[:6])
        offset = offset + dx[6:]
        if float(np.abs(dx).max()) < step_tolerance:
            break
    res, J, valid = linearise(T, calibrated(offset))
    n = len(obs_ref)
    worst = np.abs(res).max(axis=1)
    worst = np.where(valid, worst, np.where(np.concatenate([fwd.rows, bwd.rows]), np.inf, 0.0))
    inliers = (fwd.rows | bwd.rows) & (np.maximum(worst[:n], worst[n:]) <= inlier_px)
    both = np.concatenate([inliers, inliers])
    n_inlier_res = int(masks[both].sum())
    ss = float((res[both] ** 2).sum())
    var = _residual_variance(res, valid, masks, inlier_px, n_par)
    try:
        cov_all = np.linalg.inv(H + 1e-9 * np.eye(n_par)) * var
    except np.linalg.LinAlgError:
        cov_all = np.eye(n_par)
    cov = cov_all[:6, :6]
    info = np.zeros((k, k))
    if k:
        info = _offset_information(res, J, valid, huber_px, prior, var)
    return StereoMotion(
        T, 0.5 * (cov + cov.T), inliers, math.sqrt(ss / max(n_inlier_res, 1)), it, offset, info
    )


def _floor_information(info: F64, k: int) -> F64:
    """A k x k information matrix (a scalar: isotropic), at least ``_MIN_OFFSET_PRIOR`` in every direction."""
    if k == 0:
        return np.zeros((0, 0))
    m = np.eye(k) * float(info[0, 0]) if info.size == 1 else np.array(info, np.float64)
    lo = float(np.linalg.eigvalsh(0.5 * (m + m.T)).min())
    return m + np.eye(k) * max(_MIN_OFFSET_PRIOR - lo, 0.0)


@dataclasses.dataclass
class OffsetEstimate:
    """Running estimate of the disparity-offset correction (px), fused over frames.

    ``size`` parameters (those of one of :data:`OFFSET_MODELS`; each with a zero prior of
    ``prior_sigma_px``): ``value`` (size,) px and its ``information`` (size x size, 1/px^2). Each
    frame's estimate enters with its information, scaled down to at most ``max_frame_information``
    in its best-known direction (frames share features, so their errors are not independent); a
    frame knowing less than the prior in every direction (a still camera) is not fused at all,
    since what such a frame estimates is its non-Gaussian noise; the total information is capped
    at ``1 / min_sigma_px^2`` in every direction so the estimate can follow a slow change. Each value
    is clamped to +-``limit_px``. :attr:`applied` is what corrects the calibration: the value once
    the offset it makes at the image centre (:attr:`value_px`) exceeds ``dead_zone_px``, else 0.
    """

    prior_sigma_px: float
    min_sigma_px: float
    limit_px: float
    max_frame_information: float
    dead_zone_px: float = 0.0
    size: int = 1
    value: F64 = dataclasses.field(default_factory=lambda: np.zeros(0))
    information: F64 = dataclasses.field(default_factory=lambda: np.zeros((0, 0)))

    def __post_init__(self) -> None:
        self.value = np.zeros(self.size)
        self.information = np.eye(self.size) / self.prior_sigma_px**2

    def update(self, frame_offset_px: npt.ArrayLike, frame_information: npt.ArrayLike) -> None:
        """Fuse one frame's estimate of the remaining correction.

        ``frame_offset_px`` (size,) is the frame's estimate *with* this estimate's information as its
        prior (:func:`refine_stereo` with ``offset_prior_information=self.information``), i.e. already
        the fused correction when the frame's information needs no cap; ``frame_information``
        (size x size) what the frame added.
        """
        delta = np.atleast_1d(np.asarray(frame_offset_px, np.float64))
        W = np.atleast_2d(np.asarray(frame_information, np.float64))
        if not (np.isfinite(delta).all() and np.isfinite(W).all()):
            return
        W = 0.5 * (W + W.T)
        top = float(np.linalg.eigvalsh(W).max())
        if not top >= 1.0 / self.prior_sigma_px**2:
            return
        alpha = min(1.0, self.max_frame_information / top)
        lam = self.information
        # the capped frame: (lam + alpha W)^-1 alpha W delta_ml, where W delta_ml = (lam + W) delta
        step = np.linalg.solve(lam + alpha * W, alpha * ((lam + W) @ delta))
        self.value = np.clip(self.value + step, -self.limit_px, self.limit_px)
        evals, evecs = np.linalg.eigh(lam + alpha * W)
        evals = np.minimum(evals, 1.0 / self.min_sigma_px**2)
        self.information = (evecs * evals) @ evecs.T

    @property
    def value_px(self) -> float:
        """The offset the estimate makes at the image centre (px): the sum of its parameters."""
        return float(self.value.sum())

    @property
    def applied(self) -> F64:
        """The correction to apply (size,): the value once :attr:`value_px` leaves the dead zone, else 0s."""
        return self.value.copy() if abs(self.value_px) > self.dead_zone_px else np.zeros(self.size)

    @property
    def applied_px(self) -> float:
        """The applied offset at the image centre (px)."""
        return float(self.applied.sum())

    @property
    def sigma_px(self) -> float:
        """Standard deviation of :attr:`value_px` (px)."""
        ones = np.ones(self.size)
        return math.sqrt(float(ones @ np.linalg.solve(self.information, ones)))
