"""`mvg-ros bench soak` at a tiny size: the memory lines and the closing line, in their format.

The soak itself (10,000 frames) is a bench command, not a test: see docs/reliability.md for the
figures. Here a 10-frame loop is replayed 2.5 times (stamps shifted per lap) so
the restamping and the loop are exercised, and every frame must come out.
"""

from __future__ import annotations

import argparse
import re

import pytest

from mvg_ros.bench import soak
from mvg_ros.bench.cli import BENCHES
from mvg_ros.errors import ParameterError


def _run(capsys: pytest.CaptureFixture[str], argv: list[str]) -> tuple[int, list[str]]:
    parser = argparse.ArgumentParser()
    soak.add_arguments(parser)
    code = soak.run(parser.parse_args(argv))
    return code, capsys.readouterr().out.splitlines()


def test_soak_prints_memory_and_ends_with_the_counts(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ['--frames', '25', '--loop-frames', '10', '--width', '160', '--height', '120']
    code, lines = _run(
        capsys, [*argv, '--warmup', '5', '--report-every', '10', '--param', 'path_max_poses=7']
    )
    assert code == 0, lines
    assert (
        lines[0].startswith('soak: corridor loop, 10 frames per lap (160x120')
        and 'path_max_poses=7' in lines[0]
    )
    assert re.fullmatch(r'soak: frames=0 rss_mb=\d+\.\d \(graph built\)', lines[1])
    memory = [line for line in lines if re.match(r'soak: frames=\d+ rss_mb=\d+\.\d wall_s=', line)]
    assert [int(re.search(r'frames=(\d+)', line).group(1)) for line in memory] == [5, 10, 20]
    outputs = lines[-2]
    for topic in ('disparity', 'points2', 'odom', 'odom_optimized'):
        assert f' {topic}=25 ' in outputs, outputs
    assert 'lockstep_lost=0' in outputs and re.search(r'growth_after_warmup_mb=-?\d+\.\d$', outputs)
    assert re.fullmatch(r'frames_in=25 frames_out=25 rss_growth_mb=-?\d+\.\d', lines[-1])
    assert 'soak' in BENCHES


def test_soak_refuses_bad_options(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(ParameterError, match='--loop-frames >= 10'):
        _run(capsys, ['--frames', '5', '--loop-frames', '3'])
    with pytest.raises(ParameterError, match="--param 'oops': expected NAME=VALUE"):
        _run(
            capsys,
            ['--frames', '5', '--loop-frames', '10', '--width', '160', '--height', '120', '--param', 'oops'],
        )


def test_restamp_replaces_only_the_header_stamp() -> None:
    import numpy as np
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import Image

    from mvg_ros.bag.io import deserialize
    from mvg_ros.ros import convert

    msg = convert.array_to_image(np.arange(6, dtype=np.uint8).reshape(2, 3), 'mono8', 5, 'cam')
    data = serialize_message(msg)
    again = deserialize(soak._restamp(data, 7_000_000_123), 'sensor_msgs/msg/Image')
    assert isinstance(again, Image)
    assert convert.stamp_to_ns(again.header.stamp) == 7_000_000_123
    again.header.stamp = msg.header.stamp
    assert again == msg
