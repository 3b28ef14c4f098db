"""Message flow accounting: what each node received and published per topic, and what was lost between.

Every stereo node (and the odometry node) puts its own counts into its ``/diagnostics`` status as
key/values named by topic:

- ``received <topic>``: messages of that input that reached the node (its subscription callback);
- ``dropped <topic>`` / ``unmatched <topic>``: of those, thrown out of the synchroniser's full
  queue / discarded without partners (the node's input queue);
- ``published <topic>``: messages the node published on that output.

A player that knows what it sent (``mvg-ros run --live``) and a recorder that knows what it got
turn these into losses per edge (:func:`losses`): ``sent - received`` between the player and each
node (lost in DDS: a publisher or subscription queue overflowing, a best-effort sample gone), the
node's own sync drops, and ``published - recorded`` between each node and the recorder. The sums
balance: nothing is lost that is not named.
"""

from __future__ import annotations

import threading
from collections.abc import Iterable, Mapping
from typing import Any

__all__ = [
    'RECEIVED',
    'PUBLISHED',
    'DROPPED',
    'UNMATCHED',
    'PLAYER_STATUS',
    'NodeFlow',
    'flow_of',
    'losses',
    'format_losses',
    'StatusListener',
    'sent_of',
]

RECEIVED = 'received '
PUBLISHED = 'published '
DROPPED = 'dropped '
UNMATCHED = 'unmatched '
#: the DiagnosticStatus name of the live player's report (``sent <topic>``, ``lost <edge>``, ...)
PLAYER_STATUS = '/mvg_ros_bag_player'


class NodeFlow:
    """The flow counts of one node, read from its DiagnosticStatus key/values."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.received: dict[str, int] = {}
        self.published: dict[str, int] = {}
        self.dropped: dict[str, int] = {}
        self.unmatched: dict[str, int] = {}

    @property
    def empty(self) -> bool:
        """True when the status carried no flow counts (a node that does not keep them)."""
        return not (self.received or self.published)


def flow_of(status: Any) -> NodeFlow:
    """The NodeFlow of a diagnostic_msgs/DiagnosticStatus (keys ``received <topic>`` etc.)."""
    from mvg_ros.ros.diagnostics import prefixed_counts, status_values

    numeric, _ = status_values(status)
    flow = NodeFlow(status.name)
    flow.received = prefixed_counts(numeric, RECEIVED)
    flow.published = prefixed_counts(numeric, PUBLISHED)
    flow.dropped = prefixed_counts(numeric, DROPPED)
    flow.unmatched = prefixed_counts(numeric, UNMATCHED)
    return flow


def losses(
    sent: Mapping[str, int], flows: Iterable[NodeFlow], recorded: Mapping[str, int], recording: Iterable[str]
) -> dict[str, int]:
    """Every loss, per edge, by name (see below); the values are message counts.

    ``'<topic> -> <node>'``: DDS, player to node; ``'<topic> @ <node> sync dropped|unmatched'``: the
    node's input queue; ``'<topic> -> recorder'``: node to recorder.
    ``sent``: messages the player published per topic; ``recorded``: messages the recorder wrote per
    topic; ``recording``: the topics the recorder subscribed to (outputs it did not record are not
    losses). Edges with nothing lost are included with 0 (so a report names what was checked).
    """
    recording = set(recording)
    out: dict[str, int] = {}
    for flow in flows:
        for topic, n in sorted(flow.received.items()):
            if topic in sent:
                out[f'{topic} -> {flow.name}'] = max(sent[topic] - n, 0)
        for topic, n in sorted(flow.dropped.items()):
            out[f'{topic} @ {flow.name} sync dropped'] = n
        for topic, n in sorted(flow.unmatched.items()):
            out[f'{topic} @ {flow.name} sync unmatched'] = n
        for topic, n in sorted(flow.published.items()):
            if topic in recording:
                out[f'{topic} -> recorder'] = max(n - recorded.get(topic, 0), 0)
    return out


def format_losses(lost: Mapping[str, int]) -> str:
    """``total (edge=n, ...)`` with only the non-zero edges named; ``0 (k edges checked)`` when none."""
    total = sum(lost.values())
    named = [f'{edge}={n}' for edge, n in lost.items() if n]
    if not named:
        return f'0 ({len(lost)} edges checked)'
    return f'{total} (' + ', '.join(named) + ')'


def sent_of(status: Any) -> dict[str, int]:
    """``sent <topic>`` counts of the player's DiagnosticStatus."""
    from mvg_ros.ros.diagnostics import prefixed_counts, status_values

    return prefixed_counts(status_values(status)[0], 'sent ')


class StatusListener:
    """The latest DiagnosticStatus of every node on ``/diagnostics`` but ``skip`` (thread-safe)."""

    def __init__(self, node: Any, skip: Iterable[str] = ()) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.qos import QoSProfile, ReliabilityPolicy

        self._skip = set(skip)
        self._lock = threading.Lock()
        self.latest: dict[str, Any] = {}
        qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        node.create_subscription(DiagnosticArray, '/diagnostics', self._on_array, qos)

    def _on_array(self, msg: Any) -> None:
        with self._lock:
            for status in msg.status:
                if status.name not in self._skip:
                    self.latest[status.name] = status

    def flows(self) -> list[NodeFlow]:
        """NodeFlow of every node whose status carries flow counts."""
        with self._lock:
            found = [flow_of(s) for s in self.latest.values()]
        return [f for f in found if not f.empty]
