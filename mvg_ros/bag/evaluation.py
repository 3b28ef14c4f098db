"""Trajectory, disparity and timing metrics of a result bag: the library of `mvg-ros eval`.

:func:`evaluate` takes :class:`EvalOptions` (typed; :mod:`mvg_ros.bag.eval_cli` builds them from the
command line, :mod:`mvg_ros.bag.batch` directly). The options below are those fields by their
command-line names.


Trajectory: the estimate topic (``--topic``; default: the only nav_msgs/Odometry, nav_msgs/Path
or geometry_msgs/PoseStamped topic outside ``/ground_truth/``) against ``--gt-topic``
(``/ground_truth/odom``) of the result bag, of ``--gt BAG``, or a TUM / KITTI file (``--gt FILE``;
a KITTI file has no stamps and pairs by index). Header stamps are associated one-to-one in
integer ns within ``--tolerance-ms`` (10 ms). Metrics: see :mod:`mvg_ros.core.metrics`; the
``displacement`` line (largest and RMS displacement error over the matched poses, and the
ground truth's largest displacement from its start) fits nothing, ``--sim3`` included.
Disparity: ``--disparity-topic`` (``/stereo/disparity``) against ``/ground_truth/disparity``
matched by header stamp, on the mask ``--mask`` (``nonocc`` when ``/ground_truth/mask/nonocc``
exists, else ``gt-valid`` = pixels with finite ground truth); missing estimates count as bad.
Relative poses: a geometry_msgs/PoseWithCovarianceStamped topic (``--essential-topic``; default:
the one named ``*essential_pose*``) holding T_prev_curr of the left optical frame, against the
ground-truth motion between the matched sample and the one before it (the ground truth must be
the left optical frame pose at every camera frame, as in mvg_ros bags).
Auto-detected metrics without ground truth are skipped with a note; asked ones (--topic,
--disparity-topic, --essential-topic) are an error. Timing: per topic of the result bag, count,
rate (over header stamps) and latency = log time - header stamp, as :mod:`mvg_ros.bag.topic_stats`
defines them; numeric ``/diagnostics`` key/values (last, mean, max) per status name.
"""

from __future__ import annotations

import math
import sys
from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from mvg_ros.bag.io import BagMessage, bag_topics, deserialize, read_messages
from mvg_ros.core import metrics as M
from mvg_ros.core.camera import R_BODY_OPTICAL
from mvg_ros.core.disparity_metrics import bad_pixel_pct, score_disparity
from mvg_ros.errors import BagError, MvgError
from mvg_ros.ros.convert import image_to_array, msg_to_disparity, stamp_to_ns, trajectory_poses
from mvg_ros.topics import (
    DISPARITY,
    GT_DISPARITY,
    GT_MASK_PREFIX,
    GT_ODOM,
    LEFT_CAMERA_INFO,
    LEFT_IMAGE_RAW,
    LEFT_IMAGE_RECT,
)

__all__ = [
    'EvalOptions',
    'evaluate',
    'trajectory_report',
    'ground_truth_label',
    'parse_segments',
    'read_trajectory_topic',
    'find_trajectory_topic',
    'evaluate_trajectory',
    'evaluate_relative_poses',
    'evaluate_disparity',
    'evaluate_timing',
    'optimized_twin',
    'TRAJECTORY_TYPES',
    'BODY_FRAMES',
    'T_BASE_OPTICAL',
]

TRAJECTORY_TYPES = ('nav_msgs/msg/Odometry', 'nav_msgs/msg/Path', 'geometry_msgs/msg/PoseStamped')
ODOMETRY_TYPE = TRAJECTORY_TYPES[0]
RELATIVE_POSE_TYPE = 'geometry_msgs/msg/PoseWithCovarianceStamped'
ESSENTIAL_NAME = 'essential_pose'  # auto-detected relative-pose topics contain this
MIN_STEP_M = 1e-3  # ground-truth steps shorter than this have no direction to compare
#: a ground-truth path shorter than this (m) gets a note that its drift % says little
SHORT_PATH_M = 0.5
BODY_FRAMES = ('base_link', 'base_footprint')  # REP-105 body frames (x forward, y left, z up)
T_BASE_OPTICAL = np.eye(4)  # optical axes in the body frame, no offset (the odometry node's default)
T_BASE_OPTICAL[:3, :3] = R_BODY_OPTICAL
BAG_SUFFIXES = ('.mcap', '.db3', '.bag')


@dataclass(frozen=True)
class EvalOptions:
    """What to evaluate against what; the fields of `mvg-ros eval`'s options (see the module text).

    ``gt``: ground-truth bag or TUM/KITTI file (None: the result bag itself); ``segments``: drift
    segment lengths in m (None: chosen from the ground-truth path length); ``tolerance_ms``: the
    largest stamp difference of an association; ``progress``: a progress bar on stderr.
    """

    gt: Path | None = None
    topic: str | None = None
    gt_topic: str = GT_ODOM
    disparity_topic: str | None = None
    essential_topic: str | None = None
    mask: str | None = None
    tolerance_ms: float = 10.0
    sim3: bool = False
    rpe_delta: float | None = None
    segments: tuple[float, ...] | None = None
    progress: bool = False

    @property
    def tolerance_ns(self) -> int:
        """``tolerance_ms`` in integer ns; MvgError unless >= 0."""
        tol_ns = round(self.tolerance_ms * 1e6) if math.isfinite(self.tolerance_ms) else -1
        if not tol_ns >= 0:
            raise MvgError(f'--tolerance-ms {self.tolerance_ms} must be >= 0')
        return tol_ns


# ------------------------------------------------------------------------------------------ reading


def _estimate_topics(topics: dict[str, tuple[str, int]]) -> list[str]:
    """Trajectory topics (Odometry / Path / PoseStamped) outside /ground_truth/: estimate candidates."""
    return [
        t for t, (ty, _) in topics.items() if ty in TRAJECTORY_TYPES and not t.startswith('/ground_truth/')
    ]


def find_trajectory_topic(bag: Path, topic: str | None) -> tuple[str, str]:
    """(topic, msgtype) of the estimate in `bag`; BagError naming what is there when none or several fit."""
    topics = bag_topics(bag)
    if topic is not None:
        if topic not in topics:
            raise BagError(f'{bag}: topic {topic} absent; bag has {", ".join(sorted(topics)) or "no topics"}')
        if topics[topic][0] not in TRAJECTORY_TYPES:
            raise BagError(
                f'{bag}: topic {topic} is {topics[topic][0]}, expected one of {", ".join(TRAJECTORY_TYPES)}'
            )
        return topic, topics[topic][0]
    cands = _estimate_topics(topics)
    if len(cands) > 1:  # an odometry node's run: its odom (path, odom_optimized... are its companions)
        odoms = [t for t in cands if topics[t][0] == ODOMETRY_TYPE and t.rsplit('/', 1)[-1] == 'odom']
        cands = odoms if len(odoms) == 1 else cands
    if len(cands) != 1:
        what = f'several ({", ".join(sorted(cands))}): give --topic' if cands else 'none'
        raise BagError(f'{bag}: trajectory topic (Odometry/Path/PoseStamped outside /ground_truth/): {what}')
    return cands[0], topics[cands[0]][0]


def optimized_twin(topics: dict[str, tuple[str, int]], topic: str) -> str | None:
    """``TOPIC_optimized`` (the backend's trajectory beside the odometry's) if the bag has it, else None."""
    twin = f'{topic}_optimized'
    return twin if topics.get(twin, ('',))[0] in TRAJECTORY_TYPES else None


def read_trajectory_topic(
    bag: Path, topic: str, msgtype: str | None = None, types: tuple[str, ...] = TRAJECTORY_TYPES
) -> tuple[np.ndarray, np.ndarray, str, str]:
    """(stamps_ns (N,), T (N,4,4), frame_id, child_frame_id) of an Odometry / PoseStamped / Path topic.

    A Path topic gives the poses of its last message; ``types`` may also allow
    PoseWithCovarianceStamped. BagError if the topic is absent, empty or of another type.
    """
    if msgtype is None and types == TRAJECTORY_TYPES:
        msgtype = find_trajectory_topic(bag, topic)[1]
    stamps: list[int] = []
    poses: list[np.ndarray] = []
    frame = child = ''
    for m in read_messages(bag, [topic]):
        if m.msgtype not in types:
            raise BagError(f'{bag}: topic {topic} is {m.msgtype}, expected one of {", ".join(types)}')
        msg = deserialize(m.data, m.msgtype)
        try:
            got = trajectory_poses(msg, m.msgtype)
        except MvgError as exc:  # NaN position, zero quaternion
            raise BagError(f'{bag}: {topic} message logged at {m.stamp_ns} ns: {exc}') from exc
        if m.msgtype == 'nav_msgs/msg/Path':  # a Path's trajectory is its last message
            stamps, poses = [], []
        stamps += [stamp_ns for stamp_ns, _ in got]
        poses += [T for _, T in got]
        frame = msg.header.frame_id
        child = getattr(msg, 'child_frame_id', child)
    if not poses:
        raise BagError(f'{bag}: topic {topic} has no poses')
    order = np.argsort(np.array(stamps, dtype=np.int64), kind='stable')
    return np.array(stamps, dtype=np.int64)[order], np.stack(poses)[order], frame, child


def _is_bag(path: Path) -> bool:
    return path.is_dir() or path.suffix in BAG_SUFFIXES


# ----------------------------------------------------------------------------------------- trajectory


def parse_segments(text: str | None) -> tuple[float, ...] | None:
    """``'10,20'`` -> ``(10.0, 20.0)``: drift segment lengths in m (None -> None); MvgError if bad."""
    if text is None:
        return None
    try:
        vals = tuple(float(v) for v in text.split(',') if v.strip())
    except ValueError as exc:
        raise MvgError(f'--segments {text!r}: not comma-separated numbers') from exc
    if not vals or any(not v > 0 for v in vals):
        raise MvgError(f'--segments {text!r}: lengths must be > 0 m')
    return vals


def evaluate_trajectory(
    est: tuple[np.ndarray, np.ndarray],
    gt: tuple[np.ndarray | None, np.ndarray],
    tolerance_ns: int,
    with_scale: bool = False,
    rpe_delta_m: float | None = None,
    lengths_m: tuple[float, ...] | None = None,
) -> dict[str, Any]:
    """Metrics dict of an estimate (stamps, T) against ground truth (stamps or None = by index, T)."""
    est_stamps, T_est = est
    gt_stamps, T_gt = gt
    if gt_stamps is None:
        if len(T_gt) != len(T_est):
            raise MvgError(
                f'ground truth without stamps (KITTI file) has {len(T_gt)} poses, estimate {len(T_est)}: '
                'pairing by index needs equal counts'
            )
        ie = ig = np.arange(len(T_est))
    else:
        ie, ig = M.associate(est_stamps, gt_stamps, tolerance_ns)
    if len(ie) < 3:
        raise MvgError(
            f'only {len(ie)} estimated poses have a ground-truth stamp within {tolerance_ns / 1e6:g} ms '
            f'(estimate {len(T_est)} poses, ground truth {len(T_gt)}); need >= 3'
        )
    ref, cur = T_gt[ig], T_est[ie]
    ate, scale = M.ate(ref, cur, with_scale=with_scale)
    cur_scaled = cur.copy()
    if with_scale:
        cur_scaled[:, :3, 3] *= scale
    path_m = M.path_length_m(ref)
    lengths = lengths_m if lengths_m is not None else M.default_segment_lengths(path_m)
    out: dict[str, Any] = {
        'poses_estimate': int(len(T_est)),
        'poses_ground_truth': int(len(T_gt)),
        'poses_matched': int(len(ie)),
        'tolerance_ms': tolerance_ns / 1e6,
        'alignment': 'Sim(3)' if with_scale else 'SE(3)',
        'scale': scale,
        'gt_path_m': path_m,
        'ate_rmse_m': ate.rmse,
        'ate_mean_m': ate.mean,
        'ate_median_m': ate.median,
        'ate_max_m': ate.max,
    }
    disp = M.displacement_errors(ref, cur)  # no fit, no scale: the raw estimate from its first pose
    out.update(
        {
            'displacement_err_max_m': float(disp.max()),
            'displacement_err_rms_m': float(np.sqrt(np.mean(disp**2))),
            'displacement_gt_max_m': float(np.linalg.norm(ref[:, :3, 3] - ref[0, :3, 3], axis=1).max()),
        }
    )
    delta = rpe_delta_m if rpe_delta_m is not None else (lengths[0] if lengths else None)
    if delta is not None and path_m > 0:
        rt, rr = M.rpe(ref, cur_scaled, delta)
        out.update(
            {
                'rpe_delta_m': delta,
                'rpe_pairs': rt.count,
                'rpe_trans_rmse_m': rt.rmse,
                'rpe_rot_rmse_deg': rr.rmse,
                'rpe_trans_pct': rt.rmse / delta * 100.0,
                'rpe_rot_deg_per_m': rr.rmse / delta,
            }
        )
    if lengths:
        d = M.kitti_drift(ref, cur_scaled, lengths)
        out.update(
            {
                'drift_lengths_m': list(d.lengths_m),
                'drift_segments': d.segments,
                'drift_trans_pct': d.translation_pct,
                'drift_rot_deg_per_m': d.rotation_deg_per_m,
            }
        )
        for L in d.lengths_m:  # per length: drift_trans_pct_10m, drift_rot_deg_per_m_10m, drift_segments_10m
            t_pct, r_deg, n = d.per_length.get(L, (math.nan, math.nan, 0))
            out.update({f'{k}_{L:g}m': v for k, v in zip(_PER_LENGTH, (t_pct, r_deg, n), strict=True)})
    return out


_PER_LENGTH = ('drift_trans_pct', 'drift_rot_deg_per_m', 'drift_segments')
DISPLACEMENT_KEYS = ('displacement_err_max_m', 'displacement_err_rms_m', 'displacement_gt_max_m')


def per_length_keys(t: dict[str, Any]) -> list[str]:
    return [f'{k}_{L:g}m' for L in t.get('drift_lengths_m', []) for k in _PER_LENGTH]


# ------------------------------------------------------------------------------------ relative poses


def find_essential_topic(bag: Path, topics: dict[str, tuple[str, int]], topic: str | None) -> str | None:
    """The relative-pose topic: ``topic`` (checked), else the one named ``*essential_pose*``.

    None if no PoseWithCovarianceStamped topic has that name; BagError if several have.
    """
    if topic is not None:
        if topic not in topics:
            raise BagError(f'{bag}: topic {topic} absent; bag has {", ".join(sorted(topics))}')
        if topics[topic][0] != RELATIVE_POSE_TYPE:
            raise BagError(f'{bag}: topic {topic} is {topics[topic][0]}, expected {RELATIVE_POSE_TYPE}')
        return topic
    cands = sorted(t for t, (ty, _) in topics.items() if ty == RELATIVE_POSE_TYPE and ESSENTIAL_NAME in t)
    if len(cands) > 1:
        raise BagError(f'{bag}: several {ESSENTIAL_NAME} topics ({", ".join(cands)}): give --essential-topic')
    return cands[0] if cands else None


def evaluate_relative_poses(
    est: tuple[np.ndarray, np.ndarray],
    gt: tuple[np.ndarray, np.ndarray],
    tolerance_ns: int,
    min_step_m: float = MIN_STEP_M,
) -> dict[str, Any]:
    """Relative poses T_prev_curr (stamps, T) against the ground-truth steps inv(Q[k-1]) @ Q[k].

    Rotation and direction errors in deg, scale ratio |t_est| / |t_gt|; see
    :func:`mvg_ros.core.metrics.relative_pose_errors`.
    """
    est_stamps, T_est = est
    ie, T_gt_rel = M.reference_steps(est_stamps, gt[0], gt[1], tolerance_ns)
    if len(ie) == 0:
        raise MvgError(
            f'no relative pose has a ground-truth stamp (after the first) within {tolerance_ns / 1e6:g} ms '
            f'({len(T_est)} relative poses, {len(gt[1])} ground-truth poses)'
        )
    e = M.relative_pose_errors(T_est[ie], T_gt_rel, min_step_m)
    rot, dirs = M.ErrorStats.of(e.rot_err_deg), M.ErrorStats.of(e.dir_err_deg[np.isfinite(e.dir_err_deg)])
    ratio = e.scale_ratio[np.isfinite(e.scale_ratio)]
    return {
        'essential_messages': int(len(T_est)),
        'essential_count': int(len(ie)),
        'essential_static_pairs': e.static,
        'essential_min_step_m': min_step_m,
        'essential_rot_err_deg_median': rot.median,
        'essential_rot_err_deg_mean': rot.mean,
        'essential_rot_err_deg_p90': rot.p90,
        'essential_dir_err_deg_median': dirs.median,
        'essential_dir_err_deg_mean': dirs.mean,
        'essential_dir_err_deg_p90': dirs.p90,
        'essential_scale_ratio_median': float(np.median(ratio)) if ratio.size else math.nan,
        'per_frame': [
            {'stamp_ns': int(est_stamps[i]), 'rot_err_deg': r, 'dir_err_deg': d, 'scale_ratio': q}
            for i, r, d, q in zip(ie, e.rot_err_deg, e.dir_err_deg, e.scale_ratio, strict=True)
        ],
    }


ESSENTIAL_KEYS = (
    'essential_count',
    'essential_messages',
    'essential_static_pairs',
    'essential_rot_err_deg_median',
    'essential_rot_err_deg_mean',
    'essential_rot_err_deg_p90',
    'essential_dir_err_deg_median',
    'essential_dir_err_deg_mean',
    'essential_dir_err_deg_p90',
    'essential_scale_ratio_median',
)


# ----------------------------------------------------------------------------------------- disparity


def _read_disparity_inputs(
    sources: list[tuple[Path, str, bool]],
) -> list[dict[int, np.ndarray]]:
    """Per (bag, topic, is_mask): header stamp_ns -> disparity_px (NaN invalid) or mask (bool).

    Topics of the same bag are read in one pass (an MCAP bag is decompressed once, not per topic).
    """
    out: list[dict[int, np.ndarray]] = [{} for _ in sources]
    for bag in dict.fromkeys(b for b, _, _ in sources):
        mine = [(i, t, is_mask) for i, (b, t, is_mask) in enumerate(sources) if b == bag]
        for m in read_messages(bag, list(dict.fromkeys(t for _, t, _ in mine))):
            for i, topic, is_mask in mine:
                if m.topic != topic:
                    continue
                msg = deserialize(m.data, m.msgtype)
                if is_mask:
                    out[i][stamp_to_ns(msg.header.stamp)] = image_to_array(msg, topic) > 0
                else:
                    d, meta = msg_to_disparity(msg, topic)
                    out[i][meta.stamp_ns] = d
    return out


def evaluate_disparity(
    result: Path, est_topic: str, gt_bag: Path, mask_name: str | None, tolerance_ns: int
) -> dict[str, Any]:
    """Per-frame-mean bad-1/2/3 %, EPE px and density % of `est_topic` against GT disparity in `gt_bag`."""
    gt_topics = bag_topics(gt_bag)
    if GT_DISPARITY not in gt_topics:
        raise BagError(
            f'{gt_bag}: topic {GT_DISPARITY} absent (needed to score {est_topic}); '
            f'bag has {", ".join(sorted(gt_topics))}'
        )
    if mask_name is None:
        mask_name = 'nonocc' if GT_MASK_PREFIX + 'nonocc' in gt_topics else 'gt-valid'
    if mask_name != 'gt-valid' and GT_MASK_PREFIX + mask_name not in gt_topics:
        raise BagError(
            f'{gt_bag}: --mask {mask_name} needs topic {GT_MASK_PREFIX + mask_name}, which is absent'
        )
    sources = [(result, est_topic, False), (gt_bag, GT_DISPARITY, False)]
    if mask_name != 'gt-valid':
        sources.append((gt_bag, GT_MASK_PREFIX + mask_name, True))
    est, gt, *rest = _read_disparity_inputs(sources)
    masks = rest[0] if rest else {}
    e_st = np.array(sorted(est), dtype=np.int64)
    g_st = np.array(sorted(gt), dtype=np.int64)
    ie, ig = M.associate(e_st, g_st, tolerance_ns)
    if len(ie) == 0:
        raise MvgError(
            f'no {est_topic} message has a {GT_DISPARITY} stamp within {tolerance_ns / 1e6:g} ms '
            f'({len(est)} estimates, {len(gt)} ground truths)'
        )
    rows = []
    for a, b in zip(ie, ig, strict=True):
        d, g = est[int(e_st[a])], gt[int(g_st[b])]
        if d.shape != g.shape:
            raise MvgError(
                f'{est_topic} at {e_st[a]} ns is {d.shape[1]}x{d.shape[0]}, ground truth is '
                f'{g.shape[1]}x{g.shape[0]}'
            )
        mask = masks.get(int(g_st[b])) if mask_name != 'gt-valid' else None
        if mask_name != 'gt-valid' and mask is None:
            raise MvgError(f'{gt_bag}: no {GT_MASK_PREFIX + mask_name} at stamp {g_st[b]} ns')
        s = score_disparity(d, g, mask)
        rows.append(
            (s.bad1_pct, s.bad2_pct, bad_pixel_pct(d, g, 3.0, mask), s.epe_px, s.density_pct, s.n_pixels)
        )
    arr = np.array(rows, dtype=np.float64)
    mean = np.nanmean(arr, axis=0) if np.isfinite(arr).any() else arr[0]
    return {
        'disparity_topic': est_topic,
        'frames': len(rows),
        'mask': mask_name,
        'mask_definition': 'pixels with finite ground truth'
        if mask_name == 'gt-valid'
        else f'{GT_MASK_PREFIX + mask_name} nonzero and finite ground truth',
        'bad1_pct': float(mean[0]),
        'bad2_pct': float(mean[1]),
        'bad3_pct': float(mean[2]),
        'epe_px': float(mean[3]),
        'density_pct': float(mean[4]),
        'pixels_per_frame': float(mean[5]),
        'averaging': 'mean over frames; pixels without estimate count as bad, are excluded from EPE',
        'per_frame': [
            {
                'stamp_ns': int(e_st[a]),
                'bad1_pct': r[0],
                'bad2_pct': r[1],
                'bad3_pct': r[2],
                'epe_px': r[3],
                'density_pct': r[4],
                'pixels': int(r[5]),
            }
            for a, r in zip(ie, rows, strict=True)
        ],
    }


# -------------------------------------------------------------------------------------------- timing


def evaluate_timing(result: Path, input_bag: Path | None, progress: bool = False) -> dict[str, Any]:
    """Per-topic count / rate / latency (see mvg_ros.bag.topic_stats) and /diagnostics numeric statistics."""
    from mvg_ros.bag.topic_stats import TopicStats, add_message
    from mvg_ros.ros.diagnostics import status_values

    diag: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    total = sum(count for _, count in bag_topics(result).values())
    msgs: Iterable[BagMessage] = tqdm(
        read_messages(result),
        total=total,
        unit='msg',
        desc='eval timing',
        file=sys.stderr,
        disable=not progress,
    )
    stats: dict[str, TopicStats] = {}
    for m in msgs:
        add_message(stats, m.topic, m.msgtype, m.stamp_ns, m.data)
        if m.msgtype == 'diagnostic_msgs/msg/DiagnosticArray':
            for status in deserialize(m.data, m.msgtype).status:
                for key, value in status_values(status)[0].items():  # text values are not summarised
                    diag[status.name][key].append(value)
    wanted = ('count', 'rate_hz', 'latency_mean_ms', 'latency_p95_ms', 'latency_max_ms')
    topics = {t: {k: v for k, v in st.as_dict().items() if k in wanted} for t, st in sorted(stats.items())}
    out: dict[str, Any] = {'topics': topics}
    if diag:
        out['diagnostics'] = {
            name: {
                k: {
                    'last': v[-1],
                    'mean': float(np.mean(v)),
                    'median': float(np.median(v)),
                    'max': float(np.max(v)),
                    'count': len(v),
                }
                for k, v in kvs.items()
            }
            for name, kvs in sorted(diag.items())
        }
    if input_bag is not None and input_bag != result:
        inp = bag_topics(input_bag)
        frames_in = next(
            (inp[t][1] for t in (LEFT_CAMERA_INFO, LEFT_IMAGE_RECT, LEFT_IMAGE_RAW) if t in inp),
            None,
        )
        out['input_frames'] = frames_in
    return out


class _GroundTruth:
    """The ground-truth trajectory named by the arguments, read once for every metric that needs it."""

    def __init__(self, options: EvalOptions, gt_path: Path, gt_is_bag: bool) -> None:
        self.path, self.is_bag, self.topic = gt_path, gt_is_bag, options.gt_topic
        self.label = options.gt_topic if gt_is_bag else str(gt_path)
        self._poses: tuple[np.ndarray | None, np.ndarray] | None = None
        self.child = ''

    def absent(self) -> str | None:
        """Why there is no ground-truth trajectory, or None."""
        if not self.is_bag:
            return None
        gt_topics = bag_topics(self.path)
        if self.topic in gt_topics:
            return None
        return (
            f'{self.path}: ground-truth topic {self.topic} absent (give --gt BAG_OR_FILE or '
            f'--gt-topic); bag has {", ".join(sorted(gt_topics))}'
        )

    def poses(self) -> tuple[np.ndarray | None, np.ndarray]:
        """(stamps_ns or None for a KITTI file, T (N,4,4))."""
        if self._poses is None:
            if self.is_bag:
                gst, gT, _, self.child = read_trajectory_topic(self.path, self.topic)
                self._poses = (gst, gT)
            else:
                self._poses = M.read_trajectory(self.path)
        return self._poses


def _trajectory_report(
    options: EvalOptions, bag: Path, topic: str, msgtype: str, gt: _GroundTruth, tol_ns: int
) -> dict[str, Any]:
    """Trajectory metrics of `topic` in `bag` against the ground truth named by the arguments."""
    st, T, frame, child = read_trajectory_topic(bag, topic, msgtype)
    gt_poses = gt.poses()  # reads gt.child
    note = ''
    if gt.child and child and gt.child != child:
        if child in BODY_FRAMES and 'optical' in gt.child:
            T = T @ T_BASE_OPTICAL
            note = (
                f'estimate child {child!r} (REP-103 body axes) taken as the camera optical frame at its '
                f"origin (T_odom_{child} @ T_{child}_optical, rotation only: the odometry node's default "
                f'extrinsic) to compare with ground truth {gt.child!r}'
            )
        else:
            note = (
                f'child frames differ: estimate {child!r}, ground truth {gt.child!r}; '
                'RPE/drift compare them as if equal'
            )
    o = options
    traj = evaluate_trajectory((st, T), gt_poses, tol_ns, o.sim3, o.rpe_delta, o.segments)
    traj.update({'topic': topic, 'frame_id': frame, 'child_frame_id': child})
    if empty := [L for L in traj.get('drift_lengths_m', []) if traj.get(f'drift_segments_{L:g}m') == 0]:
        short = (
            f'no drift segment of {", ".join(f"{L:g}" for L in empty)} m: the ground-truth path is '
            f'{traj["gt_path_m"]:.3g} m long, so those drift values are NaN (give --segments shorter than it)'
        )
        note = f'{note}; {short}' if note else short
    if 0 < traj.get('gt_path_m', 0.0) < SHORT_PATH_M and traj.get('drift_lengths_m'):
        short = (
            f'the ground-truth path is {traj["gt_path_m"] * 100:.3g} cm long: drift % over segments this '
            f'short divides mm-level errors by cm, so it says little (judge ATE and displacement here)'
        )
        note = f'{note}; {short}' if note else short
    if note:
        traj['note'] = note
    return traj


def _essential_report(bag: Path, topic: str, gt: _GroundTruth, tol_ns: int) -> dict[str, Any]:
    """Relative-pose errors of `topic` in `bag` against the ground-truth steps."""
    st, T, frame, _ = read_trajectory_topic(bag, topic, types=(RELATIVE_POSE_TYPE,))
    gst, gT = gt.poses()
    assert gst is not None  # a file without stamps is refused before
    out = {'topic': topic, 'frame_id': frame, **evaluate_relative_poses((st, T), (gst, gT), tol_ns)}
    if gt.child and frame and gt.child != frame:
        out['note'] = (
            f'frames differ: relative poses in {frame!r}, ground truth of {gt.child!r}; '
            'compared as if they were the same camera frame'
        )
    return out


def _ground_truth(bag: Path, options: EvalOptions) -> _GroundTruth:
    gt_path = options.gt if options.gt is not None else bag
    if options.gt is not None and not options.gt.exists():
        raise MvgError(f'--gt {options.gt}: no such bag or file')
    return _GroundTruth(options, gt_path, _is_bag(gt_path))


def ground_truth_label(bag: Path, options: EvalOptions) -> str:
    """How the reports name the ground truth: its topic in a bag, or the pose file."""
    gt_path = options.gt if options.gt is not None else bag
    return options.gt_topic if _is_bag(gt_path) else str(gt_path)


def evaluate(bag: Path, options: EvalOptions | None = None, timing: bool = True) -> dict[str, Any]:
    """The report `mvg-ros eval` prints with ``--json``, as a dict (for tools such as `mvg-ros batch`).

    Sections ``trajectory``, ``essential``, ``disparity`` (each only when evaluated), ``skipped``
    (notes) and, with ``timing``, ``timing``.
    """
    return _evaluate(Path(bag), options or EvalOptions(), timing)


def trajectory_report(bag: Path, topic: str | None, options: EvalOptions | None = None) -> dict[str, Any]:
    """The ``trajectory`` section `mvg-ros eval --topic TOPIC` would report for ``bag``.

    BagError if the ground truth named by ``options`` (``gt``, ``gt_topic``) is absent.
    """
    bag, options = Path(bag), options or EvalOptions()
    gt = _ground_truth(bag, options)
    why = gt.absent()
    if why is not None:
        raise BagError(why)
    topic, msgtype = find_trajectory_topic(bag, topic)
    return _trajectory_report(options, bag, topic, msgtype, gt, options.tolerance_ns)


def _evaluate(bag: Path, options: EvalOptions, timing: bool) -> dict[str, Any]:
    topics = bag_topics(bag)
    gt = _ground_truth(bag, options)
    gt_path, gt_is_bag = gt.path, gt.is_bag
    tol_ns = options.tolerance_ns
    report: dict[str, Any] = {'bag': str(bag), 'ground_truth': str(gt_path)}
    est_cands = _estimate_topics(topics)
    disp_topic = options.disparity_topic or DISPARITY
    if options.disparity_topic is not None and disp_topic not in topics:
        raise BagError(f'{bag}: topic {disp_topic} absent; bag has {", ".join(sorted(topics))}')
    ess_topic = find_essential_topic(bag, topics, options.essential_topic)
    want_traj = options.topic is not None or bool(est_cands)
    want_disp = disp_topic in topics
    if not want_traj and not want_disp and ess_topic is None:
        raise BagError(
            f'{bag}: nothing to evaluate: no trajectory topic (Odometry/Path/PoseStamped outside '
            f'/ground_truth/), no *{ESSENTIAL_NAME}* topic and no {disp_topic}; '
            f'bag has {", ".join(sorted(topics))}'
        )
    # A metric asked for by --topic / --disparity-topic / --essential-topic without ground truth
    # is an error; an auto-detected one is skipped with a note (timing is still reported).
    explicit = options.gt is not None
    skipped: list[str] = []
    if want_traj:
        topic, msgtype = find_trajectory_topic(bag, options.topic)
        why = gt.absent()
        if why is not None:
            if options.topic is not None:
                raise BagError(why)
            skipped.append(f'trajectory {topic} skipped: {why}')
        else:
            report['trajectory'] = _trajectory_report(options, bag, topic, msgtype, gt, tol_ns)
            twin = optimized_twin(topics, topic) if options.topic is None else None
            if twin is not None:
                report['trajectory_optimized'] = _trajectory_report(
                    options, bag, twin, topics[twin][0], gt, tol_ns
                )
    if ess_topic is not None:
        why = gt.absent()
        if why is None and gt.poses()[0] is None:
            why = f'{gt_path}: a KITTI pose file has no stamps to match relative poses to (give a bag or TUM)'
        if why is not None:
            if options.essential_topic is not None:
                raise BagError(why)
            skipped.append(f'essential {ess_topic} skipped: {why}')
        else:
            report['essential'] = _essential_report(bag, ess_topic, gt, tol_ns)
    if want_disp:
        gt_disp_bag = bag if GT_DISPARITY in topics else gt_path
        if not (_is_bag(gt_disp_bag) and GT_DISPARITY in bag_topics(gt_disp_bag)):
            why = f'topic {GT_DISPARITY} absent in {bag}' + (f' and in {gt_path}' if explicit else '')
            if options.disparity_topic is not None:
                raise BagError(f'{why} (needed to score {disp_topic})')
            skipped.append(f'disparity {disp_topic} skipped: {why}')
        else:
            report['disparity'] = evaluate_disparity(bag, disp_topic, gt_disp_bag, options.mask, tol_ns)
    report['skipped'] = skipped
    if timing:
        report['timing'] = evaluate_timing(bag, gt_path if gt_is_bag else None, progress=options.progress)
    return report
