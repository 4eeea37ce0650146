"""``m3det bench accuracy``: the long accuracy benchmark (hours on a CPU: run it in the background, not in CI).

What it runs is ``configs/bench_accuracy.yaml`` (``--config FILE``; ``--set key=value`` overrides it):

1. VoD layout: synthetic data, then for each stage-1 detector (``model.detector``: camera + radar, radar only) the
   stage-2 controls table of ``configs/ablations.yaml`` through :func:`m3det.engine.ablate.run_ablation`: stage 1,
   (a) stage 1 trained on for stage 2's epochs, (b) stage 2 with n = 1, (c) history shuffled across tracks, and
   stage 2, each trained row over ``seeds`` seeds; mean +- std of the 3D mAP (entire area and corridor).
2. TJ4D layout: synthetic TJ4DRadSet-layout data, stage 1 and stage 2 (``seeds`` seeds), scored with the TJ4D
   protocol: 3D and BEV AP per class including Truck (the paper's Table III layout).

Every step continues an interrupted benchmark (finished runs are re-scored, not retrained).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from m3det.errors import ConfigError

__all__ = ["AccuracyConfig", "load_accuracy_config", "run_accuracy", "tj4d_table"]

HELP = "the long accuracy benchmark: both stage-1 detectors with and without stage 2 and the controls over seeds, " \
       "and a TJ4D-layout run (Table III layout)"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class LayoutRun(_Strict):
    preset: str
    synth: dict[str, Any] = Field(default_factory=dict)
    detectors: list[str] = Field(default_factory=lambda: ["camera_radar"])
    overrides: list[str] = Field(default_factory=list)


class AccuracyConfig(_Strict):
    seeds: int = Field(3, ge=1)
    stage2_recipe: list[str] = Field(default_factory=list)
    """Overrides both layouts share (the stage-2 recipe), applied before each layout's own ``overrides``."""
    vod: LayoutRun
    tj4d: LayoutRun | None = None

    def sets(self, layout: LayoutRun) -> list[str]:
        """The overrides a layout's runs load their preset with: ``stage2_recipe``, then the layout's own."""
        return [*self.stage2_recipe, *layout.overrides]


def load_accuracy_config(path: str | Path | None, overrides: list[str] | None = None) -> AccuracyConfig:
    from m3det.config import PRESETS_DIR, _deep_merge, parse_overrides

    p = Path(path) if path else PRESETS_DIR / "bench_accuracy.yaml"
    try:
        raw = yaml.safe_load(p.read_text()) or {}
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(f"{p}: cannot read the benchmark config ({exc.__class__.__name__})") from None
    raw = _deep_merge(raw, parse_overrides(overrides))
    try:
        acc = AccuracyConfig.model_validate(raw)
    except ValidationError as err:
        first = err.errors()[0]
        raise ConfigError(f"{p}: {'.'.join(str(x) for x in first['loc'])}: {first['msg']}") from None
    _check_runs(acc, p)
    return acc


def _check_runs(acc: AccuracyConfig, path: Path) -> None:
    """The detector config of each layout's runs (preset + ``stage2_recipe`` + ``overrides``, + ``model.detector`` for each VoD detector,
    as :func:`run_accuracy` builds them) validates now, not hours in. The ablation tables' own per-row overrides are
    checked when their rows start."""
    from m3det.config import load as load_config

    runs = [("vod", acc.vod.preset, [*acc.sets(acc.vod), f"model.detector={det}"], f" with model.detector={det}")
            for det in acc.vod.detectors]
    if acc.tj4d is not None:
        runs.append(("tj4d", acc.tj4d.preset, acc.sets(acc.tj4d), ""))
    for name, preset, overrides, what in runs:
        try:
            load_config(preset, overrides)
        except ConfigError as exc:
            raise ConfigError(f"{path}: {name}.overrides{what}: {exc}") from None


def _data(root: Path, synth: dict, seed: int = 0) -> Path:
    from m3det.data.synthetic.config import load_synth_config
    from m3det.data.synthetic.generate import generate

    if (root / "clips.json").is_file():
        return root
    generate(load_synth_config({"seed": seed, **synth}, source="bench accuracy synth"), root, workers=2,
             overwrite=True)
    return root


def _stage2_table(seeds: int):
    from m3det.engine.ablate import AblationTable, Variant

    return AblationTable(title="stage 1 vs stage 1 + M3", layout="marks", columns=["Model"], seeds=seeds,
                         per_class=True, variants=[
                             Variant(name="stage1", kind="stage1", marks=["stage 1"]),
                             Variant(name="stage1_tracked", kind="stage1_tracked",
                                     marks=["stage 1 + track continuation"],
                                     set=["tracking.continuation.enabled=true"]),
                             Variant(name="stage2", kind="stage2", marks=["stage 1 + M3"])])


def _rescore(det_dir: Path, ds, cfg) -> dict:
    from m3det.evaluation.kitti_format import frame_ids_in, read_label_folder
    from m3det.evaluation.scoring import score_labels

    fids = frame_ids_in(det_dir)
    det = read_label_folder(det_dir, fids, require_score=True)
    gt = {f: ds.raw_labels(f) for f in fids}
    return score_labels(gt, det, cfg.evaluation.protocol, cfg.evaluation).result


def tj4d_table(rows: dict[str, list[dict]], classes: list[str]) -> str:
    """Table III layout: 3D and BEV AP per class and mAP (mean +- std over the seeds of each row)."""
    from m3det.engine.ablate import mean_std

    cols = [*classes, "mAP"]
    lines = ["| Method | " + " | ".join(f"3D {c}" for c in cols) + " | " + " | ".join(f"BEV {c}" for c in cols) + " |",
             "|" + "---|" * (1 + 2 * len(cols))]
    for name, results in rows.items():
        cells = []
        for metric in ("3d", "bev"):
            for c in cols:
                m, s = mean_std([r[metric][c] for r in results])
                cells.append(f"{m:.2f}" + ("" if s is None else f" ± {s:.2f}"))
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def run_accuracy(acc: AccuracyConfig, out: str | Path, device: str | None = None, progress: bool = True,
                 jobs: int = 1) -> dict:
    """Run the benchmark into ``out``; returns the figures (also ``out/accuracy.json``) with ``markdown``.
    ``jobs``: trained runs at a time (:func:`m3det.engine.ablate.run_ablation`)."""
    from m3det.config import load as load_config
    from m3det.data.registry import open_dataset
    from m3det.engine.ablate import format_table, load_tables, run_ablation, tracked_detections_dir
    from m3det.engine.run_dir import RunDir
    from m3det.io import atomic_write_json, atomic_write_text

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    figures: dict = {"seeds": acc.seeds, "vod": {}, "tj4d": None}
    md = ["# m3det bench accuracy", ""]
    controls = load_tables()["controls"]
    data = _data(out / "data_vod", acc.vod.synth)
    for det in acc.vod.detectors:
        sets = [*acc.sets(acc.vod), f"model.detector={det}"]
        report = run_ablation("controls", controls, data, out / f"vod_{det}", config=acc.vod.preset, overrides=sets,
                              seeds=acc.seeds, device=device, progress=progress, jobs=jobs)
        figures["vod"][det] = report.as_dict()
        md += [f"## VoD layout, stage 1 = {det}", "", format_table(report), ""]
    if acc.tj4d is not None:
        data = _data(out / "data_tj4d", acc.tj4d.synth)
        sets = acc.sets(acc.tj4d)
        report = run_ablation("table3", _stage2_table(acc.seeds), data, out / "tj4d", config=acc.tj4d.preset,
                              overrides=sets, seeds=acc.seeds, device=device, progress=progress, jobs=jobs)
        cfg = load_config(acc.tj4d.preset, sets)
        ds = open_dataset(data, cfg, load_images=False)
        by_name = {r.variant.name: r for r in report.results}
        rows = {"Stage 1": [_rescore(out / "tj4d" / "stage1_val_detections", ds, cfg)],
                "Stage 1 + track continuation": [_rescore(tracked_detections_dir(out / "tj4d", "stage1_tracked"),
                                                          ds, cfg)],
                "Stage 1 + M3": [_rescore(RunDir(Path(d)).val_detections, ds, cfg)
                                 for d in by_name["stage2"].run_dirs]}
        figures["tj4d"] = {"rows": rows, "ablation": report.as_dict()}
        md += ["## TJ4D layout (Table III layout, TJ4D protocol)", "", tj4d_table(rows, list(cfg.data.classes)), ""]
    figures["markdown"] = "\n".join(md)
    atomic_write_text(out / "accuracy.md", figures["markdown"])
    atomic_write_json(out / "accuracy.json", figures)
    return figures


# ------------------------------------------------------------------------------------------------ command
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="runs/bench_accuracy", metavar="DIR",
                        help="folder of the data, runs and tables (an interrupted benchmark continues there)")
    parser.add_argument("--config", default=None, metavar="FILE",
                        help="benchmark definition (default configs/bench_accuracy.yaml)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a benchmark-config value, e.g. --set seeds=5 (repeatable)")
    parser.add_argument("--device", default="auto", help="auto (GPU when visible), cpu, cuda, ...")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--jobs", type=int, default=1, metavar="N",
                        help="trained runs at a time, one process each (the benchmark's runs use 1 thread: N = the "
                             "cores); default 1")


def run(args: argparse.Namespace) -> int:
    from m3det.io import atomic_write_json

    if args.jobs < 1:
        raise ConfigError("--jobs must be at least 1")
    acc = load_accuracy_config(args.config, args.overrides)
    figs = run_accuracy(acc, args.out, device=args.device, progress=not args.no_progress, jobs=args.jobs)
    print(figs["markdown"])
    if args.json:
        atomic_write_json(args.json, figs)
    return 0
