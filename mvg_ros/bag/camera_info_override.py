"""`mvg-ros run BAG --camera-info LEFT.yaml,RIGHT.yaml`: re-process a recording with a new calibration.

The bag's left and right sensor_msgs/CameraInfo topics (the one CameraInfo topic whose name holds
``left`` and the one holding ``right``) are replaced on replay by the two calibration files
(camera_calibration_parsers' YAML, as ``mvg-ros calibrate`` and camera drivers write), each
message keeping its header (stamp and frame id). The nodes' ``rectify: true`` path then
undistorts and rectifies raw images with the new K, D, R, P.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from mvg_ros.errors import BagError, CalibrationError, ParameterError

__all__ = ['CameraInfoOverride']

CAMERA_INFO = 'sensor_msgs/msg/CameraInfo'


def _load(path: Path) -> Any:
    from mvg_ros.ros.convert import camera_info_from_yaml

    try:
        doc = yaml.safe_load(path.read_text(encoding='utf-8'))
    except OSError as exc:
        raise ParameterError(f'--camera-info {path}: {exc.strerror or exc}') from exc
    except yaml.YAMLError as exc:
        raise CalibrationError(f'{path}: not YAML ({str(exc).splitlines()[0]})') from exc
    return camera_info_from_yaml(doc, str(path))


class CameraInfoOverride:
    """Replaces the CDR of a bag's camera_info messages; ``spec`` is ``LEFT.yaml,RIGHT.yaml``.

    ``topics``: the bag's topic -> message type. ParameterError / CalibrationError / BagError name
    the file, the field or the topics when the spec, a YAML or the bag does not fit.
    """

    def __init__(self, spec: str, topics: Mapping[str, str]) -> None:
        parts = [p.strip() for p in spec.split(',')]
        if len(parts) != 2 or not all(parts):
            raise ParameterError(f'--camera-info {spec!r}: expected LEFT.yaml,RIGHT.yaml')
        infos = [_load(Path(p)) for p in parts]
        self.files = parts
        cams = [t for t, msgtype in topics.items() if msgtype == CAMERA_INFO]
        self.topics: dict[str, Any] = {}
        for side, info, path in zip(('left', 'right'), infos, parts, strict=True):
            found = [t for t in cams if side in t.lower()]
            if len(found) != 1:
                raise BagError(
                    f'--camera-info: {len(found)} CameraInfo topics of the bag name {side!r} '
                    f'({", ".join(cams) or "none"}); one is needed for {path}'
                )
            self.topics[found[0]] = (info, path)

    def __call__(self, topic: str, data: bytes) -> bytes:
        """The message's CDR, replaced when ``topic`` is one of the two camera_info topics."""
        entry = self.topics.get(topic)
        if entry is None:
            return data
        from rclpy.serialization import deserialize_message, serialize_message
        from sensor_msgs.msg import CameraInfo

        info, path = entry
        original = deserialize_message(bytes(data), CameraInfo)
        if (original.width, original.height) != (info.width, info.height):
            raise CalibrationError(
                f'--camera-info {path} is for {info.width}x{info.height} images but {topic} says '
                f'{original.width}x{original.height}'
            )
        replaced = copy.copy(info)
        replaced.header = original.header
        return bytes(serialize_message(replaced))
