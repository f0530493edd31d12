"""Fault injection on the split-host rig: the real services in network namespaces over Zenoh.

Each test starts only what it needs: the router, flight (real MAVSDK) and the standalone MAVLink
vehicle in the compute namespace, vision (toy model, no tracker) in the vision namespace, and an
observer (tools.splithost.observe) in the compute and/or ground namespace. The mapping test
runs the simulator (small world, low sensor rates) so that mapping builds a map. The mission
stays in SEARCH (no candidate is ever big enough), so every phase change is a failsafe's.
Times are measured from the fault (time.monotonic(), which the namespaces share) to the event
the compute host's observer received. Every link is the secure deploy configs' (mutual TLS, the
router's access control) with certificates made for the run, as on the vehicle.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import time

import pytest
import zenoh

from tools.splithost import faults, netns
from tools.splithost.rig import Rig

log = logging.getLogger(__name__)

pytestmark = pytest.mark.timeout(120)

LEASE_S = 1.0  # deploy/zenoh: lease 1000 ms


def _phases(ev) -> list[str]:
    return [p for _, p, _ in ev.phases()]


def _wait_phase(rig, phase: str, timeout_s: float, since: float | None = None, reason: str | None = None) -> dict:
    ev = rig.events["cmp"]
    e = ev.wait(lambda e: e["phase"] == phase and (reason is None or reason in e["reason"]), timeout_s,
                kind="state", since=since)
    assert e is not None, (f"no {phase}{f' ({reason})' if reason else ''} within {timeout_s} s; phases "
                           f"{ev.phases()}\nflight log:\n{rig.log_tail('flight')}")
    return e


def _wait_alive(rig, service: str, up: bool, timeout_s: float, since: float) -> dict:
    e = rig.events["cmp"].wait(lambda e: e["service"] == service and e["up"] == up, timeout_s, kind="alive",
                               since=since)
    assert e is not None, f"{service} never reported {'alive' if up else 'gone'} within {timeout_s} s after the fault"
    return e


def test_inter_host_link_down_vision_lost_hold_then_search_and_recovery(netns_ok, rig_options):
    opts = rig_options(services=("vision", "flight"), mission={"require_mapping": False, "vision_lost_timeout_s": 4.0})
    with Rig(opts) as rig:
        _wait_phase(rig, "SEARCH", 45)
        ev = rig.events["cmp"]
        assert json.loads(zenoh.Config.from_file(str(rig.configs["zenoh-vision"])).get_json("connect/endpoints")) == [
            f"tls/{rig.topo.addr('inter', 'cmp')}:7447"], "the rig is not on the secure configs"
        # 1. a short outage: the lease runs out, flight HOLDs; the link back, vision's token reappears, SEARCH resumes
        t = faults.link_down(rig, "inter", "vis")
        gone = _wait_alive(rig, "vision", False, 5, since=t)
        hold = _wait_phase(rig, "HOLD", 5, since=t)
        dt_gone, dt_hold = gone["t"] - t, hold["t"] - t
        assert 0.5 * LEASE_S <= dt_gone <= 2.5 * LEASE_S, f"vision reported gone {dt_gone:.2f} s after link down (lease 1 s)"
        assert hold["reason"] == "vision gone" and hold["previous"] == "SEARCH", hold
        assert dt_hold <= dt_gone + 0.5, f"HOLD {dt_hold:.2f} s after link down, vision gone at {dt_gone:.2f} s"
        time.sleep(max(0.0, t + 2.0 - time.monotonic()))
        assert ev.last_state()["phase"] == "HOLD", f"left HOLD with the link still down: {ev.phases()}"
        t_up = faults.link_up(rig, "inter", "vis")
        back = _wait_alive(rig, "vision", True, 15, since=t_up)
        resumed = _wait_phase(rig, "SEARCH", 5, since=t_up, reason="vision back")
        assert resumed["t"] - back["t"] <= 1.0, f"SEARCH resumed {resumed['t'] - back['t']:.2f} s after vision was back"
        log.info(f"short outage: vision gone {dt_gone:.2f} s, HOLD {dt_hold:.2f} s after link down; "
              f"vision back {back['t'] - t_up:.2f} s, SEARCH {resumed['t'] - t_up:.2f} s after link up")

        # 2. a long outage: after vision_lost_timeout_s in HOLD the mission climbs and searches again
        t = faults.link_down(rig, "inter", "vis")
        hold = _wait_phase(rig, "HOLD", 5, since=t)
        again = _wait_phase(rig, "SEARCH", 10, since=t, reason="vision still gone")
        held = again["t"] - hold["t"]
        assert 4.0 - 0.2 <= held <= 4.0 + 1.5, f"held {held:.2f} s before searching again (vision_lost_timeout_s 4 s)"
        t_up = faults.link_up(rig, "inter", "vis")
        back = _wait_alive(rig, "vision", True, 15, since=t_up)
        time.sleep(1.5)
        after = [p for t_, p, _ in ev.phases() if t_ >= again["t"]]
        assert after == ["SEARCH"], f"after vision came back the mission should go on searching: {after}"
        assert "FAILED" not in _phases(ev) and "RETURN" not in _phases(ev), ev.phases()
        log.info(f"long outage: HOLD {hold['t'] - t:.2f} s after link down, SEARCH again after {held:.2f} s in HOLD; "
              f"vision back {back['t'] - t_up:.2f} s after link up")


def test_vision_sigkill_hold_within_1s_and_restart_picked_up(netns_ok, rig_options):
    opts = rig_options(services=("vision", "flight"), mission={"require_mapping": False, "vision_lost_timeout_s": 30.0})
    with Rig(opts) as rig:
        _wait_phase(rig, "SEARCH", 45)
        ev = rig.events["cmp"]
        time.sleep(1.0)
        pid0 = rig.procs["vision"].pid
        t = faults.kill(rig, "vision")
        hold = _wait_phase(rig, "HOLD", 3, since=t)
        gone = _wait_alive(rig, "vision", False, 3, since=t)
        assert hold["t"] - t <= 1.0, f"HOLD {hold['t'] - t:.3f} s after SIGKILL (want <= 1 s)"
        assert hold["reason"] == "vision gone" and hold["previous"] == "SEARCH", hold
        time.sleep(2.0)
        assert ev.last_state()["phase"] == "HOLD", f"resumed without vision: {ev.phases()}"
        t_start = faults.start(rig, "vision")
        assert rig.procs["vision"].pid != pid0
        back = _wait_alive(rig, "vision", True, 30, since=t_start)
        resumed = _wait_phase(rig, "SEARCH", 5, since=t_start, reason="vision back")
        assert resumed["t"] - back["t"] <= 1.0, f"SEARCH {resumed['t'] - back['t']:.2f} s after vision's token"
        assert [p for t_, p, _ in ev.phases() if t_ >= t] == ["HOLD", "SEARCH"], ev.phases()
        log.info(f"SIGKILL: vision gone {gone['t'] - t:.3f} s, HOLD {hold['t'] - t:.3f} s; restart: alive "
              f"{back['t'] - t_start:.2f} s, SEARCH {resumed['t'] - t_start:.2f} s after the start")
        namespaces = rig.topo.namespaces
    # clean-up on exit: the namespaces and everything in them are gone
    left = set(netns.list_namespaces()) & set(namespaces)
    assert not left, f"namespaces left after the rig: {left}"


def test_mapping_restart_rebuilds_the_map_and_mapping_lost_lands_in_place(netns_ok, rig_options, small_world):
    opts = rig_options(vehicle="sim", scenario=str(small_world), services=("vision", "mapping", "flight"),
                       mission={"mapping_lost_timeout_s": 3.0, "mapping_lost_action": "land"},
                       mapping={"snapshot": {"max_points": 500_000}}, sim={"vehicle": {"gnss": "perfect"}})
    with Rig(opts) as rig:
        ev = rig.events["cmp"]
        _wait_phase(rig, "SEARCH", 50)
        # a map worth losing: snapshots growing, sites published
        big = ev.wait(lambda e: e["n_points"] >= 30_000, 30, kind="map")
        assert big is not None, f"the map never grew to 30k points: {[e['n_points'] for e in ev.all('map')]}"
        site = ev.wait(lambda e: e["n_sites"] > 0, 60, kind="sites")
        assert site is not None, ("the map never gave a landing site: "
                                  f"{[(e['n_map_points'], e['rejected']) for e in ev.all('sites')][-3:]}")
        before = ev.all("map")[-1]["n_points"]

        # restart (SIGKILL + start): HOLD while gone, resume once back; the map starts again from nothing
        t_wall = time.time_ns()
        t = faults.kill(rig, "mapping")
        hold = _wait_phase(rig, "HOLD", 3, since=t)
        assert hold["t"] - t <= 1.0 and hold["reason"] == "mapping gone", (hold["t"] - t, hold)
        t_start = faults.start(rig, "mapping")
        back = _wait_alive(rig, "mapping", True, 30, since=t_start)
        _wait_phase(rig, "SEARCH", 5, since=t_start, reason="mapping back")
        time.sleep(6.0)
        snaps = ev.all("map", since=t)
        assert len(snaps) >= 3, f"only {len(snaps)} map snapshots in 6 s after the restart"
        sizes = [s["n_points"] for s in snaps]
        assert all(s["stamp_ns"] > t_wall for s in snaps), "a snapshot of the old map after the restart"
        assert sizes[0] <= 0.5 * before, f"first snapshot after the restart has {sizes[0]} points; before: {before}"
        assert sizes[-1] >= 2 * sizes[0], f"the new map does not grow: {sizes}"
        sites = ev.all("sites", since=t)
        assert sites, "no landing_sites after the restart"
        assert all(s["map_stamp_ns"] > t_wall for s in sites), "landing sites from the old map after the restart"
        assert sites[0]["n_map_points"] <= 0.5 * before, (sites[0], before)
        log.info(f"restart: HOLD {hold['t'] - t:.3f} s after SIGKILL, alive {back['t'] - t_start:.2f} s after the start; "
              f"map {before} points before, then {sizes}")

        # mapping lost for good: HOLD, then after mapping_lost_timeout_s land in place, never at an old site
        old_sites = sum(s["n_sites"] for s in ev.all("sites"))
        assert old_sites > 0, "no landing site was ever published: the stale-site check below would prove nothing"
        t = faults.kill(rig, "mapping")
        hold = _wait_phase(rig, "HOLD", 3, since=t)
        final = _wait_phase(rig, "FINAL", 8, since=t)
        held = final["t"] - hold["t"]
        assert hold["t"] - t <= 1.0, f"HOLD {hold['t'] - t:.3f} s after SIGKILL"
        assert "mapping still gone, landing in place" in final["reason"], final
        assert 3.0 - 0.2 <= held <= 3.0 + 1.5, f"held {held:.2f} s (mapping_lost_timeout_s 3 s)"
        finals = [e for e in ev.all("state") if e["phase"] == "FINAL"]
        assert all(e["target"] is None for e in finals), f"FINAL towards a site of a lost map: {finals[-1]}"
        log.info(f"mapping lost: HOLD {hold['t'] - t:.3f} s, FINAL (land in place, no target) after {held:.2f} s in HOLD; "
              f"{old_sites} sites had been published")


def test_ground_link_lost_mission_goes_on(netns_ok, rig_options):
    opts = rig_options(services=("vision", "flight"), observers=("cmp", "gcs"),
                       mission={"require_mapping": False, "vision_lost_timeout_s": 4.0})
    rig = Rig(opts)
    try:
        rig.up(defer=("flight",))
        gcs, cmp = rig.events["gcs"], rig.events["cmp"]
        assert gcs.wait(lambda e: e["service"] == "vision" and e["up"], 20, kind="alive") is not None, \
            "the ground observer never joined over the radio link"
        t_cut = faults.link_down(rig, "radio", "gcs")
        assert netns.link_state(rig.topo, "radio", "cmp") == "no-carrier"
        rig.start("flight")
        search = _wait_phase(rig, "SEARCH", 45, since=t_cut)
        time.sleep(4.0)
        seen = [p for _, p, _ in cmp.phases(since=t_cut)]
        assert seen[:3] == ["PREFLIGHT", "TAKEOFF", "SEARCH"] and set(seen) == {"PREFLIGHT", "TAKEOFF", "SEARCH"}, \
            f"with the ground link down the mission should run PREFLIGHT -> TAKEOFF -> SEARCH and nothing else: {seen}"
        tel = cmp.all("telemetry", since=search["t"])
        moved = max(((a["position"][0] - tel[0]["position"][0]) ** 2 + (a["position"][1] - tel[0]["position"][1]) ** 2)
                    ** 0.5 for a in tel)
        assert moved >= 1.0, f"the vehicle moved only {moved:.2f} m along the search pattern in 4 s"
        cut_off = [e for e in gcs.all(since=t_cut + 0.5) if e["kind"] in ("state", "telemetry")]
        assert not cut_off, f"the ground station received {len(cut_off)} samples with its link down: the fault did nothing"
        t_up = faults.link_up(rig, "radio", "gcs")
        st = gcs.wait(lambda e: True, 20, kind="state", since=t_up)
        assert st is not None, "the ground station did not see flight/state again after the link came back"
        assert st["phase"] == "SEARCH", st
        assert cmp.last_state()["phase"] == "SEARCH"
        log.info(f"ground link down: SEARCH {search['t'] - t_cut:.1f} s after the cut; moved {moved:.1f} m; "
              f"ground sees SEARCH {st['t'] - t_up:.2f} s after the link is back")
    finally:
        rig.down()


def test_ground_link_lost_returns_home_when_configured(netns_ok, rig_options):
    # mission.gcs_lost_action = "return": flight counts the ground stations by their gcs/alive
    # token (`lars ground` in the ground namespace, over the radio link and the secure router's
    # access control); it takes off only once the station is there, and after the radio is cut
    # the router drops the station when its lease (3 s, ground-client.json5) runs out, and
    # gcs_lost_timeout_s later the vehicle returns
    timeout_s, lease_s = 2.0, 3.0
    opts = rig_options(services=("vision", "flight"), observers=("cmp",), dashboard=True,
                       mission={"require_mapping": False, "vision_lost_timeout_s": 4.0,
                                "gcs_lost_action": "return", "gcs_lost_timeout_s": timeout_s})
    rig = Rig(opts)
    try:
        rig.up()
        _wait_phase(rig, "SEARCH", 60)
        before = [p for _, p, _ in rig.events["cmp"].phases()]
        assert "RETURN" not in before, before
        t_cut = faults.link_down(rig, "radio", "gcs")
        ret = _wait_phase(rig, "RETURN", 20, since=t_cut)
        dt = ret["t"] - t_cut
        assert "ground station gone" in ret["reason"], ret
        assert timeout_s + 0.5 <= dt <= timeout_s + lease_s + 3.0, f"RETURN {dt:.1f} s after the radio was cut"
        log.info(f"ground link down with gcs_lost_action=return: RETURN {dt:.1f} s after the cut")
    finally:
        rig.down()


def test_stale_namespaces_deleted_live_ones_kept(netns_ok):
    dead = subprocess.Popen(["true"])
    dead.wait()
    stale, mine = f"lars-t{dead.pid}-vis", netns.Topology(f"lars-t{os.getpid()}")
    live = mine.ns("gcs")
    try:
        for ns in (stale, live):
            netns.ip("netns", "add", ns)
        gone = netns.delete_stale(netns.Topology("lars-x1"))
        names = netns.list_namespaces()
        assert stale in gone and stale not in names, f"stale {stale} kept: {names}"
        assert live in names, f"a live test rig's namespace {live} was deleted"
        assert netns.delete_stale(mine) == [live] and live not in netns.list_namespaces()
    finally:
        for ns in (stale, live):
            netns.ip("netns", "del", ns, check=False)
