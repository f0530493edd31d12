"""The real-time simulator: world + sensors + vehicle, on Zenoh and MAVLink.

    lars sim --scenario default --seed 1 [--connect tcp/127.0.0.1:7447] [--mavlink-port 14540]

A service (`alive/sim`, `health/sim`). Its main thread runs the vehicle's physics and MAVLink
I/O in real time and samples the IMU from the true motion; the camera and the LiDAR are
ray-cast on two render threads, or, with
`render = "process"`, in a render process each (tools/sim/render_worker.py: same world, same
seed; the main process publishes what they render), for a machine with cores to spare. Open3D's
`cast_rays` holds the GIL for the whole cast (measured: a Python loop beside a thread casting on
one core ran at 0.2-0.25 of its speed), so the threads and the main loop share one core's worth
of interpreter: the physics' ground contact is tested against a cheap per-cell ceiling
(`ground_ceiling_fn`) and casts a ray only when the gear is within reach of the ground.
Everything onboard sees only `sensors/**` and MAVLink; the truth goes to `sim/**`.

Each step of the main loop:
1. advance the physics to now (the MAVLink server ticks it at 250 Hz and streams telemetry);
2. IMU samples due since the last step, from the recorded true motion -> `sensors/imu`;
3. a camera frame due -> render job (pose at its capture time);
4. a LiDAR sweep whose period has ended -> render job (pose at every column's firing time);
5. truth at 50 Hz and each touchdown with its safety verdict -> `sim/**`.
"""

from __future__ import annotations

import argparse
import logging
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field

from services.runtime import Fifo, Latest, Service, ServiceConfig, ZenohSettings, setup_logging
from services.runtime.calibration import Calibration
from services.runtime.config import ConfigError, dump_toml, parse_config
from shared_schema import messages as msg
from shared_schema.keys import CAMERA_IMAGE, IMU, LIDAR_POINTS, SIM_TOUCHDOWN, SIM_TRUTH, SIM_WALKER

from .camera import Camera
from .imu import Imu
from .lidar import Lidar
from .mavlink_vehicle import ServerConfig, SimVehicleServer
from .render_worker import RenderWorker, WorkerSpec, render_message
from .scenario import Scenario, ScenarioError, load_scenario
from .vehicle import GnssNoise, MultirotorSim, WindModel
from .world import SimWorld

log = logging.getLogger(__name__)


class VehicleSettings(ServiceConfig.__base__):  # StrictModel
    wind_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_std_mps: float = Field(0.0, ge=0.0)
    gust_tau_s: float = Field(2.0, gt=0.0)
    gnss: str = Field("default", pattern="^(default|perfect)$")
    battery_capacity_mah: float = Field(5000.0, gt=0)  # 4S LiPo; ~10 min of flight to 25% here


class SimConfig(ServiceConfig):
    scenario: str = "default"
    seed: int | None = None  # None: the scenario file's seed
    mavlink_host: str = "127.0.0.1"
    mavlink_port: int = Field(14540, ge=1, le=65535)
    truth_rate_hz: float = Field(50.0, gt=0, le=250)
    imu_batch_hz: float = Field(50.0, gt=0, le=1000)
    vehicle: VehicleSettings = Field(default_factory=VehicleSettings)
    camera_jpeg: bool = False  # raw rgb8 by default (loopback); jpeg for a slow link
    # "thread": camera and LiDAR on two threads of this process; "process": each in a render
    # process of its own (tools/sim/render_worker.py), for machines with cores to spare. On the
    # 2-core machine with the whole system running, processes gained nothing (camera 8.5 Hz
    # either way) and cost mapping CPU (odometry 6 Hz instead of 9.5) and 900 MB (three worlds);
    # tools.soak, BENCHMARKS.md
    render: Literal["process", "thread"] = "thread"
    render_start_timeout_s: float = Field(180.0, gt=0)


class TruthBuffer:
    """The recent true motion at physics rate; interpolated at sensor sample times."""

    def __init__(self, seconds: float = 3.0, rate_hz: float = 250.0) -> None:
        self.n = int(seconds * rate_hz) + 8
        self.t = np.full(self.n, np.nan)
        self.p = np.zeros((self.n, 3))
        self.v = np.zeros((self.n, 3))
        self.a = np.zeros((self.n, 3))
        self.q = np.zeros((self.n, 4))
        self.w = np.zeros((self.n, 3))
        self.i = 0
        self.count = 0
        self.lock = threading.Lock()

    def add(self, tr) -> None:
        with self.lock:
            k = self.i % self.n
            self.t[k] = tr.time_s
            self.p[k] = tr.position_map_m
            self.v[k] = tr.velocity_map_m_s
            self.a[k] = tr.accel_map_m_s2
            self.q[k] = tr.quat_map_body_xyzw
            self.w[k] = tr.omega_body_rad_s
            self.i += 1
            self.count = min(self.count + 1, self.n)

    def _ordered(self):
        with self.lock:
            if self.count < self.n:
                sl = slice(0, self.count)
                return self.t[sl].copy(), self.p[sl].copy(), self.v[sl].copy(), self.a[sl].copy(), \
                    self.q[sl].copy(), self.w[sl].copy()
            k = self.i % self.n
            idx = np.r_[k:self.n, 0:k]
            return self.t[idx], self.p[idx], self.v[idx], self.a[idx], self.q[idx], self.w[idx]

    @property
    def latest_s(self) -> float:
        with self.lock:
            return float(self.t[(self.i - 1) % self.n]) if self.count else float("nan")

    def sample(self, ts: np.ndarray):
        """(p, q, v, a, w) at times ts (seconds), linearly interpolated (quaternions nlerp)."""
        t, p, v, a, q, w = self._ordered()
        ts = np.clip(np.asarray(ts, float), t[0], t[-1])
        j = np.clip(np.searchsorted(t, ts), 1, len(t) - 1)
        t0, t1 = t[j - 1], t[j]
        f = np.where(t1 > t0, (ts - t0) / np.maximum(t1 - t0, 1e-12), 0.0)[:, None]

        def lerp(x):
            return x[j - 1] * (1 - f) + x[j] * f

        q0, q1 = q[j - 1], q[j]
        q1 = np.where((np.sum(q0 * q1, axis=1) < 0)[:, None], -q1, q1)
        qi = q0 * (1 - f) + q1 * f
        qi /= np.linalg.norm(qi, axis=1, keepdims=True)
        return lerp(p), qi, lerp(v), lerp(a), lerp(w)


def poses_map_body(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(N,4,4) T_map_body from positions (N,3) and quaternions xyzw (N,4)."""
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    T = np.zeros((len(p), 4, 4))
    T[:, 0, 0] = 1 - 2 * (y * y + z * z)
    T[:, 0, 1] = 2 * (x * y - z * w)
    T[:, 0, 2] = 2 * (x * z + y * w)
    T[:, 1, 0] = 2 * (x * y + z * w)
    T[:, 1, 1] = 1 - 2 * (x * x + z * z)
    T[:, 1, 2] = 2 * (y * z - x * w)
    T[:, 2, 0] = 2 * (x * z - y * w)
    T[:, 2, 1] = 2 * (y * z + x * w)
    T[:, 2, 2] = 1 - 2 * (x * x + y * y)
    T[:, :3, 3] = p
    T[:, 3, 3] = 1.0
    return T


@dataclass
class _Job:
    stamp_ns: int  # bus stamp
    sim_t_s: float
    poses: np.ndarray  # (4,4) camera or (C,4,4) lidar columns, map frame


def calibration_for(scn: Scenario) -> Calibration:
    """The extrinsics the simulated vehicle really has: what mapping must be configured with."""
    from .camera import mount_to_T_body_camera
    from .lidar import mount_to_T_body_lidar

    return Calibration(T_body_camera=mount_to_T_body_camera(scn.camera.mount).tolist(),
                       T_body_lidar=mount_to_T_body_lidar(scn.lidar.mount).tolist(),
                       T_body_imu=np.eye(4).tolist(), time_offset_lidar_to_imu_ns=0,
                       source=f"simulator scenario {scn.name or 'unnamed'}")


def _clamp_into(world: SimWorld):
    """(x, y) -> (x, y) moved onto the world's terrain (beyond its edge: the edge)."""
    lo_x, lo_y = world.x0 + 1e-6, world.y0 + 1e-6
    hi_x, hi_y = world.x0 + world.size_m - 1e-6, world.y0 + world.size_m - 1e-6
    return lambda x, y: (min(max(float(x), lo_x), hi_x), min(max(float(y), lo_y), hi_y))


def ground_height_fn(world: SimWorld):
    """ground(x, y) -> z (m, map) of the surface a vehicle stands on: the terrain or an object
    top. Beyond the terrain's edge the ground goes on at the edge's height: a vehicle that flies
    off the world must not stop the physics (an evaluation flight did: NaN ground at y = 100 m
    raised on every step and froze the simulator)."""
    clamp = _clamp_into(world)

    def ground(x, y):
        x, y = clamp(x, y)
        z, _ = world.surface_at(x, y)
        z = float(np.asarray(z).reshape(-1)[0])
        return z if np.isfinite(z) else float(world.height_at(x, y))

    return ground


def ground_ceiling_fn(world: SimWorld):
    """(x, y) -> an upper bound of `ground_height_fn(world)(x, y)` from the world's per-cell
    ceiling, cheap enough for every physics step (the exact ground is a ray cast: at 250 Hz it
    took a third of the simulator's interpreter time with the whole system running); +inf within
    reach of a walker, whom the exact ground sees standing at its path's start (it is cast at
    t = 0)."""
    clamp = _clamp_into(world)
    standing: dict[int, tuple[float, float, float]] = {}  # walker id -> x, y, reach (constant)

    def ceiling(x, y):
        x, y = clamp(x, y)
        for w in world.walkers:
            if w.walker_id not in standing:
                xy, _ = w.pose_at(0)
                standing[w.walker_id] = (float(xy[0]), float(xy[1]), w.footprint_radius_m + world.resolution_m)
            wx, wy, reach = standing[w.walker_id]
            if math.hypot(x - wx, y - wy) <= reach:
                return math.inf
        return world.surface_ceiling_at(x, y)

    return ceiling


class SimService(Service):
    name = "sim"
    config_class = SimConfig
    step_timeout_s = 0.002

    def setup(self, bus) -> None:
        cfg: SimConfig = self.config
        t0 = time.perf_counter()
        try:
            self.scenario = load_scenario(cfg.scenario, seed=cfg.seed).resolved()
        except ScenarioError:
            raise
        scn = self.scenario
        self.world = SimWorld.from_scenario(scn)
        log.info("world %s built in %.1f s", scn.name, time.perf_counter() - t0)
        seed = scn.seed
        self.camera = Camera.from_config(scn.camera, seed=seed)
        self.lidar = Lidar.from_config(scn.lidar, seed=seed)
        self.imu = Imu.from_config(scn.imu, seed=seed)
        self.T_body_camera = self.camera.T_body_camera
        self.T_body_lidar = calibration_for(scn).matrix("T_body_lidar")
        vs = cfg.vehicle
        wind = WindModel(np.asarray(vs.wind_mps, float), vs.gust_std_mps, vs.gust_tau_s, seed=seed + 11)
        world = self.world

        ground = ground_height_fn(world)

        self.sim = MultirotorSim(ground, ground_ceiling=ground_ceiling_fn(world), gnss=GnssNoise.perfect() if vs.gnss == "perfect" else None, wind=wind,
                                 seed=seed + 7, initial_xy_map_m=(scn.start.x_m, scn.start.y_m),
                                 initial_yaw_rad=np.radians(scn.start.yaw_deg))
        self.truthbuf = TruthBuffer()
        # catch up up to 2 s of physics after a stall rather than skip it: a real vehicle does
        # not pause when the computer watching it does (0.25 s skipped 8 s in 100 s on 2 cores)
        self.server = SimVehicleServer(self.sim, ServerConfig(target_host=cfg.mavlink_host, target_port=cfg.mavlink_port,
                                                              max_catchup_s=2.0,
                                                              battery_capacity_mah=cfg.vehicle.battery_capacity_mah),
                                       step_callback=self.truthbuf.add)
        self.server.open()
        self.truthbuf.add(self.sim.truth())
        # the IMU's small batches on their own, higher-priority queue: behind a 1 MB sweep or an
        # image on the same link they came late for the sweep they belong to (LIO "imu_gaps")
        self.pub_cam = bus.publisher(CAMERA_IMAGE, priority="data_low")
        self.pub_lidar = bus.publisher(LIDAR_POINTS, priority="data_low")
        self.pub_imu = bus.publisher(IMU, priority="data_high")
        self.pub_truth = bus.publisher(SIM_TRUTH)
        self.pub_touch = bus.publisher(SIM_TOUCHDOWN)
        self.walker_requests: Fifo[msg.SimWalker] = Fifo(16)
        bus.subscribe(SIM_WALKER, self.walker_requests.put)  # bus callback: queue only
        self.epoch_ns = time.time_ns()
        self.t_start = time.monotonic()
        self.next_imu_s = 0.0
        self.imu_period = 1.0 / scn.imu.rate_hz
        self.next_imu_pub = 0.0
        self.imu_pending: list = []
        self.next_cam_s = 0.2
        self.next_sweep_s = 0.2
        self.next_truth_s = 0.0
        self.seen_touchdowns = 0
        self.cam_jobs: Latest[_Job] = Latest()
        self.lidar_jobs: Latest[_Job] = Latest()
        self.render_ms = {"camera": [], "lidar": []}
        self.seq = {"camera": 0, "lidar": 0}
        self.pubs = {"camera": self.pub_cam, "lidar": self.pub_lidar}
        self.workers: dict[str, RenderWorker] = {}
        self._walkers_sent: list[tuple] = []  # forwarded again to a restarted worker
        self._next_worker_check = 0.0
        self._threads = []
        if cfg.render == "process":
            for k in ("camera", "lidar"):
                self.workers[k] = self._start_worker(k)
            for w in self.workers.values():
                w.wait_ready(cfg.render_start_timeout_s)
                log.info("%s render process %d ready (world built in %.1f s)", w.spec.kind, w.pid, w.build_s)
        else:
            self._threads = [threading.Thread(target=self._render_loop, args=(k,), name=f"render-{k}", daemon=True)
                             for k in ("camera", "lidar")]
            for th in self._threads:
                th.start()

    def _start_worker(self, kind: str) -> RenderWorker:
        cfg: SimConfig = self.config
        spec = WorkerSpec(kind, cfg.scenario, cfg.seed, cfg.camera_jpeg, cfg.log_level)

        def on_message(data: bytes, ms: float) -> None:  # the worker's reader thread
            self.pubs[kind].put_encoded(data)
            self.render_ms[kind].append(ms)
            del self.render_ms[kind][:-200]

        def on_error(text: str) -> None:
            self.stats.drop(f"render_error:{kind}", text)

        w = RenderWorker(spec, on_message, on_error)
        for args in self._walkers_sent:
            w.add_walker(*args)
        return w

    def _check_workers(self, now: float) -> None:
        """A render process that died is started again (counted); the main loop goes on."""
        if now < self._next_worker_check:
            return
        self._next_worker_check = now + 1.0
        for k, w in list(self.workers.items()):
            if not w.alive:
                log.error("%s render process %s exited; starting a new one", k, w.pid)
                self.stats.count(f"render_process_restarts:{k}")
                w.stop(timeout_s=0.5)
                self.workers[k] = self._start_worker(k)

    def sim_time_s(self) -> float:
        return time.monotonic() - self.t_start

    def stamp(self, sim_t_s: float) -> int:
        """Wall-clock ns of physics time sim_t_s: the host clock at which the vehicle was there,
        as a sensor driver stamps. Physics time itself falls behind when the vehicle server skips
        a lag (the machine stalled the loop); stamps in physics time then fell behind the
        autopilot's telemetry (stamped on arrival) by 8 s in 100 s on a busy machine, and vision
        matched frames to attitudes and the mission aged tracks by seconds wrong."""
        return self.epoch_ns + int(round((sim_t_s + self.server.time_offset_s) * 1e9))

    # ---- main loop ----------------------------------------------------------------------------
    def step(self, timeout_s: float) -> None:
        now = self.sim_time_s()
        self.server.tick(now)
        t_phys = self.truthbuf.latest_s
        self._imu(t_phys)
        # A slow step (the machine is busy) must not let the sensor clocks fall behind: frames
        # and sweeps that are due together are skipped (counted) to the newest, so what the
        # sensors show is at most one period old, never an ever-growing backlog.
        period = 1.0 / self.scenario.camera.rate_hz
        if t_phys >= self.next_cam_s:
            behind = int((t_phys - self.next_cam_s) // period)
            if behind > 0:
                self.stats.count("camera_frames_skipped", behind)
                self.next_cam_s += behind * period
            self._camera_job(self.next_cam_s)
            self.next_cam_s += period
        period = 1.0 / self.scenario.lidar.rate_hz
        if t_phys >= self.next_sweep_s + period:
            behind = int((t_phys - self.next_sweep_s - period) // period)
            if behind > 0:
                self.stats.count("lidar_sweeps_skipped", behind)
                self.next_sweep_s += behind * period
            self._lidar_job(self.next_sweep_s)
            self.next_sweep_s += period
        if t_phys >= self.next_truth_s:
            self._truth()
            self.next_truth_s = max(self.next_truth_s + 1.0 / self.config.truth_rate_hz, t_phys)
        self._touchdowns()
        for req in self.walker_requests.drain():
            w = self.world.add_walker(req.path_m, req.speed_mps, t_phys + req.start_in_s, req.height_m)
            args = (np.asarray(req.path_m, float), float(req.speed_mps), w.start_s, float(req.height_m))
            self._walkers_sent.append(args)
            for rw in self.workers.values():
                rw.add_walker(*args)
            log.info("walker %d sent along %s at %.1f m/s from t=%.1f s", w.walker_id,
                     np.round(req.path_m, 1).tolist(), req.speed_mps, w.start_s)
        if self.workers:
            self._check_workers(now)
        self.stop_event.wait(timeout_s)

    def _imu(self, t_phys: float) -> None:
        if t_phys < self.next_imu_s:
            return
        ts = np.arange(self.next_imu_s, t_phys + 1e-12, self.imu_period)
        self.next_imu_s = ts[-1] + self.imu_period
        p, q, v, a, w = self.truthbuf.sample(ts)
        R = poses_map_body(p, q)[:, :3, :3]
        stamps = np.array([self.stamp(t) for t in ts], np.int64)
        s = self.imu.sample(stamps, R, w, a)
        self.imu_pending.append(s)
        if t_phys >= self.next_imu_pub:
            self.next_imu_pub = t_phys + 1.0 / self.config.imu_batch_hz
            st = np.concatenate([x.stamp_ns for x in self.imu_pending])
            g = np.concatenate([x.gyro_radps for x in self.imu_pending])
            acc = np.concatenate([x.accel_mps2 for x in self.imu_pending])
            self.imu_pending = []
            self.pub_imu.put(msg.ImuBatch(frame_id=self.scenario.imu.frame_id, stamp_ns=st, gyro_radps=g, accel_mps2=acc))

    def _camera_job(self, t_s: float) -> None:
        p, q, *_ = self.truthbuf.sample(np.array([t_s]))
        T = poses_map_body(p, q)[0] @ self.T_body_camera
        self._submit("camera", _Job(self.stamp(t_s), t_s, T))

    def _lidar_job(self, t0_s: float) -> None:
        stamp0 = self.stamp(t0_s)
        col_ns = self.lidar.column_times_ns(stamp0)
        ts = t0_s + (np.asarray(col_ns, np.int64) - stamp0) / 1e9
        p, q, *_ = self.truthbuf.sample(ts)
        T = poses_map_body(p, q) @ self.T_body_lidar
        self._submit("lidar", _Job(stamp0, t0_s, T))

    def _submit(self, kind: str, job: _Job) -> None:
        w = self.workers.get(kind)
        if w is None:
            (self.cam_jobs if kind == "camera" else self.lidar_jobs).put(job)
            return
        self.seq[kind] += 1
        if not w.submit(job.stamp_ns, job.sim_t_s, job.poses, self.seq[kind]):
            self.stats.count(f"{kind}_jobs_unsent")  # the worker is (re)starting

    def _render_loop(self, kind: str) -> None:
        jobs = self.cam_jobs if kind == "camera" else self.lidar_jobs
        while not self.stop_event.is_set():
            job = jobs.take(0.1)
            if job is None:
                continue
            try:
                t0 = time.perf_counter()
                self._render(kind, job)
                self.render_ms[kind].append((time.perf_counter() - t0) * 1e3)
                del self.render_ms[kind][:-200]
            except Exception as e:  # a failed render is a dropped frame, not a dead simulator
                self.stats.drop(f"render_error:{kind}", repr(e))
                log.exception("%s render failed", kind)

    def _render(self, kind: str, job: _Job) -> None:
        self.seq[kind] += 1
        sensor = self.camera if kind == "camera" else self.lidar
        m = render_message(kind, sensor, self.world, job.stamp_ns, job.sim_t_s, job.poses, self.seq[kind],
                           self.config.camera_jpeg)
        (self.pub_cam if kind == "camera" else self.pub_lidar).put(m)

    def _truth(self) -> None:
        tr = self.sim.truth()
        self.pub_truth.put(msg.SimTruth(self.stamp(tr.time_s), np.asarray(tr.position_map_m, float),
                                        np.asarray(tr.velocity_map_m_s, float), np.asarray(tr.quat_map_body_xyzw, float),
                                        np.asarray(tr.omega_body_rad_s, float)))

    def _touchdowns(self) -> None:
        tds = self.sim.touchdowns
        while self.seen_touchdowns < len(tds):
            td = tds[self.seen_touchdowns]
            self.seen_touchdowns += 1
            x, y = float(td.position_map_m[0]), float(td.position_map_m[1])
            safe, why = self.world.is_safe_landing(x, y, t_ns=int(round(td.time_s * 1e9)))
            log.info("touchdown at (%.2f, %.2f), %.2f m/s, tilt %.1f deg: %s", x, y, td.vertical_velocity_m_s,
                     np.degrees(td.tilt_rad), "SAFE" if safe else f"UNSAFE ({why})")
            self.pub_touch.put(msg.SimTouchdown(self.stamp(td.time_s), np.asarray(td.position_map_m, float),
                                                float(td.tilt_rad), float(td.vertical_velocity_m_s), bool(safe), why))

    def publish_health(self):
        for k, v in self.render_ms.items():
            if v:
                self.stats.counters[f"render_{k}_ms_p50"] = int(np.percentile(v, 50))
        if not getattr(self, "workers", {}):
            # render threads: jobs replaced by a newer one before the thread took them (it was
            # still rendering the last): frames and sweeps the sensors did not deliver
            self.stats.counters["camera_jobs_superseded"] = self.cam_jobs.dropped
            self.stats.counters["lidar_jobs_superseded"] = self.lidar_jobs.dropped
        for k, w in getattr(self, "workers", {}).items():
            # jobs the render process replaced by a newer one before rendering: it was busy
            self.stats.counters[f"{k}_jobs_superseded"] = w.superseded
            self.stats.counters[f"render_pid:{k}"] = int(w.pid or 0)
        return super().publish_health()

    def teardown(self) -> None:
        self.stop_event.set()
        for th in getattr(self, "_threads", []):
            th.join(timeout=2.0)
        for w in getattr(self, "workers", {}).values():
            w.stop()
        server = getattr(self, "server", None)
        if server is not None:
            server.stop()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="lars sim", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="default", help="scenario name (tools/sim/scenarios) or TOML file")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--config", help="SimConfig TOML (vehicle, zenoh, rates); flags override it")
    p.add_argument("--vehicle-id", default=None)
    p.add_argument("--connect", action="append", help="Zenoh endpoint of the router (repeatable)")
    p.add_argument("--mavlink-port", type=int, default=None, help="UDP port MAVSDK listens on (default 14540)")
    p.add_argument("--wind", type=float, nargs=3, metavar=("E", "N", "U"), help="mean wind, m/s, map frame")
    p.add_argument("--gust", type=float, help="gust std, m/s")
    p.add_argument("--render", choices=("thread", "process"), help="camera/LiDAR rendering (default: the config's)")
    p.add_argument("--write-calibration", metavar="FILE", help="write the vehicle's true extrinsics as a calibration file and exit")
    args = p.parse_args(argv)
    data: dict = {}
    if args.config:
        import tomllib

        try:
            data = tomllib.loads(Path(args.config).read_text())
        except (OSError, tomllib.TOMLDecodeError) as e:
            log.error("%s: %s", args.config, e)
            return 2
    data["scenario"] = args.scenario if args.scenario else data.get("scenario", "default")
    if args.seed is not None:
        data["seed"] = args.seed
    if args.vehicle_id:
        data["vehicle_id"] = args.vehicle_id
    if args.connect:
        data.setdefault("zenoh", {})["connect"] = args.connect
    if args.mavlink_port:
        data["mavlink_port"] = args.mavlink_port
    if args.wind:
        data.setdefault("vehicle", {})["wind_mps"] = args.wind
    if args.gust is not None:
        data.setdefault("vehicle", {})["gust_std_mps"] = args.gust
    if args.render:
        data["render"] = args.render
    try:
        cfg = parse_config(data, SimConfig, args.config or "<flags>")
        if args.write_calibration:
            scn = load_scenario(cfg.scenario, seed=cfg.seed)
            Path(args.write_calibration).write_text(dump_toml(calibration_for(scn).model_dump(mode="json")))
            return 0
        load_scenario(cfg.scenario, seed=cfg.seed)  # a bad scenario stops here, with the key named
    except (ConfigError, ScenarioError) as e:
        log.error("%s", e)
        return 2
    setup_logging(cfg.log_level, "sim")
    return SimService(cfg).run()


__all__ = ["SimConfig", "SimService", "TruthBuffer", "calibration_for", "main", "ZenohSettings"]
