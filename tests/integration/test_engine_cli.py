"""The train / eval / infer commands end to end on the tiny preset for a few steps (what CI runs)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from m3det.cli import main
from m3det.data.registry import open_dataset
from m3det.engine.metrics_log import read_records

STEPS = 3
TINY_SYNTH = {"clips": 2, "frames": 5, "seed": 11, "image_width": 640, "image_height": 400}


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    from m3det.data.synthetic.config import SynthConfig
    from m3det.data.synthetic.generate import generate

    root = tmp_path_factory.mktemp("cli") / "synth"
    generate(SynthConfig(**TINY_SYNTH), root)
    return root


@pytest.fixture(scope="module")
def run_dir(data, tmp_path_factory) -> tuple[Path, subprocess.CompletedProcess]:
    run = tmp_path_factory.mktemp("cli") / "run"
    cmd = [sys.executable, "-m", "m3det.cli", "train", "--config", "tiny", "--stage", "stage1", "--data", str(data),
           "--out", str(run), "--set", f"training.max_steps={STEPS}", "--set", "training.val_every=10"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    return run, done


def test_train_writes_the_run_folder(run_dir):
    run, done = run_dir
    assert done.returncode == 0, done.stdout + done.stderr
    assert "m3det train stage1:" in done.stdout and "best       mAP_3d" in done.stdout
    assert "train stage1" in done.stderr  # the tqdm bar (with its ETA) goes to stderr
    for name in ("config.yaml", "run.json", "metrics.jsonl", "curves.png", "summary.json",
                 "checkpoints/last.pt", "checkpoints/best.pt"):
        assert (run / name).is_file(), name
    recs = read_records(run / "metrics.jsonl")
    assert [r["step"] for r in recs if r["kind"] == "train"] == list(range(1, STEPS + 1))
    val = [r for r in recs if r["kind"] == "val"]
    assert len(val) == 1 and val[0]["step"] == STEPS and val[0]["protocol"] == "vod"
    summary = json.loads((run / "summary.json").read_text())
    assert summary["stage"] == "stage1" and summary["steps"] == STEPS


def test_eval_writes_kitti_files_scored_like_m3det_score(run_dir, data, tmp_path, capsys):
    run, _ = run_dir
    det, js = tmp_path / "det", tmp_path / "eval.json"
    rc = main(["eval", "--config", "tiny", "--checkpoint", str(run / "checkpoints" / "best.pt"), "--data", str(data),
               "--split", "val", "--out", str(det), "--json", str(js), "--no-progress"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "VoD protocol" in out and "3D AP (R11)" in out
    ds = open_dataset(data)
    assert sorted(p.stem for p in det.glob("*.txt")) == sorted(ds.frame_ids("val"))
    result = json.loads(js.read_text())
    assert result["stage"] == "stage1" and result["split"] == "val" and "mAP_3d" in result["headline"]

    score_json = tmp_path / "score.json"
    assert main(["score", "--gt", str(data / "radar" / "training" / "label_2"), "--det", str(det),
                 "--json", str(score_json)]) == 0
    assert json.loads(score_json.read_text()) == result["result"]


def test_infer_writes_detections_and_overlays_for_a_clip(run_dir, data, tmp_path, capsys):
    run, _ = run_dir
    ds = open_dataset(data)
    clip = ds.clips()[0]
    out = tmp_path / "infer"
    rc = main(["infer", "--checkpoint", str(run / "checkpoints" / "last.pt"), "--data", str(data),
               "--clip", clip.name, "--out", str(out), "--no-progress"])  # config: the checkpoint's own
    assert rc == 0
    for sub, ext in (("detections", "txt"), ("bev", "png"), ("image", "png")):
        assert sorted(p.stem for p in (out / sub).glob(f"*.{ext}")) == sorted(clip.frame_ids), sub
    assert f"clip {clip.name}: {len(clip.frame_ids)} frames" in capsys.readouterr().out
    assert main(["infer", "--checkpoint", str(run / "checkpoints" / "last.pt"), "--data", str(data),
                 "--clip", "no_such_clip", "--out", str(out)]) == 2


def test_infer_goes_on_past_a_malformed_label_file(run_dir, data, tmp_path, capsys):
    """Labels are only drawn by infer: a label file that does not read costs its frame the ground truth in the
    pictures (with a warning naming the file), not the run; the detections equal those of the intact data."""
    import shutil

    run, _ = run_dir
    broken = tmp_path / "broken"
    shutil.copytree(data, broken)
    clip = open_dataset(broken).clips()[0]
    bad = broken / "radar" / "training" / "label_2" / f"{clip.frame_ids[1]}.txt"
    bad.write_text("Car 0 0 this is not a label line\n")
    outs = {}
    for name, root in (("intact", data), ("broken", broken)):
        outs[name] = tmp_path / name / "infer"
        assert main(["infer", "--checkpoint", str(run / "checkpoints" / "last.pt"), "--data", str(root),
                     "--clip", clip.name, "--out", str(outs[name]), "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert f"warning: 1 frame(s) drawn without ground truth" in err and str(bad) in err
    for fid in clip.frame_ids:
        assert (outs["broken"] / "detections" / f"{fid}.txt").read_text() == \
            (outs["intact"] / "detections" / f"{fid}.txt").read_text()
        assert (outs["broken"] / "bev" / f"{fid}.png").is_file()


def test_loading_is_strict_unless_allow_partial(run_dir, data, tmp_path, capsys):
    run, _ = run_dir
    ckpt = str(run / "checkpoints" / "best.pt")
    args = ["eval", "--config", "tiny", "--set", "model.bev.local_channels=24", "--checkpoint", ckpt, "--data",
            str(data), "--out", str(tmp_path / "det"), "--no-progress"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "does not fit the model" in err and "shape mismatch" in err
    assert "fuser.block.0.weight: checkpoint [16, " in err
    assert main([*args, "--allow-partial"]) == 0
    out = capsys.readouterr().out
    assert "--allow-partial: loaded" in out and "shape mismatch" in out


def test_resume_argument_errors(run_dir, capsys):
    run, _ = run_dir
    assert main(["train", "--resume", str(run), "--config", "tiny"]) == 2
    assert "drop --config" in capsys.readouterr().err
    assert main(["train", "--config", "tiny", "--data", str(run)]) == 2
    assert "--out RUN_DIR are required" in capsys.readouterr().err
    metrics = run / "metrics.jsonl"  # a file of the run given in its place: checked before anything is read
    before = metrics.read_bytes()
    assert main(["train", "--resume", str(metrics)]) == 2
    assert capsys.readouterr().err.strip() == f"m3det train: error: --resume {metrics}: is a file; expected a folder path"
    assert metrics.read_bytes() == before
