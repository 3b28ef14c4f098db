"""mvg_ros.core.motion: PnP RANSAC, the two-way stereo refinement, its covariance and the disparity offset.

Synthetic correspondences: points 2-25 m in front of a 640x480 rig (fx 450 px, baseline 0.12 m),
seen in a reference pair and in a current pair moved by a known ``T_ref_cur``; exact, or with
Gaussian pixel noise on every coordinate and gross outliers. Seeds are fixed; each bound says what
was measured when it was set.
"""

import dataclasses
import math

import numpy as np
import pytest

from mvg_ros.core.lie import exp_se3, exp_so3, inv_pose, log_so3, make_pose
from mvg_ros.core.motion import (
    OffsetEstimate,
    Pinhole,
    pnp_ransac,
    project_stereo,
    refine_stereo,
    triangulate_obs,
    with_offset,
)

CAM = Pinhole(450.0, 450.0, 320.0, 240.0, 0.12)
T_TRUE = make_pose(exp_so3([0.01, -0.03, 0.005]), [0.05, -0.02, 0.6])  # 0.6 m forward, 1.8 deg
OFFSET_PX = 0.3  # a disparity offset the calibration does not know (right image 0.3 px to the left)


def correspondences(seed, noise_px=0.0, outliers=0.0, n=300, T=T_TRUE, true_cam=CAM):
    """(obs_ref, obs_cur, outlier mask): ``[u_left, v, u_right]`` of the same points in both pairs."""
    rng = np.random.default_rng(seed)
    z = rng.uniform(2.0, 25.0, n)
    u, v = rng.uniform(20, 620, n), rng.uniform(20, 460, n)
    X = np.stack([(u - CAM.cx) / CAM.fx * z, (v - CAM.cy) / CAM.fy * z, z], axis=1)
    Xc = (X - T[:3, 3]) @ T[:3, :3]
    keep = Xc[:, 2] > 0.5
    obs_ref, obs_cur = project_stereo(X[keep], true_cam), project_stereo(Xc[keep], true_cam)
    if noise_px:
        obs_ref += rng.normal(0.0, noise_px, obs_ref.shape)
        obs_cur += rng.normal(0.0, noise_px, obs_cur.shape)
    bad = rng.random(len(obs_ref)) < outliers
    shift = rng.uniform(5, 30, (bad.sum(), 2)) * rng.choice([-1, 1], (bad.sum(), 2))
    obs_cur[bad, :2] += shift
    obs_cur[bad, 2] += shift[:, 0]  # a wrong track: the whole stereo observation moves
    return obs_ref, obs_cur, bad


def pose_error(T, T_ref):
    """(rotation deg, translation m) of inv(T_ref) @ T."""
    E = inv_pose(T_ref) @ T
    return math.degrees(float(np.linalg.norm(log_so3(E[:3, :3])))), float(np.linalg.norm(E[:3, 3]))


def nees(motion, T_ref):
    E = inv_pose(T_ref) @ motion.T_ref_cur
    xi = np.concatenate([log_so3(E[:3, :3]), E[:3, 3]])  # right perturbation, [r, t] (small errors)
    return float(xi @ np.linalg.solve(motion.covariance, xi))


# ------------------------------------------------------------------------------------------ model


def test_project_and_triangulate_round_trip():
    cam = dataclasses.replace(CAM, fy=452.0, delta_cx=1.25)
    X = np.array([[0.3, -0.2, 2.0], [-4.0, 1.0, 30.0], [0.0, 0.0, 0.5]])
    obs = project_stereo(X, cam)
    assert np.allclose(obs[:, 0] - obs[:, 2] - cam.delta_cx, cam.fx * cam.baseline_m / X[:, 2])
    assert np.allclose(triangulate_obs(obs, cam), X, atol=1e-12)
    bad = obs.copy()
    bad[:, 2] = bad[:, 0] - cam.delta_cx  # zero disparity
    bad[1, 2] += 1.0  # negative
    assert np.isnan(triangulate_obs(bad, cam)).all()
    assert np.allclose(cam.K, [[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1]])


def turned_right_projection(X, cam, yaw_rad):
    """u_right of points X seen by a right camera turned by yaw_rad about its y axis (exact)."""
    Xr = (X - [cam.baseline_m, 0.0, 0.0]) @ exp_so3([0.0, yaw_rad, 0.0])
    return cam.fx * Xr[:, 0] / Xr[:, 2] + cam.cx - cam.delta_cx


def test_yaw_model_is_a_turned_right_camera():
    """yaw_px = fx tan(yaw): the right columns of a turned camera to 0.002 px; triangulation undoes it."""
    rng = np.random.default_rng(3)
    z = rng.uniform(2.0, 25.0, 300)
    u, v = rng.uniform(10, 630, 300), rng.uniform(10, 470, 300)
    X = np.stack([(u - CAM.cx) / CAM.fx * z, (v - CAM.cy) / CAM.fy * z, z], axis=1)
    for yaw_deg in (0.1, -0.08):
        cam = dataclasses.replace(CAM, yaw_px=CAM.fx * math.tan(math.radians(yaw_deg)))
        obs = project_stereo(X, cam)
        assert np.abs(obs[:, 2] - turned_right_projection(X, CAM, math.radians(yaw_deg))).max() < 0.002
        # its share grows towards the sides: 1 at the centre, 1 + (320/450)^2 = 1.51 at the edges
        assert cam.yaw_shape(np.array([CAM.cx, 0.0]))[0] == pytest.approx(1.0)
        assert cam.yaw_shape(np.array([0.0]))[0] == pytest.approx(1 + (320 / 450) ** 2)
        assert np.allclose(triangulate_obs(obs, cam), X, rtol=2e-4)  # measured 4e-5
    assert with_offset(CAM, [0.2], 'yaw').yaw_px == 0.2
    assert with_offset(CAM, [0.2], 'constant').delta_cx == 0.2
    both = with_offset(CAM, [0.2, -0.1], 'both')
    assert (both.delta_cx, both.yaw_px) == (0.2, -0.1)


def test_yaw_is_recovered_where_a_constant_offset_is_not():
    """A right camera turned by 0.08 deg (0.63 px at the centre): the yaw model finds it exactly; a
    constant offset fits its average and leaves the sides' depths wrong."""
    yaw_px = CAM.fx * math.tan(math.radians(0.08))
    true_cam = dataclasses.replace(CAM, yaw_px=yaw_px)
    obs_ref, obs_cur, _ = correspondences(0, true_cam=true_cam)
    yaw = refine_stereo(T_TRUE, obs_ref, obs_cur, CAM, estimate_offset=True, offset_model='yaw')
    assert yaw.offset_px[0] == pytest.approx(yaw_px, abs=2e-4)  # measured 7e-5 (the prior, second order)
    assert pose_error(yaw.T_ref_cur, T_TRUE)[1] < 1e-6
    const = refine_stereo(T_TRUE, obs_ref, obs_cur, CAM, estimate_offset=True, offset_model='constant')
    assert yaw_px < const.offset_px[0] < 1.5 * yaw_px  # the average share (measured 1.17 x)
    assert const.rms_px > 100 * yaw.rms_px
    both = refine_stereo(T_TRUE, obs_ref, obs_cur, CAM, estimate_offset=True, offset_model='both')
    assert np.allclose(both.offset_px, [0.0, yaw_px], atol=2e-5) and both.offset_information.shape == (2, 2)


# ------------------------------------------------------------------------------------------ exact data


def test_exact_data_recovers_the_motion():
    obs_ref, obs_cur, _ = correspondences(0)
    found = pnp_ransac(triangulate_obs(obs_ref, CAM), obs_cur[:, :2], CAM, 2.0, 200)
    assert found is not None
    T_pnp, inl = found
    assert inl.all()
    rot, t = pose_error(T_pnp, T_TRUE)
    assert rot < 1e-6 and t < 1e-6  # measured 0 deg, 9e-8 m
    start = exp_se3([0.01, 0.01, -0.01, 0.05, 0.05, -0.1]) @ T_TRUE  # 1 deg and 12 cm off
    m = refine_stereo(start, obs_ref, obs_cur, CAM)
    rot, t = pose_error(m.T_ref_cur, T_TRUE)
    assert rot < 1e-6 and t < 1e-9  # measured 0 deg, 5e-16 m in 3 iterations
    assert m.inliers.all() and m.rms_px < 1e-6
    assert m.iterations < 10
    assert m.offset_px.size == 0 and m.offset_information.size == 0  # not estimated


def test_refine_with_partial_stereo():
    """Rows without a right match in one frame only give residuals in the other direction."""
    obs_ref, obs_cur, _ = correspondences(1)
    obs_ref[::3, 2] = np.nan
    obs_cur[1::3, 2] = np.nan
    m = refine_stereo(exp_se3([0.01, 0.01, -0.01, 0.05, 0.05, -0.1]) @ T_TRUE, obs_ref, obs_cur, CAM)
    rot, t = pose_error(m.T_ref_cur, T_TRUE)
    assert rot < 1e-6 and t < 1e-9
    assert m.inliers.all()
    # no stereo anywhere: nothing to solve, the start comes back with no inliers
    obs_ref[:, 2] = obs_cur[:, 2] = np.nan
    m = refine_stereo(T_TRUE, obs_ref, obs_cur, CAM)
    assert not m.inliers.any() and np.allclose(m.T_ref_cur, T_TRUE)


def test_pnp_needs_six_points():
    obs_ref, obs_cur, _ = correspondences(2, n=20)
    assert pnp_ransac(triangulate_obs(obs_ref[:5], CAM), obs_cur[:5, :2], CAM, 2.0, 100) is None


# ------------------------------------------------------------------------------------------ noise + outliers


def test_noise_and_outliers():
    """0.3 px noise on every coordinate, 20 % gross outliers (5-30 px), 20 seeds."""
    rows = []
    for seed in range(20):
        obs_ref, obs_cur, bad = correspondences(seed, noise_px=0.3, outliers=0.2)
        found = pnp_ransac(triangulate_obs(obs_ref, CAM), obs_cur[:, :2], CAM, 2.0, 200)
        assert found is not None
        T_pnp, inl = found
        m = refine_stereo(T_pnp, obs_ref, obs_cur, CAM, huber_px=1.0, inlier_px=2.0)
        assert not (inl & bad).any()  # measured: no outlier ever a PnP inlier
        assert not (m.inliers & bad).any()  # nor a refinement inlier
        rows.append((*pose_error(T_pnp, T_TRUE), *pose_error(m.T_ref_cur, T_TRUE), m.inliers[~bad].mean()))
    r = np.array(rows)
    # measured: PnP max 0.11 deg / 3.7 cm; refined median 0.018 deg / 3.1 mm, max 0.031 deg / 5.4 mm
    assert r[:, 2].max() < 0.06 and np.median(r[:, 2]) < 0.03
    assert r[:, 3].max() < 0.01 and np.median(r[:, 3]) < 0.005
    assert np.median(r[:, 3]) < 0.5 * np.median(r[:, 1])  # the refinement improves on PnP
    # far points' depth noise pushes some good features beyond 2 px: measured >= 78 % kept
    assert r[:, 4].min() >= 0.7


# ------------------------------------------------------------------------------------------ covariance


def test_covariance_is_consistent():
    values = []
    for seed in range(100):
        obs_ref, obs_cur, _ = correspondences(1000 + seed, noise_px=0.3, n=200)
        values.append(nees(refine_stereo(T_TRUE, obs_ref, obs_cur, CAM), T_TRUE))
    assert 6 / 1.5 <= np.mean(values) <= 6 * 1.5


def test_covariance_follows_the_pixel_noise():
    """Whatever its absolute level, the covariance scales with the residual variance.

    Only at small noise: at 1 px the depths of far points (2 px disparity) are so noisy that the
    motion itself is biased (measured: 0.6 m forward estimated 2 cm short, NEES 101).
    """
    means = {}
    for noise in (0.1, 0.3):
        values = []
        for seed in range(60):
            obs_ref, obs_cur, _ = correspondences(2000 + seed, noise_px=noise, n=200)
            m = refine_stereo(T_TRUE, obs_ref, obs_cur, CAM)
            assert np.allclose(m.covariance, m.covariance.T)
            assert np.linalg.eigvalsh(m.covariance).min() > 0
            values.append(nees(m, T_TRUE))
        means[noise] = float(np.mean(values))
    # measured: NEES 12.6 at 0.1 px, 11.1 at 0.3 px
    assert 0.7 <= means[0.3] / means[0.1] <= 1.4, means


# ------------------------------------------------------------------------------------------ disparity offset


def test_offset_is_recovered_from_exact_data():
    true_cam = dataclasses.replace(CAM, delta_cx=OFFSET_PX)
    obs_ref, obs_cur, _ = correspondences(0, true_cam=true_cam)
    plain = refine_stereo(T_TRUE, obs_ref, obs_cur, CAM)
    assert pose_error(plain.T_ref_cur, T_TRUE)[1] > 0.01  # the unknown offset costs 2 cm (measured)
    m = refine_stereo(T_TRUE, obs_ref, obs_cur, CAM, estimate_offset=True)
    assert abs(m.offset_px - OFFSET_PX) < 1e-6  # measured 2e-14
    rot, t = pose_error(m.T_ref_cur, T_TRUE)
    assert rot < 1e-6 and t < 1e-9
    assert m.offset_information > 1e3


def test_offset_is_recovered_from_noisy_data():
    true_cam = dataclasses.replace(CAM, delta_cx=OFFSET_PX)
    offsets, t_with, t_without = [], [], []
    for seed in range(10):
        obs_ref, obs_cur, _ = correspondences(seed, noise_px=0.3, true_cam=true_cam)
        m = refine_stereo(T_TRUE, obs_ref, obs_cur, CAM, estimate_offset=True)
        offsets.append(m.offset_px)
        t_with.append(pose_error(m.T_ref_cur, T_TRUE)[1])
        t_without.append(pose_error(refine_stereo(T_TRUE, obs_ref, obs_cur, CAM).T_ref_cur, T_TRUE)[1])
        # one frame's information: measured 460-1120 / px^2 over 200 seeds (sigma 0.037 px)
        assert 300 < m.offset_information < 3000
    offsets = np.array(offsets)
    # measured 0.234-0.299 px, mean 0.268 (depth noise of far points biases it low by ~10 %)
    assert np.abs(offsets - OFFSET_PX).max() < 0.1
    assert abs(offsets.mean() - OFFSET_PX) < 0.06
    # measured: translation error max 6.8 mm with the estimate, 22 mm without
    assert max(t_with) < 0.012 and max(t_with) < 0.5 * min(t_without)


def test_offset_without_translation_stays_at_the_prior():
    """A still camera says nothing about the offset: the estimate stays at its prior (0)."""
    true_cam = dataclasses.replace(CAM, delta_cx=OFFSET_PX)
    for seed in range(10):
        obs_ref, obs_cur, _ = correspondences(seed, noise_px=0.3, T=np.eye(4), true_cam=true_cam)
        m = refine_stereo(
            np.eye(4), obs_ref, obs_cur, CAM, estimate_offset=True, offset_prior_information=4.0
        )
        # the frame adds no information (test below); its own MAP value stays well inside the prior
        assert abs(m.offset_px) < 0.15  # measured max 0.084 px (prior sigma 0.5 px)
        assert pose_error(m.T_ref_cur, np.eye(4))[1] < 0.005  # measured 1.9 mm


def test_offset_information_without_translation_is_zero():
    true_cam = dataclasses.replace(CAM, delta_cx=OFFSET_PX)
    obs_ref, obs_cur, _ = correspondences(0, noise_px=0.3, T=np.eye(4), true_cam=true_cam)
    m = refine_stereo(np.eye(4), obs_ref, obs_cur, CAM, estimate_offset=True, offset_prior_information=4.0)
    assert m.offset_information < 0.4


def test_offset_prior_combines_by_information():
    true_cam = dataclasses.replace(CAM, delta_cx=OFFSET_PX)
    obs_ref, obs_cur, _ = correspondences(0, noise_px=0.3, true_cam=true_cam)
    free = refine_stereo(T_TRUE, obs_ref, obs_cur, CAM, estimate_offset=True)
    lam = free.offset_information
    with_prior = refine_stereo(
        T_TRUE, obs_ref, obs_cur, CAM, estimate_offset=True, offset_prior_information=lam
    )
    # a prior of 0 with information lam, and a measurement with information lam: half way
    assert with_prior.offset_px == pytest.approx(free.offset_px / 2, rel=0.1)


def test_offset_information_matches_the_spread_of_the_estimates():
    """Over noisy frames the offset's squared error, weighted by its information, averages 1.

    Measured over 200 seeds: 1.11 (the spread 0.039 px, the reported sigma 0.037 px); the
    information of the reweighted normal matrix gave 2.14.
    """
    true_cam = dataclasses.replace(CAM, delta_cx=OFFSET_PX)
    offsets, infos = [], []
    for seed in range(60):
        obs_ref, obs_cur, _ = correspondences(seed, noise_px=0.3, true_cam=true_cam)
        m = refine_stereo(T_TRUE, obs_ref, obs_cur, CAM, estimate_offset=True)
        offsets.append(m.offset_px[0])
        infos.append(m.offset_information[0, 0])
    offsets, infos = np.array(offsets), np.array(infos)
    nees = float(np.mean((offsets - offsets.mean()) ** 2 * infos))
    assert 0.6 < nees < 1.6, nees


# ------------------------------------------------------------------------------------------ OffsetEstimate


def test_offset_estimate_fusion():
    e = OffsetEstimate(prior_sigma_px=0.5, min_sigma_px=0.02, limit_px=3.0, max_frame_information=100.0)
    assert e.value_px == 0.0 and e.information == pytest.approx(4.0) and e.sigma_px == pytest.approx(0.5)
    # a frame within the cap: its estimate (made with this prior) is taken as it is
    e.update(0.2, 50.0)
    assert e.value_px == pytest.approx(0.2) and e.information == pytest.approx(54.0)
    # a frame above the cap counts as max_frame_information: the raw measurement m behind the
    # frame's estimate f = F m / (F + lam) is fused with weight w = 100 instead of F = 400
    e2 = OffsetEstimate(0.5, 0.02, 3.0, 100.0)
    e2.update(0.2, 400.0)
    m = 0.2 * (400 + 4) / 400
    assert e2.value_px == pytest.approx(100 * m / (100 + 4))
    assert e2.information == pytest.approx(104.0)
    # nothing learnt: no change
    for offset, info in ((0.5, 0.0), (0.5, -1.0), (math.nan, 10.0), (0.5, math.nan)):
        e2.update(offset, info)
    assert e2.value_px == pytest.approx(100 * m / (100 + 4)) and e2.information == pytest.approx(104.0)


def test_offset_estimate_of_two_parameters():
    """'both': a constant and a yaw share, fused with their 2 x 2 information; value_px is the sum."""
    e = OffsetEstimate(0.5, 0.02, 3.0, 100.0, size=2)
    assert np.allclose(e.information, np.eye(2) * 4.0) and e.sigma_px == pytest.approx(math.sqrt(0.5))
    W = np.array([[60.0, -50.0], [-50.0, 50.0]])  # the two strongly anti-correlated, as on real frames
    e.update([0.1, 0.3], W)  # below the cap (largest eigenvalue 105.2 > 100: scaled by 0.95)
    alpha = 100.0 / np.linalg.eigvalsh(W).max()
    lam = np.eye(2) * 4.0
    expected = np.linalg.solve(lam + alpha * W, alpha * (lam + W) @ [0.1, 0.3])
    assert np.allclose(e.value, expected) and e.value_px == pytest.approx(expected.sum())
    assert np.allclose(e.information, lam + alpha * W)
    assert np.allclose(e.applied, e.value) and e.applied_px == pytest.approx(e.value_px)
    e.update([math.nan, 0.0], W)
    assert np.allclose(e.value, expected)


def test_offset_estimate_is_bounded():
    e = OffsetEstimate(prior_sigma_px=0.5, min_sigma_px=0.02, limit_px=3.0, max_frame_information=100.0)
    e.update(10.0, 50.0)
    assert e.value_px == 3.0  # clamped to the limit
    e.update(-20.0, 50.0)
    assert e.value_px == -3.0
    for _ in range(100):
        e.update(0.0, 100.0)
    assert e.information == pytest.approx(1 / 0.02**2)  # never more certain than min_sigma_px
    assert e.sigma_px == pytest.approx(0.02)
    # and it still follows a change: a frame's estimate (made with this information as its prior)
    # moves it fully, the information stays at the cap
    before = e.value_px
    e.update(0.04, 100.0)
    assert e.value_px - before == pytest.approx(0.04)
    assert e.information == pytest.approx(1 / 0.02**2)
