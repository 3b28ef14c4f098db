"""planar_target_node through the replay runner (real rclpy nodes, lockstep) against rendered truth.

1. A landing approach (9x6 board of 0.1 m squares, 8 m down to 1 m, blur, uneven light, noise) in a
   rectified VGA pair: a pose on >= 95 % of frames, the pad centre within 0.3 % of range (mean;
   1 % max), the normal within 0.3 deg (mean).
2. The calibration path: raw distorted views of the board_rig with a wrong camera_info in the bag,
   replayed with `rectify: true` and `--camera-info` from `mvg-ros calibrate`: poses as accurate
   as the calibration allows; with the bag's own camera_info they are not.
"""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from board_rig import BOARD, RIG, calibration_views, render_pair
from sensor_msgs.msg import CameraInfo

from mvg_ros.bag.io import BagWriter, deserialize, read_messages
from mvg_ros.bag.runner import run_bag
from mvg_ros.cli import main
from mvg_ros.core.camera import StereoCameraModel
from mvg_ros.core.lie import exp_so3, make_pose
from mvg_ros.core.metrics import T_from_quat
from mvg_ros.core.synth_board import BoardRenderer, landing_approach
from mvg_ros.core.targets import Board
from mvg_ros.errors import BagError, CalibrationError, ParameterError
from mvg_ros.ros.convert import array_to_image, make_header, model_to_camera_infos, stamp_to_ns

T0 = 1_700_000_000_000_000_000
PERIOD = 100_000_000
LEFT, RIGHT = 'left_optical', 'right_optical'


def board_pose(board: Board, centre, rotvec) -> np.ndarray:
    R = exp_so3(np.asarray(rotvec, float))
    return make_pose(R, np.asarray(centre, float) - R @ board.centre)


def write_pairs(path, pairs, infos) -> list[int]:
    """A bag of /stereo/{left,right}/{image_rect,camera_info}; the stamps."""
    stamps = []
    with BagWriter(path) as writer:
        for i, (a, b) in enumerate(pairs):
            stamp = T0 + i * PERIOD
            for side, img, frame, info in (('left', a, LEFT, infos[0]), ('right', b, RIGHT, infos[1])):
                info.header = make_header(stamp, frame)
                writer.write(f'/stereo/{side}/image_rect', array_to_image(img, 'mono8', stamp, frame), stamp)
                writer.write(f'/stereo/{side}/camera_info', info, stamp)
            stamps.append(stamp)
    return stamps


def target_poses(out) -> dict[int, tuple[np.ndarray, np.ndarray, str]]:
    poses = {}
    for m in read_messages(out, ['/stereo/target_pose']):
        msg = deserialize(m.data, m.msgtype)
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        T = T_from_quat([p.x, p.y, p.z], [q.x, q.y, q.z, q.w])
        cov = np.array(msg.pose.covariance).reshape(6, 6)
        poses[stamp_to_ns(msg.header.stamp)] = (T, cov, msg.header.frame_id)
    return poses


def normal_error_deg(T_est: np.ndarray, T_cam_board: np.ndarray) -> float:
    n = T_cam_board[:3, 2] * np.sign(T_cam_board[:3, 2] @ T_cam_board[:3, 3])
    return float(np.degrees(np.arccos(np.clip(T_est[:3, 2] @ n, -1.0, 1.0))))


def test_landing_approach_through_the_node(tmp_path) -> None:
    board = Board('chessboard', 9, 6, 0.1)  # the node's default target
    K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
    model = StereoCameraModel.from_rectified(640, 480, 500.0, 320.0, 240.0, 0.12, left_frame=LEFT,
                                             right_frame=RIGHT)
    render = BoardRenderer(board, K, np.zeros(5), 640, 480)
    rng = np.random.default_rng(3)
    n = 30
    truth = landing_approach(board, n)
    shift = make_pose(np.eye(3), [-0.12, 0.0, 0.0])  # the right camera of the rectified pair
    pairs = [(render.render(T, rng, noise=3.0, blur_px=0.8, light=0.3),
              render.render(shift @ T, rng, noise=3.0, blur_px=0.8, light=0.3)) for T, _ in truth]
    stamps = write_pairs(tmp_path / 'landing', pairs, model_to_camera_infos(model, T0))
    summary = run_bag(tmp_path / 'landing', tmp_path / 'out', 'planar_target', progress=False)
    assert not summary.silent
    poses = target_poses(tmp_path / 'out')
    assert len(poses) >= 0.95 * n
    centre_err, normal_err = [], []
    for stamp, (T, centre) in zip(stamps, truth, strict=True):
        if stamp not in poses:
            continue
        T_est, cov, frame = poses[stamp]
        assert frame == LEFT
        centre_err.append(np.linalg.norm(T_est[:3, 3] - centre) / np.linalg.norm(centre))
        normal_err.append(normal_error_deg(T_est, T))
        assert 0 < cov[2, 2] < (0.01 * centre[2]) ** 2  # depth sd under 1 % of range
    assert np.mean(centre_err) < 0.003 and np.max(centre_err) < 0.01, centre_err
    assert np.mean(normal_err) < 0.3, normal_err


def raw_info(K: np.ndarray, baseline_m: float, frame: str, right: bool) -> CameraInfo:
    """A nominal camera_info of a raw camera: no distortion, no rectification, one P for both, a guess."""
    P = np.hstack([np.array([[502.0, 0.0, 319.0], [0.0, 502.0, 240.0], [0.0, 0.0, 1.0]]), np.zeros((3, 1))])
    if right:
        P[0, 3] = -K[0, 0] * baseline_m
    return CameraInfo(width=RIG.width, height=RIG.height, distortion_model='plumb_bob', d=[0.0] * 5,
                      k=K.reshape(-1), r=np.eye(3).reshape(-1), p=P.reshape(-1),
                      header=make_header(T0, frame))


@pytest.fixture(scope='module')
def calibrated(tmp_path_factory):
    """`mvg-ros calibrate` of the board_rig: the folder with left.yaml and right.yaml."""
    import cv2

    folder = tmp_path_factory.mktemp('calibration')
    pairs, _ = calibration_views(15)
    for i, (a, b) in enumerate(pairs):
        cv2.imwrite(str(folder / f'left_{i:02d}.png'), a)
        cv2.imwrite(str(folder / f'right_{i:02d}.png'), b)
    args = ['calibrate', str(folder), '--board', '9x6', '--square', '0.03', '--out', str(folder / 'cal')]
    assert main(args) == 0
    return folder / 'cal'


def test_camera_info_from_mvg_ros_calibrate_on_replay(calibrated, tmp_path) -> None:
    rng = np.random.default_rng(11)
    truth = [board_pose(BOARD, [0.02 * k - 0.05, 0.01 * k - 0.02, 0.55 + 0.05 * k], [0.2, -0.1 * k, 0.05])
             for k in range(6)]
    pairs = [render_pair(T, rng) for T in truth]
    # an old calibration: no distortion, no rectification, a baseline of 0.11 m
    stale = (raw_info(RIG.K_left, 0.11, LEFT, False), raw_info(RIG.K_right, 0.11, RIGHT, True))
    stamps = write_pairs(tmp_path / 'raw', pairs, stale)
    params = {'rectify': True, 'square_size': 0.03}
    spec = f'{calibrated / "left.yaml"},{calibrated / "right.yaml"}'
    run_bag(tmp_path / 'raw', tmp_path / 'new', 'planar_target', progress=False, extra_parameters=params,
            camera_info=spec)
    run_bag(tmp_path / 'raw', tmp_path / 'old', 'planar_target', progress=False, extra_parameters=params)
    left = yaml.safe_load((calibrated / 'left.yaml').read_text())
    R1 = np.array(left['rectification_matrix']['data']).reshape(3, 3)  # the rectified frame it defines
    new, old = target_poses(tmp_path / 'new'), target_poses(tmp_path / 'old')
    assert set(new) == set(old) == set(stamps)
    err_new, err_old, normal_new = [], [], []
    for stamp, T in zip(stamps, truth, strict=True):
        T_rect = make_pose(R1, np.zeros(3)) @ T
        centre = T_rect[:3, :3] @ BOARD.centre + T_rect[:3, 3]
        err_new.append(np.linalg.norm(new[stamp][0][:3, 3] - centre))
        err_old.append(np.linalg.norm(old[stamp][0][:3, 3] - centre))
        normal_new.append(normal_error_deg(new[stamp][0], T_rect))
    assert max(err_new) < 1.5e-3, err_new  # metres, at 0.55-0.8 m
    assert max(normal_new) < 0.3, normal_new
    assert min(err_old) > 10 * max(err_new), (err_old, err_new)  # the bag's own calibration is off


def test_camera_info_override_refuses_what_does_not_fit(calibrated, tmp_path) -> None:
    stale = (raw_info(RIG.K_left, 0.11, LEFT, False), raw_info(RIG.K_right, 0.11, RIGHT, True))
    write_pairs(tmp_path / 'raw', [render_pair(board_pose(BOARD, [0, 0, 0.6], [0.1, 0, 0]),
                                               np.random.default_rng(0))], stale)
    left, right = calibrated / 'left.yaml', calibrated / 'right.yaml'

    def run(spec: str, out: str) -> None:
        run_bag(tmp_path / 'raw', tmp_path / out, 'planar_target', progress=False, camera_info=spec)

    with pytest.raises(ParameterError, match='expected LEFT.yaml,RIGHT.yaml'):
        run(str(left), 'a')
    with pytest.raises(ParameterError, match='nowhere.yaml'):
        run(f'{left},{tmp_path / "nowhere.yaml"}', 'b')
    broken = tmp_path / 'broken.yaml'
    doc = yaml.safe_load(right.read_text())
    doc['projection_matrix']['data'] = doc['projection_matrix']['data'][:9]
    broken.write_text(yaml.safe_dump(doc))
    with pytest.raises(CalibrationError, match=r'broken.yaml: field projection_matrix is 3x4 with 9 values'):
        run(f'{left},{broken}', 'c')
    del doc['camera_matrix']
    broken.write_text(yaml.safe_dump(doc))
    with pytest.raises(CalibrationError, match='field camera_matrix is missing'):
        run(f'{left},{broken}', 'd')
    small = tmp_path / 'small.yaml'
    doc = yaml.safe_load(left.read_text())
    doc['image_width'], doc['image_height'] = 320, 240
    small.write_text(yaml.safe_dump(doc))
    with pytest.raises(CalibrationError, match='is for 320x240 images but /stereo/left/camera_info says'):
        run(f'{small},{right}', 'e')
    with BagWriter(tmp_path / 'mono') as writer:  # no right camera_info to replace
        writer.write('/cam/left/camera_info', stale[0], T0)
    with pytest.raises(BagError, match="0 CameraInfo topics of the bag name 'right'"):
        run_bag(tmp_path / 'mono', tmp_path / 'f', 'planar_target', progress=False,
                camera_info=f'{left},{right}')


def test_bad_target_parameters_are_refused(tmp_path) -> None:
    with BagWriter(tmp_path / 'empty') as writer:
        writer.write('/stereo/left/camera_info', raw_info(RIG.K_left, 0.12, LEFT, False), T0)
    for params, words in (({'target_type': 'circles'}, "target 'circles'"),
                          ({'target_type': 'charuco', 'marker_size': 0.2}, 'charuco marker size 0.2')):
        with pytest.raises(ParameterError, match=words):
            run_bag(tmp_path / 'empty', tmp_path / 'out', 'planar_target', progress=False,
                    extra_parameters=params)
        assert not (tmp_path / 'out').exists()
