"""The nodes mvg_ros ships, by short name, for `mvg-ros run/up --nodes a,b`.

A node may be named by its short name (``disparity``), by its console-script name
(``disparity_node``, as ``ros2 run mvg_ros disparity_node``) or as ``package.module:ClassName``
so a test or a user can run their own node class through the same runner. Every node class takes
the standard rclpy Node keyword arguments (``context``, ``namespace``, ``cli_args``,
``parameter_overrides``).
"""

from __future__ import annotations

import importlib
from typing import Any

from mvg_ros.errors import ParameterError

__all__ = ['NODES', 'SCRIPTS', 'resolve', 'load_node_class']

NODES: dict[str, str] = {
    'disparity': 'mvg_ros.ros.disparity_node:DisparityNode',
    'point_cloud': 'mvg_ros.ros.point_cloud_node:PointCloudNode',
    'stereo': 'mvg_ros.ros.stereo_node:StereoNode',
    'odometry': 'mvg_ros.ros.odometry_node:StereoOdometryNode',
    'planar_target': 'mvg_ros.ros.planar_target_node:PlanarTargetNode',
}

#: Console-script name (setup.py, = the node's default name) -> short name in NODES.
SCRIPTS: dict[str, str] = {
    'disparity_node': 'disparity',
    'point_cloud_node': 'point_cloud',
    'stereo_node': 'stereo',
    'stereo_odometry_node': 'odometry',
    'planar_target_node': 'planar_target',
}


def resolve(name: str) -> str:
    """``module:Class`` of a short name, a console-script name or a ``module:Class`` path."""
    target = NODES.get(SCRIPTS.get(name, name), name)
    if ':' not in target:
        accepted = ', '.join(f'{short} ({script})' for script, short in SCRIPTS.items())
        raise ParameterError(f'unknown node {name!r}; accepted: {accepted} or module:Class')
    return target


def load_node_class(name: str) -> Any:
    """Return the node class for a registry name, a console-script name or a ``module:Class`` path."""
    target = resolve(name)
    module_name, class_name = target.split(':', 1)
    try:
        return getattr(importlib.import_module(module_name), class_name)
    except (ImportError, AttributeError) as exc:
        raise ParameterError(f'node {name!r}: cannot load {target}: {exc}') from exc
