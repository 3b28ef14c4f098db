"""``; did you mean 'x'?`` for a misspelt name: a leaf helper (standard library only).

Used where a name given by the user is checked against the accepted ones: parameter-file entries
and ``--grid`` keys (:mod:`mvg_ros.ros.graph_check`), ``--tolerance`` metrics
(:mod:`mvg_ros.bag.batch_gate`).
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable

__all__ = ['did_you_mean']


def did_you_mean(name: str, accepted: Iterable[str]) -> str:
    """``"; did you mean 'closest'?"`` if one accepted name is close to ``name``, else ``''``."""
    close = difflib.get_close_matches(name, sorted(set(accepted)), n=1)
    return f'; did you mean {close[0]!r}?' if close else ''
