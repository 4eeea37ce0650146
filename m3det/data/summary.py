"""Summaries of a frame or a whole dataset (what ``m3det inspect`` prints), as JSON-ready dicts."""

from __future__ import annotations

from collections import Counter
from typing import Sequence

import numpy as np

from m3det.data.dataset import KittiLayoutDataset
from m3det.geometry.boxes import image_boxes_from_camera, radar_to_camera_boxes
from m3det.structures import Frame

__all__ = ["reprojection_errors", "frame_summary", "dataset_summary"]


def reprojection_errors(frame: Frame, classes: Sequence[str], clip_to_image: bool) -> np.ndarray:
    """``[K]`` pixel error of each label of ``classes``: the largest of the 4 coordinate differences between
    its 2D box and the P2 projection of its 3D box (clipped to the image when ``clip_to_image`` and the
    image size is known, as VoD's label boxes are).
    """
    if frame.labels is None:
        return np.zeros(0)
    labels = frame.labels.with_names_in(list(classes))
    loc, hwl, ry = radar_to_camera_boxes(labels.boxes, frame.calib.T_camera_radar)
    size = frame.calib.image_size if clip_to_image else None
    projected = image_boxes_from_camera(loc, hwl, ry, frame.calib.P2, size)
    return np.abs(projected - labels.boxes_2d).max(axis=1) if len(labels) else np.zeros(0)


def _range(values: np.ndarray) -> list[float] | None:
    return [float(values.min()), float(values.max())] if len(values) else None


def frame_summary(ds: KittiLayoutDataset, frame_id: str, classes: Sequence[str]) -> dict:
    """Points, feature ranges, labels and the label reprojection error of one frame."""
    frame = ds.read(frame_id)
    clip = ds.clip_of(frame.frame_id)
    clipped = ds.label_boxes_clipped and frame.calib.image_size is not None
    err = reprojection_errors(frame, classes, clipped)
    return {
        "frame_id": frame.frame_id,
        "clip": frame.clip,
        "clip_parent": clip.parent,
        "split": clip.split,
        "lighting": frame.lighting,
        "time_s": frame.time,
        "num_points": int(len(frame.points)),
        "point_features": {name: _range(frame.points[:, i]) for i, name in enumerate(frame.point_features)},
        "labels": frame.labels.counts() if frame.labels is not None else None,
        "image_size": list(frame.calib.image_size) if frame.calib.image_size else None,
        "has_pose": frame.pose is not None,
        "reprojection_error_px": {
            "mean": float(err.mean()) if len(err) else None,
            "max": float(err.max()) if len(err) else None,
            "boxes": int(len(err)),
            "classes": list(classes),
            "clipped": bool(clipped),
        },
    }


def dataset_summary(ds: KittiLayoutDataset) -> dict:
    """Frame, clip, point and label counts of a dataset (points from file sizes; labels parsed)."""
    ids = ds.frame_ids()
    counts = np.array([ds.num_points(f) for f in ids])
    clips = ds.clips()
    labels: Counter[str] = Counter()
    labelled = 0
    for f in ids:
        raw = ds.raw_labels(f, check_field2=False)  # class counts only
        if raw is not None:
            labelled += 1
            labels.update(str(n) for n in raw.names)
    lighting: Counter[str] = Counter()
    splits: Counter[str] = Counter()
    for c in clips:
        lighting[c.lighting or "unknown"] += len(c)
        splits[c.split or "unknown"] += len(c)
    lengths = np.array([len(c) for c in clips])
    return {
        "dataset": ds.kind,
        "root": str(ds.root),
        "frames": len(ids),
        "labelled_frames": labelled,
        "clips": len(clips),
        "listed_clips": len({c.parent for c in clips}),
        "frames_per_clip": {"min": int(lengths.min()), "median": float(np.median(lengths)), "max": int(lengths.max())},
        "points_per_frame": {"min": int(counts.min()), "median": float(np.median(counts)), "max": int(counts.max())},
        "point_features": list(ds.point_features),
        "labels": dict(sorted(labels.items())),
        "lighting": dict(sorted(lighting.items())),
        "splits": dict(sorted(splits.items())),
        "sidecar": str(ds.sidecar.path) if ds.sidecar else None,
    }
