"""Watch the site being landed on for something new standing on it, sweep by sweep.

The site search re-tests the target at its own rate (2 Hz) against the accumulated map and the
mission aborts after a few failed re-tests: about 3 s from a person walking in to the abort in
the closed loop. This is the fast path: every registered sweep, LiDAR points that stand more
than `min_height_m` above the site within `radius_m` of it, in ground cells that held nothing
that tall when the watch began (what the map held then is static: a bush beside the site that
the site search accepted is not a hazard), are an intrusion. The mapping service publishes it on
`mapping/hazards` and the mission aborts at once.

Pure numpy (and scipy.ndimage): arrays in, arrays out; no I/O, no clocks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import binary_dilation

from shared_schema.classes import PERSON, VEHICLE


@dataclass(frozen=True)
class HazardConfig:
    radius_m: float = 2.0  # watched disc around the site (the mission's site_clear_radius_m)
    min_height_m: float = 0.5  # above the site's height: lower is ground, grass, LIO z wander
    min_points: int = 5  # in one sweep; fewer is noise
    cell_m: float = 0.25  # ground cells of the static record
    self_radius_m: float = 0.6  # returns this near the vehicle are its own gear or propellers
    # What stood there is taken from the map out to radius_m + static_margin_m, and each such
    # cell counts as static within static_slack_m: one sweep is registered against the map with
    # some error (0.2-0.3 m measured in a FINAL transit at 30 m), and a parked car 2.2 m from the
    # site, just outside the disc in the map, came in at 1.9 m in one sweep and aborted a landing
    # (evaluation, default 120) when the record held only the disc and one cell of slack
    static_margin_m: float = 1.0
    static_slack_m: float = 0.5
    # the site may move this far from where the watch began (the re-test refines the target as
    # the map fills) and the watch follows it: the static record reaches this much farther
    follow_m: float = 0.0

    def __post_init__(self) -> None:
        if not (self.radius_m > 0 and self.min_height_m > 0 and self.cell_m > 0 and self.self_radius_m >= 0):
            raise ValueError(f"HazardConfig: radius, height and cell must be > 0, self radius >= 0: {self}")
        if not (self.static_margin_m >= 0 and self.static_slack_m >= 0 and self.follow_m >= 0):
            raise ValueError(f"HazardConfig: static margin, slack and follow distance must be >= 0: {self}")
        if self.min_points < 1:
            raise ValueError(f"HazardConfig.min_points must be >= 1, got {self.min_points}")


@dataclass(frozen=True)
class Intrusion:
    kind: str  # "person" | "vehicle" | "obstacle" (from the points' labels, when the camera saw them)
    position_m: np.ndarray  # (3,) map frame: the points' centroid in x, y; the site's height
    radius_m: float  # the farthest point from that centroid, in x, y
    n_points: int
    distance_m: float  # from the site's centre to the nearest point, x, y


class SiteWatch:
    """The watch over one site: the static record is taken from the map when it is made, round
    where the site was then (`origin`); the watched disc is round `site`, which `move` updates."""

    def __init__(self, site_xyz: np.ndarray, map_points: np.ndarray, config: HazardConfig | None = None) -> None:
        self.cfg = cfg = config or HazardConfig()
        self.site = np.asarray(site_xyz, dtype=np.float64).reshape(3).copy()
        if not np.all(np.isfinite(self.site)):
            raise ValueError(f"SiteWatch: site {site_xyz!r} is not finite")
        self.origin = self.site.copy()
        # cells each side of the origin: the disc, how far it may follow the site, the static
        # margin and the slack
        reach = cfg.radius_m + cfg.follow_m + cfg.static_margin_m
        self.n = int(np.ceil((reach + cfg.static_slack_m) / cfg.cell_m)) + 1
        occupied = np.zeros((2 * self.n + 1, 2 * self.n + 1), dtype=bool)
        pts = np.asarray(map_points, dtype=np.float64).reshape(-1, 3)
        tall = self._tall(pts, reach)
        ij, ok = self._cells(pts[tall])
        occupied[ij[ok, 0], ij[ok, 1]] = True
        # slack: a static object's edge moves by the LiDAR's noise and the sweep's pose error
        self.static = _dilate(occupied, int(np.ceil(cfg.static_slack_m / cfg.cell_m - 1e-9)))

    def _tall(self, pts: np.ndarray, radius_m: float | None = None) -> np.ndarray:
        fin = np.all(np.isfinite(pts), axis=1)
        d = np.hypot(pts[:, 0] - self.site[0], pts[:, 1] - self.site[1])
        r = self.cfg.radius_m if radius_m is None else radius_m
        return fin & (d <= r) & (pts[:, 2] - self.site[2] > self.cfg.min_height_m)

    def move(self, site_xyz: np.ndarray) -> bool:
        """Watch the disc round site_xyz from now on, with the same static record; False (and
        nothing changed) when it is not finite or over follow_m from the origin (a new watch)."""
        site = np.asarray(site_xyz, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(site)) or np.hypot(*(site[:2] - self.origin[:2])) > self.cfg.follow_m + 1e-9:
            return False
        self.site = site.copy()
        return True

    def _cells(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ij = np.floor((pts[:, :2] - self.origin[:2]) / self.cfg.cell_m + 0.5).astype(np.int64) + self.n
        ok = np.all((ij >= 0) & (ij <= 2 * self.n), axis=1)
        return ij, ok

    def check(self, points_map: np.ndarray, labels: np.ndarray | None, vehicle_xyz: np.ndarray) -> Intrusion | None:
        """points_map: (N,3) one sweep, map frame; labels: (N,) class per point or -1, or None;
        vehicle_xyz: (3,) the vehicle's position then. Returns the intrusion, or None."""
        pts = np.asarray(points_map, dtype=np.float64).reshape(-1, 3)
        veh = np.asarray(vehicle_xyz, dtype=np.float64).reshape(3)
        cand = self._tall(pts)
        if np.all(np.isfinite(veh)):
            cand &= np.linalg.norm(pts - veh, axis=1) > self.cfg.self_radius_m
        idx = np.flatnonzero(cand)
        if idx.size < self.cfg.min_points:
            return None
        ij, ok = self._cells(pts[idx])
        new = ok & ~self.static[np.clip(ij[:, 0], 0, self.static.shape[0] - 1), np.clip(ij[:, 1], 0, self.static.shape[1] - 1)]
        idx = idx[new]
        if idx.size < self.cfg.min_points:
            return None
        p = pts[idx]
        c = p[:, :2].mean(axis=0)
        kind = "obstacle"
        if labels is not None:
            lab = np.asarray(labels).reshape(-1)[idx]
            seen = lab[lab >= 0]
            if seen.size and (seen == PERSON).mean() >= 0.5:
                kind = "person"
            elif seen.size and (seen == VEHICLE).mean() >= 0.5:
                kind = "vehicle"
        return Intrusion(kind=kind, position_m=np.array([c[0], c[1], self.site[2]]),
                         radius_m=float(np.hypot(*(p[:, :2] - c).T).max()), n_points=int(idx.size),
                         distance_m=float(np.hypot(p[:, 0] - self.site[0], p[:, 1] - self.site[1]).min()))



def _dilate(grid: np.ndarray, k: int) -> np.ndarray:
    """Each True cell spread to the cells within k cells of it (a disc of radius k)."""
    if k <= 0:
        return grid.copy()
    d = np.arange(-k, k + 1)
    return binary_dilation(grid, structure=d[:, None] ** 2 + d[None, :] ** 2 <= k * k)
