"""Every bad input a user can hand m3det, through the real CLI: exit code 2 and one stderr line that names the file
and the problem, never a traceback. Frame-level problems are also skippable (``data.on_error: skip``): the frame
loader returns the same error for the skip log instead of raising. And the inputs that look odd but are valid (an
empty radar frame, an unknown class name, a missing image or pose) load as documented in docs/ROBUSTNESS.md.
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import pytest
import torch

from m3det import config
from m3det.cli import main
from m3det.data.pipeline import Pipeline, collate
from m3det.data.registry import open_dataset
from m3det.engine.frames import FrameDataset, SkipLog
from m3det.errors import DataError
from m3det.models.baseline import build_detector
from m3det.tracking.ego_motion import WorldFrame

VOD_FRAME = "00549"
TJ4D_FRAME = "070070"
VOD_FEATURES = 7
TJ4D_FEATURES = 8


# ------------------------------------------------------------------------------------------------ file helpers
def vod_file(root: Path, sub: str, ext: str, fid: str = VOD_FRAME) -> Path:
    return root / "radar" / "training" / sub / f"{fid}.{ext}"


def tj4d_file(root: Path, sub: str, ext: str, fid: str = TJ4D_FRAME) -> Path:
    return root / "training" / sub / f"{fid}.{ext}"


def edit_points(path: Path, features: int, row: int, col: int, value: float) -> Path:
    pts = np.fromfile(path, dtype="<f4").reshape(-1, features)
    pts[row, col] = value
    pts.tofile(path)
    return path


def edit_line(path: Path, lineno: int, change: Callable[[list[str]], list[str]]) -> Path:
    """Apply ``change`` to the whitespace-split fields of line ``lineno`` (1-based)."""
    lines = path.read_text().splitlines()
    lines[lineno - 1] = " ".join(change(lines[lineno - 1].split()))
    path.write_text("\n".join(lines) + "\n")
    return path


def edit_calib_key(path: Path, key: str, values: str | None) -> Path:
    """Replace the values of ``key`` (None: drop the line)."""
    out = []
    for line in path.read_text().splitlines():
        if line.split(":")[0].strip() == key:
            if values is None:
                continue
            line = f"{key}: {values}"
        out.append(line)
    path.write_text("\n".join(out) + "\n")
    return path


def edit_pose(path: Path, key: str, change: Callable[[list[float]], list | None]) -> Path:
    """Rewrite the pose line holding ``key`` (None from ``change``: drop the line)."""
    out = []
    for line in path.read_text().splitlines():
        obj = json.loads(line)
        if key in obj:
            new = change(obj[key])
            if new is None:
                continue
            line = json.dumps({key: new})
        out.append(line)
    path.write_text("\n".join(out) + "\n")
    return path


def set_field(index: int, value: str) -> Callable[[list[str]], list[str]]:
    def change(fields: list[str]) -> list[str]:
        fields[index] = value
        return fields
    return change


def write(path: Path, data: bytes | str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(data, str):
        path.write_text(data)
    else:
        path.write_bytes(data)
    return path


def write_config(path: Path, text: str) -> Path:
    return write(path, f"base: {config.resolve_preset('vod').resolve()}\n" + text)


# ---------------------------------------------------------------------------------------------------- the table
@dataclass
class Case:
    """One bad input: ``spoil(root, tmp)`` damages a copy of a fixture and returns the file the error must name;
    ``argv(root, tmp)`` is the command line; ``problem`` a fragment of the expected message."""

    name: str
    dataset: str  # "vod" or "tj4d": which fixture copy
    spoil: Callable[[Path, Path], Path]
    problem: str
    argv: Callable[[Path, Path], list[str]] | None = None
    frame_level: bool = True
    """The problem is in one frame's files, so ``data.on_error: skip`` can leave that frame out."""


def inspect_vod(root: Path, tmp: Path) -> list[str]:
    return ["inspect", str(root), "--frame", VOD_FRAME]


def inspect_tj4d(root: Path, tmp: Path) -> list[str]:
    return ["inspect", str(root), "--frame", TJ4D_FRAME]


def summary(root: Path, tmp: Path) -> list[str]:
    return ["inspect", str(root)]


def with_config(name: str) -> Callable[[Path, Path], list[str]]:
    def argv(root: Path, tmp: Path) -> list[str]:
        return ["inspect", str(root), "--frame", VOD_FRAME, "--config", str(tmp / name)]
    return argv


def with_set(item: str) -> Callable[[Path, Path], list[str]]:
    def argv(root: Path, tmp: Path) -> list[str]:
        return ["inspect", str(root), "--frame", VOD_FRAME, "--set", item]
    return argv


def track_vod(root: Path, tmp: Path) -> list[str]:
    return ["track", "--data", str(root), "--det", str(tmp / "det"), "--world-frame", "pose"]


def score_vod(root: Path, tmp: Path) -> list[str]:
    return ["score", "--gt", str(root / "radar" / "training" / "label_2"), "--det", str(tmp / "det")]


def det_folder(root: Path, tmp: Path) -> Path:
    """Detections = the VoD labels (16 fields, score last), one file per frame."""
    det = tmp / "det"
    det.mkdir()
    for p in (root / "radar" / "training" / "label_2").glob("*.txt"):
        (det / p.name).write_text(p.read_text())
    return det


def _missing_pose(root: Path, tmp: Path) -> Path:
    det_folder(root, tmp)
    path = vod_file(root, "pose", "json")
    path.unlink()
    return path


def _det_line(change: Callable[[list[str]], list[str]]) -> Callable[[Path, Path], Path]:
    def spoil(root: Path, tmp: Path) -> Path:
        return edit_line(det_folder(root, tmp) / f"{VOD_FRAME}.txt", 2, change)
    return spoil


def _sidecar(root: Path, tmp: Path) -> Path:
    return write(root / "clips.json", '{"format": "m3det-clips/1", "dataset": "vod",')


def _split_missing_frame(root: Path, tmp: Path) -> Path:
    return write(root / "ImageSets" / "train.txt", f"{TJ4D_FRAME}\n079999\n")


def _split_not_text(root: Path, tmp: Path) -> Path:
    return write(root / "ImageSets" / "val.txt", b"\xff\xfe\x00070071\n")


CASES = [
    # radar .bin
    Case("bin_truncated", "vod", lambda r, t: write(vod_file(r, "velodyne", "bin"),
                                                      vod_file(r, "velodyne", "bin").read_bytes()[:-5]),
         "is not a multiple of 28", inspect_vod),
    Case("bin_odd_size", "tj4d", lambda r, t: write(tj4d_file(r, "velodyne", "bin"),
                                                      tj4d_file(r, "velodyne", "bin").read_bytes() + b"\0\0\0"),
         "is not a multiple of 32", inspect_tj4d),
    Case("bin_nan", "vod", lambda r, t: edit_points(vod_file(r, "velodyne", "bin"), VOD_FEATURES, 3, 0, np.nan),
         "point 3 has a non-finite x", inspect_vod),
    Case("bin_inf", "tj4d", lambda r, t: edit_points(tj4d_file(r, "velodyne", "bin"), TJ4D_FEATURES, 5, 3, np.inf),
         "point 5 has a non-finite v_r", inspect_tj4d),
    # image
    Case("image_corrupt", "vod", lambda r, t: write(vod_file(r, "image_2", "jpg"), b"not a jpeg at all" * 10),
         "not a readable image", inspect_vod),
    Case("image_empty", "vod", lambda r, t: write(vod_file(r, "image_2", "jpg"), b""),
         "not a readable image", inspect_vod),
    # calibration
    Case("calib_missing_key", "vod", lambda r, t: edit_calib_key(vod_file(r, "calib", "txt"), "P2", None),
         "P2: missing (expected 12 values)", inspect_vod),
    Case("calib_missing_key_tj4d", "tj4d",
         lambda r, t: edit_calib_key(tj4d_file(r, "calib", "txt"), "Tr_velo_to_cam", None),
         "Tr_velo_to_cam: missing", inspect_tj4d),
    Case("calib_short_key", "vod", lambda r, t: edit_calib_key(vod_file(r, "calib", "txt"), "R0_rect", "1 0 0 0 1 0"),
         "R0_rect: has 6 values, expected 9", inspect_vod),
    Case("calib_singular_R0", "vod", lambda r, t: edit_calib_key(vod_file(r, "calib", "txt"), "R0_rect", "0 " * 9),
         "R0_rect: not a rigid transform", inspect_vod),
    Case("calib_singular_P2", "vod", lambda r, t: edit_calib_key(vod_file(r, "calib", "txt"), "P2", "0 " * 12),
         "P2: the 3x3 camera block is singular", inspect_vod),
    Case("calib_not_numeric", "tj4d", lambda r, t: edit_calib_key(tj4d_file(r, "calib", "txt"), "P2", "1 2 x"),
         "P2: non-numeric value", inspect_tj4d),
    Case("calib_not_text", "vod", lambda r, t: write(vod_file(r, "calib", "txt"), b"\xff\xfeP2: 1"),
         "cannot read calibration", inspect_vod),
    # pose
    Case("pose_not_json", "vod", lambda r, t: write(vod_file(r, "pose", "json"), '{"odomToCamera": [1, 2,\n'),
         "pose line is not a JSON object", inspect_vod),
    Case("pose_missing_odom", "vod",
         lambda r, t: edit_pose(vod_file(r, "pose", "json"), "odomToCamera", lambda m: None),
         "odomToCamera: missing", inspect_vod),
    Case("pose_wrong_count", "vod",
         lambda r, t: edit_pose(vod_file(r, "pose", "json"), "odomToCamera", lambda m: m[:15]),
         "odomToCamera: expected 16 finite numbers", inspect_vod),
    Case("pose_not_rigid", "vod",
         lambda r, t: edit_pose(vod_file(r, "pose", "json"), "odomToCamera", lambda m: [2 * v for v in m]),
         "odomToCamera: not a rigid transform", inspect_vod),
    Case("pose_missing_for_tracking", "vod", _missing_pose, "frame 00549 has no pose", track_vod),
    # labels
    Case("label_too_few_fields", "vod", lambda r, t: edit_line(vod_file(r, "label_2", "txt"), 2, lambda f: f[:12]),
         ":2: label line has 12 fields, expected 15 or 16", inspect_vod),
    Case("label_too_many_fields", "tj4d",
         lambda r, t: edit_line(tj4d_file(r, "label_2", "txt"), 1, lambda f: f + ["0.9", "7"]),
         ":1: label line has 17 fields, expected 15 or 16", inspect_tj4d),
    Case("label_not_a_number", "vod", lambda r, t: edit_line(vod_file(r, "label_2", "txt"), 3, set_field(11, "1,5")),
         ":3: label field 12 is not a number: '1,5'", inspect_vod),
    Case("label_nan", "vod", lambda r, t: edit_line(vod_file(r, "label_2", "txt"), 1, set_field(13, "nan")),
         ":1: label line has a non-finite number", inspect_vod),
    Case("label_zero_size", "tj4d", lambda r, t: edit_line(tj4d_file(r, "label_2", "txt"), 2, set_field(9, "0")),
         ":2: label dimensions h w l (fields 9-11) must be positive", inspect_tj4d),
    Case("label_bad_moving_flag", "vod", lambda r, t: edit_line(vod_file(r, "label_2", "txt"), 1, set_field(1, "7")),
         ":1: label field 2 is 7, not a 0/1 moving flag", inspect_vod),
    Case("label_in_dataset_summary", "tj4d",
         lambda r, t: edit_line(tj4d_file(r, "label_2", "txt", "070090"), 1, lambda f: f[:3]),
         ":1: label line has 3 fields", summary),
    # KITTI detection files (evaluation and tracking inputs)
    Case("det_line_without_score", "vod", _det_line(lambda f: f[:15]),
         ":2: detection line (score last) has 15 fields, expected 16", score_vod, frame_level=False),
    Case("det_line_not_a_number", "vod", _det_line(set_field(15, "high")),
         ":2: label field 16 is not a number: 'high'", track_vod, frame_level=False),
    # dataset-level files: no single frame to skip
    Case("frame_not_in_dataset", "vod", lambda r, t: r, "frame 99999 is not in the dataset",
         lambda r, t: ["inspect", str(r), "--frame", "99999"], frame_level=False),
    Case("sidecar_not_json", "vod", _sidecar, "not valid JSON", inspect_vod, frame_level=False),
    Case("split_names_missing_frame", "tj4d", _split_missing_frame,
         ":2: split 'train' lists frame 079999, which is not in the dataset", summary, frame_level=False),
    Case("split_not_text", "tj4d", _split_not_text, "cannot read split file", summary, frame_level=False),
    # config
    Case("config_wrong_type", "vod",
         lambda r, t: write_config(t / "bad.yaml", "data:\n  frame_period_s: fast\n"),
         "data.frame_period_s: Input should be a valid number", with_config("bad.yaml"), frame_level=False),
    Case("config_unknown_key", "vod", lambda r, t: write_config(t / "bad.yaml", "data:\n  frame_rate: 10\n"),
         "data.frame_rate: unknown key", with_config("bad.yaml"), frame_level=False),
    Case("config_not_yaml", "vod", lambda r, t: write(t / "bad.yaml", "data: [1, 2\n"),
         "not valid YAML", with_config("bad.yaml"), frame_level=False),
    Case("config_not_text", "vod", lambda r, t: write(t / "bad.yaml", b"data:\n  \xff\xfe: 1\n"),
         "not UTF-8 text", with_config("bad.yaml"), frame_level=False),
    Case("set_wrong_type", "vod", lambda r, t: "--set data.max_gap_s=soon",  # the override is named, not the preset
         "data.max_gap_s: Input should be a valid number", with_set("data.max_gap_s=soon"), frame_level=False),
]


@pytest.fixture
def copies(vod_copy: Path, tj4d_copy: Path) -> dict[str, Path]:
    return {"vod": vod_copy, "tj4d": tj4d_copy}


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_bad_input_is_one_line_naming_the_file_exit_2(case: Case, copies, tmp_path, capsys):
    root = copies[case.dataset]
    bad = case.spoil(root, tmp_path)
    capsys.readouterr()
    code = main(case.argv(root, tmp_path))
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    line = lines[0]
    assert line.startswith(f"m3det {case.argv(root, tmp_path)[0]}: error: "), line
    assert str(bad) in line, line
    assert case.problem in line, line


FRAME_CASES = [c for c in CASES if c.frame_level and c.argv in (inspect_vod, inspect_tj4d)]


@pytest.mark.parametrize("case", FRAME_CASES, ids=[c.name for c in FRAME_CASES])
def test_frame_level_problems_are_skippable(case: Case, copies, tmp_path):
    """Under ``data.on_error: skip`` the loader hands the same error to the skip log, which counts it."""
    root = copies[case.dataset]
    bad = case.spoil(root, tmp_path)
    fid = VOD_FRAME if case.dataset == "vod" else TJ4D_FRAME
    overrides = ["data.on_error=skip", "data.fov_points_only=false"]
    if case.dataset == "vod":
        cfg = config.load("tiny", overrides + ["data.label_field2=moving"])
    else:  # no images there: the radar-only detector
        cfg = config.load("tj4d", overrides + ["model.detector=radar_only"])
    ds = open_dataset(root, cfg)
    item = FrameDataset(ds, [fid], Pipeline(cfg, train=False), seed=0, labels_for="to score against")[0]
    assert item.sample is None and item.error is not None
    path, problem = item.error
    # the site: the file, with the line where the reader names one (kept in the skip log's message)
    assert (path == str(bad) or path.startswith(f"{bad}:")) and \
        case.problem.split(": ", 1)[-1].lstrip(":0123456789 ") in problem
    log = SkipLog("skip")
    log.handle([(fid, path, problem)])
    assert log.total == 1 and str(bad) in log.messages[fid]
    with pytest.raises(DataError, match="data.on_error: skip"):
        SkipLog("raise").handle([(fid, path, problem)])


def test_console_script_prints_no_traceback(vod_copy):
    """The installed entry point end to end (a fresh interpreter, so nothing is caught by the test harness)."""
    bad = write(vod_file(vod_copy, "velodyne", "bin"), b"\0" * 30)
    proc = subprocess.run([sys.executable, "-m", "m3det.cli", "inspect", str(vod_copy), "--frame", VOD_FRAME],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.splitlines() == [f"m3det inspect: error: {bad}: 30 bytes is not a multiple of 28 "
                                        f"(float32 x 7 features)"]


# ------------------------------------------------------------------------------------- odd inputs that are valid
def test_empty_radar_frame_is_a_valid_zero_point_frame(vod_copy, capsys):
    write(vod_file(vod_copy, "velodyne", "bin"), b"")
    assert main(["inspect", str(vod_copy), "--frame", VOD_FRAME]) == 0
    assert "points 0" in capsys.readouterr().out
    cfg = config.load("tiny", ["data.label_field2=moving"])
    ds = open_dataset(vod_copy, cfg)
    frame = ds.read(VOD_FRAME)
    assert frame.points.shape == (0, VOD_FEATURES) and frame.points.dtype == np.float32
    assert ds.num_points(VOD_FRAME) == 0
    batch = collate([Pipeline(cfg, train=False)(frame)])
    assert batch.points.shape == (0, len(cfg.data.used_features))
    torch.manual_seed(0)
    model = build_detector(cfg)
    with torch.no_grad():
        out = model.eval()(batch)  # the camera branch alone still gives maps and (possibly no) detections
    assert torch.isfinite(out.global_bev).all() and torch.isfinite(out.detections.boxes).all()
    model.train()
    loss = model(batch, decode=False).losses.total
    assert torch.isfinite(loss)


def test_unknown_class_is_kept_as_written_and_not_trained_on(vod_copy, capsys):
    label = edit_line(vod_file(vod_copy, "label_2", "txt"), 1, set_field(0, "Hovercraft"))
    assert main(["inspect", str(vod_copy), "--frame", VOD_FRAME, "--json"]) == 0
    counts = json.loads(capsys.readouterr().out)["labels"]
    assert counts["Hovercraft"] == 1
    cfg = config.load("tiny", ["data.label_field2=moving"])
    frame = open_dataset(vod_copy, cfg).read(VOD_FRAME)
    trained = [n for n in frame.labels.names if n in cfg.data.classes]
    sample = Pipeline(cfg, train=False)(frame)
    assert len(sample.gt_labels) <= len(trained) and "Hovercraft" in set(frame.labels.names)
    # mapped by data.class_map, it is trained on as that class
    mapped = config.load("tiny", ["data.label_field2=moving", "data.class_map={Hovercraft: Car}"])
    n_car = int((Pipeline(cfg, train=False)(frame).gt_labels == 0).sum())
    n_car_mapped = int((Pipeline(mapped, train=False)(frame).gt_labels == 0).sum())
    assert label.is_file() and n_car_mapped == n_car + 1


def test_missing_image_is_no_image_for_the_reader_and_an_error_for_a_camera_model(vod_copy, capsys):
    image = vod_file(vod_copy, "image_2", "jpg")
    image.unlink()
    cfg = config.load("tiny", ["data.label_field2=moving", "data.fov_points_only=false"])
    ds = open_dataset(vod_copy, cfg)
    assert ds.read(VOD_FRAME).image is None
    assert main(["inspect", str(vod_copy), "--frame", VOD_FRAME]) == 0
    assert "image none" in capsys.readouterr().out
    item = FrameDataset(ds, [VOD_FRAME], Pipeline(cfg, train=False), seed=0)[0]
    assert item.error is not None and "has no image (image_2/00549.jpg or .png)" in item.error[1]
    assert item.error[0] == str(vod_copy)


def test_missing_pose_is_no_pose_for_the_reader_and_names_the_file_for_tracking(vod_copy, capsys):
    pose = vod_file(vod_copy, "pose", "json")
    pose.unlink()
    assert main(["inspect", str(vod_copy), "--frame", VOD_FRAME]) == 0
    assert "pose none" in capsys.readouterr().out
    frame = open_dataset(vod_copy, config.load("vod")).read(VOD_FRAME)
    assert frame.pose is None
    with pytest.raises(DataError) as err:
        WorldFrame("pose", config.load("vod").tracking).pose(frame)
    assert err.value.path == str(pose)
    assert WorldFrame("sensor", config.load("vod").tracking).pose(frame).tolist() == np.eye(4).tolist()
