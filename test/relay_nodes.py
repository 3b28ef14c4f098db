"""Trivial nodes for runner / multi-process tests (importable as ``relay_nodes:InvertNode``).

InvertNode subscribes ``left/image_rect`` (mono8) and publishes
- ``inverted``: 255 - image, same header (stamp and frame_id) as the input;
- ``seen``: a std_msgs/Header whose stamp is the node clock (sim time under the runner) at the
  moment the image was handled, frame_id = the input's frame_id.
Parameters: ``offset`` (int, default 0) is added (mod 256) to the inverted pixel values;
``delay_s`` (float, default 0) sleeps in each callback and ``announce`` (bool) prints
``handled N`` after each image, so a test can interrupt a run part-way; ``fail_at`` (int,
default 0 = never) raises ValueError on that image (1-based), to test error paths.
PidNodeA / PidNodeB publish their process id per image (where a node ran); ``exit_at`` ends it.
"""

import os
import time

import numpy as np
from rclpy.node import Node
from rclpy.qos import QoSProfile, qos_profile_sensor_data
from sensor_msgs.msg import Image
from std_msgs.msg import Header, String

from mvg_ros.ros.node_main import spin_node


class InvertNode(Node):
    def __init__(self, **kwargs):
        super().__init__('invert', **kwargs)
        self.offset = self.declare_parameter('offset', 0).value
        self.delay_s = self.declare_parameter('delay_s', 0.0).value
        self.announce = self.declare_parameter('announce', False).value
        self.fail_at = self.declare_parameter('fail_at', 0).value
        self.handled = 0
        self.pub = self.create_publisher(Image, 'inverted', 10)
        self.seen = self.create_publisher(Header, 'seen', 10)
        self.create_subscription(Image, 'left/image_rect', self.on_image, qos_profile_sensor_data)

    def on_image(self, msg):
        if self.handled + 1 == self.fail_at:
            raise ValueError(f'fail_at={self.fail_at} reached')
        pixels = np.frombuffer(msg.data, np.uint8)
        out = Image(header=msg.header, height=msg.height, width=msg.width, encoding=msg.encoding)
        out.step = msg.step
        out.data = ((255 - pixels.astype(np.int64) + self.offset) % 256).astype(np.uint8).tobytes()
        self.pub.publish(out)
        self.seen.publish(Header(stamp=self.get_clock().now().to_msg(), frame_id=msg.header.frame_id))
        self.handled += 1
        if self.announce:
            print(f'handled {self.handled}', flush=True)
        if self.delay_s:
            time.sleep(self.delay_s)


class BurstNode(Node):
    """Publishes 3 std_msgs/Header on ``burst`` per ``left/image_rect`` (frame_id 'i-k')."""

    def __init__(self, **kwargs):
        super().__init__('burst', **kwargs)
        self.pub = self.create_publisher(Header, 'burst', 10)
        self.create_subscription(Image, 'left/image_rect', self.on_image, 10)

    def on_image(self, msg):
        for k in range(3):
            self.pub.publish(Header(stamp=msg.header.stamp, frame_id=f'{msg.header.frame_id}-{k}'))


class ShallowEchoNode(Node):
    """Republishes ``burst`` on ``burst_seen`` from a keep-last depth-1 subscription."""

    def __init__(self, **kwargs):
        super().__init__('shallow_echo', **kwargs)
        self.pub = self.create_publisher(Header, 'burst_seen', 10)
        self.create_subscription(Header, 'burst', self.pub.publish, QoSProfile(depth=1))


class SleepNode(Node):
    """Sleeps ``delay_s`` (0.05 s) per ``left/image_rect``, then publishes a Header on ``<name>_done``.

    Each callback's (start, end) perf_counter times go into ``SleepNode.intervals[name]``, so a test
    can see whether two such nodes ran at once.
    """

    intervals: dict[str, list[tuple[float, float]]] = {}

    def __init__(self, name, **kwargs):
        super().__init__(name, **kwargs)
        self.delay_s = self.declare_parameter('delay_s', 0.05).value
        self.pub = self.create_publisher(Header, f'{name}_done', 10)
        self.create_subscription(Image, 'left/image_rect', self.on_image, 10)
        SleepNode.intervals[name] = []

    def on_image(self, msg):
        start = time.perf_counter()
        time.sleep(self.delay_s)
        self.pub.publish(Header(stamp=msg.header.stamp, frame_id=self.get_name()))
        SleepNode.intervals[self.get_name()].append((start, time.perf_counter()))


class SleepNodeA(SleepNode):
    def __init__(self, **kwargs):
        super().__init__('sleep_a', **kwargs)


class SleepNodeB(SleepNode):
    def __init__(self, **kwargs):
        super().__init__('sleep_b', **kwargs)


class PidNode(Node):
    """Publishes the process id (std_msgs/String) on ``<name>_pid`` per ``left/image_rect``.

    ``exit_at`` (int, default 0 = never): the process ends at once (``os._exit(3)``) on that image.
    """

    def __init__(self, name, **kwargs):
        super().__init__(name, **kwargs)
        self.exit_at = self.declare_parameter('exit_at', 0).value
        self.handled = 0
        self.pub = self.create_publisher(String, f'{name}_pid', 10)
        self.create_subscription(Image, 'left/image_rect', self.on_image, 10)

    def on_image(self, msg):
        self.handled += 1
        if self.handled == self.exit_at:
            os._exit(3)
        self.pub.publish(String(data=str(os.getpid())))


class PidNodeA(PidNode):
    def __init__(self, **kwargs):
        super().__init__('pid_a', **kwargs)


class PidNodeB(PidNode):
    def __init__(self, **kwargs):
        super().__init__('pid_b', **kwargs)


def main(args=None):
    return spin_node(InvertNode, args)


if __name__ == '__main__':
    main()
