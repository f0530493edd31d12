"""Site-search evaluation against simulator ground truth, with the PX4 safe_landing_planner
rule as the baseline, and the runtime benchmark (tools/bench/bench_sites.py) in the same run.

    python -m tools.bench.eval_sites [--random 20] [--adversarial-seeds 2] [--json out.json]
    python -m tools.bench.eval_sites --world random:3 --world path/to/flat.toml --size-m 60 --no-bench

Per world (a scenario file and a seed; the default suite is `--random` seeds of "random" and
`--adversarial-seeds` seeds of each of pad_beside_trees, water_near_paved, sloped_ramp,
rough_paved and no_safe_site):

1. Area of interest, as the mission picks it: a top-down ground-truth label raster of the
   search disc (`world.surface_at`, what a nadir camera labels: tree crowns hide the ground
   under them) is cut into 8-connected regions per landable class; regions under 4 m^2 are
   dropped (mission.candidate_min_area_m2); the mission's rule picks one: best class first
   (paved > hard_land > grass > sand), then the largest utility area / (1 + d / 20 m), d from
   the start. The vehicle goes to the region's most interior cell (for a convex region near
   the centroid the tracker centres on; for a road or an L-shaped yard the centroid can lie
   off the region). No landable region: the search centre.
2. The MAP phase: `--poses` static poses over that point, 12 m down to 8 m above its ground
   (mission map_alt_m 10 m, map_min_alt_m 8 m), drifting on a 0.8 m circle, at one heading
   with +-3 deg of jitter; per pose one LiDAR sweep (Lidar.from_config(scn.lidar), the
   sensor-frame points moved to map with the pose) and one camera frame
   (Camera.from_config(scn.camera), its ground-truth label image). As in the mapping
   service: points within 40 m of the vehicle are labelled through
   services.mapping.fusion.label_points (camera projection, z-buffer occlusion) and
   integrated into a SemanticVoxelMap (0.15 m voxels); the map within 30 m of the vehicle is
   searched with (points, best_label, confidence).
   Label modes: "gt" (the camera's ground-truth labels), "noisy" (`--flip` of the
   projected labels per frame replaced by a uniformly drawn other class, before fusion) and
   "roofs_paved" (every building pixel labelled paved: the shipped model's commonest
   confusion, 0.27 building IoU, roofs mostly called paved; see the flat_roofs scenario).
3. The searches: services.mapping.sites.search_sites with the default SiteSearchConfig but the
   scenario's vehicle footprint (footprint_radius_m = scn.landing.footprint_radius_m; more
   fields with `--search-config`), and the baseline services.mapping.px4_slp.px4_slp_search,
   window centred on the vehicle, twice: "px4_slp" on every raw point of the sweeps within
   30 m (its own input: PX4's planner grids each incoming cloud) with its default config, and
   "px4_slp_voxel" on exactly the voxel map the search gets, with min_points_per_cell = 1 (a
   0.25 m cell holds at most ~2.8 voxel centroids of 0.15 m, so its default of 3 would reject
   every cell). Neither variant reads labels, so their "gt" and "noisy" rows agree.
4. Ground truth (scn.landing: footprint, slope, roughness limits). The mapped area: 0.25 m
   cells holding a labelled voxel, gaps up to ~1 m closed (LiDAR rings), eroded by the
   footprint radius (the whole footprint must lie on mapped ground). SimWorld.evaluate_sites
   (the test behind world.safe_map and world.is_safe_landing) at those cell centres gives a
   SafeMap of the mapped area: "a safe site exists" when any cell is safe; the best true site
   is its most interior safe cell (largest distance to an unsafe or unmapped cell). A chosen
   site is judged by world.is_safe_landing at its position; its distance to the best true
   site is reported.

Metrics per method and label mode: safe = chosen and truly safe, over the worlds where a safe
site exists; unsafe picks (any world); missed = no site although one exists; correct no-site
over the worlds where none exists; distance to the best true site (median, max).

Runtime: bench_sites.run (its synthetic terrain at 50k/200k/1M points, the vectorised search
against the per-candidate Open3D segment_plane loop) and the search time on every evaluated map.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import platform
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy import ndimage

from services.mapping.fusion import SemanticVoxelMap, label_points
from services.mapping.px4_slp import Px4SlpConfig, px4_slp_search
from services.mapping.sites import SiteSearchConfig, SiteSearchResult, search_sites
from shared_schema.classes import BUILDING, CLASS_NAMES, LANDING_PRIORITY, NUM_CLASSES, PAVED

log = logging.getLogger("eval_sites")

ADVERSARIAL = ("pad_beside_trees", "water_near_paved", "sloped_ramp", "rough_paved", "no_safe_site")
METHODS = ("sites", "px4_slp", "px4_slp_voxel")
MODES = ("gt", "noisy", "roofs_paved")
DEFAULT_MODES = ("gt", "noisy")

# mission / mapping-service values this evaluation copies (services/flight/mission.py,
# services/mapping/service.py)
CANDIDATE_MIN_AREA_M2 = 4.0
CANDIDATE_DISTANCE_SCALE_M = 20.0
FUSION_MAX_RANGE_M = 40.0
SEARCH_RADIUS_M = 30.0
VOXEL_M = 0.15


@dataclass(frozen=True)
class WorldSpec:
    scenario: str  # name in tools/sim/scenarios or a path
    seed: int | None  # None: the file's seed

    @property
    def label(self) -> str:
        name = Path(self.scenario).stem if self.scenario.endswith(".toml") else self.scenario
        return f"{name}:{'file' if self.seed is None else self.seed}"

    @staticmethod
    def parse(text: str) -> WorldSpec:
        """"random:3", "sloped_ramp", "path/x.toml:5"."""
        name, sep, seed = text.rpartition(":")
        if sep and seed.strip().lstrip("-").isdigit():
            return WorldSpec(name, int(seed))
        return WorldSpec(text, None)


@dataclass(frozen=True)
class EvalOptions:
    poses: int = 8
    flip: float = 0.07
    modes: tuple[str, ...] = DEFAULT_MODES
    size_m: float | None = None  # world size override
    search: tuple[tuple[str, Any], ...] = ()  # SiteSearchConfig fields over the defaults

    def site_config(self, footprint_m: float) -> SiteSearchConfig:
        values = {"footprint_radius_m": footprint_m, **dict(self.search)}
        return SiteSearchConfig.from_dict(values)


def default_suite(n_random: int, adversarial_seeds: int, seed0: int = 100) -> list[WorldSpec]:
    worlds = [WorldSpec("random", seed0 + i) for i in range(n_random)]
    for k in range(adversarial_seeds):
        worlds += [WorldSpec(name, seed0 + 1000 + k) for name in ADVERSARIAL]
    return worlds


# ---------------------------------------------------------------------------------------
# The area of interest and the MAP phase
# ---------------------------------------------------------------------------------------


def choose_area(world: Any, scn: Any, res_m: float = 0.5) -> dict[str, Any]:
    """The point the mission would map (see the module docstring, step 1)."""
    sc = scn.search
    cx, cy, rad = float(sc.center_m[0]), float(sc.center_m[1]), float(sc.radius_m)
    xmin, xmax, ymin, ymax = world.bounds
    xs = np.arange(max(cx - rad, xmin) + res_m / 2, min(cx + rad, xmax), res_m)
    ys = np.arange(max(cy - rad, ymin) + res_m / 2, min(cy + rad, ymax), res_m)
    X, Y = np.meshgrid(xs, ys)
    _, cls = world.surface_at(X, Y)
    inside = np.hypot(X - cx, Y - cy) <= rad
    start = np.array([scn.start.x_m, scn.start.y_m])
    best = None
    for rank, c in enumerate(LANDING_PRIORITY):
        lab, n = ndimage.label((cls == c) & inside, structure=np.ones((3, 3)))
        if n == 0:
            continue
        area = np.bincount(lab.ravel(), minlength=n + 1)[1:] * res_m**2
        dist = ndimage.distance_transform_edt(np.pad(lab > 0, 1))[1:-1, 1:-1]
        pos = ndimage.maximum_position(dist, lab, index=np.arange(1, n + 1))
        for k in range(n):
            if area[k] < CANDIDATE_MIN_AREA_M2:
                continue
            iy, ix = pos[k]
            xy = np.array([xs[ix], ys[iy]])
            utility = area[k] / (1.0 + float(np.linalg.norm(xy - start)) / CANDIDATE_DISTANCE_SCALE_M)
            key = (rank, -utility)
            if best is None or key < best[0]:
                best = (key, {"xy": xy, "class": CLASS_NAMES[c], "area_m2": float(area[k]), "utility": float(utility)})
        if best is not None:
            break  # the best class with any region wins, as in the mission
    if best is None:
        return {"xy": np.array([cx, cy]), "class": None, "area_m2": 0.0, "utility": 0.0}
    return best[1]


def map_poses(world: Any, xy: np.ndarray, n: int, rng: np.random.Generator) -> list[np.ndarray]:
    """n static (4,4) T_map_body poses 12 m down to 8 m above the ground at xy."""
    from tools.sim.world import make_pose

    g = float(world.height_at(xy[0], xy[1]))
    g = 0.0 if not math.isfinite(g) else g
    yaw0 = float(rng.uniform(-math.pi, math.pi))
    phase = float(rng.uniform(0, 2 * math.pi))
    out = []
    for k, h in enumerate(np.linspace(12.0, 8.0, n) if n > 1 else [10.0]):
        a = phase + 2 * math.pi * k / max(n, 1)
        p = (xy[0] + 0.8 * math.cos(a), xy[1] + 0.8 * math.sin(a), g + float(h))
        out.append(make_pose(p, (0.0, 0.0, yaw0 + math.radians(float(rng.uniform(-3, 3))))))
    return out


@dataclass
class Frame:
    """One MAP-phase observation: map-frame points near the vehicle and their projected labels."""

    points_map: np.ndarray  # (N,3) float64, map frame, within FUSION_MAX_RANGE_M of the vehicle
    labels: np.ndarray  # (N,) int16 ground-truth camera label per point, -1 unseen
    T_map_body: np.ndarray  # (4,4)
    stamp_ns: int


def observe(world: Any, scn: Any, poses: list[np.ndarray], seed: int) -> list[Frame]:
    """Render a LiDAR sweep and a camera frame per pose; label the sweep through the fusion core."""
    from tools.sim.camera import Camera
    from tools.sim.lidar import Lidar

    lidar = Lidar.from_config(scn.lidar, seed=seed)
    cam = Camera.from_config(scn.camera, seed=seed)
    frames = []
    for k, T_map_body in enumerate(poses):
        stamp = k * 100_000_000
        T_map_lidar = T_map_body @ lidar.T_body_lidar
        sweep = lidar.render(world, T_map_lidar, stamp)
        pts = sweep.xyz_m.astype(np.float64) @ T_map_lidar[:3, :3].T + T_map_lidar[:3, 3]
        near = np.linalg.norm(pts - T_map_body[:3, 3], axis=1) <= FUSION_MAX_RANGE_M
        pts = pts[near]
        T_map_camera = T_map_body @ cam.T_body_camera
        mask = cam.render(world, T_map_camera, stamp).labels
        lab = label_points(pts, np.linalg.inv(T_map_camera), cam.info.K, cam.info.D, mask)
        frames.append(Frame(pts, lab, T_map_body, stamp))
    return frames


def flip_labels(labels: np.ndarray, p: float, rng: np.random.Generator) -> np.ndarray:
    """Replace a fraction p of the labelled entries by a uniformly drawn other class (1..10)."""
    out = labels.copy()
    idx = np.flatnonzero((labels >= 0) & (rng.random(labels.shape[0]) < p))
    if idx.size:
        shift = rng.integers(1, NUM_CLASSES - 1, idx.size)  # other classes among 1..10
        cur = np.clip(labels[idx].astype(np.int64), 1, NUM_CLASSES - 1)
        out[idx] = (1 + (cur - 1 + shift) % (NUM_CLASSES - 1)).astype(out.dtype)
    return out


def fuse(frames: list[Frame], labels: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Semantic voxel map of the frames; returns (points (M,3), best_label (M,), confidence (M,),
    vehicle xy (2,) at the last frame), the map cut to SEARCH_RADIUS_M of the vehicle (as the
    mapping service cuts it)."""
    vmap = SemanticVoxelMap(VOXEL_M)
    for f, lab in zip(frames, labels, strict=True):
        vmap.integrate(f.points_map, lab, centre_xyz=f.T_map_body[:3, 3])
    pts, lab, conf = vmap.points(), vmap.best_label(), vmap.confidence()
    centre = frames[-1].T_map_body[:3, 3]
    near = np.linalg.norm(pts[:, :2] - centre[:2], axis=1) <= SEARCH_RADIUS_M
    return pts[near], lab[near], conf[near], centre[:2].copy()


# ---------------------------------------------------------------------------------------
# Ground truth
# ---------------------------------------------------------------------------------------


def _disk(r_cells: int) -> np.ndarray:
    yy, xx = np.mgrid[-r_cells:r_cells + 1, -r_cells:r_cells + 1]
    return xx * xx + yy * yy <= r_cells * r_cells


def mapped_safe_map(world: Any, pts: np.ndarray, lab: np.ndarray, footprint_m: float, t_ns: int,
                    res_m: float = 0.25) -> tuple[Any, np.ndarray]:
    """SafeMap over the mapped area (module docstring, step 4) and its (ny, nx) mapped mask."""
    from tools.sim.world import SafeMap

    p = pts[lab >= 0, :2]
    if p.shape[0] == 0:
        return None, np.zeros((0, 0), dtype=bool)
    pad = footprint_m + 1.0
    x0, y0 = p.min(axis=0) - pad
    nx, ny = (np.ceil((p.max(axis=0) + pad - np.array([x0, y0])) / res_m).astype(int))
    ix = ((p[:, 0] - x0) / res_m).astype(np.int64)
    iy = ((p[:, 1] - y0) / res_m).astype(np.int64)
    occ = np.zeros((ny, nx), dtype=bool)
    occ[iy, ix] = True
    occ |= ndimage.binary_closing(occ, structure=_disk(2))  # gaps up to ~1 m between LiDAR rings
    mapped = ndimage.binary_erosion(occ, structure=_disk(int(math.ceil(footprint_m / res_m))), border_value=0)
    X, Y = np.meshgrid(x0 + (np.arange(nx) + 0.5) * res_m, y0 + (np.arange(ny) + 0.5) * res_m)
    safe = np.zeros((ny, nx), dtype=bool)
    reason = np.full((ny, nx), 255, dtype=np.uint8)  # 255: not mapped
    if mapped.any():
        chk = world.evaluate_sites(X[mapped], Y[mapped], footprint_m, t_ns)
        safe[mapped] = chk.safe
        reason[mapped] = chk.reason
    return SafeMap(safe, reason, float(x0), float(y0), res_m, footprint_m), mapped


def best_true_site(sm: Any) -> tuple[np.ndarray, float] | None:
    """(xy (2,), interior distance m) of the most interior safe cell, or None."""
    if sm is None or not sm.safe.any():
        return None
    dist = ndimage.distance_transform_edt(np.pad(sm.safe, 1))[1:-1, 1:-1] * sm.resolution_m
    iy, ix = np.unravel_index(int(np.argmax(dist)), dist.shape)
    xs, ys = sm.centers()
    return np.array([xs[ix], ys[iy]]), float(dist[iy, ix])


def judge(world: Any, res: SiteSearchResult, footprint_m: float, t_ns: int, best: tuple[np.ndarray, float] | None,
          sm: Any) -> dict[str, Any]:
    """The chosen site against the ground truth."""
    out: dict[str, Any] = {"site": None, "no_site": res.no_site, "safe": None, "why": None, "d_best_m": None,
                           "d_nearest_safe_m": None, "class": None}
    s = res.best
    if s is None:
        return out
    x, y = float(s.position_m[0]), float(s.position_m[1])
    ok, why = world.is_safe_landing(x, y, footprint_radius_m=footprint_m, t_ns=t_ns)
    out.update(site=[round(x, 3), round(y, 3), round(float(s.position_m[2]), 3)], safe=bool(ok), why=why,
               **{"class": s.class_name})
    if best is not None:
        out["d_best_m"] = round(float(np.hypot(x - best[0][0], y - best[0][1])), 3)
        xs, ys = sm.centers()
        iy, ix = np.nonzero(sm.safe)
        out["d_nearest_safe_m"] = round(float(np.min(np.hypot(xs[ix] - x, ys[iy] - y))), 3)
    return out


# ---------------------------------------------------------------------------------------
# One world
# ---------------------------------------------------------------------------------------


def eval_world(spec: WorldSpec, opts: EvalOptions) -> dict[str, Any]:
    from tools.sim.scenario import load_scenario
    from tools.sim.world import SimWorld

    t0 = time.perf_counter()
    overrides = {"world": {"size_m": float(opts.size_m)}} if opts.size_m else None
    scn = load_scenario(spec.scenario, seed=spec.seed, overrides=overrides)
    world = SimWorld.from_scenario(scn)
    rng = scn.rng("eval-sites")
    area = choose_area(world, scn)
    poses = map_poses(world, area["xy"], opts.poses, rng)
    frames = observe(world, scn, poses, scn.seed)
    t_obs = time.perf_counter() - t0
    fp = float(scn.landing.footprint_radius_m)
    cfg = opts.site_config(fp)
    # The baseline's own input: every raw point of the sweeps (PX4's planner grids each
    # incoming cloud; voxel centroids, at most ~2.8 per 0.25 m cell, starve its per-cell count).
    raw = np.concatenate([f.points_map for f in frames])
    centre_xy = frames[-1].T_map_body[:2, 3]
    raw = raw[np.linalg.norm(raw[:, :2] - centre_xy, axis=1) <= SEARCH_RADIUS_M]
    ts = time.perf_counter()
    slp_raw = px4_slp_search(raw, None, centre_xy=centre_xy)
    t_slp_raw = (time.perf_counter() - ts) * 1e3
    t_last = frames[-1].stamp_ns
    row: dict[str, Any] = {
        "world": spec.label, "scenario": scn.name, "seed": scn.seed,
        "area": {"xy": [round(float(v), 2) for v in area["xy"]], "class": area["class"], "area_m2": area["area_m2"]},
    }
    gt_cache: dict[str, Any] = {}
    for mode in opts.modes:
        if mode == "gt":
            labels = [f.labels for f in frames]
        elif mode == "roofs_paved":
            labels = [np.where(f.labels == BUILDING, PAVED, f.labels).astype(f.labels.dtype) for f in frames]
        else:
            nrng = scn.rng("eval-sites-flip")
            labels = [flip_labels(f.labels, opts.flip, nrng) for f in frames]
        pts, lab, conf, centre = fuse(frames, labels)
        # The mapped area comes from the ground-truth-labelled map (the same voxels in both
        # modes: flips change labels, not which voxels carry one).
        if "sm" not in gt_cache:
            sm, mapped = mapped_safe_map(world, pts, lab, fp, t_last)
            gt_cache.update(sm=sm, best=best_true_site(sm), mapped_m2=float(mapped.sum()) * 0.25**2,
                            safe_m2=0.0 if sm is None else float(sm.safe.sum()) * 0.25**2)
        sm, best = gt_cache["sm"], gt_cache["best"]
        ts = time.perf_counter()
        res = search_sites(pts, lab, conf, cfg)
        t_search = (time.perf_counter() - ts) * 1e3
        ts = time.perf_counter()
        slp = px4_slp_search(pts, lab, centre_xy=centre, config=Px4SlpConfig(min_points_per_cell=1))
        t_slp = (time.perf_counter() - ts) * 1e3
        row[mode] = {
            "n_points": int(pts.shape[0]),
            "n_labelled": int((lab >= 0).sum()),
            "sites": {**judge(world, res, fp, t_last, best, sm), "ms": round(t_search, 1),
                      "rejected": res.rejected, "n_candidates": res.n_candidates},
            "px4_slp": {**judge(world, slp_raw, fp, t_last, best, sm), "ms": round(t_slp_raw, 1),
                        "n_points": int(raw.shape[0])},
            "px4_slp_voxel": {**judge(world, slp, fp, t_last, best, sm), "ms": round(t_slp, 1)},
        }
    row["truth"] = {
        "safe_exists": gt_cache["best"] is not None,
        "best_xy": None if gt_cache["best"] is None else [round(float(v), 2) for v in gt_cache["best"][0]],
        "best_interior_m": None if gt_cache["best"] is None else round(gt_cache["best"][1], 2),
        "mapped_m2": round(gt_cache["mapped_m2"], 1),
        "safe_m2": round(gt_cache["safe_m2"], 1),
    }
    row["seconds"] = {"observe": round(t_obs, 2), "total": round(time.perf_counter() - t0, 2)}
    return row


# ---------------------------------------------------------------------------------------
# Summary and report
# ---------------------------------------------------------------------------------------


def summarize(rows: list[dict[str, Any]], modes: tuple[str, ...]) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for mode in modes:
        for m in METHODS:
            have = [r for r in rows if r["truth"]["safe_exists"]]
            none = [r for r in rows if not r["truth"]["safe_exists"]]
            js = [r[mode][m] for r in rows]
            chosen = [j for j in js if j["site"] is not None]
            safe_ok = [r for r in have if r[mode][m]["safe"]]
            missed = [r for r in have if r[mode][m]["site"] is None]
            none_ok = [r for r in none if r[mode][m]["site"] is None]
            d = np.array([r[mode][m]["d_best_m"] for r in have if r[mode][m]["d_best_m"] is not None])
            ms = np.array([j["ms"] for j in js])
            out[f"{m}/{mode}"] = {
                "method": m, "mode": mode, "worlds": len(rows),
                "safe_exists": len(have), "chosen_safe": len(safe_ok),
                "safe_rate": len(safe_ok) / len(have) if have else None,
                "unsafe_picks": sum(1 for j in chosen if not j["safe"]),
                "missed": len(missed),
                "none_exists": len(none), "no_site_correct": len(none_ok),
                "no_site_rate": len(none_ok) / len(none) if none else None,
                "precision": (sum(1 for j in chosen if j["safe"]) / len(chosen)) if chosen else None,
                "d_best_median_m": float(np.median(d)) if d.size else None,
                "d_best_max_m": float(d.max()) if d.size else None,
                "ms_median": float(np.median(ms)) if ms.size else None,
                "ms_max": float(ms.max()) if ms.size else None,
            }
    return out


def _fmt(v: Any, f: str = ".2f") -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    return format(v, f) if isinstance(v, float) else str(v)


def markdown(rows: list[dict[str, Any]], summary: dict[str, dict[str, Any]], bench: list[dict] | None,
             meta: dict[str, Any]) -> str:
    L = [f"# Site search against ground truth: {meta['n_worlds']} worlds", "",
         f"Command: `{meta['command']}`", f"Machine: {meta['machine']}", ""]
    L += ["| method | labels | safe where one exists | unsafe picks | missed | no site where none | "
          "precision | d best median m | d best max m | search ms median (max) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for s in summary.values():
        L.append(f"| {s['method']} | {s['mode']} | {s['chosen_safe']}/{s['safe_exists']} | {s['unsafe_picks']} | "
                 f"{s['missed']} | {s['no_site_correct']}/{s['none_exists']} | {_fmt(s['precision'])} | "
                 f"{_fmt(s['d_best_median_m'])} | {_fmt(s['d_best_max_m'])} | {_fmt(s['ms_median'], '.1f')} "
                 f"({_fmt(s['ms_max'], '.1f')}) |")
    modes = [m for m in MODES if m in rows[0]] if rows else []
    L += ["", "Per world (site: safe? and distance to the best true site; '-' no site):", "",
          "| world | area | map pts | safe exists | best interior m | " + " | ".join(
              f"{m} {mode}" for mode in modes for m in METHODS) + " |",
          "|---|---|---|---|---|" + "---|" * (len(modes) * len(METHODS))]
    for r in rows:
        cells = []
        for mode in modes:
            for m in METHODS:
                j = r[mode][m]
                if j["site"] is None:
                    cells.append(f"- ({j['no_site']})")
                else:
                    tag = "safe" if j["safe"] else f"UNSAFE {j['why']}"
                    cells.append(f"{tag}, {_fmt(j['d_best_m'])}")
        a = r["area"]
        L.append(f"| {r['world']} | {a['class'] or 'centre'} {a['area_m2']:.0f} m2 | {r[modes[0]]['n_points']} | "
                 f"{_fmt(r['truth']['safe_exists'])} | {_fmt(r['truth']['best_interior_m'])} | " + " | ".join(cells) + " |")
    if bench:
        L += ["", "Runtime (tools.bench.bench_sites terrain; best of the repeats; loop = per-candidate Open3D "
              "segment_plane with the density, spread and slope tests; search = every test and class; the loop's "
              "tests = the search's fine-grid, gather, roughness, RANSAC and slope steps on the same candidates):", "",
              "| points | candidates | search ms | grids ms | loop ms | speedup | the loop's tests ms | speedup on them | px4_slp ms |",
              "|---|---|---|---|---|---|---|---|---|"]
        for b in bench:
            L.append(f"| {b['n_points']} | {b['n_candidates']} | {b['search_ms']:.1f} | {b['grids_ms']:.1f} | "
                     f"{b['loop_total_ms']:.1f} | {b['speedup']:.2f}x | {b['loop_tests_ms']:.1f} | "
                     f"{b['speedup_loop_tests']:.1f}x | {b['px4_slp_ms']:.1f} |")
        L += ["", "Steps (ms, first class): " + "; ".join(
            f"{b['n_points']}: " + ", ".join(f"{k} {v}" for k, v in b["steps_ms"].items() if v >= 0.5) for b in bench)]
    return "\n".join(L) + "\n"


def machine() -> str:
    """CPU model, core count and Python version, for the report."""
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            model = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), model)
    except OSError:
        pass
    return f"{model}, {os.cpu_count()} logical CPUs, Python {platform.python_version()}, numpy {np.__version__}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--random", type=int, default=20, help="seeds of the random scenario")
    ap.add_argument("--adversarial-seeds", type=int, default=2, help="seeds of each adversarial scenario")
    ap.add_argument("--seed0", type=int, default=100)
    ap.add_argument("--world", action="append", default=None, metavar="SCENARIO[:SEED]",
                    help="evaluate these worlds instead of the default suite (repeatable)")
    ap.add_argument("--size-m", type=float, default=None, help="override every world's size_m")
    ap.add_argument("--poses", type=int, default=8, help="static MAP-phase poses per world")
    ap.add_argument("--flip", type=float, default=0.07, help="fraction of labels flipped in the noisy mode")
    ap.add_argument("--modes", nargs="+", choices=MODES, default=list(DEFAULT_MODES))
    ap.add_argument("--search-config", default=None, metavar="TOML",
                    help="SiteSearchConfig fields over the defaults (footprint_radius_m defaults to the scenario's)")
    ap.add_argument("--no-bench", action="store_true", help="skip the runtime benchmark")
    ap.add_argument("--bench-sizes", type=int, nargs="+", default=[50_000, 200_000, 1_000_000])
    ap.add_argument("--bench-repeat", type=int, default=5)
    ap.add_argument("--loop-max", type=int, default=4000)
    ap.add_argument("--json", default=None, help="write rows, summary and benchmark here")
    args = ap.parse_args(argv)
    if args.poses < 1 or not 0 <= args.flip <= 1:
        sys.stderr.write("eval_sites: --poses must be >= 1 and --flip in [0, 1]\n")
        return 2
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    search: dict[str, Any] = {}
    if args.search_config:
        import tomllib

        try:
            search = tomllib.loads(Path(args.search_config).read_text())
            SiteSearchConfig.from_dict({"footprint_radius_m": 1.0, **search})
        except (OSError, ValueError, TypeError) as e:
            sys.stderr.write(f"eval_sites: --search-config {args.search_config}: {e}\n")
            return 2
    worlds = [WorldSpec.parse(w) for w in args.world] if args.world else default_suite(
        args.random, args.adversarial_seeds, args.seed0)
    opts = EvalOptions(poses=args.poses, flip=args.flip, modes=tuple(args.modes), size_m=args.size_m,
                       search=tuple(sorted(search.items())))
    rows = []
    for k, spec in enumerate(worlds):
        try:
            row = eval_world(spec, opts)
        except Exception as e:  # a world that cannot be built is reported, the run goes on
            log.exception("world %s failed", spec.label)
            sys.stderr.write(f"eval_sites: world {spec.label} failed: {e!r}\n")
            continue
        rows.append(row)
        j = row[opts.modes[0]]["sites"]
        log.info("%d/%d %s: site %s safe=%s (truth: safe exists %s) %.1f s", k + 1, len(worlds), spec.label,
                 j["site"], j["safe"], row["truth"]["safe_exists"], row["seconds"]["total"])
    if not rows:
        sys.stderr.write("eval_sites: no world could be evaluated\n")
        return 1
    summary = summarize(rows, opts.modes)
    bench = None
    if not args.no_bench:
        from tools.bench.bench_sites import run as bench_run

        bench = bench_run(args.bench_sizes, args.bench_repeat, args.loop_max)
    meta = {
        "n_worlds": len(rows),
        "command": "python -m tools.bench.eval_sites " + " ".join(sys.argv[1:] if argv is None else argv),
        "machine": machine(),
        "options": {"poses": opts.poses, "flip": opts.flip, "modes": list(opts.modes), "size_m": opts.size_m},
        "search_config": "SiteSearchConfig() with footprint_radius_m = scn.landing.footprint_radius_m"
                         + (f", overrides {search}" if search else ""),
    }
    sys.stdout.write(markdown(rows, summary, bench, meta))
    if args.json:
        Path(args.json).write_text(json.dumps({"meta": meta, "summary": summary, "worlds": rows, "bench": bench},
                                              indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
