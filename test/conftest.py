"""Test-suite guard rails: DDS stays on loopback, each run (each xdist worker) in its own DDS domain.

These variables are set before anything imports rclpy (conftest loads first), so every
in-process participant of the suite discovers only this machine, and two suites running at
once on one machine (or a live robot on domain 0) never see each other.
"""

import os
import random

import pytest

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', str(random.SystemRandom().randint(1, 101)))
if (_worker := os.environ.get('PYTEST_XDIST_WORKER', '')).startswith('gw'):
    # `pytest -n N`: the workers inherit the controller's domain; each takes a domain of its own, or
    # the in-process DDS tests of two workers (same topics, same machine) would hear each other
    os.environ['ROS_DOMAIN_ID'] = str((int(os.environ['ROS_DOMAIN_ID']) + int(_worker[2:])) % 101 + 1)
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
