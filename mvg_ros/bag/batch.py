"""Regression runs over many bags on Dask distributed: one task per (bag, parameter set).

Each task replays one bag through the nodes with :func:`mvg_ros.bag.runner.run_bag` (lockstep,
one private rclpy context with DDS discovery OFF, its own ``ROS_DOMAIN_ID``) and evaluates the
output against the bag's own ground truth with the library of `mvg-ros eval`
(:func:`mvg_ros.bag.evaluation.evaluate`, :func:`~mvg_ros.bag.evaluation.trajectory_report`). Its
outputs go to ``OUT/<bag>/<param-set>/``: ``out/`` (the output bag), ``eval.json`` (eval's full
reports) and, written last, ``result.json`` (the result row and the task's fingerprint), so a
task whose ``result.json`` exists with the same fingerprint is done and is not run again.

The cluster is a :class:`distributed.LocalCluster` of worker processes bound to 127.0.0.1
(one thread each, no dashboard unless asked) or an existing scheduler. The client process
never creates a ROS context; only the workers do, one task at a time each.
"""

from __future__ import annotations

import csv
import hashlib
import itertools
import json
import math
import os
import re
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from mvg_ros.errors import MvgError, ParameterError
from mvg_ros.suggest import did_you_mean

__all__ = [
    'BASE_COLUMNS',
    'OPTIMIZED_PREFIX',
    'ParamSet',
    'Task',
    'BatchResult',
    'find_bags',
    'bag_names',
    'load_grid',
    'grid_warnings',
    'param_sets',
    'make_tasks',
    'metrics_from_reports',
    'run_task',
    'open_client',
    'run_batch',
    'write_results',
    'read_results',
]

#: the first columns of results.csv / results.json rows; the metrics follow
BASE_COLUMNS = ('bag', 'param_set', 'status', 'error', 'wall_s')
#: the odometry node's estimate (plain eval keys) and its backend's (keys prefixed OPTIMIZED_PREFIX)
ODOM_TOPIC = '/stereo/odom'
OPTIMIZED_PREFIX = 'optimized_'
#: report sections whose numeric values are metrics (all under eval's own key names)
METRIC_SECTIONS = ('trajectory', 'essential', 'disparity')
#: numeric report values that are settings echoed back, not measurements
SETTING_KEYS = frozenset({'tolerance_ms', 'rpe_delta_m', 'essential_min_step_m'})
DEFAULT_PARAM_SET = 'default'
BAG_SUFFIXES = ('.mcap', '.db3', '.bag')
#: each task's ROS_DOMAIN_ID: DOMAIN_BASE + task index % DOMAIN_SPAN (102..231: above the test
#: suite's 1..101 and the robot default 0, below Fast DDS's port-mapping limit 232)
DOMAIN_BASE = 102
DOMAIN_SPAN = 130
RESULT_FILE = 'result.json'
EVAL_FILE = 'eval.json'
OUTPUT_BAG = 'out'
_NAME_UNSAFE = re.compile(r'[^A-Za-z0-9._=,+-]')
_MAX_NAME = 120


# ------------------------------------------------------------------------------------ the corpus


def _is_bag(path: Path) -> bool:
    return (path.is_dir() and (path / 'metadata.yaml').is_file()) or (
        path.is_file() and path.suffix in BAG_SUFFIXES
    )


def find_bags(paths: Iterable[str | Path]) -> list[Path]:
    """Bags named by ``paths``, absolute, sorted per argument, without duplicates.

    Each path is a bag (rosbag2 directory, .mcap, .db3, .bag) or a directory searched
    recursively for bags (not inside a bag directory).
    """
    found: dict[Path, None] = {}
    for arg in paths:
        path = Path(arg)
        if not path.exists():
            raise MvgError(f'{path}: no such bag or directory')
        if _is_bag(path):
            found[path.resolve()] = None
            continue
        if not path.is_dir():
            raise MvgError(
                f'{path}: not a bag (rosbag2 directory, {", ".join(BAG_SUFFIXES)}) nor a directory'
            )
        inside: list[Path] = []
        for root, dirs, files in os.walk(path):
            base = Path(root)
            bag_dirs = [d for d in dirs if _is_bag(base / d)]
            inside += [base / d for d in bag_dirs]
            dirs[:] = sorted(d for d in dirs if d not in bag_dirs and not d.startswith('.'))
            inside += [base / f for f in files if Path(f).suffix in BAG_SUFFIXES]
        if not inside:
            raise MvgError(
                f'{path}: no bag in this directory (rosbag2 directories, {", ".join(BAG_SUFFIXES)})'
            )
        for bag in sorted(inside):
            found[bag.resolve()] = None
    return list(found)


def _safe(text: str) -> str:
    return _NAME_UNSAFE.sub('_', text).strip('.') or '_'


def bag_names(bags: Sequence[Path]) -> list[str]:
    """A unique directory name per bag: its name without suffix.

    Parent folders are prepended (``robotA_run1``) only where names collide.
    """
    depth = [0] * len(bags)

    def name(i: int) -> str:
        bag = bags[i]
        parts = [bag.stem if bag.suffix in BAG_SUFFIXES and not bag.is_dir() else bag.name]
        parent = bag.parent
        for _ in range(depth[i]):
            parts.insert(0, parent.name or '_')
            parent = parent.parent
        return _safe('_'.join(parts))

    while True:
        names = [name(i) for i in range(len(bags))]
        seen: dict[str, list[int]] = {}
        for i, n in enumerate(names):
            seen.setdefault(n, []).append(i)
        clashes = [ix for ix in seen.values() if len(ix) > 1]
        if not clashes:
            return names
        grew = False
        for ix in clashes:
            for i in ix:
                if depth[i] < len(bags[i].parents) - 1:
                    depth[i] += 1
                    grew = True
        if not grew:  # same path twice is removed by find_bags; this is a last resort
            for ix in clashes:
                for k, i in enumerate(ix[1:], start=2):
                    bags_i = names[i]
                    names[i] = f'{bags_i}-{k}'
            return names


# ------------------------------------------------------------------------------- parameter sets


@dataclass(frozen=True)
class ParamSet:
    """One point of the grid: its directory / row name and the ROS parameters given to every node."""

    name: str
    values: Mapping[str, Any] = field(default_factory=dict)


def _value_text(value: Any) -> str:
    return value if isinstance(value, str) else json.dumps(value, separators=(',', ':'))


def load_grid(path: str | Path) -> dict[str, list[Any]]:
    """``{parameter: [values]}`` from a YAML mapping of parameter names to lists (a scalar = one value)."""
    import yaml

    path = Path(path)
    if not path.is_file():
        raise ParameterError(f'--grid {path}: no such file')
    try:
        content = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ParameterError(f'--grid {path}: not valid YAML: {" ".join(str(exc).split())}') from exc
    if not isinstance(content, dict) or not content:
        raise ParameterError(f'--grid {path}: expected a mapping of parameter names to lists of values')
    grid: dict[str, list[Any]] = {}
    for name, values in content.items():
        if not isinstance(name, str) or not re.fullmatch(r'[A-Za-z_][A-Za-z0-9_.:/]*', name):
            raise ParameterError(f'--grid {path}: {name!r} is not a ROS parameter name')
        values = values if isinstance(values, list) else [values]
        if not values:
            raise ParameterError(f'--grid {path}: parameter {name} has an empty list of values')
        for v in values:
            if v is None or isinstance(v, dict):
                raise ParameterError(
                    f'--grid {path}: parameter {name}: value {v!r} is not a ROS parameter value'
                )
        if len({json.dumps(v) for v in values}) != len(values):
            raise ParameterError(f'--grid {path}: parameter {name} lists a value twice: {values}')
        grid[name] = values
    return grid


def grid_warnings(grid: Mapping[str, Sequence[Any]], nodes: Sequence[str], path: str | Path) -> list[str]:
    """One line per ``--grid`` parameter that no node of ``nodes`` (run names) declares.

    Such a parameter would be given to every node and used by none: each of its values would run
    the same graph. ``use_sim_time`` (every node's) is accepted.
    """
    from mvg_ros.ros.params import node_param_specs
    from mvg_ros.ros.registry import load_node_class

    declared = {'use_sim_time'}
    for name in nodes:
        declared |= set(node_param_specs(load_node_class(name)))
    return [
        f'--grid {path}: parameter {param!r} is declared by no node of --nodes {",".join(nodes)}: '
        f'its values would all run the same graph{did_you_mean(param, declared)}'
        for param in grid
        if param not in declared
    ]


def param_sets(grid: Mapping[str, Sequence[Any]] | None) -> list[ParamSet]:
    """The cross product of ``grid`` (keys in order), each named ``name=value,name=value``.

    Without a grid: one set named ``default`` with no parameters.
    """
    if not grid:
        return [ParamSet(DEFAULT_PARAM_SET, {})]
    names = list(grid)
    sets = []
    for combo in itertools.product(*(grid[n] for n in names)):
        values = dict(zip(names, combo, strict=True))
        label = _safe(','.join(f'{n}={_value_text(v)}' for n, v in values.items()))
        if len(label) > _MAX_NAME:
            digest = hashlib.sha1(label.encode()).hexdigest()[:10]
            label = f'{label[: _MAX_NAME - 11]}-{digest}'
        sets.append(ParamSet(label, values))
    if len({s.name for s in sets}) != len(sets):
        sets = [ParamSet(f'{i:03d}_{s.name}', s.values) for i, s in enumerate(sets)]
    return sets


# ----------------------------------------------------------------------------------------- tasks


@dataclass(frozen=True)
class Task:
    """Everything a worker needs for one (bag, parameter set); picklable, paths absolute."""

    index: int
    bag: str
    bag_name: str
    param_set: str
    params: Mapping[str, Any]
    task_dir: str
    nodes: tuple[str, ...]
    params_file: str | None
    remaps: tuple[str, ...]
    fingerprint: Mapping[str, Any]

    @property
    def domain_id(self) -> int:
        """The ROS_DOMAIN_ID this task's graph runs in."""
        return DOMAIN_BASE + self.index % DOMAIN_SPAN


def _bag_stat(bag: Path) -> list[list[Any]]:
    files = sorted(f for f in bag.rglob('*') if f.is_file()) if bag.is_dir() else [bag]
    return [
        [str(f.relative_to(bag) if bag.is_dir() else f.name), f.stat().st_size, f.stat().st_mtime_ns]
        for f in files
    ]


def _fingerprint(
    bag: Path, nodes: Sequence[str], ps: ParamSet, params_sha1: str | None, remaps: Sequence[str]
) -> dict[str, Any]:
    """What decides a task's result apart from the code.

    The bag's files (name, size, mtime), the nodes, the parameter set, the parameter file's
    content and the remappings.
    """
    return {
        'bag_files': _bag_stat(bag),
        'nodes': list(nodes),
        'params': json.loads(json.dumps(dict(ps.values))),
        'params_file_sha1': params_sha1,
        'remaps': list(remaps),
    }


def make_tasks(
    bags: Sequence[Path],
    out_dir: Path,
    nodes: Sequence[str],
    sets: Sequence[ParamSet],
    params_file: str | Path | None = None,
    remaps: Sequence[str] = (),
) -> list[Task]:
    """One task per (bag, parameter set), bag-major, each with its output directory and fingerprint."""
    params_sha1 = None
    if params_file is not None:
        pf = Path(params_file)
        if not pf.is_file():
            raise ParameterError(f'--params {pf}: no such file')
        params_sha1 = hashlib.sha1(pf.read_bytes()).hexdigest()
        params_file = str(pf.resolve())
    names = bag_names(bags)
    tasks: list[Task] = []
    for bag, name in zip(bags, names, strict=True):
        for ps in sets:
            tasks.append(
                Task(
                    index=len(tasks),
                    bag=str(bag),
                    bag_name=name,
                    param_set=ps.name,
                    params=dict(ps.values),
                    task_dir=str((out_dir / name / ps.name).resolve()),
                    nodes=tuple(nodes),
                    params_file=None if params_file is None else str(params_file),
                    remaps=tuple(remaps),
                    fingerprint=_fingerprint(bag, nodes, ps, params_sha1, remaps),
                )
            )
    return tasks


def existing_row(task: Task) -> dict[str, Any] | None:
    """The stored row of a finished task with the same fingerprint, else None."""
    path = Path(task.task_dir) / RESULT_FILE
    try:
        stored = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(stored, dict) or stored.get('fingerprint') != json.loads(json.dumps(task.fingerprint)):
        return None
    row = stored.get('row')
    return row if isinstance(row, dict) else None


# ---------------------------------------------------------------------------------------- metrics


def _numeric(section: Mapping[str, Any]) -> dict[str, Any]:
    """The numeric values of an eval report section (settings, text, lists left out)."""
    out: dict[str, Any] = {}
    for key, value in section.items():
        if key in SETTING_KEYS or isinstance(value, bool):
            continue
        if isinstance(value, (int, float)) or value is None:  # None: NaN after a JSON round trip
            out[key] = value
    return out


def metrics_from_reports(
    report: Mapping[str, Any], optimized: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """One flat dict of metrics under `mvg-ros eval`'s key names.

    ``report``: :func:`mvg_ros.bag.evaluation.evaluate`'s dict (trajectory of /stereo/odom or the
    bag's only trajectory topic, essential, disparity); ``optimized``: the trajectory section of
    /stereo/odom_optimized, whose keys get the prefix ``optimized_`` (``optimized_ate_rmse_m``).
    """
    metrics: dict[str, Any] = {}
    for name in METRIC_SECTIONS:
        for key, value in _numeric(report.get(name, {})).items():
            if key in metrics:
                raise MvgError(f'eval key {key} appears in two report sections')
            metrics[key] = value
    if optimized is not None:
        metrics.update({OPTIMIZED_PREFIX + k: v for k, v in _numeric(optimized).items()})
    return metrics


# ----------------------------------------------------------------------------- the task (worker)

#: one ROS graph per worker process at a time: the runner and this module set environment
#: variables around context creation, and rclpy graphs in threads of one process share one GIL
_GRAPH_LOCK = threading.Lock()


@contextmanager
def _ros_isolation(domain_id: int) -> Iterator[None]:
    """ROS_DOMAIN_ID = domain_id, no static peers, discovery on loopback; restored afterwards.

    The runner turns discovery OFF while it creates its context.
    """
    keys = ('ROS_DOMAIN_ID', 'ROS_STATIC_PEERS', 'ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_LOCALHOST_ONLY')
    old = {k: os.environ.get(k) for k in keys}
    os.environ['ROS_DOMAIN_ID'] = str(domain_id)
    os.environ.pop('ROS_STATIC_PEERS', None)
    os.environ.pop('ROS_LOCALHOST_ONLY', None)  # deprecated; would conflict with the range variable
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _one_line(exc: BaseException) -> str:
    text = ' '.join(str(exc).split())
    return text if isinstance(exc, MvgError) and text else f'{type(exc).__name__}: {text}'


def evaluate_output(out_bag: Path, gt_bag: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """(metrics, reports) of one output bag against its input bag's ground truth.

    Evaluated as `mvg-ros eval OUT --gt BAG --topic /stereo/odom` (without ``--topic`` when the
    odometry node did not run) and, when present, `... --topic /stereo/odom_optimized`.
    """
    from mvg_ros.bag.evaluation import EvalOptions, evaluate, optimized_twin, trajectory_report
    from mvg_ros.bag.io import bag_topics

    topics = bag_topics(out_bag)
    main_topic = ODOM_TOPIC if ODOM_TOPIC in topics else None
    report = evaluate(out_bag, EvalOptions(gt=Path(gt_bag), topic=main_topic), timing=False)
    reports: dict[str, Any] = {'eval': report}
    optimized = None
    twin = optimized_twin(topics, main_topic) if main_topic is not None else None
    if twin is not None:
        optimized = trajectory_report(out_bag, twin, EvalOptions(gt=Path(gt_bag)))
        reports['optimized_trajectory'] = optimized
    return metrics_from_reports(report, optimized), reports


def _write_json(path: Path, value: Any) -> None:
    """Write strict JSON (NaN -> null) atomically: a reader sees the old file or the whole new one."""
    from mvg_ros.jsonout import json_text

    tmp = path.with_name(f'.{path.name}.{os.getpid()}.tmp')
    tmp.write_text(json_text(value) + '\n')
    os.replace(tmp, path)


def run_task(task: Task) -> dict[str, Any]:
    """Run and evaluate one (bag, parameter set); never raises for a bad bag: the row says why.

    Runs in a Dask worker. Writes ``out/``, ``eval.json`` and then ``result.json`` into the
    task's directory and returns the row (bag, param_set, status, error, wall_s, metrics...).
    """
    import socket

    start = time.monotonic()
    task_dir = Path(task.task_dir)
    row: dict[str, Any] = {'bag': task.bag_name, 'param_set': task.param_set, 'status': 'ok', 'error': ''}
    metrics: dict[str, Any] = {}
    reports: dict[str, Any] = {}
    info: dict[str, Any] = {'domain_id': task.domain_id, 'worker': f'{socket.gethostname()}:{os.getpid()}'}
    with _GRAPH_LOCK:
        try:
            task_dir.mkdir(parents=True, exist_ok=True)
            (task_dir / RESULT_FILE).unlink(missing_ok=True)
            from mvg_ros.bag.runner import run_bag

            with _ros_isolation(task.domain_id):
                summary = run_bag(
                    task.bag,
                    task_dir / OUTPUT_BAG,
                    list(task.nodes),
                    params_file=task.params_file,
                    remaps=task.remaps,
                    progress=False,
                    extra_parameters=dict(task.params),
                    overwrite=True,
                )
            info['run'] = {
                'messages_in': summary.total_in,
                'messages_out': sum(summary.messages_out.values()),
                'lost': sum(summary.lost.values()),
                'missing': summary.missing,
                'run_s': summary.wall_s,
            }
            try:
                metrics, reports = evaluate_output(task_dir / OUTPUT_BAG, task.bag)
            except MvgError as exc:
                if summary.missing:
                    raise MvgError(
                        f'{_one_line(exc)} (the nodes subscribe to topics neither the bag nor a node '
                        f'publishes: {", ".join(summary.missing)})'
                    ) from exc
                raise
        except Exception as exc:  # a bad bag, a node refusing a parameter, a bug: one row, not the batch
            row.update(status='error', error=_one_line(exc))
            metrics = {}
    row['wall_s'] = time.monotonic() - start
    row.update(metrics)
    try:
        if reports:
            _write_json(task_dir / EVAL_FILE, reports)
        _write_json(
            task_dir / RESULT_FILE,
            {
                'row': row,
                'params': dict(task.params),
                'bag_path': task.bag,
                'fingerprint': task.fingerprint,
                **info,
            },
        )
    except OSError as exc:
        row.update(status='error', error=_one_line(exc))
    return json.loads(_json_roundtrip(row))


def _json_roundtrip(value: Any) -> str:
    from mvg_ros.jsonout import json_text

    return json_text(value)


# --------------------------------------------------------------------------------------- cluster


#: seconds to reach a --scheduler and read its greeting, and Client's connect timeout
SCHEDULER_TIMEOUT_S = 10.0


def probe_dask_scheduler(address: str, timeout_s: float) -> None:
    """MvgError (one line) unless a Dask scheduler answers at ``tcp://host:port`` within ``timeout_s``.

    A Dask comm greets a new connection at once with its handshake: an 8-byte little-endian
    length, then msgpack frames naming ``compression``. Anything else (an SSH banner, an HTTP
    error, silence) would make ``distributed.Client`` wait without end or read a garbage length
    (a MemoryError of exabytes), so it is refused here. Other schemes (tls://) are left to Client.
    """
    import socket
    import struct

    scheme, _, location = address.rpartition('://')
    if scheme not in ('', 'tcp'):
        return
    host, _, port = location.rpartition(':')
    host = host.strip('[]')
    if not port.isdigit():
        raise ParameterError(
            f'--scheduler {address}: give tcp://HOST:PORT (the Dask scheduler, port 8786 by default)'
        )
    deadline = time.monotonic() + timeout_s
    what = f'--scheduler {address}'
    try:  # a connect that times out (a host that drops the request) is an OSError too
        sock = socket.create_connection((host, int(port)), timeout=timeout_s)
    except OSError as exc:
        raise MvgError(f'{what}: cannot connect: {_one_line(exc)}') from exc
    data = b''  # the greeting: its 8-byte length, then up to 4 KiB of what it announces
    with sock:
        while len(data) < 8 or len(data) < 8 + min(struct.unpack('<Q', data[:8])[0], 4096):
            left = deadline - time.monotonic()
            if left <= 0:
                break
            sock.settimeout(left)
            try:
                chunk = sock.recv(4096)
            except TimeoutError:
                break
            except OSError as exc:  # reset by the peer
                raise MvgError(f'{what}: {_one_line(exc)} while reading its greeting') from exc
            if not chunk:
                break
            data += chunk
    if len(data) >= 8 and struct.unpack('<Q', data[:8])[0] < 65536 and b'compression' in data:
        return
    seen = f'it sent {data[:24]!r}' if data else f'it sent nothing within {timeout_s:g} s'
    raise MvgError(
        f'{what}: not a Dask scheduler ({seen}); start one with `dask scheduler` or leave --scheduler out'
    )


@contextmanager
def open_client(workers: int, scheduler: str | None = None, dashboard: str | None = None) -> Iterator[Any]:
    """A distributed Client of ``scheduler`` (``tcp://host:8786``) or of a new LocalCluster.

    The LocalCluster has ``workers`` single-threaded worker processes on 127.0.0.1 and a
    dashboard only at ``dashboard``, which must be a loopback ``host:port``.
    """
    import logging

    import dask
    from distributed import Client, LocalCluster

    if scheduler is not None:
        probe_dask_scheduler(scheduler, SCHEDULER_TIMEOUT_S)
        try:
            client = Client(scheduler, timeout=f'{SCHEDULER_TIMEOUT_S}s')
        except (OSError, ValueError, MemoryError, TimeoutError) as exc:
            raise MvgError(f'--scheduler {scheduler}: cannot connect: {_one_line(exc)}') from exc
        try:
            yield client
        finally:
            client.close()
        return
    if workers < 1:
        raise ParameterError(f'--workers {workers}: must be >= 1')
    if dashboard is not None:
        host = dashboard.rsplit(':', 1)[0] if ':' in dashboard else ''
        if host not in ('127.0.0.1', 'localhost', '[::1]'):
            raise ParameterError(f'--dashboard {dashboard}: give a loopback address, e.g. 127.0.0.1:8787')
        try:
            import bokeh  # noqa: F401
        except ImportError as exc:
            raise MvgError('--dashboard needs the bokeh package (not in requirements.txt)') from exc
    # Scheduler and workers always start an HTTP server; with dashboard_address=None the
    # scheduler's is port 8787 on 127.0.0.1 serving info / JSON / metrics pages. Without
    # --dashboard: no routes, a free port, the dashboard off.
    quiet: dict[str, Any] = {}
    no_routes: dict[str, Any] = {}
    if dashboard is None:
        quiet = {'dashboard': False, 'dashboard_address': '127.0.0.1:0'}
        no_routes = {'distributed.scheduler.http.routes': [], 'distributed.worker.http.routes': []}
    with dask.config.set(no_routes):
        cluster = LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            host='127.0.0.1',
            dashboard_address=dashboard,
            silence_logs=logging.ERROR,
            scheduler_kwargs=quiet,
        )
    try:
        client = Client(cluster)
        try:
            yield client
        finally:
            client.close()
    finally:
        cluster.close()


# ------------------------------------------------------------------------------------------ batch


@dataclass
class BatchResult:
    """Rows in task order and what happened: tasks run, skipped, failed; times."""

    rows: list[dict[str, Any]]
    ran: int = 0
    skipped: int = 0
    workers: int = 0
    startup_s: float = 0.0  # cluster start (or connect) until the workers are up
    tasks_s: float = 0.0  # first submit until the last result
    wall_s: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def errors(self) -> list[dict[str, Any]]:
        """Rows with status error."""
        return [r for r in self.rows if r['status'] != 'ok']


def run_batch(
    tasks: Sequence[Task],
    workers: int = 2,
    scheduler: str | None = None,
    force: bool = False,
    progress: bool = True,
    dashboard: str | None = None,
    on_error: Callable[[dict[str, Any]], None] | None = None,
) -> BatchResult:
    """Run every task not done yet (all with ``force``) on Dask; return every task's row.

    A task that raises or whose worker dies is an error row; the others go on.
    """
    from tqdm import tqdm

    start = time.monotonic()
    rows: list[dict[str, Any] | None] = [None if force else existing_row(t) for t in tasks]
    todo = [t for t, r in zip(tasks, rows, strict=True) if r is None]
    result = BatchResult(rows=[], skipped=len(tasks) - len(todo))
    if todo:
        from distributed import as_completed

        t0 = time.monotonic()
        with open_client(min(workers, len(todo)), scheduler, dashboard) as client:
            if scheduler is None:
                client.wait_for_workers(min(workers, len(todo)))
            info = client.scheduler_info(n_workers=-1)['workers']
            result.workers = len(info)
            threaded = sorted(a for a, w in info.items() if w.get('nthreads', 1) > 1)
            if threaded:
                print(
                    f'batch: note: {len(threaded)} workers have several threads; each runs one ROS graph '
                    'at a time (start workers with --nthreads 1 and more processes)',
                    file=sys.stderr,
                )
            result.startup_s = time.monotonic() - t0
            t1 = time.monotonic()
            futures = {
                client.submit(
                    run_task, t, key=f'mvg-batch-{t.index}-{t.bag_name}-{t.param_set}', pure=False
                ): t
                for t in todo
            }
            bar = tqdm(total=len(todo), unit='task', desc='batch', file=sys.stderr, disable=not progress)
            try:
                for future in as_completed(futures):
                    task = futures[future]
                    try:
                        row = future.result()
                    except Exception as exc:  # the worker died (KilledWorker) or the task could not run
                        row = {
                            'bag': task.bag_name,
                            'param_set': task.param_set,
                            'status': 'error',
                            'error': _one_line(exc),
                            'wall_s': math.nan,
                        }
                    rows[task.index] = row
                    if row['status'] != 'ok' and on_error is not None:
                        on_error(row)
                    bar.update()
            finally:
                bar.close()
                for f in futures:
                    f.cancel()
            result.tasks_s = time.monotonic() - t1
        result.ran = len(todo)
    result.rows = [r for r in rows if r is not None]
    result.wall_s = time.monotonic() - start
    return result


# ---------------------------------------------------------------------------------------- results


def metric_columns(rows: Iterable[Mapping[str, Any]]) -> list[str]:
    """Every metric key of the rows, in order of first appearance."""
    cols: dict[str, None] = {}
    for row in rows:
        for key in row:
            if key not in BASE_COLUMNS:
                cols[key] = None
    return list(cols)


def _csv_value(value: Any) -> str:
    if value is None:
        return 'nan'  # a metric that was NaN (null in JSON)
    if isinstance(value, float):
        return repr(value)  # shortest text that reads back to the same float
    return str(value)


def write_results(out_dir: Path, rows: Sequence[Mapping[str, Any]], meta: Mapping[str, Any]) -> list[Path]:
    """results.csv and results.json in ``out_dir``; returns their paths.

    CSV: one row per task, columns bag, param_set, status, error, wall_s, then every metric (empty
    when a task has no such metric, ``nan`` when it was NaN). JSON: ``{"columns", "rows", ...meta}``.
    The command also writes index.html (:func:`mvg_ros.report.batch_html.write_batch_index`).
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    metrics = metric_columns(rows)
    columns = list(BASE_COLUMNS) + metrics
    csv_path = out_dir / 'results.csv'
    tmp = csv_path.with_name('.results.csv.tmp')
    with tmp.open('w', newline='') as fh:
        writer = csv.writer(fh)
        writer.writerow(columns)
        for row in rows:
            writer.writerow(['' if c not in row else _csv_value(row[c]) for c in columns])
    os.replace(tmp, csv_path)
    json_path = out_dir / 'results.json'
    _write_json(json_path, {**meta, 'columns': columns, 'rows': [dict(r) for r in rows]})
    return [csv_path, json_path]


def read_results(path: Path) -> list[dict[str, Any]]:
    """The rows of a batch directory's results.json (or of that file)."""
    file = path / 'results.json' if path.is_dir() else path
    try:
        content = json.loads(file.read_text())
    except OSError as exc:
        raise MvgError(f'{file}: cannot read batch results: {exc.strerror}') from exc
    except ValueError as exc:
        raise MvgError(f'{file}: not JSON: {exc}') from exc
    rows = content.get('rows') if isinstance(content, dict) else None
    if not isinstance(rows, list) or not all(isinstance(r, dict) and 'bag' in r for r in rows):
        raise MvgError(f'{file}: not mvg-ros batch results (no "rows" list)')
    return rows


def task_summary(tasks: Sequence[Task]) -> dict[str, Any]:
    """What results.json records about the batch besides its rows."""
    first = tasks[0] if tasks else None
    return {
        'nodes': list(first.nodes) if first else [],
        'params_file': first.params_file if first else None,
        'remaps': list(first.remaps) if first else [],
        'param_sets': {t.param_set: dict(t.params) for t in tasks},
        'bags': {t.bag_name: t.bag for t in tasks},
    }


def task_as_dict(task: Task) -> dict[str, Any]:
    """A task as plain data (for logs and tests)."""
    return asdict(task)
