"""inspect's plots: robust colour and axis limits, diagnostic levels coloured only when not OK."""

import numpy as np
from matplotlib.figure import Figure

from mvg_ros.report import plots


def test_robust_range_ignores_a_far_tail_but_keeps_a_compact_range():
    rng = np.random.default_rng(1)
    depth = rng.gamma(3.0, 6.0, (120, 160))  # median ~16 m, like KITTI
    depth.flat[:400] = rng.uniform(150.0, 200.0, 400)  # near-zero disparities
    depth[0, :5] = np.nan
    lo, hi = plots.robust_range([depth])
    assert 0 < lo < 5 and 40 < hi < 70  # not 0..200
    disparity = rng.uniform(0.0, 64.0, (50, 50))
    lo, hi = plots.robust_range([disparity])
    p1, p99 = np.percentile(disparity, [1, 99])
    assert (lo, hi) == (p1, p99)  # no tail: the 1..99 % range stays
    assert plots.robust_range([np.full(4, np.nan), None]) == (0.0, 1.0)
    assert plots.robust_range([np.full(9, 3.0)]) == (3.0, 4.0)


def test_cloud_top_view_limits_hold_the_street_not_the_far_points(tmp_path, monkeypatch):
    rng = np.random.default_rng(2)
    n = 20000
    pts = np.stack([rng.uniform(-8, 8, n), rng.uniform(-1, 2, n), rng.uniform(1, 40, n)], axis=1)
    pts[:30, 2] = rng.uniform(300, 700, 30)
    pts[30:40, 0] = rng.uniform(200, 300, 10)
    seen = {}
    real_save = plots._save

    def save(fig, path):
        seen['axes'] = fig.axes
        return real_save(fig, path)

    monkeypatch.setattr(plots, '_save', save)
    plots.plot_cloud_views(pts, None, tmp_path / 'c.png', 'street')
    top = seen['axes'][0]
    x0, x1 = top.get_xlim()
    y0, y1 = top.get_ylim()
    assert -10 < x0 < -7 and 7 < x1 < 10 and y0 <= 0 and 38 < y1 < 45
    assert '40 far points off the axes' in top.get_title()


def test_level_panel_colours_only_non_ok_stretches(tmp_path, monkeypatch):
    figs = []
    real_save = plots._save
    monkeypatch.setattr(plots, '_save', lambda fig, path: (figs.append(fig), real_save(fig, path))[1])
    t = np.arange(10.0)
    plots.plot_diagnostics(
        'n', {'ms': (t, t)}, (t, np.array([0, 0, 1, 1, 0, 2, 2, 0, 0, 3])), tmp_path / 'a.png'
    )
    plots.plot_diagnostics('n', {'ms': (t, t)}, (t, np.zeros(10, int)), tmp_path / 'b.png')

    def spans(fig: Figure):
        level_ax = fig.axes[1]
        return [(p.get_facecolor()[:3], p.get_x()) for p in level_ax.patches]

    import matplotlib.colors as mcolors

    def level_of(rgb):
        return next(
            lvl for lvl, c in plots.LEVEL_COLOURS.items() if np.allclose(mcolors.to_rgb(c), rgb, atol=1e-3)
        )

    got = [(level_of(rgb), x) for rgb, x in spans(figs[0])]
    assert got == [(1, 2.0), (1, 3.0), (2, 5.0), (2, 6.0), (3, 9.0)]
    assert 'not OK' in figs[0].axes[1].get_title()
    assert spans(figs[1]) == [] and 'always OK' in figs[1].axes[1].get_title()
