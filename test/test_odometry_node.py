"""stereo_odometry_node through messages and bags: outputs against synthetic ground truth, the GTSAM
backend (inline, deterministic; in a child process, live), parameters, faults, the real EuRoC excerpt.

Core-level behaviour (features, epipolar geometry, motion, the frontend, the backend) is tested in
the core test files; here every input is a message and every figure is read from what the node
published. Bags are rendered once per module (320x240) and replayed with the lockstep runner
(``run_bag``, backend inline); the live tests drive the node with their own context and executor.
Each bound is stated beside the value measured when it was set (``pytest -s`` prints them).
"""

from __future__ import annotations

import dataclasses
import math
import os
import signal
import time
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pytest
import rclpy
import yaml
from rclpy.parameter import Parameter
from test_eval import eval_json
from test_stereo_nodes import NON_DEFAULT as STEREO_NON_DEFAULT
from test_stereo_nodes import node_statuses

from mvg_ros.bag.eval_cli import T_BASE_OPTICAL
from mvg_ros.bag.io import BagWriter, deserialize, read_messages
from mvg_ros.bag.runner import run_bag
from mvg_ros.bag.synth_bag import write_bag
from mvg_ros.core import metrics as M
from mvg_ros.core.backend import BackendParams
from mvg_ros.core.features import FeatureParams
from mvg_ros.core.lie import inv_pose, log_so3
from mvg_ros.core.odometry import OdometryParams
from mvg_ros.core.synth import Sequence_, SynthConfig
from mvg_ros.errors import ParameterError
from mvg_ros.ros import convert, odometry_node
from mvg_ros.ros.diagnostics import ERROR, status_level
from mvg_ros.ros.odometry_node import OdometryNodeParams, StereoOdometryNode
from mvg_ros.ros.stereo_common import StereoIOParams
from mvg_ros.topics import LEFT_CAMERA_INFO, LEFT_IMAGE_RECT, RIGHT_CAMERA_INFO, RIGHT_IMAGE_RECT

REPO = Path(__file__).resolve().parents[1]
NODE = '/stereo/stereo_odometry_node'
INPUTS = (LEFT_IMAGE_RECT, RIGHT_IMAGE_RECT, LEFT_CAMERA_INFO, RIGHT_CAMERA_INFO)
# content: a 90 deg left turn (frames ~12-50) in the corridor, 1 m/s, 10 Hz, 5.9 m
CONTENT = SynthConfig(scene='corridor', trajectory='turn', frames=60, width=320, height=240, seed=1)
PATH_MAX = 25  # path_max_poses of the content replay: the path is capped after 25 frames
# faults: the straight corridor at constant speed (0.1 m per frame), faults from frame 20 on
FAULT = SynthConfig(scene='corridor', trajectory='straight', frames=50, width=320, height=240, seed=1)


# --------------------------------------------------------------------------------------- helpers
def read_bag(path):
    """topic -> [(log stamp_ns, message)]; without the runner's derived /tf and /tf_static
    (tf2_msgs/TFMessage has no rclpy class here)."""
    out = {}
    for m in read_messages(path):
        if m.msgtype != 'tf2_msgs/msg/TFMessage':
            out.setdefault(m.topic, []).append((m.stamp_ns, deserialize(m.data, m.msgtype)))
    return out


def odom_poses(msgs):
    """(header stamps ns, T_odom_cam (N,4,4)) of nav_msgs/Odometry messages in order: the body pose
    moved to the optical axes at its origin (the node's default extrinsic), comparable with the
    synthetic ground truth of the left optical frame."""
    stamps = np.array([convert.stamp_to_ns(m.header.stamp) for m in msgs], dtype=np.int64)
    T = np.array([convert.odometry_to_pose(m)[1] @ T_BASE_OPTICAL for m in msgs])
    return stamps, T


def values_of(status):
    return {kv.key: kv.value for kv in status.values}


def states_per_frame(out, stamps):
    """The tracking state after each frame, from the node's /diagnostics.

    The node publishes its status on every condition change (each state has its own level or
    message) and at 1 Hz, stamped with its sim clock, which the runner sets to the frame's stamp
    before the frame is processed; the last status stamped at or before a frame is that frame's.
    """
    seq = [
        (convert.stamp_to_ns(arr.header.stamp), values_of(s).get('state'))
        for _, arr in out.get('/diagnostics', [])
        for s in arr.status
        if s.name == NODE
    ]
    states = []
    for st in stamps:
        before = [state for t, state in seq if t <= st]
        states.append(before[-1] if before else None)
    return states


def steps_m(T):
    return np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)


def cov6(flat):
    return np.asarray(flat, dtype=np.float64).reshape(6, 6)


def assert_symmetric_psd(c, what):
    scale = max(float(np.abs(c).max()), 1e-300)
    assert np.allclose(c, c.T, rtol=0, atol=1e-12 * scale), what
    assert np.linalg.eigvalsh(0.5 * (c + c.T)).min() >= -1e-9 * scale, what


class Frame(NamedTuple):
    """One stereo frame to write: images, calibration, header stamp, ground truth."""

    left: np.ndarray
    right: np.ndarray | None  # None: no right image (the pair can never synchronise)
    model: Any
    stamp_ns: int
    T_world_cam: np.ndarray
    log_ns: int | None = None  # bag log time (default: the stamp)


def render(config, indices):
    seq = Sequence_(config)
    return [
        Frame(f.left, f.right, seq.model, f.stamp_ns, f.T_world_cam) for f in (seq.frame(i) for i in indices)
    ]


def write_frames(path, frames):
    """A bag of the frames' stereo inputs (camera_infos, then images), in the order given."""
    with BagWriter(path) as writer:
        for f in frames:
            log = f.stamp_ns if f.log_ns is None else f.log_ns
            left_info, right_info = convert.model_to_camera_infos(f.model, f.stamp_ns)
            writer.write(LEFT_CAMERA_INFO, left_info, log)
            writer.write(RIGHT_CAMERA_INFO, right_info, log)
            writer.write(
                LEFT_IMAGE_RECT,
                convert.array_to_image(f.left, 'mono8', f.stamp_ns, f.model.left.frame_id),
                log,
            )
            if f.right is not None:
                image = convert.array_to_image(f.right, 'mono8', f.stamp_ns, f.model.right.frame_id)
                writer.write(RIGHT_IMAGE_RECT, image, log)
    return path


class Replay(NamedTuple):
    path: Path  # the output bag
    out: dict  # topic -> [(log stamp_ns, message)]
    stamps: np.ndarray  # odom header stamps, in publication order
    T: np.ndarray  # odom poses (optical axes)
    states: list  # tracking state after each odom message
    last: dict  # key/values of the node's last status


def replay(bag, out, **params):
    """Run the odometry node over bag (lockstep, backend inline) and collect what it published."""
    summary = run_bag(bag, out, ['odometry'], progress=False, extra_parameters=params or None)
    assert not summary.lost, summary.format()
    got = read_bag(out)
    stamps, T = odom_poses([m for _, m in got['/stereo/odom']])
    last = values_of(node_statuses(got, NODE)[-1])
    return Replay(Path(out), got, stamps, T, states_per_frame(got, stamps), last)


def errors_from_start(T_est, T_gt):
    """Position error per frame with the estimate's first pose put on the ground truth's (m)."""
    return M.displacement_errors(np.asarray(T_gt), np.asarray(T_est))


def gt_of(run, gt):
    return np.array([gt[int(s)] for s in run.stamps])


def assert_no_jump(run, gt, skip=(), slack_m=0.01):
    """Every odom step is at most the ground truth's step between the same frames + slack_m.

    ``skip``: indices i of steps (i-1 -> i) that are documented jumps (a reset to the origin).
    """
    est, ref = steps_m(run.T), steps_m(gt_of(run, gt))
    for i, (e, r) in enumerate(zip(est, ref, strict=True), start=1):
        if i not in skip:
            assert e <= r + slack_m, f'frame {i}: odom moved {e:.3f} m, ground truth {r:.3f} m'


def eval_topic(capsys, result, gt_bag, topic):
    """`mvg-ros eval RESULT --gt GT --topic T --json` (trajectory, essential, timing)."""
    return eval_json(capsys, result, '--gt', gt_bag, '--topic', topic, '--no-progress')


# ------------------------------------------------------------------------------ content replay
@pytest.fixture(scope='module')
def content(tmp_path_factory):
    """(bag, {stamp_ns: T_world_cam ground truth})."""
    path = tmp_path_factory.mktemp('content') / 'turn'
    seq = write_bag(path, CONTENT, progress=False)
    stamps = (int(s) for s in seq.trajectory.stamps_ns)
    return path, dict(zip(stamps, np.asarray(seq.trajectory.T_world_cam), strict=True))


@pytest.fixture(scope='module')
def content_run(content, tmp_path_factory):
    """The odometry node (backend gtsam, inline) over the content bag."""
    return replay(content[0], tmp_path_factory.mktemp('run') / 'out', path_max_poses=PATH_MAX)


@pytest.fixture(scope='module')
def content_run_none(content, tmp_path_factory):
    """The same with backend: none."""
    return replay(
        content[0], tmp_path_factory.mktemp('none') / 'out', path_max_poses=PATH_MAX, backend='none'
    )


def test_odom_one_per_frame_with_frames_stamp_and_covariances(content_run, content):
    bag, gt = content
    msgs = [m for _, m in content_run.out['/stereo/odom']]
    lefts = [m for _, m in read_bag(bag)[LEFT_IMAGE_RECT]]
    # one per frame, stamp = the left image's
    assert list(content_run.stamps) == [convert.stamp_to_ns(m.header.stamp) for m in lefts] == sorted(gt)
    for i, m in enumerate(msgs):
        assert (m.header.frame_id, m.child_frame_id) == ('odom', 'base_link')
        assert_symmetric_psd(cov6(m.pose.covariance), f'pose covariance {i}')
        assert_symmetric_psd(cov6(m.twist.covariance), f'twist covariance {i}')
    # odom = base_link at the start; open-loop odometry: the position uncertainty grows with distance
    assert np.allclose(convert.odometry_to_pose(msgs[0])[1], np.eye(4), atol=1e-12)
    var = [float(np.trace(cov6(m.pose.covariance)[:3, :3])) for m in msgs]
    assert var[0] == 0.0 and var[-1] > var[5] > 0.0


def test_odom_twist_is_the_ground_truth_body_velocity(content_run, content):
    # base_link twist (vx vy vz m/s, wx wy wz rad/s) against the ground-truth motion between the
    # frames over their interval; bounds 0.07 m/s and 0.7 deg/s (measured 0.050 and 0.55; 0.027 and
    # 0.31 before the keyframe alignment, whose re-measured motion puts the correction of the drift
    # since the keyframe into the keyframe's own step)
    _, gt = content
    msgs = [m for _, m in content_run.out['/stereo/odom']]
    lin_err, ang_err = [], []
    for k in range(1, len(msgs)):
        s0, s1 = int(content_run.stamps[k - 1]), int(content_run.stamps[k])
        dt = (s1 - s0) * 1e-9
        T_body = T_BASE_OPTICAL @ inv_pose(gt[s0]) @ gt[s1] @ inv_pose(T_BASE_OPTICAL)
        tw = msgs[k].twist.twist
        lin = np.array([tw.linear.x, tw.linear.y, tw.linear.z])
        ang = np.array([tw.angular.x, tw.angular.y, tw.angular.z])
        lin_err.append(float(np.linalg.norm(lin - T_body[:3, 3] / dt)))
        ang_err.append(math.degrees(float(np.linalg.norm(ang - log_so3(T_body[:3, :3]) / dt))))
    print(f'twist: max error {max(lin_err):.4f} m/s, {max(ang_err):.3f} deg/s')
    assert max(lin_err) <= 0.07 and max(ang_err) <= 0.7
    t0 = msgs[0].twist.twist  # the first frame: no motion yet
    assert [t0.linear.x, t0.linear.y, t0.linear.z, t0.angular.x, t0.angular.y, t0.angular.z] == [0.0] * 6


def test_odom_and_odom_optimized_within_ate_and_drift_bounds(content_run, content, capsys):
    # mvg-ros eval against /ground_truth/odom (ATE after SE(3) Umeyama; drift over 0.5..4 m
    # segments; displacement from the start, nothing fitted). Bounds (measured odom /
    # odom_optimized): ATE 20 mm (12.3 / 12.0), drift 1.5 % (0.95 / 0.93) and 0.1 deg/m (0.056 /
    # 0.060), displacement max 5 cm (3.3 / 3.3). (Seed 2 gives the same; seed 0 gives 2.6 mm.)
    got = {
        topic: eval_topic(capsys, content_run.path, content[0], topic)['trajectory']
        for topic in ('/stereo/odom', '/stereo/odom_optimized')
    }
    for topic, t in got.items():
        print(
            f'{topic}: ate_rmse_m={t["ate_rmse_m"]:.5f} drift_trans_pct={t["drift_trans_pct"]:.3f} '
            f'drift_rot_deg_per_m={t["drift_rot_deg_per_m"]:.4f} '
            f'displacement_err_max_m={t["displacement_err_max_m"]:.5f}'
        )
        assert t['poses_matched'] == CONTENT.frames and t['child_frame_id'] == 'base_link'
        assert t['ate_rmse_m'] <= 0.020
        assert t['drift_trans_pct'] <= 1.5 and t['drift_rot_deg_per_m'] <= 0.1
        assert t['displacement_err_max_m'] <= 0.05
    # the backend's estimate is its own, not a copy of the frontend's
    _, T_opt = odom_poses([m for _, m in content_run.out['/stereo/odom_optimized']])
    assert np.abs(T_opt[:, :3, 3] - content_run.T[:, :3, 3]).max() > 1e-4


def test_essential_pose_is_the_ground_truth_relative_motion(content_run, content, capsys):
    # T_prev_curr of the left optical frame (frame_id = the left camera's) against the
    # ground-truth step: medians bound 0.03 deg rotation (measured 0.012) and 0.65 deg direction
    # (measured 0.39; the goal 0.5), scale 1 +- 3.5 % (measured 0.983)
    msgs = [m for _, m in content_run.out['/stereo/essential_pose']]
    frames = set(content[1])
    assert len(msgs) >= CONTENT.frames - 4  # none for the first frame, none when rejected
    assert all(m.header.frame_id == 'stereo_left_optical' for m in msgs)
    stamps = [convert.stamp_to_ns(m.header.stamp) for m in msgs]
    assert set(stamps) <= frames and min(stamps) > min(frames) and stamps == sorted(stamps)
    e = eval_topic(capsys, content_run.path, content[0], '/stereo/odom')['essential']
    print(
        f'essential: count={e["essential_count"]} rot_median={e["essential_rot_err_deg_median"]:.4f} '
        f'dir_median={e["essential_dir_err_deg_median"]:.3f} scale={e["essential_scale_ratio_median"]:.4f}'
    )
    assert e['essential_count'] == len(msgs) and e['essential_static_pairs'] == 0
    assert e['essential_rot_err_deg_median'] <= 0.03
    assert e['essential_dir_err_deg_median'] <= 0.65
    assert abs(e['essential_scale_ratio_median'] - 1.0) <= 0.035
    for m in msgs:
        assert_symmetric_psd(cov6(m.pose.covariance), 'essential covariance')


def test_path_grows_to_path_max_poses_then_slides(content_run):
    odom = [m for _, m in content_run.out['/stereo/odom']]
    paths = [m for _, m in content_run.out['/stereo/path']]
    assert len(paths) == len(odom)
    for i, path in enumerate(paths):
        assert path.header.frame_id == 'odom'
        assert path.header.stamp == odom[i].header.stamp
        assert len(path.poses) == min(i + 1, PATH_MAX)
        # the last PATH_MAX odom poses, oldest first
        for ps, od in zip(path.poses, odom[max(0, i + 1 - PATH_MAX) : i + 1], strict=True):
            assert ps.header.stamp == od.header.stamp and ps.pose == od.pose.pose


def test_keyframes_pose_array_adds_each_keyframe(content_run):
    odom = {convert.stamp_to_ns(m.header.stamp): m for _, m in content_run.out['/stereo/odom']}
    arrays = [m for _, m in content_run.out['/stereo/keyframes']]
    # the turn makes keyframes (rotation > 5 deg, parallax > 60 px, 1 s): measured 16 of 60 frames
    assert 8 <= len(arrays) <= 30
    stamps = [convert.stamp_to_ns(a.header.stamp) for a in arrays]
    assert stamps[0] == min(odom) and stamps == sorted(set(stamps))  # the first frame is one
    for i, arr in enumerate(arrays):
        assert arr.header.frame_id == 'odom' and len(arr.poses) == min(i + 1, PATH_MAX)
        assert arr.poses[-1] == odom[stamps[i]].pose.pose  # the frontend pose of that frame
        if i:
            assert list(arr.poses[:-1]) == list(arrays[i - 1].poses)[-(len(arr.poses) - 1) :]
    assert int(content_run.last['keyframes']) == len(arrays)


def test_features_image_is_the_left_image_with_tracks_drawn(content_run, content):
    lefts = {convert.stamp_to_ns(m.header.stamp): m for _, m in read_bag(content[0])[LEFT_IMAGE_RECT]}
    images = [m for _, m in content_run.out['/stereo/features/image']]
    assert len(images) == CONTENT.frames
    coloured_share = []
    for msg in images:
        stamp = convert.stamp_to_ns(msg.header.stamp)
        assert (msg.encoding, msg.width, msg.height) == ('bgr8', CONTENT.width, CONTENT.height)
        assert msg.header == lefts[stamp].header  # the left image's stamp and frame
        bgr = convert.image_to_array(msg)
        grey = np.repeat(convert.image_to_array(lefts[stamp])[..., None], 3, axis=2)
        same = (bgr == grey).all(axis=2)
        coloured = (bgr[..., 0] != bgr[..., 1]) | (bgr[..., 1] != bgr[..., 2])
        coloured_share.append(coloured.mean())
        # an overlay: most pixels are the grey image, a few hundred are drawn in colour
        assert same.mean() >= 0.7 and coloured.sum() >= 200
    print(
        f'features/image: coloured pixels {100 * min(coloured_share):.1f}-{100 * max(coloured_share):.1f} %'
    )


def test_optimized_outputs_with_gtsam_only(content_run, content_run_none):
    odom = [m for _, m in content_run.out['/stereo/odom']]
    opt = [m for _, m in content_run.out['/stereo/odom_optimized']]
    assert [m.header.stamp for m in opt] == [m.header.stamp for m in odom]  # at the frame rate
    for m in opt:
        assert (m.header.frame_id, m.child_frame_id) == ('odom', 'base_link')
        assert_symmetric_psd(cov6(m.pose.covariance), 'odom_optimized covariance')
    paths = [m for _, m in content_run.out['/stereo/path_optimized']]
    kf_stamps = [convert.stamp_to_ns(a.header.stamp) for _, a in content_run.out['/stereo/keyframes']]
    assert len(paths) == len(odom)  # inline: the first keyframe's result is there at frame 0
    last = paths[-1]
    assert last.header.frame_id == 'odom'
    assert [convert.stamp_to_ns(p.header.stamp) for p in last.poses] == kf_stamps  # one per keyframe
    assert int(content_run.last['backend_updates']) == len(kf_stamps)
    assert content_run.last['backend_failures'] == '0'
    # backend none: neither topic, and the frontend's odom is byte-identical (no feedback)
    assert '/stereo/odom_optimized' not in content_run_none.out
    assert '/stereo/path_optimized' not in content_run_none.out
    assert content_run_none.last['backend_updates'] == '0'
    raw = [[m.data for m in read_messages(r.path, ['/stereo/odom'])] for r in (content_run, content_run_none)]
    assert raw[0] == raw[1]


# fmt: off
DOCUMENTED_KEYS = (
    'state', 'features', 'tracked', 'stereo', 'inliers_pnp', 'inliers_essential',
    'essential_pnp_angle_deg', 'essential_inlier_ratio', 'motion_rms_px', 'disparity_offset_px',
    'track_ms', 'stereo_ms', 'motion_ms', 'essential_ms', 'keyframe_ms', 'total_ms',
    'rig_vertical_offset_px', 'rig_rotation_deg', 'rig_negative_disparity_share', 'rig_yaw_from_offset_deg',
    'backend_update_ms', 'backend_landmarks', 'backend_factors', 'backend_window', 'backend_failures',
    'backend_updates', 'keyframes', 'resets', 'losses', 'frames_rejected', 'essential_rejected',
    'frames_repeated', 'pairs_processed', 'last_processing_ms', 'tracking_state', 'rig_state',
)
# fmt: on


def test_diagnostics_carry_state_and_the_documented_keys(content_run):
    statuses = node_statuses(content_run.out, NODE)
    assert statuses and all('state' in values_of(s) for s in statuses)
    assert values_of(statuses[0])['state'] in ('no frame yet', 'OK')
    last = content_run.last
    assert set(DOCUMENTED_KEYS) <= set(last), set(DOCUMENTED_KEYS) - set(last)
    assert status_level(statuses[-1]) == 0, statuses[-1].message
    assert last['state'] == 'OK' and last['tracking_state'] == 'OK' and last['rig_state'] == 'OK'
    assert int(last['pairs_processed']) == CONTENT.frames
    assert [last[k] for k in ('resets', 'losses', 'frames_repeated')] == ['0', '0', '0']
    assert int(last['inliers_pnp']) >= 40 and int(last['features']) >= int(last['tracked']) > 0
    # an ideal synthetic rig: the self-check sees no offset (bounds 0.1 px, 0.05 deg, 0.2 px)
    assert abs(float(last['rig_vertical_offset_px'])) <= 0.1
    assert float(last['rig_rotation_deg']) <= 0.05 and abs(float(last['disparity_offset_px'])) <= 0.2
    for key in ('track_ms', 'stereo_ms', 'motion_ms', 'total_ms', 'backend_update_ms'):
        assert float(last[key]) > 0.0, key  # wall-clock figures: present and positive, not bounded
    assert int(last['backend_landmarks']) > 0 and int(last['backend_window']) >= 2
    # every frame's state is OK on this bag
    assert set(content_run.states) == {'OK'}


def test_two_replays_with_the_backend_are_byte_identical(content_run, content, tmp_path):
    # /diagnostics holds wall-clock milliseconds; every other topic must repeat byte for byte
    out = tmp_path / 'again'
    run_bag(
        content[0],
        out,
        ['odometry'],
        progress=False,
        extra_parameters={'path_max_poses': PATH_MAX},
        exclude=['/diagnostics'],
    )

    def raw(path):
        got = {}
        for m in read_messages(path):
            if m.topic != '/diagnostics':
                got.setdefault(m.topic, []).append((m.stamp_ns, m.data))
        return got

    first, second = raw(content_run.path), raw(out)
    assert set(first) == set(second)
    assert '/stereo/odom_optimized' in first and '/stereo/odom' in first
    for topic in first:
        assert first[topic] == second[topic], topic


# ------------------------------------------------------------------------------------ parameters
# every parameter of the node, each different from its default (and valid together)
# fmt: off
NON_DEFAULT = {
    StereoIOParams: STEREO_NON_DEFAULT[StereoIOParams],
    FeatureParams: dict(
        detector='orb', max_features=400, grid_cols=8, grid_rows=6, min_distance_px=8, gftt_quality=0.01,
        fast_threshold=20, border_px=10, klt_window_px=15, klt_levels=2, klt_iterations=20,
        klt_epsilon_px=0.02, fb_max_px=0.8, stereo_levels=4, stereo_levels_guided=2, stereo_max_dy_px=1.5,
        lr_max_px=0.7, min_disparity_px=1.0, max_disparity_px=200.0, keyframe_alignment=False,
        alignment_iterations=5, alignment_min_zncc=0.7, alignment_max_shift_px=3.0,
    ),
    OdometryParams: dict(
        min_depth_m=0.2, pnp_threshold_px=3.0, pnp_iterations=300, refine_huber_px=1.5, refine_inlier_px=3.0,
        refine_iterations=8, essential_method='ransac', essential_threshold_px=0.75,
        essential_min_parallax_px=2.0, max_essential_pnp_deg=2.0, estimate_disparity_offset=False,
        disparity_offset_model='yaw', disparity_offset_prior_px=0.3, disparity_offset_frame_sigma_px=0.2,
        disparity_offset_min_sigma_px=0.05, disparity_offset_limit_px=2.0,
        disparity_offset_dead_zone_px=0.2, disparity_offset_min_forward=0.5, max_motion_sigma_m=0.01,
        max_motion_sigma_ratio=0.05, min_inliers_ok=50,
        min_inliers_lost=15, recover_frames=3, keyframe_min_tracked_ratio=0.5, keyframe_parallax_px=40.0,
        keyframe_max_distance_m=2.0, keyframe_max_rotation_deg=10.0, keyframe_max_interval_s=2.0,
        pixel_sigma_px=0.7, motion_model_sigma_m=0.3, motion_model_sigma_rad=0.03,
        degraded_covariance_factor=5.0, max_prediction_gap_s=0.5,
    ),
    OdometryNodeParams: dict(
        odom_frame='odom_vo', base_frame='base_footprint', publish_tf=False, camera_x_m=0.1, camera_y_m=-0.06,
        camera_z_m=1.2,
        camera_roll_deg=1.0, camera_pitch_deg=5.0, camera_yaw_deg=-2.0, path_max_poses=500, backend='none',
        backend_async=False, rig_window_frames=20, rig_max_vertical_offset_px=0.8, rig_max_rotation_deg=0.2,
        rig_max_negative_disparity_share=0.1, rig_max_disparity_offset_px=1.5,
    ),
    BackendParams: dict(
        factors='smart', track_sigma_px=0.3, disparity_sigma_px=0.1, observation_huber_k=2.0,
        max_track_scale_change=1.5, window_keyframes=10, smoother='batch', extra_iterations=1,
        relinearize_threshold=0.05,
        leaving_observations='drop', pixel_sigma_px=0.5, min_track_observations=3,
        linearization_mode='JACOBIAN_SVD', degeneracy_mode='HANDLE_INFINITY',
        landmark_distance_threshold_m=50.0, dynamic_outlier_threshold_px=10.0, retriangulation_threshold=0.01,
        rank_tolerance=0.5, between_noise='fixed', between_covariance_scale=2.0,
        between_rotation_sigma_rad=0.01, between_translation_sigma_m=0.1, between_huber_k=2.0,
        prior_rotation_sigma_rad=0.001, prior_translation_sigma_m=0.001, stabilise_rotation_sigma_rad=0.2,
        stabilise_translation_sigma_m=2.0, max_retries=3, compute_covariance=False,
    ),
}
# fmt: on
ATTRIBUTES = {
    StereoIOParams: 'io',
    FeatureParams: 'feature_params',
    OdometryParams: 'odometry_params',
    OdometryNodeParams: 'node_params',
    BackendParams: 'backend_params',
}


def test_param_classes_and_non_default_values_cover_every_field():
    assert set(odometry_node.PARAM_CLASSES) == set(NON_DEFAULT) == set(ATTRIBUTES)
    for cls, values in NON_DEFAULT.items():
        defaults = cls()
        assert set(values) == {f.name for f in dataclasses.fields(cls)}, cls.__name__
        for name, value in values.items():
            assert getattr(defaults, name) != value, f'{cls.__name__}.{name} equals its default'
        cls(**values)  # valid together


def test_params_file_with_every_value_changed_reaches_the_dataclasses(context, tmp_path):
    flat = {k: v for cls in NON_DEFAULT if cls is not BackendParams for k, v in NON_DEFAULT[cls].items()}
    nested = {**flat, 'gtsam': dict(NON_DEFAULT[BackendParams])}  # as in config/: gtsam.<field>
    path = tmp_path / 'params.yaml'
    path.write_text(yaml.safe_dump({f'/**/{odometry_node.NODE_NAME}': {'ros__parameters': nested}}))
    node = StereoOdometryNode(
        context=context, namespace='/stereo', cli_args=['--ros-args', '--params-file', str(path)]
    )
    try:
        for cls, attr in ATTRIBUTES.items():
            assert dataclasses.asdict(getattr(node, attr)) == NON_DEFAULT[cls], cls.__name__
        for name, value in {
            **flat,
            **{f'gtsam.{k}': v for k, v in NON_DEFAULT[BackendParams].items()},
        }.items():
            got = node.get_parameter(name).value
            assert got == value and type(got) is type(value), f'{name}: {got!r} != {value!r}'
        # and on into the frontend: its parameters and the camera extrinsic
        assert node.vo.features == node.feature_params and node.vo.params == node.odometry_params
        np.testing.assert_allclose(node.vo.T_base_cam, node.node_params.T_base_cam(), atol=1e-15)
        np.testing.assert_allclose(node.vo.T_base_cam[:3, 3], [0.1, -0.06, 1.2])
        # backend none: no optimised outputs
        assert {p.topic_name for p in node.publishers}.isdisjoint(
            {'/stereo/odom_optimized', '/stereo/path_optimized'}
        )
    finally:
        node.destroy_node()


def _flatten(d, prefix=''):
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f'{prefix}{k}.'))
        else:
            out[f'{prefix}{k}'] = v
    return out


def test_config_yaml_lists_every_declared_parameter_with_its_default(context):
    text = (REPO / 'config' / f'{odometry_node.NODE_NAME}.yaml').read_text()
    lines = text.splitlines()
    for i, line in enumerate(lines):  # every parameter (and the gtsam: block) has its comment above
        if line.startswith('    ') and not line.lstrip().startswith('#'):
            assert lines[i - 1].lstrip().startswith('# '), line
    params = _flatten(yaml.safe_load(text)[f'/**/{odometry_node.NODE_NAME}']['ros__parameters'])
    node = StereoOdometryNode(context=context)
    try:
        declared = set(node._parameters) - {'use_sim_time', 'start_type_description_service'}  # rclpy's own
        assert set(params) == declared
        assert {n for n in declared if n.startswith('gtsam.')} == {
            f'gtsam.{f.name}' for f in dataclasses.fields(BackendParams)
        }
        for name, value in params.items():
            got = node.get_parameter(name).value
            assert got == value and type(got) is type(value), name
    finally:
        node.destroy_node()


@pytest.fixture
def odometry(context):
    node = StereoOdometryNode(context=context)
    yield node
    node.destroy_node()


def test_runtime_changes_reach_the_frontend_and_backend_ones_are_refused(odometry):
    node = odometry
    assert node.set_parameters([Parameter('max_features', value=300)])[0].successful
    assert node.vo.features.max_features == node.feature_params.max_features == 300
    assert node.set_parameters([Parameter('min_inliers_ok', value=60)])[0].successful
    assert node.vo.params.min_inliers_ok == node.odometry_params.min_inliers_ok == 60
    assert node.set_parameters([Parameter('rig_window_frames', value=7)])[0].successful
    assert node.node_params.rig_window_frames == 7 and node._rig_history.maxlen == 7
    refused = [
        ('min_inliers_lost', 70, 'min_inliers_lost=70 must be <= min_inliers_ok=60'),  # cross-field rule
        ('gtsam.window_keyframes', 10, 'read at start-up only'),
        ('gtsam.pixel_sigma_px', 0.5, 'read at start-up only'),
        ('backend', 'none', 'read-only parameter: backend'),
        ('camera_x_m', 0.5, 'read-only parameter: camera_x_m'),
    ]
    for name, value, reason in refused:
        before = node.get_parameter(name).value
        result = node.set_parameters([Parameter(name, value=value)])[0]
        assert not result.successful and reason in result.reason, (name, result.reason)
        assert node.get_parameter(name).value == before, name
    assert node.vo.params.min_inliers_lost == 12 and node.backend_params == BackendParams()


@pytest.mark.parametrize(
    ('name', 'value', 'text'),
    [
        ('detector', 'sift', "detector='sift'; accepted: gftt, fast, orb"),
        ('backend', 'foo', "backend='foo'; accepted: gtsam, none"),
        ('min_inliers_lost', 50, 'min_inliers_lost=50 must be <= min_inliers_ok=40'),
        ('klt_window_px', 12, 'parameter klt_window_px'),  # off rclpy's step-2 grid (odd sizes)
        ('gtsam.smoother', 'foo', "smoother = 'foo'"),
        ('gtsam.window_keyframes', 1, 'parameter gtsam.window_keyframes'),  # below the range
    ],
)
def test_bad_value_refuses_to_start_naming_the_field(context, name, value, text):
    with pytest.raises(ParameterError, match='stereo_odometry_node') as exc:
        StereoOdometryNode(context=context, parameter_overrides=[Parameter(name, value=value)])
    assert text in str(exc.value)


# ---------------------------------------------------------------------------------------- faults
# The straight corridor (0.1 m per frame, seed 1) with a fault from frame 20 on. Through the node
# with the backend inline (a crash anywhere fails run_bag). Each test asserts the documented
# outcome and that the good frames after it are processed: state OK again, the pose error
# bounded, no odom step larger than the ground truth's step between the same frames + 1 cm.
@pytest.fixture(scope='module')
def base_frames():
    return render(FAULT, range(FAULT.frames))


def fault_run(tmp_path, frames, **params):
    run = replay(write_frames(tmp_path / 'bag', frames), tmp_path / 'out', **params)
    opt = [m.header.stamp for _, m in run.out['/stereo/odom_optimized']]
    assert opt == [m.header.stamp for _, m in run.out['/stereo/odom']]  # the backend kept up, no crash
    return run, {f.stamp_ns: f.T_world_cam for f in frames}


def assert_ok_again(run, from_index):
    assert run.states[from_index:] == ['OK'] * (len(run.states) - from_index), run.states
    assert run.last['state'] == 'OK' and run.last['tracking_state'] == 'OK'


def test_black_and_uniform_frames_are_lost_bridged_by_the_motion_model_and_recovered(base_frames, tmp_path):
    # frames 20-22 black, 23-25 uniform grey: no feature, LOST each (and the first good frame,
    # which has nothing tracked from a blank one: measured LOST 20-26, RECOVERING 27-31, OK from
    # 32); the pose follows the constant-velocity model meanwhile. Error bound 2 cm (measured 9 mm)
    frames = list(base_frames)
    for i in range(20, 26):
        level = 0 if i < 23 else 128
        frames[i] = frames[i]._replace(
            left=np.full_like(frames[i].left, level), right=np.full_like(frames[i].right, level)
        )
    run, gt = fault_run(tmp_path, frames)
    assert len(run.stamps) == FAULT.frames
    assert run.states[:20] == ['OK'] * 20 and run.states[20:27] == ['LOST'] * 7
    assert set(run.states[27:32]) == {'RECOVERING'}
    assert_ok_again(run, 32)
    assert int(run.last['losses']) == 7 and run.last['resets'] == '0'
    lost = [s for s in node_statuses(run.out, NODE) if values_of(s)['state'] == 'LOST']
    assert lost and all(status_level(s) == ERROR and 'tracking lost' in s.message for s in lost)
    # covariance inflated while the motion model carries the pose
    var = [float(np.trace(cov6(m.pose.covariance)[:3, :3])) for _, m in run.out['/stereo/odom']]
    assert min(var[20:27]) > 10 * var[19]
    err = errors_from_start(run.T, gt_of(run, gt))
    print(f'black/uniform: max error {err.max() * 1e3:.1f} mm')
    assert err.max() <= 0.02
    assert_no_jump(run, gt)


def test_textureless_frames_degrade_without_a_jump_and_tracking_recovers(base_frames, tmp_path):
    # frames 20-25 rendered with every surface flat (only edges and far corners): 5 tracked at
    # frame 20 -> LOST, then RECOVERING on ~25 edge features. Measured: their motion is 30-70 %
    # short (PnP with 19-33 inliers is accepted; a frontend limitation), so the error grows by
    # 0.35 m over these frames, at most their ground-truth distance (0.6 m, the bound); OK from
    # frame 32, and from there the motion is right again (error from frame 32 on: bound 1 cm,
    # measured 4.5 mm over 18 frames)
    flat = render(dataclasses.replace(FAULT, textureless=1.0), range(20, 26))
    frames = base_frames[:20] + flat + base_frames[26:]
    run, gt = fault_run(tmp_path, frames)
    assert len(run.stamps) == FAULT.frames
    assert run.states[:20] == ['OK'] * 20 and 'OK' not in run.states[20:27] and run.states[20] == 'LOST'
    assert_ok_again(run, 32)
    assert int(run.last['losses']) >= 1 and run.last['resets'] == '0'
    G = gt_of(run, gt)
    err = errors_from_start(run.T, G)
    fault_m = float(np.linalg.norm(G[26, :3, 3] - G[20, :3, 3]))
    tail = errors_from_start(run.T[32:], G[32:])
    print(
        f'textureless: error {err[19] * 1e3:.1f} mm before, {err[27] * 1e3:.1f} mm after '
        f'(ground truth moved {fault_m:.2f} m), then {tail.max() * 1e3:.1f} mm over {len(tail)} frames'
    )
    assert err[27] - err[19] <= fault_m
    assert tail.max() <= 0.01
    assert_no_jump(run, gt)


def test_ten_dropped_frames_are_bridged(base_frames, tmp_path):
    # frames 20-29 missing: a 1.1 s gap, longer than max_prediction_gap_s (1 s), so no motion is
    # predicted; the keyframe's features are still found (KLT pyramid, wider re-track): no loss,
    # the 1.1 m step within 2 cm of the truth (measured 5 mm), error bound 1.5 cm (measured 7.5 mm)
    frames = base_frames[:20] + base_frames[30:]
    run, gt = fault_run(tmp_path, frames)
    assert list(run.stamps) == [f.stamp_ns for f in frames]
    assert_ok_again(run, 0)
    assert run.last['losses'] == '0'
    gap = float(np.linalg.norm(run.T[20, :3, 3] - run.T[19, :3, 3]))
    gap_gt = float(np.linalg.norm(frames[20].T_world_cam[:3, 3] - frames[19].T_world_cam[:3, 3]))
    err = errors_from_start(run.T, gt_of(run, gt))
    print(f'dropped: step over the gap {gap:.4f} m (truth {gap_gt:.4f}), max error {err.max() * 1e3:.1f} mm')
    assert abs(gap - gap_gt) <= 0.02 and err.max() <= 0.015
    assert_no_jump(run, gt)


def test_repeated_frame_is_skipped_and_counted(base_frames, tmp_path):
    # frame 20 sent twice (same stamp, logged 50 ms later): the second copy is skipped
    # (frames_repeated), not taken for a stamp going backwards (which would reset to the origin)
    frames = [
        *base_frames[:21],
        base_frames[20]._replace(log_ns=base_frames[20].stamp_ns + 50_000_000),
        *base_frames[21:],
    ]
    run, gt = fault_run(tmp_path, frames)
    assert list(run.stamps) == [f.stamp_ns for f in base_frames]  # one odom per distinct frame
    assert run.last['frames_repeated'] == '1' and run.last['resets'] == '0'
    assert int(run.last['pairs_processed']) == FAULT.frames
    assert_ok_again(run, 0)
    err = errors_from_start(run.T, gt_of(run, gt))
    print(f'repeated: max error {err.max() * 1e3:.1f} mm')
    assert err.max() <= 0.015
    assert_no_jump(run, gt)


def test_sudden_90_degree_view_change_is_lost_then_tracked_again(base_frames, tmp_path):
    # after frame 29 the view jumps to frames 70-89 of the turn trajectory: 90 deg to the left and
    # 13 m away. LOST at the splice (the pose continues by the motion model, no jump), then
    # RECOVERING, OK from frame 36; the motion from the splice on matches the new trajectory's
    # (displacement error from frame 30 bound 2 cm, measured in the print)
    other = render(dataclasses.replace(FAULT, trajectory='turn', frames=100), range(70, 90))
    t0 = base_frames[0].stamp_ns
    spliced = [f._replace(stamp_ns=t0 + (30 + j) * 100_000_000) for j, f in enumerate(other)]
    heading = [
        math.degrees(math.atan2(f.T_world_cam[1, 2], f.T_world_cam[0, 2]))
        for f in (base_frames[29], spliced[0])
    ]
    assert abs(heading[1] - heading[0] - 90.0) < 1.0  # the view turns 90 deg
    frames = base_frames[:30] + spliced
    run, gt = fault_run(tmp_path, frames)
    assert list(run.stamps) == [f.stamp_ns for f in frames]
    assert run.states[:30] == ['OK'] * 30 and run.states[30] == 'LOST'
    assert_ok_again(run, 36)
    assert run.last['losses'] == '1' and run.last['resets'] == '0'
    # no jump at the splice: the step is the motion model's (the truth teleports by 13 m)
    est_steps = steps_m(run.T)
    assert est_steps[29] <= est_steps[28] + 0.01
    assert_no_jump(run, gt, skip=(30,))
    tail = errors_from_start(run.T[30:], gt_of(run, gt)[30:])
    print(
        f'view change: step at the splice {est_steps[29]:.3f} m, error from the splice on max '
        f'{tail.max() * 1e3:.1f} mm over {len(tail)} frames'
    )
    assert tail.max() <= 0.02


def test_stamps_going_backwards_reset_to_the_origin_logged_and_counted(base_frames, tmp_path, capfd):
    # frames 0-29, then frames 0-19 again with their own (older) stamps, logged later (a bag played
    # in a loop): the first older stamp resets the odometry to the origin (the documented jump),
    # clears path and keyframes, restarts the backend; the replayed frames are then tracked from
    # the origin (error bound 1 cm, measured 4.9 mm)
    t_end = base_frames[29].stamp_ns
    again = [f._replace(log_ns=t_end + (j + 1) * 100_000_000) for j, f in enumerate(base_frames[:20])]
    run, gt = fault_run(tmp_path, base_frames[:30] + again)
    assert list(run.stamps) == [f.stamp_ns for f in base_frames[:30] + again]
    assert 'odometry reset to the origin' in capfd.readouterr().err  # logged
    assert run.last['resets'] == '1' and run.last['losses'] == '0'
    np.testing.assert_allclose(run.T[30], T_BASE_OPTICAL, atol=1e-12)  # base_link at the origin again
    opt = [m for _, m in run.out['/stereo/odom_optimized']]
    np.testing.assert_allclose(
        convert.odometry_to_pose(opt[30])[1], np.eye(4), atol=1e-6
    )  # backend restarted
    paths = [m for _, m in run.out['/stereo/path']]
    assert [len(p.poses) for p in paths[29:32]] == [30, 1, 2]
    kf = {convert.stamp_to_ns(a.header.stamp): len(a.poses) for _, a in run.out['/stereo/keyframes']}
    assert kf[base_frames[0].stamp_ns] == 1  # the keyframes start again at the reset frame
    assert_ok_again(run, 30)
    err = errors_from_start(run.T[30:], gt_of(run, gt)[30:])
    print(f'stamps backwards: max error after the reset {err.max() * 1e3:.1f} mm')
    assert err.max() <= 0.01
    assert_no_jump(run, gt, skip=(30,))


def test_missing_right_images_drop_those_pairs_only(base_frames, tmp_path):
    # no right image for frames 20, 21 and 25: those sets never synchronise (their left image and
    # camera_infos are discarded when a later set matches); every other frame is processed, the
    # 0.2-0.3 s gaps are bridged (error bound 1.5 cm, measured 8 mm)
    missing = {20, 21, 25}
    frames = [f._replace(right=None) if i in missing else f for i, f in enumerate(base_frames)]
    run, gt = fault_run(tmp_path, frames)
    kept = [f.stamp_ns for i, f in enumerate(base_frames) if i not in missing]
    assert list(run.stamps) == kept
    assert int(run.last['pairs_processed']) == int(run.last['pairs_matched']) == len(kept)
    assert_ok_again(run, 0)
    err = errors_from_start(run.T, gt_of(run, gt))
    print(f'missing right images: max error {err.max() * 1e3:.1f} mm')
    assert err.max() <= 0.015
    assert_no_jump(run, gt)


def test_camera_info_change_reinitialises_and_continues(base_frames, tmp_path, capfd):
    # from frame 25 on the camera sends 256x192 images (fx 179.2) of the same trajectory with
    # their camera_info: re-initialised where the motion model puts that frame (logged),
    # RECOVERING for recover_frames, then OK;
    # the motion after the change matches the truth (error from frame 25 on, bound 3 cm, measured
    # in the print), features/image follows the new size
    small = render(dataclasses.replace(FAULT, width=256, height=192), range(25, FAULT.frames))
    frames = base_frames[:25] + small
    run, gt = fault_run(tmp_path, frames)
    assert list(run.stamps) == [f.stamp_ns for f in frames]
    assert 'calibration changed' in capfd.readouterr().err
    assert run.states[:25] == ['OK'] * 25 and set(run.states[25:31]) == {'RECOVERING'}
    assert_ok_again(run, 31)
    assert run.last['losses'] == '0' and run.last['resets'] == '0' and run.last['calibration'] == 'OK'
    sizes = [(m.width, m.height) for _, m in run.out['/stereo/features/image']]
    assert sizes == [(320, 240)] * 25 + [(256, 192)] * 25
    # the change frame is carried by the motion model (documented), within 1 cm of the true 0.1 m step
    assert abs(steps_m(run.T)[24] - steps_m(gt_of(run, gt))[24]) <= 0.01
    assert_no_jump(run, gt)
    tail = errors_from_start(run.T[25:], gt_of(run, gt)[25:])
    print(
        f'camera_info change: error from the change on max {tail.max() * 1e3:.1f} mm over {len(tail)} frames'
    )
    assert tail.max() <= 0.03


# ------------------------------------------------------------------------------- live, async backend
class LiveRun(NamedTuple):
    odom: dict  # stamp_ns -> Odometry
    opt: dict  # stamp_ns -> odom_optimized
    frames: list  # per process() call: (stamp_ns, wall ms, made a keyframe, pending after, backend_updates)
    last_processing_ms: list  # the node's own figure after each frame
    pid: int | None  # the backend's child process (None inline)
    updates_in_this_process: int  # LandmarkStereoBackend.add_keyframe calls made by this process
    values: dict  # the node's diagnostic key/values at the end
    conditions: dict  # condition -> (level, message) at the end


def frame_sets(bag, n):
    """The first n synchronised input sets of bag, as rclpy messages, in stamp order."""
    sets = {}
    for m in read_messages(bag, list(INPUTS)):
        sets.setdefault(m.stamp_ns, {})[m.topic] = deserialize(m.data, m.msgtype)
    return [sets[k] for k in sorted(sets)[:n]]


def drive_live(context, sets, overrides, monkeypatch, period_s=0.05, after_frame=None):
    """A live StereoOdometryNode (its own executor, wall clock) fed one set every period_s.

    The feeder publishes a set, then the executor spins until the node's odom (and
    odom_optimized) for it arrived (at most 10 s) and the period is over; ``after_frame(i, node)``
    runs after frame i.
    """
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, Image

    import mvg_ros.core.backend as core_backend

    calls = []
    original = core_backend.LandmarkStereoBackend.add_keyframe  # the default backend

    def counted(self, kf):  # counts updates made in *this* process (a spawned child has the original)
        calls.append(kf.keyframe_id)
        return original(self, kf)

    monkeypatch.setattr(core_backend.LandmarkStereoBackend, 'add_keyframe', counted)
    node = StereoOdometryNode(context=context, namespace='/stereo', parameter_overrides=overrides)
    feeder = rclpy.create_node('feeder', context=context)
    sink = rclpy.create_node('sink', context=context)
    reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    pubs = {t: feeder.create_publisher(Image if 'image' in t else CameraInfo, t, reliable) for t in INPUTS}
    odom, opt = {}, {}
    for topic, store in (('/stereo/odom', odom), ('/stereo/odom_optimized', opt)):
        sink.create_subscription(
            Odometry, topic, lambda m, s=store: s.__setitem__(convert.stamp_to_ns(m.header.stamp), m), 100
        )
    executor = SingleThreadedExecutor(context=context)
    for n in (node, feeder, sink):
        executor.add_node(n)
    frames, node_ms = [], []
    process = node.process

    def timed(msgs):  # wall time of the whole callback, and the backend's state when it returns
        kf_before = node.diag.counters['keyframes']
        t0 = time.perf_counter()
        done = process(msgs)
        ms = (time.perf_counter() - t0) * 1e3
        pending = node.backend.pending if node.backend is not None else 0
        frames.append(
            (
                convert.stamp_to_ns(msgs[0].header.stamp),
                ms,
                node.diag.counters['keyframes'] > kf_before,
                pending,
                node.diag.counters['backend_updates'],
            )
        )
        return done

    node.process = timed

    def arrived(stamp):
        return stamp in odom and (node.pub_odom_opt is None or stamp in opt)

    pid = None
    try:
        deadline = time.monotonic() + 10
        while not all(p.get_subscription_count() for p in pubs.values()) and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.02)
        for i, msgs in enumerate(sets):
            t_next = time.monotonic() + period_s
            stamp = convert.stamp_to_ns(msgs[LEFT_IMAGE_RECT].header.stamp)
            for topic in INPUTS:
                pubs[topic].publish(msgs[topic])
            deadline = time.monotonic() + 10
            while (not arrived(stamp) or time.monotonic() < t_next) and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.005)
            node_ms.append(float(node.diag.values.get('last_processing_ms', 'nan')))  # set after the callback
            if node.backend is not None:
                pid = node.backend.pid
            if after_frame is not None:
                after_frame(i, node)
        values = {**{k: str(v) for k, v in node.diag.counters.items()}, **node.diag.values}
        conditions = {k: node.diag.condition(k) for k in ('backend', 'tracking')}
    finally:
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        feeder.destroy_node()
        sink.destroy_node()
    return LiveRun(odom, opt, frames, node_ms, pid, len(calls), values, conditions)


def process_gone(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


LIVE_FRAMES = 50


def test_async_backend_runs_in_a_child_process_and_never_delays_odom(content, context, monkeypatch):
    sets = frame_sets(content[0], LIVE_FRAMES)
    stamps = [convert.stamp_to_ns(s[LEFT_IMAGE_RECT].header.stamp) for s in sets]
    alive_during, startup_s = [], []

    def after_frame(i, node):
        alive_during.append(not process_gone(node.backend.pid))
        if i == 0:  # the child process starts with the first keyframe: wait for its first result
            t0 = time.monotonic()
            assert node.backend.ready(60.0), 'no result from the backend process in 60 s'
            startup_s.append(time.monotonic() - t0)

    inline = drive_live(context, sets, [Parameter('backend_async', value=False)], monkeypatch)
    run = drive_live(
        context, sets, [Parameter('backend_async', value=True)], monkeypatch, after_frame=after_frame
    )
    for r in (inline, run):  # odom and odom_optimized for every frame, nothing lost
        assert sorted(r.odom) == sorted(r.opt) == stamps
    kf = [f for f in run.frames if f[2]]
    kf_inline = [f for f in inline.frames if f[2]]

    def medians(
        r,
    ):  # (callback ms on keyframe frames, on the others, the node's last_processing_ms on keyframes)
        kf_ms = [f[1] for f in r.frames if f[2]]
        other_ms = [f[1] for f in r.frames if not f[2]]
        node_ms = [ms for f, ms in zip(r.frames, r.last_processing_ms, strict=True) if f[2]]
        return tuple(float(np.median(v)) for v in (kf_ms, other_ms, node_ms))

    (a_kf, a_other, a_node), (i_kf, i_other, i_node) = medians(run), medians(inline)
    print(
        f'median callback ms, keyframe frames: inline {i_kf:.1f} async {a_kf:.1f}; other frames: inline '
        f'{i_other:.1f} async {a_other:.1f}; last_processing_ms on keyframes: inline {i_node:.1f} async '
        f'{a_node:.1f}; async keyframe callbacks returning before their update: '
        f'{sum(f[3] > 0 for f in kf)} of {len(kf)}'
    )
    # inline: every update in this process, within the frame's callback
    assert inline.pid is None and inline.updates_in_this_process == len(kf_inline) > 0
    assert all(f[3] == 0 for f in inline.frames)
    # async: every update in the child process; the callbacks return before results arrive
    assert run.pid is not None and run.pid != os.getpid() and all(alive_during)
    assert run.updates_in_this_process == 0 and int(run.values['backend_updates']) > 0
    assert any(f[2] and f[3] > 0 for f in run.frames)  # a keyframe's callback returned, its update pending
    assert process_gone(run.pid)  # destroy_node stopped the child process
    # the same frontend: odom identical; odom_optimized = odom until the first result arrived,
    # then close to the inline values and equal to them (same keyframe anchor) on some frames
    for s in stamps:
        assert run.odom[s].pose == inline.odom[s].pose
    first = next(i for i, f in enumerate(run.frames) if f[4] > 0)
    assert first == 1  # the waiting result is taken by the next frame
    assert all(run.opt[s].pose == run.odom[s].pose for s in stamps[:first])
    diff = [
        float(
            np.linalg.norm(
                convert.odometry_to_pose(run.opt[s])[1][:3, 3]
                - convert.odometry_to_pose(inline.opt[s])[1][:3, 3]
            )
        )
        for s in stamps[first:]
    ]
    print(
        f'async odom_optimized: backend process up {startup_s[0]:.2f} s after frame 0, first result '
        f'at frame {first}; differs from inline by at most '
        f'{max(diff) * 1e3:.2f} mm, equal (1e-9 m) on {sum(d <= 1e-9 for d in diff)} of {len(diff)} frames'
    )
    assert max(diff) <= 0.002 and sum(d <= 1e-9 for d in diff) >= 3


def test_killed_backend_process_is_reported_and_odometry_continues(content, context, monkeypatch):
    # the backend's child process is killed (SIGKILL) after frame 20: the node notices on the pipe,
    # reports ERROR with the exit code, keeps publishing odom and odom_optimized for every frame,
    # the latter from the last optimised keyframe moved by the frontend's motion
    sets = frame_sets(content[0], 35)
    killed, updates_at_kill, updates = [], [], []

    def after_frame(i, node):
        updates.append(node.diag.counters['backend_updates'])
        if i == 0:
            assert node.backend.ready(60.0), 'no result from the backend process in 60 s'
        if i == 20:
            updates_at_kill.append(node.diag.counters['backend_updates'])
            os.kill(node.backend.pid, signal.SIGKILL)  # the child process this test's node started
            killed.append(node.backend.pid)

    run = drive_live(
        context, sets, [Parameter('backend_async', value=True)], monkeypatch, after_frame=after_frame
    )
    stamps = [convert.stamp_to_ns(s[LEFT_IMAGE_RECT].header.stamp) for s in sets]
    assert killed and sorted(run.odom) == sorted(run.opt) == stamps  # every frame, before and after
    assert updates_at_kill[0] >= 3 and process_gone(killed[0])
    level, message = run.conditions['backend']
    assert level == ERROR and f'backend process {killed[0]} ended (exit code -9' in message, message
    assert run.conditions['tracking'][0] == 0  # the frontend is not affected
    T_odom = odom_poses([run.odom[s] for s in stamps])[1]
    T_opt = odom_poses([run.opt[s] for s in stamps])[1]
    assert np.abs(T_opt[20, :3, 3] - T_odom[20, :3, 3]).max() > 1e-6  # optimised poses were in use
    # a result the child sent before it was killed may still be read on the next frames; after the
    # last one: the same motion as odom, frame to frame
    last_update = max(i for i in range(1, len(updates)) if updates[i] != updates[i - 1])
    assert last_update <= 22, updates
    for k in range(max(21, last_update + 1), len(stamps)):
        rel_odom = inv_pose(T_odom[k - 1]) @ T_odom[k]
        rel_opt = inv_pose(T_opt[k - 1]) @ T_opt[k]
        np.testing.assert_allclose(rel_opt, rel_odom, atol=1e-9)


# --------------------------------------------------------------------------------- real: EuRoC
EUROC = REPO.parent / 'shared' / 'data' / 'euroc_mav' / 'V1_01_easy_micro' / 'mav0'


@pytest.mark.skipif(not EUROC.is_dir(), reason=f'EuRoC excerpt absent: {EUROC}')
def test_euroc_displacement_within_1_cm_of_the_ground_truth(tmp_path, capsys):
    # the criterion: the rig stands almost still (the ground truth moves 2.3 mm at most from
    # its start); the estimate's displacement differs from the ground truth's by <= 1 cm at every
    # frame, for odom and odom_optimized, from the converter's rectified images and from the raw
    # images rectified by the node (measured 1.8 mm for all four)
    from mvg_ros.cli import main

    bag = tmp_path / 'euroc'
    assert main(['convert', 'euroc', str(EUROC), str(bag), '--rectify', '--no-progress']) == 0
    params = tmp_path / 'raw.yaml'
    params.write_text(
        yaml.safe_dump({f'/**/{odometry_node.NODE_NAME}': {'ros__parameters': {'rectify': True}}})
    )
    raw_remaps = ['left/image_rect:=left/image_raw', 'right/image_rect:=right/image_raw']
    runs = {
        'rect': run_bag(bag, tmp_path / 'rect', ['odometry'], progress=False),
        'raw': run_bag(
            bag, tmp_path / 'raw', ['odometry'], progress=False, remaps=raw_remaps, params_file=params
        ),
    }
    figures = []
    for name, summary in runs.items():
        assert not summary.lost and summary.messages_in.get(
            '/stereo/left/image_raw' if name == 'raw' else LEFT_IMAGE_RECT
        )
        last = values_of(node_statuses(read_bag(tmp_path / name), NODE)[-1])
        assert last['losses'] == '0' and last['resets'] == '0' and int(last['pairs_processed']) == 95
        assert last['camera_info_rectified'] == 'false'  # raw calibration in the camera_info
        for topic in ('/stereo/odom', '/stereo/odom_optimized'):
            t = eval_topic(capsys, tmp_path / name, bag, topic)['trajectory']
            figures.append(
                f'{name} {topic}: displacement_err_max_m={t["displacement_err_max_m"]:.5f} (rms '
                f'{t["displacement_err_rms_m"]:.5f}, ground truth up to {t["displacement_gt_max_m"]:.4f})'
            )
            assert t['poses_matched'] == 95 and t['displacement_err_max_m'] <= 0.01
    print('\n'.join(figures))


# ------------------------------------------------------------------------------ reset service, state topic
def test_tracking_state_topic_is_latched_and_published_on_change(content_run):
    # the content run stays OK throughout: one message, the first frame's state
    assert [m.data for _, m in content_run.out['/stereo/tracking_state']] == ['OK']


def test_reset_service_starts_again_at_the_origin(content, context):
    from rclpy.executors import SingleThreadedExecutor
    from std_srvs.srv import Trigger

    sets = frame_sets(content[0], 6)
    node = StereoOdometryNode(context=context, parameter_overrides=[Parameter('backend', value='none')])
    client_node = rclpy.create_node('reset_client', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    executor.add_node(client_node)
    try:
        for s in sets[:4]:
            assert node.process(tuple(s[t] for t in INPUTS))
        moved = float(np.linalg.norm(node.vo.T_odom_base[:3, 3]))
        client = client_node.create_client(Trigger, f'{node.get_fully_qualified_name()}/reset')
        assert client.wait_for_service(timeout_sec=5.0)
        future = client.call_async(Trigger.Request())
        executor.spin_until_future_complete(future, timeout_sec=5.0)
        response = future.result()
        assert response is not None and response.success and 'origin' in response.message
        assert node.diag.counters['reset_requests'] == 1
        # the next pair is the new first frame: at the origin again, with no motion
        assert node.process(tuple(sets[4][t] for t in INPUTS))
        assert moved > 0.25 and np.allclose(node.vo.T_odom_base, np.eye(4), atol=1e-12)  # 0.3 m true
        assert node.process(tuple(sets[5][t] for t in INPUTS))  # and tracking goes on from there
        assert 0.05 < float(np.linalg.norm(node.vo.T_odom_base[:3, 3])) < 0.15  # one 0.1 m step
    finally:
        executor.shutdown()
        client_node.destroy_node()
        node.destroy_node()
