"""Reprojection onto the current BEV (centre cell / box footprint, score wins a shared cell) and the CBR fusion."""

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from shapely import affinity
from shapely.geometry import Point, box as shapely_box

from m3det.models.grid import BEVGrid
from m3det.models.m3.fusion import TemporalFusion, conv_at, footprint_cells, reproject, scatter_cells, sparse_conv
from m3det.structures import TrajectoryBatch

GRID = BEVGrid.from_range([0.0, 0.0, -3.0, 10.0, 10.0, 2.0], [1.0, 1.0])  # 10 x 10 cells of 1 m


def cells_of(boxes, centre, grid=GRID, footprint=True):
    t, r, c = footprint_cells(torch.tensor(boxes, dtype=torch.float32), torch.tensor(centre), grid, footprint)
    out = {}
    for a, b, d in zip(t.tolist(), r.tolist(), c.tolist()):
        out.setdefault(a, set()).add((b, d))
    return out


def test_footprint_hand_cases():
    boxes = [
        [5.5, 5.5, 0, 3.0, 1.0, 1.5, 0.0],  # x in [4, 7], y in [5, 6]
        [5.5, 5.5, 0, 3.0, 1.0, 1.5, math.pi / 2],  # the same, turned: y in [4, 7], x in [5, 6]
        [2.5, 2.5, 0, 2.2, 2.2, 1.5, math.pi / 4],  # a diamond: the cell and its 4 edge neighbours
        [7.2, 1.3, 0, 0.3, 0.3, 1.7, 0.0],  # covers no cell centre: its centre cell only
        [0.5, 9.5, 0, 3.0, 1.0, 1.5, 0.0],  # x in [-1, 2]: column -1 is outside the grid
    ]
    centre = [[5, 5], [5, 5], [2, 2], [1, 7], [9, 0]]
    got = cells_of(boxes, centre)
    assert got[0] == {(5, 4), (5, 5), (5, 6)}
    assert got[1] == {(4, 5), (5, 5), (6, 5)}
    assert got[2] == {(2, 2), (1, 2), (3, 2), (2, 1), (2, 3)}
    assert got[3] == {(1, 7)}
    assert got[4] == {(9, 0), (9, 1)}
    assert cells_of(boxes, centre, footprint=False) == {i: {tuple(c)} for i, c in enumerate(centre)}


def test_footprint_matches_shapely_on_random_boxes():
    grid = BEVGrid.from_range([0.0, -8.0, -3.0, 16.0, 8.0, 2.0], [0.5, 0.5])  # 32 x 32
    rng = np.random.default_rng(0)
    R = 40
    boxes = np.zeros((R, 7))
    boxes[:, 0] = rng.uniform(-1, 17, R)
    boxes[:, 1] = rng.uniform(-9, 9, R)
    boxes[:, 3] = rng.uniform(0.3, 6.0, R)
    boxes[:, 4] = rng.uniform(0.3, 2.5, R)
    boxes[:, 6] = rng.uniform(-math.pi, math.pi, R)
    boxes[:3, 3] = [30.0, 40.0, 25.0]  # larger than the grid (the window is slid into it)
    boxes[:3, 0] = [-10.0, 8.0, 26.0]  # centres outside and inside
    centre = np.stack([np.floor((boxes[:, 1] + 8) / 0.5), np.floor(boxes[:, 0] / 0.5)], 1).astype(np.int64)
    got = cells_of(boxes.tolist(), centre.tolist(), grid)
    for i, (x, y, _, l, w, _, yaw) in enumerate(boxes):
        poly = affinity.translate(affinity.rotate(shapely_box(-l / 2, -w / 2, l / 2, w / 2), yaw, origin=(0, 0),
                                                  use_radians=True), x, y)
        want = {(r, c) for r in range(32) for c in range(32)
                if poly.covers(Point(0.0 + (c + 0.5) * 0.5, -8.0 + (r + 0.5) * 0.5))}
        if 0 <= centre[i, 0] < 32 and 0 <= centre[i, 1] < 32:
            want.add(tuple(centre[i]))
        assert got.get(i, set()) == want, i
    assert len(got[1]) > 32  # the long box crosses the whole grid


def trajectories(boxes, centre, scores, batch) -> TrajectoryBatch:
    R = len(boxes)
    z = torch.zeros
    return TrajectoryBatch(torch.tensor(batch), z(R, 1, dtype=torch.long), z(R, 1, 2, dtype=torch.long),
                           torch.ones(R, 1, dtype=torch.bool), z(R, 1, 1, 2, dtype=torch.long),
                           z(R, 1, 1, dtype=torch.bool), z(R, 1), torch.tensor(scores), torch.tensor(centre),
                           torch.tensor(boxes, dtype=torch.float32)).check()


def test_reprojection_writes_only_the_intended_cells():
    along_x = [5.5, 5.5, 0, 3.0, 1.0, 1.5, 0.0]  # (5, 4) (5, 5) (5, 6)
    along_y = [5.5, 5.5, 0, 3.0, 1.0, 1.5, math.pi / 2]  # (4, 5) (5, 5) (6, 5)
    small = [7.2, 1.3, 0, 0.3, 0.3, 1.7, 0.0]  # (1, 7)
    traj = trajectories([along_x, along_y, along_y, small, small], [[5, 5], [5, 5], [5, 5], [1, 7], [1, 7]],
                        [0.9, 0.5, 0.95, 0.3, 0.3], [0, 0, 1, 1, 1])
    feats = torch.arange(1, 6, dtype=torch.float32)[:, None] * torch.ones(5, 3)  # track r writes r + 1
    g, l = reproject([feats, 10 * feats[:, :2]], traj, GRID, batch_size=2, footprint=True)
    assert g.shape == (2, 3, 10, 10) and l.shape == (2, 2, 10, 10)
    want = torch.zeros(2, 10, 10)
    for r, c in [(5, 4), (5, 5), (5, 6)]:
        want[0, r, c] = 1  # track 0 (0.9) beats track 1 (0.5) at the shared (5, 5)
    for r, c in [(4, 5), (6, 5)]:
        want[0, r, c] = 2
    for r, c in [(4, 5), (5, 5), (6, 5)]:
        want[1, r, c] = 3  # track 2 lives in sample 1 and writes there only
    want[1, 1, 7] = 4  # tracks 3 and 4 tie at 0.3: the lower index wins
    assert torch.equal(g, want[:, None].expand(-1, 3, -1, -1))
    assert torch.equal(l, 10 * want[:, None].expand(-1, 2, -1, -1))
    g_c, = reproject([feats], traj, GRID, batch_size=2, footprint=False)
    centre_only = torch.zeros(2, 10, 10)
    centre_only[0, 5, 5], centre_only[1, 5, 5], centre_only[1, 1, 7] = 1, 3, 4
    assert torch.equal(g_c, centre_only[:, None].expand(-1, 3, -1, -1))


def test_reprojection_of_no_tracks_is_zero():
    empty = TrajectoryBatch.empty(3, 5)
    g, = reproject([torch.zeros(0, 4)], empty, GRID, batch_size=2, footprint=True)
    assert g.shape == (2, 4, 10, 10) and not g.any()


@pytest.mark.parametrize("mode", ["train", "eval"])
def test_fusion_starts_as_the_identity_on_the_current_map(mode):
    torch.manual_seed(0)
    fusion = TemporalFusion(6, [4, 4], GRID, footprint=True, identity_init=True)
    fusion.train(mode == "train")
    current = torch.relu(torch.randn(2, 6, 10, 10))          # F_G leaves a ReLU: non-negative
    traj = trajectories([[5.5, 5.5, 0, 3.0, 1.0, 1.5, 0.0]], [[5, 5]], [0.9], [1])
    out = fusion(current, [torch.randn(1, 4), torch.randn(1, 4)], traj)
    # Exactly F_G,t, with batch statistics (training) as with running ones: the residual branch starts at 0.
    assert torch.equal(out, current)
    # One optimiser step later the temporal features reach the map.
    if mode == "train":
        out.sum().backward()
        assert fusion.norm.weight.grad.abs().sum() > 0
        with torch.no_grad():
            fusion.norm.weight.add_(0.1)
        assert not torch.equal(fusion(current, [torch.randn(1, 4), torch.randn(1, 4)], traj), current)
    assert fusion.conv.in_channels == 14 and fusion.conv.out_channels == 6
    plain = TemporalFusion(6, [4], GRID, footprint=True, identity_init=False).eval()
    a = plain(current, [torch.randn(1, 4)], traj)
    b = plain(current, [torch.randn(1, 4)], traj)
    # The temporal feature reaches the map only around the track's cells (3x3 conv of the written cells).
    diff = (a - b).abs().sum(1)
    assert diff[1, 4:7, 3:8].sum() > 0 and diff[0].sum() == 0 and diff[1, :3].sum() == 0
    with pytest.raises(ValueError, match="expects 1 temporal"):
        plain(current, [], traj)


@pytest.mark.parametrize("residual, current_input", [(False, True), (True, True), (True, False)])
def test_inference_convolution_equals_the_dense_one(residual, current_input):
    """Inference convolves only around the written cells; the reference is F.conv2d over the full canvases (with
    F_G,t among its inputs or, ``current_input=False``, not)."""
    torch.manual_seed(1)
    fusion = TemporalFusion(6, [4, 3], GRID, footprint=True, identity_init=residual, current_input=current_input)
    with torch.no_grad():  # trained-looking weights and statistics (identity_init zeroes BN's scale)
        fusion.norm.weight.uniform_(0.5, 1.5)
        fusion.norm.bias.uniform_(-0.2, 0.2)
        fusion.norm.running_mean.uniform_(-0.5, 0.5)
        fusion.norm.running_var.uniform_(0.5, 2.0)
    fusion.eval()
    boxes = [[0.4, 0.4, 0, 2.0, 1.0, 1.5, 0.3],   # the grid's corner: taps outside the map
             [9.6, 5.5, 0, 3.0, 1.0, 1.5, 1.2],   # its right edge
             [5.5, 5.5, 0, 3.0, 1.0, 1.5, 0.0],
             [5.8, 5.2, 0, 2.0, 2.0, 1.5, 0.7],   # overlaps the previous one (the higher score wins a cell)
             [5.5, 5.5, 0, 3.0, 1.0, 1.5, 0.0]]   # sample 1
    centre = [[0, 0], [5, 9], [5, 5], [5, 5], [5, 5]]
    traj = trajectories(boxes, centre, [0.9, 0.5, 0.4, 0.8, 0.7], [0, 0, 0, 0, 1])
    current = torch.relu(torch.randn(2, 6, 10, 10))
    temporal = [torch.randn(5, 4), torch.randn(5, 3)]
    canvases = reproject(temporal, traj, GRID, batch_size=2, footprint=True)
    inputs = [*canvases, current] if current_input else canvases
    dense = torch.nn.functional.conv2d(torch.cat(inputs, 1), fusion.conv.weight, padding=1)
    bn = fusion.norm
    dense = (dense - bn.running_mean[:, None, None]) / torch.sqrt(bn.running_var[:, None, None] + bn.eps)
    dense = dense * bn.weight[:, None, None] + bn.bias[:, None, None]
    want = torch.relu(current + dense if residual else dense)
    with torch.no_grad():
        got = fusion(current, temporal, traj)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    # the training path (dense) gives the same map
    fusion.train()
    fusion.norm.eval()  # running statistics, as above
    with torch.no_grad():
        torch.testing.assert_close(fusion(current, temporal, traj), want, rtol=1e-5, atol=1e-5)
    # no tracks: only the current map's share
    fusion.eval()
    empty = TrajectoryBatch.empty(1, 1)
    with torch.no_grad():
        got0 = fusion(current, [torch.zeros(0, 4), torch.zeros(0, 3)], empty)
    zeros = [torch.zeros(2, 7, 10, 10)]
    dense0 = torch.nn.functional.conv2d(torch.cat(zeros + [current] if current_input else zeros, 1),
                                        fusion.conv.weight, padding=1)
    dense0 = (dense0 - bn.running_mean[:, None, None]) / torch.sqrt(bn.running_var[:, None, None] + bn.eps)
    dense0 = dense0 * bn.weight[:, None, None] + bn.bias[:, None, None]
    torch.testing.assert_close(got0, torch.relu(current + dense0 if residual else dense0), rtol=1e-5, atol=1e-5)


# ------------------------------------------------------------------------------ fusion_scope: tracks
def _trained_looking(fusion):
    with torch.no_grad():
        fusion.norm.weight.uniform_(0.5, 1.5)
        fusion.norm.bias.uniform_(-0.2, 0.2)
        fusion.norm.running_mean.uniform_(-0.5, 0.5)
        fusion.norm.running_var.uniform_(0.5, 2.0)
    return fusion


def _scope_case():
    boxes = [[0.4, 0.4, 0, 2.0, 1.0, 1.5, 0.3],   # the grid's corner
             [5.5, 5.5, 0, 3.0, 1.0, 1.5, 0.0],
             [5.8, 5.2, 0, 2.0, 2.0, 1.5, 0.7],   # overlaps the previous one
             [2.5, 7.5, 0, 3.0, 1.0, 1.5, 0.0]]   # sample 1
    traj = trajectories(boxes, [[0, 0], [5, 5], [5, 5], [7, 2]], [0.9, 0.4, 0.8, 0.7], [0, 0, 0, 1])
    return traj, torch.relu(torch.randn(2, 6, 10, 10)), [torch.randn(4, 4), torch.randn(4, 3)]


def _reach(traj, batch_size=2):
    """[B, H, W] bool: the 3x3 dilation of the written cells (max-pooling the written-cell indicator)."""
    written, = reproject([torch.ones(traj.num_trajectories, 1)], traj, GRID, batch_size, footprint=True)
    return torch.nn.functional.max_pool2d(written, 3, stride=1, padding=1)[:, 0] > 0


@pytest.mark.parametrize("residual, current_input", [(False, True), (True, True), (True, False)])
@pytest.mark.parametrize("mode", ["eval", "train"])
def test_tracks_scope_applies_the_block_only_near_the_tracks(residual, current_input, mode):
    """``scope="tracks"``: the dense block at the reach of the written cells (BN over those cells alone in
    training), F_G,t untouched everywhere else."""
    torch.manual_seed(2)
    fusion = _trained_looking(TemporalFusion(6, [4, 3], GRID, footprint=True, identity_init=residual,
                                             scope="tracks", current_input=current_input)).train(mode == "train")
    assert fusion.conv.in_channels == (13 if current_input else 7)
    traj, current, temporal = _scope_case()
    reach = _reach(traj)
    canvases = reproject(temporal, traj, GRID, batch_size=2, footprint=True)
    inputs = [*canvases, current] if current_input else canvases
    conv = torch.nn.functional.conv2d(torch.cat(inputs, 1), fusion.conv.weight, padding=1)
    at = conv.permute(0, 2, 3, 1)[reach]  # [Q, C]
    bn = fusion.norm
    if mode == "train":
        mean, var = at.mean(0), at.var(0, unbiased=False)
    else:
        mean, var = bn.running_mean, bn.running_var
    y = (at - mean) / torch.sqrt(var + bn.eps) * bn.weight + bn.bias
    want = current.permute(0, 2, 3, 1).clone()
    want[reach] = torch.relu(want[reach] + y if residual else y)
    before = bn.running_mean.clone()
    with torch.no_grad():
        got = fusion(current, temporal, traj)
    torch.testing.assert_close(got, want.permute(0, 3, 1, 2), rtol=1e-5, atol=1e-5)
    assert torch.equal(got.permute(0, 2, 3, 1)[~reach], current.permute(0, 2, 3, 1)[~reach])
    assert 4 <= int(reach.sum()) < reach.numel() // 2
    if mode == "train":  # the running mean moves towards the touched cells' batch mean
        torch.testing.assert_close(bn.running_mean, (1 - bn.momentum) * before + bn.momentum * mean)
    else:
        assert torch.equal(bn.running_mean, before)


def test_tracks_scope_starts_as_the_identity_and_keeps_every_parameter_in_the_graph():
    torch.manual_seed(3)
    fusion = TemporalFusion(6, [4, 3], GRID, footprint=True, identity_init=True, scope="tracks").train()
    traj, current, temporal = _scope_case()
    assert torch.equal(fusion(current, temporal, traj), current)
    # no trajectories: F_G,t itself, and still a (zero) gradient for every parameter (DDP reduces them all)
    empty = TrajectoryBatch.empty(1, 1)
    out = fusion(current, [torch.zeros(0, 4), torch.zeros(0, 3)], empty)
    assert torch.equal(out, current)
    out.sum().backward()
    assert all(p.grad is not None and not p.grad.any() for p in fusion.parameters())


def test_head_at_cells_equals_the_head_on_the_changed_map():
    from m3det.config import load
    from m3det.models.anchor_head import AnchorHead

    torch.manual_seed(4)
    cfg = load("synthetic")
    grid = BEVGrid.from_range([0.0, 0.0, -3.0, 10.0, 10.0, 2.0], [1.0, 1.0])
    head = AnchorHead(6, cfg.model.head, grid)
    current = torch.relu(torch.randn(2, 6, 10, 10))
    target = torch.tensor([0, 11, 57, 99, 100, 163])  # both samples, the map's corners
    value = torch.randn(len(target), 6)
    changed = current.permute(0, 2, 3, 1).reshape(200, 6).clone()
    changed[target] = value
    want = head(changed.view(2, 10, 10, 6).permute(0, 3, 1, 2))
    base = head(current)
    got = head.at_cells(value, target, base)
    for name in ("cls_logits", "box_deltas", "dir_logits"):
        torch.testing.assert_close(getattr(got, name), getattr(want, name), rtol=1e-5, atol=1e-6)
        assert not torch.equal(getattr(base, name), getattr(got, name))  # base itself is left as it was


@pytest.mark.parametrize("k", [1, 3, 5])
def test_conv_at_equals_conv2d_at_the_cells(k):
    torch.manual_seed(5)
    x, weight = torch.randn(2, 3, 6, 7), torch.randn(4, 3, k, k)
    target = torch.tensor([0, 6, 20, 41, 42, 48, 83])  # corners and edges of both samples
    want = torch.nn.functional.conv2d(x, weight, padding=k // 2).permute(0, 2, 3, 1).reshape(-1, 4)[target]
    torch.testing.assert_close(conv_at(x, target, weight), want, rtol=1e-5, atol=1e-5)


SPARSE_B, SPARSE_H, SPARSE_W = 2, 6, 7
SPARSE_CELLS = torch.tensor([0, 6, 8, 9, 20, 41, 42, 47, 83])  # distinct flat (b * H + row) * W + col: corners,
SPARSE_ROWS = torch.tensor([2, 0, 1, 1, 3, 0, 2, 2, 3])         # edges, neighbours, both samples; 4 shared rows


def _conv2d_of_sparse(values: torch.Tensor, weight: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The dense reference: F.conv2d of the map holding ``values [P, C_in]`` at SPARSE_CELLS (zeros elsewhere),
    flat ``[B * H * W, C_out]``, and the sparse map itself ``[B, C_in, H, W]``."""
    B, H, W, k = SPARSE_B, SPARSE_H, SPARSE_W, weight.shape[-1]
    dense = values.new_zeros(B * H * W, values.shape[1]).index_put((SPARSE_CELLS,), values)
    x = dense.view(B, H, W, -1).permute(0, 3, 1, 2)
    full = torch.nn.functional.conv2d(x, weight, padding=k // 2)
    return full.permute(0, 2, 3, 1).reshape(-1, weight.shape[0]), x


@pytest.mark.parametrize("shared", [False, True])
@pytest.mark.parametrize("k", [1, 3, 5])
def test_sparse_conv_equals_conv2d_of_the_sparse_map(k, shared):
    """The convolution of a map that is zero except at a few cells: the reached cells are exactly those where
    F.conv2d can be non-zero, with its values there; ``shared``: cells read their values from fewer rows (a
    track's footprint)."""
    torch.manual_seed(6)
    C_in, C_out = 3, 4
    rows = SPARSE_ROWS if shared else None
    feats, weight = torch.randn(4 if shared else len(SPARSE_CELLS), C_in), torch.randn(C_out, C_in, k, k)
    full, x = _conv2d_of_sparse(feats[rows] if shared else feats, weight)
    reach = torch.nn.functional.conv2d((x != 0).any(1, keepdim=True).float(), torch.ones(1, 1, k, k),
                                       padding=k // 2).flatten() > 0
    target, value = sparse_conv(feats, SPARSE_CELLS, weight, (SPARSE_H, SPARSE_W), SPARSE_B, rows=rows)
    assert torch.equal(target, torch.nonzero(reach).squeeze(1))
    torch.testing.assert_close(value, full[target], rtol=1e-5, atol=1e-5)
    assert torch.count_nonzero(full[~reach]) == 0


def test_sparse_conv_gradients_equal_conv2d():
    """Training runs through sparse_conv (``fusion_scope: tracks``): its gradients for the features and the weight
    are the dense convolution's (float64, shared rows as a track's footprint)."""
    torch.manual_seed(7)
    C_in, C_out, k = 3, 4, 3
    feats = torch.randn(4, C_in, dtype=torch.float64, requires_grad=True)
    weight = torch.randn(C_out, C_in, k, k, dtype=torch.float64, requires_grad=True)
    probe = torch.randn(SPARSE_B * SPARSE_H * SPARSE_W, C_out, dtype=torch.float64)  # a random linear read-out
    target, value = sparse_conv(feats, SPARSE_CELLS, weight, (SPARSE_H, SPARSE_W), SPARSE_B, rows=SPARSE_ROWS)
    got = torch.autograd.grad((value * probe[target]).sum(), (feats, weight))
    full, _ = _conv2d_of_sparse(feats[SPARSE_ROWS], weight)
    want = torch.autograd.grad((full * probe).sum(), (feats, weight))
    for g, w in zip(got, want):
        torch.testing.assert_close(g, w, rtol=1e-10, atol=1e-12)


def test_scatter_cells_writes_only_the_targets_and_passes_gradients():
    """A copy of the map with the given vectors at the flat cells (b * H + row) * W + col; the input is untouched
    and the gradient reaches the map everywhere but at the written cells, and every written vector."""
    x = torch.randn(2, 3, 4, 5, dtype=torch.float64, requires_grad=True)
    target = torch.tensor([0, 7, 20 + 19])  # (0, 0, 0), (0, 1, 2), (1, 3, 4)
    value = torch.randn(3, 3, dtype=torch.float64, requires_grad=True)
    out = scatter_cells(x, target, value)
    expected = x.detach().clone()
    for (b, r, c), v in zip([(0, 0, 0), (0, 1, 2), (1, 3, 4)], value.detach()):
        expected[b, :, r, c] = v
    assert torch.equal(out.detach(), expected) and out.shape == x.shape
    out.sum().backward()
    written = torch.zeros(2, 4, 5, dtype=torch.bool)
    written[0, 0, 0] = written[0, 1, 2] = written[1, 3, 4] = True
    assert torch.equal(x.grad, (~written)[:, None].expand(-1, 3, -1, -1).double())
    assert torch.equal(value.grad, torch.ones(3, 3, dtype=torch.float64))


def test_a_fusion_without_the_current_map_needs_the_residual():
    with pytest.raises(ValueError, match="needs the residual"):
        TemporalFusion(6, [4], GRID, footprint=True, identity_init=False, current_input=False)
    from m3det.config import load
    from m3det.errors import ConfigError

    with pytest.raises(ConfigError, match="fusion_identity_init"):
        load("synthetic", ["model.stage2.fusion_current=false", "model.stage2.fusion_identity_init=false"])


def _random_tracks(g: torch.Generator, R: int, on_edges: bool) -> TrajectoryBatch:
    """Random tracks on a 32 x 32 grid of 0.5 m, some beyond it; ``on_edges``: yaws of 0 / pi/2, centres and half
    sizes on multiples of 0.25 m, so box edges pass exactly through cell centres (the test's ``<=`` ties)."""
    if on_edges:
        xy = torch.randint(-4, 68, (R, 2), generator=g).double() * 0.25
        lw = torch.randint(1, 12, (R, 2), generator=g).double() * 0.5
        yaw = torch.randint(0, 4, (R,), generator=g).double() * (math.pi / 2)
    else:
        xy = torch.rand(R, 2, generator=g, dtype=torch.float64) * 18 - 1
        lw = torch.rand(R, 2, generator=g, dtype=torch.float64) * 5 + 0.1
        yaw = (torch.rand(R, generator=g, dtype=torch.float64) * 2 - 1) * math.pi
    boxes = torch.cat([xy, torch.zeros(R, 1, dtype=torch.float64), lw, torch.ones(R, 1, dtype=torch.float64),
                       yaw[:, None]], 1).float()
    centre = torch.stack([torch.floor((boxes[:, 1] + 0.0) / 0.5), torch.floor(boxes[:, 0] / 0.5)], 1).long()
    scores = torch.randint(0, 5, (R,), generator=g).float() / 4  # ties: the lower index wins
    batch = torch.randint(0, 2, (R,), generator=g)
    z = torch.zeros
    return TrajectoryBatch(batch, z(R, 1, dtype=torch.long), z(R, 1, 2, dtype=torch.long),
                           torch.ones(R, 1, dtype=torch.bool), z(R, 1, 1, 2, dtype=torch.long),
                           z(R, 1, 1, dtype=torch.bool), z(R, 1), scores, centre, boxes).check()


@pytest.mark.parametrize("on_edges", [False, True])
@pytest.mark.parametrize("footprint", [False, True])
def test_compiled_reprojection_cells_are_the_torch_ones(on_edges, footprint):
    """The CPU's compiled plan (cell_plans.py) against the torch formulation the GPU runs: the same cells, winners
    and order, on random tracks and on boxes whose edges pass through cell centres."""
    from m3det.models.m3 import fusion as FU

    square = BEVGrid.from_range([0.0, 0.0, -3.0, 16.0, 16.0, 2.0], [0.5, 0.5])
    offset = BEVGrid.from_range([-3.2, -7.5, -3.0, 12.8, 8.5, 2.0], [0.4, 0.25])  # 40 x 64, origin below zero
    g = torch.Generator().manual_seed(11 + on_edges)
    for trial in range(60):
        grid = square if trial % 2 else offset
        traj = _random_tracks(g, int(torch.randint(0, 25, (1,), generator=g)), on_edges)
        R = traj.num_trajectories
        order = torch.sort(-traj.track_score.double(), stable=True).indices
        priority = torch.empty(R, dtype=torch.int64)
        priority[order] = R - torch.arange(R)
        got = FU._reprojection_cells_compiled(traj, grid, 2, footprint, priority)
        want = FU._reprojection_cells_torch(traj, grid, 2, footprint, priority)
        assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1]), trial
        assert got[0].dtype == got[1].dtype == torch.int64
    three = _random_tracks(g, 3, on_edges)
    bad = replace(three, batch_index=torch.full_like(three.batch_index, 2))
    with pytest.raises(ValueError, match="batch_index"):
        FU.reprojection_cells(bad, square, 2, footprint)  # numba checks no bounds: the caller does


@pytest.mark.parametrize("k", [1, 3, 5])
def test_compiled_sparse_conv_plan_is_the_torch_one(k):
    from m3det.models.m3 import fusion as FU
    from m3det.models.m3.cell_plans import sparse_conv_plan_np

    g = torch.Generator().manual_seed(k)
    for trial in range(30):
        H, W, B = int(torch.randint(1, 9, (1,), generator=g)), int(torch.randint(1, 9, (1,), generator=g)), 2
        P = int(torch.randint(0, B * H * W + 1, (1,), generator=g))
        cell = torch.randperm(B * H * W, generator=g)[:P]
        rows = torch.randint(0, 4, (P,), generator=g)
        want = FU._sparse_conv_plan_torch(cell, rows, 4, (H, W), B, k)
        got = sparse_conv_plan_np(cell.numpy(), rows.numpy(), 4, (H, W), B, k)
        assert np.array_equal(got[0], want[0].numpy()) and np.array_equal(got[1], want[1].numpy()), trial
