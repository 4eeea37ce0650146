"""Track continuation: which coasting tracks are output, where, and at what score (by hand, on the real tracker)."""

from __future__ import annotations

import numpy as np
import pytest

from m3det.config import ContinuationConfig, TrackingConfig
from m3det.tracking.continuation import continuation
from m3det.tracking.tracker import Tracker, TrackerDetections

from test_tracker import GRID, car, dets

CONT = ContinuationConfig(enabled=True, min_hits=3, min_track_score=0.2, score_decay=0.5, clear_distance=1.0)


def coasting_car(scores=(0.6, 0.6, 0.6), misses=1, speed=5.0):
    """A car at x = 10 + speed * t, detected in the first len(scores) frames (10 Hz), then missed ``misses`` times."""
    tr = Tracker(TrackingConfig(max_age=4, birth_score_threshold=0.1), GRID)
    k = 0
    for k, s in enumerate(scores):
        tr.step(dets([car(10.0 + speed * 0.1 * k)], scores=np.array([s])), 0.1 * k)
    for j in range(1, misses + 1):
        out = tr.step(TrackerDetections.empty(), 0.1 * (k + j))
    return out, 10.0 + speed * 0.1 * (k + misses)


def test_an_established_coasting_track_is_output_at_its_prediction_with_its_decayed_mean_score():
    out, x_true = coasting_car(scores=(0.5, 0.6, 0.7), misses=2)
    c = continuation(out, np.zeros((0, 7)), np.zeros(0), CONT)
    assert len(c) == 1 and c.rows.tolist() == [0] and c.labels.tolist() == [0]
    assert c.scores[0] == pytest.approx(0.6 * 0.5 ** 2)  # mean matched score 0.6, two coasted frames
    np.testing.assert_allclose(c.boxes[0], out.boxes_ego[0])
    assert 11.0 < c.boxes[0, 0] <= x_true  # the prediction moves on from the last detection (x = 11) towards the car


@pytest.mark.parametrize("scores, reason", [((0.6, 0.6), "two matches only"),
                                            ((0.15, 0.2, 0.2), "mean matched score below 0.2")])
def test_a_weak_or_young_track_is_not_output(scores, reason):
    out, _ = coasting_car(scores=scores)
    assert len(continuation(out, np.zeros((0, 7)), np.zeros(0), CONT)) == 0, reason


def test_a_matched_track_is_not_output():
    tr = Tracker(TrackingConfig(max_age=4), GRID)
    for k in range(4):
        out = tr.step(dets([car(10.0 + 0.5 * k)]), 0.1 * k)
    assert out.matched.all() and len(continuation(out, np.zeros((0, 7)), np.zeros(0), CONT)) == 0


def test_an_output_box_of_its_class_near_it_clears_it_and_one_of_another_class_does_not():
    out, _ = coasting_car()
    near = out.boxes_ego[:1].copy()
    near[0, 1] += 0.9  # 0.9 m off
    assert len(continuation(out, near, np.array([0]), CONT)) == 0
    assert len(continuation(out, near, np.array([1]), CONT)) == 1  # a pedestrian there does not explain the car
    far = out.boxes_ego[:1].copy()
    far[0, 1] += 1.1
    assert len(continuation(out, far, np.array([0]), CONT)) == 1


def test_history_of_judges_each_track_by_another_tracks_past():
    """Control (c): a strong coasting track judged by a weak track's past is not output, and vice versa."""
    tr = Tracker(TrackingConfig(max_age=4, birth_score_threshold=0.1), GRID)
    for k in range(3):  # a strong car at y = 0 and a weak one (mean 0.15) at y = 10, both detected 3 times
        tr.step(dets([car(10.0, 0.0), car(10.0, 10.0)], scores=np.array([0.8, 0.15])), 0.1 * k)
    out = tr.step(TrackerDetections.empty(), 0.3)
    own = continuation(out, np.zeros((0, 7)), np.zeros(0), CONT)
    strong = int(np.argmax(out.track_scores))
    assert own.rows.tolist() == [strong] and own.scores[0] == pytest.approx(0.8 * 0.5)
    swapped = continuation(out, np.zeros((0, 7)), np.zeros(0), CONT, history_of=np.array([1, 0]))
    assert swapped.rows.tolist() == [1 - strong] and swapped.scores[0] == pytest.approx(0.8 * 0.5)


def test_a_frame_without_tracks_and_a_track_coasting_out_of_the_grid_give_nothing():
    empty = Tracker(TrackingConfig(), GRID).step(TrackerDetections.empty(), 0.0)
    assert len(continuation(empty, np.zeros((0, 7)), np.zeros(0), CONT)) == 0
    # a car leaving the grid (x up to 51.2 m) at 20 m/s: its prediction coasts out of it
    out, x = coasting_car(scores=(0.6, 0.6, 0.6, 0.6, 0.6), misses=1, speed=20.0)
    assert len(continuation(out, np.zeros((0, 7)), np.zeros(0), CONT)) == 1  # at x = 20 m: inside
    tr = Tracker(TrackingConfig(max_age=4, birth_score_threshold=0.1), GRID)
    for k in range(4):
        tr.step(dets([car(45.0 + 2.0 * k)], scores=np.array([0.6])), 0.1 * k)  # 20 m/s, last seen at x = 51
    out = tr.step(TrackerDetections.empty(), 0.4)
    assert not out.matched[0] and not out.bev_in_grid[0]
    assert len(continuation(out, np.zeros((0, 7)), np.zeros(0), CONT)) == 0


def test_offline_continuation_keeps_only_what_the_output_filter_keeps(dropped_car):
    """``continued_detections``: a coasting car ahead is continued; one beside the ego (inside the grid, outside the
    camera's field of view) is not, and neither is counted; with continuation off nothing is added."""
    from m3det.config import load
    from m3det.data.registry import open_dataset
    from m3det.tracking.offline import FrameTracks, continued_detections

    data, _, fid, _ = dropped_car
    cfg = load("synthetic", ["tracking.birth_score_threshold=0.1"])
    calib = open_dataset(data, cfg, load_images=False).read_calib(fid)
    tr = Tracker(cfg.tracking, GRID)
    for k in range(3):  # a car 15 m ahead and one 5 m ahead, 20 m to the left (76 degrees off the camera's axis)
        tr.step(dets([car(15.0, 0.0), car(5.0, 20.0)], scores=np.array([0.6, 0.6])), 0.1 * k)
    out = tr.step(TrackerDetections.empty(), 0.3)
    assert (~out.matched & out.bev_in_grid).sum() == 2  # both coast inside the grid
    frames, detections = [FrameTracks("c", fid, out)], {fid: TrackerDetections.empty()}
    boxes, continued = continued_detections(frames, detections, cfg, {fid: calib})
    assert continued == 1 and len(boxes[fid]) == 1 and abs(boxes[fid].boxes[0, 1]) < 1.0  # the one ahead
    cfg.tracking.continuation.enabled = False
    boxes, continued = continued_detections(frames, detections, cfg, {fid: calib})
    assert continued == 0 and len(boxes[fid]) == 0
