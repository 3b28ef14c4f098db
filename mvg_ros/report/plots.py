"""Report figures from arrays (no rclpy, no bags): matplotlib Agg, one PNG per call.

Every function takes plain numpy arrays (times in seconds from the bag start, positions in
metres, disparity in pixels, depth in metres), writes one PNG and returns its (width, height)
in pixels as read back from the file.
"""

from __future__ import annotations

import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib import colormaps
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import Colormap
from matplotlib.figure import Figure

from mvg_ros.errors import MvgError

__all__ = [
    'StripRow',
    'robust_range',
    'colorize',
    'png_size',
    'plot_image_strip',
    'plot_trajectories',
    'plot_errors',
    'plot_error_components',
    'series_colours',
    'SERIES_COLOURS',
    'GT_COLOUR',
    'plot_cloud_views',
    'plot_diagnostics',
    'plot_states',
    'plot_image_grid',
]

DPI = 100
MAX_CLOUD_POINTS = 60000
_PNG_MAGIC = b'\x89PNG\r\n\x1a\n'
CMAPS = {'disparity': 'turbo', 'depth': 'viridis_r', 'gray': 'gray'}  # per StripRow kind


def png_size(path: str | Path) -> tuple[int, int]:
    """(width, height) of a PNG from its IHDR chunk; MvgError if the file is not a PNG."""
    with open(path, 'rb') as f:
        head = f.read(24)
    if len(head) < 24 or head[:8] != _PNG_MAGIC or head[12:16] != b'IHDR':
        raise MvgError(f'{path}: not a PNG file')
    width, height = struct.unpack('>II', head[16:24])
    return int(width), int(height)


def _save(fig: Figure, path: str | Path) -> tuple[int, int]:
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=DPI, format='png')
    return png_size(path)


@dataclass
class StripRow:
    """One row of the frame strip: a topic's frames at the chosen stamps.

    kind: 'gray' (camera image, uint8), 'disparity' (px) or 'depth' (m); None marks a frame the
    topic does not have. NaN pixels are invalid and drawn in the 'invalid' colour.
    """

    label: str
    kind: str
    frames: list[np.ndarray | None] = field(default_factory=list)


def robust_range(values: Sequence[np.ndarray | None]) -> tuple[float, float]:
    """A shared colour range of the finite values of all arrays that a few extreme values cannot stretch.

    Tukey's fences (Q1 - 1.5 IQR, Q3 + 1.5 IQR), kept within the 1st..99th percentile: a KITTI
    depth image, median 16 m with a tail to 200 m from near-zero disparities, gets about 3-60 m
    instead of 0-200 m; a disparity image, which has no such tail, keeps its 1..99 % range.
    (0, 1) if there is no finite value. Values outside the range show in the end colours.
    """
    finite = [v[np.isfinite(v)] for v in values if v is not None]
    allv = np.concatenate(finite) if finite else np.zeros(0)
    if allv.size == 0:
        return 0.0, 1.0
    p1, q1, q3, p99 = np.percentile(allv, [1.0, 25.0, 75.0, 99.0])
    iqr = q3 - q1
    lo, hi = max(p1, q1 - 1.5 * iqr), min(p99, q3 + 1.5 * iqr)
    if hi <= lo:
        hi = lo + 1.0
    return float(lo), float(hi)


def _robust_limits(values: np.ndarray, margin: float = 0.05) -> tuple[float, float]:
    """Axis limits holding the bulk of ``values`` (robust_range, plus a margin)."""
    lo, hi = robust_range([values])
    pad = (hi - lo) * margin
    return lo - pad, hi + pad


def plot_image_strip(
    rows: Sequence[StripRow],
    col_titles: Sequence[str],
    path: str | Path,
    shared_range: Mapping[str, tuple[float, float]] | None = None,
) -> tuple[int, int]:
    """Grid of frames: one row per topic, one column per chosen stamp, a colour bar per row.

    Disparity rows share one colour range (so estimate and ground truth compare by colour)
    unless shared_range gives ranges per kind; depth rows share another.
    """
    if not rows or not col_titles:
        raise MvgError('frame strip: no rows or no frames to draw')
    ncols = len(col_titles)
    ranges = dict(shared_range or {})
    for kind in ('disparity', 'depth'):
        if kind not in ranges:
            frames = [f for r in rows if r.kind == kind for f in r.frames if f is not None]
            ranges[kind] = robust_range(frames)
    aspect = 0.75
    for r in rows:
        sample = next((f for f in r.frames if f is not None), None)
        if sample is not None:
            aspect = sample.shape[0] / sample.shape[1]
            break
    cell_w = 3.2
    fig = Figure(figsize=(cell_w * ncols + 1.4, (cell_w * aspect + 0.5) * len(rows) + 0.6))
    grid = fig.add_gridspec(
        len(rows),
        ncols + 1,
        width_ratios=[1.0] * ncols + [0.05],
        left=0.02,
        right=0.93,
        top=0.93,
        bottom=0.03,
        wspace=0.05,
        hspace=0.15,
    )
    units = {'disparity': 'disparity [px]', 'depth': 'depth [m]', 'gray': 'intensity'}
    for i, row in enumerate(rows):
        lo, hi = ranges.get(row.kind, (0.0, 255.0))
        im = None
        for j in range(ncols):
            ax = fig.add_subplot(grid[i, j])
            ax.set_xticks([])
            ax.set_yticks([])
            frame = row.frames[j] if j < len(row.frames) else None
            if j == 0:
                ax.set_ylabel(row.label, fontsize=8)
            if i == 0:
                ax.set_title(col_titles[j], fontsize=9)
            if frame is None:
                ax.text(0.5, 0.5, 'no frame', ha='center', va='center', transform=ax.transAxes)
                continue
            img = np.ma.masked_invalid(frame.astype(np.float32))
            cmap = _cmap(CMAPS.get(row.kind, 'gray'))
            if row.kind == 'gray':
                im = ax.imshow(img, cmap=cmap, vmin=0, vmax=255 if frame.dtype == np.uint8 else None)
            else:
                im = ax.imshow(img, cmap=cmap, vmin=lo, vmax=hi, interpolation='nearest')
                valid = float(np.isfinite(frame).mean() * 100.0)
                ax.text(
                    0.01,
                    0.01,
                    f'valid {valid:.0f}%',
                    fontsize=7,
                    color='white',
                    transform=ax.transAxes,
                    bbox={'facecolor': 'black', 'alpha': 0.5, 'pad': 1, 'linewidth': 0},
                )
        if im is not None:
            cax = fig.add_subplot(grid[i, ncols])
            bar = fig.colorbar(im, cax=cax)
            bar.set_label(units.get(row.kind, ''), fontsize=8)
            bar.ax.tick_params(labelsize=7)
    fig.suptitle('Frames at chosen stamps (invalid pixels in grey)', fontsize=10)
    return _save(fig, path)


def colorize(values: np.ndarray, lo: float, hi: float, cmap: str = 'turbo') -> np.ndarray:
    """uint8 RGB (H,W,3) of values mapped linearly from [lo, hi] through cmap; NaN in the 'invalid' grey."""
    norm = (np.asarray(values, dtype=np.float32) - np.float32(lo)) / np.float32(hi - lo)
    rgba = _cmap(cmap)(np.ma.masked_invalid(norm), bytes=True)
    return np.ascontiguousarray(rgba[..., :3])


def _cmap(name: str) -> Colormap:
    return colormaps[name].with_extremes(bad='0.6')


#: colours of the estimates, in the order of their labels (the ground truth is GT_COLOUR)
SERIES_COLOURS = (
    'tab:blue', 'tab:orange', 'tab:green', 'tab:red', 'tab:purple', 'tab:brown', 'tab:pink', 'tab:olive',
    'tab:cyan',
)  # fmt: skip
GT_COLOUR = 'black'
#: line styles of the estimates in order: a later (thinner) one dashed over an earlier (wider) one
_STYLES = ('-', '--', '-.', ':')


def series_colours(labels: Sequence[str], gt_label: str | None = None) -> dict[str, str]:
    """Colour of each label: the ground truth black, the others SERIES_COLOURS in label order.

    The report gives every figure the same mapping, so a series has one colour everywhere.
    """
    out: dict[str, str] = {}
    others = [label for label in labels if label != gt_label]
    for i, label in enumerate(others):
        out[label] = SERIES_COLOURS[i % len(SERIES_COLOURS)]
    if gt_label is not None and gt_label in labels:
        out[gt_label] = GT_COLOUR
    return {label: out[label] for label in labels}


def _looks_gt(label: str) -> bool:
    return 'ground' in label or 'gt' in label.lower().split('/')


def _colours_for(labels: Sequence[str], colours: Mapping[str, str] | None) -> dict[str, str]:
    if colours is not None and all(label in colours for label in labels):
        return dict(colours)
    return series_colours(labels, next((label for label in labels if _looks_gt(label)), None))


def _line_styles(labels: Sequence[str], colours: Mapping[str, str]) -> dict[str, dict[str, Any]]:
    """The plot keywords of each label, so estimates that coincide stay visible.

    The ground truth is a thin black line on top; the estimates go under it, the first widest and
    solid, each next one thinner, dashed and drawn over the previous (whose colour shows in the
    gaps and along both edges).
    """
    estimates = [label for label in labels if colours.get(label) != GT_COLOUR]
    n = len(estimates)
    out: dict[str, dict[str, Any]] = {}
    for i, label in enumerate(estimates):
        width = 1.6 + 1.6 * (n - 1 - i) if n > 1 else 2.0
        out[label] = {
            'color': colours[label], 'linestyle': _STYLES[i % len(_STYLES)], 'linewidth': min(width, 7.0),
            'zorder': 2 + i,
        }  # fmt: skip
    for label in labels:
        if label not in out:
            out[label] = {'color': GT_COLOUR, 'linestyle': '-', 'linewidth': 1.0, 'zorder': 3 + n}
    return out


def plot_trajectories(
    trajectories: Mapping[str, tuple[np.ndarray, np.ndarray]],
    path: str | Path,
    frame: str = 'odom',
    colours: Mapping[str, str] | None = None,
) -> tuple[int, int]:
    """Top view (x-y, equal axes) and height z over time; trajectories = label -> (t_s (N,), xyz_m (N,3)).

    ``colours``: label -> colour (default :func:`series_colours`, a label with 'ground' or a 'gt'
    part as the ground truth). Estimates that coincide (``path`` and ``odom`` of one node) stay
    visible: see :func:`_line_styles`. Errors too small for equal axes: :func:`plot_error_components`.
    """
    if not trajectories:
        raise MvgError('trajectory plot: no trajectories')
    labels = list(trajectories)
    colours = _colours_for(labels, colours)
    styles = _line_styles(labels, colours)
    fig = Figure(figsize=(12.0, 5.0))
    ax_top, ax_z = fig.subplots(1, 2, gridspec_kw={'width_ratios': [1.1, 1.0]})
    for label, (t_s, xyz) in trajectories.items():
        style = styles[label]
        ax_top.plot(xyz[:, 0], xyz[:, 1], label=label, **style)
        ax_top.plot(xyz[:1, 0], xyz[:1, 1], 'o', color=style['color'], markersize=5, zorder=20)
        ax_z.plot(t_s, xyz[:, 2], label=label, **style)
    ax_top.set_aspect('equal', adjustable='datalim')
    ax_top.set_xlabel(f'x [m] ({frame})')
    ax_top.set_ylabel(f'y [m] ({frame})')
    ax_top.set_title('Trajectory from above (dot = start)')
    ax_top.grid(True, alpha=0.3)
    ax_top.legend(fontsize=8, loc='best')
    ax_z.set_xlabel('time since first stamp [s]')
    ax_z.set_ylabel(f'height z [m] ({frame})')
    ax_z.set_title('Height over time')
    ax_z.grid(True, alpha=0.3)
    ax_z.legend(fontsize=8, loc='best')
    fig.tight_layout()
    return _save(fig, path)


def plot_errors(
    errors: Mapping[str, tuple[np.ndarray, np.ndarray]],
    path: str | Path,
    title: str = 'Position error after SE(3) alignment',
    colours: Mapping[str, str] | None = None,
) -> tuple[int, int]:
    """Position error over time; errors = label -> (t_s (N,), error_m (N,)); colours as plot_trajectories."""
    if not errors:
        raise MvgError('error plot: no error series')
    colours = _colours_for(list(errors), colours)
    styles = _line_styles(list(errors), colours)
    fig = Figure(figsize=(10.0, 4.0))
    ax = fig.add_subplot(1, 1, 1)
    for label, (t_s, err_m) in errors.items():
        rmse = float(np.sqrt(np.mean(np.square(err_m)))) if err_m.size else float('nan')
        ax.plot(t_s, err_m, label=f'{label} (RMSE {rmse:.3g} m)', **styles[label])
    ax.set_xlabel('time since first stamp [s]')
    ax.set_ylabel('position error [m]')
    ax.set_ylim(bottom=0.0)
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc='best')
    fig.tight_layout()
    return _save(fig, path)


def plot_error_components(
    errors: Mapping[str, tuple[np.ndarray, np.ndarray]],
    path: str | Path,
    colours: Mapping[str, str] | None = None,
    frame: str = '',
    title: str = 'Position error over the distance travelled',
) -> tuple[int, int]:
    """The error and its x, y, z components over distance; errors = label -> (distance_m (N,), dxyz_m (N,3)).

    ``dxyz`` = estimate - ground truth in the ground truth's frame, ``distance`` along the ground
    truth. Each panel has its own scale, so a few centimetres after a 60 m drive read as clearly
    as they would after 1 m (the top view's equal axes cannot show them). Colours as
    :func:`plot_trajectories` (coinciding series stay visible the same way); the legend gives the
    final error and its share of the distance.
    """
    if not errors:
        raise MvgError('error plot: no error series')
    colours = _colours_for(list(errors), colours)
    styles = _line_styles(list(errors), colours)
    fig = Figure(figsize=(12.0, 6.5))
    axes = fig.subplots(2, 2, sharex=True).ravel()
    fr = f' ({frame})' if frame else ''
    names = ('|error| [m]', f'x error [m]{fr}', f'y error [m]{fr}', f'z error [m]{fr}')
    for label, (dist_m, dxyz) in errors.items():
        dxyz = np.asarray(dxyz, dtype=np.float64).reshape(-1, 3)
        norm = np.linalg.norm(dxyz, axis=1)
        final = ''
        if norm.size and dist_m.size and dist_m[-1] > 0:
            final = f' (final {norm[-1]:.3g} m = {100.0 * norm[-1] / dist_m[-1]:.2g} % of {dist_m[-1]:.3g} m)'
        for k, (ax, values) in enumerate(zip(axes, (norm, dxyz[:, 0], dxyz[:, 1], dxyz[:, 2]), strict=True)):
            text = label + final if k == 0 else label
            ax.plot(dist_m, values, label=text, **styles[label])
    for ax, name in zip(axes, names, strict=True):
        ax.set_ylabel(name, fontsize=9)
        ax.grid(True, alpha=0.3)
        ax.tick_params(labelsize=8)
        if name.startswith('|'):
            ax.set_ylim(bottom=0.0)
        else:
            ax.axhline(0.0, color='0.5', linewidth=0.8, zorder=0)
    for ax in axes[2:]:
        ax.set_xlabel('distance travelled along the ground truth [m]', fontsize=9)
    axes[0].legend(fontsize=8, loc='best')
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def _scatter(ax: Axes, a: np.ndarray, b: np.ndarray, colour: np.ndarray, fig: Figure, label: str) -> None:
    """Scatter a, b coloured by RGB uint8 (N,3) or by a value (N,) with a colour bar labelled label.

    A value colour uses :func:`robust_range` limits, so a few far points do not wash it out.
    """
    size = float(np.clip(120000.0 / max(a.size, 1), 0.5, 12.0))  # marker area [pt^2] ~ axes area / points
    if colour.ndim == 2:
        ax.scatter(a, b, c=colour / 255.0, s=size, marker='o', linewidths=0)
    else:
        lo, hi = robust_range([colour])
        sc = ax.scatter(a, b, c=colour, cmap='viridis_r', vmin=lo, vmax=hi, s=size, marker='o', linewidths=0)
        fig.colorbar(sc, ax=ax, label=label, extend='both')


def _limit_axes(ax: Axes, a: np.ndarray, b: np.ndarray, include_origin: bool) -> int:
    """Set robust x/y limits for a scatter of a, b; return the points outside them.

    With an equal aspect (``adjustable='box'``) the axes box takes the shape of these limits.
    """
    (x0, x1), (y0, y1) = _robust_limits(a), _robust_limits(b)
    if include_origin:
        x0, x1, y0, y1 = min(x0, 0.0), max(x1, 0.0), min(y0, 0.0), max(y1, 0.0)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    return int(np.count_nonzero((a < x0) | (a > x1) | (b < y0) | (b > y1)))


def plot_cloud_views(
    xyz: np.ndarray,
    rgb: np.ndarray | None,
    path: str | Path,
    title: str,
    optical: bool = True,
    frame: str = '',
) -> tuple[int, int]:
    """A point cloud (metres) from above (orthographic, equal axes) and from the camera (pinhole).

    optical=True: camera optical frame (x right, y down, z forward); optical=False: REP-103 body
    frame (x forward, y left, z up). From above: right vs forward, coloured by rgb if given, else
    by height. From the camera: right/forward vs up/forward (tangent of the viewing angle) for the
    points in front, coloured by forward distance, so the view reads like a depth image.
    """
    pts = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
    keep = np.isfinite(pts).all(axis=1)
    colours = None if rgb is None else np.asarray(rgb, dtype=np.uint8).reshape(-1, 3)[keep]
    pts = pts[keep]
    if pts.shape[0] == 0:
        raise MvgError(f'cloud view {title!r}: no finite points')
    if pts.shape[0] > MAX_CLOUD_POINTS:
        pick = np.linspace(0, pts.shape[0] - 1, MAX_CLOUD_POINTS).astype(np.int64)
        pts = pts[pick]
        colours = None if colours is None else colours[pick]
    if optical:
        right, up, fwd = pts[:, 0], -pts[:, 1], pts[:, 2]
        names = ('x', '-y', 'z')
    else:
        right, up, fwd = -pts[:, 1], pts[:, 2], pts[:, 0]
        names = ('-y', 'z', 'x')
    fig = Figure(figsize=(12.0, 5.0))
    ax_top, ax_cam = fig.subplots(1, 2)
    fr = f' ({frame})' if frame else ''
    _scatter(ax_top, right, fwd, colours if colours is not None else up, fig, f'{names[1]} up [m]')
    ax_top.set_aspect('equal', adjustable='box')
    outside_top = _limit_axes(ax_top, right, fwd, include_origin=True)
    ax_top.set_xlabel(f'{names[0]} right [m]{fr}')
    ax_top.set_ylabel(f'{names[2]} forward [m]{fr}')
    ax_top.set_title(
        'From above'
        + (' (point colours)' if colours is not None else '')
        + (f', {outside_top} far points off the axes' if outside_top else '')
    )
    ax_top.plot([0.0], [0.0], 'r^', markersize=8, label='camera')
    ax_top.legend(fontsize=8, loc='upper right')
    ax_top.grid(True, alpha=0.3)
    front = fwd > 1e-3
    tan_right, tan_up = right[front] / fwd[front], up[front] / fwd[front]
    _scatter(ax_cam, tan_right, tan_up, fwd[front], fig, 'forward distance [m]')
    ax_cam.set_aspect('equal', adjustable='box')
    if tan_right.size:
        _limit_axes(ax_cam, tan_right, tan_up, include_origin=False)
    ax_cam.set_xlabel(f'{names[0]} / {names[2]}  (right, tangent of the angle)')
    ax_cam.set_ylabel(f'{names[1]} / {names[2]}  (up, tangent of the angle)')
    ax_cam.set_title(f'From the camera (pinhole view, {int(front.sum())} points in front)')
    ax_cam.grid(True, alpha=0.3)
    fig.suptitle(f'{title}: {pts.shape[0]} points shown', fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


#: diagnostic level -> colour of its stretches in the level panel (OK has none)
LEVEL_COLOURS = {1: 'tab:orange', 2: 'tab:red', 3: 'tab:purple'}


def plot_diagnostics(
    status_name: str,
    series: Mapping[str, tuple[np.ndarray, np.ndarray]],
    levels: tuple[np.ndarray, np.ndarray] | None,
    path: str | Path,
    max_keys: int | None = 12,
) -> tuple[int, int]:
    """Numeric key/values of one diagnostic status over time, one small panel per key, plus its level.

    series = key -> (t_s, values), drawn in its order (the first ``max_keys``; None: all); levels =
    (t_s, level byte: 0 OK, 1 WARN, 2 ERROR, 3 STALE).
    """
    keys = list(series)[:max_keys]
    panels = len(keys) + (1 if levels is not None else 0)
    if panels == 0:
        raise MvgError(f'diagnostics plot {status_name!r}: no numeric values')
    ncols = min(3, panels)
    nrows = (panels + ncols - 1) // ncols
    fig = Figure(figsize=(4.2 * ncols, 2.6 * nrows + 0.5))
    axes = np.atleast_1d(fig.subplots(nrows, ncols, squeeze=False)).ravel()
    for ax, key in zip(axes, keys, strict=False):
        t_s, values = series[key]
        ax.plot(t_s, values, '.-', linewidth=1.0, markersize=3, label=key)
        ax.set_title(key, fontsize=9)
        ax.set_xlabel('time since first stamp [s]', fontsize=8)
        ax.set_ylabel(key, fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(True, alpha=0.3)
    if levels is not None:
        ax = axes[len(keys)]
        t_lvl, lvl = np.asarray(levels[0], dtype=float), np.asarray(levels[1])
        ax.step(t_lvl, lvl, where='post', color='tab:gray', linewidth=1.0)
        end = t_lvl[-1] + (t_lvl[-1] - t_lvl[0]) * 0.01 if t_lvl.size else 0.0
        for i, level in enumerate(lvl):  # each non-OK stretch in its level's colour
            if int(level) in LEVEL_COLOURS:
                t_next = t_lvl[i + 1] if i + 1 < t_lvl.size else end
                ax.axvspan(t_lvl[i], t_next, color=LEVEL_COLOURS[int(level)], alpha=0.35, linewidth=0)
        ax.set_yticks([0, 1, 2, 3], ['OK', 'WARN', 'ERROR', 'STALE'], fontsize=7)
        ax.set_ylim(-0.3, 3.3)
        bad = int(np.count_nonzero(lvl != 0))
        ax.set_title('level' + (f' ({bad} of {lvl.size} not OK)' if bad else ' (always OK)'), fontsize=9)
        ax.set_xlabel('time since first stamp [s]', fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(True, alpha=0.3)
    for ax in axes[panels:]:
        ax.set_visible(False)
    extra = f' (first {len(keys)} of {len(series)} keys)' if len(series) > len(keys) else ''
    fig.suptitle(f'Diagnostics: {status_name}{extra}', fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def plot_states(
    series: Mapping[str, tuple[np.ndarray, np.ndarray]],
    labels: Sequence[str],
    path: str | Path,
    t_end_s: float,
) -> tuple[int, int]:
    """Step plot of categorical states over time; series = name -> (t_s, index into labels).

    Each sample holds until the next one, the last until t_end_s (seconds since the first stamp).
    """
    if not series:
        raise MvgError('state plot: no state series')
    fig = Figure(figsize=(10.0, 1.2 + 0.45 * len(labels)))
    ax = fig.add_subplot(1, 1, 1)
    for name, (t_s, idx) in series.items():
        t = np.append(t_s, max(t_end_s, float(t_s[-1])))
        y = np.append(idx, idx[-1])
        (line,) = ax.step(t, y, where='post', linewidth=1.5, label=name)
        ax.plot(t_s, idx, '.', color=line.get_color(), markersize=4)
    ax.set_yticks(range(len(labels)), list(labels), fontsize=8)
    ax.set_ylim(-0.5, len(labels) - 0.5)
    ax.set_xlabel('time since first stamp [s]')
    ax.set_title('Tracking state over time (a sample holds until the next)')
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc='best')
    fig.tight_layout()
    return _save(fig, path)


def plot_image_grid(
    images: Sequence[np.ndarray], titles: Sequence[str], path: str | Path, title: str = ''
) -> tuple[int, int]:
    """uint8 RGB (H,W,3) or grey (H,W) images in a grid: 3 columns (2 for images wider than 2:1)."""
    if not images:
        raise MvgError('image grid: no images')
    h, w = images[0].shape[:2]
    ncols = min(len(images), 2 if w > 2 * h else 3)
    nrows = (len(images) + ncols - 1) // ncols
    cell_w = min(w / DPI, 16.0 / ncols)  # at most 1 PNG pixel per image pixel, at most 1600 px wide
    fig = Figure(figsize=(cell_w * ncols, (cell_w * h / w + 0.35) * nrows + 0.4))
    axes = np.atleast_1d(fig.subplots(nrows, ncols, squeeze=False)).ravel()
    for ax, img, text in zip(axes, images, titles, strict=False):
        ax.imshow(img, cmap='gray' if img.ndim == 2 else None, vmin=0, vmax=255, interpolation='antialiased')
        ax.set_title(text, fontsize=8)
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    for ax in axes[len(images) :]:
        ax.set_visible(False)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, path)
