"""`mvg-ros bench drift`: a kilometre of synthetic street with exact truth through the odometry node.

Renders, into a temporary folder, a seeded KITTI-size drive (1241x376, fx 718 px, baseline 0.54 m,
10 Hz, ``--speed`` m/s round the street scene's block: four 90 deg left turns of 8 m radius per
226 m lap, exposure changing by +-10 % every 6 s, sensor noise 1 grey level) of ``--km`` km,
replays it through ``stereo_odometry_node`` with its defaults (``mvg-ros run``, lockstep, backend
inline) and prints, for ``odom`` and ``odom_optimized``, the KITTI metric over 100-800 m segments
(translation % and deg/m, mean over every segment of those lengths starting at every 10th frame,
as the KITTI devkit), one line each ending in ``topic=<name> drift_pct=<float> rot_deg_per_m=<float>``.
``--rig-error DEG`` repeats the drive with the right camera yawed by DEG about its vertical axis
(not told to the camera_info: a rig whose calibration is off). The ground truth is exact, so what
is printed is the odometry's error alone, not a ground truth's.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

from mvg_ros.core.metrics import KITTI_LENGTHS_M

__all__ = ['add_arguments', 'run']

WIDTH, HEIGHT, FX, BASELINE_M, RATE_HZ = 1241, 376, 718.0, 0.54, 10.0
TOPICS = ('/stereo/odom', '/stereo/odom_optimized')


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of the drift benchmark."""
    parser.add_argument('--km', type=float, default=1.0, help='drive length, km (default %(default)s)')
    parser.add_argument('--speed', type=float, default=10.0, help='m/s (default %(default)s)')
    parser.add_argument('--seed', type=int, default=11, help='scene and noise seed (default %(default)s)')
    parser.add_argument('--rig-error', type=float, default=None, metavar='DEG',
                        help='also drive with the right camera yawed by DEG (not in camera_info)')
    parser.add_argument('--params', default=None, metavar='FILE.yaml',
                        help='ROS 2 parameter file for the node (default: its defaults)')
    parser.add_argument('--keep', default=None, metavar='DIR',
                        help='keep the rendered bags and the recordings in DIR (default: a temporary folder)')
    parser.add_argument('--no-progress', action='store_true', help='no progress bars')


def _drive(args: argparse.Namespace, workdir: Path, yaw_deg: float) -> None:
    from mvg_ros.bag.evaluation import T_BASE_OPTICAL, read_trajectory_topic
    from mvg_ros.bag.runner import run_bag
    from mvg_ros.bag.synth_bag import write_bag
    from mvg_ros.core.metrics import associate, kitti_drift, path_length_m
    from mvg_ros.core.synth import SynthConfig

    frames = int(round(args.km * 1000.0 / args.speed * RATE_HZ)) + 1
    config = SynthConfig(
        scene='street', trajectory='loop', frames=frames, width=WIDTH, height=HEIGHT, rate_hz=RATE_HZ,
        seed=args.seed, exposure=0.1, fx=FX, baseline_m=BASELINE_M, speed_mps=args.speed,
        right_rotation_deg=(0.0, -yaw_deg, 0.0),
    )
    tag = f'yaw{yaw_deg:g}' if yaw_deg else 'exact'
    bag, out = workdir / f'drive_{tag}', workdir / f'result_{tag}'
    t0 = time.perf_counter()
    write_bag(bag, config, progress=not args.no_progress)
    t_render = time.perf_counter() - t0
    t0 = time.perf_counter()
    summary = run_bag(bag, out, 'odometry', params_file=args.params, progress=not args.no_progress,
                      exclude=('/stereo/features/image',))
    t_run = time.perf_counter() - t0
    gst, gT, _, _ = read_trajectory_topic(bag, '/ground_truth/odom')
    rig = f'right camera yawed {yaw_deg:g} deg' if yaw_deg else 'exact rig'
    print(f'drift: {frames} frames, {path_length_m(gT):.0f} m, {rig}; rendered in {t_render:.0f} s, '
          f'replayed in {t_run:.0f} s (lost={sum(summary.lost.values())})', flush=True)
    for topic in TOPICS:
        st, T, _, _ = read_trajectory_topic(out, topic)
        ie, ig = associate(st, gst, 10_000_000)
        d = kitti_drift(gT[ig], T[ie] @ T_BASE_OPTICAL, KITTI_LENGTHS_M)  # base_link -> the optical axes
        print(f'drift: {rig} segments={d.segments} lengths_m=100..800 topic={topic} '
              f'drift_pct={d.translation_pct:.4f} rot_deg_per_m={d.rotation_deg_per_m:.5f}', flush=True)


def run(args: argparse.Namespace) -> int:
    """Render, replay and score the drive (and the yawed one); 0 when every run finished."""
    from mvg_ros.errors import ParameterError

    if not (args.km > 0 and args.speed > 0):
        raise ParameterError(f'--km {args.km} and --speed {args.speed} must be > 0')
    if args.km * 1000 < KITTI_LENGTHS_M[-1]:
        raise ParameterError(f'--km {args.km}: the KITTI metric needs segments up to 800 m; give --km >= 0.8')
    workdir = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix='mvg_drift_'))
    workdir.mkdir(parents=True, exist_ok=True)
    try:
        _drive(args, workdir, 0.0)
        if args.rig_error:
            _drive(args, workdir, float(args.rig_error))
    finally:
        if not args.keep:
            shutil.rmtree(workdir, ignore_errors=True)
    return 0
