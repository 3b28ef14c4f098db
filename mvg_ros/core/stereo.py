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
OpenCV's with the same parameters). ``accuracy`` is the tuned set of :data:`PRESETS`
(SGBM + left-right check + hole filling + edge-aware filter), one parameter set for every scene.
"""

from __future__ import annotations

import dataclasses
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
    'disparity_to_depth',
    'disparity_to_points',
    'colorize_disparity',
    'fill_holes',
    'edge_aware_filter',
]

Gray8 = npt.NDArray[np.uint8]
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
        'sgbm_mode': 0,
        'prefilter_cap': 63,
        'correlation_window_size': 5,
        'uniqueness_ratio': 10.0,
        'speckle_size': 100,
        'speckle_range': 2,
        'P1': 200.0,
        'P2': 800.0,
        'disp12_max_diff': 0,
        'lr_check': True,
        'lr_max_diff_px': 1.0,
        'fill_holes': True,
        'edge_filter': True,
        'edge_filter_radius': 4,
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
    lr_check: bool = spec(False, 'Left-right consistency check: also match right->left and drop pixels '
                          'whose two disparities differ by more than lr_max_diff_px')
    lr_max_diff_px: float = spec(1.0, 'Largest left-right disagreement kept by lr_check, pixels',
                                 low=0.0, high=16.0)
    fill_holes: bool = spec(False, 'Fill pixels without an estimate along the row with the farther '
                            '(smaller) of the nearest valid disparities left and right')
    edge_filter: bool = spec(False, 'Edge-aware smoothing of the disparity guided by the left image '
                             '(joint bilateral weighted median)')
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
        for name in ('lr_check', 'fill_holes', 'edge_filter'):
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

    def compute_raw(self, left_gray8: Gray8, right_gray8: Gray8) -> npt.NDArray[np.int16]:
        """OpenCV's fixed-point disparity (x16, int16; (min_disparity - 1) * 16 = invalid)."""
        _check_pair(left_gray8, right_gray8)
        return np.asarray(self._left.compute(left_gray8, right_gray8), dtype=np.int16)

    def compute(self, left_gray8: Gray8, right_gray8: Gray8) -> Float32:
        """Disparity x_left - x_right in pixels, float32 (H,W), NaN where there is no estimate."""
        p = self.params
        raw = self.compute_raw(left_gray8, right_gray8)
        disparity = _fixed_to_px(raw, p.min_disparity)
        if self._right is not None:
            # right-view disparity from the mirrored pair: mirror(R) as left, mirror(L) as right
            raw_r = self._right.compute(np.ascontiguousarray(right_gray8[:, ::-1]),
                                        np.ascontiguousarray(left_gray8[:, ::-1]))[:, ::-1]
            _lr_check(disparity, _fixed_to_px(raw_r, p.min_disparity), p.lr_max_diff_px)
        if p.fill_holes:
            disparity = fill_holes(disparity)
        if p.edge_filter:
            disparity = edge_aware_filter(disparity, left_gray8, p.edge_filter_radius,
                                          p.edge_filter_sigma_color)
        return disparity


def _fixed_to_px(raw: np.ndarray, min_disparity: int) -> Float32:
    """OpenCV int16 x16 disparity -> float32 pixels with NaN below min_disparity (OpenCV's invalid)."""
    disparity = raw.astype(np.float32)
    disparity *= 1.0 / _DPP
    disparity[raw < min_disparity * _DPP] = np.nan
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
    """
    h, w = disparity_px.shape
    valid = np.isfinite(disparity_px)
    cols = np.arange(w)[None, :]
    left_idx = np.maximum.accumulate(np.where(valid, cols, -1), axis=1)
    right_idx = np.minimum.accumulate(np.where(valid, cols, w)[:, ::-1], axis=1)[:, ::-1]
    rows = np.arange(h)[:, None]
    padded = np.concatenate([disparity_px, np.full((h, 1), np.nan, np.float32)], axis=1)
    from_left = padded[rows, np.where(left_idx < 0, w, left_idx)]
    from_right = padded[rows, np.where(right_idx >= w, w, right_idx)]
    filled = np.fmin(from_left, from_right)
    return np.where(valid, disparity_px, filled).astype(np.float32)


def edge_aware_filter(disparity_px: Float32, guide_gray8: Gray8, radius: int, sigma_color: float) -> Float32:
    """Joint-bilateral weighted median of the disparity, weights from the guide's grey-level differences.

    For each pixel, the (2r+1)^2 neighbours vote with weight exp(-(I_p - I_q)^2 / (2 sigma^2)); the
    output is the weighted median of their disparities (NaN neighbours do not vote). Edges of the
    guide are kept because neighbours across an edge barely vote.
    """
    h, w = disparity_px.shape
    r = radius
    guide = guide_gray8.astype(np.float32)
    pad_d = cv2.copyMakeBorder(disparity_px, r, r, r, r, cv2.BORDER_CONSTANT, value=float('nan'))
    pad_g = cv2.copyMakeBorder(guide, r, r, r, r, cv2.BORDER_REPLICATE)
    inv = -1.0 / (2.0 * sigma_color * sigma_color)
    values = []
    weights = []
    for dy in range(-r, r + 1, max(1, r // 2)):
        for dx in range(-r, r + 1, max(1, r // 2)):
            d = pad_d[r + dy:r + dy + h, r + dx:r + dx + w]
            g = pad_g[r + dy:r + dy + h, r + dx:r + dx + w]
            wgt = np.exp((g - guide) ** 2 * inv)
            wgt[~np.isfinite(d)] = 0.0
            values.append(np.nan_to_num(d))
            weights.append(wgt)
    vals = np.stack(values)
    wts = np.stack(weights)
    order = np.argsort(vals, axis=0)
    vals = np.take_along_axis(vals, order, axis=0)
    wts = np.take_along_axis(wts, order, axis=0)
    csum = np.cumsum(wts, axis=0)
    total = csum[-1]
    k = np.argmax(csum >= 0.5 * total[None], axis=0)
    out = np.take_along_axis(vals, k[None], axis=0)[0].astype(np.float32)
    out[total <= 0] = np.nan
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
    xyz = np.empty((h, w, 3), dtype=np.float32)
    np.multiply(grids[0], z, out=xyz[..., 0])
    np.multiply(grids[1], z, out=xyz[..., 1])
    xyz[..., 2] = z
    return xyz


def colorize_disparity(disparity_px: Float32, min_disparity: float, max_disparity: float) -> Gray8:
    """bgr8 (H,W,3) image of the disparity with OpenCV's TURBO map (near = red); invalid pixels black."""
    if not max_disparity > min_disparity:
        raise ParameterError(f'colorize_disparity: max {max_disparity} must exceed min {min_disparity}')
    scale = np.float32(255.0 / (max_disparity - min_disparity))
    d = np.nan_to_num(disparity_px, nan=min_disparity)
    grey = np.clip((d - np.float32(min_disparity)) * scale, 0, 255).astype(np.uint8)
    bgr = cv2.applyColorMap(grey, cv2.COLORMAP_TURBO)
    bgr[~np.isfinite(disparity_px)] = 0
    return bgr
