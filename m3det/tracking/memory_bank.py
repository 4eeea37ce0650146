"""The streaming memory bank (M3Detection §III-A.2): a FIFO of the last n frames of stage-1 outputs and tracks.

Each frame keeps F_G, F_L, its radar points (stage 2's radar-aware encoder reads them; with frozen weights the
encoder's pillar map can be computed once per frame and kept instead, ``radar_map``), its detections P with
their ``I_BEV``, the tracker's :class:`~m3det.tracking.records.FrameTracks`, its pose and time. Pushing into a
full bank drops the oldest frame.

Frame ``k`` of a clip (0-based) takes ring slot ``k mod n``, and the assembled trajectories' ``history_slot``
points into ring buffers ``[1, n, C, H, W]``. A pushed frame's maps are held as given (the bank never writes to
them, and the caller must not either) and copied into their slot only when a ring buffer is read
(:meth:`MemoryBank.global_maps` and the like), once per frame: streaming, which keeps each frame's stage-2 step
features, reads only the newest frame's maps (:meth:`MemoryBank.newest_maps`) and copies nothing. The buffers are
allocated on the first read and reused; the bank never holds more than n frames of maps. The variable-size parts
(points, detections, records) of a dropped frame are released with it.

A clip boundary is an explicit :meth:`MemoryBank.reset`; a frame more than ``data.max_gap_s`` after the newest
one (the gap that also splits clips when a dataset is read), or earlier than it, resets the bank before it is
pushed. :meth:`MemoryBank.breaks_at` tells the streaming loop beforehand, so that it can reset the tracker too.

The bank is a :class:`~m3det.tracking.records.TrackHistory`: ``assemble_trajectories(bank, cfg.tracking, n)``.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
import torch

from m3det.structures import BaselineOutput, Batch, Detections, HistoryRadar
from m3det.tracking.records import FrameTracks

__all__ = ["BankFrame", "MemoryBank"]


@dataclass
class BankFrame:
    """One frame (one sample, no batch dimension) as pushed into the bank. Tensors share one device.

    Attributes:
        tracks: the tracker's record of the frame; its ``time`` is the frame's time.
        global_bev: ``[C, H, W]`` F_G.
        local_bev: ``[C_l, 2H, 2W]`` F_L.
        points: ``[P, F]`` float32 radar points as the pipeline gives them (columns ``point_features``).
        point_features: names of the F columns.
        detections: the frame's detections P (``bev_index`` is ``I_BEV``; ``batch_index`` 0).
        pose: ``[4, 4]`` T_world_sensor, or None.
        radar_map: ``[C_r, H, W]`` stage 2's radar-aware pillar map of the frame (frozen weights), or None.
    """

    tracks: FrameTracks
    global_bev: torch.Tensor
    local_bev: torch.Tensor
    points: torch.Tensor
    point_features: tuple[str, ...]
    detections: Detections
    pose: np.ndarray | None = None
    radar_map: torch.Tensor | None = None

    @property
    def time(self) -> float:
        return self.tracks.time

    @classmethod
    def from_batch(cls, batch: Batch, output: BaselineOutput, tracks: FrameTracks, sample: int = 0,
                   radar_map: torch.Tensor | None = None) -> "BankFrame":
        """Sample ``sample`` of a stage-1 batch and its output, with the tracker's record of that frame."""
        meta = batch.meta[sample]
        if meta.time != tracks.time:
            raise ValueError(f"tracks are of the frame at {tracks.time} s, the sample is at {meta.time} s")
        if output.detections is None:
            raise ValueError("the memory bank needs the frame's decoded detections (BaselineOutput.detections)")
        dets = output.detections.for_sample(sample)
        dets = Detections(dets.boxes, dets.scores, dets.labels, dets.bev_index, torch.zeros_like(dets.batch_index))
        return cls(tracks=tracks, global_bev=output.global_bev[sample], local_bev=output.local_bev[sample],
                   points=batch.points[batch.point_batch == sample], point_features=tuple(batch.point_features),
                   detections=dets, pose=meta.pose, radar_map=radar_map)


def _fits(buf: torch.Tensor, value: torch.Tensor) -> bool:
    """Whether a ``[C, H, W]`` map goes into the ring buffer ``[1, n, C, H, W]`` as it is."""
    return buf.shape[2:] == value.shape and buf.dtype == value.dtype and buf.device == value.device


@dataclass
class _Entry:
    """What the bank keeps of a frame: its maps until they are copied into the ring buffers at ``slot``
    (``pending``), and the rest."""

    slot: int
    tracks: FrameTracks
    points: torch.Tensor
    detections: Detections
    pose: np.ndarray | None
    has_radar_map: bool
    pending: dict[str, torch.Tensor]
    """The frame's maps by kind (``global``, ``local``, ``radar``) not yet copied into their ring slot."""
    step_ids: np.ndarray | None = None
    """``[R_k]`` int64 ascending track ids of the kept stage-2 step features (:meth:`MemoryBank.keep_steps`)."""
    steps: torch.Tensor | None = None
    """``[R_k, C_s]`` their features."""


class MemoryBank:
    """FIFO of the last ``capacity`` frames of one stream.

    Args:
        capacity: n, the frames held (``model.stage2.num_frames``: the current frame and n - 1 before it).
        max_gap_s: a frame more than this after the newest starts a new clip (``data.max_gap_s``).
    """

    def __init__(self, capacity: int, max_gap_s: float):
        if capacity < 1:
            raise ValueError(f"memory bank capacity must be >= 1, got {capacity}")
        if not max_gap_s > 0:
            raise ValueError(f"max_gap_s must be > 0, got {max_gap_s}")
        self.capacity = int(capacity)
        self.max_gap_s = float(max_gap_s)
        self._maps: dict[str, torch.Tensor | None] = {"global": None, "local": None, "radar": None}
        self._specs: dict[str, tuple] = {}  # (shape, dtype, device) of the held frames' maps, by kind
        self._point_features: tuple[str, ...] | None = None
        self.reset()

    @classmethod
    def from_config(cls, cfg) -> "MemoryBank":
        """For a :class:`~m3det.config.Config`: n = ``model.stage2.num_frames``, gap = ``data.max_gap_s``."""
        return cls(cfg.model.stage2.num_frames, cfg.data.max_gap_s)

    # ------------------------------------------------------------------------------------------- updates
    def reset(self) -> None:
        """Start a new clip: every frame is dropped (the ring buffers are kept for reuse and overwritten)."""
        self._entries: deque[_Entry] = deque(maxlen=self.capacity)

    def breaks_at(self, time: float) -> bool:
        """Whether a frame at ``time`` starts a new clip: more than ``max_gap_s`` after the newest frame, or
        before it. False for an empty bank."""
        if not self._entries:
            return False
        dt = float(time) - self._entries[-1].tracks.time
        return dt > self.max_gap_s or dt < 0

    def push(self, frame: BankFrame) -> bool:
        """Add the newest frame, dropping the oldest when full.

        Returns:
            True when the bank was reset first (:meth:`breaks_at`).
        """
        if not isinstance(frame.tracks, FrameTracks):
            raise TypeError(f"BankFrame.tracks must be FrameTracks, not {type(frame.tracks).__name__}")
        restarted = self.breaks_at(frame.time)
        if restarted:
            self.reset()
        self._check(frame)
        slot = (self._entries[-1].slot + 1) % self.capacity if self._entries else 0
        pending = {"global": frame.global_bev.detach(), "local": frame.local_bev.detach()}
        if frame.radar_map is not None:
            pending["radar"] = frame.radar_map.detach()
        self._specs.update({k: (tuple(v.shape), v.dtype, v.device) for k, v in pending.items()})
        d = frame.detections
        dets = Detections(d.boxes.detach(), d.scores.detach(), d.labels.detach(), d.bev_index.detach(),
                          d.batch_index.detach())
        pose = None if frame.pose is None else np.asarray(frame.pose, dtype=np.float64).reshape(4, 4).copy()
        self._point_features = tuple(frame.point_features)
        # a full deque drops its oldest entry, whose slot is the one just overwritten
        self._entries.append(_Entry(slot, frame.tracks, frame.points.detach(), dets, pose,
                                    frame.radar_map is not None, pending))
        return restarted

    def keep_steps(self, track_ids: torch.Tensor, features: torch.Tensor) -> None:
        """Keep stage 2's per-step features of the newest frame: ``[R]`` track ids (its trajectories) and
        ``[R, C_s]`` their current step's features. A step depends on its own frame alone and the weights are
        frozen while streaming, so later frames read it back (:meth:`steps_of`) instead of computing it again."""
        self._need_frames()
        ids = track_ids.detach().cpu().numpy().astype(np.int64)
        if features.dim() != 2 or len(features) != len(ids):
            raise ValueError(f"step features must be [R, C] for {len(ids)} track ids, got {list(features.shape)}")
        order = np.argsort(ids, kind="stable")
        if len(ids) > 1 and not (np.diff(ids[order]) > 0).all():
            raise ValueError("step features name a track twice")
        entry = self._entries[-1]
        entry.step_ids, entry.steps = ids[order], features.detach()[torch.as_tensor(order, device=features.device)]

    def steps_of(self, track_ids: torch.Tensor, valid: torch.Tensor) -> torch.Tensor | None:
        """The kept step features of trajectories assembled over this bank: ``[R, n, C_s]`` for ``[R]`` track ids
        and their ``[R, n]`` valid steps (step ``n - 1`` the newest frame, right-aligned as assembly does), zero
        at invalid steps; None when a frame the steps cover kept none.

        Raises:
            ValueError: if a valid step's track has no kept feature in its frame (its features were kept for
                other trajectories than the ones assembled now).
        """
        self._need_frames()
        R, n = valid.shape
        entries = list(self._entries)[max(0, len(self._entries) - n):]
        if any(e.steps is None for e in entries):
            return None
        ids = track_ids.detach().cpu().numpy().astype(np.int64)
        ok = valid.detach().cpu().numpy()
        table = torch.cat([e.steps for e in entries])
        table = torch.cat([table, table.new_zeros(1, table.shape[1])])  # the last row: zeros for invalid steps
        row = np.full((R, n), len(table) - 1, dtype=np.int64)
        start = 0
        for step, e in zip(range(n - len(entries), n), entries):
            pos = np.searchsorted(e.step_ids, ids).clip(max=max(len(e.step_ids) - 1, 0))
            found = (e.step_ids[pos] == ids) if len(e.step_ids) else np.zeros(R, dtype=bool)
            want = ok[:, step]
            if (want & ~found).any():
                raise ValueError(f"the frame at {e.tracks.time} s kept no step feature of track "
                                 f"{int(ids[want & ~found][0])}, a valid step of an assembled trajectory")
            row[want, step] = start + pos[want]
            start += len(e.step_ids)
        return table[torch.as_tensor(row, device=table.device)]

    def _check(self, frame: BankFrame) -> None:
        device = frame.global_bev.device
        tensors = {"local_bev": frame.local_bev, "points": frame.points, "detections.boxes": frame.detections.boxes}
        if frame.radar_map is not None:
            tensors["radar_map"] = frame.radar_map
        for name, t in tensors.items():
            if t.device != device:
                raise ValueError(f"BankFrame.{name} is on {t.device}, F_G on {device}")
        if frame.global_bev.dim() != 3 or frame.local_bev.dim() != 3:
            raise ValueError(f"BankFrame maps must be [C, H, W] (one sample), got F_G {list(frame.global_bev.shape)} "
                             f"and F_L {list(frame.local_bev.shape)}")
        if not self._entries:
            return
        if tuple(frame.point_features) != self._point_features:
            raise ValueError(f"frame's point features {tuple(frame.point_features)} differ from the bank's "
                             f"{self._point_features}")
        # checked before anything is kept: a refused frame leaves the held ones intact
        for kind, value in (("global", frame.global_bev), ("local", frame.local_bev), ("radar", frame.radar_map)):
            spec = self._specs.get(kind)
            if value is not None and spec is not None and (tuple(value.shape), value.dtype, value.device) != spec:
                raise ValueError(f"{kind} map {value.dtype} {list(value.shape)} on {value.device} differs from the "
                                 f"bank's {spec[1]} {list(spec[0])} on {spec[2]}; reset() first")

    def _write(self, kind: str, slot: int, value: torch.Tensor) -> None:
        """Copy one frame's ``[C, H, W]`` map into ring buffer ``kind`` at ``slot``, allocating it if needed."""
        buf = self._maps[kind]
        if buf is None or not _fits(buf, value):  # only when no held frame uses it (checked in _check)
            # a normal tensor even under inference_mode, so that later in-place writes work in either mode
            with torch.inference_mode(False):
                buf = torch.zeros((1, self.capacity, *value.shape), dtype=value.dtype, device=value.device)
            self._maps[kind] = buf
        with torch.no_grad():
            buf[0, slot].copy_(value)

    def _ring(self, kind: str) -> torch.Tensor:
        """Ring buffer ``kind`` with every held frame's map in its slot (the ones not copied yet are copied now)."""
        for e in self._entries:
            value = e.pending.pop(kind, None)
            if value is not None:
                self._write(kind, e.slot, value)
        return self._maps[kind]

    # ------------------------------------------------------------------------------------- TrackHistory
    def __len__(self) -> int:
        return len(self._entries)

    @property
    def records(self) -> tuple[FrameTracks, ...]:
        """The frames' tracker records, oldest to current."""
        return tuple(e.tracks for e in self._entries)

    @property
    def slots(self) -> tuple[int, ...]:
        """The ring slot of each frame, oldest to current."""
        return tuple(e.slot for e in self._entries)

    @property
    def device(self) -> torch.device:
        """Device of the maps: that of the last frame pushed (also after a reset, until the next push); CPU before
        any."""
        spec = self._specs.get("global")
        return torch.device("cpu") if spec is None else spec[2]

    # ------------------------------------------------------------------------------------------- reading
    @property
    def times(self) -> tuple[float, ...]:
        return tuple(e.tracks.time for e in self._entries)

    @property
    def poses(self) -> tuple[np.ndarray | None, ...]:
        return tuple(e.pose for e in self._entries)

    @property
    def detections(self) -> tuple[Detections, ...]:
        return tuple(e.detections for e in self._entries)

    @property
    def points(self) -> tuple[torch.Tensor, ...]:
        """Each frame's ``[P_k, F]`` radar points, oldest to current."""
        return tuple(e.points for e in self._entries)

    def _need_frames(self) -> None:
        if not self._entries:
            raise ValueError("the memory bank holds no frame (push the current frame first)")

    def global_maps(self) -> torch.Tensor:
        """``[1, n, C, H, W]`` F_G ring buffer (slots in :attr:`slots`); read-only, valid until the next push."""
        self._need_frames()
        return self._ring("global")

    def local_maps(self) -> torch.Tensor:
        """``[1, n, C_l, 2H, 2W]`` F_L ring buffer, as :meth:`global_maps`."""
        self._need_frames()
        return self._ring("local")

    def radar_maps(self) -> torch.Tensor | None:
        """``[1, n, C_r, H, W]`` kept radar-aware pillar maps, or None unless every held frame has one."""
        self._need_frames()
        if not all(e.has_radar_map for e in self._entries):
            return None
        return self._ring("radar")

    def newest_maps(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """The newest frame's F_G, F_L and radar-aware pillar map (None if it has none) as one-slot histories
        ``[1, 1, C, H, W]``: what trajectories read at their current step once ``history_slot`` is 0 there. Views,
        no copy; read-only, valid until the next push."""
        self._need_frames()
        e = self._entries[-1]

        def newest(kind: str) -> torch.Tensor:
            value = e.pending.get(kind)
            return value[None, None] if value is not None else self._maps[kind][:, e.slot:e.slot + 1]

        return newest("global"), newest("local"), newest("radar") if e.has_radar_map else None

    def history_radar(self) -> HistoryRadar:
        """The held frames' radar points for stage 2's radar-aware encoder (``point_frame`` = the frame's slot)."""
        self._need_frames()
        points = torch.cat([e.points for e in self._entries])
        frame = torch.cat([torch.full((len(e.points),), e.slot, dtype=torch.int64, device=e.points.device)
                           for e in self._entries])
        return HistoryRadar(points=points, point_frame=frame, batch_size=1, num_slots=self.capacity,
                            point_features=self._point_features)
