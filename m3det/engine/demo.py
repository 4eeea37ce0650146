"""``m3det demo``: the whole method end to end on synthetic data, into one folder with a report.

Steps (each long one shows a progress bar): generate the synthetic dataset (``configs/demo.yaml``'s knobs), train
the camera + radar stage 1, build the stage-2 cache of the train split, train stage 2 from it, score both stages'
validation detections with the VoD protocol and the distance and lighting breakdowns, stream one validation clip
through :class:`~m3det.engine.stream.M3Detector` (pictures, and the speed of stage 1 alone and with M3 on it), and
write ``report.md`` and ``report.json`` (:mod:`m3det.viz.report`).

Layout of ``OUT``::

    OUT/data/      the synthetic dataset          OUT/stage1/   stage-1 run (m3det train)
    OUT/cache/     the stage-2 cache               OUT/stage2/   stage-2 run (m3det train --stage stage2)
    OUT/report.md  OUT/report.json  OUT/figures/*.png

A demo folder is redone from scratch on every run (its four step folders are replaced), so a re-run with the
same seed gives the same numbers (CPU, one torch thread). ``OUT/.m3det-demo`` marks a demo folder: a folder that
holds one of the step folders without it (someone's own ``data/``) is refused, and nothing in it is removed.
"""

from __future__ import annotations

import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from tqdm import tqdm

from m3det import config as config_mod
from m3det.config import Config
from m3det.errors import ConfigError, OutputError
from m3det.io import atomic_write_text

__all__ = ["DemoConfig", "load_demo_config", "StreamedFrame", "StageScores", "DemoResult", "run_demo",
           "score_run", "stream_clip", "DEMO_CONFIG"]

DEMO_CONFIG = config_mod.PRESETS_DIR / "demo.yaml"
STEP_DIRS = ("data", "stage1", "cache", "stage2")
DEMO_MARKER = ".m3det-demo"
"""Written into OUT by the demo: the step folders are replaced on a rerun only where it is there."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class DemoReportConfig(_Strict):
    bev_frames: int = Field(3, ge=1)
    image_frames: int = Field(2, ge=0)
    trajectory_frames: int = Field(5, ge=1)


class DemoSpeedConfig(_Strict):
    warmup: int = Field(5, ge=0)
    frames: int = Field(30, ge=1)
    threads: int = Field(1, ge=1)


class DemoConfig(_Strict):
    """``configs/demo.yaml``: the preset, the synthetic data knobs and the per-stage ``--set`` overrides."""

    preset: str = "synthetic"
    synth: dict[str, Any] = Field(default_factory=dict)
    workers: int = Field(2, ge=1)
    overrides: list[str] = Field(default_factory=list)
    stage1: list[str] = Field(default_factory=list)
    stage2: list[str] = Field(default_factory=list)
    report: DemoReportConfig = Field(default_factory=DemoReportConfig)
    speed: DemoSpeedConfig = Field(default_factory=DemoSpeedConfig)

    def stage_config(self, stage: str, seed: int) -> Config:
        extra = self.stage1 if stage == "stage1" else self.stage2
        return config_mod.load(self.preset, [*self.overrides, *extra, f"training.seed={seed}"])


def load_demo_config(path: str | Path | None = None, overrides: list[str] | None = None) -> DemoConfig:
    """Read and validate a demo config (default ``configs/demo.yaml``); ``--set`` overrides apply on top."""
    p = Path(path) if path else DEMO_CONFIG
    try:
        raw = yaml.safe_load(p.read_text()) or {}
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read demo config ({exc.strerror})") from None
    except yaml.YAMLError:
        raise ConfigError(f"{p}: not valid YAML") from None
    raw = config_mod._deep_merge(raw, config_mod.parse_overrides(overrides))
    try:
        return DemoConfig.model_validate(raw)
    except ValidationError as err:
        first = err.errors()[0]
        loc = ".".join(str(v) for v in first["loc"])
        msg = "unknown key" if first["type"] == "extra_forbidden" else first["msg"]
        raise ConfigError(f"{p}: {loc}: {msg}") from None


# ------------------------------------------------------------------------------------------------- scoring
@dataclass
class StageScores:
    """One stage's validation, scored with the breakdowns: the VoD result dict and its headline."""

    result: dict
    headline: dict
    frames: int


def score_run(run_dir: Path, ds, cfg: Config) -> StageScores:
    """Score a finished run's last validation detections (``RUN_DIR/val_detections``, the files ``m3det score``
    reads) against the dataset's labels, with the distance and lighting breakdowns."""
    from m3det.data.sidecar import SIDECAR_NAME
    from m3det.engine.evaluate import headline
    from m3det.evaluation.kitti_format import frame_ids_in, read_label_folder
    from m3det.evaluation.scoring import score_labels

    det_dir = run_dir / "val_detections"
    fids = frame_ids_in(det_dir)
    det = read_label_folder(det_dir, fids, require_score=True)
    gt = {f: ds.raw_labels(f) for f in fids}
    clips = ds.root / SIDECAR_NAME
    report = score_labels(gt, det, cfg.evaluation.protocol, cfg.evaluation, ("distance", "lighting"),
                          clips=clips if clips.is_file() else None)
    return StageScores(report.result, headline(report), len(fids))


# ----------------------------------------------------------------------------------------------- streaming
@dataclass
class StreamedFrame:
    """One streamed frame as the report draws it (boxes in the frame's own radar frame).

    Attributes:
        track_ids: ``[R]`` the tracks stage 2 refined; track_xy: ``[R, 2]`` their reference centres (sensor frame).
    """

    frame: Any
    stage1: Any
    stage2: Any
    track_ids: np.ndarray
    track_xy: np.ndarray
    track_labels: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))


@torch.no_grad()
def stream_clip(model, frames: list, cfg: Config, progress: bool = True) -> list[StreamedFrame]:
    """Stream ``frames`` (one clip, time order) through the model; keep each frame's stage-1 boxes (above
    ``model.head.score_threshold``), the stream's output boxes (:meth:`~m3det.engine.stream.M3Detector.step`) and
    the tracker's record."""
    from m3det.engine.evaluate import to_frame_boxes

    thr = cfg.model.head.score_threshold
    classes = list(cfg.data.classes)
    model.eval()
    model.reset()
    out = []
    for frame in tqdm(frames, desc="stream clip", disable=not progress, leave=False, dynamic_ncols=True):
        dets, batch, s1 = model.step_outputs(frame)
        tracks = model.bank.records[-1]
        aug = batch.radar_aug[0]
        boxes1 = to_frame_boxes(s1.detections.above(thr), aug, classes)
        boxes2 = to_frame_boxes(dets, aug, classes)  # the stream's output set (already cut)
        xy = np.asarray(tracks.boxes_ego, dtype=np.float64)[:, :2]
        out.append(StreamedFrame(frame, boxes1, boxes2, np.asarray(tracks.track_ids), xy))
    return out


# -------------------------------------------------------------------------------------------------- driver
@dataclass
class DemoResult:
    out: Path
    seed: int
    seconds: float
    step_seconds: dict[str, float]
    report_md: Path
    report_json: Path


def _log(msg: str) -> None:
    print(f"[demo] {msg}", file=sys.stderr, flush=True)


def _is_demo_folder(out: Path) -> bool:
    """``out`` is marked as a demo's, or holds the report of a demo from before the marker."""
    if (out / DEMO_MARKER).is_file():
        return True
    report = out / "report.md"
    try:
        return report.is_file() and report.read_text(errors="replace").startswith("# m3det demo")
    except OSError:
        return False


def run_demo(demo: DemoConfig, out: str | Path, seed: int | None = None, progress: bool = True,
             device: str = "cpu") -> DemoResult:
    """Run every step into ``out`` (module docstring) and write the report."""
    from m3det.data.pipeline import Pipeline
    from m3det.data.registry import open_dataset
    from m3det.data.synthetic.config import load_synth_config
    from m3det.data.synthetic.generate import generate
    from m3det.engine.bench_speed import measure_speed
    from m3det.engine.cache import run_cache
    from m3det.engine.distributed import resolve_device
    from m3det.engine.restore import restore_model
    from m3det.engine.stream import stream_order
    from m3det.engine.train import train
    from m3det.viz.report import write_report

    dev = resolve_device(device)  # a bad --device fails before the data is generated and old steps removed
    seed = int(demo.synth.get("seed", 0) if seed is None else seed)
    out = Path(out)
    present = [name for name in STEP_DIRS if (out / name).exists()]
    if present and not _is_demo_folder(out):  # e.g. the user's own data/: never deleted
        raise OutputError(f"{out}: holds {present[0]}/ but is not a demo folder (no {DEMO_MARKER}); a demo replaces "
                          f"its {', '.join(STEP_DIRS)} folders: choose a new or empty folder")
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / DEMO_MARKER, f"m3det demo folder: a rerun replaces {', '.join(STEP_DIRS)}\n")
    for name in present:
        shutil.rmtree(out / name)
    t_all = time.perf_counter()
    steps: dict[str, float] = {}
    cfg1, cfg2 = demo.stage_config("stage1", seed), demo.stage_config("stage2", seed)
    if cfg1.training.num_threads:
        torch.set_num_threads(cfg1.training.num_threads)

    t = time.perf_counter()
    synth = load_synth_config({**demo.synth, "seed": seed}, source="demo config synth")
    bar = tqdm(total=synth.clips, desc="synth clips", disable=not progress, dynamic_ncols=True, file=sys.stderr)

    def tick(done: int, total: int) -> None:
        bar.update(done - bar.n)

    gen = generate(synth, out / "data", workers=demo.workers, overwrite=True, progress=tick)
    bar.close()
    steps["synth"] = time.perf_counter() - t
    _log(f"data: {gen.clips} clips x {gen.frames // max(gen.clips, 1)} frames in {steps['synth']:.0f} s")

    t = time.perf_counter()
    r1 = train(cfg1, out / "data", out / "stage1", "stage1", device=device, progress=progress, print_summary=False)
    steps["train_stage1"] = time.perf_counter() - t
    _log(f"stage 1: {r1.steps} steps in {steps['train_stage1']:.0f} s, val 3D mAP {r1.best and r1.best['value']:.2f}")

    t = time.perf_counter()
    ckpt1 = out / "stage1" / "checkpoints" / "best.pt"
    run_cache(cfg1, ckpt1, out / "data", out / "cache", device=device, overwrite=True, progress=progress)
    steps["cache"] = time.perf_counter() - t

    t = time.perf_counter()
    r2 = train(cfg2, out / "data", out / "stage2", "stage2", device=device, progress=progress, print_summary=False,
               cache=out / "cache")
    steps["train_stage2"] = time.perf_counter() - t
    _log(f"stage 2: {r2.steps} steps in {steps['train_stage2']:.0f} s, val 3D mAP {r2.best and r2.best['value']:.2f}")

    t = time.perf_counter()
    ds = open_dataset(out / "data", cfg2, load_images=Pipeline(cfg2, train=False).use_camera)
    scores = {"stage1": score_run(out / "stage1", ds, cfg1), "stage2": score_run(out / "stage2", ds, cfg2)}
    steps["score"] = time.perf_counter() - t

    t = time.perf_counter()
    model = restore_model(cfg2, out / "stage2" / "checkpoints" / "best.pt", dev).model
    clips = stream_order(ds, ds.frame_ids(cfg2.training.val_split))
    clip_name, fids = max(clips, key=lambda c: len(c[1]))
    frames = [ds.read(f) for f in fids]
    streamed = stream_clip(model, frames, cfg2, progress)
    steps["stream"] = time.perf_counter() - t

    t = time.perf_counter()
    sp = demo.speed
    speed = measure_speed(model, frames[: sp.warmup + sp.frames], cfg2, dev, min(sp.warmup, len(frames) - 1),
                          sp.threads, weights="demo stage 2", progress=progress)
    steps["speed"] = time.perf_counter() - t

    t = time.perf_counter()
    steps["total_before_report"] = time.perf_counter() - t_all
    md, js = write_report(out, demo=demo, seed=seed, cfg=cfg2, scores=scores, speed=speed, streamed=streamed,
                          clip=clip_name, train_results={"stage1": r1, "stage2": r2}, step_seconds=steps,
                          generation=gen)
    steps["report"] = time.perf_counter() - t
    total = time.perf_counter() - t_all
    _log(f"done in {total:.0f} s: {md}")
    return DemoResult(out, seed, total, steps, md, js)
