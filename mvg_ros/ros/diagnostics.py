"""Node diagnostics: one ``diagnostic_msgs/DiagnosticStatus`` per node on ``/diagnostics``.

A node owns one :class:`NodeDiagnostics`. It keeps named *conditions* (e.g. ``calibration``,
``sync``, ``input``), each with a level and a message, plus integer counters and free key/values.
The published status is named after the node's fully qualified name; its level is the worst
condition's level and its message joins the non-OK messages (``OK`` when all are fine). The
array is published about once per ``period_s`` on the node's clock (sim time under the runner)
and immediately when a condition's level or message changes, so a new error is never silent.

Example::

    diag = NodeDiagnostics(node)
    diag.count('pairs_matched')
    diag.set_value('last_processing_ms', f'{ms:.2f}')
    diag.set_condition('calibration', ERROR, 'baseline is 0.0 m')
"""

from __future__ import annotations

import math
import typing
from collections.abc import Callable, Mapping

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy

__all__ = [
    'OK',
    'WARN',
    'ERROR',
    'STALE',
    'LEVEL_NAMES',
    'NodeDiagnostics',
    'DIAGNOSTICS_TOPIC',
    'status_level',
    'status_values',
    'prefixed_counts',
]

OK = int.from_bytes(DiagnosticStatus.OK, 'little')
WARN = int.from_bytes(DiagnosticStatus.WARN, 'little')
ERROR = int.from_bytes(DiagnosticStatus.ERROR, 'little')
STALE = int.from_bytes(DiagnosticStatus.STALE, 'little')
LEVEL_NAMES = {OK: 'OK', WARN: 'WARN', ERROR: 'ERROR', STALE: 'STALE'}
DIAGNOSTICS_TOPIC = '/diagnostics'


class NodeDiagnostics:
    """Publishes the node's DiagnosticStatus at ~1/period_s Hz and on every condition change.

    ``before_publish`` (optional) is called just before each periodic publication so the node can
    refresh derived values (rates, staleness warnings) on the same tick.
    """

    def __init__(
        self,
        node: Node,
        period_s: float = 1.0,
        hardware_id: str = '',
        before_publish: Callable[[], None] | None = None,
    ) -> None:
        self._node = node
        self._name = node.get_fully_qualified_name()
        self._hardware_id = hardware_id
        self._before_publish = before_publish
        self._conditions: dict[str, tuple[int, str]] = {}
        self._in_tick = False
        self.counters: dict[str, int] = {}
        self.values: dict[str, str] = {}
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self._pub = node.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, qos)
        self._timer = node.create_timer(period_s, self._tick)

    @property
    def name(self) -> str:
        """The status name: the node's fully qualified name."""
        return self._name

    def count(self, key: str, n: int = 1) -> int:
        """Add n to counter key (created at 0); return the new value."""
        self.counters[key] = self.counters.get(key, 0) + n
        return self.counters[key]

    def set_value(self, key: str, value: object) -> None:
        """Set a free key/value shown in the status (str() of value)."""
        self.values[key] = str(value)

    def set_condition(self, key: str, level: int, message: str = '') -> None:
        """Set condition key to level/message; publish at once if that changed the status."""
        if level not in LEVEL_NAMES:
            raise ValueError(f'diagnostic level {level!r} is not one of {sorted(LEVEL_NAMES)}')
        new = (level, message if level != OK else '')
        if self._conditions.get(key) == new:
            return
        self._conditions[key] = new
        if not self._in_tick:  # a periodic publication follows at once anyway
            self.publish()

    def clear_condition(self, key: str) -> None:
        """Set condition key back to OK."""
        self.set_condition(key, OK)

    def condition(self, key: str) -> tuple[int, str]:
        """(level, message) of condition key; (OK, '') if never set."""
        return self._conditions.get(key, (OK, ''))

    @property
    def level(self) -> int:
        """The worst level over all conditions (STALE ranks above ERROR as in diagnostic_msgs)."""
        return max((lvl for lvl, _ in self._conditions.values()), default=OK)

    def status(self) -> DiagnosticStatus:
        """The node's current DiagnosticStatus (name = node fqn)."""
        bad = [(k, lvl, msg) for k, (lvl, msg) in sorted(self._conditions.items()) if lvl != OK]
        message = '; '.join(f'{k}: {msg}' for k, _, msg in bad) if bad else 'OK'
        values = [KeyValue(key=k, value=str(v)) for k, v in sorted(self.counters.items())]
        values += [KeyValue(key=k, value=v) for k, v in sorted(self.values.items())]
        values += [
            KeyValue(key=f'{k}_state', value=LEVEL_NAMES[lvl])
            for k, (lvl, _) in sorted(self._conditions.items())
        ]
        return DiagnosticStatus(
            level=self.level.to_bytes(1, 'little'),
            name=self._name,
            message=message,
            hardware_id=self._hardware_id,
            values=values,
        )

    def publish(self) -> None:
        """Publish the status now (stamped with the node's clock)."""
        msg = DiagnosticArray()
        msg.header.stamp = self._node.get_clock().now().to_msg()
        msg.status = [self.status()]
        self._pub.publish(msg)

    def _tick(self) -> None:
        if self._before_publish is not None:
            self._in_tick = True
            try:
                self._before_publish()
            finally:
                self._in_tick = False
        self.publish()

    def destroy(self) -> None:
        """Remove the timer and publisher from the node."""
        self._node.destroy_timer(self._timer)
        self._node.destroy_publisher(self._pub)


def status_level(status: DiagnosticStatus) -> int:
    """The level of a received DiagnosticStatus as int (the field is a 1-byte ``bytes``)."""
    level = typing.cast(bytes | int, status.level)
    return level if isinstance(level, int) else int.from_bytes(level, 'little')


def status_values(status: DiagnosticStatus) -> tuple[dict[str, float], dict[str, str]]:
    """(numeric, text) key/values of a DiagnosticStatus: a value that parses as a float is numeric.

    The one parser of received diagnostics (eval, inspect, the loss counts of :mod:`.flow`).
    """
    numeric: dict[str, float] = {}
    text: dict[str, str] = {}
    for kv in status.values:
        try:
            numeric[kv.key] = float(kv.value)
        except ValueError:
            text[kv.key] = kv.value
    return numeric, text


def prefixed_counts(numeric: Mapping[str, float], prefix: str) -> dict[str, int]:
    """Integer values of the keys ``prefix + name``, by name (e.g. ``received /stereo/left``).

    ``numeric``: the first dict of :func:`status_values`.
    """
    return {
        key[len(prefix) :]: int(v)
        for key, v in numeric.items()
        if key.startswith(prefix) and math.isfinite(v) and v == int(v)
    }
