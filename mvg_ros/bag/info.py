"""``mvg-ros info BAG``: topics, types, message counts, rates and time span of a bag.

Counts, rates, spans and gaps come from one scan of the messages (the bag's own index holds
counts only), with the definitions of :mod:`mvg_ros.bag.topic_stats`: rate_hz = (count - 1) /
span of the topic's header stamps (log times for a type without a header, or all-zero stamps).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tqdm import tqdm

from mvg_ros.bag.io import bag_topics, read_messages
from mvg_ros.bag.topic_stats import TopicStats, collect

__all__ = ['scan_bag', 'format_info', 'add_arguments', 'run']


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
    bar_options = dict(total=total, unit='msg', disable=not progress, file=sys.stderr, leave=False, delay=1.0)
    messages = tqdm(read_messages(path), **bar_options)
    return collect(messages, stats)


def format_info(path: str | Path, stats: dict[str, TopicStats]) -> str:
    """The one-screen summary printed by ``mvg-ros info``."""
    path = Path(path)
    active = [s for s in stats.values() if s.count]
    count = sum(s.count for s in stats.values())
    lines = [f'bag:        {path} ({_storage(path)})', f'messages:   {count}']
    if active:
        start = min(s.first_log_ns for s in active)
        end = max(s.last_log_ns for s in active)
        span = f'{(end - start) / 1e9:.3f} s  (log time {start / 1e9:.9f} .. {end / 1e9:.9f} s)'
        lines.append(f'time span:  {span}')
    else:
        lines.append('time span:  empty bag')
    width = max([len('topic')] + [len(t) for t in stats])
    twidth = max([len('type')] + [len(s.msgtype) for s in stats.values()])
    lines.append('')
    head = f'{"count":>7}  {"rate_hz":>9}  {"span_s":>9}  {"gap_max_ms":>10}  {"avg_bytes":>10}  stamps'
    lines.append(f'{"topic":<{width}}  {"type":<{twidth}}  {head}')
    for topic in sorted(stats):
        s = stats[topic]
        avg_bytes = round(s.total_bytes / s.count) if s.count else 0
        figures = (
            f'{s.count:>7}  {s.rate_hz:>9.3f}  {s.span_s:>9.3f}  {s.gap_max_ms:>10.1f}  {avg_bytes:>10}  '
            f'{s.stamp_source.replace(" ", "_")}'
        )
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
