"""Pure algorithms: numpy, OpenCV and GTSAM only. Never imports rclpy or rosbags."""
