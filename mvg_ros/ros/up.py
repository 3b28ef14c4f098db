"""Start chosen nodes live in one process, each on an executor and thread of its own (`mvg-ros up`).

This is what an isolated component container does: every node shares one process and one rclpy
context, each node's callbacks run on a SingleThreadedExecutor spun in a thread of its own (with
``--threads 1``: one executor for all, in the main thread), and SIGINT / SIGTERM shut everything
down cleanly. One MultiThreadedExecutor for all nodes lost frames live: its main thread rebuilds the
wait set in Python after every callback and wakes on every other entity, taking the GIL from the
callback doing the work (measured: live KITTI at 1x, 29-47 of 51 odom with it, 51 with one
executor per node).
:func:`create_nodes` is also how the bag runner instantiates its nodes, so `mvg-ros up` and
`mvg-ros run` start a node with exactly the same namespace, remappings and parameters.
The command itself (options, ``--foxglove``) is :mod:`mvg_ros.up_cli`, a layer above: it gives
:func:`serve` the Foxglove bridge as an ``attach`` hook, so this module never imports mvg_ros.viz.
"""

from __future__ import annotations

import argparse
import json
import re
import signal
import sys
import threading
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from mvg_ros.errors import ParameterError
from mvg_ros.ros.node_main import spin_until, stop_on_signals
from mvg_ros.topics import NAMESPACE

__all__ = [
    'DEFAULT_NODES',
    'parse_node_list',
    'node_cli_args',
    'create_nodes',
    'check_namespace',
    'add_node_arguments',
    'serve',
    'Attach',
]

DEFAULT_NODES = 'disparity,point_cloud'
_REMAP = re.compile(r'^[^:=\s]+(:[^:=\s]+)?:=\S+$')


def parse_node_list(nodes: str | Iterable[str]) -> list[str]:
    """``'a,b'`` or ``['a', 'b']`` -> ``['a', 'b']``; ParameterError if empty, unknown or named twice.

    Names stay as given (short, console-script or ``module:Class``); two names of the same node
    class (``stereo,stereo_node``) are refused.
    """
    from mvg_ros.ros.registry import resolve

    names = [n.strip() for n in (nodes.split(',') if isinstance(nodes, str) else nodes) if n.strip()]
    if not names:
        raise ParameterError(f'--nodes: no node named in {nodes!r}')
    seen: dict[str, str] = {}
    for name in names:
        target = resolve(name)
        if target in seen:
            listed = ','.join(names)
            raise ParameterError(
                f'--nodes {listed}: {name!r} names the same node as {seen[target]!r} ({target}); '
                'give each node once'
            )
        seen[target] = name
    return names


def node_cli_args(
    params_file: str | Path | None = None,
    remaps: Sequence[str] = (),
    extra_parameters: Mapping[str, Any] | None = None,
    use_sim_time: bool = False,
) -> list[str]:
    """The ``cli_args`` of every node: ``--ros-args -r from:=to ... --params-file F -p k:=v``.

    Later arguments win in rcl, so ``extra_parameters`` and ``use_sim_time`` override the file.
    """
    args = ['--ros-args']
    for remap in remaps:
        if not _REMAP.match(remap):
            raise ParameterError(f'--remap {remap!r}: expected from:=to (or node:from:=to)')
        args += ['-r', remap]
    if params_file is not None:
        args += ['--params-file', str(_check_params_file(Path(params_file)))]
    for name, value in (extra_parameters or {}).items():
        args += ['-p', f'{name}:={json.dumps(value)}']  # JSON scalars/lists are valid YAML
    if use_sim_time:
        args += ['-p', 'use_sim_time:=true']
    return args


def _check_params_file(path: Path) -> Path:
    import yaml

    if not path.is_file():
        raise ParameterError(f'--params {path}: no such file')
    try:
        content = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ParameterError(f'--params {path}: not valid YAML: {" ".join(str(exc).split())}') from exc
    if not isinstance(content, dict):
        raise ParameterError(
            f'--params {path}: expected a mapping of node names, got {type(content).__name__}'
        )
    return path.resolve()


def check_namespace(namespace: str) -> None:
    """ParameterError (one line) unless ``namespace`` is a valid ROS namespace (relative ones get a '/')."""
    from rclpy.exceptions import InvalidNamespaceException
    from rclpy.validate_namespace import validate_namespace

    full = namespace if namespace.startswith('/') else f'/{namespace}'
    if full == '/':
        return
    try:
        validate_namespace(full)
    except InvalidNamespaceException as exc:
        reason = str(exc).splitlines()[0].removeprefix('Invalid namespace: ').rstrip(':')
        raise ParameterError(f'--namespace {namespace!r}: {reason}') from exc


def create_nodes(
    names: Iterable[str],
    context: Any,
    namespace: str = NAMESPACE,
    params_file: str | Path | None = None,
    remaps: Sequence[str] = (),
    extra_parameters: Mapping[str, Any] | None = None,
    use_sim_time: bool = False,
) -> list[Any]:
    """Instantiate registry / ``module:Class`` nodes in ``context``; destroy them all on failure."""
    from rclpy.exceptions import NameValidationException, ParameterException
    from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

    from mvg_ros.ros.params import rcl_error_text, without_c_source
    from mvg_ros.ros.registry import load_node_class

    names = list(names)
    check_namespace(namespace)
    classes = [load_node_class(name) for name in names]  # fail before creating anything
    cli_args = node_cli_args(params_file, remaps, extra_parameters, use_sim_time)
    nodes: list[Any] = []
    try:
        for name, cls in zip(names, classes, strict=True):
            try:
                nodes.append(cls(context=context, namespace=namespace, cli_args=cli_args))
            except (_rclpy.RCLError, TypeError, ParameterException, NameValidationException) as exc:
                if (text := rcl_error_text(exc, cls)) is not None:  # a -p / --params value rcl refused
                    raise ParameterError(f'node {name!r}: {text}') from exc
                why = without_c_source(str(exc))
                raise ParameterError(f'node {name!r}: cannot start with {" ".join(cli_args)}: {why}') from exc
    except BaseException:
        for node in nodes:
            node.destroy_node()
        raise
    return nodes


#: node parameters of ``--reliable`` (as ``mvg-ros run --live --reliable`` gives its in-process nodes)
RELIABLE_PARAMETERS = {
    'input_qos_reliability': 'reliable',
    'input_qos_history': 'keep_all',
    'output_qos_history': 'keep_all',
}


def flow_report(nodes: Sequence[Any], statuses: Any) -> list[str]:
    """Lines for the stop summary: per node what it received, dropped and published, and the losses.

    Inputs are compared with what a live player sent (its ``/mvg_ros_bag_player`` status on
    ``/diagnostics``, :mod:`mvg_ros.ros.flow`), when one was seen.
    """
    from mvg_ros.ros.flow import PLAYER_STATUS, flow_of, format_losses, losses, sent_of

    flows = [flow_of(node.flow_status()) for node in nodes if callable(getattr(node, 'flow_status', None))]
    player = statuses.latest.get(PLAYER_STATUS)
    sent = sent_of(player) if player is not None else {}
    lines = []
    for f in flows:
        received = ', '.join(
            f'{t}={n}' + (f' (sent {sent[t]})' if t in sent else '') for t, n in sorted(f.received.items())
        )
        published = ', '.join(f'{t}={n}' for t, n in sorted(f.published.items()))
        lines.append(f'{f.name}: received {received or "nothing"}; published {published or "nothing"}')
    lost = losses(sent, flows, {}, ())
    source = 'against the live player\'s sent counts' if player is not None else 'no live player seen'
    lines.append(f'lost {format_losses(lost)} ({source}; per topic and edge also in /diagnostics)')
    return lines


def add_node_arguments(parser: argparse.ArgumentParser) -> None:
    """The node options of `mvg-ros up` (its command module, :mod:`mvg_ros.up_cli`, adds the rest)."""
    parser.add_argument('--nodes', default=DEFAULT_NODES, help=f'comma-separated (default {DEFAULT_NODES})')
    parser.add_argument('--params', metavar='FILE.yaml', help='ROS 2 parameter file for the nodes')
    parser.add_argument('--namespace', default=NAMESPACE, help='namespace of the nodes (default %(default)s)')
    parser.add_argument('--remap', action='append', default=[], metavar='FROM:=TO', help='topic remapping')
    parser.add_argument('--use-sim-time', action='store_true', help='nodes follow /clock')
    parser.add_argument('--threads', type=int, default=None,
                        help='1: every node on one executor in the main thread (default: a thread per node)')
    parser.add_argument(
        '--reliable',
        action='store_true',
        help='reliable keep-all QoS on the nodes\' inputs and outputs (with mvg-ros run --live --reliable: '
        'nothing is dropped in DDS)',
    )


_FACTS_PREFIX = 'mvg-ros up: facts '  # serve(report_facts=True) -> serve_processes

#: ``attach(context, nodes) -> (node or None, close)``: something more to serve the running graph
#: (the command layer's Foxglove bridge); its node spins on the main executor, close() runs at the stop
Attach = Callable[[Any, Sequence[Any]], tuple[Any, Callable[[], None]]]


def serve(
    nodes: str | Iterable[str],
    namespace: str = NAMESPACE,
    params_file: str | Path | None = None,
    remaps: Sequence[str] = (),
    use_sim_time: bool = False,
    threads: int | None = None,
    reliable: bool = False,
    attach: Attach | None = None,
    report_facts: bool = False,
) -> int:
    """Start the nodes and spin until SIGINT / SIGTERM; return 0 on a clean shutdown.

    ``threads=1``: every node on one executor in the main thread (default: an executor and thread
    per node); ``reliable``: :data:`RELIABLE_PARAMETERS`; ``attach``: see :data:`Attach`;
    ``report_facts``: instead of the params-file and remap warnings, one line ``mvg-ros up: facts
    JSON`` of the nodes' :class:`~mvg_ros.ros.graph_check.NodeFacts` (for :func:`serve_processes`,
    which warns for the whole graph).
    """
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    from mvg_ros.ros.dds import default_to_loopback
    from mvg_ros.ros.memory import keep_big_buffers
    from mvg_ros.ros.registry import load_node_class

    names = parse_node_list(nodes)
    for name in names:  # bad names / files fail before any DDS participant exists
        load_node_class(name)
    node_cli_args(params_file, remaps)
    check_namespace(namespace)
    if threads is not None and threads < 1:
        raise ParameterError(f'--threads {threads}: must be >= 1')
    default_to_loopback()
    keep_big_buffers()  # mvg_ros/ros/memory.py
    with stop_on_signals() as stop:
        context = rclpy.Context()
        rclpy.init(args=[], context=context, signal_handler_options=SignalHandlerOptions.NO)
        started: list[Any] = []
        executor = None
        node_executors: list[tuple[Any, str]] = []  # (a node's own executor, the node's name)
        close_attached: Callable[[], None] | None = None
        try:
            from mvg_ros.ros.flow import StatusListener

            qos_parameters = RELIABLE_PARAMETERS if reliable else None
            started = create_nodes(
                names, context, namespace, params_file, remaps, qos_parameters, use_sim_time
            )
            monitor = rclpy.create_node('mvg_ros_up_monitor', context=context)
            started.append(monitor)
            statuses = StatusListener(monitor)
            from mvg_ros.ros.graph_check import NodeFacts, graph_warnings

            if report_facts:
                facts = [NodeFacts.of(node).to_json() for node in started[:-1]]
                print(f'{_FACTS_PREFIX}{json.dumps(facts)}', file=sys.stderr, flush=True)
            else:
                for text in graph_warnings(started[:-1], params_file, remaps):  # entries no node uses
                    print(f'mvg-ros up: warning: {text}', file=sys.stderr, flush=True)
            # the monitor and what is attached; with --threads 1 every node
            executor = SingleThreadedExecutor(context=context)
            executor.add_node(monitor)
            for node in started[:-1]:
                if threads == 1:
                    executor.add_node(node)
                else:
                    own = SingleThreadedExecutor(context=context)
                    own.add_node(node)
                    node_executors.append((own, node.get_name()))
            if attach is not None:
                extra, close_attached = attach(context, started[:-1])
                if extra is not None:
                    executor.add_node(extra)
            listing = ', '.join(node.get_fully_qualified_name() for node in started[:-1])
            print(f'mvg-ros up: running {listing} (Ctrl-C to stop)', file=sys.stderr, flush=True)
            spinners = [
                threading.Thread(target=spin_until, args=(own, stop), name=f'spin {name}', daemon=True)
                for own, name in node_executors
            ]
            for thread in spinners:
                thread.start()
            spin_until(executor, stop)
            stop.set()
            for thread in spinners:
                thread.join(timeout=5.0)
            for line in flow_report(started[:-1], statuses):
                print(f'mvg-ros up: {line}', file=sys.stderr, flush=True)
        finally:
            stop.set()
            for own, _ in node_executors:
                own.shutdown(timeout_sec=2.0)
            if executor is not None:
                executor.shutdown(timeout_sec=2.0)
            if close_attached is not None:
                close_attached()
            for node in started:
                node.destroy_node()
            context.try_shutdown()
    print('mvg-ros up: stopped', file=sys.stderr, flush=True)
    return 0


def serve_processes(
    nodes: str | Iterable[str],
    namespace: str = NAMESPACE,
    params_file: str | Path | None = None,
    remaps: Sequence[str] = (),
    use_sim_time: bool = False,
    reliable: bool = False,
) -> int:
    """Each node in a process of its own (``mvg-ros up --nodes NAME``, as a launch file starts them).

    The processes share DDS; their output is relayed line by line. The params-file entries and
    remaps no node of any process uses are warned about once, from the facts each process reports
    (``up --report-facts``). When all are running, one line says so. SIGINT / SIGTERM stop every
    process (Ctrl-C reaches them directly; on SIGTERM each gets a SIGINT); a process that ends with
    an error stops the others. Returns 0 when all stopped cleanly, else 1.
    """
    import subprocess

    from mvg_ros.ros.graph_check import NodeFacts, graph_warnings
    from mvg_ros.ros.registry import load_node_class

    names = parse_node_list(nodes)
    for name in names:  # bad names / files fail here, once, before any process starts
        load_node_class(name)
    node_cli_args(params_file, remaps)
    check_namespace(namespace)
    common = ['--namespace', namespace, *(f'--remap={r}' for r in remaps)]
    common += ['--params', str(params_file)] if params_file is not None else []
    common += ['--use-sim-time'] if use_sim_time else []
    common += ['--reliable'] if reliable else []
    common += ['--report-facts']
    facts: list[list[NodeFacts]] = [[] for _ in names]
    running: list[threading.Event] = [threading.Event() for _ in names]
    lock = threading.Lock()
    children: list[subprocess.Popen[str]] = []
    relays: list[threading.Thread] = []

    def relay(i: int, child: subprocess.Popen[str]) -> None:
        assert child.stderr is not None
        for line in child.stderr:
            if line.startswith(_FACTS_PREFIX):
                facts[i] = [NodeFacts.from_json(f) for f in json.loads(line[len(_FACTS_PREFIX) :])]
                continue
            with lock:
                sys.stderr.write(line)
                sys.stderr.flush()
            if line.startswith('mvg-ros up: running '):
                running[i].set()
        running[i].set()  # ended before running: it says why above

    with stop_on_signals() as stop:
        try:
            for i, name in enumerate(names):
                child = subprocess.Popen(
                    [sys.executable, '-m', 'mvg_ros.cli', 'up', '--nodes', name, *common],
                    stderr=subprocess.PIPE,
                    text=True,
                )
                children.append(child)
                relays.append(threading.Thread(target=relay, args=(i, child), name=f'relay {name}'))
                relays[-1].daemon = True
                relays[-1].start()
            announced = False
            while not stop.is_set():
                codes = [(n, c.poll()) for n, c in zip(names, children, strict=True)]
                ended = [(n, code) for n, code in codes if code is not None]
                if ended:  # a node process stopped by itself: stop the graph
                    failed = [f'{name} (exit code {code})' for name, code in ended if code != 0]
                    if failed:
                        print(f'mvg-ros up: the process of {", ".join(failed)} ended; stopping the others',
                              file=sys.stderr, flush=True)  # fmt: skip
                    break
                if not announced and all(event.is_set() for event in running):
                    announced = True
                    for text in graph_warnings([f for part in facts for f in part], params_file, remaps):
                        print(f'mvg-ros up: warning: {text}', file=sys.stderr, flush=True)
                    pids = ', '.join(f'{name} {c.pid}' for name, c in zip(names, children, strict=True))
                    print(
                        f'mvg-ros up: {len(children)} processes running ({pids})', file=sys.stderr, flush=True
                    )
                stop.wait(0.1)
        finally:
            stopping = stop.is_set()
            for child in children:  # Ctrl-C reached them too; SIGTERM or a failed process did not
                if child.poll() is None:
                    child.send_signal(signal.SIGINT)
            for child in children:
                try:
                    child.wait(timeout=20.0)
                except subprocess.TimeoutExpired:
                    child.kill()
                    child.wait()
            for thread in relays:  # their last lines (flow report, 'stopped') before this returns
                thread.join(timeout=5.0)
    # a child interrupted once more while it stopped exits 130: still a clean stop
    clean = {0, 128 + signal.SIGINT} if stopping else {0}
    return 0 if len(children) == len(names) and all(c.returncode in clean for c in children) else 1
