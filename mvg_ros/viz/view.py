"""`mvg-ros view BAG [BAG...]`: replay bags to Foxglove over a WebSocket, by log time.

Give an input bag and its result bag together (``mvg-ros view in out``): their messages are
merged by log time, so the images, the disparity, the cloud and the odometry of one frame
arrive together. Every topic is advertised at start with its ``ros2msg`` schema and sent as the
bag's CDR bytes (see :mod:`mvg_ros.viz.foxglove`); nothing is decoded. The clients' clock
follows the bag (Time capability). When no bag holds ``/tf_static`` (an input bag alone, or a
run without the odometry node), the derived ``/tf_static`` and ``/tf`` of
:mod:`mvg_ros.bag.frames` are served (camera frames from the camera_info with the default
extrinsic, ground truth as ``odom_gt``); a result bag of `mvg-ros run` with the odometry node
carries its own, which are forwarded as they are.

Playback starts when the first client subscribes to a topic (``--no-wait``: at once), runs at
``--rate`` x the bag's speed, and with ``--loop`` starts over at the end (the clients' time
jumps back; Foxglove clears its buffers). After the end the server keeps serving ``--linger``
seconds (default: until Ctrl-C), so the last frame stays on screen. Ctrl-C or SIGTERM stops
it cleanly (exit 0).
"""

from __future__ import annotations

import argparse
import heapq
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from mvg_ros.bag.frames import TF_STATIC_TOPIC, TF_TOPIC, TF_TYPE, FrameDeriver
from mvg_ros.bag.topic_stats import TopicStats, add_message
from mvg_ros.errors import BagError, ParameterError
from mvg_ros.viz.foxglove import DEFAULT_HOST, DEFAULT_PORT, FoxgloveServer, parse_address

__all__ = ['ViewSummary', 'bag_types', 'serve_bags', 'add_arguments', 'run']

_POLL_S = 0.05
#: after the first subscription, wait this long for the rest of a client's subscriptions
_SUBSCRIBE_GRACE_S = 0.3


@dataclass
class ViewSummary:
    """What one `view` served."""

    bags: list[str]
    url: str = ''
    passes: int = 0
    messages: int = 0
    forwarded: int = 0
    skipped: int = 0
    mb_sent: float = 0.0
    wall_s: float = 0.0
    per_topic: dict[str, int] = field(default_factory=dict)  # topic -> messages sent to clients
    played: dict[str, TopicStats] = field(default_factory=dict)  # topic -> what the bags replayed (pass 1)

    def format(self) -> str:
        """Per topic: sent to clients, replayed and its rate (bag.topic_stats); one ``key=value`` line."""
        lines = []
        for topic in sorted(set(self.per_topic) | set(self.played)):
            st = self.played.get(topic)
            played = f'{st.count:>7} replayed at {st.rate_hz:8.3f} Hz' if st else ''
            lines.append(f'  {topic:<40} {self.per_topic.get(topic, 0):>7} sent  {played}'.rstrip())
        lines.append(
            f'passes={self.passes} messages={self.messages} forwarded={self.forwarded} '
            f'skipped_unsubscribed={self.skipped} mb_sent={self.mb_sent:.2f} wall_s={self.wall_s:.2f}'
        )
        return '\n'.join(lines)


def bag_types(bags: Sequence[str | Path]) -> dict[str, str]:
    """Topic -> message type over all bags; BagError if one topic has two types."""
    from mvg_ros.bag.io import bag_topics

    types: dict[str, str] = {}
    owner: dict[str, str] = {}
    for bag in bags:
        for topic, (msgtype, _) in bag_topics(bag).items():
            if topic in types and types[topic] != msgtype:
                raise BagError(
                    f'{bag}: topic {topic} holds {msgtype}, but {owner[topic]} holds {types[topic]} there'
                )
            types.setdefault(topic, msgtype)
            owner.setdefault(topic, str(bag))
    return types


def _merged(bags: Sequence[str | Path]) -> Iterator[tuple[str, int, bytes]]:
    from mvg_ros.bag.io import read_messages

    streams = [((m.stamp_ns, i, m.topic, m.data) for m in read_messages(b)) for i, b in enumerate(bags)]
    for stamp_ns, _, topic, data in heapq.merge(*streams, key=lambda item: (item[0], item[1])):
        yield topic, stamp_ns, data


def _sleep_until(deadline: float, server: FoxgloveServer, stop: threading.Event) -> bool:
    """Poll the server until the monotonic ``deadline``; False if ``stop`` was set meanwhile."""
    while True:
        server.poll()
        left = deadline - time.monotonic()
        if left <= 0:
            return not stop.is_set()
        if stop.wait(min(left, _POLL_S)):
            return False


def serve_bags(
    bags: Sequence[str | Path],
    host: str = DEFAULT_HOST,
    port: int = DEFAULT_PORT,
    rate: float = 1.0,
    loop: bool = False,
    wait_for_client: bool = True,
    linger_s: float = float('inf'),
    stop: threading.Event | None = None,
    on_ready: Callable[[FoxgloveServer], None] | None = None,
    backlog: int = 64,
) -> ViewSummary:
    """Serve ``bags`` to Foxglove clients until the end (+ ``linger_s``) or until ``stop`` is set.

    ``on_ready(server)`` is called once the server listens (tests read ``server.port``).
    BagError for a missing or unreadable bag, ServerError if the port cannot be bound.
    """
    if not bags:
        raise ParameterError('view: give at least one bag')
    if not rate > 0:
        raise ParameterError(f'--rate {rate}: must be > 0')
    if linger_s < 0:
        raise ParameterError(f'--linger {linger_s}: must be >= 0 s')
    types = bag_types(bags)
    stop = stop or threading.Event()
    summary = ViewSummary([str(b) for b in bags])
    start = time.monotonic()
    frames = None
    if TF_STATIC_TOPIC not in types:
        frames = FrameDeriver()
    with FoxgloveServer(host, port, name='mvg-ros view', time=True, backlog=backlog) as server:
        for topic, msgtype in sorted(types.items()):
            server.advertise(topic, msgtype)
        if frames is not None:
            server.advertise(TF_STATIC_TOPIC, TF_TYPE, latched=True)
            server.advertise(TF_TOPIC, TF_TYPE)
        summary.url = server.url
        if on_ready is not None:
            on_ready(server)
        if wait_for_client:
            while not server.subscribed_topics():
                if not _sleep_until(time.monotonic() + _POLL_S, server, stop):
                    break
            else:
                _sleep_until(time.monotonic() + _SUBSCRIBE_GRACE_S, server, stop)
        while not stop.is_set():
            summary.passes += 1
            t0_bag: int | None = None
            t0_wall = time.monotonic()
            last_time_ns = None
            for topic, stamp_ns, data in _merged(bags):
                derived = frames.observe(topic, types[topic], data, stamp_ns) if frames else []
                if t0_bag is None:
                    t0_bag = stamp_ns
                if not _sleep_until(t0_wall + (stamp_ns - t0_bag) / 1e9 / rate, server, stop):
                    break
                if stamp_ns != last_time_ns:
                    server.broadcast_time(stamp_ns)
                    last_time_ns = stamp_ns
                server.forward(topic, data, stamp_ns)
                for tf_topic, cdr in derived:
                    server.forward(tf_topic, cdr, stamp_ns)
                summary.messages += 1
                if summary.passes == 1:
                    add_message(summary.played, topic, types[topic], stamp_ns, data)
            if not loop:
                break
        if not stop.is_set() and linger_s > 0:
            _sleep_until(time.monotonic() + min(linger_s, 1e9), server, stop)
        summary.per_topic = dict(server.stats.messages)
        summary.forwarded = server.stats.total
        summary.skipped = server.stats.skipped
        summary.mb_sent = server.stats.bytes / 1e6
    summary.wall_s = time.monotonic() - start
    return summary


@contextmanager
def _stop_on_signals() -> Iterator[threading.Event]:
    """SIGINT / SIGTERM set the returned event (main thread only)."""
    stop = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `mvg-ros view`."""
    parser.add_argument('bags', nargs='+', metavar='BAG', help='bags to replay together by log time')
    parser.add_argument(
        '--foxglove',
        default=str(DEFAULT_PORT),
        metavar='[HOST:]PORT',
        help=f'WebSocket address (default {DEFAULT_HOST}:{DEFAULT_PORT}; loopback unless --allow-remote)',
    )
    parser.add_argument(
        '--allow-remote',
        action='store_true',
        help='let --foxglove listen on an address that is not loopback (the server has no authentication)',
    )
    parser.add_argument('--rate', type=float, default=1.0, help='playback rate factor (default 1.0)')
    parser.add_argument('--loop', action='store_true', help='start over at the end')
    parser.add_argument(
        '--no-wait', action='store_true', help='play at once (default: when the first client subscribes)'
    )
    parser.add_argument(
        '--linger',
        type=float,
        default=float('inf'),
        help='seconds to keep serving after the end (default: until Ctrl-C)',
    )


def run(args: argparse.Namespace) -> int:
    """Serve the bags; 0 after Ctrl-C / SIGTERM or the end."""
    host, port = parse_address(args.foxglove, allow_remote=args.allow_remote)
    for bag in args.bags:  # a bad path is one line before any socket is opened
        bag_types([bag])

    def ready(server: FoxgloveServer) -> None:
        waiting = 'waiting for a client to subscribe' if not args.no_wait else 'playing'
        print(
            f'mvg-ros view: serving {len(server.topics())} topics on {server.url} ({waiting}; in Foxglove: '
            'Open connection > Foxglove WebSocket; layout: config/foxglove_layout.json); Ctrl-C to stop',
            file=sys.stderr,
            flush=True,
        )

    with _stop_on_signals() as stop:
        summary = serve_bags(
            args.bags,
            host,
            port,
            rate=args.rate,
            loop=args.loop,
            wait_for_client=not args.no_wait,
            linger_s=args.linger,
            stop=stop,
            on_ready=ready,
        )
    print('mvg-ros view: stopped', file=sys.stderr, flush=True)
    print(summary.format())
    return 0
