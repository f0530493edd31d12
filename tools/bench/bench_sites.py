"""Benchmark of the landing-site search (services/mapping/sites.py).

Measures, on a synthetic labelled terrain of 32 x 32 m at three map sizes (the density
grows with the size, so the candidate count stays about the same):
- the vectorised search (`search_sites`), best of `--repeat` runs, with a per-step split;
- a straightforward loop over the same candidates calling Open3D's `segment_plane` for
  each (kd-tree disc query, std of z, RANSAC plane, slope), the per-candidate baseline;
- the ratio of the two;
- the PX4 safe_landing_planner rule on the same map, for reference.

Usage: python -m tools.bench.bench_sites [--sizes 50000 200000 1000000] [--repeat 5]
       [--loop-max 4000] [--json out.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import platform
import time

import numpy as np

from services.mapping.px4_slp import px4_slp_search
from services.mapping.sites import (
    SiteSearchConfig,
    _clean,
    _downsample_centres,
    _evaluate_class,
    _MapGrids,
    search_sites,
)
from shared_schema.classes import BUILDING, GRASS, PAVED, SAND, VEGETATION, VEHICLE

EXTENT_M = 32.0


def make_terrain(n_points: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Synthetic landing-zone map: gentle hills, a paved pad with a ramp and rocks, grass,
    a sand patch, a water pond (no echoes), a building block, a car and trees; 3 cm noise.
    Returns points (N,3) float64 m (map frame) and labels (N,) int64."""
    rng = np.random.default_rng(seed)
    half = EXTENT_M / 2
    m = int(n_points * 1.15)
    xy = rng.uniform(-half, half, (m, 2))
    x, y = xy[:, 0], xy[:, 1]
    z = 0.4 * np.sin(x / 6.0) * np.cos(y / 7.0) + 0.15 * np.sin(x / 2.3 + 1.0)
    lab = np.full(m, GRASS, dtype=np.int64)
    pad = (np.abs(x + 6) < 7) & (np.abs(y - 4) < 6)
    lab[pad] = PAVED
    z[pad] = 0.02 * x[pad]  # the pad itself is nearly level ...
    ramp = pad & (x > -2)
    z[ramp] = 0.02 * x[ramp] + np.tan(np.radians(12)) * (x[ramp] + 2)  # ... with a 12 deg ramp
    for cx, cy in rng.uniform([-12, -1], [-3, 9], (6, 2)):  # rocks on the pad
        rock = np.hypot(x - cx, y - cy) < 0.25
        z[rock] += 0.15
    sand = np.hypot(x - 9, y + 8) < 4
    lab[sand] = SAND
    pond = np.hypot(x + 8, y + 9) < 3.5
    keep = ~pond
    xy, z, lab = xy[keep], z[keep], lab[keep]
    # Objects: a building block, a car on the pad edge, trees (canopy points above ground).
    parts = [np.c_[xy, z + rng.normal(0, 0.03, z.size)]]
    labs = [lab]
    nb = n_points // 40
    b = np.c_[rng.uniform(5, 12, nb), rng.uniform(6, 13, nb), rng.uniform(0, 6, nb)]
    parts.append(b)
    labs.append(np.full(nb, BUILDING))
    nc = n_points // 400
    c = np.c_[rng.uniform(-1.5, 0.5, nc), rng.uniform(8.0, 9.0, nc), rng.uniform(0.1, 1.5, nc)]
    parts.append(c)
    labs.append(np.full(nc, VEHICLE))
    for tx, ty in rng.uniform(-half + 2, half - 2, (8, 2)):
        nt = n_points // 400
        r = np.sqrt(rng.uniform(0, 1, nt)) * 1.5
        a = rng.uniform(0, 2 * np.pi, nt)
        parts.append(np.c_[tx + r * np.cos(a), ty + r * np.sin(a), rng.uniform(2, 5, nt)])
        labs.append(np.full(nt, VEGETATION))
    pts = np.concatenate(parts)
    labels = np.concatenate(labs)
    sel = rng.permutation(pts.shape[0])[:n_points]
    return pts[sel], labels[sel]


def loop_open3d(pts: np.ndarray, labels: np.ndarray, cls: int, cfg: SiteSearchConfig, max_candidates: int):
    """The per-candidate baseline: one Open3D segment_plane call per candidate.

    Returns (seconds per candidate, number of candidates timed, number that passed)."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    cls_pts = pts[labels == cls]
    centres = _downsample_centres(cls_pts[:, :2], cfg.candidate_spacing_m)[:max_candidates]
    r = cfg.candidate_radius_m
    area = math.pi * r * r
    t0 = time.perf_counter()
    tree = cKDTree(cls_pts[:, :2])
    passed = 0
    for c in centres:
        idx = tree.query_ball_point(c, r)
        if len(idx) < cfg.min_density_per_m2 * area:
            continue
        p = cls_pts[idx]
        if p[:, 2].std() > 0.3:
            continue
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
        model, inliers = pc.segment_plane(
            distance_threshold=cfg.ransac_inlier_m, ransac_n=3, num_iterations=cfg.ransac_iterations
        )
        if len(inliers) < cfg.min_inlier_ratio * len(idx):
            continue
        n = np.asarray(model[:3]) / np.linalg.norm(model[:3])
        if math.degrees(math.acos(min(1.0, abs(n[2])))) <= cfg.max_slope_deg:
            passed += 1
    dt = time.perf_counter() - t0
    return dt / max(len(centres), 1), len(centres), passed


def run(sizes: list[int], repeat: int, loop_max: int) -> list[dict]:
    cfg = SiteSearchConfig()
    rows = []
    for n in sizes:
        pts, labels = make_terrain(n)
        best = math.inf
        res = None
        for _ in range(repeat):
            t0 = time.perf_counter()
            res = search_sites(pts, labels, config=cfg)
            best = min(best, time.perf_counter() - t0)
        # Per-step split of the first class's evaluation (best of repeat).
        steps: dict[str, float] = {}
        clean = _clean(pts, labels, None, cfg)
        t0 = time.perf_counter()
        grids = _MapGrids.build(clean, cfg)
        t_grid = time.perf_counter() - t0
        for _ in range(repeat):
            ev = _evaluate_class(clean, grids, PAVED, None, cfg, np.random.default_rng(0))
            for k, v in ev.timings_ms.items():
                steps[k] = min(steps.get(k, math.inf), v)
        n_cand = int(ev.reason.size)
        per_cand, n_loop, loop_passed = loop_open3d(pts, labels, PAVED, cfg, loop_max)
        loop_total = per_cand * n_cand
        class_ms = sum(steps.values())
        # the loop's own tests in the vectorised search: its fine-grid, gather, roughness, RANSAC
        # and slope steps on the same candidates, with the loop's thresholds (no edge test before
        # them, a 0.3 m spread instead of the roughness limits)
        like_cfg = dataclasses.replace(cfg, min_edge_distance_m=0.0, max_sigma_z_m=0.3, bump_height_m=1e3)
        like_ms = math.inf
        for _ in range(repeat):
            t = _evaluate_class(clean, grids, PAVED, None, like_cfg, np.random.default_rng(0)).timings_ms
            like_ms = min(like_ms, sum(t.get(k, 0.0) for k in ("fine_grid", "gather", "rough", "ransac", "slope")))
        t0 = time.perf_counter()
        slp = px4_slp_search(pts, labels, centre_xy=np.array([-6.0, 4.0]))
        t_slp = time.perf_counter() - t0
        rows.append(
            {
                "n_points": n,
                "n_candidates": n_cand,
                "search_ms": best * 1e3,
                "grids_ms": t_grid * 1e3,
                "steps_ms": {k: round(v, 2) for k, v in steps.items()},
                "loop_ms_per_candidate": per_cand * 1e3,
                "loop_candidates_timed": n_loop,
                "loop_passed": loop_passed,
                "loop_total_ms": loop_total * 1e3,
                "speedup": loop_total / best,
                "first_class_ms": class_ms,
                "loop_tests_ms": like_ms,
                "speedup_loop_tests": loop_total * 1e3 / max(like_ms, 1e-6),
                "best_site": None if res.best is None else [round(v, 2) for v in res.best.position_m],
                "best_class": None if res.best is None else res.best.class_name,
                "rejected": res.rejected,
                "px4_slp_ms": t_slp * 1e3,
                "px4_slp_site": None if slp.best is None else [round(v, 2) for v in slp.best.position_m],
            }
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[50_000, 200_000, 1_000_000])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--loop-max", type=int, default=4000, help="candidates timed in the Open3D loop")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    rows = run(args.sizes, args.repeat, args.loop_max)
    print(f"# site search bench, {platform.processor() or platform.machine()}, python {platform.python_version()}")  # noqa: T201
    print(f"{'points':>9} {'cands':>6} {'search ms':>10} {'o3d loop ms':>12} {'speedup':>8}  best site")  # noqa: T201
    for r in rows:
        print(  # noqa: T201
            f"{r['n_points']:>9} {r['n_candidates']:>6} {r['search_ms']:>10.1f} {r['loop_total_ms']:>12.1f}"
            f" {r['speedup']:>7.1f}x  {r['best_class']} {r['best_site']}"
        )
        print(f"{'':>9} steps ms: {r['steps_ms']} (grids {r['grids_ms']:.1f}); px4_slp {r['px4_slp_ms']:.1f} ms")  # noqa: T201
        print(f"{'':>9} the loop's tests alone: {r['loop_tests_ms']:.1f} ms, {r['speedup_loop_tests']:.1f}x the loop; "  # noqa: T201
              f"the first class's whole evaluation {r['first_class_ms']:.1f} ms")
        print(f"{'':>9} rejected: {r['rejected']}")  # noqa: T201
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
