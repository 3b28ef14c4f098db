"""mvg_ros: stereo and visual-odometry nodes for ROS 2 Jazzy.

Subpackages: ``core`` (numpy/OpenCV/GTSAM only, never rclpy or rosbags), ``ros`` (rclpy
conversion, sync, parameters, nodes), ``bag`` (rosbags I/O, converters, replay runner),
``report`` (headless inspection), ``bench`` (benchmarks printing ratios).
"""

__version__ = '0.1.0'
