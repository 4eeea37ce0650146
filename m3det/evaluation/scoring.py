"""Scoring detection files with a protocol: the one path ``m3det score`` and ``m3det eval`` share.

The evaluated frames are the detection files (as in both official devkits): every frame of the split must have
a file, empty when nothing was detected, or its GT silently drops out of the evaluation.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Mapping, Sequence

from m3det.config import EvaluationConfig
from m3det.data.labels import KittiLabels
from m3det.errors import DataError
from m3det.evaluation.breakdowns import Subset, distance_subsets, find_clips_sidecar, lighting_from_clips, \
    lighting_subsets
from m3det.evaluation.kitti_format import frame_ids_in, read_label_folder
from m3det.evaluation.tj4d import evaluate_tj4d, format_tj4d_table, tj4d_lighting
from m3det.evaluation.vod import evaluate_vod, format_vod_table

__all__ = ["BREAKDOWNS", "ScoreReport", "build_breakdowns", "score_labels", "score_folders"]

Protocol = Literal["vod", "tj4d"]
BREAKDOWNS = ("distance", "lighting")


@dataclass
class ScoreReport:
    """A protocol's result with what it was computed on.

    Attributes:
        protocol: ``vod`` or ``tj4d``.
        frame_ids: the evaluated frames.
        result: the JSON-ready result (see :func:`~m3det.evaluation.vod.evaluate_vod`,
            :func:`~m3det.evaluation.tj4d.evaluate_tj4d`).
        max_range: TJ4DRadSet's evaluation range (for the table title).
        gt, det: the labels scored (of the evaluated frames), for checks that read them again.
    """

    protocol: Protocol
    frame_ids: list[str]
    result: dict
    max_range: float
    gt: Mapping[str, KittiLabels] = field(default_factory=dict, repr=False, compare=False)
    det: Mapping[str, KittiLabels] = field(default_factory=dict, repr=False, compare=False)

    def table(self) -> str:
        if self.protocol == "vod":
            return format_vod_table(self.result, len(self.frame_ids))
        return format_tj4d_table(self.result, self.max_range, len(self.frame_ids))


def build_breakdowns(kinds: Sequence[str], frame_ids: Sequence[str], protocol: Protocol,
                     evaluation: EvaluationConfig, lighting: Mapping[str, str] | None = None,
                     clips: str | Path | None = None) -> dict[str, list[Subset]]:
    """The subsets of each requested breakdown.

    Lighting comes from ``lighting`` ({frame_id: name}), else the clip sidecar ``clips``, else (TJ4DRadSet)
    the sequence table.

    Raises:
        DataError: a lighting breakdown without any source, or with no evaluated frame in any subset.
    """
    out: dict[str, list[Subset]] = {}
    for kind in kinds:
        if kind == "distance":
            out[kind] = distance_subsets(evaluation.distance_bins)
        elif kind == "lighting":
            if lighting is None and clips is not None:
                lighting = lighting_from_clips(clips)
            elif lighting is None and protocol == "tj4d":
                lighting = tj4d_lighting(frame_ids)
            if lighting is None:
                raise DataError(None, "the lighting breakdown needs the dataset's clip sidecar with lighting "
                                      "(clips.json beside the dataset, or --clips FILE)")
            subsets = lighting_subsets(frame_ids, lighting)
            if not subsets:
                raise DataError(clips, "no evaluated frame has a lighting value")
            out[kind] = subsets
        else:
            raise ValueError(f"unknown breakdown {kind!r} (expected one of {BREAKDOWNS})")
    return out


def score_labels(gt: Mapping[str, KittiLabels], det: Mapping[str, KittiLabels], protocol: Protocol,
                 evaluation: EvaluationConfig, breakdowns: Sequence[str] = (),
                 lighting: Mapping[str, str] | None = None, clips: str | Path | None = None) -> ScoreReport:
    """Score in-memory labels (the frames of ``det`` are evaluated)."""
    frame_ids = sorted(det)
    subsets = build_breakdowns(breakdowns, frame_ids, protocol, evaluation, lighting, clips) if breakdowns else None
    if protocol == "vod":
        result = evaluate_vod(gt, det, subsets)
    elif protocol == "tj4d":
        result = evaluate_tj4d(gt, det, evaluation.tj4d_max_range, subsets)
    else:
        raise ValueError(f"unknown protocol {protocol!r} (expected 'vod' or 'tj4d')")
    return ScoreReport(protocol, frame_ids, result, evaluation.tj4d_max_range, gt, det)


def score_folders(gt_dir: str | Path, det_dir: str | Path, protocol: Protocol, evaluation: EvaluationConfig,
                  breakdowns: Sequence[str] = (), lighting: Mapping[str, str] | None = None,
                  clips: str | Path | None = None) -> ScoreReport:
    """Read a GT label folder and a detection folder and score them.

    For a lighting breakdown without ``lighting`` or ``clips``, the dataset's ``clips.json`` is looked for in
    the GT folder's ancestors (:func:`~m3det.evaluation.breakdowns.find_clips_sidecar`).

    Raises:
        DataError: a missing folder, no detection files, a detection frame without a GT file, or a malformed line.
    """
    frame_ids = frame_ids_in(det_dir, "detection")
    if not frame_ids:
        raise DataError(det_dir, "no detection files (*.txt) in this folder")
    det = read_label_folder(det_dir, frame_ids, require_score=True)
    gt = read_label_folder(gt_dir, frame_ids)
    if "lighting" in breakdowns and lighting is None and clips is None:
        clips = find_clips_sidecar(gt_dir)
    return score_labels(gt, det, protocol, evaluation, breakdowns, lighting, clips)
