"""Planar calibration targets: detection, the target's model, its pose from one view or a stereo pair.

Pure numpy + OpenCV. A :class:`Board` is a chessboard or a ChArUco board described by its *inner*
corners (``cols`` x ``rows``, OpenCV's pattern size) and its square side (m); a ChArUco board has
``cols + 1`` x ``rows + 1`` squares and markers of ``marker_m``. Corners are numbered row by row
(``id = row * cols + col``); the model puts corner ``(col, row)`` at ``(col * s, row * s, 0)``.

- :func:`detect`: ``findChessboardCorners`` + ``cornerSubPix`` (window scaled to the squares),
  with ``findChessboardCornersSB`` when that finds nothing (it copes with more blur and uneven
  light; on rendered views with exact truth its corners were 0.04-0.07 px off where the former's
  were 0.025 px, and it took 120-400 ms where the former took 10); the ordering is made canonical
  (the first corner is the one nearer the image's top-left, so a stereo pair's two views number the
  corners alike). ChArUco: ``cv2.aruco.CharucoDetector`` (any subset of corners: a board partly
  out of view still gives its visible corners).
- :func:`pose_from_view`: IPPE (``solvePnPGeneric(SOLVEPNP_IPPE)``), which returns both planar
  solutions; the second one's reprojection error against the first's is the two-fold ambiguity
  (:attr:`TargetPose.ambiguity`: near 1, the two flips of the board fit alike), then the
  covariance from the reprojection Jacobian and the residual variance.
- :func:`pose_from_stereo`: the left view's pose refined on the corners of both views of a
  rectified pair (joint reprojection, Gauss-Newton), which also settles the ambiguity.

Poses are ``T_cam_target``: the target frame has its origin at the centre of the inner-corner
grid, x along the columns, z along the board's normal pointing away from the camera (y = z x x);
covariances are 6x6 in ROS order ``[x, y, z, roll, pitch, yaw]`` (m, rad) about the camera axes.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import cv2
import numpy as np
import numpy.typing as npt

from mvg_ros.core.lie import exp_so3, make_pose
from mvg_ros.errors import CalibrationError

__all__ = [
    'TARGETS',
    'Board',
    'Detection',
    'TargetPose',
    'detect',
    'pose_from_view',
    'pose_from_stereo',
]

TARGETS = ('chessboard', 'charuco')
F64 = npt.NDArray[np.float64]
_AMBIGUOUS = 0.7  # IPPE's second solution within this share of the first's error: the flip is not resolved
_FLIP = np.diag([1.0, -1.0, -1.0, 1.0])  # 180 deg about x: keeps x, turns y and z
_SUBPIX = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-4)


@dataclasses.dataclass(frozen=True)
class Board:
    """A planar target: ``target`` (chessboard | charuco), inner corners ``cols`` x ``rows``, square (m)."""

    target: str
    cols: int
    rows: int
    square_m: float
    marker_m: float = 0.0  # charuco only
    dictionary: str = 'DICT_5X5_100'  # charuco only: the ArUco dictionary of its markers

    def __post_init__(self) -> None:
        if self.target not in TARGETS:
            raise CalibrationError(f'target {self.target!r}: accepted {", ".join(TARGETS)}')
        sizes_ok = isinstance(self.cols, int) and isinstance(self.rows, int)
        if not (sizes_ok and self.cols >= 2 and self.rows >= 2):
            raise CalibrationError(f'board {self.cols}x{self.rows}: needs at least 2x2 inner corners')
        if not (math.isfinite(self.square_m) and self.square_m > 0):
            raise CalibrationError(f'square size {self.square_m!r} m: must be > 0')
        if self.target == 'charuco':
            if not (math.isfinite(self.marker_m) and 0 < self.marker_m < self.square_m):
                raise CalibrationError(
                    f'charuco marker size {self.marker_m!r} m: must be > 0 and smaller than the square '
                    f'({self.square_m} m)'
                )
            if not hasattr(cv2.aruco, self.dictionary):
                raise CalibrationError(f'ArUco dictionary {self.dictionary!r} is unknown to OpenCV')

    @property
    def size(self) -> int:
        """Number of inner corners."""
        return self.cols * self.rows

    def object_points(self) -> F64:
        """(cols * rows, 3) corner positions in the board frame (m), row by row."""
        j, i = np.divmod(np.arange(self.size), self.cols)
        return np.stack([i * self.square_m, j * self.square_m, np.zeros(self.size)], axis=1)

    @property
    def centre(self) -> F64:
        """The centre of the inner-corner grid in the board frame (m)."""
        return np.array([(self.cols - 1) * self.square_m / 2, (self.rows - 1) * self.square_m / 2, 0.0])

    def charuco_board(self) -> cv2.aruco.CharucoBoard:
        """OpenCV's CharucoBoard of ``cols + 1`` x ``rows + 1`` squares."""
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        squares = (self.cols + 1, self.rows + 1)
        return cv2.aruco.CharucoBoard(squares, self.square_m, self.marker_m, dictionary)


@dataclasses.dataclass(frozen=True)
class Detection:
    """Corners found in one image: ``uv`` (N, 2) pixels, ``ids`` (N,) their numbers on the board."""

    uv: npt.NDArray[np.float32]
    ids: npt.NDArray[np.intp]

    def __len__(self) -> int:
        return len(self.ids)


def _canonical(uv: npt.NDArray[np.float32], board: Board) -> npt.NDArray[np.float32]:
    """The chessboard corners in the order whose first corner is nearer the image's top-left."""
    grid = uv.reshape(board.rows, board.cols, 2)
    first, last = grid[0, 0], grid[-1, -1]
    if first.sum() > last.sum():  # the detector numbered from the other end: turn the grid 180 deg
        grid = grid[::-1, ::-1]
    return np.ascontiguousarray(grid.reshape(-1, 2))


def detect(gray: npt.NDArray[np.uint8], board: Board) -> Detection | None:
    """The board's corners in a grey image, or None when it is not found."""
    if board.target == 'chessboard':
        pattern = (board.cols, board.rows)
        found, corners = cv2.findChessboardCorners(
            gray, pattern, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        )
        if found and corners is not None:
            uv = np.asarray(corners, np.float32).reshape(-1, 2)
            # refine within 0.4 of the nearest corner spacing (a window over two squares is biased)
            grid = uv.reshape(board.rows, board.cols, 2)
            spacing = float(np.min(np.linalg.norm(np.diff(grid, axis=1), axis=2)))
            half = int(np.clip(0.4 * spacing, 2, 6))
            refined = cv2.cornerSubPix(gray, uv.reshape(-1, 1, 2), (half, half), (-1, -1), _SUBPIX)
            uv = np.asarray(refined, np.float32).reshape(-1, 2)
        else:  # the sector-based detector copes with more blur and uneven light
            flags = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE
            found, corners = cv2.findChessboardCornersSB(gray, pattern, flags=flags)
            if not found or corners is None:
                return None
            uv = np.asarray(corners, np.float32).reshape(-1, 2)
        return Detection(_canonical(uv, board), np.arange(board.size, dtype=np.intp))
    detector = cv2.aruco.CharucoDetector(board.charuco_board())
    corners, ids, _, _ = detector.detectBoard(gray)
    if ids is None or len(ids) < 4:
        return None
    found_ids: npt.NDArray[np.intp] = np.asarray(ids).reshape(-1).astype(np.intp)
    order = np.argsort(found_ids)
    return Detection(np.asarray(corners, np.float32).reshape(-1, 2)[order], found_ids[order])


@dataclasses.dataclass(frozen=True)
class TargetPose:
    """A target's pose.

    ``T_cam_target`` (4x4, see the module doc), its 6x6 ``covariance`` (ROS order), ``rms_px`` of the
    corners' reprojection, ``ambiguity`` (IPPE's better solution's error over the other's; near 1 the
    two flips fit alike), ``ambiguous`` (not resolved), ``corners`` used.
    """

    T_cam_target: F64
    covariance: F64
    rms_px: float
    ambiguity: float
    ambiguous: bool
    corners: int


def _target_frame(T_cam_board: F64, board: Board) -> F64:
    """The board's frame moved to the grid centre and turned so that z points away from the camera."""
    T = T_cam_board @ make_pose(np.eye(3), board.centre)
    if float(T[:3, 2] @ T[:3, 3]) < 0:  # z towards the camera
        T = T @ _FLIP
    return T


def _project(T: F64, X: F64, K: F64, D: F64 | None) -> F64:
    rvec, _ = cv2.Rodrigues(T[:3, :3])
    uv, _ = cv2.projectPoints(X.reshape(-1, 1, 3), rvec, T[:3, 3], K, D)
    return np.asarray(uv, np.float64).reshape(-1, 2)


def _perturbed(T: F64, xi: F64) -> F64:
    """``xi = [v, w]``: translation added, rotation applied about the camera axes (ROS covariance order)."""
    return make_pose(exp_so3(xi[3:]) @ T[:3, :3], T[:3, 3] + xi[:3])


def _jacobian(residual: Callable[[F64], F64], T: F64, eps: float = 1e-6) -> F64:
    r0 = residual(T)
    cols = []
    for k in range(6):
        xi = np.zeros(6)
        xi[k] = eps
        cols.append((residual(_perturbed(T, xi)) - r0) / eps)
    return np.stack(cols, axis=1)


def _covariance(J: F64, r: F64) -> tuple[F64, float]:
    dof = max(len(r) - 6, 1)
    var = max(float(r @ r) / dof, 1e-6)
    try:
        cov = np.linalg.inv(J.T @ J) * var
    except np.linalg.LinAlgError:
        cov = np.eye(6) * 1e6
    return 0.5 * (cov + cov.T), math.sqrt(float(r @ r) / max(len(r) // 2, 1))


def pose_from_view(
    det: Detection, board: Board, K: npt.ArrayLike, D: npt.ArrayLike | None = None
) -> TargetPose | None:
    """The target's pose from one view (IPPE; see the module doc), or None with fewer than 4 corners."""
    if len(det) < 4:
        return None
    K = np.asarray(K, np.float64)
    Dm = None if D is None else np.asarray(D, np.float64).reshape(-1)
    X = board.object_points()[det.ids]
    n, rvecs, tvecs, errors = cv2.solvePnPGeneric(
        X, det.uv.astype(np.float64), K, Dm, flags=cv2.SOLVEPNP_IPPE
    )
    if not n:
        return None
    errs = np.asarray(errors, np.float64).reshape(-1)
    R, _ = cv2.Rodrigues(rvecs[0])
    T_board = make_pose(R, np.asarray(tvecs[0]).reshape(3))
    ambiguity = float(errs[0] / errs[1]) if len(errs) > 1 and errs[1] > 0 else 0.0
    return _with_covariance(T_board, board, [(K, Dm, det)], ambiguity, ambiguity > _AMBIGUOUS)


def _with_covariance(
    T_board: F64,
    board: Board,
    views: list[tuple[F64, F64 | None, Detection]] | list[tuple[F64, F64 | None, Detection, float]],
    ambiguity: float,
    ambiguous: bool,
) -> TargetPose:
    T = _target_frame(T_board, board)
    T_target_board = np.linalg.inv(T) @ T_board
    X = board.object_points()

    def residual(T_ct: F64) -> F64:
        out = []
        for K, D, d, *shift in views:
            T_view = T_ct @ T_target_board
            if shift and shift[0]:  # the right camera of a rectified pair: the left one moved by the baseline
                T_view = make_pose(np.eye(3), [-shift[0], 0.0, 0.0]) @ T_view
            out.append((_project(T_view, X[d.ids], K, D) - d.uv).reshape(-1))
        return np.concatenate(out)

    r = residual(T)
    cov, rms = _covariance(_jacobian(residual, T), r)
    return TargetPose(T, cov, rms, ambiguity, ambiguous, int(sum(len(v[2]) for v in views)))


def pose_from_stereo(
    left: Detection,
    right: Detection,
    board: Board,
    K: npt.ArrayLike,
    baseline_m: float,
    iterations: int = 10,
) -> TargetPose | None:
    """The target's pose from a rectified pair (left intrinsics ``K``, ``baseline_m``), or None.

    Starts from the better of IPPE's two left-view solutions *on both views* (so the flip is
    settled) and refines on the corners of both images (Gauss-Newton on the reprojection).
    """
    K = np.asarray(K, np.float64)
    if len(left) < 4 or len(right) < 4:
        return None
    X = board.object_points()
    n, rvecs, tvecs, _ = cv2.solvePnPGeneric(X[left.ids], left.uv.astype(np.float64), K, None,
                                             flags=cv2.SOLVEPNP_IPPE)
    if not n:
        return None
    shift = make_pose(np.eye(3), [-float(baseline_m), 0.0, 0.0])

    def residual(T: F64) -> F64:
        rl = _project(T, X[left.ids], K, None) - left.uv
        rr = _project(shift @ T, X[right.ids], K, None) - right.uv
        return np.concatenate([rl.reshape(-1), rr.reshape(-1)])

    candidates = [
        make_pose(cv2.Rodrigues(rv)[0], np.asarray(tv).reshape(3))
        for rv, tv in zip(rvecs, tvecs, strict=True)
    ]
    errors = sorted((float(np.sqrt(np.mean(residual(T) ** 2))), k) for k, T in enumerate(candidates))
    T = candidates[errors[0][1]]
    ambiguity = errors[0][0] / errors[1][0] if len(errors) > 1 and errors[1][0] > 0 else 0.0
    for _ in range(iterations):
        r = residual(T)
        J = _jacobian(residual, T)
        try:
            step = np.asarray(-np.linalg.solve(J.T @ J + 1e-9 * np.eye(6), J.T @ r), np.float64)
        except np.linalg.LinAlgError:
            break
        T = _perturbed(T, step)
        if float(np.abs(step).max()) < 1e-9:
            break
    views: list[tuple[F64, F64 | None, Detection, float]] = [
        (K, None, left, 0.0), (K, None, right, float(baseline_m))
    ]
    return _with_covariance(T, board, views, ambiguity, ambiguity > _AMBIGUOUS)
