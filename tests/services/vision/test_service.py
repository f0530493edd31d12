"""The vision service on a real bus: a frame on sensors/camera/image becomes a mask and candidates."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import cv2
import numpy as np
import pytest
from support.toy_models import bright_is_paved_model

from services.runtime import Bus, Fifo, open_session
from services.vision.service import VisionConfig, VisionService
from shared_schema import Keys
from shared_schema import messages as m
from shared_schema.classes import GRASS, PAVED
from shared_schema.keys import CAMERA_IMAGE, VISION_CANDIDATES, VISION_MASK, VISION_PREVIEW

H, W = 96, 128
K = np.array([[100.0, 0, W / 2], [0, 100.0, H / 2], [0, 0, 1]])


def _frame(seq: int, x0=40, y0=30, side=32):
    img = np.full((H, W, 3), (40, 90, 40), np.uint8)  # dark: grass by the toy rule
    img[y0:y0 + side, x0:x0 + side] = (200, 200, 200)  # bright: paved
    info = m.CameraInfo(W, H, K, np.zeros(5))
    return img, m.CameraImage(stamp_ns=1_000_000 * seq, seq=seq, encoding="rgb8", data=img, jpeg=None, info=info)


@pytest.fixture
def vision(tmp_path, client_settings):
    model = bright_is_paved_model(tmp_path / "toy.onnx", H, W)
    cfg = VisionConfig(vehicle_id="v1", zenoh=client_settings,
                       segmentation={"model": str(model), "intra_op_threads": 1, "min_area_px": 50},
                       tracker={"enabled": False}, preview={"rate_hz": 20.0, "width": 64})
    svc = VisionService(cfg)
    t = threading.Thread(target=svc.run, daemon=True)
    t.start()
    yield svc
    svc.request_stop()
    t.join(timeout=5)
    assert not t.is_alive(), "vision did not stop within 5 s"


def test_frame_becomes_mask_candidates_and_preview(vision, client_settings):
    keys = Keys("v1")
    with open_session(client_settings) as s:
        bus = Bus(s, keys)
        masks, cands, previews = Fifo(), Fifo(), Fifo()
        bus.subscribe(VISION_MASK, masks.put)
        bus.subscribe(VISION_CANDIDATES, cands.put)
        bus.subscribe(VISION_PREVIEW, previews.put)
        pub = bus.publisher(CAMERA_IMAGE)
        deadline = time.monotonic() + 20
        mask = None
        seq = 0
        while mask is None and time.monotonic() < deadline:  # until the service is up and subscribed
            seq += 1
            img, frame = _frame(seq)
            pub.put(frame)
            mask = masks.take(0.5)
        assert mask is not None, "no mask within 20 s"
        labels = mask.labels()
        expect = np.where(img.max(axis=2) >= 128, PAVED, GRASS)
        assert labels.shape == (H, W)
        assert (labels == expect).mean() == 1.0, "mask differs from the model's known rule"
        assert mask.stamp_ns == frame.stamp_ns and mask.seq == frame.seq, "mask not stamped with its frame"
        c = cands.take(5.0)
        assert c is not None and c.seq == mask.seq
        paved = [x for x in c.candidates if x.class_id == PAVED]
        assert len(paved) == 1, [x.class_id for x in c.candidates]
        x, y, w, h = paved[0].bbox_xywh.tolist()
        assert abs(x - 40) <= 2 and abs(y - 30) <= 2 and abs(w - 32) <= 3 and abs(h - 32) <= 3, (x, y, w, h)
        assert abs(paved[0].area_px - 32 * 32) <= 0.1 * 32 * 32
        p = previews.take(5.0)
        assert p is not None
        jpg = cv2.imdecode(np.frombuffer(p.jpeg, np.uint8), cv2.IMREAD_COLOR)
        assert jpg is not None and jpg.shape[1] == 64


def test_bad_frames_are_dropped_and_counted(vision, client_settings):
    keys = Keys("v1")
    with open_session(client_settings) as s:
        bus = Bus(s, keys)
        masks = Fifo()
        bus.subscribe(VISION_MASK, masks.put)
        pub = bus.publisher(CAMERA_IMAGE)
        info = m.CameraInfo(W, H, K, np.zeros(5))
        deadline = time.monotonic() + 20
        while masks.take(0.3) is None and time.monotonic() < deadline:
            pub.put(_frame(1)[1])
        assert time.monotonic() < deadline, "service never came up"
        masks.drain()
        bad_jpeg = m.CameraImage(stamp_ns=5, seq=900, encoding="jpeg", data=None, jpeg=b"\xff\xd8garbage", info=info)
        pub.put(bad_jpeg)
        time.sleep(0.3)
        # a frame whose size disagrees with the model's own input is resized, not refused; a frame
        # whose pixels disagree with its CameraInfo is refused by the codec and never arrives
        s.put(keys.topic(CAMERA_IMAGE), b"\x00not msgpack")
        time.sleep(0.3)
        pub.put(_frame(901)[1])
        ok = masks.take(5.0)
        assert ok is not None and ok.seq == 901, "service stopped producing masks after bad input"
        drops = vision.stats.snapshot()[1]
        assert drops.get("corrupt_frame") == 1, drops
        assert drops.get("decode:sensors/camera/image") == 1, drops


def test_missing_or_mismatched_model_stops_start(tmp_path, router_endpoint, subprocess_env):
    cfg = tmp_path / "vision.toml"
    bad = bright_is_paved_model(tmp_path / "bad.onnx", H, W, digest="0000000000000000")
    for model, needle in [(tmp_path / "nope.onnx", "not found"), (bad, "class table")]:
        cfg.write_text(f'[zenoh]\nconnect = ["{router_endpoint}"]\n[segmentation]\nmodel = "{model}"\n'
                       '[tracker]\nenabled = false\n')
        r = subprocess.run([sys.executable, "-m", "services.runtime.cli", "run", "vision", "--config", str(cfg)],
                           env=subprocess_env, capture_output=True, text=True, timeout=60)
        assert r.returncode == 1, r.stderr[-2000:]
        assert needle in r.stderr, r.stderr[-2000:]


def _tracking_vision(tmp_path, client_settings, vehicle_id):
    """A running vision service with the toy segmenter and the correlation tracker (the logic,
    not the learned model); the caller stops it."""
    model = bright_is_paved_model(tmp_path / "toy.onnx", H, W)
    cfg = VisionConfig(vehicle_id=vehicle_id, zenoh=client_settings,
                       segmentation={"model": str(model), "intra_op_threads": 1, "min_area_px": 50,
                                     "rate_hz_while_tracking": 5.0},
                       # the correlation backend's own score scale and no class check (the
                       # service's defaults are tuned to the shipped SiamMask model)
                       tracker={"options": {"backend": "correlation", "lost_frames": 3, "lost_score": 0.3,
                                            "min_class_fraction": 0.0}}, preview={"rate_hz": 0.0})
    svc = VisionService(cfg)
    th = threading.Thread(target=svc.run, daemon=True)
    th.start()
    return svc, th


def test_track_request_follows_the_area_and_reports_lost(tmp_path, client_settings):
    """Tracking through the service (correlation backend: the logic, not the learned model)."""
    from shared_schema.keys import FLIGHT_TRACK_REQUEST, VISION_TRACK

    svc, th = _tracking_vision(tmp_path, client_settings, "v2")
    keys = Keys("v2")
    rng = np.random.default_rng(0)
    texture = rng.integers(150, 255, (24, 24, 3), dtype=np.uint8)  # a textured pad, so correlation has something to hold

    def frame(seq, x0, y0, present=True):
        img = np.full((H, W, 3), (40, 90, 40), np.uint8)
        img += rng.integers(0, 20, img.shape, dtype=np.uint8)
        if present:
            img[y0:y0 + 24, x0:x0 + 24] = texture
        return m.CameraImage(stamp_ns=10_000_000 * seq, seq=seq, encoding="rgb8", data=img, jpeg=None,
                             info=m.CameraInfo(W, H, K, np.zeros(5)))

    try:
        with open_session(client_settings) as s:
            bus = Bus(s, keys)
            cands, tracks = Fifo(), Fifo(1000)
            bus.subscribe(VISION_CANDIDATES, cands.put)
            bus.subscribe(VISION_TRACK, tracks.put)
            pub, req = bus.publisher(CAMERA_IMAGE), bus.publisher(FLIGHT_TRACK_REQUEST)
            c = None
            deadline = time.monotonic() + 20
            while c is None and time.monotonic() < deadline:
                pub.put(frame(1, 30, 30))
                c = cands.take(0.5)
            assert c is not None, "service never answered"
            pad = next(x for x in c.candidates if x.class_id == PAVED)
            req.put(m.TrackRequest(stamp_ns=1, request_id=7, source="test", candidates_seq=c.seq, candidate_id=pad.id,
                                   bbox_xywh=None))
            time.sleep(0.3)
            errs = []
            for k in range(2, 30):  # the pad moves 1 px right and down per frame
                x0 = y0 = 30 + k
                pub.put(frame(k, x0, y0))
                t = tracks.take(2.0)
                assert t is not None, f"no track for frame {k}"
                assert t.request_id == 7 and t.state == "TRACKING", (k, t.state)
                cx, cy = x0 + 12, y0 + 12
                expect = np.array([cx - K[0, 2], cy - K[1, 2]])
                errs.append(np.linalg.norm(t.offset_px - expect))
                time.sleep(0.02)
            assert max(errs) <= 3.0, f"servo offset off by up to {max(errs):.1f} px"
            states = []
            for k in range(30, 40):  # the pad is gone
                pub.put(frame(k, 0, 0, present=False))
                t = tracks.take(2.0)
                states.append(t.state)
                if t.state == "LOST":
                    assert t.bbox_xywh is None and t.offset_px is None, "a LOST track carries a box"
                time.sleep(0.02)
            assert "LOST" in states[:6], f"not LOST within 6 frames: {states}"
            lost = [i for i, st in enumerate(states) if st == "LOST"]
            assert all(st == "LOST" for st in states[lost[0]:]), states
    finally:
        svc.request_stop()
        th.join(timeout=5)


@pytest.mark.parametrize("with_box", [False, True], ids=["id", "id_and_box"])
def test_track_request_names_the_region_of_its_own_frame(tmp_path, client_settings, with_box):
    """Candidate ids are ranks within one frame. A request naming (seq, id) of an older frame
    starts on that region as it is now, not on whatever holds the same id in the newest frame.
    The flight service sends the candidate's box too: the candidate still comes first, so the
    tracker gets its class (for the class check)."""
    from shared_schema.keys import FLIGHT_TRACK_REQUEST, VISION_TRACK

    svc, th = _tracking_vision(tmp_path, client_settings, "v3")
    rng = np.random.default_rng(1)
    small_tex = rng.integers(150, 255, (20, 20, 3), dtype=np.uint8)
    big_tex = rng.integers(150, 255, (34, 34, 3), dtype=np.uint8)

    def frame(seq, pads):
        img = np.full((H, W, 3), (40, 90, 40), np.uint8)
        img += rng.integers(0, 20, img.shape, dtype=np.uint8)
        for tex, x0, y0 in pads:
            img[y0:y0 + tex.shape[0], x0:x0 + tex.shape[1]] = tex
        return m.CameraImage(stamp_ns=10_000_000 * seq, seq=seq, encoding="rgb8", data=img, jpeg=None,
                             info=m.CameraInfo(W, H, K, np.zeros(5)))

    def paved(c):
        return [x for x in c.candidates if x.class_id == PAVED]

    try:
        with open_session(client_settings) as s:
            bus = Bus(s, Keys("v3"))
            cands, tracks = Fifo(100), Fifo(1000)
            bus.subscribe(VISION_CANDIDATES, cands.put)
            bus.subscribe(VISION_TRACK, tracks.put)
            pub, req = bus.publisher(CAMERA_IMAGE), bus.publisher(FLIGHT_TRACK_REQUEST)
            first = None
            deadline = time.monotonic() + 20
            while first is None and time.monotonic() < deadline:  # only the small pad in view
                pub.put(frame(1, [(small_tex, 10, 10)]))
                first = cands.take(0.5)
            assert first is not None, "service never answered"
            (small,) = paved(first)
            # the next frame: the small pad moved 2 px, a larger pad came into view and ranks first
            pub.put(frame(2, [(small_tex, 12, 12), (big_tex, 80, 40)]))
            second = cands.take(5.0)
            while second is not None and second.seq != 2:
                second = cands.take(5.0)
            assert second is not None
            same_id = next(x for x in second.candidates if x.id == small.id)
            assert same_id.bbox_xywh[0] > 60, "precondition: the id now names the other pad"
            req.put(m.TrackRequest(stamp_ns=1, request_id=9, source="test", candidates_seq=first.seq,
                                   candidate_id=small.id,
                                   bbox_xywh=np.asarray(small.bbox_xywh, float) if with_box else None))
            time.sleep(0.3)
            centres = []
            for k in range(3, 15):  # both pads in view; the small one drifts 1 px per frame
                x0 = 12 + k
                pub.put(frame(k, [(small_tex, x0, 12), (big_tex, 80, 40)]))
                t = tracks.take(2.0)
                assert t is not None, f"no track for frame {k}"
                assert t.request_id == 9 and t.state == "TRACKING", (k, t.state)
                cx = t.offset_px[0] + K[0, 2]
                centres.append(cx - (x0 + 10))
                time.sleep(0.02)
            assert max(abs(e) for e in centres) <= 3.0, f"not on the small pad: x errors {centres}"
    finally:
        svc.request_stop()
        th.join(timeout=5)
    assert svc.stats.counters.get("track_request_matched", 0) == 1, svc.stats.snapshot()
    assert svc.tracker.class_index == PAVED


def test_candidate_history_resolves_by_frame():
    from services.vision.candidates import Candidate
    from services.vision.service import CandidateHistory

    def cand(i, cls, x, y, side=20):
        return Candidate(id=i, class_index=cls, class_name="", area_px=side * side, area_m2=None,
                         centroid_px=(x + side / 2, y + side / 2), bbox_xywh=(x, y, side, side),
                         rotated_rect=((x + side / 2, y + side / 2), (side, side), 0.0), compactness=1.0, score=1.0)

    h = CandidateHistory(2)
    assert h.resolve(1, 0) == (None, "unknown_target")
    h.add(1, [cand(0, PAVED, 10, 10), cand(1, GRASS, 60, 10)])
    assert h.resolve(1, 1)[0].class_index == GRASS
    h.add(2, [cand(0, GRASS, 62, 12), cand(1, PAVED, 13, 11)])
    c, how = h.resolve(1, 0)  # the paved pad of frame 1 is id 1 in frame 2
    assert how == "matched" and c.id == 1 and c.bbox_xywh == (13, 11, 20, 20)
    h.add(3, [cand(0, GRASS, 62, 12)])  # the pad left the view: frame 2's box as it was
    c, how = h.resolve(2, 1)
    assert how == "old_box" and c.bbox_xywh == (13, 11, 20, 20)
    assert h.resolve(1, 0) == (None, "stale_candidates")  # only 2 sets held
    assert h.resolve(3, 5) == (None, "unknown_target")
    assert h.resolve(None, 0)[0].class_index == GRASS  # no seq: the newest set


def test_ground_lock_request_measures_the_cameras_motion_over_the_ground(tmp_path, client_settings):
    """flight/ground_lock_request -> vision/ground_lock on a real bus: a textured ground shifted by
    known pixels in a level view (attitude from flight/telemetry, mount from the calibration)."""
    from pathlib import Path

    from services.runtime.calibration import load_calibration
    from shared_schema.keys import FLIGHT_GROUND_LOCK_REQUEST, FLIGHT_TELEMETRY, VISION_GROUND_LOCK

    calib = Path(__file__).resolve().parents[3] / "deploy" / "calibration" / "sim_uav.toml"
    R_body_camera = load_calibration(str(calib)).matrix("T_body_camera")[:3, :3]
    model = bright_is_paved_model(tmp_path / "toy.onnx", H, W)
    cfg = VisionConfig(vehicle_id="v5", zenoh=client_settings, calibration=str(calib),
                       segmentation={"model": str(model), "intra_op_threads": 1}, tracker={"enabled": False},
                       preview={"rate_hz": 0.0})
    svc = VisionService(cfg)
    th = threading.Thread(target=svc.run, daemon=True)
    th.start()
    w, h, f = 320, 240, 250.0
    Kb = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])
    rng = np.random.default_rng(3)
    ground = cv2.GaussianBlur((rng.random((h + 80, w + 80)) * 255).astype(np.uint8), (0, 0), 2.0)
    ground = cv2.normalize(ground, None, 0, 255, cv2.NORM_MINMAX)

    def frame(seq, dx):  # the ground seen shifted dx px along image x
        g = ground[40:40 + h, 40 - dx:40 - dx + w]
        img = np.repeat(g[:, :, None], 3, axis=2).copy()
        return m.CameraImage(stamp_ns=1_000_000_000 + 100_000_000 * seq, seq=seq, encoding="rgb8", data=img,
                             jpeg=None, info=m.CameraInfo(w, h, Kb, np.zeros(5)))

    def telemetry(seq):  # level, at the frame's time
        return m.Telemetry(stamp_ns=1_000_000_000 + 100_000_000 * seq, position_m=np.array([0, 0, 5.0]),
                           velocity_mps=np.zeros(3), quat_xyzw=np.array([0, 0, 0, 1.0]), armed=True, in_air=True,
                           landed_state="IN_AIR", flight_mode="OFFBOARD", battery_remaining=0.8,
                           latitude_deg=float("nan"), longitude_deg=float("nan"), altitude_amsl_m=float("nan"))

    try:
        with open_session(client_settings) as s:
            bus = Bus(s, Keys("v5"))
            locks = Fifo(1000)
            bus.subscribe(VISION_GROUND_LOCK, locks.put)
            cam, tel, req = bus.publisher(CAMERA_IMAGE), bus.publisher(FLIGHT_TELEMETRY), \
                bus.publisher(FLIGHT_GROUND_LOCK_REQUEST)
            time.sleep(0.5)
            cam.put(frame(0, 0))  # before any request: no lock output
            time.sleep(0.5)
            assert locks.take(0.2) is None
            req.put(m.GroundLockRequest(stamp_ns=1, request_id=3, source="test"))
            time.sleep(0.3)
            cam.put(frame(1, 0))  # no telemetry yet: no attitude
            r = locks.take(5.0)
            assert r is not None and r.state == "LOST" and r.why == "no_attitude", r
            got = []
            for k in range(2, 10):
                tel.put(telemetry(k - 1))
                tel.put(telemetry(k + 1))
                time.sleep(0.1)
                cam.put(frame(k, 3 * (k - 2)))  # 3 px per frame
                r = locks.take(5.0)
                assert r is not None and r.request_id == 3, r
                got.append(r)
            assert all(r.state == "LOCKED" for r in got), [(r.state, r.why) for r in got]
            assert len({r.anchor_seq for r in got}) == 1 and np.allclose(got[0].offset_h, 0)
            for k, r in enumerate(got):  # the ground moved +3k px along image x: the camera -3k px
                d_cam = np.array([-3.0 * k / f, 0.0, 0.0])
                expect = (R_body_camera @ d_cam)[:2]  # level body: map = body
                assert np.allclose(r.offset_h, expect, atol=0.002), (k, r.offset_h, expect)
                assert r.scale == pytest.approx(1.0, abs=0.01)
            req.put(m.GroundLockRequest(stamp_ns=2, request_id=3, source="test", stop=True))
            time.sleep(0.3)
            cam.put(frame(20, 0))
            time.sleep(0.5)
            assert locks.take(0.3) is None, "no lock output after the stop"
    finally:
        svc.request_stop()
        th.join(timeout=5)
