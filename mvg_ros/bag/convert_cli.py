"""`mvg-ros convert kitti|euroc|middlebury SRC OUT_BAG`: dataset folders into MCAP bags.

Topics (log time = header stamp = the dataset's stamp, int ns):
- KITTI: ``/stereo/{left,right}/image_rect`` (mono8 from image_0/ image_1/),
  ``/stereo/{left,right}/camera_info`` from P0/P1 (D = 0, R = I), ``/ground_truth/odom``
  (nav_msgs/Odometry, frame ``odom`` with REP-103 axes at the first left camera, child
  ``stereo_left_optical``); ``--colour`` adds
  ``/stereo_color/{left,right}/{image_rect,camera_info}`` (bgr8 from image_2/ image_3/, P2/P3).
- EuRoC: ``/stereo/{left,right}/image_raw`` (mono8, distorted), camera_infos with the sensors' K/D
  and R/P of cv2.stereoRectify, ``/imu`` (sensor_msgs/Imu, frame ``imu0``), ``/ground_truth/odom``
  (frame ``world`` = Vicon, child ``stereo_left_optical`` = rectified cam0); ``--rectify`` adds
  ``/stereo/{left,right}/image_rect`` remapped with those camera_infos.
- Middlebury: one frame per scene: ``/stereo/{left,right}/image_rect`` (mono8),
  ``/stereo/{left,right}/image_rect_color`` (bgr8), camera_infos (nominal fx / baseline, see --fx),
  ``/ground_truth/disparity`` (stereo_msgs/DisparityImage), ``/ground_truth/mask/{nonocc,all,disc}``
  (mono8, 255 = inside).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from mvg_ros.bag.io import BagWriter
from mvg_ros.core.camera import StereoCameraModel
from mvg_ros.core.datasets import StereoSequence, load_euroc, load_kitti, read_image
from mvg_ros.errors import DatasetError
from mvg_ros.topics import (
    GT_DISPARITY,
    GT_MASK_PREFIX,
    GT_ODOM,
    IMU,
    LEFT_CAMERA_INFO,
    LEFT_FRAME,
    LEFT_IMAGE_RAW,
    LEFT_IMAGE_RECT,
    LEFT_IMAGE_RECT_COLOR,
    RIGHT_CAMERA_INFO,
    RIGHT_IMAGE_RAW,
    RIGHT_IMAGE_RECT,
    RIGHT_IMAGE_RECT_COLOR,
)

__all__ = ['add_arguments', 'run', 'TOPICS', 'convert_kitti', 'convert_euroc', 'convert_middlebury']

TOPICS = {
    'left_rect': LEFT_IMAGE_RECT,
    'right_rect': RIGHT_IMAGE_RECT,
    'left_raw': LEFT_IMAGE_RAW,
    'right_raw': RIGHT_IMAGE_RAW,
    'left_color': LEFT_IMAGE_RECT_COLOR,
    'right_color': RIGHT_IMAGE_RECT_COLOR,
    'left_info': LEFT_CAMERA_INFO,
    'right_info': RIGHT_CAMERA_INFO,
    'odom': GT_ODOM,
    'disparity': GT_DISPARITY,
    'imu': IMU,
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Sub-commands kitti / euroc / middlebury."""
    sub = parser.add_subparsers(dest='dataset', required=True, metavar='{kitti,euroc,middlebury}')
    k = sub.add_parser(
        'kitti', help='KITTI odometry sequence folder (image_0/, image_1/, calib.txt, times.txt)'
    )
    k.add_argument('src', type=Path, metavar='SEQ_DIR')
    k.add_argument('out', type=Path, metavar='OUT_BAG')
    k.add_argument(
        '--poses',
        type=Path,
        default=None,
        help='KITTI poses file (default: SEQ_DIR/../../poses/NAME.txt or SEQ_DIR/poses.txt if present)',
    )
    k.add_argument(
        '--colour',
        action='store_true',
        help='also write image_2/ image_3/ as /stereo_color/{left,right}/image_rect (bgr8) + camera_info',
    )
    e = sub.add_parser(
        'euroc', help='EuRoC ASL mav0/ folder (cam0/, cam1/, imu0/, state_groundtruth_estimate0/)'
    )
    e.add_argument('src', type=Path, metavar='MAV0_DIR')
    e.add_argument('out', type=Path, metavar='OUT_BAG')
    e.add_argument(
        '--alpha',
        type=float,
        default=0.0,
        help='cv2.stereoRectify alpha: 0 = only valid pixels (default), 1 = all source pixels',
    )
    e.add_argument(
        '--rectify',
        action='store_true',
        help='also write /stereo/{left,right}/image_rect (cv2.remap with the camera_infos, bilinear)',
    )
    e.add_argument(
        '--all-samples',
        action='store_true',
        help='write IMU and ground truth outside the image time span too (default: clip to it)',
    )
    m = sub.add_parser(
        'middlebury',
        help='Middlebury v2 scene folder (imL.png, imR.png, groundtruth.png, ...) or a folder of scenes',
    )
    m.add_argument('src', type=Path, metavar='SCENE_DIR')
    m.add_argument('out', type=Path, metavar='OUT_BAG')
    m.add_argument(
        '--fx',
        type=float,
        default=None,
        help='nominal focal length in px for the camera_info (Middlebury v2 has no calibration; '
        'default: image width)',
    )
    m.add_argument('--baseline-m', type=float, default=0.1, help='nominal baseline in m (default 0.1)')
    m.add_argument(
        '--start-ns',
        type=int,
        default=1_000_000_000,
        help='stamp of the first scene in ns (default 1e9); scenes follow 1 s apart',
    )
    for p in (k, e, m):
        p.add_argument('--overwrite', action='store_true', help='replace an existing output bag')
        p.add_argument('--no-progress', action='store_true', help='no progress bar')


def _encoding(img: np.ndarray, path: Path) -> str:
    if img.ndim == 2 and img.dtype == np.uint8:
        return 'mono8'
    if img.ndim == 2 and img.dtype == np.uint16:
        return 'mono16'
    if img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8:
        return 'bgr8'
    raise DatasetError(f'{path}: unsupported image {img.dtype} with shape {img.shape} (mono8/mono16/bgr8)')


def _read_checked(path: Path, size: tuple[int, int]) -> tuple[np.ndarray, str]:
    """The image at `path` and its encoding; DatasetError unless it is `size` (width, height)."""
    img = read_image(path)
    if (img.shape[1], img.shape[0]) != size:
        raise DatasetError(
            f'{path}: image is {img.shape[1]}x{img.shape[0]}, the camera is {size[0]}x{size[1]}'
        )
    return np.ascontiguousarray(img), _encoding(img, path)


def _write_stereo(
    writer: BagWriter,
    model: StereoCameraModel,
    left: Path,
    right: Path,
    stamp_ns: int,
    topics: tuple[str, str, str, str],
    rectified_topics: tuple[str, str] | None = None,
) -> None:
    """Images + camera_infos of one frame; topics = (left image, right image, left info, right info).

    With `rectified_topics`, the images remapped with the model's rectification maps go there too.
    """
    import cv2

    from mvg_ros.ros.convert import array_to_image, model_to_camera_infos

    size = (model.width, model.height)
    for topic, path, cam in ((topics[0], left, model.left), (topics[1], right, model.right)):
        img, encoding = _read_checked(path, size)
        writer.write(topic, array_to_image(img, encoding, stamp_ns, cam.frame_id), stamp_ns)
        if rectified_topics is not None:
            map_x, map_y = cam.rectification_maps()
            rect = cv2.remap(img, map_x, map_y, cv2.INTER_LINEAR)
            out_topic = rectified_topics[0] if cam is model.left else rectified_topics[1]
            writer.write(out_topic, array_to_image(rect, encoding, stamp_ns, cam.frame_id), stamp_ns)
    info_l, info_r = model_to_camera_infos(model, stamp_ns)
    writer.write(topics[2], info_l, stamp_ns)
    writer.write(topics[3], info_r, stamp_ns)


def _imu_msg(seq: StereoSequence, i: int) -> Any:
    from sensor_msgs.msg import Imu

    from mvg_ros.ros.convert import make_header

    imu = seq.imu
    assert imu is not None
    msg = Imu()
    msg.header = make_header(int(imu.stamps_ns[i]), imu.frame_id)
    msg.orientation_covariance = [-1.0] + [0.0] * 8  # orientation unknown (sensor_msgs/Imu convention)
    gx, gy, gz = (float(v) for v in imu.gyro_rad_s[i])
    ax, ay, az = (float(v) for v in imu.accel_m_s2[i])
    msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z = gx, gy, gz
    msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z = ax, ay, az
    # Discrete-time white-noise variance = density^2 * rate (EuRoC imu0/sensor.yaml); 0 = unknown.
    for field, density in (
        ('angular_velocity_covariance', imu.gyro_noise_density),
        ('linear_acceleration_covariance', imu.accel_noise_density),
    ):
        var = density**2 * imu.rate_hz if math.isfinite(density) else 0.0
        setattr(msg, field, [var, 0.0, 0.0, 0.0, var, 0.0, 0.0, 0.0, var])
    return msg


def _events(seq: StereoSequence, clip: bool) -> list[tuple[int, int, int]]:
    """(stamp_ns, kind, index) in write order; kind 0 = stereo frame, 1 = ground truth, 2 = IMU."""
    lo, hi = int(seq.stamps_ns[0]), int(seq.stamps_ns[-1])
    ev = [(int(s), 0, i) for i, s in enumerate(seq.stamps_ns)]
    if seq.gt_stamps_ns is not None:
        ev += [(int(s), 1, i) for i, s in enumerate(seq.gt_stamps_ns) if not clip or lo <= s <= hi]
    if seq.imu is not None:
        ev += [(int(s), 2, i) for i, s in enumerate(seq.imu.stamps_ns) if not clip or lo <= s <= hi]
    ev.sort()
    return ev


def _convert_sequence(
    seq: StereoSequence,
    src: Path,
    out: Path,
    clip: bool,
    colour: bool = False,
    rectify: bool = False,
    overwrite: bool = False,
    progress: bool = True,
) -> BagWriter:
    from mvg_ros.ros.convert import pose_to_odometry

    raw = not seq.rectified
    image_topics = (
        (TOPICS['left_raw'], TOPICS['right_raw']) if raw else (TOPICS['left_rect'], TOPICS['right_rect'])
    )
    topics = (*image_topics, TOPICS['left_info'], TOPICS['right_info'])
    events = _events(seq, clip)
    rect_topics = (TOPICS['left_rect'], TOPICS['right_rect']) if rectify else None
    if colour and seq.colour_paths is None:
        raise DatasetError(f'{src}: --colour given but no image_2/ and image_3/ with P2/P3 in calib.txt')
    writer = BagWriter(out, keep_partial=False, overwrite=overwrite)
    with (
        writer,
        tqdm(
            total=len(seq),
            unit='frame',
            desc=f'convert {seq.name}',
            file=sys.stderr,
            disable=not progress,
        ) as bar,
    ):
        for stamp_ns, kind, i in events:
            if kind == 0:
                _write_stereo(
                    writer, seq.camera, seq.left_paths[i], seq.right_paths[i], stamp_ns, topics, rect_topics
                )
                if colour and seq.colour_paths is not None and seq.colour_camera is not None:
                    _write_stereo(
                        writer,
                        seq.colour_camera,
                        seq.colour_paths[0][i],
                        seq.colour_paths[1][i],
                        stamp_ns,
                        (
                            '/stereo_color/left/image_rect',
                            '/stereo_color/right/image_rect',
                            '/stereo_color/left/camera_info',
                            '/stereo_color/right/camera_info',
                        ),
                    )
                bar.update(1)
            elif kind == 1:
                assert seq.T_world_cam is not None
                msg = pose_to_odometry(
                    seq.T_world_cam[i], stamp_ns, frame_id=seq.world_frame, child_frame_id=LEFT_FRAME
                )
                writer.write(TOPICS['odom'], msg, stamp_ns)
            else:
                writer.write(TOPICS['imu'], _imu_msg(seq, i), stamp_ns)
    return writer


def _convert_middlebury(
    src: Path,
    out: Path,
    fx: float | None,
    baseline_m: float,
    start_ns: int,
    overwrite: bool,
    progress: bool,
) -> tuple[BagWriter, int]:
    from mvg_ros.core.middlebury import find_scenes, load_scene
    from mvg_ros.ros.convert import array_to_image, disparity_to_msg, model_to_camera_infos

    scenes = find_scenes(src)
    if not baseline_m > 0:
        raise DatasetError(f'--baseline-m {baseline_m} must be > 0')
    if fx is not None and not fx > 0:
        raise DatasetError(f'--fx {fx} must be > 0')
    writer = BagWriter(out, keep_partial=False, overwrite=overwrite)
    with writer:
        for k, scene_dir in enumerate(
            tqdm(scenes, unit='scene', desc='convert middlebury', file=sys.stderr, disable=not progress)
        ):
            sc = load_scene(scene_dir)
            h, w = sc.left_gray.shape
            f = float(fx) if fx is not None else float(w)
            model = StereoCameraModel.from_rectified(w, h, f, (w - 1) / 2.0, (h - 1) / 2.0, baseline_m)
            stamp = int(start_ns) + k * 1_000_000_000
            lf, rf = model.left.frame_id, model.right.frame_id
            writer.write(TOPICS['left_rect'], array_to_image(sc.left_gray, 'mono8', stamp, lf), stamp)
            writer.write(TOPICS['right_rect'], array_to_image(sc.right_gray, 'mono8', stamp, rf), stamp)
            writer.write(TOPICS['left_color'], array_to_image(sc.left_bgr, 'bgr8', stamp, lf), stamp)
            writer.write(TOPICS['right_color'], array_to_image(sc.right_bgr, 'bgr8', stamp, rf), stamp)
            info_l, info_r = model_to_camera_infos(model, stamp)
            writer.write(TOPICS['left_info'], info_l, stamp)
            writer.write(TOPICS['right_info'], info_r, stamp)
            d_max = float(np.nanmax(sc.disparity_px))
            gt = disparity_to_msg(
                sc.disparity_px.astype(np.float32),
                stamp,
                lf,
                model.right.fx,
                model.baseline_m,
                0.0,
                float(math.ceil(d_max)),
                1.0 / 16.0,
                (0, 0, w, h),
            )
            writer.write(TOPICS['disparity'], gt, stamp)
            for name, mask in sc.masks.items():
                img = np.where(mask, 255, 0).astype(np.uint8)
                writer.write(GT_MASK_PREFIX + name, array_to_image(img, 'mono8', stamp, lf), stamp)
    return writer, len(scenes)


def _summary(
    name: str, writer: BagWriter, n: int, unit: str, t0: float, notes: Iterator[str] | tuple[str, ...]
) -> None:
    for note in notes:
        print(f'note: {note}', file=sys.stderr)
    size = sum(f.stat().st_size for f in writer.path.rglob('*') if f.is_file())
    counts = ' '.join(f'{t}={c}' for t, c in sorted(writer.counts.items()))
    print(
        f'convert {name}: {n} {unit}s -> {writer.path} ({size / 1e6:.1f} MB, {time.monotonic() - t0:.1f} s) '
        f'frames={n} bytes={size} {counts}'
    )


def convert_kitti(
    src: Path,
    out: Path,
    poses: Path | None = None,
    colour: bool = False,
    overwrite: bool = False,
    progress: bool = True,
) -> tuple[BagWriter, StereoSequence]:
    """`mvg-ros convert kitti SRC OUT`: a KITTI odometry sequence into a bag; (closed writer, sequence)."""
    seq = load_kitti(src, poses)
    writer = _convert_sequence(
        seq, Path(src), Path(out), False, colour=colour, overwrite=overwrite, progress=progress
    )
    return writer, seq


def convert_euroc(
    src: Path,
    out: Path,
    alpha: float = 0.0,
    rectify: bool = False,
    all_samples: bool = False,
    overwrite: bool = False,
    progress: bool = True,
) -> tuple[BagWriter, StereoSequence]:
    """`mvg-ros convert euroc SRC OUT`: an EuRoC mav0/ folder into a bag; (closed writer, sequence)."""
    if not (0.0 <= alpha <= 1.0 or alpha == -1.0):  # cv2.stereoRectify's accepted values
        raise DatasetError(f'--alpha {alpha}: must be in 0..1 (or -1, OpenCV default scaling)')
    seq = load_euroc(src, alpha)
    clip = not all_samples
    writer = _convert_sequence(
        seq, Path(src), Path(out), clip, rectify=rectify, overwrite=overwrite, progress=progress
    )
    return writer, seq


def convert_middlebury(
    src: Path,
    out: Path,
    fx: float | None = None,
    baseline_m: float = 0.1,
    start_ns: int = 1_000_000_000,
    overwrite: bool = False,
    progress: bool = True,
) -> tuple[BagWriter, int]:
    """`mvg-ros convert middlebury SRC OUT`: Middlebury v2 scene(s) into a bag; (closed writer, scenes)."""
    return _convert_middlebury(Path(src), Path(out), fx, baseline_m, start_ns, overwrite, progress)


def run(args: argparse.Namespace) -> int:
    """Convert the dataset folder into a bag; DatasetError / BagError leave no output behind."""
    t0 = time.monotonic()
    progress = not args.no_progress
    if args.dataset == 'middlebury':
        writer, n = convert_middlebury(
            args.src, args.out, args.fx, args.baseline_m, args.start_ns, args.overwrite, progress
        )
        _summary('middlebury', writer, n, 'scene', t0, ())
        return 0
    if args.dataset == 'kitti':
        writer, seq = convert_kitti(args.src, args.out, args.poses, args.colour, args.overwrite, progress)
    else:
        writer, seq = convert_euroc(
            args.src, args.out, args.alpha, args.rectify, args.all_samples, args.overwrite, progress
        )
    _summary(args.dataset, writer, len(seq), 'frame', t0, seq.notes)
    return 0
