"""KITTI label files for evaluation: detection lines that the official devkits read, and GT/detection folders.

A detection line has 16 fields separated by single spaces (the VoD devkit splits on ``' '``, so a double space
breaks its parse)::

    type truncated occluded alpha x1 y1 x2 y2 h w l x y z rotation_y score

in the rectified camera frame with ``x y z`` the box's bottom centre, ``x1 y1 x2 y2`` the projected 3D box clipped
to the image (VoD's 2D height filter needs a real box), truncation and occlusion ``-1`` (unknown), and the score
last. Every evaluated frame gets a file; a frame without detections gets an empty one, because both devkits take
the set of evaluated frames from the detection files.

Label values are parsed by :mod:`m3det.data.labels` (one parser for the whole project); this module adds the
evaluation's stricter checks: exactly 15 or 16 fields per line, and a score on every detection line.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

import numpy as np

from m3det.data.labels import KittiLabels, parse_label_text
from m3det.errors import DataError
from m3det.geometry.boxes import alpha_from_camera, image_boxes_from_camera, radar_to_camera_boxes
from m3det.io import atomic_write_text
from m3det.structures import Boxes3D, Calibration

__all__ = [
    "KittiLabels",
    "LABEL_FIELDS",
    "DETECTION_FIELDS",
    "UNKNOWN",
    "camera_detections",
    "format_label_lines",
    "write_label_file",
    "write_detections",
    "read_label_file",
    "read_label_folder",
    "frame_ids_in",
]

LABEL_FIELDS = 15
"""Fields of a ground-truth line (no score)."""
DETECTION_FIELDS = 16
"""Fields of a detection line (score last)."""
UNKNOWN = -1
"""Value written for truncation and occlusion, which a detector does not estimate."""
_FLOAT = "{:.6f}"


def camera_detections(boxes: Boxes3D, calib: Calibration) -> KittiLabels:
    """Radar-frame detections -> KITTI camera-frame objects (bottom centre, h w l, rotation_y, 2D box, alpha).

    The 2D box is the projection of the 8 camera-frame corners with ``P2``, clipped to the image when
    ``calib.image_size`` is known (unclipped otherwise).
    """
    loc, hwl, ry = radar_to_camera_boxes(boxes.boxes, calib.T_camera_radar)
    n = len(boxes)
    return KittiLabels(
        names=np.asarray(boxes.names, dtype=object),
        field2=np.full(n, float(UNKNOWN)),
        occluded=np.full(n, UNKNOWN, dtype=np.int64),
        alpha=alpha_from_camera(loc, ry),
        boxes_2d=image_boxes_from_camera(loc, hwl, ry, calib.P2, calib.image_size),
        dims_hwl=hwl,
        loc=loc,
        rotation_y=ry,
        score=np.asarray(boxes.scores, dtype=np.float64),
        lines=np.arange(1, n + 1, dtype=np.int64),
    )


def format_label_lines(labels: KittiLabels) -> str:
    """The objects as KITTI lines joined by newlines (16 fields when ``labels.score`` is set, else 15)."""
    out = []
    has_score = labels.score is not None
    for i in range(len(labels)):
        name = str(labels.names[i])
        if not name or any(c.isspace() for c in name):
            raise ValueError(f"class name {name!r} cannot be written to a KITTI line (empty or has whitespace)")
        f2 = labels.field2[i]
        values = [
            f"{int(f2)}" if f2 == int(f2) else _FLOAT.format(f2),
            str(int(labels.occluded[i])),
            _FLOAT.format(labels.alpha[i]),
            *(_FLOAT.format(v) for v in labels.boxes_2d[i]),
            *(_FLOAT.format(v) for v in labels.dims_hwl[i]),
            *(_FLOAT.format(v) for v in labels.loc[i]),
            _FLOAT.format(labels.rotation_y[i]),
        ]
        if has_score:
            values.append(_FLOAT.format(labels.score[i]))
        out.append(" ".join([name, *values]))
    return "".join(line + "\n" for line in out)


def write_label_file(path: str | Path, labels: KittiLabels) -> Path:
    """Write one label file atomically (empty file for no objects)."""
    path = Path(path)
    atomic_write_text(path, format_label_lines(labels))
    return path


def write_detections(folder: str | Path, frame_id: str, boxes: Boxes3D, calib: Calibration) -> Path:
    """Write ``folder/<frame_id>.txt`` with one 16-field camera-frame line per radar-frame detection.

    ``boxes.scores`` is the score; ``boxes.names`` the class names. Apply
    :func:`m3det.evaluation.filters.filter_detections` first so that the file holds what the protocol scores.
    """
    return write_label_file(Path(folder) / f"{frame_id}.txt", camera_detections(boxes, calib))


def read_label_file(path: str | Path, require_score: bool = False) -> KittiLabels:
    """Parse one label file.

    Raises:
        DataError: naming the file and line, for a line without 15 or 16 fields, a non-numeric field, or (with
            ``require_score``) a line without the 16th, score field.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(path, f"cannot read label file ({getattr(exc, 'strerror', None) or exc})") from None
    expected = (DETECTION_FIELDS,) if require_score else (LABEL_FIELDS, DETECTION_FIELDS)
    for lineno, raw in enumerate(text.splitlines(), start=1):
        n = len(raw.split())
        if n and n not in expected:
            want = " or ".join(str(e) for e in expected)
            what = "detection line (score last)" if require_score else "label line"
            raise DataError(path, f"{what} has {n} fields, expected {want}", line=lineno)
    labels = parse_label_text(text, path)
    if labels.score is None and require_score:  # an empty (or all-DontCare) detection file
        labels.score = np.zeros(len(labels))
    return labels


def frame_ids_in(folder: str | Path, what: str = "label") -> list[str]:
    """Sorted stems of the ``*.txt`` files directly in ``folder`` (of ``what`` files, for the error)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError(folder, f"not a folder of KITTI {what} files")
    return sorted(p.stem for p in folder.glob("*.txt") if p.is_file())


def read_label_folder(folder: str | Path, frame_ids: Iterable[str] | None = None,
                      require_score: bool = False) -> dict[str, KittiLabels]:
    """``{frame_id: KittiLabels}`` for the given frames, or for every ``*.txt`` in the folder.

    Raises:
        DataError: the folder does not exist, a requested frame has no file, or a file is malformed; named as
            detection files with ``require_score``.
    """
    folder = Path(folder)
    what = "detection" if require_score else "label"
    ids = frame_ids_in(folder, what) if frame_ids is None else list(frame_ids)
    if frame_ids is not None and not folder.is_dir():
        raise DataError(folder, f"not a folder of KITTI {what} files")
    out: dict[str, KittiLabels] = {}
    for fid in ids:
        path = folder / f"{fid}.txt"
        if not path.is_file():
            raise DataError(path, f"no {what} file for frame {fid}")
        out[fid] = read_label_file(path, require_score=require_score)
    return out
