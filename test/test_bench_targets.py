"""`mvg-ros bench targets` at a small size: its lines, their figures within what the scenes allow."""

import re

from mvg_ros.cli import main


def figure(text: str, line_start: str, key: str) -> float:
    line = next(line for line in text.splitlines() if line.startswith(line_start))
    match = re.search(rf'\b{key}=(\S+)', line)
    assert match is not None, line
    return float(match.group(1))


def test_bench_targets_small(capsys):
    assert main(['bench', 'targets', '--pairs', '8', '--frames', '8']) == 0
    out = capsys.readouterr().out
    bounds = {'focal_pct': 0.3, 'pp_px': 1.0, 'baseline_pct': 0.3, 'rows_px': 0.1}  # the calibration goals
    for name, bound in bounds.items():
        start = f'targets calibration {name}:'
        assert figure(out, start, 'ours') < bound
        assert figure(out, start, 'opencv') > 0
    assert figure(out, 'targets calibration time', 'views_used') >= 6
    assert figure(out, 'targets landing tracker:', 'found') == 1.0
    assert figure(out, 'targets landing tracker:', 'centre_pct_max') < 1.0
    assert figure(out, 'targets landing node:', 'poses') == 8
    assert figure(out, 'targets landing node:', 'node_ms') > 0


def test_bench_targets_refuses_too_few_views(capsys):
    assert main(['bench', 'targets', '--pairs', '3']) == 1
    assert '--pairs 3: calibration needs at least 5 views' in capsys.readouterr().err
