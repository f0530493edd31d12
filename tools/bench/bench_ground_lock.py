"""Benchmark of the ground lock (services/vision/ground_lock.py) on the simulator's camera.

A descent from `--top` to `--bottom` metres over a landing site (the default world's pad and
the CI world's pad), the vehicle wandering like one flying on a walking estimate (up to a few
tenths of a metre) and tilting 1.7 deg (std) per frame, rendered at 10 Hz by the simulator's
camera (424 x 240, 69 deg). Each frame goes through `GroundLock.update` with the attitude as
telemetry would give it (the truth rotated by `--att-err-deg` of noise). Reported per run: the
lock's camera position (anchor + offset x true height) against the truth at the bottom and the
worst on the way (a new chain, after lost frames, starts from the truth: the mission carries its
correction across instead), how far the camera truly moved, frames lost, keyframes, and the time per
frame (rectify + ORB + match + RANSAC), median and 95th percentile.

Usage: python -m tools.bench.bench_ground_lock [--seeds 1 2 3] [--top 9] [--bottom 0.3]
       [--att-err-deg 0.1] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

from services.vision.ground_lock import GroundLock
from tools.sim.camera import Camera
from tools.sim.scenario import load_scenario
from tools.sim.world import SimWorld, make_pose

SCENARIOS = Path(__file__).resolve().parents[1] / "sim" / "scenarios"
SITES = {"default": (-4.676, -19.972), "ci_pad": (8.0, 2.0)}  # a site each world's eval chose


def descent(world: SimWorld, site, seed: int, top_m: float, bottom_m: float, att_err_rad: float) -> dict:
    cam = Camera(seed=seed)
    rng = np.random.default_rng(seed)
    lock = GroundLock(cam.info.K, (cam.info.width, cam.info.height), cam.info.D)
    site = np.asarray(site, float)
    g = float(world.height_at(*site))
    xy, v, h, t = site.copy(), np.zeros(2), top_m, 0.0
    errs, ms, lost, anchor, res = [], [], 0, None, None
    while h > bottom_m:
        vz = 1.2 if h > 8 else (0.3 if h < 2.5 else 0.3 + 0.9 * (h - 2.5) / 5.5)  # FINAL's profile
        h -= vz * 0.1
        t += 0.1
        v = 0.9 * v + rng.normal(0, 0.02, 2)
        xy = xy + v * 0.1
        T = make_pose((xy[0], xy[1], g + h), (rng.normal(0, 0.03), rng.normal(0, 0.03), 0.3))
        frame = cam.render_from_body(world, T, stamp_ns=int(t * 1e9))
        T_cam = T @ cam.T_body_camera
        R = make_pose((0, 0, 0), rng.normal(0, att_err_rad, 3))[:3, :3] @ T_cam[:3, :3]
        t0 = time.perf_counter()
        res = lock.update(frame.rgb, R, int(t * 1e9))
        ms.append((time.perf_counter() - t0) * 1e3)
        if res.state != "LOCKED":
            lost += 1
            continue
        if anchor is None or res.anchor_seq != anchor[0]:  # a chain starts at its anchor (offset 0), from the truth
            anchor = (res.anchor_seq, T_cam[:2, 3].copy())
        est = anchor[1] + res.offset_h * (T_cam[2, 3] - g)
        errs.append(float(np.linalg.norm(est - T_cam[:2, 3])))
    return {"frames": len(ms), "lost": lost, "keyframes": res.keyframes if res else 0,
            "chains": res.anchor_seq if res else 0, "moved_m": float(np.linalg.norm(xy - site)),
            "err_bottom_m": errs[-1] if errs else None, "err_max_m": max(errs) if errs else None,
            "ms_median": float(np.median(ms)), "ms_p95": float(np.percentile(ms, 95))}


def _m(v) -> str:
    return "-" if v is None else f"{v:.3f}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    p.add_argument("--worlds", nargs="+", default=list(SITES))
    p.add_argument("--top", type=float, default=9.0)
    p.add_argument("--bottom", type=float, default=0.3)
    p.add_argument("--att-err-deg", type=float, default=0.1)
    p.add_argument("--json")
    a = p.parse_args(argv)
    rows = []
    out = sys.stdout.write
    out(f"machine: {platform.processor() or platform.machine()}, python {platform.python_version()}\n")
    out("| world | seed | frames | lost | keyframes | chains | moved m | error at bottom m | worst m | ms/frame median | p95 |\n")
    out("|---|---|---|---|---|---|---|---|---|---|---|\n")
    for name in a.worlds:
        world = SimWorld(load_scenario(SCENARIOS / f"{name}.toml"))
        for seed in a.seeds:
            r = descent(world, SITES[name], seed, a.top, a.bottom, np.radians(a.att_err_deg))
            r.update(world=name, seed=seed)
            rows.append(r)
            out(f"| {name} | {seed} | {r['frames']} | {r['lost']} | {r['keyframes']} | {r['chains']} | "
                  f"{r['moved_m']:.2f} | {_m(r['err_bottom_m'])} | {_m(r['err_max_m'])} | {r['ms_median']:.1f} | "
                  f"{r['ms_p95']:.1f} |\n")
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
