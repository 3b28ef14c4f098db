"""mvg_ros.ros.convert: round trips and error paths for every message type it converts."""

import array
import dataclasses
import sys

import cv2
import numpy as np
import pytest
from builtin_interfaces.msg import Time
from sensor_msgs.msg import CameraInfo, Image, PointCloud2, PointField

from mvg_ros.core.camera import StereoCameraModel
from mvg_ros.errors import CalibrationError, ConversionError
from mvg_ros.ros import convert

H, W = 17, 33  # odd sizes on purpose
RNG = np.random.default_rng(7)
HOST_BIG = sys.byteorder == 'big'


def sample(encoding: str, h: int = H, w: int = W) -> np.ndarray:
    dtype, channels = convert.ENCODINGS[encoding]
    shape = (h, w) if channels == 1 else (h, w, channels)
    if dtype == np.float32:
        a = RNG.normal(0, 100, shape).astype(np.float32)
        a.flat[[0, 5, 11]] = [np.nan, np.inf, -np.inf]
        return a
    return RNG.integers(0, np.iinfo(dtype).max, shape, endpoint=True).astype(dtype)


def raw_image(arr: np.ndarray, encoding: str, pad: int = 0, big: bool = HOST_BIG) -> Image:
    """An Image written by hand (not by array_to_image): optional row padding and byte order."""
    dtype = arr.dtype.newbyteorder('>' if big else '<')
    rows = np.ascontiguousarray(arr.astype(dtype)).reshape(arr.shape[0], -1).view(np.uint8)
    padded = np.full((rows.shape[0], rows.shape[1] + pad), 0xAB, np.uint8)
    padded[:, : rows.shape[1]] = rows
    return Image(
        height=arr.shape[0],
        width=arr.shape[1],
        encoding=encoding,
        is_bigendian=big,
        step=padded.shape[1],
        data=padded.tobytes(),
    )


# ---------------------------------------------------------------------------------------- stamps
@pytest.mark.parametrize(
    'stamp_ns', [0, 1, 999_999_999, 1_000_000_000, 1_733_000_000_123_456_789, -1, -1_500_000_000]
)
def test_stamp_round_trip(stamp_ns):
    stamp = convert.ns_to_stamp(stamp_ns)
    assert 0 <= stamp.nanosec < 1_000_000_000
    assert convert.stamp_to_ns(stamp) == stamp_ns


def test_stamp_out_of_range():
    with pytest.raises(ConversionError, match=r'stamp_ns = 3000000000000000000 does not fit'):
        convert.ns_to_stamp(3 * 10**18)


def test_make_header():
    header = convert.make_header(1_500_000_001, 'cam')
    assert (header.stamp.sec, header.stamp.nanosec, header.frame_id) == (1, 500_000_001, 'cam')
    assert convert.stamp_to_ns(Time(sec=3, nanosec=7)) == 3_000_000_007


# ---------------------------------------------------------------------------------------- images
@pytest.mark.parametrize('encoding', list(convert.ENCODINGS))
def test_image_round_trip(encoding):
    arr = sample(encoding)
    msg = convert.array_to_image(arr, encoding, 42, 'cam')
    dtype, channels = convert.ENCODINGS[encoding]
    assert (msg.height, msg.width, msg.encoding, msg.header.frame_id) == (H, W, encoding, 'cam')
    assert msg.step == W * channels * dtype.itemsize
    assert len(msg.data) == H * msg.step
    assert bool(msg.is_bigendian) == HOST_BIG
    assert isinstance(msg.data, array.array)
    back = convert.image_to_array(msg, topic='/cam/image')
    assert back.shape == arr.shape and back.dtype == arr.dtype
    np.testing.assert_array_equal(back, arr)


@pytest.mark.parametrize('encoding', list(convert.ENCODINGS))
def test_image_padded_step(encoding):
    arr = sample(encoding)
    msg = raw_image(arr, encoding, pad=7)
    back = convert.image_to_array(msg)
    np.testing.assert_array_equal(back, arr)


@pytest.mark.parametrize('encoding', ['mono16', '16UC1', '32FC1'])
@pytest.mark.parametrize('pad', [0, 6])
def test_image_big_endian(encoding, pad):
    arr = sample(encoding)
    msg = raw_image(arr, encoding, pad=pad, big=True)
    assert msg.is_bigendian
    back = convert.image_to_array(msg)
    assert back.dtype.isnative and back.dtype == arr.dtype.newbyteorder('=')
    np.testing.assert_array_equal(back, arr)
    # and the same values written little-endian
    np.testing.assert_array_equal(convert.image_to_array(raw_image(arr, encoding, pad=pad, big=False)), arr)


def test_big_endian_array_written_in_host_order():
    arr = sample('mono16').astype('>u2')
    msg = convert.array_to_image(arr, 'mono16', 0, '')
    assert bool(msg.is_bigendian) == HOST_BIG
    np.testing.assert_array_equal(convert.image_to_array(msg), arr)


def test_image_read_is_zero_copy_and_read_only():
    arr = sample('bgr8')
    msg = convert.array_to_image(arr, 'bgr8', 0, '')
    back = convert.image_to_array(msg)
    assert np.shares_memory(back, np.frombuffer(msg.data, np.uint8))
    with pytest.raises(ValueError, match='read-only'):
        back[0, 0, 0] = 1


def test_image_accepts_non_contiguous_input():
    arr = sample('rgb8', 40, 70)[3:20, 5:38]
    assert not arr.flags.c_contiguous
    np.testing.assert_array_equal(convert.image_to_array(convert.array_to_image(arr, 'rgb8', 0, '')), arr)


def test_single_channel_accepts_trailing_axis():
    arr = sample('mono8')
    msg = convert.array_to_image(arr[..., None], 'mono8', 0, '')
    np.testing.assert_array_equal(convert.image_to_array(msg), arr)


def test_image_errors_name_topic_field_value():
    good = convert.array_to_image(sample('mono16'), 'mono16', 0, '')
    bad = Image(height=2, width=2, encoding='yuv422', step=4, data=bytes(8))
    with pytest.raises(ConversionError, match=r"/cam/left: field encoding = 'yuv422' is not supported"):
        convert.image_to_array(bad, topic='/cam/left')
    short = Image(height=H, width=W, encoding='mono16', step=good.step, data=bytes(good.data)[:-2])
    with pytest.raises(
        ConversionError, match=rf'/t: field data has {H * W * 2 - 2} bytes, height \* step = 17 \* 66'
    ):
        convert.image_to_array(short, topic='/t')
    narrow = Image(height=H, width=W, encoding='mono16', step=W, data=bytes(H * W))
    with pytest.raises(
        ConversionError, match=r'/t: field step = 33 < width \* bytes per pixel = 33 \* 2 = 66'
    ):
        convert.image_to_array(narrow, topic='/t')
    with pytest.raises(ConversionError, match=r'/t: empty image: height = 0, width = 5'):
        convert.image_to_array(Image(height=0, width=5, encoding='mono8', step=5), topic='/t')


def test_array_to_image_errors():
    with pytest.raises(ConversionError, match=r"array dtype uint8 does not fit encoding 'mono16'"):
        convert.array_to_image(sample('mono8'), 'mono16', 0, '')
    with pytest.raises(ConversionError, match=r"array shape \(17, 33\) does not fit encoding 'bgr8'"):
        convert.array_to_image(sample('mono8'), 'bgr8', 0, '')
    with pytest.raises(ConversionError, match=r"encoding = 'bgr16' is not supported"):
        convert.array_to_image(sample('mono8'), 'bgr16', 0, '')
    with pytest.raises(ConversionError, match=r'empty image: array shape \(0, 4\)'):
        convert.array_to_image(np.zeros((0, 4), np.uint8), 'mono8', 0, '')


def test_to_gray8():
    bgr = sample('bgr8')
    expected = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    np.testing.assert_array_equal(convert.to_gray8(bgr, 'bgr8'), expected)
    np.testing.assert_array_equal(convert.to_gray8(np.ascontiguousarray(bgr[..., ::-1]), 'rgb8'), expected)
    bgra = np.dstack([bgr, np.full(bgr.shape[:2], 9, np.uint8)])
    np.testing.assert_array_equal(convert.to_gray8(bgra, 'bgra8'), expected)
    mono16 = sample('mono16')
    gray = convert.to_gray8(mono16, 'mono16')
    assert gray.dtype == np.uint8
    np.testing.assert_array_equal(gray, (mono16 // 256).astype(np.uint8))
    np.testing.assert_array_equal(convert.to_gray8(mono16 >> 4, 'mono16', mono16_shift=4), mono16 >> 8)
    mono8 = sample('mono8')
    assert convert.to_gray8(mono8, 'mono8') is mono8
    with pytest.raises(ConversionError, match=r"to_gray8: encoding '32FC1' cannot be matched"):
        convert.to_gray8(sample('32FC1'), '32FC1')


def test_to_rgb8():
    rgb = sample('rgb8')
    np.testing.assert_array_equal(convert.to_rgb8(np.ascontiguousarray(rgb[..., ::-1]), 'bgr8'), rgb)
    np.testing.assert_array_equal(convert.to_rgb8(np.dstack([rgb, rgb[..., :1]]), 'rgba8'), rgb)
    mono = sample('mono8')
    np.testing.assert_array_equal(convert.to_rgb8(mono, 'mono8'), np.dstack([mono] * 3))


# ------------------------------------------------------------------------------------ camera_info
def distorted_pair() -> StereoCameraModel:
    pair = StereoCameraModel.from_rectified(W, H, 50.0, 16.5, 8.5, 0.25)
    R = cv2.Rodrigues(np.array([0.01, 0.02, -0.003]))[0]
    left = dataclasses.replace(
        pair.left,
        K=np.array([[51.0, 0, 16.0], [0, 52.0, 8.0], [0, 0, 1]]),
        D=np.array([-0.2, 0.05, 1e-3, 0, 0]),
        R=R,
    )
    right = dataclasses.replace(
        pair.right,
        D=np.array([-0.1, 0.01, 0, 0, 0, 0.001, 0, 0]),
        distortion_model='rational_polynomial',
        R=R.T,
    )
    return StereoCameraModel(left, right)


@pytest.mark.parametrize(
    'make', [lambda: StereoCameraModel.from_rectified(W, H, 50.0, 16.5, 8.5, 0.25), distorted_pair]
)
def test_camera_info_round_trip(make):
    model = make()
    left, right = convert.model_to_camera_infos(model, 1_000_000_123)
    for info, cam in ((left, model.left), (right, model.right)):
        assert isinstance(info, CameraInfo)
        assert convert.stamp_to_ns(info.header.stamp) == 1_000_000_123
        assert info.header.frame_id == cam.frame_id
        assert (info.width, info.height, info.distortion_model) == (
            cam.width,
            cam.height,
            cam.distortion_model,
        )
        np.testing.assert_array_equal(np.asarray(info.k), cam.K.ravel())
        np.testing.assert_array_equal(np.asarray(info.p), cam.P.ravel())
        np.testing.assert_array_equal(np.asarray(info.r), cam.R.ravel())
        np.testing.assert_array_equal(np.asarray(info.d), cam.D)
    back = convert.camera_infos_to_model(left, right)
    assert back == model
    assert back.baseline_m == pytest.approx(0.25)
    assert back.is_rectified == model.is_rectified


def _infos():
    return convert.model_to_camera_infos(StereoCameraModel.from_rectified(W, H, 50.0, 16.5, 8.5, 0.25), 0)


def _set(info: CameraInfo, field: str, index: int | None, value) -> CameraInfo:
    if index is None:
        setattr(info, field, value)
    else:
        values = list(getattr(info, field))
        values[index] = value
        setattr(info, field, values)
    return info


@pytest.mark.parametrize(
    ('side', 'field', 'index', 'value', 'match'),
    [
        ('left', 'k', 0, float('nan'), r'/s/left/camera_info: field k\[0\] = nan is not finite'),
        ('right', 'p', 3, float('inf'), r'/s/right/camera_info: field p\[3\] = inf is not finite'),
        ('left', 'd', 2, float('nan'), r'/s/left/camera_info: field d\[2\] = nan is not finite'),
        ('right', 'r', 8, float('nan'), r'/s/right/camera_info: field r\[8\] = nan is not finite'),
        ('left', 'k', 0, 0.0, r'/s/left/camera_info: field k\[0\] \(fx\) = 0.0 must be > 0'),
        ('right', 'k', 4, -50.0, r'/s/right/camera_info: field k\[4\] \(fy\) = -50.0 must be > 0'),
        ('left', 'p', 0, 0.0, r'/s/left/camera_info: field p\[0\] \(fx\) = 0.0 must be > 0'),
        ('right', 'p', 5, -1.0, r'/s/right/camera_info: field p\[5\] \(fy\) = -1.0 must be > 0'),
        ('left', 'width', None, 0, r'/s/left/camera_info: field width = 0 must be > 0'),
        ('right', 'height', None, 0, r'/s/right/camera_info: field height = 0 must be > 0'),
        (
            'right',
            'd',
            None,
            [0.1, 0.0, 0.0],
            r"/s/right/camera_info: .*D has 3 values, distortion_model 'plumb_bob'",
        ),
        ('left', 'distortion_model', None, 'weird', r"/s/left/camera_info: .*distortion_model = 'weird'"),
    ],
)
def test_camera_info_errors(side, field, index, value, match):
    left, right = _infos()
    if field == 'distortion_model':
        left.d = [0.1, 0.0, 0.0, 0.0, 0.0]
    _set(left if side == 'left' else right, field, index, value)
    with pytest.raises(CalibrationError, match=match):
        convert.camera_infos_to_model(left, right, topic=('/s/left/camera_info', '/s/right/camera_info'))


def test_camera_info_error_with_label():
    left, right = _infos()
    right.k = [0.0] * 9
    with pytest.raises(CalibrationError, match=r'^/stereo: right camera_info: field k\[0\] \(fx\) = 0.0'):
        convert.camera_infos_to_model(left, right, topic='/stereo')
    with pytest.raises(CalibrationError, match=r'^right camera_info: field k\[0\]'):
        convert.camera_infos_to_model(left, right)


@pytest.mark.parametrize(
    ('px03', 'match'),
    [(0.0, r'/stereo: zero baseline: right P\[0,3\] = 0.0'), (12.5, r'/stereo: negative baseline -0.25 m')],
)
def test_camera_info_strict_baseline(px03, match):
    left, right = _infos()
    _set(right, 'p', 3, px03)
    model = convert.camera_infos_to_model(left, right, topic='/stereo')  # lenient: the node checks
    assert len(model.calibration_problems()) == 1
    with pytest.raises(CalibrationError, match=match):
        convert.camera_infos_to_model(left, right, topic='/stereo', strict=True)


def test_camera_info_baseline_from_right_p():
    left, right = _infos()
    _set(right, 'p', 3, -50.0 * 0.6)
    assert convert.camera_infos_to_model(left, right).baseline_m == pytest.approx(0.6)


# ------------------------------------------------------------------------------------ PointCloud2
def cloud_sample(organized: bool) -> tuple[np.ndarray, np.ndarray]:
    shape = (H, W) if organized else (H * W,)
    xyz = RNG.normal(0, 3, (*shape, 3)).astype(np.float32)
    xyz.reshape(-1, 3)[[0, 7, 100]] = np.nan
    rgb = RNG.integers(0, 255, (*shape, 3), endpoint=True).astype(np.uint8)
    return xyz, rgb


@pytest.mark.parametrize('organized', [True, False])
@pytest.mark.parametrize('with_rgb', [True, False])
@pytest.mark.parametrize('pad', [True, False])
def test_cloud_round_trip(organized, with_rgb, pad):
    xyz, rgb = cloud_sample(organized)
    msg = convert.points_to_cloud(xyz, 77, 'stereo_left_optical', rgb=rgb if with_rgb else None, pad=pad)
    assert isinstance(msg, PointCloud2)
    assert (msg.height, msg.width) == ((H, W) if organized else (1, H * W))
    assert msg.header.frame_id == 'stereo_left_optical' and convert.stamp_to_ns(msg.header.stamp) == 77
    assert not msg.is_bigendian and not msg.is_dense
    assert msg.row_step == msg.point_step * msg.width and len(msg.data) == msg.row_step * msg.height
    back_xyz, back_rgb = convert.cloud_to_points(msg)
    assert back_xyz.shape == xyz.shape and back_xyz.dtype == np.float32
    np.testing.assert_array_equal(back_xyz, xyz)  # NaN at the same places
    if with_rgb:
        np.testing.assert_array_equal(back_rgb, rgb)
    else:
        assert back_rgb is None


@pytest.mark.parametrize(
    ('with_rgb', 'pad', 'offsets', 'point_step'),
    [
        # stereo_image_proc point_cloud_node, avoid_point_cloud_padding false (default): "xyz", "rgb"
        (True, True, [('x', 0), ('y', 4), ('z', 8), ('rgb', 16)], 32),
        (False, True, [('x', 0), ('y', 4), ('z', 8)], 16),
        # avoid_point_cloud_padding true: packed fields
        (True, False, [('x', 0), ('y', 4), ('z', 8), ('rgb', 12)], 16),
        (False, False, [('x', 0), ('y', 4), ('z', 8)], 12),
    ],
)
def test_cloud_field_layout(with_rgb, pad, offsets, point_step):
    xyz, rgb = cloud_sample(True)
    msg = convert.points_to_cloud(xyz, 0, '', rgb=rgb if with_rgb else None, pad=pad)
    assert [(f.name, f.offset) for f in msg.fields] == offsets
    assert all(f.datatype == PointField.FLOAT32 and f.count == 1 for f in msg.fields)
    assert msg.point_step == point_step
    raw = np.frombuffer(msg.data, np.uint8).reshape(H * W, point_step)
    used = np.zeros(point_step, bool)
    for _, off in offsets:
        used[off : off + 4] = True
    assert not raw[:, ~used].any(), 'padding bytes must be zero'
    if with_rgb:
        off = offsets[3][1]
        packed = raw[:, off : off + 4].copy().view('<u4').ravel()
        r, g, b = rgb.reshape(-1, 3).astype(np.uint32).T
        np.testing.assert_array_equal(packed, (r << 16) | (g << 8) | b)
        # float32 bit pattern as PCL / RViz read it
        as_float = raw[:, off : off + 4].copy().view('<f4').ravel()
        np.testing.assert_array_equal(as_float.view('<u4'), packed)


@pytest.mark.parametrize('with_rgb', [True, False])
def test_empty_cloud(with_rgb):
    xyz = np.zeros((0, 3), np.float32)
    msg = convert.points_to_cloud(xyz, 0, '', rgb=np.zeros((0, 3), np.uint8) if with_rgb else None)
    assert (msg.height, msg.width, len(msg.data)) == (1, 0, 0)
    back_xyz, back_rgb = convert.cloud_to_points(msg)
    assert back_xyz.shape == (0, 3)
    assert (back_rgb.shape == (0, 3)) if with_rgb else back_rgb is None


def test_cloud_dense_flag_and_broadcast_colour():
    xyz = np.ones((4, 5, 3), np.float32)
    white = np.broadcast_to(np.array([255, 255, 255], np.uint8), xyz.shape)
    msg = convert.points_to_cloud(xyz, 0, '', rgb=white)
    assert msg.is_dense
    np.testing.assert_array_equal(convert.cloud_to_points(msg)[1], white)


def hand_cloud(xyz: np.ndarray, rgb: np.ndarray, big: bool, row_pad: int) -> PointCloud2:
    """A cloud written by hand with another layout: rgb first as UINT32, xyz after it, padded rows."""
    n = xyz.shape[0] * xyz.shape[1]
    order = '>' if big else '<'
    dtype = np.dtype(
        {
            'names': ['rgb', 'x', 'y', 'z'],
            'formats': [order + 'u4'] + [order + 'f4'] * 3,
            'offsets': [0, 8, 12, 16],
            'itemsize': 24,
        }
    )
    pts = np.zeros(n, dtype)
    r, g, b = rgb.reshape(-1, 3).astype(np.uint32).T
    pts['rgb'] = (r << 16) | (g << 8) | b
    for i, name in enumerate('xyz'):
        pts[name] = xyz.reshape(-1, 3)[:, i]
    rows = pts.view(np.uint8).reshape(xyz.shape[0], -1)
    data = np.zeros((xyz.shape[0], rows.shape[1] + row_pad), np.uint8)
    data[:, : rows.shape[1]] = rows
    fields = [PointField(name='rgb', offset=0, datatype=PointField.UINT32, count=1)] + [
        PointField(name=c, offset=o, datatype=PointField.FLOAT32, count=1)
        for c, o in (('x', 8), ('y', 12), ('z', 16))
    ]
    return PointCloud2(
        height=xyz.shape[0],
        width=xyz.shape[1],
        fields=fields,
        is_bigendian=big,
        point_step=24,
        row_step=data.shape[1],
        data=data.tobytes(),
        is_dense=False,
    )


@pytest.mark.parametrize('big', [False, True])
def test_cloud_foreign_layout_big_endian_and_row_padding(big):
    xyz, rgb = cloud_sample(True)
    msg = hand_cloud(xyz, rgb, big=big, row_pad=8)
    back_xyz, back_rgb = convert.cloud_to_points(msg)
    np.testing.assert_array_equal(back_xyz, xyz)
    np.testing.assert_array_equal(back_rgb, rgb)
    assert back_xyz.dtype.isnative


def test_cloud_read_is_zero_copy():
    xyz, rgb = cloud_sample(True)
    msg = convert.points_to_cloud(xyz, 0, '', rgb=rgb)
    back_xyz, back_rgb = convert.cloud_to_points(msg)
    raw = np.frombuffer(msg.data, np.uint8)
    assert np.shares_memory(back_xyz, raw) and np.shares_memory(back_rgb, raw)
    assert not back_xyz.flags.writeable


def test_cloud_errors():
    xyz, rgb = cloud_sample(True)
    msg = convert.points_to_cloud(xyz, 0, '', rgb=rgb)
    no_z = PointCloud2(
        height=msg.height,
        width=msg.width,
        fields=msg.fields[:2] + msg.fields[3:],
        point_step=msg.point_step,
        row_step=msg.row_step,
        data=bytes(msg.data),
    )
    with pytest.raises(
        ConversionError, match=r"/points2: field fields has no 'z' \(names: \['x', 'y', 'rgb'\]\)"
    ):
        convert.cloud_to_points(no_z, topic='/points2')
    short = PointCloud2(
        height=msg.height,
        width=msg.width,
        fields=msg.fields,
        point_step=msg.point_step,
        row_step=msg.row_step,
        data=bytes(msg.data)[:-32],
    )
    with pytest.raises(
        ConversionError, match=r'/points2: field data has 17920 bytes, height \* row_step = 17 \* 1056'
    ):
        convert.cloud_to_points(short, topic='/points2')
    f64 = [
        PointField(name=f.name, offset=f.offset, datatype=PointField.FLOAT64, count=1) for f in msg.fields[:3]
    ]
    wrong = PointCloud2(
        height=msg.height,
        width=msg.width,
        fields=f64,
        point_step=msg.point_step,
        row_step=msg.row_step,
        data=bytes(msg.data),
    )
    with pytest.raises(ConversionError, match=r"/points2: field 'x': datatype 8 offset 0"):
        convert.cloud_to_points(wrong, topic='/points2')
    with pytest.raises(ConversionError, match=r'xyz shape \(17, 33\) must be'):
        convert.points_to_cloud(xyz[..., 0], 0, '')
    with pytest.raises(ConversionError, match=r'rgb float64 \(17, 33, 3\) must be uint8'):
        convert.points_to_cloud(xyz, 0, '', rgb=rgb.astype(float))


# --------------------------------------------------------------------------------- DisparityImage
@pytest.mark.parametrize('min_disparity', [0.0, -16.0, 8.0])
def test_disparity_round_trip(min_disparity):
    max_disparity = min_disparity + 63.0
    d = RNG.uniform(min_disparity, max_disparity, (H, W)).astype(np.float32)
    d[2, 3] = np.nan
    d[4, 5] = np.inf
    msg = convert.disparity_to_msg(
        d,
        5_000_000_001,
        'stereo_left_optical',
        f=50.0,
        T=0.25,
        min_disparity=min_disparity,
        max_disparity=max_disparity,
        valid_window=(3, 2, 20, 10),
    )
    assert msg.image.encoding == '32FC1' and (msg.image.height, msg.image.width) == (H, W)
    assert msg.header == msg.image.header
    assert (msg.f, msg.t, msg.min_disparity, msg.max_disparity, msg.delta_d) == (
        50.0,
        0.25,
        min_disparity,
        max_disparity,
        1 / 16,
    )
    raw = convert.image_to_array(msg.image)
    assert raw[2, 3] == min_disparity - 1 and raw[4, 5] == min_disparity - 1  # stereo_image_proc's marker
    back, meta = convert.msg_to_disparity(msg)
    np.testing.assert_array_equal(back, np.where(np.isfinite(d), d, np.nan))
    assert back.dtype == np.float32 and back.flags.writeable
    assert meta == convert.DisparityMeta(
        5_000_000_001, 'stereo_left_optical', 50.0, 0.25, min_disparity, max_disparity, 1 / 16, (3, 2, 20, 10)
    )


def test_disparity_defaults_and_foreign_invalid_values():
    d = np.full((H, W), 10.0, np.float32)
    msg = convert.disparity_to_msg(d, 0, '', f=50.0, T=0.1, min_disparity=0.0, max_disparity=63.0)
    assert (
        msg.valid_window.x_offset,
        msg.valid_window.y_offset,
        msg.valid_window.width,
        msg.valid_window.height,
    ) == (0, 0, W, H)
    # a producer writing other values below min_disparity, or NaN: all read back as NaN
    raw = d.copy()
    raw[0, :3] = [-5.0, -0.5, np.nan]
    msg.image = convert.array_to_image(raw, '32FC1', 0, '')
    back, _ = convert.msg_to_disparity(msg)
    assert np.isnan(back[0, :3]).all() and (back[0, 3:] == 10.0).all()


def test_disparity_errors():
    with pytest.raises(ConversionError, match=r'disparity_px must be float32 \(H,W\): float64'):
        convert.disparity_to_msg(np.zeros((3, 3)), 0, '', 1.0, 0.1, 0.0, 63.0)
    with pytest.raises(ConversionError, match=r'T = nan is not finite'):
        convert.disparity_to_msg(np.zeros((3, 3), np.float32), 0, '', 1.0, float('nan'), 0.0, 63.0)
    msg = convert.disparity_to_msg(np.zeros((3, 3), np.float32), 0, '', 1.0, 0.1, 0.0, 63.0)
    msg.image = convert.array_to_image(np.zeros((3, 3), np.uint8), 'mono8', 0, '')
    with pytest.raises(ConversionError, match=r"/disparity: field image.encoding = 'mono8' must be 32FC1"):
        convert.msg_to_disparity(msg, topic='/disparity')


# ---------------------------------------------------------------------------------------- Odometry
@pytest.mark.parametrize(
    'rotvec',
    [
        [0, 0, 0],
        [0.1, -0.5, 0.3],
        [np.pi, 0, 0],
        [0, np.pi, 0],
        [0, 0, np.pi],
        [2.0, 1.0, -0.5],
        [0, 3.1, 0.1],
    ],
)
def test_odometry_round_trip(rotvec):
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array(rotvec, float))[0]
    T[:3, 3] = [1.5, -2.0, 0.25]
    msg = convert.pose_to_odometry(T, 123_456_789_000, child_frame_id='base')
    assert (msg.header.frame_id, msg.child_frame_id) == ('odom', 'base')
    q = msg.pose.pose.orientation
    assert np.linalg.norm([q.x, q.y, q.z, q.w]) == pytest.approx(1.0) and q.w >= 0
    stamp_ns, back = convert.odometry_to_pose(msg)
    assert stamp_ns == 123_456_789_000
    np.testing.assert_allclose(back, T, atol=1e-12)


def test_odometry_covariance_and_errors():
    cov = np.diag(np.arange(1, 7, dtype=float))
    msg = convert.pose_to_odometry(np.eye(4), 0, pose_covariance=cov)
    np.testing.assert_array_equal(np.asarray(msg.pose.covariance).reshape(6, 6), cov)
    scaled = np.diag([2.0, 1.0, 1.0, 1.0])
    with pytest.raises(ConversionError, match=r'not a rigid transform \(\|R R\^T - I\| = 3'):
        convert.pose_to_odometry(scaled, 0)
    with pytest.raises(ConversionError, match=r'finite 4x4 matrix: shape \(3, 4\)'):
        convert.pose_to_odometry(np.eye(4)[:3], 0)
    msg.pose.pose.orientation.w = 0.0
    with pytest.raises(ConversionError, match=r'/odom: field pose.pose.orientation = \[0.0, 0.0, 0.0, 0.0\]'):
        convert.odometry_to_pose(msg, topic='/odom')


# ------------------------------------------------------------------------------------- benchmark
def test_bench_convert_prints_one_ratio_line_per_case(capsys):
    import argparse
    import re

    from mvg_ros.bench import convert as bench

    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    assert bench.run(parser.parse_args(['--repeat', '3'])) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 5  # 4 cases + summary; no timing asserted (shared, noisy machine)
    assert lines[0].startswith('image mono8 640x480') and lines[2].startswith('cloud xyzrgb 307200 points')
    for line in lines:
        assert re.search(r' ratio=\d+\.\d+$', line), line
