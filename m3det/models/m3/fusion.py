"""Fusion (M3Detection §III-C.1): reproject the trajectory features onto the current BEV, concatenate, CBR.

``Reproject(F_S, I_BEV,t)`` writes each track's ``[C]`` feature into a zero ``[B, C, H, W]`` canvas on F_G's grid at
the cell of its current box centre (``current_index``) and, with ``footprint_reprojection`` (default), at every
cell whose centre lies inside the current box's BEV rectangle (edges included). A single cell would leave most
positive anchors of a large object (a car spans several F_G cells) without the temporal feature. Where tracks
share a cell the higher ``track_score`` wins (ties: the lower track index), so every cell holds one track's
feature, whole. Cells outside the grid are not written.

``F_BEV = ReLU(BN(Conv3x3(Concat(F_BEV,s^L, F_BEV,s^G, F_BEV,t^G))))`` keeps F_G's channel count, so the stage-1
anchor head (and its weights) applies. With ``fusion_identity_init`` the block is residual on the current map,
``ReLU(F_BEV,t^G + BN(Conv3x3(Concat(...))))`` with BN's scale starting at zero: F_G is non-negative (it leaves
a ReLU), so stage 2 starts exactly as stage 1 in training as in evaluation (an identity convolution followed by
BN does not: in training BN normalises F_G with the batch's statistics and the ReLU then halves it). The scale
gets a gradient at the first step and the temporal path from the second. ``current_input=False``
(``model.stage2.fusion_current``, residual only) drops F_BEV,t^G from the Concat: the block then adds
``BN(Conv3x3(Concat(F_BEV,s^L, F_BEV,s^G)))`` to F_G,t, a change made of trajectory features alone.

``scope="tracks"`` (``model.stage2.fusion_scope``) applies the block only at the cells within the convolution's
reach of a written cell (its 3x3 dilation, :func:`sparse_conv`'s targets) and keeps F_G,t elsewhere; BN then
normalises over those cells alone. Stage 2 can change the detections only near its trajectories, and its cost
follows the number of tracks rather than the map's size: :meth:`TemporalFusion.at_cells` returns just the
touched cells, which the head can read without the full map (second_stage.py).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from m3det.models.grid import BEVGrid
from m3det.models.m3.crop import conv_patches
from m3det.models.norm import BN_EPS, BN_MOMENTUM
from m3det.structures import TrajectoryBatch

__all__ = ["footprint_cells", "reprojection_cells", "reproject", "sparse_conv", "conv_at", "TemporalFusion",
           "FUSION_KERNEL"]

FUSION_KERNEL = 3
"""The CBR convolution's kernel (3x3, as BEVFusion's ConvFuser)."""


def footprint_cells(boxes: torch.Tensor, centre_index: torch.Tensor, grid: BEVGrid, footprint: bool
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The F_G cells each track writes.

    Args:
        boxes: ``[R, 7]`` current boxes (radar frame of the current frame).
        centre_index: ``[R, 2]`` int64 ``I_BEV,t``.
        footprint: also every cell whose centre is inside the box's BEV rectangle.
    Returns:
        ``(track [P], row [P], col [P])`` int64, each (track, cell) pair once, all inside the grid, sorted by track.
    """
    H, W = grid.shape
    device = centre_index.device
    tracks = torch.arange(boxes.shape[0], device=device)
    t_parts, r_parts, c_parts = [tracks], [centre_index[:, 0]], [centre_index[:, 1]]
    if footprint and boxes.shape[0] > 0:
        b = boxes.to(torch.float64)
        half = _footprint_half(b, grid)
        # Each track tests a window of cells around its centre cell, slid into the grid (it then still holds
        # every in-grid cell within `half` of the centre), so a large box costs at most the grid's cells.
        size_r, size_c = min(2 * half + 1, H), min(2 * half + 1, W)
        row0 = torch.floor((b[:, 1] - grid.y0) / grid.dy).long()
        col0 = torch.floor((b[:, 0] - grid.x0) / grid.dx).long()
        row0 = (row0 - half).clamp(0, H - size_r)
        col0 = (col0 - half).clamp(0, W - size_c)
        rows = (row0[:, None, None] + torch.arange(size_r, device=device)[None, :, None]).expand(-1, -1, size_c)
        cols = (col0[:, None, None] + torch.arange(size_c, device=device)[None, None, :]).expand(-1, size_r, -1)
        x = grid.x0 + (cols.to(torch.float64) + 0.5) * grid.dx - b[:, 0, None, None]
        y = grid.y0 + (rows.to(torch.float64) + 0.5) * grid.dy - b[:, 1, None, None]
        cos, sin = torch.cos(b[:, 6])[:, None, None], torch.sin(b[:, 6])[:, None, None]
        u = cos * x + sin * y  # along the box's length
        v = -sin * x + cos * y  # along its width
        inside = (u.abs() <= b[:, 3, None, None] / 2) & (v.abs() <= b[:, 4, None, None] / 2)
        tr = tracks[:, None, None].expand_as(rows)
        t_parts.append(tr[inside])
        r_parts.append(rows[inside])
        c_parts.append(cols[inside])
    track, row, col = torch.cat(t_parts), torch.cat(r_parts), torch.cat(c_parts)
    keep = (row >= 0) & (row < H) & (col >= 0) & (col < W)
    key = torch.unique(((track * H + row) * W + col)[keep])  # sorted: by track, then row, then col
    return key // (H * W), (key // W) % H, key % W


def _footprint_half(boxes: torch.Tensor, grid: BEVGrid) -> int:
    """Half the side, in cells, of a window around a centre cell that holds every cell of the ``[R, 7]`` float64
    boxes' BEV rectangles."""
    reach = 0.5 * torch.hypot(boxes[:, 3], boxes[:, 4]).max().item()  # farthest box point from its centre
    if not math.isfinite(reach):
        raise ValueError("TrajectoryBatch.current_box: box sizes must be finite")
    return int(math.ceil(reach / min(grid.dx, grid.dy))) + 1  # +1: the centre's own cell is not centred


def reprojection_cells(traj: TrajectoryBatch, grid: BEVGrid, batch_size: int, footprint: bool
                       ) -> tuple[torch.Tensor, torch.Tensor]:
    """The cells the tracks write and which track wins each: ``(cell [P], track [P])`` int64, ``cell`` the flat
    index ``(b * H + row) * W + col`` into ``[B, H, W]``, every cell once, ordered by track, row and column.
    On a CPU a compiled loop (cell_plans.py) gives the same integers as the torch formulation."""
    R = traj.num_trajectories
    # Priority R for the best track, down to 1: score descending, then track index ascending (stable sort).
    order = torch.sort(-traj.track_score.to(torch.float64), stable=True).indices
    priority = torch.empty(R, dtype=torch.int64, device=order.device)
    priority[order] = R - torch.arange(R, device=order.device)
    if traj.current_box.device.type == "cpu":
        return _reprojection_cells_compiled(traj, grid, batch_size, footprint, priority)
    return _reprojection_cells_torch(traj, grid, batch_size, footprint, priority)


def _reprojection_cells_compiled(traj: TrajectoryBatch, grid: BEVGrid, batch_size: int, footprint: bool,
                                 priority: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    from m3det.models.m3.cell_plans import footprint_plan_np  # numba: compiled at the first call

    _check_range(traj.batch_index, batch_size, "TrajectoryBatch.batch_index")
    b = traj.current_box.detach().to(torch.float64)
    half = _footprint_half(b, grid) if footprint and len(b) else 0
    cos, sin = torch.cos(b[:, 6]), torch.sin(b[:, 6])  # torch's, as footprint_cells uses them
    columns = (b[:, 0], b[:, 1], b[:, 3], b[:, 4], cos, sin, traj.current_index[:, 0], traj.current_index[:, 1],
               traj.batch_index, priority)
    cell, track = footprint_plan_np(*(v.contiguous().numpy() for v in columns), footprint, half, grid.shape,
                                    (grid.x0, grid.y0), (grid.dx, grid.dy), batch_size)
    return torch.from_numpy(cell), torch.from_numpy(track)


def _check_range(index: torch.Tensor, size: int, name: str) -> None:
    """Raise ValueError unless every value of ``index`` is in ``[0, size)``: the compiled plans check no bounds."""
    if len(index) and not (0 <= int(index.min()) and int(index.max()) < size):
        raise ValueError(f"{name}: expected values in [0, {size})")


def _reprojection_cells_torch(traj: TrajectoryBatch, grid: BEVGrid, batch_size: int, footprint: bool,
                              priority: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    H, W = grid.shape
    track, row, col = footprint_cells(traj.current_box, traj.current_index, grid, footprint)
    cell = (traj.batch_index[track] * H + row) * W + col
    best = torch.full((batch_size * H * W,), -1, dtype=torch.int64, device=cell.device)
    best = best.scatter_reduce(0, cell, priority[track], reduce="amax", include_self=True)
    win = priority[track] == best[cell]
    return cell[win], track[win]  # every cell once now: a write of them is deterministic


def reproject(values: list[torch.Tensor], traj: TrajectoryBatch, grid: BEVGrid, batch_size: int,
              footprint: bool) -> list[torch.Tensor]:
    """Write ``[R, C_k]`` track features onto ``[B, C_k, H, W]`` zero canvases (one per entry of ``values``)."""
    H, W = grid.shape
    cell, track = reprojection_cells(traj, grid, batch_size, footprint)
    out = []
    for v in values:
        canvas = v.new_zeros(batch_size * H * W, v.shape[-1])
        canvas[cell] = v[track]
        out.append(canvas.view(batch_size, H, W, -1).permute(0, 3, 1, 2))
    return out


class TemporalFusion(nn.Module):
    """Current F_G ``[B, C, H, W]`` + track features ``[R, C_k]`` -> fused ``[B, C, H, W]``.

    Args:
        current_channels: C of F_G,t.
        temporal_channels: C_k of each temporal branch, in concatenation order (local, then global).
        grid: F_G's grid.
        footprint: ``model.stage2.footprint_reprojection``.
        identity_init: ``model.stage2.fusion_identity_init``.
        scope: ``model.stage2.fusion_scope`` (``map`` or ``tracks``).
        current_input: ``model.stage2.fusion_current``: F_G,t is an input of the convolution (false: of the
            residual only, which ``identity_init`` must then give).
    """

    def __init__(self, current_channels: int, temporal_channels: list[int], grid: BEVGrid, footprint: bool,
                 identity_init: bool, scope: str = "map", current_input: bool = True):
        super().__init__()
        if scope not in ("map", "tracks"):
            raise ValueError(f"fusion scope must be map or tracks, got {scope!r}")
        if not (current_input or identity_init):
            raise ValueError("a fusion without F_G,t as a convolution input needs the residual (identity_init)")
        self.grid, self.footprint, self.scope = grid, footprint, scope
        self.temporal_channels = list(temporal_channels)
        self.current_input = current_input
        c_in = sum(temporal_channels) + (current_channels if current_input else 0)
        self.conv = nn.Conv2d(c_in, current_channels, FUSION_KERNEL, padding=FUSION_KERNEL // 2, bias=False)
        self.norm = nn.BatchNorm2d(current_channels, eps=BN_EPS, momentum=BN_MOMENTUM)
        self.residual = identity_init
        if identity_init:
            nn.init.zeros_(self.norm.weight)

    def forward(self, current: torch.Tensor, temporal: list[torch.Tensor], traj: TrajectoryBatch) -> torch.Tensor:
        if self.scope == "tracks":
            target, value = self.at_cells(current, temporal, traj)
            return scatter_cells(current, target, value)
        self._check(temporal)
        if self.training:
            canvases = reproject(temporal, traj, self.grid, current.shape[0], self.footprint)
            x = torch.cat([*canvases, current] if self.current_input else canvases, dim=1)
            out = self.norm(self.conv(x))
        else:
            out = self._conv_bn_sparse(current, temporal, traj)
        return torch.relu(current + out if self.residual else out)

    def _check(self, temporal: list[torch.Tensor]) -> None:
        if len(temporal) != len(self.temporal_channels):
            raise ValueError(f"fusion expects {len(self.temporal_channels)} temporal features, got {len(temporal)}")

    def at_cells(self, current: torch.Tensor, temporal: list[torch.Tensor], traj: TrajectoryBatch
                 ) -> tuple[torch.Tensor, torch.Tensor]:
        """``scope="tracks"``: the fused map where it differs from F_G,t.

        Returns:
            ``(target [Q], value [Q, C])``: the flat cells ``(b * H + row) * W + col`` within the kernel's reach of
            a reprojected track (ascending, distinct) and the block's output there; every other cell is F_G,t.
        """
        self._check(temporal)
        c_t = sum(self.temporal_channels)
        weight, bn = self.conv.weight, self.norm
        cell, track = reprojection_cells(traj, self.grid, current.shape[0], self.footprint)
        if len(cell) == 0:
            # no cell changes; the zero term keeps every parameter in the graph (DDP reduces all of them each step)
            zero = sum(p.sum() for p in self.parameters()) * 0.0
            return cell, current.new_zeros(0, current.shape[1]) + zero.to(current.dtype)
        target, value = self._temporal_share(temporal, cell, track, weight[:, :c_t], current)
        if self.current_input:
            value = value + conv_at(current, target, weight[:, c_t:].to(current.dtype))  # [Q, C]
        # BN over the Q touched cells (at least 4: a written cell and its in-grid neighbours)
        value = F.batch_norm(value, bn.running_mean, bn.running_var, bn.weight, bn.bias, self.training,
                             bn.momentum, bn.eps).to(current.dtype)
        here = cells_of(current, target)
        return target, torch.relu(here + value if self.residual else value)

    def _temporal_share(self, temporal: list[torch.Tensor], cell: torch.Tensor, track: torch.Tensor,
                        weight: torch.Tensor, current: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The convolution's share of the reprojected canvases: ``(target [Q], value [Q, C])``, zero elsewhere.
        The canvases hold track ``track[p]``'s ``[R, C_t]`` features at ``cell[p]``."""
        feats = torch.cat(temporal, dim=1).to(current.dtype)  # [R, C_t]
        return sparse_conv(feats, cell, weight.to(current.dtype), self.grid.shape, current.shape[0], rows=track)

    def _conv_bn_sparse(self, current: torch.Tensor, temporal: list[torch.Tensor], traj: TrajectoryBatch
                        ) -> torch.Tensor:
        """``self.norm(self.conv(...))`` of the concatenated canvases and F_G,t without building the canvases
        (inference: BN is then affine and folds into the convolution's weights and a bias).

        The convolution is linear in its input channels: the current map's share is a dense convolution with
        the current channels' weights, the canvases' share is non-zero only within the kernel's reach of the
        few written cells (:func:`sparse_conv`). Equal to the dense path up to float rounding.
        """
        c_t = sum(self.temporal_channels)
        bn = self.norm
        scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
        weight = self.conv.weight * scale[:, None, None, None]
        bias = bn.bias - bn.running_mean * scale
        if self.current_input:
            out = F.conv2d(current, weight[:, c_t:].to(current.dtype), bias.to(current.dtype),
                           padding=FUSION_KERNEL // 2).contiguous()
        else:  # the convolution of the zero canvases, BN's shift alone
            out = bias.to(current.dtype)[None, :, None, None].expand_as(current).contiguous()
        cell, track = reprojection_cells(traj, self.grid, current.shape[0], self.footprint)
        if len(cell) == 0 or c_t == 0:
            return out
        target, value = self._temporal_share(temporal, cell, track, weight[:, :c_t], out)
        flat = out.view(out.shape[0], out.shape[1], -1)  # [B, C, H * W]
        hw = self.grid.shape[0] * self.grid.shape[1]
        b, pos = target // hw, target % hw
        flat[b, :, pos] += value  # every target once: deterministic
        return out


def sparse_conv(feats: torch.Tensor, cell: torch.Tensor, weight: torch.Tensor, shape: tuple[int, int],
                batch_size: int, rows: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """A zero-padded, stride-1 cross-correlation of a map that is zero except at a few cells, at the output
    cells it reaches.

    Args:
        feats: ``[N, C_in]`` the input's values: cell ``cell[p]`` (distinct flat indexes
            ``(b * H + row) * W + col``, ``[P]``) holds ``feats[rows[p]]``.
        rows: ``[P]`` int64 (default: ``arange(P)``, N = P). Cells that share a row (a track's footprint) share
            its products.
        weight: ``[C_out, C_in, k, k]`` with k odd (``torch.nn.functional.conv2d``'s layout and padding k // 2).
        shape: (H, W).
    Returns:
        ``(target [Q], value [Q, C_out])``: the distinct flat output cells within the kernel's reach of ``cell``
        (ascending) and the convolution there; it is zero at every other cell.

    Each row of ``feats`` is multiplied by the k * k taps once (``[N, k * k, C_out]``) and every output cell sums
    the products of the taps that reach it, in tap order (deterministic): N * k * k products instead of the
    Q * k * k mostly zero input vectors a gather of the output cells' patches would multiply (Q is up to k * k
    times P).
    """
    k = weight.shape[-1]
    c_out, c_in = weight.shape[:2]
    if k % 2 == 0:
        raise ValueError(f"sparse_conv: the kernel must be odd, got {k}")
    if cell.device.type == "cpu":
        from m3det.models.m3.cell_plans import sparse_conv_plan_np  # numba: compiled at the first call

        _check_range(cell, batch_size * shape[0] * shape[1], "sparse_conv: cell")
        target, src = (torch.from_numpy(a) for a in sparse_conv_plan_np(
            cell.numpy(), (torch.arange(len(cell)) if rows is None else rows).numpy(), len(feats), shape,
            batch_size, k))
    else:
        target, src = _sparse_conv_plan_torch(cell, rows, len(feats), shape, batch_size, k)
    taps = feats @ weight.permute(1, 2, 3, 0).reshape(c_in, k * k * c_out)  # [N, k * k * C_out]
    taps = torch.cat([taps, taps.new_zeros(1, k * k * c_out)]).view((len(feats) + 1) * k * k, c_out)
    # output cell q sums the rows src[q, tap] * k * k + tap of the [N + 1, k * k] tap table (one bag per cell,
    # in tap order): no [Q, k * k, C_out] intermediate
    value = F.embedding_bag(src * (k * k) + torch.arange(k * k, device=cell.device), taps, mode="sum")  # [Q, C_out]
    return target, value


def _sparse_conv_plan_torch(cell: torch.Tensor, rows: torch.Tensor | None, num_rows: int, shape: tuple[int, int],
                            batch_size: int, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`sparse_conv`'s ``(target [Q], src [Q, k * k])``: the reached output cells (ascending) and the row of
    ``feats`` (``num_rows``: zero) each reads at each tap (cell_plans.py's compiled loop on a CPU)."""
    H, W = shape
    half = k // 2
    device = cell.device
    b, row, col = cell // (H * W), (cell // W) % H, cell % W
    offs = torch.arange(-half, half + 1, device=device)
    o_row = (row[:, None, None] + offs[None, :, None]).expand(-1, k, k)
    o_col = (col[:, None, None] + offs[None, None, :]).expand(-1, k, k)
    inside = (o_row >= 0) & (o_row < H) & (o_col >= 0) & (o_col < W)
    target = torch.unique(((b[:, None, None] * H + o_row) * W + o_col)[inside])  # [Q]
    # which row of feats (or the zero row N) each output cell reads at each kernel tap
    lookup = torch.full((batch_size * H * W,), num_rows, dtype=torch.int64, device=device)
    lookup[cell] = torch.arange(len(cell), device=device) if rows is None else rows
    tb, t_row, t_col = target // (H * W), (target // W) % H, target % W
    i_row = t_row[:, None, None] + offs[None, :, None]  # output (r, c) reads input (r + i - half, c + j - half)
    i_col = t_col[:, None, None] + offs[None, None, :]
    ok = (i_row >= 0) & (i_row < H) & (i_col >= 0) & (i_col < W)
    src = lookup[((tb[:, None, None] * H + i_row.clamp(0, H - 1)) * W + i_col.clamp(0, W - 1))]
    return target, torch.where(ok, src, torch.full_like(src, num_rows)).flatten(1)  # [Q, k * k]


def cells_of(x: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``[Q, C]`` the values of a ``[B, C, H, W]`` map at the flat cells ``target`` (``(b * H + row) * W + col``)."""
    _, _, H, W = x.shape
    return x.flatten(2)[target // (H * W), :, target % (H * W)]  # the targets are inside the map


def scatter_cells(x: torch.Tensor, target: torch.Tensor, value: torch.Tensor) -> torch.Tensor:
    """A copy of the ``[B, C, H, W]`` map ``x`` with ``[Q, C]`` ``value`` at the distinct flat cells ``target``."""
    B, C, H, W = x.shape
    out = x.clone(memory_format=torch.contiguous_format)
    out.view(B, C, H * W)[target // (H * W), :, target % (H * W)] = value.to(out.dtype)  # distinct cells
    return out


def conv_at(x: torch.Tensor, target: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """A zero-padded, stride-1 cross-correlation of the ``[B, C_in, H, W]`` map ``x`` evaluated only at the flat
    output cells ``target [Q]`` (``(b * H + row) * W + col``): ``[Q, C_out]``, equal to
    ``F.conv2d(x, weight, padding=k // 2)`` there up to float rounding (``weight``: ``[C_out, C_in, k, k]``, k odd).
    Reads the ``k x k`` taps in place (crop.py's :func:`conv_patches`; no padded copy of the map)."""
    _, _, H, W = x.shape
    half = weight.shape[-1] // 2
    return conv_patches(x[:, None], target // (H * W), torch.zeros_like(target), (target // W) % H - half,
                        target % W - half, weight)
