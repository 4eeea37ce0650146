"""``m3det ablate``: the paper's ablation tables (VI-IX) and the honest controls, as config switches.

The tables are data (``configs/ablations.yaml``, :class:`AblationTable`): each row is a stage-1 checkpoint, a
stage-2 run with ``--set`` overrides, stage 1 trained on for stage 2's epochs (control (a)), or stage 1's detections
tracked with the row's ``tracking.continuation`` (``stage1_tracked``: what the tracker alone adds, no training).
One run of a table:

1. the stage-1 checkpoint (``--stage1``, or stage 1 trained from ``--config`` into ``OUT/stage1``);
2. one stage-2 cache of the training split per LGA window size the rows need (``OUT/caches/K<k>``: the cache
   serves every other stage-2 setting, :meth:`~m3det.engine.cache.Stage2Cache.check_compatible`);
3. every trained row once per seed (``training.seed``) into ``OUT/runs/<row>/seed<s>``; its figures are the
   validation the trainer runs after its last epoch (the last epoch, not the best one: no selection on val);
   stage 1 is scored once on the same split;
4. the table in the paper's layout (markdown), and ``OUT/<table>.json`` with every figure.

A row whose run folder already holds a finished run is scored from it again, and an unfinished one is resumed, so
an interrupted ablation continues where it stopped.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Sequence

import torch
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from m3det import config as config_mod
from m3det.config import PRESETS_DIR, Config
from m3det.errors import ConfigError, DataError
from m3det.io import atomic_write_json

__all__ = ["ABLATIONS_FILE", "Variant", "AblationTable", "load_tables", "figures_from_score", "VariantResult",
           "AblationReport", "run_ablation", "score_on", "eval_key", "format_table", "mean_std", "gain_needed",
           "beats", "tracked_detections_dir"]

ABLATIONS_FILE = PRESETS_DIR / "ablations.yaml"
"""The default table definitions."""
PARENT_POLL_S = 2.0
"""How often an ``--jobs`` worker checks that the ablation that started it is still running (seconds)."""
GAIN_STDS = 2.0
"""A gain counts when the mean difference exceeds this many standard deviations of the difference."""
CHECK = "✓"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Variant(_Strict):
    """One row of a table."""

    name: str
    kind: Literal["stage1", "stage1_tracked", "stage2", "stage1_finetune"]
    marks: list[bool | str]
    set: list[str] = Field(default_factory=list)


class AblationTable(_Strict):
    """One table of ``configs/ablations.yaml`` (its comments describe the fields)."""

    title: str
    layout: Literal["marks", "length", "controls"]
    columns: list[str]
    base: list[str] = Field(default_factory=list)
    seeds: int = Field(1, ge=1)
    per_class: bool = False
    reference: str | None = None
    variants: list[Variant]

    @model_validator(mode="after")
    def _consistent(self) -> "AblationTable":
        names = [v.name for v in self.variants]
        if len(set(names)) != len(names):
            raise ValueError("two variants share a name")
        for v in self.variants:
            if len(v.marks) != len(self.columns):
                raise ValueError(f"variant {v.name}: {len(v.marks)} marks for {len(self.columns)} columns")
        for what, sets in [("base", self.base)] + [(f"variant {v.name}", v.set) for v in self.variants]:
            if any(item.strip().startswith("cache.") for item in sets):
                raise ValueError(f"{what} sets a cache.* key: every row shares the table's caches, which only the "
                                 f"command's --set builds")
        if self.layout == "controls" and self.reference not in names:
            raise ValueError("layout controls needs `reference`: the name of one of its variants")
        return self


def load_tables(path: str | Path = ABLATIONS_FILE) -> dict[str, AblationTable]:
    """The tables of an ablations file, by name.

    Raises:
        ConfigError: the file is missing, not YAML, or a table breaks the schema.
    """
    p = Path(path)
    try:
        raw = yaml.safe_load(p.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(f"{p}: cannot read the ablation tables ({exc.__class__.__name__}: {exc})") from None
    if not isinstance(raw, dict) or not isinstance(raw.get("tables"), dict):
        raise ConfigError(f"{p}: expected a mapping with `tables: {{name: table}}`")
    out = {}
    for name, body in raw["tables"].items():
        try:
            out[str(name)] = AblationTable.model_validate(body)
        except ValidationError as err:
            first = err.errors()[0]
            loc = ".".join(str(x) for x in first["loc"])
            raise ConfigError(f"{p}: table {name}: {loc}: {first['msg']}") from None
    return out


# -------------------------------------------------------------------------------------------- figures
def figures_from_score(result: dict, protocol: str) -> dict[str, dict[str, float]]:
    """``{"eaa": {class: AP_3d, ..., "mAP": mAP_3d}, "roi": {...}}`` (percent) of a scorer result; TJ4D has one
    region (``eaa``)."""
    if protocol == "vod":
        out = {}
        for key, region in (("eaa", "entire_area"), ("roi", "roi")):
            r = result[region]
            out[key] = {k[:-len("_3d_all")]: float(v) for k, v in r.items() if k.endswith("_3d_all")}
            out[key]["mAP"] = float(r["mAP_3d"])
        return out
    r = result["3d"]
    return {"eaa": {k: float(v) for k, v in r.items() if k != "mAP"} | {"mAP": float(r["mAP"])}}


def mean_std(values: Sequence[float]) -> tuple[float, float | None]:
    """Mean and sample standard deviation (None with one value)."""
    m = sum(values) / len(values)
    if len(values) < 2:
        return m, None
    return m, math.sqrt(sum((v - m) ** 2 for v in values) / (len(values) - 1))


def gain_needed(ref: Sequence[float], other: Sequence[float]) -> tuple[float, float | None]:
    """``(mean(ref) - mean(other), needed)``: the gain of ``ref`` over ``other`` and the gain the rule asks,
    :data:`GAIN_STDS` times ``sqrt(s_ref² + s_other²)`` (the two rows' sample stds combined: the spread of the
    difference between one run of each; a one-value row contributes 0 when it is deterministic, i.e. the stage-1
    checkpoint). ``needed`` is None when ``ref`` has fewer than two values (no std to judge by)."""
    m_ref, s_ref = mean_std(ref)
    m_o, s_o = mean_std(other)
    needed = None if s_ref is None else GAIN_STDS * math.sqrt(s_ref ** 2 + (s_o or 0.0) ** 2)
    return m_ref - m_o, needed


def beats(ref: Sequence[float], other: Sequence[float]) -> bool | None:
    """Whether ``ref``'s gain over ``other`` exceeds what :func:`gain_needed` asks; None when undecidable."""
    gain, needed = gain_needed(ref, other)
    return None if needed is None else gain > needed


@dataclass
class VariantResult:
    """The figures of one row: one entry per seed (one for stage 1), each :func:`figures_from_score`'s."""

    variant: Variant
    seeds: list[int]
    figures: list[dict[str, dict[str, float]]]
    run_dirs: list[str] = field(default_factory=list)

    def values(self, region: str = "eaa", key: str = "mAP") -> list[float]:
        return [f[region][key] for f in self.figures if region in f]


@dataclass
class AblationReport:
    table_name: str
    table: AblationTable
    results: list[VariantResult]
    stage1_checkpoint: str
    protocol: str

    def as_dict(self) -> dict:
        return {"table": self.table_name, "title": self.table.title, "protocol": self.protocol,
                "stage1_checkpoint": self.stage1_checkpoint,
                "rows": [{"name": r.variant.name, "kind": r.variant.kind, "set": list(r.variant.set),
                          "seeds": r.seeds, "figures": r.figures, "run_dirs": r.run_dirs} for r in self.results]}


# ------------------------------------------------------------------------------------------------ runs
def _val_labels(cfg: Config, ds, val_ids: list[str]) -> dict:
    """``{frame_id: KittiLabels}`` of the validation frames that have labels."""
    gt = {f: ds.raw_labels(f) for f in val_ids}
    gt = {f: g for f, g in gt.items() if g is not None}
    if not gt:
        raise DataError(ds.root, f"no frame of split {cfg.training.val_split!r} has labels to score against")
    return gt


def _figures(cfg: Config, gt: dict, det: dict) -> dict:
    from m3det.evaluation.scoring import score_labels

    return figures_from_score(score_labels(gt, det, cfg.evaluation.protocol, cfg.evaluation).result,
                              cfg.evaluation.protocol)


def _score_run(run_dir: Path, cfg: Config, ds, val_ids: list[str]) -> dict:
    """Figures of a finished run from the detection files of its final validation."""
    from m3det.engine.run_dir import RunDir
    from m3det.evaluation.kitti_format import read_label_folder

    gt = _val_labels(cfg, ds, val_ids)
    return _figures(cfg, gt, read_label_folder(RunDir(run_dir).val_detections, sorted(gt), require_score=True))


def tracked_detections_dir(out: Path, name: str) -> Path:
    """Where a ``stage1_tracked`` row writes its detection files (apart from stage 1's, whatever the row's name)."""
    return out / "tracked" / name


def _score_stage1_tracked(name: str, cfg: Config, ds, val_ids: list[str], out: Path) -> dict:
    """Figures of stage 1's validation detections (``OUT/stage1_val_detections``) tracked clip by clip with the
    row's ``cfg`` (:func:`m3det.tracking.offline.continued_detections`: the coasting tracks that
    ``tracking.continuation`` outputs added, and rescored where ``tracking.rescoring`` is on), written to
    :func:`tracked_detections_dir` and scored from there."""
    from m3det.evaluation.kitti_format import read_label_folder
    from m3det.tracking.offline import read_detections, run_tracker, write_continued_detections

    gt = _val_labels(cfg, ds, val_ids)
    dets = read_detections(out / "stage1_val_detections", ds, sorted(gt), cfg)
    folder = tracked_detections_dir(out, name)
    write_continued_detections(ds, run_tracker(ds, dets, cfg), dets, cfg, folder, owned=True)
    return _figures(cfg, gt, read_label_folder(folder, sorted(gt), require_score=True))


def _train_or_resume(cfg: Config, data: Path, run_dir: Path, stage: str, device: str | None, progress: bool,
                     cache: Path | None = None, init: Path | None = None) -> None:
    from m3det.engine.run_dir import RunDir
    from m3det.engine.train import load_run_config, train

    rd = RunDir(run_dir)
    if rd.summary.exists():
        return
    if rd.has_run():
        cfg, _ = load_run_config(run_dir)
        train(cfg, data, run_dir, stage, resume=True, device=device, progress=progress, cache=cache)
    else:
        train(cfg, data, run_dir, stage, device=device, progress=progress, cache=cache, init=init)


@dataclass(frozen=True)
class _Run:
    """One trained run of a row: its config, folder, stage and seed, and the cache or checkpoint it starts from."""

    cfg: Config
    run_dir: Path
    stage: str
    seed: int
    cache: Path | None = None
    init: Path | None = None


def _exit_with_parent(parent: int) -> None:
    """Worker initializer: end this worker when the process that started it is gone (killed by a signal, it
    cannot stop its pool), so no orphan goes on writing into run folders that a restart resumes."""
    import os
    import threading
    import time

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(PARENT_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


def _in_processes(fn, calls: list[tuple], jobs: int, what: Sequence[str]) -> None:
    """``fn(*args)`` for every ``args`` of ``calls``, ``jobs`` at a time, each in a fresh process (spawned: nothing
    of this process's torch state is shared); one line on stderr per finished call (``what[i]``, with a count). At
    the first failure the calls not started are cancelled; the ones in flight finish, then the failure is raised."""
    import multiprocessing
    import os
    from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait

    with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"),
                             initializer=_exit_with_parent, initargs=(os.getpid(),)) as pool:
        futures = {pool.submit(fn, *args): i for i, args in enumerate(calls)}
        pending, done_count = set(futures), 0
        while pending:
            done, pending = wait(pending, return_when=FIRST_EXCEPTION)
            for f in done:
                if f.exception() is not None:
                    pool.shutdown(cancel_futures=True)
                    raise f.exception()
                done_count += 1
                print(f"{what[futures[f]]} ({done_count}/{len(calls)})", file=sys.stderr)


def _train_runs(runs: list[_Run], data: Path, device: str | None, progress: bool, jobs: int) -> None:
    """Train (or resume) every unfinished run; ``jobs > 1``: that many at a time (:func:`_in_processes`), without
    progress bars (one line per finished run instead); each run is resumable, so a failure loses none."""
    from m3det.engine.run_dir import RunDir

    todo = [r for r in runs if not RunDir(r.run_dir).summary.exists()]
    if jobs <= 1 or len(todo) <= 1:
        for r in todo:
            _train_or_resume(r.cfg, data, r.run_dir, r.stage, device, progress, cache=r.cache, init=r.init)
        return
    _in_processes(_train_or_resume, [(r.cfg, data, r.run_dir, r.stage, device, False, r.cache, r.init) for r in todo],
                  jobs, [f"ablate: trained {r.run_dir}" for r in todo])


def eval_key(cfg: Config, checkpoint: Path, val_ids: Sequence[str]) -> dict:
    """What a checkpoint's figures depend on: the checkpoint file (path, size, modification time: a run retrained
    into the same folder is another file), the config it is run with and the frames it is run over."""
    import hashlib

    st = checkpoint.stat()
    return {"checkpoint": str(checkpoint.resolve()), "size": st.st_size, "mtime_ns": st.st_mtime_ns,
            "config": hashlib.sha1(config_mod.dump(cfg).encode()).hexdigest(),
            "frames": hashlib.sha1("\n".join(val_ids).encode()).hexdigest()}


def _evaluate_checkpoint(cfg: Config, checkpoint: Path, ds, val_ids: list[str], device: str | None,
                         det_dir: Path, saved: Path, progress: bool, desc: str) -> dict:
    """Figures of ``checkpoint`` run over ``val_ids`` (detection files in ``det_dir``); kept in ``saved`` with their
    :func:`eval_key` and read back from there while the key and the files hold, so a continued benchmark does not
    run a checkpoint twice."""
    from m3det.engine.distributed import init_distributed, shutdown
    from m3det.engine.evaluate import evaluate_split
    from m3det.engine.restore import restore_model

    key = eval_key(cfg, checkpoint, val_ids)
    prev = _saved_figures(saved, det_dir, key)
    if prev is not None:
        return prev
    saved.unlink(missing_ok=True)  # the files are rewritten now: an interrupted run must not leave them trusted
    ctx = init_distributed(device)
    try:
        restored = restore_model(cfg, checkpoint, ctx.device)
        report = evaluate_split(restored.model, ds, val_ids, cfg, ctx.device, det_dir, restored.stage.predict,
                                progress=progress, desc=desc, owned=True)  # a folder of the ablation's own layout
    finally:
        shutdown(ctx)
    figs = figures_from_score(report.score.result, cfg.evaluation.protocol)
    atomic_write_json(saved, {"key": key, "figures": figs})
    return figs


def _saved_figures(saved: Path, det_dir: Path, key: dict) -> dict | None:
    """The figures ``saved`` holds for ``key`` (None: none, another key, or the detection files are gone)."""
    import json

    if not (saved.exists() and det_dir.is_dir()):
        return None
    prev = json.loads(saved.read_text())
    return prev["figures"] if prev.get("key") == key else None


def _evaluate_in_process(cfg: Config, checkpoint: Path, cfg1: Config, data: Path, val_ids: list[str],
                         device: str | None, det_dir: Path, saved: Path) -> None:
    """:func:`_evaluate_checkpoint` in a worker process, figures left in ``saved``: the thread count and the
    dataset are stage 1's (``cfg1``), as in the process that started it."""
    from m3det.data.pipeline import Pipeline
    from m3det.data.registry import open_dataset

    if cfg1.training.num_threads:
        torch.set_num_threads(cfg1.training.num_threads)
    ds = open_dataset(data, cfg1, load_images=Pipeline(cfg1, train=False).use_camera)
    _evaluate_checkpoint(cfg, checkpoint, ds, val_ids, device, det_dir, saved, False, "")


def _evaluate_stage1(cfg: Config, checkpoint: Path, ds, val_ids: list[str], device: str | None, out: Path,
                     progress: bool) -> dict:
    return _evaluate_checkpoint(cfg, checkpoint, ds, val_ids, device, out / "stage1_val_detections",
                                out / "stage1_eval.json", progress, "eval stage 1")


def _row_sets(table: AblationTable, v: Variant) -> list[str]:
    """A row's own ``--set`` values, after the command's: the table's ``base`` (stage-2 rows), then the row's."""
    return [*(table.base if v.kind == "stage2" else []), *v.set]


def _run_sets(v: Variant, seed: int, stage2_epochs: int) -> list[str]:
    """The values one trained run of a row adds last: its seed and, for control (a), stage 2's epoch count."""
    return [f"training.seed={seed}", *([f"training.epochs={stage2_epochs}"] if v.kind == "stage1_finetune" else [])]


def _open_val_split(stage1: Path, data: Path, overrides: list[str]):
    """``(cfg1, dataset, val_ids)``: stage 1's config with the command's overrides (its thread count set), the
    dataset as stage 1 reads it, the validation split's frames.

    Raises:
        DataError: the split lists no frames.
    """
    from m3det.data.pipeline import Pipeline
    from m3det.data.registry import open_dataset
    from m3det.engine.restore import checkpoint_config

    cfg1 = checkpoint_config(stage1, overrides)
    if cfg1.training.num_threads:
        torch.set_num_threads(cfg1.training.num_threads)
    ds = open_dataset(data, cfg1, load_images=Pipeline(cfg1, train=False).use_camera)
    val_ids = ds.frame_ids(cfg1.training.val_split, non_empty=True)
    return cfg1, ds, val_ids


def run_ablation(table_name: str, table: AblationTable, data: str | Path, out: str | Path,
                 stage1: str | Path | None = None, config: str | Path | None = None,
                 overrides: Sequence[str] = (), seeds: int | None = None, device: str | None = None,
                 progress: bool = True, jobs: int = 1) -> AblationReport:
    """Run every row of ``table`` (module docstring) and return its figures; also writes ``OUT/<table>.json``.

    Args:
        stage1: the stage-1 checkpoint; None trains one from ``config`` (+ ``overrides``) into ``OUT/stage1``.
        overrides: ``--set`` values for every run (stage 1, caches, stage 2, control (a)), e.g. epochs, threads.
        seeds: seeds per trained row (``training.seed`` 0 .. seeds - 1); None: the table's ``seeds``.
        jobs: this many trained runs (a row's seeds count one each) at a time, each in its own process
            (:func:`_train_runs`); stage 1, its scoring and the caches come first, one at a time. A run's figures
            do not depend on it.
    Raises:
        ConfigError: neither ``stage1`` nor ``config``; a row's overrides do not validate.
    """
    from m3det.engine.cache import Stage2Cache, run_cache
    from m3det.engine.restore import checkpoint_config

    data, out = Path(data), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    overrides = list(overrides)
    if stage1 is None:
        if config is None:
            raise ConfigError("m3det ablate: pass --stage1 CKPT or --config FILE (to train stage 1 first)")
        cfg1 = config_mod.load(config, overrides)
        _train_or_resume(cfg1, data, out / "stage1", "stage1", device, progress)
        stage1 = out / "stage1" / "checkpoints" / "best.pt"
    else:
        from m3det.engine.restore import expect_stage

        expect_stage(None, stage1, "stage1", "--stage1")
    stage1 = Path(stage1)
    cfg1, ds, val_ids = _open_val_split(stage1, data, overrides)
    n_seeds = seeds or table.seeds

    caches: dict[int, Path] = {}

    def cache_for(row_overrides: list[str]) -> Path:
        s2 = checkpoint_config(stage1, overrides + row_overrides).model.stage2
        K = s2.crop_expansion if s2.use_lga else cfg1.model.stage2.crop_expansion
        if K not in caches:
            root = out / "caches" / f"K{K}"
            if not _cache_finished(root):
                ccfg = checkpoint_config(stage1, overrides + [f"model.stage2.crop_expansion={K}",
                                                              "model.stage2.use_lga=true"])
                c = run_cache(ccfg, stage1, data, root, device=device, overwrite=True, progress=progress)
                print(f"ablate: cached {c.frames} frames for crop_expansion {K} in {c.seconds:.0f} s -> {root}",
                      file=sys.stderr)
            caches[K] = root
        return caches[K]

    untrained = ("stage1", "stage1_tracked")
    if any(v.kind in untrained for v in table.variants):  # first: a bad split fails before any training
        stage1_eval = _evaluate_stage1(cfg1, stage1, ds, val_ids, device, out, progress)
    stage1_figures = {v.name: stage1_eval if v.kind == "stage1" else
                      _score_stage1_tracked(v.name, checkpoint_config(stage1, overrides + _row_sets(table, v)), ds,
                                            val_ids, out)
                      for v in table.variants if v.kind in untrained}
    planned: dict[str, list[_Run]] = {}
    for v in table.variants:
        if v.kind in untrained:
            continue
        for seed in range(n_seeds):
            run_dir = out / "runs" / v.name / f"seed{seed}"
            row, run_sets = _row_sets(table, v), _run_sets(v, seed, cfg1.training.stage2_epochs)
            if v.kind == "stage2":
                cache = cache_for(row)
                run = _Run(Stage2Cache(cache).config_with(overrides + row + run_sets), run_dir, "stage2", seed,
                           cache=cache)
            else:  # control (a): stage 1 trained on for stage 2's epoch count
                run = _Run(checkpoint_config(stage1, overrides + row + run_sets), run_dir, "stage1", seed,
                           init=stage1)
            planned.setdefault(v.name, []).append(run)
    _train_runs([r for runs in planned.values() for r in runs], data, device, progress, jobs)

    results = []
    for v in table.variants:
        if v.kind in untrained:
            results.append(VariantResult(v, [cfg1.training.seed], [stage1_figures[v.name]], [str(stage1)]))
            continue
        runs = planned[v.name]
        figures = [_score_run(r.run_dir, r.cfg, ds, val_ids) for r in runs]
        results.append(VariantResult(v, [r.seed for r in runs], figures, [str(r.run_dir) for r in runs]))
    report = AblationReport(table_name, table, results, str(stage1), cfg1.evaluation.protocol)
    atomic_write_json(out / f"{table_name}.json", report.as_dict())
    return report


def score_on(report: AblationReport, data: str | Path, out: str | Path, overrides: Sequence[str] = (),
             device: str | None = None, progress: bool = True, jobs: int = 1) -> AblationReport:
    """A finished ablation's checkpoints (``report``, of :func:`run_ablation`) scored on the validation split of
    other data, ``data``: a test set that none of its runs trained on and none of its settings were chosen on.

    Each row is scored as on its own data: stage 1 (``OUT/stage1_val_detections``), its detections tracked with
    the row's config (``stage1_tracked``), every trained run's ``last.pt`` streamed (``OUT/runs/<row>/seed<s>``).
    A run's config is rebuilt as :func:`run_ablation` built it to train (the command's ``overrides``, the row's
    values, the run's seed): a run trained before the recipe changed is scored with today's, and says so on
    stderr. One dataset serves every row, opened as stage 1 reads it (in the worker processes too). Figures are
    kept in ``OUT`` with what they depend on (:func:`eval_key`), so a continued benchmark does not run a
    checkpoint twice. ``jobs > 1``: the trained runs' checkpoints that many at a time, each in its own process
    (:func:`_in_processes`; the figures do not depend on it); stage 1 and the tracked rows run here.
    Returns the report of the same rows, seeds and run folders with these figures.
    """
    from m3det.engine.restore import checkpoint_config
    from m3det.engine.run_dir import RunDir

    out, data, overrides = Path(out), Path(data), list(overrides)
    stage1 = Path(report.stage1_checkpoint)
    cfg1, ds, ids = _open_val_split(stage1, data, overrides)
    planned: dict[str, list[tuple[Config, Path, Path]]] = {}  # row -> (config, checkpoint, output folder) per run
    for r in report.results:
        v = r.variant
        if v.kind in ("stage1", "stage1_tracked"):
            continue
        for seed, run_dir in zip(r.seeds, map(Path, r.run_dirs)):
            ckpt = RunDir(run_dir).last
            cfg = checkpoint_config(ckpt, [*overrides, *_row_sets(report.table, v),
                                           *_run_sets(v, seed, cfg1.training.stage2_epochs)])
            changed = sorted(k for k in config_mod.differences(checkpoint_config(ckpt).model_dump(), cfg.model_dump())
                             if k != "training.num_threads")  # threads: how fast, not what
            if changed:
                print(f"score_on: {run_dir} is scored with today's settings of {', '.join(changed)}, not the "
                      f"ones it trained with", file=sys.stderr)
            planned.setdefault(v.name, []).append((cfg, ckpt, out / "runs" / v.name / run_dir.name))
    todo = [(cfg, ckpt, cfg1, data, ids, device, dest / "val_detections", dest / "eval.json")
            for runs in planned.values() for cfg, ckpt, dest in runs
            if _saved_figures(dest / "eval.json", dest / "val_detections", eval_key(cfg, ckpt, ids)) is None]
    if jobs > 1 and len(todo) > 1:  # each leaves its figures saved: the loop below reads them back
        _in_processes(_evaluate_in_process, todo, jobs, [f"score_on: scored {t[1]}" for t in todo])
    kinds = {r.variant.kind for r in report.results}
    stage1_figures = _evaluate_stage1(cfg1, stage1, ds, ids, device, out, progress) \
        if kinds & {"stage1", "stage1_tracked"} else None
    results = []
    for r in report.results:
        v = r.variant
        if v.kind == "stage1":
            figures = [stage1_figures]
        elif v.kind == "stage1_tracked":
            row_cfg = checkpoint_config(stage1, [*overrides, *_row_sets(report.table, v)])
            figures = [_score_stage1_tracked(v.name, row_cfg, ds, ids, out)]
        else:
            figures = [_evaluate_checkpoint(cfg, ckpt, ds, ids, device, dest / "val_detections", dest / "eval.json",
                                            progress, f"eval {v.name} {dest.name}")
                       for cfg, ckpt, dest in planned[v.name]]
        results.append(VariantResult(v, list(r.seeds), figures, list(r.run_dirs)))
    scored = AblationReport(report.table_name, report.table, results, report.stage1_checkpoint, report.protocol)
    atomic_write_json(out / f"{report.table_name}.json", scored.as_dict())
    return scored


def _cache_finished(root: Path) -> bool:
    from m3det.engine.cache import Stage2Cache

    try:
        Stage2Cache(root)
    except DataError:  # missing, unfinished or of another version: (re)build it
        return False
    return True


# --------------------------------------------------------------------------------------------- tables
def _fmt(values: Sequence[float]) -> str:
    m, s = mean_std(values)
    return f"{m:.2f}" if s is None else f"{m:.2f} ± {s:.2f}"


def _mark(m: bool | str) -> str:
    if isinstance(m, bool):
        return CHECK if m else ""
    return m


def _md(header: list[str], rows: list[list[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return lines


def format_table(report: AblationReport) -> str:
    """The table as markdown in the paper's layout (3D AP / mAP in percent; mean ± std where several seeds)."""
    t, res = report.table, report.results
    regions = ["eaa", "roi"] if report.protocol == "vod" else ["eaa"]
    region_name = {"eaa": "EAA", "roi": "RoI"}
    lines = [f"**{t.title}**", ""]
    if t.layout == "marks" and t.per_class:
        classes = [k for k in res[0].figures[0]["eaa"] if k != "mAP"]
        header = list(t.columns) + [f"{c} ({region_name[r]})" for r in regions for c in classes + ["mAP"]]
        rows = [[_mark(m) for m in r.variant.marks]
                + [_fmt(r.values(reg, c)) for reg in regions for c in classes + ["mAP"]] for r in res]
        lines += _md(header, rows)
    elif t.layout == "length":
        header = list(t.columns)
        for reg in regions:
            header += [f"mAP_{region_name[reg]}", "Improvement"]
        rows = []
        for r in res:
            row = [_mark(m) for m in r.variant.marks]
            for reg in regions:
                first = mean_std(res[0].values(reg))[0]
                gain = mean_std(r.values(reg))[0] - first
                row += [_fmt(r.values(reg)), "-" if r is res[0] else f"{gain:+.2f}"]
            rows.append(row)
        lines += _md(header, rows)
    else:
        header = list(t.columns) + [f"mAP_{region_name[reg]}" for reg in regions] + ["seeds"]
        rows = [[_mark(m) for m in r.variant.marks] + [_fmt(r.values(reg)) for reg in regions] + [str(len(r.figures))]
                for r in res]
        lines += _md(header, rows)
    if t.layout == "controls":
        ref = next(r for r in res if r.variant.name == t.reference)
        lines.append("")
        for r in res:
            if r is ref:
                continue
            verdict = beats(ref.values(), r.values())
            gain = mean_std(ref.values())[0] - mean_std(r.values())[0]
            word = {True: "a gain", False: "no gain", None: "undecided (needs at least 2 seeds)"}[verdict]
            lines.append(f"- {t.reference} vs {r.variant.name}: {gain:+.2f} mAP_EAA: {word} "
                         f"(rule: > {GAIN_STDS:g} std of the difference)")
    return "\n".join(lines)
