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
import socket
import subprocess
import sys
from collections.abc import Iterable

__all__ = ['prestart', 'spawn', 'discard_spares']

_spares: list[tuple[subprocess.Popen[bytes], socket.socket]] = []


def _start(modules: Iterable[str]) -> tuple[subprocess.Popen[bytes], socket.socket]:
    ours, theirs = socket.socketpair()
    process = subprocess.Popen(
        [sys.executable, '-m', 'mvg_ros.bag.process_run', str(theirs.fileno()), *modules],
        pass_fds=[theirs.fileno()],
    )
    theirs.close()
    return process, ours


def prestart(names: Iterable[str]) -> None:
    """Start one worker per node name (each preloading that node's module); :func:`spawn` hands them out.

    Names that are not nodes are left for the run to refuse; workers not handed out end with
    :func:`discard_spares` (at the latest when this process exits).
    """
    from mvg_ros.ros.registry import resolve

    for name in names:
        try:
            module = resolve(name).split(':', 1)[0]
        except Exception:  # the run names the error
            continue
        _spares.append(_start([module]))


def spawn(modules: Iterable[str] = ()) -> tuple[subprocess.Popen[bytes], socket.socket]:
    """A worker (a prestarted one if any): (process, this side of its socket)."""
    return _spares.pop(0) if _spares else _start(modules)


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
