"""Stereo nodes (disparity, point_cloud, stereo): content against synthetic ground truth, fields,
parameters, calibration checks, sync diagnostics, bad input.

One small synthetic bag (320x240, a few frames, exact ground-truth disparity) is generated per
module and replayed through the real nodes with the lockstep runner; the tests read the output
bag. Bounds are stated where asserted.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest
import rclpy
import yaml
from rclpy.parameter import Parameter

from mvg_ros.bag.io import BagWriter, deserialize, read_messages
from mvg_ros.bag.runner import run_bag
from mvg_ros.bag.synth_bag import write_bag
from mvg_ros.core.disparity_range import RangeAutoParams
from mvg_ros.core.stereo import PRESETS, StereoParams, colorize_disparity, valid_window
from mvg_ros.core.synth import SynthConfig
from mvg_ros.errors import ParameterError
from mvg_ros.ros import convert, disparity_node, point_cloud_node, stereo_node
from mvg_ros.ros.diagnostics import ERROR, WARN, status_level
from mvg_ros.ros.point_cloud_node import CloudParams
from mvg_ros.ros.stereo_common import StereoIOParams
from mvg_ros.ros.stereo_node import StereoNodeParams

REPO = Path(__file__).resolve().parents[1]
NODE_MODULES = {'disparity': disparity_node, 'point_cloud': point_cloud_node, 'stereo': stereo_node}
NODE_CLASSES = {
    'disparity': disparity_node.DisparityNode,
    'point_cloud': point_cloud_node.PointCloudNode,
    'stereo': stereo_node.StereoNode,
}
# the bag has mono left/image_rect only: point_cloud_node takes its colour from it
CLOUD_REMAP = 'point_cloud_node:left/image_rect_color:=left/image_rect'


# --------------------------------------------------------------------------------------- helpers
def read_bag(path):
    """topic -> list of (log stamp_ns, message)."""
    out = {}
    for m in read_messages(path):
        out.setdefault(m.topic, []).append((m.stamp_ns, deserialize(m.data, m.msgtype)))
    return out


def node_statuses(bag, name):
    """The DiagnosticStatus messages of node fqn `name`, in order."""
    return [s for _, arr in bag.get('/diagnostics', []) for s in arr.status if s.name == name]


def rewrite_bag(src, dst, edit):
    """Copy bag src to dst passing each (topic, msg, stamp_ns) through edit (returns a list of them)."""
    with BagWriter(dst) as writer:
        for m in read_messages(src):
            for topic, msg, stamp_ns in edit(m.topic, deserialize(m.data, m.msgtype), m.stamp_ns):
                writer.write(topic, msg, stamp_ns)
    return dst


# ------------------------------------------------------------------------------------ parameters
# every parameter of every stereo node, each different from its default (and valid together)
NON_DEFAULT = {
    RangeAutoParams: dict(disparity_range_auto=True, disparity_range_max=512),
    StereoIOParams: dict(
        queue_size=7,
        approximate_sync=True,
        approximate_sync_tolerance_seconds=0.02,
        lazy_subscription=True,
        rectify=True,
        use_system_default_qos=True,
        input_qos_reliability='reliable',
        input_qos_history='keep_all',
        input_qos_depth=3,
        output_qos_reliability='best_effort',
        output_qos_history='keep_all',
        output_qos_depth=4,
        sync_warn_after_s=2.5,
    ),
    StereoParams: dict(
        stereo_algorithm=1,
        prefilter_size=11,
        prefilter_cap=40,
        correlation_window_size=9,
        min_disparity=2,
        disparity_range=96,
        texture_threshold=20,
        speckle_size=150,
        speckle_range=6,
        disp12_max_diff=1,
        sgbm_mode=2,
        uniqueness_ratio=12.5,
        P1=150.0,
        P2=900.0,
        preset='accuracy',
        lr_check=True,
        lr_max_diff_px=1.5,
        fill_holes=True,
        edge_filter=True,
        edge_filter_radius=3,
        edge_filter_sigma_color=12.0,
        full_width=True,
    ),
    CloudParams: dict(avoid_point_cloud_padding=True, use_color=False),
    StereoNodeParams: dict(color_input=True),
}


def test_non_default_values_cover_every_field_and_differ():
    for cls, values in NON_DEFAULT.items():
        defaults = cls()
        assert set(values) == {f.name for f in dataclasses.fields(cls)}, cls.__name__
        for name, value in values.items():
            assert getattr(defaults, name) != value, f'{cls.__name__}.{name} equals its default'
        cls(**values)  # valid together


@pytest.mark.parametrize('kind', sorted(NODE_MODULES))
def test_params_file_with_every_value_changed_reads_back_exactly(kind, context, tmp_path):
    module = NODE_MODULES[kind]
    values = {k: v for cls in module.PARAM_CLASSES for k, v in NON_DEFAULT[cls].items()}
    path = tmp_path / 'params.yaml'
    path.write_text(yaml.safe_dump({f'/**/{module.NODE_NAME}': {'ros__parameters': values}}))
    node = NODE_CLASSES[kind](
        context=context, namespace='/stereo', cli_args=['--ros-args', '--params-file', str(path)]
    )
    try:
        for name, value in values.items():
            got = node.get_parameter(name).value
            assert got == value and type(got) is type(value), f'{name}: {got!r} != {value!r}'
        assert dataclasses.asdict(node.io) == NON_DEFAULT[StereoIOParams]
        if hasattr(node, 'params'):
            assert node.params == StereoParams(**NON_DEFAULT[StereoParams])  # explicit values win over preset
    finally:
        node.destroy_node()


@pytest.mark.parametrize('kind', sorted(NODE_MODULES))
def test_config_yaml_lists_every_declared_parameter_with_its_default(kind, context):
    module = NODE_MODULES[kind]
    path = REPO / 'config' / f'{module.NODE_NAME}.yaml'
    text = path.read_text()
    lines = text.splitlines()
    for i, line in enumerate(lines):  # every parameter line has its comment (description; range) above
        if line.startswith('    ') and not line.lstrip().startswith('#'):
            assert lines[i - 1].lstrip().startswith('# '), line
    params = yaml.safe_load(text)[f'/**/{module.NODE_NAME}']['ros__parameters']
    node = NODE_CLASSES[kind](context=context)
    try:
        declared = set(node._parameters) - {'use_sim_time', 'start_type_description_service'}  # rclpy's own
        assert set(params) == declared
        for name, value in params.items():
            assert node.get_parameter(name).value == value, name
    finally:
        node.destroy_node()


@pytest.fixture
def disparity(context):
    node = disparity_node.DisparityNode(context=context)
    yield node
    node.destroy_node()


@pytest.mark.parametrize(
    ('name', 'value', 'reason'),
    [
        ('correlation_window_size', 16, 'correlation_window_size'),  # even (rclpy step 2 from 5)
        ('disparity_range', 70, 'disparity_range'),  # not a multiple of 16
        ('P2', 100.0, 'P2 = 100 must be >= P1 = 200'),  # cross-field rule of StereoParams
        ('preset', 'fastest', "preset = 'fastest'"),
        ('queue_size', 10, 'read-only'),  # sync parameters are read once at start
        ('approximate_sync', True, 'read-only'),
    ],
)
def test_bad_runtime_value_is_rejected_with_reason_and_old_value_stays(disparity, name, value, reason):
    before_param = disparity.get_parameter(name).value
    before = disparity.params
    result = disparity.set_parameters([Parameter(name, value=value)])[0]
    assert not result.successful
    assert reason in result.reason
    assert disparity.get_parameter(name).value == before_param
    assert disparity.params == before and disparity.matcher.params == before


def test_disparity_node_declares_stereo_image_proc_descriptors(disparity):
    # the node's own ParameterDescriptors: stereo_image_proc's defaults, ranges and steps, a
    # description each; algorithm parameters changeable, sync/QoS parameters read-only
    from test_stereo_core import SIP_DEFAULTS

    for name, (default, low, high, step) in SIP_DEFAULTS.items():
        desc = disparity.describe_parameter(name)
        value = disparity.get_parameter(name).value
        assert value == default and type(value) is type(default), name
        assert desc.description and not desc.read_only, name
        (r,) = desc.integer_range if isinstance(default, int) else desc.floating_point_range
        assert (r.from_value, r.to_value, r.step) == (low, high, step), name
    sync = ('queue_size', 'approximate_sync', 'approximate_sync_tolerance_seconds', 'use_system_default_qos')
    for name in sync:
        assert disparity.describe_parameter(name).read_only, name


def test_runtime_change_rebuilds_matcher_and_preset_applies_its_values(disparity):
    result = disparity.set_parameters([Parameter('correlation_window_size', value=21)])[0]
    assert result.successful, result.reason
    assert (
        disparity.params.correlation_window_size == 21
        and disparity.matcher.params.correlation_window_size == 21
    )
    result = disparity.set_parameters([Parameter('preset', value='accuracy')])[0]
    assert result.successful, result.reason
    assert disparity.params == StereoParams.for_preset('accuracy')
    for name, value in PRESETS['accuracy'].items():  # the ROS parameters show the values in force
        assert disparity.get_parameter(name).value == value, name


# ------------------------------------------------------------------------------ replay fixtures
SYNTH = SynthConfig(scene='corridor', trajectory='straight', frames=3, width=320, height=240, seed=1)
W, H = SYNTH.width, SYNTH.height


@pytest.fixture(scope='module')
def synth(tmp_path_factory):
    """(bag path, {stamp_ns: synth frame with ground truth}, camera model)."""
    path = tmp_path_factory.mktemp('synth') / 'corridor'
    seq = write_bag(path, SYNTH, progress=False)
    return path, {f.stamp_ns: f for f in seq}, seq.model


def replay(bag, out, nodes, **kwargs):
    summary = run_bag(bag, out, nodes, progress=False, **kwargs)
    assert not summary.lost, summary.format()
    return read_bag(out)


@pytest.fixture(scope='module')
def split_run(synth, tmp_path_factory):
    """disparity_node + point_cloud_node over the synthetic bag."""
    return replay(
        synth[0], tmp_path_factory.mktemp('split') / 'out', ['disparity', 'point_cloud'], remaps=[CLOUD_REMAP]
    )


@pytest.fixture(scope='module')
def combined_run(synth, tmp_path_factory):
    """stereo_node over the synthetic bag."""
    return replay(synth[0], tmp_path_factory.mktemp('combined') / 'out', ['stereo'])


WINDOW = valid_window(StereoParams(), W, H)


def textured(frame, window=WINDOW):
    """Pixels with ground truth, seen by both cameras, in the valid window, local grey std > 5."""
    img = frame.left.astype(np.float32)
    std = np.sqrt(np.maximum(cv2.blur(img * img, (9, 9)) - cv2.blur(img, (9, 9)) ** 2, 0))
    x, y, w, h = window
    inside = np.zeros(img.shape, bool)
    inside[y : y + h, x : x + w] = True
    return np.isfinite(frame.disparity_px) & frame.nonocc & inside & (std > 5)


# ------------------------------------------------------------------------------- content vs GT
def test_every_pair_gives_one_output_per_topic(split_run, synth):
    stamps = sorted(synth[1])
    for topic in ('/stereo/disparity', '/stereo/depth', '/stereo/disparity/image', '/stereo/points2'):
        got = [convert.stamp_to_ns(msg.header.stamp) for _, msg in split_run[topic]]
        assert got == stamps, topic


def test_disparity_within_bad_pixel_bound_of_ground_truth(split_run, synth):
    # compatible preset (stereo_image_proc defaults, block matching) on textured pixels:
    # bad-1 <= 5 % with missing estimates counted bad, and <= 2 % among the estimates
    _, frames, _ = synth
    for _, msg in split_run['/stereo/disparity']:
        frame = frames[convert.stamp_to_ns(msg.header.stamp)]
        disparity_px, _ = convert.msg_to_disparity(msg)
        mask = textured(frame)
        assert mask.sum() > 0.3 * mask.size
        err = np.abs(disparity_px - frame.disparity_px)[mask]
        good = np.isfinite(err) & (err <= 1.0)
        assert 1 - good.mean() <= 0.05
        assert (err[np.isfinite(err)] > 1.0).mean() <= 0.02


def test_disparity_message_fields(split_run, synth):
    _, frames, model = synth
    infos = {
        convert.stamp_to_ns(m.header.stamp): m for _, m in read_bag(synth[0])['/stereo/left/camera_info']
    }
    for _, msg in split_run['/stereo/disparity']:
        stamp_ns = convert.stamp_to_ns(msg.header.stamp)
        assert stamp_ns in frames  # the left image's stamp
        assert msg.header.frame_id == infos[stamp_ns].header.frame_id == 'stereo_left_optical'
        assert msg.f == pytest.approx(model.right.fx, rel=1e-6)
        assert msg.t == pytest.approx(SYNTH.baseline_m, rel=1e-6)
        assert msg.delta_d == pytest.approx(1 / 16)
        assert (msg.min_disparity, msg.max_disparity) == (0.0, 63.0)
        vw = msg.valid_window
        assert (vw.x_offset, vw.y_offset, vw.width, vw.height) == valid_window(StereoParams(), W, H)
        assert (msg.image.encoding, msg.image.width, msg.image.height) == ('32FC1', W, H)
        assert msg.image.header == msg.header


def test_depth_is_fx_b_over_d_and_within_half_a_pixel_of_ground_truth(split_run, synth):
    # depth error bound stated in disparity pixels: |z - z_gt| <= z_gt^2 / (fx B) * 0.5 px
    # (the depth difference half a pixel of disparity makes) on 95 % of the textured pixels
    _, frames, model = synth
    fb = model.fx * SYNTH.baseline_m
    disparities = {convert.stamp_to_ns(m.header.stamp): m for _, m in split_run['/stereo/disparity']}
    for _, msg in split_run['/stereo/depth']:
        stamp_ns = convert.stamp_to_ns(msg.header.stamp)
        frame = frames[stamp_ns]
        assert (msg.encoding, msg.header.frame_id) == ('32FC1', 'stereo_left_optical')
        depth_m = convert.image_to_array(msg)
        disparity_px, _ = convert.msg_to_disparity(disparities[stamp_ns])
        valid = np.isfinite(disparity_px) & (disparity_px > 0)
        assert np.array_equal(np.isfinite(depth_m), valid)  # NaN exactly where no estimate
        np.testing.assert_allclose(depth_m[valid], fb / disparity_px[valid], rtol=1e-5)
        mask = textured(frame) & valid
        z_gt = frame.depth_m[mask]
        err_px = np.abs(depth_m[mask] - z_gt) * fb / z_gt**2
        assert np.quantile(err_px, 0.95) <= 0.5


def test_cloud_points_within_half_a_pixel_of_ground_truth_and_coloured(split_run, synth):
    _, frames, model = synth
    for _, msg in split_run['/stereo/points2']:
        frame = frames[convert.stamp_to_ns(msg.header.stamp)]
        assert (msg.height, msg.width, msg.point_step) == (H, W, 32)  # organized, padded (default)
        assert [(f.name, f.offset) for f in msg.fields] == [('x', 0), ('y', 4), ('z', 8), ('rgb', 16)]
        assert msg.header.frame_id == 'stereo_left_optical'
        xyz, rgb = convert.cloud_to_points(msg)
        v, u = np.mgrid[0:H, 0:W]
        z = frame.depth_m
        gt = np.dstack([(u - model.cx) * z / model.fx, (v - model.cy) * z / model.fy, z])
        mask = textured(frame) & np.isfinite(xyz[..., 2])
        dist = np.linalg.norm(xyz[mask] - gt[mask], axis=1)
        # same bound as depth: the distance half a pixel of disparity makes, on 95 % of pixels
        bound = (
            z[mask] ** 2 / (model.fx * SYNTH.baseline_m) * 0.5 * np.linalg.norm(gt[mask], axis=1) / z[mask]
        )
        assert np.quantile(dist / bound, 0.95) <= 1.0
        assert np.isnan(xyz[~np.isfinite(xyz[..., 2])]).all()  # invalid points: NaN x, y, z
        np.testing.assert_array_equal(rgb, np.repeat(frame.left[..., None], 3, axis=2))  # mono8 -> grey rgb


def test_stereo_node_equals_disparity_plus_point_cloud(split_run, combined_run):
    for topic in ('/stereo/disparity', '/stereo/depth', '/stereo/disparity/image', '/stereo/points2'):
        a = [m for _, m in split_run[topic]]
        b = [m for _, m in combined_run[topic]]
        assert len(a) == len(b) == SYNTH.frames, topic
        for ma, mb in zip(a, b, strict=True):
            assert ma == mb, topic


def test_disparity_image_is_the_colour_map_of_the_disparity(split_run):
    # the bgr8 view: OpenCV's TURBO map of [min_disparity, max_disparity], black where invalid
    disparities = {convert.stamp_to_ns(m.header.stamp): m for _, m in split_run['/stereo/disparity']}
    assert len(split_run['/stereo/disparity/image']) == len(disparities) == SYNTH.frames
    for _, msg in split_run['/stereo/disparity/image']:
        stamp_ns = convert.stamp_to_ns(msg.header.stamp)
        assert (msg.encoding, msg.width, msg.height) == ('bgr8', W, H)
        assert msg.header == disparities[stamp_ns].header
        disparity_px, meta = convert.msg_to_disparity(disparities[stamp_ns])
        bgr = convert.image_to_array(msg)
        want = colorize_disparity(disparity_px, meta.min_disparity, meta.max_disparity)
        np.testing.assert_array_equal(bgr, want)
        invalid = ~np.isfinite(disparity_px)
        assert invalid.any() and not bgr[invalid].any()  # invalid pixels black
        assert bgr[~invalid].any(axis=-1).all()  # every valid pixel coloured (TURBO has no black)


def test_accuracy_preset_through_the_node_is_dense_over_the_full_width(synth, tmp_path):
    # accuracy preset switched on with one parameter: on textured pixels of the *whole* image
    # (compatible leaves the left min+range columns empty: ~25 % missing there), bad-1 with missing
    # counted bad <= 1 % (measured ~0.04 %) and every pixel has an estimate (hole filling)
    _, frames, _ = synth
    out = replay(synth[0], tmp_path / 'out', ['disparity'], extra_parameters={'preset': 'accuracy'})
    assert len(out['/stereo/disparity']) == SYNTH.frames
    for _, msg in out['/stereo/disparity']:
        frame = frames[convert.stamp_to_ns(msg.header.stamp)]
        disparity_px, _ = convert.msg_to_disparity(msg)
        mask = textured(frame, (0, 0, W, H))
        err = np.abs(disparity_px - frame.disparity_px)[mask]
        assert np.isfinite(err).all()
        assert (err > 1.0).mean() <= 0.01


def test_cloud_without_padding_or_colour_keeps_the_points(synth, split_run, tmp_path):
    # avoid_point_cloud_padding:=true, use_color:=false -> packed x, y, z (12 bytes), same points;
    # stereo_node with the same two parameters publishes the same clouds
    params = {'avoid_point_cloud_padding': True, 'use_color': False}
    nodes = ['disparity', 'point_cloud']
    out = replay(synth[0], tmp_path / 'out', nodes, remaps=[CLOUD_REMAP], extra_parameters=params)
    combined = replay(synth[0], tmp_path / 'combined', ['stereo'], extra_parameters=params)
    assert [m for _, m in combined['/stereo/points2']] == [m for _, m in out['/stereo/points2']]
    assert len(out['/stereo/points2']) == SYNTH.frames
    for (_, msg), (_, ref) in zip(out['/stereo/points2'], split_run['/stereo/points2'], strict=True):
        assert (msg.height, msg.width, msg.point_step, msg.row_step) == (H, W, 12, 12 * W)
        assert [(f.name, f.offset) for f in msg.fields] == [('x', 0), ('y', 4), ('z', 8)]
        assert msg.header == ref.header
        xyz, rgb = convert.cloud_to_points(msg)
        assert rgb is None
        np.testing.assert_array_equal(xyz, convert.cloud_to_points(ref)[0])


def test_diagnostics_ok_for_a_good_bag(split_run):
    for name in ('/stereo/disparity_node', '/stereo/point_cloud_node'):
        last = node_statuses(split_run, name)[-1]
        assert status_level(last) == 0, last.message
        values = {kv.key: kv.value for kv in last.values}
        assert values['calibration'] == 'OK'


def test_last_diagnostics_count_every_pair_of_the_bag(split_run, synth):
    # the runner advances sim time past the last message, so the 1 Hz status covers the whole bag
    for name in ('/stereo/disparity_node', '/stereo/point_cloud_node'):
        last = node_statuses(split_run, name)[-1]
        values = {kv.key: kv.value for kv in last.values}
        assert int(values['pairs_matched']) == len(synth[1]), name
        assert int(values['pairs_processed']) == len(synth[1]), name
        assert values['messages_dropped'] == '0' and values['messages_bad'] == '0', name
        # wall-clock processing time of the last pair: a positive finite number of milliseconds
        assert 0.0 < float(values['last_processing_ms']) < 60_000.0, name
        # pairs per second of sim time: positive, never above the bag's 10 Hz input rate
        assert 0.0 < float(values['rate_hz']) <= SYNTH.rate_hz, name


# ---------------------------------------------------------------------- calibration / bad input
def _set(msg, field, index, value=None, scale=None):
    values = np.array(getattr(msg, field), dtype=np.float64)
    values[index] = values[index] * scale if scale is not None else value
    setattr(msg, field, values)


def _edit_info(side, change):
    def edit(topic, msg, stamp_ns):
        if topic == f'/stereo/{side}/camera_info':
            change(msg)
        return [(topic, msg, stamp_ns)]

    return edit


def _frame_id(msg):
    msg.header.frame_id = 'some_other_frame'


# (edit, expected text): each names the values (fx 224, baseline 0.12 m, 320x240 in the bag)
CALIBRATION_ERRORS = {
    'zero_baseline': (
        _edit_info('right', lambda m: _set(m, 'p', 3, 0.0)),
        'zero baseline: right P[0,3] = 0.0 (fx = 224.0) gives 0 m',
    ),
    'negative_baseline': (
        _edit_info('right', lambda m: _set(m, 'p', 3, scale=-1.0)),
        'negative baseline -0.12 m: right P[0,3] = 26.88',
    ),
    'left_P03_nonzero': (
        _edit_info('left', lambda m: _set(m, 'p', 3, -12.5)),
        'left P[0,3] = -12.5 must be 0',
    ),
    'size_mismatch': (
        _edit_info('right', lambda m: setattr(m, 'width', W + 10)),
        'size mismatch: left 320x240 != right 330x240',
    ),
    'fx_mismatch': (
        _edit_info('right', lambda m: _set(m, 'p', [0, 3], scale=1.05)),
        'fx differs between the projections: left P 224.0 != right P 235.2',
    ),
    'fy_mismatch': (
        _edit_info('right', lambda m: _set(m, 'p', 5, scale=1.05)),
        'fy differs between the projections: left P 224.0 != right P 235.2',
    ),
    'cy_mismatch': (
        _edit_info('right', lambda m: _set(m, 'p', 6, value=H / 2 + 7)),
        'cy differs between the projections: left P 119.5 != right P 127.0',
    ),
    'frame_id_mismatch': (
        _edit_info('left', _frame_id),
        "frame_id mismatch: left image 'stereo_left_optical' != left camera_info 'some_other_frame'",
    ),
    'nan_in_K': (
        _edit_info('right', lambda m: _set(m, 'k', 0, float('nan'))),
        '/stereo/right/camera_info: right camera_info: field k[0] = nan is not finite',
    ),
}


@pytest.fixture(scope='module')
def two_frames(synth, tmp_path_factory):
    """The first two frames of the synthetic bag."""
    keep = sorted(synth[1])[:2]
    return rewrite_bag(
        synth[0],
        tmp_path_factory.mktemp('two') / 'bag',
        lambda topic, msg, stamp_ns: [(topic, msg, stamp_ns)] if stamp_ns in keep else [],
    )


@pytest.mark.parametrize('case', sorted(CALIBRATION_ERRORS))
def test_calibration_error_is_reported_and_pair_not_matched(case, two_frames, tmp_path):
    edit, expected = CALIBRATION_ERRORS[case]
    bag = rewrite_bag(two_frames, tmp_path / 'bad', edit)
    out = replay(bag, tmp_path / 'out', ['disparity'])
    assert '/stereo/disparity' not in out and '/stereo/depth' not in out  # nothing matched
    errors = [s for s in node_statuses(out, '/stereo/disparity_node') if status_level(s) == ERROR]
    assert errors, 'no ERROR diagnostics'
    assert 'calibration' in errors[-1].message and expected in errors[-1].message, errors[-1].message
    values = {kv.key: kv.value for kv in errors[0].values}
    got = [
        values[k] for k in ('calibration', 'pairs_matched', 'pairs_rejected_calibration', 'pairs_processed')
    ]
    assert got == ['ERROR', '1', '1', '0']


def test_point_cloud_node_checks_calibration_too(two_frames, split_run, tmp_path):
    edit, expected = CALIBRATION_ERRORS['zero_baseline']
    disparities = {stamp: msg for stamp, msg in split_run['/stereo/disparity']}

    def with_disparity(topic, msg, stamp_ns):  # a good disparity beside the bad camera_info
        out = edit(topic, msg, stamp_ns)
        if topic == '/stereo/left/camera_info':
            out.append(('/stereo/disparity', disparities[stamp_ns], stamp_ns))
        return out

    bag = rewrite_bag(two_frames, tmp_path / 'bad', with_disparity)
    out = replay(bag, tmp_path / 'out', ['point_cloud'], remaps=[CLOUD_REMAP])
    assert '/stereo/points2' not in out
    errors = [s for s in node_statuses(out, '/stereo/point_cloud_node') if status_level(s) == ERROR]
    assert errors and expected in errors[-1].message


def test_bad_image_is_counted_skipped_and_the_node_keeps_running(synth, tmp_path):
    first = sorted(synth[1])[0]

    def edit(topic, msg, stamp_ns):
        if topic == '/stereo/left/image_rect' and stamp_ns == first:
            msg.encoding = '32FC1'  # the data length no longer matches height * step
        return [(topic, msg, stamp_ns)]

    out = replay(rewrite_bag(synth[0], tmp_path / 'bad', edit), tmp_path / 'out', ['disparity'])
    stamps = [convert.stamp_to_ns(m.header.stamp) for _, m in out['/stereo/disparity']]
    assert stamps == sorted(synth[1])[1:]  # the bad pair skipped, the others matched
    statuses = node_statuses(out, '/stereo/disparity_node')
    assert not any('sync:' in s.message for s in statuses)
    warned = [s for s in statuses if status_level(s) == WARN and 'input:' in s.message]
    assert warned and '/stereo/left/image_rect' in warned[0].message
    assert {kv.key: kv.value for kv in warned[0].values}['messages_bad'] == '1'
    assert status_level(statuses[-1]) == 0  # reported once; the next good pair clears the condition


@pytest.mark.parametrize('encoding', ['mono16', 'bgr8', 'rgb8'])
def test_input_encodings_give_the_mono8_result(encoding, synth, split_run, tmp_path):
    def edit(topic, msg, stamp_ns):
        if topic.endswith('image_rect'):
            grey = convert.image_to_array(msg)
            arr = (
                grey.astype(np.uint16) << 8 if encoding == 'mono16' else np.repeat(grey[..., None], 3, axis=2)
            )
            msg = convert.array_to_image(arr, encoding, stamp_ns, msg.header.frame_id)
        return [(topic, msg, stamp_ns)]

    out = replay(
        rewrite_bag(synth[0], tmp_path / 'enc', edit),
        tmp_path / 'out',
        ['disparity', 'point_cloud'],
        remaps=[CLOUD_REMAP],
    )
    for (_, a), (_, b) in zip(out['/stereo/disparity'], split_run['/stereo/disparity'], strict=True):
        assert a == b
    xyz, rgb = convert.cloud_to_points(out['/stereo/points2'][0][1])
    ref_xyz, ref_rgb = convert.cloud_to_points(split_run['/stereo/points2'][0][1])
    np.testing.assert_array_equal(xyz, ref_xyz)
    np.testing.assert_array_equal(rgb, ref_rgb)  # grey replicated (mono16 scaled) in every case


# -------------------------------------------------------------------------------- sync diagnostics
@pytest.fixture(scope='module')
def offset_bag(synth, tmp_path_factory):
    """7 s at 10 Hz of the first frame, the right image and camera_info stamped 3 ms late."""
    first = sorted(synth[1])[0]
    msgs = {m.topic: deserialize(m.data, m.msgtype) for m in read_messages(synth[0]) if m.stamp_ns == first}
    path = tmp_path_factory.mktemp('offset') / 'bag'
    with BagWriter(path) as writer:
        for i in range(70):
            for side in ('left', 'right'):
                stamp_ns = first + i * 100_000_000 + (3_000_000 if side == 'right' else 0)
                for kind in ('image_rect', 'camera_info'):
                    msg = msgs[f'/stereo/{side}/{kind}']
                    msg.header.stamp = convert.ns_to_stamp(stamp_ns)
                    writer.write(f'/stereo/{side}/{kind}', msg, stamp_ns)
    return path


def test_sync_warning_gives_stamp_offsets_and_the_parameter_to_change(offset_bag, tmp_path):
    out = replay(offset_bag, tmp_path / 'out', ['disparity'])
    assert '/stereo/disparity' not in out
    warnings = [s for s in node_statuses(out, '/stereo/disparity_node') if 'sync:' in s.message]
    assert warnings and all(status_level(s) == WARN for s in warnings)
    # not before 5 s (sync_warn_after_s default) of sim time without a synchronised set
    first_ns = min(m.stamp_ns for m in read_messages(offset_bag))
    warned_ns = [
        log_ns
        for log_ns, arr in out['/diagnostics']
        for s in arr.status
        if s.name == '/stereo/disparity_node' and 'sync:' in s.message
    ]
    assert min(warned_ns) - first_ns >= 5_000_000_000
    text = warnings[-1].message
    assert 'no synchronised input set for' in text
    assert 'left/image_rect and right/image_rect stamps differ by 3.0 ms' in text
    assert 'left/image_rect and right/camera_info stamps differ by 3.0 ms' in text
    assert 'approximate_sync:=true' in text and 'approximate_sync_tolerance_seconds >= 0.004' in text


def test_following_the_sync_advice_matches_every_pair(offset_bag, tmp_path):
    params = {'approximate_sync': True, 'approximate_sync_tolerance_seconds': 0.004}
    out = replay(offset_bag, tmp_path / 'out', ['disparity'], extra_parameters=params)
    assert len(out['/stereo/disparity']) == 70
    assert not any('sync:' in s.message for s in node_statuses(out, '/stereo/disparity_node'))


# ------------------------------------------------------------------------------------- raw input
DISTORTION = [-0.3, 0.05, 0.001, -0.001, 0.0]  # plumb_bob k1 k2 p1 p2 k3 (strong barrel)


def _raw_maps(info):
    """For each raw pixel, where it lies in the rectified image (inverse of the rectification)."""
    K, P = np.reshape(info.k, (3, 3)), np.reshape(info.p, (3, 4))
    pts = np.stack(np.meshgrid(np.arange(W), np.arange(H)), -1).reshape(-1, 1, 2).astype(np.float64)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-6)
    rect = cv2.undistortPoints(pts, K, np.array(DISTORTION), R=np.eye(3), P=P, criteria=criteria)
    rect = rect.reshape(H, W, 2).astype(np.float32)
    return rect[..., 0], rect[..., 1]


def test_raw_distorted_input_is_rectified_from_camera_info(synth, tmp_path):
    _, frames, _ = synth
    infos = {
        side: deserialize(m.data, m.msgtype)
        for side in ('left', 'right')
        for m in read_messages(synth[0], topics=[f'/stereo/{side}/camera_info'])
    }
    maps = {side: _raw_maps(info) for side, info in infos.items()}

    def distort(topic, msg, stamp_ns):
        side = topic.split('/')[2] if topic.startswith('/stereo/') else ''
        if topic.endswith('image_rect'):  # the camera's raw (distorted) image
            raw = cv2.remap(convert.image_to_array(msg), *maps[side], cv2.INTER_LINEAR)
            msg = convert.array_to_image(raw, 'mono8', stamp_ns, msg.header.frame_id)
        elif topic.endswith('camera_info'):
            msg.d = list(DISTORTION)
        return [(topic, msg, stamp_ns)]

    bag = rewrite_bag(synth[0], tmp_path / 'raw', distort)
    out = replay(bag, tmp_path / 'out', ['disparity'], extra_parameters={'rectify': True})
    # pixels whose raw location is inside both raw images with a 3 px margin
    for info in infos.values():
        info.d = list(DISTORTION)
    m1x, m1y, m2x, m2y = convert.camera_infos_to_model(infos['left'], infos['right']).rectification_maps()
    inside = np.ones((H, W), bool)
    for mx, my in ((m1x, m1y), (m2x, m2y)):
        inside &= (mx > 3) & (mx < W - 4) & (my > 3) & (my < H - 4)
    for _, msg in out['/stereo/disparity']:
        frame = frames[convert.stamp_to_ns(msg.header.stamp)]
        disparity_px, _ = convert.msg_to_disparity(msg)
        mask = textured(frame) & inside
        assert mask.sum() > 0.2 * mask.size
        err = np.abs(disparity_px - frame.disparity_px)[mask]
        # missing counted bad: bad-1 <= 3 %, bad-0.5 <= 5 % (measured ~0.4 % / 1.3 %; without the
        # rectification step the same bag gives ~25 % / 42 %)
        assert 1 - (np.isfinite(err) & (err <= 1.0)).mean() <= 0.03
        assert 1 - (np.isfinite(err) & (err <= 0.5)).mean() <= 0.05
    values = {kv.key: kv.value for kv in node_statuses(out, '/stereo/disparity_node')[-1].values}
    assert values['camera_info_rectified'] == 'false' and values['calibration'] == 'OK'


# ------------------------------------------------------------------------------ QoS and lazy mode
def test_qos_defaults_and_overrides(context):
    from rclpy.qos import HistoryPolicy, ReliabilityPolicy, qos_profile_system_default

    node = disparity_node.DisparityNode(context=context)
    try:
        inputs = [s for s in node.subscriptions if s.topic_name != '/parameter_events']
        assert sorted(s.topic_name for s in inputs) == sorted(
            f'/{t}' for t, _ in disparity_node.STEREO_INPUTS
        )
        for sub in inputs:  # sensor-data QoS
            q = sub.qos_profile
            assert (q.reliability, q.history, q.depth) == (
                ReliabilityPolicy.BEST_EFFORT,
                HistoryPolicy.KEEP_LAST,
                5,
            )
        outputs = {p.topic_name: p.qos_profile for p in node.publishers}
        for topic in ('/disparity', '/depth', '/disparity/image'):
            assert outputs[topic].reliability == ReliabilityPolicy.RELIABLE and outputs[topic].depth == 10
    finally:
        node.destroy_node()
    overrides = [
        Parameter('input_qos_reliability', value='reliable'),
        Parameter('input_qos_depth', value=2),
        Parameter('output_qos_reliability', value='best_effort'),
        Parameter('output_qos_history', value='keep_all'),
    ]
    node = disparity_node.DisparityNode(context=context, parameter_overrides=overrides)
    try:
        sub = next(s for s in node.subscriptions if s.topic_name == '/left/image_rect')
        assert (sub.qos_profile.reliability, sub.qos_profile.depth) == (ReliabilityPolicy.RELIABLE, 2)
        pub = next(p for p in node.publishers if p.topic_name == '/disparity')
        assert (pub.qos_profile.reliability, pub.qos_profile.history) == (
            ReliabilityPolicy.BEST_EFFORT,
            HistoryPolicy.KEEP_ALL,
        )
    finally:
        node.destroy_node()
    other = [Parameter('input_qos_history', value='keep_all'), Parameter('output_qos_depth', value=3)]
    node = disparity_node.DisparityNode(context=context, parameter_overrides=other)
    try:
        for sub in (s for s in node.subscriptions if s.topic_name != '/parameter_events'):
            assert sub.qos_profile.history == HistoryPolicy.KEEP_ALL, sub.topic_name
        for topic in ('/disparity', '/depth', '/disparity/image'):
            pub = next(p for p in node.publishers if p.topic_name == topic)
            assert (pub.qos_profile.depth, pub.qos_profile.history) == (3, HistoryPolicy.KEEP_LAST), topic
    finally:
        node.destroy_node()
    node = disparity_node.DisparityNode(  # stereo_image_proc's switch wins over input_qos_*
        context=context, parameter_overrides=[*overrides, Parameter('use_system_default_qos', value=True)]
    )
    try:
        sub = next(s for s in node.subscriptions if s.topic_name == '/left/image_rect')
        assert sub.qos_profile == qos_profile_system_default
        pub = next(p for p in node.publishers if p.topic_name == '/disparity')
        assert (pub.qos_profile.reliability, pub.qos_profile.history) == (
            ReliabilityPolicy.BEST_EFFORT,
            HistoryPolicy.KEEP_ALL,
        )
    finally:
        node.destroy_node()


def test_bad_qos_value_is_refused_at_start(context):
    with pytest.raises(
        ParameterError, match="input_qos_reliability='sometimes'; accepted: best_effort, reliable"
    ):
        disparity_node.DisparityNode(
            context=context, parameter_overrides=[Parameter('input_qos_reliability', value='sometimes')]
        )


def test_lazy_subscription_subscribes_only_while_an_output_is_wanted(context):
    from rclpy.executors import SingleThreadedExecutor
    from stereo_msgs.msg import DisparityImage

    node = disparity_node.DisparityNode(
        context=context, parameter_overrides=[Parameter('lazy_subscription', value=True)]
    )
    reader = rclpy.create_node('reader', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    executor.add_node(reader)

    def inputs():
        return [s for s in node.subscriptions if s.topic_name != '/parameter_events']

    def spin_until(condition, limit=400):
        for _ in range(limit):  # bounded: 400 x 25 ms
            if condition():
                return True
            executor.spin_once(timeout_sec=0.025)
        return condition()

    try:
        assert inputs() == []
        sub = reader.create_subscription(DisparityImage, 'disparity', lambda msg: None, 10)
        assert spin_until(lambda: len(inputs()) == 4)
        reader.destroy_subscription(sub)
        assert spin_until(lambda: inputs() == [])
    finally:
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        reader.destroy_node()


# ------------------------------------------------------------------------------------ colour input
@pytest.fixture(scope='module')
def colour_bag(tmp_path_factory):
    """bgr8 synthetic frames: left/image_rect_color (bgr8) beside mono8 left/ and right/image_rect."""
    path = tmp_path_factory.mktemp('colour')
    config = dataclasses.replace(SYNTH, encoding='bgr8', frames=2)
    seq = write_bag(path / 'bgr', config, progress=False)

    def split(topic, msg, stamp_ns):
        if not topic.endswith('image_rect'):
            return [(topic, msg, stamp_ns)]
        bgr = convert.image_to_array(msg)
        mono = convert.array_to_image(
            cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY), 'mono8', stamp_ns, msg.header.frame_id
        )
        out = [(topic, mono, stamp_ns)]
        if topic == '/stereo/left/image_rect':
            out.append(('/stereo/left/image_rect_color', msg, stamp_ns))
        return out

    return rewrite_bag(path / 'bgr', path / 'split', split), {f.stamp_ns: f for f in seq}


def test_colour_clouds_have_rgb_in_the_right_order(colour_bag, tmp_path):
    bag, frames = colour_bag
    out = replay(bag, tmp_path / 'split', ['disparity', 'point_cloud'])
    combined = replay(bag, tmp_path / 'combined', ['stereo'], extra_parameters={'color_input': True})
    for run in (out, combined):
        assert len(run['/stereo/points2']) == len(frames)
        for _, msg in run['/stereo/points2']:
            frame = frames[convert.stamp_to_ns(msg.header.stamp)]
            _, rgb = convert.cloud_to_points(msg)
            np.testing.assert_array_equal(rgb, frame.left[..., ::-1])  # bgr8 image -> r, g, b
    for (_, a), (_, b) in zip(out['/stereo/points2'], combined['/stereo/points2'], strict=True):
        assert a == b


def test_preset_at_start_with_the_full_config_file(context, tmp_path):
    config = yaml.safe_load((REPO / 'config' / 'disparity_node.yaml').read_text())
    config['/**/disparity_node']['ros__parameters']['preset'] = 'accuracy'
    config['/**/disparity_node']['ros__parameters']['disparity_range'] = 128  # explicit: wins
    path = tmp_path / 'params.yaml'
    path.write_text(yaml.safe_dump(config))
    node = disparity_node.DisparityNode(context=context, cli_args=['--ros-args', '--params-file', str(path)])
    try:
        assert node.params == StereoParams.for_preset('accuracy', disparity_range=128)
        assert (
            node.get_parameter('correlation_window_size').value
            == PRESETS['accuracy']['correlation_window_size']
        )
    finally:
        node.destroy_node()


# ------------------------------------------------------------------------------ diagnostics helper
def test_node_diagnostics_levels_messages_and_publish_on_change(context):
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor

    from mvg_ros.ros.diagnostics import OK, NodeDiagnostics

    node = rclpy.create_node('diag_demo', namespace='/ns', context=context)
    got = []
    node.create_subscription(DiagnosticArray, '/diagnostics', got.append, 10)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        diag = NodeDiagnostics(node, period_s=3600.0)  # no periodic tick in this test: changes only
        diag.count('frames', 3)
        diag.set_value('last_ms', 1.5)
        diag.set_condition('sync', WARN, 'stamps differ')
        diag.set_condition('calibration', ERROR, 'baseline 0')
        diag.set_condition('calibration', ERROR, 'baseline 0')  # unchanged: not published again
        diag.clear_condition('sync')
        for _ in range(200):  # bounded
            if len(got) >= 3:
                break
            executor.spin_once(timeout_sec=0.02)
        assert len(got) == 3
        statuses = [arr.status[0] for arr in got]
        assert [status_level(s) for s in statuses] == [WARN, ERROR, ERROR]
        assert statuses[1].message == 'calibration: baseline 0; sync: stamps differ'
        last = statuses[-1]
        assert last.name == '/ns/diag_demo' and last.message == 'calibration: baseline 0'
        values = {kv.key: kv.value for kv in last.values}
        assert values == {'frames': '3', 'last_ms': '1.5', 'calibration_state': 'ERROR', 'sync_state': 'OK'}
        assert diag.condition('sync') == (OK, '') and diag.level == ERROR
        with pytest.raises(ValueError, match='diagnostic level 7'):
            diag.set_condition('x', 7, 'bad')
    finally:
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()


def test_calibration_recovers_when_a_good_camera_info_arrives(synth, tmp_path):
    first = sorted(synth[1])[0]

    def edit(topic, msg, stamp_ns):  # only the first right camera_info has a zero baseline
        if topic == '/stereo/right/camera_info' and stamp_ns == first:
            _set(msg, 'p', 3, 0.0)
        return [(topic, msg, stamp_ns)]

    out = replay(rewrite_bag(synth[0], tmp_path / 'bad_first', edit), tmp_path / 'out', ['disparity'])
    stamps = [convert.stamp_to_ns(m.header.stamp) for _, m in out['/stereo/disparity']]
    assert stamps == sorted(synth[1])[1:]
    levels = [status_level(s) for s in node_statuses(out, '/stereo/disparity_node')]
    assert ERROR in levels and levels[-1] == 0  # reported, then OK again with the good camera_info


def test_replay_through_the_stereo_nodes_is_byte_identical(synth, tmp_path):
    # /diagnostics carries wall-clock processing times; every other output must be reproducible
    outs = []
    for run in ('a', 'b'):
        out = tmp_path / run / 'out'
        run_bag(synth[0], out, ['disparity', 'point_cloud'], remaps=[CLOUD_REMAP], progress=False,
                exclude=['/diagnostics'])
        outs.append(sorted(p.read_bytes() for p in out.iterdir()))
    assert outs[0] == outs[1]


def test_bench_stereo_prints_every_case_with_a_ratio(capsys):
    # format only (no timing asserted on a shared machine): both sizes, both presets (accuracy
    # lines say so), node vs raw pairs/s with ratio=<float> at the end, the point-cloud line
    import argparse
    import re

    from mvg_ros.bench import stereo as bench

    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    assert bench.run(parser.parse_args(['--pairs', '1', '--frames', '1', '--no-floor'])) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    cases = [ln for ln in lines if ln.startswith('disparity ')]
    got = [
        (m.group(1), m.group(2), m.group(3))
        for m in (re.search(r'preset=(\w+) width=(\d+) height=\d+ disparities=(\d+) ', ln) for ln in cases)
    ]
    assert got == [
        ('compatible', '640', '64'),
        ('accuracy', '640', '64'),
        ('compatible', '1241', '128'),
        ('accuracy', '1241', '128'),
    ]
    for line in cases:
        assert ('accuracy' in line.split(':')[0]) == ('preset=accuracy' in line), line
        m = re.search(r' node_pps=(\d+\.\d+) raw_pps=(\d+\.\d+) raw=\w+ ratio=(\d+\.\d+)$', line)
        assert m, line
        node, raw, ratio = (float(g) for g in m.groups())
        rounding = node / raw * (0.005 / node + 0.005 / raw) + 0.0005  # of the printed decimals
        assert abs(ratio - node / raw) <= rounding, line
    (cloud,) = [ln for ln in lines if ln.startswith('point cloud 640x480')]
    assert re.search(r' ms=\d+\.\d+ xyz_ms=\d+\.\d+ goal_ms=5\.0 ratio=\d+\.\d+$', cloud), cloud
