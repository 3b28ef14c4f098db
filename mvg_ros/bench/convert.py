"""`mvg-ros bench convert`: message conversion against a plain bytes copy of the same buffer.

For each case it times, in one run and interleaved, ``to_msg`` (array -> rclpy message),
``from_msg`` (message -> array, what a subscriber calls) and ``bytes_copy`` (``bytes(msg.data)``,
one plain copy of the message's buffer), repeats ``--repeat`` times and takes the median of each.
Printed ratios: ``to_ratio = to_msg / bytes_copy``, ``from_ratio = from_msg / bytes_copy`` and
``ratio`` = the worse (larger) of the two. Goal (issue 2): every ratio <= 3 for its three cases
(mono8 640x480, bgr8 1241x376, 307,200-point xyzrgb cloud in stereo_image_proc's default padded
layout); a fourth line shows the unpadded cloud layout (``avoid_point_cloud_padding``) for reference.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np

GOAL_RATIO = 3.0
ISSUE_CASES = 3  # the first three cases are the issue's; the rest are extra lines


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `mvg-ros bench convert`."""
    parser.add_argument('--repeat', type=int, default=31, help='timed repetitions per case (median printed)')


def _cases() -> list[tuple[str, Callable[[], Any], Callable[[Any], Any]]]:
    from mvg_ros.ros import convert

    rng = np.random.default_rng(0)
    mono = rng.integers(0, 256, (480, 640), dtype=np.uint8)
    bgr = rng.integers(0, 256, (376, 1241, 3), dtype=np.uint8)
    xyz = rng.normal(0.0, 5.0, (480, 640, 3)).astype(np.float32)
    xyz[rng.random((480, 640)) < 0.2] = np.nan  # a fifth invalid, as a disparity map has
    rgb = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    stamp_ns = 1_700_000_000_000_000_000
    return [
        ('image mono8 640x480', lambda: convert.array_to_image(mono, 'mono8', stamp_ns, 'cam'),
         convert.image_to_array),
        ('image bgr8 1241x376', lambda: convert.array_to_image(bgr, 'bgr8', stamp_ns, 'cam'),
         convert.image_to_array),
        ('cloud xyzrgb 307200 points (640x480, padded 32 B/pt)',
         lambda: convert.points_to_cloud(xyz, stamp_ns, 'cam', rgb=rgb, pad=True), convert.cloud_to_points),
        ('cloud xyzrgb 307200 points (640x480, unpadded 16 B/pt)',
         lambda: convert.points_to_cloud(xyz, stamp_ns, 'cam', rgb=rgb, pad=False), convert.cloud_to_points),
    ]


def _time_ms(fn: Callable[..., Any], *args: Any) -> float:
    t0 = time.perf_counter_ns()
    fn(*args)
    return (time.perf_counter_ns() - t0) / 1e6


def run(args: argparse.Namespace) -> int:
    """Print one line per case, ending in to_ratio=, from_ratio=, ratio= (the worse of the two)."""
    from tqdm import tqdm

    repeat = max(3, int(args.repeat))
    cases = _cases()
    ratios = []
    lines = []
    for name, to_msg, from_msg in tqdm(cases, desc='bench convert', unit='case', leave=False):
        msg = to_msg()
        from_msg(msg)  # warm-up
        to_t, from_t, copy_t = [], [], []
        for _ in range(repeat):
            to_t.append(_time_ms(to_msg))
            from_t.append(_time_ms(from_msg, msg))
            copy_t.append(_time_ms(bytes, msg.data))
        to_ms, from_ms, copy_ms = (statistics.median(t) for t in (to_t, from_t, copy_t))
        to_ratio, from_ratio = to_ms / copy_ms, from_ms / copy_ms
        ratio = max(to_ratio, from_ratio)
        ratios.append(ratio)
        lines.append(
            f'{name} ({len(msg.data) / 1e6:.2f} MB): to_msg {to_ms:.3f} ms from_msg {from_ms:.3f} ms '
            f'bytes_copy {copy_ms:.3f} ms (median of {repeat}) to_ratio={to_ratio:.2f} '
            f'from_ratio={from_ratio:.2f} ratio={ratio:.2f}'
        )
    for line in lines:
        print(line)
    issue_worst = max(ratios[:ISSUE_CASES])
    met = 'true' if issue_worst <= GOAL_RATIO else 'false'
    worst = max(ratios)
    print(
        f'summary: worst ratio of the {ISSUE_CASES} issue cases {issue_worst:.2f} (goal <= {GOAL_RATIO:g}), '
        f'all {len(cases)} lines {worst:.2f}: issue_ratio={issue_worst:.2f} goal_met={met} ratio={worst:.2f}'
    )
    return 0
