"""Dataset mode: render training data from simulated worlds, offline (no real-time loop).

Two products, both deterministic from the scenarios and seeds given:

(a) labelled images for segmentation: RGB + label PNG pairs from many camera poses (altitude
    5 to 60 m above ground, random yaw, small tilt, varied light) over many worlds:
        OUT/images/000000.png   OUT/labels/000000.png (uint8 class index)   OUT/meta.json
(b) tracking sequences (UAV123 / OTB-like): the camera descends and moves over a chosen landing
    area (a landable region's most interior safe point), with its box and mask per frame:
        OUT/seq_000/img/0001.png   OUT/seq_000/masks/0001.png (0/255)
        OUT/seq_000/groundtruth_rect.txt ("x,y,w,h" per line; "NaN,NaN,NaN,NaN" if not visible)
        OUT/meta.json

CLI (wired by the lead as `lars sim-dataset`):
    python -m tools.sim.dataset images OUT --scenario default --scenario random --seeds 0:8 --per-world 50
    python -m tools.sim.dataset tracking OUT --scenario random --seeds 0:4 --sequences 1 --frames 100
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from scipy import ndimage

from shared_schema.classes import CLASS_NAMES, LANDABLE, class_table_digest

from .camera import Camera, CameraInfo
from .scenario import LightingConfig, Scenario, load_scenario, stream_rng
from .world import Geometry, SimWorld, make_pose

logger = logging.getLogger(__name__)

FORMAT_VERSION = 1


class DatasetError(ValueError):
    """Bad dataset arguments (unknown scenario, empty seed list, unwritable output)."""


def parse_seeds(text: str) -> list[int]:
    """"0:4" -> [0, 1, 2, 3]; "1,5,9" -> [1, 5, 9]; "7" -> [7]."""
    try:
        if ":" in text:
            a, b = text.split(":", 1)
            seeds = list(range(int(a), int(b)))
        else:
            seeds = [int(s) for s in text.split(",") if s.strip()]
    except ValueError as e:
        raise DatasetError(f"bad seed list {text!r}; use 'A:B' or 'a,b,c'") from e
    if not seeds:
        raise DatasetError(f"seed list {text!r} is empty")
    return seeds


@dataclass(frozen=True)
class ImageSetConfig:
    per_world: int = 50
    altitude_m: tuple[float, float] = (5.0, 60.0)
    max_tilt_deg: float = 8.0
    suns_per_world: int = 3
    margin_m: float = 5.0


def _world_overrides(world_size_m: float | None, width: int | None, height: int | None) -> dict[str, Any]:
    ov: dict[str, Any] = {}
    if world_size_m is not None:
        ov["world"] = {"size_m": float(world_size_m)}
    cam: dict[str, Any] = {}
    if width is not None:
        cam["width"] = int(width)
    if height is not None:
        cam["height"] = int(height)
    if cam:
        ov["camera"] = cam
    return ov


def _load(name: str, seed: int, overrides: dict[str, Any]) -> Scenario:
    scn = load_scenario(name, seed=seed, overrides=overrides or None)
    if overrides.get("world", {}).get("size_m"):
        # features outside a shrunken world are skipped by the builder; the search disk shrinks with it
        half = scn.world.size_m / 2
        if scn.search.radius_m > half:
            scn = scn.model_copy(update={"search": scn.search.model_copy(update={"radius_m": half})})
    return scn


def _random_lighting(rng: np.random.Generator, base: LightingConfig) -> LightingConfig:
    return base.model_copy(update={
        "sun_elevation_deg": float(rng.uniform(25.0, 85.0)),
        "sun_azimuth_deg": float(rng.uniform(0.0, 360.0)),
        "ambient": float(rng.uniform(0.25, 0.5)),
        "cloud_shadow": float(rng.uniform(0.0, 0.4)),
    })


def body_pose(x: float, y: float, z: float, yaw: float, roll: float = 0.0, pitch: float = 0.0) -> np.ndarray:
    """(4,4) T_map_body from a position (map, m) and roll/pitch/yaw (rad)."""
    return make_pose((x, y, z), (roll, pitch, yaw))


def _write_png(path: Path, img: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    data = img[:, :, ::-1] if img.ndim == 3 else img
    if not cv2.imwrite(str(path), np.ascontiguousarray(data)):
        raise DatasetError(f"could not write {path}")


def render_image_set(
    out_dir: str | Path,
    scenarios: Sequence[str],
    seeds: Sequence[int],
    cfg: ImageSetConfig = ImageSetConfig(),
    overrides: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Render labelled images over every (scenario, seed) world; returns (and writes) meta."""
    out = Path(out_dir)
    overrides = overrides or {}
    items: list[dict[str, Any]] = []
    worlds: list[dict[str, Any]] = []
    info: CameraInfo | None = None
    k_img = 0
    t0 = time.perf_counter()
    for name in scenarios:
        for seed in seeds:
            scn = _load(name, seed, overrides)
            world = SimWorld(scn)
            cam = Camera.from_config(scn.camera, seed=scn.seed)
            info = cam.info
            rng = stream_rng(scn.seed, f"dataset-images-{name}")
            suns = [_random_lighting(rng, scn.lighting) for _ in range(max(1, cfg.suns_per_world))]
            xmin, xmax, ymin, ymax = world.bounds
            m = min(cfg.margin_m, 0.25 * world.size_m)
            half_diag = math.hypot(*(math.tan(math.radians(f) / 2) for f in cam.fov_deg))
            worlds.append({"scenario": name, "seed": scn.seed, "summary": world.summary(),
                           "resolved": world.scenario.to_dict()})
            for _ in range(cfg.per_world):
                alt = float(rng.uniform(*cfg.altitude_m))
                # keep the view inside the world where it fits
                mi = min(max(m, alt * half_diag + 2.0), 0.45 * world.size_m)
                x, y = float(rng.uniform(xmin + mi, xmax - mi)), float(rng.uniform(ymin + mi, ymax - mi))
                yaw = float(rng.uniform(-math.pi, math.pi))
                tilt = math.radians(cfg.max_tilt_deg)
                roll, pitch = (float(np.clip(rng.normal(0, tilt / 2), -tilt, tilt)) for _ in range(2))
                light = suns[int(rng.integers(len(suns)))].model_copy(
                    update={"brightness": float(rng.uniform(0.75, 1.25))})
                stamp_ns = int(rng.integers(0, 600_000_000_000))
                zg = world.height_at(x, y)
                zg = float(zg) if np.isfinite(zg) else 0.0
                T_map_camera = body_pose(x, y, zg + alt, yaw, roll, pitch) @ cam.T_body_camera
                frame = cam.render(world, T_map_camera, stamp_ns=stamp_ns, lighting=light,
                                   exposure=float(rng.uniform(0.9, 1.1)))
                stem = f"{k_img:06d}"
                _write_png(out / "images" / f"{stem}.png", frame.rgb)
                _write_png(out / "labels" / f"{stem}.png", frame.labels)
                counts = np.bincount(frame.labels.ravel(), minlength=len(CLASS_NAMES))
                items.append({
                    "image": f"images/{stem}.png", "label": f"labels/{stem}.png", "scenario": name,
                    "seed": scn.seed, "stamp_ns": stamp_ns, "altitude_m": alt, "T_map_camera": T_map_camera.tolist(),
                    "sun_elevation_deg": light.sun_elevation_deg, "sun_azimuth_deg": light.sun_azimuth_deg,
                    "class_pixels": {CLASS_NAMES[i]: int(c) for i, c in enumerate(counts) if c},
                })
                k_img += 1
            logger.info("images: %s seed %d done (%d images so far, %.1f s)", name, scn.seed, k_img,
                        time.perf_counter() - t0)
    meta = {
        "format_version": FORMAT_VERSION, "kind": "segmentation_images", "classes": list(CLASS_NAMES),
        "class_table_digest": class_table_digest(), "camera": info.to_dict() if info else None,
        "config": {"per_world": cfg.per_world, "altitude_m": list(cfg.altitude_m), "max_tilt_deg": cfg.max_tilt_deg,
                   "scenarios": list(scenarios), "seeds": list(seeds), "overrides": overrides},
        "worlds": worlds, "items": items,
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "meta.json").write_text(json.dumps(meta, indent=1))
    return meta


# --------------------------------------------------------------------------------------------
# tracking sequences
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TrackingConfig:
    frames: int = 100
    rate_hz: float = 10.0
    start_altitude_m: tuple[float, float] = (35.0, 60.0)
    end_altitude_m: tuple[float, float] = (4.0, 8.0)
    max_yaw_drift_deg: float = 30.0
    tilt_amplitude_deg: float = 3.0
    min_area_m2: float = 16.0
    max_area_m2: float = 3000.0
    max_extent_m: float = 70.0


@dataclass
class LandingArea:
    """The area a sequence tracks: a cell mask over the terrain grid and its chosen centre."""

    cells: np.ndarray  # (n, n) bool over world.classes
    center_xy: tuple[float, float]
    class_id: int  # the area's class; -1 for a region that is not one class (fallback disk)
    area_m2: float
    cells_grown: np.ndarray | None = None  # cells dilated by one, the fine raster decides inside

    def __post_init__(self) -> None:
        if self.cells_grown is None and self.class_id >= 0:
            self.cells_grown = ndimage.binary_dilation(self.cells)


def choose_landing_area(world: SimWorld, rng: np.random.Generator, cfg: TrackingConfig = TrackingConfig(),
                        safe_resolution_m: float = 0.5) -> LandingArea:
    """A landable region (connected cells of one landable class, of trackable size, with at
    least one safe site) and its most interior safe point; random among candidates.
    Falls back to a 5 m disk around the centre of the largest safe area."""
    sm = world.safe_map(safe_resolution_m)
    res = world.resolution_m
    sx, sy = sm.centers()
    cands: list[tuple[np.ndarray, int, float]] = []
    for c in sorted(LANDABLE):
        lab, n = ndimage.label(world.classes == c)
        if n == 0:
            continue
        counts = np.bincount(lab.ravel())
        objs = ndimage.find_objects(lab)
        for k in range(1, n + 1):
            area = counts[k] * res * res
            sl = objs[k - 1]
            ext = max(sl[0].stop - sl[0].start, sl[1].stop - sl[1].start) * res
            if cfg.min_area_m2 <= area <= cfg.max_area_m2 and ext <= cfg.max_extent_m:
                cands.append((lab == k, c, area))
    order = rng.permutation(len(cands))
    SX, SY = np.meshgrid(sx, sy)
    for i in order:
        cells, c, area = cands[int(i)]
        ix = np.clip(((SX - world.x0) / res).astype(np.int64), 0, world.n - 1)
        iy = np.clip(((SY - world.y0) / res).astype(np.int64), 0, world.n - 1)
        ok = sm.safe & cells[iy, ix]
        if not ok.any():
            continue
        dist = ndimage.distance_transform_edt(np.pad(ok, 1))[1:-1, 1:-1]
        jy, jx = np.unravel_index(int(np.argmax(dist)), dist.shape)
        return LandingArea(cells, (float(sx[jx]), float(sy[jy])), int(c), float(area))
    best = sm.largest_area_center()
    if best is None:
        raise DatasetError(f"world {world.scenario.name!r} seed {world.seed} has no safe landing area")
    X, Y = np.meshgrid(world.x0 + (np.arange(world.n) + 0.5) * res, world.y0 + (np.arange(world.n) + 0.5) * res)
    cells = np.hypot(X - best[0], Y - best[1]) <= 5.0
    return LandingArea(cells, (best[0], best[1]), -1, float(cells.sum() * res * res))


def area_mask(world: SimWorld, frame_points_m: np.ndarray, geometry: np.ndarray, area: LandingArea) -> np.ndarray:
    """(H,W) bool: pixels that see the area's terrain (not occluded by objects); the edge follows
    the fine class raster, so it matches the label image."""
    p = frame_points_m
    ok = (geometry == Geometry.TERRAIN) & np.isfinite(p[..., 0])
    ix = np.floor((np.nan_to_num(p[..., 0]) - world.x0) / world.resolution_m).astype(np.int64)
    iy = np.floor((np.nan_to_num(p[..., 1]) - world.y0) / world.resolution_m).astype(np.int64)
    ok &= (ix >= 0) & (ix < world.n) & (iy >= 0) & (iy < world.n)
    grown = area.cells_grown if area.cells_grown is not None else area.cells
    out = np.zeros(ok.shape, dtype=bool)
    out[ok] = grown[iy[ok], ix[ok]]
    if area.class_id >= 0:
        out[ok] &= world.class_at(p[..., 0][ok], p[..., 1][ok]) == area.class_id
    return out


def mask_bbox(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    """(x, y, w, h) pixel box of a boolean mask, or None if empty."""
    rows = np.nonzero(mask.any(axis=1))[0]
    cols = np.nonzero(mask.any(axis=0))[0]
    if len(rows) == 0:
        return None
    return int(cols[0]), int(rows[0]), int(cols[-1] - cols[0] + 1), int(rows[-1] - rows[0] + 1)


def approach_trajectory(world: SimWorld, area: LandingArea, cam: Camera, rng: np.random.Generator,
                        cfg: TrackingConfig) -> list[np.ndarray]:
    """Body poses (4,4) of a descent from high and to one side down to low over the area."""
    tx, ty = area.center_xy
    a0, a1 = float(rng.uniform(*cfg.start_altitude_m)), float(rng.uniform(*cfg.end_altitude_m))
    vfov = math.radians(cam.fov_deg[1])
    d0 = float(rng.uniform(0.2, 0.6)) * a0 * math.tan(vfov / 2)
    bearing = float(rng.uniform(-math.pi, math.pi))
    x0, y0 = tx + d0 * math.cos(bearing), ty + d0 * math.sin(bearing)
    yaw0 = float(rng.uniform(-math.pi, math.pi))
    dyaw = math.radians(float(rng.uniform(-cfg.max_yaw_drift_deg, cfg.max_yaw_drift_deg)))
    tilt = math.radians(cfg.tilt_amplitude_deg)
    ph = rng.uniform(0, 2 * math.pi, 4)
    zg = float(np.nan_to_num(world.height_at(tx, ty)))
    poses = []
    F = max(cfg.frames, 1)
    for k in range(F):
        s = k / max(F - 1, 1)
        e = s * s * (3 - 2 * s)
        wob = 0.6 * (1 - e)
        x = x0 + (tx - x0) * e + wob * math.sin(2 * math.pi * 1.3 * s + ph[0])
        y = y0 + (ty - y0) * e + wob * math.sin(2 * math.pi * 0.9 * s + ph[1])
        z = zg + a0 + (a1 - a0) * s
        roll = tilt * math.sin(2 * math.pi * 1.7 * s + ph[2])
        pitch = tilt * math.sin(2 * math.pi * 1.1 * s + ph[3])
        poses.append(body_pose(x, y, z, yaw0 + dyaw * s, roll, pitch))
    return poses


def render_tracking_set(
    out_dir: str | Path,
    scenarios: Sequence[str],
    seeds: Sequence[int],
    sequences_per_world: int = 1,
    cfg: TrackingConfig = TrackingConfig(),
    overrides: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Render tracking sequences over every (scenario, seed) world; returns (and writes) meta."""
    out = Path(out_dir)
    overrides = overrides or {}
    seqs: list[dict[str, Any]] = []
    info: CameraInfo | None = None
    k_seq = 0
    for name in scenarios:
        for seed in seeds:
            scn = _load(name, seed, overrides)
            world = SimWorld(scn)
            cam = Camera.from_config(scn.camera, seed=scn.seed)
            info = cam.info
            for j in range(sequences_per_world):
                rng = stream_rng(scn.seed, f"dataset-tracking-{name}-{j}")
                area = choose_landing_area(world, rng, cfg)
                poses = approach_trajectory(world, area, cam, rng, cfg)
                light = _random_lighting(rng, scn.lighting)
                sd = out / f"seq_{k_seq:03d}"
                lines, frames_meta = [], []
                period_ns = int(round(1e9 / cfg.rate_hz))
                visible = 0
                for f, T_map_body in enumerate(poses, start=1):
                    stamp_ns = (f - 1) * period_ns
                    T_map_camera = T_map_body @ cam.T_body_camera
                    frame = cam.render(world, T_map_camera, stamp_ns=stamp_ns, lighting=light)
                    mask = area_mask(world, frame.points_m, frame.geometry, area)
                    box = mask_bbox(mask)
                    _write_png(sd / "img" / f"{f:04d}.png", frame.rgb)
                    _write_png(sd / "masks" / f"{f:04d}.png", mask.astype(np.uint8) * 255)
                    lines.append("NaN,NaN,NaN,NaN" if box is None else ",".join(str(v) for v in box))
                    visible += box is not None
                    frames_meta.append({"frame": f, "stamp_ns": stamp_ns, "T_map_camera": T_map_camera.tolist()})
                (sd / "groundtruth_rect.txt").write_text("\n".join(lines) + "\n")
                seqs.append({
                    "dir": sd.name, "scenario": name, "seed": scn.seed, "frames": len(poses),
                    "visible_frames": visible,
                    "area_class": CLASS_NAMES[area.class_id] if area.class_id >= 0 else "mixed",
                    "area_center_xy_m": list(area.center_xy), "area_m2": area.area_m2, "frames_meta": frames_meta,
                })
                logger.info("tracking: %s seed %d -> %s (class %d area %.0f m2, visible %d/%d)", name, scn.seed,
                            sd.name, area.class_id, area.area_m2, visible, len(poses))
                k_seq += 1
    meta = {
        "format_version": FORMAT_VERSION, "kind": "tracking_sequences", "layout": "UAV123/OTB: seq/img/%04d.png",
        "bbox_convention": "x,y,w,h in pixels, x,y = top-left pixel (0-based), NaN line when not visible",
        "classes": list(CLASS_NAMES), "class_table_digest": class_table_digest(),
        "camera": info.to_dict() if info else None,
        "config": {"frames": cfg.frames, "rate_hz": cfg.rate_hz, "scenarios": list(scenarios), "seeds": list(seeds),
                   "overrides": overrides},
        "sequences": seqs,
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "meta.json").write_text(json.dumps(meta, indent=1))
    return meta


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------
def _parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("-v", "--verbose", action="store_true", help="log progress")
    p = argparse.ArgumentParser(prog="sim-dataset", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="mode", required=True)
    for mode, hlp in (("images", "labelled RGB + label PNG pairs"), ("tracking", "UAV123-like tracking sequences")):
        s = sub.add_parser(mode, help=hlp, parents=[common])
        s.add_argument("out", type=Path, help="output directory")
        s.add_argument("--scenario", action="append", default=None,
                       help="scenario name or path (repeatable; default: default and random)")
        s.add_argument("--seeds", default="0:4", help="'A:B' range or 'a,b,c' (default 0:4)")
        s.add_argument("--world-size", type=float, default=None, help="override world.size_m (m)")
        s.add_argument("--width", type=int, default=None, help="override camera width (px)")
        s.add_argument("--height", type=int, default=None, help="override camera height (px)")
        if mode == "images":
            s.add_argument("--per-world", type=int, default=50, help="images per world (default 50)")
            s.add_argument("--alt", type=float, nargs=2, default=(5.0, 60.0), metavar=("MIN", "MAX"))
            s.add_argument("--max-tilt-deg", type=float, default=8.0)
        else:
            s.add_argument("--sequences", type=int, default=1, help="sequences per world (default 1)")
            s.add_argument("--frames", type=int, default=100, help="frames per sequence (default 100)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    scenarios = args.scenario or ["default", "random"]
    try:
        seeds = parse_seeds(args.seeds)
        ov = _world_overrides(args.world_size, args.width, args.height)
        t0 = time.perf_counter()
        if args.mode == "images":
            if args.alt[0] <= 0 or args.alt[1] < args.alt[0]:
                raise DatasetError(f"bad altitude range {args.alt}")
            meta = render_image_set(args.out, scenarios, seeds,
                                    ImageSetConfig(per_world=args.per_world, altitude_m=tuple(args.alt),
                                                   max_tilt_deg=args.max_tilt_deg), ov)
            n = len(meta["items"])
        else:
            meta = render_tracking_set(args.out, scenarios, seeds, args.sequences,
                                       TrackingConfig(frames=args.frames), ov)
            n = sum(s["frames"] for s in meta["sequences"])
    except ValueError as e:  # ScenarioError, DatasetError
        logging.getLogger(__name__).error("%s", e)
        return 2
    logger.warning("sim-dataset %s: wrote %d images to %s in %.1f s", args.mode, n, args.out, time.perf_counter() - t0)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
