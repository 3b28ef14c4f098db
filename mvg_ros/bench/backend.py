"""`mvg-ros bench backend`: update time per keyframe of the fixed-lag backend (``--factors``).

A synthetic sequence (:func:`make_track_sequence`: points in front of an ideal stereo rig, a
gently curving 1 m-per-keyframe drive, ~150 tracked landmarks per keyframe, ``--noise`` (tracked:
0.15 px on u and v, 0.05 px on the disparity; independent: 0.5 px on each coordinate), 5 % outlier
tracks, a frontend chaining relative motions with 0.001 rad and 0.01 m noise per
keyframe) runs through the backend ``--factors`` names (:func:`mvg_ros.core.backend.make_backend`:
``landmarks``, the default, or ``smart``) at each window size. One line per window,
ending in ``window=<n> median_ms=<float> p95_ms=<float>`` (over the keyframes after the window
first fills), with the Python share (bookkeeping + factor construction, ``build_ms``) and the
GTSAM share (``optimize_ms``) beside it, and the ATE (SE(3)-aligned RMSE) of the backend's
trajectory and of the frontend's on that sequence.

Baseline, measured in the same run on the same graphs: at every ``--baseline-every``-th keyframe,
the backend's current window (every factor the smoother holds except the marginal factors of the
poses that already left, replaced by a prior on the oldest window pose) is optimised from the
same starting values by one plain ``gtsam.LevenbergMarquardtOptimizer``, i.e. the sliding-window
bundle adjustment "rebuilt every keyframe" of the issue's prototype, timed from graph building to
convergence. ``ratio_lm`` = backend median / LM median: below 1, the incremental smoother is
cheaper than re-solving the window. Absolute times depend on the machine (2 shared cores here);
the ratio travels.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time

import gtsam
import numpy as np
import numpy.typing as npt

from mvg_ros.core.backend import BackendParams, SmartStereoBackend, make_backend
from mvg_ros.core.camera import R_BODY_OPTICAL
from mvg_ros.core.metrics import ate
from mvg_ros.core.tracks import OBSERVATION_DTYPE, Keyframe, StereoRig
from mvg_ros.errors import ParameterError

__all__ = ['TrackSequence', 'make_rig', 'make_track_sequence', 'MOTIONS', 'add_arguments', 'run']

FloatArray = npt.NDArray[np.float64]

MOTIONS = ('drive', 'static', 'rotation')
STAMP0_NS = 1_000_000_000
WIDTH, HEIGHT = 640, 480


def make_rig(baseline_m: float = 0.3) -> StereoRig:
    """An ideal rectified 640x480 rig (fx = fy = 450 px), left camera 1.2 m above base_link, looking +x."""
    T = np.eye(4)
    T[:3, :3] = R_BODY_OPTICAL
    T[:3, 3] = [0.2, 0.0, 1.2]
    return StereoRig(fx=450.0, fy=450.0, skew=0.0, cx=320.0, cy=240.0, baseline_m=baseline_m, T_base_cam=T)


@dataclasses.dataclass(frozen=True)
class TrackSequence:
    """Keyframes as the frontend would hand them over, with the ground truth they came from."""

    rig: StereoRig
    keyframes: tuple[Keyframe, ...]
    T_gt: FloatArray  # (N, 4, 4) true T_odom_base
    T_frontend: FloatArray  # (N, 4, 4) the frontend's chained estimate
    outlier_landmarks: frozenset[int]
    points_odom: dict[int, FloatArray]  # landmark id -> its true position in odom (m)


def _trajectory(motion: str, n: int, step_m: float) -> FloatArray:
    T = np.tile(np.eye(4), (n, 1, 1))
    pos = np.zeros(3)
    for k in range(n):
        if motion == 'drive':
            yaw = 0.25 * np.sin(k / 12.0)
            pitch, roll = 0.01 * np.sin(k / 5.0), 0.01 * np.cos(k / 7.0)
        elif motion == 'rotation':
            yaw, pitch, roll = np.radians(2.0) * k, 0.0, 0.0
        else:
            yaw = pitch = roll = 0.0
        T[k, :3, :3] = gtsam.Rot3.Ypr(yaw, pitch, roll).matrix()
        T[k, :3, 3] = pos
        if motion == 'drive':
            pos = pos + T[k, :3, :3] @ np.array([step_m, 0.0, 0.0])
            pos[2] = 0.05 * np.sin(k / 6.0)
    return T


def _project(rig: StereoRig, T_odom_cam: FloatArray, P: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(uL, uR, v) rows (N, 3) and depths (N,) of world points P (N, 3) in the camera T_odom_cam."""
    R, t = T_odom_cam[:3, :3], T_odom_cam[:3, 3]
    pc = (P - t) @ R
    z = pc[:, 2]
    with np.errstate(divide='ignore', invalid='ignore'):
        uL = rig.fx * pc[:, 0] / z + rig.skew * pc[:, 1] / z + rig.cx
        v = rig.fy * pc[:, 1] / z + rig.cy
        uR = uL - rig.fx * rig.baseline_m / z
    return np.stack([uL, uR, v], axis=1), z


def make_track_sequence(
    n_keyframes: int = 60,
    landmarks_per_keyframe: int = 150,
    *,
    motion: str = 'drive',
    step_m: float = 1.0,
    depth_range_m: tuple[float, float] = (3.0, 40.0),
    pixel_sigma_px: float = 0.0,
    disparity_sigma_px: float | None = None,
    outlier_fraction: float = 0.0,
    outlier_px: tuple[float, float] = (10.0, 40.0),
    frontend_rotation_sigma_rad: float = 0.0,
    frontend_translation_sigma_m: float = 0.0,
    track_loss: float = 0.08,
    resets: tuple[int, ...] = (),
    seed: int = 0,
    rig: StereoRig | None = None,
) -> TrackSequence:
    """A deterministic synthetic frontend output (SFMdata-style: known points, known poses).

    Each keyframe keeps the tracks still in view (each lost with probability ``track_loss``) and
    spawns new landmarks in its own view (uniform pixel, depth uniform in ``depth_range_m``) up to
    ``landmarks_per_keyframe``. Observations are exact projections plus ``pixel_sigma_px`` Gaussian
    noise on u_left, u_right and v, each independent; with ``disparity_sigma_px`` the noise is that of
    a tracked feature instead: ``pixel_sigma_px`` on u_left and v, and u_right follows u_left with
    ``disparity_sigma_px`` of its own (u_left and u_right correlated); ``outlier_fraction`` of the
    spawned tracks get gross errors
    (each coordinate of every observation off by a uniform ``outlier_px`` magnitude, random sign).
    The frontend chains ``T_prev_curr = T_true @ Exp(xi)``, ``xi ~ N(0, diag(sr^2 I, st^2 I))``, and
    reports that covariance (floored at 1e-4 rad and 1e-3 m). At the indices in ``resets`` the
    frontend re-initialises: ``reset=True``, no ``T_prev_curr``, every track ends (the pose keeps
    chaining, so the frontend's odometry is continuous).
    """
    if motion not in MOTIONS:
        raise ParameterError(f'motion = {motion!r}: accepted {", ".join(MOTIONS)}')
    rig = rig if rig is not None else make_rig()
    rng = np.random.default_rng(seed)
    T_gt = _trajectory(motion, n_keyframes, step_m)
    T_bc = np.asarray(rig.T_base_cam)
    sr = frontend_rotation_sigma_rad
    st = frontend_translation_sigma_m
    cov = np.diag([max(sr, 1e-4) ** 2] * 3 + [max(st, 1e-3) ** 2] * 3)
    points: dict[int, FloatArray] = {}
    outliers: set[int] = set()
    active: list[int] = []
    next_id = 0
    keyframes = []
    T_front = np.tile(np.eye(4), (n_keyframes, 1, 1))
    T_front[0] = T_gt[0]
    for k in range(n_keyframes):
        T_cam = T_gt[k] @ T_bc
        reset = k in resets
        if reset:
            active = []
        rows = []
        if active:
            P = np.array([points[i] for i in active])
            z_all, depth = _project(rig, T_cam, P)
            keep = []
            for j, lid in enumerate(active):
                uL, uR, v = z_all[j]
                inside = depth[j] > 0.5 and 0 <= uL < WIDTH and 0 <= uR < WIDTH and 0 <= v < HEIGHT
                if inside and rng.random() >= track_loss:
                    keep.append(lid)
            active = keep
        while len(active) < landmarks_per_keyframe:
            u, v = rng.uniform(0, WIDTH), rng.uniform(0, HEIGHT)
            d = rng.uniform(*depth_range_m)
            pc = np.array([(u - rig.cx) / rig.fx * d, (v - rig.cy) / rig.fy * d, d])
            P_w = T_cam[:3, :3] @ pc + T_cam[:3, 3]
            if rig.fx * rig.baseline_m / d > u:
                continue  # not in the right image
            points[next_id] = P_w
            if rng.random() < outlier_fraction:
                outliers.add(next_id)
            active.append(next_id)
            next_id += 1
        P = np.array([points[i] for i in active]).reshape(-1, 3)
        z_all, _ = _project(rig, T_cam, P)
        noise = rng.normal(0.0, 1.0, z_all.shape) * pixel_sigma_px
        if disparity_sigma_px is not None:  # u_right = the noisy u_left minus a noisy disparity
            noise[:, 1] = noise[:, 0] + rng.normal(0.0, disparity_sigma_px, len(z_all))
        z_all = z_all + noise
        for j, lid in enumerate(active):
            if lid in outliers:
                mag = rng.uniform(*outlier_px, size=3) * rng.choice([-1.0, 1.0], size=3)
                z_all[j] += mag
            rows.append((lid, k, *z_all[j], STAMP0_NS + k * 100_000_000))
        obs = np.array(rows, dtype=OBSERVATION_DTYPE) if rows else np.zeros(0, OBSERVATION_DTYPE)
        if k == 0:
            T_rel = None
        else:
            xi = np.concatenate([rng.normal(0, sr, 3), rng.normal(0, st, 3)])
            T_rel = np.linalg.inv(T_gt[k - 1]) @ T_gt[k] @ gtsam.Pose3.Expmap(xi).matrix()
            T_front[k] = T_front[k - 1] @ T_rel
        no_link = k == 0 or reset
        keyframes.append(Keyframe(
            keyframe_id=k, stamp_ns=STAMP0_NS + k * 100_000_000, T_odom_base=T_front[k].copy(),
            T_prev_curr=None if no_link else T_rel, motion_covariance=None if no_link else cov,
            observations=obs, reset=reset,
        ))
    return TrackSequence(rig, tuple(keyframes), T_gt, T_front, frozenset(outliers), points)


# ---------------------------------------------------------------------------------------- benchmark


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of the backend benchmark."""
    parser.add_argument('--keyframes', type=int, default=120, help='keyframes per run (default %(default)s)')
    parser.add_argument('--landmarks', type=int, default=150,
                        help='landmarks tracked per keyframe (default %(default)s)')
    parser.add_argument('--windows', default='10,25', help='window sizes in keyframes (default %(default)s)')
    parser.add_argument('--factors', default='landmarks',
                        help='landmarks or smart (default %(default)s)')
    parser.add_argument('--smoother', default='incremental',
                        help='incremental or batch (default %(default)s)')
    parser.add_argument('--leaving', default='marginalize',
                        help="leaving_observations: marginalize or drop (default %(default)s)")
    parser.add_argument('--pixel-sigma', type=float, default=1.0,
                        help='pixel_sigma_px of the smart factors (default %(default)s; the data has 0.5 px)')
    parser.add_argument('--noise', default='tracked', choices=('tracked', 'independent'),
                        help="observation noise: 'tracked' (0.15 px on u and v, u_right following u_left "
                        "with 0.05 px of disparity noise: the frontend's tracks) or 'independent' (0.5 px "
                        'on each of u_left, u_right, v); default %(default)s')
    parser.add_argument('--baseline-every', type=int, default=10,
                        help='time the plain LM baseline at every N-th keyframe (default %(default)s)')
    parser.add_argument('--seed', type=int, default=0, help='sequence seed (default %(default)s)')


def _lm_baseline_ms(backend: SmartStereoBackend) -> float:  # or its LandmarkStereoBackend subclass
    """Time of one plain LevenbergMarquardtOptimizer over the backend's current window (see module doc)."""
    t0 = time.perf_counter()
    graph, values = backend.window_graph()
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, gtsam.LevenbergMarquardtParams()).optimize()
    for key in result.keys():
        if gtsam.Symbol(key).chr() == ord('x'):  # the poses (landmarks are read as points)
            result.atPose3(key).matrix()
    return (time.perf_counter() - t0) * 1e3


def run(args: argparse.Namespace) -> int:
    """Print one line per window size: times, the ratio against the LM baseline, and the ATE."""
    windows = [int(w) for w in str(args.windows).split(',') if w.strip()]
    if args.keyframes < 3 or not windows or args.baseline_every < 1:
        raise ParameterError('need --keyframes >= 3, at least one window and --baseline-every >= 1')
    tracked = args.noise == 'tracked'
    noise = dict(pixel_sigma_px=0.15, disparity_sigma_px=0.05) if tracked else dict(pixel_sigma_px=0.5)
    seq = make_track_sequence(args.keyframes, args.landmarks, outlier_fraction=0.05,
                              frontend_rotation_sigma_rad=0.001, frontend_translation_sigma_m=0.01,
                              seed=args.seed, **noise)
    ate_front = ate(seq.T_gt, seq.T_frontend)[0].rmse
    for w in windows:
        params = BackendParams(factors=args.factors, window_keyframes=w, smoother=args.smoother,
                               leaving_observations=args.leaving, pixel_sigma_px=args.pixel_sigma)
        backend = make_backend(seq.rig, params)
        total, build, opt, lm, landmarks, factors = [], [], [], [], [], []
        for k, kf in enumerate(seq.keyframes):
            res = backend.add_keyframe(kf)
            if k < w:
                continue  # time the full window only
            total.append(res.update_ms)
            build.append(res.build_ms)
            opt.append(res.optimize_ms)
            landmarks.append(res.landmarks)
            factors.append(res.factors)
            if k % args.baseline_every == 0:
                lm.append(_lm_baseline_ms(backend))
        if not total:
            raise ParameterError(f'--keyframes {args.keyframes} does not fill a window of {w}')
        med = statistics.median(total)
        p95 = float(np.percentile(total, 95))
        lm_med = statistics.median(lm) if lm else float('nan')
        ate_back = ate(seq.T_gt, np.array([p.T_odom_base for p in backend.trajectory()]))[0].rmse
        print(
            f'backend {args.factors} {args.smoother} window {w}: {med:.1f} ms per keyframe '
            f'(median of {len(total)}), '
            f'python {statistics.median(build):.1f} ms + gtsam {statistics.median(opt):.1f} ms, '
            f'{statistics.median(landmarks):.0f} landmarks {statistics.median(factors):.0f} factors, '
            f'plain LM on the same window {lm_med:.1f} ms; ATE {ate_back:.4f} m, frontend {ate_front:.4f} m '
            f'ratio_lm={med / lm_med:.3f} ate_backend_m={ate_back:.5f} ate_frontend_m={ate_front:.5f} '
            f'ate_ratio={ate_back / ate_front:.3f} failures={backend.failures} '
            f'window={w} median_ms={med:.2f} p95_ms={p95:.2f}'
        )
    return 0
