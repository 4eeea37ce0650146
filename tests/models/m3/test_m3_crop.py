"""The stage-2 crop path: exact cells of F_G, 2K x 2K windows of F_L, zeros outside the maps."""

import pytest
import torch

from m3det.models.m3.crop import conv_patches, crop_trajectories, gather_cells, gather_patches, window_origin


def loop_cell(maps, b, s, r, c):
    H, W = maps.shape[-2:]
    if 0 <= r < H and 0 <= c < W:
        return maps[b, s, :, r, c]
    return torch.zeros(maps.shape[2])


def test_gather_cells_matches_a_loop_and_reads_zeros_outside(make_trajectories):
    maps = torch.randn(2, 3, 5, 6, 7)
    traj = make_trajectories(R=6, n=4, M=3, B=2, S=3, grid_shape=(6, 7), margin=2)
    got = gather_cells(maps, traj.batch_index[:, None, None], traj.history_slot[:, :, None], traj.cand_index)
    assert got.shape == (6, 4, 3, 5)
    outside = 0
    for r in range(6):
        for i in range(4):
            for m in range(3):
                row, col = traj.cand_index[r, i, m].tolist()
                outside += not (0 <= row < 6 and 0 <= col < 7)
                want = loop_cell(maps, traj.batch_index[r], traj.history_slot[r, i], row, col)
                assert torch.equal(got[r, i, m], want)
    assert outside > 0  # the margin put some cells outside the grid


def test_window_of_k1_is_the_objects_own_fg_cell():
    # F_G cell (r, c) = F_L cells rows 2r..2r+1, cols 2c..2c+1.
    fl = torch.randn(1, 1, 4, 8, 10)
    r0, c0 = window_origin(torch.tensor([[3, 2]]), 1)
    assert (r0.item(), c0.item()) == (6, 4)
    win = gather_patches(fl, torch.tensor([0]), torch.tensor([0]), r0, c0, 2)
    assert torch.equal(win[0], fl[0, 0, :, 6:8, 4:6])


def test_expanded_window_is_centred_and_zero_padded():
    # A map whose value encodes its own position: value(row, col) = 100 + 10 * row + col.
    H, W = 8, 8
    rows = torch.arange(H)[:, None].expand(H, W)
    cols = torch.arange(W)[None, :].expand(H, W)
    fl = (100 + 10 * rows + cols).float()[None, None, None]  # [1, 1, 1, 8, 8]
    # F_G cell (0, 3): centre on F_L (1, 7); K = 3 -> rows -2..3, cols 4..9 (cols 8, 9 and rows -2, -1 outside).
    r0, c0 = window_origin(torch.tensor([[0, 3]]), 3)
    assert (r0.item(), c0.item()) == (-2, 4)
    win = gather_patches(fl, torch.tensor([0]), torch.tensor([0]), r0, c0, 6)[0, 0]
    assert win.shape == (6, 6)
    assert torch.all(win[:2] == 0) and torch.all(win[:, 4:] == 0)
    assert win[2, 0].item() == 100 + 0 + 4  # F_L (0, 4)
    assert win[5, 3].item() == 100 + 30 + 7  # F_L (3, 7)


def test_crop_trajectories_shapes_and_grid_check(make_trajectories):
    traj = make_trajectories(R=5, n=3, M=4, B=2, S=3, grid_shape=(6, 8))
    fg = torch.randn(2, 3, 7, 6, 8)
    fl = torch.randn(2, 3, 5, 12, 16)
    crops = crop_trajectories(traj, fg, fl, crop_expansion=2)
    assert crops.ref_global.shape == (5, 3, 7)
    assert crops.cand_global.shape == (5, 3, 4, 7)
    assert crops.ref_window.shape == (5, 3, 5, 4, 4)
    bare = crop_trajectories(traj, fg, None, crop_expansion=2, candidates=False)
    assert bare.cand_global is None and bare.ref_window is None
    with pytest.raises(ValueError, match="not 2x"):
        crop_trajectories(traj, fg, torch.randn(2, 3, 5, 12, 15), crop_expansion=2)


def loop_conv(maps, b, s, r0, c0, weight):
    """The contraction of one query, tap by tap, zeros outside the map."""
    k = weight.shape[-1]
    out = torch.zeros(weight.shape[0], dtype=maps.dtype)
    for i in range(k):
        for j in range(k):
            out += weight[:, :, i, j] @ loop_cell(maps, b, s, r0 + i, c0 + j).to(maps.dtype)
    return out


@pytest.mark.parametrize("B, S", [(1, 1), (2, 3)])
def test_conv_patches_equals_a_tap_by_tap_loop(B, S):
    """One frame (the index_select fast path) and several (frame by frame, queries out of frame order), queries
    whose patches leave the map on every side."""
    g = torch.Generator().manual_seed(B * 10 + S)
    maps = torch.randn(B, S, 4, 5, 6, generator=g, dtype=torch.float64)
    weight = torch.randn(3, 4, 3, 3, generator=g, dtype=torch.float64)
    N = 40
    b = torch.randint(0, B, (N,), generator=g)
    s = torch.randint(0, S, (N,), generator=g)
    r0 = torch.randint(-3, 6, (N,), generator=g)
    c0 = torch.randint(-3, 7, (N,), generator=g)
    got = conv_patches(maps, b, s, r0, c0, weight)
    assert got.shape == (N, 3)
    expected = torch.stack([loop_conv(maps, *q, weight) for q in zip(b.tolist(), s.tolist(), r0.tolist(), c0.tolist())])
    torch.testing.assert_close(got, expected, rtol=0, atol=1e-12)
    # broadcast query shapes come back with the channel last
    assert conv_patches(maps, b.view(4, 10), s.view(4, 10), r0.view(4, 10), c0.view(4, 10), weight).shape == (4, 10, 3)


@pytest.mark.parametrize("S", [1, 2])
def test_conv_patches_gradients(S):
    """Both read paths (one plane, several frames) pass gradients to the maps and the weights."""
    g = torch.Generator().manual_seed(S)
    maps = torch.randn(1, S, 2, 4, 4, generator=g, dtype=torch.float64, requires_grad=True)
    weight = torch.randn(2, 2, 3, 3, generator=g, dtype=torch.float64, requires_grad=True)
    q = [torch.tensor(v) for v in ([0, 0, 0, 0], [S - 1, 0, S - 1, 0], [-1, 2, 0, 3], [0, -2, 1, 2])]
    assert torch.autograd.gradcheck(lambda m, w: conv_patches(m, *q, w), (maps, weight))


def test_conv_patches_of_no_queries_and_of_patches_off_the_map():
    """No queries give an empty result; a patch wholly outside the map reads zeros even when the border cell
    that its indexes are clamped to holds inf or NaN."""
    maps = torch.randn(2, 2, 3, 4, 4)
    maps[..., 0, 0] = float("nan")
    maps[..., 3, 3] = float("inf")
    weight = torch.randn(5, 3, 3, 3)
    empty = torch.zeros(0, dtype=torch.long)
    assert conv_patches(maps, empty, empty, empty, empty, weight).shape == (0, 5)
    assert conv_patches(maps[:1, :1], empty, empty, empty, empty, weight).shape == (0, 5)
    far = torch.tensor([-5, 9])
    for m in (maps, maps[:1, :1]):
        out = conv_patches(m, torch.zeros(2, dtype=torch.long), torch.zeros(2, dtype=torch.long), far, far, weight)
        assert torch.equal(out, torch.zeros(2, 5))
