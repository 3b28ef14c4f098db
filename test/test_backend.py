"""mvg_ros.core.backend: the GTSAM smart-stereo fixed-lag smoother, against synthetic ground truth.

Every sequence comes from ``make_track_sequence`` (known points seen through an ideal stereo rig
along a known trajectory, SFMdata-style), with fixed seeds, so every figure is reproducible.
"""

import dataclasses
import re

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from mvg_ros.bench.backend import add_arguments, make_rig, make_track_sequence
from mvg_ros.bench.backend import run as bench_run
from mvg_ros.core.backend import (
    BackendError,
    BackendParams,
    BackendResult,
    SmartStereoBackend,
    key_in_message,
)
from mvg_ros.core.metrics import ate
from mvg_ros.core.params import specs_of
from mvg_ros.core.tracks import OBSERVATION_DTYPE, Keyframe, StereoRig
from mvg_ros.errors import CalibrationError, ParameterError

NOISY_FRONTEND = {'frontend_rotation_sigma_rad': 0.002, 'frontend_translation_sigma_m': 0.02}


def run(seq, **params):
    backend = SmartStereoBackend(seq.rig, BackendParams(**params))
    results = [backend.add_keyframe(kf) for kf in seq.keyframes]
    T = np.array([p.T_odom_base for p in backend.trajectory()])
    return backend, results, T


def pos_err(T_a, T_b):
    return np.linalg.norm(T_a[:, :3, 3] - T_b[:, :3, 3], axis=1)


def rot_err(T_a, T_b):
    return np.array([np.linalg.norm(gtsam.Rot3(a[:3, :3].T @ b[:3, :3]).xyz())
                     for a, b in zip(T_a, T_b, strict=True)])


def step_errors(T_est, T_gt):
    """Per-step (translation m, rotation rad) error of consecutive relative motions."""
    rel_e = np.linalg.inv(T_est[:-1]) @ T_est[1:]
    rel_g = np.linalg.inv(T_gt[:-1]) @ T_gt[1:]
    return pos_err(rel_e, rel_g), rot_err(rel_e, rel_g)


def without(seq, landmark_ids):
    """The sequence with every observation of `landmark_ids` removed."""
    ids = np.array(sorted(landmark_ids), dtype=np.int64)
    keep = [~np.isin(kf.observations['landmark_id'], ids) for kf in seq.keyframes]
    kfs = tuple(dataclasses.replace(kf, observations=kf.observations[k])
                for kf, k in zip(seq.keyframes, keep, strict=True))
    return dataclasses.replace(seq, keyframes=kfs)


@pytest.fixture(scope='module')
def noiseless():
    return make_track_sequence(30, 80, seed=3)


# ------------------------------------------------------------------------------------ data and params


def test_synthetic_observations_are_exact_stereo_projections(noiseless):
    rig = noiseless.rig
    K = gtsam.Cal3_S2Stereo(rig.fx, rig.fy, rig.skew, rig.cx, rig.cy, rig.baseline_m)
    checked = 0
    for kf in noiseless.keyframes[::7]:
        cam = gtsam.StereoCamera(gtsam.Pose3(noiseless.T_gt[kf.keyframe_id] @ rig.T_base_cam), K)
        for row in kf.observations[:20]:
            z = cam.project(noiseless.points_odom[int(row['landmark_id'])])
            expected = [row['u_left_px'], row['u_right_px'], row['v_px']]
            np.testing.assert_allclose([z.uL(), z.uR(), z.v()], expected, atol=1e-9)
            checked += 1
    assert checked >= 60
    assert all(len(kf.observations) == 80 for kf in noiseless.keyframes)


def test_params_defaults_ranges_and_units():
    p = BackendParams()
    assert p.window_keyframes == 25 and p.smoother == 'incremental'
    units = re.compile(r'\((?:[^()]*\b(?:pixels|rad|metres|keyframes|count|dimensionless|sigmas|'
                       r'tangent units|on/off)\b[^()]*)\)|BatchFixedLagSmoother|HESSIAN|ZERO_ON_DEGENERACY|'
                       r"'frontend'|'marginalize'|'landmarks'")
    for name, (field, ps) in specs_of(BackendParams).items():
        assert units.search(ps.description), f'{name}: no unit in {ps.description!r}'
        if isinstance(field.default, (int, float)) and not isinstance(field.default, bool):
            assert ps.low is not None and ps.high is not None, name
            assert ps.low <= field.default <= ps.high, name


@pytest.mark.parametrize(('overrides', 'match'), [
    ({'window_keyframes': 1}, r'window_keyframes = 1 is outside \[2, 200\]'),
    ({'window_keyframes': 2.5}, r'window_keyframes = 2.5 must be an integer'),
    ({'smoother': 'ekf'}, r"smoother = 'ekf': accepted 'incremental', 'batch'"),
    ({'linearization_mode': 'IMPLICIT_SCHUR'}, r"'IMPLICIT_SCHUR'.*implements HESSIAN and JACOBIAN_SVD"),
    ({'linearization_mode': 'JACOBIAN_Q'}, r"linearization_mode = 'JACOBIAN_Q'"),
    ({'degeneracy_mode': 'ZERO'}, r"degeneracy_mode = 'ZERO': accepted"),
    ({'pixel_sigma_px': 0.0}, r'pixel_sigma_px = 0.0 is outside'),
    ({'pixel_sigma_px': float('nan')}, r'pixel_sigma_px = nan must be finite'),
    ({'pixel_sigma_px': 'one'}, r"pixel_sigma_px = 'one' must be a number"),
    ({'min_track_observations': 30}, r'min_track_observations = 30 exceeds window_keyframes = 25'),
    ({'between_noise': 'imu'}, r"between_noise = 'imu'"),
    ({'leaving_observations': 'keep'}, r"leaving_observations = 'keep'"),
    ({'compute_covariance': 'yes'}, r"compute_covariance = 'yes' must be true or false"),
    ({'max_retries': -1}, r'max_retries = -1 is outside'),
])
def test_params_refused(overrides, match):
    with pytest.raises(ParameterError, match=match):
        BackendParams(**overrides)


def test_rig_refused():
    rig = make_rig()
    with pytest.raises(CalibrationError, match='baseline_m = 0.0'):
        SmartStereoBackend(dataclasses.replace(rig, baseline_m=0.0))
    bad = rig.T_base_cam.copy()
    bad[0, 0] = 2.0
    with pytest.raises(CalibrationError, match='T_base_cam'):
        SmartStereoBackend(dataclasses.replace(rig, T_base_cam=bad))


def test_keyframe_contract(noiseless):
    backend = SmartStereoBackend(noiseless.rig)
    backend.add_keyframe(noiseless.keyframes[0])
    with pytest.raises(BackendError, match='keyframe_id 0 after 0: ids must increase'):
        backend.add_keyframe(noiseless.keyframes[0])
    kf = dataclasses.replace(noiseless.keyframes[1], T_odom_base=np.eye(3))
    with pytest.raises(BackendError, match=r'T_odom_base: expected a finite 4x4 pose'):
        backend.add_keyframe(kf)


def test_bad_motion_covariance_falls_back_to_fixed_sigmas(noiseless):
    kfs = list(noiseless.keyframes)
    kfs[5] = dataclasses.replace(kfs[5], motion_covariance=np.zeros((6, 6)))
    kfs[6] = dataclasses.replace(kfs[6], motion_covariance=np.full((6, 6), np.nan))
    backend, _, T = run(dataclasses.replace(noiseless, keyframes=tuple(kfs)))
    assert backend.covariance_fallbacks == 2 and backend.failures == 0
    assert pos_err(T, noiseless.T_gt).max() < 1e-6


def test_invalid_observation_rows_are_counted_and_ignored(noiseless):
    _, ref, T_ref = run(noiseless)
    kfs = []
    for kf in noiseless.keyframes:
        bad = kf.observations[:3].copy()
        bad['u_left_px'][0] = np.nan       # no left measurement
        bad['v_px'][1] = np.inf            # no row
        bad['u_right_px'][2] = -np.inf     # (NaN u_right would be a missing right measurement)
        dup = kf.observations[3:4].copy()  # a second row for one landmark
        dup['u_left_px'] += 50.0
        obs = np.concatenate([kf.observations[3:], bad, dup])
        kfs.append(dataclasses.replace(kf, observations=obs))
    # rows 0-2 of every keyframe are refused, so compare against the same sequence without them
    clean = dataclasses.replace(noiseless, keyframes=tuple(
        dataclasses.replace(kf, observations=kf.observations[3:]) for kf in noiseless.keyframes))
    _, res_clean, T_clean = run(clean)
    _, res, T = run(dataclasses.replace(noiseless, keyframes=tuple(kfs)))
    assert [r.invalid_observations for r in res] == [4] * len(res)
    np.testing.assert_array_equal(T, T_clean)
    assert pos_err(T, noiseless.T_gt).max() < 1e-6


# ------------------------------------------------------------------------------------ accuracy


@pytest.mark.parametrize(('smoother', 'linearization'), [
    ('incremental', 'HESSIAN'), ('incremental', 'JACOBIAN_SVD'),
    ('batch', 'HESSIAN'), ('batch', 'JACOBIAN_SVD'),
])
def test_noiseless_tracks_recover_ground_truth(noiseless, smoother, linearization):
    backend, results, T = run(noiseless, smoother=smoother, linearization_mode=linearization)
    assert pos_err(T, noiseless.T_gt).max() < 1e-6
    assert rot_err(T, noiseless.T_gt).max() < 1e-6
    assert backend.failures == 0 and not any(r.failed for r in results)
    assert results[-1].landmarks > 50 and results[-1].factors > results[-1].landmarks
    assert [r.window_size for r in results] == [min(k + 1, 25) for k in range(len(results))]
    for r in results[1:]:
        assert np.all(np.isfinite(r.covariance))
        np.testing.assert_allclose(r.covariance, r.covariance.T, rtol=1e-6, atol=1e-15)
        assert np.linalg.eigvalsh(r.covariance).min() > 0


@pytest.mark.parametrize('smoother', ['incremental', 'batch'])
def test_perturbed_initial_guesses_converge(smoother):
    # exact pixels; the frontend's chain is off by 0.1 m and 0.01 rad per keyframe (metres off at the end)
    seq = make_track_sequence(40, 100, seed=5, frontend_rotation_sigma_rad=0.01,
                              frontend_translation_sigma_m=0.1)
    assert pos_err(seq.T_frontend, seq.T_gt).max() > 1.0
    # between factors that barely count: the pixels must pull every pose back to the truth
    _, _, T = run(seq, smoother=smoother, between_noise='fixed', between_rotation_sigma_rad=1.0,
                  between_translation_sigma_m=10.0, relinearize_threshold=0.0)
    assert pos_err(T, seq.T_gt).max() < 1e-4
    assert rot_err(T, seq.T_gt).max() < 1e-5
    # with the frontend's own (honest) covariance the pixels still win by far
    _, _, T = run(seq, smoother=smoother)
    assert pos_err(T, seq.T_gt).max() < 0.01 * pos_err(seq.T_frontend, seq.T_gt).max()


def test_outlier_tracks_are_rejected():
    seq = make_track_sequence(40, 120, seed=6, pixel_sigma_px=0.5, outlier_fraction=0.05, **NOISY_FRONTEND)
    assert len(seq.outlier_landmarks) > 40
    _, _, T = run(seq)
    _, _, T_clean = run(without(seq, seq.outlier_landmarks))
    # the outlier tracks change nothing: the smart factors reject every one of them
    assert pos_err(T, T_clean).max() < 1e-6
    _, _, T_off = run(seq, dynamic_outlier_threshold_px=0.0)  # rejection off: they do harm
    assert ate(seq.T_gt, T_off)[0].rmse > 3 * ate(seq.T_gt, T)[0].rmse


@pytest.mark.parametrize('min_obs', [2, 3])
def test_landmark_seen_in_one_keyframe_adds_nothing(min_obs):
    seq = make_track_sequence(25, 60, seed=7, pixel_sigma_px=0.5, **NOISY_FRONTEND)
    rng = np.random.default_rng(0)
    kfs = []
    for kf in seq.keyframes:
        extra = np.zeros(10, dtype=OBSERVATION_DTYPE)
        extra['landmark_id'] = 10_000_000 + 10 * kf.keyframe_id + np.arange(10)
        extra['keyframe_id'] = kf.keyframe_id
        extra['u_left_px'] = rng.uniform(100, 600, 10)
        extra['u_right_px'] = extra['u_left_px'] - rng.uniform(1, 60, 10)
        extra['v_px'] = rng.uniform(0, 480, 10)
        extra['stamp_ns'] = kf.stamp_ns
        kfs.append(dataclasses.replace(kf, observations=np.concatenate([kf.observations, extra])))
    _, res, T = run(seq, min_track_observations=min_obs)
    with_single = dataclasses.replace(seq, keyframes=tuple(kfs))
    _, res_extra, T_extra = run(with_single, min_track_observations=min_obs)
    np.testing.assert_array_equal(T_extra, T)
    assert [(r.landmarks, r.factors) for r in res_extra] == [(r.landmarks, r.factors) for r in res]


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_acceptance_backend_beats_frontend(seed):
    """0.5 px noise, 5 % outlier tracks, a frontend chaining noisy motions: ATE <= 0.7 x the frontend's."""
    seq = make_track_sequence(80, 150, seed=seed, pixel_sigma_px=0.5, outlier_fraction=0.05,
                              frontend_rotation_sigma_rad=0.001, frontend_translation_sigma_m=0.01)
    frontend = ate(seq.T_gt, seq.T_frontend)[0].rmse
    backend, results, T = run(seq)
    assert backend.failures == 0
    assert len(T) == len(seq.T_gt)
    ratio = ate(seq.T_gt, T)[0].rmse / frontend
    print(f'seed {seed}: frontend ATE {frontend:.4f} m, backend {ratio * frontend:.4f} m, ratio {ratio:.3f}')
    assert ratio <= 0.7
    if seed == 0:
        # honest pixel noise does better still; Kimera's dropping of leaving observations does not
        _, _, T_honest = run(seq, pixel_sigma_px=0.5)
        assert ate(seq.T_gt, T_honest)[0].rmse <= 0.5 * frontend
        _, _, T_drop = run(seq, leaving_observations='drop')
        assert ate(seq.T_gt, T_drop)[0].rmse > 2 * ratio * frontend


# ------------------------------------------------------------------------------------ degenerate input


DEGENERATE = {
    'no_motion': {'motion': 'static'},
    'pure_rotation': {'motion': 'rotation'},
    'landmarks_at_infinity': {'depth_range_m': (1e5, 1e7)},
    'zero_landmarks': {'landmarks_per_keyframe': 0},
    'resets': {'resets': (12, 24)},
}


@pytest.mark.parametrize('case', sorted(DEGENERATE))
def test_degenerate_input_finishes_and_stays_continuous(case):
    kw = {'n_keyframes': 36, 'landmarks_per_keyframe': 80, 'seed': 8, 'pixel_sigma_px': 0.5, **NOISY_FRONTEND}
    kw.update(DEGENERATE[case])
    seq = make_track_sequence(**kw)
    backend, results, T = run(seq)
    assert np.all(np.isfinite(T)) and len(T) == len(seq.T_gt)
    assert backend.failures == 0
    # continuous: no step of the estimate is off the true step by more than 5 sigma of the frontend
    t_step, r_step = step_errors(T, seq.T_gt)
    assert t_step.max() < 0.1 and r_step.max() < 0.01, (t_step.max(), r_step.max())
    # and the whole estimate is not worse than the frontend's
    assert pos_err(T, seq.T_gt).max() <= 1.05 * pos_err(seq.T_frontend, seq.T_gt).max() + 1e-3
    segments = [r.keyframe_id for r in results if r.new_segment]
    assert segments == [0, *DEGENERATE[case].get('resets', ())]
    if case == 'zero_landmarks':  # prior + between factors only: exactly the frontend's chain
        np.testing.assert_allclose(T, seq.T_frontend, atol=1e-9)
        assert all(r.landmarks == 0 for r in results)
    if case in ('no_motion', 'pure_rotation'):  # stereo triangulates without motion: pixels win
        assert pos_err(T, seq.T_gt).max() < 0.2 * pos_err(seq.T_frontend, seq.T_gt).max()
    if case == 'resets':
        for k in DEGENERATE[case]['resets']:
            assert results[k].window_size == 1 and results[k].landmarks == 0


@pytest.mark.parametrize(('mode', 'seq_kw'), [
    ('IGNORE_DEGENERACY', {'outlier_fraction': 0.05}),
    ('HANDLE_INFINITY', {'outlier_fraction': 0.05}),
    ('HANDLE_INFINITY', {'depth_range_m': (1e5, 1e7)}),
])
def test_gtsam_exceptions_are_counted_and_recovered(mode, seq_kw):
    # in these modes GTSAM's stereo smart factor throws on an outlier or far landmark
    seq = make_track_sequence(30, 80, seed=9, pixel_sigma_px=0.5, **NOISY_FRONTEND, **seq_kw)
    backend, results, T = run(seq, degeneracy_mode=mode)
    assert backend.failures > 0
    increments = [results[0].failures] + [r.failures - p.failures
                                          for p, r in zip(results[:-1], results[1:], strict=True)]
    assert results[-1].failures == backend.failures == sum(increments)
    assert [inc > 0 for inc in increments] == [r.failed for r in results]
    assert any(r.failed and r.recovered and r.dropped_landmarks > 0 for r in results)
    assert np.all(np.isfinite(T))
    t_step, r_step = step_errors(T, seq.T_gt)
    assert t_step.max() < 0.1 and r_step.max() < 0.01
    _, _, T_zero = run(seq)  # ZERO_ON_DEGENERACY, the default, never throws on these
    assert ate(seq.T_gt, T)[0].rmse < 2 * ate(seq.T_gt, T_zero)[0].rmse + 0.01


def test_exhausted_retries_start_a_new_segment():
    seq = make_track_sequence(30, 80, seed=9, pixel_sigma_px=0.5, outlier_fraction=0.05, **NOISY_FRONTEND)
    backend, results, T = run(seq, degeneracy_mode='IGNORE_DEGENERACY', max_retries=0)
    failed = [r.keyframe_id for r in results if r.failed]
    assert failed and all(results[k].new_segment and not results[k].recovered for k in failed)
    assert backend.failures == len(failed)
    t_step, r_step = step_errors(T, seq.T_gt)
    assert t_step.max() < 0.1 and r_step.max() < 0.01


def test_indeterminant_message_names_the_key():
    graph = gtsam.NonlinearFactorGraph()  # a between factor and no prior: the gauge is free
    graph.add(gtsam.BetweenFactorPose3(X(3), X(4), gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 0.1)))
    values = gtsam.Values()
    values.insert(X(3), gtsam.Pose3())
    values.insert(X(4), gtsam.Pose3())
    with pytest.raises(RuntimeError, match='Indeterminate linear system') as info:
        gtsam.IncrementalFixedLagSmoother(5.0).update(graph, values, {X(3): 3.0, X(4): 4.0})
    assert key_in_message(str(info.value)) in (X(3), X(4))
    assert key_in_message('near variable x12') == X(12)
    assert key_in_message('Caught an unknown exception!') is None


# ------------------------------------------------------------------------------------ window bookkeeping


@pytest.mark.parametrize(('smoother', 'leaving'), [
    ('incremental', 'marginalize'), ('incremental', 'drop'), ('batch', 'marginalize'),
])
def test_window_slides_without_referencing_marginalised_poses(smoother, leaving):
    seq = make_track_sequence(110, 40, seed=10, pixel_sigma_px=0.5, outlier_fraction=0.05, track_loss=0.03,
                              **NOISY_FRONTEND)
    w = 10
    params = BackendParams(window_keyframes=w, smoother=smoother, leaving_observations=leaving,
                           compute_covariance=False)
    backend = SmartStereoBackend(seq.rig, params)
    smart_types = ('SmartStereoProjectionPoseFactor',)
    for k, kf in enumerate(seq.keyframes):
        res = backend.add_keyframe(kf)
        window = {X(k - i) for i in range(min(k + 1, w))}
        assert set(backend.smoother.timestamps()) == window
        assert [p.keyframe_id for p in backend.window_poses()] == sorted(k - i for i in range(min(k + 1, w)))
        factors = backend.smoother.getFactors()
        smart = 0
        for i in range(factors.size()):
            f = factors.at(i)
            if f is None:
                continue
            assert set(f.keys()) <= window, (k, type(f).__name__, f.keys())
            smart += type(f).__name__ in smart_types
        assert smart == res.landmarks
    assert backend.failures == 0
    T = np.array([p.T_odom_base for p in backend.trajectory()])
    assert len(T) == 110 and ate(seq.T_gt, T)[0].rmse < ate(seq.T_gt, seq.T_frontend)[0].rmse


def test_covariance_is_the_graph_marginal():
    # no landmarks, no marginalisation yet: the smoother's marginal is a batch Marginals of prior + betweens
    seq = make_track_sequence(20, 0, seed=11, **NOISY_FRONTEND)
    backend, results, T = run(seq)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    sig = np.array([1e-4] * 6)
    graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(seq.keyframes[0].T_odom_base),
                                     gtsam.noiseModel.Diagonal.Sigmas(sig)))
    for k, kf in enumerate(seq.keyframes):
        values.insert(X(k), gtsam.Pose3(T[k]))
        if k:
            graph.add(gtsam.BetweenFactorPose3(X(k - 1), X(k), gtsam.Pose3(kf.T_prev_curr),
                                               gtsam.noiseModel.Gaussian.Covariance(kf.motion_covariance)))
    marginals = gtsam.Marginals(graph, values)
    for k in (1, 10, 19):
        np.testing.assert_allclose(results[k].covariance, marginals.marginalCovariance(X(k)), rtol=1e-6,
                                   atol=1e-12)
    trans_var = [np.trace(r.covariance[3:, 3:]) for r in results]
    assert all(b > a for a, b in zip(trans_var, trans_var[1:], strict=False))


def test_deterministic_and_reset(noiseless):
    seq = make_track_sequence(30, 80, seed=12, pixel_sigma_px=0.5, outlier_fraction=0.05, **NOISY_FRONTEND)

    def fingerprint(results):
        return [(r.T_odom_base.tobytes(), r.covariance.tobytes(), r.landmarks, r.factors, r.failures)
                for r in results]

    backend, first, _ = run(seq)
    _, second, _ = run(seq)
    assert fingerprint(first) == fingerprint(second)
    backend.reset()
    assert backend.trajectory() == [] and backend.window_poses() == []
    third = [backend.add_keyframe(kf) for kf in seq.keyframes]
    assert fingerprint(third) == fingerprint(first)
    assert isinstance(third[-1], BackendResult) and third[0].new_segment and not third[1].new_segment


def test_first_keyframe_anchors_at_the_frontend_pose():
    rig = StereoRig(450.0, 450.0, 0.0, 320.0, 240.0, 0.3, make_rig().T_base_cam)
    T0 = np.eye(4)
    T0[:3, 3] = [5.0, -2.0, 0.5]
    kf = Keyframe(7, 123, T0, None, None, np.zeros(0, OBSERVATION_DTYPE))
    res = SmartStereoBackend(rig).add_keyframe(kf)
    np.testing.assert_allclose(res.T_odom_base, T0, atol=1e-12)
    assert res.new_segment and res.keyframe_id == 7 and res.stamp_ns == 123 and res.landmarks == 0
    np.testing.assert_allclose(np.sqrt(np.diag(res.covariance)), 1e-4, rtol=1e-6)


def test_bench_prints_one_line_per_window(capsys):
    import argparse

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert bench_run(parser.parse_args(['--keyframes', '16', '--landmarks', '30', '--windows', '4,6',
                                        '--baseline-every', '3'])) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 2
    for line, w in zip(lines, (4, 6), strict=True):
        assert re.search(rf'ratio_lm=\d+\.\d+ .*window={w} median_ms=\d+\.\d+ p95_ms=\d+\.\d+$', line), line
