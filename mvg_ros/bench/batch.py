"""`mvg-ros bench batch`: the same small corpus through `mvg-ros batch`'s tasks on 1 and on 2 workers.

The corpus (``--bags`` synthetic bags, different seeds) is rendered first and not timed. Then,
``--rounds`` times, alternately with 1 and with 2 workers, a fresh LocalCluster (127.0.0.1, no
dashboard) is started and timed (``startup_s``: until every worker is up; ``warmup_s``: every
worker imports rclpy, the runner and the nodes, in parallel), and every task
(:func:`mvg_ros.bag.batch.run_task`: run + eval, results written) is submitted at once;
``tasks_s`` is the time from the first submit to the last result. ``speedup`` =
tasks_s(1 worker) / tasks_s(2 workers) of the same round, the median over the rounds printed;
``speedup_total`` counts start-up and warm-up too.

What bounds the speed-up is printed beside it: ``cpu_util`` (CPU seconds of the worker processes
/ tasks_s: 1.0 = one core busy), ``task_slowdown`` (mean task time on 2 workers / on 1: above 1
the tasks got less CPU each, from each other or from other load), ``balance_bound`` (the best
makespan ratio the measured 1-worker task times allow on 2 workers), ``machine_speedup`` (pure
Python CPU work done per second by 2 workers at once / by one alone, measured on the 2-worker
cluster right after its tasks: the ceiling the machine's current load leaves),
``speedup_if_idle`` (2 x CPU seconds on 1 worker / CPU seconds on 2, capped by the balance
bound: the speed-up if each worker had a core, i.e. the batch's own overhead only) and the load
averages.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from mvg_ros.errors import ParameterError

__all__ = ['add_arguments', 'run']


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of the batch benchmark."""
    parser.add_argument(
        '--bags', type=int, default=6, help='synthetic bags in the corpus (default %(default)s)'
    )
    parser.add_argument('--frames', type=int, default=40, help='frames per bag (default %(default)s)')
    parser.add_argument('--width', type=int, default=320, help='image width px (default %(default)s)')
    parser.add_argument('--height', type=int, default=240, help='image height px (default %(default)s)')
    parser.add_argument('--nodes', default='disparity', help='nodes of each task (default %(default)s)')
    parser.add_argument(
        '--workers', type=int, default=2, help='the larger worker count (default %(default)s)'
    )
    parser.add_argument('--goal', type=float, default=1.6, help='speed-up goal (default %(default)s)')
    parser.add_argument(
        '--rounds', type=int, default=3, help='alternating 1- and 2-worker rounds (default %(default)s)'
    )
    parser.add_argument(
        '--control-s',
        type=float,
        default=1.0,
        help='seconds of each machine_speedup loop (default %(default)s)',
    )
    parser.add_argument('--keep', type=Path, default=None, help='keep corpus and outputs in this directory')


def _warm() -> float:
    """Import what a task imports (in a worker); return the seconds it took."""
    t0 = time.perf_counter()
    import rclpy  # noqa: F401

    import mvg_ros.bag.evaluation  # noqa: F401
    import mvg_ros.bag.runner  # noqa: F401
    from mvg_ros.ros.registry import NODES, load_node_class

    for name in NODES:
        load_node_class(name)
    return time.perf_counter() - t0


def _spin(seconds: float = 1.0) -> float:
    """Pure-Python loop iterations per second over ``seconds`` of wall time (in a worker)."""
    n = 0
    t0 = time.perf_counter()
    end = t0 + seconds
    while True:
        for _ in range(10_000):
            n += 1
        if time.perf_counter() >= end:
            return n / (time.perf_counter() - t0)


def _machine_speedup(client: Any, seconds: float) -> float:
    """Pure CPU work done per second by every worker at once / by one worker alone, right now.

    The ceiling any batch speed-up can reach on this machine under its current load.
    """
    addresses = list(client.scheduler_info(n_workers=-1)['workers'])
    alone = sum(client.run(_spin, seconds, workers=addresses[:1]).values())
    together = sum(client.run(_spin, seconds, workers=addresses).values())
    return together / alone


def _cpu_s(pids: list[int]) -> float:
    import psutil

    total = 0.0
    for pid in pids:
        try:
            t = psutil.Process(pid).cpu_times()
        except psutil.Error:
            continue
        total += t.user + t.system
    return total


def _lpt_makespan(durations: list[float], workers: int) -> float:
    """Makespan of the longest-processing-time-first schedule of ``durations`` on ``workers``."""
    loads = [0.0] * workers
    for d in sorted(durations, reverse=True):
        loads[loads.index(min(loads))] += d
    return max(loads)


def _one(tasks: list[Any], workers: int, control_s: float) -> dict[str, Any]:
    from mvg_ros.bag import batch

    load_before = os.getloadavg()[0]
    t0 = time.monotonic()
    with batch.open_client(workers) as client:
        client.wait_for_workers(workers)
        startup = time.monotonic() - t0
        pids = list(client.run(os.getpid).values())
        t1 = time.monotonic()
        imports = client.run(_warm)
        warmup = time.monotonic() - t1
        cpu0 = _cpu_s(pids)
        t2 = time.monotonic()
        rows = client.gather(client.map(batch.run_task, tasks, pure=False))
        tasks_s = time.monotonic() - t2
        cpu = _cpu_s(pids) - cpu0
        machine = _machine_speedup(client, control_s) if workers > 1 else None
    bad = [r for r in rows if r['status'] != 'ok']
    if bad:
        raise ParameterError(f'bench batch: a task failed: {bad[0]["bag"]}: {bad[0]["error"]}')
    return {
        'workers': workers,
        'startup_s': startup,
        'warmup_s': warmup,
        'import_s': max(imports.values()),
        'tasks_s': tasks_s,
        'total_s': startup + warmup + tasks_s,  # closing the cluster and the control loop not counted
        'task_s': [r['wall_s'] for r in rows],
        'cpu_s': cpu,
        'cpu_util': cpu / tasks_s if tasks_s > 0 else 0.0,
        'machine_speedup': machine,
        'load1_before': load_before,
        'load1_after': os.getloadavg()[0],
    }


def run(args: argparse.Namespace) -> int:
    """Render the corpus, run it on 1 and on ``--workers`` workers, print the figures."""
    from mvg_ros.bag import batch
    from mvg_ros.bag.synth_bag import write_bag
    from mvg_ros.core.synth import SynthConfig
    from mvg_ros.ros.up import parse_node_list

    if args.bags < 1 or args.frames < 2 or args.workers < 2 or args.rounds < 1 or not args.control_s > 0:
        raise ParameterError(
            'bench batch: need --bags >= 1, --frames >= 2, --workers >= 2, --rounds >= 1, --control-s > 0'
        )
    nodes = parse_node_list(args.nodes)
    with tempfile.TemporaryDirectory(prefix='mvg-bench-batch-') as tmp:
        root = args.keep if args.keep is not None else Path(tmp)
        corpus = root / 'corpus'
        corpus.mkdir(parents=True, exist_ok=True)
        t0 = time.monotonic()
        for i in range(args.bags):
            config = SynthConfig(frames=args.frames, width=args.width, height=args.height, seed=10 + i)
            write_bag(corpus / f'bag{i:02d}', config, overwrite=True, progress=False)
        synth_s = time.monotonic() - t0
        bags = batch.find_bags([corpus])
        sets = batch.param_sets(None)
        rounds = []
        for k in range(args.rounds):  # alternate, so a change of the machine's load hits both
            pair = []
            for workers in (1, args.workers):
                tasks = batch.make_tasks(bags, root / f'out{k}_{workers}', nodes, sets)
                pair.append(_one(tasks, workers, args.control_s))
            rounds.append(pair)
    print(
        f'batch corpus: {args.bags} synthetic bags x {args.frames} frames {args.width}x{args.height}, '
        f'nodes {",".join(nodes)} (rendered in {synth_s:.1f} s, not timed); {os.cpu_count()} CPUs'
    )
    figures: dict[str, list[float]] = {k: [] for k in ('speedup', 'total', 'idle', 'slow', 'machine', 'over')}
    for k, (one, many) in enumerate(rounds):
        for r in (one, many):
            print(
                f'round {k + 1} {r["workers"]} worker(s): startup_s={r["startup_s"]:.2f} '
                f'warmup_s={r["warmup_s"]:.2f} tasks_s={r["tasks_s"]:.2f} total_s={r["total_s"]:.2f} '
                f'task_mean_s={statistics.mean(r["task_s"]):.3f} cpu_s={r["cpu_s"]:.2f} '
                f'cpu_util={r["cpu_util"]:.2f} load1_before={r["load1_before"]:.2f} '
                f'load1_after={r["load1_after"]:.2f}'
            )
        balance = sum(one['task_s']) / _lpt_makespan(one['task_s'], args.workers)
        figures['speedup'].append(one['tasks_s'] / many['tasks_s'])
        figures['total'].append(one['total_s'] / many['total_s'])
        figures['idle'].append(min(args.workers * one['cpu_s'] / many['cpu_s'], balance))
        figures['slow'].append(statistics.mean(many['task_s']) / statistics.mean(one['task_s']))
        figures['machine'].append(many['machine_speedup'])
        figures['over'].append(many['startup_s'] + many['warmup_s'])
        print(
            f'round {k + 1}: speedup={figures["speedup"][-1]:.2f} '
            f'machine_speedup={figures["machine"][-1]:.2f} '
            f'task_slowdown={figures["slow"][-1]:.2f} balance_bound={balance:.2f}'
        )
    med = {k: statistics.median(v) for k, v in figures.items()}
    met = med['speedup'] >= args.goal
    print(
        f'batch summary: {args.workers} workers vs 1 on the same tasks, median of {args.rounds} rounds: '
        f'speedup={med["speedup"]:.2f} '
        f'(min {min(figures["speedup"]):.2f}, max {max(figures["speedup"]):.2f}) '
        f'speedup_total={med["total"]:.2f} (start-up and warm-up included) goal={args.goal:g} '
        f'goal_met={str(met).lower()} startup_overhead_s={med["over"]:.2f} task_slowdown={med["slow"]:.2f} '
        f'machine_speedup={med["machine"]:.2f} speedup_if_idle={med["idle"]:.2f} '
        f'load1={os.getloadavg()[0]:.2f}'
    )
    return 0
