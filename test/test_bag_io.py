"""Bag I/O: round trips in both storages, ROS 1 read, error paths, keep_partial semantics."""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from nav_msgs.msg import Odometry
from rclpy.serialization import serialize_message
from rosbags.rosbag1 import Writer as Writer1
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from sensor_msgs.msg import CameraInfo, Image

from mvg_ros.bag.io import (
    BagWriter,
    bag_topics,
    deserialize,
    has_header,
    header_stamp_ns,
    message_class,
    msgtype_of,
    read_messages,
)
from mvg_ros.errors import BagError


def make_image(i: int) -> Image:
    msg = Image()
    msg.header.stamp.sec = 100 + i
    msg.header.stamp.nanosec = 1000 * i + 7
    msg.header.frame_id = 'stereo_left_optical'
    msg.height, msg.width, msg.step = 3, 5, 16  # padded rows
    msg.encoding = 'mono8'
    msg.is_bigendian = 0
    msg.data = bytes(((np.arange(48) * (i + 3)) % 251).astype(np.uint8))
    return msg


def make_info(i: int) -> CameraInfo:
    msg = CameraInfo()
    msg.header.stamp.sec = 100 + i
    msg.header.frame_id = 'stereo_right_optical'
    msg.width, msg.height = 640, 480
    msg.distortion_model = 'plumb_bob'
    msg.d = [0.1 * i, -0.02, 0.001, 0.0, 0.3]
    msg.k = [500.0 + i, 0.0, 320.5, 0.0, 501.0, 240.25, 0.0, 0.0, 1.0]
    msg.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    msg.p = [500.0 + i, 0.0, 320.5, -60.0, 0.0, 501.0, 240.25, 0.0, 0.0, 0.0, 1.0, 0.0]
    msg.binning_x, msg.binning_y = 1, 2
    msg.roi.x_offset, msg.roi.width, msg.roi.do_rectify = 3, 600, True
    return msg


def make_odom(i: int) -> Odometry:
    msg = Odometry()
    msg.header.stamp.sec = 100 + i
    msg.header.frame_id = 'odom'
    msg.child_frame_id = 'stereo_left_optical'
    msg.pose.pose.position.x = 1.5 * i
    msg.pose.pose.position.y = -0.25
    msg.pose.pose.position.z = 3.0
    msg.pose.pose.orientation.x = 0.5
    msg.pose.pose.orientation.y = 0.5
    msg.pose.pose.orientation.z = -0.5
    msg.pose.pose.orientation.w = 0.5
    msg.pose.covariance = [float(k) for k in range(36)]
    msg.twist.twist.linear.x = 0.75
    msg.twist.twist.angular.z = -0.125
    return msg


def fields_equal(a: object, b: object) -> None:
    """Compare two rclpy messages field by field (recursively), with the field path on failure."""
    assert type(a) is type(b)
    for name in a.get_fields_and_field_types():  # type: ignore[attr-defined]
        va, vb = getattr(a, name), getattr(b, name)
        if hasattr(va, 'get_fields_and_field_types'):
            fields_equal(va, vb)
        elif isinstance(va, (bytes, str, int, float, bool)):
            assert va == vb, name
        else:  # arrays / sequences
            np.testing.assert_array_equal(np.asarray(va), np.asarray(vb), err_msg=name)


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_round_trip(tmp_path, storage):
    path = tmp_path / 'bag'
    written = []
    with BagWriter(path, storage=storage) as writer:
        for i in range(3):
            msgs = (('/left/image', make_image(i)), ('/right/info', make_info(i)), ('/odom', make_odom(i)))
            for topic, msg in msgs:
                stamp_ns = 1_000_000_000 * (100 + i) + len(written)
                writer.write(topic, msg, stamp_ns)
                written.append((topic, msg, stamp_ns))
    assert (path / 'metadata.yaml').exists()
    suffix = '.mcap' if storage == 'mcap' else '.db3'
    assert (path / f'bag{suffix}').exists()
    meta = yaml.safe_load((path / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert (meta['version'], meta['storage_identifier']) == (9, storage)
    assert meta['relative_file_paths'] == [f'bag{suffix}']
    assert meta['message_count'] == 9

    got = list(read_messages(path))
    assert [(m.topic, m.stamp_ns) for m in got] == [(t, s) for t, _, s in written]
    for (_, msg, _), rec in zip(written, got, strict=True):
        assert rec.msgtype == msgtype_of(msg)
        fields_equal(deserialize(rec.data, rec.msgtype), msg)
    assert bag_topics(path) == {
        '/left/image': ('sensor_msgs/msg/Image', 3),
        '/right/info': ('sensor_msgs/msg/CameraInfo', 3),
        '/odom': ('nav_msgs/msg/Odometry', 3),
    }
    # topic filter and log-time order even when written out of order
    only = [m.topic for m in read_messages(path, topics=['/odom'])]
    assert only == ['/odom'] * 3


def test_bare_mcap_file_and_log_time_order(tmp_path):
    path = tmp_path / 'bag'
    with BagWriter(path) as writer:
        for stamp_ns in (30, 10, 20):
            writer.write('/odom', make_odom(stamp_ns), stamp_ns)
    stamps = [m.stamp_ns for m in read_messages(path / 'bag.mcap')]
    assert stamps == [10, 20, 30]


def test_ros1_bag_is_converted_to_cdr(tmp_path):
    ts1 = get_typestore(Stores.ROS1_NOETIC)
    Img = ts1.types['sensor_msgs/msg/Image']
    Header = ts1.types['std_msgs/msg/Header']
    Time = ts1.types['builtin_interfaces/msg/Time']
    data = np.arange(15, dtype=np.uint8)
    path = tmp_path / 'old.bag'
    with Writer1(path) as writer:
        conn = writer.add_connection('/cam/image_raw', 'sensor_msgs/msg/Image', typestore=ts1)
        for k in (2, 1):
            msg = Img(
                header=Header(seq=42 + k, stamp=Time(sec=10 + k, nanosec=5), frame_id='cam'),
                height=3, width=5, encoding='mono8', is_bigendian=0, step=5, data=data * k,
            )
            writer.write(conn, 1_000 * k, ts1.serialize_ros1(msg, 'sensor_msgs/msg/Image'))
    got = list(read_messages(path))
    assert [m.stamp_ns for m in got] == [1_000, 2_000]
    img = deserialize(got[0].data, got[0].msgtype)
    assert isinstance(img, Image)
    assert (img.header.stamp.sec, img.header.stamp.nanosec, img.header.frame_id) == (11, 5, 'cam')
    assert (img.height, img.width, img.step, img.encoding) == (3, 5, 5, 'mono8')
    assert bytes(img.data) == data.tobytes()
    assert bag_topics(path) == {'/cam/image_raw': ('sensor_msgs/msg/Image', 2)}


def test_ros1_camera_info_fields_map_to_ros2(tmp_path):
    ts1 = get_typestore(Stores.ROS1_NOETIC)
    t = ts1.types
    stamp = t['builtin_interfaces/msg/Time'](sec=3, nanosec=4)
    msg = t['sensor_msgs/msg/CameraInfo'](
        header=t['std_msgs/msg/Header'](seq=1, stamp=stamp, frame_id='c'),
        height=480, width=640, distortion_model='plumb_bob', D=np.array([0.1, -0.2, 0.0, 0.001, 0.0]),
        K=np.arange(9.0), R=np.eye(3).ravel(), P=np.arange(12.0) - 5, binning_x=1, binning_y=2,
        roi=t['sensor_msgs/msg/RegionOfInterest'](x_offset=1, y_offset=2, height=3, width=4, do_rectify=True),
    )
    with Writer1(tmp_path / 'ci.bag') as writer:
        conn = writer.add_connection('/left/camera_info', 'sensor_msgs/msg/CameraInfo', typestore=ts1)
        writer.write(conn, 5, ts1.serialize_ros1(msg, 'sensor_msgs/msg/CameraInfo'))
    (rec,) = read_messages(tmp_path / 'ci.bag')
    info = deserialize(rec.data, rec.msgtype)
    assert (info.header.stamp.sec, info.header.stamp.nanosec, info.header.frame_id) == (3, 4, 'c')
    assert (info.height, info.width, info.distortion_model) == (480, 640, 'plumb_bob')
    np.testing.assert_array_equal(info.d, msg.D)
    np.testing.assert_array_equal(info.k, msg.K)
    np.testing.assert_array_equal(info.r, msg.R)
    np.testing.assert_array_equal(info.p, msg.P)
    assert (info.binning_x, info.binning_y) == (1, 2)
    roi = info.roi
    assert (roi.x_offset, roi.y_offset, roi.height, roi.width, roi.do_rectify) == (1, 2, 3, 4, True)


def test_ros1_custom_type_is_read_but_not_deserialised(tmp_path):
    ts1 = get_typestore(Stores.ROS1_NOETIC)
    ts1.register(get_types_from_msg('int32 x\nstring name', 'my_pkg/msg/Thing'))
    path = tmp_path / 'custom.bag'
    with Writer1(path) as writer:
        conn = writer.add_connection('/thing', 'my_pkg/msg/Thing', typestore=ts1)
        thing = ts1.types['my_pkg/msg/Thing'](x=7, name='ab')
        writer.write(conn, 5, ts1.serialize_ros1(thing, 'my_pkg/msg/Thing'))
    (msg,) = read_messages(path)
    assert (msg.topic, msg.msgtype, msg.stamp_ns) == ('/thing', 'my_pkg/msg/Thing', 5)
    assert msg.data == b'\x00\x01\x00\x00' + b'\x07\x00\x00\x00' + b'\x03\x00\x00\x00ab\x00'
    with pytest.raises(BagError, match="unknown message type 'my_pkg/msg/Thing'"):
        deserialize(msg.data, msg.msgtype)


def small_bag(tmp_path, n=50):
    path = tmp_path / 'bag'
    with BagWriter(path) as writer:
        for i in range(n):
            writer.write('/left/image', make_image(i), i)
    return path


def test_missing_bag(tmp_path):
    with pytest.raises(BagError, match='nope.*no such bag'):
        read_messages(tmp_path / 'nope')
    with pytest.raises(BagError, match='nope.*no such bag'):
        bag_topics(tmp_path / 'nope')


def test_not_a_bag(tmp_path):
    (tmp_path / 'dir').mkdir()
    with pytest.raises(BagError, match='dir.*without metadata.yaml'):
        read_messages(tmp_path / 'dir')
    (tmp_path / 'notes.txt').write_text('hello')
    with pytest.raises(BagError, match='notes.txt.*not a bag'):
        read_messages(tmp_path / 'notes.txt')


def test_truncated_bag(tmp_path):
    path = small_bag(tmp_path)
    storage = path / 'bag.mcap'
    raw = storage.read_bytes()
    storage.write_bytes(raw[: len(raw) // 2])
    unfinished = r'bag: recording was not finished \(no footer in bag.mcap.*recover it with `mvg-ros repair'
    with pytest.raises(BagError, match=unfinished):
        list(read_messages(path))


def test_corrupted_bag(tmp_path):
    path = small_bag(tmp_path)
    storage = path / 'bag.mcap'
    raw = bytearray(storage.read_bytes())
    raw[:64] = b'\xff' * 64  # destroy the magic and the header
    storage.write_bytes(bytes(raw))
    with pytest.raises(BagError, match='truncated or corrupted'):
        list(read_messages(path))
    garbage = tmp_path / 'garbage.bag'
    garbage.write_bytes(b'#ROSBAG V2.0\n' + b'\x00' * 40)
    with pytest.raises(BagError, match='garbage.bag.*truncated or corrupted'):
        list(read_messages(garbage))
    (path / 'metadata.yaml').write_text('{{{')
    with pytest.raises(BagError, match=r'corrupted bag \(ReaderError: Could not load YAML[^\n]*$'):
        list(read_messages(path))


def test_topic_absent(tmp_path):
    path = small_bag(tmp_path, n=2)
    with pytest.raises(BagError, match='/nope.*absent.*/left/image'):
        list(read_messages(path, topics=['/nope']))


def test_unknown_message_type(tmp_path):
    with pytest.raises(BagError, match="unknown message type 'no_pkg/msg/Thing'"):
        message_class('no_pkg/msg/Thing')
    with pytest.raises(BagError, match='pkg/msg/Name'):
        message_class('Image')
    with BagWriter(tmp_path / 'bag') as writer, pytest.raises(BagError, match='unknown message type'):
        writer.write_raw('/x', 'no_pkg/msg/Thing', b'\x00\x01\x00\x00', 0)
    with pytest.raises(BagError, match='cannot deserialise 3 bytes as sensor_msgs/msg/Image'):
        deserialize(b'\x00\x01\x00', 'sensor_msgs/msg/Image')


def test_write_after_close(tmp_path):
    writer = BagWriter(tmp_path / 'bag')
    with writer:
        writer.write('/odom', make_odom(0), 0)
    with pytest.raises(BagError, match='bag is not open for writing .topic /odom'):
        writer.write('/odom', make_odom(1), 1)


def test_abort_drops_the_output(tmp_path):
    writer = BagWriter(tmp_path / 'bag', keep_partial=True)
    writer.open()
    writer.write('/odom', make_odom(0), 0)
    writer.abort()
    assert list(tmp_path.iterdir()) == []


def test_existing_output(tmp_path):
    path = small_bag(tmp_path, n=2)
    with pytest.raises(BagError, match='exists already'):
        BagWriter(path).open()
    with BagWriter(path, overwrite=True) as writer:
        writer.write('/odom', make_odom(1), 5)
    assert bag_topics(path) == {'/odom': ('nav_msgs/msg/Odometry', 1)}


@pytest.mark.parametrize('exc_type', [RuntimeError, KeyboardInterrupt])
def test_keep_partial_true_keeps_what_was_written(tmp_path, exc_type):
    path = tmp_path / 'rec'
    with pytest.raises(exc_type), BagWriter(path, keep_partial=True) as writer:
        for i in range(4):
            writer.write('/odom', make_odom(i), i)
        raise exc_type('boom')
    got = list(read_messages(path))
    assert [m.stamp_ns for m in got] == [0, 1, 2, 3]
    fields_equal(deserialize(got[3].data, got[3].msgtype), make_odom(3))


@pytest.mark.parametrize('exc_type', [RuntimeError, KeyboardInterrupt])
def test_keep_partial_false_removes_output(tmp_path, exc_type):
    path = tmp_path / 'synth'
    with pytest.raises(exc_type), BagWriter(path, keep_partial=False) as writer:
        writer.write('/odom', make_odom(0), 0)
        assert not path.exists()  # staged in a temporary sibling
        raise exc_type('boom')
    assert list(tmp_path.iterdir()) == []
    with BagWriter(path, keep_partial=False) as writer:
        writer.write('/odom', make_odom(0), 0)
    assert [p.name for p in tmp_path.iterdir()] == ['synth']
    assert sorted(p.name for p in path.iterdir()) == ['metadata.yaml', 'synth.mcap']


def test_compressed_mcap_round_trip(tmp_path):
    path = tmp_path / 'small'
    with BagWriter(path, compress=True) as writer:
        for i in range(5):
            writer.write('/left/image', make_image(i), i)
    got = list(read_messages(path))
    assert [m.stamp_ns for m in got] == list(range(5))
    fields_equal(deserialize(got[4].data, got[4].msgtype), make_image(4))
    with pytest.raises(BagError, match='cannot create bag: .*does not support storage-side compression'):
        BagWriter(tmp_path / 'db', storage='sqlite3', compress=True).open()
    assert not (tmp_path / 'db').exists()


def test_header_stamp_ns_reads_cdr_without_deserialising():
    from mvg_ros.bag.io import TYPESTORE

    msg = make_image(3)
    want = (100 + 3) * 1_000_000_000 + 3007
    little = serialize_message(msg)
    assert header_stamp_ns(little) == want
    image = 'sensor_msgs/msg/Image'
    big = TYPESTORE.serialize_cdr(TYPESTORE.deserialize_cdr(little, image), image, little_endian=False)
    assert big[1] & 1 == 0
    assert header_stamp_ns(big) == want
    with pytest.raises(BagError, match='8 bytes are too short for a CDR sensor_msgs/msg/Image'):
        header_stamp_ns(little[:8], image)
    assert has_header('sensor_msgs/msg/Image') and has_header('nav_msgs/msg/Path')
    assert not has_header('rosgraph_msgs/msg/Clock') and not has_header('no_such/msg/Type')


def test_write_raw_rejects_bytes_of_another_type(tmp_path):
    with BagWriter(tmp_path / 'bad') as writer:
        with pytest.raises(BagError, match=r'topic /x: bytes are not a valid sensor_msgs/msg/Image'):
            writer.write_raw('/x', 'sensor_msgs/msg/Image', b'\x00\x01\x00\x00\x05', 1)
