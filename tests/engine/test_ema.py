"""training.ema_decay: the weight average (hand-computed), constants kept bit for bit, the trainer's use of it
(validation and ``model`` hold the average, ``train_model`` the training weights)."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from m3det.cli import main
from m3det.engine.checkpoint import read_checkpoint
from m3det.engine.ema import ModelEMA, ema_decay_at


def test_ema_by_hand():
    lin = nn.Linear(1, 1, bias=False)
    frozen = nn.Linear(1, 1)
    frozen.requires_grad_(False)
    model = nn.Sequential(lin, frozen, nn.BatchNorm1d(1))
    with torch.no_grad():
        lin.weight.fill_(1.0)
        frozen.weight.fill_(0.1)  # 0.1 is not exact in binary: lerp must still leave it untouched
    ema = ModelEMA(model, decay=0.9)
    with torch.no_grad():
        lin.weight.fill_(3.0)
    ema.update(model)  # decay min(0.9, 2 / 11)
    d1 = 2 / 11
    assert ema_decay_at(0.9, 1) == pytest.approx(d1) and ema_decay_at(0.9, 1000) == 0.9
    torch.testing.assert_close(ema.module[0].weight, torch.tensor([[d1 * 1 + (1 - d1) * 3]]))
    with torch.no_grad():
        lin.weight.fill_(5.0)
        model[2].num_batches_tracked.fill_(7)
    ema.update(model)  # decay 3 / 12
    d2 = 3 / 12
    want = d2 * (d1 * 1 + (1 - d1) * 3) + (1 - d2) * 5
    torch.testing.assert_close(ema.module[0].weight, torch.tensor([[want]]))
    assert torch.equal(ema.module[1].weight, frozen.weight) and torch.equal(ema.module[1].bias, frozen.bias)
    assert int(ema.module[2].num_batches_tracked) == 7  # integer entries are copied
    assert not ema.module.training and not any(p.requires_grad for p in ema.module.parameters())
    again = ModelEMA(model, decay=0.9)
    again.load_state_dict(ema.state_dict())
    assert again.updates == 2 and torch.equal(again.module[0].weight, ema.module[0].weight)
    with pytest.raises(ValueError, match="decay"):
        ModelEMA(model, 1.0)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    from m3det.data.synthetic.config import SynthConfig
    from m3det.data.synthetic.generate import generate

    root = tmp_path_factory.mktemp("ema") / "synth"
    generate(SynthConfig(clips=2, frames=5, seed=11, image_width=640, image_height=400), root)
    return root


def _train(data, out, steps, *more):
    sets = [f"training.max_steps={steps}", "training.epochs=2", "training.batch_size=2", "training.ema_decay=0.5",
            "training.num_threads=1", "training.val_every=10", *more]
    args = ["train", "--config", "tiny", "--stage", "stage1", "--data", str(data), "--out", str(out), "--no-progress"]
    return main(args + [a for s in sets for a in ("--set", s)])


def test_trainer_saves_the_average_beside_the_training_weights(data, tmp_path, capsys):
    assert _train(data, tmp_path / "a", 4) == 0
    ck = read_checkpoint(tmp_path / "a" / "checkpoints" / "last.pt", map_location="cpu")
    assert ck["ema_updates"] == 4
    differs = [k for k in ck["model"] if ck["model"][k].is_floating_point()
               and not torch.equal(ck["model"][k], ck["train_model"][k])]
    assert differs  # the average is not the training weights
    # (test_resume.py kills an EMA run mid-epoch and resumes it exactly.) Resuming without the EMA is refused:
    cfg_file = tmp_path / "a" / "config.yaml"
    cfg_file.write_text(cfg_file.read_text().replace("ema_decay: 0.5", "ema_decay: 0.0"))
    capsys.readouterr()
    rc = main(["train", "--resume", str(tmp_path / "a"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc != 0 and "training.ema_decay" in err and len(err.strip().splitlines()) == 1
