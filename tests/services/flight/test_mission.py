"""Unit tests of the pure mission core (services/flight/mission.py).

A kinematic stand-in vehicle (below) follows the mission's commands exactly, so whole phases
run through the core in simulated time; the adapter tests fly the real MAVLink simulator.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from services.flight import mission as M
from services.flight.geometry import R_BODYXY_CAMXY_NADIR, camera_offset_to_map, rot2
from shared_schema.classes import GRASS, HARD_LAND, PAVED, SAND, WATER
from shared_schema.messages import PHASES


@dataclasses.dataclass
class KinematicVehicle:
    pos: np.ndarray = dataclasses.field(default_factory=lambda: np.array([0.0, 0.0, 0.0]))
    vel: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    yaw: float = 0.0
    armed: bool = False
    in_air: bool = False
    battery: float = 0.9
    mode: str = "hold"  # hold | velocity | position | takeoff | land | rtl
    target: np.ndarray | None = None
    speed_m_s: float = 5.0
    ground_z: float = 0.0
    # position mode as an autopilot's first-order loop (1/s; None: there within a tick, at speed_m_s),
    # held push_m off the setpoint (a steady wind against a loop of finite stiffness)
    pos_gain: float | None = None
    push_m: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))

    def apply(self, cmds) -> None:
        for c in cmds:
            if isinstance(c, M.Arm):
                self.armed = True
            elif isinstance(c, M.Takeoff):
                self.mode, self.target = "takeoff", np.array([self.pos[0], self.pos[1], self.ground_z + c.alt_m])
            elif isinstance(c, M.VelocitySetpoint):
                self.mode, self.vel = "velocity", np.asarray(c.v_map, dtype=float).copy()
                if c.yaw_rad is not None:
                    self.yaw = c.yaw_rad
            elif isinstance(c, M.PositionSetpoint):
                self.mode, self.target = "position", np.asarray(c.p_map, dtype=float).copy()
            elif isinstance(c, M.Hold):
                self.mode, self.vel = "hold", np.zeros(3)
            elif isinstance(c, M.Land):
                self.mode = "land"
            elif isinstance(c, M.ReturnToLaunch):
                self.mode = "rtl"
            elif isinstance(c, M.Disarm):
                if not self.in_air:
                    self.armed = False

    def step(self, dt: float) -> None:
        if not self.armed:
            return
        if self.mode == "position" and self.pos_gain is not None:
            self.vel = self.pos_gain * (self.target + self.push_m - self.pos)
            n = float(np.linalg.norm(self.vel))
            if n > self.speed_m_s:
                self.vel *= self.speed_m_s / n
        elif self.mode in ("takeoff", "position"):
            d = self.target - self.pos
            n = float(np.linalg.norm(d))
            self.vel = d / n * min(self.speed_m_s, n / dt) if n > 1e-9 else np.zeros(3)
        elif self.mode == "land":
            self.vel = np.array([0.0, 0.0, -0.7])
        elif self.mode == "rtl":
            d = np.array([0.0, 0.0, self.pos[2]]) - self.pos
            d[2] = -0.7 if math.hypot(*self.pos[:2]) < 0.5 else 0.0
            self.vel = d
        elif self.mode == "hold":
            self.vel = np.zeros(3)
        self.pos = self.pos + self.vel * dt
        if self.pos[2] <= self.ground_z:
            self.pos[2] = self.ground_z
            if self.vel[2] <= 0:
                self.in_air = False
                self.vel = np.zeros(3)
        elif self.pos[2] > self.ground_z + 0.05:
            self.in_air = True


class Rig:
    """Clock + mission + kinematic vehicle. ``run(seconds)`` ticks at ``rate_hz`` sending
    telemetry (and, with ``odom=True``, odometry) each tick; every command is recorded."""

    def __init__(self, cfg: M.MissionConfig | None = None, rate_hz: float = 10.0, **vehicle) -> None:
        self.cfg = cfg or M.MissionConfig()
        self.mission = M.Mission(self.cfg)
        self.vehicle = KinematicVehicle(**vehicle)
        self.t = 0.0
        self.dt = 1.0 / rate_hz
        self.log: list[tuple[float, object]] = []
        self.odom = True
        self.odom_offset = np.zeros(3)  # LIO map = autopilot map + offset
        self.periodic: list = []  # callables (rig) -> event | None, sent every tick

    @property
    def phase(self) -> str:
        return self.mission.phase

    def send(self, ev) -> list:
        cmds = self.mission.handle(ev)
        self.vehicle.apply(cmds)
        self.log.extend((self.t, c) for c in cmds)
        return cmds

    def telemetry(self) -> M.Telemetry:
        v = self.vehicle
        return M.Telemetry(self.t, v.pos.copy(), v.vel.copy(), v.yaw, v.armed, v.in_air, not v.in_air, v.battery)

    def odometry(self) -> M.Odometry:
        return M.Odometry(self.t, self.vehicle.pos + self.odom_offset, self.vehicle.yaw)

    def alive(self, *names: str, alive: bool = True) -> None:
        for n in names:
            self.send(M.ServiceAlive(self.t, n, alive))

    def tick(self) -> list:
        out = []
        self.vehicle.step(self.dt)
        self.t = round(self.t + self.dt, 9)
        out += self.send(self.telemetry())
        if self.odom:
            out += self.send(self.odometry())
        for f in self.periodic:
            ev = f(self)
            if ev is not None:
                out += self.send(ev)
        out += self.send(M.Tick(self.t))
        return out

    def run(self, seconds: float) -> list:
        out = []
        for _ in range(int(round(seconds / self.dt))):
            out += self.tick()
        return out

    def run_until(self, cond, max_s: float, what: str = "") -> list:
        out = []
        n = int(round(max_s / self.dt))
        for _ in range(n):
            out += self.tick()
            if cond(self):
                return out
        raise AssertionError(f"not reached within {max_s} s: {what}; phase {self.phase} ({self.mission.reason})")

    def phase_changes(self) -> list[M.PhaseChanged]:
        return [c for _, c in self.log if isinstance(c, M.PhaseChanged)]

    def of(self, kind, cmds=None) -> list:
        src = cmds if cmds is not None else [c for _, c in self.log]
        return [c for c in src if isinstance(c, kind)]

    def airborne_at(self, phase_cond=M.SEARCH) -> None:
        """Bring the mission to SEARCH at search altitude (vision and mapping alive)."""
        self.alive("vision", "mapping")
        self.run_until(lambda r: r.phase == phase_cond and r.mission._height() >= r.cfg.search_alt_m - 0.3,
                       max_s=120, what="at search altitude")


def candidate(cid: int, class_id: int, area_m2: float | None, offset_m=(0.0, 0.0), area_px: int = 5000,
              centroid_px=(320.0, 240.0)) -> M.CandidateInfo:
    return M.CandidateInfo(id=cid, class_id=class_id, area_px=area_px, area_m2=area_m2,
                           centroid_px=np.asarray(centroid_px, float), bbox_xywh=np.array([300, 220, 40, 40]),
                           offset_m=None if offset_m is None else np.asarray(offset_m, float))


def candidates(t: float, cands, seq: int = 1, altitude_m: float | None = None) -> M.Candidates:
    return M.Candidates(t, seq, 640, 480, list(cands), altitude_m)


def site(x: float, y: float, z: float = 0.0, score: float = 10.0, yaw: float = 0.3) -> M.Site:
    return M.Site(np.array([x, y, z]), score, yaw)


# ---- scenario helpers ------------------------------------------------------------------------

FAST = dict(search_alt_m=20.0, map_alt_m=8.0, map_min_alt_m=7.0, map_min_time_s=2.0)


def cam_offset(r: Rig, target_xy) -> np.ndarray:
    """Ground offset of a map point from the vehicle, in camera axes (inverse of the mount)."""
    off_map = np.asarray(target_xy, float) - r.vehicle.pos[:2]
    return R_BODYXY_CAMXY_NADIR.T @ (rot2(-r.vehicle.yaw) @ off_map)


class Scenario(Rig):
    """A world with one paved area at ``target`` (autopilot map) and, in the LIO map, a landing
    site on it; vision and mapping publish every tick while their flags are set."""

    def __init__(self, cfg=None, target=(20.0, 10.0), odom_offset=(0.0, 0.0, 0.0), site_score=10.0,
                 n_points=5000, **vehicle):
        super().__init__(cfg or M.MissionConfig(**FAST), **vehicle)
        self.target = np.asarray(target, float)
        self.odom_offset = np.asarray(odom_offset, float)
        self.track_state: str | None = "TRACKING"
        self.publish_candidates = True
        self.extra_sites: list[M.Site] = []
        self.site_score = site_score
        self.n_points = n_points
        self.publish_sites = True
        self.periodic += [Scenario._cands, Scenario._track, Scenario._sites]

    def site_lio(self) -> np.ndarray:
        return np.array([*(self.target + self.odom_offset[:2]), self.odom_offset[2]])

    def _cands(self):
        if not self.publish_candidates:
            return None
        return candidates(self.t, [candidate(7, PAVED, 60.0, offset_m=cam_offset(self, self.target))])

    def _track(self):
        m = self.mission
        if self.track_state is None or m._request_id == 0:
            return None
        off = cam_offset(self, self.target) if self.track_state == "TRACKING" else None
        return M.Track(self.t, self.track_state, off, request_id=m._request_id)

    def _sites(self):
        if not self.publish_sites:
            return None
        sites = [M.Site(self.site_lio(), self.site_score, 0.3)] + list(self.extra_sites)
        return M.LandingSites(self.t, sites, n_map_points=self.n_points)

    def to_phase(self, phase: str, max_s: float = 200.0) -> None:
        if not self.mission._alive:
            self.alive("vision", "mapping")
        self.run_until(lambda r: r.phase == phase, max_s=max_s, what=f"phase {phase}")


def vel_cmds(cmds) -> list[M.VelocitySetpoint]:
    return [c for c in cmds if isinstance(c, M.VelocitySetpoint)]


# ---- config ----------------------------------------------------------------------------------


def test_phase_names_are_the_schema_phases():
    assert (M.PREFLIGHT, M.TAKEOFF, M.SEARCH, M.APPROACH, M.MAP, M.SELECT, M.FINAL, M.HOLD, M.RETURN,
            M.LANDED, M.DISARMED, M.ABORTED, M.FAILED) == PHASES


@pytest.mark.parametrize(
    "values, key",
    [
        ({"search_alt": 30.0}, "search_alt"),
        ({"map_alt_m": 40.0}, "map_alt_m"),
        ({"approach_gain_per_s": -1.0}, "approach_gain_per_s"),
        ({"final_timeout_s": float("nan")}, "final_timeout_s"),
        ({"search_pattern": "spiral"}, "search_pattern"),
        ({"mapping_lost_action": "hover"}, "mapping_lost_action"),
        ({"gcs_lost_action": "land"}, "gcs_lost_action"),
        ({"descent_slow_m_s": 2.0}, "descent_slow_m_s"),
        ({"candidate_edge_margin_frac": 0.5}, "candidate_edge_margin_frac"),
    ],
)
def test_config_refuses_bad_values_naming_the_key(values, key):
    with pytest.raises(M.MissionConfigError, match=key):
        M.MissionConfig.from_dict(values)


def test_config_from_dict_round_trip():
    cfg = M.MissionConfig.from_dict({"require_approval": True, "camera_R_bodyxy_camxy": [[1, 0], [0, 1]]})
    assert cfg.require_approval and cfg.camera_R_bodyxy_camxy == ((1.0, 0.0), (0.0, 1.0))


# ---- preflight and takeoff -------------------------------------------------------------------


@pytest.mark.parametrize(
    "alive, telemetry, battery, cfg, expect_phase, problem",
    [
        ((), True, 0.9, {}, M.PREFLIGHT, "vision not alive"),
        (("vision",), True, 0.9, {}, M.PREFLIGHT, "mapping not alive"),
        (("vision", "mapping"), False, 0.9, {}, M.PREFLIGHT, "no fresh telemetry"),
        (("vision", "mapping"), True, 0.3, {}, M.PREFLIGHT, "battery"),
        (("vision", "mapping"), True, 0.9, {}, M.TAKEOFF, None),
        (("vision",), True, 0.9, {"require_mapping": False}, M.TAKEOFF, None),
        (("vision", "mapping"), True, 0.9, {"gcs_lost_action": "return"}, M.PREFLIGHT, "no ground station"),
        (("vision", "mapping", "gcs"), True, 0.9, {"gcs_lost_action": "return"}, M.TAKEOFF, None),
    ],
)
def test_preflight_checks(alive, telemetry, battery, cfg, expect_phase, problem):
    r = Rig(M.MissionConfig(**cfg), battery=battery)
    r.alive(*alive)
    for _ in range(5):
        r.t += 0.1
        if telemetry:
            r.send(r.telemetry())
        out = r.send(M.Tick(r.t))
        if r.phase != M.PREFLIGHT:
            break
    assert r.phase == expect_phase, f"{r.phase}: {r.mission.reason}"
    if problem is not None:
        assert problem in (r.mission._preflight_problem() or ""), r.mission._preflight_problem()
    else:
        assert [type(c) for c in out] == [M.PhaseChanged, M.Arm, M.Takeoff]
        assert r.of(M.Takeoff)[0].alt_m == r.cfg.takeoff_alt_m


def test_preflight_airborne_start_goes_straight_to_search():
    r = Rig(pos=np.array([0.0, 0.0, 25.0]), armed=True, in_air=True)
    r.alive("vision", "mapping")
    r.tick()
    assert r.phase == M.SEARCH and "airborne" in r.mission.reason
    assert not r.of(M.Arm) and not r.of(M.Takeoff)
    assert r.mission._height() == pytest.approx(25.0, abs=0.6), "airborne start: map origin is the ground"


def test_takeoff_then_search_at_search_altitude():
    r = Rig(M.MissionConfig(**FAST))
    r.alive("vision", "mapping")
    r.run_until(lambda r: r.phase == M.SEARCH, 20, "search")
    assert r.mission._height() >= r.cfg.takeoff_alt_m - r.cfg.alt_tolerance_m
    r.run(15)
    assert r.vehicle.pos[2] == pytest.approx(r.cfg.search_alt_m, abs=0.5), "search flies at search altitude"


def test_search_pattern_is_flown_within_the_speed_limit():
    # a position setpoint let the autopilot fly the pattern at its own speed (5 m/s in the
    # split-host rig for a 1 m/s limit): the camera footprints stopped overlapping
    cfg = M.MissionConfig(**FAST, max_xy_speed_m_s=1.5, search_leg_m=10.0, search_extent_m=20.0)
    r = Rig(cfg)
    r.alive("vision", "mapping")
    r.run_until(lambda r: r.phase == M.SEARCH, 20, "search")
    t0, p0 = r.t, r.vehicle.pos[:2].copy()
    speeds = []
    while r.t - t0 < 30:
        out = r.tick()
        sp = [c for c in out if isinstance(c, M.VelocitySetpoint)]
        assert sp and not any(isinstance(c, M.PositionSetpoint) for c in out), "the search flies by velocity"
        speeds.append(float(np.hypot(*sp[-1].v_map[:2])))
    assert max(speeds) <= cfg.max_xy_speed_m_s + 1e-9, f"search commanded {max(speeds):.2f} m/s"
    moved = float(np.linalg.norm(r.vehicle.pos[:2] - p0))
    assert moved >= 10.0, f"moved only {moved:.1f} m along the pattern in 30 s at 1.5 m/s"
    assert r.vehicle.pos[2] == pytest.approx(cfg.search_alt_m, abs=0.5)


# ---- search ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "cands, expect_id, why",
    [
        ([candidate(1, GRASS, 400.0), candidate(2, PAVED, 20.0)], 2, "class priority beats area"),
        ([candidate(1, HARD_LAND, 30.0), candidate(2, SAND, 900.0)], 1, "hard land before sand"),
        ([candidate(1, PAVED, 30.0, (5, 0)), candidate(2, PAVED, 60.0, (5, 0))], 2, "larger area"),
        ([candidate(1, PAVED, 50.0, (60, 0)), candidate(2, PAVED, 50.0, (2, 0))], 2, "nearer"),
        ([candidate(1, WATER, 900.0), candidate(2, GRASS, 10.0)], 2, "water is not landable"),
        ([candidate(1, PAVED, 1.0), candidate(2, SAND, 10.0)], 2, "too small is skipped"),
        ([candidate(1, WATER, 900.0), candidate(2, PAVED, 1.0)], None, "nothing usable"),
        ([candidate(1, PAVED, None, None, area_px=300), candidate(2, GRASS, None, None, area_px=9000)], 2,
         "pixel area floor without ground area"),
    ],
)
def test_candidate_choice(cands, expect_id, why):
    r = Rig(pos=np.array([0.0, 0.0, 20.0]), armed=True, in_air=True, cfg=M.MissionConfig(**FAST))
    r.alive("vision", "mapping")
    r.tick()
    assert r.phase == M.SEARCH
    r.send(candidates(r.t, cands, seq=42))
    out = r.send(M.Tick(r.t))
    reqs = r.of(M.RequestTrack, out)
    if expect_id is None:
        assert r.phase == M.SEARCH and not reqs, why
    else:
        assert r.phase == M.APPROACH, why
        assert reqs and reqs[0].candidate_id == expect_id and reqs[0].candidates_seq == 42, why


def test_candidates_ignored_below_search_altitude():
    r = Rig(pos=np.array([0.0, 0.0, 10.0]), armed=True, in_air=True, cfg=M.MissionConfig(**FAST))
    r.alive("vision", "mapping")
    r.tick()
    r.send(candidates(r.t, [candidate(1, PAVED, 50.0)]))
    r.send(M.Tick(r.t))
    assert r.phase == M.SEARCH, "a candidate seen during the climb must wait for search altitude"


def test_stale_candidates_are_not_used():
    r = Rig(pos=np.array([0.0, 0.0, 20.0]), armed=True, in_air=True, cfg=M.MissionConfig(**FAST))
    r.alive("vision", "mapping")
    r.tick()
    r.send(candidates(r.t - 5.0, [candidate(1, PAVED, 50.0)]))
    r.send(M.Tick(r.t))
    assert r.phase == M.SEARCH


@pytest.mark.parametrize("pattern", ["expanding_square", "lawnmower"])
def test_search_pattern_waypoints(pattern):
    wps = M.search_waypoints(pattern, 10.0, 40.0)
    assert np.allclose(wps[0], 0.0), "starts over the origin"
    arr = np.array(wps)
    assert np.max(np.abs(arr)) <= 40.0 + 1e-9, "stays within the extent"
    steps = np.linalg.norm(np.diff(arr, axis=0), axis=1)
    assert np.all(steps > 0)
    if pattern == "expanding_square":
        assert np.allclose(steps[:6], [10, 10, 20, 20, 30, 30]), steps[:6]
    else:
        ys = sorted(set(np.round(arr[1:, 1], 6)))
        assert np.allclose(np.diff(ys), 10.0) and len(ys) == 9, ys


def test_search_flies_the_pattern_and_returns_when_done():
    cfg = M.MissionConfig(**FAST, search_leg_m=10.0, search_extent_m=20.0, search_timeout_s=500.0)
    r = Rig(cfg, pos=np.array([5.0, -3.0, 20.0]), armed=True, in_air=True)
    r.airborne_at()
    origin = np.array([5.0, -3.0])
    track = []
    r.periodic.append(lambda r: track.append(r.vehicle.pos.copy()))
    r.run_until(lambda r: r.phase == M.RETURN, 200, "pattern done")
    track = np.array(track)
    for wp in M.search_waypoints("expanding_square", 10.0, 20.0):
        d = np.min(np.linalg.norm(track[:, :2] - (origin + wp), axis=1))
        assert d <= cfg.waypoint_tolerance_m, f"waypoint {wp} missed by {d:.1f} m"
    assert np.allclose(track[:, 2], cfg.search_alt_m, atol=0.5), "the pattern is flown at search altitude"
    assert r.of(M.ReturnToLaunch) and "without a candidate" in r.mission.reason


def test_search_from_low_climbs_in_place_before_flying_the_pattern():
    # a search that starts low (after a failed approach, at mapping height) must not climb on a
    # diagonal towards the next waypoint: the evaluation flew into a tree crown that way
    cfg = M.MissionConfig(**FAST, search_leg_m=10.0, search_extent_m=20.0)
    r = Rig(cfg, pos=np.array([5.0, -3.0, 8.0]), armed=True, in_air=True)
    r.alive("vision", "mapping")
    r.run_until(lambda r: r.phase == M.SEARCH, 10, "search")
    start = r.vehicle.pos[:2].copy()
    while r.mission._height() < cfg.search_alt_m - cfg.alt_tolerance_m:
        out = r.tick()
        sp = [c for c in out if isinstance(c, M.VelocitySetpoint)]
        if r.mission._height() < cfg.search_alt_m - cfg.alt_tolerance_m:  # as the mission saw it this tick
            # towards where it was, never towards the waypoint
            assert sp and np.hypot(*sp[-1].v_map[:2]) <= 0.8 * 0.2 + 1e-6, "climbs over where it was"
            assert sp[-1].v_map[2] > 0
        assert r.t < 60
    assert np.linalg.norm(r.vehicle.pos[:2] - start) < 0.2
    r.run(5.0)
    assert np.linalg.norm(r.vehicle.pos[:2] - start) > 1.0, "then flies the pattern"


# ---- approach --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "yaw, off_cam, expect_dir",
    [
        (0.0, (1.0, 0.0), (0.0, -1.0)),  # facing east, target right in the image -> south
        (0.0, (0.0, -1.0), (1.0, 0.0)),  # facing east, target up in the image -> east (ahead)
        (math.pi / 2, (1.0, 0.0), (1.0, 0.0)),  # facing north, right -> east
        (math.pi, (0.0, 1.0), (1.0, 0.0)),  # facing west, target below image centre -> east (behind)
    ],
)
def test_approach_velocity_is_gain_times_offset_in_map_axes(yaw, off_cam, expect_dir):
    cfg = M.MissionConfig(**FAST, approach_max_accel_m_s2=0.0)  # the speed ramp: its own test
    r = Rig(cfg, pos=np.array([0.0, 0.0, 20.0]), armed=True, in_air=True, yaw=yaw)
    r.alive("vision", "mapping")
    r.tick()
    r.send(candidates(r.t, [candidate(1, PAVED, 50.0)]))
    r.send(M.Tick(r.t))
    assert r.phase == M.APPROACH
    off = np.asarray(off_cam) * 2.0  # 2 m: inside the descent gate, below the speed limit
    r.send(M.Track(r.t, "TRACKING", off, request_id=r.mission._request_id))
    v = vel_cmds(r.send(M.Tick(r.t)))[-1].v_map
    assert np.allclose(v[:2], cfg.approach_gain_per_s * 2.0 * np.asarray(expect_dir), atol=1e-9), v
    assert v[2] < 0, "descends toward map altitude while close"
    np.testing.assert_allclose(camera_offset_to_map(off, yaw), 2.0 * np.asarray(expect_dir), atol=1e-9)


def test_approach_clips_speed_and_does_not_descend_when_far():
    cfg = M.MissionConfig(**FAST, approach_max_accel_m_s2=0.0)
    r = Rig(cfg, pos=np.array([0.0, 0.0, 20.0]), armed=True, in_air=True)
    r.alive("vision", "mapping")
    r.tick()
    r.send(candidates(r.t, [candidate(1, PAVED, 50.0, offset_m=np.array([30.0, -40.0]))]))  # 50 m off
    r.send(M.Tick(r.t))
    r.send(M.Track(r.t, "TRACKING", np.array([30.0, -40.0]), request_id=r.mission._request_id))
    v = vel_cmds(r.send(M.Tick(r.t)))[-1].v_map
    assert np.linalg.norm(v[:2]) == pytest.approx(cfg.approach_max_xy_speed_m_s, rel=1e-9), v
    assert v[2] == pytest.approx(0.0), "no descent while 50 m off"
    direction = camera_offset_to_map(np.array([30.0, -40.0]), 0.0)
    assert np.dot(v[:2], direction) / (np.linalg.norm(v[:2]) * np.linalg.norm(direction)) == pytest.approx(1.0)



@pytest.mark.parametrize("accel, moving_west", [(0.5, False), (0.5, True), (0.0, False)],
                         ids=["ramp", "ramp_from_moving_away", "off"])
def test_approach_speeds_up_gently_so_the_tilt_keeps_the_area_in_view(accel, moving_west):
    """The camera is fixed to the body: the approach ramps its speed at approach_max_accel_m_s2
    (a step to full speed tilts the view and pushed an area near the image edge out of it).
    Always towards the area: a vehicle moving away (a look at another candidate) is not kept
    moving away while the speed ramps. Slowing down is not ramped; 0 turns the ramp off."""
    cfg = M.MissionConfig(**FAST, approach_max_accel_m_s2=accel)
    r = Rig(cfg, pos=np.array([0.0, 0.0, 20.0]), armed=True, in_air=True)
    r.alive("vision", "mapping")
    r.tick()
    off = np.array([0.0, -30.0])  # 30 m ahead (east): full speed wanted
    r.send(candidates(r.t, [candidate(1, PAVED, 50.0, offset_m=off)]))
    r.send(M.Tick(r.t))
    assert r.phase == M.APPROACH
    if moving_west:
        r.vehicle.mode, r.vehicle.vel = "velocity", np.array([-1.5, 0.0, 0.0])
    speeds = []
    for _ in range(30):  # 3 s at 10 Hz, the track holding the area 30 m off
        r.send(M.Track(r.t, "TRACKING", off, request_id=r.mission._request_id))
        v = vel_cmds(r.tick())[-1].v_map
        assert v[0] >= -1e-9 and abs(v[1]) < 1e-6, f"commanded {v[:2]}, not towards the area (east)"
        speeds.append(float(np.linalg.norm(v[:2])))
    vmax = cfg.approach_max_xy_speed_m_s
    if accel == 0.0:
        assert speeds[0] == pytest.approx(vmax), "no ramp: full speed at once"
        return
    steps = np.diff([0.0, *speeds])
    assert np.all(steps <= accel * r.dt + 1e-9), f"sped up by more than {accel} m/s^2: {steps.max() / r.dt:.2f}"
    assert speeds[-1] == pytest.approx(min(vmax, accel * 3.0), abs=0.06), speeds[-1]
    for _ in range(15):  # 1.5 s more: full speed after vmax / accel = 4 s
        r.send(M.Track(r.t, "TRACKING", off, request_id=r.mission._request_id))
        speed = float(np.linalg.norm(vel_cmds(r.tick())[-1].v_map[:2]))
    assert speed == pytest.approx(vmax), speed
    # the vehicle is suddenly 1 m short of the area: the command drops to the servo's own at once
    target = np.array([30.0, 0.0])  # where the first track put the area
    r.vehicle.pos[:2] = target - [1.0, 0.0]
    r.send(M.Track(r.t, "TRACKING", np.array([0.0, -1.0]), request_id=r.mission._request_id))
    v = vel_cmds(r.tick())[-1].v_map
    assert float(np.linalg.norm(v[:2])) == pytest.approx(cfg.approach_gain_per_s * 1.0, rel=1e-6)

def test_approach_ignores_tracks_of_other_requests_and_hovers_without_track():
    r = Rig(M.MissionConfig(**FAST), pos=np.array([0.0, 0.0, 20.0]), armed=True, in_air=True)
    r.alive("vision", "mapping")
    r.tick()
    r.send(candidates(r.t, [candidate(1, PAVED, 50.0)]))
    r.send(M.Tick(r.t))
    r.send(M.Track(r.t, "TRACKING", np.array([5.0, 0.0]), request_id=r.mission._request_id + 7))
    v = vel_cmds(r.send(M.Tick(r.t)))[-1].v_map
    assert np.allclose(v, 0.0), f"hover until our own track arrives, got {v}"
    r.send(M.Track(r.t, "LOST", None, request_id=r.mission._request_id + 7))
    assert r.phase == M.APPROACH, "a LOST of another request is not ours"


def test_approach_on_late_tilt_free_tracks_flies_to_the_ground_point():
    # Tracks arrive 0.8 s after their frame, with the ground offset in map axes as of the capture
    # (vision's ground_offset_map_m): the mission adds it to where the vehicle was then, so the
    # target is a fixed ground point and the approach centres on it without overshoot.
    lag = 0.8
    r = Scenario(target=(12.0, -6.0))
    r.track_state = None  # replaced by the late tracks below
    hist: list[tuple[float, np.ndarray]] = []

    def late_track(r):
        hist.append((r.t, r.vehicle.pos.copy()))
        m = r.mission
        if m._request_id == 0 or r.t < lag:
            return None
        t_cap = r.t - lag
        p_cap = min(hist, key=lambda tp: abs(tp[0] - t_cap))[1]
        off_cam = R_BODYXY_CAMXY_NADIR.T @ (rot2(-r.vehicle.yaw) @ (r.target - p_cap[:2]))  # as of the capture
        return M.Track(r.t, "TRACKING", off_cam, request_id=m._request_id,
                       offset_map=r.target - p_cap[:2], captured_s=t_cap)

    r.periodic.insert(0, late_track)
    r.to_phase(M.APPROACH)
    dists = []
    while r.phase == M.APPROACH:
        r.tick()
        if r.mission._target_ground_xy is not None and r.mission._track.offset_map is not None:
            np.testing.assert_allclose(r.mission._target_ground_xy, r.target, atol=0.1)
        dists.append(float(np.linalg.norm(r.vehicle.pos[:2] - r.target)))
        assert r.t < 120, "APPROACH did not centre"
    assert r.phase == M.MAP, r.mission.reason
    d = np.array(dists)
    first_close = int(np.argmax(d < 0.5))
    assert d[first_close:].max() < 0.8, f"overshoot after centring: {d[first_close:].max():.2f} m"


def test_final_flies_on_telemetry_corrected_by_late_sparse_odometry():
    # Odometry at 2 Hz, 0.4 s late, in a LIO frame 3 m off the autopilot's: FINAL still commits to
    # the touchdown within land_xy_tolerance_m of the site in the LIO frame, and never descends low
    # while off.
    r = Scenario(odom_offset=(3.0, -2.0, 0.0))
    r.to_phase(M.FINAL)
    r.odom = False
    hist: list[tuple[float, np.ndarray]] = []

    def late_odom(r):
        hist.append((r.t, r.vehicle.pos.copy()))
        if int(round(r.t * 10)) % 5:
            return None
        t_cap = r.t - 0.4
        p_cap = min(hist, key=lambda tp: abs(tp[0] - t_cap))[1]
        return M.Odometry(r.t, p_cap + r.odom_offset, r.vehicle.yaw, captured_s=t_cap)

    r.periodic.insert(0, late_odom)
    shifted = False
    while r.phase == M.FINAL and not r.mission._handover:
        out = r.tick()
        target = r.mission._site.position
        lio = r.vehicle.pos + r.odom_offset
        if r.mission._odom is not None and r.t > 1.0:  # the estimate FINAL flies on is the LIO pose now
            err = np.linalg.norm(r.mission._final_pos() - lio)
            assert err < 0.05, f"FINAL's position {err:.2f} m from the LIO pose now (odometry 0.4 s late)"
        if not shifted and lio[2] - target[2] < 1.0:
            r.target = r.target + [0.4, 0.0]  # the map refines the site 0.4 m east, low down
            shifted = True
        h, off = lio[2] - target[2], float(np.linalg.norm(lio[:2] - target[:2]))
        vz = [c.v_map[2] for c in vel_cmds(out)]
        assert not (vz and vz[-1] < 0 and off > 0.2), f"descending at {h:.2f} m while {off:.2f} m off the site"
        assert r.t < 300
    assert shifted
    lio = r.vehicle.pos + r.odom_offset
    off = float(np.linalg.norm(lio[:2] - target[:2]))
    assert off <= r.cfg.land_xy_tolerance_m + 0.02, f"handed over {off:.3f} m off the site"
    assert M.final_xy_tolerance_m(0.5, r.cfg) == r.cfg.land_xy_tolerance_m
    assert M.final_xy_tolerance_m(10.0, r.cfg) == r.cfg.final_xy_tolerance_m
    mid = 0.5 * (r.cfg.land_handover_height_m + r.cfg.descent_slow_height_m)
    assert M.final_xy_tolerance_m(mid, r.cfg) == pytest.approx(0.5 * (r.cfg.land_xy_tolerance_m
                                                                      + r.cfg.final_xy_tolerance_m))


@pytest.mark.parametrize("mode", ["held_offset", "lio"])
def test_final_frame_modes_when_the_lio_frame_drifts_in_final(mode):
    # The site was mapped and chosen with LIO = autopilot + (3, -2); during FINAL the LIO frame
    # drifts 0.05 m/s east against the world. "held_offset" lands where the site was mapped;
    # "lio" follows the drifting frame (right only when the map drifts with it).
    r = Scenario(M.MissionConfig(**FAST, final_position=mode), odom_offset=(3.0, -2.0, 0.0))
    r.to_phase(M.FINAL)
    site_lio = r.site_lio().copy()
    r.publish_sites = False
    r.periodic.append(lambda r: M.LandingSites(r.t, [M.Site(site_lio, 10.0, 0.3)], n_map_points=5000))
    t0 = r.t
    while r.phase == M.FINAL and r.t < t0 + 200:
        r.odom_offset = np.array([3.0 + 0.05 * (r.t - t0), -2.0, 0.0])
        r.tick()
    assert r.phase in (M.LANDED, M.DISARMED), r.mission.reason
    drift = 0.05 * (r.t - t0)
    off_world = float(np.linalg.norm(r.vehicle.pos[:2] - r.target))
    if mode == "held_offset":
        assert off_world <= r.cfg.land_xy_tolerance_m + 0.05, f"{off_world:.2f} m from the mapped site"
    else:
        assert off_world >= 0.5 * drift, f"lio mode should follow the {drift:.2f} m frame drift"
    with pytest.raises(M.MissionConfigError, match="final_position"):
        M.MissionConfig(final_position="gps")


def test_full_flight_phases_and_landing_on_the_lio_site():
    r = Scenario(odom_offset=(3.0, -2.0, 0.5))
    r.to_phase(M.DISARMED, max_s=300)
    seq = [c.new for c in r.phase_changes()]
    assert seq == [M.TAKEOFF, M.SEARCH, M.APPROACH, M.MAP, M.SELECT, M.FINAL, M.LANDED, M.DISARMED], seq
    # FINAL steered in the LIO frame: the vehicle is over the site in that frame
    err = np.linalg.norm(r.vehicle.pos[:2] + r.odom_offset[:2] - r.site_lio()[:2])
    assert err <= r.cfg.final_xy_tolerance_m, f"landed {err:.2f} m from the site"
    assert r.of(M.RequestTrack)[0].candidate_id == 7
    assert r.of(M.StopTrack), "tracking is stopped once the map is up"
    assert r.of(M.Disarm) and not r.of(M.Land), "touched down under offboard (the default), then disarmed"
    # every velocity command respects the configured limits
    for v in (c.v_map for c in r.of(M.VelocitySetpoint)):
        assert np.linalg.norm(v[:2]) <= r.cfg.max_xy_speed_m_s + 1e-9, v
        assert -r.cfg.max_down_speed_m_s - 1e-9 <= v[2] <= r.cfg.max_up_speed_m_s + 1e-9, v
    finals = [c for t, c in r.log if isinstance(c, M.VelocitySetpoint) and c.yaw_rad == pytest.approx(0.3)]
    assert finals, "FINAL holds the site's landing yaw"


# ---- track lost ------------------------------------------------------------------------------


def test_track_lost_holds_and_resumes_on_reacquisition():
    r = Scenario()
    r.to_phase(M.APPROACH)
    r.run(2)
    n_req = len(r.of(M.RequestTrack))
    r.track_state = "LOST"
    r.tick()
    assert r.phase == M.HOLD and r.mission.state().hold_kind == "track_lost"
    assert isinstance(r.log[-1][1], (M.Hold, M.PhaseChanged)) and r.of(M.Hold)
    r.run(2)
    assert r.phase == M.HOLD
    r.track_state = "TRACKING"
    out = r.tick()
    assert r.phase == M.APPROACH and "reacquired" in r.mission.reason
    assert len(r.of(M.RequestTrack)) == n_req, "resuming does not re-request the track"
    assert vel_cmds(out), "servoing resumes at once"


def test_track_lost_timeout_searches_elsewhere_and_excludes_the_area():
    cfg = M.MissionConfig(**FAST, track_lost_timeout_s=3.0)
    r = Scenario(cfg)
    r.to_phase(M.APPROACH)
    r.run(1)
    r.track_state = "LOST"
    r.run(4)
    assert r.phase == M.SEARCH and r.mission.state().search_round == 2, r.mission.reason
    assert r.of(M.StopTrack)
    # the same area is offered again: it must not be chosen
    r.track_state = None
    r.run(10)
    assert r.phase == M.SEARCH, "an area that failed is not approached again"


def test_a_redetection_far_from_the_area_is_not_taken_for_the_area():
    # LOST, then the tracker's re-detection picks another region of the class 25 m away: that is
    # not the area sliding. The area is not given up; the track is requested again on the fresh
    # candidate nearest the area, and the approach goes on to MAP over the area.
    r = Scenario(M.MissionConfig(**FAST))
    r.to_phase(M.APPROACH)
    r.run(2)
    n_req = len(r.of(M.RequestTrack))
    area = r.target.copy()
    elsewhere = area + np.array([25.0, 0.0])
    req0 = r.mission._request_id
    r.track_state = "LOST"
    r.run(1)
    assert r.phase == M.HOLD
    r.track_state = None
    out = r.send(M.Track(r.t, "TRACKING", cam_offset(r, elsewhere), reacquired=True, request_id=req0))
    out += r.tick()
    assert r.phase == M.APPROACH, f"{r.phase}: {r.mission.reason}"
    reqs = r.of(M.RequestTrack)
    assert len(reqs) == n_req + 1 and reqs[-1].request_id > req0, "the track was not requested again"
    assert reqs[-1].candidate_id == 7, "requested again on another candidate than the area's"
    assert np.linalg.norm(r.mission._target_ground_xy - area) < 1.0, "the far re-detection moved the target"
    assert any("re-detected" in n.text for n in r.of(M.Notice, out))
    r.track_state = "TRACKING"  # the new request tracks the area
    r.run_until(lambda q: q.phase != M.APPROACH, max_s=90, what="leaving APPROACH")
    assert r.phase == M.MAP and np.linalg.norm(r.vehicle.pos[:2] - area) < 1.5, r.mission.reason
    # a re-detection near where the area was is taken
    r = Scenario(M.MissionConfig(**FAST))
    r.to_phase(M.APPROACH)
    r.run(2)
    req0 = r.mission._request_id
    r.track_state = None
    r.send(M.Track(r.t, "TRACKING", cam_offset(r, r.target + [3.0, 0.0]), reacquired=True, request_id=req0))
    r.tick()
    assert r.mission._request_id == req0 and np.linalg.norm(r.mission._target_ground_xy - r.target - [3.0, 0]) < 0.5


def test_a_track_that_slides_away_from_the_chosen_area_is_given_up():
    # The tracked ground point slides along (a long road) at 1.5 m/s: once it is more than
    # approach_max_drift_m from where the candidate was chosen, the area is given up, and that
    # place excluded (an evaluation flight followed a road 100 m to the world's edge).
    r = Scenario(M.MissionConfig(**FAST, approach_max_drift_m=20.0))
    r.to_phase(M.APPROACH)
    origin = r.target.copy()
    while r.phase in (M.APPROACH, M.HOLD) and r.t < 120:
        r.target = r.target + np.array([0.15, 0.0])
        r.tick()
    assert r.phase == M.SEARCH and "drifted" in r.mission.reason, r.mission.reason
    moved = float(np.linalg.norm(r.target - origin))
    assert 20.0 <= moved <= 24.0, f"given up after the target moved {moved:.1f} m"
    assert any(np.linalg.norm(e - origin) < 3.0 for e in r.mission._excluded_areas), r.mission._excluded_areas
    assert r.of(M.StopTrack)


def test_drift_counts_from_the_first_tracked_point_not_the_candidates_centroid():
    # A region wider than the view: its centroid (where the candidate says it is) lies 25 m from
    # the centre of its box, where the tracker starts and stays. That is no sliding: the vehicle
    # centres on the tracked point and maps (three evaluation flights gave such areas up as
    # "drifted 20 m" within a second of the choice).
    r = Scenario(M.MissionConfig(**FAST, approach_max_drift_m=20.0))
    r.periodic[0] = lambda q: (candidates(q.t, [candidate(7, PAVED, 900.0, offset_m=cam_offset(q, q.target + [25.0, 0.0]))])
                               if q.publish_candidates else None)
    r.to_phase(M.APPROACH)
    chosen = r.mission._target_ground_xy.copy()
    assert np.linalg.norm(chosen - (r.target + [25.0, 0.0])) < 1.0, "the candidate's ground point is its centroid"
    r.run_until(lambda q: q.phase != M.APPROACH, max_s=90, what="leaving APPROACH")
    assert r.phase == M.MAP, f"{r.phase}: {r.mission.reason}"
    assert np.linalg.norm(r.vehicle.pos[:2] - r.target) < 1.5, "centred on the tracked point"


@pytest.mark.parametrize("bbox", [[0, 0, 640, 480], [560, 0, 60, 480], [0, 400, 640, 60]],
                         ids=["fills", "crosses_vertically", "crosses_horizontally"])
def test_a_candidate_spanning_the_frame_is_approached_without_a_track(bbox):
    # landable ground all round (the candidate's box is the whole 640 x 480 frame), or a strip
    # crossing the view (a road): tracking the first follows the image itself, a patch of
    # uniform terrain or a road slides, so no track is requested: the vehicle flies to the
    # candidate's ground point and maps there, even with the tracker silent; an ordinary
    # candidate is still tracked by its own box
    r = Scenario(M.MissionConfig(**FAST))
    r.track_state = None  # no track ever arrives
    x, y, w, h = bbox
    r.periodic[0] = lambda q: candidates(q.t, [M.CandidateInfo(
        id=3, class_id=PAVED, area_px=w * h, area_m2=900.0, centroid_px=np.array([x + w / 2, y + h / 2]),
        bbox_xywh=np.array(bbox), offset_m=cam_offset(q, q.target))])
    r.to_phase(M.APPROACH)
    assert not r.of(M.RequestTrack), f"a track was requested for {bbox}"
    r.run_until(lambda q: q.phase != M.APPROACH, max_s=90, what="leaving APPROACH")
    assert r.phase == M.MAP, f"{r.phase}: {r.mission.reason}"
    assert np.linalg.norm(r.vehicle.pos[:2] - r.target) < 1.0, "mapped over the candidate's ground point"
    r = Scenario(M.MissionConfig(**FAST))
    r.to_phase(M.APPROACH)
    assert list(r.of(M.RequestTrack)[-1].bbox_xywh) == [300, 220, 40, 40]


def _edge_scenario(cfg: M.MissionConfig, whole_within_m: float | None, cut_x: int = 0) -> Scenario:
    """A paved area at (20, 10) whose box lies `cut_x` px from the left image edge until the
    vehicle is within `whole_within_m` of it (None: always), as a region half out of view does."""
    r = Scenario(cfg)

    def cands(q):
        if not q.publish_candidates:
            return None
        near = whole_within_m is not None and np.linalg.norm(q.target - q.vehicle.pos[:2]) <= whole_within_m
        bbox = [200, 200, 60, 60] if near else [cut_x, 200, 60, 60]
        return candidates(q.t, [M.CandidateInfo(id=4, class_id=PAVED, area_px=3600, area_m2=60.0,
                                                centroid_px=np.array([bbox[0] + 30.0, 230.0]),
                                                bbox_xywh=np.array(bbox), offset_m=cam_offset(q, q.target))])

    r.periodic[0] = cands
    return r


@pytest.mark.parametrize("cut_x", [0, 20], ids=["at_the_edge", "within_the_margin"])
def test_a_candidate_cut_by_the_image_edge_is_seen_whole_before_it_is_tracked(cut_x):
    # a region half out of view: a track of its visible part slides as the rest comes in, so
    # SEARCH flies on towards it at search altitude and chooses it (and requests the track by
    # its whole box) only once it is whole in view. A box 20 px inside a 640 px frame is within
    # the margin (4% of the width, 25.6 px): the approach's tilt would push it out of view
    r = _edge_scenario(M.MissionConfig(**FAST), whole_within_m=12.0, cut_x=cut_x)
    r.to_phase(M.APPROACH)
    req = r.of(M.RequestTrack)
    assert req and list(req[-1].bbox_xywh) == [200, 200, 60, 60], "the track was requested on the cut box"
    d = float(np.linalg.norm(r.target - r.vehicle.pos[:2]))
    assert 10.0 <= d <= 12.0 + 1e-6, f"chosen {d:.1f} m from the area: not when it came whole into view"
    assert abs(r.vehicle.pos[2] - r.cfg.search_alt_m) < 1.5, "the look is flown at search altitude"
    assert any("cut by the image edge" in n.text for n in r.of(M.Notice))


@pytest.mark.parametrize("look_max_m", [15.0, 40.0], ids=["look_limit", "at_ground_point"])
def test_a_candidate_that_stays_cut_is_approached_by_its_ground_point(look_max_m):
    # larger than the view or cut whatever the vehicle does: after `candidate_look_max_m` (or at
    # its ground point) it is taken as it is, by its ground point, without a track
    r = _edge_scenario(M.MissionConfig(**FAST, candidate_look_max_m=look_max_m), whole_within_m=None)
    r.track_state = None
    r.to_phase(M.APPROACH)
    assert not r.of(M.RequestTrack), "a track was requested for a cut candidate"
    moved = float(np.linalg.norm(r.vehicle.pos[:2]))  # the search started over (0, 0)
    left = float(np.linalg.norm(r.target - r.vehicle.pos[:2]))
    if look_max_m == 15.0:
        assert 14.0 <= moved <= 15.5, f"looked {moved:.1f} m"
    else:
        assert left <= r.cfg.waypoint_tolerance_m + 0.5, f"chosen {left:.1f} m short of the ground point"
    r.run_until(lambda q: q.phase != M.APPROACH, max_s=90, what="leaving APPROACH")
    assert r.phase == M.MAP and np.linalg.norm(r.vehicle.pos[:2] - r.target) < 1.0, r.mission.reason


def test_the_edge_look_can_be_turned_off():
    r = _edge_scenario(M.MissionConfig(**FAST, approach_edge_cut=False), whole_within_m=None)
    r.to_phase(M.APPROACH)
    assert list(r.of(M.RequestTrack)[-1].bbox_xywh) == [0, 200, 60, 60]
    assert np.linalg.norm(r.target - r.vehicle.pos[:2]) > 18.0, "flew on before choosing"


def test_approach_timeout_counts_across_track_lost_holds():
    # A track that flaps LOST/reacquired every second never lets the vehicle centre; each
    # reacquisition resumes APPROACH, but its timeout counts from the area's choice.
    r = Scenario(M.MissionConfig(**FAST, approach_timeout_s=20.0, approach_max_xy_speed_m_s=0.5),
                 target=(150.0, 0.0))
    r.to_phase(M.APPROACH)
    t0 = r.t
    while r.phase in (M.APPROACH, M.HOLD) and r.t < t0 + 60:
        r.track_state = "LOST" if int(r.t - t0) % 2 else "TRACKING"
        r.tick()
    assert r.phase == M.SEARCH and "APPROACH timeout" in r.mission.reason, r.mission.reason
    assert r.t - t0 <= 20.0 + 1.5, f"gave up {r.t - t0:.1f} s after the choice"


# ---- map and select --------------------------------------------------------------------------


def test_map_waits_min_time_and_descends_slowly():
    r = Scenario()
    r.to_phase(M.MAP)
    t0 = r.t
    out = r.run_until(lambda r: r.phase == M.SELECT, 20, "select")
    assert r.t - t0 >= r.cfg.map_min_time_s - 1e-6
    vz = [c.v_map[2] for c in vel_cmds(out)]
    assert min(vz) >= -r.cfg.map_descent_speed_m_s - 1e-9, min(vz)


def test_map_timeout_without_sites_searches_elsewhere_then_returns():
    cfg = M.MissionConfig(**FAST, map_timeout_s=3.0, max_search_rounds=2)
    r = Scenario(cfg)
    r.publish_sites = False
    r.to_phase(M.MAP)
    r.run(4)
    assert r.phase == M.SEARCH and "no landing site" in r.mission.reason
    # a second area far away: found, approached, mapped, again without sites -> return
    r.target = np.array([-40.0, 30.0])
    r.to_phase(M.MAP, max_s=200)
    r.run(4)
    assert r.phase == M.RETURN and "search rounds" in r.mission.reason
    assert r.of(M.ReturnToLaunch)


def test_select_without_approval_goes_final_on_best_site():
    r = Scenario()
    r.extra_sites = [M.Site(r.site_lio() + np.array([3.0, 0.0, 0.0]), 50.0, 1.0)]
    r.to_phase(M.FINAL)
    assert np.allclose(r.mission._site.position, r.site_lio() + np.array([3.0, 0.0, 0.0])), "highest score wins"


def test_select_takes_the_nearest_of_the_sites_that_score_alike():
    # a flat pad gives many sites at the score's ceiling: the nearest of those within
    # select_equal_score_fraction of the best is flown to, not the list's first
    r = Scenario()
    r.extra_sites = [M.Site(r.site_lio() + np.array([25.0, 0.0, 0.0]), 100.0, 1.0),
                     M.Site(r.site_lio() + np.array([1.0, 0.0, 0.0]), 95.0, 1.0),
                     M.Site(r.site_lio() + np.array([0.5, 0.0, 0.0]), 40.0, 1.0)]
    r.to_phase(M.SELECT)
    here = r.mission._odom.position_map.copy()
    r.to_phase(M.FINAL)
    chosen = r.mission._site.position
    alike = [s.position for s in r.extra_sites[:2]]
    assert any(np.allclose(chosen, p) for p in alike), "a site scoring under 0.9 of the best was chosen"
    d = [float(np.hypot(*(p[:2] - here[:2]))) for p in alike]
    assert np.allclose(chosen, alike[int(np.argmin(d))]), f"not the nearest of the alike sites ({d})"
    r2 = Scenario(M.MissionConfig(**FAST, select_equal_score_fraction=1.0))
    r2.extra_sites = list(r.extra_sites)
    r2.to_phase(M.FINAL)
    assert np.allclose(r2.mission._site.position, r.extra_sites[0].position), "1.0: the best score wins"
    with pytest.raises(M.MissionConfigError, match="select_equal_score_fraction"):
        M.MissionConfig(select_equal_score_fraction=0.0)


def test_approval_gating():
    r = Scenario(M.MissionConfig(**FAST, require_approval=True))
    r.extra_sites = [M.Site(r.site_lio() + np.array([3.0, 0.0, 0.0]), 5.0, 1.0)]
    r.to_phase(M.SELECT)
    r.run(3)
    st = r.mission.state()
    assert r.phase == M.SELECT and st.awaiting_approval, "no FINAL without approval"
    assert np.allclose(st.target_map, r.site_lio())
    r.send(M.OperatorCommand(r.t, "reject"))
    r.run(1)
    st = r.mission.state()
    assert st.awaiting_approval and np.allclose(st.target_map[:2], r.site_lio()[:2] + [3.0, 0.0]), \
        "after a reject the next site is proposed"
    r.send(M.OperatorCommand(r.t, "approve"))
    assert r.phase == M.FINAL and "approved" in r.mission.reason
    assert np.allclose(r.mission._site.position[:2], r.site_lio()[:2] + [3.0, 0.0])


def test_approval_timeout_searches_elsewhere():
    r = Scenario(M.MissionConfig(**FAST, require_approval=True, approval_timeout_s=4.0))
    r.to_phase(M.SELECT)
    r.run(5)
    assert r.phase == M.SEARCH and "no approval" in r.mission.reason


def test_approve_without_proposal_is_only_a_notice():
    r = Scenario()
    r.to_phase(M.SEARCH)
    out = r.send(M.OperatorCommand(r.t, "approve"))
    assert r.phase == M.SEARCH and r.of(M.Notice, out)


# ---- final -----------------------------------------------------------------------------------


def test_descent_profile_slows_near_the_ground():
    cfg = M.MissionConfig()
    hs = np.linspace(0.0, 20.0, 201)
    v = np.array([M.descent_speed_m_s(h, cfg) for h in hs])
    assert np.all(np.diff(v) >= -1e-12), "speed never grows toward the ground"
    assert v[0] == pytest.approx(cfg.descent_slow_m_s) and v[-1] == pytest.approx(cfg.descent_fast_m_s)
    assert M.descent_speed_m_s(1.0, cfg) < 0.5 * M.descent_speed_m_s(10.0, cfg)


@pytest.mark.parametrize("touchdown", ["offboard", "autopilot"])
def test_final_descent_commands_slow_down_and_touch_down(touchdown):
    r = Scenario(M.MissionConfig(**FAST, touchdown=touchdown))
    r.to_phase(M.FINAL)
    rows = []
    while r.phase == M.FINAL and r.t < 400:
        out = r.tick()
        vs = vel_cmds(out)
        if vs and r.mission._odom is not None:
            h = r.mission._odom.position_map[2] - r.site_lio()[2]
            rows.append((h, -vs[-1].v_map[2]))
    rows = np.array(rows)
    high = rows[rows[:, 0] > 6.0][:, 1]
    low = rows[(rows[:, 0] < 2.0) & (rows[:, 1] > 0)][:, 1]
    assert high.size and low.size, rows[:5]
    assert low.max() < high.min(), f"near the ground {low.max():.2f} m/s vs high {high.min():.2f} m/s"
    lands = [t for t, c in r.log if isinstance(c, M.Land)]
    below = rows[rows[:, 0] < r.cfg.land_handover_height_m - 0.1]
    assert not below.size, "no velocity setpoints below the handover height"
    if touchdown == "autopilot":
        assert lands, "Land hands the touchdown to the autopilot"
        assert not r.of(M.PositionSetpoint)
    else:
        assert not lands, "the mission touches down itself"
        assert r.of(M.PositionSetpoint), "the touchdown is flown on position setpoints"
    assert r.phase == M.LANDED or r.phase == M.DISARMED


def test_touchdown_setpoints_hold_the_site_in_the_autopilot_frame_and_lead_down():
    # LIO frame 3 m east, 2 m south and 0.5 m up of the autopilot's: the setpoint is the site in
    # the autopilot's frame, its height touchdown_lead_s x touchdown_speed_m_s below the vehicle
    r = Scenario(M.MissionConfig(**FAST), odom_offset=(3.0, -2.0, 0.5))
    r.to_phase(M.FINAL)
    r.run_until(lambda r: r.mission._handover, max_s=300, what="commit")
    n = 0
    while r.phase == M.FINAL:
        out = r.tick()
        for c in r.of(M.PositionSetpoint, out):  # the vehicle has not moved since the telemetry
            n += 1
            assert np.allclose(c.p_map[:2], r.target, atol=0.1), (c.p_map, r.target)
            lead = r.cfg.touchdown_speed_m_s * r.cfg.touchdown_lead_s
            assert c.p_map[2] == pytest.approx(r.vehicle.pos[2] - lead, abs=1e-9)
            assert c.yaw_rad == pytest.approx(0.3)
        assert r.t < 400
    assert n >= 1 and r.phase in (M.LANDED, M.DISARMED)


@pytest.mark.parametrize("touchdown", ["offboard", "autopilot"])
def test_touchdown_under_offboard_keeps_steering_to_the_ground(touchdown):
    # what the touchdown under offboard keeps: the last metres steered onto the site, where the
    # autopilot's Land holds the position it was handed over at
    r = Scenario(M.MissionConfig(**FAST, touchdown=touchdown, land_xy_tolerance_m=0.08))
    r.to_phase(M.FINAL)
    while not r.mission._handover:
        r.tick()
        assert r.phase == M.FINAL and r.t < 300, r.mission.reason
    r.vehicle.pos_gain = 0.95  # from here at an autopilot's pace
    # committed 0.8 m up: now the site is refined 6 cm west (the handover tolerance allows 8 cm)
    r.publish_sites = False
    site_at_commit = r.mission._site.position.copy()
    r.mission._site = dataclasses.replace(r.mission._site, position=site_at_commit + [-0.06, 0, 0])
    r.run_until(lambda r: r.phase in (M.LANDED, M.DISARMED), max_s=30, what="touchdown")
    off = float(np.linalg.norm(r.vehicle.pos[:2] + r.odom_offset[:2] - r.mission._site.position[:2]))
    if touchdown == "offboard":
        assert off < 0.02, f"touched down {off:.3f} m off the site with the mission steering"
    else:
        assert off > 0.04, f"the autopilot lands where it was handed over ({off:.3f} m off)"


def test_touchdown_under_offboard_falls_back_to_land_without_a_touchdown():
    # the land detector never fires (the vehicle stands on something the mission cannot see):
    # touchdown_timeout_s after committing, Land hands the touchdown to the autopilot
    r = Scenario(M.MissionConfig(**FAST, touchdown_timeout_s=4.0))
    r.to_phase(M.FINAL)
    r.run_until(lambda r: r.mission._handover, max_s=300, what="commit")
    t0 = r.t
    r.vehicle.ground_z = r.vehicle.pos[2] - 0.3  # stops 0.3 m down, telemetry stays in the air
    real_tel = r.telemetry
    r.telemetry = lambda: dataclasses.replace(real_tel(), in_air=True, landed=False)
    out = r.run_until(lambda r: bool(r.of(M.Land)), max_s=10, what="Land fallback")
    assert r.t - t0 == pytest.approx(4.0, abs=0.25)
    assert r.phase == M.FINAL and not vel_cmds(out[-1:])
    assert not vel_cmds(r.run(1.0)), "no setpoints once the autopilot lands"
    with pytest.raises(M.MissionConfigError, match="touchdown"):
        M.MissionConfig(touchdown="drop")
    with pytest.raises(M.MissionConfigError, match="touchdown_speed_m_s"):
        M.MissionConfig(touchdown_speed_m_s=0.0)


def _commit_with_autopilot_loop(r, push_m=(0.0, 0.0, 0.0)):
    """FINAL to the commit to touch down; from there the vehicle moves like an autopilot's
    position loop (PX4 MPC_XY_P 0.95 1/s), held ``push_m`` off its setpoint."""
    r.to_phase(M.FINAL)
    r.run_until(lambda r: r.mission._handover, max_s=300, what="commit")
    r.vehicle.pos_gain, r.vehicle.push_m = 0.95, np.asarray(push_m, float)


@pytest.mark.parametrize("gain", [0.0, 1.5, 3.0])
def test_touchdown_setpoint_leads_the_site_against_a_push(gain):
    # a steady 0.15 m push off the setpoint: led by gain x the offset, the vehicle touches down
    # 0.15 / (1 + gain) off the site (0.15 m with the site itself as the setpoint)
    # (a slow touchdown, 0.1 m/s, so the loop settles against the push before the ground)
    r = Scenario(M.MissionConfig(**FAST, touchdown_xy_gain=gain, touchdown_speed_m_s=0.1),
                 odom_offset=(3.0, -2.0, 0.5))
    _commit_with_autopilot_loop(r, push_m=(0.15, 0.0, 0.0))
    r.run_until(lambda r: r.phase in (M.LANDED, M.DISARMED), max_s=20, what="touchdown")
    off = r.vehicle.pos[:2] + r.odom_offset[:2] - r.mission._site.position[:2]
    assert off[0] == pytest.approx(0.15 / (1 + gain), abs=0.01) and abs(off[1]) < 0.01, off
    assert not r.of(M.Land)


def test_touchdown_lead_is_capped():
    r = Scenario(M.MissionConfig(**FAST, touchdown_xy_gain=3.0, touchdown_xy_lead_max_m=0.2))
    r.to_phase(M.FINAL)
    r.run_until(lambda r: r.mission._handover, max_s=300, what="commit")
    r.mission._site = dataclasses.replace(r.mission._site, position=r.mission._site.position + [0.5, 0, 0])
    sp = r.of(M.PositionSetpoint, r.tick())[-1]
    assert sp.p_map[0] - (r.target[0] + 0.5) == pytest.approx(0.2, abs=0.01), "0.5 m x 3 capped at 0.2 m"


def test_final_holds_altitude_until_over_the_site():
    r = Scenario()
    r.to_phase(M.FINAL)
    r.mission._site = dataclasses.replace(r.mission._site, position=r.mission._site.position + [2.0, 0, 0])
    v = vel_cmds(r.tick())[-1].v_map
    assert v[2] == pytest.approx(0.0) and v[0] > 0, f"moves over first, no descent while 2 m off: {v}"
    assert np.linalg.norm(v[:2]) <= r.cfg.final_max_xy_speed_m_s + 1e-9


def test_final_far_site_is_reached_at_the_transit_altitude():
    # 12 m away at mapping height: climb in place to the search altitude, fly over, then descend
    r = Scenario(target=(20.0, 10.0))
    r.to_phase(M.FINAL)
    r.target = r.target + [12.0, 0.0]  # mapping now reports the site 12 m east
    r.mission._site = dataclasses.replace(r.mission._site, position=r.site_lio().copy())
    r.mission._site_origin = r.mission._site.position[:2].copy()
    r.mission._final_near = r.mission._final_transit_up = False  # as if FINAL began with it there
    start_xy, h0 = r.vehicle.pos[:2].copy(), r.mission._height()
    assert h0 < r.cfg.search_alt_m - 2
    top = r.cfg.search_alt_m - r.cfg.alt_tolerance_m
    while r.mission._height() < top:
        v = vel_cmds(r.tick())[-1].v_map
        assert v[2] > 0 and (np.allclose(v[:2], 0.0) or r.mission._final_transit_up), f"climbs in place first: {v}"
        assert r.t < 200
    assert np.linalg.norm(r.vehicle.pos[:2] - start_xy) < 0.2, "moved over before climbing"
    while np.linalg.norm(r.vehicle.pos[:2] - r.target) > r.cfg.final_transit_min_dist_m:
        r.tick()
        assert r.mission._height() >= top - 0.5, "transit holds the transit altitude"
        assert r.t < 300
    r.run_until(lambda r: r.phase in (M.LANDED, M.DISARMED), 200, "lands after the transit")
    assert np.linalg.norm(r.vehicle.pos[:2] - r.target) <= r.cfg.land_xy_tolerance_m + 0.05


class CorridorScenario(Scenario):
    """From SELECT on, mapping's site is `shift` (m, east) away, with a transit corridor whose top
    is `below` m under the vehicle's LIO position (None: not mapped), starting `from_off` m off."""

    def __init__(self, cfg, below, from_off=0.0, shift=12.0):
        super().__init__(cfg)
        self.below, self.from_off, self.shift = below, from_off, shift
        self.periodic = [CorridorScenario._sites if f is Scenario._sites else f for f in self.periodic]

    def site_lio(self) -> np.ndarray:
        far = self.mission.phase in (M.SELECT, M.FINAL, M.LANDED, M.DISARMED)
        return super().site_lio() + ([self.shift, 0.0, 0.0] if far else 0.0)

    def _sites(self):
        ls = super()._sites()
        o = self.mission._odom
        if ls is None or o is None or self.below is None:
            return ls
        s = dataclasses.replace(ls.sites[0], transit_top=float(o.position_map[2] - self.below),
                                transit_from=o.position_map + [0.0, self.from_off, 0.0])
        return dataclasses.replace(ls, sites=[s, *ls.sites[1:]])


@pytest.mark.parametrize("below, from_off, clearance, level", [
    (5.0, 0.0, 3.0, True),  # everything on the way 5 m under: level
    (2.0, 0.0, 3.0, False),  # something reaches within 3 m of the vehicle (a crown's top may be out of view)
    (None, 0.0, 3.0, False),  # the corridor is not mapped
    (5.0, 4.0, 3.0, False),  # the corridor was measured from 4 m away
    (5.0, 0.0, 0.0, False),  # level transits turned off
])
def test_final_transit_is_level_only_over_a_corridor_mapped_well_below(below, from_off, clearance, level):
    r = CorridorScenario(M.MissionConfig(**{**FAST, "final_transit_level_clearance_m": clearance}), below, from_off)
    r.to_phase(M.FINAL)
    site = r.mission._site.position.copy()
    assert np.linalg.norm(site[:2] - r.mission._final_pos()[:2]) > 10, "FINAL begins 12 m from the site"
    h0, top = r.mission._height(), r.cfg.search_alt_m - r.cfg.alt_tolerance_m
    hs = []
    while np.linalg.norm(r.mission._final_pos()[:2] - site[:2]) > r.cfg.final_transit_min_dist_m:
        r.tick()
        hs.append(r.mission._height())
        assert r.t < 300
    if level:
        assert max(hs) < h0 + 0.5 and min(hs) > h0 - 0.5, f"level at {h0:.1f} m: {min(hs):.1f}-{max(hs):.1f}"
    else:
        assert max(hs) >= top - 0.5, f"climbs to the transit altitude {top:.1f} m: reached {max(hs):.1f}"
    r.run_until(lambda r: r.phase in (M.LANDED, M.DISARMED), 200, "lands after the transit")
    assert np.linalg.norm(r.vehicle.pos[:2] - (r.target + [r.shift, 0.0])) <= r.cfg.land_xy_tolerance_m + 0.05


def test_a_site_corridor_that_is_not_finite_is_dropped_and_counted():
    r = Scenario()
    r.to_phase(M.SELECT)
    bad = M.Site(r.site_lio(), 10.0, 0.3, transit_top=float("nan"), transit_from=np.zeros(3))
    r.send(M.LandingSites(r.t, [bad], n_map_points=5000))
    got = r.mission._sites.sites[0]
    assert got.transit_top is None and got.transit_from is None
    assert r.mission._transit_height(got)[0] == r.cfg.search_alt_m


def _in_final_low(r: Scenario, height_m: float = 4.0) -> None:
    r.to_phase(M.FINAL)
    r.run_until(lambda r: r.vehicle.pos[2] <= height_m, 60, "low in FINAL")


@pytest.mark.parametrize(
    "spoil, reason",
    [
        ("vanish", "no longer in landing_sites"),
        ("retest", "failed the re-test: slope"),
        ("moved", "no longer in landing_sites"),
        ("person", "person entered"),
        ("obstacle", "obstacle entered"),
    ],
)
def test_final_aborts_and_climbs_when_the_site_becomes_invalid(spoil, reason):
    r = Scenario()
    alt_site = M.Site(r.site_lio() + np.array([15.0, 0.0, 0.0]), 4.0, 0.0)
    r.extra_sites = [alt_site]
    _in_final_low(r)
    if spoil == "vanish":
        r.publish_sites = False
        r.send(M.LandingSites(r.t, [alt_site], n_map_points=5000))
        r.send(M.LandingSites(r.t, [alt_site], n_map_points=5000))
    elif spoil == "retest":  # still listed, but mapping's re-test of the target says it fails now
        r.publish_sites = False
        for _ in range(2):
            r.send(M.LandingSites(r.t, [M.Site(r.site_lio(), 10.0), alt_site], n_map_points=5000,
                                  target_query=r.mission._site.position.copy(), target=None, target_reason="slope"))
    elif spoil == "moved":
        r.send(M.LandingSites(r.t, [M.Site(r.site_lio() + [2.5, 0, 0], 10.0), alt_site]))
        r.send(M.LandingSites(r.t, [M.Site(r.site_lio() + [2.5, 0, 0], 10.0), alt_site]))
    else:
        r.send(M.Hazard(r.t, spoil, r.site_lio() + np.array([1.0, 0.5, 0.0]), 0.4))
    assert r.phase == M.ABORTED and reason in r.mission.reason, r.mission.reason
    h0 = r.mission._height()
    r.publish_sites = True
    out = r.run(1)
    assert vel_cmds(out) and all(c.v_map[2] > 0 for c in vel_cmds(out)), "abort climbs"
    r.run_until(lambda r: r.phase != M.ABORTED, 20, "climb done")
    assert r.mission._height() >= min(h0 + r.cfg.abort_climb_m, r.cfg.search_alt_m) - r.cfg.alt_tolerance_m
    r.run_until(lambda r: r.phase == M.FINAL, 20, "next site")
    assert np.allclose(r.mission._site.position, alt_site.position), "the spoiled site is not chosen again"


def test_a_site_near_a_recent_hazard_is_not_chosen_until_the_hazard_is_old():
    # A person walks through the site (abort) and on past the nearest alternative: the
    # re-selection must not land where they were seen seconds ago; once they are long gone
    # (hazard_memory_s) that ground is fine again.
    r = Scenario(M.MissionConfig(**FAST, hazard_memory_s=20.0))
    near = M.Site(r.site_lio() + np.array([4.0, 0.0, 0.0]), 4.0, 0.0)
    far = M.Site(r.site_lio() + np.array([15.0, 0.0, 0.0]), 4.0, 0.0)
    r.extra_sites = [near, far]
    _in_final_low(r)
    r.send(M.Hazard(r.t, "person", r.site_lio() + np.array([0.5, 0.0, 0.0]), 0.4))
    assert r.phase == M.ABORTED and "person" in r.mission.reason, r.mission.reason
    r.send(M.Hazard(r.t, "person", near.position + np.array([1.5, 1.0, 0.0]), 0.4))  # not in FINAL: remembered
    r.run_until(lambda r: r.phase == M.FINAL, 30, "next site")
    assert np.allclose(r.mission._site.position, far.position), "chose the ground the person was just on"
    assert r.mission._excluded(near) and not r.mission._excluded(far)
    # long after the sighting that ground is eligible again
    r2 = Scenario(M.MissionConfig(**FAST, hazard_memory_s=20.0))
    r2.send(M.Hazard(r2.t, "person", near.position + np.array([1.5, 1.0, 0.0]), 0.4))
    assert r2.mission._excluded(near) and not r2.mission._excluded(far)
    r2.run(21.0)
    assert not r2.mission._excluded(near), "a hazard older than hazard_memory_s still excludes"



def _walk_through(r: Scenario, start_xy, v_xy, seconds: float, period_s: float = 0.1, wobble_m: float = 0.1):
    """A person's sightings (mapping's watch, one per sweep) walking from start_xy at v_xy."""
    rng = np.random.default_rng(7)
    p0, v = np.asarray(start_xy, float), np.asarray(v_xy, float)
    t0 = r.t
    while r.t - t0 < seconds:
        xy = p0 + v * (r.t - t0) + rng.normal(0.0, wobble_m, 2)
        r.send(M.Hazard(r.t, "person", np.r_[xy, 0.0], 0.4))
        r.run(period_s)


@pytest.mark.parametrize("track_s", [5.0, 0.0])
def test_the_next_site_is_not_on_the_path_of_a_person_walking_through(track_s):
    # A person walks through the site along +y at 1.3 m/s (abort) and is watched crossing it
    # (mapping keeps watching a site given up). The best alternative, 7 m on along their path,
    # is beyond the 2 m round any sighting but where they will be in ~4 s: it is passed over for
    # the one off the path, unless the heading is not used (hazard_track_window_s = 0).
    r = Scenario(M.MissionConfig(**FAST, hazard_memory_s=20.0, hazard_track_window_s=track_s))
    on_path = M.Site(r.site_lio() + np.array([0.0, 7.0, 0.0]), 8.0, 0.0)
    off_path = M.Site(r.site_lio() + np.array([-7.0, 0.0, 0.0]), 4.0, 0.0)
    r.extra_sites = [on_path, off_path]
    _in_final_low(r)
    site = r.site_lio()[:2]
    _walk_through(r, site + [0.0, -2.2], [0.0, 1.3], 3.4)  # aborts at the first sighting
    assert any("person entered" in n.text for n in r.of(M.Notice)), "no abort for the person"
    r.run_until(lambda r: r.phase == M.FINAL, 40, "next site")
    chosen = r.mission._site.position
    if track_s > 0:
        assert np.allclose(chosen, off_path.position), f"chose {chosen}: on the walker's path"
        start, end, _ = r.mission._hazard_path()
        heading = (end - start) / np.linalg.norm(end - start)
        assert heading @ np.array([0.0, 1.0]) > 0.98, f"heading {heading}"
        assert np.linalg.norm(start - (site + [0.0, 2.2])) < 0.6, f"last seen at {start}"
    else:
        assert np.allclose(chosen, on_path.position), "control: without the heading the better site is chosen"
        assert r.mission._hazard_path() is None


def test_a_hazard_standing_still_or_several_hazards_give_no_path():
    r = Scenario(M.MissionConfig(**FAST, hazard_memory_s=20.0))
    site = r.site_lio()[:2]
    _walk_through(r, site + [3.0, 0.0], [0.0, 0.0], 3.0)  # a parked car: its sightings only
    assert r.mission._hazard_path() is None
    r2 = Scenario(M.MissionConfig(**FAST, hazard_memory_s=20.0))
    for k in range(30):  # two people seen in turn, 6 m apart: not one straight walk
        xy = site + ([3.0, 0.0] if k % 2 else [-3.0, 0.0]) + [0.0, 0.13 * k]
        r2.send(M.Hazard(r2.t, "person", np.r_[xy, 0.0], 0.4))
        r2.run(0.1)
    assert r2.mission._hazard_path() is None
    # one walk, then long after it: forgotten with its sightings
    r3 = Scenario(M.MissionConfig(**FAST, hazard_memory_s=20.0))
    _walk_through(r3, site, [1.0, 0.0], 3.0)
    assert r3.mission._hazard_path() is not None
    far_ahead = M.Site(np.r_[site + [15.0, 0.0], 0.0], 4.0, 0.0)
    assert r3.mission._excluded(far_ahead), "15 m ahead of a 1 m/s walker, within the memory's 20 s"
    r3.run(21.0)
    assert r3.mission._hazard_path() is None and not r3.mission._excluded(far_ahead)
    with pytest.raises(M.MissionConfigError):
        M.MissionConfig(**FAST, hazard_track_window_s=-1.0)

def test_final_follows_mapping_retest_of_its_site_not_the_ranking():
    # The site drops out of the top-k (another class took priority) and its score halves: the
    # re-test still passes it, so the landing goes on, onto the re-tested position.
    r = Scenario()
    _in_final_low(r)
    r.publish_sites = False
    moved = r.site_lio() + np.array([0.3, 0.0, 0.05])
    for _ in range(4):
        r.send(M.LandingSites(r.t, [M.Site(r.site_lio() + [15.0, 0, 0], 40.0)], n_map_points=5000,
                              target_query=r.mission._site.position.copy(), target=M.Site(moved, 3.0, 0.1, 2)))
        r.tick()
    assert r.phase == M.FINAL, r.mission.reason
    np.testing.assert_allclose(r.mission._site.position, moved)
    # a re-test of some other place (a stale target) does not count for this site: the list does
    r.send(M.LandingSites(r.t, [], n_map_points=5000, target_query=moved + [5.0, 0, 0], target=None,
                          target_reason="slope"))
    r.send(M.LandingSites(r.t, [], n_map_points=5000, target_query=moved + [5.0, 0, 0], target=None,
                          target_reason="slope"))
    assert r.phase == M.ABORTED and "no longer in landing_sites" in r.mission.reason, r.mission.reason


def test_final_site_may_be_refined_but_not_walked_away():
    r = Scenario(M.MissionConfig(**FAST, site_match_radius_m=1.0))
    _in_final_low(r)
    r.publish_sites = False
    origin = r.mission._site.position.copy()
    for k in range(1, 5):  # each re-test stands in a neighbour 0.5 m further east
        q = r.mission._site.position.copy()
        r.send(M.LandingSites(r.t, [], n_map_points=5000, target_query=q,
                              target=M.Site(origin + [0.5 * k, 0, 0], 5.0, 0.1, 2), target_reason="near_edge"))
        r.tick()
        if k <= 2:
            assert r.phase == M.FINAL and np.allclose(r.mission._site.position, origin + [0.5 * k, 0, 0])
    assert r.phase == M.ABORTED and "moved" in r.mission.reason, r.mission.reason


def test_final_site_is_not_refined_after_the_touchdown_handover():
    # Once the autopilot is landing, a neighbour standing in for the site no longer moves it: the
    # site (and the flight/state target the ground station and the evaluation read) is where the
    # vehicle was handed over. A failed re-test still aborts.
    r = Scenario(M.MissionConfig(**FAST, site_match_radius_m=1.0))
    r.to_phase(M.FINAL)
    while not r.mission._handover:
        r.tick()
        assert r.phase == M.FINAL and r.t < 300, r.mission.reason
    r.publish_sites = False
    site = r.mission._site.position.copy()
    r.send(M.LandingSites(r.t, [], n_map_points=5000, target_query=site,
                          target=M.Site(site + [0.5, 0, 0], 5.0, 0.1, 2), target_reason="near_edge"))
    r.tick()
    assert r.phase == M.FINAL and np.allclose(r.mission._site.position, site)
    assert np.allclose(r.mission.state().target_map, site)
    for _ in range(r.cfg.site_miss_limit):
        r.send(M.LandingSites(r.t, [], n_map_points=5000, target_query=site, target=None, target_reason="obstacle"))
    assert r.phase == M.ABORTED and "obstacle" in r.mission.reason, r.mission.reason


def test_final_single_missing_update_or_far_hazard_does_not_abort():
    r = Scenario()
    _in_final_low(r)
    r.send(M.LandingSites(r.t, [], n_map_points=5000))
    r.send(M.Hazard(r.t, "person", r.site_lio() + np.array([8.0, 0.0, 0.0]), 0.5))
    r.tick()
    assert r.phase == M.FINAL, r.mission.reason


def test_final_stale_or_degenerate_odometry_holds_then_aborts():
    r = Scenario(M.MissionConfig(**FAST, odometry_lost_timeout_s=2.0, odometry_max_age_s=0.5))
    _in_final_low(r, 5.0)
    r.odom = False
    out = r.run(1.0)
    assert r.phase == M.FINAL and np.allclose(vel_cmds(out)[-1].v_map, 0.0), "stale odometry: hover"
    r.run(2.0)
    assert r.phase == M.ABORTED and "odometry" in r.mission.reason
    r2 = Scenario()
    _in_final_low(r2, 5.0)
    r2.odom = False
    r2.send(M.Odometry(r2.t, r2.vehicle.pos, 0.0, degenerate=True))
    v = vel_cmds(r2.send(M.Tick(r2.t)))[-1].v_map
    assert np.allclose(v, 0.0), "degenerate odometry is not flown on"


# ---- failsafes -------------------------------------------------------------------------------


@pytest.mark.parametrize("phase", [M.SEARCH, M.APPROACH, M.MAP])
def test_vision_lost_holds_and_resumes_when_back(phase):
    r = Scenario()
    r.to_phase(phase)
    r.alive("vision", alive=False)
    assert r.phase == M.HOLD and r.mission.state().hold_kind == "vision_lost"
    assert isinstance(r.of(M.Hold)[-1], M.Hold)
    r.run(2)
    n_req = len(r.of(M.RequestTrack))
    r.alive("vision")
    assert r.phase == phase and "vision back" in r.mission.reason
    if phase == M.APPROACH:  # the restarted tracker knows nothing: the area below is requested again
        reqs = r.of(M.RequestTrack)
        assert len(reqs) == n_req + 1 and reqs[-1].candidate_id == 7, reqs
        r.run(2)
        assert r.phase == M.APPROACH and r.mission._tracking, "servoing on the new track"


def test_vision_lost_timeout_climbs_and_searches_again():
    r = Scenario(M.MissionConfig(**FAST, vision_lost_timeout_s=3.0))
    r.to_phase(M.MAP)
    r.publish_candidates = False
    r.track_state = None
    r.alive("vision", alive=False)
    r.run(4)
    assert r.phase == M.SEARCH and "vision still gone" in r.mission.reason
    r.run(10)
    assert r.vehicle.pos[2] == pytest.approx(r.cfg.search_alt_m, abs=0.5), "climbed back to search altitude"


@pytest.mark.parametrize("action, phase, cmd", [("land", M.FINAL, M.Land), ("return", M.RETURN, M.ReturnToLaunch)])
def test_mapping_lost_holds_then_lands_or_returns(action, phase, cmd):
    r = Scenario(M.MissionConfig(**FAST, mapping_lost_timeout_s=3.0, mapping_lost_action=action))
    r.to_phase(M.MAP)
    r.alive("mapping", alive=False)
    assert r.phase == M.HOLD and r.mission.state().hold_kind == "mapping_lost"
    r.run(4)
    assert r.phase == phase and "mapping still gone" in r.mission.reason
    assert isinstance(r.of(cmd)[-1], cmd)
    r.run_until(lambda r: r.phase in (M.LANDED, M.DISARMED), 200, "down")


def test_mapping_back_in_time_resumes():
    r = Scenario(M.MissionConfig(**FAST, mapping_lost_timeout_s=5.0))
    r.to_phase(M.SELECT)
    r.alive("mapping", alive=False)
    r.run(2)
    r.alive("mapping")
    assert r.phase == M.SELECT


def test_link_lost_stops_commanding_and_restore_holds():
    r = Scenario()
    r.to_phase(M.APPROACH)
    out = r.send(M.LinkLost(r.t, "heartbeat timeout"))
    assert r.of(M.Notice, out) and "link lost" in r.of(M.Notice, out)[0].text
    out = r.run(3)
    assert not [c for c in out if isinstance(c, M.VEHICLE_COMMANDS)], "nothing is sent while the link is down"
    r.send(M.OperatorCommand(r.t, "land_now"))
    assert r.phase == M.APPROACH, "operator commands are refused while the link is down"
    out = r.send(M.LinkRestored(r.t))
    assert r.phase == M.HOLD and r.mission.state().hold_kind == "link" and r.of(M.Hold, out)
    r.send(M.OperatorCommand(r.t, "resume"))
    assert r.phase == M.APPROACH



@pytest.mark.parametrize("resume_after_s", [10.0, 0.0])
def test_a_link_that_stays_back_resumes_the_held_phase_on_its_own(resume_after_s):
    # A 3 s telemetry gap in SEARCH (session 14's evaluation: a starved host) must not end the
    # mission in a return when the link then stays up; a link that flaps does not resume it.
    r = Scenario(M.MissionConfig(**FAST, link_resume_after_s=resume_after_s))
    r.to_phase(M.SEARCH)
    r.send(M.LinkLost(r.t, "no telemetry for 3.1 s"))
    r.run(3)
    r.send(M.LinkRestored(r.t))
    assert r.phase == M.HOLD and r.mission.state().hold_kind == "link"
    r.run(6)
    r.send(M.LinkLost(r.t, "again"))
    r.run(1)
    r.send(M.LinkRestored(r.t))
    r.run(7)
    assert r.phase == M.HOLD, "resumed on a link up for 7 s"
    if resume_after_s > 0:
        r.run(3.5)
        assert r.phase == M.SEARCH and "link up" in r.mission.reason, r.mission.reason
    else:
        r.run(r.cfg.hold_timeout_s - 7.0)
        assert r.phase == M.RETURN, "without the resume the hold times out into a return"
    with pytest.raises(M.MissionConfigError):
        M.MissionConfig(**FAST, link_resume_after_s=-1.0)

def test_battery_low_lands_at_best_known_site_now():
    r = Scenario()
    r.to_phase(M.APPROACH)
    r.run(2)
    r.vehicle.battery = 0.2
    r.tick()
    assert r.phase == M.FINAL and "battery low" in r.mission.reason
    assert np.allclose(r.mission._site.position, r.site_lio()), "the best site known so far"
    assert r.of(M.StopTrack)
    r.run_until(lambda r: r.phase in (M.LANDED, M.DISARMED), 200, "down")


@pytest.mark.parametrize("battery", [0.2, 0.9])
def test_a_low_battery_landing_whose_site_fails_goes_home_instead_of_searching(battery):
    """The soak (sessions 9-11): battery low at 25% -> FINAL onto the best known site, which failed
    mapping's re-test (rough); the mission then waited out SELECT's 30 s and started a new search
    round on what was left of the battery. With the battery low it returns home as soon as a
    fresh site list has nothing usable; with the battery fine (the control, the abort made by
    hand) it waits for a site and then searches again as before."""
    r = Scenario()
    r.to_phase(M.APPROACH)
    r.run(2)
    if battery < 0.25:
        r.vehicle.battery = battery
        r.tick()
        assert r.phase == M.FINAL and "battery low" in r.mission.reason, r.mission.reason
    else:
        r.to_phase(M.FINAL)
    r.publish_sites = False  # the only site fails its re-test
    for _ in range(2):
        r.send(M.LandingSites(r.t, [M.Site(r.site_lio(), 10.0)], n_map_points=5000,
                              target_query=r.mission._site.position.copy(), target=None, target_reason="rough"))
    assert r.phase == M.ABORTED and "re-test" in r.mission.reason, r.mission.reason
    r.publish_sites = True  # still listed: excluded after the abort
    r.run_until(lambda r: r.phase == M.SELECT, 60, "abort climb")
    t0 = r.t
    r.run_until(lambda r: r.phase != M.SELECT, 60, "out of SELECT")
    if battery < 0.25:
        assert r.phase == M.RETURN and "battery low" in r.mission.reason, r.mission.reason
        assert r.t - t0 <= 1.0, f"{r.t - t0:.1f} s in SELECT with the battery low"
        assert r.of(M.ReturnToLaunch)
    else:
        assert r.phase == M.SEARCH and r.t - t0 >= r.cfg.select_timeout_s - 0.5, (r.phase, r.mission.reason)


@pytest.mark.parametrize("battery, known_site", [(0.2, False), (0.1, True)])
def test_battery_low_without_site_or_critical_lands_in_place(battery, known_site):
    r = Scenario()
    r.publish_sites = known_site
    r.to_phase(M.SEARCH)
    r.run(3)
    r.vehicle.battery = battery
    out = r.tick()
    assert r.phase == M.FINAL and "land in place" in r.mission.reason, r.mission.reason
    assert r.of(M.Land, out)


# ---- operator --------------------------------------------------------------------------------


def test_operator_abort_climbs_then_holds():
    r = Scenario()
    _in_final_low(r, 5.0)
    r.send(M.OperatorCommand(r.t, "abort"))
    assert r.phase == M.ABORTED
    r.run_until(lambda r: r.phase == M.HOLD, 30, "hold after abort")
    assert r.mission._height() >= r.cfg.search_alt_m - r.cfg.alt_tolerance_m
    r.send(M.OperatorCommand(r.t, "resume"))
    assert r.phase == M.SEARCH


@pytest.mark.parametrize(
    "cmd, phase, vehicle_cmd",
    [("hold", M.HOLD, M.Hold), ("return", M.RETURN, M.ReturnToLaunch), ("land_now", M.FINAL, M.Land)],
)
def test_operator_commands_in_flight(cmd, phase, vehicle_cmd):
    r = Scenario()
    r.to_phase(M.APPROACH)
    out = r.send(M.OperatorCommand(r.t, cmd))
    assert r.phase == phase and r.of(vehicle_cmd, out), (r.phase, out)
    if cmd == "hold":
        r.run(3)
        r.send(M.OperatorCommand(r.t, "resume"))
        assert r.phase == M.APPROACH
    else:
        assert r.of(M.StopTrack, out), "leaving the approach ends the track"
        r.run_until(lambda r: r.phase in (M.LANDED, M.DISARMED), 300, "down")


def test_operator_abort_on_the_ground_and_unknown_command():
    r = Rig()
    r.send(M.OperatorCommand(0.0, "abort"))
    assert r.phase == M.ABORTED
    out = r.send(M.OperatorCommand(0.1, "self_destruct"))
    assert r.mission.rejected_inputs.get("OperatorCommand") == 1 and r.of(M.Notice, out)


# ---- phase timeouts --------------------------------------------------------------------------


def _setup_takeoff_stuck(r):
    r.vehicle.speed_m_s = 0.0
    r.alive("vision", "mapping")


def _setup_search(r):
    r.publish_candidates = False
    r.alive("vision", "mapping")


def _setup_approach(r):
    r.track_state = None
    r.to_phase(M.APPROACH)


def _setup_map(r):
    r.publish_sites = False
    r.to_phase(M.MAP)


def _setup_select(r):
    r.site_score = 0.5  # below min_site_score: mapped, but nothing usable
    r.to_phase(M.SELECT)


def _setup_final(r):
    r.to_phase(M.FINAL)
    r.mission._site = dataclasses.replace(r.mission._site, position=r.mission._site.position + [40.0, 0, 0])
    r.mission._site_origin = r.mission._site.position[:2].copy()  # as if chosen there
    r.extra_sites = [M.Site(r.site_lio() + [40.0, 0, 0], 10.0)]


def _setup_hold(r):
    r.to_phase(M.SEARCH)
    r.send(M.OperatorCommand(r.t, "hold"))


def _setup_aborted(r):
    r.to_phase(M.MAP)
    r.send(M.OperatorCommand(r.t, "abort"))


def _setup_return(r):
    r.to_phase(M.SEARCH)
    r.run(2)
    r.vehicle.speed_m_s = 0.0
    r.send(M.OperatorCommand(r.t, "return"))


def _setup_landed(r):
    r.vehicle.apply = lambda cmds, _orig=r.vehicle.apply: _orig([c for c in cmds if not isinstance(c, M.Disarm)])
    r.to_phase(M.LANDED, max_s=300)


@pytest.mark.parametrize(
    "setup, phase, field, expect",
    [
        (lambda r: None, M.PREFLIGHT, "preflight_timeout_s", M.FAILED),
        (_setup_takeoff_stuck, M.TAKEOFF, "takeoff_timeout_s", M.FAILED),
        (_setup_search, M.SEARCH, "search_timeout_s", M.RETURN),
        (_setup_approach, M.APPROACH, "approach_timeout_s", M.SEARCH),
        (_setup_map, M.MAP, "map_timeout_s", M.SEARCH),
        (_setup_select, M.SELECT, "select_timeout_s", M.SEARCH),
        (_setup_final, M.FINAL, "final_timeout_s", M.ABORTED),
        (_setup_hold, M.HOLD, "hold_timeout_s", M.RETURN),
        (_setup_aborted, M.ABORTED, "aborted_timeout_s", M.HOLD),
        (_setup_return, M.RETURN, "return_timeout_s", M.FINAL),
        (_setup_landed, M.LANDED, "landed_timeout_s", M.LANDED),
    ],
)
def test_every_phase_times_out(setup, phase, field, expect):
    cfg = M.MissionConfig(**FAST, **{field: 3.0}, min_site_score=1.0)
    r = Scenario(cfg)
    setup(r)
    if r.phase != phase:
        r.run_until(lambda r: r.phase == phase, 100, phase)
    since = r.t
    n_disarm = len(r.of(M.Disarm))
    r.run_until(lambda r: r.phase != phase or r.t - since > 3.5, 10, "timeout")
    if expect == phase:  # LANDED re-sends Disarm and stays
        assert len(r.of(M.Disarm)) > n_disarm, "LANDED timeout re-sends Disarm"
        return
    assert r.phase == expect, f"{phase} -> {r.phase}: {r.mission.reason}"
    assert "timeout" in r.mission.reason, r.mission.reason
    assert 3.0 - 1e-6 <= r.t - since <= 3.5


# ---- bad input -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "event",
    [
        M.Telemetry(1.0, np.array([np.nan, 0, 0]), np.zeros(3), 0.0, False, False, True, 0.9),
        M.Telemetry(1.0, np.zeros(2), np.zeros(3), 0.0, False, False, True, 0.9),
        M.Odometry(1.0, np.array([0, np.inf, 0]), 0.0),
        M.Odometry(1.0, np.zeros(3), 0.0, lock_offset=np.array([np.nan, 0.0]), lock_std_m=0.01),
        M.Odometry(1.0, np.zeros(3), 0.0, lock_offset=np.zeros(2), lock_std_m=None),
        M.Track(1.0, "TRACKING", np.array([np.nan, 1.0])),
        M.Track(1.0, "FLYING", None),
        M.Hazard(1.0, "ghost", np.zeros(3)),
        M.Tick(float("nan")),
        "not an event",
    ],
)
def test_bad_input_is_refused_and_counted(event):
    r = Scenario()
    r.to_phase(M.APPROACH)
    phase, n = r.phase, sum(r.mission.rejected_inputs.values())
    out = r.send(event)
    assert r.phase == phase
    assert sum(r.mission.rejected_inputs.values()) == n + 1, r.mission.rejected_inputs
    assert not [c for c in out if isinstance(c, M.VEHICLE_COMMANDS)]


def test_clock_never_goes_back():
    r = Rig()
    r.send(M.Tick(10.0))
    r.send(M.Tick(5.0))
    assert r.mission.now_s == 10.0


# ---- the ground station's link -----------------------------------------------------------------


def test_ground_station_gone_returns_home_after_the_timeout_when_configured():
    r = Scenario(M.MissionConfig(**FAST, gcs_lost_action="return", gcs_lost_timeout_s=5.0))
    r.alive("vision", "mapping", "gcs")
    r.to_phase(M.SEARCH)
    r.run(2.0)
    r.alive("gcs", alive=False)
    t_gone = r.t
    r.run(4.5)  # a short dropout is ridden through
    assert r.phase not in (M.RETURN, M.LANDED), f"returned after {r.t - t_gone:.1f} s: {r.mission.reason}"
    r.alive("gcs")  # back: the clock restarts
    r.run(1.0)
    r.alive("gcs", alive=False)
    t_gone = r.t
    r.run_until(lambda q: q.phase == M.RETURN, max_s=10, what="RETURN after the ground station left")
    assert 5.0 - 0.15 <= r.t - t_gone <= 5.0 + 0.25, f"RETURN {r.t - t_gone:.2f} s after the station left"
    assert "ground station gone" in r.mission.reason
    notices = [c.text for c in r.of(M.Notice)]
    assert any("ground station gone" in n for n in notices) and any("ground station back" in n for n in notices)


def test_ground_station_gone_in_final_lands_and_by_default_changes_nothing():
    r = Scenario(M.MissionConfig(**FAST, gcs_lost_action="return", gcs_lost_timeout_s=2.0))
    r.alive("vision", "mapping", "gcs")
    r.to_phase(M.FINAL)
    r.alive("gcs", alive=False)
    r.run_until(lambda q: q.phase == M.LANDED, max_s=120, what="landing with the ground station gone")
    assert M.RETURN not in [c.new for c in r.phase_changes()]
    # no station ever seen (the flight service reports the count, so "none" can come first):
    # nothing was lost, and "return" still waits for one before takeoff
    r = Rig(M.MissionConfig(gcs_lost_action="return"))
    r.alive("vision", "mapping")
    r.alive("gcs", alive=False)
    r.run(1.0)
    assert r.phase == M.PREFLIGHT and r.mission._gcs_gone_since is None
    assert not any("ground station" in c.text for c in r.of(M.Notice))
    # the default: a flight with a ground station that goes away carries on to its landing
    r = Scenario(M.MissionConfig(**FAST))
    r.alive("vision", "mapping", "gcs")
    r.to_phase(M.SEARCH)
    r.alive("gcs", alive=False)
    r.run_until(lambda q: q.phase == M.LANDED, max_s=200, what="landing, ground station gone")
    assert M.RETURN not in [c.new for c in r.phase_changes()]


# ---- the ground lock (vision/ground_lock) ------------------------------------------------------

# on (it is off by default), with room for these tests' walks (the default refuses over 0.3 m)
LOCK = dict(ground_lock_max_height_m=10.0, ground_lock_max_correction_m=1.0)


class WalkingEstimate(Scenario):
    """The autopilot's estimate (and the LIO frame held to it) walks `walk_m_s` east against the
    world from FINAL on, as GNSS does; `lock=True` plays vision's ground lock from the truth:
    once asked, each tick the camera's motion since the anchor over its height (the camera at
    the vehicle, level ground at z = 0)."""

    def __init__(self, cfg, walk_m_s: float = 0.02, lock: bool = True, **kw) -> None:
        super().__init__(cfg, **kw)
        self.walk_m_s, self.lock = walk_m_s, lock
        self.t_walk: float | None = None
        self.lock_id: int | None = None
        self.anchor: tuple[int, float, np.ndarray, float] | None = None  # seq, t, xy, h
        self.lock_state = "LOCKED"
        self.scale_factor = 1.0
        self.anchor_bias = np.zeros(2)  # the anchor frame's nadir point off by this (its attitude error)
        self.periodic.insert(0, WalkingEstimate._lock)

    def walk(self) -> np.ndarray:
        return np.zeros(3) if self.t_walk is None else np.array([self.walk_m_s * (self.t - self.t_walk), 0, 0])

    def telemetry(self) -> M.Telemetry:
        if self.t_walk is None and self.phase == M.FINAL:
            self.t_walk = self.t
        tel = super().telemetry()
        return dataclasses.replace(tel, position_map=tel.position_map + self.walk())

    def send(self, ev) -> list:
        # the autopilot flies position setpoints on its estimate: in the world, less its walk
        cmds = self.mission.handle(ev)
        self.vehicle.apply([dataclasses.replace(c, p_map=c.p_map - self.walk()) if isinstance(c, M.PositionSetpoint)
                            else c for c in cmds])
        self.log.extend((self.t, c) for c in cmds)
        return cmds

    def _lock(self):
        starts = self.of(M.StartGroundLock)
        stops = self.of(M.StopGroundLock)
        if not self.lock or not starts or (stops and stops[-1].request_id == starts[-1].request_id):
            return None
        rid = starts[-1].request_id
        p = self.vehicle.pos
        h = float(p[2] - self.vehicle.ground_z)
        if rid != self.lock_id or self.anchor is None:
            self.lock_id = rid
            self.anchor = (1, self.t, p[:2].copy(), h)
        seq, t_a, xy_a, h_a = self.anchor
        if self.lock_state != "LOCKED":
            return M.GroundLock(self.t, rid, "LOST", seq, None, None, captured_s=self.t, anchor_captured_s=t_a)
        bias = self.anchor_bias if self.t > t_a else 0.0  # the anchor frame is its own zero
        return M.GroundLock(self.t, rid, "LOCKED", seq, (p[:2] - xy_a + bias) / h, h_a / h * self.scale_factor,
                            captured_s=self.t, anchor_captured_s=t_a)

    def reanchor(self) -> None:
        seq = self.anchor[0] + 1
        p = self.vehicle.pos
        self.anchor = (seq, self.t, p[:2].copy(), float(p[2] - self.vehicle.ground_z))


def _land(r: Scenario) -> float:
    r.to_phase(M.FINAL)
    r.run_until(lambda r: r.phase in (M.LANDED, M.DISARMED), max_s=200, what="touchdown")
    return float(np.linalg.norm(r.vehicle.pos[:2] - r.target))


@pytest.mark.parametrize("lock", [True, False])
def test_the_ground_lock_takes_the_estimates_walk_out_of_the_touchdown(lock):
    # the estimate walks 2 cm/s east through FINAL: without the lock the vehicle lands that far
    # west of the site (it flies on the estimate); with it, on the site
    r = WalkingEstimate(M.MissionConfig(**FAST, **LOCK), walk_m_s=0.02, lock=lock, odom_offset=(3.0, -2.0, 0.0))
    off = _land(r)
    walked = float(np.linalg.norm(r.walk()))
    assert walked > 0.2, f"the estimate walked only {walked:.2f} m"
    starts = r.of(M.StartGroundLock)
    assert len(starts) == 1 and r.of(M.StopGroundLock)[-1].request_id == starts[0].request_id, "started once, stopped on landing"
    if lock:
        assert off < 0.03, f"touched down {off:.3f} m off the site with the lock (the estimate walked {walked:.2f} m)"
        assert r.mission.lock_counts.get("used", 0) > 50
    else:
        assert off > 0.6 * walked, f"{off:.3f} m off without the lock's messages: the walk should show"


def test_the_ground_lock_starts_over_the_site_below_its_height_and_can_be_turned_off():
    cfg = M.MissionConfig(**FAST, **{**LOCK, "ground_lock_max_height_m": 5.0})
    r = WalkingEstimate(cfg, walk_m_s=0.0)
    r.to_phase(M.FINAL)
    r.run_until(lambda r: bool(r.of(M.StartGroundLock)), max_s=200, what="lock start")
    h = r.vehicle.pos[2] - r.vehicle.ground_z
    assert h <= 5.0 + 0.2 and np.linalg.norm(r.vehicle.pos[:2] - r.target) <= cfg.final_transit_min_dist_m + 0.2
    r = WalkingEstimate(M.MissionConfig(**FAST))
    _land(r)
    assert not r.of(M.StartGroundLock), "off by default (ground_lock_max_height_m = 0)"


def test_a_lock_correction_too_large_is_refused_and_the_estimate_flown():
    r = WalkingEstimate(M.MissionConfig(**FAST, **{**LOCK, "ground_lock_max_correction_m": 0.3}), walk_m_s=0.0)
    r.to_phase(M.FINAL)
    r.run_until(lambda r: r.mission.lock_counts.get("used", 0) >= 5, max_s=200, what="lock in use")
    out = []
    for _ in range(20):  # vision's measure creeps away 3 cm a frame (each step a plausible one)
        r.anchor = (1, r.anchor[1], r.anchor[2] + [0.03, 0.0], r.anchor[3])
        out = r.tick()
        if r.mission.lock_counts.get("correction_too_large"):
            break
    assert r.mission.lock_counts.get("correction_too_large") == 1
    assert r.of(M.StopGroundLock, out) and np.allclose(r.mission._lock_corr, 0)
    notes = [c.text for c in r.of(M.Notice, out)]
    assert any("ground lock" in t for t in notes), notes
    r.run(2.0)
    assert len(r.of(M.StartGroundLock)) == 1, "not asked again in this FINAL"
    assert r.phase in (M.FINAL, M.LANDED, M.DISARMED)


def test_lock_frames_lost_or_of_the_wrong_height_hold_the_correction_and_a_new_chain_carries_it():
    r = WalkingEstimate(M.MissionConfig(**FAST, **LOCK), walk_m_s=0.05)
    r.to_phase(M.FINAL)
    r.run_until(lambda r: r.mission.lock_counts.get("used", 0) >= 40, max_s=200, what="lock in use")
    corr = r.mission._lock_corr.copy()
    assert np.linalg.norm(corr) > 0.05, "the walk is being corrected"
    walk_blind = r.walk().copy()
    r.lock_state = "LOST"
    r.run(1.0)
    assert r.mission.lock_counts["lost"] >= 9 and np.allclose(r.mission._lock_corr, corr)
    r.lock_state, r.scale_factor = "LOCKED", 2.0  # a scale that says the vehicle is at half its height
    used = r.mission.lock_counts["used"]
    r.run(0.5)
    assert r.mission.lock_counts["height_mismatch"] >= 4 and r.mission.lock_counts["used"] == used
    r.scale_factor = 1.0
    r.reanchor()  # vision's chain broke and a new one starts here
    # the walk while no frame was used, and in each chain's first ground_lock_settle_s (its zero)
    unseen = float(np.linalg.norm(r.walk() - walk_blind)) + 2 * r.walk_m_s * r.cfg.ground_lock_settle_s
    r.run(0.5)
    assert r.mission._lock_anchor_seq == 2
    # the new chain starts from the held correction (and follows the 2.5 cm walked since)
    assert np.allclose(r.mission._lock_corr, corr, atol=0.04), (r.mission._lock_corr, corr)
    r.run_until(lambda r: r.phase in (M.LANDED, M.DISARMED), max_s=200, what="touchdown")
    off = float(np.linalg.norm(r.vehicle.pos[:2] - r.target))
    walked = float(np.linalg.norm(r.walk()))
    assert off < unseen + 0.02 and off < 0.3 * walked, \
        f"touched down {off:.3f} m off: the walk unseen was {unseen:.3f} m of {walked:.2f} m"


@pytest.mark.parametrize("settle_s", [1.0, 0.0])
def test_a_chains_zero_is_the_mean_of_its_first_frames(settle_s):
    # the anchor frame's attitude was 0.3 deg off at 8 m: every offset of its chain is 4 cm off
    # (under the per-frame step limit); the first second's mean takes that out (settle 0: the
    # anchor alone, the error stays)
    r = WalkingEstimate(M.MissionConfig(**FAST, **LOCK, ground_lock_settle_s=settle_s), walk_m_s=0.0)
    r.anchor_bias = np.array([0.04, 0.0])
    off = _land(r)
    if settle_s:
        assert off < 0.01 and r.mission.lock_counts["settling"] >= 9, off
    else:
        assert off == pytest.approx(0.04, abs=0.01)


def test_a_lock_frame_that_jumps_is_not_used_and_a_chain_that_stays_off_is_restarted():
    r = WalkingEstimate(M.MissionConfig(**FAST, **LOCK), walk_m_s=0.0)
    r.to_phase(M.FINAL)
    r.run_until(lambda r: r.mission.lock_counts.get("used", 0) >= 20, max_s=200, what="lock in use")
    corr = r.mission._lock_corr.copy()
    xy_a = r.anchor[2].copy()
    r.anchor = (1, r.anchor[1], xy_a + [0.15, 0.0], r.anchor[3])  # one misregistered frame: 15 cm
    r.tick()
    assert r.mission.lock_counts["jump"] == 1 and np.allclose(r.mission._lock_corr, corr)
    r.anchor = (1, r.anchor[1], xy_a, r.anchor[3])  # the next frames are fine again
    r.run(0.3)
    assert r.mission.lock_counts["jump"] == 1 and r.mission.lock_counts["used"] > 20
    r.anchor = (1, r.anchor[1], xy_a + [0.15, 0.0], r.anchor[3])  # a bad keyframe: off from now on
    r.run(0.6)
    assert r.mission.lock_counts.get("restart") == 1 and len(r.of(M.StartGroundLock)) == 2
    assert np.allclose(r.mission._lock_corr, corr, atol=0.01), "the new chain carries the correction held"
    off = _land(r) if r.phase == M.FINAL else float(np.linalg.norm(r.vehicle.pos[:2] - r.target))
    assert off < 0.03, off


class LidarWalk(WalkingEstimate):
    """The estimate walks as in WalkingEstimate, and so does the LIO frame held to it (its
    odometry is the estimate's position plus the frames' offset); mapping's LiDAR lock reports
    the walk since FINAL began (``lock_offset`` = minus the walk, plus ``lock_error``) with
    ``lock_std`` from FINAL's start on. No ground lock."""

    def __init__(self, cfg, walk_m_s: float = 0.02, lock_std: float = 0.01, **kw) -> None:
        super().__init__(cfg, walk_m_s=walk_m_s, lock=False, **kw)
        self.lock_std = lock_std
        self.lock_error = np.zeros(2)

    def odometry(self) -> M.Odometry:
        pos = self.vehicle.pos + self.odom_offset + self.walk()
        if self.phase != M.FINAL or self.t_walk is None:
            return M.Odometry(self.t, pos, self.vehicle.yaw)
        return self.in_final(M.Odometry(self.t, pos, self.vehicle.yaw, lock_offset=-self.walk()[:2] + self.lock_error,
                                        lock_std_m=self.lock_std), self.t - self.t_walk)

    def in_final(self, o: M.Odometry, dt: float) -> M.Odometry:
        """A FINAL odometry with its lock, ``dt`` s into the walk: the tests' own cases change it."""
        return o


@pytest.mark.parametrize("on", [True, False])
def test_the_lidar_lock_takes_the_walk_out_of_the_touchdown(on):
    # the estimate and the LIO frame walk 2 cm/s east through FINAL: flying on them lands that
    # far west of the site; with mapping's lock taken, on the site
    r = LidarWalk(M.MissionConfig(**FAST, lidar_lock=on), odom_offset=(3.0, -2.0, 0.0))
    off = _land(r)
    walked = float(np.linalg.norm(r.walk()))
    assert walked > 0.2, f"the estimate walked only {walked:.2f} m"
    if on:
        assert off < 0.03, f"touched down {off:.3f} m off the site with the lock (the estimate walked {walked:.2f} m)"
        assert r.mission.lidar_lock_counts.get("used", 0) > 50
    else:
        assert off > 0.6 * walked, f"{off:.3f} m off without the lock: the walk should show"
        assert not r.mission.lidar_lock_counts
        assert M.MissionConfig().lidar_lock, "on by default (BENCHMARKS.md, session 21)"


def test_an_unsure_lidar_lock_is_held_not_taken_and_a_large_one_refused():
    r = LidarWalk(M.MissionConfig(**FAST, lidar_lock=True), walk_m_s=0.0)
    r.to_phase(M.FINAL)
    r.lock_error = np.array([0.0, 0.04])
    r.run_until(lambda r: r.mission.lidar_lock_counts.get("used", 0) >= 5, max_s=200, what="lock in use")
    held = r.mission._lidar.corr.copy()
    assert np.allclose(held, [0.0, 0.04])
    r.run(0.5)
    assert np.allclose(r.mission.state().lock_correction_m, held), "reported as the correction in use"
    r.lock_std, r.lock_error = 0.2, np.array([0.0, 0.25])  # over open ground: the lock only predicts
    r.run(1.0)
    assert r.mission.lidar_lock_counts.get("unsure", 0) >= 9 and np.allclose(r.mission._lidar.corr, held)
    r.lock_std = 0.01
    out = []
    for _ in range(10):  # the offset creeps past the site's margin
        r.lock_error = r.lock_error + [0.0, 0.02]
        out += r.tick()
    assert r.mission.lidar_lock_counts.get("correction_too_large") == 1 and r.mission._lidar.corr is None
    assert any("LiDAR lock" in c.text for c in r.of(M.Notice, out))
    n_used = r.mission.lidar_lock_counts["used"]
    r.lock_error = np.zeros(2)
    r.run(1.0)
    assert r.mission.lidar_lock_counts["used"] == n_used, "refused for the rest of this FINAL"
    assert r.phase in (M.FINAL, M.LANDED, M.DISARMED)


def test_a_lidar_lock_no_longer_measured_is_held_against_the_autopilot_not_the_lio_frame():
    # the lock is measured for FINAL's first 3 s (the walk, 6 cm, is taken out), then not any more
    # (the vehicle crossed to a site out of the reference's view) while the walk stops and the
    # LIO frame moves 0.3 m off the autopilot's (its own error while crossing): the correction
    # held is the walk against the autopilot's estimate, so the LIO's move does not land with it
    class Unmeasured(LidarWalk):
        T = 3.0

        def walk(self):
            w = super().walk()
            return np.minimum(w, self.walk_m_s * self.T)

        def in_final(self, o, dt):
            if dt < self.T:
                return o
            return dataclasses.replace(o, position_map=o.position_map + [0.0, 0.3, 0.0], lock_offset=None, lock_std_m=None)

    r = Unmeasured(M.MissionConfig(**FAST, lidar_lock=True), odom_offset=(3.0, -2.0, 0.0))
    off = _land(r)
    walked = float(np.linalg.norm(r.walk()))
    assert walked == pytest.approx(0.06, abs=1e-9)
    assert off < 0.02, f"touched down {off:.3f} m off: the held correction should take the {walked:.2f} m walk out"
    assert r.mission.lidar_lock_counts.get("used", 0) >= 20 and not r.mission.lidar_lock_counts.get("correction_too_large")


def test_a_later_lidar_lock_chain_carries_the_correction_held_onto_its_own_zero():
    # chain 0 measures FINAL's first 3 s; then 2 s unmeasured (crossing: the LIO frame 0.2 m off
    # the autopilot's); then mapping anchors chain 1 out there, whose offsets are the walk since
    # its reference plus a constant of that reference's own (-0.1 m in y). Flight carries what it
    # held onto the mean of chain 1's first 8 sweeps: the touchdown is off by the walk it did not
    # see (2 cm/s over the 2 s gap and some of the settling: 5 cm, and the 0.5 s smoothing's lag
    # on this steady walk, 1 cm when carried and 1 cm at the end: 7 cm), not the constant
    class Chained(LidarWalk):
        def in_final(self, o, dt):
            if dt < 3.0:
                return o
            if dt < 5.0:
                return dataclasses.replace(o, position_map=o.position_map + [0.0, 0.2, 0.0], lock_offset=None,
                                           lock_std_m=None)
            return dataclasses.replace(o, lock_offset=-(self.walk()[:2] - [self.walk_m_s * 5.0, 0.0]) + [0.0, -0.1],
                                       lock_chain=1)

    r = Chained(M.MissionConfig(**FAST, lidar_lock=True), odom_offset=(3.0, -2.0, 0.0))
    r.to_phase(M.FINAL)
    r.run_until(lambda r: r.t_walk is not None and r.t - r.t_walk > 5.5, max_s=200, what="chain 1 settling")
    assert r.mission.lidar_lock_counts.get("settling", 0) >= 4
    r.run_until(lambda r: r.phase in (M.LANDED, M.DISARMED), max_s=200, what="touchdown")
    off = r.vehicle.pos[:2] - r.target
    walked = float(np.linalg.norm(r.walk()))
    assert walked > 0.2, walked
    assert abs(off[1]) < 0.01 and off[0] == pytest.approx(-0.07, abs=0.01), (off, walked)
    assert r.mission.lidar_lock_counts.get("settling", 0) == 2 * 7, r.mission.lidar_lock_counts


@pytest.mark.parametrize("spread_m", [0.04, math.inf])
def test_a_new_lidar_lock_chain_takes_its_zero_once_its_offsets_settle(spread_m):
    # chain 1's first offsets are a transient (evaluation, no_safe_site 113: -0.20 -> -0.10 m over
    # its first 8 sweeps, 0.00 after 4 more), then the walk since it, 1 mm per sweep. Its zero is
    # taken from 8 offsets in a row within 4 cm of each other: the correction carried from chain
    # 0 goes on with the walk. From the first 8 whatever they are (spread inf) the transient is
    # held as if the vehicle had walked 0.15 m. The spread is judged on mapping's offsets: what
    # flight takes (raw) has the autopilot's 2 cm white noise in it
    rng = np.random.default_rng(2)
    f = M.LidarLockFollower(8, 0.0, spread_m)
    carried = np.array([0.05, -0.03])
    for _ in range(7):
        assert f.propose(carried, 0) is None
    c = f.propose(carried, 0)  # the 8th
    np.testing.assert_allclose(c, carried)
    f.accept(c, 0.0)
    transient = [np.array([-0.20 + 0.1 * k / 7, 0.09 - 0.045 * k / 7]) for k in range(8)]
    transient += [np.array([-0.1 + 0.025 * k, 0.045 - 0.011 * k]) for k in range(1, 5)]
    walk = [np.array([0.001 * k, -0.001 * k]) for k in range(30)]
    got = []
    for t, off in enumerate(transient + walk):
        c = f.propose(off + rng.normal(0.0, 0.02, 2), 1, off)
        if c is not None:
            f.accept(c, 0.1 * t)
            got.append(c)
    end = carried + walk[-1] - walk[0]
    err = float(np.linalg.norm(np.mean(got[-5:], axis=0) - end))  # the noise of the last ones averaged
    if math.isfinite(spread_m):
        assert 20 <= len(got) <= 30 and err < 0.025, (len(got), f.corr, end)  # not before the transient ends
    else:
        assert len(got) == 12 + 30 - 7 and err > 0.1, (len(got), f.corr, end)
    # offsets that never settle are never taken; without mapping's offsets the spread is the raw one's
    g = M.LidarLockFollower(8, 0.0, 0.04)
    assert all(g.propose(np.zeros(2), 0, np.array([0.06 * (k % 2), 0.0])) is None for k in range(40))
    assert all(g.propose(np.array([0.06 * (k % 2), 0.0]), 1) is None for k in range(40))


def test_a_lidar_lock_of_a_few_sweeps_is_not_taken():
    # mapping measured 3 sweeps as FINAL began (then the vehicle crossed out of reach): under
    # lidar_lock_settle_sweeps, so nothing is taken (one sweep's offset has a sample of the
    # estimate's 2 cm white noise in it, and it would be held to the ground)
    class Few(LidarWalk):
        def in_final(self, o, dt):
            if dt < 0.3:
                return o
            return dataclasses.replace(o, lock_offset=None, lock_std_m=None)

    r = Few(M.MissionConfig(**FAST, lidar_lock=True), walk_m_s=0.01)
    off = _land(r)
    assert r.mission.lidar_lock_counts == {"settling": 3}, r.mission.lidar_lock_counts
    walked = float(np.linalg.norm(r.walk()))  # to now: it goes on after the touchdown
    assert 0.6 * walked < off <= walked, f"{off:.3f} m off: flown as without the lock, the walk ({walked:.3f} m) should show"


@pytest.mark.parametrize("smooth_s", [0.5, 0.0])
def test_the_lidar_lock_correction_is_smoothed_against_the_estimates_white_noise(smooth_s):
    # the autopilot's estimate jumps 2 cm at random each tick (GNSS white noise) and the LIO,
    # smooth, does not: the lock against the LIO frame carries that noise into the correction
    # (against the estimate); smoothed over 0.5 s it moves by a few millimetres only (the offset
    # held at FINAL's start has a sample of that noise in it too: the correction cancels it)
    class Noisy(LidarWalk):
        def telemetry(self):
            tel = super().telemetry()
            self.white = self.rng.normal(0.0, 0.02, 3) * [1, 1, 0]
            return dataclasses.replace(tel, position_map=tel.position_map + self.white)

    r = Noisy(M.MissionConfig(**FAST, lidar_lock=True, lidar_lock_smooth_s=smooth_s), walk_m_s=0.0)
    r.rng, r.white = np.random.default_rng(5), np.zeros(3)
    r.to_phase(M.FINAL)
    r.run_until(lambda r: r.mission.lidar_lock_counts.get("used", 0) >= 5, max_s=200, what="lock in use")
    corr = []
    for _ in range(40):
        r.tick()
        corr.append(r.mission._lidar.corr.copy())
    jitter = float(np.sqrt(np.sum(np.var(corr, axis=0))))
    if smooth_s:
        assert jitter < 0.01, jitter
    else:
        assert jitter > 0.02, jitter


def test_a_lidar_lock_that_follows_the_lio_frame_moving_is_not_refused():
    # the LIO frame moves 0.35 m off the autopilot's in FINAL (its x and y held loosely) and the
    # lock, measured on the LIO's sweeps, says so: what FINAL's position moves by is the walk
    # (zero here), not the lock's 0.35 m, so it is taken and the touchdown is on the site
    class Shifted(LidarWalk):
        def in_final(self, o, dt):
            s = min(0.35, 0.05 * dt)
            return dataclasses.replace(o, position_map=o.position_map + [s, 0.0, 0.0],
                                       lock_offset=o.lock_offset - [s, 0.0])

    r = Shifted(M.MissionConfig(**FAST, lidar_lock=True), walk_m_s=0.0, odom_offset=(3.0, -2.0, 0.0))
    off = _land(r)
    assert not r.mission.lidar_lock_counts.get("correction_too_large"), r.mission.lidar_lock_counts
    assert r.mission.lidar_lock_counts.get("used", 0) > 50 and off < 0.03, (off, r.mission.lidar_lock_counts)
