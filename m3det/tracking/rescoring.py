"""Track rescoring (``tracking.rescoring``): each output box's score blended with its own track's past.

A detector scores every frame on its own, so a box on an object it has found for ten frames and a stray box seen
once can score alike; AP ranks boxes across all frames, so it pays for that. A second tracker follows the *output*
boxes (every box may start a track: :func:`output_tracking`), and each box is rescored

    score' = (1 - weight) * score + weight * past

with ``past`` the mean score of the boxes its track held in earlier frames, 0 for a box that starts a track (one
frame of evidence counts for less). The stream (:class:`~m3det.engine.stream.M3Detector`) rescores its final
boxes, continued tracks included; ``m3det track --rescore`` rescores any detector's files, the tracker-only
baseline beside it. Seq-NMS and tubelet rescoring in video detection use the same evidence.
"""

from __future__ import annotations

import numpy as np

__all__ = ["output_tracking", "earlier_scores", "rescore"]


def output_tracking(tracking):
    """The tracking section of the output tracker: ``tracking`` with every box starting or extending a track
    (birth and score thresholds at 0) and one candidate slot (candidates are stage 2's, unused here); the
    association settings are the stream's own."""
    return tracking.model_copy(update={"birth_score_threshold": 0.0, "score_threshold": 0.0, "max_candidates": 1})


def earlier_scores(out, num_boxes: int) -> tuple[np.ndarray, np.ndarray]:
    """Per box of the frame, its track's earlier matched frames and their mean score.

    Args:
        out: the output tracker's :class:`~m3det.tracking.tracker.TrackerFrameOutput` of the frame.
        num_boxes: N, the boxes the tracker was given (``det_index`` refers to them).
    Returns:
        ``([N] int64 earlier matches, [N] float64 their mean score)``; 0 and 0 for a box that started a track or
        that no output track holds.
    """
    hits = np.zeros(num_boxes, dtype=np.int64)
    mean = np.zeros(num_boxes, dtype=np.float64)
    rows = np.flatnonzero(out.det_index >= 0)
    before = out.hits[rows] - 1  # the frame's own match is in hits and in the running mean
    total = out.track_scores[rows] * out.hits[rows] - out.scores[rows]
    idx = out.det_index[rows]
    hits[idx] = before
    mean[idx] = np.where(before > 0, total / np.maximum(before, 1), 0.0)
    return hits, mean


def rescore(scores: np.ndarray, out, weight: float, history_of: np.ndarray | None = None) -> np.ndarray:
    """``[N]`` the boxes' scores blended with their tracks' pasts (module docstring).

    Args:
        scores: ``[N]`` the boxes' scores, in the order the output tracker was given them.
        out: the output tracker's output of the frame (:func:`earlier_scores`).
        weight: ``tracking.rescoring.weight`` in [0, 1].
        history_of: ``[N]`` int64, the box whose past each box is rescored with; None: its own. Control (c)
            passes a cycle over the frame's boxes.
    """
    scores = np.asarray(scores, dtype=np.float64)
    _, mean = earlier_scores(out, len(scores))
    if history_of is not None:
        mean = mean[np.asarray(history_of, dtype=np.int64)]
    return (1.0 - weight) * scores + weight * mean
