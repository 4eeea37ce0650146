"""``m3det bench eval``: speed of the VoD protocol against the official devkit on the same synthetic set.

The bench writes its own data, deterministically from ``--seed``: ``--frames`` frames of random camera-frame GT
(Car / Pedestrian / Cyclist plus skipped classes, in the camera's field of view up to 50 m) and detections made
from them (jittered, some missed, some class confusions, false positives), all as KITTI files. Both evaluators
then score the same files, warm: each runs once on a small set first (that compiles the devkit's numba code),
then the best of ``--repeat`` timed runs counts; reading the files is inside both timings.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from m3det.data.labels import KittiLabels
from m3det.evaluation.kitti_format import write_label_file

HELP = "time the VoD evaluation against the official devkit (vod-tudelft) on a synthetic 1,000-frame set"

# The synthetic camera: VoD's intrinsics and image size (fixture calib), so 2D heights behave like VoD's.
FOCAL_PX = 1495.468642
PRINCIPAL_PX = (961.272442, 624.89592)
IMAGE_SIZE = (1936, 1216)
CAMERA_HEIGHT_M = 1.6
"""The ground lies at camera y = +1.6 m (y points down)."""
HALF_FOV_DEG = 30.0
RANGE_M = (3.0, 50.0)
MEAN_OBJECTS = 8.0
# class: (probability, mean [h, w, l])
CLASS_SIZES = {
    "Car": (0.3, (1.56, 1.6, 3.9)),
    "Pedestrian": (0.35, (1.73, 0.6, 0.8)),
    "Cyclist": (0.2, (1.73, 0.6, 1.76)),
    "rider": (0.1, (1.5, 0.7, 0.7)),
    "bicycle": (0.05, (1.1, 0.5, 1.8)),
}
DETECT_PROB = 0.85
CONFUSE_PROB = 0.05
MEAN_FALSE_POSITIVES = 2.0
POSITION_JITTER = 0.08
"""Standard deviation of the centre jitter, as a fraction of the box size along each axis (x: l, y: h, z: l)."""
SIZE_JITTER = 0.05
YAW_JITTER = 0.1
WARMUP_FRAMES = 20


def _p2() -> np.ndarray:
    return np.array([[FOCAL_PX, 0, PRINCIPAL_PX[0], 0], [0, FOCAL_PX, PRINCIPAL_PX[1], 0], [0, 0, 1, 0]])


def _objects(names, loc, hwl, ry, score=None, occluded=None) -> KittiLabels:
    from m3det.geometry.boxes import alpha_from_camera, image_boxes_from_camera

    n = len(names)
    return KittiLabels(
        names=np.asarray(names, dtype=object), field2=np.zeros(n),
        occluded=np.zeros(n, np.int64) if occluded is None else occluded,
        alpha=alpha_from_camera(loc, ry), boxes_2d=image_boxes_from_camera(loc, hwl, ry, _p2(), IMAGE_SIZE),
        dims_hwl=hwl, loc=loc, rotation_y=ry, score=score, lines=np.arange(1, n + 1),
    )


def _random_boxes(rng: np.random.Generator, names: list[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = len(names)
    theta = np.deg2rad(rng.uniform(-HALF_FOV_DEG, HALF_FOV_DEG, n))
    dist = rng.uniform(*RANGE_M, n)
    loc = np.stack([dist * np.sin(theta), CAMERA_HEIGHT_M + rng.normal(0, 0.1, n), dist * np.cos(theta)], 1)
    mean = np.array([CLASS_SIZES[c][1] for c in names]).reshape(n, 3)
    hwl = mean * rng.uniform(0.85, 1.15, (n, 3))
    ry = rng.uniform(-np.pi, np.pi, n)
    return loc, hwl, ry


def make_synthetic_set(root: str | Path, num_frames: int, seed: int) -> tuple[Path, Path]:
    """Write ``root/gt`` and ``root/det`` (one file per frame, some empty) and return both folders."""
    rng = np.random.default_rng(seed)
    root = Path(root)
    gt_dir, det_dir = root / "gt", root / "det"
    classes = list(CLASS_SIZES)
    probs = np.array([CLASS_SIZES[c][0] for c in classes])
    evaluated = ["Car", "Pedestrian", "Cyclist"]
    for f in range(num_frames):
        fid = f"{f:05d}"
        names = list(rng.choice(classes, size=rng.poisson(MEAN_OBJECTS), p=probs / probs.sum()))
        loc, hwl, ry = _random_boxes(rng, names)
        write_label_file(gt_dir / f"{fid}.txt", _objects(names, loc, hwl, ry, occluded=rng.integers(0, 3, len(names))))

        keep = rng.random(len(names)) < DETECT_PROB
        d_names = [(rng.choice(evaluated) if rng.random() < CONFUSE_PROB else n) for n, k in zip(names, keep) if k]
        d_loc = loc[keep] + rng.normal(0, POSITION_JITTER, (int(keep.sum()), 3)) * hwl[keep][:, [2, 0, 2]]
        d_hwl = hwl[keep] * (1 + rng.normal(0, SIZE_JITTER, (int(keep.sum()), 3)))
        d_ry = ry[keep] + rng.normal(0, YAW_JITTER, int(keep.sum()))
        d_score = rng.uniform(0.3, 1.0, int(keep.sum()))
        fp_names = list(rng.choice(evaluated, size=rng.poisson(MEAN_FALSE_POSITIVES)))
        f_loc, f_hwl, f_ry = _random_boxes(rng, fp_names)
        det = _objects(d_names + fp_names, np.concatenate([d_loc, f_loc]), np.concatenate([d_hwl, f_hwl]),
                       np.concatenate([d_ry, f_ry]),
                       score=np.concatenate([d_score, rng.uniform(0.0, 0.6, len(fp_names))]))
        det.field2[:] = -1
        det.occluded[:] = -1
        write_label_file(det_dir / f"{fid}.txt", det)
    return gt_dir, det_dir


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from m3det.cli import positive_int

    parser.add_argument("--frames", type=positive_int, default=1000, help="frames in the synthetic set (default 1000)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the synthetic set")
    parser.add_argument("--repeat", type=positive_int, default=3, help="timed runs of each evaluator; the best counts")


def _best_time(fn, repeat: int) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(max(repeat, 1)):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def run(args: argparse.Namespace) -> int:
    from m3det.config import EvaluationConfig
    from m3det.evaluation.devkit_oracle import (devkit_available, max_abs_difference, run_devkit,
                                                write_devkit_detections)
    from m3det.evaluation.scoring import score_folders
    from m3det.io import atomic_write_json

    evaluation = EvaluationConfig(protocol="vod")
    figures: dict = {"frames": args.frames, "seed": args.seed, "repeat": args.repeat}
    with tempfile.TemporaryDirectory(prefix="m3det-bench-eval-") as tmp:
        gt_dir, det_dir = make_synthetic_set(Path(tmp) / "set", args.frames, args.seed)
        warm_gt, warm_det = make_synthetic_set(Path(tmp) / "warmup", WARMUP_FRAMES, args.seed + 1)
        score_folders(warm_gt, warm_det, "vod", evaluation)
        ours_s, report = _best_time(lambda: score_folders(gt_dir, det_dir, "vod", evaluation), args.repeat)
        figures["ours_s"] = ours_s
        figures["ours_mAP_3d"] = report.result["entire_area"]["mAP_3d"]
        print(f"VoD evaluation of {args.frames} synthetic frames (seed {args.seed}), best of {args.repeat}, warm")
        print(f"  m3det         {ours_s:8.3f} s")
        if devkit_available():
            kit_det = write_devkit_detections(det_dir, Path(tmp) / "det_devkit")
            run_devkit(warm_gt, write_devkit_detections(warm_det, Path(tmp) / "warm_devkit"))
            kit_s, kit = _best_time(lambda: run_devkit(gt_dir, kit_det), args.repeat)
            diff = max_abs_difference(report.result, kit)
            figures.update(devkit_s=kit_s, ratio=kit_s / ours_s, max_abs_ap_difference=diff)
            print(f"  vod-tudelft   {kit_s:8.3f} s   (numba, compile excluded)")
            print(f"  ratio devkit / m3det = {kit_s / ours_s:.2f}x;  largest AP difference {diff:.4f} points")
        else:
            print("  vod-tudelft   not installed (pip install -r requirements/test.txt); no comparison")
    if args.json:
        atomic_write_json(args.json, figures)
    return 0
