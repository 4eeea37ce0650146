"""Config loading: presets validate, errors name the key path, overrides apply, base: resolves one level."""

from __future__ import annotations

import re

import pytest
import yaml

from m3det import config
from m3det.errors import ConfigError


@pytest.mark.parametrize("name", ["synthetic", "vod", "tj4d"])
def test_presets_load(name):
    cfg = config.load(name)
    assert cfg.name == name
    assert [a.name for a in cfg.model.head.anchors] == cfg.data.classes


def test_vod_preset_has_the_papers_values():
    cfg = config.load("vod")
    assert cfg.data.point_cloud_range == [0.0, -25.6, -3.0, 51.2, 25.6, 2.0]
    assert cfg.bev_grid_size() == (320, 320)  # F_L 320 x 320 -> F_G 160 x 160
    sizes = {a.name: a.size for a in cfg.model.head.anchors}
    assert sizes == {"Car": [3.9, 1.6, 1.56], "Pedestrian": [0.8, 0.6, 1.73], "Cyclist": [1.76, 0.6, 1.73]}
    assert cfg.model.stage2.num_frames == 5
    assert cfg.training.lr == pytest.approx(2e-4)
    assert cfg.training.stage2_epochs == 18
    assert cfg.model.head.loss_weights == {"loc": 2.0, "cls": 1.0, "dir": 0.2}


def test_tj4d_preset_has_the_papers_values():
    cfg = config.load("tj4d")
    assert cfg.data.point_cloud_range == [0.0, -39.68, -4.0, 69.12, 39.68, 2.0]
    sizes = {a.name: a.size for a in cfg.model.head.anchors}
    assert sizes["Truck"] == [10.76, 2.66, 3.47]
    assert sizes["Car"] == [4.56, 1.84, 1.7]
    assert sizes["Cyclist"] == [1.77, 0.78, 1.6]
    assert sizes["Pedestrian"] == [0.8, 0.6, 1.69]


def test_unknown_key_names_the_path(tmp_path):
    p = tmp_path / "c.yaml"
    raw = yaml.safe_load((config.PRESETS_DIR / "vod.yaml").read_text())
    raw["tracking"]["giou_thr_lwo"] = 0.1
    p.write_text(yaml.safe_dump(raw))
    with pytest.raises(ConfigError, match=r"tracking\.giou_thr_lwo: unknown key"):
        config.load(p)


def test_wrong_type_names_the_path():
    with pytest.raises(ConfigError, match=r"training\.batch_size"):
        config.load("vod", ["training.batch_size=four"])
    with pytest.raises(ConfigError, match=r"model\.head\.anchors\.1\.size"):
        config.load("vod", ["model.head.anchors.1.size=[1, 2]"])


def test_overrides_apply_and_parse_yaml_values():
    cfg = config.load("synthetic", ["training.lr=0.01", "data.classes=[Car, Pedestrian, Cyclist]",
                                    "model.head.anchors.0.bottom_z=-1.5", "tracking.world_frame=sensor"])
    assert cfg.training.lr == 0.01
    assert cfg.model.head.anchors[0].bottom_z == -1.5
    assert cfg.tracking.world_frame == "sensor"


def test_bad_override_syntax():
    with pytest.raises(ConfigError, match="expected key.path=value"):
        config.load("vod", ["training.lr"])
    with pytest.raises(ConfigError, match="no list item 7"):
        config.load("vod", ["model.head.anchors.7.bottom_z=0"])


def test_base_one_level(tmp_path):
    (tmp_path / "a.yaml").write_text("base: vod.yaml\nname: a\n")
    (tmp_path / "vod.yaml").write_text((config.PRESETS_DIR / "vod.yaml").read_text())
    cfg = config.load(tmp_path / "a.yaml")
    assert cfg.name == "a" and cfg.bev_grid_size() == (320, 320)
    (tmp_path / "b.yaml").write_text("base: a.yaml\n")
    with pytest.raises(ConfigError, match="one level deep"):
        config.load(tmp_path / "b.yaml")


def test_a_copied_preset_finds_its_base_from_any_folder(tmp_path, monkeypatch):
    # `base: vod.yaml` of a preset copied elsewhere: not beside the copy, so the packaged preset
    (tmp_path / "cfgs").mkdir()
    copy = tmp_path / "cfgs" / "mytiny.yaml"
    copy.write_text((config.PRESETS_DIR / "tiny.yaml").read_text())
    want = config.dump(config.load("tiny"))
    monkeypatch.chdir(tmp_path)
    assert config.dump(config.load("cfgs/mytiny.yaml")) == want
    monkeypatch.chdir(copy.parent)
    assert config.dump(config.load("mytiny.yaml")) == want
    assert config.dump(config.load(copy)) == want


def test_base_may_name_a_preset(tmp_path):
    (tmp_path / "a.yaml").write_text("base: vod\nname: a\n")
    cfg = config.load(tmp_path / "a.yaml")
    assert cfg.name == "a" and cfg.bev_grid_size() == config.load("vod").bev_grid_size()
    # synthetic is found, but has a base of its own: the one-level rule names the file that asked for it
    (tmp_path / "s.yaml").write_text("base: synthetic\n")
    with pytest.raises(ConfigError, match=r"s\.yaml: base: synthetic \(.*synthetic\.yaml\) has a base: of its own"):
        config.load(tmp_path / "s.yaml")


def test_a_bare_base_name_finds_a_yaml_file_beside(tmp_path):
    """``base: common`` (no preset of that name) is ``common.yaml`` beside the file, as before presets had names."""
    (tmp_path / "common.yaml").write_text("base: vod\nname: common\ntraining: {lr: 0.005}\n")
    (tmp_path / "mine.yaml").write_text("base: common\nname: mine\n")
    with pytest.raises(ConfigError, match="one level deep|has a base: of its own"):
        config.load(tmp_path / "mine.yaml")  # common has a base itself: found, then the one-level rule
    (tmp_path / "common.yaml").write_text((config.PRESETS_DIR / "vod.yaml").read_text() + "\n")
    cfg = config.load(tmp_path / "mine.yaml")
    assert cfg.name == "mine" and cfg.bev_grid_size() == config.load("vod").bev_grid_size()


@pytest.mark.parametrize("value, problem", [
    ("5", "base: expected a preset name or a YAML file path, got 5"),
    ("[a]", "base: expected a preset name or a YAML file path, got ['a']"),
    ("''", "base: expected a preset name or a YAML file path, got ''"),
    ("nope.yaml", "base: 'nope.yaml' is neither a preset nor a file beside c.yaml"),
])
def test_a_bad_base_is_a_config_error_naming_the_file(tmp_path, value, problem):
    path = tmp_path / "c.yaml"
    path.write_text(f"base: {value}\nname: c\n")
    with pytest.raises(ConfigError) as err:
        config.load(path)
    assert str(err.value) == f"{path}: {problem}"


def test_set_errors_name_the_override_that_caused_them(tmp_path):
    with pytest.raises(ConfigError) as err:
        config.load("vod", ["training.epochs=3", "training.lr=abc"])
    assert str(err.value).startswith("--set training.lr=abc: training.lr: Input should be a valid number")
    with pytest.raises(ConfigError) as err:  # a section's own check, under the override's key
        config.load("vod", ["model.head.anchors.0.matched_iou=0.1"])
    assert str(err.value).startswith("--set model.head.anchors.0.matched_iou=0.1: model.head.anchors.0: ")
    with pytest.raises(ConfigError) as err:  # a cross-section check: the file alone validates, so the overrides
        config.load("vod", ["data.classes=[Car]"])
    assert str(err.value).startswith("--set data.classes=[Car]: <root>: ")
    bad = tmp_path / "bad.yaml"
    bad.write_text("base: vod\ntraining: {lr: abc}\n")
    with pytest.raises(ConfigError) as err:  # the file's own mistake, with an unrelated override
        config.load(bad, ["training.epochs=3"])
    assert str(err.value).startswith(f"{bad}: training.lr: ")


@pytest.mark.parametrize("override", ["training.lr=inf", "training.lr=.nan", "training.lr=-.inf",
                                      "data.point_cloud_range=[0, -25.6, -3, .inf, 25.6, 2]",
                                      "model.head.loss_weights.loc=nan"])
def test_non_finite_numbers_are_rejected(override):
    with pytest.raises(ConfigError, match=f"--set {re.escape(override)}: .*Input should be a finite number"):
        config.load("vod", [override])


def test_non_finite_numbers_in_a_file_are_rejected(tmp_path):
    path = tmp_path / "inf.yaml"
    path.write_text("base: vod\ntraining: {lr: .inf}\n")
    with pytest.raises(ConfigError, match=f"{re.escape(str(path))}: training.lr: Input should be a finite number"):
        config.load(path)


def test_synthetic_inherits_vod_and_overrides():
    syn, vod = config.load("synthetic"), config.load("vod")
    assert syn.data.point_cloud_range == vod.data.point_cloud_range
    assert syn.data.label_field2 == "track_id"
    assert syn.bev_grid_size() == (160, 160)


def test_cross_section_checks():
    with pytest.raises(ConfigError, match="data.classes"):
        config.load("vod", ["data.classes=[Car, Cyclist, Pedestrian]"])
    with pytest.raises(ConfigError, match="giou_thr_high"):
        config.load("vod", ["tracking.giou_thr_high=-0.9"])


def test_missing_and_invalid_yaml(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        config.load(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("data: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML at line"):
        config.load(bad)


def test_dump_round_trip():
    cfg = config.load("tj4d")
    again = config.load_dict(yaml.safe_load(config.dump(cfg)))
    assert again == cfg


def test_pillar_size_and_distance_bins_are_validated():
    with pytest.raises(ConfigError, match=r"model\.radar\.pillar_size: .*both positive"):
        config.load("synthetic", ["model.radar.pillar_size=[0, 0.16]"])
    with pytest.raises(ConfigError, match=r"model\.radar\.pillar_size"):
        config.load("synthetic", ["model.radar.pillar_size=[0.2]"])
    with pytest.raises(ConfigError, match=r"evaluation\.distance_bins: .*strictly increasing"):
        config.load("synthetic", ["evaluation.distance_bins=[50, 25]"])


def test_differences_names_every_differing_key_in_order():
    from m3det.config import differences

    a = {"x": 1, "s": {"p": [1, 2], "q": {"r": 0.5}}, "only_a": 3}
    b = {"x": 1, "s": {"p": [1, 3], "q": {"r": 0.5}}, "only_b": None}
    assert differences(a, b) == ["s.p", "only_a"]  # only_b is None on both sides (missing = None)
    assert differences(a, {**b, "only_b": 4}) == ["s.p", "only_a", "only_b"]
    assert differences(a["s"], b["s"], "s") == ["s.p"] and differences(a, a) == []
    # two configs: what one --set changes, and nothing else
    cfg, other = config.load("tiny"), config.load("tiny", ["tracking.max_age=7", "training.lr=0.123"])
    assert sorted(differences(cfg.model_dump(), other.model_dump())) == ["tracking.max_age", "training.lr"]
