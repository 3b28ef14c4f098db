"""CLI defects, each with the test that showed it: messages, help texts and exit paths of mvg-ros."""

import numpy as np
import pytest
from sensor_msgs.msg import CameraInfo, Image

from mvg_ros.bag.io import BagWriter
from mvg_ros.cli import main as cli_main

W, H = 64, 48
T0_NS = 1_700_000_000_000_000_000


def small_bag(path, n=5):
    """n 64x48 mono8 images and camera_infos on /stereo/left (a finished, healthy recording)."""
    rng = np.random.default_rng(0)
    with BagWriter(path, keep_partial=False) as writer:
        for i in range(n):
            stamp = T0_NS + i * 100_000_000
            img = Image(height=H, width=W, encoding='mono8', step=W)
            img.header.stamp.sec, img.header.stamp.nanosec = divmod(stamp, 10**9)
            img.data = rng.integers(0, 256, H * W, dtype=np.uint8).tobytes()
            writer.write('/stereo/left/image_rect', img, stamp)
            writer.write('/stereo/left/camera_info', CameraInfo(width=W, height=H), stamp)
    return path


@pytest.fixture(scope='module')
def bag(tmp_path_factory):
    return small_bag(tmp_path_factory.mktemp('cli_defects') / 'in')


# ------------------------------------------------------------------- 1. repair of a healthy bag
def test_repair_of_a_healthy_bag_says_it_is_intact(bag, tmp_path, capsys):
    assert cli_main(['repair', str(bag), str(tmp_path / 'out'), '--no-progress']) == 0
    out = capsys.readouterr().out
    first = out.splitlines()[0]
    assert f'{bag}: intact' in first and 'nothing to repair' in first and 'nothing was changed' in first, out
