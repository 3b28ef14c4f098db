"""`mvg-ros bench odometry`: the VO frontend per stage, the odometry node against it, the whole graph.

**Frames.** With the KITTI excerpt present (``--kitti DIR``, default
``../shared/data/kitti_odometry/sequences/excerpt_a``): its real frames, which are 1226x370,

- padded to 1241x376 (the size of KITTI sequences 00-02): 15 columns on the right and 6 rows
  at the bottom repeat the edge pixels (``cv2.BORDER_REPLICATE``), so every KITTI pixel and the
  intrinsics (fx = fy = 707.09 px, cx, cy, baseline 0.537 m) stay exactly as recorded; the
  replicated strips are straight streaks without corners, the frontend only searches more area;
- and unchanged at 1226x370 (one line set, for reference).

Without it (or with ``--synthetic``): synthetic street frames (:mod:`mvg_ros.core.synth`) at
1241x376 with KITTI-like intrinsics (fx = fy = 707.09 px, cx = 601.89, cy = 183.11, baseline
0.54 m, 12 m/s at 10 Hz). 640x480 is always synthetic (the same street, baseline and speed,
fx = 448 px): KITTI frames cannot be made 640x480 without inventing an aspect ratio. Every
line names its source.

**Stages** (the frontend alone, :class:`mvg_ros.core.odometry.StereoOdometry`): each case's
frames run ``--repeat`` times through a fresh frontend; the first frame of each run (start-up:
detection only, nothing to track) is left out. One line per stage of ``FrameResult.times_ms``
(track, stereo, motion, essential, keyframe), ``other`` (total minus the stages: bookkeeping
and output conversions) and ``total``, each ending in ``median_ms=<float> p95_ms=<float>``;
the total line also gives ``goal_ratio`` = median / 30 ms (goal <= 1 on this 2-core machine).
``mean_ms`` is printed too: the keyframe stage is bimodal (detection runs on keyframes only,
about every second KITTI frame), so its median hides its share of the time.

**Node** (:class:`mvg_ros.ros.odometry_node.StereoOdometryNode`, in this process on a private
context with discovery off, ``backend: none``, reliable input QoS): a feeder node publishes the
pair (Image + CameraInfo, serialised before the timing, stamps patched per step) and a raw
subscriber takes ``odom``; one pair in flight. The node and a separate core frontend get the
same frames in the same order, alternating step by step (the order swaps every step), so both
see the same machine load; the frames play forwards, then backwards, and so on (``--repeat``
passes; continuous motion, increasing stamps). The first 3 steps are not timed. What the node
adds over the core: deserialisation and conversion of the inputs, sync, the calibration check,
building and publishing odom, path, essential_pose, keyframes and diagnostics values; with a
``features/image`` subscriber (second line) also drawing the tracks and publishing a bgr8
image. ``node_over_core`` = core time / node time per frame (medians) = the node's throughput
over the core's; goal >= 0.9. The node's callback and its frontend call are wrapped with timers,
so each line splits the difference: ``callback_python_ms`` (the node's callback minus its
frontend: conversion, publishing, diagnostics, drawing) and ``transport_ms`` (the step minus the
callback: rclpy executor, DDS delivery, deserialisation, sync). ``same_poses`` checks that the
node's frontend ended where the core's did. A last node line times serialising ``path`` (the
node republishes the whole path, up to ``path_max_poses`` poses (default 1000), every frame
while it is subscribed).

**Graph** (``--graph``, issue 9): the KITTI excerpt is converted to a bag (``mvg-ros convert
kitti``; without it, a synthetic KITTI-like bag) and replayed through :func:`run_bag` (what
``mvg-ros run`` does: lockstep, every output recorded into an MCAP bag) with ``stereo_node`` +
odometry (backend gtsam, inline), the same without recording ``points2`` (so the cloud is not
made either: nobody subscribes), odometry alone, and odometry with ``backend: none``.
``realtime_factor`` = replayed frames per wall-clock second / 10 Hz, the wall time of the whole
run (start-up included; median over ``--graph-repeat`` rounds that take the graphs in turn).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import os
import shutil
import struct
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from mvg_ros.core.camera import StereoCameraModel
from mvg_ros.core.motion import Pinhole
from mvg_ros.core.odometry import StereoOdometry
from mvg_ros.errors import ParameterError

__all__ = ['FrameSet', 'kitti_frames', 'synthetic_frames', 'add_arguments', 'run']

GOAL_MS = 30.0  # total frontend per KITTI frame (issue 8)
NODE_GOAL = 0.9  # node throughput / core throughput (issue 8)
RATE_HZ = 10.0  # KITTI's camera rate, for the realtime factor
KITTI_SIZE = (1241, 376)
KITTI_LIKE = dict(fx=707.0912, cx=601.8873, cy=183.1104)  # KITTI excerpt_a P0
BASELINE_M = 0.54
SPEED_MPS = 12.0
STAGES = ('track', 'stereo', 'motion', 'essential', 'keyframe')
WARMUP = 3  # untimed node steps
PATH_POSES = (1000, 10000)
_DEFAULT_KITTI = Path('shared/data/kitti_odometry/sequences/excerpt_a')


@dataclasses.dataclass
class FrameSet:
    """Grey stereo frames of one case, their calibration and where they came from."""

    source: str  # kitti, kitti-padded or synthetic
    note: str
    model: StereoCameraModel
    frames: list[tuple[np.ndarray, np.ndarray]]

    @property
    def size(self) -> str:
        """``WxH`` of the frames."""
        h, w = self.frames[0][0].shape[:2]
        return f'{w}x{h}'

    @property
    def cam(self) -> Pinhole:
        """The calibration as the frontend takes it (as the node builds it from the camera_info)."""
        m = self.model
        return Pinhole(m.fx, m.fy, m.cx, m.cy, m.baseline_m, m.delta_cx)


def _find_kitti(arg: str | None) -> Path | None:
    if arg:
        path = Path(arg)
        if not (path / 'image_0').is_dir():
            raise ParameterError(f'--kitti {arg}: not a KITTI sequence folder (image_0/ missing)')
        return path
    for root in (Path.cwd().parent, Path(__file__).resolve().parents[3]):
        if (root / _DEFAULT_KITTI / 'image_0').is_dir():
            return root / _DEFAULT_KITTI
    return None


def kitti_frames(seq_dir: Path, frames: int | None, pad_to: tuple[int, int] | None) -> FrameSet:
    """The first ``frames`` pairs of a KITTI sequence, padded (edge pixels repeated) to ``pad_to``."""
    from mvg_ros.core.datasets import load_kitti, read_image

    seq = load_kitti(seq_dir)
    n = len(seq) if frames is None else min(frames, len(seq))
    paths = zip(seq.left_paths[:n], seq.right_paths[:n], strict=True)
    pairs = [(read_image(left), read_image(right)) for left, right in paths]
    m = seq.camera
    w, h = m.left.width, m.left.height
    if pad_to is None or pad_to == (w, h):
        return FrameSet('kitti', f'KITTI {seq.name}, {n} real frames {w}x{h} as recorded', m, pairs)
    pw, ph = pad_to
    if pw < w or ph < h:
        raise ParameterError(f'{seq_dir}: frames {w}x{h} are larger than {pw}x{ph}')

    def pad(img: np.ndarray) -> np.ndarray:
        return cv2.copyMakeBorder(img, 0, ph - h, 0, pw - w, cv2.BORDER_REPLICATE)

    model = StereoCameraModel.from_rectified(
        pw,
        ph,
        m.fx,
        m.cx,
        m.cy,
        m.baseline_m,
        fy=m.fy,
        left_frame=m.left.frame_id,
        right_frame=m.right.frame_id,
    )
    if m.delta_cx != 0.0:
        raise ParameterError(f'{seq_dir}: the principal points of the pair differ; padding needs equal ones')
    note = (
        f'KITTI {seq.name}, {n} real frames {w}x{h} padded to {pw}x{ph} ({pw - w} columns right, '
        f'{ph - h} rows bottom repeat the edge pixels; intrinsics unchanged)'
    )
    return FrameSet('kitti-padded', note, model, [(pad(a), pad(b)) for a, b in pairs])


def _synth_config(width: int, height: int, frames: int) -> dict[str, Any]:
    kitti_like = (width, height) == KITTI_SIZE
    return dict(
        scene='street',
        trajectory='straight',
        frames=frames,
        width=width,
        height=height,
        baseline_m=BASELINE_M,
        speed_mps=SPEED_MPS,
        rate_hz=RATE_HZ,
        **(KITTI_LIKE if kitti_like else {}),
    )


def synthetic_frames(width: int, height: int, frames: int) -> FrameSet:
    """Synthetic street frames (KITTI-like intrinsics at 1241x376, else fx = 0.7 * width)."""
    from mvg_ros.core.synth import make_sequence

    seq = make_sequence(**_synth_config(width, height, frames))
    m = seq.model
    note = (
        f'synthetic street, {frames} frames {width}x{height}, fx {m.fx:.1f} px, baseline {BASELINE_M} m, '
        f'{SPEED_MPS:g} m/s at {RATE_HZ:g} Hz'
    )
    return FrameSet('synthetic', note, m, [(f.left, f.right) for f in seq])


def _stamp_ns(step: int) -> int:
    return 1_000_000_000 + step * round(1e9 / RATE_HZ)


def _ping_pong(n: int, step: int) -> int:
    """Frame index of ``step`` when n frames play forwards, backwards, forwards, ..."""
    if n < 2:
        return 0
    period = 2 * n - 2
    k = step % period
    return k if k < n else period - k


def _stats(values: list[float]) -> tuple[float, float]:
    return float(np.median(values)), float(np.percentile(values, 95))


# ------------------------------------------------------------------------------------ the core
def bench_stages(fs: FrameSet, repeat: int) -> dict[str, Any]:
    """Per-stage times (ms, first frame of each run left out), states and keyframes of ``repeat`` runs."""
    times: dict[str, list[float]] = {s: [] for s in (*STAGES, 'other', 'total')}
    states: Counter[str] = Counter()
    keyframes = 0
    cam = fs.cam
    for _ in range(repeat):
        vo = StereoOdometry()
        for i, (left, right) in enumerate(fs.frames):
            res = vo.process(left, right, _stamp_ns(i), cam)
            if i == 0:
                continue
            t = res.times_ms
            for s in STAGES:
                times[s].append(t[f'{s}_ms'])
            times['total'].append(t['total_ms'])
            times['other'].append(t['total_ms'] - sum(t[f'{s}_ms'] for s in STAGES))
            states[res.state.value] += 1
            keyframes += res.keyframe is not None
    return {'times': times, 'states': states, 'keyframes': keyframes}


def _print_stages(fs: FrameSet, result: dict[str, Any]) -> float:
    times, states = result['times'], result['states']
    n = len(times['total'])
    if not n:
        raise ParameterError('need at least 2 frames per run (the first one is not timed)')
    ok = states.get('OK', 0) / n
    print(
        f'odometry {fs.source} {fs.size}: {fs.note}; {n} timed frames, {result["keyframes"]} keyframes, '
        f'states {dict(states)} ok_share={ok:.3f}'
    )
    total_med = 0.0
    for stage in (*STAGES, 'other', 'total'):
        med, p95 = _stats(times[stage])
        goal = ''
        if stage == 'total':
            total_med = med
            goal = f' goal_ms={GOAL_MS:g} goal_ratio={med / GOAL_MS:.3f}'
        mean = float(np.mean(times[stage]))
        print(
            f'odometry {fs.source} {fs.size} {stage:<9}: {med:6.2f} ms per frame, p95 {p95:6.2f}, '
            f'mean {mean:6.2f}  '
            f'source={fs.source} size={fs.size} stage={stage} frames={n}{goal} mean_ms={mean:.3f} '
            f'median_ms={med:.3f} p95_ms={p95:.3f}'
        )
    return total_med


# ------------------------------------------------------------------------------------ the node
@contextlib.contextmanager
def _discovery_off() -> Iterator[None]:
    """DDS participants of this process only (discovery off while the context is created)."""
    old = os.environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE')
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'OFF'
    try:
        yield
    finally:
        if old is None:
            os.environ.pop('ROS_AUTOMATIC_DISCOVERY_RANGE', None)
        else:
            os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = old


class _NodeRig:
    """The odometry node, a feeder and raw ``odom`` (and ``features/image``) sinks in one context."""

    def __init__(self, fs: FrameSet, features_image: bool, timeout_s: float) -> None:
        import rclpy
        from nav_msgs.msg import Odometry
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.parameter import Parameter
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from rclpy.serialization import serialize_message
        from sensor_msgs.msg import CameraInfo, Image

        from mvg_ros.ros import convert
        from mvg_ros.ros.odometry_node import StereoOdometryNode

        self._timeout_s = timeout_s
        self.context = rclpy.Context()
        with _discovery_off():
            rclpy.init(args=[], context=self.context)
        overrides = [Parameter('backend', value='none'), Parameter('input_qos_reliability', value='reliable')]
        self.node = StereoOdometryNode(
            context=self.context, namespace='/bench', parameter_overrides=overrides
        )
        self.feeder = rclpy.create_node(
            'bench_feeder', namespace='/bench', context=self.context, start_parameter_services=False
        )
        qos = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)
        self.pubs = [
            self.feeder.create_publisher(Image, 'left/image_rect', qos),
            self.feeder.create_publisher(Image, 'right/image_rect', qos),
            self.feeder.create_publisher(CameraInfo, 'left/camera_info', qos),
            self.feeder.create_publisher(CameraInfo, 'right/camera_info', qos),
        ]
        self.received = Counter[str]()
        self.feeder.create_subscription(
            Odometry, 'odom', lambda _: self.received.update(['odom']), qos, raw=True
        )
        self.want = {'odom'}
        if features_image:
            self.want.add('features')
            self.feeder.create_subscription(
                Image, 'features/image', lambda _: self.received.update(['features']), qos, raw=True
            )
        # where the node's time goes: its callback (process) and, inside it, the frontend
        self.callback_ms = self.frontend_ms = 0.0
        self.node.process = self._timed(self.node.process, 'callback_ms')  # type: ignore[method-assign]
        self.node.vo.process = self._timed(self.node.vo.process, 'frontend_ms')  # type: ignore[method-assign]
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.executor.add_node(self.feeder)
        m = fs.model
        self.messages: list[list[bytearray]] = []
        for left, right in fs.frames:
            li, ri = convert.model_to_camera_infos(m, 0)
            msgs = [
                convert.array_to_image(left, 'mono8', 0, m.left.frame_id),
                convert.array_to_image(right, 'mono8', 0, m.right.frame_id),
                li,
                ri,
            ]
            self.messages.append([bytearray(serialize_message(msg)) for msg in msgs])
        deadline = time.monotonic() + timeout_s
        sinks = self.node.pub_odom, *([self.node.pub_features] if features_image else [])
        while time.monotonic() < deadline and (
            any(p.get_subscription_count() == 0 for p in self.pubs)
            or any(p.get_subscription_count() == 0 for p in sinks)
        ):
            self.executor.spin_once(timeout_sec=0.01)

    def _timed(self, fn: Any, attr: str) -> Any:
        def timed(*args: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return fn(*args)
            finally:
                setattr(self, attr, (time.perf_counter() - t0) * 1e3)

        return timed

    def payload(self, frame: int, stamp_ns: int) -> list[bytes]:
        """The four serialised input messages of ``frame`` stamped ``stamp_ns``."""
        out = []
        for data in self.messages[frame]:
            # CDR: 4-byte encapsulation header, then header.stamp (int32 sec, uint32 nanosec)
            struct.pack_into('<iI', data, 4, stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000)
            out.append(bytes(data))
        return out

    def step(self, payload: list[bytes]) -> None:
        """Publish one pair and spin until the node's outputs of it have arrived."""
        want = {key: self.received[key] + 1 for key in self.want}
        for pub, data in zip(self.pubs, payload, strict=True):
            pub.publish(data)
        deadline = time.monotonic() + self._timeout_s
        while any(self.received[key] < n for key, n in want.items()):
            self.executor.spin_once(timeout_sec=0.05)
            if time.monotonic() > deadline:
                raise RuntimeError(f'bench odometry: no node output within {self._timeout_s} s')

    def close(self) -> None:
        """Destroy the nodes and the context."""
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        self.feeder.destroy_node()
        self.context.try_shutdown()


def bench_node(fs: FrameSet, steps: int, features_image: bool, timeout_s: float) -> dict[str, Any]:
    """Node and core frontend on the same frames, alternating (see the module doc)."""
    from mvg_ros.ros import convert
    from mvg_ros.ros.odometry_node import draw_features

    rig = _NodeRig(fs, features_image, timeout_s)
    core = StereoOdometry()
    cam = fs.cam
    node_s, core_s, draw_s, python_s, transport_s = [], [], [], [], []
    try:
        for step in range(WARMUP + steps):
            i = _ping_pong(len(fs.frames), step)
            stamp = _stamp_ns(step)
            payload = rig.payload(i, stamp)
            left, right = fs.frames[i]
            t0 = time.perf_counter()
            if step % 2:
                rig.step(payload)
                t1 = time.perf_counter()
                res = core.process(left, right, stamp, cam)
                t2 = time.perf_counter()
                dn, dc = t1 - t0, t2 - t1
            else:
                res = core.process(left, right, stamp, cam)
                t1 = time.perf_counter()
                rig.step(payload)
                t2 = time.perf_counter()
                dc, dn = t1 - t0, t2 - t1
            t3 = time.perf_counter()
            convert.array_to_image(draw_features(left, res), 'bgr8', stamp, fs.model.left.frame_id)
            t4 = time.perf_counter()
            if step >= WARMUP:
                node_s.append(dn * 1e3)
                core_s.append(dc * 1e3)
                draw_s.append((t4 - t3) * 1e3)
                python_s.append(rig.callback_ms - rig.frontend_ms)
                transport_s.append(dn * 1e3 - rig.callback_ms)
        same = bool(np.array_equal(rig.node.vo.T_odom_base, core.T_odom_base))
    finally:
        rig.close()
    return {
        'node': node_s,
        'core': core_s,
        'draw': draw_s,
        'python': python_s,
        'transport': transport_s,
        'same_poses': same,
    }


def _print_node(fs: FrameSet, result: dict[str, Any], features_image: bool) -> float:
    node_med, node_p95 = _stats(result['node'])
    core_med, _ = _stats(result['core'])
    draw_med, _ = _stats(result['draw'])
    python_med, _ = _stats(result['python'])
    transport_med, _ = _stats(result['transport'])
    ratio = core_med / node_med
    what = (
        'features/image subscribed (drawn, bgr8 published)' if features_image else 'no features/image reader'
    )
    print(
        f'odometry node {fs.source} {fs.size}, {what}: node {1e3 / node_med:5.1f} frames/s, core '
        f'{1e3 / core_med:5.1f} frames/s, the node adds {node_med - core_med:.2f} ms per frame: its callback '
        f'around the frontend {python_med:.2f} ms, rclpy/DDS/sync outside it {transport_med:.2f} ms '
        f'(drawing + bgr8 conversion alone {draw_med:.2f} ms)  source={fs.source} size={fs.size} '
        f'features_image={"on" if features_image else "off"} frames={len(result["node"])} '
        f'core_ms={core_med:.3f} callback_python_ms={python_med:.3f} transport_ms={transport_med:.3f} '
        f'draw_ms={draw_med:.3f} same_poses={result["same_poses"]} '
        f'node_over_core={ratio:.3f} median_ms={node_med:.3f} p95_ms={node_p95:.3f}'
    )
    return ratio


def _print_path_cost(repeats: int = 5) -> None:
    """What serialising the node's ``path`` costs at long lengths (rclpy does this on every publish)."""
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Path as PathMsg
    from rclpy.serialization import serialize_message

    for n in PATH_POSES:
        pose = PoseStamped()
        pose.header.frame_id = 'odom'
        msg = PathMsg()
        msg.header.frame_id = 'odom'
        msg.poses = [pose] * n
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            serialize_message(msg)
            ts.append((time.perf_counter() - t0) * 1e3)
        med, p95 = _stats(ts)
        print(
            f'odometry node path message: serialising a path of {n} poses takes {med:.2f} ms (the node '
            f'publishes the whole path every frame while subscribed, up to path_max_poses)  poses={n} '
            f'median_ms={med:.3f} '
            f'p95_ms={p95:.3f}'
        )


# ----------------------------------------------------------------------------------- the graph
GRAPHS: tuple[tuple[str, str, dict[str, Any], tuple[str, ...], str], ...] = (
    ('stereo+odometry', 'stereo,odometry', {}, (), 'every output recorded, as mvg-ros run does'),
    ('stereo+odometry', 'stereo,odometry', {}, ('points2',), 'points2 not recorded, so not computed'),
    ('odometry', 'odometry', {}, (), 'no stereo_node'),
    ('odometry', 'odometry', {'backend': 'none'}, (), 'no stereo_node, no backend'),
)


def _graph_bag(
    kitti: Path | None, frames: int | None, size: tuple[int, int], workdir: Path
) -> tuple[Path, str]:
    """A bag to replay: the KITTI sequence converted, or a synthetic KITTI-like one."""
    bag = workdir / 'input'
    if kitti is not None:
        from mvg_ros.bag.convert_cli import convert_kitti

        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            convert_kitti(kitti, bag, progress=False)
        return bag, f'KITTI {kitti.name} (mvg-ros convert kitti)'
    from mvg_ros.bag.synth_bag import write_bag
    from mvg_ros.core.synth import SynthConfig

    n = frames or 50
    write_bag(bag, SynthConfig(**_synth_config(size[0], size[1], n)), progress=False)
    return bag, f'synthetic street {size[0]}x{size[1]}, {n} frames (mvg-ros synth)'


def bench_graph(
    kitti: Path | None, frames: int | None, size: tuple[int, int], repeat: int = 1
) -> list[float]:
    """Replay the bag through each graph of GRAPHS with run_bag (``repeat`` rounds); one line per graph.

    The rounds run the graphs in turn (A B C D A B C D ...), so each graph's median wall time is
    taken under the same spread of machine load.
    """
    from mvg_ros.bag.runner import run_bag
    from mvg_ros.topics import LEFT_IMAGE_RECT, NAMESPACE

    workdir = Path(tempfile.mkdtemp(prefix='mvg_bench_odometry_'))
    walls: list[list[float]] = [[] for _ in GRAPHS]
    info: list[tuple[int, float, int]] = [(0, 0.0, 0)] * len(GRAPHS)  # frames, MB written, lost
    try:
        bag, what = _graph_bag(kitti, frames, size, workdir)
        for _ in range(repeat):
            for g, (_, nodes, params, exclude, _) in enumerate(GRAPHS):
                out = workdir / 'out'
                excluded = [f'{NAMESPACE}/{topic}' for topic in exclude]
                summary = run_bag(bag, out, nodes, progress=False, extra_parameters=params, exclude=excluded)
                written_mb = sum(f.stat().st_size for f in out.rglob('*') if f.is_file()) / 1e6
                shutil.rmtree(out)
                walls[g].append(summary.wall_s)
                lost = info[g][2] + sum(summary.lost.values())
                info[g] = (summary.messages_in.get(LEFT_IMAGE_RECT, 0), written_mb, lost)
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
    factors = []
    for g, (label, nodes, params, exclude, note) in enumerate(GRAPHS):
        n, written_mb, lost = info[g]
        wall = float(np.median(walls[g]))
        fps = n / wall
        backend = params.get('backend', 'gtsam')
        excluded = [f'{NAMESPACE}/{topic}' for topic in exclude]
        command = f'mvg-ros run BAG --out OUT --nodes {nodes}' + ''.join(f' --exclude {t}' for t in excluded)
        if params:
            command += ' --params P.yaml (' + ', '.join(f'{k}: {v}' for k, v in params.items()) + ')'
        factors.append(fps / RATE_HZ)
        print(
            f'graph {label} backend={backend} ({note}): {n} frames in {wall:.2f} s '
            f'(median of {len(walls[g])} runs), '
            f'{fps:.2f} frames/s, {written_mb:.0f} MB recorded; {what}; {command}  nodes={nodes} '
            f'backend={backend} excluded={",".join(excluded) or "none"} frames={n} runs={len(walls[g])} '
            f'wall_s={wall:.3f} fps={fps:.3f} lost={lost} realtime_factor={fps / RATE_HZ:.3f}'
        )
    return factors


# ------------------------------------------------------------------------------------- the CLI
def _sizes(text: str) -> list[tuple[int, int]]:
    out = []
    for item in text.split(','):
        try:
            w, h = (int(v) for v in item.lower().split('x'))
        except ValueError:
            raise ParameterError(f'--sizes {text!r}: expected WxH[,WxH...], e.g. 1241x376,640x480') from None
        out.append((w, h))
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `mvg-ros bench odometry`."""
    parser.add_argument(
        '--frames',
        type=int,
        default=None,
        help='frames per case (default: every KITTI frame; 50 synthetic ones)',
    )
    parser.add_argument(
        '--repeat', type=int, default=3, help='runs of each case through the frontend (default 3)'
    )
    parser.add_argument(
        '--kitti',
        metavar='DIR',
        default=None,
        help='KITTI odometry sequence folder (default: ../shared/data/kitti_odometry/sequences/excerpt_a '
        'when present)',
    )
    parser.add_argument(
        '--synthetic', action='store_true', help='synthetic frames even when the KITTI excerpt is there'
    )
    parser.add_argument(
        '--sizes',
        default='1241x376,640x480',
        help='synthetic frame sizes (default %(default)s; 1241x376 gets KITTI-like intrinsics)',
    )
    parser.add_argument(
        '--no-native',
        dest='native',
        action='store_false',
        help='skip the KITTI frames at their own size (1226x370)',
    )
    parser.add_argument('--no-node', dest='node', action='store_false', help='skip the node lines')
    parser.add_argument(
        '--graph',
        action='store_true',
        help='also replay the whole graph (stereo_node + odometry + backend) through mvg-ros run',
    )
    parser.add_argument(
        '--graph-repeat',
        type=int,
        default=1,
        help='--graph: rounds over the graphs (median wall time; default 1)',
    )
    parser.add_argument('--timeout', type=float, default=20.0, help='seconds to wait for one node output')


def run(args: argparse.Namespace) -> int:
    """Print the stage lines of every case, the node lines and (``--graph``) the graph lines."""
    from mvg_ros.ros.dds import default_to_loopback

    if args.repeat < 1 or args.graph_repeat < 1 or (args.frames is not None and args.frames < 2):
        raise ParameterError(
            'need --repeat >= 1, --graph-repeat >= 1 and --frames >= 2 (the first frame of a run is not '
            'timed)'
        )
    sizes = _sizes(args.sizes)
    kitti = None if args.synthetic else _find_kitti(args.kitti)
    load = os.getloadavg()
    print(
        f'bench odometry: {os.cpu_count()} cores, load {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} at the '
        'start; '
        f'frames: {"KITTI " + str(kitti) if kitti else "synthetic"} load_1min={load[0]:.2f}'
    )
    cases: list[FrameSet] = []
    if kitti is not None:
        cases.append(kitti_frames(kitti, args.frames, KITTI_SIZE))
        if args.native:
            cases.append(kitti_frames(kitti, args.frames, None))
        sizes = [s for s in sizes if s != KITTI_SIZE]
    cases += [synthetic_frames(w, h, args.frames or 50) for w, h in sizes]
    totals = {}
    for fs in cases:
        totals[(fs.source, fs.size)] = _print_stages(fs, bench_stages(fs, args.repeat))
    ratios = []
    if args.node:
        default_to_loopback()
        for k, fs in enumerate(c for c in cases if c.source != 'kitti'):
            steps = args.repeat * len(fs.frames)
            ratios.append(_print_node(fs, bench_node(fs, steps, False, args.timeout), False))
            if k == 0:  # drawing matters most at the largest size
                _print_node(fs, bench_node(fs, steps, True, args.timeout), True)
        _print_path_cost()
    factors = []
    if args.graph:
        default_to_loopback()
        size = sizes[0] if kitti is None and sizes else KITTI_SIZE
        factors = bench_graph(kitti, args.frames, size, args.graph_repeat)
    first = next((c for c in cases if c.size == '{}x{}'.format(*KITTI_SIZE)), cases[0])
    total = totals[(first.source, first.size)]
    load = os.getloadavg()
    kitti_size = first.size == '{}x{}'.format(*KITTI_SIZE)
    verdict = ('met' if total <= GOAL_MS else 'not met') if kitti_size else 'n/a'
    text = f'bench odometry: {first.source} {first.size} total median {total:.2f} ms '
    text += f'(goal <= {GOAL_MS:g} at 1241x376: {verdict})'
    if ratios:
        text += f', node_over_core min {min(ratios):.3f} (goal >= {NODE_GOAL})'
    if factors:
        text += f', realtime_factor of the full graph {factors[0]:.3f}'
    print(f'{text}; load {load[0]:.2f} at the end goal_ratio={total / GOAL_MS:.3f}', file=sys.stdout)
    return 0
