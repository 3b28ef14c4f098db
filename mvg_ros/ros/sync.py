"""Time synchronisation of N stamped inputs with message_filters semantics, and its rclpy glue.

The policies are pure (stamps are ``int`` nanoseconds, items are any objects) so they are tested
without ROS; :class:`SyncedSubscriber` creates the subscriptions and feeds them. They choose what
stereo_image_proc does with ``approximate_sync`` / ``approximate_sync_tolerance_seconds``
(:func:`make_sync`):

- :class:`ExactTimeSync` (``approximate_sync`` false): message_filters ExactTime. A set is emitted
  when every input has a message with the same stamp; at most ``queue_size`` stamps wait, the
  oldest is dropped first; after a match, waiting stamps older than it are discarded.
- :class:`ApproximateTimeSync` (approximate, tolerance 0): message_filters ApproximateTime
  (per-input queues, pivot, candidate, age penalty 0.1, optional max interval, queue_size counted
  per input over queued + already-examined messages). Inter-message lower bounds are 0 (the
  message_filters default). Two deliberate differences, both about out-of-order stamps within one
  input, which message_filters assumes never happen: a message arriving with a stamp older than
  a message of its input already held during a candidate search cancels that search (as a queue
  overflow does) and is inserted in stamp order; one not newer than its input's last emitted message is
  counted unmatched (late) and discarded.
- :class:`ApproximateEpsilonSync` (approximate, tolerance > 0): message_filters
  ApproximateEpsilonTime: when every input has a message and the queue heads span at most the
  tolerance, they are emitted together; otherwise the oldest head is discarded. Per-input queues
  hold ``queue_size`` messages, the oldest dropped first; arrivals are kept in stamp order.

Counters, per input: ``received``, ``dropped_per_input`` (thrown out of a full queue),
``unmatched_per_input`` (discarded because no partner came, a better one did, or it was late),
``pending_per_input`` (waiting); ``matched`` counts emitted sets. For every input,
received = matched + dropped + unmatched + pending. The recent stamps of each input are kept
(``history``) so :meth:`offsets_ns` and :meth:`explain` can say *why* nothing syncs.
"""

from __future__ import annotations

import bisect
import itertools
import math
import threading
from collections import deque
from collections.abc import Callable, Sequence
from functools import partial
from typing import Any

from mvg_ros.errors import ParameterError
from mvg_ros.ros.convert import stamp_to_ns

__all__ = [
    'ExactTimeSync',
    'ApproximateTimeSync',
    'ApproximateEpsilonSync',
    'make_sync',
    'SyncedSubscriber',
]

Entry = tuple[int, int, Any]  # (stamp_ns, arrival sequence number, item)


class _Sync:
    """Counters, stamp history and explanations shared by every policy."""

    policy = ''

    def __init__(self, names: Sequence[str], queue_size: int, history: int = 64) -> None:
        if len(names) < 2:
            raise ParameterError(f'time sync needs at least 2 inputs, got {len(names)}: {list(names)}')
        if queue_size < 1:
            raise ParameterError(f'queue_size {queue_size} must be >= 1')
        self.names = list(names)
        self.queue_size = int(queue_size)
        n = len(self.names)
        self.received = [0] * n
        self.dropped_per_input = [0] * n
        self.unmatched_per_input = [0] * n
        self.matched = 0
        self.since_match = [0] * n  # messages received per input since the last emitted set
        self.last_matched_ns: tuple[int, ...] | None = None
        self.recent_spread_ns: deque[int] = deque(maxlen=history)  # max - min stamp of emitted sets
        self._stamps: list[deque[int]] = [deque(maxlen=history) for _ in range(n)]
        self._seq = itertools.count()

    # ------------------------------------------------------------------ input
    def add(self, index: int, stamp_ns: int, item: Any) -> list[tuple[Any, ...]]:
        """Feed one message of input ``index``; return the sets completed by it (usually 0 or 1)."""
        if not 0 <= index < len(self.names):
            raise ParameterError(f'input index {index} out of range 0..{len(self.names) - 1}')
        stamp_ns = int(stamp_ns)
        self.received[index] += 1
        self.since_match[index] += 1
        self._stamps[index].append(stamp_ns)
        out: list[tuple[Any, ...]] = []
        self._add(index, (stamp_ns, next(self._seq), item), out)
        return out

    def _add(self, index: int, entry: Entry, out: list[tuple[Any, ...]]) -> None:
        raise NotImplementedError

    def _emit(self, entries: Sequence[Entry], out: list[tuple[Any, ...]]) -> None:
        stamps = tuple(e[0] for e in entries)
        self.matched += 1
        self.since_match = [0] * len(self.names)
        self.last_matched_ns = stamps
        self.recent_spread_ns.append(max(stamps) - min(stamps))
        out.append(tuple(e[2] for e in entries))

    # ------------------------------------------------------------------ counters
    @property
    def pending_per_input(self) -> list[int]:
        """Messages of each input currently held."""
        raise NotImplementedError

    @property
    def dropped(self) -> int:
        """Messages thrown out of full queues, all inputs."""
        return sum(self.dropped_per_input)

    @property
    def unmatched(self) -> int:
        """Messages discarded without a partner (or superseded, or late), all inputs."""
        return sum(self.unmatched_per_input)

    # ------------------------------------------------------------------ diagnosis
    def offsets_ns(self, index: int, ref: int = 0) -> list[int]:
        """Recent stamps of input ``index`` minus the nearest recent stamp of input ``ref`` (ns)."""
        ref_stamps = sorted(self._stamps[ref])
        if not ref_stamps:
            return []
        out = []
        for s in self._stamps[index]:
            k = bisect.bisect_left(ref_stamps, s)
            near = [ref_stamps[j] for j in (k - 1, k) if 0 <= j < len(ref_stamps)]
            out.append(min((s - r for r in near), key=abs))
        return out

    def _offset_summary(self) -> list[tuple[str, float, float]]:
        """(name, mean |offset| ms, max |offset| ms) of each input vs input 0, offsets != 0 only."""
        rows = []
        for i in range(1, len(self.names)):
            offs = [abs(o) for o in self.offsets_ns(i)]
            if offs and max(offs) > 0:
                rows.append((self.names[i], sum(offs) / len(offs) / 1e6, max(offs) / 1e6))
        return rows

    def _policy_hint(self, rows: list[tuple[str, float, float]]) -> str:
        raise NotImplementedError

    def _differences(self, rows: list[tuple[str, float, float]]) -> str:
        """'A and B stamps differ by ...' for rows of (input name, mean ms, max ms) against input 0."""
        return '; '.join(
            f'{self.names[0]} and {name} stamps differ by {mean:.1f} ms on average (max {mx:.1f} ms)'
            for name, mean, mx in rows
        )

    def explain(self) -> str:
        """One or more human sentences on the sync state: what is missing and what to change."""
        missing = [name for name, count in zip(self.names, self.received, strict=True) if count == 0]
        counts = ', '.join(f'{name} {count}' for name, count in zip(self.names, self.received, strict=True))
        if missing:
            return (
                f'no message yet on {", ".join(missing)} (received: {counts}); check the topic names, '
                f'remappings and that the publisher QoS (reliability) is compatible'
            )
        since = list(zip(self.names, self.since_match, strict=True))
        stopped = [name for name, n in since if n == 0]
        flowing = [(name, n) for name, n in since if n > self.queue_size]
        if stopped and flowing:  # a one-sided stream: offsets to old stamps and queue drops would mislead
            others = ', '.join(f'{name} {n}' for name, n in flowing)
            return (
                f'no message on {", ".join(stopped)} since the last synchronised set, while {others} '
                f'arrived (queue_size={self.queue_size}: the older ones were dropped): that input has '
                f'stopped (its publisher, topic name or QoS) ({self.matched} sets matched, '
                f'received: {counts})'
            )
        parts = []
        rows = self._offset_summary()
        hint = self._policy_hint(rows)
        if hint:  # stamps that cannot pair; the queue drops follow from it
            parts.append(hint)
        for name, drops in zip(self.names, self.dropped_per_input, strict=True):
            if drops and not hint:
                parts.append(
                    f'{name} dropped {drops} messages from a full queue (queue_size={self.queue_size}): '
                    f'its partners arrive too late; raise queue_size'
                )
        if not parts:
            if self.matched:
                return f'synchronising: {self.matched} sets matched ({self.policy}); received: {counts}'
            return f'waiting for matching stamps ({self.policy}); received: {counts}'
        status = f'{self.matched} sets matched, received: {counts}'
        return '; '.join(parts) + f' ({status})'


def _ceil_s(ms: float) -> str:
    """A tolerance in seconds (1 ms granularity, strictly above ``ms``) as text."""
    return f'{max(1, math.floor(ms) + 1) / 1000:.3f}'


class ExactTimeSync(_Sync):
    """message_filters ExactTime: emit when all inputs have a message with the same stamp."""

    policy = 'exact time'

    def __init__(self, names: Sequence[str], queue_size: int, history: int = 64) -> None:
        super().__init__(names, queue_size, history)
        self._tuples: dict[int, list[Entry | None]] = {}

    def _add(self, index: int, entry: Entry, out: list[tuple[Any, ...]]) -> None:
        stamp = entry[0]
        slots = self._tuples.setdefault(stamp, [None] * len(self.names))
        if slots[index] is not None:  # same stamp twice on one input: the newer replaces it
            self.unmatched_per_input[index] += 1
        slots[index] = entry
        if all(s is not None for s in slots):
            del self._tuples[stamp]
            self._emit([s for s in slots if s is not None], out)
            for old in [t for t in self._tuples if t < stamp]:  # older than a match: never complete
                self._discard(old, self.unmatched_per_input)
        while len(self._tuples) > self.queue_size:
            self._discard(min(self._tuples), self.dropped_per_input)

    def _discard(self, stamp: int, counter: list[int]) -> None:
        for i, s in enumerate(self._tuples.pop(stamp)):
            if s is not None:
                counter[i] += 1

    @property
    def pending_per_input(self) -> list[int]:
        """Messages of each input waiting for partners."""
        slots = list(self._tuples.values())
        return [sum(1 for s in slots if s[i] is not None) for i in range(len(self.names))]

    def _policy_hint(self, rows: list[tuple[str, float, float]]) -> str:
        if not rows:
            return ''
        worst = max(r[2] for r in rows)
        differ = self._differences(rows)
        return (
            f'{differ}; exact sync needs equal stamps: set approximate_sync:=true and '
            f'approximate_sync_tolerance_seconds >= {_ceil_s(worst)}'
        )


class ApproximateEpsilonSync(_Sync):
    """message_filters ApproximateEpsilonTime: emit queue heads that span <= ``epsilon_ns``."""

    policy = 'approximate time with tolerance'

    def __init__(self, names: Sequence[str], queue_size: int, epsilon_ns: int, history: int = 64) -> None:
        super().__init__(names, queue_size, history)
        if epsilon_ns < 0:
            raise ParameterError(f'approximate sync tolerance {epsilon_ns} ns must be >= 0')
        self.epsilon_ns = int(epsilon_ns)
        self._queues: list[list[Entry]] = [[] for _ in self.names]

    def _add(self, index: int, entry: Entry, out: list[tuple[Any, ...]]) -> None:
        queue = self._queues[index]
        bisect.insort(queue, entry, key=lambda e: e[0])
        if len(queue) > self.queue_size:
            queue.pop(0)
            self.dropped_per_input[index] += 1
        while all(self._queues):
            heads = [q[0][0] for q in self._queues]
            start = heads.index(min(heads))
            if max(heads) - heads[start] <= self.epsilon_ns:
                self._emit([q.pop(0) for q in self._queues], out)
            else:
                self._queues[start].pop(0)
                self.unmatched_per_input[start] += 1

    @property
    def pending_per_input(self) -> list[int]:
        """Messages of each input queued."""
        return [len(q) for q in self._queues]

    def _policy_hint(self, rows: list[tuple[str, float, float]]) -> str:
        tol_ms = self.epsilon_ns / 1e6
        wide = [r for r in rows if r[1] > tol_ms]
        if not wide:
            return ''
        worst = max(r[2] for r in wide)
        differ = self._differences(wide)
        return (
            f'{differ}, more than the tolerance approximate_sync_tolerance_seconds='
            f'{self.epsilon_ns / 1e9:g}: set approximate_sync_tolerance_seconds >= {_ceil_s(worst)}'
        )


class ApproximateTimeSync(_Sync):
    """message_filters ApproximateTime (see the module docstring for the two deviations)."""

    policy = 'approximate time'

    def __init__(
        self,
        names: Sequence[str],
        queue_size: int,
        max_interval_ns: int | None = None,
        age_penalty: float = 0.1,
        history: int = 64,
    ) -> None:
        super().__init__(names, queue_size, history)
        if max_interval_ns is not None and max_interval_ns < 0:
            raise ParameterError(f'max interval {max_interval_ns} ns must be >= 0')
        if age_penalty < 0:
            raise ParameterError(f'age penalty {age_penalty} must be >= 0')
        self.max_interval_ns = max_interval_ns
        self.age_penalty = float(age_penalty)
        n = len(self.names)
        self._deques: list[list[Entry]] = [[] for _ in range(n)]
        self._past: list[list[Entry]] = [[] for _ in range(n)]
        self._has_dropped = [False] * n
        self._last_out: list[int | None] = [None] * n
        self._candidate: list[Entry] | None = None
        self._pivot: int | None = None
        self._pivot_ns = 0
        self._cand_start = 0
        self._cand_end = 0

    # --------------------------------------------------------------- message_filters primitives
    def _add(self, index: int, entry: Entry, out: list[tuple[Any, ...]]) -> None:
        last = self._last_out[index]
        if last is not None and entry[0] <= last:  # late: its input already emitted a newer one
            self.unmatched_per_input[index] += 1
            return
        held = self._deques[index] or self._past[index]
        if self._pivot is not None and held and entry[0] < held[-1][0]:
            self._cancel_candidate()  # older than a message already in the search: restart it
        bisect.insort(self._deques[index], entry, key=lambda e: e[0])
        if all(self._deques):
            self._process(out)
        if len(self._deques[index]) + len(self._past[index]) > self.queue_size:
            self._recover_all()
            self._deques[index].pop(0)
            self.dropped_per_input[index] += 1
            self._has_dropped[index] = True
            if self._pivot is not None:
                self._candidate = None
                self._pivot = None
                self._process(out)

    def _cancel_candidate(self) -> None:
        self._recover_all()
        self._candidate = None
        self._pivot = None

    def _recover_all(self) -> None:
        for i, past in enumerate(self._past):
            if past:
                self._deques[i][:0] = past
                self._past[i] = []

    def _recover(self, moves: list[int]) -> None:
        for i, count in enumerate(moves):
            for _ in range(count):
                self._deques[i].insert(0, self._past[i].pop())

    def _move_front_to_past(self, i: int) -> None:
        self._past[i].append(self._deques[i].pop(0))

    def _delete_front(self, i: int) -> None:
        self._deques[i].pop(0)
        self.unmatched_per_input[i] += 1

    def _make_candidate(self, start_ns: int, end_ns: int) -> None:
        self._candidate = [q[0] for q in self._deques]
        for i, past in enumerate(self._past):  # a better candidate: the examined messages are gone
            self.unmatched_per_input[i] += len(past)
            past.clear()
        self._cand_start, self._cand_end = start_ns, end_ns

    def _publish(self, out: list[tuple[Any, ...]]) -> None:
        assert self._candidate is not None
        self._emit(self._candidate, out)
        self._candidate = None
        self._pivot = None
        self._recover_all()
        for i, q in enumerate(self._deques):
            self._last_out[i] = q.pop(0)[0]  # the candidate is the oldest held message of each input

    @staticmethod
    def _bounds(times: list[int]) -> tuple[int, int, int, int]:
        """(start index, start, end index, end): first index of the min, last index of the max."""
        start_i = end_i = 0
        for i, t in enumerate(times):
            if t < times[start_i]:
                start_i = i
            if t >= times[end_i]:
                end_i = i
        return start_i, times[start_i], end_i, times[end_i]

    def _worse(self, end_ns: int, start_ns: int) -> bool:
        return (end_ns - self._cand_end) * (1 + self.age_penalty) >= (start_ns - self._cand_start)

    def _process(self, out: list[tuple[Any, ...]]) -> None:
        while all(self._deques):
            start_i, start_ns, end_i, end_ns = self._bounds([q[0][0] for q in self._deques])
            for i in range(len(self.names)):
                if i != end_i:
                    self._has_dropped[i] = False
            if self._pivot is None:
                if self.max_interval_ns is not None and end_ns - start_ns > self.max_interval_ns:
                    self._delete_front(start_i)
                    continue
                if self._has_dropped[end_i]:
                    self._delete_front(start_i)
                    continue
                self._make_candidate(start_ns, end_ns)
                self._pivot, self._pivot_ns = end_i, end_ns
                self._move_front_to_past(start_i)
            elif self._worse(end_ns, start_ns):
                self._move_front_to_past(start_i)
            else:
                self._make_candidate(start_ns, end_ns)
                self._move_front_to_past(start_i)
            if start_i == self._pivot or self._worse(end_ns, self._pivot_ns):
                self._publish(out)
            elif not all(self._deques):
                self._virtual_search(out)

    def _virtual_search(self, out: list[tuple[Any, ...]]) -> None:
        """Prove the candidate optimal assuming no input gets a message older than it already has."""
        moves = [0] * len(self.names)
        while True:
            times = [
                q[0][0] if q else max(p[-1][0], self._pivot_ns)
                for q, p in zip(self._deques, self._past, strict=True)
            ]
            start_i, start_ns, _, end_ns = self._bounds(times)
            if self._worse(end_ns, self._pivot_ns):
                self._publish(out)
                return
            if not self._worse(end_ns, start_ns) or not self._deques[start_i]:
                self._recover(moves)
                return
            self._move_front_to_past(start_i)
            moves[start_i] += 1

    @property
    def pending_per_input(self) -> list[int]:
        """Messages of each input held (queued or examined)."""
        return [len(q) + len(p) for q, p in zip(self._deques, self._past, strict=True)]

    def _policy_hint(self, rows: list[tuple[str, float, float]]) -> str:
        if self.max_interval_ns is None:
            return ''
        tol_ms = self.max_interval_ns / 1e6
        wide = [r for r in rows if r[1] > tol_ms]
        if not wide:
            return ''
        worst = max(r[2] for r in wide)
        differ = self._differences(wide)
        return f'{differ}, more than the max interval {tol_ms:g} ms: raise it to >= {_ceil_s(worst)} s'


def make_sync(names: Sequence[str], queue_size: int, approximate: bool, tolerance_s: float) -> _Sync:
    """The policy stereo_image_proc picks: exact; approximate (tolerance 0); epsilon (tolerance > 0)."""
    if not approximate:
        return ExactTimeSync(names, queue_size)
    if tolerance_s < 0 or not math.isfinite(tolerance_s):
        raise ParameterError(f'approximate_sync_tolerance_seconds {tolerance_s} must be finite and >= 0')
    if tolerance_s == 0:
        return ApproximateTimeSync(names, queue_size)
    if tolerance_s * 1e9 >= 2**63:  # no stamp difference is that large: an error, not "no limit"
        raise ParameterError(f'approximate_sync_tolerance_seconds {tolerance_s} is too large (>= 2^63 ns)')
    return ApproximateEpsilonSync(names, queue_size, round(tolerance_s * 1e9))


class SyncedSubscriber:
    """Subscribe to N stamped topics and call ``callback(*msgs)`` for each synchronised set.

    ``inputs`` is ``[(topic, msg_type), ...]`` (each type must have a ``header``); the stamps
    compared are ``header.stamp``. ``self.sync`` is the policy object (counters, ``explain()``).
    """

    def __init__(
        self,
        node: Any,
        inputs: Sequence[tuple[str, Any]],
        qos: Any,
        queue_size: int,
        approximate: bool,
        tolerance_s: float,
        callback: Callable[..., None],
    ) -> None:
        for topic, msg_type in inputs:
            if 'header' not in msg_type.get_fields_and_field_types():
                raise ParameterError(f'{topic}: {msg_type.__name__} has no header stamp to synchronise on')
        self.sync = make_sync([topic for topic, _ in inputs], queue_size, approximate, tolerance_s)
        self._node = node
        self._callback = callback
        self._lock = threading.Lock()
        self._subs = [
            node.create_subscription(msg_type, topic, partial(self._on_message, i), qos)
            for i, (topic, msg_type) in enumerate(inputs)
        ]

    def _on_message(self, index: int, msg: Any) -> None:
        stamp_ns = stamp_to_ns(msg.header.stamp)
        with self._lock:
            sets = self.sync.add(index, stamp_ns, msg)
        for msgs in sets:
            self._callback(*msgs)

    def destroy(self) -> None:
        """Destroy the subscriptions (the counters stay readable)."""
        for sub in self._subs:
            self._node.destroy_subscription(sub)
        self._subs = []
