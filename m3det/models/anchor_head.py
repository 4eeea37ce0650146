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
    def forward(self, feature: torch.Tensor) -> HeadPredictions:
        """``[B, C, rows, cols]`` -> :class:`HeadPredictions`."""
        B, _, H, W = feature.shape
        if (H, W) != self.grid.shape:
            raise ValueError(f"head expects a {self.grid.shape} map, got {(H, W)}")

        def flat(x: torch.Tensor, k: int) -> torch.Tensor:
            return x.permute(0, 2, 3, 1).reshape(B, -1, k)

        return HeadPredictions(flat(self.conv_cls(feature), self.num_classes),
                               flat(self.conv_box(feature), CODE_SIZE),
                               flat(self.conv_dir(feature), self.cfg.num_dir_bins))

    def at_cells(self, value: torch.Tensor, target: torch.Tensor, base: HeadPredictions,
                 in_place: bool = False) -> HeadPredictions:
        """``base`` with the anchors of the flat cells ``target [Q]`` (``(b * H + row) * W + col``, distinct)
        replaced by this head on the features ``value [Q, C]`` there: :meth:`forward` of a map that differs from
        ``base``'s only at those cells (the convolutions are 1x1, so each cell's anchors read that cell alone).
        ``in_place``: write into ``base``'s (contiguous) tensors instead of copies."""
        A = self.anchors_per_location

        def put(conv: nn.Conv2d, old: torch.Tensor) -> torch.Tensor:
            B, N, k = old.shape
            new = F.linear(value.to(old.dtype), conv.weight.flatten(1).to(old.dtype), conv.bias.to(old.dtype))
            cells = old.view(B * (N // A), A, k) if in_place else old.reshape(B * (N // A), A, k)
            write = cells.index_copy_ if in_place else cells.index_copy
            return write(0, target, new.view(-1, A, k)).view(B, N, k)

        return HeadPredictions(put(self.conv_cls, base.cls_logits), put(self.conv_box, base.box_deltas),
                               put(self.conv_dir, base.dir_logits))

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
        cfg = self.cfg
        thr = cfg.tracker_score_threshold if score_threshold is None else score_threshold
        pred = _float32(pred)
        anchors = self.flat_anchors()
        scores, labels = _max_over_classes(torch.sigmoid(pred.cls_logits))
        parts = []
        for b in range(scores.shape[0]):
            keep = torch.nonzero(scores[b] >= thr).squeeze(1)
            bx = self._decode_boxes(pred.box_deltas[b, keep], pred.dir_logits[b, keep], anchors[keep])
            sc, lb = scores[b, keep], labels[b, keep]
            idx = rotated_nms(bx, sc, cfg.nms_threshold, cfg.nms_pre_max, cfg.nms_post_max)
            bx, sc, lb = bx[idx], sc[idx], lb[idx]
            parts.append(Detections(boxes=bx, scores=sc, labels=lb,
                                    bev_index=self.grid.clamped_cell_of(bx[:, 0], bx[:, 1]),
                                    batch_index=torch.full_like(lb, b)))
        return Detections.cat(parts)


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
