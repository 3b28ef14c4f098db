"""`mvg-ros bench synth`: time to render one stereo frame with ground truth (default 640x480).

One line per scene: median over ``--repeat`` frames of a hand-held sequence of the time of
``Sequence_.frame`` (left + right image, disparity, depth of both cameras, non-occlusion mask,
pose), with sensor noise on. Two ratios, both measured in the same run:

- ``ratio`` = ms / goal_ms (the issue's budget, 100 ms on the project's 2-core machine);
- ``ratio_numpy`` = ms / numpy_ref_ms, where numpy_ref_ms is the time of 100 element-wise float32
  operations on one image of the same size, so the figure travels between machines.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from mvg_ros.core.synth import SCENES, make_sequence
from mvg_ros.errors import ParameterError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of the synth benchmark."""
    parser.add_argument('--width', type=int, default=640, help='image width px (default %(default)s)')
    parser.add_argument('--height', type=int, default=480, help='image height px (default %(default)s)')
    parser.add_argument(
        '--repeat', '--repeats', dest='repeat', type=int, default=15,
        help='frames timed per scene (%(default)s; --repeats is the old spelling)',
    )
    parser.add_argument('--encoding', default='mono8', help='mono8 or bgr8 (default %(default)s)')
    parser.add_argument('--goal-ms', type=float, default=100.0, help='budget per frame (default %(default)s)')


def _numpy_ref_ms(width: int, height: int) -> float:
    """Median time of 100 element-wise float32 operations on a (height, width) image."""
    a = np.random.default_rng(0).random((height, width), dtype=np.float32)
    b = np.empty_like(a)
    times = []
    for _ in range(7):
        t0 = time.perf_counter()
        for _ in range(50):
            np.multiply(a, np.float32(1.0001), out=b)
            np.add(b, np.float32(0.5), out=b)
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3


def run(args: argparse.Namespace) -> int:
    """Print one timing line per scene and a summary line."""
    if args.repeat < 1:
        raise ParameterError(f'--repeat {args.repeat}: must be >= 1 frame')
    ref = _numpy_ref_ms(args.width, args.height)
    all_ms = []
    for scene in SCENES:
        seq = make_sequence(scene=scene, trajectory='handheld', frames=args.repeat + 1, width=args.width,
                            height=args.height, encoding=args.encoding, noise_sigma=1.0, exposure=0.05)
        seq.frame(0)  # warm-up
        times = []
        for i in range(1, args.repeat + 1):
            t0 = time.perf_counter()
            seq.frame(i)
            times.append(time.perf_counter() - t0)
        ms = statistics.median(times) * 1e3
        all_ms.append(ms)
        print(
            f'synth {scene} {args.width}x{args.height} {args.encoding}: {ms:.1f} ms per stereo frame with '
            f'ground truth (median of {args.repeat}), goal {args.goal_ms:g} ms '
            f'scene={scene} ms={ms:.2f} goal_ms={args.goal_ms:g} numpy_ref_ms={ref:.3f} '
            f'ratio={ms / args.goal_ms:.3f} ratio_numpy={ms / ref:.1f}'
        )
    worst = max(all_ms)
    print(
        f'synth all scenes: slowest {worst:.1f} ms per frame (goal {args.goal_ms:g} ms) '
        f'ms={worst:.2f} goal_ms={args.goal_ms:g} ratio={worst / args.goal_ms:.3f} '
        f'ratio_numpy={worst / ref:.1f}'
    )
    return 0
