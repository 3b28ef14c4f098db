"""The nodes mvg_ros ships, by short name, for `mvg-ros run/up --nodes a,b`.

A name may also be ``package.module:ClassName`` so a test or a user can run their own node
class through the same runner. Every node class takes the standard rclpy Node keyword
arguments (``context``, ``namespace``, ``cli_args``, ``parameter_overrides``).
"""

from __future__ import annotations

import importlib
from typing import Any

from mvg_ros.errors import ParameterError

__all__ = ['NODES', 'load_node_class']

NODES: dict[str, str] = {
    'disparity': 'mvg_ros.ros.disparity_node:DisparityNode',
    'point_cloud': 'mvg_ros.ros.point_cloud_node:PointCloudNode',
    'stereo': 'mvg_ros.ros.stereo_node:StereoNode',
}


def load_node_class(name: str) -> Any:
    """Return the node class for a registry name or a ``module:Class`` path."""
    target = NODES.get(name, name)
    if ':' not in target:
        raise ParameterError(f'unknown node {name!r}; accepted: {", ".join(NODES)} or module:Class')
    module_name, class_name = target.split(':', 1)
    try:
        return getattr(importlib.import_module(module_name), class_name)
    except (ImportError, AttributeError) as exc:
        raise ParameterError(f'node {name!r}: cannot load {target}: {exc}') from exc
