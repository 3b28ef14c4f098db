"""Trajectory metrics (ATE, RPE, KITTI drift), stamp association, TUM/KITTI files; pure numpy.

Poses are 4x4 homogeneous ``T_world_body`` arrays of shape (N,4,4) in metres; stamps int ns.
Definitions (the same as evo's, checked in test/test_metrics.py against evo 1.38):
- ATE: RMSE of the position differences after the Umeyama alignment of the estimated positions
  onto the reference ones (SE(3), or Sim(3) with ``with_scale``), evo_ape ``-a`` / ``-as``.
- RPE per distance: pairs (i, j) of consecutive indices where the *reference* path has grown by
  >= delta_m since i (evo ``RPE(delta_unit=meters, pairs_from_reference=True)``); error
  ``E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j)``; translation = |t(E)| m, rotation = angle(E) deg.
- Drift (KITTI devkit ``evaluate_odometry``): from every ``step_frames``-th frame, for each
  segment length L, the first frame whose reference path distance exceeds L; errors of
  ``(P_i^-1 P_j)^-1 (Q_i^-1 Q_j)``: translation / L in %, rotation / L in deg/m, averaged.
- Relative poses (e.g. ``essential_pose``, T_prev_curr): each against the reference motion
  ``Q_{k-1}^-1 Q_k`` between the reference sample k matched to its stamp and the one before;
  rotation error = angle(R_ref^T R_est) deg, direction error = angle between the translations deg,
  scale ratio = |t_est| / |t_ref| (the last two only where |t_ref| >= a minimum, 1 mm).
- Displacement: with the estimate moved rigidly so that its first pose equals the reference's
  first pose (no fit), per pose k the distance between the two displacements from the start,
  ``|(p_est_k - p_est_0) rotated by R_ref_0 R_est_0^T - (p_ref_k - p_ref_0)|`` (m); the criterion
  of a rig that stands almost still (EuRoC: "differs from the ground truth's by <= 1 cm at every
  frame"), where a fitted alignment would absorb most of the error.
"""

from __future__ import annotations

import dataclasses
import math
from decimal import Decimal
from pathlib import Path

import numpy as np
import numpy.typing as npt

from mvg_ros.errors import DatasetError, MetricsError, MvgError

__all__ = [
    'T_from_quat',
    'quat_from_R',
    'associate',
    'umeyama',
    'align',
    'ate',
    'rpe',
    'kitti_drift',
    'default_segment_lengths',
    'path_length_m',
    'cumulative_distance_m',
    'ErrorStats',
    'DriftResult',
    'RelativePoseErrors',
    'reference_steps',
    'relative_pose_errors',
    'displacement_errors',
    'read_trajectory',
    'write_tum',
    'write_kitti',
    'KITTI_LENGTHS_M',
    'MetricsError',
]

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

#: Segment lengths of the KITTI odometry benchmark (metres), used when the reference path is long enough.
KITTI_LENGTHS_M = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)


def T_from_quat(t_xyz: npt.ArrayLike, q_xyzw: npt.ArrayLike) -> FloatArray:
    """4x4 pose from a translation (m) and a quaternion (x, y, z, w; normalised here)."""
    x, y, z, w = np.asarray(q_xyzw, dtype=np.float64)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if not n > 0 or not math.isfinite(n):
        raise MvgError(f'quaternion (x,y,z,w) = {(x, y, z, w)} has no direction (norm {n})')
    x, y, z, w = x / n, y / n, z / n, w / n
    T = np.eye(4)
    T[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    T[:3, 3] = np.asarray(t_xyz, dtype=np.float64)
    return T


def quat_from_R(R: npt.ArrayLike) -> FloatArray:
    """Unit quaternion (x, y, z, w) with w >= 0 of a 3x3 rotation matrix."""
    m = np.asarray(R, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    qa = np.array(q) / np.linalg.norm(q)
    return -qa if qa[3] < 0 else qa


def _rotation_angle(R: FloatArray) -> float:
    """Rotation angle in radians of a 3x3 rotation: atan2(|vee(R - R^T)| / 2, (trace - 1) / 2).

    Equal to the KITTI devkit's arccos((trace - 1) / 2) for exact rotations, but well conditioned
    near 0 (arccos loses half the digits there, e.g. for rotations read from 7-digit text files).
    """
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return math.atan2(0.5 * float(np.linalg.norm(w)), 0.5 * (float(np.trace(R[:3, :3])) - 1.0))


def _inv(T: FloatArray) -> FloatArray:
    """Inverse of rigid 4x4 pose(s), (..., 4, 4)."""
    R = T[..., :3, :3]
    Rt = np.swapaxes(R, -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum('...ij,...j->...i', Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def associate(
    stamps_a_ns: npt.ArrayLike, stamps_b_ns: npt.ArrayLike, tolerance_ns: int
) -> tuple[IntArray, IntArray]:
    """Index pairs (ia, ib) of one-to-one nearest stamps with |a - b| <= tolerance_ns (int ns, sorted by ia).

    Candidate pairs (each a with its nearest b) are accepted closest first, each stamp used once.
    """
    a = np.asarray(stamps_a_ns, dtype=np.int64)
    b = np.asarray(stamps_b_ns, dtype=np.int64)
    if a.size == 0 or b.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    order = np.argsort(b, kind='stable')
    bs = b[order]
    pos = np.searchsorted(bs, a)
    cands: list[tuple[int, int, int]] = []
    for ia, p in enumerate(pos):
        for k in (p - 1, p):
            if 0 <= k < bs.size:
                diff = abs(int(a[ia]) - int(bs[k]))
                if diff <= tolerance_ns:
                    cands.append((diff, ia, int(order[k])))
    cands.sort()
    used_a: set[int] = set()
    used_b: set[int] = set()
    pairs = []
    for _, ia, ib in cands:
        if ia not in used_a and ib not in used_b:
            used_a.add(ia)
            used_b.add(ib)
            pairs.append((ia, ib))
    pairs.sort()
    arr = np.array(pairs, dtype=np.int64).reshape(-1, 2)
    return arr[:, 0], arr[:, 1]


def umeyama(
    src: FloatArray, dst: FloatArray, with_scale: bool = False
) -> tuple[FloatArray, FloatArray, float]:
    """(R, t, s) minimising sum |dst_i - (s R src_i + t)|^2 for (N,3) point sets (Umeyama 1991)."""
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or src.shape[0] < 3:
        raise MetricsError(
            f'alignment needs two (N,3) point sets with N >= 3, got {src.shape} and {dst.shape}'
        )
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    n = src.shape[0]
    cov = xd.T @ xs / n
    U, d, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    var_s = float((xs**2).sum() / n)
    if with_scale:
        if not var_s > 0:
            raise MetricsError('Sim(3) alignment: the estimated positions do not move (variance 0)')
        s = float(np.trace(np.diag(d) @ S) / var_s)
    else:
        s = 1.0
    t = mu_d - s * R @ mu_s
    return R, t, s


def align(
    T_ref: FloatArray, T_est: FloatArray, with_scale: bool = False
) -> tuple[FloatArray, FloatArray, float]:
    """(T_est aligned onto the T_ref positions, 4x4 alignment S = [s R | t], scale s); evo's ``align``."""
    R, t, s = umeyama(T_est[:, :3, 3], T_ref[:, :3, 3], with_scale)
    out = T_est.copy()
    out[:, :3, :3] = np.einsum('ij,njk->nik', R, T_est[:, :3, :3])
    out[:, :3, 3] = s * T_est[:, :3, 3] @ R.T + t
    S = np.eye(4)
    S[:3, :3] = s * R
    S[:3, 3] = t
    return out, S, s


@dataclasses.dataclass(frozen=True)
class ErrorStats:
    """Summary of an error vector (units of the metric)."""

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    count: int
    p90: float

    @classmethod
    def of(cls, err: npt.ArrayLike) -> ErrorStats:
        """Statistics of the 1-D error array `err` (count 0 gives NaNs)."""
        e = np.asarray(err, dtype=np.float64)
        if e.size == 0:
            nan = math.nan
            return cls(nan, nan, nan, nan, nan, nan, 0, nan)
        return cls(
            float(np.sqrt(np.mean(e**2))),
            float(e.mean()),
            float(np.median(e)),
            float(e.std()),
            float(e.min()),
            float(e.max()),
            int(e.size),
            float(np.percentile(e, 90)),
        )


def _check_pair(T_ref: FloatArray, T_est: FloatArray, need: int = 2) -> None:
    if T_ref.shape != T_est.shape or T_ref.ndim != 3 or T_ref.shape[1:] != (4, 4):
        raise MetricsError(
            f'trajectories must be two (N,4,4) arrays of equal N, got {T_ref.shape} and {T_est.shape}'
        )
    if T_ref.shape[0] < need:
        raise MetricsError(f'{T_ref.shape[0]} associated poses, need at least {need}')


def ate(
    T_ref: FloatArray, T_est: FloatArray, with_scale: bool = False, align_poses: bool = True
) -> tuple[ErrorStats, float]:
    """(position error statistics in m after SE(3)/Sim(3) Umeyama alignment, the alignment scale)."""
    _check_pair(T_ref, T_est, 3)
    est, _, s = align(T_ref, T_est, with_scale) if align_poses else (T_est, None, 1.0)
    return ErrorStats.of(np.linalg.norm(est[:, :3, 3] - T_ref[:, :3, 3], axis=1)), s


def path_length_m(T: FloatArray) -> float:
    """Length in metres of the polyline through the positions of T (N,4,4)."""
    return float(np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1).sum()) if len(T) > 1 else 0.0


def cumulative_distance_m(xyz: FloatArray) -> FloatArray:
    """Distance in metres along the polyline through positions xyz (N,3) up to each of them (N,; 0 first)."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xyz, axis=0), axis=1))])


def rpe(T_ref: FloatArray, T_est: FloatArray, delta_m: float) -> tuple[ErrorStats, ErrorStats]:
    """(translation error stats in m, rotation error stats in deg) over reference-path deltas of delta_m."""
    _check_pair(T_ref, T_est)
    if not delta_m > 0:
        raise MetricsError(f'RPE delta {delta_m} m must be > 0')
    ids = [0]
    acc = 0.0
    steps = np.linalg.norm(np.diff(T_ref[:, :3, 3], axis=0), axis=1)
    for i, step in enumerate(steps, start=1):
        acc += float(step)
        if acc >= delta_m:
            ids.append(i)
            acc = 0.0
    i_idx, j_idx = np.array(ids[:-1], dtype=int), np.array(ids[1:], dtype=int)
    Q_rel = _inv(T_ref[i_idx]) @ T_ref[j_idx]
    P_rel = _inv(T_est[i_idx]) @ T_est[j_idx]
    E = _inv(Q_rel) @ P_rel
    t_err = np.linalg.norm(E[:, :3, 3], axis=1)
    r_err = np.degrees([_rotation_angle(e) for e in E])
    return ErrorStats.of(t_err), ErrorStats.of(r_err)


def default_segment_lengths(path_m: float) -> tuple[float, ...]:
    """KITTI's 100..800 m if the path is >= 900 m; else 8 lengths k * step, step a 1-2-5 number <= path/10."""
    if path_m >= 900.0:
        return KITTI_LENGTHS_M
    if not path_m > 0:
        return ()
    raw = path_m / 10.0
    exp = 10.0 ** math.floor(math.log10(raw))
    step = max(m * exp for m in (1.0, 2.0, 5.0) if m * exp <= raw * (1 + 1e-9))
    return tuple(round(k * step, 12) for k in range(1, 9))


@dataclasses.dataclass(frozen=True)
class DriftResult:
    """KITTI-style drift: translation % and rotation deg/m, averaged over all segments of `lengths_m`."""

    translation_pct: float
    rotation_deg_per_m: float
    lengths_m: tuple[float, ...]
    segments: int
    per_length: dict[float, tuple[float, float, int]]  # L -> (t %, r deg/m, count)


def kitti_drift(
    T_ref: FloatArray, T_est: FloatArray, lengths_m: tuple[float, ...] | None = None, step_frames: int = 10
) -> DriftResult:
    """KITTI devkit drift over sub-segments (defaults: :func:`default_segment_lengths`, every 10th frame)."""
    _check_pair(T_ref, T_est)
    dist = cumulative_distance_m(T_ref[:, :3, 3])
    lengths = tuple(lengths_m) if lengths_m is not None else default_segment_lengths(float(dist[-1]))
    per: dict[float, list[tuple[float, float]]] = {L: [] for L in lengths}
    for first in range(0, len(T_ref), step_frames):
        for L in lengths:
            beyond = np.nonzero(dist > dist[first] + L)[0]
            if beyond.size == 0:
                continue
            last = int(beyond[0])
            d_gt = _inv(T_ref[first]) @ T_ref[last]
            d_est = _inv(T_est[first]) @ T_est[last]
            err = _inv(d_est) @ d_gt
            per[L].append((float(np.linalg.norm(err[:3, 3])) / L, _rotation_angle(err) / L))
    allv = [v for vs in per.values() for v in vs]
    if not allv:
        return DriftResult(math.nan, math.nan, lengths, 0, {})
    arr = np.array(allv)
    summary = {
        L: (float(np.mean([v[0] for v in vs]) * 100), float(np.degrees(np.mean([v[1] for v in vs]))), len(vs))
        for L, vs in per.items()
        if vs
    }
    t_pct, r_deg = float(arr[:, 0].mean() * 100), float(np.degrees(arr[:, 1].mean()))
    return DriftResult(t_pct, r_deg, lengths, len(allv), summary)


@dataclasses.dataclass(frozen=True)
class RelativePoseErrors:
    """Per-pair errors of relative poses against reference ones (same order as the inputs).

    ``rot_err_deg``: angle of R_ref^T R_est. ``dir_err_deg``: angle between t_est and t_ref (an
    estimate with t = 0 counts as 90 deg). ``scale_ratio``: |t_est| / |t_ref|. The last two are
    NaN where |t_ref| < the minimum translation (``static`` pairs, no direction to compare).
    """

    rot_err_deg: FloatArray
    dir_err_deg: FloatArray
    scale_ratio: FloatArray

    @property
    def static(self) -> int:
        """Pairs skipped for direction and scale (reference translation below the minimum)."""
        return int(np.isnan(self.dir_err_deg).sum())


def reference_steps(
    est_stamps_ns: npt.ArrayLike, ref_stamps_ns: npt.ArrayLike, T_ref: FloatArray, tolerance_ns: int
) -> tuple[IntArray, FloatArray]:
    """(indices ie of the estimates used, reference motions inv(Q[k-1]) @ Q[k] (len(ie),4,4)).

    k is the reference sample associated with each estimate stamp (:func:`associate`, within
    tolerance_ns), k-1 the reference sample just before it in stamp order; estimates matched to
    the first reference sample, or to none, are left out.
    """
    ref = np.asarray(ref_stamps_ns, dtype=np.int64)
    order = np.argsort(ref, kind='stable')
    ie, ig = associate(est_stamps_ns, ref[order], tolerance_ns)
    keep = ig > 0
    ie, k = ie[keep], order[ig[keep]]
    prev = order[ig[keep] - 1]
    return ie, _inv(T_ref[prev]) @ T_ref[k]


def relative_pose_errors(
    T_est_rel: FloatArray, T_ref_rel: FloatArray, min_translation_m: float = 1e-3
) -> RelativePoseErrors:
    """Rotation error, translation-direction error (deg) and scale ratio of relative poses (N,4,4)."""
    _check_pair(T_ref_rel, T_est_rel, 1)
    R_err = np.swapaxes(T_ref_rel[:, :3, :3], -1, -2) @ T_est_rel[:, :3, :3]
    rot = np.degrees([_rotation_angle(R) for R in R_err])
    t_est, t_ref = T_est_rel[:, :3, 3], T_ref_rel[:, :3, 3]
    n_est, n_ref = np.linalg.norm(t_est, axis=1), np.linalg.norm(t_ref, axis=1)
    moving = n_ref >= min_translation_m
    cross = np.linalg.norm(np.cross(t_est, t_ref), axis=1)
    dot = np.einsum('ij,ij->i', t_est, t_ref)
    direction = np.degrees(np.arctan2(cross, dot))  # well conditioned near 0; t_est = 0 gives 90
    direction[n_est == 0] = 90.0
    with np.errstate(divide='ignore', invalid='ignore'):
        ratio = n_est / n_ref
    nan = np.float64(np.nan)
    return RelativePoseErrors(
        np.asarray(rot, dtype=np.float64), np.where(moving, direction, nan), np.where(moving, ratio, nan)
    )


def displacement_errors(T_ref: FloatArray, T_est: FloatArray) -> FloatArray:
    """Per pose, |displacement of the estimate - displacement of the reference| from the first pose (m).

    The estimate is moved rigidly by ``T_ref[0] @ inv(T_est[0])`` (its first pose onto the
    reference's first pose, nothing fitted), so its displacement ``p_est_k - p_est_0`` is
    rotated by ``R_ref_0 R_est_0^T`` before the reference's ``p_ref_k - p_ref_0`` is subtracted.
    Element 0 is 0. A heading error of the first pose therefore shows, growing with the distance.
    """
    _check_pair(T_ref, T_est, 1)
    R0 = T_ref[0, :3, :3] @ T_est[0, :3, :3].T
    d_est = (T_est[:, :3, 3] - T_est[0, :3, 3]) @ R0.T
    d_ref = T_ref[:, :3, 3] - T_ref[0, :3, 3]
    return np.asarray(np.linalg.norm(d_est - d_ref, axis=1), dtype=np.float64)


# ------------------------------------------------------------------------------------------ files


def read_trajectory(path: Path) -> tuple[IntArray | None, FloatArray]:
    """A TUM (``t x y z qx qy qz qw``, t in s) or KITTI (12 numbers) file: (stamps ns or None, T)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f'{path}: trajectory file missing')
    rows = []
    stamp_text = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith('#'):
            continue
        words = s.replace(',', ' ').split()
        try:
            rows.append([float(v) for v in words])
        except ValueError as exc:
            raise DatasetError(f'{path}:{lineno}: non-numeric value: {exc}') from exc
        if len(rows[-1]) not in (8, 12) or len(rows[-1]) != len(rows[0]):
            raise DatasetError(f'{path}:{lineno}: {len(rows[-1])} columns; TUM has 8, KITTI 12 on every line')
        stamp_text.append(words[0])
    if not rows:
        raise DatasetError(f'{path}: no poses')
    arr = np.array(rows)
    if not np.all(np.isfinite(arr)):
        raise DatasetError(f'{path}: non-finite value in line {int(np.argmax(~np.isfinite(arr).all(1))) + 1}')
    if arr.shape[1] == 12:
        T = np.tile(np.eye(4), (len(arr), 1, 1))
        T[:, :3, :] = arr.reshape(-1, 3, 4)
        return None, T
    # exact decimal seconds -> int ns (float64 seconds lose ~100 ns at epoch-sized stamps)
    ns = [int((Decimal(t) * 1_000_000_000).to_integral_value()) for t in stamp_text]
    stamps = np.array(ns, dtype=np.int64)
    T = np.stack([T_from_quat(r[1:4], r[4:8]) for r in arr])
    return stamps, T


def write_tum(path: Path, stamps_ns: npt.ArrayLike, T: FloatArray) -> None:
    """TUM text: ``t[s] x y z qx qy qz qw`` per line (stamp to ns precision)."""
    lines = []
    for s, pose in zip(np.asarray(stamps_ns, dtype=np.int64), T, strict=True):
        q = quat_from_R(pose[:3, :3])
        sec, nsec = divmod(int(s), 1_000_000_000)
        lines.append(f'{sec}.{nsec:09d} ' + ' '.join(f'{v:.9f}' for v in (*pose[:3, 3], *q)))
    Path(path).write_text('\n'.join(lines) + '\n')


def write_kitti(path: Path, T: FloatArray) -> None:
    """KITTI text: the first 3 rows of each pose, row-major, 12 numbers per line."""
    lines = (' '.join(f'{v:.9e}' for v in pose[:3, :].reshape(-1)) for pose in T)
    Path(path).write_text('\n'.join(lines) + '\n')
