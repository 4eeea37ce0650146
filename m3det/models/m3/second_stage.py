"""Stage 2 of M3Detection, composed as in the paper's figure::

    history crops (TrajectoryCrops) --+-- GOA (+ radar-aware F_r^g, PE, W_a) -- MSTR --> F_S^G [R, C_g] --+
    along the trajectories            +-- LGA (deformable attention on F_L) -- MSTR --> F_S^L [R, C_g] --+
    current F_G,t [B, C, H, W] ------------------------------------------------------------------------+
        -> reproject + concat + Conv-BN-ReLU (fusion.py) -> anchor head (stage 1's class and weights) -> P

The history enters as :class:`~m3det.structures.TrajectoryCrops`: cropped from the memory bank's maps by
:meth:`SecondStage.crop` (streaming, evaluation) or read from the stage-2 cache (training), the same tensors either
way. Stage 1 is never run on history frames here. Losses: the head's ``beta_1 L_loc + beta_2 L_cls + beta_3 L_dir``
(``model.head.loss_weights``: 2.0, 1.0, 0.2).
"""

from __future__ import annotations

import torch
from torch import nn

from m3det.config import Config
from m3det.models.anchor_head import AnchorHead, HeadPredictions
from m3det.models.baseline import BaselineSpec
from m3det.models.m3.crop import crop_trajectories
from m3det.models.m3.fusion import TemporalFusion
from m3det.models.m3.goa import GOA, candidate_features, candidate_set
from m3det.models.m3.lga import LGA
from m3det.models.m3.mstr import MSTR, mstr_group
from m3det.models.m3.radar_aware import RadarAwareEncoder
from m3det.structures import DetectionLosses, Detections, HistoryRadar, TrajectoryBatch, TrajectoryCrops

__all__ = ["SecondStage"]


class SecondStage(nn.Module):
    """The stage-2 model for a stage-1 detector described by ``spec``.

    Channels: C = F_G's (``spec.global_channels``), C_l = F_L's, C_g = ``model.stage2.global_channels`` or C.
    """

    def __init__(self, cfg: Config, spec: BaselineSpec):
        super().__init__()
        s2 = cfg.model.stage2
        self.cfg = s2
        self.spec = spec
        c, c_l = spec.global_channels, spec.local_channels
        c_g = s2.global_channels or c
        grid = spec.global_grid
        self.channels = c_g
        self.goa = self.radar_encoder = self.mstr_global = None
        self.lga = self.mstr_local = None
        if s2.use_goa:
            self.goa = GOA(c, c_g, grid.shape, s2.position_embedding, s2.radar_guidance)
            if s2.radar_guidance:
                self.radar_encoder = RadarAwareEncoder(s2.radar_encoder, cfg.data.used_features, grid, c_g)
            self.mstr_global = MSTR(c_g, s2.mstr_heads, s2.use_mstr, s2.step_score)
        if s2.use_lga:
            self.lga = LGA(c, c_l, c_g, s2.crop_expansion, s2.deformable_attention, s2.attention_heads,
                           s2.sampling_points)
            self.mstr_local = MSTR(c_g, s2.mstr_heads, s2.use_mstr, s2.step_score)
        branches = int(s2.use_lga) + int(s2.use_goa)
        self.fusion = TemporalFusion(c, [c_g] * branches, grid, s2.footprint_reprojection, s2.fusion_identity_init,
                                     s2.fusion_scope, s2.fusion_current)
        self.head = AnchorHead(c, cfg.model.head, grid)

    @classmethod
    def from_stage1(cls, cfg: Config, stage1: nn.Module) -> "SecondStage":
        """Build for ``stage1`` (a stage-1 detector) and start the head from its head's weights."""
        model = cls(cfg, stage1.spec)
        model.head.load_state_dict(stage1.head.state_dict())  # strict: the same class and shapes
        return model

    # ------------------------------------------------------------------------------------------ inputs
    def crop(self, traj: TrajectoryBatch, global_maps: torch.Tensor, local_maps: torch.Tensor | None
             ) -> TrajectoryCrops:
        """What this configuration reads of the history maps ``[B, S, C, H, W]`` / ``[B, S, C_l, 2H, 2W]``."""
        multi = self.goa is not None and self.cfg.multi_hypothesis
        return crop_trajectories(traj, global_maps, local_maps if self.lga is not None else None,
                                 self.cfg.crop_expansion, candidates=multi)

    # ----------------------------------------------------------------------------------------- forward
    def step_features(self, traj: TrajectoryBatch, crops: TrajectoryCrops, radar: HistoryRadar | None = None,
                      pillar_map: torch.Tensor | None = None) -> torch.Tensor:
        """The enabled branches' per-step aggregates ``[F_A^L, F_A^G]`` side by side: ``[R, n, K * C_g]`` (K
        branches, LGA first), zero at invalid steps. Each step reads only its own frame's crops, so a step's value
        does not depend on the other steps (streaming keeps it; :meth:`aggregate` combines them).

        Args:
            radar: the history frames' radar points (the radar-aware encoder's input), or
            pillar_map: their ``[B, S, C_r, H, W]`` pillar maps already computed (streaming keeps one per frame).
        """
        out = []
        if self.lga is not None:
            if crops.ref_window is None:
                raise ValueError("LGA needs TrajectoryCrops.ref_window (crop with the F_L maps)")
            out.append(self.lga(crops.ref_global, crops.ref_window, traj.ref_valid))  # [R, n, C_g]
        if self.goa is not None:
            multi = self.cfg.multi_hypothesis
            index, valid = candidate_set(traj, multi)  # [R, n, M', 2], [R, n, M']
            feats = candidate_features(crops, multi)
            f_r = None
            if self.radar_encoder is not None:
                if pillar_map is None and radar is None:
                    raise ValueError("GOA with radar guidance needs the history radar points")
                if pillar_map is None:
                    pillar_map = self.radar_encoder.pillar_map(radar)
                f_r = self.radar_encoder.at_cells(pillar_map, traj.batch_index[:, None, None],
                                                  traj.history_slot[:, :, None], index)
            out.append(self.goa(feats, index, valid, f_r))  # [R, n, C_g]
        return torch.cat(out, dim=-1)

    def aggregate(self, steps: torch.Tensor, traj: TrajectoryBatch) -> list[torch.Tensor]:
        """MSTR over the steps of :meth:`step_features`' ``[R, n, K * C_g]``: ``[F_S^L, F_S^G]``, each ``[R, C_g]``."""
        mstr = [m for m in (self.mstr_local, self.mstr_global) if m is not None]
        return mstr_group(mstr, steps.split(self.channels, dim=-1), traj.time_offset, traj.ref_valid,
                          traj.step_score if self.cfg.step_score else None)

    def temporal_features(self, traj: TrajectoryBatch, crops: TrajectoryCrops, radar: HistoryRadar | None = None,
                          pillar_map: torch.Tensor | None = None) -> list[torch.Tensor]:
        """``[F_S^L, F_S^G]`` (those of the enabled branches), each ``[R, C_g]``; arguments as
        :meth:`step_features`."""
        return self.aggregate(self.step_features(traj, crops, radar, pillar_map), traj)

    def forward(self, current_global: torch.Tensor, traj: TrajectoryBatch, crops: TrajectoryCrops | None,
                radar: HistoryRadar | None = None, base: HeadPredictions | None = None,
                pillar_map: torch.Tensor | None = None, steps: torch.Tensor | None = None) -> HeadPredictions:
        """``[B, C, H, W]`` F_G,t of the current frames, their trajectories and history crops -> head predictions.

        Args:
            base: this head's predictions on ``current_global`` itself (streaming with stage 1's head frozen: stage
                1's own). With ``fusion_scope: tracks`` the fused map is F_G,t outside the touched cells, so the
                head then re-runs only on those cells and ``base`` gives the rest (in eval mode without ``base``
                the head runs over F_G,t for it: the fused map is never materialised).
            pillar_map: as in :meth:`step_features`.
            steps: :meth:`step_features` of ``traj`` already at hand (streaming: each frame's kept in the memory
                bank), instead of ``crops``.
        """
        if steps is None:
            steps = self.step_features(traj, crops, radar, pillar_map)
        if self.fusion.scope == "tracks" and (base is not None or not self.training):  # sparse_inference's case too
            target, value = self.fused_cells(current_global, traj, steps=steps)
            if base is not None:
                return self.head.at_cells(value, target, base)
            # inference: the head over F_G,t, then over the fused cells in place (no fused copy of the map)
            return self.head.at_cells(value, target, self.head(current_global), in_place=True)
        return self.head(self.fusion(current_global, self.aggregate(steps, traj), traj))

    def sparse_inference(self, base: HeadPredictions | None) -> bool:
        """Whether :meth:`fused_cells` and :meth:`detect_cells` give :meth:`detect` of :meth:`forward` for a call
        with this ``base``: at inference with ``fusion_scope: tracks`` and no head predictions to reuse."""
        return self.fusion.scope == "tracks" and base is None and not self.training

    def fused_cells(self, current_global: torch.Tensor, traj: TrajectoryBatch, crops: TrajectoryCrops | None = None,
                    radar: HistoryRadar | None = None, pillar_map: torch.Tensor | None = None,
                    steps: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``fusion_scope: tracks``: the fused map where it differs from F_G,t, ``(target [Q], value [Q, C])``
        (:meth:`TemporalFusion.at_cells`); arguments as :meth:`forward`."""
        if self.fusion.scope != "tracks":
            raise ValueError("fused_cells needs model.stage2.fusion_scope: tracks")
        if steps is None:
            steps = self.step_features(traj, crops, radar, pillar_map)
        return self.fusion.at_cells(current_global, self.aggregate(steps, traj), traj)

    def loss(self, pred: HeadPredictions, gt_boxes: torch.Tensor, gt_labels: torch.Tensor,
             gt_valid: torch.Tensor) -> DetectionLosses:
        return self.head.loss(pred, gt_boxes, gt_labels, gt_valid)

    def detect(self, pred: HeadPredictions, score_threshold: float | None = None) -> Detections:
        """Stage 2's detections, decoded down to ``model.head.score_threshold`` (the evaluated set) by default.

        Stage 1 decodes down to the permissive ``tracker_score_threshold`` because the tracker reads its boxes;
        stage 2's boxes are the output and feed nothing. Greedy NMS keeps a box by looking only at higher-scoring
        boxes, so the boxes above ``score_threshold`` are the same either way, and NMS skips the many low ones.
        """
        return self.head.detect(pred, self._output_threshold(score_threshold))

    def _output_threshold(self, score_threshold: float | None) -> float:
        return self.head.cfg.score_threshold if score_threshold is None else score_threshold

    def detect_cells(self, current_global: torch.Tensor, cells: tuple[torch.Tensor, torch.Tensor],
                     score_threshold: float | None = None) -> Detections:
        """:meth:`detect` of :meth:`forward`'s inference predictions from F_G,t ``[B, C, H, W]`` and
        :meth:`fused_cells`: the head's box and direction outputs only where an anchor passes the threshold
        (:meth:`AnchorHead.detect_map`), the same detections up to float rounding."""
        return self.head.detect_map(current_global, self._output_threshold(score_threshold), cells)

    def parameter_counts(self) -> dict[str, int]:
        """Parameters per module (the enabled ones) and ``total``."""
        out = {}
        for name in ("radar_encoder", "goa", "lga", "mstr_global", "mstr_local", "fusion", "head"):
            mod = getattr(self, name)
            if mod is not None:
                out[name] = sum(p.numel() for p in mod.parameters())
        out["total"] = sum(p.numel() for p in self.parameters())
        return out
