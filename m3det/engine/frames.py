"""Frames of a split as pipeline samples for a DataLoader, with the bad-data policy ``data.on_error``.

A frame that cannot be read or turned into tensors (a corrupt .bin, NaN points, a missing or unreadable image)
raises :class:`~m3det.errors.DataError` naming the file. With ``on_error: raise`` (the default) that error stops
the run; with ``on_error: skip`` the frame is left out of its batch, counted in a :class:`SkipLog` and reported
at the end. A bad frame is never replaced by another one.

Augmentation draws come from a generator seeded by ``(seed, epoch, dataset index)``, so a frame is augmented
the same way whichever process or worker loads it and whether or not the run was resumed.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from m3det.data.dataset import KittiLayoutDataset
from m3det.data.pipeline import Pipeline, Sample, collate
from m3det.errors import DataError
from m3det.structures import Batch, Frame

__all__ = ["LoadedItem", "LoadedBatch", "FrameDataset", "collate_items", "SkipLog", "make_loader", "no_label_file"]


def no_label_file(ds: KittiLayoutDataset, frame_id: str, purpose: str) -> tuple[str, str]:
    """``(path, problem)`` of a frame that has no label file, which it needs ``purpose`` (``"to train on"``)."""
    return str(ds.root), f"frame {frame_id} has no label file (label_2/{frame_id}.txt) {purpose}"


@dataclass
class LoadedItem:
    """One dataset index: its sample, or the one-line error that kept it out."""

    index: int
    frame_id: str
    sample: Sample | None = None
    error: tuple[str | None, str] | None = None
    """``(path, problem)`` of the :class:`DataError` that kept the frame out."""


@dataclass
class LoadedBatch:
    """A collated batch of the good samples (None when all failed) and the errors of the others."""

    batch: Batch | None
    frame_ids: list[str]
    errors: list[tuple[str, str | None, str]]
    """``(frame_id, path, problem)`` of the frames left out."""

    @property
    def size(self) -> int:
        return 0 if self.batch is None else self.batch.batch_size


class FrameDataset(Dataset):
    """``ds.read(frame_id)`` through a :class:`Pipeline`, indexable for a DataLoader.

    Args:
        ds: the dataset reader.
        frame_ids: the split's frames.
        pipeline: the train or eval pipeline.
        seed: seeds the per-frame augmentation generators (with ``epoch`` and the index).
        labels_for: why every frame needs its label file (``"to train on"``): a frame without one is then a bad
            frame (``data.on_error``), never batched with labelled ones. None: the samples carry no targets, so
            frames with and without labels batch together (prediction).
    """

    def __init__(self, ds: KittiLayoutDataset, frame_ids: Sequence[str], pipeline: Pipeline, seed: int,
                 labels_for: str | None = None):
        self.ds = ds
        self.frame_ids = list(frame_ids)
        self.pipeline = pipeline
        self.seed = seed
        self.labels_for = labels_for
        self.epoch = 0
        self.needs_image = pipeline.use_camera

    def __len__(self) -> int:
        return len(self.frame_ids)

    def set_epoch(self, epoch: int) -> None:
        """Choose the augmentation draws of an epoch (set before the epoch's DataLoader iterator is made)."""
        self.epoch = epoch

    def read(self, index: int) -> Frame:
        fid = self.frame_ids[index]
        # prediction reads no labels: no targets, so a frame without labels batches with the others, and a
        # malformed label file does not stop it
        frame = self.ds.read(fid, labels=self.labels_for is not None)
        if self.needs_image and frame.image is None:
            raise DataError(self.ds.root, f"frame {fid} has no image (image_2/{fid}.jpg or .png), "
                                          "but the model's camera branch needs one")
        if frame.labels is None and self.labels_for is not None:
            raise DataError(*no_label_file(self.ds, fid, self.labels_for))
        return frame

    def __getitem__(self, index: int) -> LoadedItem:
        fid = self.frame_ids[index]
        rng = np.random.default_rng([self.seed, self.epoch, index])
        try:
            sample = self.pipeline(self.read(index), rng)
        except DataError as exc:  # returned, not raised: path and problem survive worker processes intact
            return LoadedItem(index, fid, error=(exc.site, exc.problem))
        return LoadedItem(index, fid, sample=sample)


def collate_items(items: list[LoadedItem]) -> LoadedBatch:
    """Collate the good samples; keep the errors of the bad ones."""
    good = [it for it in items if it.sample is not None]
    errors = [(it.frame_id, *it.error) for it in items if it.sample is None]
    batch = collate([it.sample for it in good]) if good else None
    return LoadedBatch(batch, [it.frame_id for it in good], errors)


@dataclass
class SkipLog:
    """Frames left out under ``data.on_error: skip``: how often, and the first message of each."""

    policy: str = "raise"
    counts: dict[str, int] = field(default_factory=dict)
    messages: dict[str, str] = field(default_factory=dict)

    def handle(self, errors: list[tuple[str, str | None, str]]) -> None:
        """Raise the first error (``raise``), or count them all (``skip``)."""
        if not errors:
            return
        if self.policy != "skip":
            _, path, problem = errors[0]
            raise DataError(path, f"{problem} (data.on_error: skip would leave bad frames out)")
        for fid, path, problem in errors:
            self.counts[fid] = self.counts.get(fid, 0) + 1
            self.messages.setdefault(fid, str(DataError(path, problem)))

    def merge(self, other: "SkipLog") -> None:
        for fid, n in other.counts.items():
            self.counts[fid] = self.counts.get(fid, 0) + n
            self.messages.setdefault(fid, other.messages[fid])

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def report(self, limit: int = 5) -> list[str]:
        """Lines for the summary: the count, then up to ``limit`` frames with their message."""
        if not self.counts:
            return []
        lines = [f"skipped {len(self.counts)} bad frame(s), {self.total} time(s) (data.on_error: skip):"]
        for fid in sorted(self.counts)[:limit]:
            lines.append(f"  {fid} x{self.counts[fid]}: {self.messages[fid]}")
        if len(self.counts) > limit:
            lines.append(f"  ... and {len(self.counts) - limit} more")
        return lines

    def as_dict(self) -> dict:
        return {"frames": len(self.counts), "times": self.total,
                "by_frame": {f: {"count": n, "error": self.messages[f]} for f, n in sorted(self.counts.items())}}


def make_loader(dataset: FrameDataset, batch_sampler, num_workers: int, seed: int) -> torch.utils.data.DataLoader:
    """A DataLoader over ``batch_sampler`` with its own generator (so it never draws from torch's global RNG).

    A dataset with its own ``collate_items`` (stage 2's cached samples) is collated by it."""
    g = torch.Generator()
    g.manual_seed(seed)
    return torch.utils.data.DataLoader(dataset, batch_sampler=batch_sampler, num_workers=num_workers,
                                       collate_fn=getattr(dataset, "collate_items", collate_items), generator=g)
