"""Displacement from the start (no fit): `metrics.displacement_errors` and the `displacement` line of
`mvg-ros eval`, on trajectories with known errors (the EuRoC criterion of the odometry issue)."""

import math

import numpy as np
import pytest
from test_eval import eval_json, stamps, write_odom

from mvg_ros.bag.evaluation import T_BASE_OPTICAL
from mvg_ros.bag.io import BagWriter
from mvg_ros.cli import main
from mvg_ros.core import metrics as M


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def line(n, step_m=0.01):
    """n poses along +x, identity orientation."""
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 3] = np.arange(n) * step_m
    return T


def moved(T, R, t):
    """The trajectory seen from another fixed frame: [R | t] @ T."""
    A = np.eye(4)
    A[:3, :3], A[:3, 3] = R, t
    return A @ T


def test_a_rigidly_moved_estimate_has_no_displacement_error():
    ref = line(20)
    est = moved(ref, _rz(0.7), [3.0, -1.0, 0.5])  # the same motion expressed in another frame
    err = M.displacement_errors(ref, est)
    assert err.shape == (20,) and np.abs(err).max() < 1e-12


def test_known_offsets_and_a_first_pose_heading_error():
    ref = line(11, 0.1)
    est = ref.copy()
    est[4:, 1, 3] += 0.003  # 3 mm sideways from frame 4 on
    err = M.displacement_errors(ref, est)
    np.testing.assert_allclose(err, [0.0] * 4 + [0.003] * 7, atol=1e-12)
    # same positions, but the first pose's heading off by 1 deg: nothing is fitted, so the error
    # grows with the distance, 2 |d| sin(a / 2) (ATE, which fits a rotation, sees nothing)
    a = math.radians(1.0)
    est = ref.copy()
    est[0, :3, :3] = _rz(a)
    d = np.arange(11) * 0.1
    np.testing.assert_allclose(M.displacement_errors(ref, est), 2 * d * math.sin(a / 2), atol=1e-12)
    assert M.ate(ref, est)[0].max < 1e-12
    with pytest.raises(M.MetricsError, match='equal N'):
        M.displacement_errors(ref, est[:5])


def test_eval_prints_the_displacement_line_and_json(tmp_path, capsys):
    # a base_link estimate (REP-103 body axes, its own odom at the start) of a camera that moves
    # 2 mm, off by 4 mm sideways on 5 of 20 frames: max 4 mm, rms 4 mm * sqrt(5 / 20) = 2 mm,
    # whatever the fit (--sim3 changes ATE, not this line)
    gt = moved(line(20, 0.0001), np.eye(3), [5.0, 2.0, 1.0])
    gt[:, :3, :3] = T_BASE_OPTICAL[:3, :3]  # the optical frame of a camera looking along +x
    body = np.linalg.inv(gt[0] @ np.linalg.inv(T_BASE_OPTICAL)) @ gt @ np.linalg.inv(T_BASE_OPTICAL)
    body[10:15, 1, 3] += 0.004  # base_link y = left
    bag = tmp_path / 'result'
    with BagWriter(bag) as w:
        write_odom(w, '/ground_truth/odom', gt, stamps(20))
        write_odom(w, '/stereo/odom', body, stamps(20), child='base_link')
    for extra in ((), ('--sim3',)):
        t = eval_json(capsys, bag, '--no-progress', *extra)['trajectory']
        assert t['displacement_err_max_m'] == pytest.approx(0.004, abs=1e-9)
        assert t['displacement_err_rms_m'] == pytest.approx(0.002, abs=1e-9)
        assert t['displacement_gt_max_m'] == pytest.approx(0.0019, abs=1e-9)
    capsys.readouterr()
    assert main(['eval', str(bag), '--no-progress']) == 0
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith('displacement:')]
    assert lines == [
        'displacement: displacement_err_max_m=0.004 displacement_err_rms_m=0.002 displacement_gt_max_m=0.0019'
    ]
