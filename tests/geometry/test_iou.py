"""Rotated IoU / GIoU-3D / NMS against independent oracles and hand-computed values.

Oracles: shapely (GEOS) for generic boxes and convex hulls, and an exact rational Sutherland-Hodgman clipper
for the near-degenerate intersections; footprints come from shapely's own box + rotate + translate, so no
oracle shares code with m3det.
GIoU hand cases G1-G15 and ST#39 are the ones worked out in the tracking notes §8.
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely import affinity
from shapely.geometry import MultiPoint, Polygon
from shapely.geometry import box as shapely_box

from m3det.geometry import iou as iou_module
from m3det.geometry.compiled import giou_3d_pairs_np
from m3det.geometry.iou import (
    batched_rotated_nms,
    bev_intersection_area,
    bev_iou,
    giou_3d,
    giou_3d_aligned,
    giou_3d_pairs,
    iou_3d,
    nearest_bev_iou,
    rotated_nms,
)

F64 = torch.float64
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
ABS_TOL = 1e-9


# ------------------------------------------------------------------------------------------------------ oracles
def footprint(box) -> Polygon:
    """Shapely polygon (counter-clockwise) of a [x, y, z, l, w, h, yaw] box."""
    x, y, _, l, w, _, yaw = (float(v) for v in box)
    rect = shapely_box(-l / 2, -w / 2, l / 2, w / 2)
    return affinity.translate(affinity.rotate(rect, yaw, origin=(0, 0), use_radians=True), x, y)


def _exact_cross(o, p, q) -> Fraction:
    return (p[0] - o[0]) * (q[1] - o[1]) - (p[1] - o[1]) * (q[0] - o[0])


def exact_intersection_area(a, b) -> float:
    """Area of footprint(a) ∩ footprint(b) by Sutherland-Hodgman clipping in exact rational arithmetic.

    GEOS (shapely's engine) is not exact for nearly coincident edges (it was seen off by 8e-6 m² for a box
    nested in a copy 7e-11 m wider), so the degenerate cases are checked against this exact clipper; shapely
    checks the generic ones.
    """
    def corners(box):
        return [(Fraction(x), Fraction(y)) for x, y in list(footprint(box).exterior.coords)[:-1]]

    poly, clip = corners(a), corners(b)
    for c1, c2 in zip(clip, clip[1:] + clip[:1]):
        side = [_exact_cross(c1, c2, p) for p in poly]
        out = []
        for i in range(len(poly)):
            j = (i + 1) % len(poly)
            if side[i] >= 0:
                out.append(poly[i])
            if (side[i] >= 0) != (side[j] >= 0):
                t = side[i] / (side[i] - side[j])
                out.append((poly[i][0] + t * (poly[j][0] - poly[i][0]), poly[i][1] + t * (poly[j][1] - poly[i][1])))
        poly = out
        if not poly:
            return 0.0
    return float(sum(p[0] * q[1] - q[0] * p[1] for p, q in zip(poly, poly[1:] + poly[:1])) / 2)


def heights(a, b, buggy: bool = False) -> tuple[float, float]:
    top_a, bot_a = a[2] + a[5] / 2, a[2] - a[5] / 2
    top_b, bot_b = b[2] + b[5] / 2, b[2] - b[5] / 2
    if buggy:  # ImmortalTracker's unfixed form (tracking notes §2)
        return max(0.0, min(top_a - bot_b, top_b - bot_a)), max(top_a - bot_b, top_b - bot_a)
    return max(0.0, min(top_a, top_b) - max(bot_a, bot_b)), max(top_a, top_b) - min(bot_a, bot_b)


def ref_inter(a, b) -> float:
    return exact_intersection_area(a, b)


def ref_bev_iou(a, b) -> float:
    inter = ref_inter(a, b)
    return inter / (a[3] * a[4] + b[3] * b[4] - inter)


def ref_iou_3d(a, b) -> float:
    ov_h, _ = heights(a, b)
    inter = ref_inter(a, b) * ov_h
    return inter / (a[3] * a[4] * a[5] + b[3] * b[4] * b[5] - inter)


def ref_hull_area(a, b) -> float:
    return MultiPoint(list(footprint(a).exterior.coords) + list(footprint(b).exterior.coords)).convex_hull.area


def ref_giou(a, b, buggy: bool = False) -> float:
    ov_h, en_h = heights(a, b, buggy)
    inter = ref_inter(a, b) * ov_h
    union = a[3] * a[4] * a[5] + b[3] * b[4] * b[5] - inter
    hull = ref_hull_area(a, b) * en_h
    return inter / union - (hull - union) / hull


def ref_matrix(fn, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.array([[fn(x, y) for y in b] for x in a]).reshape(len(a), len(b))


def t64(rows) -> torch.Tensor:
    return torch.tensor(np.asarray(rows, dtype=np.float64).reshape(-1, 7), dtype=F64)


# ------------------------------------------------------------------------------------------- random box pairs
coord = st.floats(-30, 30, allow_nan=False)
# Grid-valued sizes and multiples of pi/4 give exact ties (shared x of corners, axis-parallel edges).
size = st.one_of(st.floats(0.1, 8, allow_nan=False), st.integers(4, 512).map(lambda k: k / 64))
angle = st.one_of(st.floats(-4, 4, allow_nan=False), st.integers(-4, 4).map(lambda k: k * math.pi / 4))
tiny = st.floats(-12, -6).map(lambda e: 10.0**e)


@st.composite
def boxes(draw) -> list[float]:
    return [draw(coord), draw(coord), draw(st.floats(-2, 2)), draw(size), draw(size), draw(st.floats(0.1, 4)),
            draw(angle)]


def in_frame(a, dx: float, dy: float) -> tuple[float, float]:
    """World position of the point (dx, dy) of a's own frame."""
    c, s = math.cos(a[6]), math.sin(a[6])
    return a[0] + c * dx - s * dy, a[1] + s * dx + c * dy


@st.composite
def related_pair(draw) -> tuple[list[float], list[float]]:
    """(a, b) with b random or in a special relation to a: the cases that break naive polygon clipping."""
    a = draw(boxes())
    kind = draw(st.sampled_from(["random", "near", "identical", "nested", "shared_edge", "corner", "rot90",
                                 "slid", "z_nested"]))
    b = list(a)
    if kind == "random":
        b = draw(boxes())
        b[0], b[1] = a[0] + draw(st.floats(-6, 6)), a[1] + draw(st.floats(-6, 6))
    elif kind == "near":
        b = [v + draw(tiny) * draw(st.sampled_from([-1, 0, 1])) for v in a]
    elif kind == "nested":
        fl, fw = draw(st.floats(0.05, 1)), draw(st.floats(0.05, 1))
        b[3], b[4] = a[3] * fl, a[4] * fw
        b[0], b[1] = in_frame(a, draw(st.floats(-1, 1)) * a[3] * (1 - fl) / 2,
                              draw(st.floats(-1, 1)) * a[4] * (1 - fw) / 2)
    elif kind == "shared_edge":
        along = draw(st.booleans())
        b[0], b[1] = in_frame(a, a[3] if along else 0.0, 0.0 if along else a[4])
    elif kind == "corner":
        b[0], b[1] = in_frame(a, a[3], a[4])
    elif kind == "rot90":
        b[3], b[4], b[6] = a[4], a[3], a[6] + math.pi / 2 * draw(st.sampled_from([1, -1, 3]))
    elif kind == "slid":
        b[0], b[1] = in_frame(a, draw(st.floats(-1.2, 1.2)) * a[3], draw(st.sampled_from([0.0, 0.5, 1.0])) * a[4])
        b[6] = a[6] + draw(st.sampled_from([0.0, 1e-9, -1e-12]))
    elif kind == "z_nested":
        b[5] = a[5] * draw(st.floats(0.1, 1))
        b[2] = a[2] + (a[5] - b[5]) / 2 * draw(st.floats(-1, 1))
    return a, b


pair_lists = st.lists(related_pair(), min_size=1, max_size=5)


def split(pairs) -> tuple[np.ndarray, np.ndarray]:
    return np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])


# ------------------------------------------------------------------------------------------ property tests
@settings(max_examples=150, deadline=None)
@given(pair_lists)
def test_bev_intersection_and_iou_match_exact_oracle(pairs):
    a, b = split(pairs)
    for x, y in ((a, b), (b, a)):
        got = bev_intersection_area(t64(x), t64(y)).numpy()
        np.testing.assert_allclose(got, ref_matrix(ref_inter, x, y), rtol=0, atol=ABS_TOL)
        np.testing.assert_allclose(bev_iou(t64(x), t64(y)).numpy(), ref_matrix(ref_bev_iou, x, y), rtol=0,
                                   atol=ABS_TOL)
    # The [N, 5] form gives the same areas.
    five = bev_intersection_area(t64(a)[:, [0, 1, 3, 4, 6]], t64(b)[:, [0, 1, 3, 4, 6]])
    np.testing.assert_allclose(five.numpy(), ref_matrix(ref_inter, a, b), rtol=0, atol=ABS_TOL)


@settings(max_examples=150, deadline=None)
@given(pair_lists)
def test_iou_3d_and_giou_3d_match_oracles(pairs):
    a, b = split(pairs)
    iou = iou_3d(t64(a), t64(b)).numpy()
    giou = giou_3d(t64(a), t64(b)).numpy()
    np.testing.assert_allclose(iou, ref_matrix(ref_iou_3d, a, b), rtol=0, atol=ABS_TOL)
    np.testing.assert_allclose(giou, ref_matrix(ref_giou, a, b), rtol=0, atol=ABS_TOL)
    np.testing.assert_allclose(giou_3d(t64(b), t64(a)).numpy(), giou.T, rtol=0, atol=1e-9)
    np.testing.assert_allclose(giou_3d_aligned(t64(a), t64(b)).numpy(), np.diag(giou), rtol=0, atol=1e-12)
    # any pairs, a box in several of them: the matrix's entries there, bit for bit (the tracker's association)
    ia, ib = np.meshgrid(np.arange(len(a)), np.arange(len(b)), indexing="ij")
    ia, ib = np.r_[ia.ravel(), 0, 0], np.r_[ib.ravel(), len(b) - 1, len(b) - 1]
    pairs_giou = giou_3d_pairs(t64(a), t64(b), torch.as_tensor(ia), torch.as_tensor(ib)).numpy()
    assert np.array_equal(pairs_giou, giou[ia, ib])
    # the tracker's compiled kernel: the same values to float64 rounding, against the oracles too
    compiled = giou_3d_pairs_np(a, b, ia, ib)
    np.testing.assert_allclose(compiled, giou[ia, ib], rtol=0, atol=1e-12)
    np.testing.assert_allclose(compiled, ref_matrix(ref_giou, a, b)[ia, ib], rtol=0, atol=ABS_TOL)
    # G15: GIoU lies in (-1, 1] and never exceeds IoU.
    assert (giou > -1).all() and (giou <= 1 + 1e-12).all()
    assert (giou <= iou + 1e-12).all()


def test_generic_boxes_match_shapely():
    rng = np.random.default_rng(0)
    n = 60
    a = np.column_stack([rng.uniform(-6, 6, (n, 2)), rng.uniform(-1, 1, n), rng.uniform(0.2, 6, (n, 3)),
                         rng.uniform(-4, 4, n)])
    polys = [footprint(x) for x in a]
    inter = np.array([[p.intersection(q).area for q in polys] for p in polys])
    union = np.array([[p.union(q).area for q in polys] for p in polys])
    hull = np.array([[p.union(q).convex_hull.area for q in polys] for p in polys])
    assert (inter > 0).mean() > 0.2  # the scene really has overlaps
    np.testing.assert_allclose(bev_intersection_area(t64(a), t64(a)).numpy(), inter, rtol=0, atol=1e-9)
    np.testing.assert_allclose(bev_iou(t64(a), t64(a)).numpy(), inter / union, rtol=0, atol=1e-9)
    ov_h, en_h = (np.array([[heights(x, y)[k] for y in a] for x in a]) for k in (0, 1))
    vol = a[:, 3] * a[:, 4] * a[:, 5]
    i3 = inter * ov_h
    u3 = vol[:, None] + vol[None] - i3
    c3 = hull * en_h
    np.testing.assert_allclose(giou_3d(t64(a), t64(a)).numpy(), i3 / u3 - (c3 - u3) / c3, rtol=0, atol=1e-9)
    np.testing.assert_allclose(iou_3d(t64(a), t64(a)).numpy(), i3 / u3, rtol=0, atol=1e-9)


def test_exact_oracle_agrees_with_shapely_on_generic_boxes():
    rng = np.random.default_rng(1)
    for _ in range(50):
        a, b = (np.r_[rng.uniform(-2, 2, 3), rng.uniform(0.5, 4, 3), rng.uniform(-4, 4)] for _ in range(2))
        assert exact_intersection_area(a, b) == pytest.approx(footprint(a).intersection(footprint(b)).area,
                                                              abs=1e-12)


def test_box_nested_in_a_slightly_wider_copy():
    # b is a, 7e-11 m wider: a lies inside b, so the intersection is exactly a's area (GEOS is off by 8e-6 here).
    a = [3.90932388, 12.28545773, -1.76666086, 7.921875, 7.28125, 3.53988972, -math.pi / 4]
    b = list(a)
    b[4] += 7.01145808e-11
    for x, y in ((a, b), (b, a)):
        assert bev_intersection_area(t64(x), t64(y)).item() == pytest.approx(7.921875 * 7.28125, abs=1e-9)
        assert exact_intersection_area(x, y) == pytest.approx(7.921875 * 7.28125, abs=1e-9)


def test_far_from_origin_keeps_float64_precision():
    a = t64([[1000.3, -2000.7, 0, 4.2, 1.8, 1.5, 0.7], [1000.3, -2000.7, 0, 4.2, 1.8, 1.5, 0.7 + 1e-10]])
    b = t64([[1001.1, -2000.2, 0.3, 3.9, 1.6, 1.5, -0.4], [1000.3, -2000.7, 0, 4.2, 1.8, 1.5, 0.7]])
    an, bn = a.numpy(), b.numpy()
    np.testing.assert_allclose(bev_intersection_area(a, b).numpy(), ref_matrix(ref_inter, an, bn), atol=1e-8)
    np.testing.assert_allclose(giou_3d(a, b).numpy(), ref_matrix(ref_giou, an, bn), atol=1e-8)


def test_chunked_evaluation_matches_single_pass(monkeypatch):
    rng = np.random.default_rng(3)
    a = np.column_stack([rng.uniform(-3, 3, (9, 3)), rng.uniform(0.5, 3, (9, 3)), rng.uniform(-3, 3, 9)])
    whole_inter, whole_giou = bev_intersection_area(t64(a), t64(a)), giou_3d(t64(a), t64(a))
    monkeypatch.setattr(iou_module, "PAIRS_PER_CHUNK", 5)
    torch.testing.assert_close(bev_intersection_area(t64(a), t64(a)), whole_inter, rtol=0, atol=1e-12)
    torch.testing.assert_close(giou_3d(t64(a), t64(a)), whole_giou, rtol=0, atol=1e-12)
    np.testing.assert_allclose(whole_inter.numpy(), ref_matrix(ref_inter, a, a), atol=ABS_TOL)


def test_float32_is_close_to_the_oracles():
    rng = np.random.default_rng(5)
    a = np.column_stack([rng.uniform(-20, 20, (25, 2)), rng.uniform(-1, 1, 25), rng.uniform(0.3, 5, (25, 3)),
                         rng.uniform(-3.2, 3.2, 25)])
    b = a + rng.normal(0, 0.5, a.shape) * [1, 1, 0.2, 0.1, 0.1, 0.1, 0.3]
    ta, tb = torch.tensor(a, dtype=torch.float32), torch.tensor(b, dtype=torch.float32)
    a32, b32 = ta.double().numpy(), tb.double().numpy()  # the oracle sees the same (rounded) inputs
    np.testing.assert_allclose(bev_iou(ta, tb).double().numpy(), ref_matrix(ref_bev_iou, a32, b32), atol=1e-4)
    np.testing.assert_allclose(giou_3d(ta, tb).double().numpy(), ref_matrix(ref_giou, a32, b32), atol=1e-4)


# ---------------------------------------------------------------------------------- GIoU hand cases (§8)
CUBE = (0, 0, 0, 1, 1, 1, 0)
CAR = (0, 0, 0, 4, 2, 1.5, 0.3)
GIOU_CASES = {
    "G1 identical": (CAR, CAR, 1.0),
    "G2 half overlap": (CUBE, (0.5, 0, 0, 1, 1, 1, 0), 1 / 3),
    "G3 touching": (CUBE, (1, 0, 0, 1, 1, 1, 0), 0.0),
    "G4 gap": (CUBE, (2, 0, 0, 1, 1, 1, 0), -1 / 3),
    "G5 far apart": (CUBE, (100, 0, 0, 1, 1, 1, 0), -99 / 101),
    "G6 square yaw+pi/2": ((0, 0, 0, 2, 2, 1, 0), (0, 0, 0, 2, 2, 1, math.pi / 2), 1.0),
    "G7 yaw+pi": (CAR, (0, 0, 0, 4, 2, 1.5, 0.3 + math.pi), 1.0),
    "G7 yaw-2pi": ((0, 0, 0, 4, 2, 1.5, 3.1), (0, 0, 0, 4, 2, 1.5, 3.1 - 2 * math.pi), 1.0),
    "G8 square yaw pi/4": (CUBE, (0, 0, 0, 1, 1, 1, math.pi / 4), 5 / math.sqrt(2) - 3),
    "G9 cross": ((0, 0, 0, 4, 2, 1, 0), (0, 0, 0, 4, 2, 1, math.pi / 2), 4 / 21),
    "G10 diagonal shift": ((0, 0, 0, 4, 2, 1.5, 0), (1, 1, 0, 4, 2, 1.5, 0), 29 / 182),
    "G11 z shift": (CUBE, (0, 0, 0.5, 1, 1, 1, 0), 1 / 3),
    "G12 z containment": ((0, 0, 0, 1, 1, 4, 0), (0, 0, 0, 1, 1, 2, 0), 0.5),
    "G13 stacked": (CUBE, (0, 0, 3, 1, 1, 1, 0), -0.5),
    "G14 nested": ((0, 0, 0, 2, 2, 2, 0), CUBE, 0.125),
    "ST#39 nested": ((0, 0, 0, 2, 2, 2, 0), (0, 0, 0, 2, 1, 1, 0), 0.25),
}


@pytest.mark.parametrize("name", list(GIOU_CASES))
@pytest.mark.parametrize("swap", [False, True])
def test_giou_hand_cases(name, swap):
    a, b, expected = GIOU_CASES[name]
    if swap:
        a, b = b, a
    assert giou_3d(t64(a), t64(b)).item() == pytest.approx(expected, abs=1e-9)
    assert giou_3d_aligned(t64(a), t64(b)).item() == pytest.approx(expected, abs=1e-9)
    assert giou_3d_pairs_np(np.array([a]), np.array([b]), [0], [0])[0] == pytest.approx(expected, abs=1e-9)


def test_compiled_giou_on_a_tracker_sized_frame_and_its_errors():
    """Hundreds of pairs, mostly far apart, with cars in a row (collinear edges) and copies: the torch kernel's
    values; bad boxes and indexes are refused."""
    rng = np.random.default_rng(0)
    n = 60
    boxes = np.c_[rng.uniform(0, 50, n), rng.uniform(-25, 25, n), rng.uniform(-1, 1, n), rng.uniform(0.5, 4.5, n),
                  rng.uniform(0.5, 2, n), rng.uniform(1, 2, n), rng.uniform(-3, 3, n)]
    boxes[:10] = [(6.0 * k, 3.0, 0.0, 4.0, 1.8, 1.5, 0.0) for k in range(10)]  # a lane of equal cars
    boxes[10:15] = boxes[20:25]  # exact copies
    ia, ib = (g.ravel() for g in np.meshgrid(np.arange(n), np.arange(n), indexing="ij"))
    got = giou_3d_pairs_np(boxes, boxes, ia, ib)
    np.testing.assert_allclose(got, giou_3d(t64(boxes), t64(boxes)).numpy().ravel(), rtol=0, atol=1e-12)
    # neighbours in the lane (x 0 and 6): disjoint, hull = their 10 m x 1.8 m bounding box: GIoU = U / C - 1 = 8 / 10 - 1
    assert got[1] == pytest.approx(8 / 10 - 1, abs=1e-12)
    assert np.array_equal(giou_3d_pairs_np(boxes, boxes, [], []), np.zeros(0))
    bad = boxes.copy()
    bad[3, 4] = 0.0
    assert giou_3d_pairs_np(bad, boxes, [0], [0])[0] == pytest.approx(1.0)  # only the paired boxes are checked
    with pytest.raises(ValueError, match="l, w, h > 0"):
        giou_3d_pairs_np(bad, boxes, [0, 3], [0, 0])
    with pytest.raises(ValueError, match="outside its 60 boxes"):
        giou_3d_pairs_np(boxes, boxes, [0], [60])


@pytest.mark.parametrize("name, buggy_value", [("G12 z containment", 1.0), ("G14 nested", 0.45)])
def test_giou_is_not_the_unfixed_imt_formula(name, buggy_value):
    a, b, expected = GIOU_CASES[name]
    # The oracle with IMT's overlap/enclosing heights reproduces the notes' buggy values ...
    assert ref_giou(a, b, buggy=True) == pytest.approx(buggy_value, abs=1e-9)
    # ... and m3det gives the correct one, which is far from it.
    got = giou_3d(t64(a), t64(b)).item()
    assert got == pytest.approx(expected, abs=1e-9)
    assert abs(got - buggy_value) > 0.3


def test_giou_rejects_non_positive_dims():
    good = t64(CUBE)
    for k in (3, 4, 5):
        for bad_value in (0.0, -1.0):
            bad = good.clone()
            bad[0, k] = bad_value
            with pytest.raises(ValueError, match="l, w, h"):
                giou_3d(bad, good)
            with pytest.raises(ValueError, match="l, w, h"):
                giou_3d(good, bad)
            with pytest.raises(ValueError, match="l, w, h"):
                giou_3d_aligned(good, bad)


def test_near_degenerate_inputs_stay_finite():
    rows = [CAR, CAR, (0, 0, 0, 4, 2, 1.5, 0.3 + 1e-15), (1e-12, 0, 0, 1e-6, 1e-6, 1e-6, 0),
            (0, 0, 0, 1e-6, 30, 1, 0.3), (2, 1, 0, 4, 2, 1.5, 0.3)]
    boxes3 = t64(rows)
    for fn in (bev_intersection_area, bev_iou, iou_3d, giou_3d, nearest_bev_iou):
        assert torch.isfinite(fn(boxes3, boxes3)).all(), fn.__name__
    assert giou_3d(boxes3, boxes3).diagonal() == pytest.approx(1.0, abs=1e-6)


def test_shapes_are_validated():
    with pytest.raises(ValueError, match=r"\[N, 7\]"):
        bev_iou(torch.zeros(3, 6, dtype=F64), torch.zeros(2, 7, dtype=F64))
    with pytest.raises(ValueError, match=r"\[N, 7\]"):
        iou_3d(torch.zeros(3, 5, dtype=F64), torch.zeros(2, 7, dtype=F64))
    with pytest.raises(ValueError, match="same length"):
        giou_3d_aligned(t64([CUBE, CUBE]), t64(CUBE))
    with pytest.raises(ValueError, match="scores"):
        rotated_nms(t64([CUBE, CUBE]), torch.ones(3, dtype=F64), 0.5)
    with pytest.raises(ValueError, match="labels"):
        batched_rotated_nms(t64([CUBE, CUBE]), torch.ones(2, dtype=F64), torch.zeros(3), 0.5)
    with pytest.raises(ValueError, match="share device and dtype"):
        bev_iou(t64(CUBE), t64(CUBE).float())


def test_empty_inputs():
    empty, one = torch.zeros(0, 7, dtype=F64), t64(CUBE)
    assert bev_iou(empty, one).shape == (0, 1)
    assert giou_3d(one, empty).shape == (1, 0)
    assert iou_3d(empty, empty).shape == (0, 0)
    assert giou_3d_aligned(empty, empty).shape == (0,)
    none = torch.zeros(0, dtype=torch.int64)
    assert giou_3d_pairs(t64([CUBE]), t64([CUBE]), none, none).shape == (0,)
    assert rotated_nms(empty, torch.zeros(0, dtype=F64), 0.5).shape == (0,)


def test_giou_aligned_gradient_is_finite_for_identical_boxes():
    pred = t64([CAR, CUBE]).requires_grad_()
    target = t64([CAR, (0.5, 0, 0, 1, 1, 1, 0)])
    (1 - giou_3d_aligned(pred, target)).sum().backward()
    assert torch.isfinite(pred.grad).all()
    # Moving the second box towards its target (+x) must lower the loss: d loss / d x < 0.
    assert pred.grad[1, 0] < 0


# -------------------------------------------------------------------------------------------- nearest BEV
def test_nearest_bev_iou_hand_cases():
    a = t64([(0, 0, 0, 4, 2, 1, 0)])
    cases = [
        ((0, 0, 0, 4, 2, 1, 0), 1.0),
        ((0, 0, 5, 4, 2, 9, 0.3), 1.0),                 # heights ignored, yaw 0.3 -> treated as axis-aligned
        ((0, 0, 0, 2, 4, 1, math.pi / 2), 1.0),         # swapped dims + swap rule = the same footprint
        ((0, 0, 0, 4, 2, 1, math.pi / 4), 1 / 3),       # |limit_period| == pi/4 swaps: 2x4 vs 4x2
        ((0, 0, 0, 4, 2, 1, math.pi / 4 - 0.01), 1.0),  # just below pi/4: no swap
        ((0, 0, 0, 4, 2, 1, 3 * math.pi / 4), 1 / 3),   # limit_period(3pi/4) = -pi/4: swap
        ((0, 0, 0, 4, 2, 1, -math.pi), 1.0),            # limit_period(-pi) = 0
        ((0, 0, 0, 4, 2, 1, math.pi), 1.0),
        ((2, 1, 0, 4, 2, 1, 0), 2 / 14),                # [-2,2]x[-1,1] vs [0,4]x[0,2]
        ((4, 0, 0, 4, 2, 1, 0), 0.0),                   # touching
    ]
    b = t64([c for c, _ in cases])
    got = nearest_bev_iou(a, b)
    assert got.shape == (1, len(cases))
    np.testing.assert_allclose(got[0].numpy(), [v for _, v in cases], atol=1e-12)
    # Symmetric, and the [N, 5] form agrees.
    np.testing.assert_allclose(nearest_bev_iou(b, a)[:, 0].numpy(), got[0].numpy(), atol=1e-12)
    np.testing.assert_allclose(nearest_bev_iou(a[:, [0, 1, 3, 4, 6]], b[:, [0, 1, 3, 4, 6]]).numpy(),
                               got.numpy(), atol=1e-12)


# ----------------------------------------------------------------------------------------------------- NMS
def ref_nms(boxes: np.ndarray, scores: np.ndarray, thr: float, labels=None) -> list[int]:
    order = sorted(range(len(boxes)), key=lambda i: (-scores[i], i))
    polys = [footprint(b) for b in boxes]
    keep: list[int] = []
    for i in order:
        same = [k for k in keep if labels is None or labels[k] == labels[i]]
        if all(polys[i].intersection(polys[k]).area / polys[i].union(polys[k]).area <= thr for k in same):
            keep.append(i)
    return keep


def test_rotated_nms_hand_case():
    boxes = t64([(0, 0, 0, 3, 1, 1, 0), (1, 0, 0, 3, 1, 1, 0), (2, 0, 0, 3, 1, 1, 0), (10, 0, 0, 1, 1, 1, 0)])
    scores = torch.tensor([0.9, 0.8, 0.7, 0.1], dtype=F64)
    # IoU(0,1) = IoU(1,2) = 2/4 = 0.5, IoU(0,2) = 1/5 = 0.2.
    assert rotated_nms(boxes, scores, 0.5 - 1e-9).tolist() == [0, 2, 3]  # 1 suppressed, so 2 survives
    assert rotated_nms(boxes, scores, 0.5 + 1e-9).tolist() == [0, 1, 2, 3]
    assert rotated_nms(boxes, scores, 0.1).tolist() == [0, 3]
    assert rotated_nms(boxes, scores, 0.1, post_max=1).tolist() == [0]
    assert rotated_nms(boxes, scores, 0.4, pre_max=2).tolist() == [0]
    assert rotated_nms(boxes[:, [0, 1, 3, 4, 6]], scores, 0.4).tolist() == [0, 2, 3]


def test_rotated_nms_threshold_is_strict():
    boxes = t64([CAR, CAR])
    scores = torch.tensor([0.2, 0.7], dtype=F64)
    assert rotated_nms(boxes, scores, 1.0).tolist() == [1, 0]  # IoU == 1 is not > 1
    assert rotated_nms(boxes, scores, 0.99).tolist() == [1]


def test_batched_rotated_nms_suppresses_within_a_class_only():
    boxes = t64([CAR, CAR, CAR, (0.1, 0, 0, 4, 2, 1.5, 0.3)])
    scores = torch.tensor([0.9, 0.8, 0.7, 0.6], dtype=F64)
    labels = torch.tensor([0, 1, 0, 1])
    assert batched_rotated_nms(boxes, scores, labels, 0.5).tolist() == [0, 1]
    assert batched_rotated_nms(boxes, scores, labels, 0.5, post_max=1).tolist() == [0]


def random_scene(rng, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Detector-like proposals: noisy copies of a few objects, some of which overlap each other, distinct scores."""
    objects = np.column_stack([rng.uniform(-12, 12, (n // 8, 2)), rng.uniform(-1, 1, n // 8),
                               rng.uniform(0.5, 4.5, (n // 8, 3)), rng.uniform(-math.pi, math.pi, n // 8)])
    boxes = objects[rng.integers(0, len(objects), n)].copy()
    boxes[:, :2] += rng.normal(0, 0.4, (n, 2))
    boxes[:, 3:6] *= rng.uniform(0.8, 1.2, (n, 3))
    boxes[:, 6] += rng.normal(0, 0.3, n)
    return boxes, rng.permutation(n) / n


@pytest.mark.slow
@pytest.mark.parametrize("seed, thr", [(0, 0.1), (1, 0.3), (2, 0.5), (3, 0.7), (4, 0.5), (5, 0.2)])
def test_rotated_nms_matches_brute_force(seed, thr):
    rng = np.random.default_rng(seed)
    boxes, scores = random_scene(rng, 400)
    got = rotated_nms(t64(boxes), torch.tensor(scores), thr)
    assert got.dtype == torch.long
    expected = ref_nms(boxes, scores, thr)
    assert 0 < len(expected) < 0.9 * len(boxes)  # the scene exercises suppression
    assert got.tolist() == expected
    labels = rng.integers(0, 3, len(boxes))
    got_b = batched_rotated_nms(t64(boxes), torch.tensor(scores), torch.tensor(labels), thr)
    assert got_b.tolist() == ref_nms(boxes, scores, thr, labels)
    # Scores as float32 and boxes in the [N, 5] form give the same choice.
    assert rotated_nms(t64(boxes)[:, [0, 1, 3, 4, 6]], torch.tensor(scores, dtype=torch.float32), thr).tolist() \
        == expected


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_compiled_greedy_pass_equals_the_vectorised_one(seed, dtype):
    """On a CPU rotated NMS runs in compiled loops (float64); the vectorised pass (GPU, half precision) keeps the
    same boxes, with classes and a post_max too."""
    from m3det.geometry.compiled import greedy_nms_np

    rng = np.random.default_rng(seed)
    boxes, scores = random_scene(rng, 300)
    top = t64(boxes)[np.argsort(-scores, kind="stable")].to(dtype)
    labels = torch.as_tensor(rng.integers(0, 3, len(boxes)))
    bev = top[:, [0, 1, 3, 4, 6]].double().numpy()
    for thr in (0.01, 0.3):
        for lab in (None, labels):
            for post in (None, 7):
                want = iou_module._greedy_kept(top, lab, thr, post).tolist()
                got = greedy_nms_np(bev, None if lab is None else lab.numpy(), thr, post).tolist()
                assert got == want and 0 < len(got) < len(boxes)
    # a negative threshold suppresses every later box (of the class), apart or not; post_max 0 keeps none
    assert greedy_nms_np(bev, None, -0.5, None).tolist() == [0]
    assert greedy_nms_np(bev, labels.numpy(), -0.5, None).tolist() == sorted(
        int(np.flatnonzero(labels.numpy() == c)[0]) for c in np.unique(labels.numpy()))
    assert len(rotated_nms(top, torch.arange(len(top), 0, -1).to(dtype), 0.3, post_max=0)) == 0


# ------------------------------------------------------------------------------------------- dtype, device
@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_dtype_and_device_are_preserved(device, dtype):
    a = t64([CAR, CUBE, (1, 0.5, 0, 2, 1, 1, 1.0)]).to(device=device, dtype=dtype)
    b = t64([CUBE, (0.5, 0, 0, 1, 1, 1, 0)]).to(device=device, dtype=dtype)
    for fn in (bev_intersection_area, bev_iou, iou_3d, giou_3d, nearest_bev_iou):
        out = fn(a, b)
        assert out.shape == (3, 2) and out.dtype == dtype and out.device == a.device, fn.__name__
    aligned = giou_3d_aligned(a[:2], b)
    assert aligned.dtype == dtype and aligned.device == a.device
    expected = torch.tensor([ref_giou(CUBE, CUBE), ref_giou(CUBE, (0.5, 0, 0, 1, 1, 1, 0))], dtype=F64)
    torch.testing.assert_close(giou_3d_aligned(a[1:2].expand(2, 7), b).cpu().double(), expected,
                               rtol=0, atol=1e-5)
    scores = torch.tensor([0.3, 0.9, 0.5], device=device, dtype=dtype)
    keep = rotated_nms(a, scores, 0.1)
    assert keep.dtype == torch.long and keep.device == a.device
    keep_b = batched_rotated_nms(a, scores, torch.tensor([0, 0, 1], device=device), 0.1)
    assert keep_b.dtype == torch.long and keep_b.device == a.device


def _clustered_boxes(n_clusters: int, per_cluster: int, dtype: torch.dtype, seed: int) -> torch.Tensor:
    """Anchor-like boxes: tight clusters of jittered car, pedestrian and cyclist boxes (NMS's usual input)."""
    g = torch.Generator().manual_seed(seed)
    centres = (torch.rand(n_clusters, 2, generator=g, dtype=torch.float64) * 40).repeat_interleave(per_cluster, 0)
    n = len(centres)
    xy = centres + torch.randn(n, 2, generator=g, dtype=torch.float64) * 0.4
    sizes = torch.tensor([[3.9, 1.6], [0.8, 0.6], [1.8, 0.6]], dtype=torch.float64)
    lw = sizes[torch.randint(0, 3, (n,), generator=g)] * (1 + 0.1 * torch.randn(n, 2, generator=g, dtype=torch.float64))
    yaw = (torch.rand(n, generator=g, dtype=torch.float64) - 0.5) * 2 * math.pi
    zero = torch.zeros(n, dtype=torch.float64)
    return torch.stack([xy[:, 0], xy[:, 1], zero, lw[:, 0], lw[:, 1], zero + 1.5, yaw], 1).to(dtype)


def test_inscribed_lens_area_hand_cases():
    lens = iou_module._inscribed_lens_area
    d = torch.tensor([0.0, 0.5, 1.0, 2.0, 3.0], dtype=torch.float64)
    one = torch.ones_like(d)
    # equal unit discs: 2 acos(d/2) - (d/2) sqrt(4 - d^2); nested (d <= r1 - r2): the small disc; apart: 0
    expected = [math.pi, 2 * math.acos(0.25) - 0.25 * math.sqrt(3.75), 2 * math.pi / 3 - math.sqrt(3) / 2, 0.0, 0.0]
    np.testing.assert_allclose(lens(d, one, one).numpy(), expected, atol=1e-12)
    np.testing.assert_allclose(lens(torch.tensor([0.5]), torch.tensor([2.0]), torch.tensor([1.0])).numpy(), [math.pi])


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("thr", [-0.1, 0.0, 0.01, 0.1, 0.5, 0.7])
def test_nms_overlaps_equal_the_iou_matrix(dtype, thr):
    """The shortcuts of NMS's overlap test (separating axes, the inscribed-disc bound) change no entry that the
    greedy pass reads: the strict upper triangle of bev_iou(top, top) > thr."""
    for seed in range(3):
        top = _clustered_boxes(40, 8, dtype, seed)
        expected = torch.triu(bev_iou(top, top) > thr, diagonal=1)
        assert torch.equal(iou_module._later_overlaps(top, thr), expected)


def _kernel_pairs(monkeypatch, top, thr):
    """(``_later_overlaps(top, thr)``, how many pairs it sent to bev_iou's per-pair arithmetic)."""
    counted = []
    real = iou_module._pair_intersection
    monkeypatch.setattr(iou_module, "_pair_intersection", lambda ca, cb: counted.append(len(ca)) or real(ca, cb))
    over = iou_module._later_overlaps(top, thr)
    monkeypatch.setattr(iou_module, "_pair_intersection", real)
    return over, sum(counted)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_each_nms_shortcut_decides_pairs_the_kernel_would_decide_alike(monkeypatch, dtype):
    """Switching off the separating-axis gap (which decides when the threshold is below NMS_BOUND_MARGIN: then the
    upper bound rules nothing out), the slab upper bound or the disc lower bound in turn sends more pairs to the
    per-pair arithmetic (so each shortcut decides pairs on these inputs) and changes no entry."""
    top = _clustered_boxes(40, 8, dtype, 0)
    real_slab, real_disc = iou_module._slab_bounds, iou_module._disc_chain_overlap

    def no_gap(b, ia, ib):
        return torch.full_like(real_slab(b, ia, ib)[0], -math.inf), real_slab(b, ia, ib)[1]

    def no_upper(b, ia, ib):
        return real_slab(b, ia, ib)[0], torch.full_like(real_slab(b, ia, ib)[1], math.inf)

    def no_disc(b, ia, ib):
        return torch.zeros(len(ia), dtype=b.dtype)

    for name, fake, thr in [("_slab_bounds", no_gap, 0.0), ("_slab_bounds", no_upper, 0.01),
                            ("_disc_chain_overlap", no_disc, 0.01), ("_disc_chain_overlap", no_disc, 0.0)]:
        full, n_full = _kernel_pairs(monkeypatch, top, thr)
        monkeypatch.setattr(iou_module, name, fake)
        over, n = _kernel_pairs(monkeypatch, top, thr)
        monkeypatch.setattr(iou_module, "_slab_bounds", real_slab)
        monkeypatch.setattr(iou_module, "_disc_chain_overlap", real_disc)
        assert torch.equal(over, full)
        assert n > n_full, (fake.__name__, thr)


def test_surely_suppressed_hand_cases():
    """Entries point down the score order. 0 -> 1 sure, 1 -> 2 sure: 1 goes, so 2 stays (only a suppressed box
    overlaps it). 0 -> 1 unsure: 1 may stay, so 1's sure overlap leaves 2 in doubt. 0 -> 1 and 0 -> 2 sure: both
    go, whatever 1 -> 2 is."""
    def run(sure_pairs, unsure_pairs, n=3):
        sure, unsure = np.zeros((n, n), bool), np.zeros((n, n), bool)
        for i, j in sure_pairs:
            sure[i, j] = True
        for i, j in unsure_pairs:
            unsure[i, j] = True
        return iou_module._surely_suppressed(sure, unsure).tolist()

    assert run([(0, 1), (1, 2)], []) == [False, True, False]
    assert run([(1, 2)], [(0, 1)]) == [False, False, False]
    assert run([(0, 1), (0, 2)], [(1, 2)]) == [False, True, True]
    assert run([], [(0, 1), (0, 2)]) == [False, False, False]
    # doubt travels down a chain: 1 may stay, so 2 may go, so 2's sure overlap does not settle 3
    assert run([(2, 3)], [(0, 1), (1, 2)], n=4) == [False, False, False, False]
    # ... but a box behind a surely kept one is settled: 0 keeps, 1 goes, 2 (only 1 overlaps it) stays, 3 goes
    assert run([(0, 1), (2, 3)], [(1, 2)], n=4) == [False, True, False, True]


def _greedy_over(over: torch.Tensor) -> list[int]:
    keep, gone = [], np.zeros(len(over), bool)
    for i, row in enumerate(over.numpy()):
        if not gone[i]:
            keep.append(i)
            gone |= row
    return keep


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("thr", [0.0, 0.01, 0.1, 0.5])
def test_lazy_nms_overlaps_skip_suppressed_pairs_and_keep_the_greedy_choice(monkeypatch, dtype, thr):
    """With ``lazy`` the kernel is not asked about pairs with a box that greedy NMS suppresses anyway: at most as
    many kernel pairs (far fewer at low thresholds), and the greedy pass over the lazy matrix keeps exactly the
    boxes it keeps over the full IoU matrix (per class too)."""
    for seed in range(3):
        top = _clustered_boxes(40, 8, dtype, seed)
        labels = torch.randint(0, 2, (len(top),), generator=torch.Generator().manual_seed(seed))
        full = torch.triu(bev_iou(top, top) > thr, diagonal=1)
        counted = []
        real = iou_module._pair_intersection
        monkeypatch.setattr(iou_module, "_pair_intersection", lambda ca, cb: counted.append(len(ca)) or real(ca, cb))
        eager = iou_module._later_overlaps(top, thr)
        n_eager = sum(counted)
        lazy = iou_module._later_overlaps(top, thr, lazy=True)
        n_lazy = sum(counted) - n_eager
        monkeypatch.setattr(iou_module, "_pair_intersection", real)
        assert torch.equal(eager, full)
        # at NMS's low thresholds most pairs of a cluster are sure overlaps, so most boxes are surely suppressed
        assert n_lazy <= n_eager and (thr > 0.01 or n_lazy < 0.5 * n_eager), (n_lazy, n_eager)
        assert _greedy_over(lazy) == _greedy_over(full)
        same = labels[:, None] == labels[None]
        assert _greedy_over(iou_module._later_overlaps(top, thr, labels, lazy=True)) == _greedy_over(full & same)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_nms_in_half_precision_asks_the_kernel(monkeypatch, dtype):
    """In half precision the kernel's rounding exceeds the shortcuts' margins: they stay off, and every near pair
    gets the kernel's own answer (the entries of bev_iou)."""
    top = _clustered_boxes(10, 6, dtype, 2)
    monkeypatch.setattr(iou_module, "_slab_bounds", lambda *a: pytest.fail("shortcut used in half precision"))
    expected = torch.triu(bev_iou(top, top) > 0.01, diagonal=1)
    assert torch.equal(iou_module._later_overlaps(top, 0.01), expected)


def test_zero_area_boxes_overlap_nothing():
    """A point or a segment inside a box has no area in common with it (the kernel's inside test accepts every
    point for zero-length edges, so it must not be asked), and NMS does not let such a box suppress."""
    box = (0, 0, 0, 2, 1, 1, 0.3)
    point, segment = (0.1, 0, 0, 0, 0, 1, 0.3), (0, 0.1, 0, 1.0, 0, 1, 0.0)
    assert bev_intersection_area(t64([point, segment]), t64([box])).tolist() == [[0.0], [0.0]]
    assert bev_iou(t64([point, segment]), t64([box])).tolist() == [[0.0], [0.0]]
    keep = rotated_nms(t64([point, box, segment]), torch.tensor([0.9, 0.8, 0.7]), 0.0)
    assert keep.tolist() == [0, 1, 2]


def test_slab_bounds_hand_cases():
    """Gap and intersection bound from the parameters: overlapping squares, apart squares, a square in its 45-degree
    copy (each one's projection overlaps cover the whole square: bound 4, exact octagon 8 (sqrt 2 - 1))."""
    boxes = torch.tensor([(0, 0, 2, 2, 0), (1, 1, 2, 2, 0), (4, 0, 2, 2, 0), (0, 0, 2, 2, math.pi / 4)], dtype=F64)
    gap, upper = iou_module._slab_bounds(boxes, torch.tensor([0, 0, 0]), torch.tensor([1, 2, 3]))
    np.testing.assert_allclose(gap.numpy(), [-1.0, 2.0, -(1 + math.sqrt(2))], atol=1e-12)
    np.testing.assert_allclose(upper.numpy(), [1.0, 0.0, 4.0], atol=1e-12)
    assert bev_intersection_area(boxes[:1], boxes[3:]).item() == pytest.approx(8 * (math.sqrt(2) - 1))


def test_nms_parameter_bounds_hold_against_the_exact_areas():
    """On NMS-like clusters: the slab bound is never below the exact intersection, a positive gap means no
    overlap and a negative one an overlap (the separating-axis theorem), and the disc bound is never above it."""
    top = _clustered_boxes(40, 8, torch.float64, 1)
    ia, ib = torch.triu_indices(len(top), len(top), 1)
    exact = bev_intersection_area(top, top)[ia, ib]
    gap, upper = iou_module._slab_bounds(top, ia, ib)
    lower = iou_module._disc_chain_overlap(top, ia, ib)
    assert bool((upper >= exact - 1e-9).all()) and bool((lower <= exact + 1e-9).all())
    assert bool((exact[gap > 1e-9] == 0).all()) and bool((exact[gap < -1e-9] > 0).all())
    touching = exact > 0
    # the bounds are not vacuous: some overlapping pairs are bounded tightly from both sides
    assert int(((upper < 1.5 * exact) & touching).sum()) > 10 and int(((lower > 0.5 * exact) & touching).sum()) > 10
