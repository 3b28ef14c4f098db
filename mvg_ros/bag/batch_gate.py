"""The regression gate of `mvg-ros batch --baseline OLD_DIR --tolerance FILE.yaml`.

Each metric named in the tolerance file is compared, per (bag, parameter set), with the
baseline's row; a metric that got worse by more than its tolerance, or that the baseline had
and this run has not (NaN, or the task failed), is a regression.

Tolerance file (YAML), one entry per metric (eval's key names; ``optimized_`` keys too)::

    ate_rmse_m: 0.005             # absolute, in the metric's unit
    drift_trans_pct: 10%          # relative to the baseline value
    density_pct: {tolerance: 1.0, better: higher}
    scale: {tolerance: 0.01, target: 1.0}   # closer to 1 is better
    '*': 0%                       # every other metric of the baseline (optional)

Which way is better: ``better: lower | higher`` or ``target: X``; by default higher for counts
and density (:data:`HIGHER_IS_BETTER`), closer to 1 for scale ratios (:data:`TARGETS`), lower
for everything else (errors, drift, bad-pixel %).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mvg_ros.bag.batch import BASE_COLUMNS, OPTIMIZED_PREFIX
from mvg_ros.errors import ParameterError
from mvg_ros.suggest import did_you_mean

__all__ = [
    'Tolerance',
    'Regression',
    'GateResult',
    'load_tolerances',
    'check_metric_names',
    'compare',
    'HIGHER_IS_BETTER',
    'TARGETS',
]

HIGHER_IS_BETTER = frozenset(
    {
        'density_pct',
        'poses_matched',
        'poses_estimate',
        'essential_count',
        'frames',
        'rpe_pairs',
        'drift_segments',
    }
)
TARGETS = {'scale': 1.0, 'essential_scale_ratio_median': 1.0}
_PCT = re.compile(r'^\s*([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*%\s*$')
WILDCARD = '*'
_ROUNDING = 1e-12  # relative: a difference of binary rounding is not a regression


@dataclass(frozen=True)
class Tolerance:
    """How much worse a metric may get: ``amount`` absolute, or ``relative`` x |baseline|."""

    amount: float = 0.0
    relative: float | None = None
    better: str = 'lower'  # lower | higher | target
    target: float = 0.0

    def allowed(self, baseline: float) -> float:
        """The largest worsening accepted from ``baseline``."""
        return self.relative * abs(baseline) if self.relative is not None else self.amount

    def worse_by(self, baseline: float, current: float) -> float:
        """How much worse ``current`` is than ``baseline`` (negative: better)."""
        if self.better == 'higher':
            return baseline - current
        if self.better == 'target':
            return abs(current - self.target) - abs(baseline - self.target)
        return current - baseline


def _default_direction(metric: str) -> tuple[str, float]:
    base = metric[len(OPTIMIZED_PREFIX) :] if metric.startswith(OPTIMIZED_PREFIX) else metric
    if base in TARGETS:
        return 'target', TARGETS[base]
    if base in HIGHER_IS_BETTER or base.startswith('drift_segments_'):
        return 'higher', 0.0
    return 'lower', 0.0


def _amount(path: Path, metric: str, value: Any) -> tuple[float, float | None]:
    where = f'--tolerance {path}: {metric}'
    if isinstance(value, bool):
        raise ParameterError(f'{where}: {value!r} is not a number or a percentage')
    if isinstance(value, (int, float)):
        if not (math.isfinite(value) and value >= 0):
            raise ParameterError(f'{where}: tolerance {value} must be a finite number >= 0')
        return float(value), None
    if isinstance(value, str):
        m = _PCT.match(value)
        if m:
            return 0.0, float(m.group(1)) / 100.0
    raise ParameterError(f'{where}: {value!r} is not a number >= 0 or a percentage such as 5%')


def load_tolerances(path: str | Path) -> dict[str, Tolerance]:
    """``{metric: Tolerance}`` from the YAML file (``'*'``: every other metric)."""
    import yaml

    path = Path(path)
    if not path.is_file():
        raise ParameterError(f'--tolerance {path}: no such file')
    try:
        content = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ParameterError(f'--tolerance {path}: not valid YAML: {" ".join(str(exc).split())}') from exc
    if not isinstance(content, dict) or not content:
        raise ParameterError(f'--tolerance {path}: expected a mapping of metric names to tolerances')
    out: dict[str, Tolerance] = {}
    for metric, spec in content.items():
        metric = str(metric)
        if metric in BASE_COLUMNS:
            raise ParameterError(f'--tolerance {path}: {metric} is a result column, not a metric')
        better, target = _default_direction(metric)
        if isinstance(spec, dict):
            unknown = set(spec) - {'tolerance', 'better', 'target'}
            if unknown:
                raise ParameterError(
                    f'--tolerance {path}: {metric}: unknown keys {", ".join(sorted(map(str, unknown)))} '
                    '(accepted: tolerance, better, target)'
                )
            amount, relative = _amount(path, metric, spec.get('tolerance', 0.0))
            if 'target' in spec:
                t = spec['target']
                if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t):
                    raise ParameterError(f'--tolerance {path}: {metric}: target {t!r} is not a number')
                better, target = 'target', float(t)
            if 'better' in spec:
                if spec['better'] not in ('lower', 'higher'):
                    raise ParameterError(
                        f'--tolerance {path}: {metric}: better {spec["better"]!r}: expected lower or higher'
                    )
                if 'target' in spec:
                    raise ParameterError(f'--tolerance {path}: {metric}: give better or target, not both')
                better = spec['better']
        else:
            amount, relative = _amount(path, metric, spec)
        out[metric] = Tolerance(amount, relative, better, target)
    return out


def check_metric_names(
    tolerances: Mapping[str, Tolerance], baseline: Sequence[Mapping[str, Any]], path: str | Path
) -> None:
    """ParameterError (one line) for the first metric of the tolerance file the baseline has not.

    The accepted names are the baseline's metric columns (and ``'*'``); a misspelt name would
    compare nothing and let every regression of the metric meant pass.
    """
    accepted = sorted({k for row in baseline for k in row if k not in BASE_COLUMNS})
    for metric in tolerances:
        if metric == WILDCARD or metric in accepted:
            continue
        if not accepted:
            raise ParameterError(
                f'--tolerance {path}: metric {metric!r}: the baseline has no metrics at all '
                '(did every task of it fail?)'
            )
        raise ParameterError(
            f'--tolerance {path}: unknown metric {metric!r}{did_you_mean(metric, accepted)} '
            f'(accepted: the baseline\'s metrics {", ".join(accepted)}, or \'*\')'
        )


@dataclass(frozen=True)
class Regression:
    """One (bag, parameter set, metric) that got worse than its tolerance allows."""

    bag: str
    param_set: str
    metric: str
    baseline: float | str
    current: float | str | None
    allowed: float
    reason: str

    def format(self) -> str:
        """One line naming the bag, the metric and by how much."""
        return (
            f'regression: bag={self.bag} param_set={self.param_set} metric={self.metric} '
            f'baseline={_fmt(self.baseline)} current={_fmt(self.current)} {self.reason}'
        )


@dataclass
class GateResult:
    """Regressions, the number of (row, metric) pairs compared and notes (rows without a partner)."""

    regressions: list[Regression]
    compared: int
    rows_compared: int
    notes: list[str]

    @property
    def passed(self) -> bool:
        """No regression, and at least one metric compared (a gate that compared nothing proves nothing)."""
        return not self.regressions and self.compared > 0


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f'{v:.6g}'
    return 'missing' if v is None else str(v)


def _value(v: Any) -> float | None:
    """``v`` as a finite float, or None (missing, NaN/null, text)."""
    if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
        return float(v)
    return None


def compare(
    baseline: Sequence[Mapping[str, Any]],
    current: Sequence[Mapping[str, Any]],
    tolerances: Mapping[str, Tolerance],
) -> GateResult:
    """Compare every row of ``current`` with the baseline row of the same (bag, param_set)."""
    base = {(r['bag'], r['param_set']): r for r in baseline}
    cur_keys = {(r['bag'], r['param_set']) for r in current}
    regressions: list[Regression] = []
    notes: list[str] = []
    compared = rows_compared = 0
    wildcard = tolerances.get(WILDCARD)
    for row in current:
        key = (row['bag'], row['param_set'])
        old = base.get(key)
        if old is None:
            notes.append(f'bag={key[0]} param_set={key[1]}: not in the baseline (new), not compared')
            continue
        if old.get('status') != 'ok':
            notes.append(
                f'bag={key[0]} param_set={key[1]}: the baseline has no result ({old.get("error", "")})'
            )
            continue
        rows_compared += 1
        if row.get('status') != 'ok':  # every metric is gone: one line for the row
            compared += 1
            regressions.append(
                Regression(
                    key[0], key[1], 'status', 'ok', 'error', 0.0, f'task failed: {row.get("error", "")}'
                )
            )
            continue
        names = [m for m in tolerances if m != WILDCARD]
        if wildcard is not None:
            names += [m for m in old if m not in BASE_COLUMNS and m not in tolerances]
        for metric in names:
            tol = tolerances.get(metric)
            if tol is None:  # a wildcard metric: its own direction, the wildcard's amount
                assert wildcard is not None
                better, target = _default_direction(metric)
                tol = Tolerance(wildcard.amount, wildcard.relative, better, target)
            b = _value(old.get(metric))
            if b is None:
                continue  # nothing to keep: the baseline had no value
            compared += 1
            raw = row.get(metric)
            c = _value(raw)
            allowed = tol.allowed(b)
            if c is None:
                regressions.append(Regression(key[0], key[1], metric, b, raw, allowed, 'no value now'))
                continue
            worse = tol.worse_by(b, c)
            if worse > allowed + _ROUNDING * max(abs(b), abs(c), allowed):  # 1.0 -> 1.1 is within 0.1
                how = f'target {tol.target:g}' if tol.better == 'target' else f'{tol.better} is better'
                why = f'worse_by={worse:.6g} tolerance={allowed:.6g} ({how})'
                regressions.append(Regression(key[0], key[1], metric, b, c, allowed, why))
    for key in base:
        if key not in cur_keys:
            notes.append(f'bag={key[0]} param_set={key[1]}: in the baseline, not in this run')
    if compared == 0:
        notes.append(
            f'nothing compared: no metric of the tolerance file ({", ".join(map(str, tolerances))}) has a '
            f'baseline value in a row of both runs ({rows_compared} rows in both), so the gate fails'
        )
    return GateResult(regressions, compared, rows_compared, notes)
