"""`mvg-ros inspect`: a headless report of a bag (or of live topics) as index.html + PNGs + PLY.

Two passes over the bag: the first reads every stamp (header stamps are read from the CDR bytes
of large messages without deserialising them) and the small messages (odometry, paths,
diagnostics, camera_info); the second deserialises only the frames the report draws (disparity
strip, ``features/image`` strip). The report
is built in a hidden sibling directory and renamed into place when complete, so a failure never
leaves a half-written report behind.
"""

from __future__ import annotations

import argparse
import html
import os
import re
import shutil
import sys
import tempfile
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from tqdm import tqdm

from mvg_ros.errors import BagError, MvgError, ParameterError
from mvg_ros.report import plots
from mvg_ros.report.content import TRACKING_STATES, CloudFrame, DiagSeries, FeatureFrame, Report
from mvg_ros.report.ply import write_ply

if TYPE_CHECKING:
    from mvg_ros.bag.topic_stats import TopicStats

__all__ = ['add_arguments', 'run', 'build_report', 'record_live', 'Report']

#: --live --topics: longest wait for the named topics' publishers before the duration starts [s]
LIVE_DISCOVERY_S = 5.0
IMAGE = 'sensor_msgs/msg/Image'
CAMERA_INFO = 'sensor_msgs/msg/CameraInfo'
DISPARITY = 'stereo_msgs/msg/DisparityImage'
CLOUD = 'sensor_msgs/msg/PointCloud2'
ODOMETRY = 'nav_msgs/msg/Odometry'
PATH = 'nav_msgs/msg/Path'
POSE_STAMPED = 'geometry_msgs/msg/PoseStamped'
DIAGNOSTICS = 'diagnostic_msgs/msg/DiagnosticArray'
INSPECTABLE = (IMAGE, CAMERA_INFO, DISPARITY, CLOUD, ODOMETRY, PATH, POSE_STAMPED, DIAGNOSTICS)
SMALL_TYPES = (CAMERA_INFO, ODOMETRY, POSE_STAMPED, DIAGNOSTICS)  # deserialised in the scan
DEFAULT_FRAMES = 4
FEATURE_FRAMES = 6  # evenly spaced frames of each features/image topic
FEATURES_SUFFIX = 'features/image'  # the odometry node's drawn tracks (bgr8)
SECTIONS = (
    'topics', 'offsets', 'frames', 'trajectory', 'error', 'state', 'features', 'clouds', 'diagnostics',
)  # fmt: skip


# ---------------------------------------------------------------------------------------------
# Bag traversal


def _slug(topic: str) -> str:
    return re.sub(r'[^A-Za-z0-9]+', '_', topic).strip('_') or 'topic'


def _is_gt(topic: str) -> bool:
    return 'ground_truth' in topic or '/gt/' in topic or topic.endswith('/gt')


@dataclass
class _Scan:
    stats: dict[str, TopicStats] = field(default_factory=dict)
    first_msg: dict[str, Any] = field(default_factory=dict)
    poses: dict[str, tuple[list[int], list[np.ndarray]]] = field(default_factory=dict)
    pose_frames: dict[str, str] = field(default_factory=dict)  # trajectory topic -> header.frame_id
    pose_children: dict[str, str] = field(default_factory=dict)  # Odometry topic -> child_frame_id
    diagnostics: dict[str, DiagSeries] = field(default_factory=dict)
    states: dict[str, tuple[list[int], list[str]]] = field(default_factory=dict)

    @property
    def types(self) -> dict[str, str]:
        return {t: s.msgtype for t, s in self.stats.items()}


def _messages(sources: dict[str, Path], topics: Iterable[str] | None = None) -> Iterator[Any]:
    """BagMessages of the given topics (default all), bag by bag; sources maps topic -> its bag."""
    from mvg_ros.bag.io import read_messages

    wanted = set(sources if topics is None else topics)
    for bag in dict.fromkeys(sources.values()):
        mine = [t for t, b in sources.items() if b == bag and t in wanted]
        if mine:
            yield from read_messages(bag, topics=mine)


def _scan(sources: dict[str, Path], total: int, progress: bool) -> _Scan:
    from mvg_ros.bag.io import deserialize
    from mvg_ros.bag.topic_stats import add_message
    from mvg_ros.ros.convert import stamp_to_ns
    from mvg_ros.ros.diagnostics import status_level, status_values

    scan = _Scan()
    last_path: dict[str, bytes] = {}  # a Path topic's trajectory is its last message
    with tqdm(total=total, desc='inspect: scan', unit='msg', disable=not progress, file=sys.stderr) as bar:
        for m in _messages(sources):
            bar.update(1)
            add_message(scan.stats, m.topic, m.msgtype, m.stamp_ns, m.data)
            first = m.topic not in scan.first_msg
            if m.msgtype == PATH:
                last_path[m.topic] = m.data
            if m.msgtype not in SMALL_TYPES and not (first and m.msgtype == IMAGE):
                continue
            msg = deserialize(m.data, m.msgtype)
            if first:
                scan.first_msg[m.topic] = msg
            if m.msgtype in (ODOMETRY, POSE_STAMPED):
                _add_poses(scan, m.topic, msg, m.msgtype)
            elif m.msgtype == DIAGNOSTICS:
                stamp_ns = stamp_to_ns(msg.header.stamp) or m.stamp_ns
                for status in msg.status:
                    series = scan.diagnostics.setdefault(status.name or '(unnamed)', DiagSeries())
                    series.levels[0].append(stamp_ns)
                    series.levels[1].append(status_level(status))
                    numeric, text = status_values(status)
                    series.samples.append(numeric)
                    for key, value in numeric.items():
                        ts_v, vs = series.values.setdefault(key, ([], []))
                        ts_v.append(stamp_ns)
                        vs.append(value)
                    if text.get('state') in TRACKING_STATES:  # other text values are not plotted
                        ts_s, names = scan.states.setdefault(status.name or '(unnamed)', ([], []))
                        ts_s.append(stamp_ns)
                        names.append(text['state'])
    for topic, data in last_path.items():
        _add_poses(scan, topic, deserialize(data, PATH), PATH)
    return scan


def _add_poses(scan: _Scan, topic: str, msg: Any, msgtype: str) -> None:
    """Append the positions of a pose message (Odometry, PoseStamped, a Path's last) to scan.poses."""
    from mvg_ros.ros.convert import trajectory_poses

    got = trajectory_poses(msg, msgtype, topic)
    scan.pose_frames[topic] = msg.header.frame_id
    if msgtype == ODOMETRY:
        scan.pose_children[topic] = msg.child_frame_id
    if got:
        ts, xyz = scan.poses.setdefault(topic, ([], []))
        ts += [stamp_ns for stamp_ns, _ in got]
        xyz += [T[:3, 3] for _, T in got]


def _choose_frames(n: int, frames: Sequence[int] | None, topic: str) -> list[int]:
    if frames is None:
        return sorted({int(round(i)) for i in np.linspace(0, n - 1, min(DEFAULT_FRAMES, n))})
    chosen = []
    for f in frames:
        if not -n <= f < n:
            raise ParameterError(
                f'--frames {f}: out of range, {topic} has {n} messages (valid 0..{n - 1} or negative)'
            )
        chosen.append(f % n)
    return sorted(set(chosen))


@dataclass
class _FrameTopic:
    topic: str
    kind: str  # 'gray' | 'disparity' | 'depth' | 'cloud'
    wanted: dict[int, int] = field(default_factory=dict)  # message index -> column


def _frame_topics(scan: _Scan) -> list[_FrameTopic]:
    out: list[_FrameTopic] = []
    images = [t for t, mt in sorted(scan.types.items()) if mt == IMAGE and t in scan.first_msg]
    gray = [  # camera images, not colour-mapped disparity/depth images
        t
        for t in images
        if scan.first_msg[t].encoding in ('mono8', 'mono16', 'bgr8', 'rgb8', 'bgra8', 'rgba8')
        and 'disparity' not in t
        and 'depth' not in t
        and not t.endswith(FEATURES_SUFFIX)  # drawn tracks have a section of their own
    ]
    left = sorted((t for t in gray if 'left' in t), key=lambda t: ('image_rect' not in t, t))
    if left or gray:
        out.append(_FrameTopic((left or gray)[0], 'gray'))
    disp = [t for t, mt in sorted(scan.types.items()) if mt == DISPARITY]
    disp += [t for t in images if scan.first_msg[t].encoding == '32FC1' and 'disparity' in t]
    out += [_FrameTopic(t, 'disparity') for t in sorted(disp, key=lambda t: (_is_gt(t), t))]
    depth = [
        t
        for t in images
        if t not in disp
        and (
            scan.first_msg[t].encoding == '32FC1' or (scan.first_msg[t].encoding == '16UC1' and 'depth' in t)
        )
    ]
    out += [_FrameTopic(t, 'depth') for t in depth]
    out += [_FrameTopic(t, 'cloud') for t, mt in sorted(scan.types.items()) if mt == CLOUD]
    return out


def _stereo_model(scan: _Scan) -> Any:
    """StereoCameraModel from the first left/right camera_info pair of the bag, or None."""
    from mvg_ros.ros.convert import camera_infos_to_model

    infos = sorted(t for t, mt in scan.types.items() if mt == CAMERA_INFO and 'left' in t)
    for left in infos:
        right = left.replace('left', 'right')
        if right in scan.first_msg:
            return camera_infos_to_model(scan.first_msg[left], scan.first_msg[right], topic=left)
    return None


def _feature_topics(scan: _Scan) -> dict[str, dict[int, int]]:
    """features/image topics -> {message index: index} of FEATURE_FRAMES evenly spaced frames."""
    out: dict[str, dict[int, int]] = {}
    for t, mt in sorted(scan.types.items()):
        if mt == IMAGE and t.endswith(FEATURES_SUFFIX):
            n = scan.stats[t].count
            picks = sorted({int(round(i)) for i in np.linspace(0, n - 1, min(FEATURE_FRAMES, n))})
            out[t] = {i: i for i in picks}
    return out


def _read_frames(
    sources: dict[str, Path], scan: _Scan, report: Report, frames: Sequence[int] | None, progress: bool
) -> tuple[dict[tuple[str, int], Any], list[_FrameTopic]]:
    """Choose the strip columns and deserialise the wanted frames in one pass.

    Fills report.strip_stamps_ns and report.features (the features/image frames, RGB).
    """
    from mvg_ros.bag.io import deserialize
    from mvg_ros.bag.topic_stats import nearest_index
    from mvg_ros.ros.convert import image_to_array, stamp_to_ns, to_rgb8

    ftopics = _frame_topics(scan)
    wanted = _feature_topics(scan)
    features = set(wanted)
    if ftopics:
        ref = next(f for kind in ('disparity', 'depth', 'cloud', 'gray') for f in ftopics if f.kind == kind)
        ref_stamps = scan.stats[ref.topic].stamps
        cols = _choose_frames(len(ref_stamps), frames, ref.topic)
        report.strip_ref = ref.topic
        report.strip_stamps_ns = [int(ref_stamps[i]) for i in cols]
        gaps = np.diff(np.sort(ref_stamps))
        tol_ns = max(int(np.median(gaps)) // 2 if gaps.size else 0, 1_000_000)
        for ft in ftopics:
            stamps = scan.stats[ft.topic].stamps
            order = np.argsort(stamps, kind='stable')
            near = order[nearest_index(stamps[order], np.asarray(report.strip_stamps_ns, dtype=np.int64))]
            for col, (i, want) in enumerate(zip(near, report.strip_stamps_ns, strict=True)):
                if abs(int(stamps[i]) - want) <= tol_ns:
                    ft.wanted[int(i)] = col
            wanted[ft.topic] = ft.wanted
    got: dict[tuple[str, int], Any] = {}
    counter = dict.fromkeys(scan.types, 0)
    total = sum(len(w) for w in wanted.values())
    with tqdm(
        total=total, desc='inspect: frames', unit='frame', disable=not progress, file=sys.stderr
    ) as bar:
        for m in _messages(sources, wanted):
            i = counter[m.topic]
            counter[m.topic] += 1
            if i not in wanted[m.topic]:
                continue
            msg = deserialize(m.data, m.msgtype)
            bar.update(1)
            if m.topic in features:
                rgb = to_rgb8(image_to_array(msg, topic=m.topic), msg.encoding)
                stamp_ns = stamp_to_ns(msg.header.stamp)
                report.features.append(FeatureFrame(m.topic, i, stamp_ns, np.ascontiguousarray(rgb)))
            else:
                got[(m.topic, wanted[m.topic][i])] = msg
    return got, ftopics


def _fill_frames(
    report: Report, scan: _Scan, got: dict[tuple[str, int], Any], ftopics: list[_FrameTopic]
) -> None:
    from mvg_ros.core.stereo import disparity_to_points
    from mvg_ros.ros.convert import (
        cloud_to_points,
        image_to_array,
        msg_to_disparity,
        stamp_to_ns,
        to_gray8,
        to_rgb8,
    )

    ncols = len(report.strip_stamps_ns)
    rgb_cols: dict[int, np.ndarray] = {}
    disp_frames: dict[str, list[tuple[int, np.ndarray, Any]]] = {}
    for ft in ftopics:
        if ft.kind == 'cloud':
            for col in range(ncols):
                msg = got.get((ft.topic, col))
                if msg is None:
                    continue
                xyz, rgb = cloud_to_points(msg, topic=ft.topic)
                report.clouds.append(
                    CloudFrame(
                        ft.topic,
                        stamp_to_ns(msg.header.stamp),
                        xyz,
                        rgb,
                        'optical' in msg.header.frame_id,
                        msg.header.frame_id,
                        ft.topic,
                    )
                )
            continue
        row = plots.StripRow(ft.topic, ft.kind, [None] * ncols)
        for col in range(ncols):
            msg = got.get((ft.topic, col))
            if msg is None:
                continue
            if ft.kind == 'gray':
                arr = image_to_array(msg, topic=ft.topic)
                row.frames[col] = to_gray8(arr, msg.encoding)
                rgb_cols[col] = to_rgb8(arr, msg.encoding)
            elif ft.kind == 'disparity' and scan.stats[ft.topic].msgtype == DISPARITY:
                disparity_px, _ = msg_to_disparity(msg, topic=ft.topic)
                row.frames[col] = disparity_px
                disp_frames.setdefault(ft.topic, []).append((col, disparity_px, msg))
            else:
                arr = image_to_array(msg, topic=ft.topic).astype(np.float32)
                if msg.encoding == '16UC1':  # depth in millimetres, 0 = invalid (REP-118)
                    arr = np.where(arr > 0, arr * np.float32(1e-3), np.float32(np.nan))
                row.frames[col] = arr
                if ft.kind == 'disparity':
                    disp_frames.setdefault(ft.topic, []).append((col, arr, msg))
        report.strip.append(row)
    if report.clouds or not disp_frames:
        return
    model = _stereo_model(scan)
    topic = next(iter(disp_frames))  # estimates are sorted before ground truth
    for col, disparity_px, msg in disp_frames[topic]:
        if model is not None:
            xyz = disparity_to_points(disparity_px, model)
            source = f'{topic} + camera_info'
        elif scan.stats[topic].msgtype == DISPARITY:
            h, w = disparity_px.shape
            xyz = disparity_to_points(
                disparity_px, fx=msg.f, fy=msg.f, cx=(w - 1) / 2, cy=(h - 1) / 2, baseline_m=msg.t
            )
            source = f'{topic} (f, T of the message; no camera_info: principal point at the image centre)'
        else:
            continue
        rgb = rgb_cols.get(col)
        if rgb is not None and rgb.shape[:2] != disparity_px.shape:
            rgb = None
        report.clouds.append(
            CloudFrame(
                f'{topic} (from disparity)',
                stamp_to_ns(msg.header.stamp),
                xyz,
                rgb,
                True,
                msg.header.frame_id,
                source,
            )
        )


def _fill_trajectories(report: Report, scan: _Scan, max_dt_ns: int) -> None:
    """Trajectories as recorded, and each estimate SE(3)-aligned onto the ground truth with its error.

    The alignment (Umeyama, no scale) is fitted on the stamp-matched positions and applied to all
    of the estimate's positions, so an estimate in its own odom frame (e.g. /stereo/odom of
    base_link, starting at the origin) is drawn in the ground truth's frame.
    """
    from mvg_ros.core.metrics import associate, cumulative_distance_m, umeyama

    for topic in sorted(scan.poses, key=lambda t: (not _is_gt(t), t)):
        stamps = np.asarray(scan.poses[topic][0], dtype=np.int64)
        order = np.argsort(stamps, kind='stable')
        report.trajectories[topic] = (stamps[order], np.asarray(scan.poses[topic][1])[order])
        report.trajectory_frames[topic] = scan.pose_frames.get(topic, '')
        if scan.pose_children.get(topic):
            report.trajectory_children[topic] = scan.pose_children[topic]
    gts = [t for t in report.trajectories if _is_gt(t)]
    if not gts:
        if report.trajectories:
            report.missing['error'] = 'no ground-truth trajectory (a topic named */ground_truth/*)'
        return
    report.gt_label = gts[0]
    gt_t, gt_xyz = report.trajectories[gts[0]]
    gt_dist = cumulative_distance_m(gt_xyz)
    notes = []
    for topic, (t, pos) in report.trajectories.items():
        if topic == report.gt_label:
            continue
        i_est, i_gt = associate(t, gt_t, max_dt_ns)
        if i_est.size < 3:
            notes.append(
                f'{topic}: only {i_est.size} stamps within {max_dt_ns * 1e-6:g} ms of {report.gt_label}'
            )
            continue
        R, tr, _ = umeyama(pos[i_est], gt_xyz[i_gt], with_scale=False)
        report.aligned[topic] = pos @ R.T + tr
        dxyz = report.aligned[topic][i_est] - gt_xyz[i_gt]
        report.errors[topic] = (t[i_est], np.linalg.norm(dxyz, axis=1))
        report.error_xyz[topic] = (t[i_est], gt_dist[i_gt] - gt_dist[i_gt[0]], dxyz)
    report.error_note = (
        f'stamps matched one-to-one to {report.gt_label} within {max_dt_ns * 1e-6:g} ms; '
        'positions aligned by SE(3) (Umeyama, no scale)'
    )
    if not report.errors:
        report.missing['error'] = '; '.join(notes) or f'no estimate trajectory besides {report.gt_label}'


def build_report(
    bags: str | Path | Sequence[str | Path],
    frames: Sequence[int] | None = None,
    max_dt_ms: float = 20.0,
    progress: bool = True,
) -> Report:
    """Read one bag or several (e.g. a result bag and its input with ground truth) into a Report.

    A topic found in more than one bag is taken from the first and noted in the report. BagError
    if a bag is unreadable or nothing is inspectable.
    """
    from mvg_ros.bag.io import bag_topics
    from mvg_ros.bag.topic_stats import stamp_offsets, stereo_pairs

    paths = [Path(bags)] if isinstance(bags, (str, Path)) else [Path(b) for b in bags]
    sources: dict[str, Path] = {}
    counts: dict[str, tuple[str, int]] = {}
    duplicates = []
    for bag in paths:
        for topic, (msgtype, n) in bag_topics(bag).items():
            if topic in sources:
                duplicates.append(f'{topic} is also in {bag}: taken from {sources[topic]}')
                continue
            if n > 0:
                sources[topic], counts[topic] = bag, (msgtype, n)
    names = ' + '.join(str(b) for b in paths)
    if not any(mt in INSPECTABLE for mt, _ in counts.values()):
        found = ', '.join(f'{t} ({mt}, {n})' for t, (mt, n) in sorted(counts.items())) or 'no messages'
        raise BagError(
            f'{names}: nothing to inspect: no messages of {", ".join(INSPECTABLE)}; bag has {found}'
        )
    scan = _scan(sources, sum(n for _, n in counts.values()), progress)
    used = [s.stamps for s in scan.stats.values() if s.count]
    report = Report(bag=names, t0_ns=min((int(v.min()) for v in used), default=0), notes=duplicates)
    report.topics = dict(sorted(scan.stats.items()))
    report.offsets = [stamp_offsets(scan.stats, a, b) for a, b in stereo_pairs(scan.stats)]
    got, ftopics = _read_frames(sources, scan, report, frames, progress)
    _fill_frames(report, scan, got, ftopics)
    _fill_trajectories(report, scan, int(max_dt_ms * 1e6))
    report.diagnostics = scan.diagnostics
    report.states = scan.states
    report.t_end_ns = max((int(v.max()) for v in used), default=0)
    if not report.offsets:
        report.missing['offsets'] = (
            'no stereo pair (left/right topics, image + camera_info) with header stamps'
        )
    if not report.strip:
        report.missing['frames'] = f'no {IMAGE}, {DISPARITY} or 32FC1 depth topic'
    if not report.trajectories:
        report.missing['trajectory'] = f'no {ODOMETRY}, {PATH} or {POSE_STAMPED} topic'
    if not report.trajectories:
        report.missing['error'] = 'no trajectory'
    if not report.states:
        report.missing['state'] = f'no {DIAGNOSTICS} status with a state key ({", ".join(TRACKING_STATES)})'
    if not report.features:
        report.missing['features'] = f'no {IMAGE} topic ending in {FEATURES_SUFFIX}'
    if not report.clouds:
        report.missing['clouds'] = f'no {CLOUD} topic and no disparity (+ camera_info) to compute one from'
    if not any(d.values or d.levels[0] for d in report.diagnostics.values()):
        report.missing['diagnostics'] = f'no {DIAGNOSTICS} topic'
    return report


# ---------------------------------------------------------------------------------------------
# Diagnostics: which keys get a panel

#: ``--diagnostics default``: the keys worth a panel, in panel order: the odometry node's
#: timings (total, then its stages in pipeline order, the backend's update), its counts and the
#: rig self-check; the stereo nodes' processing time and rate. Then any other key matching
#: DIAGNOSTIC_PATTERNS. A series that never varies (constant, all zero, no finite value) is left out.
DIAGNOSTIC_KEYS = (
    'total_ms', 'track_ms', 'stereo_ms', 'motion_ms', 'essential_ms', 'align_ms', 'keyframe_ms',
    'backend_update_ms', 'last_processing_ms', 'mean_processing_ms', 'rate_hz',
    'features', 'tracked', 'inliers_pnp', 'inliers_essential',
    'rig_rotation_deg', 'rig_vertical_offset_px', 'rig_yaw_from_offset_deg', 'rig_negative_disparity_share',
    'disparity_offset_px',
)  # fmt: skip
DIAGNOSTIC_PATTERNS = ('*_ms', '*_hz', 'inliers_*', 'rig_*', 'range_*')
#: a status with none of those keys (another node's): its first (alphabetical) varying keys
FALLBACK_KEYS = 12
PLOTTED = 'plotted'


def parse_diagnostics(text: str) -> str | tuple[str, ...]:
    """``--diagnostics``: 'default', 'all' or a comma-separated list of keys (ParameterError if empty)."""
    text = text.strip()
    if text in ('default', 'all'):
        return text
    keys = tuple(k.strip() for k in text.split(',') if k.strip())
    if not keys:
        raise ParameterError(f'--diagnostics {text!r}: give default, all or KEY[,KEY...]')
    return keys


def _unvarying(values: Sequence[float]) -> str:
    """Why a series is not worth a panel ('' if it varies)."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return 'no finite value'
    if v.min() == v.max():
        return 'all zero' if v.max() == 0.0 else f'constant ({v.max():g})'
    return ''


def diagnostic_keys(
    values: dict[str, tuple[list[int], list[float]]], which: str | Sequence[str] = 'default'
) -> tuple[list[str], dict[str, str]]:
    """(keys to plot in panel order, key -> 'plotted' or 'not plotted: why') of one status.

    ``which``: 'default' (see DIAGNOSTIC_KEYS), 'all' (every key, alphabetical) or keys (those of
    them the status has, in the order given).
    """
    import fnmatch

    if which == 'all':
        keys = sorted(values)
        return keys, dict.fromkeys(keys, PLOTTED)
    if not isinstance(which, str):
        keys = [k for k in dict.fromkeys(which) if k in values]
        notes = dict.fromkeys(sorted(values), 'not plotted: not in --diagnostics')
        return keys, {**notes, **dict.fromkeys(keys, PLOTTED)}
    known = [k for k in DIAGNOSTIC_KEYS if k in values]
    known += sorted(
        k for k in values if k not in known and any(fnmatch.fnmatchcase(k, p) for p in DIAGNOSTIC_PATTERNS)
    )
    why = {k: _unvarying(values[k][1]) for k in values}
    if known:
        keys = [k for k in known if not why[k]]
        other = 'not plotted: not a default key (--diagnostics all or KEY,... plots it)'
    else:
        keys = [k for k in sorted(values) if not why[k]][:FALLBACK_KEYS]
        other = f'not plotted: beyond the first {FALLBACK_KEYS} that vary (--diagnostics all plots it)'
    notes = {k: f'not plotted: {why[k]}' if why[k] else other for k in sorted(values)}
    return keys, {**notes, **dict.fromkeys(keys, PLOTTED)}


def check_diagnostics(report: Report, which: str | Sequence[str]) -> None:
    """ParameterError (one line) if ``--diagnostics KEY,...`` names no key of any status; notes others."""
    if isinstance(which, str):
        return
    known = sorted({k for d in report.diagnostics.values() for k in d.values})
    absent = [k for k in which if k not in known]
    if len(absent) == len(which):
        listed = ', '.join(known) or f'none (no numeric value in any {DIAGNOSTICS} status)'
        raise ParameterError(f'--diagnostics {",".join(which)}: no such key in the bag; its keys: {listed}')
    if absent:
        report.notes.append(f'--diagnostics: {", ".join(absent)} in no {DIAGNOSTICS} status of the bag')


def _write_diagnostics_csv(path: Path, series: DiagSeries, t0_ns: int) -> None:
    """One row per status message: stamp_ns, t_s, level, then every numeric key (blank where absent)."""
    import csv

    keys = sorted(series.values)
    with open(path, 'w', newline='', encoding='utf-8') as f:
        writer = csv.writer(f)
        writer.writerow(['stamp_ns', 't_s', 'level', *keys])
        for stamp_ns, level, sample in zip(*series.levels, series.samples, strict=True):
            cells = [repr(sample[k]) if k in sample else '' for k in keys]
            writer.writerow([stamp_ns, f'{(stamp_ns - t0_ns) * 1e-9:.9f}', level, *cells])


def _diagnostics_table(series: DiagSeries, notes: dict[str, str]) -> str:
    rows = []
    for key in sorted(series.values):
        v = np.asarray(series.values[key][1], dtype=np.float64)
        finite = v[np.isfinite(v)]
        lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (np.nan, np.nan)
        rows.append([key, str(v.size), f'{lo:g}', f'{hi:g}', f'{v[-1]:g}', notes.get(key, '')])
    return _table(['key', 'samples', 'min', 'max', 'last', 'panel'], rows)


# ---------------------------------------------------------------------------------------------
# HTML


def _trajectory_label(report: Report, topic: str) -> str:
    """Legend label: topic (child frame, aligned)."""
    extra = [c] if (c := report.trajectory_children.get(topic)) else []
    if topic in report.aligned:
        extra.append('SE(3)-aligned')
    return f'{topic} ({", ".join(extra)})' if extra else topic


def _fmt(v: float, digits: int = 2) -> str:
    return '–' if not np.isfinite(v) else f'{v:.{digits}f}'


def _img(name: str, size: tuple[int, int], alt: str) -> str:
    return f'<img src="{name}" width="{size[0]}" height="{size[1]}" alt="{html.escape(alt)}">'


def _missing(text: str) -> str:
    return f'<p class="missing">Not in this bag: {html.escape(text)}.</p>'


def _table(head: Sequence[str], rows: Iterable[Sequence[str]]) -> str:
    out = ['<table><tr>' + ''.join(f'<th>{html.escape(h)}</th>' for h in head) + '</tr>']
    out += ['<tr>' + ''.join(f'<td>{html.escape(c)}</td>' for c in r) + '</tr>' for r in rows]
    return '\n'.join(out) + '</table>'


_CSS = (
    'body{font-family:sans-serif;margin:1.5em;max-width:1400px}'
    'table{border-collapse:collapse;font-size:13px}'
    'td,th{border:1px solid #bbb;padding:2px 6px;text-align:right}'
    'td:first-child,th:first-child,td:nth-child(2),th:nth-child(2){text-align:left}'
    '.missing{color:#a50;font-style:italic}'
    'img{max-width:100%;height:auto;display:block;margin:6px 0}h2{margin-top:1.4em}'
)


def write_html(
    report: Report,
    out: Path,
    ascii_ply: bool = False,
    progress: bool = False,
    diagnostics: str | Sequence[str] = 'default',
) -> list[str]:
    """Write index.html, the PNGs, PLY and CSV files of report into out; return the file names.

    ``diagnostics``: the keys of each status that get a panel (see :func:`diagnostic_keys`); every
    key's series is in the status's CSV and table either way.
    """
    n_figures = (
        bool(report.strip)
        + bool(report.trajectories)
        + 2 * bool(report.errors)
        + bool(report.states)
        + len({f.topic for f in report.features})
        + len(report.clouds)
        + (0 if 'diagnostics' in report.missing else len(report.diagnostics))
    )
    bar = tqdm(total=n_figures, desc='inspect: figures', unit='fig', disable=not progress, file=sys.stderr)
    t0 = report.t0_ns
    files: list[str] = []
    parts = [
        f'<!DOCTYPE html><html><head><meta charset="utf-8"><title>mvg_ros inspect: '
        f'{html.escape(report.bag)}</title><style>{_CSS}</style></head><body>',
        f'<h1>Bag report: {html.escape(report.bag)}</h1>',
    ]
    parts += [f'<p class="missing">{html.escape(note)}</p>' for note in report.notes]
    msgs = sum(r.count for r in report.topics.values())
    span = max((r.span_s for r in report.topics.values()), default=0.0)
    toc = ' · '.join(
        f'<a href="#{sid}">{sid}</a>' if sid not in report.missing else f'<span class="missing">{sid}</span>'
        for sid in SECTIONS
    )
    parts.append(f'<p>{len(report.topics)} topics, {msgs} messages, {span:.2f} s. Sections: {toc}</p>')
    parts.append('<h2 id="topics">Topics</h2>')
    parts.append(
        _table(
            [
                'topic',
                'type',
                'count',
                'stamps',
                'span [s]',
                'rate [Hz]',
                'median gap [ms]',
                'max gap [ms]',
                'stamps going back',
            ],
            [
                [
                    topic,
                    r.msgtype,
                    str(r.count),
                    r.stamp_source,
                    _fmt(r.span_s),
                    _fmt(r.rate_hz),
                    _fmt(r.gap_median_ms),
                    _fmt(r.gap_max_ms),
                    str(r.backwards),
                ]
                for topic, r in report.topics.items()
            ],
        )
    )
    parts.append('<h2 id="offsets">Offsets between stereo inputs</h2>')
    if report.offsets:
        parts.append('<p>For every message of A, the header stamp of the nearest message of B.</p>')
        parts.append(
            _table(
                ['A', 'B', 'messages of A', 'exact matches', 'median |offset| [ms]', 'max |offset| [ms]'],
                [
                    [o.a, o.b, str(o.pairs), str(o.exact), _fmt(o.median_ms, 3), _fmt(o.max_ms, 3)]
                    for o in report.offsets
                ],
            )
        )
    else:
        parts.append(_missing(report.missing['offsets']))

    parts.append('<h2 id="frames">Disparity and depth frames</h2>')
    if report.strip:
        titles = [f't = {(s - t0) * 1e-9:.2f} s' for s in report.strip_stamps_ns]
        size = plots.plot_image_strip(report.strip, titles, out / 'frames.png')
        files.append('frames.png')
        bar.update(1)
        parts.append(
            f'<p>Columns: messages of {html.escape(report.strip_ref)} at the chosen frames; other rows '
            'show the message with the nearest header stamp (within half a frame period).</p>'
        )
        if not any(r.kind in ('disparity', 'depth') for r in report.strip):
            parts.append(_missing(f'no {DISPARITY} or 32FC1 depth topic; camera images only'))
        parts.append(_img('frames.png', size, 'disparity and depth frames'))
    else:
        parts.append(_missing(report.missing['frames']))

    # one colour per topic in every figure: the ground truth black, the estimates in topic order
    colours = plots.series_colours(list(report.trajectories), report.gt_label or None)
    parts.append('<h2 id="trajectory">Trajectory</h2>')
    if report.trajectories:
        traj = {_trajectory_label(report, t): ((ts - t0) * 1e-9, report.drawn(t)) for t, (ts, _) in
                report.trajectories.items()}  # fmt: skip
        label_colours = {_trajectory_label(report, t): c for t, c in colours.items()}
        if report.aligned:
            frame = report.trajectory_frames.get(report.gt_label) or 'frame_id unset'
            parts.append(
                f'<p>Estimates ({html.escape(", ".join(report.aligned))}) are drawn in the frame of '
                f'{html.escape(report.gt_label)} ({html.escape(frame)}): their positions moved by the SE(3) '
                'alignment of the error section, fitted on the stamp-matched poses. In brackets: the '
                'child frame whose position is drawn.</p>'
            )
        else:
            frame = ', '.join(sorted({f for f in report.trajectory_frames.values() if f})) or 'frame_id unset'
        size = plots.plot_trajectories(traj, out / 'trajectory.png', frame=frame, colours=label_colours)
        files.append('trajectory.png')
        bar.update(1)
        parts.append(_img('trajectory.png', size, 'trajectory from above and height over time'))
    else:
        parts.append(_missing(report.missing['trajectory']))

    parts.append('<h2 id="error">Position error over time and distance</h2>')
    if report.errors:
        errs = {t: ((ts - t0) * 1e-9, e) for t, (ts, e) in report.errors.items()}
        size = plots.plot_errors(
            errs, out / 'error.png', title=f'Position error against {report.gt_label}', colours=colours
        )
        files.append('error.png')
        bar.update(1)
        parts.append(f'<p>{html.escape(report.error_note)}.</p>')
        rows = []
        for t, (_, e) in report.errors.items():
            dist = report.error_xyz[t][1]
            travelled = float(dist[-1]) if dist.size else float('nan')
            share = 100.0 * float(e[-1]) / travelled if travelled > 0 else float('nan')
            rmse = float(np.sqrt(np.mean(e**2)))
            rows.append([t, str(e.size), _fmt(rmse, 4), _fmt(float(e.max()), 4), _fmt(float(e[-1]), 4),
                         _fmt(travelled, 2), _fmt(share, 3)])  # fmt: skip
        head = ['estimate', 'matched poses', 'ATE RMSE [m]', 'max error [m]', 'final error [m]',
                'distance [m]', 'final error / distance [%]']  # fmt: skip
        parts.append(_table(head, rows))
        parts.append(_img('error.png', size, 'position error over time'))
        frame = report.trajectory_frames.get(report.gt_label) or ''
        comps = {t: (dist, dxyz) for t, (_, dist, dxyz) in report.error_xyz.items()}
        size = plots.plot_error_components(comps, out / 'error_distance.png', colours=colours, frame=frame)
        files.append('error_distance.png')
        bar.update(1)
        parts.append(
            '<p>The same error over the distance travelled along the ground truth, and its x, y and z '
            f'components in the frame of {html.escape(report.gt_label)} (estimate minus ground truth, '
            'each panel to its own scale).</p>'
        )
        parts.append(_img('error_distance.png', size, 'position error and its components over distance'))
    else:
        parts.append(_missing(report.missing['error']))

    parts.append('<h2 id="state">Tracking state over time</h2>')
    if report.states:
        series = {
            name: ((np.asarray(ts) - t0) * 1e-9, np.array([TRACKING_STATES.index(v) for v in vs]))
            for name, (ts, vs) in sorted(report.states.items())
        }
        size = plots.plot_states(series, TRACKING_STATES, out / 'state.png', (report.t_end_ns - t0) * 1e-9)
        files.append('state.png')
        bar.update(1)
        parts.append(
            f'<p>The <code>state</code> of {DIAGNOSTICS} statuses; a sample holds until the next one, '
            'the last until the end of the bag.</p>'
        )
        rows = []
        for name in sorted(report.states):
            held = report.state_time(name)
            total = sum(sec for _, sec in held.values())
            for state, (n, sec) in held.items():
                share = 100.0 * sec / total if total > 0 else float('nan')
                rows.append([name, state, str(n), _fmt(sec), _fmt(share, 1)])
        parts.append(_table(['status', 'state', 'samples', 'time [s]', 'share of time [%]'], rows))
        parts.append(_img('state.png', size, 'tracking state over time'))
    else:
        parts.append(_missing(report.missing['state']))

    parts.append('<h2 id="features">Tracked features</h2>')
    if report.features:
        counts = {topic: r.count for topic, r in report.topics.items()}
        for k, topic in enumerate(dict.fromkeys(f.topic for f in report.features)):
            shown = [f for f in report.features if f.topic == topic]
            fname = 'features.png' if k == 0 else f'features_{k}.png'
            titles = [f'#{f.index}, t = {(f.stamp_ns - t0) * 1e-9:.2f} s' for f in shown]
            title = f'{topic}: {len(shown)} of {counts.get(topic, len(shown))} frames, evenly spaced'
            size = plots.plot_image_grid([f.rgb for f in shown], titles, out / fname, title=title)
            files.append(fname)
            bar.update(1)
            parts.append(f'<h3>{html.escape(topic)}</h3>' + _img(fname, size, title))
    else:
        parts.append(_missing(report.missing['features']))

    parts.append('<h2 id="clouds">Point clouds</h2>')
    if report.clouds:
        for k, c in enumerate(report.clouds):
            base = f'cloud_{_slug(c.label)}_{k}'
            n = write_ply(out / f'{base}.ply', c.xyz, c.rgb, binary=not ascii_ply)
            files.append(f'{base}.ply')
            title = f'{c.label} at t = {(c.stamp_ns - t0) * 1e-9:.2f} s'
            parts.append(
                f'<h3>{html.escape(title)}</h3><p>Source: {html.escape(c.source)}; frame '
                f'{html.escape(c.frame_id or "?")}; {n} finite points; '
                f'<a href="{base}.ply">{base}.ply</a></p>'
            )
            if n:
                size = plots.plot_cloud_views(
                    c.xyz, c.rgb, out / f'{base}.png', title, optical=c.optical, frame=c.frame_id
                )
                files.append(f'{base}.png')
                bar.update(1)
                parts.append(_img(f'{base}.png', size, title))
    else:
        parts.append(_missing(report.missing['clouds']))

    parts.append('<h2 id="diagnostics">Diagnostics over time</h2>')
    if 'diagnostics' not in report.missing:
        which = 'every key' if diagnostics == 'all' else 'the keys that vary and matter'
        if not isinstance(diagnostics, str):
            which = 'the keys given with --diagnostics'
        parts.append(
            f'<p>Panels: {which} (<code>--diagnostics default|all|KEY,...</code>); every key of each '
            'status is in its table and its CSV (one row per status message).</p>'
        )
        for k, (name, d) in enumerate(sorted(report.diagnostics.items())):
            keys, notes = diagnostic_keys(d.values, diagnostics)
            series = {key: ((np.asarray(d.values[key][0]) - t0) * 1e-9, np.asarray(d.values[key][1]))
                      for key in keys}  # fmt: skip
            levels = ((np.asarray(d.levels[0]) - t0) * 1e-9, np.asarray(d.levels[1]))
            fname, cname = f'diagnostics_{k}.png', f'diagnostics_{k}.csv'
            size = plots.plot_diagnostics(name, series, levels, out / fname, max_keys=None)
            _write_diagnostics_csv(out / cname, d, t0)
            files += [fname, cname]
            bar.update(1)
            parts.append(f'<h3>{html.escape(name)}</h3>' + _img(fname, size, f'diagnostics {name}'))
            parts.append(
                f'<details><summary>{len(d.values)} numeric keys, {len(keys)} plotted '
                f'(<a href="{cname}">{cname}</a>)</summary>{_diagnostics_table(d, notes)}</details>'
            )
    else:
        parts.append(_missing(report.missing['diagnostics']))
    parts.append(
        f'<p><small>Written by mvg-ros inspect at {time.strftime("%Y-%m-%d %H:%M:%S %Z")}; times are '
        'seconds since the first stamp of the bag.</small></p></body></html>'
    )
    bar.close()
    (out / 'index.html').write_text('\n'.join(parts), encoding='utf-8')
    return ['index.html', *files]


def check_out(out: Path) -> None:
    """Refuse an output path that is a file, or a non-empty folder that is not an earlier report."""
    if out.exists():
        if not out.is_dir():
            raise MvgError(f'{out}: exists and is not a directory')
        if any(out.iterdir()) and not (out / 'index.html').exists():
            raise MvgError(f'{out}: exists and is not an earlier report (no index.html); not overwriting')


def _install(tmp: Path, out: Path) -> None:
    """Move a finished report directory into place, replacing an earlier report at out."""
    check_out(out)
    if out.exists():
        shutil.rmtree(out)
    tmp.rename(out)


def write_report(
    report: Report,
    out: str | Path,
    rerun: str | Path | None = None,
    ascii_ply: bool = False,
    progress: bool = False,
    diagnostics: str | Sequence[str] = 'default',
) -> list[str]:
    """Write the report to out (and a Rerun recording); all or nothing (diagnostics: see write_html)."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    check_out(out)
    tmp = Path(tempfile.mkdtemp(prefix=f'.{out.name}.partial-', dir=out.parent))
    umask = os.umask(0)
    os.umask(umask)
    tmp.chmod(0o777 & ~umask)
    rrd_tmp = None
    try:
        files = write_html(report, tmp, ascii_ply=ascii_ply, progress=progress, diagnostics=diagnostics)
        if rerun is not None:
            from mvg_ros.report.rerun_export import write_rrd

            rrd_tmp = Path(rerun).with_name(f'.{Path(rerun).name}.partial')
            write_rrd(report, rrd_tmp)
        _install(tmp, out)
        if rrd_tmp is not None and rerun is not None:
            os.replace(rrd_tmp, rerun)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        if rrd_tmp is not None:
            rrd_tmp.unlink(missing_ok=True)
    return files


# ---------------------------------------------------------------------------------------------
# Live recording


def record_live(
    bag: str | Path,
    duration_s: float,
    topics: Sequence[str] | None = None,
    progress: bool = True,
    discovery_s: float = LIVE_DISCOVERY_S,
) -> dict[str, int]:
    """Record live topics (all discovered, or the named ones) for duration_s seconds into bag.

    Named topics: the duration starts once all of them are subscribed, or after ``discovery_s``
    (a new DDS participant can take seconds to discover a publisher; what arrives meanwhile is
    recorded too).

    Uses the runner's Recorder (raw subscriptions, best effort where a publisher is); log time
    is the receive time (system clock, ns, to within one 20 ms spin). Returns topic -> count.
    Runs its own rclpy context, on loopback unless ROS_AUTOMATIC_DISCOVERY_RANGE says otherwise.
    """
    from mvg_ros.ros.dds import default_to_loopback

    default_to_loopback()
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from mvg_ros.bag.io import BagWriter
    from mvg_ros.bag.runner import Recorder

    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node('mvg_ros_inspect_live', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        with BagWriter(bag, keep_partial=True) as writer:
            recorder = Recorder(node, writer)
            give_up = time.monotonic() + discovery_s
            while topics and set(topics) - set(recorder.subs) and time.monotonic() < give_up:
                recorder.discover(only=topics)
                recorder.set_time(time.time_ns())
                executor.spin_once(timeout_sec=0.05)
            start = time.monotonic()
            next_scan = start
            bar_format = '{l_bar}{bar}| {n:.1f}/{total:.1f} s'
            with tqdm(
                total=round(duration_s, 1),
                desc='inspect: live',
                disable=not progress,
                file=sys.stderr,
                bar_format=bar_format,
            ) as bar:
                while (now := time.monotonic()) < start + duration_s:
                    if now >= next_scan:
                        recorder.discover(only=topics)
                        next_scan = now + 0.5
                    recorder.set_time(time.time_ns())
                    executor.spin_once(timeout_sec=0.02)
                    bar.n = round(min(now - start, duration_s), 1)
                    bar.refresh()
            counts = dict(writer.counts)
            subscribed = sorted(recorder.subs)
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    if topics and (absent := [t for t in topics if t not in subscribed]):
        print(f'mvg-ros inspect: never saw {", ".join(absent)} in the graph', file=sys.stderr)
    if not any(counts.values()):
        seen = ', '.join(subscribed) or 'none'
        raise BagError(f'live: no message received in {duration_s:g} s (subscribed topics: {seen})')
    return counts


# ---------------------------------------------------------------------------------------------
# CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `mvg-ros inspect`."""
    parser.add_argument(
        'bags',
        nargs='*',
        metavar='BAG',
        help='bag(s) to inspect (rosbag2 directory, .mcap, .db3 or ROS 1 .bag); several are merged '
        'by topic, e.g. a result bag of `mvg-ros run` and its input bag with the ground truth',
    )
    parser.add_argument('--out', required=True, help='report directory (index.html + PNGs + PLY)')
    parser.add_argument(
        '--frames',
        type=int,
        nargs='+',
        metavar='I',
        help=f'message indices of the reference disparity/depth topic to draw '
        f'(default: {DEFAULT_FRAMES} evenly spaced; negative counts from the end)',
    )
    parser.add_argument('--rerun', metavar='FILE.rrd', help='also write the content as a Rerun recording')
    parser.add_argument('--live', action='store_true', help='record live topics instead of reading a bag')
    parser.add_argument('--duration', type=float, default=10.0, help='--live: seconds to record (default 10)')
    parser.add_argument(
        '--topics',
        nargs='+',
        metavar='T',
        help=f'--live: topics to record (default: all seen); the duration starts once all are '
        f'discovered (at most {LIVE_DISCOVERY_S:g} s)',
    )
    parser.add_argument(
        '--max-dt-ms',
        type=float,
        default=20.0,
        help='stamp tolerance matching estimate to ground-truth poses [ms] (default 20)',
    )
    parser.add_argument(
        '--diagnostics',
        default='default',
        metavar='default|all|KEY,...',
        help='diagnostic keys that get a panel: default = the ones that vary among the timings '
        '(total_ms, the stages), counts (features, tracked, inliers_*), rig_* self-check, '
        'disparity_offset_px, last/mean_processing_ms, rate_hz; all = every key; or a list of keys. '
        'Every key is in the status\'s table and CSV either way',
    )
    parser.add_argument('--ascii-ply', action='store_true', help='write PLY as ASCII instead of binary')
    parser.add_argument('--no-progress', action='store_true', help='no progress bars')


def run(args: argparse.Namespace) -> int:
    """Build the report of a bag (or of a live recording) and print a one-line summary."""
    started = time.monotonic()
    progress = not args.no_progress
    if args.live == bool(args.bags):
        raise ParameterError('give either BAG(s) or --live (with --duration S), not both or neither')
    if args.live and not args.duration > 0:
        raise ParameterError(f'--duration {args.duration}: must be > 0 s')
    if not args.max_dt_ms >= 0:
        raise ParameterError(f'--max-dt-ms {args.max_dt_ms}: must be >= 0 ms')
    diagnostics = parse_diagnostics(getattr(args, 'diagnostics', 'default'))
    if args.rerun:
        from mvg_ros.report.rerun_export import check_available

        check_available()
        if Path(args.rerun).is_dir():
            raise ParameterError(f'--rerun {args.rerun}: is a directory; give a file name (FILE.rrd)')
    check_out(Path(args.out))  # before the work, not only when installing the finished report
    with tempfile.TemporaryDirectory(prefix='mvg_ros_inspect_') as tmpdir:
        bags = [Path(b) for b in args.bags] or [Path(tmpdir) / 'live']
        if args.live:
            record_live(bags[0], args.duration, args.topics, progress=progress)
        report = build_report(bags, frames=args.frames, max_dt_ms=args.max_dt_ms, progress=progress)
        check_diagnostics(report, diagnostics)
        files = write_report(
            report,
            args.out,
            rerun=args.rerun,
            ascii_ply=args.ascii_ply,
            progress=progress,
            diagnostics=diagnostics,
        )
    shown = [s for s in SECTIONS if s not in report.missing]
    msgs = sum(r.count for r in report.topics.values())
    extra = f' + {args.rerun}' if args.rerun else ''
    print(
        f'inspect: {len(report.topics)} topics, {msgs} messages -> {Path(args.out) / "index.html"}{extra} '
        f'({len(files)} files; sections: {" ".join(shown)}) '
        f'topics={len(report.topics)} messages={msgs} '
        f'files={len(files)} seconds={time.monotonic() - started:.1f}'
    )
    return 0
