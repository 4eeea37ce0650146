"""Checkpoints: written atomically, loaded strictly.

A checkpoint is one ``torch.save`` file holding the model, optimiser, LR scheduler and AMP scaler states, the
python / numpy / torch RNG states, and the position in training (epoch, batch within the epoch, global step)
with the best validation result so far. It is written to a temporary file beside the target, fsynced and
renamed over it (:func:`m3det.io.atomic_open`), so a kill during a save leaves the previous file intact.

Loading a model state is strict: missing, unexpected or mis-shaped keys are listed in one
:class:`~m3det.errors.CheckpointError`; ``allow_partial=True`` loads what fits and reports what it skipped.
Files are read with ``weights_only=True`` (no arbitrary unpickling), so every value stored is a tensor, a number,
a string or a container of those.
"""

from __future__ import annotations

import pickle
import random
import warnings
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
from torch import nn

from m3det.errors import CheckpointError
from m3det.io import atomic_open

__all__ = ["FORMAT", "VERSION", "LoadReport", "save_checkpoint", "read_checkpoint", "load_model_state",
           "capture_rng", "restore_rng", "remove_stale_temps"]

FORMAT = "m3det-checkpoint"
VERSION = 1
LISTED_KEYS = 8
"""Keys named per category in an error message before '... and N more'."""
SNIFF_BYTES = 512
"""Bytes read to tell what a file that is no checkpoint is instead."""
LFS_POINTER = b"version https://git-lfs.github.com/spec/"


# ----------------------------------------------------------------------------------------------- save
def save_checkpoint(path: str | Path, payload: Mapping[str, Any]) -> Path:
    """Write ``payload`` (plus format and version) to ``path`` atomically."""
    path = Path(path)
    obj = {"format": FORMAT, "version": VERSION, **payload}
    with atomic_open(path, "wb") as fh:
        torch.save(obj, fh)
    return path


def remove_stale_temps(folder: str | Path) -> list[Path]:
    """Delete the temporary files that saves killed mid-write left in ``folder`` (never a finished checkpoint)."""
    folder = Path(folder)
    stale = sorted(folder.glob(".*.pt.*.tmp")) if folder.is_dir() else []
    for p in stale:
        p.unlink(missing_ok=True)
    return stale


def read_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict:
    """The checkpoint's dict.

    Raises:
        CheckpointError: the file is missing, not a torch file, truncated, or not an m3det checkpoint.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    try:
        with warnings.catch_warnings():  # the error below says it; torch would add a second line about jit.load
            warnings.filterwarnings("ignore", message=".*looks like a TorchScript archive")
            obj = torch.load(path, map_location=map_location, weights_only=True)
    # what torch.load raises on bytes that are no (whole) torch.save file: garbage in a pickle stream fails the
    # unpickler's memo and stack look-ups too (KeyError, IndexError); nothing of m3det runs inside the call
    except (pickle.UnpicklingError, RuntimeError, EOFError, OSError, ValueError, KeyError, IndexError) as exc:
        looks = _looks_like(path)
        if looks:
            raise CheckpointError(f"{path}: not an m3det checkpoint: it looks like {looks}") from None
        raise CheckpointError(f"{path}: not a readable checkpoint ({_load_problem(exc)})") from None
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not an m3det checkpoint (no format: {FORMAT!r} entry)")
    if obj.get("version") != VERSION:
        raise CheckpointError(f"{path}: checkpoint version {obj.get('version')}, this m3det reads {VERSION}")
    if not isinstance(obj.get("model"), dict):
        raise CheckpointError(f"{path}: the checkpoint has no model state")
    return obj


def _looks_like(path: Path) -> str | None:
    """What a file torch.load refused is instead, when that is plain from its bytes (else None)."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(SNIFF_BYTES)
    except OSError:
        return None
    if not head:
        return "an empty file"
    if head.startswith(LFS_POINTER):
        return "a Git LFS pointer (git lfs pull fetches the file itself)"
    if zipfile.is_zipfile(path):
        try:
            with zipfile.ZipFile(path) as zf:
                names = zf.namelist()
        except (zipfile.BadZipFile, OSError):
            return None
        # torch.jit.save archives hold the model's code and constants; a torch.save one holds data.pkl alone
        if any(n.split("/")[1:2] == ["code"] or n.endswith("/constants.pkl") for n in names):
            return "a TorchScript export (m3det export); pass the checkpoint it was made from"
        return None
    lead = head.lstrip().lower()
    if lead.startswith((b"<!doctype html", b"<html")):
        return "an HTML page (a web page saved in place of the file)"
    try:
        text = head.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        if exc.start < len(head) - 3:  # binary; else only a character cut at SNIFF_BYTES
            return None
        text = head[:exc.start].decode("utf-8-sig")
    if all(c.isprintable() or c.isspace() for c in text):
        lines = text.strip().splitlines()
        return f"a text file beginning {lines[0][:40]!r}" if lines else "a blank text file"
    return None


def _load_problem(exc: BaseException) -> str:
    """torch.load's reason in one line, without its advice to load with ``weights_only=False`` (which would run
    whatever code the file holds)."""
    msg = str(exc).strip()
    if isinstance(exc, (KeyError, IndexError)):  # their text alone is a bare key or "list index out of range"
        return f"corrupt pickle data: {type(exc).__name__} {msg}"
    if "WeightsUnpickler error:" in msg:
        msg = msg.split("WeightsUnpickler error:", 1)[1].strip()
    return msg.splitlines()[0] if msg else type(exc).__name__


# ----------------------------------------------------------------------------------------------- load
@dataclass
class LoadReport:
    """What :func:`load_model_state` did not load (all empty after a strict load)."""

    missing: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    mismatched: list[str] = field(default_factory=list)
    """``"key: checkpoint [a, b] vs model [c, d]"``."""
    loaded: int = 0

    @property
    def complete(self) -> bool:
        return not (self.missing or self.unexpected or self.mismatched)

    def lines(self) -> list[str]:
        out = []
        for label, keys in (("missing in the checkpoint", self.missing),
                            ("unexpected (not in the model)", self.unexpected),
                            ("shape mismatch", self.mismatched)):
            if keys:
                shown = ", ".join(keys[:LISTED_KEYS])
                more = f", ... and {len(keys) - LISTED_KEYS} more" if len(keys) > LISTED_KEYS else ""
                out.append(f"{len(keys)} {label}: {shown}{more}")
        return out


def load_model_state(model: nn.Module, state: Mapping[str, torch.Tensor], allow_partial: bool = False,
                     source: str = "checkpoint") -> LoadReport:
    """Copy ``state`` into ``model``.

    Raises:
        CheckpointError: (strict) any key missing, unexpected or of another shape, all listed by category.
    """
    own = model.state_dict()
    report = LoadReport()
    report.missing = [k for k in own if k not in state]
    report.unexpected = [k for k in state if k not in own]
    for k, v in state.items():
        if k in own and tuple(v.shape) != tuple(own[k].shape):
            report.mismatched.append(f"{k}: checkpoint {list(v.shape)} vs model {list(own[k].shape)}")
    if not report.complete and not allow_partial:
        raise CheckpointError(f"{source} does not fit the model: " + "; ".join(report.lines())
                              + " (--allow-partial loads the keys that fit)")
    bad = {m.split(":")[0] for m in report.mismatched}
    fitting = {k: v for k, v in state.items() if k in own and k not in bad}
    # Every key left out here was listed in ``report`` above: partial loading is explicit, never silent.
    model.load_state_dict(fitting, strict=False)
    report.loaded = len(fitting)
    return report


# ------------------------------------------------------------------------------------------------ rng
def capture_rng() -> dict:
    """python / numpy / torch (and CUDA) generator states in a ``weights_only``-safe form."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    out = {"python": random.getstate(),
           "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                     "has_gauss": int(has_gauss), "gauss": float(gauss)},
           "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        out["cuda"] = torch.cuda.get_rng_state_all()
    return out


def restore_rng(state: Mapping[str, Any]) -> None:
    """Undo :func:`capture_rng` (CUDA states only when the same number of GPUs is visible)."""
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
    torch.set_rng_state(state["torch"])
    cuda = state.get("cuda")
    if cuda is not None and torch.cuda.is_available() and len(cuda) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(cuda)
