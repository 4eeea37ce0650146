"""configs/bench_accuracy.yaml: the shipped benchmark validates, and a bad run config is refused before any work."""

import pytest

from m3det.config import load as load_config
from m3det.engine.bench_accuracy import load_accuracy_config
from m3det.errors import ConfigError


def test_shipped_benchmark_runs_validate():
    acc = load_accuracy_config(None)
    assert acc.seeds == 5  # README and BENCHMARKS quote the benchmark's 5 seeds
    assert set(acc.vod.detectors) == {"camera_radar", "radar_only"}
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


def test_a_tiny_tj4d_part_runs_end_to_end_with_the_tracker_only_row(tmp_path):
    """The TJ4D part on a few frames (one training step a stage): its table holds stage 1, stage 1 + track
    continuation and stage 1 + M3, each scored with the TJ4D protocol (3D and BEV AP per class with Truck)."""
    from m3det.engine.bench_accuracy import run_accuracy

    steps = ["training.epochs=1", "training.stage2_epochs=1", "training.max_steps=1", "training.eval_batch_size=1",
             "cache.dtype=float32"]
    acc = load_accuracy_config(None, ["seeds=1", "vod.detectors=[]",
                                      "tj4d.synth={clips: 3, frames: 6, layout: tj4d, image_width: 320, "
                                      "image_height: 200}"])
    acc = acc.model_copy(update={"tj4d": acc.tj4d.model_copy(update={"overrides": [*acc.tj4d.overrides, *steps]})})
    figs = run_accuracy(acc, tmp_path / "acc", progress=False)
    rows = figs["tj4d"]["rows"]
    assert list(rows) == ["Stage 1", "Stage 1 + track continuation", "Stage 1 + M3"]
    for results in rows.values():
        assert len(results) == 1 and set(results[0]["3d"]) >= {"Car", "Pedestrian", "Cyclist", "Truck", "mAP"}
    assert "| Stage 1 + track continuation |" in figs["markdown"]
