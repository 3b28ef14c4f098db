"""Planar-target node: the pose of a chessboard or ChArUco board seen by a rectified stereo pair.

Subscribes (relative names, sync of all four, as the disparity node): ``left/image_rect``,
``right/image_rect`` (sensor_msgs/Image mono8, mono16, bgr8 or rgb8), ``left/camera_info``,
``right/camera_info`` (raw images with ``rectify: true``). Publishes ``target_pose``
(geometry_msgs/PoseWithCovarianceStamped, the left camera optical frame, the left image's stamp;
the target frame's origin at the centre of the inner-corner grid, x along the columns, z along
the board normal away from the camera; covariance in metres and radians, ROS order, from the
corners' reprojection) when the target is found, nothing when it is not; with ``publish_tf`` the
transform left optical frame -> ``target_frame`` on ``/tf`` (where tf2_msgs is installed).
Diagnostics: ``detected``, ``corners`` (left + right), ``reprojection_px``, ``ambiguity`` (near 1:
the board's two planar flips fit alike, ``ambiguous`` true), ``search`` (near_last | whole |
none) and the counters ``frames_detected`` / ``frames_missed``.

The work is :class:`mvg_ros.core.targets.StereoTargetTracker`: the left image searched near the
last frame's corners, the right image's corners predicted from the left pose and refined.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
from geometry_msgs.msg import PoseWithCovarianceStamped

from mvg_ros.core.metrics import quat_from_R
from mvg_ros.core.params import spec
from mvg_ros.core.targets import TARGETS, Board, StereoTargetTracker, TargetPose
from mvg_ros.errors import CalibrationError, ParameterError
from mvg_ros.ros import convert
from mvg_ros.ros.diagnostics import OK, WARN
from mvg_ros.ros.disparity_node import STEREO_INPUTS
from mvg_ros.ros.node_main import spin_node
from mvg_ros.ros.params import declare_params
from mvg_ros.ros.stereo_common import StereoIOParams, StereoNodeBase
from mvg_ros.ros.tf import TfBroadcaster, Transform

__all__ = ['PlanarTargetNode', 'TargetParams', 'NODE_NAME', 'PARAM_CLASSES', 'main']

NODE_NAME = 'planar_target_node'


@dataclasses.dataclass(frozen=True)
class TargetParams:
    """The target and the outputs; all read once at start."""

    target_type: str = spec('chessboard', f'the target: {" | ".join(TARGETS)}', read_only=True)
    target_cols: int = spec(9, 'inner corners along the board rows (OpenCV pattern width)', low=2, high=100,
                            step=1, read_only=True)
    target_rows: int = spec(6, 'inner corners along the board columns (OpenCV pattern height)', low=2,
                            high=100, step=1, read_only=True)
    square_size: float = spec(0.1, 'side of a square (m)', low=0.001, high=10.0, read_only=True)
    marker_size: float = spec(0.075, 'charuco: side of a marker (m), smaller than the square', low=0.0,
                              high=10.0, read_only=True)
    aruco_dictionary: str = spec('DICT_5X5_100', "charuco: the markers' OpenCV ArUco dictionary",
                                 read_only=True)
    target_frame: str = spec('target', 'frame id of the target (the child frame of its TF)', read_only=True)
    publish_tf: bool = spec(True, 'publish left optical frame -> target_frame on /tf (needs tf2_msgs)',
                            read_only=True)

    def board(self) -> Board:
        """The :class:`Board` these parameters describe; ParameterError when they do not make one."""
        try:
            return Board(self.target_type, self.target_cols, self.target_rows, self.square_size,
                         self.marker_size, self.aruco_dictionary)
        except CalibrationError as exc:
            raise ParameterError(str(exc)) from exc


PARAM_CLASSES = (StereoIOParams, TargetParams)


class PlanarTargetNode(StereoNodeBase):
    """The pose of a planar target in the left optical frame; see the module docstring."""

    def __init__(self, node_name: str = NODE_NAME, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self.target_params: TargetParams = declare_params(self, TargetParams)
        self.board = self.target_params.board()
        self.pub_pose = self.create_output(PoseWithCovarianceStamped, 'target_pose')
        self._tf = TfBroadcaster(self, self.diag) if self.target_params.publish_tf else None
        self._tracker: StereoTargetTracker | None = None
        self._tracker_key: tuple[float, ...] | None = None
        for key in ('frames_detected', 'frames_missed'):
            self.diag.counters[key] = 0
        b = self.board
        self.diag.set_value('target', f'{b.target} {b.cols}x{b.rows} inner corners, square {b.square_m} m')
        self.start(STEREO_INPUTS)

    def process(self, msgs: tuple[Any, ...]) -> bool:
        """Find the target in one synchronised pair and publish its pose."""
        left_img, right_img, left_info, right_info = msgs
        frame = self.stereo_frame(left_img, right_img, left_info, right_info)
        if frame is None or self.skip_repeated(frame.stamp_ns):
            return False
        m = frame.model
        key = (m.fx, m.fy, m.cx, m.cy, m.baseline_m, m.delta_cx)
        if key != self._tracker_key:  # a new calibration: a tracker for it
            K = np.array([[m.fx, 0.0, m.cx], [0.0, m.fy, m.cy], [0.0, 0.0, 1.0]])
            self._tracker = StereoTargetTracker(self.board, K, m.baseline_m, delta_cx=m.delta_cx)
            self._tracker_key = key
        assert self._tracker is not None
        result = self._tracker.update(frame.left_gray, frame.right_gray)
        self.diag.set_value('search', result.search)
        pose = result.pose
        if pose is None:
            self.diag.count('frames_missed')
            self.diag.set_value('detected', 'false')
            self.diag.set_value('corners', 0)
            return True
        self.diag.count('frames_detected')
        self.diag.set_value('detected', 'true')
        self.diag.set_value('corners', pose.corners)
        self.diag.set_value('reprojection_px', f'{pose.rms_px:.3f}')
        self.diag.set_value('ambiguity', f'{pose.ambiguity:.3f}')
        self.diag.set_value('ambiguous', str(pose.ambiguous).lower())
        if pose.ambiguous:
            self.diag.set_condition('ambiguity', WARN, 'the two planar flips of the target fit alike: '
                                                      'its tilt is uncertain (tilt it, or bring it nearer)')
        else:
            self.diag.set_condition('ambiguity', OK)
        self.pub_pose.publish(pose_message(pose, frame.stamp_ns, frame.frame_id))
        if self._tf is not None:
            self._tf.send([Transform(frame.stamp_ns, frame.frame_id, self.target_params.target_frame,
                                     pose.T_cam_target)])
        return True


def pose_message(pose: TargetPose, stamp_ns: int, frame_id: str) -> PoseWithCovarianceStamped:
    """A PoseWithCovarianceStamped of ``pose`` (``T_cam_target``, covariance in ROS order)."""
    msg = PoseWithCovarianceStamped()
    msg.header = convert.make_header(stamp_ns, frame_id)
    T = pose.T_cam_target
    p = msg.pose.pose.position
    p.x, p.y, p.z = (float(v) for v in T[:3, 3])
    q = quat_from_R(T[:3, :3])
    o = msg.pose.pose.orientation
    o.x, o.y, o.z, o.w = (float(v) for v in q)
    msg.pose.covariance = np.asarray(pose.covariance, np.float64).reshape(36)
    return msg


def main(args: list[str] | None = None) -> None:
    """Console script ``planar_target_node``."""
    spin_node(PlanarTargetNode, args)
