"""Disparity accuracy metrics on a mask (pure numpy); Middlebury's dense conventions.

Pixels of the mask without an estimate (NaN) count as bad for bad-N (dense evaluation, as the
Middlebury v2 table) and are left out of the end-point error; density says how many had one.
Pixels whose ground truth is unknown (NaN) are never evaluated.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import numpy.typing as npt

from mvg_ros.errors import ParameterError

__all__ = ['DisparityScores', 'bad_pixel_pct', 'end_point_error', 'density_pct', 'score_disparity']


class DisparityScores(NamedTuple):
    """Scores of one disparity map on one mask: percentages 0-100, EPE in pixels."""

    bad1_pct: float
    bad2_pct: float
    epe_px: float
    density_pct: float
    n_pixels: int


def _region(estimate_px: np.ndarray, truth_px: np.ndarray, mask: npt.ArrayLike | None) -> np.ndarray:
    """Boolean pixels to evaluate: inside the mask and with finite ground truth."""
    if estimate_px.shape != truth_px.shape:
        raise ParameterError(
            f'disparity {estimate_px.shape} and ground truth {truth_px.shape} differ in shape'
        )
    region = np.isfinite(truth_px)
    if mask is not None:
        m = np.asarray(mask)
        if m.shape != truth_px.shape:
            raise ParameterError(f'mask {m.shape} and ground truth {truth_px.shape} differ in shape')
        region &= m.astype(bool)
    return region


def _bad_pct_on(
    estimate_px: np.ndarray, truth_px: np.ndarray, region: np.ndarray, threshold_px: float
) -> float:
    n = int(region.sum())
    if n == 0:
        return float('nan')
    est, gt = estimate_px[region], truth_px[region]
    with np.errstate(invalid='ignore'):
        good = np.abs(est - gt) <= threshold_px  # False for NaN estimates
    return 100.0 * float(n - int(good.sum())) / n


def _epe_on(estimate_px: np.ndarray, truth_px: np.ndarray, region: np.ndarray) -> float:
    region = region & np.isfinite(estimate_px)
    if not region.any():
        return float('nan')
    return float(np.mean(np.abs(estimate_px[region].astype(np.float64) - truth_px[region])))


def _density_pct_on(estimate_px: np.ndarray, region: np.ndarray) -> float:
    n = int(region.sum())
    if n == 0:
        return float('nan')
    return 100.0 * float(np.isfinite(estimate_px[region]).sum()) / n


def bad_pixel_pct(
    estimate_px: np.ndarray,
    truth_px: np.ndarray,
    threshold_px: float = 1.0,
    mask: npt.ArrayLike | None = None,
) -> float:
    """% of evaluated pixels with |estimate - truth| > threshold_px or no estimate (NaN); NaN if none."""
    return _bad_pct_on(estimate_px, truth_px, _region(estimate_px, truth_px, mask), threshold_px)


def end_point_error(
    estimate_px: np.ndarray, truth_px: np.ndarray, mask: npt.ArrayLike | None = None
) -> float:
    """Mean |estimate - truth| in pixels over evaluated pixels that have an estimate; NaN if none."""
    return _epe_on(estimate_px, truth_px, _region(estimate_px, truth_px, mask))


def density_pct(estimate_px: np.ndarray, truth_px: np.ndarray, mask: npt.ArrayLike | None = None) -> float:
    """% of evaluated pixels that have an estimate (finite); NaN if none are evaluated."""
    return _density_pct_on(estimate_px, _region(estimate_px, truth_px, mask))


def score_disparity(
    estimate_px: np.ndarray, truth_px: np.ndarray, mask: npt.ArrayLike | None = None
) -> DisparityScores:
    """bad-1.0 %, bad-2.0 %, EPE px and density % of a disparity map on a mask (NaN = no estimate)."""
    region = _region(estimate_px, truth_px, mask)  # checked and built once for all four scores
    return DisparityScores(
        bad1_pct=_bad_pct_on(estimate_px, truth_px, region, 1.0),
        bad2_pct=_bad_pct_on(estimate_px, truth_px, region, 2.0),
        epe_px=_epe_on(estimate_px, truth_px, region),
        density_pct=_density_pct_on(estimate_px, region),
        n_pixels=int(region.sum()),
    )
