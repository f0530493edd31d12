"""Tracker evaluation: OTB-style metrics on constructed cases, and the CLI on synthetic sequences."""

from __future__ import annotations

import json

import numpy as np
import pytest
from support.track_synth import make_frames, write_sequence

from tools.eval_tracker import (
    THRESHOLDS,
    centre_error,
    iou_xywh,
    main,
    mil_create,
    sequence_metrics,
    success_curve,
)


def _gt(n: int = 20, w: float = 30.0, h: float = 20.0) -> np.ndarray:
    t = np.arange(n, dtype=np.float64)
    return np.stack([10 + 3 * t, 40 + t, np.full(n, w), np.full(n, h)], 1)


def test_perfect_tracker_scores_one():
    gt = _gt()
    m = sequence_metrics(gt.copy(), gt)
    assert m["success"] == pytest.approx(1.0) and m["precision_20px"] == pytest.approx(1.0)
    assert len(THRESHOLDS) == 21 and THRESHOLDS[0] == 0.0 and THRESHOLDS[-1] == 1.0


def test_shifted_boxes_known_values():
    gt = _gt(w=30.0)
    half = gt.copy()
    half[:, 0] += 15.0  # half a width to the right: IoU = 15 h / (45 h) = 1/3, centre error 15 px
    assert np.allclose(iou_xywh(half, gt), 1 / 3)
    m = sequence_metrics(half, gt)
    # thresholds 0, 0.05, ..., 0.30 are <= 1/3: 7 of 21
    assert m["success"] == pytest.approx(7 / 21), m["curve"]
    assert m["precision_20px"] == pytest.approx(1.0)
    far = gt.copy()
    far[:, 0] += 25.0  # IoU 5/55, centre error 25 px > 20
    m = sequence_metrics(far, gt)
    assert m["success"] == pytest.approx(2 / 21) and m["precision_20px"] == 0.0
    mixed = gt.copy()
    mixed[::2, 0] += 25.0  # half the frames 25 px off
    assert sequence_metrics(mixed, gt)["precision_20px"] == pytest.approx(0.5)


def test_missing_predictions_and_absent_target():
    gt = _gt(10)
    gt[7:] = np.nan  # absent in the last 3 frames
    pred = gt.copy()
    pred[3:5] = np.nan  # LOST for 2 frames while present
    pred[7] = (0, 0, 10, 10)  # a box while the target is absent
    m = sequence_metrics(pred, gt)
    assert m["frames"] == 7 and m["absent_frames"] == 3
    assert m["success"] == pytest.approx(5 / 7) and m["precision_20px"] == pytest.approx(5 / 7)
    assert m["absent_box_rate"] == pytest.approx(1 / 3)
    assert np.isinf(centre_error(np.full((1, 4), np.nan), gt[:1])[0])
    assert success_curve(np.zeros(0)).tolist() == [0.0] * 21


def test_mil_exists():
    assert mil_create() is not None


def test_cli_on_synthetic_sequences(tmp_path, capsys):
    f, b, m = make_frames(25, (200, 260), (40, 44), (90.0, 90.0), (2.0, 1.0), seed=11)
    write_sequence(tmp_path / "sim", "seq_001", f, b, m)
    f2, b2, _ = make_frames(20, (200, 260), (36, 36), (150.0, 80.0), (-2.0, 1.5), seed=12)
    other = write_sequence(tmp_path / "uav", "car1", f2, b2)
    out = tmp_path / "res.json"
    rc = main(["--backend", "correlation", "--sim-root", str(tmp_path / "sim"), "--seq", str(other / "img"),
               str(other / "groundtruth_rect.txt"), "--json", str(out), "--per-seq"])
    assert rc == 0
    table = capsys.readouterr().out
    for name in ("siammask", "mil", "template", "seq_001", "car1"):
        assert name in table, f"{name} missing from the table:\n{table}"
    res = json.loads(out.read_text())
    assert res["sequences"] == ["seq_001", "car1"]
    for name, r in res["trackers"].items():
        assert r["frames"] == 24 + 19 and r["fps"] > 0, f"{name}: {r['frames']} frames, fps {r['fps']}"
    # the easy synthetic target is followed closely by the correlation tracker and template matching
    assert res["trackers"]["siammask"]["success"] > 0.7, res["trackers"]["siammask"]["success"]
    assert res["trackers"]["template"]["precision_20px"] > 0.9
    assert main(["--backend", "correlation"]) == 2, "no sequences must be an error"
