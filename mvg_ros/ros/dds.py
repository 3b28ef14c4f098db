"""DDS defaults of every mvg_ros entry point: loopback discovery and the shipped Fast DDS profile.

Every entry point that creates an rclpy context calls :func:`default_to_loopback` before
``rclpy.init()``. A robot that should talk over its network sets
``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET`` (or ``SYSTEM_DEFAULT``) explicitly; that choice wins.

With the range LOCALHOST it also points Fast DDS at :data:`FASTDDS_PROFILE`
(``mvg_ros/ros/fastdds_localhost.xml``: shared memory with segments big enough for a KITTI point
cloud in one piece, UDP on 127.0.0.1 only; the file says what and why), unless the user chose a
profile (``FASTRTPS_DEFAULT_PROFILES_FILE`` / ``FASTDDS_DEFAULT_PROFILES_FILE``), another RMW,
or ``MVG_ROS_FASTDDS_PROFILE=0``. Fast DDS reads the profile when a process creates its first
participant, so it applies to the whole process and to the processes it starts.
"""

import os
from pathlib import Path

__all__ = ['FASTDDS_PROFILE', 'default_to_loopback', 'default_fastdds_profile']

FASTDDS_PROFILE = Path(__file__).with_name('fastdds_localhost.xml')
_PROFILE_VARS = ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')
_FASTRTPS = ('', 'rmw_fastrtps_cpp', 'rmw_fastrtps_dynamic_cpp')


def default_to_loopback() -> str:
    """Set ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST if unset (and the Fast DDS profile); return the range."""
    value = os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    default_fastdds_profile()
    return value


def default_fastdds_profile() -> str | None:
    """Point Fast DDS at :data:`FASTDDS_PROFILE` where nothing else was chosen; the profile in force."""
    chosen = next((os.environ[v] for v in _PROFILE_VARS if os.environ.get(v)), None)
    if chosen is not None:
        return chosen
    if (
        os.environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST') != 'LOCALHOST'
        or os.environ.get('RMW_IMPLEMENTATION', '') not in _FASTRTPS
        or os.environ.get('MVG_ROS_FASTDDS_PROFILE', '1') == '0'
    ):
        return None
    os.environ['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(FASTDDS_PROFILE)
    return str(FASTDDS_PROFILE)
