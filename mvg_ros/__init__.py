"""mvg_ros: stereo and visual-odometry nodes for ROS 2 Jazzy.

Subpackages: ``core`` (numpy/OpenCV/GTSAM only, never rclpy or rosbags), ``ros`` (rclpy
conversion, sync, parameters, nodes), ``bag`` (rosbags I/O, converters, replay runner),
``report`` (headless inspection), ``bench`` (benchmarks printing ratios).

Importing it first (every entry point does) limits the BLAS library numpy loads to one thread
unless ``OPENBLAS_NUM_THREADS`` / ``OMP_NUM_THREADS`` / ``MKL_NUM_THREADS`` are set already: every
matrix here is small (normal equations of 6-8 unknowns, 3x3 per feature), so extra BLAS threads
only spin after each call, and on two cores the odometry node, its backend process and a bag
player then starved each other (measured: live KITTI at 1x lost every other frame with
OpenBLAS's default two threads, none of 51 with one).
"""

import os as _os

for _name in ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS'):
    _os.environ.setdefault(_name, '1')

__version__ = '0.1.0'
