"""Parameter specs for the frozen dataclasses of each stage (pure; no rclpy).

A stage's parameters are one frozen dataclass whose fields are made with :func:`spec`. The ROS
layer (``mvg_ros.ros.params``) mirrors every field 1:1 onto a ROS parameter with a
``ParameterDescriptor`` built from this metadata; validation lives in the dataclass's
``__post_init__`` and raises :class:`mvg_ros.errors.ParameterError` naming field and value.
"""

from __future__ import annotations

import dataclasses
from typing import Any

__all__ = ['spec', 'ParamSpec', 'specs_of']


@dataclasses.dataclass(frozen=True)
class ParamSpec:
    """What the ROS layer needs to declare one parameter (range is inclusive; step 0 = any)."""

    description: str
    low: float | None = None
    high: float | None = None
    step: float = 0
    read_only: bool = False


def spec(
    default: Any,
    description: str,
    *,
    low: float | None = None,
    high: float | None = None,
    step: float = 0,
    read_only: bool = False,
) -> Any:
    """A dataclass field carrying a ParamSpec (units belong in the description)."""
    meta = {'spec': ParamSpec(description, low, high, step, read_only)}
    if isinstance(default, (list, dict, set)):
        return dataclasses.field(default_factory=lambda: type(default)(default), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def specs_of(cls: type) -> dict[str, tuple[dataclasses.Field[Any], ParamSpec]]:
    """Field name -> (field, ParamSpec) for every spec'd field of a dataclass type."""
    return {
        f.name: (f, f.metadata['spec'])
        for f in dataclasses.fields(cls)
        if 'spec' in f.metadata
    }
