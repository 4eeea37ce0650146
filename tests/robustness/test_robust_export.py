"""``m3det export``: the exported stage-1 and stage-2 graphs give the PyTorch model's outputs.

The files are exported through the CLI from a checkpoint whose weights (BatchNorm statistics and the fusion
convolution included) are perturbed away from the initialisation, so that every branch changes the outputs. They
are then run here directly with onnxruntime / ``torch.jit.load`` on inputs the export never saw (other sizes, an
empty radar frame, a frame without trajectories) and compared with the model's own ``forward``.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import onnxruntime
import pytest
import torch

from m3det import config
from m3det.cli import main
from m3det.data.pipeline import Pipeline, collate
from m3det.data.registry import open_dataset
from m3det.engine.checkpoint import save_checkpoint
from m3det.engine.export import DEFAULT_TOLERANCE, Stage1Graph, Stage2Graph, stage1_example, stage2_example
from m3det.engine.stream import M3Detector
from m3det.structures import HistoryRadar, TrajectoryBatch

pytestmark = pytest.mark.filterwarnings("ignore:`torch.jit.load` is deprecated:DeprecationWarning")

TOL = DEFAULT_TOLERANCE
PERTURBATION = 0.05
"""Std of the noise added to every parameter and BN statistic of the checkpoint."""


def perturbed(model: torch.nn.Module, seed: int) -> torch.nn.Module:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(PERTURBATION * torch.randn(p.shape, generator=g))
        for m in model.modules():
            if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                m.running_mean.add_(PERTURBATION * torch.randn(m.running_mean.shape, generator=g))
                m.running_var.mul_(1 + PERTURBATION * torch.rand(m.running_var.shape, generator=g))
    return model.eval()


@pytest.fixture(scope="module")
def models():
    # An even number of MSTR heads (the paper's 4): eval-mode attention would take its fused kernel, which has no
    # ONNX export, unless the exporter keeps it off.
    cfg = config.load("tiny", ["model.stage2.mstr_heads=2"])
    torch.manual_seed(0)
    m3 = M3Detector(cfg)  # what a stage-2 checkpoint holds: stage 1 and stage 2
    perturbed(m3.stage1, 1)
    perturbed(m3.stage2, 2)
    return cfg, m3


@pytest.fixture(scope="module")
def exported(models, tmp_path_factory):
    """{(stage, format): (file, manifest)} exported by the CLI from checkpoints of the perturbed models."""
    cfg, m3 = models
    base = tmp_path_factory.mktemp("export")
    out = {}
    for stage, model in (("stage1", m3.stage1), ("stage2", m3)):
        ckpt = save_checkpoint(base / f"{stage}.pt", {"stage": stage, "model": model.state_dict(),
                                                      "config": config.dump(cfg)})
        for fmt in ("onnx", "torchscript"):
            path = base / f"{stage}.{fmt}"
            code = main(["export", "--checkpoint", str(ckpt), "--stage", stage, "--format", fmt, "--out", str(path)])
            assert code == 0
            out[stage, fmt] = path, json.loads(Path(str(path) + ".json").read_text())
    return out


def run_file(path: Path, fmt: str, graph, feeds: dict[str, torch.Tensor]) -> list[np.ndarray]:
    """The exported file on ``feeds``, run here without m3det's helpers."""
    if fmt == "onnx":
        session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        names = [i.name for i in session.get_inputs()]
        assert set(names) <= set(feeds)
        return session.run([o.name for o in session.get_outputs()], {n: feeds[n].numpy() for n in names})
    module = torch.jit.load(str(path))
    with torch.no_grad():
        return [o.numpy() for o in module(*(feeds[n] for n in graph.input_names))]


def assert_close(got: list[np.ndarray], want: list[torch.Tensor]) -> float:
    worst = 0.0
    for a, b in zip(got, want, strict=True):
        assert a.shape == tuple(b.shape)
        if a.size:
            worst = max(worst, float(np.abs(a - b.numpy()).max()))
    assert worst <= TOL
    return worst


@pytest.mark.parametrize("fmt", ["onnx", "torchscript"])
def test_manifest_reports_the_check(exported, fmt):
    for stage in ("stage1", "stage2"):
        _, manifest = exported[stage, fmt]
        assert manifest["ok"] and manifest["checked_examples"] == 2
        assert max(manifest["max_abs_diff"].values()) <= TOL
    assert exported["stage2", fmt][1]["outputs"]["temporal_global"][0] == "R"
    assert exported["stage1", fmt][1]["inputs"]["pillar_points"][0] == "P"


@pytest.mark.parametrize("fmt", ["onnx", "torchscript"])
def test_stage1_matches_pytorch_on_unseen_inputs(models, exported, fmt):
    cfg, m3 = models
    stage1 = m3.stage1
    graph = Stage1Graph(stage1)
    path, _ = exported["stage1", fmt]
    big = stage1_example(cfg, seed=11, batch_size=3, points_per_sample=333)
    empty = stage1_example(cfg, seed=12, batch_size=1, points_per_sample=0)  # a valid 0-point radar frame
    for batch in (big, empty):
        with torch.no_grad():
            out = stage1(batch, decode=False)
            want = [out.local_bev, out.global_bev, *vars(stage1.head(out.global_bev)).values()]
        assert_close(run_file(path, fmt, graph, graph.inputs(batch)), want)


def test_stage1_matches_pytorch_on_real_frames(models, exported, vod_root):
    cfg, m3 = models
    stage1 = m3.stage1
    ds = open_dataset(vod_root, cfg)
    pipe = Pipeline(cfg, train=False)
    batch = collate([pipe(ds.read(f)) for f in ds.frame_ids()])
    graph = Stage1Graph(stage1)
    with torch.no_grad():
        out = stage1(batch, decode=False)
        want = [out.local_bev, out.global_bev, *vars(stage1.head(out.global_bev)).values()]
    assert float(want[0].abs().max()) > 0  # the real frames light up the BEV
    for fmt in ("onnx", "torchscript"):
        assert_close(run_file(exported["stage1", fmt][0], fmt, graph, graph.inputs(batch)), want)


def _no_trajectories(ex, model):
    keep = torch.zeros(ex.traj.num_trajectories, dtype=torch.bool)
    traj = TrajectoryBatch(*(None if getattr(ex.traj, f) is None else getattr(ex.traj, f)[keep]
                             for f in TrajectoryBatch._TENSORS))
    C, H, W = model.spec.global_shape
    B = ex.current_global.shape[0]
    crops = model.crop(traj, torch.zeros(B, 1, C, H, W), torch.zeros(B, 1, model.spec.local_channels, 2 * H, 2 * W))
    return replace(ex, traj=traj, crops=crops)


@pytest.mark.parametrize("fmt", ["onnx", "torchscript"])
def test_stage2_matches_pytorch_on_unseen_inputs(models, exported, fmt):
    cfg, m3 = models
    stage2 = m3.stage2
    graph = Stage2Graph(stage2)
    path, _ = exported["stage2", fmt]
    ex = stage2_example(cfg, stage2, seed=21, batch_size=3, trajectories=13, points_per_frame=77)
    with torch.no_grad():
        pred = stage2(ex.current_global, ex.traj, ex.crops, ex.radar)
        temporal = stage2.temporal_features(ex.traj, ex.crops, ex.radar)
    got = run_file(path, fmt, graph, graph.inputs(ex))
    assert assert_close(got, [*vars(pred).values(), *temporal]) <= TOL
    assert all(float(t.abs().max()) > 0 for t in temporal)
    # the temporal features reach the head: without them the predictions differ
    with torch.no_grad():
        alone = stage2.head(torch.relu(stage2.fusion.norm(stage2.fusion.conv(torch.cat(
            [torch.zeros_like(ex.current_global)] * len(temporal) + [ex.current_global], 1)))))
    assert float((alone.cls_logits - pred.cls_logits).abs().max()) > 100 * TOL

    r = ex.radar  # a history without radar points, and a frame without trajectories
    for case in (replace(ex, radar=HistoryRadar(r.points[:0], r.point_frame[:0], r.batch_size, r.num_slots,
                                                r.point_features)), _no_trajectories(ex, stage2)):
        with torch.no_grad():
            want = list(vars(stage2(case.current_global, case.traj, case.crops, case.radar)).values())
        assert_close(run_file(path, fmt, graph, graph.inputs(case))[:3], want)


@pytest.mark.parametrize("stages, switches", [
    (["stage1", "stage2"], ["model.stage2.use_lga=false", "model.stage2.radar_guidance=false",
                            "model.stage2.multi_hypothesis=false", "model.stage2.position_embedding=false",
                            "model.camera.radar_depth_hint=false"]),
    (["stage2"], ["model.stage2.use_goa=false", "model.stage2.deformable_attention=false",
                  "model.stage2.use_mstr=false", "model.stage2.footprint_reprojection=false"]),
], ids=["goa_single_no_radar_no_hint", "lga_mean_window"])
def test_ablation_switches_export(tmp_path, capsys, stages, switches):
    sets = [a for s in switches for a in ("--set", s)]
    for stage in stages:
        out = tmp_path / f"{stage}.onnx"
        assert main(["export", "--config", "tiny", *sets, "--stage", stage, "--format", "onnx", "--out", str(out)]) == 0
        assert json.loads(Path(str(out) + ".json").read_text())["ok"]
    assert "max |exported - PyTorch| over 2 examples" in capsys.readouterr().out


def test_a_mismatch_fails_the_check(tmp_path, capsys, monkeypatch):
    """The check is not vacuous: a graph that drifts from the model by more than the tolerance exits 1."""
    forward = Stage2Graph.forward

    def drifted(self, *inputs):
        cls, *rest = forward(self, *inputs)
        return (cls + 10 * TOL, *rest)

    monkeypatch.setattr(Stage2Graph, "forward", drifted)
    code = main(["export", "--config", "tiny", "--stage", "stage2", "--format", "torchscript",
                 "--out", str(tmp_path / "s2.pt")])
    assert code == 1
    assert "check failed: cls_logits differs by" in capsys.readouterr().err
    assert not json.loads((tmp_path / "s2.pt.json").read_text())["ok"]


@pytest.mark.parametrize("argv, problem", [
    (["--stage", "stage1", "--format", "onnx", "--set", "model.detector=radar_only"],
     "model.detector: radar_only is not exported"),
    (["--stage", "stage2", "--format", "torchscript", "--data", "."], "--data: real frames are used for stage 1"),
    (["--stage", "stage1", "--format", "torchscript", "--set", "data.image_size=null"],
     "data.image_size: must be set to export"),
], ids=["radar_only", "data_for_stage2", "no_image_size"])
def test_what_cannot_be_exported_is_one_line(tmp_path, capsys, argv, problem):
    code = main(["export", "--config", "tiny", "--out", str(tmp_path / "x"), *argv])
    err = capsys.readouterr().err
    assert code == 2 and len(err.splitlines()) == 1 and problem in err
    assert not (tmp_path / "x").exists()


def test_checkpoint_of_another_stage_is_one_line(models, tmp_path, capsys):
    cfg, m3 = models
    ckpt = save_checkpoint(tmp_path / "s1.pt", {"stage": "stage1", "model": m3.stage1.state_dict(),
                                                "config": config.dump(cfg)})
    code = main(["export", "--checkpoint", str(ckpt), "--stage", "stage2", "--format", "torchscript",
                 "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert code == 2 and err.splitlines() == [
        f"m3det export: error: --checkpoint {ckpt}: this is a stage1 checkpoint; pass a stage2 one"]


def test_missing_onnx_is_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(__import__("sys").modules, "onnx", None)  # import onnx now raises ImportError
    code = main(["export", "--config", "tiny", "--stage", "stage1", "--format", "onnx", "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert code == 2 and len(err.splitlines()) == 1
    assert "needs the onnx and onnxruntime packages" in err and "pip install 'm3det[export]'" in err


@pytest.mark.parametrize("switch", ["model.stage2.fusion_scope=tracks", "model.stage2.fusion_current=false",
                                    "model.stage2.step_score=true"])
def test_stage2_fusion_options_export(tmp_path, switch):
    """The fusion only near the tracks (the synthetic preset's scope), the fusion without F_G,t in its concatenation
    and MSTR reading the step scores export as the model computes them (trained-looking weights: the residual block
    is not zero)."""
    from m3det.engine.export import export_stage

    cfg = config.load("tiny", ["model.stage2.mstr_heads=2", switch])
    torch.manual_seed(0)
    m3 = M3Detector(cfg)
    perturbed(m3.stage1, 1)
    perturbed(m3.stage2, 2)
    ckpt = save_checkpoint(tmp_path / "s2.pt", {"stage": "stage2", "model": m3.state_dict(),
                                                "config": config.dump(cfg)})
    for fmt in ("onnx", "torchscript"):
        report = export_stage(cfg, "stage2", fmt, tmp_path / f"s2.{fmt}", checkpoint=ckpt)
        assert report.ok, (fmt, report.max_abs_diff)
        assert report.max_abs_diff["cls_logits"] <= TOL
