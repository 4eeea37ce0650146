"""``m3det bench speed``: per-frame latency of stage 1 alone, of the whole streaming step, and of the naive re-run.

Three timings per frame of one clip, interleaved in one process (so load on a shared machine hits them alike), with
a fixed torch thread count, medians over the frames after the warm-up:

* ``stage1``: the eval pipeline, collate and stage 1 with decoding and NMS on the frame alone, down to its output
  threshold ``model.head.score_threshold`` (a single-frame detector's whole cost);
* ``stage2``: :meth:`~m3det.engine.stream.M3Detector.step_outputs` on the frame: the pipeline, stage 1 decoded down
  to the tracker's lower ``tracker_score_threshold`` (NMS over the extra low boxes is M3's cost, so it is counted
  here and not in ``stage1``), the tracker, the memory-bank push, trajectory assembly, the crops, stage 2 and its NMS,
  then track continuation and rescoring where the config turns them on;
  :class:`~m3det.engine.timing.PartTimer` splits this step into its parts (``parts_ms``, a second table);
* ``naive``: what the memory bank avoids: the same stage-1 modules run again, batched, on the ``n - 1`` previous
  frames of the window every step for their F_G and F_L (their pipeline samples are kept, so only the network is
  repeated; their detections are the tracker's already, so nothing is decoded), plus the step.

Weights come from a stage-2 checkpoint (``--checkpoint``), or are random: then ``--dets-per-frame K`` raises the
anchor prior so that stage 1 hands K detections a frame to the tracker, a load like a trained model's. Frames come
from ``--data`` (the longest clip of the split) or from a synthetic clip generated in a temporary folder.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Sequence

import torch
from tqdm import tqdm

from m3det.config import Config
from m3det.data.pipeline import Pipeline, collate
from m3det.engine.timing import PartTimer
from m3det.errors import ConfigError
from m3det.structures import Frame

__all__ = ["SpeedResult", "measure_speed", "load_clip_frames", "synthetic_clip", "random_load_overrides",
           "format_speed_table"]

HELP = ("per-frame latency of stage 1 alone, of the streaming step with stage 2, and of the naive re-run of "
        "stage 1 on the n history frames")

DEFAULT_FRAMES = 30
DEFAULT_WARMUP = 5
DEFAULT_THREADS = 1
DEFAULT_DETS_PER_FRAME = 16
RANDOM_LOAD_PRIOR = 0.2
"""Anchor prior of the random-weights load: every anchor scores about this, above the tracker threshold."""
RANDOM_LOAD_PRE_NMS = 4
"""Random weights: boxes entering NMS per kept detection (a trained model's few confident boxes, not every
anchor: rotated NMS is quadratic in its input)."""
MS = 1000.0


@dataclass
class SpeedResult:
    """Medians in milliseconds a frame (and what they were measured on)."""

    preset: str
    device: str
    threads: int
    frames: int
    warmup: int
    num_frames: int
    """n: frames a trajectory spans (``model.stage2.num_frames``)."""
    stage1_ms: float
    stage2_ms: float
    naive_ms: float
    overhead_ratio: float
    naive_over_stage2: float
    stage1_fps: float
    stage2_fps: float
    stage1_params: int
    stage2_params: int
    tracks_per_frame: float
    weights: str
    parts_ms: dict[str, float] = field(default_factory=dict)
    """Median milliseconds of each part of the streaming step (:class:`~m3det.engine.timing.PartTimer` sections;
    their sum is close to ``stage2_ms``, which is timed around the whole step)."""
    per_frame: dict[str, list[float]] = field(default_factory=dict)

    def as_dict(self, per_frame: bool = False) -> dict:
        d = asdict(self)
        if not per_frame:
            d.pop("per_frame")
        return d


def random_load_overrides(dets_per_frame: int) -> list[str]:
    """``--set`` overrides making untrained weights hand ``dets_per_frame`` detections a frame to the tracker,
    every one of them able to start a track (their scores sit near the prior, below a trained model's
    ``tracking.birth_score_threshold``)."""
    return [f"model.head.init_prior={RANDOM_LOAD_PRIOR}", f"model.head.nms_post_max={dets_per_frame}",
            f"model.head.nms_pre_max={RANDOM_LOAD_PRE_NMS * dets_per_frame}", "tracking.birth_score_threshold=0"]


def synthetic_clip(cfg: Config, frames: int, root: Path, seed: int = 0) -> list[Frame]:
    """One synthetic clip of ``frames`` frames (VoD layout, the preset's image size) generated under ``root``."""
    from m3det.data.registry import open_dataset
    from m3det.data.synthetic.config import SynthConfig
    from m3det.data.synthetic.generate import generate

    if cfg.data.dataset != "vod":
        raise ConfigError(f"bench speed without --data generates VoD-layout frames; {cfg.name} reads "
                          f"{cfg.data.dataset} (pass --data DIR)")
    size = {}
    if cfg.data.image_size:
        size = {"image_width": cfg.data.image_size[0], "image_height": cfg.data.image_size[1]}
    generate(SynthConfig(clips=1, frames=frames, seed=seed, **size), root / "clip", overwrite=True)
    ds = open_dataset(root / "clip", cfg, load_images=Pipeline(cfg, train=False).use_camera)
    ids = ds.frame_ids()
    return [ds.read(f, labels=False) for f in ids]


def load_clip_frames(ds, frame_ids: Sequence[str], frames: int) -> list[Frame]:
    """The first ``frames`` frames of the longest clip among ``frame_ids`` (a stream the bank fills up)."""
    from m3det.engine.stream import stream_order

    clips = stream_order(ds, frame_ids)
    if not clips:
        raise ConfigError("bench speed: the split holds no frames")
    _, fids = max(clips, key=lambda c: len(c[1]))
    return [ds.read(f, labels=False) for f in fids[:frames]]  # streaming reads no labels


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


@torch.no_grad()
def measure_speed(model, frames: Sequence[Frame], cfg: Config, device: torch.device, warmup: int,
                  threads: int | None = None, weights: str = "checkpoint", progress: bool = True,
                  desc: str = "bench speed") -> SpeedResult:
    """Time stage 1, the streaming step and the naive re-run on each frame (module docstring).

    Args:
        model: an :class:`~m3det.engine.stream.M3Detector` on ``device``; its stream is reset first.
        frames: consecutive frames of one clip; the first ``warmup`` are timed but not counted.
    """
    if len(frames) <= warmup:
        raise ConfigError(f"bench speed: {len(frames)} frames, need more than the {warmup} warm-up frames")
    if threads:
        torch.set_num_threads(threads)
    model.eval()
    model.reset()
    pipeline = Pipeline(cfg, train=False)
    n = cfg.model.stage2.num_frames
    history: list = []  # pipeline samples of the previous frames (the naive path re-runs stage 1 on them)
    t1, t2, tn, tracks = [], [], [], []
    parts: dict[str, list[float]] = {}
    for i, frame in enumerate(tqdm(frames, desc=desc, disable=not progress, leave=False, dynamic_ncols=True)):
        unlabelled = frame.replace(labels=None)  # both paths time prediction (no targets built)
        _sync(device)
        a = time.perf_counter()
        sample = pipeline(unlabelled)
        model.stage1(collate([sample]).to(device), decode=True, score_threshold=cfg.model.head.score_threshold)
        _sync(device)
        b = time.perf_counter()
        timer = PartTimer(device)
        model.step_outputs(unlabelled, timer)
        _sync(device)
        c = time.perf_counter()
        past = history[-(n - 1):] if n > 1 else []
        if past:
            model.stage1(collate(past).to(device), decode=False)
        _sync(device)
        d = time.perf_counter()
        history.append(sample)
        del history[:-n]
        if i >= warmup:
            t1.append((b - a) * MS)
            t2.append((c - b) * MS)
            tn.append((d - c + c - b) * MS)
            tracks.append(len(model.clip_tracker.tracker))  # live tracks (stage 2 refines those matched or just missed)
            for name, ms in timer.parts.items():
                parts.setdefault(name, []).append(ms)
    s1, s2, sn = statistics.median(t1), statistics.median(t2), statistics.median(tn)
    return SpeedResult(preset=cfg.name, device=str(device), threads=torch.get_num_threads(), frames=len(t1),
                       warmup=warmup, num_frames=n, stage1_ms=round(s1, 2), stage2_ms=round(s2, 2),
                       naive_ms=round(sn, 2), overhead_ratio=round(s2 / s1, 3), naive_over_stage2=round(sn / s2, 3),
                       stage1_fps=round(MS / s1, 2), stage2_fps=round(MS / s2, 2), stage1_params=_count(model.stage1),
                       stage2_params=_count(model.stage2),
                       tracks_per_frame=round(statistics.fmean(tracks), 2) if tracks else 0.0, weights=weights,
                       parts_ms={k: round(statistics.median(v), 2) for k, v in parts.items()},
                       per_frame={"stage1_ms": t1, "stage2_ms": t2, "naive_ms": tn})


def format_speed_table(results: Sequence[SpeedResult]) -> str:
    """A markdown table, one row per measured preset."""
    head = ("| preset | device | threads | weights | n | stage 1 ms (FPS) | stage 1 + M3 ms (FPS) | overhead | "
            "naive re-run ms | naive / M3 | params stage 1 / stage 2 |")
    rows = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in results:
        rows.append(f"| {r.preset} | {r.device} | {r.threads} | {r.weights} | {r.num_frames} | "
                    f"{r.stage1_ms:.1f} ({r.stage1_fps:.1f}) | {r.stage2_ms:.1f} ({r.stage2_fps:.1f}) | "
                    f"{r.overhead_ratio:.3f}x | {r.naive_ms:.1f} | {r.naive_over_stage2:.2f}x | "
                    f"{r.stage1_params / 1e6:.2f} M / {r.stage2_params / 1e6:.2f} M |")
    names = list(dict.fromkeys(k for r in results for k in r.parts_ms))
    if names:
        rows += ["", "Parts of the streaming step, ms (medians; their sum is near the step's median):", "",
                 "| preset | " + " | ".join(names) + " |", "|" + "---|" * (len(names) + 1)]
        for r in results:
            rows.append(f"| {r.preset} | " + " | ".join(f"{r.parts_ms[k]:.2f}" if k in r.parts_ms else "" for k in names)
                        + " |")
    return "\n".join(rows)


# ------------------------------------------------------------------------------------------------ command
def add_arguments(parser: argparse.ArgumentParser) -> None:
    from m3det.cli import add_config_arguments, non_negative_int, positive_int

    add_config_arguments(parser)  # no default: a --checkpoint brings its own config, random weights use synthetic
    parser.add_argument("--preset", action="append", default=[], metavar="NAME",
                        help="measure these presets too (repeatable, e.g. --preset vod); random weights")
    parser.add_argument("--checkpoint", metavar="STAGE2", help="stage-2 checkpoint (default: random weights)")
    parser.add_argument("--data", metavar="DIR", help="dataset root to take a clip from (default: a synthetic clip)")
    parser.add_argument("--split", default=None, help="split to take the clip from (default: training.val_split)")
    parser.add_argument("--frames", type=positive_int, default=DEFAULT_FRAMES,
                        help=f"timed frames after the warm-up (default {DEFAULT_FRAMES})")
    parser.add_argument("--warmup", type=non_negative_int, default=DEFAULT_WARMUP,
                        help=f"warm-up frames (default {DEFAULT_WARMUP})")
    parser.add_argument("--threads", type=positive_int, default=DEFAULT_THREADS,
                        help=f"torch intra-op threads (default {DEFAULT_THREADS})")
    parser.add_argument("--dets-per-frame", type=positive_int, default=DEFAULT_DETS_PER_FRAME,
                        help=f"random weights: detections a frame handed to the tracker (default {DEFAULT_DETS_PER_FRAME})")
    parser.add_argument("--device", default="cpu", help="cpu, cuda, cuda:1, ... (default cpu)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _bench_one(cfg_name: str | None, overrides: list[str], args: argparse.Namespace, device: torch.device,
               tmp: Path) -> SpeedResult:
    from m3det import config as config_mod
    from m3det.data.registry import open_dataset
    from m3det.engine.restore import checkpoint_config, restore_model
    from m3det.engine.stream import M3Detector

    if args.checkpoint and cfg_name is None:
        cfg = config_mod.load(args.config, overrides) if args.config else checkpoint_config(args.checkpoint, overrides)
        model = restore_model(cfg, args.checkpoint, device, expect="stage2").model
        weights = "checkpoint"
    else:
        cfg = config_mod.load(cfg_name or args.config or "synthetic", [*overrides, *random_load_overrides(args.dets_per_frame)])
        torch.manual_seed(cfg.training.seed)
        model = M3Detector(cfg).to(device)
        weights = f"random, {args.dets_per_frame} dets/frame"
    total = args.warmup + args.frames
    if args.data:
        ds = open_dataset(args.data, cfg, load_images=Pipeline(cfg, train=False).use_camera)
        frames = load_clip_frames(ds, ds.frame_ids(args.split or cfg.training.val_split, non_empty=True), total)
    else:
        frames = synthetic_clip(cfg, total, tmp / cfg.name, seed=cfg.training.seed)
    return measure_speed(model, frames, cfg, device, args.warmup, args.threads, weights, not args.no_progress,
                         desc=f"bench speed {cfg.name}")


def run(args: argparse.Namespace) -> int:
    from m3det.engine.distributed import resolve_device
    from m3det.io import atomic_write_json

    device = resolve_device(args.device)
    torch.set_num_threads(args.threads)
    results = []
    with tempfile.TemporaryDirectory(prefix="m3det-bench-speed-") as tmp:
        results.append(_bench_one(None, args.overrides, args, device, Path(tmp)))
        for name in args.preset:
            results.append(_bench_one(name, [], args, device, Path(tmp)))
    print(format_speed_table(results))
    if args.json:
        main = results[0].as_dict()
        main["presets"] = {r.preset: r.as_dict() for r in results}
        atomic_write_json(args.json, main)
    return 0
