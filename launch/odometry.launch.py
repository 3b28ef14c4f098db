r"""Visual odometry only: stereo.launch.py without the disparity and point-cloud nodes.

    ros2 launch mvg_ros odometry.launch.py left_image:=/cam/left/image_rect \
        right_image:=/cam/right/image_rect left_camera_info:=/cam/left/camera_info \
        right_camera_info:=/cam/right/camera_info

Takes every argument of stereo.launch.py (``namespace``, the four topics, ``rectify``,
``odometry_params_file``, ``use_sim_time``); the included file declares them.
"""

from launch.actions import IncludeLaunchDescription
from launch.launch_description_sources import PythonLaunchDescriptionSource
from launch.substitutions import PathJoinSubstitution
from launch_ros.substitutions import FindPackageShare

from launch import LaunchDescription


def generate_launch_description():
    """stereo.launch.py with disparity:=false point_cloud:=false."""
    stereo = PathJoinSubstitution([FindPackageShare('mvg_ros'), 'launch', 'stereo.launch.py'])
    return LaunchDescription([
        IncludeLaunchDescription(
            PythonLaunchDescriptionSource(stereo),
            launch_arguments={'disparity': 'false', 'point_cloud': 'false'}.items(),
        )
    ])
