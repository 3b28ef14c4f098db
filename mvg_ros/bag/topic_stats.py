"""Per-topic statistics of bag messages: the one definition used by info, eval, inspect and view.

For each topic, over its messages in the order they were read (log time order):

- ``count`` messages, ``total_bytes`` of CDR payload;
- ``stamps``: the header stamps when the type begins with a std_msgs/Header and some stamp is
  non-zero, else the log times (``stamp_source`` says which);
- ``span_s`` = max - min of the stamps, and **rate** ``rate_hz`` = (count - 1) / span_s: the rate
  at which the source stamped its data, unaffected by recording or replay delays (NaN for
  fewer than two messages or a zero span);
- ``gaps``: consecutive differences of the stamps: median and max (ms), and ``backwards``, the
  number of negative ones (a stamp going back: a bag loop, a clock reset);
- ``latency`` = log time - header stamp (ms; header types only): mean, p95 and max.

Stamp offsets between two topics (stereo inputs): for each stamp of ``a``, the distance to the
nearest stamp of ``b`` (:func:`stamp_offsets`). Pure numpy over raw CDR (header stamps are read
without deserialising).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from mvg_ros.bag.io import BagMessage, has_header, header_stamp_ns

__all__ = [
    'TopicStats',
    'StampOffsets',
    'add_message',
    'collect',
    'nearest_index',
    'stamp_offsets',
    'stereo_pairs',
]

_NAN = float('nan')


@dataclass
class TopicStats:
    """Statistics of one topic, filled message by message with :meth:`add` (times in ns)."""

    msgtype: str
    log_ns: list[int] = field(default_factory=list)
    header_ns: list[int] | None = None  # None: the type has no header
    total_bytes: int = 0

    def __post_init__(self) -> None:
        if self.header_ns is None and has_header(self.msgtype):
            self.header_ns = []

    def add(self, log_ns: int, data: bytes | memoryview) -> None:
        """Count one message logged at ``log_ns`` with CDR ``data``."""
        self.log_ns.append(log_ns)
        self.total_bytes += len(data)
        if self.header_ns is not None:
            self.header_ns.append(header_stamp_ns(data, self.msgtype))

    @property
    def count(self) -> int:
        """Messages seen."""
        return len(self.log_ns)

    @property
    def stamp_source(self) -> str:
        """'header' or 'log time': where :attr:`stamps` come from."""
        return 'header' if self.header_ns and any(self.header_ns) else 'log time'

    @property
    def stamps(self) -> np.ndarray:
        """int64 ns stamps in read order (see the module docstring)."""
        chosen = self.header_ns if self.stamp_source == 'header' else self.log_ns
        return np.asarray(chosen, dtype=np.int64)

    @property
    def first_log_ns(self) -> int:
        """Earliest log time (0 when empty)."""
        return min(self.log_ns) if self.log_ns else 0

    @property
    def last_log_ns(self) -> int:
        """Latest log time (0 when empty)."""
        return max(self.log_ns) if self.log_ns else 0

    @property
    def span_s(self) -> float:
        """Seconds from the first to the last of :attr:`stamps` (max - min)."""
        s = self.stamps
        return float(s.max() - s.min()) * 1e-9 if s.size else 0.0

    @property
    def rate_hz(self) -> float:
        """(count - 1) / span_s; NaN below two messages or for a zero span."""
        span = self.span_s
        return (self.count - 1) / span if self.count > 1 and span > 0 else _NAN

    @property
    def gaps_ms(self) -> np.ndarray:
        """Consecutive differences of :attr:`stamps`, ms."""
        return np.diff(self.stamps).astype(np.float64) * 1e-6

    @property
    def gap_median_ms(self) -> float:
        """Median gap, ms (NaN below two messages)."""
        g = self.gaps_ms
        return float(np.median(g)) if g.size else _NAN

    @property
    def gap_max_ms(self) -> float:
        """Largest gap, ms (NaN below two messages)."""
        g = self.gaps_ms
        return float(g.max()) if g.size else _NAN

    @property
    def backwards(self) -> int:
        """Gaps < 0: how often a stamp went back."""
        return int((self.gaps_ms < 0).sum())

    @property
    def latency_ms(self) -> np.ndarray | None:
        """Log time - header stamp per message (ms), None without a header."""
        if self.header_ns is None:
            return None
        return (np.asarray(self.log_ns, dtype=np.int64) - np.asarray(self.header_ns, dtype=np.int64)) * 1e-6

    def as_dict(self) -> dict[str, float | int | str | None]:
        """The figures as plain values (JSON: NaN -> None)."""
        out: dict[str, float | int | str | None] = {
            'count': self.count,
            'stamps': self.stamp_source,
            'rate_hz': self.rate_hz,
            'span_s': self.span_s,
            'gap_median_ms': self.gap_median_ms,
            'gap_max_ms': self.gap_max_ms,
            'backwards': self.backwards,
        }
        lat = self.latency_ms
        if lat is not None and lat.size:
            out.update(
                latency_mean_ms=float(lat.mean()),
                latency_p95_ms=float(np.percentile(lat, 95)),
                latency_max_ms=float(lat.max()),
            )
        return {k: None if isinstance(v, float) and math.isnan(v) else v for k, v in out.items()}


def add_message(
    stats: dict[str, TopicStats], topic: str, msgtype: str, log_ns: int, data: bytes | memoryview
) -> None:
    """Count one message into ``stats`` (topic -> TopicStats, created on its first message)."""
    st = stats.get(topic)
    if st is None:
        st = stats[topic] = TopicStats(msgtype)
    st.add(log_ns, data)


def collect(
    messages: Iterable[BagMessage], stats: dict[str, TopicStats] | None = None
) -> dict[str, TopicStats]:
    """Topic -> TopicStats of ``messages`` (added to ``stats`` when given)."""
    stats = {} if stats is None else stats
    for m in messages:
        add_message(stats, m.topic, m.msgtype, m.stamp_ns, m.data)
    return stats


@dataclass
class StampOffsets:
    """For each stamp of topic a, the distance to the nearest stamp of topic b."""

    a: str
    b: str
    pairs: int
    exact: int
    median_ms: float
    max_ms: float


def nearest_index(sorted_ns: np.ndarray, query_ns: np.ndarray) -> np.ndarray:
    """Index into sorted_ns of the nearest stamp to each query stamp."""
    idx = np.clip(np.searchsorted(sorted_ns, query_ns), 1, max(len(sorted_ns) - 1, 1))
    left = np.clip(idx - 1, 0, len(sorted_ns) - 1)
    right = np.clip(idx, 0, len(sorted_ns) - 1)
    return np.where(np.abs(query_ns - sorted_ns[left]) <= np.abs(sorted_ns[right] - query_ns), left, right)


def stamp_offsets(stats: dict[str, TopicStats], a: str, b: str) -> StampOffsets:
    """Offsets of topic ``a``'s stamps from topic ``b``'s nearest ones."""
    sa = stats[a].stamps
    sb = np.sort(stats[b].stamps)
    diff = np.abs(sb[nearest_index(sb, sa)] - sa) if sa.size and sb.size else np.zeros(0, dtype=np.int64)
    return StampOffsets(
        a,
        b,
        int(diff.size),
        int((diff == 0).sum()),
        float(np.median(diff)) * 1e-6 if diff.size else _NAN,
        float(diff.max()) * 1e-6 if diff.size else _NAN,
    )


def stereo_pairs(stats: dict[str, TopicStats]) -> list[tuple[str, str]]:
    """Header-stamped topics to compare: left vs right, image vs its camera_info, disparity vs left image."""
    stamped = {t for t, s in stats.items() if s.stamp_source == 'header'}
    kind = {t: stats[t].msgtype for t in stamped}
    pairs: list[tuple[str, str]] = []
    for t in sorted(stamped):
        if 'left' in t and (r := t.replace('left', 'right')) in stamped and kind[r] == kind[t]:
            pairs.append((t, r))
    for t in sorted(stamped):
        ns = t.rsplit('/', 1)[0]
        if kind[t] == 'sensor_msgs/msg/Image' and (info := f'{ns}/camera_info') in stamped:
            pairs.append((t, info))
        if kind[t] == 'stereo_msgs/msg/DisparityImage':
            lefts = (f'{ns}/left/image_rect', f'{ns}/left/image_rect_color')
            left = next((c for c in lefts if c in stamped), None)
            if left:
                pairs.append((t, left))
    return pairs
