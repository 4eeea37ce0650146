"""A trained model from a checkpoint, for evaluation and inference (strict unless ``allow_partial``)."""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from m3det import config as config_mod
from m3det.config import Config
from m3det.engine.checkpoint import LoadReport, load_model_state, read_checkpoint
from m3det.engine.stages import Stage, get_stage
from m3det.errors import CheckpointError

__all__ = ["RestoredModel", "checkpoint_config", "checkpoint_head", "expect_stage", "restore_model"]


@dataclass
class RestoredModel:
    model: nn.Module
    stage: Stage
    report: LoadReport
    checkpoint: dict
    """The checkpoint's position fields (epoch, global_step, best); the weights live in ``model``."""


@functools.lru_cache(maxsize=8)
def _head(path: Path, version: tuple[int, ...]) -> tuple[str, object]:
    """A checkpoint file's stage and embedded config text, read once per ``version`` of the file (an ablation
    asks for the same stage 1's config once per row)."""
    ckpt = read_checkpoint(path)
    return _stage_of(ckpt), ckpt.get("config")


def checkpoint_head(path: str | Path) -> tuple[str, object]:
    """``(stage, config text)`` of a checkpoint, without reading its weights again when it has not changed (same
    device, inode, size and change times: an atomic replace is another inode). Errors name ``path`` as given."""
    path = Path(path)
    try:
        st = path.stat()
    except OSError:
        return _head.__wrapped__(path, ())  # read_checkpoint names the missing file
    return _head(path, (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns))


def checkpoint_config(path: str | Path, overrides: list[str] | None = None) -> Config:
    """The resolved config a checkpoint was trained with (plus ``--set`` overrides)."""
    text = checkpoint_head(path)[1]
    if not isinstance(text, str):
        raise CheckpointError(f"{path}: the checkpoint holds no config; pass --config")
    import yaml

    return config_mod.load_dict(yaml.safe_load(text), overrides, source=f"{path} (embedded config)")


def _stage_of(ckpt: dict) -> str:
    return str(ckpt.get("stage", "stage1"))


def expect_stage(ckpt: dict | None, path: str | Path, expected: str, option: str = "--checkpoint") -> None:
    """The one check, and wording, of a checkpoint of another stage than a command needs, before any model is
    built (whose key mismatch would only say that it does not fit). ``ckpt`` None: read the file's head."""
    stage = checkpoint_head(path)[0] if ckpt is None else _stage_of(ckpt)
    if stage != expected:
        raise CheckpointError(f"{option} {path}: this is a {stage} checkpoint; pass a {expected} one")


def restore_model(cfg: Config, path: str | Path, device: torch.device, allow_partial: bool = False,
                  expect: str | None = None) -> RestoredModel:
    """Build the checkpoint's stage model from ``cfg``, load its weights, move it to ``device``, eval mode.
    ``expect``: the stage the caller needs (``--checkpoint`` of another is an error)."""
    ckpt = read_checkpoint(path, map_location="cpu")
    if expect is not None:
        expect_stage(ckpt, path, expect)
    stage = get_stage(_stage_of(ckpt))
    torch.manual_seed(cfg.training.seed)
    model = stage.build_model(cfg)
    report = load_model_state(model, ckpt["model"], allow_partial=allow_partial, source=str(path))
    model.to(device).eval()
    info = {k: ckpt.get(k) for k in ("stage", "epoch", "step_in_epoch", "global_step", "best")}
    return RestoredModel(model, stage, report, info)
