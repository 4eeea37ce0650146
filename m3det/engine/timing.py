"""Named wall-clock sections of a streaming step (``m3det bench speed``'s per-part split).

``timer("tracker")`` is a context manager; :class:`PartTimer` adds each section's milliseconds to its name,
synchronising the device first so that asynchronous GPU work is charged to the section that queued it.
:data:`NO_TIMER` times nothing and costs nothing.
"""

from __future__ import annotations

import contextlib
import time
from collections import defaultdict
from typing import Iterator

import torch

__all__ = ["PartTimer", "NO_TIMER"]


class _NoTimer:
    @contextlib.contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        yield


NO_TIMER = _NoTimer()


class PartTimer:
    """Per-section milliseconds of one step: ``parts`` maps a name to its time (sections of one name add up)."""

    def __init__(self, device: torch.device):
        self.device = torch.device(device)
        self.parts: dict[str, float] = defaultdict(float)

    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    @contextlib.contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        self._sync()
        start = time.perf_counter()
        try:
            yield
        finally:
            self._sync()
            self.parts[name] += (time.perf_counter() - start) * 1000.0
