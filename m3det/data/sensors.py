"""Raw sensor files: radar ``.bin`` point clouds and camera images (shared by the dataset readers)."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
from PIL import Image

from m3det.errors import DataError

__all__ = ["read_points", "points_in_file", "read_image", "read_image_with_size", "read_image_size"]

FLOAT32_BYTES = 4
# Pillow raises these for unreadable, truncated or unknown image data.
_IMAGE_ERRORS = (OSError, SyntaxError, ValueError, Image.DecompressionBombError)


def points_in_file(path: str | Path, num_features: int) -> int:
    """Number of points in a float32 ``[N, F]`` file, from its size alone (DataError when the size is odd)."""
    path = Path(path)
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise DataError(path, f"cannot read radar points ({exc.strerror or exc})") from None
    row = FLOAT32_BYTES * num_features
    if size % row:
        raise DataError(path, f"{size} bytes is not a multiple of {row} (float32 x {num_features} features)")
    return size // row


def read_points(path: str | Path, features: Sequence[str]) -> np.ndarray:
    """``[N, F]`` float32 little-endian radar points, one named column per feature.

    Raises:
        DataError: the size is not a multiple of ``4 * F`` bytes, or a value is NaN or infinite (naming the
            first bad row and feature).
    """
    path = Path(path)
    n = points_in_file(path, len(features))
    try:
        pts = np.fromfile(path, dtype="<f4").reshape(n, len(features))
    except OSError as exc:
        raise DataError(path, f"cannot read radar points ({exc.strerror or exc})") from None
    except ValueError:  # the file changed size since it was measured
        raise DataError(path, "radar points changed while being read") from None
    bad = ~np.isfinite(pts)
    if bad.any():
        row, col = map(int, np.argwhere(bad)[0])
        raise DataError(path, f"point {row} has a non-finite {features[col]} ({pts[row, col]})")
    return pts.astype(np.float32, copy=False)


def read_image(path: str | Path, min_size: tuple[int, int] | None = None) -> np.ndarray:
    """See :func:`read_image_with_size` (the image only)."""
    return read_image_with_size(path, min_size)[0]


def read_image_with_size(path: str | Path, min_size: tuple[int, int] | None = None
                         ) -> tuple[np.ndarray, tuple[int, int]]:
    """``[H, W, 3]`` uint8 RGB (DataError when the file is not a readable image).

    ``min_size`` ``(width, height)``: a JPEG may be decoded at 1/2, 1/4 or 1/8 scale (the DCT's own
    reduction, with pixel centres kept: ``u' + 1/2 = s (u + 1/2)``) as long as the result is at least that
    large. A network that resizes VoD's 1936 x 1216 frames to a few hundred pixels then decodes a quarter
    of them. Other formats, and ``None``, give the full image. Returns the image and the file's own
    ``(width, height)`` (P2's pixels), read from the same open file.
    """
    path = Path(path)
    try:
        with Image.open(path) as im:
            size = (int(im.width), int(im.height))
            if min_size is not None:
                im.draft("RGB", (int(min_size[0]), int(min_size[1])))
            return np.asarray(im.convert("RGB"), dtype=np.uint8), size
    except _IMAGE_ERRORS as exc:
        raise DataError(path, f"not a readable image ({exc})") from None


def read_image_size(path: str | Path) -> tuple[int, int]:
    """``(width, height)`` from the image header, without decoding the pixels."""
    path = Path(path)
    try:
        with Image.open(path) as im:
            return int(im.width), int(im.height)
    except _IMAGE_ERRORS as exc:
        raise DataError(path, f"not a readable image ({exc})") from None
