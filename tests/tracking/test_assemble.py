"""Trajectory assembly: hand-made histories with every index, mask and time offset worked out by hand; the
include_missed / max_age rules; R = 0; GT ids never reach it; records round-trip; device."""

from __future__ import annotations

import io
from dataclasses import replace

import numpy as np
import pytest
import torch

from m3det.config import TrackingConfig
from m3det.geometry.bev import BEVGrid
from m3det.structures import Boxes3D, TrajectoryBatch
from m3det.tracking.assemble import PAD_INDEX, assemble_trajectories, cat_trajectories
from m3det.tracking.records import FrameTracks, RecordHistory
from m3det.tracking.tracker import Tracker, TrackerDetections

P = PAD_INDEX


def track(tid, ref, matched=True, misses=0, score=0.9, cands=(), x=10.0, in_grid=True):
    """One track row: ``cands`` = [(row, col, in_grid)]."""
    return dict(id=tid, ref=ref, matched=matched, misses=misses, score=score, cands=list(cands), x=x,
                in_grid=in_grid)


def record(time, rows, M=3):
    R = len(rows)
    cand_index = np.full((R, M, 2), 99, dtype=np.int64)  # padded slots hold junk on purpose
    cand_mask = np.zeros((R, M), dtype=bool)
    cand_in_grid = np.zeros((R, M), dtype=bool)
    for i, r in enumerate(rows):
        for j, (row, col, inside) in enumerate(r["cands"]):
            cand_index[i, j] = (row, col)
            cand_mask[i, j] = True
            cand_in_grid[i, j] = inside
    boxes = np.array([[r["x"], 0.0, 0.0, 4.0, 2.0, 1.5, 0.0] for r in rows]).reshape(R, 7)
    return FrameTracks(time=time, track_ids=[r["id"] for r in rows], matched=[r["matched"] for r in rows],
                       misses=[r["misses"] for r in rows], scores=[r["score"] for r in rows], boxes_ego=boxes,
                       ref_index=np.array([r["ref"] for r in rows]).reshape(R, 2),
                       ref_in_grid=[r["in_grid"] for r in rows], cand_index=cand_index, cand_mask=cand_mask, cand_in_grid=cand_in_grid)


A, B, C = 3, 4, 6  # track ids
# Frame 0 (slot 2): A matched at (5, 6) with candidates (5, 6), (5, 7).
# Frame 1 (slot 0): A matched at (5, 8), no candidate; B born at (20, 1) (no candidate on its birth frame).
# Frame 2 (slot 1), current: A missed (Kalman prediction at (5, 10)) with one candidate inside the grid and one
#   outside; B matched at (21, 1) with 3 candidates; C born at (0, 0).
SCENARIO = (
    record(10.0, [track(A, (5, 6), cands=[(5, 6, True), (5, 7, True)], x=10.0)]),
    record(10.1, [track(A, (5, 8), x=10.5), track(B, (20, 1), x=30.0, score=0.8)]),
    record(10.25, [track(A, (5, 10), matched=False, misses=1, score=0.009, cands=[(6, 10, True), (-3, 10, False)],
                         x=11.0),
                   track(B, (21, 1), score=0.7, cands=[(21, 1, True), (21, 2, True), (22, 1, True)], x=30.2),
                   track(C, (0, 0), score=0.6, x=1.0)]),
)
SLOTS = (2, 0, 1)


def cfg(**kw):
    kw.setdefault("max_candidates", 3)
    return TrackingConfig(**kw)


def assemble(records=SCENARIO, slots=SLOTS, n=3, device="cpu", **kw):
    return assemble_trajectories(RecordHistory(records, slots, device), cfg(**kw), n)


def test_three_frame_scenario_every_field_by_hand():
    out = assemble()
    assert out.track_id.tolist() == [A, B, C]
    assert out.batch_index.tolist() == [0, 0, 0]
    assert out.history_slot.tolist() == [[2, 0, 1]] * 3
    assert out.ref_valid.tolist() == [[True, True, True], [False, True, True], [False, False, True]]
    assert out.ref_index.tolist() == [[[5, 6], [5, 8], [5, 10]],
                                      [[P, P], [20, 1], [21, 1]],
                                      [[P, P], [P, P], [0, 0]]]
    assert out.cand_valid.tolist() == [
        [[True, True, False], [True, False, False], [True, False, False]],  # A: 2 cands; lone ref; outside dropped
        [[False] * 3, [True, False, False], [True, True, True]],  # B: not yet; birth (lone ref); 3 cands
        [[False] * 3, [False] * 3, [True, False, False]],  # C: born now (lone ref)
    ]
    assert out.cand_index.tolist() == [
        [[[5, 6], [5, 7], [P, P]], [[5, 8], [P, P], [P, P]], [[6, 10], [P, P], [P, P]]],
        [[[P, P]] * 3, [[20, 1], [P, P], [P, P]], [[21, 1], [21, 2], [22, 1]]],
        [[[P, P]] * 3, [[P, P]] * 3, [[0, 0], [P, P], [P, P]]],
    ]
    np.testing.assert_allclose(out.time_offset.numpy(), [[-0.25, -0.15, 0.0]] * 3, atol=1e-6)
    np.testing.assert_allclose(out.track_score.numpy(), [0.009, 0.7, 0.6], rtol=1e-6)
    # each step's record score (A coasts now: its decayed score), 0 where the step is invalid
    np.testing.assert_allclose(out.step_score.numpy(), [[0.9, 0.9, 0.009], [0.0, 0.8, 0.7], [0.0, 0.0, 0.6]],
                               rtol=1e-6)
    assert out.step_score.dtype == torch.float32
    assert out.current_index.tolist() == [[5, 10], [21, 1], [0, 0]]
    np.testing.assert_allclose(out.current_box[:, 0].numpy(), [11.0, 30.2, 1.0], rtol=1e-6)
    assert out.current_box.dtype == torch.float32 and out.time_offset.dtype == torch.float32
    assert out.num_steps == 3 and out.max_candidates == 3


def test_steps_are_right_aligned_when_the_history_is_shorter_or_longer_than_n():
    long = assemble(n=4)  # step 0 precedes the history: invalid everywhere
    assert not long.ref_valid[:, 0].any() and not long.cand_valid[:, 0].any()
    assert long.ref_valid[:, 1:].tolist() == assemble().ref_valid.tolist()
    assert long.history_slot[:, 1:].tolist() == [[2, 0, 1]] * 3
    assert long.time_offset[:, 0].tolist() == [0.0] * 3
    short = assemble(n=2)  # only the last two frames
    assert short.history_slot.tolist() == [[0, 1]] * 3
    assert short.ref_valid.tolist() == [[True, True], [True, True], [False, True]]
    assert short.ref_index[0].tolist() == [[5, 8], [5, 10]]


def test_include_missed_off_drops_the_track_missed_now_and_coasted_steps():
    out = assemble(include_missed=False)
    assert out.track_id.tolist() == [B, C]
    assert out.ref_valid.tolist() == [[False, True, True], [False, False, True]]
    # a track matched now but coasted in an older frame: that step counts only with include_missed
    older = (record(0.0, [track(A, (1, 1), matched=False, misses=1, cands=[(1, 2, True)])]),
             record(0.1, [track(A, (1, 3))]))
    on, off = assemble(older, (0, 1), n=2), assemble(older, (0, 1), n=2, include_missed=False)
    assert on.ref_valid.tolist() == [[True, True]] and on.cand_index[0, 0, 0].tolist() == [1, 2]
    assert off.ref_valid.tolist() == [[False, True]] and not off.cand_valid[0, 0].any()


def test_tracks_missed_longer_than_max_age_are_left_out():
    # records from a tracker run with a larger max_age (e.g. a cache): the assembler applies the config's own
    recs = (record(0.0, [track(A, (1, 1), matched=False, misses=2), track(B, (2, 2))]),
            record(0.1, [track(A, (1, 2), matched=False, misses=3), track(B, (2, 3))]))
    assert assemble(recs, (0, 1), n=2, max_age=2).track_id.tolist() == [B]
    out = assemble(recs, (0, 1), n=2, max_age=3)
    assert out.track_id.tolist() == [A, B] and out.ref_valid.tolist() == [[True, True], [True, True]]


def test_empty_candidate_set_makes_the_reference_the_one_candidate():
    recs = (record(0.0, [track(A, (7, 9))]),)
    out = assemble(recs, (0,), n=1)
    assert out.cand_valid.tolist() == [[[True, False, False]]]
    assert out.cand_index[0, 0, 0].tolist() == [7, 9]
    # every candidate outside the grid counts as an empty set too
    recs = (record(0.0, [track(A, (7, 9), cands=[(-1, 9, False), (7, 500, False)])]),)
    out = assemble(recs, (0,), n=1)
    assert out.cand_valid.tolist() == [[[True, False, False]]] and out.cand_index[0, 0, 0].tolist() == [7, 9]


def test_a_reference_outside_the_grid_makes_its_step_invalid_but_keeps_the_track():
    recs = (record(0.0, [track(A, (-1, 4), in_grid=False, cands=[(0, 4, True)])]),
            record(0.1, [track(A, (0, 4))]),
            record(0.2, [track(A, (-1, 5), in_grid=False)]))
    out = assemble(recs, (0, 1, 2), n=3)
    assert out.track_id.tolist() == [A] and out.current_index.tolist() == [[-1, 5]]
    assert out.ref_valid.tolist() == [[False, True, False]]
    assert out.cand_valid[0].tolist() == [[False] * 3, [True, False, False], [False] * 3]


def test_candidates_are_truncated_or_padded_to_the_configured_m():
    recs = (record(0.0, [track(A, (1, 1), cands=[(1, 1, True), (1, 2, True), (1, 3, True)])], M=3),)
    two = assemble(recs, (0,), n=1, max_candidates=2)
    assert two.cand_index[0, 0].tolist() == [[1, 1], [1, 2]] and two.cand_valid[0, 0].tolist() == [True, True]
    five = assemble(recs, (0,), n=1, max_candidates=5)
    assert five.cand_valid[0, 0].tolist() == [True, True, True, False, False]
    assert five.cand_index[0, 0, 3:].tolist() == [[P, P], [P, P]]


@pytest.mark.parametrize("records", [(), (record(0.0, []),),
                                     (record(0.0, [track(A, (1, 1), matched=False, misses=1)]),)])
def test_no_trajectory_gives_the_empty_batch(records):
    out = assemble(records, tuple(range(len(records))), n=4, include_missed=False)
    assert out.num_trajectories == 0 and tuple(out.cand_index.shape) == (0, 4, 3, 2)
    assert out.track_id is not None and out.track_id.shape == (0,)
    out.check()


def test_history_out_of_time_order_or_slot_mismatch_is_refused():
    with pytest.raises(ValueError, match="time order"):
        assemble((SCENARIO[1], SCENARIO[0]), (0, 1))
    with pytest.raises(ValueError, match="slots"):
        RecordHistory(SCENARIO, (0, 1))


def test_cat_trajectories_keeps_each_samples_batch_index():
    h0 = RecordHistory(SCENARIO, SLOTS)
    h1 = RecordHistory(SCENARIO[:2], (0, 1))
    parts = [assemble_trajectories(h, cfg(), 3, batch_index=b) for b, h in enumerate([h0, h1])]
    out = cat_trajectories(parts + [assemble((), (), n=3)])
    assert out.batch_index.tolist() == [0, 0, 0, 1, 1]
    assert out.track_id.tolist() == [A, B, C, A, B]
    assert out.history_slot[3:].tolist() == [[0, 0, 1]] * 2  # second sample: 2 frames, step 0 before them
    assert torch.equal(out.step_score, torch.cat([parts[0].step_score, parts[1].step_score]))
    # an optional field is kept only when every part has it
    assert cat_trajectories([parts[0], replace(parts[1], step_score=None)]).step_score is None
    with pytest.raises(ValueError, match="different"):
        cat_trajectories([parts[0], assemble(n=2)])


def _devices():
    out = ["cpu", "meta"]
    if torch.cuda.is_available():
        out.append("cuda")
    return out


@pytest.mark.parametrize("device", _devices())
def test_tensors_are_on_the_historys_device(device):
    for out in (assemble(device=device), assemble((), (), device=device)):
        for name in TrajectoryBatch._TENSORS:
            assert getattr(out, name).device.type == device, name
        out.check()


def test_records_round_trip_through_npz_and_validate():
    buf = io.BytesIO()
    np.savez(buf, **SCENARIO[2].to_arrays())
    buf.seek(0)
    back = FrameTracks.from_arrays(np.load(buf))
    for name, value in SCENARIO[2].to_arrays().items():
        np.testing.assert_array_equal(getattr(back, name), value)
        assert np.asarray(getattr(back, name)).dtype == value.dtype
    arrays = SCENARIO[2].to_arrays()
    with pytest.raises(ValueError, match="missing"):
        FrameTracks.from_arrays({k: v for k, v in arrays.items() if k != "cand_mask"})
    with pytest.raises(ValueError, match="twice"):
        FrameTracks.from_arrays({**arrays, "track_ids": np.array([3, 3, 6])})
    with pytest.raises(ValueError, match="cand_in_grid"):
        FrameTracks.from_arrays({**arrays, "cand_in_grid": np.zeros((3, 2), bool)})


# ------------------------------------------------------------------------------------------- with the tracker
GRID = BEVGrid((0.0, -25.6, -3.0, 51.2, 25.6, 2.0), (0.32, 0.32))


def labels_clip(track_ids):
    """Car 1 drives along y = 0 for 3 frames, then disappears; car 2 appears at frame 1 at x = 30, y = 3."""
    frames = [[(10.0, 0.0)], [(10.5, 0.0), (30.0, 3.0)], [(11.0, 0.0), (30.0, 3.0)], [(30.0, 3.0)]]
    out = []
    for k, cars in enumerate(frames):
        boxes = np.array([[x, y, 0.0, 4.0, 2.0, 1.5, 0.0] for x, y in cars])
        ids = [track_ids[0], track_ids[1]][:len(cars)] if k < 3 else [track_ids[1]]
        out.append(Boxes3D(boxes, ["Car"] * len(cars), track_ids=ids))
    return out


def run_tracker(labels, tcfg):
    tr = Tracker(tcfg, GRID)
    recs = []
    for k, boxes in enumerate(labels):
        dets, _ = TrackerDetections.from_boxes3d(boxes, ["Car"])
        recs.append(FrameTracks.from_tracker_output(tr.step(dets, 0.1 * k)))
    return recs


def test_tracker_records_give_the_hand_computed_cells():
    tcfg = cfg(max_age=2)
    recs = run_tracker(labels_clip([100, 200]), tcfg)
    out = assemble_trajectories(RecordHistory(recs), tcfg, 4)
    # current frame 3: car 2 matched, car 1 missed once (Kalman prediction): both, ascending id
    assert out.ref_valid.tolist() == [[True, True, True, True], [False, True, True, True]]
    # cell (row, col) = (floor((y + 25.6) / 0.32), floor(x / 0.32)): y = 0 -> 80, y = 3 -> 89;
    # x = 10 -> 31, 10.5 -> 32, 11 -> 34, 30 -> 93
    assert out.ref_index[0, :3].tolist() == [[80, 31], [80, 32], [80, 34]]
    assert out.ref_index[1, 1:].tolist() == [[89, 93]] * 3
    # the missed step is the tracker's prediction cell
    assert out.ref_index[0, 3].tolist() == recs[3].ref_index[0].tolist() and not recs[3].matched[0]
    np.testing.assert_allclose(out.time_offset[0].numpy(), [-0.3, -0.2, -0.1, 0.0], atol=1e-6)


def test_ground_truth_track_ids_never_reach_the_trajectories():
    tcfg = cfg()
    a = assemble_trajectories(RecordHistory(run_tracker(labels_clip([100, 200]), tcfg)), tcfg, 4)
    b = assemble_trajectories(RecordHistory(run_tracker(labels_clip([7, 5]), tcfg)), tcfg, 4)
    for name in TrajectoryBatch._TENSORS:
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert not set(a.track_id.tolist()) & {100, 200}
    with pytest.raises(TypeError):
        FrameTracks.from_tracker_output(labels_clip([100, 200])[0])
