"""Multi-process graph in a private network namespace: `mvg-ros up` relays what `run --live` plays.

One netns holds a driver that starts ``mvg-ros up --nodes relay_nodes:InvertNode --use-sim-time``
(process 1), then ``mvg-ros run BAG --live --record ...`` (process 2, plays the bag with /clock
and records the relayed topics), then stops process 1 with SIGTERM.
"""

import json
import signal
import subprocess
import textwrap

import numpy as np
import pytest
from netns import popen_in_netns, python_cmd, run_in_netns, signal_after_line
from test_runner import HEADER_OFFSET_NS, NODE, PERIOD_NS, T0_NS, _pixels, _stamp_ns, make_bag, outputs

from mvg_ros.bag.io import read_messages
from mvg_ros.bag.runner import play_live

N = 8

DRIVER = textwrap.dedent(
    """
    import json, signal, subprocess, sys, threading
    py, bag, out, node = sys.argv[1:5]
    up_args, marker = json.loads(sys.argv[5]) if len(sys.argv) > 5 else ([], 'running /stereo/invert')
    records = ['/stereo/inverted', '/stereo/seen'] + sys.argv[6:]
    cli = [py, '-m', 'mvg_ros.cli']
    result = {'ready': False}
    up = subprocess.Popen(cli + ['up', '--nodes', node, '--use-sim-time'] + up_args,
                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    up_err = []
    ready = threading.Event()

    def read_up():
        for line in up.stderr:
            up_err.append(line)
            if marker in line:
                ready.set()

    reader = threading.Thread(target=read_up, daemon=True)
    reader.start()
    try:
        result['ready'] = ready.wait(timeout=30)  # the node exists
        if result['ready']:
            live = subprocess.run(
                cli + ['run', bag, '--live', '--out', out, *(f'--record={r}' for r in records),
                       '--wait', '20', '--linger', '1', '--rate', '1', '--no-progress'],
                capture_output=True, text=True, timeout=60)
            result.update(live_rc=live.returncode, live_out=live.stdout, live_err=live.stderr)
    except subprocess.TimeoutExpired as exc:
        result.update(live_rc='timeout', live_out=str(exc.stdout), live_err=str(exc.stderr))
    finally:
        up.send_signal(signal.SIGTERM)
        try:
            result['up_rc'] = up.wait(timeout=20)
        except subprocess.TimeoutExpired:
            up.kill()
            result['up_rc'] = 'killed after SIGTERM timeout'
        reader.join(timeout=5)
        result['up_err'] = ''.join(up_err)
        print(json.dumps(result))
    """
)


def test_node_in_other_process_receives_and_republishes(tmp_path):
    bag = make_bag(tmp_path / 'in', n=N)
    driver = tmp_path / 'driver.py'
    driver.write_text(DRIVER)
    out = tmp_path / 'out'
    proc = run_in_netns(python_cmd(str(driver), python_cmd()[0], str(bag), str(out), NODE), timeout=90)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result['ready'], result
    assert result['live_rc'] == 0, result['live_err']
    assert result['up_rc'] == 0 and 'stopped' in result['up_err'], result['up_err']

    records = outputs(out)
    inverted = records['/stereo/inverted']
    assert len(inverted) == N, result['live_out']
    sent_log_ns = [T0_NS + i * PERIOD_NS for i in range(N)]
    bag_log_ns = {m.stamp_ns for m in read_messages(bag)}
    for log_ns, img in inverted:
        i = (_stamp_ns(img.header.stamp) + HEADER_OFFSET_NS - T0_NS) // PERIOD_NS  # which input
        assert _stamp_ns(img.header.stamp) == sent_log_ns[i] - HEADER_OFFSET_NS
        got = np.frombuffer(img.data, np.uint8).reshape(img.height, img.width)
        np.testing.assert_array_equal(got, 255 - _pixels(i))
        assert log_ns in bag_log_ns and log_ns >= sent_log_ns[i]  # recorded at a sim time of the bag
    assert sorted(_stamp_ns(img.header.stamp) for _, img in inverted) == [
        t - HEADER_OFFSET_NS for t in sent_log_ns
    ]
    # The other process's clock followed /clock: its stamps are bag log times, not wall time.
    seen = [_stamp_ns(h.stamp) for _, h in records['/stereo/seen']]
    assert len(seen) == N and set(seen) <= bag_log_ns, seen


def test_up_processes_runs_each_node_in_its_own_process(tmp_path):
    """`mvg-ros up --processes`: one process per node, as a launch file; the graph works across them."""
    bag = make_bag(tmp_path / 'in', n=N)
    driver = tmp_path / 'driver.py'
    driver.write_text(DRIVER)
    out = tmp_path / 'out'
    nodes = f'{NODE},relay_nodes:PidNodeA'
    params = tmp_path / 'p.yaml'  # a misspelt parameter, and a key only the other process's node matches
    params.write_text(
        '/**/invert:\n  ros__parameters:\n    offest: 3\n/**/pid_a:\n  ros__parameters:\n    exit_at: 0\n'
    )
    up_args = json.dumps([['--processes', '--params', str(params)], 'processes running'])
    cmd = python_cmd(str(driver), python_cmd()[0], str(bag), str(out), nodes, up_args, '/stereo/pid_a_pid')
    proc = run_in_netns(cmd, timeout=120)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result['ready'], result
    assert result['live_rc'] == 0, result['live_err']
    err = result['up_err']
    assert result['up_rc'] == 0 and err.count('mvg-ros up: stopped') == 2, err
    assert err.count('mvg-ros up: warning:') == 1 and "parameter 'offest' under '/**/invert'" in err, err
    assert 'facts' not in err  # the processes' reports to `up` are not shown
    records = outputs(out)
    inverted = records['/stereo/inverted']
    assert len(inverted) == N, result['live_out']
    for _, img in inverted:
        i = (_stamp_ns(img.header.stamp) + HEADER_OFFSET_NS - T0_NS) // PERIOD_NS
        np.testing.assert_array_equal(np.frombuffer(img.data, np.uint8).reshape(img.height, img.width),
                                      255 - _pixels(i))  # fmt: skip
    # the two nodes ran in two processes, the ones `up` named
    pids = {m.data for _, m in records['/stereo/pid_a_pid']}
    assert len(pids) == 1 and len(records['/stereo/pid_a_pid']) == N
    listing = err.split('processes running (')[1].split(')')[0]  # 'NAME PID, NAME PID'
    named = dict(part.rsplit(' ', 1) for part in listing.split(', '))
    assert pids == {named['relay_nodes:PidNodeA']} and named[NODE] != named['relay_nodes:PidNodeA']


def test_up_processes_refuses_what_applies_to_one_process(capsys):
    from mvg_ros.cli import main

    assert main(['up', '--nodes', NODE, '--processes', '--threads', '1']) == 1
    err = capsys.readouterr().err.strip()
    assert err.count('\n') == 0 and '--processes: --foxglove and --threads apply to one process' in err
    assert main(['up', '--nodes', 'nosuch', '--processes']) == 1
    assert "unknown node 'nosuch'" in capsys.readouterr().err


def test_live_with_in_process_nodes(tmp_path):
    # One process, DDS on loopback (conftest): the nodes run on a MultiThreadedExecutor.
    bag = make_bag(tmp_path / 'in', n=N)
    summary = play_live(
        bag, tmp_path / 'out', nodes=[NODE], rate=1.0, wait_s=0.5, linger_s=0.5, progress=False
    )
    assert summary.messages_in['/stereo/left/image_rect'] == N
    inverted = outputs(tmp_path / 'out')['/stereo/inverted']
    assert len(inverted) == N
    stamps = [_stamp_ns(img.header.stamp) for _, img in inverted]
    assert sorted(stamps) == [T0_NS + i * PERIOD_NS - HEADER_OFFSET_NS for i in range(N)]
    for log_ns, img in inverted:
        i = (_stamp_ns(img.header.stamp) + HEADER_OFFSET_NS - T0_NS) // PERIOD_NS
        got = np.frombuffer(img.data, np.uint8).reshape(img.height, img.width)
        np.testing.assert_array_equal(got, 255 - _pixels(i))
        assert log_ns >= T0_NS + i * PERIOD_NS  # recorded at (or after) the sim time of its input


def test_up_stops_cleanly_on_sigint(tmp_path):
    proc = popen_in_netns(
        python_cmd('-m', 'mvg_ros.cli', 'up', '--nodes', NODE),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        lines = []
        for line in proc.stderr:  # until the node exists (or the process ended)
            lines.append(line)
            if 'running /stereo/invert' in line:
                break
        assert lines and 'running /stereo/invert' in lines[-1], lines
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0 and 'mvg-ros up: stopped' in err, err


@pytest.mark.parametrize('signum', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_live_run_signal_leaves_readable_bag(tmp_path, signum):
    # `mvg-ros run --live` records what its in-process node publishes; a signal mid-run ends it
    # with exit 130 (SIGINT) / 143 (SIGTERM) and a closed, readable bag holding every relayed message intact
    n = 200
    bag = make_bag(tmp_path / 'in', n=n)
    params = tmp_path / 'announce.yaml'
    params.write_text('/**:\n  ros__parameters:\n    announce: true\n')
    out = tmp_path / 'out'
    cmd = python_cmd('-m', 'mvg_ros.cli', 'run', str(bag), '--live', '--out', str(out), '--nodes', NODE)
    # until the node has relayed a few images
    status, err = signal_after_line(
        [*cmd, '--params', str(params), '--rate', '1', '--no-progress'], 'handled 5', signum
    )
    assert status == 128 + signum and 'interrupted' in err, err
    inverted = outputs(out)['/stereo/inverted']
    assert 4 <= len(inverted) < n
    stamps = [_stamp_ns(img.header.stamp) for _, img in inverted]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
    for _, img in inverted:
        i = (_stamp_ns(img.header.stamp) + HEADER_OFFSET_NS - T0_NS) // PERIOD_NS
        got = np.frombuffer(img.data, np.uint8).reshape(img.height, img.width)
        np.testing.assert_array_equal(got, 255 - _pixels(i))
    assert not any(p.name.startswith('.') for p in tmp_path.iterdir()), 'partial staging left behind'
