"""``m3det demo --out runs/demo [--seed S]``: the whole method end to end on synthetic data, with a report.

Generates the synthetic dataset, trains stage 1 and (from its cache) stage 2, scores both, streams a validation
clip and writes ``OUT/report.md`` and ``OUT/report.json`` (``m3det/engine/demo.py``). Sizes, epochs and overrides
come from ``configs/demo.yaml`` (``--config FILE``; ``--set key=value`` overrides it, e.g.
``--set synth.frames=20``).
"""

from __future__ import annotations

import argparse

HELP = "run the whole method end to end on synthetic data (generate, train both stages, evaluate, stream, report)"
OUTPUTS = {"--out": "folder"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="runs/demo", metavar="DIR", help="demo folder (default runs/demo)")
    parser.add_argument("--seed", type=int, default=None, help="seed of the data and both trainings (default 0)")
    parser.add_argument("--config", "--demo-config", dest="demo_config", default=None, metavar="FILE",
                        help="demo config (default configs/demo.yaml)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a demo-config value, e.g. --set synth.clips=6 (repeatable)")
    parser.add_argument("--device", default="cpu", help="cpu (default), cuda, auto")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    from m3det.engine.demo import load_demo_config, run_demo

    demo = load_demo_config(args.demo_config, args.overrides)
    res = run_demo(demo, args.out, seed=args.seed, progress=not args.no_progress, device=args.device)
    print(f"demo finished in {res.seconds:.0f} s: {res.report_md} and {res.report_json}")
    return 0
