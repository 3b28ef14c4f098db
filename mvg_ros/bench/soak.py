"""`mvg-ros bench soak --frames N`: the full graph over a synthetic bag in a loop; memory and frame counts.

The graph is the one ``mvg-ros run BAG --nodes stereo,odometry`` builds (its allocator settings too,
:func:`mvg_ros.ros.memory.keep_big_buffers`; :class:`GraphRunner`:
``stereo_node`` and ``stereo_odometry_node`` with the GTSAM backend inline, lockstep, sim time),
started once and fed ``--frames`` frames. The input is a synthetic bag (``mvg-ros synth``, scene
``--scene``, trajectory ``loop``: one closed lap in ``--loop-frames`` frames) written into a
temporary directory and read once; it is played again and again, each lap's stamps shifted by
the lap's duration (the CDR header stamps are patched in place), so time runs forward and the
camera keeps driving round the same lap: the odometry never resets, the backend keeps sliding.

Every output is subscribed by the recorder, so every output is computed (disparity, depth,
colour view, points2, odom, odom_optimized, paths, features/image) and serialised; the recorder
counts them instead of writing them to disk (10,000 frames of clouds would be ~25 GB), unless
``--out BAG`` is given (then only the per-frame topics without images/clouds are written).

Printed: a line every ``--report-every`` frames with the resident memory (``VmRSS``), and at the
end ``frames_in=<n> frames_out=<n> rss_growth_mb=<float>``. ``frames_in`` = stereo pairs fed;
``frames_out`` = the smallest per-frame output count over disparity, points2, odom and
odom_optimized (each must equal frames_in: one output per pair, nothing lost);
``rss_growth_mb`` = resident memory at the end minus at the start of the loop (graph built, no
frame fed yet). ``rss_after_warmup_mb`` (after the first ``--warmup`` frames: OpenCV, GTSAM and
the path reach their working size) is printed too, with the growth from there.
"""

from __future__ import annotations

import argparse
import shutil
import struct
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

__all__ = ['add_arguments', 'run', 'rss_mb', 'CountingWriter', 'PER_FRAME_TOPICS']

#: outputs the graph publishes once per synchronised pair (namespace /stereo)
PER_FRAME_TOPICS = ('/stereo/disparity', '/stereo/points2', '/stereo/odom', '/stereo/odom_optimized')
#: recorded into --out (small, per frame): images and clouds are only counted
_WRITTEN = ('/stereo/odom', '/stereo/odom_optimized', '/diagnostics')
_STAMP = struct.Struct('<iI')  # std_msgs/Header stamp (sec, nanosec) right after the 4-byte CDR header


def rss_mb(trim: bool = False) -> float:
    """Resident set size of this process in MB (VmRSS from /proc; peak RSS where /proc is absent).

    ``trim``: first return the C heap's free memory to the system (glibc ``malloc_trim``), so the
    figure is the memory in use rather than what the allocator keeps for reuse.
    """
    if trim:
        import ctypes
        import ctypes.util

        try:
            ctypes.CDLL(ctypes.util.find_library('c') or 'libc.so.6').malloc_trim(0)
        except (OSError, AttributeError):
            pass
    try:
        with open('/proc/self/status', encoding='ascii') as f:
            for line in f:
                if line.startswith('VmRSS:'):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class CountingWriter:
    """Stands in for a BagWriter: counts messages and bytes per topic; writes some to ``inner``."""

    def __init__(self, inner: Any = None, written: tuple[str, ...] = ()) -> None:
        self.counts: Counter[str] = Counter()
        self.bytes = 0
        self._inner = inner
        self._written = set(written)

    def write_raw(self, topic: str, msgtype: str, data: bytes, stamp_ns: int) -> None:
        """Count one recorded message (and write it on when its topic is one of ``written``)."""
        self.counts[topic] += 1
        self.bytes += len(data)
        if self._inner is not None and topic in self._written:
            self._inner.write_raw(topic, msgtype, data, stamp_ns)


def _restamp(data: bytes, stamp_ns: int) -> bytes:
    """The CDR message with its header stamp replaced (every input type starts with std_msgs/Header)."""
    if data[1] != 1:  # encapsulation kind: 0x0001 = CDR little-endian
        raise ValueError('soak: only little-endian CDR can be restamped')
    sec, nanosec = divmod(stamp_ns, 1_000_000_000)
    return data[:4] + _STAMP.pack(sec, nanosec) + data[12:]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `mvg-ros bench soak`."""
    parser.add_argument('--frames', type=int, default=2000, help='stereo pairs to feed (default %(default)s)')
    parser.add_argument('--width', type=int, default=320, help='image width px (default %(default)s)')
    parser.add_argument('--height', type=int, default=240, help='image height px (default %(default)s)')
    parser.add_argument('--scene', default='corridor', help='synthetic scene (default %(default)s)')
    parser.add_argument(
        '--loop-frames', type=int, default=400, help='frames of one lap of the loop bag (default %(default)s)'
    )
    parser.add_argument('--warmup', type=int, default=200, help='frames before rss_after_warmup_mb')
    parser.add_argument('--report-every', type=int, default=1000, help='frames between memory lines')
    parser.add_argument('--out', metavar='BAG', help='also write odom, odom_optimized and /diagnostics here')
    parser.add_argument(
        '--trim',
        action='store_true',
        help='malloc_trim before each memory reading: memory in use, not what the C allocator keeps',
    )
    parser.add_argument(
        '--param',
        action='append',
        default=[],
        metavar='NAME=VALUE',
        help='a node parameter for both nodes (YAML value), e.g. path_max_poses=100',
    )


def run(args: argparse.Namespace) -> int:
    """Build the graph, feed the loop, print memory lines and the closing counts; 0 if nothing was lost."""
    import yaml

    from mvg_ros.bag.io import BagWriter, bag_topics, deserialize, read_messages
    from mvg_ros.bag.runner import LOCKSTEP_PARAMETERS, GraphRunner
    from mvg_ros.bag.synth_bag import write_bag
    from mvg_ros.core.synth import SynthConfig
    from mvg_ros.errors import ParameterError
    from mvg_ros.ros.convert import stamp_to_ns
    from mvg_ros.ros.memory import keep_big_buffers
    from mvg_ros.topics import LEFT_CAMERA_INFO, LEFT_IMAGE_RECT, RIGHT_CAMERA_INFO, RIGHT_IMAGE_RECT

    if args.frames < 1 or args.loop_frames < 10 or args.report_every < 1 or args.warmup < 0:
        raise ParameterError('need --frames >= 1, --loop-frames >= 10, --report-every >= 1, --warmup >= 0')
    inputs = (LEFT_IMAGE_RECT, RIGHT_IMAGE_RECT, LEFT_CAMERA_INFO, RIGHT_CAMERA_INFO)
    workdir = Path(tempfile.mkdtemp(prefix='mvg_soak_'))
    out_writer = None
    runner = None
    try:
        config = SynthConfig(
            scene=args.scene, trajectory='loop', frames=args.loop_frames, width=args.width, height=args.height
        )
        t0 = time.monotonic()
        seq = write_bag(workdir / 'loop', config, progress=False)
        types = {t: msgtype for t, (msgtype, _) in bag_topics(workdir / 'loop').items() if t in inputs}
        lap = [(m.topic, m.data, m.stamp_ns) for m in read_messages(workdir / 'loop', topics=inputs)]
        first = [topic for topic, _, stamp_ns in lap if stamp_ns == lap[0][2]]
        if sorted(first) != sorted(inputs):
            raise ParameterError(f'soak: the loop bag\'s first frame has {first}, expected {list(inputs)}')
        completes = first[-1]  # the message that completes a frame's set (log-time order)
        period_ns = round(1e9 / config.rate_hz)
        lap_ns = period_ns * args.loop_frames
        check = deserialize(_restamp(lap[0][1], lap[0][2] + lap_ns), types[lap[0][0]])
        assert stamp_to_ns(check.header.stamp) == lap[0][2] + lap_ns, 'CDR header stamp not where expected'
        print(
            f'soak: {config.scene} loop, {args.loop_frames} frames per lap ({args.width}x{args.height}, '
            f'{lap_ns / 1e9:g} s, {seq.trajectory.speed_mps / config.rate_hz:.3f} m per frame), '
            f'rendered in {time.monotonic() - t0:.1f} s; graph stereo,odometry '
            f'(backend gtsam, inline), {args.frames} frames'
            + ''.join(f', {p}' for p in args.param),
            flush=True,
        )
        if args.out:
            out_writer = BagWriter(args.out, keep_partial=True).__enter__()
        writer = CountingWriter(out_writer, _WRITTEN)
        keep_big_buffers()  # the allocator settings of `mvg-ros run` (mvg_ros/ros/memory.py)
        nodes = ['stereo', 'odometry']
        params = dict(LOCKSTEP_PARAMETERS)
        for item in args.param:
            name, sep, value = item.partition('=')
            if not sep or not name:
                raise ParameterError(f'--param {item!r}: expected NAME=VALUE')
            params[name] = yaml.safe_load(value)
        runner = GraphRunner(writer, nodes, types, extra_parameters=params)
        rss_start = rss_mb(args.trim)
        print(f'soak: frames=0 rss_mb={rss_start:.1f} (graph built)', flush=True)
        rss_warm = rss_start
        fed = 0
        start = time.monotonic()
        k = 0
        last_ns = 0
        while fed < args.frames:
            topic, data, stamp_ns = lap[k % len(lap)]
            shift = (k // len(lap)) * lap_ns
            last_ns = stamp_ns + shift
            runner.feed(topic, _restamp(data, last_ns) if shift else data, last_ns)
            k += 1
            if topic == completes:
                fed += 1
                if fed == args.warmup:
                    rss_warm = rss_mb(args.trim)
                if fed % args.report_every == 0 or fed == args.warmup:
                    wall = time.monotonic() - start
                    print(
                        f'soak: frames={fed} rss_mb={rss_mb(args.trim):.1f} wall_s={wall:.1f} '
                        f'fps={fed / wall:.2f} odom={writer.counts["/stereo/odom"]}',
                        flush=True,
                    )
        for step in range(1, 11):  # 1 s of sim time: the last diagnostics and backend results
            runner.advance_clock(last_ns + step * 100_000_000)
        wall = time.monotonic() - start
        rss_end = rss_mb(args.trim)
        lost = sum(runner.graph.lost.values()) if runner.graph is not None else 0
        counts = {topic: writer.counts[topic] for topic in PER_FRAME_TOPICS}
        frames_out = min(counts.values())
        print(
            'soak: outputs ' + ' '.join(f'{t.rsplit("/", 1)[-1]}={n}' for t, n in counts.items())
            + f' lockstep_lost={lost} recorded_mb={writer.bytes / 1e6:.0f} wall_s={wall:.1f} '
            f'fps={fed / wall:.2f} rss_start_mb={rss_start:.1f} rss_after_warmup_mb={rss_warm:.1f} '
            f'rss_end_mb={rss_end:.1f} growth_after_warmup_mb={rss_end - rss_warm:.1f}',
        )
        print(f'frames_in={fed} frames_out={frames_out} rss_growth_mb={rss_end - rss_start:.1f}')
        return 0 if frames_out == fed and lost == 0 else 1
    finally:
        if runner is not None:
            runner.close()
        if out_writer is not None:
            out_writer.__exit__(None, None, None)
        shutil.rmtree(workdir, ignore_errors=True)
        sys.stdout.flush()
