"""m3det's VoD protocol against the official devkit (PyPI vod-tudelft 1.0.3, numba) on several detection sets.

The sets start from the real fixture labels (tiled under distinct frame ids, so each class has enough GT) plus
boundary objects on both sides of the driving corridor and of the 40 px limit, and perturb them: perfect,
jittered, with false positives, with misses and empty frames and no Cyclist detection at all. The devkit gets
the detection files with its +0.01 debug offsets neutralised (m3det.evaluation.devkit_oracle); every
class x region x metric must agree within 0.01 AP.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from m3det.data.calib import read_calib
from m3det.evaluation.bench import make_synthetic_set
from m3det.evaluation.devkit_oracle import (
    SAME_ROTATION_RAD,
    DEVKIT_KEYS,
    aligned_with_gt,
    run_devkit,
    write_devkit_detections,
)
from m3det.evaluation.scoring import score_folders
from m3det.config import EvaluationConfig
from m3det.geometry.boxes import image_boxes_from_camera

from evalsets import VOD_IMAGE_SIZE, as_detections, concat, jitter, objects, subset, tiled_fixture, write_folder

pytestmark = pytest.mark.filterwarnings("ignore:The keyword argument 'nopython=False':DeprecationWarning")

TOLERANCE = 0.01
PERFECT_OFFSET_M = 1e-3
""""Perfect" detections sit 1 mm beside the GT: the devkit's float32 polygon clipping returns IoU 0 for two
identical rotated boxes (m3det returns 1), so bit-identical boxes would test that bug, not the protocol."""
COPIES = 6
SEED = 20240607


def _boundary_objects(P2, rng):
    """GT and matching detections around the corridor edges and the 40 px height limit."""
    ped = (1.73, 0.6, 0.8)
    locs, names, heights = [], [], []
    for x, z in [(-4.1, 15.0), (-3.9, 15.0), (3.9, 16.0), (4.1, 16.0), (0.5, 24.9), (-0.5, 25.1),
                 (2.0, 24.95), (-2.0, 25.05)]:
        locs.append((x, 1.6, z))
        names.append("Pedestrian")
        heights.append(None)
    for k, (cls, h_px) in enumerate([("Pedestrian", 39.5), ("Pedestrian", 40.5), ("Car", 39.5), ("Car", 40.5)]):
        locs.append((-12.0 + 6 * k, 1.6, 40.0))
        names.append(cls)
        heights.append(h_px)
    loc = np.array(locs)
    hwl = np.array([ped if n == "Pedestrian" else (1.56, 1.6, 3.9) for n in names])
    ry = rng.uniform(-np.pi, np.pi, len(names))
    box = image_boxes_from_camera(loc, hwl, ry, P2, VOD_IMAGE_SIZE)
    det_box = box.copy()
    for i, h in enumerate(heights):
        if h is not None:
            box[i, 3] = box[i, 1] + h
            det_box[i, 3] = det_box[i, 1] + (80.0 - h)  # 40.5 <-> 39.5: the detection on the other side
    gt = objects(names, loc, hwl, ry, box)
    det = objects(names, loc + rng.normal(0, 0.05, loc.shape), hwl, ry + rng.normal(0, 0.05, len(ry)), det_box)
    return gt, det


def _random_false_positives(rng, P2, n):
    names = list(rng.choice(["Car", "Pedestrian", "Cyclist"], size=n))
    theta = rng.uniform(-0.7, 0.7, n)  # some outside the +-32 deg field of view
    dist = rng.uniform(3.0, 60.0, n)
    loc = np.stack([dist * np.sin(theta), 1.6 + rng.normal(0, 0.1, n), dist * np.cos(theta)], 1)
    hwl = np.array([(1.56, 1.6, 3.9) if c == "Car" else (1.73, 0.6, 0.8) for c in names]).reshape(n, 3)
    ry = rng.uniform(-np.pi, np.pi, n)
    return objects(names, loc, hwl, ry, image_boxes_from_camera(loc, hwl, ry, P2, VOD_IMAGE_SIZE),
                   score=rng.uniform(0.0, 1.0, n))


def _detection_sets(gt: dict, P2, rng) -> dict[str, dict]:
    ids = sorted(gt)
    sets: dict[str, dict] = {}
    sets["perfect"] = {}
    for f in ids:
        d = as_detections(gt[f], rng.permutation(len(gt[f])) / max(len(gt[f]), 1) + 0.01)
        d.loc = d.loc + np.array([PERFECT_OFFSET_M, 0.0, 0.0])
        sets["perfect"][f] = d
    sets["jittered"] = {f: as_detections(jitter(gt[f], rng, P2), rng.uniform(0.05, 1, len(gt[f]))) for f in ids}
    with_fp = {}
    for f, d in sets["jittered"].items():
        both = concat(d, _random_false_positives(rng, P2, int(rng.integers(0, 6))))
        with_fp[f] = as_detections(both, both.score)
    sets["false_positives"] = with_fp
    misses = {}
    for k, f in enumerate(ids):
        d = sets["jittered"][f]
        keep = (rng.random(len(d)) > 0.3) & (d.names != "Cyclist")
        misses[f] = subset(d, keep & (k % 3 != 0))
    sets["misses_empty_frames_no_cyclist"] = misses
    return sets


def _compare(ours: dict, kit: dict) -> list[str]:
    """Every devkit figure against ours; the devkit must give every class x metric of both regions."""
    assert set(kit) == {"entire_area", "roi"}
    bad = []
    for region in ("entire_area", "roi"):
        assert set(DEVKIT_KEYS) <= set(kit[region]), (region, sorted(kit[region]))
        for key, v in kit[region].items():
            if abs(ours[region][key] - v) > TOLERANCE:
                bad.append(f"{region}.{key}: m3det {ours[region][key]:.4f} devkit {v:.4f}")
    return bad


def _fixture_sets(vod_root: Path, tmp_path: Path):
    label_dir = vod_root / "radar" / "training" / "label_2"
    calib = read_calib(vod_root / "radar" / "training" / "calib" / "01047.txt")
    rng = np.random.default_rng(SEED)
    gt = tiled_fixture(label_dir, COPIES)
    boundary_det = {}
    for k, f in enumerate(sorted(gt)):
        if k % 4 == 0:
            extra_gt, boundary_det[f] = _boundary_objects(calib.P2, rng)
            gt[f] = concat(gt[f], extra_gt)
    gt_dir = write_folder(tmp_path / "gt", gt)
    sets = _detection_sets(gt, calib.P2, rng)
    for f, extra_det in boundary_det.items():
        for name in ("jittered", "false_positives"):
            both = concat(sets[name][f], extra_det)
            both.score = np.concatenate([sets[name][f].score, rng.uniform(0, 1, len(extra_det))])
            sets[name][f] = as_detections(both, both.score)
    return gt_dir, sets


def test_detection_sets_agree_with_the_devkit(devkit, vod_root, tmp_path):
    gt_dir, sets = _fixture_sets(vod_root, tmp_path)
    evaluation = EvaluationConfig(protocol="vod")
    failures = []
    for name, frames in sets.items():
        for f, d in frames.items():
            assert d.score is not None, (name, f)
        det_dir = write_folder(tmp_path / name, frames)
        ours = score_folders(gt_dir, det_dir, "vod", evaluation).result
        kit = run_devkit(gt_dir, write_devkit_detections(det_dir, tmp_path / f"{name}_devkit"))
        assert set(kit["entire_area"]) <= set(ours["entire_area"])
        failures += [f"{name}: {b}" for b in _compare(ours, kit)]
        print(name, "largest |difference|", max(abs(ours[r][k] - v) for r in kit for k, v in kit[r].items()))
        # the set must exercise the metric: not all zeros, not all perfect
        if name != "perfect":
            assert 0 < ours["entire_area"]["mAP_3d"] < 100, name
    assert not failures, "\n".join(failures)


def test_synthetic_set_agrees_with_the_devkit(devkit, tmp_path):
    gt_dir, det_dir = make_synthetic_set(tmp_path / "syn", 150, seed=3)
    ours = score_folders(gt_dir, det_dir, "vod", EvaluationConfig(protocol="vod")).result
    kit = run_devkit(gt_dir, write_devkit_detections(det_dir, tmp_path / "syn_devkit"))
    assert not _compare(ours, kit)
    assert any(v > 0 for r in kit for v in kit[r].values())


def test_devkit_offsets_matter(devkit, tmp_path):
    """Without neutralising the +0.01 offsets the devkit disagrees on this set: the comparison has teeth."""
    gt_dir, det_dir = make_synthetic_set(tmp_path / "syn", 150, seed=3)
    ours = score_folders(gt_dir, det_dir, "vod", EvaluationConfig(protocol="vod")).result
    kit = run_devkit(gt_dir, det_dir)
    assert max(abs(ours[r][k] - kit[r][k]) for r in kit for k in kit[r]) > TOLERANCE


def test_aligned_with_gt_counts_copies_and_edge_moved_copies_only(tmp_path):
    """GT: two pedestrians (ry 0.3). Detections in frame 0: a copy of the first, a copy of the second moved 0.3 m
    along its length (edges still collinear), the first turned by 10 SAME_ROTATION_RAD, the first's rotation 3 m away
    (cannot overlap); in frame 1 (no GT) a copy: two are aligned. The second GT turned by a quarter turn is too."""
    P2 = np.array([[1495.468642, 0, 961.272442, 0], [0, 1495.468642, 624.89592, 0], [0, 0, 1, 0]])

    def peds(locs, ry):
        loc, hwl = np.array(locs, float).reshape(-1, 3), np.tile([[1.73, 0.6, 0.8]], (len(locs), 1))
        ry = np.asarray(ry, float)
        return objects(["Pedestrian"] * len(locs), loc, hwl, ry, image_boxes_from_camera(loc, hwl, ry, P2,
                                                                                          VOD_IMAGE_SIZE))

    a, b = [0.0, 1.6, 10.0], [3.0, 1.6, 20.0]
    along = [b[0] + 0.3 * np.cos(0.3), 1.6, b[2] - 0.3 * np.sin(0.3)]  # the camera frame's length axis at ry
    gt = write_folder(tmp_path / "gt", {"00000": peds([a, b], [0.3, 0.3]), "00001": peds([], [])})
    dets = peds([a, along, a, [3.0, 1.6, 10.0]], [0.3, 0.3, 0.3 + 10 * SAME_ROTATION_RAD, 0.3])
    det = write_folder(tmp_path / "det", {"00000": as_detections(dets, [0.9, 0.8, 0.7, 0.6]),
                                          "00001": as_detections(peds([b], [0.3]), [0.7])})
    report = score_folders(gt, det, "vod", EvaluationConfig(protocol="vod"))  # the labels score reads, once
    assert aligned_with_gt(report.gt, report.det) == 2
    quarter = write_folder(tmp_path / "det90", {"00000": as_detections(peds([b], [0.3 + np.pi / 2]), [0.5])})
    report = score_folders(gt, quarter, "vod", EvaluationConfig(protocol="vod"))
    assert sorted(report.gt) == ["00000"] and aligned_with_gt(report.gt, report.det) == 1


def test_the_devkit_overlap_of_aligned_rotated_boxes_is_wrong(devkit):
    """Why the warning exists: the devkit's BEV IoU of a rotated box with itself, and with a copy moved along its
    length, is far from m3det's exact one; an axis-aligned copy, and a copy moved 1 mm in a general direction, come
    out right."""
    import torch
    from vod.evaluation.kitti_official_evaluate import bev_box_overlap

    from m3det.geometry.iou import bev_iou

    def ours(x):  # the devkit's camera-frame (x, z, l, w, ry) as m3det's (x, y, z, l, w, h, yaw): yaw = -ry
        return torch.tensor([[x[0, 0], x[0, 1], 0.0, x[0, 2], x[0, 3], 1.0, -x[0, 4]]], dtype=torch.float64)

    box = np.array([[10.0, 20.0, 4.0, 1.6, 0.3]])
    assert bev_iou(ours(box), ours(box))[0, 0].item() == pytest.approx(1.0, abs=1e-9)
    assert bev_box_overlap(box, box.copy())[0, 0] < 0.5
    # copies slid s along the length (IoU (4 - s) / (4 + s) by hand) or across (1.6 - s) / (1.6 + s): m3det gets
    # every one, the devkit 22 of these 42 wrong by more than 0.01 (measured; deterministic float32)
    wrong = 0
    for s in np.linspace(0.1, 0.5, 21):
        for angle, side in ((-0.3, 4.0), (-0.3 + np.pi / 2, 1.6)):
            slid = box + [[s * np.cos(angle), s * np.sin(angle), 0, 0, 0]]
            assert bev_iou(ours(box), ours(slid))[0, 0].item() == pytest.approx((side - s) / (side + s), abs=1e-9)
            wrong += abs(bev_box_overlap(box, slid)[0, 0] - (side - s) / (side + s)) > 0.01
    assert wrong >= 10
    flat = box * [1, 1, 1, 1, 0]
    assert bev_box_overlap(flat, flat.copy())[0, 0] == pytest.approx(1.0, abs=1e-5)
    moved = box + [[1e-3 * np.cos(1.0), 1e-3 * np.sin(1.0), 0, 0, 0]]
    assert bev_box_overlap(box, moved)[0, 0] == pytest.approx(bev_iou(ours(box), ours(moved))[0, 0].item(), abs=1e-3)
