"""Export the stage-1 and stage-2 networks to ONNX or TorchScript, and check the result against PyTorch.

What is exported is every layer with learned weights, as one graph per stage; what stays in Python is the
data-dependent bookkeeping that decides *where* features go (which points share a pillar, which BEV cell a frustum
point or a trajectory lands in) and the post-processing. Both halves are here:

- :class:`Stage1Graph` (``model.detector: camera_radar``, :class:`~m3det.models.baseline.BaselineDetector`):
  image backbone + neck, radar depth-hint encoder, LSS depth net and BEV pool, pillar feature net and its scatter to
  the BEV canvas, ConvFuser, SECOND + FPN and the anchor head's three convolutions. Outputs F_L, F_G and the raw
  head maps (class logits, box residuals, direction logits over the anchors). :meth:`Stage1Graph.inputs` computes
  its index inputs from a :class:`~m3det.structures.Batch`: the pillar grouping (sort / unique of point cells), the
  frustum-to-BEV-cell table (it depends on the calibration and augmentation matrices only, so it is fixed for a
  fixed rig) and the sparse radar depth image.
- :class:`Stage2Graph` (:class:`~m3det.models.m3.second_stage.SecondStage`): GOA (with the radar-aware pillar net
  and its context convolution), LGA's deformable attention, both MSTRs, the fusion convolution and the anchor head.
  Outputs the raw head maps and the per-trajectory temporal features. :meth:`Stage2Graph.inputs` computes, from the :class:`TrajectoryBatch`, the history
  radar pillars, the pillar behind each cell GOA reads, and the BEV cells each trajectory's feature is written to
  (footprint reprojection, the higher-scoring track winning a shared cell).

Not exported: anchor decoding, score thresholds and rotated NMS (``AnchorHead.detect``), the tracker, the memory
bank and the cropping of history maps (``SecondStage.crop``): they are data-dependent in size and stay in Python.
``model.detector: radar_only`` is not exported (its graph would have no input that carries the batch size).
The image size is fixed at export time (``data.image_size``); the numbers of points, pillars, frustum points,
trajectories and samples are dynamic dimensions.

Formats: ONNX through ``torch.onnx.export(..., dynamo=False)`` (the TorchScript-based exporter, which needs only the
``onnx`` package), opset :data:`ONNX_OPSET`, checked with ``onnxruntime``; TorchScript through ``torch.jit.trace``,
checked with ``torch.jit.load``. The check traces on one example and compares every output on that example and on a
second one of other sizes with the PyTorch model's own forward (not the graph wrapper's).
"""

from __future__ import annotations

import io
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from torch import nn

from m3det.config import Config
from m3det.errors import ConfigError, M3DetError
from m3det.io import atomic_open, atomic_write_bytes
from m3det.models.baseline import BaselineDetector, build_detector
from m3det.models.lss import RadarDepthHint, match_size, project_points
from m3det.models.m3.fusion import reproject
from m3det.models.m3.goa import candidate_features, candidate_set
from m3det.models.m3.mstr import require_step_score
from m3det.models.m3.second_stage import SecondStage
from m3det.models.radar import PillarEncoder, pillarize
from m3det.structures import Batch, Calibration, HistoryRadar, SampleMeta, TrajectoryBatch, TrajectoryCrops

__all__ = ["FORMATS", "STAGES", "ONNX_OPSET", "DEFAULT_TOLERANCE", "NOT_EXPORTED", "Stage1Graph", "Stage2Graph",
           "Stage2Example", "ExportReport", "build_graph", "export_stage", "write_graph", "run_exported",
           "stage1_example", "stage2_example", "require_onnx"]

FORMATS = ("onnx", "torchscript")
STAGES = ("stage1", "stage2")
ONNX_OPSET = 18
"""ScatterElements with ``reduction="max"`` (the pillar max-pool) needs opset 18."""
DEFAULT_TOLERANCE = 1e-4
"""Largest accepted ``|exported - PyTorch|`` of any output value (float32 re-association of sums)."""
NOT_EXPORTED = ("anchor decoding, score threshold and rotated NMS (AnchorHead.detect)",
                "the pillar grouping, the frustum-to-BEV-cell table and the radar depth image (Stage1Graph.inputs)",
                "the tracker, the memory bank and the history crops (SecondStage.crop)",
                "the radar-pillar lookup and the footprint reprojection cells (Stage2Graph.inputs)",
                "model.detector radar_only")
"""What stays in Python (shown by ``m3det export --help`` and in docs/ROBUSTNESS.md)."""

RGB = 3
ORT_ERRORS_ONLY = 3
"""onnxruntime log severity: 3 = errors."""
EXAMPLE_POINTS = (240, 410)
"""Radar points per sample of the two synthetic stage-1 examples (trace, then check with other sizes)."""
EXAMPLE_BATCH = (1, 2)
"""Samples of the two examples."""
EXAMPLE_TRAJECTORIES = (5, 9)
"""Trajectories R of the two synthetic stage-2 examples."""
EXAMPLE_SLOTS = 3
"""History frame slots S of the synthetic stage-2 examples."""
EXAMPLE_STEP_PROB = 0.8
"""Probability that a trajectory step exists (the others are padding)."""
EXAMPLE_CANDIDATE_PROB = 0.5


def require_onnx() -> tuple:
    """``(onnx, onnxruntime)``, or an M3DetError saying how to install them."""
    try:
        import onnx
        import onnxruntime
    except ImportError as exc:
        raise M3DetError(f"--format onnx needs the onnx and onnxruntime packages ({exc.name or exc} is missing): "
                         "pip install 'm3det[export]'") from None
    return onnx, onnxruntime


# ---------------------------------------------------------------------------------------- shared pieces
def pillar_features(enc: PillarEncoder, points: torch.Tensor, point_pillar: torch.Tensor, coords: torch.Tensor
                    ) -> torch.Tensor:
    """The pillar feature net of ``enc`` on already grouped points -> ``[K, C]`` pillar vectors.

    Args:
        points: ``[P, F]`` the kept points (``points[pillars.point_index]``), columns ``enc.point_features``.
        point_pillar: ``[P]`` int64 pillar of each point in ``[0, K)``.
        coords: ``[K, 3]`` int64 (frame, row, col) of each pillar.
    """
    g = enc.grid
    K = coords.shape[0]
    xyz = points[:, enc.xyz_cols]
    feats = [points]
    if enc.cfg.use_cluster_offset:
        feats.append(xyz - group_mean(xyz, point_pillar, K)[point_pillar])
    if enc.cfg.use_pillar_offset:
        c = coords[point_pillar].to(points.dtype)
        centre = torch.stack([g.x0 + (c[:, 2] + 0.5) * g.dx, g.y0 + (c[:, 1] + 0.5) * g.dy,
                              torch.full_like(c[:, 0], (g.z0 + g.z1) / 2)], dim=1)
        feats.append(xyz - centre)
    x = torch.cat(feats, dim=1)
    for layer in enc.layers:
        x = layer(x, point_pillar, K)
    return x


def group_mean(values: torch.Tensor, group: torch.Tensor, n: int) -> torch.Tensor:
    """``[P, C]`` values averaged per group -> ``[n, C]`` (0 for an empty group), as the pillar encoder's mean.

    Written with ``scatter_add`` rather than ``index_add``: the legacy ONNX exporter turns ``index_add`` into a
    scatter without reduction, which keeps one of several values sent to the same row instead of their sum.
    """
    rows = group[:, None].expand_as(values)
    total = values.new_zeros(n, values.shape[1]).scatter_add(0, rows, values)
    count = values.new_zeros(n, values.shape[1]).scatter_add(0, rows, torch.ones_like(values))
    return total / count.clamp(min=1)


def scatter_rows(values: torch.Tensor, index: torch.Tensor, rows: int) -> torch.Tensor:
    """``[Q, C]`` values written to rows ``index`` (distinct) of a ``[rows, C]`` zero canvas."""
    canvas = values.new_zeros(rows, values.shape[1])
    return canvas.scatter(0, index[:, None].expand(-1, values.shape[1]), values)


def group_points(enc: PillarEncoder, points: torch.Tensor, point_frame: torch.Tensor) -> dict[str, torch.Tensor]:
    """The pillar grouping (Python side): ``points``, ``point_pillar``, ``coords`` for :func:`pillar_features`."""
    pil = pillarize(points[:, enc.xyz_cols], point_frame, enc.grid, enc.cfg.max_points_per_pillar)
    return {"points": points[pil.point_index], "point_pillar": pil.point_pillar, "coords": pil.coords}


class _Graph(nn.Module):
    """A traceable ``forward(*tensors)`` over named inputs; subclasses set ``input_names`` / ``output_names``."""

    input_names: list[str]
    output_names: list[str]
    dynamic: dict[str, dict[int, str]]
    """Dynamic dimensions of each input and output (``{name: {dim: symbol}}``)."""

    def named(self, inputs: Sequence[torch.Tensor]) -> dict[str, torch.Tensor]:
        if len(inputs) != len(self.input_names):
            raise ValueError(f"expected {len(self.input_names)} inputs {self.input_names}, got {len(inputs)}")
        return dict(zip(self.input_names, inputs))

    def ordered(self, feeds: dict[str, torch.Tensor]) -> tuple[torch.Tensor, ...]:
        return tuple(feeds[n] for n in self.input_names)


# ---------------------------------------------------------------------------------------------- stage 1
class Stage1Graph(_Graph):
    """The dense stage-1 network of a :class:`BaselineDetector` with index inputs (see the module docstring).

    Inputs (``B`` samples, ``N`` cameras, ``H x W`` network-input images, ``rows x cols`` the F_L grid):
        images ``[B, N, 3, H, W]`` normalised; depth_image ``[B, N, 1, H, W]`` sparse radar depth (with
        ``camera.radar_depth_hint``); frustum_index ``[Q]`` int64 flat index into the ``[B, N, D, fH, fW]`` depth
        probabilities of the frustum points inside the grid; frustum_cell ``[Q]`` int64 their BEV cell
        ``(b * rows + row) * cols + col``; pillar_points ``[P, F]`` the grouped radar points; point_pillar ``[P]``
        int64; pillar_coords ``[K, 3]`` int64 (sample, row, col).
    Outputs:
        local_bev ``[B, C_l, rows, cols]`` F_L; global_bev ``[B, C_g, rows / 2, cols / 2]`` F_G; cls_logits
        ``[B, A, n_classes]``, box_deltas ``[B, A, 7]``, dir_logits ``[B, A, n_dir_bins]`` over the A anchors.
    """

    output_names = ["local_bev", "global_bev", "cls_logits", "box_deltas", "dir_logits"]

    def __init__(self, model: BaselineDetector):
        super().__init__()
        if not isinstance(model, BaselineDetector):
            raise ConfigError("model.detector: only camera_radar (BaselineDetector) is exported; radar_only has no "
                              "graph input that carries the batch size")
        self.model = model
        self.hint = model.encoders["camera"].depth_hint is not None
        self.input_names = ["images", *(["depth_image"] if self.hint else []), "frustum_index", "frustum_cell",
                            "pillar_points", "point_pillar", "pillar_coords"]
        self.dynamic = {"images": {0: "B"}, "depth_image": {0: "B"}, "frustum_index": {0: "Q"},
                        "frustum_cell": {0: "Q"}, "pillar_points": {0: "P"}, "point_pillar": {0: "P"},
                        "pillar_coords": {0: "K"}, **{n: {0: "B"} for n in self.output_names}}
        self._feature_size: dict[tuple[int, int], tuple[int, int]] = {}

    def feature_size(self, image_size: tuple[int, int], device: torch.device) -> tuple[int, int]:
        """``(fH, fW)`` of the image features for ``(H, W)`` inputs (measured once per size)."""
        if image_size not in self._feature_size:
            cam = self.model.encoders["camera"]
            with torch.no_grad():
                f = cam.neck(cam.backbone(torch.zeros(1, RGB, *image_size, device=device)))
            self._feature_size[image_size] = (int(f.shape[-2]), int(f.shape[-1]))
        return self._feature_size[image_size]

    @torch.no_grad()
    def inputs(self, batch: Batch) -> dict[str, torch.Tensor]:
        """The graph inputs of a collated batch (the Python side of stage 1)."""
        m = self.model
        if tuple(batch.point_features) != m.point_features:
            raise ValueError(f"batch point features {batch.point_features} differ from data.used_features "
                             f"{m.point_features}")
        if batch.images is None or batch.T_image_radar is None or batch.img_aug is None:
            raise ValueError("the camera branch needs batch.images, batch.T_image_radar and batch.img_aug")
        cam = m.encoders["camera"]
        g = m.local_grid
        B, N, _, H, W = batch.images.shape
        feeds = {"images": batch.images}
        if self.hint:
            uvd = project_points(batch.points[:, cam.xyz_cols], batch.point_batch, batch.T_image_radar,
                                 batch.img_aug, batch.radar_aug)
            feeds["depth_image"] = RadarDepthHint.depth_image(uvd, batch.point_batch, B, (W, H))
        fH, fW = self.feature_size((H, W), batch.images.device)
        xyz = cam.view_transform.geometry((W, H), (fH, fW), batch.T_image_radar, batch.img_aug, batch.radar_aug)
        row, col = g.cell_of(xyz[..., 0], xyz[..., 1])
        keep = g.inside(row, col) & (xyz[..., 2] >= g.z0) & (xyz[..., 2] < g.z1)  # as bev_pool keeps them
        b = torch.arange(B, device=xyz.device).view(B, 1, 1, 1, 1).expand_as(keep)
        cell = ((b * g.rows + row) * g.cols + col).reshape(-1)
        sel = torch.nonzero(keep.reshape(-1), as_tuple=True)[0]
        feeds["frustum_index"], feeds["frustum_cell"] = sel, cell[sel]
        pil = group_points(m.encoders["radar"], batch.points, batch.point_batch)
        feeds["pillar_points"], feeds["point_pillar"], feeds["pillar_coords"] = (pil["points"], pil["point_pillar"],
                                                                                 pil["coords"])
        return feeds

    def forward(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        x = self.named(inputs)
        m = self.model
        cam = m.encoders["camera"]
        g = m.local_grid
        images = x["images"]
        B, N, _, H, W = images.shape
        feats = cam.neck(cam.backbone(images.reshape(B * N, RGB, H, W)))
        if self.hint:
            hint = cam.depth_hint(x["depth_image"].reshape(B * N, 1, H, W))
            feats = torch.cat([feats, match_size(hint, tuple(feats.shape[-2:]))], dim=1)
        depth, context = cam.view_transform.depth_net(feats)  # [BN, D, fH, fW], [BN, C, fH, fW]
        D, fH, fW = depth.shape[1], depth.shape[2], depth.shape[3]
        C = context.shape[1]
        sel = x["frustum_index"]
        pixel = sel % (fH * fW)
        image = sel // (D * fH * fW)
        ctx = context.permute(0, 2, 3, 1).reshape(-1, C)
        splat = depth.reshape(-1)[sel].unsqueeze(1) * ctx[image * (fH * fW) + pixel]
        cells = x["frustum_cell"]
        cam_bev = context.new_zeros(B * g.rows * g.cols, C).scatter_add(0, cells[:, None].expand(-1, C), splat)
        cam_bev = cam_bev.view(B, g.rows, g.cols, C).permute(0, 3, 1, 2)
        radar = m.encoders["radar"]
        coords = x["pillar_coords"]
        pillars = pillar_features(radar, x["pillar_points"], x["point_pillar"], coords)
        flat = (coords[:, 0] * g.rows + coords[:, 1]) * g.cols + coords[:, 2]
        radar_bev = scatter_rows(pillars, flat, B * g.rows * g.cols).view(B, g.rows, g.cols, -1).permute(0, 3, 1, 2)
        local = m.fuser([cam_bev, radar_bev])
        glob = m.backbone(local)
        pred = m.head(glob)
        return local, glob, pred.cls_logits, pred.box_deltas, pred.dir_logits

    @torch.no_grad()
    def reference(self, batch: Batch) -> tuple[torch.Tensor, ...]:
        """The same outputs from the PyTorch model's own forward."""
        out = self.model(batch, decode=False)
        pred = self.model.head(out.global_bev)
        return out.local_bev, out.global_bev, pred.cls_logits, pred.box_deltas, pred.dir_logits


# ---------------------------------------------------------------------------------------------- stage 2
@dataclass
class Stage2Example:
    """What :class:`SecondStage.forward` takes: the current F_G, the trajectories, their crops, the history radar."""

    current_global: torch.Tensor
    traj: TrajectoryBatch
    crops: TrajectoryCrops
    radar: HistoryRadar | None


def _at_least_one(traj: TrajectoryBatch, crops: TrajectoryCrops) -> tuple[TrajectoryBatch, TrajectoryCrops]:
    """``traj`` and ``crops``, or, for a frame without trajectories, one padding trajectory without a valid step.

    The traced graph needs R >= 1 (attention over an empty batch does not run in onnxruntime); a trajectory
    without a valid step aggregates to zero and, written to no cell, changes no output.
    """
    if traj.num_trajectories:
        return traj, crops
    n, M = traj.num_steps, traj.max_candidates

    def one(t: torch.Tensor | None) -> torch.Tensor | None:
        return None if t is None else t.new_zeros(1, *t.shape[1:])

    pad = TrajectoryBatch(*(one(getattr(traj, f)) for f in TrajectoryBatch._TENSORS))
    return pad.check(), TrajectoryCrops(one(crops.ref_global), one(crops.cand_global), one(crops.ref_window))


class Stage2Graph(_Graph):
    """The dense stage-2 network of a :class:`SecondStage` with index inputs (see the module docstring).

    Inputs (``R`` trajectories of ``n`` steps, ``M`` candidates, F_G grid ``H x W``; which appear depends on the
    stage-2 switches):
        current_global ``[B, C, H, W]``; ref_index ``[R, n, 2]`` int64, ref_valid ``[R, n]`` bool, cand_index
        ``[R, n, M, 2]`` int64, cand_valid ``[R, n, M]`` bool, time_offset ``[R, n]``, step_score ``[R, n]``
        (``model.stage2.step_score``) (TrajectoryBatch fields);
        ref_global ``[R, n, C]``, cand_global ``[R, n, M, C]`` (multi-hypothesis GOA), ref_window
        ``[R, n, C_l, 2K, 2K]`` (LGA) (TrajectoryCrops fields); radar_points ``[P, F_r]``, radar_point_pillar
        ``[P]``, radar_pillar_coords ``[K, 3]`` (frame, row, col) and radar_patch_pillar ``[R, n, M', k, k]`` int64
        (the pillar of each cell of the k x k patch around each GOA cell, K for none) (radar guidance);
        fusion_cell ``[Q]`` int64 flat ``(b * H + row) * W + col`` and fusion_track ``[Q]`` int64: the cells each
        trajectory's feature is written to.
    Outputs:
        cls_logits ``[B, A, n_classes]``, box_deltas ``[B, A, 7]``, dir_logits ``[B, A, n_dir_bins]``; then
        temporal_local (LGA) and temporal_global (GOA), F_S^L and F_S^G ``[R, C_g]``: what the fusion writes to
        the BEV (checked as well, since a fusion convolution started as the identity ignores them).
    """

    def __init__(self, model: SecondStage):
        super().__init__()
        if model.cfg.stage1_outside_tracks:
            raise ConfigError("model.stage2.stage1_outside_tracks: not exported (the graph runs stage 2's head over "
                              "the whole fused map; stage 1's head would be a second input); export with it false")
        self.model = model
        self.output_names = ["cls_logits", "box_deltas", "dir_logits",
                             *(["temporal_local"] if model.lga is not None else []),
                             *(["temporal_global"] if model.goa is not None else [])]
        self.multi = model.goa is not None and model.cfg.multi_hypothesis
        self.radar = model.radar_encoder is not None
        self.step_score = model.cfg.step_score
        self.input_names = ["current_global", "ref_index", "ref_valid", "cand_index", "cand_valid",
                            "time_offset", *(["step_score"] if self.step_score else []), "ref_global",
                            *(["cand_global"] if self.multi else []),
                            *(["ref_window"] if model.lga is not None else []),
                            *(["radar_points", "radar_point_pillar", "radar_pillar_coords", "radar_patch_pillar"]
                              if self.radar else []),
                            "fusion_cell", "fusion_track"]
        per_traj = ("ref_index", "ref_valid", "cand_index", "cand_valid", "time_offset", "step_score", "ref_global",
                    "cand_global", "ref_window", "radar_patch_pillar", "temporal_local", "temporal_global")
        per_sample = ("current_global", "cls_logits", "box_deltas", "dir_logits")
        self.dynamic = {**{n: {0: "B"} for n in per_sample}, **{n: {0: "R"} for n in per_traj},
                        "radar_points": {0: "P"}, "radar_point_pillar": {0: "P"}, "radar_pillar_coords": {0: "K"},
                        "fusion_cell": {0: "Q"}, "fusion_track": {0: "Q"}}

    @torch.no_grad()
    def inputs(self, ex: Stage2Example) -> dict[str, torch.Tensor]:
        """The graph inputs of one stage-2 call (the Python side of stage 2)."""
        m = self.model
        traj, crops = _at_least_one(ex.traj, ex.crops)
        feeds = {"current_global": ex.current_global, "ref_index": traj.ref_index, "ref_valid": traj.ref_valid,
                 "cand_index": traj.cand_index, "cand_valid": traj.cand_valid, "time_offset": traj.time_offset,
                 "ref_global": crops.ref_global}
        if self.step_score:
            feeds["step_score"] = require_step_score(traj.step_score)
        if self.multi:
            if crops.cand_global is None:
                raise ValueError("multi-hypothesis GOA needs TrajectoryCrops.cand_global")
            feeds["cand_global"] = crops.cand_global
        if m.lga is not None:
            if crops.ref_window is None:
                raise ValueError("LGA needs TrajectoryCrops.ref_window")
            feeds["ref_window"] = crops.ref_window
        if self.radar:
            if ex.radar is None:
                raise ValueError("GOA with radar guidance needs the history radar points")
            feeds.update(self._radar_inputs(traj, ex.radar))
        B = ex.current_global.shape[0]
        # Reprojecting each trajectory's own number (1-based) shows which cells it wins: the real reproject code.
        # (From ex.traj: a padding trajectory writes nowhere.)
        ids = torch.arange(1, ex.traj.num_trajectories + 1, dtype=torch.float64, device=traj.ref_index.device)
        canvas = reproject([ids[:, None]], ex.traj, m.fusion.grid, B, m.fusion.footprint)[0].reshape(-1)
        cell = torch.nonzero(canvas, as_tuple=True)[0]
        feeds["fusion_cell"], feeds["fusion_track"] = cell, canvas[cell].long() - 1
        return feeds

    def _radar_inputs(self, traj: TrajectoryBatch, radar: HistoryRadar) -> dict[str, torch.Tensor]:
        enc = self.model.radar_encoder
        if tuple(radar.point_features) != enc.used_features:
            raise ValueError(f"history radar columns {radar.point_features} differ from data.used_features "
                             f"{enc.used_features}")
        pil = group_points(enc.pillars, radar.points[:, enc.columns], radar.point_frame)
        coords = pil["coords"]
        K = coords.shape[0]
        H, W = enc.grid.shape
        S, Bh = radar.num_slots, radar.batch_size
        lookup = torch.full((Bh * S * H * W,), K, dtype=torch.int64, device=coords.device)
        lookup[(coords[:, 0] * H + coords[:, 1]) * W + coords[:, 2]] = torch.arange(K, device=coords.device)
        index, _ = candidate_set(traj, self.multi)  # [R, n, M', 2]: the cells GOA reads
        half, k = enc.kernel // 2, enc.kernel
        offs = torch.arange(k, device=index.device)
        rows = index[..., 0, None, None] - half + offs[:, None]  # [R, n, M', k, 1]
        cols = index[..., 1, None, None] - half + offs[None, :]  # [R, n, M', 1, k]
        inside = (rows >= 0) & (rows < H) & (cols >= 0) & (cols < W)
        b = traj.batch_index.clamp(0, Bh - 1)[:, None, None, None, None]
        s = traj.history_slot.clamp(0, S - 1)[:, :, None, None, None]
        flat = ((b * S + s) * H + rows.clamp(0, H - 1)) * W + cols.clamp(0, W - 1)
        patch = torch.where(inside, lookup[flat], torch.full_like(flat, K))
        return {"radar_points": pil["points"], "radar_point_pillar": pil["point_pillar"],
                "radar_pillar_coords": coords, "radar_patch_pillar": patch}

    def forward(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        x = self.named(inputs)
        m = self.model
        valid, t, score = x["ref_valid"], x["time_offset"], x.get("step_score")
        R = valid.shape[0]
        zero_i = x["ref_index"].new_zeros(())
        # Only the candidate fields are read by candidate_set; the others are placeholders of the right shape.
        traj = TrajectoryBatch(batch_index=zero_i.expand(R), history_slot=zero_i.expand(valid.shape),
                               ref_index=x["ref_index"], ref_valid=valid, cand_index=x["cand_index"],
                               cand_valid=x["cand_valid"], time_offset=t, track_score=t.new_zeros(()).expand(R),
                               current_index=x["ref_index"][:, 0], current_box=t.new_zeros(()).expand(R, 7))
        crops = TrajectoryCrops(x["ref_global"], x.get("cand_global"), x.get("ref_window"))
        temporal = []
        if m.lga is not None:
            temporal.append(m.mstr_local(m.lga(crops.ref_global, crops.ref_window, valid), t, valid, score))
        if m.goa is not None:
            index, slot_valid = candidate_set(traj, m.cfg.multi_hypothesis)
            feats = candidate_features(crops, m.cfg.multi_hypothesis)
            f_r = None
            if self.radar:
                enc = m.radar_encoder
                pillars = pillar_features(enc.pillars, x["radar_points"], x["radar_point_pillar"],
                                          x["radar_pillar_coords"])
                table = torch.cat([pillars, pillars.new_zeros(1, pillars.shape[1])])  # row K: no pillar
                # [R, n, M', k, k, C_r] -> [R, n, M', C_r, k, k]; explicit dims (ONNX Transpose takes no negatives)
                patch = table[x["radar_patch_pillar"]].permute(0, 1, 2, 5, 3, 4)
                f_r = torch.relu(torch.einsum("...chw,ochw->...o", patch, enc.context.weight) + enc.context.bias)
            temporal.append(m.mstr_global(m.goa(feats, index, slot_valid, f_r), t, valid, score))
        current = x["current_global"]
        B = current.shape[0]
        H, W = m.fusion.grid.shape
        canvases = [scatter_rows(v[x["fusion_track"]], x["fusion_cell"], B * H * W).view(B, H, W, -1)
                    .permute(0, 3, 1, 2) for v in temporal]
        inputs = [*canvases, current] if m.fusion.current_input else canvases
        out = m.fusion.norm(m.fusion.conv(torch.cat(inputs, dim=1)))
        fused = torch.relu(current + out if m.fusion.residual else out)
        if m.fusion.scope == "tracks":  # the block only within the kernel's reach of a written cell (eval BN)
            written = scatter_rows(torch.ones_like(x["fusion_cell"], dtype=current.dtype)[:, None], x["fusion_cell"],
                                   B * H * W).view(B, 1, H, W)
            k = m.fusion.conv.kernel_size[0]
            reach = nn.functional.max_pool2d(written, k, stride=1, padding=k // 2) > 0
            fused = torch.where(reach, fused, current)
        pred = m.head(fused)
        return pred.cls_logits, pred.box_deltas, pred.dir_logits, *temporal

    @torch.no_grad()
    def reference(self, ex: Stage2Example) -> tuple[torch.Tensor, ...]:
        """The same outputs from the PyTorch model's own forward (and its ``temporal_features``)."""
        pred = self.model(ex.current_global, ex.traj, ex.crops, ex.radar)
        temporal = self.model.temporal_features(ex.traj, ex.crops, ex.radar)
        return pred.cls_logits, pred.box_deltas, pred.dir_logits, *temporal


# --------------------------------------------------------------------------------------------- examples
def example_calibration(cfg: Config) -> tuple[Calibration, tuple[int, int]]:
    """A pinhole camera at the radar looking along +x with the configured field of view and image size."""
    if cfg.data.image_size is None:
        raise ConfigError("data.image_size: must be set to export the camera branch (the graph's image size is "
                          "fixed at export time)")
    W, H = cfg.data.image_size
    f = (W / 2) / math.tan(math.radians(cfg.data.camera_hfov_deg) / 2)
    P2 = np.array([[f, 0.0, (W - 1) / 2, 0.0], [0.0, f, (H - 1) / 2, 0.0], [0.0, 0.0, 1.0, 0.0]])
    T = np.eye(4)
    T[:3, :3] = [[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]  # radar x fwd, y left, z up -> camera
    return Calibration(P2=P2, T_camera_radar=T, image_size=(W, H)), (W, H)


def stage1_example(cfg: Config, seed: int, batch_size: int, points_per_sample: int) -> Batch:
    """A synthetic batch of the configured shapes: points uniform in the range (normal non-geometric features),
    a noise image, the :func:`example_calibration` camera, no augmentation."""
    from m3det.data.pipeline import image_matrix_4x4

    g = torch.Generator().manual_seed(seed)
    calib, (W, H) = example_calibration(cfg)
    lo = torch.tensor(cfg.data.point_cloud_range[:3])
    hi = torch.tensor(cfg.data.point_cloud_range[3:])
    F = len(cfg.data.used_features)
    P = batch_size * points_per_sample
    pts = torch.randn(P, F, generator=g)
    pts[:, :3] = lo + (hi - lo) * torch.rand(P, 3, generator=g)
    T_ir = torch.from_numpy(image_matrix_4x4(calib.P2, calib.T_camera_radar)).float()
    meta = [SampleMeta(frame_id=str(b), clip="export", index=b, time=0.0, calib=calib, input_size=(W, H))
            for b in range(batch_size)]
    return Batch(points=pts, point_batch=torch.arange(batch_size).repeat_interleave(points_per_sample),
                 point_features=tuple(cfg.data.used_features), radar_aug=torch.eye(4).expand(batch_size, 4, 4).clone(),
                 meta=meta, images=torch.randn(batch_size, 1, RGB, H, W, generator=g),
                 T_image_radar=T_ir.expand(batch_size, 1, 4, 4).clone(),
                 img_aug=torch.eye(4).expand(batch_size, 1, 4, 4).clone())


def stage2_example(cfg: Config, model: SecondStage, seed: int, batch_size: int, trajectories: int,
                   points_per_frame: int) -> Stage2Example:
    """Random history maps, trajectories (padded steps and candidates, cells up to one outside the grid, boxes of
    the anchor sizes inside the range) and history radar points, cropped by ``model.crop``."""
    g = torch.Generator().manual_seed(seed)
    spec = model.spec
    C, H, W = spec.global_shape
    B, S, R = batch_size, EXAMPLE_SLOTS, trajectories
    n, M = cfg.model.stage2.num_frames, cfg.tracking.max_candidates
    fg = torch.relu(torch.randn(B, S, C, H, W, generator=g))
    fl = torch.relu(torch.randn(B, S, spec.local_channels, 2 * H, 2 * W, generator=g))

    def cells(*shape):
        return torch.stack([torch.randint(-1, H + 1, shape, generator=g), torch.randint(-1, W + 1, shape, generator=g)],
                           -1)

    x0, y0, z0, x1, y1, z1 = cfg.data.point_cloud_range
    sizes = torch.tensor([a.size for a in cfg.model.head.anchors])
    box = torch.zeros(R, 7)
    box[:, 0] = x0 + (x1 - x0) * torch.rand(R, generator=g)
    box[:, 1] = y0 + (y1 - y0) * torch.rand(R, generator=g)
    box[:, 3:6] = sizes[torch.randint(0, len(sizes), (R,), generator=g)]
    box[:, 6] = (torch.rand(R, generator=g) * 2 - 1) * math.pi
    period = cfg.data.frame_period_s
    traj = TrajectoryBatch(
        batch_index=torch.randint(0, B, (R,), generator=g), history_slot=torch.randint(0, S, (R, n), generator=g),
        ref_index=cells(R, n), ref_valid=torch.rand(R, n, generator=g) < EXAMPLE_STEP_PROB,
        cand_index=cells(R, n, M), cand_valid=torch.rand(R, n, M, generator=g) < EXAMPLE_CANDIDATE_PROB,
        time_offset=-period * torch.arange(n, dtype=torch.float32).expand(R, n).clone(),
        track_score=torch.rand(R, generator=g), current_index=spec.global_grid.clamped_cell_of(box[:, 0], box[:, 1]),
        current_box=box, step_score=torch.rand(R, n, generator=g)).check()
    radar = None
    if model.radar_encoder is not None:
        P = B * S * points_per_frame
        pts = torch.randn(P, len(cfg.data.used_features), generator=g)
        lo, hi = torch.tensor([x0, y0, z0]), torch.tensor([x1, y1, z1])
        pts[:, :3] = lo + (hi - lo) * torch.rand(P, 3, generator=g)
        radar = HistoryRadar(pts, torch.arange(B * S).repeat_interleave(points_per_frame), B, S,
                             tuple(cfg.data.used_features))
    return Stage2Example(current_global=fg[:, -1], traj=traj, crops=model.crop(traj, fg, fl), radar=radar)


# ------------------------------------------------------------------------------------------- write / run
def write_graph(graph: _Graph, feeds: dict[str, torch.Tensor], fmt: str, path: str | Path) -> Path:
    """Trace ``graph`` on ``feeds`` and write it atomically to ``path`` as ONNX or TorchScript."""
    path = Path(path)
    args = graph.ordered(feeds)
    graph.eval()
    with warnings.catch_warnings():
        # Tracer warnings flag Python-side shape checks (constant for a given config) and the legacy exporter's
        # deprecation notice; the check against PyTorch on inputs of other sizes is what validates the trace.
        warnings.simplefilter("ignore")
        if fmt == "torchscript":
            with torch.no_grad():
                traced = torch.jit.trace(graph, args, check_trace=False)
            with atomic_open(path, "wb") as fh:
                torch.jit.save(traced, fh)
        elif fmt == "onnx":
            require_onnx()
            buf = io.BytesIO()
            with torch.no_grad():
                torch.onnx.export(graph, args, buf, dynamo=False, input_names=graph.input_names,
                                  output_names=graph.output_names, opset_version=ONNX_OPSET,
                                  dynamic_axes={k: v for k, v in graph.dynamic.items()
                                                if k in graph.input_names or k in graph.output_names})
            atomic_write_bytes(path, buf.getvalue())
        else:
            raise ConfigError(f"--format {fmt}: expected one of {', '.join(FORMATS)}")
    return path


def run_exported(path: str | Path, fmt: str, graph: _Graph, feeds: dict[str, torch.Tensor]) -> list[np.ndarray]:
    """Outputs of the exported file on ``feeds`` (onnxruntime for ONNX, ``torch.jit.load`` for TorchScript)."""
    if fmt == "onnx":
        onnx, ort = require_onnx()
        onnx.checker.check_model(str(path))
        options = ort.SessionOptions()
        options.log_severity_level = ORT_ERRORS_ONLY  # not the shape-inference notes on dynamic scatter outputs
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        wanted = {i.name for i in session.get_inputs()}  # the exporter drops inputs only their shape was read of
        return session.run(graph.output_names, {k: v.cpu().numpy() for k, v in feeds.items() if k in wanted})
    module = torch.jit.load(str(path), map_location="cpu")
    with torch.no_grad():
        return [o.numpy() for o in module(*(t.cpu() for t in graph.ordered(feeds)))]


# ----------------------------------------------------------------------------------------------- driver
@dataclass
class ExportReport:
    """What :func:`export_stage` wrote and how close the exported outputs are to PyTorch's."""

    stage: str
    fmt: str
    path: Path
    inputs: dict[str, list]
    """Input name -> shape (dynamic dimensions by their symbol) of the traced example."""
    outputs: dict[str, list]
    max_abs_diff: dict[str, float] = field(default_factory=dict)
    """Output name -> largest ``|exported - PyTorch|`` over every checked example."""
    examples: int = 0
    tolerance: float = DEFAULT_TOLERANCE

    @property
    def ok(self) -> bool:
        return all(v <= self.tolerance for v in self.max_abs_diff.values())

    def as_dict(self) -> dict:
        return {"stage": self.stage, "format": self.fmt, "file": self.path.name, "inputs": self.inputs,
                "outputs": self.outputs, "checked_examples": self.examples, "tolerance": self.tolerance,
                "max_abs_diff": self.max_abs_diff, "ok": self.ok, "python_side": list(NOT_EXPORTED)}


def _shapes(graph: _Graph, tensors: dict[str, torch.Tensor]) -> dict[str, list]:
    return {k: [graph.dynamic.get(k, {}).get(d, s) for d, s in enumerate(v.shape)] for k, v in tensors.items()}


def build_graph(cfg: Config, stage: str, checkpoint: str | Path | None = None) -> _Graph:
    """The stage's network wrapped for export, in eval mode: from a checkpoint (restored strictly, as ``m3det eval``
    restores it; a stage-2 checkpoint holds stage 1 and stage 2, of which stage 2 is exported), or the seeded
    initialisation (``training.seed``)."""
    if stage not in STAGES:
        raise ConfigError(f"--stage {stage}: expected one of {', '.join(STAGES)}")
    if cfg.model.detector != "camera_radar":
        raise ConfigError(f"model.detector: {cfg.model.detector} is not exported; only camera_radar (the paper's "
                          "baseline) is: radar_only's graph would have no input that carries the batch size")
    if checkpoint is not None:
        from m3det.engine.restore import restore_model

        restored = restore_model(cfg, checkpoint, torch.device("cpu"), expect=stage)
        model = restored.model if stage == "stage1" else restored.model.stage2
    else:
        torch.manual_seed(cfg.training.seed)
        stage1 = build_detector(cfg)
        model = stage1 if stage == "stage1" else SecondStage.from_stage1(cfg, stage1)
    graph = Stage1Graph(model) if stage == "stage1" else Stage2Graph(model)
    return graph.eval()


def export_stage(cfg: Config, stage: str, fmt: str, out: str | Path, checkpoint: str | Path | None = None,
                 batches: Sequence[Batch] | None = None, tolerance: float = DEFAULT_TOLERANCE) -> ExportReport:
    """Export one stage, then check the file against the PyTorch model.

    Args:
        batches: stage 1 only: the batches to trace on (the first) and check on (all); default two synthetic
            batches of different sizes (:func:`stage1_example`).
    Returns:
        The report; ``report.ok`` is False when an output differs by more than ``tolerance``.
    """
    if fmt not in FORMATS:
        raise ConfigError(f"--format {fmt}: expected one of {', '.join(FORMATS)}")
    if fmt == "onnx":
        require_onnx()
    graph = build_graph(cfg, stage, checkpoint)
    if stage == "stage1":
        examples = list(batches) if batches else [stage1_example(cfg, seed, b, p) for seed, (b, p) in
                                                  enumerate(zip(EXAMPLE_BATCH, EXAMPLE_POINTS))]
    else:
        if batches:
            raise ConfigError("--data: real frames are used for stage 1 only; stage 2 is checked on synthetic "
                              "trajectories")
        examples = [stage2_example(cfg, graph.model, seed, b, r, p) for seed, (b, r, p) in
                    enumerate(zip(EXAMPLE_BATCH, EXAMPLE_TRAJECTORIES, EXAMPLE_POINTS))]
    feeds = [graph.inputs(ex) for ex in examples]
    path = write_graph(graph, feeds[0], fmt, out)
    refs = [graph.reference(ex) for ex in examples]
    report = ExportReport(stage, fmt, path, _shapes(graph, feeds[0]),
                          _shapes(graph, dict(zip(graph.output_names, refs[0]))), examples=len(examples),
                          tolerance=tolerance)
    for f, ref in zip(feeds, refs):
        got = run_exported(path, fmt, graph, f)
        for name, a, b in zip(graph.output_names, got, ref):
            if tuple(a.shape) != tuple(b.shape):
                raise RuntimeError(f"exported output {name} has shape {list(a.shape)}, PyTorch {list(b.shape)}")
            diff = float(np.abs(a.astype(np.float64) - b.cpu().double().numpy()).max()) if a.size else 0.0
            report.max_abs_diff[name] = max(report.max_abs_diff.get(name, 0.0), diff)
    return report
