"""MSTR: trajectory-level multi-frame spatiotemporal reasoning (M3Detection §III-B.3).

Per trajectory, over its n steps (one attention sequence per trajectory, so objects never mix)::

    X = F_s + p_t                        p_t = TimeEncoding(time offset)      [R, n, C]
    F_S = mean over valid steps of (X + MHA(X, X, X, key_padding_mask = invalid steps))   -> [R, C]

(computed as mean(X) + W_o mean(heads) + b_o: :meth:`MSTR._mean_attention`).

The time encoding is a small MLP of the step's time offset in seconds (Linear 1 -> C, ReLU, Linear C -> C).
Invalid steps are neither attended to nor averaged; a trajectory without any valid step gives zeros. With
``use_mstr: false`` the module is the plain mean of the valid steps (no time encoding, no attention).
"""

from __future__ import annotations

import torch
from torch import nn

from m3det.errors import ConfigError

__all__ = ["TimeEncoding", "MSTR", "masked_mean"]


def masked_mean(x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """``[R, n, C]`` over the ``[R, n]`` valid steps -> ``[R, C]`` (zeros where none is valid)."""
    x = torch.where(valid[..., None], x, x.new_zeros(()))
    return x.sum(1) / valid.sum(1, keepdim=True).clamp(min=1).to(x.dtype)


class TimeEncoding(nn.Module):
    """``[R, n]`` seconds -> ``[R, n, C]``."""

    def __init__(self, channels: int):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(1, channels), nn.ReLU(inplace=True), nn.Linear(channels, channels))

    def forward(self, time_offset: torch.Tensor) -> torch.Tensor:
        return self.mlp(time_offset[..., None])


class MSTR(nn.Module):
    """``[R, n, C]`` per-step features -> ``[R, C]`` trajectory feature.

    Args:
        channels: C (C_g).
        heads: attention heads (divide C).
        attention: the paper's MSTR (True) or the plain masked mean (False).
    """

    def __init__(self, channels: int, heads: int, attention: bool = True):
        super().__init__()
        if attention and channels % heads:
            raise ConfigError(f"model.stage2.mstr_heads: {heads} does not divide C_g = {channels}")
        self.time = TimeEncoding(channels) if attention else None
        self.attention = nn.MultiheadAttention(channels, heads, batch_first=True) if attention else None

    def forward(self, features: torch.Tensor, time_offset: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """``features [R, n, C]``, ``time_offset [R, n]`` seconds, ``valid [R, n]`` bool -> ``[R, C]``."""
        zero = features.new_zeros(())
        x = torch.where(valid[..., None], features, zero)  # padded steps may hold anything
        if self.attention is None:
            return masked_mean(x, valid)
        if x.shape[0] == 0:
            return x.new_zeros(0, x.shape[-1])
        t = torch.where(valid, time_offset, time_offset.new_zeros(()))
        x = x + self.time(t).to(x.dtype)
        return masked_mean(x, valid) + self._mean_attention(x, valid)

    def _mean_attention(self, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """``[R, C]`` the mean over the valid steps of ``MHA(X, X, X)`` (keys: the valid steps), 0 where none is.

        The output projection is affine and the mean linear, so the mean is taken first: the mean attention
        weight of each key over the valid queries weighs its value once, and ``W_o`` projects one vector a
        trajectory instead of n (the module's weights and result; n times fewer products after the softmax).
        """
        a = self.attention
        R, n, C = x.shape
        h = a.num_heads
        d = C // h
        qkv = torch.nn.functional.linear(x, a.in_proj_weight, a.in_proj_bias)
        # the attention itself in at least float32 (as the fused kernel accumulates): half-precision products of
        # large features would overflow
        q, k, v = qkv.to(torch.promote_types(qkv.dtype, torch.float32)).view(R, n, 3, h, d).unbind(2)
        # n is a handful of frames: broadcast products beat a batched matmul of R * h tiny matrices
        scores = ((q * d**-0.5)[:, :, None] * k[:, None]).sum(-1)  # [R, n_query, n_key, h]
        # A trajectory without valid steps would mask every key (NaN): let it attend to all; its weight is 0 below.
        any_valid = valid.any(dim=1, keepdim=True)
        scores = scores.masked_fill((~valid & any_valid)[:, None, :, None], float("-inf"))
        w = valid.to(q.dtype) / valid.sum(1, keepdim=True).clamp(min=1).to(q.dtype)  # [R, n] query weights
        key_weight = (scores.softmax(2) * w[:, :, None, None]).sum(1)  # [R, n_key, h]
        heads = (key_weight[..., None] * v).sum(1).reshape(R, C).to(x.dtype)  # [R, h, d] -> [R, C]
        out = torch.nn.functional.linear(heads, a.out_proj.weight, a.out_proj.bias)
        return torch.where(any_valid, out, out.new_zeros(()))
