"""The same seed gives the same weights, whether frames are loaded in the main process or by workers."""

from __future__ import annotations

import torch

from m3det import config
from m3det.engine.checkpoint import read_checkpoint
from m3det.engine.train import train

RUN = ["training.epochs=1", "training.val_every=10"]


def test_worker_processes_do_not_change_the_training(tiny_data, tmp_path):
    runs = {}
    for workers in (0, 2):
        cfg = config.load("tiny", [*RUN, f"training.num_workers={workers}"])
        train(cfg, tiny_data, tmp_path / f"w{workers}", progress=False, print_summary=False)
        runs[workers] = read_checkpoint(tmp_path / f"w{workers}" / "checkpoints" / "last.pt")["model"]
    for k, v in runs[0].items():
        assert torch.equal(v, runs[2][k]), k


def test_another_seed_gives_another_run(tiny_data, tmp_path):
    states = []
    for seed in (0, 1):
        cfg = config.load("tiny", [*RUN, f"training.seed={seed}", "training.max_steps=1"])
        train(cfg, tiny_data, tmp_path / f"s{seed}", progress=False, print_summary=False)
        states.append(read_checkpoint(tmp_path / f"s{seed}" / "checkpoints" / "last.pt")["model"])
    assert any(not torch.equal(v, states[1][k]) for k, v in states[0].items() if v.is_floating_point())


def test_two_threads_train_the_same_weights_twice(tiny_data, tmp_path):
    """The demo trains with two torch threads: a fixed thread count still gives the same weights run to run."""
    runs = []
    before = torch.get_num_threads()
    try:
        for k in range(2):
            cfg = config.load("tiny", [*RUN, "training.num_threads=2", "training.max_steps=6"])
            train(cfg, tiny_data, tmp_path / f"t{k}", progress=False, print_summary=False)
            runs.append(read_checkpoint(tmp_path / f"t{k}" / "checkpoints" / "last.pt")["model"])
    finally:
        torch.set_num_threads(before)
    assert any(v.is_floating_point() and v.abs().sum() > 0 for v in runs[0].values())
    for k, v in runs[0].items():
        assert torch.equal(v, runs[1][k]), k
