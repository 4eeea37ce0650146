"""``model.stage2.train_current_dropout``: hiding a trajectory's current frame zeroes F_G,t on its current box's
cells and its current crops, and nothing else; it acts in training only."""

from __future__ import annotations

from dataclasses import replace

import torch

from m3det.engine.stage2_data import hide_current_frame
from m3det.models.grid import BEVGrid
from m3det.structures import TrajectoryBatch, TrajectoryCrops

GRID = BEVGrid.from_range([0.0, 0.0, -3.0, 10.0, 10.0, 2.0], [1.0, 1.0])  # 10 x 10 cells of 1 m
BOXES = [[2.5, 2.5, 0.0, 1.0, 1.0, 1.0, 0.0],  # covers the centre of cell (row 2, col 2) only
         [4.0, 6.5, 0.0, 2.0, 1.0, 1.0, 0.0],  # cells (6, 3) and (6, 4)
         [8.5, 8.5, 0.0, 1.0, 1.0, 1.0, 0.0]]  # its current step is invalid: never hidden
CENTRES = [[2, 2], [6, 4], [8, 8]]


def inputs():
    R, n, M, C, C_l = 3, 2, 2, 4, 3
    z = torch.zeros
    valid = torch.tensor([[True, True], [True, True], [True, False]])
    traj = TrajectoryBatch(torch.tensor([0, 1, 1]), z(R, n, dtype=torch.long), z(R, n, 2, dtype=torch.long), valid,
                           z(R, n, M, 2, dtype=torch.long), z(R, n, M, dtype=torch.bool), z(R, n),
                           torch.tensor([0.9, 0.8, 0.7]), torch.tensor(CENTRES),
                           torch.tensor(BOXES, dtype=torch.float32)).check()
    g = torch.Generator().manual_seed(0)
    crops = TrajectoryCrops(torch.rand(R, n, C, generator=g) + 1, torch.rand(R, n, M, C, generator=g) + 1,
                            torch.rand(R, n, C_l, 4, 4, generator=g) + 1)
    current = torch.rand(2, C, 10, 10, generator=g) + 1  # no zeros of its own
    return current, traj, crops


def test_probability_one_hides_exactly_the_current_footprints_and_crops():
    current, traj, crops = inputs()
    traj = replace(traj, step_score=torch.full(traj.ref_valid.shape, 0.5))
    out, new_traj, new_crops, hidden = hide_current_frame(current, traj, crops, GRID, 1.0)
    assert hidden.tolist() == [True, True, False]
    zero = (out == 0).all(1)  # [B, H, W]
    assert torch.nonzero(zero).tolist() == [[0, 2, 2], [1, 6, 3], [1, 6, 4]]
    assert torch.equal(out[~zero[:, None].expand_as(out)], current[~zero[:, None].expand_as(out)])
    for name in ("ref_global", "cand_global", "ref_window"):
        old, new = getattr(crops, name), getattr(new_crops, name)
        assert (new[:2, -1] == 0).all() and torch.equal(new[:2, :-1], old[:2, :-1]) and torch.equal(new[2], old[2])
    # the hidden tracks' current step scores 0 (as a coasting track's nearly does); nothing else of them changes
    assert new_traj.step_score.tolist() == [[0.5, 0.0], [0.5, 0.0], [0.5, 0.5]]
    assert torch.equal(new_traj.ref_index, traj.ref_index) and torch.equal(new_traj.ref_valid, traj.ref_valid)
    assert (current > 0).all() and (crops.ref_global > 0).all()  # the inputs are not modified
    assert (traj.step_score == 0.5).all()


def test_probability_zero_changes_nothing():
    current, traj, crops = inputs()
    out, new_traj, new_crops, hidden = hide_current_frame(current, traj, crops, GRID, 0.0)
    assert not hidden.any() and out is current and new_traj is traj and new_crops is crops


def test_a_fraction_is_hidden_at_intermediate_probability():
    current, traj, crops = inputs()
    counts = [int(hide_current_frame(current, traj, crops, GRID, 0.5, torch.Generator().manual_seed(s))[3].sum())
              for s in range(200)]
    assert 0.8 < sum(counts) / 200 < 1.2  # two eligible trajectories at 0.5 each: 1 on average


def test_only_training_hides(monkeypatch):
    """M3Detector.forward applies it in train mode only (evaluation and streaming see every frame)."""
    from types import SimpleNamespace

    from m3det import config
    from m3det.engine.stream import M3Detector

    cfg = config.load("tiny", ["model.stage2.train_current_dropout=1.0"])
    model = M3Detector(cfg)
    seen = []
    monkeypatch.setattr(model.stage2, "forward",
                        lambda current, traj, crops, radar, **kw: seen.append((current, crops)))
    grid = model.stage2.fusion.grid
    C, n, M = model.stage1.spec.global_channels, cfg.model.stage2.num_frames, cfg.tracking.max_candidates
    x, y = grid.x0 + 5.5 * grid.dx, grid.y0 + 5.5 * grid.dy  # the centre of cell (5, 5)
    z = torch.zeros
    traj = TrajectoryBatch(z(1, dtype=torch.long), z(1, n, dtype=torch.long), z(1, n, 2, dtype=torch.long),
                           torch.ones(1, n, dtype=torch.bool), z(1, n, M, 2, dtype=torch.long),
                           z(1, n, M, dtype=torch.bool), z(1, n), torch.ones(1), torch.tensor([[5, 5]]),
                           torch.tensor([[x, y, 0.0, 0.5 * grid.dx, 0.5 * grid.dy, 1.0, 0.0]])).check()
    crops = TrajectoryCrops(torch.ones(1, n, C))
    batch = SimpleNamespace(current_global=torch.ones(1, C, *grid.shape), frames=None, traj=traj, crops=crops,
                            radar=None)
    model.eval()
    model(batch)
    model.train()
    model(batch)
    (cur_eval, crops_eval), (cur_train, crops_train) = seen
    assert cur_eval is batch.current_global and crops_eval is crops
    assert torch.nonzero((cur_train == 0).all(1)).tolist() == [[0, 5, 5]]
    assert (crops_train.ref_global[0, -1] == 0).all() and (crops_train.ref_global[0, :-1] == 1).all()


def test_train_head_false_leaves_the_head_out_of_the_optimizer():
    from m3det import config
    from m3det.engine.optim import build_optimizer
    from m3det.engine.stream import M3Detector

    for train_head in (True, False):
        cfg = config.load("tiny", [f"model.stage2.train_head={str(train_head).lower()}"])
        model = M3Detector(cfg)
        optimised = {id(p) for group in build_optimizer(model, cfg.training).param_groups for p in group["params"]}
        head = {id(p) for p in model.stage2.head.parameters()}
        fusion = {id(p) for p in model.stage2.fusion.parameters()}
        assert fusion <= optimised and not {id(p) for p in model.stage1.parameters()} & optimised
        assert (head <= optimised) if train_head else not head & optimised
