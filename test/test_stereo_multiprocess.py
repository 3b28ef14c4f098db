"""disparity_node and point_cloud_node as separate processes, remapped topic names, in a netns.

One private network namespace holds a driver that starts the two console scripts
(``disparity_node``, ``point_cloud_node``) in namespace ``/cam`` with every input remapped to the
bag's ``/stereo/...`` topics and the outputs renamed (``disparity`` -> ``disparity_remapped``,
``points2`` -> ``cloud``), then ``mvg-ros run BAG --live --record ...`` plays a synthetic bag
with /clock and records the outputs, then stops both nodes with SIGTERM. The recorded messages
must equal those of the in-process lockstep run of the same nodes (and so the ground truth that
test_stereo_nodes checks).
"""

import json
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from netns import python_cmd, run_in_netns

from mvg_ros.bag.io import deserialize, read_messages
from mvg_ros.bag.runner import run_bag
from mvg_ros.bag.synth_bag import write_bag
from mvg_ros.core.synth import SynthConfig
from mvg_ros.ros import convert

BIN = Path(sys.executable).parent

DRIVER = textwrap.dedent(
    """
    import json, signal, subprocess, sys
    py, bin_dir, bag, out = sys.argv[1:5]
    common = ['-r', '__ns:=/cam', '-p', 'use_sim_time:=true', '-p', 'input_qos_reliability:=reliable']
    infos = ['left/camera_info', 'right/camera_info']
    inputs = {'disparity_node': ['left/image_rect', 'right/image_rect', *infos], 'point_cloud_node': infos}
    procs = {}
    for name, topics in inputs.items():
        args = [f'{bin_dir}/{name}', '--ros-args', *common, '-r', 'disparity:=disparity_remapped']
        for t in topics:
            args += ['-r', f'{t}:=/stereo/{t}']
        if name == 'point_cloud_node':
            args += ['-r', 'left/image_rect_color:=/stereo/left/image_rect', '-r', 'points2:=cloud']
        log = open(f'{out}.{name}.log', 'w')  # a file, not a pipe: a chatty node can never block
        procs[name] = (subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT), log)
    # wait (bounded) until the two nodes see each other: one publisher and one subscriber of the
    # remapped disparity, and both nodes on the bag's left camera_info
    import time, rclpy
    rclpy.init()
    probe = rclpy.create_node('probe')
    deadline = time.monotonic() + 40
    while time.monotonic() < deadline and not (
        probe.count_publishers('/cam/disparity_remapped') == 1
        and probe.count_subscribers('/cam/disparity_remapped') == 1
        and probe.count_subscribers('/stereo/left/camera_info') == 2
    ):
        time.sleep(0.1)
    probe.destroy_node()
    rclpy.shutdown()
    time.sleep(0.5)  # discovery seen here; let the nodes' own matching settle
    cmd = [py, '-m', 'mvg_ros.cli', 'run', bag, '--live', '--out', out, '--record', '/cam/disparity_remapped',
           '--record', '/cam/cloud', '--wait', '40', '--linger', '2', '--rate', '0.5', '--no-progress']
    try:
        live = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
        result = {'live_rc': live.returncode, 'live_out': live.stdout, 'live_err': live.stderr}
    except subprocess.TimeoutExpired as exc:
        result = {'live_rc': 'timeout', 'live_out': str(exc.stdout), 'live_err': str(exc.stderr)}
    for name, (proc, log) in procs.items():
        proc.send_signal(signal.SIGTERM)
        try:
            result[name] = proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            result[name] = 'timeout'
            proc.wait()
        log.close()
        result[name + '_err'] = open(log.name).read()[-3000:]
    print(json.dumps(result))
    """
)


def _by_stamp(path, topic):
    return {
        convert.stamp_to_ns(msg.header.stamp): msg
        for msg in (deserialize(m.data, m.msgtype) for m in read_messages(path, topics=[topic]))
    }


def test_nodes_in_separate_processes_with_remapped_topics(tmp_path):
    for name in ('disparity_node', 'point_cloud_node'):
        if not (BIN / name).exists():
            pytest.skip(f'console script {name} not installed in {BIN} (pip install -e .)')
    config = SynthConfig(scene='corridor', trajectory='straight', frames=3, width=320, height=240, seed=1)
    bag = tmp_path / 'in'
    write_bag(bag, config, progress=False)
    reference = tmp_path / 'reference'
    run_bag(
        bag,
        reference,
        ['disparity', 'point_cloud'],
        progress=False,
        remaps=['point_cloud_node:left/image_rect_color:=left/image_rect'],
    )

    driver = tmp_path / 'driver.py'
    driver.write_text(DRIVER)
    out = tmp_path / 'out'
    proc = run_in_netns(python_cmd(str(driver), python_cmd()[0], str(BIN), str(bag), str(out)), timeout=180)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result['live_rc'] == 0, result['live_err']
    assert result['disparity_node'] == 0 and result['point_cloud_node'] == 0, result

    got = _by_stamp(out, '/cam/disparity_remapped')
    want = _by_stamp(reference, '/stereo/disparity')
    assert sorted(got) == sorted(want) and len(want) == config.frames, result['live_out']
    for stamp, msg in want.items():
        assert got[stamp] == msg  # identical content to the lockstep run (checked against GT there)
    got_cloud = _by_stamp(out, '/cam/cloud')
    want_cloud = _by_stamp(reference, '/stereo/points2')
    assert sorted(got_cloud) == sorted(want_cloud)
    for stamp, msg in want_cloud.items():
        xyz, rgb = convert.cloud_to_points(got_cloud[stamp])
        ref_xyz, ref_rgb = convert.cloud_to_points(msg)
        np.testing.assert_array_equal(xyz, ref_xyz)
        np.testing.assert_array_equal(rgb, ref_rgb)
        assert got_cloud[stamp].header == msg.header
