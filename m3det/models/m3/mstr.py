"""MSTR: trajectory-level multi-frame spatiotemporal reasoning (M3Detection §III-B.3).

Per trajectory, over its n steps (one attention sequence per trajectory, so objects never mix)::

    X = F_s + p_t                        p_t = TimeEncoding(time offset)      [R, n, C]
    F_S = mean over valid steps of (X + MHA(X, X, X, key_padding_mask = invalid steps))   -> [R, C]

(computed as mean(X) + W_o mean(heads) + b_o: :func:`_mean_attention`).

The time encoding is a small MLP of the step's time offset in seconds (Linear 1 -> C, ReLU, Linear C -> C).
With ``model.stage2.step_score`` it also reads the track's score in the step's frame
(``TrajectoryBatch.step_score``: the matched detection's score, near 0 where the track coasted), Linear 2 -> C:
whether, and how surely, stage 1 saw the object in each frame, which the crops carry only implicitly. Invalid
steps are neither attended to nor averaged; a trajectory without any valid step gives zeros. With
``use_mstr: false`` the module is the plain mean of the valid steps (no time encoding, no attention).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from m3det.errors import ConfigError

__all__ = ["TimeEncoding", "MSTR", "masked_mean", "mstr_group", "require_step_score"]


def require_step_score(step_score: torch.Tensor | None) -> torch.Tensor:
    """``step_score`` itself; ValueError when a configuration that reads it (``model.stage2.step_score``) lacks it."""
    if step_score is None:
        raise ValueError("MSTR with model.stage2.step_score needs TrajectoryBatch.step_score")
    return step_score


def masked_mean(x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """``[R, n, C]`` over the ``[R, n]`` valid steps -> ``[R, C]`` (zeros where none is valid)."""
    x = torch.where(valid[..., None], x, x.new_zeros(()))
    return x.sum(1) / valid.sum(1, keepdim=True).clamp(min=1).to(x.dtype)


class TimeEncoding(nn.Module):
    """``[R, n]`` seconds (and, with ``step_score``, ``[R, n]`` step scores) -> ``[R, n, C]``."""

    def __init__(self, channels: int, step_score: bool = False):
        super().__init__()
        self.step_score = step_score
        self.mlp = nn.Sequential(nn.Linear(2 if step_score else 1, channels), nn.ReLU(inplace=True),
                                 nn.Linear(channels, channels))

    def forward(self, time_offset: torch.Tensor, step_score: torch.Tensor | None = None) -> torch.Tensor:
        if not self.step_score:
            return self.mlp(time_offset[..., None])
        return self.mlp(torch.stack([time_offset, require_step_score(step_score).to(time_offset.dtype)], -1))


class MSTR(nn.Module):
    """``[R, n, C]`` per-step features -> ``[R, C]`` trajectory feature.

    Args:
        channels: C (C_g).
        heads: attention heads (divide C).
        attention: the paper's MSTR (True) or the plain masked mean (False).
        step_score: the time encoding also reads each step's track score (``model.stage2.step_score``).
    """

    def __init__(self, channels: int, heads: int, attention: bool = True, step_score: bool = False):
        super().__init__()
        if attention and channels % heads:
            raise ConfigError(f"model.stage2.mstr_heads: {heads} does not divide C_g = {channels}")
        self.time = TimeEncoding(channels, step_score) if attention else None
        self.attention = nn.MultiheadAttention(channels, heads, batch_first=True) if attention else None

    def forward(self, features: torch.Tensor, time_offset: torch.Tensor, valid: torch.Tensor,
                step_score: torch.Tensor | None = None) -> torch.Tensor:
        """``features [R, n, C]``, ``time_offset [R, n]`` seconds, ``valid [R, n]`` bool (``step_score [R, n]``)
        -> ``[R, C]``."""
        return mstr_group([self], [features], time_offset, valid, step_score)[0]


def mstr_group(modules: Sequence[MSTR], features: Sequence[torch.Tensor], time_offset: torch.Tensor,
               valid: torch.Tensor, step_score: torch.Tensor | None = None) -> list[torch.Tensor]:
    """``[m(x, time_offset, valid) for m, x in zip(modules, features)]`` for MSTRs of one trajectory batch (stage
    2's local and global branches): those with attention run as one group, each operation batched over the G
    modules' stacked weights (``[G, R, n, C]``; one operation where there were G, the same formula: the results
    differ from separate calls by float rounding).

    Args:
        features: G tensors ``[R, n, C]``; ``time_offset [R, n]`` seconds; ``valid [R, n]`` bool; ``step_score``
            ``[R, n]`` (read by time encodings made with ``step_score``).
    """
    out: list[torch.Tensor | None] = [None] * len(modules)
    group = [i for i, m in enumerate(modules) if m.attention is not None]
    for i, (m, x) in enumerate(zip(modules, features)):
        if m.attention is None:
            out[i] = masked_mean(x, valid)
    shapes = {(modules[i].attention.num_heads, features[i].shape[-1]) for i in group}
    for part in ([group] if len(shapes) == 1 else [[i] for i in group]):  # one group needs one shape
        x = torch.stack([features[i] for i in part])  # [G, R, n, C]
        for i, y in zip(part, _attend([modules[i] for i in part], x, time_offset, valid, step_score)):
            out[i] = y
    return out  # type: ignore[return-value]


def _stacked(tensors: Sequence[torch.Tensor], transpose: bool = False) -> torch.Tensor:
    return torch.stack([t.T if transpose else t for t in tensors])


def _attend(modules: Sequence[MSTR], x: torch.Tensor, time_offset: torch.Tensor, valid: torch.Tensor,
            step_score: torch.Tensor | None) -> list[torch.Tensor]:
    """The attention MSTRs over ``x [G, R, n, C]`` (module g reads ``x[g]``) -> G tensors ``[R, C]``."""
    G, R, n, C = x.shape
    if R == 0:
        return [x.new_zeros(0, C) for _ in range(G)]
    x = torch.where(valid[..., None], x, x.new_zeros(()))  # padded steps may hold anything
    t = torch.where(valid, time_offset, time_offset.new_zeros(()))
    if step_score is not None:
        step_score = torch.where(valid, step_score, step_score.new_zeros(()))
    enc = torch.stack([m.time(t, step_score) for m in modules])  # [G, R, n, C] each module's own time encoding
    x = x + enc.to(x.dtype)
    mean = masked_mean(x.reshape(G * R, n, C), valid.repeat(G, 1))  # [G * R, C]
    return list((mean + _mean_attention(modules, x, valid)).view(G, R, C).unbind(0))


def _mean_attention(modules: Sequence[MSTR], x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """``[G * R, C]`` the mean over the valid steps of each module's ``MHA(X, X, X)`` on ``x [G, R, n, C]``
    (keys: the valid steps), 0 where none is.

    The output projection is affine and the mean linear, so the mean is taken first: the mean attention
    weight of each key over the valid queries weighs its value once, and ``W_o`` projects one vector a
    trajectory instead of n (the module's weights and result; n times fewer products after the softmax).
    """
    attn = [m.attention for m in modules]
    G, R, n, C = x.shape
    h = attn[0].num_heads
    d = C // h
    qkv = torch.baddbmm(_stacked([a.in_proj_bias for a in attn])[:, None].to(x.dtype), x.reshape(G, R * n, C),
                        _stacked([a.in_proj_weight for a in attn], transpose=True).to(x.dtype))
    # the attention itself in at least float32 (as the fused kernel accumulates): half-precision products of
    # large features would overflow
    q, k, v = qkv.to(torch.promote_types(qkv.dtype, torch.float32)).view(G * R, n, 3, h, d).unbind(2)
    valid = valid.repeat(G, 1)  # [G * R, n]
    # n is a handful of frames: broadcast products beat a batched matmul of R * h tiny matrices
    scores = ((q * d**-0.5)[:, :, None] * k[:, None]).sum(-1)  # [G * R, n_query, n_key, h]
    # A trajectory without valid steps would mask every key (NaN): let it attend to all; its weight is 0 below.
    any_valid = valid.any(dim=1, keepdim=True)
    scores = scores.masked_fill((~valid & any_valid)[:, None, :, None], float("-inf"))
    w = valid.to(q.dtype) / valid.sum(1, keepdim=True).clamp(min=1).to(q.dtype)  # [G * R, n] query weights
    key_weight = (scores.softmax(2) * w[:, :, None, None]).sum(1)  # [G * R, n_key, h]
    heads = (key_weight[..., None] * v).sum(1).reshape(G, R, C).to(x.dtype)  # [G, R, h, d] -> [G, R, C]
    out = torch.baddbmm(_stacked([a.out_proj.bias for a in attn])[:, None].to(x.dtype), heads,
                        _stacked([a.out_proj.weight for a in attn], transpose=True).to(x.dtype))
    return torch.where(any_valid, out.reshape(G * R, C), out.new_zeros(()))
