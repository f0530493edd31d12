"""A PX4-SITL-like MAVLink peer around the multirotor core, for the real MAVSDK to fly.

Three layers:

- frame conversions (the only place in the project where NED appears on the simulator side),
- ``Px4LikeAutopilot``: flight modes, arming, failsafes and navigation like PX4's commander and
  navigator, pure (no sockets, no clock: every call gets the simulated time),
- ``SimVehicleServer``: one UDP socket (pymavlink, MAVLink 2) that sends telemetry to the address
  MAVSDK listens on (``udpin://0.0.0.0:14540`` -> we send to 127.0.0.1:14540, as PX4 SITL does),
  answers commands/parameters and steps the physics in lock-step with ``tick(now_s)``; or in real
  time in its own thread with ``start()``.

Frames
------
- ``map`` (simulator, project-wide): x east, y north, z up. ``body``: FLU.
- MAVLink local NED: x north, y east, z down, with the same origin as ``map``:
  ``ned = (map_y, map_x, -map_z)``. Body FRD: ``frd = (flu_x, -flu_y, -flu_z)``.
- Yaw: map yaw is from east, counter-clockwise; NED yaw (heading) is from north, clockwise:
  ``yaw_ned = pi/2 - yaw_map``.
- Geodetic: ``GeoReference`` gives the latitude/longitude/AMSL altitude of the map origin; a local
  flat-earth (equirectangular) projection converts map metres to degrees (fine over a few km).
- HOME_POSITION is the position at arming (like PX4), ground level at start before that.

What is reported: position and velocity from the GNSS-like estimate (what PX4's EKF would
report), attitude and rates from the truth (an attitude estimate is near truth), HIGHRES_IMU from
the noise-free truth (the realistic IMU is the sensor helper's job). The truth itself goes only
to the caller (``SimVehicleServer.truth()``), never over MAVLink.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import enum
import logging
import math
import signal
import socket
import struct
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Mapping

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from tools.sim.vehicle import (
    ControllerGains,
    GnssNoise,
    MultirotorParams,
    MultirotorSim,
    Setpoint,
    VehicleTruth,
    WindModel,
    rotmat_to_quat,
)

logger = logging.getLogger(__name__)

M = mavlink2  # short alias for constants

EARTH_RADIUS_M = 6378137.0
_T_NED_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
_T_FLU_FRD = np.diag([1.0, -1.0, -1.0])


# --------------------------------------------------------------------------------------------
# Frame conversions
# --------------------------------------------------------------------------------------------


def map_to_ned(v_map: np.ndarray) -> np.ndarray:
    """Vector map (ENU, shape (3,)) -> local NED (shape (3,)); positions share the origin."""
    return np.array([v_map[1], v_map[0], -v_map[2]], dtype=float)


def ned_to_map(v_ned: np.ndarray) -> np.ndarray:
    """Vector local NED (shape (3,)) -> map (ENU, shape (3,))."""
    return np.array([v_ned[1], v_ned[0], -v_ned[2]], dtype=float)


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def yaw_map_to_ned(yaw_map_rad: float) -> float:
    """Map yaw (from east, CCW) -> NED heading (from north, CW), wrapped to [-pi, pi)."""
    return _wrap_pi(math.pi / 2.0 - yaw_map_rad)


def yaw_ned_to_map(yaw_ned_rad: float) -> float:
    """NED heading (from north, CW) -> map yaw (from east, CCW), wrapped to [-pi, pi)."""
    return _wrap_pi(math.pi / 2.0 - yaw_ned_rad)


def rotation_ned_frd(R_map_flu: np.ndarray) -> np.ndarray:
    """Attitude map <- body FLU (3, 3) -> attitude NED <- body FRD (3, 3)."""
    return _T_NED_ENU @ R_map_flu @ _T_FLU_FRD


def euler_zyx(R: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) rad, aerospace ZYX convention, of a rotation (3, 3) NED <- FRD."""
    pitch = -math.asin(max(-1.0, min(1.0, float(R[2, 0]))))
    roll = math.atan2(float(R[2, 1]), float(R[2, 2]))
    yaw = math.atan2(float(R[1, 0]), float(R[0, 0]))
    return roll, pitch, yaw


def quat_wxyz(R: np.ndarray) -> list[float]:
    """Unit quaternion (w, x, y, z) of a rotation (3, 3), MAVLink order."""
    x, y, z, w = rotmat_to_quat(R)
    return [float(w), float(x), float(y), float(z)]


@dataclass(frozen=True)
class GeoReference:
    """Geodetic position of the map origin. Defaults: PX4 SITL's default home (Zurich)."""

    lat_deg: float = 47.397742
    lon_deg: float = 8.545594
    alt_amsl_m: float = 488.0

    def to_geodetic(self, pos_map_m: np.ndarray) -> tuple[float, float, float]:
        """pos_map_m: shape (3,), m, map -> (lat_deg, lon_deg, alt_amsl_m)."""
        lat = self.lat_deg + math.degrees(float(pos_map_m[1]) / EARTH_RADIUS_M)
        lon = self.lon_deg + math.degrees(
            float(pos_map_m[0]) / (EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg)))
        )
        return lat, lon, self.alt_amsl_m + float(pos_map_m[2])

    def to_map(self, lat_deg: float, lon_deg: float, alt_amsl_m: float) -> np.ndarray:
        """(lat_deg, lon_deg, alt_amsl_m) -> shape (3,), m, map."""
        north = math.radians(lat_deg - self.lat_deg) * EARTH_RADIUS_M
        east = math.radians(lon_deg - self.lon_deg) * EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg))
        return np.array([east, north, alt_amsl_m - self.alt_amsl_m])


# --------------------------------------------------------------------------------------------
# PX4 modes
# --------------------------------------------------------------------------------------------


class Px4MainMode(enum.IntEnum):
    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7
    RATTITUDE = 8


class Px4AutoSubMode(enum.IntEnum):
    READY = 1
    TAKEOFF = 2
    LOITER = 3
    MISSION = 4
    RTL = 5
    LAND = 6
    FOLLOW_TARGET = 8
    PRECLAND = 9


class FlightMode(enum.Enum):
    """The PX4 modes this simulator flies, with their (main, sub) custom mode."""

    HOLD = (Px4MainMode.AUTO, Px4AutoSubMode.LOITER)
    TAKEOFF = (Px4MainMode.AUTO, Px4AutoSubMode.TAKEOFF)
    LAND = (Px4MainMode.AUTO, Px4AutoSubMode.LAND)
    RTL = (Px4MainMode.AUTO, Px4AutoSubMode.RTL)
    OFFBOARD = (Px4MainMode.OFFBOARD, 0)

    @property
    def custom_mode(self) -> int:
        return px4_custom_mode(int(self.value[0]), int(self.value[1]))


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """PX4 custom_mode word: bytes (reserved, reserved, main_mode, sub_mode), little endian."""
    return ((int(main_mode) & 0xFF) << 16) | ((int(sub_mode) & 0xFF) << 24)


def decode_px4_custom_mode(custom_mode: int) -> tuple[int, int]:
    """(main_mode, sub_mode) of a PX4 custom_mode word."""
    return (int(custom_mode) >> 16) & 0xFF, (int(custom_mode) >> 24) & 0xFF


# --------------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------------

_REAL32 = M.MAV_PARAM_TYPE_REAL32
_INT32 = M.MAV_PARAM_TYPE_INT32


def _default_params(gains: ControllerGains) -> dict[str, tuple[float, int]]:
    """PX4 parameter defaults (name -> (value, MAV_PARAM_TYPE)); controller ones from ``gains``."""
    return {
        "MIS_TAKEOFF_ALT": (2.5, _REAL32),
        "MPC_TKO_SPEED": (1.5, _REAL32),
        "MPC_LAND_SPEED": (0.7, _REAL32),
        "MPC_LAND_ALT1": (10.0, _REAL32),
        "MPC_LAND_ALT2": (5.0, _REAL32),
        "MPC_XY_CRUISE": (5.0, _REAL32),
        "MPC_XY_VEL_MAX": (gains.xy_vel_max_m_s, _REAL32),
        "MPC_Z_VEL_MAX_UP": (gains.z_vel_max_up_m_s, _REAL32),
        "MPC_Z_VEL_MAX_DN": (gains.z_vel_max_dn_m_s, _REAL32),
        "MPC_TILTMAX_AIR": (math.degrees(gains.tilt_max_rad), _REAL32),
        "MPC_ACC_HOR_MAX": (gains.xy_acc_max_m_s2, _REAL32),
        "MPC_XY_P": (gains.xy_pos_p, _REAL32),
        "MPC_Z_P": (gains.z_pos_p, _REAL32),
        "MPC_XY_VEL_P_ACC": (gains.xy_vel_p, _REAL32),
        "MPC_XY_VEL_I_ACC": (gains.xy_vel_i, _REAL32),
        "MPC_XY_VEL_D_ACC": (gains.xy_vel_d, _REAL32),
        "MPC_Z_VEL_P_ACC": (gains.z_vel_p, _REAL32),
        "MPC_Z_VEL_I_ACC": (gains.z_vel_i, _REAL32),
        "MPC_Z_VEL_D_ACC": (gains.z_vel_d, _REAL32),
        "RTL_RETURN_ALT": (30.0, _REAL32),
        "NAV_ACC_RAD": (1.0, _REAL32),
        "COM_OF_LOSS_T": (1.0, _REAL32),
        "COM_DISARM_LAND": (2.0, _REAL32),
        "COM_DISARM_PRFLT": (10.0, _REAL32),
        # Simulator-only: time in the offboard-loss hold before landing (<= 0: never land).
        "SIM_OBL_LAND_T": (5.0, _REAL32),
        "MAV_SYS_ID": (1, _INT32),
        "SYS_AUTOSTART": (4001, _INT32),
    }


def _param_to_wire(value: float, ptype: int) -> float:
    """PX4 'bytewise' encoding: integer parameters travel as their bytes in the float field."""
    if ptype == _INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def _param_from_wire(value: float, ptype: int) -> float:
    if ptype in (_INT32, M.MAV_PARAM_TYPE_UINT32):
        return float(struct.unpack("<i", struct.pack("<f", value))[0])
    return float(value)


class ParamStore:
    """Name -> (value, MAV_PARAM_TYPE), ordered; index is the position in sorted order."""

    def __init__(
        self, defaults: Mapping[str, tuple[float, int]], overrides: Mapping[str, float] | None = None
    ):
        self._values: dict[str, list] = {k: [float(v), t] for k, (v, t) in defaults.items()}
        for k, v in (overrides or {}).items():
            if k not in self._values:
                raise KeyError(f"unknown parameter override {k!r}")
            self._values[k][0] = float(v)
        self.names = sorted(self._values)

    def __getitem__(self, name: str) -> float:
        return self._values[name][0]

    def __contains__(self, name: str) -> bool:
        return name in self._values

    def get(self, name: str) -> tuple[float, int, int] | None:
        """(value, type, index) or None."""
        if name not in self._values:
            return None
        v, t = self._values[name]
        return v, t, self.names.index(name)

    def set(self, name: str, value: float) -> bool:
        if name not in self._values or not math.isfinite(value):
            return False
        t = self._values[name][1]
        self._values[name][0] = float(round(value)) if t == _INT32 else float(value)
        return True


# --------------------------------------------------------------------------------------------
# Autopilot (commander + navigator, pure)
# --------------------------------------------------------------------------------------------


class Px4LikeAutopilot:
    """Arming, modes, takeoff/land/hold/RTL/offboard and failsafes, PX4-like.

    It navigates on the vehicle's estimate (``sim.estimate()``); only the landing slowdown uses
    the true height above ground, as a stand-in for a downward range finder.
    All ``now_s`` arguments are simulated seconds (``sim.time_s``).
    """

    def __init__(
        self, sim: MultirotorSim, geo: GeoReference, params: Mapping[str, float] | None = None
    ) -> None:
        self.sim = sim
        self.geo = geo
        self.params = ParamStore(_default_params(sim.gains), params)
        self._apply_gain_params()
        self.mode = FlightMode.HOLD
        self.armed = False
        self.landed = True
        self.mode_log: list[tuple[float, FlightMode, np.ndarray]] = [(sim.time_s, self.mode, sim.pos.copy())]
        self.statustext: collections.deque[tuple[int, str]] = collections.deque(maxlen=32)
        est = sim.estimate()
        self.home_map_m = est.position_map_m.copy()  # vehicle origin at rest, as PX4's home
        self.home_set_s = sim.time_s
        self.cruise_speed_m_s = math.nan
        self._sp_times: collections.deque[float] = collections.deque(maxlen=8)
        self._offboard_sp: Setpoint | None = None
        self._failsafe_hold_since: float | None = None
        self._armed_since = 0.0
        self._landed_since: float | None = sim.time_s
        self._took_off_since_arming = False
        self._target_map_m = sim.pos.copy()
        self._target_yaw = sim.yaw_rad
        self._rtl_phase = "climb"
        self.events_changed = False  # set when mode/arming/landed state changed (for immediate sends)
        self._last_landed_state = self.landed_state
        self._hold_here(sim.time_s)

    # ---- parameters -------------------------------------------------------------------------

    def set_param(self, name: str, value: float) -> bool:
        ok = self.params.set(name, value)
        if ok and name.startswith("MPC_"):
            self._apply_gain_params()
        return ok

    def _apply_gain_params(self) -> None:
        p = self.params
        g = dataclasses.replace(
            self.sim.gains,
            xy_vel_max_m_s=p["MPC_XY_VEL_MAX"],
            z_vel_max_up_m_s=p["MPC_Z_VEL_MAX_UP"],
            z_vel_max_dn_m_s=p["MPC_Z_VEL_MAX_DN"],
            tilt_max_rad=math.radians(p["MPC_TILTMAX_AIR"]),
            xy_acc_max_m_s2=p["MPC_ACC_HOR_MAX"],
            xy_pos_p=p["MPC_XY_P"],
            z_pos_p=p["MPC_Z_P"],
            xy_vel_p=p["MPC_XY_VEL_P_ACC"],
            xy_vel_i=p["MPC_XY_VEL_I_ACC"],
            xy_vel_d=p["MPC_XY_VEL_D_ACC"],
            z_vel_p=p["MPC_Z_VEL_P_ACC"],
            z_vel_i=p["MPC_Z_VEL_I_ACC"],
            z_vel_d=p["MPC_Z_VEL_D_ACC"],
        )
        self.sim.set_gains(g)

    # ---- state ------------------------------------------------------------------------------

    @property
    def landed_state(self) -> int:
        """MAV_LANDED_STATE_* for EXTENDED_SYS_STATE."""
        if self.landed:
            return M.MAV_LANDED_STATE_ON_GROUND
        if self.mode is FlightMode.TAKEOFF:
            return M.MAV_LANDED_STATE_TAKEOFF
        if self.mode is FlightMode.LAND or (self.mode is FlightMode.RTL and self._rtl_phase == "land"):
            return M.MAV_LANDED_STATE_LANDING
        return M.MAV_LANDED_STATE_IN_AIR

    def _say(self, severity: int, text: str) -> None:
        logger.info("autopilot: %s", text)
        self.statustext.append((severity, text[:50]))

    def _set_mode(self, mode: FlightMode, now_s: float, reason: str = "") -> None:
        if mode is not self.mode:
            logger.info("mode %s -> %s%s", self.mode.name, mode.name, f" ({reason})" if reason else "")
            self.mode = mode
            self.mode_log.append((now_s, mode, self.sim.pos.copy()))
            self.events_changed = True
        self._failsafe_hold_since = None

    def _est(self) -> tuple[np.ndarray, np.ndarray]:
        e = self.sim.estimate()
        return e.position_map_m, e.velocity_map_m_s

    def _hold_here(self, now_s: float, position_map_m: np.ndarray | None = None) -> None:
        pos, _ = self._est()
        self._target_map_m = (
            pos.copy() if position_map_m is None else np.asarray(position_map_m, dtype=float).copy()
        )
        self._target_yaw = self.sim.yaw_rad

    # ---- commands (return MAV_RESULT_*) ---------------------------------------------------

    def arm(self, arm: bool, force: bool, now_s: float) -> int:
        if arm:
            if self.armed:
                return M.MAV_RESULT_ACCEPTED
            if not self.landed and not force:
                self._say(M.MAV_SEVERITY_CRITICAL, "Arming denied: not landed")
                return M.MAV_RESULT_DENIED
            if self.mode is FlightMode.OFFBOARD and not self.offboard_available(now_s):
                self._say(M.MAV_SEVERITY_CRITICAL, "Arming denied: no offboard signal")
                return M.MAV_RESULT_DENIED
            if self.mode in (FlightMode.LAND, FlightMode.RTL, FlightMode.TAKEOFF):
                self._set_mode(FlightMode.HOLD, now_s, "arming")
            self.armed = True
            self.sim.set_armed(True)
            self._armed_since = now_s
            self._took_off_since_arming = False
            pos, _ = self._est()
            self.home_map_m = pos.copy()
            self.home_set_s = now_s
            self._hold_here(now_s)
            self.events_changed = True
            self._say(M.MAV_SEVERITY_INFO, "Armed by external command")
            return M.MAV_RESULT_ACCEPTED
        if not self.armed:
            return M.MAV_RESULT_ACCEPTED
        if not self.landed and not force:
            self._say(M.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
            return M.MAV_RESULT_DENIED
        self._disarm(now_s, "external command")
        return M.MAV_RESULT_ACCEPTED

    def _disarm(self, now_s: float, why: str) -> None:
        self.armed = False
        self.sim.set_armed(False)
        self.events_changed = True
        self._say(M.MAV_SEVERITY_INFO, f"Disarmed by {why}")

    def takeoff(self, alt_amsl_m: float, now_s: float) -> int:
        if not self.armed:
            self._say(M.MAV_SEVERITY_CRITICAL, "Takeoff denied: disarmed")
            return M.MAV_RESULT_DENIED
        pos, _ = self._est()
        if math.isfinite(alt_amsl_m):
            z = alt_amsl_m - self.geo.alt_amsl_m
        else:
            z = self.home_map_m[2] + self.params["MIS_TAKEOFF_ALT"]
        self._target_map_m = np.array([pos[0], pos[1], z])
        self._target_yaw = self.sim.yaw_rad
        self._set_mode(FlightMode.TAKEOFF, now_s)
        return M.MAV_RESULT_ACCEPTED

    def land(self, now_s: float) -> int:
        self._hold_here(now_s)
        self._set_mode(FlightMode.LAND, now_s)
        return M.MAV_RESULT_ACCEPTED

    def hold(self, now_s: float) -> int:
        if self.mode is not FlightMode.HOLD:
            self._hold_here(now_s)
        self._set_mode(FlightMode.HOLD, now_s)
        return M.MAV_RESULT_ACCEPTED

    def rtl(self, now_s: float) -> int:
        self._rtl_phase = "climb"
        self._hold_here(now_s)
        self._set_mode(FlightMode.RTL, now_s)
        return M.MAV_RESULT_ACCEPTED

    def reposition(self, target_map_m: np.ndarray, yaw_map_rad: float, speed_m_s: float, now_s: float) -> int:
        """Go to ``target_map_m`` (shape (3,), m, map; NaN components: keep) in HOLD."""
        if self.landed or not self.armed:
            return M.MAV_RESULT_TEMPORARILY_REJECTED
        pos, _ = self._est()
        tgt = np.where(np.isfinite(target_map_m), target_map_m, pos)
        self._set_mode(FlightMode.HOLD, now_s)
        self._target_map_m = tgt
        if math.isfinite(yaw_map_rad):
            self._target_yaw = yaw_map_rad
        if math.isfinite(speed_m_s) and speed_m_s > 0:
            self.cruise_speed_m_s = speed_m_s
        return M.MAV_RESULT_ACCEPTED

    def set_speed(self, speed_m_s: float) -> int:
        if not (math.isfinite(speed_m_s) and speed_m_s > 0):
            return M.MAV_RESULT_DENIED
        self.cruise_speed_m_s = speed_m_s
        return M.MAV_RESULT_ACCEPTED

    def set_mode_px4(self, main_mode: int, sub_mode: int, now_s: float) -> int:
        """MAV_CMD_DO_SET_MODE with a PX4 custom mode."""
        if main_mode == Px4MainMode.AUTO:
            if sub_mode in (Px4AutoSubMode.LOITER, Px4AutoSubMode.READY):
                return self.hold(now_s)
            if sub_mode == Px4AutoSubMode.LAND:
                return self.land(now_s)
            if sub_mode == Px4AutoSubMode.RTL:
                return self.rtl(now_s)
            if sub_mode == Px4AutoSubMode.TAKEOFF:
                return self.takeoff(math.nan, now_s)
            self._say(M.MAV_SEVERITY_CRITICAL, "Mode switch denied (no mission/target)")
            return M.MAV_RESULT_TEMPORARILY_REJECTED
        if main_mode == Px4MainMode.OFFBOARD:
            if not self.offboard_available(now_s):
                self._say(M.MAV_SEVERITY_CRITICAL, "Switching to Offboard is currently not available")
                return M.MAV_RESULT_TEMPORARILY_REJECTED
            self._set_mode(FlightMode.OFFBOARD, now_s)
            return M.MAV_RESULT_ACCEPTED
        if main_mode in (
            Px4MainMode.MANUAL,
            Px4MainMode.ALTCTL,
            Px4MainMode.POSCTL,
            Px4MainMode.ACRO,
            Px4MainMode.STABILIZED,
            Px4MainMode.RATTITUDE,
        ):
            self._say(M.MAV_SEVERITY_CRITICAL, "Mode switch denied: no RC")
            return M.MAV_RESULT_TEMPORARILY_REJECTED
        return M.MAV_RESULT_DENIED

    # ---- offboard ---------------------------------------------------------------------------

    def offboard_setpoint(self, sp: Setpoint, now_s: float) -> None:
        """A (validated) offboard setpoint in map frame arrived."""
        self._offboard_sp = sp
        self._sp_times.append(now_s)

    def offboard_available(self, now_s: float) -> bool:
        """Setpoints are streaming at >= 2 Hz: the latest is younger than 0.5 s (and younger than
        COM_OF_LOSS_T), and the recent ones (last second) came at least every 0.5 s on average."""
        if not self._sp_times:
            return False
        age = now_s - self._sp_times[-1]
        if age > min(0.5, self.params["COM_OF_LOSS_T"]):
            return False
        recent = [t for t in self._sp_times if now_s - t <= 1.0]
        if len(recent) >= 2:
            return (recent[-1] - recent[0]) / (len(recent) - 1) <= 0.5
        return True

    # ---- periodic update (call once per physics step, before ``sim.step``) --------------------

    def update(self, now_s: float) -> None:
        sim = self.sim
        # Land detector.
        if not sim.on_ground:
            if self.landed:
                self.landed = False
                self._landed_since = None
                self._took_off_since_arming = self._took_off_since_arming or self.armed
                self.events_changed = True
        elif not self.landed and sim.ground_contact_s >= 0.3:
            self.landed = True
            self._landed_since = now_s
            self.events_changed = True
            self._say(M.MAV_SEVERITY_INFO, "Landing detected")
        if self.landed and self._landed_since is None:
            self._landed_since = now_s

        # Auto-disarm.
        if self.armed and self.landed:
            if self._took_off_since_arming:
                t = self.params["COM_DISARM_LAND"]
                if t > 0 and now_s - max(self._landed_since, self._armed_since) >= t:
                    self._disarm(now_s, "auto disarm (landed)")
            else:
                t = self.params["COM_DISARM_PRFLT"]
                if t > 0 and self.mode is not FlightMode.TAKEOFF and now_s - self._armed_since >= t:
                    self._disarm(now_s, "auto disarm (no takeoff)")

        # Offboard loss failsafe: hold, then land.
        if self.mode is FlightMode.OFFBOARD:
            last = self._sp_times[-1] if self._sp_times else -math.inf
            if now_s - last > self.params["COM_OF_LOSS_T"]:
                self._say(M.MAV_SEVERITY_WARNING, "Failsafe: offboard lost, holding")
                self._hold_here(now_s)
                self._set_mode(FlightMode.HOLD, now_s, "offboard loss")
                self._failsafe_hold_since = now_s
        elif self.mode is FlightMode.HOLD and self._failsafe_hold_since is not None:
            t = self.params["SIM_OBL_LAND_T"]
            if t > 0 and now_s - self._failsafe_hold_since >= t and not self.landed:
                self._say(M.MAV_SEVERITY_WARNING, "Failsafe: offboard still lost, landing")
                self.land(now_s)

        self._navigate(now_s)
        ls = self.landed_state
        if ls != self._last_landed_state:
            self._last_landed_state = ls
            self.events_changed = True

    def _navigate(self, now_s: float) -> None:
        sim, p = self.sim, self.params
        pos, vel = self._est()
        cruise = self.cruise_speed_m_s if math.isfinite(self.cruise_speed_m_s) else p["MPC_XY_CRUISE"]
        if self.mode is FlightMode.HOLD and self.landed:
            # landed in hold: stay on the ground at idle (no hopping on estimate drift)
            sim.set_setpoint(Setpoint(velocity_map_m_s=np.array([0.0, 0.0, -0.5])))
        elif self.mode is FlightMode.HOLD:
            sim.set_setpoint(
                Setpoint(
                    position_map_m=self._target_map_m.copy(),
                    yaw_rad=self._target_yaw,
                    max_speed_xy_m_s=cruise,
                )
            )
        elif self.mode is FlightMode.TAKEOFF:
            sim.set_setpoint(
                Setpoint(
                    position_map_m=self._target_map_m.copy(),
                    yaw_rad=self._target_yaw,
                    max_speed_up_m_s=p["MPC_TKO_SPEED"],
                )
            )
            if self.armed and not self.landed and abs(pos[2] - self._target_map_m[2]) < 0.25:
                self._set_mode(FlightMode.HOLD, now_s, "takeoff done")
        elif self.mode is FlightMode.LAND:
            self._land_setpoint()
        elif self.mode is FlightMode.RTL:
            if self.landed:
                sim.set_setpoint(Setpoint(velocity_map_m_s=np.array([0.0, 0.0, -0.5])))
                return
            z_ret = max(self.home_map_m[2] + p["RTL_RETURN_ALT"], self._target_map_m[2])
            if self._rtl_phase == "climb":
                sim.set_setpoint(
                    Setpoint(
                        position_map_m=np.array([self._target_map_m[0], self._target_map_m[1], z_ret]),
                        yaw_rad=self._target_yaw,
                    )
                )
                if pos[2] >= z_ret - 0.5:
                    self._rtl_phase = "return"
                    self._say(M.MAV_SEVERITY_INFO, "RTL: returning")
            elif self._rtl_phase == "return":
                tgt = np.array([self.home_map_m[0], self.home_map_m[1], z_ret])
                sim.set_setpoint(
                    Setpoint(position_map_m=tgt, yaw_rad=self._target_yaw, max_speed_xy_m_s=cruise)
                )
                if (
                    math.hypot(*(pos[:2] - tgt[:2])) < min(p["NAV_ACC_RAD"], 1.0)
                    and math.hypot(*vel[:2]) < 0.5
                ):
                    self._rtl_phase = "land"
                    self._target_map_m = tgt
                    self.events_changed = True
                    self._say(M.MAV_SEVERITY_INFO, "RTL: landing")
            else:
                self._land_setpoint()
        elif self.mode is FlightMode.OFFBOARD:
            if self._offboard_sp is not None:
                sim.set_setpoint(self._offboard_sp)
            else:
                sim.set_setpoint(Setpoint(velocity_map_m_s=np.zeros(3)))

    def _land_setpoint(self) -> None:
        p = self.params
        agl = self.sim.height_above_ground_m()  # stand-in for a downward range finder
        v_fast, v_slow = p["MPC_Z_VEL_MAX_DN"], p["MPC_LAND_SPEED"]
        a1, a2 = p["MPC_LAND_ALT1"], p["MPC_LAND_ALT2"]
        if agl >= a1:
            v = v_fast
        elif agl <= a2 or a1 <= a2:
            v = v_slow
        else:
            v = v_slow + (v_fast - v_slow) * (agl - a2) / (a1 - a2)
        v = min(v, v_fast)
        self.sim.set_setpoint(
            Setpoint(
                position_map_m=np.array([self._target_map_m[0], self._target_map_m[1], np.nan]),
                velocity_map_m_s=np.array([np.nan, np.nan, -v]),
                yaw_rad=self._target_yaw,
            )
        )


# --------------------------------------------------------------------------------------------
# Battery
# --------------------------------------------------------------------------------------------


class BatteryModel:
    """Simple LiPo: current = idle + k * (thrust fraction)^1.5; voltage sags with charge and load."""

    def __init__(
        self,
        capacity_mah: float = 5000.0,
        cells: int = 4,
        idle_current_a: float = 0.6,
        full_thrust_current_a: float = 60.0,
        internal_resistance_ohm: float = 0.03,
    ) -> None:
        self.capacity_mah = capacity_mah
        self.cells = cells
        self.idle_current_a = idle_current_a
        self.full_thrust_current_a = full_thrust_current_a
        self.r_ohm = internal_resistance_ohm
        self.consumed_mah = 0.0
        self.current_a = idle_current_a

    def step(self, dt_s: float, thrust_frac: float) -> None:
        self.current_a = self.idle_current_a + self.full_thrust_current_a * max(0.0, thrust_frac) ** 1.5
        self.consumed_mah += self.current_a * dt_s / 3.6

    @property
    def remaining_frac(self) -> float:
        return max(0.0, 1.0 - self.consumed_mah / self.capacity_mah)

    @property
    def voltage_v(self) -> float:
        return self.cells * (3.5 + 0.7 * self.remaining_frac) - self.r_ohm * self.current_a


# --------------------------------------------------------------------------------------------
# Server
# --------------------------------------------------------------------------------------------

_DEFAULT_RATES_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 2.0,
    "ATTITUDE": 50.0,
    "ATTITUDE_QUATERNION": 50.0,
    "LOCAL_POSITION_NED": 30.0,
    "ODOMETRY": 30.0,
    "GLOBAL_POSITION_INT": 30.0,
    "GPS_RAW_INT": 5.0,
    "HOME_POSITION": 0.5,
    "EXTENDED_SYS_STATE": 5.0,
    "HIGHRES_IMU": 50.0,
    "BATTERY_STATUS": 1.0,
    "ALTITUDE": 10.0,
    "VFR_HUD": 4.0,
}

_MSG_IDS: dict[str, int] = {
    "HEARTBEAT": M.MAVLINK_MSG_ID_HEARTBEAT,
    "SYS_STATUS": M.MAVLINK_MSG_ID_SYS_STATUS,
    "ATTITUDE": M.MAVLINK_MSG_ID_ATTITUDE,
    "ATTITUDE_QUATERNION": M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    "LOCAL_POSITION_NED": M.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    "ODOMETRY": M.MAVLINK_MSG_ID_ODOMETRY,
    "GLOBAL_POSITION_INT": M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    "GPS_RAW_INT": M.MAVLINK_MSG_ID_GPS_RAW_INT,
    "HOME_POSITION": M.MAVLINK_MSG_ID_HOME_POSITION,
    "EXTENDED_SYS_STATE": M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    "HIGHRES_IMU": M.MAVLINK_MSG_ID_HIGHRES_IMU,
    "BATTERY_STATUS": M.MAVLINK_MSG_ID_BATTERY_STATUS,
    "ALTITUDE": M.MAVLINK_MSG_ID_ALTITUDE,
    "VFR_HUD": M.MAVLINK_MSG_ID_VFR_HUD,
    "AUTOPILOT_VERSION": M.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
}
_NAME_OF_ID = {v: k for k, v in _MSG_IDS.items()}

_SENSORS = (
    M.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | M.MAV_SYS_STATUS_SENSOR_3D_MAG
    | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | M.MAV_SYS_STATUS_SENSOR_GPS
    | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | M.MAV_SYS_STATUS_AHRS
    | M.MAV_SYS_STATUS_SENSOR_BATTERY
    | M.MAV_SYS_STATUS_PREARM_CHECK
)

_CAPABILITIES = (
    M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
)

# SET_POSITION_TARGET_LOCAL_NED type_mask bits (POSITION_TARGET_TYPEMASK)
_IGN_POS = 0b111
_IGN_VEL = 0b111 << 3
_IGN_ACC = 0b111 << 6
_FORCE = 1 << 9
_IGN_YAW = 1 << 10
_IGN_YAW_RATE = 1 << 11

_MAG_FIELD_NED_GAUSS = np.array([0.21, 0.015, 0.43])  # roughly central Europe


@dataclass
class ServerConfig:
    """Where to talk and how. ``target_*``: where MAVSDK listens (PX4 SITL: 127.0.0.1:14540);
    ``bind_*``: our own socket (0 = any free port). ``params``: PX4 parameter overrides by name;
    ``stream_rates_hz``: telemetry rate overrides by message name (0 disables)."""

    target_host: str = "127.0.0.1"
    target_port: int = 14540
    bind_host: str = "0.0.0.0"
    bind_port: int = 0
    system_id: int = 1
    component_id: int = 1
    physics_rate_hz: float = 250.0
    geo: GeoReference = field(default_factory=GeoReference)
    params: dict[str, float] = field(default_factory=dict)
    stream_rates_hz: dict[str, float] = field(default_factory=dict)
    max_catchup_s: float = 0.25
    battery_capacity_mah: float = 5000.0


class SimVehicleServer:
    """The simulated vehicle as a MAVLink autopilot on UDP.

    Drive it either with ``start()`` (own thread, real time) or by calling ``tick(now_s)`` with a
    monotonic time from your own loop (after ``open()``). Both are thread-safe against
    ``truth()``/``estimate()`` readers.

    step_callback: called after every physics step with the ``VehicleTruth`` (keep it cheap).
    """

    @property
    def time_offset_s(self) -> float:
        """The tick clock's reading (``now_s``) at physics time 0: physics time t happened at
        ``t + time_offset_s`` on that clock. It grows by what a lag skip skipped."""
        return 0.0 if self._t0 is None else float(self._t0)

    def __init__(
        self,
        sim: MultirotorSim,
        config: ServerConfig | None = None,
        step_callback: Callable[[VehicleTruth], None] | None = None,
    ) -> None:
        self.sim = sim
        self.config = config or ServerConfig()
        self.autopilot = Px4LikeAutopilot(sim, self.config.geo, self.config.params)
        self.battery = BatteryModel(capacity_mah=self.config.battery_capacity_mah)
        self.step_callback = step_callback
        self.dt_s = 1.0 / self.config.physics_rate_hz
        self._mav = M.MAVLink(None, srcSystem=self.config.system_id, srcComponent=self.config.component_id)
        self._mav.robust_parsing = True
        self._sock: socket.socket | None = None
        self._target = (self.config.target_host, int(self.config.target_port))
        self._lock = threading.RLock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._t0: float | None = None
        self._rates = dict(_DEFAULT_RATES_HZ)
        for k, v in self.config.stream_rates_hz.items():
            if k not in self._rates:
                raise KeyError(f"unknown stream {k!r}; known: {sorted(self._rates)}")
            self._rates[k] = float(v)
        self._next_due: dict[str, float] = {k: 0.0 for k in self._rates}
        self.stats: collections.Counter[str] = collections.Counter()
        self._logged_kinds: set[str] = set()
        self._last_peer: tuple[str, int] | None = None

    # ---- lifecycle --------------------------------------------------------------------------

    def open(self) -> None:
        """Bind the UDP socket (idempotent)."""
        if self._sock is not None:
            return
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((self.config.bind_host, int(self.config.bind_port)))
        s.setblocking(False)
        self._sock = s
        logger.info("sim vehicle: bound %s, sending to %s:%d", s.getsockname(), *self._target)

    @property
    def local_address(self) -> tuple[str, int]:
        self.open()
        return self._sock.getsockname()

    def start(self) -> None:
        """Open and run physics + MAVLink in real time in a background thread."""
        self.open()
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="sim-vehicle", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread (if any) and close the socket."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> "SimVehicleServer":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.tick(time.monotonic())
            except Exception:  # keep the vehicle alive; a bug shows in the log, counted
                self.stats["tick_errors"] += 1
                logger.exception("sim vehicle tick failed")
            self._stop.wait(self.dt_s * 0.5)

    # ---- reads for the runner ---------------------------------------------------------------

    def truth(self) -> VehicleTruth:
        with self._lock:
            return self.sim.truth()

    def estimate(self):
        with self._lock:
            return self.sim.estimate()

    @property
    def mode(self) -> FlightMode:
        return self.autopilot.mode

    # ---- time -------------------------------------------------------------------------------

    def tick(self, now_s: float) -> int:
        """Receive and handle MAVLink, advance physics to ``now_s`` (monotonic seconds; the first
        call fixes the epoch) in fixed steps, send what is due. Returns the number of steps."""
        with self._lock:
            self.open()
            if self._t0 is None:
                self._t0 = now_s - self.sim.time_s
            self._receive()
            target = now_s - self._t0
            lag = target - self.sim.time_s
            if lag > self.config.max_catchup_s:
                skipped = lag - self.config.max_catchup_s
                self._t0 += skipped
                target -= skipped
                self.stats["lag_skips"] += 1
                if self.stats["lag_skips"] in (1, 10, 100, 1000):
                    logger.warning(
                        "sim vehicle fell %.3f s behind real time; skipping (count %d)",
                        skipped,
                        self.stats["lag_skips"],
                    )
            n = 0
            while self.sim.time_s + self.dt_s <= target + 1e-9:
                self.autopilot.update(self.sim.time_s)
                self.sim.step(self.dt_s)
                self.battery.step(self.dt_s, self.sim.thrust_n / self.sim.params.max_thrust_n)
                if self.step_callback is not None:
                    self.step_callback(self.sim.truth())
                n += 1
            self._send_due()
            return n

    # ---- sending ----------------------------------------------------------------------------

    def _send(self, msg, addr: tuple[str, int] | None = None) -> None:
        if self._sock is None:
            return
        try:
            self._sock.sendto(msg.pack(self._mav), addr or self._target)
            self.stats["tx"] += 1
        except OSError as e:  # e.g. ICMP port unreachable before MAVSDK listens
            self.stats["tx_errors"] += 1
            if "tx" not in self._logged_kinds:
                self._logged_kinds.add("tx")
                logger.debug("send failed: %s", e)

    def _send_due(self) -> None:
        t = self.sim.time_s
        ap = self.autopilot
        if ap.events_changed:
            ap.events_changed = False
            self._send(self._msg_heartbeat())
            self._send(self._msg_extended_sys_state())
        while ap.statustext:
            sev, text = ap.statustext.popleft()
            self._send(self._mav.statustext_encode(sev, text.encode()))
        for name, rate in self._rates.items():
            if rate <= 0.0 or t < self._next_due[name]:
                continue
            self._next_due[name] = max(self._next_due[name] + 1.0 / rate, t)
            self._send(self._build(name))

    def _build(self, name: str):
        return getattr(self, "_msg_" + name.lower())()

    def _boot_ms(self) -> int:
        return int(self.sim.time_s * 1000.0) & 0xFFFFFFFF

    def _boot_us(self) -> int:
        return int(self.sim.time_s * 1e6)

    def _msg_heartbeat(self):
        ap = self.autopilot
        base = (
            M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            | M.MAV_MODE_FLAG_STABILIZE_ENABLED
            | M.MAV_MODE_FLAG_GUIDED_ENABLED
        )
        if ap.mode is not FlightMode.OFFBOARD:
            base |= M.MAV_MODE_FLAG_AUTO_ENABLED
        if ap.armed:
            base |= M.MAV_MODE_FLAG_SAFETY_ARMED
        state = M.MAV_STATE_ACTIVE if ap.armed else M.MAV_STATE_STANDBY
        return self._mav.heartbeat_encode(
            M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, base, ap.mode.custom_mode, state, 3
        )

    def _msg_sys_status(self):
        health = _SENSORS
        if not self.autopilot.landed and not self.autopilot.armed:
            health &= ~M.MAV_SYS_STATUS_PREARM_CHECK
        b = self.battery
        return self._mav.sys_status_encode(
            _SENSORS,
            _SENSORS,
            health,
            250,
            int(b.voltage_v * 1000),
            int(b.current_a * 100),
            int(round(b.remaining_frac * 100)),
            0,
            0,
            0,
            0,
            0,
            0,
        )

    def _attitude_ned(self) -> tuple[np.ndarray, np.ndarray]:
        R = rotation_ned_frd(self.sim.R)
        w_frd = _T_FLU_FRD @ self.sim.omega_body
        return R, w_frd

    def _msg_attitude(self):
        R, w = self._attitude_ned()
        roll, pitch, yaw = euler_zyx(R)
        return self._mav.attitude_encode(self._boot_ms(), roll, pitch, yaw, *map(float, w))

    def _msg_attitude_quaternion(self):
        R, w = self._attitude_ned()
        q = quat_wxyz(R)
        return self._mav.attitude_quaternion_encode(self._boot_ms(), *q, *map(float, w))

    def _est_ned(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        e = self.sim.estimate()
        return map_to_ned(e.position_map_m), map_to_ned(e.velocity_map_m_s), e.position_map_m

    def _msg_local_position_ned(self):
        p, v, _ = self._est_ned()
        return self._mav.local_position_ned_encode(self._boot_ms(), *map(float, p), *map(float, v))

    def _msg_odometry(self):
        p, v, _ = self._est_ned()
        R, w = self._attitude_ned()
        v_body = R.T @ v
        nan21 = [math.nan] + [0.0] * 20
        return self._mav.odometry_encode(
            self._boot_us(),
            M.MAV_FRAME_LOCAL_NED,
            M.MAV_FRAME_BODY_FRD,
            *map(float, p),
            quat_wxyz(R),
            *map(float, v_body),
            *map(float, w),
            nan21,
            nan21,
            0,
            M.MAV_ESTIMATOR_TYPE_GPS_INS,
            100,
        )

    def _msg_global_position_int(self):
        p, v, pos_map = self._est_ned()
        lat, lon, alt = self.config.geo.to_geodetic(pos_map)
        rel = pos_map[2] - self.autopilot.home_map_m[2]
        hdg = math.degrees(yaw_map_to_ned(self.sim.yaw_rad)) % 360.0
        return self._mav.global_position_int_encode(
            self._boot_ms(),
            int(round(lat * 1e7)),
            int(round(lon * 1e7)),
            int(round(alt * 1000)),
            int(round(rel * 1000)),
            int(round(v[0] * 100)),
            int(round(v[1] * 100)),
            int(round(v[2] * 100)),
            int(round(hdg * 100)) % 36000,
        )

    def _msg_gps_raw_int(self):
        p, v, pos_map = self._est_ned()
        lat, lon, alt = self.config.geo.to_geodetic(pos_map)
        gs = math.hypot(v[0], v[1])
        cog = int(round((math.degrees(math.atan2(v[1], v[0])) % 360.0) * 100)) % 36000 if gs > 0.2 else 65535
        return self._mav.gps_raw_int_encode(
            self._boot_us(),
            M.GPS_FIX_TYPE_3D_FIX,
            int(round(lat * 1e7)),
            int(round(lon * 1e7)),
            int(round(alt * 1000)),
            70,
            100,
            int(round(gs * 100)),
            cog,
            14,
            int(round(alt * 1000)),
            500,
            800,
            200,
            0,
        )

    def _msg_home_position(self):
        h = self.autopilot.home_map_m
        lat, lon, alt = self.config.geo.to_geodetic(h)
        hn = map_to_ned(h)
        return self._mav.home_position_encode(
            int(round(lat * 1e7)),
            int(round(lon * 1e7)),
            int(round(alt * 1000)),
            *map(float, hn),
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
            self._boot_us(),
        )

    def _msg_extended_sys_state(self):
        return self._mav.extended_sys_state_encode(M.MAV_VTOL_STATE_UNDEFINED, self.autopilot.landed_state)

    def _msg_highres_imu(self):
        tr = self.sim.truth()
        f_frd = _T_FLU_FRD @ tr.specific_force_body_m_s2(self.sim.params.gravity_m_s2)
        R, w = self._attitude_ned()
        mag = R.T @ _MAG_FIELD_NED_GAUSS
        alt = self.config.geo.alt_amsl_m + float(self.sim.estimate().position_map_m[2])
        pressure_hpa = 1013.25 * (1.0 - 2.25577e-5 * alt) ** 5.25588
        return self._mav.highres_imu_encode(
            self._boot_us(),
            *map(float, f_frd),
            *map(float, w),
            *map(float, mag),
            pressure_hpa,
            0.0,
            alt,
            25.0,
            0x1FFF,
        )

    def _msg_battery_status(self):
        b = self.battery
        voltages = [min(int(b.voltage_v * 1000), 65534)] + [65535] * 9
        return self._mav.battery_status_encode(
            0,
            M.MAV_BATTERY_FUNCTION_ALL,
            M.MAV_BATTERY_TYPE_LIPO,
            32767,
            voltages,
            int(b.current_a * 100),
            int(b.consumed_mah),
            -1,
            int(round(b.remaining_frac * 100)),
        )

    def _msg_altitude(self):
        z = float(self.sim.estimate().position_map_m[2])
        a0 = self.config.geo.alt_amsl_m
        ground = self.sim.ground_z_below()
        return self._mav.altitude_encode(
            self._boot_us(),
            a0 + z,
            a0 + z,
            z,
            z - float(self.autopilot.home_map_m[2]),
            a0 + ground,
            self.sim.height_above_ground_m(),
        )

    def _msg_vfr_hud(self):
        e = self.sim.estimate()
        air = float(np.linalg.norm(self.sim.vel - self.sim.wind_now))
        hdg = int(round(math.degrees(yaw_map_to_ned(self.sim.yaw_rad)) % 360.0)) % 360
        thr = int(round(100 * self.sim.thrust_n / self.sim.params.max_thrust_n))
        return self._mav.vfr_hud_encode(
            air,
            float(math.hypot(*e.velocity_map_m_s[:2])),
            hdg,
            thr,
            self.config.geo.alt_amsl_m + float(e.position_map_m[2]),
            float(e.velocity_map_m_s[2]),
        )

    def _msg_autopilot_version(self):
        return self._mav.autopilot_version_encode(
            _CAPABILITIES,
            (1 << 24) | (15 << 16) | (0 << 8) | 255,
            0,
            0,
            0,
            [0] * 8,
            [0] * 8,
            [0] * 8,
            0,
            0,
            0x5349_4D56_4548_0001,
        )

    # ---- receiving --------------------------------------------------------------------------

    def _receive(self) -> None:
        if self._sock is None:
            return
        for _ in range(256):
            try:
                data, addr = self._sock.recvfrom(4096)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # ICMP errors surface here on some systems
                self.stats["rx_errors"] += 1
                continue
            self._last_peer = addr
            try:
                msgs = self._mav.parse_buffer(data) or []
            except Exception as e:  # pymavlink raises on some malformed input even when robust
                self._drop("malformed", f"unparsable datagram ({e})")
                continue
            for msg in msgs:
                self._handle(msg)

    def _drop(self, kind: str, text: str) -> None:
        self.stats["dropped_" + kind] += 1
        if kind not in self._logged_kinds:
            self._logged_kinds.add(kind)
            logger.warning("dropping MAVLink input: %s (further ones counted in stats)", text)

    def _for_us(self, msg) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.config.system_id) and tc in (0, self.config.component_id)

    def _handle(self, msg) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self._drop("malformed", "bad CRC or framing")
            return
        if (
            msg.get_srcSystem() == self.config.system_id
            and msg.get_srcComponent() == self.config.component_id
        ):
            return  # our own echo
        self.stats["rx_" + mtype] += 1
        now = self.sim.time_s
        try:
            if mtype == "HEARTBEAT":
                return
            if not self._for_us(msg):
                return
            if mtype == "COMMAND_LONG":
                self._handle_command(
                    msg,
                    msg.command,
                    [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7],
                    None,
                    now,
                )
            elif mtype == "COMMAND_INT":
                self._handle_command(
                    msg,
                    msg.command,
                    [msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z],
                    msg.frame,
                    now,
                )
            elif mtype == "SET_POSITION_TARGET_LOCAL_NED":
                self._handle_set_position_target(msg, now)
            elif mtype == "PARAM_REQUEST_READ":
                self._handle_param_read(msg)
            elif mtype == "PARAM_REQUEST_LIST":
                for name in self.autopilot.params.names:
                    self._send_param(name)
            elif mtype == "PARAM_SET":
                self._handle_param_set(msg)
            elif mtype == "PING":
                if msg.target_system == 0:
                    self._send(
                        self._mav.ping_encode(
                            msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()
                        )
                    )
            elif mtype == "TIMESYNC":
                if msg.tc1 == 0:
                    self._send(
                        self._mav.timesync_encode(
                            int(time.monotonic() * 1e9), msg.ts1, msg.get_srcSystem(), msg.get_srcComponent()
                        )
                    )
            else:
                self.stats["ignored_" + mtype] += 1
        except (ValueError, TypeError, OverflowError, struct.error) as e:
            self._drop("invalid_" + mtype, f"{mtype}: {e}")

    def _ack(self, msg, command: int, result: int) -> None:
        self._send(
            self._mav.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        )

    def _handle_command(self, msg, cmd: int, p: list, frame: int | None, now: float) -> None:
        ap = self.autopilot
        C = M
        post = None  # message to send after the ack
        if cmd == C.MAV_CMD_COMPONENT_ARM_DISARM:
            res = ap.arm(p[0] > 0.5, abs(p[1] - 21196.0) < 0.5, now)
        elif cmd == C.MAV_CMD_NAV_TAKEOFF:
            alt = float(p[6])
            res = ap.takeoff(alt if math.isfinite(alt) else math.nan, now)
        elif cmd == C.MAV_CMD_NAV_LAND:
            res = ap.land(now)
        elif cmd == C.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            res = ap.rtl(now)
        elif cmd == C.MAV_CMD_NAV_LOITER_UNLIM:
            res = ap.hold(now)
        elif cmd == C.MAV_CMD_DO_SET_MODE:
            if not math.isfinite(p[0]) or not (int(p[0]) & C.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
                res = C.MAV_RESULT_DENIED
            else:
                res = ap.set_mode_px4(
                    int(p[1]) if math.isfinite(p[1]) else 0, int(p[2]) if math.isfinite(p[2]) else 0, now
                )
        elif cmd == C.MAV_CMD_DO_REPOSITION:
            res = self._reposition(p, frame, now)
        elif cmd == C.MAV_CMD_DO_CHANGE_SPEED:
            res = ap.set_speed(float(p[1]))
        elif cmd == C.MAV_CMD_SET_MESSAGE_INTERVAL:
            res = self._set_interval(p[0], p[1])
        elif cmd == C.MAV_CMD_REQUEST_MESSAGE:
            name = _NAME_OF_ID.get(int(p[0])) if math.isfinite(p[0]) else None
            if name is None:
                res = C.MAV_RESULT_DENIED
            else:
                res, post = C.MAV_RESULT_ACCEPTED, self._build(name)
        elif cmd == C.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            res, post = C.MAV_RESULT_ACCEPTED, self._msg_autopilot_version()
        elif cmd == C.MAV_CMD_GET_HOME_POSITION:
            res, post = C.MAV_RESULT_ACCEPTED, self._msg_home_position()
        else:
            res = C.MAV_RESULT_UNSUPPORTED
            self.stats["unsupported_commands"] += 1
        self._ack(msg, cmd, res)
        if post is not None:
            self._send(post)
        if ap.events_changed:
            ap.events_changed = False
            self._send(self._msg_heartbeat())
            self._send(self._msg_extended_sys_state())

    def _reposition(self, p: list, frame: int | None, now: float) -> int:
        if frame is None:  # COMMAND_LONG: degrees as floats
            lat, lon = float(p[4]), float(p[5])
            frame = M.MAV_FRAME_GLOBAL
        else:
            lat, lon = p[4] * 1e-7, p[5] * 1e-7
        alt = float(p[6])
        tgt = np.full(3, np.nan)
        if math.isfinite(lat) and math.isfinite(lon) and not (lat == 0 and lon == 0):
            tgt[:2] = self.config.geo.to_map(lat, lon, 0.0)[:2]
        if math.isfinite(alt):
            if frame in (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
                tgt[2] = self.autopilot.home_map_m[2] + alt
            else:
                tgt[2] = alt - self.config.geo.alt_amsl_m
        yaw = yaw_ned_to_map(float(p[3])) if math.isfinite(p[3]) else math.nan
        return self.autopilot.reposition(tgt, yaw, float(p[0]), now)

    def _set_interval(self, msg_id: float, interval_us: float) -> int:
        if not (math.isfinite(msg_id) and math.isfinite(interval_us)):
            return M.MAV_RESULT_DENIED
        name = _NAME_OF_ID.get(int(msg_id))
        if name is None or name not in self._rates:
            return M.MAV_RESULT_DENIED
        if interval_us < 0:
            self._rates[name] = 0.0
        elif interval_us == 0:
            self._rates[name] = _DEFAULT_RATES_HZ[name]
        else:
            self._rates[name] = min(1e6 / interval_us, self.config.physics_rate_hz)
        self._next_due[name] = self.sim.time_s
        return M.MAV_RESULT_ACCEPTED

    def _handle_set_position_target(self, msg, now: float) -> None:
        sp = self._setpoint_from_ned(msg)
        if sp is None:
            return
        self.autopilot.offboard_setpoint(sp, now)

    def _setpoint_from_ned(self, msg) -> Setpoint | None:
        """SET_POSITION_TARGET_LOCAL_NED -> map-frame ``Setpoint`` (None, counted, if unusable)."""
        mask = int(msg.type_mask)
        frame = int(msg.coordinate_frame)
        if frame not in (
            M.MAV_FRAME_LOCAL_NED,
            M.MAV_FRAME_LOCAL_OFFSET_NED,
            M.MAV_FRAME_BODY_NED,
            M.MAV_FRAME_BODY_OFFSET_NED,
        ):
            self._drop("setpoint_frame", f"unsupported coordinate_frame {frame}")
            return None
        if mask & _FORCE:
            self._drop("setpoint_force", "force setpoints are not supported")
            return None
        pos = np.array([msg.x, msg.y, msg.z], dtype=float)
        vel = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
        acc = np.array([msg.afx, msg.afy, msg.afz], dtype=float)
        pos[[bool(mask & (1 << i)) for i in range(3)]] = np.nan
        vel[[bool(mask & (1 << (i + 3))) for i in range(3)]] = np.nan
        acc[[bool(mask & (1 << (i + 6))) for i in range(3)]] = np.nan
        yaw = math.nan if mask & _IGN_YAW else float(msg.yaw)
        yaw_rate = math.nan if mask & _IGN_YAW_RATE else float(msg.yaw_rate)
        allv = np.concatenate([pos, vel, acc, [yaw, yaw_rate]])
        if np.any(np.isinf(allv)) or not np.any(np.isfinite(np.concatenate([pos, vel, acc]))):
            self._drop("setpoint_invalid", "setpoint with nothing usable or infinite values")
            return None
        if frame in (M.MAV_FRAME_BODY_NED, M.MAV_FRAME_BODY_OFFSET_NED):
            # Velocity/acceleration (and the offset of BODY_OFFSET_NED) are body-aligned
            # (forward, right, down): rotate their horizontal part by the current heading.
            psi = yaw_map_to_ned(self.sim.yaw_rad)
            rot = np.array([[math.cos(psi), -math.sin(psi)], [math.sin(psi), math.cos(psi)]])
            rotated = []
            for vec in (vel, acc, pos if frame == M.MAV_FRAME_BODY_OFFSET_NED else None):
                if vec is None or not np.any(np.isfinite(vec[:2])):
                    rotated.append(vec)
                    continue
                if not np.all(np.isfinite(vec[:2])):
                    self._drop("setpoint_invalid", "body-frame setpoint with only one horizontal axis")
                    return None
                out = vec.copy()
                out[:2] = rot @ vec[:2]
                rotated.append(out)
            vel, acc = rotated[0], rotated[1]
            if rotated[2] is not None:
                pos = rotated[2]
        if frame in (M.MAV_FRAME_LOCAL_OFFSET_NED, M.MAV_FRAME_BODY_OFFSET_NED):
            pos = map_to_ned(self.sim.estimate().position_map_m) + pos  # NaN stays NaN
        return Setpoint(
            position_map_m=ned_to_map(pos),
            velocity_map_m_s=ned_to_map(vel),
            accel_map_m_s2=ned_to_map(acc),
            yaw_rad=yaw_ned_to_map(yaw) if math.isfinite(yaw) else math.nan,
            yaw_rate_rad_s=-yaw_rate if math.isfinite(yaw_rate) else math.nan,
        )

    def _send_param(self, name: str, addr=None) -> None:
        got = self.autopilot.params.get(name)
        if got is None:
            return
        value, ptype, index = got
        self._send(
            self._mav.param_value_encode(
                name.encode(), _param_to_wire(value, ptype), ptype, len(self.autopilot.params.names), index
            ),
            addr,
        )

    def _handle_param_read(self, msg) -> None:
        names = self.autopilot.params.names
        if msg.param_index >= 0:
            if msg.param_index < len(names):
                self._send_param(names[msg.param_index])
            return
        name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")
        name = name.rstrip("\x00")
        if name in self.autopilot.params:
            self._send_param(name)
        else:
            self.stats["unknown_params"] += 1

    def _handle_param_set(self, msg) -> None:
        name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")
        name = name.rstrip("\x00")
        got = self.autopilot.params.get(name)
        if got is None:
            self.stats["unknown_params"] += 1
            return
        value = _param_from_wire(float(msg.param_value), int(msg.param_type))
        if not self.autopilot.set_param(name, value):
            self._drop("param_value", f"PARAM_SET {name}={value!r} rejected")
        self._send_param(name)


# --------------------------------------------------------------------------------------------
# Stand-alone entry point
# --------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    """Run the simulated vehicle in real time on flat ground (like ``make px4_sitl``)."""
    ap = argparse.ArgumentParser(description="PX4-like simulated multirotor speaking MAVLink over UDP")
    ap.add_argument("--target-host", default="127.0.0.1")
    ap.add_argument("--target-port", type=int, default=14540, help="port MAVSDK listens on (udpin)")
    ap.add_argument("--bind-port", type=int, default=0)
    ap.add_argument("--lat", type=float, default=GeoReference.lat_deg)
    ap.add_argument("--lon", type=float, default=GeoReference.lon_deg)
    ap.add_argument("--alt", type=float, default=GeoReference.alt_amsl_m)
    ap.add_argument("--ground-z", type=float, default=0.0, help="flat ground height in map frame")
    ap.add_argument("--wind", type=float, nargs=3, default=(0.0, 0.0, 0.0), metavar=("E", "N", "U"))
    ap.add_argument("--gust", type=float, default=0.0, help="gust standard deviation, m/s")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--perfect-gnss", action="store_true")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE")
    ap.add_argument("--duration", type=float, default=0.0, help="seconds to run (0: until Ctrl-C)")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    params = {}
    for kv in args.param:
        k, _, v = kv.partition("=")
        params[k] = float(v)
    ground = float(args.ground_z)
    wind = WindModel(args.wind, args.gust, seed=args.seed + 1)
    sim = MultirotorSim(
        lambda x, y: ground,
        MultirotorParams(),
        ControllerGains(),
        GnssNoise.perfect() if args.perfect_gnss else GnssNoise(),
        wind,
        seed=args.seed,
    )
    cfg = ServerConfig(
        target_host=args.target_host,
        target_port=args.target_port,
        bind_port=args.bind_port,
        geo=GeoReference(args.lat, args.lon, args.alt),
        params=params,
    )
    server = SimVehicleServer(sim, cfg)
    # explicit handlers: a process started from a background shell inherits SIGINT ignored, and
    # Python then never raises KeyboardInterrupt (a test's SIGINT went unheard for 40 s)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    server.start()
    try:
        t_end = time.monotonic() + args.duration if args.duration > 0 else math.inf
        while time.monotonic() < t_end and not stop.wait(0.2):
            pass
    finally:
        server.stop()
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
