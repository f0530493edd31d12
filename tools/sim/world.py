"""The simulated world: a classed terrain heightfield, object meshes, walkers and ground truth.

`SimWorld.from_scenario(scenario)` builds, deterministically from the scenario and its seed:
- a terrain heightfield grid (`resolution_m`, default 0.25 m) triangulated two triangles per
  cell, each cell carrying one of the 11 classes (shared_schema.classes);
- separate object meshes (trees = trunk + crown, bushes, buildings, cars, people, small
  obstacles, rocks) with a class, a material and an instance id per triangle;
- walkers: people whose pose is a function of time (ray-cast analytically, not in the BVH);
- an Open3D `RaycastingScene` over terrain + objects, behind `SimWorld.cast`;
- ground truth: `height_at`, `class_at`, `is_safe_landing`, `evaluate_sites`, `safe_map`.

Frames: everything is in `map` (x east, y north, z up, metres). Time: integer ns.
Grid convention: `heights[iy, ix]` is the vertex at x = x0 + ix*res, y = y0 + iy*res;
`classes[iy, ix]` is the cell [x0 + ix*res, x0 + (ix+1)*res) x [y0 + iy*res, ...); the class
raster `classes_fine` is label_supersample (default 4) times finer, for straight class edges.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any

import cv2
import numpy as np
import open3d as o3d
from scipy import ndimage

from shared_schema.classes import (
    BUILDING,
    CLASS_INDEX,
    CLASS_NAMES,
    LANDABLE,
    OBSTACLE,
    PERSON,
    VEGETATION,
    VEHICLE,
    VOID,
    WATER,
)

from .scenario import (
    AreaFeature,
    BuildingFeature,
    BushFeature,
    CarFeature,
    HillFeature,
    ObstacleFeature,
    PadFeature,
    PersonFeature,
    RampFeature,
    RoadFeature,
    RoughFeature,
    ScatterFeature,
    Scenario,
    TreeFeature,
    WalkerFeature,
    WaterFeature,
    stream_rng,
)

logger = logging.getLogger(__name__)


class WorldError(ValueError):
    """Bad input to a world query (wrong shapes, NaN) or a world that cannot be built."""


class Material(IntEnum):
    """Surface material per triangle; the camera's textures are chosen by it (and the class)."""

    TERRAIN = 0
    TRUNK = 1
    LEAVES = 2
    NEEDLES = 3
    BUSH = 4
    ROOF = 5
    WALL = 6
    CAR_BODY = 7
    CAR_GLASS = 8
    CLOTH = 9
    SKIN = 10
    CRATE = 11
    CONE = 12
    ROCK = 13
    METAL = 14


class Geometry(IntEnum):
    """What a ray hit."""

    MISS = 0
    TERRAIN = 1
    OBJECT = 2
    WALKER = 3


class Reason(IntEnum):
    """Why a landing site is not safe (OK when it is)."""

    OK = 0
    OUT_OF_BOUNDS = 1
    OUTSIDE_SEARCH = 2
    OBSTRUCTED = 3
    NOT_LANDABLE = 4
    SLOPE = 5
    ROUGH = 6


# --------------------------------------------------------------------------------------------
# Small geometry helpers (shared by the sensors)
# --------------------------------------------------------------------------------------------
def rpy_to_matrix(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """R = Rz(yaw) @ Ry(pitch) @ Rx(roll), (3,3) float64."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def make_pose(xyz_m: Any = (0.0, 0.0, 0.0), rpy_rad: Any = (0.0, 0.0, 0.0)) -> np.ndarray:
    """A (4,4) float64 homogeneous transform from a translation and roll-pitch-yaw (rad)."""
    T = np.eye(4)
    T[:3, :3] = rpy_to_matrix(*[float(v) for v in rpy_rad])
    T[:3, 3] = np.asarray(xyz_m, dtype=np.float64)
    return T


def rotate(v: np.ndarray, R: np.ndarray) -> np.ndarray:
    """(N,3) float32 rows of v rotated by R (3,3): v @ R.T, by cv2.transform (0.03 ms for a
    camera's 100k rays where numpy's broadcast took 1.6 ms and BLAS is thread-hungry for this
    shape on a shared machine)."""
    v = np.ascontiguousarray(v, dtype=np.float32).reshape(-1, 3)
    if len(v) == 0:
        return v.copy()
    return cv2.transform(v.reshape(-1, 1, 3), np.asarray(R, dtype=np.float32)).reshape(-1, 3)


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def periodic_noise(n: int, rng: np.random.Generator, cutoff: float, beta: float = 0.0) -> np.ndarray:
    """A periodic (n, n) float32 noise field, zero mean, unit std, from filtered white noise.

    cutoff: Gaussian low-pass cutoff in cycles per sample (0.5 = no low-pass); beta: 1/f^beta tilt.
    """
    white = rng.standard_normal((n, n))
    f = np.fft.fftfreq(n)
    fr = np.hypot(f[:, None], f[None, :])
    filt = np.exp(-0.5 * (fr / cutoff) ** 2)
    if beta:
        filt = filt / np.maximum(fr, 1.0 / n) ** beta
    filt[0, 0] = 0.0
    out = np.fft.ifft2(np.fft.fft2(white) * filt).real
    out -= out.mean()
    out /= out.std() + 1e-12
    return out.astype(np.float32)


# --------------------------------------------------------------------------------------------
# Meshes of objects (each part convex, triangles wound outward, per-face or smooth vertices)
# --------------------------------------------------------------------------------------------
@dataclass
class _Part:
    verts: np.ndarray  # (V,3) float64, map frame
    tris: np.ndarray  # (T,3) int64
    material: int


def _orient_outward(verts: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Flip triangles of a convex part so that their normals point away from its centre."""
    c = verts.mean(axis=0)
    p = verts[tris]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    flip = np.einsum("ij,ij->i", n, p.mean(axis=1) - c) < 0
    tris = tris.copy()
    tris[flip] = tris[flip][:, [0, 2, 1]]
    return tris


def _box_part(cx: float, cy: float, z0: float, sx: float, sy: float, sz: float, yaw: float, material: int,
              bottom: bool = False) -> _Part:
    """An upright box, per-face vertices (flat shading); z0 = bottom."""
    hx, hy = sx / 2, sy / 2
    corners = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    c, s = math.cos(yaw), math.sin(yaw)
    xy = corners @ np.array([[c, s], [-s, c]]) + [cx, cy]
    lo = np.column_stack([xy, np.full(4, z0)])
    hi = np.column_stack([xy, np.full(4, z0 + sz)])
    faces = [hi[[0, 1, 2, 3]]] + [np.array([lo[i], lo[(i + 1) % 4], hi[(i + 1) % 4], hi[i]]) for i in range(4)]
    if bottom:
        faces.append(lo[[0, 3, 2, 1]])
    verts = np.concatenate(faces)
    tris = np.concatenate([[[4 * k, 4 * k + 1, 4 * k + 2], [4 * k, 4 * k + 2, 4 * k + 3]] for k in range(len(faces))])
    return _Part(verts, _orient_outward(verts, tris), material)


def _ring(cx: float, cy: float, r: float, z: float, n: int, phase: float = 0.0) -> np.ndarray:
    a = phase + np.arange(n) * 2 * math.pi / n
    return np.column_stack([cx + r * np.cos(a), cy + r * np.sin(a), np.full(n, z)])


def _cylinder_part(cx: float, cy: float, z0: float, r: float, h: float, material: int, n: int = 8,
                   r_top: float | None = None) -> _Part:
    """A vertical cylinder (or frustum / cone with r_top=0): smooth sides, flat top cap."""
    r_top = r if r_top is None else r_top
    lo = _ring(cx, cy, r, z0, n)
    if r_top <= 1e-6:
        apex = np.array([[cx, cy, z0 + h]])
        verts = np.concatenate([lo, apex])
        tris = np.array([[i, (i + 1) % n, n] for i in range(n)])
        return _Part(verts, _orient_outward(verts, tris), material)
    hi = _ring(cx, cy, r_top, z0 + h, n)
    cap = np.concatenate([_ring(cx, cy, r_top, z0 + h, n), [[cx, cy, z0 + h]]])
    verts = np.concatenate([lo, hi, cap])
    side = []
    for i in range(n):
        j = (i + 1) % n
        side += [[i, j, n + j], [i, n + j, n + i]]
    top = [[2 * n + i, 2 * n + (i + 1) % n, 3 * n] for i in range(n)]
    tris = np.array(side + top)
    return _Part(verts, _orient_outward(verts, tris), material)


def _ellipsoid_part(cx: float, cy: float, cz: float, rx: float, ry: float, rz: float, material: int,
                    rng: np.random.Generator | None = None, jitter: float = 0.0, n_lat: int = 5, n_lon: int = 9) -> _Part:
    """A UV ellipsoid with smooth shared vertices, optionally with radial jitter (crowns, rocks)."""
    lat = np.linspace(-math.pi / 2, math.pi / 2, n_lat + 2)[1:-1]
    lon = np.arange(n_lon) * 2 * math.pi / n_lon
    la, lo = np.meshgrid(lat, lon, indexing="ij")
    dirs = np.column_stack([(np.cos(la) * np.cos(lo)).ravel(), (np.cos(la) * np.sin(lo)).ravel(), np.sin(la).ravel()])
    dirs = np.concatenate([[[0, 0, -1.0]], dirs, [[0, 0, 1.0]]])
    scale = np.ones(len(dirs))
    if rng is not None and jitter > 0:
        scale = 1.0 + jitter * rng.uniform(-1, 1, len(dirs))
    verts = dirs * scale[:, None] * [rx, ry, rz] + [cx, cy, cz]
    tris = []
    idx = lambda i, j: 1 + i * n_lon + (j % n_lon)  # noqa: E731
    for j in range(n_lon):
        tris.append([0, idx(0, j + 1), idx(0, j)])
        tris.append([len(dirs) - 1, idx(n_lat - 1, j), idx(n_lat - 1, j + 1)])
        for i in range(n_lat - 1):
            tris += [[idx(i, j), idx(i, j + 1), idx(i + 1, j + 1)], [idx(i, j), idx(i + 1, j + 1), idx(i + 1, j)]]
    tris = np.array(tris)
    return _Part(verts, _orient_outward(verts, tris), material)


def _gable_part(cx: float, cy: float, z0: float, sx: float, sy: float, h: float, yaw: float, material: int) -> _Part:
    """A gable roof prism over an sx x sy footprint, ridge along local x."""
    c, s = math.cos(yaw), math.sin(yaw)
    R = np.array([[c, -s], [s, c]])
    hx, hy = sx / 2, sy / 2
    local = np.array([[-hx, -hy, 0], [hx, -hy, 0], [hx, hy, 0], [-hx, hy, 0], [-hx, 0, h], [hx, 0, h]])
    xy = local[:, :2] @ R.T + [cx, cy]
    v = np.column_stack([xy, z0 + local[:, 2]])
    faces = [v[[0, 1, 5, 4]], v[[2, 3, 4, 5]]]  # two slopes (quads)
    ends = [v[[0, 4, 3]], v[[1, 2, 5]]]
    verts = np.concatenate(faces + ends)
    tris = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7], [8, 9, 10], [11, 12, 13]])
    return _Part(verts, _orient_outward(verts, tris), material)


@dataclass
class WorldObject:
    """One static object: its class, kind, place and 2-D footprint (convex hull of its mesh)."""

    object_id: int
    kind: str
    class_id: int
    center_xy: tuple[float, float]
    base_z: float
    top_z: float
    footprint_xy: np.ndarray  # (P,2) float64 convex polygon, map frame


@dataclass
class Walker:
    """A person walking a polyline at constant speed; an upright box of width x depth x height."""

    walker_id: int
    path_xy: np.ndarray  # (P,2) float64 map frame
    speed_mps: float
    height_m: float
    mode: str
    start_s: float
    width_m: float = 0.5
    depth_m: float = 0.3
    _cum: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        seg = np.linalg.norm(np.diff(self.path_xy, axis=0), axis=1)
        self._cum = np.concatenate([[0.0], np.cumsum(seg)])

    @property
    def footprint_radius_m(self) -> float:
        return 0.5 * math.hypot(self.width_m, self.depth_m)

    def pose_at(self, t_ns: Any) -> tuple[np.ndarray, np.ndarray]:
        """(xy (...,2), yaw_rad (...)) at times t_ns (scalar or array of int ns)."""
        t_s = np.asarray(t_ns, dtype=np.float64) * 1e-9 - self.start_s
        total = self._cum[-1]
        if total <= 0:
            return np.broadcast_to(self.path_xy[0], t_s.shape + (2,)).copy(), np.zeros(t_s.shape)
        s = np.maximum(t_s, 0.0) * self.speed_mps
        forward = np.ones(t_s.shape, dtype=bool)
        if self.mode == "once":  # walk the path once, then stand at its end
            path, cum = self.path_xy, self._cum
            s = np.minimum(s, total)
        elif self.mode == "loop":
            closing = float(np.linalg.norm(self.path_xy[-1] - self.path_xy[0]))
            path = np.concatenate([self.path_xy, self.path_xy[:1]])
            cum = np.concatenate([self._cum, [total + closing]])
            s = np.mod(s, cum[-1])
        else:
            path, cum = self.path_xy, self._cum
            s = np.mod(s, 2 * total)
            forward = s <= total
            s = np.where(forward, s, 2 * total - s)
        k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(cum) - 2)
        seg_len = np.maximum(cum[k + 1] - cum[k], 1e-9)
        f = ((s - cum[k]) / seg_len)[..., None]
        xy = path[k] * (1 - f) + path[k + 1] * f
        d = path[k + 1] - path[k]
        yaw = np.arctan2(d[..., 1], d[..., 0]) + np.where(forward, 0.0, math.pi)
        return xy, yaw


@dataclass
class RayHits:
    """First hits of a batch of rays (N rays). Misses have t_m = inf and class VOID."""

    t_m: np.ndarray  # (N,) float32 distance along the unit ray, metres; inf on miss
    class_id: np.ndarray  # (N,) uint8 class index (shared_schema.classes)
    normal: np.ndarray  # (N,3) float32 unit surface normal (map frame) facing the ray; 0 on miss
    geometry: np.ndarray  # (N,) uint8 Geometry code
    material: np.ndarray  # (N,) uint8 Material code
    instance: np.ndarray  # (N,) int32 terrain feature id / object id / walker id; -1 on miss

    @property
    def hit(self) -> np.ndarray:
        return self.geometry != Geometry.MISS

    def __iter__(self):
        """`t_m, class_id, normal = world.cast(origins, dirs)`."""
        return iter((self.t_m, self.class_id, self.normal))


@dataclass
class SiteCheck:
    """Ground-truth evaluation of N candidate landing sites (see `SimWorld.evaluate_sites`)."""

    safe: np.ndarray  # (N,) bool
    reason: np.ndarray  # (N,) uint8 Reason code (first failed test in order of the enum)
    slope_deg: np.ndarray  # (N,) float64 slope of the best plane; nan where not evaluated
    roughness_m: np.ndarray  # (N,) float64 max |height - plane|; nan where not evaluated
    bad_class: np.ndarray  # (N,) uint8 the blocking object's class or the non-landable class


@dataclass
class SafeMap:
    """A boolean grid of safe landing sites; cell (iy, ix) has its centre at
    (x0 + (ix + 0.5) * resolution_m, y0 + (iy + 0.5) * resolution_m) in map."""

    safe: np.ndarray  # (ny, nx) bool
    reason: np.ndarray  # (ny, nx) uint8 Reason code
    x0: float
    y0: float
    resolution_m: float
    footprint_radius_m: float

    def centers(self) -> tuple[np.ndarray, np.ndarray]:
        """(x (nx,), y (ny,)) map coordinates of the cell centres."""
        ny, nx = self.safe.shape
        return self.x0 + (np.arange(nx) + 0.5) * self.resolution_m, self.y0 + (np.arange(ny) + 0.5) * self.resolution_m

    def areas(self, min_area_m2: float = 0.0) -> list[tuple[float, float, float]]:
        """Connected safe areas as (x_m, y_m, area_m2), largest first; the point given is the
        most interior cell of each area (farthest from unsafe cells), so it lies inside it."""
        lab, n = ndimage.label(self.safe)
        if n == 0:
            return []
        dist = ndimage.distance_transform_edt(np.pad(self.safe, 1))[1:-1, 1:-1]
        counts = np.bincount(lab.ravel(), minlength=n + 1)
        idx = ndimage.maximum_position(dist, lab, index=np.arange(1, n + 1))
        xs, ys = self.centers()
        out = []
        for k, (iy, ix) in enumerate(idx, start=1):
            area = counts[k] * self.resolution_m**2
            if area >= min_area_m2:
                out.append((float(xs[ix]), float(ys[iy]), float(area)))
        out.sort(key=lambda a: -a[2])
        return out

    def largest_area_center(self) -> tuple[float, float, float] | None:
        """(x_m, y_m, area_m2) of the largest connected safe area, or None if nothing is safe."""
        a = self.areas()
        return a[0] if a else None

    def is_safe(self, x_m: Any, y_m: Any) -> np.ndarray:
        """Lookup of the grid at map points (nearest cell); outside the grid -> False."""
        x, y = np.asarray(x_m, dtype=np.float64), np.asarray(y_m, dtype=np.float64)
        ix = np.floor((x - self.x0) / self.resolution_m).astype(np.int64)
        iy = np.floor((y - self.y0) / self.resolution_m).astype(np.int64)
        ny, nx = self.safe.shape
        ok = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
        out = np.zeros(np.broadcast(x, y).shape, dtype=bool)
        out[ok] = self.safe[iy[ok], ix[ok]]
        return out


# --------------------------------------------------------------------------------------------
# Terrain construction
# --------------------------------------------------------------------------------------------
class _Grid:
    def __init__(self, x0: float, y0: float, res: float, n: int) -> None:
        self.x0, self.y0, self.res, self.n = x0, y0, res, n

    def window(self, xmin: float, xmax: float, ymin: float, ymax: float) -> tuple[slice, slice] | None:
        """Cell slices (rows, cols) covering the box, clipped; None if empty."""
        c0 = max(int(math.floor((xmin - self.x0) / self.res)), 0)
        c1 = min(int(math.ceil((xmax - self.x0) / self.res)), self.n)
        r0 = max(int(math.floor((ymin - self.y0) / self.res)), 0)
        r1 = min(int(math.ceil((ymax - self.y0) / self.res)), self.n)
        if c1 <= c0 or r1 <= r0:
            return None
        return slice(r0, r1), slice(c0, c1)

    def cell_xy(self, win: tuple[slice, slice]) -> tuple[np.ndarray, np.ndarray]:
        ys = self.y0 + (np.arange(win[0].start, win[0].stop) + 0.5) * self.res
        xs = self.x0 + (np.arange(win[1].start, win[1].stop) + 0.5) * self.res
        return np.meshgrid(xs, ys)

    def vert_xy(self, win: tuple[slice, slice]) -> tuple[np.ndarray, np.ndarray]:
        ys = self.y0 + np.arange(win[0].start, win[0].stop + 1) * self.res
        xs = self.x0 + np.arange(win[1].start, win[1].stop + 1) * self.res
        return np.meshgrid(xs, ys)


def _shape_bbox(f: Any) -> tuple[float, float, float, float]:
    if getattr(f, "polygon_m", None) is not None:
        p = np.asarray(f.polygon_m)
        return p[:, 0].min(), p[:, 0].max(), p[:, 1].min(), p[:, 1].max()
    cx, cy = f.center_m
    r = f.radius_m if getattr(f, "radius_m", None) is not None else 0.5 * math.hypot(*f.size_m)
    return cx - r, cx + r, cy - r, cy + r


def _local_uv(f: Any, X: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    cx, cy = f.center_m
    c, s = math.cos(math.radians(f.yaw_deg)), math.sin(math.radians(f.yaw_deg))
    dx, dy = X - cx, Y - cy
    return c * dx + s * dy, -s * dx + c * dy


def _points_in_polygon(X: np.ndarray, Y: np.ndarray, poly: np.ndarray) -> np.ndarray:
    inside = np.zeros(X.shape, dtype=bool)
    n = len(poly)
    for i in range(n):
        (x1, y1), (x2, y2) = poly[i], poly[(i + 1) % n]
        cond = (y1 > Y) != (y2 > Y)
        with np.errstate(divide="ignore", invalid="ignore"):
            xint = x1 + (Y - y1) * (x2 - x1) / (y2 - y1)
        inside ^= cond & (X < xint)
    return inside


def _shape_mask(f: Any, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    if getattr(f, "polygon_m", None) is not None:
        return _points_in_polygon(X, Y, np.asarray(f.polygon_m, dtype=np.float64))
    if getattr(f, "radius_m", None) is not None:
        return np.hypot(X - f.center_m[0], Y - f.center_m[1]) <= f.radius_m
    u, v = _local_uv(f, X, Y)
    return (np.abs(u) <= f.size_m[0] / 2) & (np.abs(v) <= f.size_m[1] / 2)


def _dist_to_polyline(X: np.ndarray, Y: np.ndarray, pts: np.ndarray) -> np.ndarray:
    d = np.full(X.shape, np.inf)
    for (x1, y1), (x2, y2) in zip(pts[:-1], pts[1:], strict=True):
        vx, vy = x2 - x1, y2 - y1
        L2 = max(vx * vx + vy * vy, 1e-12)
        t = np.clip(((X - x1) * vx + (Y - y1) * vy) / L2, 0.0, 1.0)
        d = np.minimum(d, np.hypot(X - (x1 + t * vx), Y - (y1 + t * vy)))
    return d


def _cells_to_verts(m: np.ndarray) -> np.ndarray:
    vm = np.zeros((m.shape[0] + 1, m.shape[1] + 1), dtype=bool)
    vm[:-1, :-1] |= m
    vm[1:, :-1] |= m
    vm[:-1, 1:] |= m
    vm[1:, 1:] |= m
    return vm


def _blend(H: np.ndarray, T: np.ndarray, vm: np.ndarray, blend_m: float, res: float) -> None:
    """H <- T on the vertex mask, feathered into H over blend_m outside it (in place)."""
    if blend_m > 0:
        d = ndimage.distance_transform_edt(~vm) * res
        w = _smoothstep(1.0 - d / blend_m)
    else:
        w = vm.astype(np.float64)
    H[...] = w * T + (1.0 - w) * H


class _TerrainBuilder:
    def __init__(self, scn: Scenario) -> None:
        wc = scn.world
        self.scn = scn
        n = int(round(wc.size_m / wc.resolution_m))
        if n < 8:
            raise WorldError(f"world.size_m / world.resolution_m gives only {n} cells")
        self.res = wc.size_m / n
        self.grid = _Grid(wc.center_m[0] - wc.size_m / 2, wc.center_m[1] - wc.size_m / 2, self.res, n)
        self.rng = scn.rng("terrain")
        # base relief: low-passed noise at the given wavelength
        if wc.relief_m > 0:
            cutoff = self.res / wc.relief_wavelength_m
            self.H = periodic_noise(n + 1, self.rng, cutoff).astype(np.float64) * (wc.relief_m / 2.0)
        else:
            self.H = np.zeros((n + 1, n + 1))
        # classes live on a raster F times finer than the mesh (straighter class edges in labels)
        self.F = F = max(1, min(int(wc.label_supersample), 8000 // n))
        self.Cf = np.full((n * F, n * F), CLASS_INDEX[wc.base_class], dtype=np.uint8)
        self.Vf = np.zeros((n * F, n * F), dtype=np.uint16)  # feature id (texture variant)
        if wc.patch_class and wc.patch_fraction > 0:
            patch = periodic_noise(n, self.rng, self.res / 12.0)
            thr = np.quantile(patch, 1.0 - wc.patch_fraction)
            if F > 1:
                patch = cv2.resize(patch, (n * F, n * F), interpolation=cv2.INTER_LINEAR)
            self.Cf[patch >= thr] = CLASS_INDEX[wc.patch_class]
            self.Vf[patch >= thr] = 1

    # -- helpers -------------------------------------------------------------------------
    def _win(self, bbox: tuple[float, float, float, float], margin: float) -> tuple[slice, slice] | None:
        xmin, xmax, ymin, ymax = bbox
        return self.grid.window(xmin - margin, xmax + margin, ymin - margin, ymax + margin)

    @staticmethod
    def _vwin(win: tuple[slice, slice]) -> tuple[slice, slice]:
        return slice(win[0].start, win[0].stop + 1), slice(win[1].start, win[1].stop + 1)

    def _paint(self, win: tuple[slice, slice], m: np.ndarray, cls: str | int, fid: int, inside: Any) -> None:
        """Paint a class over the cells of mask m (window win); cells on the mask's edge are
        painted per fine subcell with inside(x, y) -> bool evaluated at subcell centres."""
        c = CLASS_INDEX[cls] if isinstance(cls, str) else int(cls)
        F = self.F
        fwin = (slice(win[0].start * F, win[0].stop * F), slice(win[1].start * F, win[1].stop * F))
        if F == 1:
            self.Cf[fwin][m] = c
            self.Vf[fwin][m] = fid
            return
        band = ndimage.binary_dilation(m) & ~ndimage.binary_erosion(m, border_value=1)
        full = np.repeat(np.repeat(m & ~band, F, axis=0), F, axis=1)
        bi, bj = np.nonzero(band)
        if len(bi):
            si, sj = np.meshgrid(np.arange(F), np.arange(F), indexing="ij")
            fi = (bi[:, None] * F + si.ravel()[None, :]).ravel()
            fj = (bj[:, None] * F + sj.ravel()[None, :]).ravel()
            fres = self.res / F
            x = self.grid.x0 + (win[1].start * F + fj + 0.5) * fres
            y = self.grid.y0 + (win[0].start * F + fi + 0.5) * fres
            ins = np.asarray(inside(x, y), dtype=bool)
            full[fi[ins], fj[ins]] = True
        self.Cf[fwin][full] = c
        self.Vf[fwin][full] = fid

    def coarse(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(classes (n,n) uint8 at each cell's centre, variants (n,n) uint16, bad (n,n) uint8: the
        highest non-landable class of any subcell, 0 if all are landable)."""
        n, F = self.grid.n, self.F
        lut = np.arange(256, dtype=np.uint8)
        lut[list(LANDABLE)] = 0
        nonland = lut[self.Cf]
        if F == 1:
            return self.Cf, self.Vf, nonland
        classes = self.Cf[F // 2::F, F // 2::F].copy()
        bad = nonland.reshape(n, F, n, F).max(axis=(1, 3))
        variants = self.Vf[F // 2::F, F // 2::F].copy()
        return classes, variants, bad

    # -- features ------------------------------------------------------------------------
    def apply(self, f: Any, fid: int) -> None:
        res = self.res
        if isinstance(f, RoadFeature):
            pts = np.asarray(f.points_m, dtype=np.float64)
            bbox = (pts[:, 0].min(), pts[:, 0].max(), pts[:, 1].min(), pts[:, 1].max())
            margin = f.width_m / 2 + f.blend_m + 12.0
            win = self._win(bbox, margin)
            if win is None:
                return
            X, Y = self.grid.cell_xy(win)
            m = _dist_to_polyline(X, Y, pts) <= f.width_m / 2
            if not m.any():
                return
            vwin = self._vwin(win)
            Hw = self.H[vwin]
            T = ndimage.gaussian_filter(Hw, sigma=4.0 / res, mode="nearest")
            _blend(Hw, T, _cells_to_verts(m), f.blend_m, res)
            self._paint(win, m, f.cls, fid, lambda x, y: _dist_to_polyline(x, y, pts) <= f.width_m / 2)
            return
        if isinstance(f, RampFeature):
            L, W = f.size_m
            bbox = (f.center_m[0] - math.hypot(L, W) / 2, f.center_m[0] + math.hypot(L, W) / 2,
                    f.center_m[1] - math.hypot(L, W) / 2, f.center_m[1] + math.hypot(L, W) / 2)
            win = self._win(bbox, f.blend_m + 2 * res)
            if win is None:
                return
            X, Y = self.grid.cell_xy(win)
            u, v = _local_uv(f, X, Y)
            m = (np.abs(u) <= L / 2) & (np.abs(v) <= W / 2)
            if not m.any():
                return
            vwin = self._vwin(win)
            Hw = self.H[vwin]
            VX, VY = self.grid.vert_xy(win)
            vu, vv = _local_uv(f, VX, VY)
            near = np.hypot(vu, vv) <= max(1.0, 2 * res)
            hc = float(Hw[near].mean()) if near.any() else float(Hw.mean())
            T = hc + math.tan(math.radians(f.slope_deg)) * vu
            _blend(Hw, T, _cells_to_verts(m), f.blend_m, res)

            def inside(x: np.ndarray, y: np.ndarray) -> np.ndarray:
                uu, ww = _local_uv(f, x, y)
                return (np.abs(uu) <= L / 2) & (np.abs(ww) <= W / 2)

            self._paint(win, m, f.cls, fid, inside)
            return
        if isinstance(f, HillFeature):
            r = f.radius_m
            win = self._win((f.center_m[0] - r, f.center_m[0] + r, f.center_m[1] - r, f.center_m[1] + r), 0.0)
            if win is None:
                return
            VX, VY = self.grid.vert_xy(win)
            d = np.hypot(VX - f.center_m[0], VY - f.center_m[1])
            bump = f.height_m * 0.5 * (1 + np.cos(np.pi * np.clip(d / r, 0, 1)))
            self.H[self._vwin(win)] += bump
            if f.cls is not None:
                X, Y = self.grid.cell_xy(win)
                self._paint(win, np.hypot(X - f.center_m[0], Y - f.center_m[1]) <= 0.8 * r, f.cls, fid,
                            lambda x, y: np.hypot(x - f.center_m[0], y - f.center_m[1]) <= 0.8 * r)
            return
        if isinstance(f, (PadFeature, AreaFeature, WaterFeature, RoughFeature)):
            blend = f.blend_m
            win = self._win(_shape_bbox(f), blend + 2 * res)
            if win is None:
                return
            X, Y = self.grid.cell_xy(win)
            m = _shape_mask(f, X, Y)
            if not m.any():
                logger.warning("feature %d (%s) covers no terrain cell; skipped", fid, f.type)
                return
            vwin = self._vwin(win)
            Hw = self.H[vwin]
            vm = _cells_to_verts(m)
            if isinstance(f, WaterFeature):
                _blend(Hw, np.full_like(Hw, Hw[vm].min() + f.level_offset_m), vm, blend, res)
                self._paint(win, m, WATER, fid, lambda x, y: _shape_mask(f, x, y))
                return
            flat = isinstance(f, PadFeature) or getattr(f, "flat", False)
            if flat:
                offset = getattr(f, "height_offset_m", 0.0)
                _blend(Hw, np.full_like(Hw, Hw[vm].mean() + offset), vm, blend, res)
            self._paint(win, m, f.cls, fid, lambda x, y: _shape_mask(f, x, y))
            if isinstance(f, RoughFeature):
                self._roughen(f, win, vwin, m, fid)
            return
        raise WorldError(f"not a terrain feature: {f.type}")

    def _roughen(self, f: RoughFeature, win: tuple[slice, slice], vwin: tuple[slice, slice], m: np.ndarray,
                 fid: int) -> None:
        rng = stream_rng(self.scn.seed, f"rough-{fid}")
        res = self.res
        VX, VY = self.grid.vert_xy(win)
        # vertices strictly inside the patch (all four neighbouring cells in it)
        inner = np.zeros_like(VX, dtype=bool)
        inner[1:-1, 1:-1] = m[:-1, :-1] & m[1:, :-1] & m[:-1, 1:] & m[1:, 1:]
        add = np.zeros_like(VX)
        cell_xy = np.column_stack([g[m] for g in self.grid.cell_xy(win)])
        area = m.sum() * res * res
        n_bumps = int(rng.poisson(f.bumps_per_m2 * area))
        if n_bumps and len(cell_xy):
            centres = cell_xy[rng.integers(len(cell_xy), size=n_bumps)] + rng.uniform(-res / 2, res / 2, (n_bumps, 2))
            heights = rng.uniform(*f.bump_height_m, n_bumps) * rng.choice([1.0, 1.0, 1.0, -0.6], n_bumps)
            radii = rng.uniform(*f.bump_radius_m, n_bumps)
            x0, y0 = VX[0, 0], VY[0, 0]
            for (bx, by), h, r in zip(centres, heights, radii, strict=True):
                c0, c1 = int((bx - r - x0) / res), int((bx + r - x0) / res) + 2
                r0, r1 = int((by - r - y0) / res), int((by + r - y0) / res) + 2
                c0, r0 = max(c0, 0), max(r0, 0)
                sub = (slice(r0, r1), slice(c0, c1))
                d = np.hypot(VX[sub] - bx, VY[sub] - by)
                # a sharp-ish dome whose peak keeps its height on the 0.25 m grid
                bump = h * np.clip(1.0 - (d / max(r, res)) ** 2, 0.0, 1.0) ** 0.5
                add[sub] = np.where(np.abs(bump) > np.abs(add[sub]), bump, add[sub])
        if f.kerbs and getattr(f, "size_m", None) is not None:
            u, _ = _local_uv(f, VX, VY)
            L = f.size_m[0]
            for uk in rng.uniform(-0.4 * L, 0.4 * L, f.kerbs):
                band = np.abs(u - uk) <= max(f.kerb_width_m / 2, res * 0.6)
                add = np.where(band, np.maximum(add, f.kerb_height_m), add)
        self.H[vwin] += add * inner


# --------------------------------------------------------------------------------------------
# The world
# --------------------------------------------------------------------------------------------
_OBJECT_CLASS = {
    "tree": VEGETATION, "conifer": VEGETATION, "bush": VEGETATION, "building": BUILDING, "car": VEHICLE,
    "person": PERSON, "obstacle": OBSTACLE, "rock": OBSTACLE,
}


class SimWorld:
    """A built world. Build with `SimWorld.from_scenario(scenario)`; see the module docstring.

    Attributes: scenario (the resolved, fixed Scenario), seed, x0/y0/resolution_m/n (grid),
    heights (n+1, n+1) float64 vertex heights; classes_fine / variants_fine (n*F, n*F) uint8 /
    uint16 class and terrain feature id on a raster F = label_supersample times finer than the
    mesh (what labels and class_at use); classes / variants (n, n) at each cell's centre;
    bad_cells (n, n) uint8 the highest non-landable class in any subcell (0 if none); occupancy (n, n) uint8 (class of an object above the cell,
    0 if none, one cell conservative), objects (list of WorldObject), walkers (list of Walker),
    scene (open3d RaycastingScene with geometry 0 = terrain, 1 = objects).
    """

    TERRAIN_GID = 0

    def __init__(self, scenario: Scenario) -> None:
        t0 = time.perf_counter()
        scn = scenario.resolved()
        self.scenario = scn
        self.seed = scn.seed
        self.limits = scn.landing
        tb = _TerrainBuilder(scn)
        features = list(scn.features)
        for fid, f in enumerate(features, start=2):
            if f.type in ("pad", "area", "road", "water", "ramp", "hill", "rough"):
                tb.apply(f, fid)
        self.x0, self.y0, self.resolution_m, self.n = tb.grid.x0, tb.grid.y0, tb.res, tb.grid.n
        self.size_m = self.n * self.resolution_m
        self.heights = tb.H
        self.label_supersample = tb.F
        self.label_resolution_m = self.resolution_m / tb.F
        self.classes_fine = tb.Cf  # (n*F, n*F) uint8 class raster (labels, class_at)
        self.variants_fine = tb.Vf  # (n*F, n*F) uint16 terrain feature id
        self.classes, self.variants, self.bad_cells = tb.coarse()
        t1 = time.perf_counter()

        # objects
        self.objects: list[WorldObject] = []
        self.walkers: list[Walker] = []
        self._ceiling: np.ndarray | None = None  # surface_ceiling, built on first use
        self._parts: list[tuple[_Part, int, int]] = []  # (part, class, object id)
        self._placed: list[tuple[float, float, float]] = []  # (x, y, radius) for spacing
        obj_rng = scn.rng("objects")
        for fid, f in enumerate(features, start=2):
            if isinstance(f, ScatterFeature):
                self._scatter(f, fid)
            elif isinstance(f, WalkerFeature):
                self.walkers.append(Walker(len(self.walkers), np.asarray(f.path_m, dtype=np.float64), f.speed_mps,
                                           f.height_m, f.mode, f.start_s))
            elif f.type not in ("pad", "area", "road", "water", "ramp", "hill", "rough"):
                self._add_object(f, obj_rng)
        self._build_scene()
        self.occupancy = self._rasterize_occupancy()
        self._shadow_cache: dict[tuple[float, float], np.ndarray] = {}
        logger.info(
            "world %r seed %d: %d m, %d terrain + %d object triangles, %d objects, %d walkers "
            "(terrain %.2f s, total %.2f s)",
            scn.name, scn.seed, self.size_m, 2 * self.n * self.n, len(self._obj_tris), len(self.objects),
            len(self.walkers), t1 - t0, time.perf_counter() - t0,
        )

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> SimWorld:
        return cls(scenario)

    def add_walker(self, path_xy: np.ndarray, speed_mps: float, start_s: float, height_m: float = 1.75,
                   mode: str = "once") -> Walker:
        """Add a person at run time (starting at world time start_s). The list is replaced, not
        appended to, so a render thread iterating the old one is not disturbed."""
        w = Walker(len(self.walkers), np.asarray(path_xy, dtype=np.float64).reshape(-1, 2), float(speed_mps),
                   float(height_m), mode, float(start_s))
        self.walkers = [*self.walkers, w]
        return w

    # ---------------------------------------------------------------------------------------
    # construction
    # ---------------------------------------------------------------------------------------
    def _terrain_normals(self) -> np.ndarray:
        gy, gx = np.gradient(self.heights, self.resolution_m)
        n = np.stack([-gx, -gy, np.ones_like(gx)], axis=-1)
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        return n.reshape(-1, 3).astype(np.float32)

    def _ground_min(self, xy: np.ndarray) -> float:
        return float(np.nanmin(self.height_at(xy[:, 0], xy[:, 1])))

    def _add_object(self, f: Any, rng: np.random.Generator) -> None:
        cx, cy = getattr(f, "position_m", None) or f.center_m
        xmin, xmax, ymin, ymax = self.bounds
        if not (xmin <= cx <= xmax and ymin <= cy <= ymax):
            logger.debug("%s at (%.1f, %.1f) lies outside the world; skipped", f.type, cx, cy)
            return
        oid = len(self.objects)
        parts: list[_Part] = []
        if isinstance(f, TreeFeature):
            x, y = f.position_m
            z0 = self._ground_min(np.array([[x, y]]) + _ring(0, 0, f.trunk_radius_m, 0, 4)[:, :2]) - 0.05
            if f.form == "conifer":
                parts.append(_cylinder_part(x, y, z0, f.trunk_radius_m, f.height_m * 0.3, Material.TRUNK, n=6))
                zc = z0 + f.height_m * 0.2
                for k, frac in enumerate((1.0, 0.75, 0.5)):
                    h = f.height_m * (0.8 - 0.2 * k) * 0.55
                    parts.append(_cylinder_part(x, y, zc, f.crown_radius_m * frac, h, Material.NEEDLES, n=9, r_top=0.0))
                    zc += h * 0.55
                kind = "conifer"
            else:
                crown_h = min(f.height_m * 0.6, 2.4 * f.crown_radius_m)
                trunk_h = f.height_m - crown_h * 0.8
                parts.append(_cylinder_part(x, y, z0, f.trunk_radius_m, trunk_h, Material.TRUNK, n=6))
                parts.append(_ellipsoid_part(x, y, z0 + f.height_m - crown_h / 2, f.crown_radius_m,
                                             f.crown_radius_m * rng.uniform(0.85, 1.15), crown_h / 2, Material.LEAVES,
                                             rng=rng, jitter=0.12, n_lat=5, n_lon=10))
                kind = "tree"
            center, cls = (x, y), VEGETATION
        elif isinstance(f, BushFeature):
            x, y = f.position_m
            z0 = self._ground_min(np.array([[x, y]]) + _ring(0, 0, f.radius_m * 0.7, 0, 6)[:, :2])
            parts.append(_ellipsoid_part(x, y, z0 + f.height_m * 0.4, f.radius_m, f.radius_m * rng.uniform(0.7, 1.0),
                                         f.height_m * 0.6, Material.BUSH, rng=rng, jitter=0.15, n_lat=4, n_lon=8))
            center, cls, kind = (x, y), VEGETATION, "bush"
        elif isinstance(f, BuildingFeature):
            (x, y), (sx, sy, sz), yaw = f.center_m, f.size_m, math.radians(f.yaw_deg)
            corners = _box_part(x, y, 0, sx, sy, 1, yaw, 0).verts[:4, :2]
            z0 = self._ground_min(corners) - 0.1
            if f.roof == "gable":
                wall_h = sz * 0.7
                parts.append(_box_part(x, y, z0, sx, sy, wall_h, yaw, Material.WALL))
                parts.append(_gable_part(x, y, z0 + wall_h, sx * 1.04, sy * 1.08, sz - wall_h, yaw, Material.ROOF))
            else:
                box = _box_part(x, y, z0, sx, sy, sz, yaw, Material.WALL)
                # the top face (first two triangles) is roof
                parts.append(_Part(box.verts[:4], box.tris[:2], Material.ROOF))
                parts.append(_Part(box.verts[4:], box.tris[2:] - 4, Material.WALL))
            center, cls, kind = (x, y), BUILDING, "building"
        elif isinstance(f, CarFeature):
            (x, y), (sx, sy, sz), yaw = f.center_m, f.size_m, math.radians(f.yaw_deg)
            corners = _box_part(x, y, 0, sx, sy, 1, yaw, 0).verts[:4, :2]
            z0 = self._ground_min(corners)
            body_h = sz * 0.55
            parts.append(_box_part(x, y, z0 + 0.15, sx, sy, body_h, yaw, Material.CAR_BODY))
            off = -0.08 * sx
            parts.append(_box_part(x + off * math.cos(yaw), y + off * math.sin(yaw), z0 + 0.15 + body_h, sx * 0.55,
                                   sy * 0.9, sz - body_h - 0.15, yaw, Material.CAR_GLASS))
            # wheels hidden under the body: dark boxes at the corners
            for sxn, syn in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
                lx, ly = sxn * sx * 0.32, syn * sy * 0.42
                wx, wy = x + lx * math.cos(yaw) - ly * math.sin(yaw), y + lx * math.sin(yaw) + ly * math.cos(yaw)
                parts.append(_box_part(wx, wy, z0, 0.6, 0.22, 0.6, yaw, Material.METAL))
            center, cls, kind = (x, y), VEHICLE, "car"
        elif isinstance(f, PersonFeature):
            (x, y), yaw, h = f.position_m, math.radians(f.yaw_deg), f.height_m
            z0 = self._ground_min(np.array([[x, y]]))
            parts.append(_box_part(x, y, z0, 0.3, 0.45, h * 0.86, yaw, Material.CLOTH))
            parts.append(_box_part(x, y, z0 + h * 0.86, 0.2, 0.18, h * 0.14, yaw, Material.SKIN))
            center, cls, kind = (x, y), PERSON, "person"
        elif isinstance(f, ObstacleFeature):
            (x, y), (sx, sy, sz), yaw = f.center_m, f.size_m, math.radians(f.yaw_deg)
            z0 = self._ground_min(np.array([[x, y]]) + _ring(0, 0, 0.5 * min(sx, sy), 0, 4)[:, :2]) - 0.02
            if f.shape == "box":
                parts.append(_box_part(x, y, z0, sx, sy, sz, yaw, Material.CRATE))
            elif f.shape == "cylinder":
                parts.append(_cylinder_part(x, y, z0, 0.5 * max(sx, sy), sz, Material.METAL, n=8))
            elif f.shape == "cone":
                parts.append(_cylinder_part(x, y, z0, 0.5 * max(sx, sy), sz, Material.CONE, n=8, r_top=0.03))
            else:
                parts.append(_ellipsoid_part(x, y, z0 + sz * 0.35, sx / 2, sy / 2, sz * 0.65, Material.ROCK,
                                             rng=rng, jitter=0.25, n_lat=3, n_lon=6))
            center, cls, kind = (x, y), OBSTACLE, ("rock" if f.shape == "rock" else "obstacle")
        else:
            raise WorldError(f"unknown object feature {getattr(f, 'type', f)!r}")
        verts = np.concatenate([p.verts for p in parts])
        hull = cv2.convexHull(verts[:, :2].astype(np.float32)).reshape(-1, 2).astype(np.float64)
        self.objects.append(WorldObject(oid, kind, cls, (float(center[0]), float(center[1])), float(verts[:, 2].min()),
                                        float(verts[:, 2].max()), hull))
        self._parts += [(p, cls, oid) for p in parts]
        rad = float(np.max(np.linalg.norm(hull - np.asarray(center), axis=1))) if len(hull) else 0.5
        self._placed.append((float(center[0]), float(center[1]), rad))

    def _scatter(self, f: ScatterFeature, fid: int) -> None:
        rng = stream_rng(self.seed, f"scatter-{fid}")
        xmin, xmax, ymin, ymax = _shape_bbox(f)
        avoid = {CLASS_INDEX[c] for c in f.avoid}
        sx0, sy0 = self.scenario.start.x_m, self.scenario.start.y_m
        clear = self.scenario.world.clear_start_radius_m
        placed = 0
        for _ in range(f.count * 10 + 50):
            if placed >= f.count:
                break
            x, y = rng.uniform(xmin, xmax), rng.uniform(ymin, ymax)
            if not _shape_mask(f, np.array([x]), np.array([y]))[0]:
                continue
            radius = self._scatter_radius(f.object, rng)
            params = rng.uniform(0, 1, 6)  # drawn always so placement stays stable
            if math.hypot(x - sx0, y - sy0) < clear + radius:
                continue
            xs = x + np.array([0, radius, -radius, 0, 0]) * 0.7
            ys = y + np.array([0, 0, 0, radius, -radius]) * 0.7
            cl = self.class_at(xs, ys)
            if (cl == VOID).any() or any(int(c) in avoid for c in cl):
                continue
            if self._placed:
                pl = np.asarray(self._placed)
                if (np.hypot(pl[:, 0] - x, pl[:, 1] - y) < radius + pl[:, 2] + f.min_spacing_m).any():
                    continue
            self._add_object(self._scatter_feature(f.object, x, y, radius, params), rng)
            placed += 1
        if placed < f.count:
            logger.info("scatter %d (%s): placed %d of %d", fid, f.object, placed, f.count)

    @staticmethod
    def _scatter_radius(obj: str, rng: np.random.Generator) -> float:
        lo, hi = {"tree": (1.8, 3.8), "conifer": (1.4, 3.0), "bush": (0.4, 1.5), "car": (2.3, 2.6),
                  "person": (0.3, 0.3), "obstacle": (0.15, 0.45), "rock": (0.15, 0.5),
                  "building": (4.0, 12.0)}[obj]
        return float(rng.uniform(lo, hi))

    @staticmethod
    def _scatter_feature(obj: str, x: float, y: float, r: float, p: np.ndarray) -> Any:
        yaw = float(p[0] * 360.0)
        if obj in ("tree", "conifer"):
            return TreeFeature(type="tree", position_m=(x, y), crown_radius_m=r, height_m=float(2.2 * r + 2 + 6 * p[1]),
                               trunk_radius_m=float(0.12 + 0.06 * r), form="conifer" if obj == "conifer" else "broadleaf")
        if obj == "bush":
            return BushFeature(type="bush", position_m=(x, y), radius_m=r, height_m=float(0.4 + r * (0.5 + 0.6 * p[1])))
        if obj == "car":
            return CarFeature(type="car", center_m=(x, y), yaw_deg=yaw,
                              size_m=(float(3.9 + 1.0 * p[1]), float(1.65 + 0.25 * p[2]), float(1.4 + 0.4 * p[3])))
        if obj == "person":
            return PersonFeature(type="person", position_m=(x, y), yaw_deg=yaw, height_m=float(1.55 + 0.35 * p[1]))
        if obj == "building":
            sx = float(np.clip(2 * r * (0.6 + 0.4 * p[1]), 4, 40))
            sy = float(np.clip(2 * r * (0.6 + 0.4 * p[2]), 4, 40))
            return BuildingFeature(type="building", center_m=(x, y), size_m=(sx, sy, float(3 + 9 * p[3])), yaw_deg=yaw,
                                   roof="gable" if p[4] < 0.4 else "flat")
        shape = "rock" if obj == "rock" else ("box", "cylinder", "cone", "rock")[int(p[5] * 4) % 4]
        s = 2 * r
        return ObstacleFeature(type="obstacle", center_m=(x, y), yaw_deg=yaw, shape=shape,
                               size_m=(s, float(s * (0.7 + 0.6 * p[1])), float(max(0.15, s * (0.5 + p[2])))))

    def _build_scene(self) -> None:
        n = self.n
        xs = self.x0 + np.arange(n + 1) * self.resolution_m
        ys = self.y0 + np.arange(n + 1) * self.resolution_m
        X, Y = np.meshgrid(xs, ys)
        self._terrain_verts = np.stack([X, Y, self.heights], axis=-1).reshape(-1, 3).astype(np.float32)
        a = (np.arange(n)[:, None] * (n + 1) + np.arange(n)[None, :]).ravel().astype(np.uint32)
        b, c = a + 1, a + n + 1
        d = c + 1
        tris = np.empty((2 * n * n, 3), dtype=np.uint32)
        tris[0::2] = np.stack([a, b, d], axis=1)  # lower-right triangle of the cell (fx >= fy)
        tris[1::2] = np.stack([a, d, c], axis=1)  # upper-left triangle
        self._terrain_tris = tris
        self.scene = o3d.t.geometry.RaycastingScene()
        gid = self.scene.add_triangles(o3d.core.Tensor(self._terrain_verts), o3d.core.Tensor(tris))
        assert gid == self.TERRAIN_GID
        # objects merged into one geometry
        if self._parts:
            verts, tris_l, cls_l, mat_l, inst_l = [], [], [], [], []
            off = 0
            for part, cls, oid in self._parts:
                verts.append(part.verts)
                tris_l.append(part.tris + off)
                off += len(part.verts)
                k = len(part.tris)
                cls_l.append(np.full(k, cls, np.uint8))
                mat_l.append(np.full(k, part.material, np.uint8))
                inst_l.append(np.full(k, oid, np.int32))
            ov = np.concatenate(verts).astype(np.float32)
            ot = np.concatenate(tris_l).astype(np.uint32)
            self._obj_verts, self._obj_tris = ov, ot
            self._obj_class = np.concatenate(cls_l)
            self._obj_material = np.concatenate(mat_l)
            self._obj_instance = np.concatenate(inst_l)
            # smooth vertex normals (area weighted); boxes have per-face vertices so stay flat
            p = ov[ot].astype(np.float64)
            fn = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
            vn = np.zeros((len(ov), 3))
            for k in range(3):
                np.add.at(vn, ot[:, k], fn)
            vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)
            self._obj_normals = vn.astype(np.float32)
            self.scene.add_triangles(o3d.core.Tensor(ov), o3d.core.Tensor(ot))
        else:
            self._obj_verts = np.zeros((0, 3), np.float32)
            self._obj_tris = np.zeros((0, 3), np.uint32)
            self._obj_class = np.zeros(0, np.uint8)
            self._obj_material = np.zeros(0, np.uint8)
            self._obj_instance = np.zeros(0, np.int32)
            self._obj_normals = np.zeros((0, 3), np.float32)

    def _rasterize_occupancy(self) -> np.ndarray:
        """Class of an object above each cell (0 = none), conservative by one cell."""
        occ = np.zeros((self.n, self.n), dtype=np.uint8)
        scale = 16.0
        for o in self.objects:
            px = ((o.footprint_xy[:, 0] - self.x0) / self.resolution_m - 0.5) * scale
            py = ((o.footprint_xy[:, 1] - self.y0) / self.resolution_m - 0.5) * scale
            pts = np.round(np.column_stack([px, py])).astype(np.int32)
            cv2.fillPoly(occ, [pts], int(o.class_id), lineType=cv2.LINE_8, shift=4)
            ix = int((o.center_xy[0] - self.x0) // self.resolution_m)
            iy = int((o.center_xy[1] - self.y0) // self.resolution_m)
            if 0 <= ix < self.n and 0 <= iy < self.n:
                occ[iy, ix] = o.class_id
        return ndimage.grey_dilation(occ, size=(3, 3))

    # ---------------------------------------------------------------------------------------
    # ray casting
    # ---------------------------------------------------------------------------------------
    def cast(self, origins: np.ndarray, dirs: np.ndarray, t_ns: Any = 0, unit_dirs: bool = False) -> RayHits:
        """First hits of rays against terrain, objects and walkers (at time t_ns).

        origins: (N,3) float, map frame, metres (or (3,) for one shared origin).
        dirs: (N,3) float, map frame; normalised here unless unit_dirs says they already are.
        t_ns: int or (N,) int64 ns, the time each ray is cast (for walkers).
        Rays with a NaN/inf origin or a zero direction are reported as misses.
        """
        d = np.asarray(dirs, dtype=np.float32).reshape(-1, 3)
        o = np.asarray(origins, dtype=np.float32)
        shared_origin = o.shape == (3,)
        o = np.broadcast_to(o, d.shape) if shared_origin else o.reshape(-1, 3)
        if o.shape != d.shape:
            raise WorldError(f"origins {o.shape} and dirs {d.shape} differ")
        n_rays = len(d)
        rays = np.empty((n_rays, 6), np.float32)
        rays[:, :3] = o
        if unit_dirs:
            rays[:, 3:] = d
        else:
            norm = np.sqrt(np.einsum("ij,ij->i", d, d))
            rays[:, 3:] = d / np.where(norm > 0, norm, 1.0)[:, None]
        if np.isfinite(rays).all() and (unit_dirs or bool((norm > 0).all())):
            any_bad = False
        else:
            bad = ~np.isfinite(rays).all(axis=1)
            if not unit_dirs:
                bad |= ~(norm > 0)
            any_bad = bool(bad.any())
        if any_bad:
            rays[bad] = (0, 0, 0, 0, 0, 1)
        d = rays[:, 3:]
        o = rays[:, :3]
        out = self.scene.cast_rays(o3d.core.Tensor.from_numpy(rays))
        t_m = out["t_hit"].numpy()
        gid = out["geometry_ids"].numpy()
        pid = out["primitive_ids"].numpy()
        normal = out["primitive_normals"].numpy().copy()
        geometry = np.zeros(n_rays, np.uint8)
        class_id = np.zeros(n_rays, np.uint8)
        material = np.zeros(n_rays, np.uint8)
        instance = np.full(n_rays, -1, np.int32)
        ter = gid == self.TERRAIN_GID
        obj = gid == 1
        geometry[ter] = Geometry.TERRAIN
        if ter.any():
            # class from the fine raster at the hit point (the mesh cell bounds it)
            k = np.nonzero(ter)[0]
            tk = t_m[k]
            nf = self.classes_fine.shape[0]
            fx = ((o[k, 0] + d[k, 0] * tk - self.x0) / self.label_resolution_m).astype(np.int64)
            fy = ((o[k, 1] + d[k, 1] * tk - self.y0) / self.label_resolution_m).astype(np.int64)
            flat = np.clip(fy, 0, nf - 1) * nf + np.clip(fx, 0, nf - 1)
            class_id[k] = self.classes_fine.ravel()[flat]
            instance[k] = self.variants_fine.ravel()[flat]
        if obj.any():
            p = pid[obj]
            geometry[obj] = Geometry.OBJECT
            class_id[obj] = self._obj_class[p]
            material[obj] = self._obj_material[p]
            instance[obj] = self._obj_instance[p]
            normal[obj] = self._interp_normal(self._obj_tris, self._obj_normals, p, out["primitive_uvs"].numpy()[obj])
        for w in self.walkers:
            cand, tw, nw = self._cast_walker(w, o, d, t_ns, t_m, shared_origin and not any_bad)
            if len(cand):
                t_m[cand] = tw
                geometry[cand] = Geometry.WALKER
                class_id[cand] = PERSON
                material[cand] = Material.CLOTH
                instance[cand] = w.walker_id
                normal[cand] = nw
        # normals face the ray
        flip = np.einsum("ij,ij->i", normal, d) > 0
        normal[flip] *= -1
        if any_bad:
            t_m[bad] = np.inf
            geometry[bad] = Geometry.MISS
            class_id[bad] = VOID
            normal[bad] = 0
            instance[bad] = -1
        return RayHits(t_m, class_id, normal, geometry, material, instance)

    @staticmethod
    def _interp_normal(tris: np.ndarray, vn: np.ndarray, pid: np.ndarray, uv: np.ndarray) -> np.ndarray:
        tv = tris[pid]
        u, v = uv[:, 0:1], uv[:, 1:2]
        n = (1 - u - v) * vn[tv[:, 0]] + u * vn[tv[:, 1]] + v * vn[tv[:, 2]]
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)

    def _cast_walker(self, w: Walker, o: np.ndarray, d: np.ndarray, t_ns: Any, t_scene: np.ndarray,
                     shared_origin: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rays vs the walker's upright box at each ray's time.

        Returns (indices of rays whose first hit is the walker, their t (M,), normals (M,3)).
        """
        half = np.array([w.depth_m / 2, w.width_m / 2, w.height_m / 2])
        rad = float(np.linalg.norm(half)) + 0.05
        t_arr = np.asarray(t_ns, dtype=np.int64)
        per_ray = t_arr.ndim > 0 and t_arr.size > 1
        if per_ray:
            # cull with a sphere around the walker's path during the rays' time span
            t0, t1 = int(t_arr.min()), int(t_arr.max())
            xy0, _ = w.pose_at(t0)
            rad += w.speed_mps * (t1 - t0) * 1e-9
        else:
            xy0, yaw0 = w.pose_at(int(t_arr.reshape(-1)[0]) if t_arr.size else 0)
        z00 = float(np.nan_to_num(self.height_at(xy0[0], xy0[1]), nan=-1e9))
        c0 = np.array([xy0[0], xy0[1], z00 + w.height_m / 2])
        if shared_origin:
            # one shared origin (a camera): a cone test on the directions only
            v0 = (c0 - o[0]).astype(np.float64)
            dist = float(np.linalg.norm(v0))
            if dist <= rad:
                cand = np.arange(len(o))
            else:
                u = (v0 / dist).astype(np.float32)
                cos_t = math.sqrt(max(0.0, 1.0 - (rad / dist) ** 2))
                dots = d[:, 0] * u[0] + d[:, 1] * u[1] + d[:, 2] * u[2]
                cand = np.nonzero((dots >= cos_t) & (t_scene > dist - rad))[0]
        else:
            v = (c0 - o).astype(np.float32)
            proj = np.einsum("ij,ij->i", v, d)
            d2 = np.einsum("ij,ij->i", v, v) - proj * proj
            cand = np.nonzero((d2 <= rad * rad) & (proj > -rad) & (proj - rad < t_scene))[0]
        if len(cand) == 0:
            return cand, np.zeros(0, np.float32), np.zeros((0, 3), np.float32)
        if per_ray:
            xy, yw = w.pose_at(t_arr.reshape(-1)[cand])
            cc = np.column_stack([xy, np.nan_to_num(self.height_at(xy[:, 0], xy[:, 1]), nan=-1e9) + w.height_m / 2])
        else:
            cc = np.broadcast_to(c0, (len(cand), 3))
            yw = np.full(len(cand), float(yaw0))
        oc, dc = o[cand].astype(np.float64), d[cand].astype(np.float64)
        cs, sn = np.cos(yw), np.sin(yw)
        ox, oy = oc[:, 0] - cc[:, 0], oc[:, 1] - cc[:, 1]
        lo = np.stack([cs * ox + sn * oy, -sn * ox + cs * oy, oc[:, 2] - cc[:, 2]], axis=1)
        ld = np.stack([cs * dc[:, 0] + sn * dc[:, 1], -sn * dc[:, 0] + cs * dc[:, 1], dc[:, 2]], axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / ld
            t1_ = (-half - lo) * inv
            t2_ = (half - lo) * inv
        tmin = np.nan_to_num(np.minimum(t1_, t2_), nan=-np.inf)
        tmax = np.nan_to_num(np.maximum(t1_, t2_), nan=np.inf)
        t_enter = tmin.max(axis=1)
        axis = tmin.argmax(axis=1)
        t_exit = tmax.min(axis=1)
        hit = (t_enter <= t_exit) & (t_enter > 0) & (t_enter < t_scene[cand])
        rows = np.arange(len(cand))
        ln = np.zeros((len(cand), 3))
        ln[rows, axis] = -np.sign(ld[rows, axis])
        n = np.stack([cs * ln[:, 0] - sn * ln[:, 1], sn * ln[:, 0] + cs * ln[:, 1], ln[:, 2]], axis=1)
        return cand[hit], t_enter[hit].astype(np.float32), n[hit].astype(np.float32)

    # ---------------------------------------------------------------------------------------
    # ground truth
    # ---------------------------------------------------------------------------------------
    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, xmax, ymin, ymax) of the terrain in map, metres."""
        return self.x0, self.x0 + self.size_m, self.y0, self.y0 + self.size_m

    def _check_xy(self, x_m: Any, y_m: Any) -> tuple[np.ndarray, np.ndarray]:
        x = np.asarray(x_m, dtype=np.float64)
        y = np.asarray(y_m, dtype=np.float64)
        try:
            x, y = np.broadcast_arrays(x, y)
        except ValueError as e:
            raise WorldError(f"x {x.shape} and y {y.shape} do not broadcast") from e
        return x, y

    def height_at(self, x_m: Any, y_m: Any) -> np.ndarray:
        """Terrain height (map z, metres) at map points, exactly on the triangulated mesh.

        x_m, y_m: scalars or arrays (broadcast), map frame, metres. Outside or NaN -> nan.
        """
        x, y = self._check_xy(x_m, y_m)
        gx = (x - self.x0) / self.resolution_m
        gy = (y - self.y0) / self.resolution_m
        ok = (gx >= 0) & (gx <= self.n) & (gy >= 0) & (gy <= self.n)
        gx, gy = np.where(ok, gx, 0.0), np.where(ok, gy, 0.0)
        ix = np.minimum(np.floor(gx).astype(np.int64), self.n - 1)
        iy = np.minimum(np.floor(gy).astype(np.int64), self.n - 1)
        fx, fy = gx - ix, gy - iy
        H = self.heights
        za, zb, zc, zd = H[iy, ix], H[iy, ix + 1], H[iy + 1, ix], H[iy + 1, ix + 1]
        z = np.where(fx >= fy, za + fx * (zb - za) + fy * (zd - zb), za + fy * (zc - za) + fx * (zd - zc))
        return np.where(ok, z, np.nan)

    def class_at(self, x_m: Any, y_m: Any) -> np.ndarray:
        """Terrain class (uint8) at map points from the fine class raster (what the camera
        labels show); VOID outside the world or for NaN."""
        x, y = self._check_xy(x_m, y_m)
        nf = self.classes_fine.shape[0]
        with np.errstate(invalid="ignore"):
            gx = np.floor((x - self.x0) / self.label_resolution_m)
            gy = np.floor((y - self.y0) / self.label_resolution_m)
        ok = (gx >= 0) & (gx < nf) & (gy >= 0) & (gy < nf)
        out = np.zeros(x.shape, dtype=np.uint8)
        out[ok] = self.classes_fine[gy[ok].astype(np.int64), gx[ok].astype(np.int64)]
        return out

    def surface_at(self, x_m: Any, y_m: Any, t_ns: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(height (…) float64, class (…) uint8) of the top-most surface (objects and walkers
        included) seen straight from above at map points; nan / VOID where nothing is hit."""
        x, y = self._check_xy(x_m, y_m)
        top = float(self.heights.max() + max((o.top_z for o in self.objects), default=0.0) + 100.0)
        o = np.column_stack([x.ravel(), y.ravel(), np.full(x.size, top)])
        d = np.tile([0.0, 0.0, -1.0], (x.size, 1))
        h = self.cast(o, d, t_ns)
        z = np.where(h.hit, top - h.t_m.astype(np.float64), np.nan)
        return z.reshape(x.shape), h.class_id.reshape(x.shape)

    def surface_ceiling(self) -> np.ndarray:
        """(n, n) float32 per terrain cell (rows y, columns x): an upper bound of `surface_at`
        anywhere in the cell, walkers aside (the highest corner of the cell's two triangles, and
        the top of every object whose footprint's box, one cell wider, touches it), 1 cm over for
        the ray's rounding. Built once, on first use (objects are all placed by then)."""
        if self._ceiling is None:
            H, n, r = self.heights, self.n, self.resolution_m
            c = np.maximum(np.maximum(H[:-1, :-1], H[:-1, 1:]), np.maximum(H[1:, :-1], H[1:, 1:])).astype(np.float64)
            for o in self.objects:
                fx = (o.footprint_xy[:, 0] - self.x0) / r
                fy = (o.footprint_xy[:, 1] - self.y0) / r
                j0, j1 = max(int(math.floor(fx.min())) - 1, 0), min(int(math.floor(fx.max())) + 1, n - 1)
                i0, i1 = max(int(math.floor(fy.min())) - 1, 0), min(int(math.floor(fy.max())) + 1, n - 1)
                if j0 <= j1 and i0 <= i1:
                    np.maximum(c[i0:i1 + 1, j0:j1 + 1], o.top_z, out=c[i0:i1 + 1, j0:j1 + 1])
            self._ceiling = (c + 0.01).astype(np.float32)
        return self._ceiling

    def surface_ceiling_at(self, x_m: float, y_m: float) -> float:
        """`surface_ceiling` at one map point (clamped into the world): no surface there is higher,
        except a walker's."""
        c = self.surface_ceiling()
        n = self.n
        j = min(max(int((float(x_m) - self.x0) // self.resolution_m), 0), n - 1)
        i = min(max(int((float(y_m) - self.y0) // self.resolution_m), 0), n - 1)
        return float(c[i, j])

    def _stencil(self, r_cells: float) -> tuple[np.ndarray, np.ndarray]:
        k = int(math.ceil(r_cells)) + 1
        di, dj = np.meshgrid(np.arange(-k, k + 1), np.arange(-k, k + 1), indexing="ij")
        return di.ravel(), dj.ravel()

    def evaluate_sites(
        self,
        x_m: Any,
        y_m: Any,
        footprint_radius_m: float | None = None,
        t_ns: int = 0,
        max_slope_deg: float | None = None,
        max_roughness_m: float | None = None,
        search_only: bool = False,
    ) -> SiteCheck:
        """Ground-truth safety of circular landing sites centred at map points (vectorised).

        A site is safe when the whole footprint disk lies in the world (and in the search disk
        if search_only), no object or walker (at t_ns) is above any cell the disk touches, every
        such cell is landable, and the least-squares plane through the terrain vertices inside
        the disk has slope <= max_slope_deg with max |residual| <= max_roughness_m.
        x_m, y_m: (N,) float arrays (or scalars), map frame, metres. Limits default to the
        scenario's [landing] table.
        """
        x, y = self._check_xy(x_m, y_m)
        x, y = x.ravel(), y.ravel()
        r = float(footprint_radius_m if footprint_radius_m is not None else self.limits.footprint_radius_m)
        max_slope = float(max_slope_deg if max_slope_deg is not None else self.limits.max_slope_deg)
        max_rough = float(max_roughness_m if max_roughness_m is not None else self.limits.max_roughness_m)
        if not r > 0:
            raise WorldError(f"footprint_radius_m must be > 0, got {r}")
        N = len(x)
        reason = np.zeros(N, np.uint8)
        bad_class = np.zeros(N, np.uint8)
        slope = np.full(N, np.nan)
        rough = np.full(N, np.nan)
        xmin, xmax, ymin, ymax = self.bounds
        finite = np.isfinite(x) & np.isfinite(y)
        with np.errstate(invalid="ignore"):
            inside = finite & (x - r >= xmin) & (x + r <= xmax) & (y - r >= ymin) & (y + r <= ymax)
        reason[~inside] = Reason.OUT_OF_BOUNDS
        if search_only:
            sc = self.scenario.search
            out_search = inside & (np.hypot(x - sc.center_m[0], y - sc.center_m[1]) + r > sc.radius_m)
            reason[out_search] = Reason.OUTSIDE_SEARCH
        res = self.resolution_m
        rc = r / res
        di, dj = self._stencil(rc)
        K = len(di)
        chunk = max(1, 1_000_000 // max(K, 1))
        # walkers at time t
        walkers = [(w.pose_at(t_ns)[0], w.footprint_radius_m) for w in self.walkers]
        for s0 in range(0, N, chunk):
            sl = slice(s0, min(N, s0 + chunk))
            idx = np.nonzero(reason[sl] == Reason.OK)[0] + s0
            if len(idx) == 0:
                continue
            gx = (x[idx] - self.x0) / res
            gy = (y[idx] - self.y0) / res
            # cells touched by the disk
            jc = np.floor(gx).astype(np.int64)[:, None] + dj[None, :]
            ic = np.floor(gy).astype(np.int64)[:, None] + di[None, :]
            ddx = np.maximum(np.maximum(jc - gx[:, None], gx[:, None] - (jc + 1)), 0.0)
            ddy = np.maximum(np.maximum(ic - gy[:, None], gy[:, None] - (ic + 1)), 0.0)
            touch = np.hypot(ddx, ddy) < rc
            jcc, icc = np.clip(jc, 0, self.n - 1), np.clip(ic, 0, self.n - 1)
            occ = np.where(touch, self.occupancy[icc, jcc], 0)
            cls = self.bad_cells[icc, jcc]  # non-landable class in any subcell, 0 if none
            nonland = touch & (cls > 0)
            obstructed = occ.max(axis=1)
            blocked = obstructed > 0
            for wxy, wr in walkers:
                near = np.hypot(x[idx] - wxy[0], y[idx] - wxy[1]) < r + wr
                obstructed = np.where(near & ~blocked, PERSON, obstructed)
                blocked |= near
            reason[idx[blocked]] = Reason.OBSTRUCTED
            bad_class[idx[blocked]] = obstructed[blocked]
            nl = nonland.any(axis=1) & ~blocked
            reason[idx[nl]] = Reason.NOT_LANDABLE
            first_bad = np.argmax(nonland, axis=1)
            bad_class[idx[nl]] = cls[nl, first_bad[nl]]
            # terrain plane fit over vertices within the disk
            go = ~(blocked | nl)
            if not go.any():
                continue
            gi = idx[go]
            gxg, gyg = gx[go], gy[go]
            jv = np.rint(gxg).astype(np.int64)[:, None] + dj[None, :]
            iv = np.rint(gyg).astype(np.int64)[:, None] + di[None, :]
            vx = (jv - gxg[:, None]) * res
            vy = (iv - gyg[:, None]) * res
            w = (np.hypot(vx, vy) <= max(r, res)) & (jv >= 0) & (jv <= self.n) & (iv >= 0) & (iv <= self.n)
            z = self.heights[np.clip(iv, 0, self.n), np.clip(jv, 0, self.n)]
            wf = w.astype(np.float64)
            zref = (z * wf).sum(axis=1) / np.maximum(wf.sum(axis=1), 1)
            zz = z - zref[:, None]
            A = np.empty((len(gi), 3, 3))
            bvec = np.empty((len(gi), 3))
            A[:, 0, 0] = wf.sum(1)
            A[:, 0, 1] = A[:, 1, 0] = (wf * vx).sum(1)
            A[:, 0, 2] = A[:, 2, 0] = (wf * vy).sum(1)
            A[:, 1, 1] = (wf * vx * vx).sum(1)
            A[:, 1, 2] = A[:, 2, 1] = (wf * vx * vy).sum(1)
            A[:, 2, 2] = (wf * vy * vy).sum(1)
            bvec[:, 0] = (wf * zz).sum(1)
            bvec[:, 1] = (wf * vx * zz).sum(1)
            bvec[:, 2] = (wf * vy * zz).sum(1)
            A += np.eye(3) * 1e-9
            p = np.linalg.solve(A, bvec[..., None])[..., 0]
            resid = np.abs(zz - (p[:, 0:1] + p[:, 1:2] * vx + p[:, 2:3] * vy)) * wf
            s_deg = np.degrees(np.arctan(np.hypot(p[:, 1], p[:, 2])))
            r_m = resid.max(axis=1)
            slope[gi], rough[gi] = s_deg, r_m
            too_steep = s_deg > max_slope
            too_rough = ~too_steep & (r_m > max_rough)
            reason[gi[too_steep]] = Reason.SLOPE
            reason[gi[too_rough]] = Reason.ROUGH
        return SiteCheck(reason == Reason.OK, reason, slope, rough, bad_class)

    def is_safe_landing(
        self,
        x_m: float,
        y_m: float,
        footprint_radius_m: float | None = None,
        t_ns: int = 0,
        max_slope_deg: float | None = None,
        max_roughness_m: float | None = None,
    ) -> tuple[bool, str]:
        """(safe, reason) for one site; reason is "ok" or e.g. "not_landable: water",
        "obstructed: vegetation", "slope: 18.4 deg > 10.0 deg", "rough: 0.112 m > 0.030 m"."""
        r = footprint_radius_m if footprint_radius_m is not None else self.limits.footprint_radius_m
        ms = max_slope_deg if max_slope_deg is not None else self.limits.max_slope_deg
        mr = max_roughness_m if max_roughness_m is not None else self.limits.max_roughness_m
        c = self.evaluate_sites(np.array([x_m]), np.array([y_m]), r, t_ns, ms, mr)
        code = Reason(int(c.reason[0]))
        if code == Reason.OK:
            return True, "ok"
        if code in (Reason.OBSTRUCTED, Reason.NOT_LANDABLE):
            return False, f"{code.name.lower()}: {CLASS_NAMES[int(c.bad_class[0])]}"
        if code == Reason.SLOPE:
            return False, f"slope: {c.slope_deg[0]:.1f} deg > {ms:.1f} deg"
        if code == Reason.ROUGH:
            return False, f"rough: {c.roughness_m[0]:.3f} m > {mr:.3f} m"
        return False, code.name.lower()

    def safe_map(
        self,
        resolution_m: float = 0.5,
        footprint_radius_m: float | None = None,
        t_ns: int = 0,
        search_only: bool = False,
        max_slope_deg: float | None = None,
        max_roughness_m: float | None = None,
    ) -> SafeMap:
        """Ground-truth safe sites on a grid over the whole world (see `evaluate_sites`)."""
        if not resolution_m > 0:
            raise WorldError(f"resolution_m must be > 0, got {resolution_m}")
        m = max(1, int(math.floor(self.size_m / resolution_m)))
        xs = self.x0 + (np.arange(m) + 0.5) * resolution_m
        ys = self.y0 + (np.arange(m) + 0.5) * resolution_m
        X, Y = np.meshgrid(xs, ys)
        c = self.evaluate_sites(X.ravel(), Y.ravel(), footprint_radius_m, t_ns, max_slope_deg, max_roughness_m,
                                search_only=search_only)
        r = float(footprint_radius_m if footprint_radius_m is not None else self.limits.footprint_radius_m)
        return SafeMap(c.safe.reshape(m, m), c.reason.reshape(m, m), self.x0, self.y0, resolution_m, r)

    def terrain_shadow(self, sun_dir_map: np.ndarray) -> np.ndarray:
        """(n, n) float32 cast-shadow factor per terrain cell (1 lit, 0 shadowed) for a sun
        direction (unit (3,) map vector pointing to the sun); cached per direction."""
        key = tuple(np.round(np.asarray(sun_dir_map, dtype=np.float64), 4))
        if key in self._shadow_cache:
            return self._shadow_cache[key]
        n, res = self.n, self.resolution_m
        xs = self.x0 + (np.arange(n) + 0.5) * res
        ys = self.y0 + (np.arange(n) + 0.5) * res
        X, Y = np.meshgrid(xs, ys)
        H = self.heights
        Z = 0.25 * (H[:-1, :-1] + H[1:, :-1] + H[:-1, 1:] + H[1:, 1:]) + 0.05
        o = np.stack([X, Y, Z], axis=-1).reshape(-1, 3).astype(np.float32)
        d = np.broadcast_to(np.asarray(key, dtype=np.float32), o.shape)
        occl = self.scene.test_occlusions(o3d.core.Tensor(np.ascontiguousarray(np.concatenate([o, d], axis=1))),
                                          tnear=0.02).numpy()
        lit = (~occl).reshape(n, n).astype(np.float32)
        if len(self._shadow_cache) >= 8:  # keep a few sun directions
            self._shadow_cache.pop(next(iter(self._shadow_cache)))
        self._shadow_cache[key] = lit
        return lit

    def summary(self) -> dict[str, Any]:
        """Counts for logs and metadata."""
        counts = np.bincount(self.classes_fine.ravel(), minlength=len(CLASS_NAMES))
        return {
            "name": self.scenario.name,
            "seed": self.seed,
            "size_m": self.size_m,
            "resolution_m": self.resolution_m,
            "terrain_triangles": int(2 * self.n * self.n),
            "object_triangles": int(len(self._obj_tris)),
            "objects": len(self.objects),
            "walkers": len(self.walkers),
            "terrain_class_fraction": {CLASS_NAMES[i]: float(c) / self.classes_fine.size
                                       for i, c in enumerate(counts) if c},
        }
