"""Detection-to-track association: GIoU-3D cost, Hungarian reference match, multi-hypothesis candidates.

Everything is measured against the tracks' Kalman **predictions** at the frame's time, before any update
(tracking notes §9), and per class: a detection is only compared with tracks of its own class.

- Reference match (single hypothesis): Hungarian assignment (scipy) on ``1 - GIoU``; pairs with
  GIoU < ``giou_thr_low`` are discarded. ``gating`` picks the order (notes A1):
  ``hungarian_then_threshold`` (ImmortalTracker; the default) assigns on the full matrix and then drops the
  pairs below the threshold; ``threshold_then_hungarian`` makes those pairs infeasible first, which maximises
  the number of kept pairs and can give another assignment.
- Candidates (multi hypothesis): per track, the detections with GIoU > ``giou_thr_high`` (strict), by
  detection score descending (ties: lower detection index first), at most ``max_candidates``. A detection may
  be a candidate of several tracks. With ``candidates_include_reference`` the matched detection is put in
  as well (replacing the lowest-scoring candidate when the set is full).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

__all__ = [
    "GIOU_TOL",
    "Association",
    "giou_matrix",
    "giou_pairs",
    "hungarian_match",
    "select_candidates",
    "associate",
]

GIOU_TOL = 1e-9
"""Float slack of the threshold tests: GIoU == giou_thr_low is kept (ImmortalTracker accepts equality) and
GIoU == giou_thr_high is not a candidate (strict), also when rounding puts the value a hair off."""


def giou_matrix(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
    """``[N, M]`` GIoU-3D between ``[N, 7]`` and ``[M, 7]`` boxes (float64 numpy; :func:`giou_pairs` over every pair)."""
    a = np.asarray(boxes_a, dtype=np.float64).reshape(-1, 7)
    b = np.asarray(boxes_b, dtype=np.float64).reshape(-1, 7)
    ia, ib = np.meshgrid(np.arange(len(a)), np.arange(len(b)), indexing="ij")
    return giou_pairs(a, b, ia.ravel(), ib.ravel()).reshape(len(a), len(b))


def giou_pairs(boxes_a: np.ndarray, boxes_b: np.ndarray, ia: np.ndarray, ib: np.ndarray) -> np.ndarray:
    """``[P]`` GIoU-3D of the pairs ``(boxes_a[ia], boxes_b[ib])``, in one compiled call however many class blocks
    the pairs come from (:func:`m3det.geometry.compiled.giou_3d_pairs_np`: a frame's few hundred pairs cost
    microseconds there, milliseconds in the vectorised torch kernel). The entries of :func:`giou_matrix` at those
    pairs, bit for bit."""
    from m3det.geometry.compiled import giou_3d_pairs_np

    return giou_3d_pairs_np(boxes_a, boxes_b, ia, ib)


def hungarian_match(giou: np.ndarray, thr_low: float, gating: str = "hungarian_then_threshold") -> np.ndarray:
    """Unique det-track pairs from a ``[D, T]`` GIoU matrix.

    Returns:
        ``[T]`` int64: the matched detection of each track, -1 where none.
    """
    giou = np.asarray(giou, dtype=np.float64)
    n_det, n_trk = giou.shape
    match = np.full(n_trk, -1, dtype=np.int64)
    if n_det == 0 or n_trk == 0:
        return match
    cost = 1.0 - giou
    feasible = giou >= thr_low - GIOU_TOL
    if gating == "threshold_then_hungarian":
        # an infeasible pair costs more than any full set of feasible ones, so the assignment first maximises the
        # number of feasible pairs; GIoU in (-1, 1] keeps every feasible cost in [0, 2)
        cost = np.where(feasible, cost, 2.0 * (min(n_det, n_trk) + 1))
    elif gating != "hungarian_then_threshold":
        raise ValueError(f"unknown gating {gating!r}")
    rows, cols = linear_sum_assignment(cost)
    keep = feasible[rows, cols]
    match[cols[keep]] = rows[keep]
    return match


def select_candidates(giou: np.ndarray, scores: np.ndarray, thr_high: float, max_candidates: int,
                      reference: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-track candidate detections from a ``[D, T]`` GIoU matrix and ``[D]`` detection scores.

    Args:
        reference: ``[T]`` matched detection per track (-1: none), forced into the set when given.
    Returns:
        ``[T, max_candidates]`` int64 detection indexes (-1 padded) and the ``[T, max_candidates]`` bool mask,
        each row by score descending (ties: lower detection index first).
    """
    giou = np.asarray(giou, dtype=np.float64)
    n_det, n_trk = giou.shape
    idx = np.full((n_trk, max_candidates), -1, dtype=np.int64)
    if n_det == 0 or n_trk == 0:
        return idx, idx >= 0
    order = np.lexsort((np.arange(n_det), -np.asarray(scores, dtype=np.float64)))  # score desc, index asc
    rank = np.empty(n_det, dtype=np.int64)
    rank[order] = np.arange(n_det)
    passing = giou[order] > thr_high + GIOU_TOL  # [D, T] in score order
    slot = np.cumsum(passing, axis=0) - 1  # each passing detection's place in its track's list
    trk, pos = np.nonzero((passing & (slot < max_candidates)).T)
    idx[trk, slot[pos, trk]] = order[pos]
    if reference is not None:  # the few tracks whose matched detection is not among the chosen ones
        ref = np.asarray(reference, dtype=np.int64)
        missing = np.flatnonzero(ref >= 0)
        missing = missing[~(idx[missing] == ref[missing, None]).any(1)]
        for t in missing:
            chosen = idx[t][idx[t] >= 0]
            chosen = np.concatenate([chosen[: max_candidates - 1], [ref[t]]])
            idx[t, : len(chosen)] = chosen[np.argsort(rank[chosen])]
    return idx, idx >= 0


@dataclass
class Association:
    """One frame's association of D detections with T tracks (indexes into the inputs).

    Attributes:
        match: ``[T]`` int64 reference detection of each track, -1 where the track is unmatched.
        match_giou: ``[T]`` GIoU of the reference pair, NaN where unmatched.
        candidates: ``[T, M]`` int64 candidate detection indexes, -1 padded (M = max_candidates).
        candidate_mask: ``[T, M]`` bool.
        candidate_giou: ``[T, M]`` GIoU of each candidate with the track's prediction, NaN where padded.
        unmatched_dets: ``[U]`` int64 detections that are no track's reference, ascending.
    """

    match: np.ndarray
    match_giou: np.ndarray
    candidates: np.ndarray
    candidate_mask: np.ndarray
    candidate_giou: np.ndarray
    unmatched_dets: np.ndarray


def associate(det_boxes: np.ndarray, det_scores: np.ndarray, det_labels: np.ndarray,
              pred_boxes: np.ndarray, track_labels: np.ndarray, cfg) -> Association:
    """Associate ``[D, 7]`` detections with the ``[T, 7]`` track predictions of the same frame, class by class.

    Args:
        det_boxes, pred_boxes: world-frame boxes; det_scores ``[D]``; det_labels ``[D]`` and track_labels ``[T]``
            integer class ids.
        cfg: a :class:`~m3det.config.TrackingConfig` (thresholds, gating, max_candidates, candidates_include_reference).
    """
    det_labels = np.asarray(det_labels, dtype=np.int64).reshape(-1)
    track_labels = np.asarray(track_labels, dtype=np.int64).reshape(-1)
    n_det, n_trk, m = len(det_labels), len(track_labels), cfg.max_candidates
    match = np.full(n_trk, -1, dtype=np.int64)
    match_giou = np.full(n_trk, np.nan)
    cand = np.full((n_trk, m), -1, dtype=np.int64)
    cand_giou = np.full((n_trk, m), np.nan)
    blocks = [(np.flatnonzero(det_labels == cls), np.flatnonzero(track_labels == cls))
              for cls in np.intersect1d(det_labels, track_labels)]
    # every class's [D_c, T_c] block (row-major) in one GIoU call: its cost is mostly per call, not per pair
    none = np.zeros(0, dtype=np.int64)
    flat = giou_pairs(det_boxes, pred_boxes, np.concatenate([none] + [np.repeat(d, len(t)) for d, t in blocks]),
                      np.concatenate([none] + [np.tile(t, len(d)) for d, t in blocks]))
    start = 0
    for d, t in blocks:
        g = flat[start:start + len(d) * len(t)].reshape(len(d), len(t))
        start += len(d) * len(t)
        local = hungarian_match(g, cfg.giou_thr_low, cfg.gating)
        ok = local >= 0
        match[t[ok]] = d[local[ok]]
        match_giou[t[ok]] = g[local[ok], np.flatnonzero(ok)]
        ref = local if cfg.candidates_include_reference else None
        ci, cm = select_candidates(g, det_scores[d], cfg.giou_thr_high, m, ref)
        rows, slots = np.nonzero(cm)
        cand[t[rows], slots] = d[ci[rows, slots]]
        cand_giou[t[rows], slots] = g[ci[rows, slots], rows]
    unmatched = np.setdiff1d(np.arange(n_det), match[match >= 0])
    return Association(match, match_giou, cand, cand >= 0, cand_giou, unmatched.astype(np.int64))
