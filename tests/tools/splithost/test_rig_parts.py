"""Parts of the split-host rig that need no root: names and addresses, the adapted deploy
configs, the service configs, the observer's event reader and the CLI's refusals."""

from __future__ import annotations

import json
import tomllib

import pytest

from tools.splithost import cli, netns
from tools.splithost.rig import (
    DEPLOY_ZENOH,
    Events,
    RigError,
    RigOptions,
    adapt_zenoh_config,
    make_certificates,
    write_service_configs,
    write_zenoh_configs,
)


def test_topology_names_and_private_addresses():
    t = netns.Topology("lars")
    assert t.namespaces == ["lars-vis", "lars-cmp", "lars-gcs"]
    assert t.addr("inter", "cmp") == "10.77.1.1" and t.addr("inter", "vis") == "10.77.1.2"
    assert t.addr("radio", "cmp") == "10.77.2.1" and t.addr("radio", "gcs") == "10.77.2.2"
    for ln in t.links:
        assert len(ln.a_if) <= 15 and len(ln.b_if) <= 15, f"{ln}: interface names longer than IFNAMSIZ"
        assert ln.a_addr.endswith("/24") and ln.b_addr.endswith("/24")
    with pytest.raises(ValueError, match="prefix"):
        netns.Topology("other-vis")  # only lars-* names: stale clean-up must never touch others
    with pytest.raises(ValueError, match="10.N"):
        netns.Topology("lars", subnet_base="192.168")
    with pytest.raises(KeyError, match="does not reach"):
        t.link("radio").side("vis")
    assert netns.exec_argv("lars-cmp", ["python", "-V"])[-4:] == ["exec", "lars-cmp", "python", "-V"]


def test_deploy_configs_adapted_to_the_rig(tmp_path):
    import zenoh

    files = write_zenoh_configs(tmp_path, netns.Topology("lars"))
    read = {k: zenoh.Config.from_file(str(p)) for k, p in files.items()}
    assert json.loads(read["router"].get_json("listen/endpoints")) == [
        "tcp/10.77.1.1:7447", "tcp/10.77.2.1:7447", "tcp/127.0.0.1:7447"]
    assert json.loads(read["vision"].get_json("connect/endpoints")) == ["tcp/10.77.1.1:7447"]
    assert json.loads(read["compute"].get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(read["ground"].get_json("connect/endpoints")) == ["tcp/10.77.2.1:7447"]
    # everything else is the deploy file's: lease, scouting off
    assert read["ground"].get_json("transport/link/tx/lease") == "3000"
    assert read["vision"].get_json("transport/link/tx/lease") == "1000"
    assert read["router"].get_json("scouting/multicast/enabled") == "false"
    for p in files.values():
        assert "192.168." not in p.read_text().split("\n", 1)[1].split("//")[0], f"{p}: a deploy address was left"


def test_secure_deploy_configs_adapted_with_the_runs_certificates(tmp_path):
    import zenoh
    from cryptography import x509

    topo = netns.Topology("lars")
    tls = make_certificates(tmp_path / "tls", topo)
    files = write_zenoh_configs(tmp_path / "zenoh", topo, tls_dir=tls, ground_role="observer")
    read = {k: zenoh.Config.from_file(str(p)) for k, p in files.items()}
    assert json.loads(read["router"].get_json("listen/endpoints")) == [
        "tls/10.77.1.1:7447", "tls/10.77.2.1:7447", "tls/127.0.0.1:7447"]
    assert json.loads(read["vision"].get_json("connect/endpoints")) == ["tls/10.77.1.1:7447"]
    assert json.loads(read["ground"].get_json("connect/endpoints")) == ["tls/10.77.2.1:7447"]
    assert read["router"].get_json("access_control/enabled") == "true"
    cert = {k: json.loads(c.get_json("transport/link/tls/connect_certificate")) for k, c in read.items()}
    assert cert == {"router": str(tls / "compute.pem"), "vision": str(tls / "vision.pem"),
                    "compute": str(tls / "compute.pem"), "ground": str(tls / "ground-obs.pem")}
    for p in files.values():
        code = "\n".join(ln.split("//")[0] for ln in p.read_text().splitlines())
        assert "/etc/lars/tls" not in code, f"{p}: a deploy certificate path was left"
    # the router's certificate names every address a client of the rig dials
    c = x509.load_pem_x509_certificate((tls / "compute.pem").read_bytes())
    ips = {str(i) for i in c.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
           .get_values_for_type(x509.IPAddress)}
    assert {"10.77.1.1", "10.77.2.1", "127.0.0.1"} <= ips


def test_adapt_refuses_a_file_without_the_entry(tmp_path):
    src = tmp_path / "odd.json5"
    src.write_text('{ mode: "client" }')
    with pytest.raises(RigError, match="expected one `connect"):
        adapt_zenoh_config(src, tmp_path / "out.json5", "connect", ["tcp/10.77.1.1:7447"])
    assert (DEPLOY_ZENOH / "router.json5").is_file()


def test_service_configs_use_the_adapted_files_and_loopback_mavlink(tmp_path):
    from services.flight.service import FlightConfig
    from services.runtime.config import load_config
    from services.vision.service import VisionConfig

    opts = RigOptions(run_dir=tmp_path, mission={"vision_lost_timeout_s": 4.0},
                      vision={"tracker": {"enabled": False}})
    zen = write_zenoh_configs(tmp_path / "zenoh", netns.Topology("lars"))
    files = write_service_configs(opts, zen)
    assert set(files) == {"sim", "vision", "mapping", "flight", "router"}
    fl = load_config(files["flight"], FlightConfig)
    assert fl.zenoh.config_file == str(zen["compute"])
    assert fl.vehicle["connection_url"] == "udpin://127.0.0.1:14540"
    assert fl.mission["vision_lost_timeout_s"] == 4.0 and fl.mission["search_alt_m"] == 30.0  # demo mission kept
    vi = load_config(files["vision"], VisionConfig)
    assert vi.zenoh.config_file == str(zen["vision"]) and vi.tracker.enabled is False
    sim = tomllib.loads(files["sim"].read_text())
    assert sim["mavlink_host"] == "127.0.0.1" and sim["mavlink_port"] == 14540
    assert tomllib.loads(files["router"].read_text())["zenoh"]["config_file"] == str(zen["router"])


def test_events_reader(tmp_path):
    p = tmp_path / "e.jsonl"
    lines = [{"t": 1.0, "kind": "state", "phase": "SEARCH", "reason": "a"},
             {"t": 2.0, "kind": "state", "phase": "SEARCH", "reason": "a"},
             {"t": 3.0, "kind": "alive", "service": "vision", "up": False},
             {"t": 4.0, "kind": "state", "phase": "HOLD", "reason": "vision gone"}]
    p.write_text("\n".join(json.dumps(x) for x in lines) + '\n{"t": 5.0, "kin')  # a line being written
    ev = Events(p)
    assert ev.phases() == [(1.0, "SEARCH", "a"), (4.0, "HOLD", "vision gone")]
    assert ev.alive("vision") is False and ev.alive("mapping") is None and ev.alive("vision", since=3.5) is None
    assert ev.wait(lambda e: e["phase"] == "HOLD", 0.1, kind="state")["t"] == 4.0
    assert ev.wait(lambda e: e["phase"] == "FINAL", 0.1, kind="state") is None


def test_cli_lists_faults_with_expectations(capsys):
    assert cli.main(["fault", "list"]) == 0
    out = capsys.readouterr().out
    for name in ("link-down", "link-up", "gcs-down", "kill-vision", "restart-mapping"):
        assert name in out, f"fault {name} not listed:\n{out}"
    assert "HOLD" in out


def test_cli_run_loop_without_models_says_so(capsys):
    from tools.splithost.rig import missing_models

    if not missing_models():
        pytest.skip("the trained models are present; run-loop would fly")
    assert cli.main(["run-loop", "--run-dir", "/nonexistent/never-made"]) == 2
    out = capsys.readouterr().out
    assert "model file(s) missing" in out and "fastscnn_sim.onnx" in out, out


def test_cli_up_without_a_vision_model_says_so(tmp_path, capsys, netns_ok):
    assert cli.main(["up", "--run-dir", str(tmp_path), "--vision-model", str(tmp_path / "none.onnx")]) == 2
    out = capsys.readouterr().out
    assert "none.onnx" in out and "--vision-model" in out, out
    assert not (tmp_path / "rig.json").exists(), "up went on without a model"
