"""Streaming M3Detection: stage 1 once per frame, the tracker, the memory bank, stage 2 (DESIGN §1).

:class:`M3Detector` is the stage-2 model (a frozen stage 1 and :class:`~m3det.models.m3.second_stage.SecondStage`,
one checkpoint) and its online loop. Per frame, :meth:`M3Detector.step`:

1. runs the eval pipeline and stage 1 on the frame alone (its only stage-1 call);
2. starts a new clip when the frame's clip differs from the last one's or the time gap rule of the bank says so
   (:func:`starts_new_clip`): the bank and the tracker are reset together;
3. tracks stage 1's detections (:class:`ClipTracker`), pushes F_G, F_L, points and the tracker's record into the
   :class:`~m3det.tracking.memory_bank.MemoryBank`;
4. assembles the trajectories over the bank (:func:`~m3det.tracking.assemble.assemble_trajectories`, the one
   assembly path), crops the bank's maps at the current step, runs stage 2's branches on that step
   (:meth:`~m3det.models.m3.second_stage.SecondStage.step_features`) and keeps the result in the bank; the earlier
   steps are read back from the frames that kept them (each was its frame's current step), then MSTR, the
   fusion and the head run on the current F_G;
5. with ``tracking.continuation``, appends the established coasting tracks' predictions;
6. with ``tracking.rescoring``, rescores the boxes from their output tracks' pasts (a second tracker).

History frames are never run through stage 1 again, nor (but for control (c), which reads other tracks' steps)
through stage 2's per-step branches.
:class:`StreamPredict` runs a split (``m3det eval``, validation, ``m3det infer``) through this loop, clip by clip
in time order (:func:`stream_order`).
The stage-2 cache (:mod:`m3det.engine.cache`) runs steps 1-3 with the same :class:`ClipTracker` and
:func:`starts_new_clip`, so training sees the records streaming makes (on the frames that ``cache.camera_dropout``
and ``cache.point_dropout`` degrade, those of the degraded frame, on purpose).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from m3det.config import Config
from m3det.data.pipeline import Pipeline, collate
from m3det.engine.amp import autocast_context
from m3det.engine.evaluate import to_frame_boxes
from m3det.engine.frames import SkipLog
from m3det.engine.timing import NO_TIMER, PartTimer
from m3det.errors import DataError
from m3det.geometry.bev import fg_grid
from m3det.models.anchor_head import HeadPredictions
from m3det.models.baseline import build_detector
from m3det.models.m3.second_stage import SecondStage
from m3det.structures import Batch, BaselineOutput, Boxes3D, Detections, Frame, TrajectoryBatch
from m3det.tracking.assemble import assemble_trajectories
from m3det.tracking.ego_motion import WorldFrame
from m3det.tracking.memory_bank import BankFrame, MemoryBank
from m3det.tracking.records import FrameTracks
from m3det.tracking.continuation import continuation
from m3det.tracking.rescoring import output_tracking, rescore
from m3det.tracking.tracker import Tracker, TrackerDetections, TrackerFrameOutput

__all__ = ["stream_order", "starts_new_clip", "tracker_detections", "without_targets", "ClipTracker",
           "M3Detector", "StreamPredict", "stream_predict"]


def stream_order(ds, frame_ids: Sequence[str]) -> list[tuple[str, list[str]]]:
    """The frames as streams: ``[(clip name, its frames of ``frame_ids`` in time order)]`` in the dataset's clip
    order. Every frame is in exactly one clip, so a clip is the unit that is never split (cache sharding)."""
    wanted = set(frame_ids)
    if len(wanted) != len(frame_ids):
        raise DataError(ds.root, "the frame list names a frame twice")
    out = []
    for clip in ds.clips():
        fids = [f for f in clip.frame_ids if f in wanted]
        if fids:
            out.append((clip.name, fids))
    return out


def starts_new_clip(prev: tuple[str, float] | None, clip: str, t: float, max_gap_s: float) -> bool:
    """Whether a frame of ``clip`` at ``t`` starts a new stream after the frame ``prev = (clip, time)``: another
    clip, more than ``max_gap_s`` later, or earlier (the memory bank's own rule plus the clip name)."""
    if prev is None:
        return True
    dt = float(t) - prev[1]
    return clip != prev[0] or dt > max_gap_s or dt < 0


def tracker_detections(dets: Detections) -> TrackerDetections:
    """One frame's stage-1 detections (its sensor frame: the eval pipeline does not augment) for the tracker:
    boxes, scores and classes only."""
    return TrackerDetections(dets.boxes.detach().double().cpu().numpy(), dets.scores.detach().double().cpu().numpy(),
                             dets.labels.detach().cpu().numpy())


def without_targets(batch: Batch) -> Batch:
    """The batch without its labels: stage 1 then computes no losses (frozen, it only provides features)."""
    return replace(batch, gt_boxes=None, gt_labels=None, gt_valid=None)


def black_image_if_missing(frame: Frame, cfg: Config) -> Frame:
    """``frame``, or, when the camera branch needs an image it lacks and ``data.stream_missing_image`` is ``black``,
    a copy with an all-black ``[H, W, 3]`` image of its calibration's size (else ``data.image_size``): a camera that
    fails for a frame must not stop the stream. Streaming and the stage-2 cache both call this, so training sees the
    same frames (and tracker records) that streaming makes."""
    needs = cfg.model.detector == "camera_radar" and cfg.model.camera.enabled
    if frame.image is not None or not needs or cfg.data.stream_missing_image != "black":
        return frame
    size = frame.calib.image_size or cfg.data.image_size
    if size is None:
        raise DataError(f"frame {frame.clip}/{frame.frame_id}", "the frame has no image, and neither its "
                        "calibration nor data.image_size gives the size of a black one to stream on with")
    return frame.replace(image=np.zeros((int(size[1]), int(size[0]), 3), dtype=np.uint8))


class ClipTracker:
    """The tracker of one stream with its world frame, reset at clip starts (:func:`starts_new_clip`).

    Args:
        cfg: the full config (``tracking``, F_G's grid, ``data.max_gap_s``).
    """

    def __init__(self, cfg: Config):
        self.tracker = Tracker(cfg.tracking, fg_grid(cfg))
        self.world = WorldFrame(cfg.tracking.world_frame, cfg.tracking)
        self.max_gap_s = cfg.data.max_gap_s
        self.last: tuple[str, float] | None = None
        self.output: TrackerFrameOutput | None = None
        """The tracker's full output of the last tracked frame (the record keeps only what stage 2 reads)."""

    def reset(self) -> None:
        self.tracker.reset()
        self.world.reset()
        self.last = None
        self.output = None

    def begins_clip(self, frame: Frame) -> bool:
        """Whether ``frame`` starts a new clip after the last tracked frame (then :meth:`step` resets first)."""
        return starts_new_clip(self.last, frame.clip, frame.time, self.max_gap_s)

    def step(self, frame: Frame, dets: Detections) -> FrameTracks:
        """Track ``frame`` (the raw frame: the world frame may need its radar points) given its detections."""
        if self.begins_clip(frame):
            self.reset()
        out = self.tracker.step(tracker_detections(dets), frame.time, self.world.pose(frame))
        self.last = (frame.clip, float(frame.time))
        self.output = out
        return FrameTracks.from_tracker_output(out)


@dataclass
class _Stream:
    """The online state of one :class:`M3Detector` (not part of its weights)."""

    pipeline: Pipeline
    tracker: ClipTracker
    bank: MemoryBank
    shares_head: bool
    """:meth:`M3Detector.shares_head` when the stream started: the weights stay frozen while it lasts (the bank's
    kept step features assume it too), so the comparison is made once per stream, not per frame."""
    rescorer: Tracker | None = None
    """The tracker of the output boxes (``tracking.rescoring``; None when off). It follows the stream's tracker:
    reset at the same clip starts, stepped in the same world frame."""
    missing_images: int = 0
    """Frames given without an image that streamed on with a black one (``data.stream_missing_image: black``)."""


class M3Detector(nn.Module):
    """Stage 1 (frozen) and stage 2: the model a stage-2 checkpoint holds, and its streaming loop.

    Stage 1 stays in eval mode with ``requires_grad`` off whatever :meth:`train` is asked; only stage 2 trains.
    """

    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        self.stage1 = build_detector(cfg)
        self.stage2 = SecondStage.from_stage1(cfg, self.stage1)
        self.stage1.requires_grad_(False)
        self.stage1.eval()
        self.stage2.head.requires_grad_(cfg.model.stage2.train_head)
        self._stream: _Stream | None = None

    def load_stage1(self, state: dict, source: str = "stage-1 checkpoint") -> None:
        """Load stage 1's weights (strict) and restart stage 2's head from stage 1's head."""
        from m3det.engine.checkpoint import load_model_state

        load_model_state(self.stage1, state, source=source)
        self.stage2.head.load_state_dict(self.stage1.head.state_dict())
        self._stream = None  # a stream assumes the weights it started with

    def train(self, mode: bool = True) -> "M3Detector":
        super().train(mode)
        self.stage1.eval()
        return self

    @property
    def device(self) -> torch.device:
        return next(self.stage2.parameters()).device

    # ------------------------------------------------------------------------------------------ training
    def forward(self, batch) -> HeadPredictions:
        """Stage-2 head predictions of a :class:`~m3det.engine.stage2_data.Stage2Batch` (the cache's history).

        The current F_G comes from the cache (``cache.full_maps``) or from the frozen stage 1 on the current frames.
        """
        current = batch.current_global
        if current is None:
            with torch.no_grad():
                current = self.stage1(without_targets(batch.frames), decode=False).global_bev
        traj, crops = batch.traj, batch.crops
        dropout = self.cfg.model.stage2.train_current_dropout
        if self.training and dropout > 0:
            from m3det.engine.stage2_data import hide_current_frame

            current, traj, crops, _ = hide_current_frame(current, traj, crops, self.stage2.fusion.grid, dropout)
        base = None
        if self.cfg.model.stage2.stage1_outside_tracks:  # stage 1's predictions wherever no track is fused
            with torch.no_grad():
                base = self.stage1.head(current)
        return self.stage2(current, traj, crops, batch.radar, base=base)

    # ----------------------------------------------------------------------------------------- streaming
    def reset(self) -> None:
        """Forget the stream: the next :meth:`step` starts a clip (empty bank, fresh tracker). Call it after
        changing the weights: a stream assumes them frozen."""
        tracking = self.cfg.tracking
        rescorer = Tracker(output_tracking(tracking), fg_grid(self.cfg)) if tracking.rescoring.enabled else None
        self._stream = _Stream(Pipeline(self.cfg, train=False), ClipTracker(self.cfg), MemoryBank.from_config(self.cfg),
                               self.shares_head(), rescorer)

    @property
    def bank(self) -> MemoryBank | None:
        """The memory bank of the stream (None before the first :meth:`step` or :meth:`reset`)."""
        return None if self._stream is None else self._stream.bank

    @property
    def clip_tracker(self) -> ClipTracker | None:
        return None if self._stream is None else self._stream.tracker

    @property
    def missing_images(self) -> int:
        """Frames of the stream that had no image and ran with a black one (0 before the first :meth:`step`)."""
        return 0 if self._stream is None else self._stream.missing_images

    def _with_image(self, frame: Frame) -> Frame:
        out = black_image_if_missing(frame, self.cfg)
        if out is not frame:
            self._stream.missing_images += 1
        return out

    @torch.no_grad()
    def step_outputs(self, frame: Frame, timer: PartTimer | None = None) -> tuple[Detections, Batch, BaselineOutput]:
        """:meth:`step` in the model's current mode (eval for inference), also returning the frame's pipeline batch
        and its stage-1 output. ``timer`` (``m3det bench speed``) times the step's parts. The memory bank holds the
        output's F_G and F_L as they are (no copy): do not modify them in place."""
        if self._stream is None:
            self.reset()
        st = self._stream
        t = timer or NO_TIMER
        with t("pipeline"):
            frame = self._with_image(frame)
            batch = collate([st.pipeline(frame.replace(labels=None))]).to(self.device)  # DataError: nothing changed
        with t("stage 1"):
            output = self.stage1(batch, decode=False)  # the frame's one stage-1 call
        with t("stage-1 NMS (tracker threshold)"):
            output = replace(output, detections=self.stage1.head.detect(output.predictions))
        with t("tracker"):
            if st.tracker.begins_clip(frame):
                st.bank.reset()
                if st.rescorer is not None:
                    st.rescorer.reset()
            tracks = st.tracker.step(frame, output.detections)
        with t("memory bank"):
            encoder = self.stage2.radar_encoder  # its pillar map of a frame is computed once, as the frame enters
            radar_map = None if encoder is None else encoder.frame_map(batch.points, tuple(batch.point_features))
            st.bank.push(BankFrame.from_batch(batch, output, tracks, radar_map=radar_map))
        with t("trajectories and crops"):
            traj = assemble_trajectories(st.bank, self.cfg.tracking, self.cfg.model.stage2.num_frames)
            # Each earlier step was some frame's current step, computed then and kept in the bank: only the
            # current step is cropped and run through the branches (control (c) reads other tracks' steps).
            keep = not self.cfg.model.stage2.control_shuffle_history
            if keep:  # the current step reads the newest frame's maps alone, slot 0 of their one-slot views
                now = traj.steps(slice(-1, None))
                now = replace(now, history_slot=torch.zeros_like(now.history_slot))
                global_maps, local_maps, radar_maps = st.bank.newest_maps()
            else:  # control (c): see m3det.engine.stage2_data
                now, global_maps, local_maps, radar_maps = traj, st.bank.global_maps(), st.bank.local_maps(), None
            crops = self.stage2.crop(now, global_maps, local_maps)
            if not keep:
                from m3det.engine.stage2_data import shuffle_generator, shuffle_history

                traj, crops = shuffle_history(traj, crops, shuffle_generator(self.cfg.training.seed, frame.frame_id))
                now, radar_maps = traj, st.bank.radar_maps()
        with t("stage 2"):
            base = output.predictions if st.shares_head or self.cfg.model.stage2.stage1_outside_tracks else None
            steps = self.stage2.step_features(now, crops, pillar_map=radar_maps)
            if keep:
                st.bank.keep_steps(traj.track_id, steps[:, 0])
                steps = st.bank.steps_of(traj.track_id, traj.ref_valid)
                if steps is None:  # a held frame kept none (its stage 2 failed): every step from its crops
                    steps = self.stage2.step_features(traj, self.stage2.crop(traj, st.bank.global_maps(),
                                                                             st.bank.local_maps()),
                                                      pillar_map=st.bank.radar_maps())
            if self.stage2.sparse_inference(base):
                pred, cells = None, self.stage2.fused_cells(output.global_bev, traj, steps=steps)
            else:
                pred = self.stage2(output.global_bev, traj, None, base=base, steps=steps)
        with t("stage-2 detection"):  # the head where it has not run yet, decoding, NMS
            dets = self.stage2.detect(pred) if pred is not None else self.stage2.detect_cells(output.global_bev, cells)
        if self.cfg.tracking.continuation.enabled:
            with t("track continuation"):
                dets = self._continue_tracks(dets, st.tracker.output, traj, frame.frame_id)
        if st.rescorer is not None:
            with t("track rescoring"):
                dets = self._rescore(dets, frame)
        return dets, batch, output

    def _rescore(self, dets: Detections, frame: Frame) -> Detections:
        """``dets`` rescored by ``tracking.rescoring`` from their output tracks' pasts. Control (c) rescores each box
        with the past of another box of the frame (a seeded random cycle over them)."""
        st = self._stream
        # the stream tracker's pose of the frame: one ego-motion estimate a frame
        out = st.rescorer.step(tracker_detections(dets), frame.time, st.tracker.output.pose)
        history_of = None
        if self.cfg.model.stage2.control_shuffle_history and len(dets) >= 2:
            from m3det.engine.stage2_data import history_cycle, shuffle_generator

            gen = shuffle_generator(self.cfg.training.seed, frame.frame_id, "rescoring")
            history_of = history_cycle(torch.zeros(len(dets), dtype=torch.int64), gen).numpy()
        scores = rescore(dets.scores.detach().double().cpu().numpy(), out,
                         self.cfg.tracking.rescoring.weight, history_of)
        return replace(dets, scores=torch.as_tensor(scores, dtype=dets.scores.dtype, device=dets.scores.device))

    def _continue_tracks(self, dets: Detections, out: TrackerFrameOutput, traj: TrajectoryBatch, frame_id: str
                         ) -> Detections:
        """``dets`` and the coasting tracks' predictions that ``tracking.continuation`` outputs beside them, down to
        the same score threshold. Control (c) judges each track by the past of the track whose history its stage 2
        read (:func:`~m3det.engine.stage2_data.history_sources` of this frame; a track outside the trajectories, or
        a frame where nothing moved, keeps its own)."""
        history_of = None
        if self.cfg.model.stage2.control_shuffle_history:
            from m3det.engine.stage2_data import history_sources, shuffle_generator

            src = history_sources(traj, shuffle_generator(self.cfg.training.seed, frame_id))
            if src is not None:
                row = {int(t): i for i, t in enumerate(out.track_ids)}
                history_of = np.arange(len(out.track_ids))
                ids = traj.track_id.cpu().numpy()
                for r, s in enumerate(src.cpu().numpy()):
                    history_of[row[int(ids[r])]] = row[int(ids[s])]
        c = continuation(out, dets.boxes.detach().cpu().numpy(), dets.labels.cpu().numpy(),
                         self.cfg.tracking.continuation, history_of)
        dev = dets.boxes.device
        extra = Detections(torch.as_tensor(c.boxes, dtype=dets.boxes.dtype, device=dev),
                           torch.as_tensor(c.scores, dtype=dets.scores.dtype, device=dev),
                           torch.as_tensor(c.labels, dtype=dets.labels.dtype, device=dev),
                           torch.as_tensor(out.bev_index[c.rows], dtype=torch.int64, device=dev),
                           torch.zeros(len(c), dtype=torch.int64, device=dev))
        return Detections.cat([dets, extra.above(self.cfg.model.head.score_threshold)])

    def shares_head(self) -> bool:
        """Whether stage 2's head holds stage 1's weights (``train_head: false``), so stage 1's raw predictions
        are stage 2's wherever the fused map equals F_G,t. Compared, not assumed: a checkpoint may have been
        trained with another setting."""
        a, b = self.stage1.head.state_dict(), self.stage2.head.state_dict()
        return all(torch.equal(a[k], b[k]) for k in a)

    def step(self, frame: Frame) -> Detections:
        """Detect one frame online from it and the memory bank: stage 2's decoded detections in the frame's radar
        frame (with ``tracking.continuation``, then the continued tracks' boxes), down to
        ``model.head.score_threshold`` (the evaluated set; with ``tracking.rescoring`` their scores are rescored after
        that cut; stage 1's detections, which the tracker reads, go down to ``model.head.tracker_score_threshold``).
        Frames of a clip must come in time order; another clip or a time gap resets the stream."""
        was_training = self.training
        self.eval()
        try:
            return self.step_outputs(frame)[0]
        finally:
            self.train(was_training)


class StreamPredict:
    """The stage-2 prediction of a split: every frame through :meth:`M3Detector.step`, clip by clip in time order.

    Evaluation calls :meth:`predict_frames` instead of batching frames (:func:`m3det.engine.evaluate.predict_frames`).
    """

    def predict_frames(self, model: M3Detector, ds, frame_ids: Sequence[str], cfg: Config, device: torch.device,
                       skip: SkipLog | None = None, progress: bool = True, desc: str = "eval"
                       ) -> dict[str, tuple[Boxes3D, object]]:
        """``{frame_id: (the stream's output boxes, original calibration)}``, like the batch path (the output is cut
        at the score threshold; ``tracking.rescoring`` rescores it after the cut)."""
        return stream_predict(model, ds, frame_ids, cfg, device, skip, progress, desc)


def stream_predict(model: M3Detector, ds, frame_ids: Sequence[str], cfg: Config, device: torch.device,
                   skip: SkipLog | None = None, progress: bool = True, desc: str = "stream"
                   ) -> dict[str, tuple[Boxes3D, object]]:
    """Stream ``frame_ids`` (:func:`stream_order`) through ``model``; bad frames follow ``data.on_error``."""
    skip = skip if skip is not None else SkipLog(cfg.data.on_error)
    classes = list(cfg.data.classes)
    order = [f for _, fids in stream_order(ds, frame_ids) for f in fids]
    was_training = model.training
    model.eval()
    model.reset()
    out: dict[str, tuple[Boxes3D, object]] = {}
    try:
        for fid in tqdm(order, desc=desc, disable=not progress, leave=False, dynamic_ncols=True):
            try:
                frame = ds.read(fid, labels=False)  # prediction: a malformed label file does not stop it
                with autocast_context(cfg.training.amp, device):
                    dets, batch, _ = model.step_outputs(frame)
            except DataError as exc:
                skip.handle([(fid, exc.path, exc.problem)])
                continue
            # the step's output is already cut at the threshold (rescored scores may then fall below it)
            out[fid] = (to_frame_boxes(dets, batch.radar_aug[0], classes), frame.calib)
    finally:
        model.train(was_training)
    return out

