"""``SynthConfig``: every knob of the synthetic-sequence generator, with its documented default.

Each field is one ``m3det synth`` option (``dropout`` -> ``--dropout``), grouped in ``--help`` by the
``group`` of the field. The same values can come from a YAML mapping (``--config FILE``) and ``--set
key=value``. The defaults are calibrated so that the generated data matches the real fixture frames
(docs/DATA.md shows the figures side by side).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, Literal, Mapping, get_args, get_origin

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from m3det.errors import ConfigError

__all__ = ["SynthConfig", "GROUPS", "add_knob_arguments", "config_from_args", "knob_table_markdown",
           "load_synth_config"]

GROUPS = ("dataset", "world", "radar", "camera")
VOD_ID_DIGITS = 5
TJ4D_FRAME_DIGITS = 4
TJ4D_SEQUENCE_DIGITS = 2
ODOM_GUARD_M = 3.0
"""Readers cut a clip where the odometry moves more than this in one frame (DataConfig.odom_jump_m)."""


def _knob(default: Any, group: str, doc: str, **limits: Any) -> Any:
    return Field(default, description=doc, json_schema_extra={"group": group}, **limits)


class SynthConfig(BaseModel):
    """All generator knobs. Unknown keys and out-of-range values are ConfigErrors naming the key."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    # ------------------------------------------------------------------------------------ dataset
    clips: int = _knob(12, "dataset", "number of clips (sequences)", ge=1, le=99)
    frames: int = _knob(80, "dataset", "frames per clip", ge=2, le=9999)
    seed: int = _knob(0, "dataset", "master seed; the same seed gives byte-identical output", ge=0)
    layout: Literal["vod", "tj4d"] = _knob(
        "vod", "dataset", "on-disk layout: vod (radar/ folder, N x 7 radar, JPEG, poses) or tj4d "
        "(training/ folder, N x 8 radar, PNG, six-digit ids, no poses)")
    val_fraction: float = _knob(0.25, "dataset", "fraction of clips held out (val in vod, test in tj4d); "
                                "at least one when there are two or more clips", ge=0.0, lt=1.0)
    frame_period_s: float = _knob(0.1, "dataset", "seconds between frames (10 Hz)", gt=0.0, le=1.0)
    timestamp_jitter_s: float = _knob(0.002, "dataset", "std of the per-frame timestamp jitter (seconds)",
                                      ge=0.0, le=0.02)
    clip_id_gap: int = _knob(20, "dataset", "frame ids skipped between clips in the vod layout (tj4d ids "
                             "are SSFFFF: the sequence prefix separates clips)", ge=1)
    image_width: int = _knob(1936, "dataset", "written image width in pixels (VoD's; its intrinsics scaled to "
                             "others): the labels' 2D boxes, and so the VoD protocol's 40 px filter, use it",
                             ge=64, le=1936)
    image_height: int = _knob(1216, "dataset", "written image height in pixels", ge=48, le=1216)
    render_max_width: int = _knob(640, "dataset", "the camera renders at most this wide (same aspect) and the "
                                  "image is upsampled to the written size (a full 1936 x 1216 render is 9x slower)",
                                  ge=16, le=1936)
    jpeg_quality: int = _knob(90, "dataset", "JPEG quality of vod-layout images", ge=10, le=95)

    # -------------------------------------------------------------------------------------- world
    ego_speed_min: float = _knob(1.0, "world", "lowest cruising speed of the ego vehicle (m/s)", ge=0.0)
    ego_speed_max: float = _knob(8.0, "world", "highest cruising speed of the ego vehicle (m/s)", gt=0.0)
    ego_accel_max: float = _knob(1.5, "world", "largest ego acceleration / deceleration (m/s^2)", gt=0.0)
    ego_stop_probability: float = _knob(0.1, "world", "probability that a speed change is a stop",
                                        ge=0.0, le=1.0)
    speed_change_interval_s: float = _knob(4.0, "world", "mean time between ego speed changes (s)", gt=0.0)
    road_curvature_max: float = _knob(0.025, "world", "largest road curvature (1/m; 0.025 = 40 m radius)",
                                      ge=0.0, le=0.1)
    straight_fraction: float = _knob(0.5, "world", "fraction of road sections that are straight", ge=0.0, le=1.0)
    lane_width: float = _knob(3.2, "world", "width of one traffic lane (m); two lanes, one per direction",
                              ge=2.5, le=5.0)
    cars_per_100m: float = _knob(8.0, "world", "cars per 100 m of road (moving and parked)", ge=0.0)
    trucks_per_100m: float = _knob(0.5, "world", "trucks per 100 m of road (labelled truck in vod, Truck in tj4d)",
                                   ge=0.0)
    pedestrians_per_100m: float = _knob(12.0, "world", "pedestrians per 100 m of road", ge=0.0)
    cyclists_per_100m: float = _knob(8.0, "world", "cyclists per 100 m of road", ge=0.0)
    parked_bicycles_per_100m: float = _knob(6.0, "world", "parked bicycles per 100 m (labelled bicycle in vod)",
                                            ge=0.0)
    parked_fraction: float = _knob(0.45, "world", "fraction of cars and trucks that are parked", ge=0.0, le=1.0)
    standing_fraction: float = _knob(0.3, "world", "fraction of pedestrians and cyclists standing still",
                                     ge=0.0, le=1.0)
    crossing_fraction: float = _knob(0.15, "world", "fraction of pedestrians crossing the road", ge=0.0, le=1.0)
    size_spread: float = _knob(0.07, "world", "relative std of object sizes around the VoD anchor sizes",
                               ge=0.0, le=0.3)
    building_coverage: float = _knob(0.7, "world", "fraction of the street frontage lined with buildings",
                                     ge=0.0, le=1.0)
    poles_per_100m: float = _knob(5.0, "world", "poles (street lamps, signs) per 100 m of road", ge=0.0)
    fences_per_100m: float = _knob(2.0, "world", "fence segments per 100 m of road", ge=0.0)

    # -------------------------------------------------------------------------------------- radar
    radar_max_range: float = _knob(100.0, "radar", "largest range of a radar return (m)", gt=10.0)
    radar_min_range: float = _knob(1.5, "radar", "smallest range of a radar return (m)", ge=0.0)
    radar_fov_azimuth_deg: float = _knob(60.0, "radar", "half azimuth field of view (deg)", gt=0.0, le=90.0)
    radar_fov_elevation_deg: float = _knob(15.0, "radar", "half elevation field of view (deg)", gt=0.0, le=45.0)
    detection_probability: float = _knob(0.9, "radar", "probability that a surface return is detected at "
                                         "short range", gt=0.0, le=1.0)
    detection_range_m: float = _knob(70.0, "radar", "range at which the detection probability has halved (m)",
                                     gt=0.0)
    dropout: float = _knob(0.1, "radar", "mean fraction of returns dropped per frame (the rate is drawn "
                           "per frame from [0, 2 x dropout])", ge=0.0, le=0.5)
    clutter_rate: float = _knob(100.0, "radar", "mean number of clutter points per frame", ge=0.0)
    ghost_rate: float = _knob(0.06, "radar", "fraction of object returns that also give a multipath ghost",
                              ge=0.0, le=1.0)
    range_noise_m: float = _knob(0.15, "radar", "std of the range noise (m)", ge=0.0)
    azimuth_noise_deg: float = _knob(0.4, "radar", "std of the azimuth noise (deg)", ge=0.0)
    elevation_noise_deg: float = _knob(1.2, "radar", "std of the elevation noise (deg; the noisiest axis)", ge=0.0)
    velocity_noise_mps: float = _knob(0.05, "radar", "std of the radial-velocity noise (m/s)", ge=0.0)
    ego_velocity_noise_mps: float = _knob(0.02, "radar", "std of the per-frame ego-speed error used for "
                                          "v_r_compensated (m/s)", ge=0.0)
    rcs_noise_db: float = _knob(6.0, "radar", "std of the per-return RCS around its class mean (dBsm)", ge=0.0)
    object_point_scale: float = _knob(1.0, "radar", "multiplier of the expected returns of labelled objects",
                                      ge=0.0)
    static_point_scale: float = _knob(1.0, "radar", "multiplier of the expected returns of static structures",
                                      ge=0.0)
    visibility_correlation: float = _knob(0.98, "radar", "frame-to-frame correlation of an object's latent "
                                          "radar visibility (AR(1); 0 = independent frames)", ge=0.0, lt=1.0)
    hidden_probability: float = _knob(0.2, "radar", "probability that a near, unoccluded, broadside object "
                                      "gives no returns (grows with range, occlusion and oblique aspect)",
                                      ge=0.0, lt=1.0)

    # ------------------------------------------------------------------------------------- camera
    dark_fraction: float = _knob(0.25, "camera", "fraction of clips recorded in the dark", ge=0.0, le=1.0)
    shiny_fraction: float = _knob(0.25, "camera", "fraction of clips with glare (low sun)", ge=0.0, le=1.0)
    camera_noise: float = _knob(3.0, "camera", "std of the image noise at normal exposure (8-bit levels)", ge=0.0)
    exposure_jitter: float = _knob(0.08, "camera", "std of the per-frame log-exposure variation", ge=0.0, le=1.0)
    blur_probability: float = _knob(0.15, "camera", "probability that a frame is motion-blurred", ge=0.0, le=1.0)

    @model_validator(mode="after")
    def _cross(self) -> "SynthConfig":
        if self.ego_speed_min > self.ego_speed_max:
            raise ValueError("ego_speed_min must not exceed ego_speed_max")
        if self.ego_speed_max * self.frame_period_s >= ODOM_GUARD_M:
            raise ValueError(f"ego_speed_max x frame_period_s must stay under {ODOM_GUARD_M} m per frame "
                             "(readers cut clips at larger odometry steps)")
        if self.dark_fraction + self.shiny_fraction > 1.0:
            raise ValueError("dark_fraction + shiny_fraction must not exceed 1")
        if self.radar_min_range >= self.radar_max_range:
            raise ValueError("radar_min_range must be below radar_max_range")
        if self.timestamp_jitter_s * 4 >= self.frame_period_s:
            raise ValueError("timestamp_jitter_s must stay under a quarter of frame_period_s")
        if self.layout == "vod" and self.clips * (self.frames + self.clip_id_gap) > 10 ** VOD_ID_DIGITS:
            raise ValueError(f"clips x (frames + clip_id_gap) must fit {VOD_ID_DIGITS}-digit frame ids")
        if self.layout == "tj4d" and self.frames > 10 ** TJ4D_FRAME_DIGITS:
            raise ValueError(f"tj4d frame ids have {TJ4D_FRAME_DIGITS} digits per sequence")
        return self

    @property
    def image_size(self) -> tuple[int, int]:
        """``(width, height)`` of the written images (P2 and the labels refer to it)."""
        return self.image_width, self.image_height

    @property
    def render_size(self) -> tuple[int, int]:
        """``(width, height)`` the camera renders at."""
        if self.image_width <= self.render_max_width:
            return self.image_size
        return self.render_max_width, max(1, round(self.image_height * self.render_max_width / self.image_width))


def _message(err: ValidationError, source: str) -> str:
    first = err.errors()[0]
    loc = ".".join(str(p) for p in first["loc"]) or "<root>"
    msg = "unknown key" if first["type"] == "extra_forbidden" else first["msg"]
    return f"{source}: {loc}: {msg}"


def load_synth_config(values: Mapping[str, Any], source: str = "synth config") -> SynthConfig:
    """Validate knob values (ConfigError naming the key on a bad value)."""
    try:
        return SynthConfig(**dict(values))
    except ValidationError as exc:
        raise ConfigError(_message(exc, source)) from None
    except TypeError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def _field_type(annotation: Any) -> tuple[type, tuple[str, ...] | None]:
    if get_origin(annotation) is Literal:
        return str, tuple(get_args(annotation))
    return annotation, None


def add_knob_arguments(parser: argparse.ArgumentParser) -> None:
    """One ``--kebab-case`` option per knob, in argument groups; unset options stay absent from ``args``."""
    groups = {g: parser.add_argument_group(f"{g} knobs") for g in GROUPS}
    for name, field in SynthConfig.model_fields.items():
        group = (field.json_schema_extra or {}).get("group", "dataset")
        typ, choices = _field_type(field.annotation)
        groups[group].add_argument(
            f"--{name.replace('_', '-')}", dest=name, type=typ, choices=choices, default=argparse.SUPPRESS,
            metavar=None if choices else typ.__name__.upper(),
            help=f"{field.description} (default: {field.default})")


def _read_yaml(path: str | Path) -> dict:
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read synth config ({exc.strerror})") from None
    except yaml.YAMLError:
        raise ConfigError(f"{path}: not valid YAML") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of synth knobs")
    return data


def config_from_args(args: argparse.Namespace) -> SynthConfig:
    """Defaults < ``--config`` YAML < ``--set key=value`` < explicit ``--knob`` options."""
    from m3det.config import parse_overrides

    values: dict[str, Any] = {}
    if getattr(args, "config", None):
        values.update(_read_yaml(args.config))
    for key, value in parse_overrides(getattr(args, "overrides", None)).items():
        if isinstance(value, dict):
            raise ConfigError(f"--set {key}: synth knobs are flat (e.g. --set dropout=0.2)")
        values[key] = value
    values.update({k: getattr(args, k) for k in SynthConfig.model_fields if hasattr(args, k)})
    return load_synth_config(values, "m3det synth")


def knob_table_markdown() -> str:
    """The knob reference table (docs/DATA.md embeds it; a test keeps the two in sync)."""
    rows = ["| option | default | meaning |", "|---|---|---|"]
    for group in GROUPS:
        for name, field in SynthConfig.model_fields.items():
            if (field.json_schema_extra or {}).get("group") == group:
                rows.append(f"| `--{name.replace('_', '-')}` | {field.default} | {field.description} |")
    return "\n".join(rows)
