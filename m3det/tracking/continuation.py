"""Track continuation (``tracking.continuation``): the predictions of coasting tracks as extra output boxes.

A detector loses an object for a few frames (the synthetic radar hides objects for runs of frames; real radars
fade the same way), while the tracker carries the object's track on its Kalman prediction (``tracking.max_age``
frames). :func:`continuation` picks, from one frame's tracker output, the coasting tracks that were established
(``min_hits`` matches, mean matched score ``min_track_score``) and that no output box of their class is near
(``clear_distance``), and scores each from its own past: ``track_score * score_decay ** misses``. The stream
(:class:`~m3det.engine.stream.M3Detector`) appends them to stage 2's detections; ``m3det track --continuation``
appends them to any detector's files, the tracker-only baseline beside it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Continued", "continuation"]


@dataclass(frozen=True)
class Continued:
    """The continued tracks of a frame: rows of the tracker output, their boxes (its ``boxes_ego``), class ids and
    scores. ``rows``: ``[K]`` int64; ``boxes``: ``[K, 7]``; ``labels``: ``[K]`` int64; ``scores``: ``[K]``."""

    rows: np.ndarray
    boxes: np.ndarray
    labels: np.ndarray
    scores: np.ndarray

    def __len__(self) -> int:
        return len(self.rows)


def continuation(out, det_boxes: np.ndarray, det_labels: np.ndarray, cfg, history_of: np.ndarray | None = None
                 ) -> Continued:
    """The coasting tracks of ``out`` (a :class:`~m3det.tracking.tracker.TrackerFrameOutput`) to output.

    Args:
        det_boxes: ``[N, 7]`` the frame's output boxes, in the frame the tracker's ``boxes_ego`` are in.
        det_labels: ``[N]`` their class ids.
        cfg: a :class:`~m3det.config.ContinuationConfig`.
        history_of: ``[R]`` int64, the track whose past (matched frames, mean score) each track is judged and
            scored by; None: its own. Control (c) passes a cycle over the frame's tracks.
    """
    src = np.arange(len(out.track_ids)) if history_of is None else np.asarray(history_of, dtype=np.int64)
    hits, mean = out.hits[src], out.track_scores[src]
    rows = np.flatnonzero(~out.matched & out.bev_in_grid & (hits >= cfg.min_hits) & (mean >= cfg.min_track_score))
    det_boxes = np.asarray(det_boxes, dtype=np.float64).reshape(-1, 7)
    det_labels = np.asarray(det_labels, dtype=np.int64).reshape(-1)
    if len(rows) and len(det_boxes):
        d = np.hypot(out.boxes_ego[rows, None, 0] - det_boxes[None, :, 0],
                     out.boxes_ego[rows, None, 1] - det_boxes[None, :, 1])  # [K, N]
        near = (d <= cfg.clear_distance) & (out.labels[rows, None] == det_labels[None, :])
        rows = rows[~near.any(axis=1)]
    scores = mean[rows] * cfg.score_decay ** out.misses[rows]
    return Continued(rows.astype(np.int64), out.boxes_ego[rows].copy(), out.labels[rows].astype(np.int64), scores)
