"""Helpers for the ground-station tests (imported by conftest.py and the tests). A fake vehicle on a real bus: every message kind the ground station shows, republished at 10 Hz
(Zenoh keeps no history, so a late subscriber still sees each within 0.1 s), liveliness tokens of
three services, and a subscriber on gcs/command/** that records what arrives."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import cv2
import numpy as np
import pytest

from shared_schema import Keys
from shared_schema import keys as K
from shared_schema.messages import (
    Candidate,
    Candidates,
    FlightState,
    Health,
    LandingSite,
    LandingSites,
    MapSnapshot,
    Odometry,
    OperatorCommand,
    Preview,
    RotatedRect,
    Telemetry,
    Track,
)

VEHICLE = "uav7"
SERVICES = ("flight", "mapping", "vision")
PHASE = "SELECT"
REASON = "site 0 proposed, waiting for the operator"
TARGET = np.array([12.0, -4.0, 0.1])
MAP_COLOURS_CLASS = 3  # grass
# the autopilot's position runs along this segment (10 steps, then starts over): a trajectory to draw
PATH_START, PATH_END, PATH_STEPS = np.array([-5.0, -8.0, 25.0]), np.array([3.0, 2.0, 25.0]), 10


def path_point(i: int) -> np.ndarray:
    return PATH_START + (PATH_END - PATH_START) * ((i % (PATH_STEPS + 1)) / PATH_STEPS)


def on_path(p, tol_m: float = 1e-3) -> bool:
    """Whether point p lies on the segment PATH_START..PATH_END."""
    d = PATH_END - PATH_START
    u = float(np.dot(np.asarray(p) - PATH_START, d) / np.dot(d, d))
    return -1e-9 <= u <= 1 + 1e-9 and float(np.linalg.norm(PATH_START + u * d - p)) <= tol_m


def make_map() -> MapSnapshot:
    """A 40 x 30 m field at 0.25 m: grass with a paved strip (x in [10, 14]) and a building block."""
    xs, ys = np.meshgrid(np.arange(-10, 30, 0.25), np.arange(-15, 15, 0.25))
    pts = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], axis=1).astype(np.float32)
    labels = np.full(len(pts), MAP_COLOURS_CLASS, np.uint8)
    labels[(pts[:, 0] >= 10) & (pts[:, 0] < 14)] = 1
    labels[(pts[:, 0] > 20) & (pts[:, 1] > 5)] = 7
    return MapSnapshot(stamp_ns=time.time_ns(), voxel_size_m=0.25, points=pts, labels=labels,
                       confidence=np.full(len(pts), 0.9, np.float32))


def make_preview() -> tuple[Preview, np.ndarray]:
    img = np.zeros((240, 320, 3), np.uint8)
    img[:, :] = (40, 120, 40)
    img[60:180, 100:220] = (128, 128, 128)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80])
    assert ok
    return Preview(stamp_ns=time.time_ns(), jpeg=buf.tobytes(), width=320, height=240), img


@dataclass
class FakeVehicle:
    keys: Keys
    session: object
    messages: dict
    commands: list = field(default_factory=list)
    tokens: dict = field(default_factory=dict)
    stop: threading.Event = field(default_factory=threading.Event)
    lock: threading.Lock = field(default_factory=threading.Lock)


def build_messages() -> dict:
    now = time.time_ns()
    q = np.array([0.0, 0.0, np.sin(np.pi / 8), np.cos(np.pi / 8)])  # yaw 45 deg
    preview, _ = make_preview()
    sites = [
        LandingSite(position_m=TARGET.copy(), class_id=1, score=0.91, sigma_z_m=0.01, slope_rad=0.02,
                    torque_nm=0.1, yaw_rad=0.0, n_points=300, edge_distance_m=1.5, transit_top_m=2.3),
        LandingSite(position_m=np.array([0.0, 5.0, 0.0]), class_id=3, score=0.55, sigma_z_m=0.03,
                    slope_rad=0.05, torque_nm=0.3, yaw_rad=0.2, n_points=200, edge_distance_m=0.9),  # way unmapped
    ]
    rect = RotatedRect(cx=160.0, cy=120.0, w=120.0, h=100.0, angle_deg=15.0)
    return {
        K.FLIGHT_STATE: FlightState(stamp_ns=now, phase=PHASE, previous_phase="MAP", reason=REASON,
                                    phase_time_s=3.5, mission_time_s=84.0, target_m=TARGET.copy(),
                                    awaiting_approval=True),
        K.FLIGHT_TELEMETRY: Telemetry(stamp_ns=now, position_m=np.array([3.0, 2.0, 25.0]),
                                      velocity_mps=np.array([1.0, 0.5, 0.0]), quat_xyzw=q, armed=True, in_air=True,
                                      landed_state="IN_AIR", flight_mode="OFFBOARD", battery_remaining=0.77,
                                      latitude_deg=47.0, longitude_deg=8.0, altitude_amsl_m=float("nan")),
        K.MAPPING_ODOMETRY: Odometry(stamp_ns=now, frame_id="map", child_frame_id="body",
                                     position_m=np.array([3.1, 2.1, 24.9]), quat_xyzw=q,
                                     velocity_mps=np.zeros(3), angular_velocity_radps=np.zeros(3),
                                     covariance=np.eye(6) * 1e-3, degenerate=False, degenerate_axes=[],
                                     n_features=812),
        K.MAPPING_MAP: make_map(),
        K.MAPPING_SITES: LandingSites(stamp_ns=now, map_stamp_ns=now, sites=sites, rejected={"slope": 4},
                                      no_site_reason=None, n_map_points=19200),
        K.VISION_PREVIEW: preview,
        K.VISION_TRACK: Track(stamp_ns=now, seq=5, request_id=2, state="TRACKING", score=0.87, rect=rect,
                              bbox_xywh=np.array([100.0, 70.0, 120.0, 100.0]),
                              outline_px=np.array([[100, 70], [220, 70], [220, 170], [100, 170]], np.float32),
                              offset_px=np.array([0.0, 0.0]), offset_m=np.array([0.0, 0.0]), reacquired=False,
                              width=320, height=240),
        K.VISION_CANDIDATES: Candidates(stamp_ns=now, seq=9, width=320, height=240, altitude_m=25.0, candidates=[
            Candidate(id=0, class_id=1, area_px=12000, area_m2=40.0, centroid_px=np.array([160.0, 120.0]),
                      bbox_xywh=np.array([100, 60, 120, 120], np.int32), rect=rect, compactness=0.9, score=0.8)]),
    }


def health(service: str, t0: float) -> Health:
    return Health(stamp_ns=time.time_ns(), service=service, state="degraded" if service == "vision" else "ok",
                  uptime_s=time.monotonic() - t0 + 100.0, rates_hz={f"rx:{service}/in": 10.0, f"tx:{service}/out": 5.0},
                  counters={"frames": 42}, drops={"decode:x": 3} if service == "vision" else {},
                  last_error="decode:x: bad tag" if service == "vision" else None, pid=1234, host="testhost")


@pytest.fixture
def vehicle(client_settings):
    """A real client session publishing every message kind at 10 Hz (the map at 2 Hz), health at 5 Hz."""
    from services.runtime import declare_alive, open_session

    session = open_session(client_settings)
    keys = Keys(VEHICLE)
    fv = FakeVehicle(keys=keys, session=session, messages=build_messages())
    def on_command(sample) -> None:
        with fv.lock:
            fv.commands.append((str(sample.key_expr), sample.payload.to_bytes()))

    sub = session.declare_subscriber(keys.gcs_command("**"), on_command)
    for s in SERVICES:
        fv.tokens[s] = declare_alive(session, keys, s)
    pubs = {t: session.declare_publisher(keys.topic(t)) for t in fv.messages}
    hpubs = {s: session.declare_publisher(keys.health(s)) for s in SERVICES}
    t0 = time.monotonic()

    def loop() -> None:
        payloads = {t: m.encode() for t, m in fv.messages.items()}
        i = 0
        tel = fv.messages[K.FLIGHT_TELEMETRY]
        while not fv.stop.wait(0.1):
            tel.position_m = path_point(i)
            payloads[K.FLIGHT_TELEMETRY] = tel.encode()
            for t, p in pubs.items():
                if t != K.MAPPING_MAP or i % 5 == 0:  # the map at 2 Hz, like a mapping service
                    p.put(payloads[t])
            if i % 2 == 0:
                for s, p in hpubs.items():
                    p.put(health(s, t0).encode())
            i += 1

    th = threading.Thread(target=loop, daemon=True)
    th.start()
    try:
        yield fv
    finally:
        fv.stop.set()
        th.join(2)
        sub.undeclare()
        for tok in fv.tokens.values():
            tok.undeclare()
        session.close()


def wait_for(pred, timeout_s: float = 5.0, period_s: float = 0.05):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(period_s)
    return pred()


def decode_commands(fv: FakeVehicle) -> list[tuple[str, OperatorCommand]]:
    with fv.lock:
        raw = list(fv.commands)
    return [(k, OperatorCommand.decode(b)) for k, b in raw]


@pytest.fixture
def ground(client_settings):
    """Factory: a GroundStation (view + HTTP server in a thread) on a free loopback port."""
    from services.ground.server import GroundStation
    from services.ground.view import VehicleView

    made = []

    def start(role: str):
        view = VehicleView.open(client_settings, VEHICLE)
        gs = GroundStation(view, role, "127.0.0.1", 0, operator="tester").start()
        made.append(gs)
        return gs

    yield start
    for gs in made:
        gs.close()
