"""An exponential moving average (EMA) of a model's weights (``training.ema_decay``).

The average covers every floating-point entry of the state dict (parameters and BatchNorm statistics) and copies
the others (BN's step counters). ``torch.lerp`` leaves an entry that equals the model's exactly as it is, so a
frozen stage 1 inside a stage-2 model stays bit-identical to its checkpoint. The decay ramps up as
``min(decay, (1 + k) / (10 + k))`` at update k, so the first updates do not keep the initial weights for long.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

__all__ = ["ModelEMA", "ema_decay_at"]


def ema_decay_at(decay: float, update: int) -> float:
    """The decay of the ``update``-th update (1-based)."""
    return min(decay, (1 + update) / (10 + update))


class ModelEMA:
    """An eval-mode copy of ``model`` whose weights follow the model's as an exponential moving average."""

    def __init__(self, model: nn.Module, decay: float):
        if not 0 < decay < 1:
            raise ValueError(f"EMA decay must be in (0, 1), got {decay}")
        self.decay = decay
        self.updates = 0
        self.module = copy.deepcopy(model).eval()
        self.module.requires_grad_(False)

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        self.updates += 1
        keep = ema_decay_at(self.decay, self.updates)
        own = self.module.state_dict()
        for name, value in model.state_dict().items():
            avg = own[name]
            if avg.is_floating_point():
                avg.lerp_(value.detach().to(avg.dtype), 1.0 - keep)
            else:
                avg.copy_(value)

    def state_dict(self) -> dict:
        return {"module": self.module.state_dict(), "updates": self.updates}

    def load_state_dict(self, state: dict) -> None:
        self.module.load_state_dict(state["module"])
        self.updates = int(state["updates"])
