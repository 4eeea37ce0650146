"""``m3det track`` end to end on the real TJ4DRadSet sample (its labels as detections, Doppler ego motion)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from m3det.cli import main


def test_track_tj4d_sample_with_radar_ego_motion(tj4d_root, tmp_path, capsys):
    out, png = tmp_path / "tracks.json", tmp_path / "tracks.png"
    rc = main(["track", "--data", str(tj4d_root), "--det", str(tj4d_root / "training" / "label_2"),
               "--unscored-ok", "--config", "tj4d", "--json", str(out), "--plot", str(png)])
    assert rc == 0
    result = json.loads(out.read_text())
    assert result["world_frame"] == "radar_ego_motion"
    (clip,) = result["clips"]
    assert len(clip["frames"]) == 41
    lengths: dict[int, int] = {}
    for fr in clip["frames"]:
        for t in fr["tracks"]:
            lengths[t["track_id"]] = lengths.get(t["track_id"], 0) + 1
    # the datasets notes linked 5 cars over >= 10 frames by matching centres; the tracker finds the same 5
    assert sorted(n for n in lengths.values() if n >= 10) == sorted(lengths.values()) and len(lengths) == 5
    # the ego drives ~17 m/s forward: after 4 s its radar pose is ~70 m ahead, and the cars' world speeds
    # are the ego's plus their small relative speed
    last = clip["frames"][-1]
    world_minus_ego = [np.subtract(t["box_world"][:2], t["box"][:2]) for t in last["tracks"]]
    assert all(60 < d[0] < 80 for d in world_minus_ego)
    assert png.stat().st_size > 10_000


def test_track_errors_are_one_line(tmp_path, capsys, tj4d_root):
    rc = main(["track", "--data", str(tj4d_root), "--det", str(tmp_path), "--config", "tj4d"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "no detection file" in err and len(err.strip().splitlines()) == 1
    # ground-truth label lines have no score: refused as detections unless --unscored-ok
    rc = main(["track", "--data", str(tj4d_root), "--det", str(tj4d_root / "training" / "label_2"), "--config", "tj4d"])
    assert rc == 2 and "score" in capsys.readouterr().err
    rc = main(["track", "--data", str(tj4d_root), "--det", str(tj4d_root / "training" / "label_2"), "--unscored-ok",
               "--config", "tj4d", "--world-frame", "pose"])
    assert rc == 2 and "no pose" in capsys.readouterr().err
    rc = main(["track", "--data", str(tj4d_root), "--det", str(tmp_path), "--config", "tj4d", "--amota"])
    err = capsys.readouterr().err
    assert rc == 2 and "--amota" in err and "--gt" in err and len(err.strip().splitlines()) == 1


# ------------------------------------------------------------------------------ scoring against track ids
def _line(name, field2, box_cam, score=None):
    (x, y, z), (h, w, l), ry = box_cam
    s = f"{name} {field2} 0 0 0 0 10 10 {h:.4f} {w:.4f} {l:.4f} {x:.4f} {y:.4f} {z:.4f} {ry:.4f}"
    return s if score is None else f"{s} {score:.3f}"


def _tiny_dataset(root, tj4d_root, gt_ids, fp_frame=5, scores=(0.9, 0.9), fp_score=0.1):
    """TJ4D layout, 10 frames: two cars driving straight (radar frame), the sample's calibration; detections
    are the boxes themselves with score 0.9 (car B missed on frame 3), plus one far false positive (score 0.1)."""
    import shutil

    from m3det.data.calib import read_calib
    from m3det.geometry.boxes import radar_to_camera_boxes

    calib_src = tj4d_root / "training" / "calib" / "070070.txt"
    T = read_calib(calib_src).T_camera_radar
    for sub in ("velodyne", "calib", "label_2", "det", "gt"):
        (root / "training" / sub).mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for k in range(10):
        fid = f"01{k:04d}"
        shutil.copy(calib_src, root / "training" / "calib" / f"{fid}.txt")
        pts = np.concatenate([rng.uniform(5, 40, (30, 1)), rng.uniform(-10, 10, (30, 1)), np.zeros((30, 6))], 1)
        pts.astype(np.float32).tofile(root / "training" / "velodyne" / f"{fid}.bin")
        cars = np.array([[10.0 + 1.0 * k, 2.0, -1.0, 4.0, 1.8, 1.5, 0.0],
                         [20.0 + 0.5 * k, -3.0, -1.0, 4.0, 1.8, 1.5, 0.0]])
        loc, hwl, ry = radar_to_camera_boxes(cars, T)
        gt = [_line("Car", gt_ids[i], (loc[i], hwl[i], ry[i])) for i in range(2)]
        det = [_line("Car", 0, (loc[i], hwl[i], ry[i]), scores[i]) for i in range(2) if not (i == 1 and k == 3)]
        if k == fp_frame:
            fl, fh, fr = radar_to_camera_boxes(np.array([[35.0, 15.0, -1.0, 4.0, 1.8, 1.5, 1.0]]), T)
            det.append(_line("Car", 0, (fl[0], fh[0], fr[0]), fp_score))
        (root / "training" / "label_2" / f"{fid}.txt").write_text("\n".join(gt) + "\n")
        (root / "training" / "gt" / f"{fid}.txt").write_text("\n".join(gt) + "\n")
        (root / "training" / "det" / f"{fid}.txt").write_text("\n".join(det) + "\n")


def _score(root, tmp_path, *extra):
    out = tmp_path / "m.json"
    rc = main(["track", "--data", str(root), "--det", str(root / "training" / "det"), "--gt",
               str(root / "training" / "gt"), "--config", "tj4d", "--world-frame", "sensor", "--region", "all",
               "--json", str(out), *extra])
    assert rc == 0
    return json.loads(out.read_text())


def test_track_scores_against_track_ids(tj4d_root, tmp_path):
    root = tmp_path / "tiny"
    _tiny_dataset(root, tj4d_root, gt_ids=[7, 3])
    # the false positive scores 0.1, below the default birth threshold (0.3): it starts no track
    car = _score(root, tmp_path)["metrics"]["Car"]
    assert car["MOTA"] == 1.0 and car["false_positives"] == 0 and car["num_objects"] == 20
    res = _score(root, tmp_path, "--set", "tracking.birth_score_threshold=0")
    car = res["metrics"]["Car"]
    # 20 labelled boxes; car B's miss on frame 3 is covered by its coasted prediction (it moves 0.05 m a frame,
    # well inside the 1 m match distance); with births from every detection the false positive is output on its
    # birth frame and coasted for max_age = 2 frames: 3 false positives
    assert car["num_objects"] == 20 and car["misses"] == 0 and car["id_switches"] == 0
    assert car["false_positives"] == 3
    assert car["MOTA"] == pytest.approx(1 - 3 / 20)
    assert res["metrics"]["Pedestrian"]["MOTA"] is None  # no ground truth of that class
    # the false positive's track scores 0.1: a track-score floor removes it
    floor = _score(root, tmp_path, "--set", "tracking.birth_score_threshold=0", "--min-track-score", "0.5")
    car = floor["metrics"]["Car"]
    assert car["MOTA"] == 1.0 and car["IDF1"] == 1.0 and car["false_positives"] == 0
    # AMOTA thresholds on the track scores (true tracks 0.9, the false positive's 0.1): every recall target is
    # reached by the threshold 0.9, which removes the false track, so each MOTAR is 1 and AMOTA = 1 where MOTA
    # is 1 - 3/20; it leaves MOTA itself as it was
    amota = _score(root, tmp_path, "--set", "tracking.birth_score_threshold=0", "--amota")["metrics"]
    assert amota["Car"]["AMOTA"] == pytest.approx(1.0) and amota["Car"]["MOTA"] == pytest.approx(1 - 3 / 20)
    assert amota["Pedestrian"]["AMOTA"] is None and "AMOTA" not in res["metrics"]["Car"]
    # car B at 0.5 and the false positive at 0.7: the TP track scores are ten 0.9 (car A) and ten 0.5 (car B), so
    # the 18 recall targets 0.1 + 0.9 i / 39 <= 0.5 (i <= 17) take the threshold 0.9 (car A alone: recall 1/2, no
    # FP, MOTAR = 1 - (10 - 10) / 10 = 1) and the other 22 take 0.5, which keeps the false track (0.7): MOTAR =
    # 1 - 3/20. AMOTA = (18 + 22 * 0.85) / 40
    mixed = tmp_path / "mixed"
    _tiny_dataset(mixed, tj4d_root, gt_ids=[7, 3], scores=(0.9, 0.5), fp_score=0.7)
    car = _score(mixed, tmp_path, "--set", "tracking.birth_score_threshold=0", "--amota")["metrics"]["Car"]
    assert car["MOTA"] == pytest.approx(1 - 3 / 20) and car["AMOTA"] == pytest.approx((18 + 22 * 0.85) / 40)
    # other ground-truth ids change nothing in the tracks (they never reach the tracker)
    root2 = tmp_path / "tiny2"
    _tiny_dataset(root2, tj4d_root, gt_ids=[1, 99])
    res2 = _score(root2, tmp_path, "--set", "tracking.birth_score_threshold=0")
    assert res2["clips"] == res["clips"]


def test_ground_truth_without_track_ids_is_refused_before_tracking(tj4d_root, tmp_path, capsys):
    """Plain KITTI labels (field 2 is 0 for every object) crashed the CLEAR MOT matcher after the tracking."""
    root = tmp_path / "tiny"
    _tiny_dataset(root, tj4d_root, gt_ids=[0, 0])
    rc = main(["track", "--data", str(root), "--det", str(root / "training" / "det"), "--gt",
               str(root / "training" / "gt"), "--config", "tj4d", "--world-frame", "sensor"])
    captured = capsys.readouterr()
    assert rc == 2 and "tracked" not in captured.out
    gt_file = root / "training" / "gt" / "010000.txt"
    assert captured.err.strip() == (f"m3det track: error: {gt_file}: label field 2 gives track id 0 to 2 objects: "
                                    "expected a per-object track id (tracks are scored against labels with track "
                                    "ids only)")


def test_continuation_adds_the_dropped_car_back_and_keeps_the_input(dropped_car, tmp_path, capsys):
    """Labels as detections (score 1) with one car removed in one frame: the continued files hold input boxes only
    (those the protocol's output filter keeps) plus continued tracks, among them, in that frame, the car's
    prediction scored 1 * 0.5 (its mean, one coasted frame). ``--continuation`` turns continuation on."""
    from collections import Counter

    from m3det.evaluation.kitti_format import read_label_file

    def rows(lab, m=slice(None)):
        return Counter((str(n), round(float(x), 2), round(float(z), 2)) for n, (x, _, z) in
                       zip(lab.names[m], lab.loc[m]))

    data, det, fid, dropped = dropped_car
    out = tmp_path / "cont"
    before = {p.name: p.read_text() for p in det.glob("*.txt")}
    assert main(["track", "--data", str(data), "--det", str(det), "--config", "synthetic", "--set",
                 "tracking.continuation.enabled=false", "--continuation", str(out)]) == 0
    assert {p.name: p.read_text() for p in det.glob("*.txt")} == before  # the input is untouched
    continued = kept = 0
    for p in sorted(det.glob("*.txt")):
        got = read_label_file(out / p.name, require_score=True)
        old = got.score == 1
        assert not rows(got, old) - rows(read_label_file(p, require_score=True)), p.name  # input boxes, as they were
        kept += int(old.sum())
        continued += int((~old).sum())
        if p.stem == fid:  # the dropped car is among this frame's continued boxes, at score 0.5
            f = dropped.split()
            d = np.hypot(got.loc[:, 0] - float(f[11]), got.loc[:, 2] - float(f[13]))
            assert np.any(~old & (d < 1.0) & (got.names == "Car") & np.isclose(got.score, 0.5))
    assert kept > 0 and continued >= 1 and f"with {continued} continued tracks" in capsys.readouterr().out
    rc = main(["track", "--data", str(data), "--det", str(det), "--config", "synthetic", "--continuation", str(det)])
    assert rc == 2 and f"--continuation {det}: an input folder" in capsys.readouterr().err
    assert {p.name: p.read_text() for p in det.glob("*.txt")} == before


def test_rescore_blends_the_written_boxes_with_their_tracks_past(dropped_car, tmp_path, capsys):
    """Labels as detections (score 1) with ``--continuation --rescore`` at the preset's weight w: in the clip's first
    frame every box starts a track ((1 - w) * 1); the dropped car's continued box in frame 4 (0.5: one coasted
    frame) scores (1 - w) * 0.5 + w * 1, its output track having held the car at 1 in frames 0-3; in frame 5 the
    car's box scores (1 - w) * 1 + w * (4 * 1 + 0.5) / 5 (the continued 0.5 joined its past). ``--rescore``
    without ``--continuation`` is refused."""
    from m3det.config import load
    from m3det.evaluation.kitti_format import read_label_file

    data, det, fid, dropped = dropped_car
    w = load("synthetic").tracking.rescoring.weight
    out = tmp_path / "rescored"
    assert main(["track", "--data", str(data), "--det", str(det), "--config", "synthetic", "--continuation",
                 str(out), "--rescore"]) == 0
    assert "rescored to" in capsys.readouterr().out
    files = sorted(out.glob("*.txt"))
    assert files[4].stem == fid
    f = dropped.split()

    def car_scores(p):  # scores of the Car boxes within 1.5 m of the dropped car's frame-4 position
        got = read_label_file(p, require_score=True)
        d = np.hypot(got.loc[:, 0] - float(f[11]), got.loc[:, 2] - float(f[13]))
        return got.score[(d < 1.5) & (got.names == "Car")]

    first = read_label_file(files[0], require_score=True).score
    assert len(first) > 0
    np.testing.assert_allclose(first, 1 - w, atol=1e-3)
    np.testing.assert_allclose(car_scores(files[4]), [(1 - w) * 0.5 + w], atol=1e-3)
    np.testing.assert_allclose(car_scores(files[5]), [(1 - w) + w * 4.5 / 5], atol=1e-3)
    rc = main(["track", "--data", str(data), "--det", str(det), "--config", "synthetic", "--rescore"])
    assert rc == 2 and "--continuation DIR" in capsys.readouterr().err
