"""The ground lock on the simulator's camera: a descent onto a pad, measured against the truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from services.vision.ground_lock import GroundLock, GroundLockSettings
from tools.sim.camera import Camera
from tools.sim.scenario import load_scenario
from tools.sim.world import SimWorld, make_pose

SCENARIOS = Path(__file__).resolve().parents[3] / "tools" / "sim" / "scenarios"
PAD = np.array([8.0, 2.0])  # ci_pad's 12 x 12 m pad


@pytest.fixture(scope="module")
def pad_world() -> SimWorld:
    return SimWorld(load_scenario(SCENARIOS / "ci_pad.toml"))


def _descent(world: SimWorld, seed: int, top_m: float = 6.0, bottom_m: float = 0.5, att_err_rad: float = 0.002,
             rectify: bool = True):
    """Fly down over the pad wandering like a vehicle on a walking estimate; returns rows of
    (height, truth camera xy, lock result) and the lock."""
    cam = Camera(seed=seed)
    rng = np.random.default_rng(seed)
    lock = GroundLock(cam.info.K, (cam.info.width, cam.info.height), cam.info.D)
    g = float(world.height_at(*PAD))
    xy, v, h, t = PAD.copy(), np.zeros(2), top_m, 0.0
    rows = []
    while h > bottom_m:
        h -= (1.0 if h > 2.5 else 0.3) * 0.1
        t += 0.1
        v = 0.9 * v + rng.normal(0, 0.03, 2)
        xy = xy + v * 0.1
        T = make_pose((xy[0], xy[1], g + h), (rng.normal(0, 0.03), rng.normal(0, 0.03), 0.3))
        frame = cam.render_from_body(world, T, stamp_ns=int(t * 1e9))
        T_cam = T @ cam.T_body_camera
        R_err = make_pose((0, 0, 0), rng.normal(0, att_err_rad, 3))[:3, :3]  # the attitude as telemetry has it
        R = R_err @ T_cam[:3, :3] if rectify else make_pose((0, 0, 0), (np.pi, 0, 0))[:3, :3]
        rows.append((T_cam[2, 3] - g, T_cam[:2, 3].copy(), lock.update(frame.rgb, R, int(t * 1e9))))
    return rows, lock


def _track(rows):
    """The lock's camera xy at each LOCKED frame (anchor nadir point + offset x true height), the truth."""
    est, truth, anchor = [], [], None
    for h, xy, r in rows:
        if r.state != "LOCKED":
            continue
        if anchor is None or r.anchor_seq != anchor[0]:
            assert np.allclose(r.offset_h, 0) and r.scale == 1.0, "a chain starts at its anchor"
            anchor = (r.anchor_seq, xy)
        est.append(anchor[1] + r.offset_h * h)
        truth.append(xy)
    return np.array(est), np.array(truth)


@pytest.mark.parametrize("seed", [1, 2])
def test_the_lock_follows_the_camera_down_onto_the_pad(pad_world, seed):
    rows, lock = _descent(pad_world, seed)
    est, truth = _track(rows)
    moved = float(np.linalg.norm(truth[-1] - truth[0]))
    err = np.linalg.norm(est - truth, axis=1)
    assert moved > 0.15, f"the camera wandered only {moved:.2f} m: the test would not tell"
    assert len(est) >= 0.8 * len(rows), f"{len(rows) - len(est)} of {len(rows)} frames lost"
    chains = {r.anchor_seq for _, _, r in rows if r.state == "LOCKED"}
    assert len(chains) <= 2, f"{len(chains)} chains from 6 m to the ground (a chain breaks after 10 lost frames)"
    assert err[-1] < 0.03 and err.max() < 0.06, f"lock error at the bottom {err[-1]:.3f} m, worst {err.max():.3f} m " \
                                                f"(the camera moved {moved:.2f} m)"
    last = next(r for _, _, r in reversed(rows) if r.state == "LOCKED")
    h0 = next(h for h, _, r in rows if r.state == "LOCKED" and r.anchor_seq == last.anchor_seq)  # its anchor's
    h1 = next(h for h, _, r in reversed(rows) if r.state == "LOCKED")
    assert last.scale == pytest.approx(h0 / h1, rel=0.05), "the scale is the chain's height ratio"
    assert 3 <= last.keyframes <= 40


def test_the_attitude_is_taken_out(pad_world):
    # the same descent with the rectification given a wrong (level) attitude: the 1.7 deg tilts
    # then read as metres of motion, so the error must be much larger than with it
    rows, _ = _descent(pad_world, 3, top_m=4.0, bottom_m=2.0, rectify=False)
    est, truth = _track(rows)
    bad = np.linalg.norm(est - truth, axis=1).max() if len(est) else np.inf
    rows, _ = _descent(pad_world, 3, top_m=4.0, bottom_m=2.0)
    est, truth = _track(rows)
    good = np.linalg.norm(est - truth, axis=1).max()
    assert good < 0.03 and bad > 3 * good, f"with attitude {good:.3f} m, without {bad:.3f} m"


def test_a_featureless_view_is_lost_and_the_chain_anchors_anew():
    K = np.array([[300.0, 0, 211.5], [0, 300.0, 119.5], [0, 0, 1]])
    s = GroundLockSettings(reanchor_after=3)
    lock = GroundLock(K, (424, 240), settings=s)
    down = make_pose((0, 0, 0), (np.pi, 0, 0))[:3, :3]  # camera z along map -z
    rng = np.random.default_rng(0)
    tex = (rng.random((240, 424)) * 255).astype(np.uint8)
    import cv2
    tex = cv2.GaussianBlur(tex, (0, 0), 1.5)
    tex = cv2.normalize(tex, None, 0, 255, cv2.NORM_MINMAX)
    first = lock.update(tex, down, 1)
    assert first.state == "LOCKED" and first.anchor_seq == 1 and np.allclose(first.offset_h, 0)
    shifted = np.roll(tex, 6, axis=1)  # the ground moved 6 px right: the camera moved west
    r = lock.update(shifted, down, 2)
    assert r.state == "LOCKED" and r.offset_h[0] == pytest.approx(-6 / 300.0, abs=0.002), r
    assert r.offset_h[1] == pytest.approx(0.0, abs=0.002)
    grey = np.full((240, 424), 128, np.uint8)
    for k in range(3):
        r = lock.update(grey, down, 3 + k)
        assert r.state == "LOST" and r.why == "no_texture" and r.offset_h is None
    r = lock.update(tex, down, 10)
    assert r.state == "LOCKED" and r.anchor_seq == 2 and r.anchor_stamp_ns == 10, "a broken chain anchors anew"
    # bad input: a clear reason, never an exception
    assert lock.update(tex[:100], down, 11).why == "bad_input"
    assert lock.update(tex, np.full((3, 3), np.nan), 12).why == "bad_input"
    assert lock.update(tex, np.eye(3), 13).why == "not_looking_down"  # camera z along map +z
    with pytest.raises(ValueError):
        GroundLockSettings(rekey_scale=0.9)
