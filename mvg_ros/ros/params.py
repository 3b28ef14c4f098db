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
import re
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

__all__ = [
    'declare_params',
    'on_params_change',
    'params_yaml',
    'descriptor_of',
    'expected_text',
    'node_param_specs',
    'rcl_error_text',
    'without_c_source',
]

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


def expected_text(kind: Any, ps: ParamSpec) -> str:
    """What a parameter accepts: ``an integer in [32, 4096] step 16``, ``a float >= 0.0``, ``a string``."""
    if kind is bool:
        return 'true or false'
    if kind is str:
        return 'a string'
    what = 'an integer' if kind is int else 'a float'
    low = None if ps.low is None else _yaml_scalar(kind(ps.low))
    high = None if ps.high is None else _yaml_scalar(kind(ps.high))
    if low is not None and high is not None:
        what += f' in [{low}, {high}]'
    elif low is not None:
        what += f' >= {low}'
    elif high is not None:
        what += f' <= {high}'
    if ps.step:
        what += f' step {_yaml_scalar(kind(ps.step))}'
    return what


_KIND_NAMES = {bool: 'a boolean', int: 'an integer', float: 'a float', str: 'a string'}


def _rejected_text(value: Any, kind: Any, ps: ParamSpec) -> str:
    """Why rclpy refused ``value`` for a parameter of ``kind`` and spec ``ps``, and what it accepts."""
    expected = expected_text(kind, ps)
    if value is None:  # an empty list (rcl gives no value)
        return f'no value (an empty list?); expected {expected}'
    shown = repr(value) if isinstance(value, str) else _yaml_scalar(value)
    given = type(value)
    if given is not kind:
        if kind is float and given is int:  # the usual slip: 200 for 200.0
            expected = expected.replace('a float', f'a float (write {float(value)!r})', 1)
        return f'{shown} is {_KIND_NAMES.get(given, "a list")}; expected {expected}'
    outside = (ps.low is not None and value < ps.low) or (ps.high is not None and value > ps.high)
    return f'{shown} is {"out of range" if outside else "off the step"}; expected {expected}'


def node_param_specs(node_cls: Any) -> dict[str, tuple[Any, ParamSpec]]:
    """Parameter name -> (type, ParamSpec) of a node class (its module's PARAM_CLASSES, PARAM_PREFIXES)."""
    module = sys.modules.get(getattr(node_cls, '__module__', ''), None)
    classes = getattr(module, 'PARAM_CLASSES', ())
    prefixes = getattr(module, 'PARAM_PREFIXES', ())
    out: dict[str, tuple[Any, ParamSpec]] = {}
    for i, cls in enumerate(classes):
        types = _field_types(cls)
        prefix = prefixes[i] if i < len(prefixes) else ''
        out.update({_name(prefix, f): (types[f], ps) for f, (_, ps) in specs_of(cls).items()})
    return out


_C_SOURCE = re.compile(r',? at \S+\.(?:c|cc|cpp|cxx|h|hpp):\d+')  # rcutils' error-location suffixes
_RCL_REASONS = (  # rcl's words -> ours
    (re.compile(r"Sequence should be of same type\. Value type '(\w+)' do not belong"),
     r"mixed types: a list of values of one type only ('\1' does not belong)"),
    (re.compile(r'Error opening YAML file'), 'cannot open the file'),
    (re.compile(r'Error parsing a event'), 'not valid YAML'),
    (re.compile(r'Unknown YAML event'), 'not a value rcl reads (quote it, or write a list as [a, b])'),
)


def without_c_source(text: str) -> str:
    """``text`` without rcutils' ``, at /path/file.c:123`` error locations."""
    return _C_SOURCE.sub('', text).strip()


def _rcl_reason(text: str) -> str:
    text = re.sub(r' (?:at line_num|near line) \d+', '', text).strip()
    for pattern, ours in _RCL_REASONS:
        if pattern.search(text):
            return pattern.sub(ours, text)
    return text


def rcl_error_text(exc: BaseException, node_cls: Any = None) -> str | None:
    """One line for rcl's refusal of a node's ``-p`` or ``--params-file`` argument, or None if it is another.

    rcl's text (``Couldn't parse params file: '--params-file F'. Error: ... at line_num 3, at
    /project/src/parse.c:435, ...``) becomes ``F line 3 (the line): the reason; expected ...``: no C
    source location, the parameter named once, with what ``node_cls`` accepts for it when known.
    """
    text = without_c_source(str(exc))
    specs = node_param_specs(node_cls) if node_cls is not None else {}
    if m := re.search(r"Couldn't parse parameter override rule: '-p (.*?)'\. Error: (.*)", text, re.S):
        rule, reason = m.group(1), m.group(2)
        name, where = rule.split(':=', 1)[0], f'-p {rule}'
    elif m := re.search(r"Couldn't parse params file: '--params-file (.*?)'\. Error: (.*)", text, re.S):
        path, reason = m.group(1), m.group(2)
        line_no = re.search(r'(?:at line_num|near line) (\d+)', reason)
        where, name = path, ''
        if line_no:
            try:
                line = open(path, encoding='utf-8').read().splitlines()[int(line_no.group(1)) - 1].strip()
            except (OSError, IndexError, UnicodeDecodeError):
                line = ''
            where += f' line {line_no.group(1)}' + (f' ({line})' if line else '')
            name = line.split(':', 1)[0].strip().lstrip('-').strip()
    else:
        return None
    found = specs.get(name) or next((v for k, v in specs.items() if name and k.endswith(f'.{name}')), None)
    expected = f'; expected {expected_text(*found)}' if found else ''
    return f'{where}: {" ".join(_rcl_reason(reason).split())}{expected}'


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
            override = getattr(node, '_parameter_overrides', {}).get(name)  # what rclpy refused
            why = _rejected_text(override.value, types[field], ps) if override is not None else str(exc)
            raise ParameterError(f'node {node.get_name()}: parameter {name}: {why}') from exc
        if param.value is None:  # `-p name:=[]` or `name: []`: rcl gives no value, rclpy takes it
            why = _rejected_text(None, types[field], ps)
            raise ParameterError(f'node {node.get_name()}: parameter {name}: {why}')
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
