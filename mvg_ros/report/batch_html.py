"""index.html of `mvg-ros batch`: a sortable table of the result rows and one chart per metric.

One self-contained file (inline CSS, a few lines of JavaScript for sorting, inline SVG charts),
written without matplotlib: a batch of hundreds of bags has dozens of metrics, and an SVG bar
chart per metric costs microseconds where a matplotlib figure costs ~0.1 s.
"""

from __future__ import annotations

import html
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

__all__ = ['write_index', 'write_batch_index', 'metric_chart']

#: bar colours of the parameter sets (matplotlib's tab10)
PALETTE = (
    '#1f77b4', '#ff7f0e', '#2ca02c', '#d62728', '#9467bd',
    '#8c564b', '#e377c2', '#7f7f7f', '#bcbd22', '#17becf',
)  # fmt: skip

_SORT_JS = """
document.querySelectorAll('table.sortable th').forEach(function (th, col) {
  th.addEventListener('click', function () {
    var table = th.closest('table'), body = table.tBodies[0];
    var rows = Array.prototype.slice.call(body.rows);
    var asc = th.getAttribute('data-order') !== 'asc';
    table.querySelectorAll('th').forEach(function (h) { h.removeAttribute('data-order'); });
    th.setAttribute('data-order', asc ? 'asc' : 'desc');
    function key(r) {
      var c = r.cells[col], v = c.getAttribute('data-v');
      return v === null ? c.textContent : v;
    }
    rows.sort(function (a, b) {
      var x = key(a), y = key(b), nx = parseFloat(x), ny = parseFloat(y);
      var numeric = x !== '' && y !== '' && !isNaN(nx) && !isNaN(ny);
      var d = numeric ? nx - ny : (x < y ? -1 : x > y ? 1 : 0);
      if (x === '' || y === '') d = x === '' ? (y === '' ? 0 : 1) : -1;  // empty cells last
      return asc ? d : -d;
    });
    rows.forEach(function (r) { body.appendChild(r); });
  });
});
"""

_CSS = """
body { font-family: sans-serif; margin: 1.5em; }
table.sortable { border-collapse: collapse; font-size: 12px; }
table.sortable th, table.sortable td { border: 1px solid #ccc; padding: 2px 6px; white-space: nowrap; }
table.sortable th { background: #eee; cursor: pointer; position: sticky; top: 0; }
table.sortable th[data-order=asc]::after { content: ' \\25B2'; }
table.sortable th[data-order=desc]::after { content: ' \\25BC'; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
tr.error td { background: #fde0e0; }
td.err { max-width: 32em; overflow: hidden; text-overflow: ellipsis; }
.charts { display: flex; flex-wrap: wrap; gap: 1em; }
.chart { border: 1px solid #ddd; padding: 4px; }
.scroll { overflow-x: auto; max-height: 70vh; }
"""


def _num(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return float(value) if math.isfinite(value) else None


def _cell(value: Any) -> str:
    if isinstance(value, float):
        text = f'{value:.6g}' if math.isfinite(value) else 'nan'
        return f'<td class="num" data-v="{value!r}">{text}</td>'
    if value is None:
        return '<td class="num" data-v="">nan</td>'
    if isinstance(value, int) and not isinstance(value, bool):
        return f'<td class="num" data-v="{value}">{value}</td>'
    return f'<td>{html.escape(str(value))}</td>'


def _error_cell(text: Any) -> str:
    t = html.escape(str(text))
    return f'<td class="err" title="{t}">{t}</td>'


def metric_chart(
    metric: str, rows: Sequence[Mapping[str, Any]], bags: Sequence[str], sets: Sequence[str]
) -> str:
    """An SVG grouped bar chart of ``metric``: one group per bag, one bar per parameter set."""
    values = {(r['bag'], r['param_set']): _num(r.get(metric)) for r in rows}
    finite = [v for v in values.values() if v is not None]
    if not finite:
        return ''
    lo, hi = min(0.0, min(finite)), max(0.0, max(finite))
    if hi == lo:
        hi = lo + 1.0
    bar_w = 10 if len(sets) > 1 else 16
    group_w = bar_w * len(sets) + 8
    left, top, plot_h, label_h = 60, 22, 140, 70
    width = max(260, left + group_w * len(bags) + 10)
    height = top + plot_h + label_h

    def y(v: float) -> float:
        return top + (hi - v) / (hi - lo) * plot_h

    parts = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" font-size="10">',
        f'<text x="{left}" y="14" font-weight="bold" font-size="12">{html.escape(metric)}</text>',
        f'<line x1="{left}" y1="{y(0):.1f}" x2="{width - 5}" y2="{y(0):.1f}" stroke="#444"/>',
    ]
    for tick in (lo, (lo + hi) / 2, hi):
        parts.append(
            f'<text x="{left - 4}" y="{y(tick) + 3:.1f}" text-anchor="end">{tick:.4g}</text>'
            f'<line x1="{left - 2}" y1="{y(tick):.1f}" x2="{width - 5}" y2="{y(tick):.1f}" stroke="#eee"/>'
        )
    for gi, bag in enumerate(bags):
        x0 = left + 4 + gi * group_w
        for si, ps in enumerate(sets):
            v = values.get((bag, ps))
            if v is None:
                continue
            y0, y1 = sorted((y(0), y(v)))
            colour = PALETTE[si % len(PALETTE)]
            tip = html.escape(f'{bag} {ps}: {metric} = {v:.6g}')
            parts.append(
                f'<rect x="{x0 + si * bar_w}" y="{y0:.1f}" width="{bar_w - 1}" '
                f'height="{max(y1 - y0, 0.5):.1f}" '
                f'fill="{colour}"><title>{tip}</title></rect>'
            )
        cx = x0 + bar_w * len(sets) / 2
        ly = top + plot_h + 8
        parts.append(
            f'<text x="{cx:.1f}" y="{ly}" transform="rotate(45 {cx:.1f} {ly})">{html.escape(bag)}</text>'
        )
    parts.append('</svg>')
    return ''.join(parts)


def write_index(
    path: Path,
    columns: Sequence[str],
    rows: Sequence[Mapping[str, Any]],
    metrics: Sequence[str],
    title: str = 'mvg-ros batch',
    meta: Mapping[str, Any] | None = None,
) -> None:
    """Write the page to ``path`` (atomically)."""
    bags = list(dict.fromkeys(r['bag'] for r in rows))
    sets = list(dict.fromkeys(r['param_set'] for r in rows))
    n_err = sum(r.get('status') != 'ok' for r in rows)
    out = [
        '<!DOCTYPE html><html><head><meta charset="utf-8">',
        f'<title>{html.escape(title)}</title><style>{_CSS}</style></head><body>',
        f'<h1>{html.escape(title)}</h1>',
        f'<p>{len(rows)} tasks: {len(bags)} bags x {len(sets)} parameter sets; {len(rows) - n_err} ok, '
        f'{n_err} error. Nodes: {html.escape(", ".join((meta or {}).get("nodes", [])))}. '
        'Click a column header to sort.</p>',
        '<div class="scroll"><table class="sortable"><thead><tr>',
        ''.join(f'<th>{html.escape(c)}</th>' for c in columns),
        '</tr></thead><tbody>',
    ]
    for r in rows:
        cls = ' class="error"' if r.get('status') != 'ok' else ''
        out.append(
            f'<tr{cls}>'
            + ''.join(
                _error_cell(r[c]) if c == 'error' else _cell(r[c]) if c in r else '<td data-v=""></td>'
                for c in columns
            )
            + '</tr>'
        )
    out.append('</tbody></table></div>')
    if len(sets) > 1:
        legend = ' '.join(
            f'<span style="color:{PALETTE[i % len(PALETTE)]}">&#9632;</span> {html.escape(s)}'
            for i, s in enumerate(sets)
        )
        out.append(f'<h2>Metrics per bag</h2><p>Parameter sets: {legend}</p>')
    else:
        out.append('<h2>Metrics per bag</h2>')
    out.append('<div class="charts">')
    for metric in metrics:
        chart = metric_chart(metric, rows, bags, sets)
        if chart:
            out.append(f'<div class="chart" id="m-{html.escape(metric)}">{chart}</div>')
    out.append(f'</div><script>{_SORT_JS}</script></body></html>\n')
    tmp = path.with_name(f'.{path.name}.{os.getpid()}.tmp')
    tmp.write_text('\n'.join(out))
    os.replace(tmp, path)


def write_batch_index(out_dir: Path, rows: Sequence[Mapping[str, Any]], meta: Mapping[str, Any]) -> Path:
    """``out_dir/index.html`` of a batch's result rows (the columns of results.csv); returns its path."""
    from mvg_ros.bag.batch import BASE_COLUMNS, metric_columns

    metrics = metric_columns(rows)
    path = Path(out_dir) / 'index.html'
    columns = list(BASE_COLUMNS) + metrics
    write_index(path, columns, rows, metrics, title=f'mvg-ros batch: {out_dir}', meta=meta)
    return path
