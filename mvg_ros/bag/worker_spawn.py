"""Start the worker interpreters of `mvg-ros run --processes` (:mod:`mvg_ros.bag.process_run`).

A worker is ``python -m mvg_ros.bag.process_run FD MODULE...``: it imports the runner and the
node modules named, then waits on the socket ``FD`` for its nodes, the bag and the options. Its
start-up (an interpreter importing rclpy, OpenCV, rosbags, GTSAM: most of a second) is what a
short replay pays for the second core, so `mvg-ros run` starts the workers it will need with
:func:`prestart` as soon as its options are parsed: they import while this process does. This
module imports nothing heavy, so that start comes first.
"""

from __future__ import annotations

import atexit
import contextlib
import signal
import socket
import subprocess
import sys
import threading
from collections.abc import Iterable, Iterator

__all__ = ['prestart', 'spawn', 'discard_spares']

_spares: list[tuple[subprocess.Popen[bytes], socket.socket]] = []


@contextlib.contextmanager
def _signals_ignored() -> Iterator[None]:
    """SIGINT and SIGTERM ignored while a worker starts: it inherits that, from its first instruction on.

    A worker is ended by its parent (a stop, or its socket closing), so Ctrl-C to the process group
    or a SIGTERM to all of it reaches the parent only, which closes the bag with everything the
    workers recorded. (Outside the main thread the worker ignores them itself, once started.)
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.signal(sig, signal.SIG_IGN) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _start(modules: Iterable[str]) -> tuple[subprocess.Popen[bytes], socket.socket]:
    ours, theirs = socket.socketpair()
    with _signals_ignored():
        process = subprocess.Popen(
            [sys.executable, '-m', 'mvg_ros.bag.process_run', str(theirs.fileno()), *modules],
            pass_fds=[theirs.fileno()],
        )
    theirs.close()
    return process, ours


def _modules(names: Iterable[str]) -> list[str]:
    """The modules of the nodes ``names`` (those that name no node are left for the run to refuse)."""
    from mvg_ros.errors import ParameterError
    from mvg_ros.ros.registry import resolve

    modules = []
    for name in names:
        with contextlib.suppress(ParameterError):
            modules.append(resolve(name).split(':', 1)[0])
    return modules


def prestart(names: Iterable[str]) -> None:
    """Start one worker per node name (each preloading that node's module); :func:`spawn` hands them out.

    Workers not handed out end with :func:`discard_spares` (at the latest when this process exits).
    """
    for module in _modules(names):
        _spares.append(_start([module]))


def spawn(names: Iterable[str]) -> tuple[subprocess.Popen[bytes], socket.socket]:
    """A worker for the nodes ``names`` (a prestarted one if any): (process, this side of its socket)."""
    return _spares.pop(0) if _spares else _start(_modules(names))


def discard_spares() -> None:
    """End the prestarted workers no run took (they exit when their socket closes)."""
    while _spares:
        process, sock = _spares.pop()
        sock.close()
        try:
            process.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


atexit.register(discard_spares)
