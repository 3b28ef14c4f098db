"""mvg_ros.core.odometry: the stereo VO frontend frame by frame against synthetic and real ground truth.

Synthetic: corridor sequences (straight, a 90-degree turn, hand-held), 640x480 at 10 Hz, 40 frames,
each rendered and run once per module. The estimate ``T_odom_base @ T_base_cam`` (the left camera in
odom) is compared with the renderer's ``T_world_cam``, both taken relative to their first frame.
Faults run on a 320x240 corridor. Real: KITTI excerpt_a and EuRoC V1_01_easy_micro from
../shared/data, skipped when absent. Each bound says what was measured when it was set.
"""

import dataclasses
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from mvg_ros.core import metrics
from mvg_ros.core.epipolar import pose_difference_deg
from mvg_ros.core.lie import exp_so3, inv_pose, log_so3, make_pose
from mvg_ros.core.motion import Pinhole
from mvg_ros.core.odometry import OdometryParams, StereoOdometry, TrackingState
from mvg_ros.core.synth import make_sequence
from mvg_ros.core.tracks import OBSERVATION_DTYPE

DATA = Path(__file__).resolve().parents[2] / 'shared' / 'data'
KITTI = DATA / 'kitti_odometry' / 'sequences' / 'excerpt_a'
EUROC = DATA / 'euroc_mav' / 'V1_01_easy_micro' / 'mav0'

OK, LOST, RECOVERING = TrackingState.OK, TrackingState.LOST, TrackingState.RECOVERING
RECOVER = OdometryParams().recover_frames


def pinhole(model, **changes):
    return dataclasses.replace(
        Pinhole(model.fx, model.fy, model.cx, model.cy, model.baseline_m, model.delta_cx), **changes
    )


def relative(T):
    """Poses (N,4,4) expressed in the first one."""
    return inv_pose(T[0]) @ T


def cam_poses(odo, results):
    return np.stack([r.T_odom_base @ odo.T_base_cam for r in results])


def pose_error(T, T_ref):
    """(translation m, rotation deg) of inv(T_ref) @ T."""
    E = inv_pose(T_ref) @ T
    return float(np.linalg.norm(E[:3, 3])), math.degrees(float(np.linalg.norm(log_so3(E[:3, :3]))))


def steps_m(T):
    return np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)


def bilinear(img, u, v):
    a = img.astype(np.float64)
    x0, y0 = np.floor(u).astype(int), np.floor(v).astype(int)
    ax, ay = u - x0, v - y0
    val = (a[y0, x0] * (1 - ax) * (1 - ay) + a[y0, x0 + 1] * ax * (1 - ay)
           + a[y0 + 1, x0] * (1 - ax) * ay + a[y0 + 1, x0 + 1] * ax * ay)
    nb = np.stack([a[y0 + dy, x0 + dx] for dy in (0, 1) for dx in (0, 1)], axis=1)
    with np.errstate(invalid='ignore'):
        smooth = np.isfinite(nb).all(axis=1) & (nb.max(axis=1) - nb.min(axis=1) < 0.1 * nb.mean(axis=1))
    return val, smooth


@dataclasses.dataclass
class Run:
    """One synthetic sequence through the frontend: what the tests need of it."""

    model: object
    odo: StereoOdometry
    results: list
    T_gt: np.ndarray  # T_world_cam (N,4,4)
    stamps: list
    disparity: dict  # frame index -> GT disparity, at keyframes
    images: list | None  # (left, right) per frame when kept

    @property
    def T_est(self):
        return cam_poses(self.odo, self.results)


def run_sequence(trajectory, frames=40, width=640, height=480, keep_images=False, **kw):
    seq = make_sequence(
        scene='corridor', trajectory=trajectory, frames=frames, width=width, height=height, **kw
    )
    cam = pinhole(seq.model)
    odo = StereoOdometry()
    results, poses, stamps, disparity, images = [], [], [], {}, []
    for i, f in enumerate(seq):
        r = odo.process(f.left, f.right, f.stamp_ns, cam)
        results.append(r)
        poses.append(f.T_world_cam)
        stamps.append(f.stamp_ns)
        if r.keyframe is not None:
            disparity[i] = f.disparity_px
        if keep_images:
            images.append((f.left, f.right))
    return Run(seq.model, odo, results, np.stack(poses), stamps, disparity, images if keep_images else None)


@pytest.fixture(scope='module')
def runs():
    return {
        'straight': run_sequence('straight', keep_images=True),
        'turn': run_sequence('turn'),
        'handheld': run_sequence('handheld'),
    }


SEQUENCES = ('straight', 'turn', 'handheld')


# ------------------------------------------------------------------------------------------ accuracy


# measured (ATE RMSE m, drift %, rotational drift deg/m over 1, 2, 3 m segments):
# straight 0.0010, 0.128, 0.0167; turn 0.0036, 0.346, 0.0118; handheld 0.0043, 0.397, 0.0163
TRAJECTORY_BOUNDS = {
    'straight': (0.002, 0.25, 0.035),
    'turn': (0.007, 0.7, 0.025),
    'handheld': (0.0085, 0.8, 0.033),
}


@pytest.mark.parametrize('name', SEQUENCES)
def test_trajectory_accuracy(runs, name):
    run = runs[name]
    gt, est = relative(run.T_gt), relative(run.T_est)
    assert np.allclose(run.results[0].T_odom_base, np.eye(4))  # odom is the body at the start
    path = metrics.path_length_m(gt)
    assert 3.8 < path < 4.1  # about 1 m/s for 4 s
    if name != 'straight':  # the turn is in the sequence (measured 89.4 and 85.6 deg)
        assert pose_error(gt[-1], np.eye(4))[1] > 80
    ate_bound, drift_bound, rot_bound = TRAJECTORY_BOUNDS[name]
    ate, _ = metrics.ate(gt, est)
    drift = metrics.kitti_drift(gt, est, lengths_m=(1.0, 2.0, 3.0), step_frames=5)
    assert drift.segments >= 10
    assert ate.rmse <= ate_bound, ate
    assert drift.translation_pct <= drift_bound, drift
    assert drift.rotation_deg_per_m <= rot_bound, drift
    # the estimated path has the right length: the scale comes from the stereo depths
    assert metrics.path_length_m(est) / path == pytest.approx(1.0, abs=0.01)


@pytest.mark.parametrize('name', SEQUENCES)
def test_state_stays_ok_on_good_data(runs, name):
    run = runs[name]
    assert [r.state for r in run.results] == [OK] * len(run.results)
    assert all(r.event == '' for r in run.results)
    assert run.odo.losses == run.odo.resets == 0
    for r in run.results[1:]:
        assert r.stats['inliers_pnp'] >= 200  # measured >= 334 (straight), 459, 413
        assert r.pose_covariance.shape == (6, 6) and np.allclose(r.pose_covariance, r.pose_covariance.T)
        assert np.linalg.eigvalsh(r.pose_covariance).min() > -1e-12
        assert len(r.uv) == len(r.uv_prev) == len(r.inlier) == r.stats['features']


def test_twist_matches_the_ground_truth_velocity(runs):
    run = runs['straight']
    dt = 0.1
    T_base_cam = run.odo.T_base_cam
    for k in range(2, len(run.results)):
        gt_body = T_base_cam @ inv_pose(run.T_gt[k - 1]) @ run.T_gt[k] @ inv_pose(T_base_cam)
        v_gt = gt_body[:3, 3] / dt
        assert np.linalg.norm(run.results[k].twist[:3] - v_gt) < 0.02  # m/s, of 1 m/s (measured 0.008)
    assert run.results[10].twist[0] == pytest.approx(1.0, abs=0.05)  # base_link x is forward


# measured (median rotation error deg, median direction error deg) of FrameResult.essential:
# straight 0.0041, 0.132; turn 0.0060, 0.226; handheld 0.0052, 0.163 (issue goal: 0.03, 0.5)
ESSENTIAL_BOUNDS = {'straight': (0.012, 0.27), 'turn': (0.012, 0.45), 'handheld': (0.012, 0.33)}


@pytest.mark.parametrize('name', SEQUENCES)
def test_essential_pose_against_ground_truth(runs, name):
    run = runs[name]
    rot, dirs, scale = [], [], []
    for k in range(1, len(run.results)):
        E = run.results[k].essential
        if E is None:
            continue
        ref = inv_pose(run.T_gt[k - 1]) @ run.T_gt[k]  # T_prev_cur of the left camera
        r, d = pose_difference_deg(E, ref)
        rot.append(r)
        dirs.append(d)
        scale.append(np.linalg.norm(E[:3, 3]) / np.linalg.norm(ref[:3, 3]))
        cov = run.results[k].essential_covariance
        assert cov.shape == (6, 6) and (np.diag(cov) > 0).all()
    assert len(rot) >= 0.9 * (len(run.results) - 1)  # measured: every frame
    rot_bound, dir_bound = ESSENTIAL_BOUNDS[name]
    assert np.median(rot) <= min(rot_bound, 0.03)
    assert np.median(dirs) <= min(dir_bound, 0.5)
    assert np.median(np.abs(np.array(scale) - 1)) < 0.02  # measured 0.6-0.9 %


# ------------------------------------------------------------------------------------------ keyframes


def keyframes_of(run):
    return [(i, r.keyframe) for i, r in enumerate(run.results) if r.keyframe is not None]


@pytest.mark.parametrize('name', SEQUENCES)
def test_keyframes_are_consistent(runs, name):
    run = runs[name]
    kfs = keyframes_of(run)
    assert len(kfs) >= 4  # measured 5 (straight: every second), 14, 16
    assert [kf.keyframe_id for _, kf in kfs] == list(range(len(kfs)))
    assert kfs[0][0] == 0 and kfs[0][1].T_prev_curr is None and kfs[0][1].motion_covariance is None
    assert not any(kf.reset for _, kf in kfs)
    stamps = [kf.stamp_ns for _, kf in kfs]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
    T_base_cam = run.odo.T_base_cam
    for (i0, a), (i1, b) in zip(kfs, kfs[1:], strict=False):
        assert b.stamp_ns == run.stamps[i1]
        assert i1 - i0 <= 10  # at least every keyframe_max_interval_s = 1 s
        assert np.allclose(b.T_odom_base, run.results[i1].T_odom_base)
        # the motion handed to the backend is the one between the published keyframe poses
        assert np.allclose(inv_pose(a.T_odom_base) @ b.T_odom_base, b.T_prev_curr, atol=1e-9)
        gt_body = T_base_cam @ inv_pose(run.T_gt[i0]) @ run.T_gt[i1] @ inv_pose(T_base_cam)
        t_err, r_err = pose_error(b.T_prev_curr, gt_body)
        assert t_err < 0.005 and r_err < 0.05  # measured <= 2.4 mm, <= 0.022 deg
        C = b.motion_covariance
        assert np.allclose(C, C.T) and np.linalg.eigvalsh(C).min() > 0
    for _, kf in kfs:
        obs = kf.observations
        assert obs.dtype == OBSERVATION_DTYPE and len(obs) >= 300  # measured 599-678
        assert (obs['keyframe_id'] == kf.keyframe_id).all() and (obs['stamp_ns'] == kf.stamp_ns).all()
        assert len(np.unique(obs['landmark_id'])) == len(obs)
        assert (obs['u_left_px'] - obs['u_right_px'] > 0).all()


# measured, pooled over consecutive keyframe pairs (median px, share within 1 px):
# straight (8-9 frames apart, 0.9 m forward: KLT drifts under the zoom) 0.62, 0.79; turn (3 frames)
# 0.18, 0.985; handheld 0.17, 0.99; none beyond 3.5 px
REPROJECTION_BOUNDS = {'straight': (1.0, 0.6), 'turn': (0.35, 0.93), 'handheld': (0.33, 0.95)}


@pytest.mark.parametrize('name', SEQUENCES)
def test_keyframe_observations_reproject(runs, name):
    """Each observation against GT: its right u from the GT disparity, and the landmark seen at the
    previous keyframe (placed with the GT depth and pose there) projected with this keyframe's GT pose."""
    run = runs[name]
    m = run.model
    kfs = keyframes_of(run)
    right_err, cross_err = [], []
    previous = None
    for i, kf in kfs:
        obs = kf.observations
        d_gt, smooth = bilinear(run.disparity[i], obs['u_left_px'], obs['v_px'])
        right_err.append(np.abs(obs['u_left_px'] - obs['u_right_px'] - d_gt)[smooth])
        z = m.fx * m.baseline_m / d_gt
        X_cam = np.stack([(obs['u_left_px'] - m.cx) / m.fx * z, (obs['v_px'] - m.cy) / m.fy * z, z], axis=1)
        X_world = X_cam @ run.T_gt[i][:3, :3].T + run.T_gt[i][:3, 3]
        if previous is not None:
            ids, X_prev = previous
            common, a, b = np.intersect1d(ids, obs['landmark_id'], return_indices=True)
            T_cw = inv_pose(run.T_gt[i])
            Y = X_prev[a] @ T_cw[:3, :3].T + T_cw[:3, 3]
            u = m.fx * Y[:, 0] / Y[:, 2] + m.cx
            v = m.fy * Y[:, 1] / Y[:, 2] + m.cy
            e = np.hypot(u - obs['u_left_px'][b], v - obs['v_px'][b])
            assert len(common) >= 150
            cross_err.append(e[np.isfinite(e)])
        previous = (obs['landmark_id'][smooth], X_world[smooth])
    right_err = np.concatenate(right_err)
    # measured: 99.7 % within 1 px, median 0.064-0.078 px
    assert (right_err < 1.0).mean() >= 0.98 and np.median(right_err) < 0.15
    cross_err = np.concatenate(cross_err)
    med_bound, share_bound = REPROJECTION_BOUNDS[name]
    assert np.median(cross_err) <= med_bound
    assert (cross_err < 1.0).mean() >= share_bound
    assert (cross_err < 5.0).mean() >= 0.99  # no landmark id handed to another point


# ------------------------------------------------------------------------------------------ disparity offset


@pytest.mark.parametrize('name', SEQUENCES)
def test_disparity_offset_stays_near_zero_on_an_exact_rig(runs, name):
    offsets = np.array([r.stats['disparity_offset_px'] for r in runs[name].results])
    applied = np.array([r.stats['disparity_offset_applied_px'] for r in runs[name].results])
    # measured: the estimate within -0.056 (straight), -0.099 (turn), -0.113 px (handheld), all inside
    # the 0.15 px dead zone, so nothing is applied; sigma at its 0.02 floor
    assert np.abs(offsets).max() <= 0.14
    assert not applied.any()
    assert runs[name].results[-1].stats['disparity_offset_sigma_px'] == pytest.approx(0.02)


def replay(odo, run, cam):
    return [odo.process(lr[0], lr[1], s, cam) for lr, s in zip(run.images, run.stamps, strict=True)]


@pytest.mark.parametrize('error_px', [0.3, -0.3])
def test_disparity_offset_recovers_a_calibration_error(runs, error_px):
    run = runs['straight']
    cam = pinhole(run.model, delta_cx=error_px)  # claims a principal-point shift that is not there
    odo = StereoOdometry()
    res = replay(odo, run, cam)
    offsets = np.array([r.stats['disparity_offset_px'] for r in res])
    # measured: +0.3 -> -0.295 px (-0.285 after 10 frames); -0.3 -> +0.252 px (+0.254 after 10)
    assert offsets[-1] == pytest.approx(-error_px, abs=0.075)
    assert offsets[10] == pytest.approx(-error_px, abs=0.1)
    assert odo.cam.delta_cx == pytest.approx(error_px + offsets[-1])
    assert all(r.state is OK for r in res)
    ate, _ = metrics.ate(relative(run.T_gt), relative(cam_poses(odo, res)))
    assert ate.rmse < 0.004  # measured 1.1 mm and 2.5 mm (the exact rig: 1.0 mm)
    if error_px > 0:
        plain = StereoOdometry(params=OdometryParams(estimate_disparity_offset=False))
        res_plain = replay(plain, run, cam)
        ate_plain, _ = metrics.ate(relative(run.T_gt), relative(cam_poses(plain, res_plain)))
        assert ate_plain.rmse > 3 * ate.rmse  # measured 23 mm without the estimate


# ------------------------------------------------------------------------------------------ faults


FW, FH, FN = 320, 240, 40


@pytest.fixture(scope='module')
def fault_seq():
    seq = make_sequence(scene='corridor', trajectory='straight', frames=FN, width=FW, height=FH)
    return seq, list(seq)


def run_items(items, cam, odo=None):
    odo = odo or StereoOdometry()
    return odo, [odo.process(left, right, stamp, cam) for left, right, stamp in items]


def items_of(frames, idx):
    return [(frames[i].left, frames[i].right, frames[i].stamp_ns) for i in idx]


def assert_recovers(states, start):
    """From ``start`` on: RECOVERING for recover_frames frames, then OK to the end."""
    assert states[start:start + RECOVER] == [RECOVERING] * RECOVER, states
    assert states[start + RECOVER:] == [OK] * (len(states) - start - RECOVER), states


@pytest.mark.parametrize('kind', ['black', 'grey'])
def test_textureless_frames(fault_seq, kind):
    seq, frames = fault_seq
    blank = np.zeros((FH, FW), np.uint8) if kind == 'black' else np.full((FH, FW), 128, np.uint8)
    items = items_of(frames, range(30))
    for i in (10, 11, 12):
        items[i] = (blank, blank, frames[i].stamp_ns)
    odo, res = run_items(items, pinhole(seq.model))
    states = [r.state for r in res]
    assert states[:10] == [OK] * 10
    for r in res[10:13]:
        assert r.state is LOST and 'tracking lost' in r.event
        assert r.keyframe is not None and r.keyframe.reset and r.keyframe.T_prev_curr is None
        assert len(r.keyframe.observations) == 0
    # the first good frame has nothing to track from: lost once more, re-initialised from it
    assert states[13] is LOST and len(res[13].keyframe.observations) > 200
    assert_recovers(states, 14)
    est, gt = relative(cam_poses(odo, res)), relative(np.stack([f.T_world_cam for f in frames[:30]]))
    # the motion model carries the pose over the blank frames: no jump, the last good step repeated
    s = steps_m(est)
    assert np.abs(s[9:13] - s[8]).max() < 1e-6  # exactly the constant-velocity step (0.098 m)
    # measured: 14 mm and 0.13 deg off at the end (9 mm when tracking resumed)
    t_err, r_err = pose_error(est[-1], gt[-1])
    assert t_err < 0.025 and r_err < 0.25
    # after the recovery the motion is measured again
    t_err, r_err = pose_error(inv_pose(est[14]) @ est[29], inv_pose(gt[14]) @ gt[29])
    assert t_err < 0.01 and r_err < 0.1  # measured 5.8 mm, 0.05 deg


def test_ten_dropped_frames(fault_seq):
    seq, frames = fault_seq
    idx = list(range(10)) + list(range(20, FN))
    odo, res = run_items(items_of(frames, idx), pinhole(seq.model))
    # tracked across the 1.1 s gap (the motion model does not predict over > 1 s; KLT finds them)
    assert all(r.state is OK for r in res) and all(r.event == '' for r in res)
    assert res[10].stats['inliers_pnp'] >= 40  # measured 81
    est, gt = relative(cam_poses(odo, res)), relative(np.stack([frames[i].T_world_cam for i in idx]))
    assert steps_m(est)[9] == pytest.approx(steps_m(gt)[9], abs=0.012)  # 1.1 m: measured 6 mm off
    t_err, r_err = pose_error(est[-1], gt[-1])
    assert t_err < 0.012 and r_err < 0.2  # measured 11.0 mm, 0.05 deg (5.8 mm before the keyframe alignment)


def test_repeated_frame_resets(fault_seq):
    seq, frames = fault_seq
    idx = list(range(15)) + [14] + list(range(15, 30))
    odo, res = run_items(items_of(frames, idx), pinhole(seq.model))
    r = res[15]
    assert 'is not after the previous one' in r.event and 'reset to the origin' in r.event
    assert np.allclose(r.T_odom_base, np.eye(4))
    assert r.keyframe is not None and r.keyframe.reset and r.keyframe.T_prev_curr is None
    assert odo.resets == 1 and all(x.event == '' for x in res[16:])
    states = [x.state for x in res]
    assert states[:15] == [OK] * 15
    assert states[15] is RECOVERING  # the reset frame, then recover_frames more
    assert_recovers(states, 16)
    # from the reset on, the odometry starts again at the repeated frame
    est = relative(cam_poses(odo, res[15:]))
    gt = relative(np.stack([frames[i].T_world_cam for i in idx[15:]]))
    errors = [pose_error(e, g)[0] for e, g in zip(est, gt, strict=True)]
    assert max(errors) < 0.005  # measured 2.7 mm


def test_stamps_going_backwards_reset_to_the_origin(fault_seq):
    seq, frames = fault_seq
    idx = list(range(20)) * 2  # a bag played in a loop
    odo, res = run_items(items_of(frames, idx), pinhole(seq.model))
    r = res[20]
    assert 'is not after the previous one' in r.event and 'odometry reset to the origin' in r.event
    assert np.allclose(r.T_odom_base, np.eye(4))
    assert r.keyframe.reset
    states = [x.state for x in res]
    assert states[:20] == [OK] * 20
    assert states[20] is RECOVERING
    assert_recovers(states, 21)
    first, second = cam_poses(odo, res[:20]), cam_poses(odo, res[20:])
    gt = relative(np.stack([f.T_world_cam for f in frames[:20]]))
    for a, b, g in zip(relative(first), relative(second), gt, strict=True):
        # the second pass repeats the first (measured 0.8 mm apart: the disparity offset estimate
        # is kept over the reset)
        assert pose_error(b, a)[0] < 0.0015
        assert pose_error(b, g)[0] < 0.01  # measured 4.9 mm


@pytest.mark.parametrize('turn', [90.0, -90.0])
def test_sudden_view_change(fault_seq, turn):
    """At frame 15 the view turns by 90 degrees about the vertical axis (and stays turned)."""
    seq, frames = fault_seq
    R = make_pose(exp_so3([0.0, math.radians(turn), 0.0]), np.zeros(3))  # about the optical y (down)
    shown = frames[:15] + [seq.renderer.render(f.T_world_cam @ R, f.index, f.stamp_ns) for f in frames[15:]]
    odo, res = run_items(items_of(shown, range(FN)), pinhole(seq.model))
    states = [r.state for r in res]
    assert states[:15] == [OK] * 15
    assert states[15] is LOST and 'tracking lost' in res[15].event and res[15].keyframe.reset
    assert_recovers(states, 16)
    est = cam_poses(odo, res)
    gt = np.stack([f.T_world_cam for f in shown])
    # continuous: the lost frame follows the motion model, no step exceeds the model's
    s = steps_m(est)
    assert abs(s[14] - s[13]) < 1e-6  # the constant-velocity step (0.099 m)
    assert s.max() < 1.5 * steps_m(gt).max()
    for k in range(15, FN):
        assert pose_error(est[k], est[k - 1])[1] < 0.15  # no rotation jump either (measured <= 0.07 deg)
    # the covariance says so: sigma 0.5 m after the loss, millimetres before
    sigma = [math.sqrt(max(np.diag(r.pose_covariance)[:3])) for r in res]
    assert sigma[14] < 0.005 and min(sigma[15:]) > 0.1  # measured 2.2 mm, then 0.50 m
    # the good frames after it are measured: the motion from frame 17 to 39 against GT
    t_err, r_err = pose_error(inv_pose(est[17]) @ est[39], inv_pose(gt[17]) @ gt[39])
    assert t_err < 0.008 and r_err < 0.17  # measured 2.6-4.2 mm, 0.05-0.09 deg


def test_calibration_change_mid_stream(fault_seq):
    """From frame 15 on the images come from a zoomed camera (fx 0.8 W instead of 0.7 W), and say so."""
    seq, frames = fault_seq
    zoomed = make_sequence(
        scene='corridor', trajectory='straight', frames=FN, width=FW, height=FH, fx=0.8 * FW
    )
    cam, cam2 = pinhole(seq.model), pinhole(zoomed.model)
    odo = StereoOdometry()
    res = [odo.process(f.left, f.right, f.stamp_ns, cam) for f in frames[:15]]
    res += [odo.process(f.left, f.right, f.stamp_ns, cam2) for f in (zoomed.frame(i) for i in range(15, FN))]
    r = res[15]
    assert 'calibration changed' in r.event and r.keyframe.reset and r.keyframe.T_prev_curr is None
    assert odo.calibration == cam2 and odo.cam.fx == cam2.fx
    assert odo.resets == 0 and not np.allclose(r.T_odom_base, np.eye(4))  # not a reset to the origin
    states = [x.state for x in res]
    assert states[:15] == [OK] * 15
    assert states[15] is RECOVERING
    assert_recovers(states, 16)
    est = cam_poses(odo, res)
    gt = np.stack([f.T_world_cam for f in frames])
    # re-initialised at the current pose: that frame's own motion (0.1 m) is not counted
    assert abs(steps_m(est)[14] - steps_m(gt)[14]) < 0.005  # the motion model carries the change frame
    assert steps_m(est)[15:].max() < 0.12
    t_err, r_err = pose_error(inv_pose(est[15]) @ est[-1], inv_pose(gt[15]) @ gt[-1])
    assert t_err < 0.007 and r_err < 0.18  # measured 3.6 mm, 0.09 deg
    assert pose_error(relative(est)[-1], relative(gt)[-1])[0] < 0.03  # the whole run


def test_parameter_validation():
    from mvg_ros.errors import ParameterError

    with pytest.raises(ParameterError, match="essential_method='svd'"):
        OdometryParams(essential_method='svd')
    with pytest.raises(ParameterError, match='min_inliers_lost=50'):
        OdometryParams(min_inliers_lost=50, min_inliers_ok=40)


# ------------------------------------------------------------------------------------------ real data


def test_kitti_excerpt():
    if not KITTI.is_dir():
        pytest.skip(f'KITTI excerpt not found at {KITTI} (../shared/data is not part of the repository)')
    from mvg_ros.core.datasets import load_kitti

    s = load_kitti(KITTI)
    c = s.camera
    cam = Pinhole(c.fx, c.fy, c.cx, c.cy, c.baseline_m, c.delta_cx)
    odo = StereoOdometry()
    grey = cv2.IMREAD_GRAYSCALE
    res = [
        odo.process(cv2.imread(str(lp), grey), cv2.imread(str(rp), grey), st, cam)
        for lp, rp, st in zip(s.left_paths, s.right_paths, s.stamps_ns, strict=True)
    ]
    assert len(res) == 51
    assert not any(r.state is LOST for r in res)
    gt, est = relative(s.T_world_cam), relative(cam_poses(odo, res))
    drift = metrics.kitti_drift(gt, est, lengths_m=(10.0, 20.0, 30.0, 40.0, 50.0))
    # measured: 0.830 % (10 m 0.92, 20 m 0.80, 30 m 0.79, 40 m 0.77, 50 m 0.72), 0.0178 deg/m; ATE 4.96 cm
    assert drift.segments == 15
    assert drift.translation_pct <= 1.0
    assert metrics.ate(gt, est)[0].rmse < 0.075
    rot, dirs = [], []
    for k in range(1, len(res)):
        if res[k].essential is not None:
            r, d = pose_difference_deg(res[k].essential, inv_pose(s.T_world_cam[k - 1]) @ s.T_world_cam[k])
            rot.append(r)
            dirs.append(d)
    assert len(rot) >= 45  # measured 50
    assert np.median(rot) <= 0.03  # measured 0.0206 deg
    assert np.median(dirs) <= 0.5  # measured 0.307 deg


def test_euroc_still_rig():
    if not EUROC.is_dir():
        pytest.skip(f'EuRoC excerpt not found at {EUROC} (../shared/data is not part of the repository)')
    from mvg_ros.core.datasets import load_euroc

    s = load_euroc(EUROC)
    c = s.camera
    cam = Pinhole(c.fx, c.fy, c.cx, c.cy, c.baseline_m, c.delta_cx)
    m1x, m1y, m2x, m2y = c.rectification_maps()
    odo = StereoOdometry()
    res = []
    for lp, rp, st in zip(s.left_paths, s.right_paths, s.stamps_ns, strict=True):
        left = cv2.remap(cv2.imread(str(lp), cv2.IMREAD_GRAYSCALE), m1x, m1y, cv2.INTER_LINEAR)
        right = cv2.remap(cv2.imread(str(rp), cv2.IMREAD_GRAYSCALE), m2x, m2y, cv2.INTER_LINEAR)
        res.append(odo.process(left, right, st, cam))
    assert all(r.state is OK for r in res)
    ie, ig = metrics.associate(s.stamps_ns, s.gt_stamps_ns, 1_000_000)
    assert len(ie) == len(res) == 95
    gt = relative(s.T_world_cam[ig])
    est = relative(cam_poses(odo, res)[ie])
    # the rig stands almost still (GT moves <= 2.3 mm); measured: <= 1.8 mm apart at every frame
    diff = np.linalg.norm(est[:, :3, 3] - gt[:, :3, 3], axis=1)
    assert diff.max() <= 0.01
