"""Immortal-style 3D multi-object tracker with reference trajectories and candidate proposals (paper §III-A.3).

Per frame (ImmortalTracker's order; tracking notes §6, §9):

1. detections below ``score_threshold`` are dropped (they neither match, nor propose, nor start tracks);
2. every track is predicted to the frame's time (Kalman prior; Δt from its last update, in seconds);
3. association per class on GIoU-3D against the predictions (:mod:`m3det.tracking.association`): the Hungarian
   partner is the track's **reference** detection, the detections above ``giou_thr_high`` its **candidates**;
4. matched tracks are updated with their reference detection and take its score; unmatched tracks keep the
   prediction as their box and their score decays (× ``score_decay`` per missed frame); the filter of an
   unmatched track is not touched;
5. every unmatched detection scoring at least max(score_threshold, birth_score_threshold) starts a track
   (state ``birth``, velocity 0, no candidates on its first frame since it has no prediction); a track turns
   ``alive`` at its first later frame once it has ``min_hits`` matches (tracks born on a clip's first frame are
   ``alive`` at once);
6. tracks are never deleted while a clip lasts (immortal), except that beyond ``max_tracks`` the stalest ones
   (longest unmatched, then lowest score, then oldest id) are dropped so that streaming memory stays bounded.
   :meth:`Tracker.reset` starts a new clip.

The frame's output holds the tracks matched on this frame or missed for at most ``max_age`` frames: their
reference box (the matched detection, or the prediction when missed), its ego-frame box and F_G BEV index, and
the candidate set. The tracker's input, :class:`TrackerDetections`, has no identity field: ground-truth track
ids cannot reach the tracker or anything after it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from m3det.geometry.bev import BEVGrid
from m3det.geometry.transforms import invert_se3, transform_boxes
from m3det.tracking.association import associate
from m3det.tracking.kalman import ConstantVelocityKF, KalmanState, states_to_boxes

__all__ = ["TrackerDetections", "TrackerFrameOutput", "Tracker", "BIRTH", "ALIVE"]

BIRTH = "birth"
ALIVE = "alive"


@dataclass(frozen=True)
class TrackerDetections:
    """One frame's detections as the tracker sees them: geometry, score and class only.

    Attributes:
        boxes: ``[N, 7]`` float64 boxes in the frame's sensor frame.
        scores: ``[N]`` float64.
        labels: ``[N]`` int64 class ids (positions in the configured class list).
    """

    boxes: np.ndarray
    scores: np.ndarray
    labels: np.ndarray

    def __post_init__(self) -> None:
        boxes = np.asarray(self.boxes, dtype=np.float64).reshape(-1, 7)
        n = len(boxes)
        scores = np.asarray(self.scores, dtype=np.float64).reshape(n)
        labels = np.asarray(self.labels, dtype=np.int64).reshape(n)
        if not np.all(np.isfinite(boxes)) or not np.all(np.isfinite(scores)):
            raise ValueError("detections must have finite boxes and scores")
        if np.any(boxes[:, 3:6] <= 0):
            raise ValueError("detections must have positive l, w, h")
        object.__setattr__(self, "boxes", boxes)
        object.__setattr__(self, "scores", scores)
        object.__setattr__(self, "labels", labels)

    def __len__(self) -> int:
        return len(self.boxes)

    @classmethod
    def empty(cls) -> "TrackerDetections":
        return cls(np.zeros((0, 7)), np.zeros(0), np.zeros(0, dtype=np.int64))

    @classmethod
    def from_boxes3d(cls, boxes, classes: list[str] | tuple[str, ...]) -> tuple["TrackerDetections", np.ndarray]:
        """Boxes, scores and class ids of a :class:`~m3det.structures.Boxes3D` (everything else, track ids
        included, is left behind), keeping the boxes whose name is in ``classes``.

        Returns:
            The detections and the ``[N]`` int64 indexes of the kept boxes in ``boxes``.
        """
        names = np.asarray(boxes.names).astype(str)
        keep = np.flatnonzero(np.isin(names, list(classes)))
        lookup = {c: i for i, c in enumerate(classes)}
        labels = np.array([lookup[n] for n in names[keep]], dtype=np.int64)
        return cls(boxes.boxes[keep], boxes.scores[keep], labels), keep


@dataclass
class TrackerFrameOutput:
    """The tracker's record of one frame: R output tracks, M = max_candidates candidate slots.

    World-frame boxes are in the tracker's world frame, ego-frame boxes in this frame's sensor frame
    (``inv(pose) · world``). BEV indexes are ``(row, col)`` on this frame's F_G grid; ``*_in_grid`` says whether
    they fall inside it. Padded candidate slots have mask False, index -1 and zero boxes.

    Attributes:
        frame: position of the frame in its clip (0-based); time: seconds; pose: ``[4, 4]`` T_world_sensor.
        track_ids: ``[R]`` int64 tracker ids (ascending); labels: ``[R]`` int64 class ids.
        boxes: ``[R, 7]`` reference boxes, world: the matched detection, or the Kalman prediction when missed.
        boxes_ego: ``[R, 7]`` the same in the sensor frame.
        filtered_boxes: ``[R, 7]`` Kalman posterior when matched, prediction when missed, world.
        velocities: ``[R, 3]`` Kalman velocity (m/s, world) after this frame.
        scores: ``[R]`` the detection score when matched, decayed by score_decay per missed frame.
        track_scores: ``[R]`` mean score of the track's matched detections so far.
        matched: ``[R]`` bool: the reference box is a detection of this frame (a birth counts as matched).
        born: ``[R]`` bool: the track started on this frame.
        det_index: ``[R]`` int64 reference detection (row of this frame's TrackerDetections), -1 when missed.
        match_giou: ``[R]`` GIoU of the reference pair with the prediction; NaN when missed or born.
        age: ``[R]`` frames since birth; hits: ``[R]`` matched frames; misses: ``[R]`` frames since the last match.
        states: ``[R]`` ``birth`` / ``alive``.
        bev_index: ``[R, 2]`` int64; bev_in_grid: ``[R]`` bool.
        candidate_det_index: ``[R, M]`` int64; candidate_mask: ``[R, M]`` bool.
        candidate_boxes: ``[R, M, 7]`` world; candidate_boxes_ego: ``[R, M, 7]``.
        candidate_scores, candidate_giou: ``[R, M]`` (0 / NaN where padded).
        candidate_bev_index: ``[R, M, 2]`` int64; candidate_bev_in_grid: ``[R, M]`` bool (False where padded).
    """

    frame: int
    time: float
    pose: np.ndarray
    track_ids: np.ndarray
    labels: np.ndarray
    boxes: np.ndarray
    boxes_ego: np.ndarray
    filtered_boxes: np.ndarray
    velocities: np.ndarray
    scores: np.ndarray
    track_scores: np.ndarray
    matched: np.ndarray
    born: np.ndarray
    det_index: np.ndarray
    match_giou: np.ndarray
    age: np.ndarray
    hits: np.ndarray
    misses: np.ndarray
    states: np.ndarray
    bev_index: np.ndarray
    bev_in_grid: np.ndarray
    candidate_det_index: np.ndarray
    candidate_mask: np.ndarray
    candidate_boxes: np.ndarray
    candidate_boxes_ego: np.ndarray
    candidate_scores: np.ndarray
    candidate_giou: np.ndarray
    candidate_bev_index: np.ndarray
    candidate_bev_in_grid: np.ndarray

    def __len__(self) -> int:
        return len(self.track_ids)


@dataclass
class _Tracks:
    """Struct of arrays over all T live tracks (internal)."""

    kf: KalmanState = field(default_factory=KalmanState.empty)
    ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    labels: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    scores: np.ndarray = field(default_factory=lambda: np.zeros(0))
    score_sum: np.ndarray = field(default_factory=lambda: np.zeros(0))
    age: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    hits: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    misses: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    alive: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))

    _ARRAYS = ("ids", "labels", "scores", "score_sum", "age", "hits", "misses", "alive")

    def select(self, idx: np.ndarray) -> "_Tracks":
        return _Tracks(self.kf.select(idx), **{k: getattr(self, k)[idx].copy() for k in self._ARRAYS})

    def concat(self, other: "_Tracks") -> "_Tracks":
        return _Tracks(self.kf.concat(other.kf),
                       **{k: np.concatenate([getattr(self, k), getattr(other, k)]) for k in self._ARRAYS})


class Tracker:
    """Online tracker over the frames of one clip at a time.

    Args:
        cfg: a :class:`~m3det.config.TrackingConfig`.
        grid: F_G's BEV grid (:func:`m3det.geometry.bev.fg_grid`), for the BEV indexes of the output.
    """

    def __init__(self, cfg, grid: BEVGrid):
        self.cfg = cfg
        self.grid = grid
        self.kf = ConstantVelocityKF.from_config(cfg)
        self._next_id = 0
        self.reset()

    def reset(self) -> None:
        """Start a new clip: all tracks are dropped (ids keep counting up, so they stay unique)."""
        self._tracks = _Tracks()
        self._frame = 0
        self._time: float | None = None

    def __len__(self) -> int:
        """Number of tracks held (matched, coasting, or lost but immortal)."""
        return len(self._tracks.ids)

    @property
    def track_ids(self) -> np.ndarray:
        return self._tracks.ids.copy()

    # ----------------------------------------------------------------------------------------------- step
    def step(self, dets: TrackerDetections, time: float, pose: np.ndarray | None = None) -> TrackerFrameOutput:
        """Track one frame.

        Args:
            dets: the frame's detections (sensor frame).
            time: the frame's time in seconds (non-decreasing within a clip).
            pose: ``[4, 4]`` T_world_sensor of the frame; None means the sensor frame is the world frame.
        """
        cfg = self.cfg
        if not isinstance(dets, TrackerDetections):
            raise TypeError("Tracker.step takes TrackerDetections (boxes, scores, labels only)")
        time = float(time)
        if self._time is not None and time < self._time:
            raise ValueError(f"frame time {time} s is before the previous frame's {self._time} s; reset() per clip")
        pose = np.eye(4) if pose is None else np.asarray(pose, dtype=np.float64)
        keep = np.flatnonzero(dets.scores >= cfg.score_threshold)
        d_ego = dets.boxes[keep]
        d_world = transform_boxes(pose, d_ego)
        d_scores, d_labels = dets.scores[keep], dets.labels[keep]

        tr = self._tracks
        n_old = len(tr.ids)
        if n_old:
            x_pred = self.kf.predict_mean(tr.kf, time)
            pred = states_to_boxes(x_pred)
        else:
            pred = np.zeros((0, 7))
        assoc = associate(d_world, d_scores, d_labels, pred, tr.labels, cfg)

        # update matched tracks, coast the others
        m = assoc.match >= 0
        mi = np.flatnonzero(m)
        filtered = pred.copy()
        if mi.size:
            post = self.kf.update(tr.kf.select(mi), d_world[assoc.match[mi]], time)
            tr.kf.x[mi], tr.kf.P[mi], tr.kf.t_update[mi] = post.x, post.P, post.t_update
            filtered[mi] = states_to_boxes(post.x)
        tr.age += 1
        tr.misses = np.where(m, 0, tr.misses + 1)
        matched_scores = _take(d_scores, assoc.match, 0.0)
        tr.scores = np.where(m, matched_scores, tr.scores * cfg.score_decay)
        tr.hits = tr.hits + m
        tr.score_sum = tr.score_sum + np.where(m, matched_scores, 0.0)
        tr.alive = tr.alive | (tr.hits >= cfg.min_hits)

        # births from unmatched detections
        birth_thr = max(cfg.score_threshold, cfg.birth_score_threshold)
        nb = assoc.unmatched_dets[d_scores[assoc.unmatched_dets] >= birth_thr]
        new = _Tracks(
            self.kf.initiate(d_world[nb], time),
            ids=np.arange(self._next_id, self._next_id + len(nb), dtype=np.int64),
            labels=d_labels[nb].copy(),
            scores=d_scores[nb].copy(),
            score_sum=d_scores[nb].copy(),
            age=np.zeros(len(nb), dtype=np.int64),
            hits=np.ones(len(nb), dtype=np.int64),
            misses=np.zeros(len(nb), dtype=np.int64),
            alive=np.full(len(nb), self._frame == 0),
        )
        self._next_id += len(nb)

        # per-track records of this frame (old tracks first, then births), before any capping
        det_local = np.concatenate([assoc.match, nb])
        ref_world = np.concatenate([np.where(m[:, None], _take(d_world, assoc.match, 0.0), pred), d_world[nb]])
        pred_ego = transform_boxes(invert_se3(pose), pred)
        ref_ego = np.concatenate([np.where(m[:, None], _take(d_ego, assoc.match, 0.0), pred_ego), d_ego[nb]])
        filtered = np.concatenate([filtered, d_world[nb]])
        match_giou = np.concatenate([assoc.match_giou, np.full(len(nb), np.nan)])
        mcand = cfg.max_candidates
        cand = np.concatenate([assoc.candidates, np.full((len(nb), mcand), -1, dtype=np.int64)])
        cand_giou = np.concatenate([assoc.candidate_giou, np.full((len(nb), mcand), np.nan)])
        born = np.concatenate([np.zeros(n_old, dtype=bool), np.ones(len(nb), dtype=bool)])

        tr = tr.concat(new)
        keep_tracks = self._cap(tr)
        self._tracks = tr.select(keep_tracks)
        self._time = time
        out_rows = keep_tracks[tr.misses[keep_tracks] <= cfg.max_age]
        out = self._frame_output(tr, out_rows, time, pose, keep, det_local, ref_world, ref_ego, filtered, match_giou,
                                 cand, cand_giou, born, d_world, d_ego, d_scores)
        self._frame += 1
        return out

    def _cap(self, tr: _Tracks) -> np.ndarray:
        """Indexes (ascending track id) of the tracks kept under ``max_tracks``."""
        n = len(tr.ids)
        if n <= self.cfg.max_tracks:
            return np.argsort(tr.ids, kind="stable")
        # lexsort: last key first -> misses descending, then score ascending, then id ascending
        drop_order = np.lexsort((tr.ids, tr.scores, -tr.misses))
        kept = drop_order[n - self.cfg.max_tracks:]
        return kept[np.argsort(tr.ids[kept], kind="stable")]

    def _frame_output(self, tr, rows, time, pose, keep, det_local, ref_world, ref_ego, filtered, match_giou,
                      cand, cand_giou, born, d_world, d_ego, d_scores) -> TrackerFrameOutput:
        matched = det_local[rows] >= 0
        # detection indexes refer to the caller's TrackerDetections rows (before the score filter)
        det_index = _take(keep, det_local[rows], -1)
        c_local = cand[rows]
        c_mask = c_local >= 0
        c_world = _take(d_world, c_local, 0.0)
        c_ego = _take(d_ego, c_local, 0.0)
        c_scores = _take(d_scores, c_local, 0.0)
        c_index = _take(keep, c_local, -1)
        c_bev = self.grid.index(c_ego.reshape(-1, 7)).reshape(c_local.shape + (2,))
        boxes_ego = ref_ego[rows]
        bev = self.grid.index(boxes_ego)
        return TrackerFrameOutput(
            frame=self._frame, time=time, pose=pose.copy(),
            track_ids=tr.ids[rows].copy(), labels=tr.labels[rows].copy(),
            boxes=ref_world[rows], boxes_ego=boxes_ego, filtered_boxes=filtered[rows],
            velocities=tr.kf.x[rows, 7:10].copy(),
            scores=tr.scores[rows].copy(), track_scores=tr.score_sum[rows] / np.maximum(tr.hits[rows], 1),
            matched=matched, born=born[rows], det_index=det_index.astype(np.int64), match_giou=match_giou[rows],
            age=tr.age[rows].copy(), hits=tr.hits[rows].copy(), misses=tr.misses[rows].copy(),
            states=np.where(tr.alive[rows], ALIVE, BIRTH),
            bev_index=bev, bev_in_grid=self.grid.contains(bev),
            candidate_det_index=c_index.astype(np.int64), candidate_mask=c_mask,
            candidate_boxes=c_world, candidate_boxes_ego=c_ego, candidate_scores=c_scores,
            candidate_giou=cand_giou[rows], candidate_bev_index=c_bev,
            candidate_bev_in_grid=self.grid.contains(c_bev) & c_mask,
        )


def _take(values: np.ndarray, index: np.ndarray, fill) -> np.ndarray:
    """``values[index]`` with ``fill`` where ``index`` is -1 (``index`` of any shape; ``values`` may be empty)."""
    index = np.asarray(index, dtype=np.int64)
    out = np.full(index.shape + values.shape[1:], fill, dtype=values.dtype)
    ok = index >= 0
    out[ok] = values[index[ok]]
    return out
