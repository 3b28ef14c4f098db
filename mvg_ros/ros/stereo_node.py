"""Combined stereo node: disparity, depth and point cloud in one node with one sync.

Subscribes ``left/image_rect``, ``right/image_rect``, ``left/camera_info``,
``right/camera_info`` and, with ``color_input: true``, ``left/image_rect_color`` in the same
sync (otherwise the cloud colour comes from ``left/image_rect``, grey for mono input).
Publishes what :class:`~mvg_ros.ros.disparity_node.DisparityNode` publishes (``disparity``,
``depth``, ``disparity/image``) plus ``points2`` as
:class:`~mvg_ros.ros.point_cloud_node.PointCloudNode` does, from the same disparity array
(no DisparityImage round trip).
"""

from __future__ import annotations

import dataclasses
from typing import Any

from sensor_msgs.msg import Image, PointCloud2

from mvg_ros.core.disparity_range import RangeAutoParams
from mvg_ros.core.params import spec
from mvg_ros.core.stereo import StereoParams
from mvg_ros.ros import convert
from mvg_ros.ros.disparity_node import STEREO_INPUTS, DisparityNode
from mvg_ros.ros.node_main import spin_node
from mvg_ros.ros.params import declare_params, on_params_change
from mvg_ros.ros.point_cloud_node import CloudParams, make_cloud
from mvg_ros.ros.stereo_common import StereoIOParams

__all__ = ['StereoNode', 'StereoNodeParams', 'NODE_NAME', 'PARAM_CLASSES', 'main']


@dataclasses.dataclass(frozen=True)
class StereoNodeParams:
    """Inputs of the combined node (read once at start)."""

    color_input: bool = spec(
        False,
        'also synchronise left/image_rect_color for the cloud colour (false: colour from left/image_rect)',
        read_only=True,
    )


NODE_NAME = 'stereo_node'
PARAM_CLASSES = (StereoIOParams, StereoParams, RangeAutoParams, StereoNodeParams, CloudParams)


class StereoNode(DisparityNode):
    """Disparity + depth + points2 from one synchronised stereo pair."""

    def __init__(self, node_name: str = NODE_NAME, **kwargs: Any) -> None:
        super().__init__(node_name, subscribe=False, **kwargs)
        self.node_params: StereoNodeParams = declare_params(self, StereoNodeParams)
        self.cloud_params: CloudParams = declare_params(self, CloudParams)
        on_params_change(self, CloudParams, lambda: self.cloud_params, self._apply_cloud_params)
        self.pub_points = self.create_output(PointCloud2, 'points2')
        self._cloud_msg: PointCloud2 | None = None  # refilled per frame (publish copies it)
        colour = [('left/image_rect_color', Image)] if self.node_params.color_input else []
        self.start([*STEREO_INPUTS, *colour])

    def _apply_cloud_params(self, params: CloudParams) -> None:
        self.cloud_params = params

    def process(self, msgs: tuple[Any, ...]) -> bool:
        """Match one pair; publish disparity, depth, colour view and the cloud."""
        frame = self.stereo_frame(*msgs[:4])
        if frame is None or self.skip_repeated(frame.stamp_ns):
            return False
        disparity_px = self.match(frame)
        self.publish_disparity(frame, disparity_px)
        if not self.wanted(self.pub_points):
            return True
        rgb = None
        if self.cloud_params.use_color:
            if self.node_params.color_input:
                colour_msg = msgs[4]
                image = self.image_array(colour_msg, 'left/image_rect_color', frame.model, 'left')
                rgb = convert.to_rgb8(image, colour_msg.encoding)
            else:
                rgb = convert.to_rgb8(frame.left_image, frame.left_encoding)
        self._cloud_msg = make_cloud(
            frame.model, disparity_px, rgb, frame.stamp_ns, frame.frame_id, self.cloud_params,
            out=self._cloud_msg,
        )  # fmt: skip
        self.pub_points.publish(self._cloud_msg)
        return True


def main(args: list[str] | None = None) -> None:
    """Console script ``stereo_node``."""
    spin_node(StereoNode, args)
