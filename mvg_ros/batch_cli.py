"""`mvg-ros batch BAG_OR_DIR... --out DIR`: run and evaluate many bags (x parameter sets) on Dask.

A command module (top layer): the work is :mod:`mvg_ros.bag.batch` and
:mod:`mvg_ros.bag.batch_gate`, the HTML index :mod:`mvg_ros.report.batch_html`.

One Dask task per (bag, parameter set): `mvg-ros run` then `mvg-ros eval` against the bag's own
ground truth (see :mod:`mvg_ros.bag.batch`), outputs under ``DIR/<bag>/<param-set>/``; then
``DIR/results.csv``, ``DIR/results.json`` and ``DIR/index.html``. With ``--baseline OLD_DIR
--tolerance FILE.yaml`` the metrics are compared with OLD_DIR's (:mod:`mvg_ros.bag.batch_gate`)
and the exit status is 1 when one got worse than its tolerance.

Exit status: 0 all tasks ok (and, with a baseline, no regression); 1 a regression, or, without a
baseline, a task that failed (its row says why; the other tasks finished).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any

from mvg_ros.errors import ParameterError

__all__ = ['add_arguments', 'run']


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `mvg-ros batch`."""
    from mvg_ros.ros.up import DEFAULT_NODES

    parser.add_argument(
        'bags', nargs='+', metavar='BAG_OR_DIR', help='bags, or directories searched recursively for bags'
    )
    parser.add_argument('--out', required=True, type=Path, metavar='DIR', help='output directory')
    parser.add_argument(
        '--nodes', default=DEFAULT_NODES, help='nodes as for mvg-ros run (default %(default)s)'
    )
    parser.add_argument('--params', metavar='FILE.yaml', help='ROS 2 parameter file for the nodes')
    parser.add_argument(
        '--grid',
        metavar='GRID.yaml',
        help='parameter names -> lists of values; every combination is run (given to every node, '
        'over --params)',
    )
    parser.add_argument('--remap', action='append', default=[], metavar='FROM:=TO', help='topic remapping')
    parser.add_argument(
        '--workers',
        type=int,
        default=None,
        help='worker processes of the local cluster (default: the number of CPUs, at most the tasks)',
    )
    parser.add_argument(
        '--scheduler',
        metavar='ADDR',
        help='an existing Dask scheduler (tcp://host:8786) instead of a local cluster; the bags and '
        '--out must be at the same paths on every worker',
    )
    parser.add_argument(
        '--dashboard',
        metavar='HOST:PORT',
        help="serve the local cluster's dashboard here (loopback only; needs bokeh); default none",
    )
    parser.add_argument('--force', action='store_true', help='redo tasks whose results exist')
    parser.add_argument('--baseline', type=Path, metavar='OLD_DIR', help="compare with this batch's results")
    parser.add_argument(
        '--tolerance', type=Path, metavar='FILE.yaml', help='per-metric tolerances for --baseline'
    )
    parser.add_argument('--no-progress', action='store_true', help='no progress bar (stderr)')


def _print_row_error(row: dict[str, Any]) -> None:
    from tqdm import tqdm

    tqdm.write(f'error: bag={row["bag"]} param_set={row["param_set"]}: {row["error"]}', file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    """Run the batch, write the results, apply the gate; print a summary."""
    from mvg_ros.bag import batch
    from mvg_ros.bag.runner import sigterm_as_interrupt
    from mvg_ros.report.batch_html import write_batch_index
    from mvg_ros.ros.up import parse_node_list

    if (args.baseline is None) != (args.tolerance is None):
        raise ParameterError('--baseline and --tolerance go together')
    if args.scheduler is not None and (args.workers is not None or args.dashboard is not None):
        raise ParameterError('--workers and --dashboard apply to the local cluster, not with --scheduler')
    gate_input = None
    if args.baseline is not None:  # read both before any work, so a typo fails fast
        from mvg_ros.bag.batch_gate import check_metric_names, load_tolerances

        gate_input = (batch.read_results(args.baseline), load_tolerances(args.tolerance))
        check_metric_names(gate_input[1], gate_input[0], args.tolerance)
    nodes = parse_node_list(args.nodes)
    grid = batch.load_grid(args.grid) if args.grid else None
    for warning in batch.grid_warnings(grid, nodes, args.grid) if grid else ():
        print(f'batch: warning: {warning}', file=sys.stderr)
    sets = batch.param_sets(grid)
    bags = batch.find_bags(args.bags)
    out: Path = args.out
    tasks = batch.make_tasks(bags, out, nodes, sets, args.params, args.remap)
    workers = args.workers if args.workers is not None else (os.cpu_count() or 1)
    if workers < 1:
        raise ParameterError(f'--workers {workers}: must be >= 1')
    where = (
        f'scheduler {args.scheduler}'
        if args.scheduler
        else f'local cluster of {min(workers, len(tasks))} workers on 127.0.0.1'
    )
    print(
        f'batch: {len(bags)} bags x {len(sets)} parameter sets = {len(tasks)} tasks, '
        f'nodes {",".join(nodes)}, {where}',
        file=sys.stderr,
    )
    start = time.monotonic()
    with sigterm_as_interrupt():  # SIGTERM too closes the cluster (finished tasks keep their results)
        result = batch.run_batch(
            tasks,
            workers=workers,
            scheduler=args.scheduler,
            force=args.force,
            progress=not args.no_progress,
            dashboard=args.dashboard,
            on_error=_print_row_error,
        )
    meta = batch.task_summary(tasks)
    paths = [*batch.write_results(out, result.rows, meta), write_batch_index(out, result.rows, meta)]
    for row in result.errors:
        print(f'error: bag={row["bag"]} param_set={row["param_set"]}: {row["error"]}')
    ok = len(result.rows) - len(result.errors)
    print(
        f'batch done: tasks={len(tasks)} ran={result.ran} skipped={result.skipped} ok={ok} '
        f'errors={len(result.errors)} workers={result.workers} startup_s={result.startup_s:.2f} '
        f'wall_s={time.monotonic() - start:.2f}'
    )
    print('results: ' + ' '.join(str(p) for p in paths))
    if gate_input is None:
        return 1 if result.errors else 0
    from mvg_ros.bag.batch_gate import compare

    gate = compare(gate_input[0], result.rows, gate_input[1])
    for note in gate.notes:
        print(f'gate note: {note}')
    for reg in gate.regressions:
        print(reg.format())
    verdict = 'PASSED' if gate.passed else 'FAILED'
    print(
        f'gate {verdict}: baseline {args.baseline}, rows_compared={gate.rows_compared} '
        f'metrics_compared={gate.compared} regressions={len(gate.regressions)}'
    )
    return 0 if gate.passed else 1
