"""The generator driver: plan the clips, simulate each clip frame by frame, write the chosen layout.

Randomness: a plan generator seeded from ``(seed, PLAN_STREAM)`` assigns lighting and splits; each clip
draws from its own generators seeded from ``(seed, clip index)`` (world, radar, camera, timestamps), so
clips are independent of each other and of the number of worker processes, and the same seed gives
byte-identical files. The dataset is written into a hidden folder beside ``out`` and moved into place at
the end, so an interrupted run never leaves a half-written dataset at ``out``. ``out/.m3det-synth.json`` lists
every file and folder generated: ``overwrite`` replaces only a folder that holds nothing else.
"""

from __future__ import annotations

import multiprocessing
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
from PIL import Image

from m3det.data.sequences import Clip
from m3det.data.sidecar import SIDECAR_NAME, write_sidecar
from m3det.data.synthetic.annotate import FrameLabels, annotate
from m3det.data.synthetic.camera import LIGHTINGS, Camera, RoadView, make_lighting
from m3det.data.synthetic.config import SynthConfig
from m3det.data.synthetic.radar import RadarScan, RadarState, simulate_scan
from m3det.data.synthetic.rig import VOD_T_CAMERA_RADAR, projection_matrix, radar_pose
from m3det.data.synthetic.world import Scene, World, make_world
from m3det.data.synthetic.writer_tj4d import TJ4DWriter
from m3det.data.synthetic.writer_vod import VoDWriter
from m3det.errors import DataError
from m3det.io import read_file_list, write_file_list

__all__ = ["ClipPlan", "SimFrame", "plan_clips", "simulate_clip", "generate", "GenerationSummary", "WRITERS"]

PLAN_STREAM = 2 ** 31 - 1
TRACK_ID_STRIDE = 10000
"""Track ids of clip c are c x TRACK_ID_STRIDE + k (unique across the dataset)."""
ROAD_VIEW_BEHIND_M = 10.0
ROAD_VIEW_AHEAD_M = 150.0
ROAD_VIEW_STEP_M = 4.0
WRITERS = {"vod": VoDWriter, "tj4d": TJ4DWriter}
MANIFEST = ".m3det-synth.json"
MANIFEST_FORMAT = "m3det-synth/1"


@dataclass
class ClipPlan:
    """One clip's name, lighting, split, frame ids and timestamps (seconds)."""

    index: int
    name: str
    lighting: str
    split: str
    frame_ids: list[str]
    timestamps: list[float]


@dataclass
class SimFrame:
    """One simulated frame (what the writers need, plus the simulator's own ground truth for tests)."""

    frame_id: str
    timestamp: float
    pose: np.ndarray                # [4, 4] T_odom_radar
    scan: RadarScan
    labels: FrameLabels
    scene: Scene
    image: np.ndarray | None        # [H, W, 3] uint8, or None when not rendered


def _clip_rng(seed: int, clip_index: int) -> list[np.random.Generator]:
    streams = np.random.SeedSequence([seed, clip_index]).spawn(4)
    return [np.random.default_rng(s) for s in streams]


def plan_clips(cfg: SynthConfig) -> list[ClipPlan]:
    """Names, lightings (exact counts from the fractions), held-out clips (covering the lightings round
    robin) and frame ids / timestamps of every clip."""
    rng = np.random.default_rng([cfg.seed, PLAN_STREAM])
    n = cfg.clips
    n_dark = int(round(cfg.dark_fraction * n))
    n_shiny = min(int(round(cfg.shiny_fraction * n)), n - n_dark)
    lighting = np.array(["dark"] * n_dark + ["shiny"] * n_shiny + ["normal"] * (n - n_dark - n_shiny))
    lighting = lighting[rng.permutation(n)]
    n_held = int(round(cfg.val_fraction * n))
    if cfg.val_fraction > 0 and n >= 2:
        n_held = min(max(n_held, 1), n - 1)
    held: list[int] = []
    queues = {k: [i for i in range(n) if lighting[i] == k] for k in LIGHTINGS}
    while len(held) < n_held:
        for k in LIGHTINGS:
            if queues[k] and len(held) < n_held:
                held.append(queues[k].pop())
    writer = WRITERS[cfg.layout]
    plans = []
    for c in range(n):
        ids = [writer.frame_id(c, k, cfg.frames, cfg.clip_id_gap) for k in range(cfg.frames)]
        jitter_rng = _clip_rng(cfg.seed, c)[3]
        jitter = np.clip(jitter_rng.normal(0.0, cfg.timestamp_jitter_s, cfg.frames),
                         -2 * cfg.timestamp_jitter_s, 2 * cfg.timestamp_jitter_s)
        stamps = [round(int(f) * cfg.frame_period_s + float(j), 6) for f, j in zip(ids, jitter)]
        plans.append(ClipPlan(index=c, name=f"synth_{c:03d}", lighting=str(lighting[c]),
                              split=writer.held_out_split if c in held else "train", frame_ids=ids, timestamps=stamps))
    return plans


def _road_view(world: World, k: int) -> RoadView:
    """The centreline around the ego at frame k, in the radar frame."""
    s0 = world.ego.s[k]
    s = np.arange(s0 - ROAD_VIEW_BEHIND_M, s0 + ROAD_VIEW_AHEAD_M, ROAD_VIEW_STEP_M)
    xy, heading, _ = world.road.frame(s)
    ex, ey = world.ego.xy[k]
    yaw = world.ego.yaw[k]
    c, sn = np.cos(yaw), np.sin(yaw)
    d = xy - [ex, ey]
    local = np.stack([c * d[:, 0] + sn * d[:, 1], -sn * d[:, 0] + c * d[:, 1]], axis=1)
    return RoadView(xy=local, heading=heading - yaw, s=s, section=world.road.section)


def render_projection(P2: np.ndarray, image_size: tuple[int, int], render_size: tuple[int, int]) -> np.ndarray:
    """``[3, 4]`` P2 of the render: the written image's scaled per axis, pixel centres kept
    (``u' + 1/2 = s (u + 1/2)``), as :func:`upsample` inverts."""
    sx, sy = render_size[0] / image_size[0], render_size[1] / image_size[1]
    A = np.array([[sx, 0.0, 0.5 * (sx - 1.0)], [0.0, sy, 0.5 * (sy - 1.0)], [0.0, 0.0, 1.0]])
    return A @ P2


def upsample(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``[h, w, 3]`` uint8 -> ``[H, W, 3]`` for ``size = (W, H)``, bilinear with pixel centres kept."""
    if (image.shape[1], image.shape[0]) == tuple(size):
        return image
    return np.asarray(Image.fromarray(image).resize(tuple(size), Image.BILINEAR))


def simulate_clip(cfg: SynthConfig, plan: ClipPlan, render: bool = True) -> Iterator[SimFrame]:
    """The frames of one clip in order; ``render=False`` skips the camera (labels get occlusion -1)."""
    world_rng, radar_rng, camera_rng, _ = _clip_rng(cfg.seed, plan.index)
    t = np.asarray(plan.timestamps) - plan.timestamps[0]
    world = make_world(cfg, t, plan.index * TRACK_ID_STRIDE, world_rng)
    state = RadarState.create(cfg, len(world.kind), len(t), radar_rng)
    P2 = projection_matrix(cfg.image_size)
    camera = Camera(render_projection(P2, cfg.image_size, cfg.render_size), VOD_T_CAMERA_RADAR,
                    cfg.render_size) if render else None
    lighting = make_lighting(plan.lighting, float(world.ego.yaw[0]), camera_rng)
    poses = radar_pose(world.ego.xy[:, 0], world.ego.xy[:, 1], world.ego.yaw)
    clip_boxes = WRITERS[cfg.layout].clip_boxes
    scene_range = cfg.radar_max_range
    for k in range(len(t)):
        scene = world.scene(k, scene_range)
        scan = simulate_scan(cfg, scene, state, radar_rng)
        image, occlusion = None, None
        if camera is not None:
            out = camera.render(scene, _road_view(world, k), lighting, float(world.ego.yaw[k]), cfg, camera_rng)
            image, occlusion = upsample(out.image, cfg.image_size), out.occlusion
        labels = annotate(scene, VOD_T_CAMERA_RADAR, P2, cfg.image_size, cfg.layout, occlusion, clip_boxes)
        yield SimFrame(frame_id=plan.frame_ids[k], timestamp=plan.timestamps[k], pose=poses[k], scan=scan,
                       labels=labels, scene=scene, image=image)


@dataclass
class GenerationSummary:
    """What was written: counts and timing."""

    root: Path
    layout: str
    clips: int
    frames: int
    points_per_frame: float
    labels_per_frame: float
    lighting: dict[str, int] = field(default_factory=dict)
    seconds: float = 0.0


def _write_clip(args: tuple[SynthConfig, ClipPlan, str]) -> tuple[int, int, int]:
    """Simulate and write one clip; returns (frames, points, labels)."""
    cfg, plan, root = args
    writer = WRITERS[cfg.layout](Path(root), projection_matrix(cfg.image_size), VOD_T_CAMERA_RADAR,
                                 cfg.jpeg_quality)
    n_pts = n_lab = 0
    for frame in simulate_clip(cfg, plan, render=True):
        writer.write_frame(frame.frame_id, frame.scan.points, frame.image, frame.labels, frame.pose, plan.index)
        n_pts += len(frame.scan.points)
        n_lab += len(frame.labels)
    return len(plan.frame_ids), n_pts, n_lab


def _prepare_target(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise DataError(out, "exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        if not overwrite:
            raise DataError(out, "folder is not empty (pass --overwrite to replace a generated dataset)")
        if not (out / MANIFEST).is_file():
            raise DataError(out, f"refusing to overwrite: no {MANIFEST}, so not known to be a dataset m3det synth "
                                 "generated (an older m3det's has none: delete it yourself)")
        try:
            generated = set(read_file_list(out / MANIFEST, MANIFEST_FORMAT, key="entries"))
        except ValueError as exc:
            raise DataError(out / MANIFEST, f"refusing to overwrite: unreadable manifest ({exc})") from None
        # the whole folder is replaced: it may hold nothing m3det synth did not write
        foreign = sorted(set(_entries(out)) - generated - {MANIFEST})
        if foreign:
            raise DataError(out / foreign[0], "refusing to overwrite: not generated by m3det synth (move it out of "
                                              "the folder first)")


def _entries(root: Path) -> list[str]:
    """Every file and folder under ``root``, as paths relative to it."""
    out = []
    for folder, dirs, files in os.walk(root):
        rel = Path(folder).relative_to(root)
        out += [(rel / n).as_posix() for n in dirs + files]
    return out


def generate(cfg: SynthConfig, out: str | Path, workers: int = 1, overwrite: bool = False,
             progress: Callable[[int, int], None] | None = None) -> GenerationSummary:
    """Generate the whole dataset at ``out`` (see the module docstring).

    Args:
        workers: processes simulating clips in parallel (the output does not depend on it).
        overwrite: replace ``out`` if it holds a generated dataset and nothing else (its manifest lists all).
        progress: called with (clips done, clips total).
    Raises:
        DataError: ``out`` is a file, or a non-empty folder that may not be replaced (naming a file there that
            m3det synth did not write).
    """
    start = time.perf_counter()
    out = Path(out)
    _prepare_target(out, overwrite)
    plans = plan_clips(cfg)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        jobs = [(cfg, p, str(tmp)) for p in plans]
        totals = []
        if workers > 1 and len(plans) > 1:
            ctx = multiprocessing.get_context("fork" if "fork" in multiprocessing.get_all_start_methods() else None)
            with ctx.Pool(min(workers, len(plans))) as pool:
                for i, res in enumerate(pool.imap(_write_clip, jobs)):
                    totals.append(res)
                    if progress:
                        progress(i + 1, len(plans))
        else:
            for i, job in enumerate(jobs):
                totals.append(_write_clip(job))
                if progress:
                    progress(i + 1, len(plans))
        writer = WRITERS[cfg.layout](tmp, projection_matrix(cfg.image_size), VOD_T_CAMERA_RADAR, cfg.jpeg_quality)
        splits: dict[str, list[str]] = {}
        for p in plans:
            splits.setdefault(p.split, []).extend(p.frame_ids)
        writer.write_splits(splits)
        clips = [Clip(name=p.name, frame_ids=p.frame_ids, times=p.timestamps, lighting=p.lighting, split=p.split)
                 for p in plans]
        write_sidecar(tmp / SIDECAR_NAME, dataset=cfg.layout, clips=clips, label_field2="track_id",
                      frame_period_s=cfg.frame_period_s)
        write_file_list(tmp / MANIFEST, MANIFEST_FORMAT, _entries(tmp), key="entries")
        if out.exists():
            old = out.parent / f".{out.name}.old-{os.getpid()}"
            out.rename(old)
            tmp.rename(out)
            shutil.rmtree(old)
        else:
            tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    frames = sum(t[0] for t in totals)
    lighting = {k: sum(p.lighting == k for p in plans) for k in LIGHTINGS}
    return GenerationSummary(root=out, layout=cfg.layout, clips=len(plans), frames=frames,
                             points_per_frame=sum(t[1] for t in totals) / max(frames, 1),
                             labels_per_frame=sum(t[2] for t in totals) / max(frames, 1),
                             lighting=lighting, seconds=time.perf_counter() - start)
