"""DDS discovery defaults: keep participants on loopback unless the user chose otherwise.

Every entry point that creates an rclpy context calls :func:`default_to_loopback` before
``rclpy.init()``. A robot that should talk over its network sets
``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET`` (or ``SYSTEM_DEFAULT``) explicitly; that choice wins.
"""

import os

__all__ = ['default_to_loopback']


def default_to_loopback() -> str:
    """Set ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST if unset; return the value in force."""
    return os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
