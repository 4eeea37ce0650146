"""``m3det bench misses``: which objects a detector misses now but found in the frames just before (what a
multi-frame second stage can hope to recover), and which of them other detection sets recover.

Per ground-truth object and frame (object-frame) of a split, within ``evaluation.misses_max_range`` metres of the
camera: the object is *found* by a detection set when a detection of its class scoring at least
``--score`` has its BEV centre (camera x, z) within ``evaluation.misses_match_distance`` metres of the object's. A
*miss* of the base set is *recoverable* when the base set found the same object (same track id) in one of the
``--window`` previous frames of the same clip (default: ``model.stage2.num_frames - 1``, what the memory bank
holds). For every other detection set (e.g. stage 2 and its controls on the same frames) the table counts the
recoverable misses it finds (*recovered*), the other misses it finds, and the base set's finds it loses.

The same object is followed through the frames by its track id, so the labels' second field must be one
(``data.label_field2: track_id``, the synthetic data's layout; VoD and TJ4DRadSet labels hold a moving flag there).
A centre-distance rule rather than the protocol's IoU: this counts where objects are seen at all, not AP.

With ``--tracks`` the tracker (the config's ``tracking`` section) also runs over the base set, and the command
reports what a trajectory-level head could do with the tracks that coast through a frame (carried on their Kalman
prediction, no detection matched): how many of the base set's misses such a track holds (its centre within
``evaluation.misses_track_distance`` of the object), and, by the track's matched-frame count and mean matched
score, how many coasting track-frames lie on a labelled object at all (their precision). ``--set
tracking.max_age=N`` looks further than the preset's coasting limit. The tracker reads every box of the base files
(its own ``tracking.score_threshold`` and births apply, not ``--score``); only coasting tracks inside the F_G grid and
within ``evaluation.misses_max_range`` count, as the objects do.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from m3det.data.labels import KittiLabels
from m3det.errors import ConfigError

__all__ = ["ObjectFrame", "object_frames", "found", "MissCounts", "count_misses", "format_misses", "CoastingTrack",
           "coasting_tracks", "CoastingRow", "CoastingCounts", "count_coasting", "format_coasting"]

HELP = ("objects a detector misses now but found in the previous frames (what a multi-frame stage can recover), "
        "and which other detection sets recover them")


@dataclass(frozen=True)
class ObjectFrame:
    """One labelled object in one frame: its clip position, class, track id and BEV centre (camera x, z)."""

    clip: str
    index: int
    """The frame's position in its clip's stream (consecutive frames differ by 1)."""
    frame_id: str
    name: str
    track_id: int
    x: float
    z: float

    @property
    def range(self) -> float:
        return math.hypot(self.x, self.z)


def object_frames(clips: Sequence[tuple[str, Sequence[str]]], labels: Mapping[str, KittiLabels],
                  classes: Sequence[str], max_range: float) -> list[ObjectFrame]:
    """The object-frames of ``clips`` (``[(clip, frame ids in time order)]``) of the wanted classes in range."""
    out = []
    wanted = set(classes)
    for clip, fids in clips:
        for i, fid in enumerate(fids):
            lab = labels.get(fid)
            if lab is None:
                continue
            for k in range(len(lab)):
                o = ObjectFrame(clip, i, fid, str(lab.names[k]), int(lab.field2[k]), float(lab.loc[k, 0]),
                                float(lab.loc[k, 2]))
                if o.name in wanted and o.range <= max_range:
                    out.append(o)
    return out


def found(objects: Sequence[ObjectFrame], detections: Mapping[str, KittiLabels], score: float,
          distance: float) -> np.ndarray:
    """``[N]`` bool: a detection of the object's class scoring ``>= score`` lies within ``distance`` of it (BEV)."""
    out = np.zeros(len(objects), dtype=bool)
    for i, o in enumerate(objects):
        det = detections.get(o.frame_id)
        if det is None or len(det) == 0:
            continue
        ok = (det.names == o.name) & (det.score >= score)
        if ok.any():
            d = np.hypot(det.loc[ok, 0] - o.x, det.loc[ok, 2] - o.z)
            out[i] = bool((d <= distance).any())
    return out


@dataclass
class MissCounts:
    """Counts per group (a class, a distance band, ``all``): object-frames, base misses, recoverable misses, and
    per other detection set ``[recovered, other misses found, base finds lost]``."""

    objects: dict[str, int] = field(default_factory=dict)
    missed: dict[str, int] = field(default_factory=dict)
    recoverable: dict[str, int] = field(default_factory=dict)
    others: dict[str, dict[str, list[int]]] = field(default_factory=dict)

    def as_dict(self) -> dict:
        return asdict(self)


def _groups(o: ObjectFrame, bands: Sequence[float]) -> list[str]:
    out = [o.name, "all"]
    for lo, hi in zip(bands[:-1], bands[1:]):
        if lo <= o.range < hi:
            out.append(f"{lo:g}-{hi:g} m")
    return out


def count_misses(objects: Sequence[ObjectFrame], base: np.ndarray, others: Mapping[str, np.ndarray], window: int,
                 bands: Sequence[float]) -> MissCounts:
    """Tally :class:`MissCounts` from the ``found`` flags of the base set and of each other set."""
    seen = {(o.clip, o.track_id, o.index) for o, f in zip(objects, base) if f}
    counts = MissCounts(others={name: {} for name in others})
    for i, o in enumerate(objects):
        recoverable = not base[i] and any((o.clip, o.track_id, o.index - j) in seen for j in range(1, window + 1))
        for g in _groups(o, bands):
            counts.objects[g] = counts.objects.get(g, 0) + 1
            counts.missed[g] = counts.missed.get(g, 0) + int(not base[i])
            counts.recoverable[g] = counts.recoverable.get(g, 0) + int(recoverable)
            for name, flags in others.items():
                row = counts.others[name].setdefault(g, [0, 0, 0])
                row[0] += int(recoverable and flags[i])
                row[1] += int(not base[i] and not recoverable and flags[i])
                row[2] += int(base[i] and not flags[i])
    return counts


def format_misses(c: MissCounts, groups: Sequence[str]) -> str:
    """A markdown table: one row per group, the base set's misses and each other set's recoveries."""
    head = "| group | object-frames | base misses | recoverable |"
    for name in c.others:
        head += f" {name}: recovered / other misses found / finds lost |"
    rows = [head, "|" + "---|" * (head.count("|") - 1)]
    for g in groups:
        n = c.objects.get(g, 0)
        if not n:
            continue
        r = c.recoverable[g]
        line = f"| {g} | {n} | {c.missed[g] / n:.1%} | {r / n:.1%} ({r}) |"
        for name in c.others:
            rec, other, lost = c.others[name][g]
            line += f" {rec} / {other} / {lost} |"
        rows.append(line)
    return "\n".join(rows)


# ---------------------------------------------------------------------------------------- coasting tracks
@dataclass(frozen=True)
class CoastingTrack:
    """A track carried through a frame without a matched detection: its Kalman prediction's BEV centre (camera x,
    z), class, frames since its last match, matched frames so far and mean matched-detection score."""

    frame_id: str
    name: str
    x: float
    z: float
    misses: int
    hits: int
    mean_score: float


def coasting_tracks(frames, camera_from_radar: Mapping[str, np.ndarray], classes: Sequence[str], max_range: float
                    ) -> list[CoastingTrack]:
    """The coasting tracks of the tracker's output ``frames`` (:func:`m3det.tracking.offline.run_tracker`) that
    could lie on a counted object: centre inside the F_G grid and within ``max_range`` of the camera (the
    object-frames' own range cut).

    Args:
        camera_from_radar: ``{frame_id: T_camera_radar [4, 4]}``, to put each track's centre in the camera frame
            the labels use.
        classes: the class names of the tracker's label ids.
    """
    from m3det.geometry.boxes import radar_to_camera_boxes

    out = []
    for ft in frames:
        o = ft.output
        rows = np.flatnonzero(~o.matched & o.bev_in_grid)
        if not len(rows):
            continue
        loc, _, _ = radar_to_camera_boxes(o.boxes_ego[rows], camera_from_radar[ft.frame_id])
        for k, r in enumerate(rows):
            if math.hypot(loc[k, 0], loc[k, 2]) <= max_range:
                out.append(CoastingTrack(ft.frame_id, str(classes[int(o.labels[r])]), float(loc[k, 0]),
                                         float(loc[k, 2]), int(o.misses[r]), int(o.hits[r]), float(o.track_scores[r])))
    return out


@dataclass(frozen=True)
class CoastingRow:
    """The coasting track-frames with at least ``min_hits`` matched frames and a mean score of at least
    ``min_score``: how many, how many lie on a labelled object of their class, how many base misses they hold."""

    min_hits: int
    min_score: float
    tracks: int
    on_objects: int
    misses_held: int

    @property
    def precision(self) -> float:
        return self.on_objects / self.tracks if self.tracks else float("nan")


@dataclass
class CoastingCounts:
    """The base set's misses, those a coasting track holds (in all, and by the track's frames since its last
    match), and one :class:`CoastingRow` per (matched frames, mean score) threshold pair."""

    missed: int
    held: int
    held_by_misses: dict[int, int]
    rows: list[CoastingRow]

    def as_dict(self) -> dict:
        return {"missed": self.missed, "held": self.held, "held_by_misses": self.held_by_misses,
                "rows": [{**asdict(r), "precision": r.precision} for r in self.rows]}


def count_coasting(objects: Sequence[ObjectFrame], base: np.ndarray, tracks: Sequence[CoastingTrack],
                   distance: float, min_hits: Sequence[int], min_scores: Sequence[float]) -> CoastingCounts:
    """Tally :class:`CoastingCounts`: a track is on an object when an object-frame of its frame and class lies within
    ``distance`` (BEV); it holds every such object the base set misses (an object held by two tracks counts once)."""
    by_frame: dict[str, list[int]] = {}
    for i, o in enumerate(objects):
        by_frame.setdefault(o.frame_id, []).append(i)
    near = []  # per track: the object-frames it lies on
    for t in tracks:
        near.append([i for i in by_frame.get(t.frame_id, ()) if objects[i].name == t.name
                     and math.hypot(objects[i].x - t.x, objects[i].z - t.z) <= distance])
    missed = {i for i in range(len(objects)) if not base[i]}
    first_held: dict[int, int] = {}  # base miss -> fewest frames since the last match of a track holding it
    for t, objs in zip(tracks, near):
        for i in objs:
            if i in missed:
                first_held[i] = min(first_held.get(i, t.misses), t.misses)
    by_misses: dict[int, int] = {}
    for m in first_held.values():
        by_misses[m] = by_misses.get(m, 0) + 1
    rows = []
    for h in min_hits:
        for s in min_scores:
            keep = [objs for t, objs in zip(tracks, near) if t.hits >= h and t.mean_score >= s]
            held = {i for objs in keep for i in objs if i in missed}
            rows.append(CoastingRow(int(h), float(s), len(keep), sum(bool(objs) for objs in keep), len(held)))
    return CoastingCounts(len(missed), len(first_held), dict(sorted(by_misses.items())), rows)


def format_coasting(c: CoastingCounts) -> str:
    """A summary line and a markdown table of :class:`CoastingCounts`."""
    share = c.held / c.missed if c.missed else float("nan")
    by = ", ".join(f"{m}: {n}" for m, n in c.held_by_misses.items()) or "none"
    lines = [f"base misses held by a coasting track: {c.held} of {c.missed} ({share:.1%}); by frames since the "
             f"track's last match: {by}",
             "| matched frames >= | mean score >= | coasting track-frames | on an object | precision | "
             "base misses held |", "|---|---|---|---|---|---|"]
    for r in c.rows:
        lines.append(f"| {r.min_hits} | {r.min_score:g} | {r.tracks} | {r.on_objects} | {r.precision:.2f} | "
                     f"{r.misses_held} |")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------------ command
def add_arguments(parser: argparse.ArgumentParser) -> None:
    from m3det.cli import add_config_arguments, positive_int, probability

    add_config_arguments(parser, default="synthetic")
    parser.add_argument("--data", required=True, metavar="DIR", help="dataset root (its labels and clips)")
    parser.add_argument("--split", default=None, help="split of the detection files (default: training.val_split)")
    parser.add_argument("--det", required=True, action="append", metavar="[NAME=]DIR",
                        help="detection folder; the first is the base set (stage 1), the others are compared "
                             "with it (repeatable)")
    parser.add_argument("--score", type=probability, default=None,
                        help="lowest score of a detection that counts (default: model.head.score_threshold)")
    parser.add_argument("--window", type=positive_int, default=None,
                        help="previous frames a miss may be found in (default: model.stage2.num_frames - 1)")
    parser.add_argument("--tracks", action="store_true",
                        help="also track the base set (the config's tracking section) and count the misses its "
                             "coasting tracks hold, and how many coasting tracks lie on an object "
                             "(evaluation.misses_track_*)")


def _named(spec: str) -> tuple[str, str]:
    name, sep, path = spec.partition("=")
    return (name, path) if sep else (Path(spec).name, spec)


def run(args: argparse.Namespace) -> int:
    from m3det.cli import load_config
    from m3det.data.labels import check_track_ids
    from m3det.data.registry import open_dataset
    from m3det.engine.stream import stream_order
    from m3det.evaluation.kitti_format import read_label_folder
    from m3det.io import atomic_write_json

    cfg = load_config(args, default="synthetic")
    if cfg.data.label_field2 != "track_id":
        raise ConfigError(f"bench misses: data.label_field2 is {cfg.data.label_field2!r}; it follows objects "
                          "through frames by track id, so it needs labels whose second field is one (track_id)")
    window = cfg.model.stage2.num_frames - 1 if args.window is None else args.window
    if window < 1:  # --window itself is checked by argparse
        raise ConfigError(f"bench misses: model.stage2.num_frames is {cfg.model.stage2.num_frames}, so the bank holds "
                          "no previous frame to find a miss in; pass --window N")
    ds = open_dataset(args.data, cfg, load_images=False)
    fids = ds.frame_ids(args.split or cfg.training.val_split, non_empty=True)
    clips = stream_order(ds, fids)
    ev = cfg.evaluation
    labels = {f: lab for f in fids if (lab := ds.raw_labels(f)) is not None}
    for f, lab in labels.items():  # a repeated id would look an object up in another one's past
        check_track_ids(lab.field2, ds.label_file(f), "bench misses follows objects by it")
    objects = object_frames(clips, labels, cfg.data.classes, ev.misses_max_range)
    score = cfg.model.head.score_threshold if args.score is None else args.score
    sets = [_named(s) for s in args.det]
    flags = {name: found(objects, read_label_folder(path, fids, require_score=True), score, ev.misses_match_distance)
             for name, path in sets}
    base_name = sets[0][0]
    counts = count_misses(objects, flags[base_name], {n: f for n, f in flags.items() if n != base_name}, window,
                          ev.distance_bins)
    bands = [f"{lo:g}-{hi:g} m" for lo, hi in zip(ev.distance_bins[:-1], ev.distance_bins[1:])]
    print(f"base: {base_name}; {len(fids)} frames, score >= {score:g}, window {window} frames, "
          f"match within {ev.misses_match_distance:g} m")
    print(format_misses(counts, [*cfg.data.classes, *bands, "all"]))
    result = {"base": base_name, "score": score, "window": window, **counts.as_dict()}
    if args.tracks:
        from m3det.tracking.offline import read_detections, run_tracker

        frames = run_tracker(ds, read_detections(sets[0][1], ds, fids, cfg), cfg)
        tracks = coasting_tracks(frames, {ft.frame_id: ds.read_calib(ft.frame_id).T_camera_radar for ft in frames},
                                 cfg.data.classes, ev.misses_max_range)
        coasting = count_coasting(objects, flags[base_name], tracks, ev.misses_track_distance, ev.misses_track_hits,
                                  ev.misses_track_scores)
        print(f"\ncoasting tracks of {base_name} (tracking.max_age {cfg.tracking.max_age}, birth score >= "
              f"{cfg.tracking.birth_score_threshold:g}, within {ev.misses_track_distance:g} m):")
        print(format_coasting(coasting))
        result["tracks"] = {"max_age": cfg.tracking.max_age, "distance": ev.misses_track_distance,
                            **coasting.as_dict()}
    if args.json:
        atomic_write_json(args.json, result)
    return 0
