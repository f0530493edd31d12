"""Spinning hemispherical LiDAR like a RoboSense Bpearl (32 beams, 360 x 90 deg, 10 Hz).

The sensor spins about its +z axis (the dome's axis); beam elevations run from the sensor's
equator (elevation_min_deg, default 0) to its pole (elevation_max_deg, default 90). Mounted
with the dome down (default roll 180 deg) it sees everything below the vehicle down to the
horizon. Column k of a sweep fires at time offset k / (n_columns * rate_hz) after the sweep
start, with the sensor pose at that moment, so vehicle motion distorts the sweep the way it
does on a real spinning sensor; points are reported in the sensor frame at their own firing
time (what a driver gives), and a consumer deskews them with the per-point time offsets.

Azimuth of column k: 2*pi*k / n_columns, counter-clockwise about sensor +z from sensor +x.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from shared_schema.classes import NUM_CLASSES, WATER

from .scenario import LidarConfig, MountConfig, stream_rng
from .world import SimWorld, make_pose

logger = logging.getLogger(__name__)

# diffuse reflectivity per class in the near infrared (0..1), index = class id
REFLECTIVITY = np.array([0.0, 0.22, 0.30, 0.45, 0.50, 0.03, 0.55, 0.35, 0.60, 0.40, 0.50], dtype=np.float32)
assert len(REFLECTIVITY) == NUM_CLASSES


class LidarError(ValueError):
    """Bad LiDAR parameters or poses."""


def mount_to_T_body_lidar(mount: MountConfig) -> np.ndarray:
    """(4,4) T_body_lidar from a mount config (rpy about body axes; roll 180 = dome down)."""
    return make_pose(mount.xyz_m, np.radians(mount.rpy_deg))


@dataclass
class LidarSweep:
    """One sweep; N = number of returns, ordered by firing time (column-major)."""

    stamp_ns: int  # time of the sweep start (first column), ns
    xyz_m: np.ndarray  # (N,3) float32, sensor frame at each point's firing time, metres
    intensity: np.ndarray  # (N,) float32, 0..255
    time_offset_s: np.ndarray  # (N,) float32 seconds after stamp_ns when the point was measured
    ring: np.ndarray  # (N,) uint16 beam index, 0 = lowest elevation (equator)
    column: np.ndarray  # (N,) uint16 azimuth column index
    label: np.ndarray  # (N,) uint8 ground-truth class of the surface hit (sim only)
    frame_id: str = "lidar"

    def __len__(self) -> int:
        return len(self.xyz_m)


PoseSource = Callable[[int], np.ndarray] | np.ndarray


class Lidar:
    """Ray-cast spinning LiDAR.

    n_beams, n_columns: rays per sweep = n_beams x n_columns. elevation_*_deg: beam elevations
    above the sensor's xy plane toward +z, evenly spaced, inclusive. rate_hz: sweeps per second.
    range_*_m: returns outside are dropped. range_noise_m: std of Gaussian range noise.
    water_return_probability: chance that a beam hitting water returns at all.
    T_body_lidar: (4,4) mount. seed: noise stream (a sweep is deterministic from (seed, stamp_ns)).
    """

    def __init__(
        self,
        n_beams: int = 32,
        n_columns: int = 1800,
        elevation_min_deg: float = 0.0,
        elevation_max_deg: float = 90.0,
        rate_hz: float = 10.0,
        range_min_m: float = 0.1,
        range_max_m: float = 100.0,
        range_noise_m: float = 0.03,
        intensity_noise: float = 3.0,
        water_return_probability: float = 0.05,
        T_body_lidar: np.ndarray | None = None,
        frame_id: str = "lidar",
        seed: int = 0,
    ) -> None:
        if n_beams < 1 or n_columns < 1 or rate_hz <= 0 or range_max_m <= range_min_m:
            raise LidarError("bad LiDAR parameters")
        self.n_beams, self.n_columns, self.rate_hz = int(n_beams), int(n_columns), float(rate_hz)
        self.range_min_m, self.range_max_m = float(range_min_m), float(range_max_m)
        self.range_noise_m, self.intensity_noise = float(range_noise_m), float(intensity_noise)
        self.water_return_probability = float(water_return_probability)
        self.T_body_lidar = mount_to_T_body_lidar(LidarConfig().mount) if T_body_lidar is None else np.asarray(
            T_body_lidar, dtype=np.float64)
        self.frame_id = frame_id
        self.seed = int(seed)
        self.elevations_rad = np.radians(np.linspace(elevation_min_deg, elevation_max_deg, self.n_beams))
        self.azimuths_rad = np.arange(self.n_columns) * (2 * math.pi / self.n_columns)
        ce, se = np.cos(self.elevations_rad), np.sin(self.elevations_rad)
        ca, sa = np.cos(self.azimuths_rad), np.sin(self.azimuths_rad)
        # (C, B, 3) unit beam directions in the sensor frame
        self.dirs_lidar = np.stack(
            [ca[:, None] * ce[None, :], sa[:, None] * ce[None, :], np.broadcast_to(se, (self.n_columns, self.n_beams))],
            axis=-1,
        ).astype(np.float32)

    @classmethod
    def from_config(cls, cfg: LidarConfig, seed: int = 0) -> Lidar:
        return cls(cfg.n_beams, cfg.n_columns, cfg.elevation_min_deg, cfg.elevation_max_deg, cfg.rate_hz,
                   cfg.range_min_m, cfg.range_max_m, cfg.range_noise_m, cfg.intensity_noise,
                   cfg.water_return_probability, mount_to_T_body_lidar(cfg.mount), cfg.frame_id, seed)

    @property
    def period_ns(self) -> int:
        return int(round(1e9 / self.rate_hz))

    def column_times_ns(self, stamp_ns: int) -> np.ndarray:
        """(C,) int64 firing time of each column of the sweep starting at stamp_ns."""
        return int(stamp_ns) + (np.arange(self.n_columns, dtype=np.int64) * self.period_ns) // self.n_columns

    def _column_poses(self, pose: Any, stamp_ns: int) -> np.ndarray:
        if callable(pose):
            poses = np.stack([np.asarray(pose(int(t)), dtype=np.float64) for t in self.column_times_ns(stamp_ns)])
        else:
            poses = np.asarray(pose, dtype=np.float64)
            if poses.shape == (4, 4):
                poses = np.broadcast_to(poses, (self.n_columns, 4, 4))
        if poses.shape != (self.n_columns, 4, 4):
            raise LidarError(f"poses must be (4,4) or ({self.n_columns},4,4), got {poses.shape}")
        if not np.isfinite(poses).all():
            raise LidarError("poses contain NaN or inf")
        return poses

    def render_from_body(self, world: SimWorld, T_map_body: PoseSource, stamp_ns: int = 0) -> LidarSweep:
        """`render` from vehicle poses (a (4,4), a (C,4,4) array or pose_at(t_ns) of T_map_body);
        the mount T_body_lidar is applied here."""
        if callable(T_map_body):
            fn = T_map_body
            return self.render(world, lambda t: np.asarray(fn(t), dtype=np.float64) @ self.T_body_lidar, stamp_ns)
        return self.render(world, np.asarray(T_map_body, dtype=np.float64) @ self.T_body_lidar, stamp_ns)

    def render(self, world: SimWorld, T_map_lidar: PoseSource, stamp_ns: int = 0) -> LidarSweep:
        """Simulate one sweep starting at stamp_ns.

        T_map_lidar: the sensor pose, one of: a (4,4) array (static sensor), a (C,4,4) array
        with one pose per column (see column_times_ns), or a callable pose_at(t_ns) -> (4,4)
        evaluated at every column's firing time (C calls; pass an array when that is slow).
        """
        poses = self._column_poses(T_map_lidar, stamp_ns)
        C, B = self.n_columns, self.n_beams
        R = poses[:, :3, :3].astype(np.float32)
        dl = self.dirs_lidar
        # d_map[c, b] = R[c] @ dl[c, b]
        d_map = (dl[..., 0:1] * R[:, None, :, 0] + dl[..., 1:2] * R[:, None, :, 1] + dl[..., 2:3] * R[:, None, :, 2])
        origins = np.broadcast_to(poses[:, None, :3, 3].astype(np.float32), (C, B, 3))
        t_col = self.column_times_ns(stamp_ns)
        t_ray = np.repeat(t_col, B)
        hits = world.cast(origins.reshape(-1, 3), d_map.reshape(-1, 3), t_ns=t_ray if world.walkers else int(stamp_ns),
                          unit_dirs=True)
        rng = stream_rng(self.seed, f"lidar-{int(stamp_ns)}")
        n = C * B
        noise = rng.standard_normal(n, dtype=np.float32) * self.range_noise_m
        u_keep = rng.random(n, dtype=np.float32)
        i_noise = rng.standard_normal(n, dtype=np.float32) * self.intensity_noise
        rng_m = hits.t_m + noise
        keep = hits.hit & (rng_m >= self.range_min_m) & (rng_m <= self.range_max_m)
        water = hits.class_id == WATER
        keep &= ~water | (u_keep < self.water_return_probability)
        idx = np.nonzero(keep)[0]
        r = rng_m[idx]
        dflat = dl.reshape(-1, 3)[idx]
        xyz = dflat * r[:, None]
        n_map = hits.normal[idx]
        dm = d_map.reshape(-1, 3)[idx]
        cos_inc = np.abs(n_map[:, 0] * dm[:, 0] + n_map[:, 1] * dm[:, 1] + n_map[:, 2] * dm[:, 2])
        inten = 255.0 * REFLECTIVITY[hits.class_id[idx]] * np.sqrt(cos_inc) + i_noise[idx]
        col = (idx // B).astype(np.uint16)
        ring = (idx % B).astype(np.uint16)
        t_off = ((t_col[col] - int(stamp_ns)) * 1e-9).astype(np.float32)
        return LidarSweep(
            stamp_ns=int(stamp_ns),
            xyz_m=xyz.astype(np.float32),
            intensity=np.clip(inten, 0.0, 255.0).astype(np.float32),
            time_offset_s=t_off,
            ring=ring,
            column=col,
            label=hits.class_id[idx],
            frame_id=self.frame_id,
        )
