"""bench accuracy's covariance consistency: median |position error|^2 / trace(position covariance)."""

import numpy as np
import pytest

from mvg_ros.bench.accuracy import covariance_ratio


def poses(xyz, yaw=0.0):
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.tile(np.eye(4), (len(xyz), 1, 1))
    T[:, :3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:, :3, 3] = xyz
    return T


def test_ratio_is_one_when_the_sigma_is_the_error_and_ignores_the_frames():
    n = 50
    truth = np.stack([np.linspace(0, 10, n), np.zeros(n), np.zeros(n)], axis=1)
    err = np.zeros((n, 3))
    err[:, 1] = 0.01 * np.arange(n)  # 1 cm more each pose
    trace = (0.01 * np.arange(n)) ** 2  # the published sigma is the error
    # both trajectories start elsewhere and turned: taken from their first pose, that does not matter
    T_gt = np.linalg.inv(poses([[0, 0, 0]], 0.3)[0]) @ poses(truth)
    T_est = poses([[5.0, -2.0, 1.0]], 1.1)[0] @ poses(truth + err)
    assert covariance_ratio(T_gt, T_est, trace) == pytest.approx(1.0, rel=1e-9)
    assert covariance_ratio(T_gt, T_est, trace / 4) == pytest.approx(4.0, rel=1e-9)  # half the sigma
    # the first pose (no error, no covariance) and poses without a covariance are left out
    trace[10:20] = 0.0
    assert covariance_ratio(T_gt, T_est, trace) == pytest.approx(1.0, rel=1e-9)
