"""`make demo`: the whole toolchain on a committed sample bag, end to end, headless.

bags/corridor_straight -> stereo node (accuracy preset) + stereo visual odometry with the GTSAM
backend (lockstep replay with sim time) -> out/demo/result (MCAP) -> disparity metrics against
/ground_truth/disparity and trajectory metrics of /stereo/odom and /stereo/odom_optimized against
/ground_truth/odom -> out/demo/report/index.html (PNGs + PLY) -> a short summary on stdout.

Every step is the same `mvg-ros` command a user would type; the demo only chains them.
"""

from __future__ import annotations

import contextlib
import io
import sys
from pathlib import Path

from mvg_ros.cli import main as mvg_ros

REPO = Path(__file__).resolve().parents[1]
SAMPLE_BAG = REPO / 'bags' / 'corridor_straight'
OUT = REPO / 'out' / 'demo'
PARAMS = """\
/**:
  ros__parameters:
    preset: accuracy
"""


def _step(title: str, argv: list[str]) -> str:
    """Run one `mvg-ros` command, echo it, capture its stdout, fail loudly on non-zero exit."""
    print(f'\n$ mvg-ros {" ".join(argv)}', flush=True)
    captured = io.StringIO()
    with contextlib.redirect_stdout(captured):
        status = mvg_ros(argv)
    text = captured.getvalue()
    print(text, end='' if text.endswith('\n') or not text else '\n')
    if status != 0:
        raise SystemExit(f'demo: step "{title}" failed with exit status {status}')
    return text


def main() -> int:
    """Run the demo; return 0 on success."""
    if not SAMPLE_BAG.exists():
        print(f'demo: sample bag {SAMPLE_BAG} is missing (see bags/README.md)', file=sys.stderr)
        return 1
    OUT.mkdir(parents=True, exist_ok=True)
    params = OUT / 'params.yaml'
    params.write_text(PARAMS)
    result = OUT / 'result'
    report = OUT / 'report'

    _step('info', ['info', str(SAMPLE_BAG)])
    _step('run', ['run', str(SAMPLE_BAG), '--out', str(result), '--nodes', 'stereo,odometry',
                  '--params', str(params), '--overwrite'])
    summary = []
    for topic in ('/stereo/odom', '/stereo/odom_optimized'):
        argv = ['eval', str(result), '--gt', str(SAMPLE_BAG), '--topic', topic, '--no-progress']
        text = _step('eval', argv)
        if not summary:  # the disparity metrics are the same in both
            summary += [line for line in text.splitlines() if line.startswith('disparity ')]
        summary += [f'{topic} {line}' for line in text.splitlines() if line.startswith(('ATE', 'drift:'))]
    _step('inspect', ['inspect', str(result), str(SAMPLE_BAG), '--out', str(report)])

    print('\n== demo summary ==')
    print(f'input        {SAMPLE_BAG.relative_to(REPO)}')
    print(f'output bag   {result.relative_to(REPO)}')
    print(f'report       {(report / "index.html").relative_to(REPO)}')
    for line in summary:
        print(f'accuracy     {line}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
