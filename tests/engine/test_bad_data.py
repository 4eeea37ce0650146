"""Bad frames in training and evaluation: a clear error naming the file by default; with ``data.on_error: skip``
the frame is left out (never replaced by another one), counted and reported."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from m3det import config
from m3det.cli import main
from m3det.data.pipeline import Pipeline
from m3det.data.registry import open_dataset
from m3det.engine.checkpoint import save_checkpoint
from m3det.engine.frames import FrameDataset, SkipLog, collate_items
from m3det.engine.stages import get_stage
from m3det.engine.train import train
from m3det.errors import DataError

FEATURES = 7  # VoD radar columns


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _split(root: Path, name: str) -> list[str]:
    return (root / "radar" / "ImageSets" / f"{name}.txt").read_text().split()


def _bin(root: Path, fid: str) -> Path:
    return root / "radar" / "training" / "velodyne" / f"{fid}.bin"


def _image(root: Path, fid: str) -> Path:
    return root / "radar" / "training" / "image_2" / f"{fid}.jpg"


def _label(root: Path, fid: str) -> Path:
    return root / "radar" / "training" / "label_2" / f"{fid}.txt"


def corrupt_bin(root: Path, fid: str) -> Path:
    path = _bin(root, fid)
    path.write_bytes(path.read_bytes()[:-3])  # not a whole number of 7 x float32 rows
    return path


def nan_points(root: Path, fid: str) -> Path:
    path = _bin(root, fid)
    pts = np.fromfile(path, dtype="<f4").reshape(-1, FEATURES)
    pts[1, 0] = np.nan
    pts.tofile(path)
    return path


def missing_image(root: Path, fid: str) -> Path:
    path = _image(root, fid)
    path.unlink()
    return path


def missing_label(root: Path, fid: str) -> Path:
    path = _label(root, fid)
    path.unlink()
    return path


SPOILERS = {"corrupt_bin": corrupt_bin, "nan_points": nan_points, "missing_image": missing_image}
RUN = ["training.epochs=1", "training.val_every=10"]


@pytest.mark.parametrize("kind", list(SPOILERS))
def test_default_is_a_clear_error_naming_the_file(tiny_data, tmp_path, kind):
    root = _copy(tiny_data, tmp_path / "data")
    fid = _split(root, "train")[1]
    bad = SPOILERS[kind](root, fid)
    with pytest.raises(DataError) as err:
        train(config.load("tiny", RUN), root, tmp_path / "run", progress=False, print_summary=False)
    msg = str(err.value)
    assert "\n" not in msg
    if kind == "missing_image":
        assert f"frame {fid} has no image" in msg and str(root) in msg
    else:
        assert str(bad) in msg
    assert "data.on_error: skip" in msg


def test_skip_leaves_bad_frames_out_of_their_batch(tiny_data, tmp_path):
    root = _copy(tiny_data, tmp_path / "data")
    ids = _split(root, "train")
    corrupt_bin(root, ids[0])
    missing_image(root, ids[2])
    cfg = config.load("tiny", ["data.on_error=skip"])
    ds = open_dataset(root, cfg)
    dataset = FrameDataset(ds, ids, Pipeline(cfg, train=True), seed=0)
    loaded = collate_items([dataset[i] for i in range(4)])
    assert loaded.frame_ids == [ids[1], ids[3]]
    assert [m.frame_id for m in loaded.batch.meta] == [ids[1], ids[3]] and loaded.batch.batch_size == 2
    assert [e[0] for e in loaded.errors] == [ids[0], ids[2]]
    assert str(_bin(root, ids[0])) == loaded.errors[0][1]

    log = SkipLog("skip")
    log.handle(loaded.errors)
    log.handle(loaded.errors)
    assert log.counts == {ids[0]: 2, ids[2]: 2} and log.total == 4
    assert log.report()[0].startswith("skipped 2 bad frame(s), 4 time(s)")


def test_skip_in_training_and_validation_counts_and_reports(tiny_data, tmp_path, capsys):
    root = _copy(tiny_data, tmp_path / "data")
    train_ids, val_ids = _split(root, "train"), _split(root, "val")
    corrupt_bin(root, train_ids[0])
    nan_points(root, train_ids[3])
    missing_image(root, val_ids[1])
    epochs = 2
    cfg = config.load("tiny", ["data.on_error=skip", f"training.epochs={epochs}", "training.val_every=10"])
    result = train(cfg, root, tmp_path / "run", progress=False)
    out = capsys.readouterr().out
    skipped = result.skipped["by_frame"]
    assert set(skipped) == {train_ids[0], train_ids[3], val_ids[1]}
    assert skipped[train_ids[0]]["count"] == epochs and skipped[val_ids[1]]["count"] == 1
    assert str(_bin(root, train_ids[3])) in skipped[train_ids[3]]["error"]
    assert "skipped 3 bad frame(s), 5 time(s)" in out
    # the validation scored the frames that loaded, and no other
    assert result.last_val["frames"] == len(val_ids) - 1
    written = sorted(p.stem for p in (tmp_path / "run" / "val_detections").glob("*.txt"))
    assert written == sorted(set(val_ids) - {val_ids[1]})


def _no_label(fid: str, purpose: str) -> str:
    return f"frame {fid} has no label file (label_2/{fid}.txt) {purpose}"


@pytest.fixture(scope="module")
def stage1_checkpoint(tmp_path_factory) -> Path:
    """An untrained tiny stage-1 checkpoint (the tests below need a model to run, not a good one)."""
    cfg = config.load("tiny")
    torch.manual_seed(0)
    model = get_stage("stage1").build_model(cfg)
    return save_checkpoint(tmp_path_factory.mktemp("ckpt") / "stage1.pt",
                           {"stage": "stage1", "model": model.state_dict(), "config": config.dump(cfg)})


def test_frame_without_label_file_is_a_bad_frame_of_its_batch(tiny_data, tmp_path):
    """Batched with labelled frames it was an unnamed collate error; now it is named and skippable like the others,
    and prediction (which needs no labels) batches it with the labelled frames."""
    root = _copy(tiny_data, tmp_path / "data")
    ids = _split(root, "train")
    missing_label(root, ids[1])
    cfg = config.load("tiny", ["data.on_error=skip"])
    ds = open_dataset(root, cfg)
    dataset = FrameDataset(ds, ids, Pipeline(cfg, train=True), seed=0, labels_for="to train on")
    loaded = collate_items([dataset[i] for i in range(3)])
    assert loaded.frame_ids == [ids[0], ids[2]] and loaded.batch.gt_boxes.shape[0] == 2
    assert loaded.errors == [(ids[1], str(root), _no_label(ids[1], "to train on"))]
    unlabelled = FrameDataset(ds, ids, Pipeline(cfg, train=False), seed=0)
    loaded = collate_items([unlabelled[i] for i in range(3)])
    assert loaded.frame_ids == ids[:3] and not loaded.errors and loaded.batch.gt_boxes is None


def test_missing_label_files_in_training_and_validation(tiny_data, tmp_path):
    root = _copy(tiny_data, tmp_path / "data").resolve()
    train_ids, val_ids = _split(root, "train"), _split(root, "val")
    missing_label(root, train_ids[2])
    missing_label(root, val_ids[1])
    with pytest.raises(DataError) as err:
        train(config.load("tiny", RUN), root, tmp_path / "run", progress=False, print_summary=False)
    assert str(err.value) == (f"{root}: {_no_label(train_ids[2], 'to train on')} "
                              "(data.on_error: skip would leave bad frames out)")
    result = train(config.load("tiny", [*RUN, "data.on_error=skip"]), root, tmp_path / "run2", progress=False,
                   print_summary=False)
    skipped = result.skipped["by_frame"]
    assert set(skipped) == {train_ids[2], val_ids[1]}
    assert skipped[val_ids[1]]["error"] == f"{root}: {_no_label(val_ids[1], 'to score against')}"
    assert result.last_val["frames"] == len(val_ids) - 1


def test_eval_names_the_frame_without_label_file_and_skips_it(stage1_checkpoint, tiny_data, tmp_path, capsys):
    root = _copy(tiny_data, tmp_path / "data")
    val_ids = _split(root, "val")
    missing_label(root, val_ids[1])
    args = ["eval", "--checkpoint", str(stage1_checkpoint), "--data", str(root), "--split", "val", "--no-progress",
            "--set", "training.eval_batch_size=4"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err == (f"m3det eval: error: {root}: {_no_label(val_ids[1], 'to score against')} "
                   "(data.on_error: skip would leave bad frames out)")
    assert main([*args, "--set", "data.on_error=skip"]) == 0
    out = capsys.readouterr().out
    assert f"{len(val_ids) - 1} frames" in out and "skipped 1 bad frame(s), 1 time(s)" in out


@pytest.mark.parametrize("line, problem", [("Car 0 0 not a label\n", "label line has 6 fields, expected 15 or 16"),
                                           ("Car 0.5 0 0 0 0 10 10 1.5 1.6 3.9 1 1.7 10 0\n",
                                            "label field 2 is 0.5, not a non-negative integer track id")])
def test_eval_checks_the_labels_first_and_skips_a_malformed_one(stage1_checkpoint, tiny_data, tmp_path, capsys,
                                                                 line, problem):
    """Evaluation reads the label files to score before it predicts; a malformed one is a bad frame (field 2
    checked as data.label_field2 reads it): an error naming the file, or skipped under on_error: skip."""
    root = _copy(tiny_data, tmp_path / "data")
    val_ids = _split(root, "val")
    bad = _label(root, val_ids[2])
    bad.write_text(line)
    args = ["eval", "--checkpoint", str(stage1_checkpoint), "--data", str(root), "--split", "val", "--no-progress",
            "--set", "training.eval_batch_size=4", "--out", str(tmp_path / "det")]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"m3det eval: error: {bad}") and problem in err and \
        err.endswith("(data.on_error: skip would leave bad frames out)") and "\n" not in err, err
    assert main([*args, "--set", "data.on_error=skip"]) == 0
    out = capsys.readouterr().out
    assert f"{len(val_ids) - 1} frames" in out and "skipped 1 bad frame(s), 1 time(s)" in out
    assert sorted(p.stem for p in (tmp_path / "det").glob("*.txt")) == sorted(set(val_ids) - {val_ids[2]})


def test_an_empty_split_is_one_clean_error(stage1_checkpoint, tiny_data, tmp_path, capsys):
    """eval, train, cache and bench misses refuse a split file that lists no frame with the same message."""
    root = _copy(tiny_data, tmp_path / "data").resolve()
    split = root / "radar" / "ImageSets" / "emptysplit.txt"
    split.write_text("\n")
    want = f"{split}: split 'emptysplit' lists no frames"
    with pytest.raises(DataError) as err:
        train(config.load("tiny", [*RUN, "training.train_split=emptysplit"]), root, tmp_path / "run",
              progress=False, print_summary=False)
    assert str(err.value) == want
    ckpt, labels = str(stage1_checkpoint), str(root / "radar" / "training" / "label_2")
    for argv in (["eval", "--checkpoint", ckpt, "--data", str(root), "--split", "emptysplit"],
                 ["cache", "--checkpoint", ckpt, "--data", str(root), "--split", "emptysplit", "--out",
                  str(tmp_path / "cache")],
                 ["bench", "misses", "--data", str(root), "--det", labels, "--split", "emptysplit"]):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert err.endswith(f"error: {want}"), err
    assert not (tmp_path / "run").exists() and not (tmp_path / "cache").exists()
