"""Stereo pipeline of mvg_ros for a ROS 2 Jazzy workspace: disparity, point cloud, visual odometry.

    ros2 launch mvg_ros stereo.launch.py
    ros2 launch mvg_ros stereo.launch.py namespace:=front odometry:=false use_sim_time:=true
    ros2 launch mvg_ros stereo.launch.py disparity_params_file:=/path/my_disparity.yaml

Each node reads its parameter file (default: the package's ``config/<node>.yaml``, every
parameter with its default and a comment) and runs in ``namespace`` with relative topic names
(``left/image_rect``, ``right/image_rect``, ``left/camera_info``, ``right/camera_info`` in;
``disparity``, ``points2``, ``odom`` ... out), as stereo_image_proc's nodes do. Remap a camera
driver's topics onto them with ``ros2 launch ... --ros-args`` or your own launch file.
"""

from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

from launch import LaunchDescription

PACKAGE = 'mvg_ros'
#: (executable = node name, launch argument of its parameter file, config file)
NODES = (
    ('disparity_node', 'disparity_params_file', 'disparity_node.yaml'),
    ('point_cloud_node', 'point_cloud_params_file', 'point_cloud_node.yaml'),
    ('stereo_odometry_node', 'odometry_params_file', 'stereo_odometry_node.yaml'),
)


def generate_launch_description():
    """Declare the arguments and the three nodes."""
    share = FindPackageShare(PACKAGE)
    arguments = [
        DeclareLaunchArgument('namespace', default_value='stereo', description='namespace of every node'),
        DeclareLaunchArgument(
            'use_sim_time', default_value='false', description='follow /clock (bag replay)'
        ),
        DeclareLaunchArgument(
            'odometry', default_value='true', description='also start stereo_odometry_node'
        ),
    ]
    arguments += [
        DeclareLaunchArgument(
            argument,
            default_value=PathJoinSubstitution([share, 'config', config]),
            description=f'parameter file of {executable}',
        )
        for executable, argument, config in NODES
    ]
    nodes = [
        Node(
            package=PACKAGE,
            executable=executable,
            name=executable,
            namespace=LaunchConfiguration('namespace'),
            parameters=[LaunchConfiguration(argument), {'use_sim_time': LaunchConfiguration('use_sim_time')}],
            output='screen',
            condition=IfCondition(LaunchConfiguration('odometry'))
            if executable == 'stereo_odometry_node'
            else None,
        )
        for executable, argument, _ in NODES
    ]
    return LaunchDescription(arguments + nodes)
