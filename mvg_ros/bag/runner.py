"""Replay a bag through real rclpy nodes in one process, in lockstep, and record what they publish.

`run_bag` builds one private rclpy context holding the chosen nodes (in ``namespace``, with the
remappings and parameter file given, ``use_sim_time=True``), a *feeder* node that publishes each
bag message (raw CDR, on its absolute bag topic, in log-time order) right after publishing
``/clock`` = that message's log time, and a *recorder* node that subscribes (raw) to every topic
the nodes publish and writes it into the output bag at the current sim time.

Determinism (same bag -> byte-identical output bag) comes from running the graph in lockstep:
every publisher of the graph is wrapped to give each message a global sequence number, and every
subscription callback (the nodes', their TimeSource's ``/clock`` one, the recorder's) is wrapped
so that a received message is queued instead of handled. After each bag message the runner
takes from every subscription until it holds everything published to it (in-process delivery
is immediate; the executor is a bounded wait for stragglers), fires the timers that are due on
the sim clock (creation order), then runs the queued callback with the lowest sequence number
(ties: subscription creation order), waits again for whatever that callback published, and so
on until the graph is idle. The order in which callbacks run thus depends only on the bag and
the nodes' code, never on DDS timing.
A message that does not arrive within ``delivery_timeout_s`` is counted as lost (and warned
about). The context uses ``ROS_AUTOMATIC_DISCOVERY_RANGE=OFF`` while it is created, so no other
process can inject messages into the run (it works entirely inside this process).
Wall-clock timers in nodes would break determinism; timers on the node clock follow sim time.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

from mvg_ros.bag.io import (
    BagWriteError,
    BagWriter,
    bag_topics,
    check_output_outside,
    deserialize,
    message_class,
    msgtype_of,
    read_messages,
)
from mvg_ros.errors import BagError
from mvg_ros.ros.convert import ns_to_stamp
from mvg_ros.ros.memory import keep_big_buffers
from mvg_ros.topics import NAMESPACE

__all__ = [
    'RunSummary',
    'LockstepGraph',
    'GraphRunner',
    'run_bag',
    'Recorder',
    'play_live',
    'recorded_topics',
    'sigterm_as_interrupt',
    'EXCLUDED_TOPICS',
]

CLOCK_TOPIC = '/clock'
# Topics every rclpy node has; never recorded.
EXCLUDED_TOPICS = frozenset({'/parameter_events', '/rosout'})
_DISCOVERY_VAR = 'ROS_AUTOMATIC_DISCOVERY_RANGE'
#: given to every node of a lockstep run: background work (the odometry backend) runs inline
LOCKSTEP_PARAMETERS = {'backend_async': False}
_TAIL_STEP_NS = 100_000_000  # sim clock step after the last bag message (run_bag tail_s)
_SETTLE_S = 1.0  # run --live with --record: the graph must stay matched this long before playing


@dataclass
class RunSummary:
    """What a run did: messages in and out per topic, losses, wall time."""

    bag: str
    out_bag: str
    nodes: list[str]
    messages_in: dict[str, int] = field(default_factory=dict)  # bag topic -> messages fed
    skipped: dict[str, int] = field(default_factory=dict)  # bag topic not fed (no rclpy class) -> count
    unsubscribed: list[str] = field(default_factory=list)  # fed topics no node subscribed to
    missing: list[str] = field(default_factory=list)  # topics nodes subscribe to that nothing publishes
    messages_out: dict[str, int] = field(default_factory=dict)  # recorded topic -> messages
    lost: dict[str, int] = field(default_factory=dict)  # topic (live: edge, see flow.losses) -> messages lost
    wall_s: float = 0.0
    interrupted: bool = False
    live: bool = False  # live playback: no lockstep; losses counted per edge from the nodes' counts
    warnings: list[str] = field(default_factory=list)  # params-file keys / parameters / remaps unused
    silent: list[str] = field(default_factory=list)  # nodes that published nothing but /diagnostics
    node_status: dict[str, str] = field(default_factory=dict)  # node -> why silent / non-OK diagnostics

    @property
    def total_in(self) -> int:
        """Bag messages published into the graph."""
        return sum(self.messages_in.values())

    @property
    def rate_hz(self) -> float:
        """Bag messages fed per wall-clock second."""
        return self.total_in / self.wall_s if self.wall_s > 0 else 0.0

    def format(self) -> str:
        """One screen of text: inputs, outputs, losses, wall time and rate."""
        state = 'INTERRUPTED' if self.interrupted else 'done'
        lines = [f'run {state}: {self.bag} -> {self.out_bag} (nodes: {", ".join(self.nodes)})']
        lines.append(f'  in : {self.total_in} messages')
        lines += [f'       {topic:<40} {n}' for topic, n in sorted(self.messages_in.items())]
        if self.unsubscribed:
            lines.append(f'  no node subscribed to: {", ".join(sorted(self.unsubscribed))}')
        if self.missing:
            lines.append(
                f'  not in the bag, nothing published (check topic names, --remap): {", ".join(self.missing)}'
            )
        if self.skipped:
            lines.append(f'  not fed (no rclpy message class): {sum(self.skipped.values())} messages')
            lines += [f'       {topic:<40} {n}' for topic, n in sorted(self.skipped.items())]
        lines += [f'  warning: {text}' for text in self.warnings]
        lines.append(f'  out: {sum(self.messages_out.values())} messages')
        lines += [f'       {topic:<40} {n}' for topic, n in sorted(self.messages_out.items())]
        for node, text in sorted(self.node_status.items()):
            silent = 'NO OUTPUT (published nothing but /diagnostics); ' if node in self.silent else ''
            lines.append(f'  node {node}: {silent}{text}')
        lost = sum(self.lost.values())
        if self.live:  # per edge: player -> node (DDS), node sync queue, node -> recorder
            from mvg_ros.ros.flow import format_losses

            lines.append(f'  lost: {format_losses(self.lost)}')
        else:
            lines.append(f'  lost: {lost}' + ''.join(f'  {t}={n}' for t, n in sorted(self.lost.items())))
        lines.append(
            f'  wall {self.wall_s:.2f} s, {self.rate_hz:.1f} msg/s in '
            f'messages_in={self.total_in} messages_out={sum(self.messages_out.values())} lost={lost} '
            f'wall_s={self.wall_s:.3f} rate_hz={self.rate_hz:.2f}'
        )
        return '\n'.join(lines)


class _Inbound:
    """One wrapped subscription: seq numbers published to it, and messages received, in order."""

    __slots__ = ('sub', 'owner', 'topic', 'callback', 'message_only', 'expected', 'inbox')

    def __init__(self, sub: Any, owner: str) -> None:
        from rclpy.subscription import Subscription

        self.sub = sub
        self.owner = owner
        self.message_only = sub._callback_type is Subscription.CallbackType.MessageOnly
        self.topic: str = sub.topic_name
        self.callback: Callable[..., Any] = sub.callback
        self.expected: deque[int] = deque()
        self.inbox: deque[tuple[int, tuple[Any, ...]]] = deque()


class _CountingHandle:
    """Stands in for an rclpy publisher handle; calls ``before`` / ``after`` around each publish.

    ``defer(handle, data)`` is asked first with the message's CDR (a callback running in a
    concurrent batch): when it returns True the publish is held, and made later with
    :meth:`publish_raw` in the order the sequential run would have made it.
    """

    def __init__(
        self,
        inner: Any,
        before: Callable[[], None],
        after: Callable[[], None],
        deferring: Callable[[], list[tuple[Any, bytes]] | None],
    ) -> None:
        self._inner = inner
        self._before = before
        self._after = after
        self._deferring = deferring

    def __enter__(self) -> Any:
        return self._inner.__enter__()

    def __exit__(self, *exc: Any) -> Any:
        return self._inner.__exit__(*exc)

    def publish(self, msg: Any) -> None:
        held = self._deferring()
        if held is not None:
            from rclpy.serialization import serialize_message

            held.append((self, serialize_message(msg)))  # as it is now: the node may refill msg
            return
        self._before()
        self._inner.publish(msg)
        self._after()

    def publish_raw(self, data: bytes) -> None:
        held = self._deferring()
        if held is not None:
            held.append((self, bytes(data)))
            return
        self._before()
        self._inner.publish_raw(data)
        self._after()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)


class LockstepGraph:
    """Deterministic execution of a set of rclpy nodes sharing one context (see module doc).

    ``concurrent``: the callbacks the sequential order would run one after another, up to the
    next ``/clock`` delivery, run at once on a thread per node when they belong to different
    nodes (OpenCV, numpy and GTSAM release the GIL for their heavy work); what they publish is
    held and published afterwards in the sequential order, so the run, the sequence numbers and
    the recording are those of the sequential run. A node's own callbacks stay in order.
    """

    def __init__(
        self,
        context: Any,
        nodes: Sequence[Any],
        delivery_timeout_s: float = 2.0,
        warn: Callable[[str], None] | None = None,
        concurrent: bool = False,
    ) -> None:
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSCompatibility, qos_check_compatible

        self.delivery_timeout_s = delivery_timeout_s
        self.lost: Counter[str] = Counter()
        self._warn = warn or (lambda text: print(text, file=sys.stderr))
        self._compatible = lambda pub, sub: (
            qos_check_compatible(pub.qos_profile, sub.qos_profile)[0] != QoSCompatibility.ERROR
        )
        self._nodes = list(nodes)
        self._seq = 0
        self._inbound: list[_Inbound] = []
        self._routes: dict[int, tuple[Any, list[_Inbound]]] = {}  # id(publisher) -> (publisher, routes)
        self._timers: dict[int, Any] = {}
        self._shape: tuple[int, ...] = ()
        self.published: Counter[int] = Counter()  # id(publisher) -> messages published
        self.executor = SingleThreadedExecutor(context=context)
        for node in self._nodes:
            self.executor.add_node(node)
        self._held = threading.local()  # .publishes: the held publishes of a concurrent callback
        self._pool: ThreadPoolExecutor | None = None
        if concurrent and len(self._nodes) > 1:
            self._pool = ThreadPoolExecutor(max_workers=len(self._nodes), thread_name_prefix='lockstep')
        self.refresh()

    def _routed(self, pub: Any, ib: _Inbound) -> bool:
        return (
            ib.topic == pub.topic_name and ib.sub.msg_type is pub.msg_type and self._compatible(pub, ib.sub)
        )

    def refresh(self) -> None:
        """Wrap subscriptions, timers and publishers created since the last call; forget destroyed ones.

        Nodes may create entities late (e.g. ``lazy_subscription``); the ones created during a
        step take part in the lockstep from the next bag message on.
        """
        shape = tuple(_count(n.subscriptions) + _count(n.publishers) + _count(n.timers) for n in self._nodes)
        if shape == self._shape:
            return
        self._shape = shape
        subs = {id(sub): (node, sub) for node in self._nodes for sub in node.subscriptions}
        if any(id(ib.sub) not in subs for ib in self._inbound):
            self._inbound = [ib for ib in self._inbound if id(ib.sub) in subs]
            for _, routes in self._routes.values():
                routes[:] = [ib for ib in routes if id(ib.sub) in subs]
        known = {id(ib.sub) for ib in self._inbound}
        for key, (node, sub) in subs.items():
            if key not in known:
                ib = _Inbound(sub, node.get_fully_qualified_name())
                self._wrap_subscription(ib)
                for pub, routes in self._routes.values():
                    if self._routed(pub, ib):
                        routes.append(ib)
        for node in self._nodes:
            for timer in node.timers:
                self._timers.setdefault(id(timer), timer)
            for pub in node.publishers:
                if id(pub) not in self._routes:
                    routes = [ib for ib in self._inbound if self._routed(pub, ib)]
                    self._routes[id(pub)] = (pub, routes)
                    self._wrap_publisher(pub, routes)

    def _wrap_subscription(self, ib: _Inbound) -> None:
        self._inbound.append(ib)

        def receive(*args: Any) -> None:
            if not ib.expected:  # not published by this graph: ignored
                return
            ib.inbox.append((ib.expected.popleft(), args))

        if ib.message_only:
            ib.sub.callback = lambda msg: receive(msg)
        else:
            ib.sub.callback = lambda msg, info: receive(msg, info)

    def _wrap_publisher(self, pub: Any, routes: list[_Inbound]) -> None:
        # Wrap the rcl handle inside the Publisher (rclpy 7.1.6: ``Publisher.__publisher``), not
        # ``pub.publish``: a node may have bound ``pub.publish`` before the graph was built.
        def before() -> None:
            self._seq += 1
            self.published[id(pub)] += 1
            for ib in routes:
                ib.expected.append(self._seq)

        def after() -> None:
            self._take_available(routes)  # at once: a shallow keep-last queue cannot overflow

        pub._Publisher__publisher = _CountingHandle(
            pub._Publisher__publisher, before, after, lambda: getattr(self._held, 'publishes', None)
        )

    def wait_matched(self) -> None:
        """Wait (bounded) until every publisher sees every subscription routed to it."""
        deadline = time.monotonic() + self.delivery_timeout_s
        for pub, routes in self._routes.values():
            while pub.get_subscription_count() < len(routes) and time.monotonic() < deadline:
                self.executor.spin_once(timeout_sec=0.01)

    def _outstanding(self) -> int:
        return sum(len(ib.expected) for ib in self._inbound)

    def _take_available(self, inbound: Iterable[_Inbound] | None = None) -> None:
        """Take, straight from the subscriptions, every message still expected that has arrived."""
        for ib in self._inbound if inbound is None else inbound:
            while ib.expected:
                with ib.sub.handle:
                    got = ib.sub.handle.take_message(ib.sub.msg_type, ib.sub.raw)
                if got is None:
                    break
                ib.inbox.append((ib.expected.popleft(), (got[0],) if ib.message_only else tuple(got)))

    def _fire_ready_timers(self) -> bool:
        """Run, in creation order, every timer that is due on its (sim) clock; True if any ran."""
        ready = [timer for timer in self._timers.values() if not timer.is_canceled() and timer.is_ready()]
        for timer in ready:
            with timer.handle:
                timer.handle.call_timer()
            timer.callback()
        return bool(ready)

    def _settle(self) -> None:
        """Wait until everything published has arrived and no timer is due.

        In-process delivery is normally immediate, so messages are taken directly; the executor
        only serves as a bounded wait for late ones (its subscription callbacks queue them too).
        """
        while True:
            self._take_available()
            waiting = self._outstanding()
            deadline = time.monotonic() + self.delivery_timeout_s
            while waiting:
                self.executor.spin_once(timeout_sec=0.005)
                self._take_available()
                now_waiting = self._outstanding()
                if now_waiting < waiting:
                    waiting, deadline = now_waiting, time.monotonic() + self.delivery_timeout_s
                elif time.monotonic() > deadline:
                    self._give_up()
                    break
            if not self._fire_ready_timers():
                return

    def _give_up(self) -> None:
        for ib in self._inbound:
            if ib.expected:
                self.lost[ib.topic] += len(ib.expected)
                self._warn(
                    f'lockstep: {len(ib.expected)} message(s) on {ib.topic} not received by {ib.owner} '
                    f'within {self.delivery_timeout_s} s; counted as lost'
                )
                ib.expected.clear()

    def _next_batch(self) -> list[_Inbound]:
        """The callbacks to run now, in sequence order.

        The lowest-sequence one; with ``concurrent`` also those after it, up to the first one of
        a node already in the batch or of ``/clock``: publishes held to the end of the batch then
        come in the sequential order.
        """
        heads = sorted((ib.inbox[0][0], k) for k, ib in enumerate(self._inbound) if ib.inbox)
        if not heads:
            return []
        first = self._inbound[heads[0][1]]
        if self._pool is None or first.topic == CLOCK_TOPIC:
            return [first]
        batch: list[_Inbound] = []
        owners: set[str] = set()
        for _, k in heads:
            ib = self._inbound[k]
            if ib.topic == CLOCK_TOPIC or ib.owner in owners:  # a clock step may make timers due;
                break  # a node's second callback would publish before the next node's first
            owners.add(ib.owner)
            batch.append(ib)
        return batch

    def _run_held(self, ib: _Inbound, args: tuple[Any, ...]) -> list[tuple[Any, bytes]]:
        """Run one callback on a worker thread, holding what it publishes."""
        self._held.publishes = held = []
        try:
            ib.callback(*args)
        finally:
            self._held.publishes = None
        return held

    def drain(self) -> None:
        """Run every queued callback in sequence order until the graph is idle."""
        while True:
            self.refresh()
            self._settle()
            batch = self._next_batch()
            if not batch:
                return
            calls = [(ib, ib.inbox.popleft()[1]) for ib in batch]
            if len(calls) == 1:
                ib, args = calls[0]
                ib.callback(*args)
                continue
            assert self._pool is not None
            futures = [self._pool.submit(self._run_held, ib, args) for ib, args in calls]
            for future in futures:  # in sequence order: the publishes as the sequential run made them
                for handle, data in future.result():
                    handle.publish_raw(data)
                self._take_available()

    def shutdown(self) -> None:
        """Stop the executor and the worker threads (the nodes stay; their owner destroys them)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
        self.executor.shutdown(timeout_sec=1.0)


def recorded_topics(nodes: Iterable[Any], exclude: Iterable[str] = ()) -> dict[str, tuple[Any, Any]]:
    """Topic -> (message class, recorder QoS) of what the nodes publish, minus EXCLUDED_TOPICS, ``exclude``.

    The recorder is reliable unless some publisher of the topic is best effort, keeps 1000
    messages, and is volatile (matches volatile and transient-local publishers).
    """
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    skip = EXCLUDED_TOPICS | set(exclude)
    found: dict[str, tuple[Any, bool]] = {}
    for node in nodes:
        for pub in node.publishers:
            topic = pub.topic_name
            if topic in skip:
                continue
            best_effort = pub.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT
            if topic in found:
                cls, was_best_effort = found[topic]
                if cls is not pub.msg_type:
                    raise BagError(
                        f'topic {topic} is published as {msgtype_of(cls)} and as {msgtype_of(pub.msg_type)}'
                    )
                best_effort = best_effort or was_best_effort
            found[topic] = (pub.msg_type, best_effort)
    return {
        topic: (
            cls,
            QoSProfile(
                history=HistoryPolicy.KEEP_LAST,
                depth=1000,
                reliability=ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE,
                durability=DurabilityPolicy.VOLATILE,
            ),
        )
        for topic, (cls, best_effort) in found.items()
    }


@contextmanager
def _discovery_range(value: str) -> Iterator[None]:
    old = os.environ.get(_DISCOVERY_VAR)
    os.environ[_DISCOVERY_VAR] = value
    try:
        yield
    finally:
        if old is None:
            del os.environ[_DISCOVERY_VAR]
        else:
            os.environ[_DISCOVERY_VAR] = old


@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Within the block SIGTERM raises KeyboardInterrupt (main thread only), so cleanup runs."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: FrameType | None) -> None:
        exc = KeyboardInterrupt(f'signal {signum}')
        exc.signum = signum  # type: ignore[attr-defined]  # the CLI exits 128 + signum (143)
        raise exc

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


class GraphRunner:
    """Nodes + feeder + recorder in one private context, run in lockstep over bag messages."""

    def __init__(
        self,
        writer: BagWriter,
        nodes: Sequence[str],
        bag_types: Mapping[str, str],
        params_file: str | Path | None = None,
        namespace: str = NAMESPACE,
        remaps: Sequence[str] = (),
        extra_parameters: Mapping[str, Any] | None = None,
        delivery_timeout_s: float = 2.0,
        warn: Callable[[str], None] | None = None,
        exclude: Sequence[str] = (),
        tf: bool | None = False,
        concurrent: bool = False,
    ) -> None:
        import rclpy

        from mvg_ros.ros.dds import default_to_loopback

        self.writer = writer
        self.node_names = list(nodes)
        self.fed: dict[str, Any] = {}  # bag topic -> feeder publisher
        self.unfed: list[str] = []  # bag topics without an rclpy message class
        self._nodes: list[Any] = []
        self.graph: LockstepGraph | None = None
        self.warnings: list[str] = []  # params-file entries and remaps no node uses
        self._tf_option = tf
        default_to_loopback()
        self.context = rclpy.Context()
        with _discovery_range('OFF'):  # nothing outside this process can reach the run
            rclpy.init(args=[], context=self.context)
            try:
                self._build(bag_types, params_file, namespace, remaps, extra_parameters, exclude)
            except BaseException:
                self.close()
                raise
        self.graph = LockstepGraph(self.context, self._nodes, delivery_timeout_s, warn, concurrent)
        self.graph.wait_matched()

    def _build(
        self,
        bag_types: Mapping[str, str],
        params_file: str | Path | None,
        namespace: str,
        remaps: Sequence[str],
        extra_parameters: Mapping[str, Any] | None,
        exclude: Sequence[str],
    ) -> None:
        import rclpy
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
        from rosgraph_msgs.msg import Clock

        from mvg_ros.ros.graph_check import graph_warnings
        from mvg_ros.ros.up import create_nodes

        graph_nodes = create_nodes(
            self.node_names, self.context, namespace, params_file, remaps, extra_parameters, True
        )
        self._nodes += graph_nodes
        self.warnings = graph_warnings(graph_nodes, params_file, remaps)
        feeder = rclpy.create_node('mvg_ros_bag_feeder', context=self.context)
        self._nodes.append(feeder)
        recorder_node = rclpy.create_node('mvg_ros_bag_recorder', context=self.context)
        self._nodes.append(recorder_node)

        # Feed every bag topic (a lazily subscribing node may want it later); check the types
        # of the topics the nodes subscribe to now.
        subscribed: dict[str, Any] = {}
        for node in graph_nodes:
            for sub in node.subscriptions:
                subscribed.setdefault(sub.topic_name, sub.msg_type)
        reliable = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE
        )
        for topic, msgtype in sorted(bag_types.items()):
            if topic == CLOCK_TOPIC:
                continue
            try:
                cls = message_class(msgtype)
            except BagError:
                if topic in subscribed:
                    raise
                self.unfed.append(topic)
                continue
            if topic in subscribed and cls is not subscribed[topic]:
                wanted = msgtype_of(subscribed[topic])
                raise BagError(f'topic {topic}: the bag holds {msgtype}, a node subscribes {wanted}')
            self.fed[topic] = feeder.create_publisher(cls, topic, reliable)
        self._clock_pub = feeder.create_publisher(Clock, CLOCK_TOPIC, reliable)
        self._clock_cls = Clock

        self._graph_nodes, self._exclude = graph_nodes, list(exclude)
        frames = _frame_deriver(graph_nodes, self._tf_option)
        self.recorder = Recorder(recorder_node, self.writer, self._exclude, frames)
        self._publisher_count = -1
        self._update_recorder()

    @property
    def graph_nodes(self) -> list[Any]:
        """The nodes of the graph (not the feeder and recorder)."""
        return list(self._graph_nodes)

    def set_tf(self, tf: bool | None) -> None:
        """Record the derived ``/tf_static`` and ``/tf`` from now on, or not (``tf`` as in run_bag)."""
        self.recorder.frames = _frame_deriver(self._graph_nodes, tf)

    def _update_recorder(self) -> None:
        """Record every topic the nodes publish, including publishers created after start."""
        count = sum(_count(node.publishers) for node in self._graph_nodes)
        if count == self._publisher_count:
            return
        self._publisher_count = count
        for topic, (cls, qos) in sorted(recorded_topics(self._graph_nodes, self._exclude).items()):
            self.recorder.add(topic, cls, qos)

    def feed(self, topic: str, data: bytes, stamp_ns: int) -> None:
        """Publish /clock = stamp_ns, then the raw message; run the graph until idle.

        The CDR is decoded once first (cheap: arrays are bulk copies) so that a corrupted
        message is a BagError naming topic and stamp instead of a silent loss inside DDS.
        """
        _check_cdr(topic, data, self.fed[topic].msg_type, stamp_ns)
        self._update_recorder()
        self.recorder.set_time(stamp_ns)
        self.recorder.observe_input(topic, msgtype_of(self.fed[topic].msg_type), data)
        self._clock_pub.publish(self._clock_cls(clock=ns_to_stamp(stamp_ns)))
        self.fed[topic].publish(data)
        assert self.graph is not None
        try:
            self.graph.drain()
        except RuntimeError as exc:  # rclpy could not take (deserialise) the message
            raise BagError(f'{topic} at {stamp_ns} ns: message could not be delivered: {exc}') from exc

    def replay(
        self,
        bag: str | Path,
        replace: Callable[[str, bytes], bytes],
        tail_s: float,
        messages_in: dict[str, int],
        after_step: Callable[[bool], bool],
    ) -> bool:
        """Feed every fed topic's messages of ``bag``, then ``tail_s`` of clock steps; True if stopped early.

        ``replace(topic, cdr)``: what is fed instead (``--camera-info``). ``messages_in`` counts the
        messages fed per topic as they are (an interrupted run shows how far it got).
        ``after_step(from_bag)`` runs after each step (a bag message, or a clock step of the tail);
        False stops the replay there. The tail advances in 0.1 s steps, as a player's /clock would:
        each timer fires at its due time (one jump to the end fired a 1 Hz timer once, late, with a
        stretched rate window).
        """
        last_ns = None
        for msg in read_messages(bag, topics=sorted(self.fed)):
            self.feed(msg.topic, replace(msg.topic, msg.data), msg.stamp_ns)
            messages_in[msg.topic] = messages_in.get(msg.topic, 0) + 1
            last_ns = msg.stamp_ns
            if not after_step(True):
                return True
        if last_ns is not None and tail_s > 0:
            end_ns = last_ns + round(tail_s * 1e9)
            for clock_ns in range(last_ns + _TAIL_STEP_NS, end_ns + _TAIL_STEP_NS, _TAIL_STEP_NS):
                self.advance_clock(min(clock_ns, end_ns))
                if not after_step(False):
                    return True
        return False

    def advance_clock(self, stamp_ns: int) -> None:
        """Publish /clock = stamp_ns with no message and run the graph until idle.

        Timers due by then fire (e.g. a node's 1 Hz /diagnostics), so periodic outputs that
        summarise the last messages are recorded too.
        """
        self.recorder.set_time(stamp_ns)
        self._clock_pub.publish(self._clock_cls(clock=ns_to_stamp(stamp_ns)))
        assert self.graph is not None
        self.graph.drain()

    def unsubscribed(self) -> list[str]:
        """Fed topics that no node subscribes to (now)."""
        subscribed = {sub.topic_name for node in self._graph_nodes for sub in node.subscriptions}
        return sorted(t for t in self.fed if t not in subscribed)

    def missing(self) -> list[str]:
        """Topics the nodes subscribe to that neither the bag nor any node publishes (now)."""
        published = set(self.fed) | {pub.topic_name for node in self._graph_nodes for pub in node.publishers}
        subscribed = {sub.topic_name for node in self._graph_nodes for sub in node.subscriptions}
        return sorted(subscribed - published - {CLOCK_TOPIC, '/parameter_events'})

    def node_report(self) -> tuple[list[str], dict[str, str]]:
        """(nodes that published nothing but diagnostics, node -> diagnostic state worth showing).

        The state is the node's own DiagnosticStatus when not OK (calibration error, sync warning)
        and, for a silent node, its synchroniser's explanation (``sync_explanation()``), which
        names offsets and missing inputs even before the sync warning is due.
        """
        from mvg_ros.ros.diagnostics import LEVEL_NAMES, OK

        assert self.graph is not None
        quiet_topics = EXCLUDED_TOPICS | {'/diagnostics'}
        silent, status = [], {}
        for node in self._graph_nodes:
            name = node.get_fully_qualified_name()
            pubs = [p for p in node.publishers if p.topic_name not in quiet_topics]
            out = sum(self.graph.published[id(p)] for p in pubs)
            parts = []
            diag = getattr(node, 'diag', None)
            if diag is not None and diag.level != OK:
                parts.append(f'{LEVEL_NAMES[diag.level]} {diag.status().message}')
            if out == 0:
                silent.append(name)
                explain = getattr(node, 'sync_explanation', None)
                if callable(explain) and (text := explain()):
                    parts.append(f'sync: {text}')
            if parts or out == 0:
                status[name] = '; '.join(parts) or 'no diagnostics to explain it'
        return silent, status

    def close(self) -> None:
        """Destroy every node and shut the context down (idempotent)."""
        if self.graph is not None:
            self.graph.shutdown()
            self.graph = None
        for node in self._nodes:
            node.destroy_node()
        self._nodes = []
        self.context.try_shutdown()


def run_bag(
    bag: str | Path,
    out_bag: str | Path,
    nodes: str | Sequence[str],
    params_file: str | Path | None = None,
    namespace: str = NAMESPACE,
    remaps: Sequence[str] = (),
    progress: bool = True,
    extra_parameters: Mapping[str, Any] | None = None,
    overwrite: bool = False,
    storage: str = 'mcap',
    delivery_timeout_s: float = 2.0,
    exclude: Sequence[str] = (),
    tail_s: float = 1.0,
    tf: bool | None = None,
    compress: bool = False,
    camera_info: str | None = None,
    concurrent: bool = False,
) -> RunSummary:
    """Feed ``bag`` through ``nodes`` in lockstep with sim time; record their outputs in ``out_bag``.

    ``nodes``: registry names or ``module:Class`` (list or ``'a,b'``). ``remaps``: ``from:=to``.
    ``extra_parameters``: ``{name: value}`` given to every node (overrides ``params_file``); on
    top of them every node gets ``backend_async:=false`` (nodes that do not declare it ignore it):
    a node's background work must run inline for a lockstep run to be deterministic.
    ``exclude``: node output topics not to record (e.g. ``/diagnostics``, whose processing times
    are wall-clock measurements and so differ between runs). ``tail_s``: after the last message
    the sim clock advances this many seconds more, so periodic outputs (the nodes' 1 Hz
    /diagnostics) report the whole bag; 0 stops at the last message. ``tf``: record the derived
    ``/tf_static`` and ``/tf`` (:mod:`mvg_ros.bag.frames`); None = when a node publishes an ``odom``
    nav_msgs/Odometry. ``compress``: zstd-chunked MCAP. ``camera_info``: ``LEFT.yaml,RIGHT.yaml``
    replace the bag's camera_info (:mod:`mvg_ros.bag.camera_info_override`). ``concurrent``: the
    nodes' callbacks of one step run on a thread per node (:class:`LockstepGraph`); False runs
    them one at a time (the same recording). The nodes that exchange no topic in processes of their
    own: :func:`mvg_ros.bag.process_run.run_bag_processes` (per topic the same recording).
    The output bag is closed and readable after an error, SIGINT or SIGTERM (KeyboardInterrupt
    is re-raised after closing). Raises BagError / ParameterError on bad input.
    """
    from tqdm import tqdm

    from mvg_ros.ros.up import parse_node_list

    names = parse_node_list(nodes)
    check_output_outside(out_bag, bag, what='--out')
    keep_big_buffers()  # clouds of 10-20 MB per frame: reuse freed buffers (mvg_ros/ros/memory.py)
    types_counts = bag_topics(bag)
    replace = _camera_info_override(camera_info, types_counts)
    summary = RunSummary(str(bag), str(out_bag), names)
    start = time.monotonic()
    runner: GraphRunner | None = None
    bar = None
    with (
        sigterm_as_interrupt(),
        BagWriter(
            out_bag, storage=storage, keep_partial=True, overwrite=overwrite, compress=compress
        ) as writer,
    ):
        try:
            try:
                runner = GraphRunner(
                    writer,
                    names,
                    {topic: msgtype for topic, (msgtype, _) in types_counts.items()},
                    params_file,
                    namespace,
                    remaps,
                    {**(extra_parameters or {}), **LOCKSTEP_PARAMETERS},
                    delivery_timeout_s,
                    warn=lambda text: tqdm.write(text, file=sys.stderr),
                    exclude=exclude,
                    tf=tf,
                    concurrent=concurrent,
                )
            except BaseException:
                writer.abort()  # the graph never started (bad --params, node, remap): leave no empty bag
                raise
            summary.skipped = {t: types_counts[t][1] for t in runner.unfed}
            for text in runner.warnings:
                print(f'mvg-ros run: warning: {text}', file=sys.stderr)
            total = sum(types_counts[t][1] for t in runner.fed)
            bar = tqdm(
                total=total, unit='msg', desc='run', file=sys.stderr, disable=not progress, leave=False
            )
            if runner.fed:
                progress_bar = bar

                def step_done(from_bag: bool) -> bool:
                    if from_bag:
                        progress_bar.update()
                    return True

                try:
                    runner.replay(bag, replace, tail_s, summary.messages_in, step_done)
                except BagError as exc:
                    # unreadable input (a damaged chunk, a corrupted message): no output bag; a
                    # failed output (full disk) keeps what it holds
                    if not isinstance(exc, BagWriteError):
                        writer.abort()
                    raise
        except KeyboardInterrupt:
            summary.interrupted = True
            raise
        finally:
            if bar is not None:
                bar.close()
            if runner is not None:
                summary.lost = dict(runner.graph.lost) if runner.graph is not None else {}
                summary.warnings = list(runner.warnings)
                if runner.graph is not None:
                    summary.unsubscribed = runner.unsubscribed()
                    summary.missing = runner.missing()
                    summary.silent, summary.node_status = runner.node_report()
                runner.close()
            summary.messages_out = dict(writer.counts)
            summary.wall_s = time.monotonic() - start
            if summary.interrupted:  # with or without --no-progress: what was done so far
                print(summary.format(), file=sys.stderr)
    return summary


class Recorder:
    """Writes raw messages at the current sim time, and the TF derived from them (thread-safe).

    The one recorder of both runs: the lockstep runner adds the nodes' topics as they appear,
    the live player adds them and discovers others. ``frames``: a :class:`mvg_ros.bag.frames.
    FrameDeriver` (``/tf_static``, ``/tf``) fed every recorded message and every played input.
    """

    def __init__(self, node: Any, writer: BagWriter, ignore: Iterable[str] = (), frames: Any = None) -> None:
        self.node = node
        self.writer = writer
        self.frames = frames
        self.now_ns = 0
        self.ignore = set(ignore) | EXCLUDED_TOPICS | {CLOCK_TOPIC}
        self._lock = threading.Lock()
        self.subs: dict[str, Any] = {}

    def add(self, topic: str, cls: Any, qos: Any) -> None:
        """Subscribe (raw) to ``topic`` unless already recorded or ignored."""
        if topic in self.subs or topic in self.ignore:
            return
        msgtype = msgtype_of(cls)

        def record(data: bytes) -> None:
            with self._lock:
                self.writer.write_raw(topic, msgtype, data, self.now_ns)
                self._derive(topic, msgtype, data)

        self.subs[topic] = self.node.create_subscription(cls, topic, record, qos, raw=True)

    def observe_input(self, topic: str, msgtype: str, data: bytes) -> None:
        """A played (bag) message: not recorded, but its frames are (camera_info, ground truth)."""
        with self._lock:
            self._derive(topic, msgtype, data)

    def _derive(self, topic: str, msgtype: str, data: bytes) -> None:
        if self.frames is not None:
            from mvg_ros.bag.frames import TF_TYPE

            for tf_topic, cdr in self.frames.observe(topic, msgtype, data, self.now_ns):
                self.writer.write_raw(tf_topic, TF_TYPE, cdr, self.now_ns)

    def discover(self, only: Iterable[str] | None = None) -> list[str]:
        """Subscribe to graph topics not yet recorded (``only``: just these, even if ignored).

        The recorder is best effort if any publisher of the topic is. Returns the topics added.
        """
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        wanted = None if only is None else set(only)
        added = []
        for topic, types in self.node.get_topic_names_and_types():
            if topic in self.subs or len(types) != 1:
                continue
            if (wanted is None and topic in self.ignore) or (wanted is not None and topic not in wanted):
                continue
            infos = self.node.get_publishers_info_by_topic(topic)
            if not infos:
                continue
            best_effort = any(i.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT for i in infos)
            try:
                cls = message_class(types[0])
            except BagError:
                self.ignore.add(topic)
                continue
            qos = QoSProfile(
                history=HistoryPolicy.KEEP_LAST,
                depth=1000,
                reliability=ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE,
                durability=DurabilityPolicy.VOLATILE,
            )
            self.ignore.discard(topic)
            self.add(topic, cls, qos)
            added.append(topic)
        return added

    def set_time(self, stamp_ns: int) -> None:
        """Sim time stamped on recorded messages from now on."""
        with self._lock:
            self.now_ns = stamp_ns


def play_live(
    bag: str | Path,
    out_bag: str | Path,
    nodes: str | Sequence[str] | None = None,
    rate: float = 1.0,
    record: Sequence[str] | None = None,
    params_file: str | Path | None = None,
    namespace: str = NAMESPACE,
    remaps: Sequence[str] = (),
    progress: bool = True,
    extra_parameters: Mapping[str, Any] | None = None,
    overwrite: bool = False,
    wait_s: float = 1.0,
    linger_s: float = 1.0,
    exclude: Sequence[str] = (),
    compress: bool = False,
    reliable: bool = False,
    tf: bool | None = None,
    camera_info: str | None = None,
) -> RunSummary:
    """Publish ``bag`` over DDS at ``rate`` x real time with ``/clock`` (no lockstep), and record.

    Nodes named in ``nodes`` run in this process, each on an executor of its own (sim time), and their
    outputs are recorded; nodes in other processes are reached over DDS (loopback by default).
    Recorded: the in-process nodes' topics, the ``record`` topics, and if neither is given
    every topic that appears on the graph and is not in the bag. ``wait_s``: discovery time
    before the first message (with ``record``: at most that long, playback starts once the
    recorded topics have publishers and every discovered endpoint is matched; BagError if a
    recorded topic has no publisher by then); ``linger_s``: recording time after the last one;
    ``exclude``: topics never recorded. During the linger the sim clock keeps advancing (at
    ``rate``), so the nodes' timers fire and their last ``/diagnostics`` cover the whole bag.

    Losses are counted (:mod:`mvg_ros.ros.flow`): what the player sent per topic, what each node
    received, dropped and published (its diagnostics; in-process nodes are read directly) and what
    the recorder wrote give ``summary.lost`` per edge; the player publishes them on ``/diagnostics``
    (status ``/mvg_ros_bag_player``, also written into ``out_bag``). ``reliable``: reliable
    keep-all QoS end to end (the player's publishers and, as parameters, the in-process nodes'
    inputs and outputs; give nodes in other processes the same, e.g. ``mvg-ros up --reliable``).
    ``tf``: record the derived ``/tf_static`` and ``/tf`` as :func:`run_bag` does (None: when an
    in-process node publishes ``odom``). ``camera_info``: as :func:`run_bag`'s.
    Output log times are the sim time at reception. Not deterministic (real DDS timing).
    """
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from tqdm import tqdm

    from mvg_ros.errors import ParameterError
    from mvg_ros.ros.dds import default_to_loopback
    from mvg_ros.ros.flow import PLAYER_STATUS, StatusListener, losses
    from mvg_ros.ros.node_main import spin_until
    from mvg_ros.ros.up import RELIABLE_PARAMETERS, create_nodes, parse_node_list

    if not rate > 0:
        raise ParameterError(f'--rate {rate}: must be > 0')
    names = parse_node_list(nodes) if nodes else []
    check_output_outside(out_bag, bag, what='--out')
    keep_big_buffers()
    types_counts = bag_topics(bag)
    replace = _camera_info_override(camera_info, types_counts)
    classes: dict[str, Any] = {}
    for topic, (msgtype, _) in sorted(types_counts.items()):
        if topic == CLOCK_TOPIC:
            continue
        try:
            classes[topic] = message_class(msgtype)
        except BagError as exc:
            print(f'mvg-ros run --live: {topic} not played: {exc}', file=sys.stderr)
    summary = RunSummary(str(bag), str(out_bag), names or ['(external)'], live=True)
    default_to_loopback()
    context = rclpy.Context()
    rclpy.init(args=[], context=context)
    graph_nodes: list[Any] = []
    executors: list[Any] = []
    spinners: list[threading.Thread] = []
    stop_spinning = threading.Event()
    bar = None
    report = None
    report_ns = 0
    recorder_subs: dict[str, Any] = {}
    start = time.monotonic()
    try:
        with (
            sigterm_as_interrupt(),
            BagWriter(out_bag, keep_partial=True, overwrite=overwrite, compress=compress) as writer,
        ):
            try:
                try:
                    qos_parameters = RELIABLE_PARAMETERS if reliable else {}
                    graph_nodes = create_nodes(
                        names, context, namespace, params_file, remaps,
                        {**qos_parameters, **(extra_parameters or {})}, True,
                    )
                except BaseException:
                    writer.abort()  # no node started (bad --params, node, remap): leave no empty bag
                    raise
                in_process = list(graph_nodes)
                from mvg_ros.ros.graph_check import graph_warnings

                summary.warnings = graph_warnings(graph_nodes, params_file, remaps) if names else []
                for text in summary.warnings:
                    print(f'mvg-ros run: warning: {text}', file=sys.stderr)
                feeder = rclpy.create_node('mvg_ros_bag_player', context=context)
                graph_nodes.append(feeder)
                recorder_node = rclpy.create_node('mvg_ros_bag_recorder', context=context)
                graph_nodes.append(recorder_node)
                frames = _frame_deriver(in_process, tf)
                recorder = Recorder(recorder_node, writer, [*classes, *exclude], frames)
                for topic, (cls, qos) in sorted(recorded_topics(graph_nodes[:-2], exclude).items()):
                    recorder.add(topic, cls, qos)
                wanted = list(record or [])
                if not names and not wanted:
                    recorder_node.create_timer(0.2, recorder.discover)
                qos = QoSProfile(
                    history=HistoryPolicy.KEEP_ALL if reliable else HistoryPolicy.KEEP_LAST,
                    depth=10,
                    reliability=ReliabilityPolicy.RELIABLE,
                )
                pubs = {t: feeder.create_publisher(cls, t, qos) for t, cls in classes.items()}
                clock_pub = feeder.create_publisher(Clock, CLOCK_TOPIC, qos)
                own = {PLAYER_STATUS, *(n.get_fully_qualified_name() for n in in_process)}
                statuses = StatusListener(recorder_node, skip=own)
                status_qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
                status_pub = feeder.create_publisher(DiagnosticArray, '/diagnostics', status_qos)
                # Each node on a single-threaded executor of its own (as in `mvg-ros up`); player
                # and recorder on one more, so they never compete with the nodes' callbacks.
                executors = []
                for group in [[node] for node in graph_nodes[:-2]] + [graph_nodes[-2:]]:
                    executors.append(SingleThreadedExecutor(context=context))
                    for node in group:
                        executors[-1].add_node(node)
                spinners = [
                    threading.Thread(target=spin_until, args=(ex, stop_spinning), daemon=True)
                    for ex in executors
                ]
                for spinner in spinners:
                    spinner.start()
                deadline = time.monotonic() + wait_s
                while wanted and time.monotonic() < deadline:  # explicit topics: wait for publishers
                    for topic in recorder.discover(only=wanted):
                        wanted.remove(topic)
                    time.sleep(0.05)
                if wanted:
                    raise BagError(f'--record {", ".join(wanted)}: no publisher seen within {wait_s} s')
                if record:  # everything discovered so far must be matched before playing, and stay so
                    # for _SETTLE_S with no new subscriber discovered meanwhile; some played topic must
                    # have one: a remote node's subscriptions can be discovered seconds after its publishers
                    settled_since, seen = None, None
                    while time.monotonic() < deadline:
                        counts = tuple(feeder.count_subscribers(t) for t in sorted(pubs))
                        if not (any(counts) and counts == seen and _all_matched(feeder, pubs, recorder)):
                            settled_since, seen = None, counts
                        elif settled_since is None:
                            settled_since = time.monotonic()
                        elif time.monotonic() - settled_since >= _SETTLE_S:
                            break
                        time.sleep(0.05)
                else:  # nobody to wait for in particular: give discovery the full time
                    time.sleep(max(0.0, deadline - time.monotonic()))
                total = sum(n for t, (_, n) in types_counts.items() if t in classes)
                bar = tqdm(
                    total=total, unit='msg', desc='live', file=sys.stderr, disable=not progress, leave=False
                )
                wall0 = None
                failed: dict[str, int] = {}
                last_ns = 0
                for msg in read_messages(bag, topics=sorted(classes)):
                    data = replace(msg.topic, msg.data)
                    if wall0 is None:
                        wall0, bag0 = time.monotonic(), msg.stamp_ns
                    delay = wall0 + (msg.stamp_ns - bag0) / 1e9 / rate - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                    _check_cdr(msg.topic, data, classes[msg.topic], msg.stamp_ns)
                    recorder.set_time(msg.stamp_ns)
                    recorder.observe_input(msg.topic, msgtype_of(classes[msg.topic]), data)
                    clock_pub.publish(Clock(clock=ns_to_stamp(msg.stamp_ns)))
                    try:
                        pubs[msg.topic].publish(data)
                    except _rclpy_error() as exc:  # e.g. a keep-all queue still full after its blocking time
                        failed[msg.topic] = failed.get(msg.topic, 0) + 1
                        tqdm.write(f'mvg-ros run --live: {msg.topic}: publish failed: {exc}', file=sys.stderr)
                    else:
                        summary.messages_in[msg.topic] = summary.messages_in.get(msg.topic, 0) + 1
                    last_ns = msg.stamp_ns
                    bar.update()
                # linger: the sim clock goes on (timers fire; the nodes' diagnostics cover the bag);
                # then, if a node's counts do not balance yet, up to 2 s more for its next status
                end = time.monotonic() + linger_s
                settle = end + max(2.0, linger_s)
                while time.monotonic() < end or (
                    time.monotonic() < settle
                    and not _balanced(summary.messages_in, statuses, in_process, writer.counts, recorder.subs)
                ):
                    time.sleep(0.1)
                    last_ns += round(0.1 * rate * 1e9)
                    recorder.set_time(last_ns)
                    clock_pub.publish(Clock(clock=ns_to_stamp(last_ns)))
                flows = [_node_flow(node, publish=True) for node in in_process] + statuses.flows()
                summary.lost = losses(
                    summary.messages_in, [f for f in flows if f is not None], writer.counts, recorder.subs
                )
                summary.lost.update({f'{t} player publish failed': n for t, n in failed.items()})
                report = _player_status(summary.messages_in, writer.counts, summary.lost, last_ns)
                report_ns, recorder_subs = last_ns, recorder.subs
                status_pub.publish(report)
                time.sleep(0.2)  # to the recorder (if it records /diagnostics) and other listeners
            except KeyboardInterrupt:
                summary.interrupted = True
                raise
            finally:
                if bar is not None:
                    bar.close()
                stop_spinning.set()
                for spinner in spinners:
                    spinner.join(timeout=2.0)
                for ex in executors:
                    ex.shutdown(timeout_sec=1.0)
                summary.messages_out = dict(writer.counts)
                if report is not None and '/diagnostics' not in recorder_subs:
                    writer.write('/diagnostics', report, report_ns)  # the loss report stays with the bag
    finally:
        for node in graph_nodes:
            node.destroy_node()
        context.try_shutdown()
        summary.wall_s = time.monotonic() - start
        if summary.interrupted:  # with or without --no-progress: what was done so far
            print(summary.format(), file=sys.stderr)
    return summary


def _camera_info_override(
    camera_info: str | None, types_counts: Mapping[str, tuple[str, int]]
) -> Callable[[str, bytes], bytes]:
    """What replaces a played message's CDR: the ``--camera-info`` files' camera_info, or nothing."""
    if not camera_info:
        return lambda topic, data: data
    from mvg_ros.bag.camera_info_override import CameraInfoOverride

    return CameraInfoOverride(camera_info, {t: msgtype for t, (msgtype, _) in types_counts.items()})


def _node_flow(node: Any, publish: bool = False) -> Any:
    """The NodeFlow of an in-process node (read now, exact), or None if it keeps no counts.

    ``publish``: the node also publishes this status on ``/diagnostics`` now, so the last status
    recorded is the one the loss report was made from.
    """
    from mvg_ros.ros.flow import flow_of

    status = getattr(node, 'flow_status', None)
    if not callable(status):
        return None
    flow = flow_of(status())
    if publish:
        node.diag.publish()
    return flow


def _balanced(
    sent: Mapping[str, int],
    statuses: Any,
    in_process: Sequence[Any],
    recorded: Mapping[str, int],
    recording: Iterable[str],
) -> bool:
    """True when nothing counted is still in flight.

    Every node that counts has received all the player sent it, and the recorder all they
    published on the topics it records.
    """
    flows = [f for f in [_node_flow(n) for n in in_process] if f is not None] + statuses.flows()
    recording = set(recording)
    inputs = all(n >= sent[t] for f in flows for t, n in f.received.items() if t in sent)
    outputs = all(recorded.get(t, 0) >= n for f in flows for t, n in f.published.items() if t in recording)
    return inputs and outputs


def _player_status(
    sent: Mapping[str, int], recorded: Mapping[str, int], lost: Mapping[str, int], stamp_ns: int
) -> Any:
    """The player's DiagnosticArray: sent / recorded per topic, lost per edge; WARN if anything was lost."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    from mvg_ros.ros.diagnostics import OK, WARN
    from mvg_ros.ros.flow import PLAYER_STATUS, format_losses

    total = sum(lost.values())
    values = [KeyValue(key=f'sent {t}', value=str(n)) for t, n in sorted(sent.items())]
    values += [KeyValue(key=f'recorded {t}', value=str(n)) for t, n in sorted(recorded.items())]
    values += [KeyValue(key=f'lost {edge}', value=str(n)) for edge, n in lost.items()]
    values.append(KeyValue(key='lost', value=str(total)))
    status = DiagnosticStatus(
        level=(WARN if total else OK).to_bytes(1, 'little'),
        name=PLAYER_STATUS,
        message=f'lost {format_losses(lost)}' if total else f'nothing lost ({len(lost)} edges checked)',
        values=values,
    )
    msg = DiagnosticArray(status=[status])
    msg.header.stamp = ns_to_stamp(stamp_ns)
    return msg


def _rclpy_error() -> type[BaseException]:
    from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

    return _rclpy.RCLError  # type: ignore[no-any-return]


def _all_matched(feeder: Any, pubs: Mapping[str, Any], recorder: Recorder) -> bool:
    """Every subscriber of a played topic and every publisher of a recorded one is matched."""
    if any(pub.get_subscription_count() < feeder.count_subscribers(topic) for topic, pub in pubs.items()):
        return False
    return all(
        sub.get_publisher_count() >= recorder.node.count_publishers(t) for t, sub in recorder.subs.items()
    )


def _frame_deriver(nodes: Sequence[Any], tf: bool | None) -> Any:
    """A FrameDeriver with the odometry node's extrinsic and frames, or None when TF is off.

    ``tf`` None: on when a node publishes nav_msgs/Odometry on a topic named ``odom``.
    """
    odometry = [
        node
        for node in nodes
        for pub in node.publishers
        if pub.topic_name.rsplit('/', 1)[-1] == 'odom' and msgtype_of(pub.msg_type) == 'nav_msgs/msg/Odometry'
    ]
    if not (tf or (tf is None and odometry)):
        return None
    from mvg_ros.bag.frames import FrameDeriver

    own = any(pub.topic_name == '/tf' for node in nodes for pub in node.publishers)  # tf2_msgs installed
    params = getattr(odometry[0], 'node_params', None) if odometry else None
    if params is None or not hasattr(params, 'T_base_cam'):
        return FrameDeriver(ground_truth_only=own)
    return FrameDeriver(params.T_base_cam(), params.base_frame, params.odom_frame, ground_truth_only=own)


def _count(items: Iterable[Any]) -> int:
    return sum(1 for _ in items)


def _check_cdr(topic: str, data: bytes, cls: Any, stamp_ns: int) -> None:
    try:
        deserialize(data, msgtype_of(cls))
    except BagError as exc:
        raise BagError(f'{topic}: message at {stamp_ns} ns: {exc}') from exc
