"""A run killed with SIGKILL in the middle of an epoch and resumed with ``--resume`` ends with exactly the weights
of an uninterrupted run (CPU, same thread count)."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
import torch

from m3det import config
from m3det.engine.checkpoint import read_checkpoint
from m3det.engine.metrics_log import read_records
from m3det.engine.train import train
from m3det.errors import ConfigError

OVERRIDES = ["training.epochs=2", "training.checkpoint_every=1", "training.val_every=10", "training.log_every=1"]
POLL_S = 0.02
KILL_DEADLINE_S = 120.0


def _mid_epoch_checkpoint(path: Path, total_steps: int) -> dict | None:
    """The checkpoint at ``path`` when it is inside an epoch and before the end of training, else None."""
    if not path.is_file():
        return None
    ckpt = read_checkpoint(path)
    if ckpt["step_in_epoch"] > 0 and ckpt["global_step"] < total_steps:
        return ckpt
    return None


def _kill_mid_epoch(cmd: list[str], env: dict, last: Path, total_steps: int) -> dict:
    """Start training, freeze it (SIGSTOP) once a mid-epoch checkpoint exists, check that the checkpoint on disk
    is still mid-epoch while frozen, then SIGKILL. Returns the checkpoint the resumed run will start from."""
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + KILL_DEADLINE_S
    try:
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                out = proc.stdout.read().decode()
                pytest.fail(f"training ended (rc {proc.returncode}) before it could be killed mid-epoch:\n{out}")
            if _mid_epoch_checkpoint(last, total_steps) is not None:
                proc.send_signal(signal.SIGSTOP)
                frozen = _mid_epoch_checkpoint(last, total_steps)
                if frozen is not None:
                    proc.send_signal(signal.SIGKILL)
                    proc.wait()
                    return frozen
                proc.send_signal(signal.SIGCONT)
            time.sleep(POLL_S)
        pytest.fail("no mid-epoch checkpoint appeared in time")
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
        proc.stdout.close()


@pytest.mark.parametrize("ema", [False, True])
def test_sigkill_mid_epoch_then_resume_equals_uninterrupted(tiny_data, tmp_path, subprocess_env, m3det_exe, ema):
    overrides = OVERRIDES + (["training.ema_decay=0.5"] if ema else [])
    cfg = config.load("tiny", overrides)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the children run with OMP_NUM_THREADS=1: same reductions, same bits
    try:
        ref = train(cfg, tiny_data, tmp_path / "ref", progress=False, print_summary=False)
    finally:
        torch.set_num_threads(threads)
    total = ref.steps
    assert total == 2 * ref.steps_per_epoch and ref.steps_per_epoch >= 2

    run = tmp_path / "killed"
    cmd = [*m3det_exe, "train", "--config", "tiny", "--stage", "stage1", "--data", str(tiny_data), "--out", str(run),
           "--no-progress", *(a for o in overrides for a in ("--set", o))]
    frozen = _kill_mid_epoch(cmd, subprocess_env, run / "checkpoints" / "last.pt", total)
    assert 0 < frozen["global_step"] < total and frozen["step_in_epoch"] > 0

    done = subprocess.run([*m3det_exe, "train", "--resume", str(run), "--no-progress"], env=subprocess_env,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    assert f"resumed    from step {frozen['global_step']}" in done.stdout

    a = read_checkpoint(tmp_path / "ref" / "checkpoints" / "last.pt")
    b = read_checkpoint(run / "checkpoints" / "last.pt")
    assert a["global_step"] == b["global_step"] == total
    parts = ["model", "train_model"] if ema else ["model"]
    assert ("train_model" in a) == ema and a.get("ema_updates") == b.get("ema_updates")
    for part in parts:
        assert a[part].keys() == b[part].keys()
        for k in a[part]:
            assert torch.equal(a[part][k], b[part][k]), (part, k)

    # The resumed run's log is one unbroken run: every step once, the same losses as the reference.
    ref_train = [r for r in read_records(tmp_path / "ref" / "metrics.jsonl") if r["kind"] == "train"]
    run_train = [r for r in read_records(run / "metrics.jsonl") if r["kind"] == "train"]
    assert [r["step"] for r in run_train] == list(range(1, total + 1))
    assert [r["loss_total"] for r in run_train] == [r["loss_total"] for r in ref_train]


def test_new_run_refuses_an_existing_run_folder(tiny_data, tmp_path):
    cfg = config.load("tiny", ["training.max_steps=1", "training.val_every=10"])
    train(cfg, tiny_data, tmp_path / "run", progress=False, print_summary=False)
    with pytest.raises(ConfigError, match="already holds a run"):
        train(cfg, tiny_data, tmp_path / "run", progress=False, print_summary=False)
