"""The LiDAR lock: how far the autopilot's estimate has walked since the landing site was chosen.

The LIO takes x, y and yaw from the autopilot (``lio.prior_axes = "xy_yaw"``), so its sweeps
land in the map where the autopilot's estimate puts them, and that estimate walks like GNSS
(0.1 m over a landing, the largest part of the touchdown error in the evaluation). The site was
chosen in the frame of the sweeps mapped just before FINAL. Every sweep of those last
``reference_s`` is kept; when FINAL starts they become a reference map of small planes, and each
FINAL sweep is registered against it by point-to-plane Gauss-Newton over a translation and a
yaw about the vehicle. The walls, trunks, cars and crowns round the site hold x and y; the
ground holds only z. The offset that puts the sweep onto the reference is how far to move the
vehicle's pose to be in the site's frame again, filtered over sweeps as a random walk.

Where nothing upright is seen (flat open ground), x and y are not observable: the sweep is
counted ``unobservable`` and the filter only predicts. Sweeps taken while the vehicle crosses
sideways are not measured, nor those seen from another view (over ``max_distance_m`` beside or
``max_climb_m`` above where the reference was seen: there the planes match other parts of the
same trees); slow out there for ``reanchor_s``, the lock starts a new chain from those sweeps
(flight carries its correction across). Only a measured sweep's offset is published. Offline
on rendered FINAL descents (10 m -> 0.5 m) over four cluttered worlds the error against the
truth was 1.1-1.3 cm on average where the walk since the reference was 6.7 cm, 15 cm at the end
(``tools/bench/bench_lidar_lock.py``, BENCHMARKS.md).
"""

from __future__ import annotations

import logging
import math
import threading
from collections import Counter, deque
from dataclasses import dataclass

import numpy as np

from .lio.voxel_map import VoxelMap

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LidarLockConfig:
    """Plain settings (the service's ``[lidar_lock]`` table fills them)."""

    # the sweeps of this long before the lock starts make the reference (MAP's hover). 10 s,
    # the end of APPROACH and MAP's descent from search altitude in it, landed worse in the
    # evaluation than 3 s (session 19: no gain over flying without the lock in 17 trials, where
    # 3 s took 0.120 m to 0.076 m in 13): the view from 10-16 m is another view
    reference_s: float = 3.0
    reference_points_per_sweep: int = 20_000  # a random subset of each (7 MB for 3 s at 10 Hz)
    voxel_m: float = 1.0
    plane_max_thickness_m: float = 0.05
    plane_min_spread_m: float = 0.1
    sweep_points: int = 6_000  # upright points of each FINAL sweep matched at most
    upright_max_normal_z: float = 0.8  # a plane this far from level holds x and y ("upright")
    level_points: int = 1_500  # the level ones matched with them (they hold z)
    iterations: int = 6
    max_residual_m: float = 0.3
    sigma_m: float = 0.05
    kernel_scale_m: float = 0.1
    min_upright_points: int = 30
    # the upright planes' information in the weakest horizontal direction, as 1 / std in m:
    # rendered descents 90-330 over cluttered worlds down to 3.4 m; none over flat grass
    min_information_per_m: float = 30.0
    # the residuals of one sweep are not independent (each plane is matched by many points):
    # their standard deviation is taken this many times the Gauss-Newton one
    error_inflation: float = 4.0
    min_std_m: float = 0.01
    walk_m_sqrt_s: float = 0.03  # the filter's random walk (the autopilot's is 0.02 in the simulator)
    max_offset_m: float = 0.5  # a larger offset is a wrong match, not the walk: sweep refused
    gate_sigmas: float = 4.0  # innovations beyond this many standard deviations are refused
    min_yaw_information: float = 1e4  # below (1/rad^2 units) the yaw is left out of the solve
    # sweeps from farther than this sideways from where the reference was seen (the vehicle's
    # mean position over it), or from higher above it than max_climb_m, are not measured: the
    # view changes and the planes are matched to other parts of the same things. On rendered
    # FINALs that crossed 5-8 m (bench_lidar_lock --manoeuvres final_transit, session 20) the
    # sweeps measured from 5-7 m beside were 13-26 cm off the truth on average; with 2.5 m and a
    # new chain out there flight's position error at the end was 7.5-13 cm against 9-18 cm
    # with 7 m (14 cm without the lock); straight descents are not affected
    max_distance_m: float = 2.5
    max_climb_m: float = 2.0
    # sweeps taken while the vehicle moves faster than this sideways neither go into the
    # reference (smeared by the motion) nor are measured ("moving"): on rendered FINALs that
    # crossed 5-8 m at up to 1.5 m/s the lock was 7-20 cm off while crossing (tools/bench/
    # bench_lidar_lock.py), and in the evaluation (session 19) a FINAL that crossed 9.4 m held
    # the 16 cm the LIO was off while crossing down to the ground (0.19 m against 0.05 m without)
    max_speed_m_s: float = 0.3
    # A FINAL onto a site farther than max_distance_m is not measured against the reference.
    # Once the vehicle has been slow this long out there, the sweeps of that time become a new
    # reference, a new ``chain``: its offsets are the walk since it, not since the site's
    # choice, and flight carries the correction it held across (in the autopilot's frame, where
    # the LIO's own error of the crossing is not). 0: no new chains. Linking the new reference
    # to the old one by the old one's offsets over the same sweeps (so the chain goes on) was
    # tried and left out: from beside the old view those offsets are the biased ones
    reanchor_s: float = 1.0


@dataclass(frozen=True)
class LockFix:
    """The lock after one sweep: ``offset_m`` (2,) to add to the sweep's pose x/y (None before a
    first measurement), ``std_m`` its standard deviation, ``measured`` whether this sweep updated
    it, ``why`` the reason when it did not."""

    stamp_ns: int
    offset_m: np.ndarray | None
    std_m: float
    measured: bool
    why: str = ""
    information_per_m: float = 0.0
    chain: int = 0  # the reference it is against: 0 the site's own, then each one anchored out of its reach


class LidarLock:
    """Keeps the reference sweeps, builds the reference at ``start``, and measures each sweep."""

    def __init__(self, settings: LidarLockConfig | None = None, seed: int = 0) -> None:
        self.s = settings or LidarLockConfig()
        self._rng = np.random.default_rng(seed)
        self._recent: deque[tuple[int, np.ndarray, np.ndarray]] = deque()
        self.ref: VoxelMap | None = None
        self.counts: Counter = Counter()
        self._x: np.ndarray | None = None  # offset (2,)
        self._P = np.zeros((2, 2))
        self._t_ns: int | None = None
        self._gen = 0
        self.ref_xyz = np.zeros(3)  # the vehicle's mean position over the reference sweeps
        self.chain = 0
        self._gather: list[tuple[int, np.ndarray, np.ndarray]] = []  # slow sweeps out of reach (reanchor_s)
        self._reanchoring = False
        self._pending: tuple[VoxelMap, np.ndarray, int] | None = None  # built, not yet in use
        self._building: threading.Thread | None = None
        self._mu = threading.Lock()

    @property
    def active(self) -> bool:
        """Started (the reference built or being built)."""
        return self._building is not None

    # ---- reference ---------------------------------------------------------------------
    def remember(self, stamp_ns: int, points_map: np.ndarray, vehicle_xyz: np.ndarray,
                 vehicle_velocity: np.ndarray | None = None) -> None:
        """Keep (a random subset of) a sweep's points in the map frame, and where the vehicle was
        (map frame), for a later reference; not one taken while crossing faster than
        max_speed_m_s (smeared by the motion, as a sweep to measure would be)."""
        pos = np.asarray(vehicle_xyz, np.float64).reshape(-1)
        if pos.shape != (3,) or not np.all(np.isfinite(pos)):
            return
        if vehicle_velocity is not None and float(np.hypot(*np.asarray(vehicle_velocity, float)[:2])) > self.s.max_speed_m_s:
            self._trim(stamp_ns)
            return
        pts = self._reference_points(points_map)
        if pts is None:
            return
        self._recent.append((int(stamp_ns), pts, pos.copy()))
        self._trim(stamp_ns)

    def _reference_points(self, points_map: np.ndarray) -> np.ndarray | None:
        """A sweep's finite points (float32), a random reference_points_per_sweep of them; None if none."""
        pts = np.asarray(points_map, np.float32)
        if pts.ndim != 2 or pts.shape[1] != 3:
            return None
        pts = pts[np.isfinite(pts).all(axis=1)]
        n = self.s.reference_points_per_sweep
        if pts.shape[0] > n:
            pts = pts[self._rng.choice(pts.shape[0], n, replace=False)]
        return pts if pts.shape[0] else None

    def _trim(self, stamp_ns: int) -> None:
        while self._recent and self._recent[0][0] < stamp_ns - int(self.s.reference_s * 1e9):
            self._recent.popleft()

    def start(self, wait: bool = True) -> bool:
        """Build the reference from the sweeps remembered; False (and inactive) with none.

        Building takes ~1.6 s for 100 sweeps on this machine (2-core EPYC): with ``wait=False`` it
        runs on a thread of its own and ``add_sweep`` answers ``building`` until it is done, so
        the caller's sweep loop (odometry, the hazard watch) does not stall as FINAL starts."""
        self.stop()
        if not self._recent:
            self.counts["no_reference"] += 1
            return False
        self._building = self._spawn(list(self._recent), 0)
        if wait:
            self._building.join()
        self.counts["started"] += 1
        return True

    def _spawn(self, sweeps: list, chain: int) -> threading.Thread:
        pts = [w[1] for w in sweeps]
        xyz = np.mean([w[2] for w in sweeps], axis=0)  # where it was seen from
        th = threading.Thread(target=self._build, args=(pts, xyz, chain, self._gen), name="lidar-lock", daemon=True)
        th.start()
        return th

    def _build(self, pts: list[np.ndarray], xyz: np.ndarray, chain: int, gen: int) -> None:
        s = self.s
        n_sweeps = len(pts)
        try:
            ref = VoxelMap(voxel_m=s.voxel_m, max_points_per_voxel=30, radius_m=1e9,
                           plane_max_thickness_m=s.plane_max_thickness_m, plane_min_spread_m=s.plane_min_spread_m)
            allp = np.concatenate(pts).astype(np.float64)
            ref.insert(allp[np.random.default_rng(gen).permutation(allp.shape[0])])
        except Exception:  # the lock stays "building" (never measures); FINAL flies without it
            log.exception("LiDAR lock: building the reference failed")
            self.counts["build_failed"] += 1
            return
        with self._mu:
            if gen != self._gen:  # stopped meanwhile
                return
            self._pending = (ref, xyz, chain)  # add_sweep takes it up (the sweep loop's thread)
        log.info("LiDAR lock: reference %d of %d sweeps, %d voxels, %d planes, seen from (%.1f, %.1f, %.1f)",
                 chain, n_sweeps, ref.n, int(ref.plane_ok[: ref.n].sum()), *xyz)

    @property
    def ready(self) -> bool:
        """The reference is built (measuring from the next sweep on)."""
        return self.ref is not None or self._pending is not None

    def _install(self) -> None:
        with self._mu:
            if self._pending is None:
                return
            (self.ref, self.ref_xyz, chain), self._pending = self._pending, None
        if chain != self.chain:  # a new chain starts unmeasured: its first sweeps set its zero (flight's side)
            self._x, self._P = None, np.zeros((2, 2))
        self.chain, self._reanchoring = chain, False

    def stop(self) -> None:
        """End the lock (the sweeps remembered stay)."""
        with self._mu:
            self._gen += 1  # a build still running is dropped when it ends
            self._building = None
            self.ref = None
            self._x, self._P, self._t_ns = None, np.zeros((2, 2)), None
            self._gather, self._reanchoring, self.chain, self._pending = [], False, 0, None

    def clear(self) -> None:
        """End the lock and forget the sweeps remembered (the map frame changed)."""
        self.stop()
        self._recent.clear()

    # ---- per sweep ---------------------------------------------------------------------
    def add_sweep(self, stamp_ns: int, points_map: np.ndarray, vehicle_xyz: np.ndarray,
                  vehicle_velocity: np.ndarray | None = None) -> LockFix:
        """Measure one sweep (map frame, at the LIO's pose ``vehicle_xyz``) against the reference
        and filter; ``vehicle_velocity`` (3,) m/s map frame, when given, counts the sweeps taken
        faster than max_speed_m_s ("moving")."""
        if not self.active:
            raise RuntimeError("LidarLock.add_sweep before start")
        pos = np.asarray(vehicle_xyz, np.float64).reshape(3)
        self._install()
        if self.ref is None:
            self.counts["building"] += 1
            return self._fix(stamp_ns, False, "building")
        self._predict(int(stamp_ns))
        moving = vehicle_velocity is not None and float(np.hypot(*np.asarray(vehicle_velocity, float)[:2])) > self.s.max_speed_m_s
        far = float(np.hypot(*(pos[:2] - self.ref_xyz[:2]))) > self.s.max_distance_m
        climbed = pos[2] - self.ref_xyz[2] > self.s.max_climb_m
        if far or climbed:
            self.counts["out_of_reference"] += 1
            if far and not moving and not climbed:
                self._gather_sweep(int(stamp_ns), points_map, pos)
            else:
                self._gather = []  # a new reference is made of slow sweeps in a row
            return self._fix(stamp_ns, False, "out_of_reference")
        self._gather = []
        if moving:
            self.counts["moving"] += 1  # not measured (see max_speed_m_s)
            return self._fix(stamp_ns, False, "moving")
        z = self._measure(np.asarray(points_map, np.float64), pos)
        if isinstance(z, str):
            self.counts[z] += 1
            return self._fix(stamp_ns, False, z)
        dxy, R, info, _, _ = z
        if self._x is None:
            self._x, self._P = dxy, R
        else:
            S = self._P + R
            v = dxy - self._x
            if float(v @ np.linalg.solve(S, v)) > self.s.gate_sigmas ** 2:
                self.counts["gated"] += 1
                return self._fix(stamp_ns, False, "gated", info)
            K = self._P @ np.linalg.inv(S)
            self._x = self._x + K @ v
            self._P = (np.eye(2) - K) @ self._P
        self.counts["measured"] += 1
        return self._fix(stamp_ns, True, "", info)

    def _gather_sweep(self, stamp_ns: int, points_map: np.ndarray, pos: np.ndarray) -> None:
        """Slow out of the reference's reach: after reanchor_s of such sweeps, a new chain of them."""
        if self.s.reanchor_s <= 0 or self._reanchoring:
            return
        pts = self._reference_points(points_map)
        if pts is None:
            return
        self._gather.append((stamp_ns, pts, pos.copy()))
        if stamp_ns - self._gather[0][0] >= int(self.s.reanchor_s * 1e9):
            self._reanchoring = True
            self.counts["reanchored"] += 1
            self._building = self._spawn(self._gather, self.chain + 1)
            self._gather = []

    def _predict(self, t_ns: int) -> None:
        if self._t_ns is not None and self._x is not None:
            dt = max(0.0, (t_ns - self._t_ns) * 1e-9)
            self._P = self._P + np.eye(2) * self.s.walk_m_sqrt_s ** 2 * dt
        self._t_ns = t_ns

    def _fix(self, stamp_ns, measured, why, info=0.0) -> LockFix:
        std = math.sqrt(float(np.max(np.linalg.eigvalsh(self._P)))) if self._x is not None else math.inf
        return LockFix(int(stamp_ns), None if self._x is None else self._x.copy(), std, measured, why,
                       float(info), self.chain)

    def _measure(self, pts: np.ndarray, pos: np.ndarray):
        """(offset (2,), its covariance (2,2), information per m, upright points, yaw) or why not."""
        s, ref = self.s, self.ref
        if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] == 0:
            return "empty"
        pts = pts[np.isfinite(pts).all(axis=1)]
        # every point in an upright plane's voxel (upright ones are few: 1-5% of a sweep), and a
        # random share of the rest; the offset is under max_offset_m, so the voxel holds
        n0, ok0 = ref.own_planes(pts)
        upright = np.flatnonzero(ok0 & (np.abs(n0[:, 2]) < s.upright_max_normal_z))
        if upright.size < s.min_upright_points:
            return "unobservable"
        if upright.size > s.sweep_points:
            upright = self._rng.choice(upright, s.sweep_points, replace=False)
        level = np.flatnonzero(ok0 & (np.abs(n0[:, 2]) >= s.upright_max_normal_z))
        if level.size > s.level_points:
            level = self._rng.choice(level, s.level_points, replace=False)
        q = np.concatenate([pts[upright], pts[level]]) - pos  # about the vehicle
        x = np.zeros(4)  # dx, dy, dz, yaw
        use_yaw = True
        H = np.zeros((4, 4))
        nv = np.zeros((0, 3))
        for _ in range(s.iterations):
            c, si = math.cos(x[3]), math.sin(x[3])
            qr = np.stack([c * q[:, 0] - si * q[:, 1], si * q[:, 0] + c * q[:, 1], q[:, 2]], axis=1)
            pw = pos + qr + x[:3]
            nrm, cen, ok = ref.match_planes(pw, s.max_residual_m)
            if int(ok.sum()) < s.min_upright_points:
                return "no_match"
            nv, a = nrm[ok], qr[ok]
            r = np.einsum("ni,ni->n", nv, pw[ok] - cen[ok])
            J = np.concatenate([nv, (nv[:, 1] * a[:, 0] - nv[:, 0] * a[:, 1])[:, None]], axis=1)
            w = 1.0 / (1.0 + (r / s.kernel_scale_m) ** 2) / s.sigma_m ** 2
            Jw = J * w[:, None]
            H, g = J.T @ Jw, Jw.T @ r
            if H[3, 3] < s.min_yaw_information:
                use_yaw = False
            k = 4 if use_yaw else 3
            dx = np.zeros(4)
            try:
                dx[:k] = -np.linalg.solve(H[:k, :k] + 1e-9 * np.eye(k), g[:k])
            except np.linalg.LinAlgError:
                return "singular"
            x += dx
            if np.linalg.norm(dx[:3]) < 1e-4 and abs(dx[3]) < 1e-6:
                break
        up = np.abs(nv[:, 2]) < s.upright_max_normal_z
        n_up = int(up.sum())
        Hu = (nv[up, :2] * (1.0 / s.sigma_m ** 2)).T @ nv[up, :2]
        info = math.sqrt(max(float(np.linalg.eigvalsh(Hu)[0]), 0.0))
        if n_up < s.min_upright_points or info < s.min_information_per_m:
            return "unobservable"
        if not np.all(np.isfinite(x)) or float(np.hypot(x[0], x[1])) > s.max_offset_m:
            return "offset_too_large"
        k = 4 if use_yaw else 3
        try:
            C = np.linalg.inv(H[:k, :k])[:2, :2] * s.error_inflation ** 2
        except np.linalg.LinAlgError:
            return "singular"
        C = 0.5 * (C + C.T) + np.eye(2) * s.min_std_m ** 2
        return x[:2].copy(), C, info, n_up, float(x[3])
