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
from typing import Mapping

import numpy as np

from m3det.data.labels import KittiLabels
from m3det.errors import M3DetError
from m3det.evaluation.kitti_format import read_label_folder, write_label_file
from m3det.evaluation.vod import REGIONS, VOD_CLASSES

__all__ = ["DEVKIT_DEBUG_OFFSET", "DEVKIT_VERSION", "DEVKIT_KEYS", "devkit_available", "check_devkit",
           "write_devkit_detections", "run_devkit", "score_with_devkit", "max_abs_difference", "format_comparison",
           "SAME_ROTATION_RAD", "aligned_with_gt"]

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


SAME_ROTATION_RAD = 1e-5
"""A detection whose ``rotation_y`` equals, modulo 90 degrees, that of a GT box it may overlap to within this
(files hold 6 decimals) is *aligned* with it: a copy of the label, or a copy moved along one of its edges. The
devkit's float32 rotated-box overlap breaks down when two boxes' edges are collinear (session 20, against m3det's
exact overlap, |difference| > 0.01: 294 of 300 random BEV boxes against themselves, often 0 or 1/3; 173 of 400
copies moved 0.1-0.5 m along an edge; 25, 2 and 0 of 300 copies moved 1e-5, 1e-4 and 1e-3 m in a random
direction). A detector's rotation, uniform against a label's, falls within it of the label's in 1.3e-5 of the pairs (2e-5 of a
quarter turn)."""


def aligned_with_gt(gts: Mapping[str, KittiLabels], dets: Mapping[str, KittiLabels]) -> int:
    """How many detections are aligned with a GT box of their frame (:data:`SAME_ROTATION_RAD`; "may overlap": BEV
    centres closer than the mean of the two boxes' diagonals): where there are any (scoring labels against
    themselves, say) the devkit's 3D and BEV figures are unreliable; m3det's are not. ``gts`` and ``dets``: the
    labels scored (:attr:`~m3det.evaluation.scoring.ScoreReport.gt`, ``.det``); frames of ``dets`` only count."""
    quarter = np.pi / 2
    count = 0
    for fid, det in dets.items():
        gt = gts[fid]
        if not len(gt) or not len(det):
            continue
        turn = np.abs(det.rotation_y[:, None] - gt.rotation_y[None, :]) % quarter
        same = np.minimum(turn, quarter - turn) <= SAME_ROTATION_RAD
        reach = (np.hypot(det.dims_hwl[:, 1], det.dims_hwl[:, 2])[:, None]
                 + np.hypot(gt.dims_hwl[:, 1], gt.dims_hwl[:, 2])[None, :]) / 2
        apart = np.hypot(det.loc[:, None, 0] - gt.loc[None, :, 0], det.loc[:, None, 2] - gt.loc[None, :, 2])
        count += int((same & (apart < reach)).any(axis=1).sum())
    return count


def max_abs_difference(ours: dict, kit: dict) -> float:
    """The largest ``|m3det - devkit|`` AP over every figure the devkit gives (both regions)."""
    return max(abs(ours[region][key] - value) for region in kit for key, value in kit[region].items())


def format_comparison(ours: dict, kit: dict, aligned: int = 0) -> str:
    """Both evaluators' AP per region, class and metric, side by side, with their differences. The devkit reports
    no mAP: its mAP rows hold the mean of its three classes, marked ``*``, with no difference of their own.
    ``aligned`` (:func:`aligned_with_gt`) adds a warning line when above 0."""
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
    if aligned:
        lines.append(f"  warning: {aligned} detection(s) have the rotation of a ground-truth box they may overlap (to "
                     f"{SAME_ROTATION_RAD:g} rad), as copies of the labels do; the devkit's float32 rotated-box "
                     f"overlap is unreliable where edges are collinear, so its 3D and BEV figures are no reference "
                     f"here")
    return "\n".join(lines)
