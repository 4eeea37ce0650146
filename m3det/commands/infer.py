"""``m3det infer --config FILE --checkpoint CKPT --data DIR --clip NAME --out DIR [--stage stage2]``.

A stage-2 checkpoint runs online: stage 1 once per frame, the tracker, the memory bank, stage 2
(``m3det/engine/stream.py``).
"""

from __future__ import annotations

import argparse

HELP = "detect every frame of a clip: KITTI detection files plus BEV and image overlay PNGs"
OUTPUTS = {"--out": "folder"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from m3det.commands._model_args import add_model_arguments

    add_model_arguments(parser)
    parser.add_argument("--clip", required=True, metavar="NAME", help="clip name (m3det inspect lists them)")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder (detections/, bev/, image/)")
    parser.add_argument("--stage", choices=["stage1", "stage2"], default=None,
                        help="the checkpoint's stage (checked; default: whatever the checkpoint holds); stage2 "
                             "streams the clip frame by frame")


def run(args: argparse.Namespace) -> int:
    import sys
    from pathlib import Path

    from m3det.commands._model_args import setup_model
    from m3det.engine.infer import infer_clip
    from m3det.evaluation.det_folder import check_detection_folder

    cfg, ds, restored, device = setup_model(args, load_images=True, expect=args.stage)
    check_detection_folder(Path(args.out) / "detections", ds.source_folders(), "--out")
    report = infer_clip(restored.model, ds, args.clip, cfg, device, args.out, restored.stage.predict,
                        progress=not args.no_progress)
    print(f"clip {report.clip}: {report.frames} frames, {report.detections} detections in {report.seconds:.1f} s "
          f"-> {args.out}/detections, bev, image")
    for line in report.skipped.report():
        print(line)
    if report.unlabelled:
        first = min(report.unlabelled)
        print(f"warning: {len(report.unlabelled)} frame(s) drawn without ground truth, their label file does not "
              f"read; first: {report.unlabelled[first]}", file=sys.stderr)
    return 0
