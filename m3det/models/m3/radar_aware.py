"""Stage 2's radar-aware encoder: F_r^g, aligned with F_G, from the history frames' radar points (GOA's guidance).

Stage 1's :class:`~m3det.models.radar.PillarEncoder` runs on F_G's grid (pillars as large as F_G cells) over the
configured point features (velocity and RCS among them), giving a ``[B, S, C_r, H, W]`` pillar map; a
``k x k`` convolution (bias, ReLU) lifts it to the C_g channels of F_G. GOA reads F_r^g at a few cells only, so
:meth:`RadarAwareEncoder.at_cells` evaluates the convolution at those cells (on gathered ``k x k`` patches)
instead of over the whole map; :meth:`RadarAwareEncoder.dense` gives the full map and the same values.
"""

from __future__ import annotations

import torch
from torch import nn

from m3det.config import RadarAwareConfig, RadarBranchConfig
from m3det.errors import ConfigError
from m3det.models.grid import BEVGrid
from m3det.models.m3.crop import conv_patches
from m3det.models.radar import PillarEncoder
from m3det.structures import HistoryRadar

__all__ = ["RadarAwareEncoder"]


class RadarAwareEncoder(nn.Module):
    """History radar points -> F_r^g ``[..., C_g]`` at requested F_G cells.

    Args:
        cfg: ``model.stage2.radar_encoder``.
        used_features: the columns of the points it receives (``data.used_features``).
        grid: F_G's grid.
        out_channels: C_g.
    """

    def __init__(self, cfg: RadarAwareConfig, used_features: list[str] | tuple[str, ...], grid: BEVGrid,
                 out_channels: int):
        super().__init__()
        self.used_features = tuple(used_features)
        features = tuple(cfg.features) if cfg.features is not None else self.used_features
        missing = [f for f in features if f not in self.used_features]
        if missing:
            raise ConfigError(f"model.stage2.radar_encoder.features: {missing} are not in data.used_features "
                              f"{list(self.used_features)}")
        self.register_buffer("columns", torch.tensor([self.used_features.index(f) for f in features]),
                             persistent=False)
        pillar_cfg = RadarBranchConfig(pillar_size=[grid.dx, grid.dy], max_points_per_pillar=cfg.max_points_per_pillar,
                                       pfn_channels=list(cfg.pfn_channels), use_cluster_offset=cfg.use_cluster_offset,
                                       use_pillar_offset=cfg.use_pillar_offset)
        try:
            self.pillars = PillarEncoder(pillar_cfg, features, grid)
        except ConfigError as err:  # name the stage-2 keys, not stage 1's
            raise ConfigError(str(err).replace("model.radar.", "model.stage2.radar_encoder.")
                              .replace("data.used_features", "model.stage2.radar_encoder.features")) from None
        self.kernel = cfg.context_kernel
        self.context = nn.Conv2d(self.pillars.out_channels, out_channels, self.kernel, padding=self.kernel // 2)
        self.out_channels = out_channels
        self.grid = grid

    def pillar_map(self, radar: HistoryRadar) -> torch.Tensor:
        """``[B, S, C_r, H, W]`` pillar features of every history frame (zeros where a cell has no point)."""
        if tuple(radar.point_features) != self.used_features:
            raise ValueError(f"history radar columns {radar.point_features} differ from data.used_features "
                             f"{self.used_features}")
        frames = radar.batch_size * radar.num_slots
        if self.training:  # one pass: the pillar net's BN takes its statistics over the batch's points
            canvas = self.pillars(radar.points[:, self.columns], radar.point_frame, frames)
        else:
            # frame by frame through frame_map, as streaming encodes each frame when it enters the memory bank:
            # the same bits either way (a batched matmul may round a row differently)
            canvas = radar.points.new_zeros(frames, self.pillars.out_channels, *self.grid.shape)
            for f in torch.unique(radar.point_frame).tolist():
                canvas[f] = self.frame_map(radar.points[radar.point_frame == f], radar.point_features)
        return canvas.view(radar.batch_size, radar.num_slots, *canvas.shape[1:])

    def frame_map(self, points: torch.Tensor, point_features: tuple[str, ...]) -> torch.Tensor:
        """``[C_r, H, W]`` the pillar map of one frame's ``[P, F]`` points: what :meth:`pillar_map` gives that
        frame's slot. Streaming computes it once, when the frame enters the memory bank (weights are frozen)."""
        if tuple(point_features) != self.used_features:
            raise ValueError(f"radar columns {tuple(point_features)} differ from data.used_features {self.used_features}")
        return self.pillars(points[:, self.columns], torch.zeros(len(points), dtype=torch.int64, device=points.device),
                            1)[0]

    def at_cells(self, pillar_map: torch.Tensor, batch: torch.Tensor, slot: torch.Tensor,
                 index: torch.Tensor) -> torch.Tensor:
        """F_r^g at ``[*, 2]`` int64 cells -> ``[*, C_g]``; ``batch`` / ``slot`` broadcast to ``index.shape[:-1]``.

        Equal to :meth:`dense` read at those cells (the convolution's zero padding = zeros outside the map).
        """
        half = self.kernel // 2
        out = conv_patches(pillar_map, batch, slot, index[..., 0] - half, index[..., 1] - half,
                           self.context.weight) + self.context.bias
        return torch.relu(out)

    def dense(self, radar: HistoryRadar) -> torch.Tensor:
        """The full F_r^g ``[B, S, C_g, H, W]`` (visualisation, tests)."""
        pm = self.pillar_map(radar)
        B, S = pm.shape[:2]
        out = torch.relu(self.context(pm.flatten(0, 1)))
        return out.view(B, S, *out.shape[1:])
