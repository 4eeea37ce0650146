"""``m3det bench tracker``: the tracker on noisy ground-truth detections, in the three world frames.

Ground-truth boxes of a dataset whose labels carry track ids (``m3det synth`` output) are turned into
detections: centre noise ``--pos-sigma`` (m, x/y/z), yaw noise ``--yaw-sigma`` (rad), a ``--drop`` fraction
removed, and ``--fp-rate`` × (objects in the frame) false positives added at random places in the range (with the
class's anchor size). True detections score U(``--tp-score``), false ones U(``--fp-score``). The detections are
written as KITTI files and read back by the same code as ``m3det track``, which never sees a track id; the
tracker then runs with its world frame from the dataset's poses, from the radar alone (poses withheld), and in
the sensor frame. For the radar odometry the final drift against the withheld poses is reported too.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from m3det.cli import (OrderedPair, add_config_arguments, load_config, non_negative_float, positive_float,
                       probability)
from m3det.errors import DataError

HELP = "tracker on noisy ground-truth detections: MOTA / IDF1 per class in the three world frames"

WORLD_FRAMES = ("pose", "radar_ego_motion", "sensor")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, metavar="DIR", help="dataset whose labels carry track ids")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="seeds of the detection noise (one run each)")
    parser.add_argument("--pos-sigma", type=non_negative_float, default=0.2, help="centre noise std (m)")
    parser.add_argument("--yaw-sigma", type=non_negative_float, default=0.1, help="yaw noise std (rad)")
    parser.add_argument("--drop", type=probability, default=0.2, help="fraction of objects not detected")
    parser.add_argument("--fp-rate", type=non_negative_float, default=0.1, help="false positives per object")
    parser.add_argument("--tp-score", type=probability, nargs=2, action=OrderedPair, default=(0.5, 1.0),
                        metavar=("LO", "HI"))
    parser.add_argument("--fp-score", type=probability, nargs=2, action=OrderedPair, default=(0.05, 0.3),
                        metavar=("LO", "HI"))
    parser.add_argument("--min-track-score", type=probability, default=0.4,
                        help="score only tracks whose mean matched-detection score is at least this")
    parser.add_argument("--max-distance", type=positive_float, default=1.0, help="BEV centre match distance (m)")
    parser.add_argument("--world-frames", nargs="+", choices=WORLD_FRAMES, default=list(WORLD_FRAMES))
    add_config_arguments(parser)


def noisy_detections(gt, cfg, rng: np.random.Generator, pos_sigma: float, yaw_sigma: float, drop: float,
                     fp_rate: float, tp_score, fp_score):
    """A :class:`~m3det.structures.Boxes3D` of detections (no track ids) from one frame's ground truth."""
    from m3det.geometry.boxes import wrap_angle
    from m3det.structures import Boxes3D

    keep = rng.uniform(size=len(gt)) >= drop
    boxes = gt.boxes[keep].copy()
    boxes[:, :3] += rng.normal(0.0, pos_sigma, (len(boxes), 3))
    boxes[:, 6] = wrap_angle(boxes[:, 6] + rng.normal(0.0, yaw_sigma, len(boxes)))
    names = list(gt.names[keep])
    scores = list(rng.uniform(*tp_score, len(boxes)))
    n_fp = rng.poisson(fp_rate * len(gt))
    anchors = {a.name: a for a in cfg.model.head.anchors}
    x0, y0, _, x1, y1, _ = cfg.data.point_cloud_range
    fps = []
    for _ in range(n_fp):
        a = anchors[cfg.data.classes[rng.integers(len(cfg.data.classes))]]
        l, w, h = a.size
        fps.append([rng.uniform(x0, x1), rng.uniform(y0, y1), a.bottom_z + h / 2, l, w, h,
                    rng.uniform(-np.pi, np.pi)])
        names.append(a.name)
        scores.append(rng.uniform(*fp_score))
    all_boxes = np.concatenate([boxes, np.asarray(fps).reshape(-1, 7)])
    return Boxes3D(all_boxes, np.array(names, dtype=object), scores=np.array(scores))


def _odometry_drift(frames, ds) -> dict[str, float]:
    """Worst end-of-clip position (m) and heading (deg) error of the radar poses against the dataset's."""
    from m3det.geometry.transforms import invert_se3, yaw_of

    by_clip: dict[str, list] = {}
    for f in frames:
        by_clip.setdefault(f.clip, []).append(f)
    pos, yaw, length = [], [], []
    for clip_frames in by_clip.values():
        first, last = ds.read(clip_frames[0].frame_id).pose, ds.read(clip_frames[-1].frame_id).pose
        if first is None or last is None:
            return {}
        true_rel = invert_se3(first) @ last  # the clip's motion in its first sensor frame, like the odometry's
        est = clip_frames[-1].output.pose
        pos.append(float(np.linalg.norm(est[:2, 3] - true_rel[:2, 3])))
        yaw.append(float(np.degrees(abs(np.angle(np.exp(1j * (yaw_of(est) - yaw_of(true_rel))))))))
        length.append(float(np.linalg.norm(true_rel[:2, 3])))
    return {"end_position_error_m": max(pos), "end_heading_error_deg": max(yaw), "clip_travel_m": min(length)}


def _fmt(v) -> str:
    return f"{'-':>7}" if v is None else f"{v:7.3f}"


def run(args: argparse.Namespace) -> int:
    from m3det.data.labels import check_track_ids
    from m3det.data.registry import open_dataset
    from m3det.evaluation.kitti_format import write_detections
    from m3det.io import atomic_write_json
    from m3det.tracking.offline import evaluate_tracks, map_class_names, read_detections, run_tracker

    cfg = load_config(args, default="synthetic")
    ds = open_dataset(args.data, cfg, load_images=False)
    frame_ids = [f for c in ds.clips() for f in c.frame_ids]
    if ds.label_field2 != "track_id":
        raise DataError(args.data, "labels carry no track ids (data.label_field2 is not track_id)")
    setting = f"label_field2 in {ds.sidecar.path}" if ds.sidecar else "data.label_field2"
    gt, calibs = {}, {}
    for fid in frame_ids:
        frame = ds.read(fid)
        if frame.labels is None:
            raise DataError(args.data, f"frame {fid} has no label file")
        check_track_ids(frame.labels.track_ids, ds.label_file(fid),
                        f"{setting} is track_id; for labels without track ids set it to moving")
        gt[fid] = map_class_names(frame.labels, cfg.data.class_map).with_names_in(cfg.data.classes)
        calibs[fid] = frame.calib
    n_gt = sum(len(g) for g in gt.values())
    results: dict = {"data": Path(args.data).name, "frames": len(frame_ids), "objects": n_gt, "settings": {
        k: getattr(args, k) for k in ("seeds", "pos_sigma", "yaw_sigma", "drop", "fp_rate", "tp_score", "fp_score",
                                      "min_track_score", "max_distance")}, "runs": {}}
    print(f"{len(frame_ids)} frames, {n_gt} labelled objects; detection noise seeds {args.seeds}")
    for seed in args.seeds:
        rng = np.random.default_rng(seed)
        with tempfile.TemporaryDirectory() as tmp:
            det_dir = Path(tmp) / "det"
            for fid in frame_ids:
                det = noisy_detections(gt[fid], cfg, rng, args.pos_sigma, args.yaw_sigma, args.drop, args.fp_rate,
                                       args.tp_score, args.fp_score)
                write_detections(det_dir, fid, det, calibs[fid])
            detections = read_detections(det_dir, ds, frame_ids, cfg)
        run_entry: dict = {"detections": sum(len(d) for d in detections.values())}
        for wf in args.world_frames:
            t0 = time.perf_counter()
            frames = run_tracker(ds, detections, cfg, wf)
            ms = 1000 * (time.perf_counter() - t0) / max(len(frames), 1)
            entry = {"metrics": evaluate_tracks(frames, gt, cfg, args.max_distance, args.min_track_score, calibs),
                     "ms_per_frame": ms}
            if wf == "radar_ego_motion":
                entry["odometry"] = _odometry_drift(frames, ds)
            run_entry[wf] = entry
        results["runs"][str(seed)] = run_entry

    first = results["runs"][str(args.seeds[0])]
    print(f"{'world frame':<18} {'class':<11} {'MOTA':>7} {'min':>7} {'IDF1':>7} {'min':>7} {'IDsw':>5} {'GT':>5}"
          f"  ms/frame   (MOTA, IDF1: seed {args.seeds[0]}; min over the seeds; IDsw summed)")
    summary: dict = {}
    for wf in args.world_frames:
        summary[wf] = {}
        ms = np.mean([r[wf]["ms_per_frame"] for r in results["runs"].values()])
        for name, m in first[wf]["metrics"].items():
            runs = [r[wf]["metrics"][name] for r in results["runs"].values()]
            vals = {k: [x[k] for x in runs if x[k] is not None] for k in ("MOTA", "IDF1")}
            mins = {k: (min(v) if v else None) for k, v in vals.items()}
            sw = sum(x["id_switches"] for x in runs)
            summary[wf][name] = {"MOTA": m["MOTA"], "IDF1": m["IDF1"], "id_switches": m["id_switches"],
                                 "MOTA_min": mins["MOTA"], "IDF1_min": mins["IDF1"], "id_switches_total": sw}
            print(f"{wf:<18} {name:<11} {_fmt(m['MOTA'])} {_fmt(mins['MOTA'])} {_fmt(m['IDF1'])} {_fmt(mins['IDF1'])}"
                  f" {sw:5d} {m['num_objects']:5d}  {ms:7.1f}")
        odo = first[wf].get("odometry")
        if odo:
            print(f"{'':<18} radar odometry: end of clip {odo['end_position_error_m']:.2f} m / "
                  f"{odo['end_heading_error_deg']:.2f} deg off the withheld poses "
                  f"(clips of >= {odo['clip_travel_m']:.0f} m)")
    results["summary"] = summary
    if args.json:
        atomic_write_json(args.json, results)
    return 0
