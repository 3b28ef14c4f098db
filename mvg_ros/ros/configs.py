"""``config/<node>.yaml``: every node's parameters with their defaults and a comment each.

Regenerate the files with ``python -m mvg_ros.ros.configs`` (from the repository root); a test keeps
them equal to what this writes. Kept out of the node modules so no node imports another's module.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from mvg_ros.ros import disparity_node, odometry_node, planar_target_node, point_cloud_node, stereo_node
from mvg_ros.ros.params import params_yaml

__all__ = ['NODE_MODULES', 'config_text', 'write_configs']

NODE_MODULES = (disparity_node, point_cloud_node, stereo_node, odometry_node, planar_target_node)


def config_text(node_name: str, classes: Sequence[type], prefixes: Sequence[str] = ()) -> str:
    """The commented params file of a node: every parameter with its default (``/**/<node>``).

    ``prefixes[i]`` nests the parameters of ``classes[i]`` (``gtsam.window_keyframes``).
    """
    header = (
        f'# Parameters of {node_name} with their defaults (description; range; read-only = start-up only).\n'
        '# Regenerate: python -m mvg_ros.ros.configs\n'
    )
    return header + params_yaml(f'/**/{node_name}', *(cls() for cls in classes), prefixes=tuple(prefixes))


def write_configs(directory: str) -> list[str]:
    """Write config/<node>.yaml for every node; return the paths."""
    paths = []
    for module in NODE_MODULES:
        path = f'{directory}/{module.NODE_NAME}.yaml'
        with open(path, 'w', encoding='utf-8') as f:
            prefixes = getattr(module, 'PARAM_PREFIXES', ())
            f.write(config_text(module.NODE_NAME, module.PARAM_CLASSES, prefixes))
        paths.append(path)
    return paths


if __name__ == '__main__':
    print('\n'.join(write_configs(sys.argv[1] if len(sys.argv) > 1 else 'config')))
