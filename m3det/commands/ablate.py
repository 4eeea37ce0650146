"""``m3det ablate --table components|goa|lga|length|controls --data DIR --out DIR (--config FILE | --stage1 CKPT)``.

Trains and evaluates the rows of one of the paper's ablation tables (or the stage-2 controls) and prints it in the
paper's layout; the rows are ``--set`` overrides in ``configs/ablations.yaml`` (``--tables FILE`` for another).
``--set`` values apply to every run (stage 1, caches, stage 2, control (a)).
"""

from __future__ import annotations

import argparse

HELP = "train and evaluate the variants of an ablation table (paper Tables VI-IX, or the stage-2 controls)"
OUTPUTS = {"--out": "folder", "--markdown": "file"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from m3det.cli import add_config_arguments, positive_int

    parser.add_argument("--table", required=True, metavar="NAME",
                        help="table of the ablations file: components, goa, lga, length, controls")
    parser.add_argument("--tables", metavar="FILE", default=None,
                        help="the ablations file (default: configs/ablations.yaml)")
    parser.add_argument("--data", required=True, metavar="DIR", help="dataset root")
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="folder for the runs, caches and the table (an interrupted ablation continues there)")
    parser.add_argument("--stage1", metavar="CKPT",
                        help="stage-1 checkpoint to build on (default: train one from --config into OUT/stage1)")
    parser.add_argument("--seeds", type=positive_int, default=None, help="seeds per trained row (default: the table's)")
    parser.add_argument("--markdown", metavar="FILE", help="also write the table (markdown) to FILE")
    parser.add_argument("--device", default="auto", help="auto (GPU when visible), cpu, cuda, ...")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--jobs", type=positive_int, default=1, metavar="N",
                        help="train N runs (a row's seeds count one each) at a time, one process each (set "
                             "training.num_threads so that N x threads fits the cores); default 1")
    add_config_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from m3det.engine.ablate import ABLATIONS_FILE, format_table, load_tables, run_ablation
    from m3det.errors import ConfigError
    from m3det.io import atomic_write_text

    tables = load_tables(args.tables or ABLATIONS_FILE)
    if args.table not in tables:
        raise ConfigError(f"--table {args.table}: no such table (available: {', '.join(tables)})")
    report = run_ablation(args.table, tables[args.table], args.data, args.out, stage1=args.stage1,
                          config=args.config, overrides=args.overrides, seeds=args.seeds, device=args.device,
                          progress=not args.no_progress, jobs=args.jobs)
    text = format_table(report)
    print(text)
    if args.markdown:
        atomic_write_text(args.markdown, text + "\n")
    return 0
