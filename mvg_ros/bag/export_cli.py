"""`mvg-ros export BAG --format tum|kitti [--topic T] --out FILE`: a trajectory topic as text.

Both formats hold camera poses (z forward, x right, y down: TUM's and KITTI's ground truth).
With ``--frame camera`` (the default) a trajectory whose child frame is a REP-105 body frame
(``base_link``: x forward, y left, z up, as the odometry node publishes) is turned into the pose of
the camera optical frame at the body origin (``T @ T_base_optical``, rotation only, as `mvg-ros
eval` does); ``--frame recorded`` writes the poses as recorded (frame_id -> child_frame_id).
TUM: ``t[s] x y z qx qy qz qw`` per pose, header stamps. KITTI: 12 numbers (3x4 row-major) per
pose, relative to the first pose (``T_0^-1 T_k``), so that the file starts at the identity like
KITTI's ground truth (left camera in the first camera's frame). KITTI files carry no stamps:
``--times FILE`` also writes one stamp in seconds per line.
The output is written to a temporary file and renamed, so an error leaves nothing behind.
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

import numpy as np

from mvg_ros.bag.evaluation import BODY_FRAMES, T_BASE_OPTICAL, find_trajectory_topic, read_trajectory_topic
from mvg_ros.core.metrics import write_kitti, write_tum
from mvg_ros.errors import MvgError

__all__ = ['add_arguments', 'run']


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `mvg-ros export`."""
    parser.add_argument('bag', type=Path, metavar='BAG')
    parser.add_argument('--format', required=True, choices=('tum', 'kitti'), help='output text format')
    parser.add_argument(
        '--topic',
        default=None,
        help='Odometry/Path/PoseStamped topic (default: the only one outside /ground_truth/, or the '
        "odometry node's odom)",
    )
    parser.add_argument(
        '--frame',
        choices=('camera', 'recorded'),
        default='camera',
        help='camera: poses of the camera optical frame (a base_link trajectory is turned into it; '
        "the formats' convention); recorded: the child frame as recorded",
    )
    parser.add_argument('--out', required=True, type=Path, metavar='FILE', help='output text file')
    parser.add_argument('--times', type=Path, default=None, help='kitti format: also write stamps (s) here')
    parser.add_argument('--overwrite', action='store_true', help='replace existing output files')


def _atomic(path: Path, write: object) -> None:
    """Call write(tmp_path) then rename onto `path`; the temporary file is removed on error."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f'.{path.name}.', dir=path.parent)
    os.close(fd)
    try:
        write(Path(tmp))  # type: ignore[operator]
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def run(args: argparse.Namespace) -> int:
    """Export the trajectory; print one summary line."""
    if args.times is not None and args.format != 'kitti':
        raise MvgError('--times is only for --format kitti (TUM files carry their stamps)')
    for option, path in (('--out', args.out), ('--times', args.times)):
        if path is not None and path.is_dir():
            raise MvgError(f'{option} {path}: is a directory; give a file name')
        if path is not None and path.exists() and not args.overwrite:
            raise MvgError(f'{option} {path}: exists already; give --overwrite to replace it')
    topic, msgtype = find_trajectory_topic(args.bag, args.topic)
    stamps, T, frame, child = read_trajectory_topic(args.bag, topic, msgtype)
    written = child or '?'
    if args.frame == 'camera' and child in BODY_FRAMES:
        T = T @ T_BASE_OPTICAL
        written = f'{child} turned into the camera optical frame'
    if args.format == 'tum':
        _atomic(args.out, lambda p: write_tum(p, stamps, T))
    else:
        rel = np.linalg.inv(T[0]) @ T
        _atomic(args.out, lambda p: write_kitti(p, rel))
        if args.times is not None:
            text = ''.join(f'{s / 1e9:.9f}\n' for s in stamps)
            _atomic(args.times, lambda p: p.write_text(text))
    print(
        f'export {topic} ({frame or "?"} -> {written}): {len(T)} poses as {args.format} -> {args.out} '
        f'poses={len(T)} format={args.format}'
    )
    return 0
