"""``m3det cache --config FILE --checkpoint STAGE1 --data DIR --out CACHE [--split train]``: the stage-2 cache.

Runs the stage-1 checkpoint once over every frame of the split in clip order, tracks each clip and stores what
stage 2 reads of each frame as history (``m3det/engine/cache.py``). Under ``torchrun --nproc_per_node N`` the
clips are shared out over the processes (a clip is never split).
"""

from __future__ import annotations

import argparse

HELP = "run stage 1 and the tracker once over a split and store what stage-2 training reads (the stage-2 cache)"
OUTPUTS = {"--out": "folder"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from m3det.cli import add_config_arguments

    parser.add_argument("--checkpoint", required=True, metavar="STAGE1", help="stage-1 checkpoint (best.pt)")
    parser.add_argument("--data", required=True, metavar="DIR", help="dataset root (VoD or TJ4DRadSet layout)")
    parser.add_argument("--out", required=True, metavar="CACHE", help="cache folder to write")
    parser.add_argument("--split", default=None, help="ImageSets split to cache (default: training.train_split)")
    parser.add_argument("--overwrite", action="store_true", help="replace a finished cache in CACHE")
    parser.add_argument("--allow-partial", action="store_true",
                        help="load the checkpoint keys that fit the model and list the ones skipped")
    parser.add_argument("--device", default="auto", help="auto (GPU when visible), cpu, cuda, cuda:1, ...")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_config_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from m3det.cli import load_config
    from m3det.engine.cache import run_cache
    from m3det.engine.restore import checkpoint_config

    cfg = load_config(args) if args.config else checkpoint_config(args.checkpoint, args.overrides)
    s = run_cache(cfg, args.checkpoint, args.data, args.out, split=args.split, device=args.device,
                  overwrite=args.overwrite, progress=not args.no_progress, allow_partial=args.allow_partial)
    if s.is_main:
        maps = "with" if s.full_maps else "without"
        print(f"cached {s.frames} frames of {s.clips} clips ({s.segments} streams) in {s.seconds:.1f} s on "
              f"{s.world_size} process(es) -> {s.root}: {s.bytes / 1e6:.1f} MB, {s.bytes_per_frame / 1e3:.1f} kB a "
              f"frame ({s.dtype}, {maps} full F_G maps), {s.tracks_per_frame:.1f} tracks a frame")
        for line in s.skipped.report():
            print(line)
    return 0
