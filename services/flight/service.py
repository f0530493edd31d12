"""The flight service (compute host): bus events -> mission core -> vehicle commands.

The mission core is pure; this shell feeds it and carries out what it returns:
1. bus messages (candidates, track, landing sites, odometry, operator commands) and the
   liveliness of vision and mapping become mission events;
2. the vehicle adapter (MAVSDK, on its own asyncio thread) supplies telemetry, which becomes a
   mission event and is republished on `flight/telemetry`, and link loss/restore events;
3. a tick at `tick_hz` lets the mission run its control laws and timeouts;
4. vehicle commands go to the adapter, track requests to `flight/track_request`, phase
   changes to `flight/state` (also published at `state_rate_hz`).
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import math
import threading
import time
from typing import Any

import numpy as np
from pydantic import Field, model_validator

from services.runtime import Bus, Fifo, LivelinessWatcher, Service, ServiceConfig
from shared_schema import messages as msg
from shared_schema.keys import (
    FLIGHT_GROUND_LOCK_REQUEST,
    FLIGHT_STATE,
    FLIGHT_TELEMETRY,
    FLIGHT_TRACK_REQUEST,
    MAPPING_HAZARDS,
    MAPPING_ODOMETRY,
    MAPPING_SITES,
    VISION_CANDIDATES,
    VISION_GROUND_LOCK,
    VISION_TRACK,
)

from . import mission as mi
from .vehicle import (
    VehicleAdapter,
    VehicleConfig,
    VehicleLimits,
    VehicleLinkError,
    execute,
    to_mission_telemetry,
)

log = logging.getLogger(__name__)


def _vehicle_config(d: dict[str, Any]) -> VehicleConfig:
    d = dict(d)
    limits = d.pop("limits", {})
    known = {f.name for f in dataclasses.fields(VehicleConfig)} - {"limits"}
    bad = set(d) - known
    if bad:
        raise ValueError(f"unknown key(s) vehicle.{sorted(bad)}")
    lk = {f.name for f in dataclasses.fields(VehicleLimits)}
    if set(limits) - lk:
        raise ValueError(f"unknown key(s) vehicle.limits.{sorted(set(limits) - lk)}")
    return VehicleConfig(**d, limits=VehicleLimits(**limits))


class FlightConfig(ServiceConfig):
    mission: dict[str, Any] = Field(default_factory=dict)  # MissionConfig fields
    vehicle: dict[str, Any] = Field(default_factory=dict)  # VehicleConfig fields (+ limits table)
    tick_hz: float = Field(20.0, ge=5.0, le=100.0)
    state_rate_hz: float = Field(2.0, gt=0, le=20)
    telemetry_rate_hz: float = Field(10.0, gt=0, le=50)
    reconnect_s: float = Field(2.0, gt=0)

    @model_validator(mode="after")
    def _check(self) -> FlightConfig:
        mi.MissionConfig.from_dict(dict(self.mission))
        _vehicle_config(self.vehicle)
        return self


def _yaw_from_quat(q: np.ndarray) -> float:
    x, y, z, w = (float(v) for v in q)
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _captured_s(stamp_ns: int, now: float, max_age_s: float = 2.0) -> float:
    """The mission-clock time a message was captured: `now` less its age from the stamp (wall
    clocks on both computers), the age clipped to [0, max_age_s] against clock steps."""
    age_s = min(max((time.time_ns() - stamp_ns) / 1e9, 0.0), max_age_s)
    return now - age_s


def to_mission_sites(m: msg.LandingSites, now: float) -> mi.LandingSites:
    """A landing_sites message as the mission's event; each site keeps its transit corridor (its
    top, and where the corridors start) when mapping measured one."""
    frm = None if m.transit_from_m is None else np.asarray(m.transit_from_m, float)

    def site(s: msg.LandingSite) -> mi.Site:
        return mi.Site(np.asarray(s.position_m, float), s.score, s.yaw_rad, s.class_id,
                       transit_top=s.transit_top_m, transit_from=None if s.transit_top_m is None else frm)

    return mi.LandingSites(now, [site(s) for s in m.sites], dict(m.rejected), m.no_site_reason, m.n_map_points,
                           target_query=None if m.target_query_m is None else np.asarray(m.target_query_m, float),
                           target=None if m.target is None else site(m.target), target_reason=m.target_reason)


class FlightService(Service):
    name = "flight"
    config_class = FlightConfig
    step_timeout_s = 0.01

    def setup(self, bus: Bus) -> None:
        cfg: FlightConfig = self.config
        self.mission = mi.Mission(mi.MissionConfig.from_dict(dict(cfg.mission)))
        self.vehicle_cfg = _vehicle_config(cfg.vehicle)
        self.events: Fifo = Fifo(maxlen=2000)
        bus.subscribe(VISION_CANDIDATES, lambda m: self.events.put(("candidates", m)))
        bus.subscribe(VISION_TRACK, lambda m: self.events.put(("track", m)))
        bus.subscribe(VISION_GROUND_LOCK, lambda m: self.events.put(("ground_lock", m)))
        bus.subscribe(MAPPING_SITES, lambda m: self.events.put(("sites", m)))
        bus.subscribe(MAPPING_HAZARDS, lambda m: self.events.put(("hazard", m)))
        bus.subscribe(MAPPING_ODOMETRY, lambda m: self.events.put(("odometry", m)))
        bus.subscribe_raw(self.keys.gcs_command("**"), msg.OperatorCommand, lambda m: self.events.put(("operator", m)),
                          name="gcs/command")
        self.pub_state = bus.publisher(FLIGHT_STATE)
        self.pub_tel = bus.publisher(FLIGHT_TELEMETRY)
        self.pub_track_req = bus.publisher(FLIGHT_TRACK_REQUEST)
        self.pub_lock_req = bus.publisher(FLIGHT_GROUND_LOCK_REQUEST)
        self._lock_counts: dict[str, int] = {}
        self._lidar_counts: dict[str, int] = {}
        self.watcher = LivelinessWatcher(bus.session, self.keys,
                                         lambda s, up: self.events.put(("alive", (s, up))))
        # ground stations: the mission hears "gcs" alive while at least one holds its token
        self._gcs_stations: set[str] = set()  # kept by the main loop from the watcher's events
        self.gcs_watcher = LivelinessWatcher(bus.session, self.keys, lambda s, up: self.events.put(("gcs", (s, up))),
                                             ground_stations=True)
        self.vehicle: VehicleAdapter | None = None
        self._loop = asyncio.new_event_loop()
        self._loop_thread = threading.Thread(target=self._run_loop, name="vehicle", daemon=True)
        self._loop_thread.start()
        self._next_tick = self._next_state = 0.0
        self._last_tel_stamp = None
        self.phase_log: list[tuple[float, str, str, str]] = []

    # ---- the vehicle's asyncio thread ---------------------------------------------------------
    def _run_loop(self) -> None:
        asyncio.set_event_loop(self._loop)
        self._loop.run_until_complete(self._vehicle_main())

    async def _vehicle_main(self) -> None:
        period = 1.0 / self.config.telemetry_rate_hz
        while not self.stop_event.is_set():
            veh = VehicleAdapter(self.vehicle_cfg, on_link_change=self._on_link)
            try:
                await veh.connect()
            except (VehicleLinkError, TimeoutError) as e:
                self.stats.drop("vehicle_connect_failed", str(e))
                await asyncio.sleep(self.config.reconnect_s)
                continue
            self.vehicle = veh
            log.info("autopilot connected (%s)", self.vehicle_cfg.connection_url)
            try:
                while not self.stop_event.is_set():
                    tel = veh.latest()
                    if tel is not None and tel.stamp_ns != self._last_tel_stamp:
                        self._last_tel_stamp = tel.stamp_ns
                        self.events.put(("telemetry", tel))
                    await asyncio.sleep(period)
            finally:
                self.vehicle = None
                await veh.close()

    def _on_link(self, ok: bool, reason: str = "") -> None:
        self.events.put(("link", (ok, reason)))

    def _submit(self, cmd) -> None:
        veh = self.vehicle
        if veh is None:
            self.stats.drop("command_without_vehicle", type(cmd).__name__)
            return
        fut = asyncio.run_coroutine_threadsafe(execute(veh, cmd), self._loop)

        def done(f) -> None:
            try:
                res = f.result()
            except Exception as e:  # the adapter catches plugin errors; anything else is reported
                self.stats.drop("command_error", repr(e))
                return
            if res is not None and not res.ok:
                self.stats.drop(f"command_failed:{res.command}", res.error or "")

        fut.add_done_callback(done)

    # ---- main loop ----------------------------------------------------------------------------
    def step(self, timeout_s: float) -> None:
        first = self.events.take(timeout_s)
        items = ([first] if first is not None else []) + self.events.drain()
        now = time.monotonic()
        for kind, payload in items:
            ev = self._event(kind, payload, now)
            if ev is not None:
                self._dispatch(self.mission.handle(ev))
            if kind == "ground_lock":  # what the mission did with it, as health counters
                self.stats.count_new("ground_lock_", self.mission.lock_counts, self._lock_counts)
            if kind == "odometry":
                self.stats.count_new("lidar_lock_", self.mission.lidar_lock_counts, self._lidar_counts)
        if now >= self._next_tick:
            self._dispatch(self.mission.handle(mi.Tick(now)))
            self._next_tick = now + 1.0 / self.config.tick_hz
        if now >= self._next_state:
            self._publish_state()
            self._next_state = now + 1.0 / self.config.state_rate_hz

    def _event(self, kind: str, m: Any, now: float):
        if kind == "telemetry":
            self.pub_tel.put(msg.Telemetry(stamp_ns=m.stamp_ns, position_m=m.position_map, velocity_mps=m.velocity_map,
                                           quat_xyzw=m.quat_xyzw, armed=m.armed, in_air=m.in_air,
                                           landed_state=m.landed_state, flight_mode=str(m.flight_mode),
                                           battery_remaining=m.battery_remaining, latitude_deg=m.latitude_deg,
                                           longitude_deg=m.longitude_deg, altitude_amsl_m=m.altitude_amsl_m,
                                           attitude_stamp_ns=m.quat_stamp_ns))
            return to_mission_telemetry(m, now)
        if kind == "odometry":
            return mi.Odometry(now, np.asarray(m.position_m, float), _yaw_from_quat(m.quat_xyzw), m.degenerate,
                               captured_s=_captured_s(m.stamp_ns, now),
                               lock_offset=None if m.lock_offset_m is None else np.asarray(m.lock_offset_m, float),
                               lock_chain=int(m.lock_chain or 0),
                               lock_std_m=m.lock_std_m)
        if kind == "candidates":
            return mi.Candidates(now, m.seq, m.width, m.height, [
                mi.CandidateInfo(id=c.id, class_id=c.class_id, area_px=c.area_px, area_m2=c.area_m2,
                                 centroid_px=np.asarray(c.centroid_px, float), bbox_xywh=np.asarray(c.bbox_xywh, float))
                for c in m.candidates], altitude_m=m.altitude_m)
        if kind == "track":
            return mi.Track(now, m.state, None if m.offset_m is None else np.asarray(m.offset_m, float),
                            None if m.offset_px is None else np.asarray(m.offset_px, float), m.reacquired, m.score,
                            m.request_id,
                            offset_map=None if m.ground_offset_map_m is None else np.asarray(m.ground_offset_map_m, float),
                            captured_s=_captured_s(m.stamp_ns, now))
        if kind == "ground_lock":
            return mi.GroundLock(now, m.request_id, m.state, m.anchor_seq,
                                 None if m.offset_h is None else np.asarray(m.offset_h, float), m.scale,
                                 captured_s=_captured_s(m.stamp_ns, now),
                                 anchor_captured_s=None if m.anchor_stamp_ns is None
                                 else _captured_s(m.anchor_stamp_ns, now, max_age_s=600.0))
        if kind == "sites":
            return to_mission_sites(m, now)
        if kind == "hazard":
            return mi.Hazard(now, m.kind, np.asarray(m.position_m, float), float(m.radius_m))
        if kind == "operator":
            log.info("operator %s: %s (request %d)", m.operator, m.command, m.request_id)
            return mi.OperatorCommand(now, m.command)
        if kind == "alive":
            service, up = m
            return mi.ServiceAlive(now, service, up) if service in ("vision", "mapping") else None
        if kind == "gcs":
            station, up = m
            (self._gcs_stations.add if up else self._gcs_stations.discard)(station)
            return mi.ServiceAlive(now, "gcs", bool(self._gcs_stations))
        if kind == "link":
            ok, reason = m
            return mi.LinkRestored(now) if ok else mi.LinkLost(now, reason)
        return None

    def _dispatch(self, cmds: list) -> None:
        for c in cmds:
            if isinstance(c, mi.PhaseChanged):
                log.info("phase %s -> %s: %s", c.old, c.new, c.reason)
                self.phase_log.append((c.now_s, c.old, c.new, c.reason))
                self._publish_state()
            elif isinstance(c, mi.Notice):
                getattr(log, {"warning": "warning", "error": "error"}.get(c.level, "info"))("mission: %s", c.text)
            elif isinstance(c, mi.RequestTrack):
                self.pub_track_req.put(msg.TrackRequest(
                    stamp_ns=time.time_ns(), request_id=c.request_id, source="flight", candidates_seq=c.candidates_seq,
                    candidate_id=c.candidate_id, bbox_xywh=None if c.bbox_xywh is None else np.asarray(c.bbox_xywh, float)))
            elif isinstance(c, mi.StopTrack):
                self.pub_track_req.put(msg.TrackRequest(stamp_ns=time.time_ns(), request_id=c.request_id, source="flight",
                                                        candidates_seq=None, candidate_id=None, bbox_xywh=None, stop=True))
            elif isinstance(c, (mi.StartGroundLock, mi.StopGroundLock)):
                self.pub_lock_req.put(msg.GroundLockRequest(stamp_ns=time.time_ns(), request_id=c.request_id,
                                                            source="flight", stop=isinstance(c, mi.StopGroundLock)))
            elif isinstance(c, mi.VEHICLE_COMMANDS):
                self._submit(c)

    def _publish_state(self) -> None:
        st = self.mission.state()
        target = getattr(st, "target_map", None)
        self.pub_state.put(msg.FlightState(
            stamp_ns=time.time_ns(), phase=st.phase, previous_phase=st.previous_phase, reason=st.reason or "",
            phase_time_s=float(st.phase_time_s), mission_time_s=float(st.mission_time_s),
            target_m=None if target is None else np.asarray(target, float), awaiting_approval=bool(st.awaiting_approval),
            target_class_id=None if target is None else st.target_class_id, lock_correction_m=st.lock_correction_m))

    def health_state(self) -> str:
        return "ok" if self.vehicle is not None and self.vehicle.link_ok else "degraded"

    def teardown(self) -> None:
        self.stop_event.set()
        if getattr(self, "_loop_thread", None) is not None:
            self._loop_thread.join(timeout=5.0)
        if getattr(self, "watcher", None) is not None:
            self.watcher.close()
        if getattr(self, "gcs_watcher", None) is not None:
            self.gcs_watcher.close()
