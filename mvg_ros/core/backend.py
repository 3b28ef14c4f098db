"""GTSAM fixed-lag smoothers over the frontend's keyframes (pure: GTSAM + numpy).

Two backends share the window, the between factors, the priors and the results
(``BackendParams.factors``; :func:`make_backend`): :class:`LandmarkStereoBackend` (the default:
explicit landmarks, one ``GenericStereoFactor3D`` per observation with the correlated
``(u_left, u_right, v)`` covariance of a tracked feature; see its docstring) and
:class:`SmartStereoBackend`, described here. Over the sample bags, synthetic runs and the KITTI
excerpt (11 bags, through the node) the landmark backend's ``odom_optimized`` averaged 0.86 x the
frontend's ATE and 0.87 x its drift, the smart one 0.97 x and 1.00 x (the README's table).

The smart backend's graph (keys ``X(i)`` of :mod:`gtsam.symbol_shorthand`, ``i`` the backend's own
keyframe index,
which is also the smoother timestamp, so the window is counted in keyframes, not seconds):

- one ``gtsam_unstable.SmartStereoProjectionPoseFactor`` per landmark track (the landmark is
  eliminated inside the factor; no point variables), with ``Cal3_S2Stereo`` from the
  :class:`~mvg_ros.core.tracks.StereoRig`, ``body_P_sensor`` = ``rig.T_base_cam`` and an isotropic
  pixel noise on ``(u_left, u_right, v)``; a track enters the graph once it has
  ``min_track_observations`` observations inside the window;
- the frontend's ``T_prev_curr`` as a ``BetweenFactorPose3`` whose Gaussian is the frontend's
  ``motion_covariance`` (scaled) under a Huber kernel;
- a prior on the first pose of a segment (gauge), at the frontend's pose.

Bookkeeping (Kimera-VIO's ``updateLandmarkInGraph``, clone and replace): landmark id -> its
in-window observations and the index of its factor in the smoother's graph. When a track is seen
again, a new factor with all its in-window observations is added and the old one is removed
through ``factorsToRemove`` (indices read from ``getISAM2Result().getNewFactorsIndices()``, or by
identity in the batch smoother's graph). Only those tracks are rebuilt at a keyframe.

Poses leaving the window (``leaving_observations``). ``'drop'`` is Kimera-VIO's rule: the
leaving pose's observation is cut out of every smart factor before the pose is marginalised.
Without an IMU that discards the only strong link between the window and the past: after each
slide the window is re-anchored through the frontend's between factor alone, and the backend
drifts like the frontend (measured: ``mvg-ros bench backend --leaving drop``). ``'marginalize'``
(default) leaves the factor of such a track in place so the smoother marginalises it with the
pose (its information kept as a linear marginal on the remaining poses); the track's bookkeeping
restarts from its next observation, so no observation is used twice and, either way, no smart
factor ever references a marginalised pose. Between factors and priors are marginalised as usual.

Segments: ``Keyframe.reset`` or a missing ``T_prev_curr`` after the first keyframe starts a new
segment: the smoother is recreated and anchored (prior) at the last optimised pose composed with
the frontend's own motion since the previous keyframe, so the estimate stays continuous.

Failures: any exception GTSAM raises during an update (``IndeterminantLinearSystemException``,
cheirality, a degenerate landmark under ``IGNORE_DEGENERACY``/``HANDLE_INFINITY``, all surfacing in
Python as ``RuntimeError``) is counted; then the offending landmarks (those whose triangulation at
the current estimate is not valid) are dropped for good, a weak stabilising prior is put on the
named pose (on every window pose if nothing is to blame, and from the second retry on), and the
window is rebuilt in a fresh smoother from the bookkeeping (anchored at its oldest pose), at most
``max_retries`` times. If every retry fails, the keyframe keeps its initial guess and a new
segment starts there. Nothing is raised out of :meth:`SmartStereoBackend.add_keyframe` for
numerical trouble; input that breaks the frontend's contract (non-increasing ids, bad shapes)
raises :class:`BackendError`.

Covariances are 6x6 in GTSAM's ``Pose3`` tangent order ``[rx, ry, rz, tx, ty, tz]`` (rad, m) for a
right perturbation ``T = T_est @ Exp(xi)`` (the body frame), as in :mod:`mvg_ros.core.tracks`.
Everything is deterministic: landmarks are visited in sorted id order, so the same keyframes give
bit-identical results.
"""

from __future__ import annotations

import dataclasses
import math
import re
import time
from collections.abc import Iterator
from typing import Any, NamedTuple

import gtsam
import gtsam_unstable
import numpy as np
import numpy.typing as npt
from gtsam.symbol_shorthand import L, X

from mvg_ros.core.params import spec
from mvg_ros.core.tracks import OBSERVATION_DTYPE, Keyframe, StereoRig
from mvg_ros.errors import CalibrationError, MvgError, ParameterError

__all__ = [
    'FACTORS',
    'SMOOTHERS',
    'LandmarkStereoBackend',
    'make_backend',
    'LINEARIZATION_MODES',
    'DEGENERACY_MODES',
    'BETWEEN_NOISE_SOURCES',
    'BackendError',
    'BackendParams',
    'BackendResult',
    'PoseEstimate',
    'SmartStereoBackend',
    'key_in_message',
]

FloatArray = npt.NDArray[np.float64]

SMOOTHERS = ('incremental', 'batch')
FACTORS = ('landmarks', 'smart')
#: GTSAM's linearisation modes; the stereo smart factor implements HESSIAN and JACOBIAN_SVD only
LINEARIZATION_MODES = ('HESSIAN', 'IMPLICIT_SCHUR', 'JACOBIAN_Q', 'JACOBIAN_SVD')
_STEREO_LINEARIZATION = ('HESSIAN', 'JACOBIAN_SVD')
DEGENERACY_MODES = ('IGNORE_DEGENERACY', 'ZERO_ON_DEGENERACY', 'HANDLE_INFINITY')
BETWEEN_NOISE_SOURCES = ('frontend', 'fixed')
LEAVING = ('marginalize', 'drop')


class BackendError(MvgError):
    """A keyframe breaks the frontend-backend contract (ids not increasing, bad array shapes)."""


@dataclasses.dataclass(frozen=True)
class BackendParams:
    """Parameters of :class:`SmartStereoBackend` (one ROS parameter each; units in every description)."""

    # --- window and smoother
    window_keyframes: int = spec(
        25, 'Keyframes kept in the fixed-lag window; older poses are marginalised (keyframes)',
        low=2, high=200, step=1)
    smoother: str = spec(
        'incremental', "Fixed-lag smoother: 'incremental' (iSAM2, IncrementalFixedLagSmoother) or "
        "'batch' (Levenberg-Marquardt, BatchFixedLagSmoother)")
    extra_iterations: int = spec(
        2, 'Most extra iSAM2 updates per keyframe (one Gauss-Newton step each), made only while a pose '
        'step exceeds relinearize_threshold (count; the batch smoother iterates to convergence)',
        low=0, high=10, step=1)
    relinearize_threshold: float = spec(
        0.01, 'iSAM2 relinearisation threshold on a pose update (tangent units: rad and m)',
        low=0.0, high=1.0)
    leaving_observations: str = spec(
        'marginalize', "Smart factor of a landmark seen by the pose leaving the window: 'marginalize' "
        '(marginalised with the pose, its information kept; the track restarts from its next '
        "observation) or 'drop' (Kimera-VIO: rebuilt without that observation, which is lost)")
    # --- which factors
    factors: str = spec(
        'landmarks', "Vision factors: 'landmarks' (a GenericStereoFactor3D per observation on an explicit "
        "landmark, full (u_left, u_right, v) covariance, LandmarkStereoBackend) or 'smart' "
        '(SmartStereoProjectionPoseFactor per track, isotropic noise, SmartStereoBackend)')
    # --- explicit landmarks
    track_sigma_px: float = spec(
        0.15, "'landmarks': noise of a feature's position along its track, on u and v (pixels)",
        low=0.001, high=100.0)
    disparity_sigma_px: float = spec(
        0.05, "'landmarks': noise of a stereo match's disparity u_left - u_right (pixels); u_left and "
        'u_right share the track noise, so they are correlated', low=0.001, high=100.0)
    observation_huber_k: float = spec(
        1.345, "'landmarks': Huber threshold on an observation's whitened residual (sigmas; 0 = Gaussian)",
        low=0.0, high=100.0)
    max_track_scale_change: float = spec(
        1.25, "'landmarks': a landmark's observations are used while its disparity stays within this "
        "factor of its first one (dimensionless); the feature's patch grows or shrinks with it and its "
        'alignment error with it (measured on synthetic streets: 0.15 px below 1.1, 0.5-0.65 px at 1.2-1.5)',
        low=1.0, high=100.0)
    # --- smart stereo factors
    pixel_sigma_px: float = spec(
        1.0, 'Stereo measurement noise, isotropic on (u_left, u_right, v) (pixels)', low=0.01, high=100.0)
    min_track_observations: int = spec(
        2, 'Observations inside the window a landmark needs before its factor enters the graph '
        '(keyframes)', low=2, high=200, step=1)
    linearization_mode: str = spec(
        'HESSIAN', 'Smart factor linearisation: HESSIAN or JACOBIAN_SVD (GTSAM\'s IMPLICIT_SCHUR and '
        'JACOBIAN_Q are refused: the stereo smart factor does not implement them)')
    degeneracy_mode: str = spec(
        'ZERO_ON_DEGENERACY', 'Degenerate, outlier or far landmarks: ZERO_ON_DEGENERACY (they add '
        'nothing), IGNORE_DEGENERACY or HANDLE_INFINITY (GTSAM throws on them: each throw is a counted '
        'failure and the landmark is dropped)')
    landmark_distance_threshold_m: float = spec(
        0.0, 'Landmarks triangulated farther than this from their first camera add nothing '
        '(metres; 0 = no limit)', low=0.0, high=1e6)
    dynamic_outlier_threshold_px: float = spec(
        8.0, 'A landmark whose triangulated point reprojects farther than this from one of its '
        'measurements is an outlier and adds nothing (pixels; 0 = off)', low=0.0, high=1000.0)
    retriangulation_threshold: float = spec(
        1e-3, 'Re-triangulate a landmark when one of its camera poses moved more than this since the '
        'last triangulation (Pose3 tolerance: rotation-matrix entries and metres)', low=0.0, high=1.0)
    rank_tolerance: float = spec(
        1.0, 'Triangulation rank tolerance: a smaller singular value of the DLT system makes the '
        'landmark degenerate (pixels)', low=0.0, high=100.0)
    # --- frontend motion between keyframes
    between_noise: str = spec(
        'frontend', "Noise of the frontend's motion: 'frontend' (its motion_covariance times "
        "between_covariance_scale) or 'fixed' (the two sigmas below)")
    between_covariance_scale: float = spec(
        1.0, "Factor on the frontend's motion covariance (variance scale, dimensionless)",
        low=1e-6, high=1e6)
    between_rotation_sigma_rad: float = spec(
        0.005, "Rotation sigma with 'fixed' noise, also the fallback when a keyframe's covariance is "
        'not positive definite (rad)', low=1e-9, high=10.0)
    between_translation_sigma_m: float = spec(
        0.05, "Translation sigma with 'fixed' noise and its fallback (metres)", low=1e-9, high=100.0)
    between_huber_k: float = spec(
        3.0, 'Huber threshold of the between factor on the whitened residual (sigmas; 0 = Gaussian)',
        low=0.0, high=100.0)
    # --- gauge and failures
    prior_rotation_sigma_rad: float = spec(
        1e-4, 'Sigma of the prior anchoring the first pose of a segment (rad)', low=1e-9, high=10.0)
    prior_translation_sigma_m: float = spec(
        1e-4, 'Sigma of the prior anchoring the first pose of a segment (metres)', low=1e-9, high=100.0)
    stabilise_rotation_sigma_rad: float = spec(
        0.1, 'Sigma of the weak prior put on a pose after a failed update (rad)', low=1e-6, high=100.0)
    stabilise_translation_sigma_m: float = spec(
        1.0, 'Sigma of the weak prior put on a pose after a failed update (metres)', low=1e-6, high=1000.0)
    max_retries: int = spec(
        2, 'Rebuild-and-retry attempts after a failed update before the keyframe keeps its initial '
        'guess and a new segment starts (count)', low=0, high=10, step=1)
    compute_covariance: bool = spec(
        True, "Compute the newest pose's 6x6 marginal covariance at every keyframe (batch smoother: a "
        'full Marginals pass) (on/off)')

    def __post_init__(self) -> None:
        for name in ('window_keyframes', 'extra_iterations', 'min_track_observations', 'max_retries'):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ParameterError(f'{name} = {value!r} must be an integer')
            object.__setattr__(self, name, int(value))
        for name, (_, ps) in _SPECS.items():
            value = getattr(self, name)
            if isinstance(ps_default := _DEFAULTS[name], float):
                if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
                    raise ParameterError(f'{name} = {value!r} must be a number')
                if not math.isfinite(value):
                    raise ParameterError(f'{name} = {value!r} must be finite')
                object.__setattr__(self, name, float(value))
            elif isinstance(ps_default, bool) and not isinstance(value, (bool, np.bool_)):
                raise ParameterError(f'{name} = {value!r} must be true or false')
            elif isinstance(ps_default, str) and not isinstance(value, str):
                raise ParameterError(f'{name} = {value!r} must be a string')
            value = getattr(self, name)
            if ps.low is not None and ps.high is not None and not ps.low <= value <= ps.high:
                raise ParameterError(f'{name} = {value!r} is outside [{ps.low:g}, {ps.high:g}]')
        for name, accepted in _CHOICES.items():
            if getattr(self, name) not in accepted:
                raise ParameterError(f'{name} = {getattr(self, name)!r}: accepted '
                                     f'{", ".join(map(repr, accepted))}')
        if self.linearization_mode not in _STEREO_LINEARIZATION:
            raise ParameterError(
                f'linearization_mode = {self.linearization_mode!r}: GTSAM\'s SmartStereoProjectionPoseFactor '
                f'implements {" and ".join(_STEREO_LINEARIZATION)} only (it throws "unknown mode" otherwise)'
            )
        if self.min_track_observations > self.window_keyframes:
            raise ParameterError(f'min_track_observations = {self.min_track_observations} exceeds '
                                 f'window_keyframes = {self.window_keyframes}: no landmark could enter '
                                 'the graph')


_SPECS = {f.name: (f, f.metadata['spec']) for f in dataclasses.fields(BackendParams)}
_CHOICES = {'factors': FACTORS, 'smoother': SMOOTHERS, 'linearization_mode': LINEARIZATION_MODES,
            'degeneracy_mode': DEGENERACY_MODES, 'between_noise': BETWEEN_NOISE_SOURCES,
            'leaving_observations': LEAVING}
_DEFAULTS = {f.name: f.default for f in dataclasses.fields(BackendParams)}


class PoseEstimate(NamedTuple):
    """One keyframe's optimised body pose ``T_odom_base`` (4x4, metres)."""

    keyframe_id: int
    stamp_ns: int
    T_odom_base: FloatArray


class BackendResult(NamedTuple):
    """What one :meth:`SmartStereoBackend.add_keyframe` gives back.

    ``covariance``: 6x6 marginal of ``T_odom_base`` (``[rx, ry, rz, tx, ty, tz]``, rad and m, body
    frame), NaN when not computed. ``update_ms`` = ``build_ms`` (Python bookkeeping and factor
    construction) + ``optimize_ms`` (smoother updates, estimate and covariance extraction).
    ``landmarks``: smart factors in the graph; ``factors``: all factors in the smoother's graph
    (smart, between, priors, marginal factors). ``failures``: failed GTSAM calls (updates,
    retries, covariances) since the backend was made; ``failed``: at least one happened at this
    keyframe; ``recovered``: a retry then succeeded. ``new_segment``: a new segment started here
    (first keyframe, reset, missing motion, or retries exhausted).
    """

    keyframe_id: int
    stamp_ns: int
    T_odom_base: FloatArray
    covariance: FloatArray
    update_ms: float
    build_ms: float
    optimize_ms: float
    landmarks: int
    factors: int
    window_size: int
    failures: int
    failed: bool
    recovered: bool
    new_segment: bool
    dropped_landmarks: int
    invalid_observations: int


@dataclasses.dataclass
class _Track:
    """A landmark's in-window observations (pose indices increasing) and its factor in the smoother."""

    indices: list[int]
    measurements: list[Any]  # gtsam.StereoPoint2, same order
    factor_index: int | None = None
    factor: Any = None


@dataclasses.dataclass
class _Pose:
    index: int
    keyframe_id: int
    stamp_ns: int
    T_frontend: FloatArray


_KEY_IN_MESSAGE = re.compile(r'near variable\s+(?:(\d+)|([A-Za-z])(\d+))')


def key_in_message(message: str) -> int | None:
    """The GTSAM key an exception names ('... near variable 8646911284551352320 (Symbol: x0)'), or None."""
    match = _KEY_IN_MESSAGE.search(message)
    if match is None:
        return None
    if match.group(1) is not None:
        return int(match.group(1))
    return int(gtsam.symbol(match.group(2), int(match.group(3))))


def _pose3(T: FloatArray) -> gtsam.Pose3:
    return gtsam.Pose3(np.ascontiguousarray(T, dtype=np.float64))


def _check_pose(name: str, T: Any) -> FloatArray:
    arr = np.asarray(T, dtype=np.float64)
    if arr.shape != (4, 4) or not np.all(np.isfinite(arr)):
        raise BackendError(f'{name}: expected a finite 4x4 pose, got shape {arr.shape}')
    R = arr[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or abs(np.linalg.det(R) - 1.0) > 1e-6:
        raise BackendError(f'{name}: rotation part is not a rotation (|R R^T - I| = '
                           f'{np.abs(R @ R.T - np.eye(3)).max():.3g})')
    return _orthonormal(arr)  # text-file or float32 rotations: exact for GTSAM


class SmartStereoBackend:
    """Windowed bundle adjustment of keyframe poses with smart stereo factors (see the module doc)."""

    def __init__(self, rig: StereoRig, params: BackendParams | None = None) -> None:
        self.params = params if params is not None else BackendParams()
        self.rig = rig
        for name in ('fx', 'fy', 'baseline_m'):
            value = float(getattr(rig, name))
            if not (math.isfinite(value) and value > 0):
                raise CalibrationError(f'StereoRig.{name} = {value!r} must be finite and > 0')
        for name in ('skew', 'cx', 'cy'):
            if not math.isfinite(float(getattr(rig, name))):
                raise CalibrationError(f'StereoRig.{name} = {getattr(rig, name)!r} must be finite')
        try:
            T_base_cam = _check_pose('StereoRig.T_base_cam', rig.T_base_cam)
        except BackendError as exc:
            raise CalibrationError(str(exc)) from exc
        p = self.params
        self._K = gtsam.Cal3_S2Stereo(float(rig.fx), float(rig.fy), float(rig.skew), float(rig.cx),
                                      float(rig.cy), float(rig.baseline_m))
        self._body_P_cam = _pose3(T_base_cam)
        self._pixel_noise = gtsam.noiseModel.Isotropic.Sigma(3, p.pixel_sigma_px)  # px on (uL, uR, v)
        sp = gtsam.SmartProjectionParams(getattr(gtsam.LinearizationMode, p.linearization_mode),
                                         getattr(gtsam.DegeneracyMode, p.degeneracy_mode),
                                         False, False, p.retriangulation_threshold)
        sp.setRankTolerance(p.rank_tolerance)
        if p.landmark_distance_threshold_m > 0:
            sp.setLandmarkDistanceThreshold(p.landmark_distance_threshold_m)  # m
        if p.dynamic_outlier_threshold_px > 0:
            sp.setDynamicOutlierRejectionThreshold(p.dynamic_outlier_threshold_px)  # px
        self._smart_params = sp
        # [rx ry rz] rad, [tx ty tz] m
        self._prior_noise = gtsam.noiseModel.Diagonal.Sigmas(np.array(
            [p.prior_rotation_sigma_rad] * 3 + [p.prior_translation_sigma_m] * 3))
        self._stabilise_noise = gtsam.noiseModel.Diagonal.Sigmas(np.array(
            [p.stabilise_rotation_sigma_rad] * 3 + [p.stabilise_translation_sigma_m] * 3))
        self._fixed_between_cov = np.diag(
            [p.between_rotation_sigma_rad ** 2] * 3 + [p.between_translation_sigma_m ** 2] * 3)
        self.failures = 0  # failed GTSAM calls since construction (reset() keeps counting)
        self.covariance_fallbacks = 0  # motion covariances refused (not SPD): fixed sigmas used
        self.reset()

    # ------------------------------------------------------------------ public

    def reset(self) -> None:
        """Forget everything (window, landmarks, history); the next keyframe starts a new run."""
        self._smoother = self._new_smoother()
        self._tracks: dict[int, _Track] = {}
        self._rejected: set[int] = set()  # landmarks dropped for good after a failure
        self._window: list[_Pose] = []
        self._estimates: dict[int, gtsam.Pose3] = {}  # pose index -> latest estimate (window only)
        self._betweens: dict[int, gtsam.NonlinearFactor] = {}  # later pose index -> between factor
        self._anchor: tuple[int, gtsam.NonlinearFactor] | None = None  # (pose index, prior)
        self._history: dict[int, PoseEstimate] = {}  # pose index -> latest estimate of every keyframe
        self._next_index = 0
        self._last_keyframe_id: int | None = None

    def window_poses(self) -> list[PoseEstimate]:
        """Optimised poses of the keyframes in the current window, oldest first."""
        return [self._history[p.index] for p in self._window]

    def trajectory(self) -> list[PoseEstimate]:
        """Every keyframe since the last reset(): final estimates once out of the window, oldest first."""
        return [self._history[i] for i in sorted(self._history)]

    @property
    def smoother(self) -> Any:
        """The GTSAM fixed-lag smoother of the current segment (for inspection; do not update it)."""
        return self._smoother

    def add_keyframe(self, kf: Keyframe) -> BackendResult:
        """Add one keyframe, optimise the window; the keyframe's optimised pose and counts (BackendResult)."""
        t0 = time.perf_counter()
        T_front = self._check_keyframe(kf)
        n = self._next_index
        self._next_index += 1
        failures_before = self.failures
        graph = gtsam.NonlinearFactorGraph()
        new_segment = not self._window or kf.reset or kf.T_prev_curr is None
        initial = self._link(kf, n, T_front, new_segment)
        graph.add(self._anchor[1] if new_segment and self._anchor is not None else self._betweens[n])
        self._window.append(_Pose(n, kf.keyframe_id, int(kf.stamp_ns), T_front))
        self._estimates[n] = initial
        self._history[n] = PoseEstimate(kf.keyframe_id, int(kf.stamp_ns), initial.matrix())
        values = gtsam.Values()
        values.insert(X(n), initial)
        lo = n - (self.params.window_keyframes - 1)  # oldest pose index that survives this update
        leaving = [p for p in self._window if p.index < lo]
        seen, invalid = self._add_observations(n, kf.observations)
        remove, added = self._update_tracks(n, lo, seen, graph)
        for p in leaving:
            self._betweens.pop(p.index, None)
        t_build = time.perf_counter()

        recovered = False
        dropped = 0
        try:
            self._smoother.update(graph, values, {X(n): float(n)}, remove)
            self._record_indices(graph, added)
            self._iterate()
            self._drop_left(leaving)
            self._read_estimates()
        except (RuntimeError, ValueError, IndexError) as exc:  # GTSAM's C++ exceptions, translated
            self.failures += 1
            self._drop_left(leaving)
            recovered, dropped = self._recover(str(exc))
            if not recovered:
                self._start_segment(n, initial)
                new_segment = True
        cov = self._covariance(n)
        t_end = time.perf_counter()
        return BackendResult(
            keyframe_id=kf.keyframe_id,
            stamp_ns=int(kf.stamp_ns),
            T_odom_base=self._history[n].T_odom_base,
            covariance=cov,
            update_ms=(t_end - t0) * 1e3,
            build_ms=(t_build - t0) * 1e3,
            optimize_ms=(t_end - t_build) * 1e3,
            landmarks=sum(1 for t in self._tracks.values() if t.factor_index is not None),
            factors=int(self._smoother.getFactors().nrFactors()),
            window_size=len(self._window),
            failures=self.failures,
            failed=self.failures > failures_before,
            recovered=recovered,
            new_segment=new_segment,
            dropped_landmarks=dropped,
            invalid_observations=invalid,
        )

    def window_graph(self) -> tuple[Any, Any]:
        """(NonlinearFactorGraph, Values) of the current window, built afresh from the bookkeeping.

        The anchor prior if its pose is still in the window, else a prior (anchor sigmas) on the
        oldest window pose at its estimate; the between factors inside the window; one new smart
        factor per landmark with enough in-window observations; values = the current estimates.
        This is what a failed update is rebuilt from, and what a plain batch optimiser would solve
        (it lacks the smoother's marginal factors of the poses that already left).
        """
        graph, values, _ = self._window_factors(set(), keep=False)
        return graph, values

    # ------------------------------------------------------------------ one keyframe

    def _check_keyframe(self, kf: Keyframe) -> FloatArray:
        T_front = _check_pose(f'keyframe {kf.keyframe_id}: T_odom_base', kf.T_odom_base)
        if self._last_keyframe_id is not None and kf.keyframe_id <= self._last_keyframe_id:
            raise BackendError(f'keyframe_id {kf.keyframe_id} after {self._last_keyframe_id}: '
                               'ids must increase')
        obs = kf.observations
        if obs.dtype != OBSERVATION_DTYPE or obs.ndim != 1:
            raise BackendError(f'keyframe {kf.keyframe_id}: observations must be a 1-D '
                               'OBSERVATION_DTYPE array')
        self._last_keyframe_id = kf.keyframe_id
        return T_front

    def _link(self, kf: Keyframe, n: int, T_front: FloatArray, new_segment: bool) -> gtsam.Pose3:
        """Initial guess of pose n; its between factor, or (new segment) a fresh anchored smoother."""
        T_rel = None
        if kf.T_prev_curr is not None:
            T_rel = _pose3(_check_pose(f'keyframe {kf.keyframe_id}: T_prev_curr', kf.T_prev_curr))
        if not self._window:
            return self._start_segment(n, _pose3(T_front))
        last = self._window[-1]
        if new_segment:  # continuous: the last estimate moved by the frontend's motion since then
            if T_rel is None:
                T_rel = _pose3(_orthonormal(np.asarray(np.linalg.solve(last.T_frontend, T_front))))
            return self._start_segment(n, self._estimates[last.index].compose(T_rel))
        assert T_rel is not None
        self._betweens[n] = gtsam.BetweenFactorPose3(X(last.index), X(n), T_rel,
                                                     self._between_noise(kf.motion_covariance))
        return self._estimates[last.index].compose(T_rel)

    def _update_tracks(self, n: int, lo: int, seen: set[int], graph: Any) -> tuple[list[int], list[int]]:
        """Replace the factors of the tracks seen at n or by a leaving pose; (indices to remove, added ids).

        ``leaving_observations='marginalize'``: a track in the graph seen by a leaving pose keeps its
        factor, which the smoother marginalises with that pose; the track restarts with its
        observation at n (if any). ``'drop'``: its leaving observations are cut and it is rebuilt.
        """
        dirty = set(seen)
        old = sorted(lid for lid, t in self._tracks.items() if t.indices and t.indices[0] < lo)
        for lid in old:
            old_track = self._tracks[lid]
            if self.params.leaving_observations == 'marginalize' and old_track.factor_index is not None:
                keep = [j for j, i in enumerate(old_track.indices) if i == n]
                old_track.indices = [old_track.indices[j] for j in keep]
                old_track.measurements = [old_track.measurements[j] for j in keep]
                old_track.factor_index = old_track.factor = None
                dirty.discard(lid)
                if not old_track.indices:  # not seen again: nothing left to keep
                    del self._tracks[lid]
            else:
                dirty.add(lid)
        remove: list[int] = []
        added: list[int] = []
        for lid in sorted(dirty):
            track = self._tracks.get(lid)
            if track is None:
                continue  # refused row, or a landmark rejected after a failure
            while track.indices and track.indices[0] < lo:
                track.indices.pop(0)
                track.measurements.pop(0)
            if track.factor_index is not None:
                remove.append(track.factor_index)
                track.factor_index = track.factor = None
            if len(track.indices) >= self.params.min_track_observations:
                track.factor = self._smart_factor(track)
                graph.add(track.factor)
                added.append(lid)
            elif not track.indices:
                del self._tracks[lid]
        return remove, added

    # ------------------------------------------------------------------ graph pieces

    def _new_smoother(self) -> Any:
        lag = float(self.params.window_keyframes - 1)  # in keyframe indices
        if self.params.smoother == 'batch':
            return gtsam.BatchFixedLagSmoother(lag)
        isam = gtsam.ISAM2Params()
        isam.setRelinearizeThreshold(self.params.relinearize_threshold)
        isam.relinearizeSkip = 1
        return gtsam.IncrementalFixedLagSmoother(lag, isam)

    def _iterate(self) -> None:
        """iSAM2: more updates while a pose's linear step exceeds the relinearisation threshold."""
        if self.params.smoother != 'incremental':
            return  # the batch smoother runs Levenberg-Marquardt to convergence in every update
        for _ in range(self.params.extra_iterations):
            delta = np.asarray(self._smoother.getDelta().vector())  # every pose's [r, t] step
            if delta.size == 0 or float(np.abs(delta).max()) <= self.params.relinearize_threshold:
                return
            self._smoother.update()

    def _between_noise(self, cov: FloatArray | None) -> Any:
        p = self.params
        C = self._fixed_between_cov
        if p.between_noise == 'frontend' and cov is not None:
            c = np.asarray(cov, dtype=np.float64) * p.between_covariance_scale
            if _positive_definite(c):
                C = 0.5 * (c + c.T)
            else:  # the fixed sigmas instead, counted
                self.covariance_fallbacks += 1
        gauss = gtsam.noiseModel.Gaussian.Covariance(C)
        if p.between_huber_k > 0:
            huber = gtsam.noiseModel.mEstimator.Huber.Create(p.between_huber_k)  # sigmas
            return gtsam.noiseModel.Robust.Create(huber, gauss)
        return gauss

    def _smart_factor(self, track: _Track) -> Any:
        f = gtsam_unstable.SmartStereoProjectionPoseFactor(self._pixel_noise, self._smart_params,
                                                           self._body_P_cam)
        f.add(track.measurements, [X(i) for i in track.indices], self._K)
        return f

    def _add_observations(self, n: int, obs: np.ndarray) -> tuple[set[int], int]:
        """Append this keyframe's observations to their tracks; (landmarks extended, rows refused)."""
        invalid = 0
        seen: set[int] = set()
        extended: set[int] = set()
        for lid, uL, uR, v in _sorted_observations(obs):
            if lid in seen or not (math.isfinite(uL) and math.isfinite(v)) or math.isinf(uR):
                invalid += 1  # duplicate row, or non-finite pixels (u_right NaN = missing is allowed)
                continue
            seen.add(lid)
            if lid in self._rejected:
                continue
            track = self._tracks.get(lid)
            if track is None:
                track = self._tracks[lid] = _Track([], [])
            track.indices.append(n)
            track.measurements.append(gtsam.StereoPoint2(uL, uR, v))
            extended.add(lid)
        return extended, invalid

    def _record_indices(self, graph: Any, added: list[int]) -> None:
        """Store the smoother's factor index of each smart factor just added (they end `graph`)."""
        if not added:
            return
        first = graph.size() - len(added)
        if self.params.smoother == 'incremental':
            indices = list(self._smoother.getISAM2Result().getNewFactorsIndices())
            for lid, idx in zip(added, indices[first:], strict=True):
                self._tracks[lid].factor_index = int(idx)
            return
        wanted = {id(self._tracks[lid].factor): lid for lid in added}
        factors = self._smoother.getFactors()
        for i in range(factors.size()):
            f = factors.at(i)
            if f is not None and id(f) in wanted:
                self._tracks[wanted.pop(id(f))].factor_index = i
        if wanted:
            raise RuntimeError(f'batch smoother: {len(wanted)} new smart factors not found in its graph')

    def _drop_left(self, leaving: list[_Pose]) -> None:
        for p in leaving:
            self._estimates.pop(p.index, None)
        self._window = [p for p in self._window if p not in leaving]

    def _read_estimates(self) -> None:
        est = self._smoother.calculateEstimate()
        for p in self._window:
            pose = est.atPose3(X(p.index))
            self._estimates[p.index] = pose
            self._history[p.index] = PoseEstimate(p.keyframe_id, p.stamp_ns, pose.matrix())

    def _covariance(self, n: int) -> FloatArray:
        if not self.params.compute_covariance or not self._window or self._window[-1].index != n:
            return np.full((6, 6), np.nan)
        try:
            if self.params.smoother == 'incremental':
                cov = self._smoother.marginalCovariance(X(n))
            else:
                cov = gtsam.Marginals(self._smoother.getFactors(),
                                      self._smoother.calculateEstimate()).marginalCovariance(X(n))
        except (RuntimeError, ValueError, IndexError):
            self.failures += 1  # counted like any failed GTSAM call; the pose itself is fine
            return np.full((6, 6), np.nan)
        return np.asarray(cov, dtype=np.float64)

    # ------------------------------------------------------------------ segments and failures

    def _start_segment(self, n: int, at: gtsam.Pose3) -> gtsam.Pose3:
        """A fresh smoother whose segment starts at pose index n, anchored (prior) at `at`; returns `at`.

        Called before pose n is in the window (first keyframe, reset, missing motion), or after
        the retries of a failed update ran out (pose n then stays, alone, at `at`).
        """
        self._smoother = self._new_smoother()
        self._tracks.clear()
        self._betweens.clear()
        self._window = [p for p in self._window if p.index == n]
        self._estimates = {n: at} if self._window else {}
        self._anchor = (n, gtsam.PriorFactorPose3(X(n), at, self._prior_noise))
        if self._window:
            graph = gtsam.NonlinearFactorGraph()
            graph.add(self._anchor[1])
            values = gtsam.Values()
            values.insert(X(n), at)
            self._smoother.update(graph, values, {X(n): float(n)}, [])
            p = self._window[-1]
            self._history[n] = PoseEstimate(p.keyframe_id, p.stamp_ns, at.matrix())
        return at

    def _recover(self, message: str) -> tuple[bool, int]:
        """Rebuild the window in a fresh smoother after a failed update; (succeeded, landmarks dropped).

        First attempt: drop the landmarks whose triangulation is invalid and put a weak prior on the
        pose the exception names (on every window pose if it names none and no landmark was
        dropped); later attempts: weak priors on every window pose.
        """
        dropped = 0
        stabilise: set[int] = set()
        key = key_in_message(message)
        window_keys = {X(p.index) for p in self._window}
        for attempt in range(self.params.max_retries):
            values = gtsam.Values()
            for p in self._window:
                values.insert(X(p.index), self._estimates[p.index])
            offenders = self._offenders(values)
            for lid in offenders:
                self._rejected.add(lid)
                del self._tracks[lid]
            dropped += len(offenders)
            if key is not None and key in window_keys:
                stabilise.add(key)
            if attempt > 0 or (not offenders and key not in window_keys):
                stabilise.update(window_keys)
            try:
                self._rebuild(stabilise)
                return True, dropped
            except (RuntimeError, ValueError, IndexError) as exc:
                self.failures += 1
                key = key_in_message(str(exc))
        return False, dropped

    def _offenders(self, values: Any) -> list[int]:
        """Landmarks whose triangulation at `values` is invalid (ZERO_ON_DEGENERACY: behind a camera)."""
        zero = self.params.degeneracy_mode == 'ZERO_ON_DEGENERACY'
        out = []
        for lid in sorted(self._tracks):
            track = self._tracks[lid]
            if len(track.indices) < self.params.min_track_observations:
                continue
            result = self._smart_factor(track).point(values)
            if (not result.valid() and not zero) or result.behindCamera():
                out.append(lid)
        return out

    def _window_factors(self, stabilise: set[int], keep: bool) -> tuple[Any, Any, list[int]]:
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        if not self._window:
            return graph, values, []
        for p in self._window:
            values.insert(X(p.index), self._estimates[p.index])
        oldest = self._window[0].index
        if self._anchor is not None and self._anchor[0] == oldest:
            graph.add(self._anchor[1])
        else:
            graph.add(gtsam.PriorFactorPose3(X(oldest), self._estimates[oldest], self._prior_noise))
        for i in sorted(self._betweens):
            if i > oldest:
                graph.add(self._betweens[i])
        for key in sorted(stabilise):
            graph.add(gtsam.PriorFactorPose3(key, values.atPose3(key), self._stabilise_noise))
        added = []
        for lid in sorted(self._tracks):
            track = self._tracks[lid]
            if len(track.indices) >= self.params.min_track_observations:
                factor = self._smart_factor(track)
                graph.add(factor)
                added.append(lid)
                if keep:
                    track.factor = factor
        return graph, values, added

    def _rebuild(self, stabilise: set[int]) -> None:
        """A fresh smoother holding the whole window: anchor, betweens, stabilising priors, smart factors."""
        for track in self._tracks.values():
            track.factor_index = None
            track.factor = None
        graph, values, added = self._window_factors(stabilise, keep=True)
        self._smoother = self._new_smoother()
        self._smoother.update(graph, values, {X(p.index): float(p.index) for p in self._window}, [])
        self._record_indices(graph, added)
        self._iterate()
        self._read_estimates()


@dataclasses.dataclass
class _Landmark:
    """A landmark variable ``L(key)``: the last pose index that saw it, its first disparity (px)."""

    key: int
    last: int
    first_disparity_px: float


@dataclasses.dataclass
class _Pending:
    """Observations of a landmark not yet in the graph (fewer than ``min_track_observations``)."""

    first_disparity_px: float
    observations: list[tuple[int, Any]]  # (pose index, gtsam.StereoPoint2)


class LandmarkStereoBackend(SmartStereoBackend):
    """Windowed bundle adjustment of keyframe poses and explicit landmarks (``factors: landmarks``).

    Every stereo observation is a ``gtsam.GenericStereoFactor3D`` between its keyframe pose and a
    landmark variable ``L(k)``, with the full covariance of ``(u_left, u_right, v)``: the track
    noise ``track_sigma_px`` moves u_left and u_right together, the stereo match adds
    ``disparity_sigma_px`` to u_right only (measured on the frontend's synthetic tracks: u_left and
    u_right correlated 0.95-0.99, the disparity 3-4 x better than the position), under a Huber kernel.
    A smart factor must use an isotropic noise, which weights the disparity (the scale) far too little.
    A landmark enters the graph with its ``min_track_observations``-th observation inside the window,
    at the stereo point of that observation; an observation whose disparity left
    ``max_track_scale_change`` of the landmark's first one is not used. Each landmark's smoother
    timestamp is the index of the last pose that saw it, so it is marginalised with that pose; one
    seen again after that starts as a new landmark. The frontend's motion between keyframes enters
    as the same between factor as in :class:`SmartStereoBackend` (rig checks, smoother, priors,
    covariance and the result are shared with it). A failed update starts a new segment at the
    keyframe's initial guess (counted in ``failures``).
    """

    def __init__(self, rig: StereoRig, params: BackendParams | None = None) -> None:
        super().__init__(rig, params)
        p = self.params
        su, sd = p.track_sigma_px, p.disparity_sigma_px
        # (uL, uR, v) px^2: u_right = u_left - disparity
        cov = np.array([[su**2, su**2, 0.0], [su**2, su**2 + sd**2, 0.0], [0.0, 0.0, su**2]])
        gauss = gtsam.noiseModel.Gaussian.Covariance(cov)
        self._observation_noise = (
            gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(p.observation_huber_k),
                                           gauss)
            if p.observation_huber_k > 0 else gauss
        )
        self._max_log_scale = math.log(p.max_track_scale_change)

    def reset(self) -> None:
        """Forget everything (window, landmarks, history); the next keyframe starts a new run."""
        super().reset()
        self._landmarks: dict[int, _Landmark] = {}
        self._pending: dict[int, _Pending] = {}
        self._next_key = 0

    def window_graph(self) -> tuple[Any, Any]:
        """The smoother's own graph and estimate (landmarks are variables: nothing to rebuild)."""
        return self._smoother.getFactors(), self._smoother.calculateEstimate()

    def add_keyframe(self, kf: Keyframe) -> BackendResult:
        """Add one keyframe, optimise the window; the keyframe's optimised pose and counts (BackendResult)."""
        t0 = time.perf_counter()
        T_front = self._check_keyframe(kf)
        n = self._next_index
        self._next_index += 1
        failures_before = self.failures
        new_segment = not self._window or kf.reset or kf.T_prev_curr is None
        if new_segment:
            self._landmarks.clear()
            self._pending.clear()
        graph = gtsam.NonlinearFactorGraph()
        initial = self._link(kf, n, T_front, new_segment)
        assert self._anchor is not None
        graph.add(self._anchor[1] if new_segment else self._betweens[n])
        self._window.append(_Pose(n, kf.keyframe_id, int(kf.stamp_ns), T_front))
        self._estimates[n] = initial
        self._history[n] = PoseEstimate(kf.keyframe_id, int(kf.stamp_ns), initial.matrix())
        values = gtsam.Values()
        values.insert(X(n), initial)
        stamps = {X(n): float(n)}
        lo = n - (self.params.window_keyframes - 1)  # oldest pose index that survives this update
        leaving = [p for p in self._window if p.index < lo]
        invalid = self._observe(n, lo, kf.observations, initial, graph, values, stamps)
        for p in leaving:
            self._betweens.pop(p.index, None)
        t_build = time.perf_counter()
        try:
            self._smoother.update(graph, values, stamps)
            self._iterate()
            self._drop_left(leaving)
            self._read_estimates()
        except (RuntimeError, ValueError, IndexError):  # GTSAM's C++ exceptions, translated
            self.failures += 1
            self._landmarks.clear()
            self._pending.clear()
            self._start_segment(n, initial)
            new_segment = True
        for lid in [lid for lid, lm in self._landmarks.items() if lm.last < lo]:
            del self._landmarks[lid]  # marginalised with the last pose that saw it
        cov = self._covariance(n)
        t_end = time.perf_counter()
        return BackendResult(
            keyframe_id=kf.keyframe_id,
            stamp_ns=int(kf.stamp_ns),
            T_odom_base=self._history[n].T_odom_base,
            covariance=cov,
            update_ms=(t_end - t0) * 1e3,
            build_ms=(t_build - t0) * 1e3,
            optimize_ms=(t_end - t_build) * 1e3,
            landmarks=len(self._landmarks),
            factors=int(self._smoother.getFactors().nrFactors()),
            window_size=len(self._window),
            failures=self.failures,
            failed=self.failures > failures_before,
            recovered=False,
            new_segment=new_segment,
            dropped_landmarks=0,
            invalid_observations=invalid,
        )

    def _observe(
        self, n: int, lo: int, obs: np.ndarray, pose: gtsam.Pose3, graph: Any, values: Any,
        stamps: dict[int, float],
    ) -> int:
        """Stereo factors of keyframe n's observations (new landmarks into values); the rows refused."""
        invalid = 0
        seen: set[int] = set()
        camera = gtsam.StereoCamera(pose.compose(self._body_P_cam), self._K)
        for lid, uL, uR, v in _sorted_observations(obs):
            if lid in seen or not (math.isfinite(uL) and math.isfinite(v)) or math.isinf(uR):
                invalid += 1  # duplicate row or non-finite pixels (u_right NaN = no stereo match: unused)
                continue
            seen.add(lid)
            disparity = uL - uR
            if not disparity > 0:
                continue
            measured = gtsam.StereoPoint2(uL, uR, v)
            lm = self._landmarks.get(lid)
            if lm is not None and lm.last >= lo:
                if abs(math.log(disparity / lm.first_disparity_px)) <= self._max_log_scale:
                    graph.add(self._stereo_factor(measured, n, lm.key))
                    lm.last = n
                    stamps[L(lm.key)] = float(n)
                continue
            pend = self._pending.get(lid)
            if pend is None:
                pend = self._pending[lid] = _Pending(disparity, [])
            elif abs(math.log(disparity / pend.first_disparity_px)) > self._max_log_scale:
                continue
            pend.observations = [o for o in pend.observations if o[0] >= lo] + [(n, measured)]
            if len(pend.observations) < self.params.min_track_observations:
                continue
            try:
                point = camera.backproject(measured)
            except RuntimeError:
                continue
            key = self._next_key
            self._next_key += 1
            values.insert(L(key), point)
            stamps[L(key)] = float(n)
            for i, m in pend.observations:
                graph.add(self._stereo_factor(m, i, key))
            self._landmarks[lid] = _Landmark(key, n, pend.first_disparity_px)
            del self._pending[lid]
        for lid in [lid for lid, pend in self._pending.items() if pend.observations[-1][0] < lo]:
            del self._pending[lid]
        return invalid

    def _stereo_factor(self, measured: Any, pose_index: int, key: int) -> Any:
        return gtsam.GenericStereoFactor3D(measured, self._observation_noise, X(pose_index), L(key), self._K,
                                           self._body_P_cam)


def _sorted_observations(obs: np.ndarray) -> Iterator[tuple[int, float, float, float]]:
    """(landmark id, u_left, u_right, v px) of each observation row, by landmark id (stable order).

    As Python numbers, column by column: reading a structured array's rows field by field cost
    more than making the factors.
    """
    rows = obs[np.argsort(obs['landmark_id'], kind='stable')]
    columns = (rows[f].tolist() for f in ('landmark_id', 'u_left_px', 'u_right_px', 'v_px'))
    return zip(*columns, strict=True)


def make_backend(rig: StereoRig, params: BackendParams | None = None) -> SmartStereoBackend:
    """The backend ``params.factors`` names: :class:`LandmarkStereoBackend` or :class:`SmartStereoBackend`."""
    p = params if params is not None else BackendParams()
    return LandmarkStereoBackend(rig, p) if p.factors == 'landmarks' else SmartStereoBackend(rig, p)


def _positive_definite(c: FloatArray) -> bool:
    """A finite, symmetric, positive-definite 6x6 matrix."""
    if c.shape != (6, 6) or not np.all(np.isfinite(c)) or not np.allclose(c, c.T, rtol=1e-9, atol=0):
        return False
    try:
        np.linalg.cholesky(c)
    except np.linalg.LinAlgError:
        return False
    return True


def _orthonormal(T: FloatArray) -> FloatArray:
    """T with its rotation re-orthonormalised (SVD), for poses composed from products of inverses."""
    out = np.array(T, dtype=np.float64)
    U, _, Vt = np.linalg.svd(out[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    out[:3, :3] = R
    out[3] = [0.0, 0.0, 0.0, 1.0]
    return out
