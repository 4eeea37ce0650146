"""``m3det track --data DIR --det DIR [--gt DIR [--amota]] [--json FILE] [--continuation DIR [--rescore]]``: run the
tracker over KITTI detection files."""

from __future__ import annotations

import argparse
from pathlib import Path

from m3det.cli import add_config_arguments, load_config, positive_float, probability
from m3det.data.registry import detect_dataset, open_dataset
from m3det.errors import ConfigError, DataError

HELP = ("track KITTI detection files clip by clip (Immortal-style 3D Kalman tracker); with --gt, score the "
        "tracks (MOTA, IDF1, id switches per class; --amota adds AMOTA)")
OUTPUTS = {"--json": "file", "--plot": "file", "--continuation": "folder"}

METRIC_KEYS = ("MOTA", "IDF1", "id_switches")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, metavar="DIR", help="dataset root (VoD or TJ4DRadSet layout)")
    parser.add_argument("--det", required=True, metavar="DIR", help="folder of KITTI detection files <frame_id>.txt")
    parser.add_argument("--gt", metavar="DIR",
                        help="folder of label files whose field 2 is a track id; scores the tracks")
    parser.add_argument("--json", metavar="FILE", help="write the tracks (and the metrics with --gt) as JSON")
    parser.add_argument("--dataset", choices=["vod", "tj4d"], help="dataset type (default: detected from the layout)")
    parser.add_argument("--world-frame", choices=["pose", "radar_ego_motion", "sensor"],
                        help="tracker world frame (default: the config's tracking.world_frame)")
    parser.add_argument("--max-distance", type=positive_float, default=1.0, metavar="M",
                        help="with --gt: BEV centre distance (m) up to which a track box matches a label (default 1)")
    parser.add_argument("--min-track-score", type=probability, default=0.0, metavar="S",
                        help="with --gt: score only tracks whose mean matched-detection score is at least S")
    parser.add_argument("--amota", action="store_true",
                        help="with --gt: also AMOTA per class (nuScenes style: 40 recall targets over the track "
                             "scores, MOTAR averaged; slower)")
    parser.add_argument("--region", choices=["annotated", "all"], default="annotated",
                        help="with --gt: score inside the protocol's annotated area only (default), or everywhere")
    parser.add_argument("--unscored-ok", action="store_true",
                        help="accept detection lines without a score (score 1), e.g. ground truth as detections")
    parser.add_argument("--plot", metavar="PNG", help="draw the trajectories in the world frame (BEV) to this file")
    parser.add_argument("--continuation", metavar="DIR",
                        help="write to DIR (a new or empty folder, or one m3det wrote detections to) each frame's "
                             "detections plus the coasting tracks that track continuation "
                             "outputs (turned on here; the rest of tracking.continuation applies; down to "
                             "model.head.score_threshold, through the protocol's output filter): the tracker-only "
                             "baseline of the stream's continuation, for any detector's files")
    parser.add_argument("--rescore", action="store_true",
                        help="with --continuation: also rescore the boxes written there from their tracks' pasts "
                             "(tracking.rescoring, turned on here): the tracker-only baseline of the stream's "
                             "rescoring")
    add_config_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from m3det.io import atomic_write_json
    from m3det.tracking.offline import evaluate_tracks, read_detections, read_gt_tracks, run_tracker, tracks_to_json

    kind = args.dataset or detect_dataset(args.data)
    if kind is None and not args.config:
        raise DataError(args.data, "cannot tell the dataset type from the layout; pass --dataset vod|tj4d")
    cfg = load_config(args, default=kind or "vod")
    if args.rescore and not args.continuation:
        raise ConfigError("--rescore rescores the boxes that --continuation DIR writes: pass --continuation DIR")
    if args.continuation:
        cfg.tracking.continuation.enabled = True
    if args.rescore:
        cfg.tracking.rescoring.enabled = True
    if args.world_frame:  # both the tracker and the output tracker of --rescore
        cfg.tracking.world_frame = args.world_frame
    kind = kind or cfg.data.dataset
    if cfg.data.dataset != kind:
        raise ConfigError(f"data.dataset: {cfg.data.dataset!r} in the config, but {args.data} is read as {kind}")
    if args.amota and not args.gt:
        raise ConfigError("--amota scores the tracks against --gt DIR: pass --gt DIR")
    ds = open_dataset(args.data, cfg, dataset=kind, load_images=False)
    inputs = [*ds.source_folders(), *(p for p in (args.gt, args.det) if p)]  # never written to
    if args.continuation:
        from m3det.evaluation.det_folder import check_detection_folder

        check_detection_folder(args.continuation, inputs, "--continuation")
    frame_ids = [f for c in ds.clips() for f in c.frame_ids]
    detections = read_detections(args.det, ds, frame_ids, cfg, unscored_ok=args.unscored_ok)
    # the ground truth of the frames to track is checked before any tracking
    gt = read_gt_tracks(args.gt, ds, [f for f in frame_ids if f in detections], cfg) if args.gt else None
    world_frame = args.world_frame or cfg.tracking.world_frame
    frames = run_tracker(ds, detections, cfg, world_frame)
    classes = list(cfg.data.classes)
    n_tracks = len({(f.clip, int(t)) for f in frames for t in f.output.track_ids})
    print(f"tracked {len(frames)} frames in {len({f.clip for f in frames})} clips: {n_tracks} tracks "
          f"(world frame: {world_frame})")
    result: dict = {"world_frame": world_frame, "classes": classes}
    if gt is not None:
        calibs = {f.frame_id: ds.read_calib(f.frame_id) for f in frames} if args.region == "annotated" else None
        metrics = evaluate_tracks(frames, gt, cfg, args.max_distance, args.min_track_score, calibs, args.amota)
        result["metrics"] = metrics
        amota_head = f" {'AMOTA':>7}" if args.amota else ""
        print(f"{'class':<12} {'MOTA':>7} {'IDF1':>7} {'IDsw':>5} {'GT':>6}{amota_head}")
        for name, m in metrics.items():
            amota = f" {_fmt(m['AMOTA'])}" if args.amota else ""
            print(f"{name:<12} {_fmt(m['MOTA'])} {_fmt(m['IDF1'])} {m['id_switches']:5d} {m['num_objects']:6d}{amota}")
    if args.continuation:
        from m3det.tracking.offline import write_continued_detections

        added = write_continued_detections(ds, frames, detections, cfg, args.continuation, inputs)
        rescored = ", rescored" if cfg.tracking.rescoring.enabled else ""
        print(f"wrote {len(frames)} detection files with {added} continued tracks{rescored} to {args.continuation}")
    if args.plot:
        from m3det.tracking.plot import plot_trajectories

        plot_trajectories(frames, args.plot, classes, title=f"{Path(args.data).name}: tracks in the "
                                                            f"{world_frame} world frame")
        print(f"wrote {args.plot}")
    if args.json:
        result["clips"] = tracks_to_json(frames, classes)
        atomic_write_json(args.json, result)
        print(f"wrote {args.json}")
    return 0


def _fmt(v: float | None) -> str:
    return f"{'-':>7}" if v is None else f"{v:7.3f}"
