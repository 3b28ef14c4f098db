"""rclpy layer: message <-> array conversion, time sync, parameters, QoS, the nodes."""
