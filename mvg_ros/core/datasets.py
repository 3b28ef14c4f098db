"""Readers of stereo dataset folders: KITTI odometry and EuRoC ASL (pure numpy / OpenCV).

Both readers return a :class:`StereoSequence`: the stereo camera model, image stamps (int ns),
image paths, and ground truth as ``T_world_cam`` (4x4, the *rectified left camera optical frame*
in the dataset's world frame, metres). Middlebury pairs are read by ``mvg_ros.core.middlebury``.

World frames (see README "Datasets"):
- KITTI: ``odom`` = REP-103 axes (x forward, y left, z up) at the first left camera; the KITTI
  poses (left camera in the first camera's optical frame) are rotated by :data:`R_ODOM_OPTICAL`.
- EuRoC: ``world`` = the Vicon frame of the dataset (z up); ``T_world_cam = T_WB @ T_BS(cam0) @ R1^T``.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import re
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt
import yaml

from mvg_ros.core.camera import R_BODY_OPTICAL, CameraModel, StereoCameraModel
from mvg_ros.core.metrics import T_from_quat
from mvg_ros.errors import DatasetError
from mvg_ros.topics import LEFT_FRAME, ODOM_FRAME, RIGHT_FRAME

__all__ = [
    'R_ODOM_OPTICAL',
    'ImuData',
    'StereoSequence',
    'load_kitti',
    'load_euroc',
    'read_image',
    'read_kitti_calib',
    'read_kitti_poses',
    'LEFT_FRAME',
    'RIGHT_FRAME',
]

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


#: Rotation taking optical-frame vectors (z fwd, x right, y down) to REP-103 body axes (x fwd, y left, z up).
R_ODOM_OPTICAL = R_BODY_OPTICAL


@dataclasses.dataclass(frozen=True)
class ImuData:
    """IMU samples: stamps int ns (N,), gyro rad/s (N,3), accel m/s^2 (N,3) in the IMU frame."""

    stamps_ns: IntArray
    gyro_rad_s: FloatArray
    accel_m_s2: FloatArray
    rate_hz: float
    gyro_noise_density: float  # rad / s / sqrt(Hz)
    accel_noise_density: float  # m / s^2 / sqrt(Hz)
    frame_id: str = 'imu0'


@dataclasses.dataclass(frozen=True)
class StereoSequence:
    """A stereo sequence on disk; ``T_world_cam[i]``: left rectified optical frame at ``gt_stamps_ns[i]``."""

    name: str
    camera: StereoCameraModel
    stamps_ns: IntArray
    left_paths: tuple[Path, ...]
    right_paths: tuple[Path, ...]
    rectified: bool
    world_frame: str
    gt_stamps_ns: IntArray | None = None
    T_world_cam: FloatArray | None = None
    imu: ImuData | None = None
    colour_paths: tuple[tuple[Path, ...], tuple[Path, ...]] | None = None
    colour_camera: StereoCameraModel | None = None
    notes: tuple[str, ...] = ()  # human-readable reports of what was skipped or assumed

    def __len__(self) -> int:
        return len(self.left_paths)


def read_image(path: Path, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    """The image at `path` (cv2.imread flags); DatasetError naming the file if missing or unreadable."""
    if not path.is_file():
        raise DatasetError(f'{path}: image file missing')
    img = cv2.imread(str(path), flags)
    if img is None or img.size == 0:
        raise DatasetError(f'{path}: corrupted or unreadable image ({path.stat().st_size} bytes)')
    return img


def _image_size(path: Path) -> tuple[int, int]:
    img = read_image(path, cv2.IMREAD_GRAYSCALE)
    return int(img.shape[1]), int(img.shape[0])


# ---------------------------------------------------------------------------------------------- KITTI

_CALIB_LINE = re.compile(r'^\s*([A-Za-z_][A-Za-z0-9_]*)\s*:\s*(.*)$')


def read_kitti_calib(path: Path) -> dict[str, FloatArray]:
    """The ``NAME: 12 numbers`` lines of a KITTI calib.txt as 3x4 arrays (P0..P3, Tr, ...); P0/P1 required."""
    if not path.is_file():
        raise DatasetError(f'{path}: calib.txt missing (KITTI odometry layout needs SEQ_DIR/calib.txt)')
    mats: dict[str, FloatArray] = {}
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        m = _CALIB_LINE.match(line)
        if m is None:
            raise DatasetError(f'{path}:{lineno}: expected "NAME: 12 numbers", got {line[:60]!r}')
        try:
            values = [float(v) for v in m.group(2).split()]
        except ValueError as exc:
            raise DatasetError(f'{path}:{lineno}: {m.group(1)} has a non-numeric value: {exc}') from exc
        if len(values) != 12:
            raise DatasetError(f'{path}:{lineno}: {m.group(1)} has {len(values)} numbers, expected 12 (3x4)')
        mats[m.group(1)] = np.array(values).reshape(3, 4)
    missing = [k for k in ('P0', 'P1') if k not in mats]
    if missing:
        raise DatasetError(
            f'{path}: no {" and ".join(missing)} line (found: {", ".join(mats) or "none"}); '
            f'KITTI calib.txt needs "P0:" and "P1:" with 12 numbers each'
        )
    return mats


def read_kitti_poses(path: Path) -> FloatArray:
    """A KITTI poses file (one 3x4 row-major pose per line) as (N,4,4); DatasetError on a bad line."""
    if not path.is_file():
        raise DatasetError(f'{path}: poses file missing')
    poses = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            values = [float(v) for v in line.split()]
        except ValueError as exc:
            raise DatasetError(f'{path}:{lineno}: non-numeric value: {exc}') from exc
        if len(values) != 12 or not all(math.isfinite(v) for v in values):
            raise DatasetError(f'{path}:{lineno}: expected 12 finite numbers (3x4 pose), got {len(values)}')
        T = np.eye(4)
        T[:3, :] = np.reshape(values, (3, 4))
        poses.append(T)
    if not poses:
        raise DatasetError(f'{path}: poses file is empty')
    return np.stack(poses)


def _read_times(path: Path) -> IntArray:
    if not path.is_file():
        raise DatasetError(f'{path}: times.txt missing (KITTI odometry layout needs SEQ_DIR/times.txt)')
    stamps = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            t_s = float(line.split()[0])
        except ValueError as exc:
            raise DatasetError(f'{path}:{lineno}: not a time in seconds: {line[:40]!r}') from exc
        if not math.isfinite(t_s) or t_s < 0:
            raise DatasetError(f'{path}:{lineno}: time {t_s} s must be finite and >= 0')
        stamps.append(round(t_s * 1e9))
    arr = np.array(stamps, dtype=np.int64)
    if arr.size > 1 and np.any(np.diff(arr) <= 0):
        i = int(np.argmax(np.diff(arr) <= 0))
        raise DatasetError(f'{path}:{i + 2}: times must increase ({arr[i]} ns then {arr[i + 1]} ns)')
    return arr


def _pngs(folder: Path) -> tuple[Path, ...]:
    return tuple(sorted(p for p in folder.iterdir() if p.suffix.lower() in ('.png', '.jpg', '.jpeg')))


def _default_kitti_poses(seq_dir: Path) -> Path | None:
    """``SEQ_DIR/../../poses/NAME.txt`` (KITTI download layout) or ``SEQ_DIR/poses.txt`` if present."""
    for cand in (seq_dir.parent.parent / 'poses' / f'{seq_dir.name}.txt', seq_dir / 'poses.txt'):
        if cand.is_file():
            return cand
    return None


def _relative_pair(
    P_left: FloatArray, P_right: FloatArray, size: tuple[int, int], frames: tuple[str, str]
) -> StereoCameraModel:
    """A rectified pair from two KITTI projections; the left one becomes the reference (P[0,3] = 0)."""
    Pl, Pr = P_left.copy(), P_right.copy()
    Pr[:, 3] -= Pl[:, 3]
    Pl[:, 3] = 0.0
    K = Pl[:, :3]
    D = np.zeros(5)
    return StereoCameraModel(
        CameraModel(size[0], size[1], K, D, np.eye(3), Pl, 'plumb_bob', frames[0]),
        CameraModel(size[0], size[1], Pr[:, :3], D, np.eye(3), Pr, 'plumb_bob', frames[1]),
    )


def load_kitti(seq_dir: Path, poses: Path | None = None) -> StereoSequence:
    """A KITTI odometry sequence folder (image_0/, image_1/, calib.txt, times.txt [, image_2/, image_3/]).

    Poses: `poses` if given, else ``SEQ_DIR/../../poses/NAME.txt`` or ``SEQ_DIR/poses.txt`` if
    present (else no ground truth). Stamps are times.txt rounded to integer ns.
    """
    seq_dir = Path(seq_dir)
    if not seq_dir.is_dir():
        raise DatasetError(f'{seq_dir}: not a folder')
    for sub in ('image_0', 'image_1'):
        if not (seq_dir / sub).is_dir():
            raise DatasetError(
                f'{seq_dir}: not a KITTI odometry sequence folder: {sub}/ missing '
                f'(expected image_0/, image_1/, calib.txt, times.txt)'
            )
    calib = read_kitti_calib(seq_dir / 'calib.txt')
    left, right = _pngs(seq_dir / 'image_0'), _pngs(seq_dir / 'image_1')
    if not left:
        raise DatasetError(f'{seq_dir / "image_0"}: no images')
    if len(left) != len(right) or [p.name for p in left] != [p.name for p in right]:
        raise DatasetError(
            f'{seq_dir}: image_0/ has {len(left)} images, image_1/ has {len(right)}; names must pair up'
        )
    stamps = _read_times(seq_dir / 'times.txt')
    if stamps.size != len(left):
        raise DatasetError(f'{seq_dir / "times.txt"}: {stamps.size} times for {len(left)} images in image_0/')
    size = _image_size(left[0])
    camera = _relative_pair(calib['P0'], calib['P1'], size, (LEFT_FRAME, RIGHT_FRAME))
    notes: list[str] = []
    colour_paths = None
    colour_camera = None
    if (seq_dir / 'image_2').is_dir() and (seq_dir / 'image_3').is_dir():
        c2, c3 = _pngs(seq_dir / 'image_2'), _pngs(seq_dir / 'image_3')
        if 'P2' not in calib or 'P3' not in calib:
            notes.append(f'{seq_dir}: image_2/, image_3/ present but calib.txt lacks P2/P3: colour skipped')
        elif len(c2) != len(left) or len(c3) != len(left):
            raise DatasetError(
                f'{seq_dir}: image_2/ has {len(c2)} and image_3/ {len(c3)} images, image_0/ has {len(left)}'
            )
        else:
            colour_paths = (c2, c3)
            colour_camera = _relative_pair(
                calib['P2'],
                calib['P3'],
                _image_size(c2[0]),
                ('stereo_color_left_optical', 'stereo_color_right_optical'),
            )
    poses_path = Path(poses) if poses is not None else _default_kitti_poses(seq_dir)
    gt_stamps = T_world_cam = None
    if poses_path is not None:
        T_cam0_cam = read_kitti_poses(poses_path)
        if len(T_cam0_cam) != len(left):
            raise DatasetError(
                f'{poses_path}: {len(T_cam0_cam)} poses for {len(left)} images in {seq_dir / "image_0"}'
            )
        T_odom_cam0 = np.eye(4)
        T_odom_cam0[:3, :3] = R_ODOM_OPTICAL
        T_world_cam = T_odom_cam0 @ T_cam0_cam
        gt_stamps = stamps
        notes.append(f'ground truth: {poses_path}')
    else:
        notes.append(f'{seq_dir}: no poses file found (give --poses): no ground truth written')
    return StereoSequence(
        name=seq_dir.name,
        camera=camera,
        stamps_ns=stamps,
        left_paths=left,
        right_paths=right,
        rectified=True,
        world_frame=ODOM_FRAME,
        gt_stamps_ns=gt_stamps,
        T_world_cam=T_world_cam,
        colour_paths=colour_paths,
        colour_camera=colour_camera,
        notes=tuple(notes),
    )


# ---------------------------------------------------------------------------------------------- EuRoC


def _read_yaml(path: Path) -> dict:
    if not path.is_file():
        raise DatasetError(f'{path}: sensor.yaml missing')
    text = path.read_text()
    if text.startswith('%YAML'):
        text = text.split('\n', 1)[1] if '\n' in text else ''
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise DatasetError(f'{path}: not valid YAML: {str(exc).splitlines()[0]}') from exc
    if not isinstance(data, dict):
        raise DatasetError(f'{path}: expected a mapping, got {type(data).__name__}')
    return data


def _yaml_field(path: Path, data: dict, key: str, n: int | None = None) -> list[float]:
    if key not in data:
        raise DatasetError(f'{path}: field {key!r} missing')
    value = data[key]
    if isinstance(value, dict):
        value = value.get('data')
    try:
        values = [float(v) for v in value]
    except (TypeError, ValueError) as exc:
        raise DatasetError(f'{path}: field {key!r} is not a list of numbers: {value!r}') from exc
    if n is not None and len(values) != n:
        raise DatasetError(f'{path}: field {key!r} has {len(values)} numbers, expected {n}')
    return values


def _read_csv_rows(path: Path, min_cols: int) -> list[list[str]]:
    if not path.is_file():
        raise DatasetError(f'{path}: data.csv missing')
    rows = []
    with path.open(newline='') as fh:
        for lineno, row in enumerate(csv.reader(fh), start=1):
            if not row or row[0].lstrip().startswith('#'):
                continue
            if len(row) < min_cols:
                raise DatasetError(f'{path}:{lineno}: {len(row)} columns, expected >= {min_cols}')
            rows.append([c.strip() for c in row])
    return rows


def _stamp(path: Path, text: str) -> int:
    try:
        return int(text)
    except ValueError as exc:
        raise DatasetError(f'{path}: timestamp {text!r} is not integer nanoseconds') from exc


def _numbers(path: Path, rows: list[list[str]], cols: slice) -> FloatArray:
    try:
        return np.array([[float(v) for v in r[cols]] for r in rows], dtype=np.float64).reshape(len(rows), -1)
    except ValueError as exc:
        raise DatasetError(f'{path}: non-numeric value: {exc}') from exc


def _euroc_camera(cam_dir: Path) -> tuple[tuple[int, int], FloatArray, FloatArray, FloatArray]:
    """(size, K, D (5, plumb_bob), T_body_cam) of an EuRoC camera from its sensor.yaml."""
    path = cam_dir / 'sensor.yaml'
    data = _read_yaml(path)
    fu, fv, cu, cv = _yaml_field(path, data, 'intrinsics', 4)
    res = _yaml_field(path, data, 'resolution', 2)
    model = data.get('distortion_model', 'radial-tangential')
    if model not in ('radial-tangential', 'radtan'):
        raise DatasetError(f'{path}: distortion_model {model!r} not supported (radial-tangential only)')
    dist = _yaml_field(path, data, 'distortion_coefficients')
    if len(dist) not in (4, 5):
        raise DatasetError(
            f'{path}: distortion_coefficients has {len(dist)} numbers, expected 4 (k1 k2 p1 p2)'
        )
    T_BS = np.array(_yaml_field(path, data, 'T_BS', 16)).reshape(4, 4)
    R = T_BS[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or not np.allclose(T_BS[3], [0, 0, 0, 1]):
        raise DatasetError(
            f'{path}: T_BS is not a rigid transform (rotation not orthonormal or last row != 0 0 0 1)'
        )
    K = np.array([[fu, 0.0, cu], [0.0, fv, cv], [0.0, 0.0, 1.0]])
    D = np.zeros(5)
    D[: len(dist)] = dist
    return (int(res[0]), int(res[1])), K, D, T_BS


def _euroc_images(cam_dir: Path) -> tuple[dict[int, Path], list[str]]:
    """stamp_ns -> image path for the data.csv rows whose file exists; notes about the missing ones."""
    rows = _read_csv_rows(cam_dir / 'data.csv', 2)
    found: dict[int, Path] = {}
    missing: list[str] = []
    for row in rows:
        # a row that cannot name an image is malformed, not a missing image
        if not row[0].isdigit() or not row[1] or Path(row[1]).name != row[1]:
            raise DatasetError(
                f'{cam_dir / "data.csv"}: malformed row {",".join(row)!r}: expected '
                f'timestamp_ns,filename (integer nanoseconds, a file name in data/)'
            )
        path = cam_dir / 'data' / row[1]
        if path.is_file():
            found[_stamp(cam_dir / 'data.csv', row[0])] = path
        else:
            missing.append(row[1])
    notes = []
    if missing:
        notes.append(
            f'{cam_dir / "data.csv"}: {len(missing)} listed image(s) missing on disk, skipped '
            f'({", ".join(missing[:4])}{", ..." if len(missing) > 4 else ""})'
        )
    return found, notes


def load_euroc(mav0_dir: Path, rectify_alpha: float = 0.0) -> StereoSequence:
    """An EuRoC ASL ``mav0/`` folder: cam0/cam1 (raw, radial-tangential), imu0/, state_groundtruth_estimate0/.

    The camera_infos keep each sensor's K and D; R and P come from cv2.stereoRectify of the two
    sensors (CALIB_ZERO_DISPARITY, `rectify_alpha` 0 = only valid pixels). Only stamps present in
    both data.csv files with both images on disk are kept; the rest is reported in ``notes``.
    """
    mav0 = Path(mav0_dir)
    if not mav0.is_dir():
        raise DatasetError(f'{mav0}: not a folder')
    if (mav0 / 'mav0').is_dir():
        mav0 = mav0 / 'mav0'
    for sub in ('cam0', 'cam1'):
        if not (mav0 / sub / 'data.csv').is_file():
            raise DatasetError(
                f'{mav0}: not an EuRoC ASL mav0/ folder: {sub}/data.csv missing '
                f'(expected cam0/, cam1/ with data.csv, sensor.yaml and data/)'
            )
    size0, K0, D0, T_B_c0 = _euroc_camera(mav0 / 'cam0')
    size1, K1, D1, T_B_c1 = _euroc_camera(mav0 / 'cam1')
    if size0 != size1:
        raise DatasetError(f'{mav0}: cam0 resolution {size0} != cam1 resolution {size1}')
    T_c1_c0 = np.linalg.inv(T_B_c1) @ T_B_c0
    rect = cv2.stereoRectify(
        K0,
        D0,
        K1,
        D1,
        size0,
        T_c1_c0[:3, :3].copy(),
        T_c1_c0[:3, 3:].copy(),
        flags=cv2.CALIB_ZERO_DISPARITY,
        alpha=rectify_alpha,
    )
    R1, R2, P1, P2 = (np.asarray(m, dtype=np.float64) for m in rect[:4])
    camera = StereoCameraModel(
        CameraModel(size0[0], size0[1], K0, D0, R1, P1, 'plumb_bob', LEFT_FRAME),
        CameraModel(size1[0], size1[1], K1, D1, R2, P2, 'plumb_bob', RIGHT_FRAME),
    )
    left, notes0 = _euroc_images(mav0 / 'cam0')
    right, notes1 = _euroc_images(mav0 / 'cam1')
    notes = notes0 + notes1
    common = sorted(set(left) & set(right))
    only = sorted(set(left) ^ set(right))
    if only:
        notes.append(f'{mav0}: {len(only)} stamp(s) in one camera only, skipped ({only[0]}, ...)')
    if not common:
        raise DatasetError(f'{mav0}: no stamp has both a cam0 and a cam1 image on disk')
    first_size = _image_size(left[common[0]])
    if first_size != size0:
        raise DatasetError(f'{left[common[0]]}: image size {first_size} != sensor.yaml resolution {size0}')
    imu = _euroc_imu(mav0 / 'imu0') if (mav0 / 'imu0' / 'data.csv').is_file() else None
    if imu is None:
        notes.append(f'{mav0}: no imu0/data.csv: no IMU written')
    gt_stamps = T_world_cam = None
    gt_csv = mav0 / 'state_groundtruth_estimate0' / 'data.csv'
    if gt_csv.is_file():
        rows = _read_csv_rows(gt_csv, 8)
        if not rows:
            raise DatasetError(f'{gt_csv}: no rows')
        gt_stamps = np.array([_stamp(gt_csv, r[0]) for r in rows], dtype=np.int64)
        vals = _numbers(gt_csv, rows, slice(1, 8))
        T_cam0_rect = np.eye(4)
        T_cam0_rect[:3, :3] = R1.T
        T_world_body = np.stack([T_from_quat(v[:3], v[[4, 5, 6, 3]]) for v in vals])
        T_world_cam = T_world_body @ T_B_c0 @ T_cam0_rect
        notes.append(f'ground truth: {gt_csv} ({len(rows)} poses, body -> rectified cam0 via T_BS and R1)')
    else:
        notes.append(f'{mav0}: no state_groundtruth_estimate0/data.csv: no ground truth written')
    return StereoSequence(
        name=mav0.parent.name if mav0.name == 'mav0' else mav0.name,
        camera=camera,
        stamps_ns=np.array(common, dtype=np.int64),
        left_paths=tuple(left[s] for s in common),
        right_paths=tuple(right[s] for s in common),
        rectified=False,
        world_frame='world',
        gt_stamps_ns=gt_stamps,
        T_world_cam=T_world_cam,
        imu=imu,
        notes=tuple(notes),
    )


def _euroc_imu(imu_dir: Path) -> ImuData:
    csv_path = imu_dir / 'data.csv'
    rows = _read_csv_rows(csv_path, 7)
    if not rows:
        raise DatasetError(f'{csv_path}: no rows')
    vals = _numbers(csv_path, rows, slice(1, 7))
    stamps = np.array([_stamp(csv_path, r[0]) for r in rows], dtype=np.int64)
    rate, gyro_nd, accel_nd = 200.0, math.nan, math.nan
    if (imu_dir / 'sensor.yaml').is_file():
        data = _read_yaml(imu_dir / 'sensor.yaml')
        rate = float(data.get('rate_hz', rate))
        gyro_nd = float(data.get('gyroscope_noise_density', math.nan))
        accel_nd = float(data.get('accelerometer_noise_density', math.nan))
    return ImuData(stamps, vals[:, :3], vals[:, 3:6], rate, gyro_nd, accel_nd)
