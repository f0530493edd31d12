"""Multirotor dynamics core for the simulator (pure: numpy in, numpy out, no I/O, no clock).

What is modelled
----------------
- Rigid body translation: ``m a = R f_thrust + m g + F_drag + F_ground`` with a linear drag on the
  air-relative velocity (so wind pushes the vehicle), total thrust limited to
  ``thrust_to_weight * m * g`` and a first-order thrust (motor) lag.
- Attitude: not a full rotational rigid body but a first-order response of the attitude towards
  the commanded attitude (time constant ``tau_attitude_s``, body rates limited). The body rate that
  results is the angular velocity handed out as truth, so an IMU simulated from the truth is
  consistent with the attitude history.
- A PX4-like multicopter position controller: P on position -> velocity setpoint (limited),
  PID on velocity -> acceleration setpoint, acceleration -> thrust vector with vertical priority,
  tilt limit and thrust limit, thrust vector + yaw -> attitude setpoint (PX4 ``bodyzToAttitude``).
  Each setpoint axis may be NaN (not set), as in PX4's trajectory setpoint.
- Wind: mean + gusts (first-order Gauss-Markov per axis, a Dryden-like low-pass spectrum), seeded.
- GNSS-like position estimate: truth + random-walk bias + white noise held at the GNSS rate. The
  controller flies on the estimate (as PX4 flies on its EKF), the truth only goes to the caller.
- Ground contact with a callable ``ground_height(x_m, y_m) -> z_m``; touchdown events record the
  position, the tilt and the vertical speed at contact; at rest the vehicle sits on the terrain,
  aligned with its local slope.

Frames and conventions
----------------------
- ``map``: local level, z up, x east, y north (metres). ``body``: FLU (x forward, y left, z up).
- ``quat_map_body_xyzw`` rotates body vectors into map: ``v_map = R(q) v_body``.
- Yaw in map is measured from +x (east) counter-clockwise (so yaw 0 faces east).
- The body origin is the centre of gravity; the landing gear touches the ground ``gear_height_m``
  below it (along map z when level).
- True acceleration ``accel_map_m_s2`` is the finite difference of the velocity over the step, so
  the specific force an IMU measures is ``R^T (a - g)`` with ``g = (0, 0, -g0)``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

from shared_schema.rotation import quat_xyzw_to_rot

logger = logging.getLogger(__name__)

GRAVITY_M_S2 = 9.80665

GroundHeightFn = Callable[[float, float], float]


class VehicleInputError(ValueError):
    """A setpoint or parameter the core cannot use (non-finite where a value is required...)."""


# --------------------------------------------------------------------------------------------
# Small rotation helpers (xyzw quaternions, map <- body)
# --------------------------------------------------------------------------------------------


quat_to_rotmat = quat_xyzw_to_rot  # the shared helper (shared_schema.rotation)


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) of a rotation matrix.

    R: shape (3, 3), float, proper rotation.
    Returns shape (4,) float64 with w >= 0.
    """
    m00, m01, m02 = R[0]
    m10, m11, m12 = R[1]
    m20, m21, m22 = R[2]
    tr = m00 + m11 + m22
    if tr > 0.0:
        s = math.sqrt(tr + 1.0) * 2.0
        w, x, y, z = 0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s
    elif m00 > m11 and m00 > m22:
        s = math.sqrt(1.0 + m00 - m11 - m22) * 2.0
        w, x, y, z = (m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s
    elif m11 > m22:
        s = math.sqrt(1.0 + m11 - m00 - m22) * 2.0
        w, x, y, z = (m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s
    else:
        s = math.sqrt(1.0 + m22 - m00 - m11) * 2.0
        w, x, y, z = (m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s
    q = np.array([x, y, z, w], dtype=float)
    q /= np.linalg.norm(q)
    if q[3] < 0.0:
        q = -q
    return q


def quat_multiply(a_xyzw: np.ndarray, b_xyzw: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of two (x, y, z, w) quaternions; shape (4,) each."""
    ax, ay, az, aw = a_xyzw
    bx, by, bz, bw = b_xyzw
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def quat_from_rotvec(rv: np.ndarray) -> np.ndarray:
    """Quaternion (x, y, z, w) of a rotation vector ``rv`` (shape (3,), rad)."""
    angle = math.sqrt(float(rv[0] ** 2 + rv[1] ** 2 + rv[2] ** 2))
    if angle < 1e-12:
        return np.array([0.5 * rv[0], 0.5 * rv[1], 0.5 * rv[2], 1.0])
    s = math.sin(0.5 * angle) / angle
    return np.array([rv[0] * s, rv[1] * s, rv[2] * s, math.cos(0.5 * angle)])


def quat_to_rotvec(q_xyzw: np.ndarray) -> np.ndarray:
    """Rotation vector (shape (3,), rad, angle <= pi) of a quaternion (x, y, z, w)."""
    q = q_xyzw if q_xyzw[3] >= 0.0 else -q_xyzw
    v = q[:3]
    s = math.sqrt(float(v[0] ** 2 + v[1] ** 2 + v[2] ** 2))
    if s < 1e-12:
        return 2.0 * v
    angle = 2.0 * math.atan2(s, float(q[3]))
    return v * (angle / s)


def yaw_from_rotmat(R: np.ndarray) -> float:
    """Map-frame yaw (rad, from +x east, counter-clockwise) of the body x axis of ``R`` (3, 3)."""
    return math.atan2(float(R[1, 0]), float(R[0, 0]))


def attitude_from_body_z_and_yaw(body_z_map: np.ndarray, yaw_rad: float) -> np.ndarray:
    """Rotation map <- body whose z axis is ``body_z_map`` (unit, shape (3,)) and whose heading is
    ``yaw_rad`` (PX4 ``bodyzToAttitude``, written for FLU/ENU). Returns shape (3, 3)."""
    z_b = body_z_map / np.linalg.norm(body_z_map)
    y_c = np.array([-math.sin(yaw_rad), math.cos(yaw_rad), 0.0])
    x_b = np.cross(y_c, z_b)
    n = np.linalg.norm(x_b)
    if n < 1e-6:  # thrust horizontal along y_c: pick any x orthogonal to z
        x_b = np.array([math.cos(yaw_rad), math.sin(yaw_rad), 0.0])
        x_b -= z_b * float(x_b @ z_b)
        n = np.linalg.norm(x_b)
    x_b /= n
    y_b = np.cross(z_b, x_b)
    return np.column_stack([x_b, y_b, z_b])


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


# --------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MultirotorParams:
    """Physical parameters of the airframe (defaults: a 1.5 kg quadrotor, like the x500 class)."""

    mass_kg: float = 1.5
    thrust_to_weight: float = 2.0
    idle_thrust_frac: float = 0.05  # of max thrust, armed, landed
    min_air_thrust_frac: float = 0.12  # of max thrust, in air (PX4 MPC_THR_MIN)
    drag_n_per_m_s: tuple[float, float, float] = (0.30, 0.30, 0.45)  # linear drag per map axis
    tau_attitude_s: float = 0.08
    tau_thrust_s: float = 0.03
    max_tilt_rate_rad_s: float = 4.0
    max_yaw_rate_rad_s: float = math.radians(60.0)
    gear_height_m: float = 0.15  # body origin (CoG) above the gear contact points
    gravity_m_s2: float = GRAVITY_M_S2

    @property
    def max_thrust_n(self) -> float:
        return self.thrust_to_weight * self.mass_kg * self.gravity_m_s2


@dataclass(frozen=True)
class ControllerGains:
    """PX4-like multicopter position controller gains and limits (PX4 parameter in brackets)."""

    xy_pos_p: float = 0.95  # [MPC_XY_P] 1/s
    z_pos_p: float = 1.0  # [MPC_Z_P] 1/s
    xy_vel_p: float = 1.8  # [MPC_XY_VEL_P_ACC] 1/s
    xy_vel_i: float = 0.4  # [MPC_XY_VEL_I_ACC] 1/s^2
    xy_vel_d: float = 0.2  # [MPC_XY_VEL_D_ACC] -
    z_vel_p: float = 4.0  # [MPC_Z_VEL_P_ACC]
    z_vel_i: float = 2.0  # [MPC_Z_VEL_I_ACC]
    z_vel_d: float = 0.0  # [MPC_Z_VEL_D_ACC]
    tilt_max_rad: float = math.radians(35.0)  # [MPC_TILTMAX_AIR]
    xy_vel_max_m_s: float = 12.0  # [MPC_XY_VEL_MAX]
    z_vel_max_up_m_s: float = 3.0  # [MPC_Z_VEL_MAX_UP]
    z_vel_max_dn_m_s: float = 1.5  # [MPC_Z_VEL_MAX_DN]
    xy_acc_max_m_s2: float = 5.0  # slew limit of the velocity setpoint [MPC_ACC_HOR_MAX]
    z_acc_max_m_s2: float = 6.0  # [MPC_ACC_UP_MAX / MPC_ACC_DOWN_MAX]
    yaw_p: float = 2.8  # [MC_YAW_P] 1/s, yaw error -> yaw rate
    integrator_limit_m_s2: float = 4.0
    thr_xy_margin_frac: float = 0.3  # [MPC_THR_XY_MARG] horizontal thrust kept free of the vertical demand


@dataclass(frozen=True)
class GnssNoise:
    """GNSS-like position estimate errors. All zeros gives estimate == truth."""

    pos_random_walk_m_sqrt_s: tuple[float, float, float] = (0.02, 0.02, 0.04)
    pos_bias_tau_s: float = 300.0  # weak mean reversion of the walk (Gauss-Markov); inf -> pure walk
    pos_white_m: tuple[float, float, float] = (0.02, 0.02, 0.04)
    vel_white_m_s: float = 0.02
    update_rate_hz: float = 10.0

    @staticmethod
    def perfect() -> "GnssNoise":
        return GnssNoise((0.0, 0.0, 0.0), math.inf, (0.0, 0.0, 0.0), 0.0, 10.0)


@dataclass
class Setpoint:
    """Trajectory setpoint in map frame; any NaN component is 'not set' (PX4 semantics).

    position_map_m: shape (3,), m, map. velocity_map_m_s: shape (3,), m/s, map (feed-forward when
    the position of that axis is set). accel_map_m_s2: shape (3,), m/s^2, map feed-forward.
    yaw_rad: map yaw (from east, CCW); yaw_rate_rad_s: map yaw rate (CCW positive).
    max_speed_xy_m_s / max_speed_up_m_s / max_speed_down_m_s: optional tighter speed limits.
    """

    position_map_m: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    velocity_map_m_s: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    accel_map_m_s2: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    yaw_rad: float = math.nan
    yaw_rate_rad_s: float = math.nan
    max_speed_xy_m_s: float = math.nan
    max_speed_up_m_s: float = math.nan
    max_speed_down_m_s: float = math.nan

    @staticmethod
    def hold_position(position_map_m: np.ndarray, yaw_rad: float = math.nan) -> "Setpoint":
        return Setpoint(position_map_m=np.asarray(position_map_m, dtype=float).copy(), yaw_rad=yaw_rad)

    @staticmethod
    def velocity(velocity_map_m_s: np.ndarray, yaw_rad: float = math.nan) -> "Setpoint":
        return Setpoint(velocity_map_m_s=np.asarray(velocity_map_m_s, dtype=float).copy(), yaw_rad=yaw_rad)


@dataclass(frozen=True)
class VehicleTruth:
    """Ground-truth state at ``time_s`` (seconds of simulated time since construction).

    position_map_m (3,) m map, CoG; velocity_map_m_s (3,) m/s map; accel_map_m_s2 (3,) m/s^2 map
    (true kinematic acceleration, gravity not included); quat_map_body_xyzw (4,) map <- body FLU;
    omega_body_rad_s (3,) rad/s body FLU; wind_map_m_s (3,) m/s map; thrust_n total thrust along
    body z; on_ground: gear in contact with the terrain.
    """

    time_s: float
    position_map_m: np.ndarray
    velocity_map_m_s: np.ndarray
    accel_map_m_s2: np.ndarray
    quat_map_body_xyzw: np.ndarray
    omega_body_rad_s: np.ndarray
    wind_map_m_s: np.ndarray
    thrust_n: float
    on_ground: bool
    armed: bool

    def rotation_map_body(self) -> np.ndarray:
        """Shape (3, 3): v_map = R v_body."""
        return quat_to_rotmat(self.quat_map_body_xyzw)

    def specific_force_body_m_s2(self, gravity_m_s2: float = GRAVITY_M_S2) -> np.ndarray:
        """What an ideal accelerometer reads, shape (3,), m/s^2, body FLU: R^T (a - g)."""
        g = np.array([0.0, 0.0, -gravity_m_s2])
        return self.rotation_map_body().T @ (self.accel_map_m_s2 - g)


@dataclass(frozen=True)
class TouchdownEvent:
    """First contact of the gear with the ground after being airborne.

    position_map_m (3,) m map, CoG at contact; ground_z_m terrain height under it; tilt_rad angle
    between body z and map up; vertical_velocity_m_s map z velocity at contact (negative when
    descending); horizontal_speed_m_s ground speed at contact.
    """

    time_s: float
    position_map_m: np.ndarray
    ground_z_m: float
    tilt_rad: float
    vertical_velocity_m_s: float
    horizontal_speed_m_s: float


@dataclass(frozen=True)
class PositionEstimate:
    """GNSS/EKF-like estimate: position_map_m (3,) m map, velocity_map_m_s (3,) m/s map."""

    time_s: float
    position_map_m: np.ndarray
    velocity_map_m_s: np.ndarray


# --------------------------------------------------------------------------------------------
# Wind
# --------------------------------------------------------------------------------------------


class WindSource(Protocol):
    def step(self, dt_s: float) -> np.ndarray: ...


class WindModel:
    """Mean wind plus gusts: each axis a first-order Gauss-Markov process (a Dryden-like,
    first-order low-pass spectrum) with standard deviation ``gust_std_m_s`` and correlation time
    ``gust_tau_s``. Deterministic for a given ``seed``.

    mean_map_m_s: shape (3,), m/s, map (the air velocity: (3, 0, 0) blows towards east).
    gust_std_m_s: shape (3,) or scalar, m/s.
    """

    def __init__(
        self,
        mean_map_m_s=(0.0, 0.0, 0.0),
        gust_std_m_s=(0.0, 0.0, 0.0),
        gust_tau_s: float = 2.0,
        seed: int | np.random.Generator = 0,
    ) -> None:
        self.mean_map_m_s = np.asarray(mean_map_m_s, dtype=float).reshape(3)
        self.gust_std_m_s = np.broadcast_to(np.asarray(gust_std_m_s, dtype=float), (3,)).copy()
        if gust_tau_s <= 0.0 or not np.all(np.isfinite(self.mean_map_m_s)):
            raise VehicleInputError("wind: gust_tau_s must be > 0 and the mean finite")
        self.gust_tau_s = float(gust_tau_s)
        self._rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        # start in the stationary distribution
        self._gust = self._rng.standard_normal(3) * self.gust_std_m_s

    @property
    def velocity_map_m_s(self) -> np.ndarray:
        return self.mean_map_m_s + self._gust

    def step(self, dt_s: float) -> np.ndarray:
        """Advance by ``dt_s`` and return the wind velocity, shape (3,), m/s, map."""
        a = math.exp(-dt_s / self.gust_tau_s)
        self._gust = a * self._gust + math.sqrt(1.0 - a * a) * self.gust_std_m_s * self._rng.standard_normal(
            3
        )
        return self.mean_map_m_s + self._gust


class _NoWind:
    _zero = np.zeros(3)

    def step(self, dt_s: float) -> np.ndarray:
        return self._zero


# --------------------------------------------------------------------------------------------
# GNSS-like estimator
# --------------------------------------------------------------------------------------------


class GnssLikeEstimator:
    """Position/velocity estimate = truth + random-walk bias + white noise (held at GNSS rate)."""

    def __init__(self, noise: GnssNoise, rng: np.random.Generator) -> None:
        self.noise = noise
        self._rng = rng
        self._rw = np.asarray(noise.pos_random_walk_m_sqrt_s, dtype=float)
        self._white = np.asarray(noise.pos_white_m, dtype=float)
        self.bias_m = np.zeros(3)
        self._white_pos = np.zeros(3)
        self._white_vel = np.zeros(3)
        self._since_update_s = math.inf
        self._period_s = 1.0 / noise.update_rate_hz if noise.update_rate_hz > 0 else math.inf

    def step(self, dt_s: float) -> None:
        if np.any(self._rw > 0.0):
            tau = self.noise.pos_bias_tau_s
            decay = math.exp(-dt_s / tau) if math.isfinite(tau) else 1.0
            self.bias_m = decay * self.bias_m + self._rw * math.sqrt(dt_s) * self._rng.standard_normal(3)
        self._since_update_s += dt_s
        if self._since_update_s >= self._period_s:
            self._since_update_s = 0.0
            if np.any(self._white > 0.0):
                self._white_pos = self._white * self._rng.standard_normal(3)
            if self.noise.vel_white_m_s > 0.0:
                self._white_vel = self.noise.vel_white_m_s * self._rng.standard_normal(3)

    def estimate(self, pos_true: np.ndarray, vel_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return pos_true + self.bias_m + self._white_pos, vel_true + self._white_vel


# --------------------------------------------------------------------------------------------
# Position controller (PX4 mc_pos_control-like)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ControlOutput:
    """thrust_n: collective thrust command; R_sp: attitude setpoint map <- body (3, 3);
    yaw_rate_ff_rad_s: yaw rate feed-forward; idle: motors at ground idle."""

    thrust_n: float
    R_sp: np.ndarray
    yaw_rate_ff_rad_s: float
    idle: bool


class PositionController:
    """P position -> velocity setpoint, PID velocity -> acceleration, thrust vector with limits."""

    # Landed, the motors stay at idle unless the setpoint asks to climb faster than this (PX4's
    # takeoff detection), so estimate noise cannot make a landed vehicle hop.
    TAKEOFF_CLIMB_THRESHOLD_M_S = 0.3

    def __init__(self, params: MultirotorParams, gains: ControllerGains) -> None:
        self.p = params
        self.g = gains
        self.vel_int = np.zeros(3)
        self.vel_sp_prev: np.ndarray | None = None
        self.yaw_sp: float = math.nan
        self.last_vel_sp = np.zeros(3)
        self.last_acc_sp = np.zeros(3)

    def reset(self) -> None:
        self.vel_int[:] = 0.0
        self.vel_sp_prev = None
        self.yaw_sp = math.nan

    def update(
        self,
        sp: Setpoint,
        pos: np.ndarray,
        vel: np.ndarray,
        acc: np.ndarray,
        R: np.ndarray,
        on_ground: bool,
        dt_s: float,
    ) -> ControlOutput:
        g, p = self.g, self.p
        yaw_now = yaw_from_rotmat(R)

        # 1. Position P -> velocity setpoint (per axis; velocity feed-forward where given).
        vel_sp = np.zeros(3)
        kp = (g.xy_pos_p, g.xy_pos_p, g.z_pos_p)
        for i in range(3):
            has_pos = math.isfinite(sp.position_map_m[i])
            has_vel = math.isfinite(sp.velocity_map_m_s[i])
            v = 0.0
            if has_pos:
                v += kp[i] * (sp.position_map_m[i] - pos[i])
            if has_vel:
                v += sp.velocity_map_m_s[i]
            vel_sp[i] = v
        # Speed limits (setpoint may tighten them).
        vxy_max = g.xy_vel_max_m_s
        if math.isfinite(sp.max_speed_xy_m_s):
            vxy_max = min(vxy_max, max(sp.max_speed_xy_m_s, 0.0))
        vup = (
            g.z_vel_max_up_m_s
            if not math.isfinite(sp.max_speed_up_m_s)
            else min(g.z_vel_max_up_m_s, sp.max_speed_up_m_s)
        )
        vdn = (
            g.z_vel_max_dn_m_s
            if not math.isfinite(sp.max_speed_down_m_s)
            else min(g.z_vel_max_dn_m_s, sp.max_speed_down_m_s)
        )
        sxy = math.hypot(vel_sp[0], vel_sp[1])
        if sxy > vxy_max:
            vel_sp[:2] *= vxy_max / sxy
        vel_sp[2] = min(max(vel_sp[2], -vdn), vup)
        climb_demand_m_s = float(vel_sp[2])
        # Slew-rate limit (a crude stand-in for PX4's jerk-limited trajectory generator).
        if self.vel_sp_prev is not None:
            dv = vel_sp - self.vel_sp_prev
            dxy_max = g.xy_acc_max_m_s2 * dt_s
            nxy = math.hypot(dv[0], dv[1])
            if nxy > dxy_max:
                dv[:2] *= dxy_max / nxy
            dz_max = g.z_acc_max_m_s2 * dt_s
            dv[2] = min(max(dv[2], -dz_max), dz_max)
            vel_sp = self.vel_sp_prev + dv
        self.vel_sp_prev = vel_sp.copy()
        self.last_vel_sp = vel_sp

        # Yaw setpoint: explicit yaw, or integrate yaw rate, or hold the current yaw.
        yaw_rate_ff = 0.0
        if math.isfinite(sp.yaw_rad):
            self.yaw_sp = float(sp.yaw_rad)
        elif math.isfinite(sp.yaw_rate_rad_s):
            base = self.yaw_sp if math.isfinite(self.yaw_sp) else yaw_now
            yaw_rate_ff = float(np.clip(sp.yaw_rate_rad_s, -p.max_yaw_rate_rad_s, p.max_yaw_rate_rad_s))
            self.yaw_sp = _wrap_pi(base + yaw_rate_ff * dt_s)
        elif not math.isfinite(self.yaw_sp):
            self.yaw_sp = yaw_now

        # Ground idle: landed and not asked to climb -> motors idle, integrators reset.
        if (
            on_ground
            and climb_demand_m_s <= self.TAKEOFF_CLIMB_THRESHOLD_M_S
            and not (math.isfinite(sp.accel_map_m_s2[2]) and sp.accel_map_m_s2[2] > 0.0)
        ):
            self.vel_int[:] = 0.0
            self.vel_sp_prev = np.zeros(3)
            self.yaw_sp = yaw_now
            return ControlOutput(p.idle_thrust_frac * p.max_thrust_n, R, 0.0, True)

        # 2. Velocity PID -> acceleration setpoint.
        err = vel_sp - vel
        kpv = np.array([g.xy_vel_p, g.xy_vel_p, g.z_vel_p])
        kiv = np.array([g.xy_vel_i, g.xy_vel_i, g.z_vel_i])
        kdv = np.array([g.xy_vel_d, g.xy_vel_d, g.z_vel_d])
        acc_sp = kpv * err + self.vel_int - kdv * acc
        ff = np.where(np.isfinite(sp.accel_map_m_s2), sp.accel_map_m_s2, 0.0)
        acc_sp = acc_sp + ff
        self.last_acc_sp = acc_sp

        # 3. Acceleration -> thrust vector with vertical priority, thrust and tilt limits.
        m, g0, t_max = p.mass_kg, p.gravity_m_s2, p.max_thrust_n
        t_min = p.min_air_thrust_frac * t_max
        txy_des = m * acc_sp[:2]
        nxy = math.hypot(txy_des[0], txy_des[1])
        margin = min(nxy, g.thr_xy_margin_frac * t_max)
        tz_des = m * (g0 + acc_sp[2])
        tz = min(max(tz_des, t_min), math.sqrt(t_max * t_max - margin * margin))
        sat_z = tz != tz_des
        txy_max = min(tz * math.tan(g.tilt_max_rad), math.sqrt(max(t_max * t_max - tz * tz, 0.0)))
        sat_xy = nxy > txy_max
        txy = txy_des * (txy_max / nxy) if sat_xy else txy_des
        thrust_vec = np.array([txy[0], txy[1], tz])

        # Integrate with anti-windup (no integration into a saturated direction).
        i_xy = kiv[:2] * err[:2] * dt_s
        if not sat_xy:
            self.vel_int[:2] += i_xy
        i_z = kiv[2] * err[2] * dt_s
        if not (sat_z and np.sign(i_z) == np.sign(tz_des - tz)):
            self.vel_int[2] += i_z
        np.clip(self.vel_int, -g.integrator_limit_m_s2, g.integrator_limit_m_s2, out=self.vel_int)

        # 4. Thrust vector + yaw -> attitude setpoint; collective = projection on current body z.
        t_norm = float(np.linalg.norm(thrust_vec))
        body_z_sp = thrust_vec / t_norm
        R_sp = attitude_from_body_z_and_yaw(body_z_sp, self.yaw_sp)
        thrust = float(thrust_vec @ R[:, 2])
        thrust = min(max(thrust, t_min), t_max)
        return ControlOutput(thrust, R_sp, yaw_rate_ff, False)


# --------------------------------------------------------------------------------------------
# The vehicle
# --------------------------------------------------------------------------------------------


class MultirotorSim:
    """Multirotor with a PX4-like position controller, GNSS-like estimate, wind and ground contact.

    ground_height: callable (x_m, y_m) -> terrain z_m in map frame.
    ground_ceiling: optional callable (x_m, y_m) -> an upper bound of ground_height there; a step
        in the air whose gear is above it skips the exact ground_height (the contact test's
        answer is the same).
    initial_xy_map_m: shape (2,), m, map; the vehicle starts at rest on the ground there.
    initial_yaw_rad: map yaw (from east, CCW).
    seed: an int or a ``numpy.random.Generator`` for the estimator noise (the wind has its own).
    """

    def __init__(
        self,
        ground_height: GroundHeightFn,
        params: MultirotorParams | None = None,
        gains: ControllerGains | None = None,
        gnss: GnssNoise | None = None,
        wind: WindSource | None = None,
        seed: int | np.random.Generator = 0,
        initial_xy_map_m=(0.0, 0.0),
        initial_yaw_rad: float = 0.0,
        ground_ceiling: GroundHeightFn | None = None,
    ) -> None:
        self.params = params or MultirotorParams()
        self.gains = gains or ControllerGains()
        self.ground_height = ground_height
        self.ground_ceiling = ground_ceiling
        self.wind = wind if wind is not None else _NoWind()
        self._rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        self.estimator = GnssLikeEstimator(gnss or GnssNoise(), self._rng)
        self.controller = PositionController(self.params, self.gains)

        x0, y0 = (float(v) for v in initial_xy_map_m)
        z0 = self._ground_z(x0, y0) + self.params.gear_height_m
        self.time_s = 0.0
        self.pos = np.array([x0, y0, z0])
        self.vel = np.zeros(3)
        self.acc = np.zeros(3)
        self.R = self._rest_attitude(x0, y0, initial_yaw_rad)
        self.omega_body = np.zeros(3)
        self.thrust_n = 0.0
        self.wind_now = np.zeros(3)
        self.on_ground = True
        self.armed = False
        self.setpoint = Setpoint()
        self.touchdowns: list[TouchdownEvent] = []
        self.last_control: ControlOutput | None = None
        self.dropped_setpoints = 0
        self._ground_contact_s = 0.0  # time continuously in contact

    # ---- inputs -----------------------------------------------------------------------------

    def set_armed(self, armed: bool) -> None:
        """Arm (motors idle/controlled) or disarm (no thrust, controller reset)."""
        if armed and not self.armed:
            self.controller.reset()
        self.armed = bool(armed)
        if not self.armed:
            self.controller.reset()

    def set_setpoint(self, sp: Setpoint) -> bool:
        """Use ``sp`` from the next step on. Returns False (and counts) when it is unusable:
        wrong shapes, infinities, or nothing set at all."""
        try:
            pos = np.asarray(sp.position_map_m, dtype=float).reshape(3)
            vel = np.asarray(sp.velocity_map_m_s, dtype=float).reshape(3)
            acc = np.asarray(sp.accel_map_m_s2, dtype=float).reshape(3)
        except (ValueError, TypeError):
            self.dropped_setpoints += 1
            return False
        arrays = np.concatenate([pos, vel, acc, [sp.yaw_rad, sp.yaw_rate_rad_s]])
        if np.any(np.isinf(arrays)) or not np.any(np.isfinite(np.concatenate([pos, vel, acc]))):
            self.dropped_setpoints += 1
            return False
        self.setpoint = Setpoint(
            pos.copy(),
            vel.copy(),
            acc.copy(),
            float(sp.yaw_rad),
            float(sp.yaw_rate_rad_s),
            float(sp.max_speed_xy_m_s),
            float(sp.max_speed_up_m_s),
            float(sp.max_speed_down_m_s),
        )
        return True

    def set_gains(self, gains: ControllerGains) -> None:
        """Replace the controller gains and limits (e.g. after a PX4 parameter change)."""
        self.gains = gains
        self.controller.g = gains

    # ---- outputs ----------------------------------------------------------------------------

    def truth(self) -> VehicleTruth:
        return VehicleTruth(
            time_s=self.time_s,
            position_map_m=self.pos.copy(),
            velocity_map_m_s=self.vel.copy(),
            accel_map_m_s2=self.acc.copy(),
            quat_map_body_xyzw=rotmat_to_quat(self.R),
            omega_body_rad_s=self.omega_body.copy(),
            wind_map_m_s=np.array(self.wind_now, dtype=float),
            thrust_n=self.thrust_n,
            on_ground=self.on_ground,
            armed=self.armed,
        )

    def estimate(self) -> PositionEstimate:
        p, v = self.estimator.estimate(self.pos, self.vel)
        return PositionEstimate(self.time_s, p, v)

    def ground_z_below(self) -> float:
        """Terrain height (m, map z) under the current position."""
        return self._ground_z(self.pos[0], self.pos[1])

    def height_above_ground_m(self) -> float:
        """Height of the gear above the terrain under the vehicle (m)."""
        return float(self.pos[2] - self.params.gear_height_m - self.ground_z_below())

    @property
    def ground_contact_s(self) -> float:
        """How long the gear has been continuously on the ground (s); 0 when airborne."""
        return self._ground_contact_s

    @property
    def at_rest(self) -> bool:
        """On the ground and not pushing off (motors off or idle)."""
        return self.on_ground and (
            not self.armed or (self.last_control is not None and self.last_control.idle)
        )

    @property
    def yaw_rad(self) -> float:
        return yaw_from_rotmat(self.R)

    # ---- integration ------------------------------------------------------------------------

    def step(self, dt_s: float) -> None:
        """Advance the simulation by ``dt_s`` seconds (use a fixed step, e.g. 1/250 s)."""
        if not (dt_s > 0.0 and math.isfinite(dt_s)):
            raise VehicleInputError(f"dt_s must be positive and finite, got {dt_s!r}")
        p = self.params
        self.wind_now = self.wind.step(dt_s)
        self.estimator.step(dt_s)
        pos_est, vel_est = self.estimator.estimate(self.pos, self.vel)

        # Controller -> thrust command and attitude setpoint.
        if self.armed:
            ctrl = self.controller.update(
                self.setpoint, pos_est, vel_est, self.acc, self.R, self.on_ground, dt_s
            )
            thrust_cmd = ctrl.thrust_n
        else:
            ctrl = ControlOutput(0.0, self.R, 0.0, True)
            thrust_cmd = 0.0
        self.last_control = ctrl

        # Motor lag.
        a_t = 1.0 - math.exp(-dt_s / p.tau_thrust_s) if p.tau_thrust_s > 0 else 1.0
        self.thrust_n += a_t * (thrust_cmd - self.thrust_n)

        vel_before = self.vel.copy()
        if self.on_ground:
            self._step_on_ground(ctrl, dt_s)
        if not self.on_ground:
            self._step_in_air(ctrl, dt_s)
        self.acc = (self.vel - vel_before) / dt_s
        self.time_s += dt_s

    def _step_attitude(self, ctrl: ControlOutput, dt_s: float) -> None:
        p = self.params
        # Error rotation in body frame: R_err = R^T R_sp; first-order: omega = rotvec / tau.
        q_err = rotmat_to_quat(self.R.T @ ctrl.R_sp)
        e = quat_to_rotvec(q_err)
        omega = e / p.tau_attitude_s
        omega[2] += ctrl.yaw_rate_ff_rad_s * float(self.R[2, 2])
        n_rp = math.hypot(omega[0], omega[1])
        if n_rp > p.max_tilt_rate_rad_s:
            omega[:2] *= p.max_tilt_rate_rad_s / n_rp
        omega[2] = min(max(omega[2], -p.max_yaw_rate_rad_s), p.max_yaw_rate_rad_s)
        self.omega_body = omega
        dR = quat_to_rotmat(quat_from_rotvec(omega * dt_s))
        R = self.R @ dR
        # re-orthonormalise
        u, _, vt = np.linalg.svd(R)
        self.R = u @ vt

    def _forces(self) -> np.ndarray:
        p = self.params
        f = self.R[:, 2] * self.thrust_n
        f = f + np.array([0.0, 0.0, -p.mass_kg * p.gravity_m_s2])
        f = f - np.asarray(p.drag_n_per_m_s) * (self.vel - self.wind_now)
        return f

    def _step_in_air(self, ctrl: ControlOutput, dt_s: float) -> None:
        p = self.params
        self._step_attitude(ctrl, dt_s)
        a = self._forces() / p.mass_kg
        self.vel = self.vel + a * dt_s
        self.pos = self.pos + self.vel * dt_s
        self._ground_contact_s = 0.0
        # Contact?
        if (self.ground_ceiling is not None
                and self.pos[2] - p.gear_height_m > self.ground_ceiling(float(self.pos[0]), float(self.pos[1]))):
            return  # nothing under the vehicle reaches the gear
        gz = self._ground_z(self.pos[0], self.pos[1])
        if self.pos[2] - p.gear_height_m <= gz:
            ev = TouchdownEvent(
                time_s=self.time_s + dt_s,
                position_map_m=np.array([self.pos[0], self.pos[1], gz + p.gear_height_m]),
                ground_z_m=gz,
                tilt_rad=math.acos(min(1.0, max(-1.0, float(self.R[2, 2])))),
                vertical_velocity_m_s=float(self.vel[2]),
                horizontal_speed_m_s=float(math.hypot(self.vel[0], self.vel[1])),
            )
            self.touchdowns.append(ev)
            logger.debug(
                "touchdown at %s, vz %.2f m/s, tilt %.1f deg",
                ev.position_map_m,
                ev.vertical_velocity_m_s,
                math.degrees(ev.tilt_rad),
            )
            self._settle_on_ground()

    def _step_on_ground(self, ctrl: ControlOutput, dt_s: float) -> None:
        p = self.params
        # Lift-off when the thrust (plus aerodynamic force) beats gravity along the vertical.
        f = self._forces()
        if self.armed and f[2] > 0.0 and not ctrl.idle:
            self.on_ground = False
            self._ground_contact_s = 0.0
            return
        # Resting: attitude may still track yaw if thrust is high, but friction holds it. Keep pose.
        self._ground_contact_s += dt_s
        self.vel = np.zeros(3)
        self.omega_body = np.zeros(3)
        gz = self._ground_z(self.pos[0], self.pos[1])
        self.pos[2] = gz + p.gear_height_m

    def _settle_on_ground(self) -> None:
        p = self.params
        gz = self._ground_z(self.pos[0], self.pos[1])
        self.pos[2] = gz + p.gear_height_m
        self.vel = np.zeros(3)
        self.omega_body = np.zeros(3)
        self.R = self._rest_attitude(self.pos[0], self.pos[1], yaw_from_rotmat(self.R))
        self.on_ground = True
        self._ground_contact_s = 0.0
        self.controller.vel_int[:] = 0.0

    def _ground_z(self, x: float, y: float) -> float:
        z = float(self.ground_height(float(x), float(y)))
        if not math.isfinite(z):
            raise VehicleInputError(f"ground_height({x:.2f}, {y:.2f}) returned {z!r}")
        return z

    def _rest_attitude(self, x: float, y: float, yaw_rad: float) -> np.ndarray:
        """Attitude of the vehicle resting on the local terrain slope with the given yaw."""
        h = 0.25
        dzdx = (self._ground_z(x + h, y) - self._ground_z(x - h, y)) / (2 * h)
        dzdy = (self._ground_z(x, y + h) - self._ground_z(x, y - h)) / (2 * h)
        n = np.array([-dzdx, -dzdy, 1.0])
        return attitude_from_body_z_and_yaw(n / np.linalg.norm(n), yaw_rad)
