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


def _main(argv: list[str]) -> int:
    import logging

    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("tools.sim").setLevel(logging.WARNING)
    name, port = argv[0], int(argv[1])
    fn = {"ground": _scenario_ground, "flight": _scenario_flight}[name]
    out = asyncio.run(fn(port))
    sys.stdout.write("RESULT " + json.dumps(out) + "\n")
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(HERE.parents[3]))
    raise SystemExit(_main(sys.argv[1:]))
