"""`mvg-ros eval` / `mvg-ros export` on bags with known trajectory offset, scale, noise, disparity errors."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
from test_metrics import apply_sim3, curve, evo_traj, noisy, rigid

from mvg_ros.bag.io import BagWriter
from mvg_ros.cli import main
from mvg_ros.core import metrics as M
from mvg_ros.core.metrics import read_trajectory

T0_NS = 1_700_000_000_000_000_000
DT_NS = 100_000_000


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def write_odom(writer, topic, T, stamps, log_offset_ns=0, frame='odom', child='stereo_left_optical'):
    from mvg_ros.ros.convert import pose_to_odometry

    for pose, s in zip(T, stamps, strict=True):
        writer.write(topic, pose_to_odometry(pose, int(s), frame, child), int(s) + log_offset_ns)


def stamps(n, jitter_ns=0):
    return T0_NS + np.arange(n, dtype=np.int64) * DT_NS + jitter_ns


@pytest.fixture(scope='module')
def traj():
    gt = curve(120)
    est = noisy(apply_sim3(rigid(_rz(0.8), [4.0, -2.0, 0.3]), gt), 0.05, 0.004)
    return gt, est


def eval_json(capsys, *argv):
    capsys.readouterr()
    assert main(['eval', *[str(a) for a in argv], '--json']) == 0
    return json.loads(capsys.readouterr().out)


def evo_ape(gt, est, with_scale=False):
    from evo.core import metrics as em

    ref, cur = evo_traj(gt), evo_traj(est)
    cur.align(ref, correct_scale=with_scale)
    ape = em.APE(em.PoseRelation.translation_part)
    ape.process_data((ref, cur))
    return ape.get_statistic(em.StatisticsType.rmse)


def test_eval_same_bag_offset_and_noise_agrees_with_evo(tmp_path, capsys, traj):
    gt, est = traj
    bag = tmp_path / 'result'
    with BagWriter(bag) as w:
        write_odom(w, '/ground_truth/odom', gt, stamps(len(gt)))
        write_odom(
            w, '/vo/odom', est, stamps(len(gt), 3_000_000), log_offset_ns=20_000_000
        )  # 3 ms late stamps
    r = eval_json(capsys, bag)
    t = r['trajectory']
    assert t['topic'] == '/vo/odom' and t['poses_matched'] == 120 and t['alignment'] == 'SE(3)'
    assert t['ate_rmse_m'] == pytest.approx(evo_ape(gt, est), rel=1e-6)
    assert t['ate_rmse_m'] == pytest.approx(0.05 * math.sqrt(3), rel=0.15)  # the offset is aligned away
    from evo.core import metrics as em

    rpe = em.RPE(em.PoseRelation.translation_part, delta=t['rpe_delta_m'], delta_unit=em.Unit.meters,
                 pairs_from_reference=True)  # fmt: skip
    rpe.process_data((evo_traj(gt), evo_traj(est)))
    assert t['rpe_trans_rmse_m'] == pytest.approx(rpe.get_statistic(em.StatisticsType.rmse), rel=1e-6)
    assert t['gt_path_m'] == pytest.approx(M.path_length_m(gt))
    step = {True: 2.0, False: 5.0}[t['gt_path_m'] < 50]  # 1-2-5 step <= path / 10
    assert t['drift_lengths_m'] == [step * k for k in range(1, 9)] and t['rpe_delta_m'] == step
    assert r['timing']['topics']['/vo/odom']['latency_mean_ms'] == pytest.approx(20.0)
    assert r['timing']['topics']['/vo/odom']['rate_hz'] == pytest.approx(10.0)
    # 1 ms tolerance: the 3 ms late stamps no longer associate
    capsys.readouterr()
    assert main(['eval', str(bag), '--tolerance-ms', '1']) == 1
    assert 'only 0 estimated poses have a ground-truth stamp within 1 ms' in capsys.readouterr().err


def test_eval_scale_sim3_and_gt_sources(tmp_path, capsys, traj):
    gt, _ = traj
    est = apply_sim3(rigid(_rz(-0.3), [1, 2, 3], s=0.5), gt)  # half scale, e.g. monocular
    gt_bag, res = tmp_path / 'input', tmp_path / 'result'
    with BagWriter(gt_bag) as w:
        write_odom(w, '/ground_truth/odom', gt, stamps(len(gt)))
    with BagWriter(res) as w:
        write_odom(w, '/odom', est, stamps(len(gt)))
    se3 = eval_json(capsys, res, '--gt', gt_bag)['trajectory']
    sim3 = eval_json(capsys, res, '--gt', gt_bag, '--sim3')['trajectory']
    assert se3['ate_rmse_m'] == pytest.approx(evo_ape(gt, est), rel=1e-6) and se3['ate_rmse_m'] > 1.0
    assert sim3['ate_rmse_m'] < 1e-6 and sim3['scale'] == pytest.approx(2.0, rel=1e-6)
    assert sim3['drift_trans_pct'] < 1e-4 and sim3['rpe_trans_rmse_m'] < 1e-6
    assert se3['drift_trans_pct'] == pytest.approx(50.0, rel=0.05)  # every segment half as long
    # the same ground truth as TUM and KITTI text (exported from the bag) gives the same numbers
    tum, kitti = tmp_path / 'gt.tum', tmp_path / 'gt.kitti'
    assert (
        main(['export', str(gt_bag), '--topic', '/ground_truth/odom', '--format', 'tum', '--out', str(tum)])
        == 0
    )
    assert (
        main(
            ['export', str(gt_bag), '--topic', '/ground_truth/odom', '--format', 'kitti', '--out', str(kitti)]
        )
        == 0
    )
    for f in (tum, kitti):
        t = eval_json(capsys, res, '--gt', f)['trajectory']
        assert t['ate_rmse_m'] == pytest.approx(se3['ate_rmse_m'], rel=1e-6)
        assert t['drift_trans_pct'] == pytest.approx(se3['drift_trans_pct'], rel=1e-6)


def test_export_formats(tmp_path, capsys, traj):
    gt, est = traj
    bag = tmp_path / 'b'
    st = stamps(len(est))
    with BagWriter(bag) as w:
        write_odom(w, '/ground_truth/odom', gt, st)
        write_odom(w, '/vo/odom', est, st)
    tum, kitti, times = tmp_path / 'e.tum', tmp_path / 'e.txt', tmp_path / 'times.txt'
    assert main(['export', str(bag), '--format', 'tum', '--out', str(tum)]) == 0  # picks /vo/odom
    assert main(['export', str(bag), '--format', 'kitti', '--out', str(kitti), '--times', str(times)]) == 0
    s, T = read_trajectory(tum)
    assert np.array_equal(s, st) and np.allclose(T, est, atol=1e-8)
    from evo.tools import file_interface

    ev = file_interface.read_kitti_poses_file(str(kitti))
    rel = np.linalg.inv(est[0]) @ est
    assert np.allclose(np.stack(ev.poses_se3), rel, atol=1e-8) and np.allclose(ev.poses_se3[0], np.eye(4))
    assert [float(v) for v in times.read_text().split()][:2] == pytest.approx([st[0] / 1e9, st[1] / 1e9])
    ev_tum = file_interface.read_tum_trajectory_file(str(tum))
    assert np.allclose(ev_tum.timestamps, st / 1e9)


def disparity_case():
    h, w = 20, 30
    gt = np.full((h, w), 10.0, np.float32)
    est = gt.copy().reshape(-1)
    est[:60] += 1.5  # bad-1 only
    est[60:90] = np.nan  # no estimate: bad at every threshold, density 95 %
    est[90:120] += 2.5  # bad-1 and bad-2, not bad-3
    return gt, est.reshape(h, w)


def test_eval_disparity_and_diagnostics(tmp_path, capsys):
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    from mvg_ros.ros.convert import array_to_image, disparity_to_msg

    gt, est = disparity_case()
    bag = tmp_path / 'disp'
    mask = np.full(gt.shape, 255, np.uint8)
    mask.reshape(-1)[60:90] = 0  # the nonocc mask leaves out the missing estimates
    with BagWriter(bag) as w:
        for k in range(3):
            s = T0_NS + k * DT_NS
            w.write('/ground_truth/disparity', disparity_to_msg(gt, s, 'l', 500.0, 0.1, 0.0, 63.0), s)
            w.write('/stereo/disparity', disparity_to_msg(est, s, 'l', 500.0, 0.1, 0.0, 63.0), s + 5_000_000)
            w.write('/ground_truth/mask/nonocc', array_to_image(mask, 'mono8', s, 'l'), s)
            arr = DiagnosticArray()
            values = [KeyValue(key='compute_ms', value=str(10 + k)), KeyValue(key='state', value='ok')]
            arr.status = [DiagnosticStatus(name='disparity', values=values)]
            w.write('/diagnostics', arr, s + 6_000_000)
    d = eval_json(capsys, bag, '--mask', 'gt-valid')['disparity']
    assert d['frames'] == 3 and d['mask'] == 'gt-valid'
    assert d['bad1_pct'] == pytest.approx(20.0) and d['bad2_pct'] == pytest.approx(10.0)
    assert d['bad3_pct'] == pytest.approx(5.0) and d['density_pct'] == pytest.approx(95.0)
    assert d['epe_px'] == pytest.approx((60 * 1.5 + 30 * 2.5) / 570, rel=1e-6)
    r = eval_json(capsys, bag)  # default: the nonocc mask of the bag
    assert r['disparity']['mask'] == 'nonocc' and r['disparity']['density_pct'] == pytest.approx(100.0)
    assert r['disparity']['bad1_pct'] == pytest.approx(90 / 570 * 100)
    diag = r['timing']['diagnostics']['disparity']
    assert diag['compute_ms']['last'] == 12 and diag['compute_ms']['mean'] == pytest.approx(11.0)
    assert 'state' not in diag
    assert r['timing']['topics']['/stereo/disparity']['latency_mean_ms'] == pytest.approx(5.0)
    capsys.readouterr()
    assert main(['eval', str(bag)]) == 0
    text = capsys.readouterr().out
    assert 'disparity /stereo/disparity: frames=3 mask=nonocc bad1_pct=15.7895' in text


def bad(capsys, cmd, *argv):
    capsys.readouterr()
    code = main([cmd, *[str(a) for a in argv]])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(err) == 1, err
    return err[0]


def test_bad_inputs(tmp_path, capsys, traj):
    gt, est = traj
    bag = tmp_path / 'b'
    with BagWriter(bag) as w:
        write_odom(w, '/odom', est, stamps(len(est)))
    assert 'no such bag' in bad(capsys, 'eval', tmp_path / 'nope')
    assert 'topic /vo absent; bag has /odom' in bad(capsys, 'eval', bag, '--topic', '/vo')
    assert 'ground-truth topic /ground_truth/odom absent' in bad(capsys, 'eval', bag, '--topic', '/odom')
    only_gt = tmp_path / 'g'
    with BagWriter(only_gt) as w:
        write_odom(w, '/ground_truth/odom', gt, stamps(len(gt)))
    assert 'nothing to evaluate' in bad(capsys, 'eval', only_gt)
    short = tmp_path / 'short.kitti'
    short.write_text('1 0 0 0 0 1 0 0 0 0 1 0\n' * 5)
    assert 'has 5 poses, estimate 120' in bad(capsys, 'eval', bag, '--gt', short)
    assert '--segments' in bad(capsys, 'eval', bag, '--gt', only_gt, '--segments', '5,-1')
    out = tmp_path / 'x.tum'
    assert 'trajectory topic' in bad(capsys, 'export', only_gt, '--format', 'tum', '--out', out)
    assert 'topic /vo absent' in bad(
        capsys, 'export', bag, '--topic', '/vo', '--format', 'kitti', '--out', out
    )
    assert not out.exists() and not list(tmp_path.glob('.x.tum.*'))
    two = tmp_path / 'two'
    with BagWriter(two) as w:
        write_odom(w, '/a', est, stamps(len(est)))
        write_odom(w, '/b', est, stamps(len(est)))
    assert 'several (/a, /b): give --topic' in bad(capsys, 'eval', two)
    disp = tmp_path / 'd'
    from mvg_ros.ros.convert import disparity_to_msg

    g, e = disparity_case()
    with BagWriter(disp) as w:
        w.write('/stereo/disparity', disparity_to_msg(e, T0_NS, 'l', 500.0, 0.1, 0.0, 63.0), T0_NS)
    msg = bad(capsys, 'eval', disp, '--gt', disp, '--disparity-topic', '/stereo/disparity')
    assert '/ground_truth/disparity absent' in msg
    with BagWriter(tmp_path / 'd2') as w:
        w.write('/stereo/disparity', disparity_to_msg(e, T0_NS, 'l', 500.0, 0.1, 0.0, 63.0), T0_NS)
        w.write('/ground_truth/disparity', disparity_to_msg(g, T0_NS, 'l', 500.0, 0.1, 0.0, 63.0), T0_NS)
    msg = bad(capsys, 'eval', tmp_path / 'd2', '--mask', 'nonocc')
    assert '--mask nonocc needs topic /ground_truth/mask/nonocc' in msg
    from geometry_msgs.msg import PoseStamped

    zero_q = tmp_path / 'zero_q'
    with BagWriter(zero_q) as w:
        pose = PoseStamped()
        pose.pose.orientation.w = 0.0
        w.write('/vo/pose', pose, T0_NS)
    msg = bad(capsys, 'export', zero_q, '--format', 'tum', '--out', out)
    where = f'{zero_q}: /vo/pose message logged at {T0_NS} ns'
    assert f'{where}: field pose.orientation = [0.0, 0.0, 0.0, 0.0] is no rotation' in msg


def test_auto_detected_metric_without_ground_truth_is_skipped(tmp_path, capsys, traj):
    from mvg_ros.ros.convert import disparity_to_msg

    gt, est = traj
    g, e = disparity_case()
    bag = tmp_path / 'b'
    with BagWriter(bag) as w:
        write_odom(w, '/ground_truth/odom', gt, stamps(len(gt)))
        write_odom(w, '/vo/odom', est, stamps(len(gt)))
        w.write('/stereo/disparity', disparity_to_msg(e, T0_NS, 'l', 500.0, 0.1, 0.0, 63.0), T0_NS)
    r = eval_json(capsys, bag)
    assert 'disparity' not in r and r['trajectory']['poses_matched'] == 120
    why = f'topic /ground_truth/disparity absent in {bag}'
    assert r['skipped'] == [f'disparity /stereo/disparity skipped: {why}']
    # asked explicitly: an error instead
    msg = bad(capsys, 'eval', bag, '--disparity-topic', '/stereo/disparity')
    assert '/ground_truth/disparity absent' in msg


def test_path_and_pose_stamped_topics(tmp_path, capsys, traj):
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Path as PathMsg

    from mvg_ros.core.metrics import quat_from_R
    from mvg_ros.ros.convert import make_header

    gt, est = traj
    st = stamps(len(gt))

    def pose_stamped(T, s):
        ps = PoseStamped(header=make_header(int(s), 'odom'))
        ps.pose.position.x, ps.pose.position.y, ps.pose.position.z = (float(v) for v in T[:3, 3])
        q = quat_from_R(T[:3, :3])
        ps.pose.orientation.x, ps.pose.orientation.y, ps.pose.orientation.z, ps.pose.orientation.w = map(
            float, q
        )
        return ps

    bag = tmp_path / 'p'
    with BagWriter(bag) as w:
        write_odom(w, '/ground_truth/odom', gt, st)
        for i in range(len(est)):
            w.write('/vo/pose', pose_stamped(est[i], st[i]), int(st[i]))
        path = PathMsg(
            header=make_header(int(st[-1]), 'odom'),
            poses=[pose_stamped(T, s) for T, s in zip(est, st, strict=True)],
        )
        w.write('/vo/path', path, int(st[-1]))
    ref = evo_ape(gt, est)
    for topic in ('/vo/pose', '/vo/path'):
        t = eval_json(capsys, bag, '--topic', topic)['trajectory']
        assert t['poses_matched'] == 120 and t['ate_rmse_m'] == pytest.approx(ref, rel=1e-6)


KITTI_POSES = (
    Path(__file__).resolve().parents[2] / 'shared' / 'data' / 'kitti_odometry' / 'poses' / 'excerpt_a.txt'
)


@pytest.mark.skipif(not KITTI_POSES.is_file(), reason=f'real KITTI excerpt not present at {KITTI_POSES}')
def test_real_kitti_ground_truth_round_trip(tmp_path, capsys):
    seq = KITTI_POSES.parents[1] / 'sequences' / 'excerpt_a'
    bag = tmp_path / 'kitti'
    assert main(['convert', 'kitti', str(seq), str(bag), '--no-progress']) == 0
    t = eval_json(capsys, bag, '--topic', '/ground_truth/odom', '--gt', KITTI_POSES)['trajectory']
    assert t['poses_matched'] == 51 and t['gt_path_m'] == pytest.approx(59.86, abs=0.01)
    assert t['ate_rmse_m'] < 1e-9 and t['drift_trans_pct'] < 1e-4 and t['rpe_rot_rmse_deg'] < 1e-4
    assert t['drift_lengths_m'] == [5, 10, 15, 20, 25, 30, 35, 40] and t['drift_segments'] == 29
    out = tmp_path / 'k.txt'
    assert (
        main(['export', str(bag), '--topic', '/ground_truth/odom', '--format', 'kitti', '--out', str(out)])
        == 0
    )
    _, mine = read_trajectory(out)
    _, theirs = read_trajectory(KITTI_POSES)
    assert np.allclose(mine, theirs, atol=2e-6)  # 7-digit source text


def test_json_text_is_strict_json():
    import json

    from mvg_ros.jsonout import json_text

    text = json_text({'a': [float('nan'), 1.5], 'b': (float('inf'), 2), 'c': {'d': -float('inf')}})
    assert json.loads(text) == {'a': [None, 1.5], 'b': [None, 2], 'c': {'d': None}}
    assert 'NaN' not in text and 'Infinity' not in text


def _yaw_bias_pair(n=121, step_m=0.5, bias_rad_per_m=0.002):
    """Straight ground truth along x and an estimate whose heading drifts by bias rad per metre."""
    gt = np.tile(np.eye(4), (n, 1, 1))
    gt[:, 0, 3] = np.arange(n) * step_m
    est = np.tile(np.eye(4), (n, 1, 1))
    s = np.arange(n) * step_m  # arc length
    b = bias_rad_per_m
    est[:, 0, 3], est[:, 1, 3] = np.sin(b * s) / b, (1 - np.cos(b * s)) / b  # exact arc of curvature b
    for i in range(n):
        est[i, :3, :3] = _rz(b * s[i])
    return gt, est


def test_eval_drift_over_stated_segments_per_length(tmp_path, capsys):
    step, b = 0.5, 0.002
    gt, est = _yaw_bias_pair(step_m=step, bias_rad_per_m=b)
    bag = tmp_path / 'b'
    with BagWriter(bag) as w:
        write_odom(w, '/ground_truth/odom', gt, stamps(len(gt)))
        write_odom(w, '/vo/odom', est, stamps(len(gt)))
    t = eval_json(capsys, bag, '--segments', '10,20,30,40,50')['trajectory']
    assert t['drift_lengths_m'] == [10, 20, 30, 40, 50] and t['gt_path_m'] == pytest.approx(60.0)
    counts = []
    for L in (10, 20, 30, 40, 50):
        a = (L / step + 1) * step  # the devkit's segment ends at the first frame *beyond* L
        chord = math.hypot(a - math.sin(b * a) / b, (1 - math.cos(b * a)) / b)  # |t_gt - t_est|
        assert t[f'drift_trans_pct_{L}m'] == pytest.approx(100 * chord / L, rel=1e-6)
        assert t[f'drift_rot_deg_per_m_{L}m'] == pytest.approx(math.degrees(b * a) / L, rel=1e-6)
        counts.append(t[f'drift_segments_{L}m'])
    assert counts == [10, 8, 6, 4, 2]  # from every 10th frame (5 m), segments that end inside 60 m
    assert t['drift_segments'] == sum(counts)
    mean = sum(t[f'drift_trans_pct_{L}m'] * n for L, n in zip((10, 20, 30, 40, 50), counts, strict=True))
    assert t['drift_trans_pct'] == pytest.approx(mean / sum(counts), rel=1e-9)
    assert t['drift_trans_pct_10m'] < t['drift_trans_pct_50m']  # heading drift: error grows with L^2
    longer = eval_json(capsys, bag, '--segments', '10,70')['trajectory']  # 70 m: longer than the path
    assert longer['drift_segments_70m'] == 0 and longer['drift_trans_pct_70m'] is None
    assert longer['drift_trans_pct'] == pytest.approx(t['drift_trans_pct_10m'], rel=1e-9)
    capsys.readouterr()
    assert main(['eval', str(bag), '--segments', '10,20,30,40,50']) == 0
    text = capsys.readouterr().out
    assert 'drift: drift_lengths_m=10,20,30,40,50 drift_segments=' in text  # the existing keys stay
    line = next(x for x in text.splitlines() if x.startswith('drift per length: '))
    assert f'drift_trans_pct_10m={t["drift_trans_pct_10m"]:.6g}' in line
    assert 'drift_rot_deg_per_m_50m=' in line and 'drift_segments_50m=' in line


def _rot(axis, deg):
    """Rotation matrix about a unit axis by deg degrees (Rodrigues)."""
    import cv2

    return cv2.Rodrigues(np.asarray(axis, float).reshape(3, 1) / np.linalg.norm(axis) * math.radians(deg))[0]


def write_rel_pose(writer, topic, T, stamp_ns, frame='stereo_left_optical'):
    from geometry_msgs.msg import PoseWithCovarianceStamped

    from mvg_ros.core.metrics import quat_from_R
    from mvg_ros.ros.convert import make_header

    msg = PoseWithCovarianceStamped(header=make_header(int(stamp_ns), frame))
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    p.x, p.y, p.z = (float(v) for v in T[:3, 3])
    q.x, q.y, q.z, q.w = (float(v) for v in quat_from_R(T[:3, :3]))
    writer.write(topic, msg, int(stamp_ns))


@pytest.fixture(scope='module')
def essential_case():
    """Ground truth (a curve held still over frames 50-54) and relative poses with known errors.

    Message k (k = 1..119, stamped 2 ms after GT frame k): the GT step inv(G[k-1]) G[k] with its
    rotation turned by rot_k deg, its translation turned by dir_k deg and scaled by 1.02; plus one
    message at frame 0 (no previous GT sample) and one 50 ms off any GT stamp (unmatched).
    """
    gt = curve(120)
    gt[51:55] = gt[50]  # 4 steps without motion (< 1 mm)
    rng = np.random.default_rng(5)
    rot = 0.01 + 0.001 * np.arange(120)
    dirs = 0.2 + 0.005 * np.arange(120)
    rel = {}
    for k in range(1, 120):
        step = np.linalg.inv(gt[k - 1]) @ gt[k]
        T = np.eye(4)
        T[:3, :3] = step[:3, :3] @ _rot(rng.normal(size=3), rot[k])
        t = step[:3, 3]
        if np.linalg.norm(t) > 0:
            axis = np.cross(t, rng.normal(size=3))  # perpendicular to t: turns it by exactly dirs[k]
            t = 1.02 * _rot(axis, dirs[k]) @ t
        T[:3, 3] = t
        rel[k] = T
    moving = [k for k in range(1, 120) if not 51 <= k <= 54]
    return gt, rel, rot[1:120], dirs[moving]


def test_eval_essential_pose_against_ground_truth_steps(tmp_path, capsys, essential_case):
    gt, rel, rot, dirs = essential_case
    st = stamps(len(gt))
    bag = tmp_path / 'b'
    with BagWriter(bag) as w:
        write_odom(w, '/ground_truth/odom', gt, st)
        write_rel_pose(w, '/stereo/essential_pose', np.eye(4), st[0])  # no GT sample before it
        for k, T in rel.items():
            write_rel_pose(w, '/stereo/essential_pose', T, st[k] + 2_000_000)
        write_rel_pose(w, '/stereo/essential_pose', np.eye(4), st[-1] + 50_000_000)  # unmatched
    r = eval_json(capsys, bag)  # auto-detected; nothing else to evaluate in this bag
    assert 'trajectory' not in r and r['skipped'] == []
    e = r['essential']
    assert e['topic'] == '/stereo/essential_pose' and e['frame_id'] == 'stereo_left_optical'
    assert e['essential_messages'] == 121 and e['essential_count'] == 119 and e['essential_static_pairs'] == 4
    assert e['essential_rot_err_deg_median'] == pytest.approx(np.median(rot), rel=1e-6)
    assert e['essential_rot_err_deg_mean'] == pytest.approx(np.mean(rot), rel=1e-6)
    assert e['essential_rot_err_deg_p90'] == pytest.approx(np.percentile(rot, 90), rel=1e-6)
    assert e['essential_dir_err_deg_median'] == pytest.approx(np.median(dirs), rel=1e-6)
    assert e['essential_dir_err_deg_mean'] == pytest.approx(np.mean(dirs), rel=1e-6)
    assert e['essential_dir_err_deg_p90'] == pytest.approx(np.percentile(dirs, 90), rel=1e-6)
    assert e['essential_scale_ratio_median'] == pytest.approx(1.02, rel=1e-6)
    rows = e['per_frame']
    assert len(rows) == 119 and rows[0]['stamp_ns'] == st[1] + 2_000_000
    assert [row['dir_err_deg'] for row in rows[50:54]] == [None] * 4  # the static steps
    assert 'note' not in e  # GT child frame = the relative poses' frame
    capsys.readouterr()
    assert main(['eval', str(bag)]) == 0
    line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith('essential '))
    assert line.startswith('essential /stereo/essential_pose vs /ground_truth/odom: essential_count=119 ')
    assert f'essential_rot_err_deg_median={np.median(rot):.6g}' in line
    assert f'essential_dir_err_deg_median={np.median(dirs):.6g}' in line
    assert 'essential_scale_ratio_median=1.02 ' in line + ' '


def test_eval_essential_sources_and_bad_input(tmp_path, capsys, essential_case, traj):
    gt, rel, rot, dirs = essential_case
    st = stamps(len(gt))
    gt_bag, res = tmp_path / 'input', tmp_path / 'result'
    with BagWriter(gt_bag) as w:
        write_odom(w, '/ground_truth/odom', gt, st)
    with BagWriter(res) as w:
        write_odom(w, '/stereo/odom', traj[1], stamps(len(traj[1])), child='base_link')
        for k, T in rel.items():
            write_rel_pose(w, '/stereo/essential_pose', T, st[k], frame='cam_left')
    r = eval_json(capsys, res, '--gt', gt_bag)  # the run result beside its input bag
    assert r['trajectory']['topic'] == '/stereo/odom'
    assert "estimate child 'base_link'" in r['trajectory']['note']
    e = r['essential']
    assert e['essential_count'] == 119 and e['essential_rot_err_deg_median'] == pytest.approx(np.median(rot))
    assert "relative poses in 'cam_left', ground truth of 'stereo_left_optical'" in e['note']
    tum = tmp_path / 'gt.tum'  # a TUM file has stamps: the same numbers
    M.write_tum(tum, st, gt)
    e2 = eval_json(capsys, res, '--gt', tum, '--essential-topic', '/stereo/essential_pose')['essential']
    assert e2['essential_dir_err_deg_median'] == pytest.approx(e['essential_dir_err_deg_median'], rel=1e-6)
    kitti = tmp_path / 'gt.kitti'  # no stamps: skipped when auto-detected, an error when asked
    M.write_kitti(kitti, gt)
    r = eval_json(capsys, res, '--gt', kitti, '--topic', '/stereo/odom', '--tolerance-ms', '1000')
    assert 'essential' not in r and 'a KITTI pose file has no stamps' in r['skipped'][0]
    assert 'KITTI pose file has no stamps' in bad(
        capsys, 'eval', res, '--gt', kitti, '--essential-topic', '/stereo/essential_pose'
    )
    assert 'topic /nope absent' in bad(capsys, 'eval', res, '--gt', gt_bag, '--essential-topic', '/nope')
    msg = bad(capsys, 'eval', res, '--gt', gt_bag, '--essential-topic', '/stereo/odom')
    assert 'topic /stereo/odom is nav_msgs/msg/Odometry, expected geometry_msgs/msg/PoseWithCov' in msg
    assert 'ground-truth topic /ground_truth/odom absent' in bad(
        capsys, 'eval', res, '--essential-topic', '/stereo/essential_pose'
    )
    far = tmp_path / 'far'
    with BagWriter(far) as w:
        write_rel_pose(w, '/x/essential_pose', np.eye(4), T0_NS - 10**9)
    assert 'no relative pose has a ground-truth stamp (after the first) within 10 ms' in bad(
        capsys, 'eval', far, '--gt', gt_bag
    )


def test_eval_base_link_estimate_against_optical_ground_truth(tmp_path, capsys, traj):
    """/stereo/odom (child base_link) vs /ground_truth/odom (child stereo_left_optical): exact -> 0."""
    from mvg_ros.core.camera import R_BODY_OPTICAL

    gt, _ = traj
    T_base_cam = np.eye(4)
    T_base_cam[:3, :3] = R_BODY_OPTICAL
    base = gt @ np.linalg.inv(T_base_cam)  # T_odom_base of a perfect estimate
    bag = tmp_path / 'b'
    with BagWriter(bag) as w:
        write_odom(w, '/ground_truth/odom', gt, stamps(len(gt)))
        write_odom(w, '/stereo/odom', base, stamps(len(gt)), child='base_link')
    t = eval_json(capsys, bag)['trajectory']
    assert t['ate_rmse_m'] < 1e-9 and t['drift_trans_pct'] < 1e-9 and t['rpe_rot_rmse_deg'] < 1e-9
    assert "estimate child 'base_link' (REP-103 body axes) taken as the camera optical frame" in t['note']
    with BagWriter(tmp_path / 'c') as w:  # another child name: compared as it is, and said so
        write_odom(w, '/ground_truth/odom', gt, stamps(len(gt)))
        write_odom(w, '/stereo/odom', base, stamps(len(gt)), child='cam0')
    t = eval_json(capsys, tmp_path / 'c')['trajectory']
    assert t['drift_trans_pct'] > 50 and 'RPE/drift compare them as if equal' in t['note']
