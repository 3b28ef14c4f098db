"""rclpy messages <-> numpy arrays (what cv_bridge and sensor_msgs_py would give), bulk copies only.

Reads are zero-copy: arrays returned by :func:`image_to_array` and :func:`cloud_to_points` are
read-only views into ``msg.data`` (copy them before writing). Writes fill the message's own
``array.array('B')`` with one ``frombytes`` bulk copy (assigning a memoryview, a list or a numpy
array to a message array goes element by element, ~100x slower; GUIDE §3).

Stamps are integer nanoseconds. Camera frames are optical (z forward, x right, y down), metres.
Errors raise :class:`mvg_ros.errors.ConversionError` (or CalibrationError for camera_info) naming
the topic, the field and the value.
"""

from __future__ import annotations

import math
import sys
from typing import Any, NamedTuple

import cv2
import numpy as np
import numpy.typing as npt
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Pose
from nav_msgs.msg import Odometry
from sensor_msgs.msg import CameraInfo, Image, PointCloud2, PointField, RegionOfInterest
from std_msgs.msg import Header
from stereo_msgs.msg import DisparityImage

from mvg_ros.core.camera import CameraModel, StereoCameraModel
from mvg_ros.core.metrics import T_from_quat, quat_from_R
from mvg_ros.core.stereo import fixed_to_px
from mvg_ros.errors import CalibrationError, ConversionError

__all__ = [
    'ENCODINGS',
    'DisparityMeta',
    'stamp_to_ns',
    'ns_to_stamp',
    'make_header',
    'image_to_array',
    'array_to_image',
    'to_gray8',
    'to_rgb8',
    'camera_infos_to_model',
    'model_to_camera_infos',
    'camera_info_from_yaml',
    'cloud_fields',
    'points_to_cloud',
    'cloud_to_points',
    'disparity_to_msg',
    'fixed_disparity_to_msg',
    'msg_to_disparity',
    'pose_to_odometry',
    'odometry_to_pose',
    'pose_to_matrix',
    'trajectory_poses',
    'POSE_TYPES',
]

#: encoding -> (numpy dtype of one channel, channels)
ENCODINGS: dict[str, tuple[np.dtype[Any], int]] = {
    'mono8': (np.dtype(np.uint8), 1),
    '8UC1': (np.dtype(np.uint8), 1),
    'mono16': (np.dtype(np.uint16), 1),
    '16UC1': (np.dtype(np.uint16), 1),
    'bgr8': (np.dtype(np.uint8), 3),
    'rgb8': (np.dtype(np.uint8), 3),
    'bgra8': (np.dtype(np.uint8), 4),
    'rgba8': (np.dtype(np.uint8), 4),
    '32FC1': (np.dtype(np.float32), 1),
}

_HOST_BIG = sys.byteorder == 'big'
_NS = 1_000_000_000


def _where(topic: str) -> str:
    return f'{topic}: ' if topic else ''


# ------------------------------------------------------------------------------------------ stamps
def stamp_to_ns(stamp: Time) -> int:
    """builtin_interfaces/Time -> integer nanoseconds."""
    return int(stamp.sec) * _NS + int(stamp.nanosec)


def ns_to_stamp(stamp_ns: int) -> Time:
    """Integer nanoseconds -> builtin_interfaces/Time (sec may be negative, nanosec in [0, 1e9))."""
    sec, nanosec = divmod(int(stamp_ns), _NS)
    if not -(2**31) <= sec < 2**31:
        raise ConversionError(f'stamp_ns = {stamp_ns} does not fit builtin_interfaces/Time (int32 seconds)')
    return Time(sec=sec, nanosec=nanosec)


def make_header(stamp_ns: int, frame_id: str) -> Header:
    """std_msgs/Header with the stamp in integer nanoseconds."""
    return Header(stamp=ns_to_stamp(stamp_ns), frame_id=frame_id)


# ------------------------------------------------------------------------------------------ images
def _encoding(encoding: str, topic: str) -> tuple[np.dtype[Any], int]:
    try:
        return ENCODINGS[encoding]
    except KeyError:
        raise ConversionError(
            f'{_where(topic)}field encoding = {encoding!r} is not supported '
            f'(accepted: {", ".join(ENCODINGS)})'
        ) from None


def image_to_array(msg: Image, topic: str = '') -> np.ndarray:
    """sensor_msgs/Image -> (H,W) or (H,W,C) array in native byte order; a read-only view when possible.

    Honours ``step`` (row padding) and ``is_bigendian`` (byte-swapped copy when it differs from the
    host). Raises ConversionError naming `topic`, the field and the value for an unsupported
    encoding, an empty image, ``step`` < width * bytes per pixel or len(data) != height * step.
    """
    dtype, channels = _encoding(msg.encoding, topic)
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    if height == 0 or width == 0:
        raise ConversionError(f'{_where(topic)}empty image: height = {height}, width = {width}')
    row_bytes = width * channels * dtype.itemsize
    if step < row_bytes:
        raise ConversionError(
            f'{_where(topic)}field step = {step} < width * bytes per pixel = {width} * '
            f'{channels * dtype.itemsize} = {row_bytes} ({msg.encoding})'
        )
    if len(msg.data) != height * step:
        raise ConversionError(
            f'{_where(topic)}field data has {len(msg.data)} bytes, height * step = {height} * {step} = '
            f'{height * step}'
        )
    big = bool(msg.is_bigendian) and dtype.itemsize > 1
    view_dtype = dtype.newbyteorder('>' if big else '<') if dtype.itemsize > 1 else dtype
    shape: tuple[int, ...] = (height, width) if channels == 1 else (height, width, channels)
    strides: tuple[int, ...] = (step, dtype.itemsize) if channels == 1 else (step, channels * dtype.itemsize,
                                                                              dtype.itemsize)
    arr = np.ndarray(shape, dtype=view_dtype, buffer=msg.data, strides=strides)
    if big != _HOST_BIG and dtype.itemsize > 1:
        arr = arr.astype(dtype.newbyteorder('='))
    arr.setflags(write=False)
    return arr


def _fill(data: Any, arr: np.ndarray) -> None:
    """Append the bytes of a C-contiguous array to a message's array.array('B') in one copy."""
    data.frombytes(np.ascontiguousarray(arr).data.cast('B'))


def array_to_image(arr: npt.ArrayLike, encoding: str, stamp_ns: int, frame_id: str) -> Image:
    """Array -> sensor_msgs/Image (host byte order, step = width * bytes per pixel, one bulk copy).

    `arr` is (H,W) for 1-channel encodings and (H,W,C) (or (H,W) for C == 1) otherwise; its dtype
    must be the encoding's (uint8, uint16 or float32; any byte order).
    """
    dtype, channels = _encoding(encoding, '')
    a = np.asarray(arr)
    if a.ndim == 3 and channels == 1 and a.shape[2] == 1:
        a = a[..., 0]
    want = 2 if channels == 1 else 3
    if a.ndim != want or (channels > 1 and a.shape[2] != channels):
        raise ConversionError(
            f'array shape {a.shape} does not fit encoding {encoding!r} ({channels} channel(s): '
            f'{"(H,W)" if channels == 1 else f"(H,W,{channels})"})'
        )
    if a.dtype.newbyteorder('=') != dtype:
        raise ConversionError(f'array dtype {a.dtype} does not fit encoding {encoding!r} (needs {dtype})')
    if a.shape[0] == 0 or a.shape[1] == 0:
        raise ConversionError(f'empty image: array shape {a.shape}')
    if not a.dtype.isnative:
        a = a.astype(dtype)
    height, width = a.shape[:2]
    msg = Image(
        header=make_header(stamp_ns, frame_id),
        height=height,
        width=width,
        encoding=encoding,
        is_bigendian=_HOST_BIG,
        step=width * channels * dtype.itemsize,
    )
    _fill(msg.data, a)
    return msg


def to_gray8(arr: np.ndarray, encoding: str, mono16_shift: int = 8) -> np.ndarray:
    """Grey uint8 (H,W) for matching: mono8 as is, mono16 >> `mono16_shift`, colour through cv2.cvtColor.

    The mono16 default /256 is cv_bridge's. Raises ConversionError for encodings without grey (32FC1).
    """
    if encoding in ('mono8', '8UC1'):
        return arr
    if encoding in ('mono16', '16UC1'):
        return (arr >> mono16_shift).clip(0, 255).astype(np.uint8)
    codes = {
        'bgr8': cv2.COLOR_BGR2GRAY,
        'rgb8': cv2.COLOR_RGB2GRAY,
        'bgra8': cv2.COLOR_BGRA2GRAY,
        'rgba8': cv2.COLOR_RGBA2GRAY,
    }
    if encoding not in codes:
        raise ConversionError(f'to_gray8: encoding {encoding!r} cannot be matched (accepted: mono8, mono16, '
                              f'{", ".join(codes)})')
    return np.asarray(cv2.cvtColor(arr, codes[encoding]))


def to_rgb8(arr: np.ndarray, encoding: str, mono16_shift: int = 8) -> np.ndarray:
    """uint8 (H,W,3) RGB for colouring clouds: grey replicated, BGR(A) reordered, alpha dropped."""
    if encoding in ('rgb8', 'rgba8'):
        return arr[..., :3]
    if encoding in ('bgr8', 'bgra8'):
        return arr[..., 2::-1]
    grey = to_gray8(arr, encoding, mono16_shift)
    return np.repeat(grey[..., None], 3, axis=2)


# ------------------------------------------------------------------------------------ camera_info
def _info_labels(topic: str | tuple[str, str]) -> tuple[str, str]:
    if isinstance(topic, tuple):
        return topic[0] or 'left camera_info', topic[1] or 'right camera_info'
    prefix = f'{topic}: ' if topic else ''
    return f'{prefix}left camera_info', f'{prefix}right camera_info'


def _info_to_camera(info: CameraInfo, label: str) -> CameraModel:
    for name, size in (('k', 9), ('r', 9), ('p', 12)):
        n = len(getattr(info, name))
        if n != size:
            raise CalibrationError(f'{label}: field {name} has {n} values, expected {size}')
    for name in ('k', 'd', 'r', 'p'):
        values = np.asarray(getattr(info, name), dtype=np.float64)
        bad = np.flatnonzero(~np.isfinite(values))
        if bad.size:
            raise CalibrationError(f'{label}: field {name}[{bad[0]}] = {values[bad[0]]} is not finite')
    for name, idx in (('k', 0), ('k', 4), ('p', 0), ('p', 5)):
        value = float(getattr(info, name)[idx])
        if value <= 0:
            what = 'fx' if idx == 0 else 'fy'
            raise CalibrationError(f'{label}: field {name}[{idx}] ({what}) = {value} must be > 0')
    for name in ('width', 'height'):
        value = int(getattr(info, name))
        if value <= 0:
            raise CalibrationError(f'{label}: field {name} = {value} must be > 0')
    try:
        return CameraModel(
            width=int(info.width),
            height=int(info.height),
            K=np.asarray(info.k, dtype=np.float64),
            D=np.asarray(info.d, dtype=np.float64),
            R=np.asarray(info.r, dtype=np.float64),
            P=np.asarray(info.p, dtype=np.float64),
            distortion_model=info.distortion_model,
            frame_id=info.header.frame_id,
        )
    except CalibrationError as exc:
        raise CalibrationError(f'{label}: {exc}') from exc


def camera_infos_to_model(
    left_info: CameraInfo, right_info: CameraInfo, topic: str | tuple[str, str] = '', strict: bool = False
) -> StereoCameraModel:
    """Left and right sensor_msgs/CameraInfo -> StereoCameraModel (K, D, R, P of both cameras).

    `topic` names the inputs in errors: a label prefixed to 'left/right camera_info', or a
    (left_topic, right_topic) pair. Raises CalibrationError naming topic, field and value for NaN /
    inf, fx or fy <= 0 (k[0], k[4], p[0], p[5]), width / height 0, wrong array sizes. The pair checks
    (baseline from the right P, Tx = -P[0,3] / fx, ...) are in ``calibration_problems()``; with
    ``strict=True`` they raise CalibrationError too.
    """
    left_label, right_label = _info_labels(topic)
    left = _info_to_camera(left_info, left_label)
    model = StereoCameraModel(left, _info_to_camera(right_info, right_label))
    if strict:
        problems = model.calibration_problems()
        if problems:
            where = topic if isinstance(topic, str) else ', '.join(topic)
            raise CalibrationError(f'{_where(where)}{"; ".join(problems)}')
    return model


def model_to_camera_infos(model: StereoCameraModel, stamp_ns: int) -> tuple[CameraInfo, CameraInfo]:
    """StereoCameraModel -> (left, right) sensor_msgs/CameraInfo, headers with each camera's frame_id."""

    def info(cam: CameraModel) -> CameraInfo:
        return CameraInfo(
            header=make_header(stamp_ns, cam.frame_id),
            height=cam.height,
            width=cam.width,
            distortion_model=cam.distortion_model,
            d=cam.D.tolist(),
            k=cam.K.reshape(-1),
            r=cam.R.reshape(-1),
            p=cam.P.reshape(-1),
        )

    return info(model.left), info(model.right)


def camera_info_from_yaml(doc: Any, source: str) -> CameraInfo:
    """A CameraInfo (header empty) from a camera_calibration_parsers YAML document.

    The fields ROS drivers load: ``image_width``, ``image_height``, ``distortion_model``,
    ``camera_matrix`` (3x3), ``distortion_coefficients`` (1xN), ``rectification_matrix`` (3x3),
    ``projection_matrix`` (3x4), each matrix as ``{rows, cols, data}``. CalibrationError naming
    ``source`` and the field when one is missing, of the wrong size or not finite.
    """
    if not isinstance(doc, dict):
        raise CalibrationError(f'{source}: not a camera calibration YAML (expected a mapping)')

    def field(name: str) -> Any:
        if name not in doc:
            raise CalibrationError(f'{source}: field {name} is missing')
        return doc[name]

    def matrix(name: str, rows: int | None, cols: int | None) -> list[float]:
        m = field(name)
        try:
            data = [float(v) for v in m['data']]
            shape = (int(m['rows']), int(m['cols']))
        except (TypeError, KeyError, ValueError) as exc:
            raise CalibrationError(f'{source}: field {name}: expected rows, cols and data ({exc})') from exc
        want = (rows if rows is not None else shape[0], cols if cols is not None else shape[1])
        if shape != want or len(data) != shape[0] * shape[1]:
            raise CalibrationError(
                f'{source}: field {name} is {shape[0]}x{shape[1]} with {len(data)} values, expected '
                f'{want[0]}x{want[1]}'
            )
        if not all(math.isfinite(v) for v in data):
            raise CalibrationError(f'{source}: field {name} holds a value that is not finite')
        return data

    try:
        width, height = int(field('image_width')), int(field('image_height'))
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f'{source}: image_width / image_height: {exc}') from exc
    return CameraInfo(
        width=width,
        height=height,
        distortion_model=str(field('distortion_model')),
        k=matrix('camera_matrix', 3, 3),
        d=matrix('distortion_coefficients', 1, None),
        r=matrix('rectification_matrix', 3, 3),
        p=matrix('projection_matrix', 3, 4),
    )


# ------------------------------------------------------------------------------------ PointCloud2
def cloud_fields(rgb: bool, pad: bool) -> tuple[list[PointField], int]:
    """(fields, point_step) of stereo_image_proc's point_cloud_node layouts.

    pad=True (avoid_point_cloud_padding false, its default): x,y,z at 0,4,8 then rgb at 16,
    point_step 32 (16 without rgb). pad=False: x,y,z,rgb at 0,4,8,12, point_step 16 (12 without).
    """
    f32 = PointField.FLOAT32
    fields = [PointField(name=n, offset=o, datatype=f32, count=1) for n, o in (('x', 0), ('y', 4), ('z', 8))]
    if rgb:
        fields.append(PointField(name='rgb', offset=16 if pad else 12, datatype=f32, count=1))
        return fields, 32 if pad else 16
    return fields, 16 if pad else 12


def points_to_cloud(
    xyz: npt.ArrayLike | tuple[np.ndarray, np.ndarray, np.ndarray],
    stamp_ns: int,
    frame_id: str,
    rgb: npt.ArrayLike | None = None,
    pad: bool = True,
    out: PointCloud2 | None = None,
) -> PointCloud2:
    """Points -> sensor_msgs/PointCloud2 (host byte order, written in place into msg.data).

    `xyz` float32 metres, (H,W,3) gives an organized HxW cloud, (N,3) an unorganized 1xN one; NaN
    marks invalid points. It may also be a tuple of three (H,W) or (N,) planes x, y, z (what
    :func:`mvg_ros.core.stereo.disparity_to_xyz` returns: no interleaved copy is made). `rgb` uint8
    with the same leading shape and 3 channels (R,G,B) is packed into a float32 ``rgb`` field as
    PCL / RViz read it (0x00RRGGBB). `pad` selects the layout of :func:`cloud_fields`
    (stereo_image_proc: pad = not avoid_point_cloud_padding). Padding bytes are 0.

    `out`: a cloud made by this function before; when its size and layout match, it is refilled
    in place (header, is_dense and the points; its padding bytes are still 0) and returned, so a
    node that publishes a cloud per frame allocates and zero-fills its buffer once.
    """
    planes: tuple[np.ndarray, ...] | None = None
    if isinstance(xyz, tuple):
        planes = tuple(np.ascontiguousarray(p, dtype=np.float32) for p in xyz)
        lead = planes[0].shape if planes else ()
        if len(planes) != 3 or len(lead) not in (1, 2) or any(p.shape != lead for p in planes):
            shapes = [np.shape(p) for p in planes]
            raise ConversionError(f'points_to_cloud: xyz planes {shapes} must be three equal (H,W) or (N,)')
        height, width = (lead[0], lead[1]) if len(lead) == 2 else (1, lead[0])
        pts_shape = (*lead, 3)
    else:
        pts = np.asarray(xyz)
        if pts.ndim not in (2, 3) or pts.shape[-1] != 3:
            raise ConversionError(f'points_to_cloud: xyz shape {pts.shape} must be (H,W,3) or (N,3)')
        height, width = (pts.shape[0], pts.shape[1]) if pts.ndim == 3 else (1, pts.shape[0])
        pts_shape = pts.shape
    n = height * width
    colours = None
    if rgb is not None:
        colours = np.asarray(rgb)
        if colours.shape != pts_shape or colours.dtype != np.uint8:
            raise ConversionError(
                f'points_to_cloud: rgb {colours.dtype} {colours.shape} must be uint8 of the xyz shape '
                f'{pts_shape}'
            )
    if planes is not None:
        sources = [p.reshape(height, width) for p in planes]
        pairs = [0, 0, 1, 1, 2, 2]
        is_dense = all(bool(np.isfinite(p).all()) for p in sources)
    else:
        img = np.ascontiguousarray(pts, dtype=np.float32).reshape(height, width, 3)
        sources, pairs = [img], [0, 0, 1, 1, 2, 2]
        is_dense = bool(np.isfinite(img).all())
    fields, point_step = cloud_fields(colours is not None, pad)
    header = make_header(stamp_ns, frame_id)
    reuse = (
        out is not None
        and n > 0
        and (out.height, out.width, out.point_step) == (height, width, point_step)
        and out.is_bigendian == _HOST_BIG
        and len(out.data) == n * point_step
        and [(f.name, f.offset, f.datatype, f.count) for f in out.fields]
        == [(f.name, f.offset, f.datatype, f.count) for f in fields]
    )
    if reuse:
        assert out is not None
        msg = out
        msg.header = header
        msg.is_dense = is_dense
    else:
        msg = PointCloud2(
            header=header,
            height=height,
            width=width,
            fields=fields,
            is_bigendian=_HOST_BIG,
            point_step=point_step,
            row_step=point_step * width,
            is_dense=is_dense,
        )
    data = msg.data
    if n == 0:
        return msg  # an empty unorganized cloud
    if colours is None and not pad and planes is None:
        if reuse:
            np.frombuffer(data, np.float32)[:] = img.reshape(-1)
        else:
            data.frombytes(img.data.cast('B'))  # x, y, z packed: exactly the array's bytes
        return msg
    if not reuse:
        data.append(0)
        data *= n * point_step  # zero-filled in place (padding stays 0), no setter copy
    floats = np.frombuffer(data, np.float32).reshape(height, width, point_step // 4)
    cv2.mixChannels(sources, [floats], pairs)  # x, y, z into msg.data in place
    if colours is not None:
        # r, g, b -> the bytes of a host-order uint32 0x00RRGGBB (little-endian: b, g, r, 0 at the
        # field's offset), written straight into the message's bytes
        octets = np.frombuffer(data, np.uint8).reshape(height, width, point_step)
        at = fields[3].offset
        order = [0, at + 1, 1, at + 2, 2, at + 3] if _HOST_BIG else [0, at + 2, 1, at + 1, 2, at]
        cv2.mixChannels([np.ascontiguousarray(colours).reshape(height, width, 3)], [octets], order)
        del octets
    del floats  # release the buffer exports so the message's array stays resizable
    return msg


def cloud_to_points(msg: PointCloud2, topic: str = '') -> tuple[np.ndarray, np.ndarray | None]:
    """sensor_msgs/PointCloud2 -> (xyz float32 (H,W,3) or (N,3) for height 1, rgb uint8 same shape or None).

    xyz is a read-only view into msg.data when the cloud is little-endian float32 (a copy
    otherwise); rgb is unpacked from an ``rgb`` / ``rgba`` field (FLOAT32 or UINT32, 0x00RRGGBB).
    Honours point_step, row_step and is_bigendian; NaN points stay NaN.
    """
    height, width = int(msg.height), int(msg.width)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    if height == 0 or width == 0:  # no points (an empty unorganized cloud)
        has_rgb = any(f.name in ('rgb', 'rgba') for f in msg.fields)
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8) if has_rgb else None
    if row_step < width * point_step:
        raise ConversionError(
            f'{_where(topic)}field row_step = {row_step} < width * point_step = {width} * {point_step}'
        )
    if len(msg.data) != height * row_step:
        raise ConversionError(
            f'{_where(topic)}field data has {len(msg.data)} bytes, height * row_step = {height} * {row_step} '
            f'= {height * row_step}'
        )
    by_name = {f.name: f for f in msg.fields}
    order = '>' if msg.is_bigendian else '<'
    offsets = []
    for name in ('x', 'y', 'z'):
        f = by_name.get(name)
        if f is None:
            raise ConversionError(f'{_where(topic)}field fields has no {name!r} (names: {list(by_name)})')
        if f.datatype != PointField.FLOAT32 or f.offset + 4 > point_step:
            raise ConversionError(
                f'{_where(topic)}field {name!r}: datatype {f.datatype} offset {f.offset} (point_step '
                f'{point_step}) is not a FLOAT32 inside the point'
            )
        offsets.append(int(f.offset))
    shape = (height, width)

    def view(offset: int, fmt: str) -> np.ndarray:
        strides = (row_step, point_step)
        return np.ndarray(shape, dtype=np.dtype(fmt), buffer=msg.data, offset=offset, strides=strides)

    if offsets[1] == offsets[0] + 4 and offsets[2] == offsets[0] + 8:
        xyz = np.ndarray(
            (*shape, 3), dtype=np.dtype(order + 'f4'), buffer=msg.data, offset=offsets[0],
            strides=(row_step, point_step, 4),
        )
    else:
        xyz = np.stack([view(o, order + 'f4') for o in offsets], axis=-1)
    if (order == '>') != _HOST_BIG:
        xyz = xyz.astype(np.float32)
    rgb = None
    colour = by_name.get('rgb') or by_name.get('rgba')
    if colour is not None:
        if colour.datatype not in (PointField.FLOAT32, PointField.UINT32) or colour.offset + 4 > point_step:
            raise ConversionError(
                f'{_where(topic)}field {colour.name!r}: datatype {colour.datatype} offset {colour.offset} '
                f'is not a packed FLOAT32/UINT32 inside the point'
            )
        o = int(colour.offset)
        # packed 0x00RRGGBB: little-endian bytes b, g, r, 0 (view r, g, b backwards); big-endian 0, r, g, b
        first, stride = (o + 1, 1) if msg.is_bigendian else (o + 2, -1)
        rgb = np.ndarray(
            (*shape, 3), dtype=np.uint8, buffer=msg.data, offset=first, strides=(row_step, point_step, stride)
        )
    if height == 1:
        xyz = xyz[0]
        rgb = None if rgb is None else rgb[0]
    xyz.setflags(write=False)
    if rgb is not None:
        rgb.setflags(write=False)
    return xyz, rgb


# ---------------------------------------------------------------------------------- DisparityImage
class DisparityMeta(NamedTuple):
    """The fields of a stereo_msgs/DisparityImage besides the pixels (pixels, metres, ns)."""

    stamp_ns: int
    frame_id: str
    f: float  # focal length in pixels
    T: float  # baseline in metres
    min_disparity: float
    max_disparity: float
    delta_d: float  # smallest disparity step in pixels
    valid_window: tuple[int, int, int, int]  # x_offset, y_offset, width, height in pixels


def _disparity_message(
    shape: tuple[int, ...],
    stamp_ns: int,
    frame_id: str,
    scalars: dict[str, float],
    valid_window: tuple[int, int, int, int] | None,
    out: DisparityImage | None,
) -> tuple[DisparityImage, np.ndarray]:
    """(message with every field but the pixels set, float32 (H,W) view of its pixel buffer).

    `out` is refilled when given; a pixel buffer of the right length is reused, otherwise it is
    resized in place (no setter copy).
    """
    for name, value in scalars.items():
        if not math.isfinite(value):
            raise ConversionError(f'disparity_to_msg: {name} = {value} is not finite')
    if len(shape) != 2 or shape[0] == 0 or shape[1] == 0:
        raise ConversionError(f'disparity_to_msg: disparity image shape {shape} must be (H,W), not empty')
    h, w = int(shape[0]), int(shape[1])
    msg = out if out is not None else DisparityImage()
    msg.header = make_header(stamp_ns, frame_id)
    image = msg.image
    image.header = msg.header  # the image and the message share the header
    image.height, image.width, image.step = h, w, w * 4
    image.encoding = '32FC1'
    image.is_bigendian = _HOST_BIG
    data = image.data
    if len(data) != h * w * 4:
        del data[:]
        data.append(0)
        data *= h * w * 4
    x, y, ww, hh = valid_window if valid_window is not None else (0, 0, w, h)
    msg.f, msg.t = float(scalars['f']), float(scalars['T'])
    msg.valid_window = RegionOfInterest(x_offset=int(x), y_offset=int(y), width=int(ww), height=int(hh))
    msg.min_disparity, msg.max_disparity = float(scalars['min_disparity']), float(scalars['max_disparity'])
    msg.delta_d = float(scalars['delta_d'])
    return msg, np.frombuffer(data, np.float32).reshape(h, w)


def disparity_to_msg(
    disparity_px: npt.ArrayLike,
    stamp_ns: int,
    frame_id: str,
    f: float,
    T: float,  # noqa: N803 - the message's field name
    min_disparity: float,
    max_disparity: float,
    delta_d: float = 1.0 / 16.0,
    valid_window: tuple[int, int, int, int] | None = None,
    out: DisparityImage | None = None,
) -> DisparityImage:
    """float32 (H,W) disparity in pixels (NaN / inf invalid) -> stereo_msgs/DisparityImage.

    Invalid pixels are written as min_disparity - 1 (stereo_image_proc's convention: consumers
    treat d < min_disparity as invalid). `valid_window` (x, y, w, h) defaults to the whole image.
    The image and the message share the header. The pixels are copied once, straight into the
    message's buffer, and patched there. `out`: a message to refill and return instead of a new
    one (every field is overwritten; a pixel buffer of the same size is reused without allocating),
    e.g. the one a node published last: rclpy's ``publish`` copies the message, so it is free again.
    """
    d = np.asarray(disparity_px)
    if d.ndim != 2 or d.dtype != np.float32:
        raise ConversionError(f'disparity_to_msg: disparity_px must be float32 (H,W): {d.dtype} {d.shape}')
    scalars = dict(f=f, T=T, min_disparity=min_disparity, max_disparity=max_disparity, delta_d=delta_d)
    msg, pixels = _disparity_message(d.shape, stamp_ns, frame_id, scalars, valid_window, out)
    invalid = np.float32(min_disparity - 1)
    np.copyto(pixels, d)
    cv2.patchNaNs(pixels, float(invalid))
    low, high, _, _ = cv2.minMaxLoc(pixels)  # one pass, no mask: are there infinities left?
    if math.isinf(low) or math.isinf(high):
        pixels[np.isinf(pixels)] = invalid
    del pixels  # release the buffer export so the message's array stays resizable
    return msg


def fixed_disparity_to_msg(
    disparity_x16: npt.NDArray[np.int16],
    stamp_ns: int,
    frame_id: str,
    f: float,
    T: float,  # noqa: N803 - the message's field name
    min_disparity: int,
    max_disparity: float,
    valid_window: tuple[int, int, int, int] | None = None,
    out: DisparityImage | None = None,
) -> DisparityImage:
    """OpenCV's fixed-point disparity (int16, 1/16 px) -> DisparityImage, delta_d = 1/16.

    The same message as ``disparity_to_msg(fixed_to_px(disparity_x16, min_disparity), ...)``
    (values below min_disparity * 16 are invalid, written as min_disparity - 1), converted in
    one pass straight into the message's buffer (no float image with NaN in between). `out` as
    for :func:`disparity_to_msg`.
    """
    raw = np.asarray(disparity_x16)
    if raw.ndim != 2 or raw.dtype != np.int16:
        raise ConversionError(
            f'fixed_disparity_to_msg: disparity_x16 must be int16 (H,W): {raw.dtype} {raw.shape}'
        )
    scalars = dict(f=f, T=T, min_disparity=min_disparity, max_disparity=max_disparity, delta_d=1.0 / 16.0)
    msg, pixels = _disparity_message(raw.shape, stamp_ns, frame_id, scalars, valid_window, out)
    fixed_to_px(raw, int(min_disparity), invalid=min_disparity - 1, out=pixels)
    del pixels
    return msg


def msg_to_disparity(msg: DisparityImage, topic: str = '') -> tuple[np.ndarray, DisparityMeta]:
    """stereo_msgs/DisparityImage -> (disparity_px float32 (H,W), meta).

    Pixels below min_disparity (stereo_image_proc's invalid marker) or not finite become NaN.
    """
    if msg.image.encoding != '32FC1':
        raise ConversionError(f'{_where(topic)}field image.encoding = {msg.image.encoding!r} must be 32FC1')
    raw = image_to_array(msg.image, topic)
    with np.errstate(invalid='ignore'):
        valid = raw >= np.float32(msg.min_disparity)
    disparity_px = np.where(valid, raw, np.float32(np.nan)).astype(np.float32, copy=False)
    roi = msg.valid_window
    meta = DisparityMeta(
        stamp_ns=stamp_to_ns(msg.header.stamp),
        frame_id=msg.header.frame_id,
        f=float(msg.f),
        T=float(msg.t),
        min_disparity=float(msg.min_disparity),
        max_disparity=float(msg.max_disparity),
        delta_d=float(msg.delta_d),
        valid_window=(int(roi.x_offset), int(roi.y_offset), int(roi.width), int(roi.height)),
    )
    return disparity_px, meta


# ---------------------------------------------------------------------------------------- Odometry
def pose_to_odometry(
    T_odom_cam: npt.ArrayLike,  # noqa: N803
    stamp_ns: int,
    frame_id: str = 'odom',
    child_frame_id: str = 'stereo_left_optical',
    pose_covariance: npt.ArrayLike | None = None,
) -> Odometry:
    """4x4 rigid transform (child frame -> frame_id, metres) -> nav_msgs/Odometry (pose only; twist 0).

    Raises ConversionError for a non-finite matrix, a last row other than [0, 0, 0, 1] or a
    rotation block that is not orthonormal with det +1 (within 1e-6).
    """
    T = np.asarray(T_odom_cam, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ConversionError(f'pose_to_odometry: T_odom_cam must be a finite 4x4 matrix: shape {T.shape}')
    R = T[:3, :3]
    err = float(np.abs(R @ R.T - np.eye(3)).max())
    if err > 1e-6 or np.linalg.det(R) < 0 or not np.allclose(T[3], [0, 0, 0, 1]):
        raise ConversionError(
            f'pose_to_odometry: T_odom_cam is not a rigid transform (|R R^T - I| = {err:.3g}, '
            f'det R = {np.linalg.det(R):.6g}, last row {T[3].tolist()})'
        )
    msg = Odometry(header=make_header(stamp_ns, frame_id), child_frame_id=child_frame_id)
    qx, qy, qz, qw = (float(v) for v in quat_from_R(R))
    pose = Pose()
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in T[:3, 3])
    pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = qx, qy, qz, qw
    msg.pose.pose = pose
    if pose_covariance is not None:
        cov = np.asarray(pose_covariance, dtype=np.float64).reshape(36)
        msg.pose.covariance = cov
    return msg


def pose_to_matrix(pose: Any, topic: str = '', field: str = 'pose') -> np.ndarray:
    """geometry_msgs/Pose -> 4x4 T float64, the quaternion normalised.

    ConversionError naming ``topic`` and ``field`` for a non-finite position or a quaternion
    with no direction. Works on rclpy and rosbags messages alike.
    """
    p, q = pose.position, pose.orientation
    quat = np.array([q.x, q.y, q.z, q.w], dtype=np.float64)
    norm = float(np.linalg.norm(quat))
    if not math.isfinite(norm) or norm < 1e-9:
        raise ConversionError(f'{_where(topic)}field {field}.orientation = {quat.tolist()} is no rotation')
    pos = np.array([p.x, p.y, p.z], dtype=np.float64)
    if not np.isfinite(pos).all():
        raise ConversionError(f'{_where(topic)}field {field}.position = {pos.tolist()} is not finite')
    return T_from_quat(pos, quat)


def odometry_to_pose(msg: Odometry, topic: str = '') -> tuple[int, np.ndarray]:
    """nav_msgs/Odometry -> (stamp_ns, 4x4 T_frame_child float64); the quaternion is normalised."""
    return stamp_to_ns(msg.header.stamp), pose_to_matrix(msg.pose.pose, topic, 'pose.pose')


#: message types that carry poses (:func:`trajectory_poses`)
POSE_TYPES = (
    'nav_msgs/msg/Odometry',
    'nav_msgs/msg/Path',
    'geometry_msgs/msg/PoseStamped',
    'geometry_msgs/msg/PoseWithCovarianceStamped',
)


def trajectory_poses(msg: Any, msgtype: str, topic: str = '') -> list[tuple[int, np.ndarray]]:
    """(stamp_ns, 4x4 T_frame_child) pairs of a pose message of one of :data:`POSE_TYPES`.

    One pair for an Odometry, PoseStamped or PoseWithCovarianceStamped; every pose of a Path,
    each with its own stamp. The one reader of poses from bags (eval, inspect, TF).
    ConversionError for another type or an invalid pose (see :func:`pose_to_matrix`).
    """
    if msgtype == 'nav_msgs/msg/Odometry':
        return [odometry_to_pose(msg, topic)]
    if msgtype == 'geometry_msgs/msg/PoseStamped':
        return [(stamp_to_ns(msg.header.stamp), pose_to_matrix(msg.pose, topic))]
    if msgtype == 'geometry_msgs/msg/PoseWithCovarianceStamped':
        return [(stamp_to_ns(msg.header.stamp), pose_to_matrix(msg.pose.pose, topic, 'pose.pose'))]
    if msgtype == 'nav_msgs/msg/Path':
        return [
            (stamp_to_ns(ps.header.stamp), pose_to_matrix(ps.pose, topic, f'poses[{i}].pose'))
            for i, ps in enumerate(msg.poses)
        ]
    expected = ', '.join(POSE_TYPES)
    raise ConversionError(f'{_where(topic)}{msgtype} carries no pose (expected one of {expected})')
