"""mvg_ros.core.backend.LandmarkStereoBackend: explicit landmarks with the correlated stereo covariance.

Sequences from ``make_track_sequence`` (known points through an ideal rig along a known drive). The
frontend-like noise has u_left and u_right correlated (``disparity_sigma_px``): what the real
tracker gives (measured on synthetic streets: corr 0.95-0.99, the disparity 3-4 x better).
Each bound says what was measured when it was set.
"""

import dataclasses

import numpy as np
import pytest

from mvg_ros.bench.backend import make_track_sequence
from mvg_ros.core.backend import BackendParams, LandmarkStereoBackend, SmartStereoBackend, make_backend
from mvg_ros.core.metrics import ate
from mvg_ros.core.tracks import OBSERVATION_DTYPE

FRONTEND = {'frontend_rotation_sigma_rad': 0.001, 'frontend_translation_sigma_m': 0.01}
TRACKED = {'pixel_sigma_px': 0.15, 'disparity_sigma_px': 0.05}


def run(seq, cls=LandmarkStereoBackend, **params):
    backend = cls(seq.rig, BackendParams(**params))
    results = [backend.add_keyframe(kf) for kf in seq.keyframes]
    return backend, results, np.array([r.T_odom_base for r in results])


def test_make_backend_follows_the_factors_parameter():
    seq = make_track_sequence(2, 10, seed=0)
    assert type(make_backend(seq.rig)) is LandmarkStereoBackend
    assert type(make_backend(seq.rig, BackendParams(factors='smart'))) is SmartStereoBackend


def test_exact_pixels_pull_a_noisy_frontend_to_the_truth():
    """Exact observations, a frontend chain off by 1 cm and 0.06 deg per keyframe (between factors at that
    covariance): the landmarks pull it to within 2.5 mm (measured; what is left is linearised into the
    marginals of the poses that left the window while the chain was still wrong)."""
    seq = make_track_sequence(40, 100, seed=1, **FRONTEND)
    backend, results, _ = run(seq, relinearize_threshold=0.0)
    T = np.array([p.T_odom_base for p in backend.trajectory()])
    assert backend.failures == 0 and not any(r.failed for r in results)
    frontend = np.abs(seq.T_frontend[:, :3, 3] - seq.T_gt[:, :3, 3]).max()
    error = np.abs(T[:, :3, 3] - seq.T_gt[:, :3, 3]).max()
    assert frontend > 0.05 and error < 0.005 and error < 0.1 * frontend
    assert results[-1].landmarks > 100 and results[-1].window_size == 25
    assert all(np.isfinite(r.covariance).all() for r in results)


@pytest.mark.parametrize('seed', [0, 1])
def test_tracked_noise_beats_the_frontend(seed):
    """Tracked-feature noise, 3 % outlier tracks: the online estimates (each keyframe's pose when it
    arrived, what odom_optimized is built from) and the final ones against the frontend's chain."""
    seq = make_track_sequence(60, 150, seed=seed, outlier_fraction=0.03, **TRACKED, **FRONTEND)
    frontend = ate(seq.T_gt, seq.T_frontend)[0].rmse
    backend, _, T_online = run(seq)
    T_final = np.array([p.T_odom_base for p in backend.trajectory()])
    online, final = ate(seq.T_gt, T_online)[0].rmse / frontend, ate(seq.T_gt, T_final)[0].rmse / frontend
    print(f'seed {seed}: ATE / frontend: online {online:.3f}, final {final:.3f}')
    assert online <= 0.6 and final <= 0.4  # measured 0.39-0.45 and 0.27-0.29


def test_scale_change_limit_leaves_out_grown_observations():
    """A landmark whose disparity grew 2.5 x is not observed any more: its later rows add no factor."""
    seq = make_track_sequence(6, 40, seed=2, depth_range_m=(20.0, 40.0), **FRONTEND)  # natural change <= 1.4
    kfs = list(seq.keyframes)
    lid = int(kfs[0].observations['landmark_id'][0])
    for k in range(1, len(kfs)):
        obs = kfs[k].observations.copy()
        hit = obs['landmark_id'] == lid
        if hit.any():
            d = obs['u_left_px'][hit] - obs['u_right_px'][hit]
            obs['u_right_px'][hit] = obs['u_left_px'][hit] - 2.5 * d
            kfs[k] = dataclasses.replace(kfs[k], observations=obs)
    grown = dataclasses.replace(seq, keyframes=tuple(kfs))
    _, res, _ = run(grown, max_track_scale_change=2.0)
    _, res_plain, _ = run(seq, max_track_scale_change=2.0)
    seen = sum(lid in set(kf.observations['landmark_id']) for kf in kfs[1:])
    assert seen >= 2
    # every later row left out, and so the first one too: a landmark needs two observations to enter
    assert res_plain[-1].factors - res[-1].factors == seen + 1


def test_resets_start_segments_and_runs_are_deterministic():
    seq = make_track_sequence(30, 60, seed=3, resets=(12,), **TRACKED, **FRONTEND)
    backend, first, T = run(seq)
    assert [r.keyframe_id for r in first if r.new_segment] == [0, 12]
    assert first[12].window_size == 1 and np.isfinite(T).all()
    step = np.linalg.norm(T[12, :3, 3] - T[11, :3, 3])
    assert abs(step - np.linalg.norm(seq.T_gt[12, :3, 3] - seq.T_gt[11, :3, 3])) < 0.05  # continuous
    backend.reset()
    again = [backend.add_keyframe(kf) for kf in seq.keyframes]
    assert [r.T_odom_base.tobytes() for r in again] == [r.T_odom_base.tobytes() for r in first]


def test_invalid_rows_are_counted_and_ignored():
    seq = make_track_sequence(8, 40, seed=4, **FRONTEND)
    kf = seq.keyframes[3]
    bad = np.zeros(3, OBSERVATION_DTYPE)
    # a duplicate, a NaN u_left, an infinite u_right
    bad['landmark_id'] = [kf.observations['landmark_id'][0], 99_000, 99_001]
    bad['u_left_px'] = [100.0, np.nan, 200.0]
    bad['u_right_px'] = [90.0, 80.0, np.inf]
    bad['v_px'] = 100.0
    kfs = list(seq.keyframes)
    kfs[3] = dataclasses.replace(kf, observations=np.concatenate([kf.observations, bad]))
    _, res, T = run(dataclasses.replace(seq, keyframes=tuple(kfs)))
    _, _, T_clean = run(seq)
    assert res[3].invalid_observations == 3
    np.testing.assert_array_equal(T, T_clean)
