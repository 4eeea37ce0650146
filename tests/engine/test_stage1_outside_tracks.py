"""``model.stage2.stage1_outside_tracks``: with ``fusion_scope: tracks`` every anchor away from the fused cells keeps
stage 1's prediction, in training (where the loss then reaches the head through the fused cells alone) as in
streaming."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch

from m3det import config
from m3det.engine.stream import M3Detector
from m3det.errors import ConfigError
from m3det.structures import TrajectoryBatch, TrajectoryCrops

from stage2_setup import make_world, restore_stage2

pytestmark = pytest.mark.usefixtures("one_thread")

SWITCHES = ["model.stage2.fusion_scope=tracks", "model.stage2.stage1_outside_tracks=true"]


def shifted_head(model: M3Detector) -> None:
    """Make stage 2's head differ from stage 1's everywhere (a trained head does)."""
    with torch.no_grad():
        model.stage2.head.conv_cls.bias.add_(0.5)
        model.stage2.head.conv_box.bias.add_(0.1)


def one_track_batch(model: M3Detector, cfg, row: int, col: int):
    """One trajectory whose current box covers the centre of F_G cell (row, col) alone; random crops and F_G,t."""
    grid = model.stage2.fusion.grid
    C, C_l = model.stage1.spec.global_channels, model.stage1.spec.local_channels
    n, M, K = cfg.model.stage2.num_frames, cfg.tracking.max_candidates, cfg.model.stage2.crop_expansion
    x, y = grid.x0 + (col + 0.5) * grid.dx, grid.y0 + (row + 0.5) * grid.dy
    z = torch.zeros
    traj = TrajectoryBatch(z(1, dtype=torch.long), torch.arange(n)[None], torch.tensor([[row, col]]).repeat(1, n, 1),
                           torch.ones(1, n, dtype=torch.bool), torch.tensor([[row, col]]).repeat(1, n, M, 1),
                           torch.ones(1, n, M, dtype=torch.bool), -torch.arange(n - 1, -1, -1.0)[None] * 0.1,
                           torch.ones(1), torch.tensor([[row, col]]),
                           torch.tensor([[x, y, 0.0, 0.5 * grid.dx, 0.5 * grid.dy, 1.0, 0.0]])).check()
    g = torch.Generator().manual_seed(0)
    crops = TrajectoryCrops(torch.rand(1, n, C, generator=g), torch.rand(1, n, M, C, generator=g),
                            torch.rand(1, n, C_l, 2 * K, 2 * K, generator=g))
    current = torch.rand(1, C, *grid.shape, generator=g)
    return SimpleNamespace(current_global=current, frames=None, traj=traj, crops=crops, radar=None), grid.shape


def test_training_predictions_away_from_the_track_are_stage1s_and_take_no_gradient():
    cfg = config.load("tiny", [*SWITCHES, "model.stage2.radar_guidance=false",
                               "model.stage2.fusion_identity_init=false"])
    torch.manual_seed(0)
    model = M3Detector(cfg)
    shifted_head(model)
    model.train()
    row, col = 5, 7
    batch, (H, W) = one_track_batch(model, cfg, row, col)
    pred = model(batch)
    ref = model.stage1.head(batch.current_global)
    A = model.stage2.head.anchors_per_location
    near = torch.zeros(H, W, dtype=torch.bool)
    near[row - 1:row + 2, col - 1:col + 2] = True  # the fusion's 3x3 reach of the one written cell
    near = near.flatten()
    for name in ("cls_logits", "box_deltas", "dir_logits"):
        got, want = (getattr(p, name).view(H * W, A, -1) for p in (pred, ref))
        assert torch.equal(got[~near], want[~near])  # stage 1's, bit for bit
        assert not torch.equal(got[near], want[near])  # the shifted stage-2 head (and the fused features) there
    params = [p for p in model.stage2.parameters() if p.requires_grad]
    far = torch.autograd.grad(pred.cls_logits.view(H * W, -1)[~near].sum(), params, allow_unused=True,
                              retain_graph=True)
    assert all(g is None or not g.any() for g in far)
    close = torch.autograd.grad(pred.cls_logits.view(H * W, -1)[near].sum(), params, allow_unused=True)
    head = {id(p) for p in model.stage2.head.parameters()}
    assert any(g is not None and g.any() for p, g in zip(params, close) if id(p) in head)


def test_without_the_switch_the_trained_head_rescores_the_whole_map():
    cfg = config.load("tiny", ["model.stage2.fusion_scope=tracks", "model.stage2.radar_guidance=false"])
    torch.manual_seed(0)
    model = M3Detector(cfg)
    shifted_head(model)
    model.train()
    batch, (H, W) = one_track_batch(model, cfg, 5, 7)
    pred, ref = model(batch), model.stage1.head(batch.current_global)
    differs = (pred.cls_logits != ref.cls_logits).view(H * W, -1).any(1)
    assert differs.all()


def test_streaming_takes_stage1s_predictions_and_rescores_only_the_fused_cells(tmp_path_factory, monkeypatch):
    from m3det.data.registry import open_dataset

    world = make_world(tmp_path_factory.getbasetemp() / "stage2")
    model, cfg = restore_stage2(world, *SWITCHES)
    shifted_head(model)
    assert not model.shares_head()
    ds = open_dataset(world.data, cfg, load_images=True)
    frames = [ds.read(f) for f in ds.clips()[0].frame_ids]
    stage1_preds, calls = [], []
    handle = model.stage1.register_forward_hook(lambda mod, inputs, out: stage1_preds.append(out.predictions))
    real = model.stage2.head.at_cells
    A = model.stage2.head.anchors_per_location

    def at_cells(value, target, base, in_place=False):
        out = real(value, target, base, in_place)
        # the base is this frame's stage-1 output itself, and every anchor outside the fused cells keeps it
        assert base is stage1_preds[-1] and not in_place
        outside = torch.ones(base.cls_logits.shape[1] // A, dtype=torch.bool)
        outside[target] = False
        for name in ("cls_logits", "box_deltas", "dir_logits"):
            got, want = (getattr(p, name).view(-1, A, getattr(p, name).shape[-1]) for p in (out, base))
            assert torch.equal(got[outside], want[outside])
            if len(target):
                assert not torch.equal(got[~outside], want[~outside])  # the shifted stage-2 head there
        calls.append(len(target))
        return out

    monkeypatch.setattr(model.stage2.head, "at_cells", at_cells)
    model.reset()
    try:
        for f in frames:
            model.step(f)
    finally:
        handle.remove()
    assert len(calls) == len(frames) and any(q > 0 for q in calls)


def test_the_switch_needs_the_tracks_scope_and_is_not_exported(tmp_path):
    with pytest.raises(ConfigError, match="stage1_outside_tracks"):
        config.load("synthetic", ["model.stage2.stage1_outside_tracks=true", "model.stage2.fusion_scope=map"])
    from m3det.engine.export import Stage2Graph

    cfg = config.load("tiny", SWITCHES)
    with pytest.raises(ConfigError, match="stage1_outside_tracks: not exported"):
        Stage2Graph(M3Detector(cfg).stage2)
