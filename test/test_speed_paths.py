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


def reference_fill_holes(disparity_px):
    """fill_holes before issue 13 (per-pixel nearest valid neighbours through cumulative indices)."""
    h, w = disparity_px.shape
    valid = np.isfinite(disparity_px)
    out = np.array(disparity_px, dtype=np.float32, copy=True)
    ys, xs = np.nonzero(~valid)
    if len(ys) == 0:
        return out
    cols = np.arange(w, dtype=np.int32)[None, :]
    left_idx = np.maximum.accumulate(np.where(valid, cols, np.int32(-1)), axis=1)
    right_idx = np.minimum.accumulate(np.where(valid, cols, np.int32(w))[:, ::-1], axis=1)[:, ::-1]
    padded = np.full((h, w + 2), np.nan, np.float32)
    padded[:, 1:w + 1] = disparity_px
    flat = padded.ravel()
    base = ys * (w + 2) + 1
    out[ys, xs] = np.fmin(flat[base + left_idx[ys, xs]], flat[base + right_idx[ys, xs]])
    return out


def test_fill_holes_equals_reference():
    from mvg_ros.core.stereo import fill_holes

    d = _disparity(41, 67, seed=4)
    d[3] = np.nan  # a row without any estimate
    d[:, :2] = np.nan  # runs at both ends of the rows
    d[:, -3:] = np.nan
    d[10, 5:60] = np.nan  # a long run
    assert np.array_equal(fill_holes(d), reference_fill_holes(d), equal_nan=True)
    full = np.ones((4, 5), np.float32)
    assert np.array_equal(fill_holes(full), full)


def reference_edge_filter(disparity_px, guide, radius, sigma_color):
    """edge_aware_filter by its definition, pixel by pixel: weighted median of 2r+1 taps, 3-bit weights."""
    from mvg_ros.core.stereo import _WEIGHT_BITS, edge_band

    out = np.array(disparity_px, dtype=np.float32, copy=True)
    finite = np.isfinite(out)
    band = edge_band(out, radius)
    h, w = out.shape
    offset = np.float32(out[finite].min())
    gauss = np.exp(-np.arange(256.0) ** 2 / (2 * sigma_color**2))
    lut = np.rint(gauss * ((1 << _WEIGHT_BITS) - 1)).astype(int)
    code = np.where(finite, np.rint((np.where(finite, out, offset) - offset) * 16 + 1), 0).astype(np.int64)
    g = guide.astype(int)
    for axis in (1, 0):
        new = code.copy()
        for y, x in zip(*np.nonzero(band), strict=True):
            votes = []
            for o in range(-radius, radius + 1):
                yy, xx = (y, x + o) if axis == 1 else (y + o, x)
                if 0 <= yy < h and 0 <= xx < w and code[yy, xx] > 0:
                    votes.append((code[yy, xx], lut[abs(g[yy, xx] - g[y, x])]))
            total = sum(wt for _, wt in votes)
            if total == 0:
                continue
            running = 0
            for c, wt in sorted(votes):
                running += wt
                if 2 * running >= total:
                    new[y, x] = c
                    break
        code = new
    out[band] = np.where(code[band] > 0, (code[band] - 1).astype(np.float32) / 16 + offset, np.nan)
    return out


@pytest.mark.parametrize('path', ['blocks', 'sparse'])
@pytest.mark.parametrize(('radius', 'scale'), [(5, 1.0), (2, 1.0), (3, 300.0)])  # scale 300: 32-bit keys
def test_edge_aware_filter_equals_its_definition(radius, scale, path, monkeypatch):
    from mvg_ros.core import stereo
    from mvg_ros.core.stereo import edge_aware_filter

    monkeypatch.setattr(stereo, '_SPARSE_BAND', 0.0 if path == 'blocks' else 1.1)  # whole image / gathers

    rng = np.random.default_rng(radius)
    d = np.full((30, 70), 5.0, np.float32)
    d[:, 35:] = 20.0  # a step the filter must move to the image edge
    d += rng.integers(0, 16, d.shape).astype(np.float32) / 16
    d *= np.float32(scale)
    d[rng.random(d.shape) < 0.05] = np.nan
    guide = np.where(np.arange(70) < 38, 40, 200).astype(np.uint8)[None, :].repeat(30, 0)
    guide = (guide + rng.integers(0, 12, guide.shape)).astype(np.uint8)
    got = edge_aware_filter(d, guide, radius, 10.0)
    assert np.array_equal(got, reference_edge_filter(d, guide, radius, 10.0), equal_nan=True)
    if radius == 5:  # most of the fattened columns 35-37 (dark in the guide) move to the background
        assert np.mean(got[:, 35:38] < 10) > np.mean(d[:, 35:38] < 10) + 0.3


def test_fastdds_profile_only_where_nothing_else_was_chosen(monkeypatch):
    import xml.etree.ElementTree as ET

    from mvg_ros.ros import dds

    for var in ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE', 'MVG_ROS_FASTDDS_PROFILE',
                'RMW_IMPLEMENTATION'):  # fmt: skip
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    assert dds.default_to_loopback() == 'LOCALHOST'
    assert dds.os.environ['FASTRTPS_DEFAULT_PROFILES_FILE'] == str(dds.FASTDDS_PROFILE)
    for setting in ({'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET'}, {'RMW_IMPLEMENTATION': 'rmw_cyclonedds_cpp'},
                    {'MVG_ROS_FASTDDS_PROFILE': '0'}):  # fmt: skip
        monkeypatch.delenv('FASTRTPS_DEFAULT_PROFILES_FILE')
        with monkeypatch.context() as m:
            for k, v in setting.items():
                m.setenv(k, v)
            assert dds.default_fastdds_profile() is None
            assert 'FASTRTPS_DEFAULT_PROFILES_FILE' not in dds.os.environ
        monkeypatch.setenv('FASTRTPS_DEFAULT_PROFILES_FILE', 'x')
    monkeypatch.setenv('FASTDDS_DEFAULT_PROFILES_FILE', '/mine.xml')
    monkeypatch.setenv('FASTRTPS_DEFAULT_PROFILES_FILE', '')
    assert dds.default_fastdds_profile() == '/mine.xml'  # the user's choice wins
    ns = {'d': 'http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles'}
    root = ET.parse(dds.FASTDDS_PROFILE).getroot()
    shm = root.find('.//d:transport_descriptor[d:type="SHM"]', ns)
    assert shm is not None and int(shm.find('d:segment_size', ns).text) >= 4 * 14_510_080
    udp = root.find('.//d:transport_descriptor[d:type="UDPv4"]', ns)
    assert [a.text for a in udp.findall('.//d:address', ns)] == ['127.0.0.1']  # loopback only
    assert root.find('.//d:participant/d:rtps/d:useBuiltinTransports', ns).text == 'false'
