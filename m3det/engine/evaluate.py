"""Run a detector over a split, write KITTI detection files, score them with the configured protocol.

One path for ``m3det eval`` and the validation inside ``m3det train``:

1. predict: every frame of the split through the eval pipeline and the model; detections at or above
   ``model.head.score_threshold`` (a stream with ``tracking.rescoring`` rescores them after that cut), mapped back
   to the frame's original radar frame (``radar_aug`` undone);
2. filter: the protocol's output filter (:func:`m3det.evaluation.filters.filter_detections`);
3. write: one ``<frame_id>.txt`` per evaluated frame, empty when nothing was detected
   (:func:`m3det.evaluation.kitti_format.write_detections`, readable by the official devkits); only files m3det
   wrote there are replaced (:mod:`m3det.evaluation.det_folder`);
4. score: the files are read back and scored against the frames' label files exactly as ``m3det score`` does
   (:func:`m3det.evaluation.scoring.score_labels`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from m3det.config import Config
from m3det.data.dataset import KittiLayoutDataset
from m3det.data.pipeline import Pipeline
from m3det.engine.amp import autocast_context
from m3det.engine.frames import FrameDataset, SkipLog, make_loader, no_label_file
from m3det.engine.sampler import EpochBatchSampler
from m3det.errors import DataError
from m3det.evaluation.filters import filter_detections
from m3det.evaluation.det_folder import write_detection_folder
from m3det.evaluation.kitti_format import read_label_folder
from m3det.evaluation.scoring import ScoreReport, score_labels
from m3det.geometry.boxes import wrap_angle
from m3det.geometry.transforms import transform_boxes
from m3det.structures import Batch, Boxes3D, Detections

__all__ = ["PredictFn", "stage1_predict", "to_frame_boxes", "predict_frames", "write_frame_detections",
           "EvalReport", "headline", "evaluate_split"]

PredictFn = Callable[[nn.Module, Batch], Detections]
"""A stage's inference: model and batch -> the batch's decoded detections."""
SCORED = "to score against"
"""Why an evaluated frame needs its label file (the message of a frame without one)."""


def stage1_predict(model: nn.Module, batch: Batch) -> Detections:
    """Stage 1: the baseline's post-processed detections."""
    out = model(batch, decode=True)
    return out.detections


def to_frame_boxes(dets: Detections, radar_aug: torch.Tensor, classes: Sequence[str]) -> Boxes3D:
    """One sample's detections -> :class:`Boxes3D` in the original radar frame.

    ``radar_aug`` (``[4, 4]``, a similarity: flip, rotation, uniform scale, translation) is undone: centres and
    headings by its inverse, sizes divided by its scale.
    """
    A = radar_aug.detach().double().cpu().numpy()
    inv = np.linalg.inv(A)
    boxes = dets.boxes.detach().double().cpu().numpy().reshape(-1, 7)
    scale = float(np.cbrt(abs(np.linalg.det(A[:3, :3]))))
    out = transform_boxes(inv, boxes)
    out[:, 3:6] = boxes[:, 3:6] / scale
    out[:, 6] = wrap_angle(out[:, 6])
    labels = dets.labels.cpu().numpy()
    names = np.asarray([classes[int(i)] for i in labels], dtype=object)
    return Boxes3D(out, names, scores=dets.scores.detach().double().cpu().numpy())


@torch.no_grad()
def predict_frames(model: nn.Module, ds: KittiLayoutDataset, frame_ids: Sequence[str], cfg: Config,
                   device: torch.device, predict: PredictFn = stage1_predict, skip: SkipLog | None = None,
                   progress: bool = True, desc: str = "eval", labels_for: str | None = None,
                   ) -> dict[str, tuple[Boxes3D, object]]:
    """``{frame_id: (boxes above the score threshold, original calibration)}`` for the frames that loaded.

    Bad frames follow ``data.on_error`` (``skip`` records them in ``skip``); with ``labels_for``
    (:class:`FrameDataset`), so does a frame without a label file.
    """
    skip = skip if skip is not None else SkipLog(cfg.data.on_error)
    by_frames = getattr(predict, "predict_frames", None)
    if by_frames is not None:  # a stage that runs the frames itself, one by one in clip order (stage 2 streams)
        return by_frames(model, ds, frame_ids, cfg, device, skip, progress, desc)
    pipeline = Pipeline(cfg, train=False)
    dataset = FrameDataset(ds, frame_ids, pipeline, cfg.training.seed, labels_for)
    sampler = EpochBatchSampler(len(dataset), cfg.training.eval_batch_size, cfg.training.seed, 0, shuffle=False)
    loader = make_loader(dataset, sampler, cfg.training.num_workers, cfg.training.seed)
    was_training = model.training
    model.eval()
    thr = cfg.model.head.score_threshold
    classes = list(cfg.data.classes)
    out: dict[str, tuple[Boxes3D, object]] = {}
    try:
        for loaded in tqdm(loader, desc=desc, total=len(sampler), disable=not progress, leave=False,
                           dynamic_ncols=True):
            skip.handle(loaded.errors)
            if loaded.batch is None:
                continue
            batch = loaded.batch.to(device)
            with autocast_context(cfg.training.amp, device):
                dets = predict(model, batch).above(thr)
            for b, meta in enumerate(batch.meta):
                out[meta.frame_id] = (to_frame_boxes(dets.for_sample(b), batch.radar_aug[b], classes), meta.calib)
    finally:
        model.train(was_training)
    return out


def write_frame_detections(out_dir: str | Path, predictions: dict[str, tuple[Boxes3D, object]], cfg: Config,
                           protocol: str | None = None, protected: Sequence[str | Path] = (),
                           owned: bool = False) -> dict[str, int]:
    """Filter each frame's boxes for the protocol and write ``out_dir/<frame_id>.txt``; ``{frame_id: kept}``.

    The files m3det wrote there before for frames not in ``predictions`` are removed: the evaluated frames are the
    files. Files m3det did not write are never touched (``protected``, ``owned``:
    :func:`m3det.evaluation.det_folder.write_detection_folder`).
    """
    filtered = {fid: (filter_detections(boxes, calib, cfg.data, cfg.evaluation, protocol), calib)
                for fid, (boxes, calib) in predictions.items()}
    write_detection_folder(out_dir, filtered, protected, owned)
    return {fid: len(boxes) for fid, (boxes, _) in filtered.items()}


@dataclass
class EvalReport:
    """A scored split: the protocol's report plus what it was computed from."""

    score: ScoreReport
    det_dir: Path
    num_frames: int
    num_detections: int
    seconds: float
    skipped: SkipLog = field(default_factory=SkipLog)

    @property
    def headline(self) -> dict[str, float]:
        return headline(self.score)


def headline(score: ScoreReport) -> dict[str, float]:
    """The numbers a run is judged by: 3D and BEV mAP (VoD: entire area, plus the driving corridor) and 3D AP
    per class, in percent."""
    r = score.result
    if score.protocol == "vod":
        ea = r["entire_area"]
        out = {"mAP_3d": ea["mAP_3d"], "mAP_bev": ea["mAP_bev"], "roi_mAP_3d": r["roi"]["mAP_3d"],
               "roi_mAP_bev": r["roi"]["mAP_bev"]}
        for k, v in ea.items():
            if k.endswith("_3d_all"):
                out[f"AP_3d_{k[:-len('_3d_all')]}"] = v
        return out
    out = {"mAP_3d": r["3d"]["mAP"], "mAP_bev": r["bev"]["mAP"]}
    out.update({f"AP_3d_{k}": v for k, v in r["3d"].items() if k != "mAP"})
    return out


def evaluate_split(model: nn.Module, ds: KittiLayoutDataset, frame_ids: Sequence[str], cfg: Config,
                   device: torch.device, det_dir: str | Path, predict: PredictFn = stage1_predict,
                   progress: bool = True, desc: str = "eval", owned: bool = False) -> EvalReport:
    """Predict, filter, write and score a split (module docstring). ``owned``: ``det_dir`` is part of a run folder
    (:func:`m3det.evaluation.det_folder.check_detection_folder`).

    Raises:
        DataError: a bad frame under ``on_error: raise``; a frame without a label file; no frame left to score.
        OutputError: ``det_dir`` is one of the dataset's folders or holds files m3det did not write.
    """
    t0 = time.perf_counter()
    skip = SkipLog(cfg.data.on_error)
    # the ground truth first, so that a bad label file stops the run (or is skipped) before any prediction (the
    # stream reads no label file; stage 1's batches carry the labels, read again, that a test's oracle predicts from)
    gt, malformed = {}, set()
    for fid in frame_ids:
        try:
            labels = ds.raw_labels(fid)
        except DataError as exc:
            skip.handle([(fid, exc.site, exc.problem)])
            malformed.add(fid)
            continue
        if labels is None:
            skip.handle([(fid, *no_label_file(ds, fid, SCORED))])
            continue
        gt[fid] = labels
    # a stage that streams the frames itself (stage 2) still streams the unlabelled ones: later frames' history
    streams = getattr(predict, "predict_frames", None) is not None
    wanted = [f for f in frame_ids if (f not in malformed if streams else f in gt)]
    preds = predict_frames(model, ds, wanted, cfg, device, predict, skip, progress, desc, SCORED)
    preds = {f: p for f, p in preds.items() if f in gt}
    if not preds:
        raise DataError(ds.root, f"no frame of the {len(frame_ids)} requested could be evaluated")
    kept = write_frame_detections(det_dir, preds, cfg, protected=ds.source_folders(), owned=owned)
    det = read_label_folder(det_dir, sorted(preds), require_score=True)
    score = score_labels(gt, det, cfg.evaluation.protocol, cfg.evaluation)
    return EvalReport(score=score, det_dir=Path(det_dir), num_frames=len(preds), num_detections=sum(kept.values()),
                      seconds=time.perf_counter() - t0, skipped=skip)
