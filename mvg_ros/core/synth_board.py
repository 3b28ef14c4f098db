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
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import numpy.typing as npt

from mvg_ros.core.targets import Board

__all__ = ['BoardRenderer']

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
