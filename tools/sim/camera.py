"""Ray-cast pinhole colour camera with ground-truth labels and procedural textures.

`Camera.render(world, T_map_camera, stamp_ns)` casts one ray per pixel into the `SimWorld` and
returns a `CameraFrame`: RGB uint8 (H,W,3), the label image (H,W) uint8 of the same view (class
index per pixel, 0 = void/sky), depth along the optical axis and the hit ids.

Colour comes from per-class / per-material procedural textures evaluated in world coordinates
(so they stay put as the camera moves), built from noise tiles drawn from the world's seed;
per-world palettes and per-instance tints vary, so colour alone does not give the class away.
Shading is Lambertian from interpolated mesh normals with ambient light, terrain cast shadows
(precomputed per sun direction), soft cloud shadows, vignetting and sensor noise.

Frames: the camera frame is OpenCV's (x right, y down, z forward). `T_map_camera` (4,4) takes
camera-frame points into map. Default mount: nadir, image top = body forward.
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np

from shared_schema.classes import (
    BUILDING,
    GRASS,
    HARD_LAND,
    OBSTACLE,
    PAVED,
    PERSON,
    SAND,
    VEGETATION,
    VEHICLE,
    VOID,
    WATER,
)

from .scenario import CameraConfig, LightingConfig, MountConfig, stream_rng
from .world import Geometry, Material, SimWorld, make_pose, periodic_noise, rotate

logger = logging.getLogger(__name__)

# nadir camera in body FLU: optical axis (z) = body -z, image down (y) = body -x, x = body -y
R_BODY_CAMERA_NADIR = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


class CameraError(ValueError):
    """Bad camera parameters or render input (pose not 4x4, NaN)."""


def mount_to_T_body_camera(mount: MountConfig) -> np.ndarray:
    """(4,4) T_body_camera from a mount config: rpy about body axes applied to the nadir mount."""
    T = make_pose(mount.xyz_m, np.radians(mount.rpy_deg))
    T[:3, :3] = T[:3, :3] @ R_BODY_CAMERA_NADIR
    return T


@dataclass(frozen=True)
class CameraInfo:
    """Like sensor_msgs/CameraInfo: intrinsics of the rendered (distorted) image."""

    width: int
    height: int
    K: np.ndarray  # (3,3) float64
    D: np.ndarray  # (5,) float64 plumb_bob k1 k2 p1 p2 k3
    frame_id: str = "camera"
    distortion_model: str = "plumb_bob"

    def project(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates of camera-frame points.

        points_cam: (N,3) float, camera frame (OpenCV), metres. Returns (uv (N,2) float64 pixels,
        in_front (N,) bool: z > 0 and inside the image).
        """
        p = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        z = p[:, 2]
        front = z > 1e-9
        if np.any(self.D):
            uv, _ = cv2.projectPoints(p.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), self.K, self.D)
            uv = uv.reshape(-1, 2)
        else:
            zz = np.where(front, z, 1.0)
            uv = np.column_stack([self.K[0, 0] * p[:, 0] / zz + self.K[0, 2], self.K[1, 1] * p[:, 1] / zz + self.K[1, 2]])
        inside = front & (uv[:, 0] > -0.5) & (uv[:, 0] < self.width - 0.5) & (uv[:, 1] > -0.5) & (uv[:, 1] < self.height - 0.5)
        return uv, inside

    def to_dict(self) -> dict:
        return {"width": self.width, "height": self.height, "K": self.K.tolist(), "D": self.D.tolist(),
                "frame_id": self.frame_id, "distortion_model": self.distortion_model}


@dataclass
class CameraFrame:
    """One rendered image and its ground truth."""

    stamp_ns: int
    rgb: np.ndarray  # (H,W,3) uint8
    labels: np.ndarray  # (H,W) uint8 class index, 0 = void (sky)
    depth_m: np.ndarray  # (H,W) float32 z in the camera frame, inf where nothing is hit
    geometry: np.ndarray  # (H,W) uint8 world.Geometry code
    instance: np.ndarray  # (H,W) int32 terrain feature id / object id / walker id, -1 sky
    points_m: np.ndarray  # (H,W,3) float32 hit points in map, nan where nothing is hit
    T_map_camera: np.ndarray  # (4,4) float64


# --------------------------------------------------------------------------------------------
# Procedural textures
# --------------------------------------------------------------------------------------------
def _hsv(h: float, s: float, v: float) -> np.ndarray:
    i = int(h * 6) % 6
    f = h * 6 - math.floor(h * 6)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    return np.array([(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i])


class TextureBank:
    """Noise tiles, palettes and per-instance colour tables drawn from one seed."""

    TILE = 256
    N_INST = 1024

    def __init__(self, seed: int) -> None:
        rng = stream_rng(seed, "textures")
        T = self.TILE
        self.fine = periodic_noise(T, rng, 0.5)  # white-ish grain
        self.med = periodic_noise(T, rng, 0.06)  # ~1 m blobs at 20 m period
        self.coarse = periodic_noise(T, rng, 0.04)  # ~10 m patches at 160 m period
        self.cloud = periodic_noise(T, rng, 0.02)  # cloud shadows at 1500 m period
        u = lambda a, b: float(rng.uniform(a, b))  # noqa: E731
        # per-world terrain palettes (sRGB 0..1)
        self.asphalt = np.array([u(0.24, 0.34)] * 3) * [1.0, 1.0, u(0.98, 1.04)]
        self.concrete = np.array([u(0.55, 0.70)] * 3) * [1.0, u(0.97, 1.0), u(0.92, 1.0)]
        self.dirt = np.array([u(0.42, 0.55), u(0.32, 0.42), u(0.22, 0.30)])
        self.grass_lush = np.array([u(0.18, 0.30), u(0.38, 0.52), u(0.10, 0.20)])
        self.grass_dry = np.array([u(0.45, 0.58), u(0.48, 0.56), u(0.22, 0.32)])
        self.dryness = u(0.0, 0.6)
        self.sand = np.array([u(0.74, 0.86), u(0.66, 0.76), u(0.46, 0.58)])
        self.water = np.array([u(0.04, 0.10), u(0.12, 0.22), u(0.18, 0.28)])
        self.leaves = np.array([u(0.10, 0.20), u(0.24, 0.36), u(0.06, 0.14)])
        self.sand_ripple_dir = u(0.0, math.pi)
        # per-instance tints and colours
        n = self.N_INST
        self.inst_tint = rng.uniform(0.85, 1.15, (n, 3)).astype(np.float32)
        self.inst_tint = (self.inst_tint * rng.uniform(0.88, 1.12, (n, 1))).astype(np.float32)
        self.inst_offset = rng.uniform(0, 1000, (n, 2)).astype(np.float32)
        self.inst_choice = rng.uniform(0, 1, n).astype(np.float32)
        car = np.array([[0.92, 0.92, 0.92], [0.08, 0.08, 0.09], [0.62, 0.63, 0.65], [0.60, 0.08, 0.08],
                        [0.10, 0.20, 0.50], [0.35, 0.36, 0.38], [0.12, 0.28, 0.16], [0.85, 0.75, 0.20]])
        self.car_colour = (car[rng.integers(len(car), size=n)] * rng.uniform(0.9, 1.1, (n, 1))).clip(0, 1)
        roof = np.array([[0.45, 0.45, 0.47], [0.62, 0.26, 0.18], [0.35, 0.25, 0.20], [0.22, 0.24, 0.27],
                         [0.75, 0.74, 0.70], [0.30, 0.40, 0.36]])
        self.roof_colour = (roof[rng.integers(len(roof), size=n)] * rng.uniform(0.85, 1.15, (n, 1))).clip(0, 1)
        self.wall_colour = np.array([_hsv(float(rng.uniform(0.05, 0.15)), float(rng.uniform(0.05, 0.35)),
                                          float(rng.uniform(0.55, 0.9))) for _ in range(n)])
        self.cloth_colour = np.array([_hsv(float(rng.uniform(0, 1)), float(rng.uniform(0.3, 0.9)),
                                           float(rng.uniform(0.2, 0.9))) for _ in range(n)])
        self.skin_colour = np.array([_hsv(float(rng.uniform(0.03, 0.09)), float(rng.uniform(0.3, 0.6)),
                                          float(rng.uniform(0.35, 0.9))) for _ in range(n)])
        crate = np.array([[0.55, 0.40, 0.22], [0.85, 0.45, 0.10], [0.25, 0.35, 0.60], [0.70, 0.70, 0.20],
                          [0.50, 0.50, 0.50]])
        self.crate_colour = crate[rng.integers(len(crate), size=n)] * rng.uniform(0.85, 1.15, (n, 1))
        self.tint_sqrt = np.sqrt(self.inst_tint)
        self.tint_03 = self.inst_tint ** 0.3
        for name, val in list(vars(self).items()):
            if isinstance(val, np.ndarray) and val.dtype == np.float64:
                setattr(self, name, val.astype(np.float32))

    # -- sampling -----------------------------------------------------------------------------
    def nearest(self, tile: np.ndarray, u: np.ndarray, v: np.ndarray, period_m: float) -> np.ndarray:
        s = np.float32(self.TILE / period_m)
        i = np.floor(np.asarray(v, np.float32) * s).astype(np.int32) & (self.TILE - 1)
        j = np.floor(np.asarray(u, np.float32) * s).astype(np.int32) & (self.TILE - 1)
        i *= self.TILE
        i += j
        return tile.ravel()[i]

    def bilinear(self, tile: np.ndarray, u: np.ndarray, v: np.ndarray, period_m: float) -> np.ndarray:
        """Bilinear, wrapping lookup of a tile at world coordinates (u, v) metres (any shape)."""
        s = self.TILE / period_m
        mu = np.mod(np.asarray(u, np.float32) * np.float32(s), np.float32(self.TILE)).reshape(1, -1)
        mv = np.mod(np.asarray(v, np.float32) * np.float32(s), np.float32(self.TILE)).reshape(1, -1)
        return remap_points(tile, mu, mv, cv2.BORDER_WRAP).reshape(np.shape(u))


def remap_points(img: np.ndarray, mx: np.ndarray, my: np.ndarray, border: int) -> np.ndarray:
    """cv2.remap (bilinear) of a float32 image at (1,N) float32 pixel coordinates, in one call on
    rows of 1024 (OpenCV limits map sizes to 32767 columns; the last row is padded)."""
    n = mx.shape[1]
    if n == 0:
        return np.empty(0, np.float32)
    cols = 1024
    rows = -(-n // cols)
    if rows * cols != n:
        pad = rows * cols - n
        mx = np.concatenate([mx.ravel(), np.zeros(pad, np.float32)])
        my = np.concatenate([my.ravel(), np.zeros(pad, np.float32)])
    out = cv2.remap(img, mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR, borderMode=border)
    return out.ravel()[:n]


@functools.lru_cache(maxsize=8)
def texture_bank(seed: int) -> TextureBank:
    return TextureBank(seed)


def _albedo(tb: TextureBank, p: np.ndarray, n: np.ndarray, cls: np.ndarray, mat: np.ndarray, geom: np.ndarray,
            inst: np.ndarray, view: np.ndarray, sun: np.ndarray, low_freq: tuple[np.ndarray, ...]) -> np.ndarray:
    """(M,3) float32 sRGB albedo (and water's reflections) for M hit points.

    low_freq: (coarse,) per point, slowly varying noise computed by the caller at low resolution.
    """
    M = len(p)
    out = np.empty((M, 3), np.float32)
    horiz = np.abs(n[:, 2]) > 0.7
    ik = np.maximum(inst, 0) & (tb.N_INST - 1)  # N_INST is a power of two
    is_obj = geom != Geometry.TERRAIN
    u = np.where(horiz, p[:, 0], p[:, 0] + p[:, 1])
    v = np.where(horiz, p[:, 1], p[:, 2])
    obj = np.flatnonzero(is_obj)
    if len(obj):  # objects' textures are offset per instance; terrain's are not
        off = tb.inst_offset[ik[obj]]
        u[obj] += off[:, 0]
        v[obj] += off[:, 1]
    fine = tb.nearest(tb.fine, u, v, 3.0)
    med = tb.bilinear(tb.med, u, v, 20.0)
    coarse = low_freq[0]

    # one kind code per point: terrain class (0..15), 16 + object material, 40 walker
    kind = np.where(is_obj, 16 + mat.astype(np.int16), cls.astype(np.int16))
    kind[geom == Geometry.WALKER] = 40
    present = np.bincount(kind, minlength=41)
    empty = np.zeros(0, np.int64)

    def grp(code: int) -> np.ndarray:
        return np.nonzero(kind == code)[0] if present[code] else empty

    # paved: asphalt or concrete per feature, grain, stains, cracks
    k = grp(PAVED)
    if len(k):
        concrete = tb.inst_choice[ik[k]] > 0.55
        base = np.where(concrete[:, None], tb.concrete, tb.asphalt) * tb.tint_sqrt[ik[k]]
        g = 1.0 + 0.10 * fine[k] + 0.07 * med[k] + 0.06 * coarse[k]
        crack = (np.abs(med[k]) < 0.015) & (coarse[k] > 0.5)  # thin cracks in weathered patches
        g = np.where(crack, g * 0.6, g)
        out[k] = base * g[:, None]
    k = grp(HARD_LAND)
    if len(k):
        g = 1.0 + 0.16 * fine[k] + 0.14 * med[k] + 0.08 * coarse[k]
        c = tb.dirt * tb.tint_sqrt[ik[k]] * g[:, None]
        pebble = fine[k] > 1.9
        c[pebble] = np.array([0.62, 0.60, 0.56]) * (1 + 0.1 * med[k][pebble, None])
        out[k] = c
    k = grp(GRASS)
    if len(k):
        dry = np.clip(tb.dryness + 0.25 * coarse[k] + 0.12 * med[k], 0.0, 1.0)[:, None]
        c = tb.tint_03[ik[k]]  # a copy: scaled in place below
        c *= tb.grass_lush + (tb.grass_dry - tb.grass_lush) * dry
        c *= (1.0 + 0.22 * fine[k] + 0.10 * med[k])[:, None]
        out[k] = c
    k = grp(SAND)
    if len(k):
        a = tb.sand_ripple_dir
        rip = np.sin((p[k, 0] * math.cos(a) + p[k, 1] * math.sin(a)) * (2 * math.pi / 0.45) + 2.5 * med[k])
        g = 1.0 + 0.05 * rip + 0.06 * fine[k] + 0.05 * coarse[k]
        out[k] = tb.sand * tb.tint_03[ik[k]] * g[:, None]
    k = grp(WATER)
    if len(k):
        cos_i = np.clip(-(view[k] * n[k]).sum(1), 0.0, 1.0)
        fres = 0.02 + 0.98 * (1 - cos_i) ** 5
        wave = 1.0 + 0.15 * med[k] + 0.05 * np.sin(p[k, 0] * 3.1 + p[k, 1] * 1.7 + 2 * med[k])
        sky = np.array([0.55, 0.68, 0.85])
        c = tb.water * wave[:, None] * (1 - fres[:, None]) + sky * fres[:, None] * 1.6
        # sun glitter where the mirror direction meets the sun
        refl = view[k] - 2 * (view[k] * n[k]).sum(1, keepdims=True) * n[k]
        glint = ((refl[:, 0] * sun[0] + refl[:, 1] * sun[1] + refl[:, 2] * sun[2]) > 0.985) & (fine[k] > 1.2)
        c[glint] = 0.95
        out[k] = c
    # objects by material
    k = np.concatenate([grp(16 + Material.LEAVES), grp(16 + Material.NEEDLES), grp(16 + Material.BUSH)])
    if len(k):
        clump = np.clip(0.75 + 0.35 * med[k] + 0.25 * fine[k], 0.3, 1.5)
        dark = np.where(mat[k] == Material.NEEDLES, 0.75, 1.0) * np.where(mat[k] == Material.BUSH, 1.15, 1.0)
        out[k] = tb.leaves * tb.inst_tint[ik[k]] * (clump * dark)[:, None]
    k = grp(16 + Material.TRUNK)
    if len(k):
        out[k] = np.array([0.30, 0.22, 0.15]) * (1 + 0.2 * fine[k])[:, None]
    k = grp(16 + Material.ROOF)
    if len(k):
        stripe = 1 + 0.06 * np.sign(np.sin(v[k] * 2 * math.pi / 0.35))
        out[k] = tb.roof_colour[ik[k]] * (stripe * (1 + 0.08 * fine[k] + 0.05 * med[k]))[:, None]
    k = grp(16 + Material.WALL)
    if len(k):
        # windows: dark cells on a 3 m x 3 m grid in wall coordinates
        wu = np.mod(u[k], 3.0)
        wz = np.mod(p[k, 2], 3.0)
        win = (wu > 0.8) & (wu < 2.0) & (wz > 1.0) & (wz < 2.2)
        c = tb.wall_colour[ik[k]] * (1 + 0.05 * fine[k])[:, None]
        c[win] = np.array([0.15, 0.18, 0.22])
        out[k] = c
    k = grp(16 + Material.CAR_BODY)
    if len(k):
        out[k] = tb.car_colour[ik[k]] * (1 + 0.03 * fine[k])[:, None]
    k = grp(16 + Material.CAR_GLASS)
    if len(k):
        top = n[k, 2] > 0.7
        c = np.where(top[:, None], tb.car_colour[ik[k]] * 0.9, np.array([0.08, 0.10, 0.13]))
        # windscreen band across the cabin top
        out[k] = c
    k = grp(16 + Material.METAL)
    if len(k):
        out[k] = np.array([0.18, 0.18, 0.2]) * (1 + 0.1 * fine[k])[:, None]
    k = grp(16 + Material.CLOTH)
    if len(k):
        out[k] = tb.cloth_colour[ik[k]] * (1 + 0.1 * fine[k])[:, None]
    k = grp(16 + Material.SKIN)
    if len(k):
        out[k] = tb.skin_colour[ik[k]]
    k = grp(16 + Material.CRATE)
    if len(k):
        plank = 1 + 0.08 * np.sign(np.sin(u[k] * 2 * math.pi / 0.15))
        out[k] = tb.crate_colour[ik[k]] * (plank * (1 + 0.1 * fine[k]))[:, None]
    k = grp(16 + Material.CONE)
    if len(k):
        band = np.mod(p[k, 2], 0.35) < 0.08
        c = np.tile(np.array([0.95, 0.40, 0.05], np.float32), (len(k), 1))
        c[band] = 0.92
        out[k] = c
    k = grp(16 + Material.ROCK)
    if len(k):
        out[k] = np.array([0.50, 0.48, 0.45], np.float32) * tb.inst_tint[ik[k]] * (1 + 0.15 * fine[k] + 0.15 * med[k])[:, None]
    # classes without a material (walkers) fall back to the class
    k = grp(40)
    if len(k):
        out[k] = tb.cloth_colour[(ik[k] * 7 + 3) % tb.N_INST]
    left = grp(16 + Material.TERRAIN)  # objects without a material: colour by class
    if len(left):
        fallback = {VEGETATION: tb.leaves, BUILDING: np.array([0.6, 0.6, 0.6]), VEHICLE: np.array([0.5, 0.1, 0.1]),
                    PERSON: np.array([0.5, 0.3, 0.3]), OBSTACLE: np.array([0.7, 0.6, 0.2])}
        out[left] = 0.5
        for c_id, col in fallback.items():
            out[left[cls[left] == c_id]] = col
    # misses (sky) and any class without a rule get mid grey; the caller paints the sky
    rest = np.nonzero(kind == VOID)[0] if present[0] else empty
    out[rest] = 0.5
    return out


# --------------------------------------------------------------------------------------------
# Camera
# --------------------------------------------------------------------------------------------
class Camera:
    """Pinhole (optionally plumb_bob distorted) camera rendered by ray casting.

    width, height: pixels. K: (3,3) intrinsics. D: (5,) plumb_bob distortion (the rendered image
    is distorted accordingly). T_body_camera: (4,4) mount. noise_std: sensor noise in 8-bit
    counts. seed: noise stream (frames are deterministic from (seed, stamp_ns)).
    """

    def __init__(
        self,
        width: int = 424,
        height: int = 240,
        K: np.ndarray | None = None,
        D: np.ndarray | None = None,
        T_body_camera: np.ndarray | None = None,
        frame_id: str = "camera",
        noise_std: float = 2.0,
        rate_hz: float = 10.0,
        seed: int = 0,
    ) -> None:
        if width < 1 or height < 1:
            raise CameraError(f"bad image size {width}x{height}")
        if K is None:
            f = (width / 2) / math.tan(math.radians(69.0) / 2)
            K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise CameraError(f"bad K {K.tolist()}")
        D = np.zeros(5) if D is None else np.asarray(D, dtype=np.float64).reshape(5)
        self.info = CameraInfo(width, height, K, D, frame_id)
        self.T_body_camera = (mount_to_T_body_camera(MountConfig()) if T_body_camera is None
                              else np.asarray(T_body_camera, dtype=np.float64))
        self.noise_std = float(noise_std)
        self.rate_hz = float(rate_hz)
        self.seed = int(seed)
        # unit ray directions per pixel, camera frame (pixel centres at integer coordinates)
        jj, ii = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
        if np.any(D):
            pts = np.stack([jj.ravel(), ii.ravel()], axis=1).reshape(-1, 1, 2)
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-9)
            if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4.x
                xy = cv2.undistortPointsIter(pts, K, D, None, None, crit)
            else:  # OpenCV 5: criteria moved into undistortPoints
                xy = cv2.undistortPoints(pts, K, D, None, None, None, crit)
            xy = xy.reshape(-1, 2)
        else:
            xy = np.stack([(jj.ravel() - K[0, 2]) / K[0, 0], (ii.ravel() - K[1, 2]) / K[1, 1]], axis=1)
        rays = np.column_stack([xy, np.ones(len(xy))])
        self._z_of_ray = (1.0 / np.linalg.norm(rays, axis=1)).astype(np.float32)
        self.rays_cam = (rays * self._z_of_ray[:, None].astype(np.float64)).astype(np.float32)  # (H*W,3)
        r2 = ((jj - K[0, 2]) / (width / 2)) ** 2 + ((ii - K[1, 2]) / (height / 2)) ** 2
        self._vignette = (1.0 - 0.12 * r2 / 2).astype(np.float32).ravel()
        nrng = stream_rng(self.seed, "camera-noise")
        self._noise = (nrng.standard_normal(width * height * 3 + 99991, dtype=np.float32) * self.noise_std)

    @classmethod
    def from_config(cls, cfg: CameraConfig, seed: int = 0) -> Camera:
        fx = cfg.fx if cfg.fx is not None else (cfg.width / 2) / math.tan(math.radians(cfg.hfov_deg) / 2)
        fy = cfg.fy if cfg.fy is not None else fx
        cx = cfg.cx if cfg.cx is not None else (cfg.width - 1) / 2
        cy = cfg.cy if cfg.cy is not None else (cfg.height - 1) / 2
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        return cls(cfg.width, cfg.height, K, np.asarray(cfg.distortion), mount_to_T_body_camera(cfg.mount),
                   cfg.frame_id, cfg.noise_std, cfg.rate_hz, seed)

    @property
    def fov_deg(self) -> tuple[float, float]:
        """(horizontal, vertical) field of view of the undistorted pinhole, degrees."""
        K, w, h = self.info.K, self.info.width, self.info.height
        return (math.degrees(2 * math.atan(w / 2 / K[0, 0])), math.degrees(2 * math.atan(h / 2 / K[1, 1])))

    def render_from_body(self, world: SimWorld, T_map_body: np.ndarray, stamp_ns: int = 0,
                         lighting: LightingConfig | None = None, exposure: float = 1.0) -> CameraFrame:
        """`render` from the vehicle pose: T_map_camera = T_map_body @ T_body_camera."""
        return self.render(world, np.asarray(T_map_body, dtype=np.float64) @ self.T_body_camera, stamp_ns, lighting,
                           exposure)

    def render(
        self,
        world: SimWorld,
        T_map_camera: np.ndarray,
        stamp_ns: int = 0,
        lighting: LightingConfig | None = None,
        exposure: float = 1.0,
    ) -> CameraFrame:
        """Render one frame.

        T_map_camera: (4,4) float, camera (OpenCV) -> map. stamp_ns: capture time (walker poses,
        noise stream). lighting: defaults to the world scenario's [lighting]. exposure: gain.
        """
        T = np.asarray(T_map_camera, dtype=np.float64)
        img, hits, p = self._shade(world, T, stamp_ns, lighting, exposure)
        H, W = self.info.height, self.info.width
        hit = hits.hit
        depth = np.where(hit, hits.t_m * self._z_of_ray, np.inf).astype(np.float32).reshape(H, W)
        return CameraFrame(
            stamp_ns=int(stamp_ns),
            rgb=img,
            labels=hits.class_id.reshape(H, W),
            depth_m=depth,
            geometry=hits.geometry.reshape(H, W),
            instance=hits.instance.reshape(H, W),
            points_m=np.where(hit[:, None], p, np.nan).astype(np.float32).reshape(H, W, 3),
            T_map_camera=T,
        )

    def render_rgb(self, world: SimWorld, T_map_camera: np.ndarray, stamp_ns: int = 0,
                   lighting: LightingConfig | None = None, exposure: float = 1.0) -> np.ndarray:
        """The (H,W,3) uint8 image of `render` alone (what the simulator publishes), without the
        ground-truth images."""
        return self._shade(world, np.asarray(T_map_camera, dtype=np.float64), stamp_ns, lighting, exposure)[0]

    def _shade(self, world: SimWorld, T: np.ndarray, stamp_ns: int, lighting: LightingConfig | None,
               exposure: float):
        """(image (H,W,3) uint8, the rays' RayHits, hit points (H*W,3) float32 map)."""
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise CameraError(f"T_map_camera must be a finite 4x4, got shape {T.shape}")
        light = lighting or world.scenario.lighting
        H, W = self.info.height, self.info.width
        R, t = T[:3, :3], T[:3, 3]
        dirs = rotate(self.rays_cam, R)
        hits = world.cast(t.astype(np.float32), dirs, t_ns=stamp_ns, unit_dirs=True)
        hit = hits.hit
        el, az = math.radians(light.sun_elevation_deg), math.radians(light.sun_azimuth_deg)
        sun = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)], dtype=np.float32)
        tb = texture_bank(world.seed)
        # all pixels are shaded (misses at the camera origin) and the sky is pasted over misses
        t_hit = np.where(hit, hits.t_m, 0.0).astype(np.float32)
        p = t.astype(np.float32) + dirs * t_hit[:, None]
        nrm = hits.normal
        # slowly varying fields are evaluated on a coarse pixel grid and upsampled
        step = 8
        p_lo = p.reshape(H, W, 3)[step // 2::step, step // 2::step].reshape(-1, 3)
        hw_lo = (len(range(step // 2, W, step)), len(range(step // 2, H, step)))

        def up(v: np.ndarray) -> np.ndarray:
            return cv2.resize(v.reshape(hw_lo[1], hw_lo[0]), (W, H), interpolation=cv2.INTER_LINEAR).ravel()

        coarse = up(tb.bilinear(tb.coarse, p_lo[:, 0], p_lo[:, 1], 160.0))
        cloud = up(1.0 - light.cloud_shadow * _smoothstep01(tb.bilinear(tb.cloud, p_lo[:, 0], p_lo[:, 1], 1500.0) * 0.8 + 0.3))
        alb = _albedo(tb, p, nrm, hits.class_id, hits.material, hits.geometry, hits.instance, dirs, sun, (coarse,))
        lam = np.clip(nrm[:, 0] * sun[0] + nrm[:, 1] * sun[1] + nrm[:, 2] * sun[2], 0.0, 1.0)
        if light.shadows:
            ter = np.nonzero(hits.geometry == Geometry.TERRAIN)[0]
            if len(ter):
                lit = world.terrain_shadow(sun)
                gx = (p[ter, 0] - world.x0) / world.resolution_m - 0.5
                gy = (p[ter, 1] - world.y0) / world.resolution_m - 0.5
                lam[ter] *= _bilinear_clamped(lit, gx, gy)
        gain = light.brightness * exposure * 1.25
        shade = (light.ambient + (1.0 - light.ambient) * lam) * cloud * gain
        water = hits.class_id == WATER
        if water.any():
            shade = np.where(water, np.maximum(shade, 0.6 * gain), shade)
        rgb = alb * (shade * self._vignette)[:, None]
        miss = np.nonzero(~hit)[0]
        if len(miss):
            up = np.clip(-dirs[miss, 2], 0.0, 1.0)[:, None]
            rgb[miss] = (np.array([0.80, 0.85, 0.92]) * (1 - up) + np.array([0.35, 0.55, 0.85]) * up) * light.brightness
        img = rgb.reshape(H, W, 3) * 255.0
        if self.noise_std > 0:
            # a window into a pre-drawn noise buffer, placed by (seed, stamp_ns)
            off = int(stream_rng(self.seed, f"camera-{int(stamp_ns)}").integers(0, len(self._noise) - img.size))
            img += self._noise[off:off + img.size].reshape(H, W, 3)
        img = np.clip(img + 0.5, 0, 255).astype(np.uint8)
        return img, hits, p


def _smoothstep01(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _bilinear_clamped(img: np.ndarray, gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
    return remap_points(img, np.asarray(gx, np.float32).reshape(1, -1), np.asarray(gy, np.float32).reshape(1, -1),
                         cv2.BORDER_REPLICATE)
