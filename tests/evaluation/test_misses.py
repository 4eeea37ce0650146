"""``m3det bench misses``: found / missed / recoverable object-frames on hand-made clips."""

from __future__ import annotations

import numpy as np
import pytest

from m3det.cli import main
from m3det.data.labels import KittiLabels
from m3det.evaluation.misses import count_misses, found, object_frames


def labels(rows, scores=None) -> KittiLabels:
    """rows: (name, track id, x, z) in the camera frame."""
    n = len(rows)
    return KittiLabels(names=np.array([r[0] for r in rows], dtype=object),
                       field2=np.array([r[1] for r in rows], dtype=np.float64), occluded=np.zeros(n, dtype=np.int64),
                       alpha=np.zeros(n), boxes_2d=np.zeros((n, 4)), dims_hwl=np.ones((n, 3)),
                       loc=np.array([[r[2], 1.0, r[3]] for r in rows]).reshape(n, 3), rotation_y=np.zeros(n),
                       score=None if scores is None else np.asarray(scores, dtype=np.float64),
                       lines=np.arange(1, n + 1))


# one clip of 5 frames: car 7 at (0, 10), pedestrian 8 at (3, 20), a car at 60 m (out of range) in frame 0
GT = {f"{i:05d}": labels([("Car", 7, 0.0, 10.0), ("Pedestrian", 8, 3.0, 20.0)] + ([("Car", 9, 0.0, 60.0)] if i == 0 else []))
      for i in range(5)}
CLIPS = [("c", [f"{i:05d}" for i in range(5)])]
# base: car found in frames 0, 1 and 4 (0.5 m off), missed in 2 and 3; the pedestrian only ever as a "Car"
BASE = {"00000": labels([("Car", 0, 0.5, 10.0), ("Car", 0, 3.0, 20.0)], [0.9, 0.9]),
        "00001": labels([("Car", 0, 0.0, 10.5)], [0.5]),
        "00002": labels([("Car", 0, 0.0, 10.0)], [0.05]),  # below the score: a miss
        "00003": labels([("Car", 0, 0.0, 12.0)], [0.9]),  # 2 m off: a miss
        "00004": labels([("Car", 0, 0.0, 10.0)], [0.9])}
OTHER = {"00002": labels([("Car", 0, 0.0, 10.0)], [0.2]), "00004": labels([], [])}


def test_found_applies_class_score_and_distance():
    objs = object_frames(CLIPS, GT, ["Car", "Pedestrian"], max_range=50.0)
    assert [(o.frame_id, o.track_id) for o in objs][:2] == [("00000", 7), ("00000", 8)] and len(objs) == 10
    flags = found(objs, BASE, score=0.1, distance=1.0)
    car = [f for o, f in zip(objs, flags) if o.track_id == 7]
    assert car == [True, True, False, False, True]
    assert not any(f for o, f in zip(objs, flags) if o.track_id == 8)  # wrong class


@pytest.mark.parametrize("window, recoverable", [(1, 1), (2, 2), (4, 2)])
def test_recoverable_needs_a_find_within_the_window(window, recoverable):
    objs = object_frames(CLIPS, GT, ["Car", "Pedestrian"], 50.0)
    base = found(objs, BASE, 0.1, 1.0)
    c = count_misses(objs, base, {"other": found(objs, OTHER, 0.1, 1.0)}, window, [0.0, 15.0, 50.0])
    assert c.objects == {"Car": 5, "Pedestrian": 5, "all": 10, "0-15 m": 5, "15-50 m": 5}
    assert c.missed["Car"] == 2 and c.missed["Pedestrian"] == 5 and c.missed["all"] == 7
    assert c.recoverable["Car"] == recoverable and c.recoverable["Pedestrian"] == 0  # never found: nothing to recover
    # the other set finds the car in frame 2 only (recoverable at every window), so it loses the base's finds in
    # frames 0, 1 and 4
    assert c.others["other"]["Car"] == [1, 0, 3]


def test_frames_of_another_clip_do_not_count():
    clips = [("a", ["00000", "00001"]), ("b", ["00002", "00003", "00004"])]
    objs = object_frames(clips, GT, ["Car"], 50.0)
    c = count_misses(objs, found(objs, BASE, 0.1, 1.0), {}, 4, [0.0, 50.0])
    assert c.recoverable["Car"] == 0  # frame 2 starts clip b: frame 1's find is another stream's


def test_labels_without_track_ids_are_refused(tmp_path, capsys):
    code = main(["bench", "misses", "--data", str(tmp_path), "--det", str(tmp_path), "--config", "vod"])
    assert code != 0
    err = capsys.readouterr().err
    assert "label_field2" in err and "track_id" in err and "Traceback" not in err


def test_a_window_of_no_frame_is_refused_before_the_data_is_read(tmp_path, capsys):
    missing = tmp_path / "no_such_data"  # never opened: both mistakes are told first
    with pytest.raises(SystemExit) as exit_:
        main(["bench", "misses", "--data", str(missing), "--det", str(tmp_path), "--window", "0"])
    assert exit_.value.code == 2
    assert capsys.readouterr().err.strip() == ("m3det bench misses: error: argument --window: expected an integer "
                                               ">= 1, got '0'")
    assert main(["bench", "misses", "--data", str(missing), "--det", str(tmp_path),
                 "--set", "model.stage2.num_frames=1"]) == 2
    assert capsys.readouterr().err.strip() == ("m3det bench: error: bench misses: model.stage2.num_frames is 1, so "
                                               "the bank holds no previous frame to find a miss in; pass --window N")


def test_the_labels_as_detections_miss_nothing(tmp_path, capsys):
    import json

    from m3det.data.synthetic.config import SynthConfig
    from m3det.data.synthetic.generate import generate

    generate(SynthConfig(clips=2, frames=6, seed=0, image_width=320, image_height=200), tmp_path / "d", overwrite=True)
    labels_dir = tmp_path / "d" / "radar" / "training" / "label_2"
    out = tmp_path / "misses.json"
    assert main(["bench", "misses", "--data", str(tmp_path / "d"), "--det", f"gt={labels_dir}",
                 "--det", f"again={labels_dir}", "--score", "0", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["base"] == "gt" and res["objects"]["all"] > 0
    assert res["missed"]["all"] == 0 and res["others"]["again"]["all"] == [0, 0, 0]
    assert "| all |" in capsys.readouterr().out


def test_a_repeated_track_id_is_refused_naming_the_label_file(tmp_path, capsys):
    """Field 2 set to 0 on every object (plain KITTI labels): the look-back would pair an object with another's past."""
    from m3det.data.synthetic.config import SynthConfig
    from m3det.data.synthetic.generate import generate

    generate(SynthConfig(clips=1, frames=3, seed=0, image_width=320, image_height=200), tmp_path / "d", overwrite=True)
    labels_dir = tmp_path / "d" / "radar" / "training" / "label_2"
    first = sorted(labels_dir.glob("*.txt"))[0]
    rows = [ln.split() for ln in first.read_text().splitlines() if ln.strip()]
    assert len(rows) >= 2
    first.write_text("".join(" ".join([r[0], "0", *r[2:]]) + "\n" for r in rows))
    assert main(["bench", "misses", "--data", str(tmp_path / "d"), "--split", "train", "--det",
                 str(labels_dir)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and str(first) in err and f"track id 0 to {len(rows)} objects" in err


def test_a_missing_detection_file_or_folder_is_named_as_such(dropped_car, tmp_path, capsys):
    """Not as a missing label file: the labels are there, the detection file is not."""
    import shutil

    data, det, _, _ = dropped_car
    partial = tmp_path / "det"
    shutil.copytree(det, partial)
    gone = partial / f"{sorted(p.stem for p in partial.glob('*.txt'))[2]}.txt"
    gone.unlink()
    for folder, problem in ((partial, f"{gone}: no detection file for frame {gone.stem}"),
                            (tmp_path / "nope", f"{tmp_path / 'nope'}: not a folder of KITTI detection files")):
        assert main(["bench", "misses", "--data", str(data), "--split", "train", "--det", str(folder)]) == 2
        assert capsys.readouterr().err.strip() == f"m3det bench: error: {problem}"


# ------------------------------------------------------------------------------------------ coasting tracks
def test_coasting_tracks_on_objects_and_held_misses_by_hand():
    from m3det.evaluation.misses import CoastingTrack, count_coasting

    objs = object_frames(CLIPS, GT, ["Car", "Pedestrian"], 50.0)
    base = found(objs, BASE, 0.1, 1.0)  # car missed in frames 2 and 3, the pedestrian in all five: 7 misses
    tracks = [
        CoastingTrack("00002", "Car", 0.0, 11.0, misses=1, hits=2, mean_score=0.7),  # 1 m off: holds car @ 2
        CoastingTrack("00003", "Car", 0.0, 11.4, misses=2, hits=2, mean_score=0.4),  # holds car @ 3
        CoastingTrack("00003", "Car", 0.0, 10.2, misses=1, hits=1, mean_score=0.1),  # car @ 3 again: counted once
        CoastingTrack("00002", "Pedestrian", 3.0, 22.0, misses=1, hits=3, mean_score=0.9),  # 2 m off: on nothing
        CoastingTrack("00002", "Car", 3.0, 20.0, misses=1, hits=3, mean_score=0.9),  # on the pedestrian: wrong class
        CoastingTrack("00004", "Car", 0.0, 10.0, misses=1, hits=5, mean_score=0.5),  # on the car, which base found
    ]
    c = count_coasting(objs, base, tracks, distance=1.5, min_hits=[1, 2], min_scores=[0.0, 0.5])
    assert (c.missed, c.held) == (7, 2)
    assert c.held_by_misses == {1: 2}  # car @ 3 is held by a track one frame after its last match, too
    got = {(r.min_hits, r.min_score): (r.tracks, r.on_objects, r.misses_held) for r in c.rows}
    assert got == {(1, 0.0): (6, 4, 2), (1, 0.5): (4, 2, 1), (2, 0.0): (5, 3, 2), (2, 0.5): (4, 2, 1)}
    assert c.rows[0].precision == pytest.approx(4 / 6)


def test_a_dropped_detection_is_held_by_its_coasting_track(dropped_car, tmp_path, capsys):
    """The labels as detections with one mid-clip object line removed: the only miss, and its track coasts on it."""
    import json

    data, det, _, _ = dropped_car
    out = tmp_path / "m.json"
    assert main(["bench", "misses", "--data", str(data), "--split", "train", "--det", f"d={det}",
                 "--score", "0", "--tracks", "--json", str(out)]) == 0
    res = json.loads(out.read_text())["tracks"]
    assert res["missed"] == 1 and res["held"] == 1 and res["held_by_misses"] == {"1": 1}
    first = res["rows"][0]
    assert (first["min_hits"], first["min_score"], first["misses_held"]) == (1, 0.0, 1)
    assert "base misses held by a coasting track: 1 of 1" in capsys.readouterr().out


def test_coasting_tracks_outside_the_grid_or_beyond_the_range_do_not_count():
    """``coasting_tracks``: a coasting prediction counts only inside the F_G grid and within the objects' range."""
    from types import SimpleNamespace

    from m3det.evaluation.misses import coasting_tracks

    # radar frame = camera frame rotated (x forward -> camera z); three coasting tracks and a matched one
    T = np.array([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]])
    boxes = np.array([[20.0, 0, 0, 4, 2, 1.5, 0], [45.0, 30, 0, 4, 2, 1.5, 0], [60.0, 0, 0, 4, 2, 1.5, 0],
                      [10.0, 0, 0, 4, 2, 1.5, 0]])
    out = SimpleNamespace(matched=np.array([False, False, False, True]),
                          bev_in_grid=np.array([True, False, True, True]), boxes_ego=boxes,
                          labels=np.zeros(4, int), misses=np.array([1, 1, 1, 0]), hits=np.array([3, 3, 3, 3]),
                          track_scores=np.full(4, 0.5))
    got = coasting_tracks([SimpleNamespace(frame_id="f", output=out)], {"f": T}, ["Car"], max_range=50.0)
    assert len(got) == 1 and got[0].z == pytest.approx(20.0) and got[0].x == pytest.approx(0.0)  # 60 m: too far
