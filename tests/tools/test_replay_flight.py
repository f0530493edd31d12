"""Replaying a recorded flight's sensor topics through vision and mapping reproduces its landing
choice (issue 9).

A closed loop on the CI world (simulator, vision, mapping, flight as real processes; the shipped
models on onnxruntime; MAVSDK against the simulated vehicle) records the bus to MCAP while it
flies. Then what the vehicle's sensors and autopilot gave (`sensors/**` and `flight/telemetry`)
and flight's phases (`flight/state`: mapping starts its LIO over when the takeoff ends, as the
live one did) are replayed at the recorded rate, up to the moment the mission chose its site (the
first FlightState in FINAL, itself not replayed), into a fresh vision service and a fresh mapping
service on another router. The replayed system must choose the same class of ground, and the live mission's
site, re-tested by name in the replayed map (as flight re-tests the site it lands on), must pass
there and be as smooth, as level and as stable as the best site the replayed mapping lists, within
a fifth of each limit: over a flat pad many sites tie near the terms' floors, so "the same site" is
"a site as good as the ones the replayed system offers, where the live one was", not the same rank
or score.
"""

from __future__ import annotations

import threading
import time

import pytest
from support.sites_check import assert_as_good, retest

from services.mapping.service import MappingConfig, MappingService
from services.runtime import Bus, Fifo, open_session
from services.runtime.config import load_config
from services.vision.service import VisionConfig, VisionService
from shared_schema import Keys, decode_as
from shared_schema import messages as m
from shared_schema.keys import CAMERA_IMAGE, FLIGHT_STATE, IMU, LIDAR_POINTS, MAPPING_SITES
from tools.closed_loop import TrialOptions, run_trial
from tools.record import read_messages, replay, resolve_keys

CI_MISSION = {"takeoff_alt_m": 4.0, "search_alt_m": 15.0, "map_alt_m": 8.0, "map_min_alt_m": 6.0,
              "search_extent_m": 30.0, "search_leg_m": 12.0}
REPLAYED = ["sensors/**", "flight/telemetry", "flight/state"]


def _start(svc):
    t = threading.Thread(target=svc.run, daemon=True, name=type(svc).__name__)
    t.start()
    return t


def _stop(svc, t) -> None:
    svc.request_stop()
    t.join(timeout=15)
    assert not t.is_alive(), f"{type(svc).__name__} did not stop"


@pytest.mark.timeout(600)
def test_replayed_sensors_through_vision_and_mapping_choose_the_flights_site(tmp_path, client_settings):
    out = tmp_path / "trial"
    res = run_trial(out, TrialOptions(scenario="ci_pad", timeout_s=300, mission=CI_MISSION, print_phases=False,
                                      record=REPLAYED))
    assert res.outcome == "landed", f"the recorded flight did not land: {res.summary()}"
    keys = Keys("uav1")
    rec = out / "flight.mcap"
    # one pass over the recording: the replayed keys' log times and the FINAL FlightStates
    state_key = keys.topic(FLIGHT_STATE)
    replayed = resolve_keys(REPLAYED, "uav1")
    times, finals, per_key, imu_samples, phases = [], [], {}, [], set()
    for r in read_messages(rec, replayed):
        times.append(r.log_time_ns)
        per_key.setdefault(r.key, []).append(r.log_time_ns)
        if r.key == keys.topic(IMU):
            imu_samples.append((r.log_time_ns, decode_as(m.ImuBatch, r.data).stamp_ns.shape[0]))
        elif r.key == state_key:
            msg = decode_as(m.FlightState, r.data)
            if msg.phase == "FINAL" and msg.target_m is not None:
                finals.append((r.log_time_ns, msg))
            elif not finals:
                phases.add(msg.phase)
    assert finals, "the recording holds no FINAL FlightState with a target"
    assert times, "the recording holds no sensor message"
    # the replay ends before the first FINAL state (the site chosen; FINAL would start the lock)
    chosen_log_ns, chosen = finals[0]
    chosen_log_ns -= 1
    until_s = (chosen_log_ns - times[0]) / 1e9
    assert "TAKEOFF" in phases, f"no TAKEOFF before FINAL in the recording: {phases}"
    assert until_s > 10, f"the site was chosen {until_s:.1f} s into the recording"

    zenoh = {"zenoh": client_settings.model_dump(mode="json")}
    vision = VisionService(load_config(out / "config" / "vision.toml", VisionConfig, zenoh))
    mapping = MappingService(load_config(out / "config" / "mapping.toml", MappingConfig, zenoh))
    with open_session(client_settings) as s:
        sites = Fifo(1000)
        Bus(s, keys).subscribe(MAPPING_SITES, sites.put)
        tv, tm = _start(vision), _start(mapping)
        time.sleep(2.0)  # both services up and subscribed (a new publisher needs ~1 s)
        stats = replay(s, rec, rate=1.0, keys=replayed, until_s=until_s)
        time.sleep(2.0)  # the last sweeps and masks fused, a site search published
        _stop(vision, tv)
        _stop(mapping, tm)
    # the replayed mapping started its LIO over when the takeoff ended, as the live one did: the
    # two maps share the autopilot's frame at that moment (without it the replayed map kept the
    # takeoff's tilt and its origin from seconds earlier, and a site smooth in the live map read
    # 17 mm rough in it: CI, stop 27)
    assert mapping.stats.snapshot()[0].get("lio_restarted_after_takeoff") == 1, mapping.stats.snapshot()
    got = [ls for ls in sites.drain() if ls.sites]
    sent = sum(1 for t in times if t <= chosen_log_ns)
    assert stats.messages == sent, (stats, sent)
    # a flight's whole sensor stream was recorded: sweeps and frames at least at half their 10 Hz,
    # IMU samples at 3/4 of 200 Hz (counted by sample: a starved simulator sends fewer, larger
    # batches; fresh-clone CI once recorded 22.6 messages/s where a quiet host records ~45)
    upto = {k: sum(1 for t in v if t <= chosen_log_ns) for k, v in per_key.items()}
    for topic in (LIDAR_POINTS, CAMERA_IMAGE):
        assert upto.get(keys.topic(topic), 0) > 5 * until_s, (topic.suffix, upto, until_s)
    n_imu = sum(n for t, n in imu_samples if t <= chosen_log_ns)
    assert n_imu > 150 * until_s, (n_imu, until_s)
    assert got, f"the replayed mapping published no landing site (vision {vision.stats.snapshot()})"
    best = got[-1].sites[0]
    assert best.class_id == chosen.target_class_id, (
        f"replayed best site is class {best.class_id} at {best.position_m}, the flight chose class "
        f"{chosen.target_class_id} at {chosen.target_m}")
    res2 = retest(mapping, chosen.target_m, chosen.target_class_id)
    assert res2.target is not None and res2.target_reason is None, (
        f"the flight's site {chosen.target_m} fails in the replayed map: {res2.target_reason}")
    # as good as the best site the replayed system offers, term by term: within a fifth of each
    # limit of the best one's roughness, slope and tipping torque. Not by the score: over a flat
    # pad each term is near its floor and noise (sigma_z a few mm, slope a few tenths of a degree,
    # torque 0.02-0.1 N m of a 1 N m limit), so the score spreads by 2-6x between sites of one
    # pad. "Ranked in the listed top 20" failed once that way (0.41 of the best), "at least a
    # quarter of the best's score" once (0.16: torque 0.10 against 0.018 N m); one the replayed
    # map rejects fails the check above
    assert_as_good(res2.target, best, mapping.site_config, "the flight's site")
    # on the same surface: the best replayed site and the flight's site, both in the replayed map.
    # Not against the live map's height: each mapping service takes its map origin from the
    # autopilot's estimate at its own first sweep, and the replay's first sweep comes seconds
    # before the live service's (the recorder starts first), while the simulated estimate's height
    # bias walks 0.04 m/sqrt(s): the two maps' heights differ by that walk (the likely cause of a
    # 0.29 m miss seen once; the one run measured since differed by 0.6 mm)
    assert abs(best.position_m[2] - res2.target.position_m[2]) <= 0.15, (best.position_m, res2.target.position_m)
