"""Sensor failures and long streams in :class:`m3det.engine.stream.M3Detector` (docs/ROBUSTNESS.md).

A seeded, untrained tiny model streams a small synthetic clip with one failure injected at a time: a frame
without an image, an all-black image, a radar frame without points, frames dropped (a time gap above and below
``data.max_gap_s``), a clip change and a step back in time. Every step must give valid detections and leave the
memory bank and the tracker reset or bridged as the rules say. Untrained stage 1 with ``init_prior`` 0.2 scores
every anchor about 0.2, so each frame has detections and the tracker builds tracks from them.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from m3det import config
from m3det.data.pipeline import Pipeline, camera_dropped
from m3det.errors import DataError

OVERRIDES = ["model.head.init_prior=0.2", "model.head.nms_pre_max=48", "model.head.nms_post_max=12",
             "training.num_threads=1",
             "tracking.birth_score_threshold=0"]  # the ~0.2 detections start tracks (0.3 is for trained models)
FRAMES = 10
PERIOD_S = 0.1


def tiny_cfg(*more: str):
    return config.load("tiny", [*OVERRIDES, *more])


@pytest.fixture(scope="module")
def clip_frames(tmp_path_factory) -> list:
    """One synthetic clip of 10 frames, 0.1 s apart (no jitter), images 96 x 64, read with their images."""
    from m3det.data.registry import open_dataset
    from m3det.data.synthetic.config import SynthConfig
    from m3det.data.synthetic.generate import generate

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("stream") / "synth"
    generate(SynthConfig(clips=1, frames=FRAMES, seed=3, val_fraction=0.0, image_width=96, image_height=64,
                         frame_period_s=PERIOD_S, timestamp_jitter_s=0.0), root)
    ds = open_dataset(root, tiny_cfg())
    (clip,) = ds.clips()
    frames = [ds.read(f) for f in clip.frame_ids]
    assert all(f.image is not None and len(f.points) > 0 for f in frames)
    np.testing.assert_allclose(np.diff([f.time for f in frames]), PERIOD_S, atol=1e-6)
    return frames


def model(*more: str):
    from m3det.engine.stream import M3Detector

    torch.manual_seed(0)
    m = M3Detector(tiny_cfg(*more))
    m.reset()
    return m


def assert_valid(dets, num_classes: int = 3) -> None:
    assert dets.boxes.ndim == 2 and dets.boxes.shape[1] == 7
    assert len(dets.scores) == len(dets.labels) == len(dets.boxes)
    assert torch.isfinite(dets.boxes).all() and torch.isfinite(dets.scores).all()
    assert ((dets.scores >= 0) & (dets.scores <= 1)).all()
    assert (dets.boxes[:, 3:6] > 0).all()
    assert ((dets.labels >= 0) & (dets.labels < num_classes)).all()


def stream(m, frames) -> list:
    out = []
    for f in frames:
        dets = m.step(f)
        assert_valid(dets)
        out.append(dets)
    return out


def test_untrained_model_detects_on_every_frame(clip_frames):
    # The failure tests below are only meaningful if the stream has detections and tracks to lose.
    m = model()
    dets = stream(m, clip_frames[:4])
    assert all(len(d) > 0 for d in dets)
    assert len(m.clip_tracker.tracker) > 0
    assert len(m.bank) == m.bank.capacity == 3


# --------------------------------------------------------------------------------------------- camera
def test_missing_image_streams_on_as_a_black_one(clip_frames):
    lost = {3, 4}
    frames = [f.replace(image=None) if i in lost else f for i, f in enumerate(clip_frames)]
    m = model()
    got = stream(m, frames)
    assert m.missing_images == len(lost)
    assert len(m.bank) == m.bank.capacity  # no reset: the camera failure is not a clip break
    assert m.bank.times == tuple(f.time for f in clip_frames[-3:])
    # The substitute is exactly an all-black image of the calibration's size.
    w, h = clip_frames[3].calib.image_size
    black = [f.replace(image=np.zeros((h, w, 3), np.uint8)) if i in lost else f for i, f in enumerate(clip_frames)]
    ref = model()
    want = stream(ref, black)
    assert ref.missing_images == 0
    for a, b in zip(got, want):
        torch.testing.assert_close(a.boxes, b.boxes)
        torch.testing.assert_close(a.scores, b.scores)


def test_black_image_differs_from_the_real_one(clip_frames):
    # The camera branch sees the image: blacking it out changes stage 1's BEV features (else the tests above
    # would show nothing about the camera path). Untrained, the camera's share of F_G is small and the head's
    # scores sit at the prior either way, so only "not equal" is asked.
    f = clip_frames[0]
    a = model().eval().step_outputs(f)[2].global_bev
    b = model().eval().step_outputs(f.replace(image=np.zeros_like(f.image)))[2].global_bev
    assert torch.isfinite(b).all()
    assert not torch.equal(a, b)


def test_missing_image_raises_when_configured(clip_frames):
    m = model("data.stream_missing_image=raise")
    m.step(clip_frames[0])
    with pytest.raises(DataError, match="no image"):
        m.step(clip_frames[1].replace(image=None))


def test_missing_image_without_any_size_is_a_one_line_error(clip_frames):
    from m3det.structures import Calibration

    f = clip_frames[0]
    calib = Calibration(f.calib.P2, f.calib.T_camera_radar, None)
    m = model("data.image_size=null")
    with pytest.raises(DataError, match="size of a black one"):
        m.step(f.replace(image=None, calib=calib))


# ---------------------------------------------------------------------------------------------- radar
def test_empty_radar_frames_stream_on(clip_frames):
    empty = {2, 5, 6}
    frames = [f.replace(points=f.points[:0]) if i in empty else f for i, f in enumerate(clip_frames)]
    m = model()
    for i, f in enumerate(frames):
        assert_valid(m.step(f))
        assert len(m.bank) == min(i + 1, m.bank.capacity)
        assert (m.bank.points[-1].shape[0] == 0) == (i in empty)


# --------------------------------------------------------------------------------------- time and clips
def test_gap_above_max_gap_resets_bank_and_tracker(clip_frames):
    m = model()
    stream(m, clip_frames[:3])
    old_ids = set(m.clip_tracker.tracker.track_ids.tolist())
    assert old_ids
    nxt = clip_frames[9]  # frames 3..8 dropped: 0.7 s > data.max_gap_s 0.5 s
    assert nxt.time - clip_frames[2].time > m.cfg.data.max_gap_s
    assert_valid(m.step(nxt))
    assert m.bank.times == (nxt.time,)
    new_ids = set(m.clip_tracker.tracker.track_ids.tolist())
    assert new_ids and not (new_ids & old_ids)


def test_gap_below_max_gap_is_bridged(clip_frames):
    m = model()
    stream(m, clip_frames[:3])
    old_ids = set(m.clip_tracker.tracker.track_ids.tolist())
    nxt = clip_frames[6]  # frames 3..5 dropped: 0.4 s <= 0.5 s
    assert nxt.time - clip_frames[2].time <= m.cfg.data.max_gap_s
    assert_valid(m.step(nxt))
    assert m.bank.times == (clip_frames[1].time, clip_frames[2].time, nxt.time)
    assert old_ids <= set(m.clip_tracker.tracker.track_ids.tolist())  # tracks are kept over the gap


def test_larger_max_gap_bridges_the_same_gap(clip_frames):
    m = model("data.max_gap_s=1.0")
    stream(m, [*clip_frames[:3], clip_frames[9]])
    assert m.bank.times == (clip_frames[1].time, clip_frames[2].time, clip_frames[9].time)


def test_clip_change_mid_stream_resets(clip_frames):
    m = model()
    stream(m, clip_frames[:4])
    old_ids = set(m.clip_tracker.tracker.track_ids.tolist())
    nxt = clip_frames[4].replace(clip="another_clip")  # 0.1 s later, but another clip
    assert_valid(m.step(nxt))
    assert m.bank.times == (nxt.time,)
    assert not (set(m.clip_tracker.tracker.track_ids.tolist()) & old_ids)
    assert_valid(m.step(clip_frames[5].replace(clip="another_clip")))
    assert len(m.bank) == 2


def test_step_back_in_time_resets(clip_frames):
    m = model()
    stream(m, clip_frames[4:7])
    old_ids = set(m.clip_tracker.tracker.track_ids.tolist())
    assert old_ids  # the stream has tracks to lose
    assert_valid(m.step(clip_frames[0]))
    assert m.bank.times == (clip_frames[0].time,)
    assert not (set(m.clip_tracker.tracker.track_ids.tolist()) & old_ids)  # the tracker restarted too


def test_all_failures_in_one_stream(clip_frames):
    f = clip_frames
    frames = [f[0], f[1].replace(image=None), f[2].replace(points=f[2].points[:0]),
              f[3].replace(image=np.zeros_like(f[3].image), points=f[3].points[:0]), f[9],
              f[9].replace(clip="b", image=None, points=f[9].points[:0])]
    m = model()
    stream(m, frames)
    assert m.missing_images == 2
    assert m.bank.times == (f[9].time,)


# ------------------------------------------------------------------------------------ camera dropout
def test_camera_dropout_blacks_out_the_chosen_share_in_eval_only(clip_frames):
    f = clip_frames[0]
    assert not camera_dropped(f, 0.0, 0) and camera_dropped(f, 1.0, 0)
    cfg = tiny_cfg("data.camera_dropout=1.0")
    black = Pipeline(cfg, train=False)(f).image[0]
    # An all-black image is one value per channel after the pipeline's resize and normalisation.
    assert torch.equal(black, black[:, :1, :1].expand_as(black))
    ref = Pipeline(tiny_cfg(), train=False)(f.replace(image=np.zeros_like(f.image))).image[0]
    torch.testing.assert_close(black, ref)
    assert not torch.equal(Pipeline(tiny_cfg(), train=False)(f).image[0], ref)
    assert not torch.equal(Pipeline(cfg, train=True)(f).image[0], ref)  # training images are never dropped


def test_camera_dropout_share_and_seed():
    from m3det.structures import Frame

    frames = [Frame(frame_id=f"{i:05d}", clip=f"c{i // 50}", index=i, time=0.1 * i, points=np.zeros((0, 7)),
                    point_features=(), calib=None) for i in range(2000)]
    a = [camera_dropped(f, 0.3, 0) for f in frames]
    b = [camera_dropped(f, 0.3, 1) for f in frames]
    assert 0.27 < np.mean(a) < 0.33 and 0.27 < np.mean(b) < 0.33  # binomial sd 0.01
    assert a == [camera_dropped(f, 0.3, 0) for f in frames]  # the same frames every time
    assert a != b
    # A larger share keeps every frame a smaller one drops (the same hash, a higher cut).
    assert all(camera_dropped(f, 0.5, 0) for f, d in zip(frames, a) if d)


# ------------------------------------------------------------------------------------------ long streams
def test_soak_keeps_tracks_and_bank_bounded(clip_frames):
    from m3det.engine.bench_soak import soak, stream_frames

    cap = 20
    m = model(f"tracking.max_tracks={cap}")
    total = 120
    frames = stream_frames([clip_frames], total, continuous=True, period_s=PERIOD_S)
    rows, extra = soak(m, frames, {60, total})
    assert [r["frames"] for r in rows] == [60, total]
    assert extra["resets"] == 1 and extra["nonfinite_frames"] == 0
    assert extra["max_tracks_seen"] == cap  # 12 detections a frame reach the cap, which holds
    assert all(r["live_tracks"] <= cap and r["bank_frames"] == m.bank.capacity for r in rows)


def test_stream_frames_cycles_clips(clip_frames):
    from m3det.engine.bench_soak import stream_frames

    out = list(stream_frames([clip_frames[:4], clip_frames[4:6]], 13, continuous=False, period_s=PERIOD_S))
    assert len(out) == 13
    assert [f.clip.split("#")[1] for f in out] == ["0"] * 6 + ["1"] * 6 + ["2"]
    joined = list(stream_frames([clip_frames[:4]], 9, continuous=True, period_s=PERIOD_S))
    assert {f.clip for f in joined} == {"soak"}
    np.testing.assert_allclose(np.diff([f.time for f in joined]), PERIOD_S)


def test_soak_cli_json(tmp_path):
    out = tmp_path / "soak.json"
    cli = Path(sys.executable).with_name("m3det")  # the console script of this environment
    r = subprocess.run([str(cli), "bench", "soak", "--frames", "25", "--clip-frames", "4",
                        "--set", "training.num_threads=1", "--json", str(out)], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    d = json.loads(out.read_text())
    assert [row["frames"] for row in d["rows"]] == [25]
    assert d["info"]["resets"] == 7  # 2 clips x 4 frames, 25 frames: clip starts at frames 1, 5, ..., 25
    assert d["rows"][0]["bank_frames"] == 1  # frame 25 starts a clip
    assert d["rows"][0]["peak_rss_mib"] >= d["rows"][0]["rss_mib"] > 0
    assert "| frames | peak RSS (MiB)" in r.stdout
