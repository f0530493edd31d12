"""The mapping service (compute host): LiDAR-inertial odometry, semantic map, landing sites.

Per sweep:
1. feed the IMU samples (and, optionally, the autopilot's estimate as a prior) to the LIO core;
2. register the sweep -> publish `mapping/odometry`;
3. label the deskewed points with the mask nearest in time (camera pose interpolated to the
   mask's capture time) and add them to the semantic voxel map;
and, on a worker thread so a search never stalls odometry:
4. at `sites.rate_hz`, search the semantic map for landing sites -> `mapping/landing_sites`,
   re-testing the site flight is landing on (the `flight/state` target) whatever its rank;
5. at `snapshot.rate_hz`, publish a downsampled semantic map -> `mapping/map`;
and every sweep while flight is landing on a site, watch the site for something new standing
on it (hazards.py) -> `mapping/hazards`, which the mission aborts on at once.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections import deque
from typing import Any, Literal

import numpy as np
from pydantic import Field, model_validator

from services.runtime import Bus, Fifo, Service, ServiceConfig, StrictModel
from services.runtime.calibration import Calibration, load_calibration
from shared_schema import messages as msg
from shared_schema.classes import NUM_CLASSES
from shared_schema.keys import (
    FLIGHT_STATE,
    FLIGHT_TELEMETRY,
    IMU,
    LIDAR_POINTS,
    MAPPING_HAZARDS,
    MAPPING_MAP,
    MAPPING_ODOMETRY,
    MAPPING_SITES,
    VISION_MASK,
)

from .closelook import CloseLook, CloseLookConfig
from .fusion import SemanticVoxelMap, label_points
from .hazards import HazardConfig, SiteWatch
from .lidarlock import LidarLock, LidarLockConfig, LockFix
from .lio.pipeline import LioConfig, LioPipeline
from .lio.registration import RegistrationConfig
from .sites import SiteSearchConfig, SiteSearchResult, search_sites
from .transit import CorridorConfig, corridor_tops

log = logging.getLogger(__name__)

WORKER_JOIN_S = 10.0  # at stop, how long the site search in flight may take to finish

AXES = ("x", "y", "z", "roll", "pitch", "yaw")
_LIO_AXIS_NAMES = {"x": "x", "y": "y", "z": "z", "rot_x": "roll", "rot_y": "pitch", "rot_z": "yaw"}


class LioSettings(StrictModel):
    """The LIO core's knobs that a user tunes; everything else keeps the core's defaults."""

    # 2 m voxels and 8 cm plane thickness: at 10-30 m the Bpearl's rings lie 1.5-3 m apart on the
    # ground, so 1 m voxels hold one ring (a line, not a plane) and the LiDAR barely constrains
    # the descent (tools/bench/eval_lio.py: ATE 0.29 m instead of divergence on the 30 m descent)
    voxel_m: float = Field(2.0, gt=0)
    plane_max_thickness_m: float = Field(0.08, gt=0)
    # a map voxel's points make a plane only when they spread this far (RMS) along its second
    # axis. A descent lays each ring a little further in on every sweep, so 2 m voxels fill with
    # lines centimetres to decimetres apart whose fitted normals tilt by the range noise over the
    # gap and pull the registration sideways: at the core's 0.08 m the evaluation's 30 m descent
    # over random world 7 went 77 m sideways (ATE 76.6 m; default world 0.51 m), at 0.2 m 0.31 m
    # (0.18 m), and the height error fell 2-4x on every cluttered flight. 0.15 and 0.25-0.3 m
    # also end the divergence (0.9-1.8 m: x/y drift over the flat last metres, where the prior
    # holds them in this service); 0.45 m is worse than 0.2 on all 7 (tools/bench/eval_lio.py)
    plane_min_spread_m: float = Field(0.2, gt=0)
    map_radius_m: float = Field(80.0, gt=0)
    max_features: int = Field(2000, ge=50)
    max_range_m: float = Field(100.0, gt=0)
    min_range_m: float = Field(0.5, ge=0)
    # the autopilot estimate (flight/telemetry) holds x, y and yaw where the ground is flat and the
    # LiDAR cannot (eval_lio: 20-67 m drift without it on flat ground, 0.14-0.18 m with it)
    use_autopilot_prior: bool = True
    # horizontal sigma of the autopilot position per telemetry message. It is what x and y follow
    # (prior_axes "xy_yaw"): a loose one lets the filter trust its own IMU-integrated position
    # instead, which drifts. Under a 1 m prior the LIO frame wandered 1.5 m in 20 s over a flat
    # pad; at 0.2 m it still left the autopilot by 0.4-1.2 m during FINAL descents
    # (tests/tools/test_closed_loop.py, trace.npz; one touchdown on the pad's edge); at 0.05 m
    # it stays within 0.04 m median, 0.18 m max, and the touchdown's own error fell from 0.09 to
    # 0.04 m (one CI-world flight each)
    prior_position_std_m: float = Field(0.05, gt=0)
    prior_height_std_m: float = Field(0.2, gt=0)  # used where the LiDAR does not hold z
    prior_attitude_std_deg: float = Field(2.0, gt=0)
    # the autopilot's roll and pitch hold the LIO's on every sweep with this sigma (0: not; see
    # RegistrationConfig.prior_tilt_std_rad): the LiDAR sees the tilt only against a map built in
    # it, and near the ground (short lever arms) and just after a start the accelerometer's bias
    # tilts the filter by bias / g (closed loop default 123: 0.55 deg from the takeoff to the
    # touchdown, the ground seen from 10 m 9.6 cm off; 0.16 deg with 0.3 here, 0.01-0.03 with
    # 0.1). The autopilot's attitude is better than that: PX4 estimates the bias with GNSS
    prior_tilt_std_deg: float = Field(0.1, ge=0)
    # which axes the prior holds: "xy_yaw" always (the LiDAR keeps z, roll, pitch), or only the
    # "degenerate" ones. Degenerate-only let the LIO frame wander 0.6-2 m from the autopilot's
    # over rolling grass while a site was mapped, and the touchdown missed it by 0.3-0.5 m
    # (tests/tools/test_closed_loop.py, trace.npz); see RegistrationConfig.prior_axes
    prior_axes: Literal["degenerate", "xy_yaw"] = "xy_yaw"
    # start the LIO over (map cleared, attitude from the autopilot again) when flight's TAKEOFF
    # ends. Sweeps taken from a few centimetres to a metre over the ground tilted the LIO by
    # 0.2-0.7 deg in its first second of flight, and nothing undoes a tilt afterwards (the map
    # is built in it, the IMU's accelerometer bias takes it up): ground seen from 10 m then lies
    # 3-12 cm off where it is, and the site with it (closed loops default 111 and random 100)
    restart_after_takeoff: bool = True
    imu_wait_s: float = Field(0.1, ge=0, le=1.0)  # how long a sweep waits for the IMU that covers it


class FusionSettings(StrictModel):
    voxel_size_m: float = Field(0.15, gt=0)
    max_voxels: int = Field(1_500_000, ge=1000)
    max_mask_age_ms: float = Field(150.0, gt=0)  # a sweep with no mask this close in time stays unlabelled
    max_range_m: float = Field(40.0, gt=0)  # only points this near the vehicle are labelled
    # a mask seen from closer than this (median depth along the optical axis of the points it
    # labels) is not fused; the points still are, unlabelled. None (default): the lower end of
    # the mask's own valid_depth_m, the view distances its model was trained on (from the ONNX
    # metadata; every mask is fused when it carries none); a number overrides it, 0 fuses every
    # mask. The shipped segmentation model was trained on views from 5-60 m and below about 4 m
    # calls the paved pad sand: fused, those labels cut the region under the descending vehicle
    # and its site failed near_edge at 2-4 m (closed loop, default+gusts seed 108, three aborts).
    min_label_depth_m: float | None = Field(None, ge=0)
    # while flight is in FINAL (a recent flight/state), masks seen from closer than this are not
    # fused either: the site was chosen on the labels of the mapping altitude (10 m) and the
    # descent onto it keeps them. The shipped model calls the paved pad a building from 5-7 m,
    # inside its training range: fused, those labels cut the pad's region under the vehicle and
    # the site failed near_edge (closed loop default seed 102: FINAL aborts; at 8 m none). The
    # per-sweep hazard watch is geometric and does not need the labels. 0 turns it off.
    final_min_label_depth_m: float = Field(8.0, ge=0)


class SitesSettings(StrictModel):
    rate_hz: float = Field(2.0, gt=0, le=20)
    search_radius_m: float = Field(30.0, gt=0)  # search the map within this distance of the vehicle
    # while a search takes longer than this the radius shrinks (not below min_search_radius_m),
    # and it grows back when searches are quicker: a 300k-voxel map searched 30 m round took
    # ~460 ms on this 2-core machine (soak i), so the 2 Hz of rate_hz was 1.5 Hz and the search
    # held most of a core. 0: always search_radius_m. The target's neighbourhood is always searched.
    search_budget_s: float = Field(0.3, ge=0)
    min_search_radius_m: float = Field(10.0, gt=0)
    # SiteSearchConfig fields; 20 sites for the ground station and SELECT's choice. Tighter
    # roughness (max_sigma_z_m 0.02, bump_height_m 0.05) halved unsafe picks in eval_sites (4 -> 2
    # of 32, missed 1 -> 4) and two eval trials landed on 6.8/9.6 cm bumps with these defaults,
    # but with them the split-host rig's world gave no site at all: not the default until a
    # closed-loop evaluation says how many landings they cost.
    search: dict[str, Any] = Field(default_factory=lambda: {"top_k": 20})
    # the site flight is landing on (flight/state target) is re-tested in every search, whatever
    # its rank: the passing candidate nearest to it within this radius is published as `target`
    target_radius_m: float = Field(1.0, ge=0)
    target_max_age_s: float = Field(2.0, gt=0)  # an older flight/state target is not tested
    # hysteresis: the target's roughness, bump, slope, inlier and torque limits are this much
    # wider than a new site's (closed loop: grass sites flickered "rough" as points piled up)
    target_relax: float = Field(1.25, ge=1.0, le=2.0)
    # each site's transit corridor from the vehicle (transit.py): this wide either side, mapped
    # in cells this size, and with no top unless this fraction of its cells holds a point
    corridor_half_width_m: float = Field(3.0, gt=0)
    corridor_cell_m: float = Field(1.0, gt=0)
    corridor_min_coverage: float = Field(0.9, gt=0, le=1.0)

    def corridor(self) -> CorridorConfig:
        return CorridorConfig(self.corridor_half_width_m, self.corridor_cell_m, self.corridor_min_coverage)

    @model_validator(mode="after")
    def _check_search(self) -> SitesSettings:
        SiteSearchConfig.from_dict(dict(self.search))  # unknown or bad keys stop start-up
        if self.min_search_radius_m > self.search_radius_m:
            raise ValueError("sites.min_search_radius_m must not exceed sites.search_radius_m")
        return self


class HazardSettings(StrictModel):
    """The per-sweep watch over the site being landed on (hazards.py)."""

    enabled: bool = True
    radius_m: float = Field(2.0, gt=0)  # keep at the mission's site_clear_radius_m
    min_height_m: float = Field(0.5, gt=0)
    min_points: int = Field(5, ge=1)
    self_radius_m: float = Field(0.6, ge=0)
    # what stood there is read from the map this far beyond radius_m, and is static within
    # static_slack_m of where the map has it (one sweep's pose error; hazards.py)
    static_margin_m: float = Field(1.0, ge=0)
    static_slack_m: float = Field(0.5, ge=0)
    # the watch (and its record of what stood there already) is kept while the target moves less
    # than this (the re-test's refinements), its disc following the target; a target farther off
    # is a new site and a new watch
    rewatch_distance_m: float = Field(1.5, gt=0)
    # a site given up (an abort, a new target) is watched this much longer: what walked in is
    # seen walking on, and flight's mission reads its heading from the sightings
    # (mission.hazard_track_window_s) so that the next site is not on its path. 0: stop at once
    linger_s: float = Field(10.0, ge=0)

    def core(self) -> HazardConfig:
        return HazardConfig(radius_m=self.radius_m, min_height_m=self.min_height_m, min_points=self.min_points,
                            self_radius_m=self.self_radius_m, static_margin_m=self.static_margin_m,
                            static_slack_m=self.static_slack_m, follow_m=self.rewatch_distance_m)


class SnapshotSettings(StrictModel):
    rate_hz: float = Field(1.0, gt=0, le=5)
    max_points: int = Field(30_000, ge=100)


_CL = CloseLookConfig()


class CloseLookSettings(StrictModel):
    """The chosen site judged from the descent's own sweeps (closelook.py): from the mapping
    altitude the map does not show 5-15 cm rocks (BENCHMARKS.md, session 17)."""

    # defaults are CloseLookConfig's own (one place to tune them); the bounds are the loader's
    enabled: bool = _CL.enabled
    min_height_m: float = Field(_CL.min_height_m, ge=0)  # above the site; sweeps in this band are judged
    max_height_m: float = Field(_CL.max_height_m, gt=0)
    radius_m: float | None = Field(None, gt=0)  # None: the search's candidate radius
    band_m: float = Field(_CL.band_m, gt=0)
    cell_m: float = Field(_CL.cell_m, gt=0)
    min_cell_points: int = Field(_CL.min_cell_points, ge=1)  # a cell is observed with this many returns
    min_coverage: float = Field(_CL.min_coverage, gt=0, le=1.0)
    bump_height_m: float = Field(_CL.bump_height_m, gt=0)  # this far off the sweep's plane ...
    bump_min_cells: int = Field(_CL.bump_min_cells, ge=1)  # ... in this many cells: rough, the re-test fails
    window_sweeps: int = Field(_CL.window_sweeps, ge=1)

    @model_validator(mode="after")
    def _check(self) -> CloseLookSettings:
        self.core(1.0)  # CloseLookConfig's own checks (height band order), at load
        return self

    def core(self, candidate_radius_m: float) -> CloseLookConfig:
        d = self.model_dump()
        d["radius_m"] = candidate_radius_m if self.radius_m is None else self.radius_m
        return CloseLookConfig(**d)


_LL = LidarLockConfig()


class LidarLockSettings(StrictModel):
    """The LiDAR lock (lidarlock.py): in FINAL each sweep registered against the sweeps of the
    last seconds before it, so flight can take the autopilot's walk since the site was chosen out
    of its position (published on mapping/odometry as lock_offset_m, lock_std_m)."""

    # defaults are LidarLockConfig's own (one place to tune them); the bounds are the loader's
    enabled: bool = True
    reference_s: float = Field(_LL.reference_s, gt=0, le=30)
    min_information_per_m: float = Field(_LL.min_information_per_m, gt=0)
    max_offset_m: float = Field(_LL.max_offset_m, gt=0)
    walk_m_sqrt_s: float = Field(_LL.walk_m_sqrt_s, gt=0)
    max_distance_m: float = Field(_LL.max_distance_m, gt=0)  # from where the reference was seen
    max_climb_m: float = Field(_LL.max_climb_m, ge=0)  # ... and above it
    max_speed_m_s: float = Field(_LL.max_speed_m_s, gt=0)  # sideways, faster: not measured
    reanchor_s: float = Field(_LL.reanchor_s, ge=0)  # slow this long out of reach: a new chain (0: none)
    error_inflation: float = Field(_LL.error_inflation, ge=1)

    def core(self) -> LidarLockConfig:
        return LidarLockConfig(**self.model_dump(exclude={"enabled"}))


class MappingConfig(ServiceConfig):
    calibration: str | None = None  # TOML (deploy/calibration); None: identity extrinsics
    lio: LioSettings = Field(default_factory=LioSettings)
    fusion: FusionSettings = Field(default_factory=FusionSettings)
    sites: SitesSettings = Field(default_factory=SitesSettings)
    snapshot: SnapshotSettings = Field(default_factory=SnapshotSettings)
    hazards: HazardSettings = Field(default_factory=HazardSettings)
    close_look: CloseLookSettings = Field(default_factory=CloseLookSettings)
    lidar_lock: LidarLockSettings = Field(default_factory=LidarLockSettings)


def next_search_radius(radius_m: float, elapsed_s: float, settings: SitesSettings) -> float:
    """The search radius after a search over radius_m took elapsed_s: scaled by
    sqrt(budget / elapsed) (a search's cost grows with the area), at most 0.7x down and 1.25x up
    per search, within [min_search_radius_m, search_radius_m]; search_radius_m without a budget."""
    if settings.search_budget_s <= 0 or not math.isfinite(elapsed_s):
        return settings.search_radius_m
    f = min(1.25, max(0.7, math.sqrt(settings.search_budget_s / max(elapsed_s, 1e-3))))
    return min(settings.search_radius_m, max(settings.min_search_radius_m, radius_m * f))

class PoseHistory:
    """Recent body poses; `at(t)` interpolates (translation linear, rotation nearest of the two
    bracketing poses by time) and refuses times outside the history by more than `slack_ns`."""

    def __init__(self, maxlen: int = 50) -> None:
        self._t: deque[int] = deque(maxlen=maxlen)
        self._T: deque[np.ndarray] = deque(maxlen=maxlen)

    def add(self, stamp_ns: int, T_map_body: np.ndarray) -> None:
        if self._t and stamp_ns <= self._t[-1]:
            return
        self._t.append(int(stamp_ns))
        self._T.append(np.asarray(T_map_body, float))

    def at(self, t_ns: int, slack_ns: int = 150_000_000) -> np.ndarray | None:
        if not self._t:
            return None
        ts = np.fromiter(self._t, np.int64)
        if t_ns < ts[0] - slack_ns or t_ns > ts[-1] + slack_ns:
            return None
        i = int(np.searchsorted(ts, t_ns))
        if i <= 0:
            return self._T[0]
        if i >= len(ts):
            return self._T[-1]
        a, b = self._T[i - 1], self._T[i]
        f = (t_ns - ts[i - 1]) / max(1, ts[i] - ts[i - 1])
        out = (a if f < 0.5 else b).copy()
        out[:3, 3] = (1 - f) * a[:3, 3] + f * b[:3, 3]
        return out

    def clear(self) -> None:
        self._t.clear()
        self._T.clear()


def min_label_depth(mask: msg.LabelMask, configured: float | None) -> float:
    """The view distance (m) below which `mask` is not fused: the configured one, else the lower
    end of the view distances the mask's model was trained on, else 0 (no limit)."""
    if configured is not None:
        return float(configured)
    return 0.0 if mask.valid_depth_m is None else float(mask.valid_depth_m[0])


def site_message(s, transit_top_m: float | None = None) -> msg.LandingSite:
    return msg.LandingSite(position_m=np.asarray(s.position_m, float), class_id=int(s.class_index),
                           score=float(s.score), sigma_z_m=float(s.sigma_z_m), slope_rad=float(s.alpha_rad),
                           torque_nm=float(s.torque_nm), yaw_rad=float(s.yaw_rad), n_points=int(s.n_points),
                           edge_distance_m=float(s.edge_distance_m), transit_top_m=transit_top_m)


def sites_message(res: SiteSearchResult, stamp_ns: int, map_stamp_ns: int,
                  target_m: np.ndarray | None = None, points: np.ndarray | None = None,
                  from_m: np.ndarray | None = None, corridor: CorridorConfig | None = None) -> msg.LandingSites:
    """The search's result as a message; with the map's `points` and the vehicle's position
    `from_m`, each site carries the top of its transit corridor from there."""
    listed = list(res.sites) + ([] if res.target is None else [res.target])
    tops: list[float | None] = [None] * len(listed)
    if from_m is not None and not np.all(np.isfinite(np.asarray(from_m, float))):
        from_m = None  # no pose to measure from: no corridors, the sites as they are
    if points is not None and from_m is not None and listed:
        tops = [c.top_m for c in corridor_tops(points, from_m, np.array([s.position_m for s in listed], float),
                                               corridor or CorridorConfig())]
    return msg.LandingSites(stamp_ns=stamp_ns, map_stamp_ns=map_stamp_ns,
                            sites=[site_message(s, t) for s, t in zip(res.sites, tops[:len(res.sites)], strict=True)],
                            rejected={k: int(v) for k, v in res.rejected.items()},
                            no_site_reason=res.no_site, n_map_points=int(res.n_points),
                            target_query_m=None if target_m is None else np.asarray(target_m, float),
                            target=None if res.target is None else site_message(res.target, tops[-1]),
                            target_reason=None if target_m is None else res.target_reason,
                            transit_from_m=None if from_m is None or points is None else np.asarray(from_m, float))


class MappingService(Service):
    name = "mapping"
    config_class = MappingConfig
    step_timeout_s = 0.05

    def setup(self, bus: Bus) -> None:
        cfg: MappingConfig = self.config
        self.calib = load_calibration(cfg.calibration) if cfg.calibration else Calibration()
        self.T_body_camera = self.calib.matrix("T_body_camera")
        self.site_config = SiteSearchConfig.from_dict(dict(cfg.sites.search))
        self.close_look = CloseLook(cfg.close_look.core(self.site_config.candidate_radius_m))
        self.lidar_lock = LidarLock(cfg.lidar_lock.core())
        self._lock_counts: dict[str, int] = {}
        self._lock_tried = False  # the lock was started (or tried) in this FINAL
        self.lio = LioPipeline(self._lio_config())
        self.semantic = SemanticVoxelMap(cfg.fusion.voxel_size_m, max_voxels=cfg.fusion.max_voxels)
        self.poses = PoseHistory()
        self.masks: deque[msg.LabelMask] = deque(maxlen=20)
        self.sweeps: Fifo[msg.PointCloud] = Fifo(maxlen=3)
        self.imu: Fifo[msg.ImuBatch] = Fifo(maxlen=2000)
        self.mask_q: Fifo[msg.LabelMask] = Fifo(maxlen=20)
        self.telemetry: Fifo[msg.Telemetry] = Fifo(maxlen=100)
        self.commands: Fifo[msg.OperatorCommand] = Fifo(maxlen=20)
        bus.subscribe(LIDAR_POINTS, self.sweeps.put)
        bus.subscribe(IMU, self.imu.put)
        bus.subscribe(VISION_MASK, self.mask_q.put)
        bus.subscribe(FLIGHT_TELEMETRY, self.telemetry.put)
        self._flight_state: tuple[float, msg.FlightState] | None = None
        bus.subscribe(FLIGHT_STATE, self._on_flight_state)
        bus.subscribe_raw(self.keys.gcs_command("**"), msg.OperatorCommand, self.commands.put, name="gcs/command")
        self.pub_odo = bus.publisher(MAPPING_ODOMETRY)
        self.pub_sites = bus.publisher(MAPPING_SITES)
        self.pub_map = bus.publisher(MAPPING_MAP)
        self.pub_hazard = bus.publisher(MAPPING_HAZARDS)
        self._watch: SiteWatch | None = None
        self._lingering: list[tuple[int, SiteWatch]] = []  # (watched until, stamp ns; the watch)
        self._search_radius_m = self.config.sites.search_radius_m  # next_search_radius adapts it
        self._lio_counts: dict[str, int] = {}
        self._last_odo: msg.Odometry | None = None
        self._map_stamp_ns = 0
        self._map_gen = 0  # bumped when the site map is dropped: a search of the old one is not published
        # one long-lived thread runs the site searches and snapshots, one job at a time, and stop
        # joins it (a thread per job was left running past the session's close). One soak with
        # it swung half as wide as before; MALLOC_ARENA_MAX=2 did not narrow it (BENCHMARKS.md)
        self._worker_busy = threading.Event()
        self._jobs: queue.Queue[tuple | None] = queue.Queue(maxsize=1)
        self._worker = threading.Thread(target=self._work_loop, name="sites", daemon=True)
        self._worker.start()
        self._next_sites = self._next_snapshot = 0.0
        self.last_sites: msg.LandingSites | None = None
        self._reported_sweep_drops = 0
        self._pending: msg.PointCloud | None = None
        self._last_imu_ns = -1
        self._wait_since: float | None = None
        self._in_takeoff = False  # flight's TAKEOFF seen and not yet ended (LioSettings.restart_after_takeoff)

    def _lio_config(self) -> LioConfig:
        s = self.config.lio
        return LioConfig(T_body_lidar=self.calib.matrix("T_body_lidar"), T_body_imu=self.calib.matrix("T_body_imu"),
                         time_offset_lidar_to_imu_ns=self.calib.time_offset_lidar_to_imu_ns, voxel_m=s.voxel_m,
                         map_radius_m=s.map_radius_m, max_features=s.max_features, max_range_m=s.max_range_m,
                         min_range_m=s.min_range_m, plane_max_thickness_m=s.plane_max_thickness_m,
                         plane_min_spread_m=s.plane_min_spread_m,
                         registration=RegistrationConfig(prior_axes=s.prior_axes,
                                                         prior_tilt_std_rad=math.radians(s.prior_tilt_std_deg)),
                         init_from_prior=s.use_autopilot_prior)

    # ---- inputs -----------------------------------------------------------------------------
    def _feed_inputs(self) -> None:
        for batch in self.imu.drain():
            for t, g, a in zip(batch.stamp_ns.tolist(), batch.gyro_radps, batch.accel_mps2, strict=False):
                self.lio.add_imu(int(t), g, a)
            self._last_imu_ns = max(self._last_imu_ns, int(batch.stamp_ns[-1]))
        for m in self.mask_q.drain():
            self.masks.append(m)
        tel = self.telemetry.drain()
        if self.config.lio.use_autopilot_prior and tel:
            s = self.config.lio
            cov = np.diag([s.prior_position_std_m ** 2] * 2 + [s.prior_height_std_m ** 2]
                          + [np.radians(s.prior_attitude_std_deg) ** 2] * 3)
            for t in tel:
                self.lio.add_prior(t.stamp_ns, t.position_m, t.quat_xyzw, cov)
        for c in self.commands.drain():
            if c.command == "reset_map":
                log.info("map reset by %s (request %d)", c.operator, c.request_id)
                self.reset_map()

    def _restart_after_takeoff(self) -> None:
        """Once flight's TAKEOFF has ended, the LIO starts over from the autopilot's pose (see
        LioSettings.restart_after_takeoff); the takeoff's map goes with it."""
        phase = self._phase()
        if phase == "TAKEOFF":
            self._in_takeoff = True
        elif phase is not None and self._in_takeoff:
            self._in_takeoff = False
            s = self.config.lio
            if s.restart_after_takeoff and s.use_autopilot_prior and self.lio.initialized:
                log.info("takeoff ended: LIO started over from the autopilot's pose")
                self.reset_map(keep_state=False)
                self.stats.count("lio_restarted_after_takeoff")

    def reset_map(self, keep_state: bool = True) -> None:
        """The map starts over; without ``keep_state`` the LIO's navigation state too (it then
        starts from the autopilot's pose, lio.use_autopilot_prior)."""
        self.lio.reset(keep_state=keep_state)
        self.semantic = SemanticVoxelMap(self.config.fusion.voxel_size_m, max_voxels=self.config.fusion.max_voxels)
        self._watch = None
        self._lingering = []
        self.close_look.reset()
        self.lidar_lock.clear()
        self._map_gen += 1
        self.stats.count("map_resets")

    def _sync_lio_counters(self) -> None:
        # the core counts by name; its drops go to health drops, the rest to counters
        self.stats.count_new("lio:", self.lio.stats, self._lio_counts,
                             lambda k: k.startswith(("dropped_", "points_dropped")) or k == "imu_gaps")

    # ---- main loop --------------------------------------------------------------------------
    def step(self, timeout_s: float) -> None:
        sweep = self._pending or self.sweeps.take(timeout_s)
        self._pending = None
        self._feed_inputs()
        if self.sweeps.dropped > self._reported_sweep_drops:
            self.stats.drop("stale_sweep", n=self.sweeps.dropped - self._reported_sweep_drops)
            self._reported_sweep_drops = self.sweeps.dropped
        if sweep is not None:
            if self._imu_covers(sweep):
                self._process(sweep)
            else:  # IMU for the end of this sweep is still on its way: wait a little
                self._pending = sweep
                self.stop_event.wait(0.005)
        self._periodic()

    def _imu_covers(self, sweep: msg.PointCloud) -> bool:
        """True once IMU samples past the sweep's last point arrived, or after imu_wait_s."""
        end = sweep.stamp_ns + (int(sweep.t_offset_ns.max()) if sweep.t_offset_ns.size else 0)
        if self._last_imu_ns + self.calib.time_offset_lidar_to_imu_ns >= end:
            self._wait_since = None
            return True
        now = time.monotonic()
        if self._wait_since is None:
            self._wait_since = now
        if now - self._wait_since >= self.config.lio.imu_wait_s:
            self._wait_since = None
            self.stats.count("sweeps_without_full_imu")
            return True
        return False

    def _process(self, sweep: msg.PointCloud) -> None:
        self._restart_after_takeoff()
        res = self.lio.register_sweep(sweep.stamp_ns, sweep.xyz, sweep.t_offset_ns, sweep.ring)
        self._sync_lio_counters()
        if res is None:
            return
        self.stats.count("sweeps_registered")
        # map sizes as gauges in health counters: the soak tells a growing map from a leak
        self.stats.set("lio_map_voxels", len(self.lio.map))
        self.stats.set("lio_map_capacity", self.lio.map.capacity)
        self.stats.set("semantic_voxels", len(self.semantic))
        self.stats.set("semantic_capacity", self.semantic.capacity)
        self.poses.add(res.stamp_ns, res.T_map_body)
        fix = self._lock(res)
        odo = msg.Odometry(stamp_ns=int(res.stamp_ns), frame_id="map", child_frame_id="body",
                           position_m=res.position_m, quat_xyzw=res.quat_xyzw,
                           velocity_mps=np.asarray(res.velocity_map_m_s, float),
                           angular_velocity_radps=np.asarray(res.angular_velocity_body_rad_s, float),
                           covariance=np.asarray(res.covariance, float),
                           # degenerate: the pose is not held on some axis, by the LiDAR nor by the
                           # autopilot prior; degenerate_axes: what the LiDAR did not hold (did
                           # not see, or, with lio.prior_axes "xy_yaw", left to the prior)
                           degenerate=bool(res.degenerate and not res.prior_used),
                           degenerate_axes=[_LIO_AXIS_NAMES.get(a, a) for a in res.degenerate_axes],
                           n_features=int(res.n_features),
                           # only a sweep that measured it (see Odometry.lock_offset_m)
                           lock_offset_m=None if fix is None or not fix.measured else fix.offset_m,
                           lock_std_m=None if fix is None or not fix.measured else float(fix.std_m),
                           lock_chain=None if fix is None or not fix.measured else int(fix.chain))
        self.pub_odo.put(odo)
        self._last_odo = odo
        if res.map_rebuilt:
            # the LIO map started over in the prior's frame: the site map of the old frame would
            # put sites where they are not; drop it and say so at once
            self.semantic = SemanticVoxelMap(self.config.fusion.voxel_size_m, max_voxels=self.config.fusion.max_voxels)
            self._watch = None
            self._lingering = []
            self.close_look.reset()
            self.lidar_lock.clear()  # its sweeps are of the old frame
            self.stats.count("site_map_dropped_lio_rebuilt")
            self._map_gen += 1
            log.warning("LIO map rebuilt after refused registrations: site map dropped")
            self.last_sites = msg.LandingSites(stamp_ns=time.time_ns(), map_stamp_ns=int(res.stamp_ns), sites=[],
                                               rejected={}, no_site_reason="map_rebuilt", n_map_points=0)
            self.pub_sites.put(self.last_sites)
        if res.rejected and not res.map_rebuilt:  # not map-registered: its points would smear the site map
            self.stats.count("sweeps_not_fused_rejected")
            return
        labels = self._fuse(res.points_map, res.T_map_body, int(res.stamp_ns))
        self._watch_site(res.points_map, labels, res.T_map_body[:3, 3], int(res.stamp_ns))
        self._look(res.points_map, res.T_map_body[:3, 3])

    def _lock(self, res) -> LockFix | None:
        """The LiDAR lock, per registered sweep: out of FINAL the sweep is remembered for a
        reference; when FINAL starts the reference is built and every sweep is measured, through a
        HOLD within FINAL too (the flight resumes FINAL with the correction it held)."""
        if not self.config.lidar_lock.enabled or res.rejected:
            return None
        lock = self.lidar_lock
        phase = self._phase()
        try:
            # a HOLD in FINAL (a failsafe, the operator) keeps the lock: FINAL resumes in its frame
            if phase != "FINAL" and not (phase == "HOLD" and lock.active):
                if lock.active:
                    lock.stop()
                self._lock_tried = False
                lock.remember(int(res.stamp_ns), res.points_map, res.T_map_body[:3, 3], res.velocity_map_m_s)
                return None
            if not lock.active:
                if self._lock_tried:  # once per FINAL: none remembered (FINAL from the start)
                    return None
                self._lock_tried = True
                if not lock.start(wait=False):  # built on its own thread: the sweeps go on
                    return None
            return lock.add_sweep(int(res.stamp_ns), res.points_map, res.T_map_body[:3, 3], res.velocity_map_m_s)
        except Exception as e:  # a lock that fails is reported; the sweep goes on as without it
            self.stats.drop("lidar_lock_error", repr(e))
            lock.stop()
            return None
        finally:
            self.stats.count_new("lidar_lock:", lock.counts, self._lock_counts)  # the core counts by name

    def _look(self, points_map: np.ndarray, vehicle_xyz: np.ndarray) -> None:
        """The close look at the site flight is descending onto (closelook.py), per sweep."""
        target = self._target() if self.config.close_look.enabled else None
        if target is None or self._phase() != "FINAL":
            return
        look = self.close_look
        before, was_finished = look.verdict_for(target[0]), look.finished
        try:
            v = look.add_sweep(points_map, vehicle_xyz, target[0])
        except Exception as e:  # a look that fails is reported; the sweep is fused already
            self.stats.drop("close_look_error", repr(e))
            return
        self.stats.set("close_look_coverage_pct", int(round(100 * v.coverage)))
        if look.finished and not was_finished:
            log.info("site at %s: close look done, %s: at most %d cells over the bump limit, largest %.3f m, "
                     "%d sweeps judged", np.round(target[0], 2).tolist(), v.state, look.peak_cells,
                     look.peak_residual_m, look.judged)
        if before is not None and before.state == v.state:
            return
        if v.state == "rough":
            self.stats.count("close_look_rough")
            log.warning("site at %s: %s", np.round(target[0], 2).tolist(), v.describe())
        elif v.state == "smooth" and (before is None or before.state == "unseen"):
            self.stats.count("close_look_smooth")
            log.info("site at %s: %s", np.round(target[0], 2).tolist(), v.describe())

    def _watch_site(self, points_map: np.ndarray, labels: np.ndarray, vehicle_xyz: np.ndarray, stamp_ns: int) -> None:
        h = self.config.hazards
        target = self._target() if h.enabled else None
        site = None if target is None else target[0]
        if self._watch is not None and (site is None or not self._watch.move(site)):
            if h.linger_s > 0:  # given up: watched a while longer (HazardSettings.linger_s)
                self._lingering.append((stamp_ns + int(h.linger_s * 1e9), self._watch))
            self._watch = None
        self._lingering = [(until, w) for until, w in self._lingering if until > stamp_ns][-4:]
        if site is not None and self._watch is None:
            pts = self.semantic.points()
            reach = h.radius_m + h.rewatch_distance_m + h.static_margin_m + 0.5
            near = np.hypot(pts[:, 0] - site[0], pts[:, 1] - site[1]) <= reach
            self._watch = SiteWatch(site, pts[near], h.core())
            log.info("watching the site at %s for intrusions", np.round(site, 2).tolist())
        watches = ([] if self._watch is None else [self._watch]) + [w for _, w in self._lingering]
        for w in watches:
            hit = w.check(points_map, labels, vehicle_xyz)
            if hit is None:
                continue
            self.stats.count("hazards_published")
            current = w is self._watch
            log.log(logging.WARNING if current else logging.INFO, "%s on the %s site: %d points, %.2f m from its centre",
                    hit.kind, "target" if current else "abandoned", hit.n_points, hit.distance_m)
            self.pub_hazard.put(msg.Hazard(stamp_ns=stamp_ns, kind=hit.kind, position_m=hit.position_m,
                                           radius_m=hit.radius_m, n_points=hit.n_points, site_m=w.site.copy()))

    def _fuse(self, points_map: np.ndarray, T_map_body: np.ndarray, stamp_ns: int) -> np.ndarray:
        f = self.config.fusion
        labels = np.full(points_map.shape[0], -1, np.int16)
        mask = min(self.masks, key=lambda m: abs(m.stamp_ns - stamp_ns), default=None)
        near = np.linalg.norm(points_map - T_map_body[:3, 3], axis=1) <= f.max_range_m
        if mask is not None and abs(mask.stamp_ns - stamp_ns) <= f.max_mask_age_ms * 1e6:
            T_mb = self.poses.at(mask.stamp_ns)
            T_map_camera = (T_map_body if T_mb is None else T_mb) @ self.T_body_camera
            try:
                img = mask.labels()
            except msg.SchemaError as e:
                self.stats.drop("corrupt_mask", str(e))
                img = None
            if img is not None:
                T_camera_map = np.linalg.inv(T_map_camera)
                labels[near] = label_points(points_map[near], T_camera_map, mask.info.K, mask.info.dist, img)
                seen = labels >= 0
                min_depth = min_label_depth(mask, f.min_label_depth_m)
                final = self._phase() == "FINAL" and f.final_min_label_depth_m > min_depth
                if final:
                    min_depth = f.final_min_label_depth_m
                if min_depth > 0 and seen.any() and float(np.median(
                        points_map[seen] @ T_camera_map[2, :3] + T_camera_map[2, 3])) < min_depth:
                    labels[:] = -1  # too close for the model (or for the final descent): geometry only
                    self.stats.count("sweeps_unlabelled_final" if final else "sweeps_unlabelled_too_close")
                else:
                    self.stats.count("sweeps_labelled")
        else:
            self.stats.count("sweeps_unlabelled")
        self.semantic.integrate(points_map[near], labels[near], centre_xyz=T_map_body[:3, 3])
        self._map_stamp_ns = stamp_ns
        return labels

    def _periodic(self) -> None:
        now = time.monotonic()
        if self._worker_busy.is_set() or len(self.semantic) == 0 or self._last_odo is None:
            return
        do_sites = now >= self._next_sites
        do_snap = now >= self._next_snapshot
        if not (do_sites or do_snap):
            return
        pts = self.semantic.points().astype(np.float64)
        lab = self.semantic.best_label()
        conf = self.semantic.confidence()
        centre = self._last_odo.position_m
        target = self._target()
        if do_sites:
            self._next_sites = now + 1.0 / self.config.sites.rate_hz
        if do_snap:
            self._next_snapshot = now + 1.0 / self.config.snapshot.rate_hz
        self._worker_busy.set()
        self._jobs.put((pts, lab, conf, centre, self._map_stamp_ns, do_sites, do_snap, target, self._map_gen))

    def _work_loop(self) -> None:
        while (job := self._jobs.get()) is not None:
            self._work(*job)

    def teardown(self) -> None:
        # the search in flight publishes its result before the session closes (a put on a closed
        # session raises and would be logged as a failed search)
        w = getattr(self, "_worker", None)
        if w is None or not w.is_alive():
            return
        try:
            self._jobs.put(None, timeout=WORKER_JOIN_S)
        except queue.Full:
            pass
        w.join(timeout=WORKER_JOIN_S)
        if w.is_alive():
            log.warning("site search still running after %.0f s at stop; its result is dropped", WORKER_JOIN_S)

    def _on_flight_state(self, m: msg.FlightState) -> None:  # bus callback: store only
        self._flight_state = (time.monotonic(), m)

    def _recent_flight_state(self) -> msg.FlightState | None:
        """The last flight/state if it is recent (sites.target_max_age_s), else None."""
        fs = self._flight_state
        if fs is None or time.monotonic() - fs[0] > self.config.sites.target_max_age_s:
            return None
        return fs[1]

    def _phase(self) -> str | None:
        """Flight's phase from a recent flight/state; None when there is none."""
        m = self._recent_flight_state()
        return None if m is None else m.phase

    def _target(self) -> tuple[np.ndarray, int] | None:
        """The site flight is landing on, from a recent flight/state; None when there is none."""
        m = self._recent_flight_state()
        if m is None:
            return None
        if m.target_m is None or m.target_class_id is None or not np.all(np.isfinite(m.target_m)):
            return None
        if not 0 <= m.target_class_id < NUM_CLASSES:
            self.stats.drop("flight_state_bad_target_class", f"class {m.target_class_id}")
            return None
        return np.asarray(m.target_m, dtype=np.float64).copy(), int(m.target_class_id)

    def _work(self, pts, lab, conf, centre, map_stamp_ns, do_sites, do_snap, target=None, gen=None) -> None:
        try:
            if do_sites:
                radius = self._search_radius_m
                near = np.linalg.norm(pts[:, :2] - centre[:2], axis=1) <= radius
                if target is not None:  # the target's neighbourhood is searched even when far
                    near |= np.linalg.norm(pts[:, :2] - target[0][:2], axis=1) <= (
                        self.config.sites.target_radius_m + self.site_config.candidate_radius_m + 1.0)
                t0 = time.perf_counter()
                res = search_sites(pts[near], lab[near], conf[near], self.site_config, target=target,
                                   target_radius_m=self.config.sites.target_radius_m,
                                   target_relax=self.config.sites.target_relax)
                elapsed = time.perf_counter() - t0
                self.stats.count("site_searches")
                self.stats.count("site_search_ms_total", int(elapsed * 1000))
                self._search_radius_m = next_search_radius(radius, elapsed, self.config.sites)
                self.stats.set("site_search_radius_dm", int(round(self._search_radius_m * 10)))
                if gen is not None and gen != self._map_gen:
                    self.stats.count("site_search_of_dropped_map")
                    return
                look = None if target is None else self.close_look.verdict_for(target[0])
                if look is not None and look.state == "rough":  # the map's re-test cannot see it
                    res.target, res.target_reason = None, look.describe()
                self.last_sites = sites_message(res, time.time_ns(), map_stamp_ns,
                                                None if target is None else target[0], points=pts,
                                                from_m=centre, corridor=self.config.sites.corridor())
                self.pub_sites.put(self.last_sites)
            if do_snap:
                self.pub_map.put(self._snapshot(pts, lab, conf, map_stamp_ns))
        except Exception as e:  # a failed search is reported; the map is kept
            if self.stop_event.is_set():  # the session closed under a search that outlived the stop
                self.stats.count("site_search_cut_by_stop")
                return
            self.stats.drop("site_search_error", repr(e))
            log.exception("site search failed")
        finally:
            self._worker_busy.clear()

    def _snapshot(self, pts, lab, conf, stamp_ns) -> msg.MapSnapshot:
        n = pts.shape[0]
        keep = np.arange(n) if n <= self.config.snapshot.max_points else np.linspace(
            0, n - 1, self.config.snapshot.max_points).astype(np.int64)
        labels = np.where(lab[keep] < 0, 0, lab[keep]).astype(np.uint8)
        return msg.MapSnapshot(stamp_ns=stamp_ns, voxel_size_m=self.config.fusion.voxel_size_m,
                               points=pts[keep].astype(np.float32), labels=labels,
                               confidence=np.nan_to_num(conf[keep]).astype(np.float32))

    def health_state(self) -> str:
        return "degraded" if self._last_odo is not None and self._last_odo.degenerate else "ok"
