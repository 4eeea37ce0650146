"""Memory bank: FIFO order and capacity, ring slots, freed frames, reset() and the time-gap reset, refused frames,
kept radar maps, devices, and the bank -> assembly -> crop path reading the right frame's maps."""

from __future__ import annotations

import gc
import weakref

import numpy as np
import pytest
import torch

from m3det.config import TrackingConfig
from m3det.geometry.bev import BEVGrid
from m3det.models.m3.crop import crop_trajectories
from m3det.structures import BaselineOutput, Batch, Calibration, Detections, SampleMeta
from m3det.tracking.assemble import assemble_trajectories
from m3det.tracking.memory_bank import BankFrame, MemoryBank
from m3det.tracking.records import FrameTracks
from m3det.tracking.tracker import Tracker, TrackerDetections

FEATURES = ("x", "y", "z")


def detections(k=1, device="cpu", value=0.0):
    def idx(*shape):
        return torch.zeros(*shape, dtype=torch.long, device=device)

    return Detections(torch.full((k, 7), value, device=device), torch.ones(k, device=device), idx(k), idx(k, 2),
                      idx(k))


def frame(t, value, fg=(4, 3, 3), device="cpu", radar=False, npts=2, tracks=None):
    """A frame whose every tensor holds ``value``; F_L is twice as fine as F_G."""
    c, h, w = fg
    return BankFrame(
        tracks=FrameTracks.empty(t, 5) if tracks is None else tracks,
        global_bev=torch.full((c, h, w), float(value), device=device),
        local_bev=torch.full((2, 2 * h, 2 * w), float(value), device=device),
        points=torch.full((npts, len(FEATURES)), float(value), device=device),
        point_features=FEATURES,
        detections=detections(device=device, value=value),
        pose=np.eye(4) * (1 + value),
        radar_map=torch.full((3, h, w), float(value), device=device) if radar else None,
    )


def fill(bank, times):
    for k, t in enumerate(times):
        bank.push(frame(t, k))


def test_fifo_keeps_the_last_n_frames_oldest_first_in_ring_slots():
    bank = MemoryBank(3, max_gap_s=0.5)
    fill(bank, [0.0, 0.1, 0.2, 0.3, 0.4])
    assert len(bank) == 3
    assert bank.times == pytest.approx((0.2, 0.3, 0.4))
    assert bank.slots == (2, 0, 1)  # frame k of the clip in slot k mod 3
    maps, local = bank.global_maps(), bank.local_maps()
    assert tuple(maps.shape) == (1, 3, 4, 3, 3) and tuple(local.shape) == (1, 3, 2, 6, 6)
    for value, slot in zip((2, 3, 4), bank.slots):  # frame k holds the value k
        assert torch.all(maps[0, slot] == value) and torch.all(local[0, slot] == value)
    assert [float(d.boxes[0, 0]) for d in bank.detections] == [2.0, 3.0, 4.0]
    assert [float(p[0, 0]) for p in bank.points] == [2.0, 3.0, 4.0]
    assert [float(p[0, 0]) for p in bank.poses] == [3.0, 4.0, 5.0]
    assert [r.time for r in bank.records] == pytest.approx([0.2, 0.3, 0.4])


def test_maps_are_held_as_pushed_and_copied_into_the_ring_once_when_it_is_read():
    """Streaming reads only the newest frame (:meth:`MemoryBank.newest_maps`: views of the pushed maps, slot 0
    of a one-slot history); the ring is filled on its first read, each frame once, whatever was read between."""
    bank = MemoryBank(3, max_gap_s=0.5)
    frames = [frame(0.1 * k, k, radar=True) for k in range(5)]
    for k, f in enumerate(frames):
        bank.push(f)
        g, l, r = bank.newest_maps()
        assert g.shape == (1, 1, 4, 3, 3) and l.shape == (1, 1, 2, 6, 6) and r.shape == (1, 1, 3, 3, 3)
        if k < 2:  # nothing copied yet: the very tensors pushed
            assert g.data_ptr() == f.global_bev.data_ptr() and l.data_ptr() == f.local_bev.data_ptr()
            assert bank._maps["global"] is None
        if k == 2:
            ring = bank.global_maps()
            assert all(torch.all(ring[0, s] == v) for s, v in zip(bank.slots, (0, 1, 2)))
            g, _, _ = bank.newest_maps()  # now read from the ring
            assert g.data_ptr() == ring[0, 2].data_ptr() and torch.all(g == 2)
    ring, local, radar = bank.global_maps(), bank.local_maps(), bank.radar_maps()
    for value, slot in zip((2, 3, 4), bank.slots):
        assert torch.all(ring[0, slot] == value) and torch.all(local[0, slot] == value)
        assert torch.all(radar[0, slot] == value)
    assert torch.all(bank.newest_maps()[0] == 4)
    assert all(not f.global_bev.ne(k).any() for k, f in enumerate(frames))  # the pushed maps were never written


def test_memory_is_bounded_and_dropped_frames_are_freed():
    bank = MemoryBank(2, max_gap_s=0.5)
    first = frame(0.0, 0)
    fg_in = weakref.ref(first.global_bev)
    bank.push(first)
    del first
    gc.collect()
    assert fg_in() is None  # the bank copies maps into its ring, it keeps no frame's own map
    pts, boxes = weakref.ref(bank.points[0]), weakref.ref(bank.detections[0].boxes)
    ptr = bank.global_maps().data_ptr()
    for k in range(1, 6):
        bank.push(frame(0.1 * k, k))
    gc.collect()
    assert pts() is None and boxes() is None
    assert bank.global_maps().shape[1] == 2 and bank.global_maps().data_ptr() == ptr  # no growth, no realloc


def test_reset_drops_everything_and_restarts_at_slot_zero():
    bank = MemoryBank(3, max_gap_s=0.5)
    fill(bank, [0.0, 0.1])
    bank.reset()
    assert len(bank) == 0 and bank.records == () and bank.slots == ()
    with pytest.raises(ValueError, match="no frame"):
        bank.global_maps()
    assert assemble_trajectories(bank, TrackingConfig(), 3).num_trajectories == 0
    assert bank.push(frame(0.05, 7)) is False  # earlier than the dropped frames: a fresh clip, no reset needed
    assert bank.slots == (0,) and torch.all(bank.global_maps()[0, 0] == 7)


def test_a_time_gap_over_max_gap_or_a_step_back_resets():
    bank = MemoryBank(4, max_gap_s=0.5)
    fill(bank, [0.0, 0.25])
    assert not bank.breaks_at(0.75)  # exactly max_gap_s: the same clip (the readers' rule is "more than")
    assert bank.push(frame(0.75, 2)) is False and len(bank) == 3
    assert bank.breaks_at(1.3)
    assert bank.push(frame(1.3, 3)) is True
    assert bank.times == (1.3,) and bank.slots == (0,)
    assert bank.push(frame(1.0, 4)) is True and bank.times == (1.0,)  # time went back: another clip
    assert not bank.breaks_at(1.0)  # the same time again is not a break


def test_a_mismatched_frame_is_refused_and_leaves_the_bank_intact():
    bank = MemoryBank(2, max_gap_s=0.5)
    fill(bank, [0.0, 0.1])
    with pytest.raises(ValueError, match="global map"):
        bank.push(frame(0.2, 9, fg=(4, 5, 5)))
    with pytest.raises(ValueError, match="point features"):
        bank.push(BankFrame(**{**frame(0.2, 9).__dict__, "point_features": ("x", "y", "v_r")}))
    with pytest.raises(ValueError, match=r"\[C, H, W\]"):
        bank.push(BankFrame(**{**frame(0.2, 9).__dict__, "global_bev": torch.zeros(1, 4, 3, 3)}))
    with pytest.raises(TypeError, match="FrameTracks"):
        bank.push(BankFrame(**{**frame(0.2, 9).__dict__, "tracks": "not a record"}))
    assert bank.times == pytest.approx((0.0, 0.1))
    assert torch.all(bank.global_maps()[0, 0] == 0) and torch.all(bank.global_maps()[0, 1] == 1)
    bank.reset()
    bank.push(frame(0.2, 9, fg=(4, 5, 5)))  # a new clip may change the map size
    assert tuple(bank.global_maps().shape) == (1, 2, 4, 5, 5)


def test_tensors_of_one_frame_must_share_a_device():
    bank = MemoryBank(2, max_gap_s=0.5)
    bad = frame(0.0, 0)
    bad.points = bad.points.to("meta")
    with pytest.raises(ValueError, match="points is on meta"):
        bank.push(bad)


def test_radar_maps_are_kept_only_when_every_held_frame_has_one():
    bank = MemoryBank(2, max_gap_s=0.5)
    bank.push(frame(0.0, 0, radar=True))  # slot 0
    bank.push(frame(0.1, 1, radar=False))  # slot 1
    assert bank.radar_maps() is None
    bank.push(frame(0.2, 2, radar=True))  # slot 0; frame 1 (no map) still held
    assert bank.radar_maps() is None
    bank.push(frame(0.3, 3, radar=True))  # slot 1
    radar = bank.radar_maps()
    assert tuple(radar.shape) == (1, 2, 3, 3, 3)
    assert torch.all(radar[0, 0] == 2) and torch.all(radar[0, 1] == 3)


def test_history_radar_tags_each_point_with_its_frames_slot():
    bank = MemoryBank(2, max_gap_s=0.5)
    for k, npts in enumerate([1, 2, 3]):
        bank.push(frame(0.1 * k, k, npts=npts))
    radar = bank.history_radar()
    assert radar.batch_size == 1 and radar.num_slots == 2 and radar.point_features == FEATURES
    # frames 1 (slot 1, 2 points) and 2 (slot 0, 3 points), oldest first
    assert radar.point_frame.tolist() == [1, 1, 0, 0, 0]
    assert radar.points[:, 0].tolist() == [1.0, 1.0, 2.0, 2.0, 2.0]


def test_push_works_under_inference_mode_and_outside_it():
    bank = MemoryBank(2, max_gap_s=0.5)
    with torch.inference_mode():
        bank.push(frame(0.0, 0))
    bank.push(frame(0.1, 1))
    with torch.inference_mode():
        bank.push(frame(0.2, 2))
    assert not bank.global_maps().is_inference()
    assert torch.all(bank.global_maps()[0, 0] == 2)


def _batch_and_output():
    calib = Calibration(np.zeros((3, 4)), np.eye(4))
    meta = [SampleMeta("a", "c", 0, 0.0, calib), SampleMeta("b", "c", 1, 0.1, calib, pose=2 * np.eye(4))]
    points = torch.arange(12.0).view(4, 3)
    batch = Batch(points=points, point_batch=torch.tensor([0, 1, 0, 1]), point_features=FEATURES,
                  radar_aug=torch.eye(4).repeat(2, 1, 1), meta=meta)
    dets = Detections(torch.arange(21.0).view(3, 7), torch.tensor([0.5, 0.6, 0.7]), torch.tensor([0, 1, 2]),
                      torch.tensor([[1, 1], [2, 2], [3, 3]]), torch.tensor([0, 1, 1]))
    out = BaselineOutput(local_bev=torch.arange(2.0)[:, None, None, None].expand(2, 2, 6, 6),
                         global_bev=torch.arange(2.0)[:, None, None, None].expand(2, 4, 3, 3), detections=dets)
    return batch, out


def test_bank_frame_from_a_stage1_batch_takes_one_sample():
    batch, out = _batch_and_output()
    f = BankFrame.from_batch(batch, out, FrameTracks.empty(0.1, 5), sample=1)
    assert f.points.tolist() == [[3.0, 4.0, 5.0], [9.0, 10.0, 11.0]]
    assert f.detections.labels.tolist() == [1, 2] and f.detections.batch_index.tolist() == [0, 0]
    assert torch.all(f.global_bev == 1) and tuple(f.local_bev.shape) == (2, 6, 6)
    assert np.array_equal(f.pose, 2 * np.eye(4)) and f.time == 0.1
    with pytest.raises(ValueError, match="0.1 s"):
        BankFrame.from_batch(batch, out, FrameTracks.empty(0.0, 5), sample=1)


@pytest.mark.parametrize("device", ["meta"] + (["cuda"] if torch.cuda.is_available() else []))
def test_assembled_trajectories_follow_the_banks_device(device):
    bank = MemoryBank(2, max_gap_s=0.5)
    assert bank.device == torch.device("cpu")
    recs = FrameTracks(0.0, [1], [True], [0], [0.9], np.zeros((1, 7)), [[0, 0]], [True], np.zeros((1, 5, 2)),
                       np.zeros((1, 5)), np.zeros((1, 5)))
    bank.push(frame(0.0, 0, device=device, tracks=recs))
    assert bank.device.type == device
    traj = assemble_trajectories(bank, TrackingConfig(), 2)
    assert traj.num_trajectories == 1 and traj.ref_index.device.type == device
    assert bank.history_radar().point_frame.device.type == device


def test_bank_assembly_and_crop_read_each_steps_own_frame_through_the_ring():
    """A car tracked over 6 frames in a 3-frame bank: every valid step's F_G / F_L crop holds its frame's value."""
    grid = BEVGrid((0.0, -3.2, -3.0, 6.4, 3.2, 2.0), (0.32, 0.32))  # F_G 20 x 20
    tcfg = TrackingConfig()
    tracker, bank = Tracker(tcfg, grid), MemoryBank(3, max_gap_s=0.5)
    for k in range(6):
        t = 0.1 * k
        dets = TrackerDetections(np.array([[2.05 + 0.3 * k, 0.1, 0.0, 1.0, 1.0, 1.5, 0.0]]), [0.9], [0])
        rec = FrameTracks.from_tracker_output(tracker.step(dets, t))
        bank.push(frame(t, k + 1, fg=(2, 20, 20), tracks=rec))
        traj = assemble_trajectories(bank, tcfg, 3)
        crops = crop_trajectories(traj, bank.global_maps(), bank.local_maps(), crop_expansion=1)
        held = min(k + 1, 3)
        assert traj.ref_valid.tolist() == [[False] * (3 - held) + [True] * held]
        want = [float(v) for v in range(k + 2 - held, k + 2)]  # values of the held frames, oldest first
        assert crops.ref_global[0, 3 - held:, 0].tolist() == want
        assert crops.ref_window[0, 3 - held:].flatten(1).min(1).values.tolist() == want
        # (x - 0) / 0.32 for x = 2.05 + 0.3 k: 6.41, 7.34, 8.28, 9.22, 10.16, 11.09; row (0.1 + 3.2) / 0.32 = 10.31
        cols = [6, 7, 8, 9, 10, 11]
        assert traj.ref_index[0, 3 - held:].tolist() == [[10, c] for c in cols[k + 1 - held:k + 1]]


def test_kept_step_features_are_read_back_by_track_id_at_each_steps_frame():
    """Frame k keeps feature 10 * id + k for its tracks (given in any order); an assembled trajectory's valid step
    reads its own frame's row, invalid steps and steps before the history read zeros."""
    bank = MemoryBank(3, max_gap_s=0.5)
    kept = {0: [4, 2], 1: [2, 4, 7], 2: [9, 2, 7], 3: [7, 2]}  # the tracks each frame's stage 2 ran on
    for k, ids in kept.items():
        bank.push(frame(0.1 * k, k))
        feats = torch.tensor([[10.0 * i + k, -1.0] for i in ids])
        bank.keep_steps(torch.tensor(ids), feats)
        if k == 1:  # two frames held, n = 3: step 0 is before the history
            got = bank.steps_of(torch.tensor([2, 4]), torch.tensor([[True, True, True], [True, False, True]]))
            assert got[:, :, 0].tolist() == [[0.0, 20.0, 21.0], [0.0, 0.0, 41.0]]
            assert got[0, 1:, 1].tolist() == [-1.0, -1.0] and got[0, 0, 1] == 0
    got = bank.steps_of(torch.tensor([2, 7]), torch.tensor([[True, True, True], [True, False, True]]))
    assert got[:, :, 0].tolist() == [[21.0, 22.0, 23.0], [71.0, 0.0, 73.0]]
    # a valid step whose track its frame did not keep is refused, naming the frame and the track
    with pytest.raises(ValueError, match=r"0\.1.* s kept no step feature of track 9"):
        bank.steps_of(torch.tensor([9]), torch.tensor([[True, True, True]]))
    with pytest.raises(ValueError, match="twice"):
        bank.keep_steps(torch.tensor([3, 3]), torch.zeros(2, 2))
    # a held frame without kept features: None (the caller computes every step itself)
    bank.push(frame(0.4, 4))
    assert bank.steps_of(torch.tensor([2]), torch.tensor([[True, True, True]])) is None
    bank.reset()
    bank.push(frame(0.5, 5))
    bank.keep_steps(torch.zeros(0, dtype=torch.long), torch.zeros(0, 2))
    assert bank.steps_of(torch.zeros(0, dtype=torch.long), torch.zeros(0, 3, dtype=torch.bool)).shape == (0, 3, 2)
