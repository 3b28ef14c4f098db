"""`mvg-ros synth OUT_BAG ...`: render a synthetic stereo sequence with ground truth into an MCAP bag.

Topics (every message of frame i is stamped and logged at the frame's ``stamp_ns``):

- ``/stereo/left/image_rect``, ``/stereo/right/image_rect``: sensor_msgs/Image (mono8 or bgr8),
  frame ids ``stereo_left_optical`` / ``stereo_right_optical``;
- ``/stereo/left/camera_info``, ``/stereo/right/camera_info``: ideal rectified pair (D = 0,
  R = I, right P[0,3] = -fx * baseline), also with ``--right-rotation-deg`` (the images are
  then mis-rectified by that rotation of the right camera, which the calibration does not tell);
- ``/ground_truth/disparity``: stereo_msgs/DisparityImage of the left camera (f = fx,
  T = baseline, min_disparity 0, invalid = sky written as -1), rounded to ``GT_STEP_PX`` =
  1/256 px (= ``delta_d``) so that the zstd-compressed bag stays small;
- ``/ground_truth/odom``: nav_msgs/Odometry, frame_id ``odom`` (the synthetic world frame, x
  forward, y left, z up), child_frame_id ``stereo_left_optical``: the pose T_odom_cam of the left
  optical frame (z forward, x right, y down), twist zero.

The same arguments give a byte-identical bag: stamps derive from the frame index only, the
renderer is seeded, and the rosbags MCAP writer (zstd chunk compression) puts no wall-clock
time into the bag.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mvg_ros.bag.io import BagWriter
from mvg_ros.core.synth import ENCODINGS, SCENES, TRAJECTORIES, Sequence_, StereoFrame, SynthConfig
from mvg_ros.errors import SynthError
from mvg_ros.ros.convert import array_to_image, disparity_to_msg, model_to_camera_infos, pose_to_odometry
from mvg_ros.topics import (
    GT_DISPARITY,
    GT_ODOM,
    LEFT_CAMERA_INFO,
    LEFT_IMAGE_RECT,
    ODOM_FRAME,
    RIGHT_CAMERA_INFO,
    RIGHT_IMAGE_RECT,
)

__all__ = ['TOPICS', 'ODOM_FRAME', 'add_arguments', 'run', 'write_bag']

TOPICS = {
    'left_image': LEFT_IMAGE_RECT,
    'right_image': RIGHT_IMAGE_RECT,
    'left_info': LEFT_CAMERA_INFO,
    'right_info': RIGHT_CAMERA_INFO,
    'odom': GT_ODOM,
    'disparity': GT_DISPARITY,
}
GT_STEP_PX = 1.0 / 256.0  # resolution of the ground-truth disparity stored in the bag


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Command-line options of `mvg-ros synth`."""
    d = SynthConfig()
    parser.add_argument('out_bag', metavar='OUT_BAG', help='output rosbag2 directory (MCAP)')
    parser.add_argument('--scene', default=d.scene, help=f'one of {", ".join(SCENES)} (default %(default)s)')
    parser.add_argument(
        '--trajectory', default=d.trajectory, help=f'one of {", ".join(TRAJECTORIES)} (default %(default)s)'
    )
    parser.add_argument('--frames', type=int, default=d.frames, help='number of frames (default %(default)s)')
    parser.add_argument('--width', type=int, default=d.width, help='image width px (default %(default)s)')
    parser.add_argument('--height', type=int, default=d.height, help='image height px (default %(default)s)')
    parser.add_argument('--rate', type=float, default=d.rate_hz, help='frame rate Hz (default %(default)s)')
    parser.add_argument(
        '--seed', type=int, default=d.seed, help='seed (default %(default)s)'
    )
    parser.add_argument(
        '--encoding', default=d.encoding, help=f'one of {", ".join(ENCODINGS)} (default %(default)s)'
    )
    parser.add_argument(
        '--noise',
        type=float,
        default=d.noise_sigma,
        help='sensor noise sigma, grey levels (default %(default)s)',
    )
    parser.add_argument(
        '--exposure',
        type=float,
        default=d.exposure,
        help='relative exposure change between frames, 0..1 (0.1 = +-10%%, period 6 s; default %(default)s)',
    )
    parser.add_argument('--fx', type=float, default=None, help='focal length px (default 0.7 * width)')
    parser.add_argument('--cx', type=float, default=None, help='principal point x px (default (W-1)/2)')
    parser.add_argument('--cy', type=float, default=None, help='principal point y px (default (H-1)/2)')
    parser.add_argument(
        '--baseline', type=float, default=d.baseline_m, help='baseline m (default %(default)s)'
    )
    parser.add_argument(
        '--speed', type=float, default=None, help='m/s (default: the scene/trajectory default)'
    )
    parser.add_argument(
        '--textureless',
        type=float,
        default=d.textureless,
        help='fraction 0..1 of surfaces rendered flat (textureless; default %(default)s)',
    )
    parser.add_argument(
        '--right-rotation-deg',
        default=None,
        metavar='RX,RY,RZ',
        help='turn the right camera by these angles (deg) about its optical x, y, z axes without '
        'telling the camera_info: a mis-rectified rig (default 0,0,0)',
    )
    parser.add_argument('--overwrite', action='store_true', help='replace an existing bag at OUT_BAG')
    parser.add_argument('--no-progress', action='store_true', help='no progress bar')


def _angles(text: str | None) -> tuple[float, float, float]:
    if text is None:
        return (0.0, 0.0, 0.0)
    try:
        rx, ry, rz = (float(v) for v in text.split(','))
    except ValueError as exc:
        raise SynthError(f'--right-rotation-deg {text!r}: expected three numbers RX,RY,RZ in deg') from exc
    return (rx, ry, rz)


def config_from_args(args: argparse.Namespace) -> SynthConfig:
    """SynthConfig from parsed arguments (SynthError on bad values)."""
    return SynthConfig(
        scene=args.scene,
        trajectory=args.trajectory,
        frames=args.frames,
        width=args.width,
        height=args.height,
        rate_hz=args.rate,
        seed=args.seed,
        encoding=args.encoding,
        noise_sigma=args.noise,
        exposure=args.exposure,
        fx=args.fx,
        cx=args.cx,
        cy=args.cy,
        baseline_m=args.baseline,
        speed_mps=args.speed,
        textureless=args.textureless,
        right_rotation_deg=_angles(args.right_rotation_deg),
    )


def _write_frame(writer: BagWriter, seq: Sequence_, frame: StereoFrame) -> None:
    model = seq.model
    stamp = frame.stamp_ns
    enc = seq.config.encoding
    left_info, right_info = model_to_camera_infos(model, stamp)
    writer.write(TOPICS['left_info'], left_info, stamp)
    writer.write(TOPICS['right_info'], right_info, stamp)
    left, right = model.left.frame_id, model.right.frame_id
    writer.write(TOPICS['left_image'], array_to_image(frame.left, enc, stamp, left), stamp)
    writer.write(TOPICS['right_image'], array_to_image(frame.right, enc, stamp, right), stamp)
    step = np.float32(GT_STEP_PX)
    d = (np.round(frame.disparity_px / step) * step).astype(np.float32)
    finite = d[d == d]  # not NaN
    d_max = math.ceil(float(finite.max())) if finite.size else 1.0
    msg = disparity_to_msg(
        d, stamp, left, model.fx, model.baseline_m, 0.0, float(d_max), delta_d=GT_STEP_PX
    )
    writer.write(TOPICS['disparity'], msg, stamp)
    odom = pose_to_odometry(frame.T_world_cam, stamp, ODOM_FRAME, left)
    writer.write(TOPICS['odom'], odom, stamp)


def write_bag(
    out_bag: str | Path, config: SynthConfig, overwrite: bool = False, progress: bool = True
) -> Sequence_:
    """Render ``config`` into the MCAP bag ``out_bag``; nothing is left behind on error."""
    seq = Sequence_(config)  # validates everything before the bag is created
    with BagWriter(out_bag, storage='mcap', keep_partial=False, overwrite=overwrite, compress=True) as writer:
        bar = tqdm(range(len(seq)), desc='synth', unit='frame', disable=not progress, leave=False)
        for i in bar:
            _write_frame(writer, seq, seq.frame(i))
    return seq


def run(args: argparse.Namespace) -> int:
    """Entry point of `mvg-ros synth`."""
    config = config_from_args(args)
    out = Path(args.out_bag)
    if out.exists() and not args.overwrite:
        raise SynthError(f'{out}: exists already; pass --overwrite to replace it')
    t0 = time.perf_counter()
    seq = write_bag(out, config, overwrite=args.overwrite, progress=not args.no_progress)
    elapsed = time.perf_counter() - t0
    size_mb = sum(f.stat().st_size for f in out.rglob('*') if f.is_file()) / 1e6
    c = config
    rx, ry, rz = c.right_rotation_deg
    turned = f', right camera turned {rx:g},{ry:g},{rz:g} deg (not in camera_info)' if rx or ry or rz else ''
    print(
        f'synth: wrote {out} ({c.frames} frames {c.width}x{c.height} {c.encoding}, scene {c.scene}, '
        f'trajectory {c.trajectory} at {seq.trajectory.speed_mps:.2f} m/s, {c.rate_hz:g} Hz, '
        f'baseline {seq.model.baseline_m:g} m, fx {seq.model.fx:g}{turned}) '
        f'in {elapsed:.1f} s, {size_mb:.1f} MB '
        f'frames={c.frames} seconds={elapsed:.3f} mb={size_mb:.2f}'
    )
    return 0
