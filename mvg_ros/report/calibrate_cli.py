"""`mvg-ros calibrate SOURCE --board COLSxROWS --square M --out DIR`: stereo calibration, headless.

SOURCE is a bag with a left and a right image topic (``--left-topic`` / ``--right-topic``; by
default the one image topic whose name holds ``left`` and the one holding ``right``; pairs by
header stamp) or a folder of ``left*`` / ``right*`` images (png or jpg, paired by sorted name;
other files are ignored). The target (``--target chessboard|charuco``, inner corners
``COLSxROWS``, ``--square`` and for ChArUco ``--marker`` in metres) is found in every image
(:mod:`mvg_ros.core.targets`), the pair calibrated (:mod:`mvg_ros.core.calibration`; ``--model
rational`` for wide lenses), and written:

- ``DIR/left.yaml``, ``DIR/right.yaml``: camera_calibration_parsers' format (what camera drivers
  and ``camera_info_manager`` load; also ``mvg-ros run --camera-info``);
- ``DIR/report/index.html`` with PNGs: per-view error (rejected views marked and named), the
  corner coverage of each camera, the epipolar error histogram against a fundamental matrix from
  the normalised 8-point algorithm, a rectified pair with horizontal lines.

The last line printed: ``views_used=<n> views_rejected=<n> rms_left_px= rms_right_px=
rms_stereo_px= baseline_m= epipolar_err_px_median= rect_row_err_px_mean=``.
"""

from __future__ import annotations

import argparse
import html
import re
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from mvg_ros.core.calibration import StereoCalibration, calibrate_stereo, camera_info_yaml
from mvg_ros.core.targets import TARGETS, Board, Detection, detect
from mvg_ros.errors import CalibrationError

__all__ = ['add_arguments', 'run', 'read_pairs']

IMAGE_SUFFIXES = ('.png', '.jpg', '.jpeg')
MODEL_NAMES = {'plumb_bob': 'plumb_bob', 'rational': 'rational_polynomial'}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `mvg-ros calibrate`."""
    parser.add_argument('source', metavar='SOURCE', help='a bag, or a folder of left* / right* images')
    parser.add_argument('--board', required=True, metavar='COLSxROWS', help='inner corners, e.g. 9x6')
    parser.add_argument('--square', required=True, type=float, metavar='METRES', help='square side (m)')
    parser.add_argument('--out', required=True, metavar='DIR', help='output folder (YAMLs and report/)')
    parser.add_argument('--target', default='chessboard', choices=TARGETS, help='default %(default)s')
    parser.add_argument('--marker', type=float, default=0.0, metavar='METRES',
                        help='ChArUco marker side (m)')
    parser.add_argument('--model', default='plumb_bob', choices=sorted(MODEL_NAMES),
                        help='distortion model (default %(default)s; rational for wide lenses)')
    parser.add_argument('--left-topic', default=None, help='bag: the left image topic')
    parser.add_argument('--right-topic', default=None, help='bag: the right image topic')


def _board(args: argparse.Namespace) -> Board:
    match = re.fullmatch(r'\s*(\d+)\s*[xX]\s*(\d+)\s*', args.board)
    if match is None:
        raise CalibrationError(f'--board {args.board!r}: expected COLSxROWS inner corners, e.g. 9x6')
    cols, rows = int(match.group(1)), int(match.group(2))
    return Board(args.target, cols, rows, float(args.square), float(args.marker))


def _read_image(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise CalibrationError(f'{path}: not a readable image')
    return img


def _folder_pairs(folder: Path) -> list[tuple[str, np.ndarray, np.ndarray]]:
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    left = [p for p in files if p.name.lower().startswith('left')]
    right = [p for p in files if p.name.lower().startswith('right')]
    if len(left) != len(right):
        raise CalibrationError(
            f'{folder}: {len(left)} left* and {len(right)} right* images; pairs need as many'
        )
    if not left:
        raise CalibrationError(f'{folder}: no left* / right* images (png or jpg)')
    return [(f'{a.name} + {b.name}', _read_image(a), _read_image(b))
            for a, b in zip(left, right, strict=True)]


def _bag_pairs(bag: Path, left_topic: str | None, right_topic: str | None) -> list[tuple[str, Any, Any]]:
    from mvg_ros.bag.io import bag_topics, deserialize, read_messages
    from mvg_ros.ros import convert

    images = [t for t, (msgtype, _) in bag_topics(bag).items() if msgtype == 'sensor_msgs/msg/Image']

    def choose(given: str | None, side: str) -> str:
        if given is not None:
            if given not in images:
                raise CalibrationError(f'{bag}: no image topic {given} (image topics: {", ".join(images)})')
            return given
        found = [t for t in images if side in t.lower()]
        if len(found) != 1:
            raise CalibrationError(
                f'{bag}: {len(found)} image topics name {side!r} ({", ".join(images) or "none"}); '
                f'give --{side}-topic'
            )
        return found[0]

    topics = (choose(left_topic, 'left'), choose(right_topic, 'right'))
    by_stamp: dict[int, dict[str, np.ndarray]] = {}
    for m in read_messages(bag, list(topics)):
        msg = deserialize(m.data, m.msgtype)
        gray = np.array(convert.to_gray8(convert.image_to_array(msg, m.topic), msg.encoding))
        by_stamp.setdefault(convert.stamp_to_ns(msg.header.stamp), {})[m.topic] = gray
    pairs = [(f'stamp {s} ns', v[topics[0]], v[topics[1]])
             for s, v in sorted(by_stamp.items()) if len(v) == 2]
    if not pairs:
        raise CalibrationError(f'{bag}: no {topics[0]} and {topics[1]} images share a header stamp')
    return pairs


def read_pairs(source: str | Path, left_topic: str | None = None, right_topic: str | None = None
               ) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(name, left grey, right grey) of every pair of a folder or a bag; CalibrationError on bad input."""
    path = Path(source)
    if path.is_dir() and not (path / 'metadata.yaml').exists():
        pairs = _folder_pairs(path)
    elif path.exists():
        pairs = _bag_pairs(path, left_topic, right_topic)
    else:
        raise CalibrationError(f'{path}: no such bag or folder')
    sizes = {img.shape for _, a, b in pairs for img in (a, b)}
    if len(sizes) != 1:
        listed = ', '.join(map(str, sorted(sizes)))
        raise CalibrationError(f'{path}: the images are not all one size ({listed})')
    return pairs


def run(args: argparse.Namespace) -> int:
    """Calibrate, write the YAMLs and the report, print the summary line."""
    board = _board(args)
    pairs = read_pairs(args.source, args.left_topic, args.right_topic)
    height, width = pairs[0][1].shape[:2]
    views = [(detect(a, board), detect(b, board)) for _, a, b in pairs]
    if not any(v[0] is not None or v[1] is not None for v in views):
        raise CalibrationError(
            f'no {board.target} of {board.cols}x{board.rows} inner corners found in any of the {len(pairs)} '
            'pairs (is --board the count of inner corners, columns x rows?)'
        )
    cal = calibrate_stereo(views, board, (width, height), MODEL_NAMES[args.model])
    checks = cal.checks(views)
    out = Path(args.out)
    (out / 'report').mkdir(parents=True, exist_ok=True)
    for side in ('left', 'right'):
        (out / f'{side}.yaml').write_text(yaml.safe_dump(camera_info_yaml(cal, side), sort_keys=False))
    names = [name for name, _, _ in pairs]
    for i, why in sorted(cal.rejected.items()):
        print(f'calibrate: rejected {names[i]}: {why}')
    _report(out / 'report', cal, checks, views, pairs, board)
    print(
        f'calibrate: wrote {out / "left.yaml"}, {out / "right.yaml"} and {out / "report" / "index.html"} '
        f'views_used={len(cal.used)} views_rejected={len(cal.rejected)} rms_left_px={cal.left.rms_px:.4f} '
        f'rms_right_px={cal.right.rms_px:.4f} rms_stereo_px={cal.rms_px:.4f} baseline_m={cal.baseline_m:.6f} '
        f'epipolar_err_px_median={float(np.median(checks["epipolar_err_px"])):.4f} '
        f'rect_row_err_px_mean={float(np.mean(checks["rect_row_err_px"])):.4f}'
    )
    return 0


def _report(
    folder: Path,
    cal: StereoCalibration,
    checks: dict[str, Any],
    views: list[tuple[Detection | None, Detection | None]],
    pairs: list[tuple[str, np.ndarray, np.ndarray]],
    board: Board,
) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    def save(fig: Figure, name: str) -> str:
        FigureCanvasAgg(fig)
        fig.savefig(folder / name, dpi=100)
        return name

    figures = []
    n = len(views)
    fig = Figure(figsize=(max(6.0, 0.4 * n), 3.2))
    ax = fig.add_subplot()
    x = np.arange(n)
    for k, side in enumerate(('left', 'right')):
        ax.bar(x + (k - 0.5) * 0.4, [cal.mono_errors[i][k] for i in range(n)], 0.4, label=f'{side} (mono)')
    for i in cal.rejected:
        ax.axvspan(i - 0.5, i + 0.5, color='red', alpha=0.15)
        ax.annotate('rejected', (i, 0), rotation=90, fontsize=7, color='red', va='bottom', ha='center')
    ax.set_xlabel('view')
    ax.set_ylabel('reprojection RMS (px)')
    ax.legend(fontsize=8)
    ax.set_title('per-view error (red: rejected)')
    figures.append(('Per-view error', save(fig, 'per_view_error.png')))
    h, w = pairs[0][1].shape[:2]
    for k, side in enumerate(('left', 'right')):
        fig = Figure(figsize=(6.4, 6.4 * h / w + 0.6))
        ax = fig.add_subplot()
        for i, v in enumerate(views):
            d = v[k]
            if d is not None:
                ax.plot(d.uv[:, 0], d.uv[:, 1], '.', ms=2, color='grey' if i in cal.rejected else 'tab:blue')
        ax.set_xlim(0, w)
        ax.set_ylim(h, 0)
        ax.set_aspect('equal')
        ax.set_title(f'{side}: corner coverage of the image (grey: rejected views)')
        figures.append((f'Coverage, {side}', save(fig, f'coverage_{side}.png')))
    fig = Figure(figsize=(6.0, 3.2))
    ax = fig.add_subplot()
    ax.hist(checks['epipolar_err_px'], bins=40)
    ax.set_xlabel('distance to the epipolar line (px), F from the normalised 8-point algorithm')
    ax.set_ylabel('corners')
    figures.append(('Epipolar error', save(fig, 'epipolar_error.png')))
    i = cal.used[0]
    maps = [cv2.initUndistortRectifyMap(c.K, c.D, R, P, (w, h), cv2.CV_32FC1)
            for c, R, P in ((cal.left, cal.R1, cal.P1), (cal.right, cal.R2, cal.P2))]
    rect = [cv2.remap(img, mx, my, cv2.INTER_LINEAR)
            for img, (mx, my) in zip(pairs[i][1:], maps, strict=True)]
    pair = cv2.cvtColor(np.hstack(rect), cv2.COLOR_GRAY2BGR)
    for y in range(0, h, max(h // 20, 8)):
        cv2.line(pair, (0, y), (2 * w - 1, y), (0, 200, 0), 1)
    cv2.imwrite(str(folder / 'rectified_pair.png'), pair)
    figures.append((f'Rectified pair ({html.escape(pairs[i][0])}): rows line up', 'rectified_pair.png'))
    rows = ''.join(
        f'<tr><td>{html.escape(pairs[k][0])}</td><td>{cal.mono_errors[k][0]:.3f}</td><td>{cal.mono_errors[k][1]:.3f}</td>'
        f'<td>{"used" if k in cal.used else html.escape(cal.rejected.get(k, "no target"))}</td></tr>'
        for k in range(n)
    )
    fx, fy, cx, cy = cal.left.K[0, 0], cal.left.K[1, 1], cal.left.K[0, 2], cal.left.K[1, 2]
    summary = (
        f'{board.target} {board.cols}x{board.rows}, square {board.square_m} m; {len(cal.used)} views used, '
        f'{len(cal.rejected)} rejected; RMS left {cal.left.rms_px:.3f} px, right {cal.right.rms_px:.3f} px, '
        f'stereo {cal.rms_px:.3f} px; baseline {cal.baseline_m:.5f} m; left fx {fx:.2f} fy {fy:.2f} '
        f'cx {cx:.2f} cy {cy:.2f}; epipolar error median {np.median(checks["epipolar_err_px"]):.3f} px; '
        f'rectified row error mean {np.mean(checks["rect_row_err_px"]):.3f} px'
    )
    body = ''.join(f'<h2>{title}</h2><img src="{name}">' for title, name in figures)
    (folder / 'index.html').write_text(
        f'<!doctype html><html><head><meta charset="utf-8"><title>mvg-ros calibrate</title></head><body>'
        f'<h1>Stereo calibration</h1><p>{html.escape(summary)}</p>'
        '<table border="1"><tr><th>view</th><th>left RMS px</th><th>right RMS px</th><th></th></tr>'
        f'{rows}</table>'
        f'{body}</body></html>'
    )

