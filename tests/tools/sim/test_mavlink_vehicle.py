"""The PX4-like MAVLink vehicle: conversions, autopilot logic, the UDP protocol and real MAVSDK flights.

The MAVSDK client runs in a subprocess (a native crash there shows as a failed test with its
return code, it cannot take pytest down); the vehicle runs in this process so that the truth can
be checked directly.
"""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from tools.sim.mavlink_vehicle import (
    FlightMode,
    GeoReference,
    Px4AutoSubMode,
    Px4LikeAutopilot,
    Px4MainMode,
    ServerConfig,
    SimVehicleServer,
    decode_px4_custom_mode,
    euler_zyx,
    map_to_ned,
    ned_to_map,
    px4_custom_mode,
    rotation_ned_frd,
    yaw_map_to_ned,
    yaw_ned_to_map,
)
from tools.sim.vehicle import GnssNoise, MultirotorSim, Setpoint, attitude_from_body_z_and_yaw

REPO = Path(__file__).resolve().parents[3]
DT = 1.0 / 250.0
M = mavlink2


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ------------------------------------------------------------------------------------------
# Frames and encodings
# ------------------------------------------------------------------------------------------


def test_map_ned_conversions():
    v = np.array([1.0, 2.0, 3.0])  # east, north, up
    assert np.allclose(map_to_ned(v), [2.0, 1.0, -3.0])
    assert np.allclose(ned_to_map(map_to_ned(v)), v)
    assert yaw_map_to_ned(0.0) == pytest.approx(math.pi / 2), "facing east is heading 90 deg"
    assert yaw_map_to_ned(math.pi / 2) == pytest.approx(0.0), "facing north is heading 0"
    for yaw in np.linspace(-3.0, 3.0, 7):
        assert math.isclose(math.cos(yaw_ned_to_map(yaw_map_to_ned(yaw)) - yaw), 1.0, abs_tol=1e-12)


def test_attitude_to_ned_frd_euler():
    # level, facing north -> roll = pitch = yaw = 0
    R = attitude_from_body_z_and_yaw(np.array([0.0, 0.0, 1.0]), math.pi / 2)
    assert np.allclose(euler_zyx(rotation_ned_frd(R)), 0.0, atol=1e-12)
    # nose up by 10 deg while facing east: FRD pitch +10 deg, heading 90 deg
    th = math.radians(10.0)
    R_east_up = np.array(
        [[math.cos(th), 0.0, -math.sin(th)], [0.0, 1.0, 0.0], [math.sin(th), 0.0, math.cos(th)]]
    )
    roll, pitch, yaw = euler_zyx(rotation_ned_frd(R_east_up))
    assert (
        pitch == pytest.approx(th)
        and roll == pytest.approx(0.0, abs=1e-12)
        and yaw == pytest.approx(math.pi / 2)
    )
    # right wing down = positive roll in FRD; in FLU that is a rotation about +x (forward) by +phi
    # (the left axis, column 2, gains +z)
    ph = math.radians(7.0)
    R_roll = np.array(
        [[1.0, 0.0, 0.0], [0.0, math.cos(ph), -math.sin(ph)], [0.0, math.sin(ph), math.cos(ph)]]
    )
    R = attitude_from_body_z_and_yaw(np.array([0.0, 0.0, 1.0]), math.pi / 2) @ R_roll
    roll, pitch, yaw = euler_zyx(rotation_ned_frd(R))
    assert roll == pytest.approx(ph) and pitch == pytest.approx(0.0, abs=1e-12)


def test_px4_custom_mode_encoding():
    cm = px4_custom_mode(Px4MainMode.AUTO, Px4AutoSubMode.LOITER)
    assert cm == 0x03040000
    assert decode_px4_custom_mode(cm) == (4, 3)
    assert decode_px4_custom_mode(FlightMode.OFFBOARD.custom_mode) == (6, 0)
    assert decode_px4_custom_mode(FlightMode.LAND.custom_mode) == (4, 6)


def test_geo_reference_round_trip():
    geo = GeoReference(47.0, 8.0, 500.0)
    lat, lon, alt = geo.to_geodetic(np.array([100.0, 200.0, 30.0]))
    assert (lat - 47.0) * 111_320 == pytest.approx(200.0, rel=0.01)
    assert alt == pytest.approx(530.0)
    assert np.allclose(geo.to_map(lat, lon, alt), [100.0, 200.0, 30.0], atol=1e-6)


# ------------------------------------------------------------------------------------------
# Autopilot logic, faster than real time (no sockets)
# ------------------------------------------------------------------------------------------


def make_autopilot(**params) -> tuple[MultirotorSim, Px4LikeAutopilot]:
    sim = MultirotorSim(lambda x, y: 0.0, gnss=GnssNoise.perfect())
    ap = Px4LikeAutopilot(sim, GeoReference(), params)
    return sim, ap


def fly(sim, ap, seconds, each=None):
    for _ in range(int(round(seconds / DT))):
        ap.update(sim.time_s)
        if each is not None:
            each(sim.time_s)
        sim.step(DT)


def streamer(ap, sp_fn, period_s):
    state = {"next": 0.0}

    def each(t):
        if t >= state["next"]:
            ap.offboard_setpoint(sp_fn(), t)
            state["next"] = t + period_s

    return each


def test_autopilot_takeoff_hold_land_and_landed_states():
    sim, ap = make_autopilot(MIS_TAKEOFF_ALT=3.0, COM_DISARM_LAND=1.0)
    states = []
    track = lambda t: states.append(ap.landed_state) if not states or states[-1] != ap.landed_state else None  # noqa: E731
    assert ap.takeoff(math.nan, 0.0) == M.MAV_RESULT_DENIED, "takeoff while disarmed must be denied"
    assert ap.arm(True, False, sim.time_s) == M.MAV_RESULT_ACCEPTED
    assert ap.takeoff(math.nan, sim.time_s) == M.MAV_RESULT_ACCEPTED and ap.mode is FlightMode.TAKEOFF
    fly(sim, ap, 6.0, track)
    assert ap.mode is FlightMode.HOLD, f"takeoff should end in HOLD, is {ap.mode}"
    assert sim.pos[2] - sim.params.gear_height_m == pytest.approx(3.0, abs=0.3)
    assert ap.arm(False, False, sim.time_s) == M.MAV_RESULT_DENIED, "disarm in the air must be denied"
    assert ap.land(sim.time_s) == M.MAV_RESULT_ACCEPTED
    fly(sim, ap, 8.0, track)
    assert ap.landed and not ap.armed, "should have landed and auto-disarmed"
    expected = [
        M.MAV_LANDED_STATE_ON_GROUND,
        M.MAV_LANDED_STATE_TAKEOFF,
        M.MAV_LANDED_STATE_IN_AIR,
        M.MAV_LANDED_STATE_LANDING,
        M.MAV_LANDED_STATE_ON_GROUND,
    ]
    assert states == expected, f"landed states {states}"
    td = sim.touchdowns[-1]
    assert td.vertical_velocity_m_s == pytest.approx(-ap.params["MPC_LAND_SPEED"], abs=0.15)


def test_armed_on_ground_in_hold_does_not_hop_on_estimate_drift_and_auto_disarms():
    noise = GnssNoise(pos_random_walk_m_sqrt_s=(0.1, 0.1, 0.2), pos_white_m=(0.05, 0.05, 0.1))
    sim = MultirotorSim(lambda x, y: 0.0, gnss=noise, seed=4)
    ap = Px4LikeAutopilot(sim, GeoReference(), {"COM_DISARM_PRFLT": 0.0})
    ap.arm(True, False, 0.0)
    fly(sim, ap, 30.0)
    assert ap.armed and sim.on_ground and not sim.touchdowns, "a landed vehicle must not take off by itself"
    assert ap.landed_state == M.MAV_LANDED_STATE_ON_GROUND
    ap.set_param("COM_DISARM_PRFLT", 2.0)
    fly(sim, ap, 2.1)
    assert not ap.armed, "no takeoff within COM_DISARM_PRFLT after arming must disarm"


def test_offboard_needs_a_setpoint_stream_above_2hz():
    sim, ap = make_autopilot()
    ap.arm(True, False, 0.0)
    assert ap.set_mode_px4(Px4MainMode.OFFBOARD, 0, sim.time_s) == M.MAV_RESULT_TEMPORARILY_REJECTED
    hover = lambda: Setpoint(velocity_map_m_s=np.zeros(3))  # noqa: E731
    fly(sim, ap, 3.0, streamer(ap, hover, 1.0))  # 1 Hz: too slow
    fly(sim, ap, 0.2)
    assert ap.set_mode_px4(Px4MainMode.OFFBOARD, 0, sim.time_s) == M.MAV_RESULT_TEMPORARILY_REJECTED
    fly(sim, ap, 1.0, streamer(ap, hover, 0.1))  # 10 Hz
    assert ap.set_mode_px4(Px4MainMode.OFFBOARD, 0, sim.time_s) == M.MAV_RESULT_ACCEPTED
    assert ap.mode is FlightMode.OFFBOARD
    # modes needing RC are refused, unknown main modes denied
    assert ap.set_mode_px4(Px4MainMode.POSCTL, 0, sim.time_s) == M.MAV_RESULT_TEMPORARILY_REJECTED
    assert ap.set_mode_px4(42, 0, sim.time_s) == M.MAV_RESULT_DENIED


def test_offboard_loss_failsafe_holds_then_lands():
    sim, ap = make_autopilot(COM_OF_LOSS_T=1.0, SIM_OBL_LAND_T=3.0, COM_DISARM_LAND=0.5)
    ap.arm(True, False, 0.0)
    up = lambda: Setpoint(position_map_m=np.array([0.0, 0.0, 4.0]))  # noqa: E731
    fly(sim, ap, 0.5, streamer(ap, up, 0.05))
    assert ap.set_mode_px4(Px4MainMode.OFFBOARD, 0, sim.time_s) == M.MAV_RESULT_ACCEPTED
    fly(sim, ap, 6.0, streamer(ap, up, 0.05))
    assert sim.pos[2] > 3.5, "offboard position setpoint should have lifted the vehicle"
    t_stop = sim.time_s
    fly(sim, ap, 12.0)
    log = [(t, m) for t, m, _ in ap.mode_log if t >= t_stop]
    assert [m for _, m in log][:2] == [FlightMode.HOLD, FlightMode.LAND], f"mode log after loss: {log}"
    t_hold, t_land = log[0][0] - t_stop, log[1][0] - t_stop
    assert t_hold == pytest.approx(1.0, abs=0.05), f"hold after {t_hold:.2f} s"
    assert t_land == pytest.approx(1.0 + 3.0, abs=0.05), f"land after {t_land:.2f} s"
    assert ap.landed and not ap.armed and sim.on_ground


def test_rtl_returns_home_and_lands():
    sim, ap = make_autopilot(RTL_RETURN_ALT=4.0, MPC_XY_CRUISE=3.0, COM_DISARM_LAND=0.5)
    ap.arm(True, False, 0.0)
    ap.takeoff(math.nan, sim.time_s)
    fly(sim, ap, 4.0)
    assert (
        ap.reposition(np.array([6.0, -3.0, np.nan]), math.nan, math.nan, sim.time_s) == M.MAV_RESULT_ACCEPTED
    )
    fly(sim, ap, 8.0)
    assert np.hypot(sim.pos[0] - 6.0, sim.pos[1] + 3.0) < 0.3, f"reposition did not arrive: {sim.pos}"
    ap.rtl(sim.time_s)
    max_z = [0.0]
    fly(sim, ap, 20.0, lambda t: max_z.__setitem__(0, max(max_z[0], sim.pos[2])))
    assert max_z[0] - sim.params.gear_height_m > 3.6, (
        f"RTL should climb to RTL_RETURN_ALT, max {max_z[0]:.2f}"
    )
    assert ap.landed and not ap.armed
    assert np.hypot(*sim.pos[:2]) < 0.5, f"RTL landed {np.hypot(*sim.pos[:2]):.2f} m from home"


# ------------------------------------------------------------------------------------------
# The UDP protocol, with a raw pymavlink peer
# ------------------------------------------------------------------------------------------


class RawGcs:
    """A minimal MAVLink peer on a UDP socket (stands where MAVSDK would listen)."""

    def __init__(self, port: int, server_port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.05)
        self.server = ("127.0.0.1", server_port)
        self.mav = M.MAVLink(None, srcSystem=245, srcComponent=190)
        self.mav.robust_parsing = True

    def drain(self) -> None:
        """Forget what is queued (old telemetry)."""
        self.sock.setblocking(False)
        try:
            while True:
                self.sock.recvfrom(4096)
        except BlockingIOError:
            pass
        finally:
            self.sock.settimeout(0.05)

    def send(self, msg) -> None:
        self.sock.sendto(msg.pack(self.mav), self.server)

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.server)

    def wait_for(self, mtype: str, pred=lambda m: True, timeout_s: float = 3.0):
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            try:
                data, _ = self.sock.recvfrom(4096)
            except socket.timeout:
                continue
            for m in self.mav.parse_buffer(data) or []:
                if m.get_type() == mtype and pred(m):
                    return m
        raise AssertionError(f"no {mtype} within {timeout_s} s")

    def command(self, cmd: int, *params: float, timeout_s: float = 3.0):
        p = list(params) + [0.0] * (7 - len(params))
        self.send(self.mav.command_long_encode(1, 1, cmd, 0, *p))
        return self.wait_for("COMMAND_ACK", lambda m: m.command == cmd, timeout_s)

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def raw_link():
    gcs_port = free_udp_port()
    sim = MultirotorSim(lambda x, y: 0.0, gnss=GnssNoise.perfect())
    server = SimVehicleServer(sim, ServerConfig(target_port=gcs_port))
    server.start()
    gcs = RawGcs(gcs_port, server.local_address[1])
    try:
        yield server, gcs
    finally:
        gcs.close()
        server.stop()


def test_heartbeat_identifies_a_px4_quadrotor(raw_link):
    server, gcs = raw_link
    hb = gcs.wait_for("HEARTBEAT")
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    assert hb.autopilot == M.MAV_AUTOPILOT_PX4 and hb.type == M.MAV_TYPE_QUADROTOR
    assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert decode_px4_custom_mode(hb.custom_mode) == (Px4MainMode.AUTO, Px4AutoSubMode.LOITER)
    st = gcs.wait_for("SYS_STATUS")
    for bit in (
        M.MAV_SYS_STATUS_SENSOR_3D_GYRO,
        M.MAV_SYS_STATUS_SENSOR_3D_ACCEL,
        M.MAV_SYS_STATUS_SENSOR_3D_MAG,
        M.MAV_SYS_STATUS_SENSOR_GPS,
        M.MAV_SYS_STATUS_PREARM_CHECK,
    ):
        assert st.onboard_control_sensors_present & bit and st.onboard_control_sensors_health & bit, bit
    ack = gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    assert ack.target_system == 245 and ack.target_component == 190, "ack must be addressed to the sender"
    hb = gcs.wait_for("HEARTBEAT", lambda m: m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
    assert hb.system_status == M.MAV_STATE_ACTIVE


def test_unknown_command_is_unsupported_and_bad_input_is_counted(raw_link):
    server, gcs = raw_link
    ack = gcs.command(M.MAV_CMD_DO_SET_SERVO, 1.0, 1500.0)
    assert ack.result == M.MAV_RESULT_UNSUPPORTED
    gcs.send(gcs.mav.command_int_encode(1, 1, 0, 31999, 0, 0, 0, 0, 0, 0, 0, 0, 0.0))
    ack = gcs.wait_for("COMMAND_ACK", lambda m: m.command == 31999)
    assert ack.result == M.MAV_RESULT_UNSUPPORTED
    # garbage and a NaN/inf setpoint are dropped and counted; the vehicle keeps talking
    gcs.send_raw(b"\xfd\x09\x00\x00\x00\x01\x01garbage-not-mavlink")
    gcs.send(
        gcs.mav.set_position_target_local_ned_encode(
            0, 1, 1, M.MAV_FRAME_LOCAL_NED, 0b110111111000, math.inf, 0.0, 0.0, 0, 0, 0, 0, 0, 0, 0, 0
        )
    )
    gcs.send(
        gcs.mav.set_position_target_local_ned_encode(
            0, 1, 1, M.MAV_FRAME_LOCAL_NED, 0xDFF, 0.0, 0.0, 0.0, 0, 0, 0, 0, 0, 0, 0, 0
        )
    )
    time.sleep(0.3)
    dropped = {k: v for k, v in server.stats.items() if k.startswith("dropped_")}
    assert dropped.get("dropped_setpoint_invalid", 0) == 2, dropped
    assert sum(dropped.values()) >= 3, f"the garbage datagram should be counted too: {dropped}"
    assert (
        gcs.command(M.MAV_CMD_REQUEST_MESSAGE, float(M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)).result
        == M.MAV_RESULT_ACCEPTED
    )


def test_offboard_refused_without_setpoints_then_accepted(raw_link):
    server, gcs = raw_link
    base = float(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
    ack = gcs.command(M.MAV_CMD_DO_SET_MODE, base, float(Px4MainMode.OFFBOARD), 0.0)
    assert ack.result == M.MAV_RESULT_TEMPORARILY_REJECTED, f"offboard without setpoints: {ack.result}"
    for _ in range(6):  # 20 Hz for 0.3 s, velocity only (MAVSDK's set_velocity_ned mask)
        gcs.send(
            gcs.mav.set_position_target_local_ned_encode(
                0, 1, 1, M.MAV_FRAME_LOCAL_NED, 0b010111000111, 0, 0, 0, 0.0, 0.0, 0.0, 0, 0, 0, 0.0, 0
            )
        )
        time.sleep(0.05)
    ack = gcs.command(M.MAV_CMD_DO_SET_MODE, base, float(Px4MainMode.OFFBOARD), 0.0)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    hb = gcs.wait_for("HEARTBEAT", lambda m: decode_px4_custom_mode(m.custom_mode)[0] == Px4MainMode.OFFBOARD)
    assert hb is not None
    # the stream stopped: after COM_OF_LOSS_T the vehicle leaves offboard for hold
    hb = gcs.wait_for("HEARTBEAT", lambda m: decode_px4_custom_mode(m.custom_mode) == (4, 3), timeout_s=3.0)
    assert server.mode is FlightMode.HOLD


def test_params_read_set_and_list(raw_link):
    server, gcs = raw_link
    gcs.send(gcs.mav.param_request_read_encode(1, 1, b"MIS_TAKEOFF_ALT", -1))
    pv = gcs.wait_for("PARAM_VALUE", lambda m: m.param_id == "MIS_TAKEOFF_ALT")
    assert pv.param_value == pytest.approx(2.5) and pv.param_type == M.MAV_PARAM_TYPE_REAL32
    gcs.send(gcs.mav.param_set_encode(1, 1, b"MIS_TAKEOFF_ALT", 4.25, M.MAV_PARAM_TYPE_REAL32))
    pv = gcs.wait_for("PARAM_VALUE", lambda m: m.param_id == "MIS_TAKEOFF_ALT")
    assert pv.param_value == pytest.approx(4.25)
    assert server.autopilot.params["MIS_TAKEOFF_ALT"] == pytest.approx(4.25)
    gcs.send(gcs.mav.param_set_encode(1, 1, b"MPC_XY_VEL_MAX", 3.0, M.MAV_PARAM_TYPE_REAL32))
    gcs.wait_for("PARAM_VALUE", lambda m: m.param_id == "MPC_XY_VEL_MAX")
    assert server.sim.gains.xy_vel_max_m_s == pytest.approx(3.0), "MPC_ params must reach the controller"
    gcs.send(gcs.mav.param_request_list_encode(1, 1))
    names = set()
    count = None
    t_end = time.monotonic() + 3.0
    while (count is None or len(names) < count) and time.monotonic() < t_end:
        pv = gcs.wait_for("PARAM_VALUE")
        names.add(pv.param_id)
        count = pv.param_count
    assert count == len(names) and {"MIS_TAKEOFF_ALT", "COM_OF_LOSS_T", "MAV_SYS_ID"} <= names
    # integer parameters travel bytewise encoded, as PX4 does
    gcs.send(gcs.mav.param_request_read_encode(1, 1, b"MAV_SYS_ID", -1))
    pv = gcs.wait_for("PARAM_VALUE", lambda m: m.param_id == "MAV_SYS_ID")
    import struct

    assert pv.param_type == M.MAV_PARAM_TYPE_INT32
    assert struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 1


def test_telemetry_reports_the_estimate_in_ned_and_geodetic(raw_link):
    server, gcs = raw_link
    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1.0).result == M.MAV_RESULT_ACCEPTED
    assert gcs.command(M.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7)).result == M.MAV_RESULT_ACCEPTED
    gcs.wait_for("HEARTBEAT", lambda m: decode_px4_custom_mode(m.custom_mode) == (4, 3), timeout_s=8.0)
    time.sleep(2.0)  # settle in hold
    gcs.drain()
    lp = gcs.wait_for("LOCAL_POSITION_NED")
    tr = server.truth()
    assert lp.z == pytest.approx(-tr.position_map_m[2], abs=0.3)
    gp = gcs.wait_for("GLOBAL_POSITION_INT")
    geo = server.config.geo
    assert gp.lat * 1e-7 == pytest.approx(geo.lat_deg, abs=1e-5) and gp.lon * 1e-7 == pytest.approx(
        geo.lon_deg, abs=1e-5
    )
    assert gp.relative_alt / 1000 == pytest.approx(
        tr.position_map_m[2] - server.sim.params.gear_height_m, abs=0.4
    )
    imu = gcs.wait_for("HIGHRES_IMU")
    assert imu.zacc == pytest.approx(-9.81, abs=0.2), "FRD specific force in hover points up (negative z)"
    hp = gcs.wait_for("HOME_POSITION")
    assert hp.z == pytest.approx(-server.sim.params.gear_height_m, abs=0.05), (
        "home is the vehicle origin at rest"
    )
    es = gcs.wait_for("EXTENDED_SYS_STATE")
    assert es.landed_state == M.MAV_LANDED_STATE_IN_AIR


# ------------------------------------------------------------------------------------------
# Real MAVSDK (native binding) in a subprocess
# ------------------------------------------------------------------------------------------

CLIENT = textwrap.dedent(
    r"""
    import asyncio, json, os, sys, time
    from mavsdk.asyncio import Mavsdk, Configuration, ComponentType
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityNedYaw, OffboardError

    def out(**kw):
        kw["wall"] = time.time()
        print(json.dumps(kw), flush=True)

    async def until(agen, pred, timeout_s, what):
        async def run():
            async for x in agen:
                if pred(x):
                    return x
        try:
            return await asyncio.wait_for(run(), timeout_s)
        except asyncio.TimeoutError:
            out(event="timeout", what=what)
            raise

    async def collect(agen, sink, conv):
        async for x in agen:
            v = conv(x)
            if not sink or sink[-1] != v:
                sink.append(v)

    async def main(scenario, port):
        m = Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))
        await m.add_any_connection(f"udpin://0.0.0.0:{port}")
        system = await m.first_autopilot(10.0)
        if system is None:
            out(event="no_autopilot"); os._exit(3)
        out(event="connected")
        tel, act, off = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
        landed, modes = [], []
        bg = [asyncio.ensure_future(collect(tel.subscribe_landed_state(), landed, lambda s: s.name)),
              asyncio.ensure_future(collect(tel.subscribe_flight_mode(), modes, lambda s: s.name))]
        h = await until(tel.subscribe_health(), lambda h: h.is_global_position_ok and h.is_home_position_ok
                        and h.is_armable, 10.0, "health")
        out(event="healthy", health=vars(h))
        try:
            await off.start()
            out(event="offboard_without_setpoint", ok=True)
        except OffboardError as e:
            out(event="offboard_without_setpoint", ok=False, result=e.result.name)
        alt0 = await act.get_takeoff_altitude()
        await act.set_takeoff_altitude(3.0)
        out(event="takeoff_alt", before=alt0, after=await act.get_takeoff_altitude())
        await act.arm()
        await act.takeoff()
        pos = await until(tel.subscribe_position(), lambda p: p.relative_altitude_m > 2.8, 10.0, "climb")
        await until(tel.subscribe_flight_mode(), lambda f: f.name == "HOLD", 5.0, "hold after takeoff")
        out(event="took_off", rel_alt=pos.relative_altitude_m)
        await off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
        await off.start()
        await until(tel.subscribe_flight_mode(), lambda f: f.name == "OFFBOARD", 3.0, "offboard mode")
        out(event="offboard")
        if scenario == "failsafe":
            await asyncio.sleep(1.0)
            out(event="dying")
            os._exit(0)  # the companion computer dies mid-offboard: no more setpoints
        await asyncio.sleep(0.5)
        pv0 = await tel.position_velocity_ned()
        await off.set_velocity_ned(VelocityNedYaw(0.0, 2.0, 0.0, 0.0))  # 2 m/s east
        await asyncio.sleep(2.0)
        await off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
        await asyncio.sleep(1.5)
        pv1 = await tel.position_velocity_ned()
        out(event="moved", d_north=pv1.position.north_m - pv0.position.north_m,
            d_east=pv1.position.east_m - pv0.position.east_m, d_down=pv1.position.down_m - pv0.position.down_m)
        await act.hold()
        await until(tel.subscribe_flight_mode(), lambda f: f.name == "HOLD", 3.0, "hold")
        await act.land()
        await until(tel.subscribe_landed_state(), lambda s: s.name == "ON_GROUND", 15.0, "landed")
        out(event="landed")
        try:
            await act.disarm()
        except Exception as e:  # may already be auto-disarmed
            out(event="disarm_error", error=str(e))
        await until(tel.subscribe_armed(), lambda a: not a, 5.0, "disarmed")
        await asyncio.sleep(0.3)
        out(event="done", landed_states=landed, modes=modes)
        for t in bg:
            t.cancel()
        m.destroy()

    asyncio.run(main(sys.argv[1], int(sys.argv[2])))
    """
)


def run_client(scenario: str, port: int, timeout_s: float = 60.0) -> list[dict]:
    pytest.importorskip("mavsdk")
    try:
        proc = subprocess.run(
            [sys.executable, "-c", CLIENT, scenario, str(port)],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=timeout_s,
        )
    except subprocess.TimeoutExpired as e:
        raise AssertionError(
            f"MAVSDK client timed out; stdout:\n{e.stdout}\nstderr tail:\n{(e.stderr or '')[-3000:]}"
        ) from e
    events = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    if proc.returncode != 0:
        how = (
            f"killed by signal {-proc.returncode} (native crash?)"
            if proc.returncode < 0
            else f"rc {proc.returncode}"
        )
        raise AssertionError(f"MAVSDK client {how}; events {events}\nstderr tail:\n{proc.stderr[-3000:]}")
    return events


def by_event(events: list[dict]) -> dict[str, dict]:
    return {e["event"]: e for e in events}


FAST_PARAMS = {
    "MPC_TKO_SPEED": 3.0,
    "MPC_LAND_SPEED": 1.5,
    "MPC_LAND_ALT2": 1.0,
    "MPC_LAND_ALT1": 2.0,
    "COM_DISARM_LAND": 0.5,
    "SIM_OBL_LAND_T": 2.0,
}


@pytest.fixture
def mavsdk_vehicle():
    pytest.importorskip("mavsdk")
    port = free_udp_port()
    sim = MultirotorSim(lambda x, y: 0.0, gnss=GnssNoise(), seed=11)
    server = SimVehicleServer(sim, ServerConfig(target_port=port, params=dict(FAST_PARAMS)))
    server.start()
    try:
        yield server, port
    finally:
        server.stop()


def test_mavsdk_full_flight(mavsdk_vehicle):
    server, port = mavsdk_vehicle
    ev = by_event(run_client("flight", port))
    assert ev["healthy"]["health"]["is_armable"]
    assert ev["offboard_without_setpoint"]["ok"] is False
    assert ev["takeoff_alt"]["before"] == pytest.approx(2.5) and ev["takeoff_alt"]["after"] == pytest.approx(
        3.0
    )
    assert ev["took_off"]["rel_alt"] > 2.8

    # the truth moved 2 m/s * 2 s east while in offboard (between entering OFFBOARD and HOLD)
    log = server.autopilot.mode_log
    i_off = max(i for i, (_, m, _) in enumerate(log) if m is FlightMode.OFFBOARD)
    (_, _, p_off), (_, m_next, p_next) = log[i_off], log[i_off + 1]
    assert m_next is FlightMode.HOLD, [m.name for _, m, _ in log]
    d = p_next - p_off
    assert d[0] == pytest.approx(4.0, abs=0.5), f"east displacement {d[0]:.2f} m (truth)"
    assert abs(d[1]) < 0.3 and abs(d[2]) < 0.3, f"north/up displacement {d[1]:.2f} / {d[2]:.2f} m"
    moved = ev["moved"]
    assert moved["d_east"] == pytest.approx(4.0, abs=0.5) and abs(moved["d_north"]) < 0.3

    # took off to the altitude MAVSDK set through MIS_TAKEOFF_ALT, landed softly, disarmed
    z_hold = p_off[2] - log[0][2][2]
    assert z_hold == pytest.approx(3.0, abs=0.25), f"altitude held after takeoff {z_hold:.2f} m"
    td = server.sim.touchdowns[-1]
    assert td.vertical_velocity_m_s == pytest.approx(-1.5, abs=0.25) and td.tilt_rad < math.radians(5.0), td
    assert td.position_map_m[0] == pytest.approx(p_next[0], abs=0.5), "LAND should come down where it held"
    assert not server.autopilot.armed and server.sim.on_ground

    states = ev["done"]["landed_states"]
    want = ["ON_GROUND", "TAKING_OFF", "IN_AIR", "LANDING", "ON_GROUND"]
    it = iter(states)
    assert all(s in it for s in want), f"landed state transitions {states}"
    modes = ev["done"]["modes"]
    assert all(s in iter(modes) for s in ["HOLD", "TAKEOFF", "HOLD", "OFFBOARD", "HOLD", "LAND"]), modes


def test_mavsdk_offboard_loss_failsafe(mavsdk_vehicle):
    server, port = mavsdk_vehicle
    events = run_client("failsafe", port)
    ev = by_event(events)
    assert "dying" in ev, events
    t_dead = time.monotonic()
    deadline = t_dead + 15.0
    while time.monotonic() < deadline and not (server.sim.on_ground and not server.autopilot.armed):
        time.sleep(0.1)
    log = server.autopilot.mode_log
    names = [m.name for _, m, _ in log]
    i_off = max(i for i, n in enumerate(names) if n == "OFFBOARD")
    assert names[i_off + 1 : i_off + 3] == ["HOLD", "LAND"], f"after offboard loss: {names}"
    t_hold, t_land = log[i_off + 1][0], log[i_off + 2][0]
    assert t_land - t_hold == pytest.approx(FAST_PARAMS["SIM_OBL_LAND_T"], abs=0.1)
    assert server.sim.on_ground and not server.autopilot.armed, "failsafe should end landed and disarmed"
    td = server.sim.touchdowns[-1]
    assert abs(td.vertical_velocity_m_s) < 2.0 and td.tilt_rad < math.radians(5.0), td


def test_threaded_server_runs_in_real_time_and_feeds_step_callback():
    truths = []
    lock = threading.Lock()

    def cb(tr):
        with lock:
            truths.append(tr.time_s)

    sim = MultirotorSim(lambda x, y: 0.0, gnss=GnssNoise.perfect())
    server = SimVehicleServer(sim, ServerConfig(target_port=free_udp_port()), step_callback=cb)
    t0 = time.monotonic()
    server.start()
    time.sleep(1.0)
    server.stop()
    elapsed = time.monotonic() - t0
    with lock:
        n = len(truths)
    assert n == pytest.approx(elapsed * 250, rel=0.15), f"{n} steps in {elapsed:.2f} s"
    assert np.allclose(np.diff(truths), DT)


def test_main_runs_standalone_and_talks_mavlink():
    gcs_port = free_udp_port()
    bind_port = free_udp_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tools.sim.mavlink_vehicle",
            "--target-port",
            str(gcs_port),
            "--bind-port",
            str(bind_port),
            "--duration",
            "4",
            "--perfect-gnss",
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    gcs = RawGcs(gcs_port, bind_port)
    try:
        hb = gcs.wait_for("HEARTBEAT", timeout_s=3.5)
        assert hb.autopilot == M.MAV_AUTOPILOT_PX4
        gcs.send(gcs.mav.param_request_read_encode(1, 1, b"MIS_TAKEOFF_ALT", -1))
        assert gcs.wait_for("PARAM_VALUE").param_value == pytest.approx(2.5)
    finally:
        gcs.close()
        out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err[-2000:]


def test_lockstep_tick_drives_physics_and_reposition_via_command_int():
    """The runner's way: one loop calls tick(now_s); here simulated time runs faster than real time."""
    gcs_port = free_udp_port()
    sim = MultirotorSim(lambda x, y: 0.0, gnss=GnssNoise.perfect())
    server = SimVehicleServer(sim, ServerConfig(target_port=gcs_port))
    server.open()
    gcs = RawGcs(gcs_port, server.local_address[1])
    gcs.sock.setblocking(False)
    now = [100.0]

    def advance(seconds: float) -> None:
        for _ in range(int(round(seconds / 0.02))):
            now[0] += 0.02
            server.tick(now[0])

    def command(msg, cmd):
        gcs.drain()  # the receive buffer overflows with telemetry while time runs fast
        gcs.send(msg)
        advance(0.04)
        gcs.sock.settimeout(0.5)
        try:
            return gcs.wait_for("COMMAND_ACK", lambda m: m.command == cmd, timeout_s=1.0)
        finally:
            gcs.sock.setblocking(False)

    try:
        server.tick(now[0])
        c = gcs.mav.command_long_encode
        assert command(c(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0), 400).result == 0
        assert command(c(1, 1, M.MAV_CMD_NAV_TAKEOFF, 0, *([math.nan] * 7)), 22).result == 0
        advance(5.0)
        assert sim.time_s == pytest.approx(now[0] - 100.0, abs=DT), (
            "physics time follows the tick clock, not the wall"
        )
        lat, lon, _ = server.config.geo.to_geodetic(np.array([5.0, -4.0, 0.0]))
        msg = gcs.mav.command_int_encode(
            1,
            1,
            M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
            M.MAV_CMD_DO_REPOSITION,
            0,
            0,
            -1.0,
            1.0,
            0.0,
            math.nan,
            int(round(lat * 1e7)),
            int(round(lon * 1e7)),
            4.0,
        )
        assert command(msg, M.MAV_CMD_DO_REPOSITION).result == M.MAV_RESULT_ACCEPTED
        advance(8.0)
        tr = server.truth()
        home_z = server.autopilot.home_map_m[2]
        assert np.allclose(tr.position_map_m[:2], [5.0, -4.0], atol=0.2), tr.position_map_m
        assert tr.position_map_m[2] - home_z == pytest.approx(4.0, abs=0.2)
        assert server.mode is FlightMode.HOLD
    finally:
        gcs.close()
        server.stop()


def test_battery_discharges_with_thrust():
    from tools.sim.mavlink_vehicle import BatteryModel

    b = BatteryModel(capacity_mah=5000.0, cells=4)
    v_full = b.voltage_v
    for _ in range(600):
        b.step(0.1, 0.5)  # one minute at half thrust
    expected_a = b.idle_current_a + b.full_thrust_current_a * 0.5**1.5
    assert b.current_a == pytest.approx(expected_a)
    assert b.consumed_mah == pytest.approx(expected_a * 60.0 / 3.6, rel=1e-6)
    assert 0.9 < b.remaining_frac < 1.0 and b.voltage_v < v_full


def test_a_stalled_tick_catches_up_or_skips_and_says_where_physics_time_sits():
    # the loop driving tick() stalls 1 s: within max_catchup_s physics catches up (no skip, the
    # offset stays); beyond it the excess is skipped and time_offset_s grows by it, so physics
    # time + offset is still the tick clock (the runner stamps sensors with that)
    for catchup, skipped in ((2.0, 0.0), (0.25, 0.75)):
        sim = MultirotorSim(lambda x, y: 0.0, gnss=GnssNoise.perfect())
        server = SimVehicleServer(sim, ServerConfig(target_port=free_udp_port(), max_catchup_s=catchup))
        try:
            server.tick(10.0)
            off0 = server.time_offset_s
            assert off0 == pytest.approx(10.0)
            server.tick(11.0)
            assert server.time_offset_s - off0 == pytest.approx(skipped, abs=1e-6)
            assert sim.time_s + server.time_offset_s == pytest.approx(11.0, abs=DT)
            assert server.stats["lag_skips"] == (1 if skipped else 0)
        finally:
            server.stop()


def test_standalone_vehicle_stops_on_sigint_even_when_started_with_sigint_ignored(subprocess_env):
    # A background shell starts its children with SIGINT ignored; the vehicle must still stop on
    # the SIGINT a test or systemd (KillSignal=SIGINT) sends, not hang until killed.
    import signal

    def ignore_sigint():
        signal.signal(signal.SIGINT, signal.SIG_IGN)

    port = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    port.bind(("127.0.0.1", 0))
    target = port.getsockname()[1]
    try:
        p = subprocess.Popen([sys.executable, "-m", "tools.sim.mavlink_vehicle", "--target-port", str(target)],
                             env=subprocess_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                             preexec_fn=ignore_sigint)
        port.settimeout(20)
        port.recvfrom(4096)  # it is up and streaming
        p.send_signal(signal.SIGINT)
        out, _ = p.communicate(timeout=10)
        assert p.returncode == 0, out[-2000:]
    finally:
        port.close()
        if p.poll() is None:
            p.kill()
