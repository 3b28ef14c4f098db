"""Dense stereo matching, disparity -> depth -> points, and disparity colouring (pure: numpy + OpenCV).

Disparity convention: ``disparity_px = x_left - x_right`` in pixels for a rectified pair (left pixel
(u, v) matches right pixel (u - d, v)), float32 (H, W), NaN where there is no estimate. This is the
matcher's own result; depth follows image_geometry's reprojection
``depth_m = fx * baseline_m / (disparity_px - delta_cx)`` (``delta_cx`` = left cx - right cx, 0 for
the usual rectification), the same as :meth:`mvg_ros.core.camera.StereoCameraModel.depth_from_disparity`.
Points are in the left camera's optical frame (z forward, x right, y down), metres.

Presets. :class:`StereoParams` carries stereo_image_proc's algorithm parameters (same names,
defaults, ranges and steps) plus our accuracy-mode fields and ``preset``. The matcher always
honours every field as given; ``preset`` only names the base set the fields came from.
``StereoParams.for_preset(name, **overrides)`` builds the named set (preset values first, then the
overrides). ``compatible`` is stereo_image_proc's defaults with every extra off (its output equals
OpenCV's with the same parameters). ``accuracy`` is the tuned set of :data:`PRESETS`, one set for
every scene: SGBM_3WAY with a 5 px window, the full image width matched, SGBM's own left-right
check (``disp12_max_diff`` 1 px, one matching pass; ``lr_check`` adds an explicit two-pass check,
~2x the time, for BM too), hole filling from the background, and a guided weighted-median
edge-aware filter. Sub-pixel: OpenCV's matchers already interpolate to 1/16 px, which every stage
keeps; an extra local parabola refinement was measured to make bad-1.0 worse and is not offered.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Protocol

import cv2
import numpy as np
import numpy.typing as npt

from mvg_ros.core.params import spec
from mvg_ros.errors import ConversionError, ParameterError

__all__ = [
    'PRESETS',
    'StereoParams',
    'StereoMatcher',
    'valid_window',
    'fixed_to_px',
    'disparity_to_depth',
    'disparity_to_points',
    'disparity_to_xyz',
    'colorize_disparity',
    'fill_holes',
    'edge_aware_filter',
]

Gray8 = npt.NDArray[np.uint8]
Bgr8 = npt.NDArray[np.uint8]  # (H, W, 3) blue-green-red
Float32 = npt.NDArray[np.float32]

BM, SGBM = 0, 1
SGBM_MODES = {0: cv2.STEREO_SGBM_MODE_SGBM, 1: cv2.STEREO_SGBM_MODE_HH,
              2: cv2.STEREO_SGBM_MODE_SGBM_3WAY, 3: cv2.STEREO_SGBM_MODE_HH4}
_DPP = 16  # OpenCV fixed-point disparities per pixel

#: preset name -> field values applied by StereoParams.for_preset (fields not named keep defaults)
PRESETS: dict[str, dict[str, Any]] = {
    'compatible': {},
    'accuracy': {
        'stereo_algorithm': SGBM,
        'sgbm_mode': 2,
        'prefilter_cap': 31,
        'correlation_window_size': 5,
        'uniqueness_ratio': 10.0,
        'speckle_size': 100,
        'speckle_range': 2,
        'P1': 200.0,
        'P2': 400.0,
        'disp12_max_diff': 1,
        'full_width': True,
        'lr_check': False,
        'lr_max_diff_px': 1.0,
        'fill_holes': True,
        'edge_filter': True,
        'edge_filter_radius': 5,
        'edge_filter_sigma_color': 10.0,
    },
}


@dataclasses.dataclass(frozen=True)
class StereoParams:
    """Matcher parameters: stereo_image_proc's (same names/defaults/ranges) + accuracy-mode extras."""

    stereo_algorithm: int = spec(0, 'Stereo algorithm: Block Matching (0) or Semi-Global Block Matching (1)',
                                 low=0, high=1, step=1)
    prefilter_size: int = spec(9, 'Normalization window size in pixels (must be odd; BM only)',
                               low=5, high=255, step=2)
    prefilter_cap: int = spec(31, 'Bound on normalized pixel values', low=1, high=63, step=1)
    correlation_window_size: int = spec(15, 'SAD correlation window width in pixels (must be odd)',
                                        low=5, high=255, step=2)
    min_disparity: int = spec(0, 'Disparity to begin search at in pixels', low=-2048, high=2048, step=1)
    disparity_range: int = spec(64, 'Number of disparities to search in pixels (must be a multiple of 16)',
                                low=32, high=4096, step=16)
    texture_threshold: int = spec(10, 'Filter out if SAD window response does not exceed texture threshold '
                                  '(BM only)', low=0, high=10000, step=1)
    speckle_size: int = spec(100, 'Reject regions smaller than this size in pixels', low=0, high=1000, step=1)
    speckle_range: int = spec(4, 'Maximum allowed difference between detected disparities', low=0, high=31,
                              step=1)
    disp12_max_diff: int = spec(0, 'Maximum allowed difference in the left-right disparity check in pixels '
                                '(Semi-Global Block Matching only; 0 = off)', low=0, high=128, step=1)
    sgbm_mode: int = spec(0, 'SGBM mode: 0 SGBM (5 paths), 1 HH (8 paths), 2 SGBM_3WAY, 3 HH4 '
                          '(Semi-Global Block Matching only)', low=0, high=3, step=1)
    uniqueness_ratio: float = spec(15.0, 'Filter out if best match does not sufficiently exceed the '
                                   'next-best match (percent)', low=0.0, high=100.0)
    P1: float = spec(200.0, 'Penalty on disparity changes of +-1 between neighbours '  # noqa: N815
                     '(Semi-Global Block Matching only)', low=0.0, high=4000.0)
    P2: float = spec(400.0, 'Penalty on disparity changes of more than 1 between neighbours, >= P1 '  # noqa: N815
                     '(Semi-Global Block Matching only)', low=0.0, high=4000.0)
    # --- beyond stereo_image_proc ---
    preset: str = spec('compatible', "Name of the base parameter set: 'compatible' (stereo_image_proc) or "
                       "'accuracy'; setting it applies that preset's values to every matcher field")
    full_width: bool = spec(False, 'Also match the leftmost columns, which OpenCV leaves invalid '
                            '(pads the pair on the left by min_disparity + disparity_range pixels)')
    lr_check: bool = spec(False, 'Left-right consistency check: also match right->left and drop pixels '
                          'whose two disparities differ by more than lr_max_diff_px')
    lr_max_diff_px: float = spec(1.0, 'Largest left-right disagreement kept by lr_check, pixels',
                                 low=0.0, high=16.0)
    fill_holes: bool = spec(False, 'Fill pixels without an estimate along the row with the farther '
                            '(smaller) of the nearest valid disparities left and right')
    edge_filter: bool = spec(False, 'Edge-aware filter: weighted median of the disparity near its edges, '
                             'weights from the left image grey levels (snaps boundaries to image edges)')
    edge_filter_radius: int = spec(4, 'Edge-aware filter radius in pixels', low=1, high=15, step=1)
    edge_filter_sigma_color: float = spec(10.0, 'Edge-aware filter grey-level sigma (0-255 scale)',
                                          low=0.5, high=255.0)

    def __post_init__(self) -> None:
        ints = ('stereo_algorithm', 'prefilter_size', 'prefilter_cap', 'correlation_window_size',
                'min_disparity', 'disparity_range', 'texture_threshold', 'speckle_size', 'speckle_range',
                'disp12_max_diff', 'sgbm_mode', 'edge_filter_radius')
        for name in ints:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ParameterError(f'{name} = {value!r} must be an integer')
            object.__setattr__(self, name, int(value))
        for name in ('uniqueness_ratio', 'P1', 'P2', 'lr_max_diff_px', 'edge_filter_sigma_color'):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
                raise ParameterError(f'{name} = {value!r} must be a number')
            if not np.isfinite(value):
                raise ParameterError(f'{name} = {value!r} must be finite')
            object.__setattr__(self, name, float(value))
        for name in ('full_width', 'lr_check', 'fill_holes', 'edge_filter'):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ParameterError(f'{name} = {getattr(self, name)!r} must be true or false')
        for name, (_, ps) in _SPECS.items():
            value = getattr(self, name)
            if ps.low is not None and ps.high is not None and not ps.low <= value <= ps.high:
                raise ParameterError(f'{name} = {value!r} is outside [{ps.low:g}, {ps.high:g}]')
        if self.stereo_algorithm not in (BM, SGBM):
            raise ParameterError(f'stereo_algorithm = {self.stereo_algorithm}: accepted 0 (BM) or 1 (SGBM)')
        for name in ('prefilter_size', 'correlation_window_size'):
            if getattr(self, name) % 2 == 0:
                raise ParameterError(f'{name} = {getattr(self, name)} must be odd')
        if self.disparity_range % 16:
            raise ParameterError(f'disparity_range = {self.disparity_range} must be a multiple of 16')
        if self.P2 < self.P1:
            raise ParameterError(f'P2 = {self.P2:g} must be >= P1 = {self.P1:g}')
        if self.preset not in PRESETS:
            raise ParameterError(f'preset = {self.preset!r}: accepted {", ".join(map(repr, PRESETS))}')

    @classmethod
    def for_preset(cls, name: str, **overrides: Any) -> StereoParams:
        """The named preset's parameter set, then `overrides` (field name -> value) on top."""
        if name not in PRESETS:
            raise ParameterError(f'preset = {name!r}: accepted {", ".join(map(repr, PRESETS))}')
        unknown = sorted(set(overrides) - set(_SPECS))
        if unknown:
            raise ParameterError(f'unknown stereo parameter(s) {", ".join(unknown)}')
        return cls(**{**PRESETS[name], 'preset': name, **overrides})

    @property
    def max_disparity(self) -> int:
        """Largest searched disparity in pixels: min_disparity + disparity_range - 1 (DisparityImage)."""
        return self.min_disparity + self.disparity_range - 1


_SPECS = {f.name: (f, f.metadata['spec']) for f in dataclasses.fields(StereoParams)}


def valid_window(params: StereoParams, width: int, height: int) -> tuple[int, int, int, int]:
    """(x_offset, y_offset, width, height) of potentially valid disparities, stereo_image_proc's formula.

    stereo_image_proc computes this before its message width is set (a TODO in disparity_node.cpp);
    here the real image size is used, which is what that formula intends.
    """
    border = params.correlation_window_size // 2
    left = params.disparity_range + params.min_disparity + border - 1
    if params.min_disparity >= 0:
        wtf = border + params.min_disparity
    else:
        wtf = max(border, -params.min_disparity)
    right = width - 1 - wtf
    top, bottom = border, height - 1 - border
    return left, top, max(right - left, 0), max(bottom - top, 0)


def _make_opencv_matcher(p: StereoParams) -> cv2.StereoMatcher:
    """The OpenCV matcher configured exactly as stereo_image_proc's StereoProcessor does."""
    if p.stereo_algorithm == BM:
        bm = cv2.StereoBM.create()
        bm.setPreFilterSize(p.prefilter_size)
        bm.setPreFilterCap(p.prefilter_cap)
        bm.setBlockSize(p.correlation_window_size)
        bm.setMinDisparity(p.min_disparity)
        bm.setNumDisparities(p.disparity_range)
        bm.setUniquenessRatio(int(p.uniqueness_ratio))  # C++ float -> int setter truncates
        bm.setTextureThreshold(p.texture_threshold)
        bm.setSpeckleWindowSize(p.speckle_size)
        bm.setSpeckleRange(p.speckle_range)
        return bm
    sg = cv2.StereoSGBM.create(1, 1, 10)  # StereoProcessor's construction, then every setter
    sg.setPreFilterCap(p.prefilter_cap)
    sg.setBlockSize(p.correlation_window_size)
    sg.setMinDisparity(p.min_disparity)
    sg.setNumDisparities(p.disparity_range)
    sg.setUniquenessRatio(int(p.uniqueness_ratio))
    sg.setSpeckleWindowSize(p.speckle_size)
    sg.setSpeckleRange(p.speckle_range)
    sg.setMode(SGBM_MODES[p.sgbm_mode])
    sg.setP1(int(p.P1))
    sg.setP2(int(p.P2))
    sg.setDisp12MaxDiff(p.disp12_max_diff)
    return sg


def _check_pair(left: np.ndarray, right: np.ndarray) -> None:
    for name, img in (('left', left), ('right', right)):
        if img.dtype != np.uint8 or img.ndim != 2:
            raise ConversionError(f'{name} image must be grey uint8 (H,W), got {img.dtype} {img.shape}')
    if left.shape != right.shape:
        raise ConversionError(f'left image {left.shape} and right image {right.shape} differ in size')


class StereoMatcher:
    """Dense matcher for rectified grey pairs; `compute` returns disparity_px float32 (H,W), NaN invalid."""

    def __init__(self, params: StereoParams | None = None) -> None:
        self.params = params if params is not None else StereoParams()
        self._left = _make_opencv_matcher(self.params)
        self._right: cv2.StereoMatcher | None = None
        if self.params.lr_check:
            self._right = _make_opencv_matcher(self.params)

    @property
    def fixed_point_only(self) -> bool:
        """True when :meth:`compute` is exactly ``fixed_to_px(compute_raw(...))`` (no post-processing)."""
        p = self.params
        return not (p.lr_check or p.fill_holes or p.edge_filter)

    def compute_raw(self, left_gray8: Gray8, right_gray8: Gray8) -> npt.NDArray[np.int16]:
        """OpenCV's fixed-point disparity (x16, int16; (min_disparity - 1) * 16 = invalid)."""
        _check_pair(left_gray8, right_gray8)
        return self._match(self._left, left_gray8, right_gray8)

    def _match(self, matcher: cv2.StereoMatcher, left: Gray8, right: Gray8) -> npt.NDArray[np.int16]:
        pad = max(self.params.min_disparity + self.params.disparity_range, 0) if self.params.full_width else 0
        if pad > 0:
            left = cv2.copyMakeBorder(left, 0, 0, pad, 0, cv2.BORDER_REPLICATE)  # type: ignore[assignment]
            right = cv2.copyMakeBorder(right, 0, 0, pad, 0, cv2.BORDER_REPLICATE)  # type: ignore[assignment]
        try:
            raw = matcher.compute(left, right)
        except cv2.error as exc:
            raise ParameterError(
                f'OpenCV rejected the matcher parameters for a {left.shape[1] - pad}x{left.shape[0]} pair: '
                f'{str(exc).strip().splitlines()[-1]}'
            ) from exc
        return np.asarray(raw[:, pad:] if pad else raw, dtype=np.int16)

    def compute(self, left_gray8: Gray8, right_gray8: Gray8) -> Float32:
        """Disparity x_left - x_right in pixels, float32 (H,W), NaN where there is no estimate."""
        p = self.params
        raw = self.compute_raw(left_gray8, right_gray8)
        disparity = fixed_to_px(raw, p.min_disparity)
        if self._right is not None:
            # right-view disparity from the mirrored pair: mirror(R) as left, mirror(L) as right
            raw_r = self._match(self._right, np.ascontiguousarray(right_gray8[:, ::-1]),
                                np.ascontiguousarray(left_gray8[:, ::-1]))[:, ::-1]
            _lr_check(disparity, fixed_to_px(raw_r, p.min_disparity), p.lr_max_diff_px)
        if p.fill_holes:
            disparity = fill_holes(disparity)
        if p.edge_filter:
            disparity = edge_aware_filter(disparity, left_gray8, p.edge_filter_radius,
                                          p.edge_filter_sigma_color)
        return disparity


def fixed_to_px(
    raw: npt.NDArray[np.int16], min_disparity: int, invalid: float = np.nan, out: Float32 | None = None
) -> Float32:
    """OpenCV int16 x16 disparity -> float32 pixels, `invalid` (NaN) below min_disparity (OpenCV's invalid).

    Written into `out` (float32, the shape of `raw`, e.g. a message buffer) when given. Exact:
    raw / 16 is representable in float32.
    """
    disparity = np.empty(raw.shape, np.float32) if out is None else out
    np.multiply(raw, np.float32(1.0 / _DPP), out=disparity)
    np.copyto(disparity, np.float32(invalid), where=raw < min_disparity * _DPP)
    return disparity


def _lr_check(disparity_left: Float32, disparity_right: Float32, max_diff_px: float) -> None:
    """In place: NaN where |d_L(u) - d_R(u - round(d_L(u)))| > max_diff_px or the right match is missing."""
    h, w = disparity_left.shape
    cols = np.arange(w, dtype=np.float32)[None, :]
    with np.errstate(invalid='ignore'):
        target = np.rint(cols - disparity_left)
    ok = np.isfinite(target) & (target >= 0) & (target < w)
    idx = np.where(ok, target, 0).astype(np.intp)
    d_r = np.take_along_axis(disparity_right, idx, axis=1)
    with np.errstate(invalid='ignore'):
        bad = ~ok | ~(np.abs(disparity_left - d_r) <= max_diff_px)
    disparity_left[bad] = np.nan


def fill_holes(disparity_px: Float32) -> Float32:
    """Fill NaN pixels along each row with min(nearest valid to the left, nearest valid to the right).

    Occlusions belong to the farther surface, hence the smaller disparity; a row with no valid
    pixel stays NaN, and pixels before the first / after the last valid one take the one neighbour.
    Works per run of holes (its two neighbours give its value), not per pixel.
    """
    h, w = disparity_px.shape
    valid = np.isfinite(disparity_px)
    out = np.array(disparity_px, dtype=np.float32, copy=True)
    if valid.all():
        return out
    framed = np.ones((h, w + 2), np.int8)  # a valid column either side: runs never cross rows
    framed[:, 1:w + 1] = valid
    step = np.diff(framed, axis=1)  # (h, w + 1): -1 where a run of holes starts, +1 after it ends
    starts, ends = np.flatnonzero(step == -1), np.flatnonzero(step == 1)  # paired, in row-major order
    rows = starts // (w + 1)
    first, after = starts % (w + 1), ends % (w + 1)  # first hole column, first valid column after
    padded = np.full((h, w + 2), np.nan, np.float32)  # columns -1 and w are NaN
    padded[:, 1:w + 1] = disparity_px
    left = padded[rows, first]  # padded column c is image column c - 1
    right = padded[rows, after + 1]
    out[~valid] = np.repeat(np.fmin(left, right), after - first)
    return out


def edge_band(disparity_px: Float32, radius: int, jump_px: float = 1.0) -> npt.NDArray[np.bool_]:
    """Pixels within `radius` (square) of a jump > jump_px between 4-neighbours, or without an estimate."""
    d = np.nan_to_num(disparity_px, nan=-1e6)
    jump = np.zeros(d.shape, np.uint8)
    jump[:, 1:] |= np.abs(d[:, 1:] - d[:, :-1]) > jump_px
    jump[1:, :] |= np.abs(d[1:, :] - d[:-1, :]) > jump_px
    k = 2 * radius + 1
    band: npt.NDArray[np.bool_] = cv2.dilate(jump, np.ones((k, k), np.uint8)) > 0
    return band | ~np.isfinite(disparity_px)


_WEIGHT_BITS = 3  # tap weights quantised to 0..7 (exp(-dI^2 / 2 sigma^2) * 7, rounded)


def _sorting_network(n: int) -> list[tuple[int, int]]:
    """Compare-exchange pairs that sort ``n`` values (Batcher's odd-even merge sort, pruned to n)."""
    size = 1
    while size < n:
        size *= 2
    pairs = []
    p = 1
    while p < size:
        k = p
        while k >= 1:
            for j in range(k % p, size - k, 2 * k):
                for i in range(min(k, size - j - k)):
                    if (i + j) // (2 * p) == (i + j + k) // (2 * p) and i + j + k < n:
                        pairs.append((i + j, i + j + k))
            k //= 2
        p *= 2
    return pairs


def _weighted_median_rows(
    shifted: npt.NDArray[Any], guide: Gray8, valid: Gray8, out: npt.NDArray[Any], rows: tuple[int, int],
    *, radius: int, axis: int, weight_lut: Gray8, band: npt.NDArray[np.bool_],
) -> None:
    """One 1-D weighted-median pass over interior rows ``rows`` of the padded maps, into ``out``.

    ``shifted``: padded disparity codes << _WEIGHT_BITS (0 = no estimate, ``valid`` 0 there); each
    of the 2r+1 taps along ``axis`` (1: row, 0: column) votes with weight_lut[|I_tap - I_centre|]
    (0 for taps without an estimate). Keys pack code << _WEIGHT_BITS | weight, a sorting network
    orders them per pixel (vector operations on shifted views, no gathers), and the median is the
    first key whose running weight reaches half the total. Band pixels with some weight get it;
    every other pixel keeps its code.
    """
    r = radius
    taps = 2 * r + 1
    y0, y1 = rows
    h, w = y1 - y0, shifted.shape[1] - 2 * r
    dtype = shifted.dtype

    def tap(a: npt.NDArray[Any], t: int) -> npt.NDArray[Any]:
        return a[r + y0:r + y1, t:t + w] if axis == 1 else a[y0 + t:y1 + t, r:r + w]

    # |I(p + o) - I(p)| for o = 1..r, one row (column) longer than the block, so that o = -1..-r
    # are the same differences seen from the other pixel: half the absdiff and LUT work
    long = guide[r + y0:r + y1, :] if axis == 1 else guide[y0:y1 + 2 * r, r:r + w]
    plus = []  # plus[o - 1][c] = weight of |I(c + o) - I(c)| along the pass, c in long's coordinates
    for o in range(1, r + 1):
        ahead, behind = (long[:, o:], long[:, :-o]) if axis == 1 else (long[o:], long[:-o])
        plus.append(cv2.LUT(cv2.absdiff(ahead, behind), weight_lut))
    total = np.zeros((h, w), dtype)
    weight = np.empty((h, w), np.uint8)
    keys = []
    for t in range(taps):
        o = t - r
        if o == 0:
            centre = np.full((h, w), weight_lut[0], np.uint8)
            cv2.bitwise_and(centre, tap(valid, t), dst=weight)
        elif axis == 1:  # plus[|o| - 1] column c compares long columns c + |o| and c
            both = plus[o - 1][:, r:r + w] if o > 0 else plus[-o - 1][:, r + o:r + o + w]
            cv2.bitwise_and(both, tap(valid, t), dst=weight)
        else:
            both = plus[o - 1][r:r + h] if o > 0 else plus[-o - 1][r + o:r + o + h]
            cv2.bitwise_and(both, tap(valid, t), dst=weight)
        wide = weight.astype(dtype)
        np.add(total, wide, out=total)
        keys.append(np.bitwise_or(tap(shifted, t), wide, out=wide))
    spare = np.empty((h, w), dtype)
    for a, b in _sorting_network(taps):
        np.minimum(keys[a], keys[b], out=spare)
        np.maximum(keys[a], keys[b], out=keys[b])
        keys[a], spare = spare, keys[a]
    # median = keys[k] for the first k whose running weight (keys 0..k) reaches half the total; the
    # keys ascend, so while the running weight stays below half the next key replaces the median
    # (per-plane operations: faster here than the same on a stacked (taps, h, w) array)
    mask = dtype.type((1 << _WEIGHT_BITS) - 1)
    half = (total + dtype.type(1)) >> dtype.type(1)  # 2 * running < total  <=>  running < half
    running = np.zeros((h, w), dtype)
    part = np.empty((h, w), dtype)
    below = np.empty((h, w), np.bool_)
    median = keys[0]
    for k in range(taps - 1):
        np.bitwise_and(keys[k], mask, out=part)
        running += part
        np.less(running, half, out=below)
        np.maximum(median, np.multiply(keys[k + 1], below, out=part), out=median)  # (where= is slow)
    median >>= dtype.type(_WEIGHT_BITS)
    result = out[r + y0:r + y1, r:r + w]
    np.copyto(result, median, where=band[y0:y1] & (total > 0))


def _weighted_median_sparse(
    code: npt.NDArray[Any], guide: npt.NDArray[np.int32], centre: npt.NDArray[np.intp], stride: int,
    radius: int, weight_lut: Gray8,
) -> None:
    """The same pass as :func:`_weighted_median_rows` for the ``centre`` pixels only (flat padded maps).

    Gathers the 2r+1 taps of each listed pixel into (taps, pixels) arrays and sorts each pixel's
    keys: cheaper than the whole-image pass when few pixels are near an edge (smooth scenes).
    """
    idx = (np.arange(-radius, radius + 1) * stride)[:, None] + centre[None, :]
    codes = code[idx]
    diff = guide[idx]
    diff -= guide[centre]
    np.abs(diff, out=diff)
    weights = weight_lut[diff].astype(code.dtype)
    weights[codes == 0] = 0
    keys = (codes << code.dtype.type(_WEIGHT_BITS)) | weights
    ordered = np.sort(keys.T, axis=1).T  # per pixel, ascending
    weights = ordered & code.dtype.type((1 << _WEIGHT_BITS) - 1)
    total = weights.sum(axis=0, dtype=np.int64)
    running = np.zeros(len(centre), np.int64)
    first = np.zeros(len(centre), np.intp)  # taps whose running weight is below half the total
    for row in weights[:-1]:
        running += row
        first += 2 * running < total
    median = ordered[first, np.arange(len(centre))] >> code.dtype.type(_WEIGHT_BITS)
    code[centre] = np.where(total > 0, median, code[centre])


#: below this share of band pixels the sparse pass (gathers per pixel) is cheaper than the whole-image one
_SPARSE_BAND = 0.12
_BLOCK_ROWS = 48  # rows per block: a block's 2r+1 key arrays stay in the L2 cache (2x faster here)
def _in_row_blocks(job: Any, height: int) -> None:
    """Run ``job((y0, y1))`` over the rows in blocks of _BLOCK_ROWS.

    (Two threads, half the blocks each, were slower here: the operations on a block are short, so
    the threads wait for the GIL more than they run.)
    """
    for y0 in range(0, height, _BLOCK_ROWS):
        job((y0, min(height, y0 + _BLOCK_ROWS)))


def edge_aware_filter(disparity_px: Float32, guide_gray8: Gray8, radius: int, sigma_color: float) -> Float32:
    """Joint weighted median guided by the left image, on pixels near disparity edges (and holes).

    Each tap q votes for its disparity with weight exp(-(I_p - I_q)^2 / (2 sigma_color^2)) of the
    guide's grey levels (quantised to 0..7), so a disparity boundary snaps to the image edge
    (undoing the foreground fattening of window matching). Separable: a row pass then a column pass
    of 2*radius+1 taps, applied on :func:`edge_band` pixels (elsewhere the map is smooth and the
    median keeps it). Disparities are handled in OpenCV's 1/16 px steps. NaN taps do not vote.
    Vector operations on 16-bit keys (32-bit beyond a 511 px disparity span) over blocks of rows,
    or gathers per pixel when few pixels are near an edge: ~23 ms at 1226x370 (KITTI) where the
    former per-pixel sort with 14-bit weights took ~140 ms.
    """
    out = np.array(disparity_px, dtype=np.float32, copy=True)
    finite = np.isfinite(out)
    band = edge_band(out, radius)
    if not band.any() or not finite.any():
        return out
    h, w = out.shape
    r = radius
    lut = np.exp(-np.arange(256, dtype=np.float64) ** 2 / (2.0 * sigma_color ** 2))
    weight_lut = np.rint(lut * ((1 << _WEIGHT_BITS) - 1)).astype(np.uint8)
    offset = np.float32(out[finite].min())
    top = (float(out[finite].max()) - offset) * 16 + 1
    if top >= 1 << (31 - _WEIGHT_BITS):
        raise ParameterError('edge_aware_filter: disparity span exceeds 16 million px')
    dtype = np.uint16 if top < 1 << (16 - _WEIGHT_BITS) else np.uint32
    code = np.zeros((h + 2 * r, w + 2 * r), dtype)  # padding = no estimate
    code[r:r + h, r:r + w] = np.rint((np.where(finite, out, offset) - offset) * 16 + 1) * finite
    guide = np.zeros((h + 2 * r, w + 2 * r), np.uint8)
    guide[r:r + h, r:r + w] = guide_gray8
    sparse = band.mean() < _SPARSE_BAND
    if sparse:
        ys, xs = np.nonzero(band)
        centre = ((ys + r) * (w + 2 * r) + (xs + r)).astype(np.intp)
        flat, guide_flat = code.ravel(), guide.astype(np.int32).ravel()
        _weighted_median_sparse(flat, guide_flat, centre, 1, r, weight_lut)  # rows
        _weighted_median_sparse(flat, guide_flat, centre, w + 2 * r, r, weight_lut)  # columns
    for axis in () if sparse else (1, 0):  # row pass, then the column pass on its result
        valid = np.where(code > 0, np.uint8(255), np.uint8(0))
        shifted = code << dtype(_WEIGHT_BITS)
        result = code.copy()

        _in_row_blocks(
            functools.partial(_weighted_median_rows, shifted, guide, valid, result, radius=r, axis=axis,
                              weight_lut=weight_lut, band=band), h)  # fmt: skip
        code = result
    c = code[r:r + h, r:r + w][band]
    out[band] = np.where(c > 0, (c.astype(np.float32) - 1) / 16 + offset, np.nan)
    return out


class _PinholeStereo(Protocol):
    @property
    def fx(self) -> float: ...
    @property
    def fy(self) -> float: ...
    @property
    def cx(self) -> float: ...
    @property
    def cy(self) -> float: ...
    @property
    def baseline_m(self) -> float: ...
    @property
    def delta_cx(self) -> float: ...


_GRID_CACHE: dict[tuple[int, int, float, float, float, float], tuple[Float32, Float32]] = {}


def disparity_to_depth(disparity_px: Float32, fx: float, baseline_m: float, delta_cx: float = 0.0) -> Float32:
    """depth_m = fx * baseline_m / (disparity_px - delta_cx), float32; NaN where not finite or <= 0."""
    d = np.asarray(disparity_px, dtype=np.float32)
    if delta_cx:
        d = d - np.float32(delta_cx)
    depth = np.full(d.shape, np.nan, dtype=np.float32)
    with np.errstate(invalid='ignore'):
        positive = d > 0
    np.divide(np.float32(fx * baseline_m), d, out=depth, where=positive)
    return depth


def disparity_to_xyz(
    disparity_px: Float32,
    model: _PinholeStereo | None = None,
    *,
    fx: float | None = None,
    fy: float | None = None,
    cx: float | None = None,
    cy: float | None = None,
    baseline_m: float | None = None,
    delta_cx: float = 0.0,
) -> tuple[Float32, Float32, Float32]:
    """The planes x, y, z (float32 (H,W) each, metres, left optical frame) of :func:`disparity_to_points`.

    What a point cloud is filled from without an interleaved (H,W,3) copy; same arguments.
    """
    if model is not None:
        fx, fy, cx, cy = model.fx, model.fy, model.cx, model.cy
        baseline_m, delta_cx = model.baseline_m, model.delta_cx
    if fx is None or fy is None or cx is None or cy is None or baseline_m is None:
        raise ParameterError('disparity_to_points needs a camera model or all of fx, fy, cx, cy, baseline_m')
    h, w = disparity_px.shape
    key = (h, w, float(fx), float(fy), float(cx), float(cy))
    grids = _GRID_CACHE.get(key)
    if grids is None:
        if len(_GRID_CACHE) > 8:
            _GRID_CACHE.clear()
        xn = ((np.arange(w, dtype=np.float32) - np.float32(cx)) / np.float32(fx))[None, :]
        yn = ((np.arange(h, dtype=np.float32) - np.float32(cy)) / np.float32(fy))[:, None]
        grids = (np.ascontiguousarray(np.broadcast_to(xn, (h, w))),
                 np.ascontiguousarray(np.broadcast_to(yn, (h, w))))
        _GRID_CACHE[key] = grids
    z = disparity_to_depth(disparity_px, fx, baseline_m, delta_cx)
    return np.multiply(grids[0], z), np.multiply(grids[1], z), z


def disparity_to_points(
    disparity_px: Float32,
    model: _PinholeStereo | None = None,
    *,
    fx: float | None = None,
    fy: float | None = None,
    cx: float | None = None,
    cy: float | None = None,
    baseline_m: float | None = None,
    delta_cx: float = 0.0,
) -> Float32:
    """Points xyz float32 (H,W,3) in metres in the left optical frame; NaN where the disparity gives no depth.

    Give a StereoCameraModel (mvg_ros.core.camera) or fx, fy, cx, cy, baseline_m (and delta_cx).
    x = (u - cx) z / fx, y = (v - cy) z / fy, z = depth (image_geometry's reprojection).
    """
    x, y, z = disparity_to_xyz(disparity_px, model, fx=fx, fy=fy, cx=cx, cy=cy, baseline_m=baseline_m,
                               delta_cx=delta_cx)  # fmt: skip
    xyz = np.empty((*z.shape, 3), dtype=np.float32)
    xyz[..., 0] = x
    xyz[..., 1] = y
    xyz[..., 2] = z
    return xyz


def colorize_disparity(disparity_px: Float32, min_disparity: float, max_disparity: float) -> Bgr8:
    """bgr8 (H,W,3) image of the disparity with OpenCV's TURBO map (near = red); invalid pixels black."""
    if not max_disparity > min_disparity:
        raise ParameterError(f'colorize_disparity: max {max_disparity} must exceed min {min_disparity}')
    scale = np.float32(255.0 / (max_disparity - min_disparity))
    finite = np.isfinite(disparity_px)
    # grey = clip((d - min) * scale, 0, 255) truncated, in float32; non-finite pixels end black anyway
    grey = np.subtract(disparity_px, np.float32(min_disparity), dtype=np.float32)
    np.multiply(grey, scale, out=grey)
    np.clip(grey, 0, 255, out=grey)
    np.copyto(grey, np.float32(0), where=~finite)
    bgr = cv2.applyColorMap(grey.astype(np.uint8), cv2.COLORMAP_TURBO)
    black: Bgr8 = cv2.bitwise_and(bgr, bgr, mask=finite.view(np.uint8))  # type: ignore[assignment]
    return black
