"""The ``m3det`` command.

Each subcommand is a module in :mod:`m3det.commands` exposing ``HELP``, ``add_arguments(parser)`` and
``run(args) -> int``; it only parses arguments and calls into ``data/``, ``engine/`` or ``evaluation/``. A module's
``OUTPUTS`` (``{option: "file" | "folder"}``) names the paths it writes: they are checked before it runs
(:func:`check_outputs`). A user's mistake (:class:`~m3det.errors.M3DetError`) is printed as one line and exits with
code 2.
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import sys
from typing import Callable, Sequence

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


# ------------------------------------------------------------------------------- numeric option types
def _number(kind: type, ok: Callable[[float], bool], expected: str) -> Callable[[str], float]:
    """An argparse ``type``: ``kind(text)``, finite and passing ``ok``, else argparse's one-line error."""

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            value = None
        if value is None or not math.isfinite(value) or not ok(value):
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
        return value

    return parse


positive_float = _number(float, lambda v: v > 0, "a finite number > 0")
non_negative_float = _number(float, lambda v: v >= 0, "a finite number >= 0")
probability = _number(float, lambda v: 0 <= v <= 1, "a number in [0, 1]")
positive_int = _number(int, lambda v: v > 0, "an integer >= 1")
non_negative_int = _number(int, lambda v: v >= 0, "an integer >= 0")
at_least_two = _number(int, lambda v: v >= 2, "an integer >= 2")


class OrderedPair(argparse.Action):
    """``nargs=2`` values ``LO HI`` with ``LO <= HI`` (each parsed by the option's ``type``)."""

    def __call__(self, parser, namespace, values, option_string=None):
        if values[0] > values[1]:
            raise argparse.ArgumentError(self, f"expected LO <= HI, got {values[0]:g} {values[1]:g}")
        setattr(namespace, self.dest, tuple(values))


class _Parser(argparse.ArgumentParser):
    """A mistake in the arguments is one line, like every other user error (``--help`` shows the usage)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message}\n")


def load_config(args: argparse.Namespace, default: str = "synthetic"):
    """The validated config named by ``--config`` (or ``default``) with the ``--set`` overrides applied."""
    from m3det import config

    return config.load(getattr(args, "config", None) or default, getattr(args, "overrides", None))


def record_outputs(parser: argparse.ArgumentParser, outputs: dict[str, str]) -> None:
    """Record on ``parser`` the output options of its command (``{option: "file" | "folder"}``) and the names of its
    options, for :func:`check_outputs`. Call it after the command's arguments are added."""
    flags = {a.dest: a.option_strings[0] for a in parser._actions if a.option_strings}
    unknown = sorted(set(outputs) - set(flags.values()))
    if unknown:  # a misspelt OUTPUTS key would leave that output unchecked
        raise ValueError(f"{parser.prog}: OUTPUTS names {unknown}, which are not its options")
    parser.set_defaults(_outputs=dict(outputs), _flags=flags)


def check_outputs(args: argparse.Namespace) -> None:
    """Before any work: each output path given is of the kind the command writes there (a file or a folder), and no
    output file is a file another option reads (``export --out`` naming its ``--checkpoint``).

    Raises:
        OutputError: naming the option, the path and what was expected.
    """
    from m3det.io import check_output_path, refuse_input, refuse_inside

    outputs, flags = getattr(args, "_outputs", {}), getattr(args, "_flags", {})
    inputs, folders = [], []
    for dest, value in vars(args).items():
        if dest.startswith("_") or flags.get(dest) in outputs:
            continue
        for v in value if isinstance(value, list) else [value]:
            if isinstance(v, str) and v and os.path.isfile(v):  # an existing file can be overwritten
                inputs.append((flags.get(dest, dest), v))
            elif isinstance(v, str) and v and os.path.isdir(v):  # and so can the files of a folder read
                folders.append((flags.get(dest, dest), v))
    for option, kind in outputs.items():
        value = getattr(args, next((d for d, o in flags.items() if o == option), ""), None)
        if value is None:
            continue
        check_output_path(option, value, kind)
        if kind == "file":
            refuse_input(option, value, inputs)
            refuse_inside(option, value, folders)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="m3det", description="m3det: multi-frame camera + 4D radar 3D object detection (M3Detection)")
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
        record_outputs(p, getattr(mod, "OUTPUTS", {}))
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        check_outputs(args)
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
