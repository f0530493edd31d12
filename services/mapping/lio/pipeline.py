"""LiDAR-inertial odometry pipeline: IMU propagation, deskew, curvature features, scan-to-map IESKF.

Reference time of every result is the **end of the sweep** (the latest point's time); the deskewed
points and ``T_map_body`` refer to it. Inputs arrive on one clock per sensor: LiDAR times plus
``time_offset_lidar_to_imu_ns`` give IMU-clock times (the clock the pipeline runs on).
"""

from __future__ import annotations

import bisect
import logging
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from .deskew import deskew
from .features import ring_curvature, ring_order, select_plane_features
from .geometry import make_T, quat_xyzw_to_rot, rot_to_quat_xyzw, so3_exp, so3_log
from .imu import ImuBuffer, ImuNoise, NavState, propagate, static_init
from .registration import PosePrior, RegistrationConfig, UpdateResult, iterated_update
from .voxel_map import VoxelMap

logger = logging.getLogger(__name__)


def _eye4() -> np.ndarray:
    return np.eye(4)


@dataclass
class LioConfig:
    """All settings of the LIO core (plain values; a service factory fills it from its config)."""

    # extrinsics and timing
    T_body_lidar: np.ndarray = field(default_factory=_eye4)  # (4,4) lidar -> body
    T_body_imu: np.ndarray = field(default_factory=_eye4)  # (4,4) imu -> body (rotation used)
    time_offset_lidar_to_imu_ns: int = 0  # t_imu = t_lidar + offset
    # input gating
    min_range_m: float = 0.5
    max_range_m: float = 120.0
    min_points: int = 200
    # IMU and initialisation
    gravity_m_s2: float = 9.81
    imu_noise: ImuNoise = field(default_factory=ImuNoise)
    init_duration_ns: int = 200_000_000  # static samples averaged for gravity / gyro bias
    init_min_samples: int = 10
    initial_quat_xyzw: tuple[float, float, float, float] | None = None  # else from gravity, yaw 0
    initial_position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    initial_velocity_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # start at the external pose (position and attitude) when one is at hand at initialisation,
    # instead of initial_position_m and gravity-levelled yaw 0: a restart in flight then maps in
    # the frame the vehicle flies in (the autopilot's), not a new one at (0, 0, 0) 6 m up
    init_from_prior: bool = False
    imu_gap_ns: int = 50_000_000  # a longer hole in the IMU stream flags the sweep
    max_imu_extrapolation_ns: int = 500_000_000  # beyond: sweep dropped as "imu_stale"
    # features (eq. 2)
    curvature_half_window: int = 5
    curvature_max: float = 0.02
    feature_voxel_m: float = 0.5
    max_features: int = 2000
    min_features: int = 30
    # map
    voxel_m: float = 1.0
    max_points_per_voxel: int = 20
    map_radius_m: float = 80.0
    map_insert_max_points: int = 20000
    evict_every_n_sweeps: int = 10
    plane_max_thickness_m: float = 0.05
    plane_min_spread_m: float = 0.08
    # registration
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    prior_max_age_ns: int = 200_000_000
    # After this many refused registrations in a row while an external pose holds the state, the
    # map is started over at the held pose (0: never). The map is then in a frame the prior has
    # left (the pose follows the prior, the map does not), and every later match is refused too:
    # an eval trial with gusts refused 231 sweeps in a row and its site map stopped growing.
    # Off by default: at 30 m the split-host rig's flights refuse often enough that rebuilding
    # (and dropping the site map with it) left no site at all (fresh-clone CI).
    rebuild_after_rejections: int = 0
    seed: int = 0


@dataclass
class OdometryResult:
    """Pose of the body at ``stamp_ns`` (sweep end, IMU clock) in the map frame."""

    stamp_ns: int
    T_map_body: np.ndarray  # (4,4)
    velocity_map_m_s: np.ndarray  # (3,) map frame
    angular_velocity_body_rad_s: np.ndarray  # (3,) body frame, bias-corrected, latest IMU input
    covariance: np.ndarray  # (6,6) over [x, y, z (m), rot_x, rot_y, rot_z (rad, map axes)]
    degenerate: bool
    degenerate_axes: tuple[str, ...]  # subset of rot_x, rot_y, rot_z, x, y, z (map axes)
    n_features: int
    n_residuals_used: int
    points_map: np.ndarray  # (N,3) float32, m, deskewed sweep in the map frame
    imu_gap: bool = False  # the IMU stream had a hole: lower confidence
    rejected: bool = False  # registration rejected, pose is the IMU (+prior) prediction
    prior_used: bool = False  # an external pose held the axes the LiDAR did not (or all, if rejected)
    map_rebuilt: bool = False  # the map was started over at this pose (see LioConfig.rebuild_after_rejections)
    rms_residual_m: float = float("nan")
    eigenvalues: np.ndarray = field(default_factory=lambda: np.zeros(6))

    @property
    def position_m(self) -> np.ndarray:
        return self.T_map_body[:3, 3].copy()

    @property
    def quat_xyzw(self) -> np.ndarray:
        return rot_to_quat_xyzw(self.T_map_body[:3, :3])


class LioPipeline:
    """LiDAR-inertial odometry against a bounded voxel map."""

    def __init__(self, config: LioConfig | None = None) -> None:
        self.cfg = config or LioConfig()
        c = self.cfg
        self._R_bl = np.asarray(c.T_body_lidar, np.float64)[:3, :3]
        self._t_bl = np.asarray(c.T_body_lidar, np.float64)[:3, 3]
        self._R_bi = np.asarray(c.T_body_imu, np.float64)[:3, :3]
        self._rng = np.random.default_rng(c.seed)
        self.map = VoxelMap(
            voxel_m=c.voxel_m,
            max_points_per_voxel=c.max_points_per_voxel,
            radius_m=c.map_radius_m,
            plane_max_thickness_m=c.plane_max_thickness_m,
            plane_min_spread_m=c.plane_min_spread_m,
        )
        self.stats: Counter = Counter()
        self._imu = ImuBuffer()
        self._priors: list[tuple[int, PosePrior]] = []
        self._prior_used = False  # whether the last update fused an external pose
        self._rejected_in_row = 0
        self._reset_state()

    # ------------------------------------------------------------------ inputs
    def add_imu(self, stamp_ns: int, gyro_rad_s: np.ndarray, accel_m_s2: np.ndarray) -> bool:
        """Queue one IMU sample; returns False if it was dropped (counted in ``stats``).

        Args:
            stamp_ns: int, ns, IMU clock.
            gyro_rad_s: (3,) float, rad/s, IMU frame.
            accel_m_s2: (3,) float, m/s^2, specific force in the IMU frame (+g on the up axis at rest).
        """
        self.stats["imu"] += 1
        try:
            g = self._R_bi @ np.asarray(gyro_rad_s, np.float64).reshape(3)
            a = self._R_bi @ np.asarray(accel_m_s2, np.float64).reshape(3)
        except (ValueError, TypeError):
            self._count_drop("imu_bad_shape")
            return False
        if self._state is not None and stamp_ns <= self._state.stamp_ns:
            self._count_drop("imu_time_backwards")
            return False
        why = self._imu.add(int(stamp_ns), g, a)
        if why is not None:
            self._count_drop(why)
            return False
        return True

    def add_prior(
        self, stamp_ns: int, position_m: np.ndarray, quat_xyzw: np.ndarray, cov: np.ndarray
    ) -> bool:
        """Queue an external pose estimate (e.g. the autopilot's); used in degenerate directions.

        Args:
            stamp_ns: int, ns, IMU clock.
            position_m: (3,) float, m, body origin in the map frame.
            quat_xyzw: (4,) float, ``R_map_body``.
            cov: (6,6) float over [x, y, z (m^2), rot_x, rot_y, rot_z (rad^2, map axes)]; rotation
                entries may be huge (e.g. 1e6) for a position-only prior.
        """
        self.stats["priors"] += 1
        try:
            p = np.asarray(position_m, np.float64).reshape(3)
            q = np.asarray(quat_xyzw, np.float64).reshape(4)
            C = np.asarray(cov, np.float64).reshape(6, 6)
            ok = np.all(np.isfinite(p)) and np.all(np.isfinite(q)) and np.all(np.isfinite(C))
            ok = ok and np.linalg.norm(q) > 1e-6
            # reorder to [rot, pos] and invert
            perm = [3, 4, 5, 0, 1, 2]
            info = np.linalg.inv(0.5 * (C + C.T)[np.ix_(perm, perm)]) if ok else None
        except (ValueError, TypeError, np.linalg.LinAlgError):
            ok, info = False, None
        if not ok or info is None or not np.all(np.isfinite(info)):
            self._count_drop("prior_bad")
            return False
        if self._priors and stamp_ns <= self._priors[-1][0]:
            self._count_drop("prior_time_backwards")
            return False
        self._priors.append((int(stamp_ns), PosePrior(quat_xyzw_to_rot(q), p, 0.5 * (info + info.T))))
        del self._priors[:-50]
        return True

    # --------------------------------------------------------------- main step
    def register_sweep(
        self, stamp_ns: int, xyz: np.ndarray, t_offset_ns: np.ndarray, ring: np.ndarray
    ) -> OdometryResult | None:
        """Register one sweep; None if it was dropped (reason counted in ``stats``).

        Args:
            stamp_ns: int, ns, LiDAR clock, sweep start.
            xyz: (N,3) float32, m, lidar frame.
            t_offset_ns: (N,) int or float, ns, each point's time after ``stamp_ns``.
            ring: (N,) uint16, ring (beam) index.
        """
        self.stats["sweeps"] += 1
        sweep = self._validate(stamp_ns, xyz, t_offset_ns, ring)
        if sweep is None:
            return None
        pts_l, t_pts, ring, t_ref = sweep
        if not self._ensure_initialized(t_ref):
            return self._drop("not_initialized")
        # 1. IMU propagation from the last state to the sweep end (gravity-aligned, biases in state)
        prop = self._propagate(t_ref)
        if prop is None:
            return None
        pred, P_pred, traj, imu_gap = prop
        # 2. deskew every point to the sweep end, body frame
        pts_b = deskew(pts_l @ self._R_bl.T + self._t_bl, t_pts, traj, pred.R_map_body, pred.p_map_m)
        # 3. plane features: low curvature along each ring (eq. 2), spread evenly
        feat_idx = self._plane_features(pts_l, pts_b, t_pts, ring)
        if feat_idx.size < self.cfg.min_features:
            return self._drop("too_few_features")
        # 4-6. point-to-plane residuals vs. map planes, robust IESKF on SE(3) from the IMU prediction
        upd = self._update(pred, P_pred, pts_b[feat_idx], t_ref)
        self._state, self._P = upd.state, upd.P
        # 7. map update with the deskewed sweep, evict far voxels
        pts_map = pts_b @ upd.state.R_map_body.T + upd.state.p_map_m
        self._rejected_in_row = self._rejected_in_row + 1 if upd.rejected else 0
        rebuilt = False
        n_rebuild = self.cfg.rebuild_after_rejections
        if upd.rejected and self._prior_used and n_rebuild > 0 and self._rejected_in_row >= n_rebuild:
            logger.warning("%d registrations refused in a row: map started over at the pose the external "
                           "pose holds", self._rejected_in_row)
            self.map.clear()
            self.stats["map_rebuilt_after_rejections"] += 1
            self._rejected_in_row = 0
            rebuilt = True
        if not upd.rejected or rebuilt:
            self._update_map(pts_map)
        self._last_sweep_ns = int(stamp_ns)
        self._imu.prune_before(t_ref)
        res = self._result(upd, traj, feat_idx.size, pts_map, imu_gap)
        res.map_rebuilt = rebuilt
        return res

    def _plane_features(self, pts_l, pts_b, t_pts, ring) -> np.ndarray:
        c = self.cfg
        order = ring_order(ring, t_pts)
        if order is None:
            curv = ring_curvature(pts_l, ring, c.curvature_half_window)
            return select_plane_features(
                pts_b, curv, c.curvature_max, c.feature_voxel_m, c.max_features, self._rng
            )
        curv = ring_curvature(pts_l[order], ring[order], c.curvature_half_window)
        sel = select_plane_features(
            pts_b[order], curv, c.curvature_max, c.feature_voxel_m, c.max_features, self._rng
        )
        return np.sort(order[sel])

    # ------------------------------------------------------------------ output
    def map_points(self) -> np.ndarray:
        """Registered local map, (M,3) float32, m, map frame (bounded by radius and per-voxel cap)."""
        return self.map.points()

    @property
    def state(self) -> NavState | None:
        return None if self._state is None else self._state.copy()

    @property
    def initialized(self) -> bool:
        """The navigation state is set (sweeps register)."""
        return self._state is not None

    def reset(self, keep_state: bool = False) -> None:
        """Restart the map. With ``keep_state`` the navigation state (pose, velocity, biases) and IMU
        queue are kept, so it can be called in flight; otherwise the pipeline starts over and needs a
        static start (or the configured initial attitude) again."""
        self.map.clear()
        self.stats["resets"] += 1
        self._priors.clear()
        if not keep_state:
            self._imu.clear()
            self._reset_state()
            # in flight: start again where the external pose says, not at the configured
            # initial pose (which is the take-off's), so wait for one (init_from_prior)
            self._restart_waits_for_prior = self.cfg.init_from_prior

    # --------------------------------------------------------------- internals
    def _reset_state(self) -> None:
        self._restart_waits_for_prior = False
        self._state: NavState | None = None
        self._P = np.eye(15)
        self._last_sweep_ns: int | None = None
        self._n_map_updates = 0

    def _count_drop(self, reason: str) -> None:
        if self.stats["dropped_" + reason] == 0:
            logger.warning("LIO dropped input: %s (logged once per kind, see stats)", reason)
        self.stats["dropped_" + reason] += 1

    def _drop(self, reason: str) -> None:
        """Count a dropped sweep (sweep-level reasons only)."""
        self.stats["sweeps_dropped"] += 1
        self._count_drop(reason)
        return None

    def _validate(self, stamp_ns, xyz, t_offset_ns, ring):
        try:
            xyz = np.asarray(xyz)
            t_off = np.asarray(t_offset_ns)
            ring = np.asarray(ring)
            n = xyz.shape[0] if xyz.ndim == 2 else -1
            shapes_ok = xyz.ndim == 2 and xyz.shape[1] == 3 and t_off.shape == (n,) and ring.shape == (n,)
        except (ValueError, TypeError, IndexError):
            shapes_ok = False
        if not shapes_ok:
            return self._drop("bad_shape")
        if xyz.shape[0] == 0:
            return self._drop("empty")
        if self._last_sweep_ns is not None and stamp_ns <= self._last_sweep_ns:
            return self._drop("time_backwards")
        if xyz.dtype not in (np.float32, np.float64):
            xyz = xyz.astype(np.float64)
        if np.issubdtype(t_off.dtype, np.integer):
            fin = np.isfinite(xyz).all(axis=1) & (t_off >= 0)
        else:
            t_off = t_off.astype(np.float64, copy=False)
            fin = np.isfinite(xyz).all(axis=1) & np.isfinite(t_off) & (t_off >= 0)
        with np.errstate(invalid="ignore", over="ignore"):
            r2 = np.einsum("ni,ni->n", xyz, xyz)
            in_rng = (r2 >= self.cfg.min_range_m**2) & (r2 <= self.cfg.max_range_m**2)
        self.stats["points_dropped_nonfinite"] += int(xyz.shape[0] - np.count_nonzero(fin))
        keep = fin & in_rng
        self.stats["points_dropped_range"] += int(np.count_nonzero(fin) - np.count_nonzero(keep))
        if not keep.all():
            xyz, t_off, ring = xyz[keep], t_off[keep], ring[keep]
        if xyz.shape[0] < self.cfg.min_points:
            return self._drop("too_few_points")
        t_off_i = (
            t_off.astype(np.int64)
            if np.issubdtype(t_off.dtype, np.integer)
            else np.rint(t_off).astype(np.int64)
        )
        t_pts = int(stamp_ns) + int(self.cfg.time_offset_lidar_to_imu_ns) + t_off_i
        t_ref = int(t_pts.max())
        if self._state is not None and t_ref <= self._state.stamp_ns:
            return self._drop("time_backwards")
        return xyz.astype(np.float64), t_pts, ring, t_ref

    def _ensure_initialized(self, t_ref: int) -> bool:
        if self._state is not None:
            return True
        c = self.cfg
        t, g, a = self._imu.arrays()
        if t.size < c.init_min_samples or t[-1] - t[0] < c.init_duration_ns:
            return False
        sel = t <= t[0] + c.init_duration_ns
        if sel.sum() < c.init_min_samples or t[sel][-1] > t_ref:
            return False
        R0 = None if c.initial_quat_xyzw is None else quat_xyzw_to_rot(np.asarray(c.initial_quat_xyzw))
        p0 = np.asarray(c.initial_position_m, np.float64)
        v0 = np.asarray(c.initial_velocity_m_s, np.float64)
        prior = self._current_prior(int(t[sel][-1])) if c.init_from_prior else None
        if prior is None and self._restart_waits_for_prior:
            self.stats["restart_waiting_for_prior"] += 1
            self._imu.prune_before(int(t[-1]) - c.init_duration_ns)  # the window moves on with the IMU
            return False
        self._restart_waits_for_prior = False
        if prior is not None:
            R0, p0 = prior.R_map_body.copy(), prior.p_map_m.copy()
            v0 = self._prior_velocity(int(t[sel][-1]))
            self.stats["initialised_from_prior"] += 1
        R, bg, ba, static = static_init(t[sel], g[sel], a[sel], c.gravity_m_s2, R0)
        if prior is not None:
            # in flight the mean rate and specific force hold the motion, not the biases (a
            # smooth turn passes the static test): the gyro bias is the mean rate less the
            # prior's turn rate over the window, the accel bias is left to the filter
            bg = g[sel].mean(axis=0) - self._prior_rate(int(t[sel][0]), int(t[sel][-1]))
            ba = np.zeros(3)
        elif not static:
            logger.warning("LIO initialised from IMU samples that do not look static")
            self.stats["init_not_static"] += 1
        self._state = NavState(int(t[sel][-1]), R, p0, v0, bg, ba)
        self._P = np.diag([1e-4, 1e-4, 1e-6] + [1e-6] * 3 + [1e-2] * 3 + [1e-5] * 3 + [1e-2] * 3)
        if prior is not None:  # in flight: velocity from the prior's track, attitude as good as the prior's
            C = np.linalg.inv(prior.information)
            self._P[0:3, 0:3], self._P[3:6, 3:6] = C[0:3, 0:3], C[3:6, 3:6]
            self._P[6:9, 6:9] = np.eye(3) * 0.25
        self._imu.prune_before(self._state.stamp_ns)
        self.stats["initialised"] += 1
        return True

    def _propagate(self, t_ref: int):
        st = self._state
        t, g, a = self._imu.window(st.stamp_ns, t_ref)
        last = self._imu.last_stamp_ns
        if last is None or t_ref - last > self.cfg.max_imu_extrapolation_ns:
            return self._drop("imu_stale")
        pred, P, traj, max_gap = propagate(
            st, self._P, t, g, a, t_ref, self.cfg.imu_noise, self.cfg.gravity_m_s2, self.cfg.imu_gap_ns
        )
        gap = max_gap > self.cfg.imu_gap_ns
        if gap:
            self.stats["imu_gaps"] += 1
        return pred, P, traj, gap

    def _prior_velocity(self, t_ref: int, span_ns: int = 500_000_000) -> np.ndarray:
        """Velocity (3,) m/s from the external poses of the last `span_ns` before t_ref (a line
        fit through their positions); zero with fewer than two over at least 0.1 s."""
        pts = [(ts, pr.p_map_m) for ts, pr in self._priors if t_ref - span_ns <= ts <= t_ref + self.cfg.prior_max_age_ns]
        if len(pts) < 2 or pts[-1][0] - pts[0][0] < 100_000_000:
            return np.zeros(3)
        tt = np.array([p[0] for p in pts], np.float64) * 1e-9
        P = np.array([p[1] for p in pts])
        tt -= tt.mean()
        return (tt @ (P - P.mean(axis=0))) / float(tt @ tt)

    def _prior_rate(self, t0: int, t1: int) -> np.ndarray:
        """Body angular rate (3,) rad/s between the external poses nearest t0 and t1 (zero
        without two poses at least 0.1 s apart within prior_max_age_ns of those times)."""
        if not self._priors:
            return np.zeros(3)
        ta, a = min(self._priors, key=lambda e: abs(e[0] - t0))
        tb, b = min(self._priors, key=lambda e: abs(e[0] - t1))
        age = self.cfg.prior_max_age_ns
        if abs(ta - t0) > age or abs(tb - t1) > age or tb - ta < 100_000_000:
            return np.zeros(3)
        return so3_log(a.R_map_body.T @ b.R_map_body) / ((tb - ta) * 1e-9)

    def _current_prior(self, t_ref: int) -> PosePrior | None:
        """The external pose at `t_ref`: interpolated between the entries either side of it (the
        position linearly, the attitude on SO(3)) when both are within prior_max_age_ns, else the
        nearest entry within that age, else None. The newest entry was taken up to 0.2 s after
        the sweep (sweeps are processed late), 0.4 m away at 2 m/s."""
        age = self.cfg.prior_max_age_ns
        if not self._priors:
            return None
        stamps = [ts for ts, _ in self._priors]
        k = bisect.bisect_left(stamps, t_ref)
        before = self._priors[k - 1] if k > 0 else None
        after = self._priors[k] if k < len(self._priors) else None
        if before is not None and after is not None and t_ref - before[0] <= age and after[0] - t_ref <= age:
            (ta, a), (tb, b) = before, after
            if tb == t_ref:
                return b
            f = (t_ref - ta) / (tb - ta)
            R = a.R_map_body @ so3_exp(f * so3_log(a.R_map_body.T @ b.R_map_body))
            return PosePrior(R, a.p_map_m + f * (b.p_map_m - a.p_map_m), b.information)
        near = min((e for e in (before, after) if e is not None), key=lambda e: abs(e[0] - t_ref))
        return near[1] if abs(near[0] - t_ref) <= age else None

    def _update(self, pred: NavState, P_pred: np.ndarray, feats_b: np.ndarray, t_ref: int) -> UpdateResult:
        prior = self._current_prior(t_ref)
        self._prior_used = False
        if self.map.n == 0:
            # first sweep: the map is built at the predicted pose
            return UpdateResult(pred, P_pred, False, (), np.zeros(6), 0, float("nan"), 0, False, False)
        upd = iterated_update(pred, P_pred, feats_b, self.map, self.cfg.registration, prior)
        self._prior_used = prior is not None and upd.degenerate
        if upd.degenerate:
            self.stats["degenerate_sweeps"] += 1
        if upd.rejected:
            self.stats["registration_rejected"] += 1
        return upd

    def _update_map(self, pts_map: np.ndarray) -> None:
        n = pts_map.shape[0]
        # random order (with repeats): each voxel keeps the first K points, which must not be one ring
        idx = self._rng.integers(0, n, size=min(n, self.cfg.map_insert_max_points))
        self.map.insert(pts_map[idx])
        self._n_map_updates += 1
        if self._n_map_updates % self.cfg.evict_every_n_sweeps == 0:
            self.map.evict(self._state.p_map_m)

    def _result(
        self, upd: UpdateResult, traj, n_feat: int, pts_map: np.ndarray, imu_gap: bool
    ) -> OdometryResult:
        st = upd.state
        perm = [3, 4, 5, 0, 1, 2]
        cov = upd.P[np.ix_(perm, perm)]
        w = traj.w[-1] if traj.w.shape[0] else np.zeros(3)
        self.stats["sweeps_ok"] += 1
        return OdometryResult(
            stamp_ns=int(st.stamp_ns),
            T_map_body=make_T(st.R_map_body, st.p_map_m),
            velocity_map_m_s=st.v_map_m_s.copy(),
            angular_velocity_body_rad_s=np.asarray(w, np.float64).copy(),
            covariance=cov,
            degenerate=upd.degenerate,
            degenerate_axes=upd.degenerate_axes,
            n_features=int(n_feat),
            n_residuals_used=int(upd.n_residuals),
            points_map=pts_map.astype(np.float32),
            imu_gap=imu_gap,
            rejected=upd.rejected,
            prior_used=self._prior_used,
            rms_residual_m=upd.rms_m,
            eigenvalues=upd.eigenvalues,
        )
