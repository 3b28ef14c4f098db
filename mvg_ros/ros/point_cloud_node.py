"""Point-cloud node: stereo_image_proc's PointCloudNode interface.

Subscribes (relative names, sync of all four): ``left/image_rect_color`` (sensor_msgs/Image
mono8, mono16, bgr8 or rgb8), ``left/camera_info``, ``right/camera_info``, ``disparity``
(stereo_msgs/DisparityImage). Publishes ``points2`` (sensor_msgs/PointCloud2, organized
HxW in the left camera optical frame, metres, NaN xyz for invalid pixels; fields x y z rgb,
or x y z only when ``use_color`` is false; with ``avoid_point_cloud_padding`` 16-byte points
(12 without colour), else stereo_image_proc's padded 32-byte layout (16 without colour)).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
from sensor_msgs.msg import CameraInfo, Image, PointCloud2
from stereo_msgs.msg import DisparityImage

from mvg_ros.core.camera import StereoCameraModel
from mvg_ros.core.params import spec
from mvg_ros.core.stereo import disparity_to_xyz
from mvg_ros.errors import ConversionError
from mvg_ros.ros import convert
from mvg_ros.ros.node_main import spin_node
from mvg_ros.ros.params import declare_params, on_params_change
from mvg_ros.ros.stereo_common import StereoIOParams, StereoNodeBase

__all__ = ['PointCloudNode', 'CloudParams', 'make_cloud', 'NODE_NAME', 'PARAM_CLASSES', 'main']


@dataclasses.dataclass(frozen=True)
class CloudParams:
    """stereo_image_proc's point-cloud parameters (may change at run time)."""

    avoid_point_cloud_padding: bool = spec(
        False, 'write 16-byte points (x y z rgb) instead of the padded 32-byte layout'
    )
    use_color: bool = spec(True, 'add an rgb field coloured from the left image (false: x y z only)')


NODE_NAME = 'point_cloud_node'
PARAM_CLASSES = (StereoIOParams, CloudParams)


def make_cloud(
    model: StereoCameraModel,
    disparity_px: np.ndarray,
    rgb: np.ndarray | None,
    stamp_ns: int,
    frame_id: str,
    params: CloudParams,
    out: PointCloud2 | None = None,
) -> PointCloud2:
    """The organized cloud (HxW, left optical frame, metres, NaN invalid) of one disparity image.

    ``rgb``: uint8 (H,W,3) R,G,B (:func:`mvg_ros.ros.convert.to_rgb8`) or None. The layout is
    stereo_image_proc's (:func:`mvg_ros.ros.convert.cloud_fields`): the rgb field only with
    ``use_color``, 16-byte points with ``avoid_point_cloud_padding``. ``out``: the cloud of the
    previous frame, refilled in place when size and layout match (rclpy's publish copies it).
    """
    xyz = disparity_to_xyz(disparity_px, model)  # planes: no interleaved copy
    colour = rgb if params.use_color else None
    return convert.points_to_cloud(
        xyz, stamp_ns, frame_id, rgb=colour, pad=not params.avoid_point_cloud_padding, out=out
    )


class PointCloudNode(StereoNodeBase):
    """Organized xyz+rgb cloud from a disparity image and the left colour image."""

    def __init__(self, node_name: str = NODE_NAME, **kwargs: Any) -> None:
        inputs = [
            ('left/image_rect_color', Image),
            ('left/camera_info', CameraInfo),
            ('right/camera_info', CameraInfo),
            ('disparity', DisparityImage),
        ]
        super().__init__(node_name, **kwargs)
        self.cloud_params: CloudParams = declare_params(self, CloudParams)
        on_params_change(self, CloudParams, lambda: self.cloud_params, self._apply_params)
        self.pub_points = self.create_output(PointCloud2, 'points2')
        self._cloud_msg: PointCloud2 | None = None  # refilled per frame (publish copies it)
        self.start(inputs)

    def _apply_params(self, params: CloudParams) -> None:
        self.cloud_params = params

    def process(self, msgs: tuple[Any, ...]) -> bool:
        """Build and publish the cloud of one synchronised (image, infos, disparity) set."""
        image_msg, left_info, right_info, disparity_msg = msgs
        model = self.stereo_model(left_info, right_info, image_msg.header.frame_id)
        if model is None or self.skip_repeated(convert.stamp_to_ns(disparity_msg.header.stamp)):
            return False
        disparity_px, _ = convert.msg_to_disparity(disparity_msg, topic=self.topic_name('disparity'))
        image = self.image_array(image_msg, 'left/image_rect_color', model, 'left')
        if disparity_px.shape != image.shape[:2]:
            raise ConversionError(
                f'{self.topic_name("disparity")}: {disparity_px.shape[1]}x{disparity_px.shape[0]} '
                f'differs from the image {image.shape[1]}x{image.shape[0]}'
            )
        rgb = convert.to_rgb8(image, image_msg.encoding) if self.cloud_params.use_color else None
        header = disparity_msg.header  # as stereo_image_proc: the cloud carries the disparity's header
        stamp_ns = convert.stamp_to_ns(header.stamp)
        self._cloud_msg = make_cloud(
            model, disparity_px, rgb, stamp_ns, header.frame_id, self.cloud_params, out=self._cloud_msg
        )
        self.pub_points.publish(self._cloud_msg)
        return True


def main(args: list[str] | None = None) -> None:
    """Console script ``point_cloud_node``."""
    spin_node(PointCloudNode, args)
