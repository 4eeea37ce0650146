"""``m3det ablate``: the tables file, the control (c) permutation, the gain rule, and a tiny smoke run."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import torch

from m3det.config import load as load_config
from m3det.engine.ablate import (ABLATIONS_FILE, beats, format_table, gain_needed, load_tables, mean_std,
                                 run_ablation)
from m3det.engine.stage2_data import history_cycle, shuffle_generator, shuffle_history
from m3det.errors import ConfigError
from m3det.structures import TrajectoryBatch, TrajectoryCrops

sys.path.insert(0, str(Path(__file__).parent))
from stage2_setup import make_world  # noqa: E402


def _trajectories(batch_index: list[int], n: int = 3, M: int = 2, C: int = 4, K: int = 1):
    """Trajectories whose every entry encodes (trajectory, step): value = 100 * r + step (+ offsets per field)."""
    R = len(batch_index)
    r = torch.arange(R).view(R, 1)
    s = torch.arange(n).view(1, n)
    code = 100 * r + s  # [R, n]
    traj = TrajectoryBatch(
        batch_index=torch.tensor(batch_index, dtype=torch.int64),
        history_slot=code.clone(),
        ref_index=torch.stack([code, code + 1], -1),
        ref_valid=((r + s) % 2 == 0),
        cand_index=torch.stack([code, code + 2], -1)[:, :, None].expand(R, n, M, 2).clone(),
        cand_valid=((r + s) % 3 == 0)[:, :, None].expand(R, n, M).clone(),
        time_offset=code.float(),
        track_score=torch.arange(R, dtype=torch.float32),
        current_index=torch.stack([r[:, 0], r[:, 0]], -1),
        current_box=torch.arange(R * 7, dtype=torch.float32).view(R, 7),
        track_id=torch.arange(R) + 10,
        step_score=code.float() + 0.5,
    )
    crops = TrajectoryCrops(ref_global=code.float()[..., None].expand(R, n, C).clone(),
                            cand_global=code.float()[..., None, None].expand(R, n, M, C).clone(),
                            ref_window=code.float()[..., None, None, None].expand(R, n, C, 2 * K, 2 * K).clone())
    return traj, crops


def test_history_cycle_is_a_derangement_within_each_sample():
    batch_index = torch.tensor([0, 0, 0, 0, 1, 1, 2])
    for seed in range(20):
        src = history_cycle(batch_index, torch.Generator().manual_seed(seed))
        assert sorted(src.tolist()) == list(range(7))  # a permutation
        assert (batch_index[src] == batch_index).all()  # never across samples
        single = batch_index == 2
        assert (src[~single] != torch.arange(7)[~single]).all()  # nobody keeps its own history
        assert src[6] == 6  # a lone trajectory has no other track to read


def test_shuffle_history_permutes_the_history_steps_and_keeps_the_current_step():
    traj, crops = _trajectories([0, 0, 0, 1, 1])
    new_traj, new_crops = shuffle_history(traj, crops, shuffle_generator(0, 0, "00001"))
    src = history_cycle(traj.batch_index, shuffle_generator(0, 0, "00001"))
    assert (src != torch.arange(5)).all()
    n = traj.num_steps
    for name in ("history_slot", "ref_index", "ref_valid", "cand_index", "cand_valid", "time_offset", "step_score"):
        old, new = getattr(traj, name), getattr(new_traj, name)
        assert torch.equal(new[:, n - 1], old[:, n - 1]), name  # the current step is each track's own
        assert torch.equal(new[:, : n - 1], old[src, : n - 1]), name  # history from the source track
        assert not torch.equal(new[:, : n - 1], old[:, : n - 1]), name
    for name in ("ref_global", "cand_global", "ref_window"):
        old, new = getattr(crops, name), getattr(new_crops, name)
        assert torch.equal(new[:, n - 1], old[:, n - 1]), name
        assert torch.equal(new[:, : n - 1], old[src, : n - 1]), name
    # history step 0 of trajectory r holds code 100 * src[r]: decoded by hand, not from the function
    assert new_traj.history_slot[:, 0].tolist() == [100 * int(k) for k in src]
    for name in ("batch_index", "track_score", "current_index", "current_box", "track_id"):
        assert torch.equal(getattr(new_traj, name), getattr(traj, name)), name
    assert torch.equal(traj.history_slot[:, 0], torch.tensor([0, 100, 200, 300, 400]))  # input untouched


def test_shuffle_history_leaves_absent_crops_absent_and_one_track_alone():
    traj, crops = _trajectories([0, 0])
    crops = TrajectoryCrops(ref_global=crops.ref_global)
    _, out = shuffle_history(traj, crops, torch.Generator().manual_seed(0))
    assert out.cand_global is None and out.ref_window is None
    one, one_crops = _trajectories([0])
    t, c = shuffle_history(one, one_crops, torch.Generator().manual_seed(0))
    assert torch.equal(t.ref_index, one.ref_index) and torch.equal(c.ref_global, one_crops.ref_global)


def test_the_control_switch_validates():
    assert load_config("tiny", ["model.stage2.control_shuffle_history=true"]).model.stage2.control_shuffle_history
    assert not load_config("tiny").model.stage2.control_shuffle_history


def test_mean_std_and_the_two_std_gain_rule():
    m, s = mean_std([1.0, 2.0, 3.0])
    assert m == 2.0 and s == pytest.approx(1.0)  # sample std of 1, 2, 3 by hand
    assert mean_std([4.0]) == (4.0, None)
    # difference 3, stds 1 and 0 -> threshold 2: a gain; difference 1.5 -> not
    assert beats([4.0, 5.0, 6.0], [2.0]) is True
    assert beats([2.5, 3.5, 4.5], [2.0]) is False
    # both rows spread: threshold 2 * sqrt(1 + 1) = 2.83
    assert beats([5.0, 6.0, 7.0], [2.0, 3.0, 4.0]) is True
    assert beats([4.0, 5.0, 6.0], [2.0, 3.0, 4.0]) is False
    assert beats([9.0], [1.0]) is None  # one seed: undecidable
    # at the boundary: stds 1 and 1 ask for 2 * sqrt(2) = 2.8284 (sqrt(2) = 1.41421 by hand)
    other = [2.0, 3.0, 4.0]
    gain, needed = gain_needed([4.83, 5.83, 6.83], other)
    assert gain == pytest.approx(2.83) and needed == pytest.approx(2.8284, abs=1e-4)
    assert beats([4.83, 5.83, 6.83], other) is True
    assert beats([4.82, 5.82, 6.82], other) is False


def test_the_tables_follow_the_paper():
    tables = load_tables()
    assert set(tables) == {"components", "goa", "lga", "length", "controls"}
    assert "model.stage2.use_lga=false" in tables["goa"].base  # Table VII: GOA with LGA off
    assert "model.stage2.use_goa=false" in tables["lga"].base  # Table VIII: LGA with GOA off
    assert tables["length"].variants[0].kind == "stage1"  # Table IX's "1 frame" is stage 1
    assert [v.name for v in tables["length"].variants[1:]] == ["frames2", "frames3", "frames4", "frames5"]
    assert [len(t.variants) for t in (tables["components"], tables["goa"], tables["lga"])] == [4, 5, 3]
    kinds = {v.name: v.kind for v in tables["controls"].variants}
    assert kinds["finetune"] == "stage1_finetune" and tables["controls"].seeds >= 3
    for t in tables.values():  # every override is a valid config key
        for v in t.variants:
            if v.kind == "stage2":
                load_config("tiny", [*t.base, *v.set])


def test_a_bad_tables_file_is_one_config_error(tmp_path):
    bad = tmp_path / "t.yaml"
    bad.write_text("tables:\n  x: {title: t, layout: marks, columns: [A], variants: "
                   "[{name: a, kind: stage2, marks: [true, false]}]}\n")
    with pytest.raises(ConfigError, match="marks"):
        load_tables(bad)
    # a row's cache.* setting would be silently lost (the caches are the table's): refused
    bad.write_text("tables:\n  x: {title: t, layout: marks, columns: [A], variants: "
                   "[{name: a, kind: stage2, marks: [true], set: [cache.point_dropout=0.2]}]}\n")
    with pytest.raises(ConfigError, match="variant a sets a cache"):
        load_tables(bad)


def test_a_tiny_ablation_trains_scores_and_prints_the_lga_table(tmp_path_factory, tmp_path, capfd):
    world = make_world(tmp_path_factory.getbasetemp() / "stage2")
    table = load_tables()["lga"]  # needs two caches (K = 1 and the default K): the cache-per-window path
    over = ["training.stage2_epochs=1", "training.max_steps=1", "training.num_threads=1", "training.log_every=1",
            "training.eval_batch_size=1", "cache.dtype=float32", "model.stage2.crop_expansion=2"]
    report = run_ablation("lga", table, world.data, tmp_path / "abl", stage1=world.stage1, overrides=over,
                          progress=False)
    assert [r.variant.name for r in report.results] == ["plain", "cre", "cre_cda"]
    assert sorted(p.name for p in (tmp_path / "abl" / "caches").iterdir()) == ["K1", "K2"]
    for r in report.results:
        assert len(r.figures) == 1 and 0.0 <= r.values()[0] <= 100.0
        cfg = json.loads((Path(r.run_dirs[0]) / "run.json").read_text())
        assert cfg["stage"] == "stage2"
    text = format_table(report)
    assert text.splitlines()[2].startswith("| CRE | CDA | mAP_EAA | mAP_RoI |")
    assert "| ✓ | ✓ |" in text
    saved = json.loads((tmp_path / "abl" / "lga.json").read_text())
    assert [row["name"] for row in saved["rows"]] == ["plain", "cre", "cre_cda"]
    # a second call reuses the finished runs (no training): same figures
    again = run_ablation("lga", table, world.data, tmp_path / "abl", stage1=world.stage1, overrides=over,
                         progress=False)
    assert [r.figures for r in again.results] == [r.figures for r in report.results]
    # two runs at a time, each in its own spawned process: the same figures as one at a time, in the same order
    par = run_ablation("lga", table, world.data, tmp_path / "abl2", stage1=world.stage1, overrides=over,
                       progress=False, jobs=2)
    trained_lines = [ln for ln in capfd.readouterr().err.splitlines() if ln.startswith("ablate: trained")]
    assert len(trained_lines) == 3 and "(3/3)" in trained_lines[-1]  # the worker path ran all three
    assert [r.figures for r in par.results] == [r.figures for r in report.results]
    assert [Path(d).relative_to(tmp_path / "abl2") for r in par.results for d in r.run_dirs] == \
        [Path(d).relative_to(tmp_path / "abl") for r in report.results for d in r.run_dirs]

    # control (c) in the data path: the same samples, each track's current step kept, some history moved
    from m3det.engine.cache import Stage2Cache
    from m3det.engine.stage2_data import Stage2Dataset

    from m3det.data.registry import open_dataset

    cache = Stage2Cache(tmp_path / "abl" / "caches" / "K2")
    ds = open_dataset(world.data, cache.config)
    plain = Stage2Dataset(cache, cache.frame_ids, cache.config_with(over), ds)
    shuffled = Stage2Dataset(cache, cache.frame_ids,
                             cache.config_with([*over, "model.stage2.control_shuffle_history=true"]), ds)
    moved = 0
    for i in range(len(plain)):
        a, b = plain.sample(i), shuffled.sample(i)
        assert torch.equal(a.traj.ref_index[:, -1], b.traj.ref_index[:, -1])
        assert torch.equal(a.crops.ref_global[:, -1], b.crops.ref_global[:, -1])
        assert torch.equal(a.traj.current_box, b.traj.current_box) and torch.equal(a.gt_boxes, b.gt_boxes)
        moved += int(not torch.equal(a.traj.ref_index[:, :-1], b.traj.ref_index[:, :-1]))
    assert moved > 0


def test_parallel_runs_raise_the_first_failure(tmp_path_factory, tmp_path):
    """A run that fails in its worker process fails the call with the worker's own exception: an OSError, and a
    DataError (it must survive the trip between processes to reach the CLI as one line)."""
    from m3det.engine.ablate import _Run, _train_runs
    from m3det.errors import DataError

    world = make_world(tmp_path_factory.getbasetemp() / "stage2")
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    cfg = load_config("tiny", ["training.num_threads=1"])
    runs = [_Run(cfg, blocker / f"run{i}", "stage1", i) for i in range(2)]  # no folder can be made under a file
    with pytest.raises(OSError):
        _train_runs(runs, world.data, "cpu", False, jobs=2)
    empty = tmp_path / "no_dataset"
    empty.mkdir()
    with pytest.raises(DataError) as err:
        _train_runs([_Run(cfg, tmp_path / f"bad{i}", "stage1", i) for i in range(2)], empty, "cpu", False, jobs=2)
    assert str(empty) in str(err.value) and err.value.path is not None


@pytest.mark.parametrize("enabled", [True, False])
def test_stage1_tracked_scores_stage1_files_with_the_continued_tracks(dropped_car, tmp_path, monkeypatch, enabled):
    """The labels as stage 1's files, one car removed in one frame: the row writes and scores exactly what
    ``m3det track --continuation`` writes for those files (the continued car among them); with continuation off,
    the input boxes alone."""
    import shutil
    from collections import Counter

    import numpy as np

    from m3det.cli import main
    from m3det.data.registry import open_dataset
    from m3det.engine import ablate
    from m3det.evaluation.kitti_format import read_label_folder

    data, det, _, _ = dropped_car
    shutil.copytree(det, tmp_path / "stage1_val_detections")
    cfg = load_config("synthetic", ["training.val_split=train", f"tracking.continuation.enabled={enabled}"])
    ds = open_dataset(data, cfg, load_images=False)
    ids = ds.frame_ids("train")
    scored = {}
    monkeypatch.setattr(ablate, "_figures", lambda cfg, gt, det: scored.update(det) or {"eaa": {}})
    ablate._score_stage1_tracked("tracked", cfg, ds, ids, tmp_path)
    assert sorted(p.stem for p in ablate.tracked_detections_dir(tmp_path, "tracked").glob("*.txt")) == sorted(ids)
    assert main(["track", "--data", str(data), "--det", str(det), "--config", "synthetic", "--set",
                 "training.val_split=train", "--continuation", str(tmp_path / "cont")]) == 0
    files = read_label_folder(tmp_path / "cont", ids, require_score=True)
    inputs = read_label_folder(det, ids, require_score=True)
    assert sorted(scored) == sorted(files) == sorted(ids)
    continued = 0
    for f in ids:
        a = scored[f]
        continued += int((a.score < 1).sum())  # the labels score 1; a continued track scores its mean (1) * 0.5
        if enabled:
            b = files[f]
            assert a.names.tolist() == b.names.tolist(), f
            np.testing.assert_allclose(a.loc, b.loc, atol=1e-3)
            np.testing.assert_allclose(a.score, b.score, atol=1e-4)
        else:  # input boxes of the configured classes only (those the protocol's output filter keeps)
            def rows(lab):
                return Counter((str(n), round(float(x), 2), round(float(z), 2)) for n, (x, _, z) in
                               zip(lab.names, lab.loc))

            assert not rows(a) - rows(inputs[f]) and len(a.names) > 0, f
    assert (continued >= 1) if enabled else (continued == 0)


def test_tracker_only_rows_train_nothing_and_track_with_their_own_settings(tmp_path_factory, tmp_path, monkeypatch):
    """kind stage1_tracked: scored from stage 1's files with the row's ``set`` (and the command's overrides)."""
    from m3det.engine import ablate
    from m3det.engine.ablate import AblationTable, Variant

    world = make_world(tmp_path_factory.getbasetemp() / "stage2")
    table = AblationTable(title="t", layout="marks", columns=["Model"], variants=[
        Variant(name="stage1", kind="stage1", marks=["stage 1"]),
        Variant(name="off", kind="stage1_tracked", marks=["off"], set=["tracking.continuation.enabled=false"]),
        Variant(name="on", kind="stage1_tracked", marks=["on"], set=["tracking.continuation.min_hits=2"])])
    seen = []
    real = ablate._score_stage1_tracked

    def spy(name, cfg, ds, val_ids, out):
        seen.append((name, cfg.tracking.continuation.enabled, cfg.tracking.continuation.min_hits,
                     cfg.training.num_threads))
        assert (out / "stage1_val_detections").is_dir()  # stage 1 was scored first, its files are there
        return real(name, cfg, ds, val_ids, out)

    monkeypatch.setattr(ablate, "_score_stage1_tracked", spy)
    over = ["training.num_threads=1", "training.eval_batch_size=1", "tracking.continuation.enabled=true"]
    report = run_ablation("t", table, world.data, tmp_path / "abl", stage1=world.stage1, overrides=over,
                          progress=False)
    assert seen == [("off", False, 3, 1), ("on", True, 2, 1)]
    assert [r.variant.name for r in report.results] == ["stage1", "off", "on"]
    assert all(len(r.figures) == 1 for r in report.results)
    assert not (tmp_path / "abl" / "runs").exists()  # nothing trained


def test_score_on_repeats_the_tables_figures_on_its_own_data_and_scores_a_test_world(tmp_path_factory, tmp_path,
                                                                                     monkeypatch, capfd):
    """:func:`score_on`: every row's checkpoint scored on other data. On the ablation's own data it repeats the
    table's detection files byte for byte; on a test world it writes detection files for that world's validation
    frames, each row's config rebuilt as it was trained (the command's overrides, then the table's base and the
    row's values) and a changed setting named on stderr; scored again, it evaluates only a checkpoint that
    changed."""
    import os

    import m3det.engine.evaluate
    from m3det.data.registry import open_dataset
    from m3det.data.synthetic.config import SynthConfig
    from m3det.data.synthetic.generate import generate
    from m3det.engine import ablate
    from m3det.engine.ablate import AblationTable, Variant, score_on

    from stage2_setup import SYNTH

    world = make_world(tmp_path_factory.getbasetemp() / "stage2")
    tiny = load_config("tiny")
    assert (tiny.tracking.continuation.enabled, tiny.tracking.max_age, tiny.model.stage2.num_frames) == (False, 2, 3)
    table = AblationTable(title="t", layout="controls", reference="s2", columns=["Model"],
                          base=["training.lr=0.0005"], variants=[
        Variant(name="stage1", kind="stage1", marks=["stage 1"]),
        Variant(name="tracked", kind="stage1_tracked", marks=["tracked"], set=["tracking.continuation.enabled=false"]),
        Variant(name="ft", kind="stage1_finetune", marks=["(a)"]),
        Variant(name="b", kind="stage2", marks=["(b)"], set=["model.stage2.num_frames=1"]),
        Variant(name="s2", kind="stage2", marks=["stage 2"])])
    over = ["training.stage2_epochs=1", "training.max_steps=1", "training.num_threads=1", "training.eval_batch_size=1",
            "cache.dtype=float32"]
    report = run_ablation("t", table, world.data, tmp_path / "abl", stage1=world.stage1, overrides=over,
                          progress=False)
    same = score_on(report, world.data, tmp_path / "own", over, progress=False)
    assert [r.figures for r in same.results] == [r.figures for r in report.results]
    assert [r.run_dirs for r in same.results] == [r.run_dirs for r in report.results]
    # not only the (untrained, near-zero) figures: every detection file is the one the table was scored from
    for mine, theirs in [("stage1_val_detections", tmp_path / "abl" / "stage1_val_detections"),
                         ("tracked/tracked", tmp_path / "abl" / "tracked" / "tracked"),
                         *[(f"runs/{r}/seed0/val_detections",
                            tmp_path / "abl" / "runs" / r / "seed0" / "val_detections") for r in ("ft", "b", "s2")]]:
        files = sorted(theirs.glob("*.txt"))
        assert files and sum(len(f.read_text().splitlines()) for f in files) > 0, mine
        assert [f.name for f in sorted((tmp_path / "own" / mine).glob("*.txt"))] == [f.name for f in files]
        assert all((tmp_path / "own" / mine / f.name).read_bytes() == f.read_bytes() for f in files), mine
    assert "score_on:" not in capfd.readouterr().err  # rebuilt as trained: nothing changed

    other = tmp_path / "test_world"
    generate(SynthConfig(**{**SYNTH, "seed": 5, "frames": 7, "clip_id_gap": 40}), other, overwrite=True)
    val_ids = open_dataset(other, tiny).frame_ids("val")
    assert val_ids and not set(val_ids) & set(open_dataset(world.data, tiny).frame_ids("val"))
    seen = []
    real_eval, real_track = ablate._evaluate_checkpoint, ablate._score_stage1_tracked

    def spy_eval(cfg, checkpoint, ds, ids, *args):
        seen.append((Path(checkpoint).parent.parent.parent.name, cfg.model.stage2.num_frames,
                     cfg.tracking.continuation.enabled, cfg.tracking.max_age, cfg.training.lr))
        assert ds.root == other and ids == val_ids
        return real_eval(cfg, checkpoint, ds, ids, *args)

    def spy_track(name, cfg, ds, ids, out):
        seen.append((name, cfg.model.stage2.num_frames, cfg.tracking.continuation.enabled, cfg.tracking.max_age,
                     cfg.training.lr))
        return real_track(name, cfg, ds, ids, out)

    monkeypatch.setattr(ablate, "_evaluate_checkpoint", spy_eval)
    monkeypatch.setattr(ablate, "_score_stage1_tracked", spy_track)
    later = [*over, "tracking.continuation.enabled=true", "tracking.max_age=5"]  # the recipe changed since
    tested = score_on(report, other, tmp_path / "test", later, progress=False)
    # the row's values come after the command's (the tracked row keeps its own switch); the base is the stage-2 rows'
    lr = tiny.training.lr
    assert lr != 0.0005 and seen[1:] == [("tracked", 3, False, 5, lr), ("ft", 3, True, 5, lr),
                                         ("b", 1, True, 5, 0.0005), ("s2", 3, True, 5, 0.0005)]
    err = capfd.readouterr().err
    assert f"score_on: {tmp_path / 'abl' / 'runs' / 'ft' / 'seed0'} is scored with today's settings of " \
           f"tracking.continuation.enabled, tracking.max_age, not the ones it trained with" in err
    assert f"{tmp_path / 'abl' / 'runs' / 's2' / 'seed0'} is scored with today's settings of " \
           f"tracking.continuation.enabled, tracking.max_age, not" in err
    for row, folder in [("stage1", "stage1_val_detections"), ("tracked", "tracked/tracked"),
                        ("ft", "runs/ft/seed0/val_detections"), ("b", "runs/b/seed0/val_detections"),
                        ("s2", "runs/s2/seed0/val_detections")]:
        files = sorted((tmp_path / "test" / folder).glob("*.txt"))
        assert [p.stem for p in files] == val_ids, row
        assert sum(len(f.read_text().splitlines()) for f in files) > 0, row  # the test world's boxes, not none
    assert all(len(r.figures) == 1 and 0.0 <= r.values()[0] <= 100.0 for r in tested.results)
    # two checkpoints at a time, each in its own spawned process: the same figures and files; this process then
    # reads the workers' figures back and evaluates only stage 1 itself (the patch does not reach the workers)
    here = []
    real_split = m3det.engine.evaluate.evaluate_split

    def count_here(model, ds, ids, cfg, device, det_dir, *args, **kwargs):
        here.append(Path(det_dir).name)
        return real_split(model, ds, ids, cfg, device, det_dir, *args, **kwargs)

    monkeypatch.setattr(m3det.engine.evaluate, "evaluate_split", count_here)
    par = score_on(report, other, tmp_path / "test_par", later, progress=False, jobs=2)
    monkeypatch.setattr(m3det.engine.evaluate, "evaluate_split", real_split)
    assert here == ["stage1_val_detections"]
    assert [r.figures for r in par.results] == [r.figures for r in tested.results]
    assert "score_on: scored" in (err := capfd.readouterr().err) and "(3/3)" in err  # the three trained runs
    for r in ("ft", "b", "s2"):
        one, two = (sorted((tmp_path / d / "runs" / r / "seed0" / "val_detections").glob("*.txt"))
                    for d in ("test", "test_par"))
        assert [f.name for f in one] == [f.name for f in two]
        assert all(x.read_bytes() == y.read_bytes() for x, y in zip(one, two)), r
    assert json.loads((tmp_path / "test" / "t.json").read_text())["rows"][4]["figures"] == tested.results[4].figures

    evaluated = []

    def count_eval(model, ds, ids, cfg, device, det_dir, *args, **kwargs):
        evaluated.append(Path(det_dir).relative_to(tmp_path / "test"))
        return real_split(model, ds, ids, cfg, device, det_dir, *args, **kwargs)

    real_split = m3det.engine.evaluate.evaluate_split
    monkeypatch.setattr(m3det.engine.evaluate, "evaluate_split", count_eval)
    again = score_on(report, other, tmp_path / "test", later, progress=False)
    assert evaluated == [] and [r.figures for r in again.results] == [r.figures for r in tested.results]
    s2 = tmp_path / "abl" / "runs" / "s2" / "seed0" / "checkpoints" / "last.pt"
    st = s2.stat()
    os.utime(s2, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # as a run retrained into the same folder
    score_on(report, other, tmp_path / "test", later, progress=False)
    assert evaluated == [Path("runs/s2/seed0/val_detections")]
    score_on(report, other, tmp_path / "test", [*later, "tracking.max_age=6"], progress=False)  # another config
    assert evaluated[1:] == [Path("stage1_val_detections"), *[Path(f"runs/{r}/seed0/val_detections")
                                                              for r in ("ft", "b", "s2")]]
