"""TF of the odometry (REP-105): which transforms, and geometry_msgs/TransformStamped built for any binding.

One definition serves the live node (rclpy messages, published on ``/tf`` and ``/tf_static`` when
tf2_msgs is installed) and the recorder's derived TF (:mod:`mvg_ros.bag.frames`, rosbags messages
written into bags): :func:`rig_transforms` and :func:`odometry_transform` say which transforms;
:func:`transform_stamped` builds the message from a mapping of type names to classes (rclpy's via
:func:`rclpy_types`, or a rosbags type store's ``types``), so both paths make the same fields from
the same numbers. :class:`TfBroadcaster` publishes them from a node (rclpy imported only there).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import numpy as np

from mvg_ros.core.metrics import quat_from_R

__all__ = [
    'Transform',
    'odometry_transform',
    'rig_transforms',
    'transform_stamped',
    'rclpy_types',
    'tf_message_class',
    'TfBroadcaster',
]

_TYPES = ('std_msgs/msg/Header', 'builtin_interfaces/msg/Time', 'geometry_msgs/msg/TransformStamped',
          'geometry_msgs/msg/Transform', 'geometry_msgs/msg/Vector3', 'geometry_msgs/msg/Quaternion')


class Transform(NamedTuple):
    """``T_parent_child`` (4x4, metres) at ``stamp_ns``."""

    stamp_ns: int
    parent: str
    child: str
    T: np.ndarray


def odometry_transform(stamp_ns: int, odom_frame: str, base_frame: str, T_odom_base: np.ndarray) -> Transform:
    """``odom -> base_link``: the body pose in odom (what ``odom`` carries)."""
    return Transform(int(stamp_ns), odom_frame, base_frame, np.asarray(T_odom_base, np.float64))


def rig_transforms(
    stamp_ns: int, base_frame: str, left_frame: str, right_frame: str, T_base_cam: np.ndarray,
    baseline_m: float,
) -> list[Transform]:
    """The static rig: ``base_link -> left optical`` (the extrinsic) and ``left -> right optical``.

    The rectified optical frames share their orientation, the right one ``baseline_m`` along the
    left's x (right P[0,3] = -fx * baseline).
    """
    T_lr = np.eye(4)
    T_lr[0, 3] = float(baseline_m)
    return [
        Transform(int(stamp_ns), base_frame, left_frame, np.asarray(T_base_cam, np.float64)),
        Transform(int(stamp_ns), left_frame, right_frame, T_lr),
    ]


def transform_stamped(types: Mapping[str, Callable[..., Any]], tf: Transform) -> Any:
    """A geometry_msgs/TransformStamped of ``tf``, made with the classes ``types`` names."""
    sec, nanosec = divmod(int(tf.stamp_ns), 1_000_000_000)
    q = quat_from_R(tf.T[:3, :3])
    return types['geometry_msgs/msg/TransformStamped'](
        header=types['std_msgs/msg/Header'](
            stamp=types['builtin_interfaces/msg/Time'](sec=sec, nanosec=nanosec), frame_id=tf.parent
        ),
        child_frame_id=tf.child,
        transform=types['geometry_msgs/msg/Transform'](
            translation=types['geometry_msgs/msg/Vector3'](
                x=float(tf.T[0, 3]), y=float(tf.T[1, 3]), z=float(tf.T[2, 3])
            ),
            rotation=types['geometry_msgs/msg/Quaternion'](
                x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])
            ),
        ),
    )


def rclpy_types() -> dict[str, Any]:
    """The rclpy message classes :func:`transform_stamped` needs."""
    from builtin_interfaces.msg import Time
    from geometry_msgs.msg import Quaternion, Transform, TransformStamped, Vector3
    from std_msgs.msg import Header

    classes = (Header, Time, TransformStamped, Transform, Vector3, Quaternion)
    return dict(zip(_TYPES, classes, strict=True))


def tf_message_class() -> Any | None:
    """The tf2_msgs/msg/TFMessage class of rclpy, or None where tf2_msgs is not installed (no wheel here)."""
    try:
        from tf2_msgs.msg import TFMessage
    except ImportError:
        return None
    return TFMessage


class TfBroadcaster:
    """``/tf`` and ``/tf_static`` publishers of a node, where tf2_msgs is installed.

    Without tf2_msgs (no wheel of it here) nothing is published: the diagnostics value ``tf``
    and one log line say so. ``/tf_static`` is latched (transient local), as tf2's static
    broadcaster's.
    """

    def __init__(self, node: Any, diag: Any) -> None:
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

        self._message = tf_message_class()
        if self._message is None:
            diag.set_value('tf', 'not published: tf2_msgs is not installed')
            node.get_logger().info(
                'publish_tf: tf2_msgs is not installed, so /tf and /tf_static are not published '
                '(a ROS 2 install has it; mvg-ros run derives them into its recordings)'
            )
            return
        latched = QoSProfile(
            depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
        )
        self._types = rclpy_types()
        self._tf = node.create_publisher(self._message, '/tf', 100)
        self._tf_static = node.create_publisher(self._message, '/tf_static', latched)
        diag.set_value('tf', 'published')

    @property
    def active(self) -> bool:
        """True when the transforms are published (tf2_msgs is installed)."""
        return self._message is not None

    def send(self, transforms: list[Transform]) -> None:
        """Publish ``transforms`` on ``/tf``."""
        if self._message is not None:
            msgs = [transform_stamped(self._types, t) for t in transforms]
            self._tf.publish(self._message(transforms=msgs))

    def send_static(self, transforms: list[Transform]) -> None:
        """Publish ``transforms`` on ``/tf_static`` (latched: the last one reaches late subscribers)."""
        if self._message is not None:
            msgs = [transform_stamped(self._types, t) for t in transforms]
            self._tf_static.publish(self._message(transforms=msgs))
