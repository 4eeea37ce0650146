"""PointPillars-style anchor head on F_G (OpenPCDet's AnchorHeadSingle, numerically).

Three 1x1 convolutions predict, per anchor (``A = n_classes x n_rotations`` per cell), class logits, box residuals
(:mod:`~m3det.models.box_coder`) and a 2-bin direction. Training: axis-aligned assignment
(:mod:`~m3det.models.target_assigner`), focal + smooth-L1 (sin-difference) + direction cross-entropy, each
normalised by the positives of its sample and weighted by ``loss_weights`` (beta_1 loc, beta_2 cls, beta_3 dir).
Inference: decode, best class per anchor, score threshold, class-agnostic rotated NMS (geometry/iou.py).

The head keeps no state between calls: :meth:`forward` returns predictions that :meth:`loss` and
:meth:`detect` take explicitly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from m3det.config import HeadConfig
from m3det.errors import ConfigError
from m3det.geometry.boxes import wrap_angle
from m3det.geometry.iou import rotated_nms
from m3det.models.anchors import generate_anchors
from m3det.models.box_coder import CODE_SIZE, ResidualCoder
from m3det.models.grid import BEVGrid
from m3det.models.losses import (add_sin_difference, direction_targets, limit_period, sigmoid_focal_loss,
                                 weighted_cross_entropy, weighted_smooth_l1)
from m3det.models.target_assigner import assign_targets
from m3det.structures import DetectionLosses, Detections

__all__ = ["HeadPredictions", "AnchorHead"]


@dataclass
class HeadPredictions:
    """Raw head outputs over the flattened anchors ``N = rows x cols x A`` (order y, x, class, rotation).

    Attributes:
        cls_logits: ``[B, N, n_classes]``; box_deltas ``[B, N, 7]``; dir_logits ``[B, N, n_dir_bins]``.
    """

    cls_logits: torch.Tensor
    box_deltas: torch.Tensor
    dir_logits: torch.Tensor


def _float32(pred: HeadPredictions) -> HeadPredictions:
    return HeadPredictions(pred.cls_logits.float(), pred.box_deltas.float(), pred.dir_logits.float())


class AnchorHead(nn.Module):
    """Anchor head over a ``[B, in_channels, rows, cols]`` map on ``grid`` (F_G's grid)."""

    def __init__(self, in_channels: int, cfg: HeadConfig, grid: BEVGrid):
        super().__init__()
        self.cfg = cfg
        self.grid = grid
        self.specs = list(cfg.anchors)
        self.num_classes = len(self.specs)
        if len(cfg.code_weights) != CODE_SIZE:
            raise ConfigError(f"model.head.code_weights: expected {CODE_SIZE} values (x y z l w h yaw)")
        missing = [k for k in ("loc", "cls", "dir") if k not in cfg.loss_weights]
        if missing:
            raise ConfigError(f"model.head.loss_weights: missing {missing} (expected loc, cls, dir)")
        if cfg.num_dir_bins < 1:
            raise ConfigError("model.head.num_dir_bins: must be >= 1")
        anchors = generate_anchors(self.specs, grid, cfg.align_center)
        self.register_buffer("anchors", anchors, persistent=False)  # [rows, cols, n_cls, n_rot, 7]
        self.anchors_per_location = anchors.shape[2] * anchors.shape[3]
        A = self.anchors_per_location
        self.conv_cls = nn.Conv2d(in_channels, A * self.num_classes, 1)
        self.conv_box = nn.Conv2d(in_channels, A * CODE_SIZE, 1)
        self.conv_dir = nn.Conv2d(in_channels, A * cfg.num_dir_bins, 1)
        self.register_buffer("code_weights", torch.tensor(cfg.code_weights, dtype=torch.float32), persistent=False)
        nn.init.constant_(self.conv_cls.bias, -math.log((1 - cfg.init_prior) / cfg.init_prior))
        nn.init.normal_(self.conv_box.weight, mean=0.0, std=cfg.box_init_std)

    @property
    def num_anchors(self) -> int:
        return self.grid.rows * self.grid.cols * self.anchors_per_location

    def flat_anchors(self) -> torch.Tensor:
        """``[N, 7]`` in the prediction order."""
        return self.anchors.reshape(-1, CODE_SIZE)

    # --------------------------------------------------------------------------------------- forward
    def _stacked(self) -> tuple[torch.Tensor, torch.Tensor, list[int]]:
        """The three 1x1 convolutions as one ``[A * (n_classes + 7 + n_dir), C]`` weight and bias, and each one's
        output width: one pass over the map instead of three (the parameters stay the three convolutions')."""
        convs = (self.conv_cls, self.conv_box, self.conv_dir)
        weight = torch.cat([c.weight.flatten(1) for c in convs])
        return weight, torch.cat([c.bias for c in convs]), [c.out_channels for c in convs]

    def _predictions(self, out: torch.Tensor, widths: list[int], B: int) -> HeadPredictions:
        """``[..., sum(widths)]`` stacked outputs (the last axis the channels) -> :class:`HeadPredictions`."""
        k = (self.num_classes, CODE_SIZE, self.cfg.num_dir_bins)
        return HeadPredictions(*(part.reshape(B, -1, n) for part, n in zip(out.split(widths, -1), k)))

    def forward(self, feature: torch.Tensor) -> HeadPredictions:
        """``[B, C, rows, cols]`` -> :class:`HeadPredictions`."""
        B, _, H, W = feature.shape
        if (H, W) != self.grid.shape:
            raise ValueError(f"head expects a {self.grid.shape} map, got {(H, W)}")
        weight, bias, widths = self._stacked()
        out = F.conv2d(feature, weight[:, :, None, None], bias)  # [B, sum(widths), H, W]
        return self._predictions(out.permute(0, 2, 3, 1), widths, B)

    def at_cells(self, value: torch.Tensor, target: torch.Tensor, base: HeadPredictions,
                 in_place: bool = False) -> HeadPredictions:
        """``base`` with the anchors of the flat cells ``target [Q]`` (``(b * H + row) * W + col``, distinct)
        replaced by this head on the features ``value [Q, C]`` there: :meth:`forward` of a map that differs from
        ``base``'s only at those cells (the convolutions are 1x1, so each cell's anchors read that cell alone).
        ``in_place``: write into ``base``'s (contiguous) tensors instead of copies."""
        A = self.anchors_per_location
        weight, bias, widths = self._stacked()
        dtype = base.cls_logits.dtype
        new = self._predictions(F.linear(value.to(dtype), weight.to(dtype), bias.to(dtype)), widths, 1)

        def put(fresh: torch.Tensor, old: torch.Tensor) -> torch.Tensor:
            B, N, k = old.shape
            cells = old.view(B * (N // A), A, k) if in_place else old.reshape(B * (N // A), A, k)
            write = cells.index_copy_ if in_place else cells.index_copy
            return write(0, target, fresh.view(-1, A, k).to(old.dtype)).view(B, N, k)

        return HeadPredictions(put(new.cls_logits, base.cls_logits), put(new.box_deltas, base.box_deltas),
                               put(new.dir_logits, base.dir_logits))

    # ------------------------------------------------------------------------------------------ loss
    def loss(self, pred: HeadPredictions, gt_boxes: torch.Tensor, gt_labels: torch.Tensor,
             gt_valid: torch.Tensor) -> DetectionLosses:
        """Losses of a batch with ``[B, M, 7]`` boxes, ``[B, M]`` class ids and ``[B, M]`` validity."""
        cfg = self.cfg
        pred = _float32(pred)  # targets, residuals and losses in float32 also under mixed precision
        anchors = self.anchors
        with torch.no_grad():
            t = assign_targets(anchors, self.specs, gt_boxes, gt_labels, gt_valid)
        B = pred.cls_logits.shape[0]
        positives = t.labels > 0
        negatives = t.labels == 0
        normalizer = positives.sum(1, keepdim=True).float().clamp(min=1.0)
        cls_weights = (positives | negatives).float() / normalizer
        reg_weights = positives.float() / normalizer

        cls_targets = torch.nn.functional.one_hot(t.labels.clamp(min=0), self.num_classes + 1)[..., 1:].float()
        cls_loss = sigmoid_focal_loss(pred.cls_logits, cls_targets, cls_weights, cfg.focal_alpha,
                                      cfg.focal_gamma).sum() / B

        p_sin, t_sin = add_sin_difference(pred.box_deltas, t.box_targets)
        loc_loss = weighted_smooth_l1(p_sin, t_sin, reg_weights, cfg.smooth_l1_beta, self.code_weights).sum() / B

        dir_t = direction_targets(t.matched_yaw, cfg.dir_offset, cfg.num_dir_bins)
        dir_loss = weighted_cross_entropy(pred.dir_logits, dir_t, reg_weights).sum() / B

        w = cfg.loss_weights
        loc, cls, dr = loc_loss * w["loc"], cls_loss * w["cls"], dir_loss * w["dir"]
        return DetectionLosses(total=loc + cls + dr, loc=loc, cls=cls, dir=dr,
                               num_positives=positives.sum().float() / B)

    # ---------------------------------------------------------------------------------------- decode
    def _decode_boxes(self, box_deltas: torch.Tensor, dir_logits: torch.Tensor, anchors: torch.Tensor
                      ) -> torch.Tensor:
        """``[..., 7]`` float32 deltas, ``[..., n_dir]`` direction logits and anchors -> boxes, yaw in [-pi, pi)."""
        boxes = ResidualCoder.decode(box_deltas, anchors)
        period = 2 * math.pi / self.cfg.num_dir_bins
        dir_bin = dir_logits.argmax(dim=-1).to(boxes.dtype)
        rot = limit_period(boxes[..., 6] - self.cfg.dir_offset, self.cfg.dir_limit_offset, period)
        return torch.cat([boxes[..., :6], wrap_angle(rot + self.cfg.dir_offset + period * dir_bin)[..., None]], -1)

    def decode(self, pred: HeadPredictions) -> tuple[torch.Tensor, torch.Tensor]:
        """(``[B, N, 7]`` boxes with yaw wrapped to [-pi, pi), ``[B, N, n_classes]`` class probabilities)."""
        pred = _float32(pred)
        anchors = self.flat_anchors()
        boxes = self._decode_boxes(pred.box_deltas, pred.dir_logits, anchors.expand_as(pred.box_deltas))
        return boxes, torch.sigmoid(pred.cls_logits)

    @torch.no_grad()
    def detect(self, pred: HeadPredictions, score_threshold: float | None = None) -> Detections:
        """Class-agnostic post-processing; the default threshold is the permissive tracker one.

        Only the anchors scoring at least the threshold are decoded (the same boxes as :meth:`decode`'s there).
        """
        pred = _float32(pred)
        parts = []
        for b, (keep, sc, lb) in enumerate(self._passing(pred.cls_logits, score_threshold)):
            parts.append(self._detections(b, self._decode_boxes(pred.box_deltas[b, keep], pred.dir_logits[b, keep],
                                                                self.flat_anchors()[keep]), sc, lb))
        return Detections.cat(parts)

    @torch.no_grad()
    def detect_map(self, feature: torch.Tensor, score_threshold: float | None = None,
                   cells: tuple[torch.Tensor, torch.Tensor] | None = None) -> Detections:
        """``detect(self(feature))`` where ``feature`` is ``[B, C, rows, cols]`` with, if given, ``cells =
        (target [Q], value [Q, C])`` in place of its features at the flat cells ``target`` (as :meth:`at_cells`
        writes them). Inference only: the class logits are computed everywhere, the box and direction outputs
        only at the cells of the anchors that pass the threshold (a few hundred of the map's cells). Equal to
        :meth:`detect` of :meth:`forward` up to float rounding."""
        B, C, H, W = feature.shape
        if (H, W) != self.grid.shape:
            raise ValueError(f"head expects a {self.grid.shape} map, got {(H, W)}")
        A, K = self.anchors_per_location, self.num_classes
        weight, bias, widths = self._stacked()
        n_cls = widths[0]
        flat = feature.flatten(2)  # [B, C, H * W]
        # channel-major class logits [B, A * K, H * W]: each class row contiguous, no reordering into anchor order
        w_cls, b_cls = weight[:n_cls].to(flat.dtype), bias[:n_cls, None].to(flat.dtype)
        cls = torch.stack([torch.addmm(b_cls, w_cls, flat[b]) for b in range(B)])  # addmm: faster than a bmm
        lookup = None
        if cells is not None and len(cells[0]):
            target, value = cells
            value = value.to(flat.dtype)
            cls[target // (H * W), :, target % (H * W)] = F.linear(value, w_cls, b_cls[:, 0]).to(cls.dtype)
            lookup = torch.full((B * H * W,), -1, dtype=torch.int64, device=feature.device)
            lookup[target] = torch.arange(len(target), device=feature.device)
        cls = cls.float().view(B, A, K, H * W)
        candidates = _best_logit(cls.movedim(2, -1)) >= _logit_floor(self._threshold(score_threshold))  # [B, A, HW]
        if int(candidates.sum()) > _SPARSE_MAX_SHARE * candidates.numel():  # e.g. untrained weights: the dense head
            dense = self(feature)
            if lookup is not None:
                dense = self.at_cells(value, cells[0], dense, in_place=True)
            return self.detect(dense, score_threshold)
        parts = []
        for b in range(B):
            anchor = torch.nonzero(candidates[b].T.reshape(-1)).squeeze(1)  # ascending: forward's anchor order
            at = anchor % A * (H * W) + anchor // A  # into each class's [A * H * W] logits
            logits = torch.stack([cls[b, :, j].reshape(-1).index_select(0, at) for j in range(K)], -1)
            keep, sc, lb = self._pass(anchor, logits, score_threshold)
            # the box and direction outputs once per cell that holds a passing anchor (keep ascends: so do cells)
            cell, inverse = torch.unique_consecutive(keep // A, return_inverse=True)
            x = flat[b].index_select(1, cell).T  # [u, C] the cells' features, then the fused ones where given
            if lookup is not None:
                row = lookup[b * H * W + cell]
                x = torch.where((row >= 0)[:, None], value[row.clamp(min=0)], x)
            out = F.linear(x, weight[n_cls:].to(x.dtype), bias[n_cls:].to(x.dtype)).float()  # [u, A * (7 + n_dir)]
            pick = inverse * A + keep % A  # each anchor's row of the [u * A, k] outputs
            box = out[:, :widths[1]].reshape(-1, CODE_SIZE).index_select(0, pick)
            direction = out[:, widths[1]:].reshape(-1, self.cfg.num_dir_bins).index_select(0, pick)
            parts.append(self._detections(b, self._decode_boxes(box, direction, self.flat_anchors()[keep]), sc, lb))
        return Detections.cat(parts)

    def _threshold(self, score_threshold: float | None) -> float:
        return self.cfg.tracker_score_threshold if score_threshold is None else score_threshold

    def _passing(self, cls_logits: torch.Tensor, score_threshold: float | None
                 ) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """Per sample of the float32 ``[B, N, n_classes]`` logits, the anchors whose best class probability reaches
        the threshold: ``(anchor [k], score [k], label [k])``."""
        # The sigmoid is monotone: anchors whose best logit is clearly below logit(thr) cannot pass, so the
        # sigmoid, the class maximum and the exact test run on the few candidates left (a few hundred of ~40k).
        candidates = _best_logit(cls_logits) >= _logit_floor(self._threshold(score_threshold))
        out = []
        for b in range(cls_logits.shape[0]):
            cand = torch.nonzero(candidates[b]).squeeze(1)
            out.append(self._pass(cand, cls_logits[b].index_select(0, cand), score_threshold))
        return out

    def _pass(self, anchor: torch.Tensor, logits: torch.Tensor, score_threshold: float | None
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The candidate anchors ``[k]`` (ascending) with float32 class logits ``[k, n_classes]`` that reach the
        threshold: ``(anchor, score, label)``."""
        # float64, then rounded: a float32 sigmoid's last bit depends on an element's position in the tensor
        # (vectorised body or scalar tail), so a score would change with the set of candidates around it
        sc, lb = _max_over_classes(torch.sigmoid(logits.double()).to(logits.dtype))
        passing = sc >= self._threshold(score_threshold)
        return anchor[passing], sc[passing], lb[passing]

    def _detections(self, b: int, boxes: torch.Tensor, scores: torch.Tensor, labels: torch.Tensor) -> Detections:
        """Rotated NMS of sample ``b``'s decoded candidates -> its :class:`Detections`."""
        cfg = self.cfg
        idx = rotated_nms(boxes, scores, cfg.nms_threshold, cfg.nms_pre_max, cfg.nms_post_max)
        bx, sc, lb = boxes[idx], scores[idx], labels[idx]
        return Detections(boxes=bx, scores=sc, labels=lb, bev_index=self.grid.clamped_cell_of(bx[:, 0], bx[:, 1]),
                          batch_index=torch.full_like(lb, b))


# detect_map computes boxes per cell where at most this share of the anchors are candidates, else over the map.
_SPARSE_MAX_SHARE = 0.125

# Candidates are taken this far below logit(threshold), far more than float32's sigmoid rounding can move a score
# (near a probability of 1 a float32 step spans more logits, hence the second term; above _PREFILTER_MAX none).
_LOGIT_MARGIN = 0.01
_PREFILTER_MAX = 1.0 - 1e-5


def _logit_floor(threshold: float) -> float:
    """A logit below which no class probability reaches ``threshold`` (``-inf`` where every anchor may)."""
    thr = float(np.float32(threshold))  # the scores are float32: compare with the threshold as they will
    if not 0.0 < thr < _PREFILTER_MAX:
        return -math.inf
    return math.log(thr / (1.0 - thr)) - _LOGIT_MARGIN - 1e-6 / (1.0 - thr)


def _best_logit(logits: torch.Tensor) -> torch.Tensor:
    """``[B, N, K]`` -> ``[B, N]`` maximum over the classes, NaN where any is NaN (then no candidate). K - 1
    element-wise maxima of the class columns: several times faster on a CPU than a reduction over an axis of 3."""
    cols = logits.unbind(-1)
    best = cols[0]
    for col in cols[1:]:
        best = torch.maximum(best, col)
    return best


def _max_over_classes(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``torch.max(x, dim=-1)`` of ``[..., K]`` class scores, K small: the first class wins a tie, a NaN wins (the
    first one) as in ``torch.max``. A reduction over a last axis of 3 runs element by element on a CPU; K - 1
    whole-tensor comparisons are several times faster."""
    cols = x.unbind(-1)
    best, label = cols[0], torch.zeros_like(cols[0], dtype=torch.int64)
    for k, col in enumerate(cols[1:], 1):
        better = (col > best) | (col.isnan() & ~best.isnan())
        best, label = torch.where(better, col, best), torch.where(better, k, label)
    return best, label
