"""KITTI label I/O for evaluation: detection lines, folders, malformed input."""

from __future__ import annotations

import numpy as np
import pytest

from m3det.data.calib import read_calib
from m3det.errors import DataError
from m3det.evaluation.kitti_format import read_label_file, read_label_folder, write_detections
from m3det.geometry.boxes import camera_to_radar_boxes
from m3det.structures import Boxes3D, Calibration

FIXTURE_FRAME = "01047"


@pytest.fixture(scope="module")
def vod_calib(vod_root) -> Calibration:
    return read_calib(vod_root / "radar" / "training" / "calib" / f"{FIXTURE_FRAME}.txt", image_size=(1936, 1216))


@pytest.fixture(scope="module")
def fixture_labels(vod_root):
    return read_label_file(vod_root / "radar" / "training" / "label_2" / f"{FIXTURE_FRAME}.txt")


def test_written_lines_reproduce_the_dataset_boxes(tmp_path, vod_calib, fixture_labels):
    """Radar-frame boxes of the real labels, written as detections, give back the labels' camera boxes, 2D boxes
    (which VoD made by projecting and clipping, datasets notes §1.5) and alpha."""
    lab = fixture_labels
    radar = camera_to_radar_boxes(lab.loc, lab.dims_hwl, lab.rotation_y, vod_calib.T_camera_radar)
    scores = np.linspace(0.1, 0.9, len(lab))
    path = write_detections(tmp_path, FIXTURE_FRAME, Boxes3D(radar, lab.names, scores=scores), vod_calib)
    assert path == tmp_path / f"{FIXTURE_FRAME}.txt"
    lines = path.read_text().splitlines()
    assert len(lines) == len(lab)
    for line in lines:
        assert len(line.split(" ")) == 16  # single spaces only: the devkit splits on ' '
    back = read_label_file(path, require_score=True)
    assert list(back.names) == list(lab.names)
    np.testing.assert_allclose(back.loc, lab.loc, atol=2e-6)
    np.testing.assert_allclose(back.dims_hwl, lab.dims_hwl, atol=2e-6)
    np.testing.assert_allclose(np.cos(back.rotation_y - lab.rotation_y), 1.0, atol=1e-9)
    np.testing.assert_allclose(back.boxes_2d, lab.boxes_2d, atol=0.01)
    np.testing.assert_allclose(np.cos(back.alpha - lab.alpha), 1.0, atol=1e-5)
    np.testing.assert_allclose(back.score, scores, atol=1e-6)
    assert np.all(back.occluded == -1) and np.all(back.field2 == -1)


def test_no_detections_writes_an_empty_file(tmp_path, vod_calib):
    path = write_detections(tmp_path, "00007", Boxes3D.empty(), vod_calib)
    assert path.read_text() == ""
    assert len(read_label_folder(tmp_path, require_score=True)["00007"]) == 0


def test_names_with_spaces_are_refused(tmp_path, vod_calib):
    boxes = Boxes3D(np.array([[10.0, 0, 0, 4, 2, 1.5, 0]]), ["big car"], scores=[0.5])
    with pytest.raises(ValueError, match="whitespace"):
        write_detections(tmp_path, "00000", boxes, vod_calib)


GOOD = "Car -1 -1 0.1 100 200 300 400 1.5 1.6 3.9 1.0 1.6 20.0 0.2 0.9"


@pytest.mark.parametrize("bad, message", [
    ("Car -1 -1 0.1 100 200 300 400 1.5 1.6 3.9 1.0 1.6 20.0 0.2", "has 15 fields, expected 16"),
    (GOOD + " 7", "has 17 fields"),
    ("Car -1 -1 0.1 100 200 300 abc 1.5 1.6 3.9 1.0 1.6 20.0 0.2 0.9", "field 8 is not a number"),
])
def test_malformed_detection_line_names_file_and_line(tmp_path, bad, message):
    path = tmp_path / "00001.txt"
    path.write_text(GOOD + "\n" + bad + "\n")
    with pytest.raises(DataError, match=message) as err:
        read_label_folder(tmp_path, require_score=True)
    assert str(err.value).startswith(f"{path}:2:")


def test_ground_truth_may_have_15_fields(tmp_path):
    (tmp_path / "00001.txt").write_text(GOOD.rsplit(" ", 1)[0] + "\n")
    assert len(read_label_folder(tmp_path)["00001"]) == 1


def test_missing_frame_and_missing_folder(tmp_path):
    (tmp_path / "00001.txt").write_text(GOOD + "\n")
    with pytest.raises(DataError, match="no label file for frame 00002"):
        read_label_folder(tmp_path, ["00001", "00002"])
    with pytest.raises(DataError, match="not a folder"):
        read_label_folder(tmp_path / "nope")
    # detection folders (scores required) are named as such
    with pytest.raises(DataError, match="no detection file for frame 00002"):
        read_label_folder(tmp_path, ["00001", "00002"], require_score=True)
    with pytest.raises(DataError, match="not a folder of KITTI detection files"):
        read_label_folder(tmp_path / "nope", require_score=True)
