"""`mvg-ros run --processes`: independent node groups in processes of their own, the same recording."""

import dataclasses
import os
import signal

import pytest
from netns import python_cmd, signal_after_line
from rosbags.rosbag2 import Writer as Rosbag2Writer
from test_odometry_node import CONTENT
from test_runner import NODE, check_inverted, make_bag, outputs

from mvg_ros.bag.io import TYPESTORE, read_messages
from mvg_ros.bag.process_run import WorkerEnded, node_groups, run_bag_processes
from mvg_ros.bag.runner import run_bag
from mvg_ros.bag.synth_bag import write_bag
from mvg_ros.errors import BagError, ParameterError

RELAYS = (
    'relay_nodes:InvertNode,relay_nodes:BurstNode,relay_nodes:ShallowEchoNode,'
    'relay_nodes:PidNodeA,relay_nodes:PidNodeB'
)
PID_TOPICS = {'/stereo/pid_a_pid', '/stereo/pid_b_pid'}


def records(path):
    """topic -> [(log time, CDR)] in the order recorded."""
    out = {}
    for m in read_messages(path):
        out.setdefault(m.topic, []).append((m.stamp_ns, bytes(m.data)))
    return out


def test_node_groups_join_nodes_connected_by_a_topic():
    topics = [
        ({'/a', '/diagnostics'}, {'/in'}),  # 0 publishes /a
        ({'/b', '/diagnostics'}, {'/a', '/clock'}),  # 1 reads /a: with 0
        ({'/c', '/diagnostics', '/tf'}, {'/in', '/tf'}),  # 2: only topics every process has of its own
        ({'/d'}, {'/c'}),  # 3 reads /c: with 2
        ({'/e'}, {'/in'}),
    ]
    assert node_groups(topics) == [[0, 1], [2, 3], [4]]
    assert node_groups([({'/a'}, set()), (set(), {'/a'})]) == [[0, 1]]


def test_processes_record_per_topic_what_one_process_records(tmp_path, capsys):
    bag = make_bag(tmp_path / 'in', n=12)
    one = run_bag(bag, tmp_path / 'one' / 'out', RELAYS, progress=False)
    capsys.readouterr()
    split = run_bag_processes(bag, tmp_path / 'split' / 'out', RELAYS, progress=False)
    err = capsys.readouterr().err
    assert 'relay_nodes:BurstNode,relay_nodes:ShallowEchoNode exchange topics: one process for them' in err
    # every topic but the process ids: the one-process run's messages, bytes and log times
    a, b = records(tmp_path / 'one' / 'out'), records(tmp_path / 'split' / 'out')
    assert set(a) == set(b) and PID_TOPICS <= set(a)
    for topic in set(a) - PID_TOPICS:
        assert a[topic] == b[topic], topic
    assert len(b['/stereo/burst_seen']) == 36  # the chain ran in one process, nothing lost
    check_inverted(outputs(tmp_path / 'split' / 'out')['/stereo/inverted'], n=12)
    # the independent nodes ran in processes of their own, each in one process throughout
    pids = {topic: {cdr for _, cdr in b[topic]} for topic in PID_TOPICS}
    assert all(len(p) == 1 for p in pids.values())
    pid_a, pid_b = (
        TYPESTORE.deserialize_cdr(next(iter(pids[t])), 'std_msgs/msg/String').data for t in sorted(PID_TOPICS)
    )
    assert len({pid_a, pid_b, str(os.getpid())}) == 3
    assert len({cdr for _, cdr in a['/stereo/pid_a_pid']}) == 1  # one process: the same pid
    assert split.messages_in == one.messages_in and split.messages_out == one.messages_out
    assert split.silent == [] and split.node_status == {}  # the regrouped attempt's summary only
    assert split.lost == {} and split.unsubscribed == one.unsubscribed and '/other' in one.unsubscribed


def test_two_runs_in_processes_give_byte_identical_bags(tmp_path):
    bag = make_bag(tmp_path / 'in', n=20)
    nodes = 'relay_nodes:InvertNode,relay_nodes:BurstNode,relay_nodes:ShallowEchoNode'
    for name in ('a', 'b'):
        run_bag_processes(bag, tmp_path / name / 'out', nodes, progress=False)
    assert (tmp_path / 'a' / 'out' / 'out.mcap').read_bytes() == (
        tmp_path / 'b' / 'out' / 'out.mcap'
    ).read_bytes()


def test_connected_graph_runs_in_one_process(tmp_path, capsys):
    bag = make_bag(tmp_path / 'in', n=4)
    nodes = 'relay_nodes:BurstNode,relay_nodes:ShallowEchoNode'
    run_bag_processes(bag, tmp_path / 'split' / 'out', nodes, progress=False)
    assert 'exchange topics: one process for them' in capsys.readouterr().err
    run_bag(bag, tmp_path / 'one' / 'out', nodes, progress=False)
    assert (tmp_path / 'split' / 'out' / 'out.mcap').read_bytes() == (
        tmp_path / 'one' / 'out' / 'out.mcap'
    ).read_bytes()


def test_errors_in_a_worker_process(tmp_path):
    bag = make_bag(tmp_path / 'in', n=12)
    # a node's exception in the worker: raised here, the bag keeps what the worker recorded before it
    with pytest.raises(ValueError, match='fail_at=3 reached'):
        run_bag_processes(
            bag,
            tmp_path / 'fail',
            f'relay_nodes:PidNodeA,{NODE}',
            extra_parameters={'fail_at': 3},
            progress=False,
        )
    check_inverted(outputs(tmp_path / 'fail')['/stereo/inverted'], n=2)
    # a worker that dies: its error names it and its exit code; the bag keeps everything (not removed)
    with pytest.raises(WorkerEnded, match=r'the process of relay_nodes:PidNodeA .*exit code 3'):
        run_bag_processes(
            bag,
            tmp_path / 'died',
            f'{NODE},relay_nodes:PidNodeA',
            extra_parameters={'exit_at': 5},
            progress=False,
        )
    got = outputs(tmp_path / 'died')
    assert len(got['/stereo/pid_a_pid']) == 4  # the dead worker's records before it died
    inverted = got['/stereo/inverted']
    assert 4 <= len(inverted) < 12
    check_inverted(inverted, n=len(inverted))


def test_params_warned_once_for_the_whole_graph(tmp_path):
    """A misspelt parameter is warned about once; a key for the node of the other process is not."""
    bag = make_bag(tmp_path / 'in', n=3)
    params = tmp_path / 'p.yaml'
    params.write_text(
        '/**/invert:\n  ros__parameters:\n    offest: 3\n/**/pid_a:\n  ros__parameters:\n    exit_at: 0\n'
    )
    summary = run_bag_processes(
        bag, tmp_path / 'out', f'{NODE},relay_nodes:PidNodeA', params_file=params, progress=False
    )
    assert len(summary.warnings) == 1, summary.warnings
    assert "parameter 'offest' under '/**/invert'" in summary.warnings[0]
    assert "did you mean 'offset'" in summary.warnings[0]


def test_errors_in_a_process(tmp_path):
    bag = make_bag(tmp_path / 'in')
    nodes = f'{NODE},relay_nodes:PidNodeA'
    # a node's exception: raised here, the bag keeps what was recorded before it
    with pytest.raises(ValueError, match='fail_at=3 reached'):
        run_bag_processes(bag, tmp_path / 'fail', nodes, extra_parameters={'fail_at': 3}, progress=False)
    check_inverted(outputs(tmp_path / 'fail')['/stereo/inverted'], n=2)
    # a graph that cannot start: its one-line error, no output
    bad = tmp_path / 'bad.yaml'
    bad.write_text('/**:\n  ros__parameters:\n    offset: not-a-number\n')
    with pytest.raises(ParameterError, match='offset'):
        run_bag_processes(bag, tmp_path / 'new', nodes, params_file=bad, progress=False)
    assert not (tmp_path / 'new').exists()
    # unreadable input: its error naming topic and stamp, no output
    with Rosbag2Writer(tmp_path / 'corrupt', version=Rosbag2Writer.VERSION_LATEST) as writer:
        conn = writer.add_connection('/stereo/left/image_rect', 'sensor_msgs/msg/Image', typestore=TYPESTORE)
        writer.write(conn, 42, b'\x00\x01\x00\x00\x05\x00garbage')
    with pytest.raises(BagError, match=r'/stereo/left/image_rect: message at 42 ns: cannot deserialise'):
        run_bag_processes(tmp_path / 'corrupt', tmp_path / 'out', nodes, progress=False)
    assert not (tmp_path / 'out').exists()


@pytest.mark.parametrize('signum', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_signal_leaves_readable_bag(tmp_path, signum):
    n = 200
    bag = make_bag(tmp_path / 'in', n=n)
    params = tmp_path / 'slow.yaml'
    params.write_text('/**:\n  ros__parameters:\n    delay_s: 0.05\n    announce: true\n')
    out = tmp_path / 'out'
    cmd = python_cmd(
        '-m',
        'mvg_ros.cli',
        'run',
        str(bag),
        '--out',
        str(out),
        '--nodes',
        f'{NODE},relay_nodes:PidNodeA',
        '--processes',
        '--params',
        str(params),
        '--no-progress',
    )
    status, err = signal_after_line(cmd, 'handled 5', signum)
    assert status == 128 + signum, err
    assert 'run INTERRUPTED' in err
    fed = int(err.split('messages_in=')[1].split()[0])
    assert fed >= 12, err  # how far it got: 4 images fed whole (3 messages each) when the 5th was handled
    got = outputs(out)
    inverted = got['/stereo/inverted']
    assert 4 <= len(inverted) < n
    check_inverted(inverted, n=len(inverted))  # every message before the signal is there, intact
    assert not any(p.name.startswith('.') for p in tmp_path.iterdir()), 'partial staging left behind'


def test_stereo_and_odometry_in_processes_record_what_one_process_records(tmp_path):
    """The card graph over a synthetic bag: odom, odom_optimized, clouds, TF as in one process."""
    bag = tmp_path / 'turn'
    write_bag(bag, dataclasses.replace(CONTENT, frames=16), progress=False)
    run_bag(bag, tmp_path / 'one', 'stereo,odometry', progress=False, exclude=['/diagnostics'])
    run_bag_processes(bag, tmp_path / 'split', 'stereo,odometry', progress=False, exclude=['/diagnostics'])
    a, b = records(tmp_path / 'one'), records(tmp_path / 'split')
    assert set(a) == set(b)
    assert {'/stereo/points2', '/stereo/odom', '/stereo/odom_optimized', '/tf', '/tf_static'} <= set(a)
    for topic in a:
        assert a[topic] == b[topic], topic
    assert len(b['/stereo/odom']) == len(b['/stereo/points2']) == 16


def test_prestarted_workers_are_used_or_end():
    """`mvg-ros run --processes` starts its workers before it imports the runner; unused ones end."""
    from mvg_ros.bag import worker_spawn

    worker_spawn.prestart(['odometry', 'nosuch'])  # a name that is no node: left for the run to refuse
    assert len(worker_spawn._spares) == 1
    process, _ = worker_spawn._spares[0]
    worker_spawn.discard_spares()
    assert process.returncode == 0 and worker_spawn._spares == []  # it saw its socket close and ended
