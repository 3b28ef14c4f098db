"""What the `mvg-ros inspect` report shows, as data: read by the HTML writer and the Rerun export.

:mod:`mvg_ros.report.inspect` builds a :class:`Report` from a bag and writes it as HTML;
:mod:`mvg_ros.report.rerun_export` writes the same report as a Rerun recording. Both import it
from here, so neither imports the other's module at import time or for types.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from mvg_ros.report import plots

if TYPE_CHECKING:
    from mvg_ros.bag.topic_stats import StampOffsets, TopicStats

__all__ = ['TRACKING_STATES', 'CloudFrame', 'DiagSeries', 'FeatureFrame', 'Report']

#: the values of the `state` key of the odometry node's diagnostics (its TrackingState), in plot order
TRACKING_STATES = ('OK', 'FEW_FEATURES', 'RECOVERING', 'LOST')



@dataclass
class CloudFrame:
    """A point cloud of one chosen frame (metres, in frame_id) and where it came from."""

    label: str
    stamp_ns: int
    xyz: np.ndarray
    rgb: np.ndarray | None
    optical: bool
    frame_id: str
    source: str


@dataclass
class DiagSeries:
    """Numeric key/values of one diagnostic status name over time (stamps in ns)."""

    values: dict[str, tuple[list[int], list[float]]] = field(default_factory=dict)
    levels: tuple[list[int], list[int]] = field(default_factory=lambda: ([], []))
    #: the numeric key/values of each status message, in the order of ``levels`` (the CSV's rows)
    samples: list[dict[str, float]] = field(default_factory=list)


@dataclass
class FeatureFrame:
    """One frame of a features/image topic: RGB uint8 (H,W,3) and its header stamp."""

    topic: str
    index: int
    stamp_ns: int
    rgb: np.ndarray


@dataclass
class Report:
    """Everything the report shows; t0_ns is the first stamp of the bag (times are relative to it)."""

    bag: str
    t0_ns: int
    topics: dict[str, TopicStats] = field(default_factory=dict)  # see mvg_ros.bag.topic_stats
    offsets: list[StampOffsets] = field(default_factory=list)
    strip: list[plots.StripRow] = field(default_factory=list)
    strip_stamps_ns: list[int] = field(default_factory=list)
    strip_ref: str = ''
    trajectories: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    trajectory_frames: dict[str, str] = field(default_factory=dict)  # topic -> frame_id of its poses
    trajectory_children: dict[str, str] = field(default_factory=dict)  # Odometry topic -> child_frame_id
    aligned: dict[str, np.ndarray] = field(default_factory=dict)  # estimate -> xyz in the GT frame (N,3)
    gt_label: str = ''
    errors: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    #: estimate -> (stamps ns, distance along the ground truth from the first matched pose m (N,),
    #: aligned estimate - ground truth m (N,3) in the ground truth's frame): the same poses as errors
    error_xyz: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=dict)
    error_note: str = ''
    clouds: list[CloudFrame] = field(default_factory=list)
    diagnostics: dict[str, DiagSeries] = field(default_factory=dict)
    states: dict[str, tuple[list[int], list[str]]] = field(default_factory=dict)  # status -> stamps, states
    t_end_ns: int = 0  # the last stamp of the bag(s): the last state holds until then
    features: list[FeatureFrame] = field(default_factory=list)
    missing: dict[str, str] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def drawn(self, topic: str) -> np.ndarray:
        """Positions (N,3) m to draw: aligned onto the ground truth if matched, else as recorded."""
        return self.aligned.get(topic, self.trajectories[topic][1])

    def state_time(self, name: str) -> dict[str, tuple[int, float]]:
        """State -> (samples, s held) of one status; a sample holds until the next, the last to t_end_ns."""
        stamps, states = self.states[name]
        ts = np.asarray(stamps, dtype=np.int64)
        order = np.argsort(ts, kind='stable')
        held = np.diff(np.append(ts[order], max(self.t_end_ns, int(ts.max())))) * 1e-9
        out: dict[str, tuple[int, float]] = {}
        for k, dt in zip(order, held, strict=True):
            n, total = out.get(states[k], (0, 0.0))
            out[states[k]] = (n + 1, total + float(dt))
        return {state: out[state] for state in TRACKING_STATES if state in out}
