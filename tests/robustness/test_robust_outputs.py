"""Outputs never cost a user a file: detection folders hold only what m3det wrote (a manifest names it), an input is
never overwritten (the dataset's label folder, ``--gt``, the checkpoint being exported), ``synth --overwrite`` and
``demo`` replace only their own folders, and an output path of the wrong kind (a folder for a file or the reverse)
is one line naming the option, exit 2, before any work.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from m3det import config
from m3det.cli import build_parser, main
from m3det.data.synthetic.config import SynthConfig
from m3det.data.synthetic.generate import MANIFEST as SYNTH_MANIFEST
from m3det.data.synthetic.generate import generate
from m3det.engine.checkpoint import save_checkpoint
from m3det.engine.demo import _is_demo_folder
from m3det.engine.stages import get_stage
from m3det.errors import DataError, OutputError
from m3det.evaluation.det_folder import MANIFEST, write_detection_folder
from m3det.io import atomic_write_json, atomic_write_text
from m3det.structures import Boxes3D, Calibration

TINY_SYNTH = {"clips": 2, "frames": 4, "seed": 5, "image_width": 640, "image_height": 400}
# radar x forward, y left, z up -> camera x right, y down, z forward
CALIB = Calibration(P2=np.eye(3, 4), T_camera_radar=np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0],
                                                              [0, 0, 0, 1]], dtype=float), image_size=(640, 400))


def one_error_line(capsys) -> str:
    """The single stderr line of a refused command (no traceback)."""
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return generate(SynthConfig(**TINY_SYNTH), tmp_path_factory.mktemp("out") / "synth").root


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    """An untrained tiny stage-1 checkpoint with its config (what ``m3det train`` writes)."""
    cfg = config.load("tiny")
    torch.manual_seed(0)
    model = get_stage("stage1").build_model(cfg)
    path = tmp_path_factory.mktemp("ck") / "s1.pt"
    save_checkpoint(path, {"model": model.state_dict(), "config": config.dump(cfg), "stage": "stage1"})
    return path


def labels_of(data: Path) -> Path:
    return data / "radar" / "training" / "label_2"


def snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


# ------------------------------------------------------------------------------------------- detection folders
def _boxes(n: int) -> Boxes3D:
    boxes = np.tile([[10.0, 0.0, -1.0, 4.0, 2.0, 1.5, 0.0]], (n, 1))
    return Boxes3D(boxes, np.asarray(["Car"] * n, dtype=object), scores=np.full(n, 0.5))


def test_a_detection_folder_is_rewritten_but_only_its_own_files_are_removed(tmp_path):
    calib = CALIB
    det = tmp_path / "det"
    write_detection_folder(det, {"00001": (_boxes(1), calib), "00002": (_boxes(2), calib)})
    (det / "mine.txt").write_text("added by the user")
    write_detection_folder(det, {"00003": (_boxes(1), calib)})
    assert sorted(p.name for p in det.glob("*.txt")) == ["00003.txt", "mine.txt"]  # 00001, 00002: stale, removed
    assert json.loads((det / MANIFEST).read_text())["files"] == ["00003.txt"]
    assert (det / "mine.txt").read_text() == "added by the user"
    (det / "00004.txt").write_text("not m3det's")
    with pytest.raises(OutputError, match="00004.txt: not a file m3det wrote"):
        write_detection_folder(det, {"00004": (_boxes(1), calib)})
    assert (det / "00004.txt").read_text() == "not m3det's"


def test_a_folder_of_foreign_txt_files_is_refused_unless_it_is_an_old_run_folder(tmp_path):
    calib = CALIB
    notes = tmp_path / "notes"
    notes.mkdir()
    (notes / "todo.txt").write_text("buy milk")
    with pytest.raises(OutputError, match=r"todo.txt\) and no \.m3det-detections\.json"):
        write_detection_folder(notes, {"00001": (_boxes(1), calib)})
    assert snapshot(notes) == {"todo.txt": b"buy milk"}
    # a run's val_detections from before the manifest: its files are m3det's, the stale ones go
    old_run = tmp_path / "run" / "val_detections"
    old_run.mkdir(parents=True)
    (old_run / "00009.txt").write_text("")
    write_detection_folder(old_run, {"00001": (_boxes(1), calib)}, owned=True)
    assert sorted(p.name for p in old_run.glob("*.txt")) == ["00001.txt"]


def test_eval_refuses_a_foreign_folder_and_the_label_folder_and_reruns_into_its_own(data, checkpoint, tmp_path,
                                                                                    capsys):
    base = ["eval", "--checkpoint", str(checkpoint), "--data", str(data), "--split", "val", "--no-progress",
            "--device", "cpu"]
    notes = tmp_path / "notes"
    notes.mkdir()
    (notes / "todo.txt").write_text("buy milk")
    assert main([*base, "--out", str(notes)]) == 2
    assert f"--out {notes}" in one_error_line(capsys) and snapshot(notes) == {"todo.txt": b"buy milk"}

    labels = snapshot(labels_of(data))
    assert main([*base, "--out", str(labels_of(data))]) == 2
    assert "an input folder" in one_error_line(capsys) and snapshot(labels_of(data)) == labels

    out = tmp_path / "det"
    assert main([*base, "--out", str(out)]) == 0
    first = snapshot(out)
    assert main([*base, "--out", str(out)]) == 0  # its own previous output: replaced
    assert snapshot(out) == first and len(first) == 1 + TINY_SYNTH["frames"]  # the files and the manifest


def test_infer_refuses_a_foreign_detections_folder(data, checkpoint, tmp_path, capsys):
    out = tmp_path / "infer"
    (out / "detections").mkdir(parents=True)
    (out / "detections" / "todo.txt").write_text("keep")
    assert main(["infer", "--checkpoint", str(checkpoint), "--data", str(data), "--clip", "synth_000", "--out",
                 str(out), "--no-progress", "--device", "cpu"]) == 2
    assert "--out" in one_error_line(capsys) and (out / "detections" / "todo.txt").read_text() == "keep"
    assert not (out / "bev").exists()


def test_track_continuation_never_overwrites_the_gt_folder(data, tmp_path, capsys):
    gt, det = tmp_path / "gt", tmp_path / "det"  # the labels as ground truth, and as detections
    shutil.copytree(labels_of(data), gt)
    shutil.copytree(labels_of(data), det)
    before = snapshot(gt)
    for folder in (gt, labels_of(data)):
        assert main(["track", "--data", str(data), "--det", str(det), "--unscored-ok", "--gt", str(gt),
                     "--continuation", str(folder)]) == 2
        assert f"--continuation {folder}: an input folder" in one_error_line(capsys)
    assert snapshot(gt) == before and snapshot(labels_of(data)) == before
    cont = tmp_path / "cont"
    argv = ["track", "--data", str(data), "--det", str(det), "--unscored-ok", "--continuation", str(cont)]
    assert main(argv) == 0 and main(argv) == 0  # written, then rewritten in place
    assert (cont / MANIFEST).is_file() and len(list(cont.glob("*.txt"))) == 2 * TINY_SYNTH["frames"]


def test_an_output_file_never_replaces_a_file_of_a_folder_read(data, tmp_path, capsys):
    """``score --json`` naming a label file of its own --gt folder (it used to replace it with JSON), or a new .txt in
    it (a frame that is not one), is refused before scoring; a new JSON file beside the labels is fine."""
    gt, det = tmp_path / "gt", tmp_path / "det"
    shutil.copytree(labels_of(data), gt)
    shutil.copytree(labels_of(data), det)
    before = snapshot(gt)
    label = sorted(gt.glob("*.txt"))[0]
    (data / "radar" / "notes.json").write_text("{}")
    for out, said in [(label, "which is read as frames"), (gt / "new.txt", "which is read as frames"),
                      (det / "sub" / label.name, None)]:
        argv = ["score", "--gt", str(gt), "--det", str(det), "--json", str(out)]
        if said is None:  # a new file in a new sub-folder of an input folder overwrites nothing
            assert main(argv) == 0 and json.loads(out.read_text())["entire_area"]
            continue
        assert main(argv) == 2
        assert f"--json {out}: " in (line := one_error_line(capsys)) and said in line
    assert snapshot(gt) == before
    for _ in range(2):  # a report beside the labels, replaced by a re-run
        assert main(["score", "--gt", str(gt), "--det", str(det), "--json", str(gt / "score.json")]) == 0
    # inside a dataset root read with --data: its sidecar, and any file deeper down, are inputs
    for out in (data / "clips.json", data / "radar" / "notes.json"):
        assert main(["track", "--data", str(data), "--det", str(det), "--unscored-ok", "--json", str(out)]) == 2
        assert "it would overwrite an input" in one_error_line(capsys)
    (data / "radar" / "notes.json").unlink()  # the module's shared dataset as it was


# ------------------------------------------------------------------------------------------- output path kinds
FILE_OPTIONS = [
    ["score", "--gt", "G", "--det", "D", "--json", "{dir}"],
    ["track", "--data", "D", "--det", "D", "--json", "{dir}"],
    ["track", "--data", "D", "--det", "D", "--plot", "{dir}"],
    ["eval", "--checkpoint", "C", "--data", "D", "--json", "{dir}"],
    ["bench", "params", "--json", "{dir}"],
    ["bench", "misses", "--data", "D", "--det", "D", "--json", "{dir}"],
    ["synth", "--report", "D", "--json", "{dir}"],
    ["export", "--stage", "stage1", "--format", "torchscript", "--out", "{dir}"],
    ["ablate", "--table", "components", "--data", "D", "--out", "O", "--markdown", "{dir}"],
]
FOLDER_OPTIONS = [
    ["eval", "--checkpoint", "C", "--data", "D", "--out", "{file}"],
    ["infer", "--checkpoint", "C", "--data", "D", "--clip", "c", "--out", "{file}"],
    ["cache", "--checkpoint", "C", "--data", "D", "--out", "{file}"],
    ["train", "--data", "D", "--out", "{file}"],
    ["ablate", "--table", "components", "--data", "D", "--out", "{file}"],
    ["demo", "--out", "{file}"],
    ["track", "--data", "D", "--det", "D", "--continuation", "{file}"],
    ["synth", "--out", "{file}"],
    ["bench", "accuracy", "--out", "{file}"],
    ["eval", "--checkpoint", "C", "--data", "D", "--out", "{file}/sub"],  # inside a file
]


@pytest.mark.parametrize("argv", FILE_OPTIONS + FOLDER_OPTIONS, ids=lambda a: " ".join(a[:2]) + " " + a[-2])
def test_an_output_of_the_wrong_kind_is_one_line_before_any_work(argv, tmp_path, capsys, monkeypatch):
    folder, file = tmp_path / "a_folder", tmp_path / "a_file"
    folder.mkdir()
    file.write_text("x")
    argv = [a.format(dir=folder, file=file) for a in argv]
    monkeypatch.chdir(tmp_path)  # the placeholder inputs (D, C, ...) do not exist: only the output check can fail
    assert main(argv) == 2
    line = one_error_line(capsys)
    kind = "file" if argv in [[a.format(dir=folder) for a in f] for f in FILE_OPTIONS] else "folder"
    assert f"{argv[-2]} {argv[-1]}: " in line and line.endswith(f"expected a {kind} path"), line
    assert file.read_text() == "x" and list(folder.iterdir()) == []


def test_every_output_option_is_checked():
    """Each command's --json/--plot/--markdown/--out/--continuation path is listed in its OUTPUTS, and OUTPUTS names
    only options the command has."""
    names = {"--json", "--plot", "--markdown", "--out", "--continuation"}
    parser = build_parser()
    missing = []
    for cmd, sub in parser._subparsers._group_actions[0].choices.items():
        leaves = sub._subparsers._group_actions[0].choices.items() if sub._subparsers else [("", sub)]
        for name, p in leaves:
            options = {s for a in p._actions if a.nargs != 0 for s in a.option_strings}  # not flags
            outputs = p.get_default("_outputs") or {}
            missing += [f"{cmd} {name} {o}" for o in sorted(options & names - set(outputs))]
            assert set(outputs) <= options, f"{cmd} {name}: OUTPUTS names an option it does not have"
    assert not missing


def test_the_atomic_writers_name_the_path_on_one_line(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(OutputError, match="is a folder; expected a file path"):
        atomic_write_json(tmp_path, {})
    with pytest.raises(OutputError, match="is a file, not a folder"):
        atomic_write_text(tmp_path / "f" / "g.txt", "y")


def test_export_never_overwrites_its_input_checkpoint(checkpoint, tmp_path, capsys):
    ck = tmp_path / "ck.pt"
    shutil.copyfile(checkpoint, ck)
    link = tmp_path / "link.pt"
    link.symlink_to(ck)
    before = ck.read_bytes()
    for out in (ck, link, tmp_path / "." / "ck.pt"):
        assert main(["export", "--stage", "stage1", "--format", "torchscript", "--checkpoint", str(ck),
                     "--out", str(out)]) == 2
        assert "it would overwrite the input" in one_error_line(capsys)
    manifest_clash = tmp_path / "model.ts.json"  # the check's figures go to OUT.json
    shutil.copyfile(checkpoint, manifest_clash)
    assert main(["export", "--stage", "stage1", "--format", "torchscript", "--checkpoint", str(manifest_clash),
                 "--out", str(tmp_path / "model.ts")]) == 2
    assert "it would overwrite the input" in one_error_line(capsys)
    assert ck.read_bytes() == before and manifest_clash.read_bytes() == before


# ------------------------------------------------------------------------------------------------ synth, demo
def test_synth_overwrite_replaces_only_a_folder_of_its_own(tmp_path, capsys):
    cfg = SynthConfig(clips=1, frames=2)
    root = generate(cfg, tmp_path / "gen").root
    (root / "radar" / "notes.md").write_text("mine")
    with pytest.raises(DataError, match="notes.md: refusing to overwrite"):
        generate(cfg, root, overwrite=True)
    assert (root / "radar" / "notes.md").read_text() == "mine"
    (root / "radar" / "notes.md").unlink()
    assert generate(SynthConfig(clips=1, frames=3), root, overwrite=True).frames == 3
    legacy = tmp_path / "legacy"  # a dataset without the manifest (e.g. a real one with a clips.json)
    shutil.copytree(root, legacy)
    (legacy / SYNTH_MANIFEST).unlink()
    assert main(["synth", "--out", str(legacy), "--overwrite", "--clips", "1", "--frames", "2", "--quiet"]) == 2
    assert SYNTH_MANIFEST in one_error_line(capsys) and (legacy / "clips.json").is_file()
    (root / SYNTH_MANIFEST).write_text('{"format": "m3det-detections/1", "files": []}')  # another tool's manifest
    with pytest.raises(DataError, match="unreadable manifest .format is not 'm3det-synth/1'"):
        generate(cfg, root, overwrite=True)
    assert (root / "clips.json").is_file()


def test_a_detection_manifest_of_another_kind_is_refused(tmp_path, capsys):
    folder = tmp_path / "det"
    folder.mkdir()
    (folder / "00000.txt").write_text("mine")
    (folder / MANIFEST).write_text(json.dumps({"format": "m3det-synth/1", "entries": ["00000.txt"]}))
    with pytest.raises(OutputError, match="not a readable m3det detection manifest .format is not"):
        write_detection_folder(folder, {})
    assert (folder / "00000.txt").read_text() == "mine"


@pytest.mark.parametrize("argv, refused", [(["--report", "{root}", "--out", "{tmp}/x"], "drop --out"),
                                           (["--report", "{root}", "--overwrite"], "drop --overwrite"),
                                           (["--out", "{tmp}/x", "--json", "{tmp}/r.json"], "pass --report")])
def test_synth_refuses_options_it_would_ignore(argv, refused, data, tmp_path, capsys):
    assert main(["synth", *[a.format(root=data, tmp=tmp_path) for a in argv]]) == 2
    assert refused in one_error_line(capsys)
    assert list(tmp_path.iterdir()) == []


def test_demo_refuses_a_folder_whose_data_is_not_its_own(tmp_path, capsys):
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "x.txt").write_text("mine")
    assert main(["demo", "--out", str(tmp_path)]) == 2
    assert ".m3det-demo" in one_error_line(capsys) and (tmp_path / "data" / "x.txt").read_text() == "mine"
    (tmp_path / "report.md").write_text("# my project\n")
    assert not _is_demo_folder(tmp_path)
    (tmp_path / "report.md").write_text("# m3det demo (seed 0)\n")  # a demo from before the marker: rerun in place
    assert _is_demo_folder(tmp_path)
