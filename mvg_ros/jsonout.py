"""Strict JSON text for ``--json`` output and result files: a leaf helper (standard library only).

Every layer may import it (``mvg_ros.bag.eval_cli``, ``mvg_ros.bag.batch``, the command modules).
"""

from __future__ import annotations

import json
import math
from typing import Any

__all__ = ['json_text']


def json_text(value: Any) -> str:
    """``value`` as strict JSON text (indent 2) for ``--json`` output: NaN and inf become null."""

    def clean(v: Any) -> Any:
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        if isinstance(v, float) and not math.isfinite(v):
            return None
        return v

    return json.dumps(clean(value), indent=2, allow_nan=False)
