"""Derived TF: ``/tf_static`` and ``/tf`` (tf2_msgs/TFMessage) from camera_info, odometry and ground truth.

tf2 and tf2_msgs have no wheel here, so no node can publish TF (the odometry node does where
tf2_msgs is installed, with the same builder, :mod:`mvg_ros.ros.tf`). :class:`FrameDeriver` makes the
transforms a viewer needs from messages that exist, as CDR bytes written with rosbags (the
Jazzy type store has tf2_msgs/msg/TFMessage). These messages are *derived*: nothing on the robot
published them. The recorder of `mvg-ros run` writes them into the output bag and the Foxglove
server of `mvg-ros view` / `mvg-ros up --foxglove` sends them.

- ``/tf_static``: ``base_link -> <left optical>`` from the camera extrinsic (the odometry
  node's ``camera_*`` parameters; by default the camera at the base origin looking along x),
  ``<left optical> -> <right optical>`` = (baseline, 0, 0) from the right camera_info's P (the
  rectified frames share their orientation); frame ids from the camera_info headers. With
  ground truth also ``odom -> odom_gt`` (below). Sent again whenever the set grows.
- ``/tf``: ``odom -> base_link`` from each estimated odometry (a nav_msgs/Odometry topic named
  ``odom``: its frame_id -> child_frame_id at its header stamp).
- Ground truth gets frames of its own, so estimate and truth show side by side:
  ``odom_gt -> <child>_gt`` (e.g. ``stereo_left_optical_gt``) from each ``/ground_truth/odom``
  (a ground truth in another frame, e.g. EuRoC's ``world``, keeps that name), and the static
  ``odom -> odom_gt`` places the first true camera pose where the estimate starts (base_link at
  the odom origin, the camera at its extrinsic): ``T_odom_gt = T_base_cam @ inv(T_gt_cam[0])``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from mvg_ros.ros.tf import Transform, rig_transforms, transform_stamped
from mvg_ros.topics import GT_ODOM, ODOM_FRAME

__all__ = [
    'TF_TOPIC',
    'TF_STATIC_TOPIC',
    'TF_TYPE',
    'GT_SUFFIX',
    'R_BASE_OPTICAL',
    'FrameDeriver',
    'tf_message',
]

TF_TOPIC = '/tf'
TF_STATIC_TOPIC = '/tf_static'
TF_TYPE = 'tf2_msgs/msg/TFMessage'
GT_SUFFIX = '_gt'
#: optical axes (z forward, x right, y down) in a body frame (x forward, y left, z up)
R_BASE_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])

_CAMERA_INFO = 'sensor_msgs/msg/CameraInfo'
_ODOMETRY = 'nav_msgs/msg/Odometry'


def _store() -> Any:
    from mvg_ros.bag.io import TYPESTORE

    return TYPESTORE


def _pose_matrix(pose: Any) -> np.ndarray | None:
    """4x4 of a geometry_msgs/Pose; None if it is not finite or its quaternion has no direction."""
    from mvg_ros.errors import MvgError
    from mvg_ros.ros.convert import pose_to_matrix

    try:
        return pose_to_matrix(pose)
    except MvgError:
        return None


def _transform(stamp_ns: int, parent: str, child: str, T: np.ndarray) -> Any:
    """A rosbags geometry_msgs/TransformStamped (the same builder as the live node's, mvg_ros.ros.tf)."""
    return transform_stamped(_store().types, Transform(stamp_ns, parent, child, T))


def tf_message(transforms: Sequence[Any]) -> bytes:
    """CDR of a tf2_msgs/TFMessage holding ``transforms`` (rosbags TransformStamped)."""
    store = _store()
    return bytes(store.serialize_cdr(store.types[TF_TYPE](transforms=list(transforms)), TF_TYPE))


def _stamp_ns(header: Any) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


class FrameDeriver:
    """Feed it messages (:meth:`observe`); it returns the derived TF messages to send or record.

    ``T_base_cam``: the left optical frame in ``base_frame`` (4x4; default: at the origin, looking
    along x). ``odom_frame``/``base_frame`` name the estimate's frames (the odometry node's
    ``odom_frame``/``base_frame`` parameters). ``ground_truth_only``: derive only the ground truth's
    frames (a node publishes ``/tf`` and ``/tf_static`` of the estimate itself).
    """

    def __init__(
        self,
        T_base_cam: np.ndarray | None = None,  # noqa: N803 - the pose's name
        base_frame: str = 'base_link',
        odom_frame: str = ODOM_FRAME,
        gt_topic: str = GT_ODOM,
        ground_truth_only: bool = False,
    ) -> None:
        self.T_base_cam = np.eye(4) if T_base_cam is None else np.asarray(T_base_cam, dtype=float)
        if T_base_cam is None:
            self.T_base_cam[:3, :3] = R_BASE_OPTICAL
        self.base_frame = base_frame
        self.odom_frame = odom_frame
        self.gt_topic = gt_topic
        self.ground_truth_only = ground_truth_only  # a node publishes the estimate's TF itself
        self._infos: dict[str, Any] = {}
        self._static: dict[str, Any] = {}  # child frame -> TransformStamped
        self._gt_parent: str | None = None

    @staticmethod
    def wants(topic: str, msgtype: str) -> bool:
        """True for the messages :meth:`observe` derives transforms from."""
        if msgtype == _CAMERA_INFO:
            return topic.endswith(('left/camera_info', 'right/camera_info'))
        return msgtype == _ODOMETRY and (topic.rsplit('/', 1)[-1] == 'odom')

    def observe(self, topic: str, msgtype: str, data: bytes, stamp_ns: int) -> list[tuple[str, bytes]]:
        """Derived ``(tf topic, CDR)`` pairs caused by this message (often none)."""
        if not self.wants(topic, msgtype):
            return []
        msg = _store().deserialize_cdr(bytes(data), msgtype)
        if topic == self.gt_topic:
            return self._ground_truth(msg, stamp_ns)
        if self.ground_truth_only:
            return []
        if msgtype == _CAMERA_INFO:
            return self._camera_info(topic, msg, stamp_ns)
        T = _pose_matrix(msg.pose.pose)
        if T is None:
            return []
        return [
            (
                TF_TOPIC,
                tf_message([_transform(_stamp_ns(msg.header), msg.header.frame_id, msg.child_frame_id, T)]),
            )
        ]

    def static_message(self) -> bytes:
        """The current ``/tf_static`` content."""
        return tf_message([self._static[k] for k in sorted(self._static)])

    def _camera_info(self, topic: str, msg: Any, stamp_ns: int) -> list[tuple[str, bytes]]:
        side = 'left' if topic.endswith('left/camera_info') else 'right'
        self._infos[side] = msg
        left, right = self._infos.get('left'), self._infos.get('right')
        if left is None or right is None:
            return []
        fx = float(right.p[0])
        baseline = -float(right.p[3]) / fx if fx > 0 else math.nan
        left_frame, right_frame = left.header.frame_id, right.header.frame_id
        if not (left_frame and right_frame and math.isfinite(baseline)):
            return []
        rig = rig_transforms(stamp_ns, self.base_frame, left_frame, right_frame, self.T_base_cam, baseline)
        return self._add_static({tf.child: transform_stamped(_store().types, tf) for tf in rig})

    def _add_static(self, transforms: dict[str, Any]) -> list[tuple[str, bytes]]:
        changed = False
        for child, tf in transforms.items():
            old = self._static.get(child)
            if old is None or old.header.frame_id != tf.header.frame_id or old.transform != tf.transform:
                self._static[child] = tf
                changed = True
        return [(TF_STATIC_TOPIC, self.static_message())] if changed else []

    def _ground_truth(self, msg: Any, stamp_ns: int) -> list[tuple[str, bytes]]:
        T = _pose_matrix(msg.pose.pose)
        if T is None:
            return []
        out: list[tuple[str, bytes]] = []
        if self._gt_parent is None:
            frame = msg.header.frame_id or self.odom_frame
            self._gt_parent = self.odom_frame + GT_SUFFIX if frame == self.odom_frame else frame
            T_odom_gt = self.T_base_cam @ np.linalg.inv(T)
            out += self._add_static(
                {self._gt_parent: _transform(stamp_ns, self.odom_frame, self._gt_parent, T_odom_gt)}
            )
        child = (msg.child_frame_id or 'ground_truth') + GT_SUFFIX
        out.append((TF_TOPIC, tf_message([_transform(_stamp_ns(msg.header), self._gt_parent, child, T)])))
        return out
