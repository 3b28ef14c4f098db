"""`mvg-ros` command line: one subcommand per tool, each in its own module.

Each module named in COMMANDS provides ``add_arguments(parser)`` and ``run(args) -> int``.
Modules are imported only when their command runs, so ``mvg-ros --help`` is fast and one
broken tool does not take the others down. Errors of type MvgError print as one line, exit 1.
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys

from mvg_ros.errors import MvgError
from mvg_ros.jsonout import json_text  # noqa: F401  (its old home; mvg_ros.jsonout is the one to import)

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    'run': ('mvg_ros.bag.runner_cli', 'replay a bag through nodes (lockstep, sim time), record outputs'),
    'up': ('mvg_ros.up_cli', 'start nodes live, a thread each in one process (--processes: a process each)'),
    'info': ('mvg_ros.bag.info', 'print topics, types, counts, rates and time span of a bag'),
    'repair': ('mvg_ros.bag.repair', 'recover the intact messages of an MCAP cut short (kill -9) or damaged'),
    'synth': ('mvg_ros.bag.synth_bag', 'render a synthetic stereo sequence with ground truth into a bag'),
    'convert': ('mvg_ros.bag.convert_cli', 'convert a KITTI / EuRoC / Middlebury folder into a bag'),
    'eval': ('mvg_ros.bag.eval_cli', 'trajectory and disparity metrics of a result bag against ground truth'),
    'export': ('mvg_ros.bag.export_cli', 'export a trajectory from a bag as TUM or KITTI text'),
    'inspect': ('mvg_ros.report.inspect', 'headless HTML report (PNGs, PLY, optional Rerun) of a bag'),
    'calibrate': ('mvg_ros.report.calibrate_cli', 'stereo calibration from views of a planar target'),
    'eval-stereo': ('mvg_ros.stereo_eval_cli', 'disparity accuracy on Middlebury pairs for a preset'),
    'view': ('mvg_ros.viz.view', 'replay bags by log time to Foxglove over a WebSocket (raw CDR)'),
    'batch': ('mvg_ros.batch_cli', 'run + eval many bags x parameter sets on Dask, regression gate'),
    'bench': ('mvg_ros.bench.cli', 'benchmarks that print ratios against a baseline run (listed below)'),
}


def _usage() -> str:
    lines = ['usage: mvg-ros COMMAND [options]   (mvg-ros COMMAND --help for its options)', '', 'commands:']
    lines += [f'  {name:<12} {help_text}' for name, (_, help_text) in COMMANDS.items()]
    from mvg_ros.bench.cli import BENCHES  # a dict of names: cheap to import

    lines += ['', f'benchmarks (mvg-ros bench NAME --help): {" | ".join(BENCHES)}']
    return '\n'.join(lines)


def main(argv: list[str] | None = None) -> int:
    """Dispatch to the subcommand named by argv[0]; return its exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ('-h', '--help'):
        print(_usage())
        return 0 if argv else 2
    name = argv.pop(0)
    if name not in COMMANDS:
        print(f'mvg-ros: unknown command {name!r}; accepted: {", ".join(COMMANDS)}', file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    parser = argparse.ArgumentParser(prog=f'mvg-ros {name}', description=COMMANDS[name][1])
    module.add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return int(module.run(args) or 0)
    except MvgError as exc:
        print(f'mvg-ros {name}: error: {exc}', file=sys.stderr)
        return 1
    except BrokenPipeError:  # `mvg-ros info BAG | head`: the reader has gone; say nothing more
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # the interpreter's final flush would fail again
        return 128 + signal.SIGPIPE
    except OSError as exc:  # a read-only or full file system, a missing directory, ...
        where = f'{exc.filename}: ' if exc.filename else ''
        print(f'mvg-ros {name}: error: {where}{exc.strerror or exc}', file=sys.stderr)
        return 1
    except KeyboardInterrupt as exc:  # SIGINT, or SIGTERM turned into one (``signum`` set): 128 + signal
        signum = int(getattr(exc, 'signum', signal.SIGINT))
        what = '' if signum == signal.SIGINT else f' ({signal.Signals(signum).name})'
        print(f'mvg-ros {name}: interrupted{what}', file=sys.stderr)
        return 128 + signum


if __name__ == '__main__':
    sys.exit(main())
