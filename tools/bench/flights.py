"""Simulated UAV flights with ground truth for the LIO evaluation, rendered offline.

A flight is a world (a scenario of tools/sim) plus an analytic smooth trajectory. The trajectory
gives the body position as a smooth function of time (septic smoothsteps: continuous up to the
third derivative, so the attitude and angular rate are smooth too), the attitude from differential
flatness of a multirotor (body z along the thrust ``a + g``, heading from the yaw profile), the
angular rate and acceleration by central finite differences of those functions. Sweeps are rendered
with ``tools.sim.lidar.Lidar`` from one pose per column (the sensor moves during a sweep) and IMU
samples with ``tools.sim.imu.Imu`` from the true motion. Each flight starts with ``STATIC_S`` of
rest so the odometry can initialise its gravity and gyro bias.

    spec = FLIGHTS["descent_default"]
    fl = load_or_render(spec, cache_dir)          # cached as npz under cache_dir
    fl.sweeps(), fl.imu, fl.truth_T(stamps_ns)
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from tools.sim.imu import Imu
from tools.sim.lidar import Lidar, mount_to_T_body_lidar
from tools.sim.scenario import Scenario, load_scenario, parse_scenario
from tools.sim.world import SimWorld

logger = logging.getLogger(__name__)

STATIC_S = 1.0  # rest at the start of every flight (IMU initialisation)
G_M_S2 = 9.80665
CACHE_VERSION = 2
_H_S = 1e-3  # finite-difference step


class FlightError(ValueError):
    """Unknown flight, world or a cache file that does not match its spec."""


# ---------------------------------------------------------------------------------- profiles
def smooth7(tau: np.ndarray) -> np.ndarray:
    """Septic smoothstep 0 -> 1 on [0, 1] with zero 1st..3rd derivatives at both ends."""
    x = np.clip(tau, 0.0, 1.0)
    return x**4 * (35.0 - 84.0 * x + 70.0 * x**2 - 20.0 * x**3)


def _ramp(t: np.ndarray, t0: float, t1: float) -> np.ndarray:
    return smooth7((t - t0) / (t1 - t0))


def _cruise(t: np.ndarray, t0: float, t1: float, ramp_s: float) -> np.ndarray:
    """Distance (in units of cruise speed x s) of a move that accelerates over ramp_s, cruises and
    decelerates over ramp_s between t0 and t1: the integral of a smooth speed profile."""
    # speed profile: smooth7 up, 1, smooth7 down; integrated in closed form with the integral of
    # smooth7, I(x) = x^5 (7 - 14x + 10x^2 - 2.5x^3), I(1) = 1/2
    def i7(x: np.ndarray) -> np.ndarray:
        x = np.clip(x, 0.0, 1.0)
        return x**5 * (7.0 - 14.0 * x + 10.0 * x**2 - 2.5 * x**3)

    up = ramp_s * i7((t - t0) / ramp_s)
    flat = np.clip(t - (t0 + ramp_s), 0.0, (t1 - t0) - 2 * ramp_s)
    down_start = t1 - ramp_s
    xd = np.clip((t - down_start) / ramp_s, 0.0, 1.0)
    down = ramp_s * (xd - i7(xd))  # integral of (1 - smooth7)
    return up + flat + down


# ------------------------------------------------------------------------------- trajectory
@dataclass(frozen=True)
class FlightSpec:
    """One flight: its world, its manoeuvre and the sensor seeds."""

    name: str
    world: str  # "default", "random:<seed>" or "flat"
    manoeuvre: str  # descent | final | final_yaw | final_transit | approach | hover | yaw | aggressive | survey
    duration_s: float
    seed: int = 0
    world_size_m: float | None = None  # overrides the scenario's world size (small test worlds)
    n_columns: int | None = None  # overrides the LiDAR's columns (fast test sweeps)
    site_m: tuple[float, float] | None = None  # flown over this point (map frame: from the start, its yaw)
    # a steady wind's drag (m/s^2, map x/y) the vehicle leans against, with gusts of half of it
    # (0.13 and 0.29 Hz): tilt without a change of path, as the closed loop's 2 m/s wind gives
    wind_drag_m_s2: tuple[float, float] | None = None

    def key(self) -> str:
        d = {k: v for k, v in asdict(self).items()
             if not (k in ("site_m", "wind_drag_m_s2") and v is None)}  # older flights' keys hold
        blob = json.dumps({**d, "v": CACHE_VERSION}, sort_keys=True).encode()
        return f"{self.name}-{hashlib.sha1(blob).hexdigest()[:10]}"


class Trajectory:
    """Analytic body trajectory: ``rel_pos(t_s) -> (N,3)`` offsets from the start point (map axes)
    and ``yaw(t_s) -> (N,)`` rad; the start point is at ``origin_m`` (map frame)."""

    def __init__(
        self,
        origin_m: np.ndarray,
        rel_pos: Callable[[np.ndarray], np.ndarray],
        yaw: Callable[[np.ndarray], np.ndarray],
        yaw0_rad: float = 0.0,
        drag: Callable[[np.ndarray], np.ndarray] | None = None,
    ) -> None:
        self.origin_m = np.asarray(origin_m, np.float64)
        self._rel_pos = rel_pos
        self._yaw = yaw
        self.yaw0_rad = float(yaw0_rad)
        self._drag = drag  # (N,3) m/s^2 the wind's drag: the thrust leans against it, the path is the same

    def position(self, t_s: np.ndarray) -> np.ndarray:
        """(N,3) m, body origin in map at times t_s (N,) s."""
        return self.origin_m + self._rel_pos(np.atleast_1d(np.asarray(t_s, np.float64)))

    def accel(self, t_s: np.ndarray) -> np.ndarray:
        """(N,3) m/s^2, map frame (central second difference)."""
        t = np.atleast_1d(np.asarray(t_s, np.float64))
        h = _H_S
        return (self._rel_pos(t + h) - 2.0 * self._rel_pos(t) + self._rel_pos(t - h)) / (h * h)

    def rotation(self, t_s: np.ndarray) -> np.ndarray:
        """(N,3,3) R_map_body from differential flatness: body z along a + g, heading = yaw."""
        t = np.atleast_1d(np.asarray(t_s, np.float64))
        zb = self.accel(t) + np.array([0.0, 0.0, G_M_S2])
        if self._drag is not None:
            zb = zb - self._drag(t)
        zb /= np.linalg.norm(zb, axis=1, keepdims=True)
        psi = self.yaw0_rad + self._yaw(t)
        xc = np.stack([np.cos(psi), np.sin(psi), np.zeros_like(psi)], axis=1)
        yb = np.cross(zb, xc)
        yb /= np.linalg.norm(yb, axis=1, keepdims=True)
        xb = np.cross(yb, zb)
        return np.stack([xb, yb, zb], axis=2)

    def T_map_body(self, t_s: np.ndarray) -> np.ndarray:
        """(N,4,4) poses at t_s."""
        t = np.atleast_1d(np.asarray(t_s, np.float64))
        T = np.zeros((t.size, 4, 4))
        T[:, :3, :3] = self.rotation(t)
        T[:, :3, 3] = self.position(t)
        T[:, 3, 3] = 1.0
        return T

    def imu_truth(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(R_map_body (N,3,3), omega_body (N,3) rad/s, accel_map (N,3) m/s^2) at t_s."""
        t = np.atleast_1d(np.asarray(t_s, np.float64))
        R = self.rotation(t)
        Rm, Rp = self.rotation(t - _H_S), self.rotation(t + _H_S)
        dR = np.einsum("nji,njk->nik", Rm, Rp)  # Rm^T Rp = exp([w] 2h)
        cos = np.clip((np.trace(dR, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
        ang = np.arccos(cos)
        vee = np.stack([dR[:, 2, 1] - dR[:, 1, 2], dR[:, 0, 2] - dR[:, 2, 0], dR[:, 1, 0] - dR[:, 0, 1]], axis=1)
        scale = np.where(ang > 1e-9, ang / (2.0 * np.sin(np.maximum(ang, 1e-12))), 0.5)
        omega = vee * scale[:, None] / (2.0 * _H_S)
        return R, omega, self.accel(t)


def _manoeuvre(kind: str, duration_s: float) -> tuple[Callable, Callable, float]:
    """(rel_pos, yaw, start height above ground m) of a manoeuvre; motion starts at STATIC_S."""
    t0, t1 = STATIC_S, duration_s - 0.5  # rest at the start, settle at the end

    def zeros(t: np.ndarray) -> np.ndarray:
        return np.zeros_like(t)

    if kind == "descent":  # 30 m -> 1 m above the start point (the landing case)
        h0 = 30.0

        def rel(t):
            z = -29.0 * _ramp(t, t0, t1)
            return np.stack([np.zeros_like(t), np.zeros_like(t), z], axis=1)

        return rel, zeros, h0
    if kind == "final":  # FINAL over a site: 4 s of hover at 10 m, then down to 0.5 m
        h0 = 10.0

        def rel(t):
            z = -9.5 * _ramp(t, t0 + 4.0, t1)
            e = _ramp(t, t0, t0 + 2.0)
            x = 0.15 * np.sin(2 * math.pi * (t - t0) / 6.0)
            y = 0.10 * np.sin(2 * math.pi * (t - t0) / 9.0)
            return np.stack([e * x, e * y, z], axis=1)

        return rel, zeros, h0
    if kind == "final_yaw":  # as "final", turning 90 deg to the site's yaw in the descent's first 3 s
        h0 = 10.0
        rel_f, _, _ = _manoeuvre("final", duration_s)

        def yaw(t):
            return 0.5 * math.pi * _ramp(t, t0 + 4.0, t0 + 7.0)  # at most 66 deg/s (the simulator's 60)

        return rel_f, yaw, h0
    if kind == "final_transit":  # FINAL onto a site 5 m off: 4 s of hover at 10 m, then over and down
        h0 = 10.0

        def rel(t):
            z = -9.5 * _ramp(t, t0 + 6.0, t1)
            d = 5.0 * _ramp(t, t0 + 4.0, t0 + 10.0)
            return np.stack([d * 0.8, d * 0.6, z], axis=1)

        return rel, zeros, h0
    if kind == "approach":  # level 1 m/s lateral at 10 m, accelerating over 3 s
        def rel(t):
            d = 1.0 * _cruise(t, t0, t1, 3.0)
            return np.stack([d, 0.3 * d, np.zeros_like(t)], axis=1) / math.hypot(1.0, 0.3)

        return rel, zeros, 10.0
    if kind == "hover":  # 10 m with a gentle sway of a few decimetres (wind, position control)
        def rel(t):
            e = _ramp(t, t0, t0 + 3.0)
            x = 0.25 * np.sin(2 * math.pi * (t - t0) / 7.0)
            y = 0.20 * np.sin(2 * math.pi * (t - t0) / 11.0 + 0.5) - 0.20 * math.sin(0.5)
            z = 0.10 * np.sin(2 * math.pi * (t - t0) / 5.0)
            return e[:, None] * np.stack([x, y, z], axis=1)

        return rel, zeros, 10.0
    if kind == "yaw":  # a full yaw turn at 12 m with a slow drift forward
        def rel(t):
            d = 0.3 * _cruise(t, t0, t1, 3.0)
            return np.stack([d, np.zeros_like(t), np.zeros_like(t)], axis=1)

        def yaw(t):
            return 2 * math.pi * _ramp(t, t0 + 1.0, t1 - 1.0)

        return rel, yaw, 12.0
    if kind == "aggressive":  # figure-eight at up to ~5 m/s, tilt up to ~20 deg, height 8.5-13.5 m
        w = 2 * math.pi / 16.0

        def rel(t):
            ph = w * _cruise(t, t0, t1, 3.0)  # the phase speeds up and slows down smoothly
            return np.stack([10.0 * np.sin(ph), 5.0 * np.sin(2 * ph), 2.5 * np.sin(0.5 * ph)], axis=1)

        def yaw(t):
            return 0.6 * np.sin(w * _cruise(t, t0, t1, 3.0) * 1.3)

        return rel, yaw, 11.0
    if kind == "survey":  # long flight (memory): 90 m lawn-mower legs at 15 m, 12 m apart, ~2.3 m/s
        leg_s = 40.0

        def rel(t):
            s = np.clip(t - t0, 0.0, None)
            k = np.floor(s / leg_s)
            u = smooth7((s - k * leg_s) / leg_s)
            x = np.where(k % 2 == 0, 90.0 * u, 90.0 * (1.0 - u))
            y = 12.0 * (k + smooth7((s - (k + 1) * leg_s + 12.0) / 12.0))
            return np.stack([x, y, np.zeros_like(t)], axis=1)

        return rel, zeros, 15.0
    raise FlightError(f"unknown manoeuvre {kind!r}")


# ------------------------------------------------------------------------------------ worlds
def flat_scenario(seed: int = 0, size_m: float = 200.0) -> Scenario:
    """Flat ground only: grass, no features, no patches, 3 cm relief."""
    return parse_scenario(
        {
            "name": "flat",
            "seed": seed,
            "world": {"size_m": size_m, "base_class": "grass", "relief_m": 0.03, "patch_fraction": 0.0},
            "features": [],
        }
    )


def make_scenario(world: str, size_m: float | None = None) -> Scenario:
    """Resolved scenario for a world name: "default", "random:<seed>" or "flat"."""
    ov = {"world": {"size_m": size_m}} if size_m else None
    if world == "flat":
        return flat_scenario(size_m=size_m or 200.0)
    if world.startswith("random:"):
        return load_scenario("random", seed=int(world.split(":", 1)[1]), overrides=ov).resolved()
    return load_scenario(world, overrides=ov).resolved()


# ------------------------------------------------------------------------------------ flights
@dataclass
class Flight:
    """Rendered sensor data of one flight plus its analytic truth."""

    spec: FlightSpec
    traj: Trajectory
    T_body_lidar: np.ndarray  # (4,4)
    sweep_stamp_ns: np.ndarray  # (S,) int64 sweep start
    sweep_start: np.ndarray  # (S+1,) int64 offsets into the point arrays
    xyz_m: np.ndarray  # (P,3) float32 lidar frame
    t_offset_ns: np.ndarray  # (P,) int32 after the sweep start
    ring: np.ndarray  # (P,) uint16
    imu_stamp_ns: np.ndarray  # (M,) int64
    imu_gyro: np.ndarray  # (M,3) rad/s body
    imu_accel: np.ndarray  # (M,3) m/s^2 body specific force
    render_s: float = 0.0
    meta: dict = field(default_factory=dict)
    _render_one: Callable | None = None  # streaming flights render each sweep on demand

    @property
    def n_sweeps(self) -> int:
        return int(self.sweep_stamp_ns.size)

    def sweep(self, i: int) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
        """(stamp_ns, xyz (N,3) float32 lidar frame, t_offset_ns (N,) int32, ring (N,) uint16)."""
        if self._render_one is not None:
            return self._render_one(int(self.sweep_stamp_ns[i]))
        a, b = int(self.sweep_start[i]), int(self.sweep_start[i + 1])
        return int(self.sweep_stamp_ns[i]), self.xyz_m[a:b], self.t_offset_ns[a:b], self.ring[a:b]

    def sweeps(self) -> Iterator[tuple[int, np.ndarray, np.ndarray, np.ndarray]]:
        for i in range(self.n_sweeps):
            yield self.sweep(i)

    def truth_T(self, stamp_ns: np.ndarray) -> np.ndarray:
        """(N,4,4) true T_map_body at the given IMU-clock stamps."""
        return self.traj.T_map_body(np.asarray(stamp_ns, np.float64) * 1e-9)

    def initial_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """(position (3,), R_map_body (3,3)) at t = 0."""
        T = self.traj.T_map_body(np.array([0.0]))[0]
        return T[:3, 3].copy(), T[:3, :3].copy()


def build_trajectory(spec: FlightSpec, world: SimWorld, scn: Scenario) -> Trajectory:
    rel, yaw, h0 = _manoeuvre(spec.manoeuvre, spec.duration_s)
    x0, y0 = scn.start.x_m, scn.start.y_m
    if spec.site_m is not None:
        c, s_ = math.cos(math.radians(scn.start.yaw_deg)), math.sin(math.radians(scn.start.yaw_deg))
        x0, y0 = x0 + c * spec.site_m[0] - s_ * spec.site_m[1], y0 + s_ * spec.site_m[0] + c * spec.site_m[1]
    if spec.manoeuvre == "survey":  # start in a corner so the legs cover new ground
        x0, y0 = x0 - 45.0, y0 - 85.0
    z0 = float(np.asarray(world.height_at(x0, y0)).reshape(-1)[0]) + h0
    return Trajectory(np.array([x0, y0, z0]), rel, yaw, math.radians(scn.start.yaw_deg), _wind_drag(spec))


def _wind_drag(spec: FlightSpec) -> Callable[[np.ndarray], np.ndarray] | None:
    """The flight's wind drag over time (m/s^2, map frame), None without wind: the steady drag
    with gusts of half of it (0.13 and 0.29 Hz)."""
    if spec.wind_drag_m_s2 is None:
        return None
    w = np.array([spec.wind_drag_m_s2[0], spec.wind_drag_m_s2[1], 0.0])

    def drag(t: np.ndarray) -> np.ndarray:
        g = 1.0 + 0.3 * np.sin(2 * math.pi * 0.13 * t) + 0.2 * np.sin(2 * math.pi * 0.29 * t + 1.0)
        return g[:, None] * w

    return drag


def render_flight(spec: FlightSpec, stream: bool = False) -> Flight:
    """Render the IMU samples and sweeps of a flight (offline, deterministic from the spec).

    With ``stream`` the sweeps are not kept: ``Flight.sweeps()`` renders them one by one (for long
    flights whose points would not fit in memory or a cache file)."""
    t_start = time.perf_counter()
    scn = make_scenario(spec.world, spec.world_size_m)
    if spec.n_columns:
        scn = scn.model_copy(update={"lidar": scn.lidar.model_copy(update={"n_columns": spec.n_columns})})
    world = SimWorld.from_scenario(scn)
    traj = build_trajectory(spec, world, scn)
    lidar = Lidar.from_config(scn.lidar, seed=spec.seed)
    imu = Imu.from_config(scn.imu, seed=spec.seed)
    T_bl = mount_to_T_body_lidar(scn.lidar.mount)
    dur_ns = int(round(spec.duration_s * 1e9))
    # IMU over the whole flight, from t = 0
    t_imu = imu.sample_times(0, dur_ns + 1)
    R, w, a = traj.imu_truth(t_imu * 1e-9)
    s = imu.sample(t_imu, R, w, a)
    # sweeps: the first starts 0.3 s in (the IMU runs before), one per LiDAR period
    stamps = np.arange(300_000_000, dur_ns - lidar.period_ns, lidar.period_ns, dtype=np.int64)

    def one(st: int) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
        T = traj.T_map_body(lidar.column_times_ns(st) * 1e-9) @ T_bl  # one pose per column
        sw = lidar.render(world, T, st)
        toff = np.rint(sw.time_offset_s.astype(np.float64) * 1e9).astype(np.int32)
        return st, sw.xyz_m, toff, sw.ring

    empty = (np.zeros(len(stamps) + 1, np.int64), np.zeros((0, 3), np.float32), np.zeros(0, np.int32),
             np.zeros(0, np.uint16))
    fl = Flight(spec, traj, T_bl, stamps, *empty, s.stamp_ns, s.gyro_radps, s.accel_mps2)
    fl.meta = {"n_columns": lidar.n_columns}
    if stream:
        fl._render_one = one
        return fl
    xyz, toff, ring, starts = [], [], [], [0]
    for st in stamps:
        _, x, t, r = one(int(st))
        xyz.append(x)
        toff.append(t)
        ring.append(r)
        starts.append(starts[-1] + len(x))
    fl.sweep_start = np.asarray(starts, np.int64)
    fl.xyz_m, fl.t_offset_ns, fl.ring = np.concatenate(xyz), np.concatenate(toff), np.concatenate(ring)
    fl.render_s = time.perf_counter() - t_start
    fl.meta["n_points_mean"] = float(np.diff(fl.sweep_start).mean())
    return fl


def load_or_render(spec: FlightSpec, cache_dir: Path | str | None) -> Flight:
    """A flight from ``cache_dir/<key>.npz`` when present, else rendered (and cached)."""
    if cache_dir is None:
        return render_flight(spec)
    path = Path(cache_dir) / f"{spec.key()}.npz"
    if path.exists():
        z = np.load(path)
        scn = make_scenario(spec.world, spec.world_size_m)
        rel, yaw, _ = _manoeuvre(spec.manoeuvre, spec.duration_s)
        # the truth's attitude leans with the wind as the rendered sensors did (session 20's wind
        # figures came from cached flights whose truth did not: the LIO's prior was off by the lean)
        traj = Trajectory(z["origin_m"], rel, yaw, float(z["yaw0_rad"]), _wind_drag(spec))
        fl = Flight(spec, traj, z["T_body_lidar"], z["sweep_stamp_ns"], z["sweep_start"], z["xyz_m"],
                    z["t_offset_ns"], z["ring"], z["imu_stamp_ns"], z["imu_gyro"], z["imu_accel"])
        fl.meta = {"n_points_mean": float(np.diff(fl.sweep_start).mean()), "cached": True,
                   "n_columns": spec.n_columns or scn.lidar.n_columns}
        return fl
    fl = render_flight(spec)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp{os.getpid()}.npz")
    np.savez(tmp, origin_m=fl.traj.origin_m, yaw0_rad=fl.traj.yaw0_rad, T_body_lidar=fl.T_body_lidar,
             sweep_stamp_ns=fl.sweep_stamp_ns, sweep_start=fl.sweep_start, xyz_m=fl.xyz_m,
             t_offset_ns=fl.t_offset_ns, ring=fl.ring, imu_stamp_ns=fl.imu_stamp_ns, imu_gyro=fl.imu_gyro,
             imu_accel=fl.imu_accel)
    tmp.replace(path)
    return fl


def _specs() -> dict[str, FlightSpec]:
    out = [
        FlightSpec("descent_default", "default", "descent", 60.0, seed=1),
        FlightSpec("descent_random7", "random:7", "descent", 60.0, seed=2),
        FlightSpec("descent_flat", "flat", "descent", 60.0, seed=3),
        FlightSpec("approach_default", "default", "approach", 40.0, seed=4),
        FlightSpec("approach_flat", "flat", "approach", 40.0, seed=5),
        FlightSpec("hover_default", "default", "hover", 30.0, seed=6),
        FlightSpec("hover_flat", "flat", "hover", 30.0, seed=7),
        FlightSpec("yaw_default", "default", "yaw", 25.0, seed=8),
        FlightSpec("aggressive_default", "default", "aggressive", 30.0, seed=9),
        FlightSpec("aggressive_random3", "random:3", "aggressive", 30.0, seed=10),
    ]
    return {f.name: f for f in out}


FLIGHTS: dict[str, FlightSpec] = _specs()
