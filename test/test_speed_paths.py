"""Fast paths of the graph (issue 13) give exactly the bytes of the straightforward code they replace."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from rclpy.serialization import serialize_message

from mvg_ros.bag.io import TYPESTORE, msgtype_of
from mvg_ros.core.camera import StereoCameraModel
from mvg_ros.core.stereo import colorize_disparity, disparity_to_points, disparity_to_xyz
from mvg_ros.ros import convert
from mvg_ros.ros.point_cloud_node import CloudParams, make_cloud


def canon(msg):
    """The message's canonical CDR (rclpy leaves alignment padding uninitialised; rosbags zeroes it)."""
    t = msgtype_of(msg)
    return bytes(TYPESTORE.serialize_cdr(TYPESTORE.deserialize_cdr(serialize_message(msg), t), t))


def reference_colorize(disparity_px, min_disparity, max_disparity):
    """colorize_disparity before issue 13."""
    scale = np.float32(255.0 / (max_disparity - min_disparity))
    d = np.nan_to_num(disparity_px, nan=min_disparity)
    with np.errstate(over='ignore', invalid='ignore'):
        grey = np.clip((d - np.float32(min_disparity)) * scale, 0, 255).astype(np.uint8)
    bgr = cv2.applyColorMap(grey, cv2.COLORMAP_TURBO)
    bgr[~np.isfinite(disparity_px)] = 0
    return bgr


def reference_cloud(xyz, stamp_ns, frame_id, rgb=None, pad=True):
    """points_to_cloud before issue 13 (an interleaved copy, a packed colour image)."""
    from sensor_msgs.msg import PointCloud2

    height, width = xyz.shape[:2]
    n = height * width
    img = np.ascontiguousarray(xyz, dtype=np.float32).reshape(height, width, 3)
    fields, point_step = convert.cloud_fields(rgb is not None, pad)
    msg = PointCloud2(header=convert.make_header(stamp_ns, frame_id), height=height, width=width,
                      fields=fields, is_bigendian=False, point_step=point_step, row_step=point_step * width,
                      is_dense=bool(np.isfinite(img).all()))  # fmt: skip
    if rgb is None and not pad:
        msg.data.frombytes(img.data.cast('B'))
        return msg
    msg.data.append(0)
    msg.data *= n * point_step
    out = np.frombuffer(msg.data, np.float32).reshape(height, width, point_step // 4)
    sources, pairs = [img], [0, 0, 1, 1, 2, 2]
    if rgb is not None:
        packed = np.zeros((height, width, 4), np.uint8)
        cv2.mixChannels([np.ascontiguousarray(rgb)], [packed], [0, 2, 1, 1, 2, 0])
        sources.append(packed.view(np.float32))
        pairs += [3, fields[3].offset // 4]
    cv2.mixChannels(sources, [out], pairs)
    del out
    return msg


def _disparity(h=37, w=53, seed=0):
    rng = np.random.default_rng(seed)
    d = (rng.random((h, w)) * 90 - 10).astype(np.float32)
    d[rng.random(d.shape) < 0.2] = np.nan
    d[0, :6] = [np.inf, -np.inf, 1e30, -1e30, 63.0, 0.0]
    return d


@pytest.mark.parametrize(('lo', 'hi'), [(0.0, 63.0), (-5.0, 122.0), (10.0, 10.5)])
def test_colorize_equals_reference(lo, hi):
    d = _disparity()
    with np.errstate(over='ignore'):
        assert np.array_equal(colorize_disparity(d, lo, hi), reference_colorize(d, lo, hi))


def _model(w=53, h=37):
    return StereoCameraModel.from_rectified(w, h, 40.0, w / 2 - 0.5, h / 2 + 0.25, 0.3)


@pytest.mark.parametrize('pad', [True, False])
@pytest.mark.parametrize('colour', [True, False])
def test_cloud_from_planes_and_refilled_equals_interleaved(pad, colour):
    model = _model()
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (37, 53, 3), dtype=np.uint8) if colour else None
    params = CloudParams(avoid_point_cloud_padding=not pad, use_color=colour)
    previous = None
    for seed in range(3):  # the second and third clouds refill the first one's buffer
        d = _disparity(seed=seed)
        xyz = disparity_to_points(d, model)
        planes = disparity_to_xyz(d, model)
        assert all(np.array_equal(a, xyz[..., k], equal_nan=True) for k, a in enumerate(planes))
        want = canon(reference_cloud(xyz, 5 + seed, 'f', rgb=rgb, pad=pad))
        assert canon(convert.points_to_cloud(xyz, 5 + seed, 'f', rgb=rgb, pad=pad)) == want
        got = make_cloud(model, d, rgb, 5 + seed, 'f', params, out=previous)
        if previous is not None:
            assert got is previous
        assert canon(got) == want
        previous = got
    other = make_cloud(_model(54, 37), _disparity(37, 54), None, 1, 'f', CloudParams(), out=previous)
    assert other is not previous and (other.width, other.point_step) == (54, 16)


def test_cloud_planes_unorganized_and_errors():
    x, y, z = (np.arange(5, dtype=np.float32) + k for k in range(3))
    a = convert.points_to_cloud((x, y, z), 1, 'f')
    b = convert.points_to_cloud(np.stack([x, y, z], axis=1), 1, 'f')
    assert canon(a) == canon(b) and (a.height, a.width) == (1, 5)
    with pytest.raises(convert.ConversionError, match='planes'):
        convert.points_to_cloud((x, y), 1, 'f')


def test_keep_big_buffers_once_and_never_against_the_users_settings(monkeypatch):
    from mvg_ros.ros import memory

    monkeypatch.setattr(memory, '_done', [])
    monkeypatch.setenv('MALLOC_TRIM_THRESHOLD_', '1000000')
    assert memory.keep_big_buffers() is False
    assert memory.keep_big_buffers() is False  # decided once per process
    monkeypatch.setattr(memory, '_done', [])
    monkeypatch.delenv('MALLOC_TRIM_THRESHOLD_')
    assert memory.keep_big_buffers() is (memory.sys.platform == 'linux')
