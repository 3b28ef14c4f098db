<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>mvg_ros</name>
  <version>0.1.0</version>
  <description>Stereo disparity, depth and point-cloud nodes for ROS 2 Jazzy (a drop-in superset of stereo_image_proc) and a stereo visual-odometry node with a GTSAM fixed-lag backend, with a lockstep bag replay runner, a synthetic stereo world with exact ground truth, dataset converters (KITTI, EuRoC, Middlebury), evaluation, headless reports and a Foxglove WebSocket server for live viewing.</description>
  <maintainer email="mvg_ros@example.com">mvg_ros developers</maintainer>
  <license>Apache-2.0</license>

  <!-- ROS packages (the Jazzy wheels in a venv: ros-jazzy-rclpy, ros-jazzy-common-interfaces) -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>stereo_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <!-- launch/stereo.launch.py -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <!-- Python libraries with rosdep keys in rosdistro's rosdep/python.yaml -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <!-- the GTSAM backend (core/backend.py); gtsam is released into the ROS distributions -->
  <exec_depend>gtsam</exec_depend>
  <!-- pip-only libraries that rosdistro has no key for: defined in rosdep.yaml at this package's
       root (add it as a rosdep source; README "ROS workspace") -->
  <exec_depend>python3-rosbags-pip</exec_depend>
  <exec_depend>python3-rerun-sdk-pip</exec_depend>
  <exec_depend>python3-foxglove-sdk-pip</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-websockets-pip</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
