"""Track rescoring: each output box's score blended with its track's earlier scores (by hand, on the real tracker)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from m3det.config import ConfigError, TrackingConfig, load
from m3det.tracking.rescoring import earlier_scores, output_tracking, rescore
from m3det.tracking.tracker import Tracker

from test_tracker import GRID, car, dets


def test_a_track_is_rescored_with_the_mean_of_its_earlier_scores_and_a_birth_with_nothing():
    """One car detected in three frames at 0.6, 0.8, 0.5 (10 Hz, 5 m/s), weight 0.4: 0.6 * 0.6 (a birth, no past),
    0.6 * 0.8 + 0.4 * 0.6, then 0.6 * 0.5 + 0.4 * mean(0.6, 0.8)."""
    tr = Tracker(output_tracking(TrackingConfig()), GRID)
    got = []
    for k, s in enumerate((0.6, 0.8, 0.5)):
        out = tr.step(dets([car(10.0 + 0.5 * k)], scores=np.array([s])), 0.1 * k)
        got.append(rescore(np.array([s]), out, 0.4)[0])
    assert got == pytest.approx([0.36, 0.72, 0.58])


def test_the_output_tracker_starts_a_track_from_every_box():
    """The stream's tracking section births at 0.3 only; the output tracker takes a box of 0.05 too, so the second
    frame's box has a past (0.05) and the settings it does not touch are the stream's."""
    base = TrackingConfig(birth_score_threshold=0.3, score_threshold=0.1, max_age=3)
    cfg = output_tracking(base)
    assert (cfg.birth_score_threshold, cfg.score_threshold, cfg.max_candidates, cfg.max_age) == (0.0, 0.0, 1, 3)
    assert base.birth_score_threshold == 0.3  # the stream's own section is unchanged
    tr = Tracker(cfg, GRID)
    tr.step(dets([car(10.0)], scores=np.array([0.05])), 0.0)
    out = tr.step(dets([car(10.5)], scores=np.array([0.05])), 0.1)
    hits, mean = earlier_scores(out, 1)
    assert hits.tolist() == [1] and mean == pytest.approx([0.05])


def test_earlier_scores_of_coasting_rows_and_unheld_boxes():
    """A frame's output (fields as the tracker writes them): row 0 holds box 2 with 3 matches (mean 0.5 with this
    frame's 0.2: earlier (0.5 * 3 - 0.2) / 2 = 0.65), row 1 coasts (no box), row 2 is a birth on box 0; box 1 is
    in no row (capped away): no past."""
    out = SimpleNamespace(det_index=np.array([2, -1, 0]), hits=np.array([3, 4, 1]),
                          track_scores=np.array([0.5, 0.9, 0.7]), scores=np.array([0.2, 0.9 * 0.01, 0.7]))
    hits, mean = earlier_scores(out, 3)
    assert hits.tolist() == [0, 0, 2]
    assert mean == pytest.approx([0.0, 0.0, 0.65])
    scores = np.array([0.7, 0.3, 0.2])
    assert rescore(scores, out, 0.5) == pytest.approx([0.35, 0.15, 0.1 + 0.325])
    assert rescore(scores, out, 0.0) == pytest.approx(scores)  # weight 0: the scores as they were
    # control (c): each box takes another box's past (box 0 <- box 2's, box 2 <- box 1's)
    assert rescore(scores, out, 0.5, history_of=np.array([2, 0, 1])) == pytest.approx([0.35 + 0.325, 0.15, 0.1])


@pytest.mark.parametrize("value", ["1.5", "-0.1"])
def test_a_weight_outside_0_1_is_refused_naming_the_key(value):
    with pytest.raises(ConfigError, match="tracking.rescoring.weight"):
        load("synthetic", [f"tracking.rescoring.weight={value}"])
