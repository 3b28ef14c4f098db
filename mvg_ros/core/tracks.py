"""What the visual-odometry frontend hands to the backend: keyframes and landmark observations.

Pure numpy. Frames follow REP-103/105: ``odom`` is the fixed frame (x forward, y left, z up at
the start), ``base_link`` the moving body, the left camera's optical frame is z forward,
x right, y down. ``T_a_b`` maps points of frame b into frame a.

A landmark is one physical point tracked over frames; the frontend gives it an integer id that is
never reused in a run. At every keyframe the frontend reports the stereo observation of each
landmark it sees with a valid stereo match, in the *rectified* left image: ``u_left_px``,
``u_right_px`` (same row in a rectified pair, so one ``v_px``). These are exactly the
measurements of a ``gtsam.StereoPoint2(uL, uR, v)``.

Motion between keyframes is given on the body (``base_link``) frame, with a 6x6 covariance in
GTSAM's ``Pose3`` tangent order ``[rx, ry, rz, tx, ty, tz]`` (rad, m), for a right perturbation
``T_prev_curr = T_est @ Exp(xi)``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import numpy.typing as npt

__all__ = ['OBSERVATION_DTYPE', 'Keyframe', 'empty_observations', 'StereoRig']

FloatArray = npt.NDArray[np.float64]

#: One stereo observation of a landmark at a keyframe (rectified left image, pixels; stamp in ns).
OBSERVATION_DTYPE = np.dtype(
    [
        ('landmark_id', np.int64),
        ('keyframe_id', np.int64),
        ('u_left_px', np.float64),
        ('u_right_px', np.float64),
        ('v_px', np.float64),
        ('stamp_ns', np.int64),
    ]
)


def empty_observations() -> np.ndarray:
    """A zero-length observation array of :data:`OBSERVATION_DTYPE`."""
    return np.zeros(0, dtype=OBSERVATION_DTYPE)


@dataclasses.dataclass(frozen=True)
class StereoRig:
    """The rectified stereo calibration and the camera-to-body extrinsic the backend needs.

    ``fx, fy, skew, cx, cy`` in pixels (left rectified P), ``baseline_m`` in metres (positive),
    ``T_base_cam``: the pose of the left optical frame in ``base_link`` (4x4).
    """

    fx: float
    fy: float
    skew: float
    cx: float
    cy: float
    baseline_m: float
    T_base_cam: FloatArray


@dataclasses.dataclass(frozen=True, eq=False)
class Keyframe:
    """One keyframe of the frontend.

    - ``keyframe_id``: increasing integer, never reused in a run;
    - ``stamp_ns``: the left image's stamp;
    - ``T_odom_base``: the frontend's pose estimate of the body (4x4);
    - ``T_prev_curr``: body motion from the previous keyframe to this one (4x4), ``None`` for the
      first keyframe and after a frontend reset (then nothing links it to the previous one);
    - ``motion_covariance``: 6x6 covariance of ``T_prev_curr`` (GTSAM order, see module doc),
      ``None`` exactly when ``T_prev_curr`` is;
    - ``observations``: :data:`OBSERVATION_DTYPE` array, one row per landmark seen here with a
      valid stereo match, every row carrying this keyframe's id and stamp;
    - ``reset``: the frontend re-initialised at this keyframe (tracking was lost, or the stamps
      went backwards): landmarks of earlier keyframes are not seen again.
    """

    keyframe_id: int
    stamp_ns: int
    T_odom_base: FloatArray
    T_prev_curr: FloatArray | None
    motion_covariance: FloatArray | None
    observations: np.ndarray
    reset: bool = False

    def __post_init__(self) -> None:
        if (self.T_prev_curr is None) != (self.motion_covariance is None):
            raise ValueError('Keyframe: T_prev_curr and motion_covariance must both be given or both None')
        if self.observations.dtype != OBSERVATION_DTYPE:
            raise ValueError(f'Keyframe: observations dtype {self.observations.dtype} != OBSERVATION_DTYPE')
