"""ROS parameter mirroring of a frozen params dataclass: descriptors, YAML, runtime changes."""

from __future__ import annotations

import dataclasses
import re

import pytest
import yaml
from rclpy.node import Node
from rclpy.parameter import Parameter

from mvg_ros.core.params import spec
from mvg_ros.errors import ParameterError
from mvg_ros.ros.params import declare_params, on_params_change, params_yaml


@dataclasses.dataclass(frozen=True)
class DemoParams:
    window: int = spec(15, 'window width in px (odd)', low=5, high=255, step=2)
    disparity_range: int = spec(64, 'disparities to search, px (multiple of 16)', low=32, high=4096, step=16)
    ratio: float = spec(15.0, 'uniqueness ratio, %', low=0.0, high=100.0)
    gain: float = spec(0.5, 'gain (quarters)', low=0.0, high=1.0, step=0.25)
    p1: float = spec(200.0, 'P1 smoothness penalty', low=0, high=4000)
    p2: float = spec(400.0, 'P2 smoothness penalty (> P1)', low=0, high=4000)
    enabled: bool = spec(False, 'process frames')
    mode: str = spec('fast', 'mode: fast or slow')
    frame_id: str = spec('left', 'output frame id', read_only=True)
    not_a_param: int = 3

    def __post_init__(self) -> None:
        if self.p2 <= self.p1:
            raise ParameterError(f'p2 ({self.p2}) must be greater than p1 ({self.p1})')
        if self.mode not in ('fast', 'slow'):
            raise ParameterError(f'mode {self.mode!r} not accepted; accepted: fast, slow')


ALL_DIFFERENT = DemoParams(
    window=31, disparity_range=128, ratio=7.5, gain=0.75, p1=10.0, p2=3999.5, enabled=True, mode='slow',
    frame_id='right',
)


@pytest.fixture
def make_node(context):
    nodes = []

    def make(**kwargs):
        node = Node('demo_node', context=context, **kwargs)
        nodes.append(node)
        return node

    yield make
    for node in nodes:
        node.destroy_node()


def test_defaults_and_descriptors(make_node):
    node = make_node()
    params = declare_params(node, DemoParams)
    assert params == DemoParams()
    assert not node.has_parameter('not_a_param')
    window = node.describe_parameter('window')
    assert window.description == 'window width in px (odd)'
    (irange,) = window.integer_range
    assert (irange.from_value, irange.to_value, irange.step) == (5, 255, 2)
    assert not window.floating_point_range
    (drange,) = node.describe_parameter('disparity_range').integer_range
    assert (drange.from_value, drange.to_value, drange.step) == (32, 4096, 16)
    (frange,) = node.describe_parameter('gain').floating_point_range
    assert (frange.from_value, frange.to_value, frange.step) == (0.0, 1.0, 0.25)
    (frange,) = node.describe_parameter('ratio').floating_point_range
    assert (frange.from_value, frange.to_value, frange.step) == (0.0, 100.0, 0.0)
    for name in ('enabled', 'mode', 'frame_id'):
        desc = node.describe_parameter(name)
        assert not desc.integer_range and not desc.floating_point_range
    assert node.describe_parameter('frame_id').read_only
    assert not node.describe_parameter('mode').read_only


def test_yaml_with_every_value_changed_is_read_back_exactly(make_node, tmp_path):
    text = params_yaml('demo_node', ALL_DIFFERENT)
    path = tmp_path / 'demo.yaml'
    path.write_text(text)
    # every field is present, commented, and differs from its default
    loaded = yaml.safe_load(text)['demo_node']['ros__parameters']
    defaults = DemoParams()
    for field in ('window', 'disparity_range', 'ratio', 'gain', 'p1', 'p2', 'enabled', 'mode', 'frame_id'):
        assert loaded[field] == getattr(ALL_DIFFERENT, field) != getattr(defaults, field), field
    assert '# window width in px (odd); range [5, 255] step 2' in text
    assert '# gain (quarters); range [0.0, 1.0] step 0.25' in text
    assert '# output frame id; read-only (set at start-up only)' in text
    assert 'not_a_param' not in text
    node = make_node(cli_args=['--ros-args', '--params-file', str(path)])
    assert declare_params(node, DemoParams) == ALL_DIFFERENT


def test_prefixed_params_yaml(make_node, tmp_path):
    path = tmp_path / 'demo.yaml'
    path.write_text(params_yaml('/**', ALL_DIFFERENT, prefixes=('matcher.sub',)))
    node = make_node(cli_args=['--ros-args', '--params-file', str(path)])
    assert declare_params(node, DemoParams, prefix='matcher.sub') == ALL_DIFFERENT
    assert node.get_parameter('matcher.sub.window').value == 31


def test_bad_startup_values_raise(make_node):
    node = make_node(parameter_overrides=[Parameter('window', value=16)])
    with pytest.raises(ParameterError, match='demo_node: parameter window: .*16'):
        declare_params(node, DemoParams)
    node = make_node(parameter_overrides=[Parameter('p2', value=100.0)])
    with pytest.raises(ParameterError, match=r'demo_node: p2 \(100.0\) must be greater than p1 \(200.0\)'):
        declare_params(node, DemoParams)


class Holder:
    def __init__(self, node):
        self.params = declare_params(node, DemoParams)
        self.applied: list[DemoParams] = []
        on_params_change(node, DemoParams, lambda: self.params, self.apply)

    def apply(self, new: DemoParams) -> None:
        self.params = new
        self.applied.append(new)


def test_runtime_change_accepted(make_node):
    node = make_node()
    holder = Holder(node)
    (result,) = node.set_parameters([Parameter('ratio', value=42.0)])
    assert result.successful
    assert holder.params == dataclasses.replace(DemoParams(), ratio=42.0)
    assert node.get_parameter('ratio').value == 42.0
    # two fields at once, atomically: p1 moves above the old p2 together with p2
    result = node.set_parameters_atomically([Parameter('p1', value=500.0), Parameter('p2', value=900.0)])
    assert result.successful
    assert (holder.params.p1, holder.params.p2) == (500.0, 900.0)
    assert len(holder.applied) == 2


@pytest.mark.parametrize(
    ('name', 'value', 'reason'),
    [
        ('ratio', 150.0, 'ratio out of range.*150.0'),  # out of range (rclpy)
        ('disparity_range', 70, 'disparity_range is not a valid step.*step: 16'),  # off the grid (rclpy)
        ('window', 'big', 'Wrong parameter type'),  # wrong type (rclpy)
        ('p2', 150.0, r'p2 \(150.0\) must be greater than p1 \(200.0\)'),  # cross-field rule
        ('mode', 'medium', "mode 'medium' not accepted; accepted: fast, slow"),
        ('frame_id', 'other', 'read-only'),
    ],
)
def test_runtime_change_rejected_keeps_old_value(make_node, name, value, reason):
    node = make_node()
    holder = Holder(node)
    old = node.get_parameter(name).value
    (result,) = node.set_parameters([Parameter(name, value=value)])
    assert not result.successful
    assert re.search(reason, result.reason), result.reason
    assert node.get_parameter(name).value == old
    assert holder.params == DemoParams()
    assert holder.applied == []


def test_other_classes_parameters_are_ignored(make_node):
    node = make_node(parameter_overrides=[Parameter('other', value=1)])
    holder = Holder(node)
    node.declare_parameter('other', 1)
    (result,) = node.set_parameters([Parameter('other', value=2)])
    assert result.successful
    assert holder.applied == []
