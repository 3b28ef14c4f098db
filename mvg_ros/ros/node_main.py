"""The ``main()`` of every node console script (``ros2 run mvg_ros <node>``), Jazzy style.

:func:`spin_node` keeps DDS on loopback unless the user chose otherwise, builds the node, spins
it until SIGINT, SIGTERM or an external shutdown, and always destroys the node and shuts rclpy
down (GUIDE §2.8). SIGINT and SIGTERM set an event checked every 0.1 s (:func:`stop_on_signals`)
instead of going through rclpy's own handlers: with those, an executor blocked in its wait set
sometimes missed the shutdown and the process never exited (seen in the multi-process tests,
about 1 run in 20). A node that cannot be built because of bad input (an MvgError, e.g. a
parameter out of range) or whose ``--ros-args`` rclpy refuses (e.g. an unreadable
``--params-file``) prints one line and the process exits 1.
"""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions

from mvg_ros.errors import MvgError
from mvg_ros.ros.dds import default_to_loopback
from mvg_ros.ros.memory import keep_big_buffers
from mvg_ros.ros.params import rcl_error_text, without_c_source

__all__ = ['spin_node', 'spin_until', 'stop_on_signals', 'node_help', 'config_path']


@contextmanager
def stop_on_signals() -> Iterator[threading.Event]:
    """Within the block SIGINT and SIGTERM set the returned event (main thread only).

    Used instead of rclpy's own handlers: with those, an executor blocked in its wait set
    sometimes missed the shutdown and never returned (seen in the multi-process tests);
    spinning with a short timeout and checking this event always ends.
    """
    stop = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return
    previous = {
        sig: signal.signal(sig, lambda signum, frame: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)
    }
    try:
        yield stop
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def spin_until(executor: Any, stop: threading.Event, period_s: float = 0.1) -> None:
    """Spin ``executor`` until ``stop`` is set or its context shuts down (checked every period_s)."""
    try:
        while not stop.is_set() and executor.context.ok():
            executor.spin_once(timeout_sec=period_s)
    except ExternalShutdownException:
        pass


def config_path(name: str) -> Path:
    """Absolute path of the package's config file ``name`` (``disparity_node.yaml``) as found at run time.

    Running from a source checkout (``package.xml`` two levels above this package): its
    ``config/``; else the package's share directory (the ament index, then ``sys.prefix/share``,
    where ``pip install`` puts it). A file found nowhere gives the ``sys.prefix`` path.
    """
    checkout = Path(__file__).resolve().parents[2]
    candidates = [checkout / 'config' / name] if (checkout / 'package.xml').is_file() else []
    try:
        from ament_index_python.packages import get_package_share_directory

        candidates.append(Path(get_package_share_directory('mvg_ros')) / 'config' / name)
    except (ImportError, LookupError, OSError, ValueError):  # not in the ament index (or no index)
        pass
    installed = Path(sys.prefix) / 'share' / 'mvg_ros' / 'config' / name
    return next((p.absolute() for p in candidates if p.is_file()), installed.absolute())


def node_help(node_cls: Any, script: str) -> str:
    """The ``--help`` text of a node's console script (printed without starting anything)."""
    doc = (node_cls.__doc__ or '').strip().split('\n\n')[0]
    config = config_path(f'{script}.yaml')
    where = str(config) if config.is_file() else f'{config} (not installed)'
    return (
        f'usage: {script} [--ros-args [-r __ns:=/stereo] [-r FROM:=TO ...] [-p NAME:=VALUE ...] '
        f'[--params-file FILE.yaml]]\n\n'
        f'{" ".join(doc.split())}\n\n'
        f'A ROS 2 node ({node_cls.__module__}.{node_cls.__name__}): runs until SIGINT or SIGTERM.\n'
        f'Parameters, each with its default, range and description: {where}\n'
        f'In one process with other nodes: mvg-ros up --nodes ...; over a bag: mvg-ros run BAG --nodes ...'
    )


@contextmanager
def _quiet_rcl_logger(argv: list[str]) -> Iterator[None]:
    """Within the block the ``rcl`` logger logs only FATAL (unless ``--log-level rcl:=...`` is given)."""
    from rclpy.logging import LoggingSeverity, get_logger_level, set_logger_level

    if any(a.startswith('rcl:=') for a in argv):
        yield
        return
    set_logger_level('rcl', LoggingSeverity.FATAL)
    try:
        yield
    finally:
        if get_logger_level('rcl') == LoggingSeverity.FATAL:
            set_logger_level('rcl', LoggingSeverity.UNSET)


def spin_node(node_cls: Any, args: list[str] | None = None, **node_kwargs: Any) -> int:
    """Run one node until SIGINT / SIGTERM / external shutdown; return 0 (exit 1 on MvgError).

    ``args`` is the full argv (``sys.argv`` when None), so ``--ros-args -p x:=1 -r a:=b
    --params-file f.yaml`` work as with any ROS node; ``node_kwargs`` go to the node class.
    """
    from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

    argv = sys.argv if args is None else args
    user_args = argv[1 : argv.index('--ros-args')] if '--ros-args' in argv else argv[1:]
    if '-h' in user_args or '--help' in user_args:  # help only: no rclpy, no DDS participant
        print(node_help(node_cls, Path(argv[0]).name if argv else node_cls.__name__))
        return 0
    default_to_loopback()
    keep_big_buffers()
    name = getattr(node_cls, '__name__', str(node_cls))
    with stop_on_signals() as stop:
        try:
            with _quiet_rcl_logger(argv):  # its "Failed to parse global arguments" would be a second line
                rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
        except _rclpy.RCLError as exc:  # bad --ros-args, e.g. a --params-file that cannot be read
            text = rcl_error_text(exc, node_cls) or without_c_source(str(exc))
            print(f'{name}: error: {text}', file=sys.stderr)
            raise SystemExit(1) from exc
        node = None
        executor = SingleThreadedExecutor()
        try:
            node = node_cls(**node_kwargs)
            executor.add_node(node)
            spin_until(executor, stop)
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        except MvgError as exc:
            print(f'{name}: error: {exc}', file=sys.stderr)
            raise SystemExit(1) from exc
        finally:
            executor.shutdown(timeout_sec=2.0)
            if node is not None:
                node.destroy_node()
            rclpy.try_shutdown()
    return 0
