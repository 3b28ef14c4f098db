"""Time synchronisers: message_filters semantics, counters, offsets and explanations (pure)."""

from __future__ import annotations

import random

import pytest

from mvg_ros.errors import ParameterError
from mvg_ros.ros.sync import (
    ApproximateEpsilonSync,
    ApproximateTimeSync,
    ExactTimeSync,
    make_sync,
)

S = 1_000_000_000  # 1 s in ns
MS = 1_000_000


def feed(sync, arrivals):
    """arrivals: [(input index, stamp_ns)]; items are (index, stamp) so outputs name their source."""
    out = []
    for index, stamp in arrivals:
        out += sync.add(index, stamp, (index, stamp))
    return [tuple(item[1] for item in group) for group in out]


def check_balance(sync):
    """Every message is matched, dropped, unmatched or still pending."""
    for i in range(len(sync.names)):
        assert sync.received[i] == (
            sync.matched + sync.dropped_per_input[i] + sync.unmatched_per_input[i] + sync.pending_per_input[i]
        ), i


# --------------------------------------------------------------------------- exact time
def test_exact_matches_equal_stamps_in_any_arrival_order():
    sync = ExactTimeSync(['a', 'b', 'c'], queue_size=10)
    arrivals = [(0, 1), (2, 1), (1, 2), (1, 1), (0, 2), (2, 3), (2, 2), (0, 3), (1, 3)]
    assert feed(sync, arrivals) == [(1, 1, 1), (2, 2, 2), (3, 3, 3)]
    assert sync.matched == 3 and sync.dropped == 0 and sync.unmatched == 0
    check_balance(sync)


def test_exact_discards_older_incomplete_stamps_after_a_match():
    sync = ExactTimeSync(['a', 'b'], queue_size=10)
    # a@1 never gets a partner; a match at 2 makes it hopeless
    assert feed(sync, [(0, 1), (0, 2), (1, 2), (1, 5)]) == [(2, 2)]
    assert sync.unmatched_per_input == [1, 0]
    assert sync.pending_per_input == [0, 1]
    check_balance(sync)


def test_exact_queue_overflow_drops_oldest_stamp():
    sync = ExactTimeSync(['a', 'b'], queue_size=2)
    # a third pending stamp on queue 2 drops stamp 1 (a@1); b@1 then opens stamp 1 again as the
    # oldest of three and is dropped too; the match at 3 discards the hopeless a@2
    assert feed(sync, [(0, 1), (0, 2), (0, 3), (1, 1), (1, 3)]) == [(3, 3)]
    assert sync.dropped_per_input == [1, 1]
    assert sync.unmatched_per_input == [1, 0]
    check_balance(sync)


def test_exact_never_matches_offset_stamps_and_explains_why():
    sync = ExactTimeSync(['left/image_rect', 'right/image_rect'], queue_size=5)
    rng = random.Random(1)
    for k in range(40):
        t = k * 100 * MS
        sync.add(0, t, None)
        sync.add(1, t + 3 * MS + rng.randint(-400_000, 400_000), None)
    assert sync.matched == 0
    assert sync.dropped == 75  # 80 distinct stamps, none complete, 5 may wait
    offsets = sync.offsets_ns(1)
    assert len(offsets) == 40
    assert all(2_600_000 <= o <= 3_400_000 for o in offsets)
    text = sync.explain()
    assert text.startswith('left/image_rect and right/image_rect stamps differ by 3.0 ms on average')
    assert 'exact sync needs equal stamps: set approximate_sync:=true and ' in text
    assert 'approximate_sync_tolerance_seconds >= 0.004' in text
    check_balance(sync)


def test_explain_names_a_silent_input():
    sync = ExactTimeSync(['left/image_rect', 'right/image_rect', 'left/camera_info'], queue_size=5)
    sync.add(0, 1, None)
    sync.add(1, 1, None)
    text = sync.explain()
    assert text.startswith('no message yet on left/camera_info (received: left/image_rect 1, right/')
    assert 'left/camera_info 0)' in text
    assert 'QoS' in text


def test_explain_when_syncing():
    sync = ExactTimeSync(['a', 'b'], queue_size=5)
    feed(sync, [(0, 1), (1, 1)])
    assert sync.explain() == 'synchronising: 1 sets matched (exact time); received: a 1, b 1'


# --------------------------------------------------------------------------- approximate time
# Cases of message_filters' own ApproximateTime tests (ros2/message_filters
# test/test_approximate_time_policy.cpp): (arrivals, queue size, expected sets), stamps in seconds.
MF_CASES = {
    'exact_match': ([(0, 0), (1, 0), (0, 3), (1, 3), (0, 6), (1, 6)], 10, [(0, 0), (3, 3), (6, 6)]),
    'perfect_match': ([(0, 0), (1, 1), (0, 3), (1, 4), (0, 6), (1, 7)], 10, [(0, 1), (3, 4)]),
    'imperfect_match': ([(0, 0), (1, 1), (0, 2), (0, 3), (1, 5), (0, 6), (1, 7)], 10, [(0, 1), (6, 5)]),
    'acceleration': ([(0, 0), (1, 7), (0, 12), (1, 15), (0, 17), (1, 18)], 10, [(12, 7), (17, 18)]),
    'dropped_q1': (
        [(0, 0), (1, 1), (1, 3), (0, 4), (1, 7), (0, 8), (0, 10), (1, 11), (0, 13), (1, 14)], 1,
        [(4, 3), (10, 11)],
    ),
    'dropped_q2': (
        [(0, 0), (1, 1), (1, 3), (0, 4), (1, 7), (0, 8), (0, 10), (1, 11), (0, 13), (1, 14)], 2,
        [(0, 1), (4, 3), (8, 7), (10, 11)],
    ),
    'long_queue': (
        [(0, k) for k in range(9)] + [(1, 3), (0, 9), (0, 10), (0, 11), (0, 12), (1, 10), (0, 13)], 5,
        [(10, 10)],
    ),
    'double_publish': ([(0, 0), (1, 1), (1, 3), (0, 3)], 10, [(0, 1), (3, 3)]),
    'four_topics': (
        [(0, 0), (1, 1), (2, 2), (3, 3), (0, 5), (3, 5), (1, 6), (2, 6), (0, 8), (1, 9), (2, 10), (3, 11),
         (0, 10), (0, 13), (1, 14)], 10,
        [(0, 1, 2, 3), (5, 6, 6, 5), (10, 9, 10, 11)],
    ),
    'early_publish': ([(0, 0), (1, 1), (2, 2), (3, 3), (0, 7)], 10, [(0, 1, 2, 3)]),
}


@pytest.mark.parametrize('case', sorted(MF_CASES))
def test_approximate_matches_message_filters_cases(case):
    arrivals, queue_size, expected = MF_CASES[case]
    n = max(i for i, _ in arrivals) + 1
    sync = ApproximateTimeSync([f't{i}' for i in range(n)], queue_size=queue_size)
    got = feed(sync, [(i, s * S) for i, s in arrivals])
    assert got == [tuple(s * S for s in group) for group in expected]
    check_balance(sync)


def test_approximate_drops_counted_on_small_queue():
    arrivals, _, _ = MF_CASES['dropped_q1']
    sync = ApproximateTimeSync(['a', 'b'], queue_size=1)
    feed(sync, [(i, s * S) for i, s in arrivals])
    assert sync.matched == 2
    assert sync.dropped > 0
    check_balance(sync)


def test_approximate_max_interval_bounds_the_spread():
    # stamps 40 ms apart never form a set when the max interval is 30 ms, always when it is 50 ms
    arrivals = [(0, k * 100 * MS) for k in range(10)] + [(1, k * 100 * MS + 40 * MS) for k in range(10)]
    arrivals.sort(key=lambda a: a[1])
    tight = ApproximateTimeSync(['a', 'b'], queue_size=5, max_interval_ns=30 * MS)
    assert feed(tight, arrivals) == []
    assert 'more than the max interval 30 ms' in tight.explain()
    check_balance(tight)
    loose = ApproximateTimeSync(['a', 'b'], queue_size=5, max_interval_ns=50 * MS)
    got = feed(loose, arrivals)
    assert got == [(k * 100 * MS, k * 100 * MS + 40 * MS) for k in range(9)]
    assert max(loose.recent_spread_ns) == 40 * MS
    check_balance(loose)


def test_approximate_handles_reordered_arrivals():
    # across inputs: right images (+2 ms) arrive 250 ms (2.5 frames) after the left ones
    stamps = [(0, k * 100 * MS) for k in range(20)] + [(1, k * 100 * MS + 2 * MS) for k in range(20)]
    order = sorted(stamps, key=lambda a: a[1] + (250 * MS if a[0] == 1 else 0))
    sync = ApproximateTimeSync(['left', 'right'], queue_size=5)
    got = feed(sync, order)
    assert got == [(k * 100 * MS, k * 100 * MS + 2 * MS) for k in range(19)]  # the last waits for frame 20
    assert sync.dropped == 0 and sync.unmatched == 0
    check_balance(sync)
    # within one input: left@0 arrives after left@100 while both still wait for partners
    sync = ApproximateTimeSync(['left', 'right'], queue_size=5)
    got = feed(sync, [(0, 100 * MS), (0, 0), (1, 2 * MS), (1, 102 * MS), (0, 200 * MS), (1, 202 * MS)])
    assert got == [(0, 2 * MS), (100 * MS, 102 * MS)]
    check_balance(sync)


def test_approximate_late_message_is_unmatched():
    sync = ApproximateTimeSync(['a', 'b'], queue_size=10)
    assert feed(sync, [(0, 10), (1, 10), (0, 20), (1, 20), (0, 30)]) == [(10, 10), (20, 20)]
    assert sync.matched == 2
    before = sync.unmatched_per_input[1]
    feed(sync, [(1, 5)])  # older than b's last emitted message
    assert sync.unmatched_per_input[1] == before + 1
    check_balance(sync)


def test_approximate_random_streams_keep_the_balance():
    rng = random.Random(7)
    sync = ApproximateTimeSync(['a', 'b', 'c'], queue_size=4)
    arrivals = [(i, k * 33 * MS + rng.randint(-5 * MS, 5 * MS)) for k in range(200) for i in range(3)]
    arrivals = [arrivals[j] for j in sorted(range(len(arrivals)), key=lambda j: j + rng.random() * 4)]
    got = feed(sync, arrivals)
    assert len(got) > 150
    for group in got:
        assert max(group) - min(group) <= 10 * MS  # a set never mixes two frames 33 ms apart
    check_balance(sync)


# --------------------------------------------------------------------------- epsilon (tolerance)
def test_epsilon_tolerance_bounds():
    arrivals = []
    for k in range(10):
        arrivals += [(0, k * 100 * MS), (1, k * 100 * MS + 3 * MS)]
    inside = ApproximateEpsilonSync(['left', 'right'], queue_size=5, epsilon_ns=3 * MS)  # boundary: <=
    assert feed(inside, arrivals) == [(k * 100 * MS, k * 100 * MS + 3 * MS) for k in range(10)]
    outside = ApproximateEpsilonSync(['left', 'right'], queue_size=5, epsilon_ns=2 * MS)
    assert feed(outside, arrivals) == []
    # each head is discarded in turn: every left, and every right but the last (still pending)
    assert outside.unmatched_per_input == [10, 9]
    assert outside.pending_per_input == [0, 1]
    text = outside.explain()
    assert 'left and right stamps differ by 3.0 ms on average' in text
    assert 'more than the tolerance approximate_sync_tolerance_seconds=0.002' in text
    assert 'set approximate_sync_tolerance_seconds >= 0.004' in text
    check_balance(outside)


def test_epsilon_reordering_and_overflow():
    sync = ApproximateEpsilonSync(['a', 'b'], queue_size=3, epsilon_ns=1 * MS)
    # b's messages arrive late and in reverse order within the queue
    got = feed(sync, [(0, 10 * MS), (0, 20 * MS), (1, 20 * MS), (1, 10 * MS)])
    assert got == [(20 * MS, 20 * MS)]  # a@10 met no partner while b@20 was the head; b@10 came late
    assert sync.unmatched_per_input == [1, 0]
    # overflow: 5 more on a with none on b keeps only the newest 3
    feed(sync, [(0, k * 100 * MS) for k in range(1, 6)])
    assert sync.dropped_per_input == [2, 0]
    assert sync.pending_per_input == [3, 0]
    assert sync.unmatched_per_input == [1, 1]  # b@10 met a@100 at the heads and was discarded
    check_balance(sync)


# --------------------------------------------------------------------------- factory and errors
def test_make_sync_picks_the_stereo_image_proc_policy():
    assert type(make_sync(['a', 'b'], 5, False, 0.1)) is ExactTimeSync
    assert type(make_sync(['a', 'b'], 5, True, 0.0)) is ApproximateTimeSync
    eps = make_sync(['a', 'b'], 5, True, 0.004)
    assert type(eps) is ApproximateEpsilonSync and eps.epsilon_ns == 4 * MS
    with pytest.raises(ParameterError, match='tolerance_seconds -1.0 must be finite and >= 0'):
        make_sync(['a', 'b'], 5, True, -1.0)
    with pytest.raises(ParameterError, match='queue_size 0 must be >= 1'):
        make_sync(['a', 'b'], 0, False, 0.0)
    with pytest.raises(ParameterError, match='at least 2 inputs'):
        make_sync(['a'], 5, False, 0.0)
    with pytest.raises(ParameterError, match='input index 2 out of range 0..1'):
        ExactTimeSync(['a', 'b'], 5).add(2, 0, None)


def test_queue_overflow_is_explained():
    sync = ApproximateTimeSync(['left/image_rect', 'left/camera_info'], queue_size=2)
    feed(sync, [(0, k * 100 * MS) for k in range(6)] + [(1, 0)])
    assert 'left/image_rect dropped 4 messages from a full queue (queue_size=2)' in sync.explain()
    assert 'raise queue_size' in sync.explain()


# --------------------------------------------------------------------------- rclpy glue
def test_synced_subscriber_glue():
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from sensor_msgs.msg import CameraInfo, Image
    from std_msgs.msg import String

    from mvg_ros.ros.sync import SyncedSubscriber

    ctx = Context()
    rclpy.init(context=ctx)
    try:
        node = Node('sync_glue', context=ctx)
        got = []
        synced = SyncedSubscriber(
            node, [('left/image', Image), ('left/info', CameraInfo)], 10, 5, False, 0.0,
            lambda img, info: got.append((img.header.frame_id, info.header.frame_id, img.header.stamp.sec)),
        )
        assert type(synced.sync) is ExactTimeSync
        pub_img = node.create_publisher(Image, 'left/image', 10)
        pub_info = node.create_publisher(CameraInfo, 'left/info', 10)
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(node)
        for sec in (1, 2, 3):
            img, info = Image(), CameraInfo()
            img.header.stamp.sec = info.header.stamp.sec = sec
            img.header.frame_id, info.header.frame_id = 'img', 'info'
            pub_img.publish(img)
            pub_info.publish(info)
        for _ in range(200):  # bounded spin until the three sets arrive (no timing assertion)
            if len(got) == 3:
                break
            executor.spin_once(timeout_sec=0.05)
        assert got == [('img', 'info', 1), ('img', 'info', 2), ('img', 'info', 3)]
        assert synced.sync.matched == 3
        synced.destroy()
        assert node.get_subscriptions_info_by_topic('/left/image') == []
        with pytest.raises(ParameterError, match='chatter: String has no header stamp'):
            SyncedSubscriber(node, [('chatter', String), ('left/info', CameraInfo)], 10, 5, False, 0.0, print)
        executor.shutdown()
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
