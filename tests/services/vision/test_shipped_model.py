"""The shipped segmentation model on views it was not trained on: the simulator's
water_near_paved quay (a world absent from the training data), seen straight down from the
altitudes of a landing. The final descent re-tests the chosen site in the map these labels make,
so the landable ground under the vehicle must keep its class down to 4 m: the first shipped
model called this quay sand on 57-67% of the pixels from 4-6 m, which aborted eight descents in
a row in the 30-trial evaluation. Real onnxruntime on the shipped file, real renders.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("onnxruntime")

from services.vision.segmenter import Segmenter  # noqa: E402
from services.vision.service import SegmentationConfig  # noqa: E402
from shared_schema.classes import CLASS_NAMES, PAVED  # noqa: E402


@pytest.fixture(scope="module")
def quay():
    from tools.sim.camera import Camera
    from tools.sim.dataset import _load, body_pose
    from tools.sim.world import SimWorld

    scn = _load("water_near_paved", 122, {})
    return SimWorld(scn), Camera.from_config(scn.camera, seed=scn.seed), body_pose


@pytest.fixture(scope="module")
def segmenter():
    return Segmenter(SegmentationConfig().model, intra_op_threads=1)


@pytest.mark.parametrize("alt_m", [4.0, 6.0, 9.0, 15.0, 30.0])
def test_paved_quay_keeps_its_class_from_every_landing_altitude(quay, segmenter, alt_m):
    world, cam, body_pose = quay
    x, y = 5.2, 0.3  # on the quay, 3.7 m from the water
    T = body_pose(x, y, float(world.height_at(x, y)) + alt_m, 0.3, 0.0, 0.0) @ cam.T_body_camera
    frame = cam.render(world, T, stamp_ns=1_000_000_000)
    pred = segmenter.segment(frame.rgb)
    truth = frame.labels
    agree = float((pred == truth).mean())
    on_paved = truth == PAVED
    paved_kept = float((pred[on_paved] == PAVED).mean())
    counts = np.bincount(pred[on_paved], minlength=len(CLASS_NAMES)) / max(1, on_paved.sum())
    called = {CLASS_NAMES[i]: round(float(c), 2) for i, c in enumerate(counts) if c > 0.02}
    assert on_paved.mean() > 0.15, "the view must hold the quay"
    assert paved_kept >= 0.8 and agree >= 0.8, (
        f"{alt_m} m: {paved_kept:.0%} of the quay's pixels labelled paved (called {called}), "
        f"{agree:.0%} of all pixels right")
