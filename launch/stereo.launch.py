r"""Stereo pipeline of mvg_ros for a ROS 2 Jazzy workspace: disparity, point cloud, visual odometry.

    ros2 launch mvg_ros stereo.launch.py
    ros2 launch mvg_ros stereo.launch.py namespace:=front odometry:=false use_sim_time:=true
    ros2 launch mvg_ros stereo.launch.py \
        left_image:=/zed/zed_node/left/image_rect_gray right_image:=/zed/zed_node/right/image_rect_gray \
        left_camera_info:=/zed/zed_node/left/camera_info right_camera_info:=/zed/zed_node/right/camera_info
    ros2 launch mvg_ros stereo.launch.py rectify:=true left_image:=/cam/left/image_raw ...

Arguments (``ros2 launch mvg_ros stereo.launch.py --show-args`` lists them): ``namespace`` of every
node; the camera's topics ``left_image``, ``right_image``, ``left_camera_info``,
``right_camera_info`` (remapped onto the nodes' ``left/image_rect``, ``right/image_rect``,
``left/camera_info``, ``right/camera_info``; relative names resolve in ``namespace``) and
``left_color_image`` (the point cloud's colours, as stereo_image_proc: ``left/image_rect_color``;
give ``left_image`` for grey points); ``rectify`` (the images
are raw: every node undistorts and rectifies them with the camera_info D, R, P); which nodes
(``disparity``, ``point_cloud``, ``odometry``); each node's parameter file (default: the package's
``config/<node>.yaml``, every parameter with its default and a comment); ``use_sim_time``.
Outputs keep their relative names in ``namespace`` (``disparity``, ``points2``, ``odom`` ...).
"""

from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

from launch import LaunchDescription

PACKAGE = 'mvg_ros'
#: (executable = node name, the launch argument that starts it, of its parameter file, config file)
NODES = (
    ('disparity_node', 'disparity', 'disparity_params_file', 'disparity_node.yaml'),
    ('point_cloud_node', 'point_cloud', 'point_cloud_params_file', 'point_cloud_node.yaml'),
    ('stereo_odometry_node', 'odometry', 'odometry_params_file', 'stereo_odometry_node.yaml'),
)
#: the camera topic arguments: (argument, default, description)
TOPICS = (
    ('left_image', 'left/image_rect', 'left image topic (rectified, or raw with rectify:=true)'),
    ('right_image', 'right/image_rect', 'right image topic (rectified, or raw with rectify:=true)'),
    ('left_camera_info', 'left/camera_info', 'left camera_info topic'),
    ('right_camera_info', 'right/camera_info', 'right camera_info topic'),
    ('left_color_image', 'left/image_rect_color', "the point cloud's colour image (left_image: grey points)"),
)
#: what each node subscribes to -> the launch argument naming the topic it is remapped to
INPUTS = {
    'disparity_node': (
        ('left/image_rect', 'left_image'),
        ('right/image_rect', 'right_image'),
        ('left/camera_info', 'left_camera_info'),
        ('right/camera_info', 'right_camera_info'),
    ),
    'point_cloud_node': (
        ('left/image_rect_color', 'left_color_image'),
        ('left/camera_info', 'left_camera_info'),
        ('right/camera_info', 'right_camera_info'),
    ),
    'stereo_odometry_node': (
        ('left/image_rect', 'left_image'),
        ('right/image_rect', 'right_image'),
        ('left/camera_info', 'left_camera_info'),
        ('right/camera_info', 'right_camera_info'),
    ),
}


def generate_launch_description():
    """Declare the arguments and the three nodes."""
    share = FindPackageShare(PACKAGE)
    arguments = [
        DeclareLaunchArgument('namespace', default_value='stereo', description='namespace of every node'),
        DeclareLaunchArgument(
            'use_sim_time', default_value='false', description='follow /clock (bag replay)'
        ),
        DeclareLaunchArgument(
            'rectify', default_value='false',
            description='the images are raw: undistort and rectify them with the camera_info D, R, P',
        ),
    ]
    arguments += [
        DeclareLaunchArgument(name, default_value=default, description=description)
        for name, default, description in TOPICS
    ]
    arguments += [
        DeclareLaunchArgument(switch, default_value='true', description=f'start {executable}')
        for executable, switch, _, _ in NODES
    ]
    arguments += [
        DeclareLaunchArgument(
            argument,
            default_value=PathJoinSubstitution([share, 'config', config]),
            description=f'parameter file of {executable}',
        )
        for executable, _, argument, config in NODES
    ]
    nodes = [
        Node(
            package=PACKAGE,
            executable=executable,
            name=executable,
            namespace=LaunchConfiguration('namespace'),
            parameters=[
                LaunchConfiguration(argument),
                {
                    'use_sim_time': LaunchConfiguration('use_sim_time'),
                    'rectify': LaunchConfiguration('rectify'),
                },
            ],
            remappings=[(name, LaunchConfiguration(topic)) for name, topic in INPUTS[executable]],
            output='screen',
            condition=IfCondition(LaunchConfiguration(switch)),
        )
        for executable, switch, argument, _ in NODES
    ]
    return LaunchDescription(arguments + nodes)
