"""The m3det command: every subcommand is registered, takes --config/--set, and a user error is one line, exit 2."""

from __future__ import annotations

import argparse
import subprocess
import sys

import pytest

from m3det import cli


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _leaf_parsers():
    for name, p in _subparsers(cli.build_parser()).items():
        nested = _subparsers(p)
        if nested:
            for sub, sp in nested.items():
                yield f"{name} {sub}", sp
        else:
            yield name, p


def test_every_registered_command_is_importable():
    names = set(_subparsers(cli.build_parser()))
    assert set(cli.COMMANDS) <= names, f"commands whose module is missing: {set(cli.COMMANDS) - names}"


@pytest.mark.parametrize("name,parser", list(_leaf_parsers()), ids=lambda v: v if isinstance(v, str) else "")
def test_every_subcommand_takes_config_overrides(name, parser):
    opts = {s for a in parser._actions for s in a.option_strings}
    assert "--set" in opts and "--config" in opts, f"m3det {name} lacks --config/--set"


def test_bad_override_is_one_line_exit_2():
    proc = subprocess.run([sys.executable, "-m", "m3det.cli", "inspect", ".", "--set", "training.lr=abc"],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "training.lr" in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr


def test_no_command_prints_help_and_fails():
    assert cli.main([]) == 2


@pytest.mark.parametrize("world_size, finalised", [("2", False), ("1", True)])
def test_a_torchrun_rank_exits_at_once_with_its_code(tmp_path, world_size, finalised):
    """Under torchrun (WORLD_SIZE > 1) ``main`` ends the process with its exit code before the interpreter's
    teardown (where gloo's threads could abort a finished run); elsewhere it returns the code."""
    import os
    import subprocess
    import sys

    script = ("import atexit, sys; atexit.register(lambda: print('FINALISED'));"
              "from m3det.cli import main;"
              f"code = main(['bench', 'misses', '--config', 'vod', '--data', {str(tmp_path)!r}, '--det', {str(tmp_path)!r}]);"
              "print('RETURNED', code); sys.exit(code)")
    env = {**os.environ, "WORLD_SIZE": world_size}
    done = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "label_field2" in done.stderr
    assert ("FINALISED" in done.stdout) is finalised and ("RETURNED 2" in done.stdout) is finalised


@pytest.mark.parametrize("argv, message", [
    (["bench", "speed", "--frames", "0", "--warmup", "0"],
     "bench speed: error: argument --frames: expected an integer >= 1, got '0'"),
    (["bench", "speed", "--frames", "-3"], "bench speed: error: argument --frames: expected an integer >= 1, got '-3'"),
    (["bench", "speed", "--threads", "0"], "bench speed: error: argument --threads: expected an integer >= 1, got '0'"),
    (["bench", "speed", "--warmup", "1.5"],
     "bench speed: error: argument --warmup: expected an integer >= 0, got '1.5'"),
    (["bench", "tracker", "--data", "D", "--pos-sigma", "-1"],
     "bench tracker: error: argument --pos-sigma: expected a finite number >= 0, got '-1'"),
    (["bench", "tracker", "--data", "D", "--fp-rate", "-1"],
     "bench tracker: error: argument --fp-rate: expected a finite number >= 0, got '-1'"),
    (["bench", "tracker", "--data", "D", "--tp-score", "0.9", "0.1"],
     "bench tracker: error: argument --tp-score: expected LO <= HI, got 0.9 0.1"),
    (["bench", "tracker", "--data", "D", "--drop", "1.5"],
     "bench tracker: error: argument --drop: expected a number in [0, 1], got '1.5'"),
    (["bench", "tracker", "--data", "D", "--max-distance", "nan"],
     "bench tracker: error: argument --max-distance: expected a finite number > 0, got 'nan'"),
    (["bench", "misses", "--data", "D", "--det", "X", "--score", "nan"],
     "bench misses: error: argument --score: expected a number in [0, 1], got 'nan'"),
    (["track", "--data", "D", "--det", "X", "--max-distance", "nan"],
     "track: error: argument --max-distance: expected a finite number > 0, got 'nan'"),
    (["export", "--stage", "stage1", "--format", "torchscript", "--out", "X", "--tolerance", "0"],
     "export: error: argument --tolerance: expected a finite number > 0, got '0'"),
    (["ablate", "--table", "t", "--data", "D", "--out", "O", "--jobs", "0"],
     "ablate: error: argument --jobs: expected an integer >= 1, got '0'"),
    (["synth", "--out", "O", "--workers", "0"], "synth: error: argument --workers: expected an integer >= 1, got '0'"),
    (["bench", "soak", "--clip-frames", "1"],
     "bench soak: error: argument --clip-frames: expected an integer >= 2, got '1'"),
], ids=lambda v: " ".join(v) if isinstance(v, list) else "")
def test_bad_numeric_options_are_one_line_errors_at_parsing(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.main(argv)
    assert exit_.value.code == 2
    assert capsys.readouterr().err.splitlines() == [f"m3det {message}"]


def test_a_misspelt_outputs_key_fails_when_the_parser_is_built():
    """An OUTPUTS key that is not one of the command's options would leave that output unchecked."""
    import argparse

    from m3det.cli import record_outputs

    parser = argparse.ArgumentParser(prog="m3det x")
    parser.add_argument("--json")
    record_outputs(parser, {"--json": "file"})
    with pytest.raises(ValueError, match=r"OUTPUTS names \['--jsn'\]"):
        record_outputs(parser, {"--jsn": "file"})


def test_numeric_option_types_keep_valid_values():
    args = cli.build_parser().parse_args(["bench", "tracker", "--data", "D", "--tp-score", "0.2", "0.2",
                                          "--pos-sigma", "0", "--max-distance", "1e-3"])
    assert args.tp_score == (0.2, 0.2) and args.pos_sigma == 0.0 and args.max_distance == 1e-3
    assert args.fp_score == (0.05, 0.3)  # the default is not passed through the action


def test_demo_checks_its_device_before_generating_data(tmp_path, capsys):
    out = tmp_path / "demo"
    assert cli.main(["demo", "--device", "tpu", "--out", str(out), "--no-progress"]) == 2
    assert capsys.readouterr().err.splitlines() == [
        "m3det demo: error: --device tpu: not a torch device (cpu, cuda, cuda:1, ...)"]
    assert not out.exists()
