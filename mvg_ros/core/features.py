"""Sparse features for visual odometry: detection on a grid, KLT tracking, stereo matching (numpy + OpenCV).

Pixel coordinates are ``(u, v)`` = (column, row) of the *rectified* left image, OpenCV's
convention (pixel centres at integers), float32 arrays of shape (N, 2).

- :func:`detect` spreads new corners over the image: the image is cut into
  ``grid_cols x grid_rows`` cells and each cell keeps at most its share of ``max_features``
  (counting features already tracked there), strongest first, at least ``min_distance_px`` from
  every tracked feature. Detector: Shi-Tomasi (``gftt``), ``fast`` or ``orb`` (its FAST corners
  with the Harris score).
- :func:`track` follows features from one left image to the next with pyramidal Lucas-Kanade
  and a forward-backward check: a track is kept when tracking the result back lands within
  ``fb_max_px`` of where it started.
- :func:`match_stereo` finds each left feature in the right image of a rectified pair with
  Lucas-Kanade (sub-pixel by construction; started from a disparity guess), checks left-right
  consistency (the right point tracked back to the left image lands within ``lr_max_px``), the
  row (``v_right - v_left`` within ``stereo_max_dy_px`` of the pair's median row offset) and the
  disparity range.
- :func:`triangulate` turns matches into points of the left optical frame (x right, y down,
  z forward, metres).
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import numpy.typing as npt

from mvg_ros.core.params import spec
from mvg_ros.errors import ParameterError

__all__ = ['DETECTORS', 'FeatureParams', 'StereoMatches', 'detect', 'track', 'match_stereo', 'triangulate']

DETECTORS = ('gftt', 'fast', 'orb')
_ALIGN_STEP_PX = 1e-3  # the affine alignment of a feature stops once its position moves less than this
_MIN_FOR_ROW_OFFSET = 20  # converged matches needed to estimate the pair's row offset
F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
Mask = npt.NDArray[np.bool_]


@dataclasses.dataclass(frozen=True)
class FeatureParams:
    """Detection, tracking and stereo matching of features (pixels unless stated)."""

    detector: str = spec('gftt', 'corner detector: gftt (Shi-Tomasi), fast or orb')
    max_features: int = spec(
        600, 'features kept over the image (tracked + new), spread over the grid', low=20, high=10000, step=1
    )
    grid_cols: int = spec(
        12, 'columns of the detection grid (each cell keeps its share)', low=1, high=64, step=1
    )
    grid_rows: int = spec(4, 'rows of the detection grid', low=1, high=64, step=1)
    min_distance_px: int = spec(10, 'smallest distance between two features (px)', low=1, high=100, step=1)
    gftt_quality: float = spec(
        0.001, 'gftt: corners weaker than this fraction of the strongest are dropped', low=1e-5, high=0.5
    )
    fast_threshold: int = spec(
        12, 'fast / orb: FAST intensity threshold (grey levels)', low=1, high=255, step=1
    )
    border_px: int = spec(
        12, 'no features closer than this to the image border (px)', low=0, high=200, step=1
    )
    klt_window_px: int = spec(11, 'Lucas-Kanade window side (px, odd)', low=5, high=61, step=2)
    klt_levels: int = spec(
        3, 'Lucas-Kanade pyramid levels above the full image for temporal tracking', low=0, high=6, step=1
    )
    klt_iterations: int = spec(30, 'Lucas-Kanade iterations per level', low=1, high=200, step=1)
    klt_epsilon_px: float = spec(
        0.01, 'Lucas-Kanade stops when a step is below this (px)', low=1e-5, high=1.0
    )
    fb_max_px: float = spec(
        0.5,
        'forward-backward check: largest distance of a track tracked back to its start (px)',
        low=0.01,
        high=20.0,
    )
    stereo_levels: int = spec(
        3,
        'Lucas-Kanade pyramid levels for the left-right search of a feature without a disparity guess '
        '(new features; larger reaches larger disparities)',
        low=0,
        high=6,
        step=1,
    )
    stereo_levels_guided: int = spec(
        1,
        'Lucas-Kanade pyramid levels for the left-right search of a feature with a disparity guess '
        '(tracked features: the motion model predicts their disparity)',
        low=0,
        high=6,
        step=1,
    )
    stereo_max_dy_px: float = spec(
        1.0, 'stereo: largest row difference of a match in the rectified pair (px)', low=0.05, high=20.0
    )
    lr_max_px: float = spec(
        0.5,
        'stereo left-right check: largest distance of the right match tracked back to the left feature (px)',
        low=0.01,
        high=20.0,
    )
    min_disparity_px: float = spec(
        0.5,
        'stereo: smallest disparity kept (px, after the principal-point shift); sets the far limit',
        low=0.0,
        high=1000.0,
    )
    max_disparity_px: float = spec(
        300.0, 'stereo: largest disparity kept (px); sets the near limit', low=1.0, high=5000.0
    )
    keyframe_alignment: bool = spec(
        True,
        'at each keyframe, align every feature (affine, gain and bias free) with its patch where it was '
        'detected and measure the motion again: frame-to-frame KLT drifts on patches that grow or turn',
    )
    alignment_iterations: int = spec(
        10, 'keyframe alignment: Gauss-Newton iterations at most', low=1, high=100, step=1
    )
    alignment_min_zncc: float = spec(
        0.8,
        'keyframe alignment: smallest normalised cross-correlation with the first patch; below it the '
        'tracked position is kept',
        low=-1.0,
        high=1.0,
    )
    alignment_max_shift_px: float = spec(
        2.0,
        'keyframe alignment: largest move from the tracked position (px); beyond it the tracked position '
        'is kept',
        low=0.01,
        high=50.0,
    )

    def __post_init__(self) -> None:
        if self.detector not in DETECTORS:
            raise ParameterError(f'detector={self.detector!r}; accepted: {", ".join(DETECTORS)}')
        if self.klt_window_px % 2 != 1:
            raise ParameterError(f'klt_window_px={self.klt_window_px} must be odd')
        if self.max_disparity_px <= self.min_disparity_px:
            raise ParameterError(
                f'max_disparity_px={self.max_disparity_px} must be > min_disparity_px={self.min_disparity_px}'
            )

    def criteria(self) -> tuple[int, int, float]:
        """OpenCV termination criteria of the Lucas-Kanade iterations."""
        return (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, self.klt_iterations, self.klt_epsilon_px)


def _inside(uv: F32, width: int, height: int, border: float) -> Mask:
    u, v = uv[:, 0], uv[:, 1]
    return (u >= border) & (v >= border) & (u <= width - 1 - border) & (v <= height - 1 - border)


def _cells(
    uv: npt.NDArray[np.floating], width: int, height: int, params: FeatureParams
) -> npt.NDArray[np.intp]:
    col = np.clip((uv[:, 0] * params.grid_cols / width).astype(np.intp), 0, params.grid_cols - 1)
    row = np.clip((uv[:, 1] * params.grid_rows / height).astype(np.intp), 0, params.grid_rows - 1)
    return row * params.grid_cols + col


def detect(gray: npt.NDArray[np.uint8], existing_uv: F32, params: FeatureParams) -> F32:
    """New features (N, 2) for the grid cells that hold fewer than their share, strongest first.

    ``existing_uv``: features already tracked in this image; no new one lands within
    ``min_distance_px`` of them and each cell's share counts them.
    """
    h, w = gray.shape[:2]
    n_cells = params.grid_cols * params.grid_rows
    share, extra = divmod(params.max_features, n_cells)
    need = np.full(n_cells, share, np.intp)
    need[:extra] += 1  # the shares add up to max_features exactly
    if len(existing_uv):
        need -= np.bincount(_cells(existing_uv, w, h, params), minlength=n_cells)
    if need.max() <= 0:
        return np.zeros((0, 2), np.float32)
    # detect only in the box around the cells that need features, masked to those cells
    rows, cols = np.divmod(np.flatnonzero(need > 0), params.grid_cols)
    x0, x1 = cols.min() * w // params.grid_cols, (cols.max() + 1) * w // params.grid_cols
    y0, y1 = rows.min() * h // params.grid_rows, (rows.max() + 1) * h // params.grid_rows
    b = params.border_px
    mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
    for r, c in zip(rows.tolist(), cols.tolist(), strict=True):
        mask[
            max(r * h // params.grid_rows, b) - y0 : min((r + 1) * h // params.grid_rows, h - b) - y0,
            max(c * w // params.grid_cols, b) - x0 : min((c + 1) * w // params.grid_cols, w - b) - x0,
        ] = 255
    for u, v in np.rint(existing_uv - np.array([x0, y0], np.float32)).astype(np.int32):
        cv2.circle(mask, (int(u), int(v)), params.min_distance_px, 0, -1)
    roi = gray[y0:y1, x0:x1]
    if params.detector == 'gftt':
        found = cv2.goodFeaturesToTrack(
            roi,
            maxCorners=4 * params.max_features,
            qualityLevel=params.gftt_quality,
            minDistance=params.min_distance_px,
            mask=mask,
            blockSize=3,
        )
        uv = np.zeros((0, 2), np.float32) if found is None else found.reshape(-1, 2).astype(np.float32)
    else:
        if params.detector == 'fast':
            detector = cv2.FastFeatureDetector_create(  # type: ignore[attr-defined]
                params.fast_threshold, nonmaxSuppression=True
            )
        else:
            detector = cv2.ORB_create(  # type: ignore[attr-defined]
                nfeatures=4 * params.max_features,
                fastThreshold=params.fast_threshold,
                nlevels=1,
                edgeThreshold=max(b, 1),
            )
        keypoints = sorted(detector.detect(roi, mask), key=lambda k: -k.response)
        uv = np.array([k.pt for k in keypoints], np.float32).reshape(-1, 2)
        uv = _thin(uv, params.min_distance_px)
    uv += np.array([x0, y0], np.float32)
    if not len(uv):
        return uv
    cells = _cells(uv, w, h, params)
    # rank of each corner within its cell, strongest first (uv is sorted by strength)
    order = np.argsort(cells, kind='stable')
    sorted_cells = cells[order]
    starts = np.searchsorted(sorted_cells, sorted_cells, side='left')
    rank = np.empty(len(uv), np.intp)
    rank[order] = np.arange(len(uv)) - starts
    return uv[rank < need[cells]]


def _thin(uv: F32, min_distance: int) -> F32:
    """Greedy non-maximum suppression on an occupancy grid: drop corners near a stronger one."""
    if not len(uv):
        return uv
    cell = max(min_distance, 1)
    keys = np.floor(uv / cell).astype(np.int64)
    taken: set[tuple[int, int]] = set()
    keep = np.zeros(len(uv), bool)
    for i, (cu, cv) in enumerate(keys.tolist()):
        if (cu, cv) in taken:
            continue
        keep[i] = True
        taken.update((cu + du, cv + dv) for du in (-1, 0, 1) for dv in (-1, 0, 1))
    return uv[keep]


def _lk(
    a: npt.NDArray[np.uint8],
    b: npt.NDArray[np.uint8],
    uv: F32,
    start: F32,
    params: FeatureParams,
    levels: int,
) -> tuple[F32, npt.NDArray[np.uint8]]:
    """Pyramidal Lucas-Kanade of points uv of image a into b, started at ``start``: (N, 2), status (N,)."""
    win = (params.klt_window_px, params.klt_window_px)
    found, status, _ = cv2.calcOpticalFlowPyrLK(
        a,
        b,
        np.ascontiguousarray(uv, np.float32).reshape(-1, 1, 2),
        np.ascontiguousarray(start, np.float32).reshape(-1, 1, 2).copy(),
        winSize=win,
        maxLevel=levels,
        criteria=params.criteria(),
        flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
    )
    return np.asarray(found, np.float32).reshape(-1, 2), np.asarray(status, np.uint8).reshape(-1)


def track(
    prev_gray: npt.NDArray[np.uint8],
    gray: npt.NDArray[np.uint8],
    uv: F32,
    params: FeatureParams,
    guess_uv: F32 | None = None,
) -> tuple[F32, Mask]:
    """Features ``uv`` of ``prev_gray`` found in ``gray``: (new uv (N, 2), ok (N,)).

    ``guess_uv`` (e.g. the positions predicted by a motion model) starts the search. A track is
    ok when Lucas-Kanade converged both ways, the backward result lies within ``fb_max_px`` of
    ``uv`` and the new position is inside the image.
    """
    n = len(uv)
    if n == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, bool)
    new, st1 = _lk(prev_gray, gray, uv, uv if guess_uv is None else guess_uv, params, params.klt_levels)
    back, st2 = _lk(gray, prev_gray, new, uv, params, 1)
    fb = np.linalg.norm(back - uv, axis=1)
    h, w = gray.shape[:2]
    ok = (st1 == 1) & (st2 == 1) & (fb <= params.fb_max_px) & _inside(new, w, h, 1.0)
    return new, ok


@dataclasses.dataclass(frozen=True)
class StereoMatches:
    """Left-right matches of features in a rectified pair (arrays of length N, pixels).

    ``u_right``, ``dy`` (``v_right - v_left``) are raw Lucas-Kanade results; ``converged`` marks
    matches that converged both ways, passed the left-right check and lie inside the image (the
    rig self-check uses those); ``ok`` additionally passes the row limit (around the median row
    offset of the converged matches) and the disparity limits (use these for triangulation).
    ``disparity = u_left - u_right - delta_cx``.
    """

    u_right: F32
    dy: F32
    disparity: F32
    converged: Mask
    ok: Mask


def match_stereo(
    left: npt.NDArray[np.uint8],
    right: npt.NDArray[np.uint8],
    uv: F32,
    params: FeatureParams,
    delta_cx: float = 0.0,
    disparity_guess: F32 | None = None,
) -> StereoMatches:
    """Find left features ``uv`` in the right image of a rectified pair (see :class:`StereoMatches`).

    ``disparity_guess`` (px, NaN = unknown) starts the search at ``u - guess``; unknown guesses
    start at the median of the known ones (0 if none).
    """
    n = len(uv)
    if n == 0:
        empty = np.zeros(0, np.float32)
        return StereoMatches(empty, empty, empty, np.zeros(0, bool), np.zeros(0, bool))
    guess = np.full(n, np.nan, np.float32) if disparity_guess is None else disparity_guess.astype(np.float32)
    guided = np.isfinite(guess)
    start = uv.copy()
    start[:, 0] -= np.where(guided, guess, np.median(guess[guided]) if guided.any() else 0.0) + np.float32(
        delta_cx
    )
    pr = np.empty((n, 2), np.float32)
    st1 = np.zeros(n, np.uint8)
    for rows, levels in ((guided, params.stereo_levels_guided), (~guided, params.stereo_levels)):
        if rows.any():
            pr[rows], st1[rows] = _lk(left, right, uv[rows], start[rows], params, levels)
    back, st2 = _lk(right, left, pr, uv, params, 1)
    lr = np.linalg.norm(back - uv, axis=1)
    h, w = right.shape[:2]
    converged = (st1 == 1) & (st2 == 1) & (lr <= params.lr_max_px) & _inside(pr, w, h, 1.0)
    dy = pr[:, 1] - uv[:, 1]
    disparity = uv[:, 0] - pr[:, 0] - np.float32(delta_cx)
    # rows are compared around the pair's median row offset: a slightly mis-rectified (pitched) rig
    # keeps its matches (and the rig self-check reports the offset)
    dy_centre = float(np.median(dy[converged])) if converged.sum() >= _MIN_FOR_ROW_OFFSET else 0.0
    ok = (
        converged
        & (np.abs(dy - dy_centre) <= params.stereo_max_dy_px)
        & (disparity >= params.min_disparity_px)
        & (disparity <= params.max_disparity_px)
    )
    return StereoMatches(pr[:, 0].copy(), dy, disparity, converged, ok)


def triangulate(
    uv: npt.NDArray[np.floating],
    disparity_px: npt.NDArray[np.floating],
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    baseline_m: float,
) -> F64:
    """Points (N, 3) in the left optical frame (m) from left pixels and disparities (NaN where d <= 0)."""
    d = np.asarray(disparity_px, np.float64)
    with np.errstate(divide='ignore', invalid='ignore'):
        z = np.where(d > 0, fx * baseline_m / d, np.nan)
    x = (uv[:, 0].astype(np.float64) - cx) * z / fx
    y = (uv[:, 1].astype(np.float64) - cy) * z / fy
    return np.stack([x, y, z], axis=1)


@dataclasses.dataclass(frozen=True)
class PatchTemplates:
    """Reference patches of features for affine alignment (:func:`make_templates`, :func:`align_affine`).

    ``patch`` (N, P) float32: the feature's grey values on a ``side x side`` grid around where it was
    first seen, normalised to zero mean and unit variance (P = side^2); ``steepest`` (N, 6, P) and
    ``hessian_inv`` (N, 6, 6): the inverse-compositional Gauss-Newton terms of the affine warp;
    ``ok`` (N,): the patch has texture enough to align (a well-conditioned Hessian).
    """

    side: int
    patch: npt.NDArray[np.float32]
    steepest: npt.NDArray[np.float32]
    hessian_inv: npt.NDArray[np.float32]
    ok: Mask

    def __len__(self) -> int:
        return len(self.patch)

    def take(self, rows: npt.NDArray[np.bool_] | npt.NDArray[np.intp]) -> PatchTemplates:
        """The templates of the selected rows."""
        return PatchTemplates(
            self.side, self.patch[rows], self.steepest[rows], self.hessian_inv[rows], self.ok[rows]
        )

    @staticmethod
    def empty(side: int) -> PatchTemplates:
        """No templates."""
        p = side * side
        return PatchTemplates(
            side,
            np.zeros((0, p), np.float32),
            np.zeros((0, 6, p), np.float32),
            np.zeros((0, 6, 6), np.float32),
            np.zeros(0, bool),
        )

    def append(self, other: PatchTemplates) -> PatchTemplates:
        """These rows, then other's."""
        return PatchTemplates(
            self.side,
            np.concatenate([self.patch, other.patch]),
            np.concatenate([self.steepest, other.steepest]),
            np.concatenate([self.hessian_inv, other.hessian_inv]),
            np.concatenate([self.ok, other.ok]),
        )


def _grid(side: int) -> tuple[F32, F32]:
    """Template coordinates (x, y), each (P,), of a ``side x side`` grid centred on 0."""
    xs = np.arange(side, dtype=np.float32) - np.float32((side - 1) / 2)
    gx, gy = np.meshgrid(xs, xs)
    return gx.ravel(), gy.ravel()


def _sample(gray: npt.NDArray[np.uint8], x: F32, y: F32) -> F32:
    """Bilinear grey values at pixel coordinates x, y (N, P) -> (N, P) float32 (edge pixels repeated)."""
    if x.shape[0] == 0:
        return np.zeros(x.shape, np.float32)
    out = cv2.remap(gray, x, y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return np.asarray(out, np.float32)


def _normalise(v: F32) -> tuple[F32, F32]:
    """Rows to zero mean and unit variance; (normalised, standard deviation per row)."""
    v = v - v.mean(axis=1, keepdims=True)
    sd = np.sqrt((v * v).mean(axis=1, keepdims=True))
    return v / np.maximum(sd, 1e-3), sd[:, 0]


def make_templates(gray: npt.NDArray[np.uint8], uv: F32, side: int, min_std: float = 2.0) -> PatchTemplates:
    """Templates of features ``uv`` (N, 2) in ``gray``: ``side x side`` patches (side odd), grey-normalised.

    A patch whose grey standard deviation is below ``min_std`` grey levels, or whose translation
    block of the Hessian is ill-conditioned (an edge: one direction unconstrained), is marked not ok.
    """
    n = len(uv)
    ex, ey = _grid(side + 2)  # one pixel more on each side for the central differences
    raw = _sample(gray, (uv[:, :1] + ex[None]).astype(np.float32), (uv[:, 1:] + ey[None]).astype(np.float32))
    img = raw.reshape(n, side + 2, side + 2)
    patch, std = _normalise(img[:, 1:-1, 1:-1].reshape(n, -1))
    scale = (1.0 / np.maximum(std, 1e-3))[:, None]
    gx = (0.5 * (img[:, 1:-1, 2:] - img[:, 1:-1, :-2])).reshape(n, -1) * scale
    gy = (0.5 * (img[:, 2:, 1:-1] - img[:, :-2, 1:-1])).reshape(n, -1) * scale
    x, y = _grid(side)
    sd = np.stack([gx * x, gy * x, gx * y, gy * y, gx, gy], axis=1).astype(np.float32)  # (N, 6, P)
    H = (sd @ sd.transpose(0, 2, 1)).astype(np.float64)
    Ht = H[:, 4:, 4:]  # translation block: the Shi-Tomasi matrix of the normalised patch
    spread = np.sqrt((Ht[:, 0, 0] - Ht[:, 1, 1]) ** 2 + 4 * Ht[:, 0, 1] ** 2)
    eig_min = 0.5 * (Ht[:, 0, 0] + Ht[:, 1, 1] - spread)
    ok = (std >= min_std) & (eig_min > 1e-2 * side * side)
    H_inv = np.linalg.inv(H + np.eye(6)[None] * 1e-3 * side * side).astype(np.float32)
    return PatchTemplates(side, patch.astype(np.float32), sd, H_inv, ok)


@dataclasses.dataclass(frozen=True)
class AffineFit:
    """Result of :func:`align_affine`.

    ``uv`` (N, 2), ``A`` (N, 2, 2) the local affine from template to image, ``zncc`` (N,) the
    normalised cross-correlation at the end, ``ok`` (N,) converged inside the image with a plausible
    warp.
    """

    uv: F32
    A: npt.NDArray[np.float32]
    zncc: F32
    ok: Mask


def _warp_points(M: npt.NDArray[np.float32], x: F32, y: F32) -> tuple[F32, F32]:
    """Image coordinates (N, P) of template coordinates x, y under the affines M (N, 2, 3)."""
    px = M[:, 0, :1] * x + M[:, 0, 1:2] * y + M[:, 0, 2:]
    py = M[:, 1, :1] * x + M[:, 1, 1:2] * y + M[:, 1, 2:]
    return px, py


def align_affine(
    gray: npt.NDArray[np.uint8],
    templates: PatchTemplates,
    uv: F32,
    A: npt.NDArray[np.float32],
    iterations: int = 10,
    min_zncc: float = 0.8,
    max_shift_px: float = 2.0,
) -> AffineFit:
    """Align the templates in ``gray`` starting at ``uv`` (N, 2) with local affines ``A`` (N, 2, 2).

    Inverse-compositional Gauss-Newton on the six affine parameters with grey values normalised per
    patch (gain and bias free). Frame-to-frame Lucas-Kanade re-centres on the previous frame's patch
    and drifts when the patch grows or turns (a point the camera approaches); a template stays the
    feature's first appearance, so its position does not drift. ``ok``: the template is usable, the
    final ZNCC is at least ``min_zncc``, the position moved at most ``max_shift_px`` from ``uv``, and
    the warp keeps a sane shape (singular values 0.33-3, no reflection) inside the image.
    """
    n = len(uv)
    x, y = _grid(templates.side)
    M = np.zeros((n, 2, 3), np.float32)
    M[:, :, :2] = A
    M[:, :, 2] = uv
    active = np.arange(n)
    for _ in range(iterations):
        if not len(active):
            break
        Ma = M[active]
        warped, _ = _normalise(_sample(gray, *_warp_points(Ma, x, y)))
        b = templates.steepest[active] @ (warped - templates.patch[active])[:, :, None]
        dp = (templates.hessian_inv[active] @ b)[:, :, 0]
        # W(x; dp) = B x + c with B = I + [[p1, p3], [p2, p4]], c = (p5, p6); M <- M o W(dp)^-1:
        # A <- A B^-1, t <- t - A B^-1 c
        a, b_, c_, d = 1 + dp[:, 0], dp[:, 2], dp[:, 1], 1 + dp[:, 3]  # B = [[a, b_], [c_, d]]
        det = a * d - b_ * c_
        Binv = np.stack([np.stack([d, -b_], 1), np.stack([-c_, a], 1)], 1) / det[:, None, None]
        A_new = Ma[:, :, :2] @ Binv
        Ma[:, :, :2] = A_new
        Ma[:, :, 2] -= (A_new @ dp[:, 4:, None])[:, :, 0]
        M[active] = Ma
        active = active[np.abs(dp[:, 4:]).max(axis=1) >= _ALIGN_STEP_PX]
    px, py = _warp_points(M, x, y)
    warped, _ = _normalise(_sample(gray, px, py))
    zncc = (warped * templates.patch).mean(axis=1)
    A_out = M[:, :, :2].copy()
    new_uv = M[:, :, 2].copy()
    sv = np.linalg.svd(A_out.astype(np.float64), compute_uv=False) if n else np.zeros((0, 2))
    det = A_out[:, 0, 0] * A_out[:, 1, 1] - A_out[:, 0, 1] * A_out[:, 1, 0]
    h, w = gray.shape[:2]
    inside = (px.min(axis=1, initial=np.inf) >= 0) & (py.min(axis=1, initial=np.inf) >= 0) & (
        px.max(axis=1, initial=-np.inf) <= w - 1) & (py.max(axis=1, initial=-np.inf) <= h - 1)
    ok = (
        templates.ok
        & np.isfinite(new_uv).all(axis=1)
        & (zncc >= min_zncc)
        & (np.linalg.norm(new_uv - uv, axis=1) <= max_shift_px)
        & (det > 0)
        & (sv[:, 0] < 3.0)
        & (sv[:, -1] > 0.33)
        & inside
    )
    return AffineFit(new_uv.astype(np.float32), A_out.astype(np.float32), zncc.astype(np.float32), ok)
