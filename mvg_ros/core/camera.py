"""Pinhole camera and stereo-pair models from calibration (sensor_msgs/CameraInfo semantics); pure.

Conventions follow sensor_msgs/CameraInfo and image_geometry: ``K`` is the raw camera's intrinsic
matrix, ``D`` its distortion, ``R`` the rectifying rotation and ``P`` the 3x4 projection of the
rectified camera. For the right camera of a rectified pair ``P[0,3] = -fx * baseline_m``. Pixels
are (u right, v down); camera frames are optical (z forward, x right, y down). Lengths in metres.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from mvg_ros.errors import CalibrationError
from mvg_ros.topics import LEFT_FRAME, RIGHT_FRAME

__all__ = ['CameraModel', 'StereoCameraModel', 'DISTORTION_MODELS', 'R_BODY_OPTICAL']

FloatArray = npt.NDArray[np.float64]
Map = npt.NDArray[np.float32]
Maps = tuple[Map, Map, Map, Map]

#: Rotation taking camera optical axes (z forward, x right, y down) to REP-103 body axes (x forward,
#: y left, z up): x_body = z_opt, y_body = -x_opt, z_body = -y_opt.
R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
R_BODY_OPTICAL.setflags(write=False)

#: distortion_model -> accepted lengths of D (cv2 semantics; equidistant is cv2.fisheye's k1..k4)
DISTORTION_MODELS: dict[str, tuple[int, ...]] = {
    'plumb_bob': (4, 5, 8, 12, 14),
    'rational_polynomial': (8, 12, 14),
    'equidistant': (4,),
}

# Relative tolerance when comparing intrinsics of the two rectified projections.
_REL_TOL = 1e-6


def _matrix(name: str, value: Any, shape: tuple[int, ...], owner: str) -> FloatArray:
    """`value` as a read-only float64 array of `shape` (flat input accepted); CalibrationError otherwise."""
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f'{owner}: {name} is not numeric: {value!r}') from exc
    size = int(np.prod(shape))
    if arr.size != size:
        raise CalibrationError(f'{owner}: {name} has {arr.size} values (shape {arr.shape}), expected {shape}')
    arr = arr.reshape(shape)
    bad = np.argwhere(~np.isfinite(arr))
    if bad.size:
        idx = tuple(int(i) for i in bad[0])
        raise CalibrationError(f'{owner}: {name}{list(idx)} = {arr[idx]} is not finite')
    arr.setflags(write=False)
    return arr


@dataclasses.dataclass(frozen=True, eq=False)
class CameraModel:
    """One camera as in sensor_msgs/CameraInfo: K (3,3), D (n,), R (3,3), P (3,4); sizes in pixels.

    Arrays are stored as read-only float64 copies (flat 9/12-element inputs are reshaped).
    Construction raises CalibrationError naming the field and value for NaN/inf, a width or height
    <= 0, fx or fy <= 0 (in K or P), wrong shapes, or an unknown distortion model with non-zero D.
    """

    width: int
    height: int
    K: FloatArray
    D: FloatArray
    R: FloatArray
    P: FloatArray
    distortion_model: str = 'plumb_bob'
    frame_id: str = ''
    _maps: Any = dataclasses.field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        owner = f'camera {self.frame_id!r}' if self.frame_id else 'camera'
        for name in ('width', 'height'):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
                raise CalibrationError(f'{owner}: {name} = {value!r} must be a positive integer')
            object.__setattr__(self, name, int(value))
        object.__setattr__(self, 'K', _matrix('K', self.K, (3, 3), owner))
        object.__setattr__(self, 'R', _matrix('R', self.R, (3, 3), owner))
        object.__setattr__(self, 'P', _matrix('P', self.P, (3, 4), owner))
        try:
            d = np.array(self.D, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise CalibrationError(f'{owner}: D is not numeric: {self.D!r}') from exc
        object.__setattr__(self, 'D', _matrix('D', d, (d.size,), owner))
        for name, mat in (('K', self.K), ('P', self.P)):
            for label, idx in (('fx', (0, 0)), ('fy', (1, 1))):
                if mat[idx] <= 0:
                    raise CalibrationError(
                        f'{owner}: {name}[{idx[0]},{idx[1]}] ({label}) = {mat[idx]} must be > 0'
                    )
        if np.any(self.D != 0):
            lengths = DISTORTION_MODELS.get(self.distortion_model)
            if lengths is None:
                raise CalibrationError(
                    f'{owner}: distortion_model = {self.distortion_model!r} is not supported '
                    f'(accepted: {", ".join(DISTORTION_MODELS)})'
                )
            if self.D.size not in lengths:
                raise CalibrationError(
                    f'{owner}: D has {self.D.size} values, distortion_model {self.distortion_model!r} '
                    f'takes {" or ".join(map(str, lengths))}'
                )

    def _key(self) -> tuple[Any, ...]:
        return (
            self.width, self.height, self.K.tobytes(), self.D.tobytes(), self.R.tobytes(), self.P.tobytes(),
            self.distortion_model, self.frame_id,
        )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, CameraModel):
            return NotImplemented
        return self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())

    @property
    def fx(self) -> float:
        """Focal length in pixels along u of the rectified camera (P[0,0])."""
        return float(self.P[0, 0])

    @property
    def fy(self) -> float:
        """Focal length in pixels along v of the rectified camera (P[1,1])."""
        return float(self.P[1, 1])

    @property
    def cx(self) -> float:
        """Principal point u in pixels of the rectified camera (P[0,2])."""
        return float(self.P[0, 2])

    @property
    def cy(self) -> float:
        """Principal point v in pixels of the rectified camera (P[1,2])."""
        return float(self.P[1, 2])

    @property
    def Tx_m(self) -> float:  # noqa: N802 - name of the CameraInfo convention
        """-P[0,3] / P[0,0] in metres: 0 for the left camera, the baseline for the right camera."""
        return float(-self.P[0, 3] / self.P[0, 0])

    @property
    def is_rectified(self) -> bool:
        """True when D is all zero and R is the identity (images need no remapping)."""
        return bool(np.all(self.D == 0) and np.allclose(self.R, np.eye(3), rtol=0, atol=1e-12))

    def rectification_maps(self) -> tuple[Map, Map]:
        """(map_x, map_y) float32 (H,W) for cv2.remap from raw to rectified pixels; cached.

        CalibrationError when OpenCV cannot build them (a singular R or new camera matrix).
        """
        cached = self._maps
        if cached is None:
            size = (self.width, self.height)
            if self.distortion_model == 'equidistant':
                make: Any = cv2.fisheye.initUndistortRectifyMap
            else:
                make = cv2.initUndistortRectifyMap
            try:
                cached = make(self.K, self.D, self.R, self.P, size, cv2.CV_32FC1)
            except cv2.error as exc:  # e.g. a singular R or P: a camera_info that cannot rectify
                owner = f'camera {self.frame_id!r}' if self.frame_id else 'camera'
                reason = ' '.join(str(exc).split()).split(' error: ')[-1]
                raise CalibrationError(f'{owner}: no rectification maps from K, D, R, P: {reason}') from exc
            for m in cached:
                m.setflags(write=False)
            object.__setattr__(self, '_maps', cached)
        return cached[0], cached[1]


@dataclasses.dataclass(frozen=True)
class StereoCameraModel:
    """A stereo pair; the left camera is the reference (its optical frame is the pair's frame)."""

    left: CameraModel
    right: CameraModel

    @property
    def fx(self) -> float:
        """Rectified focal length u in pixels (left P)."""
        return self.left.fx

    @property
    def fy(self) -> float:
        """Rectified focal length v in pixels (left P)."""
        return self.left.fy

    @property
    def cx(self) -> float:
        """Rectified principal point u in pixels (left P)."""
        return self.left.cx

    @property
    def cy(self) -> float:
        """Rectified principal point v in pixels (left P)."""
        return self.left.cy

    @property
    def baseline_m(self) -> float:
        """Baseline in metres, -right.P[0,3] / right.P[0,0] (positive for a valid pair)."""
        return self.right.Tx_m

    @property
    def width(self) -> int:
        """Left image width in pixels."""
        return self.left.width

    @property
    def height(self) -> int:
        """Left image height in pixels."""
        return self.left.height

    @property
    def is_rectified(self) -> bool:
        """True when both cameras have zero distortion and identity R."""
        return self.left.is_rectified and self.right.is_rectified

    @property
    def delta_cx(self) -> float:
        """Left cx - right cx in pixels (0 unless the rectification shifted principal points)."""
        return self.left.cx - self.right.cx

    @property
    def Q(self) -> FloatArray:  # noqa: N802 - the reprojection matrix's usual name
        """4x4 reprojection matrix (image_geometry's): Q @ [u, v, d, 1] ~ [X, Y, Z, 1], left optical frame."""
        tx = -self.baseline_m
        q = np.zeros((4, 4))
        q[0, 0] = self.fy * tx
        q[0, 3] = -self.fy * self.cx * tx
        q[1, 1] = self.fx * tx
        q[1, 3] = -self.fx * self.cy * tx
        q[2, 3] = self.fx * self.fy * tx
        q[3, 2] = -self.fy
        q[3, 3] = self.fy * self.delta_cx
        return q

    def depth_from_disparity(self, disparity_px: npt.ArrayLike) -> FloatArray:
        """depth_m = fx * baseline_m / (disparity_px - delta_cx); NaN where not finite or <= 0 after shift."""
        d = np.asarray(disparity_px, dtype=np.float64) - self.delta_cx
        with np.errstate(divide='ignore', invalid='ignore'):
            depth = np.where(np.isfinite(d) & (d > 0), self.fx * self.baseline_m / d, np.nan)
        return depth

    def disparity_from_depth(self, depth_m: npt.ArrayLike) -> FloatArray:
        """disparity_px = fx * baseline_m / depth_m + delta_cx; NaN where depth is non-finite or <= 0."""
        z = np.asarray(depth_m, dtype=np.float64)
        with np.errstate(divide='ignore', invalid='ignore'):
            return np.where(np.isfinite(z) & (z > 0), self.fx * self.baseline_m / z + self.delta_cx, np.nan)

    def calibration_problems(
        self, left_image_frame: str | None = None, right_image_frame: str | None = None
    ) -> list[str]:
        """Why this pair cannot be matched, one string per problem with the values; [] when fine.

        Checks: zero or negative baseline, left P[0,3] != 0, left/right size mismatch, fx/fy/cy of
        the two projections differing, frame ids inconsistent (one camera with a frame id and the
        other without, or, when given, an image header frame id differing from its camera_info).
        """
        problems: list[str] = []
        left, right = self.left, self.right
        b = self.baseline_m
        if b == 0:
            problems.append(f'zero baseline: right P[0,3] = {right.P[0, 3]} (fx = {right.fx}) gives 0 m')
        elif b < 0:
            problems.append(
                f'negative baseline {b:.6g} m: right P[0,3] = {right.P[0, 3]} must be -fx * baseline '
                f'(< 0); are left and right swapped?'
            )
        if abs(left.P[0, 3]) > 1e-9 * left.fx:
            problems.append(f'left P[0,3] = {left.P[0, 3]} must be 0 (the left camera is the reference)')
        if (left.width, left.height) != (right.width, right.height):
            problems.append(
                f'size mismatch: left {left.width}x{left.height} != right {right.width}x{right.height}'
            )
        for name in ('fx', 'fy', 'cy'):
            lv, rv = getattr(left, name), getattr(right, name)
            if not math.isclose(lv, rv, rel_tol=_REL_TOL, abs_tol=1e-9):
                problems.append(f'{name} differs between the projections: left P {lv} != right P {rv}')
        if bool(left.frame_id) != bool(right.frame_id):
            problems.append(
                f'frame_id mismatch: left {left.frame_id!r}, right {right.frame_id!r} (one is empty)'
            )
        for side, cam, image_frame in (('left', left, left_image_frame), ('right', right, right_image_frame)):
            if image_frame is not None and image_frame != cam.frame_id:
                problems.append(
                    f'frame_id mismatch: {side} image {image_frame!r} != {side} camera_info {cam.frame_id!r}'
                )
        return problems

    def rectification_maps(self) -> Maps:
        """(map1x, map1y, map2x, map2y) float32 (H,W) for cv2.remap of left and right raw images; cached."""
        return (*self.left.rectification_maps(), *self.right.rectification_maps())

    @classmethod
    def from_rectified(
        cls,
        width: int,
        height: int,
        fx: float,
        cx: float,
        cy: float,
        baseline_m: float,
        fy: float | None = None,
        left_frame: str = LEFT_FRAME,
        right_frame: str = RIGHT_FRAME,
    ) -> StereoCameraModel:
        """An ideal rectified pair: D = 0 (plumb_bob), R = I, right P[0,3] = -fx * baseline_m."""
        fy = fx if fy is None else fy
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        P_left = np.hstack([K, np.zeros((3, 1))])
        P_right = P_left.copy()
        P_right[0, 3] = -fx * baseline_m
        D = np.zeros(5)
        R = np.eye(3)
        return cls(
            CameraModel(width, height, K, D, R, P_left, 'plumb_bob', left_frame),
            CameraModel(width, height, K, D, R, P_right, 'plumb_bob', right_frame),
        )
