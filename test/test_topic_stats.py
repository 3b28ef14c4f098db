"""mvg_ros.bag.topic_stats: the one definition of count, rate, gaps, latency and stereo offsets."""

from __future__ import annotations

import math

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.serialization import serialize_message
from sensor_msgs.msg import CameraInfo, Image

from mvg_ros.bag.io import BagMessage
from mvg_ros.bag.topic_stats import TopicStats, collect, stamp_offsets, stereo_pairs
from mvg_ros.ros.convert import make_header

MS = 1_000_000
IMAGE, INFO = 'sensor_msgs/msg/Image', 'sensor_msgs/msg/CameraInfo'


def _msg(topic, msg, msgtype, log_ns):
    return BagMessage(topic, msgtype, log_ns, serialize_message(msg))


def _image(stamp_ns):
    return Image(header=make_header(stamp_ns, 'cam'), height=1, width=1, step=1, encoding='mono8', data=b'\0')


def test_rate_and_gaps_come_from_header_stamps_latency_from_log_time():
    # a 20 Hz camera recorded with a jittering delay of 5..35 ms, and one frame stamped twice
    stamps = [1000 * MS + k * 50 * MS for k in range(11)]
    delays = [5 * MS + (k * 7 % 4) * 10 * MS for k in range(11)]
    msgs = [_msg('/l', _image(s), IMAGE, s + d) for s, d in zip(stamps, delays, strict=True)]
    msgs.append(_msg('/l', _image(stamps[-1]), IMAGE, stamps[-1] + 60 * MS))
    st = collect(msgs)['/l']
    assert st.stamp_source == 'header' and st.count == 12
    assert st.span_s == pytest.approx(0.5)
    assert st.rate_hz == pytest.approx(11 / 0.5)  # (count - 1) / span of the header stamps
    assert st.gap_median_ms == pytest.approx(50.0) and st.gap_max_ms == pytest.approx(50.0)
    assert st.backwards == 0
    lat = st.latency_ms
    assert lat is not None
    assert lat[:11] == pytest.approx(np.array(delays) / MS) and lat[11] == pytest.approx(60.0)
    d = st.as_dict()
    assert d['latency_max_ms'] == pytest.approx(60.0) and d['stamps'] == 'header'
    assert d['latency_p95_ms'] == pytest.approx(float(np.percentile(lat, 95)))


def test_log_time_for_types_without_header_or_zero_stamps_and_backwards_stamps():
    arr = DiagnosticArray()  # has a header, left at zero: log times are used
    diag = 'diagnostic_msgs/msg/DiagnosticArray'
    st = collect([_msg('/d', arr, diag, t * MS) for t in (0, 100, 300, 200)])['/d']
    assert st.stamp_source == 'log time'
    assert st.rate_hz == pytest.approx(3 / 0.3) and st.gap_max_ms == pytest.approx(200.0)
    assert st.backwards == 1  # 300 -> 200 ms
    plain = TopicStats('std_msgs/msg/String')
    plain.add(5, b'\0\1\0\0\1\0\0\0\0')
    assert plain.header_ns is None and plain.latency_ms is None
    assert math.isnan(plain.rate_hz) and math.isnan(plain.gap_max_ms)
    assert plain.as_dict()['rate_hz'] is None  # JSON-ready: NaN -> None


def test_stereo_offsets_and_pairs():
    left = [k * 100 * MS for k in range(5)]
    right = [s + (3 * MS if k == 2 else 0) for k, s in enumerate(left)]
    msgs = [_msg('/s/left/image_rect', _image(s), IMAGE, s) for s in left]
    msgs += [_msg('/s/right/image_rect', _image(s), IMAGE, s) for s in right]
    msgs += [_msg('/s/left/camera_info', CameraInfo(header=make_header(s + MS, 'c')), INFO, s) for s in left]
    stats = collect(msgs)
    pairs = stereo_pairs(stats)
    assert ('/s/left/image_rect', '/s/right/image_rect') in pairs
    assert ('/s/left/image_rect', '/s/left/camera_info') in pairs
    lr = stamp_offsets(stats, '/s/left/image_rect', '/s/right/image_rect')
    assert (lr.pairs, lr.exact, lr.median_ms, lr.max_ms) == (5, 4, 0.0, pytest.approx(3.0))
    info = stamp_offsets(stats, '/s/left/image_rect', '/s/left/camera_info')
    assert (info.exact, info.median_ms) == (0, pytest.approx(1.0))
