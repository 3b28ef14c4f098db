"""Rendered views of a 9x6 chessboard of 0.03 m squares by CALIBRATION_RIG (core/synth_board).

VGA plumb-bob lenses, 0.12 m baseline, the right camera turned by (0.3, -0.5, 0.2) deg; the board
at 0.35-0.7 m, sensor noise (2 grey levels) and 0.6 px blur.
"""

import functools

import numpy as np

from mvg_ros.core.synth_board import CALIBRATION_RIG as RIG
from mvg_ros.core.synth_board import BoardRenderer, calibration_poses
from mvg_ros.core.targets import Board

BOARD = Board('chessboard', 9, 6, 0.03)


@functools.cache
def renderers() -> tuple[BoardRenderer, BoardRenderer]:
    """The rig's left and right cameras looking at BOARD."""
    return RIG.renderers(BOARD)


def render_pair(T_left_board: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The (left, right) raw grey images of the board at ``T_left_board``."""
    left, right = renderers()
    return (left.render(T_left_board, rng, noise=2.0, blur_px=0.6),
            right.render(RIG.T_right_left @ T_left_board, rng, noise=2.0, blur_px=0.6))


def calibration_views(n: int, seed: int = 7) -> tuple[list[tuple[np.ndarray, np.ndarray]], list[np.ndarray]]:
    """``n`` (left, right) pairs of the board in varied poses, and the poses (left camera)."""
    rng = np.random.default_rng(seed)
    poses = calibration_poses(n, rng)
    return [render_pair(T, rng) for T in poses], poses
