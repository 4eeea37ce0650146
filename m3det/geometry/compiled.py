"""Compiled per-pair loops (numba, float64, CPU): the GIoU-3D of box pairs (the tracker's association) and the greedy
pass of rotated NMS with its IoUs (:func:`m3det.geometry.iou.rotated_nms` on a CPU).

A tracker compares every detection of a frame with every track of its class: a few hundred pairs, most of them far
apart. That is too few for the vectorised torch kernels of :mod:`m3det.geometry.iou` to amortise their per-operation
cost (over a hundred whole-batch operations a call, sorting and hull passes included), while a plain loop over the
pairs takes microseconds once compiled. Same definitions as :func:`m3det.geometry.iou.giou_3d` (tracking notes §2):

* BEV intersection: Sutherland-Hodgman clipping of one rectangle by the other's four edges (0 when the
  circumscribed circles are apart);
* convex hull of the 8 BEV corners: Andrew's monotone chain, area by the shoelace formula;
* heights: the containment-safe overlap ``max(0, min(tops) - max(bottoms))`` and enclosing ``max(tops) - min(bottoms)``.

Both polygons are computed in a frame centred on the first box of the pair (precision of the box sizes, not of their
distance from the origin). The values agree with the torch kernel to float64 rounding (tests compare them with it and
with shapely). The first call in a process compiles the loops (cached on disk by numba where it can write).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["giou_3d_pairs_np", "greedy_nms_np"]

CLIP_VERTICES = 64
"""Scratch room of a clipped polygon: a convex one gains at most one vertex a clipping pass, but rounding could in
principle double it each of the four passes (4 -> 64); numba does not check bounds."""


def _compiled(fn):
    """``njit`` with numba's on-disk cache, or without it where numba finds no writable cache location (then each
    process compiles at its first call)."""
    try:
        return njit(cache=True, nogil=True)(fn)
    except RuntimeError:
        return njit(nogil=True)(fn)


@_compiled
def _corners(x, y, l, w, yaw, ox, oy, out):  # pragma: no cover - compiled
    """CCW BEV corners of a box, relative to (ox, oy), into ``out [4, 2]`` (boxes.bev_corners' order)."""
    c, s = math.cos(yaw), math.sin(yaw)
    hl, hw = 0.5 * l, 0.5 * w
    dx = (hl, hl, -hl, -hl)
    dy = (-hw, hw, hw, -hw)
    for k in range(4):
        out[k, 0] = x - ox + c * dx[k] - s * dy[k]
        out[k, 1] = y - oy + s * dx[k] + c * dy[k]


@_compiled
def _shoelace(pts, n):  # pragma: no cover - compiled
    area = 0.0
    for k in range(n):
        j = (k + 1) % n
        area += pts[k, 0] * pts[j, 1] - pts[k, 1] * pts[j, 0]
    return 0.5 * area


@_compiled
def _clip_area(ca, cb, buf_a, buf_b):  # pragma: no cover - compiled
    """Area of the intersection of the CCW convex quadrilaterals ``ca``, ``cb`` ``[4, 2]`` (Sutherland-Hodgman: ``ca``
    clipped by the half-plane left of each edge of ``cb``; ``buf_*`` are ``[CLIP_VERTICES, 2]`` scratch polygons)."""
    n = 4
    for k in range(4):
        buf_a[k, 0], buf_a[k, 1] = ca[k, 0], ca[k, 1]
    src, dst = buf_a, buf_b
    for e in range(4):
        px, py = cb[e, 0], cb[e, 1]
        ex, ey = cb[(e + 1) % 4, 0] - px, cb[(e + 1) % 4, 1] - py
        m = 0
        for k in range(n):
            qx, qy = src[k, 0], src[k, 1]
            rx, ry = src[(k + 1) % n, 0], src[(k + 1) % n, 1]
            sq = ex * (qy - py) - ey * (qx - px)  # >= 0: inside (left of or on the edge)
            sr = ex * (ry - py) - ey * (rx - px)
            if sq >= 0.0:
                dst[m, 0], dst[m, 1] = qx, qy
                m += 1
                if sr < 0.0:  # leaving: the crossing (sq - sr > 0)
                    t = sq / (sq - sr)
                    dst[m, 0], dst[m, 1] = qx + t * (rx - qx), qy + t * (ry - qy)
                    m += 1
            elif sr >= 0.0:  # entering
                t = sq / (sq - sr)
                dst[m, 0], dst[m, 1] = qx + t * (rx - qx), qy + t * (ry - qy)
                m += 1
        n = m
        if n == 0:
            return 0.0
        src, dst = dst, src
    return max(_shoelace(src, n), 0.0)


@_compiled
def _hull_area(ca, cb, pts, hull):  # pragma: no cover - compiled
    """Area of the convex hull of the 8 corners of ``ca``, ``cb`` ``[4, 2]`` (monotone chain; ``pts`` ``[8, 2]`` and
    ``hull`` ``[17, 2]`` scratch)."""
    for k in range(4):
        pts[k, 0], pts[k, 1] = ca[k, 0], ca[k, 1]
        pts[k + 4, 0], pts[k + 4, 1] = cb[k, 0], cb[k, 1]
    for i in range(1, 8):  # insertion sort by (x, y)
        x, y = pts[i, 0], pts[i, 1]
        j = i - 1
        while j >= 0 and (pts[j, 0] > x or (pts[j, 0] == x and pts[j, 1] > y)):
            pts[j + 1, 0], pts[j + 1, 1] = pts[j, 0], pts[j, 1]
            j -= 1
        pts[j + 1, 0], pts[j + 1, 1] = x, y
    m = 0
    for i in range(8):  # lower chain
        while m >= 2 and ((hull[m - 1, 0] - hull[m - 2, 0]) * (pts[i, 1] - hull[m - 2, 1])
                          - (hull[m - 1, 1] - hull[m - 2, 1]) * (pts[i, 0] - hull[m - 2, 0])) <= 0.0:
            m -= 1
        hull[m, 0], hull[m, 1] = pts[i, 0], pts[i, 1]
        m += 1
    low = m + 1
    for i in range(6, -1, -1):  # upper chain
        while m >= low and ((hull[m - 1, 0] - hull[m - 2, 0]) * (pts[i, 1] - hull[m - 2, 1])
                            - (hull[m - 1, 1] - hull[m - 2, 1]) * (pts[i, 0] - hull[m - 2, 0])) <= 0.0:
            m -= 1
        hull[m, 0], hull[m, 1] = pts[i, 0], pts[i, 1]
        m += 1
    return max(_shoelace(hull, m - 1), 0.0)  # the last point repeats the first


@_compiled
def _giou_pairs(a, b, ia, ib, out):  # pragma: no cover - compiled
    ca = np.empty((4, 2))
    cb = np.empty((4, 2))
    buf_a = np.empty((CLIP_VERTICES, 2))
    buf_b = np.empty((CLIP_VERTICES, 2))
    pts = np.empty((8, 2))
    hull = np.empty((17, 2))
    for p in range(len(ia)):
        u, v = a[ia[p]], b[ib[p]]
        _corners(u[0], u[1], u[3], u[4], u[6], u[0], u[1], ca)
        _corners(v[0], v[1], v[3], v[4], v[6], u[0], u[1], cb)
        dx, dy = v[0] - u[0], v[1] - u[1]
        reach = 0.5 * (math.sqrt(u[3] ** 2 + u[4] ** 2) + math.sqrt(v[3] ** 2 + v[4] ** 2))
        inter_bev = _clip_area(ca, cb, buf_a, buf_b) if dx * dx + dy * dy <= reach * reach else 0.0
        top_u, bot_u, top_v, bot_v = u[2] + 0.5 * u[5], u[2] - 0.5 * u[5], v[2] + 0.5 * v[5], v[2] - 0.5 * v[5]
        overlap_h = max(min(top_u, top_v) - max(bot_u, bot_v), 0.0)
        enclosing_h = max(top_u, top_v) - min(bot_u, bot_v)
        inter = inter_bev * overlap_h
        union = u[3] * u[4] * u[5] + v[3] * v[4] * v[5] - inter
        enclosing = _hull_area(ca, cb, pts, hull) * enclosing_h
        out[p] = inter / union - (enclosing - union) / enclosing


def giou_3d_pairs_np(a: np.ndarray, b: np.ndarray, ia: np.ndarray, ib: np.ndarray) -> np.ndarray:
    """GIoU-3D of the pairs ``(a[ia], b[ib])``: ``[N, 7]`` and ``[M, 7]`` boxes (x, y, z centre, l, w, h, yaw) and
    ``[P]`` indexes -> ``[P]`` float64, as :func:`m3det.geometry.iou.giou_3d_pairs`.

    Raises:
        ValueError: if a box has l, w or h <= 0 or is not finite, or an index is out of range.
    """
    a = np.ascontiguousarray(a, dtype=np.float64).reshape(-1, 7)
    b = np.ascontiguousarray(b, dtype=np.float64).reshape(-1, 7)
    ia = np.ascontiguousarray(ia, dtype=np.int64).reshape(-1)
    ib = np.ascontiguousarray(ib, dtype=np.int64).reshape(-1)
    if len(ia) != len(ib):
        raise ValueError(f"giou_3d_pairs_np: {len(ia)} and {len(ib)} indexes")
    out = np.empty(len(ia))
    if len(ia) == 0:
        return out
    for name, boxes, idx in (("a", a, ia), ("b", b, ib)):
        if idx.min() < 0 or idx.max() >= len(boxes):
            raise ValueError(f"giou_3d_pairs_np: an index of {name} is outside its {len(boxes)} boxes")
        used = boxes[np.unique(idx)]  # only the boxes in a pair need to be valid
        if not np.isfinite(used).all() or (used[:, 3:6] <= 0).any():
            raise ValueError(f"giou_3d_pairs_np: boxes {name} must be finite with l, w, h > 0")
    _giou_pairs(a, b, ia, ib, out)
    return out


@_compiled
def _greedy_nms(boxes, labels, use_labels, iou_threshold, post_max, keep):  # pragma: no cover - compiled
    """Greedy NMS over ``[N, 5]`` (x, y, l, w, yaw) boxes already in score order: a box is kept unless a kept box
    before it (of its label, with ``use_labels``) has a BEV IoU with it above ``iou_threshold`` (strict). Writes the
    kept positions into ``keep`` and returns how many (at most ``post_max`` >= 1; < 0: no limit)."""
    n = len(boxes)
    off = np.empty((n, 4, 2))
    reach = np.empty(n)
    area = np.empty(n)
    for i in range(n):
        _corners(0.0, 0.0, boxes[i, 2], boxes[i, 3], boxes[i, 4], 0.0, 0.0, off[i])
        reach[i] = 0.5 * math.sqrt(boxes[i, 2] ** 2 + boxes[i, 3] ** 2)
        area[i] = boxes[i, 2] * boxes[i, 3]
    cb = np.empty((4, 2))
    buf_a = np.empty((CLIP_VERTICES, 2))
    buf_b = np.empty((CLIP_VERTICES, 2))
    suppressed = np.zeros(n, dtype=np.bool_)
    count = 0
    for i in range(n):
        if suppressed[i]:
            continue
        keep[count] = i
        count += 1
        if count == post_max:
            break
        for j in range(i + 1, n):
            if suppressed[j] or (use_labels and labels[j] != labels[i]):
                continue
            dx, dy = boxes[j, 0] - boxes[i, 0], boxes[j, 1] - boxes[i, 1]
            inter = 0.0
            if dx * dx + dy * dy <= (reach[i] + reach[j]) ** 2 and area[i] > 0.0 and area[j] > 0.0:
                for k in range(4):  # box j in box i's frame
                    cb[k, 0], cb[k, 1] = off[j, k, 0] + dx, off[j, k, 1] + dy
                inter = _clip_area(off[i], cb, buf_a, buf_b)
            union = area[i] + area[j] - inter
            iou = min(max(inter / union, 0.0), 1.0) if union > 0.0 else 0.0
            if iou > iou_threshold:
                suppressed[j] = True
    return count


def greedy_nms_np(boxes: np.ndarray, labels: np.ndarray | None, iou_threshold: float,
                  post_max: int | None) -> np.ndarray:
    """Greedy rotated NMS of ``[N, 5]`` BEV boxes (x, y, l, w, yaw) given in descending score order, in float64:
    ``[K]`` int64 positions of the kept boxes (see :func:`m3det.geometry.iou.rotated_nms`). A box of zero area
    overlaps nothing."""
    boxes = np.ascontiguousarray(boxes, dtype=np.float64).reshape(-1, 5)
    use = labels is not None
    lab = np.ascontiguousarray(labels, dtype=np.int64).reshape(-1) if use else np.zeros(len(boxes), dtype=np.int64)
    keep = np.empty(len(boxes), dtype=np.int64)
    if post_max is not None and post_max <= 0:
        return keep[:0]
    count = _greedy_nms(boxes, lab, use, float(iou_threshold), -1 if post_max is None else int(post_max), keep)
    return keep[:count]
