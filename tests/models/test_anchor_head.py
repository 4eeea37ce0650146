"""Anchor head: loss values worked out by hand, direction decoding, and post-processing (threshold, top-k,
class-agnostic NMS, I_BEV) against a brute-force reference that uses shapely for the IoU."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from shapely.geometry import Polygon

from m3det import config
from m3det.geometry.boxes import bev_corners
from m3det.models.anchor_head import AnchorHead, HeadPredictions
from m3det.models.grid import BEVGrid
from m3det.models.losses import direction_targets

TINY = ["data.point_cloud_range=[0, -2.56, -3, 5.12, 2.56, 2]", "model.head.align_center=true"]


def tiny_head(*overrides: str) -> tuple[AnchorHead, object]:
    cfg = config.load("synthetic", TINY + list(overrides))
    grid = BEVGrid.from_range(cfg.data.point_cloud_range, cfg.model.radar.pillar_size).coarsen(2)
    return AnchorHead(4, cfg.model.head, grid), cfg


def constant_predictions(head: AnchorHead, logit: float) -> HeadPredictions:
    with torch.no_grad():
        for conv in (head.conv_cls, head.conv_box, head.conv_dir):
            conv.weight.zero_()
            conv.bias.zero_()
        head.conv_cls.bias.fill_(logit)
    return head(torch.zeros(1, 4, 8, 8))


def test_losses_by_hand():
    """One Car on the yaw-0 Car anchor of cell (4, 3) (see test_target_assigner): 3 positives (cells c-1, c, c+1),
    2 ignored (c-2, c+2), all other 384 - 5 anchors background. Predictions: every class logit b, zero residuals,
    zero direction logits."""
    head, cfg = tiny_head()
    b = -2.0
    pred = constant_predictions(head, b)
    gt = head.anchors[4, 3, 0, 0].clone()[None, None]
    losses = head.loss(pred, gt, torch.zeros(1, 1, dtype=torch.int64), torch.ones(1, 1, dtype=torch.bool))
    p = 1 / (1 + math.exp(-b))
    a, g = 0.25, 2.0
    neg_term = (1 - a) * p ** g * -math.log(1 - p)  # one class column with target 0
    pos_term = a * (1 - p) ** g * -math.log(p)  # the Car column of a positive
    n_pos, n_bg, C = 3, 384 - 5, 3
    cls = (n_bg * C * neg_term + n_pos * ((C - 1) * neg_term + pos_term)) / n_pos
    # Residual targets: 0 for the anchor under the box; -+0.64 / diag in x for its neighbours (smooth-L1, beta 1/9).
    beta = 1 / 9
    dx = 0.64 / math.hypot(3.9, 1.6)
    loc = 2 * (dx - 0.5 * beta) / n_pos
    dir_ = n_pos * math.log(2) / n_pos  # zero logits over 2 bins
    assert losses.cls.item() == pytest.approx(1.0 * cls, rel=1e-5)
    assert losses.loc.item() == pytest.approx(2.0 * loc, rel=1e-5)
    assert losses.dir.item() == pytest.approx(0.2 * dir_, rel=1e-5)
    assert losses.total.item() == pytest.approx(cls + 2.0 * loc + 0.2 * dir_, rel=1e-5)
    assert losses.num_positives.item() == 3


def test_losses_are_normalised_per_sample():
    head, _ = tiny_head()
    pred = constant_predictions(head, -1.0)
    gt = head.anchors[4, 3, 0, 0].clone()[None, None]
    one = head.loss(pred, gt, torch.zeros(1, 1, dtype=torch.int64), torch.ones(1, 1, dtype=torch.bool))
    pred2 = HeadPredictions(*(t.expand(2, -1, -1) for t in (pred.cls_logits, pred.box_deltas, pred.dir_logits)))
    # The second sample has no ground truth: all background, normaliser clamped to 1.
    gt2 = torch.cat([gt, torch.zeros(1, 1, 7)])
    two = head.loss(pred2, gt2, torch.tensor([[0], [-1]]), torch.tensor([[True], [False]]))
    p = 1 / (1 + math.exp(1.0))
    empty_cls = 384 * 3 * 0.75 * p ** 2 * -math.log(1 - p)
    assert two.cls.item() == pytest.approx((one.cls.item() + empty_cls) / 2, rel=1e-5)
    assert two.loc.item() == pytest.approx(one.loc.item() / 2, rel=1e-5)


def test_direction_bin_resolves_the_pi_ambiguity():
    head, _ = tiny_head()
    N = head.num_anchors
    g = torch.Generator().manual_seed(1)
    yaw = (torch.rand(N, generator=g) - 0.5) * 2 * math.pi * 0.999
    anchors = head.flat_anchors()
    flip = torch.randint(0, 2, (N,), generator=g).float() * math.pi
    deltas = torch.zeros(1, N, 7)
    deltas[0, :, 6] = yaw - anchors[:, 6] + flip  # the residual is only known up to pi
    bins = direction_targets(yaw, head.cfg.dir_offset, 2)
    dir_logits = torch.nn.functional.one_hot(bins, 2).float()[None] * 5
    boxes, _ = head.decode(HeadPredictions(torch.zeros(1, N, 3), deltas, dir_logits))
    err = torch.remainder(boxes[0, :, 6] - yaw + math.pi, 2 * math.pi) - math.pi
    assert err.abs().max().item() < 1e-4
    assert boxes[0, :, 6].min() >= -math.pi and boxes[0, :, 6].max() < math.pi


def brute_force(boxes: np.ndarray, probs: np.ndarray, thr: float, nms_thr: float, pre: int, post: int):
    scores, labels = probs.max(1), probs.argmax(1)
    idx = [i for i in np.argsort(-scores, kind="stable") if scores[i] >= thr][:pre]
    polys = {i: Polygon(bev_corners(boxes[i][None])[0]) for i in idx}
    keep: list[int] = []
    for i in idx:
        if all(polys[i].intersection(polys[k]).area / polys[i].union(polys[k]).area <= nms_thr for k in keep):
            keep.append(i)
        if len(keep) == post:
            break
    return keep, scores, labels


@pytest.mark.parametrize("nms_thr, pre, post", [(0.01, 4096, 500), (0.3, 60, 20)])
def test_detect_matches_a_shapely_brute_force(nms_thr, pre, post):
    head, cfg = tiny_head(f"model.head.nms_threshold={nms_thr}", f"model.head.nms_pre_max={pre}",
                          f"model.head.nms_post_max={post}")
    N = head.num_anchors
    g = torch.Generator().manual_seed(0)
    pred = HeadPredictions(torch.randn(2, N, 3, generator=g) * 2, torch.randn(2, N, 7, generator=g) * 0.3,
                           torch.randn(2, N, 2, generator=g))
    boxes, probs = head.decode(pred)
    thr = cfg.model.head.tracker_score_threshold
    dets = head.detect(pred)
    for b in range(2):
        keep, scores, labels = brute_force(boxes[b].double().numpy(), probs[b].double().numpy(), thr, nms_thr,
                                           pre, post)
        d = dets.for_sample(b)
        assert len(d) == len(keep) > 3
        np.testing.assert_allclose(d.boxes.numpy(), boxes[b, keep].numpy(), rtol=1e-6)
        np.testing.assert_allclose(d.scores.numpy(), scores[keep], rtol=1e-6)
        assert d.labels.tolist() == labels[keep].tolist()
        # I_BEV: (floor((y - y0) / 0.64), floor((x - x0) / 0.64)) clamped to the 8 x 8 F_G grid.
        xy = boxes[b, keep, :2].double().numpy()
        rows = np.clip(np.floor((xy[:, 1] + 2.56) / 0.64), 0, 7)
        cols = np.clip(np.floor(xy[:, 0] / 0.64), 0, 7)
        assert d.bev_index.tolist() == np.stack([rows, cols], 1).astype(int).tolist()
    assert set(dets.batch_index.tolist()) == {0, 1}


def test_detect_threshold_argument_and_above():
    head, cfg = tiny_head()
    pred = constant_predictions(head, 0.0)  # every score 0.5
    assert len(head.detect(pred, score_threshold=0.6)) == 0
    d = head.detect(pred, score_threshold=0.5)
    assert len(d) > 0 and len(d.above(0.51)) == 0 and len(d.above(0.5)) == len(d)


@pytest.mark.parametrize("classes", [1, 2, 3, 5])
def test_max_over_classes_is_torch_max_with_the_first_class_winning_ties(classes):
    from m3det.models.anchor_head import _max_over_classes

    torch.manual_seed(classes)
    x = torch.rand(2, 300, classes)
    x[0, :50] = 0.5  # every class tied
    x[1, :50, -1] = x[1, :50, 0]  # first and last tied
    x[1, 60, -1] = x[1, 61, 0] = float("nan")  # a NaN wins, the first one
    x[1, 62, :] = float("nan")
    values, labels = _max_over_classes(x)
    ref = x.max(dim=-1)
    assert torch.allclose(values, ref.values, rtol=0, atol=0, equal_nan=True)
    assert torch.equal(labels, ref.indices)
    assert (labels[0, :50] == 0).all()


def test_the_stacked_convolutions_are_the_three_convolutions():
    """forward's one stacked pass and at_cells' one matmul against each convolution applied on its own."""
    head, _ = tiny_head()
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for conv in (head.conv_cls, head.conv_box, head.conv_dir):
            conv.weight.copy_(torch.randn(conv.weight.shape, generator=g))
            conv.bias.copy_(torch.randn(conv.bias.shape, generator=g))
        x = torch.randn(2, 4, 8, 8, generator=g)
        pred = head(x)
        for conv, got, k in ((head.conv_cls, pred.cls_logits, 3), (head.conv_box, pred.box_deltas, 7),
                             (head.conv_dir, pred.dir_logits, 2)):
            ref = conv(x).permute(0, 2, 3, 1).reshape(2, -1, k)
            torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-5)
        # at_cells: change three cells of sample 1, rerun only there.
        y = x.clone()
        cells = torch.tensor([64 + 5, 64 + 17, 64 + 63])
        y.view(2, 4, 64)[1, :, cells - 64] = torch.randn(4, 3, generator=g)
        patched = head.at_cells(y.permute(0, 2, 3, 1).reshape(-1, 4)[cells], cells, pred)
        dense = head(y)
        for a, b in ((patched.cls_logits, dense.cls_logits), (patched.box_deltas, dense.box_deltas),
                     (patched.dir_logits, dense.dir_logits)):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("thr", [0.0, 1e-6, 0.1, 0.5, 0.999, 0.999999, 1 - 1e-8, 1.0])
def test_detect_keeps_exactly_the_anchors_whose_probability_reaches_the_threshold(thr):
    """detect's logit prefilter drops nothing the sigmoid would keep: logits at, just below and just above
    logit(thr), NaN rows, and thresholds at 0 and 1. Every kept anchor survives NMS (threshold 1)."""
    head, _ = tiny_head("model.head.nms_threshold=1.0", "model.head.nms_pre_max=100000",
                        "model.head.nms_post_max=100000")
    N = head.num_anchors
    g = torch.Generator().manual_seed(7)
    cls = torch.randn(1, N, 3, generator=g) * 4
    if 0 < thr < 1:
        at = math.log(thr / (1 - thr))
        cls[0, :30, 1] = at
        cls[0, 30:60, 2] = torch.nextafter(torch.tensor(at), torch.tensor(-math.inf)).item()
        cls[0, 60:90, 0] = torch.nextafter(torch.tensor(at), torch.tensor(math.inf)).item()
    cls[0, 90:95, 1] = float("nan")
    cls[0, 95:100, 2] = 30.0  # sigmoid 1.0 in float32
    pred = HeadPredictions(cls, torch.zeros(1, N, 7), torch.zeros(1, N, 2))
    probs = torch.sigmoid(cls[0].double()).float()  # detect's scores: the sigmoid in float64, rounded
    ref = probs.max(-1)
    want = ref.values >= thr  # NaN rows compare False
    dets = head.detect(pred, score_threshold=thr)
    assert len(dets) == int(want.sum())
    torch.testing.assert_close(dets.scores.sort().values, ref.values[want].sort().values, rtol=0, atol=0)
    labels = sorted(zip(dets.scores.tolist(), dets.labels.tolist()))
    assert labels == sorted(zip(ref.values[want].tolist(), ref.indices[want].tolist()))


@pytest.mark.parametrize("crowded", [False, True])
@pytest.mark.parametrize("with_cells", [False, True])
def test_detect_map_is_detect_of_the_head_over_the_map(with_cells, crowded):
    """detect_map (classes everywhere, boxes only where an anchor passes) against detect(head(map)), with the
    map's features replaced at a few cells of both samples as at_cells writes them; ``crowded``: nearly every
    anchor passes (untrained weights), so detect_map takes the dense head."""
    head, _ = tiny_head("model.head.nms_threshold=0.3")
    g = torch.Generator().manual_seed(5)
    with torch.no_grad():
        for conv in (head.conv_cls, head.conv_box, head.conv_dir):
            conv.weight.copy_(torch.randn(conv.weight.shape, generator=g))
            conv.bias.copy_(torch.randn(conv.bias.shape, generator=g) * 0.3)
        head.conv_cls.bias.add_(4.0 if crowded else -6.0)  # ~8 % of the anchors pass, or nearly all
    x = torch.randn(2, 4, 8, 8, generator=g)
    cells = None
    dense = x
    if with_cells:
        target = torch.tensor([3, 9, 10, 40, 64 + 0, 64 + 27, 64 + 63])
        value = torch.randn(len(target), 4, generator=g) * 2
        dense = x.clone()
        dense.view(2, 4, 64)[target // 64, :, target % 64] = value
        cells = (target, value)
    want = head.detect(head(dense), score_threshold=0.2)
    dense_calls = []
    real = head.detect
    head.detect = lambda *a, **k: dense_calls.append(1) or real(*a, **k)
    got = head.detect_map(x, score_threshold=0.2, cells=cells)
    head.detect = real
    assert len(dense_calls) == int(crowded)  # the sparse path unless nearly every anchor passes
    assert len(want) > 10 and len(got) == len(want)
    torch.testing.assert_close(got.scores, want.scores, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(got.boxes, want.boxes, rtol=1e-5, atol=1e-5)
    assert torch.equal(got.labels, want.labels) and torch.equal(got.batch_index, want.batch_index)
    assert torch.equal(got.bev_index, want.bev_index)
    if with_cells:  # the replaced cells matter: without them the detections differ
        plain = head.detect(head(x), score_threshold=0.2)
        assert len(plain) != len(want) or not torch.allclose(plain.scores, want.scores)
