"""``m3det synth --out DIR``: generate the synthetic dataset; ``m3det synth --report ROOT``: its realism figures.

Every generator knob is an option (``m3det synth --help`` lists them with their defaults); the same knobs can
come from ``--config FILE`` (a YAML mapping) and ``--set key=value``. ``--report`` prints the statistics
docs/DATA.md compares (points per frame, points per object by class and range, feature distributions and
the temporal statistics of per-object point counts) for any VoD or TJ4DRadSet root, real or synthetic.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from m3det.errors import ConfigError

HELP = "generate synthetic camera + 4D radar sequences (VoD or TJ4DRadSet layout), or report a dataset's realism figures"
OUTPUTS = {"--out": "folder", "--json": "file"}

DEFAULT_WORKERS = min(2, os.cpu_count() or 1)
REPORT_CLASSES = ("Car", "Pedestrian", "Cyclist", "Truck", "truck")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from m3det.cli import positive_int

    parser.add_argument("--out", metavar="DIR", help="folder to write the dataset to (not with --report)")
    parser.add_argument("--report", metavar="ROOT", nargs="+",
                        help="instead of generating: print the realism and temporal statistics of these roots "
                             "(writes no dataset: --out and --overwrite are refused with it)")
    parser.add_argument("--json", metavar="FILE", help="with --report: also write the figures as JSON (refused "
                                                       "without --report)")
    parser.add_argument("--workers", type=positive_int, default=DEFAULT_WORKERS,
                        help=f"processes generating clips in parallel; the output does not depend on it "
                             f"(default: {DEFAULT_WORKERS})")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace DIR if it holds a dataset m3det synth generated and nothing else (a folder "
                             "holding any other file is refused, and nothing in it is removed)")
    parser.add_argument("--quiet", action="store_true", help="no progress output")
    parser.add_argument("--config", metavar="FILE", help="YAML mapping of synth knobs (e.g. {dropout: 0.2})")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a knob, e.g. --set dropout=0.2 (repeatable)")
    from m3det.data.synthetic.config import add_knob_arguments

    add_knob_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from m3det.data.synthetic.config import config_from_args

    cfg = config_from_args(args)  # knob mistakes are reported first
    if args.report:
        # options a report does not use are refused, not ignored: a user passing them expects them to act
        for given, option in ((args.out, "--out DIR"), (args.overwrite, "--overwrite")):
            if given:
                raise ConfigError(f"--report writes no dataset; drop {option} (--json FILE saves the figures)")
        return _report(args)
    if args.json:
        raise ConfigError("--json FILE writes the figures of --report ROOT; pass --report ROOT or drop --json")
    if not args.out:
        raise ConfigError("m3det synth: --out DIR is required (or --report ROOT)")
    from m3det.data.synthetic.generate import generate

    def progress(done: int, total: int) -> None:
        if not args.quiet:
            print(f"\rclips {done}/{total}", end="" if done < total else "\n", file=sys.stderr, flush=True)

    s = generate(cfg, args.out, workers=args.workers, overwrite=args.overwrite, progress=progress)
    light = ", ".join(f"{k} {v}" for k, v in s.lighting.items())
    print(f"wrote {s.clips} clips x {s.frames // max(s.clips, 1)} frames ({s.layout} layout) to {s.root} "
          f"in {s.seconds:.1f} s: {s.points_per_frame:.0f} radar points and {s.labels_per_frame:.1f} labels "
          f"per frame; lighting {light}")
    return 0


def _report(args: argparse.Namespace) -> int:
    from m3det.data.registry import open_dataset
    from m3det.data.synthetic.report import dataset_report, report_markdown

    reports = {}
    for root in args.report:
        ds = open_dataset(root, load_images=False)
        reports[root] = dataset_report(ds, REPORT_CLASSES)
    print(report_markdown(reports))
    if args.json:
        from m3det.io import atomic_write_json

        atomic_write_json(args.json, reports)
    return 0
