"""``m3det bench cache``: bytes per frame of the stage-2 cache, with and without the dense F_G maps.

The cache is built twice by :func:`m3det.engine.cache.build_cache` (``cache.full_maps`` false, then true) over the
same frames, and its frame files are measured: their size on disk, and the bytes of each part (history crops,
dense F_G, radar points, the rest: records, detections, targets). The dense map's size is also given from the
shapes alone (C x H x W x the dtype's bytes), which the measurement must equal.

Data: ``--data DIR`` (its ``--split``), or a small synthetic dataset generated into a temporary folder. Stage 1:
``--checkpoint`` (a stage-1 checkpoint), or an untrained stage 1 of the config. An untrained stage 1 detects
nothing, so by default the tracker is then given the frames' labels (``--tracker-input labels``): the crops are
sized at the dataset's object count. With a checkpoint the tracker gets stage 1's detections.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import torch

HELP = "bytes per frame of the stage-2 cache (m3det cache) with and without the dense F_G maps"

CROP_KEYS = ("global_cells", "global_features", "window_cells", "windows")
POINT_KEYS = ("points",)
MAP_KEYS = ("global_bev",)
VOD_TRAIN_FRAMES = 5139
"""Frames of View-of-Delft's training split (the projection in the table)."""


def _size(n: float) -> str:
    """Bytes in kB below a megabyte, else MB (decimal units)."""
    return f"{n / 1e3:.1f} kB" if n < 1e6 else f"{n / 1e6:.2f} MB"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from m3det.cli import add_config_arguments, positive_int

    add_config_arguments(parser, default="synthetic")
    parser.add_argument("--data", metavar="DIR", help="dataset root (default: synthetic frames in a temporary folder)")
    parser.add_argument("--split", default=None, help="split of --data to cache (default: training.train_split)")
    parser.add_argument("--checkpoint", metavar="STAGE1", help="stage-1 checkpoint (default: untrained stage 1)")
    parser.add_argument("--tracker-input", choices=["labels", "stage1"], default=None,
                        help="what the tracker is given (default: labels without --checkpoint, else stage1)")
    parser.add_argument("--frames", type=positive_int, default=6, help="synthetic frames (one clip) when no --data")
    parser.add_argument("--max-frames", type=positive_int, default=None,
                        help="cache at most this many frames of the split")
    parser.add_argument("--device", default="auto", help="auto (GPU when visible), cpu, cuda, ...")


def _labels_as_detections(cfg):
    """A tracker input made of the frame's labels of the training classes (score 1)."""
    from m3det.engine.infer import training_class_labels
    from m3det.structures import Detections

    classes = list(cfg.data.classes)

    def feed(frame, dets):
        gt = training_class_labels(frame, cfg)
        n = 0 if gt is None else len(gt)
        boxes = torch.zeros(0, 7) if gt is None else torch.as_tensor(gt.boxes, dtype=torch.float32)
        labels = torch.tensor([classes.index(str(c)) for c in gt.names] if n else [], dtype=torch.int64)
        z = torch.zeros(n, dtype=torch.int64)
        return Detections(boxes, torch.ones(n), labels, torch.stack([z, z], 1), z)

    return feed


def _part_bytes(path: Path) -> dict[str, int]:
    d = torch.load(path, map_location="cpu", weights_only=True)
    size = {k: v.numel() * v.element_size() for k, v in d.items() if isinstance(v, torch.Tensor)}
    crops = sum(size.get(k, 0) for k in CROP_KEYS)
    maps = sum(size.get(k, 0) for k in MAP_KEYS)
    points = sum(size.get(k, 0) for k in POINT_KEYS)
    return {"crops": crops, "full_map": maps, "points": points, "other": sum(size.values()) - crops - maps - points}


def measure(cfg, stage1, ds, frame_ids, device, tracker_input, out_root: Path) -> list[dict]:
    """Build the cache with ``full_maps`` false and true and measure each; one row per setting."""
    from m3det import config as config_mod
    from m3det.engine.cache import FRAMES_DIR, build_cache

    rows = []
    for full in (False, True):
        c = config_mod.load_dict(cfg.model_dump(mode="json"), [f"cache.full_maps={str(full).lower()}"])
        s = build_cache(stage1, ds, frame_ids, c, out_root / f"full_maps_{full}", device, progress=False,
                        tracker_input=tracker_input)
        files = sorted((s.root / FRAMES_DIR).glob("*.pt"))
        parts = [_part_bytes(p) for p in files]
        mean = {k: float(np.mean([p[k] for p in parts])) for k in parts[0]}
        C, H, W = stage1.spec.global_shape
        itemsize = torch.empty(0, dtype=getattr(torch, c.cache.dtype)).element_size()
        rows.append({"full_maps": full, "dtype": c.cache.dtype, "frames": s.frames,
                     "tracks_per_frame": s.tracks_per_frame, "bytes_per_frame": s.bytes_per_frame,
                     "parts_per_frame": mean, "full_map_from_shape": C * H * W * itemsize if full else 0,
                     "global_shape": [C, H, W], "local_shape": list(stage1.spec.local_shape),
                     "crop_expansion": c.model.stage2.crop_expansion if c.model.stage2.use_lga else None})
    return rows


def table(name: str, rows: list[dict]) -> str:
    lines = [f"stage-2 cache of {name}: F_G {rows[0]['global_shape']}, F_L {rows[0]['local_shape']}, "
             f"K = {rows[0]['crop_expansion']}, {rows[0]['frames']} frames, {rows[0]['tracks_per_frame']:.1f} tracks "
             f"a frame",
             "| full_maps | dtype | file bytes / frame | crops | F_G map (from its shape) | points | other | "
             f"x {VOD_TRAIN_FRAMES} frames |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        p = r["parts_per_frame"]
        lines.append(f"| {str(r['full_maps']).lower()} | {r['dtype']} | {_size(r['bytes_per_frame'])} | "
                     f"{_size(p['crops'])} | {_size(p['full_map'])} ({_size(r['full_map_from_shape'])}) | "
                     f"{_size(p['points'])} | {_size(p['other'])} | "
                     f"{r['bytes_per_frame'] * VOD_TRAIN_FRAMES / 1e9:.2f} GB |")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from m3det.cli import load_config
    from m3det.data.pipeline import Pipeline
    from m3det.data.registry import open_dataset
    from m3det.engine.distributed import resolve_device
    from m3det.io import atomic_write_json
    from m3det.models.baseline import build_detector

    cfg = load_config(args)
    if cfg.training.num_threads:
        torch.set_num_threads(cfg.training.num_threads)
    device = resolve_device(args.device)
    if args.checkpoint:
        from m3det.engine.restore import restore_model

        stage1 = restore_model(cfg, args.checkpoint, device, expect="stage1").model
    else:
        torch.manual_seed(cfg.training.seed)
        stage1 = build_detector(cfg).to(device).eval()
    mode = args.tracker_input or ("stage1" if args.checkpoint else "labels")
    feed = _labels_as_detections(cfg) if mode == "labels" else None
    with tempfile.TemporaryDirectory(prefix="m3det-bench-cache-") as tmp:
        tmp = Path(tmp)
        root = args.data
        if root is None:
            from m3det.data.synthetic.config import SynthConfig
            from m3det.data.synthetic.generate import generate

            root = tmp / "synth"
            generate(SynthConfig(clips=1, frames=max(2, args.frames), seed=cfg.training.seed), root)
        ds = open_dataset(root, cfg, load_images=Pipeline(cfg, train=False).use_camera)
        frame_ids = ds.frame_ids(args.split or cfg.training.train_split, non_empty=True)[:args.max_frames]
        rows = measure(cfg, stage1, ds, frame_ids, device, feed, tmp)
    print(table(cfg.name, rows))
    print(f"(tracker input: {mode}; device {device})")
    if args.json:
        atomic_write_json(args.json, {"config": cfg.name, "tracker_input": mode, "device": str(device),
                                      "rows": rows})
    return 0
