"""The stage-2 cache: the cells it stores (hand cases), what it holds against an independent stage-1 run, and stage-2
training samples equal to what streaming computes (DESIGN §1: no re-extraction, one assembly path)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from m3det.data.registry import open_dataset
from m3det.engine.cache import Stage2Cache, build_cache, frame_cells, shard_clips
from m3det.engine.restore import restore_model
from m3det.engine.stage2_data import CellTable, Stage2Dataset, collate_stage2
from m3det.engine.stream import tracker_detections
from m3det.errors import ConfigError, DataError
from m3det.geometry.bev import fg_grid
from m3det.tracking.assemble import assemble_trajectories
from m3det.tracking.ego_motion import WorldFrame
from m3det.tracking.records import FrameTracks
from m3det.tracking.tracker import Tracker

from stage2_setup import make_world, restore_stage2, stage2_cfg

CPU = torch.device("cpu")


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return make_world(tmp_path_factory.getbasetemp() / "stage2")


@pytest.fixture(scope="module")
def caches(world, tmp_path_factory):
    """The train split cached with and without full maps: ``{full_maps: (Stage2Cache, cfg, ds)}``."""
    out = {}
    root = tmp_path_factory.mktemp("caches")
    for full in (True, False):
        cfg = stage2_cfg(f"cache.full_maps={str(full).lower()}")
        stage1 = restore_model(cfg, world.stage1, CPU).model
        ds = open_dataset(world.data, cfg, load_images=True)
        build_cache(stage1, ds, ds.frame_ids("train"), cfg, root / str(full), CPU, progress=False, split="train")
        out[full] = (Stage2Cache(root / str(full)), cfg, ds)
    return out


# ------------------------------------------------------------------------------------------ hand cases
def test_frame_cells_are_the_in_grid_references_and_candidates_once_each():
    # Track 0: reference (3, 4) with candidates (3, 4) (its own cell), (5, 6) and a padded slot holding junk;
    # track 1: reference outside the grid, one candidate (2, 2) inside and one (9, -1) outside;
    # track 2: reference (1, 7), no candidate.
    tracks = FrameTracks(
        time=0.0, track_ids=[10, 11, 12], matched=[True, False, True], misses=[0, 1, 0], scores=[0.9, 0.5, 0.4],
        boxes_ego=np.zeros((3, 7)), ref_index=[[3, 4], [-1, 0], [1, 7]], ref_in_grid=[True, False, True],
        cand_index=[[[3, 4], [5, 6], [8, 8]], [[2, 2], [9, -1], [0, 0]], [[0, 0], [0, 0], [0, 0]]],
        cand_mask=[[True, True, False], [True, True, False], [False, False, False]],
        cand_in_grid=[[True, True, False], [True, False, False], [False, False, False]])
    glob, win = frame_cells(tracks)
    assert glob.tolist() == [[1, 7], [2, 2], [3, 4], [5, 6]]
    assert win.tolist() == [[1, 7], [3, 4]]
    empty = frame_cells(FrameTracks.empty(0.0, 5))
    assert empty[0].shape == (0, 2) and empty[1].shape == (0, 2)


def test_cell_table_finds_stored_cells_reads_zeros_elsewhere_and_refuses_a_needed_gap():
    # slot 2 stores (0, 1) -> 5 and (3, 3) -> 7; slot 0 stores (0, 1) -> 11. Grid 4 x 4.
    table = CellTable.build([torch.tensor([[3, 3], [0, 1]]), torch.tensor([[0, 1]])],
                            [torch.tensor([[7.0], [5.0]]), torch.tensor([[11.0]])], [2, 0], (4, 4))
    slot = torch.tensor([2, 0, 2, 1, 2])
    index = torch.tensor([[0, 1], [0, 1], [3, 3], [0, 1], [-1, -1]])
    out = table.lookup(slot, index, torch.tensor([True, True, True, False, False]), "F_G vector")
    assert out[:, 0].tolist() == [5.0, 11.0, 7.0, 0.0, 0.0]
    with pytest.raises(ValueError, match="rebuild"):
        table.lookup(slot, index, torch.ones(5, dtype=torch.bool), "F_G vector")  # slot 1 holds nothing


def test_shard_clips_keeps_clips_whole_and_balances_frames():
    clips = [("a", list("12345")), ("b", list("678")), ("c", list("9AB")), ("d", list("CD"))]
    # largest first onto the least-loaded rank: a -> 0 (5, 0); b -> 1 (5, 3); c -> 1 (5, 6); d -> 0 (7, 6)
    assert shard_clips(clips, 2) == [[clips[0], clips[3]], [clips[1], clips[2]]]
    assert shard_clips(clips, 1) == [clips]


# -------------------------------------------------------------------------------------- what it holds
def test_the_cache_holds_the_records_and_crops_of_an_independent_stage1_and_tracker_run(world, caches):
    cache, cfg, ds = caches[True]
    clip = ds.clips()[0]
    assert cache.frame_ids == clip.frame_ids == ds.frame_ids("train")
    m = json.loads((cache.root / "manifest.json").read_text())
    assert [e["position"] for e in m["frames"]] == list(range(len(clip.frame_ids)))
    assert {e["segment"] for e in m["frames"]} == {f"{clip.name}#0"}

    from m3det.data.pipeline import Pipeline, collate

    stage1 = restore_model(cfg, world.stage1, CPU).model
    pipe = Pipeline(cfg, train=False)
    tracker, world_frame = Tracker(cfg.tracking, fg_grid(cfg)), WorldFrame(cfg.tracking.world_frame, cfg.tracking)
    K = cfg.model.stage2.crop_expansion
    candidates = 0
    for fid in clip.frame_ids:
        frame = ds.read(fid)
        with torch.no_grad():
            out = stage1(collate([pipe(frame.replace(labels=None))]), decode=True)
        want = FrameTracks.from_tracker_output(tracker.step(tracker_detections(out.detections), frame.time,
                                                            world_frame.pose(frame)))
        got = cache.load(fid)
        for k, v in want.to_arrays().items():
            assert np.array_equal(getattr(got.tracks, k), v), (fid, k)
        assert torch.equal(got.detections.boxes, out.detections.boxes)
        fg, fl = out.global_bev[0], out.local_bev[0]
        assert torch.equal(got.global_bev, fg)
        # every stored cell holds F_G's column there, every window F_L's 2K x 2K block (zeros past the edge)
        for (r, c), v in zip(got.global_cells.tolist(), got.global_features):
            assert torch.equal(v, fg[:, r, c])
        padded = torch.nn.functional.pad(fl, (K, K, K, K))
        for (r, c), w in zip(got.window_cells.tolist(), got.windows):
            top, left = 2 * r + 1 - K + K, 2 * c + 1 - K + K  # window origin, shifted by the padding
            assert torch.equal(w, padded[:, top:top + 2 * K, left:left + 2 * K])
        refs = {tuple(c) for c in want.ref_index[want.ref_in_grid].tolist()}
        cands = {tuple(c) for c in want.cand_index[want.cand_mask & want.cand_in_grid].tolist()}
        assert {tuple(c) for c in got.window_cells.tolist()} == refs and len(got.window_cells) == len(refs)
        assert {tuple(c) for c in got.global_cells.tolist()} == refs | cands
        candidates += int((want.cand_mask & want.cand_in_grid).sum(1).clip(min=1).sum() - len(want))
        targets = pipe(frame)  # the eval pipeline's (un-augmented) targets
        assert torch.equal(got.gt_boxes, targets.gt_boxes) and torch.equal(got.gt_labels, targets.gt_labels)
        assert len(got.gt_boxes) > 0
    assert candidates > 0  # some tracks had more than one candidate


def test_float16_storage_reads_back_the_rounded_values(world, caches, tmp_path):
    cache32, _, ds = caches[True]
    cfg = stage2_cfg("cache.full_maps=true", "cache.dtype=float16")
    stage1 = restore_model(cfg, world.stage1, CPU).model
    fids = ds.frame_ids("train")[:3]
    build_cache(stage1, ds, fids, cfg, tmp_path / "half", CPU, progress=False)
    half = Stage2Cache(tmp_path / "half")
    for fid in fids:
        a, b = half.load(fid), cache32.load(fid)
        assert b.global_bev.dtype == torch.float32 and a.global_bev.dtype == torch.float32
        assert torch.equal(a.global_bev, b.global_bev.half().float())
        assert torch.equal(a.windows, b.windows.half().float())
        assert half.entries[fid]["bytes"] < cache32.entries[fid]["bytes"]


# ----------------------------------------------------------------------------- training == streaming
@pytest.mark.parametrize("full_maps", [True, False])
def test_training_samples_are_the_tensors_streaming_computes(world, caches, full_maps):
    cache, cfg, ds = caches[full_maps]
    model, _ = restore_stage2(world)
    data = Stage2Dataset(cache, ds.frame_ids("train"), cfg, ds)
    n = cfg.model.stage2.num_frames
    model.reset()
    singles = []
    for i, fid in enumerate(data.frame_ids):
        dets, _, _ = model.step_outputs(ds.read(fid))
        traj = assemble_trajectories(model.bank, cfg.tracking, n)
        crops = model.stage2.crop(traj, model.bank.global_maps(), model.bank.local_maps())
        batch = collate_stage2([data[i]]).batch
        assert (batch.current_global is None) == (not full_maps) and (batch.frames is None) == full_maps
        for k in ("history_slot", "ref_index", "ref_valid", "cand_index", "cand_valid", "time_offset",
                  "track_score", "current_index", "current_box", "track_id"):
            assert torch.equal(getattr(batch.traj, k), getattr(traj, k)), (fid, k)
        valid = traj.ref_valid
        assert torch.equal(batch.crops.ref_global[valid], crops.ref_global[valid])
        assert torch.equal(batch.crops.ref_window[valid], crops.ref_window[valid])
        cv = traj.cand_valid & valid[..., None]
        assert torch.equal(batch.crops.cand_global[cv], crops.cand_global[cv])
        with torch.no_grad():
            got = model.stage2.detect(model(batch))
        assert torch.equal(got.boxes, dets.boxes) and torch.equal(got.scores, dets.scores), fid
        assert torch.equal(got.labels, dets.labels)
        singles.append(got)
    # batched: each sample keeps its own history (batch_index, slot offsets of the radar points)
    batch = collate_stage2([data[i] for i in (2, 7, 11)]).batch
    with torch.no_grad():
        got = model.stage2.detect(model(batch))
    for b, i in enumerate((2, 7, 11)):
        torch.testing.assert_close(got.for_sample(b).scores, singles[i].scores)


# ------------------------------------------------------------------------------------------- refusals
def test_the_cache_refuses_what_it_does_not_hold(world, caches, tmp_path):
    cache, cfg, ds = caches[True]
    with pytest.raises(ConfigError, match="tracking.max_candidates"):
        cache.check_compatible(stage2_cfg("tracking.max_candidates=3"))
    with pytest.raises(ConfigError, match="model.head.nms_threshold"):
        cache.check_compatible(stage2_cfg("model.head.nms_threshold=0.2"))
    with pytest.raises(ConfigError, match="crop_expansion"):
        cache.check_compatible(stage2_cfg("model.stage2.crop_expansion=2"))
    cache.check_compatible(stage2_cfg("model.stage2.num_frames=2", "model.stage2.use_goa=false",
                                      "data.on_error=skip"))  # stage-2 ablations share a cache
    cache.check_compatible(stage2_cfg("tracking.continuation.enabled=true", "tracking.continuation.min_hits=1"))
    cache.check_compatible(stage2_cfg("tracking.rescoring.enabled=true", "tracking.rescoring.weight=0.9"))
    # ... and track continuation and rescoring, which only change the output, change nothing the cache holds
    with pytest.raises(DataError, match="not in the cache"):
        Stage2Dataset(cache, ds.frame_ids("val"), cfg, ds)
    with pytest.raises(ConfigError, match="already holds a stage-2 cache"):
        build_cache(restore_model(cfg, world.stage1, CPU).model, ds, ds.frame_ids("train")[:1], cfg, cache.root,
                    CPU, progress=False)
    with pytest.raises(DataError, match="no manifest.json"):
        Stage2Cache(tmp_path)
    broken = tmp_path / "broken"
    build_cache(restore_model(cfg, world.stage1, CPU).model, ds, ds.frame_ids("train")[:2], cfg, broken, CPU,
                progress=False)
    fid = ds.frame_ids("train")[1]
    path = broken / "frames" / f"{fid}.pt"
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(DataError, match="unreadable cache frame"):
        Stage2Cache(broken).load(fid)


def test_cache_camera_dropout_caches_the_chosen_frames_as_seen_with_a_black_image(world, caches, tmp_path):
    """``cache.camera_dropout``: the frames its hash picks are cached as stage 1 sees them with an all-black image
    (F_G equal to stage 1 on that input), the others as without the setting; training then validates without it."""
    from m3det.data.pipeline import Pipeline, camera_dropped, collate

    plain, _, ds = caches[True]
    cfg = stage2_cfg("cache.full_maps=true", "cache.camera_dropout=0.5", "cache.camera_dropout_seed=3")
    stage1 = restore_model(cfg, world.stage1, CPU).model
    build_cache(stage1, ds, ds.frame_ids("train"), cfg, tmp_path / "drop", CPU, progress=False, split="train")
    dropped = Stage2Cache(tmp_path / "drop")
    pipe = Pipeline(cfg, train=False)
    picked = 0
    for fid in ds.frame_ids("train"):
        frame = ds.read(fid)
        got = dropped.load(fid).global_bev
        if camera_dropped(frame, 0.5, 3):
            picked += 1
            black = frame.replace(image=np.zeros_like(frame.image), labels=None)
            with torch.no_grad():
                want = stage1(collate([pipe(black)]), decode=False).global_bev[0]
            assert torch.equal(got, want), fid
            assert not torch.equal(got, plain.load(fid).global_bev)
        else:
            assert torch.equal(got, plain.load(fid).global_bev), fid
    assert 0 < picked < len(ds.frame_ids("train"))
    dropped.check_compatible(stage2_cfg("cache.full_maps=true"))  # a training config without the setting fits
    both = stage2_cfg("cache.camera_dropout=0.5", "data.camera_dropout=0.2")  # valid: an evaluation may use data.*
    with pytest.raises(ConfigError, match="both set"):
        build_cache(stage1, ds, ds.frame_ids("train"), both, tmp_path / "both", CPU, progress=False, split="train")
    assert not (tmp_path / "both").exists()


def test_cache_point_dropout_caches_each_frame_with_a_seeded_share_of_its_points(world, caches, tmp_path):
    """``cache.point_dropout``: every cached frame holds the points its seeded draw keeps (about 1 - p of them, the
    same on a rebuild), and stage 1 saw exactly those (the records differ from the plain cache's)."""
    from m3det.data.pipeline import Pipeline
    from m3det.engine.cache import drop_points

    plain, _, ds = caches[True]
    pipe = Pipeline(stage2_cfg(), train=False)
    cfg = stage2_cfg("cache.full_maps=true", "cache.point_dropout=0.4")
    stage1 = restore_model(cfg, world.stage1, CPU).model
    for name in ("a", "b"):
        build_cache(stage1, ds, ds.frame_ids("train"), cfg, tmp_path / name, CPU, progress=False, split="train")
    a, b = Stage2Cache(tmp_path / "a"), Stage2Cache(tmp_path / "b")
    kept = total = 0
    for fid in ds.frame_ids("train"):
        got, full = a.load(fid), plain.load(fid)
        assert torch.equal(got.points, b.load(fid).points) and torch.equal(got.global_bev, b.load(fid).global_bev)
        # the points the pipeline makes of the frame with the dropped points removed (FoV and range filters after)
        assert torch.equal(got.points, pipe(drop_points(ds.read(fid), cfg.cache)).points)
        kept += len(got.points)
        total += len(full.points)
        assert not torch.equal(got.global_bev, full.global_bev)
    assert 0.5 < kept / total < 0.7  # p = 0.4
    first = ds.read(ds.frame_ids("train")[0])
    assert drop_points(first, stage2_cfg().cache) is first  # p = 0: the frame itself


def test_cache_object_radar_dropout_hides_whole_objects_for_runs_of_frames(caches):
    """``cache.object_radar_dropout``: about that share of the labelled object-frames are hidden; an object's status
    changes only between runs of L frames (every change of one track at the same frame index mod L); the cached
    frame loses exactly the points inside the hidden boxes (grown by the margin) and keeps every other point."""
    from shapely.geometry import Point, Polygon

    from m3det.data.synthetic.stats import points_in_boxes
    from m3det.engine.cache import drop_points, hidden_objects, read_cache_frame
    from m3det.geometry.boxes import bev_corners
    from m3det.structures import Boxes3D

    _, _, ds = caches[True]
    L, margin = 3, 0.3
    cfg = stage2_cfg("cache.object_radar_dropout=0.5", f"cache.object_radar_dropout_frames={L}",
                     f"cache.object_radar_dropout_margin={margin}")
    status: dict[tuple[str, int], list[tuple[int, bool]]] = {}
    hidden_with_points = 0
    for fid in ds.frame_ids("train"):
        frame = ds.read(fid)
        hidden = hidden_objects(frame, cfg.cache)
        assert (frame.labels.track_ids >= 0).all()  # the synthetic labels carry track ids
        for k, h in zip(frame.labels.track_ids.tolist(), hidden.tolist()):
            status.setdefault((frame.clip, k), []).append((frame.index, h))
        out = read_cache_frame(ds, fid, cfg)
        assert np.array_equal(out.points, drop_points(frame, cfg.cache).points)  # what stage 1 and the cache see
        boxes = frame.labels.boxes[hidden]
        before = points_in_boxes(frame.points[:, :3], boxes, margin)
        hidden_with_points += int((before > 0).sum())
        assert (points_in_boxes(out.points[:, :3], boxes, margin) == 0).all()
        # the points removed, counted independently: shapely's polygon of each grown BEV box and the z slab
        grown = boxes + np.array([0, 0, 0, 2 * margin, 2 * margin, 2 * margin, 0])
        polys = [Polygon(c) for c in bev_corners(grown)]
        inside_any = sum(any(pg.buffer(1e-9).covers(Point(x, y)) and abs(z - b[2]) <= b[5] / 2 + 1e-9
                             for pg, b in zip(polys, grown)) for x, y, z in frame.points[:, :3])
        assert len(frame.points) - len(out.points) == inside_any
    flags = [h for seq in status.values() for _, h in seq]
    assert 0.25 < np.mean(flags) < 0.75 and hidden_with_points > 0
    interior = 0
    for seq in status.values():
        starts = [j for (i, a), (j, b) in zip(seq, seq[1:]) if j == i + 1 and a != b]  # first frame of a new status
        assert len({j % L for j in starts}) <= 1, seq
        for a, b in zip(starts, starts[1:]):  # a run between two changes lasts a whole number of runs of L frames
            assert (b - a) % L == 0, seq
            interior += 1
    assert interior > 0
    first = ds.read(ds.frame_ids("train")[0])
    assert not hidden_objects(first, stage2_cfg().cache).any()  # off by default
    # objects' runs are drawn independently: 30 objects over 200 runs, mean |correlation| near 0 (a raw CRC32 of
    # the keys gives about 0.7 at p = 0.5)
    many = Boxes3D(np.zeros((30, 7)), np.array(["Car"] * 30, dtype=object), track_ids=np.arange(30))
    flags = np.array([hidden_objects(first.replace(labels=many, index=r * L), cfg.cache) for r in range(200)], float)
    corr = np.corrcoef(flags.T)[np.triu_indices(30, 1)]
    assert np.abs(corr).mean() < 0.15 and 0.4 < flags.mean() < 0.6
    # labels without track ids: all hidden together, frame by frame
    anon = Boxes3D(np.zeros((5, 7)), np.array(["Car"] * 5, dtype=object))
    together = np.array([hidden_objects(first.replace(labels=anon, index=i), cfg.cache) for i in range(60)])
    assert (together.all(axis=1) | ~together.any(axis=1)).all() and 0 < together[:, 0].sum() < 60
    assert len(drop_points(first.replace(points=first.points[:0]), cfg.cache).points) == 0  # no points: none kept


def test_without_full_maps_training_recomputes_the_current_frame_as_the_cache_saw_it(world, tmp_path):
    """A cache without full maps: stage-2 training recomputes F_G,t from the frame, with the cache's camera and
    point dropouts (a black image where it was dropped, the cached points), not from the intact frame."""
    from m3det.data.pipeline import camera_dropped

    cfg = stage2_cfg("cache.full_maps=false", "cache.camera_dropout=0.5", "cache.point_dropout=0.3")
    stage1 = restore_model(cfg, world.stage1, CPU).model
    ds = open_dataset(world.data, cfg, load_images=True)
    build_cache(stage1, ds, ds.frame_ids("train"), cfg, tmp_path / "c", CPU, progress=False, split="train")
    cache = Stage2Cache(tmp_path / "c")
    data = Stage2Dataset(cache, cache.frame_ids, stage2_cfg("cache.full_maps=false"), ds)  # the run's config
    black = 0
    for i, fid in enumerate(cache.frame_ids):
        got = data.sample(i).frame_sample
        dropped = camera_dropped(ds.read(fid), 0.5, 0)
        black += dropped
        assert bool((got.image == got.image[..., :1, :1]).all()) == dropped, fid  # black: one value per channel
        assert torch.equal(got.points, cache.load(fid).points), fid
    assert 0 < black < len(cache.frame_ids)
