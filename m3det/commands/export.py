"""``m3det export --config FILE [--checkpoint CKPT] --stage stage1|stage2 --format onnx|torchscript --out FILE``."""

from __future__ import annotations

import argparse
import sys

from m3det.engine.export import DEFAULT_TOLERANCE, FORMATS, NOT_EXPORTED, STAGES

HELP = "export the stage-1 or stage-2 network to ONNX or TorchScript, checked against the PyTorch model"
OUTPUTS = {"--out": "file"}

EPILOG = """\
Exported (one graph per stage, every layer with learned weights):
  stage1  camera_radar detector: image backbone + neck, radar depth-hint encoder, LSS depth net + BEV pool,
          pillar feature net + scatter, ConvFuser, SECOND+FPN, anchor-head convolutions
          -> F_L, F_G, cls_logits, box_deltas, dir_logits
  stage2  GOA (+ radar-aware pillar net), LGA deformable attention, MSTR, fusion convolution, anchor head
          -> cls_logits, box_deltas, dir_logits
The graphs take index inputs computed in Python by Stage1Graph.inputs / Stage2Graph.inputs (m3det.engine.export).
Left in Python (data-dependent sizes):
""" + "".join(f"  - {line}\n" for line in NOT_EXPORTED) + """\
The image size is fixed at export (data.image_size). Without --checkpoint the weights are the seeded
initialisation (training.seed). The file is traced on one example and checked on that example and one of other
sizes; the check's figures go to FILE.json. Exit code 1 when an output differs by more than --tolerance."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from m3det.cli import add_config_arguments, positive_float

    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = EPILOG
    parser.add_argument("--stage", choices=list(STAGES), required=True, help="which network to export")
    parser.add_argument("--format", dest="fmt", choices=list(FORMATS), required=True,
                        help="onnx (needs onnx + onnxruntime: pip install 'm3det[export]') or torchscript")
    parser.add_argument("--out", required=True, metavar="FILE", help="the exported file (written atomically)")
    parser.add_argument("--checkpoint", metavar="CKPT", help="weights to export (its config is used without --config)")
    parser.add_argument("--data", metavar="DIR",
                        help="stage1: trace and check on the first frames of this dataset instead of synthetic ones")
    parser.add_argument("--tolerance", type=positive_float, default=DEFAULT_TOLERANCE, metavar="T",
                        help=f"largest accepted |exported - PyTorch| (default {DEFAULT_TOLERANCE:g})")
    add_config_arguments(parser)


def _real_batches(cfg, root: str):
    """The first frame alone (trace), then the next two as one batch (check), through the eval pipeline."""
    from m3det.data.pipeline import Pipeline, collate
    from m3det.data.registry import open_dataset

    ds = open_dataset(root, cfg)
    pipe = Pipeline(cfg, train=False)
    ids = ds.frame_ids()
    samples = [pipe(ds.read(f, labels=False)) for f in ids[:3]]  # the graph takes no targets
    return [collate(samples[:1])] + ([collate(samples[1:])] if len(samples) > 1 else [])


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from m3det.cli import load_config
    from m3det.engine.export import export_stage
    from m3det.engine.restore import checkpoint_config
    from m3det.errors import ConfigError
    from m3det.io import atomic_write_json, check_output_path, refuse_input

    out = Path(args.out)
    manifest = out.with_name(out.name + ".json")  # the check's figures, written beside the file
    check_output_path("--out", manifest, "file")
    refuse_input("--out", manifest, [(k, v) for k, v in (("--checkpoint", args.checkpoint), ("--config", args.config))
                                     if v])
    if args.config:
        cfg = load_config(args)
    elif args.checkpoint:
        cfg = checkpoint_config(args.checkpoint, args.overrides)
    else:
        raise ConfigError("--config FILE or --checkpoint CKPT (with its embedded config) is required")
    batches = None
    if args.data:
        if args.stage != "stage1":
            raise ConfigError("--data: real frames are used for stage 1 only; stage 2 is checked on synthetic "
                              "trajectories")
        batches = _real_batches(cfg, args.data)
    report = export_stage(cfg, args.stage, args.fmt, args.out, checkpoint=args.checkpoint, batches=batches,
                          tolerance=args.tolerance)
    atomic_write_json(manifest, report.as_dict())

    def shapes(d: dict) -> str:
        return ", ".join(f"{k} [{', '.join(map(str, v))}]" for k, v in d.items())

    print(f"exported {args.stage} as {args.fmt} to {report.path}")
    print(f"  inputs:  {shapes(report.inputs)}")
    print(f"  outputs: {shapes(report.outputs)}")
    diffs = ", ".join(f"{k} {v:.1e}" for k, v in report.max_abs_diff.items())
    print(f"  max |exported - PyTorch| over {report.examples} examples: {diffs} (tolerance {report.tolerance:g})")
    print(f"wrote {manifest}")
    if not report.ok:
        worst = max(report.max_abs_diff, key=report.max_abs_diff.get)
        print(f"m3det export: check failed: {worst} differs by {report.max_abs_diff[worst]:.3g} > "
              f"{report.tolerance:g}", file=sys.stderr)
        return 1
    return 0
