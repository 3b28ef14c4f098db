"""Middlebury v2 stereo scenes (tsukuba, venus, teddy, cones layout) as arrays (pure: numpy + OpenCV).

A scene folder holds ``imL.png``, ``imR.png`` (colour), ``groundtruth.png`` (left-view disparity
times a scale, 0 = unknown), the masks ``nonocc.png``, ``all.png`` (nonzero = inside) and
``disc.png`` (255 = near a discontinuity), and ``info.txt`` (line 1: the scale). Several PNGs are
palette images, so every single-channel PNG is read with ``cv2.IMREAD_GRAYSCALE``.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np
import numpy.typing as npt

from mvg_ros.core.datasets import read_image
from mvg_ros.errors import DatasetError

__all__ = ['MiddleburyScene', 'load_scene', 'find_scenes', 'MASKS']

#: mask name -> file name; disc keeps only its 255 pixels
MASKS = {'nonocc': 'nonocc.png', 'all': 'all.png', 'disc': 'disc.png'}


class MiddleburyScene(NamedTuple):
    """One pair: colour images bgr8 (H,W,3), grey uint8 (cvtColor BGR2GRAY), GT disparity px (NaN unknown)."""

    name: str
    left_bgr: npt.NDArray[np.uint8]
    right_bgr: npt.NDArray[np.uint8]
    left_gray: npt.NDArray[np.uint8]
    right_gray: npt.NDArray[np.uint8]
    disparity_px: npt.NDArray[np.float32]
    masks: dict[str, npt.NDArray[np.bool_]]
    scale: float


def load_scene(scene_dir: str | Path) -> MiddleburyScene:
    """Load a Middlebury v2 scene folder; DatasetError naming the file if one is missing or bad."""
    d = Path(scene_dir)
    if not d.is_dir():
        raise DatasetError(f'Middlebury scene: {d} is not a directory')
    info = d / 'info.txt'
    if not info.is_file():
        raise DatasetError(f'Middlebury scene: missing file {info}')
    words = info.read_text().split()
    try:
        scale = float(words[0])
    except (IndexError, ValueError) as exc:
        raise DatasetError(
            f'Middlebury scene: {info} line 1 must be the disparity scale, got {words[:1]}'
        ) from exc
    if not scale > 0:
        raise DatasetError(f'Middlebury scene: {info} scale = {scale} must be > 0')
    left = read_image(d / 'imL.png', cv2.IMREAD_COLOR)
    right = read_image(d / 'imR.png', cv2.IMREAD_COLOR)
    if left.shape != right.shape:
        raise DatasetError(f'Middlebury scene: {d}: imL.png {left.shape} and imR.png {right.shape} differ')
    gt_raw = read_image(d / 'groundtruth.png', cv2.IMREAD_GRAYSCALE)
    shape = left.shape[:2]
    if gt_raw.shape != shape:
        raise DatasetError(f'Middlebury scene: {d / "groundtruth.png"} is {gt_raw.shape}, images are {shape}')
    gt = gt_raw.astype(np.float32) / np.float32(scale)
    gt[gt_raw == 0] = np.nan
    masks: dict[str, npt.NDArray[np.bool_]] = {}
    for name, file in MASKS.items():
        m = read_image(d / file, cv2.IMREAD_GRAYSCALE)
        if m.shape != shape:
            raise DatasetError(f'Middlebury scene: {d / file} is {m.shape}, images are {shape}')
        masks[name] = (m == 255) if name == 'disc' else (m > 0)
    return MiddleburyScene(
        name=d.name,
        left_bgr=left,
        right_bgr=right,
        left_gray=np.asarray(cv2.cvtColor(left, cv2.COLOR_BGR2GRAY), dtype=np.uint8),
        right_gray=np.asarray(cv2.cvtColor(right, cv2.COLOR_BGR2GRAY), dtype=np.uint8),
        disparity_px=gt,
        masks=masks,
        scale=scale,
    )


def find_scenes(root: str | Path) -> list[Path]:
    """Scene folders under `root` (sorted by the classic order, then by name); DatasetError if none."""
    r = Path(root)
    if not r.is_dir():
        raise DatasetError(f'Middlebury: {r} is not a directory')
    if (r / 'imL.png').is_file():
        return [r]
    scenes = [p for p in r.iterdir() if p.is_dir() and (p / 'imL.png').is_file()]
    if not scenes:
        raise DatasetError(f'Middlebury: no scene folder with imL.png under {r}')
    classic = ['tsukuba', 'venus', 'teddy', 'cones']
    return sorted(scenes, key=lambda p: (classic.index(p.name) if p.name in classic else 99, p.name))
