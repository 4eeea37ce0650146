"""``m3det bench soak``: a long streaming run through :meth:`M3Detector.step` with bounded memory.

A small synthetic dataset (``--clips`` x ``--clip-frames``, generated into a temporary folder) is read once and
streamed over and over until ``--frames`` frames have been stepped. Each pass over a clip is a new clip for the
stream (its name gets the pass number), so the bank and the tracker reset at every clip change, as they do on a
real dataset. With ``--continuous`` the passes are instead joined into one unbroken clip (one name, times moved on
by ``data.frame_period_s``): nothing resets, and only the tracker's ``tracking.max_tracks`` cap and the bank's
FIFO of ``model.stage2.num_frames`` frames bound what is held.

Recorded at checkpoints (the 1,000th frame, then the last): the process's peak resident set size
(``VmHWM`` of ``/proc/self/status``, else ``resource.getrusage``), the current one (``VmRSS``), the live track
count and the bank's frame count; also the most tracks seen and the time per frame. Stage 1 is seeded and
untrained unless ``--checkpoint`` is given; then ``model.head.init_prior`` 0.2 (every anchor scores about 0.2)
and ``model.head.nms_pre_max`` 48 / ``nms_post_max`` 12 give 12 detections a frame, which keeps the tracker busy (``--set`` overrides
either).
"""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path

__all__ = ["stream_frames", "soak", "table", "run"]

HELP = "stream many synthetic frames through M3Detector.step and report peak memory, tracks and bank size"

FIRST_CHECKPOINT = 1000
"""The early checkpoint of the soak (frames): memory after it should not grow any more."""
KIB = 1024
PROC_STATUS = Path("/proc/self/status")
UNTRAINED_DETECTIONS = 12
"""Detections a frame of the untrained stage 1 (a trained model's order of size; :func:`random_load_overrides`)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from m3det.cli import add_config_arguments, at_least_two, positive_int

    add_config_arguments(parser, default="tiny")
    parser.add_argument("--frames", type=positive_int, default=5000, help="frames to stream (default 5000)")
    parser.add_argument("--clips", type=positive_int, default=2, help="synthetic clips to cycle through (default 2)")
    parser.add_argument("--clip-frames", type=at_least_two, default=10, help="frames per synthetic clip (default 10)")
    parser.add_argument("--continuous", action="store_true",
                        help="join the passes into one clip that never resets (the caps alone bound memory)")
    parser.add_argument("--checkpoint", metavar="STAGE2", help="stage-2 checkpoint (default: seeded untrained model)")
    parser.add_argument("--seed", type=int, default=0, help="synthetic data and weight seed")


def _rss_kib() -> tuple[int, int]:
    """``(peak, current)`` resident set size of this process in KiB."""
    if PROC_STATUS.exists():
        fields = {}
        for line in PROC_STATUS.read_text().splitlines():
            key, _, value = line.partition(":")
            if key in ("VmHWM", "VmRSS"):
                fields[key] = int(value.split()[0])
        if len(fields) == 2:
            return fields["VmHWM"], fields["VmRSS"]
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    peak = peak // KIB if sys.platform == "darwin" else peak  # bytes on macOS, KiB on Linux
    return peak, peak


def stream_frames(clips: list[list], total: int, continuous: bool, period_s: float):
    """``total`` frames cycled from ``clips`` (lists of frames in time order), each pass a new clip or, with
    ``continuous``, one clip whose times keep going up."""
    n = 0
    cycle = 0
    t_next = 0.0
    while True:
        for frames in clips:
            for f in frames:
                if n == total:
                    return
                if continuous:
                    yield f.replace(clip="soak", time=t_next)
                    t_next += period_s
                else:
                    yield f.replace(clip=f"{f.clip}#{cycle}")
                n += 1
        cycle += 1


def soak(model, frames, checkpoints: set[int]) -> tuple[list[dict], dict]:
    """Step every frame; a row of figures at each frame count in ``checkpoints``. Also ``{max_tracks_seen,
    resets, nonfinite}`` over the run."""
    rows: list[dict] = []
    most_tracks = resets = bad = 0
    model.reset()
    start = time.perf_counter()
    for i, frame in enumerate(frames, start=1):
        if model.clip_tracker is not None and model.clip_tracker.begins_clip(frame):
            resets += 1
        dets = model.step(frame)
        if not (bool(dets.boxes.isfinite().all()) and bool(((dets.scores >= 0) & (dets.scores <= 1)).all())):
            bad += 1
        tracks = len(model.clip_tracker.tracker)
        most_tracks = max(most_tracks, tracks)
        if i in checkpoints:
            peak, cur = _rss_kib()
            rows.append({"frames": i, "peak_rss_mib": peak / KIB, "rss_mib": cur / KIB, "live_tracks": tracks,
                         "bank_frames": len(model.bank), "ms_per_frame": 1e3 * (time.perf_counter() - start) / i})
    return rows, {"max_tracks_seen": most_tracks, "resets": resets, "nonfinite_frames": bad}


def table(rows: list[dict], info: dict) -> str:
    lines = [f"soak: {info['mode']}, {info['clips']} clips x {info['clip_frames']} frames cycled, "
             f"tracking.max_tracks {info['max_tracks']}, bank capacity {info['bank_capacity']}; "
             f"{info['resets']} clip starts, most tracks {info['max_tracks_seen']}, "
             f"{info['nonfinite_frames']} frames with invalid outputs",
             "| frames | peak RSS (MiB) | RSS (MiB) | live tracks | bank frames | ms / frame |",
             "| --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r['frames']} | {r['peak_rss_mib']:.1f} | {r['rss_mib']:.1f} | {r['live_tracks']} | "
                     f"{r['bank_frames']} | {r['ms_per_frame']:.1f} |")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    import torch

    from m3det import config as config_mod
    from m3det.data.registry import open_dataset
    from m3det.data.synthetic.config import SynthConfig
    from m3det.data.synthetic.generate import generate
    from m3det.engine.stream import M3Detector
    from m3det.io import atomic_write_json

    overrides = list(args.overrides or [])
    if args.checkpoint is None and not any(s.startswith("model.head.init_prior=") for s in overrides):
        from m3det.engine.bench_speed import random_load_overrides

        overrides[:0] = random_load_overrides(UNTRAINED_DETECTIONS)  # the same load as bench speed's random weights
    cfg = config_mod.load(args.config or "tiny", overrides)
    if cfg.training.num_threads:
        torch.set_num_threads(cfg.training.num_threads)
    torch.manual_seed(args.seed)
    if args.checkpoint:
        from m3det.engine.restore import restore_model

        model = restore_model(cfg, args.checkpoint, torch.device("cpu"), expect="stage2").model
    else:
        model = M3Detector(cfg)
    with tempfile.TemporaryDirectory(prefix="m3det-soak-") as tmp:
        size = cfg.data.image_size or [SynthConfig().image_width, SynthConfig().image_height]
        generate(SynthConfig(clips=args.clips, frames=args.clip_frames, seed=args.seed, val_fraction=0.0,
                             image_width=max(int(size[0]), 64), image_height=max(int(size[1]), 48)), Path(tmp) / "d")
        ds = open_dataset(Path(tmp) / "d", cfg)
        clips = [[ds.read(f) for f in c.frame_ids] for c in ds.clips()]
    marks = {min(FIRST_CHECKPOINT, args.frames), args.frames}
    frames = stream_frames(clips, args.frames, args.continuous, cfg.data.frame_period_s)
    rows, extra = soak(model, frames, marks)
    info = {"mode": "continuous (one clip)" if args.continuous else "clip change each pass", "clips": args.clips,
            "clip_frames": args.clip_frames, "max_tracks": cfg.tracking.max_tracks,
            "bank_capacity": model.bank.capacity, "threads": torch.get_num_threads(), "config": cfg.name, **extra}
    print(table(rows, info))
    if args.json:
        atomic_write_json(args.json, {"info": info, "rows": rows})
        print(f"wrote {args.json}")
    return 0 if extra["nonfinite_frames"] == 0 else 1


