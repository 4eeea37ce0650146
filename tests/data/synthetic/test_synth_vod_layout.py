"""The VoD layout: files and formats as in the real dataset, read unchanged by the VoD reader and inspect."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
from PIL import Image

from m3det.data.vod import VoDDataset

# VoD facts (datasets notes §1.3-1.4): focal length of the 1936 px wide image, camera height in odom.
VOD_FOCAL, VOD_WIDTH, VOD_CAMERA_HEIGHT = 1495.468642, 1936, 1.2994
ANNOTATED_RANGE_M = 50.0


def _kitti_corners(loc, hwl, ry):
    """[8, 3] corners of a KITTI camera box, written out from the KITTI object devkit convention."""
    h, w, l = hwl
    xs = np.array([l, l, -l, -l, l, l, -l, -l]) / 2
    ys = np.array([0, 0, 0, 0, -h, -h, -h, -h])
    zs = np.array([w, -w, -w, w, w, -w, -w, w]) / 2
    c, s = np.cos(ry), np.sin(ry)
    return np.stack([c * xs + s * zs + loc[0], ys + loc[1], -s * xs + c * zs + loc[2]], axis=1)


def _labels(path):
    return [line.split() for line in path.read_text().splitlines() if line.strip()]


def test_layout_and_sidecar(vod_synth, tiny_cfg):
    base = vod_synth / "radar" / "training"
    sidecar = json.loads((vod_synth / "clips.json").read_text())
    assert sidecar["format"] == "m3det-clips/1" and sidecar["dataset"] == "vod"
    assert sidecar["label_field2"] == "track_id" and sidecar["frame_period_s"] == 0.1
    ids = [f for c in sidecar["clips"] for f in c["frames"]]
    assert len(ids) == tiny_cfg.clips * tiny_cfg.frames and all(len(f) == 5 and f.isdigit() for f in ids)
    assert [int(f) for f in ids] == sorted({int(f) for f in ids}), "ids must be unique and increasing"
    for a, b in zip(sidecar["clips"], sidecar["clips"][1:]):
        assert int(b["frames"][0]) - int(a["frames"][-1]) > 1, "no id gap between clips"
        assert b["timestamps"][0] - a["timestamps"][-1] > 0.5
    for c in sidecar["clips"]:
        assert c["lighting"] in ("dark", "normal", "shiny") and c["split"] in ("train", "val")
        assert np.all(np.diff(c["timestamps"]) > 0.05)
    for sub, ext in (("velodyne", "bin"), ("calib", "txt"), ("image_2", "jpg"), ("pose", "json"), ("label_2", "txt")):
        assert sorted(p.stem for p in (base / sub).glob(f"*.{ext}")) == ids
    splits = {s: (vod_synth / "radar" / "ImageSets" / f"{s}.txt").read_text().split() for s in ("train", "val")}
    for c in sidecar["clips"]:
        assert set(c["frames"]) <= set(splits[c["split"]])
    assert not set(splits["train"]) & set(splits["val"]) and splits["val"], "held-out split is missing"


def test_files_have_vod_formats(vod_synth, tiny_cfg):
    base = vod_synth / "radar" / "training"
    fid = "00003"
    pts = np.fromfile(base / "velodyne" / f"{fid}.bin", dtype="<f4")
    assert pts.size % 7 == 0
    pts = pts.reshape(-1, 7)
    assert np.all(np.isfinite(pts)) and np.all(pts[:, 6] == 0)
    calib = {k: v for k, _, v in (line.partition(": ") for line in (base / "calib" / f"{fid}.txt").read_text().splitlines())}
    assert list(calib) == ["P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo"]
    P2 = np.array(calib["P2"].split(), dtype=float).reshape(3, 4)
    image = Image.open(base / "image_2" / f"{fid}.jpg")
    assert image.format == "JPEG" and image.size == tiny_cfg.image_size
    assert np.isclose(P2[0, 0], VOD_FOCAL * tiny_cfg.image_width / VOD_WIDTH)
    assert 0.45 * image.width < P2[0, 2] < 0.55 * image.width and 0.45 * image.height < P2[1, 2] < 0.55 * image.height
    lines = (base / "pose" / f"{fid}.json").read_text().splitlines()
    keys = [next(iter(json.loads(line))) for line in lines]
    assert keys == ["odomToCamera", "mapToCamera", "UTMToCamera"]
    T = np.array(json.loads(lines[0])["odomToCamera"]).reshape(4, 4)
    assert abs(T[2, 3] - VOD_CAMERA_HEIGHT) < 1e-6
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)  # VoD calib has 8 digits


def test_reader_loads_it_unchanged(vod_synth, tiny_cfg):
    ds = VoDDataset(vod_synth)
    clips = ds.clips()
    assert [c.name for c in clips] == ["synth_000", "synth_001"], "the odometry guard must not cut the clips"
    assert all(len(c) == tiny_cfg.frames and c.lighting for c in clips)
    frame = ds.read(clips[1].frame_ids[5])
    assert frame.image.shape == (tiny_cfg.image_height, tiny_cfg.image_width, 3)
    assert frame.points.shape[1] == 7 and frame.pose is not None and len(frame.labels) > 0
    assert frame.lighting == clips[1].lighting and frame.clip == "synth_001"
    # the radar pose is level and at the rig's height; consecutive frames move like a car (< 3 m)
    assert np.allclose(frame.pose[2, :3], [0, 0, 1], atol=1e-6)
    nxt = ds.read(clips[1].frame_ids[6])
    assert np.linalg.norm(nxt.pose[:3, 3] - frame.pose[:3, 3]) < 3.0


def test_labels_reproject_and_track(vod_synth, tiny_cfg):
    ds = VoDDataset(vod_synth, load_images=False)
    worst, seen = 0.0, {}
    for fid in ds.frame_ids():
        calib = ds.read_calib(fid, tiny_cfg.image_size)
        for f in _labels(vod_synth / "radar" / "training" / "label_2" / f"{fid}.txt"):
            assert len(f) == 16 and f[15] == "1" and f[1].isdigit() and f[2] in ("0", "1", "2")
            v = np.array(f[3:15], dtype=float)
            bbox, hwl, loc, ry = v[1:5], v[5:8], v[8:11], v[11]
            uvw = np.c_[_kitti_corners(loc, hwl, ry), np.ones(8)] @ calib.P2.T
            uv = uvw[:, :2] / np.maximum(uvw[:, 2:], 0.1)
            proj = np.r_[uv.min(0), uv.max(0)]
            proj[[0, 2]] = proj[[0, 2]].clip(0, tiny_cfg.image_width - 1)
            proj[[1, 3]] = proj[[1, 3]].clip(0, tiny_cfg.image_height - 1)
            if np.all(uvw[:, 2] > 0.1):
                worst = max(worst, float(np.abs(proj - bbox).max()))
            assert np.hypot(loc[0], loc[2]) <= ANNOTATED_RANGE_M + 1e-6
            assert bbox[2] > bbox[0] and bbox[3] > bbox[1]
            track = int(f[1])
            if track in seen:
                assert seen[track][0] == f[0] and np.allclose(seen[track][1], hwl), "a track changed class or size"
            seen[track] = (f[0], hwl)
    assert 0 <= worst < 0.5
    assert {"Car", "Pedestrian", "Cyclist"} <= {name for name, _ in seen.values()}


def test_inspect_reports_small_reprojection_error(vod_synth):
    out = subprocess.run([sys.executable, "-m", "m3det.cli", "inspect", str(vod_synth), "--frame", "00010", "--json"],
                         capture_output=True, text=True, check=True)
    err = json.loads(out.stdout)["reprojection_error_px"]
    assert err["boxes"] > 0 and err["max"] < 0.5


def test_render_is_upsampled_onto_the_written_pixels():
    """The camera renders small and the image is upsampled: a point must land on the same spot whether it
    is projected with the written P2 or with the render's P2 and then carried through the upsampling."""
    from m3det.data.synthetic.generate import render_projection, upsample
    from m3det.data.synthetic.rig import projection_matrix

    size, render = (1936, 1216), (640, 402)
    P2 = projection_matrix(size)
    Pr = render_projection(P2, size, render)
    X = np.array([1.5, -0.7, 12.0, 1.0])                 # a camera-frame point
    u, v, w = P2 @ X
    ur, vr, wr = Pr @ X
    sx, sy = render[0] / size[0], render[1] / size[1]
    # Half-pixel centres: u_r + 1/2 = s (u + 1/2), by hand.
    assert np.isclose(ur / wr, sx * (u / w + 0.5) - 0.5) and np.isclose(vr / wr, sy * (v / w + 0.5) - 0.5)
    # A bright 5 x 5 block centred on the render pixel (ui, vi) is centred near the written pixel it maps to.
    img = np.zeros((render[1], render[0], 3), np.uint8)
    ui, vi = 300, 150
    img[vi - 2:vi + 3, ui - 2:ui + 3] = 255
    big = upsample(img, size)
    assert big.shape == (size[1], size[0], 3)
    ys, xs = np.nonzero(big[..., 0] > 127)
    assert abs(xs.mean() - ((ui + 0.5) / sx - 0.5)) < 0.5 and abs(ys.mean() - ((vi + 0.5) / sy - 0.5)) < 0.5


def test_default_labels_are_at_vods_resolution(vod_synth):
    """The VoD protocol's 40 px height filter needs VoD's pixels: P2 and label boxes are at 1936 x 1216."""
    base = vod_synth / "radar" / "training"
    with Image.open(next((base / "image_2").iterdir())) as im:
        assert im.size == (1936, 1216)
    P2 = np.array(next(line for line in (base / "calib" / "00003.txt").read_text().splitlines()
                       if line.startswith("P2:")).split()[1:], dtype=float)
    assert np.isclose(P2[0], VOD_FOCAL)
