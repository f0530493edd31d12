"""Landing-site search over a labelled point map (the paper's section 4.5, eq. 4 and 5).

Pipeline, per terrain class in `LANDING_PRIORITY` (paved > hard_land > grass > sand),
stopping at the first class that yields a valid site:

1. keep the points of the class; bin them into fine xy cells (one centroid per cell, the
   voxel downsample) and into candidate cells `candidate_spacing_m` apart: each candidate
   cell's centroid is the centre of a circular candidate site of `candidate_radius_m`;
2. gather every candidate's neighbourhood as a dense (C, S, 3) array through a fixed
   stencil of fine cells (no per-candidate Python loop);
3. test the candidates in order, compacting the survivors after each test, and count the
   first failing test of each:
   - too_few_points: raw point density in the disc below `min_density_per_m2`
     (unobserved ground or water, which returns few LiDAR echoes);
   - near_edge: the distance from the centre to the edge of the class's region (cells of
     other labels, unobserved cells, and cells with fewer echoes round them than
     `min_density_per_m2`) below `min_edge_distance_m` (a lookup, so it comes before the
     costly tests);
   - rough: sigma_z, the RMS distance of the disc's cell centroids from their
     least-squares plane, above `max_sigma_z_m`, or at least `bump_min_points` centroids
     more than `bump_height_m` from it (a rock, a hole);
   - no_plane: a batched RANSAC (`ransac_iterations` hypotheses per candidate), refined by
     least squares on its inliers, explains less than `min_inlier_ratio` of the disc;
   - slope: alpha = arccos(|v_up . n|) above `max_slope_deg` (eq. 4);
   - obstacle: any map point, of any class, more than `obstacle_clearance_m` above the
     site plane within `descent_radius_m` (the descent cylinder);
   - unstable: the landing-gear tipping torque T at the best heading (gear.py) above the
     limit;
   - elevated: the site stands on a surface above the ground around it (a flat roof, a car,
     a container: flat and level to every test above, and a roof is often labelled paved by
     the camera). The lowest map point per `surface_cell_m` cell is split into surfaces where
     neighbouring cells differ by more than `surface_step_m` (a wall; kerbs and slopes up to
     ~30 deg do not split); the site is rejected when cells of another surface more than
     `drop_height_m` below it lie within `drop_radius_m` in at least `min_drop_sectors` of the
     8 compass sectors round it (and `min_drop_cells` in all). A smooth hill is one surface and
     passes; a pit, a trench or a terrace wall on one side fills 1-4 sectors and passes; a
     pier or terrace with the drop on most sides is rejected with the roofs. In eval_sites'
     worlds, candidates on roofs and cars saw the drop in 7-8 sectors, ground candidates beside
     the sloped ramp's 2.6 m trench in 1-2. A roof wider than ~2 x drop_radius_m (less the
     shadow of its walls) shows no ground round its middle and is not recognised;
   - rough_area: more than `rough_area_max_fraction` of the discs centred on a
     `candidate_spacing_m` lattice within `rough_area_radius_m` of the site (those with points
     enough to be tested) fail the roughness test. One disc over rubble can look smooth by
     chance where the map is sparse (with hundreds of candidates on a rough patch, the
     smoothest-looking one is picked), and the vehicle touches down a few decimetres off;
4. score = 1 / (max(sigma_z, floor) * max(alpha, floor) * max(T, floor)) (eq. 5), and the
   top k spatially distinct sites are returned.

sigma_z differs from the paper's plain standard deviation of z on purpose: it is taken
about the fitted plane, so that a uniform slope is judged by alpha (its own test) and not
twice. Bad input (empty map, all unlabelled, non-finite rows) gives a result with no site
and a reason, never an exception.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from scipy import ndimage

from services.mapping.gear import GearConfig, rotate_contacts, torque_from_heights
from shared_schema.classes import CLASS_NAMES, LANDABLE, LANDING_PRIORITY, NUM_CLASSES

log = logging.getLogger(__name__)

REASONS: tuple[str, ...] = ("too_few_points", "rough", "no_plane", "slope", "unstable", "obstacle", "near_edge",
                            "elevated", "rough_area")
PASSED = -1  # reason code of a candidate that passed every test
_CHUNK = 2048  # candidates evaluated together (bounds the search's memory on a large map)

# no_site reasons
NO_SITE_EMPTY = "empty_map"
NO_SITE_NO_FINITE = "no_finite_points"
NO_SITE_UNLABELLED = "no_labelled_points"
NO_SITE_NO_LANDABLE = "no_landable_points"
NO_SITE_ALL_REJECTED = "all_candidates_rejected"


class SiteInputError(ValueError):
    """Arrays given to the site search have inconsistent shapes."""


@dataclass(frozen=True)
class SiteSearchConfig:
    """Settings of the landing-site search. Lengths in metres, angles in degrees."""

    footprint_radius_m: float = 0.5  # vehicle footprint incl. rotors
    margin_m: float = 0.2  # added to the footprint: candidate_radius_m
    candidate_spacing_m: float = 0.5  # downsample: one candidate centre per cell of this size
    max_neighbours: int = 96  # target fine cells per candidate disc (sets neighbour_cell_m)
    neighbour_cell_m: float | None = None  # fine cell; None: radius * sqrt(pi / max_neighbours)
    min_density_per_m2: float = 20.0  # raw class points per m^2 in the disc
    min_cells: int = 8  # and at least this many fine cells with points
    max_sigma_z_m: float = 0.03
    bump_height_m: float = 0.05
    bump_min_points: int = 3
    # rough ground round the site: probe discs on a candidate_spacing_m lattice within this
    # radius are roughness-tested as candidates are; more than this share of the observed
    # ones rough rejects the site (radius 0 turns it off)
    rough_area_radius_m: float = 2.0
    rough_area_max_fraction: float = 0.15
    ransac_iterations: int = 32
    ransac_inlier_m: float = 0.05
    ransac_eval_points: int = 64  # hypotheses are scored on this many random disc cells
    min_inlier_ratio: float = 0.8
    max_slope_deg: float = 8.0
    gear: GearConfig = field(default_factory=GearConfig)
    max_torque_nm: float | None = None  # None: gear.max_torque_nm (resting tilt gear.max_tilt_deg)
    obstacle_clearance_m: float = 0.3
    descent_radius_m: float | None = None  # None: candidate radius + 0.3 m
    min_edge_distance_m: float | None = None  # None: candidate radius
    grid_cell_m: float = 0.2  # edge / obstacle grid
    unobserved_gap_m: float = 0.3  # empty gaps narrower than ~2x this inside a region are filled
    edge_min_class_fraction: float = 0.5  # a grid cell belongs to the region above this share of its labelled points
    other_landable_is_edge: bool = True  # False: other landable classes do not end a region
    # elevated surfaces (roofs, cars): see the module docstring; drop_height_m = inf turns it off
    surface_cell_m: float = 0.5
    surface_step_m: float = 0.3  # between neighbouring cells: a wall, not a kerb or a slope
    drop_height_m: float = 1.0
    drop_radius_m: float = 12.0
    min_drop_cells: int = 4  # of surface_cell_m: 1 m^2 of lower ground at the default
    min_drop_sectors: int = 5  # of 8 compass sectors: lower ground on most sides, not one
    min_label_confidence: float = 0.0  # points below are treated as unlabelled
    sigma_floor_m: float = 0.005
    alpha_floor_rad: float = math.radians(0.5)
    torque_floor_nm: float = 0.02
    top_k: int = 5
    min_site_separation_m: float | None = None  # None: candidate radius
    max_grid_cells: int = 16_000_000
    seed: int = 0

    def __post_init__(self) -> None:
        positive = (
            "footprint_radius_m",
            "candidate_spacing_m",
            "max_sigma_z_m",
            "bump_height_m",
            "ransac_inlier_m",
            "max_slope_deg",
            "grid_cell_m",
            "surface_cell_m",
            "surface_step_m",
            "drop_height_m",
            "drop_radius_m",
        )
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"SiteSearchConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("margin_m", "min_density_per_m2", "obstacle_clearance_m", "unobserved_gap_m", "rough_area_radius_m"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"SiteSearchConfig.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("max_neighbours", "ransac_iterations", "ransac_eval_points", "top_k", "min_cells", "bump_min_points",
                     "min_drop_cells", "min_drop_sectors"):
            if getattr(self, name) < 1:
                raise ValueError(f"SiteSearchConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.min_drop_sectors > 8:
            raise ValueError(f"SiteSearchConfig.min_drop_sectors is of 8 sectors, got {self.min_drop_sectors}")
        if not 0 < self.min_inlier_ratio <= 1:
            raise ValueError(f"SiteSearchConfig.min_inlier_ratio must be in (0, 1], got {self.min_inlier_ratio}")
        if not 0 <= self.rough_area_max_fraction < 1:
            raise ValueError(f"SiteSearchConfig.rough_area_max_fraction must be in [0, 1), got {self.rough_area_max_fraction}")
        if not 0 < self.edge_min_class_fraction <= 1:
            raise ValueError("SiteSearchConfig.edge_min_class_fraction must be in (0, 1]")
        for name in ("sigma_floor_m", "alpha_floor_rad", "torque_floor_nm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"SiteSearchConfig.{name} must be > 0 (it guards a division)")

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> SiteSearchConfig:
        """Build from plain values; unknown keys are rejected by name; `gear` may be a dict."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown SiteSearchConfig keys: {', '.join(unknown)}")
        values = dict(values)
        gear = values.get("gear")
        if isinstance(gear, dict):
            gknown = {f.name for f in dataclasses.fields(GearConfig)}
            gunknown = sorted(set(gear) - gknown)
            if gunknown:
                raise ValueError(f"unknown GearConfig keys: {', '.join(gunknown)}")
            values["gear"] = GearConfig(**gear)
        return cls(**values)

    # -- derived values --
    @property
    def candidate_radius_m(self) -> float:
        return self.footprint_radius_m + self.margin_m

    @property
    def fine_cell_m(self) -> float:
        if self.neighbour_cell_m is not None:
            return self.neighbour_cell_m
        return self.candidate_radius_m * math.sqrt(math.pi / self.max_neighbours)

    @property
    def torque_limit_nm(self) -> float:
        return self.gear.max_torque_nm if self.max_torque_nm is None else self.max_torque_nm

    @property
    def descent_radius(self) -> float:
        return self.candidate_radius_m + 0.3 if self.descent_radius_m is None else self.descent_radius_m

    @property
    def edge_distance_limit_m(self) -> float:
        return self.candidate_radius_m if self.min_edge_distance_m is None else self.min_edge_distance_m

    @property
    def separation_m(self) -> float:
        return self.candidate_radius_m if self.min_site_separation_m is None else self.min_site_separation_m


@dataclass(frozen=True)
class LandingSite:
    """One landing site, map frame."""

    position_m: tuple[float, float, float]  # site centre on the fitted plane, map frame
    class_index: int
    class_name: str
    score: float
    sigma_z_m: float
    alpha_rad: float
    torque_nm: float
    yaw_rad: float  # best heading of the vehicle (body x) from map x, counter-clockwise
    n_points: int  # raw class points in the candidate disc
    edge_distance_m: float
    inlier_ratio: float


@dataclass
class SiteSearchResult:
    """Top sites (best first) and why the others were rejected."""

    sites: list[LandingSite]
    rejected: dict[str, int]  # summed over the classes searched
    no_site: str | None = None  # reason when `sites` is empty
    class_index: int | None = None  # class of the sites, None when no site
    classes_searched: list[int] = field(default_factory=list)
    rejected_per_class: dict[int, dict[str, int]] = field(default_factory=dict)
    n_candidates: int = 0
    n_points: int = 0  # points accepted (finite)
    n_dropped_nonfinite: int = 0
    n_bad_labels: int = 0  # labels outside [-1, NUM_CLASSES), treated as unlabelled
    # the re-evaluation of a site already chosen (search_sites' `target`): the passing
    # candidate nearest to it, whatever the ranking (None when none passes), and the test the
    # target itself failed (None when it passes)
    target: LandingSite | None = None
    target_reason: str | None = None
    grids: Any = field(default=None, repr=False)  # internal, cleared before returning

    @property
    def best(self) -> LandingSite | None:
        return self.sites[0] if self.sites else None


@dataclass
class CandidateEvaluation:
    """Per-candidate measurements of one class (arrays of length C, map frame)."""

    centre_xyz: np.ndarray  # (C,3) float64 m; z from the fitted plane (NaN before it)
    reason: np.ndarray  # (C,) int8: index into REASONS of the first failed test, or PASSED
    n_points: np.ndarray  # (C,) int64 raw class points in the disc
    density_per_m2: np.ndarray  # (C,) float64
    sigma_z_m: np.ndarray  # (C,) float32 (NaN where not reached)
    max_residual_m: np.ndarray  # (C,) float32 largest |distance| of a disc cell centroid from the LS plane
    rough_area_fraction: np.ndarray  # (C,) float32 share of the rough probe discs round it (NaN: not reached)
    inlier_ratio: np.ndarray  # (C,) float32
    alpha_rad: np.ndarray  # (C,) float32
    torque_nm: np.ndarray  # (C,) float32
    yaw_rad: np.ndarray  # (C,) float32
    obstacle_height_m: np.ndarray  # (C,) float32 highest point above the plane in the cylinder
    edge_distance_m: np.ndarray  # (C,) float32
    drop_m: np.ndarray  # (C,) float32 site height above the lowest other surface near it (NaN: none)
    drop_sectors: np.ndarray  # (C,) int8 compass sectors (of 8) holding ground over drop_height_m below
    score: np.ndarray  # (C,) float64, 0 where rejected
    timings_ms: dict[str, float] = field(default_factory=dict)  # wall time per step

    def counts(self) -> dict[str, int]:
        return {name: int((self.reason == i).sum()) for i, name in enumerate(REASONS)}


# ---------------------------------------------------------------------------------------
# Input cleaning and grids
# ---------------------------------------------------------------------------------------


def _lo_hi(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N,2) -> (min (2,), max (2,)), one column at a time (a reduce over axis 0 of a strided
    (N,2) view is about 10x slower in numpy)."""
    return np.array([xy[:, 0].min(), xy[:, 1].min()]), np.array([xy[:, 0].max(), xy[:, 1].max()])


@dataclass
class _Clean:
    points: np.ndarray  # (N,3) float64
    labels: np.ndarray  # (N,) int64, -1 unlabelled
    n_dropped_nonfinite: int
    n_bad_labels: int


def _clean(points_map: np.ndarray, labels: np.ndarray, confidences: np.ndarray | None, cfg: SiteSearchConfig) -> _Clean:
    pts = np.asarray(points_map, dtype=np.float64)
    if pts.size == 0:
        pts = pts.reshape(0, 3)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise SiteInputError(f"points_map must be (N, 3), got {pts.shape}")
    lab = np.asarray(labels)
    conf = None if confidences is None else np.asarray(confidences, dtype=np.float64).ravel()
    if lab.ndim == 2:  # (N, NUM_CLASSES) probabilities
        if lab.shape[0] != pts.shape[0] or lab.shape[1] != NUM_CLASSES:
            raise SiteInputError(f"label probabilities must be ({pts.shape[0]}, {NUM_CLASSES}), got {lab.shape}")
        prob = lab.astype(np.float64)
        lab = prob.argmax(axis=1)
        conf = prob.max(axis=1) if conf is None else conf
    lab = lab.ravel()
    if lab.shape[0] != pts.shape[0]:
        raise SiteInputError(f"labels must be ({pts.shape[0]},), got {lab.shape}")
    if conf is not None and conf.shape[0] != pts.shape[0]:
        raise SiteInputError(f"confidences must be ({pts.shape[0]},), got {conf.shape}")
    lab_f = lab.astype(np.float64)
    all_finite = bool(np.isfinite(pts).all())
    finite = None if all_finite else np.isfinite(pts).all(axis=1)
    bad = ~np.isfinite(lab_f) | (lab_f < -1) | (lab_f >= NUM_CLASSES)
    labi = np.where(bad, -1, np.nan_to_num(lab_f, nan=-1)).astype(np.int64)
    if conf is not None and cfg.min_label_confidence > 0:
        labi = np.where(~(conf >= cfg.min_label_confidence), -1, labi)
    if finite is None:  # the usual case: no copies
        return _Clean(pts, labi, 0, int(bad.sum()))
    return _Clean(pts[finite], labi[finite], int((~finite).sum()), int((bad & finite).sum()))


@dataclass
class _Grid:
    origin: np.ndarray  # (2,) float64 xy of cell (0, 0)'s corner
    cell_m: float
    shape: tuple[int, int]  # (nx, ny)

    @staticmethod
    def around(xy_min: np.ndarray, xy_max: np.ndarray, cell_m: float, pad_m: float, max_cells: int) -> _Grid:
        lo = xy_min - pad_m
        span = xy_max + pad_m - lo
        n = np.maximum(np.ceil(span / cell_m).astype(np.int64), 1) + 1
        if n[0] * n[1] > max_cells:
            scale = math.sqrt(n[0] * n[1] / max_cells)
            log.warning("map extent %.0f x %.0f m: grid cell raised from %.3f to %.3f m", span[0], span[1], cell_m, cell_m * scale)
            cell_m *= scale
            n = np.maximum(np.ceil(span / cell_m).astype(np.int64), 1) + 1
        return _Grid(lo, float(cell_m), (int(n[0]), int(n[1])))

    def index(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        i = np.floor((xy[:, 0] - self.origin[0]) / self.cell_m).astype(np.int64)
        j = np.floor((xy[:, 1] - self.origin[1]) / self.cell_m).astype(np.int64)
        return np.clip(i, 0, self.shape[0] - 1, out=i), np.clip(j, 0, self.shape[1] - 1, out=j)

    def flat(self, xy: np.ndarray) -> np.ndarray:
        i, j = self.index(xy)
        return i * self.shape[1] + j

    def centres(self, i: np.ndarray, j: np.ndarray) -> np.ndarray:
        return self.origin + (np.stack([i, j], axis=-1) + 0.5) * self.cell_m


def _stencil(radius_m: float, cell_m: float, cell_slack: bool = True) -> np.ndarray:
    """(S,2) int cell offsets whose cells can hold a point within radius_m of a point in cell
    (0,0); cell_slack False: the lattice nodes within radius_m of node (0,0)."""
    reach = radius_m + (cell_m * math.sqrt(2.0) if cell_slack else 1e-9 * cell_m)
    n = int(math.ceil(reach / cell_m))
    di, dj = np.meshgrid(np.arange(-n, n + 1), np.arange(-n, n + 1), indexing="ij")
    keep = np.hypot(di, dj) * cell_m <= reach
    return np.stack([di[keep], dj[keep]], axis=1)


def _gather_index(grid: _Grid, ci: np.ndarray, cj: np.ndarray, stencil: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(flat cell index (C, S), 0 outside the grid; inside (C, S)) of (ci, cj) + stencil."""
    gi = ci[:, None] + stencil[None, :, 0]
    gj = cj[:, None] + stencil[None, :, 1]
    inside = (gi >= 0) & (gi < grid.shape[0]) & (gj >= 0) & (gj < grid.shape[1])
    return np.where(inside, gi * grid.shape[1] + gj, 0), inside


def _gather(grid: _Grid, table: np.ndarray, ci: np.ndarray, cj: np.ndarray, stencil: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """table (nx*ny,) gathered at (ci, cj) + stencil -> ((C, S) values, (C, S) inside); the
    values outside the grid are table[0]: mask them with inside."""
    flat, inside = _gather_index(grid, ci, cj, stencil)
    return table[flat], inside


@dataclass
class _MapGrids:
    """Class-independent grids over all (finite) points: max height and label counts per cell,
    and (lazily, for the elevated test) the surfaces of the lowest points on a coarser grid."""

    grid: _Grid
    count_labelled: np.ndarray  # (nx*ny,) int64, points with a label per cell
    count_all: np.ndarray  # (nx*ny,) int64, points per cell
    count_label: np.ndarray  # (NUM_CLASSES, nx*ny) int64
    zmax: np.ndarray  # (nx*ny,) float64, -inf where empty
    points: np.ndarray  # (N,3) the points the grids were built from
    _surfaces: tuple[tuple[float, float], _Grid, np.ndarray, np.ndarray] | None = None  # lazily
    _edges: dict[tuple, np.ndarray] = field(default_factory=dict)  # edge_distance_map's, by its inputs

    @staticmethod
    def build(clean: _Clean, cfg: SiteSearchConfig) -> _MapGrids:
        xy = clean.points[:, :2]
        pad = cfg.descent_radius + cfg.candidate_radius_m + 2 * cfg.grid_cell_m
        grid = _Grid.around(*_lo_hi(xy), cfg.grid_cell_m, pad, cfg.max_grid_cells)
        ncell = grid.shape[0] * grid.shape[1]
        cell = grid.flat(xy)
        lab = clean.labels
        has = lab >= 0
        count_label = np.bincount(lab[has] * ncell + cell[has], minlength=NUM_CLASSES * ncell).reshape(NUM_CLASSES, ncell)
        zmax = np.full(ncell, -np.inf)
        np.maximum.at(zmax, cell, clean.points[:, 2])
        return _MapGrids(grid, count_label.sum(axis=0), np.bincount(cell, minlength=ncell), count_label, zmax, clean.points)

    def surfaces(self, cell_m: float, step_m: float) -> tuple[_Grid, np.ndarray, np.ndarray]:
        """(grid, lowest z per cell (+inf where empty), surface label per cell) of the map on a
        cell_m grid; label 0 is an empty cell or one that differs by more than step_m from a
        4-neighbour (the band along a wall)."""
        if self._surfaces is None or self._surfaces[0] != (cell_m, step_m):
            # the same extent as the main grid: at cell_m >= grid_cell_m it has no more cells than
            # the main grid, which max_grid_cells already bounded (hence that bound here)
            g = _Grid.around(self.grid.origin, self.grid.origin + np.array(self.grid.shape) * self.grid.cell_m,
                             cell_m, 0.0, max(len(self.zmax), 1))
            z = np.full(g.shape[0] * g.shape[1], np.inf)
            np.minimum.at(z, g.flat(self.points[:, :2]), self.points[:, 2])
            z = z.reshape(g.shape)
            occ = np.isfinite(z)
            zn = np.where(occ, z, np.nan)  # a difference with an empty cell is nan: no jump
            step = np.zeros_like(occ)
            jump = np.abs(np.diff(zn, axis=0)) > step_m
            step[1:] |= jump
            step[:-1] |= jump
            jump = np.abs(np.diff(zn, axis=1)) > step_m
            step[:, 1:] |= jump
            step[:, :-1] |= jump
            lab, _ = ndimage.label(occ & ~step)
            self._surfaces = ((cell_m, step_m), g, z.ravel(), lab.ravel())
        return self._surfaces[1], self._surfaces[2], self._surfaces[3]

    def edge_distance_map(self, class_index: int, cfg: SiteSearchConfig) -> np.ndarray:
        """(nx*ny,) float32 distance, m, from each cell to the edge of the class's region
        (computed once per class and settings)."""
        key = (class_index, cfg.other_landable_is_edge, cfg.edge_min_class_fraction, cfg.unobserved_gap_m,
               cfg.min_density_per_m2)
        if key not in self._edges:
            self._edges[key] = self._edge_distance_map(class_index, cfg)
        return self._edges[key]

    def _edge_distance_map(self, class_index: int, cfg: SiteSearchConfig) -> np.ndarray:
        if cfg.other_landable_is_edge:
            cnt = self.count_label[class_index]
        else:
            cnt = self.count_label[sorted(LANDABLE)].sum(axis=0)
        nx, ny = self.grid.shape
        # the share is of the cell's labelled points: unlabelled ones (seen by the LiDAR, never
        # by the camera) are no evidence of another class. Counted against the region they cut
        # a camera-covered pad into islands (a 14 m pad at 6 m gave only near_edge rejections);
        # a cell with no labelled point is unobserved, an edge unless a narrow gap below
        # Ground with fewer echoes than a site needs (min_density_per_m2 over 3 x 3 cells: a
        # pond's few returns, the fringe of the LiDAR's view) counts as unobserved too, so a disc
        # cannot hang half over it on the density of its other half
        occupied = self.count_labelled > 0
        if cfg.min_density_per_m2 > 0:
            mean = ndimage.uniform_filter(self.count_all.reshape(nx, ny).astype(np.float64), size=3, mode="constant")
            dense = mean / self.grid.cell_m ** 2 >= cfg.min_density_per_m2 * (1.0 - 1e-9)  # points per m^2
            occupied &= dense.ravel()
        member = occupied & (cnt >= cfg.edge_min_class_fraction * np.maximum(self.count_labelled, 1))
        member = member.reshape(nx, ny)
        r = int(math.ceil(cfg.unobserved_gap_m / self.grid.cell_m))
        if r > 0:
            yy, xx = np.mgrid[-r : r + 1, -r : r + 1]
            disk = xx * xx + yy * yy <= r * r
            closed = ndimage.binary_closing(member, structure=disk, border_value=0)
            member = member | (closed & ~occupied.reshape(nx, ny))
        padded = np.pad(member, 1, constant_values=False)
        edt = ndimage.distance_transform_edt(padded)[1:-1, 1:-1]
        dist = np.maximum(edt * self.grid.cell_m - 0.5 * self.grid.cell_m, 0.0)
        return dist.astype(np.float32).ravel()


# ---------------------------------------------------------------------------------------
# Candidate evaluation (vectorised over candidates)
# ---------------------------------------------------------------------------------------


def _batched_plane(P: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weighted least-squares planes. P (C,S,3), w (C,S) {0,1} -> mean (C,3), normal (C,3) z>=0, lambda_min (C,)."""
    w = w.astype(P.dtype)
    wsum = np.maximum(w.sum(axis=1), 1.0)
    mean = np.matmul(w[:, None, :], P)[:, 0, :] / wsum[:, None]
    D = (P - mean[:, None, :]) * np.sqrt(w)[..., None]
    cov = np.matmul(D.transpose(0, 2, 1), D).astype(np.float64) / wsum[:, None, None]
    evals, evecs = np.linalg.eigh(cov)
    n = evecs[:, :, 0]
    n = n * np.where(n[:, 2] < 0, -1.0, 1.0)[:, None]
    return mean.astype(np.float64), n, np.maximum(evals[:, 0], 0.0)


def _plane_distance(P: np.ndarray, mean: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Signed distances (C,S) of P (C,S,3) from planes through mean (C,3) with normal (C,3)."""
    n = normal.astype(P.dtype)
    d = (mean * normal).sum(axis=1).astype(P.dtype)
    return np.matmul(P, n[:, :, None])[:, :, 0] - d[:, None]


def _ransac(
    P: np.ndarray, n_valid: np.ndarray, iters: int, thr: float, n_eval: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Batched RANSAC over compacted neighbourhoods.

    P: (C,S,3) float32, valid rows first (n_valid (C,) of them) in random spatial order.
    Hypotheses are planes through 3 random valid rows; each is scored on the first
    min(n_valid, n_eval) rows (a random subset). Returns the best plane as (point (C,3),
    unit normal (C,3) with z >= 0).
    """
    C, S, _ = P.shape
    pick = np.minimum((rng.random((C, iters * 3)) * n_valid[:, None]).astype(np.int64), S - 1)
    tri = np.take_along_axis(P, pick[..., None], axis=1).reshape(C, iters, 3, 3)
    n = np.cross(tri[:, :, 1] - tri[:, :, 0], tri[:, :, 2] - tri[:, :, 0])
    norm = np.linalg.norm(n, axis=-1)
    good = norm > 1e-9
    n = n / np.where(good, norm, 1.0)[..., None]
    d = (n * tri[:, :, 0]).sum(axis=-1)  # (C,H)
    k = min(S, n_eval)
    dist = np.matmul(P[:, :k, :], n.transpose(0, 2, 1)) - d[:, None, :]  # (C,k,H)
    rows = np.arange(k)[None, :, None] < np.minimum(n_valid, k)[:, None, None]
    inl = (dist * dist < np.float32(thr * thr)) & rows
    count = np.where(good, np.count_nonzero(inl, axis=1), -1)  # (C,H)
    best = count.argmax(axis=1)
    ar = np.arange(C)
    nb = n[ar, best]
    nb = nb * np.where(nb[:, 2] < 0, -1.0, 1.0)[:, None]
    return tri[ar, best, 0].astype(np.float64), nb.astype(np.float64)


def _contact_heights_grid(
    gear: GearConfig,
    fine: _Grid,
    cnt: np.ndarray,
    cent: np.ndarray,
    centres: np.ndarray,
    z_centre: np.ndarray,
    normal: np.ndarray,
) -> np.ndarray:
    """Gear contact heights (C, Yd, F) relative to each site's plane height at its centre.

    The highest fine-cell centroid within foot_radius_m of each contact point (the same
    surface samples as the disc tests), or the site plane where there is none. Same rule
    as gear.contact_heights, but read from the fine grid instead of a (C,S) neighbour list.
    """
    feet = rotate_contacts(gear.contacts_body, gear.yaws_rad[gear.distinct_yaw_index])  # (Y,F,2)
    Y, F, _ = feet.shape
    C = centres.shape[0]
    pos = (centres[:, None, :] + feet.reshape(1, Y * F, 2)).reshape(-1, 2)  # (C*YF,2)
    st = _stencil(gear.foot_radius_m, fine.cell_m)
    fi, fj = fine.index(pos)
    c_cnt, inside = _gather(fine, cnt, fi, fj, st)  # (C*YF, S)
    flat = np.where(inside, (fi[:, None] + st[None, :, 0]) * fine.shape[1] + (fj[:, None] + st[None, :, 1]), 0)
    c = cent[flat]  # (C*YF, S, 3)
    d2 = (c[..., 0] - pos[:, None, 0]) ** 2 + (c[..., 1] - pos[:, None, 1]) ** 2
    near = inside & (c_cnt > 0) & (d2 <= gear.foot_radius_m**2)
    zc = np.repeat(z_centre, Y * F)
    h = np.where(near, c[..., 2] - zc[:, None], -np.inf).max(axis=1).reshape(C, Y * F)
    nz = np.maximum(normal[:, 2], 1e-6)
    rel = feet.reshape(1, Y * F, 2)
    plane_h = -(normal[:, None, 0] * rel[..., 0] + normal[:, None, 1] * rel[..., 1]) / nz[:, None]
    h = np.where(np.isfinite(h), h, plane_h)
    return h.reshape(C, Y, F)


def evaluate_candidates(
    points_map: np.ndarray,
    labels: np.ndarray,
    class_index: int,
    centres_xy: np.ndarray | None = None,
    config: SiteSearchConfig | None = None,
    confidences: np.ndarray | None = None,
) -> CandidateEvaluation:
    """Measure and test candidate sites of one class.

    points_map: (N,3) float, metres, map frame; non-finite rows are dropped.
    labels: (N,) int class index per point (-1 unlabelled), or (N, NUM_CLASSES) probabilities.
    class_index: the terrain class whose points form the site surface.
    centres_xy: (C,2) float, metres, map frame candidate centres; None: the downsampled
        class points (one per candidate_spacing_m cell), as the search does.
    confidences: (N,) float in [0, 1] label confidence, optional.
    """
    cfg = config or SiteSearchConfig()
    clean = _clean(points_map, labels, confidences, cfg)
    grids = _MapGrids.build(clean, cfg) if clean.points.shape[0] else None
    return _evaluate_class(clean, grids, class_index, centres_xy, cfg, np.random.default_rng(cfg.seed))


def _empty_eval(centres: np.ndarray) -> CandidateEvaluation:
    C = centres.shape[0]
    nanf = np.full(C, np.nan, dtype=np.float32)
    return CandidateEvaluation(
        centre_xyz=np.concatenate([centres, np.full((C, 1), np.nan)], axis=1),
        reason=np.zeros(C, dtype=np.int8),
        n_points=np.zeros(C, dtype=np.int64),
        density_per_m2=np.zeros(C),
        sigma_z_m=nanf.copy(),
        max_residual_m=nanf.copy(),
        rough_area_fraction=nanf.copy(),
        inlier_ratio=nanf.copy(),
        alpha_rad=nanf.copy(),
        torque_nm=nanf.copy(),
        yaw_rad=nanf.copy(),
        obstacle_height_m=nanf.copy(),
        edge_distance_m=nanf.copy(),
        drop_m=nanf.copy(),
        drop_sectors=np.zeros(C, dtype=np.int8),
        score=np.zeros(C),
    )


@dataclass
class _Discs:
    """Candidate discs gathered from the fine grid (see `_discs`)."""

    P: np.ndarray  # (C, S, 3) float32 cell centroids relative to (centre xy, mean z); 0 where not valid
    valid: np.ndarray  # (C, S) bool
    n_cells: np.ndarray  # (C,) valid cells
    n_raw: np.ndarray  # (C,) int64 class points in the disc
    zref: np.ndarray  # (C,) float64 mean height of the valid cells

    def density_per_m2(self, cfg: SiteSearchConfig) -> np.ndarray:
        return self.n_raw / (math.pi * cfg.candidate_radius_m ** 2)

    def testable(self, cfg: SiteSearchConfig) -> np.ndarray:
        return (self.density_per_m2(cfg) >= cfg.min_density_per_m2) & (self.n_cells >= max(cfg.min_cells, 3))


def _discs(fine: _Grid, cnt: np.ndarray, cent: np.ndarray, centres: np.ndarray, cfg: SiteSearchConfig) -> _Discs:
    """The fine cells (with points) whose centroids lie within the candidate radius of each
    centre, compacted to the fullest disc, in a fixed random order (so that any prefix of the
    valid rows is a random spatial subset of the disc)."""
    r = cfg.candidate_radius_m
    stencil = _stencil(r, fine.cell_m)
    stencil = stencil[np.random.default_rng(12345).permutation(stencil.shape[0])]
    ci, cj = fine.index(centres)
    nb_cnt, inside = _gather(fine, cnt, ci, cj, stencil)
    flat = np.where(inside, (ci[:, None] + stencil[None, :, 0]) * fine.shape[1] + (cj[:, None] + stencil[None, :, 1]), 0)
    dxy = cent[flat, :2] - centres[:, None, :]
    valid = inside & (nb_cnt > 0) & ((dxy[:, :, 0] ** 2 + dxy[:, :, 1] ** 2) <= r * r)
    n_cells = valid.sum(axis=1)
    n_raw = np.where(valid, nb_cnt, 0).sum(axis=1).astype(np.int64)
    smax = max(int(n_cells.max()) if n_cells.size else 0, 1)
    order = np.argsort(~valid, axis=1, kind="stable")[:, :smax]
    flat = np.take_along_axis(flat, order, axis=1)
    valid = np.take_along_axis(valid, order, axis=1)
    P64 = cent[flat]
    P64[:, :, :2] -= centres[:, None, :]
    zref = np.where(valid, P64[:, :, 2], 0.0).sum(axis=1) / np.maximum(n_cells, 1)
    P64[:, :, 2] -= zref[:, None]
    P = np.where(valid[..., None], P64, 0.0).astype(np.float32)
    return _Discs(P, valid, n_cells, n_raw, zref)


def _roughness(P: np.ndarray, valid: np.ndarray, cfg: SiteSearchConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step 3a on (C, S, 3) discs: (sigma_z (C,), largest |residual| (C,), rough (C,) bool)."""
    mean, normal, lam = _batched_plane(P, valid)
    sigma = np.sqrt(lam).astype(np.float32)
    absr = np.where(valid, np.abs(_plane_distance(P, mean, normal)), 0.0)
    bumps = np.count_nonzero(absr > cfg.bump_height_m, axis=1)
    max_res = absr.max(axis=1) if absr.shape[1] else np.zeros(P.shape[0])
    return sigma, max_res.astype(np.float32), (sigma > cfg.max_sigma_z_m) | (bumps >= cfg.bump_min_points)


def _rough_fraction(fine: _Grid, cnt: np.ndarray, cent: np.ndarray, centres: np.ndarray, cfg: SiteSearchConfig,
                    chunk: int = 4096) -> np.ndarray:
    """Share of the testable probe discs round each centre that fail the roughness test; 0
    where none is testable. The probes are the nodes of the candidate_spacing_m lattice
    (anchored at the map origin) within rough_area_radius_m of the centre's nearest node, so
    one site's re-test sees the probes the search that found it saw."""
    s = cfg.candidate_spacing_m
    st = _stencil(cfg.rough_area_radius_m, s, cell_slack=False)
    nodes = np.round(centres / s).astype(np.int64)[:, None, :] + st[None, :, :]  # (C, S, 2)
    lo = nodes.reshape(-1, 2).min(axis=0)
    width = int(nodes[..., 1].max() - lo[1]) + 1
    # one int64 key per node (np.unique over rows sorts far slower); inverse: each centre's probes
    keys, inverse = np.unique((nodes[..., 0] - lo[0]) * width + (nodes[..., 1] - lo[1]), return_inverse=True)
    probes = np.stack([keys // width + lo[0], keys % width + lo[1]], axis=1).astype(np.float64) * s
    state = np.zeros(keys.shape[0], dtype=np.int8)  # 0 untested, 1 smooth, 2 rough
    for k in range(0, probes.shape[0], chunk):
        d = _discs(fine, cnt, cent, probes[k:k + chunk], cfg)
        ok = d.testable(cfg)
        if ok.any():
            _, _, rough = _roughness(d.P[ok], d.valid[ok], cfg)
            state[k:k + chunk][ok] = np.where(rough, 2, 1)
    v = state[inverse.reshape(nodes.shape[:2])]
    tested = np.count_nonzero(v > 0, axis=1)
    return (np.count_nonzero(v == 2, axis=1) / np.maximum(tested, 1)).astype(np.float32)


def _evaluate_class(
    clean: _Clean,
    grids: _MapGrids | None,
    class_index: int,
    centres_xy: np.ndarray | None,
    cfg: SiteSearchConfig,
    rng: np.random.Generator,
) -> CandidateEvaluation:
    sel = clean.labels == class_index
    cls = clean.points[sel]
    r = cfg.candidate_radius_m
    if centres_xy is None:
        if cls.shape[0] == 0:
            return _empty_eval(np.zeros((0, 2)))
        centres_xy = _downsample_centres(cls[:, :2], cfg.candidate_spacing_m)
    centres = np.asarray(centres_xy, dtype=np.float64).reshape(-1, 2)
    ev = _empty_eval(centres)
    C = centres.shape[0]
    t_last = [time.perf_counter()]

    def _tick(name: str) -> None:
        now = time.perf_counter()
        ev.timings_ms[name] = ev.timings_ms.get(name, 0.0) + (now - t_last[0]) * 1e3
        t_last[0] = now

    if C == 0 or cls.shape[0] == 0 or grids is None:
        return ev  # every candidate: too_few_points (reason 0)

    _tick("setup")
    # Step 1: fine grid of class points: one centroid per cell (reaching the rough-area probes).
    (clo, chi), (plo, phi) = _lo_hi(cls[:, :2]), _lo_hi(centres)
    fine = _Grid.around(
        np.minimum(clo, plo),
        np.maximum(chi, phi),
        cfg.fine_cell_m,
        r + 2 * cfg.fine_cell_m + cfg.rough_area_radius_m,
        cfg.max_grid_cells,
    )
    nfine = fine.shape[0] * fine.shape[1]
    cell = fine.flat(cls[:, :2])
    cnt = np.bincount(cell, minlength=nfine)
    sums = np.stack([np.bincount(cell, weights=cls[:, k], minlength=nfine) for k in range(3)], axis=1)
    cent = sums / np.maximum(cnt, 1)[:, None]

    _tick("fine_grid")
    # Steps 2-3h per chunk of candidates: the (C, S) discs and the gear's contact samples are
    # the search's largest arrays, so a large map's search holds a chunk's worth at a time.
    for k in range(0, C, _CHUNK):
        _evaluate_chunk(ev, np.arange(k, min(C, k + _CHUNK)), centres, fine, cnt, cent, grids, class_index, cfg, rng,
                        _tick)
    # Step 4: score, eq. 5.
    alive = np.flatnonzero(ev.reason == PASSED)
    s = np.maximum(ev.sigma_z_m[alive], cfg.sigma_floor_m).astype(np.float64)
    a = np.maximum(ev.alpha_rad[alive], cfg.alpha_floor_rad).astype(np.float64)
    t = np.maximum(ev.torque_nm[alive], cfg.torque_floor_nm).astype(np.float64)
    ev.score[alive] = 1.0 / (s * a * t)
    _tick("score")
    return ev


def _evaluate_chunk(ev: CandidateEvaluation, idx: np.ndarray, all_centres: np.ndarray, fine: _Grid, cnt: np.ndarray,
                    cent: np.ndarray, grids: _MapGrids, class_index: int, cfg: SiteSearchConfig,
                    rng: np.random.Generator, tick: Callable[[str], None]) -> None:
    """Steps 2-3h for the candidates idx (indices into ev's arrays, centres all_centres[idx]):
    writes their measurements and reasons into ev (PASSED is left to the caller)."""
    centres = all_centres[idx]
    # Step 2: dense neighbourhoods (c, S) through the stencil.
    disc = _discs(fine, cnt, cent, centres, cfg)
    P, valid, n_cells, zref = disc.P, disc.valid, disc.n_cells, disc.zref
    ev.n_points[idx] = disc.n_raw
    ev.density_per_m2[idx] = disc.density_per_m2(cfg)
    alive = np.flatnonzero(disc.testable(cfg))  # chunk-local; the others stay too_few_points (0)

    def reject(loc: np.ndarray, failed: np.ndarray, reason: str) -> np.ndarray:
        ev.reason[idx[loc[failed]]] = REASONS.index(reason)
        return loc[~failed]

    tick("gather")
    # Step 3a: distance to the edge of the class's region: a lookup per candidate, and the
    # commonest rejection in most maps, so the costly tests below skip those candidates.
    if alive.size:
        e = grids.edge_distance_map(class_index, cfg)[grids.grid.flat(centres[alive])]
        ev.edge_distance_m[idx[alive]] = e
        alive = reject(alive, e < cfg.edge_distance_limit_m, "near_edge")
    tick("edge")
    # Step 3b: roughness about the least-squares plane.
    Pa, Va = P[alive], valid[alive]
    sigma, max_res, rough = _roughness(Pa, Va, cfg)
    ev.sigma_z_m[idx[alive]] = sigma
    ev.max_residual_m[idx[alive]] = max_res
    keep = ~rough
    alive = reject(alive, rough, "rough")
    Pa, Va = Pa[keep], Va[keep]
    del P, valid, disc
    tick("rough")
    # Step 3c: batched RANSAC, refined by least squares on the inliers.
    if alive.size:
        p0, n0 = _ransac(Pa, n_cells[alive], cfg.ransac_iterations, cfg.ransac_inlier_m, cfg.ransac_eval_points, rng)
        inl = (np.abs(_plane_distance(Pa, p0, n0)) < cfg.ransac_inlier_m) & Va
        mean, normal, _ = _batched_plane(Pa, inl)
        inl = (np.abs(_plane_distance(Pa, mean, normal)) < cfg.ransac_inlier_m) & Va
        ratio = np.count_nonzero(inl, axis=1) / np.maximum(np.count_nonzero(Va, axis=1), 1)
        ev.inlier_ratio[idx[alive]] = ratio
        # plane height at the centre (0, 0): mean_z - (nx * mean_x + ny * mean_y) / nz
        nz = np.maximum(normal[:, 2], 1e-6)
        z0 = mean[:, 2] - (normal[:, 0] * mean[:, 0] + normal[:, 1] * mean[:, 1]) / nz
        ev.centre_xyz[idx[alive], 2] = zref[alive] + z0
        no_plane = ratio < cfg.min_inlier_ratio
        keep = ~no_plane
        alive = reject(alive, no_plane, "no_plane")
        normal, z0 = normal[keep], z0[keep]
    del Pa, Va
    tick("ransac")
    # Step 3d: slope, eq. 4.
    if alive.size:
        alpha = np.arccos(np.clip(np.abs(normal[:, 2]), 0.0, 1.0)).astype(np.float32)
        ev.alpha_rad[idx[alive]] = alpha
        steep = alpha > math.radians(cfg.max_slope_deg)
        keep = ~steep
        alive = reject(alive, steep, "slope")
        normal, z0 = normal[keep], z0[keep]
    tick("slope")
    # Step 3e: obstacles in the descent cylinder (any class, any height).
    if alive.size:
        g = grids.grid
        st = _stencil(cfg.descent_radius, g.cell_m)
        gi, gj = g.index(centres[alive])
        zmax, inside_g = _gather(g, grids.zmax, gi, gj, st)
        base = g.centres(gi, gj) - centres[alive]  # candidate's own cell centre, relative
        cxy = (st * g.cell_m)[None, :, :].astype(np.float32) + base[:, None, :].astype(np.float32)
        within = inside_g & (np.hypot(cxy[..., 0], cxy[..., 1]) <= cfg.descent_radius + 0.5 * g.cell_m)
        nz = np.maximum(normal[:, 2], 1e-6)
        plane_z = (ev.centre_xyz[idx[alive], 2][:, None]
                   - (normal[:, None, 0] * cxy[..., 0] + normal[:, None, 1] * cxy[..., 1]) / nz[:, None])
        above = np.where(within, zmax - plane_z, -np.inf).max(axis=1)
        ev.obstacle_height_m[idx[alive]] = above
        blocked = above > cfg.obstacle_clearance_m
        alive = reject(alive, blocked, "obstacle")
        normal, z0 = normal[~blocked], z0[~blocked]
    tick("obstacle")
    # Step 3f: landing-gear stability at the best heading.
    if alive.size:
        heights = _contact_heights_grid(cfg.gear, fine, cnt, cent, centres[alive], zref[alive] + z0, normal)
        torque, yaw, _ = torque_from_heights(cfg.gear, heights)
        ev.torque_nm[idx[alive]] = torque
        ev.yaw_rad[idx[alive]] = yaw
        alive = reject(alive, torque > cfg.torque_limit_nm, "unstable")
    tick("gear")
    # Step 3g: not on a roof: no other surface far below, near the site.
    if alive.size and math.isfinite(cfg.drop_height_m):
        high, drop, sectors = _elevated(grids, centres[alive], ev.centre_xyz[idx[alive], 2], cfg)
        ev.drop_m[idx[alive]], ev.drop_sectors[idx[alive]] = drop, sectors
        alive = reject(alive, high, "elevated")
    tick("elevated")
    # Step 3h: rough ground round the site (probe discs on a fixed lattice, so that a re-test
    # of one site sees the probes the search that found it saw). Last: the costliest per site.
    if alive.size and cfg.rough_area_radius_m > 0:
        frac = _rough_fraction(fine, cnt, cent, centres[alive], cfg)
        ev.rough_area_fraction[idx[alive]] = frac
        alive = reject(alive, frac > cfg.rough_area_max_fraction, "rough_area")
    tick("rough_area")
    ev.reason[idx[alive]] = PASSED


def _elevated(grids: _MapGrids, centres: np.ndarray, z_site: np.ndarray, cfg: SiteSearchConfig,
              chunk: int = 256) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step 3g for (C,2) centres at plane heights (C,): (elevated (C,) bool; drop_m (C,)
    float32, the site's height above the lowest cell of another surface within drop_radius_m,
    NaN when there is none; drop_sectors (C,) int8, how many of the 8 compass sectors round the
    site hold at least one cell of another surface over drop_height_m below it)."""
    g, zlow, lab = grids.surfaces(cfg.surface_cell_m, cfg.surface_step_m)
    foot = _stencil(cfg.footprint_radius_m, g.cell_m)
    disc = _stencil(cfg.drop_radius_m, g.cell_m)
    disc = disc[np.any(disc != 0, axis=1)]
    sector = (np.floor((np.arctan2(disc[:, 1], disc[:, 0]) + math.pi) / (math.pi / 4)).astype(np.int64)) % 8
    by_sector = [np.flatnonzero(sector == k) for k in range(8)]
    high = np.zeros(centres.shape[0], dtype=bool)
    drop = np.full(centres.shape[0], np.nan, dtype=np.float32)
    sectors = np.zeros(centres.shape[0], dtype=np.int8)
    for k in range(0, centres.shape[0], chunk):  # bounded memory: (chunk, |disc|) at a time
        sl = slice(k, k + chunk)
        gi, gj = g.index(centres[sl])
        # the site's surface: the one at its centre cell, else one under its footprint (the
        # highest-numbered; 0 only when the whole footprint is wall band or empty)
        own, inside = _gather(g, lab, gi, gj, foot)
        surface = lab[gi * g.shape[1] + gj]
        surface = np.where(surface > 0, surface, np.where(inside, own, 0).max(axis=1))
        flat, inside = _gather_index(g, gi, gj, disc)  # one index for both tables
        z, other = zlow[flat], lab[flat]
        low = inside & np.isfinite(z) & (other != surface[:, None])
        depth = np.where(low, z_site[sl, None] - z, -np.inf)
        deepest = depth.max(axis=1)
        drop[sl] = np.where(np.isfinite(deepest), deepest, np.nan)
        below = depth > cfg.drop_height_m
        sectors[sl] = sum(below[:, idx].any(axis=1).astype(np.int8) for idx in by_sector)
        high[sl] = (np.count_nonzero(below, axis=1) >= cfg.min_drop_cells) & (sectors[sl] >= cfg.min_drop_sectors)
    return high, drop, sectors


def _downsample_centres(xy: np.ndarray, spacing_m: float) -> np.ndarray:
    """(N,2) -> (C,2): centroid of the points in each occupied spacing_m cell."""
    lo, _ = _lo_hi(xy)
    i = np.floor((xy[:, 0] - lo[0]) / spacing_m).astype(np.int64)
    j = np.floor((xy[:, 1] - lo[1]) / spacing_m).astype(np.int64)
    nj = int(j.max()) + 1
    key = i * nj + j
    n = (int(i.max()) + 1) * nj
    if n > 4 * key.size + 1_000_000:  # sparse over a huge extent: sort instead of a dense table
        _, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
        inv = inv.ravel()
        sx = np.bincount(inv, weights=xy[:, 0])
        sy = np.bincount(inv, weights=xy[:, 1])
        return np.stack([sx / cnt, sy / cnt], axis=1)
    cnt = np.bincount(key, minlength=n)
    occ = np.flatnonzero(cnt)  # ascending keys: the order np.unique gives
    sx = np.bincount(key, weights=xy[:, 0], minlength=n)[occ]
    sy = np.bincount(key, weights=xy[:, 1], minlength=n)[occ]
    c = cnt[occ]
    return np.stack([sx / c, sy / c], axis=1)


# ---------------------------------------------------------------------------------------
# The search
# ---------------------------------------------------------------------------------------


def _top_sites(ev: CandidateEvaluation, class_index: int, cfg: SiteSearchConfig) -> list[LandingSite]:
    ok = np.flatnonzero(ev.reason == PASSED)
    ok = ok[np.argsort(-ev.score[ok], kind="stable")]
    chosen: list[int] = []
    xy = ev.centre_xyz[:, :2]
    for i in ok:  # greedy non-maximum suppression; stops after top_k picks
        if chosen and np.min(np.hypot(*(xy[chosen] - xy[i]).T)) < cfg.separation_m:
            continue
        chosen.append(int(i))
        if len(chosen) >= cfg.top_k:
            break
    return _sites_at(ev, chosen, class_index)


def _target_centres(xy: np.ndarray, radius_m: float, spacing_m: float) -> np.ndarray:
    """The target itself first, then a square lattice of `spacing_m` inside `radius_m`."""
    n = int(radius_m // spacing_m)
    g = np.arange(-n, n + 1) * spacing_m
    off = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)
    d = np.hypot(off[:, 0], off[:, 1])
    off = off[(d <= radius_m) & (d > 0)]
    off = off[np.argsort(np.hypot(off[:, 0], off[:, 1]), kind="stable")]
    return np.vstack([xy[None, :], xy[None, :] + off])


def relaxed_for_target(cfg: SiteSearchConfig, factor: float) -> SiteSearchConfig:
    """The thresholds a site already chosen is re-tested against: the noise-driven ones
    (roughness, bumps, slope, plane inlier band and ratio, tipping torque, rough-area share)
    widened by `factor` (hysteresis, so a site that passed does not flicker out as more noisy
    points arrive), the edge distance less the margin, and another landable class no longer
    ends the region (the labels of close views flip between landable classes: the shipped model
    calls a paved quay sand from 4-9 m, which cut the chosen site's region and aborted eight
    descents in a row; water, buildings, obstacles and unobserved ground still end it, and the
    geometry is re-tested as before); obstacle clearance and point density are kept as they are."""
    if factor == 1.0:
        return cfg
    return dataclasses.replace(
        cfg, max_sigma_z_m=cfg.max_sigma_z_m * factor, bump_height_m=cfg.bump_height_m * factor,
        ransac_inlier_m=cfg.ransac_inlier_m * factor,
        max_slope_deg=cfg.max_slope_deg * factor, min_inlier_ratio=cfg.min_inlier_ratio / factor,
        max_torque_nm=cfg.torque_limit_nm * factor,
        rough_area_max_fraction=min(cfg.rough_area_max_fraction * factor, 0.99),
        # the edge: a chosen site may use its margin (never closer than the footprint itself);
        # region edges come from projected labels and move by a cell or two as the map fills
        min_edge_distance_m=max(cfg.footprint_radius_m, cfg.edge_distance_limit_m - cfg.margin_m),
        other_landable_is_edge=False)


def _evaluate_target(clean: _Clean, grids: _MapGrids | None, target_xy: np.ndarray, class_index: int,
                     radius_m: float, cfg: SiteSearchConfig) -> tuple[LandingSite | None, str | None]:
    centres = _target_centres(target_xy, radius_m, cfg.candidate_spacing_m)
    ev = _evaluate_class(clean, grids, class_index, centres, cfg, np.random.default_rng(cfg.seed))
    r = int(ev.reason[0]) if ev.reason.size else 0
    own = None if r == PASSED else (REASONS[r] if 0 <= r < len(REASONS) else "too_few_points")
    ok = np.flatnonzero(ev.reason == PASSED)
    if ok.size:  # centres are ordered by distance: the first passing one is the nearest
        return _sites_at(ev, [int(ok[0])], class_index)[0], own
    return None, own


def _sites_at(ev: CandidateEvaluation, chosen: list[int], class_index: int) -> list[LandingSite]:
    return [
        LandingSite(
            position_m=tuple(float(v) for v in ev.centre_xyz[i]),
            class_index=class_index,
            class_name=CLASS_NAMES[class_index],
            score=float(ev.score[i]),
            sigma_z_m=float(ev.sigma_z_m[i]),
            alpha_rad=float(ev.alpha_rad[i]),
            torque_nm=float(ev.torque_nm[i]),
            yaw_rad=float(ev.yaw_rad[i]),
            n_points=int(ev.n_points[i]),
            edge_distance_m=float(ev.edge_distance_m[i]),
            inlier_ratio=float(ev.inlier_ratio[i]),
        )
        for i in chosen
    ]


def search_sites(
    points_map: np.ndarray,
    labels: np.ndarray,
    confidences: np.ndarray | None = None,
    config: SiteSearchConfig | None = None,
    target: tuple[np.ndarray, int] | None = None,
    target_radius_m: float = 1.0,
    target_relax: float = 1.0,
) -> SiteSearchResult:
    """Find the best landing sites, searching terrain classes in LANDING_PRIORITY order.

    points_map: (N,3) float, metres, map frame (z up). Non-finite rows are dropped and counted.
    labels: (N,) int class index per point, -1 unlabelled; or (N, NUM_CLASSES) float label
        probabilities (argmax is the label, max the confidence).
    confidences: (N,) float in [0, 1], optional; points below config.min_label_confidence
        count as unlabelled.
    target: (xy or xyz, class index) of a site already chosen (the one being landed on), or
        None. It is re-tested whatever its rank or class priority: `result.target` is the
        passing candidate of that class nearest to it within `target_radius_m` (the target
        itself when it passes), else None; `result.target_reason` is the target's own failed
        test (None when it passes itself), also when a neighbour stands in for it.
    target_relax: >= 1, the hysteresis of that re-test (see `relaxed_for_target`).
    Returns a SiteSearchResult: the sites of the first class in priority order that has
    any, or no site with `no_site` saying why.
    """
    cfg = config or SiteSearchConfig()
    clean = _clean(points_map, labels, confidences, cfg)
    res = _search(clean, cfg)
    if target is not None:
        txy = np.asarray(target[0], dtype=np.float64).reshape(-1)[:2]
        tcls = int(target[1])
        if txy.shape != (2,) or not np.all(np.isfinite(txy)) or not 0 <= tcls < NUM_CLASSES:
            raise ValueError(f"target: need a finite (x, y) and a class index, got {target!r}")
        if res.grids is None or not (clean.labels == tcls).any():
            res.target_reason = "too_few_points"
        else:
            if not target_relax >= 1.0:
                raise ValueError(f"target_relax: need >= 1, got {target_relax}")
            res.target, res.target_reason = _evaluate_target(clean, res.grids, txy, tcls, target_radius_m,
                                                             relaxed_for_target(cfg, target_relax))
    res.grids = None
    return res


def _search(clean: _Clean, cfg: SiteSearchConfig) -> SiteSearchResult:
    zero = {name: 0 for name in REASONS}
    res = SiteSearchResult(
        sites=[],
        rejected=dict(zero),
        n_points=int(clean.points.shape[0]),
        n_dropped_nonfinite=clean.n_dropped_nonfinite,
        n_bad_labels=clean.n_bad_labels,
    )
    if clean.points.shape[0] == 0:
        res.no_site = NO_SITE_NO_FINITE if clean.n_dropped_nonfinite else NO_SITE_EMPTY
        return res
    if not (clean.labels >= 0).any():
        res.no_site = NO_SITE_UNLABELLED
        return res
    present = np.bincount(clean.labels[clean.labels >= 0], minlength=NUM_CLASSES)
    classes = [c for c in LANDING_PRIORITY if present[c] > 0]
    if not classes:
        res.no_site = NO_SITE_NO_LANDABLE
        return res
    res.grids = grids = _MapGrids.build(clean, cfg)
    rng = np.random.default_rng(cfg.seed)
    for c in classes:
        ev = _evaluate_class(clean, grids, c, None, cfg, rng)
        counts = ev.counts()
        res.classes_searched.append(c)
        res.rejected_per_class[c] = counts
        res.n_candidates += int(ev.reason.shape[0])
        for k, v in counts.items():
            res.rejected[k] += v
        sites = _top_sites(ev, c, cfg)
        if sites:
            res.sites = sites
            res.class_index = c
            log.debug("class %s: %d candidates, %d sites, rejected %s", CLASS_NAMES[c], ev.reason.size, len(sites), counts)
            return res
        log.debug("class %s: no site (rejected %s); trying the next class", CLASS_NAMES[c], counts)
    res.no_site = NO_SITE_ALL_REJECTED
    return res
