"""The stage-2 workflow through the CLI: synth -> train stage 1 -> cache -> train stage 2 (resume, validation) ->
eval / infer --stage stage2; the cache and stage-2 training under torchrun (clips sharded, DDP)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from m3det.cli import main
from m3det.engine.checkpoint import read_checkpoint
from m3det.engine.metrics_log import read_records

# Untrained stage 1 that still finds (random) objects: see tests/engine/stage2_setup.py.
OVERRIDES = [
    "model.head.init_prior=0.2", "model.head.nms_pre_max=48", "model.head.nms_post_max=12",
    "model.head.nms_threshold=0.3", "model.stage2.fusion_identity_init=false", "cache.dtype=float32",
    "training.eval_batch_size=1", "training.num_threads=1", "training.val_every=10", "training.log_every=1",
    "training.freeze_bn=true", "tracking.birth_score_threshold=0",
]
SETS = [a for o in OVERRIDES for a in ("--set", o)]
STAGE2_STEPS = 6  # 12 train frames, batch 2, training.stage2_epochs 1 (tiny)
WORLD = 2


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def env() -> dict:
    return {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "TQDM_DISABLE": "1"}


@pytest.fixture(scope="module")
def flow(tmp_path_factory):
    """synth, then a one-step stage 1, then its cache of the train split."""
    root = tmp_path_factory.mktemp("stage2_cli")
    data, run1, cache = root / "synth", root / "run1", root / "cache"
    assert main(["synth", "--out", str(data), "--clips", "2", "--frames", "12", "--seed", "0", "--workers", "1",
                 "--quiet"]) == 0
    assert main(["train", "--config", "tiny", "--stage", "stage1", "--data", str(data), "--out", str(run1),
                 "--no-progress", "--set", "training.max_steps=1", *SETS]) == 0
    ckpt = run1 / "checkpoints" / "last.pt"
    assert main(["cache", "--checkpoint", str(ckpt), "--data", str(data), "--out", str(cache), "--no-progress"]) == 0
    return root, data, ckpt, cache


def test_cache_command_writes_every_train_frame(flow, capsys):
    root, data, ckpt, cache = flow
    m = json.loads((cache / "manifest.json").read_text())
    from m3det.data.registry import open_dataset

    train_ids = open_dataset(data).frame_ids("train")
    assert [e["frame_id"] for e in m["frames"]] == train_ids and m["split"] == "train"
    assert sorted(p.stem for p in (cache / "frames").glob("*.pt")) == sorted(train_ids)
    assert m["full_maps"] is False and m["dtype"] == "float32" and sum(e["tracks"] for e in m["frames"]) > 0
    s1 = read_checkpoint(cache / "stage1.pt")["model"]
    for k, v in read_checkpoint(ckpt)["model"].items():
        assert torch.equal(s1[k], v), k
    # a second build into the same folder is refused (one line, exit 2)
    assert main(["cache", "--checkpoint", str(ckpt), "--data", str(data), "--out", str(cache), "--no-progress"]) == 2
    assert "already holds a stage-2 cache" in capsys.readouterr().err


def _interrupt_after(monkeypatch, steps: int):
    """Make the trainer stop (as a kill would) right after ``steps`` optimiser steps."""
    from m3det.engine import train as train_mod

    original = train_mod._Trainer._step
    done = []

    def step(self, batch):
        if len(done) == steps:
            raise KeyboardInterrupt
        done.append(1)
        return original(self, batch)

    monkeypatch.setattr(train_mod._Trainer, "_step", step)


def test_train_stage2_validates_keeps_stage1_frozen_and_resumes_exactly(flow, tmp_path, monkeypatch):
    root, data, ckpt, cache = flow
    run = tmp_path / "stage2"
    args = ["train", "--stage", "stage2", "--cache", str(cache), "--data", str(data), "--no-progress",
            "--set", "training.checkpoint_every=1", "--set", "training.max_steps=null"]
    assert main([*args, "--out", str(run)]) == 0
    summary = json.loads((run / "summary.json").read_text())
    assert summary["stage"] == "stage2" and summary["steps"] == STAGE2_STEPS
    info = json.loads((run / "run.json").read_text())
    assert Path(info["cache"]) == cache.resolve()
    recs = read_records(run / "metrics.jsonl")
    assert [r["step"] for r in recs if r["kind"] == "train"] == list(range(1, STAGE2_STEPS + 1))
    assert [r["step"] for r in recs if r["kind"] == "val"] == [STAGE2_STEPS]
    last = read_checkpoint(run / "checkpoints" / "last.pt")
    assert last["stage"] == "stage2"
    stage1 = read_checkpoint(ckpt)["model"]
    for k, v in stage1.items():
        assert torch.equal(last["model"][f"stage1.{k}"], v), k  # frozen: bit for bit the cached stage 1
    moved = [k for k in last["model"] if k.startswith("stage2.") and last["model"][k].is_floating_point()]
    init = _stage2_init(cache)
    assert sum(not torch.equal(init[k], last["model"][k]) for k in moved) > len(moved) // 2

    # killed after 3 steps (a mid-epoch checkpoint each step), then --resume: the uninterrupted weights
    killed = tmp_path / "killed"
    _interrupt_after(monkeypatch, 3)
    assert main([*args, "--out", str(killed)]) == 130
    monkeypatch.undo()
    assert read_checkpoint(killed / "checkpoints" / "last.pt")["global_step"] == 3
    assert main(["train", "--stage", "stage2", "--resume", str(killed), "--no-progress"]) == 0
    resumed = read_checkpoint(killed / "checkpoints" / "last.pt")
    assert resumed["global_step"] == STAGE2_STEPS
    for k, v in last["model"].items():
        assert torch.equal(resumed["model"][k], v), k


def _stage2_init(cache: Path) -> dict:
    """The stage-2 model's state at the start of training (same seed, the cache's config and stage 1)."""
    from m3det.engine.cache import Stage2Cache
    from m3det.engine.stream import M3Detector

    c = Stage2Cache(cache)
    cfg = c.config_with(["training.checkpoint_every=1", "training.max_steps=null"])
    torch.manual_seed(cfg.training.seed)
    model = M3Detector(cfg)
    model.load_stage1(c.stage1_state())
    return model.state_dict()


def test_eval_and_infer_stream_stage2_to_the_same_files(flow, tmp_path, capsys):
    root, data, ckpt, cache = flow
    run = tmp_path / "s2"
    assert main(["train", "--stage", "stage2", "--cache", str(cache), "--data", str(data), "--out", str(run),
                 "--no-progress", "--set", "training.max_steps=2"]) == 0
    best = run / "checkpoints" / "best.pt"
    det, js = tmp_path / "det", tmp_path / "eval.json"
    assert main(["eval", "--checkpoint", str(best), "--data", str(data), "--split", "val", "--out", str(det),
                 "--json", str(js), "--no-progress"]) == 0
    assert json.loads(js.read_text())["stage"] == "stage2"
    out = tmp_path / "infer"
    assert main(["infer", "--stage", "stage2", "--checkpoint", str(best), "--data", str(data), "--clip", "synth_001",
                 "--out", str(out), "--no-progress"]) == 0
    files = sorted(p.name for p in det.glob("*.txt"))
    assert files == sorted(p.name for p in (out / "detections").glob("*.txt")) and len(files) == 12
    for name in files:
        assert (out / "detections" / name).read_text() == (det / name).read_text(), name
    assert len(list((out / "bev").glob("*.png"))) == 12
    capsys.readouterr()
    assert main(["infer", "--stage", "stage1", "--checkpoint", str(best), "--data", str(data), "--clip", "synth_001",
                 "--out", str(out), "--no-progress"]) == 2
    assert "is a stage2 checkpoint" in capsys.readouterr().err


def _torchrun(args: list[str], env: dict) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={WORLD}",
           "-m", "m3det.cli", *args]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    return done


def test_torchrun_shards_the_cache_by_clip_and_trains_stage2_with_ddp(flow, tmp_path, env):
    root, data, ckpt, cache = flow
    # the cache of both clips ("full" split), single process and two ranks (one clip each)
    single, sharded = tmp_path / "single", tmp_path / "sharded"
    assert main(["cache", "--checkpoint", str(ckpt), "--data", str(data), "--out", str(single), "--split", "full",
                 "--no-progress"]) == 0
    done = _torchrun(["cache", "--checkpoint", str(ckpt), "--data", str(data), "--out", str(sharded),
                      "--split", "full", "--no-progress"], env)
    assert done.stdout.count("cached 24 frames of 2 clips") == 1 and "2 process(es)" in done.stdout
    a = json.loads((single / "manifest.json").read_text())
    b = json.loads((sharded / "manifest.json").read_text())
    assert a["frames"] == b["frames"] and b["world_size"] == WORLD
    for e in a["frames"]:
        fa = torch.load(single / "frames" / f"{e['frame_id']}.pt", weights_only=True)
        fb = torch.load(sharded / "frames" / f"{e['frame_id']}.pt", weights_only=True)
        assert fa.keys() == fb.keys()
        for k in fa:
            assert (torch.equal(fa[k], fb[k]) if isinstance(fa[k], torch.Tensor) else fa[k] == fb[k]), (e, k)

    # DDP stage-2 training: two processes with batch 1 match one process with batch 2 (BN frozen)
    one, ddp = tmp_path / "one", tmp_path / "ddp"
    common = ["train", "--stage", "stage2", "--cache", str(cache), "--data", str(data), "--no-progress",
              "--set", "training.max_steps=null"]
    assert main([*common, "--out", str(one), "--set", "training.batch_size=2"]) == 0
    done = _torchrun([*common, "--out", str(ddp), "--set", "training.batch_size=1"], env)
    assert done.stdout.count("m3det train stage2: finished") == 1
    wa = read_checkpoint(one / "checkpoints" / "last.pt")
    wb = read_checkpoint(ddp / "checkpoints" / "last.pt")
    assert wa["global_step"] == wb["global_step"] == STAGE2_STEPS and wb["world_size"] == WORLD
    la = [r for r in read_records(one / "metrics.jsonl") if r["kind"] == "train"]
    lb = [r for r in read_records(ddp / "metrics.jsonl") if r["kind"] == "train"]
    assert [r["step"] for r in la] == [r["step"] for r in lb] == list(range(1, STAGE2_STEPS + 1))
    for ra, rb in zip(la, lb):  # the same global batches: the same losses (averaged over the ranks)
        for key in ("loss_total", "loss_loc", "loss_cls", "loss_dir"):
            assert rb[key] == pytest.approx(ra[key], rel=1e-5), (ra["step"], key)
    # Weights: close, not equal. The attention's key bias has a zero gradient in exact arithmetic (softmax ignores
    # a shift shared by all keys); AdamW divides its rounding noise by its own size, so that parameter moves by up
    # to a learning-rate step differently in the two runs (lr <= 3e-3 here).
    for k, va in wa["model"].items():
        if not va.is_floating_point():
            continue
        vb = wb["model"][k]
        if k.endswith("in_proj_bias"):  # [query; key; value] biases
            c = len(va) // 3
            torch.testing.assert_close(vb[c:2 * c], va[c:2 * c], rtol=0, atol=3e-3)
            va, vb = torch.cat([va[:c], va[2 * c:]]), torch.cat([vb[:c], vb[2 * c:]])
        torch.testing.assert_close(vb, va, rtol=1e-4, atol=1e-5, msg=lambda m, k=k: f"{k}: {m}")
