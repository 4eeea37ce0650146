"""Shared set-up of the stage-2 tests: tiny synthetic clips, a stage-1 checkpoint that finds (random) objects, and
an untrained stage-2 checkpoint whose temporal features reach the output.

Stage 1 is untrained: ``model.head.init_prior`` 0.2 makes every anchor score about 0.2, so each frame gives
``nms_post_max`` detections (overlapping ones kept by a loose NMS, so tracks get several candidates) and the
tracker builds multi-frame tracks from them. Stage 2's fusion starts at random (``fusion_identity_init: false``)
so that its output depends on the history crops and records. float32 storage and stage 1 over one frame at a
time in the cache (``training.eval_batch_size: 1``) make the cache's numbers bit-identical to streaming's.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import torch

from m3det import config
from m3det.engine.checkpoint import save_checkpoint

SYNTH = {"clips": 2, "frames": 12, "seed": 0, "image_width": 640, "image_height": 400}
"""``m3det synth --clips 2 --frames 12 --seed 0``: clip synth_000 is the train split, synth_001 the val split."""
OVERRIDES = [
    "model.head.init_prior=0.2", "model.head.nms_pre_max=48", "model.head.nms_post_max=12",
    "model.head.nms_threshold=0.3", "model.stage2.fusion_identity_init=false", "cache.dtype=float32",
    "training.eval_batch_size=1", "training.num_threads=1", "training.val_every=10", "training.log_every=1",
    "tracking.birth_score_threshold=0",  # the ~0.2 detections start tracks (the default 0.3 is for trained models)
]


def stage2_cfg(*more: str):
    return config.load("tiny", [*OVERRIDES, *more])


@dataclass(frozen=True)
class World:
    data: Path
    stage1: Path
    """A stage-1 checkpoint (untrained weights, seed 0)."""
    stage2: Path
    """A stage-2 checkpoint: the stage-1 weights above and an untrained stage 2 (seed 1)."""


@functools.lru_cache(maxsize=None)
def make_world(root: Path) -> World:
    """Build (once per root) the data and checkpoints."""
    from m3det.data.synthetic.config import SynthConfig
    from m3det.data.synthetic.generate import generate
    from m3det.engine.stream import M3Detector
    from m3det.models.baseline import build_detector

    root.mkdir(parents=True, exist_ok=True)
    data = root / "synth"
    generate(SynthConfig(**SYNTH), data, overwrite=True)
    cfg = stage2_cfg()
    torch.manual_seed(0)
    stage1 = build_detector(cfg)
    s1 = save_checkpoint(root / "stage1.pt", {"stage": "stage1", "model": stage1.state_dict(),
                                              "config": config.dump(cfg)})
    torch.manual_seed(1)
    model = M3Detector(cfg)
    model.load_stage1(stage1.state_dict())
    s2 = save_checkpoint(root / "stage2.pt", {"stage": "stage2", "model": model.state_dict(),
                                              "config": config.dump(cfg)})
    return World(data, s1, s2)


def restore_stage2(world: World, *more: str):
    """The stage-2 checkpoint as an :class:`~m3det.engine.stream.M3Detector` (CPU, eval mode) and its config."""
    from m3det.engine.restore import restore_model

    cfg = stage2_cfg(*more)
    return restore_model(cfg, world.stage2, torch.device("cpu")).model, cfg
