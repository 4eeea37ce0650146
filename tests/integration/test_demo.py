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


@pytest.fixture(scope="module")
def demo_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("demo")
    cfg = root / "demo.yaml"
    cfg.write_text(yaml.safe_dump(TINY_DEMO))
    threads = torch.get_num_threads()
    try:
        outs = []
        for name in ("a", "b"):
            out = root / name
            assert main(["demo", "--out", str(out), "--seed", "3", "--demo-config", str(cfg), "--no-progress"]) == 0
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


def test_report_scores_match_the_score_command(demo_runs, capsys, tmp_path):
    """The stage-2 numbers in report.json are what `m3det score` gives on the run's detection files."""
    out = demo_runs[0]
    js = tmp_path / "score.json"
    assert main(["score", "--gt", str(out / "data" / "radar" / "training" / "label_2"),
                 "--det", str(out / "stage2" / "val_detections"), "--protocol", "vod", "--json", str(js)]) == 0
    scored = json.loads(js.read_text())
    rep = json.loads((out / "report.json").read_text())
    result = scored.get("result", scored)
    for region in ("entire_area", "roi"):  # every class x metric of both regions, not just the mAP
        assert rep["stage2"][region] == pytest.approx(result[region])


def test_the_reports_scoring_matches_the_score_command_on_known_files(demo_runs, tmp_path):
    """What report.json's stage rows come from (``demo.score_run``) against `m3det score`, on files with something
    to find (the demo's untrained 2-step models score 0 everywhere): the run's own labels as detections, every
    third object dropped and a falling score attached."""
    from m3det import config
    from m3det.data.registry import open_dataset
    from m3det.engine.demo import score_run

    out = demo_runs[0]
    gt_dir = out / "data" / "radar" / "training" / "label_2"
    run = tmp_path / "run"
    (run / "val_detections").mkdir(parents=True)
    for p in (out / "stage2" / "val_detections").glob("*.txt"):
        lines = [ln.split() for ln in (gt_dir / p.name).read_text().splitlines()]
        kept = [[*f[:15], f"{0.9 - 0.01 * i:.2f}"] for i, f in enumerate(lines)
                if f[0] in ("Car", "Pedestrian", "Cyclist") and i % 3 != 2]
        (run / "val_detections" / p.name).write_text("".join(" ".join(f) + "\n" for f in kept))
    cfg = config.load(out / "stage2" / "config.yaml")
    ours = score_run(run, open_dataset(out / "data", cfg), cfg)
    js = tmp_path / "score.json"
    assert main(["score", "--gt", str(gt_dir), "--det", str(run / "val_detections"), "--protocol", "vod",
                 "--json", str(js)]) == 0
    scored = json.loads(js.read_text())
    for region in ("entire_area", "roi"):
        assert ours.result[region] == pytest.approx(scored[region])
    assert 0 < scored["entire_area"]["mAP_3d"] < 100
    assert ours.headline["mAP_3d"] == pytest.approx(scored["entire_area"]["mAP_3d"])


def test_pictures_and_markdown(demo_runs):
    out = demo_runs[0]
    rep = json.loads((out / "report.json").read_text())
    md = (out / "report.md").read_text()
    assert len(rep["pictures"]["bev"]) == 2 and rep["pictures"]["tracking"] == ["figures/tracking.png"]
    for rel in rep["pictures"]["bev"] + rep["pictures"]["image"] + rep["pictures"]["tracking"]:
        assert (out / rel).read_bytes()[:8] == PNG_MAGIC
        assert f"]({rel})" in md
    assert "*Improvement*" in md and "Stage 1 + M3" in md


def test_same_seed_same_numbers(demo_runs):
    a, b = (json.loads((d / "report.json").read_text()) for d in demo_runs)
    for stage in ("stage1", "stage2"):
        assert a[stage] == b[stage]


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
