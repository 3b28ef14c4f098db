"""``mvg-ros info BAG``: topics, types, message counts, rates and time span of a bag.

Counts, rates and spans come from one scan of the messages' log times (the bag's own index
holds counts only). rate_hz = (count - 1) / (last - first log time) per topic.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from mvg_ros.bag.io import bag_topics, read_messages

__all__ = ['TopicStats', 'scan_bag', 'format_info', 'add_arguments', 'run']


@dataclass
class TopicStats:
    """Per-topic figures from a scan (log times in ns)."""

    msgtype: str
    count: int = 0
    first_ns: int = 0
    last_ns: int = 0
    total_bytes: int = 0

    @property
    def rate_hz(self) -> float:
        """Mean message rate over the topic's own span (0 for fewer than 2 messages)."""
        span = self.last_ns - self.first_ns
        return (self.count - 1) * 1e9 / span if self.count > 1 and span > 0 else 0.0


def _storage(path: Path) -> str:
    if path.suffix == '.bag':
        return 'ROS 1 bag'
    if path.is_file():
        return f'{path.suffix[1:]} storage file'
    kinds = {p.suffix for p in path.iterdir()}
    storage = 'mcap' if '.mcap' in kinds else 'sqlite3' if '.db3' in kinds else 'unknown storage'
    return f'rosbag2 directory, {storage}'


def scan_bag(path: str | Path, progress: bool = False) -> dict[str, TopicStats]:
    """Topic -> TopicStats from one pass over the bag (BagError if it is not readable)."""
    topics = bag_topics(path)
    stats = {topic: TopicStats(msgtype) for topic, (msgtype, _) in topics.items()}
    total = sum(count for _, count in topics.values())
    with tqdm(total=total, unit='msg', disable=not progress, file=sys.stderr, leave=False, delay=1.0) as bar:
        for msg in read_messages(path):
            st = stats[msg.topic]
            if st.count == 0:
                st.first_ns = msg.stamp_ns
            st.count += 1
            st.last_ns = msg.stamp_ns
            st.total_bytes += len(msg.data)
            bar.update()
    return stats


def format_info(path: str | Path, stats: dict[str, TopicStats]) -> str:
    """The one-screen summary printed by ``mvg-ros info``."""
    path = Path(path)
    active = [s for s in stats.values() if s.count]
    count = sum(s.count for s in stats.values())
    lines = [f'bag:        {path} ({_storage(path)})', f'messages:   {count}']
    if active:
        start = min(s.first_ns for s in active)
        end = max(s.last_ns for s in active)
        span = f'{(end - start) / 1e9:.3f} s  (log time {start / 1e9:.9f} .. {end / 1e9:.9f} s)'
        lines.append(f'time span:  {span}')
    else:
        lines.append('time span:  empty bag')
    width = max([len('topic')] + [len(t) for t in stats])
    twidth = max([len('type')] + [len(s.msgtype) for s in stats.values()])
    lines.append('')
    head = f'{"count":>7}  {"rate_hz":>9}  {"span_s":>9}  {"avg_bytes":>10}'
    lines.append(f'{"topic":<{width}}  {"type":<{twidth}}  {head}')
    for topic in sorted(stats):
        s = stats[topic]
        avg_bytes = round(s.total_bytes / s.count) if s.count else 0
        figures = f'{s.count:>7}  {s.rate_hz:>9.3f}  {(s.last_ns - s.first_ns) / 1e9:>9.3f}  {avg_bytes:>10}'
        lines.append(f'{topic:<{width}}  {s.msgtype:<{twidth}}  {figures}')
    return '\n'.join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``mvg-ros info``."""
    parser.add_argument('bag', type=Path, help='rosbag2 directory, .mcap / .db3 file or ROS 1 .bag')
    parser.add_argument('--no-progress', action='store_true', help='no progress bar while scanning')


def run(args: argparse.Namespace) -> int:
    """Print the summary; BagError propagates (one line, exit 1 via the CLI)."""
    stats = scan_bag(args.bag, progress=not args.no_progress)
    print(format_info(args.bag, stats))
    return 0
