"""mvg_ros.core.features: grid detection, KLT tracking, stereo matching and triangulation vs ground truth.

Data: a blurred-noise image (textured everywhere, exact sub-pixel shifts by Fourier phase) and two
frames of a rendered corridor (640x480, sensor noise 1 grey level) whose ``disparity_px`` /
``depth_m`` / ``T_world_cam`` are exact. Every bound below says what was measured when it was set.
"""

import dataclasses

import cv2
import numpy as np
import pytest

from mvg_ros.core.features import (
    DETECTORS,
    FeatureParams,
    align_affine,
    detect,
    make_templates,
    match_stereo,
    track,
    triangulate,
)
from mvg_ros.core.lie import inv_pose
from mvg_ros.core.synth import make_sequence
from mvg_ros.errors import ParameterError

W, H = 640, 480
NONE = np.zeros((0, 2), np.float32)


def textured(seed=0, sigma=1.0, shape=(H, W)):
    """Band-limited noise (float64, grey levels around 128, std 40)."""
    rng = np.random.default_rng(seed)
    base = cv2.GaussianBlur(rng.uniform(0, 255, shape), (0, 0), sigma)
    return (base - base.mean()) / base.std() * 40 + 128


def to_u8(img):
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def fourier_shift(img, dx, dy):
    """img moved by (dx, dy) px (content at u lands at u + dx), exact for a band-limited image."""
    h, w = img.shape
    ky, kx = np.fft.fftfreq(h)[:, None], np.fft.fftfreq(w)[None, :]
    return np.real(np.fft.ifft2(np.fft.fft2(img) * np.exp(-2j * np.pi * (kx * dx + ky * dy))))


def noise_patch(seed, shape):
    p = cv2.GaussianBlur(np.random.default_rng(seed).uniform(0, 255, shape).astype(np.float32), (0, 0), 1.5)
    return cv2.normalize(p, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)


def cell_index(uv, p):
    col = np.clip((uv[:, 0] * p.grid_cols / W).astype(int), 0, p.grid_cols - 1)
    row = np.clip((uv[:, 1] * p.grid_rows / H).astype(int), 0, p.grid_rows - 1)
    return row * p.grid_cols + col


def cells_of(uv, p):
    """Features per grid cell (row-major)."""
    return np.bincount(cell_index(uv, p), minlength=p.grid_cols * p.grid_rows)


def share(p):
    return -(-p.max_features // (p.grid_cols * p.grid_rows))


def min_pairwise(uv):
    d = np.linalg.norm(uv[:, None] - uv[None], axis=2)
    return float((d + np.eye(len(uv)) * 1e9).min())


def bilinear(img, uv):
    """img sampled at sub-pixel uv, and whether the 8x8 neighbourhood is smooth (<20 % spread)."""
    a = img.astype(np.float64)
    x0, y0 = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    ax, ay = uv[:, 0] - x0, uv[:, 1] - y0
    val = (a[y0, x0] * (1 - ax) * (1 - ay) + a[y0, x0 + 1] * ax * (1 - ay)
           + a[y0 + 1, x0] * (1 - ax) * ay + a[y0 + 1, x0 + 1] * ax * ay)
    nb = np.stack([a[np.clip(y0 + dy, 0, H - 1), np.clip(x0 + dx, 0, W - 1)]
                   for dy in range(-3, 5) for dx in range(-3, 5)], axis=1)
    with np.errstate(invalid='ignore'):
        smooth = np.isfinite(nb).all(axis=1) & (nb.max(axis=1) - nb.min(axis=1) < 0.2 * nb.mean(axis=1))
    return val, smooth


@pytest.fixture(scope='module')
def seq():
    return make_sequence(scene='corridor', trajectory='straight', frames=3, width=W, height=H)


@pytest.fixture(scope='module')
def frames(seq):
    return seq.frame(0), seq.frame(1)


@pytest.fixture(scope='module')
def stereo_gt(frames):
    """Frame 0, its features, GT disparity at them and the mask of features away from depth edges and
    occlusions (the 8x8 neighbourhood is non-occluded and its disparity varies by < 20 %)."""
    f = frames[0]
    uv = detect(f.left, NONE, FeatureParams())
    d_gt, smooth = bilinear(f.disparity_px, uv)
    x0, y0 = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    nonocc = np.stack([f.nonocc[y0 + dy, x0 + dx] for dy in range(-3, 5) for dx in range(-3, 5)], 1).all(1)
    return f, uv, d_gt, smooth & nonocc


# ------------------------------------------------------------------------------------------ detect


@pytest.mark.parametrize('detector', DETECTORS)
def test_detect_spreads_over_the_grid(detector):
    p = FeatureParams(detector=detector)
    img = to_u8(textured())
    uv = detect(img, NONE, p)
    assert uv.dtype == np.float32 and uv.shape[1] == 2
    counts = cells_of(uv, p)
    # measured on this image: gftt 13 in every cell, fast 8..13, orb 6..13
    assert counts.min() >= 3, counts.reshape(p.grid_rows, p.grid_cols)
    assert counts.max() <= share(p)
    assert len(uv) <= share(p) * p.grid_cols * p.grid_rows
    assert min_pairwise(uv) >= p.min_distance_px
    b = p.border_px
    assert (uv >= b).all() and (uv[:, 0] <= W - 1 - b).all() and (uv[:, 1] <= H - 1 - b).all()


@pytest.mark.parametrize('detector', DETECTORS)
def test_detect_on_a_rendered_frame(frames, detector):
    p = FeatureParams(detector=detector, max_features=480, border_px=20, min_distance_px=14)
    uv = detect(frames[0].left, NONE, p)
    counts = cells_of(uv, p)
    # measured: gftt 9-10 in each of the 48 cells, fast / orb 1-7 (none empty)
    assert (counts > 0).sum() >= p.grid_cols * p.grid_rows - 2
    assert counts.max() <= share(p) == 10
    assert min_pairwise(uv) >= 14
    assert (uv >= 20).all() and (uv[:, 0] <= W - 21).all() and (uv[:, 1] <= H - 21).all()


def test_detect_respects_existing_features_and_shares(frames):
    p = FeatureParams()
    img = frames[0].left
    first = detect(img, NONE, p)
    existing = first[::3] + np.float32([0.37, -0.41])  # sub-pixel positions, as tracks have
    new = detect(img, existing, p)
    assert len(new) > 0
    d = np.linalg.norm(new[:, None] - existing[None], axis=2)
    # the exclusion disc is drawn around the existing feature rounded to the pixel grid: up to
    # sqrt(2)/2 px closer than min_distance_px (measured 9.73 px for min_distance_px = 10)
    assert d.min() >= p.min_distance_px - 0.75
    both = np.concatenate([existing, new])
    assert cells_of(both, p).max() <= share(p)
    # a cell filled by tracked features gets nothing new
    cell0 = first[cell_index(first, p) == 0]
    assert len(cell0) == share(p)
    again = detect(img, cell0, p)
    assert (cell_index(again, p) == 0).sum() == 0
    assert len(again) > 0
    # every cell full: nothing to detect
    assert detect(img, first, p).shape == (0, 2)


@pytest.mark.parametrize('detector', DETECTORS)
def test_detect_textureless_gives_nothing(detector):
    p = FeatureParams(detector=detector)
    for img in (np.zeros((H, W), np.uint8), np.full((H, W), 128, np.uint8)):
        uv = detect(img, NONE, p)
        assert uv.shape == (0, 2) and uv.dtype == np.float32


def test_max_features_share_total():
    # ceil(max_features / cells) per cell: with 48 cells, 600 features give 13 per cell (624 at most)
    p = FeatureParams(max_features=96, grid_cols=8, grid_rows=6)
    uv = detect(to_u8(textured(seed=5)), NONE, p)
    assert len(uv) == 96 and cells_of(uv, p).max() == 2


# ------------------------------------------------------------------------------------------ track


def test_track_follows_a_known_subpixel_shift():
    p = FeatureParams()
    base = textured(seed=1)
    a, b = to_u8(base), to_u8(fourier_shift(base, 2.3, -1.7))
    uv = detect(a, NONE, p)
    new, ok = track(a, b, uv, p)
    err = np.linalg.norm(new - uv - np.float32([2.3, -1.7]), axis=1)
    assert ok.mean() >= 0.98  # measured 1.0
    # measured: median 0.026 px, max 0.062 px over 624 features
    assert err[ok].max() < 0.1
    assert np.median(err[ok]) < 0.04


def test_track_follows_rendered_motion(seq, frames):
    """Flow of frame 0 -> 1 (0.1 m forward) predicted from GT depth and GT poses."""
    f0, f1 = frames
    m = seq.model
    p = FeatureParams()
    uv = detect(f0.left, NONE, p)
    inv_depth, smooth = bilinear(1.0 / f0.depth_m.astype(np.float64), uv)  # 1/z is affine on a plane
    z = 1.0 / inv_depth
    X = np.stack([(uv[:, 0] - m.cx) / m.fx * z, (uv[:, 1] - m.cy) / m.fy * z, z], axis=1)
    T = inv_pose(f1.T_world_cam) @ f0.T_world_cam
    Y = X @ T[:3, :3].T + T[:3, 3]
    expected = np.stack([m.fx * Y[:, 0] / Y[:, 2] + m.cx, m.fy * Y[:, 1] / Y[:, 2] + m.cy], axis=1)
    new, ok = track(f0.left, f1.left, uv, p)
    err = np.linalg.norm(new - expected, axis=1)[ok & smooth]
    assert np.median(np.linalg.norm(expected - uv, axis=1)) > 4  # the features did move (6.2 px median)
    assert ok.mean() >= 0.9  # measured 0.955
    # measured: median 0.093 px, p90 0.20 px (the texture is re-sampled at a new scale each frame)
    assert np.median(err) < 0.15
    assert np.percentile(err, 90) < 0.35


def test_track_forward_backward_rejects_occluded_features(frames):
    f0, f1 = frames
    p = FeatureParams()
    b = f1.left.copy()
    b[160:320, 240:400] = noise_patch(7, (160, 160))  # something else now covers this square
    uv = detect(f0.left, NONE, p)
    inside = (uv[:, 0] >= 246) & (uv[:, 0] < 394) & (uv[:, 1] >= 166) & (uv[:, 1] < 314)
    outside = (uv[:, 0] < 228) | (uv[:, 0] > 412) | (uv[:, 1] < 148) | (uv[:, 1] > 332)
    assert inside.sum() >= 40
    _, ok = track(f0.left, b, uv, p)
    # measured 0 of 51 (occluder seeds 7, 8: 0; seed 9: 1). Against an occluder with the same
    # texture statistics as the scene (blurred noise on blurred noise) 7-10 of 43-46 pass: the
    # backward search starts at the feature's own start, see the report of this suite
    assert ok[inside].sum() <= 2
    assert ok[outside].mean() >= 0.9  # measured 0.955 (as without the occluder)
    # it is the forward-backward check that rejects them: without it most pass
    _, ok_loose = track(f0.left, b, uv, dataclasses.replace(p, fb_max_px=20.0))
    assert ok_loose[inside].mean() >= 0.5  # measured 48 of 51


def test_track_rejects_features_leaving_the_image():
    p = FeatureParams()
    a = to_u8(textured(seed=3))
    b = np.zeros_like(a)
    b[:, : W - 60] = a[:, 60:]  # the view moves 60 px to the left; new content is black
    uv = detect(a, NONE, p)
    new, ok = track(a, b, uv, p, guess_uv=uv - np.float32([60, 0]))
    expected = uv - np.float32([60, 0])
    gone = expected[:, 0] < 1
    assert gone.sum() >= 40
    assert ok[gone].sum() == 0
    stays = expected[:, 0] > 20
    assert ok[stays].mean() >= 0.95  # measured 0.99
    # an integer shift: measured max 0.0012 px where the 11 px window stays inside the image and off
    # the black band (0.16 px for the one feature that lands 3 px from the left border)
    clear = ok & (expected[:, 0] > 8) & (expected[:, 0] < W - 60 - 8)
    assert clear.sum() >= 300
    assert np.linalg.norm(new - expected, axis=1)[clear].max() < 0.01


def test_track_empty_input():
    img = to_u8(textured())
    new, ok = track(img, img, NONE, FeatureParams())
    assert new.shape == (0, 2) and ok.shape == (0,)


# ------------------------------------------------------------------------------------------ stereo


def test_match_stereo_disparity_against_ground_truth(stereo_gt):
    f, uv, d_gt, good = stereo_gt
    m = match_stereo(f.left, f.right, uv, FeatureParams())
    assert m.ok.mean() >= 0.9  # measured 0.94-0.965 over frames 0-30
    sel = m.ok & good
    assert sel.sum() >= 400
    e = (m.disparity - d_gt)[sel]
    # measured over frames 0, 10, 20, 30: bias -0.005..-0.001 px, median |e| 0.056-0.063 px,
    # p90 |e| 0.167 px, no error above 1 px
    assert abs(e.mean()) < 0.03
    assert np.median(np.abs(e)) < 0.1
    assert np.percentile(np.abs(e), 90) < 0.3
    assert (np.abs(e) > 1.0).mean() <= 0.01
    assert np.abs(m.dy[sel]).max() <= 1.0
    # the stated relation between the fields
    assert np.allclose(m.disparity, uv[:, 0] - m.u_right)
    assert not (m.ok & ~m.converged).any()


def test_match_stereo_left_right_check_rejects_false_matches(stereo_gt):
    f, uv, d_gt, good = stereo_gt
    right = f.right.copy()
    right[160:320, 220:420] = noise_patch(3, (160, 200))  # the true matches are not visible here
    ur = uv[:, 0] - d_gt
    hidden = (ur >= 226) & (ur < 414) & (uv[:, 1] >= 166) & (uv[:, 1] < 314)
    visible = good & ((ur < 210) | (ur > 430) | (uv[:, 1] < 150) | (uv[:, 1] > 330))
    assert hidden.sum() >= 40
    m = match_stereo(f.left, right, uv, FeatureParams())
    assert m.converged[hidden].mean() <= 0.1  # measured 2 of 62
    assert m.ok[hidden].sum() == 0
    assert m.ok[visible].mean() >= 0.95  # measured 0.98
    # without the left-right check most hidden ones converge somewhere
    loose = match_stereo(f.left, right, uv, dataclasses.replace(FeatureParams(), lr_max_px=20.0))
    assert loose.converged[hidden].mean() >= 0.5  # measured 59 of 62


def test_match_stereo_row_gate(stereo_gt):
    """The row gate is centred on the pair's median row offset (a pitched rig keeps its matches)."""
    f, uv, d_gt, good = stereo_gt
    p = FeatureParams()
    # the whole right image 2 rows low: every match is 2 px down and kept
    shifted = np.roll(f.right, 2, axis=0)
    m = match_stereo(f.left, shifted, uv, p)
    sel = m.converged & good
    assert abs(np.median(m.dy[sel]) - 2.0) < 0.05  # measured 2.003
    assert m.ok.mean() >= 0.9  # measured 0.965
    # a band of it (right u < 200, about a third of the matches) 3 rows lower still: off the row
    band = f.right.copy()
    band[:, :200] = np.roll(f.right[:, :200], 3, axis=0)
    ur = uv[:, 0] - d_gt
    low, level = good & (ur < 185), good & (ur > 215)
    m = match_stereo(f.left, band, uv, p)
    assert 0.15 < low.sum() / len(uv) < 0.45
    assert m.converged[low].mean() >= 0.9
    assert abs(np.median(m.dy[low & m.converged]) - 3.0) < 0.05
    assert m.ok[low].sum() == 0
    assert m.ok[level].mean() >= 0.95
    wide = match_stereo(f.left, band, uv, dataclasses.replace(p, stereo_max_dy_px=4.0))
    assert wide.ok[low].mean() >= 0.9


def test_match_stereo_disparity_limits(stereo_gt):
    f, uv, d_gt, good = stereo_gt
    p = dataclasses.replace(FeatureParams(), min_disparity_px=5.0, max_disparity_px=10.0)
    m = match_stereo(f.left, f.right, uv, p)
    assert m.ok.any()
    assert m.disparity[m.ok].min() >= 5.0 and m.disparity[m.ok].max() <= 10.0
    far_or_near = np.isfinite(d_gt) & ((d_gt < 4.0) | (d_gt > 11.0))
    assert far_or_near.sum() > 300
    assert m.ok[far_or_near].sum() == 0  # measured 0 of 502
    within = good & (d_gt > 5.5) & (d_gt < 9.5)
    assert within.sum() >= 30 and m.ok[within].mean() >= 0.95  # measured 1.0
    with pytest.raises(ParameterError, match='max_disparity_px'):
        FeatureParams(min_disparity_px=10.0, max_disparity_px=5.0)


def test_match_stereo_delta_cx_and_guess(stereo_gt):
    f, uv, d_gt, good = stereo_gt
    p = FeatureParams()
    # right principal point 3 px to the right of the left one: the right image content 3 px left
    right = np.roll(f.right, -3, axis=1)
    m = match_stereo(f.left, right, uv, p, delta_cx=3.0)
    sel = m.ok & good & (uv[:, 0] - d_gt > 20)
    e = (m.disparity - d_gt)[sel]
    assert sel.sum() >= 400
    assert abs(e.mean()) < 0.03 and np.median(np.abs(e)) < 0.1  # measured -0.001, 0.057
    assert np.allclose(m.disparity, uv[:, 0] - m.u_right - 3.0)
    # a disparity guess 0.4 px off, searched on the full image only, converges to the same
    guided = match_stereo(
        f.left, f.right, uv, dataclasses.replace(p, stereo_levels_guided=0),
        disparity_guess=(d_gt + 0.4).astype(np.float32),
    )
    sel = guided.ok & good
    e = (guided.disparity - d_gt)[sel]
    assert guided.ok.mean() >= 0.9 and abs(e.mean()) < 0.03 and np.median(np.abs(e)) < 0.1


def test_match_stereo_empty():
    img = to_u8(textured())
    m = match_stereo(img, img, NONE, FeatureParams())
    assert m.ok.shape == (0,) and m.disparity.shape == (0,)


# ------------------------------------------------------------------------------------------ triangulate


# ------------------------------------------------------------------------------------------ alignment
def zoomed(img, scale, angle_deg, shift):
    """img warped by a similarity about the image centre (scale, rotation, then shift): (image, 2x3)."""
    a = np.radians(angle_deg)
    A = scale * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    c = np.array([W / 2, H / 2])
    M = np.hstack([A, (c - A @ c + shift)[:, None]])
    return cv2.warpAffine(img, M, (W, H), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT), M


def test_alignment_recovers_a_zoom_that_klt_drifts_on():
    """A patch grown by 30 % and turned by 6 deg: the affine alignment with the first patch lands on the
    true point (measured median 0.025 px) where translation-only KLT in ten small steps drifts (0.53 px)."""
    img = to_u8(textured(4, sigma=2.0))
    rng = np.random.default_rng(1)
    uv = (rng.uniform(0, 1, (200, 2)) * [W - 240, H - 240] + 120).astype(np.float32)
    templates = make_templates(img, uv, 11)
    assert templates.ok.all()
    prev, p = img, uv
    for k in range(1, 11):
        cur, M = zoomed(img, 1 + 0.03 * k, 0.6 * k, np.array([0.7, -0.4]) * k)
        p, ok = track(prev, cur, p, FeatureParams())
        assert ok.mean() > 0.95
        prev = cur
    truth = (uv @ M[:, :2].T + M[:, 2]).astype(np.float32)
    klt_err = np.linalg.norm(p - truth, axis=1)
    fit = align_affine(cur, templates, p, np.tile(np.eye(2, dtype=np.float32), (len(uv), 1, 1)))
    err = np.linalg.norm(fit.uv - truth, axis=1)
    print(f'KLT median {np.median(klt_err):.3f} px, aligned {np.median(err[fit.ok]):.3f} px')
    assert fit.ok.mean() > 0.95 and np.median(err[fit.ok]) < 0.04 and np.percentile(err[fit.ok], 90) < 0.08
    assert np.median(err[fit.ok]) < 0.5 * np.median(klt_err)
    assert np.allclose(np.median(fit.A[fit.ok], axis=0), M[:, :2], atol=0.01)  # the local affine itself
    assert (fit.zncc[fit.ok] > 0.95).all()


def test_alignment_refuses_what_is_not_the_patch():
    """Another texture where the patch should be: low ZNCC, not ok; a flat patch has no usable template."""
    img, other = to_u8(textured(5, sigma=2.0)), to_u8(textured(6, sigma=2.0))
    uv = np.array([[200.0, 200.0], [400.0, 300.0]], np.float32)
    eye = np.tile(np.eye(2, dtype=np.float32), (2, 1, 1))
    templates = make_templates(img, uv, 11)
    assert align_affine(img, templates, uv + 0.5, eye).ok.all()
    fit = align_affine(other, templates, uv, eye)
    assert not fit.ok.any()  # it wanders off (beyond max_shift_px) or matches poorly (ZNCC)
    flat = make_templates(np.full((H, W), 90, np.uint8), uv, 11)
    assert not flat.ok.any()
    assert len(align_affine(img, templates.take(np.zeros(2, bool)), uv[:0], eye[:0]).uv) == 0


def test_triangulate_exact_disparity_gives_gt_depth(seq, frames):
    f, m = frames[0], seq.model
    rng = np.random.default_rng(0)
    uv = np.stack([rng.integers(20, W - 20, 500), rng.integers(20, H - 20, 500)], axis=1).astype(np.float32)
    vi, ui = uv[:, 1].astype(int), uv[:, 0].astype(int)
    d = f.disparity_px[vi, ui]
    keep = np.isfinite(d)
    X = triangulate(uv[keep], d[keep], m.fx, m.fy, m.cx, m.cy, m.baseline_m)
    z = f.depth_m[vi, ui][keep]
    assert np.allclose(X[:, 2], z, rtol=1e-5)  # float32 disparity of the renderer
    assert np.allclose(m.fx * X[:, 0] / X[:, 2] + m.cx, uv[keep, 0], atol=1e-9)
    assert np.allclose(m.fy * X[:, 1] / X[:, 2] + m.cy, uv[keep, 1], atol=1e-9)
    bad = triangulate(uv[:3], np.array([0.0, -1.0, np.nan]), m.fx, m.fy, m.cx, m.cy, m.baseline_m)
    assert np.isnan(bad).all()


def test_triangulate_matched_features_against_gt_depth(seq, stereo_gt):
    f, uv, d_gt, good = stereo_gt
    m = seq.model
    s = match_stereo(f.left, f.right, uv, FeatureParams())
    X = triangulate(uv, np.where(s.ok, s.disparity, np.nan), m.fx, m.fy, m.cx, m.cy, m.baseline_m)
    z_gt = m.fx * m.baseline_m / d_gt
    rel = np.abs(X[:, 2] - z_gt) / z_gt
    sel = s.ok & good
    # measured: median 0.37-0.42 %, p90 1.4-1.5 % (depths 0.9-25 m)
    assert np.median(rel[sel]) < 0.008
    assert np.percentile(rel[sel], 90) < 0.03
    assert np.isnan(X[~s.ok]).all()


def test_feature_params_validation():
    with pytest.raises(ParameterError, match="detector='sift'"):
        FeatureParams(detector='sift')
    with pytest.raises(ParameterError, match='klt_window_px=12'):
        FeatureParams(klt_window_px=12)
