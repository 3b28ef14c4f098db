"""A known stereo rig and rendered views of a chessboard (core/synth_board) for calibration tests.

VGA plumb-bob lenses, 0.12 m baseline, the right camera turned by (0.3, -0.5, 0.2) deg; a 9x6
chessboard of 0.03 m squares at 0.35-0.7 m, sensor noise (2 grey levels) and 0.6 px blur.
"""

import numpy as np

from mvg_ros.core.lie import exp_so3, make_pose
from mvg_ros.core.synth_board import BoardRenderer
from mvg_ros.core.targets import Board

W, H = 640, 480
K_LEFT = np.array([[500.0, 0.0, 322.0], [0.0, 501.0, 238.0], [0.0, 0.0, 1.0]])
D_LEFT = np.array([-0.25, 0.08, 0.0005, -0.0008, -0.01])
K_RIGHT = np.array([[505.0, 0.0, 316.0], [0.0, 504.0, 242.0], [0.0, 0.0, 1.0]])
D_RIGHT = np.array([-0.22, 0.06, -0.0004, 0.0006, 0.0])
BASELINE = 0.12
R_RIGHT = exp_so3(np.radians([0.3, -0.5, 0.2]))  # the right camera's orientation in the left frame
T_RIGHT_LEFT = make_pose(R_RIGHT.T, -R_RIGHT.T @ np.array([BASELINE, 0.0, 0.0]))
BOARD = Board('chessboard', 9, 6, 0.03)


def renderers() -> tuple[BoardRenderer, BoardRenderer]:
    """The left and right cameras of the rig."""
    return BoardRenderer(BOARD, K_LEFT, D_LEFT, W, H), BoardRenderer(BOARD, K_RIGHT, D_RIGHT, W, H)


def render_pair(T_left_board: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The (left, right) raw grey images of the board at ``T_left_board``."""
    left, right = renderers()
    return (left.render(T_left_board, rng, noise=2.0, blur_px=0.6),
            right.render(T_RIGHT_LEFT @ T_left_board, rng, noise=2.0, blur_px=0.6))


def calibration_views(n: int, seed: int = 7) -> tuple[list[tuple[np.ndarray, np.ndarray]], list[np.ndarray]]:
    """``n`` (left, right) pairs of the board in varied poses, and the poses (left camera)."""
    rng = np.random.default_rng(seed)
    pairs, poses = [], []
    for _ in range(n):
        rot = exp_so3(rng.uniform(-0.5, 0.5, 3) * [1.0, 1.0, 0.4])
        T = make_pose(rot, [rng.uniform(-0.18, 0.02), rng.uniform(-0.12, 0.0), rng.uniform(0.35, 0.7)])
        pairs.append(render_pair(T, rng))
        poses.append(T)
    return pairs, poses
