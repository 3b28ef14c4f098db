"""mvg_ros.ros.tf: the transforms of the odometry and their messages, one builder for the node and the bags.

tf2_msgs has no wheel here, so the node's own /tf publisher cannot run in this environment: what is
tested is the builder it uses (rclpy's geometry_msgs/TransformStamped from the same numbers as the
recorder's rosbags messages), that the node says so when tf2_msgs is missing, and that the
recorder then derives the TF instead.
"""

import numpy as np
import pytest
from rclpy.parameter import Parameter

from mvg_ros.bag.frames import FrameDeriver
from mvg_ros.bag.io import TYPESTORE
from mvg_ros.core.lie import exp_so3, make_pose
from mvg_ros.core.metrics import T_from_quat
from mvg_ros.ros import tf as rtf
from mvg_ros.ros.odometry_node import StereoOdometryNode

T = make_pose(exp_so3([0.1, -0.2, 0.3]), [1.5, -2.0, 0.25])


def as_matrix(ts):
    t, q = ts.transform.translation, ts.transform.rotation
    return T_from_quat([t.x, t.y, t.z], [q.x, q.y, q.z, q.w])


@pytest.mark.parametrize('binding', ['rclpy', 'rosbags'])
def test_transform_stamped_carries_the_pose_frames_and_stamp(binding):
    types = rtf.rclpy_types() if binding == 'rclpy' else TYPESTORE.types
    tf = rtf.odometry_transform(1_700_000_000_123_456_789, 'odom', 'base_link', T)
    msg = rtf.transform_stamped(types, tf)
    assert (msg.header.frame_id, msg.child_frame_id) == ('odom', 'base_link')
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1_700_000_000, 123_456_789)
    np.testing.assert_allclose(as_matrix(msg), T, atol=1e-12)
    if binding == 'rclpy':  # a real rclpy message: it serialises
        from rclpy.serialization import deserialize_message, serialize_message

        back = deserialize_message(serialize_message(msg), type(msg))
        np.testing.assert_allclose(as_matrix(back), T, atol=1e-12)


def test_rig_transforms_are_the_extrinsic_and_the_baseline():
    base, right = rtf.rig_transforms(5, 'base_link', 'left_optical', 'right_optical', T, 0.54)
    assert (base.parent, base.child, right.parent, right.child) == (
        'base_link', 'left_optical', 'left_optical', 'right_optical')
    np.testing.assert_array_equal(base.T, T)
    np.testing.assert_array_equal(right.T[:3, :3], np.eye(3))
    assert right.T[:3, 3].tolist() == [0.54, 0.0, 0.0]


def test_node_without_tf2_msgs_says_so(context):
    assert rtf.tf_message_class() is None  # no tf2_msgs wheel in this environment
    node = StereoOdometryNode(context=context, parameter_overrides=[Parameter('backend', value='none')])
    try:
        assert node.diag.values['tf'] == 'not published: tf2_msgs is not installed'
        assert not [p for p in node.publishers if p.topic_name in ('/tf', '/tf_static')]
    finally:
        node.destroy_node()
    node = StereoOdometryNode(context=context, parameter_overrides=[Parameter('backend', value='none'),
                                                                     Parameter('publish_tf', value=False)])
    try:
        assert 'tf' not in node.diag.values
    finally:
        node.destroy_node()


def test_recorder_derives_only_the_ground_truth_when_a_node_publishes_tf():
    from nav_msgs.msg import Odometry
    from rclpy.serialization import serialize_message

    own = FrameDeriver(ground_truth_only=True)
    odom = Odometry(child_frame_id='base_link')
    odom.header.frame_id = 'odom'
    odom.pose.pose.orientation.w = 1.0
    data = serialize_message(odom)
    assert own.observe('/stereo/odom', 'nav_msgs/msg/Odometry', data, 0) == []
    assert FrameDeriver().observe('/stereo/odom', 'nav_msgs/msg/Odometry', data, 0)
