"""``m3det bench tracker`` on a small synthetic clip: runs end to end in the three world frames."""

from __future__ import annotations

import json

import numpy as np

from m3det import config
from m3det.cli import main
from m3det.structures import Boxes3D
from m3det.tracking.bench import noisy_detections


def test_noisy_detections_counts_and_no_identity():
    cfg = config.load("synthetic")
    n = 2000
    boxes = np.tile([10.0, 0.0, 0.0, 3.9, 1.6, 1.56, 0.0], (n, 1))
    gt = Boxes3D(boxes, np.full(n, "Car", dtype=object), track_ids=np.arange(n))
    det = noisy_detections(gt, cfg, np.random.default_rng(0), 0.2, 0.1, 0.2, 0.1, (0.5, 1.0), (0.05, 0.3))
    true = det.scores >= 0.5
    assert abs(true.sum() / n - 0.8) < 0.03 and abs((~true).sum() / n - 0.1) < 0.02
    assert np.all(det.track_ids == -1)
    assert abs(np.std(det.boxes[true, 0]) - 0.2) < 0.02 and abs(np.std(det.boxes[true, 6]) - 0.1) < 0.01
    x0, y0, _, x1, y1, _ = cfg.data.point_cloud_range
    fp = det.boxes[~true]
    assert np.all((fp[:, 0] >= x0) & (fp[:, 0] <= x1) & (fp[:, 1] >= y0) & (fp[:, 1] <= y1))


def test_bench_tracker_runs_on_synthetic_data(tmp_path, capsys):
    from m3det.data.synthetic.config import SynthConfig
    from m3det.data.synthetic.generate import generate

    root = tmp_path / "synth"
    generate(SynthConfig(clips=1, frames=12, seed=3, image_width=160, image_height=100), root)
    out = tmp_path / "bench.json"
    assert main(["bench", "tracker", "--data", str(root), "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    for wf in ("pose", "radar_ego_motion", "sensor"):
        assert set(res["summary"][wf]) == {"Car", "Pedestrian", "Cyclist"}
    odo = res["runs"]["0"]["radar_ego_motion"]["odometry"]
    assert odo["end_position_error_m"] < 1.0  # 1.1 s of driving from the radar alone


def test_bench_tracker_refuses_labels_without_track_ids(tmp_path, capsys):
    """The sidecar says track_id but field 2 is 0 for every object (plain KITTI labels): one line naming the label
    file and where label_field2 comes from, before any tracking (it was a motmetrics KeyError)."""
    from m3det.data.synthetic.config import SynthConfig
    from m3det.data.synthetic.generate import generate

    root = tmp_path / "synth"
    generate(SynthConfig(clips=1, frames=3, seed=3, image_width=160, image_height=100), root)
    labels = sorted((root / "radar" / "training" / "label_2").glob("*.txt"))
    for path in labels:
        rows = [line.split() for line in path.read_text().splitlines() if line.strip()]
        path.write_text("".join(" ".join([r[0], "0", *r[2:]]) + "\n" for r in rows))
    n = len(labels[0].read_text().splitlines())
    assert n > 1
    assert main(["bench", "tracker", "--data", str(root)]) == 2
    captured = capsys.readouterr()
    assert "labelled objects" not in captured.out
    assert captured.err.strip() == (f"m3det bench: error: {labels[0]}: label field 2 gives track id 0 to {n} objects: "
                                    f"expected a per-object track id (label_field2 in {root / 'clips.json'} is "
                                    "track_id; for labels without track ids set it to moving)")
