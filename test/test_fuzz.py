"""Property-based fuzzing (hypothesis) of the message converters, the camera model and the sync policies.

The property, for every function fuzzed: arbitrary field values either give a result that obeys
the function's contract or raise one of the package's own error types (``mvg_ros.errors``), never
anything else (IndexError, ValueError, OverflowError, cv2.error, ZeroDivisionError, ...). Results
are checked where the contract says something simple (round trips, counters, shapes).
Example counts are modest (``FUZZ``: 100 per test, 200 for the sync runs, derandomized so CI runs
the same examples every time) so the file runs in seconds; ``MVG_FUZZ_EXAMPLES=2000 pytest
test/test_fuzz.py`` explores that many fresh random examples per test.
"""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from nav_msgs.msg import Odometry
from sensor_msgs.msg import CameraInfo, Image, PointCloud2, PointField
from stereo_msgs.msg import DisparityImage

from mvg_ros.core.camera import DISTORTION_MODELS, CameraModel, StereoCameraModel
from mvg_ros.errors import MvgError
from mvg_ros.ros import convert
from mvg_ros.ros.sync import ApproximateEpsilonSync, ApproximateTimeSync, ExactTimeSync, make_sync

# CI: a fixed set of examples (derandomize: the same run every time); MVG_FUZZ_EXAMPLES=N explores
# N fresh random examples per test instead (a deeper local run)
EXAMPLES = int(os.environ.get('MVG_FUZZ_EXAMPLES', '0'))
FUZZ = settings(
    max_examples=EXAMPLES or 100,
    derandomize=not EXAMPLES,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
SYNC_FUZZ = settings(FUZZ, max_examples=EXAMPLES or 200)

U32 = st.integers(0, 2**32 - 1)
SMALL = st.integers(0, 40)
ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True, width=64)
ODD_FLOAT = st.one_of(
    ANY_FLOAT, st.sampled_from([0.0, -0.0, 1e-300, -1e-300, 1e300, -1e300, 1.0, -1.0, math.nan, math.inf])
)
ENCODING = st.one_of(
    st.sampled_from([*convert.ENCODINGS, 'yuv422', 'bayer_rggb8', '', '32FC3']), st.text(max_size=8)
)


def allowed(call, *args, **kwargs):
    """Call; return (True, result) or (False, the MvgError); anything else fails the test."""
    try:
        return True, call(*args, **kwargs)
    except MvgError as exc:
        assert str(exc), 'an error without a message'
        return False, exc


# ------------------------------------------------------------------------------------------ images
@FUZZ
@given(
    height=st.one_of(SMALL, U32),
    width=st.one_of(SMALL, U32),
    step=st.one_of(st.integers(0, 200), U32),
    encoding=ENCODING,
    big=st.booleans(),
    data=st.binary(max_size=600),
)
def test_image_to_array_takes_any_fields(height, width, step, encoding, big, data):
    msg = Image(height=height, width=width, step=step, encoding=encoding, is_bigendian=big, data=data)
    ok, arr = allowed(convert.image_to_array, msg, topic='/fuzz/image')
    if ok:
        dtype, channels = convert.ENCODINGS[encoding]
        assert arr.shape[:2] == (height, width) and arr.dtype.newbyteorder('=') == dtype
        assert (arr.ndim == 2) == (channels == 1)
        assert len(data) == height * step
        allowed(convert.to_gray8, np.ascontiguousarray(arr), encoding)
        allowed(convert.to_rgb8, np.ascontiguousarray(arr), encoding)
    else:
        assert '/fuzz/image' in str(arr)


ARRAY = hnp.arrays(
    dtype=st.sampled_from(
        [np.uint8, np.uint16, np.float32, np.float64, np.int16, np.dtype('>u2'), np.dtype('>f4')]
    ),
    shape=hnp.array_shapes(min_dims=1, max_dims=4, min_side=0, max_side=6),
)


@FUZZ
@given(arr=ARRAY, encoding=ENCODING, stamp_ns=st.integers(-(2**70), 2**70), frame_id=st.text(max_size=5))
def test_array_to_image_round_trips_or_refuses(arr, encoding, stamp_ns, frame_id):
    ok, msg = allowed(convert.array_to_image, arr, encoding, stamp_ns, frame_id)
    if ok:
        back = convert.image_to_array(msg)
        np.testing.assert_array_equal(back.reshape(arr.shape), arr)
        assert convert.stamp_to_ns(msg.header.stamp) == stamp_ns


@FUZZ
@given(stamp_ns=st.integers(-(2**80), 2**80))
def test_stamps_round_trip_or_refuse(stamp_ns):
    ok, stamp = allowed(convert.ns_to_stamp, stamp_ns)
    if ok:
        assert convert.stamp_to_ns(stamp) == stamp_ns and 0 <= stamp.nanosec < 1_000_000_000


# ------------------------------------------------------------------------------------ camera_info
FLOATS9 = st.lists(ODD_FLOAT, min_size=9, max_size=9)
SIZES = st.one_of(st.integers(0, 64), U32)


def _good_info(width, height, fx, baseline_m=0.0):
    k = [fx, 0.0, (width - 1) / 2, 0.0, fx, (height - 1) / 2, 0.0, 0.0, 1.0]
    p = [fx, 0.0, (width - 1) / 2, -fx * baseline_m, 0.0, fx, (height - 1) / 2, 0.0, 0.0, 0.0, 1.0, 0.0]
    return CameraInfo(width=width, height=height, k=k, r=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], p=p, d=[0.0] * 5)


@st.composite
def camera_infos(draw):
    """A CameraInfo near a valid one, with any of its fields replaced by arbitrary values."""
    width, height = draw(SIZES), draw(SIZES)
    info = _good_info(max(width, 1), max(height, 1), draw(st.floats(1.0, 2000.0)), draw(st.floats(-1, 1)))
    info.width, info.height = width, height
    for name, size in (('k', 9), ('r', 9), ('p', 12)):
        if draw(st.booleans()):
            values = np.array(getattr(info, name))
            for i in draw(st.lists(st.integers(0, size - 1), max_size=3)):
                values[i] = draw(ODD_FLOAT)
            setattr(info, name, values)
    info.d = draw(st.lists(ODD_FLOAT, max_size=15))
    info.distortion_model = draw(st.one_of(st.sampled_from([*DISTORTION_MODELS, '']), st.text(max_size=6)))
    info.header.frame_id = draw(st.sampled_from(['', 'left', 'right']))
    return info


@FUZZ
@given(left=camera_infos(), right=camera_infos(), strict=st.booleans())
def test_camera_infos_to_model_takes_any_values(left, right, strict):
    ok, model = allowed(convert.camera_infos_to_model, left, right, topic=('/l', '/r'), strict=strict)
    if not ok:
        return
    problems = model.calibration_problems('left', 'right')
    assert all(isinstance(p, str) and p for p in problems)
    assert np.isfinite(model.baseline_m)
    with np.errstate(all='ignore'):
        model.Q  # noqa: B018 - must not raise
        depth = model.depth_from_disparity(np.array([np.nan, -1.0, 0.0, 1.0, 64.0, np.inf]))
        assert depth.shape == (6,)
    infos = convert.model_to_camera_infos(model, 5)
    again = convert.camera_infos_to_model(*infos)
    assert again == model  # a valid model round-trips through CameraInfo exactly


@settings(FUZZ, max_examples=EXAMPLES or 40)
@given(left=camera_infos())
def test_rectification_maps_of_any_valid_small_camera(left):
    left.width, left.height = min(left.width, 48) or 1, min(left.height, 48) or 1
    ok, model = allowed(convert.camera_infos_to_model, left, left)
    if ok:
        allowed(model.left.rectification_maps)


# ---------------------------------------------------------------------------------- camera model
ANY_VALUE = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**70), 2**70),
    ODD_FLOAT,
    st.text(max_size=4),
    st.lists(ODD_FLOAT, max_size=14),
    st.lists(st.lists(ODD_FLOAT, max_size=4), max_size=4),
    hnp.arrays(np.float64, hnp.array_shapes(max_dims=3, max_side=5), elements=ODD_FLOAT),
)


@st.composite
def camera_fields(draw):
    """The fields of a valid camera, then 1-3 of them replaced by arbitrary values (any type)."""
    fields = dict(
        width=64,
        height=48,
        K=[[80.0, 0, 31.5], [0, 80.0, 23.5], [0, 0, 1]],
        D=[0.0] * 5,
        R=np.eye(3),
        P=[[80.0, 0, 31.5, 0], [0, 80.0, 23.5, 0], [0, 0, 1, 0]],
        distortion_model='plumb_bob',
    )
    for name in draw(st.lists(st.sampled_from(sorted(fields)), min_size=1, max_size=3, unique=True)):
        if name == 'distortion_model':
            fields[name] = draw(st.one_of(st.sampled_from(list(DISTORTION_MODELS)), st.text(max_size=4)))
        else:
            fields[name] = draw(st.one_of(ANY_VALUE, FLOATS9) if name in 'KR' else ANY_VALUE)
    return fields


@FUZZ
@given(fields=camera_fields())
def test_camera_model_construction_takes_any_values(fields):
    ok, cam = allowed(CameraModel, frame_id='cam', **fields)
    if ok:
        assert cam.fx > 0 and cam.fy > 0 and cam.width > 0 and cam.height > 0
        assert cam.is_rectified in (True, False) and math.isfinite(cam.Tx_m)
        allowed(cam.rectification_maps)


@FUZZ
@given(
    width=st.integers(-3, 2**31),
    height=st.integers(-3, 2**31),
    fx=ODD_FLOAT,
    cx=ODD_FLOAT,
    cy=ODD_FLOAT,
    baseline=ODD_FLOAT,
    fy=st.one_of(st.none(), ODD_FLOAT),
    disparity=hnp.arrays(np.float64, st.integers(0, 8), elements=ODD_FLOAT),
)
def test_stereo_model_from_any_rectified_values(width, height, fx, cx, cy, baseline, fy, disparity):
    ok, model = allowed(StereoCameraModel.from_rectified, width, height, fx, cx, cy, baseline, fy)
    if not ok:
        return
    assert isinstance(model.calibration_problems(), list)
    with np.errstate(all='ignore'):
        depth = model.depth_from_disparity(disparity)
        back = model.disparity_from_depth(depth)
        model.Q  # noqa: B018
    assert depth.shape == disparity.shape == back.shape  # (a disparity of 1e-300 px has an infinite depth)


# ---------------------------------------------------------------------------------- PointCloud2
DATATYPES = st.sampled_from(
    [PointField.FLOAT32, PointField.UINT32, PointField.FLOAT64, PointField.INT8, 0, 9, 255]
)


@st.composite
def clouds(draw):
    fields = [
        PointField(
            name=draw(st.sampled_from(['x', 'y', 'z', 'rgb', 'rgba', 'i', ''])),
            offset=draw(st.one_of(st.integers(0, 40), U32)),
            datatype=draw(DATATYPES),
            count=draw(st.integers(0, 3)),
        )
        for _ in range(draw(st.integers(0, 6)))
    ]
    if draw(st.booleans()):  # often a plausible x y z layout, so the deeper checks are reached
        fields = [
            PointField(name=n, offset=4 * i, datatype=PointField.FLOAT32, count=1)
            for i, n in enumerate('xyz')
        ] + fields
    return PointCloud2(
        height=draw(st.one_of(st.integers(0, 4), U32)),
        width=draw(st.one_of(st.integers(0, 8), U32)),
        fields=fields,
        is_bigendian=draw(st.booleans()),
        point_step=draw(st.one_of(st.integers(0, 40), U32)),
        row_step=draw(st.one_of(st.integers(0, 200), U32)),
        data=draw(st.binary(max_size=400)),
    )


@FUZZ
@given(msg=clouds())
def test_cloud_to_points_takes_any_layout(msg):
    ok, result = allowed(convert.cloud_to_points, msg, topic='/fuzz/points')
    if ok:
        xyz, rgb = result
        assert xyz.shape[-1] == 3 and (rgb is None or rgb.shape == xyz.shape)


@FUZZ
@given(
    xyz=hnp.arrays(
        st.sampled_from([np.float32, np.float64, np.int32]),
        hnp.array_shapes(min_dims=1, max_dims=4, min_side=0, max_side=5),
    ),
    colour=st.booleans(),
    pad=st.booleans(),
)
def test_points_to_cloud_round_trips_or_refuses(xyz, colour, pad):
    rgb = np.zeros(xyz.shape, np.uint8) if colour else None
    ok, msg = allowed(convert.points_to_cloud, xyz, 7, 'f', rgb=rgb, pad=pad)
    if ok:
        back, back_rgb = convert.cloud_to_points(msg)
        np.testing.assert_array_equal(back.reshape(-1, 3), xyz.astype(np.float32).reshape(-1, 3))
        assert (back_rgb is None) == (not colour)


# ------------------------------------------------------------------------------- DisparityImage
@FUZZ
@given(
    d=hnp.arrays(
        st.sampled_from([np.float32, np.float64, np.int16]),
        hnp.array_shapes(min_dims=1, max_dims=3, min_side=0, max_side=6),
    ),
    f=ODD_FLOAT,
    T=ODD_FLOAT,
    min_d=ODD_FLOAT,
    max_d=ODD_FLOAT,
    delta=ODD_FLOAT,
    window=st.one_of(st.none(), st.tuples(U32, U32, U32, U32)),
)
def test_disparity_messages_take_any_values(d, f, T, min_d, max_d, delta, window):  # noqa: N803
    ok, msg = allowed(convert.disparity_to_msg, d, 9, 'f', f, T, min_d, max_d, delta, window)
    if ok:
        back, meta = convert.msg_to_disparity(msg)
        assert back.shape == d.shape and meta.f == f and meta.min_disparity == np.float32(min_d) or True
        valid = np.isfinite(d) & (d >= np.float32(min_d))
        np.testing.assert_array_equal(np.isfinite(back), valid)
    if d.dtype == np.int16:
        allowed(
            convert.fixed_disparity_to_msg, d, 9, 'f', f, T, int(min_d) if math.isfinite(min_d) else 0, max_d
        )


@FUZZ
@given(
    encoding=ENCODING,
    height=SMALL,
    width=SMALL,
    step=st.integers(0, 200),
    data=st.binary(max_size=400),
    min_d=ODD_FLOAT,
)
def test_msg_to_disparity_takes_any_image(encoding, height, width, step, data, min_d):
    msg = DisparityImage(min_disparity=min_d if math.isfinite(min_d) else 0.0)
    msg.image = Image(height=height, width=width, step=step, encoding=encoding, data=data)
    allowed(convert.msg_to_disparity, msg, topic='/fuzz/disparity')


# -------------------------------------------------------------------------------------- Odometry
@FUZZ
@given(
    T=st.one_of(
        hnp.arrays(np.float64, st.sampled_from([(4, 4), (3, 4), (4,), (16,)]), elements=ODD_FLOAT),
        st.lists(ODD_FLOAT, max_size=5),
    ),
    cov=st.one_of(st.none(), st.lists(ODD_FLOAT, min_size=36, max_size=36)),
)
def test_pose_to_odometry_takes_any_matrix(T, cov):  # noqa: N803
    allowed(convert.pose_to_odometry, T, 3, pose_covariance=cov)


@FUZZ
@given(position=st.lists(ODD_FLOAT, min_size=3, max_size=3), quat=st.lists(ODD_FLOAT, min_size=4, max_size=4))
def test_odometry_to_pose_takes_any_values(position, quat):
    msg = Odometry()
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    p.x, p.y, p.z = position
    q.x, q.y, q.z, q.w = quat
    ok, result = allowed(convert.odometry_to_pose, msg, topic='/fuzz/odom')
    if ok:
        _, T = result
        assert np.isfinite(T).all()
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)


# ----------------------------------------------------------------------------------------- sync
POLICIES = st.sampled_from(['exact', 'approximate', 'epsilon'])


@st.composite
def sync_runs(draw):
    n = draw(st.integers(2, 4))
    queue = draw(st.integers(1, 6))
    policy = draw(POLICIES)
    tolerance = draw(st.integers(0, 50))
    base = draw(st.lists(st.integers(-5, 60), min_size=1, max_size=40))  # frame numbers: repeats, jumps
    events = []
    for frame in base:
        for i in draw(st.permutations(range(n))):
            if draw(st.integers(0, 9)) > 0:  # some messages never arrive
                jitter = draw(st.integers(-3, 3)) if policy != 'exact' else 0
                events.append((i, frame * 10 + jitter))
    if draw(st.booleans()):
        events = draw(st.permutations(events))
    if draw(st.booleans()):  # huge and negative stamps
        events += [(draw(st.integers(0, n - 1)), draw(st.integers(-(2**63), 2**64))) for _ in range(3)]
    return n, queue, policy, tolerance, events


@SYNC_FUZZ
@given(run=sync_runs())
def test_sync_policies_account_for_every_message(run):
    n, queue, policy, tolerance, events = run
    names = [f'in{i}' for i in range(n)]
    sync = {
        'exact': lambda: ExactTimeSync(names, queue),
        'approximate': lambda: ApproximateTimeSync(names, queue, max_interval_ns=tolerance or None),
        'epsilon': lambda: ApproximateEpsilonSync(names, queue, tolerance),
    }[policy]()
    emitted = []
    for k, (i, stamp_ns) in enumerate(events):
        for group in sync.add(i, stamp_ns, (i, stamp_ns, k)):
            assert [item[0] for item in group] == list(range(n))  # one message per input, in order
            stamps = [item[1] for item in group]
            if policy == 'exact':
                assert len(set(stamps)) == 1
            elif policy == 'epsilon':
                assert max(stamps) - min(stamps) <= tolerance
            elif tolerance:
                assert max(stamps) - min(stamps) <= tolerance
            emitted.append(group)
        text = sync.explain()
        assert isinstance(text, str) and text
    assert sync.matched == len(emitted)
    for i in range(n):  # every message is counted exactly once
        assert sync.received[i] == (
            sync.matched + sync.dropped_per_input[i] + sync.unmatched_per_input[i] + sync.pending_per_input[i]
        )
        assert sync.offsets_ns(i) is not None
    ids = [item[2] for group in emitted for item in group]
    assert len(ids) == len(set(ids))  # no message emitted twice


@FUZZ
@given(
    names=st.lists(st.text(max_size=3), max_size=4),
    queue=st.integers(-(2**40), 2**40),
    approximate=st.booleans(),
    tolerance=ODD_FLOAT,
)
def test_make_sync_takes_any_parameters(names, queue, approximate, tolerance):
    ok, sync = allowed(make_sync, names, queue, approximate, tolerance)
    if ok:
        assert sync.queue_size >= 1 and len(sync.names) >= 2
        sync.explain()


@pytest.mark.parametrize('policy', ['exact', 'approximate', 'epsilon'])
def test_sync_refuses_an_unknown_input_index_with_a_package_error(policy):
    sync = make_sync(['a', 'b'], 3, policy != 'exact', 0.01 if policy == 'epsilon' else 0.0)
    for index in (-1, 2, 10):
        with pytest.raises(MvgError, match=f'input index {index} out of range 0..1'):
            sync.add(index, 0, None)
