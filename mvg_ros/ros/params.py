"""Mirror a stage's frozen parameter dataclass 1:1 onto ROS parameters.

Every field made with :func:`mvg_ros.core.params.spec` becomes a ROS parameter named
``[prefix.]field`` with a ``ParameterDescriptor`` carrying the description, the range and step
(``integer_range`` for int fields, ``floating_point_range`` for float fields; bool and str have
no range) and ``read_only``. rclpy itself then rejects wrong types, out-of-range values and values
off the step grid; rules that involve several fields live in the dataclass ``__post_init__`` and
are enforced by the callback of :func:`on_params_change`.

Float parameters must be given as floats in YAML (``P1: 200.0``, not ``200``): rclpy rejects an
integer value for a double parameter. :func:`params_yaml` writes them that way.
"""

from __future__ import annotations

import dataclasses
import sys
import typing
from collections.abc import Callable
from typing import Any, TypeVar

import yaml
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.parameter import Parameter

from mvg_ros.core.params import ParamSpec, specs_of
from mvg_ros.errors import ParameterError

__all__ = ['declare_params', 'on_params_change', 'params_yaml', 'descriptor_of']

P = TypeVar('P')

_INT_MIN, _INT_MAX = -(2**63), 2**63 - 1
_FLOAT_MAX = sys.float_info.max


def _name(prefix: str, field: str) -> str:
    return f'{prefix}.{field}' if prefix else field


def _field_types(cls: type) -> dict[str, Any]:
    """Resolved annotations (works with ``from __future__ import annotations``)."""
    return typing.get_type_hints(cls)


def descriptor_of(name: str, kind: Any, ps: ParamSpec) -> ParameterDescriptor:
    """The ParameterDescriptor of one field: description, read_only and range+step by type."""
    desc = ParameterDescriptor(name=name, description=ps.description, read_only=ps.read_only)
    has_range = ps.low is not None or ps.high is not None or ps.step
    if kind is int and has_range:
        desc.integer_range = [
            IntegerRange(
                from_value=_INT_MIN if ps.low is None else int(ps.low),
                to_value=_INT_MAX if ps.high is None else int(ps.high),
                step=int(ps.step),
            )
        ]
    elif kind is float and has_range:
        desc.floating_point_range = [
            FloatingPointRange(
                from_value=-_FLOAT_MAX if ps.low is None else float(ps.low),
                to_value=_FLOAT_MAX if ps.high is None else float(ps.high),
                step=float(ps.step),
            )
        ]
    return desc


def _ros_value(value: Any, kind: Any) -> Any:
    """A dataclass value as rclpy wants it (floats stay floats, tuples become lists)."""
    if kind is float:
        return float(value)
    if isinstance(value, tuple):
        return list(value)
    return value


def _field_value(value: Any, default: Any) -> Any:
    """A ROS parameter value as the dataclass field wants it (arrays -> list / tuple)."""
    if isinstance(default, (list, tuple)):
        return type(default)(value)
    return value


def _build(cls: type[P], values: dict[str, Any], what: str) -> P:
    try:
        return cls(**values)
    except ParameterError as exc:
        raise ParameterError(f'{what}: {exc}') from exc


def declare_params(node: Node, cls: type[P], prefix: str = '') -> P:
    """Declare every spec'd field of ``cls`` on ``node`` and return the instance they make.

    Values come from the node's parameter overrides (``--params-file``, ``parameter_overrides``)
    or the field defaults. Raises ParameterError (naming the node) if rclpy rejects an override
    (type, range, step) or the resulting dataclass is invalid.
    """
    defaults = cls()
    types = _field_types(cls)
    values: dict[str, Any] = {}
    for field, (_, ps) in specs_of(cls).items():
        name = _name(prefix, field)
        default = getattr(defaults, field)
        try:
            param = node.declare_parameter(
                name, _ros_value(default, types[field]), descriptor_of(name, types[field], ps)
            )
        except ParameterException as exc:  # wrong type, out of range, off the step grid
            raise ParameterError(f'node {node.get_name()}: parameter {name}: {exc}') from exc
        values[field] = _field_value(param.value, default)
    return _build(cls, values, f'node {node.get_name()}')


def on_params_change(
    node: Node,
    cls: type[P],
    get_current: Callable[[], P],
    apply: Callable[[P], None],
    prefix: str = '',
) -> None:
    """Validate runtime changes of ``cls``'s parameters and hand the new instance to ``apply``.

    Registers one ``add_on_set_parameters_callback``; call it after :func:`declare_params`.
    Parameters not belonging to ``cls`` are ignored (several classes may share a node). A change
    is rejected (``successful=False`` with the reason; the old value stays) if a field is
    read-only or the rebuilt dataclass raises ParameterError (cross-field rules); ``apply`` may
    raise ParameterError to reject too.
    """
    fields = {_name(prefix, f): (f, ps) for f, (_, ps) in specs_of(cls).items()}

    def callback(params: list[Parameter]) -> SetParametersResult:
        changes: dict[str, Any] = {}
        current = get_current()
        for param in params:
            if param.name not in fields:
                continue
            field, ps = fields[param.name]
            if ps.read_only:
                return SetParametersResult(successful=False, reason=f'{param.name} is read-only')
            changes[field] = _field_value(param.value, getattr(current, field))
        if not changes:
            return SetParametersResult(successful=True)
        try:
            new = dataclasses.replace(current, **changes)  # type: ignore[type-var]
            apply(new)
        except ParameterError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    node.add_on_set_parameters_callback(callback)


def _yaml_scalar(value: Any) -> str:
    text = yaml.safe_dump(value, default_flow_style=True, width=10_000).strip()
    return text.removesuffix('...').strip()


def _comment(ps: ParamSpec, kind: Any) -> str:
    parts = [ps.description]
    if kind in (int, float) and (ps.low is not None or ps.high is not None):
        low = '-inf' if ps.low is None else _yaml_scalar(kind(ps.low))
        high = 'inf' if ps.high is None else _yaml_scalar(kind(ps.high))
        parts.append(f'range [{low}, {high}]' + (f' step {_yaml_scalar(kind(ps.step))}' if ps.step else ''))
    if ps.read_only:
        parts.append('read-only (set at start-up only)')
    return '; '.join(parts)


def params_yaml(node_name: str, *instances: Any, prefixes: tuple[str, ...] = ()) -> str:
    """A ROS 2 params file (``--params-file``) for ``node_name`` from dataclass instance(s).

    Every spec'd field appears with a comment giving its description, range/step and read-only
    flag. ``node_name`` is as rclpy matches it: ``disparity_node``, ``/stereo/disparity_node`` or
    ``/**``. ``prefixes[i]`` (default '') nests the parameters of ``instances[i]``.
    """
    lines = [f'{node_name}:', '  ros__parameters:']
    for i, inst in enumerate(instances):
        cls = type(inst)
        prefix = prefixes[i] if i < len(prefixes) else ''
        indent = '    '
        lines.append(f'{indent}# --- {cls.__name__}')
        if prefix:
            for depth, part in enumerate(prefix.split('.')):
                lines.append(f'{indent}{"  " * depth}{part}:')
            indent += '  ' * len(prefix.split('.'))
        types = _field_types(cls)
        for field, (_, ps) in specs_of(cls).items():
            value = _ros_value(getattr(inst, field), types[field])
            lines.append(f'{indent}# {_comment(ps, types[field])}')
            lines.append(f'{indent}{field}: {_yaml_scalar(value)}')
    return '\n'.join(lines) + '\n'
