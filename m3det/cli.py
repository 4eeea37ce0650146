"""The ``m3det`` command.

Each subcommand is a module in :mod:`m3det.commands` exposing ``HELP``, ``add_arguments(parser)`` and
``run(args) -> int``; it only parses arguments and calls into ``data/``, ``engine/`` or ``evaluation/``.
A user's mistake (:class:`~m3det.errors.M3DetError`) is printed as one line and exits with code 2.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from typing import Sequence

from m3det.errors import M3DetError

# name -> module under m3det.commands; the order is the order of `m3det --help`.
COMMANDS: dict[str, str] = {
    "inspect": "inspect",
    "synth": "synth",
    "score": "score",
    "track": "track",
    "cache": "cache",
    "train": "train",
    "eval": "eval",
    "infer": "infer",
    "bench": "bench",
    "export": "export",
    "ablate": "ablate",
    "demo": "demo",
}


def add_config_arguments(parser: argparse.ArgumentParser, required: bool = False, default: str | None = None) -> None:
    """``--config FILE`` and the repeatable ``--set a.b=value`` override, shared by every config-driven command."""
    parser.add_argument("--config", required=required, default=default,
                        help="YAML config file or preset name (synthetic, vod, tj4d)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config value, e.g. --set training.lr=0.001 (repeatable)")


def load_config(args: argparse.Namespace, default: str = "synthetic"):
    """The validated config named by ``--config`` (or ``default``) with the ``--set`` overrides applied."""
    from m3det import config

    return config.load(getattr(args, "config", None) or default, getattr(args, "overrides", None))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="m3det", description="m3det: multi-frame camera + 4D radar 3D object detection (M3Detection)")
    from m3det import __version__

    parser.add_argument("--version", action="version", version=f"m3det {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module in COMMANDS.items():
        try:
            mod = importlib.import_module(f"m3det.commands.{module}")
        except ModuleNotFoundError as exc:
            if exc.name == f"m3det.commands.{module}":
                continue  # a subcommand whose module is not part of this build
            raise
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        code = int(args._run(args) or 0)
    except M3DetError as exc:
        print(f"m3det {args.command}: error: {exc}", file=sys.stderr)
        code = exc.exit_code
    except KeyboardInterrupt:
        print(f"m3det {args.command}: interrupted", file=sys.stderr)
        code = 130
    return _end_rank(code)


def _end_rank(code: int) -> int:
    """``code``; a rank of a torchrun group (``WORLD_SIZE`` > 1) exits with it at once instead. The process group is
    destroyed and every file written by then, but gloo's worker threads can still abort the interpreter's own
    teardown ("terminate called without an active exception"), which turned finished runs into failed ones."""
    if os.environ.get("WORLD_SIZE", "1").strip() not in ("", "0", "1"):
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


if __name__ == "__main__":
    sys.exit(main())
