"""`mvg-ros bench accuracy BAG...`: odom against odom_optimized through the node, on bags with truth.

Each bag (with ``/ground_truth/odom``: the sample bags, ``mvg-ros synth`` output, converted KITTI or
EuRoC) is replayed through ``stereo_odometry_node`` (``mvg-ros run --nodes odometry``, lockstep,
backend inline, ``--param NAME=VALUE`` on top of the defaults) and both trajectories are scored
against the truth with one scorer: ATE RMSE after SE(3) alignment, drift (translation % and
deg/m) over segments of 10, 20, 30, 40 and 50 % of the path starting at every frame, and the
displacement error from the first pose (nothing fitted; the criterion for a still rig). One line
per bag gives both and the ratios ``optimized / odom``; the last line their means over the bags
whose path is at least ``--min-path`` m (a still rig's drift is not a drift).

Covariance consistency (``cov_ratio``): the median over the poses of |position error|^2 /
trace(position covariance), both trajectories taken from their first pose (nothing aligned), the
covariance as published (the first 3x3 of the Odometry pose covariance). 1 is honest: the
published sigma is the size of the error; above 1 the covariance claims more than the estimate
knows (a fusing filter trusts it too much), below 1 less.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ['add_arguments', 'run', 'score', 'covariance_ratio', 'position_variances']

FRACTIONS = (0.1, 0.2, 0.3, 0.4, 0.5)
TOPICS = ('/stereo/odom', '/stereo/odom_optimized')


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of the accuracy benchmark."""
    parser.add_argument('bags', nargs='+', metavar='BAG', help='bags with /ground_truth/odom')
    parser.add_argument('--param', action='append', default=[], metavar='NAME=VALUE',
                        help='a node parameter (YAML value; repeatable): gtsam.factors=smart')
    parser.add_argument('--params', default=None, metavar='FILE.yaml', help='parameter file of the node')
    parser.add_argument('--remap', action='append', default=[], metavar='FROM:=TO', help='topic remapping')
    parser.add_argument('--min-path', type=float, default=1.0,
                        help='bags with a shorter ground-truth path (m) stay out of the means (default 1)')


def score(T_gt: np.ndarray, T_est: np.ndarray) -> dict[str, float]:
    """ATE (m), drift (%, deg/m) over 10-50 % of the path, displacement error max (m), path (m)."""
    from mvg_ros.core.metrics import ate, displacement_errors, kitti_drift, path_length_m

    path = path_length_m(T_gt)
    out = {'path_m': path, 'ate_m': ate(T_gt, T_est)[0].rmse,
           'displacement_m': float(np.max(displacement_errors(T_gt, T_est)))}
    if path > 0:
        d = kitti_drift(T_gt, T_est, tuple(f * path for f in FRACTIONS), step_frames=1)
        out.update(drift_pct=d.translation_pct, rot_deg_per_m=d.rotation_deg_per_m)
    return out


def position_variances(bag: Path, topic: str) -> tuple[np.ndarray, np.ndarray]:
    """(header stamps ns (N,), trace of the position covariance m^2 (N,)) of an Odometry topic."""
    from mvg_ros.bag.io import deserialize, read_messages
    from mvg_ros.ros.convert import stamp_to_ns

    stamps, traces = [], []
    for m in read_messages(bag, [topic]):
        msg = deserialize(m.data, m.msgtype)
        cov = np.asarray(msg.pose.covariance, np.float64).reshape(6, 6)
        stamps.append(stamp_to_ns(msg.header.stamp))
        traces.append(float(np.trace(cov[:3, :3])))
    return np.array(stamps, np.int64), np.array(traces)


def covariance_ratio(T_gt: np.ndarray, T_est: np.ndarray, trace_m2: np.ndarray) -> float:
    """Median of |position error|^2 / trace(position covariance) over the poses after the first.

    Both trajectories relative to their first pose (``T_0^-1 T_k``; |error| and the trace do not
    depend on the frame they are written in).
    """
    rel_gt = np.linalg.inv(T_gt[0]) @ T_gt
    rel_est = np.linalg.inv(T_est[0]) @ T_est
    err2 = np.sum((rel_gt[:, :3, 3] - rel_est[:, :3, 3]) ** 2, axis=1)
    ok = trace_m2 > 0
    ok[0] = False
    return float(np.median(err2[ok] / trace_m2[ok])) if ok.any() else float('nan')


def _parse_params(items: list[str]) -> dict[str, Any]:
    import yaml

    from mvg_ros.errors import ParameterError

    params: dict[str, Any] = {}
    for item in items:
        name, sep, value = item.partition('=')
        if not sep or not name:
            raise ParameterError(f'--param {item!r}: expected NAME=VALUE')
        params[name] = yaml.safe_load(value)
    return params


def run(args: argparse.Namespace) -> int:
    """Replay every bag, print its line and the mean ratios."""
    from mvg_ros.bag.evaluation import T_BASE_OPTICAL, read_trajectory_topic
    from mvg_ros.bag.runner import run_bag
    from mvg_ros.core.metrics import associate

    params = _parse_params(args.param)
    ratios: list[tuple[float, float, float]] = []
    with tempfile.TemporaryDirectory(prefix='mvg_accuracy_') as tmp:
        for i, bag in enumerate(args.bags):
            out = Path(tmp) / f'result_{i}'
            run_bag(bag, out, 'odometry', params_file=args.params, remaps=args.remap, progress=False,
                    extra_parameters=params, exclude=('/stereo/features/image',))
            gst, gT, _, _ = read_trajectory_topic(Path(bag), '/ground_truth/odom')
            got = {}
            for topic in TOPICS:
                st, T, _, _ = read_trajectory_topic(out, topic)
                ie, ig = associate(st, gst, 10_000_000)
                T_est = T[ie] @ T_BASE_OPTICAL  # base_link -> the optical axes
                got[topic] = score(gT[ig], T_est)
                cst, trace = position_variances(out, topic)
                by_stamp = dict(zip(cst.tolist(), trace.tolist(), strict=True))
                traces = np.array([by_stamp.get(int(s), 0.0) for s in st[ie]])
                got[topic]['cov_ratio'] = covariance_ratio(gT[ig], T_est, traces)
            a, b = got['/stereo/odom'], got['/stereo/odom_optimized']
            line = (f'accuracy: {Path(bag).name} path_m={a["path_m"]:.1f} '
                    f'ate_mm={a["ate_m"] * 1e3:.3f}/{b["ate_m"] * 1e3:.3f} '
                    f'displacement_mm={a["displacement_m"] * 1e3:.2f}/{b["displacement_m"] * 1e3:.2f} '
                    f'cov_ratio={a["cov_ratio"]:.3g}/{b["cov_ratio"]:.3g}')
            if a['path_m'] >= args.min_path:
                r = (b['ate_m'] / a['ate_m'], b['drift_pct'] / a['drift_pct'],
                     b['rot_deg_per_m'] / a['rot_deg_per_m'])
                ratios.append(r)
                line += (f' drift_pct={a["drift_pct"]:.4f}/{b["drift_pct"]:.4f} '
                         f'rot_deg_per_m={a["rot_deg_per_m"]:.5f}/{b["rot_deg_per_m"]:.5f} '
                         f'ratio_ate={r[0]:.3f} ratio_drift={r[1]:.3f} ratio_rot={r[2]:.3f}')
            print(line, flush=True)
    if ratios:
        m = np.mean(np.array(ratios), axis=0)
        worst = np.max(np.array(ratios), axis=0)
        print(f'accuracy: bags={len(ratios)} (odom/odom_optimized; ratios optimized/odom) '
              f'mean_ratio_ate={m[0]:.3f} mean_ratio_drift={m[1]:.3f} mean_ratio_rot={m[2]:.3f} '
              f'worst_ratio_ate={worst[0]:.3f} worst_ratio_drift={worst[1]:.3f} '
              f'worst_ratio_rot={worst[2]:.3f}')
    return 0
