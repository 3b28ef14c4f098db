"""The disparity node's search-range advice and ``disparity_range_auto`` against synthetic ground truth.

The scene: the synthetic street (640x480, fx 448 px) with a 1.4 m baseline, so the road in front of
the camera reaches ~210 px of disparity while the median is ~47 px. Sparse feature matches miss
that near road (their 99th percentile is 76-92 px, under 1 % of them past 96 px): the node used to
advise from them alone and so said nothing here (elsewhere far too little: a scene reaching 211 px
got ``disparity_range >= 112``).
Now the dense result's saturation at the top of the range and a wide half-resolution search give
the advice (1.25 x the highest credible disparity, next multiple of 16), and
``disparity_range_auto`` grows the range in use to it. Measured on this scene (accuracy preset,
start range 96): advice ``disparity_range >= 272`` for a true maximum of 209.6 px; bad-1 (1 px,
non-occluded pixels) 36 % at a fixed 96, 14 % once auto has grown the range to 256 (from the
second pair on).
"""

from __future__ import annotations

import re

import numpy as np
import pytest
from rclpy.parameter import Parameter

from mvg_ros.bag.io import deserialize, read_messages
from mvg_ros.bag.runner import run_bag
from mvg_ros.bag.synth_bag import write_bag
from mvg_ros.core.disparity_metrics import score_disparity
from mvg_ros.core.disparity_range import (
    ProbeResult,
    RangeAutoParams,
    advise_range,
    confirms_saturation,
    probe_disparities,
    saturated_share,
    suggest_range,
)
from mvg_ros.core.synth import SynthConfig
from mvg_ros.errors import ParameterError
from mvg_ros.ros import convert, disparity_node
from mvg_ros.ros.diagnostics import OK, WARN

NEAR = SynthConfig(
    scene='street', trajectory='straight', frames=4, width=640, height=480, baseline_m=1.4, seed=1
)
START_RANGE = 96
NODE = '/stereo/disparity_node'


@pytest.fixture(scope='module')
def near(tmp_path_factory):
    """(bag path, {stamp_ns: frame with ground truth}, true maximum disparity px)."""
    path = tmp_path_factory.mktemp('near') / 'street'
    seq = write_bag(path, NEAR, progress=False)
    frames = {f.stamp_ns: f for f in seq}
    return path, frames, max(float(np.nanmax(f.disparity_px)) for f in frames.values())


def replay(bag, out, monkeypatch, **params):
    monkeypatch.setattr(disparity_node, 'RANGE_CHECK_EVERY', 2)  # the sparse matches looked at again
    summary = run_bag(
        bag, out, 'disparity', progress=False,
        extra_parameters={'preset': 'accuracy', 'disparity_range': START_RANGE, **params},
    )
    assert not summary.lost, summary.format()
    disparities, statuses = [], []
    for m in read_messages(out, ['/stereo/disparity', '/diagnostics']):
        msg = deserialize(m.data, m.msgtype)
        if m.topic == '/diagnostics':
            statuses += [s for s in msg.status if s.name == NODE]
        else:
            disparities.append(msg)
    return summary, disparities, statuses


def bad1(frames, msg):
    """bad-1 % of a DisparityImage against its frame's ground truth (non-occluded pixels)."""
    stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
    d = np.frombuffer(msg.image.data, np.float32).reshape(msg.image.height, msg.image.width).copy()
    d[d < msg.min_disparity] = np.nan
    f = frames[stamp]
    return score_disparity(d, f.disparity_px, f.nonocc).bad1_pct


def values(status):
    return {kv.key: kv.value for kv in status.values}


# ------------------------------------------------------------------------------- pure pieces
def test_suggestions_have_a_margin_and_a_saturated_result_is_a_lower_bound():
    assert suggest_range(209.6, 0, 96) == (0, 272)  # 1.25 x 209.6 = 262 -> next multiple of 16
    assert suggest_range(100.0, 0, 64) == (0, 128)
    assert suggest_range(95.0, 0, 96, lower_bound=True) == (0, 144)  # at least 1.5 x the range
    # saturated, nothing seen past the range: a lower bound, said so
    advice = advise_range(0, 96, 2.5, True)
    assert advice.disparity_range == 144 and advice.lower_bound and advice.highest_px is None
    assert 'how far is unknown' in advice.text and 'disparity_range >= 144 at least' in advice.text
    # saturated, the wide search saw 207.5 px: 1.25 x that
    probe = ProbeResult(highest_px=207.5, reach_px=382.0, saturated=False, beyond_pct=30.0)
    advice = advise_range(0, 96, 2.5, True, probe)
    assert advice.disparity_range == 272 and not advice.lower_bound
    assert 'the scene reaches 207.5 px' in advice.text and 'disparity_range >= 272 covers that' in advice.text
    # the wide search saturated too: a lower bound at its reach, and at least a 1.5 x step
    advice = advise_range(0, 96, 2.5, True, ProbeResult(382.0, 382.0, True, 60.0))
    assert advice.lower_bound and advice.disparity_range == 480 and 'reaches past 382 px' in advice.text
    # saturation alone warns, whatever the sparse matches say (here: nothing) ...
    assert advise_range(0, 96, 0.0, False) is None
    # ... unless the wide search refutes it: nothing past the range (repetitive or blank texture)
    assert not confirms_saturation(ProbeResult(42.0, 382.0, False, 0.0))
    assert advise_range(0, 64, 0.6, True, ProbeResult(42.0, 382.0, False, 0.0)) is None
    with pytest.raises(ParameterError, match='multiple of 16'):
        RangeAutoParams(disparity_range_max=250)


def test_saturated_share_counts_textured_valid_pixels_at_the_top_in_both_formats():
    rng = np.random.default_rng(3)
    left = (rng.random((120, 160)) * 255).astype(np.uint8)  # textured everywhere
    d = np.full((120, 160), 40.0, np.float32)
    d[:, :8] = 95.0  # 8 of 160 columns at the top of 0..95: 5 %
    d[:, 8:10] = np.nan
    x16 = np.where(np.isfinite(d), d * 16, -16).astype(np.int16)
    share = saturated_share(left, 0, 96, disparity_px=d)
    assert share == pytest.approx(8 / 158) and saturated_share(left, 0, 96, disparity_x16=x16) == share
    assert saturated_share(left, 0, 112, disparity_px=d) == 0.0
    blank = np.full_like(left, 150)  # no texture: its disparities say nothing
    assert saturated_share(blank, 0, 96, disparity_px=d) == 0.0


def test_the_wide_search_measures_how_far_the_scene_reaches(near):
    _, frames, true_max = near
    f = next(iter(frames.values()))
    probe = probe_disparities(f.left, f.right, 0, 384, 95)
    gt = f.disparity_px[np.isfinite(f.disparity_px)]
    assert not probe.saturated and probe.beyond_pct > 10.0
    assert abs(probe.highest_px - np.percentile(gt, 99.5)) < 5.0  # within 5 px of the truth's 99.5th
    assert 1.25 * probe.highest_px >= true_max


# ------------------------------------------------------------------------------- the node
def test_fixed_range_warns_all_along_with_a_range_covering_the_true_maximum(near, tmp_path, monkeypatch):
    bag, frames, true_max = near
    summary, disparities, statuses = replay(bag, tmp_path / 'fixed', monkeypatch)
    text = summary.node_status[NODE]
    assert text.startswith('WARN range: ') and 'sit at the top of the search range 0..95 px' in text, text
    advised = int(re.search(r'disparity_range >= (\d+)', text).group(1))
    assert advised >= true_max and advised % 16 == 0, (advised, true_max)  # 272 >= 209.6
    assert ' (or set disparity_range_auto: true)' in text
    # it keeps warning while the result is saturated (sparse matches re-checked every 2nd pair,
    # all of them inside the range): every status after the first pair says WARN range
    after_first = [s for s in statuses if values(s).get('pairs_processed', '0') != '0']
    assert after_first and all(values(s).get('range_state') == 'WARN' for s in after_first)
    assert all(values(s)['disparity_range_in_use'] == '96' for s in after_first)
    assert float(values(statuses[-1])['range_saturated_pct']) >= 0.5
    assert all(m.max_disparity == 95.0 for m in disparities)
    fixed_bad1 = np.mean([bad1(frames, m) for m in disparities])
    assert fixed_bad1 > 30.0, fixed_bad1  # measured 36.1 %


def test_auto_range_grows_once_to_cover_the_scene_and_bad1_drops(near, tmp_path, monkeypatch, capfd):
    bag, frames, true_max = near
    _, fixed, _ = replay(bag, tmp_path / 'fixed', monkeypatch)
    summary, auto, statuses = replay(bag, tmp_path / 'auto', monkeypatch, disparity_range_auto=True)
    assert summary.node_status == {}, summary.format()  # grown: no longer saturated, no warning
    assert len(auto) == len(fixed) == NEAR.frames
    # the first pair is matched at the start range; from the second on at 256 (the cap)
    assert auto[0].max_disparity == 95.0
    assert all(m.max_disparity == 255.0 >= true_max for m in auto[1:]), [m.max_disparity for m in auto]
    last = values(statuses[-1])
    assert last['disparity_range_in_use'] == '256' and last.get('range_state') == 'OK'
    fixed_bad1 = np.mean([bad1(frames, m) for m in fixed[1:]])
    auto_bad1 = np.mean([bad1(frames, m) for m in auto[1:]])
    # measured 36.1 % -> 14.4 %
    assert auto_bad1 < fixed_bad1 - 15.0 and auto_bad1 < 20.0, (fixed_bad1, auto_bad1)
    err = capfd.readouterr().err
    assert err.count('disparity_range_auto: disparity_range in use 96 -> 256') == 1, err


def pair_msgs(frame, model):
    infos = convert.model_to_camera_infos(model, frame.stamp_ns)
    images = [
        convert.array_to_image(img, 'mono8', frame.stamp_ns, info.header.frame_id)
        for img, info in zip((frame.left, frame.right), infos, strict=True)
    ]
    return (*images, *infos)


def test_auto_range_at_run_time_keeps_the_start_value_and_goes_back_to_it(near, context):
    _, frames, _ = near
    model = NEAR.camera_model()
    node = disparity_node.DisparityNode(
        context=context,
        subscribe=False,
        parameter_overrides=[
            Parameter('preset', value='accuracy'),
            Parameter('disparity_range', value=START_RANGE),
            Parameter('disparity_range_auto', value=True),
            Parameter('disparity_range_max', value=160),
        ],
    )
    try:
        first, second, third = list(frames.values())[:3]
        assert node.process(pair_msgs(first, model))
        assert node.matcher.params.disparity_range == 160  # the advice (272) capped at the maximum
        assert node.get_parameter('disparity_range').value == START_RANGE  # the start value stays
        assert node.diag.values['disparity_range_in_use'] == '160'
        assert node.process(pair_msgs(second, model))  # 160 < 210 px: still saturated, at the cap
        assert node.matcher.params.disparity_range == 160
        level, text = node.diag.condition('range')
        assert level == WARN and 'sit at the top of the search range 0..159 px' in text, text
        assert 'disparity_range >= 272 covers that' in text
        assert text.endswith('; disparity_range_auto stopped at disparity_range_max 160: raise it'), text
        assert node.set_parameters([Parameter('disparity_range_max', value=224)])[0].successful
        assert node.process(pair_msgs(third, model))  # grows on the next saturated pair
        assert node.matcher.params.disparity_range == 224 and node.diag.condition('range')[0] == OK
        assert node.set_parameters([Parameter('disparity_range_auto', value=False)])[0].successful
        assert node.matcher.params.disparity_range == START_RANGE == node.params.disparity_range
        assert node.diag.values['disparity_range_in_use'] == str(START_RANGE)
        result = node.set_parameters([Parameter('disparity_range_max', value=250)])[0]
        assert not result.successful  # off the step grid
    finally:
        node.destroy_node()


def test_no_warning_and_no_growth_when_the_scene_fits(tmp_path, monkeypatch):
    # the everyday rig (0.12 m baseline, disparities up to ~34 px), noisy, a quarter textureless
    config = SynthConfig(
        scene='yard', trajectory='handheld', frames=4, width=320, height=240, seed=3, textureless=0.25,
        noise_sigma=2.0,
    )
    write_bag(tmp_path / 'fits', config, progress=False)
    for preset in ('compatible', 'accuracy'):
        summary = run_bag(
            tmp_path / 'fits', tmp_path / preset, 'disparity', progress=False,
            extra_parameters={'preset': preset, 'disparity_range_auto': True},
        )
        assert summary.node_status == {}, summary.format()
        statuses = [
            deserialize(m.data, m.msgtype).status[0]
            for m in read_messages(tmp_path / preset, ['/diagnostics'])
        ]
        assert values(statuses[-1])['disparity_range_in_use'] == '64', preset
