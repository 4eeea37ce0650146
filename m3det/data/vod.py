"""View-of-Delft reader (datasets notes §1).

``root`` holds ``radar/`` and possibly ``radar_3frames`` / ``radar_5frames`` (also spelled ``radar_3_scans`` /
``radar_5_scans``) and ``lidar/``, each with ``ImageSets/ training/ testing/``. Radar points come from the
chosen radar folder only; ``calib`` from it, else ``radar/`` (never ``lidar/``: its Tr_velo_to_cam is the
LiDAR's); ``image_2``, ``pose`` and ``label_2`` from it, else ``radar/``, else ``lidar/``. A frame is looked up
in ``training/`` first, then ``testing/``.

Clips: the official scene table (``vod_clips.json``), or the root's ``clips.json`` sidecar, cut where the
odometry jumps: a per-frame odom step over ``data.odom_jump_m``, or a change of ``T_map_odom`` over the same
distance (an odometry reset: 00549 vs 01047 inside delft_2, notes §1.4).
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import numpy as np

from m3det.config import Config, DataConfig
from m3det.data.dataset import PARTS, KittiLayoutDataset, resolve_data_config
from m3det.data.pose import CameraPoses, read_pose_file
from m3det.data.sequences import Clip
from m3det.errors import DataError
from m3det.geometry.transforms import invert_se3
from m3det.structures import Calibration, Frame

__all__ = ["VoDDataset", "official_clips", "VOD_POINT_FEATURES", "RADAR_FOLDER_SPELLINGS"]

VOD_POINT_FEATURES = ("x", "y", "z", "rcs", "v_r", "v_r_compensated", "time")
"""Column order of VoD radar .bin files (N x 7 float32)."""
RADAR_FOLDER_SPELLINGS = {"radar_3frames": "radar_3_scans", "radar_3_scans": "radar_3frames",
                          "radar_5frames": "radar_5_scans", "radar_5_scans": "radar_5frames"}
CLIP_TABLE = Path(__file__).with_name("vod_clips.json")


@lru_cache(maxsize=1)
def _clip_table() -> dict:
    return json.loads(CLIP_TABLE.read_text())


def official_clips(frame_period_s: float) -> list[Clip]:
    """The official VoD scenes (ids consecutive within a scene), times = id x ``frame_period_s``."""
    table = _clip_table()
    digits = table["id_digits"]
    out = []
    for row in table["clips"]:
        ids = range(row["first"], row["last"] + 1)
        out.append(Clip(name=row["name"], frame_ids=[f"{i:0{digits}d}" for i in ids],
                        times=[i * frame_period_s for i in ids], split=row["split"]))
    return out


class VoDDataset(KittiLayoutDataset):
    """Reads View-of-Delft frames as :class:`~m3det.structures.Frame` (radar frame, odom world frame).

    Args:
        root: the folder holding ``radar/`` (and possibly the other sensor folders).
        radar_folder: which radar folder to read points from; default ``config.radar_folder``.
        config: the data config (default: VoD's defaults); ``point_features`` names the 7 columns.
        load_images: decode the JPEG in :meth:`read`; False reads only its size.
    """

    kind = "vod"
    label_boxes_clipped = True

    def __init__(self, root: str | Path, radar_folder: str | None = None,
                 config: DataConfig | Config | None = None, load_images: bool = True):
        cfg = resolve_data_config(config, self.kind, DataConfig(dataset="vod"))
        self._setup(root, cfg, load_images)
        self.radar_dir = self._find_radar_folder(radar_folder or cfg.radar_folder)
        self.label_field2 = self.sidecar.label_field2 if self.sidecar else cfg.label_field2
        chain = self._unique([self.radar_dir, self.root / "radar", self.root / "lidar"])
        calib_chain = self._unique([self.radar_dir, self.root / "radar"])
        self._chain = chain
        self._index({
            "velodyne": [self.radar_dir / p / "velodyne" for p in PARTS],
            "calib": [d / p / "calib" for p in PARTS for d in calib_chain],
            "image_2": [d / p / "image_2" for p in PARTS for d in chain],
            "label_2": [d / p / "label_2" for p in PARTS for d in chain],
            "pose": [d / p / "pose" for p in PARTS for d in chain],
        })
        self._poses: dict[str, CameraPoses | None] = {}

    @staticmethod
    def _unique(dirs: list[Path]) -> list[Path]:
        out: list[Path] = []
        for d in dirs:
            if d not in out:
                out.append(d)
        return out

    def _find_radar_folder(self, name: str) -> Path:
        for cand in (name, RADAR_FOLDER_SPELLINGS.get(name)):
            if cand and (self.root / cand).is_dir():
                return self.root / cand
        if (self.root / "training" / "velodyne").is_dir():
            raise DataError(self.root, f"this looks like a radar folder itself; pass its parent (the folder holding {name}/)")
        alt = RADAR_FOLDER_SPELLINGS.get(name)
        also = f" or {alt}/" if alt else ""
        raise DataError(self.root, f"no {name}/{also} folder (expected a VoD root holding radar/)")

    def _imagesets_folders(self) -> list[Path]:
        return [d / "ImageSets" for d in self._chain]

    def _listed_clips(self) -> list[Clip]:
        if self.sidecar is not None:
            return self.sidecar.clips
        return official_clips(self.frame_period_s)

    def camera_poses(self, frame_id: str) -> CameraPoses | None:
        """The frame's camera poses (odom/map/UTM), or None when it has no pose file (cached)."""
        fid = self._require(frame_id)
        if fid not in self._poses:
            path = self._files["pose"].get(fid)
            self._poses[fid] = None if path is None else read_pose_file(path)
        return self._poses[fid]

    def read(self, frame_id: str, labels: bool = True) -> Frame:
        """As the base reader; a frame without a pose file records where it was looked for
        (``extras["pose_path"]``), so that a consumer that needs the pose can name the file."""
        frame = super().read(frame_id, labels)
        if frame.pose is None:
            velodyne = self._files["velodyne"][frame.frame_id]
            frame.extras["pose_path"] = velodyne.parent.parent / "pose" / f"{frame.frame_id}.json"
        return frame

    def _pose(self, frame_id: str, calib: Calibration) -> np.ndarray | None:
        poses = self.camera_poses(frame_id)
        return None if poses is None else poses.odom @ calib.T_camera_radar

    def _breaks_between(self, prev_id: str, frame_id: str, dt: float) -> bool:
        """Odometry guard between consecutive frames on disk (camera poses; the radar lever arm is fixed)."""
        a, b = self.camera_poses(prev_id), self.camera_poses(frame_id)
        if a is None or b is None:
            return False
        periods = max(1, round(dt / self.frame_period_s))
        step = np.linalg.norm(b.odom[:3, 3] - a.odom[:3, 3]) / periods
        if step > self.config.odom_jump_m:
            return True
        if a.map is not None and b.map is not None:
            map_odom_a = a.map @ invert_se3(a.odom)
            map_odom_b = b.map @ invert_se3(b.odom)
            return bool(np.linalg.norm(map_odom_b[:3, 3] - map_odom_a[:3, 3]) > self.config.odom_jump_m)
        return False
