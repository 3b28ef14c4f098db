"""`mvg-ros bench graph`: KITTI-size frames through the whole graph, per stage, against real time.

**Input.** The KITTI excerpt (``--kitti DIR``, default ``../shared/data/kitti_odometry/sequences/
excerpt_a``, 1226x370, 51 frames at 10 Hz) converted with ``mvg-ros convert kitti``; without it
(or with ``--synthetic``) a synthetic street bag at 1241x376 with KITTI's intrinsics. Both come
from :func:`mvg_ros.bench.odometry._graph_bag`, the bag of ``bench odometry --graph``.

**Graphs.** Each is replayed through :func:`mvg_ros.bag.runner.run_bag`, exactly what
``mvg-ros run BAG --out OUT --nodes ...`` does (lockstep, every output recorded into an MCAP bag
in ``--workdir``): ``stereo_node`` with the ``compatible`` preset (disparity, depth, colour view and
the 14.5 MB ``points2`` cloud per frame), the same with the ``accuracy`` preset, and
``stereo_node`` (compatible) + ``stereo_odometry_node`` with its GTSAM backend, one callback at a
time (the default), with a thread per node (``--concurrent``: the same recording) and with the
odometry node in a process of its own (``--processes``: per topic the same recording; its stages
are not seen here, only this process's, and its start-up counts in ``startup_s``). ``--repeat``
rounds take the graphs in turn; every figure is the median over the rounds.

**Stages** (ms per frame, timed inside the run by wrapping the runner's own entry points; nested
time is counted once, in the innermost stage):

- ``compute <node>``: the node's subscription callbacks minus the publishes and takes inside
  them: sync, conversion of the inputs, matching, building the output messages;
- ``publish <topic>``: rclpy ``publish`` (the message converted to C, serialised, written to
  Fast DDS, which delivers in-process);
- ``take <subscriber>``: taking what was published from the subscriptions (the nodes' inputs
  deserialised into Python messages, the recorder's raw CDR copied into bytes);
- ``recorder canonical``: the recorder's canonical re-serialisation
  (:func:`mvg_ros.bag.fastwrite.canonical_pieces`: decode + encode of all but the big arrays);
- ``recorder write``: MCAP writing on the writer thread (file writes; overlaps the rest), and
  ``recorder wait``: the graph waiting for that thread (a full queue, the final flush);
- ``other``: the replay wall time minus the stages timed on the graph's thread: executor
  spins, lockstep bookkeeping, /clock, timers, and waiting for the nodes' callbacks (those of
  one step run on a worker thread each, their compute overlapping).

``realtime_factor`` = frames / replay wall time / 10 Hz, the replay timed from the first bag
message fed to the bag closed (start-up, i.e. creating the nodes and discovery, printed apart as
``startup_s``; ``wall_factor`` includes it).

**Floors**, measured the way ``bench stereo`` measures its transport floor: the ``floor`` graph
replays the same bag through a passthrough node (:class:`PassthroughNode`) with the stereo
node's four inputs and QoS that publishes, for each input set, prebuilt messages of exactly the
stereo node's output types and sizes (disparity, depth, disparity/image, points2) and does nothing
else; its publish / take / recorder stages are the least any node can pay for those outputs
here. Two more floors per round: ``copy floor`` (``bytes`` copy of one frame's recorded bytes)
and ``write floor`` (writing those bytes with a plain ``file.write`` into ``--workdir``).
Node compute is set against the core on the same frames (``raw_ms``: the matcher, plus
disparity -> cloud, without messages).
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import os
import shutil
import sys
import tempfile
import threading
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from mvg_ros.errors import ParameterError

__all__ = ['GRAPHS', 'PassthroughNode', 'StageClock', 'add_arguments', 'run']

RATE_HZ = 10.0
RECORDER = 'recorder'
#: (label, nodes, stereo preset, note)
GRAPHS: tuple[tuple[str, str, str, str], ...] = (
    ('stereo compatible', 'stereo', 'compatible', 'stereo_node with points2, every output recorded'),
    ('stereo accuracy', 'stereo', 'accuracy', 'stereo_node, accuracy preset, with points2'),
    ('stereo+odometry', 'stereo,odometry', 'compatible', 'stereo_node compatible + odometry + GTSAM backend'),
    ('stereo+odometry concurrent', 'stereo,odometry', 'compatible',
     'the same with a thread per node (mvg-ros run --concurrent)'),
    ('stereo+odometry processes', 'stereo,odometry', 'compatible',
     'the same, the odometry node in a process of its own (mvg-ros run --processes)'),
    ('floor', 'mvg_ros.bench.graph:PassthroughNode', 'compatible',
     "passthrough: stereo_node's inputs and output sizes, nothing computed"),
)


# --------------------------------------------------------------------------------- the floor node
class PassthroughNode:
    """Factory for the floor node (an rclpy Node subclass, made lazily so importing needs no rclpy)."""

    def __new__(cls, **kwargs: Any) -> Any:
        """An instance of the node class (rclpy Node keyword arguments)."""
        return _passthrough_class()(**kwargs)


@functools.cache
def _passthrough_class() -> type:
    from rclpy.node import Node
    from sensor_msgs.msg import Image, PointCloud2
    from stereo_msgs.msg import DisparityImage

    from mvg_ros.ros import convert
    from mvg_ros.ros.disparity_node import STEREO_INPUTS
    from mvg_ros.ros.stereo_common import StereoIOParams, qos_profile

    class _Passthrough(Node):
        """stereo_node's inputs (QoS included) and outputs (types, sizes, QoS); no sync policy, no work."""

        def __init__(self, **kwargs: Any) -> None:
            super().__init__('stereo_node', **kwargs)
            io = StereoIOParams()
            in_qos = qos_profile(io.input_qos_reliability, io.input_qos_history, io.input_qos_depth)
            out_qos = qos_profile(io.output_qos_reliability, io.output_qos_history, io.output_qos_depth)
            self.outputs = {
                'disparity': self.create_publisher(DisparityImage, 'disparity', out_qos),
                'depth': self.create_publisher(Image, 'depth', out_qos),
                'disparity/image': self.create_publisher(Image, 'disparity/image', out_qos),
                'points2': self.create_publisher(PointCloud2, 'points2', out_qos),
            }
            self.prebuilt: dict[str, Any] = {}
            self.sets: dict[tuple[int, int], dict[int, Any]] = {}
            for i, (topic, msg_type) in enumerate(STEREO_INPUTS):
                self.create_subscription(msg_type, topic, functools.partial(self.on_input, i), in_qos)

        def _build(self, width: int, height: int) -> None:
            zeros = np.zeros((height, width), np.float32)
            grey = np.zeros((height, width, 3), np.uint8)
            self.prebuilt = {
                'disparity': convert.disparity_to_msg(zeros, 0, '', 1.0, 1.0, 0.0, 63.0),
                'depth': convert.array_to_image(zeros, '32FC1', 0, ''),
                'disparity/image': convert.array_to_image(grey, 'bgr8', 0, ''),
                'points2': convert.points_to_cloud(np.zeros((height, width, 3), np.float32), 0, '', rgb=grey),
            }

        def on_input(self, index: int, msg: Any) -> None:
            key = (msg.header.stamp.sec, msg.header.stamp.nanosec)
            got = self.sets.setdefault(key, {})
            got[index] = msg
            if len(got) < len(STEREO_INPUTS):
                return
            del self.sets[key]
            left = got[0]
            if not self.prebuilt:
                self._build(left.width, left.height)
            for name, pub in self.outputs.items():
                out = self.prebuilt[name]
                header = out.image.header if name == 'disparity' else out.header
                header.stamp, header.frame_id = left.header.stamp, left.header.frame_id
                if name == 'disparity':
                    out.header.stamp, out.header.frame_id = left.header.stamp, left.header.frame_id
                pub.publish(out)

    return _Passthrough


# ----------------------------------------------------------------------------- stage accounting
class StageClock:
    """Exclusive wall time per stage, per thread (a nested stage's time is taken from its parent).

    Stages add up over threads in ``ms``; those on the graph's own thread also in ``main_ms``
    (the nodes' callbacks of one lockstep step run on worker threads, overlapping each other).
    """

    def __init__(self) -> None:
        self.ms: dict[str, float] = defaultdict(float)
        self.main_ms = 0.0
        self._local = threading.local()  # .stack: [label, start, time of nested stages] per thread
        self._lock = threading.Lock()
        self._thread = threading.get_ident()

    @contextlib.contextmanager
    def stage(self, label: str) -> Iterator[None]:
        """Time the block as ``label`` on the calling thread."""
        stack = self._local.__dict__.setdefault('stack', [])
        entry = [label, time.perf_counter(), 0.0]
        stack.append(entry)
        try:
            yield
        finally:
            stack.pop()
            total = (time.perf_counter() - entry[1]) * 1e3
            with self._lock:
                self.ms[label] += total - entry[2]
                if threading.get_ident() == self._thread:
                    self.main_ms += total - entry[2]
            if stack:
                stack[-1][2] += total

    def timed(self, label: str | Callable[..., str], fn: Callable[..., Any]) -> Callable[..., Any]:
        """``fn`` wrapped in :meth:`stage` (``label`` may be a function of the call's arguments)."""

        @functools.wraps(fn)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            with self.stage(label(*args, **kwargs) if callable(label) else label):
                return fn(*args, **kwargs)

        return wrapper


class _Probe:
    """Wraps the runner's entry points for one run_bag call; the stage times and replay marks."""

    def __init__(self) -> None:
        self.clock = StageClock()
        self.write_ms = 0.0  # on the writer thread
        self.first_feed = self.closed = 0.0
        self._lock = threading.Lock()

    @contextlib.contextmanager
    def installed(self) -> Iterator[None]:
        from mvg_ros.bag import fastwrite, io, runner

        clock = self.clock
        saved: list[tuple[Any, str, Any]] = []

        def patch(owner: Any, name: str, new: Any) -> None:
            saved.append((owner, name, getattr(owner, name)))
            setattr(owner, name, new)

        wrap_subscription = runner.LockstepGraph._wrap_subscription

        def wrap_sub(graph: Any, ib: Any) -> None:
            wrap_subscription(graph, ib)
            owner = RECORDER if ib.owner.endswith('mvg_ros_bag_recorder') else ib.owner
            if owner == RECORDER:  # its callback is recorder canonical + write, timed inside
                return
            ib.callback = clock.timed(f'compute {owner}', ib.callback)

        take = runner.LockstepGraph._take_available

        def take_each(graph: Any, inbound: Any = None) -> None:
            for ib in list(graph._inbound if inbound is None else inbound):
                owner = RECORDER if ib.owner.endswith('mvg_ros_bag_recorder') else ib.owner
                with clock.stage(f'take {owner}'):
                    take(graph, [ib])

        wrap_publisher = runner.LockstepGraph._wrap_publisher

        def wrap_pub(graph: Any, pub: Any, routes: Any) -> None:
            wrap_publisher(graph, pub, routes)
            handle = pub._Publisher__publisher  # the runner's _CountingHandle
            handle._inner = _TimedPublish(handle._inner, clock, f'publish {pub.topic_name}')

        feed = runner.GraphRunner.feed

        def timed_feed(graph_runner: Any, *args: Any) -> None:
            if not self.first_feed:
                self.first_feed = time.perf_counter()
            feed(graph_runner, *args)

        storage_write = fastwrite.PieceWriter.write

        def thread_write(writer: Any, *args: Any) -> None:
            t0 = time.perf_counter()
            try:
                storage_write(writer, *args)
            finally:
                with self._lock:
                    self.write_ms += (time.perf_counter() - t0) * 1e3

        close = io.BagWriter.close

        def timed_close(writer: Any) -> None:
            with clock.stage('recorder wait'):
                close(writer)
            self.closed = time.perf_counter()

        patch(runner.LockstepGraph, '_wrap_subscription', wrap_sub)
        patch(runner.LockstepGraph, '_take_available', take_each)
        patch(runner.LockstepGraph, '_wrap_publisher', wrap_pub)
        patch(runner.GraphRunner, 'feed', timed_feed)
        patch(io, 'canonical_pieces', clock.timed('recorder canonical', io.canonical_pieces))
        patch(fastwrite.PieceWriter, 'write', thread_write)
        patch(fastwrite.WriteBehind, 'put', clock.timed('recorder wait', fastwrite.WriteBehind.put))
        patch(fastwrite.WriteBehind, 'flush', clock.timed('recorder wait', fastwrite.WriteBehind.flush))
        patch(io.BagWriter, 'close', timed_close)
        try:
            yield
        finally:
            for owner, name, old in reversed(saved):
                setattr(owner, name, old)


class _TimedPublish:
    """Stands in for an rclpy publisher handle: times publish / publish_raw as one stage."""

    def __init__(self, inner: Any, clock: StageClock, label: str) -> None:
        self._inner, self._clock, self._label = inner, clock, label

    def __enter__(self) -> Any:
        return self._inner.__enter__()

    def __exit__(self, *exc: Any) -> Any:
        return self._inner.__exit__(*exc)

    def publish(self, msg: Any) -> None:
        with self._clock.stage(self._label):
            self._inner.publish(msg)

    def publish_raw(self, data: bytes) -> None:
        with self._clock.stage(self._label):
            self._inner.publish_raw(data)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)


# ------------------------------------------------------------------------------------- one round
def _params_file(workdir: Path, preset: str) -> Path:
    path = workdir / f'params_{preset}.yaml'
    path.write_text(f'/**/stereo_node:\n  ros__parameters:\n    preset: {preset}\n', encoding='utf-8')
    return path


def _run_graph(
    bag: Path,
    workdir: Path,
    nodes: str,
    preset: str | None,
    concurrent: bool = False,
    processes: bool = False,
) -> dict[str, Any]:
    """One replay of ``bag`` through ``nodes`` (run_bag) with the probe; stage ms, walls, sizes."""
    from mvg_ros.bag.runner import run_bag
    from mvg_ros.topics import LEFT_IMAGE_RECT

    out = workdir / 'out'
    probe = _Probe()
    start = time.perf_counter()
    with probe.installed():
        params = _params_file(workdir, preset) if preset else None
        if processes:
            from mvg_ros.bag.process_run import run_bag_processes

            summary = run_bag_processes(bag, out, nodes, params_file=params, progress=False)
        else:
            summary = run_bag(bag, out, nodes, params_file=params, progress=False, concurrent=concurrent)
    frames = summary.messages_in.get(LEFT_IMAGE_RECT, 0)
    recorded = sum(f.stat().st_size for f in out.rglob('*.mcap'))
    shutil.rmtree(out)
    replay_s = probe.closed - probe.first_feed
    stages = {k: v / frames for k, v in probe.clock.ms.items()}
    stages['recorder write'] = probe.write_ms / frames
    stages['other'] = (replay_s * 1e3 - probe.clock.main_ms) / frames
    return {
        'frames': frames,
        'replay_s': replay_s,
        'startup_s': probe.first_feed - start,
        'wall_s': probe.closed - start,
        'stages': stages,
        'recorded_mb': recorded / 1e6,
        'lost': sum(summary.lost.values()),
        'out': dict(summary.messages_out),
    }


def _plain_floors(workdir: Path, nbytes: int, frames: int) -> tuple[float, float]:
    """(ms to copy, ms to file.write) one frame's recorded bytes, over a whole recording's worth.

    ``frames`` buffers of ``nbytes`` are each copied (``bytearray(payload)``: fresh memory, as a
    take gets) and written to one file in ``workdir`` (as the recording is), then the file is removed.
    """
    payload = os.urandom(1 << 16) * max(1, nbytes >> 16)
    copy_ms, write_ms = [], []
    path = workdir / 'write_floor.bin'
    with path.open('wb') as f:
        for _ in range(frames):
            t0 = time.perf_counter()
            data = bytearray(payload)
            t1 = time.perf_counter()
            f.write(data)
            t2 = time.perf_counter()
            copy_ms.append((t1 - t0) * 1e3)
            write_ms.append((t2 - t1) * 1e3)
            del data
    path.unlink()
    return float(np.mean(copy_ms)), float(np.mean(write_ms))


def _raw_core_ms(bag: Path, preset: str, frames: int = 10) -> dict[str, float]:
    """The core on the bag's first frames: matcher ms and disparity -> cloud ms (medians)."""
    from mvg_ros.bag.io import deserialize, read_messages
    from mvg_ros.core.stereo import StereoMatcher, StereoParams
    from mvg_ros.ros import convert
    from mvg_ros.ros.point_cloud_node import CloudParams, make_cloud
    from mvg_ros.topics import LEFT_CAMERA_INFO, LEFT_IMAGE_RECT, RIGHT_CAMERA_INFO, RIGHT_IMAGE_RECT

    topics = [LEFT_IMAGE_RECT, RIGHT_IMAGE_RECT, LEFT_CAMERA_INFO, RIGHT_CAMERA_INFO]
    got: dict[str, list[Any]] = defaultdict(list)
    for msg in read_messages(bag, topics=topics):
        if len(got[msg.topic]) < frames:
            got[msg.topic].append(deserialize(msg.data, msg.msgtype))
    model = convert.camera_infos_to_model(got[LEFT_CAMERA_INFO][0], got[RIGHT_CAMERA_INFO][0])
    matcher = StereoMatcher(StereoParams.for_preset(preset))
    match_ms, cloud_ms = [], []
    for left_msg, right_msg in zip(got[LEFT_IMAGE_RECT], got[RIGHT_IMAGE_RECT], strict=True):
        left = convert.to_gray8(convert.image_to_array(left_msg), left_msg.encoding)
        right = convert.to_gray8(convert.image_to_array(right_msg), right_msg.encoding)
        t0 = time.perf_counter()
        disparity = matcher.compute(left, right)
        t1 = time.perf_counter()
        make_cloud(model, disparity, convert.to_rgb8(left, 'mono8'), 1, 'f', CloudParams())
        t2 = time.perf_counter()
        match_ms.append((t1 - t0) * 1e3)
        cloud_ms.append((t2 - t1) * 1e3)
    return {'match': float(np.median(match_ms)), 'cloud': float(np.median(cloud_ms))}


# ------------------------------------------------------------------------------------------ CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `mvg-ros bench graph`."""
    parser.add_argument('--repeat', type=int, default=3, help='rounds over the graphs (median; default 3)')
    parser.add_argument(
        '--graphs',
        default=','.join(g[0].replace(' ', '-') for g in GRAPHS),
        help='comma-separated graphs (default: all: %(default)s)',
    )
    parser.add_argument('--kitti', metavar='DIR', default=None, help='KITTI odometry sequence folder')
    parser.add_argument('--synthetic', action='store_true', help='a synthetic 1241x376 bag even with KITTI')
    parser.add_argument('--frames', type=int, default=None, help='synthetic bag: frames (default 50)')
    parser.add_argument(
        '--workdir', default=None, help='where the bag and the recordings go (default: a temporary directory)'
    )


def _median_stages(rounds: list[dict[str, Any]]) -> dict[str, float]:
    keys = sorted({k for r in rounds for k in r['stages']})
    return {k: float(np.median([r['stages'].get(k, 0.0) for r in rounds])) for k in keys}


def run(args: argparse.Namespace) -> int:
    """Replay the bag through each graph ``--repeat`` times; print the stage and summary lines."""
    from mvg_ros.bench.odometry import KITTI_SIZE, _find_kitti, _graph_bag
    from mvg_ros.ros.dds import default_to_loopback

    if args.repeat < 1:
        raise ParameterError('--repeat must be >= 1')
    wanted = [g.strip() for g in args.graphs.split(',') if g.strip()]
    names = {g[0].replace(' ', '-'): g for g in GRAPHS}
    for name in wanted:
        if name not in names:
            raise ParameterError(f'--graphs: unknown graph {name!r}; accepted: {", ".join(names)}')
    graphs = [names[n] for n in wanted]
    default_to_loopback()
    kitti = None if args.synthetic else _find_kitti(args.kitti)
    workdir = Path(args.workdir) if args.workdir else Path(tempfile.mkdtemp(prefix='mvg_bench_graph_'))
    workdir.mkdir(parents=True, exist_ok=True)
    load = os.getloadavg()
    print(
        f'bench graph: {os.cpu_count()} cores, load {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} at the start '
        f'load_1min={load[0]:.2f}'
    )
    results: dict[str, list[dict[str, Any]]] = defaultdict(list)
    floors: list[tuple[float, float]] = []
    raw: dict[str, list[dict[str, float]]] = defaultdict(list)
    try:
        bag, what = _graph_bag(kitti, args.frames, KITTI_SIZE, workdir)
        print(f'bench graph: input {what}, recordings in {workdir}')
        for _ in range(args.repeat):
            for label, nodes, preset, _ in graphs:
                concurrent, processes = label.endswith('concurrent'), label.endswith('processes')
                result = _run_graph(
                    bag, workdir, nodes, None if label == 'floor' else preset, concurrent, processes
                )
                results[label].append(result)
                if label == 'floor':
                    per_frame = int(result['recorded_mb'] * 1e6 / result['frames'])
                    floors.append(_plain_floors(workdir, per_frame, result['frames']))
            for preset in sorted({g[2] for g in graphs if g[0] != 'floor'}):
                raw[preset].append(_raw_core_ms(bag, preset))
    finally:
        if args.workdir is None:
            shutil.rmtree(workdir, ignore_errors=True)
    floor_stages = _median_stages(results['floor']) if results.get('floor') else {}
    factors = {}
    for label, nodes, preset, note in graphs:
        rounds = results[label]
        stages = _median_stages(rounds)
        frames = rounds[0]['frames']
        replay = float(np.median([r['replay_s'] for r in rounds]))
        startup = float(np.median([r['startup_s'] for r in rounds]))
        wall = float(np.median([r['wall_s'] for r in rounds]))
        factor = frames / replay / RATE_HZ
        factors[label] = factor
        for stage, ms in sorted(stages.items(), key=lambda kv: -kv[1]):
            floor = floor_stages.get(stage) if label != 'floor' else None
            extra = ''
            if floor:
                extra = f' floor {floor:.2f} ms ratio={ms / floor:.3f}'
            if stage.startswith('compute') and 'stereo_node' in stage and raw.get(preset):
                core = float(np.median([r['match'] + r['cloud'] for r in raw[preset]]))
                extra = f' (core matcher + cloud {core:.2f} ms) raw_ms={core:.3f} ratio={ms / core:.3f}'
            print(
                f'graph {label}: {stage:<36} {ms:7.2f} ms per frame{extra}  graph={label.replace(" ", "-")} '
                f'stage={stage.replace(" ", "_")} ms={ms:.3f}'
            )
        mb = float(np.median([r['recorded_mb'] for r in rounds]))
        lost = sum(r['lost'] for r in rounds)
        command = f'mvg-ros run BAG --out OUT --nodes {nodes}'
        if label != 'floor' and preset != 'compatible':
            command += f' --params P.yaml (stereo_node preset: {preset})'
        key = label.replace(' ', '-')
        print(
            f'graph {label} ({note}): {frames} frames, replay {replay:.2f} s '
            f'({1e3 * replay / frames:.1f} ms per frame), start-up {startup:.2f} s, {mb:.0f} MB recorded, '
            f'median of {len(rounds)}; {command}  graph={key} frames={frames} replay_s={replay:.3f} '
            f'startup_s={startup:.3f} wall_s={wall:.3f} recorded_mb={mb:.1f} lost={lost} '
            f'wall_factor={frames / wall / RATE_HZ:.3f} realtime_factor={factor:.3f}'
        )
    if floors:
        copy_ms = float(np.median([f[0] for f in floors]))
        write_ms = float(np.median([f[1] for f in floors]))
        mb = float(np.median([r['recorded_mb'] / r['frames'] for r in results['floor']]))
        print(
            f'floor: one frame of recorded bytes ({mb:.1f} MB): bytes copy {copy_ms:.2f} ms, plain '
            f'file.write {write_ms:.2f} ms into {workdir}  copy_floor_ms={copy_ms:.3f} '
            f'write_floor_ms={write_ms:.3f}'
        )
    load = os.getloadavg()
    text = ', '.join(f'{k} {v:.2f}' for k, v in factors.items())
    print(f'bench graph: realtime_factor {text}; load {load[0]:.2f} at the end', file=sys.stdout)
    return 0

