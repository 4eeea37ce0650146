"""``m3det eval --config FILE --checkpoint CKPT --data DIR [--split val] [--out DIR] [--json FILE]``."""

from __future__ import annotations

import argparse

HELP = "run a checkpoint over a split, write KITTI detection files and score them (as m3det score does)"
OUTPUTS = {"--out": "folder", "--json": "file"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from m3det.commands._model_args import add_model_arguments

    add_model_arguments(parser)
    parser.add_argument("--split", default=None, help="ImageSets split to evaluate (default: training.val_split)")
    parser.add_argument("--out", metavar="DIR",
                        help="folder for the detection files (default: a temporary one); a new or empty folder, or "
                             "one m3det wrote detections to before (its files are replaced)")
    parser.add_argument("--json", metavar="FILE", help="also write the result as JSON")


def run(args: argparse.Namespace) -> int:
    import tempfile

    from m3det.commands._model_args import setup_model
    from m3det.engine.evaluate import evaluate_split
    from m3det.evaluation.det_folder import check_detection_folder
    from m3det.io import atomic_write_json

    cfg, ds, restored, device = setup_model(args)
    split = args.split or cfg.training.val_split
    frame_ids = ds.frame_ids(split, non_empty=True)
    if args.out:
        check_detection_folder(args.out, ds.source_folders(), "--out")
    with tempfile.TemporaryDirectory(prefix="m3det-eval-") as tmp:
        out = args.out or tmp
        report = evaluate_split(restored.model, ds, frame_ids, cfg, device, out, restored.stage.predict,
                                progress=not args.no_progress, desc=f"eval {split}")
    print(report.score.table())
    print(f"{report.num_frames} frames, {report.num_detections} detections, {report.seconds:.1f} s"
          + (f"; detection files in {args.out}" if args.out else ""))
    # the stream's output steps that use the tracks' pasts: figures with and without them differ (BENCHMARKS)
    track_output = None
    if restored.stage.name == "stage2":
        track_output = {"continuation": cfg.tracking.continuation.enabled, "rescoring": cfg.tracking.rescoring.enabled}
        print("track output: " + ", ".join(f"{k} {'on' if v else 'off'}" for k, v in track_output.items()))
    for line in report.skipped.report():
        print(line)
    if args.json:
        atomic_write_json(args.json, {
            "stage": restored.stage.name, "checkpoint": str(args.checkpoint), "split": split,
            "protocol": report.score.protocol, "frames": report.num_frames, "detections": report.num_detections,
            "seconds": report.seconds, "headline": report.headline, "result": report.score.result,
            "track_output": track_output, "skipped": report.skipped.as_dict()})
        print(f"wrote {args.json}")
    return 0
