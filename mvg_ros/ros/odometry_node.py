"""Stereo visual-odometry node: frontend odometry, the essential-matrix pose and the GTSAM backend.

Subscribes (relative names, one synchronised set, as ``disparity_node``): ``left/image_rect``,
``right/image_rect`` (sensor_msgs/Image mono8, mono16, bgr8, rgb8; raw images with
``rectify: true``), ``left/camera_info``, ``right/camera_info``.

Publishes (in the node's namespace, ``/stereo`` under ``mvg-ros run``):

- ``odom`` (nav_msgs/Odometry): ``frame_id`` = ``odom_frame`` (``odom``), ``child_frame_id`` =
  ``base_frame`` (``base_link``), stamp = the left image's; pose covariance (x, y, z, roll,
  pitch, yaw in the odom axes) and twist (base_link) with covariance;
- ``essential_pose`` (geometry_msgs/PoseWithCovarianceStamped): ``T_prev_curr``, the current
  left camera in the previous left camera's optical frame (x right, y down, z forward, metres),
  rotation and direction from the essential matrix, length from stereo; ``frame_id`` = the
  left camera frame; not published when it cannot be made (no parallax, too few matches);
- ``path`` (nav_msgs/Path, the last ``path_max_poses`` poses) and ``keyframes``
  (geometry_msgs/PoseArray, frontend poses of the keyframes);
- ``features/image`` (sensor_msgs/Image bgr8, only while subscribed): the left image with the
  tracks (green: motion inliers, red: not used, yellow: new), the state and the counts;
- with ``backend: gtsam`` (``gtsam.factors``: explicit landmarks or smart factors, see
  :mod:`mvg_ros.core.backend`): ``odom_optimized`` (nav_msgs/Odometry at the frame rate: the latest
  keyframe's optimised pose composed with the frontend's motion since; covariance from the
  smoother's marginals plus the frontend's since) and ``path_optimized`` (nav_msgs/Path of the
  optimised keyframe poses in the window and before);
- ``tracking_state`` (std_msgs/String, reliable and transient-local, depth 1: a late subscriber gets
  the current one): ``OK``, ``FEW_FEATURES``, ``LOST`` or ``RECOVERING``, published when it changes;
- ``/diagnostics``: state, features, tracked, inliers (PnP and essential), the E-vs-PnP angle,
  per-stage milliseconds, the disparity offset, the rig self-check and the backend's update
  time, landmark and factor counts and failures.

Service ``~/reset`` (std_srvs/Trigger): the odometry starts again at the origin of ``odom`` with
the next pair (tracks, motion model, paths and the backend forgotten; counted in
``reset_requests``), as after a stamp that goes backwards.

The backend runs inline (``backend_async: false``; deterministic: ``mvg-ros run`` replays give
byte-identical ``odom_optimized``) or in a child process (``backend_async: true``, the
default for live use): keyframes go to it through a pipe and ``odom_optimized`` uses the newest
result that has arrived, so ``odom`` is never delayed by an update still running (GTSAM holds
Python's GIL during an update, so a thread would delay it). If the child process ends (killed,
crashed), the ``backend`` condition goes to ERROR with its exit code, keyframes are no longer
sent, and ``odom_optimized`` continues from the last optimised keyframe with the frontend's
motion; the frontend is not affected.

A synchronised pair stamped like the pair processed just before it (a repeated frame, e.g. a
driver or a bag sending one frame twice) is skipped and counted (``frames_repeated``); a stamp
older than the previous one still resets the odometry (a bag loop, see
:mod:`mvg_ros.core.odometry`).
"""

from __future__ import annotations

import dataclasses
import math
import multiprocessing
import multiprocessing.connection
import signal
from collections import deque
from typing import Any

import cv2
import numpy as np
from geometry_msgs.msg import Pose, PoseArray, PoseStamped, PoseWithCovarianceStamped
from nav_msgs.msg import Odometry, Path
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image
from std_msgs.msg import String
from std_srvs.srv import Trigger

from mvg_ros.core.backend import BackendParams, SmartStereoBackend, make_backend
from mvg_ros.core.epipolar import RigCheck
from mvg_ros.core.features import FeatureParams
from mvg_ros.core.hud import put_text_outlined
from mvg_ros.core.lie import exp_so3, inv_pose, make_pose
from mvg_ros.core.metrics import quat_from_R
from mvg_ros.core.motion import Pinhole
from mvg_ros.core.odometry import FrameResult, OdometryParams, StereoOdometry, TrackingState
from mvg_ros.core.params import spec
from mvg_ros.core.tracks import Keyframe, StereoRig
from mvg_ros.errors import ParameterError
from mvg_ros.ros import convert
from mvg_ros.ros.diagnostics import ERROR, OK, WARN
from mvg_ros.ros.disparity_node import STEREO_INPUTS
from mvg_ros.ros.node_main import spin_node
from mvg_ros.ros.params import declare_params, on_params_change
from mvg_ros.ros.stereo_common import StereoIOParams, StereoNodeBase
from mvg_ros.ros.tf import TfBroadcaster, odometry_transform, rig_transforms
from mvg_ros.topics import ODOM_FRAME

__all__ = ['StereoOdometryNode', 'OdometryNodeParams', 'NODE_NAME', 'PARAM_CLASSES', 'PARAM_PREFIXES', 'main']

NODE_NAME = 'stereo_odometry_node'
BACKENDS = ('gtsam', 'none')
#: ROS covariance order (x y z roll pitch yaw) from GTSAM's (rx ry rz tx ty tz)
_SWAP = np.block([[np.zeros((3, 3)), np.eye(3)], [np.eye(3), np.zeros((3, 3))]])


@dataclasses.dataclass(frozen=True)
class OdometryNodeParams:
    """Frames, the camera extrinsic, outputs, the backend switch and the rig self-check thresholds."""

    odom_frame: str = spec(
        ODOM_FRAME, 'frame_id of odom, path, keyframes (the fixed frame, REP-105)', read_only=True
    )
    base_frame: str = spec('base_link', 'child_frame_id of odom: the body frame (REP-105)', read_only=True)
    publish_tf: bool = spec(
        True,
        'publish odom -> base_frame on /tf at every frame and the rig (base_frame -> the left optical frame '
        '-> the right one, frame ids from the camera_info headers) on /tf_static (needs tf2_msgs: '
        'without it, a log line and the tf diagnostics value say so)',
        read_only=True,
    )
    camera_x_m: float = spec(
        0.0, 'left camera position in base_link, x (m)', low=-100.0, high=100.0, read_only=True
    )
    camera_y_m: float = spec(
        0.0, 'left camera position in base_link, y (m)', low=-100.0, high=100.0, read_only=True
    )
    camera_z_m: float = spec(
        0.0, 'left camera position in base_link, z (m)', low=-100.0, high=100.0, read_only=True
    )
    camera_roll_deg: float = spec(
        0.0,
        'left camera orientation in base_link: roll about x of a body-aligned camera frame (x forward, '
        'y left, z up) before the optical axes (z forward, x right, y down) are applied (deg)',
        low=-180.0,
        high=180.0,
        read_only=True,
    )
    camera_pitch_deg: float = spec(
        0.0, 'the same, pitch about y (deg; positive looks down)', low=-90.0, high=90.0, read_only=True
    )
    camera_yaw_deg: float = spec(
        0.0, 'the same, yaw about z (deg; positive looks left)', low=-180.0, high=180.0, read_only=True
    )
    path_max_poses: int = spec(
        1000,
        'poses kept in path, keyframes and path_optimized (oldest dropped); while path is subscribed, '
        'each frame republishes it whole: serialising it cost 3.6 ms at 1000 poses and 36-60 ms at '
        '10000 (bench odometry)',
        low=1,
        high=1_000_000,
        step=1,
        read_only=True,
    )
    backend: str = spec(
        'gtsam',
        "windowed bundle adjustment: 'gtsam' (smart stereo factors, fixed-lag "
        "smoother; publishes odom_optimized, path_optimized) or 'none'",
        read_only=True,
    )
    backend_async: bool = spec(
        True,
        'run the backend in a child process so a running update never delays odom (live use); '
        'false: inline and deterministic (mvg-ros run sets false)',
        read_only=True,
    )
    rig_window_frames: int = spec(
        30, 'rig self-check: median over this many frames', low=1, high=10000, step=1
    )
    rig_max_vertical_offset_px: float = spec(
        0.5,
        'rig self-check: WARN when the median row offset of left-right matches exceeds this (px)',
        low=0.0,
        high=100.0,
    )
    rig_max_rotation_deg: float = spec(
        0.1,
        'rig self-check: WARN when the right camera is pitched / rolled against the left by more '
        'than this (deg)',
        low=0.0,
        high=90.0,
    )
    rig_max_negative_disparity_share: float = spec(
        0.05,
        'rig self-check: WARN when more than this share of matches has a negative disparity',
        low=0.0,
        high=1.0,
    )
    rig_max_disparity_offset_px: float = spec(
        1.0,
        'rig self-check: WARN when the estimated disparity offset exceeds this (px; a yawed right '
        'camera or a wrong principal point)',
        low=0.0,
        high=100.0,
    )

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ParameterError(f'backend={self.backend!r}; accepted: {", ".join(BACKENDS)}')
        for name in ('odom_frame', 'base_frame'):
            if not getattr(self, name):
                raise ParameterError(f'{name} must not be empty')

    def T_base_cam(self) -> np.ndarray:  # noqa: N802 - the pose's name
        """Pose of the left optical frame in base_link (4x4)."""
        from mvg_ros.core.camera import R_BODY_OPTICAL

        r, p, y = (
            math.radians(a) for a in (self.camera_roll_deg, self.camera_pitch_deg, self.camera_yaw_deg)
        )
        R_body = exp_so3([0.0, 0.0, y]) @ exp_so3([0.0, p, 0.0]) @ exp_so3([r, 0.0, 0.0])
        return make_pose(R_body @ R_BODY_OPTICAL, [self.camera_x_m, self.camera_y_m, self.camera_z_m])


PARAM_CLASSES = (StereoIOParams, FeatureParams, OdometryParams, OdometryNodeParams, BackendParams)
#: BackendParams are declared as gtsam.<field>
PARAM_PREFIXES = ('', '', '', '', 'gtsam')


def _pose_msg(T: np.ndarray) -> Pose:
    q = quat_from_R(T[:3, :3])
    msg = Pose()
    msg.position.x, msg.position.y, msg.position.z = (float(v) for v in T[:3, 3])
    msg.orientation.x, msg.orientation.y, msg.orientation.z, msg.orientation.w = (float(v) for v in q)
    return msg


def _backend_worker(params: BackendParams, conn: multiprocessing.connection.Connection) -> None:
    """Child process of ``backend_async``: the rig, then keyframes in, (result, pose) out, until None.

    It ignores SIGINT: Ctrl-C reaches the whole process group, and the node, which handles it,
    ends the child (None, or its end of the pipe closing) once it has stopped.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        rig = conn.recv()
    except EOFError:  # the node is gone before its first keyframe
        rig = None
    if rig is None:
        conn.close()
        return
    backend = make_backend(rig, params)
    while True:
        try:
            item = conn.recv()
        except EOFError:  # the node is gone
            break
        if item is None:
            break
        if item == 'reset':
            backend.reset()
            continue
        result = backend.add_keyframe(item)
        conn.send((result, backend.trajectory()[-1:]))
    conn.close()


class _Backend:
    """The node's handle on the backend, inline or in a child process (see the module doc).

    The child process is started with the node, so its start-up (a Python interpreter importing
    GTSAM: about a second of a core) is over before frames flow; it gets the rig with the first
    keyframe (:meth:`start`).
    """

    def __init__(self, params: BackendParams, asynchronous: bool) -> None:
        self.asynchronous = asynchronous
        self.params = params
        self.started = False
        self.inline: SmartStereoBackend | None = None
        self._conn: multiprocessing.connection.Connection | None = None
        self._proc: Any = None
        self.pending = 0
        self.error = ''  # why the child process is gone ('' while it runs, and inline)
        if asynchronous:
            ctx = multiprocessing.get_context('spawn')  # never fork a process holding DDS threads
            parent, child = ctx.Pipe()
            self._proc = ctx.Process(target=_backend_worker, args=(params, child), daemon=True)
            self._proc.start()
            child.close()
            self._conn = parent

    def start(self, rig: StereoRig) -> None:
        """Give the backend its rig (the first keyframe's calibration)."""
        self.started = True
        if not self.asynchronous:
            self.inline = make_backend(rig, self.params)
        elif self._conn is not None:
            try:
                self._conn.send(rig)
            except (OSError, EOFError) as exc:
                self._lost(exc)

    @property
    def pid(self) -> int | None:
        """Process id of the child process (None inline)."""
        return None if self._proc is None else int(self._proc.pid)

    def _lost(self, exc: BaseException) -> None:
        """The child process is gone: stop using it and say why in :attr:`error`."""
        assert self._conn is not None
        self._proc.join(timeout=1.0)
        self.error = (
            f'backend process {self._proc.pid} ended (exit code {self._proc.exitcode}; '
            f'{type(exc).__name__} on its pipe) with {self.pending} keyframe(s) pending'
        )
        self._conn.close()
        self._conn = None
        self.pending = 0

    def submit(self, kf: Keyframe) -> list[Any]:
        """Hand a keyframe over; return the results that are ready (inline: this one)."""
        if self.inline is not None:
            return [self.inline.add_keyframe(kf)]
        if self._conn is None:  # the child process is gone (see error)
            return []
        try:
            self._conn.send(kf)
        except (OSError, EOFError) as exc:  # BrokenPipeError, ConnectionResetError
            self._lost(exc)
            return []
        self.pending += 1
        return self.poll()

    def poll(self) -> list[Any]:
        """Results that arrived from the child process (inline: none)."""
        out = []
        try:
            while self._conn is not None and self._conn.poll():
                result, _ = self._conn.recv()
                self.pending -= 1
                out.append(result)
        except (OSError, EOFError) as exc:
            self._lost(exc)
        return out

    def ready(self, timeout_s: float = 0.0) -> bool:
        """True when a result of the child process waits to be polled (waits up to ``timeout_s``).

        Nothing is consumed. Inline, or with the child process gone: False.
        """
        try:
            return self._conn is not None and self._conn.poll(timeout_s)
        except (OSError, EOFError):
            return False

    def reset(self) -> None:
        """Forget the graph (a new trajectory starts)."""
        if self.inline is not None:
            self.inline.reset()
        elif self._conn is not None:
            try:
                self._conn.send('reset')
            except (OSError, EOFError) as exc:
                self._lost(exc)

    def close(self) -> None:
        """Stop the child process."""
        if self._conn is not None:
            try:
                self._conn.send(None)
            except (BrokenPipeError, OSError):
                pass
            self._proc.join(timeout=2.0)
            if self._proc.is_alive():
                self._proc.terminate()
            self._conn.close()
            self._conn = None


def _backend_read_only(params: BackendParams) -> None:
    raise ParameterError('the gtsam.* backend parameters are read at start-up only')


class StereoOdometryNode(StereoNodeBase):
    """Stereo visual odometry (see the module doc)."""

    def __init__(self, node_name: str = NODE_NAME, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self.feature_params: FeatureParams = declare_params(self, FeatureParams)
        self.odometry_params: OdometryParams = declare_params(self, OdometryParams)
        self.node_params: OdometryNodeParams = declare_params(self, OdometryNodeParams)
        self.backend_params: BackendParams = declare_params(self, BackendParams, prefix='gtsam')
        p = self.node_params
        self.vo = StereoOdometry(self.feature_params, self.odometry_params, p.T_base_cam())
        on_params_change(self, FeatureParams, lambda: self.vo.features, self._set_features)
        on_params_change(self, OdometryParams, lambda: self.vo.params, self._set_odometry)
        on_params_change(self, OdometryNodeParams, lambda: self.node_params, self._set_node_params)
        on_params_change(self, BackendParams, lambda: self.backend_params, _backend_read_only, prefix='gtsam')
        self.backend: _Backend | None = None
        self.pub_odom = self.create_output(Odometry, 'odom')
        self.pub_essential = self.create_output(PoseWithCovarianceStamped, 'essential_pose')
        self.pub_path = self.create_output(Path, 'path')
        self.pub_keyframes = self.create_output(PoseArray, 'keyframes')
        self.pub_features = self.create_output(Image, 'features/image')
        self.pub_odom_opt = self.pub_path_opt = None
        if p.backend == 'gtsam':
            self.pub_odom_opt = self.create_output(Odometry, 'odom_optimized')
            self.pub_path_opt = self.create_output(Path, 'path_optimized')
            self.backend = _Backend(self.backend_params, p.backend_async)
        self._path: deque[PoseStamped] = deque(maxlen=p.path_max_poses)
        self._keyframe_poses: deque[Pose] = deque(maxlen=p.path_max_poses)
        self._path_opt: deque[PoseStamped] = deque(maxlen=p.path_max_poses)
        self._rig_history: deque[RigCheck] = deque(maxlen=p.rig_window_frames)
        # newest optimised keyframe: (T_odom_base optimised, its ROS covariance, frontend pose, frontend cov)
        self._opt_anchor: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
        self._kf_frontend: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._last_stamp_ns: int | None = None  # of the last pair processed (repeated frames are skipped)
        # the tracking state on its own topic, latched: published when it changes
        latched = QoSProfile(
            depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
        )
        self.pub_state = self.create_publisher(String, 'tracking_state', latched)
        self._published_state: str | None = None
        self.reset_service = self.create_service(Trigger, '~/reset', self._on_reset)
        self._tf = TfBroadcaster(self, self.diag) if p.publish_tf else None
        self._rig_published: tuple[str, str, float] | None = None  # (left frame, right frame, baseline)
        self.diag.counters['reset_requests'] = 0
        for key in (
            'keyframes',
            'resets',
            'losses',
            'frames_rejected',
            'frames_repeated',
            'essential_rejected',
            'backend_failures',
            'backend_updates',
        ):
            self.diag.counters[key] = 0
        self.diag.set_value('state', 'no frame yet')
        self.start(STEREO_INPUTS)

    def _set_features(self, params: FeatureParams) -> None:
        self.vo.features = self.feature_params = params

    def _set_odometry(self, params: OdometryParams) -> None:
        self.vo.params = self.odometry_params = params

    def _set_node_params(self, params: OdometryNodeParams) -> None:
        if params.rig_window_frames != self._rig_history.maxlen:
            self._rig_history = deque(self._rig_history, maxlen=params.rig_window_frames)
        self.node_params = params

    def destroy_node(self) -> None:
        """Stop the backend process too."""
        if self.backend is not None:
            self.backend.close()
        super().destroy_node()

    # ------------------------------------------------------------------ processing
    def process(self, msgs: tuple[Any, ...]) -> bool:
        """Track one synchronised pair and publish odometry, the essential pose and the views."""
        frame = self.stereo_frame(*msgs[:4])
        if frame is None:
            return False
        if frame.stamp_ns == self._last_stamp_ns:
            self.diag.count('frames_repeated')
            self.get_logger().warning(
                f'pair stamped {frame.stamp_ns} ns received again (a repeated frame): skipped',
                throttle_duration_sec=5.0,
            )
            return False
        self._last_stamp_ns = frame.stamp_ns
        m = frame.model
        cam = Pinhole(m.fx, m.fy, m.cx, m.cy, m.baseline_m, m.delta_cx)
        result = self.vo.process(frame.left_gray, frame.right_gray, frame.stamp_ns, cam)
        if result.event:
            self.get_logger().warning(result.event, throttle_duration_sec=5.0)
            if 'reset to the origin' in result.event:
                self._reset_outputs()
        stamp = convert.ns_to_stamp(frame.stamp_ns)
        self._publish_odometry(result, stamp)
        if self._tf is not None and self._tf.active:
            self._publish_tf(result, frame)
        self._publish_essential(result, stamp, frame.frame_id)
        if result.keyframe is not None:
            self._on_keyframe(result.keyframe, result)
        if self.pub_odom_opt is not None:
            self._publish_optimized(result, stamp)
        if self.wanted(self.pub_features):
            self.pub_features.publish(
                convert.array_to_image(
                    draw_features(frame.left_gray, result), 'bgr8', frame.stamp_ns, frame.frame_id
                )
            )
        self._publish_state(result)
        self._update_diagnostics(result)
        return True

    def _reset_outputs(self) -> None:
        """Paths, the optimised anchor and the backend start over (the frontend was reset to the origin)."""
        self._path.clear()
        self._keyframe_poses.clear()
        self._path_opt.clear()
        self._opt_anchor = None
        if self.backend is not None:
            self.backend.reset()

    def _on_reset(self, request: Any, response: Any) -> Any:
        """``~/reset`` (std_srvs/Trigger): the odometry starts again at the origin with the next pair."""
        self.vo.reset()
        self._reset_outputs()
        self._last_stamp_ns = None
        self.diag.count('reset_requests')
        response.success = True
        response.message = 'odometry reset: the next stereo pair starts again at the origin of odom'
        self.get_logger().info(response.message)
        return response

    def _publish_state(self, result: FrameResult) -> None:
        if result.state.value != self._published_state:
            self.pub_state.publish(String(data=result.state.value))
            self._published_state = result.state.value

    def _odometry_msg(self, T: np.ndarray, cov: np.ndarray, result: FrameResult, stamp: Any) -> Odometry:
        msg = Odometry()
        msg.header.stamp = stamp
        msg.header.frame_id = self.node_params.odom_frame
        msg.child_frame_id = self.node_params.base_frame
        msg.pose.pose = _pose_msg(T)
        msg.pose.covariance = [float(v) for v in cov.ravel()]
        tw = result.twist
        msg.twist.twist.linear.x, msg.twist.twist.linear.y, msg.twist.twist.linear.z = (
            float(v) for v in tw[:3]
        )
        msg.twist.twist.angular.x, msg.twist.twist.angular.y, msg.twist.twist.angular.z = (
            float(v) for v in tw[3:]
        )
        msg.twist.covariance = [float(v) for v in result.twist_covariance.ravel()]
        return msg

    def _publish_tf(self, result: FrameResult, frame: Any) -> None:
        """Publish odom -> base_link on /tf, and the rig on /tf_static when its frames or baseline change."""
        assert self._tf is not None
        p = self.node_params
        rig = (frame.frame_id, frame.model.right.frame_id, frame.model.baseline_m)
        if rig != self._rig_published:
            self._tf.send_static(
                rig_transforms(result.stamp_ns, p.base_frame, rig[0], rig[1], self.vo.T_base_cam, rig[2])
            )
            self._rig_published = rig
        self._tf.send([odometry_transform(result.stamp_ns, p.odom_frame, p.base_frame, result.T_odom_base)])

    def _publish_odometry(self, result: FrameResult, stamp: Any) -> None:
        self.pub_odom.publish(self._odometry_msg(result.T_odom_base, result.pose_covariance, result, stamp))
        pose = PoseStamped()
        pose.header.stamp = stamp
        pose.header.frame_id = self.node_params.odom_frame
        pose.pose = _pose_msg(result.T_odom_base)
        self._path.append(pose)
        if self.wanted(self.pub_path):  # the whole path each frame: only for a subscriber
            path = Path()
            path.header = pose.header
            path.poses = list(self._path)
            self.pub_path.publish(path)

    def _publish_essential(self, result: FrameResult, stamp: Any, frame_id: str) -> None:
        if result.essential is None or result.essential_covariance is None:
            return
        if not self.wanted(self.pub_essential):
            return
        msg = PoseWithCovarianceStamped()
        msg.header.stamp = stamp
        msg.header.frame_id = frame_id
        msg.pose.pose = _pose_msg(result.essential)
        msg.pose.covariance = [float(v) for v in result.essential_covariance.ravel()]
        self.pub_essential.publish(msg)

    def _on_keyframe(self, kf: Keyframe, result: FrameResult) -> None:
        self.diag.count('keyframes')
        self._keyframe_poses.append(_pose_msg(kf.T_odom_base))
        if self.wanted(self.pub_keyframes):  # all keyframe poses so far: only for a subscriber
            arr = PoseArray()
            arr.header.stamp = convert.ns_to_stamp(kf.stamp_ns)
            arr.header.frame_id = self.node_params.odom_frame
            arr.poses = list(self._keyframe_poses)
            self.pub_keyframes.publish(arr)
        if self.pub_odom_opt is None:
            return
        assert self.backend is not None  # made with the node when backend: gtsam
        if not self.backend.started:
            self.backend.start(self.vo.rig())
        self._kf_frontend[kf.keyframe_id] = (kf.T_odom_base, result.pose_covariance)
        for res in self.backend.submit(kf):
            self._on_backend_result(res)
        self._check_backend()

    def _check_backend(self) -> None:
        """ERROR in diagnostics (and the log, once) when the backend's child process is gone."""
        assert self.backend is not None
        if not self.backend.error or self.diag.condition('backend')[0] == ERROR:
            return
        text = (
            f'{self.backend.error}: no more optimisation; odom_optimized continues from the last '
            "optimised keyframe with the frontend's motion"
        )
        self.diag.set_condition('backend', ERROR, text)
        self.get_logger().error(text)

    def _on_backend_result(self, res: Any) -> None:
        self.diag.count('backend_updates')
        self.diag.counters['backend_failures'] = int(res.failures)
        self.diag.set_value('backend_update_ms', f'{res.update_ms:.2f}')
        self.diag.set_value('backend_landmarks', res.landmarks)
        self.diag.set_value('backend_factors', res.factors)
        self.diag.set_value('backend_window', res.window_size)
        if res.failed and not res.recovered:
            self.diag.set_condition(
                'backend', WARN, f'keyframe {res.keyframe_id}: update failed, new segment'
            )
        else:
            self.diag.clear_condition('backend')
        frontend = self._kf_frontend.pop(res.keyframe_id, None)
        for old in [k for k in self._kf_frontend if k < res.keyframe_id]:
            del self._kf_frontend[old]
        if frontend is None:
            return
        T_opt = np.asarray(res.T_odom_base)
        cov = np.asarray(res.covariance)
        if not np.isfinite(cov).all():
            cov_ros = frontend[1]
        else:
            R = T_opt[:3, :3]
            rot = np.block([[R, np.zeros((3, 3))], [np.zeros((3, 3)), R]])
            cov_ros = _SWAP @ rot @ cov @ rot.T @ _SWAP.T
        self._opt_anchor = (T_opt, cov_ros, frontend[0], frontend[1])
        pose = PoseStamped()
        pose.header.stamp = convert.ns_to_stamp(res.stamp_ns)
        pose.header.frame_id = self.node_params.odom_frame
        pose.pose = _pose_msg(T_opt)
        self._path_opt.append(pose)

    def _publish_optimized(self, result: FrameResult, stamp: Any) -> None:
        assert self.pub_odom_opt is not None and self.pub_path_opt is not None
        if self.backend is not None:
            for res in self.backend.poll():
                self._on_backend_result(res)
            self._check_backend()
        if self._opt_anchor is None:
            T, cov = result.T_odom_base, result.pose_covariance
        else:
            T_opt, cov_opt, T_front_kf, cov_front_kf = self._opt_anchor
            T = T_opt @ inv_pose(T_front_kf) @ result.T_odom_base
            since = np.clip(np.diag(result.pose_covariance) - np.diag(cov_front_kf), 0.0, None)
            cov = cov_opt + np.diag(since)
        self.pub_odom_opt.publish(self._odometry_msg(T, cov, result, stamp))
        if self._path_opt and self.wanted(self.pub_path_opt):
            path = Path()
            path.header.stamp = stamp
            path.header.frame_id = self.node_params.odom_frame
            path.poses = list(self._path_opt)
            self.pub_path_opt.publish(path)

    # ------------------------------------------------------------------ diagnostics
    def _update_diagnostics(self, result: FrameResult) -> None:
        d = self.diag
        d.set_value('state', result.state.value)
        for key in ('features', 'tracked', 'stereo', 'inliers_pnp', 'inliers_essential'):
            d.set_value(key, int(result.stats.get(key, 0)))
        for key in (
            'essential_pnp_angle_deg',
            'essential_inlier_ratio',
            'motion_rms_px',
            'disparity_offset_px',
        ):
            value = result.stats.get(key, math.nan)
            d.set_value(key, f'{value:.4f}' if math.isfinite(value) else 'nan')
        for key, ms in result.times_ms.items():
            d.set_value(key, f'{ms:.2f}')
        for key in ('resets', 'losses', 'frames_rejected', 'essential_rejected'):
            d.counters[key] = int(getattr(self.vo, key))
        if result.state is TrackingState.LOST:
            d.set_condition('tracking', ERROR, result.event or 'tracking lost')
        elif result.state is not TrackingState.OK:
            d.set_condition('tracking', WARN, f'state {result.state.value}')
        else:
            d.set_condition('tracking', OK)
        if result.rig is not None and result.rig.matches:
            self._rig_history.append(result.rig)
        self._rig_diagnostics(result)

    def _rig_diagnostics(self, result: FrameResult) -> None:
        p, d = self.node_params, self.diag
        if not self._rig_history:
            return
        hist = list(self._rig_history)
        dy = float(np.nanmedian([r.vertical_offset_px for r in hist]))
        rot = (
            float(np.nanmedian([r.rotation_deg for r in hist]))
            if any(math.isfinite(r.rotation_deg) for r in hist)
            else math.nan
        )
        neg = float(np.nanmedian([r.negative_disparity_share for r in hist]))
        offset = self.vo.offset.value_px
        cam = self.vo.cam
        yaw = math.degrees(math.atan2(offset, cam.fx)) if cam is not None else math.nan
        d.set_value('rig_vertical_offset_px', f'{dy:.3f}')
        d.set_value('rig_rotation_deg', f'{rot:.4f}')
        d.set_value('rig_negative_disparity_share', f'{neg:.4f}')
        d.set_value('rig_yaw_from_offset_deg', f'{yaw:.4f}')
        problems = []
        if abs(dy) > p.rig_max_vertical_offset_px:
            problems.append(
                f'left-right matches are {dy:+.2f} px apart vertically (> {p.rig_max_vertical_offset_px})'
            )
        if math.isfinite(rot) and rot > p.rig_max_rotation_deg:
            problems.append(
                f'right camera pitched/rolled by {rot:.3f} deg against the left (> {p.rig_max_rotation_deg})'
            )
        if neg > p.rig_max_negative_disparity_share:
            problems.append(f'{100 * neg:.1f} % of matches have a negative disparity')
        if abs(offset) > p.rig_max_disparity_offset_px:
            problems.append(
                f'disparity offset {offset:+.2f} px (a right camera yawed by {yaw:.3f} deg or a '
                'wrong principal point)'
            )
        if problems:
            d.set_condition('rig', WARN, 'calibration looks off: ' + '; '.join(problems))
        else:
            d.set_condition('rig', OK)


_GREEN, _RED, _YELLOW, _WHITE = (0, 200, 0), (0, 0, 230), (0, 220, 255), (255, 255, 255)


#: the pixels cv2.circle(radius=2, thickness=-1) fills around its centre, (dv, du): a diamond
_DOT = np.array([(dv, du) for dv in range(-2, 3) for du in range(-2, 3) if abs(dv) + abs(du) <= 2])


def _dots(img: np.ndarray, uv: np.ndarray, colour: tuple[int, int, int]) -> None:
    """Filled radius-2 dots at ``uv`` (N, 2) px (truncated, as cv2.circle's centres), in one assignment."""
    px = (uv.astype(np.int64)[:, None, :] + _DOT[None, :, ::-1]).reshape(-1, 2)
    inside = (px[:, 0] >= 0) & (px[:, 0] < img.shape[1]) & (px[:, 1] >= 0) & (px[:, 1] < img.shape[0])
    img[px[inside, 1], px[inside, 0]] = colour


def draw_features(gray: np.ndarray, result: FrameResult) -> np.ndarray:
    """The left image (bgr8) with tracks (green inlier, red not), new features (yellow), state, counts.

    Lines in one cv2.polylines call per colour and dots in one numpy assignment per colour (a
    cv2 call per feature took ~4 ms per KITTI frame).
    """
    img = cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)
    tracked = np.isfinite(result.uv_prev).all(axis=1)
    inlier = np.asarray(result.inlier, bool)
    for rows, colour in ((tracked & inlier, _GREEN), (tracked & ~inlier, _RED)):
        if rows.any():
            segments = np.stack([result.uv_prev[rows], result.uv[rows]], axis=1).astype(np.int32)
            cv2.polylines(img, list(segments), False, colour, 1, cv2.LINE_AA)
    for rows, colour in ((tracked & inlier, _GREEN), (tracked & ~inlier, _RED), (~tracked, _YELLOW)):
        _dots(img, result.uv[rows], colour)
    s = result.stats
    text = (
        f'{result.state.value}  features {len(result.uv)}  tracked {int(s.get("tracked", 0))}  '
        f'inliers {int(s.get("inliers_pnp", 0))}  E {int(s.get("inliers_essential", 0))}'
        + ('  KEYFRAME' if result.keyframe is not None else '')
    )
    scale = max(0.4, img.shape[1] / 1600)
    outline_px = max(1, round(2 * scale))
    return put_text_outlined(img, text, (8, int(20 * scale + 8)), scale, _WHITE, outline_px=outline_px)


def main(args: list[str] | None = None) -> None:
    """Console script ``stereo_odometry_node``."""
    spin_node(StereoOdometryNode, args)
