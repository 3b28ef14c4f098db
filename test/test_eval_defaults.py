"""`mvg-ros eval` and `export` on an odometry run: default topics, the camera convention, short paths."""

import json

import numpy as np
import pytest
from test_eval import _rz, stamps, write_odom
from test_metrics import apply_sim3, curve, noisy, rigid

from mvg_ros.bag.evaluation import T_BASE_OPTICAL
from mvg_ros.bag.io import BagWriter
from mvg_ros.cli import main

#: the odom frame of an estimate (REP-105 axes) is some rigid transform from the ground truth's
ODOM_FROM_GT = rigid(_rz(0.4), [1.0, -2.0, 0.5])


def odometry_run(path, gt, *, twin=True):
    """A bag like an odometry run: /stereo/odom (and _optimized) of base_link, and the ground truth.

    The ground truth is the left camera optical frame; the estimates are those poses with the REP-105
    body frame as child (T_gt @ T_base_optical^-1) in a rotated odom frame, with some noise.
    """
    body = apply_sim3(ODOM_FROM_GT, gt) @ np.linalg.inv(T_BASE_OPTICAL)
    with BagWriter(path) as w:
        write_odom(w, '/ground_truth/odom', gt, stamps(len(gt)))
        write_odom(w, '/stereo/odom', noisy(body, 0.02, 0.002, seed=1), stamps(len(gt)), child='base_link')
        if twin:
            write_odom(w, '/stereo/odom_optimized', noisy(body, 0.01, 0.001, seed=2), stamps(len(gt)),
                       child='base_link')  # fmt: skip
    return path


def test_eval_of_an_odometry_run_reports_odom_and_odom_optimized(tmp_path, capsys):
    bag = odometry_run(tmp_path / 'run', curve(80))
    capsys.readouterr()
    assert main(['eval', str(bag), '--json']) == 0
    report = json.loads(capsys.readouterr().out)
    odom, optimized = report['trajectory'], report['trajectory_optimized']
    assert odom['topic'] == '/stereo/odom' and optimized['topic'] == '/stereo/odom_optimized'
    assert odom['ate_rmse_m'] == pytest.approx(0.02 * np.sqrt(3), rel=0.25)  # the noise; frames aligned
    assert optimized['ate_rmse_m'] == pytest.approx(0.01 * np.sqrt(3), rel=0.25)
    assert main(['eval', str(bag)]) == 0
    text = capsys.readouterr().out
    assert 'trajectory /stereo/odom vs' in text and 'trajectory /stereo/odom_optimized vs' in text
    # --topic still picks one, and two odometry candidates still need it
    assert main(['eval', str(bag), '--topic', '/stereo/odom_optimized', '--json']) == 0
    assert 'trajectory_optimized' not in json.loads(capsys.readouterr().out)
    two = tmp_path / 'two'
    with BagWriter(two) as w:
        for topic in ('/ground_truth/odom', '/a/odom', '/b/odom'):
            write_odom(w, topic, curve(20), stamps(20))
    assert main(['eval', str(two)]) == 1
    assert 'several (/a/odom, /b/odom): give --topic' in capsys.readouterr().err


def _kitti(path):
    return np.loadtxt(path).reshape(-1, 3, 4)


def test_export_writes_camera_poses_by_default(tmp_path, capsys):
    gt = curve(80)
    bag = odometry_run(tmp_path / 'run', gt, twin=False)
    assert main(['export', str(bag), '--topic', '/ground_truth/odom', '--format', 'kitti',
                 '--out', str(tmp_path / 'gt.txt')]) == 0  # fmt: skip
    assert main(['export', str(bag), '--format', 'kitti', '--out', str(tmp_path / 'odom.txt')]) == 0
    line = capsys.readouterr().out.splitlines()[-1]
    assert 'export /stereo/odom (odom -> base_link turned into the camera optical frame)' in line
    truth, camera = _kitti(tmp_path / 'gt.txt'), _kitti(tmp_path / 'odom.txt')
    # KITTI's convention: the camera in the first camera's frame; no alignment needed
    err = np.linalg.norm(camera[:, :, 3] - truth[:, :, 3], axis=1)
    assert np.sqrt(np.mean(err**2)) < 0.1, np.sqrt(np.mean(err**2))  # the 2 cm noise, propagated
    assert main(['export', str(bag), '--format', 'kitti', '--frame', 'recorded',
                 '--out', str(tmp_path / 'recorded.txt')]) == 0  # fmt: skip
    recorded = _kitti(tmp_path / 'recorded.txt')
    err = np.linalg.norm(recorded[:, :, 3] - truth[:, :, 3], axis=1)
    assert np.sqrt(np.mean(err**2)) > 1.0  # base_link axes: x forward is the camera's z


def test_drift_on_a_centimetre_path_comes_with_a_note(tmp_path, capsys):
    gt = curve(40)
    gt[:, :3, 3] *= 0.017 / np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum()  # 1.7 cm long
    bag = tmp_path / 'short'
    with BagWriter(bag) as w:
        write_odom(w, '/ground_truth/odom', gt, stamps(len(gt)))
        write_odom(w, '/vo/odom', noisy(gt, 0.0005, 0.0001), stamps(len(gt)))
    capsys.readouterr()
    assert main(['eval', str(bag), '--json']) == 0
    t = json.loads(capsys.readouterr().out)['trajectory']
    assert t['gt_path_m'] == pytest.approx(0.017, rel=1e-6)
    assert 'the ground-truth path is 1.7 cm long: drift % over segments this short' in t['note']
    long_run = odometry_run(tmp_path / 'long', curve(80), twin=False)
    assert main(['eval', str(long_run), '--json']) == 0
    assert 'cm long' not in json.loads(capsys.readouterr().out)['trajectory'].get('note', '')
