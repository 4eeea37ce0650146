"""Association: the GIoU cost the tracker uses, Hungarian order (A1), thresholds (A2, A3, C1-C5), per class (L3)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from m3det.config import TrackingConfig
from m3det.tracking.association import associate, giou_matrix, giou_pairs, hungarian_match, select_candidates


def b(x=0.0, y=0.0, z=0.0, l=1.0, w=1.0, h=1.0, yaw=0.0):
    return [x, y, z, l, w, h, yaw]


# ------------------------------------------------------------------------------------------ GIoU cost
@pytest.mark.parametrize("a, c, expected", [
    (b(l=4, w=2, h=1.5, yaw=0.3), b(l=4, w=2, h=1.5, yaw=0.3), 1.0),  # G1
    (b(), b(x=0.5), 1 / 3),  # G2: I = .5, U = 1.5, C = 1.5
    (b(), b(x=2.0), -1 / 3),  # G4: C = 3, U = 2
    (b(l=4, w=2, h=1.5, yaw=0.3), b(l=4, w=2, h=1.5, yaw=0.3 + math.pi), 1.0),  # G7: flipped heading
    (b(l=4, w=2), b(l=4, w=2, yaw=math.pi / 2), 4 / 21),  # G9: I = 4, U = 12, C = 14
    (b(l=4, w=2, h=1.5), b(x=1, y=1, l=4, w=2, h=1.5), 29 / 182),  # G10
    (b(h=4), b(h=2), 0.5),  # G12: z containment (ImmortalTracker's unfixed formula gives 1.0)
    (b(), b(z=3.0), -0.5),  # G13: stacked
    (b(l=2, w=2, h=2), b(), 0.125),  # G14 (unfixed formula: 0.45)
])
def test_giou_matrix_hand_values(a, c, expected):
    g = giou_matrix(np.array([a]), np.array([c]))
    np.testing.assert_allclose(g, [[expected]], atol=1e-9)
    np.testing.assert_allclose(giou_matrix(np.array([c]), np.array([a])), [[expected]], atol=1e-9)


def test_giou_matrix_shapes_and_empty():
    a = np.array([b(), b(x=0.5)])
    assert giou_matrix(a, np.zeros((0, 7))).shape == (2, 0)
    assert giou_matrix(np.zeros((0, 7)), a).shape == (0, 2)
    np.testing.assert_allclose(giou_matrix(a, a[::-1]), [[1 / 3, 1.0], [1.0, 1 / 3]], atol=1e-9)


# ------------------------------------------------------------------------------------ Hungarian order
A1_COST = np.array([[0.2, 1.0], [1.0, 1.6]])  # rows = dets, cost = 1 - GIoU; threshold 1.5 <=> GIoU >= -0.5


def test_a1_hungarian_then_threshold():
    match = hungarian_match(1 - A1_COST, -0.5, "hungarian_then_threshold")
    assert match.tolist() == [0, -1]  # d0-t0 only; d1 and t1 stay unmatched


def test_a1_threshold_then_hungarian():
    match = hungarian_match(1 - A1_COST, -0.5, "threshold_then_hungarian")
    assert match.tolist() == [1, 0]  # d0-t1 and d1-t0


def test_a2_threshold_equality_is_matched():
    giou = np.array([[-0.5]])
    assert hungarian_match(giou, -0.5).tolist() == [0]
    assert hungarian_match(np.array([[-0.5 - 1e-6]]), -0.5).tolist() == [-1]
    # G13 sits on the threshold through the real GIoU computation too
    g = giou_matrix(np.array([b()]), np.array([b(z=3.0)]))
    assert hungarian_match(g, -0.5).tolist() == [0]


def test_a3_empty_inputs():
    assert hungarian_match(np.zeros((0, 3)), -0.5).tolist() == [-1, -1, -1]
    assert hungarian_match(np.zeros((2, 0)), -0.5).tolist() == []
    cfg = TrackingConfig()
    a = associate(np.array([b(), b(x=5)]), np.array([0.9, 0.8]), np.array([0, 0]), np.zeros((0, 7)),
                  np.zeros(0, dtype=int), cfg)
    assert a.unmatched_dets.tolist() == [0, 1] and a.match.shape == (0,) and a.candidates.shape == (0, 5)
    a = associate(np.zeros((0, 7)), np.zeros(0), np.zeros(0, dtype=int), np.array([b()]), np.array([0]), cfg)
    assert a.match.tolist() == [-1] and not a.candidate_mask.any()


def _brute_force(giou: np.ndarray, thr: float, gate_first: bool) -> set[tuple[int, int]]:
    """The kept (det, track) pairs, by enumerating every full assignment.

    ImmortalTracker order: the assignment with the best total GIoU, then its pairs below ``thr`` dropped.
    Gate first: the assignment with the most pairs at or above ``thr``, then the best total GIoU of those.
    """
    d, t = giou.shape
    k = min(d, t)
    best_key, best_pairs = None, None
    for rows in itertools.permutations(range(d), k):
        for cols in itertools.combinations(range(t), k):
            pairs = list(zip(rows, cols))
            if gate_first:
                kept = [(i, j) for i, j in pairs if giou[i, j] >= thr]
                key = (len(kept), sum(giou[i, j] for i, j in kept))
            else:
                kept = [(i, j) for i, j in pairs if giou[i, j] >= thr]
                key = (sum(giou[i, j] for i, j in pairs),)
            if best_key is None or key > best_key:
                best_key, best_pairs = key, set(kept)
    return best_pairs


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 4), st.integers(1, 4), st.integers(0, 2**31 - 1))
def test_hungarian_is_optimal_against_enumeration(d, t, seed):
    giou = np.random.default_rng(seed).uniform(-1, 1, size=(d, t))  # ties have probability 0
    for gating, gate_first in (("hungarian_then_threshold", False), ("threshold_then_hungarian", True)):
        match = hungarian_match(giou, -0.2, gating)
        pairs = {(int(m), j) for j, m in enumerate(match) if m >= 0}
        assert pairs == _brute_force(giou, -0.2, gate_first)


# ---------------------------------------------------------------------------------------- candidates
def test_c1_top_five_by_score():
    giou = np.full((7, 1), 0.3)
    scores = np.array([0.1, 0.9, 0.5, 0.7, 0.2, 0.8, 0.6])
    idx, mask = select_candidates(giou, scores, 0.0, 5)
    assert idx[0].tolist() == [1, 5, 3, 6, 2] and mask.all()


def test_candidate_ties_break_by_detection_index_and_padding():
    giou = np.array([[0.5], [0.5], [0.5]])
    idx, mask = select_candidates(giou, np.array([0.5, 0.7, 0.5]), 0.0, 5)
    assert idx[0].tolist() == [1, 0, 2, -1, -1] and mask[0].tolist() == [True, True, True, False, False]


def test_c2_reference_but_not_candidate_and_c4_strict_threshold():
    cfg = TrackingConfig(giou_thr_low=-0.5, giou_thr_high=0.2)
    # unit cubes 0.8 m apart: I = 0.2, U = C = 1.8 -> GIoU 1/9, between the thresholds
    dets = np.array([b(x=0.8)])
    pred = np.array([b()])
    a = associate(dets, np.array([0.9]), np.array([0]), pred, np.array([0]), cfg)
    assert a.match.tolist() == [0]  # reference
    assert not a.candidate_mask.any()  # GIoU 1/9 is not above 0.2
    # C4: GIoU exactly equal to giou_thr_high (1/3 for a 0.5 m shift) is excluded
    cfg = TrackingConfig(giou_thr_low=-0.5, giou_thr_high=1 / 3)
    a = associate(np.array([b(x=0.5)]), np.array([0.9]), np.array([0]), pred, np.array([0]), cfg)
    assert a.match.tolist() == [0] and not a.candidate_mask.any()


def test_reference_forced_into_candidates_when_configured():
    cfg = TrackingConfig(giou_thr_high=0.2, candidates_include_reference=True, max_candidates=2)
    dets = np.array([b(x=0.8), b(x=0.1), b(x=-0.15)])
    scores = np.array([0.95, 0.3, 0.2])
    # Hungarian takes the best GIoU (x=0.1, not the higher-scored x=0.8); force it into a full set
    a = associate(dets, scores, np.zeros(3, int), np.array([b()]), np.array([0]), cfg)
    ref = int(a.match[0])
    assert ref == 1
    assert ref in a.candidates[0].tolist() and a.candidate_mask[0].sum() == 2
    cfg_literal = TrackingConfig(giou_thr_high=0.2, max_candidates=1)
    a = associate(dets, scores, np.zeros(3, int), np.array([b()]), np.array([0]), cfg_literal)
    assert a.candidates[0].tolist() == [1]  # score order; x=0.8 is below giou_thr_high


def test_c3_one_detection_near_two_tracks():
    cfg = TrackingConfig()
    preds = np.array([b(x=-0.3), b(x=0.3)])
    dets = np.array([b(x=-0.2)])
    a = associate(dets, np.array([0.8]), np.array([0]), preds, np.array([0, 0]), cfg)
    assert a.candidates[:, 0].tolist() == [0, 0]  # candidate of both
    assert a.match.tolist() == [0, -1]  # but the reference of one only (the closer)
    assert a.unmatched_dets.tolist() == []


def test_c5_candidates_independent_of_track_order():
    rng = np.random.default_rng(0)
    preds = np.concatenate([rng.uniform(0, 6, (5, 2)), np.zeros((5, 1)), np.full((5, 3), 1.5), np.zeros((5, 1))], 1)
    dets = preds[rng.integers(0, 5, 12)] + np.concatenate([rng.normal(0, 0.4, (12, 2)), np.zeros((12, 5))], 1)
    scores = rng.uniform(0.1, 1, 12)
    cfg = TrackingConfig()
    a = associate(dets, scores, np.zeros(12, int), preds, np.zeros(5, int), cfg)
    perm = rng.permutation(5)
    p = associate(dets, scores, np.zeros(12, int), preds[perm], np.zeros(5, int), cfg)
    np.testing.assert_array_equal(p.candidates, a.candidates[perm])
    np.testing.assert_allclose(p.candidate_giou, a.candidate_giou[perm])


def test_l3_class_isolation():
    cfg = TrackingConfig()
    # a car detection exactly on a pedestrian track neither matches nor proposes for it
    a = associate(np.array([b()]), np.array([0.9]), np.array([0]), np.array([b()]), np.array([1]), cfg)
    assert a.match.tolist() == [-1] and not a.candidate_mask.any() and a.unmatched_dets.tolist() == [0]
    a = associate(np.array([b(), b()]), np.array([0.9, 0.8]), np.array([0, 1]), np.array([b(), b()]),
                  np.array([1, 0]), cfg)
    assert a.match.tolist() == [1, 0]
    np.testing.assert_allclose(a.match_giou, [1.0, 1.0])


def test_giou_pairs_are_the_matrix_entries_bit_for_bit():
    """associate() computes every class's block in one call of giou_pairs: the same values as giou_matrix."""
    rng = np.random.default_rng(7)

    def boxes(n):
        out = np.zeros((n, 7))
        out[:, 0], out[:, 1], out[:, 2] = rng.uniform(0, 40, n), rng.uniform(-20, 20, n), rng.uniform(-1, 1, n)
        out[:, 3:6] = rng.uniform(0.3, 5.0, (n, 3))
        out[:, 6] = rng.uniform(-math.pi, math.pi, n)
        return out

    dets, preds = boxes(40), boxes(25)
    dets[:20, :2] = preds[:20, :2] + rng.normal(0, 0.4, (20, 2))  # overlapping pairs too
    dets[20:25] = preds[:5]                                       # and identical ones
    full = giou_matrix(dets, preds)
    ia, ib = np.nonzero(rng.uniform(size=full.shape) < 0.4)
    ia, ib = np.concatenate([ia, np.arange(25)]), np.concatenate([ib, np.arange(25) % 20])  # + near pairs
    got = giou_pairs(dets, preds, ia, ib)
    assert np.array_equal(got, full[ia, ib])
    assert (got > 0).sum() >= 10 and (got < -0.5).any()
    assert giou_pairs(dets, preds, ia[:0], ib[:0]).shape == (0,)
