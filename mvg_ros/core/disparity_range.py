"""Disparities outside the matcher's search range: from ground truth, sparse matches or the dense result.

A block matcher searches ``min_disparity .. min_disparity + disparity_range - 1`` px; a pixel whose
true disparity lies outside cannot be matched, and nothing in the output says so: it is missing
or, worse, wrong. :func:`gt_range_warning` checks a ground-truth disparity map (``mvg-ros
eval-stereo``); :func:`observed_range` measures the disparities of a pair directly with
sparse left-right matches (corners searched along their row by normalised cross-correlation,
checked back right to left), which reach beyond any search range.

Sparse matches miss what the dense matcher needs most (near, slanted, weakly textured surfaces:
on a scene reaching 211 px their 1st-99th percentile advised ``disparity_range >= 112``), so the
disparity nodes also watch the dense result itself. :func:`saturated_share` is the share of the
textured valid dense disparities within :data:`SATURATION_BAND_PX` of the top of the search
range: pixels whose true disparity lies beyond pile up there (SGBM clamps them; BM where its
uniqueness check lets them through). Textureless pixels (sky, blank walls) are left out: their
costs are flat and land on the extremes whatever the range. :func:`probe_disparities` measures
how far the scene reaches, with a wide search on the pair at half resolution (a quarter of the
pixels, half the disparities, matched both ways); it also refutes a saturation that is the
matcher's artefact (:func:`confirms_saturation`). :func:`advise_range` turns it all into one
suggestion: the next multiple of 16 of :data:`MARGIN` x the highest credible disparity, at least
a :data:`STEP_UP` x step when all that is known is that the result is saturated (a lower bound,
said as such). :class:`RangeAutoParams` holds the disparity node's ``disparity_range_auto`` and
``disparity_range_max``. Pure numpy + OpenCV.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import numpy.typing as npt

from mvg_ros.core.params import spec
from mvg_ros.core.stereo import StereoMatcher, StereoParams
from mvg_ros.errors import ParameterError

__all__ = [
    'MARGIN',
    'STEP_UP',
    'SATURATED_SHARE',
    'SATURATION_BAND_PX',
    'RangeAutoParams',
    'ProbeResult',
    'RangeAdvice',
    'SparseRange',
    'range_needed',
    'suggest_range',
    'gt_range_warning',
    'observed_disparities',
    'observed_range',
    'textured',
    'saturated_share',
    'probe_disparities',
    'confirms_saturation',
    'advise_range',
]

#: suggested ranges cover MARGIN x the highest credible disparity seen
MARGIN = 1.25
#: when the result is saturated and nothing saw past the range: at least STEP_UP x the range
STEP_UP = 1.5
#: a result is saturated when this share of its textured valid disparities sits at the top ...
SATURATED_SHARE = 0.005
#: ... that is, within this many px of min_disparity + disparity_range - 1
SATURATION_BAND_PX = 1.5
#: textured: mean |horizontal Sobel 3x3| of the image smoothed (Gaussian, sigma 1 px) over 9x9
#: above this many grey levels (sensor noise of sigma 4 grey levels stays below it)
TEXTURE_MIN_GRADIENT = 6.0
#: the probe's highest credible disparity: this percentile of its textured valid disparities
PROBE_PERCENTILE = 99.5
#: the probe alone warns when this % of its textured valid disparities lie past the range ...
PROBE_BEYOND_PCT = 1.0
#: ... and a saturated dense result counts only if the probe sees at least this % past it (or
#: cannot tell): otherwise the pixels at the top are the matcher's artefacts (blank, repetitive)
PROBE_CONFIRM_PCT = 0.25
_PROBE_MIN_PIXELS = 200  # fewer textured valid probe pixels: the probe says nothing
_PROBE_SPECKLE_PX = 400  # the probe drops disparity regions smaller than this (half-resolution px)


@dataclasses.dataclass(frozen=True)
class RangeAutoParams:
    """The disparity node's automatic search range (``disparity_range`` is then the start value)."""

    disparity_range_auto: bool = spec(
        False,
        'Grow disparity_range automatically (multiples of 16, never shrinking) while the dense '
        'disparities saturate at the top of the search range; disparity_range is the start value; '
        'diagnostics show disparity_range_in_use',
    )
    disparity_range_max: int = spec(
        256,
        'Largest disparity_range disparity_range_auto grows to (pixels, multiple of 16; also at '
        'most the image width)',
        low=32,
        high=4096,
        step=16,
    )

    def __post_init__(self) -> None:
        if not isinstance(self.disparity_range_auto, (bool, np.bool_)):
            raise ParameterError(
                f'disparity_range_auto = {self.disparity_range_auto!r} must be true or false'
            )
        value = self.disparity_range_max
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise ParameterError(f'disparity_range_max = {value!r} must be an integer')
        if not 32 <= value <= 4096 or value % 16:
            raise ParameterError(f'disparity_range_max = {value} must be a multiple of 16 in [32, 4096]')
        object.__setattr__(self, 'disparity_range_auto', bool(self.disparity_range_auto))
        object.__setattr__(self, 'disparity_range_max', int(value))


def range_needed(lowest_px: float, highest_px: float, min_disparity: int) -> tuple[int, int]:
    """(min_disparity, disparity_range) covering ``lowest_px .. highest_px`` (range: k x 16, >= 32)."""
    low = min(min_disparity, math.floor(lowest_px))
    span = math.ceil(highest_px) - low + 1
    return low, max(32, 16 * math.ceil(span / 16))


def _with_margin(highest_px: float) -> float:
    """``highest_px`` plus the MARGIN share of it (at least 4 px)."""
    return highest_px + max((MARGIN - 1.0) * abs(highest_px), 4.0)


def suggest_range(
    highest_px: float,
    min_disparity: int,
    disparity_range: int,
    lower_bound: bool = False,
    lowest_px: float | None = None,
) -> tuple[int, int]:
    """(min_disparity, disparity_range) covering MARGIN x ``highest_px`` (and ``lowest_px`` if given).

    ``lower_bound``: ``highest_px`` is only where the evidence stops (a saturated result): the
    range is then also at least STEP_UP x ``disparity_range``.
    """
    low = min_disparity if lowest_px is None else lowest_px
    new_min, new_range = range_needed(low, _with_margin(highest_px), min_disparity)
    if lower_bound:
        new_range = max(new_range, 16 * math.ceil(STEP_UP * disparity_range / 16))
    return new_min, new_range


def _fix(new_min: int, new_range: int, min_d: int) -> str:
    return f'disparity_range >= {new_range}' + (f' with min_disparity {new_min}' if new_min != min_d else '')


def _text(
    what: str, low: float, high: float, beyond_pct: float, min_d: int, rng: int, margin: bool = False
) -> str:
    if margin:  # an estimate (sparse matches): MARGIN over what was seen
        new_min, new_range = suggest_range(high, min_d, rng, lowest_px=low)
        covers = f'covers them with a {_margin_text()}'
    else:  # ground truth: exact
        new_min, new_range = range_needed(low, high, min_d)
        covers = 'covers them'
    return (
        f'{what} run from {low:.1f} to {high:.1f} px, outside the search range {min_d}..{min_d + rng - 1} px '
        f'(min_disparity {min_d}, disparity_range {rng}) for {beyond_pct:.1f} % of them: those pixels '
        f'cannot be matched; {_fix(new_min, new_range, min_d)} {covers}'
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


@dataclasses.dataclass(frozen=True)
class SparseRange:
    """The sparse matches of one pair against a search range (see :func:`observed_range`)."""

    n_matches: int
    low_px: float  # 1st percentile
    high_px: float  # 99th percentile
    beyond_pct: float  # % of the matches outside the search range (1 px tolerance)
    text: str | None  # the warning when more than ``share`` of them are outside, else None


def observed_range(
    left_gray: npt.NDArray[np.uint8],
    right_gray: npt.NDArray[np.uint8],
    min_disparity: int,
    disparity_range: int,
    min_matches: int = 20,
    share: float = 0.05,
) -> SparseRange | None:
    """The pair's sparse matches against the search range; None with fewer than ``min_matches``."""
    d = observed_disparities(left_gray, right_gray)
    if d.size < min_matches:
        return None
    beyond = (d < min_disparity - 1.0) | (d > min_disparity + disparity_range)
    low, high = float(np.percentile(d, 1)), float(np.percentile(d, 99))
    pct = 100.0 * float(beyond.mean())
    text = None
    if beyond.mean() > share:
        what = f'observed disparities ({d.size} feature matches, 1st-99th percentile)'
        text = _text(what, low, high, pct, min_disparity, disparity_range, margin=True)
    return SparseRange(int(d.size), low, high, pct, text)


# ------------------------------------------------------------------ the dense result's saturation
def textured(
    gray: npt.NDArray[np.uint8], min_gradient: float = TEXTURE_MIN_GRADIENT
) -> npt.NDArray[np.bool_]:
    """Pixels with horizontal texture: mean |Sobel x| of the smoothed image over 9x9 > ``min_gradient``.

    The smoothing (Gaussian 5x5, sigma 1 px) keeps sensor noise on a blank surface (sky, a white
    wall), where a matcher's costs are flat and its disparities arbitrary, below the threshold.
    """
    smooth = cv2.GaussianBlur(gray, (5, 5), 1.0)
    gx = cv2.convertScaleAbs(cv2.Sobel(smooth, cv2.CV_16S, 1, 0, ksize=3))
    mask: npt.NDArray[np.bool_] = cv2.boxFilter(gx, cv2.CV_32F, (9, 9)) > min_gradient
    return mask


def saturated_share(
    left_gray: npt.NDArray[np.uint8],
    min_disparity: int,
    disparity_range: int,
    disparity_px: npt.NDArray[np.floating] | None = None,
    disparity_x16: npt.NDArray[np.int16] | None = None,
    band_px: float = SATURATION_BAND_PX,
) -> float:
    """Share (0-1) of the textured valid dense disparities within ``band_px`` of the top of the range.

    Give the disparity in pixels (NaN invalid) or OpenCV's int16 fixed point (1/16 px, invalid
    below ``min_disparity``). The texture mask is computed only when some pixel is at the top
    (most pairs: none, a comparison over the image).
    """
    top = min_disparity + disparity_range - 1 - band_px
    if disparity_x16 is not None:
        at_top = disparity_x16 >= math.ceil(16 * top)
    elif disparity_px is not None:
        with np.errstate(invalid='ignore'):
            at_top = disparity_px >= top
    else:
        raise TypeError('saturated_share needs disparity_px or disparity_x16')
    if not at_top.any():  # most pairs: the valid and texture masks are not needed
        return 0.0
    if disparity_x16 is not None:
        valid = disparity_x16 >= 16 * min_disparity
    else:
        valid = np.isfinite(np.asarray(disparity_px))
    tex = textured(left_gray)
    n = int(np.count_nonzero(valid & tex))
    return float(np.count_nonzero(at_top & tex)) / n if n else 0.0


@dataclasses.dataclass(frozen=True)
class ProbeResult:
    """What the wide half-resolution search saw (full-resolution pixels)."""

    highest_px: float | None  # PROBE_PERCENTILE of its textured valid disparities; None: too few
    reach_px: float  # the top of its own search range
    saturated: bool  # it saturated too: the scene reaches past reach_px, how far is unknown
    beyond_pct: float  # % of its textured valid disparities above the range checked (``top_px``)


def probe_disparities(
    left_gray: npt.NDArray[np.uint8],
    right_gray: npt.NDArray[np.uint8],
    min_disparity: int,
    reach_px: int,
    top_px: float,
    scale: int = 2,
) -> ProbeResult:
    """How far the pair's disparities reach: SGBM at 1/``scale`` resolution up to ``reach_px``.

    The pair is shrunk (area average) by ``scale``; SGBM (3-way, 5 px window, the accuracy
    preset's penalties, the full width matched, an explicit left-right check, regions under
    400 px dropped) searches ``min_disparity / scale`` up to ``reach_px / scale``. The highest
    credible disparity is the PROBE_PERCENTILE-th percentile of the textured valid ones, times
    ``scale``; ``beyond_pct`` counts those above ``top_px`` (the top of the search range being
    checked) by more than one half-resolution pixel. About 40 ms on a 640x480 pair up to 256 px.
    """
    size = (max(1, left_gray.shape[1] // scale), max(1, left_gray.shape[0] // scale))
    small_l: npt.NDArray[np.uint8] = np.asarray(
        cv2.resize(left_gray, size, interpolation=cv2.INTER_AREA), np.uint8
    )
    small_r: npt.NDArray[np.uint8] = np.asarray(
        cv2.resize(right_gray, size, interpolation=cv2.INTER_AREA), np.uint8
    )
    lo = math.floor(min_disparity / scale)
    n = max(32, 16 * math.ceil((reach_px / scale - lo + 1) / 16))
    params = StereoParams.for_preset(
        'accuracy',
        min_disparity=lo,
        disparity_range=n,
        lr_check=True,  # blank and repetitive areas give arbitrary, often far-reaching disparities
        speckle_size=_PROBE_SPECKLE_PX,
        fill_holes=False,
        edge_filter=False,
    )
    d = StereoMatcher(params).compute(small_l, small_r)
    v = d[np.isfinite(d) & textured(small_l)]
    reach = float(scale * params.max_disparity)
    if v.size < _PROBE_MIN_PIXELS:
        return ProbeResult(None, reach, False, 0.0)
    saturated = float(np.mean(v >= params.max_disparity - SATURATION_BAND_PX)) >= SATURATED_SHARE
    beyond = 100.0 * float(np.mean(v > (top_px + scale) / scale))
    highest = float(scale * np.percentile(v, PROBE_PERCENTILE))
    return ProbeResult(reach if saturated else highest, reach, saturated, beyond)


def confirms_saturation(probe: ProbeResult | None) -> bool:
    """False if the probe refutes a saturated dense result: it saw under PROBE_CONFIRM_PCT % past the range.

    No probe, or one with too few pixels, cannot tell (True); a saturated probe confirms.
    """
    if probe is None or probe.highest_px is None or probe.saturated:
        return True
    return probe.beyond_pct >= PROBE_CONFIRM_PCT


@dataclasses.dataclass(frozen=True)
class RangeAdvice:
    """A suggested search range and why (see :func:`advise_range`); ``text`` is the warning line."""

    min_disparity: int
    disparity_range: int
    highest_px: float | None  # highest credible disparity seen past the range (None: unknown)
    lower_bound: bool  # the scene reaches past highest_px (or the range), how far is unknown
    text: str


def _margin_text() -> str:
    return f'{round(100 * (MARGIN - 1))} % margin'


def advise_range(
    min_disparity: int,
    disparity_range: int,
    saturated_pct: float,
    saturated: bool,
    probe: ProbeResult | None = None,
    sparse: SparseRange | None = None,
) -> RangeAdvice | None:
    """One suggestion from the dense saturation, the probe and the sparse matches; None if all is well.

    Warns when ``saturated`` (the dense result; ``saturated_pct``: its share at the top, %) and
    the probe does not refute it (:func:`confirms_saturation`), when the probe sees
    PROBE_BEYOND_PCT % or more of its textured pixels past the range, or when more than 5 % of
    the sparse matches lie outside it. The suggestion covers MARGIN x the highest credible
    disparity of the probe and the sparse matches; when the result is saturated and nothing
    credible reaches past the range, or the probe saturated too, that is a lower bound and the
    suggestion is also at least STEP_UP x the range. Only the sparse matches alone move
    ``min_disparity`` (disparities below the range show nowhere else).
    """
    top = min_disparity + disparity_range - 1
    saturated = saturated and confirms_saturation(probe)
    sparse_beyond = sparse is not None and sparse.text is not None
    probe_beyond = probe is not None and probe.highest_px is not None and probe.beyond_pct >= PROBE_BEYOND_PCT
    if not (saturated or probe_beyond or sparse_beyond):
        return None
    if not (saturated or probe_beyond):  # the sparse matches alone: their own line, as before
        assert sparse is not None and sparse.text is not None
        new_min, new_range = suggest_range(
            sparse.high_px, min_disparity, disparity_range, lowest_px=sparse.low_px
        )
        return RangeAdvice(new_min, new_range, sparse.high_px, False, sparse.text)
    # (disparity px, only a lower bound, where from); the probe named briefly when the head names it
    seen: list[tuple[float, bool, str]] = []
    wide = 'a wider search at half resolution' if saturated else 'that search'  # named in the head if not
    if probe is not None and probe.highest_px is not None:
        if probe.saturated:
            seen.append((probe.highest_px, True, f'{wide} saturated too'))
        else:
            pct = f'{PROBE_PERCENTILE:g}th percentile of textured pixels'
            seen.append((probe.highest_px, False, f'{wide}, {pct}'))
    if sparse_beyond:
        assert sparse is not None
        seen.append((sparse.high_px, False, f'{sparse.n_matches} feature matches, 99th percentile'))
    highest, lower_bound, source = max(seen, default=(float(top), True, ''))
    if highest <= top:  # saturated, yet nothing credible past the range
        highest, lower_bound, source = float(top), True, ''
    new_min, new_range = suggest_range(highest, min_disparity, disparity_range, lower_bound)
    where = (
        f'the search range {min_disparity}..{top} px (min_disparity {min_disparity}, '
        f'disparity_range {disparity_range})'
    )
    if saturated:
        head = f'{saturated_pct:.1f} % of the textured dense disparities sit at the top of {where}'
    else:
        assert probe is not None
        head = (
            f'a wider search at half resolution puts {probe.beyond_pct:.1f} % of the textured pixels '
            f'past {where}, where they cannot be matched'
        )
    if not source:
        seen_text = 'the scene reaches past it, how far is unknown'
    elif lower_bound:
        seen_text = f'the scene reaches past {highest:.0f} px ({source})'
    else:
        seen_text = f'the scene reaches {highest:.1f} px ({source})'
    fix = _fix(new_min, new_range, min_disparity)
    tail = (
        f'{fix} at least (a lower bound: check again after raising it)'
        if lower_bound
        else (f'{fix} covers that with a {_margin_text()}')
    )
    return RangeAdvice(
        new_min, new_range, highest if source else None, lower_bound, f'{head}: {seen_text}; {tail}'
    )
