"""Box geometry: corners, yaw wrapping, and the KITTI camera label <-> radar-frame box conversion.

Radar-frame boxes are ``[x, y, z, l, w, h, yaw]`` (z at the centre, yaw from +x towards +y). KITTI camera labels
are ``(x, y, z)`` of the **bottom centre** in the rectified camera frame (x right, y down, z forward), ``h w l``
and ``rotation_y`` about camera +y. This module is the only place the two conventions meet.

The conversion is the one the OpenPCDet VoD/TJ4D forks use (datasets-and-evaluation notes §1.5):
``centre_r = T_radar_camera · bottom_cam`` then ``z += h/2``, and ``yaw = -(rotation_y + pi/2)``; the inverse is
exact, so camera -> radar -> camera restores a label to floating-point precision.
"""

from __future__ import annotations

import numpy as np
import torch

from m3det.geometry.transforms import invert_se3, transform_points

__all__ = [
    "wrap_angle",
    "bev_corners",
    "corners_3d",
    "camera_to_radar_boxes",
    "radar_to_camera_boxes",
    "camera_box_corners",
    "project_to_image",
    "image_boxes_from_camera",
    "alpha_from_camera",
    "points_in_boxes_mask",
]

Array = np.ndarray | torch.Tensor


def wrap_angle(angle: Array) -> Array:
    """Wrap to [-pi, pi) (pi maps to -pi), for numpy arrays, torch tensors and floats."""
    if isinstance(angle, torch.Tensor):
        return torch.remainder(angle + torch.pi, 2 * torch.pi) - torch.pi
    out = np.mod(np.asarray(angle, dtype=np.float64) + np.pi, 2 * np.pi) - np.pi
    return out if np.ndim(out) else float(out)


def _stack(xs: list, axis: int):
    return torch.stack(xs, dim=axis) if isinstance(xs[0], torch.Tensor) else np.stack(xs, axis=axis)


def bev_corners(boxes: Array) -> Array:
    """``[N, 7]`` (or ``[N, 5]`` x y l w yaw) boxes -> ``[N, 4, 2]`` BEV corners, counter-clockwise.

    Order: front-right, front-left, rear-left, rear-right, i.e. (l/2,-w/2), (l/2,w/2), (-l/2,w/2), (-l/2,-w/2)
    rotated by yaw.
    """
    if boxes.shape[-1] == 7:
        x, y, l, w, yaw = boxes[..., 0], boxes[..., 1], boxes[..., 3], boxes[..., 4], boxes[..., 6]
    else:
        x, y, l, w, yaw = (boxes[..., i] for i in range(5))
    lib = torch if isinstance(boxes, torch.Tensor) else np
    c, s = lib.cos(yaw), lib.sin(yaw)
    hl, hw = l / 2, w / 2
    dx = _stack([hl, hl, -hl, -hl], -1)
    dy = _stack([-hw, hw, hw, -hw], -1)
    cx = x[..., None] + dx * c[..., None] - dy * s[..., None]
    cy = y[..., None] + dx * s[..., None] + dy * c[..., None]
    return _stack([cx, cy], -1)


def corners_3d(boxes: Array) -> Array:
    """``[N, 7]`` boxes -> ``[N, 8, 3]`` corners: the 4 BEV corners at the bottom, then the same 4 at the top."""
    bev = bev_corners(boxes)
    z, h = boxes[..., 2], boxes[..., 5]
    if isinstance(boxes, torch.Tensor):
        zb = (z - h / 2)[..., None].expand_as(bev[..., 0])
        zt = (z + h / 2)[..., None].expand_as(bev[..., 0])
        bottom = torch.cat([bev, zb[..., None]], -1)
        top = torch.cat([bev, zt[..., None]], -1)
        return torch.cat([bottom, top], -2)
    zb = np.broadcast_to((z - h / 2)[..., None], bev.shape[:-1])
    zt = np.broadcast_to((z + h / 2)[..., None], bev.shape[:-1])
    bottom = np.concatenate([bev, zb[..., None]], -1)
    top = np.concatenate([bev, zt[..., None]], -1)
    return np.concatenate([bottom, top], -2)


def camera_to_radar_boxes(loc: np.ndarray, dims_hwl: np.ndarray, rotation_y: np.ndarray,
                          T_camera_radar: np.ndarray) -> np.ndarray:
    """KITTI camera labels -> ``[N, 7]`` radar-frame boxes.

    Args:
        loc: ``[N, 3]`` bottom centres in the (rectified) camera frame.
        dims_hwl: ``[N, 3]`` h, w, l in metres.
        rotation_y: ``[N]`` KITTI rotation_y (not necessarily wrapped).
        T_camera_radar: ``[4, 4]`` radar -> camera.
    """
    loc = np.asarray(loc, dtype=np.float64).reshape(-1, 3)
    hwl = np.asarray(dims_hwl, dtype=np.float64).reshape(-1, 3)
    ry = np.asarray(rotation_y, dtype=np.float64).reshape(-1)
    centre = transform_points(invert_se3(T_camera_radar), loc)
    centre[:, 2] += hwl[:, 0] / 2
    yaw = wrap_angle(-(ry + np.pi / 2))
    return np.concatenate([centre, hwl[:, [2, 1, 0]], np.reshape(yaw, (-1, 1))], axis=1)


def radar_to_camera_boxes(boxes: np.ndarray, T_camera_radar: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact inverse of :func:`camera_to_radar_boxes`.

    Returns:
        loc ``[N, 3]`` (camera bottom centres), dims_hwl ``[N, 3]``, rotation_y ``[N]`` wrapped to [-pi, pi).
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    bottom = boxes[:, :3].copy()
    bottom[:, 2] -= boxes[:, 5] / 2
    loc = transform_points(T_camera_radar, bottom)
    hwl = boxes[:, [5, 4, 3]]
    ry = wrap_angle(-boxes[:, 6] - np.pi / 2)
    return loc, hwl, np.reshape(ry, (-1,))


def camera_box_corners(loc: np.ndarray, dims_hwl: np.ndarray, rotation_y: np.ndarray) -> np.ndarray:
    """``[N, 8, 3]`` corners of KITTI camera boxes (l along rotated x, h up along -y, w along rotated z)."""
    loc = np.asarray(loc, dtype=np.float64).reshape(-1, 3)
    h, w, l = (np.asarray(dims_hwl, dtype=np.float64).reshape(-1, 3)[:, i] for i in range(3))
    ry = np.asarray(rotation_y, dtype=np.float64).reshape(-1)
    sx = np.array([1, 1, -1, -1, 1, 1, -1, -1]) / 2
    sz = np.array([1, -1, -1, 1, 1, -1, -1, 1]) / 2
    sy = np.array([0, 0, 0, 0, -1, -1, -1, -1])
    x = l[:, None] * sx
    y = h[:, None] * sy
    z = w[:, None] * sz
    c, s = np.cos(ry)[:, None], np.sin(ry)[:, None]
    xr = c * x + s * z
    zr = -s * x + c * z
    return np.stack([xr, y, zr], axis=-1) + loc[:, None, :]


def project_to_image(points_cam: np.ndarray, P2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``[..., 3]`` camera-frame points -> (``[..., 2]`` pixels, ``[...]`` depth)."""
    pts = np.asarray(points_cam, dtype=np.float64)
    hom = np.concatenate([pts, np.ones(pts.shape[:-1] + (1,))], axis=-1) @ np.asarray(P2).T
    depth = hom[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = hom[..., :2] / depth[..., None]
    return uv, depth


def image_boxes_from_camera(loc: np.ndarray, dims_hwl: np.ndarray, rotation_y: np.ndarray, P2: np.ndarray,
                            image_size: tuple[int, int] | None, min_depth: float = 0.1) -> np.ndarray:
    """``[N, 4]`` 2D boxes: min/max of the 8 projected corners, clipped to ``[0, w-1] x [0, h-1]``.

    This is how VoD's label bboxes were made (exact to 0.00 px on the fixture frames). Corners closer than
    ``min_depth`` are clamped to it so that a box reaching behind the camera still gets a finite box.
    """
    corners = camera_box_corners(loc, dims_hwl, rotation_y)
    corners[..., 2] = np.maximum(corners[..., 2], min_depth)
    uv, _ = project_to_image(corners, P2)
    if len(uv) == 0:
        return np.zeros((0, 4))
    out = np.concatenate([uv.min(axis=1), uv.max(axis=1)], axis=1)
    if image_size is not None:
        w, h = image_size
        out[:, [0, 2]] = np.clip(out[:, [0, 2]], 0, w - 1)
        out[:, [1, 3]] = np.clip(out[:, [1, 3]], 0, h - 1)
    return out


def alpha_from_camera(loc: np.ndarray, rotation_y: np.ndarray) -> np.ndarray:
    """KITTI observation angle ``alpha = wrap(rotation_y - atan2(x, z))``."""
    loc = np.asarray(loc, dtype=np.float64).reshape(-1, 3)
    return np.reshape(wrap_angle(np.asarray(rotation_y).reshape(-1) - np.arctan2(loc[:, 0], loc[:, 2])), (-1,))


def points_in_boxes_mask(xyz: np.ndarray, boxes: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """``[M, N]`` bool: point ``n`` of ``[N, >=3]`` lies inside ``[M, 7]`` box ``m`` grown by ``margin`` metres on
    every side (faces included)."""
    xyz = np.asarray(xyz, dtype=np.float64)
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    d = xyz[None, :, :3] - boxes[:, None, :3]                      # [M, N, 3]
    c, s = np.cos(boxes[:, 6])[:, None], np.sin(boxes[:, 6])[:, None]
    lx = d[..., 0] * c + d[..., 1] * s
    ly = -d[..., 0] * s + d[..., 1] * c
    return ((np.abs(lx) <= boxes[:, 3:4] / 2 + margin) & (np.abs(ly) <= boxes[:, 4:5] / 2 + margin)
            & (np.abs(d[..., 2]) <= boxes[:, 5:6] / 2 + margin))
