"""Issue 10 item 7: the defects a new user met, each with the behaviour it has now.

Corrupted chunks, read-only outputs, output inside the input, unused params-file entries and
remaps, nodes that publish nothing but diagnostics, interrupted runs, rates, overwrites, bad
names and ranges, node --help, disparities outside the search range.
"""

import os
import struct
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from netns import child_env, netns_tmpfs_command, python_cmd, require_netns, run_in_netns
from rclpy.parameter import Parameter
from sensor_msgs.msg import CameraInfo, Image

from mvg_ros.bag.io import BagWriter, deserialize, read_messages
from mvg_ros.bag.runner import run_bag
from mvg_ros.bag.synth_bag import write_bag
from mvg_ros.cli import main as cli_main
from mvg_ros.core.disparity_range import gt_range_warning, observed_disparities, observed_range
from mvg_ros.core.synth import SynthConfig
from mvg_ros.errors import DatasetError
from mvg_ros.ros import convert
from mvg_ros.ros.graph_check import key_matches

DATA = Path(__file__).resolve().parents[2] / 'shared' / 'data'
KITTI_SEQ = DATA / 'kitti_odometry' / 'sequences' / 'excerpt_a'
NODE = 'relay_nodes:InvertNode'
T0_NS = 1_700_000_000_000_000_000


def one_line_error(capsys, argv, status=1):
    """Run the CLI; assert it ends with exactly one stderr line and no traceback; return it."""
    assert cli_main(list(map(str, argv))) == status, argv
    err = capsys.readouterr().err
    assert err.count('\n') == 1 and 'Traceback' not in err, (argv, err)
    return err


# ------------------------------------------------------------------------- corrupted chunks
def big_bag(path, frames=20):
    """~12.7 MB: 640x480 mono8 stereo pairs, camera_infos, ground truth and an estimate Odometry."""
    rng = np.random.default_rng(5)
    with BagWriter(path, keep_partial=False) as writer:
        for i in range(frames):
            stamp = T0_NS + i * 100_000_000
            for side in ('left', 'right'):
                img = Image(height=480, width=640, encoding='mono8', step=640)
                img.header.stamp = convert.ns_to_stamp(stamp)
                img.data = rng.integers(0, 256, 480 * 640, dtype=np.uint8).tobytes()
                writer.write(f'/stereo/{side}/image_rect', img, stamp)
                writer.write(f'/stereo/{side}/camera_info', CameraInfo(width=640, height=480), stamp)
            T = np.eye(4)
            T[0, 3] = 0.1 * i
            writer.write('/ground_truth/odom', convert.pose_to_odometry(T, stamp), stamp)
            T[1, 3] = 0.01 * i
            writer.write('/stereo/odom', convert.pose_to_odometry(T, stamp), stamp)
    return path


def record_offsets(data, chunk_headers):
    """Offsets of the top-level chunk records, or of the message records inside the chunks."""
    pos, found = 8, []
    while pos + 9 <= len(data):
        op, length = data[pos], struct.unpack_from('<Q', data, pos + 1)[0]
        if op == 0x06:
            if chunk_headers:
                found.append(pos)
            else:
                inner = pos + 9 + 32 + struct.unpack_from('<I', data, pos + 9 + 28)[0] + 8
                while inner < pos + 9 + length:
                    if data[inner] == 0x05:
                        found.append(inner)
                    inner += 9 + struct.unpack_from('<Q', data, inner + 1)[0]
        pos += 9 + length
    return found


@pytest.fixture(scope='module')
def corrupt_source(tmp_path_factory):
    root = tmp_path_factory.mktemp('corrupt')
    return big_bag(root / 'big')


@pytest.mark.parametrize('where', ['message header', 'chunk header', 'kitti'])
@pytest.mark.parametrize('fill', ['ff', '00', 'random'])
def test_corrupted_chunk_is_one_line_everywhere_and_run_leaves_nothing(
    corrupt_source, tmp_path, capsys, where, fill
):
    if where == 'kitti':
        if not KITTI_SEQ.is_dir():
            pytest.skip(f'{KITTI_SEQ} absent')
        src = tmp_path / 'kitti'
        assert cli_main(['convert', 'kitti', str(KITTI_SEQ), str(src), '--no-progress']) == 0
        offset = 10_000_000  # the case: lands on message records of a 46 MB bag
        topic = ['--topic', '/ground_truth/odom']
    else:
        src = corrupt_source
        data = (src / 'big.mcap').read_bytes()
        # 4096 bytes at ~10 MB, placed to cover a record header (pixels alone decode fine)
        target = min(p for p in record_offsets(data, where == 'chunk header') if p >= 9_990_000)
        offset = target - 1000
        topic = []
    bag = tmp_path / 'broken'
    bag.mkdir()
    mcap = next(src.glob('*.mcap'))
    raw = bytearray(mcap.read_bytes())
    raw[offset : offset + 4096] = {'ff': b'\xff' * 4096, '00': b'\x00' * 4096, 'random': os.urandom(4096)}[
        fill
    ]
    (bag / 'broken.mcap').write_bytes(bytes(raw))
    (bag / 'metadata.yaml').write_bytes((src / 'metadata.yaml').read_bytes())
    capsys.readouterr()
    out = tmp_path / 'out'
    for argv in (
        ['info', bag, '--no-progress'],
        ['run', bag, '--out', out, '--nodes', NODE, '--no-progress'],
        ['inspect', bag, '--out', tmp_path / 'report', '--no-progress'],
        ['eval', bag, *topic, '--no-progress'],
        ['export', bag, '--format', 'tum', *topic, '--out', tmp_path / 'x.tum'],
    ):
        err = one_line_error(capsys, argv)
        assert 'truncated or corrupted bag' in err and 'mvg-ros repair' in err, err
    assert not out.exists() and not any(p.name.startswith('.out') for p in tmp_path.iterdir())
    assert not (tmp_path / 'report').exists() and not (tmp_path / 'x.tum').exists()
    assert cli_main(['repair', str(bag), str(tmp_path / 'fixed'), '--no-progress']) == 0  # the rest is back
    assert 'chunks_damaged=1' in capsys.readouterr().out or where == 'chunk header'


# ------------------------------------------------------------------------ read-only outputs
def tiny_middlebury(root):
    d = root / 'toy'
    d.mkdir(parents=True)
    rng = np.random.default_rng(2)
    left = rng.integers(0, 255, (30, 40, 3), dtype=np.uint8)
    cv2.imwrite(str(d / 'imL.png'), left)
    cv2.imwrite(str(d / 'imR.png'), np.roll(left, -4, axis=1))
    cv2.imwrite(str(d / 'groundtruth.png'), np.full((30, 40), 32, np.uint8))
    for m in ('nonocc', 'all', 'disc'):
        cv2.imwrite(str(d / f'{m}.png'), np.full((30, 40), 255, np.uint8))
    (d / 'info.txt').write_text('8\n')
    return d


@pytest.fixture(scope='module')
def synth_bag(tmp_path_factory):
    """35 frames 160x120 at 10 Hz through the synthetic corridor (3.4 s)."""
    path = tmp_path_factory.mktemp('synth') / 'corridor'
    write_bag(path, SynthConfig(scene='corridor', trajectory='straight', frames=35, width=160, height=120))
    return path


def test_read_only_outputs_are_one_line(synth_bag, tmp_path):
    """A read-only file system (a private read-only tmpfs): every writing tool says so in one line."""
    require_netns()
    scene = tiny_middlebury(tmp_path)
    ro = tmp_path / 'ro'
    ro.mkdir()
    cases = {
        'convert': ['convert', 'middlebury', scene, ro / 'mb', '--no-progress'],
        'synth': ['synth', ro / 's', '--frames', '2', '--width', '64', '--height', '48', '--no-progress'],
        'inspect': ['inspect', synth_bag, '--out', ro / 'r', '--no-progress'],
        'export': [
            'export',
            synth_bag,
            '--format',
            'tum',
            '--topic',
            '/ground_truth/odom',
            '--out',
            ro / 'x.tum',
        ],
        'rerun': ['inspect', synth_bag, '--out', tmp_path / 'r2', '--rerun', ro / 'x.rrd', '--no-progress'],
        'run': ['run', synth_bag, '--out', ro / 'o', '--nodes', NODE, '--no-progress'],
    }
    lines = []
    for name, argv in cases.items():
        cmd = ' '.join(f"'{a}'" for a in python_cmd('-m', 'mvg_ros.cli', *map(str, argv)))
        lines.append(f'{cmd} 2> {tmp_path / (name + ".err")}; echo "{name}=$?" >> {tmp_path / "status"}')
    cmd = netns_tmpfs_command(['sh', '-c', '\n'.join(lines)], ro, '1m', read_only=True)
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=child_env(), check=False)
    if not (tmp_path / 'status').exists():  # the mount itself failed (no mount namespace here)
        pytest.skip(f'read-only tmpfs not available: {proc.stderr.strip()}')
    status = dict(line.split('=') for line in (tmp_path / 'status').read_text().split())
    for name in cases:
        err = (tmp_path / f'{name}.err').read_text()
        assert status[name] == '1', (name, err, proc.stderr)
        assert err.count('\n') == 1 and 'Traceback' not in err, (name, err)
        assert 'Read-only file system' in err, (name, err)


# --------------------------------------------------------------------- output inside input
def test_run_output_is_not_the_input_nor_inside_it(synth_bag, capsys):
    before = sorted(p.name for p in synth_bag.iterdir())
    err = one_line_error(capsys, ['run', synth_bag, '--out', synth_bag, '--overwrite', '--no-progress'])
    assert 'is the input' in err
    err = one_line_error(capsys, ['run', synth_bag, '--out', synth_bag / 'out', '--no-progress'])
    assert 'inside the input' in err
    err = one_line_error(
        capsys, ['run', synth_bag, '--out', synth_bag.parent, '--overwrite', '--no-progress']
    )
    assert 'contains the input' in err
    assert sorted(p.name for p in synth_bag.iterdir()) == before


# ------------------------------------------------------- params-file entries and remaps unused
def test_key_matching_follows_rcl():
    assert key_matches('/**', '/stereo/disparity_node')
    assert key_matches('/**/disparity_node', '/stereo/disparity_node')
    assert key_matches('/**/disparity_node', '/disparity_node')
    assert key_matches('/*/disparity_node', '/stereo/disparity_node')
    assert not key_matches('/*/disparity_node', '/a/b/disparity_node')
    assert key_matches('stereo/disparity_node', '/stereo/disparity_node')
    assert not key_matches('disparity_node', '/stereo/disparity_node')  # rcl prefixes '/'
    assert not key_matches('/**/disparity_node', '/stereo/stereo_node')


def test_unused_params_and_remaps_are_named(synth_bag, tmp_path, capsys):
    params = tmp_path / 'p.yaml'
    params.write_text(
        '/**/disparty_node:\n  ros__parameters:\n    preset: accuracy\n'
        '/**:\n  ros__parameters:\n    disparity_rnage: 128\n    speckle_size: 50\n'
    )
    summary = run_bag(
        synth_bag, tmp_path / 'o', 'disparity', params_file=params,
        remaps=['nonode:left/image_rect:=x', 'foo:=bar'], progress=False,
    )  # fmt: skip
    text = '\n'.join(summary.warnings)
    assert "key '/**/disparty_node' matches no node of this graph (/stereo/disparity_node)" in text
    assert "parameter 'disparity_rnage' under '/**'" in text and "did you mean 'disparity_range'?" in text
    assert "--remap nonode:left/image_rect:=x: names node 'nonode'" in text
    assert "--remap foo:=bar: no topic of the nodes is named 'bar'" in text
    assert len(summary.warnings) == 4  # speckle_size is declared: no warning
    assert 'warning: ' in summary.format()


def test_readme_example_yaml_with_stereo_node_says_it_is_not_applied(synth_bag, tmp_path, capsys):
    """docs/tools.md: `/**/disparity_node: preset: accuracy` with --nodes stereo is named as not applied."""
    params = tmp_path / 'acc.yaml'
    params.write_text('/**/disparity_node:\n  ros__parameters:\n    preset: accuracy\n')
    argv = [
        'run',
        synth_bag,
        '--out',
        tmp_path / 'o',
        '--nodes',
        'stereo',
        '--params',
        params,
        '--no-progress',
    ]
    assert cli_main(list(map(str, argv))) == 0
    captured = capsys.readouterr()
    expect = "key '/**/disparity_node' matches no node of this graph (/stereo/stereo_node)"
    assert expect in captured.err and expect in captured.out
    params.write_text('/**/stereo_node:\n  ros__parameters:\n    preset: accuracy\n')  # the right key
    argv[3] = tmp_path / 'o2'
    assert cli_main(list(map(str, argv))) == 0
    assert 'warning' not in capsys.readouterr().err


def test_node_named_twice_is_refused_already(synth_bag, tmp_path, capsys):
    err = one_line_error(capsys, ['run', synth_bag, '--out', tmp_path / 'o', '--nodes', 'stereo,stereo'])
    assert 'names the same node' in err


# ------------------------------------------------------------ nodes that publish nothing
def rewrite(src, dst, change):
    """Copy a bag, passing each (topic, message) through ``change`` -> (topic, message) or None."""
    with BagWriter(dst, keep_partial=False) as writer:
        for m in read_messages(src):
            got = change(m.topic, deserialize(m.data, m.msgtype))
            if got is not None:
                writer.write(got[0], got[1], m.stamp_ns)
    return dst


def swapped_baseline(topic, msg):
    if topic == '/stereo/right/camera_info':
        p = list(msg.p)
        p[3] = -p[3]
        msg.p = p
    return topic, msg


def late_right(topic, msg):
    if topic.startswith('/stereo/right/'):
        msg.header.stamp = convert.ns_to_stamp(convert.stamp_to_ns(msg.header.stamp) + 3_000_000)
    return topic, msg


def raw_topics(topic, msg):
    return topic.replace('image_rect', 'image_raw'), msg


@pytest.mark.parametrize(
    ('case', 'change', 'argv', 'expect'),
    [
        (
            'remap to a missing topic',
            None,
            ['--remap', 'left/image_rect:=/nope'],
            'no message yet on left/image_rect',
        ),
        ('raw images without a remap', raw_topics, [], 'no message yet on left/image_rect, right/image_rect'),
        ('wrong namespace', None, ['--namespace', '/cam'], 'no message yet on left/image_rect'),
        (
            'swapped baseline sign',
            swapped_baseline,
            [],
            'ERROR calibration: pairs not matched: negative baseline',
        ),
        ('3 ms left/right offset', late_right, [], 'stamps differ by 3.0 ms on average'),
    ],
)
def test_silent_node_is_explained_and_exits_non_zero(synth_bag, tmp_path, capsys, case, change, argv, expect):
    bag = synth_bag if change is None else rewrite(synth_bag, tmp_path / 'in', change)
    full = ['run', str(bag), '--out', str(tmp_path / 'o'), '--nodes', 'disparity', '--no-progress', *argv]
    assert cli_main(full) == 1, case
    captured = capsys.readouterr()
    assert 'NO OUTPUT (published nothing but /diagnostics)' in captured.out, captured.out
    assert expect in captured.out, captured.out
    assert 'mvg-ros run: error: no output from /' in captured.err
    if change is late_right:
        assert 'set approximate_sync:=true and approximate_sync_tolerance_seconds >= 0.004' in captured.out


def test_a_working_node_exits_zero_without_node_lines(synth_bag, tmp_path, capsys):
    assert (
        cli_main(
            ['run', str(synth_bag), '--out', str(tmp_path / 'o'), '--nodes', 'disparity', '--no-progress']
        )
        == 0
    )
    assert '  node /' not in capsys.readouterr().out


# ------------------------------------------------------------------------ the smaller ones
def test_eval_rate_of_a_10_hz_stream(synth_bag, tmp_path, capsys):
    run_bag(synth_bag, tmp_path / 'o', 'disparity', progress=False)
    assert cli_main(['eval', str(tmp_path / 'o'), '--gt', str(synth_bag), '--no-progress']) == 0
    out = capsys.readouterr().out
    line = next(li for li in out.splitlines() if li.startswith('diagnostics /stereo/disparity_node'))
    assert 'rate_hz_median=10 ' in line and 'rate_hz_max=10' in line, line
    assert 'timing /stereo/disparity: count=35 rate_hz=10 ' in out


def test_export_refuses_to_overwrite(synth_bag, tmp_path, capsys):
    out = tmp_path / 'gt.tum'
    argv = ['export', str(synth_bag), '--format', 'tum', '--topic', '/ground_truth/odom', '--out', str(out)]
    assert cli_main(argv) == 0
    first = out.read_text()
    out.write_text('mine')
    assert 'exists already; give --overwrite' in one_line_error(capsys, argv)
    assert out.read_text() == 'mine'
    assert cli_main([*argv, '--overwrite']) == 0
    assert out.read_text() == first


def test_bad_namespace_is_one_line_before_any_node(synth_bag, tmp_path):
    for argv in (['run', synth_bag, '--out', tmp_path / 'o', '--no-progress'], ['up']):
        proc = run_in_netns(
            python_cmd('-m', 'mvg_ros.cli', *map(str, argv), '--namespace', 'bad ns'), timeout=60
        )
        assert proc.returncode == 1, proc.stderr
        assert proc.stderr.count('\n') == 1, proc.stderr  # no rclpy RuntimeWarning, no traceback
        assert "--namespace 'bad ns': namespace must not contain characters other than" in proc.stderr
    assert not (tmp_path / 'o').exists()


def test_empty_node_list_and_negative_max_dt_are_refused(synth_bag, tmp_path, capsys):
    for extra in ([], ['--live']):
        err = one_line_error(capsys, ['run', synth_bag, '--out', tmp_path / 'o', '--nodes', '', *extra])
        assert "--nodes: no node named in ''" in err
    assert "no node named in ''" in one_line_error(capsys, ['up', '--nodes', ''])
    err = one_line_error(capsys, ['inspect', synth_bag, '--out', tmp_path / 'r', '--max-dt-ms', '-3'])
    assert '--max-dt-ms -3.0: must be >= 0 ms' in err
    assert not (tmp_path / 'o').exists() and not (tmp_path / 'r').exists()


def test_eval_segments_longer_than_the_path_have_a_note(synth_bag, capsys):
    argv = [
        'eval',
        str(synth_bag),
        '--topic',
        '/ground_truth/odom',
        '--gt',
        str(synth_bag),
        '--segments',
        '1,100',
    ]
    assert cli_main([*argv, '--no-progress']) == 0
    out = capsys.readouterr().out
    assert 'note: no drift segment of 100 m: the ground-truth path is 3.4 m long' in out, out


def test_preset_change_on_a_running_node_logs_once(context):
    from mvg_ros.ros.disparity_node import DisparityNode

    node = DisparityNode(context=context)
    logged = []
    node.get_logger().info = lambda text, **kwargs: logged.append(text)
    try:
        assert node.set_parameters([Parameter('preset', value='accuracy')])[0].successful
        assert logged == ["stereo parameters changed (preset 'accuracy')"]
        assert node.get_parameter('sgbm_mode').value == 2  # the preset's values are in force
    finally:
        node.destroy_node()


def test_malformed_euroc_row_is_reported_as_malformed(tmp_path):
    from test_datasets import make_euroc

    from mvg_ros.core.datasets import load_euroc

    mav0 = make_euroc(tmp_path / 'V1')
    csv = mav0 / 'cam1' / 'data.csv'
    lines = csv.read_text().splitlines()
    lines[2] = lines[2].split(',')[0][:-3] + ','  # a row cut short: no file name
    csv.write_text('\n'.join(lines) + '\n')
    with pytest.raises(
        DatasetError, match=r"cam1/data.csv: malformed row '\d+,': expected timestamp_ns,filename"
    ):
        load_euroc(mav0)


@pytest.mark.parametrize('module', ['disparity_node', 'point_cloud_node', 'stereo_node', 'odometry_node'])
def test_node_help_prints_and_does_not_start(module, capsys, monkeypatch):
    import importlib

    import rclpy

    monkeypatch.setattr(rclpy, 'init', lambda *a, **k: pytest.fail('--help started rclpy'))
    script = {'odometry_node': 'stereo_odometry_node'}.get(module, module)
    importlib.import_module(f'mvg_ros.ros.{module}').main([script, '--help'])
    out = capsys.readouterr().out
    assert out.startswith(f'usage: {script} [--ros-args') and f'config/{script}.yaml' in out


def test_node_script_help_in_a_subprocess():
    script = Path(sys.executable).parent / 'disparity_node'  # the console script of this venv
    if not script.is_file():
        pytest.skip(f'{script} not installed')
    proc = run_in_netns([str(script), '--help'], timeout=30)
    assert proc.returncode == 0 and proc.stdout.startswith('usage: disparity_node'), proc.stderr


# ------------------------------------------------------------- disparities out of range
def shifted_pair(shift, width=640, height=240):
    rng = np.random.default_rng(7)
    base = cv2.GaussianBlur((rng.random((height, width + 400)) * 255).astype(np.uint8), (5, 5), 1.5)
    return base[:, 300 : 300 + width].copy(), base[:, 300 + shift : 300 + shift + width].copy()


def test_observed_disparities_reach_past_any_search_range():
    for shift in (20, 100, 210):
        d = observed_disparities(*shifted_pair(shift))
        assert d.size >= 50 and np.median(d) == shift
    assert observed_range(*shifted_pair(40), 0, 64).text is None
    text = observed_range(*shifted_pair(210), 0, 64).text
    # a sparse estimate: 1.25 x the 99th percentile (210 px -> 262.5), next multiple of 16
    assert 'outside the search range 0..63 px' in text and 'disparity_range >= 272 covers them' in text


def test_eval_stereo_warns_when_ground_truth_leaves_the_range(tmp_path, capsys):
    d = tiny_middlebury(tmp_path)
    cv2.imwrite(
        str(d / 'groundtruth.png'), np.full((30, 40), 8 * 70, np.uint16).clip(0, 255).astype(np.uint8)
    )
    assert gt_range_warning(np.full((3, 3), 70.0), np.ones((3, 3), bool), 0, 64) is not None
    (d / 'info.txt').write_text('2\n')  # 255 / 2 = 127.5 px of ground truth
    assert cli_main(['eval-stereo', str(d), '--preset', 'compatible']) == 0
    err = capsys.readouterr().err
    assert (
        'warning: toy: ground-truth disparities run from 127.5 to 127.5 px, outside the search range 0..63'
        in err
    )
    assert 'disparity_range >= 144 covers them' in err  # max_disparity 143 >= 127.5


def test_disparity_node_warns_when_observed_disparities_leave_the_range(tmp_path, capsys):
    from mvg_ros.core.camera import StereoCameraModel

    model = StereoCameraModel.from_rectified(320, 240, fx=300.0, cx=159.5, cy=119.5, baseline_m=0.1)
    bags = {}
    for shift in (30, 100):
        left, right = shifted_pair(shift, 320, 240)
        bags[shift] = path = tmp_path / f'shift{shift}'
        with BagWriter(path, keep_partial=False) as writer:
            for i in range(3):
                stamp = T0_NS + i * 100_000_000
                for side, pixels, info in zip(
                    ('left', 'right'), (left, right), convert.model_to_camera_infos(model, stamp), strict=True
                ):
                    img = convert.array_to_image(pixels, 'mono8', stamp, info.header.frame_id)
                    writer.write(f'/stereo/{side}/image_rect', img, stamp)
                    writer.write(f'/stereo/{side}/camera_info', info, stamp)
    far = run_bag(bags[30], tmp_path / 'o30', 'disparity', progress=False)
    assert far.node_status == {}, far.format()
    near = run_bag(bags[100], tmp_path / 'o100', 'disparity', progress=False)
    text = near.node_status['/stereo/disparity_node']
    # the wide half-resolution search sees the whole image at 100 px (the sparse matches too)
    assert text.startswith('WARN range: a wider search at half resolution puts 100.0 % of the textured')
    assert 'past the search range 0..63 px' in text and 'the scene reaches 100.' in text
    assert 'disparity_range >= 128 covers that' in text  # 1.25 x 100 px, next multiple of 16
    statuses = [
        deserialize(m.data, m.msgtype).status[0] for m in read_messages(tmp_path / 'o100', ['/diagnostics'])
    ]
    assert any(kv.key == 'range_state' and kv.value == 'WARN' for kv in statuses[-1].values)
    assert 'range: a wider search at half resolution' in statuses[-1].message
