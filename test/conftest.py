"""Test-suite guard rails: DDS stays on loopback, each run in its own DDS domain.

These variables are set before anything imports rclpy (conftest loads first), so every
in-process participant of the suite discovers only this machine, and two suites running at
once on one machine (or a live robot on domain 0) never see each other.
"""

import os
import random

import pytest

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', str(random.SystemRandom().randint(1, 101)))
os.environ.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')

from mvg_ros.ros.dds import default_fastdds_profile  # noqa: E402  (no rclpy: only sets the variable)

default_fastdds_profile()  # every participant of the suite with the profile the tools use


@pytest.fixture
def context():
    """A private, initialised rclpy Context for one test (shut down afterwards)."""
    import rclpy
    from rclpy.context import Context

    ctx = Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.try_shutdown(context=ctx)
