"""The lockstep bag runner over a generated bag, with a trivial node whose outputs are checked."""

import signal

import numpy as np
import pytest
from netns import python_cmd, signal_after_line
from rosbags.rosbag2 import Writer as Rosbag2Writer
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import String

from mvg_ros.bag.io import TYPESTORE, BagWriter, deserialize, read_messages
from mvg_ros.bag.runner import run_bag
from mvg_ros.cli import main as cli_main
from mvg_ros.errors import BagError, ParameterError

WIDTH, HEIGHT = 7, 5  # odd width on purpose
T0_NS = 1_700_000_000_000_000_000
PERIOD_NS = 100_000_000
HEADER_OFFSET_NS = 1234  # header stamps differ from log times, so the two can be told apart
NODE = 'relay_nodes:InvertNode'


def _pixels(i):
    return ((np.arange(HEIGHT * WIDTH) * 7 + 31 * i) % 256).astype(np.uint8).reshape(HEIGHT, WIDTH)


def _stamp_ns(stamp):
    return stamp.sec * 10**9 + stamp.nanosec


def make_bag(path, n=6, topic='/stereo/left/image_rect', storage='mcap'):
    """n mono8 images on ``topic`` + camera_info + an unrelated String topic."""
    with BagWriter(path, storage=storage, keep_partial=False) as writer:
        for i in range(n):
            log_ns = T0_NS + i * PERIOD_NS
            img = Image(height=HEIGHT, width=WIDTH, encoding='mono8', step=WIDTH)
            img.header.stamp.sec, img.header.stamp.nanosec = divmod(log_ns - HEADER_OFFSET_NS, 10**9)
            img.header.frame_id = 'cam_left'
            img.data = _pixels(i).tobytes()
            writer.write(topic, img, log_ns)
            writer.write(
                topic.rsplit('/', 1)[0] + '/camera_info', CameraInfo(width=WIDTH, height=HEIGHT), log_ns
            )
            writer.write('/other', String(data=f'x{i}'), log_ns + 1)
    return path


@pytest.fixture
def bag(tmp_path):
    return make_bag(tmp_path / 'in')


def outputs(path):
    """topic -> list of (log_ns, message)."""
    out = {}
    for m in read_messages(path):
        out.setdefault(m.topic, []).append((m.stamp_ns, deserialize(m.data, m.msgtype)))
    return out


def check_inverted(records, offset=0, n=6):
    assert len(records) == n
    for i, (log_ns, img) in enumerate(records):
        assert log_ns == T0_NS + i * PERIOD_NS  # recorded at the sim time of its input
        assert _stamp_ns(img.header.stamp) == log_ns - HEADER_OFFSET_NS  # header copied from input
        assert img.header.frame_id == 'cam_left'
        assert (img.height, img.width, img.encoding) == (HEIGHT, WIDTH, 'mono8')
        got = np.frombuffer(img.data, np.uint8).reshape(HEIGHT, WIDTH)
        want = ((255 - _pixels(i).astype(int) + offset) % 256).astype(np.uint8)
        np.testing.assert_array_equal(got, want)


def test_output_content_stamps_and_sim_time(bag, tmp_path):
    summary = run_bag(bag, tmp_path / 'out', [NODE], progress=False)
    out = outputs(tmp_path / 'out')
    assert set(out) == {'/stereo/inverted', '/stereo/seen'}
    check_inverted(out['/stereo/inverted'])
    # The node's clock is driven by /clock = the bag log time published before each message.
    for i, (log_ns, header) in enumerate(out['/stereo/seen']):
        assert _stamp_ns(header.stamp) == T0_NS + i * PERIOD_NS == log_ns
    assert summary.messages_in == {'/stereo/left/image_rect': 6, '/stereo/left/camera_info': 6, '/other': 6}
    assert summary.unsubscribed == ['/other', '/stereo/left/camera_info'] and summary.skipped == {}
    assert summary.messages_out == {'/stereo/inverted': 6, '/stereo/seen': 6}
    assert summary.lost == {}
    assert 'messages_in=18 messages_out=12 lost=0' in summary.format()


def test_sqlite3_input_and_output(tmp_path):
    bag = make_bag(tmp_path / 'in', storage='sqlite3')
    run_bag(bag, tmp_path / 'out', NODE, storage='sqlite3', progress=False)
    assert (tmp_path / 'out' / 'out.db3').is_file()
    check_inverted(outputs(tmp_path / 'out')['/stereo/inverted'])


def test_exclude_topic(bag, tmp_path):
    summary = run_bag(bag, tmp_path / 'out', NODE, exclude=['/stereo/seen'], progress=False)
    assert set(outputs(tmp_path / 'out')) == {'/stereo/inverted'}
    assert summary.messages_out == {'/stereo/inverted': 6}


def test_several_messages_per_callback_reach_a_depth_1_subscriber(bag, tmp_path):
    summary = run_bag(
        bag, tmp_path / 'out', 'relay_nodes:BurstNode,relay_nodes:ShallowEchoNode', progress=False
    )
    assert summary.lost == {}
    seen = [(log_ns, h.frame_id) for log_ns, h in outputs(tmp_path / 'out')['/stereo/burst_seen']]
    assert seen == [(T0_NS + i * PERIOD_NS, f'cam_left-{k}') for i in range(6) for k in range(3)]


def test_namespace_and_remaps(tmp_path):
    bag = make_bag(tmp_path / 'in', topic='/cam/left/image_rect')
    run_bag(
        bag,
        tmp_path / 'out',
        NODE,
        namespace='/robot',
        remaps=['left/image_rect:=/cam/left/image_rect', 'inverted:=/results/inverted'],
        progress=False,
    )
    out = outputs(tmp_path / 'out')
    assert set(out) == {'/results/inverted', '/robot/seen'}
    check_inverted(out['/results/inverted'])


def test_params_file_and_extra_parameters(bag, tmp_path):
    params = tmp_path / 'params.yaml'
    params.write_text('/**:\n  ros__parameters:\n    offset: 3\n')
    run_bag(bag, tmp_path / 'a', NODE, params_file=params, progress=False)
    check_inverted(outputs(tmp_path / 'a')['/stereo/inverted'], offset=3)
    run_bag(bag, tmp_path / 'b', NODE, params_file=params, extra_parameters={'offset': 100}, progress=False)
    check_inverted(outputs(tmp_path / 'b')['/stereo/inverted'], offset=100)


def test_two_runs_give_byte_identical_bags(tmp_path):
    bag = make_bag(tmp_path / 'in', n=40)
    run_bag(bag, tmp_path / 'a' / 'out', NODE, progress=False)
    run_bag(bag, tmp_path / 'b' / 'out', NODE, progress=False)
    files_a = sorted(p.name for p in (tmp_path / 'a' / 'out').iterdir())
    assert files_a == sorted(p.name for p in (tmp_path / 'b' / 'out').iterdir())
    assert 'out.mcap' in files_a
    for name in files_a:
        assert (tmp_path / 'a' / 'out' / name).read_bytes() == (tmp_path / 'b' / 'out' / name).read_bytes(), (
            name
        )


def test_concurrent_callbacks_record_what_the_sequential_run_records(tmp_path):
    """A thread per node (default) against one callback at a time: the same bytes.

    The graph has parallel consumers of one input (InvertNode, BurstNode, two SleepNodes) and a
    chain (BurstNode -> ShallowEchoNode, a depth-1 subscriber of three messages per input).
    """
    import relay_nodes

    bag = make_bag(tmp_path / 'in', n=12)
    nodes = ('relay_nodes:InvertNode,relay_nodes:BurstNode,relay_nodes:ShallowEchoNode,'
             'relay_nodes:SleepNodeA,relay_nodes:SleepNodeB')
    overlaps = {}
    for mode in ('sequential', 'concurrent'):
        run_bag(bag, tmp_path / mode / 'out', nodes, progress=False, concurrent=mode == 'concurrent')
        a, b = relay_nodes.SleepNode.intervals['sleep_a'], relay_nodes.SleepNode.intervals['sleep_b']
        assert len(a) == len(b) == 12
        overlaps[mode] = sum(1 for s1, e1 in a for s2, e2 in b if s1 < e2 and s2 < e1)
    assert overlaps == {'sequential': 0, 'concurrent': 12}  # each image's two sleeps ran at once
    out = {mode: (tmp_path / mode / 'out' / 'out.mcap').read_bytes() for mode in overlaps}
    assert out['sequential'] == out['concurrent']
    burst_seen = outputs(tmp_path / 'concurrent' / 'out')['/stereo/burst_seen']
    assert len(burst_seen) == 36  # every burst message reached the depth-1 subscriber


def test_summary_names_inputs_nothing_provides(bag, tmp_path):
    # a wrong remap target: the node's input is neither in the bag nor published by a node
    summary = run_bag(bag, tmp_path / 'out', NODE, remaps=['left/image_rect:=/nowhere'], progress=False)
    assert summary.missing == ['/nowhere']
    assert '/nowhere' in summary.format()
    assert outputs(tmp_path / 'out').get('/stereo/inverted', []) == []


def test_graph_that_cannot_start_leaves_no_output_and_keeps_an_old_one(bag, tmp_path):
    bad = tmp_path / 'bad.yaml'
    bad.write_text('/**:\n  ros__parameters:\n    offset: not-a-number\n')
    with pytest.raises(ParameterError):
        run_bag(bag, tmp_path / 'new', NODE, params_file=bad, progress=False)
    assert not (tmp_path / 'new').exists()
    run_bag(bag, tmp_path / 'old', NODE, progress=False)
    before = {p.name: p.read_bytes() for p in (tmp_path / 'old').iterdir()}
    with pytest.raises(ParameterError):
        run_bag(bag, tmp_path / 'old', NODE, params_file=bad, progress=False, overwrite=True)
    assert {p.name: p.read_bytes() for p in (tmp_path / 'old').iterdir()} == before


def test_error_paths(bag, tmp_path):
    with pytest.raises(BagError, match='no such bag'):
        run_bag(tmp_path / 'missing', tmp_path / 'o1', NODE, progress=False)
    with pytest.raises(ParameterError, match="unknown node 'nosuch'"):
        run_bag(bag, tmp_path / 'o2', 'nosuch', progress=False)
    with pytest.raises(ParameterError, match='cannot load relay_nodes:Nope'):
        run_bag(bag, tmp_path / 'o3', 'relay_nodes:Nope', progress=False)
    with pytest.raises(ParameterError, match="--remap 'inverted': expected from:=to"):
        run_bag(bag, tmp_path / 'o4', NODE, remaps=['inverted'], progress=False)
    with pytest.raises(ParameterError, match='--params .*nofile.yaml: no such file'):
        run_bag(bag, tmp_path / 'o5', NODE, params_file=tmp_path / 'nofile.yaml', progress=False)
    (tmp_path / 'exists').mkdir()
    with pytest.raises(BagError, match='exists already'):
        run_bag(bag, tmp_path / 'exists', NODE, progress=False)


def test_cli_errors_are_one_line(bag, tmp_path, capsys):
    assert cli_main(['run', str(tmp_path / 'missing'), '--out', str(tmp_path / 'o')]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count('\n') == 0 and 'no such bag' in err
    assert cli_main(['run', str(bag), '--out', str(tmp_path / 'o'), '--nodes', 'nosuch']) == 1
    err = capsys.readouterr().err.strip()
    assert err.count('\n') == 0 and "unknown node 'nosuch'" in err


def test_cli_run_prints_summary(bag, tmp_path, capsys):
    assert cli_main(['run', str(bag), '--out', str(tmp_path / 'o'), '--nodes', NODE, '--no-progress']) == 0
    assert 'messages_in=18 messages_out=12 lost=0' in capsys.readouterr().out
    check_inverted(outputs(tmp_path / 'o')['/stereo/inverted'])


@pytest.mark.parametrize('signum', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_signal_leaves_readable_bag(tmp_path, signum):
    n = 200
    bag = make_bag(tmp_path / 'in', n=n)
    params = tmp_path / 'slow.yaml'
    params.write_text('/**:\n  ros__parameters:\n    delay_s: 0.05\n    announce: true\n')
    out = tmp_path / 'out'
    cmd = python_cmd('-m', 'mvg_ros.cli', 'run', str(bag), '--out', str(out), '--nodes', NODE)
    # wait until the node has handled a few images
    status, err = signal_after_line([*cmd, '--params', str(params), '--no-progress'], 'handled 5', signum)
    assert status == 128 + signum, err  # 130 for SIGINT, 143 for SIGTERM
    assert 'interrupted' in err
    assert 'run INTERRUPTED' in err and 'messages_in=' in err  # the summary, even with --no-progress
    records = outputs(out)['/stereo/inverted']
    assert 4 <= len(records) < n  # the 5th may still be in flight when the signal lands
    check_inverted(records, n=len(records))  # every message before the signal is there, intact
    assert not any(p.name.startswith('.') for p in tmp_path.iterdir()), 'partial staging left behind'


def test_corrupted_message_names_topic(tmp_path):
    # rosbags' own writer: BagWriter refuses to store bytes that do not decode.
    with Rosbag2Writer(tmp_path / 'in', version=Rosbag2Writer.VERSION_LATEST) as writer:
        conn = writer.add_connection('/stereo/left/image_rect', 'sensor_msgs/msg/Image', typestore=TYPESTORE)
        writer.write(conn, 42, b'\x00\x01\x00\x00\x05\x00garbage')
    with pytest.raises(
        BagError, match=r'/stereo/left/image_rect: message at 42 ns: cannot deserialise 13 bytes'
    ):
        run_bag(tmp_path / 'in', tmp_path / 'out', NODE, progress=False)
    assert not (tmp_path / 'out').exists()  # unreadable input: no output bag


def test_node_error_keeps_what_was_recorded(bag, tmp_path):
    with pytest.raises(ValueError, match='fail_at=3 reached'):
        run_bag(bag, tmp_path / 'out', NODE, extra_parameters={'fail_at': 3}, progress=False)
    check_inverted(outputs(tmp_path / 'out')['/stereo/inverted'], n=2)


def test_up_rejects_unknown_node_before_starting(tmp_path, capsys):
    assert cli_main(['up', '--nodes', 'nosuch']) == 1
    err = capsys.readouterr().err.strip()
    assert err.count('\n') == 0 and "unknown node 'nosuch'" in err
    assert cli_main(['up', '--nodes', NODE, '--params', str(tmp_path / 'none.yaml')]) == 1
    assert 'none.yaml: no such file' in capsys.readouterr().err


def test_nodes_by_short_or_console_script_name(tmp_path):
    """`--nodes disparity_node` runs the same node as `--nodes disparity`: identical output messages."""
    from mvg_ros.bag.synth_bag import write_bag
    from mvg_ros.core.synth import SynthConfig
    from mvg_ros.ros import registry

    for script, short in registry.SCRIPTS.items():
        assert registry.resolve(script) == registry.resolve(short) == registry.NODES[short]
    bag = tmp_path / 'synth'
    write_bag(bag, SynthConfig(frames=2, width=160, height=120, seed=1), progress=False)
    outs = {}
    for name in ('disparity', 'disparity_node'):
        out = tmp_path / name
        summary = run_bag(bag, out, name, exclude=['/diagnostics'], progress=False)
        assert summary.nodes == [name] and summary.messages_out['/stereo/disparity'] == 2
        outs[name] = [(m.topic, m.stamp_ns, m.data) for m in read_messages(out)]
    assert outs['disparity'] == outs['disparity_node']


def test_odometry_node_names_resolve_to_one_class():
    """`odometry` and `stereo_odometry_node` load the same class (or fail alike while it is absent)."""
    from mvg_ros.ros.registry import NODES, load_node_class

    assert NODES['odometry'] == 'mvg_ros.ros.odometry_node:StereoOdometryNode'
    results = []
    for name in ('odometry', 'stereo_odometry_node'):
        try:
            results.append(load_node_class(name))
        except ParameterError as exc:
            assert f"node {name!r}: cannot load mvg_ros.ros.odometry_node:StereoOdometryNode" in str(exc)
            results.append('missing')
    assert results[0] == results[1]


@pytest.mark.parametrize(
    'nodes, first, again',
    [
        ('stereo,stereo_node', 'stereo', 'stereo_node'),
        ('disparity_node,point_cloud,disparity', 'disparity_node', 'disparity'),
        (f'{NODE},{NODE}', NODE, NODE),
        ('point_cloud,mvg_ros.ros.point_cloud_node:PointCloudNode', 'point_cloud',
         'mvg_ros.ros.point_cloud_node:PointCloudNode'),
    ],
)  # fmt: skip
def test_node_named_twice_is_refused_in_one_line(bag, tmp_path, capsys, nodes, first, again):
    for cmd in (['run', str(bag), '--out', str(tmp_path / 'o')], ['up']):
        assert cli_main([*cmd, '--nodes', nodes]) == 1
        err = capsys.readouterr().err.strip()
        assert err.count('\n') == 0, err
        assert f'{again!r} names the same node as {first!r}' in err and 'give each node once' in err
    assert not (tmp_path / 'o').exists()
