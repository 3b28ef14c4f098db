"""`mvg-ros bench view`: Foxglove forwarding rate (MB/s) against a plain bytes copy, in one run.

The server (:class:`mvg_ros.viz.foxglove.FoxgloveServer`, 127.0.0.1, a free port) forwards
``--count`` messages of each size to one real WebSocket client (the ``websockets`` package, in
a thread of this process) that subscribed to the channel; the time runs from the first
``forward`` until the client has received the last byte. The baseline copies the same payloads
once each (``bytearray(payload)``, a memcpy). ``ratio = forward time / copy time`` (how many
times slower than copying the bytes). ``unsubscribed_us`` is the cost of a ``forward`` on a
channel nobody subscribes to (nothing is sent or built).

Sizes: a 640x480 xyz+rgb cloud with stereo_image_proc's padding (9.83 MB), a KITTI-sized bgr8
image (1241x376, 1.40 MB) and a 640x480 mono8 image (0.31 MB).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import threading
import time

from mvg_ros.errors import ParameterError
from mvg_ros.viz.foxglove import SUBPROTOCOL, FoxgloveServer

__all__ = ['add_arguments', 'run', 'CASES']

#: (label, payload bytes)
CASES = (
    ('cloud xyzrgb 640x480 padded', 640 * 480 * 32),
    ('image bgr8 1241x376', 1241 * 376 * 3),
    ('image mono8 640x480', 640 * 480),
)
_TOPIC = '/bench/payload'


class _Client:
    """A websockets client on its own event loop thread: subscribes, counts received bytes."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.bytes = 0
        self.messages = 0
        self.subscribed = threading.Event()
        self.loop = asyncio.new_event_loop()
        self._stop: asyncio.Event | None = None
        self.thread = threading.Thread(target=self.loop.run_until_complete, args=(self._main(),), daemon=True)
        self.thread.start()

    async def _main(self) -> None:
        import websockets

        self._stop = asyncio.Event()
        async with websockets.connect(
            f'ws://127.0.0.1:{self.port}', subprotocols=[SUBPROTOCOL], max_size=None, close_timeout=0.5
        ) as ws:
            channel = None
            while channel is None:
                op = json.loads(await ws.recv())
                if op.get('op') == 'advertise':
                    channel = next((c['id'] for c in op['channels'] if c['topic'] == _TOPIC), None)
            await ws.send(json.dumps({'op': 'subscribe', 'subscriptions': [{'id': 1, 'channelId': channel}]}))
            self.subscribed.set()
            while not self._stop.is_set():
                try:
                    message = await asyncio.wait_for(ws.recv(), 0.1)
                except TimeoutError:
                    continue
                if isinstance(message, bytes) and message[:1] == b'\x01':
                    self.bytes += len(message) - 13
                    self.messages += 1

    def close(self) -> None:
        if self._stop is not None:
            self.loop.call_soon_threadsafe(self._stop.set)
        self.thread.join(5)


def _forward_once(
    server: FoxgloveServer, client: _Client, payload: bytes, count: int, timeout_s: float
) -> float:
    start_messages = client.messages
    t0 = time.perf_counter()
    for i in range(count):
        server.forward(_TOPIC, payload, i)
    deadline = time.monotonic() + timeout_s
    while client.messages - start_messages < count and time.monotonic() < deadline:
        time.sleep(0.0005)
    return time.perf_counter() - t0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `mvg-ros bench view`."""
    parser.add_argument('--count', type=int, default=20, help='messages per measurement (default 20)')
    parser.add_argument('--repeat', type=int, default=5, help='measurements per size; median (default 5)')


def run(args: argparse.Namespace) -> int:
    """Print one line per size and a summary line with the worst ratio."""
    if args.count < 1 or args.repeat < 1:
        raise ParameterError('--count and --repeat must be >= 1')
    ratios = []
    for label, size in CASES:
        payload = bytes(range(256)) * (size // 256) + bytes(size % 256)
        with FoxgloveServer(port=0, backlog=args.count + 8) as server:
            server.advertise(_TOPIC, 'sensor_msgs/msg/PointCloud2')
            t0 = time.perf_counter()
            for _ in range(1000):
                server.forward(_TOPIC, payload, 0)
            unsubscribed_us = (time.perf_counter() - t0) / 1000 * 1e6
            client = _Client(server.port)
            if not client.subscribed.wait(10):
                raise ParameterError('bench view: the WebSocket client did not connect')
            while not server.subscribed(_TOPIC):
                time.sleep(0.01)
            _forward_once(server, client, payload, 2, 10.0)  # warm-up
            fwd, copy = [], []
            received = 0
            for _ in range(args.repeat):
                before = client.messages
                fwd.append(_forward_once(server, client, payload, args.count, 60.0))
                received += client.messages - before
                t0 = time.perf_counter()
                for _ in range(args.count):
                    bytearray(payload)
                copy.append(time.perf_counter() - t0)
            client.close()
        f, c = statistics.median(fwd), statistics.median(copy)
        mb = size * args.count / 1e6
        ratio = f / c
        ratios.append(ratio)
        print(
            f'view {label} ({size / 1e6:.2f} MB) x {args.count}: forward {mb / f:.1f} MB/s '
            f'({f / args.count * 1e3:.2f} ms/msg, received {received}/{args.count * args.repeat}) '
            f'bytes_copy {mb / c:.1f} MB/s unsubscribed_us={unsubscribed_us:.2f} ratio={ratio:.1f}'
        )
    print(
        f'summary: worst ratio {max(ratios):.1f} over {len(CASES)} sizes (median of {args.repeat}) '
        f'ratio={max(ratios):.1f}'
    )
    return 0
