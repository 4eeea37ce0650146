"""Frame -> network tensors: FoV and range crop, radar feature normalisation, augmentation, image resize, collate.

Every geometric change is recorded as a 4x4 matrix so that projections and pose chains can undo it:

- ``radar_aug`` maps the original radar frame to the augmented one (flip y, rotate about z, scale, translate,
  in that order, as OpenPCDet's world augmentations). Points and boxes move together.
- ``img_aug`` maps original pixel coordinates ``(u, v, d, 1)`` to network-input ones (resize, crop or pad,
  horizontal flip); depth is untouched. Pixel centres sit at integer coordinates, as in the projection P2.
- ``T_image_radar`` maps an original radar point to ``(u*d, v*d, d, 1)`` of the original image, so the full chain
  augmented radar point -> network pixel is ``img_aug . dehom(T_image_radar . radar_aug^-1 . p)``.

The radar and image augmentations are drawn independently; the camera lift (models/lss.py) undoes ``img_aug``
and re-applies ``radar_aug``, so the camera BEV lands on the augmented radar BEV.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from m3det.config import Config
from m3det.errors import ConfigError, DataError
from m3det.geometry.boxes import wrap_angle
from m3det.geometry.transforms import rot_z, transform_boxes
from m3det.structures import Batch, Boxes3D, Frame, SampleMeta

__all__ = ["Sample", "Pipeline", "collate", "image_matrix_4x4", "camera_dropped", "XYZ"]

XYZ = ("x", "y", "z")
"""Point columns that stay in metres (pillars, projection and stage 2 read them)."""
RGB_MAX = 255.0


@dataclass
class Sample:
    """One frame as tensors (see :class:`~m3det.structures.Batch` for the meaning of each field)."""

    points: torch.Tensor
    point_features: tuple[str, ...]
    radar_aug: torch.Tensor
    meta: SampleMeta
    image: torch.Tensor | None = None
    T_image_radar: torch.Tensor | None = None
    img_aug: torch.Tensor | None = None
    gt_boxes: torch.Tensor | None = None
    gt_labels: torch.Tensor | None = None


def image_matrix_4x4(calib_P2: np.ndarray, T_camera_radar: np.ndarray) -> np.ndarray:
    """``[4, 4]``: radar ``(x, y, z, 1)`` -> ``(u*d, v*d, d, 1)``; P2 padded with ``[0, 0, 0, 1]`` so it inverts."""
    P4 = np.eye(4)
    P4[:3, :4] = calib_P2
    return P4 @ T_camera_radar


_CRC_RANGE = 2 ** 32
"""crc32 values lie in [0, 2**32)."""


def _pixel_affine(scale_x: float, scale_y: float, off_x: float, off_y: float) -> np.ndarray:
    """``[4, 4]`` acting on ``(u, v, d, 1)``: ``u' = scale_x * u + off_x`` (likewise v), depth kept."""
    A = np.eye(4)
    A[0, 0], A[1, 1], A[0, 3], A[1, 3] = scale_x, scale_y, off_x, off_y
    return A


def camera_dropped(frame: Frame, fraction: float, seed: int) -> bool:
    """Whether ``data.camera_dropout`` blacks out ``frame``'s image: a hash of (seed, clip, frame id) mapped to
    [0, 1) is below ``fraction`` (the same frames on every run and in every model)."""
    if fraction <= 0:
        return False
    h = zlib.crc32(f"{seed}/{frame.clip}/{frame.frame_id}".encode())
    return h / _CRC_RANGE < fraction


class Pipeline:
    """Turns a :class:`Frame` into a :class:`Sample`. ``train=True`` applies ``training.augment`` (if enabled).

    Random draws come from the ``rng`` passed to :meth:`__call__`, else from the pipeline's own generator
    (seeded by ``seed`` or ``training.seed``); data-loader workers should pass one generator per sample.

    Build-time checks (a :class:`ConfigError` naming the key): x, y, z must be among ``data.used_features``
    and are never normalised; ``data.feature_mean`` / ``feature_std`` must name the same known features and
    the standard deviations must be positive.
    """

    def __init__(self, cfg: Config, *, train: bool, seed: int | None = None):
        self.cfg = cfg
        d = cfg.data
        self.train = train
        self.aug = cfg.training.augment
        self.augment = train and self.aug.enabled
        self.rng = np.random.default_rng(cfg.training.seed if seed is None else seed)
        self.classes = list(d.classes)
        self.class_map = dict(d.class_map)
        self.range = np.asarray(d.point_cloud_range, dtype=np.float64)
        self.used = tuple(d.used_features)
        missing = [f for f in XYZ if f not in self.used]
        if missing:
            raise ConfigError(f"data.used_features: must contain x, y and z (missing {missing})")
        self.xyz = [self.used.index(f) for f in XYZ]
        if set(d.feature_mean) != set(d.feature_std):
            raise ConfigError(f"data.feature_std: must name the same features as data.feature_mean "
                              f"({sorted(d.feature_mean)} vs {sorted(d.feature_std)})")
        unknown = [k for k in d.feature_mean if k not in d.point_features]
        if unknown:
            raise ConfigError(f"data.feature_mean: {unknown} are not in data.point_features")
        geometric = [k for k in d.feature_mean if k in XYZ]
        if geometric:
            raise ConfigError(f"data.feature_mean: {geometric} must stay in metres (the pillar grid reads them)")
        bad_std = [k for k, v in d.feature_std.items() if v <= 0]
        if bad_std:
            raise ConfigError(f"data.feature_std: {bad_std} must be positive")
        self.mean = np.array([d.feature_mean.get(f, 0.0) for f in self.used], dtype=np.float32)
        self.std = np.array([d.feature_std.get(f, 1.0) for f in self.used], dtype=np.float32)
        m = cfg.model
        self.use_camera = m.detector == "camera_radar" and m.camera.enabled
        self.image_size = None if d.image_size is None else (int(d.image_size[0]), int(d.image_size[1]))
        self.image_mean = torch.tensor(m.camera.image_mean, dtype=torch.float32).view(3, 1, 1)
        self.image_std = torch.tensor(m.camera.image_std, dtype=torch.float32).view(3, 1, 1)

    # ------------------------------------------------------------------------------------------ frame
    def __call__(self, frame: Frame, rng: np.random.Generator | None = None) -> Sample:
        rng = self.rng if rng is None else rng
        where = frame.image_path or f"frame {frame.clip}/{frame.frame_id}"
        points = self._select_features(frame, where)
        c = self.xyz
        if self.cfg.data.fov_points_only:
            points = points[self._in_fov(frame, points[:, c], where)]

        radar_aug = self._draw_radar_aug(rng)
        points = points.copy()
        points[:, c] = (points[:, c].astype(np.float64) @ radar_aug[:3, :3].T + radar_aug[:3, 3]).astype(np.float32)
        points = points[self._in_range(points[:, c])]
        points = (points - self.mean) / self.std

        gt_boxes = gt_labels = None
        if frame.labels is not None:
            gt_boxes, gt_labels = self._targets(frame.labels, radar_aug)

        image = T_ir = img_aug = None
        input_size = None
        if self.use_camera:
            if frame.image is None:
                raise DataError(where, "model.camera is enabled but the frame has no image")
            image, A = self._image(self._camera_image(frame), rng, frame.calib.image_size)
            input_size = (int(image.shape[-1]), int(image.shape[-2]))
            T_ir = torch.from_numpy(image_matrix_4x4(frame.calib.P2, frame.calib.T_camera_radar)).float()[None]
            img_aug = torch.from_numpy(A).float()[None]
            image = image[None]

        meta = SampleMeta(frame_id=frame.frame_id, clip=frame.clip, index=frame.index, time=frame.time,
                          calib=frame.calib, pose=frame.pose, input_size=input_size)
        return Sample(points=torch.from_numpy(np.ascontiguousarray(points, dtype=np.float32)),
                      point_features=self.used, radar_aug=torch.from_numpy(radar_aug).float(), meta=meta, image=image,
                      T_image_radar=T_ir, img_aug=img_aug, gt_boxes=gt_boxes, gt_labels=gt_labels)

    def _camera_image(self, frame: Frame) -> np.ndarray:
        """The frame's image, or an all-black one of its size where ``data.camera_dropout`` drops it (eval only)."""
        if self.train or not camera_dropped(frame, self.cfg.data.camera_dropout, self.cfg.data.camera_dropout_seed):
            return frame.image
        return np.zeros_like(frame.image)

    # ------------------------------------------------------------------------------------------ radar
    def _select_features(self, frame: Frame, where) -> np.ndarray:
        pts = np.asarray(frame.points, dtype=np.float32)
        names = tuple(frame.point_features)
        if pts.ndim != 2 or pts.shape[1] != len(names):
            raise DataError(where, f"radar points have shape {pts.shape}, expected [N, {len(names)}] ({names})")
        missing = [f for f in self.used if f not in names]
        if missing:
            raise DataError(where, f"radar points lack the used features {missing} (they have {names})")
        return pts[:, [names.index(f) for f in self.used]]

    def _in_fov(self, frame: Frame, xyz: np.ndarray, where) -> np.ndarray:
        """``[N]`` mask of points in front of the camera that project inside the image."""
        if frame.calib.image_size is not None:      # the file's size: P2's pixels, even for a reduced decode
            w, h = frame.calib.image_size
        elif frame.image is not None:
            w, h = frame.image.shape[1], frame.image.shape[0]
        else:
            raise DataError(where, "data.fov_points_only needs the image size, but the frame has no image "
                                   "and its calibration no image_size")
        hom = xyz.astype(np.float64) @ frame.calib.T_image_radar[:, :3].T + frame.calib.T_image_radar[:, 3]
        depth = hom[:, 2]
        front = depth > 0
        u = np.where(front, hom[:, 0] / np.where(front, depth, 1.0), -1.0)
        v = np.where(front, hom[:, 1] / np.where(front, depth, 1.0), -1.0)
        return front & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)

    def _in_range(self, xyz: np.ndarray) -> np.ndarray:
        lo, hi = self.range[:3], self.range[3:]
        return np.all((xyz >= lo) & (xyz < hi), axis=1)

    def _draw_radar_aug(self, rng: np.random.Generator) -> np.ndarray:
        """``[4, 4]`` = translate . scale . rotate . flip (identity when not augmenting)."""
        T = np.eye(4)
        if not self.augment:
            return T
        a = self.aug
        flip = np.eye(4)
        if rng.random() < a.flip_y_prob:
            flip[1, 1] = -1.0
        rot = np.eye(4)
        rot[:3, :3] = rot_z(rng.uniform(*a.rotation_range))
        scale = np.diag([*([rng.uniform(*a.scale_range)] * 3), 1.0])
        trans = np.eye(4)
        trans[:3, 3] = rng.normal(0.0, 1.0, 3) * np.asarray(a.translation_std)
        return trans @ scale @ rot @ flip

    def _targets(self, labels: Boxes3D, radar_aug: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """Training classes only, moved by ``radar_aug``, centres inside the range -> ``[M, 7]``, ``[M]``."""
        names = [self.class_map.get(str(n), str(n)) for n in labels.names]
        keep = np.array([n in self.classes for n in names], dtype=bool)
        boxes = labels.boxes[keep]
        ids = np.array([self.classes.index(n) for n, k in zip(names, keep) if k], dtype=np.int64)
        # A similarity transform: transform_boxes moves centres and re-measures yaw (flip included); sizes scale.
        scale = float(np.cbrt(abs(np.linalg.det(radar_aug[:3, :3]))))
        boxes = transform_boxes(radar_aug, boxes)
        boxes[:, 3:6] *= scale
        boxes[:, 6] = wrap_angle(boxes[:, 6])
        lo, hi = self.range[:3], self.range[3:]
        inside = np.all((boxes[:, :2] >= lo[:2]) & (boxes[:, :2] < hi[:2]), axis=1)
        return torch.from_numpy(boxes[inside]).float(), torch.from_numpy(ids[inside])

    # ------------------------------------------------------------------------------------------ image
    def _image(self, rgb: np.ndarray, rng: np.random.Generator, file_size: tuple[int, int] | None = None
               ) -> tuple[torch.Tensor, np.ndarray]:
        """``[H0', W0', 3]`` uint8 -> (``[3, H, W]`` normalised float32, ``[4, 4]`` img_aug).

        ``file_size`` ``(W0, H0)``: the image's size in the file, which P2 refers to, when the reader decoded
        it reduced (``[H0', W0']``); img_aug maps the file's pixels, so the reduction is part of the resize.
        """
        w0, h0 = file_size or (rgb.shape[1], rgb.shape[0])
        wt, ht = self.image_size or (w0, h0)
        r = rng.uniform(*self.aug.image_resize_range) if self.augment else 1.0
        new_w, new_h = max(1, int(round(wt * r))), max(1, int(round(ht * r)))
        sx, sy = new_w / w0, new_h / h0
        rgb = np.ascontiguousarray(rgb) if rgb.flags.writeable else np.array(rgb)  # readers may hand read-only arrays
        img = torch.from_numpy(rgb).permute(2, 0, 1).float().div_(RGB_MAX)
        if (new_w, new_h) != (rgb.shape[1], rgb.shape[0]):
            img = F.interpolate(img[None], size=(new_h, new_w), mode="bilinear", align_corners=False,
                                antialias=True)[0]
        img = (img - self.image_mean) / self.image_std
        # Resize with half-pixel centres: u' + 1/2 = s (u + 1/2).
        A = _pixel_affine(sx, sy, 0.5 * (sx - 1.0), 0.5 * (sy - 1.0))
        # Crop (or pad, with the normalised mean colour 0) back to the input size.
        ox = self._offset(new_w - wt, rng)
        oy = self._offset(new_h - ht, rng)
        out = torch.zeros(3, ht, wt)
        src_x, src_y = max(ox, 0), max(oy, 0)
        dst_x, dst_y = max(-ox, 0), max(-oy, 0)
        cw, ch = min(new_w - src_x, wt - dst_x), min(new_h - src_y, ht - dst_y)
        out[:, dst_y:dst_y + ch, dst_x:dst_x + cw] = img[:, src_y:src_y + ch, src_x:src_x + cw]
        A = _pixel_affine(1.0, 1.0, -float(ox), -float(oy)) @ A
        if self.augment and rng.random() < self.aug.image_flip_prob:
            out = out.flip(-1)
            A = _pixel_affine(-1.0, 1.0, float(wt - 1), 0.0) @ A
        return out.contiguous(), A

    def _offset(self, excess: int, rng: np.random.Generator) -> int:
        """Crop offset: random over the excess (training), centred otherwise."""
        if excess == 0:
            return 0
        lo, hi = min(0, excess), max(0, excess)
        if self.augment:
            return int(rng.integers(lo, hi + 1))
        return int(math.floor(excess / 2))


# ---------------------------------------------------------------------------------------------- collate
def pad_targets(boxes: list[torch.Tensor], labels: list[torch.Tensor]
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-sample targets ``[M_b, 7]`` / ``[M_b]`` -> padded ``[B, M, 7]`` boxes, ``[B, M]`` labels (-1 where
    padded) and ``[B, M]`` valid mask, M = the largest M_b."""
    B, M = len(boxes), max((len(b) for b in boxes), default=0)
    gt_boxes = torch.zeros(B, M, 7)
    gt_labels = torch.full((B, M), -1, dtype=torch.int64)
    gt_valid = torch.zeros(B, M, dtype=torch.bool)
    for b, (bx, lb) in enumerate(zip(boxes, labels)):
        k = len(bx)
        gt_boxes[b, :k], gt_labels[b, :k], gt_valid[b, :k] = bx, lb, True
    return gt_boxes, gt_labels, gt_valid


def collate(samples: list[Sample]) -> Batch:
    """Stack samples into a :class:`Batch`; points are concatenated with their sample index, boxes padded."""
    if not samples:
        raise ValueError("collate needs at least one sample")
    point_features = samples[0].point_features
    if any(s.point_features != point_features for s in samples):
        raise DataError(None, "cannot batch samples with different point features")
    B = len(samples)
    points = torch.cat([s.points for s in samples])
    point_batch = torch.cat([torch.full((len(s.points),), b, dtype=torch.int64) for b, s in enumerate(samples)])
    radar_aug = torch.stack([s.radar_aug for s in samples])

    images = T_ir = img_aug = None
    with_img = [s.image is not None for s in samples]
    if any(with_img):
        if not all(with_img):
            raise DataError(None, "cannot batch frames with and without images")
        shapes = {tuple(s.image.shape) for s in samples}
        if len(shapes) != 1:
            raise DataError(None, f"cannot batch images of different sizes {sorted(shapes)}; set data.image_size")
        images = torch.stack([s.image for s in samples])
        T_ir = torch.stack([s.T_image_radar for s in samples])
        img_aug = torch.stack([s.img_aug for s in samples])

    gt_boxes = gt_labels = gt_valid = None
    with_gt = [s.gt_boxes is not None for s in samples]
    if all(with_gt):
        gt_boxes, gt_labels, gt_valid = pad_targets([s.gt_boxes for s in samples], [s.gt_labels for s in samples])
    elif any(with_gt):
        raise DataError(None, "cannot batch labelled and unlabelled frames")

    return Batch(points=points, point_batch=point_batch, point_features=tuple(point_features), radar_aug=radar_aug,
                 meta=[s.meta for s in samples], images=images, T_image_radar=T_ir, img_aug=img_aug,
                 gt_boxes=gt_boxes, gt_labels=gt_labels, gt_valid=gt_valid)
