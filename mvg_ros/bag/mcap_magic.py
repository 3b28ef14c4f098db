"""The MCAP file magic and the footer check, standard library only.

Both bag reading (:mod:`mvg_ros.bag.io`, which names a recording that never finished) and
:mod:`mvg_ros.bag.repair` need them; here neither imports the other.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ['MAGIC', 'has_footer']

MAGIC = b'\x89MCAP0\r\n'


def has_footer(path: str | Path) -> bool:
    """True if the MCAP file ends with the closing magic (a writer that finished)."""
    path = Path(path)
    size = path.stat().st_size
    if size < 2 * len(MAGIC):
        return False
    with path.open('rb') as f:
        f.seek(size - len(MAGIC))
        return f.read(len(MAGIC)) == MAGIC
