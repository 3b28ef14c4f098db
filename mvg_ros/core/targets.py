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
    'StereoTargetTracker',
    'TrackedTarget',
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


def _subpix_half(uv: npt.ArrayLike, board: Board) -> int:
    """The half window of ``cornerSubPix`` for a full grid of corners ``uv`` (px): 0.4 of their spacing.

    A window reaching over two squares biases the corner.
    """
    grid = np.asarray(uv).reshape(board.rows, board.cols, 2)
    spacing = float(np.min(np.linalg.norm(np.diff(grid, axis=1), axis=2)))
    return int(np.clip(0.4 * spacing, 2, 6))


def _refine(gray: npt.NDArray[np.uint8], uv: npt.NDArray[np.float32], half: int) -> npt.NDArray[np.float32]:
    refined = cv2.cornerSubPix(gray, uv.reshape(-1, 1, 2).copy(), (half, half), (-1, -1), _SUBPIX)
    return np.asarray(refined, np.float32).reshape(-1, 2)


def detect(
    gray: npt.NDArray[np.uint8],
    board: Board,
    roi: tuple[int, int, int, int] | None = None,
    thorough: bool = True,
) -> Detection | None:
    """The board's corners in a grey image, or None when it is not found.

    ``roi`` ``(x0, y0, x1, y1)`` (px, clipped to the image) searches that part only; the corners
    are in full-image pixels. An image (or roi) under 320 px on its longer side is searched at
    twice its size (a distant board's squares of a few pixels are found there) and the corners
    refined at the original size. ``thorough`` (calibration): the classic detector without its
    quick rejection, then the sector-based one in its exhaustive mode (a miss costs 0.1-3 s on
    VGA); otherwise (frame-rate use) the quick rejection, then the plain sector-based detector
    (a miss costs 45-130 ms on a whole VGA image, a few ms in a roi).
    """
    x0, y0 = 0, 0
    if roi is not None:
        h, w = gray.shape[:2]
        x0, y0 = max(int(roi[0]), 0), max(int(roi[1]), 0)
        x1, y1 = min(int(roi[2]), w), min(int(roi[3]), h)
        if x1 - x0 < 16 or y1 - y0 < 16:
            return None
        gray = gray[y0:y1, x0:x1]
    offset = np.array([x0, y0], np.float32)
    scale = 2 if max(gray.shape[:2]) < 320 else 1
    search = cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_LINEAR) if scale > 1 else gray
    if board.target == 'chessboard':
        pattern = (board.cols, board.rows)
        flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        if not thorough and roi is None:
            flags |= cv2.CALIB_CB_FAST_CHECK
        found, corners = cv2.findChessboardCorners(search, pattern, flags=flags)
        if found and corners is not None:
            uv = ((np.asarray(corners, np.float32).reshape(-1, 2) + 0.5) / scale - 0.5).astype(np.float32)
            uv = _refine(gray, uv, _subpix_half(uv, board))
        else:  # the sector-based detector copes with more blur and uneven light
            flags = cv2.CALIB_CB_NORMALIZE_IMAGE | (cv2.CALIB_CB_EXHAUSTIVE if thorough else 0)
            found, corners = cv2.findChessboardCornersSB(search, pattern, flags=flags)
            if not found or corners is None:
                return None
            uv = ((np.asarray(corners, np.float32).reshape(-1, 2) + 0.5) / scale - 0.5).astype(np.float32)
        return Detection(_canonical(uv + offset, board), np.arange(board.size, dtype=np.intp))
    detector = cv2.aruco.CharucoDetector(board.charuco_board())
    corners, ids, _, _ = detector.detectBoard(search)
    if ids is None or len(ids) < 4:
        return None
    found_ids: npt.NDArray[np.intp] = np.asarray(ids).reshape(-1).astype(np.intp)
    order = np.argsort(found_ids)
    found_uv = (np.asarray(corners, np.float32).reshape(-1, 2)[order] + 0.5) / scale - 0.5 + offset
    return Detection(found_uv.astype(np.float32), found_ids[order])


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


def _project(T: F64, X: F64, K: F64, shift_m: float = 0.0) -> F64:
    """Pinhole pixels (N, 2) of points ``X`` (N, 3) at ``T``, seen from a camera ``shift_m`` along x."""
    P = X @ T[:3, :3].T + T[:3, 3]
    P[:, 0] -= shift_m
    return np.column_stack([K[0, 0] * P[:, 0] / P[:, 2] + K[0, 2], K[1, 1] * P[:, 1] / P[:, 2] + K[1, 2]])


def _residual_jacobian(T: F64, X: F64, K: F64, views: list[tuple[Detection, float]]) -> tuple[F64, F64]:
    """Stacked reprojection residuals (px) of ``views`` and their Jacobian (2N, 6).

    ``views``: (corners, camera shift along x in m); the Jacobian is for the perturbation
    ``[v, w]`` of :func:`_perturbed`.
    """
    rs, js = [], []
    for det, shift_m in views:
        Q = X[det.ids] @ T[:3, :3].T  # rotated points; the pose's rotation perturbs these
        P = Q + T[:3, 3]
        P[:, 0] -= shift_m
        x, y, z = P[:, 0], P[:, 1], P[:, 2]
        fx, fy = K[0, 0], K[1, 1]
        rs.append(np.column_stack([fx * x / z + K[0, 2], fy * y / z + K[1, 2]]) - det.uv.astype(np.float64))
        du = np.column_stack([fx / z, np.zeros_like(z), -fx * x / z**2])  # d pixel / d point
        dv = np.column_stack([np.zeros_like(z), fy / z, -fy * y / z**2])
        # d point / d w = -[Q]x : (N, 3, 3)
        skew = np.zeros((len(Q), 3, 3))
        skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -Q[:, 2], Q[:, 1], -Q[:, 0]
        skew -= skew.transpose(0, 2, 1)
        dw = -skew
        J = np.empty((len(Q), 2, 6))
        J[:, 0, :3], J[:, 1, :3] = du, dv
        J[:, 0, 3:] = np.einsum('nk,nkj->nj', du, dw)
        J[:, 1, 3:] = np.einsum('nk,nkj->nj', dv, dw)
        js.append(J.reshape(-1, 6))
    return np.asarray(np.concatenate(rs).reshape(-1), np.float64), np.concatenate(js)


def _perturbed(T: F64, xi: F64) -> F64:
    """``xi = [v, w]``: translation added, rotation applied about the camera axes (ROS covariance order)."""
    return make_pose(exp_so3(xi[3:]) @ T[:3, :3], T[:3, 3] + xi[:3])


def _in_target_frame(T_board: F64, board: Board) -> tuple[F64, F64]:
    """``T_cam_target`` of an OpenCV board pose and the board's corners in the target frame (m)."""
    T = _target_frame(T_board, board)
    T_target_board = np.linalg.inv(T) @ T_board
    X = board.object_points() @ T_target_board[:3, :3].T + T_target_board[:3, 3]
    return T, X


def _refine_pose(
    T: F64, X: F64, K: F64, views: list[tuple[Detection, float]], iterations: int
) -> tuple[F64, F64, F64]:
    """Gauss-Newton on the reprojection: the pose, its residuals and Jacobian there."""
    r, J = _residual_jacobian(T, X, K, views)
    for _ in range(iterations):
        try:
            step = np.asarray(-np.linalg.solve(J.T @ J + 1e-9 * np.eye(6), J.T @ r), np.float64)
        except np.linalg.LinAlgError:
            break
        T = _perturbed(T, step)
        r, J = _residual_jacobian(T, X, K, views)
        if float(np.abs(step).max()) < 1e-8:
            break
    return T, r, J


def _result(T: F64, r: F64, J: F64, ambiguity: float) -> TargetPose:
    """The pose with its covariance from the Jacobian and the residual variance."""
    dof = max(len(r) - 6, 1)
    var = max(float(r @ r) / dof, 1e-6)
    try:
        cov = np.linalg.inv(J.T @ J) * var
    except np.linalg.LinAlgError:
        cov = np.eye(6) * 1e6
    rms = math.sqrt(float(r @ r) / max(len(r) // 2, 1))
    return TargetPose(T, 0.5 * (cov + cov.T), rms, ambiguity, ambiguity > _AMBIGUOUS, len(r) // 2)


def _ippe(det: Detection, board: Board, K: F64) -> list[tuple[F64, float]]:
    """IPPE's board poses (OpenCV's board frame) with their reprojection errors, best first."""
    n, rvecs, tvecs, errors = cv2.solvePnPGeneric(
        board.object_points()[det.ids], det.uv.astype(np.float64), K, None, flags=cv2.SOLVEPNP_IPPE
    )
    errs = np.asarray(errors, np.float64).reshape(-1) if n else np.zeros(0)
    return [
        (make_pose(cv2.Rodrigues(rvecs[k])[0], np.asarray(tvecs[k]).reshape(3)), float(errs[k]))
        for k in range(int(n))
    ]


def pose_from_view(
    det: Detection, board: Board, K: npt.ArrayLike, D: npt.ArrayLike | None = None, iterations: int = 5
) -> TargetPose | None:
    """The target's pose from one view (IPPE, then refined), or None with fewer than 4 corners.

    With distortion ``D`` the corners are undistorted to the pinhole ``K`` first.
    """
    if len(det) < 4:
        return None
    K = np.asarray(K, np.float64)
    if D is not None and np.any(np.asarray(D, np.float64)):
        ideal = cv2.undistortPoints(det.uv.reshape(-1, 1, 2).astype(np.float64), K,
                                    np.asarray(D, np.float64).reshape(-1), P=K)
        det = Detection(np.asarray(ideal, np.float32).reshape(-1, 2), det.ids)
    solutions = _ippe(det, board, K)
    if not solutions:
        return None
    errs = [e for _, e in solutions]
    ambiguity = errs[0] / errs[1] if len(errs) > 1 and errs[1] > 0 else 0.0
    T, X = _in_target_frame(solutions[0][0], board)
    return _result(*_refine_pose(T, X, K, [(det, 0.0)], iterations), ambiguity)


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
    settled; :attr:`TargetPose.ambiguity` is then the better's error over the other's on both)
    and refines on the corners of both images (Gauss-Newton on the reprojection).
    """
    K = np.asarray(K, np.float64)
    if len(left) < 4 or len(right) < 4:
        return None
    views = [(left, 0.0), (right, float(baseline_m))]
    starts = []
    for T_board, _ in _ippe(left, board, K):
        T, X = _in_target_frame(T_board, board)
        r, _ = _residual_jacobian(T, X, K, views)
        starts.append((float(np.sqrt(np.mean(r**2))), T, X))
    if not starts:
        return None
    starts.sort(key=lambda c: c[0])
    ambiguity = starts[0][0] / starts[1][0] if len(starts) > 1 and starts[1][0] > 0 else 0.0
    _, T, X = starts[0]
    return _result(*_refine_pose(T, X, K, views, iterations), ambiguity)


@dataclasses.dataclass(frozen=True)
class TrackedTarget:
    """One pair's result: ``pose`` (None when not found), the corners of each view, ``search``.

    ``search``: ``near_last`` (the left view searched near the last corners), ``whole`` (the whole
    left image), ``none`` (no target); ``right_predicted``: corners of the right view found by
    prediction from the left view, not by a search of it.
    """

    pose: TargetPose | None
    left: Detection | None
    right: Detection | None
    search: str
    right_predicted: bool


@dataclasses.dataclass
class StereoTargetTracker:
    """Poses of a target in a rectified pair, frame after frame (left intrinsics ``K``, ``baseline_m``).

    The left view is searched near the last frame's corners (their box grown by ``margin`` of its
    size on each side), the whole image when that fails; the right view is not searched: its
    corners are predicted from the left view's pose (each left corner moved by its disparity) and
    refined by ``cornerSubPix``, corners that moved more than ``max_refine_px`` dropped (where the
    left view leaves IPPE's two solutions alike, both are tried and the one whose corners moved
    least kept; a wrong prediction can land on a neighbouring corner and move little). Where fewer
    than half the corners survive, or the pair's reprojection RMS exceeds ``max_stereo_rms_px``,
    the right view is searched instead. The pose is :func:`pose_from_stereo` of the two views
    (the left view's alone when the right one has no target). ``thorough`` adds the slow sector-based detector
    to whole-image searches. ``delta_cx``: left cx - right cx of the rectified pair (px; the right
    camera shares the left's ``K`` otherwise).
    """

    board: Board
    K: F64
    baseline_m: float
    delta_cx: float = 0.0
    margin: float = 0.5
    max_refine_px: float = 1.5
    max_stereo_rms_px: float = 1.0
    thorough: bool = False
    _last: Detection | None = None

    def reset(self) -> None:
        """Forget the last corners (the next pair is searched whole)."""
        self._last = None

    def _roi(self, uv: npt.ArrayLike) -> tuple[int, int, int, int]:
        uv = np.asarray(uv)
        lo, hi = uv.min(axis=0), uv.max(axis=0)
        grow = self.margin * (hi - lo) + 8.0
        x0, y0 = lo - grow
        x1, y1 = hi + grow
        return int(x0), int(y0), int(x1) + 1, int(y1) + 1

    def _predict_right(self, gray: npt.NDArray[np.uint8], left: Detection) -> Detection | None:
        X = self.board.object_points()
        K = np.asarray(self.K, np.float64)
        best: tuple[float, npt.NDArray[np.float32], npt.NDArray[np.bool_]] | None = None
        solutions = _ippe(left, self.board, K)
        for T, err in solutions:
            if err > max(3.0 * solutions[0][1], solutions[0][1] + 0.3):  # a flip the left view rules out
                continue
            grid = _project(T, X, K, float(self.baseline_m)).astype(np.float32)
            grid[:, 0] -= self.delta_cx
            half = _subpix_half(grid, self.board)
            predicted = grid[left.ids]
            h, w = gray.shape[:2]
            inside = np.all((predicted >= half + 1) & (predicted < np.array([w, h]) - half - 1), axis=1)
            if inside.sum() < 4:
                continue
            refined = _refine(gray, predicted[inside], half)
            moved = np.linalg.norm(refined - predicted[inside], axis=1)
            keep = np.zeros(len(predicted), bool)
            keep[np.flatnonzero(inside)[moved <= self.max_refine_px]] = True
            uv = np.zeros_like(predicted)
            uv[inside] = refined
            score = float(np.median(moved))
            if best is None or score < best[0]:
                best = (score, uv, keep)
        if best is None or best[2].sum() < max(4, len(left) // 2):
            return None
        return Detection(np.ascontiguousarray(best[1][best[2]]), left.ids[best[2]])

    def update(self, left: npt.NDArray[np.uint8], right: npt.NDArray[np.uint8]) -> TrackedTarget:
        """The target in one rectified grey pair."""
        search = 'near_last'
        dl = None
        if self._last is not None:
            dl = detect(left, self.board, self._roi(self._last.uv), thorough=False)
        if dl is None:
            search = 'whole'
            dl = detect(left, self.board, thorough=self.thorough)
        if dl is None:
            self._last = None
            return TrackedTarget(None, None, None, 'none', False)
        self._last = dl
        dr = self._predict_right(right, dl)
        if dr is not None:
            pose = self._stereo_pose(dl, dr)
            if pose is not None and pose.rms_px <= self.max_stereo_rms_px:
                return TrackedTarget(pose, dl, dr, search, True)
        # the right view searched between the left corners and where they would be at 0.5 m
        shifted = dl.uv - np.array([self.K[0, 0] * self.baseline_m / 0.5 + self.delta_cx, 0.0])
        dr = detect(right, self.board, self._roi(np.vstack([dl.uv, shifted])), thorough=False)
        pose = self._stereo_pose(dl, dr) if dr is not None else None
        if pose is None:
            return TrackedTarget(pose_from_view(dl, self.board, self.K), dl, None, search, False)
        return TrackedTarget(pose, dl, dr, search, False)

    def _stereo_pose(self, left: Detection, right: Detection) -> TargetPose | None:
        """:func:`pose_from_stereo` with the right corners moved to the left camera's ``K``."""
        if len(np.intersect1d(left.ids, right.ids)) < 4:
            return None
        shifted = (right.uv + np.array([self.delta_cx, 0.0], np.float32)).astype(np.float32)
        return pose_from_stereo(left, Detection(shifted, right.ids), self.board, self.K, self.baseline_m)
