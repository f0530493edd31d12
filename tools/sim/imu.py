"""IMU model: accelerometer (specific force) and gyro with white noise and bias random walk.

The IMU sits at the body origin with axes = body FLU. Given the true trajectory at the sample
times (attitude, body angular rate, map acceleration) it returns what an IMU would read:

    f_body = R_map_body^T (a_map - g_map) + b_a + n_a,   g_map = (0, 0, -g)
    w_body = omega_body + b_g + n_g

so at rest it reads +g on body z (up) and zero rate. Noise follows the usual continuous-time
densities (Kalibr/PX4 convention): white noise std = density / sqrt(dt), bias random walk
b += rw * sqrt(dt) * N(0, 1) per sample. State (biases, last time) lives in the object and the
noise comes from a seeded numpy Generator, so a run is reproducible from its seed.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .scenario import ImuConfig, stream_rng

logger = logging.getLogger(__name__)


class ImuError(ValueError):
    """Bad IMU input: wrong shapes, NaN, or times that do not increase."""


@dataclass
class ImuSamples:
    """N IMU samples."""

    stamp_ns: np.ndarray  # (N,) int64 sample times, ns
    accel_mps2: np.ndarray  # (N,3) float64 specific force, body FLU, m/s^2
    gyro_radps: np.ndarray  # (N,3) float64 angular rate, body FLU, rad/s
    frame_id: str = "body"

    def __len__(self) -> int:
        return len(self.stamp_ns)


class Imu:
    """Stateful IMU simulator; see the module docstring for the model.

    rate_hz: nominal sample rate (used for the first sample's dt and `sample_times`).
    *_noise_density, *_random_walk: continuous-time densities; *_bias_init: std of turn-on bias.
    """

    def __init__(
        self,
        rate_hz: float = 200.0,
        gravity_mps2: float = 9.80665,
        accel_noise_density: float = 4.0e-3,
        accel_random_walk: float = 6.0e-3,
        accel_bias_init_mps2: float = 0.02,
        gyro_noise_density: float = 3.39e-4,
        gyro_random_walk: float = 3.88e-5,
        gyro_bias_init_radps: float = 1.0e-3,
        frame_id: str = "body",
        seed: int = 0,
    ) -> None:
        if rate_hz <= 0 or gravity_mps2 <= 0:
            raise ImuError("rate_hz and gravity_mps2 must be positive")
        self.rate_hz = float(rate_hz)
        self.gravity_mps2 = float(gravity_mps2)
        self.accel_noise_density, self.accel_random_walk = float(accel_noise_density), float(accel_random_walk)
        self.gyro_noise_density, self.gyro_random_walk = float(gyro_noise_density), float(gyro_random_walk)
        self.frame_id = frame_id
        self._rng = stream_rng(seed, "imu")
        self.bias_accel_mps2 = self._rng.standard_normal(3) * accel_bias_init_mps2
        self.bias_gyro_radps = self._rng.standard_normal(3) * gyro_bias_init_radps
        self._last_ns: int | None = None

    @classmethod
    def from_config(cls, cfg: ImuConfig, seed: int = 0) -> Imu:
        return cls(cfg.rate_hz, cfg.gravity_mps2, cfg.accel_noise_density, cfg.accel_random_walk,
                   cfg.accel_bias_init_mps2, cfg.gyro_noise_density, cfg.gyro_random_walk, cfg.gyro_bias_init_radps,
                   cfg.frame_id, seed)

    @property
    def period_ns(self) -> int:
        return int(round(1e9 / self.rate_hz))

    def sample_times(self, t0_ns: int, t1_ns: int) -> np.ndarray:
        """(N,) int64 sample times on the rate grid (multiples of the period) in [t0_ns, t1_ns)."""
        p = self.period_ns
        first = -(-int(t0_ns) // p) * p
        return np.arange(first, int(t1_ns), p, dtype=np.int64)

    def sample(self, t_ns: Any, R_map_body: Any, omega_body_radps: Any, accel_map_mps2: Any) -> ImuSamples:
        """Readings at the given times from the true motion; advances the bias state.

        t_ns: int or (N,) int64 ns, strictly increasing and after the previous call's last time.
        R_map_body: (3,3) or (N,3,3) float, body -> map rotation.
        omega_body_radps: (3,) or (N,3) float, true angular rate in body FLU, rad/s.
        accel_map_mps2: (3,) or (N,3) float, true acceleration of the body origin in map, m/s^2
        (zero at rest; gravity is added here).
        """
        t = np.atleast_1d(np.asarray(t_ns, dtype=np.int64))
        N = len(t)
        R = np.asarray(R_map_body, dtype=np.float64).reshape(-1, 3, 3)
        w = np.asarray(omega_body_radps, dtype=np.float64).reshape(-1, 3)
        a = np.asarray(accel_map_mps2, dtype=np.float64).reshape(-1, 3)
        if N == 0:
            raise ImuError("no sample times")
        for name, arr in (("R_map_body", R), ("omega_body_radps", w), ("accel_map_mps2", a)):
            if len(arr) not in (1, N):
                raise ImuError(f"{name} has {len(arr)} rows for {N} times")
            if not np.isfinite(arr).all():
                raise ImuError(f"{name} contains NaN or inf")
        R, w, a = (np.broadcast_to(x, (N,) + x.shape[1:]) for x in (R, w, a))
        prev = self._last_ns if self._last_ns is not None else int(t[0]) - self.period_ns
        dt = np.diff(np.concatenate([[prev], t])).astype(np.float64) * 1e-9
        if (dt <= 0).any():
            raise ImuError("IMU sample times must increase strictly (and continue after the last call)")
        sq = np.sqrt(dt)[:, None]
        rng = self._rng
        # bias random walk (the bias of sample k includes the step into it)
        ba = self.bias_accel_mps2 + np.cumsum(rng.standard_normal((N, 3)) * self.accel_random_walk * sq, axis=0)
        bg = self.bias_gyro_radps + np.cumsum(rng.standard_normal((N, 3)) * self.gyro_random_walk * sq, axis=0)
        na = rng.standard_normal((N, 3)) * (self.accel_noise_density / sq)
        ng = rng.standard_normal((N, 3)) * (self.gyro_noise_density / sq)
        g_map = np.array([0.0, 0.0, -self.gravity_mps2])
        f_body = np.einsum("nji,nj->ni", R, a - g_map)  # R^T (a - g)
        self.bias_accel_mps2, self.bias_gyro_radps = ba[-1].copy(), bg[-1].copy()
        self._last_ns = int(t[-1])
        return ImuSamples(t.copy(), f_body + ba + na, w + bg + ng, self.frame_id)


def truth_from_poses(t_ns: np.ndarray, T_map_body: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """True IMU inputs from a sampled pose trajectory by finite differences.

    t_ns: (N,) int64 ns, increasing, N >= 3. T_map_body: (N,4,4) float poses.
    Returns (R_map_body (N,3,3), omega_body_radps (N,3), accel_map_mps2 (N,3)); rates and
    accelerations use central differences (one-sided at the ends).
    """
    t = np.asarray(t_ns, dtype=np.float64) * 1e-9
    T = np.asarray(T_map_body, dtype=np.float64)
    if len(t) < 3 or T.shape != (len(t), 4, 4):
        raise ImuError("need N >= 3 times and (N,4,4) poses")
    R = T[:, :3, :3]
    p = T[:, :3, 3]
    v = np.gradient(p, t, axis=0)
    acc = np.gradient(v, t, axis=0)
    # omega from R_k^T R_{k+1} = exp([w] dt) (log map), centred between samples, then averaged
    dR = np.einsum("nji,njk->nik", R[:-1], R[1:])
    cos = np.clip((np.trace(dR, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)
    ang = np.arccos(cos)
    vee = np.stack([dR[:, 2, 1] - dR[:, 1, 2], dR[:, 0, 2] - dR[:, 2, 0], dR[:, 1, 0] - dR[:, 0, 1]], axis=1)
    scale = np.where(ang > 1e-9, ang / (2 * np.sin(np.maximum(ang, 1e-12))), 0.5)
    w_mid = vee * scale[:, None] / np.diff(t)[:, None]
    omega = np.empty_like(p)
    omega[0], omega[-1] = w_mid[0], w_mid[-1]
    omega[1:-1] = 0.5 * (w_mid[:-1] + w_mid[1:])
    return R, omega, acc


def gravity_check(samples: ImuSamples, gravity_mps2: float = 9.80665) -> float:
    """|mean specific force| - g over the samples, m/s^2 (a quick at-rest sanity metric)."""
    return float(np.linalg.norm(samples.accel_mps2.mean(axis=0)) - gravity_mps2) if len(samples) else math.nan
