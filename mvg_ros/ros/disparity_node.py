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

Search range (:mod:`mvg_ros.core.disparity_range`). Every pair, the node measures how much of the
dense result (textured valid pixels) sits within 1.5 px of the top of the search range
``min_disparity + disparity_range - 1`` (diagnostics ``range_saturated_pct``): pixels whose true
disparity lies beyond pile up there. 0.5 % or more makes the result saturated (down to half that
keeps it so). On the first pair, every ``RANGE_CHECK_EVERY``-th, after a range change and when
the result starts to saturate, a wide search at half resolution measures how far the scene
reaches, and sparse feature matches are taken. A ``range`` WARN (diagnostics, and a log line
every ``RANGE_LOG_EVERY_S`` while it lasts) follows when the result is saturated (unless the wide
search refutes it: then it is looked at again every ``RANGE_REPROBE_EVERY``-th pair), when the
wide search puts 1 % of the pixels past the range, or when more than 5 % of the sparse matches
lie outside; it names a ``disparity_range`` covering 1.25 x the highest credible disparity or,
when that is unknown, at least 1.5 x the range, said to be a lower bound. It lasts as long as
the result is saturated, whatever the sparse matches say.

With ``disparity_range_auto: true`` (:class:`~mvg_ros.core.disparity_range.RangeAutoParams`),
``disparity_range`` is the start value: on a pair that warrants the WARN the node switches to its
suggestion (a multiple of 16, at most ``disparity_range_max`` and the image width; one log line
per change) for the next pairs, and never shrinks it; at the cap the WARN stays. Diagnostics
``disparity_range_in_use`` and the DisparityImage's ``max_disparity`` show the range in use; the
ROS parameter keeps the start value. Setting ``disparity_range`` at run time restarts from it;
turning auto off goes back to it.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
from rclpy.parameter import Parameter
from sensor_msgs.msg import CameraInfo, Image
from stereo_msgs.msg import DisparityImage

from mvg_ros.core.disparity_range import (
    SATURATED_SHARE,
    ProbeResult,
    RangeAdvice,
    RangeAutoParams,
    SparseRange,
    advise_range,
    confirms_saturation,
    observed_range,
    probe_disparities,
    saturated_share,
)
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
#: while the range WARN lasts, its log line repeats at most this often (s)
RANGE_LOG_EVERY_S = 10.0
#: pairs between two wide searches while a saturated result stays refuted by the last one
RANGE_REPROBE_EVERY = 10
PARAM_CLASSES = (StereoIOParams, StereoParams, RangeAutoParams)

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
        self.range_auto: RangeAutoParams = declare_params(self, RangeAutoParams)
        self._range_in_use = self.params.disparity_range  # disparity_range_auto grows it
        self.matcher = StereoMatcher(self._matcher_params())
        on_params_change(self, StereoParams, lambda: self.params, self._apply_params)
        on_params_change(self, RangeAutoParams, lambda: self.range_auto, self._apply_range_auto)
        self.add_post_set_parameters_callback(lambda _params: self._sync_ros_params())
        self.pub_disparity = self.create_output(DisparityImage, 'disparity')
        self.pub_depth = self.create_output(Image, 'depth')
        self.pub_disparity_image = self.create_output(Image, 'disparity/image')
        # refilled in place for every pair (publish copies it): no per-pair image-size allocation
        self._disparity_msg = DisparityImage()
        self._range_pairs = 0  # pairs to the next sparse search-range check
        self._saturated = False  # the dense result sits at the top of the range (with hysteresis)
        self._sparse: SparseRange | None = None  # the last sparse check
        self._probe: ProbeResult | None = None  # the last wide half-resolution search
        self._advice: RangeAdvice | None = None  # for the range in use, until the next check ...
        self._advised_saturated: bool | None = None  # ... or until the saturation changes
        self._reprobe_pairs = 0  # pairs to the next wide search while saturation stays refuted
        self.diag.set_value('disparity_range_in_use', self._range_in_use)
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
        if params.disparity_range != self.params.disparity_range or not self.range_auto.disparity_range_auto:
            self._range_in_use = params.disparity_range  # a new start value
        self.params = params
        self._set_matcher()
        self.get_logger().info(f'stereo parameters changed (preset {params.preset!r})')

    def _apply_range_auto(self, requested: RangeAutoParams) -> None:
        """Run-time change of disparity_range_auto / disparity_range_max."""
        self.range_auto = requested
        start = self.params.disparity_range
        in_use = max(start, min(self._range_in_use, requested.disparity_range_max))
        if not requested.disparity_range_auto:
            in_use = start
        if in_use != self._range_in_use:
            self.get_logger().info(f'range: disparity_range in use {self._range_in_use} -> {in_use}')
            self._range_in_use = in_use
            self._set_matcher()

    def _matcher_params(self) -> StereoParams:
        """The parameters in force: the ROS parameters with the range in use."""
        if self._range_in_use == self.params.disparity_range:
            return self.params
        return dataclasses.replace(self.params, disparity_range=self._range_in_use)

    def _set_matcher(self) -> None:
        self.matcher = StereoMatcher(self._matcher_params())
        self._range_pairs = 0  # the next pair checks the new range: sparse matches, wide search, advice
        self.diag.set_value('disparity_range_in_use', self._range_in_use)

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

    def _auto_cap(self, width: int) -> int:
        """The largest range disparity_range_auto grows to: disparity_range_max and the image width."""
        cap = min(self.range_auto.disparity_range_max, 16 * ((width - 1) // 16))
        return max(cap, self.params.disparity_range)

    def _check_range(
        self,
        frame: StereoFrame,
        disparity_px: np.ndarray | None,
        disparity_x16: np.ndarray | None,
    ) -> None:
        """The search range against this pair: saturation every pair, the wide checks now and then.

        Every pair: the share of the result at the top of the range. On the first pair, every
        RANGE_CHECK_EVERY-th and the first after a range change: the sparse matches and the wide
        half-resolution search; the latter also when the result starts to saturate. While any of
        them says the scene reaches past the range: a ``range`` WARN (log line every
        RANGE_LOG_EVERY_S) or, with disparity_range_auto below its cap, a bigger range in use.
        """
        p = self.matcher.params
        left, right = frame.left_gray, frame.right_gray
        share = saturated_share(left, p.min_disparity, p.disparity_range, disparity_px, disparity_x16)
        self.diag.set_value('range_saturated_pct', f'{100.0 * share:.2f}')
        self._saturated = share >= (SATURATED_SHARE / 2 if self._saturated else SATURATED_SHARE)
        width = left.shape[1]
        # the wide search looks 4 x as far (at least 256 px and the auto cap), within the image
        reach = min(max(4 * p.disparity_range, 256, self.range_auto.disparity_range_max), width - 1)
        can_probe = reach > p.max_disparity + 16  # the wide search would see past the range
        self._range_pairs -= 1
        check = self._range_pairs <= 0
        probe_due = check
        if check:
            self._range_pairs = RANGE_CHECK_EVERY
            self._sparse = observed_range(left, right, p.min_disparity, p.disparity_range)
            self._probe, self._advised_saturated = None, None
        elif self._saturated and can_probe:
            if self._advised_saturated is not True:  # the result started to saturate: look wide now
                probe_due = True
            elif not confirms_saturation(self._probe):  # refuted: look again now and then
                self._reprobe_pairs -= 1
                probe_due = self._reprobe_pairs <= 0
        if probe_due and can_probe:
            self._probe = probe_disparities(left, right, p.min_disparity, reach, p.max_disparity)
            if not check:
                self._reprobe_pairs, self._advised_saturated = RANGE_REPROBE_EVERY, None
        if self._advised_saturated != self._saturated:  # a check, or saturation started or ended
            self._advice = advise_range(
                p.min_disparity, p.disparity_range, 100.0 * share, self._saturated, self._probe, self._sparse
            )
            self._advised_saturated = self._saturated
        advice = self._advice
        if advice is None:
            self.diag.clear_condition('range')
            return
        text = advice.text
        if self.range_auto.disparity_range_auto:
            cap = self._auto_cap(width)
            if advice.disparity_range > p.disparity_range and p.disparity_range < cap:
                new = min(cap, advice.disparity_range)
                self.get_logger().info(
                    f'range: disparity_range_auto: disparity_range in use {p.disparity_range} -> {new} '
                    f'({text})'
                )
                self._range_in_use = new
                self._set_matcher()
                self.diag.clear_condition('range')
                return
            if advice.disparity_range > p.disparity_range:
                if cap < self.range_auto.disparity_range_max:
                    text += f'; disparity_range_auto stopped at {cap}, the image width ({width} px)'
                else:
                    text += f'; disparity_range_auto stopped at disparity_range_max {cap}: raise it'
            elif advice.min_disparity != p.min_disparity:
                text += '; disparity_range_auto does not change min_disparity'
        else:
            text += ' (or set disparity_range_auto: true)'
        self.diag.set_condition('range', WARN, text)
        self.get_logger().warning(f'range: {text}', throttle_duration_sec=RANGE_LOG_EVERY_S)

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
        p = self.matcher.params  # the range in use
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
        self._check_range(frame, disparity_px, disparity_x16)  # may change the range for the next pairs


def main(args: list[str] | None = None) -> None:
    """Console script ``disparity_node``."""
    spin_node(DisparityNode, args)
