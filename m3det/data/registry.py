"""Pick the dataset reader for a root: ``open_dataset(root, cfg)``."""

from __future__ import annotations

import math
import os
from pathlib import Path

from m3det.config import Config, DataConfig
from m3det.data.dataset import PARTS, KittiLayoutDataset, require_root
from m3det.data.sidecar import SIDECAR_NAME, read_sidecar
from m3det.data.tj4d import TJ4DDataset
from m3det.data.vod import RADAR_FOLDER_SPELLINGS, VoDDataset
from m3det.errors import DataError

__all__ = ["open_dataset", "detect_dataset", "READERS"]

READERS: dict[str, type[KittiLayoutDataset]] = {"vod": VoDDataset, "tj4d": TJ4DDataset}
_VOD_FOLDERS = ("radar", "lidar", *RADAR_FOLDER_SPELLINGS)
VOD_ID_DIGITS = 5
_IDS_LOOKED_AT = 32  # file names read to tell the id width (a folder of thousands need not be listed whole)


def detect_dataset(root: str | Path) -> str | None:
    """``vod`` / ``tj4d`` from the root's sidecar or layout; None when the layout does not tell.

    A sidecar's ``dataset`` decides; else VoD sensor folders (``radar/``, ``lidar/``, ...) mean VoD and
    ``training/velodyne`` means TJ4DRadSet, unless the root is a VoD sensor folder itself (:func:`_vod_sensor_folder`):
    that is VoD, whose reader then asks for the parent.

    Raises:
        DataError: the root does not exist or is not a folder; a malformed sidecar.
    """
    root = Path(root)
    require_root(root)  # a mistyped path is not an unknown layout
    if (root / SIDECAR_NAME).is_file():
        return read_sidecar(root / SIDECAR_NAME).dataset
    kitti = (root / "training" / "velodyne").is_dir()
    sensor_folder = kitti and _vod_sensor_folder(root)
    vod = sensor_folder or any((root / name).is_dir() for name in _VOD_FOLDERS)
    tj4d = kitti and not sensor_folder
    if vod != tj4d:
        return "vod" if vod else "tj4d"
    return None


def _vod_sensor_folder(root: Path) -> bool:
    """Whether a KITTI-style root (``training/velodyne``) is a VoD sensor folder such as ``radar/`` given in place of
    its parent: by its name, by per-frame pose files (TJ4DRadSet has none), or by its file names (VoD's frame ids
    have five digits, TJ4DRadSet's six: ``SSFFFF``). Not by the .bin sizes: a frame of N x 7 floats can also be a
    whole number of 8-float rows."""
    if root.name in _VOD_FOLDERS or any((root / part / "pose").is_dir() for part in PARTS):
        return True
    stems = []
    try:
        with os.scandir(root / "training" / "velodyne") as it:
            for entry in it:
                stem, ext = os.path.splitext(entry.name)
                if ext.lower() == ".bin":
                    stems.append(stem)
                    if len(stems) == _IDS_LOOKED_AT:
                        break
    except OSError:  # unreadable: the layout does not tell, the reader then names the folder
        return False
    return bool(stems) and all(len(s) == VOD_ID_DIGITS and s.isdigit() for s in stems)


def open_dataset(root: str | Path, cfg: DataConfig | Config | None = None, *, dataset: str | None = None,
                 load_images: bool = True) -> KittiLayoutDataset:
    """The reader for ``root``.

    The type is ``dataset`` when given, else detected from the layout (:func:`detect_dataset`), else
    ``cfg``'s ``data.dataset``.

    Raises:
        DataError: the root is missing or not a folder, or its type cannot be told and no config names it.
        ConfigError: ``cfg`` is for another dataset type than the root's.
    """
    root = Path(root)
    if dataset is not None:  # else detect_dataset says when the root is no folder, before any config check
        require_root(root)
    data = cfg.data if isinstance(cfg, Config) else cfg
    kind = dataset or detect_dataset(root) or (data.dataset if data is not None else None)
    if kind not in READERS:
        raise DataError(root, "cannot tell the dataset type from the layout (expected radar/ for VoD or "
                              "training/velodyne for TJ4DRadSet); name it with --dataset vod|tj4d")
    ds = READERS[kind](root, config=data, load_images=load_images)
    if isinstance(cfg, Config) and load_images:
        ds.image_min_size = decode_size(cfg)
    return ds


def decode_size(cfg: Config) -> tuple[int, int] | None:
    """The smallest ``(width, height)`` the pipeline can use without losing detail: ``data.image_size``
    times the largest training resize factor (None without a fixed input size: decode in full)."""
    if cfg.data.image_size is None:
        return None
    r = max(1.0, max(cfg.training.augment.image_resize_range))
    w, h = cfg.data.image_size
    return math.ceil(w * r), math.ceil(h * r)
