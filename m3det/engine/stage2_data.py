"""Stage-2 training samples from the cache (:mod:`m3det.engine.cache`).

A sample is a current frame of the split and the history a memory bank of ``n = model.stage2.num_frames`` would
hold at it (:meth:`~m3det.engine.cache.Stage2Cache.history`). From the cached frames of that history:

- the trajectories: :func:`~m3det.tracking.assemble.assemble_trajectories` over a
  :class:`~m3det.tracking.records.RecordHistory` of their tracker records -- the function streaming calls on the
  memory bank. Each frame gets the slot the bank gives it (its position in the clip's stream mod n), so the
  tensors stage 2 sees are the streaming ones, slot numbers and point order included;
- the crops: each valid step's reference and candidate cells are looked up in its frame's stored cells
  (:class:`CellTable`); the values are the ones :func:`~m3det.models.m3.crop.crop_trajectories` reads from the
  full maps. A valid step whose cell is not stored means the cache does not belong to this tracking config
  (ValueError); masked entries read zeros, and change no output;
- the history radar points, the targets and, with ``cache.full_maps``, the current F_G. Without it the sample
  carries the current frame through the eval pipeline and the frozen stage 1 computes F_G,t in the forward pass.

No geometric augmentation: stage 1 is frozen, the history crops and records are in each frame's un-augmented
sensor frame, and the current frame is read as streaming reads it, so training and streaming see the same
geometry. The epoch order is still shuffled by the engine's sampler.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Sequence

import torch
from torch.utils.data import Dataset

from m3det.config import Config
from m3det.data.pipeline import Sample, collate, pad_targets
from m3det.engine.cache import CachedFrame, Stage2Cache, cache_pipeline, read_cache_frame
from m3det.engine.frames import LoadedBatch, LoadedItem
from m3det.errors import DataError
from m3det.models.m3.fusion import footprint_cells
from m3det.structures import Batch, HistoryRadar, TrajectoryBatch, TrajectoryCrops
from m3det.tracking.assemble import assemble_trajectories, cat_trajectories
from m3det.tracking.records import RecordHistory

__all__ = ["CellTable", "crops_from_cache", "history_cycle", "shuffle_history", "hide_current_frame",
           "shuffle_generator", "Stage2Sample", "Stage2Batch", "Stage2Dataset", "collate_stage2"]

_HISTORY_FIELDS = TrajectoryBatch._STEP_FIELDS
"""The per-step ``[R, n, ...]`` fields of a trajectory that control (c) hands from one track to another."""


@dataclass(frozen=True)
class CellTable:
    """Stored values of a history's frames at their stored cells, found by (slot, row, col).

    Attributes:
        keys: ``[N]`` int64 ``(slot * H + row) * W + col``, ascending; values: ``[N, ...]`` the values there.
        grid_shape: (H, W) of F_G.
    """

    keys: torch.Tensor
    values: torch.Tensor
    grid_shape: tuple[int, int]

    @classmethod
    def build(cls, cells: Sequence[torch.Tensor], values: Sequence[torch.Tensor], slots: Sequence[int],
              grid_shape: tuple[int, int]) -> "CellTable":
        """From per-frame ``[U_k, 2]`` cells and ``[U_k, ...]`` values of the frames in (distinct) ``slots``."""
        H, W = grid_shape
        keys = torch.cat([(int(k) * H + c[:, 0]) * W + c[:, 1] for k, c in zip(slots, cells)])
        vals = torch.cat(list(values))
        order = torch.argsort(keys)
        return cls(keys[order], vals[order], (int(H), int(W)))

    def lookup(self, slot: torch.Tensor, index: torch.Tensor, need: torch.Tensor, what: str) -> torch.Tensor:
        """Values at ``[*, 2]`` cells of slots ``[*]``: ``[*, ...]``, zeros where not stored.

        Raises:
            ValueError: a cell with ``need`` True (a valid step or candidate) is not stored.
        """
        H, W = self.grid_shape
        shape = index.shape[:-1]
        tail = self.values.shape[1:]
        if self.keys.numel() == 0:
            found = torch.zeros(shape, dtype=torch.bool, device=index.device)
            pos = torch.zeros(shape, dtype=torch.int64, device=index.device)
            vals = self.values.new_zeros((1, *tail))
        else:
            inside = (index[..., 0] >= 0) & (index[..., 0] < H) & (index[..., 1] >= 0) & (index[..., 1] < W)
            q = (slot * H + index[..., 0]) * W + index[..., 1]
            pos = torch.searchsorted(self.keys, q.reshape(-1)).clamp(max=self.keys.numel() - 1).view(shape)
            found = inside & (self.keys[pos] == q)
            vals = self.values
        missing = need & ~found
        if bool(missing.any()):
            at = [int(v) for v in torch.nonzero(missing)[0]]
            raise ValueError(f"the cache holds no {what} for a valid trajectory entry {at} (cell "
                             f"{index[tuple(at)].tolist()}): it was built with other tracking settings; rebuild it")
        mask = found.view(*shape, *([1] * len(tail)))
        return torch.where(mask, vals[pos], vals.new_zeros(()))


def crops_from_cache(traj: TrajectoryBatch, frames: Sequence[CachedFrame], slots: Sequence[int],
                     grid_shape: tuple[int, int], candidates: bool, windows: bool) -> TrajectoryCrops:
    """:class:`TrajectoryCrops` of one sample's trajectories (frame ``frames[k]`` in slot ``slots[k]``) from the
    frames' stored cells: on every valid entry the values the full maps hold there, zeros on masked entries."""
    slot = traj.history_slot  # [R, n]
    g = CellTable.build([f.global_cells for f in frames], [f.global_features for f in frames], slots, grid_shape)
    ref_global = g.lookup(slot, traj.ref_index, traj.ref_valid, "F_G vector")
    cand_global = None
    if candidates:
        need = traj.cand_valid & traj.ref_valid[..., None]
        cand_global = g.lookup(slot[..., None].expand(traj.cand_valid.shape), traj.cand_index, need, "F_G vector")
    ref_window = None
    if windows:
        if any(f.windows is None for f in frames):
            raise ValueError("the cache holds no F_L windows (built without LGA)")
        w = CellTable.build([f.window_cells for f in frames], [f.windows for f in frames], slots, grid_shape)
        ref_window = w.lookup(slot, traj.ref_index, traj.ref_valid, "F_L window")
    return TrajectoryCrops(ref_global=ref_global, cand_global=cand_global, ref_window=ref_window)


def history_cycle(batch_index: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """``[R]`` int64 source trajectory of each trajectory for :func:`shuffle_history`: within each sample a random
    single cycle over its trajectories (no trajectory keeps its own history when the sample has two or more)."""
    src = torch.arange(len(batch_index), dtype=torch.int64, device=batch_index.device)
    for b in torch.unique(batch_index):
        rows = torch.nonzero(batch_index == b).flatten()
        order = rows[torch.randperm(len(rows), generator=generator).to(rows.device)]
        src[order] = torch.roll(order, -1)
    return src


def history_sources(traj: TrajectoryBatch, generator: torch.Generator) -> torch.Tensor | None:
    """``[R]`` the trajectory whose history each trajectory reads under control (c) (:func:`history_cycle`), or None
    when nothing moves (fewer than two trajectories or steps)."""
    if traj.num_trajectories < 2 or traj.num_steps < 2:
        return None
    return history_cycle(traj.batch_index, generator)


def shuffle_history(traj: TrajectoryBatch, crops: TrajectoryCrops, generator: torch.Generator
                    ) -> tuple[TrajectoryBatch, TrajectoryCrops]:
    """Control (c), ``model.stage2.control_shuffle_history``: trajectory ``r`` reads the history steps (all but the
    current step ``n - 1``) of trajectory ``history_sources(...)[r]`` of the same sample -- positions, masks, slots,
    time offsets, step scores and crops -- and keeps its own current step, current box, cell, score and id."""
    src = history_sources(traj, generator)
    if src is None:
        return traj, crops

    def mix(x: torch.Tensor | None) -> torch.Tensor | None:
        if x is None:
            return None
        out = x.clone()
        out[:, :-1] = x[src, :-1]
        return out

    traj = replace(traj, **{k: mix(getattr(traj, k)) for k in _HISTORY_FIELDS})
    crops = TrajectoryCrops(ref_global=mix(crops.ref_global), cand_global=mix(crops.cand_global),
                            ref_window=mix(crops.ref_window))
    return traj, crops


def hide_current_frame(current: torch.Tensor, traj: TrajectoryBatch, crops: TrajectoryCrops, grid,
                       probability: float, generator: torch.Generator | None = None
                       ) -> tuple[torch.Tensor, TrajectoryBatch, TrajectoryCrops, torch.Tensor]:
    """``model.stage2.train_current_dropout`` (training only): each trajectory whose current step is valid is, with
    ``probability``, made to look like a frame in which stage 1 saw nothing of it: F_G,t ``[B, C, H, W]`` is zeroed
    on the cells of its current box (the footprint the fusion writes), its current step's crops read zeros and its
    current step score (``TrajectoryBatch.step_score``, where present) is 0, as a coasting track's nearly is.

    On the frames stage 1 was trained on it misses objects far less often than on new ones (docs/BENCHMARKS.md),
    so without this stage 2 rarely sees a track whose history has to carry the current frame.

    Returns:
        the new F_G,t (a copy), the new trajectories and crops, and ``[R]`` bool: the hidden trajectories.
    """
    R = traj.num_trajectories
    hidden = torch.rand(R, generator=generator, device=current.device if generator is None else "cpu")
    hidden = (hidden.to(current.device) < probability) & traj.ref_valid[:, -1]
    if not bool(hidden.any()):
        return current, traj, crops, hidden
    idx = torch.nonzero(hidden).squeeze(1)
    track, row, col = footprint_cells(traj.current_box[idx], traj.current_index[idx], grid, True)
    current = current.clone()
    current[traj.batch_index[idx][track], :, row, col] = 0

    def blank(x: torch.Tensor | None) -> torch.Tensor | None:
        if x is None:
            return None
        out = x.clone()
        out[idx, -1] = 0
        return out

    crops = TrajectoryCrops(ref_global=blank(crops.ref_global), cand_global=blank(crops.cand_global),
                            ref_window=blank(crops.ref_window))
    return current, replace(traj, step_score=blank(traj.step_score)), crops, hidden


def shuffle_generator(*keys: int | str) -> torch.Generator:
    """A generator seeded from ``keys`` only (the control's permutation does not depend on the process)."""
    import zlib

    return torch.Generator().manual_seed(zlib.crc32(repr(keys).encode()))


@dataclass
class Stage2Sample:
    """One current frame with its history (see :class:`Stage2Batch` for the fields' meaning)."""

    frame_id: str
    traj: TrajectoryBatch
    crops: TrajectoryCrops
    points: torch.Tensor
    point_slot: torch.Tensor
    num_slots: int
    point_features: tuple[str, ...]
    gt_boxes: torch.Tensor
    gt_labels: torch.Tensor
    current_global: torch.Tensor | None = None
    frame_sample: Sample | None = None


@dataclass
class Stage2Batch:
    """B current frames for stage 2, with their histories from the cache.

    Attributes:
        traj: the trajectories of all samples (``batch_index`` = sample, ``history_slot`` < S = n).
        crops: their history crops.
        radar: the history frames' radar points (``point_frame`` = ``b * S + slot``).
        gt_boxes: ``[B, M, 7]``, gt_labels ``[B, M]`` (-1 padded), gt_valid ``[B, M]``: targets of the current frames.
        current_global: ``[B, C, H, W]`` the stored F_G,t (``cache.full_maps``), or None.
        frames: the current frames through the eval pipeline (stage 1 recomputes F_G,t from them), or None.
        frame_ids: the current frames.
    """

    traj: TrajectoryBatch
    crops: TrajectoryCrops
    radar: HistoryRadar
    gt_boxes: torch.Tensor
    gt_labels: torch.Tensor
    gt_valid: torch.Tensor
    frame_ids: list[str]
    current_global: torch.Tensor | None = None
    frames: Batch | None = None

    @property
    def batch_size(self) -> int:
        return len(self.frame_ids)

    def to(self, device: torch.device | str) -> "Stage2Batch":
        return replace(self, traj=self.traj.to(device), crops=self.crops.to(device), radar=self.radar.to(device),
                       gt_boxes=self.gt_boxes.to(device), gt_labels=self.gt_labels.to(device),
                       gt_valid=self.gt_valid.to(device),
                       current_global=None if self.current_global is None else self.current_global.to(device),
                       frames=None if self.frames is None else self.frames.to(device))


class Stage2Dataset(Dataset):
    """The training frames of a split with their cached histories.

    Args:
        cache: the stage-2 cache (checked against ``cfg``).
        frame_ids: the current frames (every one must be cached).
        cfg: the training config (``model.stage2``, ``tracking``).
        ds: the dataset reader; read only when the cache has no full maps (the current frame for stage 1).
    Raises:
        ConfigError: the cache was built with other data / stage-1 / tracking settings.
        DataError: a frame of ``frame_ids`` is not in the cache.
    """

    def __init__(self, cache: Stage2Cache, frame_ids: Sequence[str], cfg: Config, ds=None):
        cache.check_compatible(cfg)
        missing = [f for f in frame_ids if f not in cache]
        if missing:
            raise DataError(cache.root, f"{len(missing)} training frame(s) are not in the cache (first {missing[0]}); "
                                        "build it for this split (m3det cache --split)")
        if not cache.full_maps and ds is None:
            raise ValueError("a cache without full maps needs the dataset to recompute the current F_G")
        self.cache, self.cfg, self.ds = cache, cfg, ds
        self.frame_ids = list(frame_ids)
        s2 = cfg.model.stage2
        self.num_frames = s2.num_frames
        self.shuffle_history = s2.control_shuffle_history
        self.candidates = s2.use_goa and s2.multi_hypothesis
        self.windows = s2.use_lga
        _, H, W = cache.manifest["global_shape"]
        self.grid_shape = (int(H), int(W))
        # Without full maps the current F_G is recomputed from the frame as the cache's builder saw it (its camera
        # and point dropouts: the cache's own settings, whatever the training config says of them).
        self.frame_cfg = cfg.model_copy(update={"cache": cache.config.cache})
        self.pipeline = None if cache.full_maps else cache_pipeline(self.frame_cfg)
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.frame_ids)

    def set_epoch(self, epoch: int) -> None:
        """The engine's per-epoch hook (the samples are not augmented; only control (c)'s permutation reads it)."""
        self.epoch = epoch

    def sample(self, index: int) -> Stage2Sample:
        fid = self.frame_ids[index]
        frames = [self.cache.load(f) for f in self.cache.history(fid, self.num_frames)]
        cur = frames[-1]
        if cur.gt_boxes is None:
            raise DataError(self.cache.root, f"frame {fid} has no labels to train stage 2 on")
        slots = [f.position % self.num_frames for f in frames]  # the memory bank's ring slots
        traj = assemble_trajectories(RecordHistory(tuple(f.tracks for f in frames), slots), self.cfg.tracking,
                                     self.num_frames)
        crops = crops_from_cache(traj, frames, slots, self.grid_shape, self.candidates, self.windows)
        if self.shuffle_history:
            traj, crops = shuffle_history(traj, crops, shuffle_generator(self.cfg.training.seed, self.epoch, fid))
        points = torch.cat([f.points for f in frames])
        point_slot = torch.cat([torch.full((len(f.points),), k, dtype=torch.int64) for k, f in zip(slots, frames)])
        frame_sample = None
        if self.pipeline is not None:
            frame_sample = self.pipeline(read_cache_frame(self.ds, fid, self.frame_cfg).replace(labels=None))
        features = tuple(self.cache.manifest["point_features"])
        return Stage2Sample(fid, traj, crops, points, point_slot, self.num_frames, features, cur.gt_boxes,
                            cur.gt_labels, cur.global_bev, frame_sample)

    def __getitem__(self, index: int) -> LoadedItem:
        fid = self.frame_ids[index]
        try:
            return LoadedItem(index, fid, sample=self.sample(index))
        except DataError as exc:  # returned, not raised: the engine's on_error policy decides
            return LoadedItem(index, fid, error=(exc.path, exc.problem))

    @staticmethod
    def collate_items(items: list[LoadedItem]) -> LoadedBatch:
        """The DataLoader's collate function for this dataset (:func:`m3det.engine.frames.make_loader` uses it)."""
        return collate_stage2(items)


def collate_stage2(items: list[LoadedItem]) -> LoadedBatch:
    """Batch the good samples (:class:`Stage2Batch`); keep the errors of the others."""
    good = [it for it in items if it.sample is not None]
    errors = [(it.frame_id, *it.error) for it in items if it.sample is None]
    if not good:
        return LoadedBatch(None, [], errors)
    samples: list[Stage2Sample] = [it.sample for it in good]
    B, S = len(samples), samples[0].num_slots
    traj = cat_trajectories([replace(s.traj, batch_index=torch.full_like(s.traj.batch_index, b))
                             for b, s in enumerate(samples)])

    def cat(name):
        parts = [getattr(s.crops, name) for s in samples]
        return None if parts[0] is None else torch.cat(parts)

    crops = TrajectoryCrops(ref_global=cat("ref_global"), cand_global=cat("cand_global"), ref_window=cat("ref_window"))
    radar = HistoryRadar(points=torch.cat([s.points for s in samples]),
                         point_frame=torch.cat([b * S + s.point_slot for b, s in enumerate(samples)]),
                         batch_size=B, num_slots=S, point_features=samples[0].point_features)
    gt_boxes, gt_labels, gt_valid = pad_targets([s.gt_boxes for s in samples], [s.gt_labels for s in samples])
    current = None
    if samples[0].current_global is not None:
        current = torch.stack([s.current_global for s in samples])
    frames = None
    if samples[0].frame_sample is not None:
        frames = collate([s.frame_sample for s in samples])
    batch = Stage2Batch(traj=traj, crops=crops, radar=radar, gt_boxes=gt_boxes, gt_labels=gt_labels,
                        gt_valid=gt_valid, frame_ids=[s.frame_id for s in samples], current_global=current,
                        frames=frames)
    return LoadedBatch(batch, [s.frame_id for s in samples], errors)
