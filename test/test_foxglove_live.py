"""`mvg-ros up --foxglove`: the live bridge in one process, checked with a real WebSocket client."""

import asyncio
import threading
import time

import numpy as np
import pytest
from foxglove_client import connect
from rclpy.executors import MultiThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo
from stereo_msgs.msg import DisparityImage

from mvg_ros.bag.io import TYPESTORE
from mvg_ros.cli import main as cli_main
from mvg_ros.ros.convert import disparity_to_msg
from mvg_ros.viz.bridge import FoxgloveBridge
from mvg_ros.viz.foxglove import FoxgloveServer

DISPARITY = '/stereo/disparity'


@pytest.fixture
def live(context):
    """A publisher node + the bridge on a spinning executor; yields (publisher node, pubs, server, bridge)."""
    import rclpy

    node = rclpy.create_node('fake_stereo', context=context)
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    pubs = {
        DISPARITY: node.create_publisher(DisparityImage, DISPARITY, qos),
        'info': node.create_publisher(CameraInfo, '/stereo/left/camera_info', qos),
    }
    server = FoxgloveServer(port=0)
    bridge = FoxgloveBridge(context, server, period_s=0.05)
    executor = MultiThreadedExecutor(num_threads=2, context=context)
    executor.add_node(node)
    executor.add_node(bridge.node)
    stop = threading.Event()

    def spin():
        while not stop.is_set() and context.ok():
            executor.spin_once(timeout_sec=0.05)

    thread = threading.Thread(target=spin, daemon=True)
    thread.start()
    yield node, pubs, server, bridge
    stop.set()
    thread.join(5)
    executor.shutdown(timeout_sec=2)
    bridge.destroy()
    server.stop()
    node.destroy_node()


def _wait(predicate, timeout=10.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.02)
    return False


def test_live_bridge_subscribes_only_while_a_client_listens(live):
    node, pubs, server, bridge = live
    pub = pubs[DISPARITY]
    sent = [
        disparity_to_msg(np.full((4, 6), 10.0 + i, np.float32), 1_000 + i, 'cam_l', 500.0, 0.12, 0.0, 63.0)
        for i in range(5)
    ]

    async def scenario():
        client = await connect(server.port)
        assert await client.wait_for(lambda: DISPARITY in client.channels and '/tf_static' in client.channels)
        ch = client.channels[DISPARITY]
        assert (ch['encoding'], ch['schemaName']) == ('cdr', 'stereo_msgs/msg/DisparityImage')
        await asyncio.sleep(0.3)
        assert pub.get_subscription_count() == 0  # advertised, but nobody views it: no DDS subscriber
        await client.subscribe([DISPARITY])
        assert await asyncio.to_thread(_wait, lambda: pub.get_subscription_count() == 1)
        await asyncio.sleep(0.2)  # discovery of the new subscription by the publisher
        for msg in sent:
            pub.publish(msg)
        assert await client.wait_for(lambda: len(client.payloads(DISPARITY)) == len(sent))
        await client.ws.close()
        assert await asyncio.to_thread(_wait, lambda: pub.get_subscription_count() == 0)
        return client

    client = asyncio.run(scenario())
    for (_, payload), msg in zip(client.payloads(DISPARITY), sent, strict=True):
        got = TYPESTORE.deserialize_cdr(payload, 'stereo_msgs/msg/DisparityImage')
        assert got.header.stamp.nanosec == msg.header.stamp.nanosec and got.header.frame_id == 'cam_l'
        assert (got.f, got.t, got.max_disparity) == tuple(np.float32([msg.f, msg.t, msg.max_disparity]))
        np.testing.assert_array_equal(got.image.data, np.frombuffer(bytes(msg.image.data), np.uint8))
    # a publisher that leaves takes its topic with it
    node.destroy_publisher(pub)
    assert _wait(lambda: DISPARITY not in server.topics())


def test_up_refuses_a_bad_foxglove_address_in_one_line(capsys):
    assert cli_main(['up', '--nodes', 'disparity', '--foxglove', 'nope']) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and '--foxglove' in err[0]
