"""mvg_ros.bag.fastwrite: the same canonical CDR and the same MCAP bytes as rosbags, without big copies."""

from __future__ import annotations

import hashlib
import struct

import numpy as np
import pytest
from rclpy.serialization import serialize_message
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
from rosbags.serde import SerdeError
from rosbags.typesys import Stores as _Stores
from rosbags.typesys import get_types_from_msg, get_typestore
from sensor_msgs.msg import Image, PointCloud2
from stereo_msgs.msg import DisparityImage

from mvg_ros.bag.fastwrite import BIG_BYTES, DirectFile, PieceWriter, canonical_pieces, join
from mvg_ros.bag.io import TYPESTORE, BagWriter, read_messages
from mvg_ros.ros import convert


def plain(data: bytes, msgtype: str, store=TYPESTORE) -> bytes:
    """What BagWriter stored before: rosbags' decode + encode."""
    return bytes(store.serialize_cdr(store.deserialize_cdr(bytes(data), msgtype), msgtype))


def _cloud(h: int, w: int, pad: bool, rgb: bool) -> PointCloud2:
    rng = np.random.default_rng(h * w)
    xyz = rng.normal(size=(h, w, 3)).astype(np.float32)
    xyz[0, :3] = np.nan
    colours = rng.integers(0, 256, (h, w, 3), dtype=np.uint8) if rgb else None
    return convert.points_to_cloud(xyz, 123_456_789, 'stereo_left_optical', rgb=colours, pad=pad)


def _cases():
    """(name, msgtype, CDR) of the big messages the nodes publish, at sizes that test every alignment."""
    out = []
    for h, w in ((37, 71), (370, 1226), (1, 4099)):
        for pad in (True, False):
            for rgb in (True, False):
                msg = _cloud(h, w, pad, rgb)
                out.append((f'cloud {w}x{h} pad={pad} rgb={rgb}', 'sensor_msgs/msg/PointCloud2', msg))
    for w in (1226, 1227, 1229, 1230):  # DisparityImage: a float32 follows the image data (alignment)
        d = np.linspace(-1, 90, 370 * w, dtype=np.float32).reshape(370, w)
        d[5, 5] = np.nan
        msg = convert.disparity_to_msg(d, 5, 'stereo_left_optical', 707.1, 0.537, 0.0, 63.0)
        out.append((f'disparity {w}', 'stereo_msgs/msg/DisparityImage', msg))
    for enc, w in (('mono8', 1241), ('bgr8', 1227), ('32FC1', 1226)):
        arr = np.zeros((376, w, 3) if enc == 'bgr8' else (376, w), np.float32 if enc == '32FC1' else np.uint8)
        out.append((f'image {enc} {w}', 'sensor_msgs/msg/Image', convert.array_to_image(arr, enc, 9, 'cam')))
    small = convert.array_to_image(np.zeros((3, 5), np.uint8), 'mono8', 1, 'x')
    out.append(('image tiny', 'sensor_msgs/msg/Image', small))
    return [(name, msgtype, serialize_message(msg)) for name, msgtype, msg in out]


@pytest.mark.parametrize(('name', 'msgtype', 'data'), _cases(), ids=[c[0] for c in _cases()])
def test_canonical_pieces_equal_rosbags_round_trip(name, msgtype, data):
    pieces = canonical_pieces(TYPESTORE, data, msgtype)
    assert join(pieces) == plain(data, msgtype)
    if len(data) >= 4 * BIG_BYTES:  # the big array is a view of the input, not a copy
        assert any(isinstance(p, memoryview) and p.obj is data for p in pieces), name


def test_dirty_padding_trailing_bytes_and_bools_are_canonicalised():
    data = bytearray(serialize_message(_cloud(40, 100, True, True)))
    msgtype = 'sensor_msgs/msg/PointCloud2'
    # rclpy's padding is uninitialised: after 'x\0' (4+2 bytes) of the first PointField comes padding
    fields_at = 4 + 8 + 4 + len('stereo_left_optical') + 1
    fields_at = (fields_at + 3) & ~3  # height
    first_name = fields_at + 4 + 4 + 4  # height, width, fields count
    dirty = first_name + 4 + 2  # after the uint32 length and 'x\0'
    data[dirty:dirty + 2] = b'\xab\xcd'
    data += b'\x07\x07'  # trailing bytes rosbags drops
    is_dense = len(data) - 3
    data[is_dense] = 5  # a bool other than 0/1
    data = bytes(data)
    want = plain(data, msgtype)
    assert want != data[: len(want)]  # the test really has something to clean
    assert join(canonical_pieces(TYPESTORE, data, msgtype)) == want


def test_big_endian_and_other_array_types_fall_back_or_splice_exactly():
    msgtype = 'sensor_msgs/msg/PointCloud2'
    little = serialize_message(_cloud(30, 900, False, True))
    decoded = TYPESTORE.deserialize_cdr(little, msgtype)
    big = bytes(TYPESTORE.serialize_cdr(decoded, msgtype, little_endian=False))
    assert join(canonical_pieces(TYPESTORE, big, msgtype)) == plain(big, msgtype) == plain(little, msgtype)
    store = get_typestore(_Stores.ROS2_JAZZY)
    # float64 data after its uint32 count: without (Mixed) and with (Mixed8) 4 bytes of padding between
    store.register(get_types_from_msg('uint8 a\nfloat64[] v\nuint8 b\nint16[] w\nstring s',
                                      'test_msgs/msg/Mixed'))  # fmt: skip
    store.register(get_types_from_msg('uint32 a\nuint32 c\nfloat64[] v\nuint8 b\nint16[] w\nstring s',
                                      'test_msgs/msg/Mixed8'))  # fmt: skip
    store.register(get_types_from_msg('uint8[70000] fixed\nuint8 tail', 'test_msgs/msg/Fixed'))
    for name in ('test_msgs/msg/Mixed', 'test_msgs/msg/Mixed8'):
        for n in (9000, 9001):
            for text in ('end', 'endx'):
                extra = {'c': 4} if name.endswith('8') else {}
                msg = store.types[name](a=3, v=np.arange(n, dtype=np.float64), b=1, s=text,
                                        w=np.arange(n * 5 + 1, dtype=np.int16), **extra)  # fmt: skip
                data = bytes(store.serialize_cdr(msg, name))
                pieces = canonical_pieces(store, data, name)
                assert sum(isinstance(p, memoryview) for p in pieces) == 2  # both arrays spliced
                assert join(pieces) == plain(data, name, store)
    fixed = store.types['test_msgs/msg/Fixed'](fixed=np.arange(70000, dtype=np.uint8), tail=2)
    data = bytes(store.serialize_cdr(fixed, 'test_msgs/msg/Fixed'))
    fixed_type = 'test_msgs/msg/Fixed'
    assert join(canonical_pieces(store, data, fixed_type)) == plain(data, fixed_type, store)


def test_invalid_bytes_still_raise():
    with pytest.raises(SerdeError):
        canonical_pieces(TYPESTORE, b'\x00\x01\x00\x00\x05', 'sensor_msgs/msg/Image')
    data = serialize_message(_cloud(30, 900, True, True))
    with pytest.raises((SerdeError, struct.error, ValueError, IndexError)):
        canonical_pieces(TYPESTORE, data[: len(data) // 2], 'sensor_msgs/msg/PointCloud2')


@pytest.mark.parametrize('compress', [False, True])
def test_mcap_bytes_equal_rosbags_writer(tmp_path, compress):
    """Small and big messages on several topics, chunks closed at the same places: identical files."""
    msgs = [(name.split()[0], t, d) for name, t, d in _cases()]
    digests = []
    for cls in (Writer, PieceWriter):
        path = tmp_path / cls.__name__ / 'out'
        path.parent.mkdir()
        writer = cls(path, version=Writer.VERSION_LATEST, storage_plugin=StoragePlugin.MCAP)
        if compress:
            writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        writer.open()
        conns = {}
        for i, (topic, msgtype, data) in enumerate(msgs * 2):
            if topic not in conns:
                conns[topic] = writer.add_connection(f'/{topic}', msgtype, typestore=TYPESTORE)
            canonical = plain(data, msgtype)
            given = canonical if cls is Writer else canonical_pieces(TYPESTORE, data, msgtype)
            writer.write(conns[topic], 1000 + i, given)
        writer.close()
        digests.append([hashlib.sha1(p.read_bytes()).hexdigest() for p in sorted(path.iterdir())])
    assert digests[0] == digests[1]


def test_bag_writer_records_what_it_was_given(tmp_path):
    data = serialize_message(_cloud(370, 1226, True, True))
    image = serialize_message(convert.array_to_image(np.ones((5, 7), np.uint8), 'mono8', 3, 'c'))
    with BagWriter(tmp_path / 'b') as writer:
        writer.write_raw('/points2', 'sensor_msgs/msg/PointCloud2', data, 5)
        writer.write_raw('/image', 'sensor_msgs/msg/Image', memoryview(image), 6)
        writer.write('/disparity', DisparityImage(), 7)
    got = list(read_messages(tmp_path / 'b'))
    assert [m.topic for m in got] == ['/points2', '/image', '/disparity']
    assert got[0].data == plain(data, 'sensor_msgs/msg/PointCloud2')
    assert got[1].data == plain(image, 'sensor_msgs/msg/Image')
    assert isinstance(Image(), Image)


def test_direct_file_writes_exactly_the_bytes_given(tmp_path):
    path = tmp_path / 'f.bin'
    path.write_bytes(b'HEAD')
    direct = DirectFile.open(path, b'HEAD')
    if direct is None:
        pytest.skip(f'{tmp_path}: no O_DIRECT on this file system')
    rng = np.random.default_rng(3)
    want = bytearray(b'HEAD')
    for size in (1, 4095, 4096, 7, 20 << 20, 3, 1 << 20, 12345):  # across blocks and the staging buffer
        piece = rng.integers(0, 256, size, dtype=np.uint8).tobytes()
        direct.write(memoryview(piece))
        want += piece
        assert direct.tell() == len(want)
        if size == 7:  # a flush mid-file: the tail block is padded on disk, then rewritten
            direct.flush()
            on_disk = path.read_bytes()
            assert on_disk[: len(want)] == want and set(on_disk[len(want):]) <= {0}
            assert len(on_disk) % DirectFile.BLOCK == 0
    direct.close()
    assert path.read_bytes() == want


def test_write_behind_failure_is_raised_by_close(tmp_path, monkeypatch):
    """A queued write that fails (full disk) and no later write_raw: close raises BagWriteError."""
    from mvg_ros.bag.io import BagWriteError

    writer = BagWriter(tmp_path / 'b')
    writer.open()
    data = serialize_message(convert.array_to_image(np.ones((5, 7), np.uint8), 'mono8', 3, 'c'))
    writer.write_raw('/image', 'sensor_msgs/msg/Image', data, 1)
    writer._behind.flush()  # the first message is on disk

    def full(*args):
        raise OSError(28, 'No space left on device')

    monkeypatch.setattr(PieceWriter, 'write', full)
    writer.write_raw('/image', 'sensor_msgs/msg/Image', data, 2)
    with pytest.raises(BagWriteError, match=r'topic /image, after 1 messages\): No space left on device'):
        writer.close()
