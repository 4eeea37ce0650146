"""Typed values passed between stages.

Data-side structures hold numpy arrays (float64 for geometry, float32 for points); model-side ones
(added with the models) hold torch tensors. Boxes are always ``[x, y, z, l, w, h, yaw]`` in the radar
frame (x forward, y left, z up), z at the box centre, yaw from +x towards +y wrapped to [-pi, pi).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

__all__ = ["Boxes3D", "Calibration", "Frame"]


@dataclass
class Boxes3D:
    """A set of N 3D boxes with their class names and per-box attributes (labels or detections).

    Attributes:
        boxes: ``[N, 7]`` float64 radar-frame boxes.
        names: ``[N]`` class names as written by the dataset (``Car``, ``rider``, ...).
        scores: ``[N]`` float64; 1 for ground truth.
        boxes_2d: ``[N, 4]`` float64 image boxes ``x1 y1 x2 y2``; NaN where unknown.
        track_ids: ``[N]`` int64; -1 where the source has none.
        occluded: ``[N]`` int64 occlusion level; -1 where unknown.
        moving: ``[N]`` int64 VoD moving flag; -1 where unknown.
    """

    boxes: np.ndarray
    names: np.ndarray
    scores: np.ndarray | None = None
    boxes_2d: np.ndarray | None = None
    track_ids: np.ndarray | None = None
    occluded: np.ndarray | None = None
    moving: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.boxes = np.asarray(self.boxes, dtype=np.float64).reshape(-1, 7)
        n = len(self.boxes)
        self.names = np.asarray(self.names, dtype=object).reshape(n)
        self.scores = _or_default(self.scores, np.ones(n), np.float64, (n,))
        self.boxes_2d = _or_default(self.boxes_2d, np.full((n, 4), np.nan), np.float64, (n, 4))
        self.track_ids = _or_default(self.track_ids, np.full(n, -1), np.int64, (n,))
        self.occluded = _or_default(self.occluded, np.full(n, -1), np.int64, (n,))
        self.moving = _or_default(self.moving, np.full(n, -1), np.int64, (n,))

    def __len__(self) -> int:
        return len(self.boxes)

    @classmethod
    def empty(cls) -> "Boxes3D":
        return cls(np.zeros((0, 7)), np.zeros(0, dtype=object))

    def select(self, mask_or_index: np.ndarray) -> "Boxes3D":
        """The subset given by a boolean mask or an index array (all attributes kept aligned)."""
        idx = np.asarray(mask_or_index)
        return Boxes3D(
            boxes=self.boxes[idx],
            names=self.names[idx],
            scores=self.scores[idx],
            boxes_2d=self.boxes_2d[idx],
            track_ids=self.track_ids[idx],
            occluded=self.occluded[idx],
            moving=self.moving[idx],
        )

    def with_names_in(self, names: list[str] | tuple[str, ...]) -> "Boxes3D":
        return self.select(np.isin(self.names.astype(str), list(names)))

    def counts(self) -> dict[str, int]:
        keys, cnt = np.unique(self.names.astype(str), return_counts=True)
        return {str(k): int(c) for k, c in zip(keys, cnt)}


def _or_default(value, default: np.ndarray, dtype, shape: tuple[int, ...]) -> np.ndarray:
    arr = default if value is None else np.asarray(value)
    return arr.astype(dtype, copy=False).reshape(shape)


@dataclass
class Calibration:
    """Camera calibration of one frame.

    Attributes:
        P2: ``[3, 4]`` projection of the rectified camera frame into pixels.
        T_camera_radar: ``[4, 4]`` maps radar-frame points into the rectified camera frame
            (``R0_rect`` folded in).
        image_size: ``(width, height)`` of the image in pixels, or None when the frame has no image.
    """

    P2: np.ndarray
    T_camera_radar: np.ndarray
    image_size: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        self.P2 = np.asarray(self.P2, dtype=np.float64).reshape(3, 4)
        self.T_camera_radar = np.asarray(self.T_camera_radar, dtype=np.float64).reshape(4, 4)

    @property
    def T_radar_camera(self) -> np.ndarray:
        from m3det.geometry.transforms import invert_se3

        return invert_se3(self.T_camera_radar)

    @property
    def T_image_radar(self) -> np.ndarray:
        """``[3, 4]`` radar-frame point -> homogeneous pixel."""
        return self.P2 @ self.T_camera_radar


@dataclass
class Frame:
    """One sensor frame as read from disk (any dataset).

    Attributes:
        frame_id: the file stem (``"00549"``, ``"070070"``).
        clip: the clip (scene/sequence) the frame belongs to; frames are consecutive within a clip.
        index: integer frame number (the id as a number).
        time: seconds, relative to the dataset's origin (id x frame period, or a sidecar timestamp).
        points: ``[N, F]`` float32 radar points.
        point_features: the names of the F columns.
        calib: the frame's calibration.
        image: ``[H, W, 3]`` uint8 RGB, or None (no image, or not loaded).
        image_path: where the image is on disk, or None.
        pose: ``[4, 4]`` T_world_radar (VoD: odom frame), or None where the dataset has no poses.
        labels: ground-truth boxes, or None for unlabelled frames.
        lighting: ``dark`` / ``normal`` / ``shiny`` where known.
    """

    frame_id: str
    clip: str
    index: int
    time: float
    points: np.ndarray
    point_features: tuple[str, ...]
    calib: Calibration
    image: np.ndarray | None = None
    image_path: Path | None = None
    pose: np.ndarray | None = None
    labels: Boxes3D | None = None
    lighting: str | None = None
    extras: dict = field(default_factory=dict)

    def feature(self, name: str) -> np.ndarray:
        """The ``[N]`` column of the named point feature."""
        try:
            col = self.point_features.index(name)
        except ValueError:
            raise KeyError(f"point feature {name!r} not in {self.point_features}") from None
        return self.points[:, col]

    def replace(self, **changes) -> "Frame":
        return replace(self, **changes)


# ------------------------------------------------------------------------------------ model-side structures
import torch  # noqa: E402  (model-side structures below hold tensors)

__all__ += ["SampleMeta", "Batch", "Detections", "DetectionLosses", "BaselineOutput"]


@dataclass
class SampleMeta:
    """What a collated sample still needs to know about its frame (tracking, evaluation, writing results).

    Attributes:
        frame_id, clip, index, time: as in :class:`Frame`.
        calib: the frame's original calibration (before any augmentation).
        pose: ``[4, 4]`` T_world_radar of the un-augmented radar frame, or None.
        input_size: ``(width, height)`` of the network-input image, or None without a camera.
    """

    frame_id: str
    clip: str
    index: int
    time: float
    calib: Calibration
    pose: np.ndarray | None = None
    input_size: tuple[int, int] | None = None


@dataclass
class Batch:
    """B collated frames, ready for a detector. Matrices are float32 ``[..., 4, 4]``.

    Attributes:
        points: ``[P, F]`` float32 radar points of all samples; the columns are ``point_features``. x, y, z are
            metres in the augmented radar frame; the other columns are normalised features.
        point_batch: ``[P]`` int64 sample index of each point.
        point_features: names of the F columns.
        radar_aug: ``[B, 4, 4]`` original radar frame -> augmented radar frame (identity when not augmented).
        images: ``[B, N, 3, H, W]`` normalised network-input images (N cameras), or None.
        T_image_radar: ``[B, N, 4, 4]`` original radar point ``(x, y, z, 1)`` -> ``(u*d, v*d, d, 1)`` in the
            original image (P2 padded to 4x4, times T_camera_radar), or None.
        img_aug: ``[B, N, 4, 4]`` original ``(u, v, d, 1)`` -> network-input ``(u, v, d, 1)`` (resize, crop,
            flip), or None. Pixel coordinates put pixel centres at integers.
        gt_boxes: ``[B, M, 7]`` boxes in the augmented radar frame (padded), or None without targets.
        gt_labels: ``[B, M]`` int64 class ids (positions in ``data.classes``); -1 where padded.
        gt_valid: ``[B, M]`` bool, False where padded.
        meta: one :class:`SampleMeta` per sample.
    """

    points: torch.Tensor
    point_batch: torch.Tensor
    point_features: tuple[str, ...]
    radar_aug: torch.Tensor
    meta: list[SampleMeta]
    images: torch.Tensor | None = None
    T_image_radar: torch.Tensor | None = None
    img_aug: torch.Tensor | None = None
    gt_boxes: torch.Tensor | None = None
    gt_labels: torch.Tensor | None = None
    gt_valid: torch.Tensor | None = None

    @property
    def batch_size(self) -> int:
        return len(self.meta)

    @property
    def has_targets(self) -> bool:
        return self.gt_boxes is not None

    def to(self, device: torch.device | str) -> "Batch":
        """A copy with every tensor on ``device`` (metadata shared)."""
        def mv(t):
            return None if t is None else t.to(device, non_blocking=True)

        return replace(
            self, points=mv(self.points), point_batch=mv(self.point_batch), radar_aug=mv(self.radar_aug),
            images=mv(self.images), T_image_radar=mv(self.T_image_radar), img_aug=mv(self.img_aug),
            gt_boxes=mv(self.gt_boxes), gt_labels=mv(self.gt_labels), gt_valid=mv(self.gt_valid),
        )


@dataclass
class Detections:
    """Detections of a batch, flattened over its samples.

    Attributes:
        boxes: ``[K, 7]`` boxes in the (augmented) radar frame of their sample.
        scores: ``[K]`` confidence in [0, 1].
        labels: ``[K]`` int64 class ids.
        bev_index: ``[K, 2]`` int64 ``(row, col)`` of the box centre on F_G's grid (``I_BEV``), clamped to it.
        batch_index: ``[K]`` int64 sample of each detection.
    """

    boxes: torch.Tensor
    scores: torch.Tensor
    labels: torch.Tensor
    bev_index: torch.Tensor
    batch_index: torch.Tensor

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    def select(self, mask_or_index: torch.Tensor) -> "Detections":
        return Detections(self.boxes[mask_or_index], self.scores[mask_or_index], self.labels[mask_or_index],
                          self.bev_index[mask_or_index], self.batch_index[mask_or_index])

    def for_sample(self, b: int) -> "Detections":
        return self.select(self.batch_index == b)

    def above(self, score_threshold: float) -> "Detections":
        """The detections with ``score >= score_threshold`` (e.g. the evaluation threshold)."""
        return self.select(self.scores >= score_threshold)

    @classmethod
    def cat(cls, parts: list["Detections"]) -> "Detections":
        return cls(*(torch.cat([getattr(p, f) for p in parts]) for f in
                     ("boxes", "scores", "labels", "bev_index", "batch_index")))


@dataclass
class DetectionLosses:
    """Anchor-head losses of a batch: ``total = beta_1 * loc + beta_2 * cls + beta_3 * dir`` (weights applied).

    Attributes:
        total, loc, cls, dir: scalar tensors; ``loc``/``cls``/``dir`` already carry their weight.
        num_positives: scalar, mean positive anchors per sample.
    """

    total: torch.Tensor
    loc: torch.Tensor
    cls: torch.Tensor
    dir: torch.Tensor
    num_positives: torch.Tensor

    def as_floats(self) -> dict[str, float]:
        return {k: float(getattr(self, k).detach()) for k in ("total", "loc", "cls", "dir", "num_positives")}


@dataclass
class BaselineOutput:
    """What stage 1 gives stage 2 and the tracker for one batch.

    Attributes:
        local_bev: ``[B, C_l, 2H, 2W]`` F_L, the fused BEV feature on the fine (pillar) grid.
        global_bev: ``[B, C_g, H, W]`` F_G, the BEV backbone's output on the half-resolution grid.
        detections: post-processed detections P with I_BEV on F_G's grid, kept down to the permissive
            ``model.head.tracker_score_threshold`` (the tracker's input); ``.above(model.head.score_threshold)``
            gives the evaluation set. None when not decoded.
        losses: the head losses when the batch carries targets, else None.
        predictions: the head's raw :class:`~m3det.models.anchor_head.HeadPredictions` on F_G (streaming hands
            them to stage 2, which with a frozen head re-runs it only where it changes the map).
    """

    local_bev: torch.Tensor
    global_bev: torch.Tensor
    detections: Detections | None = None
    losses: DetectionLosses | None = None
    predictions: object | None = None


# --------------------------------------------------------------------------------------- stage-2 structures
__all__ += ["TrajectoryBatch", "TrajectoryCrops", "HistoryRadar"]


def _move(obj, device, names: tuple[str, ...]):
    return replace(obj, **{k: (None if getattr(obj, k) is None else getattr(obj, k).to(device)) for k in names})


@dataclass
class TrajectoryBatch:
    """R trajectories over n steps (padded), the input of stage 2; made by the one assembly function that
    training, evaluation and streaming share.

    Step ``i`` of trajectory ``r`` reads frame slot ``history_slot[r, i]`` of sample ``batch_index[r]`` in the history
    maps ``[B, S, C, H, W]`` (the memory bank's frames, or the cache's). Steps need not be in time order: the time
    encoding reads ``time_offset``. Indexes are int64 ``(row, col)`` cells (``I_BEV``) of F_G's grid *of that
    frame*; a cell outside the grid reads zero features. Entries whose mask is False may hold any value (NaN in
    float fields included) and change no output.

    Attributes:
        batch_index: ``[R]`` int64 sample of each trajectory.
        history_slot: ``[R, n]`` int64 frame slot ``s`` of the history maps read at each step.
        ref_index: ``[R, n, 2]`` int64 reference-trajectory position on F_G's grid at each step.
        ref_valid: ``[R, n]`` bool: the step exists (the track was matched or coasted in that frame).
        cand_index: ``[R, n, M, 2]`` int64 candidate-proposal positions (M = ``tracking.max_candidates``).
        cand_valid: ``[R, n, M]`` bool; a valid step with no valid candidate falls back to ``ref_index``.
        time_offset: ``[R, n]`` float32 seconds of the step's frame relative to the current frame (<= 0).
        track_score: ``[R]`` float32 track score now; the higher score wins a BEV cell two tracks share.
        current_index: ``[R, 2]`` int64 ``I_BEV,t``: the current box centre's cell on the current F_G grid.
        current_box: ``[R, 7]`` float32 current box in the current (augmented) radar frame.
        track_id: ``[R]`` int64 tracker ids, or None.
        step_score: ``[R, n]`` float32 the track's score in each step's frame (the matched detection's score; ×
            ``tracking.score_decay`` per frame it coasted, so near 0 then), 0 at invalid steps; or None.
    """

    batch_index: torch.Tensor
    history_slot: torch.Tensor
    ref_index: torch.Tensor
    ref_valid: torch.Tensor
    cand_index: torch.Tensor
    cand_valid: torch.Tensor
    time_offset: torch.Tensor
    track_score: torch.Tensor
    current_index: torch.Tensor
    current_box: torch.Tensor
    track_id: torch.Tensor | None = None
    step_score: torch.Tensor | None = None

    _TENSORS = ("batch_index", "history_slot", "ref_index", "ref_valid", "cand_index", "cand_valid", "time_offset",
                "track_score", "current_index", "current_box", "track_id", "step_score")
    _OPTIONAL = ("track_id", "step_score")

    @property
    def num_trajectories(self) -> int:
        return int(self.ref_index.shape[0])

    @property
    def num_steps(self) -> int:
        return int(self.ref_index.shape[1])

    @property
    def max_candidates(self) -> int:
        return int(self.cand_index.shape[2])

    def to(self, device: torch.device | str) -> "TrajectoryBatch":
        return _move(self, device, self._TENSORS)

    def check(self) -> "TrajectoryBatch":
        """Raise ValueError naming the first field whose shape or dtype breaks the layout above."""
        R, n, M = self.num_trajectories, self.num_steps, self.max_candidates
        want = {
            "batch_index": ((R,), "int"), "history_slot": ((R, n), "int"), "ref_index": ((R, n, 2), "int"),
            "ref_valid": ((R, n), "bool"), "cand_index": ((R, n, M, 2), "int"), "cand_valid": ((R, n, M), "bool"),
            "time_offset": ((R, n), "float"), "track_score": ((R,), "float"), "current_index": ((R, 2), "int"),
            "current_box": ((R, 7), "float"),
        }
        if self.track_id is not None:
            want["track_id"] = ((R,), "int")
        if self.step_score is not None:
            want["step_score"] = ((R, n), "float")
        for name, (shape, kind) in want.items():
            t = getattr(self, name)
            ok_kind = {"int": t.dtype in (torch.int32, torch.int64), "bool": t.dtype == torch.bool,
                       "float": t.is_floating_point()}[kind]
            if tuple(t.shape) != shape or not ok_kind:
                raise ValueError(f"TrajectoryBatch.{name}: expected {kind} {list(shape)}, got {t.dtype} "
                                 f"{list(t.shape)}")
        return self

    _STEP_FIELDS = ("history_slot", "ref_index", "ref_valid", "cand_index", "cand_valid", "time_offset", "step_score")

    def steps(self, index: slice) -> "TrajectoryBatch":
        """The same trajectories over the steps ``index`` selects (a slice of the n axis); e.g. ``slice(-1, None)``,
        the current step alone: what streaming runs the per-step branches on (earlier steps' are kept)."""
        return replace(self, **{k: getattr(self, k)[:, index] for k in self._STEP_FIELDS
                                if getattr(self, k) is not None})

    @classmethod
    def empty(cls, num_steps: int, max_candidates: int, device: torch.device | str = "cpu") -> "TrajectoryBatch":
        """No trajectories (a frame without tracks): every stage-2 module accepts it."""
        n, M = num_steps, max_candidates

        def z(*shape, dtype=torch.int64):
            return torch.zeros(*shape, dtype=dtype, device=device)

        return cls(z(0), z(0, n), z(0, n, 2), z(0, n, dtype=torch.bool), z(0, n, M, 2), z(0, n, M, dtype=torch.bool),
                   z(0, n, dtype=torch.float32), z(0, dtype=torch.float32), z(0, 2), z(0, 7, dtype=torch.float32),
                   step_score=z(0, n, dtype=torch.float32))


@dataclass
class TrajectoryCrops:
    """Stage-1 features read along the trajectories: what stage 2 needs of the history maps, and what the stage-2
    cache stores instead of them. Made by :func:`m3det.models.m3.crop.crop_trajectories` from full maps (the
    streaming path) or loaded from the cache (training); both give the same tensors.

    Attributes:
        ref_global: ``[R, n, C]`` F_G at ``ref_index`` (C = F_G's channels): the GOA fallback and the LGA query.
        cand_global: ``[R, n, M, C]`` F_G at ``cand_index``, or None where GOA runs single-hypothesis or is off.
        ref_window: ``[R, n, C_l, 2K, 2K]`` F_L window around each reference position, or None where LGA is off.
    """

    ref_global: torch.Tensor
    cand_global: torch.Tensor | None = None
    ref_window: torch.Tensor | None = None

    def to(self, device: torch.device | str) -> "TrajectoryCrops":
        return _move(self, device, ("ref_global", "cand_global", "ref_window"))


@dataclass
class HistoryRadar:
    """The radar points of the history frames (the memory bank and the cache keep them), for stage 2's
    radar-aware encoder.

    Attributes:
        points: ``[P, F]`` float32 points; columns ``point_features`` (the pipeline's normalised ``used_features``).
        point_frame: ``[P]`` int64 ``b * num_slots + s``: sample ``b``, frame slot ``s`` of each point.
        batch_size: B; num_slots: S (the slots ``TrajectoryBatch.history_slot`` points into).
        point_features: names of the F columns.
    """

    points: torch.Tensor
    point_frame: torch.Tensor
    batch_size: int
    num_slots: int
    point_features: tuple[str, ...]

    def to(self, device: torch.device | str) -> "HistoryRadar":
        return _move(self, device, ("points", "point_frame"))
