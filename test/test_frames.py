"""Derived TF (/tf_static, /tf) from camera_info, odometry and ground truth; the recorder writes it."""

import numpy as np
import pytest
from nav_msgs.msg import Odometry
from rclpy.serialization import serialize_message
from sensor_msgs.msg import CameraInfo, Image

from mvg_ros.bag.frames import R_BASE_OPTICAL, TF_STATIC_TOPIC, TF_TOPIC, TF_TYPE, FrameDeriver
from mvg_ros.bag.io import TYPESTORE, BagWriter, read_messages
from mvg_ros.bag.runner import play_live, run_bag
from mvg_ros.core.metrics import T_from_quat
from mvg_ros.ros.convert import pose_to_odometry

T0 = 1_700_000_000_000_000_000
BASELINE = 0.25
FX = 400.0


def _infos(stamp_ns):
    left = CameraInfo(width=8, height=6)
    right = CameraInfo(width=8, height=6)
    left.header.frame_id, right.header.frame_id = 'cam_l', 'cam_r'
    left.header.stamp.sec, left.header.stamp.nanosec = divmod(stamp_ns, 10**9)
    right.header.stamp = left.header.stamp
    left.p = [FX, 0.0, 4.0, 0.0, 0.0, FX, 3.0, 0.0, 0.0, 0.0, 1.0, 0.0]
    right.p = [FX, 0.0, 4.0, -FX * BASELINE, 0.0, FX, 3.0, 0.0, 0.0, 0.0, 1.0, 0.0]
    return left, right


def _gt_pose(i):
    """Camera (optical axes) 1.5 m up, moving forward 0.5 m per frame, yawing a little."""
    yaw = 0.05 * i
    R_yaw = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = R_yaw @ R_BASE_OPTICAL
    T[:3, 3] = [0.5 * i, 0.0, 1.5]
    return T


def _transforms(data):
    msg = TYPESTORE.deserialize_cdr(data, TF_TYPE)
    out = {}
    for t in msg.transforms:
        tr, q = t.transform.translation, t.transform.rotation
        out[(t.header.frame_id, t.child_frame_id)] = T_from_quat([tr.x, tr.y, tr.z], [q.x, q.y, q.z, q.w])
    return out


def test_static_frames_estimate_and_ground_truth():
    d = FrameDeriver()
    left, right = _infos(T0)
    assert (
        d.observe('/stereo/left/camera_info', 'sensor_msgs/msg/CameraInfo', serialize_message(left), T0) == []
    )
    out = d.observe('/stereo/right/camera_info', 'sensor_msgs/msg/CameraInfo', serialize_message(right), T0)
    assert [topic for topic, _ in out] == [TF_STATIC_TOPIC]
    static = _transforms(out[0][1])
    np.testing.assert_allclose(static[('base_link', 'cam_l')][:3, :3], R_BASE_OPTICAL, atol=1e-12)
    np.testing.assert_allclose(static[('cam_l', 'cam_r')][:3, 3], [BASELINE, 0, 0], atol=1e-12)
    # the same camera_info again derives nothing
    assert (
        d.observe('/stereo/right/camera_info', 'sensor_msgs/msg/CameraInfo', serialize_message(right), T0)
        == []
    )

    # ground truth: its own frames; the first true camera pose coincides with the estimate's start
    for i in range(3):
        gt = pose_to_odometry(_gt_pose(i), T0 + i, 'odom', 'cam_l')
        out = d.observe('/ground_truth/odom', 'nav_msgs/msg/Odometry', serialize_message(gt), T0 + i)
        if i == 0:
            assert [topic for topic, _ in out] == [TF_STATIC_TOPIC, TF_TOPIC]
            T_odom_gt = _transforms(out[0][1])[('odom', 'odom_gt')]
            T_start = T_odom_gt @ _transforms(out[1][1])[('odom_gt', 'cam_l_gt')]
            np.testing.assert_allclose(T_start, static[('base_link', 'cam_l')], atol=1e-9)
        else:
            assert [topic for topic, _ in out] == [TF_TOPIC]
            np.testing.assert_allclose(
                _transforms(out[0][1])[('odom_gt', 'cam_l_gt')], _gt_pose(i), atol=1e-9
            )

    # the estimate: odom -> base_link at the odometry's stamp
    est = Odometry()
    est.header.frame_id, est.child_frame_id = 'odom', 'base_link'
    est.header.stamp.sec = 5
    est.pose.pose.position.x = 2.0
    est.pose.pose.orientation.w = 1.0
    out = d.observe('/stereo/odom', 'nav_msgs/msg/Odometry', serialize_message(est), T0)
    tf = TYPESTORE.deserialize_cdr(out[0][1], TF_TYPE).transforms[0]
    assert out[0][0] == TF_TOPIC and tf.header.stamp.sec == 5 and tf.transform.translation.x == 2.0
    # not odometry, or a broken pose: nothing
    est.pose.pose.orientation.w = 0.0
    assert d.observe('/stereo/odom', 'nav_msgs/msg/Odometry', serialize_message(est), T0) == []
    assert d.observe('/stereo/odom_optimized', 'nav_msgs/msg/Odometry', serialize_message(est), T0) == []
    assert d.observe('/stereo/left/image_rect', 'sensor_msgs/msg/Image', serialize_message(Image()), T0) == []


def _make_bag(path, n=4):
    with BagWriter(path, keep_partial=False) as w:
        for i in range(n):
            t = T0 + i * 100_000_000
            left, right = _infos(t)
            img = Image(height=6, width=8, encoding='mono8', step=8)
            img.header = left.header
            img.data = bytes(range(48))
            w.write('/stereo/left/image_rect', img, t)
            w.write('/stereo/left/camera_info', left, t)
            w.write('/stereo/right/camera_info', right, t)
            w.write('/ground_truth/odom', pose_to_odometry(_gt_pose(i), t, 'odom', 'cam_l'), t)
    return path


@pytest.mark.parametrize('compress', [False, True])
def test_run_records_derived_tf_and_compresses(tmp_path, compress):
    bag = _make_bag(tmp_path / 'in')
    run_bag(bag, tmp_path / 'out', ['relay_nodes:InvertNode'], progress=False, tf=True, compress=compress)
    msgs = list(read_messages(tmp_path / 'out'))
    static = [m for m in msgs if m.topic == TF_STATIC_TOPIC]
    dynamic = [m for m in msgs if m.topic == TF_TOPIC]
    assert all(m.msgtype == TF_TYPE for m in static + dynamic)
    # camera frames once (the camera_info never changes), then the ground-truth anchor
    assert len(static) == 2 and len(dynamic) == 4
    assert set(_transforms(static[-1].data)) == {
        ('base_link', 'cam_l'),
        ('cam_l', 'cam_r'),
        ('odom', 'odom_gt'),
    }
    assert [m.stamp_ns for m in dynamic] == [T0 + i * 100_000_000 for i in range(4)]
    mcap = next((tmp_path / 'out').glob('*.mcap')).read_bytes()
    assert (b'zstd' in mcap) is compress
    # default (tf=None): no odometry node, nothing derived
    run_bag(bag, tmp_path / 'plain', ['relay_nodes:InvertNode'], progress=False)
    assert not {m.topic for m in read_messages(tmp_path / 'plain')} & {TF_TOPIC, TF_STATIC_TOPIC}


def test_live_run_records_the_same_derived_tf(tmp_path):
    """The live player shares the lockstep recorder: the same /tf_static, and /tf per ground-truth pose."""
    bag = _make_bag(tmp_path / 'in')
    play_live(
        bag, tmp_path / 'out', ['relay_nodes:InvertNode'], rate=4.0, progress=False, tf=True, linger_s=0.3
    )
    msgs = list(read_messages(tmp_path / 'out'))
    static = [m for m in msgs if m.topic == TF_STATIC_TOPIC]
    dynamic = [m for m in msgs if m.topic == TF_TOPIC]
    assert static and set(_transforms(static[-1].data)) == {
        ('base_link', 'cam_l'),
        ('cam_l', 'cam_r'),
        ('odom', 'odom_gt'),
    }
    assert [m.stamp_ns for m in dynamic] == [T0 + i * 100_000_000 for i in range(4)]
    play_live(bag, tmp_path / 'plain', ['relay_nodes:InvertNode'], rate=4.0, progress=False, linger_s=0.3)
    assert not {m.topic for m in read_messages(tmp_path / 'plain')} & {TF_TOPIC, TF_STATIC_TOPIC}
