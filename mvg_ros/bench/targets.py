"""`mvg-ros bench targets`: stereo calibration and target pose on rendered views with exact truth.

**calibration**: ``--pairs`` views of :data:`~mvg_ros.core.synth_board.CALIBRATION_RIG` (VGA
plumb-bob lenses, 0.12 m baseline, the right camera turned; a 9x6 board of 0.03 m squares,
noise and blur) calibrated by :mod:`mvg_ros.core.calibration` and, in the same process, by plain
OpenCV as its stereo_calib sample does it (``findChessboardCorners`` + ``cornerSubPix`` 11x11,
``calibrateCamera`` per camera, ``stereoCalibrate`` with the intrinsics fixed, ``stereoRectify``).
Errors against the rig: focal lengths (%), principal points (px), baseline (%) and the mean row
difference of the *true* corners rectified with each result (px); ratios ours / OpenCV.

**target**: a landing approach (:func:`~mvg_ros.core.synth_board.landing_approach`, a 9x6 board
of 0.1 m squares from 8 m down to 1 m, blur, uneven light, noise) in a rectified VGA pair, through
:class:`~mvg_ros.core.targets.StereoTargetTracker` and, as the baseline, a whole-image detection of
both views per frame with :func:`~mvg_ros.core.targets.pose_from_stereo`: frames with a pose,
centre error (% of range), normal error (deg), ms per pair; then the same bag through
planar_target_node with `mvg-ros run` (ms per pair of the whole replay: bag read, messages,
node, recording).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from mvg_ros.core.calibration import calibrate_stereo
from mvg_ros.core.lie import make_pose
from mvg_ros.core.synth_board import CALIBRATION_RIG, BoardRenderer, calibration_poses, landing_approach
from mvg_ros.core.targets import Board, StereoTargetTracker, detect, pose_from_stereo
from mvg_ros.errors import ParameterError

__all__ = ['add_arguments', 'run']

CAL_BOARD = Board('chessboard', 9, 6, 0.03)
PAD = Board('chessboard', 9, 6, 0.1)
PAD_K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
PAD_BASELINE = 0.12


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of the targets benchmark."""
    parser.add_argument('--pairs', type=int, default=15, help='calibration views (default %(default)s)')
    parser.add_argument('--frames', type=int, default=60, help='landing frames (default %(default)s)')
    parser.add_argument('--seed', type=int, default=7, help='noise and pose seed (default %(default)s)')
    parser.add_argument('--no-node', action='store_true', help='skip the replay through planar_target_node')


Pairs = list[tuple[np.ndarray, np.ndarray]]


def _opencv_sample(images: Pairs, size: tuple[int, int]) -> dict[str, np.ndarray]:
    """OpenCV's stereo_calib way: corners refined 11x11, mono calibrations, stereo with them fixed."""
    pattern = (CAL_BOARD.cols, CAL_BOARD.rows)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)
    obj, pl, pr = [], [], []
    for a, b in images:
        found = []
        for img in (a, b):
            ok, c = cv2.findChessboardCorners(img, pattern, flags=cv2.CALIB_CB_ADAPTIVE_THRESH
                                              | cv2.CALIB_CB_NORMALIZE_IMAGE)
            found.append(cv2.cornerSubPix(img, c, (11, 11), (-1, -1), criteria) if ok else None)
        if found[0] is not None and found[1] is not None:
            obj.append(CAL_BOARD.object_points().astype(np.float32))
            pl.append(found[0])
            pr.append(found[1])
    _, K1, D1, _, _ = cv2.calibrateCamera(obj, pl, size, None, None)
    _, K2, D2, _, _ = cv2.calibrateCamera(obj, pr, size, None, None)
    _, K1, D1, K2, D2, R, T, _, _ = cv2.stereoCalibrate(obj, pl, pr, K1, D1, K2, D2, size,
                                                        flags=cv2.CALIB_FIX_INTRINSIC)
    R1, R2, P1, P2, _, _, _ = cv2.stereoRectify(K1, D1, K2, D2, size, R, T, alpha=0)
    return {'K1': K1, 'D1': D1, 'K2': K2, 'D2': D2, 'T': T.reshape(3), 'R1': R1, 'R2': R2, 'P1': P1, 'P2': P2}


def _errors(result: dict[str, np.ndarray], poses: list[np.ndarray]) -> dict[str, float]:
    """Errors of a calibration against the rig: focal %, principal point px, baseline %, rows px."""
    rig = CALIBRATION_RIG
    left_cam, right_cam = rig.renderers(CAL_BOARD)
    focal = max(abs(result[k][i, i] / K[i, i] - 1) * 100 for k, K in (('K1', rig.K_left), ('K2', rig.K_right))
                for i in (0, 1))
    pp = max(float(np.linalg.norm(result[k][:2, 2] - K[:2, 2])) for k, K in (('K1', rig.K_left),
                                                                               ('K2', rig.K_right)))
    baseline = abs(float(np.linalg.norm(result['T'])) / rig.baseline_m - 1) * 100
    rows = []
    for T in poses:
        rect = [
            cv2.undistortPoints(cam.corners(pose).reshape(-1, 1, 2), result[k], result[d], R=result[r],
                                P=result[p]).reshape(-1, 2)
            for cam, pose, k, d, r, p in ((left_cam, T, 'K1', 'D1', 'R1', 'P1'),
                                          (right_cam, rig.T_right_left @ T, 'K2', 'D2', 'R2', 'P2'))
        ]
        rows.append(np.abs(rect[0][:, 1] - rect[1][:, 1]))
    rows_px = float(np.mean(np.concatenate(rows)))
    return {'focal_pct': focal, 'pp_px': pp, 'baseline_pct': baseline, 'rows_px': rows_px}


def _calibration(args: argparse.Namespace) -> None:
    rig = CALIBRATION_RIG
    rng = np.random.default_rng(args.seed)
    poses = calibration_poses(args.pairs, rng)
    left_cam, right_cam = rig.renderers(CAL_BOARD)
    images: Pairs = [(left_cam.render(T, rng, noise=2.0, blur_px=0.6),
               right_cam.render(rig.T_right_left @ T, rng, noise=2.0, blur_px=0.6)) for T in poses]
    size = (rig.width, rig.height)
    t0 = time.perf_counter()
    views = [(detect(a, CAL_BOARD), detect(b, CAL_BOARD)) for a, b in images]
    cal = calibrate_stereo(views, CAL_BOARD, size)
    ours_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    plain = _opencv_sample(images, size)
    plain_s = time.perf_counter() - t0
    ours = _errors({'K1': cal.left.K, 'D1': cal.left.D, 'K2': cal.right.K, 'D2': cal.right.D, 'T': cal.T,
                    'R1': cal.R1, 'R2': cal.R2, 'P1': cal.P1, 'P2': cal.P2}, poses)
    base = _errors(plain, poses)
    for name, unit in (('focal_pct', '%'), ('pp_px', 'px'), ('baseline_pct', '%'), ('rows_px', 'px')):
        a, b = ours[name], base[name]
        print(f'targets calibration {name}: ours {a:.4f} {unit}, plain OpenCV {b:.4f} {unit} '
              f'ours={a:.5f} opencv={b:.5f} ratio={a / max(b, 1e-12):.3f}')
    print(f'targets calibration time: {args.pairs} VGA pairs detected and calibrated in {ours_s:.2f} s '
          f'(plain OpenCV {plain_s:.2f} s) views_used={len(cal.used)} views_rejected={len(cal.rejected)} '
          f'seconds={ours_s:.3f} opencv_seconds={plain_s:.3f} ratio={ours_s / plain_s:.3f}')


def _landing_images(frames: int, seed: int) -> tuple[Pairs, list[tuple]]:
    render = BoardRenderer(PAD, PAD_K, np.zeros(5), 640, 480)
    rng = np.random.default_rng(seed)
    truth = landing_approach(PAD, frames)
    shift = make_pose(np.eye(3), [-PAD_BASELINE, 0.0, 0.0])
    images = [(render.render(T, rng, noise=3.0, blur_px=0.8, light=0.3),
               render.render(shift @ T, rng, noise=3.0, blur_px=0.8, light=0.3)) for T, _ in truth]
    return images, truth


def _score(poses: list, truth: list) -> tuple[float, float, float, float, float]:
    """Share of frames with a pose, centre error % of range (mean, max), normal error deg (mean, max)."""
    centre, normal = [], []
    for pose, (T, c) in zip(poses, truth, strict=True):
        if pose is None:
            continue
        centre.append(np.linalg.norm(pose.T_cam_target[:3, 3] - c) / np.linalg.norm(c) * 100)
        n = T[:3, 2] * np.sign(T[:3, 2] @ c)
        normal.append(np.degrees(np.arccos(np.clip(pose.T_cam_target[:3, 2] @ n, -1.0, 1.0))))
    if not centre:
        return 0.0, float('nan'), float('nan'), float('nan'), float('nan')
    return len(centre) / len(truth), float(np.mean(centre)), float(np.max(centre)), float(np.mean(normal)), \
        float(np.max(normal))


def _target(args: argparse.Namespace) -> None:
    images, truth = _landing_images(args.frames, args.seed)
    tracker = StereoTargetTracker(PAD, PAD_K, PAD_BASELINE)
    tracked, tracked_ms = [], []
    for a, b in images:
        t0 = time.perf_counter()
        tracked.append(tracker.update(a, b).pose)
        tracked_ms.append((time.perf_counter() - t0) * 1e3)
    whole, whole_ms = [], []
    for a, b in images:
        t0 = time.perf_counter()
        dl, dr = detect(a, PAD, thorough=False), detect(b, PAD, thorough=False)
        whole.append(pose_from_stereo(dl, dr, PAD, PAD_K, PAD_BASELINE) if dl and dr else None)
        whole_ms.append((time.perf_counter() - t0) * 1e3)
    for name, poses, ms in (('tracker', tracked, tracked_ms), ('whole-image', whole, whole_ms)):
        found, c_mean, c_max, n_mean, n_max = _score(poses, truth)
        print(f'targets landing {name}: pose on {found * 100:.1f} % of {args.frames} frames, centre '
              f'{c_mean:.3f} % of range (max {c_max:.3f}), normal {n_mean:.3f} deg (max {n_max:.3f}), '
              f'{np.median(ms):.1f} ms per VGA pair (median; p95 {np.percentile(ms, 95):.1f}) '
              f'found={found:.3f} centre_pct_mean={c_mean:.4f} centre_pct_max={c_max:.4f} '
              f'normal_deg_mean={n_mean:.4f} normal_deg_max={n_max:.4f} ms_median={np.median(ms):.2f} '
              f'ms_p95={np.percentile(ms, 95):.2f}')
    ratio = np.median(tracked_ms) / np.median(whole_ms)
    print(f'targets landing tracker against whole-image search: ratio={ratio:.3f} (median ms per pair)')
    if not args.no_node:
        _node(images, args.frames)


def _node(images: Pairs, frames: int) -> None:
    from mvg_ros.bag.io import BagWriter, deserialize, read_messages
    from mvg_ros.bag.runner import run_bag
    from mvg_ros.core.camera import StereoCameraModel
    from mvg_ros.ros.convert import array_to_image, make_header, model_to_camera_infos

    model = StereoCameraModel.from_rectified(640, 480, 500.0, 320.0, 240.0, PAD_BASELINE)
    with tempfile.TemporaryDirectory() as tmp:
        bag = Path(tmp) / 'landing'
        infos = model_to_camera_infos(model, 0)
        with BagWriter(bag) as writer:
            for i, (a, b) in enumerate(images):
                stamp = 1_700_000_000_000_000_000 + i * 100_000_000
                for side, img, info in (('left', a, infos[0]), ('right', b, infos[1])):
                    info.header = make_header(stamp, info.header.frame_id)
                    writer.write(f'/stereo/{side}/image_rect', array_to_image(img, 'mono8', stamp,
                                                                             info.header.frame_id), stamp)
                    writer.write(f'/stereo/{side}/camera_info', info, stamp)
        summary = run_bag(bag, Path(tmp) / 'out', 'planar_target', progress=False)
        node_ms = float('nan')
        for m in read_messages(Path(tmp) / 'out', ['/diagnostics']):
            for status in deserialize(m.data, m.msgtype).status:
                values = {kv.key: kv.value for kv in status.values}
                if status.name.endswith('planar_target_node') and 'mean_processing_ms' in values:
                    node_ms = float(values['mean_processing_ms'])
    poses = summary.messages_out.get('/stereo/target_pose', 0)
    ms = summary.wall_s / frames * 1e3
    print(f'targets landing node: {poses} target_pose of {frames} pairs through mvg-ros run; the node '
          f'{node_ms:.1f} ms per pair (its mean_processing_ms: image conversion, tracker, messages), '
          f'the whole replay {ms:.1f} ms (bag read, lockstep, recording) poses={poses} node_ms={node_ms:.2f} '
          f'replay_ms={ms:.2f}')


def run(args: argparse.Namespace) -> int:
    """Print the calibration and target lines."""
    if args.pairs < 5:
        raise ParameterError(f'--pairs {args.pairs}: calibration needs at least 5 views')
    if args.frames < 2:
        raise ParameterError(f'--frames {args.frames}: must be >= 2')
    _calibration(args)
    _target(args)
    return 0
