"""Pillar encoder: grouping by the grid convention, the per-pillar point cap, the PFN input features, and the
scatter to the BEV canvas."""

from __future__ import annotations

import pytest
import torch

from m3det import config
from m3det.models.grid import BEVGrid
from m3det.models.radar import PillarEncoder, pillarize

GRID = BEVGrid(0.0, -1.0, -3.0, 2.0, 1.0, 2.0, 0.5, 0.5)  # 4 x 4 cells of 0.5 m
FEATURES = ("x", "y", "z", "rcs", "v_r_compensated", "time")


def test_pillarize_groups_caps_and_drops():
    xyz = torch.tensor([
        [0.1, -0.9, 0.0],   # b0 cell (0, 0)
        [1.7, 0.6, 0.0],    # b0 cell (row floor(1.6/0.5)=3, col 3)
        [0.2, -0.8, 1.0],   # b0 cell (0, 0)
        [0.4, -0.6, -1.0],  # b0 cell (0, 0): third point, over the cap of 2
        [2.1, 0.0, 0.0],    # x beyond the range
        [0.3, 0.3, 2.5],    # z beyond the range
        [0.1, -0.9, 0.0],   # b1 cell (0, 0)
    ])
    batch = torch.tensor([0, 0, 0, 0, 0, 0, 1])
    p = pillarize(xyz, batch, GRID, max_points=2)
    assert p.coords.tolist() == [[0, 0, 0], [0, 3, 3], [1, 0, 0]]
    assert p.point_index.tolist() == [0, 2, 1, 6]  # input order kept within a pillar; the 4th point dropped
    assert p.point_pillar.tolist() == [0, 0, 1, 2]


def encoder(**radar) -> PillarEncoder:
    cfg = config.load("synthetic").model.radar.model_copy(update=radar)
    return PillarEncoder(cfg, FEATURES, GRID)


def test_pfn_input_has_features_cluster_and_centre_offsets():
    enc = encoder(pfn_channels=[8])
    seen = {}

    def grab(module, inp, out):
        seen["x"] = inp[0].clone()

    enc.layers[0].linear.register_forward_hook(grab)
    pts = torch.tensor([[0.1, -0.9, 0.0, 1.0, 2.0, 0.0], [0.3, -0.7, 1.0, 3.0, 4.0, -1.0]])
    enc(pts, torch.zeros(2, dtype=torch.int64), 1)
    x = seen["x"]
    assert x.shape == (2, 6 + 3 + 3)
    torch.testing.assert_close(x[:, :6], pts)
    # Cluster mean (0.2, -0.8, 0.5); cell (0, 0) centre (0.25, -0.75, z mid -0.5).
    torch.testing.assert_close(x[:, 6:9], torch.tensor([[-0.1, -0.1, -0.5], [0.1, 0.1, 0.5]]))
    torch.testing.assert_close(x[:, 9:12], torch.tensor([[-0.15, -0.15, 0.5], [0.05, 0.05, 1.5]]))


def test_offsets_can_be_switched_off():
    assert encoder(use_cluster_offset=False, use_pillar_offset=False).in_point_channels == 6
    assert encoder(use_cluster_offset=False).in_point_channels == 9


def test_scatter_places_pillars_at_their_cells_and_pools_by_max():
    torch.manual_seed(0)
    enc = encoder(pfn_channels=[8])
    bn = enc.layers[0].norm
    bn.running_mean.uniform_(-0.5, 0.5)
    bn.running_var.uniform_(0.5, 2.0)
    torch.nn.init.uniform_(bn.weight, 0.5, 1.5)
    torch.nn.init.uniform_(bn.bias, -0.2, 0.2)
    enc.eval()
    seen = {}

    def grab(module, inp, out):
        seen.setdefault("x", inp[0].clone())

    enc.layers[0].linear.register_forward_hook(grab)
    pts = torch.tensor([[0.1, -0.9, 0.0, 1.0, 2.0, 0.0], [0.3, -0.7, 1.0, 3.0, 4.0, -1.0],
                        [1.7, 0.6, 0.0, 0.0, 0.0, 0.0]])
    out = enc(pts, torch.tensor([0, 0, 1]), 2)
    assert out.shape == (2, 8, 4, 4)
    # By hand: relu(BN_eval(W x)) per point, then the maximum over the pillar's points.
    y = torch.relu((seen["x"] @ enc.layers[0].linear.weight.T - bn.running_mean)
                   / torch.sqrt(bn.running_var + bn.eps) * bn.weight + bn.bias)
    torch.testing.assert_close(out[0, :, 0, 0], torch.maximum(y[0], y[1]))
    torch.testing.assert_close(out[1, :, 3, 3], y[2])
    occupied = (out.abs().sum(1) > 0)
    expected = torch.zeros(2, 4, 4, dtype=torch.bool)
    expected[0, 0, 0] = True
    expected[1, 3, 3] = True
    assert torch.equal(occupied, expected)  # both pillars written, nothing elsewhere
    # Order of points inside a pillar does not matter (max pooling).
    swapped = enc(pts[[1, 0, 2]], torch.tensor([0, 0, 1]), 2)
    torch.testing.assert_close(out, swapped)


def test_stacked_pfn_and_single_point_training():
    torch.manual_seed(0)
    enc = encoder(pfn_channels=[16, 8])
    point = torch.tensor([[0.1, -0.9, 0.0, 1.0, 2.0, 0.0]])
    enc.eval()
    with torch.no_grad():
        reference = enc(point, torch.zeros(1, dtype=torch.int64), 1)
    stats = [(m.running_mean.clone(), m.running_var.clone()) for m in enc.modules()
             if isinstance(m, torch.nn.BatchNorm1d)]
    enc.train()
    out = enc(point, torch.zeros(1, dtype=torch.int64), 1)
    assert out.shape == (1, 8, 4, 4)
    # One point in training: the running statistics serve (as in eval) and are left as they were.
    torch.testing.assert_close(out, reference)
    after = [(m.running_mean, m.running_var) for m in enc.modules() if isinstance(m, torch.nn.BatchNorm1d)]
    for (mean0, var0), (mean1, var1) in zip(stats, after, strict=True):
        assert torch.equal(mean0, mean1) and torch.equal(var0, var1)
    empty = enc(torch.zeros(0, 6), torch.zeros(0, dtype=torch.int64), 3)
    assert empty.shape == (3, 8, 4, 4) and empty.abs().sum() == 0


def test_odd_hidden_width_is_a_config_error():
    from m3det.errors import ConfigError

    with pytest.raises(ConfigError, match=r"model\.radar\.pfn_channels\.0"):
        encoder(pfn_channels=[15, 8])
