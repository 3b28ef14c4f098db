"""Replay a bag with the graph's independent node groups in separate processes (`run --processes`).

Nodes that exchange no topic (the stereo node and the odometry node both read only the bag's
images) run in processes of their own, so two cores work at once with no GIL between the nodes.
The first node's group runs here and records straight into the output bag; every other group
runs in a *worker* process (:mod:`mvg_ros.bag.worker_spawn`). Every process holds a
:class:`mvg_ros.bag.runner.GraphRunner` of its nodes and replays the whole bag in lockstep,
exactly as the one-process run does: every node receives the same messages, in the same order, at
the same sim times. A worker's recorder, instead of writing a bag, sends what it records (topic,
type, sim time, CDR) through a socket, with a marker after each bag message (a *step*). After
each step of its own group this process writes the workers' records of that step, in node order,
so:

- the recording is byte-identical from run to run;
- every topic holds the messages of the one-process run, byte for byte, at the same log times;
  only topics of different processes recorded at one sim instant are grouped by process instead
  of interleaved as the one-process run interleaves them.

Frames are pipelined (a worker goes on to its next steps while this process works on its own)
through bounded queues: nothing is dropped and memory stays flat. Nodes connected by a topic are
found from the processes' publishers and subscriptions once the nodes are built, and such nodes
are put into one process (all of them connected: the one-process run).
"""

from __future__ import annotations

import contextlib
import os
import pickle
import queue
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np

from mvg_ros.bag.io import BagWriteError, BagWriter, bag_topics, check_output_outside
from mvg_ros.bag.runner import (
    CLOCK_TOPIC,
    EXCLUDED_TOPICS,
    LOCKSTEP_PARAMETERS,
    GraphRunner,
    RunSummary,
    _camera_info_override,
    sigterm_as_interrupt,
)
from mvg_ros.bag.worker_spawn import discard_spares, spawn
from mvg_ros.errors import BagError, MvgError
from mvg_ros.ros.graph_check import NodeFacts, graph_warnings
from mvg_ros.ros.memory import keep_big_buffers
from mvg_ros.topics import NAMESPACE

__all__ = ['run_bag_processes', 'node_groups']

#: topics every process has of its own; they connect no nodes
_LOCAL_TOPICS = EXCLUDED_TOPICS | {CLOCK_TOPIC, '/diagnostics', '/tf', '/tf_static'}
_QUEUE_ITEMS = 16  # items (records, step markers) a worker may send ahead of what is written
_STOP_WAIT_S = 30.0  # after an interrupt: how long the workers may take to finish their step


class _PipeSink:
    """Stands in for the BagWriter of a worker's recorder: sends each record to the parent."""

    def __init__(self, conn: Any) -> None:
        self._conn = conn
        self._lock = threading.Lock()

    def write_raw(self, topic: str, msgtype: str, data: bytes | memoryview, stamp_ns: int) -> None:
        with self._lock:
            self._conn.send(('rec', topic, msgtype, int(stamp_ns)))
            self._conn.send_bytes(data)


def _build_runner(writer: Any, names: list[str], options: dict[str, Any]) -> GraphRunner:
    """A GraphRunner of ``names`` as run_bag builds it (TF off until :meth:`GraphRunner.set_tf`)."""
    return GraphRunner(
        writer,
        names,
        {topic: msgtype for topic, (msgtype, _) in options['types_counts'].items()},
        options['params_file'],
        options['namespace'],
        options['remaps'],
        {**(options['extra_parameters'] or {}), **LOCKSTEP_PARAMETERS},
        options['delivery_timeout_s'],
        warn=lambda text: print(text, file=sys.stderr),
        exclude=options['exclude'],
        tf=False,
    )


def _facts(runner: GraphRunner) -> list[NodeFacts]:
    """The runner's nodes as plain data (topics, parameters): what a worker reports."""
    return [NodeFacts.of(node) for node in runner.graph_nodes]


def _topics(facts: Sequence[NodeFacts]) -> tuple[set[str], set[str]]:
    """(topics the nodes of one process publish, topics they subscribe to)."""
    return set().union(*(f.published for f in facts)), set().union(*(f.subscribed for f in facts))


def _report(runner: GraphRunner) -> dict[str, Any]:
    """What a runner's part of the summary holds (see :func:`_summarise`)."""
    assert runner.graph is not None
    silent, status = runner.node_report()
    return {
        'skipped': list(runner.unfed),
        'unsubscribed': runner.unsubscribed(),
        'missing': runner.missing(),
        'lost': dict(runner.graph.lost),
        'silent': silent,
        'node_status': status,
        'topics': _topics(_facts(runner)),  # again at the end: a node may have subscribed late
    }


def _worker(conn: Any, names: list[str], bag: str, options: dict[str, Any]) -> None:
    """One worker process: build ``names``, report their topics, replay when told (see module doc).

    The parent may send ``('stop',)`` at any time: the replay ends after the current step.
    """
    runner: GraphRunner | None = None
    try:
        keep_big_buffers()
        runner = _build_runner(_PipeSink(conn), names, options)
        conn.send(('ready', _facts(runner)))
        command = conn.recv()
        if command[0] != 'go':
            return
        runner.set_tf(command[1])

        def step_done(from_bag: bool) -> bool:
            conn.send(('step', from_bag))
            return not conn.poll()  # anything from the parent now is its stop

        replace = _camera_info_override(options['camera_info'], options['types_counts'])
        stopped = runner.replay(bag, replace, options['tail_s'], {}, step_done)
        conn.send(('done', {**_report(runner), 'interrupted': stopped}))
    except BaseException as exc:  # to the parent, which raises it
        with contextlib.suppress(OSError):  # the parent gone: nothing to tell
            conn.send(('error', _portable(exc)))
    finally:
        if runner is not None:
            runner.close()
        conn.close()


def _portable(exc: BaseException) -> BaseException:
    """``exc`` if it survives pickling both ways (the parent raises it as it is), else its text."""
    try:
        pickle.loads(pickle.dumps(exc))
    except Exception:
        return RuntimeError(f'{type(exc).__name__}: {exc}')
    return exc


class WorkerEnded(MvgError):
    """A worker process of `run --processes` ended without a result (killed, crashed)."""


def node_groups(topics: Sequence[tuple[set[str], set[str]]]) -> list[list[int]]:
    """Indices of nodes connected by a topic, grouped (connected components, in first-index order).

    ``topics[i]``: (topics node i publishes, topics it subscribes to). Topics every process has of
    its own (``/clock``, ``/diagnostics``, ``/tf``, ...) connect nothing.
    """
    parent = list(range(len(topics)))

    def root(i: int) -> int:
        while parent[i] != i:
            i = parent[i]
        return i

    for i, (published, _) in enumerate(topics):
        for j, (_, subscribed) in enumerate(topics):
            if i != j and (published & subscribed) - _LOCAL_TOPICS:
                parent[max(root(i), root(j))] = min(root(i), root(j))
    groups: dict[int, list[int]] = {}
    for i in range(len(topics)):
        groups.setdefault(root(i), []).append(i)
    return list(groups.values())


class _Worker:
    """A worker process, its socket, and a thread moving what it sends into a bounded queue.

    The worker is ``python -m mvg_ros.bag.process_run FD`` (not multiprocessing's spawn, which
    re-runs the caller's main script): it gets its nodes, the bag and the options through the socket.
    """

    def __init__(self, names: list[str], bag: str, options: dict[str, Any]) -> None:
        self.names = names
        self.process, ours = spawn(names)
        self.conn = Connection(ours.detach())
        self._sock = socket.socket(fileno=os.dup(self.conn.fileno()))  # the same stream, for payloads
        self.conn.send((list(sys.path), names, bag, options))  # sys.path: nodes given as module:Class
        self.items: queue.Queue[tuple[Any, ...]] = queue.Queue(maxsize=_QUEUE_ITEMS)
        self.finished: dict[str, Any] | None = None
        self.abandoned = False  # it did not finish in the time given after an interrupt
        self._discard = threading.Event()  # ending: what still arrives is dropped
        self._reader: threading.Thread | None = None

    def receive(self) -> tuple[Any, ...]:
        """The next message from the worker before the replay starts; EOF as an error."""
        try:
            return self.conn.recv()  # type: ignore[no-any-return]
        except (EOFError, OSError):
            return ('eof',)

    def start_reading(self) -> None:
        def read() -> None:
            while True:
                try:
                    item = self.conn.recv()
                    if item[0] == 'rec':
                        item = (*item, self._payload())
                except (EOFError, OSError):
                    item = ('eof',)
                except Exception as exc:  # e.g. an exception that pickled but does not unpickle
                    item = ('error', WorkerEnded(f'{self._what()} sent what cannot be read: {exc}'))
                if not self._discard.is_set():
                    self.items.put(item)
                if item[0] in ('done', 'error', 'eof'):
                    return

        self._reader = threading.Thread(target=read, name=f'read {",".join(self.names)}', daemon=True)
        self._reader.start()

    def _payload(self) -> memoryview:
        """The next message's bytes (Connection's framing), read straight into one buffer.

        ``Connection.recv_bytes`` copies a cloud of several MB three times on the way; this, once.
        """
        (size,) = struct.unpack('!i', self._read_into(memoryview(bytearray(4))))
        if size == -1:  # Connection's framing of 2 GiB and more
            (size,) = struct.unpack('!Q', self._read_into(memoryview(bytearray(8))))
        return self._read_into(memoryview(np.empty(size, np.uint8)).cast('B'))

    def _read_into(self, view: memoryview) -> memoryview:
        done = 0
        while done < len(view):
            n = self._sock.recv_into(view[done:])
            if n == 0:
                raise EOFError
            done += n
        return view

    def _what(self) -> str:
        return f'mvg-ros run --processes: the process of {", ".join(self.names)} (pid {self.process.pid})'

    def ended_error(self) -> WorkerEnded:
        """The error of a worker gone without a result (its socket closed); not a bag error: the bag stays."""
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.process.wait(timeout=5.0)
        return WorkerEnded(f'{self._what()} ended without a result (exit code {self.process.returncode})')

    def stop(self) -> None:
        """Ask the worker to end its replay after the current step."""
        with contextlib.suppress(OSError, ValueError):
            self.conn.send(('stop',))

    def end(self) -> None:
        """Stop the worker, drop what it still sends, reap it (killed if it does not end by itself).

        Workers ignore SIGINT and SIGTERM (their parent ends them), hence the kill.
        """
        self._discard.set()
        self.stop()
        with contextlib.suppress(queue.Empty):  # a reader blocked on a full queue goes on (and drops)
            while True:
                self.items.get_nowait()
        try:
            self.process.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
        if self._reader is not None:
            self._reader.join(timeout=5.0)
        self.conn.close()
        self._sock.close()


def _wait_ready(workers: list[_Worker]) -> list[list[NodeFacts]]:
    """Each worker's nodes once built (their facts); a worker's start-up error is raised here."""
    reports = []
    for worker in workers:
        report = worker.receive()
        if report[0] == 'error':
            raise report[1]
        if report[0] != 'ready':
            raise worker.ended_error()
        reports.append(report[1])
    return reports


def run_bag_processes(
    bag: str | Path,
    out_bag: str | Path,
    nodes: str | Sequence[str],
    params_file: str | Path | None = None,
    namespace: str = NAMESPACE,
    remaps: Sequence[str] = (),
    progress: bool = True,
    extra_parameters: Mapping[str, Any] | None = None,
    overwrite: bool = False,
    storage: str = 'mcap',
    delivery_timeout_s: float = 2.0,
    exclude: Sequence[str] = (),
    tail_s: float = 1.0,
    tf: bool | None = None,
    compress: bool = False,
    camera_info: str | None = None,
) -> RunSummary:
    """:func:`mvg_ros.bag.runner.run_bag` with the independent node groups in processes of their own.

    The arguments are run_bag's. The first node's group runs in this
    process (it records straight into the bag: put the node with the big outputs, the stereo
    node, first), every other group in a worker process. Nodes connected by a topic share a
    process; when all are, the run is run_bag's own. The output bag is closed and readable after an
    error, SIGINT or SIGTERM (KeyboardInterrupt re-raised after closing); a node's exception in a
    worker is raised here.
    """
    from mvg_ros.bag.runner import run_bag
    from mvg_ros.ros.up import parse_node_list

    names = parse_node_list(nodes)
    check_output_outside(out_bag, bag, what='--out')
    types_counts = bag_topics(bag)
    replace = _camera_info_override(camera_info, types_counts)  # a bad --camera-info file: its error now
    options = dict(
        types_counts=types_counts,
        params_file=None if params_file is None else str(params_file),
        namespace=namespace,
        remaps=list(remaps),
        extra_parameters=dict(extra_parameters or {}),
        delivery_timeout_s=delivery_timeout_s,
        exclude=list(exclude),
        tail_s=tail_s,
        camera_info=camera_info,
    )
    writer_options = dict(storage=storage, keep_partial=True, overwrite=overwrite, compress=compress)
    groups = [[name] for name in names]
    summary = RunSummary(str(bag), str(out_bag), list(names))
    start = time.monotonic()
    try:
        while True:
            if len(groups) == 1:
                return run_bag(
                    bag, out_bag, list(names), params_file, namespace, remaps, progress, extra_parameters,
                    overwrite, storage, delivery_timeout_s, exclude, tail_s, tf, compress, camera_info,
                )  # fmt: skip
            joined = _run_groups(groups, str(bag), replace, options, writer_options, tf, progress, summary)
            if joined is None:
                break
            text = ' / '.join(','.join(group) for group in joined if len(group) > 1)
            print(f'mvg-ros run: --processes: {text} exchange topics: one process for them', file=sys.stderr)
            groups = joined
    finally:
        discard_spares()  # prestarted workers of nodes that share a process
        summary.wall_s = time.monotonic() - start
        if summary.interrupted:  # with or without --no-progress: what was done so far
            print(summary.format(), file=sys.stderr)
    return summary


def _run_groups(
    groups: list[list[str]],
    bag: str,
    replace: Callable[[str, bytes], bytes],
    options: dict[str, Any],
    writer_options: dict[str, Any],
    tf: bool | None,
    progress: bool,
    summary: RunSummary,
) -> list[list[str]] | None:
    """The run with ``groups[0]`` here and a worker per other group, filling ``summary``.

    Returns None when done, or the groups to run instead when nodes of two groups exchange a topic
    (nothing is recorded then: the bag is not created). ``replace``: what the bag's messages are
    fed as (``--camera-info``).
    """
    from tqdm import tqdm

    keep_big_buffers()
    workers = [_Worker(names, bag, options) for names in groups[1:]]  # they start while we build ours
    local: GraphRunner | None = None
    bar = None
    replayed = False  # the summary is this attempt's only if it replayed
    try:
        with sigterm_as_interrupt(), BagWriter(summary.out_bag, **writer_options) as writer:
            try:
                local = _build_runner(writer, groups[0], options)
                reports = _wait_ready(workers)
            except BaseException:
                writer.abort()  # the graph never started (bad --params, node, remap): leave no empty bag
                raise
            facts = [_facts(local), *reports]  # per process
            topics = [_topics(process) for process in facts]
            components = node_groups(topics)
            if len(components) < len(groups):
                writer.abort()
                return [[name for i in component for name in groups[i]] for component in components]
            # a params-file entry or remap is unused only if no process's nodes use it
            every_node = [node for process in facts for node in process]
            summary.warnings = graph_warnings(every_node, options['params_file'], options['remaps'])
            for text in summary.warnings:
                print(f'mvg-ros run: warning: {text}', file=sys.stderr)
            published = [pub for pub, _ in topics]
            odometry = [
                i for i, topics in enumerate(published) if any(t.rsplit('/', 1)[-1] == 'odom' for t in topics)
            ]
            tf_group = odometry[0] if odometry else (0 if tf else None)
            local.set_tf(tf if tf_group == 0 else False)
            for i, worker in enumerate(workers, start=1):
                worker.conn.send(('go', tf if i == tf_group else False))
                worker.start_reading()
            total = sum(options['types_counts'][t][1] for t in local.fed)
            bar = tqdm(
                total=total, unit='msg', desc='run', file=sys.stderr, disable=not progress, leave=False
            )

            def step_done(from_bag: bool) -> bool:
                _merge(workers, writer, once=True)
                if from_bag:
                    bar.update()
                return True

            replayed = True
            try:
                local.replay(bag, replace, options['tail_s'], summary.messages_in, step_done)
                _merge(workers, writer)
            except KeyboardInterrupt:
                summary.interrupted = True
                for worker in workers:
                    worker.stop()
                _merge(workers, writer, deadline=time.monotonic() + _STOP_WAIT_S)
                raise
            except BaseException as exc:
                for worker in workers:
                    worker.stop()
                if isinstance(exc, BagError) and not isinstance(exc, BagWriteError):
                    writer.abort()  # unreadable input (a corrupted message): no output bag, as run_bag
                raise
            finally:
                summary.messages_out = dict(writer.counts)
    finally:
        if bar is not None:
            bar.close()
        for worker in workers:
            worker.end()
        if local is not None:
            if replayed and local.graph is not None:
                parts = [{**_report(local), 'interrupted': False}] + [w.finished for w in workers]
                _summarise(summary, parts, options['types_counts'])
            local.close()
    return None


def _merge(workers: list[_Worker], writer: Any, once: bool = False, deadline: float | None = None) -> None:
    """Write the workers' records step by step, each step's in worker order, until all are done.

    ``once``: one step only. ``deadline`` (after an interrupt): stop waiting then, keeping what
    was written.
    """
    while not all(w.finished is not None or w.abandoned for w in workers):
        for worker in workers:
            if worker.finished is not None or worker.abandoned:
                continue
            while True:
                try:
                    timeout = None if deadline is None else max(0.0, deadline - time.monotonic())
                    item = worker.items.get(timeout=timeout)
                except queue.Empty:  # only with a deadline: give up on this one, write the others'
                    worker.abandoned = True
                    break
                kind = item[0]
                if kind == 'rec':
                    writer.write_raw(item[1], item[2], item[4], item[3])
                elif kind == 'step':
                    break
                elif kind == 'done':
                    worker.finished = item[1]
                    break
                elif kind == 'error':
                    raise item[1]
                else:
                    raise worker.ended_error()
        if once:
            return


def _summarise(
    summary: RunSummary, parts: list[dict[str, Any] | None], types_counts: Mapping[str, tuple[str, int]]
) -> None:
    """The run's summary from its parts, this process's first (each fed the whole bag to its nodes)."""
    done = [part for part in parts if part is not None]
    summary.skipped = {t: types_counts[t][1] for t in done[0]['skipped']}
    summary.unsubscribed = sorted(set.intersection(*(set(p['unsubscribed']) for p in done)))
    summary.missing = sorted(set().union(*(p['missing'] for p in done)))
    for part in done:
        for topic, n in part['lost'].items():
            summary.lost[topic] = summary.lost.get(topic, 0) + n
        summary.silent += part['silent']
        summary.node_status.update(part['node_status'])
    summary.interrupted = summary.interrupted or any(p['interrupted'] for p in done)
    if len(done) == len(parts) and len(node_groups([p['topics'] for p in done])) < len(done):
        summary.warnings.append(
            "--processes: nodes of different processes subscribed to each other's topics after the "
            'start (a lazy subscription): those inputs were not delivered; run without --processes'
        )


def _worker_main(fd: int, modules: Sequence[str]) -> None:
    """Entry point of a worker process: the socket ``fd`` from the parent (see :class:`_Worker`).

    ``modules`` (the node modules it will likely run) are imported first, while the parent may
    still be starting; one that fails to import is left for the run to report.
    """
    # the parent ends a worker (worker_spawn starts it with these ignored already; here for a start
    # outside the main thread): Ctrl-C or SIGTERM to the process group reach the parent, which records
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    import importlib

    import rclpy  # noqa: F401  (imported now, while the parent starts)

    for module in modules:
        with contextlib.suppress(Exception):
            importlib.import_module(module)
    conn = Connection(fd)
    try:
        path, names, bag, options = conn.recv()
    except EOFError:  # a prestarted worker no run took
        return
    sys.path[:] = path
    _worker(conn, names, bag, options)


if __name__ == '__main__':
    _worker_main(int(sys.argv[1]), sys.argv[2:])
