"""The package's exception types. Every message names the topic, field or file and the value."""

__all__ = [
    'MvgError',
    'ConversionError',
    'CalibrationError',
    'ParameterError',
    'BagError',
    'DatasetError',
    'SynthError',
    'MetricsError',
]


class MvgError(Exception):
    """Base of every error mvg_ros raises on bad input; tools print it as one line and exit 1."""


class ConversionError(MvgError):
    """A ROS message could not be converted to or from arrays (encoding, size, step, ...)."""


class CalibrationError(MvgError):
    """A camera model or CameraInfo is invalid (NaN, zero or negative values, bad baseline)."""


class ParameterError(MvgError):
    """A parameter value is outside what the stage accepts."""


class BagError(MvgError):
    """A bag is missing, truncated, corrupted, or lacks a topic or message type."""


class DatasetError(MvgError):
    """A dataset folder does not follow the named layout (KITTI, EuRoC, Middlebury)."""


class SynthError(MvgError):
    """A synthetic-world request names an unknown scene/trajectory or an invalid size."""


class MetricsError(MvgError):
    """Trajectories cannot be compared (too few poses, no matching stamps, degenerate path)."""
