"""Trajectory assembly: the one path from (history of tracker records) to stage 2's :class:`TrajectoryBatch`.

Streaming and evaluation call it on the :class:`~m3det.tracking.memory_bank.MemoryBank`, stage-2 training on the
cache's stored records (:class:`~m3det.tracking.records.RecordHistory`); both hold the same
:class:`~m3det.tracking.records.FrameTracks`, so there is no train/test skew (DESIGN §1, invariant 2).

Rules (docs/TRACKING.md, "Memory bank and trajectory assembly"):

- **Trajectories** (R): the tracks of the current record (the history's last) that are matched now, plus, with
  ``tracking.include_missed``, those missed for at most ``tracking.max_age`` frames (reference: the Kalman
  prediction). Ascending track id.
- **Steps** (n = ``num_steps``) are in time order, oldest to current, right-aligned: step ``n - 1`` is the
  current frame, step ``n - 1 - j`` the frame ``j`` records back. Steps older than the history are invalid.
- **A step** of track k reads the record of its frame by track id. It is valid when the id is there and the
  track was matched in that frame, or (with ``include_missed``) coasted for at most ``max_age`` frames, and its
  reference cell is inside the grid (outside, the maps hold no feature of it); a track that did not exist yet
  (or was dropped) gives an invalid step. Its reference and candidates are that record's; ``history_slot`` is
  the frame's map slot.
- **Candidates**: the record's filled slots inside the grid (outside cells read no feature), the first
  ``tracking.max_candidates`` (they are sorted by detection score); when none is left the reference position is
  the one candidate.
- ``time_offset`` = frame time - current time (s); ``track_score`` / ``current_index`` / ``current_box`` are the
  current record's score, reference cell and ego-frame box. Masked indexes hold ``PAD_INDEX``; an invalid step
  keeps its frame's slot and time offset (slot 0 and 0 s before the history).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Sequence

import numpy as np
import torch

from m3det.structures import TrajectoryBatch
from m3det.tracking.records import FrameTracks, TrackHistory

__all__ = ["PAD_INDEX", "assemble_trajectories", "cat_trajectories"]

PAD_INDEX = -1
"""Cell index written where a step or candidate is masked (outside every grid: reads zero features)."""


def _usable(rec: FrameTracks, include_missed: bool, max_age: int) -> np.ndarray:
    """``[R]`` bool: the record's tracks whose position stage 2 uses."""
    return rec.matched | (include_missed & (rec.misses <= max_age))


def assemble_trajectories(history: TrackHistory, cfg, num_steps: int, batch_index: int = 0) -> TrajectoryBatch:
    """The trajectories of the current frame over the history (the rules are in the module docstring).

    Args:
        history: records oldest to current, their map slots and the maps' device.
        cfg: a :class:`~m3det.config.TrackingConfig` (``include_missed``, ``max_age``, ``max_candidates``).
        num_steps: n, ``model.stage2.num_frames``.
        batch_index: the sample the trajectories belong to in a batch of histories (see :func:`cat_trajectories`).
    Returns:
        A checked :class:`TrajectoryBatch` with M = ``cfg.max_candidates`` on ``history.device``;
        ``TrajectoryBatch.empty`` when the history is empty or no track qualifies.
    """
    n, M = int(num_steps), int(cfg.max_candidates)
    if n < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    records, slots, device = list(history.records), list(history.slots), history.device
    if len(slots) != len(records):
        raise ValueError(f"history has {len(slots)} slots for {len(records)} records")
    times = np.array([r.time for r in records])
    if np.any(np.diff(times) < 0):
        raise ValueError(f"history records are not in time order (oldest to current): {times.tolist()}")
    cur = records[-1] if records else None
    rows = np.zeros(0, dtype=np.int64) if cur is None else np.flatnonzero(_usable(cur, cfg.include_missed,
                                                                                    cfg.max_age))
    R = len(rows)
    if R == 0:
        empty = TrajectoryBatch.empty(n, M, device)
        return replace(empty, track_id=torch.zeros(0, dtype=torch.int64, device=device)).check()
    ids = cur.track_ids[rows]

    history_slot = np.zeros((R, n), dtype=np.int64)
    ref_index = np.full((R, n, 2), PAD_INDEX, dtype=np.int64)
    ref_valid = np.zeros((R, n), dtype=bool)
    cand_index = np.full((R, n, M, 2), PAD_INDEX, dtype=np.int64)
    cand_valid = np.zeros((R, n, M), dtype=bool)
    time_offset = np.zeros((R, n), dtype=np.float64)
    step_score = np.zeros((R, n), dtype=np.float64)
    first = len(records) - n  # record of step 0 (negative: steps before the history)
    for step in range(max(0, -first), n):
        k = first + step
        rec = records[k]
        history_slot[:, step] = slots[k]
        time_offset[:, step] = rec.time - cur.time
        if len(rec) == 0:
            continue
        order = np.argsort(rec.track_ids, kind="stable")
        pos = np.searchsorted(rec.track_ids, ids, sorter=order).clip(max=len(rec) - 1)
        pos = order[pos]
        found = rec.track_ids[pos] == ids
        valid = found & _usable(rec, cfg.include_missed, cfg.max_age)[pos] & rec.ref_in_grid[pos]
        m = min(M, rec.max_candidates)
        c_idx = rec.cand_index[pos, :m]  # [R, m, 2]
        c_ok = rec.cand_mask[pos, :m] & rec.cand_in_grid[pos, :m] & valid[:, None]
        ref_valid[:, step] = valid
        step_score[valid, step] = rec.scores[pos[valid]]
        ref_index[valid, step] = rec.ref_index[pos[valid]]
        cand_index[:, step, :m] = np.where(c_ok[..., None], c_idx, PAD_INDEX)
        cand_valid[:, step, :m] = c_ok
        # an empty candidate set: the reference position is the one candidate
        lone = valid & ~c_ok.any(axis=1)
        cand_index[lone, step, 0] = ref_index[lone, step]
        cand_valid[lone, step, 0] = True

    def t(a, dtype):
        return torch.as_tensor(a, dtype=dtype).to(device)

    return TrajectoryBatch(
        batch_index=t(np.full(R, batch_index), torch.int64),
        history_slot=t(history_slot, torch.int64),
        ref_index=t(ref_index, torch.int64),
        ref_valid=t(ref_valid, torch.bool),
        cand_index=t(cand_index, torch.int64),
        cand_valid=t(cand_valid, torch.bool),
        time_offset=t(time_offset, torch.float32),
        track_score=t(cur.scores[rows], torch.float32),
        current_index=t(cur.ref_index[rows], torch.int64),
        current_box=t(cur.boxes_ego[rows], torch.float32),
        track_id=t(ids, torch.int64),
        step_score=t(step_score, torch.float32),
    ).check()


def cat_trajectories(parts: Sequence[TrajectoryBatch]) -> TrajectoryBatch:
    """One batch from per-sample batches (each made with its own ``batch_index``), fields concatenated over R.

    All parts need the same n, M and device; ``track_id`` and ``step_score`` are kept only when every part has them.
    """
    if not parts:
        raise ValueError("cat_trajectories needs at least one part")
    shapes = {(p.num_steps, p.max_candidates) for p in parts}
    if len(shapes) != 1:
        raise ValueError(f"cannot concatenate trajectories with different (n, M): {sorted(shapes)}")
    out = {}
    for k in TrajectoryBatch._TENSORS:
        values = [getattr(p, k) for p in parts]
        if k in TrajectoryBatch._OPTIONAL and any(v is None for v in values):
            out[k] = None
        else:
            out[k] = torch.cat(values)
    return TrajectoryBatch(**out).check()
