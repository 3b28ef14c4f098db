"""`mvg-ros bench stereo`: the disparity node through real messages and sync against raw OpenCV.

For 640x480 / 64 disparities and 1241x376 / 128 disparities (synthetic street frames from
:mod:`mvg_ros.core.synth`) and the ``compatible`` and ``accuracy`` presets, one run measures

- *raw*: the same matcher on the same numpy frames, back to back. For ``compatible`` that is
  the OpenCV call alone (:meth:`StereoMatcher.compute_raw`, int16 output); for ``accuracy``,
  which is several OpenCV calls plus filtering, it is the core pipeline
  (:meth:`StereoMatcher.compute`);
- *node*: a :class:`~mvg_ros.ros.disparity_node.DisparityNode` in this process, fed by a
  publisher node with sensor_msgs/Image and CameraInfo messages (DDS, loopback only, reliable
  input QoS; serialised once, stamps patched per pair) and read by a raw subscriber of
  ``disparity``; one pair in flight at a time, so each pair pays delivery, deserialisation,
  sync, matching, conversion, serialisation and publication in the node.

Raw and node pairs alternate on the same frames (so both see the same machine load), after
three untimed warm-up steps; the node's input messages are stamped and serialised before timing
(a driver's cost, not the node's). pairs/s are 1 / median time per pair. Each line gives
pairs/s of both and ends with ``ratio=<node/raw>``. A last line times point-cloud creation
(disparity -> xyz + rgb PointCloud2) for a 640x480 frame against the 5 ms goal
(``ratio=<ms/goal>``).

For the compatible preset a *transport floor* line times a passthrough node the same way: the
same four inputs, QoS, OpenCV call and output message size, but no sync policy, calibration
check, conversion or diagnostics (a prebuilt DisparityImage is published). Its ratio is the
best any rclpy node can reach in this measurement; the gap to the disparity node's ratio is
what our Python costs.
"""

from __future__ import annotations

import argparse
import os
import struct
import sys
import time
from collections.abc import Callable
from contextlib import contextmanager
from typing import Any

import numpy as np

from mvg_ros.core.stereo import StereoMatcher, StereoParams, disparity_to_points
from mvg_ros.core.synth import make_sequence

__all__ = ['add_arguments', 'run']

CASES = ((640, 480, 64), (1241, 376, 128))
PRESET_NAMES = ('compatible', 'accuracy')
CLOUD_GOAL_MS = 5.0
WARMUP = 3  # untimed raw / node steps before the timed ones


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `mvg-ros bench stereo`."""
    parser.add_argument('--pairs', type=int, default=30, help='pairs timed per case (default 30)')
    parser.add_argument('--frames', type=int, default=4, help='distinct synthetic frames cycled (default 4)')
    parser.add_argument(
        '--presets',
        default=','.join(PRESET_NAMES),
        help='comma-separated presets (default: compatible,accuracy)',
    )
    parser.add_argument(
        '--no-floor',
        dest='floor',
        action='store_false',
        help='skip the transport-floor lines (a passthrough node: the best ratio any node reaches here)',
    )
    parser.add_argument(
        '--no-post',
        dest='post',
        action='store_false',
        help="skip the accuracy preset's post-processing lines (KITTI size, against its SGBM call)",
    )
    parser.add_argument('--timeout', type=float, default=10.0, help='seconds to wait for one node output')
    parser.add_argument(
        '--executor',
        choices=('single', 'events'),
        default='single',
        help="single: rclpy's SingleThreadedExecutor (what rclpy.spin and the node scripts use); "
        'events: rclpy.experimental.EventsExecutor',
    )


def _frames(width: int, height: int, count: int) -> tuple[Any, list[tuple[np.ndarray, np.ndarray]]]:
    seq = make_sequence(scene='street', trajectory='straight', frames=count, width=width, height=height)
    return seq.model, [(f.left, f.right) for f in seq]


def _interleaved(
    raw_compute: Callable[[np.ndarray, np.ndarray], Any], rig: _NodeRig, frames: list[Any], pairs: int
) -> tuple[float, float]:
    """(raw pairs/s, node pairs/s) from the medians of alternating raw / node pairs (same load).

    Both see the same frame in each step; WARMUP untimed steps first. The node's input
    messages of every step are stamped and serialised before the timing starts.
    """
    payloads = [rig.payload(i) for i in range(WARMUP + pairs)]
    for i in range(WARMUP):
        raw_compute(*frames[i % len(frames)])
        rig.one_pair(payloads[i])
    raw_s, node_s = [], []
    for i in range(WARMUP, WARMUP + pairs):
        t0 = time.perf_counter()
        raw_compute(*frames[i % len(frames)])
        t1 = time.perf_counter()
        rig.one_pair(payloads[i])
        t2 = time.perf_counter()
        raw_s.append(t1 - t0)
        node_s.append(t2 - t1)
    return 1.0 / float(np.median(raw_s)), 1.0 / float(np.median(node_s))


@contextmanager
def _isolated_dds() -> Any:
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


def _passthrough_node(context: Any, params: StereoParams, width: int, height: int) -> Any:
    """The transport floor: the disparity node's inputs, QoS and output, nothing but the OpenCV call.

    It runs the same OpenCV call on the two images and publishes a prebuilt DisparityImage of the
    frame size (no sync policy, no calibration check, no conversion, no diagnostics).
    """
    from functools import partial

    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from stereo_msgs.msg import DisparityImage

    from mvg_ros.ros import convert
    from mvg_ros.ros.disparity_node import STEREO_INPUTS

    class Passthrough(Node):
        def __init__(self) -> None:
            super().__init__('bench_passthrough', namespace='/bench', context=context)
            self.matcher = StereoMatcher(params)
            self.msg = convert.disparity_to_msg(
                np.zeros((height, width), np.float32), 0, '', 1.0, 1.0, 0.0, float(params.max_disparity)
            )
            out_qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)  # the node's default
            self.pub = self.create_publisher(DisparityImage, 'disparity', out_qos)
            in_qos = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)  # as the bench sets it
            self.got: dict[int, Any] = {}
            for i, (topic, msg_type) in enumerate(STEREO_INPUTS):
                self.create_subscription(msg_type, topic, partial(self.on_input, i), in_qos)

        def on_input(self, index: int, msg: Any) -> None:
            self.got[index] = msg
            if len(self.got) == len(STEREO_INPUTS):
                left, right = self.got[0], self.got[1]
                self.got = {}
                self.matcher.compute_raw(convert.image_to_array(left), convert.image_to_array(right))
                self.pub.publish(self.msg)

    return Passthrough()


class _NodeRig:
    """A DisparityNode (or the passthrough floor node) with a feeder and a sink in one private context."""

    def __init__(
        self,
        params: StereoParams,
        model: Any,
        frames: list[Any],
        timeout_s: float,
        executor: str = 'single',
        passthrough: bool = False,
    ) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.parameter import Parameter
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from rclpy.serialization import serialize_message
        from sensor_msgs.msg import CameraInfo, Image
        from stereo_msgs.msg import DisparityImage

        from mvg_ros.ros import convert
        from mvg_ros.ros.disparity_node import DisparityNode

        self._timeout_s = timeout_s
        self.context = rclpy.Context()
        with _isolated_dds():
            rclpy.init(args=[], context=self.context)
        overrides = [
            Parameter('preset', value=params.preset),
            Parameter('disparity_range', value=params.disparity_range),
            Parameter('input_qos_reliability', value='reliable'),
        ]
        if passthrough:
            self.node = _passthrough_node(self.context, params, model.left.width, model.left.height)
        else:
            self.node = DisparityNode(context=self.context, namespace='/bench', parameter_overrides=overrides)
        if not passthrough and self.node.params != params:
            raise RuntimeError(f'bench: node parameters {self.node.params} differ from {params}')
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
        self.received = 0
        # raw: the sink does not deserialise (a consumer's cost is not the node's)
        self.feeder.create_subscription(DisparityImage, 'disparity', self._on_disparity, qos, raw=True)
        if executor == 'events':
            from rclpy.experimental import EventsExecutor

            self.executor = EventsExecutor(context=self.context)
        else:
            self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.executor.add_node(self.feeder)
        # messages serialised once per frame (CDR; the header stamp is patched per pair): the bench
        # times the node, not how a driver builds its messages
        self.messages: list[list[bytearray]] = []
        for left, right in frames:
            li, ri = convert.model_to_camera_infos(model, 0)
            msgs = [
                convert.array_to_image(left, 'mono8', 0, model.left.frame_id),
                convert.array_to_image(right, 'mono8', 0, model.right.frame_id),
                li,
                ri,
            ]
            self.messages.append([bytearray(serialize_message(m)) for m in msgs])
        deadline = time.monotonic() + timeout_s
        while any(p.get_subscription_count() == 0 for p in self.pubs) and time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.01)

    def _on_disparity(self, msg: Any) -> None:
        self.received += 1

    def payload(self, index: int) -> list[bytes]:
        """The four serialised input messages of pair `index` (frame index % frames, own stamp)."""
        stamp_ns = 1_000_000_000 + index * 1_000_000
        out = []
        for data in self.messages[index % len(self.messages)]:
            # CDR: 4-byte encapsulation header, then header.stamp (int32 sec, uint32 nanosec)
            struct.pack_into('<iI', data, 4, stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000)
            out.append(bytes(data))
        return out

    def one_pair(self, payload: list[bytes]) -> None:
        """Publish one pair (from :meth:`payload`) and spin until its disparity arrives."""
        want = self.received + 1
        for pub, data in zip(self.pubs, payload, strict=True):
            pub.publish(data)
        deadline = time.monotonic() + self._timeout_s
        while self.received < want:
            self.executor.spin_once(timeout_sec=0.05)
            if time.monotonic() > deadline:
                raise RuntimeError(f'bench: no disparity within {self._timeout_s} s')

    def close(self) -> None:
        """Destroy the nodes and the context."""
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        self.feeder.destroy_node()
        self.context.try_shutdown()


def _cloud_ms(repeats: int = 30) -> tuple[float, float]:
    """(ms per 640x480 xyz+rgb cloud, ms for disparity -> xyz alone), median over repeats."""
    from mvg_ros.ros import convert
    from mvg_ros.ros.point_cloud_node import CloudParams, make_cloud

    model, frames = _frames(640, 480, 1)
    left, right = frames[0]
    disparity_px = StereoMatcher(StereoParams()).compute(left, right)
    params = CloudParams()
    full, xyz_only = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        make_cloud(model, disparity_px, convert.to_rgb8(left, 'mono8'), 1, 'left', params)
        t1 = time.perf_counter()
        disparity_to_points(disparity_px, model)
        t2 = time.perf_counter()
        full.append(t1 - t0)
        xyz_only.append(t2 - t1)
    return float(np.median(full)) * 1e3, float(np.median(xyz_only)) * 1e3


POST_GOAL = 0.5  # accuracy preset: post-processing / its SGBM call (issue 13)


def _accuracy_post_ms(disparities: int, repeats: int) -> tuple[str, float, float, float]:
    """(frames, SGBM call ms, post-processing ms, fixed->px ms) of the accuracy preset, medians.

    KITTI excerpt_a at its size (1226x370) when ../shared/data has it, else synthetic 1241x376
    street frames. Per frame, interleaved: the SGBM call (:meth:`StereoMatcher.compute_raw`, full
    width padding included), the conversion to pixels, then the post-processing steps the preset
    switches on (left-right check if on, hole filling, edge-aware filter) as compute() runs them.
    """
    from mvg_ros.bench.odometry import _find_kitti, kitti_frames
    from mvg_ros.core.stereo import _lr_check, edge_aware_filter, fill_holes, fixed_to_px

    kitti = _find_kitti(None)
    if kitti is not None:
        fs = kitti_frames(kitti, 10, None)
        what, pairs = f'KITTI {kitti.name} {fs.size}', fs.frames
    else:
        _, pairs = _frames(1241, 376, 10)
        what = 'synthetic 1241x376'
    p = StereoParams.for_preset('accuracy', disparity_range=disparities)
    matcher = StereoMatcher(p)
    sgbm, post, convert_ms = [], [], []
    for i in range(WARMUP + repeats):
        left, right = pairs[i % len(pairs)]
        t0 = time.perf_counter()
        raw = matcher.compute_raw(left, right)
        t1 = time.perf_counter()
        d = fixed_to_px(raw, p.min_disparity)
        t2 = time.perf_counter()
        if p.lr_check:
            raw_r = matcher._match(matcher._right, np.ascontiguousarray(right[:, ::-1]),  # type: ignore[arg-type]
                                   np.ascontiguousarray(left[:, ::-1]))[:, ::-1]  # fmt: skip
            _lr_check(d, fixed_to_px(raw_r, p.min_disparity), p.lr_max_diff_px)
        if p.fill_holes:
            d = fill_holes(d)
        if p.edge_filter:
            edge_aware_filter(d, left, p.edge_filter_radius, p.edge_filter_sigma_color)
        t3 = time.perf_counter()
        if i >= WARMUP:
            sgbm.append(t1 - t0)
            convert_ms.append(t2 - t1)
            post.append(t3 - t2)
    ms = [float(np.median(v)) * 1e3 for v in (sgbm, post, convert_ms)]
    return what, ms[0], ms[1], ms[2]


def run(args: argparse.Namespace) -> int:
    """Run every case; print one line per case and the point-cloud line."""
    from tqdm import tqdm

    from mvg_ros.errors import ParameterError
    from mvg_ros.ros.dds import default_to_loopback

    default_to_loopback()
    presets = [p.strip() for p in args.presets.split(',') if p.strip()]
    for name in presets:
        if name not in PRESET_NAMES:
            raise ParameterError(f'--presets: unknown preset {name!r}; accepted: {", ".join(PRESET_NAMES)}')
    cloud_ms, xyz_ms = _cloud_ms()  # first, before any DDS participant of this run exists
    if args.post:
        for disparities in (64, 128):
            what, sgbm_ms, post_ms, px_ms = _accuracy_post_ms(disparities, args.pairs)
            print(
                f'accuracy post-processing {what}/{disparities}: SGBM call {sgbm_ms:.1f} ms, '
                f'hole filling + edge filter {post_ms:.1f} ms (+ {px_ms:.1f} ms int16 -> px), median of '
                f'{args.pairs}  disparities={disparities} sgbm_ms={sgbm_ms:.3f} post_ms={post_ms:.3f} '
                f'px_ms={px_ms:.3f} goal_ratio={POST_GOAL} ratio={post_ms / sgbm_ms:.3f}'
            )
    ratios = []
    bar = tqdm(
        total=len(CASES) * len(presets), desc='bench stereo', unit='case', file=sys.stderr, leave=False
    )
    for width, height, ndisp in CASES:
        model, frames = _frames(width, height, args.frames)
        for name in presets:
            params = StereoParams.for_preset(name, disparity_range=ndisp)
            matcher = StereoMatcher(params)
            raw_compute = matcher.compute_raw if name == 'compatible' else matcher.compute
            raw_what = 'opencv' if name == 'compatible' else 'core'
            rig = _NodeRig(params, model, frames, args.timeout, args.executor)
            try:
                raw_pps, node_pps = _interleaved(raw_compute, rig, frames, args.pairs)
            finally:
                rig.close()
            ratio = node_pps / raw_pps
            ratios.append((name, ratio))
            label = 'accuracy' if name == 'accuracy' else 'compatible'
            tqdm.write(
                f'disparity {label:<10} {width}x{height}/{ndisp}: node {node_pps:6.1f} pairs/s, '
                f'raw {raw_what} {raw_pps:6.1f} pairs/s  preset={name} width={width} height={height} '
                f'disparities={ndisp} executor={args.executor} node_pps={node_pps:.2f} raw_pps={raw_pps:.2f} '
                f'raw={raw_what} '
                f'ratio={ratio:.3f}',
                file=sys.stdout,
            )
            if name == 'compatible' and args.floor:
                rig = _NodeRig(params, model, frames, args.timeout, args.executor, passthrough=True)
                try:
                    floor_raw_pps, floor_pps = _interleaved(raw_compute, rig, frames, args.pairs)
                finally:
                    rig.close()
                tqdm.write(
                    f'transport floor {width}x{height}/{ndisp}: passthrough node {floor_pps:6.1f} pairs/s '
                    f'(same inputs, OpenCV call and output size; no sync, checks or conversion), raw opencv '
                    f'{floor_raw_pps:6.1f} pairs/s  case=floor width={width} height={height} '
                    f'disparities={ndisp} executor={args.executor} node_pps={floor_pps:.2f} '
                    f'raw_pps={floor_raw_pps:.2f} '
                    f'ratio={floor_pps / floor_raw_pps:.3f}',
                    file=sys.stdout,
                )
            bar.update()
    bar.close()
    print(
        f'point cloud 640x480 (xyz+rgb, padded 32-byte points): {cloud_ms:.2f} ms per cloud, '
        f'{xyz_ms:.2f} ms of it disparity->xyz  ms={cloud_ms:.3f} xyz_ms={xyz_ms:.3f} '
        f'goal_ms={CLOUD_GOAL_MS} ratio={cloud_ms / CLOUD_GOAL_MS:.3f}'
    )
    compat = [r for n, r in ratios if n == 'compatible']
    print(
        f'bench stereo: {len(ratios)} cases, compatible ratio min {min(compat):.3f} (goal >= 0.9)'
        if compat
        else f'bench stereo: {len(ratios)} cases'
    )
    return 0
