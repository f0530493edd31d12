"""The close look: the chosen site's ground judged from the sweeps of the last few metres.

From the mapping altitude (~11 m) the voxel map cannot show rocks of 5-15 cm that are
0.15-0.4 m wide: the LiDAR's rings are ~0.5 m apart there and 0.15 m voxels average a rock with
the ground round it (the LIO's height jitter between sweeps may add to it; not measured) (BENCHMARKS.md,
session 17: over a rock field a 5 cm bump stood 1 cm above its surroundings in the flown map).
Low over the site the same LiDAR sees it finely: the dome's rings are 2.9 deg apart, 0.15 m
from 3 m, with thousands of returns on the footprint per sweep.

So while the vehicle descends onto a site, each sweep taken between `min_height_m` and
`max_height_m` above it contributes its points within `radius_m` of the site and `band_m` of its
height. Each sweep is levelled on its own (a plane fitted to that sweep's points, refitted on the
points within `plane_inlier_m`), so a sweep's pose error (a few cm of height, a fraction of a
degree) cancels; the residuals of the last `window_sweeps` sweeps are binned into `cell_m` cells,
and a cell with at least `min_cell_points` returns is observed. The verdict on the site:

- "rough": at least `bump_min_cells` observed cells stand more than `bump_height_m` off the
  plane (a rock, a hole, a kerb). Latched for that site: later sweeps do not clear it;
- "smooth": at least `min_coverage` of the disc's cells observed and no such cells;
- "unseen": not enough of the disc observed yet (too high, too low, off to one side).

The mapping service reports a "rough" site as failing its re-test, so flight aborts the descent
and climbs (the same path as any failed re-test). Pure numpy; no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

STATES = ("unseen", "smooth", "rough")


@dataclass(frozen=True)
class CloseLookConfig:
    enabled: bool = True
    min_height_m: float = 1.5  # below, the vehicle's own legs and the gusts' tilt crowd the view
    max_height_m: float = 4.5  # above, the rings are too far apart for 0.15 m rocks
    radius_m: float = 1.2  # the disc judged (the search's candidate radius: footprint + margin)
    band_m: float = 0.3  # points within this of the site's height (not the vehicle, not a wall)
    plane_inlier_m: float = 0.03  # the per-sweep plane is refitted on points this close to it
    cell_m: float = 0.1
    min_cell_points: int = 16
    min_coverage: float = 0.5
    bump_height_m: float = 0.045
    bump_min_cells: int = 4
    window_sweeps: int = 5
    same_site_m: float = 0.5  # a target that moves further is a new site: the look starts over

    def __post_init__(self) -> None:
        if not 0 <= self.min_height_m < self.max_height_m:
            raise ValueError(f"close_look: need 0 <= min_height_m < max_height_m, got "
                             f"{self.min_height_m}, {self.max_height_m}")
        for name in ("radius_m", "band_m", "plane_inlier_m", "cell_m", "bump_height_m", "same_site_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"close_look.{name} must be > 0, got {v}")
        if not 0 < self.min_coverage <= 1:
            raise ValueError(f"close_look.min_coverage must be in (0, 1], got {self.min_coverage}")
        for name in ("min_cell_points", "bump_min_cells", "window_sweeps"):
            if getattr(self, name) < 1:
                raise ValueError(f"close_look.{name} must be >= 1, got {getattr(self, name)}")


@dataclass(frozen=True)
class CloseLookVerdict:
    state: str  # one of STATES
    bump_cells: int  # observed cells more than bump_height_m off the plane
    max_residual_m: float  # largest |mean residual| of an observed cell (NaN: none observed)
    coverage: float  # observed cells / cells of the disc
    sweeps: int  # sweeps in the window

    def describe(self) -> str:
        return (f"close look {self.state}: {self.bump_cells} cells over the bump limit, largest "
                f"{self.max_residual_m:.3f} m, {self.coverage:.0%} of the disc seen in {self.sweeps} sweeps")


def level_sweep(points: np.ndarray, centre_xyz: np.ndarray, cfg: CloseLookConfig) -> np.ndarray | None:
    """(M, 3) of one sweep's points near the site: x, y relative to the site and the height off
    that sweep's own plane. None when fewer than 3 * min_cell_points returns fall on the disc."""
    p = np.asarray(points, dtype=np.float64)
    p = p[np.isfinite(p).all(axis=1)]
    d = p - np.asarray(centre_xyz, dtype=np.float64)[None, :]
    keep = (np.hypot(d[:, 0], d[:, 1]) <= cfg.radius_m) & (np.abs(d[:, 2]) <= cfg.band_m)
    d = d[keep]
    if d.shape[0] < 3 * cfg.min_cell_points:
        return None
    use = np.ones(d.shape[0], dtype=bool)
    for _ in range(3):  # least squares z = a x + b y + c, then on the inliers of the last fit
        if use.sum() < 3 * cfg.min_cell_points:
            return None
        A = np.column_stack([d[use, 0], d[use, 1], np.ones(int(use.sum()))])
        coef, *_ = np.linalg.lstsq(A, d[use, 2], rcond=None)
        r = d[:, 2] - (coef[0] * d[:, 0] + coef[1] * d[:, 1] + coef[2])
        use = np.abs(r) <= max(cfg.plane_inlier_m, 2.5 * float(np.median(np.abs(r[use]))) * 1.4826)
    return np.column_stack([d[:, 0], d[:, 1], r])


def judge(residuals: list[np.ndarray], cfg: CloseLookConfig) -> CloseLookVerdict:
    """The verdict on levelled sweeps (level_sweep's output, all relative to the same site)."""
    n_disc = math.pi * cfg.radius_m ** 2 / cfg.cell_m ** 2
    if not residuals:
        return CloseLookVerdict("unseen", 0, float("nan"), 0.0, 0)
    q = np.concatenate(residuals, axis=0)
    ij = np.floor(q[:, :2] / cfg.cell_m).astype(np.int64)
    # one integer key per cell, counted by bincount over the cells' bounding box (a disc's:
    # ~600 cells), not np.unique on rows (which sorts: 22 ms on 5 sweeps' ~40k points)
    ij -= ij.min(axis=0)
    width = int(ij[:, 1].max()) + 1
    key = ij[:, 0] * width + ij[:, 1]
    if (int(ij[:, 0].max()) + 1) * width <= 4_000_000:
        cnt = np.bincount(key)
        sums = np.bincount(key, q[:, 2])
        occupied = cnt > 0
        cnt, mean = cnt[occupied], sums[occupied] / cnt[occupied]
    else:  # points spread far beyond a disc (not from level_sweep)
        _, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
        mean = np.bincount(inv.ravel(), q[:, 2]) / cnt
    seen = cnt >= cfg.min_cell_points
    coverage = float(min(1.0, seen.sum() / n_disc))
    if not seen.any():
        return CloseLookVerdict("unseen", 0, float("nan"), coverage, len(residuals))
    dev = np.abs(mean[seen])
    bumps = int((dev > cfg.bump_height_m).sum())
    state = "rough" if bumps >= cfg.bump_min_cells else ("smooth" if coverage >= cfg.min_coverage else "unseen")
    return CloseLookVerdict(state, bumps, float(dev.max()), coverage, len(residuals))


class CloseLook:
    """The look at one site at a time; feed every registered sweep, ask for the verdict."""

    def __init__(self, cfg: CloseLookConfig | None = None) -> None:
        self.cfg = cfg or CloseLookConfig()
        self.reset()

    def reset(self) -> None:
        self._site: np.ndarray | None = None
        self._window: list[np.ndarray] = []
        # latched: once "rough", no later window replaces it (the site stays refused)
        self.verdict = CloseLookVerdict("unseen", 0, float("nan"), 0.0, 0)
        # over the whole look at this site (for the log and the evaluation): the most cells over
        # the limit and the largest cell residual of any window, the sweeps judged, and whether the
        # vehicle has gone on below the band after judging some
        self.peak_cells = 0
        self.peak_residual_m = 0.0
        self.judged = 0
        self.finished = False

    def _follow(self, site_xyz: np.ndarray) -> None:
        if self._site is None or float(np.linalg.norm(site_xyz[:2] - self._site[:2])) > self.cfg.same_site_m:
            self.reset()
            self._site = site_xyz.copy()

    def add_sweep(self, points_map: np.ndarray, vehicle_xyz: np.ndarray, site_xyz: np.ndarray) -> CloseLookVerdict:
        """One registered sweep (map frame) with the vehicle's position and the site's at its time."""
        site = np.asarray(site_xyz, dtype=np.float64)
        if not self.cfg.enabled or not np.all(np.isfinite(site)):
            return self.verdict
        self._follow(site)
        h = float(vehicle_xyz[2] - site[2])
        if h < self.cfg.min_height_m and self.judged:
            self.finished = True
        if self.cfg.min_height_m <= h <= self.cfg.max_height_m and self.verdict.state != "rough":
            lev = level_sweep(points_map, site, self.cfg)
            if lev is not None:
                self._window = (self._window + [lev])[-self.cfg.window_sweeps:]
                self.verdict = judge(self._window, self.cfg)
                self.judged += 1
                self.peak_cells = max(self.peak_cells, self.verdict.bump_cells)
                if math.isfinite(self.verdict.max_residual_m):
                    self.peak_residual_m = max(self.peak_residual_m, self.verdict.max_residual_m)
        return self.verdict

    def verdict_for(self, site_xyz: np.ndarray) -> CloseLookVerdict | None:
        """The verdict if it is about this site (within same_site_m), else None."""
        if self._site is None or float(np.linalg.norm(np.asarray(site_xyz)[:2] - self._site[:2])) > self.cfg.same_site_m:
            return None
        return self.verdict
