"""The ``main()`` of every node console script (``ros2 run mvg_ros <node>``), Jazzy style.

:func:`spin_node` keeps DDS on loopback unless the user chose otherwise, initialises rclpy with
its SIGINT *and* SIGTERM handlers (both shut the context down, so ``spin`` ends), builds the node,
spins it, and always destroys the node and shuts rclpy down (GUIDE §2.8). A node that cannot be
built because of bad input (an MvgError, e.g. a parameter out of range) or whose ``--ros-args``
rclpy refuses (e.g. an unreadable ``--params-file``) prints one line and the process exits 1.
"""

from __future__ import annotations

import sys
from typing import Any

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.signals import SignalHandlerOptions

from mvg_ros.errors import MvgError
from mvg_ros.ros.dds import default_to_loopback

__all__ = ['spin_node']


def spin_node(node_cls: Any, args: list[str] | None = None, **node_kwargs: Any) -> int:
    """Run one node until SIGINT / SIGTERM / external shutdown; return 0 (exit 1 on MvgError).

    ``args`` is the full argv (``sys.argv`` when None), so ``--ros-args -p x:=1 -r a:=b
    --params-file f.yaml`` work as with any ROS node; ``node_kwargs`` go to the node class.
    """
    from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

    default_to_loopback()
    name = getattr(node_cls, '__name__', str(node_cls))
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.ALL)
    except _rclpy.RCLError as exc:  # bad --ros-args, e.g. a --params-file that cannot be read
        print(f'{name}: error: {exc}', file=sys.stderr)
        raise SystemExit(1) from exc
    node = None
    try:
        node = node_cls(**node_kwargs)
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except MvgError as exc:
        print(f'{name}: error: {exc}', file=sys.stderr)
        raise SystemExit(1) from exc
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
