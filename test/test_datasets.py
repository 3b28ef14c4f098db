"""Dataset readers and `mvg-ros convert`: generated KITTI / EuRoC / Middlebury folders, real excerpts."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from mvg_ros.bag.io import bag_topics, deserialize, read_messages
from mvg_ros.cli import main
from mvg_ros.core.datasets import R_ODOM_OPTICAL, load_euroc, load_kitti
from mvg_ros.core.metrics import T_from_quat
from mvg_ros.errors import DatasetError

DATA = Path(__file__).resolve().parents[2] / 'shared' / 'data'
KITTI_REAL = DATA / 'kitti_odometry' / 'sequences' / 'excerpt_a'
EUROC_REAL = DATA / 'euroc_mav' / 'V1_01_easy_micro' / 'mav0'
MIDDLEBURY_REAL = DATA / 'middlebury_v2'

FX, CX, CY, BASELINE = 707.0912, 601.8873, 183.1104, 0.5372


def _row(P):
    return ' '.join(f'{v:.12e}' for v in np.asarray(P).reshape(-1))


def make_kitti(root: Path, n=6, size=(96, 40), colour=False, poses=True) -> Path:
    """A KITTI odometry layout: sequences/07/{image_0,image_1,calib.txt,times.txt}, poses/07.txt."""
    seq = root / 'sequences' / '07'
    rng = np.random.default_rng(1)
    dirs = ['image_0', 'image_1'] + (['image_2', 'image_3'] if colour else [])
    for d in dirs:
        (seq / d).mkdir(parents=True)
        for i in range(n):
            shape = (size[1], size[0], 3) if d in ('image_2', 'image_3') else (size[1], size[0])
            cv2.imwrite(str(seq / d / f'{i:06d}.png'), rng.integers(0, 255, shape, dtype=np.uint8))
    K = np.array([[FX, 0, CX], [0, FX, CY], [0, 0, 1]])
    P0 = np.hstack([K, np.zeros((3, 1))])
    P1 = P0.copy()
    P1[0, 3] = -FX * BASELINE
    P2 = P0.copy()
    P2[:, 3] = [46.8885, 0.0, 0.0]
    P3 = P0.copy()
    P3[:, 3] = [-333.4597, 1.93, 0.003]
    Tr = np.hstack([np.eye(3), [[0.1], [0.2], [0.3]]])
    lines = [f'P{k}: {_row(P)}' for k, P in enumerate((P0, P1, P2, P3))] + [f'Tr: {_row(Tr)}']
    (seq / 'calib.txt').write_text('\n'.join(lines) + '\n')
    (seq / 'times.txt').write_text(''.join(f'{0.1037 * i:.6e}\n' for i in range(n)))
    if poses:
        (root / 'poses').mkdir()
        rows = []
        for i in range(n):
            T = T_from_quat([0.01 * i, -0.002 * i, 0.8 * i], [0, np.sin(0.01 * i), 0, np.cos(0.01 * i)])
            rows.append(_row(T[:3, :]))
        (root / 'poses' / '07.txt').write_text('\n'.join(rows) + '\n')
    return seq


EUROC_T_BS = {
    'cam0': [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975,
             0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768,
             -0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949, 0, 0, 0, 1],
    'cam1': [0.0125552670891, -0.999755099723, 0.0182237714554, -0.0198435579556,
             0.999598781151, 0.0130119051815, 0.0251588363115, 0.0453689425024,
             -0.0253898008918, 0.0179005838253, 0.999517347078, 0.00786212447038, 0, 0, 0, 1],
}  # fmt: skip
EUROC_INTR = {'cam0': [458.654, 457.296, 367.215, 248.375], 'cam1': [457.587, 456.134, 379.999, 255.238]}
EUROC_DIST = {'cam0': [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05],
              'cam1': [-0.28368365, 0.07451284, -0.00010473, -3.55590700e-05]}  # fmt: skip


def make_euroc(root: Path, n=5, missing=2, t0=1403715273262142976) -> Path:
    """An EuRoC ASL mav0/ layout, 752x480 flat images (tiny PNGs); cam1 lists `missing` extra rows."""
    mav0 = root / 'mav0'
    stamps = [t0 + i * 50_000_000 for i in range(n)]
    for cam in ('cam0', 'cam1'):
        d = mav0 / cam / 'data'
        d.mkdir(parents=True)
        rows = ['#timestamp [ns],filename']
        for i, s in enumerate(stamps):
            cv2.imwrite(str(d / f'{s}.png'), np.full((480, 752), 40 + i, np.uint8))
            rows.append(f'{s},{s}.png')
        if cam == 'cam1':
            rows += [f'{t0 + (n + k) * 50_000_000},{t0 + (n + k) * 50_000_000}.png' for k in range(missing)]
        (mav0 / cam / 'data.csv').write_text('\n'.join(rows) + '\n')
        data = ', '.join(str(v) for v in EUROC_T_BS[cam])
        (mav0 / cam / 'sensor.yaml').write_text(
            '%YAML:1.0\nsensor_type: camera\nT_BS:\n  cols: 4\n  rows: 4\n'
            f'  data: [{data}]\nrate_hz: 20\nresolution: [752, 480]\ncamera_model: pinhole\n'
            f'intrinsics: {EUROC_INTR[cam]}\ndistortion_model: radial-tangential\n'
            f'distortion_coefficients: {EUROC_DIST[cam]}\n'
        )
    (mav0 / 'imu0').mkdir()
    imu = ['#timestamp [ns],w_x,w_y,w_z,a_x,a_y,a_z']
    imu += [
        f'{t0 + k * 5_000_000},0.001,{0.002 * k},0.003,9.81,0.1,{-0.01 * k}' for k in range(-10, 5 * n * 10)
    ]
    (mav0 / 'imu0' / 'data.csv').write_text('\n'.join(imu) + '\n')
    (mav0 / 'imu0' / 'sensor.yaml').write_text(
        '%YAML:1.0\nrate_hz: 200\ngyroscope_noise_density: 1.6968e-04\naccelerometer_noise_density: 2.0e-3\n'
    )
    (mav0 / 'state_groundtruth_estimate0').mkdir()
    gt = ['#time(ns),px,py,pz,qw,qx,qy,qz,vx,vy,vz,bwx,bwy,bwz,bax,bay,baz']
    gt += [f'{s},{0.88 + 0.01 * i},2.18,0.95,0.069433,-0.824237,-0.106942,-0.551702' + ',0' * 9
           for i, s in enumerate(stamps)]  # fmt: skip
    (mav0 / 'state_groundtruth_estimate0' / 'data.csv').write_text('\n'.join(gt) + '\n')
    return mav0


def convert(*argv) -> int:
    return main(['convert', *[str(a) for a in argv], '--no-progress'])


def messages(bag, topic):
    return [deserialize(m.data, m.msgtype) for m in read_messages(bag, [topic])]


def stamp_ns(header):
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def odom_T(msg):
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    return T_from_quat([p.x, p.y, p.z], [q.x, q.y, q.z, q.w])


def no_leftovers(folder: Path, name: str):
    return not (folder / name).exists() and not list(folder.glob(f'.{name}.partial-*'))


# ----------------------------------------------------------------------------------------------- KITTI


def check_kitti_bag(bag: Path, seq: Path, poses_file: Path, n: int, fx: float, baseline: float):
    topics = bag_topics(bag)
    for t in ('/stereo/left/image_rect', '/stereo/right/image_rect', '/stereo/left/camera_info',
              '/stereo/right/camera_info', '/ground_truth/odom'):  # fmt: skip
        assert topics[t][1] == n, t
    times = [float(v) for v in (seq / 'times.txt').read_text().split()]
    expected_ns = [round(t * 1e9) for t in times]
    left = messages(bag, '/stereo/left/camera_info')
    right = messages(bag, '/stereo/right/camera_info')
    assert [stamp_ns(m.header) for m in left] == expected_ns
    assert [stamp_ns(m.header) for m in right] == expected_ns
    calib = {ln.split(':')[0]: np.array(ln.split(':')[1].split(), float).reshape(3, 4)
             for ln in (seq / 'calib.txt').read_text().splitlines() if ln.strip()}  # fmt: skip
    assert np.allclose(np.reshape(left[0].p, (3, 4)), calib['P0'], rtol=0, atol=1e-9)
    assert np.allclose(np.reshape(right[0].p, (3, 4)), calib['P1'], rtol=0, atol=1e-9)
    assert right[0].p[3] == pytest.approx(-fx * baseline, rel=2e-4)  # KITTI P1[0,3] = -fx * 0.5372
    assert np.allclose(left[0].d, 0) and np.allclose(np.reshape(left[0].r, (3, 3)), np.eye(3))
    assert (
        left[0].header.frame_id == 'stereo_left_optical'
        and right[0].header.frame_id == 'stereo_right_optical'
    )
    img = messages(bag, '/stereo/left/image_rect')[1]
    src = cv2.imread(str(seq / 'image_0' / '000001.png'), cv2.IMREAD_UNCHANGED)
    assert img.encoding == 'mono8' and (img.height, img.width) == src.shape
    assert np.array_equal(np.frombuffer(bytes(img.data), np.uint8).reshape(src.shape), src)
    odom = messages(bag, '/ground_truth/odom')
    assert [stamp_ns(m.header) for m in odom] == expected_ns
    assert odom[0].header.frame_id == 'odom' and odom[0].child_frame_id == 'stereo_left_optical'
    src_poses = np.array([np.vstack([np.reshape([float(v) for v in ln.split()], (3, 4)), [0, 0, 0, 1]])
                          for ln in poses_file.read_text().splitlines() if ln.strip()])  # fmt: skip
    C = np.eye(4)
    C[:3, :3] = R_ODOM_OPTICAL
    for m, T_src in zip(odom, src_poses, strict=True):
        T = odom_T(m)
        assert np.allclose(T, C @ T_src, atol=1e-6)
        # back in KITTI's camera frame: forward motion (camera z) becomes odom x (REP-103)
        assert np.allclose((C.T @ T)[:3, 3], T_src[:3, 3], atol=1e-6)
    assert odom[-1].pose.pose.position.x == pytest.approx(src_poses[-1][2, 3], abs=1e-6)


def test_kitti_generated(tmp_path, capsys):
    seq = make_kitti(tmp_path / 'kitti', colour=True)
    out = tmp_path / 'kitti_bag'
    assert main(['convert', 'kitti', str(seq), str(out), '--colour']) == 0  # with the progress bar
    captured = capsys.readouterr()
    assert '6/6' in captured.err  # the progress bar (stderr) reached every frame
    summary = captured.out.strip().splitlines()[-1]  # ends with one summary line
    assert summary.startswith(f'convert kitti: 6 frames -> {out} ') and ' frames=6 ' in summary
    assert ' /stereo/left/image_rect=6 ' in summary and ' /ground_truth/odom=6 ' in summary
    check_kitti_bag(out, seq, tmp_path / 'kitti' / 'poses' / '07.txt', 6, FX, BASELINE)
    # colour pair from P2/P3, made relative to the left colour camera
    cl = messages(out, '/stereo_color/left/camera_info')[0]
    cr = messages(out, '/stereo_color/right/camera_info')[0]
    assert cl.p[3] == 0.0 and cr.p[3] == pytest.approx(-333.4597 - 46.8885, abs=1e-9)
    assert messages(out, '/stereo_color/left/image_rect')[0].encoding == 'bgr8'


def test_kitti_reader_options(tmp_path):
    seq = make_kitti(tmp_path / 'k', poses=False)
    s = load_kitti(seq)
    assert s.T_world_cam is None and any('no poses file' in n for n in s.notes)
    assert s.camera.baseline_m == pytest.approx(BASELINE, rel=1e-12) and s.camera.calibration_problems() == []
    alt = tmp_path / 'alt.txt'
    alt.write_text('\n'.join(_row(np.eye(4)[:3]) for _ in range(6)) + '\n')
    assert np.allclose(load_kitti(seq, alt).T_world_cam[:, :3, :3], R_ODOM_OPTICAL)


@pytest.mark.skipif(not KITTI_REAL.is_dir(), reason=f'real KITTI excerpt not present at {KITTI_REAL}')
def test_kitti_real(tmp_path):
    out = tmp_path / 'real_kitti'
    assert convert('kitti', KITTI_REAL, out) == 0
    check_kitti_bag(
        out, KITTI_REAL, DATA / 'kitti_odometry' / 'poses' / 'excerpt_a.txt', 51, 707.0912, 0.5372
    )


# ----------------------------------------------------------------------------------------------- EuRoC


def check_euroc_bag(bag: Path, mav0: Path, n: int):
    topics = bag_topics(bag)
    assert topics['/stereo/left/image_raw'][1] == n and topics['/stereo/right/image_raw'][1] == n
    assert '/stereo/left/image_rect' not in topics
    stamps = [int(r.split(',')[0]) for r in (mav0 / 'cam0' / 'data.csv').read_text().splitlines()[1:]][:n]
    left = messages(bag, '/stereo/left/camera_info')
    right = messages(bag, '/stereo/right/camera_info')
    assert [stamp_ns(m.header) for m in left] == stamps
    # K and D are the sensor's; R, P from stereo rectification
    fu, fv, cu, cv = EUROC_INTR['cam0']
    assert np.allclose(np.reshape(left[0].k, (3, 3)), [[fu, 0, cu], [0, fv, cv], [0, 0, 1]])
    assert np.allclose(left[0].d[:4], EUROC_DIST['cam0']) and left[0].distortion_model == 'plumb_bob'
    assert np.allclose(right[0].d[:4], EUROC_DIST['cam1'])
    R1 = np.reshape(left[0].r, (3, 3))
    assert np.allclose(R1 @ R1.T, np.eye(3), atol=1e-9) and not np.allclose(R1, np.eye(3))
    P1, P2 = np.reshape(left[0].p, (3, 4)), np.reshape(right[0].p, (3, 4))
    baseline = -P2[0, 3] / P2[0, 0]
    assert baseline == pytest.approx(0.110, abs=0.002)  # EuRoC rectified baseline ~0.110 m
    T0, T1 = (np.reshape(EUROC_T_BS[c], (4, 4)) for c in ('cam0', 'cam1'))
    assert baseline == pytest.approx(np.linalg.norm((np.linalg.inv(T1) @ T0)[:3, 3]), rel=1e-9)
    assert P1[0, 3] == 0 and P1[0, 0] == P2[0, 0] and P1[1, 2] == P2[1, 2]
    # ground truth: body pose * T_BS(cam0) * R1^T, at the GT stamps inside the image span
    odom = messages(bag, '/ground_truth/odom')
    assert odom[0].header.frame_id == 'world' and odom[0].child_frame_id == 'stereo_left_optical'
    gt_rows = [
        r.split(',') for r in (mav0 / 'state_groundtruth_estimate0' / 'data.csv').read_text().splitlines()[1:]
    ]
    row = gt_rows[0]
    T_wb = T_from_quat([float(v) for v in row[1:4]], [float(row[i]) for i in (5, 6, 7, 4)])
    C = np.eye(4)
    C[:3, :3] = R1.T
    assert stamp_ns(odom[0].header) == int(row[0])
    assert np.allclose(odom_T(odom[0]), T_wb @ T0 @ C, atol=1e-6)
    assert all(stamps[0] <= stamp_ns(m.header) <= stamps[-1] for m in odom)
    imu = messages(bag, '/imu')
    assert imu and all(stamps[0] <= stamp_ns(m.header) <= stamps[-1] for m in imu)
    assert imu[0].header.frame_id == 'imu0' and imu[0].orientation_covariance[0] == -1.0
    assert imu[0].angular_velocity_covariance[0] == pytest.approx(1.6968e-4**2 * 200)


def test_euroc_generated(tmp_path, capsys):
    mav0 = make_euroc(tmp_path / 'V1')
    out = tmp_path / 'euroc_bag'
    assert convert('euroc', mav0, out) == 0
    err = capsys.readouterr().err
    assert '2 listed image(s) missing on disk, skipped' in err
    check_euroc_bag(out, mav0, 5)
    imu = messages(out, '/imu')
    assert len(imu) == 4 * 10 + 1  # 200 Hz over 4 frame periods of 50 ms, both ends included
    assert imu[3].angular_velocity.y == pytest.approx(0.006)
    assert imu[3].linear_acceleration.z == pytest.approx(-0.03)
    out_all = tmp_path / 'euroc_all'
    # the parent of mav0/ is accepted too
    assert convert('euroc', tmp_path / 'V1', out_all, '--all-samples', '--rectify') == 0
    assert bag_topics(out_all)['/imu'][1] == 10 + 5 * 5 * 10
    # --rectify: image_rect = cv2.remap of image_raw with the maps of the camera_info
    model = load_euroc(mav0).camera
    raw = messages(out_all, '/stereo/right/image_raw')[2]
    rect = messages(out_all, '/stereo/right/image_rect')[2]
    raw_arr = np.frombuffer(bytes(raw.data), np.uint8).reshape(480, 752)
    mx, my = model.right.rectification_maps()
    expected = cv2.remap(raw_arr, mx, my, cv2.INTER_LINEAR)
    assert np.array_equal(np.frombuffer(bytes(rect.data), np.uint8).reshape(480, 752), expected)
    assert stamp_ns(rect.header) == stamp_ns(raw.header) and rect.header.frame_id == 'stereo_right_optical'


@pytest.mark.skipif(not EUROC_REAL.is_dir(), reason=f'real EuRoC excerpt not present at {EUROC_REAL}')
def test_euroc_real(tmp_path, capsys):
    seq = load_euroc(EUROC_REAL)
    assert len(seq) == 95 and any('4 listed image(s) missing' in n for n in seq.notes)
    assert seq.camera.baseline_m == pytest.approx(0.110, abs=0.002)
    out = tmp_path / 'real_euroc'
    assert convert('euroc', EUROC_REAL, out) == 0
    assert '4 listed image(s) missing on disk' in capsys.readouterr().err
    check_euroc_bag(out, EUROC_REAL, 95)
    # rectifying with the camera_infos makes rows match: a feature's v agrees in both images
    model = seq.camera
    l_raw = cv2.imread(str(seq.left_paths[0]), cv2.IMREAD_GRAYSCALE)
    r_raw = cv2.imread(str(seq.right_paths[0]), cv2.IMREAD_GRAYSCALE)
    m1x, m1y, m2x, m2y = model.rectification_maps()
    lr = cv2.remap(l_raw, m1x, m1y, cv2.INTER_LINEAR)
    rr = cv2.remap(r_raw, m2x, m2y, cv2.INTER_LINEAR)
    orb = cv2.ORB_create(1000)
    kl, dl = orb.detectAndCompute(lr, None)
    kr, dr = orb.detectAndCompute(rr, None)
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(dl, dr)
    dv = np.array([kl[m.queryIdx].pt[1] - kr[m.trainIdx].pt[1] for m in matches])
    du = np.array([kl[m.queryIdx].pt[0] - kr[m.trainIdx].pt[0] for m in matches])
    good = (np.abs(dv) < 3) & (du > 0)
    assert good.sum() > 50
    assert np.median(np.abs(dv[good])) < 0.75  # rows aligned to sub-pixel after rectification


# ------------------------------------------------------------------------------------------ Middlebury


def make_middlebury(root: Path, name='toy') -> Path:
    d = root / name
    d.mkdir(parents=True)
    rng = np.random.default_rng(2)
    h, w = 30, 40
    left = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    cv2.imwrite(str(d / 'imL.png'), left)
    cv2.imwrite(str(d / 'imR.png'), np.roll(left, -4, axis=1))
    gt = np.full((h, w), 4 * 8, np.uint8)
    gt[:, :3] = 0
    cv2.imwrite(str(d / 'groundtruth.png'), gt)
    for m in ('nonocc', 'all', 'disc'):
        mask = np.full((h, w), 255, np.uint8)
        mask[:, :6] = 0
        cv2.imwrite(str(d / f'{m}.png'), mask)
    (d / 'info.txt').write_text('8\n5\n')
    return d


def test_middlebury_generated(tmp_path):
    scene = make_middlebury(tmp_path / 'mb')
    out = tmp_path / 'mb_bag'
    assert convert('middlebury', scene, out, '--fx', 500, '--baseline-m', 0.2) == 0
    from mvg_ros.ros.convert import msg_to_disparity

    gt_msg = messages(out, '/ground_truth/disparity')[0]
    d, meta = msg_to_disparity(gt_msg)
    assert np.all(np.isnan(d[:, :3])) and np.allclose(d[:, 3:], 4.0)
    assert meta.f == 500 and meta.T == pytest.approx(0.2)
    info = messages(out, '/stereo/right/camera_info')[0]
    assert info.p[3] == pytest.approx(-500 * 0.2)
    mask = messages(out, '/ground_truth/mask/nonocc')[0]
    arr = np.frombuffer(bytes(mask.data), np.uint8).reshape(30, 40)
    assert arr[:, :6].max() == 0 and arr[:, 6:].min() == 255
    assert stamp_ns(gt_msg.header) == 1_000_000_000 == stamp_ns(info.header)


@pytest.mark.skipif(
    not MIDDLEBURY_REAL.is_dir(), reason=f'real Middlebury scenes not present at {MIDDLEBURY_REAL}'
)
def test_middlebury_real(tmp_path):
    out = tmp_path / 'mb_real'
    assert convert('middlebury', MIDDLEBURY_REAL, out) == 0
    from mvg_ros.ros.convert import msg_to_disparity

    gts = messages(out, '/ground_truth/disparity')
    sizes = [(m.image.width, m.image.height) for m in gts]
    assert sizes == [(384, 288), (434, 383), (450, 375), (450, 375)]  # tsukuba, venus, teddy, cones
    d, _ = msg_to_disparity(gts[0])
    assert np.nanmax(d) == pytest.approx(14.0, abs=0.5)  # tsukuba max disparity (info.txt: 15 = max + 1)


# ------------------------------------------------------------------------------------------- bad input


def bad(capsys, *argv):
    code = convert(*argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1
    assert len(err) == 1, err
    return err[0]


def test_kitti_bad_inputs(tmp_path, capsys):
    out = tmp_path / 'out'
    msg = bad(capsys, 'kitti', tmp_path, out)
    assert 'not a KITTI odometry sequence folder: image_0/ missing' in msg
    seq = make_kitti(tmp_path / 'k')
    calib = (seq / 'calib.txt').read_text()
    (seq / 'calib.txt').write_text('\n'.join(ln for ln in calib.splitlines() if not ln.startswith('P1')))
    assert 'calib.txt: no P1 line' in bad(capsys, 'kitti', seq, out)
    (seq / 'calib.txt').write_text('\n'.join(ln for ln in calib.splitlines() if not ln.startswith('P0')))
    assert 'calib.txt: no P0 line' in bad(capsys, 'kitti', seq, out)
    (seq / 'calib.txt').write_text(calib)
    poses = tmp_path / 'k' / 'poses' / '07.txt'
    lines = poses.read_text().splitlines()
    poses.write_text('\n'.join(lines[:-1]) + '\n')
    assert '07.txt: 5 poses for 6 images' in bad(capsys, 'kitti', seq, out)
    poses.write_text('\n'.join(lines) + '\n')
    (seq / 'image_0' / '000003.png').write_bytes(b'\x89PNG\r\n\x1a\n garbage')
    assert '000003.png: corrupted or unreadable image' in bad(capsys, 'kitti', seq, out)
    assert no_leftovers(tmp_path, 'out')  # frames 0-2 were written, then removed with the partial bag
    (seq / 'times.txt').write_text('0\n0.1\n')
    assert 'times.txt: 2 times for 6 images' in bad(capsys, 'kitti', seq, out)
    with pytest.raises(DatasetError, match=r'P0 has 11 numbers, expected 12'):
        (seq / 'calib.txt').write_text('P0: ' + ' '.join(['1'] * 11) + '\n')
        load_kitti(seq)
    assert no_leftovers(tmp_path, 'out')


def test_euroc_bad_inputs(tmp_path, capsys):
    out = tmp_path / 'out'
    assert 'not an EuRoC ASL mav0/ folder: cam0/data.csv missing' in bad(capsys, 'euroc', tmp_path, out)
    mav0 = make_euroc(tmp_path / 'V1')
    yaml_path = mav0 / 'cam1' / 'sensor.yaml'
    text = yaml_path.read_text()
    yaml_path.write_text(text.replace('T_BS:', 'T_XX:'))
    assert "cam1/sensor.yaml: field 'T_BS' missing" in bad(capsys, 'euroc', mav0, out)
    yaml_path.write_text(text)
    first = sorted((mav0 / 'cam1' / 'data').iterdir())[2]
    first.write_bytes(b'not a png')
    assert f'{first.name}: corrupted or unreadable image' in bad(capsys, 'euroc', mav0, out)
    assert no_leftovers(tmp_path, 'out')


def test_middlebury_and_output_bad_inputs(tmp_path, capsys):
    out = tmp_path / 'out'
    scene = make_middlebury(tmp_path / 'mb')
    (scene / 'groundtruth.png').unlink()
    assert 'groundtruth.png: image file missing' in bad(capsys, 'middlebury', scene, out)
    assert no_leftovers(tmp_path, 'out')
    seq = make_kitti(tmp_path / 'k')
    assert convert('kitti', seq, out) == 0
    capsys.readouterr()
    assert 'exists already' in bad(capsys, 'kitti', seq, out)  # never overwritten silently
    assert convert('kitti', seq, out, '--overwrite') == 0
