"""Streaming stage 2 (M3Detector.step): stage 1 exactly once per frame, clip starts reset the bank and the tracker,
and streaming a clip gives the files ``m3det eval`` writes for it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from m3det.cli import main
from m3det.data.registry import open_dataset
from m3det.engine.evaluate import evaluate_split, to_frame_boxes, write_frame_detections
from m3det.engine.stages import get_stage
from m3det.engine.stream import starts_new_clip
from m3det.tracking.assemble import assemble_trajectories

from stage2_setup import make_world, restore_stage2


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return make_world(tmp_path_factory.getbasetemp() / "stage2")


@pytest.fixture(scope="module")
def model_cfg_ds(world):
    model, cfg = restore_stage2(world)
    return model, cfg, open_dataset(world.data, cfg, load_images=True)


def count_stage1_calls(model):
    calls: list[str] = []
    handle = model.stage1.register_forward_hook(lambda mod, inputs, out: calls.extend(m.frame_id for m in
                                                                                      inputs[0].meta))
    return calls, handle


def test_clip_rule_hand_cases():
    assert starts_new_clip(None, "a", 0.0, 0.5)
    assert not starts_new_clip(("a", 1.0), "a", 1.5, 0.5)  # exactly the gap: same clip
    assert starts_new_clip(("a", 1.0), "a", 1.51, 0.5)
    assert starts_new_clip(("a", 1.0), "a", 0.9, 0.5)  # back in time
    assert starts_new_clip(("a", 1.0), "b", 1.1, 0.5)  # another clip, no gap


def test_stage1_runs_exactly_once_per_frame_streaming_and_in_eval(model_cfg_ds, tmp_path):
    model, cfg, ds = model_cfg_ds
    clip = ds.clips()[0]
    n = cfg.model.stage2.num_frames
    calls, handle = count_stage1_calls(model)
    try:
        model.reset()
        longest = 0
        for fid in clip.frame_ids:
            model.step(ds.read(fid))
            traj = assemble_trajectories(model.bank, cfg.tracking, n)
            longest = max(longest, int(traj.ref_valid.sum(1).max()) if traj.num_trajectories else 0)
        assert calls == clip.frame_ids  # one call per frame, on that frame alone
        assert len(model.bank) == n and longest == n  # stage 2 did read n frames of history (from the bank)

        calls.clear()
        val = ds.frame_ids("val")
        report = evaluate_split(model, ds, val, cfg, torch.device("cpu"), tmp_path / "det", get_stage("stage2").predict,
                                progress=False)
        assert report.num_frames == len(val)
        assert sorted(calls) == sorted(val) and len(calls) == len(set(calls))
    finally:
        handle.remove()


def test_stage2_eval_checks_the_labels_before_streaming(world, model_cfg_ds, tmp_path):
    """A malformed label file stops a stage-2 evaluation before any frame is streamed (naming the file and line);
    under on_error: skip the frame is neither streamed nor scored, a frame without labels is streamed (history
    for the next ones) but not scored, and every other frame is scored."""
    import shutil

    from m3det.errors import DataError

    model, cfg, _ = model_cfg_ds
    data = tmp_path / "data"
    shutil.copytree(world.data, data)
    ds = open_dataset(data, cfg, load_images=True)
    val = ds.frame_ids("val")
    label_dir = data / "radar" / "training" / "label_2"
    bad = label_dir / f"{val[3]}.txt"
    bad.write_text(bad.read_text().splitlines()[0] + "\nCar 0.5 0 0 0 0 10 10 1.5 1.6 3.9 1 1.7 10 0\n")
    (label_dir / f"{val[5]}.txt").unlink()
    ds = open_dataset(data, cfg, load_images=True)
    predict = get_stage("stage2").predict
    calls, handle = count_stage1_calls(model)
    try:
        with pytest.raises(DataError, match=rf"{bad.name}:2: label field 2 is 0.5, not a non-negative integer"):
            evaluate_split(model, ds, val, cfg, torch.device("cpu"), tmp_path / "det", predict, progress=False)
        assert calls == []
        skip_cfg = cfg.model_copy(update={"data": cfg.data.model_copy(update={"on_error": "skip"})})
        report = evaluate_split(model, ds, val, skip_cfg, torch.device("cpu"), tmp_path / "det", predict,
                                progress=False)
        assert sorted(calls) == sorted(set(val) - {val[3]})
        assert report.num_frames == len(val) - 2 and set(report.skipped.counts) == {val[3], val[5]}
        assert f"{bad}:2: label field 2 is 0.5" in report.skipped.messages[val[3]]
        assert sorted(p.stem for p in (tmp_path / "det").glob("*.txt")) == sorted(set(val) - {val[3], val[5]})
    finally:
        handle.remove()


def test_a_new_clip_a_time_gap_or_a_step_back_resets_the_bank_and_the_tracker(model_cfg_ds):
    model, cfg, ds = model_cfg_ds
    a, b = ds.clips()[:2]
    model.reset()
    for fid in a.frame_ids[:4]:
        model.step(ds.read(fid))
    assert len(model.bank) == cfg.model.stage2.num_frames
    seen = max(int(r.track_ids.max()) for r in model.bank.records if len(r))

    def restarted(fid):
        nonlocal seen
        model.step(ds.read(fid))
        rec = model.bank.records[-1]
        fresh = len(model.bank) == 1 and len(model.clip_tracker.tracker) == len(rec) and bool(
            np.all(rec.track_ids > seen)) and bool(np.all(rec.matched))
        seen = max(seen, int(rec.track_ids.max()) if len(rec) else seen)
        return fresh

    assert restarted(b.frame_ids[0])  # another clip, 0.1 s... later in stream order
    model.step(ds.read(b.frame_ids[1]))
    assert len(model.bank) == 2
    assert restarted(b.frame_ids[8])  # 0.7 s after frame 1 of the same clip: over data.max_gap_s = 0.5
    assert restarted(b.frame_ids[3])  # back in time


def test_streaming_a_clip_gives_the_eval_files(world, model_cfg_ds, tmp_path):
    import json

    model, cfg, ds = model_cfg_ds
    val_dir = tmp_path / "eval"
    assert main(["eval", "--checkpoint", str(world.stage2), "--data", str(world.data), "--split", "val",
                 "--out", str(val_dir), "--no-progress", "--json", str(tmp_path / "e.json")]) == 0
    assert json.loads((tmp_path / "e.json").read_text())["track_output"] == {
        "continuation": cfg.tracking.continuation.enabled, "rescoring": False}  # which output steps ran
    assert main(["eval", "--checkpoint", str(world.stage2), "--data", str(world.data), "--split", "val",
                 "--no-progress", "--set", "tracking.rescoring.enabled=true", "--json", str(tmp_path / "r.json")]) == 0
    assert json.loads((tmp_path / "r.json").read_text())["track_output"]["rescoring"] is True
    (clip,) = [c for c in ds.clips() if c.frame_ids[0] in ds.frame_ids("val")]
    model.reset()
    preds = {}
    for fid in clip.frame_ids:
        frame = ds.read(fid)
        dets = model.step(frame).above(cfg.model.head.score_threshold)
        preds[fid] = (to_frame_boxes(dets, torch.eye(4), cfg.data.classes), frame.calib)
    kept = write_frame_detections(tmp_path / "stream", preds, cfg)
    assert sum(kept.values()) > 0
    for fid in clip.frame_ids:
        assert (tmp_path / "stream" / f"{fid}.txt").read_text() == (val_dir / f"{fid}.txt").read_text(), fid


def test_the_history_changes_the_detections(model_cfg_ds):
    """Streamed detections differ from those of each frame alone (so the equalities above are not vacuous)."""
    model, cfg, ds = model_cfg_ds
    clip = ds.clips()[0]
    model.reset()
    streamed = [model.step(ds.read(f)) for f in clip.frame_ids]
    alone = []
    for f in clip.frame_ids:
        model.reset()
        alone.append(model.step(ds.read(f)))
    assert torch.equal(streamed[0].scores, alone[0].scores)  # the first frame has no history either way
    assert any(s.scores.shape != a.scores.shape or not torch.equal(s.scores, a.scores)
               for s, a in zip(streamed[1:], alone[1:]))


def test_stage1_stays_frozen_in_train_mode(model_cfg_ds):
    model, _, _ = model_cfg_ds
    model.train()
    try:
        assert model.stage2.training and not model.stage1.training
        assert not any(m.training for m in model.stage1.modules())
        assert not any(p.requires_grad for p in model.stage1.parameters())
        assert all(p.requires_grad for p in model.stage2.parameters())
    finally:
        model.eval()


def test_bench_speed_decodes_stage1_alone_at_its_output_threshold(model_cfg_ds):
    """``bench speed``'s stage-1-alone time decodes down to ``score_threshold`` (a single-frame detector's output),
    the streaming step down to the tracker's lower threshold, and the naive re-run decodes nothing (the history's
    detections are the tracker's already): each path pays only for what it needs."""
    from m3det.engine.bench_speed import measure_speed

    model, cfg, ds = model_cfg_ds
    frames = [ds.read(f) for f in ds.clips()[0].frame_ids[:4]]
    head = model.stage1.head
    thresholds: list = []
    real = head.detect
    head.detect = lambda pred, score_threshold=None: thresholds.append(score_threshold) or real(pred, score_threshold)
    calls, handle = count_stage1_calls(model)
    try:
        res = measure_speed(model, frames, cfg, torch.device("cpu"), warmup=1, progress=False)
    finally:
        del head.detect
        handle.remove()
    assert thresholds == [cfg.model.head.score_threshold, None] * len(frames)
    n = cfg.model.stage2.num_frames
    naive = sum(min(i, n - 1) for i in range(len(frames)))  # history frames re-run by the naive path
    assert len(calls) == 2 * len(frames) + naive
    assert res.frames == len(frames) - 1 and res.overhead_ratio == pytest.approx(res.stage2_ms / res.stage1_ms, rel=1e-2)


def test_bench_speed_with_a_checkpoint_uses_its_embedded_config(world, tmp_path):
    """Without --config, ``bench speed --checkpoint`` runs the checkpoint's own config (here the tiny preset with
    the test overrides), not the synthetic preset: the tracker and sizes it was trained with."""
    import json

    out = tmp_path / "speed.json"
    assert main(["bench", "speed", "--checkpoint", str(world.stage2), "--data", str(world.data), "--frames", "2",
                 "--warmup", "1", "--no-progress", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["preset"] == "tiny" and res["weights"] == "checkpoint" and res["frames"] == 2
    # the step's parts, each timed (no figure asserted: timings are measured, not tested)
    assert list(res["parts_ms"]) == ["pipeline", "stage 1", "stage-1 NMS (tracker threshold)", "tracker",
                                     "memory bank", "trajectories and crops", "stage 2", "stage-2 detection"]
    assert all(v > 0 for v in res["parts_ms"].values())


def test_tracks_scope_with_the_frozen_head_reruns_the_head_only_near_the_tracks(world, monkeypatch):
    """``fusion_scope: tracks`` and stage 1's head: streaming re-runs the head on the touched cells and takes
    stage 1's predictions elsewhere; the detections equal those of the head over the whole fused map."""
    model, cfg = restore_stage2(world, "model.stage2.fusion_scope=tracks", "model.stage2.train_head=false")
    ds = open_dataset(world.data, cfg, load_images=True)
    assert model.shares_head()
    frames = [ds.read(f) for f in ds.clips()[0].frame_ids]
    calls = []
    real = model.stage2.head.at_cells
    monkeypatch.setattr(model.stage2.head, "at_cells",
                        lambda *a, **k: calls.append(k.get("in_place", False)) or real(*a, **k))
    model.reset()
    fast = [model.step(f) for f in frames]
    assert calls == [False] * len(frames)  # the sparse head path over stage 1's predictions ran at every step
    monkeypatch.setattr(type(model), "shares_head", lambda self: False)
    maps = []
    real_map = model.stage2.head.detect_map
    monkeypatch.setattr(model.stage2.head, "detect_map", lambda *a, **k: maps.append(1) or real_map(*a, **k))
    model.reset()
    full = [model.step(f) for f in frames]
    # without stage 1's predictions: the head's classes over F_G,t and the fused cells, boxes where they pass (or,
    # where most anchors pass, as this tiny model's may, the head over F_G,t with the fused cells in place)
    assert calls[:len(frames)] == [False] * len(frames) and all(calls[len(frames):])
    assert len(maps) == len(frames)
    for a, b in zip(fast, full):
        assert a.boxes.shape == b.boxes.shape
        torch.testing.assert_close(a.scores, b.scores, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(a.boxes, b.boxes, rtol=1e-5, atol=1e-5)
    model.reset()
    alone = [model.stage1(collate_one(model, cfg, f)).detections.above(cfg.model.head.score_threshold)
             for f in frames]
    assert any(a.scores.shape != s.scores.shape or not torch.equal(a.scores, s.scores) for a, s in zip(fast, alone))
    # a head that differs from stage 1's is never mixed with stage 1's predictions
    with torch.no_grad():
        model.stage2.head.conv_cls.bias.add_(0.01)
    monkeypatch.undo()
    assert not model.shares_head()


def collate_one(model, cfg, frame):
    from m3det.data.pipeline import Pipeline, collate

    return collate([Pipeline(cfg, train=False)(frame.replace(labels=None))])


def test_streaming_keeps_each_frames_radar_pillar_map(model_cfg_ds):
    """The bank keeps the radar-aware encoder's pillar map of each frame (computed as the frame enters); stage 2's
    temporal features from the kept maps equal those from re-encoding the held frames' points."""
    model, cfg, ds = model_cfg_ds
    assert model.stage2.radar_encoder is not None
    model.reset()
    n = cfg.model.stage2.num_frames
    compared = 0
    for f in ds.clips()[0].frame_ids:
        model.step(ds.read(f))
        bank = model.bank
        traj = assemble_trajectories(bank, cfg.tracking, n)
        crops = model.stage2.crop(traj, bank.global_maps(), bank.local_maps())
        with torch.no_grad():
            kept = model.stage2.temporal_features(traj, crops, pillar_map=bank.radar_maps())
            again = model.stage2.temporal_features(traj, crops, radar=bank.history_radar())
        for a, b in zip(kept, again):
            torch.testing.assert_close(a, b)
        compared += traj.num_trajectories
    assert compared > 0


def test_streaming_reads_earlier_steps_from_the_bank_and_equals_computing_every_step(model_cfg_ds, monkeypatch):
    """Each frame's stage 2 runs the branches on the current step alone and reads the earlier steps from the bank
    (kept by their own frames); the detections equal those of computing every step from the history crops, and
    the bank's kept rows equal the per-step features of the whole trajectories."""
    from m3det.tracking.memory_bank import MemoryBank

    model, cfg, ds = model_cfg_ds
    clip = ds.clips()[0]
    n = cfg.model.stage2.num_frames
    steps_seen = []  # the step count of every per-step branch call while streaming
    run_steps = model.stage2.step_features
    monkeypatch.setattr(model.stage2, "step_features",
                        lambda traj, *a, **k: steps_seen.append(traj.num_steps) or run_steps(traj, *a, **k))
    model.reset()
    kept, history_steps = [], 0
    for f in clip.frame_ids:
        steps_seen.clear()
        kept.append(model.step(ds.read(f)))
        assert steps_seen == [1], steps_seen  # the current step only
        bank = model.bank
        traj = assemble_trajectories(bank, cfg.tracking, n)
        crops = model.stage2.crop(traj, bank.global_maps(), bank.local_maps())
        with torch.no_grad():
            full = model.stage2.step_features(traj, crops, pillar_map=bank.radar_maps())
        torch.testing.assert_close(bank.steps_of(traj.track_id, traj.ref_valid), full, rtol=1e-6, atol=1e-6)
        history_steps += int(traj.ref_valid[:, :-1].sum())
    assert history_steps > 0  # earlier steps were read back, not only current ones
    monkeypatch.setattr(MemoryBank, "steps_of", lambda self, ids, valid: None)  # every step from its crops
    model.reset()
    again = [model.step(ds.read(f)) for f in clip.frame_ids]
    for a, b in zip(kept, again):
        assert a.scores.shape == b.scores.shape
        torch.testing.assert_close(a.boxes, b.boxes, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(a.scores, b.scores, rtol=1e-5, atol=1e-6)


def test_control_c_streams_stage2_on_the_shuffled_history(world, monkeypatch):
    """Control (c) in streaming: each frame's stage 2 runs on the shuffled trajectories and their crops (every
    step from the crops; nothing is read back from the bank), shuffled by the frame's own seeded generator."""
    from m3det.engine.stage2_data import shuffle_generator, shuffle_history
    from m3det.tracking.memory_bank import MemoryBank

    model, cfg = restore_stage2(world, "model.stage2.control_shuffle_history=true")
    ds = open_dataset(world.data, cfg, load_images=True)
    monkeypatch.setattr(MemoryBank, "steps_of", lambda *a: pytest.fail("control (c) read kept steps"))
    model.eval()
    model.reset()
    compared = shuffled = 0
    for fid in ds.clips()[0].frame_ids:
        frame = ds.read(fid)
        dets, batch, out = model.step_outputs(frame)
        bank = model.bank
        traj = assemble_trajectories(bank, cfg.tracking, cfg.model.stage2.num_frames)
        crops = model.stage2.crop(traj, bank.global_maps(), bank.local_maps())
        moved, crops = shuffle_history(traj, crops, shuffle_generator(cfg.training.seed, frame.frame_id))
        shuffled += int(not torch.equal(moved.ref_index, traj.ref_index))
        with torch.no_grad():
            want = model.stage2.detect(model.stage2(out.global_bev, moved, crops, pillar_map=bank.radar_maps()))
        assert torch.equal(dets.scores, want.scores) and torch.equal(dets.boxes, want.boxes)
        compared += traj.num_trajectories
    assert compared > 0 and shuffled > 0  # some frame's history really moved


def test_step_scores_reach_mstr_while_streaming(world, monkeypatch):
    """``model.stage2.step_score``: every streaming step hands each trajectory's per-step track scores (the bank's
    records: the tracker's scores, 0 at invalid steps) to both MSTRs' time encodings."""
    from m3det.engine.stream import M3Detector
    from stage2_setup import stage2_cfg

    cfg = stage2_cfg("model.stage2.step_score=true")
    torch.manual_seed(0)
    model = M3Detector(cfg).eval()
    ds = open_dataset(world.data, cfg, load_images=True)
    seen = []
    for mstr in (model.stage2.mstr_local, model.stage2.mstr_global):
        real = mstr.time.forward
        monkeypatch.setattr(mstr.time, "forward", lambda t, s=None, real=real: seen.append(s) or real(t, s))
    model.reset()
    for fid in ds.clips()[0].frame_ids[:4]:
        before = len(seen)
        model.step(ds.read(fid))
        traj = assemble_trajectories(model.bank, cfg.tracking, cfg.model.stage2.num_frames)
        assert traj.num_trajectories > 0 and len(seen) == before + 2  # both encodings ran on this frame's tracks
        got = seen[-1]
        assert got is not None and got.shape == traj.ref_valid.shape
        assert torch.equal(got, torch.where(traj.ref_valid, traj.step_score, 0.0))
    assert len(seen) == 8 and any(bool((s > 0).any()) for s in seen)


def streamed_side_by_side(off, on, ds):
    """Each frame of ``ds``'s first clip streamed through both models: ``(frame, off's detections, on's)``."""
    for model in (off, on):
        model.eval()
        model.reset()
    for fid in ds.clips()[0].frame_ids:
        frame = ds.read(fid)
        with torch.no_grad():
            yield frame, off.step(frame), on.step(frame)


@pytest.mark.parametrize("control_c", [False, True])
def test_track_continuation_appends_the_coasting_tracks_it_picks(world, control_c):
    """``tracking.continuation``: each streamed frame holds stage 2's detections as without it, then the coasting
    tracks that :func:`continuation` picks from the frame's tracker output above the output threshold; under
    control (c) each track judged by the past of the track the frame's seeded cycle gives it."""
    from m3det.engine.stage2_data import history_sources, shuffle_generator
    from m3det.tracking.continuation import continuation

    extra = ["model.stage2.control_shuffle_history=true"] if control_c else []
    off, _ = restore_stage2(world, *extra)
    cont = ["tracking.continuation.enabled=true", "tracking.continuation.min_hits=1",
            "tracking.continuation.min_track_score=0", "tracking.continuation.score_decay=1"]
    on, cfg = restore_stage2(world, *extra, *cont)
    ds = open_dataset(world.data, cfg, load_images=True)
    thr = cfg.model.head.score_threshold
    added = moved = judged_apart = 0
    for frame, d_off, d_on in streamed_side_by_side(off, on, ds):
        fid = frame.frame_id
        n = len(d_off)
        assert torch.equal(d_on.boxes[:n], d_off.boxes) and torch.equal(d_on.scores[:n], d_off.scores)
        out = on.clip_tracker.output
        history_of = None
        if control_c:  # the partner whose history stage 2 read: the same cycle over the frame's trajectories
            traj = assemble_trajectories(on.bank, cfg.tracking, cfg.model.stage2.num_frames)
            src = history_sources(traj, shuffle_generator(cfg.training.seed, fid))
            if src is not None:
                ids = out.track_ids.tolist()
                history_of = np.arange(len(ids))
                for r, k in enumerate(src.tolist()):
                    history_of[ids.index(int(traj.track_id[r]))] = ids.index(int(traj.track_id[k]))
                moved += int((history_of != np.arange(len(ids))).any())
        want = continuation(out, d_off.boxes.numpy(), d_off.labels.numpy(), cfg.tracking.continuation, history_of)
        keep = want.scores >= thr
        own = continuation(out, d_off.boxes.numpy(), d_off.labels.numpy(), cfg.tracking.continuation)
        judged_apart += int(own.rows.tolist() != want.rows.tolist() or not np.allclose(own.scores, want.scores))
        np.testing.assert_allclose(d_on.boxes[n:].numpy(), want.boxes[keep], rtol=1e-6, atol=1e-5)
        np.testing.assert_allclose(d_on.scores[n:].numpy(), want.scores[keep], rtol=1e-6)
        assert d_on.labels[n:].tolist() == want.labels[keep].tolist()
        added += int(keep.sum())
    assert added > 0  # some coasting track was continued, so the comparison above is not vacuous
    assert (moved > 0 and judged_apart > 0) if control_c else judged_apart == 0  # (c): another track's past


@pytest.mark.parametrize("control_c", [False, True])
def test_track_rescoring_blends_each_output_box_with_its_tracks_earlier_scores(world, control_c):
    """``tracking.rescoring``: each streamed frame holds the boxes it holds without it, rescored as
    ``(1 - w) * score + w * past``, where ``past`` is the mean of the earlier scores of the box's track, followed here
    by a tracker of the test's own over the unrescored output (per-track lists of scores); under control (c) each
    box takes the past of the box the frame's seeded cycle gives it."""
    from m3det.engine.stage2_data import history_cycle, shuffle_generator
    from m3det.engine.stream import tracker_detections
    from m3det.geometry.bev import fg_grid
    from m3det.tracking.rescoring import output_tracking
    from m3det.tracking.tracker import Tracker

    extra = ["model.stage2.control_shuffle_history=true"] if control_c else []
    cont = ["tracking.continuation.enabled=true", "tracking.continuation.min_hits=1",
            "tracking.continuation.min_track_score=0"]
    off, _ = restore_stage2(world, *extra, *cont)
    on, cfg = restore_stage2(world, *extra, *cont, "tracking.rescoring.enabled=true", "tracking.rescoring.weight=0.3")
    ds = open_dataset(world.data, cfg, load_images=True)
    tracker = Tracker(output_tracking(cfg.tracking), fg_grid(cfg))
    past: dict[int, list[float]] = {}
    with_past = moved = 0
    for frame, d_off, d_on in streamed_side_by_side(off, on, ds):
        fid = frame.frame_id
        assert torch.equal(d_on.boxes, d_off.boxes) and torch.equal(d_on.labels, d_off.labels)
        out = tracker.step(tracker_detections(d_off), frame.time, frame.pose)
        s = d_off.scores.double().numpy()
        mean = np.zeros(len(s))
        for r in np.flatnonzero(out.det_index >= 0):
            i, earlier = out.det_index[r], past.setdefault(int(out.track_ids[r]), [])
            mean[i] = np.mean(earlier) if earlier else 0.0
            with_past += bool(earlier)
            earlier.append(float(s[i]))
        if control_c and len(s) >= 2:
            src = history_cycle(torch.zeros(len(s), dtype=torch.int64),
                                shuffle_generator(cfg.training.seed, fid, "rescoring")).numpy()
            moved += int((src != np.arange(len(s))).any())
            mean = mean[src]
        np.testing.assert_allclose(d_on.scores.numpy(), 0.7 * s + 0.3 * mean, rtol=1e-5, atol=1e-6)
    assert with_past > 0  # some box had a past, so the comparison is not vacuous
    assert moved > 0 if control_c else moved == 0
    # the next clip restarts the output tracker: its first frame's boxes all start tracks (no past, any cycle)
    frame = ds.read(ds.clips()[1].frame_ids[0])
    with torch.no_grad():
        d_off, d_on = off.step(frame), on.step(frame)
    assert len(d_off) > 0
    np.testing.assert_allclose(d_on.scores.numpy(), 0.7 * d_off.scores.double().numpy(), rtol=1e-5, atol=1e-6)
