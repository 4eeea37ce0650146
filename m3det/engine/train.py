"""Training, in one process or under ``torchrun`` (DDP), with exact resume.

The loop (per optimiser step): load the rank's batch of the epoch's seeded order
(:class:`~m3det.engine.sampler.EpochBatchSampler`), forward with AMP where configured, backward, unscale, clip
the gradient norm to ``training.grad_clip``, AdamW step, scheduler step. Every ``training.log_every`` steps a
``train`` record (losses averaged over the ranks) goes to ``metrics.jsonl``; every ``training.val_every``
epochs (and after the last) rank 0 scores the validation split (:mod:`m3det.engine.evaluate`), writes a ``val``
record, updates ``best.pt`` when the 3D mAP improved, then ``last.pt``, and redraws ``curves.png``.

Exact resume: a checkpoint records the epoch, the batches done in it, the global step, every optimiser /
scheduler / scaler state and the RNG states. The data order and each frame's augmentation depend only on
(seed, epoch, index), so a resumed run skips the batches already done and continues bit for bit (on the CPU).
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn
from tqdm import tqdm

from m3det import config as config_mod
from m3det.config import Config
from m3det.data.pipeline import Pipeline
from m3det.data.registry import open_dataset
from m3det.engine import distributed as D
from m3det.engine.amp import autocast_context, check_amp, make_grad_scaler
from m3det.engine.checkpoint import (capture_rng, load_model_state, read_checkpoint, remove_stale_temps, restore_rng,
                                    save_checkpoint)
from m3det.engine.ema import ModelEMA
from m3det.engine.evaluate import EvalReport, evaluate_split
from m3det.engine.frames import FrameDataset, SkipLog, make_loader
from m3det.engine.metrics_log import MetricsLog
from m3det.engine.optim import build_optimizer, build_scheduler
from m3det.engine.restore import expect_stage
from m3det.engine.run_dir import RunDir
from m3det.engine.sampler import EpochBatchSampler
from m3det.engine.stages import Stage, get_stage
from m3det.engine.summary import format_summary
from m3det.errors import ConfigError
from m3det.io import atomic_write_json, atomic_write_text

__all__ = ["BEST_METRIC", "TrainResult", "train", "freeze_batchnorm", "load_run_config"]

BEST_METRIC = "mAP_3d"
"""Validation number that picks ``best.pt`` (VoD: entire annotated area, 3D, R11)."""
LOSS_FIELDS = ("total", "loc", "cls", "dir", "num_positives")


@dataclass
class TrainResult:
    """What a finished (or already complete) run reports; also written to ``summary.json``."""

    run_dir: Path
    stage: str
    world_size: int
    device: str
    epochs_done: int
    epochs: int
    steps: int
    steps_per_epoch: int
    batch_size: int
    seconds: float
    train_frames: int
    val_frames: int
    last_losses: dict[str, float] = field(default_factory=dict)
    last_val: dict | None = None
    best: dict | None = None
    skipped: dict = field(default_factory=dict)
    skipped_lines: list[str] = field(default_factory=list)
    resumed_from_step: int | None = None

    def as_dict(self) -> dict:
        d = {k: v for k, v in self.__dict__.items() if k != "skipped_lines"}
        d["run_dir"] = str(self.run_dir)
        return d


def freeze_batchnorm(model: nn.Module) -> int:
    """Put every BatchNorm in eval mode (running statistics used and kept); returns how many."""
    n = 0
    for m in model.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            m.eval()
            n += 1
    return n


def load_run_config(run_dir: str | Path) -> tuple[Config, dict]:
    """The resolved config and ``run.json`` of an existing run folder (for ``--resume``)."""
    rd = RunDir(Path(run_dir))
    info = rd.read_run_info()
    return config_mod.load(rd.config), info


def _set_train_mode(model: nn.Module, freeze_bn: bool) -> None:
    model.train()
    if freeze_bn:
        freeze_batchnorm(model)


class _Trainer:
    def __init__(self, cfg: Config, data_root: str | Path, run_dir: str | Path, stage: Stage, resume: bool,
                 device: str | None, progress: bool, inputs: dict | None = None):
        self.cfg, self.stage, self.resume, self.progress = cfg, stage, resume, progress
        self.inputs = {k: v for k, v in (inputs or {}).items() if v is not None}
        self.data_root = Path(data_root).resolve()
        self.rd = RunDir(Path(run_dir))
        self.ctx = D.init_distributed(device)
        self.t = cfg.training
        if self.t.num_threads:
            torch.set_num_threads(self.t.num_threads)
        check_amp(self.t.amp, self.ctx.device)
        if self.t.sync_bn and self.t.freeze_bn:
            raise ConfigError("training.sync_bn and training.freeze_bn exclude each other")
        if not resume and self.rd.has_run():
            raise ConfigError(f"--out {self.rd.root}: already holds a run; continue it with --resume "
                              f"{self.rd.root} or choose another --out")

    # -------------------------------------------------------------------------------------------- setup
    def setup(self) -> None:
        cfg, t, ctx = self.cfg, self.t, self.ctx
        pipeline_probe = Pipeline(cfg, train=True)
        self.ds = open_dataset(self.data_root, cfg, load_images=pipeline_probe.use_camera)
        self.train_ids = self.ds.frame_ids(t.train_split, non_empty=True)
        self.val_ids = self.ds.frame_ids(t.val_split)  # may be empty: no validation then
        self.train_set = FrameDataset(self.ds, self.train_ids, pipeline_probe, t.seed, labels_for="to train on")

        torch.manual_seed(t.seed)
        model = self.stage.build_model(cfg)
        if self.inputs.get("init") and not self.resume:  # fine-tuning: weights only, a fresh optimiser and schedule
            init = read_checkpoint(self.inputs["init"], map_location="cpu")
            expect_stage(init, self.inputs["init"], self.stage.name, "--init")
            load_model_state(model, init["model"], source=str(self.inputs["init"]))
        if self.stage.training_set is not None:  # stage 2: samples and frozen stage-1 weights from its cache
            self.train_set = self.stage.training_set(cfg, self.ds, self.train_ids, model, self.inputs)
        self.model = D.wrap_model(model, ctx, t.sync_bn)
        self.bare = D.unwrap(self.model)
        self.ema = ModelEMA(self.bare, t.ema_decay) if t.ema_decay > 0 else None
        self.optimizer = build_optimizer(self.bare, t)
        self.steps_per_epoch = EpochBatchSampler.batches_per_epoch(len(self.train_ids), t.batch_size, ctx.world_size)
        self.epochs = self.stage.epochs(cfg)
        total = self.epochs * self.steps_per_epoch
        self.total_steps = min(total, t.max_steps) if t.max_steps else total
        self.scheduler = build_scheduler(self.optimizer, t, self.total_steps)
        self.scaler = make_grad_scaler(t.amp, ctx.device)
        self.skip = SkipLog(cfg.data.on_error)
        self.log = MetricsLog(self.rd.metrics) if ctx.is_main else None

        self.epoch, self.step_in_epoch, self.global_step = 0, 0, 0
        self.best: dict | None = None
        self.last_val: dict | None = None
        self.last_losses: dict[str, float] = {}
        self.elapsed_before = 0.0
        self.resumed_from: int | None = None
        if ctx.is_main:
            remove_stale_temps(self.rd.checkpoints)
        if self.resume:
            self._load_last()
        elif ctx.is_main:
            self.rd.root.mkdir(parents=True, exist_ok=True)
            atomic_write_text(self.rd.config, config_mod.dump(cfg))
            self.rd.write_run_info({"stage": self.stage.name, "data": str(self.data_root),
                                    "world_size": ctx.world_size, "batch_size": t.batch_size,
                                    "device": ctx.device.type, **{k: str(v) for k, v in self.inputs.items()}})
        D.barrier(ctx)

    def _load_last(self) -> None:
        ckpt = read_checkpoint(self.rd.last, map_location=self.ctx.device)
        if ckpt.get("stage") != self.stage.name:
            raise ConfigError(f"--resume: {self.rd.last} is a {ckpt.get('stage')} checkpoint, not {self.stage.name}")
        world = ckpt.get("world_size")
        if world != self.ctx.world_size:
            raise ConfigError(f"--resume: the run was trained by {world} process(es); resume it with the same "
                              f"number (this is {self.ctx.world_size})")
        if (self.ema is not None) != ("train_model" in ckpt):
            raise ConfigError(f"--resume: {self.rd.last} was trained with training.ema_decay "
                              f"{'> 0' if 'train_model' in ckpt else '0'}; resume it with the same setting")
        load_model_state(self.bare, ckpt.get("train_model", ckpt["model"]), source=str(self.rd.last))
        if self.ema is not None:
            self.ema.load_state_dict({"module": ckpt["model"], "updates": ckpt["ema_updates"]})
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.scheduler.load_state_dict(ckpt["scheduler"])
        self.scaler.load_state_dict(ckpt["scaler"])
        restore_rng(ckpt["rng"])
        self.epoch, self.step_in_epoch = int(ckpt["epoch"]), int(ckpt["step_in_epoch"])
        self.global_step = int(ckpt["global_step"])
        self.best, self.last_val = ckpt.get("best"), ckpt.get("last_val")
        self.last_losses = dict(ckpt.get("last_losses") or {})
        self.elapsed_before = float(ckpt.get("elapsed_s", 0.0))
        self.resumed_from = self.global_step
        if self.log is not None:
            self.log.truncate_after(self.global_step)

    # ------------------------------------------------------------------------------------- checkpoints
    @property
    def evaluated(self) -> nn.Module:
        """The weights that validation scores and checkpoints offer as ``model``: the EMA when it is on."""
        return self.bare if self.ema is None else self.ema.module

    def _payload(self) -> dict:
        extra = {} if self.ema is None else {"train_model": self.bare.state_dict(), "ema_updates": self.ema.updates}
        return {
            "stage": self.stage.name, "model": self.evaluated.state_dict(), **extra,
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(), "scaler": self.scaler.state_dict(), "rng": capture_rng(),
            "epoch": self.epoch, "step_in_epoch": self.step_in_epoch, "global_step": self.global_step,
            "best": self.best, "last_val": self.last_val, "last_losses": self.last_losses,
            "elapsed_s": self.elapsed(), "world_size": self.ctx.world_size, "batch_size": self.t.batch_size,
            "config": config_mod.dump(self.cfg),
        }

    def _save(self, best: bool = False) -> None:
        if not self.ctx.is_main:
            return
        payload = self._payload()
        save_checkpoint(self.rd.last, payload)
        if best:
            save_checkpoint(self.rd.best, payload)

    def elapsed(self) -> float:
        return self.elapsed_before + (time.perf_counter() - self.t0)

    # -------------------------------------------------------------------------------------------- steps
    def _step(self, batch) -> dict[str, float]:
        t, ctx = self.t, self.ctx
        with autocast_context(t.amp, ctx.device):
            losses = self.stage.losses(self.model, batch)
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(losses.total).backward()
        self.scaler.unscale_(self.optimizer)
        grad_norm = torch.nn.utils.clip_grad_norm_(self.bare.parameters(), t.grad_clip)
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.scheduler.step()
        if self.ema is not None:
            self.ema.update(self.bare)
        vals = losses.as_floats()
        vals["grad_norm"] = float(grad_norm)
        return vals

    def _mean_over_ranks(self, vals: dict[str, float]) -> dict[str, float]:
        if not self.ctx.distributed:
            return vals
        keys = sorted(vals)
        tensor = torch.tensor([vals[k] for k in keys], dtype=torch.float64,
                              device=self.ctx.device if self.ctx.backend == "nccl" else torch.device("cpu"))
        torch.distributed.all_reduce(tensor)
        return {k: float(v) / self.ctx.world_size for k, v in zip(keys, tensor.tolist())}

    def _empty_somewhere(self, size: int) -> bool:
        """True when this rank's batch (or, under DDP, any rank's) lost every frame to ``on_error: skip``."""
        if self.skip.policy != "skip":
            return size == 0
        return D.all_reduce_sum(1 if size == 0 else 0, self.ctx) > 0

    # ------------------------------------------------------------------------------------------ validate
    def _validate(self) -> dict | None:
        report: EvalReport | None = None
        if self.ctx.is_main and self.val_ids:
            report = evaluate_split(self.evaluated, self.ds, self.val_ids, self.cfg, self.ctx.device,
                                    self.rd.val_detections, self.stage.predict, progress=self.progress,
                                    desc=f"val epoch {self.epoch + 1}", owned=True)
            self.skip.merge(report.skipped)
        D.barrier(self.ctx)
        if report is None:
            return None
        rec = {"epoch": self.epoch + 1, "step": self.global_step, "frames": report.num_frames,
               "detections": report.num_detections, "seconds": round(report.seconds, 3),
               "protocol": report.score.protocol, **report.headline}
        self.log.write("val", **rec)
        return rec

    def _plot(self) -> None:
        if self.ctx.is_main:
            from m3det.viz.curves import plot_curves

            area = ", entire area" if self.cfg.evaluation.protocol == "vod" else ""
            plot_curves(self.log.records(), self.rd.curves, title=f"m3det {self.stage.name}: {self.cfg.name}",
                        val_title=f"validation ({self.cfg.evaluation.protocol} protocol{area})")

    # ---------------------------------------------------------------------------------------------- run
    def run(self) -> TrainResult:
        t, ctx = self.t, self.ctx
        self.t0 = time.perf_counter()
        bar = tqdm(total=self.total_steps, initial=self.global_step, desc=f"train {self.stage.name}",
                   disable=not (ctx.is_main and self.progress), dynamic_ncols=True, file=sys.stderr)
        window: list[dict[str, float]] = []
        stop = self.global_step >= self.total_steps
        while self.epoch < self.epochs and not stop:
            self.train_set.set_epoch(self.epoch)
            sampler = EpochBatchSampler(len(self.train_set), t.batch_size, t.seed, self.epoch, ctx.rank,
                                        ctx.world_size, start_batch=self.step_in_epoch)
            loader = make_loader(self.train_set, sampler, t.num_workers, t.seed + self.epoch)
            _set_train_mode(self.model, t.freeze_bn)
            for loaded in loader:
                self.skip.handle(loaded.errors)
                if self._empty_somewhere(loaded.size):
                    self.step_in_epoch += 1
                    continue
                window.append(self._step(loaded.batch.to(ctx.device)))
                self.global_step += 1
                self.step_in_epoch += 1
                end_of_epoch = self.step_in_epoch >= self.steps_per_epoch
                stop = self.global_step >= self.total_steps
                if self.global_step % t.log_every == 0 or end_of_epoch or stop:
                    self._log_train(window)
                    window = []
                bar.update(1)
                bar.set_postfix(epoch=f"{self.epoch + 1}/{self.epochs}", loss=f"{self.last_losses.get('total', 0):.3f}",
                                lr=f"{self.scheduler.get_last_lr()[0]:.2e}", refresh=False)
                if stop:
                    break
                if t.checkpoint_every and self.step_in_epoch % t.checkpoint_every == 0 and not end_of_epoch:
                    self._save()
            epoch_done = self.step_in_epoch >= self.steps_per_epoch
            last = stop or (epoch_done and self.epoch + 1 >= self.epochs)
            improved = False
            if last or (epoch_done and (self.epoch + 1) % t.val_every == 0):
                rec = self._validate()
                if rec is not None:
                    self.last_val = rec
                    if self.best is None or rec[BEST_METRIC] > self.best["value"]:
                        self.best = {"metric": BEST_METRIC, "value": rec[BEST_METRIC], "epoch": rec["epoch"],
                                     "step": rec["step"]}
                        improved = True
            if epoch_done:
                self.epoch += 1
                self.step_in_epoch = 0
            self._save(best=improved)
            self._plot()
        bar.close()
        return self._finish()

    def _log_train(self, window: list[dict[str, float]]) -> None:
        if not window:
            return
        mean = {k: sum(w[k] for w in window) / len(window) for k in window[0]}
        mean = self._mean_over_ranks(mean)
        self.last_losses = {k: mean[k] for k in LOSS_FIELDS}
        if self.log is not None:
            self.log.write("train", epoch=self.epoch + 1, step=self.global_step,
                           lr=self.scheduler.get_last_lr()[0], grad_norm=mean["grad_norm"],
                           elapsed_s=round(self.elapsed(), 3),
                           **{f"loss_{k}": mean[k] for k in ("total", "loc", "cls", "dir")},
                           num_positives=mean["num_positives"])

    def _finish(self) -> TrainResult:
        logs = D.all_gather_objects(self.skip, self.ctx)
        skip = SkipLog(self.skip.policy)
        for s in logs:
            skip.merge(s)
        result = TrainResult(
            run_dir=self.rd.root, stage=self.stage.name, world_size=self.ctx.world_size, device=str(self.ctx.device),
            epochs_done=self.epoch, epochs=self.epochs, steps=self.global_step, steps_per_epoch=self.steps_per_epoch,
            batch_size=self.t.batch_size, seconds=self.elapsed(), train_frames=len(self.train_ids),
            val_frames=len(self.val_ids), last_losses=self.last_losses, last_val=self.last_val, best=self.best,
            skipped=skip.as_dict(), skipped_lines=skip.report(), resumed_from_step=self.resumed_from)
        if self.ctx.is_main:
            atomic_write_json(self.rd.summary, result.as_dict())
        return result


def train(cfg: Config, data_root: str | Path, run_dir: str | Path, stage: str = "stage1", resume: bool = False,
          device: str | None = None, progress: bool = True, print_summary: bool = True,
          cache: str | Path | None = None, init: str | Path | None = None) -> TrainResult:
    """Train ``stage`` on ``data_root`` into ``run_dir`` (or continue it with ``resume``); rank 0 prints the summary.

    ``cache``: the stage-2 cache (``m3det cache``) that ``stage2`` trains from; recorded in ``run.json``.
    ``init``: a checkpoint of the same stage whose weights the model starts from (optimiser and schedule fresh);
    recorded in ``run.json``.

    Raises:
        ConfigError: ``run_dir`` already holds a run (without ``resume``), AMP or SyncBN on the CPU, a resume with
            another world size.
        DataError: a missing or empty training split, or a bad frame under ``data.on_error: raise``.
        CheckpointError: ``resume`` and the ``last`` checkpoint does not load.
    """
    inputs = {"cache": None if cache is None else Path(cache).resolve(),
              "init": None if init is None else Path(init).resolve()}
    trainer = _Trainer(cfg, data_root, run_dir, get_stage(stage), resume, device, progress, inputs)
    clean = False
    try:
        trainer.setup()
        result = trainer.run()
        if print_summary and trainer.ctx.is_main:
            print(format_summary(result))
        clean = True
        return result
    finally:
        D.shutdown(trainer.ctx, clean=clean)
