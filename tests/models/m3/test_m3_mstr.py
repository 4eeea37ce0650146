"""MSTR: time encoding + masked multi-head attention over a trajectory's steps, residual, mean of valid steps."""

import math

import pytest
import torch

from m3det.errors import ConfigError
from m3det.models.m3.mstr import MSTR


def manual_mstr(m: MSTR, x: torch.Tensor, t: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """One trajectory ``[n, C]``, written from the formulas with the module's weights."""
    mlp = m.time.mlp
    p_t = torch.relu(t[:, None] * mlp[0].weight[:, 0] + mlp[0].bias) @ mlp[2].weight.T + mlp[2].bias
    xs = x + p_t
    a = m.attention
    C = x.shape[1]
    heads = a.num_heads
    D = C // heads
    Wq, Wk, Wv = a.in_proj_weight.split(C)
    bq, bk, bv = a.in_proj_bias.split(C)
    q, k, v = xs @ Wq.T + bq, xs @ Wk.T + bk, xs @ Wv.T + bv
    out = torch.zeros_like(xs)
    for h in range(heads):
        sl = slice(h * D, (h + 1) * D)
        s = q[:, sl] @ k[:, sl].T / math.sqrt(D)
        s[:, ~valid] = float("-inf")
        out[:, sl] = s.softmax(-1) @ v[:, sl]
    attn = out @ a.out_proj.weight.T + a.out_proj.bias
    return (xs + attn)[valid].mean(0)


def test_matches_the_formula():
    torch.manual_seed(0)
    m = MSTR(8, 2).double()
    x = torch.randn(3, 5, 8, dtype=torch.float64)
    t = -0.1 * torch.arange(5, dtype=torch.float64).flip(0).expand(3, 5)
    valid = torch.tensor([[1, 1, 1, 1, 1], [0, 1, 0, 1, 1], [0, 0, 0, 0, 1]], dtype=torch.bool)
    out = m(x, t, valid)
    assert out.shape == (3, 8)
    for r in range(3):
        torch.testing.assert_close(out[r], manual_mstr(m, x[r], t[r], valid[r]))


def test_an_invalid_frame_is_the_same_as_no_frame():
    torch.manual_seed(1)
    m = MSTR(8, 4).double()
    x = torch.randn(2, 4, 8, dtype=torch.float64)
    t = torch.tensor([[-0.3, -0.2, -0.1, 0.0]] * 2, dtype=torch.float64)
    valid = torch.tensor([[True, False, True, True], [True, True, True, True]])
    garbage = x.clone()
    garbage[0, 1] = float("nan")
    t2 = t.clone()
    t2[0, 1] = float("nan")
    out = m(garbage, t2, valid)
    dropped = m(x[:1, [0, 2, 3]], t[:1, [0, 2, 3]], torch.ones(1, 3, dtype=torch.bool))
    torch.testing.assert_close(out[0], dropped[0])
    torch.testing.assert_close(out[1], m(x[1:], t[1:], valid[1:])[0])


def test_order_of_steps_does_not_matter_only_their_times():
    torch.manual_seed(2)
    m = MSTR(8, 2).double()
    x = torch.randn(1, 5, 8, dtype=torch.float64)
    t = torch.tensor([[-0.4, -0.3, -0.2, -0.1, 0.0]], dtype=torch.float64)
    valid = torch.tensor([[True, True, False, True, True]])
    perm = torch.tensor([3, 0, 4, 2, 1])
    torch.testing.assert_close(m(x[:, perm], t[:, perm], valid[:, perm]), m(x, t, valid))
    # ...while the time offsets do matter.
    assert not torch.allclose(m(x, t.flip(1), valid), m(x, t, valid))


def test_without_valid_steps_and_without_attention():
    m = MSTR(4, 2)
    out = m(torch.randn(2, 3, 4), torch.zeros(2, 3), torch.tensor([[False] * 3, [True, False, True]]))
    assert torch.all(out[0] == 0) and torch.isfinite(out).all()
    plain = MSTR(4, 3, attention=False)  # heads need not divide C without attention
    x = torch.tensor([[[1.0, 2, 3, 4], [9.0, 9, 9, 9], [3.0, 4, 5, 6]]])
    assert plain(x, torch.zeros(1, 3), torch.tensor([[True, False, True]]))[0].tolist() == [2.0, 3.0, 4.0, 5.0]
    assert sum(p.numel() for p in plain.parameters()) == 0
    assert m(torch.zeros(0, 3, 4), torch.zeros(0, 3), torch.zeros(0, 3, dtype=torch.bool)).shape == (0, 4)
    with pytest.raises(ConfigError, match="mstr_heads"):
        MSTR(6, 4)


def test_half_precision_features_do_not_overflow_the_attention():
    """Large half-precision features (AMP): the attention runs in float32, as the fused kernel accumulates."""
    torch.manual_seed(3)
    m = MSTR(8, 2)
    x = 200 * torch.randn(4, 5, 8)
    t = -0.1 * torch.arange(5.0).flip(0).expand(4, 5)
    valid = torch.tensor([[True] * 5, [False, True, True, False, True], [False] * 5, [True] + [False] * 4])
    want = m(x, t, valid)
    got = m.half()(x.half(), t.half(), valid)
    assert got.dtype == torch.float16 and torch.isfinite(got).all()
    torch.testing.assert_close(got.float(), want, rtol=2e-2, atol=2.0)
    assert torch.all(got[2] == 0)


def test_a_group_of_modules_is_each_module_on_its_own():
    """mstr_group (stage 2's two branches in one batch of operations): each output is its own module's formula,
    with modules of different weights, one without attention, and one of another head count (its own group)."""
    from m3det.models.m3.mstr import mstr_group

    torch.manual_seed(1)
    mods = [MSTR(8, 2).double(), MSTR(8, 2).double(), MSTR(8, 2, attention=False).double(), MSTR(8, 4).double()]
    xs = [torch.randn(3, 5, 8, dtype=torch.float64) for _ in mods]
    t = -0.1 * torch.arange(5, dtype=torch.float64).flip(0).expand(3, 5)
    valid = torch.tensor([[1, 1, 1, 1, 1], [0, 1, 0, 1, 1], [0, 0, 0, 0, 0]], dtype=torch.bool)
    for subset in ([0, 1], [0, 1, 2, 3], [3, 1]):
        out = mstr_group([mods[i] for i in subset], [xs[i] for i in subset], t, valid)
        for i, y in zip(subset, out):
            assert y.shape == (3, 8)
            torch.testing.assert_close(y[2], torch.zeros(8, dtype=torch.float64))  # no valid step
            for r in range(2):
                want = (xs[i][r][valid[r]].mean(0) if mods[i].attention is None
                        else manual_mstr(mods[i], xs[i][r], t[r], valid[r]))
                torch.testing.assert_close(y[r], want)
    assert mstr_group(mods[:2], [x[:0] for x in xs[:2]], t[:0], valid[:0])[0].shape == (0, 8)


def test_step_scores_enter_through_the_time_encoding_at_valid_steps_only():
    """``step_score``: the time encoding reads (time offset, score); scores of invalid steps change nothing, those of
    valid steps do; without the switch the module has the paper's 1-input encoding and ignores scores."""
    torch.manual_seed(3)
    m = MSTR(8, 2, step_score=True).double()
    assert m.time.mlp[0].in_features == 2
    x = torch.randn(2, 4, 8, dtype=torch.float64)
    t = torch.tensor([[-0.3, -0.2, -0.1, 0.0]] * 2, dtype=torch.float64)
    valid = torch.tensor([[True, False, True, True], [True, True, True, True]])
    score = torch.tensor([[0.9, 0.5, 0.01, 0.7], [0.2, 0.3, 0.4, 0.5]], dtype=torch.float64)
    out = m(x, t, valid, score)
    # by hand for trajectory 1: the encoding is the MLP of the (t, score) pairs, then the plain MSTR formula
    mlp = m.time.mlp
    p_t = torch.relu(torch.stack([t[1], score[1]], -1) @ mlp[0].weight.T + mlp[0].bias) @ mlp[2].weight.T + mlp[2].bias
    zero_time = MSTR(8, 2).double()
    zero_time.attention.load_state_dict(m.attention.state_dict())
    for layer in zero_time.time.mlp:
        if isinstance(layer, torch.nn.Linear):
            torch.nn.init.zeros_(layer.weight)
            torch.nn.init.zeros_(layer.bias)
    torch.testing.assert_close(out[1], manual_mstr(zero_time, x[1] + p_t, t[1], valid[1]))
    other = score.clone()
    other[0, 1] = float("nan")  # an invalid step: any value
    torch.testing.assert_close(m(x, t, valid, other), out)
    other[0, 2] = 0.95  # a valid step coasted at 0.01 now seen at 0.95
    assert not torch.allclose(m(x, t, valid, other)[0], out[0])
    with pytest.raises(ValueError, match="step_score"):
        m(x, t, valid)
    from m3det.config import load

    with pytest.raises(ConfigError, match="step_score needs use_mstr"):
        load("synthetic", ["model.stage2.step_score=true", "model.stage2.use_mstr=false"])
    plain = MSTR(8, 2).double()
    assert plain.time.mlp[0].in_features == 1
    torch.testing.assert_close(plain(x, t, valid, score), plain(x, t, valid))
