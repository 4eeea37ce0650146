"""The radar-aware encoder: pillars on F_G's grid, the context convolution evaluated at cells only."""

import pytest
import torch

from m3det.config import RadarAwareConfig
from m3det.errors import ConfigError
from m3det.models.grid import BEVGrid
from m3det.models.m3.radar_aware import RadarAwareEncoder
from m3det.structures import HistoryRadar

USED = ("x", "y", "z", "rcs", "v_r_compensated", "time")
GRID = BEVGrid.from_range([0.0, -6.4, -3.0, 12.8, 6.4, 2.0], [0.64, 0.64])  # F_G: 20 x 20


def history(seed=0, P=300, B=2, S=3):
    g = torch.Generator().manual_seed(seed)
    pts = torch.randn(P, len(USED), generator=g)
    pts[:, 0] = torch.rand(P, generator=g) * 12.8
    pts[:, 1] = torch.rand(P, generator=g) * 12.8 - 6.4
    pts[:, 2] = torch.rand(P, generator=g) * 4 - 2.5
    return HistoryRadar(pts, torch.randint(0, B * S, (P,), generator=g), B, S, USED)


def encoder(**kw):
    torch.manual_seed(0)
    cfg = RadarAwareConfig(features=["x", "y", "z", "rcs", "v_r_compensated"], pfn_channels=[8], **kw)
    return RadarAwareEncoder(cfg, USED, GRID, out_channels=12).eval()


def test_points_land_in_their_fg_cell_and_frame():
    enc = encoder()
    pts = torch.zeros(2, len(USED))
    pts[0, :3] = torch.tensor([3.3, -1.0, 0.0])  # cell (floor(5.4 / 0.64), floor(3.3 / 0.64)) = (8, 5)
    pts[1, :3] = torch.tensor([12.7, 6.3, 0.0])  # the last cell (19, 19)
    radar = HistoryRadar(pts, torch.tensor([4, 1]), 2, 3, USED)  # frame 4 = sample 1, slot 1
    pm = enc.pillar_map(radar)
    assert pm.shape == (2, 3, 8, 20, 20)
    occupied = (pm.abs().sum(2) > 0).nonzero().tolist()
    assert occupied == [[0, 1, 19, 19], [1, 1, 8, 5]]


def test_at_cells_equals_the_dense_map():
    enc = encoder()
    radar = history()
    dense = enc.dense(radar)  # [B, S, 12, 20, 20] by a full convolution
    g = torch.Generator().manual_seed(1)
    index = torch.randint(0, 20, (7, 4, 2), generator=g)
    index[0, 0] = torch.tensor([0, 19])  # corner cells exercise the zero padding
    b = torch.randint(0, 2, (7, 1), generator=g)
    s = torch.randint(0, 3, (7, 4), generator=g)
    got = enc.at_cells(enc.pillar_map(radar), b, s, index)
    want = dense[b.expand(7, 4), s, :, index[..., 0], index[..., 1]]
    torch.testing.assert_close(got, want)


def test_only_the_configured_features_are_read():
    enc = encoder()
    radar = history()
    base = enc.dense(radar)
    other = HistoryRadar(radar.points.clone(), radar.point_frame, 2, 3, USED)
    other.points[:, USED.index("time")] += 5.0
    assert torch.equal(enc.dense(other), base)
    other.points[:, USED.index("rcs")] += 5.0
    assert not torch.allclose(enc.dense(other), base)


def test_config_errors_name_stage2_keys():
    with pytest.raises(ConfigError, match="radar_encoder.features.*power"):
        RadarAwareEncoder(RadarAwareConfig(features=["x", "y", "z", "power"]), USED, GRID, 12)
    with pytest.raises(ConfigError, match="model.stage2.radar_encoder.features.*x, y and z"):
        RadarAwareEncoder(RadarAwareConfig(features=["rcs"]), USED, GRID, 12)
    with pytest.raises(ValueError, match="odd"):
        RadarAwareConfig(context_kernel=2)
    with pytest.raises(ValueError, match="differ"):
        encoder().pillar_map(HistoryRadar(torch.zeros(0, 3), torch.zeros(0, dtype=torch.long), 1, 1, ("x", "y", "z")))


def test_frame_map_is_the_frames_slot_of_the_pillar_map():
    """Streaming computes each frame's pillar map once (frame_map); in eval it is that frame's slot of the map of
    all, bit for bit (the cache's training samples and streaming give the same numbers); training encodes the
    batch at once (BN's batch statistics), the same values up to rounding."""
    enc = encoder()
    radar = history(seed=2, B=1, S=3, P=3000)
    together = enc.pillar_map(radar)  # [1, 3, C_r, H, W]
    for slot in range(3):
        alone = enc.frame_map(radar.points[radar.point_frame == slot], USED)
        assert torch.equal(alone, together[0, slot])
        assert alone.abs().sum() > 0
    enc.train()
    for m in enc.modules():  # batch statistics aside, the one-pass path computes the same map
        if isinstance(m, torch.nn.BatchNorm1d):
            m.eval()
    torch.testing.assert_close(enc.pillar_map(radar), together)
