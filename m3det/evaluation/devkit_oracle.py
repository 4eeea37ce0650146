"""Running the official VoD devkit (PyPI ``vod-tudelft``) as an oracle: for the tests, ``m3det bench eval`` and
``m3det score --devkit`` (a user's own files scored by both evaluators, side by side).

The PyPI release 1.0.3 still adds 0.01 to the image boxes and to ``rotation_y`` of the *detections* (the first
argument of its ``calculate_iou_partly``) before computing overlaps; GitHub HEAD removed that (ae5a21e). The
oracle is given a copy of the detection folder with those fields lowered by the same 0.01, which makes its
overlaps HEAD's again. Nothing here is used by m3det's own evaluation.
"""

from __future__ import annotations

import contextlib
import io
import tempfile
from pathlib import Path

import numpy as np

from m3det.errors import M3DetError
from m3det.evaluation.kitti_format import read_label_folder, write_label_file
from m3det.evaluation.vod import REGIONS, VOD_CLASSES

__all__ = ["DEVKIT_DEBUG_OFFSET", "DEVKIT_VERSION", "DEVKIT_KEYS", "devkit_available", "check_devkit",
           "write_devkit_detections", "run_devkit", "score_with_devkit", "max_abs_difference", "format_comparison",
           "COINCIDE_TOLERANCE", "coinciding_boxes"]

DEVKIT_DEBUG_OFFSET = 0.01
"""What vod-tudelft 1.0.3 adds to detection boxes and rotations before its IoUs."""
DEVKIT_CLASSES = [0, 1, 2]
"""Car, Pedestrian, Cyclist in the devkit's class numbering."""
DEVKIT_KEYS = tuple(f"{c}_{m}_all" for c in VOD_CLASSES for m in ("3d", "bev", "aos"))
"""The figures the devkit gives per region (it reports no mAP)."""


def devkit_available() -> bool:
    """True when the devkit and numba import."""
    try:
        import numba  # noqa: F401
        from vod.evaluation import Evaluation  # noqa: F401
    except ImportError:
        return False
    return True


def write_devkit_detections(src: str | Path, dst: str | Path) -> Path:
    """Copy a detection folder with image boxes and ``rotation_y`` lowered by :data:`DEVKIT_DEBUG_OFFSET`."""
    dst = Path(dst)
    dst.mkdir(parents=True, exist_ok=True)
    for fid, labels in read_label_folder(src, require_score=True).items():
        labels.boxes_2d = labels.boxes_2d - DEVKIT_DEBUG_OFFSET
        labels.rotation_y = labels.rotation_y - DEVKIT_DEBUG_OFFSET
        write_label_file(dst / f"{fid}.txt", labels)
    return dst


def run_devkit(gt_dir: str | Path, devkit_det_dir: str | Path) -> dict:
    """The devkit's ``{"entire_area": {...}, "roi": {...}}`` for a folder written by
    :func:`write_devkit_detections` (its progress prints are swallowed).

    Raises:
        M3DetError: the devkit or numba is not installed, or another release (:func:`check_devkit`).
    """
    check_devkit()
    from vod.evaluation import Evaluation

    with contextlib.redirect_stdout(io.StringIO()):
        res = Evaluation(test_annotation_file=str(gt_dir)).evaluate(result_path=str(devkit_det_dir),
                                                                     current_class=DEVKIT_CLASSES)
    return {region: {k: float(v) for k, v in table.items()} for region, table in res.items()}


DEVKIT_VERSION = "1.0.3"
"""The vod-tudelft release whose debug offsets :func:`write_devkit_detections` undoes."""


def check_devkit() -> None:
    """Raise a one-line M3DetError unless the devkit imports and is the release the offset correction is for."""
    from importlib.metadata import PackageNotFoundError, version

    if not devkit_available():
        raise M3DetError(f"the official VoD devkit is not installed; install it with: pip install "
                         f"vod-tudelft=={DEVKIT_VERSION} numba")
    try:
        found = version("vod-tudelft")
    except PackageNotFoundError:
        found = "unknown"
    if found != DEVKIT_VERSION:
        raise M3DetError(f"vod-tudelft {found} is installed; m3det undoes the debug offsets of release "
                         f"{DEVKIT_VERSION} only (pip install vod-tudelft=={DEVKIT_VERSION})")


def score_with_devkit(gt_dir: str | Path, det_dir: str | Path) -> dict:
    """The devkit's figures for a detection folder (16-field KITTI files), through a corrected copy of it in a
    temporary folder: ``{"entire_area": {...}, "roi": {...}}``, keys ``<Class>_<3d|bev|aos>_all``.

    Raises:
        M3DetError: the devkit is missing or another release (:func:`check_devkit`), or it fails on the files.
    """
    with tempfile.TemporaryDirectory(prefix="m3det-devkit-") as tmp:
        copy = write_devkit_detections(det_dir, Path(tmp) / "det")
        try:
            return run_devkit(gt_dir, copy)
        except M3DetError:
            raise
        except Exception as exc:  # the devkit's own failure on a user's files: one line, not its traceback
            raise M3DetError(f"the official VoD devkit failed on {det_dir} against {gt_dir}: "
                             f"{type(exc).__name__}: {exc}") from None


COINCIDE_TOLERANCE = 1e-3
"""Metres and radians: a detection whose location, size and ``rotation_y`` are each this close to a GT box of its
frame *coincides* with it. The devkit's float32 rotated-box overlap breaks down on such pairs (their edges are
collinear to float precision): for 200 random BEV boxes against themselves it gave an IoU below 0.9 for 197 (often
0 or 1/3), for copies moved by 1e-5 for 21, by 1e-4 for 3, by 1e-3 for none (session 20)."""


def coinciding_boxes(gt_dir: str | Path, det_dir: str | Path) -> int:
    """How many detections coincide with a GT box of their frame (:data:`COINCIDE_TOLERANCE`): the devkit's 3D and
    BEV figures are unreliable where there are any (scoring labels against themselves, say); m3det's are not."""
    gts = read_label_folder(gt_dir)
    count = 0
    for fid, det in read_label_folder(det_dir, require_score=True).items():
        gt = gts.get(fid)
        if gt is None or not len(gt) or not len(det):
            continue
        d = np.column_stack([det.loc, det.dims_hwl, det.rotation_y])[:, None, :]
        g = np.column_stack([gt.loc, gt.dims_hwl, gt.rotation_y])[None, :, :]
        count += int((np.abs(d - g) <= COINCIDE_TOLERANCE).all(axis=2).any(axis=1).sum())
    return count


def max_abs_difference(ours: dict, kit: dict) -> float:
    """The largest ``|m3det - devkit|`` AP over every figure the devkit gives (both regions)."""
    return max(abs(ours[region][key] - value) for region in kit for key, value in kit[region].items())


def format_comparison(ours: dict, kit: dict, coinciding: int = 0) -> str:
    """Both evaluators' AP per region, class and metric, side by side, with their differences. The devkit reports
    no mAP: its mAP rows hold the mean of its three classes, marked ``*``, with no difference of their own.
    ``coinciding`` (:func:`coinciding_boxes`) adds a warning line when above 0."""
    lines = ["Official VoD devkit (vod-tudelft; its PyPI release's +0.01 debug offsets undone) on the same files",
             f"  {'region':<12} {'figure':<20} {'m3det':>8} {'devkit':>8} {'|diff|':>8}"]
    for region in REGIONS:
        for key in DEVKIT_KEYS:
            a, b = ours[region][key], kit[region][key]
            lines.append(f"  {region:<12} {key:<20} {a:8.2f} {b:8.2f} {abs(a - b):8.4f}")
        for m in ("3d", "bev"):
            mean = sum(kit[region][f"{c}_{m}_all"] for c in VOD_CLASSES) / len(VOD_CLASSES)
            lines.append(f"  {region:<12} {'mAP_' + m:<20} {ours[region]['mAP_' + m]:8.2f} {mean:7.2f}* {'-':>8}")
    lines.append("  * the devkit reports no mAP: the mean of its three classes")
    lines.append(f"  largest |difference|: {max_abs_difference(ours, kit):.2e} AP points")
    if coinciding:
        lines.append(f"  warning: {coinciding} detection(s) coincide with a ground-truth box (within "
                     f"{COINCIDE_TOLERANCE:g} m / rad); the devkit's float32 rotated-box overlap is unreliable for "
                     f"coinciding boxes, so its 3D and BEV figures are not a reference here")
    return "\n".join(lines)
