"""``m3det score``: score KITTI detection files against a GT label folder (VoD or TJ4DRadSet protocol)."""

from __future__ import annotations

import argparse

HELP = "score KITTI detection files against ground-truth labels with the VoD or TJ4DRadSet protocol"
OUTPUTS = {"--json": "file"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from m3det.cli import add_config_arguments
    from m3det.evaluation.scoring import BREAKDOWNS

    parser.add_argument("--gt", required=True, metavar="DIR", help="ground-truth label folder (label_2)")
    parser.add_argument("--det", required=True, metavar="DIR",
                        help="detection folder: one <frame_id>.txt per evaluated frame (16 fields, score last)")
    parser.add_argument("--protocol", choices=["vod", "tj4d"], default=None,
                        help="evaluation protocol (default: the config's evaluation.protocol, else vod)")
    parser.add_argument("--json", metavar="FILE", help="also write the result as JSON")
    parser.add_argument("--breakdown", dest="breakdowns", action="append", choices=list(BREAKDOWNS), default=[],
                        help="add a breakdown by distance bin (evaluation.distance_bins) or lighting (repeatable)")
    parser.add_argument("--clips", metavar="FILE",
                        help="clip sidecar (clips.json) giving each clip's lighting, for --breakdown lighting")
    parser.add_argument("--devkit", action="store_true",
                        help="also score the files with the official VoD devkit (pip install vod-tudelft==1.0.3) "
                             "and print both evaluators side by side (VoD protocol only)")
    add_config_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from m3det.cli import load_config
    from m3det.errors import M3DetError
    from m3det.evaluation.scoring import score_folders
    from m3det.io import atomic_write_json

    protocol = args.protocol
    cfg = load_config(args, default=protocol or "vod")
    protocol = protocol or cfg.evaluation.protocol
    if args.devkit:
        from m3det.evaluation.devkit_oracle import check_devkit

        if protocol != "vod":
            raise M3DetError(f"--devkit: the official devkit scores the VoD protocol only (protocol is {protocol!r})")
        check_devkit()  # before the scoring, not after it
    report = score_folders(args.gt, args.det, protocol, cfg.evaluation, args.breakdowns, clips=args.clips)
    print(report.table())
    result = report.result
    if args.devkit:
        from m3det.evaluation.devkit_oracle import (
            aligned_with_gt,
            format_comparison,
            max_abs_difference,
            score_with_devkit,
        )

        kit = score_with_devkit(args.gt, args.det)
        aligned = aligned_with_gt(report.gt, report.det)
        print(format_comparison(result, kit, aligned))
        result = {**result, "devkit": kit, "devkit_max_abs_difference": max_abs_difference(result, kit),
                  "devkit_aligned_boxes": aligned}
    if args.json:
        atomic_write_json(args.json, result)
        print(f"wrote {args.json}")
    return 0
