"""mvg_ros.core.camera: validation, calibration checks, rectification maps, disparity <-> depth."""

import dataclasses
import re

import cv2
import numpy as np
import pytest

from mvg_ros.core.camera import CameraModel, StereoCameraModel
from mvg_ros.errors import CalibrationError

W, H, FX, CX, CY, B = 640, 480, 500.0, 320.5, 240.25, 0.12


@pytest.fixture
def pair() -> StereoCameraModel:
    return StereoCameraModel.from_rectified(W, H, FX, CX, CY, B)


def camera(**overrides):
    K = np.array([[FX, 0, CX], [0, FX, CY], [0, 0, 1.0]])
    kwargs = dict(width=W, height=H, K=K, D=np.zeros(5), R=np.eye(3), P=np.hstack([K, np.zeros((3, 1))]))
    kwargs.update(overrides)
    return CameraModel(**kwargs)


def test_from_rectified(pair):
    assert (pair.fx, pair.fy, pair.cx, pair.cy) == (FX, FX, CX, CY)
    assert pair.baseline_m == pytest.approx(B, rel=1e-12)
    assert pair.right.P[0, 3] == pytest.approx(-FX * B)
    assert pair.left.Tx_m == 0.0 and pair.right.Tx_m == pytest.approx(B)
    assert pair.is_rectified
    assert pair.calibration_problems() == []
    assert (pair.left.frame_id, pair.right.frame_id) == ('stereo_left_optical', 'stereo_right_optical')
    other = StereoCameraModel.from_rectified(W, H, FX, CX, CY, B, fy=510.0)
    assert other.fy == 510.0 and other.left.K[1, 1] == 510.0


def test_flat_inputs_reshaped_and_read_only():
    K = [FX, 0, CX, 0, FX, CY, 0, 0, 1]
    cam = camera(K=K, R=np.eye(3).ravel(), P=[FX, 0, CX, 0, 0, FX, CY, 0, 0, 0, 1, 0])
    assert cam.K.shape == (3, 3) and cam.R.shape == (3, 3) and cam.P.shape == (3, 4)
    assert cam.K.dtype == np.float64
    with pytest.raises(ValueError, match='read-only'):
        cam.K[0, 0] = 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        cam.width = 3


def test_equality_and_hash(pair):
    same = StereoCameraModel.from_rectified(W, H, FX, CX, CY, B)
    assert same == pair and hash(same) == hash(pair)
    assert StereoCameraModel.from_rectified(W, H, FX, CX, CY, 0.2) != pair
    assert dataclasses.replace(pair.left, frame_id='x') != pair.left


@pytest.mark.parametrize(
    ('overrides', 'match'),
    [
        (dict(width=0), r'width = 0'),
        (dict(height=-4), r'height = -4'),
        (dict(width=640.0), r'width = 640.0'),
        (dict(K=np.diag([0.0, FX, 1.0])), r'K\[0,0\] \(fx\) = 0.0'),
        (dict(K=np.diag([FX, -1.0, 1.0])), r'K\[1,1\] \(fy\) = -1.0'),
        (dict(P=np.zeros((3, 4))), r'P\[0,0\] \(fx\) = 0.0'),
        (dict(K=np.array([[FX, 0, np.nan], [0, FX, CY], [0, 0, 1]])), r'K\[0, 2\] = nan'),
        (dict(D=[0.1, np.inf, 0, 0, 0]), r'D\[1\] = inf'),
        (dict(R=np.full((3, 3), np.nan)), r'R\[0, 0\] = nan'),
        (dict(K=np.eye(3)[:2]), r'K has 6 values'),
        (dict(P=np.eye(3)), r'P has 9 values .* expected \(3, 4\)'),
        (dict(D=[0.1, 0.0, 0, 0, 0], distortion_model='kannala'), r"distortion_model = 'kannala'"),
        (dict(D=[0.1, 0.0, 0, 0, 0], distortion_model='equidistant'), r'D has 5 values.*equidistant.*4'),
    ],
)
def test_camera_validation(overrides, match):
    with pytest.raises(CalibrationError, match=match):
        camera(**overrides)


def test_validation_message_names_frame():
    with pytest.raises(CalibrationError, match=r"camera 'cam_left': width = 0"):
        camera(width=0, frame_id='cam_left')


def test_unknown_model_accepted_without_distortion():
    assert camera(distortion_model='', D=[]).is_rectified


def _with(cam: CameraModel, **changes) -> CameraModel:
    return dataclasses.replace(cam, **changes)


def _p(cam: CameraModel, idx, value) -> np.ndarray:
    P = cam.P.copy()
    P[idx] = value
    return P


@pytest.mark.parametrize(
    ('side', 'change', 'match'),
    [
        ('right', lambda c: dict(P=_p(c, (0, 3), 0.0)), r'zero baseline: right P\[0,3\] = 0.0 \(fx = 500.0'),
        ('right', lambda c: dict(P=_p(c, (0, 3), 60.0)), r'negative baseline -0.12 m: right P\[0,3\] = 60.0'),
        ('left', lambda c: dict(P=_p(c, (0, 3), -3.0)), r'left P\[0,3\] = -3.0 must be 0'),
        ('right', lambda c: dict(width=641), r'size mismatch: left 640x480 != right 641x480'),
        ('right', lambda c: dict(height=479), r'size mismatch: left 640x480 != right 640x479'),
        ('right', lambda c: dict(P=_p(c, (0, 0), 501.0)), r'fx differs .* left P 500.0 != right P 501.0'),
        ('right', lambda c: dict(P=_p(c, (1, 1), 499.0)), r'fy differs .* left P 500.0 != right P 499.0'),
        ('right', lambda c: dict(P=_p(c, (1, 2), 250.0)), r'cy differs .* left P 240.25 != right P 250.0'),
        ('right', lambda c: dict(frame_id=''), r"frame_id mismatch: left 'stereo_left_optical', right ''"),
    ],
)
def test_calibration_problems(pair, side, change, match):
    cam = getattr(pair, side)
    broken = dataclasses.replace(pair, **{side: _with(cam, **change(cam))})
    problems = broken.calibration_problems()
    assert len(problems) == 1 and re.search(match, problems[0]), problems  # one change, one problem


def test_calibration_problems_cx_may_differ(pair):
    shifted = dataclasses.replace(pair, right=_with(pair.right, P=_p(pair.right, (0, 2), CX - 7.0)))
    assert shifted.calibration_problems() == []
    assert shifted.delta_cx == pytest.approx(7.0)


def test_calibration_problems_image_frames(pair):
    assert pair.calibration_problems('stereo_left_optical', 'stereo_right_optical') == []
    problems = pair.calibration_problems('camera_link', None)
    assert problems == [
        "frame_id mismatch: left image 'camera_link' != left camera_info 'stereo_left_optical'"
    ]
    problems = pair.calibration_problems(None, 'stereo_left_optical')
    assert problems == [
        "frame_id mismatch: right image 'stereo_left_optical' != right camera_info 'stereo_right_optical'"
    ]


def test_several_problems_reported_together(pair):
    broken = StereoCameraModel(
        _with(pair.left, P=_p(pair.left, (0, 3), 5.0)),
        _with(pair.right, P=_p(pair.right, (0, 3), 0.0), width=10),
    )
    assert len(broken.calibration_problems()) == 3


def test_is_rectified(pair):
    assert not _with(pair.left, D=[0.01, 0, 0, 0, 0]).is_rectified
    R = cv2.Rodrigues(np.array([0.0, 0.01, 0.0]))[0]
    rotated = dataclasses.replace(pair, right=_with(pair.right, R=R))
    assert rotated.left.is_rectified and not rotated.is_rectified


def test_rectification_maps_identity_when_rectified(pair):
    map1x, map1y, map2x, map2y = pair.rectification_maps()
    for m in (map1x, map1y, map2x, map2y):
        assert m.shape == (H, W) and m.dtype == np.float32
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    assert np.abs(map1x - u).max() < 1e-3 and np.abs(map1y - v).max() < 1e-3
    assert np.abs(map2x - u).max() < 1e-3


def test_rectification_maps_cached(pair):
    first = pair.rectification_maps()
    second = pair.rectification_maps()
    assert all(a is b for a, b in zip(first, second, strict=True))
    assert not first[0].flags.writeable


def _check_map_inverts_projection(cam: CameraModel, rect_pts: np.ndarray, raw_pts: np.ndarray, tol_px: float):
    mx, my = cam.rectification_maps()
    for (ur, vr), (u, v) in zip(rect_pts, raw_pts, strict=True):
        # the map sampled at an integer rectified pixel gives the raw pixel that lands there
        ui, vi = int(ur), int(vr)
        assert mx[vi, ui] == pytest.approx(u, abs=tol_px)
        assert my[vi, ui] == pytest.approx(v, abs=tol_px)


@pytest.mark.parametrize(
    ('model', 'D'),
    [
        ('plumb_bob', [-0.28, 0.07, 0.0008, -0.0005, 0.0]),
        ('rational_polynomial', [-0.2, 0.05, 0.001, 0.0, 0.0, 0.01, 0.0, 0.0]),
        ('equidistant', [0.05, -0.01, 0.002, -0.0005]),
    ],
)
def test_rectification_maps_match_opencv_projection(model, D):
    K = np.array([[FX, 0, CX], [0, FX * 1.01, CY], [0, 0, 1.0]])
    R = cv2.Rodrigues(np.array([0.01, -0.02, 0.005]))[0]
    P = np.hstack([np.array([[480.0, 0, 315.0], [0, 480.0, 238.0], [0, 0, 1]]), np.zeros((3, 1))])
    cam = CameraModel(W, H, K, np.array(D), R, P, distortion_model=model)
    assert not cam.is_rectified
    # rectified integer pixels -> rays in the rectified frame -> raw pixels with OpenCV's forward model
    rect = np.array([[100.0, 80.0], [320.0, 240.0], [550.0, 400.0], [30.0, 450.0]])
    rays = np.column_stack([(rect[:, 0] - 315.0) / 480.0, (rect[:, 1] - 238.0) / 480.0, np.ones(len(rect))])
    rays_cam = (R.T @ rays.T).T  # R maps raw-camera rays to the rectified frame
    obj = rays_cam.reshape(-1, 1, 3)
    if model == 'equidistant':
        raw, _ = cv2.fisheye.projectPoints(obj, np.zeros(3), np.zeros(3), K, np.array(D))
    else:
        raw, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), K, np.array(D))
    _check_map_inverts_projection(cam, rect, raw.reshape(-1, 2), tol_px=0.05)


def test_stereo_maps_are_both_cameras():
    pair = StereoCameraModel.from_rectified(W, H, FX, CX, CY, B)
    distorted = dataclasses.replace(pair, right=_with(pair.right, D=[-0.2, 0.05, 0, 0, 0]))
    m1x, _, m2x, _ = distorted.rectification_maps()
    assert np.array_equal(m1x, pair.left.rectification_maps()[0])
    assert np.abs(m2x - m1x).max() > 1.0


def test_depth_from_disparity(pair):
    d = np.array([60.0, 30.0, 0.0, -2.0, np.nan, np.inf])
    depth = pair.depth_from_disparity(d)
    assert depth[:2] == pytest.approx([FX * B / 60.0, FX * B / 30.0])
    assert np.isnan(depth[2:]).all()
    assert pair.disparity_from_depth(depth[:2]) == pytest.approx([60.0, 30.0])
    assert np.isnan(pair.disparity_from_depth([0.0, -1.0, np.nan])).all()


def test_depth_with_principal_point_shift(pair):
    shifted = dataclasses.replace(pair, right=_with(pair.right, P=_p(pair.right, (0, 2), CX - 4.0)))
    # a point at depth Z projects with disparity fx*B/Z + (cx_l - cx_r)
    Z = 2.0
    d = FX * B / Z + 4.0
    assert shifted.depth_from_disparity(np.array([d]))[0] == pytest.approx(Z)
    assert np.isnan(shifted.depth_from_disparity(np.array([3.0]))[0])


def test_q_reprojects_onto_both_projections(pair):
    shifted = dataclasses.replace(pair, right=_with(pair.right, P=_p(pair.right, (0, 2), CX - 4.0)))
    for model in (pair, shifted):
        u, v, d = 100.0, 400.0, 37.5
        X = model.Q @ np.array([u, v, d, 1.0])
        X = X[:3] / X[3]
        assert X[2] == pytest.approx(model.depth_from_disparity(np.array([d]))[0])
        left = model.left.P @ np.append(X, 1.0)
        right = model.right.P @ np.append(X, 1.0)
        assert left[:2] / left[2] == pytest.approx([u, v])
        assert right[:2] / right[2] == pytest.approx([u - d, v])
