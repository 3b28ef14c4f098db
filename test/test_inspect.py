"""mvg-ros inspect: report files, PNG sizes, PLY content, trajectory error, Rerun file, bad input, live."""

from __future__ import annotations

import contextlib
import re
import struct
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from mvg_ros.bag.io import BagWriter, deserialize, read_messages
from mvg_ros.cli import main
from mvg_ros.core.synth import make_sequence
from mvg_ros.errors import BagError
from mvg_ros.report.inspect import build_report, record_live
from mvg_ros.report.ply import read_ply, write_ply
from mvg_ros.ros.convert import (
    array_to_image,
    disparity_to_msg,
    make_header,
    model_to_camera_infos,
    odometry_to_pose,
    points_to_cloud,
    pose_to_odometry,
)

FRAMES = 8
N_CLOUD = 50  # points per cloud message, 5 of them NaN
# estimate = A @ ground truth: a rigid offset (yaw 10 deg, translation 0.5, -0.2, 0.1 m) that the
# SE(3) alignment removes exactly
YAW = np.deg2rad(10.0)
A = np.array(
    [
        [np.cos(YAW), -np.sin(YAW), 0.0, 0.5],
        [np.sin(YAW), np.cos(YAW), 0.0, -0.2],
        [0.0, 0.0, 1.0, 0.1],
        [0.0, 0.0, 0.0, 1.0],
    ]
)


def cloud_points(index: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(index)
    xyz = rng.uniform(-2.0, 2.0, (N_CLOUD, 3)).astype(np.float32)
    xyz[:, 2] += 5.0
    xyz[::10] = np.nan
    rgb = rng.integers(0, 256, (N_CLOUD, 3), dtype=np.uint8)
    return xyz, rgb


#: the odometry node's `state` at each of the FRAMES frames (0.1 s apart)
STATES = ['OK', 'OK', 'OK', 'FEW_FEATURES', 'LOST', 'RECOVERING', 'RECOVERING', 'OK']
ODOM_STATUS = '/stereo/stereo_odometry_node'


def features_frame(index: int, h: int, w: int) -> np.ndarray:
    """bgr8 stand-in for the node's features/image: red, blue = 20 x frame index."""
    bgr = np.zeros((h, w, 3), np.uint8)
    bgr[..., 0], bgr[..., 2] = 20 * index, 255
    return bgr


def write_bag(path: Path, cloud: bool = True, diagnostics: bool = True) -> dict:
    """Small synthetic stereo bag: images, camera_info, GT disparity/depth/odom, estimate, cloud, diag.

    With diagnostics: also the odometry node's status (its `state` = STATES) and features/image.
    """
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    seq = make_sequence(
        scene='street', trajectory='turn', frames=FRAMES, width=96, height=72, noise_sigma=0.0
    )
    model = seq.model
    truth = {'stamps': [], 'disparity': [], 'xyz': []}
    with BagWriter(path, keep_partial=False) as bag:
        for frame in seq:
            s = frame.stamp_ns
            truth['stamps'].append(s)
            truth['disparity'].append(frame.disparity_px)
            bag.write(
                '/stereo/left/image_rect', array_to_image(frame.left, 'mono8', s, 'stereo_left_optical'), s
            )
            bag.write(
                '/stereo/right/image_rect', array_to_image(frame.right, 'mono8', s, 'stereo_right_optical'), s
            )
            left_info, right_info = model_to_camera_infos(model, s)
            bag.write('/stereo/left/camera_info', left_info, s)
            bag.write('/stereo/right/camera_info', right_info, s)
            bag.write(
                '/ground_truth/disparity',
                disparity_to_msg(
                    frame.disparity_px, s, 'stereo_left_optical', model.fx, model.baseline_m, 0.0, 63.0
                ),
                s,
            )
            bag.write(
                '/ground_truth/depth', array_to_image(frame.depth_m, '32FC1', s, 'stereo_left_optical'), s
            )
            bag.write('/ground_truth/odom', pose_to_odometry(frame.T_world_cam, s), s)
            bag.write('/stereo/odom', pose_to_odometry(A @ frame.T_world_cam, s), s)
            truth['xyz'].append(frame.T_world_cam[:3, 3])
            if cloud:
                xyz, rgb = cloud_points(frame.index)
                bag.write('/stereo/points2', points_to_cloud(xyz, s, 'stereo_left_optical', rgb=rgb), s)
            if diagnostics:
                msg = DiagnosticArray(header=make_header(s, ''))
                msg.status = [
                    DiagnosticStatus(
                        level=DiagnosticStatus.OK,
                        name='disparity: node',
                        values=[
                            KeyValue(key='latency_ms', value=str(2.0 + frame.index)),
                            KeyValue(key='mode', value='SGBM'),  # not numeric: not plotted
                        ],
                    ),
                    DiagnosticStatus(
                        name=ODOM_STATUS,
                        values=[
                            KeyValue(key='state', value=STATES[frame.index]),
                            KeyValue(key='tracked', value=str(100 - frame.index)),
                        ],
                    ),
                ]
                bag.write('/diagnostics', msg, s)
                bgr = features_frame(frame.index, *frame.left.shape)
                bag.write('/stereo/features/image', array_to_image(bgr, 'bgr8', s, 'stereo_left_optical'), s)
    truth['model'] = model
    return truth


def png_size(path: Path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    assert head[:8] == b'\x89PNG\r\n\x1a\n' and head[12:16] == b'IHDR', f'{path} is not a PNG'
    width, height = struct.unpack('>II', head[16:24])
    pixels = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)  # the whole file decodes (not truncated)
    assert pixels is not None and pixels.shape[:2] == (height, width), f'{path} does not decode'
    return width, height


def check_links(out: Path) -> tuple[list[str], list[str]]:
    """Every image and link of index.html exists; every image is a PNG of the stated size."""
    text = (out / 'index.html').read_text()
    images = re.findall(r'<img src="([^"]+)" width="(\d+)" height="(\d+)"', text)
    assert len(images) == text.count('<img ')
    for name, width, height in images:
        assert (out / name).is_file(), name
        assert png_size(out / name) == (int(width), int(height)), name
    links = re.findall(r'<a href="([^"#][^"]*)"', text)
    for anchor in re.findall(r'<a href="#([^"]+)"', text):
        assert f'id="{anchor}"' in text, anchor
    for name in links:
        assert (out / name).is_file(), name
    pngs = {p.name for p in out.glob('*.png')}
    assert pngs == {n for n, _, _ in images}, 'a PNG in the report folder is not linked'
    return [n for n, _, _ in images], links


@pytest.fixture(scope='module')
def full_bag(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    path = tmp_path_factory.mktemp('bags') / 'full'
    return path, write_bag(path)


def test_report_files_clouds_and_error(full_bag: tuple[Path, dict], tmp_path: Path, capsys) -> None:
    bag, truth = full_bag
    out = tmp_path / 'report'
    rrd = tmp_path / 'rec.rrd'
    assert main(['inspect', str(bag), '--out', str(out), '--rerun', str(rrd), '--no-progress']) == 0
    summary = capsys.readouterr().out.strip().splitlines()
    assert len(summary) == 1 and 'files=' in summary[0]
    images, links = check_links(out)
    assert {'frames.png', 'trajectory.png', 'error.png', 'diagnostics_0.png'} <= set(images)
    text = (out / 'index.html').read_text()
    assert 'Not in this bag' not in text and 'class="missing"' not in text
    # topic table: 8 messages at 10 Hz (100 ms gaps) on each stereo topic; left vs right offsets exact
    assert re.search(
        r'<td>/stereo/left/image_rect</td><td>sensor_msgs/msg/Image</td><td>8</td><td>header</td>'
        r'<td>0.70</td><td>10.00</td><td>100.00</td><td>100.00</td>',
        text,
    )
    assert re.search(
        r'<td>/stereo/left/image_rect</td><td>/stereo/right/image_rect</td><td>8</td><td>8</td>', text
    )
    # default frames: 4 evenly spaced of 8 -> indices 0, 2, 5, 7; one PLY per chosen cloud, in that order
    plys = sorted(n for n in links if n.endswith('.ply'))
    assert len(plys) == 4
    assert {n[: -len('.ply')] + '.png' for n in plys} <= set(images)  # each chosen cloud rendered too
    for name, index in zip(plys, (0, 2, 5, 7), strict=True):
        xyz, rgb = read_ply(out / name)
        want_xyz, want_rgb = cloud_points(index)
        keep = np.isfinite(want_xyz).all(axis=1)
        assert xyz.shape == (N_CLOUD - 5, 3)
        np.testing.assert_array_equal(xyz, want_xyz[keep])
        np.testing.assert_array_equal(rgb, want_rgb[keep])
    try:
        import rerun  # noqa: F401
    except ImportError:
        assert not rrd.exists()
    else:
        assert rrd.is_file() and rrd.stat().st_size > 1000
        assert rrd.read_bytes()[:4] == b'RRF2'  # a Rerun recording file, not an empty or partial one
    assert not list(tmp_path.glob('.*partial*')), 'temporary output left behind'


def test_report_content(full_bag: tuple[Path, dict]) -> None:
    bag, truth = full_bag
    report = build_report(bag, progress=False)
    # the estimate differs from ground truth by > 0.3 m before alignment and ~0 after
    gt_t, gt_xyz = report.trajectories['/ground_truth/odom']
    est_t, est_xyz = report.trajectories['/stereo/odom']
    assert list(gt_t) == truth['stamps'] and list(est_t) == truth['stamps']
    np.testing.assert_allclose(gt_xyz, np.asarray(truth['xyz']), atol=1e-9)
    assert np.linalg.norm(est_xyz - gt_xyz, axis=1).min() > 0.3
    t_err, err = report.errors['/stereo/odom']
    assert list(t_err) == truth['stamps']
    assert err.max() < 1e-6
    # strip rows: left image, GT disparity, GT depth, each with the frames 0, 2, 5, 7
    kinds = {row.label: row.kind for row in report.strip}
    assert kinds == {
        '/stereo/left/image_rect': 'gray',
        '/ground_truth/disparity': 'disparity',
        '/ground_truth/depth': 'depth',
    }
    disp = next(r for r in report.strip if r.kind == 'disparity')
    for frame, index in zip(disp.frames, (0, 2, 5, 7), strict=True):
        np.testing.assert_array_equal(frame, truth['disparity'][index])
    # diagnostics: numeric key plotted with its values, the text key skipped
    series = report.diagnostics['disparity: node']
    assert list(series.values) == ['latency_ms']
    assert series.values['latency_ms'][1] == [2.0 + i for i in range(FRAMES)]


def test_several_bags_merge_by_topic(full_bag: tuple[Path, dict], tmp_path: Path) -> None:
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Path as Path_

    bag, truth = full_bag
    extra = tmp_path / 'result'
    shift = np.eye(4)
    shift[:3, 3] = (1.0, 2.0, 3.0)
    path = Path_(header=make_header(0, 'odom'))
    with BagWriter(extra) as w:
        for s, xyz in zip(truth['stamps'], truth['xyz'], strict=True):
            T = shift.copy()
            T[:3, 3] += xyz
            w.write('/vo/odom', pose_to_odometry(T, s), s)
            w.write('/stereo/odom', pose_to_odometry(np.eye(4), s), s)  # also in the first bag
            odom = pose_to_odometry(T, s)
            path.poses.append(PoseStamped(header=odom.header, pose=odom.pose.pose))
            w.write('/vo/path', path, s)  # a growing path: its last message is the trajectory
    report = build_report([bag, extra], frames=[0], progress=False)
    assert report.notes == [f'/stereo/odom is also in {extra}: taken from {bag}']
    assert set(report.errors) == {'/stereo/odom', '/vo/odom', '/vo/path'}
    np.testing.assert_array_equal(report.trajectories['/vo/path'][1], report.trajectories['/vo/odom'][1])
    topics = ('/ground_truth/odom', '/stereo/odom', '/vo/odom', '/vo/path')
    assert report.trajectory_frames == dict.fromkeys(topics, 'odom')  # axis labels of trajectory.png
    assert max(e.max() for _, e in report.errors.values()) < 1e-6
    offset = report.trajectories['/vo/odom'][1] - np.asarray(truth['xyz'])
    np.testing.assert_allclose(offset, np.tile(shift[:3, 3], (FRAMES, 1)), atol=1e-9)


def test_cloud_from_disparity_and_missing_sections(tmp_path: Path) -> None:
    bag = tmp_path / 'nocloud'
    truth = write_bag(bag, cloud=False, diagnostics=False)
    out = tmp_path / 'report'
    assert (
        main(['inspect', str(bag), '--out', str(out), '--frames', '3', '--ascii-ply', '--no-progress']) == 0
    )
    _, links = check_links(out)
    text = (out / 'index.html').read_text()
    assert 'Not in this bag: no diagnostic_msgs/msg/DiagnosticArray topic.' in text
    assert 'Not in this bag: no diagnostic_msgs/msg/DiagnosticArray status with a state key' in text
    assert 'Not in this bag: no sensor_msgs/msg/Image topic ending in features/image.' in text
    assert 'from disparity' in text
    (ply,) = [n for n in links if n.endswith('.ply')]
    xyz, rgb = read_ply(out / ply)
    model = truth['model']
    d = truth['disparity'][3]
    valid = np.isfinite(d) & (d > 0)
    assert xyz.shape == (int(valid.sum()), 3) and rgb is not None
    np.testing.assert_allclose(xyz[:, 2], model.fx * model.baseline_m / d[valid], rtol=1e-5)


def test_ply_round_trip(tmp_path: Path) -> None:
    xyz, rgb = cloud_points(3)
    for binary in (True, False):
        path = tmp_path / f'c_{binary}.ply'
        assert write_ply(path, xyz, rgb, binary=binary) == N_CLOUD - 5
        back, back_rgb = read_ply(path)
        keep = np.isfinite(xyz).all(axis=1)
        np.testing.assert_allclose(back, xyz[keep], rtol=1e-6)
        np.testing.assert_array_equal(back_rgb, rgb[keep])
    path = tmp_path / 'plain.ply'
    assert write_ply(path, xyz) == N_CLOUD - 5
    assert read_ply(path)[1] is None


def run_error(argv: list[str], capsys) -> str:
    assert main(argv) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


def test_bad_input(tmp_path: Path, capsys) -> None:
    out = tmp_path / 'report'
    err = run_error(['inspect', str(tmp_path / 'nope'), '--out', str(out), '--no-progress'], capsys)
    assert re.search(r'nope: no such bag', err)
    from std_msgs.msg import String

    bag = tmp_path / 'strings'
    with BagWriter(bag) as w:
        w.write('/chatter', String(data='hi'), 1)
    err = run_error(['inspect', str(bag), '--out', str(out), '--no-progress'], capsys)
    assert 'nothing to inspect' in err and '/chatter (std_msgs/msg/String, 1)' in err
    assert not out.exists()
    assert [p.name for p in tmp_path.iterdir()] == ['strings']


def test_bad_frames_and_no_overwrite(full_bag: tuple[Path, dict], tmp_path: Path, capsys) -> None:
    bag, _ = full_bag
    out = tmp_path / 'report'
    err = run_error(['inspect', str(bag), '--out', str(out), '--frames', '8', '--no-progress'], capsys)
    assert '--frames 8: out of range, /ground_truth/disparity has 8 messages' in err
    assert not out.exists() and not list(tmp_path.iterdir())
    keep = tmp_path / 'precious'
    keep.mkdir()
    (keep / 'notes.txt').write_text('mine')
    err = run_error(['inspect', str(bag), '--out', str(keep), '--frames', '0', '--no-progress'], capsys)
    assert 'not an earlier report' in err
    assert [p.name for p in keep.iterdir()] == ['notes.txt']
    assert sorted(p.name for p in tmp_path.iterdir()) == ['precious']


@contextlib.contextmanager
def odom_publisher():
    """Publish /live/odom at 20 Hz from another rclpy context of this process; yield stamp_ns -> x [m]."""
    import rclpy

    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node('inspect_test_publisher', context=context)
    pub = node.create_publisher(type(pose_to_odometry(np.eye(4), 0)), '/live/odom', 10)
    sent: dict[int, float] = {}
    stop = threading.Event()

    def publish() -> None:
        i = 0
        while not stop.is_set():
            T = np.eye(4)
            T[0, 3] = 0.1 * i
            stamp_ns = 1_000_000_000 + i * 50_000_000
            sent[stamp_ns] = T[0, 3]
            pub.publish(pose_to_odometry(T, stamp_ns))
            i += 1
            time.sleep(0.05)

    thread = threading.Thread(target=publish, daemon=True)
    thread.start()
    try:
        yield sent
    finally:
        stop.set()
        thread.join()
        node.destroy_node()
        rclpy.try_shutdown(context=context)


def test_failure_leaves_earlier_report(full_bag: tuple[Path, dict], tmp_path: Path, monkeypatch, capsys):
    from mvg_ros.errors import MvgError
    from mvg_ros.report import plots

    bag, _ = full_bag
    out = tmp_path / 'report'
    argv = ['inspect', str(bag), '--out', str(out), '--frames', '0', '--no-progress']
    assert main(argv) == 0
    before = sorted(p.name for p in out.iterdir())
    capsys.readouterr()

    def broken(*args, **kwargs):
        raise MvgError('trajectory plot: broken on purpose')

    monkeypatch.setattr(plots, 'plot_trajectories', broken)
    assert 'broken on purpose' in run_error(argv, capsys)
    assert sorted(p.name for p in out.iterdir()) == before
    assert [p.name for p in tmp_path.iterdir()] == ['report']


def test_live_nothing_received(tmp_path: Path) -> None:
    with pytest.raises(BagError, match=r'live: no message received in 0.5 s \(subscribed topics: none\)'):
        record_live(tmp_path / 'live', 0.5, ['/nobody/publishes/this'], progress=False, discovery_s=0.5)


def test_live_records_and_reports(tmp_path: Path, capsys) -> None:
    bag = tmp_path / 'live'
    with odom_publisher() as sent:
        counts = record_live(bag, 3.0, topics=['/live/odom'], progress=False)
        out = tmp_path / 'report'
        argv = ['inspect', '--live', '--duration', '3', '--topics', '/live/odom', '--out', str(out)]
        argv.append('--no-progress')
        assert main(argv) == 0
    assert counts['/live/odom'] > 0
    got = [odometry_to_pose(deserialize(m.data, m.msgtype)) for m in read_messages(bag)]
    assert len(got) == counts['/live/odom']
    for stamp_ns, T in got:  # each recorded message is one that was sent, with its value
        assert T[0, 3] == pytest.approx(sent[stamp_ns], abs=1e-12)
    report = build_report(bag, progress=False)
    assert list(report.trajectories) == ['/live/odom']
    assert 'error' in report.missing and 'frames' in report.missing
    images, _ = check_links(out)
    assert images == ['trajectory.png']
    assert '/live/odom' in (out / 'index.html').read_text()
    err = run_error(['inspect', str(bag), '--live', '--out', str(out)], capsys)
    assert 'give either BAG(s) or --live' in err


def test_tracking_state_and_features_strip(full_bag: tuple[Path, dict], tmp_path: Path) -> None:
    bag, truth = full_bag
    report = build_report(bag, progress=False)
    stamps, states = report.states[ODOM_STATUS]
    assert stamps == truth['stamps'] and states == STATES and list(report.states) == [ODOM_STATUS]
    held = report.state_time(ODOM_STATUS)  # 0.1 s per sample; the last (OK) ends with the bag
    assert list(held) == ['OK', 'FEW_FEATURES', 'RECOVERING', 'LOST']
    assert {k: n for k, (n, _) in held.items()} == {'OK': 4, 'FEW_FEATURES': 1, 'RECOVERING': 2, 'LOST': 1}
    for state, want_s in {'OK': 0.3, 'FEW_FEATURES': 0.1, 'RECOVERING': 0.2, 'LOST': 0.1}.items():
        assert held[state][1] == pytest.approx(want_s, abs=1e-9)
    assert list(report.diagnostics[ODOM_STATUS].values) == ['tracked']  # the state is not a number
    # features strip: 6 evenly spaced of 8 frames, bgr8 turned into RGB
    assert [f.index for f in report.features] == [0, 1, 3, 4, 6, 7]
    for f in report.features:
        assert f.topic == '/stereo/features/image' and f.stamp_ns == truth['stamps'][f.index]
        assert f.rgb.shape == (72, 96, 3) and (f.rgb[..., 0] == 255).all()
        assert (f.rgb[..., 2] == 20 * f.index).all()
    # nor is the features image taken as the camera row of the disparity strip
    assert [r.label for r in report.strip if r.kind == 'gray'] == ['/stereo/left/image_rect']
    out = tmp_path / 'report'
    assert main(['inspect', str(bag), '--out', str(out), '--no-progress']) == 0
    images, _ = check_links(out)
    assert {'state.png', 'features.png'} <= set(images)
    text = (out / 'index.html').read_text()
    row = f'<td>{ODOM_STATUS}</td><td>OK</td><td>4</td><td>0.30</td><td>42.9</td>'  # 0.3 of 0.7 s
    assert row in text and f'<td>{ODOM_STATUS}</td><td>LOST</td><td>1</td><td>0.10</td><td>14.3</td>' in text
    assert '/stereo/features/image: 6 of 8 frames, evenly spaced' in text
    assert png_size(out / 'features.png')[0] == 3 * 96  # 3 columns at one PNG pixel per image pixel


def test_base_link_odometry_drawn_in_the_ground_truth_frame(full_bag: tuple[Path, dict], tmp_path: Path):
    """/stereo/odom of base_link, starting at the origin, vs the optical-frame ground truth."""
    from mvg_ros.core.camera import R_BODY_OPTICAL

    bag, truth = full_bag
    result = tmp_path / 'result'
    T_cam_base = np.eye(4)
    T_cam_base[:3, :3] = R_BODY_OPTICAL.T
    gt = [deserialize(m.data, m.msgtype) for m in read_messages(bag, ['/ground_truth/odom'])]
    T_world_base = [odometry_to_pose(m)[1] @ T_cam_base for m in gt]
    with BagWriter(result) as w:
        for s, T in zip(truth['stamps'], T_world_base, strict=True):
            T_odom_base = np.linalg.inv(T_world_base[0]) @ T  # the node's odom starts at base_link
            w.write('/stereo/odom', pose_to_odometry(T_odom_base, s, 'odom', 'base_link'), s)
    report = build_report([result, bag], progress=False)
    assert report.notes == [f'/stereo/odom is also in {bag}: taken from {result}']
    raw = report.trajectories['/stereo/odom'][1]
    gt_xyz = np.asarray(truth['xyz'])
    assert np.abs(raw[0]).max() < 1e-12 and np.linalg.norm(raw - gt_xyz, axis=1).min() > 1.0  # camera height
    np.testing.assert_allclose(report.drawn('/stereo/odom'), gt_xyz, atol=1e-6)
    np.testing.assert_array_equal(report.drawn('/ground_truth/odom'), gt_xyz)
    assert report.errors['/stereo/odom'][1].max() < 1e-6
    from mvg_ros.report.inspect import _trajectory_label

    assert _trajectory_label(report, '/stereo/odom') == '/stereo/odom (base_link, SE(3)-aligned)'
    assert _trajectory_label(report, '/ground_truth/odom') == '/ground_truth/odom (stereo_left_optical)'
    out = tmp_path / 'report'
    assert main(['inspect', str(result), str(bag), '--out', str(out), '--no-progress']) == 0
    text = (out / 'index.html').read_text()
    assert 'Estimates (/stereo/odom) are drawn in the frame of /ground_truth/odom (odom)' in text


def test_rerun_export_logs_state_and_features(full_bag: tuple[Path, dict], tmp_path: Path, monkeypatch):
    """The .rrd content through a stand-in of the rerun API: what is logged where, at which time."""
    import types

    from mvg_ros.report import rerun_export

    logged: list[tuple[str, float, object]] = []

    class Stream:
        def __init__(self, *args):
            self.t = 0.0

        def save(self, path):
            pass

        def set_time(self, name, duration):
            self.t = duration

        def log(self, path, value, static=False):
            logged.append((path, self.t, value))

        def flush(self):
            pass

        def disconnect(self):
            pass

    fake = types.SimpleNamespace(RecordingStream=Stream)
    for name in ('TextDocument', 'Image', 'DepthImage', 'LineStrips3D', 'Scalars', 'Points3D'):
        setattr(fake, name, lambda *args, _n=name, **kw: (_n, args))
    monkeypatch.setattr(rerun_export, 'check_available', lambda: fake)
    bag, truth = full_bag
    report = build_report(bag, progress=False)
    rerun_export.write_rrd(report, tmp_path / 'x.rrd')
    state = [(t, v[1][0]) for p, t, v in logged if p == 'state/stereo_stereo_odometry_node']
    t_s = [(s - report.t0_ns) * 1e-9 for s in truth['stamps']]
    assert [round(t, 6) for t, _ in state] == [round(t, 6) for t in t_s]
    assert [v for _, v in state] == [0.0, 0.0, 0.0, 1.0, 3.0, 2.0, 2.0, 0.0]  # OK FEW LOST RECOVERING
    feats = [v[1][0] for p, _, v in logged if p == 'features/stereo_features_image']
    assert [int(img[0, 0, 2]) // 20 for img in feats] == [0, 1, 3, 4, 6, 7]
    summary = next(v[1][0] for p, _, v in logged if p == 'report/summary')
    assert f'| {ODOM_STATUS} | RECOVERING | 2 | 0.20 |' in summary


# ------------------------------------------------------------------ a drive through the odometry node
ODOM_DRIVE_FRAMES = 30  # the corridor, straight, 0.1 m per frame: 2.9 m between first and last pose


@pytest.fixture(scope='module')
def odometry_drive(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(result bag of the odometry node, its synthetic input bag with the ground truth)."""
    from mvg_ros.bag.runner import run_bag
    from mvg_ros.bag.synth_bag import write_bag as write_synth_bag
    from mvg_ros.core.synth import SynthConfig

    root = tmp_path_factory.mktemp('drive')
    config = SynthConfig(
        scene='corridor', trajectory='straight', frames=ODOM_DRIVE_FRAMES, width=320, height=240, seed=1
    )
    write_synth_bag(root / 'in', config, progress=False)
    summary = run_bag(root / 'in', root / 'out', ['odometry'], progress=False)
    assert not summary.lost, summary.format()
    return root / 'out', root / 'in'


def spy_diagnostics(monkeypatch) -> dict[str, list[str]]:
    """status name -> the keys plots.plot_diagnostics draws (every one it is given, in order)."""
    from mvg_ros.report import plots

    drawn: dict[str, list[str]] = {}
    real = plots.plot_diagnostics

    def spy(status_name, series, *args, **kwargs):
        max_keys = kwargs.get('max_keys', 12)
        drawn[status_name] = list(series)[:max_keys] if max_keys else list(series)
        return real(status_name, series, *args, **kwargs)

    monkeypatch.setattr(plots, 'plot_diagnostics', spy)
    return drawn


#: what the odometry node's diagnostics panels must show by default (these vary over a drive)
ODOM_KEYS = {
    'total_ms', 'track_ms', 'stereo_ms', 'motion_ms', 'essential_ms', 'keyframe_ms', 'backend_update_ms',
    'inliers_pnp', 'inliers_essential', 'tracked', 'features', 'rig_rotation_deg', 'rig_vertical_offset_px',
    'rig_yaw_from_offset_deg', 'disparity_offset_px',
}  # fmt: skip


def test_odometry_diagnostics_plot_the_keys_that_matter(odometry_drive, tmp_path, monkeypatch) -> None:
    import csv

    result, inputs = odometry_drive
    drawn = spy_diagnostics(monkeypatch)
    out = tmp_path / 'report'
    assert main(['inspect', str(result), str(inputs), '--out', str(out), '--no-progress']) == 0
    keys = drawn[ODOM_STATUS]
    assert keys[0] == 'total_ms' and ODOM_KEYS <= set(keys), keys
    series = build_report([result, inputs], progress=False).diagnostics[ODOM_STATUS].values
    assert len(series) > 50  # the node's counters and per-topic flow numbers
    for key in keys:  # nothing constant or all zero is drawn by default
        values = np.asarray(series[key][1])
        assert np.nanmax(values) > np.nanmin(values), key
    zero = ('backend_failures', 'losses', 'dropped /stereo/left/image_rect', 'rig_negative_disparity_share')
    for key in zero:
        assert key in series and key not in keys, key  # all zero over the drive
    # every key's series is in the CSV, and in the HTML table with what was done with it
    images, links = check_links(out)
    (csv_name,) = [n for n in links if n.endswith('.csv')]
    rows = list(csv.reader((out / csv_name).open()))
    assert rows[0][:3] == ['stamp_ns', 't_s', 'level'] and set(rows[0][3:]) == set(series)
    total = rows[0].index('total_ms')
    got = [float(r[total]) for r in rows[1:] if r[total]]
    assert got == pytest.approx(series['total_ms'][1])
    text = (out / 'index.html').read_text()
    assert '<td>total_ms</td>' in text and '<td>backend_failures</td>' in text
    assert re.search(r'<td>backend_failures</td>(<td>[^<]*</td>)*<td>not plotted: all zero</td>', text)
    # --diagnostics all: every key; a list: those keys, in that order
    for option, want in (('all', sorted(series)), ('tracked,total_ms', ['tracked', 'total_ms'])):
        drawn.clear()
        out = tmp_path / f'report_{option}'
        argv = ['inspect', str(result), str(inputs), '--out', str(out), '--diagnostics', option]
        assert main([*argv, '--no-progress']) == 0
        assert drawn[ODOM_STATUS] == want, option


def test_diagnostics_option_with_no_known_key_is_one_line(odometry_drive, tmp_path, capsys) -> None:
    result, inputs = odometry_drive
    argv = ['inspect', str(result), '--out', str(tmp_path / 'r'), '--diagnostics', 'nope_ms', '--no-progress']
    err = run_error(argv, capsys)
    assert '--diagnostics nope_ms: no such key' in err and 'total_ms' in err
    assert not (tmp_path / 'r').exists()


def colour_pixels(path: Path, colour: str) -> int:
    """Pixels of a PNG within 12 grey levels of a matplotlib colour."""
    from matplotlib.colors import to_rgb

    rgb = cv2.imread(str(path))[..., ::-1].astype(int)
    want = np.rint(np.asarray(to_rgb(colour)) * 255).astype(int)
    return int((np.abs(rgb - want).max(axis=2) <= 12).sum())


def test_odometry_report_error_over_distance_in_the_colours_of_the_trajectory(odometry_drive, tmp_path):
    from mvg_ros.report.plots import series_colours

    result, inputs = odometry_drive
    report = build_report([result, inputs], progress=False)
    stamps, distance_m, dxyz = report.error_xyz['/stereo/odom']
    np.testing.assert_array_equal(stamps, report.errors['/stereo/odom'][0])
    np.testing.assert_allclose(np.linalg.norm(dxyz, axis=1), report.errors['/stereo/odom'][1], atol=1e-12)
    assert distance_m[0] == 0.0 and np.all(np.diff(distance_m) > 0)
    assert distance_m[-1] == pytest.approx(0.1 * (ODOM_DRIVE_FRAMES - 1), abs=1e-6)  # along the ground truth
    out = tmp_path / 'report'
    assert main(['inspect', str(result), str(inputs), '--out', str(out), '--no-progress']) == 0
    images, _ = check_links(out)
    assert {'trajectory.png', 'error.png', 'error_distance.png'} <= set(images)
    colours = series_colours(list(report.trajectories), report.gt_label)
    assert colours['/ground_truth/odom'] == 'black' and len(set(colours.values())) == len(colours)
    for topic in report.errors:  # each estimate in its own colour, the same in every figure
        for name in ('trajectory.png', 'error.png', 'error_distance.png'):
            assert colour_pixels(out / name, colours[topic]) > 150, (topic, name)


def test_coinciding_estimates_stay_visible_over_the_ground_truth(tmp_path) -> None:
    """/stereo/path is /stereo/odom's positions: drawn after it, it must not hide it."""
    from mvg_ros.report import plots

    t = np.linspace(0.0, 60.0, 601)
    gt = np.stack([t, np.zeros_like(t), np.zeros_like(t)], axis=1)  # a 60 m straight drive
    est = gt + np.stack([np.zeros_like(t), 0.002 * t, 0.001 * t], axis=1)  # 12 cm off after 60 m
    labels = ['/ground_truth/odom', '/stereo/odom', '/stereo/path']
    colours = plots.series_colours(labels, labels[0])
    traj = {'/ground_truth/odom': (t, gt), '/stereo/odom': (t, est), '/stereo/path': (t, est.copy())}
    plots.plot_trajectories(traj, tmp_path / 'trajectory.png', colours=colours)
    for label in labels:
        assert colour_pixels(tmp_path / 'trajectory.png', colours[label]) > 300, label
    errors = {k: (t, xyz - gt) for k, (_, xyz) in traj.items() if k != labels[0]}  # distance = x
    plots.plot_error_components(errors, tmp_path / 'error_distance.png', colours=colours)
    for label in labels[1:]:
        assert colour_pixels(tmp_path / 'error_distance.png', colours[label]) > 300, label


def hud_pixels(bgr: np.ndarray, gray: np.ndarray, rows: int) -> tuple[np.ndarray, np.ndarray]:
    """(text, outline) masks of the HUD line drawn over the grey image in its top ``rows`` rows.

    HUD pixels are the grey ones (b = g = r) that differ from the camera image (the tracks are
    coloured); text is bright (>= 150), outline dark (<= 60) and at least 30 levels darker than the
    image was (a dark image pixel that the outline's faint edge touched is neither).
    """
    top, ref = bgr[:rows].astype(int), gray[:rows].astype(int)
    grey = (top[..., 0] == top[..., 1]) & (top[..., 1] == top[..., 2])
    changed = grey & (top[..., 0] != ref)
    return changed & (top[..., 0] >= 150), changed & (top[..., 0] <= 60) & (ref - top[..., 0] >= 30)


def assert_text_within_outline(text: np.ndarray, outline: np.ndarray, outline_px: int, what: str) -> None:
    """The outline hugs the text: every outline pixel lies within outline_px + 3 px of a text pixel.

    Two cv2.putText passes (thickness 3, then 1) leave outline glyphs 6-18 px from any bright text
    pixel (OpenCV 5 widens the thick glyphs); an outline grown from the text's own coverage stays
    within outline_px + 2.6 px of a bright one (the faint anti-aliased edge it also grows from is
    not counted as text).
    """
    assert text.sum() > 100 and outline.sum() > 100, what
    far = cv2.distanceTransform((~text).astype(np.uint8), cv2.DIST_L2, 5)[outline].max()
    assert far <= outline_px + 3, f'{what}: outline {far:.1f} px from the text'
    tx, ox = np.nonzero(text.any(axis=0))[0], np.nonzero(outline.any(axis=0))[0]
    assert abs(int(tx[0]) - int(ox[0])) <= outline_px + 2 and abs(int(ox[-1]) - int(tx[-1])) <= outline_px + 2


def test_hud_outline_surrounds_its_text() -> None:
    from mvg_ros.core.hud import put_text_outlined

    rng = np.random.default_rng(3)
    text = 'OK  features 393  tracked 0  inliers 0  E 0  KEYFRAME'
    for width, scale in ((320, 0.4), (1241, 1241 / 1600)):
        gray = rng.integers(60, 190, (60, width), dtype=np.uint8)
        bgr = cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)
        outline_px = max(1, round(2 * scale))
        put_text_outlined(bgr, text, (8, int(20 * scale + 8)), scale, outline_px=outline_px)
        assert_text_within_outline(*hud_pixels(bgr, gray, 60), outline_px, f'{width} px wide')


def test_features_image_hud_text_lies_within_its_outline(odometry_drive) -> None:
    from mvg_ros.ros.convert import image_to_array

    result, inputs = odometry_drive
    report = build_report([result, inputs], frames=[0], progress=False)
    lefts = {
        m.stamp_ns: image_to_array(deserialize(m.data, m.msgtype))
        for m in read_messages(inputs, ['/stereo/left/image_rect'])
    }
    assert len(report.features) == 6
    for f in report.features:
        bgr = np.ascontiguousarray(f.rgb[..., ::-1])
        assert_text_within_outline(*hud_pixels(bgr, lefts[f.stamp_ns], 24), 1, f'frame {f.index}')
