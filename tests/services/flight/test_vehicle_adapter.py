"""The MAVSDK vehicle adapter against the simulated PX4-like vehicle (real MAVSDK, real UDP).

Each scenario runs in a subprocess (this file run as a script), because the native MAVSDK
binding can segfault: a crash then shows as a failed test with its exit code and output. The
subprocess prints one JSON line with what it measured; the assertions are made here.
"""

from __future__ import annotations

import asyncio
import json
import math
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mavsdk")
pytest.importorskip("pymavlink")

HERE = Path(__file__).resolve()
LIMITS = dict(max_xy_speed_m_s=2.0, max_up_speed_m_s=1.0, max_down_speed_m_s=1.0, max_yaw_rate_rad_s=0.8,
              max_position_step_m=5.0)
START_XY = (2.0, -1.0)
START_YAW = 0.5


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run_scenario(name: str, env: dict, timeout_s: float = 60.0) -> dict:
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, str(HERE), name, str(_free_udp_port())], capture_output=True,
                          text=True, env=env, timeout=timeout_s)
    wall = time.monotonic() - t0
    tail = (proc.stdout[-3000:] + "\n--- stderr ---\n" + proc.stderr[-3000:])
    assert proc.returncode == 0, f"scenario {name} exited with {proc.returncode} after {wall:.1f} s:\n{tail}"
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert lines, f"scenario {name} printed no result:\n{tail}"
    out = json.loads(lines[-1][len("RESULT "):])
    out["wall_s"] = wall
    return out


# ---- tests (parent process) ------------------------------------------------------------------


def test_connect_telemetry_frames_errors_and_link_loss(subprocess_env):
    r = _run_scenario("ground", subprocess_env)
    assert r["no_autopilot_error"] == "VehicleLinkError", r["no_autopilot_error"]
    # telemetry in map (ENU): the vehicle starts at START_XY facing START_YAW (from east, CCW)
    pos = np.array(r["tel_pos"])
    assert np.linalg.norm(pos[:2] - START_XY) <= 0.05, f"position {pos} vs start {START_XY}"
    assert abs(pos[2] - r["truth_pos"][2]) <= 0.05, f"z {pos[2]} vs truth {r['truth_pos'][2]} (z up)"
    assert abs(math.remainder(r["tel_yaw"] - START_YAW, 2 * math.pi)) <= math.radians(1), r["tel_yaw"]
    q = np.array(r["tel_quat_xyzw"])
    q_truth = np.array(r["truth_quat_xyzw"])
    assert min(np.linalg.norm(q - q_truth), np.linalg.norm(q + q_truth)) <= 1e-3, f"quat {q} vs truth {q_truth}"
    assert r["landed_state"] == "ON_GROUND" and r["armed"] is False and r["in_air"] is False
    assert 0.9 <= r["battery"] <= 1.0, r["battery"]
    assert abs(r["lat_lon"][0] - 47.397742) < 1e-4 and abs(r["lat_lon"][1] - 8.545594) < 1e-4, r["lat_lon"]
    assert r["health_s"] < 10.0
    # a denied action comes back as a failed result with the hold fallback, not an exception
    assert r["takeoff_disarmed"]["ok"] is False and r["takeoff_disarmed"]["fallback"] == "hold", r["takeoff_disarmed"]
    assert "ActionError" in r["takeoff_disarmed"]["error"]
    # link loss: reported within the link timeout (+ margin), then commands are refused
    assert r["link_lost_after_s"] is not None and r["link_lost_after_s"] <= 3.0 + 1.5, r["link_lost_after_s"]
    assert r["link_ok_after"] is False
    assert r["velocity_after_loss"]["ok"] is False and "link" in r["velocity_after_loss"]["error"]
    assert r["wall_s"] < 40.0, f"scenario took {r['wall_s']:.1f} s"


def test_fly_takeoff_offboard_velocity_clipping_position_land_disarm(subprocess_env):
    r = _run_scenario("flight", subprocess_env)
    assert r["arm"]["ok"] and r["takeoff"]["ok"], (r["arm"], r["takeoff"])
    assert r["takeoff_alt_truth_m"] >= 2.7, r["takeoff_alt_truth_m"]
    # offboard velocity +x map (east) for 3 m: the truth moved east, not north
    d = np.array(r["east_move_truth"])
    assert d[0] >= 2.45, f"east displacement {d[0]:.2f} m (wanted 2.5)"
    assert abs(d[1]) <= 0.25 and abs(d[2]) <= 0.3, f"drift north {d[1]:.2f} m, up {d[2]:.2f} m while flying east"
    assert abs(r["east_speed_truth"] - 1.0) <= 0.15, f"cruise speed {r['east_speed_truth']:.2f} m/s (commanded 1)"
    # +y map (north)
    d = np.array(r["north_move_truth"])
    assert d[1] >= 1.45 and abs(d[0]) <= 0.25, f"north leg moved {d}"
    # yaw in map: pi/2 is north
    assert abs(math.remainder(r["yaw_truth"] - math.pi / 2, 2 * math.pi)) <= math.radians(5), r["yaw_truth"]
    # clipping returns the clipped command and the vehicle flies within it
    c = r["clipped"]
    assert c["clipped"] and c["ok"], c
    v = np.array(c["sent"]["v_map"])
    assert np.allclose(v, [LIMITS["max_xy_speed_m_s"] * 0.8, LIMITS["max_xy_speed_m_s"] * 0.6,
                           LIMITS["max_up_speed_m_s"]], atol=1e-9), v
    assert r["clipped_max_xy_speed_truth"] <= LIMITS["max_xy_speed_m_s"] + 0.2, r["clipped_max_xy_speed_truth"]
    assert r["clipped_max_up_speed_truth"] <= LIMITS["max_up_speed_m_s"] + 0.2, r["clipped_max_up_speed_truth"]
    assert r["clipped_max_xy_speed_truth"] >= LIMITS["max_xy_speed_m_s"] - 0.3, "it did fly at the limit"
    # NaN velocity -> hover command
    assert np.allclose(r["nan_velocity"]["sent"]["v_map"], 0.0) and r["nan_velocity"]["clipped"]
    # position setpoint: step clipped to max_position_step_m, then reached
    p = r["position"]
    assert p["clipped"] and abs(p["step_m"] - LIMITS["max_position_step_m"]) <= 1e-6, p
    assert r["position_error_truth_m"] <= 0.3, r["position_error_truth_m"]
    assert abs(math.remainder(r["position_yaw_truth"] - (-math.pi / 2), 2 * math.pi)) <= math.radians(5)
    # yaw rate: turning CCW at the (clipped) rate
    assert r["yaw_rate"]["sent"]["yaw_rate_rad_s"] == pytest.approx(LIMITS["max_yaw_rate_rad_s"])
    assert r["yaw_rate_turned_rad"] >= 0.4, r["yaw_rate_turned_rad"]
    # land and disarm
    assert r["land"]["ok"] and r["landed_state"] == "ON_GROUND"
    assert r["disarm"]["ok"] and r["armed_after"] is False
    assert r["wall_s"] < 45.0, f"scenario took {r['wall_s']:.1f} s"


def test_mission_core_in_the_loop_takeoff_search_land_now(subprocess_env):
    r = _run_scenario("mission", subprocess_env)
    phases = [p for p, _ in r["phases"]]
    assert phases == ["TAKEOFF", "SEARCH", "FINAL", "LANDED", "DISARMED"], r["phases"]
    assert not r["failed_commands"], r["failed_commands"]
    # the first search leg goes east (+x map) at search altitude: frames agree end to end
    assert r["search_east_truth_m"] >= 4.0 - 0.7 - 0.1, r["search_east_truth_m"]
    assert abs(r["search_alt_truth_m"] - 6.0 - 0.15) <= 0.5, r["search_alt_truth_m"]
    assert r["final_phase"] == "DISARMED" and not r["armed_truth"] and r["on_ground_truth"]
    assert r["wall_s"] < 45.0, f"scenario took {r['wall_s']:.1f} s"


# ---- frames and limits (pure, no MAVSDK) -----------------------------------------------------


def test_enu_ned_and_yaw_conversions():
    from services.flight import geometry as G

    np.testing.assert_allclose(G.enu_to_ned([1.0, 0.0, 0.0]), [0.0, 1.0, 0.0])  # east
    np.testing.assert_allclose(G.enu_to_ned([0.0, 1.0, 0.0]), [1.0, 0.0, 0.0])  # north
    np.testing.assert_allclose(G.enu_to_ned([0.0, 0.0, 2.0]), [0.0, 0.0, -2.0])  # up is -down
    rng = np.random.default_rng(3)
    for v in rng.normal(size=(20, 3)):
        np.testing.assert_allclose(G.ned_to_enu(G.enu_to_ned(v)), v)
    assert G.yaw_enu_to_ned(0.0) == pytest.approx(math.pi / 2)  # facing east: heading 90 deg
    assert G.yaw_enu_to_ned(math.pi / 2) == pytest.approx(0.0)  # facing north: heading 0
    assert G.yaw_enu_to_ned(-math.pi / 2) == pytest.approx(-math.pi)  # south: heading 180 (wrapped)
    for y in np.linspace(-3.1, 3.1, 25):
        assert math.remainder(G.yaw_ned_to_enu(G.yaw_enu_to_ned(y)) - y, 2 * math.pi) == pytest.approx(0.0, abs=1e-12)


def test_attitude_conversion_matches_the_simulator_independently():
    from services.flight import geometry as G
    from tools.sim.mavlink_vehicle import quat_wxyz, rotation_ned_frd
    from tools.sim.vehicle import quat_from_rotvec, quat_to_rotmat

    rng = np.random.default_rng(7)
    for rv in rng.normal(scale=1.2, size=(30, 3)):
        R_map_flu = quat_to_rotmat(quat_from_rotvec(rv))
        w, x, y, z = quat_wxyz(rotation_ned_frd(R_map_flu))  # what goes over MAVLink
        q = G.quat_ned_frd_to_map_flu_xyzw(w, x, y, z)
        err = np.abs(quat_to_rotmat(q) - R_map_flu).max()
        assert err <= 1e-9, f"rotation {rv}: attitude off by {err}"
        yaw_truth = math.atan2(R_map_flu[1, 0], R_map_flu[0, 0])
        assert math.remainder(G.yaw_of_quat_xyzw(q) - yaw_truth, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize(
    "v, yaw_rate, expect_v, expect_rate, clipped",
    [
        ((1.0, 1.0, 0.5), None, (1.0, 1.0, 0.5), None, False),
        ((3.0, 4.0, 0.0), None, (1.2, 1.6, 0.0), None, True),  # 5 m/s -> 2 m/s, direction kept
        ((0.0, 0.0, 4.0), None, (0.0, 0.0, 1.0), None, True),
        ((0.0, 0.0, -4.0), None, (0.0, 0.0, -1.0), None, True),
        ((0.0, 0.0, 0.0), -3.0, (0.0, 0.0, 0.0), -0.8, True),
        ((0.0, 0.0, 0.0), 0.3, (0.0, 0.0, 0.0), 0.3, False),
    ],
)
def test_velocity_clipping(v, yaw_rate, expect_v, expect_rate, clipped):
    from services.flight.vehicle import VehicleAdapter, VehicleConfig, VehicleLimits

    a = VehicleAdapter(VehicleConfig(limits=VehicleLimits(**LIMITS)))
    out, rate, was = a.clip_velocity(np.array(v), yaw_rate)
    np.testing.assert_allclose(out, expect_v, atol=1e-12)
    assert rate == (None if expect_rate is None else pytest.approx(expect_rate)) and was == clipped


def test_position_step_clipping_and_config_validation():
    from services.flight.vehicle import VehicleAdapter, VehicleConfig, VehicleConfigError, VehicleLimits

    a = VehicleAdapter(VehicleConfig(limits=VehicleLimits(**LIMITS)))
    a._pos_map = np.array([1.0, 2.0, 3.0])
    p, was = a.clip_position(np.array([13.0, 2.0, 8.0]))
    assert was and np.linalg.norm(p - a._pos_map) == pytest.approx(5.0)
    np.testing.assert_allclose((p - a._pos_map) / 5.0, np.array([12.0, 0.0, 5.0]) / 13.0)
    p, was = a.clip_position(np.array([2.0, 2.0, 3.0]))
    assert not was and np.allclose(p, [2.0, 2.0, 3.0])
    with pytest.raises(VehicleConfigError, match="setpoint_rate_hz"):
        VehicleConfig(setpoint_rate_hz=5.0)
    with pytest.raises(VehicleConfigError, match="max_xy_speed_m_s"):
        VehicleConfig(limits=VehicleLimits(max_xy_speed_m_s=float("nan")))


def test_commands_without_a_link_are_refused_not_raised():
    from services.flight.vehicle import VehicleAdapter

    a = VehicleAdapter()
    for coro in (a.arm(), a.takeoff(5.0), a.land(), a.set_velocity([1.0, 0.0, 0.0]), a.set_position([0, 0, 5.0])):
        res = asyncio.run(coro)
        assert res.ok is False and "link" in res.error, res


def test_the_attitude_is_dated_by_the_autopilots_clock_mapped_onto_ours(monkeypatch):
    # the attitude arrives with its time_boot stamp and a jittery latency: its stamp is that
    # time on our clock (through the latency's floor), not the jittery receipt
    import types

    import services.flight.vehicle as V

    a = V.VehicleAdapter()
    clock = {"now": 0}
    monkeypatch.setattr(V.time, "time_ns", lambda: clock["now"])
    offset = 1_700_000_000_000_000_000  # our epoch minus the autopilot's boot
    rng = np.random.default_rng(0)
    for k in range(100):
        boot_us = 5_000_000 + 50_000 * k  # 20 Hz
        latency = int(2e6 + rng.uniform(0, 60e6))  # 2-62 ms
        clock["now"] = offset + boot_us * 1000 + latency
        a._on_quat(types.SimpleNamespace(w=1.0, x=0.0, y=0.0, z=0.0, timestamp_us=boot_us))
        if k >= 20:
            err_ms = (a._quat_stamp_ns - (offset + boot_us * 1000)) / 1e6
            assert 0 <= err_ms < 6, f"sample {k}: stamped {err_ms:.1f} ms after its capture (latency {latency / 1e6:.0f} ms)"
    a._on_quat(types.SimpleNamespace(w=1.0, x=0.0, y=0.0, z=0.0, timestamp_us=0))  # no stamp: its receipt
    assert a._quat_stamp_ns == clock["now"]
    # the autopilot's clock falls 8 s behind (a simulator skipping physics): never a stamp over
    # 0.5 s from the receipt; the mapping starts anew and holds again
    for k in range(100, 130):
        boot_us = 5_000_000 + 50_000 * k - 8_000_000
        clock["now"] = offset + (boot_us + 8_000_000) * 1000 + 3_000_000
        a._on_quat(types.SimpleNamespace(w=1.0, x=0.0, y=0.0, z=0.0, timestamp_us=boot_us))
        assert 0 <= clock["now"] - a._quat_stamp_ns <= 500_000_000, k
    assert a.counters.get("attitude_clock_jump") == 1
    assert clock["now"] - a._quat_stamp_ns == 0  # a constant latency is part of the mapped offset


# ---- scenarios (subprocess) ------------------------------------------------------------------


def _result(res) -> dict:
    sent = None
    if res.sent is not None:
        sent = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in res.sent.items()}
    return {"ok": res.ok, "sent": sent, "clipped": res.clipped, "error": res.error, "fallback": res.fallback}


class _Recorder:
    """Truth samples from the simulator's physics thread: (t, pos, vel)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.samples: list[tuple[float, np.ndarray, np.ndarray]] = []

    def __call__(self, truth) -> None:
        with self.lock:
            self.samples.append((truth.time_s, truth.position_map_m.copy(), truth.velocity_map_m_s.copy()))
            if len(self.samples) > 20000:
                del self.samples[:10000]

    def since(self, t0: float):
        with self.lock:
            return [s for s in self.samples if s[0] >= t0]

    def now(self) -> float:
        with self.lock:
            return self.samples[-1][0] if self.samples else 0.0


def _make_server(port: int, recorder=None):
    from tools.sim.mavlink_vehicle import ServerConfig, SimVehicleServer
    from tools.sim.vehicle import GnssNoise, MultirotorSim

    sim = MultirotorSim(lambda x, y: 0.0, gnss=GnssNoise.perfect(), initial_xy_map_m=START_XY,
                        initial_yaw_rad=START_YAW)
    return SimVehicleServer(sim, ServerConfig(target_port=port), step_callback=recorder)


def _adapter(port: int, **kw):
    from services.flight.vehicle import VehicleAdapter, VehicleConfig, VehicleLimits

    cfg = VehicleConfig(connection_url=f"udpin://127.0.0.1:{port}", limits=VehicleLimits(**LIMITS), **kw)
    return VehicleAdapter(cfg)


def _truth_yaw(server) -> float:
    from tools.sim.vehicle import quat_to_rotmat

    R = quat_to_rotmat(server.truth().quat_map_body_xyzw)
    return math.atan2(R[1, 0], R[0, 0])


async def _scenario_ground(port: int) -> dict:
    from services.flight.vehicle import VehicleLinkError

    out: dict = {}
    # nobody there: a clear error, no hang
    lonely = _adapter(_free_udp_port(), connect_timeout_s=1.5)
    try:
        await lonely.connect()
        out["no_autopilot_error"] = None
    except VehicleLinkError:
        out["no_autopilot_error"] = "VehicleLinkError"
    server = _make_server(port)
    server.start()
    v = _adapter(port, link_timeout_s=3.0)
    try:
        await v.connect()
        t0 = time.monotonic()
        tel = await v.wait_healthy(15.0)
        await v.wait_until(lambda t: t.battery_remaining is not None and math.isfinite(t.latitude_deg)
                           and t.landed_state != "UNKNOWN", 10.0, "battery, position, landed state")
        out["health_s"] = time.monotonic() - t0
        tel = v.latest()
        truth = server.truth()
        out.update(tel_pos=tel.position_map.tolist(), tel_yaw=tel.yaw_rad, tel_quat_xyzw=tel.quat_xyzw.tolist(),
                   truth_pos=truth.position_map_m.tolist(), truth_quat_xyzw=truth.quat_map_body_xyzw.tolist(),
                   landed_state=tel.landed_state, armed=tel.armed, in_air=tel.in_air,
                   battery=tel.battery_remaining, lat_lon=[tel.latitude_deg, tel.longitude_deg])
        out["takeoff_disarmed"] = _result(await v.takeoff(3.0))
        # the autopilot goes silent
        t_stop = time.monotonic()
        server.stop()
        events = v.link_events()
        try:
            while True:
                ok, _ = await asyncio.wait_for(events.__anext__(), 8.0)
                if not ok:
                    break
            out["link_lost_after_s"] = time.monotonic() - t_stop
        except asyncio.TimeoutError:
            out["link_lost_after_s"] = None
        out["link_ok_after"] = v.link_ok
        out["velocity_after_loss"] = _result(await v.set_velocity([1.0, 0.0, 0.0]))
    finally:
        await v.close()
        server.stop()
    return out


async def _scenario_flight(port: int) -> dict:
    rec = _Recorder()
    server = _make_server(port, rec)
    server.start()
    v = _adapter(port)
    out: dict = {}
    try:
        await v.connect()
        await v.wait_healthy(15.0)
        out["arm"] = _result(await v.arm())
        out["takeoff"] = _result(await v.takeoff(3.0))
        await v.wait_until(lambda t: t.position_map[2] >= 2.8 and t.in_air, 20.0, "takeoff altitude")
        marks = {"takeoff": time.monotonic()}
        out["marks"] = marks
        out["takeoff_alt_truth_m"] = float(server.truth().position_map_m[2])

        # east 2.5 m at 1 m/s, yaw east
        p0 = server.truth().position_map_m.copy()
        t_sim0 = rec.now()
        await v.set_velocity([1.0, 0.0, 0.0], yaw_rad=0.0)
        await v.wait_until(lambda t: t.position_map[0] - p0[0] >= 2.5, 15.0, "2.5 m east")
        out["east_move_truth"] = (server.truth().position_map_m - p0).tolist()
        late = [s[2] for s in rec.since(t_sim0 + 1.8)]
        await v.set_velocity([0.0, 0.0, 0.0], yaw_rad=0.0)
        await v.wait_until(lambda t: np.linalg.norm(t.velocity_map) < 0.1, 10.0, "stopped")
        marks["east"] = time.monotonic()
        out["east_speed_truth"] = float(np.mean([np.linalg.norm(vv[:2]) for vv in late])) if late else math.nan

        # north 1.5 m, then stop and face north
        p0 = server.truth().position_map_m.copy()
        await v.set_velocity([0.0, 1.0, 0.0], yaw_rad=math.pi / 2)
        await v.wait_until(lambda t: t.position_map[1] - p0[1] >= 1.5, 15.0, "1.5 m north")
        out["north_move_truth"] = (server.truth().position_map_m - p0).tolist()
        await v.set_velocity([0.0, 0.0, 0.0], yaw_rad=math.pi / 2)
        await v.wait_until(lambda t: np.linalg.norm(t.velocity_map) < 0.1
                           and abs(math.remainder(t.yaw_rad - math.pi / 2, 2 * math.pi)) < 0.03, 10.0, "stop, face north")
        out["yaw_truth"] = _truth_yaw(server)
        marks["north"] = time.monotonic()

        # clipping: 10 m/s (NE-ish) and 5 m/s up -> limits; fly until 5 m covered
        p0 = server.truth().position_map_m.copy()
        res = await v.set_velocity([8.0, 6.0, 5.0])
        out["clipped"] = _result(res)
        t_sim0 = rec.now()
        await v.wait_until(lambda t: np.linalg.norm(t.position_map[:2] - p0[:2]) >= 4.0, 15.0, "4 m clipped")
        samples = rec.since(t_sim0)
        out["clipped_max_xy_speed_truth"] = float(max(np.linalg.norm(s[2][:2]) for s in samples))
        out["clipped_max_up_speed_truth"] = float(max(s[2][2] for s in samples))

        out["nan_velocity"] = _result(await v.set_velocity([math.nan, 0.0, 0.0]))
        await v.wait_until(lambda t: np.linalg.norm(t.velocity_map) < 0.15, 10.0, "hover after NaN")

        marks["clipped"] = time.monotonic()
        # position setpoint 12 m west and 4 m down -> clipped to a 5 m step; face south (map yaw -pi/2)
        cur = v.latest().position_map
        res = await v.set_position(cur + np.array([-12.0, 0.0, -4.0]), yaw_rad=-math.pi / 2)
        out["position"] = _result(res)
        sent = np.array(res.sent["p_map"])
        out["position"]["step_m"] = float(np.linalg.norm(sent - cur))
        await v.wait_until(lambda t: np.linalg.norm(t.position_map - sent) < 0.15
                           and np.linalg.norm(t.velocity_map) < 0.1, 20.0, "position reached")
        out["position_error_truth_m"] = float(np.linalg.norm(server.truth().position_map_m - sent))
        out["position_yaw_truth"] = _truth_yaw(server)
        marks["position"] = time.monotonic()

        # yaw rate 2 rad/s -> clipped to the limit; turn for a while
        y0 = v.latest().yaw_rad
        res = await v.set_velocity([0.0, 0.0, 0.0], yaw_rate_rad_s=2.0)
        out["yaw_rate"] = _result(res)
        await v.wait_until(lambda t: math.remainder(t.yaw_rad - y0, 2 * math.pi) >= 0.4, 10.0, "turned CCW")
        out["yaw_rate_turned_rad"] = math.remainder(v.latest().yaw_rad - y0, 2 * math.pi)

        marks["yaw_rate"] = time.monotonic()
        out["land"] = _result(await v.land())
        tel = await v.wait_until(lambda t: t.landed_state == "ON_GROUND" and not t.in_air, 25.0, "landed")
        out["landed_state"] = tel.landed_state
        out["disarm"] = _result(await v.disarm())
        tel = await v.wait_until(lambda t: not t.armed, 5.0, "disarmed")
        out["armed_after"] = tel.armed
        marks["landed"] = time.monotonic()
        t_prev = marks.pop("takeoff")
        for k in list(marks):
            marks[k], t_prev = round(marks[k] - t_prev, 2), marks[k]
    finally:
        await v.close()
        server.stop()
    return out


async def _scenario_mission(port: int) -> dict:
    """The mission core in the loop: PREFLIGHT -> TAKEOFF -> SEARCH (flies the first legs) ->
    operator land_now -> LANDED -> DISARMED, every command through ``execute``."""
    from services.flight import mission as M
    from services.flight.vehicle import execute, to_mission_telemetry

    rec = _Recorder()
    server = _make_server(port, rec)
    server.start()
    v = _adapter(port)
    out: dict = {"phases": [], "failed_commands": [], "max_xy_speed_cmd": 0.0}
    cfg = M.MissionConfig(takeoff_alt_m=3.0, search_alt_m=6.0, map_alt_m=4.0, map_min_alt_m=3.5,
                          search_leg_m=4.0, search_extent_m=8.0, waypoint_tolerance_m=0.7)
    mission = M.Mission(cfg)
    try:
        await v.connect()
        await v.wait_healthy(15.0)
        start = server.truth().position_map_m.copy()
        t0 = time.monotonic()
        clock = lambda: time.monotonic() - t0  # noqa: E731
        for name in ("vision", "mapping"):
            mission.handle(M.ServiceAlive(clock(), name, True))
        sent_land_now = False
        next_t = time.monotonic()
        while mission.phase not in M.TERMINAL and clock() < 35.0:
            cmds = mission.handle(to_mission_telemetry(v.latest(), clock()))
            if mission.phase == M.SEARCH and mission._wp_index >= 2 and not sent_land_now:
                out["search_east_truth_m"] = float(server.truth().position_map_m[0] - start[0])
                out["search_alt_truth_m"] = float(server.truth().position_map_m[2])
                cmds += mission.handle(M.OperatorCommand(clock(), "land_now"))
                sent_land_now = True
            cmds += mission.handle(M.Tick(clock()))
            for c in cmds:
                if isinstance(c, M.PhaseChanged):
                    out["phases"].append([c.new, c.reason])
                res = await execute(v, c)
                if res is not None and not res.ok:
                    out["failed_commands"].append([res.command, res.error])
                if res is not None and res.sent and "v_map" in res.sent:
                    out["max_xy_speed_cmd"] = max(out["max_xy_speed_cmd"], float(np.linalg.norm(res.sent["v_map"][:2])))
            next_t += 0.1
            await asyncio.sleep(max(0.0, next_t - time.monotonic()))  # the control loop's 10 Hz tick
        out["final_phase"] = mission.phase
        out["mission_s"] = clock()
        out["armed_truth"] = bool(server.truth().armed)
        out["on_ground_truth"] = bool(server.truth().on_ground)
    finally:
        await v.close()
        server.stop()
    return out


def _main(argv: list[str]) -> int:
    import logging

    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("tools.sim").setLevel(logging.WARNING)
    name, port = argv[0], int(argv[1])
    fn = {"ground": _scenario_ground, "flight": _scenario_flight, "mission": _scenario_mission}[name]
    out = asyncio.run(fn(port))
    sys.stdout.write("RESULT " + json.dumps(out) + "\n")
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(HERE.parents[3]))
    raise SystemExit(_main(sys.argv[1:]))
