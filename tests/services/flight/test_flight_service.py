"""The flight service as a process, flying the simulated PX4-like vehicle through real MAVSDK,
commanded over the bus: preflight -> takeoff -> search, then an operator's land_now."""

from __future__ import annotations

import contextlib
import signal
import subprocess
import sys
import time

from support.net import free_port

from services.runtime import Bus, Fifo, LivelinessWatcher, open_session
from shared_schema import Keys
from shared_schema import messages as m
from shared_schema.keys import FLIGHT_STATE, FLIGHT_TELEMETRY


def _wait_phase(states: Fifo, seen: list, phase: str, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        s = states.take(0.2)
        if s is not None:
            if not seen or seen[-1] != s.phase:
                seen.append(s.phase)
            if s.phase == phase:
                return True
    return False


@contextlib.contextmanager
def _flight(tmp_path, client_settings, router_endpoint, subprocess_env, mission_extra: str = ""):
    """The simulated vehicle and the flight service as processes, and a bus session:
    yields (session, keys, states Fifo, telemetry Fifo, phases seen)."""
    port = free_port()
    cfg = tmp_path / "flight.toml"
    cfg.write_text(f"""vehicle_id = "fl"
[zenoh]
connect = ["{router_endpoint}"]
[mission]
require_vision = false
require_mapping = false
takeoff_alt_m = 3.0
search_alt_m = 6.0
map_alt_m = 4.0
map_min_alt_m = 3.0
{mission_extra}
[vehicle]
connection_url = "udpin://0.0.0.0:{port}"
""")
    sim = subprocess.Popen([sys.executable, "-m", "tools.sim.mavlink_vehicle", "--target-port", str(port), "--perfect-gnss",
                            "--param", "MPC_TKO_SPEED=3.0"], env=subprocess_env,
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    flight = subprocess.Popen([sys.executable, "-m", "services.runtime.cli", "run", "flight", "--config", str(cfg)],
                              env=subprocess_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    keys = Keys("fl")
    seen: list[str] = []
    try:
        with open_session(client_settings) as s:
            bus = Bus(s, keys)
            states, tel = Fifo(5000), Fifo(5000)
            bus.subscribe(FLIGHT_STATE, states.put)
            bus.subscribe(FLIGHT_TELEMETRY, tel.put)
            w = LivelinessWatcher(s, keys)
            try:
                assert w.wait_for("flight", True, 60), "flight service never came up"
                yield s, keys, states, tel, seen
            finally:
                w.close()
    finally:
        for p in (flight, sim):
            p.send_signal(signal.SIGINT)
        out_f = flight.communicate(timeout=20)[0]
        sim.communicate(timeout=20)
    assert flight.returncode == 0, out_f[-3000:]
    assert "Segmentation fault" not in out_f


def _landed(tel: Fifo, on_ground_state: bool = True) -> m.Telemetry:
    """The first disarmed telemetry within 5 s; on_ground_state: its landed state must say so
    (the simulated vehicle reports UNKNOWN after its own return-to-launch landing)."""
    last = None
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and (last is None or last.armed):
        last = tel.take(0.5) or last
    assert last is not None and not last.armed, last
    assert not on_ground_state or last.landed_state == "ON_GROUND", last
    return last


def test_takeoff_search_and_operator_land(tmp_path, client_settings, router_endpoint, subprocess_env):
    with _flight(tmp_path, client_settings, router_endpoint, subprocess_env) as (s, keys, states, tel, seen):
        assert _wait_phase(states, seen, "SEARCH", 60), f"no SEARCH; phases {seen}"
        t = tel.drain()
        assert t, "no telemetry republished on flight/telemetry"
        z = max(x.position_m[2] for x in t)
        assert z >= 2.0, f"took off only to {z:.2f} m"
        s.put(keys.gcs_command("land_now"), m.OperatorCommand(time.time_ns(), "land_now", "test", 1).encode())
        assert _wait_phase(states, seen, "DISARMED", 60), f"no DISARMED after land_now; phases {seen}"
        assert _landed(tel).position_m[2] < 0.5
    for a, b in [("PREFLIGHT", "TAKEOFF"), ("TAKEOFF", "SEARCH")]:
        assert a in seen and b in seen and seen.index(a) < seen.index(b), seen


def test_ground_station_gone_returns_home_when_configured(tmp_path, client_settings, router_endpoint, subprocess_env):
    # gcs_lost_action = "return": no takeoff without a ground station's token (gcs/alive/*);
    # once it is gone for gcs_lost_timeout_s the vehicle returns and lands at home
    extra = 'gcs_lost_action = "return"\ngcs_lost_timeout_s = 2.0'
    with _flight(tmp_path, client_settings, router_endpoint, subprocess_env, extra) as (s, keys, states, tel, seen):
        assert not _wait_phase(states, seen, "TAKEOFF", 4), f"took off without a ground station: {seen}"
        token = s.liveliness().declare_token(keys.gcs_alive("test-station"))
        assert _wait_phase(states, seen, "SEARCH", 60), f"no SEARCH with a ground station; phases {seen}"
        token.undeclare()
        t_gone = time.monotonic()
        assert _wait_phase(states, seen, "RETURN", 10), f"no RETURN after the ground station left; phases {seen}"
        assert 1.5 <= time.monotonic() - t_gone <= 6.0, f"RETURN {time.monotonic() - t_gone:.1f} s after it left"
        assert _wait_phase(states, seen, "DISARMED", 90), f"no DISARMED after RETURN; phases {seen}"
        home = _landed(tel, on_ground_state=False).position_m
        assert home[2] < 0.5 and abs(home[0]) < 3.0 and abs(home[1]) < 3.0, f"landed at {home}, not home"


def test_landing_sites_reach_the_mission_with_their_transit_corridor():
    import numpy as np

    from services.flight.service import to_mission_sites
    from shared_schema import decode_as

    def site(x, top):
        return m.LandingSite(position_m=np.array([x, 0.0, -1.0]), class_id=3, score=1.0, sigma_z_m=0.01,
                             slope_rad=0.01, torque_nm=0.1, yaw_rad=0.0, n_points=100, edge_distance_m=2.0,
                             transit_top_m=top)

    sent = m.LandingSites(stamp_ns=1, map_stamp_ns=1, sites=[site(5.0, 1.5), site(9.0, None)], rejected={},
                          no_site_reason=None, n_map_points=1000, transit_from_m=np.array([0.0, 0.0, 7.0]))
    ev = to_mission_sites(decode_as(m.LandingSites, sent.encode()), 3.0)
    a, b = ev.sites
    assert a.transit_top == 1.5 and np.allclose(a.transit_from, [0.0, 0.0, 7.0])
    assert b.transit_top is None and b.transit_from is None  # no top: the transit climbs
