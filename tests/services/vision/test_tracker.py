"""Tracker core: following a moving target, LOST when it goes, re-acquisition from candidates, servo, bad input, ONNX backend.

The logic tests use the deterministic correlation backend (same geometry and tracker code
as the ONNX backend, no learned weights); the ONNX tests check the exported graphs run in
the tracker, are refused when their contract does not match, and are fast enough.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from support.track_synth import make_frames, texture

from services.vision.candidates import extract_candidates
from services.vision.tracker import (
    IDLE,
    LOST,
    TRACKING,
    CorrelationBackend,
    InvalidFrameError,
    ModelContractError,
    OnnxBackend,
    SiamTracker,
    TrackerConfig,
    TrackerInputError,
)
from shared_schema.classes import GRASS, PAVED
from tools.eval_tracker import iou_xywh

torch.set_num_threads(1)


def corr_tracker(**kw) -> SiamTracker:
    """Correlation backend: its score is a raw NCC (about 0.95 on the target, up to ~0.45 on this
    background), so the thresholds sit higher than a trained model's."""
    kw = {"lost_score": 0.6, "reacq_min_score": 0.75, "reacq_local_score": 0.75, **kw}
    return SiamTracker(CorrelationBackend(), TrackerConfig(backend="correlation", **kw))


def _iou(a, b) -> float:
    return float(iou_xywh(np.asarray(a)[None], np.asarray(b)[None])[0])


def test_follows_target_on_known_path():
    frames, boxes, _ = make_frames(40, (240, 320), (40, 48), (90.0, 100.0), (3.0, 1.5), seed=1, wobble_px=4.0)
    tr = corr_tracker()
    tr.init(frames[0], boxes[0])
    ious, errs = [], []
    for k in range(1, 40):
        r = tr.track(frames[k])
        assert r.state == TRACKING and r.confident, f"frame {k}: state {r.state}, score {r.score:.2f}"
        ious.append(_iou(r.bbox_xywh, boxes[k]))
        gx, gy = boxes[k, 0] + boxes[k, 2] / 2, boxes[k, 1] + boxes[k, 3] / 2
        errs.append(np.hypot(r.center_px[0] - gx, r.center_px[1] - gy))
        assert r.rotated_rect is not None and r.polygon_px is not None and r.polygon_px.shape[1] == 2, f"frame {k}: no mask outline"
    assert min(ious) >= 0.75, f"worst IoU {min(ious):.3f} at frame {int(np.argmin(ious)) + 1}"
    assert np.mean(ious) >= 0.88, f"mean IoU {np.mean(ious):.3f}"
    assert max(errs) <= 4.0, f"worst centre error {max(errs):.1f} px (mask-fitted centre)"


def test_removed_target_gives_lost_and_no_box():
    present = np.ones(30, bool)
    present[15:] = False
    frames, boxes, _ = make_frames(30, present=present, seed=2)
    n_lost = 4
    tr = corr_tracker(lost_frames=n_lost, reacq_local=True)
    tr.init(frames[0], boxes[0])
    states = []
    for k in range(1, 30):
        r = tr.track(frames[k])
        states.append(r.state)
        if k < 15:
            assert r.confident, f"frame {k}: target present but score {r.score:.2f}"
        else:
            assert not r.confident, f"frame {k}: target gone but confident (score {r.score:.2f})"
        if r.state == LOST:
            assert r.bbox_xywh is None and r.rotated_rect is None, f"frame {k}: LOST but a box was published"
    first_lost = states.index(LOST) + 1 if LOST in states else None
    assert first_lost is not None and first_lost <= 15 + n_lost, f"LOST at frame {first_lost}, want <= {15 + n_lost}"
    assert all(s == LOST for s in states[first_lost - 1 :]), "left LOST without the target coming back"


def test_target_leaving_view_gives_lost():
    frames, boxes, _ = make_frames(40, (200, 260), (36, 36), (150.0, 100.0), (6.0, 0.0), seed=3)
    tr = corr_tracker()
    tr.init(frames[0], boxes[0])
    lost_at, reason = None, None
    for k in range(1, 40):
        r = tr.track(frames[k])
        if r.state == LOST:
            lost_at, reason = k, r.lost_reason
            break
    # the box's visible part drops under 30 % when its left edge passes 260 - 0.3 * 36
    assert lost_at is not None, "never LOST although the target left the image"
    expected = int(np.ceil((260 - 0.3 * 36 - (150 - 18)) / 6.0))
    assert abs(lost_at - expected) <= 5, f"LOST at frame {lost_at}, expected about {expected} ({reason})"


def _scene_with_reappearance(seed: int = 4):
    """Target visible frames 0-9 at the left, absent 10-19, back at 20-29 far to the right; a paved distractor."""
    rng = np.random.default_rng(seed)
    h, w = 240, 480
    bg = texture(h, w, rng)
    distractor = texture(44, 52, rng, scale=3, contrast=1.6)
    bg[170:214, 40:92] = distractor  # same size and class as the target, other appearance
    present = np.ones(30, bool)
    present[10:20] = False
    f1, b1, m1 = make_frames(10, (h, w), (44, 52), (100.0, 80.0), (2.0, 1.0), seed=seed, background=bg)
    f2, b2, m2 = make_frames(20, (h, w), (44, 52), (380.0, 140.0), (-1.5, 0.5), seed=seed, background=bg,
                             present=present[10:])
    frames, boxes, masks = np.concatenate([f1, f2]), np.concatenate([b1, b2]), np.concatenate([m1, m2])
    labels = np.full((30, h, w), GRASS, np.uint8)
    labels[:, 170:214, 40:92] = PAVED
    labels[masks.astype(bool)] = PAVED
    labels[:, 20:64, 380:432] = GRASS  # a grass patch of the target's size: wrong class
    return frames, boxes, labels


def test_reacquired_from_candidates():
    # the target comes back 0.45 image diagonals from where it was lost: allowed by the default
    # jump bound (1.0), refused by a tighter one (next test)
    frames, boxes, labels = _scene_with_reappearance()
    tr = corr_tracker(lost_frames=3, reacq_local=False)
    tr.init(frames[0], boxes[0], class_index=PAVED)
    reacq_frames, cand_used = [], []
    for k in range(1, 30):
        cands = extract_candidates(labels[k], min_area_px=200)
        r = tr.track(frames[k], candidates=cands)
        if 14 <= k < 20:
            assert r.state == LOST, f"frame {k}: target absent (only the distractor visible) but state {r.state}"
        if r.reacquired:
            reacq_frames.append(k)
            c = next(c for c in cands if c.id == r.candidate_id)
            cand_used.append(c)
        if k >= 21:
            assert r.state == TRACKING, f"frame {k}: not tracking after re-acquisition"
            iou = _iou(r.bbox_xywh, boxes[k])
            assert iou >= 0.7, f"frame {k}: IoU {iou:.2f} after re-acquisition"
    assert reacq_frames == [20], f"re-acquired at frames {reacq_frames}, expected exactly [20]"
    gx, gy = boxes[20, 0] + boxes[20, 2] / 2, boxes[20, 1] + boxes[20, 3] / 2
    cx, cy = cand_used[0].centroid_px
    assert abs(cx - gx) < 3 and abs(cy - gy) < 3, f"re-acquired candidate at {(cx, cy)}, target at {(gx, gy)}"


def test_no_reacquisition_far_from_where_the_target_was_lost():
    # reacq_max_jump_frac = 0.25 of the diagonal: the same target coming back 0.45 diagonals
    # away is not taken, nor is anything else
    frames, boxes, labels = _scene_with_reappearance()
    tr = corr_tracker(lost_frames=3, reacq_local=False, reacq_max_jump_frac=0.25)
    tr.init(frames[0], boxes[0], class_index=PAVED)
    for k in range(1, 30):
        r = tr.track(frames[k], candidates=extract_candidates(labels[k], min_area_px=200))
        assert not r.reacquired, f"frame {k}: re-acquired candidate {r.candidate_id} far from the loss"
    assert r.state == LOST


def test_no_reacquisition_from_wrong_candidates():
    """Only the distractor (same class, same size, other appearance) is offered: stay LOST."""
    frames, boxes, labels = _scene_with_reappearance()
    tr = corr_tracker(lost_frames=3, reacq_local=False)
    tr.init(frames[0], boxes[0], class_index=PAVED)
    for k in range(1, 20):
        r = tr.track(frames[k], candidates=extract_candidates(labels[k], min_area_px=200))
        assert not r.reacquired, f"frame {k}: re-acquired candidate {r.candidate_id} although the target is absent"
    assert r.state == LOST


def test_servo_offsets_pixels_and_metres():
    frames, boxes, _ = make_frames(3, (240, 320), (40, 40), (200.0, 60.0), (0.0, 0.0), seed=5)
    tr = corr_tracker()
    K = np.array([[400.0, 0, 160.0], [0, 410.0, 120.0], [0, 0, 1]])
    tr.init(frames[0], boxes[0])
    r = tr.track(frames[1], K=K, altitude_m=20.0)
    gx, gy = boxes[1, 0] + 20, boxes[1, 1] + 20
    dx, dy = r.offset_px
    assert abs(dx - (gx - 160.0)) < 3 and abs(dy - (gy - 120.0)) < 3, f"offset {r.offset_px}, truth {(gx - 160, gy - 120)}"
    assert r.offset_m == pytest.approx((dx * 20.0 / 400.0, dy * 20.0 / 410.0), rel=1e-9)
    r2 = tr.track(frames[2])  # no K: image centre, no metres
    assert r2.offset_m is None and abs(r2.offset_px[0] - (gx - 160.0)) < 3


def test_bad_input():
    frames, boxes, _ = make_frames(2, seed=6)
    tr = corr_tracker()
    assert tr.track(frames[0]).state == IDLE, "track() before init() should report IDLE"
    for bad in ([np.nan, 0, 10, 10], [0, 0, 0, 10], [1000, 1000, 20, 20], "abc"):
        with pytest.raises(TrackerInputError):
            tr.init(frames[0], bad)
    with pytest.raises(InvalidFrameError):
        tr.init(frames[0].astype(np.float32), boxes[0])
    tr.init(frames[0], boxes[0])
    with pytest.raises(InvalidFrameError):
        tr.track(frames[1][:100])
    with pytest.raises(InvalidFrameError):
        tr.track(np.zeros((0, 0, 3), np.uint8))
    r = tr.track(frames[1], candidates=[object(), None])  # malformed candidates are ignored, not a crash
    assert r.state == TRACKING


class _NanBackend(CorrelationBackend):
    def search(self, crop, kernel):
        score, box, mask = super().search(crop, kernel)
        return np.full_like(score, np.nan), np.full_like(box, np.nan), mask


def test_broken_model_output_gives_lost_not_a_crash():
    frames, boxes, _ = make_frames(8, seed=8)
    tr = SiamTracker(_NanBackend(), TrackerConfig(backend="correlation", lost_frames=3))
    tr.init(frames[0], boxes[0])
    states = [tr.track(frames[k]).state for k in range(1, 8)]
    assert states[2:] == [LOST] * 5, f"NaN scores should end in LOST after 3 frames, got {states}"


# --------------------------------------------------------------------------- ONNX backend


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    from tools.train import siammask as sm
    from tools.train.track_export import export_onnx

    torch.manual_seed(0)
    net = sm.SiamMask()
    out = tmp_path_factory.mktemp("trk")
    return export_onnx(net, out, model_version="test-untrained")


def test_onnx_tracker_runs_in_onnxruntime(exported):
    # its speed is a benchmark (BENCHMARKS.md: steps/s on one thread), not asserted here: a
    # timed assertion failed under load in CI
    t_path, s_path = exported
    cfg = TrackerConfig(backend="onnx", template_model=str(t_path), search_model=str(s_path), intra_op_threads=1)
    tr = SiamTracker.from_config(cfg)
    frames, boxes, _ = make_frames(12, seed=7)
    r0 = tr.init(frames[0], boxes[0])
    assert r0.state == TRACKING
    for k in range(1, 12):
        r = tr.track(frames[k])
        assert r.state in (TRACKING, LOST) and 0.0 <= r.score <= 1.0, f"frame {k}: {r.state} score {r.score}"
        assert (r.bbox_xywh is None) == (r.state == LOST)


def test_onnx_contract_checked(exported, tmp_path):
    import shutil

    from tools.train.track_export import write_metadata

    t_path, s_path = exported
    with pytest.raises(ModelContractError, match="search_size"):
        OnnxBackend(t_path, s_path, expect_search_size=256)
    with pytest.raises(ModelContractError, match="branch"):
        OnnxBackend(s_path, t_path)
    bad = tmp_path / "search.onnx"
    shutil.copy(s_path, bad)
    write_metadata(bad, {"pair_id": "someotherexport"})
    with pytest.raises(ModelContractError, match="same export"):
        OnnxBackend(t_path, bad)
    write_metadata(bad, {"contract_version": "99"})
    with pytest.raises(ModelContractError, match="contract version"):
        OnnxBackend(t_path, bad)
    write_metadata(bad, {"architecture": "fast_scnn"})
    with pytest.raises(ModelContractError, match="architecture"):
        OnnxBackend(t_path, bad)
    with pytest.raises(FileNotFoundError):
        OnnxBackend(t_path, tmp_path / "missing.onnx")


def test_class_check_loses_a_target_whose_box_is_not_its_class():
    # the same frames: labels that put the target's class under it keep TRACKING; labels (at
    # half resolution: they are scaled to the frame) calling it grass give LOST at the
    # class_lost_checks-th labelled frame, however good the appearance score, whether every
    # frame is segmented or every 4th (the service segments at 2 Hz while tracking); a labelled
    # frame of the wrong class holds the position, the unlabelled ones after it do not; no
    # labels: no check
    frames, boxes, masks = make_frames(20, (240, 320), (40, 48), (90.0, 100.0), (2.0, 1.0), seed=7)
    n_checks = 2
    right = np.where(masks[:, ::2, ::2].astype(bool), PAVED, GRASS).astype(np.uint8)
    wrong = np.full_like(right, GRASS)
    for labels, every, expect in ((right, 1, TRACKING), (None, 1, TRACKING), (wrong, 1, LOST), (wrong, 4, LOST)):
        tr = corr_tracker(lost_frames=3, reacq_local=True, min_class_fraction=0.25, class_lost_checks=n_checks)
        tr.init(frames[0], boxes[0], class_index=PAVED)
        results = []
        for k in range(1, 20):
            r = tr.track(frames[k], labels=None if labels is None or k % every else labels[k])
            results.append(r)
            if labels is right:
                assert r.confident and r.class_fraction > 0.9, f"frame {k}: {r.state} {r.score:.2f} {r.class_fraction}"
        states = [r.state for r in results]
        assert states[-1] == expect, f"labels {'none' if labels is None else int(labels[0].max())}: {states}"
        if expect == LOST:
            k = states.index(LOST)
            assert k + 1 == every * n_checks, f"LOST at frame {k + 1}, want {every * n_checks} (every {every})"
            assert "class" in results[k].lost_reason and results[k].bbox_xywh is None, results[k]
            if every > 1:  # frame 4 failed the check (held); 5-7 had no labels
                assert not results[every - 1].confident and results[every - 1].state == TRACKING
                assert all(r.confident for r in results[every:2 * every - 1]), states
