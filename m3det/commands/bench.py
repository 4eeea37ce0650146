"""``m3det bench <name>``: measurements (speed, memory, accuracy, sizes). Figures go in docs/BENCHMARKS.md.

Each benchmark is a module exposing ``HELP``, ``add_arguments(parser)`` and ``run(args) -> int``; this command
only dispatches. Every benchmark prints a table and, with ``--json FILE``, writes its figures; a module's ``OUTPUTS``
names its other output paths (:func:`m3det.cli.check_outputs`).
"""

from __future__ import annotations

import argparse
import importlib

from m3det.cli import add_config_arguments, record_outputs

HELP = "run a benchmark (eval, params, speed, cache, accuracy, tracker, soak, misses) and print its figures"

# name -> module path of the benchmark implementation.
BENCHES: dict[str, str] = {
    "eval": "m3det.evaluation.bench",
    "params": "m3det.models.bench_params",
    "tracker": "m3det.tracking.bench",
    "cache": "m3det.engine.bench_cache",
    "speed": "m3det.engine.bench_speed",
    "accuracy": "m3det.engine.bench_accuracy",
    "soak": "m3det.engine.bench_soak",
    "misses": "m3det.evaluation.misses",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="bench", metavar="BENCH", required=True)
    for name, module in BENCHES.items():
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name == module:
                continue
            raise
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP)
        p.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
        mod.add_arguments(p)
        if not any(a.dest == "config" for a in p._actions):
            add_config_arguments(p)  # every subcommand takes --config/--set, even where a bench ignores them
        p.set_defaults(_bench_run=mod.run)
        record_outputs(p, {"--json": "file", **getattr(mod, "OUTPUTS", {})})


def run(args: argparse.Namespace) -> int:
    return int(args._bench_run(args) or 0)
