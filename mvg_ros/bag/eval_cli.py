"""`mvg-ros eval RESULT_BAG [--gt BAG_OR_FILE]`: trajectory, disparity and timing metrics of a result bag.

The command: its options become :class:`mvg_ros.bag.evaluation.EvalOptions` for
:func:`~mvg_ros.bag.evaluation.evaluate`, whose report is printed as ``key=value`` text lines or
as one JSON object (``--json``). What is measured and how: :mod:`mvg_ros.bag.evaluation`.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from mvg_ros.bag.evaluation import (  # noqa: F401  (their old home; import them from mvg_ros.bag.evaluation)
    DISPLACEMENT_KEYS,
    ESSENTIAL_KEYS,
    ESSENTIAL_NAME,
    RELATIVE_POSE_TYPE,
    T_BASE_OPTICAL,
    TRAJECTORY_TYPES,
    EvalOptions,
    evaluate,
    find_trajectory_topic,
    ground_truth_label,
    parse_segments,
    per_length_keys,
    read_trajectory_topic,
)
from mvg_ros.jsonout import json_text
from mvg_ros.topics import DISPARITY, GT_ODOM

__all__ = ['add_arguments', 'options_from_args', 'run']


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `mvg-ros eval`."""
    parser.add_argument('bag', type=Path, metavar='RESULT_BAG')
    parser.add_argument(
        '--gt',
        type=Path,
        default=None,
        help='ground truth: a bag (its --gt-topic and /ground_truth/disparity) or a TUM/KITTI '
        'file (default: the result bag itself)',
    )
    parser.add_argument(
        '--topic',
        default=None,
        help='estimated trajectory topic (Odometry, Path or PoseStamped; default: the only one outside '
        "/ground_truth/, or the odometry node's odom, and then its odom_optimized too)",
    )
    parser.add_argument(
        '--gt-topic', default=GT_ODOM, help=f'ground-truth trajectory topic (default {GT_ODOM})'
    )
    parser.add_argument(
        '--disparity-topic',
        default=None,
        help=f'estimated stereo_msgs/DisparityImage topic (default {DISPARITY})',
    )
    parser.add_argument(
        '--essential-topic',
        default=None,
        help=f'relative poses T_prev_curr ({RELATIVE_POSE_TYPE}; default: the topic named '
        f'*{ESSENTIAL_NAME}*)',
    )
    parser.add_argument(
        '--mask',
        default=None,
        choices=('gt-valid', 'nonocc', 'all', 'disc'),
        help='disparity evaluation mask (default: nonocc if the ground truth has it, else gt-valid)',
    )
    parser.add_argument(
        '--tolerance-ms',
        type=float,
        default=10.0,
        help='max stamp difference for associating poses / disparities (default 10 ms)',
    )
    parser.add_argument('--sim3', action='store_true', help='Sim(3) alignment (scale too) instead of SE(3)')
    parser.add_argument(
        '--rpe-delta',
        type=float,
        default=None,
        help='RPE distance in m (default: the shortest drift segment length)',
    )
    parser.add_argument(
        '--segments',
        default=None,
        help='drift segment lengths in m, comma-separated (default: chosen from the GT path length)',
    )
    parser.add_argument('--json', action='store_true', help='print one JSON object instead of text lines')
    parser.add_argument('--no-progress', action='store_true', help='no progress bar (stderr)')


def options_from_args(args: argparse.Namespace) -> EvalOptions:
    """The :class:`EvalOptions` of parsed `mvg-ros eval` arguments."""
    return EvalOptions(
        gt=args.gt,
        topic=args.topic,
        gt_topic=args.gt_topic,
        disparity_topic=args.disparity_topic,
        essential_topic=args.essential_topic,
        mask=args.mask,
        tolerance_ms=args.tolerance_ms,
        sim3=args.sim3,
        rpe_delta=args.rpe_delta,
        segments=parse_segments(args.segments),
        progress=not args.no_progress,
    )


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return 'nan' if math.isnan(v) else f'{v:.6g}'
    if isinstance(v, list):
        return ','.join(_fmt(x) for x in v)
    return str(v)


def _line(title: str, d: dict[str, Any], keys: Iterable[str]) -> str:
    return f'{title}: ' + ' '.join(f'{k}={_fmt(d[k])}' for k in keys if k in d)


def _print_trajectory(t: dict, gt_label: str) -> None:
    """The text lines of one trajectory section (trajectory, ATE, RPE, drift, displacement, note)."""
    print(
        _line(
            f'trajectory {t["topic"]} vs {gt_label}',
            t,
            (
                'poses_matched',
                'poses_estimate',
                'poses_ground_truth',
                'tolerance_ms',
                'alignment',
                'scale',
                'gt_path_m',
            ),
        )
    )
    print(_line('ATE', t, ('ate_rmse_m', 'ate_mean_m', 'ate_median_m', 'ate_max_m')))
    print(
        _line(
            'RPE',
            t,
            (
                'rpe_delta_m',
                'rpe_pairs',
                'rpe_trans_rmse_m',
                'rpe_rot_rmse_deg',
                'rpe_trans_pct',
                'rpe_rot_deg_per_m',
            ),
        )
    )
    print(_line('drift', t, ('drift_lengths_m', 'drift_segments', 'drift_trans_pct', 'drift_rot_deg_per_m')))
    if per_length_keys(t):
        print(_line('drift per length', t, per_length_keys(t)))
    print(_line('displacement', t, DISPLACEMENT_KEYS))
    if 'note' in t:
        print(f'note: {t["note"]}')


def run(args: argparse.Namespace) -> int:
    """Evaluate the result bag; print text lines (key=value) or one JSON object."""
    options = options_from_args(args)
    report = evaluate(args.bag, options, timing=True)
    gt_path, skipped = report['ground_truth'], report['skipped']
    gt_label = ground_truth_label(args.bag, options)
    if args.json:
        print(json_text(report))
        return 0
    for key in ('trajectory', 'trajectory_optimized'):
        if key in report:
            _print_trajectory(report[key], gt_label)
    if 'essential' in report:
        e = report['essential']
        print(_line(f'essential {e["topic"]} vs {gt_label}', e, ESSENTIAL_KEYS))
        if 'note' in e:
            print(f'note: {e["note"]}')
    if 'disparity' in report:
        print(
            _line(
                f'disparity {report["disparity"]["disparity_topic"]}',
                report['disparity'],
                ('frames', 'mask', 'bad1_pct', 'bad2_pct', 'bad3_pct', 'epe_px', 'density_pct'),
            )
        )
    for note in skipped:
        print(f'note: {note}')
    for t, row in report['timing']['topics'].items():
        print(
            _line(
                f'timing {t}',
                row,
                ('count', 'rate_hz', 'latency_mean_ms', 'latency_p95_ms', 'latency_max_ms'),
            )
        )
    if report['timing'].get('input_frames') is not None:
        print(f'timing input {gt_path}: input_frames={report["timing"]["input_frames"]}')
    for name, kvs in report['timing'].get('diagnostics', {}).items():
        parts = []
        for k, v in kvs.items():
            parts.append(f'{k}={_fmt(v["last"])}')
            if k.endswith('_ms'):  # durations: also their mean and max over the bag
                parts.append(f'{k}_mean={_fmt(v["mean"])} {k}_max={_fmt(v["max"])}')
            if k.endswith('_hz'):  # the last sample covers only the last second (the tail after the bag)
                parts.append(f'{k}_median={_fmt(v["median"])} {k}_max={_fmt(v["max"])}')
        print(f'diagnostics {name}: ' + ' '.join(parts))
    return 0
