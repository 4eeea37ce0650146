"""``m3det inspect``: frame and dataset summaries (JSON and text) on the real fixtures; errors exit 2."""

from __future__ import annotations

import json

import pytest

from m3det.cli import main


def _json(capsys, *argv) -> dict:
    assert main(["inspect", *map(str, argv), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_vod_frame_json(capsys, vod_root):
    s = _json(capsys, vod_root, "--frame", "01047")
    assert s["frame_id"] == "01047" and s["clip"] == "delft_2.1" and s["num_points"] == 352
    assert sum(s["labels"].values()) == 24 and s["labels"]["Car"] == 1
    assert s["image_size"] == [1936, 1216]
    # per-column ranges measured in the notes (§3)
    assert s["point_features"]["x"] == pytest.approx([-0.1031, 95.8538], abs=1e-4)
    assert s["point_features"]["time"] == [0.0, 0.0]
    err = s["reprojection_error_px"]
    assert err["boxes"] == 11 and err["clipped"] and err["max"] < 1.0 and err["mean"] <= err["max"]


def test_vod_dataset_json(capsys, vod_root):
    s = _json(capsys, vod_root)
    assert (s["dataset"], s["frames"], s["labelled_frames"], s["clips"], s["listed_clips"]) == ("vod", 3, 3, 2, 1)
    assert s["points_per_frame"] == {"min": 242, "median": 322.0, "max": 352}
    # label counts of the three frames summed by hand from notes §3
    assert s["labels"] == {"Car": 1, "Cyclist": 8, "Pedestrian": 16, "bicycle": 15, "bicycle_rack": 8,
                           "moped_scooter": 5, "rider": 9}
    assert s["splits"] == {"train": 3} and s["lighting"] == {"unknown": 3}


def test_tj4d_json(capsys, tj4d_root):
    s = _json(capsys, tj4d_root)
    assert (s["dataset"], s["frames"], s["clips"], s["labels"]) == ("tj4d", 41, 1, {"Car": 152})
    assert s["points_per_frame"] == {"min": 2302, "median": 2567.0, "max": 3191}  # notes §4.2 / §5
    f = _json(capsys, tj4d_root, "--frame", "070070", "--dataset", "tj4d")
    assert (f["num_points"], f["image_size"], f["clip"]) == (3159, None, "seq07")
    assert list(f["point_features"]) == ["x", "y", "z", "v_r", "range", "power", "alpha", "beta"]
    err = f["reprojection_error_px"]
    assert err["boxes"] == 4 and err["clipped"] is False
    assert err["classes"] == ["Car", "Pedestrian", "Cyclist", "Truck"]


def test_text_output(capsys, vod_root):
    assert main(["inspect", str(vod_root), "--frame", "00549"]) == 0
    out = capsys.readouterr().out
    assert "frame 00549" in out and "points 322" in out and "labels 15" in out
    assert main(["inspect", str(vod_root)]) == 0
    assert "frames 3" in capsys.readouterr().out


@pytest.mark.parametrize("argv, needle", [
    (["--frame", "99999"], "frame 99999 is not in the dataset"),
    (["--config", "tj4d"], "data.dataset"),
])
def test_errors_are_one_line_and_exit_2(capsys, vod_root, argv, needle):
    assert main(["inspect", str(vod_root), *argv]) == 2
    err = capsys.readouterr().err
    assert needle in err and err.count("\n") == 1


def test_unknown_layout(capsys, tmp_path):
    assert main(["inspect", str(tmp_path)]) == 2
    assert "cannot tell the dataset type" in capsys.readouterr().err


def test_the_dataset_summary_counts_labels_whose_field_2_the_reader_would_refuse(capsys, tmp_path):
    """The summary only counts classes: a dataset whose clips.json says field 2 is a 0/1 moving flag while its
    labels hold track ids (which reading a frame refuses) is still summarised, so that inspect shows what is there."""
    from m3det.data.synthetic.config import SynthConfig
    from m3det.data.synthetic.generate import generate

    root = generate(SynthConfig(clips=1, frames=3, seed=0, image_width=320, image_height=200), tmp_path / "d").root
    sidecar = root / "clips.json"
    obj = json.loads(sidecar.read_text())
    obj["label_field2"] = "moving"
    sidecar.write_text(json.dumps(obj))
    labels = sorted((root / "radar" / "training" / "label_2").glob("*.txt"))
    ids = {float(line.split()[2]) for p in labels for line in p.read_text().splitlines()}
    assert ids - {0.0, 1.0}  # track ids beyond 0/1: the frame reader refuses them as moving flags
    assert main(["inspect", str(root), "--frame", labels[0].stem]) == 2
    assert "not a 0/1 moving flag" in capsys.readouterr().err
    s = _json(capsys, root)
    assert sum(s["labels"].values()) == sum(len(p.read_text().splitlines()) for p in labels)
