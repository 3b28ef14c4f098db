"""Stereo visual-odometry frontend: tracks, motion, keyframes and the tracking state (numpy + OpenCV).

:class:`StereoOdometry` takes one rectified grey stereo pair at a time (:meth:`~StereoOdometry.process`)
and returns a :class:`FrameResult`: the pose ``T_odom_base`` (REP-105: ``odom`` fixed, x forward,
y left, z up at the start; ``base_link`` the body), its covariance, the body twist, the
essential-matrix pose ``T_prev_cur`` of the left camera, counts and per-stage times, and, when
the frame became a keyframe, the :class:`mvg_ros.core.tracks.Keyframe` for the backend.

Per frame:

1. **Track** the features of the previous left image into the current one (KLT, forward-backward
   check; started where the constant-velocity motion model predicts each keyframe point).
2. **Stereo**: match every tracked feature in the current right image (KLT along the row,
   left-right check) and triangulate it (depth limits from the disparity range).
3. **Metric motion** against the last keyframe: PnP RANSAC on keyframe points -> current left
   pixels, then a two-way robust stereo refinement (:mod:`mvg_ros.core.motion`). Estimating
   against the keyframe, not the previous frame, keeps a still or slow camera from
   accumulating drift.
4. **Essential-matrix pose** between the previous and the current left image
   (:mod:`mvg_ros.core.epipolar`), its scale from the stereo depths. The rotation angle between
   it and the PnP motion is a quality signal: above ``max_essential_pnp_deg`` the frame's
   measurement is rejected (the pose follows the motion model, ``frames_rejected`` counts it).
5. **Keyframe** when the tracked share of the keyframe's features, the median parallax, the
   distance, the rotation or the time since the last keyframe passes its threshold; new
   features are detected in the emptier grid cells, and the keyframe's observations (landmark
   id, u_left, u_right, v) are handed out.

**Tracking states.** ``OK``; ``FEW_FEATURES`` (fewer than ``min_inliers_ok`` motion inliers or
a rejected measurement: the pose is still estimated, its covariance inflated); ``LOST``
(fewer than ``min_inliers_lost`` inliers or no motion estimate: the pose follows the constant
velocity motion model for this frame and the frontend re-initialises from the current frame,
which becomes a keyframe with ``reset=True``); ``RECOVERING`` (the ``recover_frames`` frames
after a loss, covariance inflated). The published pose never jumps: re-initialising keeps the
current pose. A stamp that is not later than the previous one (a bag played in a loop) resets
the frontend to the origin and says so in :attr:`FrameResult.event`.
"""

from __future__ import annotations

import copy
import dataclasses
import enum
import math
import time

import numpy as np
import numpy.typing as npt

from mvg_ros.core import epipolar
from mvg_ros.core.camera import R_BODY_OPTICAL
from mvg_ros.core.features import (
    FeatureParams,
    PatchTemplates,
    align_affine,
    detect,
    make_templates,
    match_stereo,
    track,
    triangulate,
)
from mvg_ros.core.lie import adjoint, exp_so3, inv_pose, log_so3, make_pose, rotation_angle_rad
from mvg_ros.core.motion import (
    OFFSET_MODELS,
    OffsetEstimate,
    Pinhole,
    StereoMotion,
    pnp_ransac,
    project_stereo,
    refine_stereo,
    with_offset,
)
from mvg_ros.core.params import spec
from mvg_ros.core.tracks import OBSERVATION_DTYPE, Keyframe, StereoRig
from mvg_ros.errors import ParameterError

__all__ = [
    'TrackingState',
    'OdometryParams',
    'FrameResult',
    'StereoOdometry',
    'default_T_base_cam',
]

F64 = npt.NDArray[np.float64]
F32 = npt.NDArray[np.float32]


class TrackingState(enum.Enum):
    """Tracking state of the frontend (see the module doc)."""

    OK = 'OK'
    FEW_FEATURES = 'FEW_FEATURES'
    LOST = 'LOST'
    RECOVERING = 'RECOVERING'


def default_T_base_cam() -> F64:
    """The camera at base_link with REP-103 axes: optical z forward = body x, x right = -y, y down = -z."""
    return make_pose(R_BODY_OPTICAL, np.zeros(3))


@dataclasses.dataclass(frozen=True)
class OdometryParams:
    """Motion estimation, keyframe rules and tracking-state thresholds of the frontend."""

    min_depth_m: float = spec(
        0.1, 'triangulated points nearer than this are not used (m)', low=0.0, high=1000.0
    )
    pnp_threshold_px: float = spec(2.0, 'PnP RANSAC inlier threshold (px)', low=0.1, high=50.0)
    pnp_iterations: int = spec(200, 'PnP RANSAC iterations', low=10, high=10000, step=1)
    refine_huber_px: float = spec(
        1.0, 'stereo refinement: Huber threshold on the stereo reprojection error (px)', low=0.05, high=50.0
    )
    refine_inlier_px: float = spec(
        2.0,
        'stereo refinement: a feature whose worst residual exceeds this is an outlier (px)',
        low=0.1,
        high=50.0,
    )
    refine_iterations: int = spec(10, 'stereo refinement: Gauss-Newton iterations', low=1, high=100, step=1)
    essential_method: str = spec(
        'usac_accurate', 'essential matrix solver: usac_accurate, usac_default, usac_magsac, ransac or lmeds'
    )
    essential_threshold_px: float = spec(0.5, 'essential-matrix RANSAC threshold (px)', low=0.01, high=20.0)
    essential_min_parallax_px: float = spec(
        1.0,
        'essential matrix only when the median feature motion since the previous frame is at '
        'least this (px): without parallax the translation direction is undefined',
        low=0.0,
        high=100.0,
    )
    max_essential_pnp_deg: float = spec(
        1.0,
        'reject the frame when the rotations of the essential-matrix and PnP motions differ by more '
        'than this (deg)',
        low=0.01,
        high=180.0,
    )
    estimate_disparity_offset: bool = spec(
        True,
        'estimate a constant disparity offset of the rig online (a slightly mis-rectified pair, e.g. a '
        'right camera yawed by a few hundredths of a degree) and correct the depths with it',
    )
    disparity_offset_model: str = spec(
        'constant',
        "how the disparity offset varies over the image: 'yaw' (a right camera turned about its vertical "
        "axis: the offset grows by (1 + ((u - cx) / fx)^2) towards the image sides), 'constant' (a "
        "principal point error: the same everywhere) or 'both' (the two estimated together)",
    )
    disparity_offset_prior_px: float = spec(
        0.5, 'prior standard deviation of the disparity offset (px)', low=0.001, high=100.0
    )
    disparity_offset_frame_sigma_px: float = spec(
        0.1,
        'one frame counts at most as a measurement of the offset with this standard deviation (px): '
        'frames share features, their errors are not independent',
        low=0.001,
        high=100.0,
    )
    disparity_offset_min_sigma_px: float = spec(
        0.02,
        'the fused offset never becomes more certain than this (px), so it can follow a slow change',
        low=0.0001,
        high=100.0,
    )
    disparity_offset_dead_zone_px: float = spec(
        0.15,
        'the offset estimate corrects the depths only while it is larger than this (px): smaller values '
        "are within the estimator's own scene-dependent bias (up to 0.11 px measured on synthetic "
        'corridors whose rig is exact)',
        low=0.0,
        high=100.0,
    )
    disparity_offset_min_forward: float = spec(
        0.7,
        'the offset is estimated only from motions at least this much along the optical axis (share of '
        'the translation): sideways past a wall the offset and the scale are confounded (measured: a '
        'synthetic camera sliding along a corridor wall drifted the estimate to -0.3 px)',
        low=0.0,
        high=1.0,
    )
    disparity_offset_limit_px: float = spec(
        3.0, 'largest disparity offset the estimate may reach (px)', low=0.0, high=100.0
    )
    min_inliers_ok: int = spec(
        40, 'motion inliers needed for the OK state (fewer: FEW_FEATURES)', low=3, high=10000, step=1
    )
    min_inliers_lost: int = spec(
        12, 'fewer motion inliers than this: LOST, the frontend re-initialises', low=3, high=10000, step=1
    )
    recover_frames: int = spec(5, 'frames in RECOVERING after a re-initialisation', low=0, high=1000, step=1)
    keyframe_min_tracked_ratio: float = spec(
        0.6,
        'new keyframe when fewer than this share of the keyframe features are still tracked',
        low=0.0,
        high=1.0,
    )
    keyframe_parallax_px: float = spec(
        60.0,
        'new keyframe when the median feature motion since the keyframe exceeds this (px)',
        low=0.0,
        high=10000.0,
    )
    keyframe_max_distance_m: float = spec(
        3.0, 'new keyframe after this distance travelled since the keyframe (m)', low=0.0, high=1e6
    )
    keyframe_max_rotation_deg: float = spec(
        5.0, 'new keyframe after this rotation since the keyframe (deg)', low=0.0, high=360.0
    )
    keyframe_max_interval_s: float = spec(1.0, 'new keyframe at least this often (s)', low=0.0, high=1e6)
    pixel_sigma_px: float = spec(
        0.5, 'smallest pixel noise assumed for the motion covariance (px)', low=0.01, high=10.0
    )
    max_motion_sigma_m: float = spec(
        0.005,
        'a metric motion whose translation standard deviation exceeds this plus max_motion_sigma_ratio '
        'times the step since the keyframe is degenerate (features on edges only): the motion model is '
        'used (m); the step is the motion model\'s prediction, or the measured step while no velocity is '
        'known yet (start-up, after a long gap)',
        low=0.0,
        high=100.0,
    )
    max_motion_sigma_ratio: float = spec(
        0.02, 'see max_motion_sigma_m (share of the step since the keyframe)', low=0.0, high=10.0
    )
    motion_model_sigma_m: float = spec(
        0.5,
        'standard deviation of a motion taken from the constant-velocity model (LOST or rejected '
        'frames), per frame (m)',
        low=0.0,
        high=1e3,
    )
    motion_model_sigma_rad: float = spec(
        0.05,
        'the same for rotation, per frame (rad)',
        low=0.0,
        high=10.0,
    )
    degraded_covariance_factor: float = spec(
        10.0, 'motion covariance multiplier while FEW_FEATURES or RECOVERING', low=1.0, high=1e6
    )
    max_prediction_gap_s: float = spec(
        1.0,
        'the motion model predicts at most over this gap between frames (s); longer: no motion assumed',
        low=0.0,
        high=1e6,
    )

    def __post_init__(self) -> None:
        if self.disparity_offset_model not in OFFSET_MODELS:
            raise ParameterError(
                f'disparity_offset_model={self.disparity_offset_model!r}; '
                f'accepted: {", ".join(OFFSET_MODELS)}'
            )
        if self.essential_method not in epipolar.ESSENTIAL_METHODS:
            raise ParameterError(
                f'essential_method={self.essential_method!r}; '
                f'accepted: {", ".join(epipolar.ESSENTIAL_METHODS)}'
            )
        if self.min_inliers_lost > self.min_inliers_ok:
            raise ParameterError(
                f'min_inliers_lost={self.min_inliers_lost} must be <= min_inliers_ok={self.min_inliers_ok}'
            )


@dataclasses.dataclass(frozen=True)
class FrameResult:
    """What :meth:`StereoOdometry.process` returns for one stereo pair.

    - ``T_odom_base`` (4x4), ``pose_covariance`` (6x6, ROS order x, y, z, roll, pitch, yaw in the
      odom frame), ``twist`` (6: vx, vy, vz m/s, wx, wy, wz rad/s in base_link) and
      ``twist_covariance`` (6x6, ROS order);
    - ``state``; ``event``: a sentence when something happened that a log should show (loss,
      reset), else '';
    - ``essential``: ``T_prev_cur`` of the left camera from the essential matrix (scaled by
      stereo), with ``essential_covariance`` (6x6 ROS order), or None when it could not be made;
    - ``keyframe``: the new keyframe, or None;
    - ``stats``: counts and angles (features, tracked, stereo, inliers_pnp, inliers_essential,
      essential_inlier_ratio, essential_pnp_angle_deg, ...), ``times_ms``: per stage;
    - drawing data: ``uv`` (N, 2) of the current features, ``uv_prev`` (their previous
      positions, NaN for new ones), ``inlier`` (N,) bool.
    """

    stamp_ns: int
    T_odom_base: F64
    pose_covariance: F64
    twist: F64
    twist_covariance: F64
    state: TrackingState
    event: str
    essential: F64 | None
    essential_covariance: F64 | None
    keyframe: Keyframe | None
    stats: dict[str, float]
    times_ms: dict[str, float]
    uv: F32
    uv_prev: F32
    inlier: npt.NDArray[np.bool_]
    rig: epipolar.RigCheck | None


# to ROS covariance order (x y z roll pitch yaw) from GTSAM's (rx ry rz tx ty tz)
_SWAP = np.block([[np.zeros((3, 3)), np.eye(3)], [np.eye(3), np.zeros((3, 3))]])
_OFFSET_CHANGE_PX = 0.05  # an applied disparity offset that moved more than this re-runs the refinement
_POLISH_ITERATIONS = 5  # Gauss-Newton iterations of a refinement that starts from a converged motion
_OFFSET_ROUNDS = 3  # at most this many inlier selections per frame while the offset moves that much
_FIELDS = ('ids', 'uv', 'uv_prev', 'obs', 'X', 'X_prev', 'kf_obs', 'kf_X', 'kf_uv', 'disparity_guess', 'A')


class _Tracks:
    """Feature tracks as parallel arrays; row i is one landmark seen in the current frame.

    ``uv``: current left pixel; ``uv_prev``: the previous frame's (NaN for a new feature);
    ``obs``: current ``[u_left, v, u_right]`` (``u_right`` NaN without a stereo match); ``X``:
    current triangulated point in the left optical frame (NaN rows without one); ``X_prev``: the
    previous frame's; ``kf_*``: the same at the last keyframe.
    """

    def __init__(self, template_side: int) -> None:
        self.ids = np.zeros(0, np.int64)
        self.uv = np.zeros((0, 2), np.float32)
        self.uv_prev = np.zeros((0, 2), np.float32)
        self.obs = np.zeros((0, 3))
        self.X = np.zeros((0, 3))
        self.X_prev = np.zeros((0, 3))
        self.kf_obs = np.zeros((0, 3))
        self.kf_X = np.zeros((0, 3))
        self.kf_uv = np.zeros((0, 2), np.float32)
        self.disparity_guess = np.zeros(0, np.float32)  # for this frame's stereo search (px, NaN: none)
        self.A = np.zeros((0, 2, 2), np.float32)  # local affine from the template to the current image
        self.templates = PatchTemplates.empty(template_side)

    def __len__(self) -> int:
        return len(self.ids)

    def keep(self, mask: npt.NDArray[np.bool_]) -> None:
        """Keep the rows where mask is true."""
        for name in _FIELDS:
            setattr(self, name, getattr(self, name)[mask])
        self.templates = self.templates.take(mask)

    def append(
        self, ids: npt.NDArray[np.int64], uv: F32, obs: F64, X: F64, templates: PatchTemplates
    ) -> None:
        """Add new features seen (and matched) in the current frame only."""
        n = len(ids)
        self.templates = self.templates.append(templates)
        nan2 = np.full((n, 2), np.nan, np.float32)
        nan3 = np.full((n, 3), np.nan)
        for name, value in (
            ('disparity_guess', np.full(n, np.nan, np.float32)),
            ('ids', ids),
            ('uv', uv),
            ('uv_prev', nan2),
            ('obs', obs),
            ('X', X),
            ('X_prev', nan3),
            ('kf_obs', obs),
            ('kf_X', X),
            ('kf_uv', uv),
            ('A', np.tile(np.eye(2, dtype=np.float32), (n, 1, 1))),
        ):
            setattr(self, name, np.concatenate([getattr(self, name), value]))

    @property
    def in_keyframe(self) -> npt.NDArray[np.bool_]:
        """Rows triangulated at the keyframe (the ones metric motion uses)."""
        return np.asarray(np.isfinite(self.kf_X).all(axis=1))


class StereoOdometry:
    """The frontend (see the module doc). One instance per camera stream; not thread-safe.

    ``T_base_cam``: pose of the left optical frame in base_link (default
    :func:`default_T_base_cam`).
    """

    def __init__(
        self,
        features: FeatureParams | None = None,
        params: OdometryParams | None = None,
        T_base_cam: F64 | None = None,
    ) -> None:
        self.features = features or FeatureParams()
        self.params = params or OdometryParams()
        self.T_base_cam = default_T_base_cam() if T_base_cam is None else np.asarray(T_base_cam, np.float64)
        self._T_cam_base = inv_pose(self.T_base_cam)
        self._ad_base_cam = adjoint(self.T_base_cam)
        self.calibration: Pinhole | None = None  # as given with the frames
        self.cam: Pinhole | None = None  # the calibration with the estimated disparity offset applied
        self.offset = self._new_offset()
        self._next_landmark = 0
        self._next_keyframe = 0
        self.frames = 0
        self.resets = 0
        self.losses = 0
        self.frames_rejected = 0  # PnP motion rejected: the essential matrix disagreed and had more support
        self.essential_rejected = 0  # essential pose dropped: it disagreed with a better supported PnP motion
        self.frames_degenerate = (
            0  # motion estimated but its translation too uncertain: the motion model used
        )
        self._prev_stamp: int | None = None
        self._velocity: F64 | None = None  # camera twist: rotation vector rad/s, translation m/s (prev frame)
        self._T_odom_cam = self.T_base_cam.copy()
        self._cov = np.zeros((6, 6))  # right perturbation of T_odom_cam
        self._start_over(reset=False)

    # ------------------------------------------------------------------ state
    def _start_over(self, reset: bool) -> None:
        """Forget every track; the next frame becomes a keyframe at the current pose."""
        self._tracks = _Tracks(self.features.klt_window_px)
        self._prev_gray: npt.NDArray[np.uint8] | None = None
        self._kf_T_odom_cam = self._T_odom_cam.copy()
        self._kf_cov = self._cov.copy()
        self._kf_stamp = 0
        self._kf_features = 0
        self._kf_linked = False  # the next keyframe follows the previous one (no reset between)
        self._T_kf_prev = np.eye(4)  # previous frame in the keyframe (camera)
        self._prev_measured = True  # the previous frame's pose was measured (not the motion model's)
        self._cov_kf_prev = np.zeros((6, 6))
        self._recovering = self.params.recover_frames if reset else 0
        self._pending_reset = reset

    def reset(self) -> None:
        """Back to the origin with no tracks and no motion model (counters kept)."""
        self._T_odom_cam = self.T_base_cam.copy()
        self._cov = np.zeros((6, 6))
        self._velocity = None
        self._prev_stamp = None
        self._start_over(reset=False)

    def _new_offset(self) -> OffsetEstimate:
        p = self.params
        return OffsetEstimate(
            p.disparity_offset_prior_px,
            p.disparity_offset_min_sigma_px,
            p.disparity_offset_limit_px,
            1.0 / p.disparity_offset_frame_sigma_px**2,
            p.disparity_offset_dead_zone_px,
            len(OFFSET_MODELS[p.disparity_offset_model]),
        )

    def _apply_offset(self) -> None:
        """The calibration used from here on: ``delta_cx`` corrected by the applied disparity offset."""
        assert self.calibration is not None
        self.cam = with_offset(self.calibration, self.offset.applied, self.params.disparity_offset_model)

    def rig(self) -> StereoRig:
        """The calibration and extrinsic the backend needs (after the first frame)."""
        if self.cam is None:
            raise ParameterError('StereoOdometry.rig(): no frame processed yet')
        c = self.cam
        return StereoRig(c.fx, c.fy, 0.0, c.cx, c.cy, c.baseline_m, self.T_base_cam)

    @property
    def T_odom_base(self) -> F64:
        """The current body pose."""
        return self._T_odom_cam @ self._T_cam_base

    # ------------------------------------------------------------------ main entry
    def process(
        self, left: npt.NDArray[np.uint8], right: npt.NDArray[np.uint8], stamp_ns: int, cam: Pinhole
    ) -> FrameResult:
        """Process one rectified grey pair (uint8 HxW) stamped ``stamp_ns`` with calibration ``cam``."""
        t_start = time.perf_counter()
        times: dict[str, float] = {}
        stats: dict[str, float] = {}
        event = ''
        p = self.params
        if self._prev_stamp is not None and stamp_ns <= self._prev_stamp:
            event = (
                f'stamp {stamp_ns} ns is not after the previous one ({self._prev_stamp} ns; a bag loop or '
                f'a clock jump): odometry reset to the origin'
            )
            self.resets += 1
            self.reset()
            self._start_over(reset=True)
        elif self.calibration is not None and cam != self.calibration:
            event = (
                'calibration changed: tracks dropped, re-initialised where the motion model puts this frame'
            )
            dt_s = (stamp_ns - self._prev_stamp) * 1e-9 if self._prev_stamp is not None else 0.0
            self._T_odom_cam = self._T_odom_cam @ self._predict(dt_s)
            self._cov = self._cov + self._motion_model_cov()
            self._start_over(reset=True)
            self.offset = self._new_offset()
        self.calibration = cam
        self._apply_offset()
        dt_s = 0.0 if self._prev_stamp is None else (stamp_ns - self._prev_stamp) * 1e-9
        self.frames += 1
        first = self._prev_gray is None
        T_prev_cur_pred = self._predict(dt_s)
        t0 = time.perf_counter()
        if not first:
            self._track(left, T_prev_cur_pred)
        times['track_ms'] = (time.perf_counter() - t0) * 1e3
        tr = self._tracks
        stats['tracked'] = len(tr)
        t0 = time.perf_counter()
        tr.X_prev = tr.X
        tr.obs, tr.X, rig = self._stereo(left, right, tr.uv, tr.disparity_guess, check_rig=True)
        times['stereo_ms'] = (time.perf_counter() - t0) * 1e3
        stats['stereo'] = int(np.isfinite(tr.X).all(axis=1).sum())
        t0 = time.perf_counter()
        motion = None if first else self._motion()
        times['motion_ms'] = (time.perf_counter() - t0) * 1e3
        n_inl = 0 if motion is None else int(motion[2].sum())
        stats['inliers_pnp'] = n_inl
        stats['motion_rms_px'] = self._last_rms_px if motion is not None else math.nan
        t0 = time.perf_counter()
        essential = ess_cov = None
        rejected = False
        stats.update(inliers_essential=0, essential_inlier_ratio=math.nan, essential_pnp_angle_deg=math.nan)
        if motion is not None:
            essential, ess_cov = self._essential(inv_pose(self._T_kf_prev) @ motion[0], stats)
            angle = stats['essential_pnp_angle_deg']
            # compared only when the previous frame's pose was measured: against a motion-model pose
            # the PnP step since then is not a measurement the essential matrix can contradict
            if self._prev_measured and math.isfinite(angle) and angle > p.max_essential_pnp_deg:
                # they disagree: the better supported one wins (inlier share of the features each used)
                pnp_ratio = n_inl / max(int(tr.in_keyframe.sum()), 1)
                if stats['essential_inlier_ratio'] > pnp_ratio and essential is not None:
                    rejected = True
                    self.frames_rejected += 1
                else:
                    essential = ess_cov = None
                    self.essential_rejected += 1
        times['essential_ms'] = (time.perf_counter() - t0) * 1e3
        # tracking state and the motion since the keyframe (camera frame)
        lost = not first and n_inl < p.min_inliers_lost
        degenerate = False  # a motion whose translation the features do not pin down (edges only)
        if motion is not None and not lost and not rejected:
            sigma_t = float(np.sqrt(np.linalg.eigvalsh(motion[1][3:, 3:]).max()))
            stats['motion_sigma_m'] = sigma_t
            # the step the uncertainty is compared with: the motion model's while it has a velocity,
            # the measured one before (start-up, after a gap): never a prediction of zero
            step_m = float(np.linalg.norm(
                (self._T_kf_prev @ T_prev_cur_pred)[:3, 3] if self._velocity is not None else motion[0][:3, 3]
            ))
            if sigma_t > p.max_motion_sigma_m + p.max_motion_sigma_ratio * step_m:
                degenerate = True
                self.frames_degenerate += 1
        if first:
            state = TrackingState.RECOVERING if self._recovering else TrackingState.OK
            T_kf_cur, cov_kf_cur = np.eye(4), np.zeros((6, 6))
        elif rejected:
            assert essential is not None and ess_cov is not None
            state = TrackingState.FEW_FEATURES
            T_kf_cur = self._T_kf_prev @ essential
            cov_kf_cur = (self._cov_kf_prev + ess_cov) * p.degraded_covariance_factor
        elif lost or motion is None or degenerate:
            state = TrackingState.LOST if lost else TrackingState.FEW_FEATURES
            if degenerate and self._recovering:
                state = TrackingState.RECOVERING
            T_kf_cur = self._T_kf_prev @ T_prev_cur_pred
            cov_kf_cur = self._cov_kf_prev + self._motion_model_cov()
            if lost:
                self.losses += 1
                event = event or (
                    f'tracking lost ({n_inl} motion inliers < min_inliers_lost={p.min_inliers_lost}, '
                    f'{len(tr)} features tracked): pose continued by the motion model, '
                    're-initialised from this frame'
                )
        else:
            T_kf_cur, cov_kf_cur, inl = motion
            state = TrackingState.OK
            if self._recovering:
                state = TrackingState.RECOVERING
            elif n_inl < p.min_inliers_ok:
                state = TrackingState.FEW_FEATURES
            if state is not TrackingState.OK:
                cov_kf_cur = cov_kf_cur * p.degraded_covariance_factor
            tr.keep(inl | ~tr.in_keyframe)  # drop motion outliers; keep features without keyframe stereo
        if self._recovering and not first:
            self._recovering -= 1
        make_keyframe = not lost and (first or self._need_keyframe(T_kf_cur, stamp_ns))
        t0 = time.perf_counter()
        if make_keyframe and not first and self.features.keyframe_alignment:
            stats['aligned'] = self._align(left, right)
            if not (rejected or degenerate or motion is None):  # the motion again from the aligned features
                T_kf_cur, cov_kf_cur = self._refine_motion(T_kf_cur, cov_kf_cur)
        times['align_ms'] = (time.perf_counter() - t0) * 1e3
        T_prev_cur = inv_pose(self._T_kf_prev) @ T_kf_cur
        self._T_odom_cam = self._kf_T_odom_cam @ T_kf_cur
        A = adjoint(inv_pose(T_kf_cur))
        self._cov = A @ self._kf_cov @ A.T + cov_kf_cur
        if dt_s > 0 and not (lost or rejected or degenerate or motion is None):
            self._velocity = np.concatenate([log_so3(T_prev_cur[:3, :3]), T_prev_cur[:3, 3]]) / dt_s
        inlier_ids = tr.ids[tr.in_keyframe & np.isfinite(tr.uv_prev).all(axis=1)] if not first else tr.ids[:0]
        # keyframe
        t0 = time.perf_counter()
        keyframe = None
        if lost:
            self._start_over(reset=True)
            self._recovering = p.recover_frames
            keyframe = self._make_keyframe(left, right, stamp_ns, np.eye(4), cov_kf_cur)
        elif make_keyframe:
            keyframe = self._make_keyframe(left, right, stamp_ns, T_kf_cur, cov_kf_cur)
        else:
            self._T_kf_prev, self._cov_kf_prev = T_kf_cur, cov_kf_cur
            self._prev_measured = not (motion is None or degenerate)
        times['keyframe_ms'] = (time.perf_counter() - t0) * 1e3
        self._prev_gray = left
        self._prev_stamp = stamp_ns
        tr = self._tracks
        stats['features'] = len(tr)
        stats['keyframes'] = self._next_keyframe
        stats['disparity_offset_px'] = self.offset.value_px
        stats['disparity_offset_applied_px'] = self.offset.applied_px
        stats['disparity_offset_sigma_px'] = self.offset.sigma_px
        times['total_ms'] = (time.perf_counter() - t_start) * 1e3
        T_odom_base = self.T_odom_base
        return FrameResult(
            stamp_ns=stamp_ns,
            T_odom_base=T_odom_base,
            pose_covariance=self._ros_pose_cov(T_odom_base, self._cov),
            twist=self._twist(T_prev_cur, dt_s),
            twist_covariance=self._twist_cov(cov_kf_cur, dt_s),
            state=state,
            event=event,
            essential=essential,
            essential_covariance=None if ess_cov is None else _SWAP @ ess_cov @ _SWAP.T,
            keyframe=keyframe,
            stats=stats,
            times_ms=times,
            uv=tr.uv.copy(),
            uv_prev=tr.uv_prev.copy(),
            inlier=np.isin(tr.ids, inlier_ids),
            rig=rig,
        )

    # ------------------------------------------------------------------ stages
    def _motion_model_cov(self) -> F64:
        """Covariance (GTSAM order) one frame of the constant-velocity model adds."""
        p = self.params
        return np.diag([p.motion_model_sigma_rad**2] * 3 + [p.motion_model_sigma_m**2] * 3)

    def _predict(self, dt_s: float) -> F64:
        """``T_prev_cur`` of the camera predicted by the constant-velocity model over dt_s."""
        if self._velocity is None or dt_s <= 0 or dt_s > self.params.max_prediction_gap_s:
            return np.eye(4)
        return make_pose(exp_so3(self._velocity[:3] * dt_s), self._velocity[3:] * dt_s)

    def _track(self, left: npt.NDArray[np.uint8], T_prev_cur_pred: F64) -> None:
        """KLT from the previous image, started where the keyframe points are predicted to appear."""
        tr, cam = self._tracks, self.cam
        assert cam is not None and self._prev_gray is not None
        if not len(tr):
            return
        T_kf_pred = self._T_kf_prev @ T_prev_cur_pred
        guess = tr.uv.copy()
        # disparity guess: the predicted keyframe point's, else the previous frame's (NaN: none)
        tr.disparity_guess = (tr.obs[:, 0] - tr.obs[:, 2] - cam.delta_cx).astype(np.float32)
        has_kf = tr.in_keyframe
        Xc = (np.nan_to_num(tr.kf_X) - T_kf_pred[:3, 3]) @ T_kf_pred[:3, :3]
        front = has_kf & (Xc[:, 2] > self.params.min_depth_m)
        if front.any():
            pred = project_stereo(Xc[front], cam)
            guess[front] = pred[:, :2].astype(np.float32)
            tr.disparity_guess[front] = (pred[:, 0] - pred[:, 2] - cam.delta_cx).astype(np.float32)
        h, w = left.shape[:2]
        np.clip(guess[:, 0], 0, w - 1, out=guess[:, 0])
        np.clip(guess[:, 1], 0, h - 1, out=guess[:, 1])
        new_uv, ok = track(self._prev_gray, left, tr.uv, self.features, guess)
        if ok.mean() < 0.5:  # the motion model was wrong (a sudden turn): search wider from the mean flow
            lost = ~ok
            flow = np.median(new_uv[ok] - tr.uv[ok], axis=0) if ok.any() else np.zeros(2, np.float32)
            wide = dataclasses.replace(self.features, klt_levels=self.features.klt_levels + 2)
            again, ok_again = track(self._prev_gray, left, tr.uv[lost], wide, tr.uv[lost] + flow)
            new_uv[lost], ok[lost] = again, ok_again
        tr.uv_prev = tr.uv
        tr.uv = new_uv
        tr.keep(ok)

    def _stereo(
        self,
        left: npt.NDArray[np.uint8],
        right: npt.NDArray[np.uint8],
        uv: F32,
        guess: F32 | None,
        check_rig: bool = False,
    ) -> tuple[F64, F64, epipolar.RigCheck | None]:
        """Obs (N, 3) and X (N, 3) of features uv (NaN without a valid match), and the rig check."""
        cam, p = self.cam, self.params
        assert cam is not None
        m = match_stereo(left, right, uv, self.features, cam.delta_cx, guess)
        disparity = cam.disparity(uv[:, 0], m.u_right) if cam.yaw_px else m.disparity
        X = triangulate(uv, np.where(m.ok, disparity, np.nan), cam.fx, cam.fy, cam.cx, cam.cy, cam.baseline_m)
        with np.errstate(invalid='ignore'):
            good = m.ok & (X[:, 2] >= p.min_depth_m)
        X[~good] = np.nan
        obs = np.column_stack([uv[:, 0], uv[:, 1], np.where(good, m.u_right, np.nan)]).astype(np.float64)
        rig = None
        if check_rig:
            uv_r = np.column_stack([m.u_right + np.float32(cam.delta_cx), uv[:, 1] + m.dy])
            rig = epipolar.rig_check(uv[m.converged], uv_r[m.converged], cam.K)
        return obs, X, rig

    def _motion(self) -> tuple[F64, F64, npt.NDArray[np.bool_]] | None:
        """T_kf_cur (camera), its covariance and the inlier mask over the tracks; None if it fails."""
        tr, cam, p = self._tracks, self.cam, self.params
        assert cam is not None
        idx = np.flatnonzero(tr.in_keyframe)
        if len(idx) < max(6, p.min_inliers_lost):
            return None
        found = pnp_ransac(tr.kf_X[idx], tr.uv[idx], cam, p.pnp_threshold_px, p.pnp_iterations)
        if found is None:
            return None
        first = self._refine(found[0], idx[found[1]], p.refine_iterations)
        # every keyframe feature is tested against the refined motion: PnP outliers may come back
        rows = idx[self._refine(first.T_ref_cur, idx, 0).inliers]
        if len(rows) < 6:
            return None
        final = self._refine(first.T_ref_cur, rows, _POLISH_ITERATIONS)  # from a converged start
        t = final.T_ref_cur[:3, 3]
        along_axis = abs(float(t[2])) / max(float(np.linalg.norm(t)), 1e-12)
        if p.estimate_disparity_offset and along_axis >= p.disparity_offset_min_forward:
            # the estimate is updated around its own value (which may still be inside the dead zone)
            assert self.calibration is not None
            estimating = with_offset(self.calibration, self.offset.value, p.disparity_offset_model)
            before = copy.deepcopy(self.offset)
            used = before.applied  # the applied offset the current rows and motion were made with
            for _ in range(_OFFSET_ROUNDS):
                est = self._refine(
                    final.T_ref_cur, rows[final.inliers], _POLISH_ITERATIONS, estimating, offset=True
                )
                self.offset = copy.deepcopy(before)  # a frame is fused once: from its last round
                self.offset.update(est.offset_px, est.offset_information)
                self._apply_offset()
                if np.abs(self.offset.applied - used).max() <= _OFFSET_CHANGE_PX:
                    break
                # the depths changed (the first frames of a mis-calibrated rig): the inliers and the
                # motion again with them, then the frame's offset estimate again from those inliers
                used = self.offset.applied
                rows = idx[self._refine(est.T_ref_cur, idx, 0).inliers]
                if len(rows) < 6:
                    return None
                final = self._refine(est.T_ref_cur, rows, p.refine_iterations)
        inl = np.zeros(len(tr), bool)
        inl[rows[final.inliers]] = True
        return final.T_ref_cur, self._motion_covariance(final), inl

    def _align(self, left: npt.NDArray[np.uint8], right: npt.NDArray[np.uint8]) -> int:
        """Align every feature's template in the new keyframe image and match it in the right image again.

        Frame-to-frame KLT drifts when a patch grows or turns (measured on synthetic streets with exact
        truth: 0.6 px after four keyframes on features the camera approaches); aligning each feature's
        first appearance (affine, :func:`mvg_ros.core.features.align_affine`) puts the keyframe
        observations back on the point that was detected. Features whose alignment fails keep their
        tracked position. Returns the number aligned.
        """
        tr, cam, f = self._tracks, self.cam, self.features
        assert cam is not None
        if not len(tr):
            return 0
        fit = align_affine(
            left,
            tr.templates,
            tr.uv,
            tr.A,
            f.alignment_iterations,
            f.alignment_min_zncc,
            f.alignment_max_shift_px,
        )
        tr.uv = np.where(fit.ok[:, None], fit.uv, tr.uv)
        tr.A = np.where(fit.ok[:, None, None], fit.A, tr.A)
        guess = cam.disparity(tr.obs[:, 0], tr.obs[:, 2]).astype(np.float32)
        tr.obs, tr.X, _ = self._stereo(left, right, tr.uv, guess)
        return int(fit.ok.sum())

    def _refine_motion(self, T_kf_cur: F64, cov_kf_cur: F64) -> tuple[F64, F64]:
        """The stereo refinement of ``T_kf_cur`` again over the current observations (after alignment)."""
        tr, p = self._tracks, self.params
        rows = np.flatnonzero(tr.in_keyframe)
        if len(rows) < max(6, p.min_inliers_lost):
            return T_kf_cur, cov_kf_cur
        m = self._refine(T_kf_cur, rows, _POLISH_ITERATIONS)
        if int(m.inliers.sum()) < p.min_inliers_lost:
            return T_kf_cur, cov_kf_cur
        return m.T_ref_cur, self._motion_covariance(m)

    def _refine(
        self,
        T: F64,
        rows: npt.NDArray[np.intp],
        iterations: int,
        cam: Pinhole | None = None,
        offset: bool = False,
    ) -> StereoMotion:
        """Two-way stereo refinement of ``T`` (keyframe -> current camera) over the track rows."""
        tr, p = self._tracks, self.params
        with_cam = self.cam if cam is None else cam
        assert with_cam is not None
        return refine_stereo(
            T,
            tr.kf_obs[rows],
            tr.obs[rows],
            with_cam,
            huber_px=p.refine_huber_px,
            inlier_px=p.refine_inlier_px,
            iterations=iterations,
            estimate_offset=offset,
            offset_prior_information=self.offset.information,
            offset_model=p.disparity_offset_model,
        )

    def _motion_covariance(self, m: StereoMotion) -> F64:
        """The refinement's covariance, from its residual variance but never below the assumed pixel noise."""
        self._last_rms_px = m.rms_px
        return m.covariance * max(1.0, (self.params.pixel_sigma_px / max(m.rms_px, 1e-6)) ** 2)

    def _essential(self, T_prev_cur_pnp: F64, stats: dict[str, float]) -> tuple[F64 | None, F64 | None]:
        """Essential-matrix ``T_prev_cur`` scaled by stereo, its covariance (GTSAM order); fills stats."""
        tr, cam, p = self._tracks, self.cam, self.params
        assert cam is not None
        both = np.isfinite(tr.uv_prev).all(axis=1)
        if both.sum() < 8:
            return None, None
        parallax = float(np.median(np.linalg.norm(tr.uv[both] - tr.uv_prev[both], axis=1)))
        stats['parallax_px'] = parallax
        if parallax < p.essential_min_parallax_px:
            return None, None
        found = epipolar.essential_pose(
            tr.uv_prev[both], tr.uv[both], cam.K, p.essential_threshold_px, p.essential_method
        )
        if found is None:
            return None, None
        stats['inliers_essential'] = found.n_inliers
        stats['essential_inlier_ratio'] = found.inlier_ratio
        stats['essential_pnp_angle_deg'] = epipolar.pose_difference_deg(found.pose(1.0), T_prev_cur_pnp)[0]
        inl = found.inliers
        scale = epipolar.stereo_scale(
            found.R_prev_cur, found.t_dir_prev_cur, tr.X_prev[both][inl], tr.X[both][inl]
        )
        if not math.isfinite(scale):
            return None, None
        # rotation: pixel noise over the focal length and the inliers; translation: the scale's spread
        sigma_rot = p.pixel_sigma_px / cam.fx / math.sqrt(found.n_inliers)
        sigma_t = max(abs(scale) * 0.01, 1e-4)
        return found.pose(scale), np.diag([sigma_rot**2] * 3 + [sigma_t**2] * 3)

    def _neighbour_disparity(self, uv: F32, k: int = 5) -> F32 | None:
        """Disparity guesses for new features: the median of the k nearest matched features' (px)."""
        tr, cam = self._tracks, self.cam
        assert cam is not None
        have = np.isfinite(tr.obs[:, 2])
        if have.sum() < k:
            return None
        known_uv = tr.uv[have]
        known_d = (tr.obs[have, 0] - tr.obs[have, 2] - cam.delta_cx).astype(np.float32)
        d2 = (uv[:, None, 0] - known_uv[None, :, 0]) ** 2 + (uv[:, None, 1] - known_uv[None, :, 1]) ** 2
        nearest = np.argpartition(d2, k - 1, axis=1)[:, :k]
        return np.asarray(np.median(known_d[nearest], axis=1), np.float32)

    def _need_keyframe(self, T_kf_cur: F64, stamp_ns: int) -> bool:
        tr, p = self._tracks, self.params
        has_kf = tr.in_keyframe
        if has_kf.sum() < p.keyframe_min_tracked_ratio * max(self._kf_features, 1):
            return True
        if has_kf.any():
            parallax = float(np.median(np.linalg.norm(tr.uv[has_kf] - tr.kf_uv[has_kf], axis=1)))
            if parallax > p.keyframe_parallax_px:
                return True
        if float(np.linalg.norm(T_kf_cur[:3, 3])) > p.keyframe_max_distance_m:
            return True
        if math.degrees(rotation_angle_rad(T_kf_cur[:3, :3])) > p.keyframe_max_rotation_deg:
            return True
        return (stamp_ns - self._kf_stamp) * 1e-9 >= p.keyframe_max_interval_s

    def _make_keyframe(
        self,
        left: npt.NDArray[np.uint8],
        right: npt.NDArray[np.uint8],
        stamp_ns: int,
        T_kf_cur: F64,
        cov_kf_cur: F64,
    ) -> Keyframe:
        """Make the current frame the keyframe: new features, keyframe data, the backend packet.

        ``T_kf_cur`` / ``cov_kf_cur``: camera motion from the previous keyframe and its covariance.
        """
        tr, cam = self._tracks, self.cam
        assert cam is not None
        new_uv = detect(left, tr.uv, self.features)
        if len(new_uv):
            obs, X, _ = self._stereo(left, right, new_uv, self._neighbour_disparity(new_uv))
            ids = np.arange(self._next_landmark, self._next_landmark + len(new_uv), dtype=np.int64)
            self._next_landmark += len(new_uv)
            tr.append(ids, new_uv, obs, X, make_templates(left, new_uv, self.features.klt_window_px))
        tr.kf_obs, tr.kf_X, tr.kf_uv = tr.obs.copy(), tr.X.copy(), tr.uv.copy()
        stereo = tr.in_keyframe
        self._kf_features = int(stereo.sum())
        T_prev_curr = cov_body = None
        if self._kf_linked:
            T_prev_curr = self.T_base_cam @ T_kf_cur @ self._T_cam_base
            cov_body = self._ad_base_cam @ cov_kf_cur @ self._ad_base_cam.T
            cov_body = 0.5 * (cov_body + cov_body.T)
        obs_arr = np.zeros(int(stereo.sum()), OBSERVATION_DTYPE)
        obs_arr['landmark_id'] = tr.ids[stereo]
        obs_arr['keyframe_id'] = self._next_keyframe
        obs_arr['u_left_px'] = tr.kf_obs[stereo, 0]
        obs_arr['v_px'] = tr.kf_obs[stereo, 1]
        # as an ideal pair (equal cx, no yaw) sees it
        obs_arr['u_right_px'] = tr.kf_obs[stereo, 2] + cam.offset_at(tr.kf_obs[stereo, 2])
        obs_arr['stamp_ns'] = stamp_ns
        kf = Keyframe(
            self._next_keyframe,
            stamp_ns,
            self.T_odom_base,
            T_prev_curr,
            cov_body,
            obs_arr,
            reset=self._pending_reset,
        )
        self._next_keyframe += 1
        self._kf_T_odom_cam = self._T_odom_cam.copy()
        self._kf_cov = self._cov.copy()
        self._kf_stamp = stamp_ns
        self._kf_linked = True
        self._pending_reset = False
        self._T_kf_prev = np.eye(4)
        self._cov_kf_prev = np.zeros((6, 6))
        self._prev_measured = True
        return kf

    # ------------------------------------------------------------------ output conversions
    def _ros_pose_cov(self, T_odom_base: F64, cov_cam: F64) -> F64:
        """Right-perturbation covariance of T_odom_cam -> ROS covariance of T_odom_base (odom axes)."""
        cov_body = self._ad_base_cam @ cov_cam @ self._ad_base_cam.T
        R = T_odom_base[:3, :3]
        rot = np.block([[R, np.zeros((3, 3))], [np.zeros((3, 3)), R]])
        c = _SWAP @ rot @ cov_body @ rot.T @ _SWAP.T
        return np.asarray(0.5 * (c + c.T))

    def _twist(self, T_prev_cur_cam: F64, dt_s: float) -> F64:
        if dt_s <= 0:
            return np.zeros(6)
        T_body = self.T_base_cam @ T_prev_cur_cam @ self._T_cam_base
        return np.concatenate([T_body[:3, 3], log_so3(T_body[:3, :3])]) / dt_s

    def _twist_cov(self, cov_cam: F64, dt_s: float) -> F64:
        """Twist covariance (ROS order, base_link): the motion since the keyframe over dt (conservative)."""
        if dt_s <= 0:
            return np.eye(6) * 1e6
        cov_body = self._ad_base_cam @ cov_cam @ self._ad_base_cam.T
        return np.asarray(_SWAP @ cov_body @ _SWAP.T / dt_s**2)
