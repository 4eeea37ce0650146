"""Camera-image PNG of one frame: projected radar points coloured by compensated velocity, GT boxes green and
predictions red as projected 3D wireframes.

Projection is ``calib.T_image_radar`` (radar frame -> pixels, pixel centres at integers). A box is drawn only
when all 8 corners are in front of the camera (closer than :data:`MIN_DEPTH_M` would smear across the image).
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from m3det.geometry.boxes import corners_3d
from m3det.io import atomic_write_bytes
from m3det.structures import Boxes3D, Calibration
from m3det.viz.colors import GT_COLOR, PRED_COLOR, velocity_limit, velocity_rgb

__all__ = ["project_radar", "render_image", "BOX_EDGES"]

MIN_DEPTH_M = 0.1
POINT_RADIUS_PX = 2
LINE_WIDTH_PX = 2
BOX_EDGES = ((0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7))
"""Edges of :func:`~m3det.geometry.boxes.corners_3d`'s 8 corners (bottom ring, top ring, pillars)."""
FRONT_EDGE = (0, 5)
"""A diagonal across the front face (corners 0, 1 bottom and 4, 5 top are the front) marks the heading."""


def project_radar(xyz: np.ndarray, calib: Calibration, scale: tuple[float, float] = (1.0, 1.0)
                  ) -> tuple[np.ndarray, np.ndarray]:
    """``[..., 3]`` radar-frame points -> (``[..., 2]`` pixels, ``[...]`` depth in metres).

    ``scale``: the drawn image's size over the file's (P2's) per axis, pixel centres kept
    (``u' + 1/2 = s (u + 1/2)``), for an image the reader decoded reduced.
    """
    pts = np.asarray(xyz, dtype=np.float64)
    T = calib.T_image_radar
    hom = pts @ T[:, :3].T + T[:, 3]
    depth = hom[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = hom[..., :2] / depth[..., None]
    s = np.asarray(scale, dtype=np.float64)
    return s * (uv + 0.5) - 0.5, depth


def _draw_boxes(draw: ImageDraw.ImageDraw, boxes: Boxes3D, calib: Calibration, color, with_scores: bool,
                scale: tuple[float, float]) -> None:
    if len(boxes) == 0:
        return
    uv, depth = project_radar(corners_3d(boxes.boxes), calib, scale)  # [N, 8, 2], [N, 8]
    for i in range(len(boxes)):
        if np.any(depth[i] < MIN_DEPTH_M):
            continue
        for a, b in (*BOX_EDGES, FRONT_EDGE):
            draw.line([tuple(uv[i, a]), tuple(uv[i, b])], fill=color, width=LINE_WIDTH_PX)
        if with_scores:
            top = uv[i].min(axis=0)
            draw.text((float(top[0]), float(top[1]) - 10), f"{boxes.scores[i]:.2f}", fill=color)


def render_image(path: str | Path, image: np.ndarray, calib: Calibration, points_xyz: np.ndarray | None = None,
                 velocity: np.ndarray | None = None, gt: Boxes3D | None = None,
                 pred: Boxes3D | None = None) -> Path:
    """Draw the overlays on ``image`` (``[H, W, 3]`` uint8 RGB: the file's size, or a reduced decode of it when
    ``calib.image_size`` says the file is larger) and write a PNG atomically."""
    canvas = Image.fromarray(np.asarray(image, dtype=np.uint8)).convert("RGB")
    draw = ImageDraw.Draw(canvas)
    w, h = canvas.size
    fw, fh = calib.image_size or (w, h)
    scale = (w / fw, h / fh)
    if points_xyz is not None and len(points_xyz):
        uv, depth = project_radar(points_xyz, calib, scale)
        keep = (depth > MIN_DEPTH_M) & (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
        if velocity is not None:
            colors = velocity_rgb(velocity, velocity_limit(velocity))
        else:
            colors = np.full((len(uv), 3), 255, dtype=np.uint8)
        r = POINT_RADIUS_PX
        for (u, v), c in zip(uv[keep], colors[keep]):
            draw.ellipse([u - r, v - r, u + r, v + r], fill=tuple(int(x) for x in c))
    if gt is not None:
        _draw_boxes(draw, gt, calib, GT_COLOR, with_scores=False, scale=scale)
    if pred is not None:
        _draw_boxes(draw, pred, calib, PRED_COLOR, with_scores=True, scale=scale)
    buf = io.BytesIO()
    canvas.save(buf, format="PNG")
    atomic_write_bytes(path, buf.getvalue())
    return Path(path)
