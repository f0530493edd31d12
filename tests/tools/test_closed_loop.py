"""The whole system closes the loop: simulator, vision, mapping and flight as real processes on a
real Zenoh router, real MAVSDK against the simulated vehicle, real onnxruntime on the shipped
models. A short flight from a low search altitude over the CI world (tools/sim/scenarios/
ci_pad.toml: one paved pad 2 m east of the start) must go through every phase and touch down on
ground the simulator's truth calls safe, close to the site the mission chose.

About one to two minutes on the 2-core CI machine. The touchdown goal of the 30-trial
evaluation (0.05 m) is in BENCHMARKS.md; this test holds the physical envelope of a landing
that did not go wrong: on safe ground, within the site margin (0.2 m) and the simulated GNSS
walk of the chosen site, with the LiDAR lock and the ground lock (both off by default, on
here so that they are flown with the real processes), gently.
"""

from __future__ import annotations

import numpy as np
import pytest

from tools.closed_loop import TrialOptions, run_trial

CI_MISSION = {"takeoff_alt_m": 4.0, "search_alt_m": 15.0, "map_alt_m": 8.0, "map_min_alt_m": 6.0,
              "search_extent_m": 30.0, "search_leg_m": 12.0}


@pytest.mark.timeout(420)
def test_short_closed_loop_lands_on_safe_ground(tmp_path):
    res = run_trial(tmp_path / "trial", TrialOptions(scenario="ci_pad", timeout_s=300,
                                                      mission={**CI_MISSION, "ground_lock_max_height_m": 10.0,
                                                               "lidar_lock": True},
                                                      print_phases=False))
    phases = [p for _, p, _ in res.phases]
    detail = f"{res.summary()}; phases {res.phases}; drops {res.drops}; logs in {res.out_dir}"
    assert res.outcome == "landed", detail
    order = ["PREFLIGHT", "TAKEOFF", "SEARCH", "APPROACH", "MAP", "SELECT", "FINAL", "LANDED"]
    seen = [p for p in phases if p in order]
    assert [p for p in order if p in seen] == order, detail
    assert phases[-1] in ("LANDED", "DISARMED"), detail
    assert res.touchdown_safe is True, f"touched down on unsafe ground ({res.touchdown_reason}): {detail}"
    # The simulated autopilot's GNSS walks 0.02 m/sqrt(s) per axis (0.1 m over a 25 s landing,
    # 0.3 m in one CI run). The ground lock (vision's registration of the ground under the
    # camera; off by default, on here so that it is flown with the real processes) measures that
    # walk in FINAL and the mission flies on the estimate corrected by it: it must have been used,
    # and the touchdown must be within the site's margin (0.2 m: the footprint stays inside the
    # disc the search checked) plus the walk of the chosen site (the lock's live error is still
    # centimetres, BENCHMARKS.md session 15).
    assert res.dist_to_chosen_m is not None and res.gnss_drift_m is not None, detail
    used = res.ground_lock.get("flight", {}).get("ground_lock_used", 0)
    assert used >= 10, f"the ground lock was used on {used} frames ({res.ground_lock}): {detail}"
    # the LiDAR lock (mapping's registration of FINAL's sweeps against those before it; the tree
    # and the car 15-20 m off hold x and y) comes before the ground lock where it is sure. The
    # site lies 4-8 m from where MAP ended (run to run): from over 2.5 m beside (max_distance_m)
    # the sweeps are not measured against that reference, and over the site a new chain is
    # anchored (mapping's "reanchored"). With only the tree and the car 15-20 m off, the upright
    # information is weak: how many sweeps are measured varies run to run (1-33 of ~200 here; the
    # rest "unobservable"), so this holds the wiring, not the lock's yield: it started once, every
    # FINAL sweep was accounted for by a reason, and flight judged (took, settled on, or found
    # unsure) at least half of what mapping measured. Its accuracy is test_lidarlock's and
    # tools/bench/bench_lidar_lock.py's
    fl = {k.split("_", 2)[2]: n for k, n in res.ground_lock.get("flight", {}).items() if k.startswith("lidar_lock_")}
    ll = {k.split(":", 1)[1]: n for k, n in res.ground_lock.get("mapping", {}).items() if k.startswith("lidar_lock:")}
    assert ll.get("started") == 1, f"the LiDAR lock did not start once in FINAL ({res.ground_lock}): {detail}"
    final_s = res.phase_durations_s.get("FINAL", 0.0)
    swept = sum(n for k, n in ll.items() if k not in ("started", "reanchored"))
    assert swept >= 3.0 * final_s, f"{swept} FINAL sweeps accounted for in {final_s:.0f} s ({res.ground_lock})"
    judged = sum(fl.get(k, 0) for k in ("used", "settling", "unsure", "correction_too_large"))
    assert judged >= 0.5 * ll.get("measured", 0), f"flight judged {judged} of {ll.get('measured')} offsets ({res.ground_lock})"
    walk = float(np.hypot(*res.gnss_drift_m))
    assert res.dist_to_chosen_m <= 0.2 + walk, f"{res.dist_to_chosen_m:.3f} m from the chosen site (the GNSS " \
                                               f"walked {walk:.3f} m): {detail}"
    assert abs(res.touchdown_vertical_speed_mps) <= 1.0, f"hard touchdown: {detail}"
    assert res.touchdown_tilt_deg <= 10.0, f"tilted touchdown: {detail}"
    assert (tmp_path / "trial" / "result.json").exists() and (tmp_path / "trial" / "topdown.png").exists()


@pytest.mark.timeout(480)
def test_a_person_walking_into_the_site_in_final_makes_it_abort_and_land_elsewhere(tmp_path):
    # When the vehicle is 4 m above the site, the simulator sends a person walking straight
    # through it (4 m before it to 10 m past, 1.3 m/s). The mapping service's per-sweep watch
    # must see them and the mission abort before they reach the centre (1.5 s after entering
    # the 2 m clear radius), then land on safe ground with nobody under the vehicle.
    res = run_trial(tmp_path / "trial", TrialOptions(scenario="ci_pad", timeout_s=360, mission=CI_MISSION,
                                                      print_phases=False, intruder_at_height_m=4.0))
    detail = f"{res.summary()}; phases {res.phases}; intrusion {res.intrusion}; logs in {res.out_dir}"
    assert res.intrusion is not None, f"the vehicle never came 4 m above its site: {detail}"
    assert res.intrusion["abort_s"] is not None, f"no abort after the person was sent: {detail}"
    assert "entered the site" in res.intrusion["abort_reason"], detail
    assert res.intrusion["abort_after_entry_s"] <= 1.5, f"aborted after the person reached the centre: {detail}"
    assert res.outcome == "landed" and res.touchdown_safe is True, detail
