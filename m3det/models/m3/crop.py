"""Reading stage-1 maps along trajectories: the one crop path of stage 2 (streaming, evaluation and the cache).

History maps are ``[B, S, C, H, W]`` (S frame slots per sample). A trajectory step reads slot
``history_slot[r, i]`` of sample ``batch_index[r]``. Crops are exact cells (``I_BEV`` is an integer cell, so
"nearest" is the cell itself); a cell outside the map reads zeros, like zero padding.

LGA's window: F_G cell ``(r, c)`` spans F_L cells ``[2r, 2r + 2) x [2c, 2c + 2)`` (F_L is exactly twice as fine),
so its centre is the F_L corner point ``(2r + 1, 2c + 1)``; the ``2K x 2K`` window around it is F_L rows
``[2r + 1 - K, 2r + 1 + K)`` and the same for columns. K = 1 is the object's own F_G cell.
"""

from __future__ import annotations

import torch

from m3det.models.bev import GLOBAL_STRIDE
from m3det.structures import TrajectoryBatch, TrajectoryCrops

__all__ = ["gather_patches", "gather_cells", "conv_patches", "window_origin", "crop_trajectories"]


def gather_patches(maps: torch.Tensor, batch: torch.Tensor, slot: torch.Tensor, row0: torch.Tensor,
                   col0: torch.Tensor, size: int) -> torch.Tensor:
    """``size x size`` patches of ``[B, S, C, H, W]`` maps with top-left cell ``(row0, col0)``; zeros outside.

    ``batch``, ``slot``, ``row0``, ``col0`` are int64 tensors broadcastable to one shape ``[*]``; the result is
    ``[*, C, size, size]``.
    """
    B, S, C, H, W = maps.shape
    batch, slot, row0, col0 = torch.broadcast_tensors(batch, slot, row0, col0)
    offs = torch.arange(size, device=maps.device)
    rows = row0[..., None, None] + offs[:, None]  # [*, size, 1]
    cols = col0[..., None, None] + offs[None, :]  # [*, 1, size]
    inside = (rows >= 0) & (rows < H) & (cols >= 0) & (cols < W)  # [*, size, size]
    b = batch.clamp(0, B - 1)[..., None, None]
    s = slot.clamp(0, S - 1)[..., None, None]
    # Advanced indices separated by a slice: the broadcast index dims come first, the channel dim last.
    patch = maps[b, s, :, rows.clamp(0, H - 1), cols.clamp(0, W - 1)]  # [*, size, size, C]
    if patch.device.type != "cpu" or not bool(inside.all()):  # as conv_patches: skip the pass where all is inside
        patch = patch.masked_fill(~inside[..., None], 0)
    return patch.movedim(-1, -3)


def gather_cells(maps: torch.Tensor, batch: torch.Tensor, slot: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """Feature vectors of ``[B, S, C, H, W]`` maps at ``[*, 2]`` int64 cells ``(row, col)`` -> ``[*, C]``.

    ``batch`` and ``slot`` broadcast to ``index.shape[:-1]``; cells outside the map give zeros.
    """
    return gather_patches(maps, batch, slot, index[..., 0], index[..., 1], 1)[..., 0, 0]


def conv_patches(maps: torch.Tensor, batch: torch.Tensor, slot: torch.Tensor, row0: torch.Tensor,
                 col0: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """The ``k x k`` patches of :func:`gather_patches` contracted with ``weight [O, C, k, k]``: ``[*, O]``, i.e.
    ``sum_{c,i,j} weight[o, c, i, j] * maps[batch, slot, c, row0 + i, col0 + j]`` (zeros outside the map) — a
    convolution evaluated at a few cells.

    One index_select reads every tap of every query (tap-major, so the gathered ``[C * k * k, N]`` block is already
    in ``weight``'s layout) and one matmul does the contraction: no patch tensor with the channels innermost to
    reorder, no host sync.
    """
    B, S, C, H, W = maps.shape
    k = weight.shape[-1]
    batch, slot, row0, col0 = torch.broadcast_tensors(batch, slot, row0, col0)
    shape = batch.shape
    frame = (batch.clamp(0, B - 1) * S + slot.clamp(0, S - 1)).reshape(-1)  # [N]
    N = len(frame)
    offs = torch.arange(k, device=maps.device)
    rows = row0.reshape(1, 1, N) + offs[:, None, None]  # [k, 1, N]
    cols = col0.reshape(1, 1, N) + offs[None, :, None]  # [1, k, N]
    inside = ((rows >= 0) & (rows < H) & (cols >= 0) & (cols < W)).reshape(1, k * k, N)
    pos = (rows.clamp(0, H - 1) * W + cols.clamp(0, W - 1)).reshape(k * k, N)  # tap-major
    if B * S == 1:  # one plane: index its columns, nothing to materialise per channel
        gathered = maps.reshape(C, H * W).index_select(1, pos.reshape(-1))
    else:  # flat indexes into the whole [B * S * C * H * W] storage, channel by channel
        base = frame * (C * H * W) + pos  # [k * k, N]
        flat = base.reshape(1, k * k * N) + torch.arange(C, device=maps.device)[:, None] * (H * W)
        gathered = maps.reshape(-1).index_select(0, flat.reshape(-1))
    gathered = gathered.view(C, k * k, N)
    # zero padding (a clamped cell may hold inf): a pass over the whole block, skipped on a CPU when every tap is
    # inside the map (the usual case: the cells lie near objects, rarely at the border)
    if gathered.device.type != "cpu" or not bool(inside.all()):
        gathered = gathered.masked_fill(~inside, 0)
    out = (weight.reshape(weight.shape[0], C * k * k) @ gathered.reshape(C * k * k, N)).T  # [N, O]
    return out.reshape(*shape, weight.shape[0])


def window_origin(ref_index: torch.Tensor, half: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Top-left F_L cell of the ``2K x 2K`` window (``K = half``) centred on the F_G cells ``[*, 2]``."""
    centre = GLOBAL_STRIDE * ref_index + GLOBAL_STRIDE // 2
    return centre[..., 0] - half, centre[..., 1] - half


def crop_trajectories(traj: TrajectoryBatch, global_maps: torch.Tensor, local_maps: torch.Tensor | None,
                      crop_expansion: int, candidates: bool = True) -> TrajectoryCrops:
    """What stage 2 reads of the history maps along ``traj``.

    Args:
        global_maps: ``[B, S, C, H, W]`` F_G of the history frames.
        local_maps: ``[B, S, C_l, 2H, 2W]`` F_L of the same frames, or None (no LGA: no windows).
        crop_expansion: K of the ``2K x 2K`` F_L window.
        candidates: also crop F_G at the candidate proposals (GOA's multi-hypothesis mode).
    Returns:
        :class:`TrajectoryCrops` with ``ref_global [R, n, C]``, ``cand_global [R, n, M, C]`` (or None) and
        ``ref_window [R, n, C_l, 2K, 2K]`` (or None).
    """
    H, W = global_maps.shape[-2:]
    if local_maps is not None and tuple(local_maps.shape[-2:]) != (GLOBAL_STRIDE * H, GLOBAL_STRIDE * W):
        raise ValueError(f"F_L maps {tuple(local_maps.shape[-2:])} are not {GLOBAL_STRIDE}x the F_G maps {(H, W)}")
    b = traj.batch_index[:, None]  # [R, 1]
    s = traj.history_slot  # [R, n]
    ref_global = gather_cells(global_maps, b, s, traj.ref_index)
    cand_global = None
    if candidates:
        cand_global = gather_cells(global_maps, b[..., None], s[..., None], traj.cand_index)
    ref_window = None
    if local_maps is not None:
        r0, c0 = window_origin(traj.ref_index, crop_expansion)
        ref_window = gather_patches(local_maps, b, s, r0, c0, 2 * crop_expansion)
    return TrajectoryCrops(ref_global=ref_global, cand_global=cand_global, ref_window=ref_window)
