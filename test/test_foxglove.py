"""Foxglove WebSocket server and `mvg-ros view`, checked with a real WebSocket client."""

import asyncio
import json
import socket
import subprocess
import sys
import threading

import numpy as np
import pytest
from foxglove_client import connect
from sensor_msgs.msg import CameraInfo

from mvg_ros.bag.io import TYPESTORE, BagWriter, read_messages
from mvg_ros.cli import main as cli_main
from mvg_ros.errors import BagError, ParameterError
from mvg_ros.ros.convert import array_to_image, disparity_to_msg, points_to_cloud
from mvg_ros.viz.foxglove import FoxgloveServer, ServerError, is_loopback, parse_address, ros2msg_schema
from mvg_ros.viz.view import serve_bags

T0 = 1_700_000_000_000_000_000
PERIOD = 50_000_000
N = 4
H, W = 6, 8
DISPARITY, CLOUD, LEFT = '/stereo/disparity', '/stereo/points2', '/stereo/left/image_rect'
INFO = '/stereo/left/camera_info'


def _make_bags(tmp_path):
    """An input bag (left image, camera_info) and a result bag (disparity, cloud), interleaved in time."""
    rng = np.random.default_rng(0)
    with BagWriter(tmp_path / 'in', keep_partial=False) as w:
        for i in range(N):
            t = T0 + i * PERIOD
            w.write(LEFT, array_to_image(rng.integers(0, 255, (H, W), dtype=np.uint8), 'mono8', t, 'l'), t)
            w.write('/stereo/left/camera_info', CameraInfo(width=W, height=H), t)
    with BagWriter(tmp_path / 'out', keep_partial=False) as w:
        for i in range(N):
            t = T0 + i * PERIOD + 1000
            d = rng.uniform(1, 60, (H, W)).astype(np.float32)
            w.write(DISPARITY, disparity_to_msg(d, t, 'l', 500.0, 0.1, 0.0, 63.0), t)
            xyz = rng.normal(0, 5, (H, W, 3)).astype(np.float32)
            xyz[0, 0] = np.nan
            rgb = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
            w.write(CLOUD, points_to_cloud(xyz, t, 'l', rgb=rgb), t)
    return tmp_path / 'in', tmp_path / 'out'


class _View:
    """serve_bags in a thread; .port once listening."""

    def __init__(self, bags, **kwargs):
        self.ready = threading.Event()
        self.stop = threading.Event()
        self.error = None
        self.summary = None

        def on_ready(server):
            self.port = server.port
            self.server = server
            self.ready.set()

        def target():
            try:
                self.summary = serve_bags(bags, port=0, stop=self.stop, on_ready=on_ready, **kwargs)
            except BaseException as exc:  # noqa: BLE001 - reported by the test
                self.error = exc
                self.ready.set()

        self.thread = threading.Thread(target=target, daemon=True)
        self.thread.start()
        assert self.ready.wait(10)
        assert self.error is None, self.error

    def close(self):
        self.stop.set()
        self.thread.join(10)
        assert not self.thread.is_alive()


def _equal(a, b):
    """Recursive equality of rosbags messages (numpy arrays compared bitwise, NaN == NaN)."""
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    if hasattr(a, '__dataclass_fields__'):
        return type(a) is type(b) and all(
            _equal(getattr(a, f), getattr(b, f)) for f in a.__dataclass_fields__
        )
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def test_view_serves_schemas_and_raw_cdr_equal_to_the_bags(tmp_path):
    bags = _make_bags(tmp_path)
    view = _View(bags, rate=20.0, linger_s=30.0)

    async def scenario():
        idle = await connect(view.port)  # subscribes to nothing
        client = await connect(view.port)
        assert client.server_info['op'] == 'serverInfo' and 'time' in client.server_info['capabilities']
        want = {LEFT, DISPARITY, CLOUD, '/stereo/left/camera_info'}
        assert await client.wait_for(lambda: want <= set(client.channels))
        for topic, msgtype in [
            (DISPARITY, 'stereo_msgs/msg/DisparityImage'),
            (CLOUD, 'sensor_msgs/msg/PointCloud2'),
        ]:
            ch = client.channels[topic]
            assert (ch['encoding'], ch['schemaEncoding'], ch['schemaName']) == ('cdr', 'ros2msg', msgtype)
            assert ch['schema'] == ros2msg_schema(msgtype)
        assert '\nMSG: sensor_msgs/Image\n' in client.channels[DISPARITY]['schema']
        await client.subscribe([DISPARITY, CLOUD])
        assert await client.wait_for(
            lambda: len(client.payloads(CLOUD)) == N and len(client.payloads(DISPARITY)) == N
        )
        await idle.pump(0.3)
        await client.ws.close()
        await idle.ws.close()
        return client, idle

    client, idle = asyncio.run(scenario())
    view.close()
    by_topic = {}
    for m in read_messages(bags[1]):
        by_topic.setdefault(m.topic, []).append(m)
    for topic, msgtype in [
        (DISPARITY, 'stereo_msgs/msg/DisparityImage'),
        (CLOUD, 'sensor_msgs/msg/PointCloud2'),
    ]:
        got = client.payloads(topic)
        assert [t for t, _ in got] == [m.stamp_ns for m in by_topic[topic]]
        for (_, payload), m in zip(got, by_topic[topic], strict=True):
            assert payload == m.data  # raw CDR, forwarded untouched
            assert _equal(
                TYPESTORE.deserialize_cdr(payload, msgtype), TYPESTORE.deserialize_cdr(m.data, msgtype)
            )
    assert client.time_ns and client.time_ns[-1] >= T0  # clients' clock follows the bags
    assert idle.frames == []  # subscribed to nothing: no message data at all
    assert view.summary.forwarded == 2 * N and view.summary.skipped == 2 * N  # image + camera_info skipped
    assert view.summary.messages == 4 * N
    played = view.summary.played  # the shared topic statistics: what was replayed, at the bag's rate
    assert {t: st.count for t, st in played.items()} == dict.fromkeys([LEFT, DISPARITY, CLOUD, INFO], N)
    assert played[DISPARITY].rate_hz == pytest.approx(1e9 / PERIOD)
    assert played[DISPARITY].stamp_source == 'header' and played[INFO].stamp_source == 'log time'
    assert f'{N} replayed at   20.000 Hz' in view.summary.format()


def test_bad_clients_do_not_stop_the_server(tmp_path):
    bags = _make_bags(tmp_path)
    view = _View(bags, rate=5.0, linger_s=30.0, loop=True)

    async def scenario():
        rude = await connect(view.port)
        await rude.ws.send('this is not json {')
        await rude.ws.send(b'\xff\x00garbage')
        await rude.ws.send(json.dumps({'op': 'subscribe', 'subscriptions': [{'id': 1, 'channelId': 9999}]}))
        # the server answers the bad requests with a status (within 10 s: under load it can take > 0.3 s)
        def got_status() -> bool:
            return any(o.get('op') == 'status' for o in rude.other if isinstance(o, dict))

        assert await rude.wait_for(got_status)
        # a client that subscribes to the cloud and vanishes mid-stream without a close handshake
        gone = await connect(view.port)
        await gone.wait_for(lambda: CLOUD in gone.channels)
        await gone.subscribe([CLOUD])
        await gone.wait_for(lambda: gone.frames)
        gone.ws.transport.abort()
        good = await connect(view.port)
        await good.wait_for(lambda: DISPARITY in good.channels)
        await good.subscribe([DISPARITY])
        assert await good.wait_for(lambda: len(good.payloads(DISPARITY)) >= 2)
        await good.ws.close()
        await rude.ws.close()

    asyncio.run(scenario())
    view.close()


def test_port_in_use_and_bad_input_are_one_line(tmp_path, capsys):
    with socket.socket() as sock:
        sock.bind(('127.0.0.1', 0))
        sock.listen()
        port = sock.getsockname()[1]
        with pytest.raises(ServerError, match=f'cannot listen on 127.0.0.1:{port}: .*in use'):
            FoxgloveServer(port=port)
        bags = _make_bags(tmp_path)
        assert cli_main(['view', str(bags[0]), '--foxglove', str(port), '--no-wait', '--linger', '0']) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith('mvg-ros view: error: foxglove: cannot listen')
    assert cli_main(['view', str(tmp_path / 'missing')]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and 'no such bag' in err[0]
    with pytest.raises(ParameterError, match='rate'):
        serve_bags([bags[0]], rate=0)
    with pytest.raises(BagError, match='topic .* holds'):
        with BagWriter(tmp_path / 'clash', keep_partial=False) as w:
            w.write(LEFT, CameraInfo(), T0)
        serve_bags([bags[0], tmp_path / 'clash'], port=0)


@pytest.mark.parametrize(
    ('text', 'expected'),
    [
        ('8765', ('127.0.0.1', 8765)),
        ('0', ('127.0.0.1', 0)),
        ('localhost:9000', ('localhost', 9000)),
        ('127.0.0.2:9001', ('127.0.0.2', 9001)),
        ('[::1]:9002', ('::1', 9002)),
    ],
)
def test_parse_address(text, expected):
    assert parse_address(text) == expected


@pytest.mark.parametrize('text', ['', 'abc', '70000', 'host:', '::1:80', '-1'])
def test_parse_address_rejects(text):
    with pytest.raises(ParameterError, match='--foxglove'):
        parse_address(text)


@pytest.mark.parametrize(('text', 'match'), [
    ('0.0.0.0:9001', r'0.0.0.0 is not loopback .* --allow-remote'),
    ('192.168.1.2:9001', r'192.168.1.2 is not loopback'),
    ('999.1.1.1:9001', r"'999.1.1.1' is not an IP address"),
    ('example.com:9001', r"'example.com' is not an IP address"),
])
def test_a_bind_that_is_not_loopback_needs_allow_remote(text, match):
    with pytest.raises(ParameterError, match=match):
        parse_address(text)
    if 'not loopback' in match:
        assert parse_address(text, allow_remote=True)[1] == 9001
    else:  # not an address at all: refused either way
        with pytest.raises(ParameterError, match='not an IP address'):
            parse_address(text, allow_remote=True)


@pytest.mark.parametrize('command', [['view', 'no_such_bag'], ['up', '--nodes', 'disparity']])
def test_commands_refuse_a_wildcard_bind_in_one_line(command, tmp_path):
    # refused before any socket or DDS participant exists
    proc = subprocess.run([sys.executable, '-m', 'mvg_ros.cli', *command, '--foxglove', '0.0.0.0:0'],
                          capture_output=True, text=True, timeout=60, check=False, cwd=tmp_path)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode != 0 and len(lines) == 1 and '--allow-remote' in lines[0], proc.stderr


def test_non_loopback_bind_is_warned():
    assert is_loopback('127.0.0.1') and is_loopback('::1') and is_loopback('localhost')
    assert not is_loopback('0.0.0.0') and not is_loopback('192.168.1.2')
    warnings = []
    # 0.0.0.0 is bound only to see the warning; the server is stopped at once
    with FoxgloveServer('0.0.0.0', 0, warn=warnings.append) as server:
        assert server.port > 0
    assert len(warnings) == 1 and 'not loopback' in warnings[0]
    warnings.clear()
    with FoxgloveServer(port=0, warn=warnings.append):
        pass
    assert warnings == []


def test_unsubscribed_channel_never_builds_its_message():
    calls = []

    def build():
        calls.append(1)
        return b'\x00\x01\x00\x00' + b'\x00' * 8

    with FoxgloveServer(port=0) as server:
        server.advertise('/tf', 'tf2_msgs/msg/TFMessage')
        assert server.forward('/tf', build, 1) is False
        assert calls == [] and server.stats.skipped == 1
        with pytest.raises(ServerError, match='served as'):
            server.advertise('/tf', 'std_msgs/msg/String')
        with pytest.raises(ServerError, match='not advertised'):
            server.forward('/nope', b'', 1)
    with pytest.raises(ServerError, match='not a ROS 2 Jazzy type'):
        ros2msg_schema('my_pkg/msg/Nope')


def test_latched_topic_reaches_a_late_subscriber():
    tf_static = '/tf_static'
    msg = TYPESTORE.types['tf2_msgs/msg/TFMessage'](transforms=[])
    data = bytes(TYPESTORE.serialize_cdr(msg, 'tf2_msgs/msg/TFMessage'))
    with FoxgloveServer(port=0) as server:
        server.advertise(tf_static, 'tf2_msgs/msg/TFMessage')
        assert server.forward(tf_static, data, 5) is False  # kept, nobody listens yet

        async def scenario():
            client = await connect(server.port)
            await client.wait_for(lambda: tf_static in client.channels)
            await client.subscribe([tf_static])
            for _ in range(40):
                server.poll()
                await client.pump(0.05)
                if client.frames:
                    break
            await client.ws.close()
            return client

        client = asyncio.run(scenario())
    assert client.payloads(tf_static) == [(5, data)]


def test_bench_view_prints_rates_and_ratio(capsys):
    assert cli_main(['bench', 'view', '--count', '2', '--repeat', '1']) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 4 and lines[-1].startswith('summary:') and 'ratio=' in lines[-1]
    assert all('MB/s' in line and 'received 2/2' in line for line in lines[:3])


def test_view_serves_the_derived_tf_of_bags_without_tf(tmp_path):
    from test_frames import _make_bag, _transforms

    bag = _make_bag(tmp_path / 'in')
    view = _View([bag], rate=50.0, linger_s=30.0, wait_for_client=False)

    async def scenario():
        client = await connect(view.port)
        assert await client.wait_for(lambda: {'/tf', '/tf_static'} <= set(client.channels))
        assert client.channels['/tf_static']['schemaName'] == 'tf2_msgs/msg/TFMessage'
        await asyncio.sleep(0.5)  # the bag has played: /tf_static is latched, a late subscriber gets it
        await client.subscribe(['/tf_static'])
        assert await client.wait_for(lambda: client.payloads('/tf_static'))
        await client.ws.close()
        return client

    client = asyncio.run(scenario())
    view.close()
    static = _transforms(client.payloads('/tf_static')[-1][1])
    assert set(static) == {('base_link', 'cam_l'), ('cam_l', 'cam_r'), ('odom', 'odom_gt')}


def _string_cdr(text):
    msg = TYPESTORE.types['std_msgs/msg/String'](data=text)
    return bytes(TYPESTORE.serialize_cdr(msg, 'std_msgs/msg/String'))


@pytest.mark.parametrize('subprotocol', ['foxglove.sdk.v1', 'foxglove.websocket.v1'])
def test_clients_asking_for_either_subprotocol_are_served(subprotocol):
    """foxglove.websocket.v1 is what older Lichtblick and PlotJuggler ask for (the protocol's old name)."""
    payload = _string_cdr('hi')
    with FoxgloveServer(port=0, time=True) as server:
        server.advertise('/chatter', 'std_msgs/msg/String')

        async def scenario():
            client = await connect(server.port, subprotocol=subprotocol)
            assert client.ws.subprotocol == subprotocol  # the handshake answers with the one asked for
            assert client.server_info['capabilities'] == ['time']
            assert await client.wait_for(lambda: '/chatter' in client.channels)
            await client.subscribe(['/chatter'])
            for _ in range(250):  # bounded: 5 s
                if server.subscribed('/chatter'):
                    break
                await asyncio.sleep(0.02)
            assert server.forward('/chatter', payload, 7)
            server.broadcast_time(9)
            assert await client.wait_for(lambda: client.payloads('/chatter') and client.time_ns)
            await client.ws.close()
            return client

        client = asyncio.run(scenario())
    assert client.payloads('/chatter') == [(7, payload)] and client.time_ns == [9]


@pytest.mark.parametrize('asked', [['foxglove.websocket.v2'], None])
def test_a_client_asking_for_another_subprotocol_is_told_which_are_served(asked):
    import websockets

    warnings = []
    with FoxgloveServer(port=0, warn=warnings.append) as server:

        async def scenario():
            for _ in range(2):  # the same client retrying: refused each time, logged once
                with pytest.raises(websockets.InvalidStatus) as refused:
                    await websockets.connect(
                        f'ws://127.0.0.1:{server.port}', subprotocols=asked, close_timeout=0.5
                    )
            good = await connect(server.port)  # the server goes on serving
            await good.ws.close()
            return refused.value.response

        response = asyncio.run(scenario())
    wanted = asked[0] if asked else 'none'
    assert response.status_code == 400
    reason = response.body.decode()
    assert 'foxglove.sdk.v1' in reason and 'foxglove.websocket.v1' in reason and wanted in reason, reason
    assert len(warnings) == 1, warnings
    assert warnings[0].startswith('foxglove: refused a client from 127.0.0.1') and wanted in warnings[0]
    assert 'foxglove.sdk.v1' in warnings[0] and 'foxglove.websocket.v1' in warnings[0]
