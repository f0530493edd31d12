"""One closed-loop landing trial on this machine, as the real system runs.

An in-process Zenoh router, then the simulator, vision, mapping and flight as their own
processes (the same `lars` commands systemd runs), configured through files in the trial's
output folder. The trial watches the bus (never steering it), and ends when the vehicle is
disarmed on the ground, the mission gives up, or the time limit passes. Its result compares the
touchdown (simulator truth) with the site the mission chose and with the ground truth.

Used by `make demo` (tools/demo.py) and by the 30-trial evaluation (tools/eval_landing.py).
"""

from __future__ import annotations

import functools
import json
import logging
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from services.runtime import LivelinessWatcher, ZenohSettings, open_session
from services.runtime.config import dump_toml
from shared_schema import Keys, decode_as
from shared_schema import messages as msg
from shared_schema.keys import (
    FLIGHT_STATE,
    FLIGHT_TELEMETRY,
    MAPPING_MAP,
    MAPPING_ODOMETRY,
    MAPPING_SITES,
    SIM_TOUCHDOWN,
    SIM_TRUTH,
    SIM_WALKER,
    VISION_CANDIDATES,
    VISION_TRACK,
)
from shared_schema.rotation import quat_xyzw_to_rot

log = logging.getLogger(__name__)

SERVICES = ("sim", "vision", "mapping", "flight")


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class TrialOptions:
    scenario: str = "default"
    seed: int | None = None
    vehicle_id: str = "uav1"
    timeout_s: float = 420.0
    wind_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_std_mps: float = 0.0
    mission: dict[str, Any] = field(default_factory=dict)  # overrides of the demo mission
    vision: dict[str, Any] = field(default_factory=dict)  # overrides of the vision config tables
    mapping: dict[str, Any] = field(default_factory=dict)
    sim: dict[str, Any] = field(default_factory=dict)  # other SimConfig keys (render, camera_jpeg)
    print_phases: bool = True
    # called about every 0.2 s while the trial runs: (seconds since start, the processes by
    # service name, the last health message per service); tools.soak samples with it
    on_poll: Callable[[float, dict[str, subprocess.Popen], dict[str, msg.Health]], None] | None = None
    # a person walks into the site: the first time the vehicle is this high (m) above the site
    # in FINAL, the simulator is told to send someone walking straight through the site's true
    # position (from `intruder_lead_m` before it to `intruder_exit_m` past it, once, at
    # `intruder_speed_mps`; then the person stands there)
    intruder_at_height_m: float | None = None
    intruder_lead_m: float = 4.0
    intruder_exit_m: float = 10.0
    intruder_speed_mps: float = 1.3
    # key expressions under uav/<vehicle_id>/ to record to <out>/flight.mcap (tools.record), e.g.
    # ["sensors/**", "flight/**", "mapping/landing_sites"]; empty: no recording
    record: list[str] = field(default_factory=list)


# A mission for the simulator's worlds: search from 30 m (the camera then sees ~41 x 24 m),
# map from 10 m, where the 32-beam LiDAR gives a dense patch under the vehicle.
DEMO_MISSION: dict[str, Any] = {
    "takeoff_alt_m": 5.0, "search_alt_m": 30.0, "map_alt_m": 10.0, "map_min_alt_m": 8.0,
    "camera_hfov_deg": 69.0, "search_extent_m": 70.0, "search_leg_m": 25.0,
    # the site moves as the map refines: match within the footprint scale, abort after 3 misses
    "site_match_radius_m": 1.5, "site_miss_limit": 3,
}


@dataclass
class TrialResult:
    scenario: str
    seed: int | None
    outcome: str  # landed (on a chosen site) | returned (landed home after RETURN) | no_touchdown | timeout | failed
    final_phase: str | None
    phases: list[tuple[float, str, str]]  # (t since start s, phase, reason)
    phase_durations_s: dict[str, float]
    chosen_site_map: list[float] | None  # mission frame (LIO map)
    chosen_site_world: list[float] | None
    touchdown_world: list[float] | None
    touchdown_vertical_speed_mps: float | None
    touchdown_tilt_deg: float | None
    touchdown_safe: bool | None
    touchdown_reason: str | None
    # touchdown to the ground the map chose (through the LIO's pose, attitude too, while it was chosen)
    dist_to_chosen_m: float | None
    dist_to_chosen_nominal_m: float | None  # same with the LIO frame taken as the start pose (adds LIO drift)
    # same through the LIO's position offset alone (sessions up to 20): blind to its tilt
    dist_to_chosen_position_only_m: float | None
    lio_offset_at_select_m: list[float] | None  # truth minus LIO position while the site was chosen
    lio_offset_at_touchdown_m: list[float] | None  # same over the 3 s before touchdown (its change: LIO drift in FINAL)
    # the autopilot's position error (estimate - truth, world axes) at touchdown less the same
    # while the site was chosen: the simulated GNSS random walk over the landing, which moves the
    # touchdown by as much (no sensor here fixes x/y over a featureless pad); and the distance to
    # the chosen site with that walk taken out: the system's own error
    gnss_drift_m: list[float] | None
    dist_to_chosen_less_gnss_drift_m: float | None
    dist_to_area_centre_m: float | None
    area_centre_world: list[float] | None
    # the lock correction flown at the end of FINAL (the LiDAR lock's, else the ground lock's; map x/y), and the
    # distance to the chosen site the touchdown would have had without it: the touchdown moved
    # back by it, the same control error assumed (a counterfactual, paired in the same landing)
    lock_correction_m: list[float] | None
    dist_to_chosen_without_lock_m: float | None
    # the person sent into the site (intruder_at_height_m): when (s since start), along which
    # path (world), when it came within `INTRUSION_RADIUS_M` of the site, and the first abort
    # after it was sent (s, reason); None without an intruder
    intrusion: dict[str, Any] | None
    any_safe_site_exists: bool
    aborts: int
    duration_s: float
    drops: dict[str, dict[str, int]]
    rates_hz: dict[str, dict[str, float]]  # per service, from its last health message
    out_dir: str
    ground_lock: dict[str, dict[str, int]] = field(default_factory=dict)  # its and the LiDAR lock's counters (vision, flight)

    def summary(self) -> str:
        if self.outcome != "landed" or self.dist_to_chosen_m is None:
            return f"{self.scenario} seed {self.seed}: {self.outcome} in phase {self.final_phase} after {self.duration_s:.0f} s"
        return (f"{self.scenario} seed {self.seed}: landed {'SAFE' if self.touchdown_safe else 'UNSAFE'} "
                f"({self.touchdown_reason}); {self.dist_to_chosen_m:.3f} m from the chosen site, "
                f"{self.dist_to_area_centre_m:.2f} m from the safe area's centre; {self.duration_s:.0f} s")


class _Watch:
    """Everything the trial records from the bus (callbacks only append)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.states: list[tuple[float, msg.FlightState]] = []
        self.truth: list[np.ndarray] = []
        self.truth_q: list[np.ndarray] = []  # (x, y, z, w) body -> world
        self.truth_stamps: list[int] = []
        self.odometry: list[tuple[int, np.ndarray]] = []  # (stamp_ns, LIO position)
        self.telemetry: list[tuple[int, np.ndarray]] = []  # (stamp_ns, autopilot position, map frame)
        self.odometry_q: list[np.ndarray] = []  # their attitudes (x, y, z, w), one per row of each
        self.telemetry_q: list[np.ndarray] = []
        self.odometry_lock: list[tuple[float, float, int]] = []  # (lock offset x, y, chain), NaN and -1 where none
        self.touchdowns: list[msg.SimTouchdown] = []
        self.sites: msg.LandingSites | None = None
        self.snapshot: msg.MapSnapshot | None = None
        self.candidates = 0
        self.tracks = 0

    def add_truth(self, m: msg.SimTruth) -> None:
        self.truth.append(np.asarray(m.position_m, float))
        self.truth_q.append(np.asarray(m.quat_xyzw, float))
        self.truth_stamps.append(int(m.stamp_ns))

    def add_odometry(self, m: msg.Odometry) -> None:
        self.odometry_q.append(np.asarray(m.quat_xyzw, float))
        off = getattr(m, "lock_offset_m", None)  # the LiDAR lock's, on the sweeps that measured it
        self.odometry_lock.append((np.nan, np.nan, -1) if off is None else (float(off[0]), float(off[1]), int(m.lock_chain or 0)))
        self.odometry.append((m.stamp_ns, np.asarray(m.position_m, float)))

    def add_telemetry(self, m: msg.Telemetry) -> None:
        self.telemetry_q.append(np.asarray(m.quat_xyzw, float))
        self.telemetry.append((m.stamp_ns, np.asarray(m.position_m, float)))

    def lio_to_world_offset(self, t0_ns: int, t1_ns: int) -> np.ndarray | None:
        """Median (truth - LIO) position over the odometry stamped in [t0_ns, t1_ns]: where the
        LIO map frame sat in the world then (its rotation is held to the autopilot's)."""
        return self.truth_offset(self.odometry, t0_ns, t1_ns)

    def site_in_world(self, site_map: np.ndarray, t0_ns: int, t1_ns: int) -> np.ndarray | None:
        """Where the ground that the map put at ``site_map`` truly is: through the LIO's pose
        error at each odometry stamped in [t0_ns, t1_ns] (truth pose times the inverse of the LIO
        pose, so an attitude error moves it by its lever arm: a LIO tilted 0.7 deg puts ground
        seen from 10 m 12 cm off, where the position's offset alone does not), the median."""
        if not self.truth_stamps or not self.odometry_q:
            return None
        ts, tp, tq = np.asarray(self.truth_stamps), np.asarray(self.truth), np.asarray(self.truth_q)
        out = []
        for (st, p), q in zip(list(self.odometry), list(self.odometry_q), strict=False):
            j = _nearest(ts, st) if t0_ns <= st <= t1_ns else None
            if j is not None:
                R = quat_xyzw_to_rot(tq[j]) @ quat_xyzw_to_rot(q).T  # truth times the LIO's inverse
                out.append(tp[j] + R @ (np.asarray(site_map, float) - p))
        return np.median(np.asarray(out), axis=0) if out else None

    def truth_offset(self, series, t0_ns: int, t1_ns: int) -> np.ndarray | None:
        """Median (truth - p) over the (stamp_ns, p) of `series` stamped in [t0_ns, t1_ns]."""
        if not self.truth_stamps:
            return None
        ts = np.asarray(self.truth_stamps)
        tp = np.asarray(self.truth)
        d = []
        for st, p in list(series):
            j = _nearest(ts, st) if t0_ns <= st <= t1_ns else None
            if j is not None:
                d.append(tp[j] - p)
        return np.median(np.asarray(d), axis=0) if d else None


def _nearest(stamps: np.ndarray, st: int, within_ns: int = 100_000_000) -> int | None:
    """Index of the stamp nearest ``st`` in the sorted ``stamps``, None when none is within ``within_ns``."""
    if stamps.size == 0:
        return None
    i = int(np.clip(np.searchsorted(stamps, st), 1, max(len(stamps) - 1, 1)))  # the one after, or the last
    j = i if i < len(stamps) and abs(stamps[i] - st) < abs(stamps[i - 1] - st) else i - 1
    return j if abs(int(stamps[j]) - st) <= within_ns else None


INTRUSION_RADIUS_M = 2.0  # the intruder "entered the site" within this of its centre (the mission's clear radius)


class _Intruder:
    """Sends one person walking through the site being landed on (TrialOptions.intruder_*)."""

    def __init__(self, opts: TrialOptions, publisher) -> None:
        self.opts, self.pub = opts, publisher
        self.sent: dict[str, Any] | None = None

    def poll(self, w: _Watch, t_now: float, ground_z: float) -> None:
        if self.sent is not None or not w.states or not w.truth or not w.odometry:
            return
        st = w.states[-1][1]
        if st.phase != "FINAL" or st.target_m is None:
            return
        last = w.odometry[-1][0]
        off = w.lio_to_world_offset(last - 3_000_000_000, last)
        if off is None:
            return
        site = np.asarray(st.target_m, float) + off  # where the site truly is
        veh = w.truth[-1]
        if np.hypot(*(veh[:2] - site[:2])) > 3.0 or veh[2] - ground_z > self.opts.intruder_at_height_m:
            return
        # walk across the site at right angles to the line from the start to the site
        u = site[:2] / max(np.linalg.norm(site[:2]), 1e-6)
        d = np.array([-u[1], u[0]])
        lead = self.opts.intruder_lead_m
        path = np.stack([site[:2] - lead * d, site[:2] + self.opts.intruder_exit_m * d])
        self.pub.put(msg.SimWalker(time.time_ns(), path, self.opts.intruder_speed_mps).encode())
        # the walker enters the site's clear radius (less its own half-width) this long after
        t_enter = t_now + max(0.0, lead - INTRUSION_RADIUS_M) / self.opts.intruder_speed_mps
        self.sent = {"sent_s": round(t_now, 2), "path_world": path.round(2).tolist(),
                     "height_m": round(float(veh[2] - ground_z), 2), "enters_site_s": round(t_enter, 2)}
        log.info("intruder sent across the site at %s (vehicle %.1f m above it); enters in %.1f s",
                 site[:2].round(2).tolist(), veh[2] - ground_z, t_enter - t_now)


def _save_trace(path: Path, w: _Watch) -> None:
    """The trial's time series (stamps ns; positions in the world for truth, the map frame for
    LIO and the autopilot; attitudes as quaternions x, y, z, w in the same frames; the LiDAR
    lock's offset and chain on the odometry that measured it, NaN and -1 elsewhere) and phase
    changes, for looking into a landing after the fact."""

    def series(rows):
        rows = list(rows)
        return (np.array([r[0] for r in rows], np.int64),
                np.array([r[1] for r in rows], float).reshape(-1, 3))

    odo_t, odo_p = series(w.odometry)
    tel_t, tel_p = series(w.telemetry)
    phases = [(s.stamp_ns, s.phase) for _, s in w.states]
    lock = [(s.stamp_ns, s.lock_correction_m) for _, s in w.states if getattr(s, "lock_correction_m", None) is not None]
    keep = [i for i, (_, p) in enumerate(phases) if i == 0 or p != phases[i - 1][1]]
    np.savez_compressed(path, truth_t=np.asarray(w.truth_stamps, np.int64), truth_p=np.asarray(w.truth, float).reshape(-1, 3),
                        odo_t=odo_t, odo_p=odo_p, tel_t=tel_t, tel_p=tel_p,
                        truth_q=np.asarray(w.truth_q, float).reshape(-1, 4),
                        odo_q=np.asarray(w.odometry_q, float).reshape(-1, 4)[: odo_t.size],
                        tel_q=np.asarray(w.telemetry_q, float).reshape(-1, 4)[: tel_t.size],
                        odo_lock=np.asarray(w.odometry_lock, float).reshape(-1, 3)[: odo_t.size],
                        phase_t=np.array([phases[i][0] for i in keep], np.int64),
                        phase=np.array([phases[i][1] for i in keep]),
                        lock_t=np.array([t for t, _ in lock], np.int64),
                        lock_corr=np.array([c for _, c in lock], float).reshape(-1, 2))


def _sub(session, key: str, cls, fn):
    def cb(sample):
        try:
            fn(decode_as(cls, sample.payload.to_bytes()))
        except Exception:  # the observer must never break on one bad sample
            pass

    return session.declare_subscriber(key, cb)


def _area_centre(safemap, x: float, y: float) -> tuple[float, float] | None:
    """Most interior point of the connected safe area containing (x, y), or of the nearest one."""
    from scipy import ndimage

    lab, n = ndimage.label(safemap.safe)
    if n == 0:
        return None
    r = safemap.resolution_m
    ix, iy = int((x - safemap.x0) // r), int((y - safemap.y0) // r)
    ny, nx = lab.shape
    k = lab[iy, ix] if 0 <= iy < ny and 0 <= ix < nx else 0
    if k == 0:  # not inside a safe area: the nearest one
        _, (iy2, ix2) = ndimage.distance_transform_edt(lab == 0, return_indices=True)
        k = lab[iy2[min(max(iy, 0), ny - 1), min(max(ix, 0), nx - 1)], ix2[min(max(iy, 0), ny - 1), min(max(ix, 0), nx - 1)]]
    comp = lab == k
    dist = ndimage.distance_transform_edt(np.pad(comp, 1))[1:-1, 1:-1]
    # the most interior cells (a ridge for elongated areas): the one nearest the area's centroid
    iy_all, ix_all = np.nonzero(dist >= dist.max() - 0.5)
    cy_, cx_ = np.argwhere(comp).mean(axis=0)
    j = int(np.argmin((iy_all - cy_) ** 2 + (ix_all - cx_) ** 2))
    xs, ys = safemap.centers()
    return float(xs[ix_all[j]]), float(ys[iy_all[j]])


def _overlay(base: dict[str, Any], over: dict[str, Any]) -> None:
    """A trial's overrides onto a service's config: a table merges one level deep, the rest replaces."""
    for k, v in over.items():
        base[k] = {**base.get(k, {}), **v} if isinstance(v, dict) else v


def write_configs(out: Path, opts: TrialOptions, endpoint: str, mav_port: int) -> dict[str, Path]:
    cfgdir = out / "config"
    cfgdir.mkdir(parents=True, exist_ok=True)
    calib = cfgdir / "calibration.toml"
    from tools.sim.runner import calibration_for
    from tools.sim.scenario import load_scenario

    scn = load_scenario(opts.scenario, seed=opts.seed)
    calib.write_text(dump_toml(calibration_for(scn).model_dump(mode="json")))
    common = {"vehicle_id": opts.vehicle_id, "zenoh": {"connect": [endpoint]}}
    files = {}
    sim = dict(common, scenario=opts.scenario, mavlink_port=mav_port,
               vehicle={"wind_mps": list(opts.wind_mps), "gust_std_mps": opts.gust_std_mps})
    if opts.seed is not None:
        sim["seed"] = opts.seed
    _overlay(sim, opts.sim)
    vision = dict(common, calibration=str(calib),
                  **{"segmentation": {"intra_op_threads": 1}, "tracker": {"intra_op_threads": 1}})
    _overlay(vision, opts.vision)
    # the site search's vehicle footprint is the simulated vehicle's (the truth's safe-landing disc)
    from services.mapping.service import SitesSettings

    mapping = dict(common, calibration=str(calib),
                   sites={"search": {**SitesSettings().search, "footprint_radius_m": float(scn.landing.footprint_radius_m)}})
    _overlay(mapping, opts.mapping)
    flight = dict(common, mission={**DEMO_MISSION, **opts.mission},
                  vehicle={"connection_url": f"udpin://0.0.0.0:{mav_port}"})
    for name, data in (("sim", sim), ("vision", vision), ("mapping", mapping), ("flight", flight)):
        files[name] = cfgdir / f"{name}.toml"
        files[name].write_text(dump_toml(data))
    return files


def run_trial(out: str | Path, opts: TrialOptions) -> TrialResult:
    out = Path(out)
    (out / "logs").mkdir(parents=True, exist_ok=True)
    keys = Keys(opts.vehicle_id)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    mav_port = free_port(socket.SOCK_DGRAM)
    files = write_configs(out, opts, endpoint, mav_port)
    router = open_session(ZenohSettings(mode="router", connect=[], listen=[endpoint]))
    w = _Watch()
    procs: dict[str, subprocess.Popen] = {}
    logs = []
    t0 = time.monotonic()
    final_phase = None
    health: dict[str, msg.Health] = {}
    recorder = None
    try:
        subs = [
            _sub(router, keys.topic(FLIGHT_STATE), msg.FlightState, lambda m: w.states.append((time.monotonic() - t0, m))),
            _sub(router, keys.topic(SIM_TRUTH), msg.SimTruth, w.add_truth),
            _sub(router, keys.topic(MAPPING_ODOMETRY), msg.Odometry, w.add_odometry),
            _sub(router, keys.topic(FLIGHT_TELEMETRY), msg.Telemetry, w.add_telemetry),
            _sub(router, keys.topic(SIM_TOUCHDOWN), msg.SimTouchdown, w.touchdowns.append),
            _sub(router, keys.topic(MAPPING_SITES), msg.LandingSites, lambda m: setattr(w, "sites", m)),
            _sub(router, keys.topic(MAPPING_MAP), msg.MapSnapshot, lambda m: setattr(w, "snapshot", m)),
            _sub(router, keys.topic(VISION_CANDIDATES), msg.Candidates, lambda m: setattr(w, "candidates", w.candidates + 1)),
            _sub(router, keys.topic(VISION_TRACK), msg.Track, lambda m: setattr(w, "tracks", w.tracks + 1)),
            _sub(router, keys.health("*"), msg.Health, lambda m: health.__setitem__(m.service, m)),
        ]
        watcher = LivelinessWatcher(router, keys)
        if opts.record:
            from tools.record import Recorder, resolve_keys

            recorder = Recorder(router, resolve_keys(opts.record, opts.vehicle_id), out / "flight.mcap",
                                metadata={"scenario": opts.scenario, "seed": str(opts.seed)})
        intruder = None
        if opts.intruder_at_height_m is not None:
            intruder = _Intruder(opts, router.declare_publisher(keys.topic(SIM_WALKER)))
            scn, world = _world(opts)
        env = dict(os.environ)
        for name in SERVICES:
            if name == "sim":
                cmd = ["sim", "--config", str(files["sim"]), "--scenario", opts.scenario]
            else:
                cmd = ["run", name, "--config", str(files[name]), "--write-config", str(out / "config")]
            f = open(out / "logs" / f"{name}.log", "w")  # noqa: SIM115 - closed below
            logs.append(f)
            procs[name] = subprocess.Popen([sys.executable, "-m", "services.runtime.cli", *cmd], env=env,
                                           stdout=f, stderr=subprocess.STDOUT)
        printed = 0
        outcome = "timeout"
        while time.monotonic() - t0 < opts.timeout_s:
            time.sleep(0.2)
            for t, s in w.states[printed:]:
                if opts.print_phases and (printed == 0 or s.phase != w.states[printed - 1][1].phase):
                    log.info("[%6.1f s] phase %-9s %s", t, s.phase, s.reason)
                printed += 1
            final_phase = w.states[-1][1].phase if w.states else None
            if intruder is not None and w.truth:
                intruder.poll(w, time.monotonic() - t0, float(world.height_at(*w.truth[-1][:2])))
            if opts.on_poll is not None:
                opts.on_poll(time.monotonic() - t0, procs, health)
            dead = [n for n, p in procs.items() if p.poll() is not None]
            if dead:
                outcome = "failed"
                log.error("process(es) exited: %s (see %s)", ", ".join(dead), out / "logs")
                break
            if final_phase == "DISARMED":
                # down after RETURN (no site found, or a failsafe): home, not on a chosen site
                landed_from = [st.previous_phase for _, st in w.states if st.phase == "LANDED"]
                returned = bool(landed_from) and landed_from[-1] == "RETURN"
                outcome = ("returned" if returned else "landed") if w.touchdowns else "no_touchdown"
                break
            if final_phase == "FAILED":
                outcome = "failed"
                break
            if final_phase == "LANDED" and w.touchdowns and time.monotonic() - t0 > 5:
                continue
        duration = time.monotonic() - t0
        watcher.close()
        for s in subs:
            s.undeclare()
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in procs.values():
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
        for f in logs:
            f.close()
        if recorder is not None:
            recorder.close()
            log.info("recorded %s: %s", recorder.path, recorder.stats)
        router.close()
    res = _result(out, opts, w, outcome, final_phase, duration, health,
                  None if intruder is None else intruder.sent)
    (out / "result.json").write_text(json.dumps(asdict(res), indent=2))
    _save_trace(out / "trace.npz", w)
    try:
        _picture(out, opts, w, res)
    except Exception as e:  # the picture is a convenience; the result stands without it
        log.warning("top-down picture failed: %s", e)
    return res


def _world(opts: TrialOptions):
    """The trial's scenario and world, as the simulator builds them (read-only here)."""
    return _built_world(str(opts.scenario), opts.seed)


@functools.lru_cache(maxsize=1)  # the intruder, the result and the picture share one (~0.5 s each)
def _built_world(scenario: str, seed: int | None):
    from tools.sim.scenario import load_scenario
    from tools.sim.world import SimWorld

    scn = load_scenario(scenario, seed=seed).resolved()
    return scn, SimWorld.from_scenario(scn)


def _result(out: Path, opts: TrialOptions, w: _Watch, outcome: str, final_phase, duration: float,
            health: dict[str, msg.Health], intrusion: dict[str, Any] | None = None) -> TrialResult:
    scn, world = _world(opts)
    safemap = world.safe_map(0.5, search_only=False)
    phases = []
    for t, s in w.states:
        if not phases or phases[-1][1] != s.phase:
            phases.append((round(t, 2), s.phase, s.reason))
    durations: dict[str, float] = {}
    for (ta, pa, _), (tb, _, _) in zip(phases, phases[1:] + [(round(duration, 2), "", "")], strict=False):
        durations[pa] = durations.get(pa, 0.0) + (tb - ta)
    aborts = sum(1 for _, p, _ in phases if p == "ABORTED")
    # the site of the last FINAL: the mission's target there (LIO map frame, origin at the start pose)
    target, final_start_ns, prev = None, None, None
    for _, s in w.states:
        if s.phase == "FINAL" and s.target_m is not None:
            target = np.asarray(s.target_m, float)
            if prev != "FINAL":
                final_start_ns = s.stamp_ns  # the last FINAL began (the site was chosen) here
        prev = s.phase
    yaw0 = math.radians(scn.start.yaw_deg)
    c, sn = math.cos(yaw0), math.sin(yaw0)

    def to_world(p):
        z0 = float(world.height_at(scn.start.x_m, scn.start.y_m)) + 0.15
        return np.array([scn.start.x_m + c * p[0] - sn * p[1], scn.start.y_m + sn * p[0] + c * p[1], z0 + p[2]])

    chosen_nominal = to_world(target) if target is not None else None
    # Where the chosen site truly is: the ground the map put there, seen through the LIO's pose
    # (position and attitude) while the site was mapped and chosen (the 10 s before FINAL). Up to
    # session 20 this took the position's offset alone (truth - LIO): a LIO tilted by 0.7 deg
    # then moved the site 12 cm from the ground it was chosen on, seen from 10 m, and a landing
    # on that ground read as 12 cm off (kept as dist_to_chosen_position_only_m). The nominal
    # frame (the start pose) is reported too; it adds the LIO drift accumulated since take-off,
    # which the landing does not depend on (the site and the vehicle are both in the LIO frame).
    offset = None if final_start_ns is None else w.lio_to_world_offset(final_start_ns - 10_000_000_000, final_start_ns)
    chosen_pos_only = target + offset if target is not None and offset is not None else None
    seen = None if final_start_ns is None or target is None else w.site_in_world(
        target, final_start_ns - 10_000_000_000, final_start_ns)
    chosen_w = seen if seen is not None else chosen_pos_only if chosen_pos_only is not None else chosen_nominal
    td = w.touchdowns[-1] if w.touchdowns else None
    off_td = None if td is None else w.lio_to_world_offset(td.stamp_ns - 3_000_000_000, td.stamp_ns)
    td_xy = np.asarray(td.position_m, float) if td is not None else None
    drift = less_drift = None
    if td is not None and final_start_ns is not None and chosen_w is not None:
        tel_world = [(st, to_world(p)) for st, p in w.telemetry]
        b0 = w.truth_offset(tel_world, final_start_ns - 10_000_000_000, final_start_ns)
        b1 = w.truth_offset(tel_world, td.stamp_ns - 1_000_000_000, td.stamp_ns)
        if b0 is not None and b1 is not None:
            drift = (b0 - b1)[:2]  # (estimate - truth) at touchdown less the same at selection
            less_drift = float(np.hypot(*(td_xy[:2] + drift - chosen_w[:2])))
    centre = _area_centre(safemap, float(td_xy[0]), float(td_xy[1])) if td is not None else None
    corr = None
    for _, s in w.states:  # the correction flown at the end of the last FINAL (None: none then, or refused)
        if s.phase == "FINAL":
            c_ = getattr(s, "lock_correction_m", None)
            corr = None if c_ is None else np.asarray(c_, float)[:2]
    without = None
    if corr is not None and td is not None and chosen_w is not None:
        # flown on (estimate + correction) -> the site: the vehicle sat `corr` short of where it
        # would have without it (map axes; the world's are turned by the start yaw)
        moved = np.array([c * corr[0] - sn * corr[1], sn * corr[0] + c * corr[1]])
        without = float(np.hypot(*(td_xy[:2] + moved - chosen_w[:2])))
    drops = {k: dict(h.drops) for k, h in health.items()}
    if intrusion is not None:
        after = [(t, r) for t, p, r in phases if p == "ABORTED" and t >= intrusion["sent_s"]]
        intrusion = {**intrusion, "abort_s": after[0][0] if after else None, "abort_reason": after[0][1] if after else None,
                     "abort_after_entry_s": round(after[0][0] - intrusion["enters_site_s"], 2) if after else None}
    return TrialResult(
        scenario=opts.scenario, seed=opts.seed, outcome=outcome, final_phase=final_phase, phases=phases,
        phase_durations_s={k: round(v, 2) for k, v in durations.items()},
        chosen_site_map=None if target is None else target.round(3).tolist(),
        chosen_site_world=None if chosen_w is None else chosen_w.round(3).tolist(),
        touchdown_world=None if td is None else td_xy.round(3).tolist(),
        touchdown_vertical_speed_mps=None if td is None else float(td.vertical_speed_mps),
        touchdown_tilt_deg=None if td is None else math.degrees(td.tilt_rad),
        touchdown_safe=None if td is None else bool(td.safe), touchdown_reason=None if td is None else td.reason,
        dist_to_chosen_m=None if td is None or chosen_w is None else float(np.hypot(*(td_xy[:2] - chosen_w[:2]))),
        dist_to_chosen_nominal_m=None if td is None or chosen_nominal is None else float(
            np.hypot(*(td_xy[:2] - chosen_nominal[:2]))),
        dist_to_chosen_position_only_m=None if td is None or chosen_pos_only is None else float(
            np.hypot(*(td_xy[:2] - chosen_pos_only[:2]))),
        lio_offset_at_select_m=None if offset is None else offset.round(3).tolist(),
        lio_offset_at_touchdown_m=None if off_td is None else off_td.round(3).tolist(),
        gnss_drift_m=None if drift is None else drift.round(3).tolist(), dist_to_chosen_less_gnss_drift_m=less_drift,
        dist_to_area_centre_m=None if centre is None else float(np.hypot(td_xy[0] - centre[0], td_xy[1] - centre[1])),
        area_centre_world=None if centre is None else [round(centre[0], 3), round(centre[1], 3)], intrusion=intrusion,
        lock_correction_m=None if corr is None else corr.round(4).tolist(), dist_to_chosen_without_lock_m=without,
        any_safe_site_exists=bool(safemap.safe.any()), aborts=aborts, duration_s=round(duration, 1), drops=drops,
        rates_hz={k: {t: round(v, 2) for t, v in h.rates_hz.items()} for k, h in health.items()}, out_dir=str(out),
        ground_lock={k: {c: n for c, n in h.counters.items() if c.startswith(("ground_lock", "lidar_lock"))}
                     for k, h in health.items() if k in ("vision", "flight", "mapping")})


def _picture(out: Path, opts: TrialOptions, w: _Watch, res: TrialResult, px_per_m: float = 4.0, half_m: float = 60.0) -> None:
    """Top-down picture: terrain classes, the semantic map, trajectory, sites, touchdown."""
    import cv2

    from shared_schema.classes import CLASSES

    scn, world = _world(opts)
    n = int(2 * half_m * px_per_m)
    cx, cy = scn.start.x_m, scn.start.y_m
    xs = cx - half_m + (np.arange(n) + 0.5) / px_per_m
    ys = cy + half_m - (np.arange(n) + 0.5) / px_per_m
    X, Y = np.meshgrid(xs, ys)
    _, cls = world.surface_at(X, Y)
    pal = np.array([c.rgb for c in CLASSES], np.uint8)
    img = (pal[np.asarray(cls, np.int64)] * 0.6).astype(np.uint8)

    def px(x, y):
        return int(round((x - cx + half_m) * px_per_m)), int(round((cy + half_m - y) * px_per_m))

    if w.snapshot is not None:  # the semantic map, in the world frame (start at the origin, yaw as scenario)
        yaw0 = math.radians(scn.start.yaw_deg)
        P = np.asarray(w.snapshot.points, float)
        wx = cx + math.cos(yaw0) * P[:, 0] - math.sin(yaw0) * P[:, 1]
        wy = cy + math.sin(yaw0) * P[:, 0] + math.cos(yaw0) * P[:, 1]
        for x, y, lab in zip(wx[::3], wy[::3], w.snapshot.labels[::3], strict=False):
            u, v = px(x, y)
            if 0 <= u < n and 0 <= v < n:
                img[v, u] = pal[int(lab)]
    if w.truth:
        pts = np.array([px(p[0], p[1]) for p in w.truth[::5]], np.int32)
        cv2.polylines(img, [pts.reshape(-1, 1, 2)], False, (255, 255, 255), 1)
    if res.area_centre_world:
        cv2.drawMarker(img, px(*res.area_centre_world), (0, 255, 255), cv2.MARKER_CROSS, 14, 2)
    if res.chosen_site_world:
        cv2.circle(img, px(*res.chosen_site_world[:2]), int(1.2 * px_per_m), (0, 160, 255), 2)
    if res.touchdown_world:
        cv2.drawMarker(img, px(*res.touchdown_world[:2]), (255, 0, 0) if not res.touchdown_safe else (0, 255, 0),
                       cv2.MARKER_TILTED_CROSS, 12, 2)
    cv2.putText(img, f"{res.scenario} seed {res.seed}: {res.outcome}", (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                (255, 255, 255), 1)
    cv2.imwrite(str(out / "topdown.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
