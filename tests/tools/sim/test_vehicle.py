"""Dynamics core: hover, velocity response, limits, touchdown, wind, estimate, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tools.sim.vehicle import (
    GRAVITY_M_S2,
    ControllerGains,
    GnssLikeEstimator,
    GnssNoise,
    MultirotorParams,
    MultirotorSim,
    Setpoint,
    VehicleInputError,
    WindModel,
    attitude_from_body_z_and_yaw,
    quat_to_rotmat,
    rotmat_to_quat,
)

DT = 1.0 / 250.0


def flat(z: float = 0.0):
    return lambda x, y: z


def run(sim: MultirotorSim, seconds: float, record=None) -> list:
    out = []
    for _ in range(int(round(seconds / DT))):
        sim.step(DT)
        if record is not None:
            out.append(record(sim))
    return out


def hovering_sim(alt_m: float = 3.0, **kw) -> MultirotorSim:
    kw.setdefault("gnss", GnssNoise.perfect())
    sim = MultirotorSim(flat(0.0), **kw)
    sim.set_armed(True)
    sim.set_setpoint(Setpoint.hold_position([0.0, 0.0, alt_m], yaw_rad=0.0))
    run(sim, 8.0)
    return sim


def tilt_deg(sim: MultirotorSim) -> float:
    return math.degrees(math.acos(min(1.0, sim.R[2, 2])))


def test_rotation_helpers_round_trip():
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = rng.standard_normal(4)
        q /= np.linalg.norm(q)
        R = quat_to_rotmat(q)
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-12)
        q2 = rotmat_to_quat(R)
        assert min(np.linalg.norm(q2 - q), np.linalg.norm(q2 + q)) < 1e-9
    R = attitude_from_body_z_and_yaw(np.array([0.0, 0.0, 1.0]), math.pi / 2)
    assert np.allclose(R[:, 0], [0.0, 1.0, 0.0], atol=1e-12), "yaw pi/2 must face north (map +y)"


def test_starts_at_rest_on_ground_and_disarmed_stays():
    sim = MultirotorSim(flat(1.25), gnss=GnssNoise.perfect())
    assert sim.on_ground and not sim.armed
    assert sim.pos[2] == pytest.approx(1.25 + sim.params.gear_height_m)
    run(sim, 1.0)
    tr = sim.truth()
    assert np.allclose(tr.velocity_map_m_s, 0.0) and tr.on_ground
    f = tr.specific_force_body_m_s2()
    assert np.allclose(f, [0.0, 0.0, GRAVITY_M_S2], atol=1e-9), (
        f"at rest the accelerometer reads +g up, got {f}"
    )


def test_hover_holds_altitude():
    sim = hovering_sim(3.0)
    zs = np.array(run(sim, 5.0, lambda s: (s.pos[2], np.linalg.norm(s.vel), np.linalg.norm(s.pos[:2]))))
    err = np.abs(zs[:, 0] - 3.0).max()
    assert err < 0.05, f"hover altitude error {err:.3f} m"
    assert zs[:, 1].max() < 0.05, f"hover speed {zs[:, 1].max():.3f} m/s"
    assert zs[:, 2].max() < 0.02, f"hover horizontal drift {zs[:, 2].max():.3f} m"
    # thrust balances weight in a steady hover
    assert sim.thrust_n == pytest.approx(sim.params.mass_kg * GRAVITY_M_S2, rel=0.02)
    f = sim.truth().specific_force_body_m_s2()
    assert f[2] == pytest.approx(GRAVITY_M_S2, abs=0.05), f"hover specific force {f}"


def test_velocity_setpoint_reached_within_time_constant():
    sim = hovering_sim(3.0)
    v_cmd = 2.0
    sim.set_setpoint(
        Setpoint(
            velocity_map_m_s=np.array([v_cmd, 0.0, np.nan]),
            position_map_m=np.array([np.nan, np.nan, 3.0]),
            yaw_rad=0.0,
        )
    )
    vx = np.array(run(sim, 4.0, lambda s: s.vel[0]))
    t = (np.arange(len(vx)) + 1) * DT
    t63 = t[np.argmax(vx >= 0.63 * v_cmd)]
    # slew (5 m/s^2 -> 0.4 s) + velocity loop (1/1.8 s) + attitude lag: about a second
    assert 0.3 < t63 < 1.2, f"63 % of the velocity step after {t63:.2f} s"
    late = vx[t > 3.0]
    assert np.abs(late - v_cmd).max() < 0.1, f"velocity after 3 s off by {np.abs(late - v_cmd).max():.3f} m/s"
    assert abs(sim.pos[2] - 3.0) < 0.1, f"altitude lost during the manoeuvre: {sim.pos[2]:.2f} m"


def test_thrust_and_tilt_limits_respected():
    gains = ControllerGains(
        z_vel_max_up_m_s=100.0, xy_vel_max_m_s=100.0, xy_acc_max_m_s2=1e3, z_acc_max_m_s2=1e3
    )
    sim = hovering_sim(3.0, gains=gains)
    p = sim.params
    # Demand absurd acceleration up and sideways: the controller must saturate, not exceed.
    sim.set_setpoint(
        Setpoint(velocity_map_m_s=np.array([50.0, 0.0, 50.0]), accel_map_m_s2=np.array([30.0, 0.0, 30.0]))
    )
    rec = np.array(run(sim, 1.5, lambda s: (s.thrust_n, s.acc[2], tilt_deg(s))))
    assert rec[:, 0].max() <= p.max_thrust_n + 1e-9, (
        f"thrust {rec[:, 0].max():.2f} N > max {p.max_thrust_n:.2f} N"
    )
    assert rec[:, 0].max() > 0.95 * p.max_thrust_n, "thrust should saturate at its limit"
    a_up_max = (p.max_thrust_n - p.mass_kg * GRAVITY_M_S2) / p.mass_kg
    assert rec[:, 1].max() <= a_up_max + 1e-6, (
        f"vertical acceleration {rec[:, 1].max():.2f} > {a_up_max:.2f} m/s^2"
    )
    # vertical priority keeps only the horizontal margin (MPC_THR_XY_MARG) for the sideways demand
    margin_tilt = math.degrees(
        math.atan(gains.thr_xy_margin_frac / math.sqrt(1 - gains.thr_xy_margin_frac**2))
    )
    assert rec[-50:, 2].max() == pytest.approx(margin_tilt, abs=1.5), f"tilt {rec[-50:, 2].max():.1f} deg"

    # Sideways only (altitude held): the tilt saturates at its limit, never beyond.
    sim = hovering_sim(3.0, gains=gains)
    sim.set_setpoint(
        Setpoint(
            velocity_map_m_s=np.array([50.0, 0.0, np.nan]),
            position_map_m=np.array([np.nan, np.nan, 3.0]),
            accel_map_m_s2=np.array([30.0, 0.0, np.nan]),
        )
    )
    rec = np.array(run(sim, 1.5, lambda s: (s.thrust_n, tilt_deg(s))))
    tilt_max = math.degrees(gains.tilt_max_rad)
    assert rec[:, 1].max() <= tilt_max + 0.5, f"tilt {rec[:, 1].max():.1f} deg > limit {tilt_max:.1f} deg"
    assert rec[:, 1].max() > tilt_max - 1.0, (
        f"sideways demand should reach the tilt limit, got {rec[:, 1].max():.1f}"
    )
    assert rec[:, 0].max() <= p.max_thrust_n + 1e-9


@pytest.mark.parametrize("ground_z", [0.0, 2.0])
def test_touchdown_recorded_with_position_tilt_and_vertical_speed(ground_z):
    sim = MultirotorSim(flat(ground_z), gnss=GnssNoise.perfect(), initial_xy_map_m=(1.0, -2.0))
    sim.set_armed(True)
    sim.set_setpoint(Setpoint.hold_position([4.0, 3.0, ground_z + 4.0], yaw_rad=0.3))
    run(sim, 10.0)
    assert not sim.on_ground and len(sim.touchdowns) == 0
    v_desc = 0.9
    sim.set_setpoint(
        Setpoint(
            position_map_m=np.array([4.0, 3.0, np.nan]),
            velocity_map_m_s=np.array([np.nan, np.nan, -v_desc]),
            yaw_rad=0.3,
        )
    )
    run(sim, 8.0)
    assert len(sim.touchdowns) == 1, f"expected one touchdown, got {sim.touchdowns}"
    td = sim.touchdowns[0]
    assert np.hypot(td.position_map_m[0] - 4.0, td.position_map_m[1] - 3.0) < 0.05, td.position_map_m
    assert td.ground_z_m == pytest.approx(ground_z)
    assert td.vertical_velocity_m_s == pytest.approx(-v_desc, abs=0.1), td
    assert td.tilt_rad < math.radians(3.0), f"tilt at touchdown {math.degrees(td.tilt_rad):.1f} deg"
    assert td.horizontal_speed_m_s < 0.1
    # at rest afterwards, on the terrain, yaw kept
    assert sim.on_ground and sim.at_rest
    assert sim.pos[2] == pytest.approx(ground_z + sim.params.gear_height_m)
    assert np.allclose(sim.vel, 0.0)
    assert sim.yaw_rad == pytest.approx(0.3, abs=0.02)


def test_a_ground_ceiling_changes_no_touchdown_and_spares_the_exact_ground_in_the_air():
    # a 3 m step (a roof) on a slope: the ceiling is the step's top, a little over, per 1 m cell
    def ground(x, y):
        calls[0] += 1
        return 0.1 * x + (3.0 if 3.0 <= x <= 6.0 else 0.0)

    def ceiling(x, y):
        return 0.1 * (math.floor(x) + 1.0) + (3.0 if 2.0 <= x <= 7.0 else 0.0) + 0.01

    tds = []
    for ceil in (None, ceiling):
        calls = [0]
        sim = MultirotorSim(ground, ground_ceiling=ceil, gnss=GnssNoise.perfect(), initial_xy_map_m=(0.0, 0.0))
        sim.set_armed(True)
        sim.set_setpoint(Setpoint.hold_position([4.5, 0.0, 8.0]))
        run(sim, 12.0)
        in_air = calls[0]
        sim.set_setpoint(Setpoint(position_map_m=np.array([4.5, 0.0, np.nan]),
                                  velocity_map_m_s=np.array([np.nan, np.nan, -0.8])))
        run(sim, 10.0)
        assert len(sim.touchdowns) == 1
        tds.append((sim.touchdowns[0], in_air))
    (a, calls_a), (b, calls_b) = tds
    assert b.time_s == a.time_s and np.array_equal(b.position_map_m, a.position_map_m)
    assert b.ground_z_m == pytest.approx(3.45, abs=0.01) and b.vertical_velocity_m_s == a.vertical_velocity_m_s
    assert calls_b < calls_a / 10  # the climb and the hover took the exact ground on every step


def test_rests_aligned_with_slope_and_hard_landing_speed_recorded():
    slope = 0.2  # dz/dx
    sim = MultirotorSim(lambda x, y: slope * x, gnss=GnssNoise.perfect())
    assert math.degrees(math.acos(sim.R[2, 2])) == pytest.approx(math.degrees(math.atan(slope)), abs=0.1)
    sim.set_armed(True)
    sim.set_setpoint(Setpoint.hold_position([0.0, 0.0, 3.0]))
    run(sim, 6.0)
    sim.set_armed(False)  # motors off in the air: free fall
    run(sim, 2.0)
    td = sim.touchdowns[-1]
    fall_m = 3.0 - sim.params.gear_height_m
    v_free = math.sqrt(2 * GRAVITY_M_S2 * fall_m)
    # drag slows it a little; it is a hard landing either way
    assert -v_free - 0.05 < td.vertical_velocity_m_s < -0.85 * v_free, td
    assert sim.on_ground and np.allclose(sim.vel, 0.0)


def test_wind_pushes_uncontrolled_vehicle_and_controller_rejects_it():
    wind_e = 5.0
    # (a) no horizontal control: the vehicle drifts with the wind, first order with tau = m / k
    gains = ControllerGains(xy_vel_p=0.0, xy_vel_i=0.0, xy_vel_d=0.0)
    sim = hovering_sim(3.0, gains=gains)
    sim.wind = WindModel((wind_e, 0.0, 0.0), 0.0, seed=3)
    sim.set_setpoint(
        Setpoint(
            position_map_m=np.array([np.nan, np.nan, 3.0]), velocity_map_m_s=np.array([0.0, 0.0, np.nan])
        )
    )
    run(sim, 5.0)
    tau = sim.params.mass_kg / sim.params.drag_n_per_m_s[0]
    expected = wind_e * (1.0 - math.exp(-5.0 / tau))
    assert sim.vel[0] == pytest.approx(expected, rel=0.1), (
        f"downwind speed {sim.vel[0]:.2f}, expected {expected:.2f}"
    )
    assert abs(sim.vel[1]) < 0.05

    # (b) position hold: pushed downwind first, then the integrator brings it back, leaning into the wind
    sim = hovering_sim(3.0)
    sim.wind = WindModel((wind_e, 0.0, 0.0), 0.0, seed=3)
    xs = np.array(run(sim, 15.0, lambda s: s.pos[0]))
    assert xs.max() > 0.1, f"wind should push the vehicle downwind, max {xs.max():.3f} m"
    assert abs(xs[-1]) < 0.1, f"position hold should recover, still {xs[-1]:.3f} m off"
    assert sim.R[0, 2] < -0.05, "the thrust must lean against the (eastward) wind"


def test_wind_gusts_statistics_and_seed():
    w = WindModel((1.0, 2.0, 0.0), (1.0, 1.0, 0.3), gust_tau_s=1.0, seed=7)
    samples = np.array([w.step(0.05).copy() for _ in range(20000)])
    assert np.allclose(samples.mean(axis=0), [1.0, 2.0, 0.0], atol=0.15), samples.mean(axis=0)
    assert np.allclose(samples.std(axis=0), [1.0, 1.0, 0.3], rtol=0.15), samples.std(axis=0)
    lag = int(1.0 / 0.05)
    x = samples[:, 0] - samples[:, 0].mean()
    rho = float(x[:-lag] @ x[lag:] / (x @ x))
    assert rho == pytest.approx(math.exp(-1.0), abs=0.1), f"gust autocorrelation at tau: {rho:.2f}"
    w2 = WindModel((1.0, 2.0, 0.0), (1.0, 1.0, 0.3), gust_tau_s=1.0, seed=7)
    assert np.array_equal(np.array([w2.step(0.05).copy() for _ in range(100)]), samples[:100])


def test_gnss_estimate_drifts_like_random_walk_plus_white_noise():
    noise = GnssNoise(
        pos_random_walk_m_sqrt_s=(0.02, 0.02, 0.04),
        pos_bias_tau_s=300.0,
        pos_white_m=(0.03, 0.03, 0.05),
        vel_white_m_s=0.02,
        update_rate_hz=10.0,
    )
    T, dt, n = 100.0, 0.1, 300
    err = np.zeros((n, 3))
    for k in range(n):
        est = GnssLikeEstimator(noise, np.random.default_rng(1000 + k))
        for _ in range(int(T / dt)):
            est.step(dt)
        p, _ = est.estimate(np.zeros(3), np.zeros(3))
        err[k] = p
    rw = np.array(noise.pos_random_walk_m_sqrt_s)
    tau = noise.pos_bias_tau_s
    bias_std = rw * math.sqrt(tau / 2.0 * (1.0 - math.exp(-2.0 * T / tau)))
    expected = np.sqrt(bias_std**2 + np.array(noise.pos_white_m) ** 2)
    assert np.allclose(err.std(axis=0), expected, rtol=0.2), (
        f"estimate error std {err.std(axis=0)} vs {expected}"
    )
    assert np.allclose(err.mean(axis=0), 0.0, atol=3 * expected / math.sqrt(n))


def test_controller_flies_on_the_estimate_not_the_truth():
    noise = GnssNoise(
        pos_random_walk_m_sqrt_s=(0.2, 0.2, 0.0),
        pos_bias_tau_s=math.inf,
        pos_white_m=(0.0, 0.0, 0.0),
        vel_white_m_s=0.0,
    )
    sim = hovering_sim(3.0, gnss=noise, seed=5)
    run(sim, 20.0)
    est = sim.estimate()
    bias = est.position_map_m - sim.pos
    assert np.hypot(*bias[:2]) > 0.3, f"with this walk the bias should have grown, got {bias}"
    # the estimate sits on the setpoint; the truth is off by the bias
    assert np.hypot(*est.position_map_m[:2]) < 0.15, f"estimate off the setpoint: {est.position_map_m}"
    assert np.hypot(*(sim.pos[:2] + bias[:2])) < 0.15


def test_deterministic_for_a_seed():
    def trajectory(seed: int) -> np.ndarray:
        sim = MultirotorSim(
            flat(), gnss=GnssNoise(), wind=WindModel((2.0, 0.0, 0.0), 1.0, seed=seed + 100), seed=seed
        )
        sim.set_armed(True)
        sim.set_setpoint(Setpoint.hold_position([1.0, 2.0, 3.0]))
        return np.array(run(sim, 4.0, lambda s: s.pos.copy()))

    a, b, c = trajectory(1), trajectory(1), trajectory(2)
    assert np.array_equal(a, b), "same seed must give the same trajectory"
    assert not np.allclose(a, c), "a different seed must change noise and gusts"


def test_bad_setpoints_are_dropped_and_counted():
    sim = hovering_sim(3.0)
    good = sim.setpoint
    assert not sim.set_setpoint(Setpoint())  # nothing set
    assert not sim.set_setpoint(Setpoint(position_map_m=np.array([np.inf, 0.0, 1.0])))
    assert not sim.set_setpoint(Setpoint(position_map_m=np.array([1.0, 2.0])))  # wrong shape
    assert sim.dropped_setpoints == 3
    assert sim.setpoint is good
    run(sim, 1.0)
    assert abs(sim.pos[2] - 3.0) < 0.05
    with pytest.raises(VehicleInputError):
        sim.step(float("nan"))
    with pytest.raises(VehicleInputError):
        MultirotorSim(lambda x, y: float("nan"))


def test_heavier_frame_needs_more_thrust_but_same_params_api():
    params = MultirotorParams(mass_kg=3.0, thrust_to_weight=1.6)
    sim = hovering_sim(2.0, params=params)
    assert abs(sim.pos[2] - 2.0) < 0.05
    assert sim.thrust_n == pytest.approx(3.0 * GRAVITY_M_S2, rel=0.02)
