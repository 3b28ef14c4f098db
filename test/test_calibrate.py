"""`mvg-ros calibrate` on rendered views of a known rig (board_rig): accuracy, outputs, bad input."""

from __future__ import annotations

import re

import cv2
import numpy as np
import pytest
import yaml
from board_rig import RIG, calibration_views, renderers

from mvg_ros.bag.io import BagWriter
from mvg_ros.cli import main
from mvg_ros.ros.convert import array_to_image

BOARD_ARGS = ('--board', '9x6', '--square', '0.03')
SUMMARY = re.compile(
    r'views_used=(\d+) views_rejected=(\d+) rms_left_px=(\S+) rms_right_px=(\S+) rms_stereo_px=(\S+) '
    r'baseline_m=(\S+) epipolar_err_px_median=(\S+) rect_row_err_px_mean=(\S+)$'
)


@pytest.fixture(scope='module')
def rig() -> tuple[list[tuple[np.ndarray, np.ndarray]], list[np.ndarray]]:
    return calibration_views(15)


def write_folder(folder, pairs) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for i, (a, b) in enumerate(pairs):
        cv2.imwrite(str(folder / f'left_{i:02d}.png'), a)
        cv2.imwrite(str(folder / f'right_{i:02d}.png'), b)


def matrix(doc: dict, key: str) -> np.ndarray:
    m = doc[key]
    return np.array(m['data'], float).reshape(m['rows'], m['cols'])


def calibrate(capsys, *args: str) -> tuple[int, str, str]:
    rc = main(['calibrate', *args])
    out, err = capsys.readouterr()
    return rc, out, err


def test_calibration_of_a_known_rig_from_a_folder(rig, tmp_path, capsys) -> None:
    pairs, poses = rig
    write_folder(tmp_path / 'views', pairs)
    (tmp_path / 'views' / 'notes.txt').write_text('other files are ignored')
    out = tmp_path / 'cal'
    rc, stdout, _ = calibrate(capsys, str(tmp_path / 'views'), *BOARD_ARGS, '--out', str(out))
    assert rc == 0
    summary = SUMMARY.search(stdout.strip().splitlines()[-1])
    assert summary is not None, stdout
    used, rejected = int(summary.group(1)), int(summary.group(2))
    assert used + rejected == 15 and used >= 14
    left, right = (yaml.safe_load((out / f'{side}.yaml').read_text()) for side in ('left', 'right'))
    size_and_model = (left['image_width'], left['image_height'], left['distortion_model'])
    assert size_and_model == (RIG.width, RIG.height, 'plumb_bob')
    for doc, K in ((left, RIG.K_left), (right, RIG.K_right)):
        Kc = matrix(doc, 'camera_matrix')
        assert np.all(np.abs(np.diag(Kc)[:2] / np.diag(K)[:2] - 1) < 0.003)  # focal lengths within 0.3 %
        assert np.all(np.abs(Kc[:2, 2] - K[:2, 2]) < 1.0)  # principal points within 1 px
    P1, P2 = matrix(left, 'projection_matrix'), matrix(right, 'projection_matrix')
    baseline = -P2[0, 3] / P2[0, 0]
    assert abs(baseline / RIG.baseline_m - 1) < 0.003
    assert float(summary.group(6)) == pytest.approx(baseline, rel=1e-4)
    # the true corners, rectified with the written YAMLs, agree in row
    rows = []
    left_cam, right_cam = renderers()
    for T in poses:
        uv = [left_cam.corners(T), right_cam.corners(RIG.T_right_left @ T)]
        rect = [
            cv2.undistortPoints(p.reshape(-1, 1, 2), matrix(doc, 'camera_matrix'),
                                matrix(doc, 'distortion_coefficients'), R=matrix(doc, 'rectification_matrix'),
                                P=matrix(doc, 'projection_matrix')).reshape(-1, 2)
            for p, doc in zip(uv, (left, right), strict=True)
        ]
        rows.append(np.abs(rect[0][:, 1] - rect[1][:, 1]))
    assert np.mean(np.concatenate(rows)) <= 0.1
    assert P1[1, 1] == pytest.approx(P2[1, 1]) and P2[1, 3] == 0.0
    assert float(summary.group(8)) < 0.1 and float(summary.group(7)) < 0.1
    report = out / 'report'
    for name in ('index.html', 'per_view_error.png', 'coverage_left.png', 'coverage_right.png',
                 'epipolar_error.png', 'rectified_pair.png'):
        assert (report / name).stat().st_size > 1000, name
    assert 'left_14.png + right_14.png' in (report / 'index.html').read_text()


def test_a_bad_view_is_rejected_and_named(rig, tmp_path, capsys) -> None:
    pairs, _ = rig
    pairs = list(pairs[:10])
    # a view whose right image is of another moment: the board moved between the two exposures
    other, _ = calibration_views(1, seed=99)
    pairs[4] = (pairs[4][0], other[0][1])
    write_folder(tmp_path / 'views', pairs)
    rc, stdout, _ = calibrate(capsys, str(tmp_path / 'views'), *BOARD_ARGS, '--out', str(tmp_path / 'cal'))
    assert rc == 0
    assert 'rejected left_04.png + right_04.png: stereo reprojection RMS' in stdout
    summary = SUMMARY.search(stdout.strip().splitlines()[-1])
    assert summary is not None and int(summary.group(1)) + int(summary.group(2)) == 10
    assert stdout.count('calibrate: rejected') == int(summary.group(2))  # every rejected view is named
    assert float(summary.group(5)) < 0.1  # the stereo RMS without it
    assert 'stereo reprojection RMS' in (tmp_path / 'cal' / 'report' / 'index.html').read_text()


def test_a_bag_whose_images_share_no_stamp_is_refused(rig, tmp_path, capsys) -> None:
    pairs, _ = rig
    bag = tmp_path / 'rig'
    with BagWriter(bag) as writer:
        for i, (a, b) in enumerate(pairs[:6]):
            stamp = 1_700_000_000_000_000_000 + i * 100_000_000
            writer.write('/cam/left/image_raw', array_to_image(a, 'mono8', stamp, 'left'), stamp)
            writer.write('/cam/right/image_raw', array_to_image(b, 'mono8', stamp + 1, 'right'), stamp + 1)
    line = one_line_error(capsys, str(bag), *BOARD_ARGS, '--out', str(tmp_path / 'c'))
    assert 'no /cam/left/image_raw and /cam/right/image_raw images share a header stamp' in line
    line = one_line_error(capsys, str(bag), *BOARD_ARGS, '--out', str(tmp_path / 'c'),
                          '--left-topic', '/cam/left/image')
    assert 'no image topic /cam/left/image' in line


def test_calibration_from_a_bag(rig, tmp_path, capsys) -> None:
    pairs, _ = rig
    bag = tmp_path / 'rig'
    with BagWriter(bag) as writer:
        for i, (a, b) in enumerate(pairs[:8]):
            stamp = 1_700_000_000_000_000_000 + i * 100_000_000
            writer.write('/cam/left/image_raw', array_to_image(a, 'mono8', stamp, 'left'), stamp)
            writer.write('/cam/right/image_raw', array_to_image(b, 'mono8', stamp, 'right'), stamp)
        lone = stamp + 5  # a right image with no left one pairs with nothing
        writer.write('/cam/right/image_raw', array_to_image(pairs[9][1], 'mono8', lone, 'right'), lone)
    out = tmp_path / 'cal'
    rc, stdout, _ = calibrate(capsys, str(bag), *BOARD_ARGS, '--out', str(out))
    assert rc == 0, stdout
    summary = SUMMARY.search(stdout.strip().splitlines()[-1])
    assert summary is not None and int(summary.group(1)) + int(summary.group(2)) == 8
    right = yaml.safe_load((out / 'right.yaml').read_text())
    baseline = -matrix(right, 'projection_matrix')[0, 3] / matrix(right, 'projection_matrix')[0, 0]
    assert abs(baseline / RIG.baseline_m - 1) < 0.005


def one_line_error(capsys, *args: str) -> str:
    rc, _, err = calibrate(capsys, *args)
    lines = err.strip().splitlines()
    assert rc == 1 and len(lines) == 1, err
    assert lines[0].startswith('mvg-ros calibrate: error: ')
    return lines[0]


def test_bad_inputs_give_one_readable_line(rig, tmp_path, capsys) -> None:
    pairs, _ = rig
    args = [*BOARD_ARGS, '--out', str(tmp_path / 'cal')]
    blank = np.full((RIG.height, RIG.width), 120, np.uint8)
    write_folder(tmp_path / 'blank', [(blank, blank)] * 3)
    line = one_line_error(capsys, str(tmp_path / 'blank'), *args)
    assert 'no chessboard of 9x6 inner corners found in any of the 3 pairs' in line
    write_folder(tmp_path / 'few', pairs[:3])
    assert 'at least 5' in one_line_error(capsys, str(tmp_path / 'few'), *args)
    write_folder(tmp_path / 'uneven', pairs[:6])
    (tmp_path / 'uneven' / 'right_05.png').unlink()
    assert '6 left* and 5 right* images' in one_line_error(capsys, str(tmp_path / 'uneven'), *args)
    write_folder(tmp_path / 'sizes', pairs[:6])
    cv2.imwrite(str(tmp_path / 'sizes' / 'right_02.png'), cv2.resize(pairs[2][1], (320, 240)))
    assert 'not all one size' in one_line_error(capsys, str(tmp_path / 'sizes'), *args)
    write_folder(tmp_path / 'broken', pairs[:6])
    (tmp_path / 'broken' / 'left_03.png').write_bytes(b'not a png')
    assert 'left_03.png: not a readable image' in one_line_error(capsys, str(tmp_path / 'broken'), *args)
    (tmp_path / 'empty').mkdir()
    assert 'no left* / right* images' in one_line_error(capsys, str(tmp_path / 'empty'), *args)
    assert 'no such bag or folder' in one_line_error(capsys, str(tmp_path / 'nowhere'), *args)
    line = one_line_error(capsys, str(tmp_path / 'few'), '--board', '9by6', *args[2:])
    assert "--board '9by6'" in line
