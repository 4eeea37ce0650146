"""Realism and temporal statistics of radar data, computed the same way for real and simulated datasets.

Per labelled object and frame, the **point count** is the number of radar points inside the object's box
grown by :data:`BOX_MARGIN_M` on every side (as in the notes' measurements, §5). An object's **series** is
its point count over a run of consecutive frames in which it is labelled: by track id where the labels
carry one, else by linking box centres between consecutive frames (Hungarian assignment, at most
:data:`LINK_MAX_M` apart; TJ4DRadSet labels have no track ids). Only series of at least
:data:`MIN_SERIES_FRAMES` frames count. Then:

* ``empty_fraction``: per object, the fraction of its frames with 0 points; averaged over objects;
* ``mean_empty_run``: the mean length of the maximal runs of empty frames, pooled over all objects;
* ``lag1_autocorr``: per object, the Pearson correlation of the count at t and t + 1; averaged over the
  objects whose count varies.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Iterable, Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment

from m3det.geometry.boxes import points_in_boxes_mask
from m3det.structures import Frame

__all__ = [
    "BOX_MARGIN_M", "LINK_MAX_M", "MIN_SERIES_FRAMES", "RANGE_BINS_M",
    "points_in_boxes", "empty_runs", "lag1_autocorr", "TemporalStats", "temporal_stats",
    "ObjectObservation", "observe_frame", "series_from_observations", "RealismStats", "realism_stats",
    "dataset_observations",
]

BOX_MARGIN_M = 0.3
LINK_MAX_M = 4.0
MIN_SERIES_FRAMES = 10
RANGE_BINS_M = (0.0, 15.0, 30.0, 50.0)
PERCENTILES = (5, 25, 50, 75, 95)
STATIC_SPEED_MPS = 0.5
"""A point with |v_r_compensated| below this looks static."""


def points_in_boxes(xyz: np.ndarray, boxes: np.ndarray, margin: float = BOX_MARGIN_M) -> np.ndarray:
    """``[M]`` number of the ``[N, 3]`` points inside each ``[M, 7]`` box grown by ``margin`` per side."""
    if len(boxes) == 0:
        return np.zeros(0, dtype=np.int64)
    return points_in_boxes_mask(xyz, boxes, margin).sum(axis=1)


def empty_runs(counts: np.ndarray) -> list[int]:
    """Lengths of the maximal runs of zeros in a count series."""
    runs, n = [], 0
    for v in np.asarray(counts):
        if v == 0:
            n += 1
        elif n:
            runs.append(n)
            n = 0
    if n:
        runs.append(n)
    return runs


def lag1_autocorr(counts: np.ndarray) -> float:
    """Pearson correlation of ``counts[:-1]`` and ``counts[1:]`` (NaN when either side is constant)."""
    c = np.asarray(counts, dtype=np.float64)
    a, b = c[:-1], c[1:]
    if len(a) < 2 or a.std() == 0 or b.std() == 0:
        return float("nan")
    return float(np.mean((a - a.mean()) * (b - b.mean())) / (a.std() * b.std()))


@dataclass
class TemporalStats:
    """The temporal statistics of a set of series (see the module docstring)."""

    n_objects: int
    n_frames: int
    empty_fraction: float
    mean_empty_run: float
    lag1_autocorr: float

    def as_dict(self) -> dict:
        return asdict(self)


def temporal_stats(series: Iterable[np.ndarray], min_frames: int = MIN_SERIES_FRAMES) -> TemporalStats:
    """Statistics of the count series with at least ``min_frames`` frames."""
    kept = [np.asarray(s) for s in series if len(s) >= min_frames]
    if not kept:
        return TemporalStats(0, 0, float("nan"), float("nan"), float("nan"))
    runs = [r for s in kept for r in empty_runs(s)]
    ac = [lag1_autocorr(s) for s in kept]
    ac = [a for a in ac if np.isfinite(a)]
    return TemporalStats(
        n_objects=len(kept),
        n_frames=int(sum(len(s) for s in kept)),
        empty_fraction=float(np.mean([np.mean(s == 0) for s in kept])),
        mean_empty_run=float(np.mean(runs)) if runs else 0.0,
        lag1_autocorr=float(np.mean(ac)) if ac else float("nan"),
    )


# ------------------------------------------------------------------------------------ observations
@dataclass
class ObjectObservation:
    """The labelled objects of one frame: their names, BEV ranges, point counts, track ids and centres."""

    clip: str
    frame_index: int
    names: np.ndarray
    ranges: np.ndarray
    counts: np.ndarray
    track_ids: np.ndarray
    centres: np.ndarray


def observe_frame(clip: str, frame_index: int, points: np.ndarray, boxes: np.ndarray, names: np.ndarray,
                  track_ids: np.ndarray | None) -> ObjectObservation:
    """Point counts of the labelled ``[M, 7]`` boxes in ``[N, >=3]`` radar points."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    tid = np.full(len(boxes), -1, dtype=np.int64) if track_ids is None else np.asarray(track_ids, dtype=np.int64)
    return ObjectObservation(clip=clip, frame_index=frame_index, names=np.asarray(names, dtype=object),
                             ranges=np.hypot(boxes[:, 0], boxes[:, 1]),
                             counts=points_in_boxes(np.asarray(points)[:, :3], boxes),
                             track_ids=tid, centres=boxes[:, :2].copy())


def _link(prev: ObjectObservation, cur: ObjectObservation) -> dict[int, int]:
    """cur row -> prev row, by centre distance (Hungarian, gated at LINK_MAX_M, same class only)."""
    if len(prev.names) == 0 or len(cur.names) == 0:
        return {}
    cost = np.linalg.norm(cur.centres[:, None] - prev.centres[None], axis=-1)
    cost[cur.names[:, None] != prev.names[None]] = np.inf
    big = np.where(np.isfinite(cost), cost, 1e6)
    rows, cols = linear_sum_assignment(big)
    return {int(r): int(c) for r, c in zip(rows, cols) if cost[r, c] <= LINK_MAX_M}


def series_from_observations(observations: Sequence[ObjectObservation],
                             classes: Sequence[str] | None = None) -> list[np.ndarray]:
    """Count series of the objects (by track id where known, else linked), split at missing frames."""
    series: list[list[int]] = []
    by_clip: dict[str, list[ObjectObservation]] = {}
    for ob in observations:
        by_clip.setdefault(ob.clip, []).append(ob)
    for obs in by_clip.values():
        obs = sorted(obs, key=lambda o: o.frame_index)
        open_rows: dict[int, int] = {}       # row of the previous observation -> series index
        prev = None
        for ob in obs:
            consecutive = prev is not None and ob.frame_index == prev.frame_index + 1
            if consecutive and np.all(ob.track_ids >= 0) and np.all(prev.track_ids >= 0):
                where = {int(t): i for i, t in enumerate(prev.track_ids)}
                match = {r: where[int(t)] for r, t in enumerate(ob.track_ids) if int(t) in where}
            elif consecutive:
                match = _link(prev, ob)
            else:
                match = {}
            now: dict[int, int] = {}
            for r in range(len(ob.names)):
                if classes is not None and ob.names[r] not in classes:
                    continue
                if r in match and match[r] in open_rows:
                    k = open_rows[match[r]]
                else:
                    k = len(series)
                    series.append([])
                series[k].append(int(ob.counts[r]))
                now[r] = k
            open_rows, prev = now, ob
    return [np.asarray(s) for s in series]


def dataset_observations(dataset, max_frames: int | None = None) -> tuple[list[ObjectObservation], list[Frame]]:
    """Observations of every labelled frame of a reader, clip by clip in time order (labels read, no images).

    Returns the observations and the frames read (points and labels; for the realism statistics).
    """
    obs, frames = [], []
    for clip in dataset.clips():
        for k, fid in enumerate(clip.frame_ids):
            if max_frames is not None and len(frames) >= max_frames:
                return obs, frames
            frame = dataset.read(fid)
            frames.append(frame)
            if frame.labels is None:
                continue
            obs.append(observe_frame(clip.name, k, frame.points, frame.labels.boxes, frame.labels.names,
                                     frame.labels.track_ids))
    return obs, frames


# ------------------------------------------------------------------------------------------ realism
@dataclass
class RealismStats:
    """Per-frame and per-object point statistics and feature distributions of a set of frames."""

    n_frames: int
    points_per_frame: dict[str, float]
    per_object: dict[str, dict[str, dict[str, float]]]
    """class -> range bin label -> {n, median, mean, zero_fraction}."""
    distributions: dict[str, dict[str, float]]
    """feature -> {mean, std, p5, p25, p50, p75, p95}."""

    def as_dict(self) -> dict:
        return asdict(self)


def _summary(values: np.ndarray) -> dict[str, float]:
    v = np.asarray(values, dtype=np.float64)
    if len(v) == 0:
        return {}
    out = {"mean": float(v.mean()), "std": float(v.std())}
    out.update({f"p{p}": float(q) for p, q in zip(PERCENTILES, np.percentile(v, PERCENTILES))})
    return out


def range_bin_labels(bins: Sequence[float] = RANGE_BINS_M) -> list[str]:
    return [f"{lo:g}-{hi:g} m" for lo, hi in zip(bins[:-1], bins[1:])]


def realism_stats(frames: Sequence[Frame], observations: Sequence[ObjectObservation],
                  classes: Sequence[str], bins: Sequence[float] = RANGE_BINS_M) -> RealismStats:
    """Points per frame; points per object by class and range bin; distributions of the point features
    (every column of the frames' ``point_features`` except x, y, z and time)."""
    n = np.array([len(f.points) for f in frames])
    ppf = {"min": float(n.min()), "median": float(np.median(n)), "mean": float(n.mean()), "max": float(n.max())} \
        if len(n) else {}
    labels = range_bin_labels(bins)
    per_object: dict[str, dict[str, dict[str, float]]] = {}
    names = np.concatenate([o.names for o in observations]) if observations else np.zeros(0, dtype=object)
    ranges = np.concatenate([o.ranges for o in observations]) if observations else np.zeros(0)
    counts = np.concatenate([o.counts for o in observations]) if observations else np.zeros(0)
    for cls in classes:
        per_object[cls] = {}
        for label, lo, hi in zip(labels, bins[:-1], bins[1:]):
            sel = (names == cls) & (ranges >= lo) & (ranges < hi)
            c = counts[sel]
            per_object[cls][label] = ({"n": int(sel.sum()), "median": float(np.median(c)), "mean": float(c.mean()),
                                       "zero_fraction": float(np.mean(c == 0))} if sel.any() else {"n": 0})
    dists: dict[str, dict[str, float]] = {}
    if frames:
        feats = frames[0].point_features
        pts = np.concatenate([f.points for f in frames])
        for j, name in enumerate(feats):
            if name not in ("x", "y", "z", "time"):
                dists[name] = _summary(pts[:, j])
        dists["range"] = _summary(np.linalg.norm(pts[:, :3], axis=1))
        if "v_r_compensated" in feats:
            vc = pts[:, feats.index("v_r_compensated")]
            dists["static_fraction"] = {"mean": float(np.mean(np.abs(vc) < STATIC_SPEED_MPS))}
    return RealismStats(n_frames=len(frames), points_per_frame=ppf, per_object=per_object, distributions=dists)
