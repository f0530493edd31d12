"""Benchmark of the close look (services/mapping/closelook.py) against simulator ground truth.

Per world (a scenario and a seed), sites are drawn at random in the 60 x 60 m round the start
and judged by the truth (`world.evaluate_sites`, the vehicle's footprint, the world's 3 cm
roughness limit): `--per-kind` truly rough ones and as many truly safe ones. Over each, a
descent from 4.8 to 1.2 m is rendered with the simulator's LiDAR (its Bpearl, range noise and
mount), one sweep per `--step-m`, the vehicle 0.1 m (1 sigma) off the site and leaning 2 deg
(1 sigma) into the wind; each sweep goes to the map frame with a LIO-sized pose error (3 cm
horizontal, 2 cm height, 0.3 deg, 1 sigma) and is fed to `CloseLook` with the mapping service's
defaults and, as the closed loop sets it, the scenario's footprint plus the search's margin as the
radius (`--config` overrides fields). Reported: the share of rough sites called rough
(detected), of safe sites called rough (false aborts) and left unseen, the height at which
the verdict was first reached, and the wall time of each sweep the look judged.

Usage: python -m tools.bench.bench_closelook [--world rough_paved:128 ...] [--per-kind 8] [--json out.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time

import numpy as np

from services.mapping.closelook import CloseLook, CloseLookConfig
from services.mapping.service import MappingConfig, SiteSearchConfig
from tools.bench.eval_sites import WorldSpec, machine

DEFAULT_WORLDS = ("rough_paved:128", "rough_paved:110", "default:102", "random:100", "sloped_ramp:107")


def default_config() -> CloseLookConfig:
    m = MappingConfig()
    return m.close_look.core(SiteSearchConfig.from_dict(dict(m.sites.search)).candidate_radius_m)


def descend(world, scn, xy: np.ndarray, cfg: CloseLookConfig, rng: np.random.Generator, step_m: float = 0.1,
            judge_ms: list[float] | None = None):
    """(verdict, height of the first verdict other than unseen or None) of one rendered descent;
    judge_ms, if given, gets the wall time (ms) of each `add_sweep` that judged a window (the
    mapping service's cost per sweep in the band)."""
    from tools.sim.lidar import Lidar
    from tools.sim.world import make_pose

    lidar = Lidar.from_config(scn.lidar, seed=int(rng.integers(1 << 31)))
    g = float(world.height_at(xy[0], xy[1]))
    site = np.array([xy[0], xy[1], g])
    look = CloseLook(cfg)
    off = rng.normal(0.0, 0.1, 2)
    first = None
    for k, h in enumerate(np.arange(4.8, 1.2 - 1e-9, -step_m)):
        tilt = np.radians(rng.normal(0.0, 2.0, 2))
        T = make_pose((xy[0] + off[0], xy[1] + off[1], g + h), (tilt[0], tilt[1], float(rng.uniform(-math.pi, math.pi))))
        T_lidar = T @ lidar.T_body_lidar
        sweep = lidar.render(world, T_lidar, k * 100_000_000)
        err = make_pose(tuple(rng.normal(0.0, [0.03, 0.03, 0.02])), tuple(np.radians(rng.normal(0.0, 0.3, 3))))
        T_map = err @ T_lidar
        pts = sweep.xyz_m.astype(np.float64) @ T_map[:3, :3].T + T_map[:3, 3]
        n0, t0 = look.judged, time.perf_counter()
        v = look.add_sweep(pts, (err @ T)[:3, 3], site)
        if judge_ms is not None and look.judged > n0:
            judge_ms.append(1e3 * (time.perf_counter() - t0))
        if first is None and v.state != "unseen":
            first = float(h)
    return look.verdict_for(site), first


def run_world(spec: str, per_kind: int, cfg: CloseLookConfig, seed: int, step_m: float,
              radius_set: bool = False) -> list[dict]:
    from tools.sim.scenario import load_scenario
    from tools.sim.world import Reason, SimWorld

    w = WorldSpec.parse(spec)
    scn = load_scenario(w.scenario, seed=w.seed).resolved()
    world = SimWorld.from_scenario(scn)
    if not radius_set:  # as the closed loop configures mapping: the scenario's footprint + the margin
        cfg = dataclasses.replace(cfg, radius_m=scn.landing.footprint_radius_m + SiteSearchConfig().margin_m)
    rng = np.random.default_rng(seed)
    X, Y = rng.uniform(-30, 30, 4000), rng.uniform(-30, 30, 4000)
    c = world.evaluate_sites(X, Y, None, 0, None, None, search_only=False)
    reason = np.asarray(c.reason)
    rows = []
    for kind, pool in (("rough", np.flatnonzero(reason == int(Reason.ROUGH))), ("safe", np.flatnonzero(c.safe))):
        for j in rng.choice(pool, min(per_kind, len(pool)), replace=False):
            ms: list[float] = []
            v, first = descend(world, scn, np.array([X[j], Y[j]]), cfg, rng, step_m, ms)
            rows.append({"world": spec, "kind": kind, "radius_m": cfg.radius_m, "xy": [round(float(X[j]), 2), round(float(Y[j]), 2)],
                         "judge_ms": [round(t, 2) for t in ms],
                         "true_roughness_m": round(float(c.roughness_m[j]), 3), "state": v.state,
                         "bump_cells": v.bump_cells, "max_residual_m": round(v.max_residual_m, 3),
                         "coverage": round(v.coverage, 2), "first_verdict_height_m": first})
    return rows


def summarize(rows: list[dict]) -> dict:
    out = {}
    for kind in ("rough", "safe"):
        r = [x for x in rows if x["kind"] == kind]
        if not r:
            continue
        hs = [x["first_verdict_height_m"] for x in r if x["first_verdict_height_m"] is not None]
        out[kind] = {"n": len(r), **{s: sum(x["state"] == s for x in r) for s in ("rough", "smooth", "unseen")},
                     "first_verdict_height_m_median": float(np.median(hs)) if hs else None}
    ms = np.array([t for x in rows for t in x.get("judge_ms", [])])
    if ms.size:
        out["judge_ms"] = {"n": int(ms.size), "median": round(float(np.median(ms)), 2),
                           "p95": round(float(np.percentile(ms, 95)), 2), "max": round(float(ms.max()), 2)}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--world", action="append", metavar="NAME[:SEED]", help=f"default: {', '.join(DEFAULT_WORLDS)}")
    ap.add_argument("--per-kind", type=int, default=8, help="truly rough and truly safe sites per world")
    ap.add_argument("--step-m", type=float, default=0.1, help="descent between sweeps")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--config", action="append", default=[], metavar="FIELD=VALUE", help="CloseLookConfig override")
    ap.add_argument("--json", metavar="FILE")
    a = ap.parse_args(argv)
    cfg = default_config()
    for kv in a.config:
        k, _, v = kv.partition("=")
        if not hasattr(cfg, k):
            ap.error(f"--config {kv}: CloseLookConfig has no field {k}")
        cfg = dataclasses.replace(cfg, **{k: type(getattr(cfg, k))(v) if not isinstance(getattr(cfg, k), bool) else v == "true"})
    t0 = time.perf_counter()
    rows = []
    for spec in a.world or DEFAULT_WORLDS:
        rows += run_world(spec, a.per_kind, cfg, a.seed, a.step_m, radius_set=any(k.startswith("radius_m=") for k in a.config))
    summary = summarize(rows)
    wall = time.perf_counter() - t0
    out = sys.stdout.write
    out(f"# close look: {machine()}; {len(rows)} descents in {wall:.0f} s\n")
    out(f"# config: {dataclasses.asdict(cfg)}\n")
    out("| sites | n | called rough | smooth | unseen | first verdict at (median m) |\n")
    out("|---|---|---|---|---|---|\n")
    for kind, s in summary.items():
        if kind == "judge_ms":
            continue
        out(f"| truly {kind} | {s['n']} | {s['rough']} | {s['smooth']} | {s['unseen']} | {s['first_verdict_height_m_median']} |\n")
    if "judge_ms" in summary:
        j = summary["judge_ms"]
        out(f"# per sweep judged (add_sweep: level the sweep, judge the window; this process's threads): "
            f"median {j['median']} ms, p95 {j['p95']} ms, max {j['max']} ms over {j['n']} sweeps\n")
    for r in rows:
        if (r["kind"] == "safe") == (r["state"] == "rough") or r["state"] == "unseen":
            out(f"  {r['world']} {r['kind']} at {r['xy']}: {r['state']} ({r['bump_cells']} cells, "
                f"{r['max_residual_m']} m, true {r['true_roughness_m']} m, {r['coverage']:.0%} seen)\n")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"machine": machine(), "config": dataclasses.asdict(cfg), "summary": summary, "rows": rows,
                       "wall_s": wall}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
