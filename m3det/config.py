"""Typed, validated configuration.

Every tunable value lives in ``configs/*.yaml`` and is validated here by pydantic: an unknown key or a wrong
type (a non-finite number too) is a :class:`~m3det.errors.ConfigError` naming the key path
(``model.head.anchors.0.size``) and the file, or the ``--set`` that caused it. A preset may name one ``base:`` (a
preset name, or a file beside it or among the presets) whose values it overrides; ``--set a.b=value`` overrides
apply last, on every subcommand.

Sections: ``data``, ``model`` (stage 1 and stage 2), ``tracking``, ``training``, ``evaluation``, ``cache``.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Annotated, Any, Literal, Sequence

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from m3det.errors import ConfigError

__all__ = [
    "AnchorSpec",
    "AugmentConfig",
    "CacheConfig",
    "Config",
    "DataConfig",
    "EgoMotionConfig",
    "EvaluationConfig",
    "ModelConfig",
    "RadarAwareConfig",
    "Stage2Config",
    "TrackingConfig",
    "TrainingConfig",
    "load",
    "load_dict",
    "parse_overrides",
    "PRESETS_DIR",
]

PRESETS_DIR = Path(__file__).resolve().parent / "configs"
"""The presets, inside the package so that an installed wheel carries them (``configs/`` in a checkout links here)."""


class _Strict(BaseModel):
    """Base of every section: unknown keys are errors, values are validated on assignment too."""

    # allow_inf_nan=False: a ``--set training.lr=inf`` or ``.nan`` in a preset is a mistake, never a setting
    model_config = ConfigDict(extra="forbid", validate_assignment=True, frozen=False, allow_inf_nan=False)


# --------------------------------------------------------------------------------------------- data
class DataConfig(_Strict):
    dataset: Literal["vod", "tj4d"] = "vod"
    """Reader to use. Synthetic data is written in one of the two layouts and read by that reader."""
    root: str | None = None
    radar_folder: str = "radar"
    """VoD: ``radar``, ``radar_3frames`` / ``radar_3_scans`` or ``radar_5frames`` / ``radar_5_scans``."""
    classes: list[str] = Field(default_factory=lambda: ["Car", "Pedestrian", "Cyclist"])
    class_map: dict[str, str] = Field(default_factory=dict)
    """Dataset label name -> training class name. Names not in the map and not in ``classes`` are not trained on."""
    point_cloud_range: list[float] = Field(default_factory=lambda: [0.0, -25.6, -3.0, 51.2, 25.6, 2.0])
    point_features: list[str] = Field(default_factory=lambda: ["x", "y", "z", "rcs", "v_r", "v_r_compensated", "time"])
    """Names of the radar .bin columns, in file order."""
    used_features: list[str] = Field(default_factory=lambda: ["x", "y", "z", "rcs", "v_r_compensated", "time"])
    feature_mean: dict[str, float] = Field(default_factory=dict)
    feature_std: dict[str, float] = Field(default_factory=dict)
    frame_period_s: float = Field(0.1, gt=0)
    """Time between consecutive frame ids when no sidecar timestamps exist (VoD and TJ4DRadSet: 0.1 s)."""
    image_size: list[int] | None = None
    """Network input size [w, h] the image is resized to; null keeps the native size."""
    camera_hfov_deg: float = Field(64.0, gt=0, le=180)
    """Full horizontal field of view used by the output filter (VoD annotated area: +-32 deg)."""
    label_field2: Literal["moving", "track_id"] = "moving"
    """Meaning of the second KITTI label field: VoD's moving flag, or a track id (track-id release, synthetic data).
    A clip sidecar (clips.json) may declare it for its dataset."""
    odom_jump_m: float = Field(3.0, gt=0)
    """A clip is split where the odometry moves more than this between consecutive frames."""
    max_gap_s: float = Field(0.5, gt=0)
    """A clip is split where consecutive frames are more than this apart in time."""
    on_error: Literal["raise", "skip"] = "raise"
    camera_dropout: float = Field(0.0, ge=0, le=1)
    """Evaluation-time sensor-failure test: this fraction of frames gets an all-black camera image (the evaluation
    pipeline only; each frame is chosen by a hash of ``camera_dropout_seed`` and its clip and id, so stage 1 and
    stage 1 + M3 black out the same frames)."""
    camera_dropout_seed: int = 0
    stream_missing_image: Literal["black", "raise"] = "black"
    """Streaming (:class:`~m3det.engine.stream.M3Detector`) with a camera branch, on a frame without an image: go on
    with an all-black image of the calibration's size (counted as a camera dropout), or raise a DataError."""
    fov_points_only: bool = True
    """Keep only the radar points that project into the image (the annotated area is the camera FoV)."""

    @field_validator("point_cloud_range")
    @classmethod
    def _range(cls, v: list[float]) -> list[float]:
        if len(v) != 6 or not all(v[i] < v[i + 3] for i in range(3)):
            raise ValueError("expected [x0, y0, z0, x1, y1, z1] with x0 < x1, y0 < y1, z0 < z1")
        return v

    @field_validator("image_size")
    @classmethod
    def _img(cls, v: list[int] | None) -> list[int] | None:
        if v is not None and (len(v) != 2 or min(v) <= 0):
            raise ValueError("expected [width, height] with positive integers")
        return v

    @model_validator(mode="after")
    def _features(self) -> "DataConfig":
        missing = [f for f in self.used_features if f not in self.point_features]
        if missing:
            raise ValueError(f"used_features {missing} are not in point_features {self.point_features}")
        if len(set(self.classes)) != len(self.classes) or not self.classes:
            raise ValueError("classes must be a non-empty list of distinct names")
        bad = [v for v in self.class_map.values() if v not in self.classes]
        if bad:
            raise ValueError(f"class_map targets {bad} are not in classes {self.classes}")
        return self


# -------------------------------------------------------------------------------------------- model
class AnchorSpec(_Strict):
    name: str
    size: list[float]
    """[l, w, h] in metres."""
    rotations: list[float] = Field(default_factory=lambda: [0.0, 1.5707963])
    bottom_z: float
    matched_iou: float = Field(ge=0, le=1)
    unmatched_iou: float = Field(ge=0, le=1)

    @field_validator("size")
    @classmethod
    def _size(cls, v: list[float]) -> list[float]:
        if len(v) != 3 or min(v) <= 0:
            raise ValueError("expected [l, w, h] with positive values")
        return v

    @model_validator(mode="after")
    def _thr(self) -> "AnchorSpec":
        if self.unmatched_iou > self.matched_iou:
            raise ValueError("unmatched_iou must not exceed matched_iou")
        return self


class RadarBranchConfig(_Strict):
    pillar_size: list[float] = Field(default_factory=lambda: [0.16, 0.16])
    max_points_per_pillar: int = Field(16, gt=0)
    pfn_channels: list[int] = Field(default_factory=lambda: [64])
    use_cluster_offset: bool = True
    use_pillar_offset: bool = True

    @field_validator("pillar_size")
    @classmethod
    def _pillar(cls, v: list[float]) -> list[float]:
        if len(v) != 2 or min(v) <= 0:
            raise ValueError("expected [dx, dy] in metres, both positive")
        return v


class CameraBranchConfig(_Strict):
    enabled: bool = True
    backbone: Literal["small_cnn", "resnet"] = "resnet"
    resnet_depth: Literal[18, 34, 50] = 18
    pretrained: str | None = None
    """Local path of torchvision-format weights; never downloaded."""
    channels: int = Field(80, gt=0)
    depth_bins: list[float] = Field(default_factory=lambda: [1.0, 60.0, 0.5])
    """[start, stop, step] in metres."""
    downsample: int = Field(8, gt=0)
    radar_depth_hint: bool = True
    neck_channels: int = Field(256, gt=0)
    """Channels of the image neck that fuses the backbone stages at stride ``downsample``."""
    small_cnn_channels: list[int] = Field(default_factory=lambda: [16, 32, 64])
    """``small_cnn``: one stride-2 stage per entry; 2 ** len must equal ``downsample``."""
    depth_hint_channels: list[int] = Field(default_factory=lambda: [8, 32, 64])
    """Encoder of the sparse radar depth image (1x1, then 5x5 stride 4, then 5x5 to stride ``downsample``)."""
    image_mean: list[float] = Field(default_factory=lambda: [0.485, 0.456, 0.406])
    image_std: list[float] = Field(default_factory=lambda: [0.229, 0.224, 0.225])
    """RGB normalisation of the backbone's pretraining (ImageNet for torchvision weights)."""


class BEVConfig(_Strict):
    local_channels: int = Field(128, gt=0)
    """C_l of F_L, the ConvFuser's output (camera_radar). radar_only: F_L is the pillar map itself, so
    C_l = radar.pfn_channels[-1]."""
    layer_nums: list[int] = Field(default_factory=lambda: [3, 5, 5])
    layer_strides: list[int] = Field(default_factory=lambda: [2, 2, 2])
    num_filters: list[int] = Field(default_factory=lambda: [64, 128, 256])
    upsample_strides: list[int] = Field(default_factory=lambda: [1, 2, 4])
    num_upsample_filters: list[int] = Field(default_factory=lambda: [128, 128, 128])

    @model_validator(mode="after")
    def _lens(self) -> "BEVConfig":
        n = len(self.layer_nums)
        for key in ("layer_strides", "num_filters", "upsample_strides", "num_upsample_filters"):
            if len(getattr(self, key)) != n:
                raise ValueError(f"{key} must have {n} entries like layer_nums")
        return self


class HeadConfig(_Strict):
    anchors: list[AnchorSpec]
    num_dir_bins: int = 2
    dir_offset: float = 0.78539
    loss_weights: dict[str, float] = Field(default_factory=lambda: {"loc": 2.0, "cls": 1.0, "dir": 0.2})
    """beta_1, beta_2, beta_3 of the paper."""
    score_threshold: float = Field(0.1, ge=0, le=1)
    tracker_score_threshold: float = Field(0.05, ge=0, le=1)
    """Permissive threshold for the detections handed to the tracker (recall first)."""
    nms_threshold: float = Field(0.01, ge=0, le=1)
    nms_pre_max: int = Field(4096, gt=0)
    nms_post_max: int = Field(500, gt=0)
    align_center: bool = False
    """False (OpenPCDet's default): anchor centres span the range corner to corner; True: cell centres."""
    dir_limit_offset: float = 0.0
    focal_alpha: float = Field(0.25, ge=0, le=1)
    focal_gamma: float = Field(2.0, ge=0)
    smooth_l1_beta: float = Field(1.0 / 9.0, gt=0)
    code_weights: list[float] = Field(default_factory=lambda: [1.0] * 7)
    """Per-slot weights of the box regression (x y z l w h yaw)."""
    init_prior: float = Field(0.01, gt=0, lt=1)
    """Initial foreground probability of the classification logits (bias = -log((1 - p) / p))."""
    box_init_std: float = Field(0.001, gt=0)


class RadarAwareConfig(_Strict):
    """Stage 2's own lightweight pillar encoder (GOA's radar guidance): pillars on F_G's grid, then a
    ``context_kernel`` x ``context_kernel`` convolution to C_g channels, evaluated at the cells GOA reads."""

    features: list[str] | None = None
    """Point features it encodes (a subset of ``data.used_features``; x, y, z needed); null: all of them."""
    pfn_channels: list[int] = Field(default_factory=lambda: [32])
    max_points_per_pillar: int = Field(32, gt=0)
    """An F_G cell holds 4 pillars of stage 1, so it keeps up to 4 x stage 1's points per pillar by default."""
    use_cluster_offset: bool = True
    use_pillar_offset: bool = True
    context_kernel: int = Field(3, ge=1)
    """Odd kernel of the convolution from the pillar map to the C_g channels of F_r^g."""

    @field_validator("context_kernel")
    @classmethod
    def _odd(cls, v: int) -> int:
        if v % 2 == 0:
            raise ValueError("expected an odd kernel size (centred on the cell)")
        return v


class Stage2Config(_Strict):
    num_frames: int = Field(5, ge=1)
    global_channels: int | None = None
    """C_g; null means the channel count of F_G."""
    use_goa: bool = True
    """The global branch (GOA -> F_S^G); off drops it (the paper's "without GOA" ablation)."""
    use_lga: bool = True
    """The local branch (LGA -> F_S^L); off drops it."""
    use_mstr: bool = True
    """Attention over the frames; off: the plain mean of the valid frames' features."""
    step_score: bool = False
    """MSTR's time encoding also reads the track's score in each step's frame (the matched stage-1 detection's,
    near 0 where the track coasted): how surely stage 1 saw the object in each frame, which the history crops
    carry only implicitly (an addition to the paper; needs ``use_mstr``)."""
    multi_hypothesis: bool = True
    """GOA over the candidate proposals; false: the reference position alone (single hypothesis)."""
    position_embedding: bool = True
    radar_guidance: bool = True
    crop_expansion: int = Field(3, ge=1)
    """K: the LGA window on F_L is 2K x 2K cells; 1 means the object's own F_G cell."""
    deformable_attention: bool = True
    """Cross-level deformable attention in LGA; false: the average of the window."""
    attention_heads: int = Field(4, ge=1)
    """H of LGA's deformable attention (must divide C_l)."""
    sampling_points: int = Field(4, ge=1)
    """J sampling points per head."""
    mstr_heads: int = Field(4, ge=1)
    """Heads of MSTR's attention (must divide C_g)."""
    footprint_reprojection: bool = True
    """Reproject a track's temporal features onto every F_G cell its current box covers (plus I_BEV,t), the
    higher-scoring track winning a shared cell; false: at I_BEV,t only (the paper's literal reading)."""
    radar_encoder: RadarAwareConfig = Field(default_factory=RadarAwareConfig)
    fusion_identity_init: bool = True
    """Make the fusion residual on F_G,t with BN's scale starting at zero, so stage 2 (its head initialised from
    stage 1's) starts exactly at stage 1's detections, in training as in evaluation; false: the paper's plain
    CBR block from a random start."""
    fusion_current: bool = True
    """Feed F_G,t into the fusion convolution, as the paper's Concat does; false (needs ``fusion_identity_init``):
    the convolution reads the trajectory features alone and F_G,t enters only through the residual, so stage 2
    adds what the history says to the current map without re-learning the current map itself (an extra layer
    trained on training-frame features, which stage 1 fits far better than validation ones)."""
    fusion_scope: Literal["map", "tracks"] = "map"
    """Where the fusion block applies: ``map``, every F_G cell (the paper's CBR over the whole fused map);
    ``tracks``, only the cells within the convolution's reach of a reprojected track, every other cell keeping
    F_G,t as it is, so stage 2 changes only what trajectories touch (and streaming, with the head frozen, re-runs
    the head only on those cells)."""
    stage1_outside_tracks: bool = False
    """With ``fusion_scope: tracks``: every anchor outside the fused cells keeps stage 1's own prediction (stage 1's
    head on F_G,t), in training as in streaming, so a trained stage-2 head changes only the detections near the
    trajectories. Without it the retrained head also re-scores the rest of the map, where it was fitted to cached
    training frames that stage 1 fits far better than unseen ones (control (a) loses accuracy that way); with it
    the loss reaches the head through the fused cells' anchors alone. No effect with ``train_head: false``."""
    train_head: bool = True
    """Train stage 2's anchor head (initialised from stage 1's); false keeps stage 1's head frozen, so stage 2 can
    change the detections only through the fused map (a retrained head alone can lift a weak stage 1: control (b))."""
    train_current_dropout: float = Field(0.0, ge=0, le=1)
    """Training only: the probability that a trajectory's current frame is hidden from stage 2 (F_G,t zeroed on
    its current box's cells, its current crops zero), so that stage 2 learns to carry an object through a frame in
    which stage 1 saw nothing (:func:`m3det.engine.stage2_data.hide_current_frame`). 0: off."""
    control_shuffle_history: bool = False
    """Control (not the method): in training and streaming, each trajectory reads another track's history steps
    (a random cycle over the frame's trajectories) while keeping its own current step, so a gain that survives
    it does not come from the track's own history."""

    @model_validator(mode="after")
    def _branches(self) -> "Stage2Config":
        if not (self.use_goa or self.use_lga):
            raise ValueError("use_goa and use_lga are both false: stage 2 needs at least one feature branch")
        if self.stage1_outside_tracks and self.fusion_scope != "tracks":
            raise ValueError("stage1_outside_tracks needs fusion_scope: tracks (with map, every cell is fused)")
        if self.step_score and not self.use_mstr:
            raise ValueError("step_score needs use_mstr: true (the plain mean has no time encoding to read it)")
        if not (self.fusion_current or self.fusion_identity_init):
            raise ValueError("fusion_current false needs fusion_identity_init true: without the residual the fused "
                             "map would lose F_G,t")
        return self


class ModelConfig(_Strict):
    detector: Literal["camera_radar", "radar_only"] = "camera_radar"
    radar: RadarBranchConfig = Field(default_factory=RadarBranchConfig)
    camera: CameraBranchConfig = Field(default_factory=CameraBranchConfig)
    bev: BEVConfig = Field(default_factory=BEVConfig)
    head: HeadConfig
    stage2: Stage2Config = Field(default_factory=Stage2Config)


# ----------------------------------------------------------------------------------------- tracking
class EgoMotionConfig(_Strict):
    """Ego motion from the radar alone (datasets without poses): Doppler velocity + static-point registration."""

    doppler_feature: str = "v_r"
    """Point feature holding the raw (not ego-compensated) radial velocity, negative = approaching."""
    ransac_iterations: int = Field(200, ge=1)
    ransac_threshold: float = Field(0.25, gt=0)
    """m/s: a point is a static inlier when its Doppler residual is at most this."""
    min_inliers: int = Field(8, ge=2)
    """Fewer static inliers than this: the frame's velocity is not trusted and the previous one is held."""
    max_yaw_rate: float = Field(1.0, gt=0)
    """rad/s: half-width of the yaw search of the registration between consecutive frames."""
    yaw_steps: int = Field(41, ge=3)
    """Grid points of the coarse yaw search (then refined by a bounded scalar minimisation)."""
    registration_cap: float = Field(1.0, gt=0)
    """m: nearest-neighbour distances are truncated at this in the registration cost (outlier robustness)."""
    max_points: int = Field(1000, ge=10)
    """Static points used by the registration at most (a deterministic subsample beyond this)."""
    seed: int = 0


class ContinuationConfig(_Strict):
    """Track continuation: the output also holds the Kalman prediction of each established track that coasts through
    the frame (no detection matched it) where the output has no box of its class near, scored from the track's own
    past, ``track_score * score_decay ** misses``. An object that the detector loses for a few frames stays in the
    output, at a score below that of its detections. Tracks coast for ``tracking.max_age`` frames at most."""

    enabled: bool = False
    min_hits: int = Field(3, ge=1)
    """Matched frames a track needs before its predictions are output (a track born from one stray detection is
    mostly a false one: docs/BENCHMARKS.md, ``m3det bench misses --tracks``)."""
    min_track_score: float = Field(0.2, ge=0, le=1)
    """Mean score of the track's matched detections it needs (the same benchmark, synthetic stage 1: of the coasting
    tracks with a mean below 0.2, 6 % lie on an object; with 3 matches and at least 0.2, 36 %)."""
    score_decay: float = Field(0.5, gt=0, le=1)
    """Per coasted frame, on the track's mean matched score."""
    clear_distance: float = Field(1.0, ge=0)
    """m: no prediction is output within this BEV centre distance of an output box of its class."""


class RescoringConfig(_Strict):
    """Track rescoring: a second tracker follows the output boxes (every box may start a track) and each box's score
    becomes ``(1 - weight) * score + weight * mean score of its track's earlier boxes`` (0 for a box that starts a
    track), so boxes on objects found over several frames rank above strays (m3det/tracking/rescoring.py). Applied
    last, to the boxes above ``model.head.score_threshold``: rescored scores may fall below it. Off in every preset:
    on the synthetic data it adds 1.8 mAP to stage 2 and 2.8 to control (b), and 2.4-3.5 ms a frame, which takes
    the step past 1.3x stage 1's time (docs/BENCHMARKS.md)."""

    enabled: bool = False
    weight: float = Field(0.4, ge=0, le=1)
    """Share of the track's past in the score. 0.4: the best of 0.3-0.7 on a synthetic world of another seed than
    the benchmark's (docs/BENCHMARKS.md, "Stage 2 vs stage 1", session 16)."""


class TrackingConfig(_Strict):
    giou_thr_low: float = Field(-0.5, ge=-1, le=1)
    giou_thr_high: float = Field(0.0, ge=-1, le=1)
    max_candidates: int = Field(5, ge=1)
    gating: Literal["hungarian_then_threshold", "threshold_then_hungarian"] = "hungarian_then_threshold"
    score_threshold: float = Field(0.05, ge=0, le=1)
    score_decay: float = Field(0.01, gt=0, le=1)
    max_age: int = Field(2, ge=0)
    """Tracks missed for at most this many frames still enter stage 2 with their Kalman prediction."""
    include_missed: bool = True
    """Stage 2 also refines tracks missed at the current frame (within max_age), at their Kalman prediction, and
    uses coasted steps of older frames; false: detection-backed positions only (docs/TRACKING.md)."""
    max_tracks: int = Field(256, ge=1)
    """Cap of live tracks while streaming, so memory stays bounded."""
    world_frame: Literal["pose", "radar_ego_motion", "sensor"] = "pose"
    process_noise: float = Field(1.0, gt=0)
    measurement_noise: float = Field(1.0, gt=0)
    initial_box_variance: float = Field(10.0, gt=0)
    """P0 of the 7 box entries of a new track (ImmortalTracker: 10)."""
    initial_velocity_variance: float = Field(100.0, gt=0)
    """P0 of the 3 velocity entries of a new track, whose velocity starts at 0: (10 m/s)^2, a road user's speed
    range. ImmortalTracker uses 10000, fine at nuScenes' 2 Hz; at 10 Hz the first velocity would be the raw
    difference of two noisy positions (docs/TRACKING.md)."""
    min_hits: int = Field(1, ge=1)
    """Matched frames a track needs to turn from ``birth`` to ``alive`` (ImmortalTracker: 1)."""
    birth_score_threshold: float = Field(0.3, ge=0, le=1)
    """An unmatched detection starts a track only if its score is at least max(score_threshold, this); detections
    down to score_threshold still match and update existing tracks (SimpleTrack's two thresholds). 0.3: the demo's
    stage-2 mAP is not below that of births from every detection (0.4 and up lose pedestrians), the tracker
    benchmark is no worse, and the tracker no longer fills max_tracks with low-score births (docs/BENCHMARKS.md)."""
    candidates_include_reference: bool = False
    """Put the matched detection into the candidate set even when its GIoU is not above giou_thr_high or it is
    outside the top max_candidates (the paper's literal reading: no)."""
    ego_motion: EgoMotionConfig = Field(default_factory=EgoMotionConfig)
    continuation: ContinuationConfig = Field(default_factory=ContinuationConfig)
    rescoring: RescoringConfig = Field(default_factory=RescoringConfig)

    @model_validator(mode="after")
    def _thr(self) -> "TrackingConfig":
        if self.giou_thr_high < self.giou_thr_low:
            raise ValueError("giou_thr_high must be >= giou_thr_low")
        return self


# ----------------------------------------------------------------------------------------- training
class AugmentConfig(_Strict):
    """Training-time augmentation; each draw is recorded as a 4x4 matrix (radar frame, image pixels)."""

    enabled: bool = True
    flip_y_prob: float = Field(0.5, ge=0, le=1)
    """Probability of mirroring the scene across the x axis (y -> -y, yaw -> -yaw)."""
    rotation_range: list[float] = Field(default_factory=lambda: [0.0, 0.0])
    """[min, max] rotation about z in radians."""
    scale_range: list[float] = Field(default_factory=lambda: [0.95, 1.05])
    translation_std: list[float] = Field(default_factory=lambda: [0.0, 0.0, 0.0])
    image_resize_range: list[float] = Field(default_factory=lambda: [1.0, 1.0])
    """Random factor on top of the resize to ``data.image_size``; the result is cropped (or padded) back to it."""
    image_flip_prob: float = Field(0.0, ge=0, le=1)

    @field_validator("rotation_range", "scale_range", "image_resize_range")
    @classmethod
    def _interval(cls, v: list[float]) -> list[float]:
        if len(v) != 2 or v[0] > v[1]:
            raise ValueError("expected [min, max] with min <= max")
        return v

    @field_validator("scale_range", "image_resize_range")
    @classmethod
    def _positive(cls, v: list[float]) -> list[float]:
        if v[0] <= 0:
            raise ValueError("scale factors must be positive")
        return v

    @field_validator("translation_std")
    @classmethod
    def _std(cls, v: list[float]) -> list[float]:
        if len(v) != 3 or min(v) < 0:
            raise ValueError("expected [sx, sy, sz] with non-negative values")
        return v


class TrainingConfig(_Strict):
    batch_size: int = Field(4, ge=1)
    epochs: int = Field(80, ge=1)
    stage2_epochs: int = Field(18, ge=1)
    lr: float = Field(2e-4, gt=0)
    weight_decay: float = Field(0.01, ge=0)
    schedule: Literal["onecycle", "cosine"] = "onecycle"
    grad_clip: float = Field(10.0, gt=0)
    seed: int = 0
    num_workers: int = Field(0, ge=0)
    val_every: int = Field(1, ge=1)
    amp: Literal["off", "bf16", "fp16"] = "off"
    sync_bn: bool = False
    augment: AugmentConfig = Field(default_factory=AugmentConfig)
    betas: list[float] = Field(default_factory=lambda: [0.9, 0.99])
    """AdamW (beta1, beta2); with ``onecycle`` beta1 cycles between ``onecycle_momentum`` (OpenPCDet's choice)."""
    onecycle_pct_start: float = Field(0.4, gt=0, lt=1)
    """Fraction of the steps spent raising the learning rate to ``lr``."""
    onecycle_div_factor: float = Field(10.0, ge=1)
    """The one-cycle schedule starts at ``lr / onecycle_div_factor``."""
    onecycle_final_div_factor: float = Field(1e4, ge=1)
    """... and ends at ``lr / onecycle_div_factor / onecycle_final_div_factor``."""
    onecycle_momentum: list[float] = Field(default_factory=lambda: [0.95, 0.85])
    """[max, min] of beta1 over the cycle (high while the learning rate is low)."""
    cosine_warmup_fraction: float = Field(0.0, ge=0, lt=1)
    """``cosine``: fraction of the steps with a linear warm-up from ``lr * cosine_min_lr_ratio``."""
    cosine_min_lr_ratio: float = Field(0.01, ge=0, le=1)
    """``cosine``: the learning rate decays to ``lr * cosine_min_lr_ratio``."""
    ema_decay: float = Field(0.0, ge=0, lt=1)
    """An exponential moving average of the weights (parameters and BN statistics), updated after every step
    with decay ``min(ema_decay, (1 + k) / (10 + k))`` at update k; validation, ``best.pt`` and ``last.pt``'s
    ``model`` then hold the average (the training weights travel in ``train_model`` for ``--resume``). 0: off."""
    freeze_bn: bool = False
    """BatchNorm layers use and keep their running statistics (fine-tuning, or exact DDP equivalence on CPU)."""
    checkpoint_every: int = Field(0, ge=0)
    """Also write the ``last`` checkpoint every this many steps inside an epoch (0: at epoch ends only)."""
    log_every: int = Field(10, ge=1)
    """Steps between training records in ``metrics.jsonl`` (the last step of an epoch is always logged)."""
    max_steps: int | None = Field(None, ge=1)
    """Stop after this many optimiser steps in all (smoke runs); null trains every epoch."""
    train_split: str = "train"
    val_split: str = "val"
    """``ImageSets/<split>.txt`` lists of the training and validation frames."""
    eval_batch_size: int = Field(4, ge=1)
    num_threads: int = Field(0, ge=0)
    """torch intra-op threads per process (0: torch's default). On a shared or small CPU, 1 is often fastest:
    OpenMP threads that wait for a descheduled peer burn the time they were meant to save."""

    @field_validator("betas", "onecycle_momentum")
    @classmethod
    def _pair(cls, v: list[float]) -> list[float]:
        if len(v) != 2 or not all(0 <= b < 1 for b in v):
            raise ValueError("expected two values in [0, 1)")
        return v


# --------------------------------------------------------------------------------------- evaluation
class EvaluationConfig(_Strict):
    protocol: Literal["vod", "tj4d"] = "vod"
    distance_bins: list[float] = Field(default_factory=lambda: [0.0, 25.0, 50.0, 70.0])
    tj4d_max_range: float = Field(70.0, gt=0)
    misses_match_distance: float = Field(1.0, gt=0)
    """``m3det bench misses``: a detection finds an object when their BEV centres are at most this apart (m)."""
    misses_max_range: float = Field(50.0, gt=0)
    """``m3det bench misses``: objects farther than this from the camera are not counted (m; VoD annotates 50 m)."""
    misses_track_distance: float = Field(1.5, gt=0)
    """``m3det bench misses --tracks``: a coasting track holds an object when their BEV centres are at most this apart
    (m); wider than ``misses_match_distance`` because a coasting box is the Kalman prediction, which drifts."""
    misses_track_hits: list[Annotated[int, Field(ge=1)]] = Field(default_factory=lambda: [1, 3, 5, 10],
                                                                 min_length=1)
    """``m3det bench misses --tracks``: the rows' lowest matched-frame counts of a coasting track."""
    misses_track_scores: list[Annotated[float, Field(ge=0, le=1)]] = Field(
        default_factory=lambda: [0.0, 0.2, 0.3, 0.4], min_length=1)
    """``m3det bench misses --tracks``: the rows' lowest mean matched-detection scores of a coasting track."""
    tracking_match: Literal["center_distance", "bev_iou"] = "center_distance"
    """How tracking metrics pair GT and tracks: 3D centre distance (nuScenes style) or BEV IoU."""
    tracking_max_distance: float = Field(2.0, gt=0)
    """center_distance: a pair is matchable when its centres are less than this apart (metres)."""
    tracking_min_iou: float = Field(0.25, gt=0, le=1)
    """bev_iou: a pair is matchable when its BEV IoU is greater than this."""

    @field_validator("distance_bins")
    @classmethod
    def _bins(cls, v: list[float]) -> list[float]:
        if len(v) < 2 or v[0] < 0 or any(hi <= lo for lo, hi in zip(v, v[1:])):
            raise ValueError("expected at least two strictly increasing bin edges >= 0 (metres)")
        return v


# -------------------------------------------------------------------------------------------- cache
class CacheConfig(_Strict):
    """The stage-2 cache (``m3det cache``): what stage 2 reads of each frame's stage-1 output, stored once."""

    full_maps: bool = False
    """Also store each frame's dense F_G (the current-frame input of stage 2; C x H x W values a frame); false:
    the frozen stage 1 recomputes it during stage-2 training. The history crops are stored either way."""
    dtype: Literal["float16", "float32"] = "float16"
    """Storage type of the stored features (crops, F_G); they are read back as float32."""
    camera_dropout: float = Field(0.0, ge=0, le=1)
    """Stage-2 training data only: this fraction of the cached frames gets an all-black camera image before stage 1
    and the tracker see it (each frame chosen by a hash of ``camera_dropout_seed``, its clip and id, as
    ``data.camera_dropout`` chooses). On its own training frames a camera + radar stage 1 misses far less than on
    unseen ones, so stage 2 would rarely learn to carry an object its current frame lacks; the blacked-out frames
    are real stage-1 failures. Validation and streaming are not affected (``data.camera_dropout`` is the
    evaluation-time test); no effect without a camera branch."""
    camera_dropout_seed: int = 0
    point_dropout: float = Field(0.0, ge=0, lt=1)
    """Stage-2 training data only, like ``camera_dropout``: each radar point of each cached frame is dropped with
    this probability (a generator seeded by ``camera_dropout_seed``, the clip and the frame id) before stage 1,
    the tracker and the cached points (the radar-aware encoder's input) see the frame."""
    object_radar_dropout: float = Field(0.0, ge=0, lt=1)
    """Stage-2 training data only, like ``camera_dropout``: this fraction of the labelled objects' frames lose
    every radar point inside the object's box (grown by ``object_radar_dropout_margin``) before stage 1, the
    tracker and the cached points see the frame. An object is hidden in runs of ``object_radar_dropout_frames``
    consecutive frames (each run chosen by a hash of ``camera_dropout_seed``, the clip, the object's track id and
    the run's index, independently per object and run, the runs' phase offset per object), as real radars lose an
    object for a while: stage 1 then misses it or sees it through the camera alone, while its track and history
    still hold it. Objects without a track id (labels that carry none) are hidden together, per run of frames."""
    object_radar_dropout_frames: int = Field(4, ge=1)
    """Length of ``object_radar_dropout``'s runs, in frames (4: the history of the synthetic preset's 5-frame bank)."""
    object_radar_dropout_margin: float = Field(0.3, ge=0)
    """Metres the boxes grow by on every side before their points are removed (radar returns scatter around the
    surface; 0.3 as the realism statistics count an object's points)."""


# ------------------------------------------------------------------------------------------- config
class Config(_Strict):
    name: str = "unnamed"
    data: DataConfig = Field(default_factory=DataConfig)
    model: ModelConfig
    tracking: TrackingConfig = Field(default_factory=TrackingConfig)
    training: TrainingConfig = Field(default_factory=TrainingConfig)
    evaluation: EvaluationConfig = Field(default_factory=EvaluationConfig)
    cache: CacheConfig = Field(default_factory=CacheConfig)

    @model_validator(mode="after")
    def _cross(self) -> "Config":
        names = [a.name for a in self.model.head.anchors]
        if names != self.data.classes:
            raise ValueError(f"model.head.anchors names {names} must equal data.classes {self.data.classes} in order")
        grid = self.bev_grid_size()
        stride = math.prod(self.model.bev.layer_strides[:1])
        for axis, n in zip(("x", "y"), grid):
            if n % (2 * stride) != 0:
                raise ValueError(
                    f"data.point_cloud_range / model.radar.pillar_size give {n} cells along {axis}, "
                    f"not divisible by 2 x model.bev.layer_strides[0] = {2 * stride}"
                )
        return self

    def bev_grid_size(self) -> tuple[int, int]:
        """(cols, rows) of the fine BEV grid (F_L's), from the range and pillar size."""
        x0, y0, _, x1, y1, _ = self.data.point_cloud_range
        dx, dy = self.model.radar.pillar_size
        return int(round((x1 - x0) / dx)), int(round((y1 - y0) / dy))


# ------------------------------------------------------------------------------------------ loading
def _format_loc(loc: Sequence[Any]) -> str:
    return ".".join(str(p) for p in loc) or "<root>"


def _validation_message(err: ValidationError, source: str) -> str:
    first = err.errors()[0]
    loc = _format_loc(first["loc"])
    msg = first["msg"]
    if first["type"] == "extra_forbidden":
        msg = "unknown key"
    extra = f" (and {err.error_count() - 1} more)" if err.error_count() > 1 else ""
    return f"{source}: {loc}: {msg}{extra}"


def _deep_merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _read_yaml(path: Path) -> dict:
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read config ({exc.strerror})") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: cannot read config (not UTF-8 text: {exc.reason} at byte {exc.start})") from None
    try:
        data = yaml.safe_load(text) or {}
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{path}: not valid YAML{where}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    return data


def resolve_preset(path: str | Path) -> Path:
    """A config path, or the bare name of a preset in ``configs/`` (``synthetic`` -> configs/synthetic.yaml)."""
    p = Path(path)
    if p.is_file():
        return p
    for cand in (PRESETS_DIR / p, PRESETS_DIR / f"{p}.yaml"):
        if cand.is_file():
            return cand
    raise ConfigError(f"{path}: config file not found")


def _resolve_base(path: Path, base: Any) -> Path:
    """The file ``base:`` of ``path`` names: a preset name (``vod``), else a path relative to ``path``'s folder (a bare
    name ``common`` also as ``common.yaml`` there), else one in the presets folder (so a copied preset's ``base:
    vod.yaml`` still finds the packaged one)."""
    if not isinstance(base, str) or not base.strip():
        raise ConfigError(f"{path}: base: expected a preset name or a YAML file path, got {base!r}")
    b = Path(base)
    bare = len(b.parts) == 1 and not b.suffix
    named = [PRESETS_DIR / f"{base}.yaml"] if bare else []
    beside = [path.parent / b, *([path.parent / f"{base}.yaml"] if bare else [])]
    for cand in (*named, *beside, PRESETS_DIR / b):  # an absolute ``b`` stays itself
        if cand.is_file():
            return cand
    raise ConfigError(f"{path}: base: {base!r} is neither a preset nor a file beside {path.name}")


def parse_overrides(overrides: Sequence[str] | None) -> dict:
    """``["a.b=1", "c=[1, 2]"]`` -> nested dict; values are parsed as YAML scalars/lists."""
    out: dict = {}
    for item in overrides or ():
        if "=" not in item:
            raise ConfigError(f"--set {item}: expected key.path=value")
        key, raw = item.split("=", 1)
        parts = key.strip().split(".")
        if not all(parts):
            raise ConfigError(f"--set {item}: empty key in path")
        try:
            value = yaml.safe_load(raw) if raw.strip() else None
        except yaml.YAMLError:
            value = raw
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"--set {item}: {p} is set twice")
        node[parts[-1]] = value
    return out


def _apply_list_indices(raw: dict, over: dict) -> dict:
    """Let ``model.head.anchors.0.size=[...]`` address list items by index."""
    out = copy.deepcopy(raw)

    def rec(dst: Any, src: dict, path: str) -> Any:
        for k, v in src.items():
            here = f"{path}.{k}" if path else k
            if isinstance(dst, list):
                if not k.isdigit() or int(k) >= len(dst):
                    raise ConfigError(f"--set {here}: no list item {k}")
                idx = int(k)
                dst[idx] = rec(dst[idx], v, here) if isinstance(v, dict) and isinstance(dst[idx], (dict, list)) else v
            elif isinstance(dst, dict):
                if isinstance(v, dict) and isinstance(dst.get(k), (dict, list)):
                    dst[k] = rec(dst[k], v, here)
                else:
                    dst[k] = v
            else:
                raise ConfigError(f"--set {here}: {path} is not a section")
        return dst

    return rec(out, over, "")


def _override_source(err: ValidationError, raw: dict, overrides: Sequence[str], source: str) -> str:
    """What the error message names: the ``--set KEY=VALUE`` whose key path holds (or lies under) the failing one,
    else all of them when ``raw`` validates without them, else ``source`` (the file)."""
    loc = [str(p) for p in err.errors()[0]["loc"]]
    for item in overrides:
        key = item.split("=", 1)[0].strip().split(".")
        n = min(len(key), len(loc))
        if loc and key[:n] == loc[:n]:
            return f"--set {item}"
    try:
        Config.model_validate(raw)
    except ValidationError:
        return source
    return " ".join(f"--set {item}" for item in overrides)


def load_dict(raw: dict, overrides: Sequence[str] | None = None, source: str = "<config>") -> Config:
    """Validate an already-parsed mapping (plus ``--set`` overrides); an error names the override that caused it."""
    merged = _apply_list_indices(raw, parse_overrides(overrides))
    try:
        return Config.model_validate(merged)
    except ValidationError as err:
        where = _override_source(err, raw, overrides, source) if overrides else source
        raise ConfigError(_validation_message(err, where)) from None


def load(path: str | Path, overrides: Sequence[str] | None = None) -> Config:
    """Load a YAML preset (or a preset name), resolve its one ``base:`` level, apply overrides, validate."""
    p = resolve_preset(path)
    raw = _read_yaml(p)
    base = raw.pop("base", None)
    if base is not None:
        bp = _resolve_base(p, base)
        base_raw = _read_yaml(bp)
        if "base" in base_raw:
            raise ConfigError(f"{p}: base: {base} ({bp}) has a base: of its own; base: may be used one level deep "
                              "only")
        raw = _deep_merge(base_raw, raw)
    return load_dict(raw, overrides, source=str(p))


def differences(a: Any, b: Any, path: str = "") -> list[str]:
    """The dotted keys (under ``path``) whose values differ between two nested mappings, in ``a``'s key order
    (then ``b``'s own keys); a key missing on one side differs."""
    if isinstance(a, dict) and isinstance(b, dict):
        out: list[str] = []
        for k in list(a) + [k for k in b if k not in a]:
            out += differences(a.get(k), b.get(k), f"{path}.{k}" if path else str(k))
        return out
    return [] if a == b else [path]


def dump(cfg: Config) -> str:
    """The fully resolved config as YAML (written beside every run for reproducibility)."""
    return yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False)
