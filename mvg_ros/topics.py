"""Standard topic names and frame ids of mvg_ros bags (synth, convert) and the tools that read them.

Nodes use relative names (``left/image_rect``, ``disparity``); the runner starts them in the
namespace :data:`NAMESPACE`, so their outputs appear as ``/stereo/disparity`` etc. Frames follow
REP-103: optical frames z forward, x right, y down; ``odom`` x forward, y left, z up.
Pure strings: importable from ``mvg_ros.core`` without rclpy or rosbags.
"""

__all__ = [
    'NAMESPACE',
    'LEFT_IMAGE_RECT',
    'RIGHT_IMAGE_RECT',
    'LEFT_IMAGE_RAW',
    'RIGHT_IMAGE_RAW',
    'LEFT_IMAGE_RECT_COLOR',
    'RIGHT_IMAGE_RECT_COLOR',
    'LEFT_CAMERA_INFO',
    'RIGHT_CAMERA_INFO',
    'DISPARITY',
    'GT_ODOM',
    'GT_DISPARITY',
    'GT_MASK_PREFIX',
    'IMU',
    'LEFT_FRAME',
    'RIGHT_FRAME',
    'ODOM_FRAME',
]

NAMESPACE = '/stereo'
LEFT_IMAGE_RECT = '/stereo/left/image_rect'
RIGHT_IMAGE_RECT = '/stereo/right/image_rect'
LEFT_IMAGE_RAW = '/stereo/left/image_raw'
RIGHT_IMAGE_RAW = '/stereo/right/image_raw'
LEFT_IMAGE_RECT_COLOR = '/stereo/left/image_rect_color'
RIGHT_IMAGE_RECT_COLOR = '/stereo/right/image_rect_color'
LEFT_CAMERA_INFO = '/stereo/left/camera_info'
RIGHT_CAMERA_INFO = '/stereo/right/camera_info'
#: the disparity node's output in the runner's default namespace
DISPARITY = '/stereo/disparity'
#: nav_msgs/Odometry, frame_id ODOM_FRAME (or the dataset's world), child_frame_id LEFT_FRAME
GT_ODOM = '/ground_truth/odom'
#: stereo_msgs/DisparityImage of the left camera
GT_DISPARITY = '/ground_truth/disparity'
#: + 'nonocc' | 'all' | 'disc': mono8 evaluation masks (255 = inside), Middlebury bags
GT_MASK_PREFIX = '/ground_truth/mask/'
IMU = '/imu'

LEFT_FRAME = 'stereo_left_optical'
RIGHT_FRAME = 'stereo_right_optical'
ODOM_FRAME = 'odom'
