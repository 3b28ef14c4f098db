"""`mvg-ros eval-stereo DIR --preset NAME [--set FIELD=VALUE ...] [--mask nonocc] [--json]`.

Runs :class:`mvg_ros.core.stereo.StereoMatcher` with one parameter set on every Middlebury v2
scene under DIR (grey from ``cv2.cvtColor(imread BGR, COLOR_BGR2GRAY)``, as the nodes convert
colour) and scores it on a mask: bad-1.0 and bad-2.0 (% of mask pixels whose |d - d_gt| exceeds
1 / 2 px, pixels without an estimate counted bad), EPE (px, over pixels with an estimate) and
density (% with an estimate). Pure core: no rclpy.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from typing import Any

import numpy as np

from mvg_ros.core.disparity_metrics import score_disparity
from mvg_ros.core.disparity_range import gt_range_warning
from mvg_ros.core.middlebury import MASKS, find_scenes, load_scene
from mvg_ros.core.stereo import PRESETS, StereoMatcher, StereoParams
from mvg_ros.errors import ParameterError
from mvg_ros.jsonout import json_text

__all__ = ['add_arguments', 'run', 'evaluate', 'parse_overrides']

_KEYS = ('bad1_pct', 'bad2_pct', 'epe_px', 'density_pct')


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `mvg-ros eval-stereo`."""
    parser.add_argument('dir', help='Middlebury v2 folder (scene folders with imL.png ...) or one scene')
    parser.add_argument(
        '--preset', default='accuracy', choices=sorted(PRESETS), help='parameter preset (default %(default)s)'
    )
    parser.add_argument(
        '--set', dest='overrides', action='append', default=[], metavar='FIELD=VALUE',
        help='override one StereoParams field after the preset, e.g. --set stereo_algorithm=1 (repeatable)',
    )
    parser.add_argument('--mask', default='nonocc', choices=sorted(MASKS), help='mask (default nonocc)')
    parser.add_argument('--json', action='store_true', help='print one JSON object instead of a table')


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """['field=value', ...] -> {field: typed value} using StereoParams' field types; ParameterError if bad."""
    fields = {f.name: f for f in dataclasses.fields(StereoParams) if f.name != 'preset'}
    out: dict[str, Any] = {}
    for item in items:
        name, sep, text = item.partition('=')
        name = name.strip()
        if not sep or name not in fields:
            raise ParameterError(
                f'--set {item!r}: expected FIELD=VALUE, FIELD one of {", ".join(fields)} (preset: --preset)'
            )
        default: Any = fields[name].default
        kind = type(default)
        try:
            if kind is bool:
                if text.lower() not in ('true', 'false', '1', '0'):
                    raise ValueError(text)
                out[name] = text.lower() in ('true', '1')
            else:
                out[name] = kind(text)
        except ValueError as exc:
            raise ParameterError(f'--set {item!r}: {text!r} is not a {kind.__name__}') from exc
    return out


def evaluate(root: str, params: StereoParams, mask: str = 'nonocc') -> dict[str, Any]:
    """{'scenes': {name: {bad1_pct, bad2_pct, epe_px, density_pct}}, 'mean': {...}, ...} for `params`."""
    matcher = StereoMatcher(params)
    scenes: dict[str, dict[str, float]] = {}
    warnings: list[str] = []  # scenes whose ground truth leaves the search range
    seconds = 0.0
    for scene_dir in find_scenes(root):
        scene = load_scene(scene_dir)
        t0 = time.perf_counter()
        disparity_px = matcher.compute(scene.left_gray, scene.right_gray)
        seconds += time.perf_counter() - t0
        s = score_disparity(disparity_px, scene.disparity_px, scene.masks[mask])
        scenes[scene.name] = {k: round(float(getattr(s, k)), 3) for k in _KEYS}
        gt, in_mask = scene.disparity_px, scene.masks[mask]
        text = gt_range_warning(gt, in_mask, params.min_disparity, params.disparity_range)
        if text is not None:
            warnings.append(f'{scene.name}: {text}')
    mean = {k: round(float(np.mean([v[k] for v in scenes.values()])), 3) for k in _KEYS}
    return {
        'dataset': 'middlebury_v2',
        'preset': params.preset,
        'mask': mask,
        'missing': 'counted bad in bad-N, left out of EPE',
        'scenes': scenes,
        'mean': mean,
        'worst_bad1_pct': max(v['bad1_pct'] for v in scenes.values()),
        'matching_ms_per_pair': round(1000.0 * seconds / len(scenes), 1),
        'warnings': warnings,
    }


def _fmt(value: float) -> str:
    return f'{value:8.2f}' if math.isfinite(value) else '     nan'


def run(args: argparse.Namespace) -> int:
    """Evaluate and print the table or JSON; 0 on success."""
    overrides = parse_overrides(args.overrides)
    params = StereoParams.for_preset(args.preset, **overrides)
    result = evaluate(args.dir, params, args.mask)
    if overrides:
        result['overrides'] = overrides
    for text in result['warnings']:
        print(f'mvg-ros eval-stereo: warning: {text}', file=sys.stderr)
    if args.json:
        print(json_text(result))  # strict JSON: NaN (no estimate at all) as null
        return 0
    extra = ' ' + ' '.join(f'{k}={v}' for k, v in overrides.items()) if overrides else ''
    print(f'Middlebury v2 {args.dir}: preset {params.preset}{extra}; mask {args.mask}; '
          f'bad-N = % of mask pixels with |d - d_gt| > N px or no estimate')
    print(f'{"scene":<10}{"bad-1.0 %":>10}{"bad-2.0 %":>10}{"EPE px":>9}{"density %":>10}')
    for name, v in [*result['scenes'].items(), ('mean', result['mean'])]:
        print(f'{name:<10}  {_fmt(v["bad1_pct"])}  {_fmt(v["bad2_pct"])} {_fmt(v["epe_px"])}  '
              f'{_fmt(v["density_pct"])}')
    print(f'worst bad-1.0 {result["worst_bad1_pct"]:.2f} %, matching {result["matching_ms_per_pair"]} '
          f'ms/pair bad1_mean={result["mean"]["bad1_pct"]} bad1_worst={result["worst_bad1_pct"]}')
    return 0
