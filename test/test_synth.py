"""Synthetic world: ground-truth correctness, trajectories, the synth bag, sample bags, bad input."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from mvg_ros.core import synth
from mvg_ros.errors import SynthError

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope='module')
def sequences() -> dict[str, synth.Sequence_]:
    """One clean (no noise, no exposure change) 320x240 hand-held sequence per scene."""
    return {
        name: synth.make_sequence(
            scene=name, trajectory='handheld', frames=30, width=320, height=240, noise_sigma=0.0, rate_hz=10.0
        )
        for name in synth.SCENES
    }


def _textured(gray: np.ndarray, min_std: float = 2.0) -> np.ndarray:
    """Pixels whose 5x5 neighbourhood has a grey-level standard deviation >= min_std."""
    g = gray.astype(np.float32)
    mu = cv2.blur(g, (5, 5))
    var = cv2.blur(g * g, (5, 5)) - mu * mu
    return np.sqrt(np.maximum(var, 0)) >= min_std


def _away_from_edges(frame: synth.StereoFrame, radius: int = 2) -> np.ndarray:
    """Pixels whose (2r+1)^2 neighbourhood lies on one surface (no depth or surface boundary)."""
    ids = frame.surface_id
    k = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    lo = cv2.erode(ids.astype(np.uint16), k, borderType=cv2.BORDER_REPLICATE)
    hi = cv2.dilate(ids.astype(np.uint16), k, borderType=cv2.BORDER_REPLICATE)
    return (lo == hi) & (ids > 0)


def _warp_right_to_left(frame: synth.StereoFrame) -> np.ndarray:
    h, w = frame.depth_m.shape
    mx = (np.arange(w, dtype=np.float32)[None, :] - np.nan_to_num(frame.disparity_px)).astype(np.float32)
    my = np.repeat(np.arange(h, dtype=np.float32)[:, None], w, axis=1)
    return cv2.remap(frame.right.astype(np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=-1.0)


# ------------------------------------------------------------------------------ correctness


@pytest.mark.parametrize('scene', synth.SCENES)
def test_warp_right_by_gt_disparity_reproduces_left(sequences, scene):
    """MAE <= 2 grey levels over non-occluded textured pixels away from surface boundaries."""
    seq = sequences[scene]
    for index in (0, 15, 29):
        f = seq.frame(index)
        warped = _warp_right_to_left(f)
        mask = f.nonocc & _textured(f.left) & _away_from_edges(f) & (warped >= 0)
        assert mask.mean() > 0.3, f'{scene}: only {mask.mean():.2f} of the pixels are checkable'
        mae = float(np.abs(warped - f.left.astype(np.float32))[mask].mean())
        assert mae <= 2.0, f'{scene} frame {index}: warp MAE {mae:.2f} grey levels'


@pytest.mark.parametrize('scene', synth.SCENES)
def test_depth_moved_by_gt_pose_lands_on_next_frame_depth(sequences, scene):
    """Back-project frame i, move by T_cj_ci, project into frame j: the point lies on frame j's depth.

    Checked on points that land on the same surface in frame j, away from its boundaries. Frame j's
    inverse depth is interpolated bilinearly (exact on a plane). Bounds: the point's inverse depth
    agrees within 1e-5 relative (max), i.e. far below 0.01 px of disparity, and >= 99 % of the
    points land on the surface they came from.
    """
    seq = sequences[scene]
    model = seq.model
    fi, fj = seq.frame(10), seq.frame(11)
    h, w = fi.depth_m.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    z = fi.depth_m.astype(np.float64)
    ok = np.isfinite(z) & _away_from_edges(fi)
    X = np.stack([(u - model.cx) / model.fx * z, (v - model.cy) / model.fy * z, z, np.ones_like(z)], -1)[ok]
    T_j_i = np.linalg.inv(fj.T_world_cam) @ fi.T_world_cam
    Xj = X @ T_j_i.T
    uj = model.fx * Xj[:, 0] / Xj[:, 2] + model.cx
    vj = model.fy * Xj[:, 1] / Xj[:, 2] + model.cy
    inside = (Xj[:, 2] > 0) & (uj >= 0) & (uj <= w - 1) & (vj >= 0) & (vj <= h - 1)
    uj, vj, zj, src_id = uj[inside], vj[inside], Xj[inside, 2], fi.surface_id[ok][inside]
    u0, v0 = np.floor(uj).astype(int), np.floor(vj).astype(int)
    u1, v1 = np.minimum(u0 + 1, w - 1), np.minimum(v0 + 1, h - 1)
    ids_j = fj.surface_id
    same = (ids_j[v0, u0] == src_id) & (ids_j[v0, u1] == src_id) & (ids_j[v1, u0] == src_id) & (
        ids_j[v1, u1] == src_id
    )
    nearest = ids_j[np.rint(vj).astype(int), np.rint(uj).astype(int)]
    assert (nearest == src_id).mean() >= 0.99
    inv = 1.0 / fj.depth_m.astype(np.float64)
    a, b = uj - u0, vj - v0
    inv_j = (inv[v0, u0] * (1 - a) * (1 - b) + inv[v0, u1] * a * (1 - b) + inv[v1, u0] * (1 - a) * b
             + inv[v1, u1] * a * b)
    rel = np.abs(inv_j[same] * zj[same] - 1.0)
    assert same.sum() > 0.3 * h * w
    assert rel.max() < 1e-5, f'{scene}: inverse depth mismatch {rel.max():.2e}'
    disp_err = model.fx * model.baseline_m * np.abs(inv_j[same] - 1.0 / zj[same])
    assert disp_err.max() < 0.01


def test_disparity_equals_fx_baseline_over_depth(sequences):
    for seq in sequences.values():
        f = seq.frame(3)
        fb = np.float32(seq.model.fx * seq.model.baseline_m)
        np.testing.assert_array_equal(f.disparity_px, fb / f.depth_m)  # exact, same float32 operation
        assert np.array_equal(np.isnan(f.disparity_px), np.isnan(f.depth_m))
        both = np.isfinite(f.depth_m)
        d64 = seq.model.fx * seq.model.baseline_m / f.depth_m[both].astype(np.float64)
        np.testing.assert_allclose(f.disparity_px[both], d64, rtol=2e-7)
        assert f.disparity_px.dtype == np.float32 and f.depth_m.dtype == np.float32


@pytest.mark.parametrize('scene', synth.SCENES)
def test_sgbm_agrees_with_ground_truth(scene):
    """OpenCV SGBM (3-way, 5x5, 64 disparities) on a noisy pair: >= 95 % of the textured
    non-occluded pixels it matches are within 1 px of the ground truth, and it matches >= 80 %."""
    seq = synth.make_sequence(scene=scene, trajectory='straight', frames=12, width=320, height=240,
                              noise_sigma=1.0, exposure=0.1)
    f = seq.frame(8)
    sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=64, blockSize=5, P1=200, P2=800,
                                 uniquenessRatio=10, speckleWindowSize=100, speckleRange=2,
                                 mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    d = sgbm.compute(f.left, f.right).astype(np.float32) / 16.0
    gt = f.disparity_px
    cols = np.arange(gt.shape[1])[None, :]
    mask = f.nonocc & _textured(f.left, 4.0) & _away_from_edges(f) & (gt < 63) & (cols >= 64)
    matched = mask & (d >= 0)
    assert matched.sum() >= 0.8 * mask.sum()
    within = (np.abs(d - gt) <= 1.0)[matched].mean()
    assert within >= 0.95, f'{scene}: SGBM within 1 px on {within:.3f} of matched pixels'


@pytest.mark.parametrize('scene', synth.SCENES)
def test_corners_and_klt_follow_ground_truth_flow(scene):
    """Shi-Tomasi finds >= 200 corners; pyramidal KLT to the next frame agrees with the flow the
    GT depth and poses predict: median error < 0.3 px, >= 90 % of tracks within 1 px."""
    seq = synth.make_sequence(scene=scene, trajectory='handheld', frames=30, width=320, height=240)
    fi, fj = seq.frame(10), seq.frame(11)
    pts = cv2.goodFeaturesToTrack(fi.left, maxCorners=300, qualityLevel=0.01, minDistance=7)
    assert pts is not None and len(pts) >= 200
    nxt, status, _ = cv2.calcOpticalFlowPyrLK(fi.left, fj.left, pts, None, winSize=(21, 21), maxLevel=3)
    m = seq.model
    u, v = pts[:, 0, 0].astype(np.float64), pts[:, 0, 1].astype(np.float64)
    z = fi.depth_m[np.rint(v).astype(int), np.rint(u).astype(int)].astype(np.float64)
    X = np.stack([(u - m.cx) / m.fx * z, (v - m.cy) / m.fy * z, z, np.ones_like(z)], 1)
    Xj = X @ (np.linalg.inv(fj.T_world_cam) @ fi.T_world_cam).T
    predicted = np.stack([m.fx * Xj[:, 0] / Xj[:, 2] + m.cx, m.fy * Xj[:, 1] / Xj[:, 2] + m.cy], 1)
    err = np.linalg.norm(nxt[:, 0, :] - predicted, axis=1)
    ok = (status[:, 0] == 1) & np.isfinite(err)
    assert ok.mean() > 0.8
    assert np.median(err[ok]) < 0.3 and (err[ok] < 1.0).mean() >= 0.9, f'{scene}: KLT vs GT flow'


def test_noise_and_exposure_change_images_not_geometry():
    kw = dict(scene='yard', trajectory='straight', frames=50, width=160, height=120)
    clean = synth.make_sequence(**kw, noise_sigma=0.0, exposure=0.0)
    noisy = synth.make_sequence(**kw, noise_sigma=3.0, exposure=0.2)
    a, b = clean.frame(20), noisy.frame(20)
    np.testing.assert_array_equal(a.disparity_px, b.disparity_px)
    diff = b.left.astype(float) - a.left.astype(float)
    assert 2.0 < diff.std() < 30.0
    gains = []
    for i in (0, 15, 30, 45):
        c, n = clean.frame(i), noisy.frame(i)
        sky = c.surface_id == 0
        gains.append(n.left[sky].mean() / c.left[sky].mean())
    assert max(gains) - min(gains) > 0.1  # exposure changes over the sequence (+-20 %, period 6 s)


def test_textureless_surfaces_are_flat():
    seq = synth.make_sequence(scene='corridor', trajectory='straight', frames=5, width=160, height=120,
                              noise_sigma=0.0, textureless=1.0)
    f = seq.frame(0)
    assert not _textured(f.left, 1.0)[_away_from_edges(f)].any()


def test_bgr8_images_and_free_image_size():
    seq = synth.make_sequence(scene='street', trajectory='turn', frames=20, width=203, height=97,
                              encoding='bgr8', fx=150.0, cx=90.0, cy=50.0, baseline_m=0.3)
    f = seq.frame(10)
    assert f.left.shape == (97, 203, 3) and f.left.dtype == np.uint8 and f.right.shape == (97, 203, 3)
    assert f.disparity_px.shape == (97, 203)
    assert seq.model.fx == 150.0 and seq.model.cx == 90.0 and seq.model.cy == 50.0
    assert seq.model.baseline_m == pytest.approx(0.3)
    assert np.abs(f.left[..., 0].astype(int) - f.left[..., 2].astype(int)).max() > 10  # coloured


# ------------------------------------------------------------------------------ trajectories


def _rotation_angle(R: np.ndarray) -> float:
    return math.acos(max(-1.0, min(1.0, (np.trace(R) - 1) / 2)))


@pytest.mark.parametrize('scene', synth.SCENES)
@pytest.mark.parametrize('trajectory', synth.TRAJECTORIES)
def test_trajectories_stay_in_free_space(scene, trajectory):
    """Render every 4th frame at 64x48: nothing nearer than 0.25 m in front of the camera."""
    seq = synth.make_sequence(scene=scene, trajectory=trajectory, frames=120, width=64, height=48)
    for i in range(0, 120, 4):
        assert np.nanmin(seq.frame(i).depth_m) > 0.25, f'{scene}/{trajectory} frame {i} inside geometry'


def test_trajectory_shapes():
    scene = synth.make_scene('corridor')
    T0 = synth.T_BODY_CAM
    straight = synth.make_trajectory('straight', scene, 21, 10.0)
    p = np.array([T[:3, 3] for T in straight.T_world_cam])
    np.testing.assert_allclose(p[:, 0], np.arange(21) * 0.1, atol=1e-12)  # 1 m/s along +x
    np.testing.assert_allclose(p[:, 1:], [[0.0, scene.camera_height_m]] * 21, atol=1e-12)
    np.testing.assert_allclose(straight.T_world_cam[0][:3, :3], T0[:3, :3], atol=1e-12)  # optical z = world x
    assert straight.stamps_ns[0] == synth.STAMP0_NS
    assert straight.stamps_ns[10] - straight.stamps_ns[0] == 10**9

    turn = synth.make_trajectory('turn', scene, 100, 10.0)
    z_first, z_last = turn.T_world_cam[0][:3, 2], turn.T_world_cam[-1][:3, 2]  # optical axis in the world
    np.testing.assert_allclose(z_first, [1, 0, 0], atol=1e-9)
    np.testing.assert_allclose(z_last, [0, 1, 0], atol=1e-9)  # turned left by 90 deg

    loop = synth.make_trajectory('loop', scene, 200, 10.0)
    step = np.linalg.norm(loop.T_world_cam[1][:3, 3] - loop.T_world_cam[0][:3, 3])
    closing = np.linalg.norm(loop.T_world_cam[-1][:3, 3] - loop.T_world_cam[0][:3, 3])
    assert closing == pytest.approx(step, rel=1e-6)  # one more step closes the loop

    hand = synth.make_trajectory('handheld', scene, 150, 30.0, seed=3)
    plain = synth.make_trajectory('turn', scene, 150, 30.0, speed_mps=hand.speed_mps)
    jitter_rates = []
    for k in range(149):
        rel_h = hand.T_world_cam[k][:3, :3].T @ hand.T_world_cam[k + 1][:3, :3]
        rel_p = plain.T_world_cam[k][:3, :3].T @ plain.T_world_cam[k + 1][:3, :3]
        rate_h = math.degrees(_rotation_angle(rel_h)) * 30.0
        rate_p = math.degrees(_rotation_angle(rel_p)) * 30.0
        jitter_rates.append(rate_h - rate_p)
    assert 5.0 < max(jitter_rates) <= 30.0  # hand-held rotation on top of the path: <= 30 deg/s


# ------------------------------------------------------------------------------ bad input


@pytest.mark.parametrize(
    ('kwargs', 'match'),
    [
        (dict(scene='kitchen'), r"unknown scene 'kitchen'; accepted: corridor, street, yard"),
        (dict(trajectory='zigzag'), r"unknown trajectory 'zigzag'; accepted: straight, turn, loop, handheld"),
        (dict(encoding='rgb16'), r"unknown encoding 'rgb16'; accepted: mono8, bgr8"),
        (dict(width=0), r'width must be a positive integer, got 0'),
        (dict(height=-5), r'height must be a positive integer, got -5'),
        (dict(frames=0), r'frames must be a positive integer, got 0'),
        (dict(rate_hz=0.0), r'rate_hz must be a positive number, got 0.0'),
        (dict(baseline_m=-0.1), r'baseline_m must be a positive number, got -0.1'),
        (dict(baseline_m=0.0), r'baseline_m must be a positive number, got 0.0'),
        (dict(fx=float('nan')), r'fx must be a positive number, got nan'),
        (dict(noise_sigma=-1.0), r'noise sigma must be >= 0'),
        (dict(exposure=1.5), r'exposure change must be in \[0, 1\)'),
        (dict(textureless=2.0), r'textureless fraction must be in \[0, 1\]'),
        (dict(frames=5000), r"travels .* but scene 'corridor' allows"),
        (dict(right_rotation_deg=(0.2, 0.0)), r'right camera rotation must be 3 angles .* got \(0.2, 0.0\)'),
        (dict(right_rotation_deg=(0.0, 12.0, 0.0)), r'within \+-10, got \(0.0, 12.0, 0.0\)'),
    ],
)
def test_bad_config_raises_synth_error(kwargs, match):
    with pytest.raises(SynthError, match=match):
        synth.make_sequence(**kwargs)


def test_core_synth_does_not_import_ros():
    code = ('import sys, mvg_ros.core.synth; '
            'sys.exit(int(any(m.startswith(("rclpy", "rosbags")) for m in sys.modules)))')
    assert subprocess.run([sys.executable, '-c', code], check=False).returncode == 0


def _left_right_matches(frame: synth.StereoFrame) -> tuple[np.ndarray, np.ndarray]:
    """GFTT corners of the left image tracked into the right one (KLT from the GT disparity, checked back)."""
    p0 = cv2.goodFeaturesToTrack(frame.left, 800, 0.01, 8).reshape(-1, 2).astype(np.float32)
    d = frame.disparity_px[np.rint(p0[:, 1]).astype(int), np.rint(p0[:, 0]).astype(int)]
    p0 = p0[np.isfinite(d)]
    guess = p0 - np.stack([d[np.isfinite(d)], np.zeros(len(p0))], axis=1).astype(np.float32)
    lk = dict(winSize=(21, 21), maxLevel=2, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
              criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 40, 0.001))  # fmt: skip
    p1, ok, _ = cv2.calcOpticalFlowPyrLK(frame.left, frame.right, p0, guess, **lk)
    back, ok_back, _ = cv2.calcOpticalFlowPyrLK(frame.right, frame.left, p1, p0.copy(), **lk)
    good = (ok[:, 0] == 1) & (ok_back[:, 0] == 1) & (np.linalg.norm(back - p0, axis=1) < 0.2)
    return p0[good], p1[good]


def test_right_camera_rotation_mis_rectifies_the_images_not_the_calibration():
    """0.2 deg about the right optical x: matches sit fx * tan(0.2 deg) px lower in the right image."""
    plain = synth.make_sequence(frames=1)
    turned = synth.make_sequence(frames=1, right_rotation_deg=(0.2, 0.0, 0.0))
    model = turned.model
    assert model.right.P.tolist() == plain.model.right.P.tolist()  # the calibration claims a perfect rig
    assert model.right.R.tolist() == np.eye(3).tolist()
    a, b = plain.frame(0), turned.frame(0)
    np.testing.assert_array_equal(a.left, b.left)
    np.testing.assert_array_equal(a.disparity_px, b.disparity_px)
    p0, p1 = _left_right_matches(a)
    assert len(p0) > 300 and abs(float(np.median(p1[:, 1] - p0[:, 1]))) < 0.02  # rectified: same rows
    p0, p1 = _left_right_matches(b)
    dy = p1[:, 1] - p0[:, 1]
    theta = math.radians(0.2)
    want = model.fx * math.tan(theta)  # 1.564 px at the principal point
    assert len(p0) > 300 and float(np.median(dy)) == pytest.approx(want, rel=0.10)
    # exactly, per feature: fy sin(t) (1 + y^2) / (cos(t) - y sin(t)), y = (v - cy) / fy (no x, depth term)
    y = (p0[:, 1] - model.cy) / model.fy
    exact = model.fy * math.sin(theta) * (1 + y**2) / (math.cos(theta) - y * math.sin(theta))
    assert float(np.median(dy - exact)) == pytest.approx(0.0, abs=0.05)


# ------------------------------------------------------------------------------ the synth bag

def _cli(*argv: str) -> int:
    from mvg_ros.cli import main

    return main(['synth', *argv])


SMALL = ('--scene', 'yard', '--trajectory', 'loop', '--frames', '6', '--width', '96', '--height', '72',
         '--rate', '5', '--seed', '4', '--no-progress')


def test_synth_bag_content(tmp_path, capsys):
    from mvg_ros.bag.io import bag_topics, deserialize, read_messages
    from mvg_ros.bag.synth_bag import GT_STEP_PX, TOPICS
    from mvg_ros.ros.convert import (
        camera_infos_to_model,
        image_to_array,
        msg_to_disparity,
        odometry_to_pose,
        stamp_to_ns,
    )

    out = tmp_path / 'bag'
    assert _cli(str(out), *SMALL, '--baseline', '0.2', '--fx', '80') == 0
    summary = capsys.readouterr().out.strip().splitlines()
    assert len(summary) == 1, summary  # one summary line
    assert summary[0].startswith(f'synth: wrote {out} (6 frames 96x72 mono8, scene yard')
    assert ' frames=6 ' in summary[0]
    seq = synth.make_sequence(scene='yard', trajectory='loop', frames=6, width=96, height=72, rate_hz=5.0,
                              seed=4, baseline_m=0.2, fx=80.0)
    topics = bag_topics(out)
    assert topics == {
        TOPICS['left_image']: ('sensor_msgs/msg/Image', 6),
        TOPICS['right_image']: ('sensor_msgs/msg/Image', 6),
        TOPICS['left_info']: ('sensor_msgs/msg/CameraInfo', 6),
        TOPICS['right_info']: ('sensor_msgs/msg/CameraInfo', 6),
        TOPICS['odom']: ('nav_msgs/msg/Odometry', 6),
        TOPICS['disparity']: ('stereo_msgs/msg/DisparityImage', 6),
    }
    msgs: dict[str, list] = {}
    for m in read_messages(out):
        msg = deserialize(m.data, m.msgtype)
        stamp = msg.header.stamp
        assert stamp_to_ns(stamp) == m.stamp_ns  # header stamp == log time
        msgs.setdefault(m.topic, []).append(msg)
    frames = list(seq)
    for i, f in enumerate(frames):
        assert stamp_to_ns(msgs[TOPICS['odom']][i].header.stamp) == f.stamp_ns == seq.trajectory.stamps_ns[i]
        left = msgs[TOPICS['left_image']][i]
        assert left.header.frame_id == 'stereo_left_optical' and left.encoding == 'mono8'
        np.testing.assert_array_equal(image_to_array(left), f.left)
        right = msgs[TOPICS['right_image']][i]
        assert right.header.frame_id == 'stereo_right_optical'
        np.testing.assert_array_equal(image_to_array(right), f.right)
        model = camera_infos_to_model(msgs[TOPICS['left_info']][i], msgs[TOPICS['right_info']][i])
        assert model == seq.model and model.calibration_problems() == []
        info_r = msgs[TOPICS['right_info']][i]
        assert info_r.p[3] == pytest.approx(-80.0 * 0.2) and list(info_r.d) == [0.0] * 5
        assert list(info_r.k) == [80.0, 0, 47.5, 0, 80.0, 35.5, 0, 0, 1]
        assert list(info_r.r) == [1, 0, 0, 0, 1, 0, 0, 0, 1]
        odom = msgs[TOPICS['odom']][i]
        assert odom.header.frame_id == 'odom' and odom.child_frame_id == 'stereo_left_optical'
        _, T = odometry_to_pose(odom)
        np.testing.assert_allclose(T, seq.trajectory.T_world_cam[i], atol=1e-12)
        disp, meta = msg_to_disparity(msgs[TOPICS['disparity']][i])
        assert meta.f == 80.0 and meta.T == pytest.approx(0.2) and meta.delta_d == GT_STEP_PX
        assert meta.frame_id == 'stereo_left_optical'
        assert np.array_equal(np.isnan(disp), np.isnan(f.disparity_px))
        ok = np.isfinite(disp)
        assert np.abs(disp[ok] - f.disparity_px[ok]).max() <= GT_STEP_PX / 2 + 1e-6
        assert np.nanmax(disp) <= meta.max_disparity


def test_synth_bag_is_byte_identical(tmp_path):
    paths = []
    for sub in ('a', 'b'):
        out = tmp_path / sub / 'bag'
        assert _cli(str(out), *SMALL, '--encoding', 'bgr8', '--noise', '2', '--exposure', '0.1') == 0
        paths.append(out)
    files_a = sorted(p.name for p in paths[0].iterdir())
    assert files_a == sorted(p.name for p in paths[1].iterdir()) == ['bag.mcap', 'metadata.yaml']
    for name in files_a:
        assert (paths[0] / name).read_bytes() == (paths[1] / name).read_bytes(), name


def test_synth_right_rotation_changes_only_the_right_images(tmp_path, capsys):
    from mvg_ros.bag.io import read_messages
    from mvg_ros.bag.synth_bag import TOPICS

    bags = {}
    flag = '--right-rotation-deg'
    runs = {'zero': (flag, '0,0,0'), 'plain': (), 'turned': (flag, '0.5,0,0')}
    for name, extra in runs.items():
        assert _cli(str(tmp_path / name / 'bag'), *SMALL, *extra) == 0
        bags[name] = {}
        for m in read_messages(tmp_path / name / 'bag'):
            bags[name].setdefault(m.topic, []).append(m.data)
    zero, plain = ((tmp_path / name / 'bag' / 'bag.mcap').read_bytes() for name in ('zero', 'plain'))
    assert zero == plain  # 0,0,0 is the default, byte for byte
    for topic, data in bags['plain'].items():  # camera_info (R = I, ideal P), GT, left: unchanged
        assert (bags['turned'][topic] == data) == (topic != TOPICS['right_image']), topic


@pytest.mark.parametrize(
    ('argv', 'match'),
    [
        (('--scene', 'moon'), "unknown scene 'moon'; accepted: corridor, street, yard"),
        (('--trajectory', 'spiral'), "unknown trajectory 'spiral'; accepted: straight, turn, loop, handheld"),
        (('--width', '-3'), 'width must be a positive integer, got -3'),
        (('--rate', '0'), 'rate_hz must be a positive number, got 0.0'),
        (('--baseline', '0'), 'baseline_m must be a positive number, got 0.0'),
        (('--frames', '0'), 'frames must be a positive integer, got 0'),
        (('--right-rotation-deg', '0.2,x,0'), "--right-rotation-deg '0.2,x,0': expected three numbers"),
        (('--right-rotation-deg', 'nan,0,0'), 'right camera rotation must be 3 angles'),
    ],
)
def test_synth_cli_bad_input_one_line_no_bag(tmp_path, capsys, argv, match):
    out = tmp_path / 'bag'
    assert _cli(str(out), '--no-progress', *argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and match in err[0] and err[0].startswith('mvg-ros synth: error:')
    assert list(tmp_path.iterdir()) == []


def test_synth_error_midway_leaves_no_partial_bag(tmp_path, monkeypatch):
    from mvg_ros.bag import synth_bag

    real = synth.Sequence_.frame

    def failing(self, index):
        if index == 3:
            raise SynthError('boom at frame 3')
        return real(self, index)

    monkeypatch.setattr(synth.Sequence_, 'frame', failing)
    with pytest.raises(SynthError, match='boom at frame 3'):
        synth_bag.write_bag(tmp_path / 'bag', synth.SynthConfig(scene='yard', frames=6, width=64, height=48),
                            progress=False)
    assert list(tmp_path.iterdir()) == []


def test_synth_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / 'bag'
    assert _cli(str(out), *SMALL) == 0
    before = (out / 'bag.mcap').read_bytes()
    assert _cli(str(out), *SMALL) == 1
    assert 'exists already; pass --overwrite' in capsys.readouterr().err
    assert _cli(str(out), *SMALL, '--overwrite') == 0
    assert (out / 'bag.mcap').read_bytes() == before


def test_bench_synth_prints_one_line_per_scene_ending_in_ratio(capsys):
    # format only (no timing asserted on a shared machine): a 640x480 stereo frame with ground
    # truth per scene, then a summary line; each line human-readable, key=value pairs at its end
    import argparse
    import re

    from mvg_ros.bench import synth as bench

    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    assert bench.run(parser.parse_args(['--repeat', '1'])) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == len(synth.SCENES) + 1
    for scene, line in zip(synth.SCENES, lines, strict=False):
        assert line.startswith(f'synth {scene} 640x480 mono8: ') and f' scene={scene} ' in line, line
    assert lines[-1].startswith('synth all scenes: slowest ')
    for line in lines:
        m = re.search(r' ms=(\d+\.\d+) .* ratio=(\d+\.\d+)( ratio_numpy=\d+\.\d+)?$', line)
        assert m and float(m.group(1)) > 0 and float(m.group(2)) > 0, line


# ------------------------------------------------------------------------------ sample bags


def _readme_commands() -> dict[str, list[str]]:
    """Bag name -> argv of `mvg-ros synth` from the ``mvg-ros synth bags/NAME ...`` lines of the README."""
    out = {}
    for line in (REPO / 'bags' / 'README.md').read_text().splitlines():
        line = line.strip().strip('`')
        if line.startswith('mvg-ros synth bags/'):
            argv = line.split()[2:]
            out[Path(argv[0]).name] = argv
    return out


def test_sample_bags_listed_and_small():
    commands = _readme_commands()
    assert len(commands) >= 2
    options = {name: dict(zip(argv[1::2], argv[2::2], strict=False)) for name, argv in commands.items()}
    trajectories = {o['--trajectory'] for o in options.values()}
    assert 'straight' in trajectories and 'handheld' in trajectories  # handheld: turns + hand rotation
    for name, o in options.items():  # small: 60-150 frames at 10-20 Hz
        assert 60 <= int(o['--frames']) <= 150 and 10 <= float(o['--rate']) <= 20, name
    total = 0
    for name in commands:
        bag = REPO / 'bags' / name
        assert (bag / 'metadata.yaml').exists() and (bag / f'{name}.mcap').exists(), name
        total += sum(p.stat().st_size for p in bag.iterdir())
    assert total <= 30e6


@pytest.mark.parametrize('name', sorted(_readme_commands()) if (REPO / 'bags' / 'README.md').exists() else [])
def test_sample_bag_regenerates_identically(tmp_path, name):
    """Regenerate a sample bag from its README command; compare it with the committed one.

    Byte identity is expected with the pinned library versions (requirements.txt), except in the
    last bit of float64 poses, which CPU-specific float kernels can round differently (the committed bags and
    an AMD EPYC differ so in 9 of 90 ground-truth quaternions), so Odometry messages are compared
    to 1e-12. Anything else that differs fails with the topics and the largest byte difference
    (e.g. grey levels), so the cause is visible at once.
    """
    from mvg_ros.bag.io import deserialize, read_messages
    from mvg_ros.ros.convert import odometry_to_pose

    argv = _readme_commands()[name]
    out = tmp_path / name
    assert _cli(str(out), *argv[1:], '--no-progress') == 0
    committed = REPO / 'bags' / name
    files = ('metadata.yaml', f'{name}.mcap')
    if all((out / f).read_bytes() == (committed / f).read_bytes() for f in files):
        return
    a, b = list(read_messages(committed)), list(read_messages(out))
    assert [(m.topic, m.stamp_ns) for m in a] == [(m.topic, m.stamp_ns) for m in b]
    pairs = [(x, y) for x, y in zip(a, b, strict=True) if x.data != y.data]
    for x, y in [(x, y) for x, y in pairs if x.msgtype == 'nav_msgs/msg/Odometry']:
        (tx, Tx), (ty, Ty) = (odometry_to_pose(deserialize(m.data, m.msgtype)) for m in (x, y))
        assert tx == ty and np.abs(Tx - Ty).max() <= 1e-12, f'{name}: {x.topic} at {x.stamp_ns} ns differs'
    pairs = [(x, y) for x, y in pairs if x.msgtype != 'nav_msgs/msg/Odometry']
    if not pairs:
        return
    worst = max(
        (int(np.abs(np.frombuffer(x.data, np.uint8).astype(int) - np.frombuffer(y.data, np.uint8)).max())
         for x, y in pairs if len(x.data) == len(y.data)),
        default=-1,
    )
    differing = sorted({x.topic for x, _ in pairs})
    pytest.fail(f'{name}: bytes differ from the committed bag on {differing} (max byte diff {worst})')


def test_sample_bags_dir_has_only_listed_bags():
    listed = set(_readme_commands())
    present = {p.name for p in (REPO / 'bags').iterdir() if p.is_dir()}
    assert present == listed
