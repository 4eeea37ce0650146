"""Radar branch: pillar feature net over the configured point features, scattered to the BEV grid (pure torch).

Each point is described by its configured features (x y z RCS v_r_compensated time, normalised by the pipeline),
plus its offset from the mean of its pillar's points (cluster offset) and from the pillar's centre. A PFN layer
(Linear, BN, ReLU) runs on the points and a scatter-max pools each pillar; the pillar vectors fill a
``[B, C, rows, cols]`` canvas. No padding to ``[pillars, max_points]``: points are processed as a flat set, and
only the first ``max_points_per_pillar`` points of each pillar (in input order) are kept, as a voxeliser would.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from m3det.config import RadarBranchConfig
from m3det.errors import ConfigError
from m3det.models.grid import BEVGrid
from m3det.models.norm import BN_EPS, BN_MOMENTUM

__all__ = ["Pillars", "pillarize", "PFNLayer", "PillarEncoder"]


@dataclass
class Pillars:
    """Non-empty pillars of a batch and the points that feed them.

    Attributes:
        point_index: ``[P]`` rows of the batch's points kept (at most max_points per pillar).
        point_pillar: ``[P]`` pillar id of each kept point, in ``[0, K)``.
        coords: ``[K, 3]`` int64 (batch, row, col) of each pillar.
    """

    point_index: torch.Tensor
    point_pillar: torch.Tensor
    coords: torch.Tensor


def pillarize(xyz: torch.Tensor, point_batch: torch.Tensor, grid: BEVGrid, max_points: int) -> Pillars:
    """Group ``[N, 3]`` points (``[N]`` sample index) into the grid's pillars; points outside are dropped."""
    row, col = grid.cell_of(xyz[:, 0], xyz[:, 1])
    inside = grid.inside(row, col) & (xyz[:, 2] >= grid.z0) & (xyz[:, 2] < grid.z1)
    idx = torch.nonzero(inside, as_tuple=True)[0]
    key = (point_batch[idx] * grid.rows + row[idx]) * grid.cols + col[idx]
    order = torch.sort(key, stable=True).indices  # stable: points of a pillar stay in input order
    idx, key = idx[order], key[order]
    uniq, pillar, counts = torch.unique_consecutive(key, return_inverse=True, return_counts=True)
    first = torch.cumsum(counts, 0) - counts
    rank = torch.arange(len(key), device=key.device) - first[pillar]
    keep = rank < max_points
    cells = grid.rows * grid.cols
    coords = torch.stack([uniq // cells, (uniq % cells) // grid.cols, uniq % grid.cols], dim=1)
    return Pillars(point_index=idx[keep], point_pillar=pillar[keep], coords=coords)


def _scatter_mean(values: torch.Tensor, group: torch.Tensor, n: int) -> torch.Tensor:
    total = values.new_zeros(n, values.shape[1]).index_add_(0, group, values)
    count = values.new_zeros(n).index_add_(0, group, torch.ones_like(group, dtype=values.dtype))
    return total / count.clamp(min=1)[:, None]


def _scatter_max(values: torch.Tensor, group: torch.Tensor, n: int) -> torch.Tensor:
    out = values.new_full((n, values.shape[1]), float("-inf"))
    return out.scatter_reduce(0, group[:, None].expand_as(values), values, reduce="amax", include_self=True)


class PFNLayer(nn.Module):
    """Linear (no bias) -> BN -> ReLU per point, then max per pillar. A non-last layer concatenates the pillar
    maximum back onto each point (``out = 2 x half``), as PointPillars' stacked PFN does."""

    def __init__(self, in_channels: int, out_channels: int, last: bool):
        super().__init__()
        self.last = last
        width = out_channels if last else out_channels // 2
        self.linear = nn.Linear(in_channels, width, bias=False)
        self.norm = nn.BatchNorm1d(width, eps=BN_EPS, momentum=BN_MOMENTUM)

    def forward(self, x: torch.Tensor, group: torch.Tensor, n: int) -> torch.Tensor:
        """``[P, C_in]`` point features -> ``[n, C]`` (last) or ``[P, C]`` point features."""
        x = self.linear(x)
        if self.training and x.shape[0] < 2:
            # BatchNorm cannot take batch statistics of one point; use the running ones for this batch.
            bn = self.norm
            x = torch.nn.functional.batch_norm(x, bn.running_mean, bn.running_var, bn.weight, bn.bias, False, 0.0,
                                               bn.eps)
        else:
            x = self.norm(x)
        x = torch.relu(x)
        pooled = _scatter_max(x, group, n)
        if self.last:
            return pooled
        return torch.cat([x, pooled[group]], dim=1)


class PillarEncoder(nn.Module):
    """Radar points -> ``[B, C_r, rows, cols]`` pillar BEV map on ``grid`` (F_L's grid)."""

    def __init__(self, cfg: RadarBranchConfig, point_features: list[str] | tuple[str, ...], grid: BEVGrid):
        super().__init__()
        self.cfg = cfg
        self.grid = grid
        self.point_features = tuple(point_features)
        missing = [f for f in ("x", "y", "z") if f not in self.point_features]
        if missing:
            raise ConfigError(f"data.used_features: the pillar encoder needs x, y and z (missing {missing})")
        self.xyz_cols = [self.point_features.index(f) for f in ("x", "y", "z")]
        if not cfg.pfn_channels:
            raise ConfigError("model.radar.pfn_channels: needs at least one layer")
        for i, c in enumerate(cfg.pfn_channels[:-1]):
            if c % 2:
                raise ConfigError(f"model.radar.pfn_channels.{i}: a non-last PFN layer needs an even width")
        c_in = len(self.point_features) + 3 * int(cfg.use_cluster_offset) + 3 * int(cfg.use_pillar_offset)
        layers = []
        for i, c in enumerate(cfg.pfn_channels):
            layers.append(PFNLayer(c_in, c, last=i == len(cfg.pfn_channels) - 1))
            c_in = c
        self.layers = nn.ModuleList(layers)
        self.out_channels = cfg.pfn_channels[-1]
        self.in_point_channels = layers[0].linear.in_features

    def forward(self, points: torch.Tensor, point_batch: torch.Tensor, batch_size: int) -> torch.Tensor:
        """``[N, F]`` points (columns ``point_features``), ``[N]`` sample index -> ``[B, C_r, rows, cols]``."""
        g = self.grid
        xyz = points[:, self.xyz_cols]
        pil = pillarize(xyz, point_batch, g, self.cfg.max_points_per_pillar)
        K = len(pil.coords)
        feats = [points[pil.point_index]]
        pxyz = xyz[pil.point_index]
        if self.cfg.use_cluster_offset:
            feats.append(pxyz - _scatter_mean(pxyz, pil.point_pillar, K)[pil.point_pillar])
        if self.cfg.use_pillar_offset:
            c = pil.coords[pil.point_pillar].to(points.dtype)
            centre = torch.stack([g.x0 + (c[:, 2] + 0.5) * g.dx, g.y0 + (c[:, 1] + 0.5) * g.dy,
                                  torch.full_like(c[:, 0], (g.z0 + g.z1) / 2)], dim=1)
            feats.append(pxyz - centre)
        x = torch.cat(feats, dim=1)
        for layer in self.layers:
            x = layer(x, pil.point_pillar, K)
        # written in place as [B, C, rows, cols] (the advanced indices around the slice take x's [K, C] rows):
        # no channels-last canvas to permute and copy afterwards
        canvas = points.new_zeros(batch_size, self.out_channels, g.rows, g.cols)
        canvas[pil.coords[:, 0], :, pil.coords[:, 1], pil.coords[:, 2]] = x.to(canvas.dtype)
        return canvas
