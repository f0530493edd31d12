"""Synthetic sweeps of a downward dome LiDAR (the simulator's Bpearl geometry: 32 beams from the
sensor's equator to its axis, 1800 columns) over ground with an optional rock, for the close-look
tests. The ground: z = tan(slope) * x round the site plus a dome rock; ranges carry noise along
the ray, and the whole sweep a pose error (height, tilt) as a LIO pose would."""

from __future__ import annotations

import math

import numpy as np


def ground_z(x: np.ndarray, y: np.ndarray, site: np.ndarray, slope_deg: float = 0.0,
             rock: tuple[float, float, float, float] | None = None) -> np.ndarray:
    """Surface height; rock = (x, y, height m, radius m), a dome as the simulator's."""
    z = site[2] + math.tan(math.radians(slope_deg)) * (x - site[0])
    if rock is not None:
        rx, ry, h, r = rock
        d = np.hypot(x - rx, y - ry)
        z = z + h * np.clip(1.0 - (d / r) ** 2, 0.0, 1.0) ** 0.5
    return z


def ring_sweep(site: np.ndarray, height_m: float, rng: np.random.Generator, *, slope_deg: float = 0.0,
               rock: tuple[float, float, float, float] | None = None, offset_xy: tuple[float, float] = (0.0, 0.0),
               noise_m: float = 0.03, pose_dz_m: float = 0.0, pose_tilt_deg: float = 0.0,
               max_nadir_deg: float = 45.0) -> tuple[np.ndarray, np.ndarray]:
    """(points (N,3) map frame, sensor position (3,)) of one sweep from height_m above the site."""
    site = np.asarray(site, dtype=np.float64)
    sensor = np.array([site[0] + offset_xy[0], site[1] + offset_xy[1], site[2] + height_m])
    elev = np.linspace(0.0, 90.0, 32)
    nadir = np.radians(90.0 - elev)
    nadir = nadir[nadir <= math.radians(max_nadir_deg)]
    az = np.linspace(0.0, 2 * math.pi, 1800, endpoint=False)
    N, A = np.meshgrid(nadir, az, indexing="ij")
    d = np.stack([np.sin(N) * np.cos(A), np.sin(N) * np.sin(A), -np.cos(N)], axis=-1).reshape(-1, 3)
    t = np.full(d.shape[0], height_m) / np.maximum(-d[:, 2], 1e-6)
    for _ in range(6):  # march the range onto the surface
        p = sensor + t[:, None] * d
        gap = p[:, 2] - ground_z(p[:, 0], p[:, 1], site, slope_deg, rock)
        t = t + gap / np.maximum(-d[:, 2], 1e-6)
    t = t + rng.normal(0.0, noise_m, t.shape)
    p = sensor + t[:, None] * d
    # the sweep's pose error: a tilt about the sensor and a height offset
    a = math.radians(pose_tilt_deg)
    R = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    p = (p - sensor) @ R.T + sensor + np.array([0.0, 0.0, pose_dz_m])
    return p, sensor + np.array([0.0, 0.0, pose_dz_m])
