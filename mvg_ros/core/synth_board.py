"""Rendered views of a planar target with exact truth: calibration and target-pose tests and benchmarks.

:class:`BoardRenderer` draws a :class:`~mvg_ros.core.targets.Board` (a white margin of one square
around it, on a grey background) as seen by a pinhole camera with plumb-bob distortion
(``K``, ``D = [k1, k2, p1, p2, k3]``) at ``T_cam_board`` (board frame: corner (0, 0) at the origin,
the board in its z = 0 plane). Each pixel's ray is the undistorted direction of its centre
(``cv2.undistortPoints`` iterated to 1e-10), intersected with the board plane and looked up in a
texture of ``texels_per_square`` per square (bilinear, the texture blurred to the footprint of a
pixel so a distant board does not alias). Optional: Gaussian ``blur_px``, a ``light`` gradient
across the image (uneven lighting, +-share), sensor ``noise`` (grey levels). The true corners are
the distorted projections of the board's corners (:meth:`BoardRenderer.corners`).

:data:`CALIBRATION_RIG` (a :class:`StereoRig`) with :func:`calibration_poses`, and
:func:`landing_approach`, are the scenes of the calibration and target-pose tests and benchmarks.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import numpy.typing as npt

from mvg_ros.core.lie import exp_so3, make_pose
from mvg_ros.core.targets import Board

__all__ = ['BoardRenderer', 'StereoRig', 'CALIBRATION_RIG', 'calibration_poses', 'landing_approach']

F64 = npt.NDArray[np.float64]


@dataclasses.dataclass
class BoardRenderer:
    """Views of ``board`` through a camera ``K`` (3x3), ``D`` (5,), ``width`` x ``height`` px."""

    board: Board
    K: F64
    D: F64
    width: int
    height: int
    texels_per_square: int = 64
    background: float = 110.0

    def __post_init__(self) -> None:
        self.K = np.asarray(self.K, np.float64)
        self.D = np.asarray(self.D, np.float64).reshape(-1)
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64))
        pix = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)
        rays = cv2.undistortPoints(pix, self.K, self.D, R=np.eye(3), P=np.eye(3), criteria=criteria)
        rays = rays.reshape(-1, 2)
        self._rays = np.column_stack([rays, np.ones(len(rays))])  # z = 1 directions of every pixel
        self._texture = self._make_texture()

    def _make_texture(self) -> npt.NDArray[np.float32]:
        """The board with a one-square white margin; texel (0, 0) is the margin's corner."""
        b, t = self.board, self.texels_per_square
        squares_x, squares_y = b.cols + 1, b.rows + 1
        if b.target == 'charuco':
            inner = b.charuco_board().generateImage((squares_x * t, squares_y * t), marginSize=0)
        else:
            j, i = np.indices((squares_y, squares_x))
            cells = np.where((i + j) % 2 == 0, 0, 255).astype(np.uint8)
            inner = np.kron(cells, np.ones((t, t), np.uint8))
        tex = cv2.copyMakeBorder(inner, t, t, t, t, cv2.BORDER_CONSTANT, value=255)
        return tex.astype(np.float32)

    def corners(self, T_cam_board: F64) -> F64:
        """(cols * rows, 2) true pixel positions of the inner corners, row by row."""
        rvec, _ = cv2.Rodrigues(np.asarray(T_cam_board[:3, :3], np.float64))
        X = self.board.object_points().reshape(-1, 1, 3)
        uv, _ = cv2.projectPoints(X, rvec, np.asarray(T_cam_board[:3, 3], np.float64), self.K, self.D)
        return np.asarray(uv, np.float64).reshape(-1, 2)

    def render(
        self,
        T_cam_board: F64,
        rng: np.random.Generator | None = None,
        noise: float = 0.0,
        blur_px: float = 0.0,
        light: float = 0.0,
    ) -> npt.NDArray[np.uint8]:
        """The grey image (uint8, height x width) of the board at ``T_cam_board``."""
        R, t = T_cam_board[:3, :3], T_cam_board[:3, 3]
        normal = R[:, 2]
        with np.errstate(divide='ignore', invalid='ignore'):
            lam = float(normal @ t) / (self._rays @ normal)
        P = self._rays * lam[:, None]
        local = (P - t) @ R  # board coordinates of each pixel's hit (z ~ 0)
        s, tx = self.board.square_m, self.texels_per_square
        # inner corner (0, 0) sits one square into the board, which sits one square into the margin
        tex_u = (local[:, 0] / s + 2.0) * tx - 0.5
        tex_v = (local[:, 1] / s + 2.0) * tx - 0.5
        behind = ~(lam > 0)
        tex_u[behind] = tex_v[behind] = -1e6
        footprint = float(np.nanmedian(np.abs(np.diff(tex_u.reshape(self.height, self.width), axis=1))))
        tex = self._texture
        if np.isfinite(footprint) and footprint > 1.0:  # minified: pre-blur to the pixel's footprint
            tex = np.asarray(cv2.GaussianBlur(tex, (0, 0), 0.5 * footprint), np.float32)
        img = cv2.remap(
            tex, tex_u.reshape(self.height, self.width).astype(np.float32),
            tex_v.reshape(self.height, self.width).astype(np.float32), cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT, borderValue=self.background,
        ).astype(np.float32)
        if light:
            ramp = np.linspace(1.0 - light, 1.0 + light, self.width, dtype=np.float32)[None, :]
            img = img * ramp
        if blur_px:
            img = cv2.GaussianBlur(img, (0, 0), blur_px).astype(np.float32)
        if noise:
            gen = rng or np.random.default_rng(0)
            img = img + np.asarray(gen.normal(0.0, noise, img.shape), np.float32)
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)


@dataclasses.dataclass(frozen=True)
class StereoRig:
    """Two plumb-bob cameras; the right one at ``baseline_m`` along the left's x, turned by ``R_right``.

    ``R_right``: the right camera's orientation in the left camera's frame.
    """

    K_left: F64
    D_left: F64
    K_right: F64
    D_right: F64
    R_right: F64
    baseline_m: float
    width: int
    height: int

    @property
    def T_right_left(self) -> F64:
        """Left-camera coordinates -> right-camera coordinates."""
        return make_pose(self.R_right.T, -self.R_right.T @ np.array([self.baseline_m, 0.0, 0.0]))

    def renderers(self, board: Board) -> tuple[BoardRenderer, BoardRenderer]:
        """The left and right cameras."""
        return (BoardRenderer(board, self.K_left, self.D_left, self.width, self.height),
                BoardRenderer(board, self.K_right, self.D_right, self.width, self.height))


#: VGA plumb-bob lenses, 0.12 m baseline, the right camera turned by (0.3, -0.5, 0.2) deg.
CALIBRATION_RIG = StereoRig(
    K_left=np.array([[500.0, 0.0, 322.0], [0.0, 501.0, 238.0], [0.0, 0.0, 1.0]]),
    D_left=np.array([-0.25, 0.08, 0.0005, -0.0008, -0.01]),
    K_right=np.array([[505.0, 0.0, 316.0], [0.0, 504.0, 242.0], [0.0, 0.0, 1.0]]),
    D_right=np.array([-0.22, 0.06, -0.0004, 0.0006, 0.0]),
    R_right=exp_so3(np.radians([0.3, -0.5, 0.2])),
    baseline_m=0.12,
    width=640,
    height=480,
)


def calibration_poses(n: int, rng: np.random.Generator) -> list[F64]:
    """``n`` varied board poses (T_left_board) at 0.35-0.7 m, turned up to 0.5 rad about x and y.

    Made for a 9x6 board of 0.03 m squares seen by :data:`CALIBRATION_RIG`.
    """
    poses = []
    for _ in range(n):
        rot = exp_so3(rng.uniform(-0.5, 0.5, 3) * [1.0, 1.0, 0.4])
        t = [rng.uniform(-0.18, 0.02), rng.uniform(-0.12, 0.0), rng.uniform(0.35, 0.7)]
        poses.append(make_pose(rot, t))
    return poses


def landing_approach(board: Board, n: int) -> list[tuple[F64, F64]]:
    """``n`` frames of a descent onto ``board`` from 8 m to 1 m: (T_cam_board, grid centre in the camera, m).

    The camera looks down at the pad, drifting sideways (up to 0.4 m) and turning (up to 17 deg
    about its axis, 7 deg of tilt) on the way.
    """
    frames = []
    for k in range(n):
        s = k / max(n - 1, 1)
        centre = np.array([0.4 * (1 - s) * np.sin(5 * s), 0.25 * (1 - s) * np.cos(4 * s), 8.0 - 7.0 * s])
        R = exp_so3(np.array([0.12 * np.sin(3 * s), 0.1 * np.cos(2 * s), 0.3 * s]))
        frames.append((make_pose(R, centre - R @ board.centre), centre))
    return frames
