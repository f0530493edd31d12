"""Baseline: the landability rule of PX4-Avoidance's safe_landing_planner, rewritten from
its description (no code copied), with the same input and output as `sites.search_sites`.

Rule:
1. a square window of `window_m` (10 m) centred on `centre_xy` is cut into cells of
   `cell_m` (0.25 m); per cell the number of points and the mean and standard deviation of z;
2. a cell is landable when it has at least `min_points_per_cell` points and a std of z of at
   most `max_std_dev_m` (0.2 m);
3. smoothing over a `smoothing_size` x `smoothing_size` (11 x 11) window around each cell:
   a landable cell stays landable only if more than `min_landable_neighbours` (70) cells of
   the window are landable and at most `max_height_diff_neighbours` (70) cells of the window
   differ from it in mean height by more than `max_height_diff_m` (0.1 m);
4. a site is a cell whose whole disc of `disc_radius_cells` (6) cells is landable after
   smoothing; the site nearest the window centre wins.

No slope test and no terrain class test: `labels` is only used to report the class of the
chosen site (the most common label in its disc).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from scipy import ndimage

from services.mapping.sites import (
    NO_SITE_ALL_REJECTED,
    NO_SITE_EMPTY,
    NO_SITE_NO_FINITE,
    REASONS,
    LandingSite,
    SiteSearchResult,
)
from shared_schema.classes import CLASS_NAMES, NUM_CLASSES

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Px4SlpConfig:
    cell_m: float = 0.25
    window_m: float = 10.0
    min_points_per_cell: int = 3  # our choice; the description only says 'enough points'
    max_std_dev_m: float = 0.2
    smoothing_size: int = 11
    min_landable_neighbours: int = 70
    max_height_diff_neighbours: int = 70
    max_height_diff_m: float = 0.1
    disc_radius_cells: int = 6

    def __post_init__(self) -> None:
        if not self.cell_m > 0 or not self.window_m > self.cell_m:
            raise ValueError("Px4SlpConfig: need 0 < cell_m < window_m")
        if self.smoothing_size < 1 or self.smoothing_size % 2 == 0:
            raise ValueError(f"Px4SlpConfig.smoothing_size must be odd and >= 1, got {self.smoothing_size}")
        if self.disc_radius_cells < 0:
            raise ValueError("Px4SlpConfig.disc_radius_cells must be >= 0")


@dataclass
class Px4SlpGrid:
    """Per-cell results, arrays (n, n) indexed [ix, iy]; cell (0,0) corner at origin_xy."""

    origin_xy: np.ndarray
    count: np.ndarray
    mean_z: np.ndarray
    std_z: np.ndarray
    landable: np.ndarray  # step 2
    smoothed: np.ndarray  # step 3
    site: np.ndarray  # step 4


def px4_slp_grid(points_map: np.ndarray, centre_xy: np.ndarray, config: Px4SlpConfig | None = None) -> Px4SlpGrid:
    """Steps 1-4 over the window around centre_xy.

    points_map: (N,3) float64 metres, map frame, finite. centre_xy: (2,) metres, map frame.
    """
    cfg = config or Px4SlpConfig()
    n = int(round(cfg.window_m / cfg.cell_m))
    origin = np.asarray(centre_xy, dtype=np.float64) - 0.5 * n * cfg.cell_m
    ij = np.floor((points_map[:, :2] - origin) / cfg.cell_m).astype(np.int64)
    inside = (ij >= 0).all(axis=1) & (ij < n).all(axis=1)
    flat = ij[inside, 0] * n + ij[inside, 1]
    z = points_map[inside, 2]
    cnt = np.bincount(flat, minlength=n * n).astype(np.float64)
    zc = z - (z.mean() if z.size else 0.0)  # numerically safer variance
    s1 = np.bincount(flat, weights=zc, minlength=n * n)
    s2 = np.bincount(flat, weights=zc * zc, minlength=n * n)
    mean = np.where(cnt > 0, s1 / np.maximum(cnt, 1), np.nan)
    var = np.where(cnt > 0, s2 / np.maximum(cnt, 1) - np.nan_to_num(mean) ** 2, np.nan)
    std = np.sqrt(np.maximum(var, 0.0))
    mean = mean + (z.mean() if z.size else 0.0)
    cnt, mean, std = cnt.reshape(n, n), mean.reshape(n, n), std.reshape(n, n)
    landable = (cnt >= cfg.min_points_per_cell) & (std <= cfg.max_std_dev_m)
    # Step 3: smoothing window statistics.
    h = cfg.smoothing_size // 2
    lp = np.pad(landable, h, constant_values=False)
    n_land = sliding_window_view(lp, (cfg.smoothing_size, cfg.smoothing_size)).sum(axis=(2, 3))
    mp = np.pad(mean, h, constant_values=np.nan)
    win = sliding_window_view(mp, (cfg.smoothing_size, cfg.smoothing_size))
    with np.errstate(invalid="ignore"):
        n_diff = (np.abs(win - mean[:, :, None, None]) > cfg.max_height_diff_m).sum(axis=(2, 3))
    smoothed = landable & (n_land > cfg.min_landable_neighbours) & (n_diff <= cfg.max_height_diff_neighbours)
    # Step 4: a fully landable disc.
    r = cfg.disc_radius_cells
    yy, xx = np.mgrid[-r : r + 1, -r : r + 1]
    disk = xx * xx + yy * yy <= r * r
    site = ndimage.binary_erosion(smoothed, structure=disk, border_value=0)
    return Px4SlpGrid(origin, cnt, mean, std, landable, smoothed, site)


def px4_slp_search(
    points_map: np.ndarray,
    labels: np.ndarray | None = None,
    *,
    centre_xy: np.ndarray | None = None,
    config: Px4SlpConfig | None = None,
) -> SiteSearchResult:
    """Best PX4-SLP site (or none) in the window around centre_xy.

    points_map: (N,3) float, metres, map frame; non-finite rows dropped and counted.
    labels: (N,) int class per point or None; only reported, never tested.
    centre_xy: (2,) float metres, map frame, window centre (the vehicle); default: the
        centroid of the points.
    Returns a SiteSearchResult with at most one site; rejected counts use the main
    search's names: too_few_points (cell empty or sparse), rough (std too large, or
    dropped by smoothing), near_edge (landable but its disc is not).
    """
    cfg = config or Px4SlpConfig()
    pts = np.asarray(points_map, dtype=np.float64).reshape(-1, 3)
    finite = np.isfinite(pts).all(axis=1)
    res = SiteSearchResult(sites=[], rejected={k: 0 for k in REASONS}, n_dropped_nonfinite=int((~finite).sum()))
    pts = pts[finite]
    lab = None if labels is None else np.asarray(labels).ravel()[finite]
    res.n_points = int(pts.shape[0])
    if pts.shape[0] == 0:
        res.no_site = NO_SITE_NO_FINITE if res.n_dropped_nonfinite else NO_SITE_EMPTY
        return res
    centre = pts[:, :2].mean(axis=0) if centre_xy is None else np.asarray(centre_xy, dtype=np.float64)
    g = px4_slp_grid(pts, centre, cfg)
    res.n_candidates = int(g.count.size)
    res.rejected["too_few_points"] = int((g.count < cfg.min_points_per_cell).sum())
    res.rejected["rough"] = int(((g.count >= cfg.min_points_per_cell) & ~g.smoothed).sum())
    res.rejected["near_edge"] = int((g.smoothed & ~g.site).sum())
    if not g.site.any():
        res.no_site = NO_SITE_ALL_REJECTED
        return res
    ii, jj = np.nonzero(g.site)
    cxy = g.origin_xy + (np.stack([ii, jj], axis=1) + 0.5) * cfg.cell_m
    k = int(np.argmin(np.hypot(*(cxy - centre).T)))
    i, j = ii[k], jj[k]
    cls = -1
    if lab is not None:
        rad = (cfg.disc_radius_cells + 0.5) * cfg.cell_m
        near = np.hypot(*(pts[:, :2] - cxy[k]).T) <= rad
        good = lab[near]
        good = good[(good >= 0) & (good < NUM_CLASSES)].astype(np.int64)
        if good.size:
            cls = int(np.bincount(good, minlength=NUM_CLASSES).argmax())
    res.sites = [
        LandingSite(
            position_m=(float(cxy[k, 0]), float(cxy[k, 1]), float(g.mean_z[i, j])),
            class_index=cls,
            class_name=CLASS_NAMES[cls] if cls >= 0 else "unknown",
            score=1.0,
            sigma_z_m=float(g.std_z[i, j]),
            alpha_rad=float("nan"),
            torque_nm=float("nan"),
            yaw_rad=0.0,
            n_points=int(g.count[i, j]),
            edge_distance_m=float("nan"),
            inlier_ratio=float("nan"),
        )
    ]
    res.class_index = cls if cls >= 0 else None
    return res
