"""configs/bench_accuracy.yaml: the shipped benchmark validates, and a bad run config is refused before any work."""

import json

import pytest

from m3det.config import load as load_config
from m3det.engine.bench_accuracy import load_accuracy_config
from m3det.errors import ConfigError


def test_shipped_benchmark_runs_validate():
    acc = load_accuracy_config(None)
    assert acc.seeds == 5  # README and BENCHMARKS quote the benchmark's 5 seeds
    assert set(acc.vod.detectors) == {"camera_radar", "radar_only"}
    assert acc.vod.worlds == [0, 1] and acc.tj4d.worlds == [0]  # README and BENCHMARKS name both worlds
    assert acc.vod.test.seed == 100 and acc.tj4d.test is None  # and the VoD part's test world
    cfg = load_config(acc.vod.preset, acc.sets(acc.vod))
    # the recipe BENCHMARKS documents, read back through the config system
    assert (cfg.tracking.birth_score_threshold, cfg.tracking.max_age) == (0.1, 4)
    assert cfg.model.stage2.fusion_scope == "tracks"
    assert cfg.model.head.tracker_score_threshold == 0.1
    assert cfg.cache.camera_dropout == 0.3 and cfg.data.camera_dropout == 0  # training frames only
    assert (cfg.training.epochs, cfg.training.val_every, cfg.training.stage2_epochs) == (12, 6, 6)


def test_tj4d_part_runs_the_vod_parts_stage2_recipe():
    """The TJ4D layout's own preset keeps the library defaults (births 0.3, max_age 2, fusion over the whole map);
    the benchmark's TJ4D part runs the VoD part's stage-2 recipe instead (``stage2_recipe``, which neither layout's
    own overrides undo), so the two layouts compare."""
    acc = load_accuracy_config(None)
    vod = load_config(acc.vod.preset, acc.sets(acc.vod))
    tj4d = load_config(acc.tj4d.preset, acc.sets(acc.tj4d))
    plain = load_config(acc.tj4d.preset)

    def recipe(c):
        return (c.tracking.birth_score_threshold, c.tracking.max_age, c.tracking.continuation.enabled,
                c.model.stage2.fusion_scope, c.model.head.tracker_score_threshold, c.cache.camera_dropout,
                c.cache.full_maps, c.training.stage2_epochs, c.model.stage2.num_frames)

    assert recipe(tj4d) == recipe(vod)
    # the plain preset's values: every one of them differs, so the overrides carry each key of the recipe
    # (num_frames aside, which both presets set to 5)
    assert recipe(plain) == (0.3, 2, False, "map", 0.05, 0.0, False, 18, 5)
    assert all(p != v for p, v in zip(recipe(plain)[:-1], recipe(vod)[:-1]))
    assert tj4d.data.classes == ["Car", "Pedestrian", "Cyclist", "Truck"] and tj4d.evaluation.protocol == "tj4d"


def test_bad_override_is_refused_at_load():
    with pytest.raises(ConfigError, match=r"vod\.overrides with model\.detector=camera_radar: .*tracking\.max_age"):
        load_accuracy_config(None, ["vod.overrides=[tracking.max_age=-1]"])


def test_bad_recipe_entry_is_refused_at_load():
    with pytest.raises(ConfigError, match=r"vod\.overrides with model\.detector=camera_radar: .*tracking\.max_age"):
        load_accuracy_config(None, ["stage2_recipe=[tracking.max_age=-1]"])


def test_unknown_detector_is_refused_at_load():
    with pytest.raises(ConfigError, match="model.detector=lidar"):
        load_accuracy_config(None, ["vod.detectors=[lidar]"])


def test_bad_tj4d_override_is_refused_at_load():
    with pytest.raises(ConfigError, match=r"tj4d\.overrides: .*training\.lr"):
        load_accuracy_config(None, ["tj4d.overrides=[training.lr=-1]"])


def test_worlds_must_be_distinct_and_the_seed_is_not_a_synth_key():
    with pytest.raises(ConfigError, match=r"vod\.worlds: .*distinct non-negative"):
        load_accuracy_config(None, ["vod.worlds=[0, 1, 0]"])
    with pytest.raises(ConfigError, match=r"tj4d\.worlds: .*distinct non-negative"):
        load_accuracy_config(None, ["tj4d.worlds=[-1]"])
    with pytest.raises(ConfigError, match=r"vod\.synth: .*`worlds`"):
        load_accuracy_config(None, ["vod.synth={clips: 12, frames: 80, seed: 3}"])


def test_the_test_world_is_no_training_world_and_vod_only():
    with pytest.raises(ConfigError, match=r"vod: .*test.seed 1 is one of the worlds \[0, 1\].*another test.seed"):
        load_accuracy_config(None, ["vod.test={seed: 1}"])
    with pytest.raises(ConfigError, match=r"vod\.test\.synth: .*test\.seed"):
        load_accuracy_config(None, ["vod.test={seed: 7, synth: {seed: 7}}"])
    with pytest.raises(ConfigError, match=r"vod: .*test\.synth.*clipz"):  # at load, not after hours of training
        load_accuracy_config(None, ["vod.test={seed: 7, synth: {clipz: 3}}"])
    for seed in (7, 0):  # 0: one of the TJ4D worlds too; the layout is what is wrong
        with pytest.raises(ConfigError, match=r"tj4d: .*VoD layout only"):
            load_accuracy_config(None, [f"tj4d.test={{seed: {seed}}}"])
    with pytest.raises(ConfigError, match=r"vod\.test\.seed"):
        load_accuracy_config(None, ["vod.test={seed: -2}"])
    assert load_accuracy_config(None, ["vod.test=null"]).vod.test is None


def test_world_zero_keeps_a_one_world_benchmarks_folders(tmp_path):
    from m3det.engine.bench_accuracy import world_dir

    assert world_dir(tmp_path, "vod_camera_radar", 0) == tmp_path / "vod_camera_radar"
    assert world_dir(tmp_path, "data_vod", 2) == tmp_path / "data_vod_w2"


def _report(stage1: float, rows: dict[str, list[float]], table=None, protocol: str = "vod"):
    """A finished table's report from figures: every row's EAA mAP as given, its RoI mAP 20 above (stage 1's 10
    above); ``table`` defaults to the controls table."""
    from m3det.engine.ablate import AblationReport, VariantResult, load_tables

    table = table or load_tables()["controls"]
    by_name = {v.name: v for v in table.variants}

    def figs(v: float, roi: float) -> dict:
        return {"eaa": {"mAP": v}, "roi": {"mAP": v + roi}} if protocol == "vod" else {"eaa": {"mAP": v}}

    results = [VariantResult(by_name["stage1"], [0], [figs(stage1, 10)])]
    results += [VariantResult(by_name[n], list(range(len(vals))), [figs(v, 20) for v in vals])
                for n, vals in rows.items()]
    return AblationReport("controls", table, results, "s1.pt", protocol)


def test_over_worlds_pools_each_runs_gain_over_its_own_worlds_stage1():
    """Hand-computed: world 0 (stage 1 30) and world 1 (stage 1 34), two seeds a row.
    Gains pooled over worlds x seeds: stage 2 5, 6 | 3, 5: mean 4.75, sample std sqrt(19/12); (b) 1, 2 | 1, 1: mean
    1.25, std 0.5. (Gains over one stage 1 pooled over the worlds, 32, would give stage 2 3, 4, 5, 7 and (b) -1, 0,
    3, 3: other stds.) Verdicts within each world: stage 2 vs (b) differs by 4 (world 0) and 3 (world 1): gain 3.5;
    the seed variances pooled over the worlds are (0.5 + 2) / 2 = 1.25 for stage 2 and (0.5 + 0) / 2 = 0.25 for (b):
    needs 2 * sqrt(1.5) (a gain); vs (c) 2 and 1.5: gain 1.75 against 2 * sqrt(1.25 + 0.5) (no gain); vs stage 1
    (one checkpoint a world: no spread) 5.5 and 4: 4.75 against 2 * sqrt(1.25)."""
    import math

    from m3det.engine.bench_accuracy import format_over_worlds, over_worlds

    reports = {0: _report(30.0, {"no_history": [31.0, 32.0], "shuffled": [33.0, 34.0], "stage2": [35.0, 36.0]}),
               1: _report(34.0, {"no_history": [35.0, 35.0], "shuffled": [36.0, 37.0], "stage2": [37.0, 39.0]})}
    s = over_worlds(reports)
    assert s["worlds"] == [0, 1] and s["reference"] == "stage2" and s["protocol"] == "vod"
    st2 = s["rows"]["stage2"]["eaa"]
    assert st2["n"] == 4 and st2["mean"] == pytest.approx(4.75) and st2["std"] == pytest.approx(math.sqrt(19 / 12))
    nh = s["rows"]["no_history"]["eaa"]
    assert nh["mean"] == pytest.approx(1.25) and nh["std"] == pytest.approx(0.5)
    # the corridor's gains: each run's RoI (value + 20) over its world's RoI stage 1 (stage 1 + 10)
    assert s["rows"]["stage2"]["roi"]["mean"] == pytest.approx(14.75)
    assert s["rows"]["stage1"]["eaa"] == {"mean": 0.0, "std": 0.0, "n": 2}
    b = s["controls"]["no_history"]
    assert b["gain"] == pytest.approx(3.5) and b["needed"] == pytest.approx(2 * math.sqrt(1.5))
    assert b["excess"] == pytest.approx(3.5 - b["needed"]) and b["beats"] is True
    c = s["controls"]["shuffled"]
    assert c["gain"] == pytest.approx(1.75) and c["needed"] == pytest.approx(2 * math.sqrt(1.75))
    assert c["beats"] is False
    s1 = s["controls"]["stage1"]
    assert s1["gain"] == pytest.approx(4.75) and s1["needed"] == pytest.approx(2 * math.sqrt(1.25)) and s1["beats"]
    md = format_over_worlds(s, reports[0].table).splitlines()
    assert md[0] == "**Gain over each world's stage 1 (3D mAP points), mean ± std over worlds × seeds (worlds 0, 1)**"
    assert md[2:4] == ["| Model | gain EAA | gain RoI | runs |", "|---|---|---|---|"]
    assert "| stage 2 | +4.75 ± 1.26 | +14.75 ± 1.26 | 4 |" in md
    assert "- stage2 vs shuffled: +1.75 EAA, the worlds' mean of each world's difference: no gain (needs > 2.65: " \
           "2 std of the seeds within a world)" in md


def test_over_one_world_and_the_tj4d_protocol():
    """One world: the gains alone (its own table prints the verdicts); the TJ4D protocol has one region (its 3D
    mAP) and the Table III table no reference row, so no verdicts."""
    from m3det.engine.bench_accuracy import _stage2_table, format_over_worlds, over_worlds

    one = {0: _report(30.0, {"no_history": [31.0, 33.0], "stage2": [35.0, 36.0]})}
    md = format_over_worlds(over_worlds(one), one[0].table)
    assert "over seeds**" in md and "over worlds" not in md and "- stage2 vs" not in md
    # one world: the verdict is that world's own (ablate.gain_needed, as its table prints it)
    from m3det.engine.ablate import gain_needed

    c = over_worlds(one)["controls"]["no_history"]
    assert (c["gain"], c["needed"]) == pytest.approx(gain_needed([35.0, 36.0], [31.0, 33.0]))
    table = _stage2_table(2)
    tj = {0: _report(20.0, {"stage1_tracked": [21.0], "stage2": [24.0, 26.0]}, table, "tj4d"),
          2: _report(22.0, {"stage1_tracked": [22.5], "stage2": [25.0, 26.0]}, table, "tj4d")}
    s = over_worlds(tj)
    assert s["controls"] == {} and set(s["rows"]["stage2"]) == {"eaa"}
    assert s["rows"]["stage2"]["eaa"]["mean"] == pytest.approx((4 + 6 + 3 + 4) / 4)
    assert s["rows"]["stage1_tracked"]["eaa"]["mean"] == pytest.approx(0.75)
    lines = format_over_worlds(s, table).splitlines()
    assert lines[2] == "| Model | gain 3D mAP | runs |" and "| stage 1 + M3 | +4.25 ± 1.26 | 4 |" in lines


def test_over_worlds_with_unequal_seed_counts_pools_the_variance_by_degrees_of_freedom():
    """World 0 with 3 seeds a row, world 1 with 2. Stage 2: 34, 35, 36 (stage 1 30) | 37, 39 (stage 1 34); (b): 31,
    32, 33 | 35, 35. Per-world differences 3 and 3: gain 3. Stage 2's sums of squares 2 and 2 over 2 + 1 degrees of
    freedom: variance 4/3 (the plain mean of the two variances, (1 + 2) / 2, would differ); (b)'s 2 and 0: 2/3.
    Needs 2 * sqrt(2) = 2.83. Rows: stage 2 gains 4, 5, 6 | 3, 5: mean 4.6 (world 0 weighs 3/5), while the
    stage-1 verdict's gain is the worlds' mean, (5 + 4) / 2 = 4.5. A reference with one seed a world: undecided;
    two worlds with different rows: refused."""
    import math

    from m3det.engine.bench_accuracy import format_over_worlds, over_worlds

    s = over_worlds({0: _report(30.0, {"no_history": [31.0, 32.0, 33.0], "stage2": [34.0, 35.0, 36.0]}),
                     1: _report(34.0, {"no_history": [35.0, 35.0], "stage2": [37.0, 39.0]})})
    b = s["controls"]["no_history"]
    assert b["gain"] == pytest.approx(3.0) and b["needed"] == pytest.approx(2 * math.sqrt(2)) and b["beats"] is True
    assert s["rows"]["stage2"]["eaa"]["mean"] == pytest.approx(4.6)
    assert s["controls"]["stage1"]["gain"] == pytest.approx(4.5)
    one_seed = {0: _report(30.0, {"no_history": [31.0], "stage2": [35.0]}),
                1: _report(34.0, {"no_history": [35.0], "stage2": [37.0]})}
    u = over_worlds(one_seed)
    assert u["controls"]["no_history"] == {"gain": pytest.approx(3.0), "needed": None, "excess": None, "beats": None}
    assert "undecided (needs 2 reference runs in a world)" in format_over_worlds(u, one_seed[0].table)
    with pytest.raises(ValueError, match="different rows"):
        over_worlds({0: _report(30.0, {"no_history": [31.0], "stage2": [35.0, 36.0]}),
                     1: _report(34.0, {"stage2": [37.0, 38.0]})})


def test_a_tiny_tj4d_part_runs_end_to_end_on_two_worlds(tmp_path):
    """The TJ4D part on a few frames (one training step a stage) and two synthetic worlds: each world has its own
    data and stage 1; the Table III rows (stage 1, stage 1 + track continuation, stage 1 + M3, each scored with the
    TJ4D protocol: 3D and BEV AP per class with Truck) hold one run per world and seed."""
    from m3det.engine.bench_accuracy import run_accuracy

    steps = ["training.epochs=1", "training.stage2_epochs=1", "training.max_steps=1", "training.eval_batch_size=1",
             "cache.dtype=float32"]
    acc = load_accuracy_config(None, ["seeds=1", "vod.detectors=[]", "tj4d.worlds=[0, 3]",
                                      "tj4d.synth={clips: 3, frames: 6, layout: tj4d, image_width: 320, "
                                      "image_height: 200}"])
    acc = acc.model_copy(update={"tj4d": acc.tj4d.model_copy(update={"overrides": [*acc.tj4d.overrides, *steps]})})
    out = tmp_path / "acc"
    figs = run_accuracy(acc, out, progress=False)
    rows = figs["tj4d"]["rows"]
    assert list(rows) == ["Stage 1", "Stage 1 + track continuation", "Stage 1 + M3"]
    for results in rows.values():
        assert len(results) == 2 and all(set(r["3d"]) >= {"Car", "Pedestrian", "Cyclist", "Truck", "mAP"}
                                          for r in results)
    assert list(figs["tj4d"]["worlds"]) == ["0", "3"]
    assert figs["tj4d"]["over_worlds"]["rows"]["stage2"]["eaa"]["n"] == 2
    for w0, w3 in [("data_tj4d", "data_tj4d_w3"), ("tj4d", "tj4d_w3")]:
        assert (out / w0).is_dir() and (out / w3).is_dir()
    # each world's own stage 1, trained on its own data
    assert (out / "tj4d_w3" / "stage1" / "checkpoints" / "best.pt").is_file()
    for run_out, data in [("tj4d", "data_tj4d"), ("tj4d_w3", "data_tj4d_w3")]:
        assert json.loads((out / run_out / "stage1" / "run.json").read_text())["data"] == str(out / data)
    # another world: the synthetic seed reached the generator (the first frame's labels differ)
    first = sorted((out / "data_tj4d" / "training" / "label_2").glob("*.txt"))[0].name
    assert (out / "data_tj4d" / "training" / "label_2" / first).read_text() != \
        (out / "data_tj4d_w3" / "training" / "label_2" / first).read_text()
    assert "### World 3 (synthetic seed 3)" in figs["markdown"]
    assert "### Over the worlds (each row's runs of every world)" in figs["markdown"]
    assert "| Stage 1 + track continuation |" in figs["markdown"]
    assert (out / "accuracy.json").is_file()
    assert not (out / "data_vod_test100").exists()  # no VoD detector: no VoD test world to score on


def test_a_tiny_vod_part_scores_every_checkpoint_on_its_test_world(tmp_path):
    """The VoD part on a few frames (one training step a run), one world and a test world: the test world's data
    is generated with its own settings over the layout's, and every row of the controls table is scored on its
    held-out clips (the same rows, seeds and run folders as the world's own table)."""
    from m3det.engine.bench_accuracy import run_accuracy

    steps = ["training.epochs=1", "training.stage2_epochs=1", "training.max_steps=1", "training.eval_batch_size=1",
             "cache.dtype=float32"]
    acc = load_accuracy_config(None, ["seeds=1", "vod.worlds=[0]", "vod.detectors=[radar_only]", "tj4d=null",
                                      "vod.synth={clips: 3, frames: 6, image_width: 320, image_height: 200}",
                                      "vod.test={seed: 7, synth: {clips: 4, val_fraction: 0.75}}"])
    acc = acc.model_copy(update={"vod": acc.vod.model_copy(update={"overrides": [*acc.vod.overrides, *steps]})})
    out = tmp_path / "acc"
    figs = run_accuracy(acc, out, progress=False)
    clips = json.loads((out / "data_vod_test7" / "clips.json").read_text())["clips"]
    assert len(clips) == 4 and sum(c["split"] == "val" for c in clips) == 3
    test = figs["vod"]["radar_only"]["test"]
    assert (test["seed"], test["clips"], list(test["worlds"])) == (7, 3, ["0"])
    own = figs["vod"]["radar_only"]["worlds"]["0"]["ablation"]["rows"]
    scored = test["worlds"]["0"]["ablation"]["rows"]
    assert [(r["name"], r["seeds"], r["run_dirs"]) for r in scored] == [(r["name"], r["seeds"], r["run_dirs"])
                                                                         for r in own]
    assert [r["name"] for r in scored] == ["stage1", "stage1_tracked", "finetune", "no_history", "shuffled", "stage2"]
    val_ids = sorted(i for c in clips if c["split"] == "val" for i in c["frames"])
    folder = out / "vod_radar_only" / "test7"
    for sub in ["stage1_val_detections", "tracked/stage1_tracked",
                *[f"runs/{r}/seed0/val_detections" for r in ("finetune", "no_history", "shuffled", "stage2")]]:
        assert sorted(p.stem for p in (folder / sub).glob("*.txt")) == val_ids, sub
    assert set(test["over_worlds"]["controls"]) == {"stage1", "stage1_tracked", "finetune", "no_history", "shuffled"}
    assert "### Scored on the test world (synthetic seed 7: 3 validation clips that no run trained on)" in \
        figs["markdown"] and "#### World 0's checkpoints" in figs["markdown"] and "#### Over the worlds" in \
        figs["markdown"]
    # the layout's other settings (80 frames a clip in the shipped file: 6 here), the test world's own seed
    assert all(len(c["frames"]) == 6 for c in clips)
    first = sorted((out / "data_vod" / "radar" / "training" / "label_2").glob("*.txt"))[0].name
    assert (out / "data_vod" / "radar" / "training" / "label_2" / first).read_text() != \
        (out / "data_vod_test7" / "radar" / "training" / "label_2" / first).read_text()
