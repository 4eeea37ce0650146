"""Arguments and setup shared by ``m3det eval`` and ``m3det infer``: config, checkpoint, data, device."""

from __future__ import annotations

import argparse


def add_model_arguments(parser: argparse.ArgumentParser) -> None:
    from m3det.cli import add_config_arguments

    parser.add_argument("--checkpoint", required=True, metavar="CKPT", help="checkpoint file (RUN_DIR/checkpoints/best.pt)")
    parser.add_argument("--data", required=True, metavar="DIR", help="dataset root (VoD or TJ4DRadSet layout)")
    parser.add_argument("--allow-partial", action="store_true",
                        help="load the checkpoint keys that fit the model and list the ones skipped")
    parser.add_argument("--device", default="auto", help="auto (GPU when visible), cpu, cuda, cuda:1, ...")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_config_arguments(parser)


def setup_model(args: argparse.Namespace, load_images: bool | None = None, expect: str | None = None):
    """(config, dataset reader, restored model, device) for a checkpoint command; prints a partial load.
    ``expect``: the stage the checkpoint must hold (None: any)."""
    from m3det.cli import load_config
    from m3det.data.pipeline import Pipeline
    from m3det.data.registry import open_dataset
    from m3det.engine.distributed import resolve_device
    from m3det.engine.restore import checkpoint_config, restore_model

    cfg = load_config(args) if args.config else checkpoint_config(args.checkpoint, args.overrides)
    if cfg.training.num_threads:
        import torch

        torch.set_num_threads(cfg.training.num_threads)
    device = resolve_device(args.device)
    restored = restore_model(cfg, args.checkpoint, device, allow_partial=args.allow_partial, expect=expect)
    if not restored.report.complete:
        print(f"--allow-partial: loaded {restored.report.loaded} tensors; skipped:")
        for line in restored.report.lines():
            print(f"  {line}")
    images = Pipeline(cfg, train=False).use_camera if load_images is None else load_images
    ds = open_dataset(args.data, cfg, load_images=images)
    return cfg, ds, restored, device
