"""ConvFuser and SECOND+FPN shapes, and the build-time checks that turn bad grids / strides into ConfigErrors."""

from __future__ import annotations

import pytest
import torch

from m3det import config
from m3det.errors import ConfigError
from m3det.models.baseline import build_detector
from m3det.models.bev import ConvFuser, SecondFPN, check_bev_config


def test_conv_fuser_concatenates_then_convolves():
    torch.manual_seed(0)
    f = ConvFuser([3, 5], 7)
    bn = f.block[1]
    bn.running_mean.uniform_(-0.5, 0.5)
    bn.running_var.uniform_(0.5, 2.0)
    f.eval()
    a, b = torch.randn(2, 3, 16, 12), torch.randn(2, 5, 16, 12)
    out = f([a, b])
    assert out.shape == (2, 7, 16, 12)
    assert f.block[0].in_channels == 8 and f.block[0].bias is None
    # By hand: a 3 x 3 convolution of [a; b] (this order), eval-mode BN, ReLU.
    conv = torch.nn.functional.conv2d(torch.cat([a, b], 1), f.block[0].weight, padding=1)
    norm = ((conv - bn.running_mean[:, None, None]) / torch.sqrt(bn.running_var[:, None, None] + bn.eps)
            * bn.weight[:, None, None] + bn.bias[:, None, None])
    torch.testing.assert_close(out, torch.relu(norm))
    assert (out > 0).float().mean() > 0.2  # not a map of zeros
    assert not torch.allclose(f([b[:, :3], torch.cat([a, b[:, 3:]], 1)]), out)  # the order of the maps counts


@pytest.mark.parametrize("preset, c_out", [("vod", 384), ("synthetic", 96)])
def test_second_fpn_halves_the_grid(preset, c_out):
    cfg = config.load(preset)
    net = SecondFPN(cfg.model.bev, 16)
    out = net(torch.randn(1, 16, 64, 48))
    assert out.shape == (1, c_out, 32, 24)
    assert net.out_channels == c_out


def test_grid_not_divisible_by_the_strides():
    # 49.92 / 0.32 = 156 columns: divisible by 4 (what the config checks) but not by 2 x 2 x 2 = 8.
    cfg = config.load("synthetic", ["data.point_cloud_range=[0, -25.6, -3, 49.92, 25.6, 2]"])
    with pytest.raises(ConfigError, match=r"156 cols \(x\).*model\.bev\.layer_strides"):
        build_detector(cfg)


def test_upsample_strides_must_bring_every_level_to_f_g():
    cfg = config.load("synthetic", ["model.bev.upsample_strides=[1, 2, 2]"])
    with pytest.raises(ConfigError, match=r"model\.bev\.upsample_strides\.2: .*must be 4"):
        check_bev_config(cfg.model.bev, (160, 160))
    cfg = config.load("synthetic", ["model.bev.layer_strides=[1, 2, 2]", "model.bev.upsample_strides=[1, 1, 2]"])
    with pytest.raises(ConfigError, match=r"model\.bev\.upsample_strides\.0"):
        check_bev_config(cfg.model.bev, (160, 160))
