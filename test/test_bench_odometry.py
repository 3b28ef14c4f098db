"""`mvg-ros bench odometry` at tiny sizes: every documented line, in its format (no timing asserts)."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import pytest

from mvg_ros.bench import odometry as bench
from mvg_ros.errors import ParameterError

TIMED = re.compile(r' median_ms=\d+\.\d+ p95_ms=\d+\.\d+$')
STAGES = ('track', 'stereo', 'motion', 'essential', 'keyframe', 'other', 'total')
KITTI = Path(__file__).resolve().parents[2] / 'shared/data/kitti_odometry/sequences/excerpt_a'


def _run(capsys: pytest.CaptureFixture[str], argv: list[str]) -> list[str]:
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    assert bench.run(parser.parse_args(argv)) == 0
    return capsys.readouterr().out.splitlines()


def _stage_lines(lines: list[str], source: str, size: str) -> dict[str, str]:
    found = {}
    for line in lines:
        m = re.search(rf' source={source} size={size} stage=(\w+) ', line)
        if m:
            found[m.group(1)] = line
    return found


def test_synthetic_stages_node_and_graph_lines(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ['--synthetic', '--sizes', '1241x376,96x72', '--frames', '3', '--repeat', '1']
    argv += ['--graph', '--graph-repeat', '2']
    lines = _run(capsys, argv)
    assert 'frames: synthetic' in lines[0]
    for size in ('1241x376', '96x72'):
        stages = _stage_lines(lines, 'synthetic', size)
        assert sorted(stages) == sorted(STAGES)
        assert all(TIMED.search(line) for line in stages.values())
        assert re.search(r' frames=2 ', stages['total'])  # the first frame of a run is not timed
    total = _stage_lines(lines, 'synthetic', '1241x376')['total']
    assert '1241x376' in total and 'total' in total
    assert re.search(r' goal_ms=30 goal_ratio=\d+\.\d+ ', total)
    node = [line for line in lines if line.startswith('odometry node synthetic')]
    assert len(node) == 3  # both sizes, plus features/image at the first
    for line in node:
        assert TIMED.search(line)
        assert re.search(r' node_over_core=\d+\.\d+ ', line)
        assert ' same_poses=True ' in line  # the node's frontend ended where the core's did
    assert sum(' features_image=on ' in line for line in node) == 1
    paths = [line for line in lines if line.startswith('odometry node path message')]
    assert [re.search(r' poses=(\d+) ', line).group(1) for line in paths] == ['1000', '10000']  # type: ignore[union-attr]
    assert all(TIMED.search(line) for line in paths)
    graph = [line for line in lines if line.startswith('graph ')]
    assert len(graph) == 4
    for line in graph:
        assert re.search(r' frames=3 runs=2 .* lost=0 realtime_factor=\d+\.\d+$', line)
    assert ' backend=none ' in graph[3] and ' excluded=/stereo/points2 ' in graph[1]
    assert re.search(r'node_over_core min \d+\.\d+ .*realtime_factor of the full graph', lines[-1])


@pytest.mark.skipif(not (KITTI / 'image_0').is_dir(), reason='KITTI excerpt not in ../shared/data')
def test_kitti_frames_are_padded_to_kitti_size_and_also_timed_as_recorded(
    capsys: pytest.CaptureFixture[str],
) -> None:
    lines = _run(
        capsys, ['--kitti', str(KITTI), '--frames', '3', '--repeat', '1', '--no-node', '--sizes', '96x72']
    )
    padded = _stage_lines(lines, 'kitti-padded', '1241x376')
    assert sorted(padded) == sorted(STAGES) and TIMED.search(padded['total'])
    assert sorted(_stage_lines(lines, 'kitti', '1226x370')) == sorted(STAGES)
    assert sorted(_stage_lines(lines, 'synthetic', '96x72')) == sorted(STAGES)
    assert any('padded to 1241x376' in line for line in lines)
    fs = bench.kitti_frames(KITTI, 2, bench.KITTI_SIZE)
    native = bench.kitti_frames(KITTI, 2, None)
    assert fs.frames[0][0].shape == (376, 1241)
    assert (fs.frames[0][0][:370, :1226] == native.frames[0][0]).all()  # every KITTI pixel kept
    assert fs.cam == native.cam  # intrinsics unchanged


def test_bad_options_are_refused() -> None:
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    with pytest.raises(ParameterError, match='--frames >= 2'):
        bench.run(parser.parse_args(['--synthetic', '--frames', '1']))
    with pytest.raises(ParameterError, match='WxH'):
        bench.run(parser.parse_args(['--synthetic', '--sizes', '640by480']))
    assert bench._ping_pong(3, 0) == 0 and [bench._ping_pong(3, k) for k in range(6)] == [0, 1, 2, 1, 0, 1]
