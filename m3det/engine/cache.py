"""The stage-2 cache: stage 1 and the tracker run once over a split, clip by clip; stage 2 trains from what it keeps.

Stage-2 training must not run stage 1 on the history frames (DESIGN §1, invariant 1). ``m3det cache`` runs the
frozen stage 1 over every frame of the split in clip order, tracks each clip with the streaming
:class:`~m3det.engine.stream.ClipTracker` (the same clip starts as streaming:
:func:`~m3det.engine.stream.starts_new_clip`) and stores, per frame, what stage 2 reads of it as history:

- the tracker's record (:class:`~m3det.tracking.records.FrameTracks`), from which training assembles the
  trajectories with the one :func:`~m3det.tracking.assemble.assemble_trajectories` path;
- F_G at every cell any trajectory can read in this frame (each track's reference cell and its candidate cells
  inside the grid, each cell once) and the ``2K x 2K`` F_L window around each reference cell: the values
  :func:`~m3det.models.m3.crop.crop_trajectories` would read from the full maps (the same gather functions);
- the radar points as the eval pipeline gives them (stage 2's radar-aware encoder), stage 1's detections with
  their ``I_BEV``, the frame's training targets (un-augmented), its pose and time;
- with ``cache.full_maps`` the dense F_G of the frame (the current-frame input of stage 2); without, stage-2
  training recomputes it with the frozen stage 1 from the frame itself (one stage-1 call for the current frame).

Layout::

    CACHE/manifest.json     format, config, source checkpoint, shapes, dtype, every frame in stream order with its
                            clip segment and position (written last: a cache without it is incomplete)
    CACHE/stage1.pt         the stage-1 weights that made the cache (stage-2 training freezes exactly these)
    CACHE/frames/<id>.pt    one torch file per frame (tensors, strings and numbers only: read with weights_only)

Under ``torchrun`` the clips are shared out over the ranks (a clip is never split: the tracker runs through it in
order); each rank writes its frames and rank 0 the manifest. Every clip gets a fresh tracker (track ids count from
0 in each clip) and stage 1 runs on batches of ``training.eval_batch_size`` frames of one clip, so no file depends
on the number of ranks. (Streaming runs stage 1 on one frame at a time; with an eval batch of 1 the cache holds
its values bit for bit, larger batches may differ in the last bits.) Features are stored as ``cache.dtype`` and read
back as float32.
"""

from __future__ import annotations

import json
import shutil
import time
import zlib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
import yaml
from tqdm import tqdm

from m3det import config as config_mod
from m3det.config import CacheConfig, Config
from m3det.data.pipeline import Pipeline, Sample, collate
from m3det.engine import distributed as D
from m3det.engine.checkpoint import read_checkpoint, save_checkpoint
from m3det.engine.frames import SkipLog
from m3det.engine.stream import ClipTracker, black_image_if_missing, stream_order, without_targets
from m3det.errors import ConfigError, DataError
from m3det.geometry.boxes import points_in_boxes_mask
from m3det.io import atomic_open, atomic_write_json
from m3det.models.m3.crop import gather_cells, gather_patches, window_origin
from m3det.structures import Detections, Frame
from m3det.tracking.records import FrameTracks

__all__ = ["CACHE_FORMAT", "CACHE_VERSION", "CachedFrame", "CacheSummary", "frame_cells", "build_cache",
           "run_cache", "Stage2Cache", "shard_clips"]

CACHE_FORMAT = "m3det-stage2-cache"
CACHE_VERSION = 1
MANIFEST = "manifest.json"
STAGE1_FILE = "stage1.pt"
FRAMES_DIR = "frames"
DTYPES = {"float16": torch.float16, "float32": torch.float32}
IGNORED_DATA_KEYS = ("root", "on_error")
"""Data settings that do not change what the cache holds."""

TrackerInput = Callable[[Frame, Detections], Detections]
"""What the tracker is given for a frame: stage 1's detections by default."""


# ---------------------------------------------------------------------------------------------- a frame
@dataclass
class CachedFrame:
    """One frame of the cache (tensors on the CPU; features as float32).

    Attributes:
        frame_id, clip: the frame and its dataset clip; segment: its stream (``<clip>#<k>``: a clip restarts where
            the time-gap rule says so); position: its place in the segment (0 = the segment's first frame).
        time: seconds; pose: ``[4, 4]`` T_world_sensor or None.
        tracks: the tracker's record of the frame.
        points: ``[P, F]`` float32 radar points (the eval pipeline's, columns ``data.used_features``).
        detections: stage 1's decoded detections (``bev_index`` = I_BEV, ``batch_index`` 0).
        global_cells: ``[U, 2]`` int64 F_G cells (row, col), sorted, distinct; global_features: ``[U, C]`` F_G there.
        window_cells: ``[V, 2]`` int64 reference cells, sorted, distinct; windows: ``[V, C_l, 2K, 2K]`` F_L around
            them, or None (no LGA when cached).
        global_bev: ``[C, H, W]`` dense F_G (``cache.full_maps``) or None.
        gt_boxes: ``[M, 7]`` float32 targets (radar frame, training classes) and gt_labels ``[M]`` int64, or None
            for a frame without labels.
    """

    frame_id: str
    clip: str
    segment: str
    position: int
    time: float
    tracks: FrameTracks
    points: torch.Tensor
    detections: Detections
    global_cells: torch.Tensor
    global_features: torch.Tensor
    window_cells: torch.Tensor
    windows: torch.Tensor | None = None
    global_bev: torch.Tensor | None = None
    gt_boxes: torch.Tensor | None = None
    gt_labels: torch.Tensor | None = None
    pose: np.ndarray | None = None

    def to_dict(self, dtype: torch.dtype) -> dict:
        """A ``torch.save``-able dict (features cast to ``dtype``)."""
        d = self.detections
        out = {"frame_id": self.frame_id, "clip": self.clip, "segment": self.segment, "position": self.position,
               "time": self.time, "points": self.points, "det_boxes": d.boxes, "det_scores": d.scores,
               "det_labels": d.labels, "det_bev_index": d.bev_index, "global_cells": self.global_cells,
               "global_features": self.global_features.to(dtype), "window_cells": self.window_cells}
        out.update({f"tracks.{k}": torch.from_numpy(np.asarray(v)) for k, v in self.tracks.to_arrays().items()})
        optional = {"windows": self.windows, "global_bev": self.global_bev}
        out.update({k: v.to(dtype) for k, v in optional.items() if v is not None})
        if self.gt_boxes is not None:
            out["gt_boxes"], out["gt_labels"] = self.gt_boxes, self.gt_labels
        if self.pose is not None:
            out["pose"] = torch.from_numpy(np.asarray(self.pose, dtype=np.float64))
        return out

    @classmethod
    def from_dict(cls, d: dict) -> "CachedFrame":
        tracks = FrameTracks.from_arrays({k[len("tracks."):]: v.numpy() for k, v in d.items()
                                          if k.startswith("tracks.")})
        n = len(d["det_scores"])
        dets = Detections(d["det_boxes"], d["det_scores"], d["det_labels"], d["det_bev_index"],
                          torch.zeros(n, dtype=torch.int64))

        def f32(k):
            return None if k not in d else d[k].float()

        pose = d["pose"].numpy() if "pose" in d else None
        return cls(frame_id=d["frame_id"], clip=d["clip"], segment=d["segment"], position=int(d["position"]),
                   time=float(d["time"]), tracks=tracks, points=d["points"], detections=dets,
                   global_cells=d["global_cells"], global_features=f32("global_features"),
                   window_cells=d["window_cells"], windows=f32("windows"), global_bev=f32("global_bev"),
                   gt_boxes=d.get("gt_boxes"), gt_labels=d.get("gt_labels"), pose=pose)


def frame_cells(tracks: FrameTracks) -> tuple[np.ndarray, np.ndarray]:
    """The cells trajectory assembly can read in a frame, from its record alone.

    Returns:
        ``(global [U, 2], window [V, 2])`` int64, sorted by (row, col) and distinct: every reference and candidate
        cell inside the grid (F_G vectors), every reference cell inside the grid (F_L windows).
    """
    refs = tracks.ref_index[tracks.ref_in_grid]
    cands = tracks.cand_index[tracks.cand_mask & tracks.cand_in_grid]
    both = np.concatenate([refs.reshape(-1, 2), cands.reshape(-1, 2)])
    glob = np.unique(both, axis=0) if len(both) else np.zeros((0, 2), dtype=np.int64)
    win = np.unique(refs, axis=0) if len(refs) else np.zeros((0, 2), dtype=np.int64)
    return glob.astype(np.int64), win.astype(np.int64)


def crop_frame(global_bev: torch.Tensor, local_bev: torch.Tensor | None, tracks: FrameTracks,
               crop_expansion: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """``(global_cells, global_features [U, C], window_cells, windows [V, C_l, 2K, 2K] or None)`` of one frame's
    ``[C, H, W]`` F_G and ``[C_l, 2H, 2W]`` F_L, read with the crop path's own gather functions."""
    g_np, w_np = frame_cells(tracks)
    dev = global_bev.device
    g_cells, w_cells = torch.from_numpy(g_np).to(dev), torch.from_numpy(w_np).to(dev)
    zero = torch.zeros((), dtype=torch.int64, device=dev)
    feats = gather_cells(global_bev[None, None], zero, zero, g_cells)
    windows = None
    if local_bev is not None:
        r0, c0 = window_origin(w_cells, crop_expansion)
        windows = gather_patches(local_bev[None, None], zero, zero, r0, c0, 2 * crop_expansion)
    cpu = (lambda t: None if t is None else t.detach().cpu())
    return cpu(g_cells), cpu(feats), cpu(w_cells), cpu(windows)


# --------------------------------------------------------------------------------------------- building
@dataclass
class CacheSummary:
    """What a build wrote (rank 0's view of the whole cache)."""

    root: Path
    frames: int
    clips: int
    segments: int
    bytes: int
    seconds: float
    world_size: int
    full_maps: bool
    dtype: str
    tracks_per_frame: float
    skipped: SkipLog = field(default_factory=SkipLog)
    is_main: bool = True
    """Whether this process is rank 0 (the one that reports)."""

    @property
    def bytes_per_frame(self) -> float:
        return self.bytes / self.frames if self.frames else 0.0


def shard_clips(clips: list[tuple[str, list[str]]], world_size: int) -> list[list[tuple[str, list[str]]]]:
    """Whole clips per rank, balanced by frame count (largest first onto the least-loaded rank; ties: lower
    rank), each rank's clips kept in stream order."""
    loads = [0] * world_size
    owner: dict[int, int] = {}
    for i in sorted(range(len(clips)), key=lambda i: (-len(clips[i][1]), i)):
        r = min(range(world_size), key=lambda r: (loads[r], r))
        owner[i] = r
        loads[r] += len(clips[i][1])
    return [[c for i, c in enumerate(clips) if owner[i] == r] for r in range(world_size)]


def cache_pipeline_config(cfg: Config) -> Config:
    """The config of the pipeline the cache's frames go through: ``cfg`` with ``cache.camera_dropout`` (and its
    seed) as the pipeline's camera dropout.

    Raises:
        ConfigError: if ``data.camera_dropout`` is set too (two rules for the same frames; the cached records and
            the run's validation would disagree on which frames lose the camera).
    """
    c = cfg.cache
    if c.camera_dropout <= 0:
        return cfg
    if cfg.data.camera_dropout > 0:
        raise ConfigError(f"cache.camera_dropout ({c.camera_dropout}) and data.camera_dropout "
                          f"({cfg.data.camera_dropout}) are both set: set one (cache.* blacks out stage-2 training "
                          f"frames, data.* tests an evaluation)")
    data = cfg.data.model_copy(update={"camera_dropout": c.camera_dropout,
                                       "camera_dropout_seed": c.camera_dropout_seed})
    return cfg.model_copy(update={"data": data})


def _hash_unit(*keys) -> float:
    """A draw in [0, 1) fixed by ``keys``: the same on every rebuild and machine. The CRC32 of the keys seeds a
    generator rather than being the draw itself: CRC32 is affine over GF(2), so raw values of keys that differ in
    the same places (two objects, two runs) would be correlated."""
    return float(np.random.default_rng(zlib.crc32("/".join(str(k) for k in keys).encode())).random())


def hidden_objects(frame: Frame, cache_cfg: CacheConfig) -> np.ndarray:
    """``[N]`` bool: the labelled objects of ``frame`` whose radar returns ``cache.object_radar_dropout`` removes.

    Object ``o`` (track id ``k``) is hidden in run ``(index + phase_k) // L`` of its clip (``L`` =
    ``object_radar_dropout_frames``, ``phase_k`` a hash of the track id in [0, L)) when a hash of (seed, clip, k,
    run) is below the fraction, so it vanishes for L consecutive frames at a time. Objects without a track id
    (-1) share the key -1."""
    p, labels = cache_cfg.object_radar_dropout, frame.labels
    if p <= 0 or labels is None or len(labels) == 0:
        return np.zeros(0 if labels is None else len(labels), dtype=bool)
    L, seed = cache_cfg.object_radar_dropout_frames, cache_cfg.camera_dropout_seed
    ids = labels.track_ids
    out = np.zeros(len(ids), dtype=bool)
    for i, k in enumerate(ids.tolist()):
        phase = int(_hash_unit("phase", seed, frame.clip, k) * L) if k >= 0 else 0
        out[i] = _hash_unit(seed, frame.clip, k, (frame.index + phase) // L) < p
    return out


def drop_points(frame: Frame, cache_cfg: CacheConfig) -> Frame:
    """``frame`` without the radar points ``cache.point_dropout`` drops (each with that probability; the draw is
    seeded by ``cache.camera_dropout_seed``, the clip and the frame id, so a rebuild drops the same points) and
    without those inside the boxes of the objects ``cache.object_radar_dropout`` hides (:func:`hidden_objects`)."""
    keep = np.ones(len(frame.points), dtype=bool)
    p = cache_cfg.point_dropout
    if p > 0:
        seed = zlib.crc32(f"{cache_cfg.camera_dropout_seed}/{frame.clip}/{frame.frame_id}".encode())
        keep &= np.random.default_rng(seed).random(len(frame.points)) >= p
    hidden = hidden_objects(frame, cache_cfg)
    if hidden.any():
        inside = points_in_boxes_mask(frame.points[:, :3], frame.labels.boxes[hidden],
                                      cache_cfg.object_radar_dropout_margin)
        keep &= ~inside.any(axis=0)
    return frame if keep.all() else frame.replace(points=frame.points[keep])


def cache_pipeline(cfg: Config) -> Pipeline:
    """The evaluation pipeline the cache's frames go through (with ``cache.camera_dropout``); the builder and,
    without full maps, stage-2 training (recomputing F_G,t) both use it on :func:`read_cache_frame`'s frames."""
    return Pipeline(cache_pipeline_config(cfg), train=False)


def read_cache_frame(ds, frame_id: str, cfg: Config) -> Frame:
    """A frame as the cache builder gives it to stage 1 and the tracker: a black image where the camera branch
    needs one it lacks, and the radar points ``cache.point_dropout`` keeps (the image dropout is the pipeline's,
    :func:`cache_pipeline_config`)."""
    return drop_points(black_image_if_missing(ds.read(frame_id), cfg), cfg.cache)


class _Builder:
    """One rank's share of a build."""

    def __init__(self, stage1: torch.nn.Module, ds, cfg: Config, root: Path, device: torch.device,
                 tracker_input: TrackerInput | None, progress: bool, rank: int):
        self.stage1, self.ds, self.cfg, self.root, self.device = stage1, ds, cfg, root, device
        self.tracker_input = tracker_input
        self.progress, self.rank = progress, rank
        self.pipeline = cache_pipeline(cfg)
        self.dtype = DTYPES[cfg.cache.dtype]
        s2 = cfg.model.stage2
        self.windows = s2.use_lga
        self.K = s2.crop_expansion
        self.skip = SkipLog(cfg.data.on_error)
        self.entries: list[dict] = []

    def _load(self, fids: Sequence[str]) -> list[tuple[Frame, Sample]]:
        good = []
        for fid in fids:
            try:
                frame = read_cache_frame(self.ds, fid, self.cfg)
                good.append((frame, self.pipeline(frame)))
            except DataError as exc:
                self.skip.handle([(fid, exc.path, exc.problem)])
        return good

    @torch.no_grad()
    def run(self, clips: list[tuple[str, list[str]]]) -> None:
        chunk = self.cfg.training.eval_batch_size
        total = sum(len(f) for _, f in clips)
        bar = tqdm(total=total, desc=f"cache rank {self.rank}" if self.rank else "cache", disable=not self.progress,
                   dynamic_ncols=True)
        segment, position = "", -1
        for clip, fids in clips:
            # a tracker per clip: track ids count from 0 in every clip, so no file depends on the sharding
            tracker = ClipTracker(self.cfg)
            part = -1
            # batches never span clips, so every sharding batches a frame with the same neighbours
            for start in range(0, len(fids), chunk):
                loaded = self._load(fids[start:start + chunk])
                bar.update(min(chunk, len(fids) - start))
                if not loaded:
                    continue
                samples = [replace(s, gt_boxes=None, gt_labels=None) for _, s in loaded]
                batch = collate(samples).to(self.device)
                out = self.stage1(without_targets(batch), decode=True)
                for b, (frame, sample) in enumerate(loaded):
                    dets = out.detections.for_sample(b)
                    dets = Detections(dets.boxes, dets.scores, dets.labels, dets.bev_index,
                                      torch.zeros_like(dets.batch_index))
                    if tracker.begins_clip(frame):
                        part += 1
                        segment, position = f"{clip}#{part}", -1
                    position += 1
                    feed = dets if self.tracker_input is None else self.tracker_input(frame, dets)
                    tracks = tracker.step(frame, feed)
                    self._write(frame, sample, batch.points[batch.point_batch == b], dets, out.global_bev[b],
                                out.local_bev[b], tracks, segment, position)
        bar.close()

    def _write(self, frame: Frame, sample: Sample, points, dets: Detections, global_bev, local_bev,
               tracks: FrameTracks, segment: str, position: int) -> None:
        g_cells, g_feats, w_cells, windows = crop_frame(global_bev, local_bev if self.windows else None, tracks,
                                                        self.K)
        cpu = Detections(*(t.detach().cpu() for t in (dets.boxes, dets.scores, dets.labels, dets.bev_index,
                                                        dets.batch_index)))
        rec = CachedFrame(frame_id=frame.frame_id, clip=frame.clip, segment=segment, position=position,
                          time=float(frame.time), tracks=tracks, points=points.detach().cpu(), detections=cpu,
                          global_cells=g_cells, global_features=g_feats, window_cells=w_cells, windows=windows,
                          global_bev=global_bev.detach().cpu() if self.cfg.cache.full_maps else None,
                          gt_boxes=sample.gt_boxes, gt_labels=sample.gt_labels, pose=frame.pose)
        path = self.root / FRAMES_DIR / f"{frame.frame_id}.pt"
        with atomic_open(path, "wb") as fh:
            torch.save(rec.to_dict(self.dtype), fh)
        self.entries.append({"frame_id": frame.frame_id, "clip": frame.clip, "segment": segment,
                             "position": position, "time": float(frame.time), "bytes": path.stat().st_size,
                             "labelled": sample.gt_boxes is not None, "tracks": len(tracks),
                             "cells": int(len(g_cells))})


def build_cache(stage1: torch.nn.Module, ds, frame_ids: Sequence[str], cfg: Config, out_dir: str | Path,
                device: torch.device, ctx: D.DistContext | None = None, progress: bool = True,
                source: str | None = None, split: str | None = None, overwrite: bool = False,
                tracker_input: TrackerInput | None = None) -> CacheSummary:
    """Build the cache of ``frame_ids`` with the (frozen) ``stage1`` into ``out_dir``.

    Args:
        ctx: the process group (None: one process); clips are shared out by :func:`shard_clips`.
        source: the stage-1 checkpoint's path (recorded); split: the split's name (recorded; training checks it).
        overwrite: replace a finished cache in ``out_dir``.
        tracker_input: what the tracker is given per frame (default: stage 1's detections). The cache
            benchmark feeds the labels here to size a cache at the dataset's object count.
    Raises:
        ConfigError: ``out_dir`` holds a finished cache and not ``overwrite``.
    """
    ctx = ctx or D.DistContext(0, 1, 0, device, None)
    root = Path(out_dir)
    t0 = time.perf_counter()
    cache_pipeline_config(cfg)  # a refused dropout setting: before anything is written
    if ctx.is_main:
        if (root / MANIFEST).is_file() and not overwrite:
            raise ConfigError(f"--out {root}: already holds a stage-2 cache; choose another folder or --overwrite")
        (root / MANIFEST).unlink(missing_ok=True)
        if (root / FRAMES_DIR).is_dir():
            shutil.rmtree(root / FRAMES_DIR)
        (root / FRAMES_DIR).mkdir(parents=True)
    D.barrier(ctx)
    stage1.eval()
    clips = stream_order(ds, frame_ids)
    builder = _Builder(stage1, ds, cfg, root, device, tracker_input, progress and ctx.is_main, ctx.rank)
    builder.run(shard_clips(clips, ctx.world_size)[ctx.rank])
    parts = D.all_gather_objects((builder.entries, builder.skip), ctx)
    skip = SkipLog(cfg.data.on_error)
    entries: dict[str, dict] = {}
    for ents, s in parts:
        skip.merge(s)
        entries.update({e["frame_id"]: e for e in ents})
    ordered = [entries[f] for _, fids in clips for f in fids if f in entries]
    seconds = time.perf_counter() - t0
    summary = CacheSummary(root=root, frames=len(ordered), clips=len({e["clip"] for e in ordered}),
                           segments=len({e["segment"] for e in ordered}), bytes=sum(e["bytes"] for e in ordered),
                           seconds=seconds, world_size=ctx.world_size, full_maps=cfg.cache.full_maps,
                           dtype=cfg.cache.dtype,
                           tracks_per_frame=float(np.mean([e["tracks"] for e in ordered])) if ordered else 0.0,
                           skipped=skip, is_main=ctx.is_main)
    if ctx.is_main:
        if not ordered:
            raise DataError(ds.root, f"none of the {len(frame_ids)} frames could be cached")
        save_checkpoint(root / STAGE1_FILE, {"stage": "stage1", "model": stage1.state_dict(),
                                             "config": config_mod.dump(cfg), "source": str(source)})
        spec = stage1.spec
        atomic_write_json(root / MANIFEST, {
            "format": CACHE_FORMAT, "version": CACHE_VERSION, "config": config_mod.dump(cfg),
            "source_checkpoint": None if source is None else str(source), "split": split,
            "requested_frames": len(frame_ids), "world_size": ctx.world_size, "seconds": round(seconds, 3),
            "full_maps": cfg.cache.full_maps, "dtype": cfg.cache.dtype,
            "global_shape": list(spec.global_shape), "local_shape": list(spec.local_shape),
            "crop_expansion": cfg.model.stage2.crop_expansion if cfg.model.stage2.use_lga else None,
            "point_features": list(cfg.data.used_features), "bytes": summary.bytes,
            "skipped": skip.as_dict(), "frames": ordered})
    D.barrier(ctx)
    return summary


def run_cache(cfg: Config, checkpoint: str | Path, data_root: str | Path, out_dir: str | Path,
              split: str | None = None, device: str | None = None, overwrite: bool = False,
              progress: bool = True, allow_partial: bool = False) -> CacheSummary:
    """``m3det cache``: restore the stage-1 checkpoint and cache ``split`` (default ``training.train_split``),
    in one process or as one rank of a ``torchrun`` group."""
    from m3det.data.registry import open_dataset
    from m3det.engine.restore import restore_model

    ctx = D.init_distributed(device)
    clean = False
    try:
        if cfg.training.num_threads:
            torch.set_num_threads(cfg.training.num_threads)
        restored = restore_model(cfg, checkpoint, ctx.device, allow_partial=allow_partial, expect="stage1")
        split = split or cfg.training.train_split
        ds = open_dataset(data_root, cfg, load_images=Pipeline(cfg, train=False).use_camera)
        frame_ids = ds.frame_ids(split, non_empty=True)
        summary = build_cache(restored.model, ds, frame_ids, cfg, out_dir, ctx.device, ctx, progress,
                              source=str(checkpoint), split=split, overwrite=overwrite)
        clean = True
        return summary
    finally:
        D.shutdown(ctx, clean=clean)


# ---------------------------------------------------------------------------------------------- reading
class Stage2Cache:
    """A finished cache, read-only.

    Raises:
        DataError: no manifest (missing or unfinished cache), another format or version.
    """

    def __init__(self, root: str | Path):
        self.root = Path(root)
        path = self.root / MANIFEST
        if not path.is_file():
            raise DataError(self.root, "not a finished stage-2 cache (no manifest.json); build it with m3det cache")
        try:
            m = json.loads(path.read_text())
        except json.JSONDecodeError:
            raise DataError(path, "not valid JSON") from None
        if m.get("format") != CACHE_FORMAT:
            raise DataError(path, f"not an m3det stage-2 cache manifest (format {m.get('format')!r})")
        if m.get("version") != CACHE_VERSION:
            raise DataError(path, f"cache version {m.get('version')}, this m3det reads {CACHE_VERSION}; rebuild it")
        self.manifest = m
        self.entries = {e["frame_id"]: e for e in m["frames"]}
        self._segments: dict[str, list[str]] = {}
        for e in m["frames"]:  # stream order: positions ascend within a segment
            self._segments.setdefault(e["segment"], []).append(e["frame_id"])

    def __len__(self) -> int:
        return len(self.entries)

    def __contains__(self, frame_id: object) -> bool:
        return frame_id in self.entries

    @property
    def frame_ids(self) -> list[str]:
        """The cached frames in stream order."""
        return [e["frame_id"] for e in self.manifest["frames"]]

    @property
    def full_maps(self) -> bool:
        return bool(self.manifest["full_maps"])

    def config_with(self, overrides: Sequence[str] | None = None) -> Config:
        """The config the cache was built with, plus ``--set`` overrides."""
        return config_mod.load_dict(yaml.safe_load(self.manifest["config"]), overrides,
                                    source=f"{self.root / MANIFEST} (the cache's config)")

    @property
    def config(self) -> Config:
        """The config the cache was built with."""
        return self.config_with()

    def history(self, frame_id: str, n: int) -> list[str]:
        """The frames a memory bank of ``n`` holds when ``frame_id`` is current: up to ``n`` of its segment,
        oldest first, ending with it."""
        e = self.entries[frame_id]
        seg = self._segments[e["segment"]]
        p = e["position"]
        return seg[max(0, p - n + 1):p + 1]

    def load(self, frame_id: str) -> CachedFrame:
        path = self.root / FRAMES_DIR / f"{frame_id}.pt"
        if frame_id not in self.entries:
            raise DataError(self.root, f"frame {frame_id} is not in the cache")
        try:
            d = torch.load(path, map_location="cpu", weights_only=True)
            return CachedFrame.from_dict(d)
        except (OSError, RuntimeError, EOFError, KeyError, ValueError) as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise DataError(path, f"unreadable cache frame ({first}); rebuild the cache") from None

    def stage1_state(self) -> dict:
        """The stage-1 weights the cache was made with."""
        return read_checkpoint(self.root / STAGE1_FILE)["model"]

    def check_compatible(self, cfg: Config) -> None:
        """Refuse a training config whose data, stage-1 model or tracking settings differ from the cache's (the
        stored records and crops would not be what streaming makes), or whose stage 2 needs what is not stored.
        Stage-2 settings may differ otherwise (one cache serves every stage-2 ablation)."""
        mine, theirs = cfg.model_dump(mode="json"), self.config.model_dump(mode="json")
        for d in (mine, theirs):
            for k in IGNORED_DATA_KEYS:
                d["data"].pop(k, None)
            d["model"].pop("stage2")
            for output_only in ("continuation", "rescoring"):  # the stored records do not depend on them
                d["tracking"].pop(output_only, None)
        for section in ("data", "model", "tracking"):
            diff = next(iter(config_mod.differences(mine[section], theirs[section], section)), None)
            if diff is not None:
                raise ConfigError(f"{diff}: differs from the config the cache {self.root} was built with; rebuild "
                                  f"the cache (m3det cache) or train with its settings")
        s2 = cfg.model.stage2
        K = self.manifest.get("crop_expansion")
        if s2.use_lga and K != s2.crop_expansion:
            have = "no F_L windows" if K is None else f"F_L windows for crop_expansion {K}"
            raise ConfigError(f"model.stage2.crop_expansion: {s2.crop_expansion}, but the cache {self.root} holds "
                              f"{have}; rebuild it with this setting")
