"""The live graph to Foxglove: `mvg-ros up ... --foxglove [HOST:]PORT`.

:class:`FoxgloveBridge` is one rclpy node in the same context as the nodes of `mvg-ros up`
plus a :class:`~mvg_ros.viz.foxglove.FoxgloveServer`. Every ``period_s`` (wall time) it
advertises each topic that has a publisher on the graph (types the Jazzy type store does not
know are skipped, with one warning each) and removes topics whose publishers are gone. It
subscribes to a topic, raw (the CDR as DDS delivered it, never deserialised), only while a
client subscribes to it, and destroys the subscription when the last client leaves: a topic
nobody views costs no DDS traffic, no copy and no serialisation. The subscription's QoS
follows the publishers (reliable only if every publisher is, transient-local likewise), so it
matches them all.

TF: the graph has no ``/tf`` (tf2_msgs has no wheel); the bridge serves the derived
``/tf_static`` and ``/tf`` of :mod:`mvg_ros.bag.frames` from the camera_info and the
odometry. The camera_info is subscribed to at once (small; ``/tf_static`` is latched, so its
content must be ready for a late subscriber); ``odom`` only while ``/tf`` has a subscriber.

Log times are the bridge node's clock (sim time with ``--use-sim-time``, then also sent to the
clients as their time).
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterable
from typing import Any

from mvg_ros.bag.frames import TF_STATIC_TOPIC, TF_TOPIC, TF_TYPE, FrameDeriver
from mvg_ros.viz.foxglove import FoxgloveServer, ServerError

__all__ = ['FoxgloveBridge', 'NODE_NAME']

NODE_NAME = 'mvg_ros_foxglove_bridge'
_CAMERA_INFO = 'sensor_msgs/msg/CameraInfo'
_ODOMETRY = 'nav_msgs/msg/Odometry'


def _warn(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


class FoxgloveBridge:
    """Serve the topics of ``context``'s graph on ``server``; call :meth:`destroy` when done.

    ``graph_nodes``: the nodes started with it (the odometry node's extrinsic and frame names are
    used for the derived TF). ``use_sim_time``: the bridge's clock follows ``/clock``.
    """

    def __init__(
        self,
        context: Any,
        server: FoxgloveServer,
        graph_nodes: Iterable[Any] = (),
        use_sim_time: bool = False,
        period_s: float = 0.25,
        warn: Callable[[str], None] = _warn,
    ) -> None:
        import rclpy
        from rclpy.clock import Clock, ClockType
        from rclpy.parameter import Parameter

        self.server = server
        self._warn = warn
        self._warned: set[str] = set()
        overrides = [Parameter('use_sim_time', value=True)] if use_sim_time else []
        self.node = rclpy.create_node(NODE_NAME, context=context, parameter_overrides=overrides)
        self._use_sim_time = use_sim_time
        self._subs: dict[str, Any] = {}
        self._frame_subs: dict[str, Any] = {}
        self.frames = _frame_deriver(list(graph_nodes))
        server.advertise(TF_STATIC_TOPIC, TF_TYPE, latched=True)
        server.advertise(TF_TOPIC, TF_TYPE)
        self._derived = {TF_STATIC_TOPIC, TF_TOPIC}
        self._timer = self.node.create_timer(
            period_s, self.refresh, clock=Clock(clock_type=ClockType.STEADY_TIME)
        )

    def now_ns(self) -> int:
        """The bridge node's clock (sim time under ``--use-sim-time``)."""
        return int(self.node.get_clock().now().nanoseconds)

    # ------------------------------------------------------------------ graph
    def _graph(self) -> dict[str, str]:
        topics = {}
        for topic, types in self.node.get_topic_names_and_types():
            if topic in self._derived or len(types) != 1:
                continue
            if self.node.count_publishers(topic) == 0:
                continue
            topics[topic] = types[0]
        return topics

    def refresh(self) -> None:
        """Advertise new topics, drop vanished ones, follow the clients' subscriptions."""
        graph = self._graph()
        served = self.server.topics()
        for topic, msgtype in sorted(graph.items()):
            if served.get(topic) == msgtype:
                continue
            if topic in served:
                self.server.unadvertise(topic)
            try:
                self.server.advertise(topic, msgtype)
            except ServerError as exc:
                if topic not in self._warned:
                    self._warned.add(topic)
                    self._warn(f'foxglove: not serving {topic}: {exc}')
        for topic in served:
            if topic not in graph and topic not in self._derived:
                self.server.unadvertise(topic)
        wanted = self.server.subscribed_topics() & set(graph)
        for topic in sorted(wanted - set(self._subs)):
            self._subs[topic] = self._subscribe(topic, graph[topic], self._forwarder(topic))
        for topic in sorted(set(self._subs) - wanted):
            self.node.destroy_subscription(self._subs.pop(topic))
        self._follow_frames(graph)
        if self._use_sim_time:
            self.server.broadcast_time(self.now_ns())
        self.server.poll()

    def _follow_frames(self, graph: dict[str, str]) -> None:
        """camera_info always (for the latched /tf_static); odometry while /tf is subscribed."""
        tf_wanted = self.server.subscribed(TF_TOPIC)
        want = {
            topic
            for topic, msgtype in graph.items()
            if FrameDeriver.wants(topic, msgtype) and (msgtype == _CAMERA_INFO or tf_wanted)
        }
        for topic in sorted(want - set(self._frame_subs)):
            self._frame_subs[topic] = self._subscribe(topic, graph[topic], self._deriver(topic, graph[topic]))
        for topic in sorted(set(self._frame_subs) - want):
            self.node.destroy_subscription(self._frame_subs.pop(topic))

    def _subscribe(self, topic: str, msgtype: str, callback: Callable[[bytes], None]) -> Any:
        from mvg_ros.bag.io import message_class

        return self.node.create_subscription(
            message_class(msgtype), topic, callback, self._qos(topic), raw=True
        )

    def _qos(self, topic: str) -> Any:
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        infos = self.node.get_publishers_info_by_topic(topic)
        reliable = bool(infos) and all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos)
        latched = bool(infos) and all(
            i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos
        )
        return QoSProfile(
            history=HistoryPolicy.KEEP_LAST,
            depth=10,
            reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
            durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
        )

    def _forwarder(self, topic: str) -> Callable[[bytes], None]:
        def forward(data: bytes) -> None:
            try:
                self.server.forward(topic, data, self.now_ns())
            except ServerError:  # unadvertised meanwhile (the publisher left)
                pass

        return forward

    def _deriver(self, topic: str, msgtype: str) -> Callable[[bytes], None]:
        def derive(data: bytes) -> None:
            now = self.now_ns()
            for tf_topic, cdr in self.frames.observe(topic, msgtype, data, now):
                self.server.forward(tf_topic, cdr, now)

        return derive

    def destroy(self) -> None:
        """Destroy the node (the server is the caller's to stop)."""
        self.node.destroy_node()


def _frame_deriver(nodes: list[Any]) -> FrameDeriver:
    for node in nodes:
        params = getattr(node, 'node_params', None)
        if params is not None and hasattr(params, 'T_base_cam') and hasattr(params, 'base_frame'):
            return FrameDeriver(params.T_base_cam(), params.base_frame, params.odom_frame)
    return FrameDeriver()
