"""The composed stage 2: shapes, switches, the two history paths, masks, the start from stage 1, parameters."""

from dataclasses import replace

import pytest
import torch

from m3det import config
from m3det.errors import ConfigError
from m3det.models.baseline import build_detector
from m3det.models.m3.second_stage import SecondStage
from m3det.structures import HistoryRadar

B, S, N_STEPS, M = 2, 3, 3, 5


@pytest.fixture(scope="module")
def tiny():
    cfg = config.load("tiny")
    torch.manual_seed(0)
    return cfg, build_detector(cfg)


def inputs(cfg, spec, make_trajectories, seed=0, R=6):
    g = torch.Generator().manual_seed(seed)
    C, H, W = spec.global_shape
    C_l = spec.local_channels
    fg = torch.relu(torch.randn(B, S, C, H, W, generator=g))
    fl = torch.relu(torch.randn(B, S, C_l, 2 * H, 2 * W, generator=g))
    traj = make_trajectories(R=R, n=N_STEPS, M=M, B=B, S=S, grid_shape=(H, W), seed=seed)
    traj.current_box[:, 0] = torch.rand(R, generator=g) * 40 + 5
    traj.current_box[:, 1] = torch.rand(R, generator=g) * 40 - 20
    grid = spec.global_grid
    traj.current_index[:] = torch.stack(grid.cell_of(traj.current_box[:, 0], traj.current_box[:, 1]), 1)
    P = 400
    pts = torch.randn(P, len(cfg.data.used_features), generator=g)
    pts[:, 0] = torch.rand(P, generator=g) * 51.2
    pts[:, 1] = torch.rand(P, generator=g) * 51.2 - 25.6
    pts[:, 2] = torch.rand(P, generator=g) * 4 - 2.5
    radar = HistoryRadar(pts, torch.randint(0, B * S, (P,), generator=g), B, S, tuple(cfg.data.used_features))
    return fg, fl, traj, radar


def test_forward_shapes_and_head_from_stage1(tiny, make_trajectories):
    cfg, stage1 = tiny
    model = SecondStage.from_stage1(cfg, stage1)
    for k, v in stage1.head.state_dict().items():
        assert torch.equal(model.head.state_dict()[k], v)
    fg, fl, traj, radar = inputs(cfg, stage1.spec, make_trajectories)
    crops = model.crop(traj, fg, fl)
    s_l, s_g = model.temporal_features(traj, crops, radar)
    assert s_l.shape == s_g.shape == (6, stage1.spec.global_channels)
    pred = model(fg[:, -1], traj, crops, radar)
    assert pred.cls_logits.shape == (B, model.head.num_anchors, 3)
    assert pred.box_deltas.shape == (B, model.head.num_anchors, 7)
    dets = model.detect(pred)
    assert dets.bev_index.shape[1] == 2


@pytest.mark.parametrize("mode", ["train", "eval"])
def test_starts_from_stage1_detections(tiny, make_trajectories, mode):
    cfg, stage1 = tiny
    model = SecondStage.from_stage1(cfg, stage1).train(mode == "train")
    stage1.eval()
    fg, fl, traj, radar = inputs(cfg, stage1.spec, make_trajectories)
    pred = model(fg[:, -1], traj, model.crop(traj, fg, fl), radar)
    ref = stage1.head(fg[:, -1])  # the residual fusion starts at F_G,t itself, with batch statistics too
    if mode == "train":
        model.head.eval()       # the head's own BN layers (if any) read running statistics as stage 1's do
        pred = model(fg[:, -1], traj, model.crop(traj, fg, fl), radar)
    torch.testing.assert_close(pred.cls_logits, ref.cls_logits)
    torch.testing.assert_close(pred.box_deltas, ref.box_deltas)


def test_maps_and_cached_crops_give_identical_predictions(tiny, make_trajectories, make_loop_crops):
    cfg, stage1 = tiny
    model = SecondStage.from_stage1(cfg, stage1).eval()
    fg, fl, traj, radar = inputs(cfg, stage1.spec, make_trajectories, seed=1)
    K = cfg.model.stage2.crop_expansion
    online = model(fg[:, -1], traj, model.crop(traj, fg, fl), radar)
    cached = model(fg[:, -1], traj, make_loop_crops(traj, fg, fl, K), radar)
    assert torch.equal(online.cls_logits, cached.cls_logits)
    assert torch.equal(online.box_deltas, cached.box_deltas)


def test_invalid_steps_and_candidates_change_nothing(tiny, make_trajectories):
    cfg, stage1 = tiny
    model = SecondStage.from_stage1(cfg, stage1).eval()
    fg, fl, traj, radar = inputs(cfg, stage1.spec, make_trajectories, seed=2)
    base = model.temporal_features(traj, model.crop(traj, fg, fl), radar)
    moved = replace(traj, ref_index=torch.where(traj.ref_valid[..., None], traj.ref_index, 0),
                    cand_index=torch.where(traj.cand_valid[..., None], traj.cand_index, 1),
                    time_offset=torch.where(traj.ref_valid, traj.time_offset, float("nan")),
                    history_slot=torch.where(traj.ref_valid, traj.history_slot, S - 1))
    for a, b in zip(model.temporal_features(moved, model.crop(moved, fg, fl), radar), base):
        assert torch.equal(a, b)


@pytest.mark.parametrize("switches,branches", [
    ({}, 2),
    ({"use_goa": False}, 1),
    ({"use_lga": False}, 1),
    ({"use_mstr": False}, 2),
    ({"multi_hypothesis": False, "position_embedding": False, "radar_guidance": False}, 2),
    ({"crop_expansion": 3, "deformable_attention": False}, 2),
    ({"footprint_reprojection": False, "fusion_identity_init": False}, 2),
    ({"global_channels": 16}, 2),
])
def test_every_switch_builds_and_trains(tiny, make_trajectories, switches, branches):
    cfg, stage1 = tiny
    cfg = config.load("tiny", [f"model.stage2.{k}={'null' if v is None else v}" for k, v in switches.items()])
    model = SecondStage.from_stage1(cfg, stage1).train()
    spec = stage1.spec
    c_g = switches.get("global_channels") or spec.global_channels
    assert model.fusion.conv.in_channels == spec.global_channels + branches * c_g
    assert (model.radar_encoder is not None) == (cfg.model.stage2.use_goa and cfg.model.stage2.radar_guidance)
    fg, fl, traj, radar = inputs(cfg, spec, make_trajectories, seed=3)
    crops = model.crop(traj, fg, fl)
    assert (crops.cand_global is None) == (not (cfg.model.stage2.use_goa and cfg.model.stage2.multi_hypothesis))
    pred = model(fg[:, -1], traj, crops, radar)
    gt = torch.tensor([[[20.0, 0.0, -1.0, 3.9, 1.6, 1.56, 0.3]], [[15.0, 5.0, -1.0, 0.8, 0.6, 1.73, 0.0]]])
    losses = model.loss(pred, gt, torch.tensor([[0], [1]]), torch.ones(2, 1, dtype=torch.bool))
    torch.testing.assert_close(losses.total, losses.loc + losses.cls + losses.dir)
    losses.total.backward()
    no_grad = [n for n, p in model.named_parameters() if p.grad is None]
    assert not no_grad
    if not cfg.model.stage2.fusion_identity_init:
        # Every module's parameters receive a gradient (the temporal path is connected end to end).
        for name in ("goa", "lga", "mstr_global", "mstr_local", "radar_encoder"):
            mod = getattr(model, name)
            if mod is not None:
                assert any(p.grad.abs().sum() > 0 for p in mod.parameters()), name


def test_empty_trajectory_batch(tiny):
    cfg, stage1 = tiny
    model = SecondStage.from_stage1(cfg, stage1).eval()
    from m3det.structures import TrajectoryBatch

    empty = TrajectoryBatch.empty(N_STEPS, M)
    C, H, W = stage1.spec.global_shape
    fg = torch.relu(torch.randn(B, S, C, H, W))
    fl = torch.randn(B, S, stage1.spec.local_channels, 2 * H, 2 * W)
    radar = HistoryRadar(torch.zeros(0, len(cfg.data.used_features)), torch.zeros(0, dtype=torch.long), B, S,
                         tuple(cfg.data.used_features))
    pred = model(fg[:, -1], empty, model.crop(empty, fg, fl), radar)
    ref = stage1.eval().head(fg[:, -1])
    torch.testing.assert_close(pred.cls_logits, ref.cls_logits)


def test_config_errors():
    with pytest.raises(ConfigError, match="at least one feature branch"):
        config.load("tiny", ["model.stage2.use_goa=false", "model.stage2.use_lga=false"])
    stage1_spec = build_detector(config.load("tiny")).spec
    with pytest.raises(ConfigError, match="attention_heads"):
        SecondStage(config.load("tiny", ["model.stage2.attention_heads=3"]), stage1_spec)
    with pytest.raises(ConfigError, match="mstr_heads"):
        SecondStage(config.load("tiny", ["model.stage2.mstr_heads=5"]), stage1_spec)
    with pytest.raises(ConfigError, match="divisible by 4"):
        SecondStage(config.load("tiny", ["model.stage2.global_channels=22"]), stage1_spec)


def expected_parameters(cfg, spec) -> dict[str, int]:
    """The stage-2 parameter count from the architecture, layer by layer (independent of the module code)."""
    s2 = cfg.model.stage2
    C, C_l = spec.global_channels, spec.local_channels
    C_g = s2.global_channels or C
    H, J, k = s2.attention_heads, s2.sampling_points, s2.radar_encoder.context_kernel
    f_in = len(s2.radar_encoder.features or cfg.data.used_features) + 6  # + cluster and pillar offsets
    C_r = s2.radar_encoder.pfn_channels[-1]
    radar = f_in * C_r + 2 * C_r + C_r * k * k * C_g + C_g  # PFN linear (no bias) + BN, context conv
    goa = C_g * C_g  # W_a
    lga = (C * H * J * 2 + H * J * 2) + (C * H * J + H * J) + 2 * (C_l * C_l + C_l) + (C_l * C_g + C_g)
    mha = 3 * C_g * C_g + 3 * C_g + C_g * C_g + C_g
    time = (C_g + C_g) + (C_g * C_g + C_g)
    fusion = (2 * C_g + C) * C * 9 + 2 * C  # 3x3 conv without bias + BN
    A = len(cfg.model.head.anchors) * 2  # two rotations per class
    head = C * A * (len(cfg.model.head.anchors) + 7 + 2) + A * (len(cfg.model.head.anchors) + 7 + 2)
    return {"radar_encoder": radar, "goa": goa, "lga": lga, "mstr_global": mha + time, "mstr_local": mha + time,
            "fusion": fusion, "head": head}


def test_vod_parameter_count():
    cfg = config.load("vod")
    spec = build_detector(cfg).spec
    counts = SecondStage(cfg, spec).parameter_counts()
    want = expected_parameters(cfg, spec)
    want["total"] = sum(want.values())
    assert counts == want
    print(f"\nvod stage-2 parameters: {counts['total']:,} ({counts})")


def test_runs_on_cuda_when_available(tiny, make_trajectories):
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device on this machine")
    cfg, stage1 = tiny
    model = SecondStage.from_stage1(cfg, stage1).eval()
    fg, fl, traj, radar = inputs(cfg, stage1.spec, make_trajectories, seed=4)
    cpu = model(fg[:, -1], traj, model.crop(traj, fg, fl), radar)
    dev = torch.device("cuda")
    model.to(dev)
    gpu = model(fg[:, -1].to(dev), traj.to(dev), model.crop(traj.to(dev), fg.to(dev), fl.to(dev)), radar.to(dev))
    torch.testing.assert_close(gpu.cls_logits.cpu(), cpu.cls_logits, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(gpu.box_deltas.cpu(), cpu.box_deltas, atol=1e-4, rtol=1e-4)


def test_output_threshold_keeps_the_evaluated_set(tiny, make_trajectories):
    """Stage 2 decodes down to the evaluation threshold: the same boxes above it as decoding down to the
    tracker's permissive threshold and cutting afterwards (greedy NMS only looks at higher-scoring boxes)."""
    cfg, stage1 = tiny
    model = SecondStage.from_stage1(cfg, stage1).eval()
    fg, fl, traj, radar = inputs(cfg, stage1.spec, make_trajectories)
    pred = model(fg[:, -1], traj, model.crop(traj, fg, fl), radar)
    g = torch.Generator().manual_seed(3)
    pred = replace(pred, cls_logits=torch.randn(pred.cls_logits.shape, generator=g) * 1.2 - 5.5,
                   box_deltas=torch.randn(pred.box_deltas.shape, generator=g) * 0.3)
    head = cfg.model.head
    assert head.tracker_score_threshold < head.score_threshold
    got = model.detect(pred)
    wide = model.head.detect(pred, head.tracker_score_threshold)
    want = wide.above(head.score_threshold)
    assert len(want) > 0 and len(wide) > len(want)  # the low band is populated, and dropped
    assert (got.scores >= head.score_threshold).all()
    for k in ("boxes", "scores", "labels", "bev_index", "batch_index"):
        assert torch.equal(getattr(got, k), getattr(want, k)), k


def test_tracks_scope_in_eval_mode_never_builds_the_fused_map(tiny, make_trajectories):
    """``fusion_scope: tracks`` at inference: the head over F_G,t, its touched cells rewritten in place, equals the
    head over the fused map (the training path), with a trained-looking head and fusion."""
    cfg, stage1 = tiny
    cfg = cfg.model_copy(update={"model": cfg.model.model_copy(update={
        "stage2": cfg.model.stage2.model_copy(update={"fusion_scope": "tracks"})})})
    torch.manual_seed(4)
    model = SecondStage.from_stage1(cfg, stage1).eval()
    with torch.no_grad():
        for p in (*model.head.parameters(), model.fusion.norm.weight):
            p.add_(0.1 * torch.randn_like(p))
    fg, fl, traj, radar = inputs(cfg, stage1.spec, make_trajectories)
    crops = model.crop(traj, fg, fl)
    with torch.no_grad():
        pred = model(fg[:, -1], traj, crops, radar)
        dense = model.head(model.fusion(fg[:, -1], model.temporal_features(traj, crops, radar), traj))
    assert not torch.allclose(pred.cls_logits, model.head(fg[:, -1]).cls_logits)  # the tracks changed something
    for name in ("cls_logits", "box_deltas", "dir_logits"):
        torch.testing.assert_close(getattr(pred, name), getattr(dense, name), rtol=1e-5, atol=1e-5)
    # detect_cells: the same detections without the head's boxes over the whole map
    with torch.no_grad():
        got = model.detect_cells(fg[:, -1], model.fused_cells(fg[:, -1], traj, crops, radar), 0.05)
    want = model.detect(dense, 0.05)
    assert len(want) > 0 and len(got) == len(want)
    torch.testing.assert_close(got.scores, want.scores, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(got.boxes, want.boxes, rtol=1e-5, atol=1e-5)
    assert torch.equal(got.labels, want.labels) and torch.equal(got.batch_index, want.batch_index)
