"""``m3det train --config FILE --stage stage1 --data DIR --out RUN_DIR [--set k=v]`` or ``--resume RUN_DIR``.

``--stage stage2 --cache CACHE`` trains stage 2 from a stage-2 cache (``m3det cache``) with its stage 1 frozen;
without ``--config`` it takes the cache's config (``--set`` still applies). The same command under
``torchrun --nproc_per_node N`` trains with DDP.
"""

from __future__ import annotations

import argparse

HELP = ("train a stage (stage1: the single-frame detector; stage2: the multi-frame stage from a stage-2 cache) on "
        "a dataset split; under torchrun with DDP")
OUTPUTS = {"--out": "folder", "--resume": "folder"}  # a resumed run is written in place


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from m3det.cli import add_config_arguments
    from m3det.engine.stages import STAGES

    parser.add_argument("--stage", choices=list(STAGES), default="stage1", help="what to train (default stage1)")
    parser.add_argument("--data", metavar="DIR", help="dataset root (VoD or TJ4DRadSet layout, or synthetic)")
    parser.add_argument("--out", metavar="RUN_DIR", help="new run folder: checkpoints, metrics.jsonl, curves.png")
    parser.add_argument("--resume", metavar="RUN_DIR",
                        help="continue the run in RUN_DIR from its last checkpoint (its own config.yaml)")
    parser.add_argument("--cache", metavar="CACHE",
                        help="stage2: the stage-2 cache to train from (m3det cache; recorded for --resume)")
    parser.add_argument("--init", metavar="CKPT",
                        help="stage1: start from this stage-1 checkpoint's weights (fresh optimiser and schedule)")
    parser.add_argument("--device", default="auto", help="auto (GPU when visible), cpu, cuda, cuda:1, ...")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_config_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from m3det.cli import load_config
    from m3det.engine.train import load_run_config, train
    from m3det.errors import ConfigError

    progress = not args.no_progress
    if args.cache and args.stage != "stage2":
        raise ConfigError(f"--cache is the stage-2 training input; --stage {args.stage} trains from the frames")
    if args.init and args.stage != "stage1":
        raise ConfigError("--init fine-tunes a stage-1 checkpoint; stage 2 starts from its cache's stage 1")
    if args.init and args.resume:
        raise ConfigError("--init starts a new run from a checkpoint's weights; --resume continues one: use one")
    if args.resume:
        if args.config or args.overrides:
            raise ConfigError("--resume trains with the run's own config.yaml; drop --config and --set")
        if args.out and args.out != args.resume:
            raise ConfigError("--resume continues RUN_DIR in place; drop --out")
        cfg, info = load_run_config(args.resume)
        if info.get("stage") != args.stage:
            raise ConfigError(f"--resume {args.resume}: the run trains {info.get('stage')}, not --stage {args.stage}")
        train(cfg, args.data or info["data"], args.resume, args.stage, resume=True, device=args.device,
              progress=progress, cache=args.cache or info.get("cache"))
        return 0
    if not args.data or not args.out:
        raise ConfigError("--data DIR and --out RUN_DIR are required (or --resume RUN_DIR)")
    if args.stage == "stage2" and not args.cache:
        raise ConfigError("--stage stage2 trains from a stage-2 cache: pass --cache CACHE (made by m3det cache)")
    if args.stage == "stage2" and not args.config:
        from m3det.engine.cache import Stage2Cache

        cfg = Stage2Cache(args.cache).config_with(args.overrides)
    else:
        cfg = load_config(args)
    train(cfg, args.data, args.out, args.stage, device=args.device, progress=progress, cache=args.cache,
          init=args.init)
    return 0
