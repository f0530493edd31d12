"""deploy/systemd units: what systemd needs from each (notify + watchdog, restart, SIGINT, user,
hardening, ordering), and `systemd-analyze verify` on them where the tool exists."""

from __future__ import annotations

from pathlib import Path

import pytest

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
UNITS = {
    "lars-router": "/opt/lars/venv/bin/lars router --config /etc/lars/router.toml",
    "lars-vision": "/opt/lars/venv/bin/lars run vision --config /etc/lars/vision.toml",
    "lars-mapping": "/opt/lars/venv/bin/lars run mapping --config /etc/lars/mapping.toml",
    "lars-flight": "/opt/lars/venv/bin/lars run flight --config /etc/lars/flight.toml",
}


def parse_unit(text: str) -> dict[str, dict[str, list[str]]]:
    """systemd's INI dialect: sections of repeatable keys; comments and blank lines skipped."""
    out: dict[str, dict[str, list[str]]] = {}
    section = None
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("[") and line.endswith("]"):
            section = out.setdefault(line[1:-1], {})
            continue
        assert section is not None, f"key outside a section: {raw!r}"
        key, sep, value = line.partition("=")
        assert sep, f"not KEY=VALUE: {raw!r}"
        section.setdefault(key.strip(), []).append(value.strip())
    return out


def _one(unit: dict, section: str, key: str) -> str:
    values = unit.get(section, {}).get(key)
    assert values, f"[{section}] {key} missing"
    return values[-1]


def _words(unit: dict, section: str, key: str) -> set[str]:
    return {w for v in unit.get(section, {}).get(key, []) for w in v.split()}


@pytest.mark.parametrize("name", sorted(UNITS))
def test_unit_contract(name):
    u = parse_unit((DEPLOY / "systemd" / f"{name}.service").read_text())
    s = "Service"
    assert _one(u, s, "Type") == "notify"
    assert _one(u, s, "NotifyAccess") == "main"
    wd = _one(u, s, "WatchdogSec")
    assert wd.endswith("s") and 2 <= float(wd[:-1]) <= 30, f"WatchdogSec={wd}"
    assert _one(u, s, "Restart") == "on-failure"
    assert float(_one(u, s, "RestartSec").rstrip("s")) > 0
    assert _one(u, s, "KillSignal") == "SIGINT"
    # the runtime closes its session within 2 s; systemd must wait longer than that before SIGKILL
    assert float(_one(u, s, "TimeoutStopSec").rstrip("s")) >= 3
    assert _one(u, s, "ExecStart") == UNITS[name]
    assert _one(u, s, "User") == "lars"
    assert "-/etc/lars/lars.env" in u[s]["EnvironmentFile"]
    assert _one(u, s, "NoNewPrivileges") == "yes"
    assert _one(u, s, "ProtectSystem") == "strict"
    assert _one(u, s, "PrivateTmp") == "yes"
    assert any("/var/lib/lars/recordings" in v for v in u[s]["ReadWritePaths"])
    assert _one(u, s, "LogsDirectory") == "lars"
    assert {"network-online.target"} <= _words(u, "Unit", "After") & _words(u, "Unit", "Wants")
    if name in ("lars-mapping", "lars-flight"):
        assert "lars-router.service" in _words(u, "Unit", "After"), f"{name} must start after the router"
    assert _one(u, "Install", "WantedBy") == "multi-user.target"


def test_device_units_keep_their_devices():
    # PrivateDevices/ProtectClock close the device policy: no camera for vision, no serial for flight
    for name in ("lars-vision", "lars-flight"):
        u = parse_unit((DEPLOY / "systemd" / f"{name}.service").read_text())["Service"]
        assert "PrivateDevices" not in u and "ProtectClock" not in u and "DeviceAllow" not in u, name
    assert "video" in parse_unit((DEPLOY / "systemd" / "lars-vision.service").read_text())["Service"]["SupplementaryGroups"][0]


def test_systemd_analyze_verify(tmp_path, systemd_verify):
    r = systemd_verify(sorted((DEPLOY / "systemd").glob("*.service")), tmp_path)
    assert r.returncode == 0 and r.stderr.strip() == "", f"systemd-analyze verify:\n{r.stdout}{r.stderr}"


def test_systemd_analyze_catches_a_broken_unit(tmp_path, systemd_verify):
    # the check above can fail: an unknown key is reported
    bad = tmp_path / "lars-bad.service"
    bad.write_text((DEPLOY / "systemd" / "lars-router.service").read_text().replace("WatchdogSec=", "WatchdogSecs="))
    r = systemd_verify([bad], tmp_path)
    assert "WatchdogSecs" in r.stderr
