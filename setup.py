"""ament_python / pip set-up of mvg_ros: console scripts for every node and the CLI."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'mvg_ros'

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*']),
    package_data={PACKAGE: ['py.typed', 'ros/fastdds_localhost.xml']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/config', sorted(glob('config/*.yaml') + glob('config/*.json'))),
        ('share/' + PACKAGE + '/launch', sorted(glob('launch/*.launch.py'))),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='mvg_ros developers',
    maintainer_email='mvg_ros@example.com',
    description=(
        'Stereo disparity, depth and point-cloud nodes (a superset of stereo_image_proc) and a stereo '
        'visual-odometry node with a GTSAM fixed-lag backend for ROS 2 Jazzy; a bag replay runner, '
        'synthetic data with ground truth, dataset converters, evaluation, headless reports and a '
        'Foxglove WebSocket server for live viewing.'
    ),
    license='Apache-2.0',
    python_requires='>=3.10',
    entry_points={
        'console_scripts': [
            'mvg-ros = mvg_ros.cli:main',
            'disparity_node = mvg_ros.ros.disparity_node:main',
            'point_cloud_node = mvg_ros.ros.point_cloud_node:main',
            'stereo_node = mvg_ros.ros.stereo_node:main',
            'stereo_odometry_node = mvg_ros.ros.odometry_node:main',
            'planar_target_node = mvg_ros.ros.planar_target_node:main',
        ],
    },
)
