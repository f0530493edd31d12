"""Ground station over HTTP, against a real router and a fake vehicle publishing real messages."""

from __future__ import annotations

import http.client
import json
import re
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request

import cv2
import numpy as np
import pytest
from ground_fake import PHASE, REASON, SERVICES, TARGET, VEHICLE, decode_commands, on_path, wait_for
from support.net import free_port

from services.ground import server
from services.ground.view import downsample_map
from shared_schema import keys as K
from shared_schema.messages import MapSnapshot


def _no_nan(text: str):
    def bad(c):
        raise AssertionError(f"non-JSON constant {c} in response")
    return json.loads(text, parse_constant=bad)


def get(url: str, path: str):
    with urllib.request.urlopen(url + path, timeout=5) as r:
        return r.status, r.headers, r.read()


def get_json(url: str, path: str):
    status, _, body = get(url, path)
    assert status == 200
    return _no_nan(body.decode())


def post(url: str, path: str, body: bytes | None = b"{}", headers: dict | None = None):
    hdrs = {"Content-Type": "application/json"} if headers is None else headers
    req = urllib.request.Request(url + path, data=body, method="POST", headers=hdrs)
    try:
        with urllib.request.urlopen(req, timeout=5) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def wait_full_state(url: str) -> dict:
    """/api/state once every topic and the health of every service arrived."""
    def ready():
        s = get_json(url, "/api/state")
        names = {r["service"] for r in s["services"] if r["alive"] and r["state"]}
        topics = all(s[k] is not None for k in ("state", "telemetry", "odometry", "track", "sites", "preview", "map"))
        return s if topics and names >= set(SERVICES) else None
    s = wait_for(ready, 8.0, 0.1)
    assert s, f"dashboard state never complete: {get_json(url, '/api/state')}"
    return s


def test_state_map_preview_and_events_carry_the_published_values(vehicle, ground):
    gs = ground("operator")
    s = wait_full_state(gs.url)
    msgs = vehicle.messages

    assert s["vehicle"] == VEHICLE and s["role"] == "operator"
    assert s["state"]["phase"] == PHASE and s["state"]["reason"] == REASON
    assert s["state"]["awaiting_approval"] is True
    assert s["state"]["target_m"] == pytest.approx(TARGET.tolist())
    assert on_path(s["telemetry"]["position_m"]), s["telemetry"]["position_m"]
    assert s["telemetry"]["altitude_amsl_m"] is None, "NaN must become null, not invalid JSON"
    assert s["telemetry"]["battery_remaining"] == pytest.approx(0.77)
    assert s["odometry"]["n_features"] == 812
    assert s["track"]["state"] == "TRACKING" and s["track"]["rect"]["angle_deg"] == pytest.approx(15.0)
    assert s["track"]["outline_px"][1] == pytest.approx([220, 70])
    assert s["candidates"]["candidates"][0]["score"] == pytest.approx(0.8)
    assert s["best_site"]["score"] == pytest.approx(0.91) and s["best_site"]["class_id"] == 1
    assert s["preview"]["width"] == 320 and s["preview"]["height"] == 240
    assert s["map"]["n_points"] == len(msgs[K.MAPPING_MAP].points)

    rows = {r["service"]: r for r in s["services"]}
    assert set(rows) == set(SERVICES)
    assert rows["vision"]["state"] == "degraded" and rows["vision"]["drops_total"] == 3
    assert rows["vision"]["last_error"] == "decode:x: bad tag"
    assert rows["mapping"]["state"] == "ok" and rows["mapping"]["last_error"] is None
    assert rows["flight"]["rates_hz"] == {"rx:flight/in": 10.0, "tx:flight/out": 5.0}
    assert rows["flight"]["uptime_s"] >= 100.0 and rows["flight"]["health_age_s"] < 2.0
    assert s["link"]["rates_hz"]["rx:flight/state"] > 0, s["link"]

    m = wait_for(lambda: (lambda j: j if len(j["trajectory"]["telemetry"]) >= 3 else None)(
        get_json(gs.url, "/api/map")), 3.0, 0.1)
    assert m, "the moving autopilot position never made a trajectory"
    snap = m["map"]
    assert snap["n_points"] == 19200 and 0 < len(snap["x_m"]) <= 20000
    assert len(snap["x_m"]) == len(snap["y_m"]) == len(snap["label"])
    assert set(snap["label"]) == {1, 3, 7}, "every class of the published map must survive downsampling"
    assert snap["bounds"] == pytest.approx([-10.0, -15.0, 29.75, 14.75])
    assert m["target_m"] == pytest.approx(TARGET.tolist())
    assert sorted(x["score"] for x in m["sites"]) == pytest.approx([0.55, 0.91])
    traj = m["trajectory"]["telemetry"]
    assert all(on_path(p) for p in traj), traj
    assert m["trajectory"]["odometry"][-1] == pytest.approx([3.1, 2.1, 24.9])
    def unchanged():  # a map the browser already has is not sent again (a newer one may race in)
        seq = get_json(gs.url, "/api/state")["map"]["seq"]
        again = get_json(gs.url, f"/api/map?have={seq}")["map"]
        assert again["seq"] >= seq and (again.get("unchanged") or len(again["x_m"]) == len(snap["x_m"]))
        return again == {"seq": seq, "unchanged": True}
    assert wait_for(unchanged, 3.0), "/api/map?have=<current seq> sent the map again"

    status, headers, jpeg = get(gs.url, "/preview.jpg")
    assert status == 200 and headers["Content-Type"] == "image/jpeg"
    assert jpeg == bytes(msgs[K.VISION_PREVIEW].jpeg)
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (240, 320, 3)

    # Server-Sent Events: the first event is the current state
    host, port = gs.httpd.server_address[:2]
    conn = http.client.HTTPConnection(host, port, timeout=5)
    conn.request("GET", "/events")
    resp = conn.getresponse()
    assert resp.status == 200 and resp.getheader("Content-Type") == "text/event-stream"
    lines = []
    while True:
        line = resp.fp.readline().decode()
        if line.startswith("data: "):
            ev = _no_nan(line[len("data: "):])
            break
        lines.append(line)
    assert "event: state\n" in lines
    assert ev["state"]["phase"] == PHASE and {r["service"] for r in ev["services"]} == set(SERVICES)
    conn.close()

    cfg = get_json(gs.url, "/api/config")
    assert cfg["buttons"] == ["abort", "hold", "approve", "reject", "return", "land_now", "resume"]
    assert cfg["classes"][3]["rgb"] == [60, 180, 60]
    for path, ctype in (("/", "text/html"), ("/static/app.js", "text/javascript"), ("/static/style.css", "text/css")):
        status, headers, body = get(gs.url, path)
        assert status == 200 and headers["Content-Type"].startswith(ctype) and body
    for path in ("/static/../server.py", "/static/%2e%2e/server.py", "/nothing"):
        with pytest.raises(urllib.error.HTTPError) as e:
            get(gs.url, path)
        assert e.value.code == 404


def test_observer_cannot_command(vehicle, ground):
    gs = ground("observer")
    wait_full_state(gs.url)
    assert get_json(gs.url, "/api/config")["buttons"] == []
    for cmd in ("abort", "land_now", "approve"):
        status, body = post(gs.url, f"/api/command/{cmd}")
        assert status == 403, (cmd, status, body)
        assert "observer" in body["error"]
    time.sleep(0.5)
    assert decode_commands(vehicle) == [], "an observer's command reached the bus"
    assert get_json(gs.url, "/api/state")["commands"] == {"sent": 0, "refused": 3}


def test_operator_abort_reaches_the_bus_intact(vehicle, ground):
    gs = ground("operator")
    wait_full_state(gs.url)
    t0 = time.time_ns()
    status, body = post(gs.url, "/api/command/abort")
    assert status == 200 and body["ok"] and body["command"] == "abort"
    got = wait_for(lambda: decode_commands(vehicle), 3.0)
    assert len(got) == 1, got
    key, cmd = got[0]
    assert key == vehicle.keys.gcs_command("abort")
    assert cmd.command == "abort" and cmd.operator == "tester" and cmd.request_id == body["request_id"]
    assert t0 <= cmd.stamp_ns <= time.time_ns()

    # bad requests give clear errors and put nothing on the bus
    assert post(gs.url, "/api/command/selfdestruct")[0] == 404
    assert post(gs.url, "/api/command/hold", headers={})[0] == 415, "a form post without JSON must be refused"
    assert post(gs.url, "/api/command/hold", headers={"Content-Type": "text/plain"})[0] == 415
    assert post(gs.url, "/api/command/hold", b"{not json")[0] == 400
    assert post(gs.url, "/api/command/hold", headers={"Content-Type": "application/json",
                                                      "Origin": "http://evil.example"})[0] == 403
    assert post(gs.url, "/api/elsewhere")[0] == 404
    status, body2 = post(gs.url, "/api/command/hold")
    assert status == 200 and body2["request_id"] > body["request_id"]
    got = wait_for(lambda: len(decode_commands(vehicle)) >= 2 and decode_commands(vehicle), 3.0)
    assert [c.command for _, c in got] == ["abort", "hold"], got
    assert gs.view.stats.snapshot()[1] == {}, "the ground station dropped bus messages"


def test_gone_service_is_shown_gone(vehicle, ground):
    gs = ground("observer")
    wait_full_state(gs.url)
    vehicle.tokens.pop("mapping").undeclare()

    def mapping_row():
        rows = {r["service"]: r for r in get_json(gs.url, "/api/state")["services"]}
        return rows["mapping"] if not rows["mapping"]["alive"] else None
    row = wait_for(mapping_row, 2.0)
    assert row and row["gone_for_s"] is not None, "mapping's token was undeclared but it still shows alive"


def test_downsample_keeps_the_most_confident_point_per_cell():
    rng = np.random.default_rng(0)
    n = 200_000
    pts = np.c_[rng.uniform(0, 100, (n, 2)), rng.uniform(0, 1, n)].astype(np.float32)
    labels = rng.integers(0, 11, n).astype(np.uint8)
    conf = rng.uniform(0, 0.5, n).astype(np.float32)
    labels[7], conf[7] = 9, 1.0  # the one certain point wins its cell
    out = downsample_map(MapSnapshot(stamp_ns=1, voxel_size_m=0.1, points=pts, labels=labels, confidence=conf),
                         max_points=200_000, grid=100)
    assert out["cell_m"] == pytest.approx(1.0, rel=0.01)
    assert len(out["x_m"]) == pytest.approx(100 * 100, rel=0.02)
    near = [i for i, (x, y) in enumerate(zip(out["x_m"], out["y_m"], strict=True))
            if abs(x - round(float(pts[7, 0]), 2)) < 1e-6 and abs(y - round(float(pts[7, 1]), 2)) < 1e-6]
    assert near and out["label"][near[0]] == 9
    small = downsample_map(MapSnapshot(stamp_ns=1, voxel_size_m=0.1, points=pts, labels=labels, confidence=conf),
                           max_points=500, grid=100)
    assert len(small["x_m"]) == 500
    empty = downsample_map(MapSnapshot(stamp_ns=1, voxel_size_m=0.1, points=np.zeros((0, 3), np.float32),
                                       labels=np.zeros(0, np.uint8), confidence=np.zeros(0, np.float32)))
    assert empty["x_m"] == [] and empty["bounds"] is None


def test_bad_arguments_exit_2():
    assert server.main(["--http", "nonsense", "--connect", "tcp/127.0.0.1:1"]) == 2
    assert server.main(["--http", "127.0.0.1:99999", "--connect", "tcp/127.0.0.1:1"]) == 2
    with pytest.raises(SystemExit):
        server.main(["--role", "admin"])


def run_status(endpoint: str, env: dict, vehicle_id: str = VEHICLE) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.runtime.cli", "status", "--connect", endpoint,
                           "--vehicle", vehicle_id, "--once", "--wait", "1.5"],
                          capture_output=True, text=True, timeout=30, env=env)


def test_status_once_prints_services_phase_and_best_site(vehicle, router_endpoint, subprocess_env):
    p = run_status(router_endpoint, subprocess_env)
    assert p.returncode == 0, p.stderr
    out = p.stdout
    assert f"phase: {PHASE} from MAP" in out and "AWAITING APPROVAL" in out
    assert f"reason: {REASON}" in out
    assert "best site: (12.0, -4.0, 0.1) m score 0.91 paved" in out
    assert "(2 sites)" in out
    lines = {ln.split()[0]: ln for ln in out.splitlines() if ln.split() and ln.split()[0] in SERVICES}
    assert set(lines) == set(SERVICES), out
    assert "alive" in lines["mapping"] and " ok " in lines["mapping"]
    assert "degraded" in lines["vision"] and "decode:x: bad tag" in lines["vision"]
    assert "rx:flight/in 10.0" in lines["flight"]
    assert re.search(r"ago\s+3\s+rx:", lines["vision"]), f"vision's drop count: {lines['vision']}"


def test_status_once_without_a_vehicle_exits_1(router_endpoint, subprocess_env):
    p = run_status(router_endpoint, subprocess_env, "nobody")
    assert p.returncode == 1, (p.stdout, p.stderr)
    assert "no service seen" in p.stdout and "phase: - (no flight/state received)" in p.stdout


def test_lars_ground_subprocess_serves_and_stops_on_sigint(vehicle, router_endpoint, subprocess_env):
    # the vehicle sees the ground station by its liveliness token while it runs, and sees it go
    from services.runtime import LivelinessWatcher

    stations = LivelinessWatcher(vehicle.session, vehicle.keys, ground_stations=True)
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    p = subprocess.Popen([sys.executable, "-m", "services.runtime.cli", "ground", "--connect", router_endpoint,
                          "--vehicle", VEHICLE, "--http", f"127.0.0.1:{port}", "--role", "operator",
                          "--operator", "sub"], env=subprocess_env, stderr=subprocess.PIPE, text=True)
    try:
        def phase():
            try:
                return (get_json(url, "/api/state")["state"] or {}).get("phase")
            except (urllib.error.URLError, ConnectionError):
                return None
        assert wait_for(phase, 15.0, 0.2) == PHASE
        status, body = post(url, "/api/command/resume")
        assert status == 200
        got = wait_for(lambda: decode_commands(vehicle), 3.0)
        assert [(c.command, c.operator) for _, c in got] == [("resume", "sub")]
        station = server.station_name("operator", "sub", p.pid)
        assert stations.wait_for(station, True, 5.0), f"no ground station token; seen {stations.alive()}"
        p.send_signal(signal.SIGINT)
        assert p.wait(timeout=5) == 0
        assert stations.wait_for(station, False, 5.0), "the ground station's token outlived it"
    finally:
        stations.close()
        if p.poll() is None:
            p.kill()
            p.wait()
    assert "ground station (operator) for uav7 at http://127.0.0.1:" in p.stderr.read()


def test_malformed_bus_messages_are_dropped_and_counted(vehicle, ground):
    gs = ground("observer")
    wait_full_state(gs.url)
    keys = vehicle.keys
    for key in (keys.topic(K.FLIGHT_STATE), keys.topic(K.MAPPING_MAP), keys.health("vision")):
        vehicle.session.put(key, b"\x93not a message")
    # a valid message of the wrong type on a topic is a decode error too
    vehicle.session.put(keys.topic(K.VISION_PREVIEW), vehicle.messages[K.VISION_TRACK].encode())

    def drops():
        d = get_json(gs.url, "/api/state")["link"]["drops"]
        return d if len(d) == 4 else None
    d = wait_for(drops, 3.0)
    assert d and set(d) == {"decode:flight/state", "decode:mapping/map", "decode:health", "decode:vision/preview"}, d
    s = get_json(gs.url, "/api/state")
    assert s["state"]["phase"] == PHASE and s["link"]["last_error"]
    assert get(gs.url, "/preview.jpg")[0] == 200
