"""Checkpoint files: atomic saves (also under SIGKILL), strict and partial loading, unreadable files, RNG states."""

from __future__ import annotations

import random
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
import torch
from torch import nn

from m3det.engine.checkpoint import (FORMAT, capture_rng, load_model_state, read_checkpoint, remove_stale_temps,
                                     restore_rng, save_checkpoint)
from m3det.errors import CheckpointError

# ------------------------------------------------------------------------------------------------- atomic


class _Unpicklable:
    def __reduce__(self):
        raise RuntimeError("boom while pickling")


def test_a_failing_save_leaves_the_previous_checkpoint_and_no_temp_file(tmp_path):
    path = tmp_path / "last.pt"
    save_checkpoint(path, {"model": {"w": torch.ones(3)}, "counter": 1})
    big = {"w": torch.zeros(100_000)}
    with pytest.raises(RuntimeError, match="boom"):
        save_checkpoint(path, {"model": big, "counter": 2, "bad": _Unpicklable()})
    ckpt = read_checkpoint(path)
    assert ckpt["counter"] == 1 and torch.equal(ckpt["model"]["w"], torch.ones(3))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.pt"]


WRITER = textwrap.dedent("""
    import sys, torch
    from m3det.engine.checkpoint import save_checkpoint
    path, n = sys.argv[1], int(sys.argv[2])
    for i in range(1, 10_000):
        w = torch.full((n,), float(i))  # built first: "saving" means the save itself has begun
        print(f"saving {i}", flush=True)
        save_checkpoint(path, {"model": {"w": w}, "counter": i})
""")
ELEMENTS = 8_000_000
"""32 MB per save, so that a kill right after a save starts lands inside the write."""
KILL_DELAYS_S = (0.0, 0.005, 0.02, 0.05, 0.1)


def test_sigkill_during_saves_never_leaves_a_corrupt_last_checkpoint(tmp_path, subprocess_env):
    script = tmp_path / "writer.py"
    script.write_text(WRITER)
    path = tmp_path / "ckpt" / "last.pt"
    interrupted = 0
    for delay in KILL_DELAYS_S:
        proc = subprocess.Popen([sys.executable, str(script), str(path), str(ELEMENTS)], env=subprocess_env,
                                stdout=subprocess.PIPE, text=True)
        try:
            # let a few saves complete, then kill right after the next one has started
            for _ in range(3):
                line = proc.stdout.readline()
                assert line.startswith("saving"), line
            time.sleep(delay)
            proc.send_signal(signal.SIGKILL)
            proc.wait()
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            proc.stdout.close()
        ckpt = read_checkpoint(path)  # raises CheckpointError if the file were half-written
        i = ckpt["counter"]
        assert i >= 1 and torch.equal(ckpt["model"]["w"], torch.full((ELEMENTS,), float(i)))
        stale = remove_stale_temps(path.parent)
        interrupted += bool(stale)
        assert sorted(p.name for p in path.parent.iterdir()) == ["last.pt"]
    # at least one kill must have hit a save in progress (its temporary file was left behind)
    assert interrupted >= 1


# ---------------------------------------------------------------------------------------------- loading
def _model(out: int = 2, extra: bool = False) -> nn.Module:
    layers = {"a": nn.Linear(3, 4), "b": nn.Linear(4, out)}
    if extra:
        layers["c"] = nn.Linear(1, 1)
    return nn.ModuleDict(layers)


def _mismatched_state() -> dict:
    state = _model(out=5, extra=True).state_dict()
    del state["a.bias"]
    return state


def test_strict_load_lists_missing_unexpected_and_misshaped_keys():
    model = _model()
    with pytest.raises(CheckpointError) as err:
        load_model_state(model, _mismatched_state(), source="ckpt.pt")
    msg = str(err.value)
    assert "\n" not in msg
    assert "1 missing in the checkpoint: a.bias" in msg
    assert "2 unexpected (not in the model): c.weight, c.bias" in msg
    assert "b.weight: checkpoint [5, 4] vs model [2, 4]" in msg and "b.bias: checkpoint [5] vs model [2]" in msg
    assert "--allow-partial" in msg


def test_partial_load_copies_what_fits_and_reports_the_rest():
    model = _model()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    state = _mismatched_state()
    report = load_model_state(model, state, allow_partial=True)
    after = model.state_dict()
    assert torch.equal(after["a.weight"], state["a.weight"])
    for k in ("a.bias", "b.weight", "b.bias"):
        assert torch.equal(after[k], before[k])
    assert report.loaded == 1
    assert report.missing == ["a.bias"] and report.unexpected == ["c.weight", "c.bias"]
    assert [m.split(":")[0] for m in report.mismatched] == ["b.weight", "b.bias"]
    assert not report.complete


def test_strict_load_of_a_fitting_state_is_exact():
    src, dst = _model(), _model()
    report = load_model_state(dst, src.state_dict())
    assert report.complete and report.loaded == 4
    for k, v in src.state_dict().items():
        assert torch.equal(dst.state_dict()[k], v)


@pytest.mark.parametrize("content", [b"", b"not a torch file at all", None])
def test_unreadable_files_are_checkpoint_errors(tmp_path, content):
    path = tmp_path / "x.pt"
    if content is None:  # a real checkpoint cut in half
        save_checkpoint(path, {"model": {"w": torch.zeros(1000)}})
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    else:
        path.write_bytes(content)
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        read_checkpoint(path)


def test_foreign_and_missing_files_are_checkpoint_errors(tmp_path):
    torch.save({"state_dict": {}}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match=f"no format: '{FORMAT}'"):
        read_checkpoint(tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not found"):
        read_checkpoint(tmp_path / "absent.pt")


# -------------------------------------------------------------------------------------------------- rng
def test_rng_states_round_trip_through_a_checkpoint(tmp_path):
    random.seed(1)
    np.random.seed(2)
    torch.manual_seed(3)
    save_checkpoint(tmp_path / "r.pt", {"model": {}, "rng": capture_rng()})
    first = (random.random(), np.random.rand(3).tolist(), torch.rand(3).tolist())
    restore_rng(read_checkpoint(tmp_path / "r.pt")["rng"])
    second = (random.random(), np.random.rand(3).tolist(), torch.rand(3).tolist())
    assert first == second
