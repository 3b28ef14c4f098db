"""mvg_ros.core.stereo / disparity_metrics / middlebury / mvg_ros.stereo_eval_cli against exact expectations.

Synthetic pairs are built from random texture with known per-pixel disparity; the Middlebury
test runs on ../shared/data/middlebury_v2 (skipped if absent) and checks the issue's goals.
"""

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from mvg_ros.cli import main as cli_main
from mvg_ros.core.camera import StereoCameraModel
from mvg_ros.core.disparity_metrics import bad_pixel_pct, density_pct, end_point_error, score_disparity
from mvg_ros.core.middlebury import find_scenes, load_scene
from mvg_ros.core.params import specs_of
from mvg_ros.core.stereo import (
    PRESETS,
    StereoMatcher,
    StereoParams,
    colorize_disparity,
    disparity_to_depth,
    disparity_to_points,
    edge_aware_filter,
    fill_holes,
    valid_window,
)
from mvg_ros.errors import ConversionError, DatasetError, ParameterError
from mvg_ros.stereo_eval_cli import evaluate

MIDDLEBURY = Path(__file__).resolve().parents[2] / 'shared' / 'data' / 'middlebury_v2'
ANCHOR_BAD1 = {'tsukuba': 21.6, 'venus': 15.8, 'teddy': 21.8, 'cones': 16.7}  # issue 4, SGBM defaults


def textured_pair(h=120, w=200, d_bg=8, d_fg=20, box=(60, 30, 130, 90), seed=0):
    """Left/right grey pair of a background plane (d_bg) and a box in front (d_fg) with exact GT.

    Returns left, right, gt disparity (left view), mask of left pixels visible in the right image.
    """
    rng = np.random.default_rng(seed)

    def texture(width):
        t = rng.integers(0, 256, (h, width)).astype(np.float32)
        return np.clip(cv2.GaussianBlur(t, (0, 0), 1.0) * 1.8 - 100, 0, 255)

    bg, fg = texture(w + 64), texture(w + 64)
    x0, y0, x1, y1 = box
    cols = np.arange(w)
    right = bg[:, cols + 32].copy()
    left = bg[:, cols + 32 - d_bg].copy()
    right[y0:y1, x0 - d_fg:x1 - d_fg] = fg[y0:y1, 32 + x0 - d_fg:32 + x1 - d_fg]
    left[y0:y1, x0:x1] = fg[y0:y1, 32 + x0 - d_fg:32 + x1 - d_fg]
    gt = np.full((h, w), d_bg, np.float32)
    gt[y0:y1, x0:x1] = d_fg
    visible = cols[None, :] - gt >= 0
    occluded = np.zeros((h, w), bool)
    occluded[y0:y1, x0 - d_fg + d_bg:x0] = True  # background hidden behind the box in the right view
    return left.astype(np.uint8), right.astype(np.uint8), gt, visible & ~occluded


# ---------------------------------------------------------------- parameters

SIP_DEFAULTS = {  # stereo_image_proc (Jazzy) disparity_node: name -> (default, low, high, step)
    'stereo_algorithm': (0, 0, 1, 1), 'prefilter_size': (9, 5, 255, 2), 'prefilter_cap': (31, 1, 63, 1),
    'correlation_window_size': (15, 5, 255, 2), 'min_disparity': (0, -2048, 2048, 1),
    'disparity_range': (64, 32, 4096, 16), 'texture_threshold': (10, 0, 10000, 1),
    'speckle_size': (100, 0, 1000, 1), 'speckle_range': (4, 0, 31, 1), 'disp12_max_diff': (0, 0, 128, 1),
    'sgbm_mode': (0, 0, 3, 1), 'uniqueness_ratio': (15.0, 0.0, 100.0, 0), 'P1': (200.0, 0.0, 4000.0, 0),
    'P2': (400.0, 0.0, 4000.0, 0),
}


def test_params_match_stereo_image_proc():
    specs = specs_of(StereoParams)
    defaults = StereoParams()
    for name, (default, low, high, step) in SIP_DEFAULTS.items():
        _, ps = specs[name]
        assert getattr(defaults, name) == default and type(getattr(defaults, name)) is type(default), name
        assert (ps.low, ps.high, ps.step) == (low, high, step), name
        assert ps.description
    assert defaults.preset == 'compatible'
    assert not (defaults.full_width or defaults.lr_check or defaults.fill_holes or defaults.edge_filter)


@pytest.mark.parametrize(
    ('overrides', 'match'),
    [
        ({'correlation_window_size': 16}, r'correlation_window_size = 16 must be odd'),
        ({'prefilter_size': 8}, r'prefilter_size = 8 must be odd'),
        ({'disparity_range': 40}, r'disparity_range = 40 must be a multiple of 16'),
        ({'P1': 500.0, 'P2': 400.0}, r'P2 = 400 must be >= P1 = 500'),
        ({'prefilter_cap': 0}, r'prefilter_cap = 0 is outside \[1, 63\]'),
        ({'disparity_range': 8192}, r'disparity_range = 8192 is outside \[32, 4096\]'),
        ({'min_disparity': -3000}, r'min_disparity = -3000 is outside'),
        ({'uniqueness_ratio': 101.0}, r'uniqueness_ratio = 101.0 is outside \[0, 100\]'),
        ({'sgbm_mode': 4}, r'sgbm_mode = 4 is outside \[0, 3\]'),
        ({'stereo_algorithm': 1.5}, r'stereo_algorithm = 1.5 must be an integer'),
        ({'speckle_size': True}, r'speckle_size = True must be an integer'),
        ({'P1': float('nan')}, r'P1 = nan must be finite'),
        ({'lr_check': 'yes'}, r"lr_check = 'yes' must be true or false"),
        ({'preset': 'fast'}, r"preset = 'fast': accepted 'compatible', 'accuracy'"),
    ],
)
def test_params_rejected_with_reason(overrides, match):
    with pytest.raises(ParameterError, match=match):
        StereoParams(**overrides)


def test_presets():
    acc = StereoParams.for_preset('accuracy')
    assert acc.preset == 'accuracy'
    for name, value in PRESETS['accuracy'].items():
        assert getattr(acc, name) == value
    assert StereoParams.for_preset('compatible') == StereoParams()
    tuned = StereoParams.for_preset('accuracy', disparity_range=128, edge_filter=False)
    assert tuned.disparity_range == 128 and not tuned.edge_filter and tuned.fill_holes
    with pytest.raises(ParameterError, match=r"preset = 'best'"):
        StereoParams.for_preset('best')
    with pytest.raises(ParameterError, match=r'unknown stereo parameter\(s\) window'):
        StereoParams.for_preset('accuracy', window=5)
    with pytest.raises(ParameterError, match=r'must be odd'):
        StereoParams.for_preset('accuracy', correlation_window_size=6)
    with pytest.raises(dataclasses.FrozenInstanceError):
        acc.P1 = 3.0  # type: ignore[misc]


def test_valid_window_formula():
    p = StereoParams()  # window 15 -> border 7; range 64
    assert valid_window(p, 640, 480) == (64 + 7 - 1, 7, (640 - 1 - 7) - 70, (480 - 1 - 7) - 7)
    neg = StereoParams(min_disparity=-16, correlation_window_size=9)
    left = 64 - 16 + 4 - 1
    assert valid_window(neg, 320, 240) == (left, 4, (320 - 1 - 16) - left, (240 - 1 - 4) - 4)
    assert StereoParams(min_disparity=5).max_disparity == 68


# ---------------------------------------------------------------- matching

def _raw_opencv(p: StereoParams, left, right):
    """OpenCV called directly with stereo_image_proc's parameter meaning (independent of the module)."""
    if p.stereo_algorithm == 0:
        m = cv2.StereoBM.create(p.disparity_range, p.correlation_window_size)
        m.setPreFilterSize(p.prefilter_size)
        m.setPreFilterCap(p.prefilter_cap)
        m.setMinDisparity(p.min_disparity)
        m.setUniquenessRatio(int(p.uniqueness_ratio))
        m.setTextureThreshold(p.texture_threshold)
        m.setSpeckleWindowSize(p.speckle_size)
        m.setSpeckleRange(p.speckle_range)
    else:
        m = cv2.StereoSGBM.create(
            minDisparity=p.min_disparity, numDisparities=p.disparity_range,
            blockSize=p.correlation_window_size, P1=int(p.P1), P2=int(p.P2),
            disp12MaxDiff=p.disp12_max_diff, preFilterCap=p.prefilter_cap,
            uniquenessRatio=int(p.uniqueness_ratio), speckleWindowSize=p.speckle_size,
            speckleRange=p.speckle_range, mode=p.sgbm_mode,
        )
    return m.compute(left, right)


@pytest.mark.parametrize(
    'overrides',
    [
        {},
        {'stereo_algorithm': 1},
        {'stereo_algorithm': 1, 'sgbm_mode': 2, 'correlation_window_size': 5, 'P1': 100.0, 'P2': 900.0,
         'disp12_max_diff': 2, 'uniqueness_ratio': 12.7},
        {'stereo_algorithm': 0, 'min_disparity': 4, 'disparity_range': 32, 'prefilter_size': 15,
         'texture_threshold': 50, 'speckle_size': 0},
    ],
)
def test_compatible_equals_opencv(overrides):
    left, right, _, _ = textured_pair()
    p = StereoParams.for_preset('compatible', **overrides)
    matcher = StereoMatcher(p)
    raw = _raw_opencv(p, left, right)
    assert np.array_equal(matcher.compute_raw(left, right), raw)
    d = matcher.compute(left, right)
    invalid = raw < p.min_disparity * 16
    assert d.dtype == np.float32 and d.shape == left.shape
    assert np.array_equal(np.isnan(d), invalid) and invalid.any() and not invalid.all()
    assert np.array_equal(d[~invalid], raw[~invalid].astype(np.float32) / 16)


def test_matchers_find_the_synthetic_disparity():
    left, right, gt, visible = textured_pair()
    inner = visible.copy()
    inner[:, :72] = False  # compatible leaves the first min + range columns invalid
    inner[:8], inner[-8:], inner[:, -8:] = False, False, False
    for preset, bound in (('compatible', 5.0), ('accuracy', 2.0)):
        d = StereoMatcher(StereoParams.for_preset(preset, stereo_algorithm=1)).compute(left, right)
        assert bad_pixel_pct(d, gt, 1.0, inner) < bound, preset
    acc = StereoMatcher(StereoParams.for_preset('accuracy')).compute(left, right)
    assert np.isfinite(acc).all()  # hole filling: dense
    assert bad_pixel_pct(acc, gt, 1.0, visible) < 3.0  # full_width: the left columns too
    lr = StereoParams.for_preset('accuracy', lr_check=True, fill_holes=False, edge_filter=False)
    d_lr = StereoMatcher(lr).compute(left, right)
    occluded = ~visible & (np.arange(left.shape[1])[None, :] >= 8)
    assert np.isnan(d_lr[occluded]).mean() > 0.8  # the explicit check drops occluded pixels
    assert bad_pixel_pct(d_lr, gt, 1.0, visible & np.isfinite(d_lr)) < 1.0


def test_matcher_rejects_bad_images():
    m = StereoMatcher()
    img = np.zeros((50, 80), np.uint8)
    with pytest.raises(ConversionError, match=r'differ in size'):
        m.compute(img, np.zeros((50, 81), np.uint8))
    with pytest.raises(ConversionError, match=r'left image must be grey uint8'):
        m.compute(np.zeros((50, 80, 3), np.uint8), img)
    with pytest.raises(ConversionError, match=r'right image must be grey uint8'):
        m.compute(img, img.astype(np.float32))
    with pytest.raises(ParameterError, match=r'OpenCV rejected the matcher parameters for a 80x50 pair'):
        StereoMatcher(StereoParams(correlation_window_size=101)).compute(img, img)


def test_fill_holes_takes_background():
    nan = np.nan
    d = np.array([[nan, 5, nan, nan, 9, nan], [nan, nan, nan, nan, nan, nan], [3, nan, 7, 7, nan, 2]],
                 np.float32)
    out = fill_holes(d)
    expected = np.array([[5, 5, 5, 5, 9, 9], [nan] * 6, [3, 3, 7, 7, 2, 2]], np.float32)
    assert np.array_equal(out, expected, equal_nan=True)
    assert np.isnan(d[0, 0])  # input untouched


def test_edge_aware_filter_snaps_disparity_to_image_edge():
    h, w = 40, 60
    guide = np.full((h, w), 40, np.uint8)
    guide[:, 30:] = 200  # image edge at x = 30
    d = np.full((h, w), 10.0, np.float32)
    d[:, 28:] = 20.0  # fattened foreground: disparity edge 2 px left of the image edge
    d[5, 45] = np.nan
    out = edge_aware_filter(d, guide, radius=4, sigma_color=10.0)
    assert np.array_equal(out[:, :30], np.full((h, 30), 10.0, np.float32))
    assert np.array_equal(out[:, 30:], np.full((h, 30), 20.0, np.float32))
    flat = np.full((h, w), 12.5, np.float32)
    assert np.array_equal(edge_aware_filter(flat, guide, 4, 10.0), flat)


# ---------------------------------------------------------------- geometry

def test_depth_and_points_on_a_plane_are_exact():
    model = StereoCameraModel.from_rectified(64, 48, fx=500.0, cx=31.5, cy=23.5, baseline_m=0.125, fy=400.0)
    z_m = 2.5
    d = np.full((48, 64), model.fx * model.baseline_m / z_m, np.float32)  # 25 px
    d[0, 0], d[1, 1], d[2, 2] = np.nan, 0.0, -3.0
    depth = disparity_to_depth(d, model.fx, model.baseline_m)
    assert depth.dtype == np.float32
    assert np.isnan(depth[[0, 1, 2], [0, 1, 2]]).all()
    ok = np.isfinite(depth)
    assert ok.sum() == 48 * 64 - 3 and np.all(depth[ok] == np.float32(z_m))
    np.testing.assert_allclose(depth, model.depth_from_disparity(d), rtol=1e-6)
    xyz = disparity_to_points(d, model)
    assert xyz.shape == (48, 64, 3) and xyz.dtype == np.float32
    v, u = np.mgrid[0:48, 0:64]
    np.testing.assert_allclose(xyz[..., 0][ok], ((u - 31.5) * z_m / 500.0)[ok], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(xyz[..., 1][ok], ((v - 23.5) * z_m / 400.0)[ok], rtol=1e-6, atol=1e-7)
    assert np.isnan(xyz[0, 0]).all() and np.isnan(xyz[1, 1]).all()
    same = disparity_to_points(d, fx=500.0, fy=400.0, cx=31.5, cy=23.5, baseline_m=0.125)
    assert np.array_equal(same, xyz, equal_nan=True)
    with pytest.raises(ParameterError, match=r'needs a camera model'):
        disparity_to_points(d, fx=500.0)


def test_depth_with_principal_point_offset_matches_camera_model():
    model = StereoCameraModel.from_rectified(32, 24, fx=300.0, cx=15.0, cy=11.0, baseline_m=0.2)
    p = model.right.P.copy()
    p[0, 2] = 12.0  # right cx 12 -> delta_cx = 3
    shifted = StereoCameraModel(model.left, dataclasses.replace(model.right, P=p))
    d = np.linspace(4, 40, 32 * 24, dtype=np.float32).reshape(24, 32)
    depth = disparity_to_depth(d, shifted.fx, shifted.baseline_m, shifted.delta_cx)
    np.testing.assert_allclose(depth, shifted.depth_from_disparity(d), rtol=1e-6)
    xyz = disparity_to_points(d, shifted)
    np.testing.assert_allclose(xyz[..., 2], depth, rtol=1e-6)


def test_colorize_disparity():
    d = np.array([[0.0, 32.0, 64.0, np.nan]], np.float32)
    bgr = colorize_disparity(d, 0.0, 64.0)
    assert bgr.shape == (1, 4, 3) and bgr.dtype == np.uint8
    assert np.all(bgr[0, 3] == 0) and bgr[0, :3].max() > 0
    assert not np.array_equal(bgr[0, 0], bgr[0, 2])
    below = colorize_disparity(np.array([[-5.0, 100.0]], np.float32), 0.0, 64.0)
    assert np.array_equal(below[0, 0], bgr[0, 0]) and np.array_equal(below[0, 1], bgr[0, 2])  # clipped
    with pytest.raises(ParameterError, match=r'max 3.0 must exceed min 3.0'):
        colorize_disparity(d, 3.0, 3.0)


# ---------------------------------------------------------------- metrics

def test_metrics_on_hand_made_arrays():
    nan = np.nan
    gt = np.array([[10, 10, 10, 10], [20, 20, nan, 20]], np.float32)
    est = np.array([[10.5, 11.5, 13, nan], [20, 22.5, 5, 21]], np.float32)
    mask = np.array([[1, 1, 1, 1], [1, 1, 1, 0]], bool)
    # evaluated: 6 pixels (gt NaN and mask-out excluded); errors .5 1.5 3 miss 0 2.5
    assert bad_pixel_pct(est, gt, 1.0, mask) == pytest.approx(100 * 4 / 6)
    assert bad_pixel_pct(est, gt, 2.0, mask) == pytest.approx(100 * 3 / 6)
    assert end_point_error(est, gt, mask) == pytest.approx((0.5 + 1.5 + 3 + 0 + 2.5) / 5)
    assert density_pct(est, gt, mask) == pytest.approx(100 * 5 / 6)
    s = score_disparity(est, gt)
    assert s.n_pixels == 7 and s.bad1_pct == pytest.approx(100 * 4 / 7)
    assert np.isnan(bad_pixel_pct(est, gt, 1.0, np.zeros_like(mask)))
    with pytest.raises(ParameterError, match=r'differ in shape'):
        bad_pixel_pct(est, gt[:, :3])
    with pytest.raises(ParameterError, match=r'mask \(2, 3\)'):
        density_pct(est, gt, mask[:, :3])


# ---------------------------------------------------------------- Middlebury loader and CLI

def _write_scene(path: Path, scale=4):
    left, right, gt, visible = textured_pair(h=60, w=120, box=(50, 15, 90, 45), d_bg=6, d_fg=14)
    path.mkdir(parents=True)
    cv2.imwrite(str(path / 'imL.png'), cv2.cvtColor(left, cv2.COLOR_GRAY2BGR))
    cv2.imwrite(str(path / 'imR.png'), cv2.cvtColor(right, cv2.COLOR_GRAY2BGR))
    raw = (gt * scale).astype(np.uint8)
    raw[:, :2] = 0  # unknown
    cv2.imwrite(str(path / 'groundtruth.png'), raw)
    cv2.imwrite(str(path / 'nonocc.png'), visible.astype(np.uint8) * 255)
    cv2.imwrite(str(path / 'all.png'), np.full(gt.shape, 255, np.uint8))
    disc = np.where(visible, 128, 0).astype(np.uint8)
    disc[:, 48:52] = 255
    cv2.imwrite(str(path / 'disc.png'), disc)
    (path / 'info.txt').write_text(f'{scale}\n60')
    return left, gt, visible


def test_middlebury_loader(tmp_path):
    left, gt, visible = _write_scene(tmp_path / 'boxes')
    scene = load_scene(tmp_path / 'boxes')
    assert scene.name == 'boxes' and scene.scale == 4.0
    assert np.array_equal(scene.left_gray, left)
    assert np.isnan(scene.disparity_px[:, :2]).all()
    assert np.array_equal(scene.disparity_px[:, 2:], gt[:, 2:])
    assert np.array_equal(scene.masks['nonocc'], visible)
    assert scene.masks['disc'].sum() == 4 * 60 and scene.masks['all'].all()
    assert find_scenes(tmp_path) == [tmp_path / 'boxes']
    (tmp_path / 'boxes' / 'nonocc.png').unlink()
    with pytest.raises(DatasetError, match=r'boxes/nonocc\.png: image file missing'):
        load_scene(tmp_path / 'boxes')
    (tmp_path / 'boxes' / 'info.txt').write_text('scale?\n')
    with pytest.raises(DatasetError, match=r'info\.txt line 1 must be the disparity scale'):
        load_scene(tmp_path / 'boxes')
    (tmp_path / 'empty').mkdir()
    with pytest.raises(DatasetError, match=r'no scene folder with imL\.png under .*empty'):
        find_scenes(tmp_path / 'empty')


def test_eval_stereo_cli(tmp_path, capsys):
    _write_scene(tmp_path / 'data' / 'boxes')
    assert cli_main(['eval-stereo', str(tmp_path / 'data'), '--preset', 'accuracy', '--json']) == 0
    out = json.loads(capsys.readouterr().out)
    assert out['mask'] == 'nonocc' and out['preset'] == 'accuracy'
    assert set(out['scenes']['boxes']) == {'bad1_pct', 'bad2_pct', 'epe_px', 'density_pct'}
    assert out['scenes']['boxes']['bad1_pct'] < 5.0 and out['mean'] == out['scenes']['boxes']
    assert cli_main(['eval-stereo', str(tmp_path / 'data'), '--preset', 'compatible',
                     '--set', 'stereo_algorithm=1', '--mask', 'all']) == 0
    table = capsys.readouterr().out
    assert 'mask all' in table and '> N px or no estimate' in table and 'stereo_algorithm=1' in table
    assert cli_main(['eval-stereo', str(tmp_path / 'data'), '--set', 'window=3']) == 1
    assert 'expected FIELD=VALUE' in capsys.readouterr().err
    assert cli_main(['eval-stereo', str(tmp_path / 'missing')]) == 1
    assert 'is not a directory' in capsys.readouterr().err


@pytest.mark.skipif(not MIDDLEBURY.is_dir(), reason=f'real Middlebury data not found at {MIDDLEBURY}')
def test_middlebury_goals_and_anchor():
    acc = evaluate(str(MIDDLEBURY), StereoParams.for_preset('accuracy'))
    bad1 = {name: v['bad1_pct'] for name, v in acc['scenes'].items()}
    assert set(bad1) == set(ANCHOR_BAD1)
    assert acc['mean']['bad1_pct'] <= 8.0, bad1
    assert max(bad1.values()) <= 12.0, bad1
    assert all(v['density_pct'] == 100.0 for v in acc['scenes'].values())
    anchor = evaluate(str(MIDDLEBURY), StereoParams.for_preset('compatible', stereo_algorithm=1))
    for name, expected in ANCHOR_BAD1.items():
        assert abs(anchor['scenes'][name]['bad1_pct'] - expected) <= 0.5, (name, anchor['scenes'][name])
