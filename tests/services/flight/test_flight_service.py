"""The flight service as a process, flying the simulated PX4-like vehicle through real MAVSDK,
commanded over the bus: preflight -> takeoff -> search, then an operator's land_now."""

from __future__ import annotations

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


def test_takeoff_search_and_operator_land(tmp_path, client_settings, router_endpoint, subprocess_env):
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
            assert w.wait_for("flight", True, 60), "flight service never came up"
            assert _wait_phase(states, seen, "SEARCH", 60), f"no SEARCH; phases {seen}"
            t = tel.drain()
            assert t, "no telemetry republished on flight/telemetry"
            z = max(x.position_m[2] for x in t)
            assert z >= 2.0, f"took off only to {z:.2f} m"
            s.put(keys.gcs_command("land_now"), m.OperatorCommand(time.time_ns(), "land_now", "test", 1).encode())
            assert _wait_phase(states, seen, "DISARMED", 60), f"no DISARMED after land_now; phases {seen}"
            last = None
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline and (last is None or last.armed):
                last = tel.take(0.5) or last
            assert last is not None and last.landed_state == "ON_GROUND" and not last.armed, last
            assert last.position_m[2] < 0.5
            w.close()
        for a, b in [("PREFLIGHT", "TAKEOFF"), ("TAKEOFF", "SEARCH")]:
            assert a in seen and b in seen and seen.index(a) < seen.index(b), seen
    finally:
        for p in (flight, sim):
            p.send_signal(signal.SIGINT)
        out_f = flight.communicate(timeout=20)[0]
        sim.communicate(timeout=20)
    assert flight.returncode == 0, out_f[-3000:]
    assert "Segmentation fault" not in out_f

