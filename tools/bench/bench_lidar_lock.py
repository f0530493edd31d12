"""The LiDAR lock (services/mapping/lidarlock.py) on rendered FINAL descents against the truth.

Each flight (tools/bench/flights.py, manoeuvre "final": 4 s of hover at 10 m, then down to 0.5 m
in 20 s) runs through the mapping service's LIO settings with an autopilot-like pose prior whose
position walks like the simulator's GNSS (0.02 m/sqrt(s) and 0.02 m white per axis); the sweeps
of the hover's last ``reference_s`` are remembered, the lock starts when the descent does, and
every later sweep is measured. The truth of the offset is the LIO pose's error against the truth
at the reference (mean over its sweeps) less the same at the sweep: what the lock should add.
Reported per world: the walk since the reference (what FINAL flies off by without the lock),
the lock's error (chain 0's: a later chain's offsets start from a zero of their own), the share
of sweeps measured, the lock's time per sweep, and flight's position error against the truth in
the site's frame with the lock taken as flight takes it (``LidarLockFollower``: the estimate
plus the offset held from FINAL's start plus the correction) and without it, over the descent
and over its last second. ``--manoeuvres final_transit`` flies 5-8 m over at up to 1.5 m/s
before coming down (the lock does not measure while crossing, and from over max_distance_m
beside the reference it anchors a new chain). ``--settings JSON`` sets LidarLockConfig fields;
``--site X Y`` flies over that point, ``--prior-lag-ms`` gives the LIO the autopilot's pose late,
``--wind-drag AX AY`` leans the vehicle against a wind (with gusts) on the same path.

    python -m tools.bench.bench_lidar_lock [--worlds default random:1 ...] [--manoeuvres final final_transit]
        [--cache DIR] [--json F] [--settings '{"max_distance_m": 7.0}']
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from services.flight.mission import LidarLockFollower, MissionConfig  # noqa: E402
from services.mapping.lidarlock import LidarLock, LidarLockConfig  # noqa: E402
from services.mapping.lio import LioConfig, LioPipeline  # noqa: E402
from services.mapping.lio.geometry import rot_to_quat_xyzw  # noqa: E402
from services.mapping.lio.registration import RegistrationConfig  # noqa: E402
from services.mapping.service import LioSettings  # noqa: E402
from tools.bench.eval_lio import IMU_LOOKAHEAD_NS, _ImuFeeder, _sweep_end  # noqa: E402
from tools.bench.flights import STATIC_S, FlightSpec, load_or_render  # noqa: E402

logger = logging.getLogger(__name__)

WORLDS = ("default", "random:1", "random:2", "random:3", "flat")
DESCENT_START_S = STATIC_S + 4.0  # the "final" manoeuvre's hover ends here
WALK_M_SQRT_S = (0.02, 0.02, 0.04)  # tools/sim/vehicle.py GnssNoise
WHITE_M = (0.02, 0.02, 0.04)


def run_flight(world: str, seed: int = 11, cache: str | None = None,
               settings: LidarLockConfig | None = None, manoeuvre: str = "final", prior_lag_s: float = 0.0,
               site_m: tuple[float, float] | None = None, wind_drag_m_s2: tuple[float, float] | None = None) -> dict:
    """One flight: per-sweep lock fixes against the truth, and a summary."""
    name = (f"{manoeuvre}_{world.replace(':', '')}" + ("" if site_m is None else f"_at{site_m[0]:+.0f}{site_m[1]:+.0f}")
            + ("" if wind_drag_m_s2 is None else "_wind"))
    spec = FlightSpec(name, world, manoeuvre, 26.0, seed=seed, site_m=None if site_m is None else tuple(site_m),
                      wind_drag_m_s2=None if wind_drag_m_s2 is None else tuple(wind_drag_m_s2))
    fl = load_or_render(spec, cache)
    p0, R0 = fl.initial_pose()
    # the mapping service's LIO settings (services/mapping/service.py LioSettings)
    cfg = LioConfig(T_body_lidar=fl.T_body_lidar, initial_position_m=tuple(float(v) for v in p0),
                    initial_quat_xyzw=tuple(float(v) for v in rot_to_quat_xyzw(R0)), voxel_m=2.0,
                    plane_max_thickness_m=0.08, plane_min_spread_m=0.2,
                    registration=RegistrationConfig(prior_axes="xy_yaw",
                                                    prior_tilt_std_rad=math.radians(LioSettings().prior_tilt_std_deg)),
                    # as the service starts it (lio.use_autopilot_prior): the attitude of the prior at
                    # the start, not the pose at t = 0 (a vehicle leaning in gusts has turned since)
                    init_from_prior=True)
    pipe = LioPipeline(cfg)
    feed = _ImuFeeder(fl, pipe.add_imu)
    rng = np.random.default_rng(seed)
    cov = np.diag([0.05 ** 2] * 2 + [0.2 ** 2] + [math.radians(2.0) ** 2] * 3)
    lock = LidarLock(settings, seed=seed)
    mc = MissionConfig()
    follow = LidarLockFollower(mc.lidar_lock_settle_sweeps, mc.lidar_lock_smooth_s, mc.lidar_lock_settle_spread_m)
    held = None  # flight's LIO-minus-autopilot offset held from FINAL's start
    walk = np.zeros(3)
    last_ns = None
    ref_err: list[np.ndarray] = []
    rows = []
    for st, xyz, toff, ring in fl.sweeps():
        t_end = _sweep_end(st, toff)
        feed.until(t_end + IMU_LOOKAHEAD_NS)
        T = fl.truth_T(np.array([t_end]))[0]
        dt = 0.1 if last_ns is None else (t_end - last_ns) * 1e-9
        last_ns = t_end
        walk = walk + np.asarray(WALK_M_SQRT_S) * math.sqrt(dt) * rng.standard_normal(3)
        # the autopilot's pose as the LIO gets it: prior_lag_s late (telemetry's latency)
        Tp = T if prior_lag_s <= 0 else fl.truth_T(np.array([t_end - int(prior_lag_s * 1e9)]))[0]
        p = T[:3, 3] + walk + np.asarray(WHITE_M) * rng.standard_normal(3)
        pipe.add_prior(t_end, Tp[:3, 3] + (p - T[:3, 3]), rot_to_quat_xyzw(Tp[:3, :3]), cov)
        res = pipe.register_sweep(st, xyz, toff, ring)
        if res is None:
            continue
        err = res.T_map_body[:3, 3] - T[:3, 3]  # where the LIO (and the sweep) is off the truth
        t_s = t_end * 1e-9
        if t_s < DESCENT_START_S:
            lock.remember(res.stamp_ns, res.points_map, res.T_map_body[:3, 3], res.velocity_map_m_s)
            if t_s >= DESCENT_START_S - lock.s.reference_s:
                ref_err.append(err)
            continue
        if not lock.active:
            lock.start()
        t0 = time.perf_counter()
        fix = lock.add_sweep(res.stamp_ns, res.points_map, res.T_map_body[:3, 3], res.velocity_map_m_s)
        ms = (time.perf_counter() - t0) * 1e3
        truth = (np.mean(ref_err, axis=0) - err)[:2]
        # flight's side (services/flight/mission.py): the estimate p with the held offset, and
        # the lock's correction of it taken as flight takes it; its error against the truth in
        # the site's frame (the truth moved by the LIO's error over the reference)
        live = res.T_map_body[:3, 3] - p
        held = live.copy() if held is None else held
        if fix.measured and fix.std_m <= mc.lidar_lock_max_std_m:
            c = follow.propose(fix.offset_m + (live - held)[:2], fix.chain, fix.offset_m)
            if c is not None and float(np.hypot(*c)) <= mc.lidar_lock_max_correction_m:
                follow.accept(c, t_s)
        flown = (p + held - T[:3, 3] - np.mean(ref_err, axis=0))[:2]
        corr = follow.corr if follow.corr is not None else np.zeros(2)
        # a later chain's offsets start from a zero of their own (flight carries its correction
        # onto it): not comparable with the truth here, counted
        rows.append({"t_s": round(t_s, 2), "height_m": round(float(T[2, 3] - p0[2] + 10.0), 2),
                     "walk_m": float(np.hypot(*truth)), "measured": fix.measured, "why": fix.why, "chain": fix.chain,
                     "lock_err_m": None if fix.offset_m is None or fix.chain else float(np.hypot(*(fix.offset_m - truth))),
                     "std_m": fix.std_m, "info_per_m": fix.information_per_m, "ms": ms,
                     "flown_err_m": float(np.hypot(*(flown + corr))), "flown_err_without_m": float(np.hypot(*flown))})
    errs = np.array([r["lock_err_m"] for r in rows if r["lock_err_m"] is not None])
    walks = np.array([r["walk_m"] for r in rows])
    return {
        "world": world if site_m is None else f"{world} at ({site_m[0]:.1f}, {site_m[1]:.1f})", "manoeuvre": manoeuvre, "sweeps": len(rows), "measured": sum(r["measured"] for r in rows),
        "later_chains": sum(r["chain"] > 0 for r in rows),
        "walk_mean_m": float(walks.mean()), "walk_final_m": float(walks[-1]),
        "lock_err_mean_m": float(errs.mean()) if errs.size else None,
        "lock_err_p95_m": float(np.percentile(errs, 95)) if errs.size else None,
        "lock_err_final_m": rows[-1]["lock_err_m"],
        "ms_median": float(np.median([r["ms"] for r in rows])),
        # flight's position error with the lock taken and without (the last second: the touchdown)
        "flown_err_mean_m": float(np.mean([r["flown_err_m"] for r in rows])),
        "flown_err_without_mean_m": float(np.mean([r["flown_err_without_m"] for r in rows])),
        "flown_err_end_m": float(np.mean([r["flown_err_m"] for r in rows[-10:]])),
        "flown_err_without_end_m": float(np.mean([r["flown_err_without_m"] for r in rows[-10:]])),
        "why": dict(lock.counts), "rows": rows,
    }


def markdown(results: list[dict]) -> str:
    def f(v):
        return "-" if v is None else f"{v:.3f}"
    lines = ["| flight | sweeps measured (later chains) | walk mean m | walk at the end m | lock error mean m | p95 m | "
             "at the end m | flown error mean m, with / without | last 1 s m, with / without | ms per sweep |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        lines.append(f"| {r['manoeuvre']}, {r['world']} | {r['measured']}/{r['sweeps']} ({r['later_chains']}) | "
                     f"{f(r['walk_mean_m'])} | {f(r['walk_final_m'])} | {f(r['lock_err_mean_m'])} | "
                     f"{f(r['lock_err_p95_m'])} | {f(r['lock_err_final_m'])} | {f(r['flown_err_mean_m'])} / "
                     f"{f(r['flown_err_without_mean_m'])} | {f(r['flown_err_end_m'])} / "
                     f"{f(r['flown_err_without_end_m'])} | {r['ms_median']:.1f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", nargs="+", default=list(WORLDS))
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--manoeuvres", nargs="+", default=["final"],
                    help="final: straight down from 10 m; final_transit: 5 m over, then down")
    ap.add_argument("--cache", default=None, help="folder for rendered flights (npz)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--prior-lag-ms", type=float, default=0.0, help="the autopilot's pose this late to the LIO")
    ap.add_argument("--wind-drag", type=float, nargs=2, default=None, metavar=("AX", "AY"),
                    help="a steady wind's drag (m/s^2) the vehicle leans against, with gusts")
    ap.add_argument("--site", type=float, nargs=2, default=None, metavar=("X", "Y"),
                    help="fly over this point of the world (map frame: from the start, its yaw) instead of the start")
    ap.add_argument("--settings", type=json.loads, default={},
                    help='LidarLockConfig fields as JSON, e.g. \'{"reanchor_s": 0}\'')
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    settings = LidarLockConfig(**args.settings)
    results = [run_flight(w, args.seed, args.cache, settings, manoeuvre=m, prior_lag_s=args.prior_lag_ms / 1e3,
                          site_m=args.site, wind_drag_m_s2=args.wind_drag) for m in args.manoeuvres for w in args.worlds]
    sys.stdout.write(markdown(results) + "\n")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
