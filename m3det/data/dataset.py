"""What the KITTI-layout readers (VoD, TJ4DRadSet) share: the file index, splits, clips and frame assembly.

A subclass names its folders and its listed clips; this class turns one frame's files into a
:class:`~m3det.structures.Frame` and the listed clips into unbroken segments
(:func:`~m3det.data.sequences.cut_clip`). Frames in no listed clip get a singleton clip named by their id.
"""

from __future__ import annotations

import os
from abc import ABC, abstractmethod
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from m3det.config import Config, DataConfig
from m3det.data.calib import read_calib
from m3det.data.labels import Field2, KittiLabels, field2_values, read_labels, to_boxes3d
from m3det.data.sensors import points_in_file, read_image_size, read_image_with_size, read_points
from m3det.data.sequences import Clip, cut_clip, sort_clips
from m3det.data.sidecar import Sidecar, find_sidecar
from m3det.errors import ConfigError, DataError
from m3det.structures import Boxes3D, Calibration, Frame

__all__ = ["KittiLayoutDataset", "resolve_data_config", "require_root"]

PARTS = ("training", "testing")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


def resolve_data_config(config: DataConfig | Config | None, kind: str, default: DataConfig) -> DataConfig:
    """The data section to read with: ``default`` for None, ``config.data`` for a full Config."""
    if config is None:
        return default
    data = config.data if isinstance(config, Config) else config
    if data.dataset != kind:
        raise ConfigError(f"data.dataset: {data.dataset!r}, but this is the {kind} reader")
    return data


def require_root(root: Path) -> None:
    """A DataError unless ``root`` is a folder: it does not exist, or it is a file."""
    if not root.is_dir():
        raise DataError(root, "dataset root is not a folder" if root.exists() else "dataset root does not exist")


def scan_folders(folders: Sequence[Path], suffixes: Sequence[str]) -> dict[str, Path]:
    """``{stem: path}`` of the files with one of ``suffixes`` in ``folders``; earlier folders win."""
    out: dict[str, Path] = {}
    for folder in folders:
        if not folder.is_dir():
            continue
        with os.scandir(folder) as it:
            for entry in it:
                stem, ext = os.path.splitext(entry.name)
                if ext.lower() in suffixes and entry.is_file() and stem not in out:
                    out[stem] = Path(entry.path)
    return out


class KittiLayoutDataset(ABC):
    """Base of the dataset readers. Subclasses set the attributes below in ``__init__`` and call
    :meth:`_index`.

    Attributes:
        root: the dataset root.
        config: the data config used (point feature names, frame period, clip-cut thresholds).
        load_images: decode images in :meth:`read` (False: only their size is read).
        image_min_size: ``(width, height)`` a decoded image must keep at least; a JPEG may be decoded
            smaller than its file (:func:`~m3det.data.sensors.read_image`). ``Calibration.image_size`` stays
            the file's size, which P2 refers to. None: full size.
        sidecar: the root's ``clips.json`` when present (overrides the built-in clips).
        label_field2: how the second label field is read (``moving`` / ``track_id`` / ``truncated``).
        label_boxes_clipped: whether the dataset's label 2D boxes are clipped to the image.
    """

    kind: str = ""
    label_boxes_clipped: bool = True

    root: Path
    config: DataConfig
    load_images: bool
    image_min_size: tuple[int, int] | None = None
    sidecar: Sidecar | None
    label_field2: Field2

    def _setup(self, root: str | Path, config: DataConfig, load_images: bool) -> None:
        self.root = Path(root)
        require_root(self.root)
        self.config = config
        self.load_images = load_images
        self.sidecar = find_sidecar(self.root)
        if self.sidecar is not None and self.sidecar.dataset != self.kind:
            raise DataError(self.sidecar.path, f"dataset: {self.sidecar.dataset!r}, but the root is read as {self.kind}")
        self._clips: list[Clip] | None = None
        self._clip_of: dict[str, Clip] = {}
        self._sidecar_times = {f: t for c in (self.sidecar.clips if self.sidecar else ())
                               for f, t in zip(c.frame_ids, c.times)}

    def _index(self, folders: dict[str, list[Path]]) -> None:
        """Index ``velodyne``, ``calib``, ``image_2``, ``label_2`` (and subclass extras) by frame id."""
        suffixes = {"velodyne": (".bin",), "calib": (".txt",), "image_2": IMAGE_SUFFIXES,
                    "label_2": (".txt",), "pose": (".json",)}
        self._files = {sub: scan_folders(dirs, suffixes[sub]) for sub, dirs in folders.items()}
        self._folders = [d for dirs in folders.values() for d in dirs]
        if not self._files["velodyne"]:
            raise DataError(folders["velodyne"][0], "no radar .bin files (expected velodyne/<id>.bin)")
        for fid, path in self._files["velodyne"].items():
            if not fid.isdigit():
                raise DataError(path, "file name is not a frame id (digits expected)")
        self._ids = sorted(self._files["velodyne"], key=lambda f: (int(f), f))

    # ------------------------------------------------------------------------------------- subclass hooks
    @abstractmethod
    def _listed_clips(self) -> list[Clip]:
        """The dataset's clip list before cutting (sidecar or built-in)."""

    @abstractmethod
    def _imagesets_folders(self) -> list[Path]:
        """Folders that may hold ``ImageSets/<split>.txt``, in lookup order."""

    def _breaks_between(self, prev_id: str, frame_id: str, dt: float) -> bool:
        """True where consecutive frames on disk must not share a segment (default: never)."""
        return False

    def _pose(self, frame_id: str, calib: Calibration) -> np.ndarray | None:
        """``[4, 4]`` T_world_radar of a frame, or None (default: the dataset has no poses)."""
        return None

    # ---------------------------------------------------------------------------------------- frame ids
    @property
    def frame_period_s(self) -> float:
        return self.sidecar.frame_period_s if self.sidecar else self.config.frame_period_s

    @property
    def point_features(self) -> tuple[str, ...]:
        return tuple(self.config.point_features)

    def frame_ids(self, split: str | None = None, *, non_empty: bool = False) -> list[str]:
        """All frame ids on disk (sorted), or those listed in ``ImageSets/<split>.txt`` in file order.

        ``non_empty``: the split is to be run over, so a split file that lists no frame is an error.

        Raises:
            DataError: the split file does not exist or cannot be read, names a frame that is not on disk, or
                (``non_empty``) lists no frame.
        """
        if split is None:
            return list(self._ids)
        candidates = [d / f"{split}.txt" for d in self._imagesets_folders()]
        path = next((p for p in candidates if p.is_file()), None)
        if path is None:
            raise DataError(candidates[0], f"split {split!r} not found (no ImageSets/{split}.txt)")
        try:
            text = path.read_text()
        except (OSError, UnicodeDecodeError) as exc:
            raise DataError(path, f"cannot read split file ({getattr(exc, 'strerror', None) or exc})") from None
        ids: list[str] = []
        for lineno, raw in enumerate(text.splitlines(), start=1):
            fid = raw.strip()
            if not fid:
                continue
            if fid not in self._files["velodyne"]:
                raise DataError(path, f"split {split!r} lists frame {fid}, which is not in the dataset", line=lineno)
            ids.append(fid)
        if non_empty and not ids:
            raise DataError(path, f"split {split!r} lists no frames")
        return ids

    def source_folders(self) -> list[Path]:
        """Every folder the reader looks in for frame files and splits: no output may go there."""
        return [*self._folders, *self._imagesets_folders()]

    def __len__(self) -> int:
        return len(self._ids)

    def __contains__(self, frame_id: object) -> bool:
        return frame_id in self._files["velodyne"]

    def __iter__(self) -> Iterator[Frame]:
        for fid in self._ids:
            yield self.read(fid)

    def _require(self, frame_id: str) -> str:
        fid = str(frame_id)
        if fid not in self._files["velodyne"]:
            raise DataError(self.root, f"frame {fid} is not in the dataset (no velodyne/{fid}.bin)")
        return fid

    def time_of(self, frame_id: str) -> float:
        """Seconds: the sidecar timestamp, else the frame id x the frame period."""
        t = self._sidecar_times.get(frame_id)
        return t if t is not None else int(frame_id) * self.frame_period_s

    # -------------------------------------------------------------------------------------------- clips
    def clips(self) -> list[Clip]:
        """The unbroken segments of the listed clips plus singleton clips, in temporal order (cached)."""
        if self._clips is None:
            on_disk = self._files["velodyne"]
            out: list[Clip] = []
            for listed in self._listed_clips():
                out += cut_clip(listed, on_disk, self.config.max_gap_s, self._breaks_between)
            covered = {f for c in out for f in c.frame_ids}
            out += [Clip(name=f, frame_ids=[f], times=[self.time_of(f)]) for f in self._ids if f not in covered]
            self._clips = sort_clips(out)
            self._clip_of = {f: c for c in self._clips for f in c.frame_ids}
        return list(self._clips)

    def clip_of(self, frame_id: str) -> Clip:
        self.clips()
        return self._clip_of[self._require(frame_id)]

    # --------------------------------------------------------------------------------------------- read
    def num_points(self, frame_id: str) -> int:
        """Point count of a frame from its file size (no read)."""
        return points_in_file(self._files["velodyne"][self._require(frame_id)], len(self.point_features))

    def label_file(self, frame_id: str) -> Path | None:
        """The frame's label file, or None when it has none."""
        return self._files["label_2"].get(self._require(frame_id))

    def raw_labels(self, frame_id: str, check_field2: bool = True) -> KittiLabels | None:
        """The frame's parsed label file (camera frame), or None when it has none; field 2 checked as
        ``label_field2`` reads it, as :meth:`read` does (``check_field2`` False: a summary that only counts
        classes, which must also show a dataset whose field 2 the config reads wrongly).

        Raises:
            DataError: the label file is malformed (naming it, the line and the field).
        """
        path = self.label_file(frame_id)
        if path is None:
            return None
        labels = read_labels(path)
        if check_field2:
            field2_values(labels, self.label_field2, path)
        return labels

    def read_calib(self, frame_id: str, image_size: tuple[int, int] | None = None) -> Calibration:
        fid = self._require(frame_id)
        path = self._files["calib"].get(fid)
        if path is None:
            raise DataError(self._files["velodyne"][fid], f"frame {fid} has no calib/{fid}.txt")
        return read_calib(path, image_size)

    def read(self, frame_id: str, labels: bool = True) -> Frame:
        """One frame: points, image (or its size only), calibration, pose, radar-frame labels, clip, time.
        ``labels`` False: the label file is not read (prediction: a malformed one cannot stop it)."""
        fid = self._require(frame_id)
        points = read_points(self._files["velodyne"][fid], self.point_features)
        image_path = self._files["image_2"].get(fid)
        image, size = None, None
        if image_path is not None and self.load_images:
            image, size = read_image_with_size(image_path, self.image_min_size)
        elif image_path is not None:
            size = read_image_size(image_path)
        calib = self.read_calib(fid, size)
        boxes, extras = self.read_frame_labels(fid, calib) if labels else (None, {})
        clip = self.clip_of(fid)
        extras["split"] = clip.split
        return Frame(frame_id=fid, clip=clip.name, index=int(fid), time=self.time_of(fid), points=points,
                     point_features=self.point_features, calib=calib, image=image, image_path=image_path,
                     pose=self._pose(fid, calib), labels=boxes, lighting=clip.lighting, extras=extras)

    def read_frame_labels(self, frame_id: str, calib: Calibration) -> tuple[Boxes3D | None, dict]:
        """A frame's labels in the radar frame (None without a label file) and the extras they carry
        (``truncated`` where field 2 is truncation).

        Raises:
            DataError: the label file is malformed (naming it, the line and the field).
        """
        extras: dict = {}
        label_path = self.label_file(frame_id)
        if label_path is None:
            return None, extras
        raw = read_labels(label_path)
        boxes = to_boxes3d(raw, calib.T_camera_radar, self.label_field2, label_path)
        if self.label_field2 == "truncated":
            extras["truncated"] = raw.field2
        return boxes, extras
