"""The frontend's first steps: no zero step, the right length from frame 1, on rigs that are not exact.

A grid of synthetic starts on the street scene (640x480, fx 448 px, baseline 0.12 m, 10 Hz): a
camera already moving at 2-20 m/s and turning at 0-30 deg/s from the first frame, on an exact rig,
on a rig whose right camera is turned by 0.1 deg about its vertical axis (0.78 px of disparity at
the image centre, 1.2 px at the sides; the frontend with ``disparity_offset_model: yaw``) and on one
whose right principal point is 0.8 px off (the calibration told ``delta_cx`` 0.8 px wrong; the
default ``constant`` model). Each of the first three steps must be within 10 % of the true step.
Before the start-up fixes the yawed rig's first step was 0 (degenerate against a predicted step of
zero) and the second 2.2 x the truth; with the offset re-estimated only once, the first step at
20 m/s was 1.14-1.21 x.
"""

import dataclasses
import math

import numpy as np
import pytest

from mvg_ros.core.lie import inv_pose
from mvg_ros.core.motion import Pinhole
from mvg_ros.core.odometry import OdometryParams, StereoOdometry, TrackingState
from mvg_ros.core.synth import STAMP0_NS, T_BODY_CAM, Renderer, SynthConfig, make_scene

CONFIG = SynthConfig(scene='street', width=640, height=480, seed=5)
MODEL = CONFIG.camera_model()
SCENE = make_scene('street', 5)
CAM = Pinhole(MODEL.fx, MODEL.fy, MODEL.cx, MODEL.cy, MODEL.baseline_m, MODEL.delta_cx)
FRAMES, RATE_HZ = 4, 10.0
MOTIONS = [(2.0, 0.0), (2.0, 30.0), (10.0, 15.0), (20.0, 0.0), (20.0, 30.0)]  # (m/s, deg/s)
RIGS = {
    'exact': dict(right_yaw_deg=0.0, told_delta_cx=0.0, model='constant'),
    'yawed 0.1 deg': dict(right_yaw_deg=0.1, told_delta_cx=0.0, model='yaw'),
    'principal point 0.8 px': dict(right_yaw_deg=0.0, told_delta_cx=0.8, model='constant'),
}


def start_poses(speed_mps, turn_dps):
    """T_world_cam of the first frames of a constant-speed, constant-turn drive down the street."""
    w = math.radians(turn_dps)
    out = []
    for i in range(FRAMES):
        t = i / RATE_HZ
        yaw = w * t
        if w:
            x, y = speed_mps / w * math.sin(yaw), speed_mps / w * (1 - math.cos(yaw))
        else:
            x, y = speed_mps * t, 0.0
        c, s = math.cos(yaw), math.sin(yaw)
        T = np.eye(4)
        T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
        T[:3, 3] = (x + 5.0, y, SCENE.camera_height_m)
        out.append(T @ T_BODY_CAM)
    return out


@pytest.mark.parametrize('rig', list(RIGS))
@pytest.mark.parametrize('speed_mps, turn_dps', MOTIONS)
def test_first_three_steps_within_ten_percent(rig, speed_mps, turn_dps):
    r = RIGS[rig]
    renderer = Renderer(SCENE, MODEL, 'mono8', 1.0, 0.0, 5, (0.0, -r['right_yaw_deg'], 0.0))
    cam = dataclasses.replace(CAM, delta_cx=CAM.delta_cx + r['told_delta_cx'])
    odo = StereoOdometry(params=OdometryParams(disparity_offset_model=r['model']))
    truth = start_poses(speed_mps, turn_dps)
    results = []
    for i, T in enumerate(truth):
        f = renderer.render(T, i, STAMP0_NS + round(i * 1e9 / RATE_HZ))
        results.append(odo.process(f.left, f.right, f.stamp_ns, cam))
    est = [res.T_odom_base for res in results]
    def step(T, i):
        return np.linalg.norm((inv_pose(T[i - 1]) @ T[i])[:3, 3])

    ratios = [step(est, i) / step(truth, i) for i in range(1, FRAMES)]
    print(f'{rig}, {speed_mps:g} m/s, {turn_dps:g} deg/s: first steps {np.round(ratios, 3)} x the truth')
    assert all(res.state is TrackingState.OK for res in results)
    assert odo.frames_degenerate == 0 and odo.frames_rejected == 0
    # measured: within 0.6 % on the exact rig, 2.8 % with the 0.8 px principal point and 3.0 % with the
    # yawed camera (both at 20 m/s; their frame 1 chooses its inliers again with the offset it found)
    assert np.abs(np.array(ratios) - 1.0).max() < 0.1
