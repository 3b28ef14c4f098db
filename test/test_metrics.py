"""core.metrics: known offsets / scales / noise give the expected numbers, and agree with evo."""

import copy
import math
import subprocess
import sys

import numpy as np
import pytest

from mvg_ros.core import metrics as M
from mvg_ros.errors import DatasetError


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def curve(n=200):
    """A 3-D loop-ish trajectory (~120 m) with changing heading, T_world_body (n,4,4)."""
    T = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        t = i / 10.0
        T[i, :3, 3] = [
            20 * math.sin(0.15 * t),
            12 * (1 - math.cos(0.15 * t)) + 0.3 * t,
            0.5 * math.sin(0.4 * t),
        ]
        T[i, :3, :3] = _rz(0.15 * t) @ _rx(0.05 * math.sin(t))
    return T


def rigid(R, t, s=1.0):
    S = np.eye(4)
    S[:3, :3] = s * R
    S[:3, 3] = t
    return S


def apply_sim3(S, T):
    """Sim(3) S (with scale in its 3x3) applied to poses: rotation by the unit part, positions scaled."""
    s = np.cbrt(np.linalg.det(S[:3, :3]))
    R = S[:3, :3] / s
    out = T.copy()
    out[:, :3, :3] = R @ T[:, :3, :3]
    out[:, :3, 3] = (s * (R @ T[:, :3, 3].T)).T + S[:3, 3]
    return out


def evo_traj(T, stamps_s=None):
    from evo.core.trajectory import PoseTrajectory3D

    stamps_s = np.arange(len(T)) * 0.1 if stamps_s is None else stamps_s
    return PoseTrajectory3D(poses_se3=[p.copy() for p in T], timestamps=np.asarray(stamps_s, float))


def noisy(T, sigma_m, sigma_rad, seed=3):
    rng = np.random.default_rng(seed)
    out = T.copy()
    out[:, :3, 3] += rng.normal(0, sigma_m, (len(T), 3))
    for i in range(len(T)):
        out[i, :3, :3] = out[i, :3, :3] @ _rz(rng.normal(0, sigma_rad)) @ _rx(rng.normal(0, sigma_rad))
    return out


def test_ate_known_offset_and_scale():
    gt = curve()
    S = rigid(_rz(0.7) @ _rx(0.2), [5.0, -3.0, 1.0])
    est = apply_sim3(S, gt)
    stats, s = M.ate(gt, est)
    assert stats.rmse < 1e-9 and s == 1.0
    unaligned, _ = M.ate(gt, est, align_poses=False)
    assert unaligned.rmse > 1.0
    scaled = apply_sim3(rigid(_rz(-0.4), [1, 2, 3], s=1.5), gt)
    se3, _ = M.ate(gt, scaled)
    sim3, s = M.ate(gt, scaled, with_scale=True)
    assert se3.rmse > 1.0
    assert sim3.rmse < 1e-9
    assert s == pytest.approx(1 / 1.5, rel=1e-9)


def test_ate_noise_matches_sigma():
    gt = curve(400)
    sigma = 0.05
    est = noisy(apply_sim3(rigid(_rz(1.0), [3, 3, 0]), gt), sigma, 0.0)
    stats, _ = M.ate(gt, est)
    # 3-D isotropic noise: RMSE of the norm = sigma * sqrt(3); alignment absorbs a little (6 dof of 1200).
    assert stats.rmse == pytest.approx(sigma * math.sqrt(3), rel=0.08)


@pytest.mark.parametrize('with_scale', [False, True])
def test_ate_agrees_with_evo(with_scale):
    from evo.core import metrics as em

    gt = curve()
    est = noisy(apply_sim3(rigid(_rz(0.3), [1, -2, 0.5], s=1.2 if with_scale else 1.0), gt), 0.2, 0.01)
    ours, s = M.ate(gt, est, with_scale=with_scale)
    ref, cur = evo_traj(gt), evo_traj(est)
    r, t, evo_s = cur.align(ref, correct_scale=with_scale)
    ape = em.APE(em.PoseRelation.translation_part)
    ape.process_data((ref, cur))
    assert ours.rmse == pytest.approx(ape.get_statistic(em.StatisticsType.rmse), rel=1e-9)
    assert ours.max == pytest.approx(ape.get_statistic(em.StatisticsType.max), rel=1e-9)
    assert s == pytest.approx(evo_s, rel=1e-9)


@pytest.mark.parametrize('delta_m', [2.0, 10.0])
def test_rpe_agrees_with_evo(delta_m):
    from evo.core import metrics as em

    gt = curve()
    est = noisy(gt, 0.05, 0.005)
    t_ours, r_ours = M.rpe(gt, est, delta_m)
    for relation, ours in (
        (em.PoseRelation.translation_part, t_ours),
        (em.PoseRelation.rotation_angle_deg, r_ours),
    ):
        rpe = em.RPE(
            relation, delta=delta_m, delta_unit=em.Unit.meters, all_pairs=False, pairs_from_reference=True
        )
        rpe.process_data((evo_traj(gt), evo_traj(est)))
        assert ours.count == len(rpe.error)
        assert ours.rmse == pytest.approx(rpe.get_statistic(em.StatisticsType.rmse), rel=1e-7)
        assert ours.mean == pytest.approx(rpe.get_statistic(em.StatisticsType.mean), rel=1e-7)


def straight(n=101, step_m=1.0):
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 3] = np.arange(n) * step_m
    return T


def test_drift_known_scale_and_yaw_rate():
    gt = straight()
    est = gt.copy()
    est[:, :3, 3] *= 1.01  # 1 % too long
    d = M.kitti_drift(gt, est, lengths_m=(10.0, 20.0))
    # first frames 0, 10, ..., 90; KITTI takes the first frame *beyond* first + L (L + 1 m away) and
    # divides by the nominal L: 9 segments of 10 m with 1.1 %, 8 of 20 m with 1.05 %
    assert d.segments == 9 + 8
    assert d.translation_pct == pytest.approx((9 * 1.1 + 8 * 1.05) / 17, rel=1e-9)
    assert d.per_length[10.0][0] == pytest.approx(1.1, rel=1e-9)
    assert d.rotation_deg_per_m == pytest.approx(0.0, abs=1e-9)
    b = math.radians(0.01)  # 0.01 deg yaw error per frame, positions exact
    est = gt.copy()
    for i in range(len(gt)):
        est[i, :3, :3] = _rz(b * i)
    d = M.kitti_drift(gt, est, lengths_m=(10.0,))
    # KITTI picks the first frame *beyond* first + L: L + 1 frames of 1 m
    assert d.rotation_deg_per_m == pytest.approx(0.01 * 11 / 10, rel=1e-6)


def test_drift_invariant_to_global_frame_and_matches_devkit_formula():
    gt = curve()
    est = noisy(gt, 0.02, 0.002)
    moved = apply_sim3(rigid(_rz(2.0), [10, 0, 0]), est)
    a = M.kitti_drift(gt, est)
    b = M.kitti_drift(gt, moved)
    assert a.translation_pct == pytest.approx(b.translation_pct, rel=1e-9)
    assert a.lengths_m == M.default_segment_lengths(M.path_length_m(gt))


def test_default_segment_lengths():
    assert M.default_segment_lengths(59.86) == (5, 10, 15, 20, 25, 30, 35, 40)
    assert M.default_segment_lengths(2000.0) == M.KITTI_LENGTHS_M
    assert M.default_segment_lengths(0.0171)[:2] == (0.001, 0.002)
    assert M.default_segment_lengths(0.0) == ()
    assert M.default_segment_lengths(25.0) == (2, 4, 6, 8, 10, 12, 14, 16)


def test_associate_integer_ns_with_tolerance():
    a = np.array([0, 100_000_000, 200_000_000, 300_000_000], dtype=np.int64)
    b = a + np.array([3_000_000, -9_000_000, 11_000_000, 0])
    ia, ib = M.associate(a, b, 10_000_000)
    assert ia.tolist() == [0, 1, 3] and ib.tolist() == [0, 1, 3]
    # one-to-one: two a stamps near one b stamp -> only the closer one is paired
    ia, ib = M.associate([0, 4, 100], [3], 5)
    assert ia.tolist() == [1] and ib.tolist() == [0]
    ia, ib = M.associate([], [1, 2], 5)
    assert ia.size == 0


def test_quaternion_roundtrip():
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = -q if q[3] < 0 else q
        assert np.allclose(M.quat_from_R(M.T_from_quat([0, 0, 0], q)[:3, :3]), q, atol=1e-12)


def test_tum_and_kitti_files_roundtrip(tmp_path):
    gt = curve(30)
    stamps = np.arange(30, dtype=np.int64) * 50_000_000 + 1_403_715_273_262_142_976
    M.write_tum(tmp_path / 'a.tum', stamps, gt)
    st, T = M.read_trajectory(tmp_path / 'a.tum')
    assert np.array_equal(st, stamps)
    assert np.allclose(T, gt, atol=1e-8)
    M.write_kitti(tmp_path / 'a.kitti', gt)
    st, T = M.read_trajectory(tmp_path / 'a.kitti')
    assert st is None and np.allclose(T, gt, atol=1e-8)
    # evo reads our TUM file to the same poses
    from evo.tools import file_interface

    traj = file_interface.read_tum_trajectory_file(str(tmp_path / 'a.tum'))
    assert np.allclose(np.stack(traj.poses_se3), gt, atol=1e-8)


def test_bad_inputs(tmp_path):
    gt = curve(10)
    with pytest.raises(M.MetricsError, match=r'N >= 3'):
        M.umeyama(gt[:2, :3, 3], gt[:2, :3, 3])
    with pytest.raises(M.MetricsError, match=r'equal N'):
        M.ate(gt, gt[:5])
    with pytest.raises(M.MetricsError, match=r'delta 0.0 m must be > 0'):
        M.rpe(gt, gt, 0.0)
    still = np.tile(np.eye(4), (5, 1, 1))
    with pytest.raises(M.MetricsError, match=r'do not move'):
        M.ate(still, still, with_scale=True)
    bad = tmp_path / 'bad.txt'
    bad.write_text('1 2 3\n')
    with pytest.raises(DatasetError, match=r'bad.txt:1: 3 columns; TUM has 8, KITTI 12'):
        M.read_trajectory(bad)
    with pytest.raises(DatasetError, match=r'missing'):
        M.read_trajectory(tmp_path / 'none.txt')
    with pytest.raises(Exception, match=r'no direction'):
        M.T_from_quat([0, 0, 0], [0, 0, 0, 0])


def test_core_stays_pure():
    code = (
        'import sys, mvg_ros.core.metrics, mvg_ros.core.datasets; '
        "bad = [m for m in sys.modules if m.split('.')[0] in ('rclpy', 'rosbags', 'evo', 'matplotlib')]; "
        'assert not bad, bad'
    )
    subprocess.run([sys.executable, '-c', code], check=True)


def test_evo_copy_is_not_modified():
    # our functions never modify their inputs (evo's align works in place, ours returns copies)
    gt = curve(20)
    est = noisy(gt, 0.1, 0.01)
    before = copy.deepcopy(est)
    M.ate(gt, est, with_scale=True)
    M.rpe(gt, est, 1.0)
    M.kitti_drift(gt, est)
    assert np.array_equal(est, before)


def test_relative_pose_errors_and_reference_steps():
    from mvg_ros.core.metrics import reference_steps, relative_pose_errors

    ref = np.tile(np.eye(4), (3, 1, 1))
    ref[:, :3, 3] = [[0.0, 0, 1], [0, 0, 0], [0, 0, 0.0005]]  # moving, static (0.5 mm), static
    est = ref.copy()
    est[0, :3, :3] = _rz(1e-7)  # 1e-7 rad: still resolved (no arccos)
    est[0, :3, 3] = [0.0, 1e-7 * 2, 2.0]  # direction off by 1e-7 rad, twice as long
    e = relative_pose_errors(est, ref)
    assert e.rot_err_deg[0] == pytest.approx(math.degrees(1e-7), rel=1e-6)
    assert e.dir_err_deg[0] == pytest.approx(math.degrees(1e-7), rel=1e-6)
    assert e.scale_ratio[0] == pytest.approx(2.0, rel=1e-12)
    assert e.static == 2 and np.isnan(e.dir_err_deg[1:]).all() and np.isnan(e.scale_ratio[1:]).all()
    zero = est[:1].copy()
    zero[0, :3, 3] = 0.0  # no translation estimated: no direction, counted as 90 deg
    assert relative_pose_errors(zero, ref[:1]).dir_err_deg[0] == 90.0
    # reference steps: GT stamps unsorted on purpose; k = the matched sample, k-1 the one before in time
    gt_stamps = np.array([30, 10, 20], dtype=np.int64)
    G = np.tile(np.eye(4), (3, 1, 1))
    G[:, 0, 3] = [3.0, 1.0, 2.5]  # x at t = 30, 10, 20
    ie, steps = reference_steps(np.array([11, 19, 31, 50]), gt_stamps, G, tolerance_ns=2)
    assert ie.tolist() == [1, 2] and steps[:, 0, 3].tolist() == [1.5, 0.5]  # 11 -> first sample: left out
