"""The inspect report as a Rerun recording (.rrd): same tables, frames, trajectories, clouds, series.

Timeline ``time``: seconds since the first stamp of the bag (header stamps), as in the HTML
report. Entity paths: ``report/*`` (text tables), ``frames/<topic>``, ``trajectory/<topic>``
(3-D line strips, metres, in their frame_id; estimates aligned onto the ground truth as in the
HTML), ``plots/height|error/<topic>`` (scalars, m), ``clouds/<topic>`` (points, metres, the
cloud's frame), ``diagnostics/<status>/<key>``, ``state/<status>`` (tracking state as its index
in ``TRACKING_STATES``: 0 OK, 1 FEW_FEATURES, 2 RECOVERING, 3 LOST), ``features/<topic>``
(the features/image frames).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np

from mvg_ros.errors import MvgError
from mvg_ros.report import plots
from mvg_ros.report.content import TRACKING_STATES, Report

__all__ = ['check_available', 'write_rrd']


def check_available() -> Any:
    """Import rerun (the rerun-sdk package) or raise MvgError saying how to install it."""
    try:
        import rerun
    except ImportError as exc:
        raise MvgError(
            f'--rerun needs the rerun-sdk package (pip install -r requirements.txt): {exc}'
        ) from exc
    return rerun


def _path(*parts: str) -> str:
    return '/'.join(re.sub(r'[^A-Za-z0-9_.-]+', '_', p).strip('_') or '_' for p in parts)


def _markdown_table(head: list[str], rows: list[list[str]]) -> str:
    lines = ['| ' + ' | '.join(head) + ' |', '|' + '---|' * len(head)]
    lines += ['| ' + ' | '.join(r) + ' |' for r in rows]
    return '\n'.join(lines)


def write_rrd(report: Report, path: str | Path) -> None:
    """Write report into a Rerun recording file at path."""
    rr = check_available()
    t0 = report.t0_ns
    rec = rr.RecordingStream('mvg_ros_inspect')
    rec.save(str(path))

    def at(stamp_ns: int) -> None:
        rec.set_time('time', duration=(stamp_ns - t0) * 1e-9)

    topics = _markdown_table(
        ['topic', 'type', 'count', 'rate [Hz]', 'median gap [ms]', 'max gap [ms]'],
        [
            [
                topic,
                r.msgtype,
                str(r.count),
                f'{r.rate_hz:.2f}',
                f'{r.gap_median_ms:.2f}',
                f'{r.gap_max_ms:.2f}',
            ]
            for topic, r in report.topics.items()
        ],
    )
    offsets = _markdown_table(
        ['A', 'B', 'messages', 'exact', 'median |offset| [ms]', 'max |offset| [ms]'],
        [
            [o.a, o.b, str(o.pairs), str(o.exact), f'{o.median_ms:.3f}', f'{o.max_ms:.3f}']
            for o in report.offsets
        ],
    )
    states = _markdown_table(
        ['status', 'state', 'samples', 'time [s]'],
        [
            [name, state, str(n), f'{sec:.2f}']
            for name in sorted(report.states)
            for state, (n, sec) in report.state_time(name).items()
        ],
    )
    missing = '\n'.join(f'- {k}: not in this bag ({v})' for k, v in report.missing.items())
    text = (
        f'# {report.bag}\n\n## Topics\n\n{topics}\n\n## Stereo input offsets\n\n{offsets}\n\n'
        f'## Tracking state\n\n{states}\n\n{missing}\n'
    )
    rec.log('report/summary', rr.TextDocument(text, media_type='text/markdown'), static=True)

    disp_range = plots.robust_range([f for r in report.strip if r.kind == 'disparity' for f in r.frames])
    for row in report.strip:
        entity = _path('frames', row.label)
        for stamp_ns, frame in zip(report.strip_stamps_ns, row.frames, strict=False):
            if frame is None:
                continue
            at(stamp_ns)
            if row.kind == 'gray':
                rec.log(entity, rr.Image(frame))
            elif row.kind == 'depth':
                rec.log(entity, rr.DepthImage(np.nan_to_num(frame, nan=0.0), meter=1.0, colormap='viridis'))
            else:
                rec.log(entity, rr.Image(plots.colorize(frame, *disp_range, plots.CMAPS['disparity'])))

    for topic, (stamps, _) in report.trajectories.items():
        xyz = report.drawn(topic)
        rec.log(_path('trajectory', topic), rr.LineStrips3D([xyz]), static=True)
        for stamp_ns, z in zip(stamps, xyz[:, 2], strict=True):
            at(int(stamp_ns))
            rec.log(_path('plots', 'height', topic), rr.Scalars(float(z)))
    for topic, (stamps, err) in report.errors.items():
        for stamp_ns, e in zip(stamps, err, strict=True):
            at(int(stamp_ns))
            rec.log(_path('plots', 'error', topic), rr.Scalars(float(e)))

    for f in report.features:
        at(f.stamp_ns)
        rec.log(_path('features', f.topic), rr.Image(f.rgb))
    for name, (stamps_ns, values) in report.states.items():
        for stamp_ns, state in zip(stamps_ns, values, strict=True):
            at(stamp_ns)
            rec.log(_path('state', name), rr.Scalars(float(TRACKING_STATES.index(state))))

    for cloud in report.clouds:
        pts = np.asarray(cloud.xyz, dtype=np.float32).reshape(-1, 3)
        keep = np.isfinite(pts).all(axis=1)
        colours = None if cloud.rgb is None else np.asarray(cloud.rgb, dtype=np.uint8).reshape(-1, 3)[keep]
        at(cloud.stamp_ns)
        rec.log(_path('clouds', cloud.label), rr.Points3D(pts[keep], colors=colours))

    for name, series in report.diagnostics.items():
        for key, (stamps_ns, values) in series.values.items():
            for stamp_ns, value in zip(stamps_ns, values, strict=True):
                at(stamp_ns)
                rec.log(_path('diagnostics', name, key), rr.Scalars(value))
        for stamp_ns, level in zip(*series.levels, strict=True):
            at(stamp_ns)
            rec.log(_path('diagnostics', name, 'level'), rr.Scalars(float(level)))
    rec.flush()
    rec.disconnect()
