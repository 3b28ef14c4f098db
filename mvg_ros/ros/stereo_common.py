"""What the stereo nodes share: I/O parameters, QoS, sync, calibration checks, rectification.

:class:`StereoNodeBase` is an rclpy Node that

- declares :class:`StereoIOParams` (stereo_image_proc's ``queue_size``, ``approximate_sync``,
  ``approximate_sync_tolerance_seconds``; our QoS overrides, ``lazy_subscription`` and
  ``rectify``), all read-only: they are read once at start;
- subscribes its inputs from the start (or lazily, when ``lazy_subscription`` is true, only
  while one of its outputs has a subscriber) through :class:`mvg_ros.ros.sync.SyncedSubscriber`
  with sensor-data QoS by default;
- checks calibration once per new camera_info pair
  (:meth:`StereoCameraModel.calibration_problems`): a problem is an ERROR diagnostic plus a
  throttled log naming the values, and the pair is not matched;
- converts images (mono8 / mono16 / bgr8 / rgb8) to grey for matching, keeps colour for clouds,
  and rectifies raw images (``rectify: true``) with maps cached per camera_info;
- logs bad messages (throttled), counts them in diagnostics and skips them;
- publishes sync diagnostics on ``/diagnostics`` (pairs matched / dropped / processed,
  calibration state, last and mean processing time, rate) and, when no pair has synced for
  ``sync_warn_after_s`` (5 s) of the node's clock, a WARN with the synchroniser's explanation of
  the observed stamp offsets and the parameter to change.

Subclasses declare their own parameters, create outputs with :meth:`create_output`, call
:meth:`start` with their inputs at the end of ``__init__`` and implement :meth:`process` for one
synchronised tuple of messages.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np
from rclpy.node import Node
from rclpy.publisher import Publisher
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_system_default

from mvg_ros.core.camera import StereoCameraModel
from mvg_ros.core.params import spec
from mvg_ros.errors import CalibrationError, ConversionError, MvgError, ParameterError
from mvg_ros.ros import convert, flow
from mvg_ros.ros.diagnostics import ERROR, OK, WARN, NodeDiagnostics
from mvg_ros.ros.params import declare_params
from mvg_ros.ros.sync import SyncedSubscriber

__all__ = ['StereoIOParams', 'StereoNodeBase', 'StereoFrame', 'qos_profile']

_RELIABILITY = {'best_effort': ReliabilityPolicy.BEST_EFFORT, 'reliable': ReliabilityPolicy.RELIABLE}
_HISTORY = {'keep_last': HistoryPolicy.KEEP_LAST, 'keep_all': HistoryPolicy.KEEP_ALL}
_LOG_THROTTLE_S = 5.0


@dataclasses.dataclass(frozen=True)
class StereoIOParams:
    """Input/output parameters of every stereo node; all read once at start (read-only)."""

    queue_size: int = spec(
        5, 'size of the synchroniser queue per input (messages)', low=1, high=1000, step=1, read_only=True
    )
    approximate_sync: bool = spec(
        False, 'match inputs by approximate stamps instead of exact stamps', read_only=True
    )
    approximate_sync_tolerance_seconds: float = spec(
        0.0,
        'approximate sync: largest stamp spread within a set (s); 0 = no limit',
        low=0.0,
        high=10.0,
        read_only=True,
    )
    lazy_subscription: bool = spec(
        False,
        'subscribe inputs only while an output has a subscriber (stereo_image_proc behaviour)',
        read_only=True,
    )
    rectify: bool = spec(
        False,
        'inputs are raw: undistort and rectify them with the camera_info D, R, P before use '
        '(false: images are already rectified, D and R are ignored as in stereo_image_proc)',
        read_only=True,
    )
    use_system_default_qos: bool = spec(
        False,
        "stereo_image_proc's switch: inputs with the system default QoS instead of sensor-data QoS "
        '(overrides the input_qos_* parameters)',
        read_only=True,
    )
    input_qos_reliability: str = spec(
        'best_effort', 'input QoS reliability: best_effort (sensor data) or reliable', read_only=True
    )
    input_qos_history: str = spec('keep_last', 'input QoS history: keep_last or keep_all', read_only=True)
    input_qos_depth: int = spec(5, 'input QoS depth (messages)', low=1, high=1000, step=1, read_only=True)
    output_qos_reliability: str = spec(
        'reliable', 'output QoS reliability: reliable or best_effort', read_only=True
    )
    output_qos_history: str = spec('keep_last', 'output QoS history: keep_last or keep_all', read_only=True)
    output_qos_depth: int = spec(10, 'output QoS depth (messages)', low=1, high=1000, step=1, read_only=True)
    sync_warn_after_s: float = spec(
        5.0,
        'warn in diagnostics when no input set has synchronised for this long (s, node clock)',
        low=0.5,
        high=3600.0,
        read_only=True,
    )

    def __post_init__(self) -> None:
        for name in ('input_qos_reliability', 'output_qos_reliability'):
            if getattr(self, name) not in _RELIABILITY:
                raise ParameterError(f'{name}={getattr(self, name)!r}; accepted: {", ".join(_RELIABILITY)}')
        for name in ('input_qos_history', 'output_qos_history'):
            if getattr(self, name) not in _HISTORY:
                raise ParameterError(f'{name}={getattr(self, name)!r}; accepted: {", ".join(_HISTORY)}')
        for name in ('queue_size', 'input_qos_depth', 'output_qos_depth'):
            if getattr(self, name) < 1:
                raise ParameterError(f'{name}={getattr(self, name)} must be >= 1')
        if self.approximate_sync_tolerance_seconds < 0:
            raise ParameterError(
                f'approximate_sync_tolerance_seconds={self.approximate_sync_tolerance_seconds} must be >= 0'
            )


def qos_profile(reliability: str, history: str, depth: int) -> QoSProfile:
    """A QoSProfile from the parameter strings (volatile durability)."""
    return QoSProfile(reliability=_RELIABILITY[reliability], history=_HISTORY[history], depth=depth)


@dataclasses.dataclass(frozen=True)
class _Calibration:
    """What one camera_info pair gave: a model, or the problems that stop matching."""

    model: StereoCameraModel | None
    problems: tuple[str, ...]


@dataclasses.dataclass(frozen=True)
class StereoFrame:
    """One rectified input pair ready for matching (left camera optical frame)."""

    model: StereoCameraModel
    stamp_ns: int
    frame_id: str
    left_gray: np.ndarray
    right_gray: np.ndarray
    left_image: np.ndarray  # the (rectified) left image as received: colour kept
    left_encoding: str


def _info_key(info: Any) -> tuple[Any, ...]:
    return (
        info.width,
        info.height,
        info.distortion_model,
        info.header.frame_id,
        bytes(np.asarray(info.k, np.float64)),
        bytes(np.asarray(info.d, np.float64)),
        bytes(np.asarray(info.r, np.float64)),
        bytes(np.asarray(info.p, np.float64)),
    )


class StereoNodeBase(Node):
    """Base of the stereo nodes; see the module docstring. Subclasses implement :meth:`process`."""

    def __init__(self, node_name: str, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self.io = declare_params(self, StereoIOParams)
        if self.io.use_system_default_qos:
            self.input_qos = qos_profile_system_default
        else:
            self.input_qos = qos_profile(
                self.io.input_qos_reliability, self.io.input_qos_history, self.io.input_qos_depth
            )
        self.output_qos = qos_profile(
            self.io.output_qos_reliability, self.io.output_qos_history, self.io.output_qos_depth
        )
        self.diag = NodeDiagnostics(self, before_publish=self._refresh_diagnostics)
        self._inputs: list[tuple[str, type]] = []
        self._outputs: list[Publisher] = []
        self._topic_names: dict[str, str] = {}
        self._published: dict[str, int] = {}  # resolved output topic -> messages published
        self._synced: SyncedSubscriber | None = None
        self._calib_key: tuple[Any, ...] | None = None
        self._calib: _Calibration | None = None
        # node-clock times; 0 = not started (sim time before the first /clock)
        self._last_pair_ns = self._now_ns()
        self._rate_window: tuple[int, int] = (self._last_pair_ns, 0)
        self._last_set_ns: int | None = None  # stamp of the last set skip_repeated() let through
        self._processing_ms_total = 0.0  # over the pairs processed: mean_processing_ms
        for key in ('pairs_processed', 'pairs_rejected_calibration', 'messages_bad', 'frames_repeated'):
            self.diag.counters[key] = 0
        self.diag.set_value('calibration', 'no camera_info yet')
        self.diag.set_value('subscribed', 'false')

    def start(self, inputs: Sequence[tuple[str, type]]) -> None:
        """Subscribe the synchronised inputs now (or on demand with ``lazy_subscription``)."""
        self._inputs = list(inputs)
        self.diag.set_value('inputs', ', '.join(self.resolve_topic_name(t) for t, _ in self._inputs))
        if self.io.lazy_subscription:
            self._lazy_timer = self.create_timer(0.5, self._update_lazy)
        else:
            self._subscribe()

    # ---------------------------------------------------------------- outputs and subscriptions
    def create_output(self, msg_type: type, topic: str) -> Publisher:
        """A publisher with the output QoS; counted for lazy subscription and in ``published <topic>``."""
        pub = self.create_publisher(msg_type, topic, self.output_qos)
        self._outputs.append(pub)
        name = pub.topic_name
        self._published[name] = 0
        publish = pub.publish

        def counted(msg: Any) -> None:
            publish(msg)
            self._published[name] += 1

        pub.publish = counted  # type: ignore[method-assign]
        return pub

    @staticmethod
    def wanted(pub: Publisher) -> bool:
        """True if pub has at least one subscriber (skip work for outputs nobody reads)."""
        return pub.get_subscription_count() > 0

    def _subscribe(self) -> None:
        self._synced = SyncedSubscriber(
            self,
            self._inputs,
            self.input_qos,
            self.io.queue_size,
            self.io.approximate_sync,
            self.io.approximate_sync_tolerance_seconds,
            self._on_synced,
        )
        self._last_pair_ns = self._now_ns()
        self.diag.set_value('subscribed', 'true')

    def _unsubscribe(self) -> None:
        assert self._synced is not None
        self._synced.destroy()
        self._synced = None
        self.diag.set_value('subscribed', 'false')
        self.diag.clear_condition('sync')

    def _update_lazy(self) -> None:
        demand = any(self.wanted(pub) for pub in self._outputs)
        if demand and self._synced is None:
            self._subscribe()
        elif not demand and self._synced is not None:
            self._unsubscribe()

    # ---------------------------------------------------------------- processing
    def process(self, msgs: tuple[Any, ...]) -> bool:
        """Handle one synchronised input tuple (in the order of ``inputs``); False if rejected."""
        raise NotImplementedError

    def _on_synced(self, *msgs: Any) -> None:
        self._last_pair_ns = self._now_ns()
        self._sync_values()
        self.diag.clear_condition('sync')
        t0 = time.perf_counter()
        try:
            done = self.process(tuple(msgs))
        except MvgError as exc:
            self.report_bad_input(str(exc))
            return
        if done:
            ms = (time.perf_counter() - t0) * 1e3
            n = self.diag.count('pairs_processed')
            self._processing_ms_total += ms
            self.diag.set_value('last_processing_ms', f'{ms:.2f}')
            self.diag.set_value('mean_processing_ms', f'{self._processing_ms_total / n:.2f}')
            self.diag.clear_condition('input')  # a bad message is reported once, then counted

    def skip_repeated(self, stamp_ns: int) -> bool:
        """True if ``stamp_ns`` is the stamp of the set let through last (a frame sent twice); counted.

        A driver or a bag that sends a frame twice would otherwise give two outputs with one stamp.
        """
        if stamp_ns == self._last_set_ns:
            self.diag.count('frames_repeated')
            self.get_logger().warning(
                f'set stamped {stamp_ns} ns received again (a repeated frame): skipped',
                throttle_duration_sec=_LOG_THROTTLE_S,
            )
            return True
        self._last_set_ns = stamp_ns
        return False

    def report_bad_input(self, text: str) -> None:
        """Count a bad message, log it (throttled) and mark the input condition."""
        self.diag.count('messages_bad')
        self.diag.set_condition('input', WARN, f'last bad message: {text}')
        self.get_logger().warning(f'skipped bad input: {text}', throttle_duration_sec=_LOG_THROTTLE_S)

    def stereo_model(
        self, left_info: Any, right_info: Any, left_frame: str | None = None, right_frame: str | None = None
    ) -> StereoCameraModel | None:
        """The model of a camera_info pair, checked once per new pair; None = do not match.

        ``left_frame`` / ``right_frame`` are the image header frame ids, checked against the
        camera_infos'. A problem sets the ``calibration`` condition to ERROR (values in the
        message) and logs a throttled error; the result is cached until an input changes.
        """
        key = (_info_key(left_info), _info_key(right_info), left_frame, right_frame)
        changed = key != self._calib_key
        if changed:
            self._calib_key = key
            self._calib = self._check_calibration(left_info, right_info, left_frame, right_frame)
        calib = self._calib
        assert calib is not None
        if calib.problems:
            self.diag.count('pairs_rejected_calibration')
            self.get_logger().error(
                f'calibration problem, pair not matched: {"; ".join(calib.problems)}',
                throttle_duration_sec=_LOG_THROTTLE_S,
            )
        if changed:  # publishes the new state at once
            self.diag.set_value('calibration', 'ERROR' if calib.problems else 'OK')
            if calib.problems:
                self.diag.set_condition(
                    'calibration', ERROR, f'pairs not matched: {"; ".join(calib.problems)}'
                )
            else:
                self.diag.set_condition('calibration', OK)
        return None if calib.problems else calib.model

    def _check_calibration(
        self, left_info: Any, right_info: Any, left_frame: str | None, right_frame: str | None
    ) -> _Calibration:
        topics = f'{self.topic_name("left/camera_info")}, {self.topic_name("right/camera_info")}'
        try:
            model = convert.camera_infos_to_model(left_info, right_info, topic=topics)
        except CalibrationError as exc:
            return _Calibration(None, (str(exc),))
        problems = tuple(model.calibration_problems(left_frame, right_frame))
        if not problems and self.io.rectify and not model.is_rectified:
            try:
                model.rectification_maps()  # built once per camera_info pair, cached in the model
            except CalibrationError as exc:  # e.g. a singular R: OpenCV cannot rectify with it
                return _Calibration(None, (f'{topics}: {exc}',))
        self.diag.set_value('camera_info_rectified', str(model.is_rectified).lower())
        return _Calibration(model, problems)

    def image_array(self, msg: Any, topic: str, model: StereoCameraModel, side: str = 'left') -> np.ndarray:
        """The image as an array in the rectified frame (rectified if ``rectify`` is on)."""
        cam = model.left if side == 'left' else model.right
        name = self.topic_name(topic)
        arr = convert.image_to_array(msg, topic=name)
        if arr.shape[:2] != (cam.height, cam.width):
            raise ConversionError(
                f'{name}: image is {arr.shape[1]}x{arr.shape[0]} but camera_info '
                f'says {cam.width}x{cam.height}'
            )
        if self.io.rectify and not model.is_rectified:
            map1x, map1y, map2x, map2y = model.rectification_maps()
            mx, my = (map1x, map1y) if side == 'left' else (map2x, map2y)
            arr = cv2.remap(arr, mx, my, cv2.INTER_LINEAR)
        return arr

    def topic_name(self, topic: str) -> str:
        """The resolved (namespaced, remapped) name of a relative topic, for messages; cached."""
        name = self._topic_names.get(topic)
        if name is None:
            name = self._topic_names[topic] = self.resolve_topic_name(topic)
        return name

    def stereo_frame(
        self, left_img: Any, right_img: Any, left_info: Any, right_info: Any
    ) -> StereoFrame | None:
        """Check calibration and convert a synchronised pair; None if calibration stops it."""
        model = self.stereo_model(left_info, right_info, left_img.header.frame_id, right_img.header.frame_id)
        if model is None:
            return None
        left = self.image_array(left_img, 'left/image_rect', model, 'left')
        right = self.image_array(right_img, 'right/image_rect', model, 'right')
        return StereoFrame(
            model=model,
            stamp_ns=convert.stamp_to_ns(left_info.header.stamp),
            frame_id=left_info.header.frame_id,
            left_gray=convert.to_gray8(left, left_img.encoding),
            right_gray=convert.to_gray8(right, right_img.encoding),
            left_image=left,
            left_encoding=left_img.encoding,
        )

    # ---------------------------------------------------------------- diagnostics
    def sync_explanation(self) -> str:
        """Why sets do or do not synchronise (offsets, missing inputs); '' while not subscribed."""
        return self._synced.sync.explain() if self._synced is not None else ''

    def _now_ns(self) -> int:
        return int(self.get_clock().now().nanoseconds)

    def _sync_values(self) -> None:
        if self._synced is not None:
            self.diag.set_value('pairs_matched', self._synced.sync.matched)
            self.diag.set_value('messages_dropped', self._synced.sync.dropped)
            self.diag.set_value('messages_unmatched', self._synced.sync.unmatched)

    def _flow_values(self) -> None:
        """``received|dropped|unmatched <input>`` and ``published <output>`` (mvg_ros.ros.flow)."""
        for name, n in self._published.items():
            self.diag.set_value(f'{flow.PUBLISHED}{name}', n)
        if self._synced is None:
            return
        sync = self._synced.sync
        for i, (topic, _) in enumerate(self._inputs):
            name = self.topic_name(topic)
            self.diag.set_value(f'{flow.RECEIVED}{name}', sync.received[i])
            self.diag.set_value(f'{flow.DROPPED}{name}', sync.dropped_per_input[i])
            self.diag.set_value(f'{flow.UNMATCHED}{name}', sync.unmatched_per_input[i])

    def flow_status(self) -> Any:
        """The node's DiagnosticStatus now, its flow counts up to date (what a recorder reads at the end)."""
        self._flow_values()
        self._sync_values()
        return self.diag.status()

    def _refresh_diagnostics(self) -> None:
        self._flow_values()
        now = self._now_ns()
        if now == 0:  # sim time without /clock yet: nothing can be timed
            return
        if now < self._last_pair_ns or self._last_pair_ns == 0:  # clock started, or jumped back
            self._last_pair_ns = now
            self._rate_window = (now, self.diag.counters['pairs_processed'])
        t_prev, n_prev = self._rate_window
        n = self.diag.counters['pairs_processed']
        if now - t_prev >= 1_000_000_000:
            self.diag.set_value('rate_hz', f'{(n - n_prev) * 1e9 / (now - t_prev):.2f}')
            self._rate_window = (now, n)
        if self._synced is None:
            return
        self._sync_values()
        stats = self._synced.sync
        silent_s = (now - self._last_pair_ns) / 1e9
        if silent_s >= self.io.sync_warn_after_s:
            self.diag.set_condition(
                'sync',
                WARN,
                f'no synchronised input set for {silent_s:.0f} s: {stats.explain()} '
                f'(parameters: approximate_sync={str(self.io.approximate_sync).lower()}, '
                f'approximate_sync_tolerance_seconds={self.io.approximate_sync_tolerance_seconds}, '
                f'queue_size={self.io.queue_size})',
            )

