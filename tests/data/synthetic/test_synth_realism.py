"""Realism ranges of the simulated radar (the issue's targets and the real VoD frames, notes §3 and §5)."""

from __future__ import annotations

import numpy as np
from scipy.stats import ks_2samp

from m3det.data.synthetic.radar import CLUTTER
from m3det.data.synthetic.stats import points_in_boxes
from m3det.data.synthetic.world import STATIC_KINDS, kind_id
from m3det.data.vod import VoDDataset

STATIC_IDS = [kind_id(k) for k in STATIC_KINDS]


def _object_counts(frames_by_clip):
    """(name, BEV range, point count) of every labelled object of every frame."""
    rows = []
    for _, frames in frames_by_clip:
        for f in frames:
            counts = points_in_boxes(f.scan.points[:, :3], f.labels.boxes)
            r = np.hypot(f.labels.boxes[:, 0], f.labels.boxes[:, 1])
            rows += list(zip(f.labels.names, r, counts))
    names, ranges, counts = (np.array(v) for v in zip(*rows))
    return names, ranges.astype(float), counts.astype(int)


def test_points_per_frame_like_vod(default_radar_frames):
    n = np.array([len(f.scan.points) for _, frames in default_radar_frames for f in frames])
    # real VoD single scans: 242, 322, 352 points (notes §3); the issue asks for about 250-350
    assert 250 <= n.mean() <= 350
    assert 200 <= np.median(n) <= 380 and np.percentile(n, 5) > 100 and np.percentile(n, 95) < 500


def test_points_per_object_by_class_and_range(default_radar_frames):
    names, r, c = _object_counts(default_radar_frames)
    car_near = c[(names == "Car") & (r < 30)]
    assert 5 <= np.median(car_near) <= 30, "cars: roughly 5-30 points"
    # The near bin is small (about 250 of 3,600 pedestrians) and near pedestrians are the densest (all 7 near
    # real VoD pedestrians had points): its upper quartile may reach 7.
    for (lo, hi), q75 in zip(((0, 15), (15, 30), (30, 50)), (7, 6, 6)):
        ped = c[(names == "Pedestrian") & (r >= lo) & (r < hi)]
        assert len(ped) > 50 and np.median(ped) <= 5 and np.percentile(ped, 75) <= q75, "pedestrians: 0-5 points"
    far = (r >= 30) & np.isin(names, ["Car", "Pedestrian", "Cyclist"])
    assert np.mean(c[far] <= 2) > 0.5, "far objects: often 0-2 points"
    near = (r < 15) & np.isin(names, ["Car", "Cyclist"])
    assert np.mean(c[near] <= 2) < 0.3
    # counts fall with range for every class
    for cls in ("Car", "Pedestrian", "Cyclist"):
        means = [c[(names == cls) & (r >= lo) & (r < hi)].mean() for lo, hi in ((0, 15), (15, 30), (30, 50))]
        assert means[0] > means[1] > means[2]


def test_static_surfaces_have_zero_compensated_velocity(sim_frames):
    static_vc, clutter_vc = [], []
    for _, frames in sim_frames:
        for f in frames:
            src = f.scan.source
            rows = np.searchsorted(f.scene.index, np.where(src >= 0, src, 0))
            structure = (src >= 0) & np.isin(f.scene.kind[rows], STATIC_IDS) & ~f.scan.ghost
            static_vc.append(f.scan.points[structure, 5])
            clutter_vc.append(f.scan.points[src == CLUTTER, 5])
    static_vc, clutter_vc = np.concatenate(static_vc), np.concatenate(clutter_vc)
    assert abs(np.median(static_vc)) < 0.02 and np.percentile(np.abs(static_vc), 95) < 0.3
    # structures cannot be told from clutter by Doppler
    assert ks_2samp(np.clip(static_vc, -1, 1), np.clip(clutter_vc, -1, 1)).statistic < 0.1


def test_doppler_consistent_with_ego_speed_from_poses(vod_synth):
    """v_r - v_r_comp = -v_ego cos(az) cos(el) (how it is measured on real VoD frames, notes §1.2), with v_ego
    the odometry speed between neighbouring frames."""
    ds = VoDDataset(vod_synth, load_images=False)
    errors = []
    for clip in ds.clips():
        ids = clip.frame_ids
        for a, b, c in zip(ids, ids[1:], ids[2:]):
            fa, fb, fc = ds.read(a), ds.read(b), ds.read(c)
            speed = np.linalg.norm(fc.pose[:3, 3] - fa.pose[:3, 3]) / (fc.time - fa.time)
            p = fb.points.astype(np.float64)
            cos = p[:, 0] / np.linalg.norm(p[:, :3], axis=1)          # cos(az) cos(el)
            fitted = -np.sum((p[:, 4] - p[:, 5]) * cos) / np.sum(cos * cos)
            errors.append(fitted - speed)
    errors = np.abs(errors)
    assert np.median(errors) < 0.05 and errors.max() < 0.3


def test_moving_cars_compensated_doppler_matches_their_track(vod_synth):
    """The compensated radial velocity of a moving car's points equals the radial component of the car's
    velocity, measured from its labelled track in the odom frame."""
    ds = VoDDataset(vod_synth, load_images=False)
    residuals = []
    for clip in ds.clips():
        frames = [ds.read(f) for f in clip.frame_ids]
        for prev, cur, nxt in zip(frames, frames[1:], frames[2:]):
            def world_centres(fr):
                L = fr.labels.with_names_in(["Car"])
                xyz = L.boxes[:, :3] @ fr.pose[:3, :3].T + fr.pose[:3, 3]
                return dict(zip(L.track_ids.tolist(), xyz))
            wp, wn = world_centres(prev), world_centres(nxt)
            L = cur.labels.with_names_in(["Car"])
            for box, tid in zip(L.boxes, L.track_ids.tolist()):
                if tid not in wp or tid not in wn:
                    continue
                v_world = (wn[tid] - wp[tid]) / (nxt.time - prev.time)
                if np.linalg.norm(v_world) < 1.0:
                    continue
                v_radar = cur.pose[:3, :3].T @ v_world
                inside = points_in_boxes(cur.points[:, :3], box[None], margin=0.0)
                if inside[0] == 0:
                    continue
                d = cur.points[:, :3].astype(np.float64) - box[:3]
                c, s = np.cos(box[6]), np.sin(box[6])
                m = (np.abs(d[:, 0] * c + d[:, 1] * s) <= box[3] / 2) & (np.abs(-d[:, 0] * s + d[:, 1] * c) <= box[4] / 2) \
                    & (np.abs(d[:, 2]) <= box[5] / 2)
                p = cur.points[m].astype(np.float64)
                ray = p[:, :3] / np.linalg.norm(p[:, :3], axis=1, keepdims=True)
                residuals += list(p[:, 5] - ray @ v_radar)
    residuals = np.abs(np.array(residuals))
    assert len(residuals) > 20
    assert np.median(residuals) < 0.3
