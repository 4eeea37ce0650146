"""configs/bench_accuracy.yaml: the shipped benchmark validates, and a bad run config is refused before any work."""

import pytest

from m3det.config import load as load_config
from m3det.engine.bench_accuracy import load_accuracy_config
from m3det.errors import ConfigError


def test_shipped_benchmark_runs_validate():
    acc = load_accuracy_config(None)
    assert acc.seeds == 5  # README and BENCHMARKS quote the benchmark's 5 seeds
    assert set(acc.vod.detectors) == {"camera_radar", "radar_only"}
    cfg = load_config(acc.vod.preset, acc.vod.overrides)
    # the recipe BENCHMARKS documents, read back through the config system
    assert (cfg.tracking.birth_score_threshold, cfg.tracking.max_age) == (0.1, 4)
    assert cfg.model.stage2.fusion_scope == "tracks"
    assert cfg.model.head.tracker_score_threshold == 0.1
    assert cfg.cache.camera_dropout == 0.3 and cfg.data.camera_dropout == 0  # training frames only
    assert (cfg.training.epochs, cfg.training.val_every, cfg.training.stage2_epochs) == (12, 6, 6)


def test_bad_override_is_refused_at_load():
    with pytest.raises(ConfigError, match=r"vod\.overrides with model\.detector=camera_radar: .*tracking\.max_age"):
        load_accuracy_config(None, ["vod.overrides=[tracking.max_age=-1]"])


def test_unknown_detector_is_refused_at_load():
    with pytest.raises(ConfigError, match="model.detector=lidar"):
        load_accuracy_config(None, ["vod.detectors=[lidar]"])


def test_bad_tj4d_override_is_refused_at_load():
    with pytest.raises(ConfigError, match=r"tj4d\.overrides: .*training\.lr"):
        load_accuracy_config(None, ["tj4d.overrides=[training.lr=-1]"])
