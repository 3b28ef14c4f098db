"""Disparity node: stereo_image_proc's DisparityNode interface, plus depth and a colour view.

Subscribes (relative names, sync of all four): ``left/image_rect``, ``right/image_rect``
(sensor_msgs/Image mono8, mono16, bgr8 or rgb8), ``left/camera_info``, ``right/camera_info``.
Publishes ``disparity`` (stereo_msgs/DisparityImage, 32FC1, header from the left camera_info,
``f`` = right fx, ``T`` = baseline, ``delta_d`` = 1/16, ``min_disparity``,
``max_disparity`` = min + range - 1, ``valid_window``; invalid pixels below min_disparity),
``depth`` (sensor_msgs/Image 32FC1, metres, left optical frame, NaN invalid) and
``disparity/image`` (bgr8 colour map of the disparity). Algorithm parameters are those of
:class:`mvg_ros.core.stereo.StereoParams` and change at run time through one validated callback.

``preset`` (``compatible`` | ``accuracy``) sets every matcher field to the preset's values; at
start-up fields given a value other than their default (params file, overrides) win over the
preset (so the full ``config/disparity_node.yaml`` plus ``preset: accuracy`` gives the accuracy
preset), and at run time fields set in the same call as ``preset`` win. The ROS parameters are then updated so
``ros2 param get`` shows the values in force.

On its first pair and every ``RANGE_CHECK_EVERY``-th the node measures the pair's disparities
with sparse feature matches (:mod:`mvg_ros.core.disparity_range`); when more than 5 % of them lie
outside ``min_disparity .. min_disparity + disparity_range - 1`` a ``range`` WARN (diagnostics and
a log line) says so and which ``disparity_range`` would cover them.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
from rclpy.parameter import Parameter
from sensor_msgs.msg import CameraInfo, Image
from stereo_msgs.msg import DisparityImage

from mvg_ros.core.disparity_range import observed_range_warning
from mvg_ros.core.stereo import (
    StereoMatcher,
    StereoParams,
    colorize_disparity,
    disparity_to_depth,
    fixed_to_px,
    valid_window,
)
from mvg_ros.ros import convert
from mvg_ros.ros.diagnostics import WARN
from mvg_ros.ros.node_main import spin_node
from mvg_ros.ros.params import declare_params, on_params_change
from mvg_ros.ros.stereo_common import StereoFrame, StereoIOParams, StereoNodeBase

__all__ = ['DisparityNode', 'STEREO_INPUTS', 'NODE_NAME', 'PARAM_CLASSES', 'main']

_FIELDS = [f.name for f in dataclasses.fields(StereoParams)]
NODE_NAME = 'disparity_node'
#: pairs between two checks of the observed disparities against the search range (first pair too)
RANGE_CHECK_EVERY = 100
PARAM_CLASSES = (StereoIOParams, StereoParams)

STEREO_INPUTS: list[tuple[str, type]] = [
    ('left/image_rect', Image),
    ('right/image_rect', Image),
    ('left/camera_info', CameraInfo),
    ('right/camera_info', CameraInfo),
]


def _fields_set(new: StereoParams, old: StereoParams) -> dict[str, Any]:
    """The matcher fields (all but ``preset``) whose value in ``new`` differs from ``old``."""
    return {f: getattr(new, f) for f in _FIELDS if f != 'preset' and getattr(new, f) != getattr(old, f)}


class DisparityNode(StereoNodeBase):
    """Dense disparity (and depth, colour view) from a rectified stereo pair."""

    def __init__(
        self,
        node_name: str = NODE_NAME,
        subscribe: bool = True,
        **kwargs: Any,
    ) -> None:
        super().__init__(node_name, **kwargs)
        declared = declare_params(self, StereoParams)
        # at start-up the preset fills every field left at its default
        explicit = _fields_set(declared, StereoParams())
        self.params: StereoParams = StereoParams.for_preset(declared.preset, **explicit)
        self._param_sync: list[Parameter] = self._ros_updates(declared, self.params)
        self._sync_ros_params()
        self.matcher = StereoMatcher(self.params)
        on_params_change(self, StereoParams, lambda: self.params, self._apply_params)
        self.add_post_set_parameters_callback(lambda _params: self._sync_ros_params())
        self.pub_disparity = self.create_output(DisparityImage, 'disparity')
        self.pub_depth = self.create_output(Image, 'depth')
        self.pub_disparity_image = self.create_output(Image, 'disparity/image')
        # refilled in place for every pair (publish copies it): no per-pair image-size allocation
        self._disparity_msg = DisparityImage()
        self._range_pairs = 0  # pairs since the last search-range check
        if subscribe:
            self.start(STEREO_INPUTS)

    @staticmethod
    def _ros_updates(old: StereoParams, new: StereoParams) -> list[Parameter]:
        return [Parameter(f, value=getattr(new, f)) for f in _FIELDS if getattr(old, f) != getattr(new, f)]

    def _sync_ros_params(self) -> None:
        """Write the values a preset change set back to the ROS parameters (after the set call)."""
        pending, self._param_sync = self._param_sync, []
        if pending:  # in one call: set_parameters would run the callback once per parameter
            self.set_parameters_atomically(pending)

    def _apply_params(self, requested: StereoParams) -> None:
        """Validated change of the algorithm parameters; a preset change applies the preset."""
        params = requested
        if requested.preset != self.params.preset:
            params = StereoParams.for_preset(requested.preset, **_fields_set(requested, self.params))
            self._param_sync = self._ros_updates(requested, params)
        if params == self.params:  # e.g. the preset's values written back to the ROS parameters
            return
        self.matcher = StereoMatcher(params)
        self.params = params
        self.get_logger().info(f'stereo parameters changed (preset {params.preset!r})')

    def process(self, msgs: tuple[Any, ...]) -> bool:
        """Match one synchronised pair and publish disparity, depth and the colour view."""
        frame = self.stereo_frame(*msgs[:4])
        if frame is None or self.skip_repeated(frame.stamp_ns):
            return False
        if self.matcher.fixed_point_only:  # OpenCV's int16 result goes straight into the message
            self.publish_disparity(
                frame, disparity_x16=self.matcher.compute_raw(frame.left_gray, frame.right_gray)
            )
        else:
            self.publish_disparity(frame, self.match(frame))
        return True

    def _check_range(self, frame: StereoFrame) -> None:
        """On the first pair and every RANGE_CHECK_EVERY-th: WARN if disparities leave the search range."""
        self._range_pairs -= 1
        if self._range_pairs > 0:
            return
        self._range_pairs = RANGE_CHECK_EVERY
        p = self.params
        text = observed_range_warning(frame.left_gray, frame.right_gray, p.min_disparity, p.disparity_range)
        if text is None:
            self.diag.clear_condition('range')
            return
        if self.diag.condition('range') != (WARN, text):
            self.get_logger().warning(f'range: {text}')
        self.diag.set_condition('range', WARN, text)

    def match(self, frame: StereoFrame) -> np.ndarray:
        """Disparity in pixels (float32 HxW, NaN invalid) of a rectified grey pair."""
        return self.matcher.compute(frame.left_gray, frame.right_gray)

    def publish_disparity(
        self,
        frame: StereoFrame,
        disparity_px: np.ndarray | None = None,
        disparity_x16: np.ndarray | None = None,
    ) -> None:
        """Publish ``disparity`` always, ``depth`` and ``disparity/image`` when subscribed.

        Give the disparity in pixels (float32, NaN invalid) or, from a ``fixed_point_only``
        matcher, OpenCV's int16 fixed point (1/16 px), which is written into the message in one
        pass; the float image is then made only if depth or the colour view is subscribed.
        """
        p = self.params
        self._check_range(frame)
        min_d, max_d = float(p.min_disparity), float(p.max_disparity)
        m = frame.model
        if disparity_x16 is not None:
            h, w = disparity_x16.shape
            msg = convert.fixed_disparity_to_msg(
                disparity_x16,
                frame.stamp_ns,
                frame.frame_id,
                f=m.right.fx,
                T=m.baseline_m,
                min_disparity=p.min_disparity,
                max_disparity=max_d,
                valid_window=valid_window(p, w, h),
                out=self._disparity_msg,
            )
        elif disparity_px is not None:
            h, w = disparity_px.shape
            msg = convert.disparity_to_msg(
                disparity_px,
                frame.stamp_ns,
                frame.frame_id,
                f=m.right.fx,
                T=m.baseline_m,
                min_disparity=min_d,
                max_disparity=max_d,
                delta_d=1.0 / 16.0,
                valid_window=valid_window(p, w, h),
                out=self._disparity_msg,
            )
        else:
            raise TypeError('publish_disparity needs disparity_px or disparity_x16')
        self.pub_disparity.publish(msg)
        want_depth, want_image = self.wanted(self.pub_depth), self.wanted(self.pub_disparity_image)
        if disparity_px is None and (want_depth or want_image):
            assert disparity_x16 is not None
            disparity_px = fixed_to_px(disparity_x16, p.min_disparity)
        if want_depth:
            depth_m = disparity_to_depth(disparity_px, m.fx, m.baseline_m, m.delta_cx)
            self.pub_depth.publish(convert.array_to_image(depth_m, '32FC1', frame.stamp_ns, frame.frame_id))
        if want_image:
            bgr = colorize_disparity(disparity_px, min_d, max_d)
            self.pub_disparity_image.publish(
                convert.array_to_image(bgr, 'bgr8', frame.stamp_ns, frame.frame_id)
            )


def main(args: list[str] | None = None) -> None:
    """Console script ``disparity_node``."""
    spin_node(DisparityNode, args)
