"""Stage 1: the single-frame detectors, composed as in the paper's figure.

``camera_radar`` (BEVFusion-style, :class:`BaselineDetector`)::

    camera: image backbone -> LSS lift -> BEV pool --+
    radar:  pillar encoder -> scatter to BEV --------+-> ConvFuser -> F_L -> SECOND+FPN -> F_G -> anchor head -> P

``radar_only`` (PointPillars, :class:`PointPillarsDetector`): the pillar map itself is F_L.

Both return the same :class:`~m3det.structures.BaselineOutput` (F_L ``[B, C_l, 2H, 2W]``, F_G ``[B, C_g, H, W]``,
detections with I_BEV on F_G's grid, losses when the batch has targets), and describe their feature maps in a
:class:`BaselineSpec`, so stage 2 can be built for either without knowing which.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from m3det.config import Config
from m3det.errors import ConfigError
from m3det.models.anchor_head import AnchorHead
from m3det.models.bev import GLOBAL_STRIDE, ConvFuser, SecondFPN, check_bev_config
from m3det.models.camera import CameraBEVEncoder
from m3det.models.grid import BEVGrid
from m3det.models.radar import PillarEncoder
from m3det.structures import BaselineOutput, Batch

__all__ = ["BaselineSpec", "BaselineDetector", "PointPillarsDetector", "build_detector"]


@dataclass(frozen=True)
class BaselineSpec:
    """Shapes a consumer of stage 1 needs: channels and grids of F_L and F_G (F_G exactly 2x coarser)."""

    local_channels: int
    global_channels: int
    local_grid: BEVGrid
    global_grid: BEVGrid
    num_classes: int

    @property
    def local_shape(self) -> tuple[int, int, int]:
        """(C_l, rows, cols) of F_L."""
        return (self.local_channels, *self.local_grid.shape)

    @property
    def global_shape(self) -> tuple[int, int, int]:
        """(C_g, rows, cols) of F_G."""
        return (self.global_channels, *self.global_grid.shape)


class _StageOne(nn.Module):
    """Shared tail: F_L -> SECOND+FPN -> F_G -> anchor head. Subclasses define ``local_features(batch) -> F_L``."""

    def __init__(self, cfg: Config):
        super().__init__()
        m = cfg.model
        self.point_features = tuple(cfg.data.used_features)
        self.local_grid = BEVGrid.from_range(cfg.data.point_cloud_range, m.radar.pillar_size)
        check_bev_config(m.bev, self.local_grid.shape)
        self.global_grid = self.local_grid.coarsen(GLOBAL_STRIDE)

    def _build_tail(self, cfg: Config, local_channels: int) -> None:
        self.backbone = SecondFPN(cfg.model.bev, local_channels)
        self.head = AnchorHead(self.backbone.out_channels, cfg.model.head, self.global_grid)
        self.spec = BaselineSpec(local_channels, self.backbone.out_channels, self.local_grid, self.global_grid,
                                 self.head.num_classes)

    def forward(self, batch: Batch, decode: bool = True, score_threshold: float | None = None) -> BaselineOutput:
        """Run stage 1 on a batch; ``decode=False`` skips post-processing (training steps). Detections go down to
        ``score_threshold``, by default ``model.head.tracker_score_threshold`` (the tracker reads them)."""
        if tuple(batch.point_features) != self.point_features:
            raise ValueError(f"batch point features {batch.point_features} differ from data.used_features "
                             f"{self.point_features}")
        local_bev = self.local_features(batch)
        global_bev = self.backbone(local_bev)
        pred = self.head(global_bev)
        losses = None
        if batch.has_targets:
            losses = self.head.loss(pred, batch.gt_boxes, batch.gt_labels, batch.gt_valid)
        detections = self.head.detect(pred, score_threshold) if decode else None
        return BaselineOutput(local_bev=local_bev, global_bev=global_bev, detections=detections, losses=losses,
                              predictions=pred)


class BaselineDetector(_StageOne):
    """Camera + 4D radar, BEVFusion-style (M3Detection's baseline)."""

    def __init__(self, cfg: Config):
        super().__init__(cfg)
        m = cfg.model
        if not m.camera.enabled:
            raise ConfigError("model.camera.enabled: is false, but model.detector is camera_radar "
                              "(use model.detector: radar_only for a radar-only model)")
        self.encoders = nn.ModuleDict({
            "camera": CameraBEVEncoder(m.camera, self.point_features, self.local_grid),
            "radar": PillarEncoder(m.radar, self.point_features, self.local_grid),
        })
        self.fuser = ConvFuser([self.encoders["camera"].out_channels, self.encoders["radar"].out_channels],
                               m.bev.local_channels)
        self._build_tail(cfg, self.fuser.out_channels)

    def local_features(self, batch: Batch) -> torch.Tensor:
        camera_bev = self.encoders["camera"](batch)
        radar_bev = self.encoders["radar"](batch.points, batch.point_batch, batch.batch_size)
        return self.fuser([camera_bev, radar_bev])


class PointPillarsDetector(_StageOne):
    """Radar only (PointPillars): F_L is the pillar map (C_l = the last ``model.radar.pfn_channels``)."""

    def __init__(self, cfg: Config):
        super().__init__(cfg)
        self.encoders = nn.ModuleDict({"radar": PillarEncoder(cfg.model.radar, self.point_features, self.local_grid)})
        self._build_tail(cfg, self.encoders["radar"].out_channels)

    def local_features(self, batch: Batch) -> torch.Tensor:
        return self.encoders["radar"](batch.points, batch.point_batch, batch.batch_size)


def build_detector(cfg: Config) -> _StageOne:
    """The stage-1 detector named by ``model.detector``."""
    if cfg.model.detector == "camera_radar":
        return BaselineDetector(cfg)
    return PointPillarsDetector(cfg)
