"""KITTI object label lines (``label_2/<id>.txt``), shared by the VoD and TJ4DRadSet readers.

Fields: ``type f2 occluded alpha x1 y1 x2 y2 h w l x y z rotation_y [score]`` (15 or 16 fields), camera frame,
``x y z`` the bottom centre. The second field means different things per source (datasets notes §1.5, §4.4):
VoD's 0/1 moving flag, a track id (VoD track-id release, synthetic data), or TJ4DRadSet's truncation flag;
it is never read as truncation for VoD. ``DontCare`` lines are skipped; class names are kept as written.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from m3det.errors import DataError
from m3det.geometry.boxes import camera_to_radar_boxes
from m3det.structures import Boxes3D

__all__ = ["KittiLabels", "parse_label_text", "read_labels", "to_boxes3d", "check_track_ids", "Field2"]

MIN_FIELDS = 15
MAX_FIELDS = 16
"""A label line is ``MIN_FIELDS`` fields, plus the score in detection files and VoD's labels."""
DIMS = slice(7, 10)
"""h w l (fields 9-11 of a line) among the numeric fields after the type."""
IGNORED_TYPE = "DontCare"
Field2 = Literal["moving", "track_id", "truncated"]


@dataclass
class KittiLabels:
    """The parsed lines of one label file (DontCare removed), N objects.

    Attributes:
        names: ``[N]`` object, class names as written.
        field2: ``[N]`` float64, the raw second field.
        occluded: ``[N]`` int64.
        alpha: ``[N]`` float64.
        boxes_2d: ``[N, 4]`` float64 ``x1 y1 x2 y2``.
        dims_hwl: ``[N, 3]`` float64.
        loc: ``[N, 3]`` float64 camera-frame bottom centres.
        rotation_y: ``[N]`` float64, as written (VoD's are not wrapped).
        score: ``[N]`` float64, the 16th field, or None when the file has 15 fields.
        lines: ``[N]`` int64, 1-based line numbers (for error messages).
    """

    names: np.ndarray
    field2: np.ndarray
    occluded: np.ndarray
    alpha: np.ndarray
    boxes_2d: np.ndarray
    dims_hwl: np.ndarray
    loc: np.ndarray
    rotation_y: np.ndarray
    score: np.ndarray | None
    lines: np.ndarray

    def __len__(self) -> int:
        return len(self.names)


def parse_label_text(text: str, path: str | Path | None = None) -> KittiLabels:
    """Parse label lines; blank lines are ignored.

    Raises:
        DataError: naming the line, for a line without 15 or 16 fields, a non-numeric or non-finite
            numeric field, a non-integer occlusion level, or a dimension (h, w, l) that is not positive.
            ``DontCare`` lines are only checked for their field count.
    """
    names, nums, scores, lines = [], [], [], []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        parts = raw.split()
        if not parts:
            continue
        if not MIN_FIELDS <= len(parts) <= MAX_FIELDS:
            raise DataError(path, f"label line has {len(parts)} fields, expected {MIN_FIELDS} or {MAX_FIELDS}",
                            line=lineno)
        if parts[0] == IGNORED_TYPE:
            continue
        try:
            values = [float(v) for v in parts[1:]]
        except ValueError:
            bad = next(i for i, v in enumerate(parts[1:], start=2) if not _is_float(v))
            raise DataError(path, f"label field {bad} is not a number: {parts[bad - 1]!r}", line=lineno) from None
        if not np.all(np.isfinite(values)):
            raise DataError(path, "label line has a non-finite number", line=lineno)
        if values[1] != int(values[1]):
            raise DataError(path, f"label field 3 (occluded) is not an integer: {parts[2]!r}", line=lineno)
        if min(values[DIMS]) <= 0:
            raise DataError(path, "label dimensions h w l (fields 9-11) must be positive, got "
                                  f"{' '.join(parts[1:][DIMS])}", line=lineno)
        names.append(parts[0])
        nums.append(values[: MIN_FIELDS - 1])
        scores.append(values[MIN_FIELDS - 1] if len(values) >= MIN_FIELDS else None)
        lines.append(lineno)
    arr = np.asarray(nums, dtype=np.float64).reshape(-1, MIN_FIELDS - 1)
    has_score = bool(scores) and all(s is not None for s in scores)
    return KittiLabels(
        names=np.asarray(names, dtype=object),
        field2=arr[:, 0].copy(),
        occluded=arr[:, 1].astype(np.int64),
        alpha=arr[:, 2].copy(),
        boxes_2d=arr[:, 3:7].copy(),
        dims_hwl=arr[:, 7:10].copy(),
        loc=arr[:, 10:13].copy(),
        rotation_y=arr[:, 13].copy(),
        score=np.asarray(scores, dtype=np.float64) if has_score else None,
        lines=np.asarray(lines, dtype=np.int64),
    )


def _is_float(v: str) -> bool:
    try:
        float(v)
    except ValueError:
        return False
    return True


def read_labels(path: str | Path) -> KittiLabels:
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(path, f"cannot read labels ({getattr(exc, 'strerror', None) or exc})") from None
    return parse_label_text(text, path)


def to_boxes3d(labels: KittiLabels, T_camera_radar: np.ndarray, field2: Field2,
               path: str | Path | None = None) -> Boxes3D:
    """Radar-frame :class:`Boxes3D` from camera-frame labels.

    ``field2`` says how the second field is stored: ``moving`` (must be 0 or 1) fills ``moving``;
    ``track_id`` (must be a non-negative integer) fills ``track_ids``; ``truncated`` stores neither.
    """
    moving, track_ids = field2_values(labels, field2, path)
    boxes = camera_to_radar_boxes(labels.loc, labels.dims_hwl, labels.rotation_y, T_camera_radar)
    return Boxes3D(boxes=boxes, names=labels.names, scores=labels.score, boxes_2d=labels.boxes_2d,
                   track_ids=track_ids, occluded=labels.occluded, moving=moving)


def field2_values(labels: KittiLabels, field2: Field2, path: str | Path | None = None
                  ) -> tuple[np.ndarray | None, np.ndarray | None]:
    """``(moving, track_ids)`` from the second field as ``field2`` reads it (the other None; both None for
    ``truncated``).

    Raises:
        DataError: a ``moving`` value other than 0 or 1, a ``track_id`` that is no non-negative integer (naming
            the file and line).
    """
    f2 = labels.field2
    moving = track_ids = None
    if field2 == "moving":
        bad = np.flatnonzero(~np.isin(f2, (0.0, 1.0)))
        if len(bad):
            i = bad[0]
            raise DataError(path, f"label field 2 is {f2[i]:g}, not a 0/1 moving flag "
                                  "(track-id labels need data.label_field2: track_id)", line=int(labels.lines[i]))
        moving = f2.astype(np.int64)
    elif field2 == "track_id":
        bad = np.flatnonzero((f2 != np.round(f2)) | (f2 < 0))
        if len(bad):
            i = bad[0]
            raise DataError(path, f"label field 2 is {f2[i]:g}, not a non-negative integer track id",
                            line=int(labels.lines[i]))
        track_ids = f2.astype(np.int64)
    return moving, track_ids


def check_track_ids(track_ids: np.ndarray, path: str | Path | None, remedy: str) -> None:
    """Tracking needs field 2 to tell a frame's objects apart: a repeated id means the file carries none (plain
    KITTI labels with 0 there, VoD's 0/1 flags), and the CLEAR MOT matcher cannot pair objects by it.

    Raises:
        DataError: naming the file, for two objects with the same track id; ``remedy`` ends the message.
    """
    ids, counts = np.unique(np.asarray(track_ids), return_counts=True)
    if len(ids) and counts.max() > 1:
        i = int(np.argmax(counts))
        raise DataError(path, f"label field 2 gives track id {ids[i]:g} to {counts[i]} objects: expected a per-object "
                              f"track id ({remedy})")
