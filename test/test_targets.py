"""Planar targets against exact truth: rendered chessboard and ChArUco views (core/synth_board)."""

from __future__ import annotations

import numpy as np
import pytest

from mvg_ros.core.lie import exp_so3, make_pose
from mvg_ros.core.synth_board import BoardRenderer, landing_approach
from mvg_ros.core.targets import Board, StereoTargetTracker, detect, pose_from_stereo, pose_from_view
from mvg_ros.errors import CalibrationError

VGA = (640, 480)
K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
PLUMB_BOB = np.array([-0.25, 0.08, 0.0005, -0.0008, -0.01])
BASELINE = 0.12
RIGHT_OF_LEFT = make_pose(np.eye(3), [-BASELINE, 0.0, 0.0])  # rectified pair: T_right_left


def board_pose(board: Board, centre: list[float], rotvec: list[float]) -> np.ndarray:
    """T_cam_board (OpenCV's board frame) with the grid's centre at ``centre`` (camera frame, m)."""
    R = exp_so3(np.asarray(rotvec, float))
    return make_pose(R, np.asarray(centre, float) - R @ board.centre)


def normal_error_deg(T_cam_target: np.ndarray, T_cam_board: np.ndarray) -> float:
    """Angle between the estimated target z and the true board normal pointing away from the camera."""
    n = T_cam_board[:3, 2] * np.sign(T_cam_board[:3, 2] @ T_cam_board[:3, 3])
    return float(np.degrees(np.arccos(np.clip(T_cam_target[:3, 2] @ n, -1.0, 1.0))))


def test_chessboard_corners_subpixel_and_canonical_order() -> None:
    board = Board('chessboard', 9, 6, 0.03)
    render = BoardRenderer(board, K, PLUMB_BOB, *VGA)
    rng = np.random.default_rng(2)
    errors = []
    for rotvec in ([0.3, -0.2, 0.1], [-0.2, 0.4, -0.3], [0.1, 0.1, 3.0]):  # the last is turned ~180 deg
        T = board_pose(board, [0.02, -0.01, 0.45], rotvec)
        det = detect(render.render(T, rng, noise=2.0, blur_px=0.6), board)
        assert det is not None
        truth = render.corners(T)
        if rotvec[2] > 1.5:  # the detector's numbering is canonical: the first corner nearest the top-left
            truth = truth.reshape(board.rows, board.cols, 2)[::-1, ::-1].reshape(-1, 2)
        assert det.uv[0].sum() < det.uv[-1].sum()
        errors.append(np.linalg.norm(det.uv - truth, axis=1))
    err = np.concatenate(errors)
    assert err.mean() < 0.06 and err.max() < 0.25, (err.mean(), err.max())


def test_pose_from_one_distorted_view_matches_truth() -> None:
    board = Board('chessboard', 9, 6, 0.03)
    render = BoardRenderer(board, K, PLUMB_BOB, *VGA)
    T = board_pose(board, [0.03, 0.02, 0.5], [0.35, -0.25, 0.2])
    det = detect(render.render(T, np.random.default_rng(4), noise=2.0, blur_px=0.6), board)
    assert det is not None
    pose = pose_from_view(det, board, K, PLUMB_BOB)
    assert pose is not None and not pose.ambiguous
    assert np.linalg.norm(pose.T_cam_target[:3, 3] - [0.03, 0.02, 0.5]) < 0.5e-3  # 0.1 % of range
    assert normal_error_deg(pose.T_cam_target, T) < 0.2
    # the target frame: x along the columns, z away from the camera, origin at the grid centre
    assert pose.T_cam_target[:3, 0] @ T[:3, 0] > 0.999
    assert pose.T_cam_target[:3, 2] @ pose.T_cam_target[:3, 3] > 0
    assert pose.rms_px < 0.2 and pose.corners == board.size
    sd = np.sqrt(np.diag(pose.covariance))
    assert np.all(sd[:3] < 2e-3) and np.all(sd[:3] > 1e-6)


def test_ambiguity_flagged_for_a_distant_fronto_parallel_board_not_for_a_tilted_one() -> None:
    board = Board('chessboard', 9, 6, 0.1)
    render = BoardRenderer(board, K, np.zeros(5), *VGA)
    rng = np.random.default_rng(1)
    far = board_pose(board, [0.0, 0.0, 8.0], [0.05, 0.0, 0.0])
    near = board_pose(board, [0.0, 0.0, 3.0], [0.2, 0.0, 0.0])
    results = {}
    for name, T in (('far', far), ('near', near)):
        det = detect(render.render(T, rng, noise=3.0, blur_px=0.8), board)
        assert det is not None
        results[name] = pose_from_view(det, board, K)
    assert results['far'] is not None and results['far'].ambiguous and results['far'].ambiguity > 0.9
    assert results['near'] is not None and not results['near'].ambiguous and results['near'].ambiguity < 0.1


def test_charuco_partly_out_of_view_still_gives_a_pose() -> None:
    board = Board('charuco', 9, 6, 0.04, 0.03)
    render = BoardRenderer(board, K, np.zeros(5), *VGA)
    T = board_pose(board, [0.24, 0.0, 0.55], [0.2, 0.3, 0.0])  # the board's right part is out of view
    uv = render.corners(T)
    visible = (uv[:, 0] >= 0) & (uv[:, 0] < VGA[0])
    assert 0.3 < visible.mean() < 0.8  # the scene is what the test says
    det = detect(render.render(T, np.random.default_rng(5), noise=2.0, blur_px=0.5), board)
    assert det is not None and 10 <= len(det) <= visible.sum()
    assert np.abs(det.uv - uv[det.ids]).max() < 0.3
    pose = pose_from_view(det, board, K)
    assert pose is not None
    assert np.linalg.norm(pose.T_cam_target[:3, 3] - [0.24, 0.0, 0.55]) < 1.5e-3
    assert normal_error_deg(pose.T_cam_target, T) < 0.5


def test_landing_approach_through_the_tracker() -> None:
    """A 9x6 board of 0.1 m squares from 8 m down to 1 m, blur, uneven light, noise (rectified pair)."""
    board = Board('chessboard', 9, 6, 0.1)
    render = BoardRenderer(board, K, np.zeros(5), *VGA)
    rng = np.random.default_rng(3)
    tracker = StereoTargetTracker(board, K, BASELINE)
    n = 24
    centre_err, normal_err, predicted = [], [], 0
    for T, centre in landing_approach(board, n):
        left = render.render(T, rng, noise=3.0, blur_px=0.8, light=0.3)
        right = render.render(RIGHT_OF_LEFT @ T, rng, noise=3.0, blur_px=0.8, light=0.3)
        result = tracker.update(left, right)
        if result.pose is None:
            continue
        predicted += result.right_predicted
        centre_err.append(np.linalg.norm(result.pose.T_cam_target[:3, 3] - centre) / np.linalg.norm(centre))
        normal_err.append(normal_error_deg(result.pose.T_cam_target, T))
    assert len(centre_err) >= 0.95 * n
    assert predicted >= 0.9 * len(centre_err)  # the right view's corners came from the left pose
    assert np.mean(centre_err) < 0.003 and np.max(centre_err) < 0.01, centre_err
    assert np.mean(normal_err) < 0.3, normal_err


def test_stereo_pose_settles_what_one_view_leaves_loose() -> None:
    board = Board('chessboard', 9, 6, 0.03)
    render = BoardRenderer(board, K, np.zeros(5), *VGA)
    rng = np.random.default_rng(6)
    T = board_pose(board, [0.05, 0.0, 0.9], [0.1, -0.15, 0.05])
    dl = detect(render.render(T, rng, noise=2.0), board)
    dr = detect(render.render(RIGHT_OF_LEFT @ T, rng, noise=2.0), board)
    assert dl is not None and dr is not None
    mono, stereo = pose_from_view(dl, board, K), pose_from_stereo(dl, dr, board, K, BASELINE)
    assert mono is not None and stereo is not None
    assert stereo.corners == 2 * board.size
    assert np.linalg.norm(stereo.T_cam_target[:3, 3] - [0.05, 0.0, 0.9]) < 0.5e-3
    assert stereo.covariance[2, 2] < 0.5 * mono.covariance[2, 2]  # depth: the baseline adds to one view


def test_tracker_reports_no_target_and_recovers() -> None:
    board = Board('chessboard', 9, 6, 0.05)
    render = BoardRenderer(board, K, np.zeros(5), *VGA)
    tracker = StereoTargetTracker(board, K, BASELINE)
    blank = np.full((VGA[1], VGA[0]), 110, np.uint8)
    assert tracker.update(blank, blank).search == 'none'
    T = board_pose(board, [0.0, 0.0, 1.5], [0.1, 0.1, 0.0])
    first = tracker.update(render.render(T), render.render(RIGHT_OF_LEFT @ T))
    second = tracker.update(render.render(T), render.render(RIGHT_OF_LEFT @ T))
    assert first.search == 'whole' and second.search == 'near_last'
    assert first.pose is not None and second.pose is not None
    assert np.linalg.norm(second.pose.T_cam_target[:3, 3] - [0.0, 0.0, 1.5]) < 1.5e-3


@pytest.mark.parametrize(
    ('kwargs', 'words'),
    [
        ({'target': 'circles', 'cols': 9, 'rows': 6, 'square_m': 0.03}, "target 'circles'"),
        ({'target': 'chessboard', 'cols': 1, 'rows': 6, 'square_m': 0.03}, 'board 1x6'),
        ({'target': 'chessboard', 'cols': 9, 'rows': 6, 'square_m': -0.03}, 'square size -0.03'),
        ({'target': 'charuco', 'cols': 9, 'rows': 6, 'square_m': 0.03, 'marker_m': 0.03}, 'marker size 0.03'),
        (
            {'target': 'charuco', 'cols': 9, 'rows': 6, 'square_m': 0.03, 'marker_m': 0.02,
             'dictionary': 'DICT_X'},
            "'DICT_X'",
        ),
    ],
)
def test_bad_boards_are_named(kwargs: dict, words: str) -> None:
    with pytest.raises(CalibrationError, match=words):
        Board(**kwargs)
