"""What stands along the way to a landing site: the highest mapped point in a corridor.

Flight reaches a site more than a few metres off at a transit height. Climbing to search altitude
every time is safe but slow (default 120 of the evaluation: 20 s of climb and a 30 m descent for
an 8 m move) and registers the final sweeps from far up. The map can say more: for the corridor
from the vehicle to each site (the segment, `half_width_m` either side and around both ends) it
gives the highest mapped point, and whether the corridor is mapped at all (the fraction of its
`cell_m` cells holding a point). A corridor mapped too sparsely has no top: what is not in the map
is not known to be clear. What to do with the top (fly level when everything is well below the
vehicle) is flight's decision; this module only measures.

The map's points are what the LiDAR saw, and a down-looking dome sees nothing above its own
height: a top near the height the vehicle flew at may be the edge of the view, not of the thing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CorridorConfig:
    half_width_m: float = 3.0
    cell_m: float = 1.0
    min_coverage: float = 0.9  # below this fraction of mapped cells the corridor has no top

    def __post_init__(self) -> None:
        if not (self.half_width_m > 0 and self.cell_m > 0 and 0.0 < self.min_coverage <= 1.0):
            raise ValueError(f"corridor config out of range: {self}")


@dataclass(frozen=True)
class Corridor:
    top_m: float | None  # highest mapped z (map frame) in the corridor; None: not mapped enough
    coverage: float  # fraction of the corridor's cells holding at least one point


def corridor_tops(points: np.ndarray, start_m: np.ndarray, ends_m: np.ndarray,
                  cfg: CorridorConfig = CorridorConfig()) -> list[Corridor]:
    """For each end (K,2|3) the corridor from `start_m` (2|3,) to it, over `points` (N,3) map.

    A cell belongs to a corridor when its centre is within half_width_m + half a cell diagonal of
    the segment; its height is the highest point in it. Non-finite points are ignored."""
    start = np.asarray(start_m, float)[:2]
    ends = np.asarray(ends_m, float)
    if ends.size == 0:
        return []
    ends = np.atleast_2d(ends)[:, :2]
    if not np.all(np.isfinite(start)) or not np.all(np.isfinite(ends)):
        raise ValueError("corridor ends must be finite")
    pts = np.asarray(points, float).reshape(-1, 3)
    reach = cfg.half_width_m + cfg.cell_m
    lo = np.minimum(start, ends.min(axis=0)) - reach
    hi = np.maximum(start, ends.max(axis=0)) + reach
    inside = np.all(np.isfinite(pts), axis=1) & np.all((pts[:, :2] >= lo) & (pts[:, :2] < hi), axis=1)
    pts = pts[inside]
    shape = np.ceil((hi - lo) / cfg.cell_m).astype(np.int64)
    top = np.full(int(shape[0] * shape[1]), -np.inf)
    if len(pts):
        ij = np.minimum(((pts[:, :2] - lo) / cfg.cell_m).astype(np.int64), shape - 1)
        np.maximum.at(top, ij[:, 0] * shape[1] + ij[:, 1], pts[:, 2])
    top = top.reshape(shape[0], shape[1])
    cx = lo[0] + (np.arange(shape[0]) + 0.5) * cfg.cell_m
    cy = lo[1] + (np.arange(shape[1]) + 0.5) * cfg.cell_m
    gx, gy = np.meshgrid(cx, cy, indexing="ij")
    near = cfg.half_width_m + cfg.cell_m * np.sqrt(0.5)
    out = []
    for end in ends:
        seg = end - start
        L2 = float(seg @ seg)
        s = np.zeros_like(gx) if L2 == 0.0 else np.clip(((gx - start[0]) * seg[0] + (gy - start[1]) * seg[1]) / L2,
                                                        0.0, 1.0)
        inn = np.hypot(gx - (start[0] + s * seg[0]), gy - (start[1] + s * seg[1])) <= near
        cells = top[inn]
        seen = np.isfinite(cells)
        coverage = float(seen.mean()) if cells.size else 0.0
        out.append(Corridor(float(cells[seen].max()) if coverage >= cfg.min_coverage else None, coverage))
    return out
