"""A node for test_batch.py (``batch_probe:IsolationProbe``): reports how its graph is isolated.

On its first ``left/camera_info`` it publishes a std_msgs/String on ``isolation``:
``domain=<the context's ROS domain id> range=<ROS_AUTOMATIC_DISCOVERY_RANGE when the node was
created> pid=<process id>``.
"""

import os

from rclpy.node import Node
from sensor_msgs.msg import CameraInfo
from std_msgs.msg import String


class IsolationProbe(Node):
    def __init__(self, **kwargs):
        super().__init__('isolation_probe', **kwargs)
        self.range_at_start = os.environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE', '')
        self.sent = False
        self.pub = self.create_publisher(String, 'isolation', 10)
        self.create_subscription(CameraInfo, 'left/camera_info', self.on_info, 10)

    def on_info(self, msg):
        if self.sent:
            return
        self.sent = True
        domain = self.context.get_domain_id()
        self.pub.publish(String(data=f'domain={domain} range={self.range_at_start} pid={os.getpid()}'))
