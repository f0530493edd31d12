"""deploy/install.sh into a staging root (--root, --no-venv / --dry-run): the files of each role land
where the units and services expect them, nothing outside the root is touched, configs are kept."""

from __future__ import annotations

import json
import re
import subprocess
import tomllib
from pathlib import Path

import pytest
import zenoh

from services.runtime import ServiceConfig, load_config
from tools import certs

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "deploy" / "install.sh"
ROLE_UNITS = {"compute": {"lars-router", "lars-mapping", "lars-flight"}, "vision": {"lars-vision"}, "ground": set()}
ROLE_CONFIGS = {"compute": {"router", "mapping", "flight"}, "vision": {"vision"}, "ground": {"monitor"}}
ROLE_ZENOH = {"compute": {"router", "compute-client"}, "vision": {"vision-client"}, "ground": {"ground"}}


def install(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    r = subprocess.run(["bash", str(SCRIPT), *args], capture_output=True, text=True, timeout=60)
    if check:
        assert r.returncode == 0, f"install.sh {' '.join(args)} failed:\n{r.stdout}{r.stderr}"
    return r


def tree(root: Path) -> set[str]:
    return {"/" + str(p.relative_to(root)) for p in root.rglob("*") if p.is_file() or p.is_symlink()}


@pytest.mark.parametrize("role", ["compute", "vision", "ground"])
def test_role_files_land_in_place(tmp_path, role):
    root = tmp_path / "root"
    install("--role", role, "--root", str(root), "--no-venv")
    files = tree(root)
    units = {Path(f).stem for f in files if f.startswith("/etc/systemd/system/lars-")}
    assert units == ROLE_UNITS[role], f"{role}: units {units}"
    enabled = {Path(f).stem for f in files if "/multi-user.target.wants/" in f}
    assert enabled == ROLE_UNITS[role]
    for u in ROLE_UNITS[role]:
        link = root / "etc/systemd/system/multi-user.target.wants" / f"{u}.service"
        assert str(link.readlink()) == f"/etc/systemd/system/{u}.service", "enable symlink must point at the target path"
    configs = {Path(f).stem for f in files if re.fullmatch(r"/etc/lars/[^/]+\.toml", f)}
    assert configs == ROLE_CONFIGS[role]
    assert "/etc/lars/lars.env" in files
    zfiles = {Path(f).stem for f in files if f.startswith("/etc/lars/zenoh/")}
    assert zfiles == ROLE_ZENOH[role]
    assert (root / "etc/lars/tls").is_dir() and (root / "var/lib/lars/recordings").is_dir()
    assert not any(f.startswith("/opt/lars/venv") for f in files), "--no-venv made a venv"
    # every service config loads and names a Zenoh file that was installed and parses
    for c in ROLE_CONFIGS[role]:
        cfg = load_config(root / f"etc/lars/{c}.toml", ServiceConfig)
        zf = cfg.zenoh.config_file
        assert zf and zf.startswith("/etc/lars/zenoh/"), f"{c}.toml: zenoh.config_file {zf}"
        zenoh.Config.from_file(str(root / zf.lstrip("/")))


def test_custom_prefix_and_etc_are_used_everywhere(tmp_path, systemd_verify):
    root = tmp_path / "root"
    install("--role", "compute", "--root", str(root), "--no-venv", "--prefix", "/srv/lars", "--etc", "/etc/uav")
    etc = root / "etc/uav"
    assert not (root / "etc/lars").exists()
    unit = (root / "etc/systemd/system/lars-mapping.service").read_text()
    assert "ExecStart=/srv/lars/venv/bin/lars run mapping --config /etc/uav/mapping.toml" in unit
    assert "EnvironmentFile=-/etc/uav/lars.env" in unit
    assert "/etc/lars/" not in unit and "/opt/lars/" not in unit
    assert tomllib.loads((etc / "router.toml").read_text())["zenoh"]["config_file"] == "/etc/uav/zenoh/router.json5"
    zr = zenoh.Config.from_file(str(etc / "zenoh/router.json5"))
    assert json.loads(zr.get_json("transport/link/tls/listen_certificate")) == "/etc/uav/tls/compute.pem"
    assert json.loads(zr.get_json("access_control/enabled")) is True
    units = sorted((root / "etc/systemd/system").glob("*.service"))
    r = systemd_verify(units, tmp_path, prefix="/srv/lars")
    assert r.returncode == 0 and r.stderr.strip() == "", f"installed units fail verification:\n{r.stderr}"


def test_existing_configs_are_never_overwritten(tmp_path):
    root = tmp_path / "root"
    etc = root / "etc/lars"
    (etc / "zenoh").mkdir(parents=True)
    (etc / "mapping.toml").write_text('vehicle_id = "mine"\n')
    (etc / "zenoh/compute-client.json5").write_text("{ mode: 'client' }\n")
    r = install("--role", "compute", "--root", str(root), "--no-venv")
    assert (etc / "mapping.toml").read_text() == 'vehicle_id = "mine"\n'
    assert (etc / "zenoh/compute-client.json5").read_text() == "{ mode: 'client' }\n"
    assert (etc / "mapping.toml.new").is_file() and "kept /etc/lars/mapping.toml" in r.stdout
    assert not (etc / "router.toml.new").exists()
    # a second run changes nothing and says so
    before = {p: p.read_bytes() for p in etc.rglob("*") if p.is_file()}
    r2 = install("--role", "compute", "--root", str(root), "--no-venv")
    assert {p: p.read_bytes() for p in etc.rglob("*") if p.is_file()} == before
    assert "unchanged /etc/lars/router.toml" in r2.stdout


@pytest.mark.parametrize("role, extra", [("vision", "vision"), ("compute", "compute"), ("ground", "ground")])
def test_dry_run_writes_nothing_and_installs_the_role_extra(tmp_path, role, extra):
    root = tmp_path / "root"
    root.mkdir()
    r = install("--role", role, "--root", str(root), "--dry-run")
    assert tree(root) == set() and list(root.iterdir()) == [], "--dry-run wrote files"
    pip = [ln for ln in r.stdout.splitlines() if "would run:" in ln and "pip install" in ln and "--upgrade" not in ln]
    assert len(pip) == 1 and pip[0].endswith(f"{REPO}[{extra}]"), pip
    assert "torch" not in r.stdout and "train" not in pip[0]
    assert f"would run: python3 -m venv {root}/opt/lars/venv" in r.stdout
    for c in ROLE_CONFIGS[role]:
        assert f"would install /etc/lars/{c}.toml" in r.stdout
    for u in ROLE_UNITS[role]:
        assert f"would enable {u}.service" in r.stdout


def test_ground_station_credentials_by_gcs_role(tmp_path):
    for gcs, cn in (("observer", "ground-obs"), ("operator", "ground-op")):
        root = tmp_path / gcs
        install("--role", "ground", "--gcs-role", gcs, "--root", str(root), "--no-venv")
        z = zenoh.Config.from_file(str(root / "etc/lars/zenoh/ground.json5"))
        assert json.loads(z.get_json("transport/link/tls/connect_certificate")) == f"/etc/lars/tls/{cn}.pem"
        assert json.loads(z.get_json("mode")) == "client"


def test_insecure_installs_plain_tcp(tmp_path):
    root = tmp_path / "root"
    install("--role", "vision", "--root", str(root), "--no-venv", "--insecure")
    z = zenoh.Config.from_file(str(root / "etc/lars/zenoh/vision-client.json5"))
    assert all(e.startswith("tcp/") for e in json.loads(z.get_json("connect/endpoints")))


def test_tls_warning_only_when_certificates_are_missing(tmp_path):
    root = tmp_path / "root"
    r = install("--role", "vision", "--root", str(root), "--no-venv")
    assert "WARNING" in r.stdout and "vision.pem" in r.stdout
    certs.generate(root / "etc/lars/tls", certs.parse_hosts("vision"))
    r = install("--role", "vision", "--root", str(root), "--no-venv")
    assert "WARNING" not in r.stdout


@pytest.mark.parametrize("args, words", [
    ([], "--role is required"),
    (["--role", "drone"], "--role must be"),
    (["--role", "ground", "--gcs-role", "admin"], "--gcs-role"),
    (["--role", "vision", "--prefix", "relative/path"], "absolute"),
    (["--role", "vision", "--bogus"], "unknown option"),
    (["--role", "vision", "--extras", "vision; rm -rf /"], "--extras"),
])
def test_bad_arguments(tmp_path, args, words):
    r = install(*args, "--root", str(tmp_path), "--dry-run", check=False)
    assert r.returncode == 2 and words in r.stderr, r.stderr
