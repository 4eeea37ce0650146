"""`m3det demo` orchestration on a tiny preset and a 2-clip dataset (the report's keys, figures and determinism),
and the report's trajectory geometry on hand-made poses."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import yaml

from m3det.cli import main
from m3det.viz.report import trajectory_polylines

# Untrained stage 1 that still hands detections to the tracker (tests/engine/stage2_setup.py explains the values).
TINY_DEMO = {
    "preset": "tiny",
    "synth": {"clips": 2, "frames": 12, "image_width": 160, "image_height": 100},
    "workers": 1,
    "overrides": ["training.num_threads=1", "model.head.init_prior=0.2", "model.head.nms_pre_max=48",
                  "model.head.nms_post_max=12", "model.head.nms_threshold=0.3",
                  "evaluation.distance_bins=[0, 15, 30, 60]", "tracking.birth_score_threshold=0"],
    "stage1": ["training.max_steps=2"],
    "stage2": ["training.max_steps=2"],
    "report": {"bev_frames": 2, "image_frames": 1, "trajectory_frames": 3},
    "speed": {"warmup": 1, "frames": 4, "threads": 1},
}
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


CLASSES = ("Car", "Pedestrian", "Cyclist")
"""Run a's detection files before scoring: these labelled objects as detections, for stage 1 without the cyclists
of every other frame (at the demo's 160 x 100 px only one cyclist is tall enough, 40 px, to count: Car and
Pedestrian score 0 either way)."""


def _score_known_files(real_score_run):
    """``demo.score_run`` that first keeps the run's own files in ``val_detections_model`` and writes known ones
    in their place: the untrained 2-step models score 0 everywhere, which would make every comparison of the
    report with `m3det score` pass whatever the report took."""
    import shutil

    def score_run(run_dir, ds, cfg):
        det = run_dir / "val_detections"
        shutil.copytree(det, run_dir / "val_detections_model")
        for k, p in enumerate(sorted(det.glob("*.txt"))):
            classes = CLASSES[:2] if run_dir.name == "stage1" and k % 2 else CLASSES
            labels = (ds.root / "radar" / "training" / "label_2" / p.name).read_text().splitlines()
            kept = [[*f[:15], f"{0.9 - 0.01 * i:.2f}"] for i, f in enumerate(ln.split() for ln in labels)
                    if f[0] in classes]
            p.write_text("".join(" ".join(f) + "\n" for f in kept))
        return real_score_run(run_dir, ds, cfg)

    return score_run


@pytest.fixture(scope="module")
def demo_runs(tmp_path_factory):
    """Two demos with the same seed: ``a`` scores known files in place of its models' (``_score_known_files``),
    ``b`` its models' own."""
    from m3det.engine import demo

    root = tmp_path_factory.mktemp("demo")
    cfg = root / "demo.yaml"
    cfg.write_text(yaml.safe_dump(TINY_DEMO))
    threads = torch.get_num_threads()
    try:
        outs = []
        for name in ("a", "b"):
            out = root / name
            with pytest.MonkeyPatch.context() as mp:
                if name == "a":
                    mp.setattr(demo, "score_run", _score_known_files(demo.score_run))
                assert main(["demo", "--out", str(out), "--seed", "3", "--demo-config", str(cfg),
                             "--no-progress"]) == 0
            outs.append(out)
    finally:
        torch.set_num_threads(threads)
    return outs


def test_report_json_holds_the_required_figures(demo_runs):
    rep = json.loads((demo_runs[0] / "report.json").read_text())
    for stage in ("stage1", "stage2"):
        for region in ("entire_area", "roi"):
            assert 0.0 <= rep[stage][region]["mAP_3d"] <= 100.0
        assert set(rep[stage]["breakdowns"]) == {"distance", "lighting"}
        assert list(rep[stage]["breakdowns"]["distance"]) == ["0-15", "15-30", "30-60"]
    sp = rep["speed"]
    assert sp["stage1_ms"] > 0 and sp["stage2_ms"] > 0
    assert sp["overhead_ratio"] == pytest.approx(sp["stage2_ms"] / sp["stage1_ms"], rel=1e-2)
    assert sp["naive_over_stage2"] == pytest.approx(sp["naive_ms"] / sp["stage2_ms"], rel=1e-2)
    ea1, ea2 = rep["stage1"]["entire_area"], rep["stage2"]["entire_area"]
    assert rep["improvement"]["entire_area"]["mAP_3d"] == pytest.approx(ea2["mAP_3d"] - ea1["mAP_3d"])
    assert rep["seed"] == 3 and rep["data"]["clips"] == 2 and rep["data"]["frames"] == 24


def test_report_scores_match_the_score_command(demo_runs, tmp_path):
    """Each stage's numbers in report.json are what `m3det score` gives on that stage's detection files (run a's
    known files: two different results, both above 0, so a swapped, constant or zero row would show)."""
    out = demo_runs[0]
    rep = json.loads((out / "report.json").read_text())
    results = {}
    for stage in ("stage1", "stage2"):
        js = tmp_path / f"{stage}.json"
        assert main(["score", "--gt", str(out / "data" / "radar" / "training" / "label_2"),
                     "--det", str(out / stage / "val_detections"), "--protocol", "vod", "--json", str(js)]) == 0
        results[stage] = json.loads(js.read_text())
        for region in ("entire_area", "roi"):  # every class x metric of both regions, not just the mAP
            assert rep[stage][region] == pytest.approx(results[stage][region])
    # stage 1's files miss half the frames' cyclists: both rows above 0, stage 1's lower
    for region in ("entire_area", "roi"):
        assert 0 < results["stage1"][region]["mAP_3d"] < results["stage2"][region]["mAP_3d"]


def test_pictures_and_markdown(demo_runs):
    out = demo_runs[0]
    rep = json.loads((out / "report.json").read_text())
    md = (out / "report.md").read_text()
    assert len(rep["pictures"]["bev"]) == 2 and rep["pictures"]["tracking"] == ["figures/tracking.png"]
    for rel in rep["pictures"]["bev"] + rep["pictures"]["image"] + rep["pictures"]["tracking"]:
        assert (out / rel).read_bytes()[:8] == PNG_MAGIC
        assert f"]({rel})" in md
    assert "*Improvement*" in md and "Stage 1 + M3" in md


def test_same_seed_same_detections(demo_runs):
    """The same seed trains the same models: both stages' detection files are identical, line for line."""
    a, b = demo_runs
    lines = 0
    for stage in ("stage1", "stage2"):
        files_a = sorted((a / stage / "val_detections_model").glob("*.txt"))
        assert [p.name for p in files_a] == sorted(p.name for p in (b / stage / "val_detections").glob("*.txt"))
        for p in files_a:
            assert p.read_text() == (b / stage / "val_detections" / p.name).read_text(), (stage, p.name)
            lines += len(p.read_text().splitlines())
    assert lines > 0  # the models do write boxes to compare


def _streamed(frame_poses, track_rows):
    out = []
    for pose, rows in zip(frame_poses, track_rows):
        ids = np.array([r[0] for r in rows], dtype=np.int64)
        xy = np.array([r[1] for r in rows], dtype=np.float64).reshape(-1, 2)
        out.append(SimpleNamespace(frame=SimpleNamespace(pose=pose), track_ids=ids, track_xy=xy))
    return out


def test_trajectory_polylines_follow_the_poses():
    """The ego moves 1 m forward a frame; a parked object at world x = 10 is at sensor x = 10, 9, 8: in the last
    frame's sensor frame its three centres all sit at x = 8. A track seen once gives no polyline."""
    poses = []
    for k in range(3):
        T = np.eye(4)
        T[0, 3] = float(k)
        poses.append(T)
    rows = [[(7, (10.0, 2.0))], [(7, (9.0, 2.0))], [(7, (8.0, 2.0)), (9, (5.0, -1.0))]]
    lines = trajectory_polylines(_streamed(poses, rows), 2, span=3)
    assert len(lines) == 1
    np.testing.assert_allclose(lines[0], [[8.0, 2.0]] * 3)
    # span 2 keeps only the last two frames
    assert len(trajectory_polylines(_streamed(poses, rows), 2, span=2)[0]) == 2
