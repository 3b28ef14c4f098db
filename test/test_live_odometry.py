"""The live robot path: `mvg-ros up --nodes odometry` fed at 1x by a player in another process.

Both processes run in one private network namespace (:mod:`netns`); the frames are a synthetic
KITTI-size street (1241x376, fx 718 px, baseline 0.54 m, 10 Hz), the QoS the defaults (best-effort
sensor-data inputs). Nothing may be lost: the player's report (from the node's own counts in
/diagnostics) and the recorded odometry, one per frame. Before the fix (one MultiThreadedExecutor
for all nodes, OpenBLAS's default two threads per process, the backend process started at the
first keyframe) 26-29 of 51 KITTI frames got an odom here. The node needs the machine: the frontend
takes about 62 ms of the 100 ms frame period here, so `make test` runs this file alone (marker
``whole_machine``), after the parallel rest.
"""

import shlex
import subprocess
from pathlib import Path

import pytest
from netns import child_env, netns_command, python_cmd, require_netns

from mvg_ros.bag.io import deserialize, read_messages
from mvg_ros.bag.synth_bag import write_bag
from mvg_ros.core.synth import SynthConfig
from mvg_ros.ros.convert import stamp_to_ns

FRAMES = 30


@pytest.fixture(scope='module')
def kitti_size_bag(tmp_path_factory):
    path = tmp_path_factory.mktemp('live') / 'street'
    config = SynthConfig(scene='street', trajectory='straight', frames=FRAMES, width=1241, height=376,
                         fx=718.0, baseline_m=0.54, speed_mps=10.0, seed=3)
    seq = write_bag(path, config, progress=False)
    return path, [int(s) for s in seq.trajectory.stamps_ns]


def live_round(bag, out, up_args):
    """`mvg-ros up --nodes odometry UP_ARGS` and `mvg-ros run BAG --live` in one namespace: run's stdout."""
    mvg = ' '.join(shlex.quote(a) for a in python_cmd('-m', 'mvg_ros.cli'))
    script = (
        f'{mvg} up --nodes odometry --use-sim-time {up_args} > {out}.up.log 2>&1 & UP=$!; sleep 4; '
        f'{mvg} run {shlex.quote(str(bag))} --live --rate 1 --out {shlex.quote(str(out))} --no-progress '
        f'--record /stereo/odom --wait 15; RC=$?; kill -INT $UP; wait $UP; exit $RC'
    )
    proc = subprocess.run(netns_command(['sh', '-c', script]), env=child_env(), capture_output=True,
                          text=True, timeout=180, check=False)  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc.stdout


@pytest.mark.whole_machine  # with another test process busy on one core the node is slower than the camera
@pytest.mark.parametrize('up_args', ['', '', '--threads 1'], ids=['threads-per-node-1', 'threads-per-node-2',
                                                                   'threads-1'])
def test_up_odometry_at_1x_on_kitti_size_frames_loses_nothing(kitti_size_bag, tmp_path, up_args):
    require_netns()
    bag, stamps = kitti_size_bag
    out = tmp_path / 'out'
    stdout = live_round(bag, out, up_args)
    lost = [line.strip() for line in stdout.splitlines() if line.strip().startswith('lost:')]
    odom = sorted(stamp_to_ns(deserialize(m.data, m.msgtype).header.stamp)
                  for m in read_messages(out, ['/stereo/odom']))
    print(f'up {up_args or "(a thread per node)"}: {len(odom)} of {FRAMES} odom; {lost}')
    assert lost and lost[0].startswith('lost: 0 '), stdout
    assert odom == stamps
    assert 'lost 0 (' in Path(f'{out}.up.log').read_text()  # up's own accounting agrees
