"""The compute host's deployment path without systemd itself: `lars router --config router.toml`
as a real process with the secure Zenoh file, as lars-router.service starts it. It must tell
systemd READY=1 and WATCHDOG=1 over NOTIFY_SOCKET, carry an operator's command to the compute
side over mutual TLS, and stop cleanly on SIGINT (the unit's KillSignal) well inside TimeoutStopSec."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from secure_bus import Net, render
from support.net import free_port

from services.runtime import ZenohSettings, open_session
from shared_schema import Keys
from shared_schema.messages import OperatorCommand
from tools import certs

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"


def _notifications(sock: socket.socket, until: set[str], timeout_s: float) -> list[str]:
    got: list[str] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not until <= {g.split("\n")[0] for g in got}:
        sock.settimeout(max(0.01, deadline - time.monotonic()))
        try:
            got.append(sock.recv(4096).decode())
        except TimeoutError:
            break
    return got


def test_router_unit_command_with_secure_config(tmp_path, subprocess_env):
    tls = tmp_path / "tls"
    certs.generate(tls, certs.parse_hosts("compute,ground-op"))
    port = free_port()
    zfile = render("router.json5", tls, port, tmp_path / "zenoh")
    toml = tmp_path / "router.toml"
    toml.write_text((DEPLOY / "config" / "router.toml").read_text().replace("/etc/lars/zenoh/router.json5", str(zfile)))

    notify_path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(notify_path)
    env = dict(subprocess_env, NOTIFY_SOCKET=notify_path, WATCHDOG_USEC="1000000")
    proc = subprocess.Popen([sys.executable, "-m", "services.runtime.cli", "router", "--config", str(toml)],
                            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        msgs = _notifications(sock, {"READY=1", "WATCHDOG=1"}, 15.0)
        assert "READY=1" in msgs and "WATCHDOG=1" in msgs, f"notifications {msgs}"

        net = Net(tls, tmp_path, port=port, with_router=False)  # the router is the process above
        try:
            keys = Keys("uav1")
            flight = net.open("compute-client.json5")
            got = []
            flight.declare_subscriber(keys.gcs_command(), lambda s: got.append(s.payload.to_bytes()))
            op = net.open("ground-operator.json5")
            time.sleep(0.3)
            data = OperatorCommand(time.time_ns(), "hold", "alice", 1).encode()
            op.put(keys.gcs_command("hold"), data)
            deadline = time.monotonic() + 5
            while not got and time.monotonic() < deadline:
                time.sleep(0.02)
            assert got == [data], "the operator's command did not cross the router process"
            # and plain TCP gets nowhere
            try:
                open_session(ZenohSettings(mode="client", connect=[f"tcp/127.0.0.1:{port}"]), retry_s=0.5).close()
                raise AssertionError("a plain TCP client connected to the secure router")
            except ConnectionError:
                pass
        finally:
            net.close()

        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=10)
        assert rc == 0, proc.stderr.read()
        assert time.monotonic() - t0 < 5.0, "router took too long to stop on SIGINT"
        assert "STOPPING=1" in _notifications(sock, {"STOPPING=1"}, 2.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        sock.close()
