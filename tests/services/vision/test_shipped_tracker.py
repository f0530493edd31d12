"""The shipped tracker (siammask_*.onnx in onnxruntime, the vision service's settings) on
simulator renders of the CI world's 12 m paved pad from 25 m, with the shipped segmentation
model's labels for the class check and the candidates, as the vision service runs them:

- the pad drifting through the view is followed (IoU with the pad's true box);
- the vehicle flies off until the pad leaves the view: LOST within `lost_frames` frames of the
  pad's last frame, and no confident box while it is gone (without the class check this model
  kept scoring ~0.97 on plain grass and stayed TRACKING: SiamMask's known failure);
- the vehicle comes back: re-acquired from a candidate, and said so, on the pad again.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("onnxruntime")

from services.vision.candidates import extract_candidates  # noqa: E402
from services.vision.segmenter import Segmenter  # noqa: E402
from services.vision.service import SegmentationConfig, TrackerSettings  # noqa: E402
from services.vision.tracker import LOST, TRACKING, SiamTracker, TrackerConfig  # noqa: E402
from shared_schema.classes import PAVED  # noqa: E402
from tools.eval_tracker import iou_xywh  # noqa: E402

ALT_M = 25.0
YAW = 0.4  # rad: the pad is turned in the image, its axis-aligned box 58% pad


def _path(k: int) -> tuple[float, float]:
    """Vehicle x, y (world m) at frame k: over the pad (centre 8, 2) drifting, then off east to
    x = 40 (the pad out of view from frame 24), then back over it from frame 35."""
    if k < 20:
        return 4.0 + 0.25 * k, 0.15 * k
    if k < 35:
        return min(9.0 + 4.0 * (k - 19), 40.0), 3.0
    return 10.0 - 0.2 * (k - 35), 4.0 - 0.1 * (k - 35)


@pytest.fixture(scope="module")
def sequence():
    from tools.sim.camera import Camera
    from tools.sim.dataset import _load, body_pose, mask_bbox
    from tools.sim.world import SimWorld

    scn = _load("ci_pad", 3, {})
    world, cam = SimWorld(scn), Camera.from_config(scn.camera, seed=scn.seed)
    seg = Segmenter(SegmentationConfig().model, intra_op_threads=1)
    out = []
    for k in range(50):
        x, y = _path(k)
        T = body_pose(x, y, float(world.height_at(x, y)) + ALT_M, YAW, 0.0, 0.0) @ cam.T_body_camera
        fr = cam.render(world, T, stamp_ns=k * 100_000_000)
        out.append((fr.rgb, mask_bbox(fr.labels == PAVED), seg.segment(fr.rgb)))
    return out


def _tracker() -> SiamTracker:
    tc = TrackerSettings()  # the vision service's defaults, the class check with them
    assert tc.options.get("min_class_fraction", 0) > 0, "the shipped settings have no class check"
    return SiamTracker.from_config(TrackerConfig.from_dict({"template_model": tc.template_model,
                                                            "search_model": tc.search_model,
                                                            "intra_op_threads": 1, **tc.options}))


def _iou(a, b) -> float:
    return float(iou_xywh(np.asarray(a, float)[None], np.asarray(b, float)[None])[0])


def test_shipped_tracker_follows_loses_and_reacquires_the_pad(sequence):
    tr = _tracker()
    rgb0, box0, _ = sequence[0]
    tr.init(rgb0, box0, class_index=PAVED, altitude_m=ALT_M)
    gone = [k for k, (_, box, _) in enumerate(sequence) if box is None]
    assert gone and gone[0] == 24 and gone[-1] == 34, f"the path should hide the pad in frames 24-34, not {gone}"
    n_lost = tr.cfg.lost_frames
    res = {}
    for k in range(1, len(sequence)):
        rgb, box, labels = sequence[k]
        cands = extract_candidates(labels, min_area_px=SegmentationConfig().min_area_px)
        res[k] = r = tr.track(rgb, candidates=cands, altitude_m=ALT_M, labels=labels)
        if box is None:
            assert not r.confident, f"frame {k}: the pad is out of view but the tracker is confident ({r.score:.2f})"
        if r.state == LOST:
            assert r.bbox_xywh is None, f"frame {k}: LOST with a box"
    ious = [_iou(res[k].bbox_xywh, sequence[k][1]) for k in range(1, 20)]
    assert all(res[k].state == TRACKING and res[k].confident for k in range(1, 20)), \
        [(k, res[k].state, round(res[k].score, 2), res[k].class_fraction) for k in range(1, 20)]
    assert min(ious) >= 0.5 and np.mean(ious) >= 0.6, f"IoU on the drifting pad: min {min(ious):.2f}, mean {np.mean(ious):.2f}"
    first_lost = next((k for k in range(20, 35) if res[k].state == LOST), None)
    assert first_lost is not None and first_lost <= 24 + n_lost, \
        f"LOST at frame {first_lost}, the pad left the view at 24: {[(k, res[k].state, round(res[k].score, 2)) for k in range(20, 35)]}"
    assert "class" in res[first_lost].lost_reason or "left the view" in res[first_lost].lost_reason, res[first_lost].lost_reason
    back = [k for k in range(35, len(sequence)) if res[k].reacquired]
    assert back and back[0] <= 36, f"re-acquired at {back}, the pad is back from frame 35"
    assert res[back[0]].candidate_id is not None, "re-acquisition should come from a candidate"
    after = [_iou(res[k].bbox_xywh, sequence[k][1]) for k in range(back[0], len(sequence))]
    assert all(res[k].state == TRACKING for k in range(back[0], len(sequence)))
    assert min(after) >= 0.5, f"IoU after re-acquisition: min {min(after):.2f}"


def test_tracker_options_given_in_a_config_keep_the_other_defaults():
    # a config that sets only lost_score must not turn the class check off with it
    tc = TrackerSettings(options={"lost_score": 0.9})
    assert tc.options == {"lost_score": 0.9, "min_class_fraction": 0.25}
    assert TrackerSettings(options={"min_class_fraction": 0.0}).options["min_class_fraction"] == 0.0
