"""Pieces of the closed-loop trial that need no processes: ground-truth area centre, config files, report."""

import numpy as np

from services.runtime.config import load_config
from tools.closed_loop import TrialOptions, _area_centre, write_configs
from tools.eval_landing import report, suite
from tools.sim.world import SafeMap


def test_area_centre_is_the_interior_of_the_touched_area():
    safe = np.zeros((40, 40), bool)
    safe[5:15, 5:25] = True  # 10 x 20 cells at 0.5 m: centre near (7.5, 5.0) m
    safe[30:35, 30:35] = True
    sm = SafeMap(safe, np.zeros_like(safe, np.uint8), 0.0, 0.0, 0.5, 1.0)
    cx, cy = _area_centre(sm, 3.0, 3.0)  # inside the big area
    assert abs(cx - 7.5) <= 0.5 and abs(cy - 5.0) <= 0.5, (cx, cy)
    cx, cy = _area_centre(sm, 17.0, 17.0)  # outside both: the nearest, the small one
    assert abs(cx - 16.25) <= 0.5 and abs(cy - 16.25) <= 0.5, (cx, cy)


def test_trial_configs_load_with_each_service_class(tmp_path):
    from services.flight.service import FlightConfig
    from services.mapping.service import MappingConfig
    from services.vision.service import VisionConfig
    from tools.sim.runner import SimConfig

    files = write_configs(tmp_path, TrialOptions(scenario="default", seed=3), "tcp/127.0.0.1:7999", 14600)
    for name, cls in (("sim", SimConfig), ("vision", VisionConfig), ("mapping", MappingConfig), ("flight", FlightConfig)):
        cfg = load_config(files[name], cls)
        assert cfg.zenoh.connect == ["tcp/127.0.0.1:7999"], name
    assert "udpin://0.0.0.0:14600" in files["flight"].read_text()
    mapping = load_config(files["mapping"], MappingConfig)
    assert mapping.sites.search["footprint_radius_m"] == 1.0, "the site search uses the simulated vehicle's footprint"
    assert mapping.sites.search["top_k"] == 20, "and keeps the service's other search defaults"
    assert load_config(files["vision"], VisionConfig).calibration == mapping.calibration is not None


def test_a_trials_sim_overrides_merge_with_its_wind_and_reach_the_vehicle(tmp_path):
    """The soak sizes the simulated battery (`sim.vehicle.battery_capacity_mah`) on a trial that
    also has wind: both reach the simulator's config, and the capacity the vehicle server."""
    from tools.sim.mavlink_vehicle import ServerConfig, SimVehicleServer
    from tools.sim.runner import SimConfig
    from tools.sim.vehicle import MultirotorSim
    from tools.soak import soak_battery_mah

    opts = TrialOptions(scenario="default", seed=3, wind_mps=(2.0, -1.0, 0.0),
                        sim={"render": "thread", "vehicle": {"battery_capacity_mah": soak_battery_mah(720.0)}})
    cfg = load_config(write_configs(tmp_path, opts, "tcp/127.0.0.1:7999", 14600)["sim"], SimConfig)
    assert cfg.vehicle.wind_mps == (2.0, -1.0, 0.0) and cfg.render == "thread"
    # the soaks drew ~3750 mAh in 618 s of this search (75% of 5000): the soak's battery keeps
    # over the mission's 25% low mark to the end, with margin
    drawn = 3750.0 / 618.0 * 720.0
    assert 1.0 - drawn / cfg.vehicle.battery_capacity_mah > 0.5, cfg.vehicle.battery_capacity_mah
    server = SimVehicleServer(MultirotorSim(lambda x, y: 0.0), ServerConfig(battery_capacity_mah=cfg.vehicle.battery_capacity_mah))
    assert server.battery.capacity_mah == cfg.vehicle.battery_capacity_mah
    assert load_config(write_configs(tmp_path / "b", TrialOptions(), "tcp/127.0.0.1:7999", 14600)["sim"],
                       SimConfig).vehicle.battery_capacity_mah == 5000.0


def test_suite_mixes_random_adversarial_and_wind():
    s = suite(30)
    names = [o.scenario for o in s]
    assert names.count("random") == 10 and "no_safe_site" in names and "sloped_ramp" in names
    assert len({(o.scenario, o.seed) for o in s}) == 30
    assert any(o.gust_std_mps > 0 for o in s)
    assert sum(o.intruder_at_height_m is not None for o in s) >= 1, "no trial sends a person into the site"


def test_report_computes_table2_figures():
    base = dict(scenario="x", seed=1, phase_durations_s={"FINAL": 10.0}, aborts=0, duration_s=100.0,
                dist_to_area_centre_m=1.0, any_safe_site_exists=True)
    rs = [dict(base, outcome="landed", touchdown_safe=True, dist_to_chosen_m=d, gnss_drift_m=[w, 0.0],
               dist_to_chosen_less_gnss_drift_m=d / 2) for d, w in ((0.01, 0.1), (0.03, 0.3))]
    rs.append(dict(base, outcome="timeout", touchdown_safe=None, dist_to_chosen_m=None, any_safe_site_exists=False))
    text = report(rs)
    assert "mean 0.020 m, variance 0.0001" in text, text
    assert "on safe ground: 2 of 2" in text and "not landed: 1" in text
    assert "own error): mean 0.010 m" in text and "walk: mean 0.200 m, max 0.300 m" in text, text
    assert "LiDAR lock used in 0 of 2 landings" in text and "LiDAR lock sweeps" not in text, text
    # the LiDAR lock: flight's landings that used it, and mapping's sweeps by what became of them
    rs[0]["ground_lock"] = {"flight": {"lidar_lock_used": 40},
                            "mapping": {"lidar_lock:measured": 50, "lidar_lock:unobservable": 7}}
    rs[1]["ground_lock"] = {"mapping": {"lidar_lock:unobservable": 90, "lidar_lock:started": 1}}
    text = report(rs)
    assert "LiDAR lock used in 1 of 2 landings (40 sweeps each on average)" in text, text
    assert "LiDAR lock sweeps (mapping, all landings): unobservable 97, measured 50, started 1" in text, text
    assert "in those" not in text, "no counterfactual without a correction on record"
    rs[0]["dist_to_chosen_without_lock_m"] = 0.11  # with it 0.01 m
    text = report(rs)
    assert "in those 1: touchdown to chosen site mean 0.010 m with the lock, 0.110 m without it" in text, text
    assert "nearer with it in 1" in text, text
    # a person sent into the site: aborted, and how long after they entered its clear radius
    intr = dict(base, outcome="landed", touchdown_safe=True, dist_to_chosen_m=0.02, scenario="default",
                intrusion={"sent_s": 50.0, "enters_site_s": 51.5, "abort_s": 52.0, "abort_after_entry_s": 0.5,
                           "abort_reason": "person entered the site (1.8 m from its centre)"})
    missed = dict(intr, intrusion={"sent_s": 50.0, "enters_site_s": 51.5, "abort_s": None, "abort_after_entry_s": None,
                                   "abort_reason": None})
    text = report(rs + [intr, missed])
    assert "walked into the site in FINAL: 2 trials, aborted in 1" in text and "mean +0.5 s" in text, text
    assert "| default + person |" in text, text
