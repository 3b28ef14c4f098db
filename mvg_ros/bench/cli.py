"""`mvg-ros bench NAME [options]`: dispatch to mvg_ros.bench.NAME (add_arguments and run).

Only the chosen benchmark's module is imported, so one benchmark's dependencies never stop
another from running.
"""

from __future__ import annotations

import argparse
import importlib

BENCHES = {
    'convert': 'image / point-cloud message conversion against a plain bytes copy',
    'synth': 'rendering one synthetic stereo frame with ground truth',
    'stereo': 'disparity node (real messages and sync) against raw OpenCV on the same frames',
    'batch': 'the same small corpus through mvg-ros batch on 1 and on 2 Dask workers (speed-up)',
    'accuracy': 'bags with truth through the odometry node: ATE, drift and rotational drift of odom and '
    'odom_optimized, their ratios and means',
    'backend': 'smart-stereo fixed-lag backend update per keyframe against plain LM on the same window',
    'drift': 'a kilometre of KITTI-size synthetic street with exact truth through the odometry node: '
    'KITTI drift of odom and odom_optimized over 100-800 m (--rig-error DEG: a yawed right camera too)',
    'graph': 'KITTI-size frames through stereo_node (with clouds), odometry and backend: per-stage cost, '
    'transport floors, realtime_factor',
    'view': 'Foxglove WebSocket forwarding (MB/s) to a real client against a plain bytes copy',
    'odometry': 'VO frontend per stage on KITTI-size and 640x480 frames, the odometry node against it, '
    'and (--graph) the whole replay graph against real time',
    'soak': 'stereo, odometry and GTSAM backend over a synthetic loop of N frames: memory, frames lost',
    'targets': 'stereo calibration against plain OpenCV, and target pose on a landing approach (tracker, '
    'whole-image search, planar_target_node) on rendered views with exact truth',
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Take the benchmark name; its own options are parsed by its module in run()."""
    choices_help = '; '.join(f'{name}: {text}' for name, text in BENCHES.items())
    parser.add_argument('bench', choices=sorted(BENCHES), help=choices_help)
    parser.add_argument('options', nargs=argparse.REMAINDER, help='options of that benchmark (NAME --help)')


def run(args: argparse.Namespace) -> int:
    """Parse the chosen benchmark's options and run it."""
    module = importlib.import_module(f'mvg_ros.bench.{args.bench}')
    parser = argparse.ArgumentParser(prog=f'mvg-ros bench {args.bench}', description=BENCHES[args.bench])
    module.add_arguments(parser)
    return int(module.run(parser.parse_args(args.options)) or 0)
