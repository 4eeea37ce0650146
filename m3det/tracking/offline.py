"""Run the tracker over a dataset's clips from KITTI detection files (``m3det track``, the tracker benchmark).

Detections are read per frame (camera-frame KITTI lines with a score, converted to the radar frame with the
frame's calibration) and handed to the tracker as :class:`~m3det.tracking.tracker.TrackerDetections` — boxes,
scores and classes only. Ground-truth label files, when given, are read separately and only meet the tracker's
output in :func:`evaluate_tracks`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np

from m3det.data.labels import check_track_ids, to_boxes3d
from m3det.evaluation.kitti_format import read_label_file
from m3det.errors import DataError
from m3det.geometry.bev import fg_grid
from m3det.structures import Boxes3D
from m3det.tracking.ego_motion import WorldFrame
from m3det.tracking.tracker import Tracker, TrackerDetections, TrackerFrameOutput

__all__ = ["FrameTracks", "map_class_names", "read_detections", "read_gt_tracks", "run_tracker",
           "tracks_to_json", "evaluate_tracks", "continued_detections", "rescored_scores",
           "write_continued_detections"]


@dataclass
class FrameTracks:
    """The tracker's output of one frame, with where it came from."""

    clip: str
    frame_id: str
    output: TrackerFrameOutput


def map_class_names(boxes: Boxes3D, class_map: Mapping[str, str]) -> Boxes3D:
    """``boxes`` with their names mapped through ``data.class_map`` (names not in the map are kept)."""
    names = np.array([class_map.get(str(n), str(n)) for n in boxes.names], dtype=object)
    out = boxes.select(np.arange(len(boxes)))
    out.names = names
    return out


def read_detections(det_dir: str | Path, ds, frame_ids: Iterable[str], cfg,
                    unscored_ok: bool = False) -> dict[str, TrackerDetections]:
    """``{frame_id: TrackerDetections}`` from ``det_dir/<id>.txt`` for the frames that have a file.

    Args:
        unscored_ok: accept 15-field label lines (no score) with score 1, e.g. ground truth used as detections.
    Raises:
        DataError: no detection file for any of the frames, or a malformed file (named with its line).
    """
    det_dir = Path(det_dir)
    if not det_dir.is_dir():
        raise DataError(det_dir, "not a folder of KITTI detection files")
    out: dict[str, TrackerDetections] = {}
    for fid in frame_ids:
        path = det_dir / f"{fid}.txt"
        if not path.is_file():
            continue
        labels = read_label_file(path, require_score=not unscored_ok)
        boxes = to_boxes3d(labels, ds.read_calib(fid).T_camera_radar, "truncated", path)
        boxes = map_class_names(boxes, cfg.data.class_map)
        try:
            out[fid], _ = TrackerDetections.from_boxes3d(boxes, cfg.data.classes)
        except ValueError as exc:
            raise DataError(path, f"bad detection box ({exc})") from None
    if not out:
        raise DataError(det_dir, "no detection file matches a frame of the dataset (expected <frame_id>.txt)")
    return out


def read_gt_tracks(gt_dir: str | Path, ds, frame_ids: Iterable[str], cfg) -> dict[str, Boxes3D]:
    """``{frame_id: Boxes3D}`` radar-frame ground truth with track ids (label field 2), configured classes only.

    Raises:
        DataError: a frame without a label file, a malformed file, or a field 2 that is not a track id (a repeated
            one included).
    """
    gt_dir = Path(gt_dir)
    if not gt_dir.is_dir():
        raise DataError(gt_dir, "not a folder of KITTI label files")
    out: dict[str, Boxes3D] = {}
    for fid in frame_ids:
        path = gt_dir / f"{fid}.txt"
        if not path.is_file():
            raise DataError(path, f"no ground-truth label file for frame {fid}")
        boxes = to_boxes3d(read_label_file(path), ds.read_calib(fid).T_camera_radar, "track_id", path)
        check_track_ids(boxes.track_ids, path, "tracks are scored against labels with track ids only")
        out[fid] = map_class_names(boxes, cfg.data.class_map).with_names_in(cfg.data.classes)
    return out


def run_tracker(ds, detections: Mapping[str, TrackerDetections], cfg, world_frame: str | None = None,
                ) -> list[FrameTracks]:
    """Track every clip of ``ds`` over the frames that have detections, clip by clip in time order.

    Args:
        ds: a dataset reader (:func:`m3det.data.registry.open_dataset`).
        detections: per-frame detections (:func:`read_detections`).
        cfg: the full :class:`~m3det.config.Config` (tracking section, classes, F_G grid).
        world_frame: overrides ``cfg.tracking.world_frame``.
    """
    tracker = Tracker(cfg.tracking, fg_grid(cfg))
    world = WorldFrame(world_frame or cfg.tracking.world_frame, cfg.tracking)
    out: list[FrameTracks] = []
    for clip in ds.clips():
        fids = [f for f in clip.frame_ids if f in detections]
        if not fids:
            continue
        tracker.reset()
        world.reset()
        for fid in fids:
            frame = ds.read(fid, labels=False)  # its time and pose only
            out.append(FrameTracks(clip.name, fid, tracker.step(detections[fid], frame.time, world.pose(frame))))
    return out


def _round(a: np.ndarray, digits: int = 4) -> list:
    return np.round(np.asarray(a, dtype=np.float64), digits).tolist()


def tracks_to_json(frames: list[FrameTracks], classes: list[str]) -> list[dict]:
    """Per-clip lists of per-frame tracks, JSON-ready: ``box`` in the frame's radar frame, ``box_world`` in the
    tracker's world frame (both ``[x, y, z, l, w, h, yaw]``)."""
    clips: dict[str, dict] = {}
    for ft in frames:
        o = ft.output
        entry = clips.setdefault(ft.clip, {"clip": ft.clip, "frames": []})
        tracks = [
            {"track_id": int(o.track_ids[i]), "class": classes[int(o.labels[i])], "box": _round(o.boxes_ego[i]),
             "box_world": _round(o.boxes[i]), "score": float(o.scores[i]), "track_score": float(o.track_scores[i]),
             "matched": bool(o.matched[i]), "misses": int(o.misses[i]), "state": str(o.states[i])}
            for i in range(len(o))
        ]
        entry["frames"].append({"frame_id": ft.frame_id, "time": round(o.time, 6), "tracks": tracks})
    return list(clips.values())


def evaluate_tracks(frames: list[FrameTracks], gt: Mapping[str, Boxes3D], cfg, max_distance: float,
                    min_track_score: float = 0.0, calibs: Mapping | None = None,
                    with_amota: bool = False) -> dict[str, dict]:
    """Per-class MOTA / IDF1 / id switches of the tracker's output against ground truth with track ids; with
    ``with_amota`` also nuScenes-style ``AMOTA`` (:func:`m3det.evaluation.tracking.amota`, the same pairing; each
    box scored with its track's score, so a track's score is the mean of its per-frame track scores).

    Hypotheses are the output tracks (matched and coasted) whose ``track_score`` is at least
    ``min_track_score``, matched to ground truth by BEV centre distance <= ``max_distance`` metres in each frame's
    radar frame (:func:`m3det.evaluation.tracking.clear_metrics` on boxes with z set to 0). A class without
    ground truth gets None for MOTA and IDF1. With ``calibs`` (``{frame_id: Calibration}``) both sides are
    restricted to the protocol's annotated area (:func:`m3det.evaluation.filters.detection_mask`), where labels
    exist.
    """
    from m3det.evaluation import tracking as mot
    from m3det.evaluation.filters import detection_mask

    classes = list(cfg.data.classes)
    per_class = {}
    for ci, name in enumerate(classes):
        seq_gt, seq_hyp = [], []
        for ft in frames:
            o = ft.output
            g = gt[ft.frame_id].with_names_in([name])
            keep = (o.labels == ci) & (o.track_scores >= min_track_score)
            hyp = Boxes3D(o.boxes_ego[keep], np.full(int(keep.sum()), name, dtype=object),
                          scores=o.track_scores[keep], track_ids=o.track_ids[keep])
            if calibs is not None:
                calib = calibs[ft.frame_id]
                g = g.select(detection_mask(g, calib, cfg.data, cfg.evaluation))
                hyp = hyp.select(detection_mask(hyp, calib, cfg.data, cfg.evaluation))
            seq_gt.append((ft.clip, _bev_only(g)))
            seq_hyp.append((ft.clip, _bev_only(hyp)))
        m = mot.clear_metrics(seq_gt, seq_hyp, max_distance)
        if with_amota:
            m["AMOTA"] = mot.amota(seq_gt, seq_hyp, max_distance)["AMOTA"]
        per_class[name] = {k: (None if isinstance(v, float) and np.isnan(v) else v) for k, v in m.items()}
    return per_class


def _bev_only(boxes: Boxes3D) -> Boxes3D:
    """The boxes with z = 0, so that a centre distance is the BEV centre distance."""
    out = boxes.select(np.arange(len(boxes)))
    out.boxes[:, 2] = 0.0
    return out


def continued_detections(frames: list[FrameTracks], detections: Mapping[str, TrackerDetections], cfg,
                         calibs: Mapping, ds=None) -> tuple[dict[str, Boxes3D], int]:
    """``({frame_id: Boxes3D}, continued)``: each tracked frame's radar-frame detections and, with
    ``cfg.tracking.continuation.enabled``, the coasting tracks it outputs beside them
    (:func:`m3det.tracking.continuation.continuation`) scoring at least ``model.head.score_threshold``; with
    ``cfg.tracking.rescoring.enabled`` all of them rescored (:func:`rescored_scores`: needs ``ds``); then through the
    protocol's output filter (``calibs``: ``{frame_id: Calibration}``) as every detection writer does. ``continued``
    counts the continued boxes kept. The tracker-only counterpart of the stream's continuation and rescoring."""
    from m3det.evaluation.filters import detection_mask
    from m3det.tracking.continuation import continuation

    classes = np.asarray(cfg.data.classes, dtype=object)
    merged: dict[str, TrackerDetections] = {}
    for ft in frames:
        det = detections[ft.frame_id]
        boxes, labels, scores = det.boxes, det.labels, det.scores
        if cfg.tracking.continuation.enabled:
            c = continuation(ft.output, det.boxes, det.labels, cfg.tracking.continuation)
            keep = c.scores >= cfg.model.head.score_threshold
            boxes = np.concatenate([boxes, c.boxes[keep]])
            labels = np.concatenate([labels, c.labels[keep]])
            scores = np.concatenate([scores, c.scores[keep]])
        merged[ft.frame_id] = TrackerDetections(boxes, scores, labels)
    if cfg.tracking.rescoring.enabled:
        if ds is None:
            raise ValueError("rescoring runs a tracker over the clips: pass the dataset (ds)")
        rescored = rescored_scores(ds, merged, cfg)
        merged = {f: TrackerDetections(d.boxes, rescored[f], d.labels) for f, d in merged.items()}
    out, continued = {}, 0
    for ft in frames:
        d = merged[ft.frame_id]
        b = Boxes3D(d.boxes, classes[d.labels], scores=d.scores)
        mask = detection_mask(b, calibs[ft.frame_id], cfg.data, cfg.evaluation)
        continued += int(mask[len(detections[ft.frame_id].scores):].sum())
        out[ft.frame_id] = b.select(mask)
    return out, continued


def rescored_scores(ds, detections: Mapping[str, TrackerDetections], cfg) -> dict[str, np.ndarray]:
    """``{frame_id: [N] scores}``: every frame's boxes rescored by ``tracking.rescoring`` from the tracks a second
    tracker (:func:`m3det.tracking.rescoring.output_tracking`) follows them on, clip by clip (as :func:`run_tracker`
    does: the stream also restarts at a time gap within a clip)."""
    from m3det.tracking.rescoring import output_tracking, rescore

    out_cfg = cfg.model_copy(update={"tracking": output_tracking(cfg.tracking)})
    return {ft.frame_id: rescore(detections[ft.frame_id].scores, ft.output, cfg.tracking.rescoring.weight)
            for ft in run_tracker(ds, detections, out_cfg)}


def write_continued_detections(ds, frames: list[FrameTracks], detections: Mapping[str, TrackerDetections], cfg,
                               folder: str | Path, protected: Sequence[str | Path] = (), owned: bool = False) -> int:
    """Write :func:`continued_detections` of ``frames`` as ``folder/<frame_id>.txt`` (camera-frame KITTI lines, the
    calibration of each frame read from ``ds``); returns the number of continued boxes written. Files of other
    frames are left; only files m3det wrote are replaced; ``protected`` (and the dataset's folders) are never
    written to (``owned``: :func:`m3det.evaluation.det_folder.write_detection_folder`)."""
    from m3det.evaluation.det_folder import write_detection_folder

    calibs = {ft.frame_id: ds.read_calib(ft.frame_id) for ft in frames}
    boxes, continued = continued_detections(frames, detections, cfg, calibs, ds)
    write_detection_folder(folder, {fid: (b, calibs[fid]) for fid, b in boxes.items()},
                           [*ds.source_folders(), *protected], owned=owned, prune=False)
    return continued
