"""`mvg-ros info BAG`: counts, rates, span and types of a generated bag; bad bags exit 1."""

from __future__ import annotations

import re

from nav_msgs.msg import Odometry
from sensor_msgs.msg import Image

from mvg_ros.bag.io import BagWriter
from mvg_ros.cli import main

S = 1_000_000_000


def make_bag(path, storage='mcap'):
    with BagWriter(path, storage=storage) as writer:
        for k in range(11):  # 10 Hz over 1 s
            img = Image()
            img.height, img.width, img.step, img.encoding = 10, 20, 20, 'mono8'
            img.data = bytes(200)
            writer.write('/stereo/left/image_rect', img, 100 * S + k * S // 10)
        for k in range(5):  # 2 Hz over 2 s, starting 0.5 s later
            writer.write('/ground_truth/odom', Odometry(), 100 * S + S // 2 + k * S // 2)


def row(out, topic):
    (line,) = [ln for ln in out.splitlines() if ln.startswith(topic + ' ')]
    return line.split()


def test_info_prints_topics_counts_rates_span(tmp_path, capsys):
    make_bag(tmp_path / 'bag')
    assert main(['info', str(tmp_path / 'bag'), '--no-progress']) == 0
    out = capsys.readouterr().out
    assert f'bag:        {tmp_path / "bag"} (rosbag2 directory, mcap)' in out
    assert 'messages:   16' in out
    assert 'time span:  2.500 s  (log time 100.000000000 .. 102.500000000 s)' in out
    topic, msgtype, count, rate, span, gap_max, avg_bytes, stamps = row(out, '/stereo/left/image_rect')
    assert (msgtype, int(count), float(rate), float(span)) == ('sensor_msgs/msg/Image', 11, 10.0, 1.0)
    assert (float(gap_max), stamps) == (100.0, 'log_time')  # header stamps all zero: log times
    assert 200 < int(avg_bytes) < 260  # 200 pixel bytes + header and size fields
    topic, msgtype, count, rate, span, gap_max, _, _ = row(out, '/ground_truth/odom')
    assert (msgtype, int(count), float(rate), float(span), float(gap_max)) == (
        'nav_msgs/msg/Odometry', 5, 2.0, 2.0, 500.0
    )


def test_info_sqlite3_and_bare_mcap(tmp_path, capsys):
    make_bag(tmp_path / 'db', storage='sqlite3')
    assert main(['info', str(tmp_path / 'db'), '--no-progress']) == 0
    assert '(rosbag2 directory, sqlite3)' in capsys.readouterr().out
    make_bag(tmp_path / 'm')
    assert main(['info', str(tmp_path / 'm' / 'm.mcap'), '--no-progress']) == 0
    out = capsys.readouterr().out
    assert '(mcap storage file)' in out and 'messages:   16' in out


def test_info_bad_bag_is_one_line_exit_1(tmp_path, capsys):
    assert main(['info', str(tmp_path / 'missing')]) == 1
    err = capsys.readouterr().err.strip()
    assert re.fullmatch(r'mvg-ros info: error: .*missing: no such bag \(file or rosbag2 directory\)', err)
    make_bag(tmp_path / 'bag')
    storage = tmp_path / 'bag' / 'bag.mcap'
    storage.write_bytes(storage.read_bytes()[:300])
    assert main(['info', str(tmp_path / 'bag'), '--no-progress']) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert 'bag: recording was not finished' in err and '`mvg-ros repair' in err
