"""Closed-loop landing evaluation over randomized and adversarial scenarios (the paper's Table 2).

    python -m tools.eval_landing --trials 30 [--out out/eval_landing] [--json results.json]
        [--mission '{"lidar_lock": true}']

Trials cycle through a suite: randomized worlds by seed, the adversarial scenarios (pad beside
trees, flat water beside paved ground, sloped paved ramp, rough paved, no safe site at all, a
person walking into the site during FINAL), and wind gusts; each trial is a full run of the real processes (tools/closed_loop.py). Reports the
mean and variance of the touchdown distance to the chosen site (Table 2), the success rate
(touched down), the safety rate (every touchdown on truly safe ground), correct "no site"
answers where nothing is safe, whether and how fast the mission aborted when a person walked
into its site, and the time per phase.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np

from services.runtime import setup_logging

from .closed_loop import INTRUSION_RADIUS_M, TrialOptions, run_trial

log = logging.getLogger("eval_landing")

# "intruder": the default world, with a person sent walking through the site when the vehicle
# is 4 m above it in FINAL (TrialOptions.intruder_at_height_m)
ADVERSARIAL = ["pad_beside_trees", "water_near_paved", "sloped_ramp", "rough_paved", "no_safe_site", "intruder"]
INTRUDER_HEIGHT_M = 4.0


def suite(n: int, seed0: int = 100) -> list[TrialOptions]:
    """n trials: every 3rd randomized, the adversarial scenarios in turn, and the default world
    with gusts; seeds differ per trial so no two trials are the same."""
    out = []
    for i in range(n):
        kind = i % 3
        if kind == 0:
            out.append(TrialOptions(scenario="random", seed=seed0 + i, print_phases=False))
        elif kind == 1:
            name = ADVERSARIAL[(i // 3) % len(ADVERSARIAL)]
            if name == "intruder":
                out.append(TrialOptions(scenario="default", seed=seed0 + i, intruder_at_height_m=INTRUDER_HEIGHT_M,
                                        print_phases=False))
            else:
                out.append(TrialOptions(scenario=name, seed=seed0 + i, print_phases=False))
        else:
            out.append(TrialOptions(scenario="default", seed=seed0 + i, wind_mps=(2.0, -1.0, 0.0),
                                    gust_std_mps=1.0, print_phases=False))
    return out


def report(results: list[dict]) -> str:
    landed = [r for r in results if r["outcome"] == "landed"]
    d = np.array([r["dist_to_chosen_m"] for r in landed if r["dist_to_chosen_m"] is not None])
    dc = np.array([r["dist_to_area_centre_m"] for r in landed if r["dist_to_area_centre_m"] is not None])
    safe = [r for r in landed if r["touchdown_safe"]]
    nosite = [r for r in results if not r["any_safe_site_exists"]]
    nosite_ok = [r for r in nosite if r["outcome"] != "landed"]
    lines = [f"trials: {len(results)}; touched down: {len(landed)}; on safe ground: {len(safe)} of {len(landed)}",
             f"worlds with no safe site: {len(nosite)}, of which not landed: {len(nosite_ok)}"]
    if d.size:
        lines.append(f"touchdown to chosen site: mean {d.mean():.3f} m, variance {d.var():.4f} m^2, max {d.max():.3f} m")
    own = np.array([r["dist_to_chosen_less_gnss_drift_m"] for r in landed
                    if r.get("dist_to_chosen_less_gnss_drift_m") is not None])
    walk = np.array([float(np.hypot(*r["gnss_drift_m"])) for r in landed if r.get("gnss_drift_m") is not None])
    locked = [r for r in landed if (r.get("ground_lock") or {}).get("flight", {}).get("ground_lock_used", 0) > 0]
    if landed:
        used = [r["ground_lock"]["flight"]["ground_lock_used"] for r in locked]
        lines.append(f"ground lock used in {len(locked)} of {len(landed)} landings"
                     + (f" ({np.mean(used):.0f} frames each on average); with it FINAL corrects the walk, so the "
                        "next line's walk taken out over-corrects" if locked else ""))
    lidar = [r for r in landed if (r.get("ground_lock") or {}).get("flight", {}).get("lidar_lock_used", 0) > 0]
    if landed:
        lines.append(f"LiDAR lock used in {len(lidar)} of {len(landed)} landings"
                     + (f" ({np.mean([r['ground_lock']['flight']['lidar_lock_used'] for r in lidar]):.0f} sweeps each "
                        "on average); it takes the walk out where it holds, so the next line's walk taken out "
                        "over-corrects there" if lidar else ""))
        pair = [(r["dist_to_chosen_m"], r["dist_to_chosen_without_lock_m"]) for r in lidar
                if r.get("dist_to_chosen_without_lock_m") is not None and r["dist_to_chosen_m"] is not None]
        if pair:
            a = np.array(pair)
            lines.append(f"  in those {len(a)}: touchdown to chosen site mean {a[:, 0].mean():.3f} m with the lock, "
                         f"{a[:, 1].mean():.3f} m without it (the touchdown moved back by its last correction); "
                         f"nearer with it in {int((a[:, 0] < a[:, 1]).sum())}")
        why: dict[str, int] = {}
        for r in landed:  # mapping's side: what became of the FINAL sweeps
            for k, n in (r.get("ground_lock") or {}).get("mapping", {}).items():
                why[k.split(":", 1)[-1]] = why.get(k.split(":", 1)[-1], 0) + n
        if why:
            lines.append("LiDAR lock sweeps (mapping, all landings): "
                         + ", ".join(f"{k} {n}" for k, n in sorted(why.items(), key=lambda kv: -kv[1])))
    if own.size:
        lines.append(f"same with the autopilot's GNSS walk over the landing taken out (the system's own error): "
                     f"mean {own.mean():.3f} m, variance {own.var():.4f} m^2, max {own.max():.3f} m; "
                     f"the walk: mean {walk.mean():.3f} m, max {walk.max():.3f} m")
    if dc.size:
        lines.append(f"touchdown to the safe area's centre: mean {dc.mean():.2f} m, max {dc.max():.2f} m")
    intr = [r for r in results if r.get("intrusion")]
    if intr:
        ab = [r["intrusion"] for r in intr if r["intrusion"].get("abort_s") is not None]
        lag = [i["abort_after_entry_s"] for i in ab]
        lines.append(f"a person walked into the site in FINAL: {len(intr)} trials, aborted in {len(ab)}"
                     + (f" ({', '.join(i['abort_reason'] for i in ab)}); abort after the person entered "
                        f"{INTRUSION_RADIUS_M:.0f} m of the site: mean {np.mean(lag):+.1f} s, max {np.max(lag):+.1f} s"
                        if ab else ""))
    phases: dict[str, list[float]] = {}
    for r in results:
        for p, t in r["phase_durations_s"].items():
            phases.setdefault(p, []).append(t)
    lines.append("time per phase (mean s): " + ", ".join(f"{p} {np.mean(v):.1f}" for p, v in phases.items()))
    lines.append("")
    lines.append("| # | scenario | seed | outcome | safe | d_site m | d_site less GNSS walk m | d_centre m | aborts | s |")
    lines.append("|---|---|---|---|---|---|---|---|---|---|")
    for i, r in enumerate(results):
        def f(v, fmt):
            return "-" if v is None else format(v, fmt)
        lines.append(f"| {i} | {r['scenario']}{' + person' if r.get('intrusion') else ''} | {r['seed']} | {r['outcome']} | {f(r['touchdown_safe'], '')} | "
                     f"{f(r['dist_to_chosen_m'], '.3f')} | {f(r.get('dist_to_chosen_less_gnss_drift_m'), '.3f')} | "
                     f"{f(r['dist_to_area_centre_m'], '.2f')} | {r['aborts']} | "
                     f"{r['duration_s']:.0f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--trials", type=int, default=30)
    p.add_argument("--out", default="out/eval_landing")
    p.add_argument("--json")
    p.add_argument("--timeout", type=float, default=420.0)
    p.add_argument("--mission", type=json.loads, default={},
                   help="overrides of the flight mission's settings in every trial, as JSON")
    args = p.parse_args(argv)
    if not isinstance(args.mission, dict):
        p.error("--mission: a JSON object of mission settings")
    setup_logging("INFO", "eval")
    results = []
    for i, opts in enumerate(suite(args.trials)):
        opts.timeout_s = args.timeout
        opts.mission = {**args.mission, **opts.mission}
        res = run_trial(Path(args.out) / f"trial_{i:02d}", opts)
        log.info("trial %d/%d: %s", i + 1, args.trials, res.summary())
        results.append(asdict(res))
        if args.json:
            Path(args.json).write_text(json.dumps(results, indent=2))
    sys.stdout.write(report(results) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
