"""Stereo calibration from views of a planar target (numpy + OpenCV), with the checks a report needs.

:func:`calibrate_stereo` takes the :class:`~mvg_ros.core.targets.Detection` of every left and right
image (None where the target was not found) and:

1. calibrates each camera alone (``cv2.calibrateCamera``; ``plumb_bob``, or ``rational_polynomial``
   for wide lenses), drops the views whose reprojection RMS is an outlier (beyond
   ``median + 3 x 1.4826 x MAD``, 2 x the median and the median + 0.2 px) and calibrates again
   without them;
2. calibrates the pair on the views both cameras kept, corners common to both
   (``cv2.stereoCalibrateExtended`` started from the mono intrinsics and refining them), drops and
   recalibrates the same way on the stereo per-view errors;
3. rectifies (``cv2.stereoRectify``, alpha 0): ``R1, R2, P1, P2`` (``P2[0, 3] = -fx * baseline``).

:meth:`StereoCalibration.checks` gives what judges a calibration without trusting it: the row
difference of the corners rectified with the result (0 for a perfect one) and the epipolar error
of the undistorted corners against a fundamental matrix from the normalised 8-point algorithm
(``cv2.findFundamentalMat(FM_8POINT)``, an estimate independent of the calibration's model).
:func:`camera_info_yaml` writes what ROS camera drivers load (camera_calibration_parsers' format).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from mvg_ros.core.targets import Board, Detection
from mvg_ros.errors import CalibrationError

__all__ = ['MODELS', 'CameraCalibration', 'StereoCalibration', 'calibrate_stereo', 'camera_info_yaml']

F64 = npt.NDArray[np.float64]
MODELS = {'plumb_bob': 0, 'rational_polynomial': cv2.CALIB_RATIONAL_MODEL}
MIN_VIEWS = 5
_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-9)


@dataclasses.dataclass(frozen=True)
class CameraCalibration:
    """One camera: ``K`` (3x3), ``D`` (distortion coefficients of ``model``), ``size`` (width, height)."""

    K: F64
    D: F64
    size: tuple[int, int]
    model: str
    rms_px: float


@dataclasses.dataclass(frozen=True)
class StereoCalibration:
    """A calibrated pair: ``R``, ``T`` take left-camera points to the right camera (``X_r = R X_l + T``).

    ``R1``, ``R2``, ``P1``, ``P2``: rectification rotations and projections. ``used``: indices of
    the views of the final stereo calibration; ``rejected``: index -> why; ``view_errors``: index ->
    (left, right) RMS px of the final calibration (used views); ``mono_errors``: index -> (left RMS
    or nan, right RMS or nan) of the mono calibrations.
    """

    left: CameraCalibration
    right: CameraCalibration
    R: F64
    T: F64
    rms_px: float
    R1: F64
    R2: F64
    P1: F64
    P2: F64
    used: tuple[int, ...]
    rejected: dict[int, str]
    view_errors: dict[int, tuple[float, float]]
    mono_errors: dict[int, tuple[float, float]]

    @property
    def baseline_m(self) -> float:
        """Distance between the optical centres (m)."""
        return float(np.linalg.norm(self.T))

    def rectify_points(self, uv: npt.ArrayLike, side: str) -> F64:
        """Raw pixels of one camera -> rectified pixels (N, 2)."""
        cam, R, P = (self.left, self.R1, self.P1) if side == 'left' else (self.right, self.R2, self.P2)
        pts = np.asarray(uv, np.float64).reshape(-1, 1, 2)
        return np.asarray(cv2.undistortPoints(pts, cam.K, cam.D, R=R, P=P), np.float64).reshape(-1, 2)

    def checks(self, views: Sequence[tuple[Detection | None, Detection | None]]) -> dict[str, Any]:
        """Rectified row errors and epipolar errors (px) over the corners of the used views."""
        rows, pts_l, pts_r = [], [], []
        for i in self.used:
            left, right = views[i]
            assert left is not None and right is not None
            ids, il, ir = np.intersect1d(left.ids, right.ids, return_indices=True)
            rl = self.rectify_points(left.uv[il], 'left')
            rr = self.rectify_points(right.uv[ir], 'right')
            rows.append(np.abs(rl[:, 1] - rr[:, 1]))
            pts_l.append(_undistorted(left.uv[il], self.left))
            pts_r.append(_undistorted(right.uv[ir], self.right))
        row_err = np.concatenate(rows)
        a, b = np.concatenate(pts_l), np.concatenate(pts_r)
        F, _ = cv2.findFundamentalMat(a, b, cv2.FM_8POINT)
        lines = cv2.computeCorrespondEpilines(a.reshape(-1, 1, 2), 1, F).reshape(-1, 3)
        epi = np.abs(np.sum(lines[:, :2] * b, axis=1) + lines[:, 2]) / np.linalg.norm(lines[:, :2], axis=1)
        return {'rect_row_err_px': row_err, 'epipolar_err_px': epi, 'F': F}


def _undistorted(uv: npt.ArrayLike, cam: CameraCalibration) -> F64:
    pts = np.asarray(uv, np.float64).reshape(-1, 1, 2)
    return np.asarray(cv2.undistortPoints(pts, cam.K, cam.D, P=cam.K), np.float64).reshape(-1, 2)


def _outliers(errors: dict[int, float]) -> set[int]:
    """Views whose RMS is beyond median + 3 robust sigmas, 2 x the median and the median + 0.2 px."""
    if len(errors) < MIN_VIEWS:
        return set()
    values = np.array(list(errors.values()))
    med = float(np.median(values))
    mad = 1.4826 * float(np.median(np.abs(values - med)))
    limit = max(med + 3.0 * mad, 2.0 * med, med + 0.2)
    return {i for i, e in errors.items() if e > limit}


def _mono(
    detections: dict[int, Detection], board: Board, size: tuple[int, int], model: str
) -> tuple[CameraCalibration, dict[int, float]]:
    X = board.object_points().astype(np.float32)
    keys = sorted(detections)
    obj = [X[detections[i].ids] for i in keys]
    img = [detections[i].uv.reshape(-1, 1, 2).astype(np.float32) for i in keys]
    rms, K, D, _, _, _, _, per_view = cv2.calibrateCameraExtended(
        obj, img, size, np.eye(3), np.zeros(14), flags=MODELS[model], criteria=_CRITERIA
    )
    errors = {i: float(e) for i, e in zip(keys, np.asarray(per_view).reshape(-1), strict=True)}
    return CameraCalibration(np.asarray(K, np.float64), np.asarray(D, np.float64).reshape(-1), size, model,
                             float(rms)), errors


def calibrate_stereo(
    views: Sequence[tuple[Detection | None, Detection | None]],
    board: Board,
    size: tuple[int, int],
    model: str = 'plumb_bob',
) -> StereoCalibration:
    """Calibrate a pair from per-view detections (see the module doc); CalibrationError when it cannot."""
    if model not in MODELS:
        raise CalibrationError(f'distortion model {model!r}: accepted {", ".join(MODELS)}')
    rejected: dict[int, str] = {}
    cams: list[CameraCalibration] = []
    mono_errors: dict[int, list[float]] = {i: [float('nan'), float('nan')] for i in range(len(views))}
    kept: list[set[int]] = []
    for side in (0, 1):
        found: dict[int, Detection] = {}
        for i, v in enumerate(views):
            d = v[side]
            if d is not None and len(d) >= 6:
                found[i] = d
        if len(found) < MIN_VIEWS:
            raise CalibrationError(
                f'{("left", "right")[side]} camera: the target was found in {len(found)} view(s), '
                f'calibration needs at least {MIN_VIEWS}'
            )
        cam, errors = _mono(found, board, size, model)
        bad = _outliers(errors)
        for i in bad:
            rejected[i] = f'{("left", "right")[side]} reprojection RMS {errors[i]:.2f} px is an outlier'
        if bad:
            cam, errors = _mono({i: d for i, d in found.items() if i not in bad}, board, size, model)
        for i, e in errors.items():
            mono_errors[i][side] = e
        cams.append(cam)
        kept.append(set(errors))
    both = sorted(kept[0] & kept[1])
    for i, view in enumerate(views):
        if i in both or i in rejected:
            continue
        missing = [side for side, d in zip(('left', 'right'), view, strict=True) if d is None or len(d) < 6]
        rejected[i] = f'no target found in the {" and ".join(missing)} image'
    result = _stereo(views, both, board, size, cams, model)
    bad = _outliers({i: max(e) for i, e in result[-1].items()})
    for i in bad:
        rejected[i] = f'stereo reprojection RMS {max(result[-1][i]):.2f} px is an outlier'
    if bad:
        both = [i for i in both if i not in bad]
        result = _stereo(views, both, board, size, cams, model)
    if len(both) < MIN_VIEWS:
        raise CalibrationError(
            f'the target was found in both images of {len(both)} usable view(s); stereo calibration '
            f'needs at least {MIN_VIEWS}'
        )
    left, right, R, T, rms, view_errors = result
    R1, R2, P1, P2, _, _, _ = cv2.stereoRectify(
        left.K, left.D, right.K, right.D, size, R, T.reshape(3, 1), alpha=0
    )
    return StereoCalibration(
        left, right, R, T, rms, np.asarray(R1), np.asarray(R2), np.asarray(P1), np.asarray(P2), tuple(both),
        rejected, view_errors, {i: (e[0], e[1]) for i, e in mono_errors.items()},
    )


def _stereo(
    views: Sequence[tuple[Detection | None, Detection | None]],
    used: Sequence[int],
    board: Board,
    size: tuple[int, int],
    cams: list[CameraCalibration],
    model: str,
) -> tuple[CameraCalibration, CameraCalibration, F64, F64, float, dict[int, tuple[float, float]]]:
    X = board.object_points().astype(np.float32)
    obj, img_l, img_r = [], [], []
    for i in used:
        det_l, det_r = views[i]
        assert det_l is not None and det_r is not None
        ids, il, ir = np.intersect1d(det_l.ids, det_r.ids, return_indices=True)
        obj.append(X[ids])
        img_l.append(det_l.uv[il].reshape(-1, 1, 2).astype(np.float32))
        img_r.append(det_r.uv[ir].reshape(-1, 1, 2).astype(np.float32))
    flags = cv2.CALIB_USE_INTRINSIC_GUESS | MODELS[model]
    rms, K1, D1, K2, D2, R, T, _, _, _, _, per_view = cv2.stereoCalibrateExtended(
        obj, img_l, img_r, cams[0].K.copy(), cams[0].D.copy(), cams[1].K.copy(), cams[1].D.copy(), size,
        np.eye(3), np.zeros((3, 1)), flags=flags, criteria=_CRITERIA,
    )
    pv = np.asarray(per_view, np.float64).reshape(-1, 2)
    errors = {i: (float(pv[k, 0]), float(pv[k, 1])) for k, i in enumerate(used)}
    left = dataclasses.replace(cams[0], K=np.asarray(K1, np.float64), D=np.asarray(D1, np.float64).ravel())
    right = dataclasses.replace(cams[1], K=np.asarray(K2, np.float64), D=np.asarray(D2, np.float64).ravel())
    return left, right, np.asarray(R, np.float64), np.asarray(T, np.float64).reshape(3), float(rms), errors


def camera_info_yaml(cal: StereoCalibration, side: str, camera_name: str | None = None) -> dict[str, Any]:
    """The camera_calibration_parsers YAML of one camera of the pair (``side``: left | right)."""
    cam, R, P = (cal.left, cal.R1, cal.P1) if side == 'left' else (cal.right, cal.R2, cal.P2)

    def matrix(m: npt.ArrayLike, rows: int, cols: int) -> dict[str, Any]:
        return {'rows': rows, 'cols': cols, 'data': [float(v) for v in np.asarray(m, np.float64).reshape(-1)]}

    return {
        'image_width': int(cam.size[0]),
        'image_height': int(cam.size[1]),
        'camera_name': camera_name or side,
        'camera_matrix': matrix(cam.K, 3, 3),
        'distortion_model': cam.model,
        'distortion_coefficients': matrix(cam.D, 1, len(cam.D)),
        'rectification_matrix': matrix(R, 3, 3),
        'projection_matrix': matrix(P, 3, 4),
    }
