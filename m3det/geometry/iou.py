"""Rotated-box overlap measures and rotated NMS, vectorised in pure torch (CPU and GPU, any float dtype).

Boxes are radar-frame ``[x, y, z, l, w, h, yaw]`` (z at the centre) or BEV ``[x, y, l, w, yaw]``. Every function
works on whole batches of box pairs at once and returns tensors on the inputs' device and in their dtype.

Two batched polygon kernels carry everything:

* intersection of two rotated rectangles: the intersection polygon's vertices are the corners of each rectangle
  that lie inside the other plus the crossing points of their edges; sorted by angle around their mean they
  give the area by the shoelace formula (unused slots repeat the first vertex, so they add nothing);
* area of the convex hull of the 8 corners of a pair (for GIoU): Andrew's monotone chain whose stacks are
  tensors of indices, so all pairs advance together through the fixed 8 points.

Pairs whose circumscribed circles are apart, or that a separating axis proves disjoint, skip the intersection
kernel (their area is exactly 0 either way). Rotated NMS needs only whether IoU exceeds its threshold for pairs in
score order; pairs whose IoU an upper bound from the box parameters keeps below it, or whose inscribed discs
already overlap by more than it, skip the kernel too.

Both kernels run in a per-pair frame centred on the first box. The intersection accepts points within a tolerance scaled
to the coordinates and drops ill-conditioned edge crossings unless they lie on both boxes; the hull uses exact
orientation signs. Identical, touching, nested and (near-)parallel boxes give finite results; against an exact rational reference
the areas were within 1e-11 m² in float64, and in float32 within 1e-4 m² for car-sized boxes (up to 2e-3 m² for
centimetre-thin slivers).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor

from m3det.geometry.boxes import bev_corners

__all__ = [
    "bev_intersection_area",
    "bev_iou",
    "iou_3d",
    "giou_3d",
    "giou_3d_aligned",
    "giou_3d_pairs",
    "nearest_bev_iou",
    "rotated_nms",
    "batched_rotated_nms",
]

# Box pairs processed per chunk: bounds peak memory (a pair needs a few KiB of intermediates) on CPU and GPU.
PAIRS_PER_CHUNK = 1 << 16
# Geometric tolerance in units of the dtype's machine epsilon times the coordinate scale of a pair.
TOL_ULPS = 64.0
# Sort key for unused candidate slots: larger than any atan2 angle.
_UNUSED_ANGLE = 4.0


def _cross(a: Tensor, b: Tensor) -> Tensor:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _bev_params(boxes: Tensor, name: str) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """(x, y, l, w, yaw), each ``[N]``, from ``[N, 7]`` or ``[N, 5]`` boxes."""
    if boxes.dim() != 2 or boxes.shape[-1] not in (5, 7):
        raise ValueError(f"{name}: expected boxes of shape [N, 7] or [N, 5], got {list(boxes.shape)}")
    if not boxes.is_floating_point():
        raise ValueError(f"{name}: expected a floating-point tensor, got {boxes.dtype}")
    if boxes.shape[-1] == 7:
        return boxes[:, 0], boxes[:, 1], boxes[:, 3], boxes[:, 4], boxes[:, 6]
    return boxes[:, 0], boxes[:, 1], boxes[:, 2], boxes[:, 3], boxes[:, 4]


def _check_3d(boxes: Tensor, name: str) -> None:
    if boxes.dim() != 2 or boxes.shape[-1] != 7 or not boxes.is_floating_point():
        raise ValueError(f"{name}: expected float boxes of shape [N, 7], got {list(boxes.shape)} {boxes.dtype}")


def _corner_offsets(boxes: Tensor, name: str) -> tuple[Tensor, Tensor]:
    """``[N, 2]`` centres and ``[N, 4, 2]`` CCW corners relative to them (bev_corners of the box at the origin)."""
    x, y, l, w, yaw = _bev_params(boxes, name)
    zero = torch.zeros_like(x)
    return torch.stack([x, y], -1), bev_corners(torch.stack([zero, zero, l, w, yaw], -1))


def _circumradius(l: Tensor, w: Tensor) -> Tensor:
    return 0.5 * torch.sqrt(l**2 + w**2)


def _circles_meet(dx: Tensor, dy: Tensor, ra: Tensor, rb: Tensor) -> Tensor:
    """Whether circumscribed circles of radii ``ra``, ``rb`` whose centres are (dx, dy) apart overlap (broadcast):
    only such box pairs can intersect, so every overlap measure sends only them to the polygon kernels."""
    return dx**2 + dy**2 <= (ra + rb) ** 2


def _pair_corners(a: Tensor, b: Tensor, name: str) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """(centres_a, corners_a, centres_b, corners_b) of :func:`_corner_offsets`, computed once when ``b is a``."""
    centre_a, off_a = _corner_offsets(a, name)
    centre_b, off_b = (centre_a, off_a) if b is a else _corner_offsets(b, name)
    return centre_a, off_a, centre_b, off_b


def _over_pairs(fn: Callable[[Tensor, Tensor], Tensor], a: Tensor, b: Tensor, ia: Tensor, ib: Tensor,
                name: str, corners: tuple[Tensor, Tensor, Tensor, Tensor] | None = None) -> Tensor:
    """``[P]`` values of ``fn(corners_a, corners_b)`` for the pairs (a[ia], b[ib]), PAIRS_PER_CHUNK at a time.

    ``fn`` gets two ``[p, 4, 2]`` CCW corner sets in a frame centred on the first box of each pair, which keeps
    the polygon arithmetic at the precision of the box sizes rather than of their distance from the origin.
    ``corners``: :func:`_pair_corners` of ``a``, ``b`` when the caller already has them.
    """
    centre_a, off_a, centre_b, off_b = _pair_corners(a, b, name) if corners is None else corners
    out = []
    for s in range(0, len(ia), PAIRS_PER_CHUNK):
        ja, jb = ia[s:s + PAIRS_PER_CHUNK], ib[s:s + PAIRS_PER_CHUNK]
        shift = centre_b[jb] - centre_a[ja]
        out.append(fn(off_a[ja], off_b[jb] + shift[:, None, :]))
    return torch.cat(out) if out else a.new_zeros(0)


def _pair_tolerance(*point_sets: Tensor) -> Tensor:
    """``[P]`` distance tolerance: TOL_ULPS machine epsilons of the largest coordinate of each pair (at least 1 m)."""
    scale = torch.stack([p.detach().abs().flatten(1).amax(1) for p in point_sets], -1).amax(-1)
    return TOL_ULPS * torch.finfo(scale.dtype).eps * scale.clamp(min=1.0)


def _inside(points: Tensor, poly: Tensor, edges: Tensor, tol: Tensor) -> Tensor:
    """``[P, K]`` whether points ``[P, K, 2]`` lie in the CCW polygons ``[P, 4, 2]`` (boundary within tol included)."""
    rel = points[:, :, None, :] - poly[:, None, :, :]                       # [P, K, 4, 2]
    lens = edges.norm(dim=-1).clamp(min=torch.finfo(points.dtype).tiny)     # [P, 4]
    signed_dist = _cross(edges[:, None], rel) / lens[:, None]               # [P, K, 4]
    return (signed_dist >= -tol[:, None, None]).all(-1)


SEPARATION_TOLS = 4.0
"""A pair counts as disjoint when an axis separates it by more than this many of its tolerances: a corner or an
edge crossing then lies outside the other rectangle by more than ``sqrt(2)`` tolerances, so the polygon kernel
would find no vertex and return exactly 0 too."""


def _separated(ca: Tensor, cb: Tensor, margin: Tensor) -> Tensor:
    """``[P]`` whether one of the four edge normals of the rectangles ``ca``, ``cb`` ``[P, 4, 2]`` leaves a gap wider
    than ``margin`` ``[P]`` between their projections (separating-axis test, exact for rectangles)."""
    axes = torch.cat([ca[:, 1:3] - ca[:, 0:2], cb[:, 1:3] - cb[:, 0:2]], 1)  # the two edge directions of each
    axes = axes / axes.norm(dim=-1, keepdim=True).clamp(min=torch.finfo(ca.dtype).tiny)
    proj_a = (ca[:, None] * axes[:, :, None]).sum(-1)  # [P, 4 axes, 4 corners]
    proj_b = (cb[:, None] * axes[:, :, None]).sum(-1)
    gap = torch.maximum(proj_b.amin(-1) - proj_a.amax(-1), proj_a.amin(-1) - proj_b.amax(-1))
    return (gap > margin[:, None]).any(-1)


def _twice_area(c: Tensor) -> Tensor:
    """``[P]`` twice the signed area of the rectangles ``c [P, 4, 2]`` (the cross product of two adjacent edges)."""
    return _cross(c[:, 1] - c[:, 0], c[:, 3] - c[:, 0])


def _pair_intersection(ca: Tensor, cb: Tensor) -> Tensor:
    """``[P]`` area of the intersection of CCW rectangles ``ca``, ``cb`` ``[P, 4, 2]``: 0 for pairs a separating axis
    proves disjoint and for zero-area rectangles, the polygon kernel for the others."""
    sep = _separated(ca.detach(), cb.detach(), SEPARATION_TOLS * _pair_tolerance(ca, cb))
    # a rectangle of zero area (l or w exactly 0) meets nothing; the inside test would accept every point for it
    sep = sep | (_twice_area(ca.detach()) == 0) | (_twice_area(cb.detach()) == 0)
    if not bool(sep.any()):
        return _polygon_intersection(ca, cb)
    keep = torch.nonzero(~sep).squeeze(1)
    out = ca.new_zeros(len(ca))
    if len(keep):
        out = out.index_put((keep,), _polygon_intersection(ca[keep], cb[keep]))
    return out


def _polygon_intersection(ca: Tensor, cb: Tensor) -> Tensor:
    """``[P]`` area of the intersection of CCW convex quadrilaterals ``ca``, ``cb`` ``[P, 4, 2]``."""
    tol = _pair_tolerance(ca, cb)
    ea = torch.roll(ca, -1, dims=1) - ca
    eb = torch.roll(cb, -1, dims=1) - cb
    a_in_b = _inside(ca, cb, eb, tol)
    b_in_a = _inside(cb, ca, ea, tol)

    # Edge crossings: ca_i + t ea_i = cb_j + u eb_j. A crossing point is kept only if it lies inside cb (within
    # tol): for (near-)parallel or collinear edges t and u are ill-conditioned, and this check alone keeps such
    # points on the boundary of the intersection. Exactly parallel pairs are skipped; their overlap's ends are
    # corners, which the corner tests supply.
    r, s = ea[:, :, None, :], eb[:, None, :, :]                             # [P, 4, 1, 2], [P, 1, 4, 2]
    q = cb[:, None, :, :] - ca[:, :, None, :]                                # [P, 4, 4, 2]
    den = _cross(r, s)
    len_r = r.norm(dim=-1).clamp(min=torch.finfo(ca.dtype).tiny)
    not_parallel = den.abs() > torch.finfo(ca.dtype).eps * len_r * s.norm(dim=-1)
    t = _cross(q, s) / torch.where(not_parallel, den, torch.ones_like(den))
    tol_t = tol[:, None, None] / len_r
    on_edge = not_parallel & (t >= -tol_t) & (t <= 1 + tol_t)
    t = torch.where(on_edge, t.clamp(0, 1), torch.zeros_like(t))
    cross_pts = (ca[:, :, None, :] + t[..., None] * r).flatten(1, 2)         # [P, 16, 2]
    crossing = on_edge.flatten(1, 2) & _inside(cross_pts, cb, eb, tol)

    pts = torch.cat([ca, cb, cross_pts], 1)                                  # [P, 24, 2]
    valid = torch.cat([a_in_b, b_in_a, crossing], 1)                         # [P, 24]
    pts = torch.where(valid[..., None], pts, torch.zeros_like(pts))
    count = valid.sum(1, keepdim=True).clamp(min=1)
    centre = pts.sum(1) / count
    rel = torch.where(valid[..., None], pts - centre[:, None], torch.zeros_like(pts))
    # Angles only order the vertices (no gradient; atan2 at the origin would give NaN gradients).
    flat = rel.detach()
    angle = torch.where(valid, torch.atan2(flat[..., 1], flat[..., 0]), torch.full_like(flat[..., 0], _UNUSED_ANGLE))
    order = angle.argsort(dim=1)
    rel = rel.gather(1, order[..., None].expand_as(rel))
    valid = valid.gather(1, order)
    rel = torch.where(valid[..., None], rel, rel[:, :1])                     # unused slots repeat vertex 0
    area = 0.5 * _cross(rel, torch.roll(rel, -1, dims=1)).sum(1)
    return area.clamp(min=0)


def _cyclic_neighbours(alive: Tensor) -> tuple[Tensor, Tensor]:
    """``[P, K]`` index of the previous and of the next alive slot of each slot of ``alive [P, K]``, cyclically."""
    P, K = alive.shape
    pos = torch.arange(K, device=alive.device).expand(P, K)
    if bool(alive.all()):  # the usual case (no duplicate points): the plain ring
        return pos.roll(1, 1), pos.roll(-1, 1)
    prefix = torch.where(alive, pos, -1).cummax(1).values  # last alive slot at or before i
    suffix = torch.where(alive, pos, K).flip(1).cummin(1).values.flip(1)  # first alive slot at or after i
    before = torch.cat([prefix.new_full((P, 1), -1), prefix[:, :-1]], 1)
    after = torch.cat([suffix[:, 1:], suffix.new_full((P, 1), K)], 1)
    return (torch.where(before < 0, prefix[:, -1:], before), torch.where(after >= K, suffix[:, :1], after))


def _pair_hull_area(pts: Tensor) -> Tensor:
    """``[P]`` area of the convex hull of ``[P, K, 2]`` points, batched over P in a few whole-batch passes.

    The points are put in angular order around their mean (inside the hull; ties: farthest first) and exact
    duplicates dropped. That polygon is star-shaped about the mean, and a vertex at which it does not turn left
    is no hull vertex (a hull vertex has both neighbours strictly on one side of a line through it), so such
    vertices go, pass after pass, until all turns are left: the hull. A handful of passes (each costs the same for
    the whole batch, unlike a point-by-point chain); the decisions use detached coordinates, the shoelace area
    is differentiable. The ring lives in flat ``[P * K]`` arrays with flat neighbour indexes (one index_select a
    lookup, the cheapest gather on a CPU).
    """
    P, K = pts.shape[:2]
    rel = pts - pts.mean(1, keepdim=True)
    flat = rel.detach()
    by_radius = flat.norm(dim=-1).argsort(dim=1, descending=True, stable=True)
    angle = torch.atan2(flat[..., 1], flat[..., 0]).gather(1, by_radius)
    order = by_radius.gather(1, angle.argsort(dim=1, stable=True))
    base = torch.arange(P, device=pts.device)[:, None] * K
    order = (order + base).reshape(-1)  # flat slot of each ring position
    x, y = (flat[..., i].reshape(-1).index_select(0, order) for i in (0, 1))  # [P * K] in ring order
    # equal points have equal angles and radii, so they sit side by side in the ring: keep the first of each run
    alive = torch.ones(P, K, dtype=torch.bool, device=pts.device)
    xk, yk = x.view(P, K), y.view(P, K)
    alive[:, 1:] = (xk[:, 1:] != xk[:, :-1]) | (yk[:, 1:] != yk[:, :-1])
    prev, nxt = (i.add(base).reshape(-1) for i in _cyclic_neighbours(alive))
    alive = alive.reshape(-1)
    for _ in range(K):
        xp, yp, xn, yn = x.index_select(0, prev), y.index_select(0, prev), x.index_select(0, nxt), y.index_select(0, nxt)
        turn = (x - xp) * (yn - y) - (y - yp) * (xn - x)
        not_left = alive & (turn <= 0)
        # Not two neighbours in one pass: of two near-duplicate corners rounding may make both turns non-left,
        # and exactly one of them must stay; the next pass looks again.
        drop = not_left & ~not_left.index_select(0, prev)
        if not bool(drop.any()):
            break
        alive = alive & ~drop
        # unlink the dropped slots: their neighbours stay (never two neighbours), so one hop skips each
        prev, nxt = (torch.where(drop.index_select(0, i), i.index_select(0, i), i) for i in (prev, nxt))
    ring = rel.reshape(P * K, 2).index_select(0, order)  # differentiable coordinates in ring order
    nb = ring.index_select(0, nxt)
    terms = ring[:, 0] * nb[:, 1] - ring[:, 1] * nb[:, 0]
    return 0.5 * torch.where(alive, terms, torch.zeros_like(terms)).view(P, K).sum(1)


def _hull_of_pair(ca: Tensor, cb: Tensor) -> Tensor:
    return _pair_hull_area(torch.cat([ca, cb], 1))


def _check_pair(a: Tensor, b: Tensor, name: str) -> None:
    if a.device != b.device or a.dtype != b.dtype:
        raise ValueError(f"{name}: a and b must share device and dtype, got {a.device}/{a.dtype} "
                         f"and {b.device}/{b.dtype}")


def bev_intersection_area(a: Tensor, b: Tensor) -> Tensor:
    """Exact BEV intersection areas of rotated rectangles.

    Args:
        a: ``[N, 5]`` (x, y, l, w, yaw) or ``[N, 7]`` boxes.
        b: ``[M, 5]`` or ``[M, 7]`` boxes (same dtype and device as ``a``).

    Returns:
        ``[N, M]`` areas in m², in the inputs' dtype and on their device. Only pairs whose circumscribed circles
        overlap are evaluated; all others are exactly 0.
    """
    _check_pair(a, b, "bev_intersection_area")
    xa, ya, la, wa, _ = _bev_params(a, "bev_intersection_area")
    xb, yb, lb, wb, _ = _bev_params(b, "bev_intersection_area")
    out = a.new_zeros(len(a), len(b))
    if out.numel() == 0:
        return out
    meet = _circles_meet(xa[:, None] - xb[None], ya[:, None] - yb[None], _circumradius(la, wa)[:, None],
                         _circumradius(lb, wb)[None])
    ia, ib = torch.nonzero(meet, as_tuple=True)
    if len(ia):
        out[ia, ib] = _over_pairs(_pair_intersection, a, b, ia, ib, "bev_intersection_area")
    return out


def _safe_ratio(num: Tensor, den: Tensor) -> Tensor:
    return num / den.clamp(min=torch.finfo(den.dtype).tiny)


def bev_iou(a: Tensor, b: Tensor) -> Tensor:
    """Rotated BEV IoU, ``[N, 5|7]`` x ``[M, 5|7]`` -> ``[N, M]`` in [0, 1] (0 where both areas are 0)."""
    inter = bev_intersection_area(a, b)
    _, _, la, wa, _ = _bev_params(a, "bev_iou")
    _, _, lb, wb, _ = _bev_params(b, "bev_iou")
    union = (la * wa)[:, None] + (lb * wb)[None] - inter
    return _safe_ratio(inter, union).clamp(0, 1)


def _height_overlap(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """Overlap and enclosing heights of broadcastable z-ranges (centre z, height h)."""
    za, ha, zb, hb = a[..., 2], a[..., 5], b[..., 2], b[..., 5]
    top_a, bot_a, top_b, bot_b = za + ha / 2, za - ha / 2, zb + hb / 2, zb - hb / 2
    overlap = (torch.minimum(top_a, top_b) - torch.maximum(bot_a, bot_b)).clamp(min=0)
    enclosing = torch.maximum(top_a, top_b) - torch.minimum(bot_a, bot_b)
    return overlap, enclosing


def iou_3d(a: Tensor, b: Tensor) -> Tensor:
    """Rotated 3D IoU of ``[N, 7]`` and ``[M, 7]`` boxes (z at the centre) -> ``[N, M]`` in [0, 1]."""
    _check_3d(a, "iou_3d")
    _check_3d(b, "iou_3d")
    overlap_h, _ = _height_overlap(a[:, None], b[None])
    inter = bev_intersection_area(a, b) * overlap_h
    vol_a, vol_b = a[:, 3:6].prod(-1), b[:, 3:6].prod(-1)
    return _safe_ratio(inter, vol_a[:, None] + vol_b[None] - inter).clamp(0, 1)


def _check_positive_dims(boxes: Tensor, name: str) -> None:
    if bool((boxes[:, 3:6] <= 0).any()):
        raise ValueError(f"{name}: box dimensions l, w, h must be > 0")


def _giou_from_parts(a: Tensor, b: Tensor, inter_bev: Tensor, hull_area: Tensor) -> Tensor:
    overlap_h, enclosing_h = _height_overlap(a, b)
    inter = inter_bev * overlap_h
    union = a[..., 3:6].prod(-1) + b[..., 3:6].prod(-1) - inter
    enclosing = hull_area * enclosing_h
    return inter / union - (enclosing - union) / enclosing


def giou_3d(a: Tensor, b: Tensor) -> Tensor:
    """GIoU-3D of ``[N, 7]`` and ``[M, 7]`` boxes -> ``[N, M]`` in (-1, 1] (tracking notes §2).

    I = BEV intersection x overlap height, U = vol_a + vol_b - I, C = area of the convex hull of the 8 BEV corners
    x enclosing height; GIoU = I/U - (C - U)/C. The heights use the containment-safe form
    ``max(0, min(tops) - max(bottoms))`` and ``max(tops) - min(bottoms)``.

    Raises:
        ValueError: if a box has l, w or h <= 0, or the shapes are not [*, 7].
    """
    _check_3d(a, "giou_3d")
    _check_3d(b, "giou_3d")
    _check_pair(a, b, "giou_3d")
    _check_positive_dims(a, "giou_3d")
    _check_positive_dims(b, "giou_3d")
    inter_bev = bev_intersection_area(a, b)
    hull = a.new_zeros(len(a), len(b))
    if hull.numel():
        ia, ib = (g.flatten() for g in torch.meshgrid(torch.arange(len(a), device=a.device),
                                                       torch.arange(len(b), device=a.device), indexing="ij"))
        hull = _over_pairs(_hull_of_pair, a, b, ia, ib, "giou_3d").view(len(a), len(b))
    return _giou_from_parts(a[:, None], b[None], inter_bev, hull)


def giou_3d_aligned(a: Tensor, b: Tensor) -> Tensor:
    """GIoU-3D of corresponding boxes: ``[N, 7]``, ``[N, 7]`` -> ``[N]`` (the diagonal of :func:`giou_3d`).

    Raises:
        ValueError: as :func:`giou_3d`, or if ``a`` and ``b`` differ in length.
    """
    _check_3d(a, "giou_3d_aligned")
    _check_3d(b, "giou_3d_aligned")
    if len(a) != len(b):
        raise ValueError(f"giou_3d_aligned: a and b must have the same length, got {len(a)} and {len(b)}")
    idx = torch.arange(len(a), device=a.device)
    return giou_3d_pairs(a, b, idx, idx)


def giou_3d_pairs(a: Tensor, b: Tensor, ia: Tensor, ib: Tensor) -> Tensor:
    """GIoU-3D of the pairs ``(a[ia], b[ib])``: ``[N, 7]``, ``[M, 7]`` boxes and ``[P]`` int64 indexes -> ``[P]``,
    the entries of :func:`giou_3d` at those pairs. Each box's corners are computed once, however many pairs it is
    in (a tracker compares every detection with every track of its class).

    Raises:
        ValueError: as :func:`giou_3d`.
    """
    name = "giou_3d_pairs"
    _check_3d(a, name)
    _check_3d(b, name)
    _check_pair(a, b, name)
    _check_positive_dims(a, name)
    _check_positive_dims(b, name)
    if len(ia) == 0:
        return a.new_zeros(0)
    xa, ya, la, wa, _ = _bev_params(a, name)
    xb, yb, lb, wb, _ = _bev_params(b, name)
    near = torch.nonzero(_circles_meet(xa[ia] - xb[ib], ya[ia] - yb[ib], _circumradius(la, wa)[ia],
                                       _circumradius(lb, wb)[ib])).squeeze(1)
    corners = _pair_corners(a, b, name)
    inter_bev = a.new_zeros(len(ia))
    if len(near):
        inter_bev = inter_bev.index_put((near,), _over_pairs(_pair_intersection, a, b, ia[near], ib[near], name,
                                                             corners))
    hull = _over_pairs(_hull_of_pair, a, b, ia, ib, name, corners)
    return _giou_from_parts(a[ia], b[ib], inter_bev, hull)


def _limit_period(angle: Tensor, offset: float, period: float) -> Tensor:
    return angle - torch.floor(angle / period + offset) * period


def nearest_bev_iou(a: Tensor, b: Tensor) -> Tensor:
    """OpenPCDet's "nearest BEV" IoU (anchor assignment): ``[N, 5|7]`` x ``[M, 5|7]`` -> ``[N, M]``.

    Each box becomes the axis-aligned box of its centre with l and w swapped when
    ``|limit_period(yaw, 0.5, pi)| >= pi/4`` (i.e. the heading is closer to the y axis), then plain 2D IoU.
    """
    _check_pair(a, b, "nearest_bev_iou")

    def axis_aligned(boxes: Tensor) -> Tensor:
        x, y, l, w, yaw = _bev_params(boxes, "nearest_bev_iou")
        swap = _limit_period(yaw, 0.5, math.pi).abs() >= math.pi / 4
        dx, dy = torch.where(swap, w, l), torch.where(swap, l, w)
        return torch.stack([x - dx / 2, y - dy / 2, x + dx / 2, y + dy / 2], -1)

    ra, rb = axis_aligned(a), axis_aligned(b)
    lo = torch.maximum(ra[:, None, :2], rb[None, :, :2])
    hi = torch.minimum(ra[:, None, 2:], rb[None, :, 2:])
    inter = (hi - lo).clamp(min=0).prod(-1)
    area_a = (ra[:, 2:] - ra[:, :2]).prod(-1)
    area_b = (rb[:, 2:] - rb[:, :2]).prod(-1)
    return _safe_ratio(inter, area_a[:, None] + area_b[None] - inter)


NMS_BOUND_MARGIN = 1e-3
"""NMS takes a pair as overlapping without the polygon kernel only when a lower bound of its IoU exceeds the
threshold by this much (far more than the kernel's float32 error on boxes of pedestrian size and up)."""


def _inscribed_lens_area(d: Tensor, r1: Tensor, r2: Tensor) -> Tensor:
    """Area of the intersection of two discs of radii ``r1``, ``r2`` whose centres are ``d`` apart (elementwise)."""
    small, large = torch.minimum(r1, r2), torch.maximum(r1, r2)
    safe_d = d.clamp(min=torch.finfo(d.dtype).tiny)
    c1 = ((d**2 + r1**2 - r2**2) / (2 * safe_d * r1.clamp(min=torch.finfo(d.dtype).tiny))).clamp(-1, 1)
    c2 = ((d**2 + r2**2 - r1**2) / (2 * safe_d * r2.clamp(min=torch.finfo(d.dtype).tiny))).clamp(-1, 1)
    kite = ((-d + r1 + r2) * (d + r1 - r2) * (d - r1 + r2) * (d + r1 + r2)).clamp(min=0).sqrt()
    partial = r1**2 * torch.acos(c1) + r2**2 * torch.acos(c2) - 0.5 * kite
    full = math.pi * small**2
    return torch.where(d <= large - small, full, torch.where(d >= r1 + r2, torch.zeros_like(d), partial))


DISC_CHAIN = (-1.0, 0.0, 1.0)
"""Where NMS's inscribed discs sit along a box's long axis, in units of ``(long - short) / 2`` from the centre:
three discs of the short side's diameter (both ends and the middle) fill an elongated box far better than one."""


def _disc_chain_overlap(b: Tensor, ia: Tensor, ib: Tensor) -> Tensor:
    """``[P]`` a lower bound on the intersection area of the boxes ``b[ia]``, ``b[ib]`` (``[N, 5|7]``, float64): the
    largest lens of a disc of the one box's chain (:data:`DISC_CHAIN`) with a disc of the other's. Each disc lies
    inside its box, so each lens lies inside both. A box's discs share one radius, so the largest lens is the one
    of the closest two centres (a lens shrinks as its discs move apart): one lens per pair."""
    x, y, l, w, yaw = _bev_params(b, "rotated_nms")
    radius = 0.5 * torch.minimum(l, w)
    half = 0.5 * (torch.maximum(l, w) - torch.minimum(l, w))
    ax = torch.where(l >= w, torch.cos(yaw), -torch.sin(yaw)) * half  # towards the ends of the long side
    ay = torch.where(l >= w, torch.sin(yaw), torch.cos(yaw)) * half
    k = torch.tensor(DISC_CHAIN, dtype=b.dtype, device=b.device)
    xa, ya = x[ia, None] + k * ax[ia, None], y[ia, None] + k * ay[ia, None]  # [P, 3] disc centres
    xb, yb = x[ib, None] + k * ax[ib, None], y[ib, None] + k * ay[ib, None]
    d2 = (xa[:, :, None] - xb[:, None]) ** 2 + (ya[:, :, None] - yb[:, None]) ** 2  # [P, 3, 3]
    return _inscribed_lens_area(d2.flatten(1).amin(1).sqrt(), radius[ia], radius[ib])


NMS_APART_MARGIN = 1e-3
"""NMS takes a pair as disjoint without the polygon kernel when a separating axis leaves a gap wider than this
many metres per metre of the pair's extent (centre distance plus both circumradii, at least 1 m; float64 from the
box parameters): in float32 that is 30 times the kernel's own separation tolerance (SEPARATION_TOLS * TOL_ULPS
machine epsilons of the pair's coordinates), so the kernel would have returned exactly 0 for the pair too."""

NMS_SHORTCUT_DTYPES = (torch.float32, torch.float64)
"""The dtypes whose polygon kernel errs far less than NMS_APART_MARGIN and NMS_BOUND_MARGIN: only for them do the
parameter bounds decide pairs (in half precision the kernel's own rounding exceeds both margins)."""


def _slab_bounds(b: Tensor, ia: Tensor, ib: Tensor) -> tuple[Tensor, Tensor]:
    """From the parameters of the boxes ``b[ia]``, ``b[ib]`` (``[N, 5|7]``) alone, no corners: ``[P]`` the widest
    gap one of the four edge normals leaves between their projections (> 0: disjoint, the separating-axis test,
    exact for rectangles) and ``[P]`` an upper bound on their intersection area (the intersection lies in each
    box's own rectangle of the two projection overlaps onto its axes; the smaller of the two)."""
    x, y, l, w, yaw = _bev_params(b, "rotated_nms")
    dx, dy = x[ib] - x[ia], y[ib] - y[ia]
    ca, sa, cb, sb = torch.cos(yaw[ia]), torch.sin(yaw[ia]), torch.cos(yaw[ib]), torch.sin(yaw[ib])
    cos_d = (ca * cb + sa * sb).abs()  # |cos| and |sin| of the yaw difference
    sin_d = (sa * cb - ca * sb).abs()
    la, wa, lb, wb = 0.5 * l[ia], 0.5 * w[ia], 0.5 * l[ib], 0.5 * w[ib]
    # per axis: the centre offset along it, the own box's half extent, the other box's projected half extent
    offset = torch.stack([dx * ca + dy * sa, dy * ca - dx * sa, dx * cb + dy * sb, dy * cb - dx * sb]).abs()  # [4, P]
    own = torch.stack([la, wa, lb, wb])
    other = torch.stack([lb * cos_d + wb * sin_d, lb * sin_d + wb * cos_d,
                         la * cos_d + wa * sin_d, la * sin_d + wa * cos_d])
    gap = (offset - own - other).amax(0)
    overlap = (torch.minimum(own, offset + other) - torch.maximum(-own, offset - other)).clamp(min=0)
    return gap, torch.minimum(overlap[0] * overlap[1], overlap[2] * overlap[3])


def _surely_suppressed(sure: np.ndarray, unsure: np.ndarray) -> np.ndarray:
    """``[N]`` bool: the boxes that greedy NMS over ``[N, N]`` overlaps (boxes in score order, entries i < j)
    suppresses whatever the ``unsure`` entries turn out to be, given that every ``sure`` entry is an overlap.

    One pass in score order (an entry only points down the order): a box that no box before it may overlap, except
    boxes already known suppressed, is surely kept; a sure overlap with a surely kept box surely suppresses.
    """
    out = np.zeros(len(sure), dtype=bool)
    doubt = np.zeros(len(sure), dtype=bool)  # some box not known suppressed may overlap it
    for i in range(len(sure)):
        if out[i]:
            continue
        if doubt[i]:
            doubt |= sure[i] | unsure[i]
        else:
            out |= sure[i]
            doubt |= unsure[i]
    return out


def _later_overlaps(top: Tensor, iou_threshold: float, labels: Tensor | None = None, lazy: bool = False) -> Tensor:
    """``[N, N]`` bool, entry (i, j) for i < j: ``bev_iou(top[i], top[j]) > iou_threshold`` (and, with ``labels``
    ``[N]``, ``labels[i] == labels[j]``); False elsewhere.

    Greedy NMS over boxes in score order reads only these entries. With ``lazy``, pairs with a box that greedy NMS
    suppresses anyway (:func:`_surely_suppressed`, from the pairs the shortcuts below decide) are not sent to the
    polygon kernel and read False: the greedy pass ends the same, and most kernel pairs of anchor clusters are
    among suppressed boxes. A pair is decided without the polygon kernel
    when its circumscribed circles are apart and, for float32 / float64 boxes of positive sizes
    (:data:`NMS_SHORTCUT_DTYPES`), when a separating axis leaves a gap wider than :data:`NMS_APART_MARGIN`, when an
    upper bound of the intersection gives an IoU below the threshold by ``NMS_BOUND_MARGIN`` (both
    :func:`_slab_bounds`) or when discs inscribed in the two boxes already overlap by more than
    ``iou_threshold + NMS_BOUND_MARGIN`` of their summed areas (IoU is at least that, :func:`_disc_chain_overlap`).
    The rest get :func:`bev_iou`'s own per-pair arithmetic; the margins exceed its rounding (boxes of pedestrian
    size and up), so the result is the same.
    """
    n = len(top)
    x, y, l, w, _ = _bev_params(top, "rotated_nms")
    over = torch.zeros(n, n, dtype=torch.bool, device=top.device)
    if n < 2:
        return over
    upper = torch.ones(n, n, dtype=torch.bool, device=top.device).triu(1)
    if labels is not None:  # only pairs of one class count, for the pair tests and the suppressed boxes alike
        upper &= labels[:, None] == labels[None]
    if iou_threshold < 0:  # every IoU is >= 0
        return upper
    reach = _circumradius(l, w)
    # one broadcast over the whole matrix: cheaper than gathering the N^2 / 2 pairs first
    near = _circles_meet(x[:, None] - x[None], y[:, None] - y[None], reach[:, None], reach[None]) & upper
    ia, ib = torch.nonzero(near, as_tuple=True)
    b = top.detach().to(torch.float64)
    area = b[:, 3] * b[:, 4] if b.shape[1] == 7 else b[:, 2] * b[:, 3]
    ja, jb = ia, ib
    # the bounds assume rectangles of positive sizes (the kernel's corner order) and a kernel far more precise
    # than their margins
    if top.dtype in NMS_SHORTCUT_DTYPES and bool(((l > 0) & (w > 0)).all()):
        # most near pairs of NMS inputs are disjoint or meet at a corner: no IoU above the threshold is possible
        gap, upper_area = _slab_bounds(b, ia, ib)
        extent = (torch.hypot(x[ia] - x[ib], y[ia] - y[ib]) + reach[ia] + reach[ib]).to(torch.float64).clamp(min=1)
        total = area[ia] + area[ib]
        maybe = (gap <= NMS_APART_MARGIN * extent) & (
            upper_area > (iou_threshold - NMS_BOUND_MARGIN) * (total - upper_area))
        ia, ib = ia[maybe], ib[maybe]
        sure = _disc_chain_overlap(b, ia, ib) > (iou_threshold + NMS_BOUND_MARGIN) * total[maybe]
        over[ia[sure], ib[sure]] = True
        ja, jb = ia[~sure], ib[~sure]
        if lazy and len(ja):
            unsure = np.zeros((n, n), dtype=bool)
            unsure[ja.cpu().numpy(), jb.cpu().numpy()] = True
            gone = torch.from_numpy(_surely_suppressed(over.cpu().numpy(), unsure)).to(top.device)
            ask = ~(gone[ja] | gone[jb])
            ja, jb = ja[ask], jb[ask]
    if len(ja):
        inter = _over_pairs(_pair_intersection, top, top, ja, jb, "rotated_nms")
        union = (l * w)[ja] + (l * w)[jb] - inter
        over[ja, jb] = _safe_ratio(inter, union).clamp(0, 1) > iou_threshold
    return over


def _greedy_nms(boxes: Tensor, scores: Tensor, labels: Tensor | None, iou_threshold: float,
                pre_max: int | None, post_max: int | None) -> Tensor:
    name = "rotated_nms" if labels is None else "batched_rotated_nms"
    _bev_params(boxes, name)
    if scores.shape != (len(boxes),):
        raise ValueError(f"{name}: scores must have shape [{len(boxes)}], got {list(scores.shape)}")
    if labels is not None and labels.shape != (len(boxes),):
        raise ValueError(f"{name}: labels must have shape [{len(boxes)}], got {list(labels.shape)}")
    order = torch.sort(scores, descending=True, stable=True).indices
    if pre_max is not None:
        order = order[:pre_max]
    if post_max is not None and post_max <= 0:
        return order[:0]
    top = boxes[order]
    if top.device.type == "cpu" and top.dtype in NMS_SHORTCUT_DTYPES:
        # on a CPU the greedy pass and its IoUs run in compiled loops (geometry.compiled), in float64: each pair
        # it reaches costs a clipping of two quadrilaterals, not a share of a hundred whole-batch operations
        from m3det.geometry.compiled import greedy_nms_np

        x, y, l, w, yaw = (v.detach().cpu().numpy() for v in _bev_params(top, name))
        kept = greedy_nms_np(np.stack([x, y, l, w, yaw], 1), None if labels is None else
                             labels[order].cpu().numpy(), iou_threshold, post_max)
        return order[torch.from_numpy(kept)]
    return order[_greedy_kept(top, None if labels is None else labels[order], iou_threshold, post_max)]


def _greedy_kept(top: Tensor, labels: Tensor | None, iou_threshold: float, post_max: int | None) -> Tensor:
    """The vectorised greedy pass (GPU, half precision): ``[K]`` positions kept among the score-ordered ``top``."""
    over = _later_overlaps(top, iou_threshold, labels, lazy=True)
    # The greedy pass is inherently sequential; it runs on a CPU copy of the boolean matrix.
    over_np = over.cpu().numpy()
    suppressed = np.zeros(len(top), dtype=bool)
    keep: list[int] = []
    for i in range(len(top)):
        if suppressed[i]:
            continue
        keep.append(i)
        if post_max is not None and len(keep) >= post_max:
            break
        suppressed |= over_np[i]
    return torch.as_tensor(keep, dtype=torch.long, device=top.device)


def rotated_nms(boxes: Tensor, scores: Tensor, iou_threshold: float, pre_max: int | None = None,
                post_max: int | None = None) -> Tensor:
    """Greedy NMS by rotated BEV IoU.

    Args:
        boxes: ``[N, 7]`` or ``[N, 5]``.
        scores: ``[N]``.
        iou_threshold: a box is suppressed when its BEV IoU with a kept higher-scoring box is > this (strict).
        pre_max: consider only the ``pre_max`` highest-scoring boxes.
        post_max: return at most this many.

    Returns:
        ``[K]`` long indices into ``boxes`` of the kept boxes, by descending score (ties by index).
    """
    return _greedy_nms(boxes, scores, None, iou_threshold, pre_max, post_max)


def batched_rotated_nms(boxes: Tensor, scores: Tensor, labels: Tensor, iou_threshold: float,
                        pre_max: int | None = None, post_max: int | None = None) -> Tensor:
    """Per-class :func:`rotated_nms`: boxes suppress only boxes with the same label.

    ``labels`` is ``[N]`` (any integer dtype). ``pre_max`` and ``post_max`` apply to all classes together; the
    result ``[K]`` is ordered by descending score across classes.
    """
    return _greedy_nms(boxes, scores, labels, iou_threshold, pre_max, post_max)
