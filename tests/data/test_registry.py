"""open_dataset / detect_dataset pick the reader from the layout, the sidecar or the config."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from m3det import config
from m3det.cli import main
from m3det.data.registry import detect_dataset, open_dataset
from m3det.data.tj4d import TJ4DDataset
from m3det.data.vod import VoDDataset
from m3det.errors import ConfigError, DataError


def test_detect_from_layout(vod_root, tj4d_root, tmp_path):
    assert detect_dataset(vod_root) == "vod"
    assert detect_dataset(tj4d_root) == "tj4d"
    assert detect_dataset(tmp_path) is None


def test_sidecar_decides(tmp_path):
    (tmp_path / "clips.json").write_text('{"format": "m3det-clips/1", "dataset": "tj4d", "label_field2": '
                                         '"moving", "frame_period_s": 0.1, "clips": []}')
    assert detect_dataset(tmp_path) == "tj4d"


def test_open_dataset(vod_root, tj4d_root):
    assert isinstance(open_dataset(vod_root), VoDDataset)
    ds = open_dataset(tj4d_root, config.load("tj4d"), load_images=False)
    assert isinstance(ds, TJ4DDataset) and not ds.load_images


def test_unknown_layout_uses_the_config_or_fails(tmp_path):
    with pytest.raises(DataError, match="cannot tell the dataset type"):
        open_dataset(tmp_path)
    with pytest.raises(DataError, match="no training/ folder"):  # the config names TJ4D: its reader complains
        open_dataset(tmp_path, config.load("tj4d"))


def test_config_for_the_other_dataset(vod_root):
    with pytest.raises(ConfigError, match="data.dataset"):
        open_dataset(vod_root, config.load("tj4d"))


def test_missing_root(tmp_path, capsys):
    missing = tmp_path / "nope"
    for call in (lambda: open_dataset(missing), lambda: detect_dataset(missing)):
        with pytest.raises(DataError, match="dataset root does not exist"):
            call()
    (tmp_path / "file").write_text("")
    with pytest.raises(DataError, match="dataset root is not a folder"):
        detect_dataset(tmp_path / "file")
    # the commands that detect the type themselves (no --dataset) say so too, not "cannot tell the dataset type"
    for argv in (["inspect", str(missing)], ["track", "--data", str(missing), "--det", str(tmp_path)]):
        assert main(argv) == 2
        assert capsys.readouterr().err.strip().endswith(f"error: {missing}: dataset root does not exist")


def test_vod_radar_folder_given_itself_is_not_read_as_tj4d(vod_copy, layout, tmp_path, capsys):
    """Its layout (training/velodyne) is TJ4DRadSet's; its name or its pose files tell it apart, whatever the size
    of its .bin files: 8 points x 7 floats are also a whole number of TJ4DRadSet's 8-float rows."""
    radar = vod_copy(frames=("00549",)) / "radar"
    layout.replace_with_text(radar / "training" / "velodyne" / "00549.bin", np.zeros((8, 7), "<f4").tobytes())
    hint = "this looks like a radar folder itself; pass its parent"
    assert detect_dataset(radar) == "vod"
    with pytest.raises(DataError, match=hint):
        open_dataset(radar)
    renamed = radar.rename(tmp_path / "scans")  # not a VoD folder name: its pose/ folder tells
    assert detect_dataset(renamed) == "vod"
    assert main(["inspect", str(renamed)]) == 2
    assert hint in capsys.readouterr().err
    shutil.rmtree(renamed / "training" / "pose")  # nor pose files: its five-digit frame ids tell
    assert detect_dataset(renamed) == "vod"
    assert main(["inspect", str(renamed)]) == 2
    assert hint in capsys.readouterr().err


def test_a_kitti_root_of_six_digit_ids_is_tj4d(tmp_path):
    """TJ4DRadSet's ids are six digits (SSFFFF); such a root without pose files is not taken for a VoD folder."""
    velodyne = tmp_path / "scans" / "training" / "velodyne"
    velodyne.mkdir(parents=True)
    for fid in ("070070", "070071"):
        (velodyne / f"{fid}.bin").write_bytes(np.zeros((8, 8), "<f4").tobytes())
    assert detect_dataset(tmp_path / "scans") == "tj4d"
    (velodyne / "01047.bin").write_bytes(b"")  # one five-digit name among them does not make it VoD
    assert detect_dataset(tmp_path / "scans") == "tj4d"
