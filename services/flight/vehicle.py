"""The vehicle adapter: MAVSDK 4.x (native binding, ``mavsdk.asyncio``) behind map-frame calls.

Everything above this module speaks the ``map`` frame (ENU, z up, yaw from east CCW); NED
appears only here (``geometry.enu_to_ned`` & co.). What the adapter does:

- ``connect()``: open the MAVLink connection, wait for the first autopilot (timeout), start
  the telemetry subscriptions and the link watch;
- ``wait_healthy()`` / ``wait_until()``: wait on telemetry conditions with a timeout, never a
  fixed sleep;
- ``arm``/``takeoff``/``hold``/``land``/``return_to_launch``/``disarm``: actions;
- ``set_velocity``/``set_position``: offboard setpoints, clipped to ``VehicleLimits``, streamed
  from a task at ``setpoint_rate_hz`` (a setpoint is sent before offboard is started, and
  offboard is (re)started whenever the autopilot is not in it);
- every command returns a ``CommandResult`` with what was actually sent (after limits), and
  on the plugin's own error (``ActionError``, ``OffboardError``) falls back to hold and says so;
- ``latest()`` / ``telemetry()``: telemetry as plain ``VehicleTelemetry`` dataclasses in map;
- link loss (MAVSDK's connection state, or telemetry silence) is reported through
  ``link_ok``, ``link_events()`` and the optional ``on_link_change`` callback; while it lasts no
  command is sent and each returns ``ok=False``.

Beware: the native binding segfaults on wrong handle types; only ``mavsdk.asyncio`` objects
made here are passed around.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import time
from collections import deque
from dataclasses import dataclass
from typing import AsyncIterator, Awaitable, Callable

import numpy as np

from .geometry import (
    clip_norm,
    enu_to_ned,
    ned_to_enu,
    quat_ned_frd_to_map_flu_xyzw,
    wrap_pi,
    yaw_enu_to_ned,
    yaw_of_quat_xyzw,
)

logger = logging.getLogger(__name__)


class VehicleLinkError(ConnectionError):
    """No autopilot found, or the link to it is down."""


class VehicleTimeoutError(TimeoutError):
    """A telemetry condition was not met in time."""


class VehicleConfigError(ValueError):
    """A vehicle config value that cannot be used."""


@dataclass(frozen=True)
class VehicleLimits:
    """What the adapter will send at most (map frame)."""

    max_xy_speed_m_s: float = 5.0
    max_up_speed_m_s: float = 3.0
    max_down_speed_m_s: float = 1.5
    max_yaw_rate_rad_s: float = 1.0
    max_position_step_m: float = 20.0  # a position setpoint is at most this far from the vehicle
    min_takeoff_alt_m: float = 1.0
    max_takeoff_alt_m: float = 120.0


@dataclass(frozen=True)
class VehicleConfig:
    connection_url: str = "udpin://0.0.0.0:14540"
    connect_timeout_s: float = 20.0
    health_timeout_s: float = 30.0
    action_timeout_s: float = 10.0
    setpoint_rate_hz: float = 20.0
    telemetry_rate_hz: float = 20.0
    link_timeout_s: float = 3.0  # no position telemetry this long -> link lost
    limits: VehicleLimits = dataclasses.field(default_factory=VehicleLimits)

    def __post_init__(self) -> None:
        for name in ("connect_timeout_s", "health_timeout_s", "action_timeout_s", "link_timeout_s",
                     "telemetry_rate_hz"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise VehicleConfigError(f"vehicle.{name}: {v!r} must be a positive number")
        if not (math.isfinite(self.setpoint_rate_hz) and self.setpoint_rate_hz >= 10.0):
            raise VehicleConfigError(f"vehicle.setpoint_rate_hz: {self.setpoint_rate_hz} (need >= 10 Hz)")
        for f in dataclasses.fields(self.limits):
            v = getattr(self.limits, f.name)
            if not (math.isfinite(v) and v > 0):
                raise VehicleConfigError(f"vehicle.limits.{f.name}: {v!r} must be a positive number")


@dataclass(frozen=True)
class VehicleTelemetry:
    """The autopilot's estimate in map. position_map (3,) m, velocity_map (3,) m/s,
    quat_xyzw (4,) map <- body FLU, yaw_rad map yaw; battery_remaining 0..1 or None."""

    stamp_ns: int
    position_map: np.ndarray
    velocity_map: np.ndarray
    quat_xyzw: np.ndarray
    yaw_rad: float
    armed: bool
    in_air: bool
    landed_state: str  # shared_schema LANDED_STATES
    flight_mode: str  # MAVSDK FlightMode name: HOLD, OFFBOARD, LAND, ...
    battery_remaining: float | None
    latitude_deg: float
    longitude_deg: float
    altitude_amsl_m: float
    health_ok: bool
    link_ok: bool
    quat_stamp_ns: int | None = None  # when the attitude arrived (it comes on its own stream)


@dataclass(frozen=True)
class CommandResult:
    """What a command did. ``sent``: the setpoint after limits (map frame: ``v_map``/``p_map``
    (3,), ``yaw_rad``, ``yaw_rate_rad_s``), None for actions. ``clipped``: limits changed it.
    ``fallback``: what was done instead after an error ("hold" or None)."""

    command: str
    ok: bool
    sent: dict | None = None
    clipped: bool = False
    error: str | None = None
    fallback: str | None = None


@dataclass
class _Stream:
    kind: str  # "velocity" | "position"
    vec_map: np.ndarray
    yaw_rad: float
    yaw_rate_rad_s: float | None


class VehicleAdapter:
    """MAVSDK vehicle in the map frame. Use ``async with VehicleAdapter(cfg) as v:`` or
    ``await v.connect()`` ... ``await v.close()``."""

    def __init__(self, config: VehicleConfig | None = None,
                 on_link_change: Callable[[bool, str], None] | None = None) -> None:
        self.cfg = config or VehicleConfig()
        self.on_link_change = on_link_change
        self.link_ok = False
        self.counters: dict[str, int] = {}
        self._mavsdk = None
        self._system = None
        self._action = self._offboard = self._telemetry = None
        self._tasks: list[asyncio.Task] = []
        self._stream: _Stream | None = None
        self._stream_task: asyncio.Task | None = None
        self._changed: asyncio.Condition | None = None
        self._link_queue: asyncio.Queue | None = None
        self._connected_ever = False
        self._last_pos_s = -math.inf
        # latest raw telemetry, NED side converted on arrival
        self._pos_map = np.full(3, np.nan)
        self._vel_map = np.full(3, np.nan)
        self._quat_xyzw = np.array([0.0, 0.0, 0.0, 1.0])
        self._quat_stamp_ns: int | None = None
        # receipt minus the autopilot's own capture time (time_boot), recent samples: their
        # minimum maps the autopilot's clock onto ours (the latency's floor)
        self._quat_clock: deque[int] = deque(maxlen=60)
        self._yaw = math.nan
        self._armed = False
        self._in_air = False
        self._landed = "UNKNOWN"
        self._mode = "UNKNOWN"
        self._battery: float | None = None
        self._geo = (math.nan, math.nan, math.nan)
        self._health_ok = False
        self._stamp_ns = 0

    # ---- lifecycle --------------------------------------------------------------------------

    async def __aenter__(self) -> VehicleAdapter:
        await self.connect()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    async def connect(self) -> None:
        """Connect and find the autopilot within ``connect_timeout_s`` (VehicleLinkError if not)."""
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.offboard import OffboardAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        self._changed = asyncio.Condition()
        self._link_queue = asyncio.Queue()
        self._mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))
        try:
            await self._mavsdk.add_any_connection(self.cfg.connection_url)
        except Exception as e:
            await self.close()
            raise VehicleLinkError(f"cannot open {self.cfg.connection_url}: {e}") from e
        system = await self._mavsdk.first_autopilot(self.cfg.connect_timeout_s)
        if system is None:
            await self.close()
            raise VehicleLinkError(
                f"no autopilot on {self.cfg.connection_url} within {self.cfg.connect_timeout_s} s"
            )
        self._system = system
        self._action = ActionAsync(system)
        self._offboard = OffboardAsync(system)
        self._telemetry = TelemetryAsync(system)
        await self._set_rates()
        t = self._telemetry
        self._tasks = [
            asyncio.create_task(self._consume(t.subscribe_position_velocity_ned(), self._on_pos_vel), name="tel-pv"),
            asyncio.create_task(self._consume(t.subscribe_attitude_quaternion(), self._on_quat), name="tel-q"),
            asyncio.create_task(self._consume(t.subscribe_armed(), self._on_armed), name="tel-armed"),
            asyncio.create_task(self._consume(t.subscribe_in_air(), self._on_in_air), name="tel-air"),
            asyncio.create_task(self._consume(t.subscribe_landed_state(), self._on_landed), name="tel-landed"),
            asyncio.create_task(self._consume(t.subscribe_flight_mode(), self._on_mode), name="tel-mode"),
            asyncio.create_task(self._consume(t.subscribe_battery(), self._on_battery), name="tel-batt"),
            asyncio.create_task(self._consume(t.subscribe_position(), self._on_geo), name="tel-geo"),
            asyncio.create_task(self._consume(t.subscribe_health(), self._on_health), name="tel-health"),
            asyncio.create_task(self._consume(system.is_connected_state(), self._on_connected), name="link"),
            asyncio.create_task(self._link_watch(), name="link-watch"),
        ]
        self._connected_ever = True
        self._set_link(True, "autopilot found")
        logger.info("vehicle: connected on %s", self.cfg.connection_url)

    async def close(self) -> None:
        """Stop streaming and subscriptions, release MAVSDK."""
        for task in [self._stream_task, *self._tasks]:
            if task is not None and not task.done():
                task.cancel()
        for task in [self._stream_task, *self._tasks]:
            if task is not None:
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await task
        self._tasks, self._stream_task, self._stream = [], None, None
        self._action = self._offboard = self._telemetry = None
        self._system = None
        if self._mavsdk is not None:
            self._mavsdk.destroy()
            self._mavsdk = None
        self.link_ok = False

    async def _set_rates(self) -> None:
        r = self.cfg.telemetry_rate_hz
        t = self._telemetry
        for name, fn in (("position_velocity_ned", t.set_rate_position_velocity_ned),
                         ("attitude_quaternion", t.set_rate_attitude_quaternion), ("position", t.set_rate_position)):
            try:
                await asyncio.wait_for(fn(r), self.cfg.action_timeout_s)
            except Exception as e:  # the autopilot may refuse; its default rate will do
                logger.info("vehicle: telemetry rate for %s not set (%s)", name, e)

    # ---- telemetry --------------------------------------------------------------------------

    async def _consume(self, agen, handler) -> None:
        try:
            async for item in agen:
                try:
                    handler(item)
                except Exception:  # a bad sample must not end the subscription
                    self._count("telemetry_errors")
                    logger.exception("vehicle: telemetry handler failed")
                await self._notify()
        finally:
            await agen.aclose()

    async def _notify(self) -> None:
        async with self._changed:
            self._changed.notify_all()

    def _count(self, kind: str) -> None:
        self.counters[kind] = self.counters.get(kind, 0) + 1

    def _on_pos_vel(self, pv) -> None:
        p = enu_from_ned_obj(pv.position, "north_m", "east_m", "down_m")
        v = enu_from_ned_obj(pv.velocity, "north_m_s", "east_m_s", "down_m_s")
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v))):
            self._count("telemetry_nonfinite")
            return
        self._pos_map, self._vel_map = p, v
        self._stamp_ns = time.time_ns()
        self._last_pos_s = time.monotonic()
        if not self.link_ok and self._connected_ever:
            self._set_link(True, "telemetry back")

    def _on_quat(self, q) -> None:
        try:
            qm = quat_ned_frd_to_map_flu_xyzw(q.w, q.x, q.y, q.z)
        except ValueError:
            self._count("telemetry_nonfinite")
            return
        self._quat_xyzw = qm
        now = time.time_ns()
        ts_us = int(getattr(q, "timestamp_us", 0) or 0)
        stamp = now
        if ts_us > 0:
            self._quat_clock.append(now - ts_us * 1000)
            stamp = ts_us * 1000 + min(self._quat_clock)
            if not 0 <= now - stamp <= 500_000_000:  # the autopilot's clock jumped (a restart, a
                self._count("attitude_clock_jump")  # simulator's skip): its receipt, and anew
                self._quat_clock.clear()
                stamp = now
        self._quat_stamp_ns = stamp
        self._yaw = yaw_of_quat_xyzw(qm)

    def _on_armed(self, armed: bool) -> None:
        self._armed = bool(armed)

    def _on_in_air(self, in_air: bool) -> None:
        self._in_air = bool(in_air)

    def _on_landed(self, state) -> None:
        self._landed = getattr(state, "name", str(state))

    def _on_mode(self, mode) -> None:
        self._mode = getattr(mode, "name", str(mode))

    def _on_battery(self, b) -> None:
        pct = float(b.remaining_percent)
        self._battery = min(max(pct / 100.0, 0.0), 1.0) if math.isfinite(pct) else None

    def _on_geo(self, p) -> None:
        self._geo = (float(p.latitude_deg), float(p.longitude_deg), float(p.absolute_altitude_m))

    def _on_health(self, h) -> None:
        self._health_ok = bool(
            h.is_local_position_ok and h.is_global_position_ok and h.is_home_position_ok and h.is_armable
        )

    def _on_connected(self, connected: bool) -> None:
        if not connected:
            self._set_link(False, "MAVSDK reports the system disconnected")
        elif time.monotonic() - self._last_pos_s <= self.cfg.link_timeout_s:
            self._set_link(True, "MAVSDK reports the system connected")

    async def _link_watch(self) -> None:
        period = min(0.2, self.cfg.link_timeout_s / 4)
        while True:
            await asyncio.sleep(period)  # a periodic check, not a wait for a condition
            silent = time.monotonic() - self._last_pos_s
            if self.link_ok and math.isfinite(self._last_pos_s) and silent > self.cfg.link_timeout_s:
                self._set_link(False, f"no telemetry for {silent:.1f} s")
                await self._notify()

    def _set_link(self, ok: bool, reason: str) -> None:
        if ok == self.link_ok:
            return
        self.link_ok = ok
        if not ok:
            self._stream = None  # stop commanding; the autopilot's own failsafe takes over
        (logger.info if ok else logger.error)("vehicle: link %s (%s)", "up" if ok else "LOST", reason)
        if self._link_queue is not None:
            self._link_queue.put_nowait((ok, reason))
        if self.on_link_change is not None:
            try:
                self.on_link_change(ok, reason)
            except Exception:
                logger.exception("vehicle: on_link_change callback failed")

    async def link_events(self) -> AsyncIterator[tuple[bool, str]]:
        """(link_ok, reason) each time the link goes down or comes back."""
        while True:
            yield await self._link_queue.get()

    def latest(self) -> VehicleTelemetry | None:
        """The latest telemetry (None before the first position)."""
        if not math.isfinite(self._last_pos_s):
            return None
        lat, lon, alt = self._geo
        return VehicleTelemetry(
            stamp_ns=self._stamp_ns,
            position_map=self._pos_map.copy(),
            velocity_map=self._vel_map.copy(),
            quat_xyzw=self._quat_xyzw.copy(),
            yaw_rad=self._yaw if math.isfinite(self._yaw) else 0.0,
            armed=self._armed,
            in_air=self._in_air,
            landed_state=self._landed,
            flight_mode=self._mode,
            battery_remaining=self._battery,
            latitude_deg=lat,
            longitude_deg=lon,
            altitude_amsl_m=alt,
            health_ok=self._health_ok,
            link_ok=self.link_ok,
            quat_stamp_ns=self._quat_stamp_ns,
        )

    async def telemetry(self, rate_hz: float | None = None) -> AsyncIterator[VehicleTelemetry]:
        """Telemetry snapshots, at most ``rate_hz`` (default: config) — one per position update."""
        period = 1.0 / (rate_hz or self.cfg.telemetry_rate_hz)
        last = -math.inf
        while True:
            async with self._changed:
                await self._changed.wait()
            now = time.monotonic()
            if now - last < period:
                continue
            tel = self.latest()
            if tel is not None:
                last = now
                yield tel

    async def wait_until(self, predicate: Callable[[VehicleTelemetry], bool], timeout_s: float,
                         what: str = "condition") -> VehicleTelemetry:
        """Wait until ``predicate(latest())`` holds; VehicleTimeoutError after ``timeout_s``."""

        def check():
            tel = self.latest()
            return tel if tel is not None and predicate(tel) else None

        async def wait():
            async with self._changed:
                while True:
                    tel = check()
                    if tel is not None:
                        return tel
                    await self._changed.wait()

        try:
            return await asyncio.wait_for(wait(), timeout_s)
        except asyncio.TimeoutError as e:
            tel = self.latest()
            raise VehicleTimeoutError(
                f"{what} not reached within {timeout_s} s (last: "
                f"{'none' if tel is None else f'pos {np.round(tel.position_map, 2)}, mode {tel.flight_mode}, armed {tel.armed}'})"
            ) from e

    async def wait_healthy(self, timeout_s: float | None = None) -> VehicleTelemetry:
        """Wait until the autopilot reports local/global position, home and armable."""
        return await self.wait_until(lambda t: t.health_ok and t.link_ok, timeout_s or self.cfg.health_timeout_s,
                                     "autopilot health")

    # ---- actions ----------------------------------------------------------------------------

    async def _call(self, name: str, fn: Callable[[], Awaitable], fallback_hold: bool = True,
                    sent: dict | None = None, clipped: bool = False) -> CommandResult:
        from mavsdk.asyncio import MavsdkError

        if not self.link_ok or self._action is None:
            self._count("refused_no_link")
            return CommandResult(name, False, sent, clipped, error="autopilot link is down")
        try:
            await asyncio.wait_for(fn(), self.cfg.action_timeout_s)
            return CommandResult(name, True, sent, clipped)
        except (MavsdkError, asyncio.TimeoutError) as e:
            err = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
            self._count(f"error_{name}")
            logger.warning("vehicle: %s failed (%s)%s", name, err, "; falling back to hold" if fallback_hold else "")
            fb = None
            if fallback_hold:
                self._stream = None
                try:
                    await asyncio.wait_for(self._action.hold(), self.cfg.action_timeout_s)
                    fb = "hold"
                except (MavsdkError, asyncio.TimeoutError) as e2:
                    logger.error("vehicle: hold fallback failed too (%s)", e2)
                    fb = "hold failed"
            return CommandResult(name, False, sent, clipped, error=err, fallback=fb)

    async def arm(self) -> CommandResult:
        return await self._call("arm", lambda: self._action.arm(), fallback_hold=False)

    async def disarm(self) -> CommandResult:
        self._stop_stream()
        return await self._call("disarm", lambda: self._action.disarm(), fallback_hold=False)

    async def takeoff(self, alt_m: float) -> CommandResult:
        """Take off to ``alt_m`` above home (clipped to the limits)."""
        lim = self.cfg.limits
        if not math.isfinite(alt_m):
            return CommandResult("takeoff", False, error=f"takeoff altitude {alt_m} is not finite")
        alt = min(max(float(alt_m), lim.min_takeoff_alt_m), lim.max_takeoff_alt_m)
        self._stop_stream()

        async def go():
            await self._action.set_takeoff_altitude(alt)
            await self._action.takeoff()

        return await self._call("takeoff", go, fallback_hold=True, sent={"alt_m": alt}, clipped=alt != alt_m)

    async def hold(self) -> CommandResult:
        self._stop_stream()
        return await self._call("hold", lambda: self._action.hold(), fallback_hold=False)

    async def land(self) -> CommandResult:
        self._stop_stream()
        return await self._call("land", lambda: self._action.land())

    async def return_to_launch(self) -> CommandResult:
        self._stop_stream()
        return await self._call("return_to_launch", lambda: self._action.return_to_launch())

    # ---- offboard ---------------------------------------------------------------------------

    def clip_velocity(self, v_map, yaw_rate_rad_s: float | None) -> tuple[np.ndarray, float | None, bool]:
        """(v_map (3,) clipped, yaw rate clipped, whether anything changed)."""
        lim = self.cfg.limits
        v = np.asarray(v_map, dtype=float).reshape(3)
        out = np.empty(3)
        out[:2] = clip_norm(v[:2], lim.max_xy_speed_m_s)
        out[2] = min(max(v[2], -lim.max_down_speed_m_s), lim.max_up_speed_m_s)
        rate = None
        if yaw_rate_rad_s is not None:
            rate = min(max(float(yaw_rate_rad_s), -lim.max_yaw_rate_rad_s), lim.max_yaw_rate_rad_s)
        changed = not np.allclose(out, v, rtol=0, atol=1e-9) or (rate is not None and rate != yaw_rate_rad_s)
        return out, rate, changed

    def clip_position(self, p_map) -> tuple[np.ndarray, bool]:
        """(p_map (3,) at most max_position_step_m from the current position, whether clipped)."""
        p = np.asarray(p_map, dtype=float).reshape(3)
        cur = self._pos_map
        if not np.all(np.isfinite(cur)):
            return p, False
        step = p - cur
        d = float(np.linalg.norm(step))
        lim = self.cfg.limits.max_position_step_m
        if d <= lim:
            return p, False
        return cur + step * (lim / d), True

    def _current_yaw(self) -> float:
        return self._yaw if math.isfinite(self._yaw) else 0.0

    async def set_velocity(self, v_map, yaw_rad: float | None = None,
                           yaw_rate_rad_s: float | None = None) -> CommandResult:
        """Stream velocity ``v_map`` (3,), m/s, map; yaw: hold ``yaw_rad`` (map), or turn at
        ``yaw_rate_rad_s`` (CCW), or keep the current heading. Non-finite input -> hover (0)."""
        try:
            v = np.asarray(v_map, dtype=float).reshape(3)
        except (TypeError, ValueError):
            v = np.full(3, np.nan)
        bad = (not np.all(np.isfinite(v)) or (yaw_rad is not None and not math.isfinite(yaw_rad))
               or (yaw_rate_rad_s is not None and not math.isfinite(yaw_rate_rad_s)))
        if bad:
            self._count("refused_nonfinite")
            logger.warning("vehicle: non-finite velocity command %s (yaw %s, rate %s): hovering", v_map, yaw_rad,
                           yaw_rate_rad_s)
            v, yaw_rad, yaw_rate_rad_s = np.zeros(3), None, None
        v, rate, clipped = self.clip_velocity(v, yaw_rate_rad_s)
        if yaw_rad is not None:
            yaw, rate = wrap_pi(yaw_rad), None
        else:  # keep (or turn from) the yaw being streamed, else the current heading
            yaw = self._stream.yaw_rad if self._stream is not None else self._current_yaw()
        sent = {"v_map": v.copy(), "yaw_rad": yaw, "yaw_rate_rad_s": rate}
        return await self._start_stream(_Stream("velocity", v, yaw, rate), "set_velocity", sent, clipped or bad)

    async def set_position(self, p_map, yaw_rad: float | None = None) -> CommandResult:
        """Stream position ``p_map`` (3,), m, map (clipped to max_position_step_m from the
        vehicle) with map yaw ``yaw_rad`` (None: keep). Non-finite input -> hold here."""
        try:
            p = np.asarray(p_map, dtype=float).reshape(3)
        except (TypeError, ValueError):
            p = np.full(3, np.nan)
        bad = not np.all(np.isfinite(p)) or (yaw_rad is not None and not math.isfinite(yaw_rad))
        if bad:
            self._count("refused_nonfinite")
            logger.warning("vehicle: non-finite position command %s (yaw %s): holding here", p_map, yaw_rad)
            p, yaw_rad = self._pos_map.copy(), None
            if not np.all(np.isfinite(p)):
                return CommandResult("set_position", False, error="non-finite setpoint and no position yet")
        p, clipped = self.clip_position(p)
        yaw = wrap_pi(yaw_rad) if yaw_rad is not None else (
            self._stream.yaw_rad if self._stream is not None else self._current_yaw())
        sent = {"p_map": p.copy(), "yaw_rad": yaw}
        return await self._start_stream(_Stream("position", p, yaw, None), "set_position", sent, clipped or bad)

    def _setpoint_msg(self, s: _Stream):
        from mavsdk.asyncio.plugins.offboard import PositionNedYaw, VelocityNedYaw

        n = enu_to_ned(s.vec_map)
        yaw_deg = math.degrees(yaw_enu_to_ned(s.yaw_rad))
        if s.kind == "velocity":
            return VelocityNedYaw(float(n[0]), float(n[1]), float(n[2]), yaw_deg)
        return PositionNedYaw(float(n[0]), float(n[1]), float(n[2]), yaw_deg)

    async def _send_setpoint(self, s: _Stream) -> None:
        msg = self._setpoint_msg(s)
        if s.kind == "velocity":
            await self._offboard.set_velocity_ned(msg)
        else:
            await self._offboard.set_position_ned(msg)

    async def _start_stream(self, s: _Stream, name: str, sent: dict, clipped: bool) -> CommandResult:
        if not self.link_ok or self._offboard is None:
            self._count("refused_no_link")
            return CommandResult(name, False, sent, clipped, error="autopilot link is down")
        self._stream = s

        async def ensure_offboard():
            await self._send_setpoint(s)  # a setpoint before starting offboard
            if self._mode != "OFFBOARD":
                await self._offboard.start()

        res = await self._call(name, ensure_offboard, fallback_hold=True, sent=sent, clipped=clipped)
        if res.ok:
            if self._stream_task is None or self._stream_task.done():
                self._stream_task = asyncio.create_task(self._stream_loop(), name="setpoints")
        return res

    def _stop_stream(self) -> None:
        self._stream = None

    async def _stream_loop(self) -> None:
        from mavsdk.asyncio import MavsdkError

        period = 1.0 / self.cfg.setpoint_rate_hz
        next_t = time.monotonic()
        while True:
            s = self._stream
            if s is not None and self.link_ok:
                if s.kind == "velocity" and s.yaw_rate_rad_s is not None:
                    s.yaw_rad = wrap_pi(s.yaw_rad + s.yaw_rate_rad_s * period)
                try:
                    await self._send_setpoint(s)
                    self._count("setpoints_sent")
                except MavsdkError as e:
                    self._count("setpoint_errors")
                    logger.warning("vehicle: setpoint not sent (%s)", e)
            next_t += period
            await asyncio.sleep(max(0.0, next_t - time.monotonic()))  # the stream's own pace
            if next_t < time.monotonic() - 1.0:
                next_t = time.monotonic()


def enu_from_ned_obj(obj, n: str, e: str, d: str) -> np.ndarray:
    """A MAVSDK NED struct (attributes ``n``, ``e``, ``d``) as a map ENU vector (3,)."""
    return ned_to_enu(np.array([float(getattr(obj, n)), float(getattr(obj, e)), float(getattr(obj, d))]))


# --------------------------------------------------------------------------------------------
# Glue for the service shell: mission commands in, mission telemetry out
# --------------------------------------------------------------------------------------------


async def execute(vehicle: VehicleAdapter, cmd) -> CommandResult | None:
    """Carry out one ``services.flight.mission`` command on the vehicle; None for commands that
    are not for the vehicle (RequestTrack, StopTrack, PhaseChanged, Notice)."""
    from . import mission as m

    if isinstance(cmd, m.VelocitySetpoint):
        return await vehicle.set_velocity(cmd.v_map, cmd.yaw_rad, cmd.yaw_rate_rad_s)
    if isinstance(cmd, m.PositionSetpoint):
        return await vehicle.set_position(cmd.p_map, cmd.yaw_rad)
    if isinstance(cmd, m.Arm):
        return await vehicle.arm()
    if isinstance(cmd, m.Takeoff):
        return await vehicle.takeoff(cmd.alt_m)
    if isinstance(cmd, m.Hold):
        return await vehicle.hold()
    if isinstance(cmd, m.Land):
        return await vehicle.land()
    if isinstance(cmd, m.ReturnToLaunch):
        return await vehicle.return_to_launch()
    if isinstance(cmd, m.Disarm):
        return await vehicle.disarm()
    return None


def to_mission_telemetry(tel: VehicleTelemetry, now_s: float):
    """A ``VehicleTelemetry`` as the mission core's ``Telemetry`` event at ``now_s``; its position
    dated by when it arrived (the service polls at its own rate, up to a period later)."""
    from . import mission as m

    landed = tel.landed_state == "ON_GROUND" or (tel.landed_state == "UNKNOWN" and not tel.in_air)
    age_s = min(max((time.time_ns() - tel.stamp_ns) / 1e9, 0.0), 1.0)
    return m.Telemetry(now_s, tel.position_map.copy(), tel.velocity_map.copy(), tel.yaw_rad, tel.armed,
                       tel.in_air, landed, tel.battery_remaining, captured_s=now_s - age_s)
