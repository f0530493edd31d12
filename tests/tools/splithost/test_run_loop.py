"""A whole closed loop across the split-host rig, as a user runs it: `python -m tools.splithost
run-loop` puts vision, the compute host's services and the simulator, and a ground observer in
their own network namespaces on the secure deploy configs (mutual TLS, the router's access
control), and flies the CI world (tools/sim/scenarios/ci_pad.toml) to a touchdown. The
simulator's truth judges the touchdown; the ground observer must have watched it over the radio
link. Two to three minutes on the 2-core CI machine; needs root (namespaces) and the shipped
models."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import zenoh

from tools.splithost.rig import REPO, missing_models

CI_MISSION = {"takeoff_alt_m": 4.0, "search_alt_m": 15.0, "map_alt_m": 8.0, "map_min_alt_m": 6.0,
              "search_extent_m": 30.0, "search_leg_m": 12.0}


@pytest.mark.timeout(480)
def test_closed_loop_across_the_namespaces_on_secure_links_lands_safely(netns_ok, tmp_path):
    if missing_models():
        pytest.skip(f"run-loop needs the shipped models: {missing_models()}")
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "tools.splithost", "run-loop", "--run-dir", str(run), "--scenario", "ci_pad",
           "--timeout", "360", "--prefix", f"lars-t{os.getpid()}"]
    for k, v in CI_MISSION.items():
        cmd += ["--mission", f"{k}={v}"]
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=450)
    detail = f"rc {p.returncode}\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}\nlogs in {run / 'logs'}"
    res = json.loads((run / "result.json").read_text())
    phases = [ph for _, ph, _ in res["phases"]]
    assert res["outcome"] == "landed" and p.returncode == 0, detail
    order = ["PREFLIGHT", "TAKEOFF", "SEARCH", "APPROACH", "MAP", "SELECT", "FINAL", "LANDED"]
    assert [ph for ph in order if ph in phases] == order, detail
    td = res["touchdown"]
    assert td["safe"] is True, f"touched down on unsafe ground ({td['reason']}): {detail}"
    assert abs(td["vertical_speed_mps"]) <= 1.0, f"hard touchdown: {detail}"
    assert res["ground_saw_states"] >= 10, f"the ground station did not watch the flight: {detail}"
    # the links were the secure ones: vision dialled the router over TLS, the ground station too
    for name in ("vision-client.json5", "ground-operator.json5"):
        eps = json.loads(zenoh.Config.from_file(str(run / "zenoh" / name)).get_json("connect/endpoints"))
        assert eps and all(e.startswith("tls/") for e in eps), (name, eps)
