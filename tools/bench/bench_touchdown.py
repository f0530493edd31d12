"""Benchmark of the touchdown under offboard (services/flight/mission.py) in gusts.

The simulator's multirotor (tools/sim/vehicle.py: PX4-like position controller, GNSS-like
estimate) hovers `--burn` seconds over a site 0.8 m up (the handover height) in the evaluation's
default wind (mean (2, -1) m/s, gusts 1 m/s std, 2 s correlation), then touches down on the
mission's own setpoint law (`mission.touchdown_setpoint`) run at 10 Hz on the estimate as it
was one tick earlier (telemetry lag). Reported per `touchdown_xy_gain`: the touchdown's distance
from the site, with the estimate's walk taken out ("walk-free", what the mission can steer; the
walk is the ground lock's part) and as is, mean and 90th percentile over `--seeds` seeded runs,
and the time from the handover to the ground.

Usage: python -m tools.bench.bench_touchdown [--gains 0 1 1.5 2] [--seeds 24] [--json out.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys

import numpy as np

from services.flight.mission import MissionConfig, touchdown_setpoint
from tools.bench.eval_sites import machine
from tools.sim.vehicle import MultirotorSim, Setpoint, WindModel

WIND_MEAN, GUST_STD, GUST_TAU = (2.0, -1.0, 0.0), 1.0, 2.0


def touchdown(seed: int, cfg: MissionConfig, burn_s: float = 15.0, tick_s: float = 0.1,
              dt_s: float = 0.005, timeout_s: float = 60.0) -> dict:
    sim = MultirotorSim(lambda x, y: 0.0, wind=WindModel(WIND_MEAN, GUST_STD, GUST_TAU, seed=seed), seed=seed)
    sim.set_armed(True)
    gear = sim.params.gear_height_m
    site = np.zeros(2)
    hover = np.array([0.0, 0.0, cfg.land_handover_height_m + gear])
    sim.set_setpoint(Setpoint.hold_position(hover))
    per_tick = max(1, round(tick_s / dt_s))
    est_prev = None
    k = 0
    while sim.time_s < burn_s + timeout_s:
        sim.step(dt_s)
        k += 1
        if sim.touchdowns:
            td = np.asarray(sim.touchdowns[0].position_map_m, float)[:2]
            return {"dist_m": float(np.linalg.norm(td - site)),
                    "walk_free_m": float(np.linalg.norm(td + sim.estimator.bias_m[:2] - site)),
                    "time_s": sim.time_s - burn_s}
        if k % per_tick:
            continue
        est = sim.estimate().position_map_m.copy()
        seen = est if est_prev is None else est_prev  # the mission acts on the previous tick's telemetry
        est_prev = est
        if sim.time_s < burn_s:
            continue  # the autopilot holds the hover point while the wind settles
        sim.set_setpoint(Setpoint.hold_position(touchdown_setpoint(site, seen, cfg)))
    return {"dist_m": math.nan, "walk_free_m": math.nan, "time_s": math.nan}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--gains", type=float, nargs="+", default=[0.0, 1.0, 1.5, 2.0])
    p.add_argument("--seeds", type=int, default=24)
    p.add_argument("--burn", type=float, default=15.0)
    p.add_argument("--json")
    a = p.parse_args(argv)
    rows = []
    out = sys.stdout.write
    out(f"# {machine()}; {a.seeds} seeds, wind {WIND_MEAN} m/s "
          f"+ gusts {GUST_STD} m/s std\n")
    out("| touchdown_xy_gain | walk-free mean | walk-free p90 | as is mean | time (s) |\n|---|---|---|---|---|\n")
    for g in a.gains:
        cfg = dataclasses.replace(MissionConfig(), touchdown_xy_gain=g)
        r = [touchdown(s, cfg, burn_s=a.burn) for s in range(a.seeds)]
        wf = np.array([x["walk_free_m"] for x in r])
        d = np.array([x["dist_m"] for x in r])
        t = np.array([x["time_s"] for x in r])
        row = {"gain": g, "walk_free_mean_m": float(np.nanmean(wf)), "walk_free_p90_m": float(np.nanpercentile(wf, 90)),
               "dist_mean_m": float(np.nanmean(d)), "time_mean_s": float(np.nanmean(t)),
               "no_touchdown": int(np.isnan(d).sum())}
        rows.append(row)
        out(f"| {g:g} | {row['walk_free_mean_m']:.3f} m | {row['walk_free_p90_m']:.3f} m | "
            f"{row['dist_mean_m']:.3f} m | {row['time_mean_s']:.1f} |\n")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
