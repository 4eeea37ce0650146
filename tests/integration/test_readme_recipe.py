"""The README's full recipe for View-of-Delft and TJ4DRadSet, run command by command, so that it cannot rot.

Every ``m3det`` line of the two recipe blocks runs as the README writes it, in its order, with these changes only:
the dataset folder becomes a few synthetic frames in that dataset's layout (``radar_5frames`` a link to
``radar``: the synthetic VoD layout has one radar folder); the commands that take a preset (``--config``: stage 1)
get the tiny preset's values appended as ``--set`` overrides (``configs/tiny.yaml``: a few steps instead of
hours; the ResNet and its pretrained weights replaced by the small CNN), which every later command must then
inherit from the checkpoint or cache as it does on the real data; the speed benchmark gets ``--frames 3 --warmup
1``. The README's relative ``runs/`` folders land in a temporary working directory.
"""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

import pytest
import yaml

from m3det.cli import main
from m3det.config import PRESETS_DIR

README = Path(__file__).resolve().parents[2] / "README.md"
STEPS = ["training.epochs=1", "training.stage2_epochs=1", "training.max_steps=2", "training.num_threads=1",
         "model.camera.pretrained=null"]


def recipe(section: str) -> list[list[str]]:
    """The ``m3det`` commands of the first code block under ``### <section>`` (continuation lines joined,
    comments dropped), each as its argv."""
    text = README.read_text()
    start = text.index(f"\n### {section}\n")
    block = re.search(r"```[a-z]*\n(.*?)```", text[start:], re.S).group(1)
    commands = []
    for line in block.replace("\\\n", " ").splitlines():
        argv = shlex.split(line, comments=True)
        if not argv:
            continue
        # every line of a recipe block is one m3det command: anything else would be skipped here, untested
        assert argv[0] == "m3det", f"README {section} block: not an m3det command: {line!r}"
        commands.append(argv[1:])
    assert commands, f"README {section} block has no m3det command"
    return commands


def tiny_overrides(drop: tuple[str, ...] = ()) -> list[str]:
    """``configs/tiny.yaml``'s values as ``--set`` pairs (its ``base``/``name`` aside), less the keys in ``drop``."""
    raw = yaml.safe_load((PRESETS_DIR / "tiny.yaml").read_text())

    def flat(d: dict, prefix: str = ""):
        for k, v in d.items():
            if isinstance(v, dict):
                yield from flat(v, f"{prefix}{k}.")
            elif f"{prefix}{k}" not in drop:
                yield f"{prefix}{k}={json.dumps(v)}"

    return list(flat({k: v for k, v in raw.items() if k not in ("base", "name")}))


def run_recipe(commands: list[list[str]], dataset_name: str, data: Path, extra: list[str]) -> list[str]:
    """Run each command with the dataset folder replaced and ``extra`` overrides appended to those that take a
    preset (``--config``); returns what ran."""
    ran = []
    for argv in commands:
        argv = [a.replace(dataset_name, str(data)) for a in argv]
        if argv[:2] == ["bench", "speed"]:
            argv += ["--frames", "3", "--warmup", "1"]
        if "--config" in argv:
            for kv in extra:
                argv += ["--set", kv]
        assert main(argv) == 0, " ".join(argv)
        ran.append(argv[0] if argv[0] != "bench" else f"bench {argv[1]}")
    return ran


def synth(out: Path, *layout: str) -> Path:
    assert main(["synth", "--out", str(out), "--clips", "2", "--frames", "6", "--val-fraction", "0.5",
                 "--image-width", "320", "--image-height", "200", "--quiet", *layout]) == 0
    return out


@pytest.fixture()
def workdir(tmp_path, monkeypatch, one_thread):
    monkeypatch.chdir(tmp_path)
    return tmp_path


@pytest.mark.filterwarnings("ignore:The keyword argument 'nopython=False':DeprecationWarning")
def test_the_vod_recipe_runs_as_written(has_devkit, workdir, capsys):
    data = synth(workdir / "vod_data")
    (data / "radar_5frames").symlink_to(data / "radar", target_is_directory=True)
    commands = recipe("View-of-Delft")
    assert any("radar_5frames" in a for a in commands[0]) and "--devkit" in commands[5]
    if not has_devkit:  # outside CI: the rest of the recipe still runs, its score step without the devkit
        commands[5] = [a for a in commands[5] if a != "--devkit"]
    ran = run_recipe(commands, "view_of_delft_PUBLIC", data, tiny_overrides() + STEPS)
    assert ran == ["train", "cache", "train", "eval", "eval", "score", "bench speed"]
    val = sorted(p.stem for p in (data / "radar" / "training" / "label_2").glob("*.txt")
                 if p.stem in (data / "radar" / "ImageSets" / "val.txt").read_text().split())
    for run in ("vod_s1", "vod_s2"):
        assert (workdir / "runs" / run / "checkpoints" / "best.pt").is_file()
        assert sorted(p.stem for p in (workdir / "runs" / run / "eval_best").glob("*.txt")) == val
    for run in ("vod_s1", "vod_s2"):  # stage 2 inherits stage 1's radar folder through the checkpoint and cache
        assert yaml.safe_load((workdir / "runs" / run / "config.yaml").read_text())["data"]["radar_folder"] \
            == "radar_5frames"
    assert ("Official VoD devkit" in capsys.readouterr().out) == has_devkit
    speed = json.loads((workdir / "speed.json").read_text())
    assert speed["stage1_ms"] > 0 and speed["stage2_ms"] > 0


def test_the_tj4d_recipe_runs_as_written(workdir, capsys):
    data = synth(workdir / "tj4d_data", "--layout", "tj4d")
    commands = recipe("TJ4DRadSet")
    # TJ4D's range and grid: 0.32 m pillars divide it (tiny's 0.8 m do not); its own label field 2
    extra = tiny_overrides(drop=("data.label_field2", "model.radar.pillar_size")) + STEPS + \
        ["model.radar.pillar_size=[0.32, 0.32]"]
    ran = run_recipe(commands, "TJ4DRadSet", data, extra)
    assert ran == ["train", "cache", "train", "eval", "score"]
    test_ids = sorted((data / "ImageSets" / "test.txt").read_text().split())
    assert sorted(p.stem for p in (workdir / "runs" / "tj4d_s2" / "eval_best").glob("*.txt")) == test_ids
    printed = capsys.readouterr().out
    # the score step's table: the four classes, then the distance bins of tj4d.yaml and the lighting rows
    assert "Truck" in printed and "0-25" in printed and "25-50" in printed and "50-70" in printed
