"""Checkpoint files: atomic saves (also under SIGKILL), strict and partial loading, unreadable files, RNG states."""

from __future__ import annotations

import random
import signal
import subprocess
import sys
import textwrap
import time
import warnings
from pathlib import Path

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


def test_a_truncated_checkpoint_is_a_checkpoint_error(tmp_path):
    path = tmp_path / "x.pt"
    save_checkpoint(path, {"model": {"w": torch.zeros(1000)}})
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        read_checkpoint(path)


def _torchscript(path):
    with warnings.catch_warnings():  # torch.jit is deprecated, but m3det export still writes it
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.jit.save(torch.jit.trace(nn.Linear(2, 2), torch.zeros(1, 2)), str(path))


@pytest.mark.parametrize("content, looks", [
    (b"", "an empty file"),
    (b"hash: abc\n", "a text file beginning 'hash: abc'"),
    (b"version https://git-lfs.github.com/spec/v1\noid sha256:4d7a2146\nsize 6368111\n",
     "a Git LFS pointer (git lfs pull fetches the file itself)"),
    (b"\n<!DOCTYPE html>\n<html><body>Sign in</body></html>\n", "an HTML page (a web page saved in place of the file)"),
    (_torchscript, "a TorchScript export (m3det export); pass the checkpoint it was made from"),
], ids=["empty", "text", "lfs", "html", "torchscript"])
def test_files_that_are_no_checkpoint_say_what_they_look_like(tmp_path, content, looks):
    path = tmp_path / "x.pt"
    content(path) if callable(content) else path.write_bytes(content)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning beside the one-line error either
        with pytest.raises(CheckpointError) as err:
            read_checkpoint(path)
    assert str(err.value) == f"{path}: not an m3det checkpoint: it looks like {looks}"


@pytest.mark.parametrize("content, problem", [
    (b"\x80\x02h\x05.", "corrupt pickle data: KeyError 5"),  # a memo look-up of garbage
    (b"\x80\x02a.", "corrupt pickle data: IndexError pop from empty list"),
    (b"\x80\x020.", "Unsupported operand 48"),
], ids=["KeyError", "IndexError", "opcode"])
def test_garbage_pickles_are_one_line_errors_without_torchs_advice(tmp_path, content, problem):
    path = tmp_path / "x.pt"
    path.write_bytes(content)
    with pytest.raises(CheckpointError) as err:
        read_checkpoint(path)
    assert str(err.value) == f"{path}: not a readable checkpoint ({problem})"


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


# ------------------------------------------------------------------------------------- through the commands
def _cli_error(argv, capsys) -> str:
    from m3det.cli import main

    assert main([*argv, "--no-progress"] if argv[0] in ("eval", "train", "ablate") else argv) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1, err
    return err.strip()


def test_a_text_file_as_a_checkpoint_is_one_line_in_every_command(tmp_path, tiny_data, capsys):
    text = tmp_path / "h.pt"
    text.write_text("hash: abc\n")
    looks = "not an m3det checkpoint: it looks like a text file beginning 'hash: abc'"
    assert _cli_error(["eval", "--data", str(tiny_data), "--checkpoint", str(text)], capsys).endswith(looks)
    assert _cli_error(["train", "--config", "tiny", "--data", str(tiny_data), "--out", str(tmp_path / "run"),
                       "--init", str(text)], capsys).endswith(looks)
    assert _cli_error(["ablate", "--table", "components", "--data", str(tiny_data), "--out", str(tmp_path / "abl"),
                       "--stage1", str(text)], capsys).endswith(looks)


@pytest.fixture
def stage_checkpoints(tmp_path):
    """A stage-1 and a stage-2 checkpoint (no weights: the stage check comes before any model is built)."""
    from m3det import config

    text = config.dump(config.load("tiny"))
    return tuple(save_checkpoint(tmp_path / f"{s}.pt", {"stage": s, "model": {}, "config": text})
                 for s in ("stage1", "stage2"))


def test_a_checkpoint_of_the_other_stage_is_named_by_its_option(tmp_path, tiny_data, stage_checkpoints, capsys):
    s1, s2 = stage_checkpoints
    needs2 = "this is a stage1 checkpoint; pass a stage2 one"
    needs1 = "this is a stage2 checkpoint; pass a stage1 one"
    for argv in (["bench", "speed", "--checkpoint", str(s1), "--frames", "1"],
                 ["bench", "soak", "--checkpoint", str(s1), "--frames", "1"]):
        assert _cli_error(argv, capsys) == f"m3det bench: error: --checkpoint {s1}: {needs2}"
    assert _cli_error(["ablate", "--table", "components", "--data", str(tiny_data), "--out", str(tmp_path / "abl"),
                       "--stage1", str(s2)], capsys) == f"m3det ablate: error: --stage1 {s2}: {needs1}"
    assert _cli_error(["train", "--config", "tiny", "--data", str(tiny_data), "--out", str(tmp_path / "run"),
                       "--init", str(s2)], capsys) == f"m3det train: error: --init {s2.resolve()}: {needs1}"
    for argv in (["cache", "--checkpoint", str(s2), "--data", str(tiny_data), "--out", str(tmp_path / "c")],
                 ["bench", "cache", "--checkpoint", str(s2)],
                 ["infer", "--stage", "stage1", "--checkpoint", str(s2), "--data", str(tiny_data), "--clip", "x",
                  "--out", str(tmp_path / "i")]):
        assert _cli_error(argv, capsys).endswith(f": error: --checkpoint {s2}: {needs1}")


def test_a_checkpoints_stage_and_config_are_read_once_per_version_of_the_file(tmp_path, stage_checkpoints,
                                                                              monkeypatch):
    """An ablation asks for its stage 1's config once per row: the file is read again only when it changed."""
    import os

    from m3det.engine import restore

    reads = []
    real = restore.read_checkpoint
    monkeypatch.setattr(restore, "read_checkpoint", lambda p, *a, **k: reads.append(p) or real(p, *a, **k))
    restore._head.cache_clear()
    s1, s2 = stage_checkpoints
    restore.expect_stage(None, s1, "stage1", "--stage1")
    a = restore.checkpoint_config(s1, ["training.seed=3"])
    b = restore.checkpoint_config(s1)
    assert len(reads) == 1 and a.training.seed == 3 and b.training.seed != 3
    with pytest.raises(CheckpointError, match="this is a stage2 checkpoint"):
        restore.expect_stage(None, s2, "stage1", "--stage1")
    assert len(reads) == 2
    s2.replace(s1)  # s1 is now a stage-2 checkpoint: another version of the file
    st = s1.stat()
    os.utime(s1, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))
    with pytest.raises(CheckpointError, match="this is a stage2 checkpoint"):
        restore.expect_stage(None, s1, "stage1", "--stage1")
    assert len(reads) == 3
    with pytest.raises(CheckpointError, match="checkpoint not found"):
        restore.checkpoint_config(tmp_path / "missing.pt")
    monkeypatch.chdir(tmp_path)  # errors name the path as it was given, not its resolved form
    Path("notes.pt").write_text("hash: abc\n")
    with pytest.raises(CheckpointError, match=r"^notes\.pt: not an m3det checkpoint: it looks like a text file"):
        restore.checkpoint_config("notes.pt")
