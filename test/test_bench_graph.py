"""`mvg-ros bench graph` on a 3-frame synthetic bag: every documented line, in its format (no timing)."""

from __future__ import annotations

import argparse
import re

import pytest

from mvg_ros.bench import graph as bench
from mvg_ros.errors import ParameterError


def _run(capsys: pytest.CaptureFixture[str], argv: list[str]) -> list[str]:
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    assert bench.run(parser.parse_args(argv)) == 0
    return capsys.readouterr().out.splitlines()


def test_stages_floor_and_realtime_factor_lines(capsys, tmp_path):
    argv = ['--synthetic', '--frames', '3', '--repeat', '1', '--graphs', 'stereo-compatible,floor']
    lines = _run(capsys, [*argv, '--workdir', str(tmp_path / 'w')])
    assert 'bench graph: input synthetic street 1241x376, 3 frames' in lines[1]
    stages = {
        (m.group(1), m.group(2)): line
        for line in lines
        if (m := re.search(r' graph=(\S+) stage=(\S+) ms=\d+\.\d+$', line))
    }
    for stage in ('compute_/stereo/stereo_node', 'publish_/stereo/points2', 'take_recorder', 'recorder_write',
                  'recorder_canonical', 'other'):  # fmt: skip
        assert ('stereo-compatible', stage) in stages and ('floor', stage) in stages, stage
    points = stages[('stereo-compatible', 'publish_/stereo/points2')]
    assert re.search(r' floor \d+\.\d+ ms ratio=\d+\.\d+', points)
    assert ' raw_ms=' in stages[('stereo-compatible', 'compute_/stereo/stereo_node')]
    summary = [line for line in lines if ' realtime_factor=' in line]
    assert len(summary) == 2
    for line in summary:
        pattern = (r' frames=3 replay_s=\d+\.\d+ startup_s=\d+\.\d+ wall_s=\d+\.\d+ recorded_mb=\d+\.\d '
                   r'lost=0 wall_factor=\d+\.\d+ realtime_factor=\d+\.\d+$')
        assert re.search(pattern, line), line
    assert re.search(r'copy_floor_ms=\d+\.\d+ write_floor_ms=\d+\.\d+$', lines[-2])
    assert lines[-1].startswith('bench graph: realtime_factor stereo compatible ')
    assert (tmp_path / 'w' / 'input').is_dir() and not (tmp_path / 'w' / 'out').exists()


def test_unknown_graph_refused():
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    with pytest.raises(ParameterError, match="unknown graph 'nope'"):
        bench.run(parser.parse_args(['--graphs', 'nope']))


def test_stage_clock_counts_nested_time_once():
    clock = bench.StageClock()
    with clock.stage('outer'):
        with clock.stage('inner'):
            pass
    assert set(clock.ms) == {'outer', 'inner'} and all(v >= 0 for v in clock.ms.values())
