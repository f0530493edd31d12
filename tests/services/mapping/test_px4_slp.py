"""PX4 safe_landing_planner baseline rule (services/mapping/px4_slp.py)."""

from __future__ import annotations

import math

import numpy as np

from services.mapping.px4_slp import Px4SlpConfig, px4_slp_grid, px4_slp_search
from services.mapping.sites import NO_SITE_ALL_REJECTED, NO_SITE_EMPTY
from shared_schema.classes import GRASS, PAVED


def cloud(x0, x1, y0, y1, z_fn=None, density=400.0, noise=0.03, seed=0):
    rng = np.random.default_rng(seed)
    n = int((x1 - x0) * (y1 - y0) * density)
    xy = np.c_[rng.uniform(x0, x1, n), rng.uniform(y0, y1, n)]
    z = np.zeros(n) if z_fn is None else z_fn(xy[:, 0], xy[:, 1])
    return np.c_[xy, z + rng.normal(0, noise, n)]


def test_flat_ground_gives_site_near_centre():
    pts = cloud(-6, 6, -6, 6, seed=1)
    res = px4_slp_search(pts, np.full(len(pts), PAVED), centre_xy=np.array([0.3, -0.2]))
    assert res.best is not None, f"no PX4 site on flat ground: {res.rejected}"
    x, y, z = res.best.position_m
    assert math.hypot(x - 0.3, y + 0.2) < 0.25, f"site {x:.2f},{y:.2f} not next to the window centre"
    assert abs(z) < 0.02 and res.best.class_index == PAVED


def test_slope_only_seen_through_height_differences():
    """The baseline has no slope test: a smooth 15 deg plane passes the per-cell std test and
    is dropped only by the smoothing's height-difference count; 2 deg passes."""
    k = math.tan(math.radians(15))
    pts = cloud(-6, 6, -6, 6, lambda x, y: k * x, seed=2)
    grid = px4_slp_grid(pts, np.zeros(2))
    # Per-cell std on 0.25 m cells of a 15 deg plane: 0.25 * tan(15) / sqrt(12) + noise ~ 0.03 m.
    assert np.nanmedian(grid.std_z) < 0.2
    res = px4_slp_search(pts, np.full(len(pts), GRASS), centre_xy=np.zeros(2))
    # A 15 deg plane differs by more than 0.1 m from most cells of an 11x11 window (2.75 m),
    # so smoothing drops it: the rule rejects slopes indirectly, through height differences.
    n_far = int((np.abs(np.arange(-5, 6) * 0.25 * k) > 0.1).sum()) * 11  # window cells > 0.1 m off
    assert n_far > 70 and res.best is None, f"{n_far} differing window cells; site {res.best}"
    # A gentle 2 deg plane is accepted.
    k2 = math.tan(math.radians(2))
    res2 = px4_slp_search(cloud(-6, 6, -6, 6, lambda x, y: k2 * x, seed=3), centre_xy=np.zeros(2))
    assert res2.best is not None


def test_rough_and_empty_cells_rejected():
    rng = np.random.default_rng(4)
    pts = cloud(-6, 6, -6, 6, seed=4)
    rough = np.abs(pts[:, 0]) < 3
    pts[rough, 2] += rng.normal(0, 0.4, rough.sum())  # std 0.4 m > 0.2 m
    res = px4_slp_search(pts, centre_xy=np.zeros(2))
    assert res.rejected["rough"] > 0
    if res.best is not None:
        assert abs(res.best.position_m[0]) > 3 + 6 * 0.25 - 0.25, f"site on rough ground {res.best.position_m}"
    res = px4_slp_search(np.zeros((0, 3)))
    assert res.no_site == NO_SITE_EMPTY
    sparse = cloud(-6, 6, -6, 6, density=10.0, seed=5)  # ~0.6 points per 0.0625 m^2 cell
    res = px4_slp_search(sparse, centre_xy=np.zeros(2))
    assert res.no_site == NO_SITE_ALL_REJECTED and res.rejected["too_few_points"] > 800


def test_disc_radius_and_smoothing_counts():
    cfg = Px4SlpConfig()
    pts = cloud(-6, 6, -6, 6, seed=6)
    # A 0.5 m wide gap (no points) at x = 1: cells there are empty, so no disc of 6 cells
    # (1.5 m) may cover it.
    pts = pts[np.abs(pts[:, 0] - 1.0) > 0.25]
    grid = px4_slp_grid(pts, np.zeros(2), cfg)
    ii, jj = np.nonzero(grid.site)
    cx = grid.origin_xy[0] + (ii + 0.5) * cfg.cell_m
    assert cx.size > 0
    assert np.all(np.abs(cx - 1.0) >= 0.25 + 6 * cfg.cell_m - cfg.cell_m), "a site disc covers the gap"
    # A border cell's 11x11 window holds 6 x 11 = 66 cells: never more than 70 landable.
    assert not grid.smoothed[0].any() and not grid.smoothed[-1].any(), "border cells cannot have >70 landable neighbours"
    assert grid.smoothed[1, 6:-6].all(), "one cell in (7 x 11 = 77 window cells) a flat cell stays landable"
