"""Synthetic world, trajectory, hemispherical spinning LiDAR and IMU for the LIO tests.

World: the ground plane z = 0 plus axis-aligned boxes, ray cast analytically (slab test). LiDAR:
Bpearl-like, 32 rings at elevations 1.4..88.5 deg in its own frame, ``n_cols`` azimuth columns per
10 Hz sweep, all rings of a column fired at the column's time; mounted looking down
(``T_BODY_LIDAR``: lidar z -> body -z). IMU: angular rate and specific force from the trajectory by
central differences (h = 1e-4 s) plus constant bias and white noise.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

G = 9.81


def rot_z(a):
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def rot_y(a):
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def rot_x(a):
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


T_BODY_LIDAR = np.eye(4)
T_BODY_LIDAR[:3, :3] = rot_x(np.array(np.pi))
T_BODY_LIDAR[:3, 3] = [0.10, 0.0, -0.08]


@dataclass
class World:
    """Ground z = 0 and boxes given as (lo (3,), hi (3,)) corners."""

    boxes: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)
    ground: bool = True

    def raycast(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Hit distance along unit rays ``d`` (N,3) from origins ``o`` (N,3); inf for no hit."""
        t = np.full(d.shape[0], np.inf)
        if self.ground:
            down = d[:, 2] < -1e-9
            tg = np.where(down, -o[:, 2] / np.where(down, d[:, 2], -1.0), np.inf)
            t = np.where((tg > 0) & (o[:, 2] > 0), tg, t)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / np.where(np.abs(d) < 1e-12, 1e-12, d)
            for lo, hi in self.boxes:
                t1 = (lo - o) * inv
                t2 = (hi - o) * inv
                tmin = np.minimum(t1, t2).max(axis=1)
                tmax = np.maximum(t1, t2).min(axis=1)
                hit = (tmax >= np.maximum(tmin, 0.0)) & (tmin > 0)
                t = np.where(hit & (tmin < t), tmin, t)
        return t


def cluttered_world(seed: int = 1, keep_out=((-3.0, 10.0), (-4.0, 4.0))) -> World:
    """Ground with ~40 boxes (0.5-3 m tall) and a 0.4 m step, none inside the keep-out xy box."""
    rng = np.random.default_rng(seed)
    boxes = []
    (x0, x1), (y0, y1) = keep_out
    while len(boxes) < 40:
        c = rng.uniform(-35, 35, 2)
        s = rng.uniform(1.0, 4.0, 2)
        h = rng.uniform(0.5, 3.0)
        lo = np.array([c[0] - s[0] / 2, c[1] - s[1] / 2, 0.0])
        hi = np.array([c[0] + s[0] / 2, c[1] + s[1] / 2, h])
        if hi[0] > x0 and lo[0] < x1 and hi[1] > y0 and lo[1] < y1:
            continue
        boxes.append((lo, hi))
    # a long low step (platform) crossing the far side
    boxes.append((np.array([-20.0, 6.0, 0.0]), np.array([20.0, 12.0, 0.4])))
    return World(boxes)


class Trajectory:
    """Smooth analytic flight: hover until ``t_hover``, then a quintic blend to the end state.

    Position: z 10 -> ``z_end``, x 0 -> ``dx``, y = ``dy`` sin(pi s); yaw 0 -> ``yaw_end``; roll and
    pitch small sinusoids while moving.
    """

    def __init__(self, t_hover=0.5, t_end=6.5, z0=10.0, z_end=2.0, dx=6.0, dy=2.0, yaw_end=1.0, tilt=0.05):
        self.t_hover, self.t_end = t_hover, t_end
        self.z0, self.z_end, self.dx, self.dy, self.yaw_end, self.tilt = z0, z_end, dx, dy, yaw_end, tilt

    def _s(self, t):
        u = np.clip((np.asarray(t, np.float64) - self.t_hover) / (self.t_end - self.t_hover), 0.0, 1.0)
        return u**3 * (10 - 15 * u + 6 * u * u)

    def pose(self, t):
        """``(R_world_body (...,3,3), p_world (...,3))`` at times ``t`` (s)."""
        t = np.asarray(t, np.float64)
        s = self._s(t)
        p = np.stack([self.dx * s, self.dy * np.sin(np.pi * s), self.z0 + (self.z_end - self.z0) * s], -1)
        env = np.sin(np.pi * s)
        roll = self.tilt * env * np.sin(2 * np.pi * 0.7 * t)
        pitch = self.tilt * env * np.cos(2 * np.pi * 0.5 * t)
        R = rot_z(self.yaw_end * s) @ rot_y(pitch) @ rot_x(roll)
        return R, p

    def T(self, t) -> np.ndarray:
        R, p = self.pose(t)
        T = np.zeros(np.shape(t) + (4, 4))
        T[..., :3, :3] = R
        T[..., :3, 3] = p
        T[..., 3, 3] = 1.0
        return T


class Hover(Trajectory):
    """Hover / slow drift at constant height (flat-ground test)."""

    def __init__(self, z=6.0, vx=0.0, t_hover=0.5, t_end=6.5, yaw_end=0.0):
        super().__init__(
            t_hover=t_hover,
            t_end=t_end,
            z0=z,
            z_end=z,
            dx=vx * (t_end - t_hover),
            dy=0.0,
            yaw_end=yaw_end,
            tilt=0.0,
        )


def imu_samples(
    traj: Trajectory,
    t0: float,
    t1: float,
    rate_hz=200.0,
    gyro_bias=(0.002, -0.001, 0.0015),
    accel_bias=(0.03, -0.02, 0.04),
    gyro_sigma=1e-3,
    accel_sigma=1e-2,
    seed=0,
):
    """IMU stream ``(stamps_ns (M,), gyro (M,3) rad/s body, accel (M,3) m/s^2 body)``."""
    rng = np.random.default_rng(seed)
    t = np.arange(t0, t1, 1.0 / rate_hz)
    h = 1e-4
    R, p = traj.pose(t)
    Rm, pm = traj.pose(t - h)
    Rp, pp = traj.pose(t + h)
    dR = np.einsum("nji,njk->nik", R, (Rp - Rm) / (2 * h))  # R^T Rdot = [w]x
    w = np.stack([dR[:, 2, 1] - dR[:, 1, 2], dR[:, 0, 2] - dR[:, 2, 0], dR[:, 1, 0] - dR[:, 0, 1]], 1) * 0.5
    acc = (pp - 2 * p + pm) / (h * h)
    f = np.einsum("nji,nj->ni", R, acc + np.array([0.0, 0.0, G]))
    gyro = w + np.asarray(gyro_bias) + gyro_sigma * rng.standard_normal(w.shape)
    accel = f + np.asarray(accel_bias) + accel_sigma * rng.standard_normal(f.shape)
    return np.rint(t * 1e9).astype(np.int64), gyro, accel


@dataclass
class Sweep:
    stamp_ns: int
    xyz: np.ndarray  # (N,3) float32 lidar frame
    t_offset_ns: np.ndarray  # (N,) int64
    ring: np.ndarray  # (N,) uint16
    world_pts: np.ndarray  # (N,3) float64 true hit points, world
    box_hit: np.ndarray  # (N,) bool, hit a box (not the ground)


ELEV_DEG = 1.4 + 2.81 * np.arange(32)


def lidar_sweep(
    world: World,
    traj: Trajectory,
    t0: float,
    n_cols=1800,
    period=0.1,
    range_sigma=0.01,
    max_range=100.0,
    seed=0,
    T_body_lidar=T_BODY_LIDAR,
    column_major=True,
) -> Sweep:
    """One sweep starting at ``t0`` s, as the sensor would report it (moving sensor, no deskew)."""
    rng = np.random.default_rng(seed)
    el = np.deg2rad(ELEV_DEG)
    az = 2 * np.pi * np.arange(n_cols) / n_cols
    tc = t0 + period * np.arange(n_cols) / n_cols
    # directions in the lidar frame, (cols, rings, 3)
    d_l = np.stack(
        [
            np.cos(el)[None, :] * np.cos(az)[:, None],
            np.cos(el)[None, :] * np.sin(az)[:, None],
            np.broadcast_to(np.sin(el)[None, :], (n_cols, 32)),
        ],
        -1,
    )
    Rb, pb = traj.pose(tc)
    R_wl = Rb @ T_body_lidar[:3, :3]
    p_wl = pb + Rb @ T_body_lidar[:3, 3]
    d_w = np.einsum("cij,crj->cri", R_wl, d_l).reshape(-1, 3)
    o_w = np.repeat(p_wl, 32, axis=0)
    t = world.raycast(o_w, d_w)
    # box-hit flag: compare with ground-only distance
    tg = World([], True).raycast(o_w, d_w)
    ok = np.isfinite(t) & (t < max_range)
    rng_m = np.where(ok, t, 0.0) + range_sigma * rng.standard_normal(t.shape)
    xyz = (d_l.reshape(-1, 3) * rng_m[:, None])[ok]
    ring = np.tile(np.arange(32, dtype=np.uint16), n_cols)[ok]
    toff = np.repeat(np.rint((tc - t0) * 1e9).astype(np.int64), 32)[ok]
    world_pts = (o_w + d_w * t[:, None])[ok]
    box_hit = (t < tg - 1e-6)[ok]
    if not column_major:
        o = np.lexsort((toff, ring))
        xyz, ring, toff, world_pts, box_hit = xyz[o], ring[o], toff[o], world_pts[o], box_hit[o]
    return Sweep(int(round(t0 * 1e9)), xyz.astype(np.float32), toff, ring, world_pts, box_hit)


def run_pipeline(
    pipe,
    world,
    traj,
    t_start,
    t_stop,
    n_cols=900,
    imu_kwargs=None,
    prior_fn=None,
    seed=0,
    lidar_clock_lag_ns=0,
    R_imu_body=None,
    t_imu0=0.0,
):
    """Feed IMU (from t=t_imu0) and sweeps [t_start, t_stop) to ``pipe``; returns (results, truth T list).

    ``lidar_clock_lag_ns``: the LiDAR clock reads this much less than the IMU clock. ``R_imu_body``
    (3,3): IMU samples are given in an IMU frame rotated from the body by this rotation.
    """
    imu_kwargs = imu_kwargs or {}
    ts, gy, ac = imu_samples(traj, t_imu0, t_stop + 0.2, seed=seed, **imu_kwargs)
    if R_imu_body is not None:
        gy, ac = gy @ R_imu_body.T, ac @ R_imu_body.T
    results, truth = [], []
    k_imu = 0
    t = t_start
    i = 0
    while t < t_stop - 1e-9:
        sw = lidar_sweep(world, traj, t, n_cols=n_cols, seed=seed + 1000 + i)
        t_end_ns = sw.stamp_ns + int(sw.t_offset_ns.max())
        while k_imu < ts.size and ts[k_imu] <= t_end_ns + 5_000_000:
            pipe.add_imu(int(ts[k_imu]), gy[k_imu], ac[k_imu])
            k_imu += 1
        if prior_fn is not None:
            prior_fn(pipe, t_end_ns)
        res = pipe.register_sweep(sw.stamp_ns - lidar_clock_lag_ns, sw.xyz, sw.t_offset_ns, sw.ring)
        if res is not None:
            results.append(res)
            truth.append(traj.T(res.stamp_ns * 1e-9))
        t += 0.1
        i += 1
    return results, truth


class ConstantMotion(Trajectory):
    """Constant velocity ``v`` (3,) m/s and yaw rate ``yaw_rate`` rad/s from ``p0`` (deskew test)."""

    def __init__(self, p0=(0.0, 0.0, 6.0), v=(5.0, 0.0, 0.0), yaw_rate=1.0):
        self.p0, self.v, self.yaw_rate = np.asarray(p0, float), np.asarray(v, float), float(yaw_rate)

    def pose(self, t):
        t = np.asarray(t, np.float64)
        p = self.p0 + t[..., None] * self.v
        return rot_z(self.yaw_rate * t), p


def publish_descent(bus, traj, world, K, label: int, corrupt_at: int | None = None, t0: float = 0.3,
                    t1: float = 7.0, label_below: tuple[float, int] | None = None,
                    valid_depth_m: tuple[float, float] | None = (5.0, 60.0), telemetry: bool = False) -> None:
    """Publish a descent on a real bus in real time: IMU batches, 900-column sweeps and a constant
    `label` mask (320x240, intrinsics K) every 0.1 s of [t0, t1). At sweep `corrupt_at`, bad input
    mid-flight: 500 NaN points and an empty sweep before it. `label_below` (height m, label): the
    masks taken below that height (world z, ground at 0) say that label instead, as a segmentation
    model does out of its training range. `valid_depth_m`: what the masks say their model was
    trained on (the shipped model's 5-60 m by default). `telemetry`: the autopilot's estimate
    (the true pose) on flight/telemetry at each sweep's end too."""
    import time

    from services.mapping.lio.geometry import rot_to_quat_xyzw
    from shared_schema import messages as m
    from shared_schema.keys import FLIGHT_TELEMETRY, IMU, LIDAR_POINTS, VISION_MASK

    pub_imu, pub_pts, pub_mask = bus.publisher(IMU), bus.publisher(LIDAR_POINTS), bus.publisher(VISION_MASK)
    pub_tel = bus.publisher(FLIGHT_TELEMETRY)
    time.sleep(1.0)  # the subscriptions propagate
    st, gy, ac = imu_samples(traj, 0.0, t1 + 0.2)
    info = m.CameraInfo(320, 240, K, np.zeros(5))
    mask = np.full((240, 320), label, np.uint8)
    sent, t_wall = 0, time.monotonic()
    for k, ts in enumerate(np.arange(t0, t1, 0.1)):
        sw = lidar_sweep(world, traj, ts, n_cols=900, seed=k)
        end_ns = int(round((ts + 0.1) * 1e9))
        j = int(np.searchsorted(st, end_ns, side="right"))
        pub_imu.put(m.ImuBatch("imu", st[sent:j], gy[sent:j], ac[sent:j]))
        sent = j
        if telemetry:
            R, p = traj.pose(np.array(ts + 0.1))
            pub_tel.put(m.Telemetry(end_ns, p, np.zeros(3), rot_to_quat_xyzw(R), True, True, "IN_AIR", "OFFBOARD",
                                    None, float("nan"), float("nan"), float("nan")))
        img = mask
        if label_below is not None and traj.pose(np.array(ts + 0.1))[1][2] < label_below[0]:
            img = np.full_like(mask, label_below[1])
        pub_mask.put(m.LabelMask.from_labels(img, stamp_ns=end_ns, seq=k, info=info, class_digest="x", model="const",
                                             valid_depth_m=valid_depth_m))
        xyz = sw.xyz
        if k == corrupt_at:
            xyz = xyz.copy()
            xyz[:500] = np.nan
            pub_pts.put(m.PointCloud(sw.stamp_ns - 1, 999, "lidar", np.zeros((0, 3), "f4"), np.zeros(0, "f4"),
                                     np.zeros(0, "i4"), np.zeros(0, "u2")))
        pub_pts.put(m.PointCloud(sw.stamp_ns, k, "lidar", xyz, np.zeros(len(xyz), "f4"),
                                 sw.t_offset_ns.astype(np.int32), sw.ring))
        time.sleep(max(0.0, t_wall + 0.1 * (k + 1) - time.monotonic()))  # 10 Hz, real time
