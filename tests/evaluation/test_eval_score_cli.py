"""``m3det score`` and ``m3det bench eval`` end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest

from m3det.cli import main
from m3det.data.sequences import Clip
from m3det.data.sidecar import write_sidecar
from m3det.geometry.boxes import image_boxes_from_camera

from evalsets import VOD_IMAGE_SIZE, as_detections, concat, objects, write_folder

P2 = np.array([[1495.468642, 0, 961.272442, 0], [0, 1495.468642, 624.89592, 0], [0, 0, 1, 0]])
N_FULL = 41


def ped(x, z):
    loc, hwl = np.array([[x, 1.6, z]]), np.array([[1.73, 0.6, 0.8]])
    return objects(["Pedestrian"], loc, hwl, [0.3], image_boxes_from_camera(loc, hwl, np.array([0.3]), P2,
                                                                              VOD_IMAGE_SIZE))


@pytest.fixture()
def folders(tmp_path):
    """41 frames: a detected pedestrian at 10 m in the corridor, a missed one at 30 m outside it."""
    gt = concat(ped(0.0, 10.0), ped(8.0, 30.0))
    det = as_detections(ped(0.0, 10.0), [0.9])
    ids = [f"{i:05d}" for i in range(N_FULL)]
    return (write_folder(tmp_path / "gt", {f: gt for f in ids}),
            write_folder(tmp_path / "det", {f: det for f in ids}), ids)


def test_vod_json_has_the_devkit_keys_and_means(folders, tmp_path, capsys):
    gt, det, _ = folders
    out = tmp_path / "r.json"
    assert main(["score", "--gt", str(gt), "--det", str(det), "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "Entire annotated area" in printed and "Driving corridor" in printed
    res = json.loads(out.read_text())
    assert set(res) == {"entire_area", "roi"}
    for region in res:
        for cls in ("Car", "Pedestrian", "Cyclist"):
            for metric in ("3d", "bev", "aos"):
                assert f"{cls}_{metric}_all" in res[region]
        assert {"mAP_3d", "mAP_bev"} <= set(res[region])
    # 41 TPs of 82 GT in the entire area (21 curve points reached: R11 points 0..20 -> 6 of 11);
    # in the corridor the far one is ignored: 41 of 41 -> 100
    assert res["entire_area"]["Pedestrian_3d_all"] == pytest.approx(6 / 11 * 100)
    assert res["roi"]["Pedestrian_3d_all"] == pytest.approx(100.0)
    assert res["roi"]["mAP_3d"] == pytest.approx(100.0 / 3)


def test_breakdowns_distance_and_lighting_from_a_clip_sidecar(folders, tmp_path):
    gt, det, ids = folders
    clips = write_sidecar(tmp_path / "clips.json", dataset="vod", label_field2="moving", frame_period_s=0.1, clips=[
        Clip("a", ids[:20], [0.1 * i for i in range(20)], lighting="dark"),
        Clip("b", ids[20:], [0.1 * i for i in range(20, len(ids))], lighting="shiny")])
    assert clips.parent == gt.parent  # found beside the dataset without --clips
    out = tmp_path / "r.json"
    assert main(["score", "--gt", str(gt), "--det", str(det), "--json", str(out), "--breakdown", "distance",
                 "--breakdown", "lighting", "--set", "evaluation.distance_bins=[0,20,40]"]) == 0
    by = json.loads(out.read_text())["breakdowns"]
    assert list(by["distance"]) == ["0-20", "20-40"]
    assert by["distance"]["0-20"]["Pedestrian_3d_all"] == pytest.approx(100.0)  # the 30 m one is ignored there
    assert by["distance"]["20-40"]["Pedestrian_3d_all"] == 0.0                  # only the missed one counts
    assert list(by["lighting"]) == ["dark", "shiny"]
    # 20 frames: 20 TPs of 40 GT, recall steps of 1/40 = the target step: position i is taken for target k once
    # i >= k - 1.5, so positions 0..19 give 20 points of precision 1 -> R11 points 0, 4, ..., 16: 5 of 11
    assert by["lighting"]["dark"]["Pedestrian_3d_all"] == pytest.approx(5 / 11 * 100)


def test_tj4d_json_layout(folders, tmp_path):
    gt, det, _ = folders
    out = tmp_path / "t.json"
    assert main(["score", "--gt", str(gt), "--det", str(det), "--protocol", "tj4d", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert set(res) == {"3d", "bev"}
    assert set(res["3d"]) == {"Car", "Pedestrian", "Cyclist", "Truck", "mAP"}
    # Both pedestrians are within TJ4D's 70 m: 41 TPs of 82 GT, recall steps of 1/82; the score at position i
    # is a threshold for target k/40 once i >= 82 k / 40 - 1.5, so k = 0..20: 21 points of precision 1 (R40)
    for metric in ("3d", "bev"):
        assert res[metric]["Pedestrian"] == pytest.approx(21 / 40 * 100)
        assert res[metric]["Car"] == 0.0 and res[metric]["mAP"] == pytest.approx(21 / 40 * 100 / 4)


def test_errors_are_one_line(folders, tmp_path, capsys):
    gt, det, ids = folders
    (det / f"{ids[3]}.txt").write_text("Pedestrian -1 -1 0 1 2 3 4 1 1 1 0 1 10 0\n")
    assert main(["score", "--gt", str(gt), "--det", str(det)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and f"{ids[3]}.txt:1:" in err and "15 fields" in err
    (det / f"{ids[3]}.txt").write_text("")
    (det / "99999.txt").write_text("")
    assert main(["score", "--gt", str(gt), "--det", str(det)]) == 2
    assert "no label file for frame 99999" in capsys.readouterr().err


def test_lighting_needs_a_source_for_vod(folders, capsys):
    gt, det, _ = folders
    assert main(["score", "--gt", str(gt), "--det", str(det), "--breakdown", "lighting"]) == 2
    assert "--clips" in capsys.readouterr().err
    (gt.parent / "other.json").write_text("{}")
    assert main(["score", "--gt", str(gt), "--det", str(det), "--breakdown", "lighting",
                 "--clips", str(gt.parent / "other.json")]) == 2
    assert "other.json" in capsys.readouterr().err


@pytest.mark.filterwarnings("ignore:The keyword argument 'nopython=False':DeprecationWarning")
def test_bench_eval_runs_both_evaluators(devkit, tmp_path, capsys):
    out = tmp_path / "b.json"
    assert main(["bench", "eval", "--frames", "30", "--repeat", "1", "--json", str(out)]) == 0
    figures = json.loads(out.read_text())
    assert figures["ours_s"] > 0 and figures["devkit_s"] > 0
    assert figures["max_abs_ap_difference"] < 0.01
    assert "ratio devkit / m3det" in capsys.readouterr().out


@pytest.mark.filterwarnings("ignore:The keyword argument 'nopython=False':DeprecationWarning")
def test_score_devkit_prints_both_evaluators_on_the_same_files(devkit, folders, tmp_path, capsys):
    """The fixture's known answer (41 of 82 pedestrians: 6/11 in the entire area, all 41 in the corridor) from
    both evaluators; the devkit's figures are its own (its +0.01 offsets undone on a copy, the files untouched)."""
    gt, det, ids = folders
    before = (det / f"{ids[0]}.txt").read_text()
    out = tmp_path / "r.json"
    assert main(["score", "--gt", str(gt), "--det", str(det), "--devkit", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "Official VoD devkit" in printed and "largest |difference|" in printed
    res = json.loads(out.read_text())
    assert res["devkit"]["entire_area"]["Pedestrian_3d_all"] == pytest.approx(6 / 11 * 100, abs=0.01)
    assert res["devkit"]["roi"]["Pedestrian_3d_all"] == pytest.approx(100.0, abs=0.01)
    assert res["devkit"]["entire_area"]["Car_3d_all"] == 0.0
    assert 0.0 <= res["devkit_max_abs_difference"] < 0.01
    # the detections are the GT boxes themselves: the devkit's 1/3 overlap still passes the pedestrians' 0.25,
    # but the command says its figures are no reference for boxes aligned with the GT
    assert res["devkit_aligned_boxes"] == N_FULL and f"warning: {N_FULL} detection(s) have the rotation" in printed
    assert (det / f"{ids[0]}.txt").read_text() == before
    roi_row = next(ln for ln in printed.splitlines() if ln.split()[:2] == ["roi", "mAP_3d"])
    assert roi_row.split()[2:] == ["33.33", "33.33*", "-"]  # (100 + 0 + 0) / 3 for both; the devkit's is a mean


def test_score_devkit_is_vod_only(folders, capsys):
    gt, det, _ = folders
    assert main(["score", "--gt", str(gt), "--det", str(det), "--protocol", "tj4d", "--devkit"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--devkit" in err and "VoD protocol only" in err


def test_score_devkit_refuses_another_release_before_scoring(folders, tmp_path, monkeypatch, capsys):
    """The +0.01 correction is vod-tudelft 1.0.3's: another release is refused in one line, nothing written."""
    import importlib.metadata

    gt, det, _ = folders
    monkeypatch.setattr("m3det.evaluation.devkit_oracle.devkit_available", lambda: True)
    monkeypatch.setattr(importlib.metadata, "version", lambda name: "1.1.0")
    out = tmp_path / "r.json"
    assert main(["score", "--gt", str(gt), "--det", str(det), "--devkit", "--json", str(out)]) == 2
    captured = capsys.readouterr()
    assert captured.err.strip().count("\n") == 0 and "vod-tudelft 1.1.0" in captured.err and "1.0.3" in captured.err
    assert "VoD protocol" not in captured.out and not out.exists()  # refused before m3det's own scoring
