"""``m3det bench accuracy``: the long accuracy benchmark (hours on a CPU: run it in the background, not in CI).

What it runs is ``configs/bench_accuracy.yaml`` (``--config FILE``; ``--set key=value`` overrides it):

1. VoD layout: synthetic data, then for each stage-1 detector (``model.detector``: camera + radar, radar only) the
   stage-2 controls table of ``configs/ablations.yaml`` through :func:`m3det.engine.ablate.run_ablation`: stage 1,
   (a) stage 1 trained on for stage 2's epochs, (b) stage 2 with n = 1, (c) history shuffled across tracks, and
   stage 2, each trained row over ``seeds`` seeds; mean +- std of the 3D mAP (entire area and corridor).
2. TJ4D layout: synthetic TJ4DRadSet-layout data, stage 1 and stage 2 (``seeds`` seeds), scored with the TJ4D
   protocol: 3D and BEV AP per class including Truck (the paper's Table III layout).

Each layout runs on every synthetic world of its ``worlds`` list (the synthetic seed: another world of clips, with
its own data, stage 1 and stage 2), and :func:`over_worlds` pools the rows' gains over their world's stage 1
across worlds x seeds. Each world's validation split is three clips: scored on another world's validation clips,
the same checkpoints gained 0.7 (camera + radar) and 2.4 (radar only) mAP less (docs/BENCHMARKS.md, "Stage 2 vs
stage 1", session 16), so a target is judged over worlds, not over training seeds only. ``vod.test`` names one
more world that no run trains on, with more clips held out: every checkpoint of every world is also scored on its
held-out clips (:func:`m3det.engine.ablate.score_on`), and the same summary is made of those figures.

Every step continues an interrupted benchmark (finished runs are re-scored, not retrained); world 0 keeps the
folder names of a one-world benchmark (:func:`world_dir`), so a longer ``worlds`` list continues an older one.
"""

from __future__ import annotations

import argparse
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from m3det.errors import ConfigError

__all__ = ["AccuracyConfig", "HeldOutWorld", "load_accuracy_config", "run_accuracy", "tj4d_table", "world_dir",
           "held_out_data_dir", "over_worlds", "format_over_worlds"]

HELP = "the long accuracy benchmark: both stage-1 detectors with and without stage 2 and the controls over seeds, " \
       "and a TJ4D-layout run (Table III layout)"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


def _no_seed_key(synth: dict[str, Any], where: str) -> dict[str, Any]:
    if "seed" in synth:
        raise ValueError(f"the data's seed is set by {where}, not by synth.seed")
    return synth


class HeldOutWorld(_Strict):
    """A synthetic world that no run trains on: every checkpoint of every world is also scored on its validation
    clips (:func:`m3det.engine.ablate.score_on`), which a world's settings were not chosen on either."""

    seed: int = Field(ge=0)
    synth: dict[str, Any] = Field(default_factory=dict)
    """Settings over the layout's ``synth`` (more clips, most of them held out: a bigger validation split)."""

    @field_validator("synth")
    @classmethod
    def _no_seed(cls, synth: dict[str, Any]) -> dict[str, Any]:
        return _no_seed_key(synth, "test.seed")


class LayoutRun(_Strict):
    preset: str
    synth: dict[str, Any] = Field(default_factory=dict)
    """The synthetic data's settings (``m3det synth``'s config) but its seed, which ``worlds`` gives."""
    worlds: list[int] = Field(default_factory=lambda: [0], min_length=1)
    """The synthetic seeds of the worlds the layout's tables run on, each with its own data and stage 1."""
    detectors: list[str] = Field(default_factory=lambda: ["camera_radar"])
    overrides: list[str] = Field(default_factory=list)
    test: HeldOutWorld | None = None
    """A world no run trains on, on whose held-out clips every world's checkpoints are also scored (VoD only)."""

    @field_validator("synth")
    @classmethod
    def _no_seed(cls, synth: dict[str, Any]) -> dict[str, Any]:
        return _no_seed_key(synth, "the layout's `worlds` list")

    @field_validator("worlds")
    @classmethod
    def _distinct(cls, worlds: list[int]) -> list[int]:
        if min(worlds) < 0 or len(set(worlds)) != len(worlds):
            raise ValueError(f"expected distinct non-negative synthetic seeds, got {worlds}")
        return worlds

    @model_validator(mode="after")
    def _test_is_another_world(self) -> "LayoutRun":
        if self.test is None:
            return self
        if self.test.seed in self.worlds:
            raise ValueError(f"test.seed {self.test.seed} is one of the worlds {self.worlds}: a test world is one "
                             f"that no run trains on (set another test.seed, or test: null)")
        from m3det.data.synthetic.config import load_synth_config

        try:  # now, not after the training worlds' data
            load_synth_config({**self.synth, **self.test.synth, "seed": self.test.seed}, source="test.synth")
        except ConfigError as exc:
            raise ValueError(str(exc)) from None
        return self


class AccuracyConfig(_Strict):
    seeds: int = Field(3, ge=1)
    stage2_recipe: list[str] = Field(default_factory=list)
    """Overrides both layouts share (the stage-2 recipe), applied before each layout's own ``overrides``."""
    vod: LayoutRun
    tj4d: LayoutRun | None = None

    @field_validator("tj4d", mode="before")
    @classmethod
    def _no_tj4d_test(cls, tj4d: Any) -> Any:
        if isinstance(tj4d, dict) and tj4d.get("test") is not None:
            raise ValueError("a test world is run for the VoD layout only (the TJ4D part is a figure for scale)")
        return tj4d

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


def world_dir(out: Path, name: str, world: int) -> Path:
    """``OUT/name`` for world 0 (the folder a one-world benchmark used, so a longer ``worlds`` list continues it),
    ``OUT/name_w<world>`` for the others."""
    return out / (name if world == 0 else f"{name}_w{world}")


def held_out_data_dir(out: Path, seed: int) -> Path:
    """``OUT/data_vod_test<seed>``: the test world's data (a world's scores there: ``<world folder>/test<seed>``)."""
    return out / f"data_vod_test{seed}"


def _data(root: Path, synth: dict, seed: int) -> Path:
    """The world's data in ``root``, generated unless it is there, under a lock: two benchmark processes on one
    ``--out`` (one per detector) would otherwise both generate, and the second one's rename would delete the
    folder the first already trains on."""
    from m3det.data.synthetic.config import load_synth_config
    from m3det.data.synthetic.generate import generate

    root.parent.mkdir(parents=True, exist_ok=True)
    with _exclusive(root.parent / f".{root.name}.lock"):
        if not (root / "clips.json").is_file():
            generate(load_synth_config({**synth, "seed": seed}, source="bench accuracy synth"), root, workers=2,
                     overwrite=True)
    return root


def _held_out_clips(root: Path) -> int:
    """How many clips of synthetic data ``root`` (its ``clips.json``) are held out of training."""
    import json

    return sum(c["split"] != "train" for c in json.loads((root / "clips.json").read_text())["clips"])


@contextmanager
def _exclusive(path: Path):
    """An exclusive ``flock`` on ``path`` for the block; none where the platform has no ``fcntl`` (Windows: run one
    benchmark process per ``--out`` there). The lock goes with the file's closing, a crash included."""
    try:
        import fcntl
    except ImportError:
        yield
        return
    with open(path, "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        yield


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
    """Table III layout: 3D and BEV AP per class and mAP (mean +- std over each row's runs: its seeds, on one or
    several worlds)."""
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


def over_worlds(reports: dict[int, Any]) -> dict:
    """One table's rows over several worlds (``{world: AblationReport}``, each of the same table).

    * ``rows``: each run's gain over its own world's stage 1, pooled over worlds x seeds (mean +- std, per region):
      how much a row adds, world spread included; a world with more seeds weighs more here than in ``controls``.
    * ``controls``: the table's reference row (stage 2) against each other row, within each world: ``gain`` the mean
      over the worlds of (reference mean - row mean) of that world, ``needed`` :data:`~m3det.engine.ablate.GAIN_STDS`
      times the two rows' seed spreads combined, each the within-world sample variance pooled over the worlds (a
      one-value row per world, the stage-1 checkpoint, contributes 0). Two rows of one world share its data and stage
      1, so the spread between worlds does not enter; with one world this is that world's own verdict
      (:func:`~m3det.engine.ablate.gain_needed`). Entire area (the TJ4D protocol's one region).

    Returns ``{"worlds": [w, ...] (ints), "protocol", "rows": {name: {region: {"mean", "std", "n"}}}, "reference":
    name or None, "controls": {name: {"gain", "needed", "excess", "beats"}}}`` (``needed``, ``excess`` and
    ``beats`` None without two reference runs in some world: undecidable).
    Raises:
        ValueError: the worlds' reports do not hold the same rows.
    """
    import math

    from m3det.engine.ablate import GAIN_STDS, mean_std

    first = next(iter(reports.values()))
    names = [r.variant.name for r in first.results]
    if any([r.variant.name for r in rep.results] != names for rep in reports.values()):
        raise ValueError(f"over_worlds: the worlds' tables hold different rows (expected {names} in each)")
    regions = ["eaa", "roi"] if first.protocol == "vod" else ["eaa"]
    gains: dict[str, dict[str, list[float]]] = {}
    per_world: dict[str, list[list[float]]] = {}  # row -> each world's EAA values, in the worlds' order
    for report in reports.values():
        base = next(r for r in report.results if r.variant.kind == "stage1")
        for r in report.results:
            per_world.setdefault(r.variant.name, []).append(r.values("eaa"))
            for reg in regions:
                b = mean_std(base.values(reg))[0]
                gains.setdefault(r.variant.name, {}).setdefault(reg, []).extend(v - b for v in r.values(reg))
    rows = {name: {reg: dict(zip(("mean", "std"), mean_std(v)), n=len(v)) for reg, v in by_region.items()}
            for name, by_region in gains.items()}

    def pooled_variance(worlds: list[list[float]]) -> float | None:
        dof = sum(len(v) - 1 for v in worlds)
        if dof == 0:
            return None
        return sum(sum((x - mean_std(v)[0]) ** 2 for x in v) for v in worlds) / dof

    ref = first.table.reference
    controls = {}
    if ref is not None:
        var_ref = pooled_variance(per_world[ref])
        for name, worlds in per_world.items():
            if name == ref:
                continue
            gain = sum(mean_std(a)[0] - mean_std(b)[0] for a, b in zip(per_world[ref], worlds)) / len(worlds)
            needed = None if var_ref is None else GAIN_STDS * math.sqrt(var_ref + (pooled_variance(worlds) or 0.0))
            controls[name] = {"gain": gain, "needed": needed,
                              "excess": None if needed is None else gain - needed,
                              "beats": None if needed is None else gain > needed}
    return {"worlds": list(reports), "protocol": first.protocol, "rows": rows, "reference": ref,
            "controls": controls}


def format_over_worlds(summary: dict, table: Any) -> str:
    """:func:`over_worlds`'s figures as markdown: a gain table (rows named by ``table``'s marks) and, over several
    worlds, the verdicts (one world's own table prints them already)."""
    from m3det.engine.ablate import GAIN_STDS

    marks = {v.name: ", ".join(str(m) for m in v.marks if not isinstance(m, bool)) or v.name for v in table.variants}
    vod = summary["protocol"] == "vod"
    regions = ["eaa", "roi"] if vod else ["eaa"]
    names = {"eaa": "EAA" if vod else "3D mAP", "roi": "RoI"}
    several = len(summary["worlds"]) > 1
    over = f", mean ± std over worlds × seeds (worlds {', '.join(map(str, summary['worlds']))})" if several else \
        ", mean ± std over seeds"
    lines = [f"**Gain over each world's stage 1 (3D mAP points){over}**", "",
             "| Model | " + " | ".join(f"gain {names[reg]}" for reg in regions) + " | runs |",
             "|" + "---|" * (len(regions) + 2)]
    for name, row in summary["rows"].items():
        cells = [f"{row[reg]['mean']:+.2f}" + ("" if row[reg]["std"] is None else f" ± {row[reg]['std']:.2f}")
                 for reg in regions]
        lines.append(f"| {marks[name]} | " + " | ".join(cells) + f" | {row['eaa']['n']} |")
    if several and summary["controls"]:
        lines.append("")
        for name, c in summary["controls"].items():
            word = "undecided (needs 2 reference runs in a world)" if c["beats"] is None else \
                f"{'a gain' if c['beats'] else 'no gain'} (needs > {c['needed']:.2f}: {GAIN_STDS:g} std of the seeds " \
                f"within a world)"
            lines.append(f"- {summary['reference']} vs {name}: {c['gain']:+.2f} {names['eaa']}, the worlds' mean of "
                         f"each world's difference: {word}")
    return "\n".join(lines)


def _tj4d_rows(report: Any, out: Path, ds, cfg) -> dict[str, list[dict]]:
    """The Table III rows of one TJ4D world's run (``out``): every result re-scored with the TJ4D protocol."""
    from m3det.engine.ablate import tracked_detections_dir
    from m3det.engine.run_dir import RunDir

    by_name = {r.variant.name: r for r in report.results}
    return {"Stage 1": [_rescore(out / "stage1_val_detections", ds, cfg)],
            "Stage 1 + track continuation": [_rescore(tracked_detections_dir(out, "stage1_tracked"), ds, cfg)],
            "Stage 1 + M3": [_rescore(RunDir(Path(d)).val_detections, ds, cfg) for d in by_name["stage2"].run_dirs]}


def _score_test_world(reports: dict[int, Any], layout: LayoutRun, out: Path, det: str, sets: list[str],
                      device: str | None, progress: bool, jobs: int) -> tuple[dict, list[str]]:
    """One detector's tables (``{world: AblationReport}``) scored on ``layout.test``'s held-out clips (its data
    generated when missing, ``test.synth`` over the layout's ``synth``): ``({"seed", "clips", "worlds": {"w":
    {"ablation"}}, "over_worlds"}, markdown lines)``."""
    from m3det.engine.ablate import format_table, score_on

    test = layout.test
    data = _data(held_out_data_dir(out, test.seed), {**layout.synth, **test.synth}, test.seed)
    clips = _held_out_clips(data)
    tested = {w: score_on(r, data, world_dir(out, f"vod_{det}", w) / f"test{test.seed}", sets, device=device,
                          progress=progress, jobs=jobs) for w, r in reports.items()}
    summary = over_worlds(tested)
    md = [f"### Scored on the test world (synthetic seed {test.seed}: {clips} validation clips that no run trained "
          f"on)", ""]
    for w, r in tested.items():
        md += [f"#### World {w}'s checkpoints", "", format_table(r), ""]
    md += ["#### Over the worlds", "", format_over_worlds(summary, next(iter(tested.values())).table), ""]
    return {"seed": test.seed, "clips": clips, "worlds": {str(w): {"ablation": r.as_dict()} for w, r in tested.items()},
            "over_worlds": summary}, md


def run_accuracy(acc: AccuracyConfig, out: str | Path, device: str | None = None, progress: bool = True,
                 jobs: int = 1) -> dict:
    """Run the benchmark into ``out``; returns the figures (also ``out/accuracy.json``) with ``markdown``:
    ``{"seeds", "vod": {detector: {"worlds": {"w": {"ablation"}}, "over_worlds"}}, "tj4d": {"worlds": {"w":
    {"ablation", "rows"}}, "rows", "over_worlds"} or None}``: ``ablation`` a world's controls table
    (:meth:`~m3det.engine.ablate.AblationReport.as_dict`), ``rows`` the Table III rows (TJ4D protocol; at the top,
    pooled over the worlds), ``over_worlds`` :func:`over_worlds`'s summary; world keys are strings (JSON). With
    ``vod.test``, each detector's entry also holds ``"test": {"seed", "clips", "worlds": {"w": {"ablation"}},
    "over_worlds"}``: every world's checkpoints scored on the test world's held-out clips.
    ``jobs``: trained runs, and the trained runs' checkpoints on the test world, at a time
    (:func:`m3det.engine.ablate.run_ablation`, :func:`m3det.engine.ablate.score_on`)."""
    from m3det.config import load as load_config
    from m3det.data.registry import open_dataset
    from m3det.engine.ablate import format_table, load_tables, run_ablation
    from m3det.io import atomic_write_json, atomic_write_text

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    figures: dict = {"seeds": acc.seeds, "vod": {}, "tj4d": None}
    md = ["# m3det bench accuracy", ""]

    def heading(layout: LayoutRun, w: int) -> list[str]:
        return [f"### World {w} (synthetic seed {w})", ""] if len(layout.worlds) > 1 else []

    def pooled_heading(layout: LayoutRun) -> list[str]:
        return ["### Over the worlds (each row's runs of every world)", ""] if len(layout.worlds) > 1 else []

    controls = load_tables()["controls"]
    vod_data = {w: _data(world_dir(out, "data_vod", w), acc.vod.synth, w) for w in acc.vod.worlds}
    for det in acc.vod.detectors:
        sets = [*acc.sets(acc.vod), f"model.detector={det}"]
        reports = {w: run_ablation("controls", controls, data, world_dir(out, f"vod_{det}", w),
                                   config=acc.vod.preset, overrides=sets, seeds=acc.seeds, device=device,
                                   progress=progress, jobs=jobs) for w, data in vod_data.items()}
        summary = over_worlds(reports)
        figures["vod"][det] = {"worlds": {str(w): {"ablation": r.as_dict()} for w, r in reports.items()},
                               "over_worlds": summary}
        md += [f"## VoD layout, stage 1 = {det}", ""]
        for w, r in reports.items():
            md += [*heading(acc.vod, w), format_table(r), ""]
        md += [*pooled_heading(acc.vod), format_over_worlds(summary, controls), ""]
        if acc.vod.test is not None:
            figures["vod"][det]["test"], test_md = _score_test_world(reports, acc.vod, out, det, sets, device,
                                                                     progress, jobs)
            md += test_md
    if acc.tj4d is not None:
        sets = acc.sets(acc.tj4d)
        cfg = load_config(acc.tj4d.preset, sets)
        classes = list(cfg.data.classes)
        table = _stage2_table(acc.seeds)
        per_world, reports = {}, {}
        md += ["## TJ4D layout (Table III layout, TJ4D protocol)", ""]
        for w in acc.tj4d.worlds:
            data = _data(world_dir(out, "data_tj4d", w), acc.tj4d.synth, w)
            run_out = world_dir(out, "tj4d", w)
            reports[w] = run_ablation("table3", table, data, run_out, config=acc.tj4d.preset, overrides=sets,
                                      seeds=acc.seeds, device=device, progress=progress, jobs=jobs)
            rows = _tj4d_rows(reports[w], run_out, open_dataset(data, cfg, load_images=False), cfg)
            per_world[str(w)] = {"ablation": reports[w].as_dict(), "rows": rows}
            if len(acc.tj4d.worlds) > 1:
                md += [*heading(acc.tj4d, w), tj4d_table(rows, classes), ""]
        pooled = {name: [r for world in per_world.values() for r in world["rows"][name]]
                  for name in next(iter(per_world.values()))["rows"]}
        summary = over_worlds(reports)
        figures["tj4d"] = {"worlds": per_world, "rows": pooled, "over_worlds": summary}
        md += [*pooled_heading(acc.tj4d), tj4d_table(pooled, classes), "", format_over_worlds(summary, table), ""]
    figures["markdown"] = "\n".join(md)
    atomic_write_text(out / "accuracy.md", figures["markdown"])
    atomic_write_json(out / "accuracy.json", figures)
    return figures


# ------------------------------------------------------------------------------------------------ command
OUTPUTS = {"--out": "folder"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from m3det.cli import positive_int

    parser.add_argument("--out", default="runs/bench_accuracy", metavar="DIR",
                        help="folder of the data, runs and tables (an interrupted benchmark continues there)")
    parser.add_argument("--config", default=None, metavar="FILE",
                        help="benchmark definition (default configs/bench_accuracy.yaml)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a benchmark-config value, e.g. --set seeds=5 (repeatable)")
    parser.add_argument("--device", default="auto", help="auto (GPU when visible), cpu, cuda, ...")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--jobs", type=positive_int, default=1, metavar="N",
                        help="trained runs (and their checkpoints scored on the test world) at a time, one "
                             "process each (the benchmark's runs use 1 thread: N = the cores); default 1")


def run(args: argparse.Namespace) -> int:
    from m3det.io import atomic_write_json

    acc = load_accuracy_config(args.config, args.overrides)
    figs = run_accuracy(acc, args.out, device=args.device, progress=not args.no_progress, jobs=args.jobs)
    print(figs["markdown"])
    if args.json:
        atomic_write_json(args.json, figs)
    return 0
