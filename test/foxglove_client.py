"""A minimal Foxglove WebSocket client for the tests (`websockets`; asks for foxglove.sdk.v1 unless told)."""

from __future__ import annotations

import asyncio
import json
import struct
from dataclasses import dataclass, field

import websockets

from mvg_ros.viz.foxglove import SUBPROTOCOL

__all__ = ['Client', 'Frame', 'connect']


@dataclass
class Frame:
    """One binary message-data frame (opcode 1)."""

    subscription_id: int
    log_time_ns: int
    payload: bytes


@dataclass
class Client:
    """What one connection received: serverInfo, channels by topic, binary frames, status ops."""

    ws: object
    server_info: dict = field(default_factory=dict)
    channels: dict = field(default_factory=dict)  # topic -> advertise entry
    frames: list = field(default_factory=list)
    time_ns: list = field(default_factory=list)
    other: list = field(default_factory=list)
    subscriptions: dict = field(default_factory=dict)  # subscription id -> topic

    def handle(self, message) -> None:
        if isinstance(message, bytes):
            opcode = message[0]
            if opcode == 1:
                sub_id, log_ns = struct.unpack_from('<IQ', message, 1)
                self.frames.append(Frame(sub_id, log_ns, message[13:]))
            elif opcode == 2:
                self.time_ns.append(struct.unpack_from('<Q', message, 1)[0])
            else:
                self.other.append(message)
            return
        op = json.loads(message)
        if op['op'] == 'serverInfo':
            self.server_info = op
        elif op['op'] == 'advertise':
            for ch in op['channels']:
                self.channels[ch['topic']] = ch
        elif op['op'] == 'unadvertise':
            gone = set(op['channelIds'])
            self.channels = {t: c for t, c in self.channels.items() if c['id'] not in gone}
        else:
            self.other.append(op)

    async def pump(self, seconds: float) -> None:
        """Receive for ``seconds`` (or until the connection closes)."""
        loop = asyncio.get_running_loop()
        end = loop.time() + seconds
        while (left := end - loop.time()) > 0:
            try:
                self.handle(await asyncio.wait_for(self.ws.recv(), left))
            except (TimeoutError, asyncio.TimeoutError):
                return
            except websockets.ConnectionClosed:
                return

    async def wait_for(self, predicate, timeout: float = 10.0) -> bool:
        loop = asyncio.get_running_loop()
        end = loop.time() + timeout
        while not predicate():
            left = end - loop.time()
            if left <= 0:
                return False
            try:
                self.handle(await asyncio.wait_for(self.ws.recv(), left))
            except (TimeoutError, asyncio.TimeoutError):
                return predicate()
        return True

    async def subscribe(self, topics) -> None:
        subs = []
        for topic in topics:
            sub_id = len(self.subscriptions) + 1
            self.subscriptions[sub_id] = topic
            subs.append({'id': sub_id, 'channelId': self.channels[topic]['id']})
        await self.ws.send(json.dumps({'op': 'subscribe', 'subscriptions': subs}))

    def payloads(self, topic):
        """(log_time_ns, payload) received on ``topic``, in order."""
        ids = {i for i, t in self.subscriptions.items() if t == topic}
        return [(f.log_time_ns, f.payload) for f in self.frames if f.subscription_id in ids]


async def connect(port: int, host: str = '127.0.0.1', subprotocol: str = SUBPROTOCOL) -> Client:
    """Connect asking for ``subprotocol`` (foxglove.sdk.v1, or foxglove.websocket.v1 as older clients do)."""
    ws = await websockets.connect(
        f'ws://{host}:{port}', subprotocols=[subprotocol], max_size=None, close_timeout=0.5
    )
    client = Client(ws)
    assert await client.wait_for(lambda: bool(client.server_info), 5.0), 'no serverInfo'
    return client
