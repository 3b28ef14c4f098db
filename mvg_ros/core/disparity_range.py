"""Disparities outside the matcher's search range, from ground truth or from sparse feature matches.

A block matcher searches ``min_disparity .. min_disparity + disparity_range - 1`` px; a pixel whose
true disparity lies outside cannot be matched, and nothing in the output says so: it is missing
or, worse, wrong. :func:`gt_range_warning` checks a ground-truth disparity map (``mvg-ros
eval-stereo``); :func:`observed_range_warning` measures the disparities of a pair directly with
sparse left-right matches (corners searched along their row by normalised cross-correlation,
checked back right to left), which reach beyond any search range (the disparity node runs it on its
first pair and every 100th).
Pure numpy + OpenCV.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import numpy.typing as npt

__all__ = ['range_needed', 'gt_range_warning', 'observed_disparities', 'observed_range_warning']


def range_needed(lowest_px: float, highest_px: float, min_disparity: int) -> tuple[int, int]:
    """(min_disparity, disparity_range) covering ``lowest_px .. highest_px`` (range: k x 16, >= 32)."""
    low = min(min_disparity, math.floor(lowest_px))
    span = math.ceil(highest_px) - low + 1
    return low, max(32, 16 * math.ceil(span / 16))


def _text(what: str, low: float, high: float, beyond_pct: float, min_d: int, rng: int) -> str:
    new_min, new_range = range_needed(low, high, min_d)
    fix = f'disparity_range >= {new_range}' + (f' with min_disparity {new_min}' if new_min != min_d else '')
    return (
        f'{what} run from {low:.1f} to {high:.1f} px, outside the search range {min_d}..{min_d + rng - 1} px '
        f'(min_disparity {min_d}, disparity_range {rng}) for {beyond_pct:.1f} % of them: those pixels '
        f'cannot be matched; {fix} covers them'
    )


def gt_range_warning(
    disparity_px: npt.NDArray[np.floating],
    mask: npt.NDArray[np.bool_],
    min_disparity: int,
    disparity_range: int,
) -> str | None:
    """One line if ground-truth disparities (finite, in ``mask``) leave the search range; else None."""
    d = disparity_px[mask & np.isfinite(disparity_px)]
    if d.size == 0:
        return None
    beyond = (d < min_disparity) | (d > min_disparity + disparity_range - 1)
    if not beyond.any():
        return None
    pct = 100.0 * float(beyond.mean())
    return _text(
        'ground-truth disparities', float(d.min()), float(d.max()), pct, min_disparity, disparity_range
    )


def observed_disparities(
    left_gray: npt.NDArray[np.uint8],
    right_gray: npt.NDArray[np.uint8],
    max_corners: int = 200,
    max_search_px: int = 512,
    half: int = 6,
) -> npt.NDArray[np.float64]:
    """Disparities (x_left - x_right, px) of left corners found along their row of the right image.

    Each corner's (2 half + 1)^2 patch is searched (normalised cross-correlation) over
    ``-max_search_px/8 .. max_search_px`` px of disparity; a match is kept when it is distinct
    (score >= 0.8, next peak 2 px away at least 0.1 lower) and the right patch found back at the
    same left column (within 1 px). Integer-pixel disparities: enough to see a search range left.
    """
    h, w = left_gray.shape[:2]
    pts = cv2.goodFeaturesToTrack(left_gray, max_corners, 0.01, 10, blockSize=7)
    if pts is None or len(pts) == 0:
        return np.zeros(0)
    out: list[float] = []
    neg = max_search_px // 8
    for x_f, y_f in np.asarray(pts).reshape(-1, 2):
        x, y = round(float(x_f)), round(float(y_f))
        if not (half <= y < h - half and half <= x < w - half):
            continue
        patch = left_gray[y - half : y + half + 1, x - half : x + half + 1]
        lo, hi = max(0, x - max_search_px - half), min(w, x + neg + half + 1)
        strip = right_gray[y - half : y + half + 1, lo:hi]
        xr = _best(patch, strip)
        if xr is None:
            continue
        xr_full = lo + xr + half  # column of the match centre in the right image
        back_lo, back_hi = max(0, xr_full - neg - half), min(w, xr_full + max_search_px + half + 1)
        back = _best(
            right_gray[y - half : y + half + 1, xr_full - half : xr_full + half + 1],
            left_gray[y - half : y + half + 1, back_lo:back_hi],
        )
        if back is None or abs(back_lo + back + half - x) > 1:
            continue
        out.append(float(x - xr_full))
    return np.asarray(out, dtype=np.float64)


def _best(patch: npt.NDArray[np.uint8], strip: npt.NDArray[np.uint8]) -> int | None:
    """Offset of the distinct best NCC match of ``patch`` in ``strip`` (one row of windows), or None."""
    if strip.shape[1] < patch.shape[1] or patch.shape != (patch.shape[0], patch.shape[0]):
        return None
    if float(patch.std()) < 2.0:
        return None
    scores = cv2.matchTemplate(strip, patch, cv2.TM_CCOEFF_NORMED).ravel()
    best = int(np.argmax(scores))
    if scores[best] < 0.8:
        return None
    rest = np.concatenate([scores[: max(0, best - 2)], scores[best + 3 :]])
    if rest.size and float(rest.max()) > scores[best] - 0.1:
        return None
    return best


def observed_range_warning(
    left_gray: npt.NDArray[np.uint8],
    right_gray: npt.NDArray[np.uint8],
    min_disparity: int,
    disparity_range: int,
    min_matches: int = 20,
    share: float = 0.05,
) -> str | None:
    """One line if more than ``share`` of the sparse matches lie outside the search range; else None."""
    d = observed_disparities(left_gray, right_gray)
    if d.size < min_matches:
        return None
    beyond = (d < min_disparity - 1.0) | (d > min_disparity + disparity_range)
    if beyond.mean() <= share:
        return None
    low, high = float(np.percentile(d, 1)), float(np.percentile(d, 99))
    what = f'observed disparities ({d.size} feature matches, 1st-99th percentile)'
    return _text(what, low, high, 100.0 * float(beyond.mean()), min_disparity, disparity_range)
