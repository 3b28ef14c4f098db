"""CLI defects, each with the test that showed it: messages, help texts and exit paths of mvg-ros."""

import os

import numpy as np
import pytest
from sensor_msgs.msg import CameraInfo, Image

from mvg_ros.bag.io import BagWriter
from mvg_ros.cli import main as cli_main

W, H = 64, 48
T0_NS = 1_700_000_000_000_000_000


def small_bag(path, n=5):
    """n 64x48 mono8 images and camera_infos on /stereo/left (a finished, healthy recording)."""
    rng = np.random.default_rng(0)
    with BagWriter(path, keep_partial=False) as writer:
        for i in range(n):
            stamp = T0_NS + i * 100_000_000
            img = Image(height=H, width=W, encoding='mono8', step=W)
            img.header.stamp.sec, img.header.stamp.nanosec = divmod(stamp, 10**9)
            img.data = rng.integers(0, 256, H * W, dtype=np.uint8).tobytes()
            writer.write('/stereo/left/image_rect', img, stamp)
            writer.write('/stereo/left/camera_info', CameraInfo(width=W, height=H), stamp)
    return path


@pytest.fixture(scope='module')
def bag(tmp_path_factory):
    return small_bag(tmp_path_factory.mktemp('cli_defects') / 'in')


# ------------------------------------------------------------------- 1. repair of a healthy bag
def test_repair_of_a_healthy_bag_says_it_is_intact(bag, tmp_path, capsys):
    assert cli_main(['repair', str(bag), str(tmp_path / 'out'), '--no-progress']) == 0
    out = capsys.readouterr().out
    first = out.splitlines()[0]
    assert f'{bag}: intact' in first and 'nothing to repair' in first and 'nothing was changed' in first, out


# ------------------------------------------------------- 2. an existing output names --overwrite
def one_line_error(capsys, argv, status=1):
    """Run the CLI; assert it ends with exactly one stderr line and no traceback; return it."""
    assert cli_main(list(map(str, argv))) == status, argv
    err = capsys.readouterr().err
    assert err.count('\n') == 1 and 'Traceback' not in err, (argv, err)
    return err


@pytest.mark.parametrize('command', ['repair', 'run', 'synth'])
def test_existing_output_names_overwrite(bag, tmp_path, capsys, command):
    existing = small_bag(tmp_path / 'existing', n=1)
    argv = {
        'repair': ['repair', bag, existing, '--no-progress'],
        'run': ['run', bag, '--out', existing, '--nodes', 'relay_nodes:InvertNode', '--no-progress'],
        'synth': ['synth', existing, '--frames', '2', '--no-progress'],
    }[command]
    err = one_line_error(capsys, argv)
    assert f'{existing}: exists already; ' in err and '--overwrite to replace it' in err, err


def test_output_that_overwrite_cannot_replace_says_so(bag, tmp_path, capsys):
    (tmp_path / 'file').write_text('not a bag')
    err = one_line_error(capsys, ['repair', bag, tmp_path / 'file', '--overwrite', '--no-progress'])
    assert 'exists and is not a rosbag2 directory' in err and '--overwrite replaces only' in err, err
    assert (tmp_path / 'file').read_text() == 'not a bag'


# ------------------------------------------------- 3. node parameter errors: one clean line
BAD_PARAMETERS = [  # (name, YAML value, what the line says after "parameter NAME: ")
    ('disparity_range', '"abc"', "'abc' is a string; expected an integer in [32, 4096] step 16"),
    ('disparity_range', '100000', '100000 is out of range; expected an integer in [32, 4096] step 16'),
    ('disparity_range', '40', '40 is off the step; expected an integer in [32, 4096] step 16'),
    ('P1', '200', '200 is an integer; expected a float (write 200.0)'),
    ('lr_check', '1', '1 is an integer; expected true or false'),
]


def clean_line(err, name):
    """The one error line names the parameter once and holds no C source location."""
    assert err.count(name) == 1, err
    assert '.c:' not in err and '.cpp:' not in err and 'Trying to set' not in err, err


@pytest.mark.parametrize(
    ('name', 'value', 'says'),
    BAD_PARAMETERS,
    ids=['string', 'range', 'step', 'int-for-float', 'int-for-bool'],
)
def test_run_with_a_bad_parameter_is_one_clean_line(bag, tmp_path, capsys, name, value, says):
    params = tmp_path / 'bad.yaml'
    params.write_text(f'/**:\n  ros__parameters:\n    {name}: {value}\n')
    argv = ['run', bag, '--out', tmp_path / 'o', '--nodes', 'disparity', '--params', params, '--no-progress']
    err = one_line_error(capsys, argv)
    clean_line(err, name)
    assert f'node disparity_node: parameter {name}: {says}' in err, err


def test_run_with_a_mixed_list_names_the_line_not_the_c_source(bag, tmp_path, capsys):
    params = tmp_path / 'bad.yaml'
    params.write_text('/**:\n  ros__parameters:\n    disparity_range: [1, "a"]\n')
    argv = ['run', bag, '--out', tmp_path / 'o', '--nodes', 'disparity', '--params', params, '--no-progress']
    err = one_line_error(capsys, argv)
    clean_line(err, 'disparity_range')
    line = f'{params} line 3 (disparity_range: [1, "a"]): mixed types: a list of values of one type only'
    assert line in err, err
    assert 'expected an integer in [32, 4096] step 16' in err and 'cannot start with' not in err, err


@pytest.mark.parametrize(
    ('override', 'says'),
    [
        ('disparity_range:=abc', "disparity_range: 'abc' is a string; expected an integer in [32, 4096]"),
        ('disparity_range:=[1,a]', '-p disparity_range:=[1,a]: mixed types: a list of values of one type'),
        ('disparity_range:=[]', 'disparity_range: no value (an empty list?); expected an integer'),
    ],
    ids=['string', 'mixed-list', 'empty-list'],
)
def test_node_script_with_a_bad_override_is_one_clean_line(override, says):
    import subprocess
    import sys
    from pathlib import Path

    script = str(Path(sys.executable).parent / 'disparity_node')  # this venv's console script (no PATH)
    proc = subprocess.run([script, '--ros-args', '-p', override], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1, proc
    assert proc.stderr.count('\n') == 1, proc.stderr
    clean_line(proc.stderr, 'disparity_range')
    assert says in proc.stderr, proc.stderr


# --------------------------------------------------------- 4. help names an absolute config path
def test_node_help_names_the_installed_config_file(tmp_path, monkeypatch):
    """Installed (no source checkout around the module): the share dir the ament index gives, absolute."""
    from mvg_ros.ros import node_main
    from mvg_ros.ros.disparity_node import DisparityNode

    prefix = tmp_path / 'install' / 'mvg_ros'
    (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages').mkdir(parents=True)
    (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / 'mvg_ros').write_text('')
    (prefix / 'share' / 'mvg_ros' / 'config').mkdir(parents=True)
    (prefix / 'share' / 'mvg_ros' / 'config' / 'disparity_node.yaml').write_text('{}\n')
    site = prefix / 'lib' / 'python3' / 'site-packages' / 'mvg_ros' / 'ros'
    monkeypatch.setattr(node_main, '__file__', str(site / 'node_main.py'))
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(prefix))
    text = node_main.node_help(DisparityNode, 'disparity_node')
    assert f'description: {prefix / "share" / "mvg_ros" / "config" / "disparity_node.yaml"}\n' in text, text


def test_node_help_names_an_absolute_config_file_from_anywhere(tmp_path, monkeypatch):
    import re
    from pathlib import Path

    from mvg_ros.ros.node_main import node_help
    from mvg_ros.ros.stereo_node import StereoNode

    monkeypatch.chdir(tmp_path)
    (where,) = re.findall(r'description: (\S+)', node_help(StereoNode, 'stereo_node'))
    assert Path(where).is_absolute() and Path(where).is_file(), where


# ------------------------------------------------------------------- a reader that goes away, the help text


def test_output_into_a_closed_pipe_is_quiet(bag):
    """`mvg-ros info BAG | head -1`: the reader exits first; no 'Broken pipe' line, exit 141 (SIGPIPE)."""
    import subprocess
    import sys

    reader, writer = os.pipe()
    os.close(reader)  # the reader has gone before anything is written
    proc = subprocess.run(
        [sys.executable, '-m', 'mvg_ros.cli', 'info', str(bag)],
        stdout=writer,
        stderr=subprocess.PIPE,
        text=True,
    )
    os.close(writer)
    assert proc.returncode == 141 and proc.stderr == '', proc.stderr


def test_help_lists_every_benchmark(capsys):
    from mvg_ros.bench.cli import BENCHES

    assert cli_main(['--help']) == 0
    text = capsys.readouterr().out
    (line,) = [ln for ln in text.splitlines() if ln.startswith('benchmarks')]
    assert line.split(': ', 1)[1].split(' | ') == list(BENCHES) and len(BENCHES) >= 12


def test_backend_child_outlives_ctrl_c_and_stops_with_the_node():
    """Ctrl-C reaches the whole process group: the backend child must not die with a traceback of its own."""
    import signal
    import time

    from mvg_ros.core.backend import BackendParams
    from mvg_ros.ros.odometry_node import _Backend

    backend = _Backend(BackendParams(), asynchronous=True)
    proc = backend._proc
    deadline = time.monotonic() + 60.0  # until the child has imported GTSAM and set up its signals
    while time.monotonic() < deadline and proc.is_alive():
        status = open(f'/proc/{proc.pid}/status').read()  # noqa: SIM115
        ignored = int(status.split('SigIgn:')[1].split()[0], 16)
        if ignored & (1 << (signal.SIGINT - 1)) or time.monotonic() > deadline - 50.0:
            break  # ignored, or (without the fix) 10 s: the worker has long been waiting
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGINT)
    proc.join(timeout=1.0)
    assert proc.is_alive()  # it ignored the signal; the node ends it
    backend.close()
    assert not proc.is_alive() and proc.exitcode == 0
