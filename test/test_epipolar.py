"""mvg_ros.core.epipolar: essential-matrix pose, stereo scale, pose differences and the rig self-check.

The essential pose and the scale are tested on synthetic matches (points 2-25 m in front of a 640x480
camera, fx 450 px, 0.3 px Gaussian noise, fixed seeds). The rig self-check runs on rendered corridor
pairs whose right camera is turned by ``right_rotation_deg`` while the calibration claims an ideal
rig, with features matched by ``match_stereo``, and on exact synthetic projections. Each bound says
what was measured when it was set.
"""

import dataclasses
import math

import numpy as np
import pytest

from mvg_ros.core.epipolar import essential_pose, pose_difference_deg, rig_check, stereo_scale
from mvg_ros.core.features import FeatureParams, detect, match_stereo
from mvg_ros.core.lie import exp_so3, inv_pose, make_pose
from mvg_ros.core.motion import Pinhole, project_stereo, triangulate_obs
from mvg_ros.core.synth import make_sequence

CAM = Pinhole(450.0, 450.0, 320.0, 240.0, 0.12)
K = CAM.K
MOTIONS = {
    'forward': make_pose(exp_so3([0.005, -0.02, 0.003]), [0.02, -0.01, 0.5]),
    'sideways': make_pose(exp_so3([0.0, 0.03, 0.0]), [0.3, 0.0, 0.05]),
}


def matches(seed, T, noise_px=0.3, outliers=0.0, n=300):
    """Stereo observations ``[u_left, v, u_right]`` of the same points in the previous and current pair."""
    rng = np.random.default_rng(seed)
    z = rng.uniform(2.0, 25.0, n)
    u, v = rng.uniform(10, 630, n), rng.uniform(10, 470, n)
    X = np.stack([(u - CAM.cx) / CAM.fx * z, (v - CAM.cy) / CAM.fy * z, z], axis=1)
    Xc = (X - T[:3, 3]) @ T[:3, :3]
    keep = Xc[:, 2] > 0.5
    X, Xc = X[keep], Xc[keep]
    o_prev, o_cur = project_stereo(X, CAM), project_stereo(Xc, CAM)
    o_prev += rng.normal(0.0, noise_px, o_prev.shape)
    o_cur += rng.normal(0.0, noise_px, o_cur.shape)
    bad = rng.random(len(X)) < outliers
    o_cur[bad, :2] += rng.uniform(5, 30, (bad.sum(), 2)) * rng.choice([-1, 1], (bad.sum(), 2))
    return X, Xc, o_prev, o_cur, bad


# ------------------------------------------------------------------------------------------ essential pose


# measured over 20 seeds (median / max): forward rotation 0.017 / 0.030 deg, direction 0.19 / 0.33 deg;
# sideways rotation 0.028 / 0.12 deg, direction 0.22 / 0.83 deg
BOUNDS = {'forward': (0.03, 0.06, 0.35, 0.6), 'sideways': (0.05, 0.2, 0.4, 1.5)}


@pytest.mark.parametrize('motion', sorted(MOTIONS))
def test_essential_pose_with_pixel_noise(motion):
    T = MOTIONS[motion]
    rot, dirs = [], []
    for seed in range(20):
        _, _, o_prev, o_cur, _ = matches(seed, T)
        e = essential_pose(o_prev[:, :2], o_cur[:, :2], K)
        assert e is not None
        assert e.n_inliers == int(e.inliers.sum())
        assert e.inlier_ratio == pytest.approx(e.n_inliers / len(o_prev))
        assert e.inlier_ratio >= 0.4  # measured >= 0.83 forward, >= 0.46 sideways (0.5 px threshold)
        assert np.linalg.norm(e.t_dir_prev_cur) == pytest.approx(1.0)
        assert np.allclose(e.R_prev_cur @ e.R_prev_cur.T, np.eye(3), atol=1e-9)
        r, d = pose_difference_deg(e.pose(1.0), T)
        rot.append(r)
        dirs.append(d)
    rot_med, rot_max, dir_med, dir_max = BOUNDS[motion]
    assert np.median(rot) <= rot_med and max(rot) <= rot_max
    assert np.median(dirs) <= dir_med and max(dirs) <= dir_max


def test_essential_pose_with_outliers():
    T = MOTIONS['forward']
    rot, dirs = [], []
    for seed in range(20):
        _, _, o_prev, o_cur, bad = matches(100 + seed, T, outliers=0.2)
        e = essential_pose(o_prev[:, :2], o_cur[:, :2], K)
        assert e is not None
        # an outlier moved along its epipolar line is consistent: measured at most 3 of 72 kept
        assert (e.inliers & bad).sum() <= 0.1 * bad.sum()
        assert e.inliers[~bad].mean() >= 0.7  # measured >= 0.79
        r, d = pose_difference_deg(e.pose(1.0), T)
        rot.append(r)
        dirs.append(d)
    # measured: rotation median 0.016 / max 0.036 deg, direction 0.17 / 0.53 deg
    assert np.median(rot) <= 0.03 and max(rot) <= 0.07
    assert np.median(dirs) <= 0.3 and max(dirs) <= 1.0


def test_essential_pose_exact_and_degenerate():
    T = MOTIONS['forward']
    _, _, o_prev, o_cur, _ = matches(0, T, noise_px=0.0)
    e = essential_pose(o_prev[:, :2], o_cur[:, :2], K)
    r, d = pose_difference_deg(e.pose(0.7), T)
    assert r < 1e-3 and d < 0.01  # measured 6e-5 deg, 1.3e-3 deg
    assert np.linalg.norm(e.pose(0.7)[:3, 3]) == pytest.approx(0.7)
    assert e.inliers.all()
    # no motion at all, too few matches: no pose
    assert essential_pose(o_prev[:, :2], o_prev[:, :2], K) is None
    assert essential_pose(o_prev[:7, :2], o_cur[:7, :2], K) is None


# ------------------------------------------------------------------------------------------ stereo scale


def test_stereo_scale_exact():
    T = MOTIONS['forward']
    X, Xc, *_ = matches(0, T, noise_px=0.0)
    length = float(np.linalg.norm(T[:3, 3]))
    t_dir = T[:3, 3] / length
    assert stereo_scale(T[:3, :3], t_dir, X, Xc) == pytest.approx(length, abs=1e-9)
    # rows without a point in either frame are ignored; none at all gives NaN
    X2, Xc2 = X.copy(), Xc.copy()
    X2[::2] = np.nan
    Xc2[1::4] = np.nan
    assert stereo_scale(T[:3, :3], t_dir, X2, Xc2) == pytest.approx(length, abs=1e-9)
    assert math.isnan(stereo_scale(T[:3, :3], t_dir, X2[::2], Xc2[::2]))


def test_stereo_scale_rejects_wrong_depths():
    T = MOTIONS['forward']
    length = float(np.linalg.norm(T[:3, 3]))
    for seed in range(10):
        X, Xc, _, _, bad = matches(seed, T, noise_px=0.0, outliers=0.2)
        Xc = Xc.copy()
        Xc[bad] *= np.random.default_rng(seed).uniform(0.5, 2.0, (bad.sum(), 1))  # wrong stereo matches
        s = stereo_scale(T[:3, :3], T[:3, 3] / length, X, Xc)
        assert abs(s / length - 1) < 0.005  # measured 2e-4 (a plain mean is off by up to 230 %)


def test_stereo_scale_of_the_essential_pose():
    T = MOTIONS['forward']
    length = float(np.linalg.norm(T[:3, 3]))
    exact_depths, noisy_depths = [], []
    for seed in range(20):
        X, Xc, o_prev, o_cur, _ = matches(seed, T)
        e = essential_pose(o_prev[:, :2], o_cur[:, :2], K)
        exact_depths.append(stereo_scale(e.R_prev_cur, e.t_dir_prev_cur, X, Xc) / length - 1)
        X_prev, X_cur = triangulate_obs(o_prev, CAM), triangulate_obs(o_cur, CAM)
        s = stereo_scale(e.R_prev_cur, e.t_dir_prev_cur, X_prev, X_cur)
        noisy_depths.append(s / length - 1)
    # measured: with exact depths max 0.03 %; with the depths of the noisy stereo (0.3 px on each
    # coordinate) median 2.1 %, max 6.6 %
    assert np.abs(exact_depths).max() < 0.002
    assert np.median(np.abs(noisy_depths)) < 0.04 and np.abs(noisy_depths).max() < 0.12


def test_pose_difference_deg():
    a = make_pose(np.eye(3), [1.0, 0.0, 0.0])
    b = make_pose(exp_so3([math.radians(1.5), 0.0, 0.0]), [0.0, 2.0, 0.0])
    rot, d = pose_difference_deg(a, b)
    assert rot == pytest.approx(1.5) and d == pytest.approx(90.0)
    assert pose_difference_deg(a, make_pose(np.eye(3), [-3.0, 0, 0]))[1] == pytest.approx(180.0)
    rot, d = pose_difference_deg(a, make_pose(np.eye(3), [0.0, 0.0, 5e-4]))
    assert rot == 0.0 and math.isnan(d)


# ------------------------------------------------------------------------------------------ rig check


def right_pixels(X, rotation_deg, baseline=0.12):
    """Pixels of points X (left optical frame) in a right camera turned by rotation_deg (x, y, z)."""
    T = np.eye(4)
    T[0, 3] = baseline
    rx, ry, rz = (math.radians(a) for a in rotation_deg)
    Rx = exp_so3([rx, 0, 0])
    Ry = exp_so3([0, ry, 0])
    Rz = exp_so3([0, 0, rz])
    T[:3, :3] = Rz @ Ry @ Rx
    Y = X @ inv_pose(T)[:3, :3].T + inv_pose(T)[:3, 3]
    return np.stack([CAM.fx * Y[:, 0] / Y[:, 2] + CAM.cx, CAM.fy * Y[:, 1] / Y[:, 2] + CAM.cy], axis=1)


@pytest.mark.parametrize(
    ('rotation', 'pitch', 'roll'),
    [((0.2, 0, 0), 0.2, 0.0), ((0, 0, 0.2), 0.0, 0.2), ((0.3, 0, -0.1), 0.3, -0.1), ((0, 0.2, 0), 0.0, 0.0)],
)
def test_rig_check_on_exact_projections(rotation, pitch, roll):
    X, *_ = matches(0, np.eye(4), noise_px=0.0, n=400)
    uv_l = project_stereo(X, CAM)[:, :2]
    r = rig_check(uv_l, right_pixels(X, rotation), K)
    # measured: within 0.0016 deg (the fit is linear in the rotation); the yaw is not observed
    assert r.rotation_xyz_deg[0] == pytest.approx(pitch, abs=0.005)
    assert r.rotation_xyz_deg[2] == pytest.approx(roll, abs=0.005)
    assert r.rotation_xyz_deg[1] == 0.0
    assert r.rotation_deg == pytest.approx(math.hypot(*r.rotation_xyz_deg))
    assert r.matches == 400 and r.negative_disparity_share == 0.0


@pytest.fixture(scope='module')
def rig_frames():
    """Two rendered frames (0 and 10 of a straight corridor, 640x480) per right-camera rotation."""
    out = {}
    for rotation in ((0.0, 0.0, 0.0), (0.2, 0.0, 0.0), (-0.2, 0.0, 0.0), (0.0, 0.0, 0.2)):
        seq = make_sequence(scene='corridor', trajectory='straight', frames=11, width=640, height=480,
                            right_rotation_deg=rotation)
        out[rotation] = (seq, [seq.frame(0), seq.frame(10)])
    return out


def rig_of(seq, frame):
    m = seq.model
    p = dataclasses.replace(FeatureParams(), stereo_max_dy_px=5.0)
    uv = detect(frame.left, np.zeros((0, 2), np.float32), p)
    s = match_stereo(frame.left, frame.right, uv, p)
    uv_r = np.column_stack([s.u_right, uv[:, 1] + s.dy])
    c = s.converged
    K_seq = np.array([[m.fx, 0, m.cx], [0, m.fy, m.cy], [0, 0, 1.0]])
    return rig_check(uv[c], uv_r[c], K_seq), uv[c], s.dy[c]


def expected_dy(seq, frame, uv):
    """v_right - v_left of each feature from the GT depth and the turned right camera of the renderer."""
    m = seq.model
    ui, vi = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
    z = frame.depth_m[vi, ui].astype(np.float64)
    X = np.stack([(uv[:, 0] - m.cx) / m.fx * z, (uv[:, 1] - m.cy) / m.fy * z, z], axis=1)
    T = inv_pose(seq.renderer.T_cam_right)
    Y = X @ T[:3, :3].T + T[:3, 3]
    return m.fy * Y[:, 1] / Y[:, 2] + m.cy - uv[:, 1]


@pytest.mark.parametrize('sign', [1.0, -1.0])
def test_rig_check_pitched_right_camera(rig_frames, sign):
    seq, frames = rig_frames[(0.2 * sign, 0.0, 0.0)]
    fx_tan = seq.model.fx * math.tan(math.radians(0.2))  # 1.56 px
    for f in frames:
        r, uv, dy = rig_of(seq, f)
        assert r.matches >= 500
        dy_gt = expected_dy(seq, f, uv)
        assert np.nanmedian(np.abs(dy - dy_gt)) < 0.1  # the matches' rows (measured 0.05 px)
        # measured: pitch 0.1982-0.1999 deg, roll <= 0.0021 deg
        assert r.rotation_xyz_deg[0] == pytest.approx(0.2 * sign, abs=0.005)
        assert abs(r.rotation_xyz_deg[2]) <= 0.01
        # the median row offset: fx tan(0.2 deg) at the centre row, (1 + y^2) times that off it;
        # measured 1.69 px against 1.68 px expected from the renderer's geometry
        assert r.vertical_offset_px == pytest.approx(np.nanmedian(dy_gt), abs=0.05)
        assert 1.0 <= r.vertical_offset_px / (sign * fx_tan) <= 1.15
        assert r.negative_disparity_share == 0.0


def test_rig_check_rolled_right_camera(rig_frames):
    seq, frames = rig_frames[(0.0, 0.0, 0.2)]
    for f in frames:
        r, uv, dy = rig_of(seq, f)
        # measured: roll 0.1999-0.2006 deg, pitch 0.006-0.007 deg, median row offset 0.02-0.03 px
        assert r.rotation_xyz_deg[2] == pytest.approx(0.2, abs=0.005)
        assert abs(r.rotation_xyz_deg[0]) <= 0.015
        assert abs(r.vertical_offset_px) <= 0.06
        # a roll turns the rows: offsets of up to +-1.1 px at the left and right borders
        dy_gt = expected_dy(seq, f, uv)
        assert np.nanmax(np.abs(dy_gt)) > 0.8
        assert np.nanmedian(np.abs(dy - dy_gt)) < 0.1  # measured 0.054 px


def test_rig_check_ideal_rig(rig_frames):
    seq, frames = rig_frames[(0.0, 0.0, 0.0)]
    for f in frames:
        r, _, _ = rig_of(seq, f)
        # measured: rotation <= 0.004 deg, median row offset <= 0.005 px
        assert r.rotation_deg <= 0.01
        assert abs(r.vertical_offset_px) <= 0.02
        assert r.negative_disparity_share == 0.0


def test_rig_check_swapped_cameras(rig_frames):
    seq, frames = rig_frames[(0.0, 0.0, 0.0)]
    f = frames[0]
    p = FeatureParams()
    uv = detect(f.left, np.zeros((0, 2), np.float32), p)
    s = match_stereo(f.right, f.left, uv, p)  # left and right exchanged
    assert s.ok.sum() == 0  # no disparity in range
    uv_r = np.column_stack([s.u_right, uv[:, 1] + s.dy])
    r = rig_check(uv[s.converged], uv_r[s.converged], K)
    assert r.negative_disparity_share >= 0.95  # measured 1.0
    assert r.matches >= 400


def test_rig_check_too_few_matches():
    uv = np.array([[100.0, 100.0], [200.0, 150.0]] * 5)
    r = rig_check(uv, uv - [[5.0, -0.5]], K)
    assert r.matches == 10 and r.vertical_offset_px == pytest.approx(0.5)
    assert math.isnan(r.rotation_deg) and all(math.isnan(a) for a in r.rotation_xyz_deg)
    assert r.negative_disparity_share == 0.0
    r = rig_check(uv[:0], uv[:0], K)
    assert r.matches == 0 and math.isnan(r.vertical_offset_px) and math.isnan(r.negative_disparity_share)
