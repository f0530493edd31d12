"""Services as real subprocesses: liveliness on SIGKILL, clean SIGTERM, health, sd_notify."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time

import pytest

from services.runtime import LivelinessWatcher, open_session
from shared_schema import Keys, decode_as
from shared_schema.messages import Health


def _start_monitor(tmp_path, endpoint, env, vehicle="lt", extra_env=None):
    cfg = tmp_path / "monitor.toml"
    cfg.write_text(f'vehicle_id = "{vehicle}"\nhealth_period_s = 0.5\n[zenoh]\nconnect = ["{endpoint}"]\n')
    env = dict(env, **(extra_env or {}))
    return subprocess.Popen([sys.executable, "-m", "services.runtime.cli", "run", "monitor", "--config", str(cfg)],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def test_sigkill_is_reported_gone_within_2s(tmp_path, client_settings, router_endpoint, subprocess_env):
    keys = Keys("lt")
    with open_session(client_settings) as s:
        watcher = LivelinessWatcher(s, keys)
        proc = _start_monitor(tmp_path, router_endpoint, subprocess_env)
        try:
            assert watcher.wait_for("monitor", True, timeout_s=20), "monitor never appeared"
            t0 = time.monotonic()
            proc.send_signal(signal.SIGKILL)
            assert watcher.wait_for("monitor", False, timeout_s=5), "monitor still alive 5 s after SIGKILL"
            dt = time.monotonic() - t0
            assert dt <= 2.0, f"death noticed after {dt:.2f} s"
        finally:
            proc.kill()
            proc.wait()
        watcher.close()


def test_sigterm_exits_cleanly_within_2s_and_health_flows(tmp_path, client_settings, router_endpoint, subprocess_env):
    keys = Keys("lt")
    healths = []
    with open_session(client_settings) as s:
        s.declare_subscriber(keys.health("monitor"), lambda smp: healths.append(decode_as(Health, smp.payload.to_bytes())))
        watcher = LivelinessWatcher(s, keys)
        proc = _start_monitor(tmp_path, router_endpoint, subprocess_env)
        try:
            assert watcher.wait_for("monitor", True, timeout_s=20)
            time.sleep(1.3)
            assert len(healths) >= 2, f"{len(healths)} health messages in 1.3 s at 0.5 s period"
            h = healths[-1]
            assert h.service == "monitor" and h.state == "ok" and h.pid == proc.pid and h.uptime_s > 0
            t0 = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            rc = proc.wait(timeout=5)
            dt = time.monotonic() - t0
            assert rc == 0, proc.stdout.read()
            assert dt <= 2.0, f"SIGTERM took {dt:.2f} s"
            assert watcher.wait_for("monitor", False, timeout_s=2)
        finally:
            proc.kill()
            proc.wait()
        watcher.close()


def test_sd_notify_ready_and_watchdog(tmp_path, router_endpoint, subprocess_env):
    sock_path = str(tmp_path / "notify.sock")
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(sock_path)
    srv.settimeout(20)
    proc = _start_monitor(tmp_path, router_endpoint, subprocess_env,
                          extra_env={"NOTIFY_SOCKET": sock_path, "WATCHDOG_USEC": "400000"})
    try:
        got = []
        t_ready = None
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            msg = srv.recv(256).decode()
            got.append((time.monotonic(), msg))
            if msg == "READY=1":
                t_ready = time.monotonic()
            if t_ready and sum(1 for _, x in got if x == "WATCHDOG=1") >= 4:
                break
        assert t_ready is not None, got
        pings = [t for t, x in got if x == "WATCHDOG=1"]
        assert len(pings) >= 4, got
        gaps = [b - a for a, b in zip(pings, pings[1:], strict=False)]
        assert max(gaps) < 0.4, f"watchdog gaps {gaps} exceed the 0.4 s timeout"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=5) == 0
        rest = []
        srv.settimeout(1)
        try:
            while True:
                rest.append(srv.recv(256).decode())
        except TimeoutError:
            pass
        assert "STOPPING=1" in rest, rest
    finally:
        proc.kill()
        proc.wait()
        srv.close()


def test_bad_config_stops_start_with_the_key(tmp_path, subprocess_env):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[zenoh]\nleese_ms = 3\n")
    r = subprocess.run([sys.executable, "-m", "services.runtime.cli", "run", "monitor", "--config", str(cfg)],
                       env=subprocess_env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "unknown key 'zenoh.leese_ms'" in r.stderr


def test_cli_names_a_missing_part_plainly():
    from services.runtime.cli import _load

    with pytest.raises(SystemExit, match="not part of this build yet"):
        _load("tools.no_such_tool:main", "no-such-tool")
