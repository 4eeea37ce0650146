"""Inference over one clip: KITTI detection files plus BEV and camera-image overlay PNGs per frame.

``OUT/detections/<frame_id>.txt`` (filtered for the protocol, as :mod:`m3det.engine.evaluate` writes them),
``OUT/bev/<frame_id>.png`` and ``OUT/image/<frame_id>.png`` (radar points coloured by compensated velocity,
ground truth green where the frame has labels, predictions red).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from m3det.config import Config
from m3det.data.dataset import KittiLayoutDataset
from m3det.data.sequences import Clip
from m3det.engine.evaluate import PredictFn, predict_frames, stage1_predict, write_frame_detections
from m3det.engine.frames import SkipLog
from m3det.errors import DataError
from m3det.evaluation.filters import filter_detections
from m3det.structures import Boxes3D, Frame
from m3det.viz.bev import render_bev
from m3det.viz.image import render_image

__all__ = ["VELOCITY_FEATURE", "InferReport", "find_clip", "training_class_labels", "infer_clip"]

VELOCITY_FEATURE = "v_r_compensated"
LISTED_CLIPS = 10


@dataclass
class InferReport:
    clip: str
    frames: int
    detections: int
    seconds: float
    out_dir: Path
    skipped: SkipLog = field(default_factory=SkipLog)
    unlabelled: dict[str, str] = field(default_factory=dict)
    """Frames drawn without their ground truth, with why (a label file that does not read)."""


def find_clip(ds: KittiLayoutDataset, name: str) -> Clip:
    """The clip called ``name`` (DataError listing some names when there is none)."""
    clips = ds.clips()
    for c in clips:
        if c.name == name:
            return c
    names = [c.name for c in clips if len(c.frame_ids) > 1] or [c.name for c in clips]
    shown = ", ".join(names[:LISTED_CLIPS]) + (" ..." if len(names) > LISTED_CLIPS else "")
    raise DataError(ds.root, f"no clip named {name!r} (clips: {shown})")


def training_class_labels(frame: Frame, cfg: Config) -> Boxes3D | None:
    """The frame's labels of the training classes (after ``data.class_map``), or None without labels."""
    if frame.labels is None:
        return None
    names = np.asarray([cfg.data.class_map.get(str(n), str(n)) for n in frame.labels.names], dtype=object)
    keep = np.isin(names.astype(str), list(cfg.data.classes))
    out = frame.labels.select(keep)
    out.names = names[keep]
    return out


def _draw(frame: Frame, pred: Boxes3D, cfg: Config, out_dir: Path) -> None:
    gt = training_class_labels(frame, cfg)
    feats = tuple(frame.point_features)
    velocity = frame.feature(VELOCITY_FEATURE) if VELOCITY_FEATURE in feats else None
    x0, y0, _, x1, y1, _ = cfg.data.point_cloud_range
    render_bev(out_dir / "bev" / f"{frame.frame_id}.png", (x0, y0, x1, y1), frame.points[:, :2], velocity, gt, pred,
               title=f"{frame.clip} / {frame.frame_id}")
    if frame.image is not None:
        render_image(out_dir / "image" / f"{frame.frame_id}.png", frame.image, frame.calib, frame.points[:, :3],
                     velocity, gt, pred)


def infer_clip(model: nn.Module, ds: KittiLayoutDataset, clip_name: str, cfg: Config, device: torch.device,
               out_dir: str | Path, predict: PredictFn = stage1_predict, progress: bool = True) -> InferReport:
    """Detect every frame of a clip and write the files listed in the module docstring."""
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    clip = find_clip(ds, clip_name)
    skip = SkipLog(cfg.data.on_error)
    preds = predict_frames(model, ds, clip.frame_ids, cfg, device, predict, skip, progress, desc=f"infer {clip.name}")
    kept = write_frame_detections(out_dir / "detections", preds, cfg, protected=ds.source_folders())
    unlabelled: dict[str, str] = {}
    for fid in tqdm(sorted(preds), desc="draw", disable=not progress, leave=False, dynamic_ncols=True):
        boxes, calib = preds[fid]
        frame = ds.read(fid, labels=False)
        try:  # the ground truth is only drawn: a malformed label file costs its frame the green boxes only
            frame.labels = ds.read_frame_labels(fid, frame.calib)[0]
        except DataError as exc:
            unlabelled[fid] = str(exc)
        _draw(frame, filter_detections(boxes, calib, cfg.data, cfg.evaluation), cfg, out_dir)
    return InferReport(clip.name, len(preds), sum(kept.values()), time.perf_counter() - t0, out_dir, skip,
                       unlabelled)
