"""IMU buffer, static initialisation and error-state propagation (gravity-aligned map frame).

State (nominal): ``R_map_body``, ``p_map_m``, ``v_map_m_s``, gyro bias ``bg_rad_s`` and accel bias
``ba_m_s2`` (both body frame). Error state (15,): ``[dtheta_map, dp, dv, dbg, dba]`` with a *global*
rotation error ``R = exp(dtheta) R_hat``. Measurements: gyro (rad/s) and specific force (m/s^2) in the
body frame; at rest the accelerometer reads +g on the body's up axis.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from .geometry import rot_from_gravity, skew, so3_exp

logger = logging.getLogger(__name__)

NS = 1e-9


@dataclass
class ImuNoise:
    """Continuous-time IMU noise model used for the covariance propagation."""

    gyro_noise_rad_s_sqrt_hz: float = 2e-3
    accel_noise_m_s2_sqrt_hz: float = 2e-2
    gyro_bias_rw_rad_s2_sqrt_hz: float = 1e-4
    accel_bias_rw_m_s3_sqrt_hz: float = 1e-3


@dataclass
class NavState:
    """Nominal navigation state at ``stamp_ns``."""

    stamp_ns: int
    R_map_body: np.ndarray = field(default_factory=lambda: np.eye(3))
    p_map_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    v_map_m_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    bg_rad_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    ba_m_s2: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def copy(self) -> NavState:
        return NavState(
            int(self.stamp_ns),
            self.R_map_body.copy(),
            self.p_map_m.copy(),
            self.v_map_m_s.copy(),
            self.bg_rad_s.copy(),
            self.ba_m_s2.copy(),
        )

    def boxplus(self, dx: np.ndarray) -> NavState:
        """State moved by an error vector ``dx`` (15,) ``[dtheta_map, dp, dv, dbg, dba]``."""
        return NavState(
            self.stamp_ns,
            so3_exp(dx[0:3]) @ self.R_map_body,
            self.p_map_m + dx[3:6],
            self.v_map_m_s + dx[6:9],
            self.bg_rad_s + dx[9:12],
            self.ba_m_s2 + dx[12:15],
        )


@dataclass
class ImuTrajectory:
    """Piecewise-constant-input motion over a time window, for deskewing.

    Segment k starts at ``t_s[k]`` (float seconds, IMU clock, relative to ``t0_ns``) with pose
    ``R[k]`` (3,3 map<-body), ``p[k]`` (3, m), velocity ``v[k]`` (3, m/s, map), and holds the body rate
    ``w[k]`` (3, rad/s, body, bias-corrected) and map-frame acceleration ``a[k]`` (3, m/s^2, gravity
    removed) until ``t_s[k+1]``.
    """

    t0_ns: int
    t_s: np.ndarray
    R: np.ndarray
    p: np.ndarray
    v: np.ndarray
    w: np.ndarray
    a: np.ndarray


class ImuBuffer:
    """Time-ordered IMU samples (body frame). Out-of-order and non-finite samples are rejected."""

    def __init__(self) -> None:
        self._t: list[int] = []
        self._g: list[np.ndarray] = []
        self._a: list[np.ndarray] = []

    def __len__(self) -> int:
        return len(self._t)

    @property
    def last_stamp_ns(self) -> int | None:
        return self._t[-1] if self._t else None

    @property
    def first_stamp_ns(self) -> int | None:
        return self._t[0] if self._t else None

    def add(self, stamp_ns: int, gyro_rad_s: np.ndarray, accel_m_s2: np.ndarray) -> str | None:
        """Append a sample; returns None if kept, else the reason it was dropped."""
        g = np.asarray(gyro_rad_s, dtype=np.float64).reshape(-1)
        a = np.asarray(accel_m_s2, dtype=np.float64).reshape(-1)
        if g.shape != (3,) or a.shape != (3,):
            return "imu_bad_shape"
        if not (np.all(np.isfinite(g)) and np.all(np.isfinite(a))):
            return "imu_nonfinite"
        if self._t and stamp_ns <= self._t[-1]:
            return "imu_time_backwards"
        self._t.append(int(stamp_ns))
        self._g.append(g)
        self._a.append(a)
        return None

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(stamp_ns (M,) int64, gyro (M,3), accel (M,3))``."""
        if not self._t:
            return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3))
        return np.asarray(self._t, np.int64), np.asarray(self._g), np.asarray(self._a)

    def window(self, t_begin_ns: int, t_end_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Samples covering ``[t_begin_ns, t_end_ns]``: one before the start, all inside, one after."""
        t = np.asarray(self._t, np.int64)
        if t.size == 0:
            return self.arrays()
        i0 = max(int(np.searchsorted(t, t_begin_ns, side="right")) - 1, 0)
        i1 = min(int(np.searchsorted(t, t_end_ns, side="left")) + 1, t.size)
        return t[i0:i1], np.asarray(self._g[i0:i1]), np.asarray(self._a[i0:i1])

    def prune_before(self, t_ns: int) -> None:
        """Forget samples older than the last sample at or before ``t_ns``."""
        t = np.asarray(self._t, np.int64)
        k = int(np.searchsorted(t, t_ns, side="right")) - 1
        if k > 0:
            del self._t[:k], self._g[:k], self._a[:k]

    def clear(self) -> None:
        self._t.clear()
        self._g.clear()
        self._a.clear()


def static_init(
    stamps_ns: np.ndarray,
    gyro: np.ndarray,
    accel: np.ndarray,
    gravity_m_s2: float,
    R_map_body: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    """Attitude and biases from samples taken at rest.

    Returns ``(R_map_body (3,3), bg_rad_s (3,), ba_m_s2 (3,), was_static)``. Without a given attitude,
    roll and pitch come from the mean specific force (yaw = 0) and the accel bias is left at zero (it is
    not separable from tilt); with a given attitude, the accel bias is the mean minus the expected +g.
    """
    g_mean = gyro.mean(axis=0)
    a_mean = accel.mean(axis=0)
    was_static = bool(np.all(gyro.std(axis=0) < 0.05) and np.all(accel.std(axis=0) < 0.5))
    if R_map_body is None:
        R = rot_from_gravity(a_mean, 0.0)
        ba = np.zeros(3)
    else:
        R = np.asarray(R_map_body, dtype=np.float64)
        ba = a_mean - R.T @ np.array([0.0, 0.0, gravity_m_s2])
    return R, g_mean, ba, was_static


def propagate(
    state: NavState,
    P: np.ndarray,
    stamps_ns: np.ndarray,
    gyro: np.ndarray,
    accel: np.ndarray,
    t_end_ns: int,
    noise: ImuNoise,
    gravity_m_s2: float,
    gap_ns: int | None = None,
    gap_noise_scale: float = 10.0,
) -> tuple[NavState, np.ndarray, ImuTrajectory, int]:
    """Integrate from ``state.stamp_ns`` to ``t_end_ns`` (IMU clock).

    Inputs between samples are linearly interpolated and evaluated at each step's midpoint; outside the
    sample span the nearest sample is held (propagation "with the last sample").

    Args:
        stamps_ns: (M,) int64 ns, IMU sample times (sorted).
        gyro: (M,3) float64 rad/s, body frame.
        accel: (M,3) float64 m/s^2 specific force, body frame.
    Returns:
        ``(state at t_end, P (15,15), trajectory for deskew, longest input gap in ns)``; the gap counts
        the spans from the state time to the first sample and from the last sample to ``t_end``.
        Steps inside a hole longer than ``gap_ns`` between samples get ``gap_noise_scale`` times the
        gyro and accel noise: the inputs there are guessed, and the covariance says so.
    """
    t_a, t_b = int(state.stamp_ns), int(t_end_ns)
    inner = stamps_ns[(stamps_ns > t_a) & (stamps_ns < t_b)]
    knots = np.concatenate([[t_a], inner, [t_b]]).astype(np.int64)
    if stamps_ns.size:
        cover = np.concatenate([[t_a], stamps_ns[(stamps_ns >= t_a) & (stamps_ns <= t_b)], [t_b]])
        before = stamps_ns[stamps_ns <= t_a]
        after = stamps_ns[stamps_ns >= t_b]
        if before.size:
            cover[0] = before[-1]
        if after.size:
            cover[-1] = after[0]
        max_gap = int(np.max(np.diff(cover))) if cover.size > 1 else t_b - t_a
    else:
        max_gap = t_b - t_a
    n_seg = knots.size - 1
    mid = 0.5 * (knots[:-1] + knots[1:]).astype(np.float64)
    if stamps_ns.size:
        ts = stamps_ns.astype(np.float64)
        w_in = np.stack([np.interp(mid, ts, gyro[:, i]) for i in range(3)], axis=1)
        f_in = np.stack([np.interp(mid, ts, accel[:, i]) for i in range(3)], axis=1)
    else:
        w_in = np.zeros((n_seg, 3))
        f_in = np.tile(state.R_map_body.T @ np.array([0.0, 0.0, gravity_m_s2]) + state.ba_m_s2, (n_seg, 1))
    g_vec = np.array([0.0, 0.0, -gravity_m_s2])
    inflate = np.ones(n_seg)
    if gap_ns is not None:
        if stamps_ns.size:
            j = np.searchsorted(stamps_ns, mid, side="right")
            lo = np.where(j > 0, stamps_ns[np.maximum(j - 1, 0)], -np.inf)
            hi = np.where(j < stamps_ns.size, stamps_ns[np.minimum(j, stamps_ns.size - 1)], np.inf)
            inflate[(hi - lo) > gap_ns] = gap_noise_scale**2
        else:
            inflate[:] = gap_noise_scale**2

    R = state.R_map_body.copy()
    p = state.p_map_m.copy()
    v = state.v_map_m_s.copy()
    bg, ba = state.bg_rad_s, state.ba_m_s2
    P = P.copy()
    qg = noise.gyro_noise_rad_s_sqrt_hz**2
    qa = noise.accel_noise_m_s2_sqrt_hz**2
    qbg = noise.gyro_bias_rw_rad_s2_sqrt_hz**2
    qba = noise.accel_bias_rw_m_s3_sqrt_hz**2
    Rs = np.empty((n_seg, 3, 3))
    ps = np.empty((n_seg, 3))
    vs = np.empty((n_seg, 3))
    ws = w_in - bg
    acc = np.empty((n_seg, 3))
    F = np.eye(15)
    I3 = np.eye(3)
    for k in range(n_seg):
        dt = (knots[k + 1] - knots[k]) * NS
        f = f_in[k] - ba
        a = R @ f + g_vec
        Rs[k], ps[k], vs[k], acc[k] = R, p, v, a
        # covariance (global rotation error): dth' = -R dbg dt ; dv' = -[R f]x dth dt - R dba dt
        F[:] = np.eye(15)
        F[0:3, 9:12] = -R * dt
        F[3:6, 6:9] = I3 * dt
        F[6:9, 0:3] = -skew(R @ f) * dt
        F[6:9, 12:15] = -R * dt
        P = F @ P @ F.T
        P[0:3, 0:3] += inflate[k] * qg * dt * I3
        P[6:9, 6:9] += inflate[k] * qa * dt * I3
        P[9:12, 9:12] += qbg * dt * I3
        P[12:15, 12:15] += qba * dt * I3
        # nominal state
        p = p + v * dt + 0.5 * a * dt * dt
        v = v + a * dt
        R = R @ so3_exp(ws[k] * dt)
    # keep R orthonormal
    u, _, vt = np.linalg.svd(R)
    R = u @ vt
    P = 0.5 * (P + P.T)
    out = NavState(t_b, R, p, v, bg.copy(), ba.copy())
    traj = ImuTrajectory(
        t0_ns=t_a,
        t_s=(knots[:-1] - t_a) * NS,
        R=Rs,
        p=ps,
        v=vs,
        w=ws,
        a=acc,
    )
    return out, P, traj, max_gap
