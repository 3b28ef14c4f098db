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

Raw and node pairs alternate (so both see the same machine load); pairs/s are 1 / median time
per pair. Each line gives pairs/s of both and ends with ``ratio=<node/raw>``. A last line times
point-cloud creation (disparity -> xyz + rgb PointCloud2) for a 640x480 frame against the 5 ms
goal (``ratio=<ms/goal>``).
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


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `mvg-ros bench stereo`."""
    parser.add_argument('--pairs', type=int, default=30, help='pairs timed per case (default 30)')
    parser.add_argument('--frames', type=int, default=4, help='distinct synthetic frames cycled (default 4)')
    parser.add_argument(
        '--presets',
        default=','.join(PRESET_NAMES),
        help='comma-separated presets (default: compatible,accuracy)',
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
    """(raw pairs/s, node pairs/s) from the medians of alternating raw / node pairs (same load)."""
    raw_compute(*frames[0])  # warm-up
    rig.one_pair(0)
    raw_s, node_s = [], []
    for i in range(1, pairs + 1):
        t0 = time.perf_counter()
        raw_compute(*frames[i % len(frames)])
        t1 = time.perf_counter()
        rig.one_pair(i)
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


class _NodeRig:
    """A DisparityNode with a feeder and a sink in one private context."""

    def __init__(
        self, params: StereoParams, model: Any, frames: list[Any], timeout_s: float, executor: str = 'single'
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
        self.node = DisparityNode(context=self.context, namespace='/bench', parameter_overrides=overrides)
        if self.node.params != params:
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

    def one_pair(self, index: int) -> None:
        """Publish pair `index` (stamped anew) and spin until its disparity arrives."""
        want = self.received + 1
        stamp_ns = 1_000_000_000 + index * 1_000_000
        for pub, data in zip(self.pubs, self.messages[index % len(self.messages)], strict=True):
            # CDR: 4-byte encapsulation header, then header.stamp (int32 sec, uint32 nanosec)
            struct.pack_into('<iI', data, 4, stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000)
            pub.publish(bytes(data))
        deadline = time.monotonic() + self._timeout_s
        while self.received < want:
            self.executor.spin_once(timeout_sec=0.05)
            if time.monotonic() > deadline:
                raise RuntimeError(f'bench: no disparity for pair {index} within {self._timeout_s} s')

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
