"""Load a launch file against the stand-in and resolve what `ros2 launch` would start."""

import importlib.util
import os
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def load(launch_file, fresh=True):
    """generate_launch_description() of ``launch_file`` with the stand-in modules importable.

    ``fresh``: import the stand-in anew first (an included file is loaded with the modules in use).
    """
    sys.path.insert(0, str(HERE))
    try:
        if fresh:
            for name in [m for m in sys.modules if m == 'launch' or m.startswith(('launch.', 'launch_ros'))]:
                del sys.modules[name]
        spec = importlib.util.spec_from_file_location('launch_file_under_test', launch_file)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module.generate_launch_description()
    finally:
        sys.path.remove(str(HERE))


def describe(description, share_dirs, launch_arguments=None):
    """(declared arguments, nodes to start): each node as a dict of resolved values.

    ``share_dirs``: package -> share directory (what FindPackageShare resolves to).
    """
    from launch.actions import DeclareLaunchArgument, IncludeLaunchDescription
    from launch.conditions import IfCondition
    from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
    from launch_ros.actions import Node
    from launch_ros.substitutions import FindPackageShare

    values = dict(launch_arguments or {})
    declared = {}

    def resolve(sub):
        if isinstance(sub, str) or sub is None:
            return sub
        if isinstance(sub, LaunchConfiguration):
            if sub.variable_name not in values:
                raise KeyError(f'launch argument {sub.variable_name!r} is used but not declared')
            return values[sub.variable_name]
        if isinstance(sub, PathJoinSubstitution):
            return os.path.join(*[resolve(s) for s in sub.substitutions])
        if isinstance(sub, FindPackageShare):
            return str(share_dirs[sub.package])
        if isinstance(sub, list):
            return ''.join(resolve(s) for s in sub)
        raise TypeError(f'unknown substitution {sub!r}')

    nodes = []
    for entity in description.entities:
        if isinstance(entity, DeclareLaunchArgument):
            declared[entity.name] = entity
            values.setdefault(entity.name, resolve(entity.default_value))
        elif isinstance(entity, IncludeLaunchDescription):
            # the included file sees the command-line arguments, then those the include sets
            path = resolve(entity.launch_description_source.launch_file_path)
            given = {**values, **{k: resolve(v) for k, v in entity.launch_arguments}}
            sub_declared, sub_nodes = describe(load(path, fresh=False), share_dirs, given)
            declared.update(sub_declared)
            nodes += sub_nodes
        elif isinstance(entity, Node):
            if isinstance(entity.condition, IfCondition):
                if resolve(entity.condition.predicate_expression).lower() not in ('true', '1'):
                    continue
            params = []
            for p in entity.parameters:
                if isinstance(p, dict):
                    params.append({k: resolve(v) for k, v in p.items()})
                else:
                    params.append(Path(resolve(p)))
            nodes.append(
                {
                    'package': entity.package,
                    'executable': entity.executable,
                    'name': entity.name,
                    'namespace': resolve(entity.namespace),
                    'parameters': params,
                    'remappings': [(resolve(a), resolve(b)) for a, b in entity.remappings],
                }
            )
        else:
            raise TypeError(f'unexpected launch entity {entity!r}')
    return declared, nodes
