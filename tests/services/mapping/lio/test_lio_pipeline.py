"""End-to-end LIO on synthetic flights: a cluttered descent, and flat ground (degenerate)."""

import lio_synth as synth
import numpy as np
import pytest

from services.mapping.lio import LioConfig, LioPipeline, ate, rpe
from services.mapping.lio.geometry import rot_to_quat_xyzw, so3_exp, so3_log


def _config(traj, **kw):
    return LioConfig(T_body_lidar=synth.T_BODY_LIDAR, initial_position_m=tuple(traj.pose(0.0)[1]), **kw)


@pytest.fixture(scope="module")
def descent():
    # hover 0.5 s (static init), then 10 m -> 2 m, 6 m east, 2 m north and back, 1 rad of yaw, +-3 deg tilt
    traj = synth.Trajectory(t_hover=0.5, t_end=6.5, z0=10.0, z_end=2.0, dx=6.0, dy=2.0, yaw_end=1.0)
    world = synth.cluttered_world(seed=1)
    pipe = LioPipeline(_config(traj))
    res, truth = synth.run_pipeline(pipe, world, traj, 0.3, 7.0, n_cols=900)
    return pipe, res, np.array(truth)


def test_descent_over_clutter_is_recovered(descent):
    pipe, res, truth = descent
    assert len(res) >= 60, f"only {len(res)} results, stats {dict(pipe.stats)}"
    est = np.array([r.T_map_body for r in res])
    # same origin by construction (initial position given, yaw 0): no alignment
    e = ate(est, truth, align="none")
    assert e.rmse_m <= 0.10, f"ATE {e.rmse_m:.3f} m (max {e.max_m:.3f} m)"
    assert e.max_m <= 0.20, f"max position error {e.max_m:.3f} m"
    assert e.rot_rmse_rad <= np.deg2rad(1.0), f"rotation RMSE {np.rad2deg(e.rot_rmse_rad):.2f} deg"
    r1 = rpe(est, truth, delta=10)  # 1 s segments
    assert r1.rmse_m <= 0.08, f"RPE over 1 s {r1.rmse_m:.3f} m"
    v_err = np.array(
        [
            np.linalg.norm(
                r.velocity_map_m_s
                - (truth[min(i + 1, len(res) - 1), :3, 3] - truth[max(i - 1, 0), :3, 3]) / 0.2
            )
            for i, r in enumerate(res)
        ]
    )
    assert np.median(v_err) <= 0.15, f"median velocity error {np.median(v_err):.3f} m/s"
    assert all(r.n_residuals_used > 200 for r in res[1:]), "a sweep registered with few residuals"
    assert pipe.stats["registration_rejected"] == 0


def test_descent_map_is_consistent_and_bounded(descent):
    pipe, res, truth = descent
    pts = pipe.map_points()
    assert 1000 < pts.shape[0] <= pipe.map.n * pipe.cfg.max_points_per_voxel
    # ground points of the map lie on z = 0 (the map frame equals the world frame here)
    ground = pts[(np.abs(pts[:, 2]) < 0.3) & (np.linalg.norm(pts[:, :2], axis=1) < 20)]
    assert ground.shape[0] > 500
    assert np.sqrt(np.mean(ground[:, 2] ** 2)) <= 0.05, (
        f"map ground RMS height {np.sqrt(np.mean(ground[:, 2] ** 2)):.3f} m"
    )
    last = res[-1]
    assert last.points_map.dtype == np.float32 and last.points_map.shape[1] == 3
    assert last.covariance.shape == (6, 6) and np.all(np.linalg.eigvalsh(last.covariance) > 0)


def test_flat_ground_is_degenerate_and_held_by_prior():
    # ground only, 6 m up, drifting east at 0.6 m/s with yaw: LiDAR sees z, roll, pitch only
    traj = synth.Hover(z=6.0, vx=0.6, yaw_end=0.3)
    world = synth.World([], ground=True)
    sig = 0.2
    rng = np.random.default_rng(5)

    def prior(pipe, t_ns):  # GNSS-like autopilot position, sigma 0.2 m, no attitude information
        _, p = traj.pose(t_ns * 1e-9)
        pipe.add_prior(
            t_ns, p + sig * rng.standard_normal(3), [0, 0, 0, 1], np.diag([sig**2] * 3 + [1e6] * 3)
        )

    imu = dict(accel_bias=(0.08, -0.06, 0.04))  # lateral accel bias: dead reckoning drifts sideways
    pipe = LioPipeline(_config(traj))
    res, truth = synth.run_pipeline(pipe, world, traj, 0.3, 6.0, n_cols=600, prior_fn=prior, imu_kwargs=imu)
    truth = np.array(truth)
    est = np.array([r.T_map_body for r in res])
    d = est[:, :3, 3] - truth[:, :3, 3]
    lat = np.linalg.norm(d[:, :2], axis=1)
    assert len(res) >= 50
    flagged = np.array([r.degenerate for r in res[1:]])
    assert flagged.mean() >= 0.9, f"degeneracy flagged on {flagged.mean():.0%} of sweeps"
    for r in res[1:]:
        if r.degenerate:
            assert {"x", "y", "rot_z"} <= set(r.degenerate_axes), f"axes {r.degenerate_axes}"
            assert "z" not in r.degenerate_axes, "height is observed by the ground"
    assert np.max(np.abs(d[:, 2])) <= 0.05, f"height error up to {np.max(np.abs(d[:, 2])):.3f} m"
    assert np.max(lat) <= 2.5 * sig, f"lateral error up to {np.max(lat):.2f} m with a {sig} m prior"
    assert np.sqrt(np.mean(lat**2)) <= sig, f"lateral RMS {np.sqrt(np.mean(lat**2)):.2f} m"

    # without the prior the same flight keeps the IMU laterally: it drifts, but the covariance says so
    pipe2 = LioPipeline(_config(traj))
    res2, truth2 = synth.run_pipeline(pipe2, world, traj, 0.3, 6.0, n_cols=600, imu_kwargs=imu)
    d2 = np.array([r.T_map_body[:3, 3] for r in res2]) - np.array(truth2)[:, :3, 3]
    sig_xy = np.sqrt(res2[-1].covariance[0, 0])
    assert np.max(np.abs(d2[:, 2])) <= 0.05, f"height error (no prior) up to {np.max(np.abs(d2[:, 2])):.3f} m"
    assert sig_xy >= 0.5, f"lateral sigma should grow without a prior, is {sig_xy:.2f} m"
    assert np.linalg.norm(d2[-1, :2]) <= 3 * sig_xy, "lateral drift exceeds the reported 3 sigma"


def test_time_offset_and_imu_extrinsic_are_applied():
    # LiDAR clock 30 ms behind the IMU clock; IMU mounted rotated 90 deg about z and upside down
    traj = synth.Trajectory(t_hover=0.5, t_end=3.0, z0=8.0, z_end=6.0, dx=2.0, dy=1.0, yaw_end=0.5)
    world = synth.cluttered_world(seed=1)
    R_imu_body = synth.rot_x(np.array(np.pi)) @ synth.rot_z(np.array(np.pi / 2))
    T_body_imu = np.eye(4)
    T_body_imu[:3, :3] = R_imu_body.T
    lag = 30_000_000
    pipe = LioPipeline(_config(traj, T_body_imu=T_body_imu, time_offset_lidar_to_imu_ns=lag))
    res, truth = synth.run_pipeline(
        pipe, world, traj, 0.3, 2.5, n_cols=600, lidar_clock_lag_ns=lag, R_imu_body=R_imu_body
    )
    assert len(res) >= 20, dict(pipe.stats)
    e = ate(np.array([r.T_map_body for r in res]), np.array(truth))
    assert e.rmse_m <= 0.05, f"ATE {e.rmse_m:.3f} m with clock offset and rotated IMU"
    assert e.rot_max_rad <= np.deg2rad(1.0), f"rotation error {np.rad2deg(e.rot_max_rad):.2f} deg"


def test_rejected_registrations_fall_back_to_the_external_pose():
    # Map matches are refused (max_correction_m tiny) while the IMU has a 2.5 m/s^2 lateral bias:
    # keeping the bare IMU prediction lets it run away (and once far off, every later match is
    # refused too: the closed loop saw km). With an external pose refused sweeps fuse it instead.

    from services.mapping.lio.registration import RegistrationConfig

    traj = synth.Hover(z=6.0, vx=0.6, yaw_end=0.3)
    world = synth.World([], ground=True)
    sig = 0.3
    rng = np.random.default_rng(7)

    def prior(pipe, t_ns):  # GNSS-like position and an attitude, like the autopilot's estimate
        R, p = traj.pose(t_ns * 1e-9)
        cov = np.diag([sig**2] * 3 + [np.radians(2.0) ** 2] * 3)
        pipe.add_prior(t_ns, p + sig * rng.standard_normal(3), rot_to_quat_xyzw(R), cov)

    imu = dict(accel_bias=(2.0, -1.5, 0.0))
    cfg = dict(registration=RegistrationConfig(max_correction_m=0.01), rebuild_after_rejections=10)
    pipe = LioPipeline(_config(traj, **cfg))
    res, truth = synth.run_pipeline(pipe, world, traj, 0.3, 6.0, n_cols=400, prior_fn=prior, imu_kwargs=imu)
    d = np.array([r.T_map_body[:3, 3] for r in res]) - np.array(truth)[:, :3, 3]
    assert pipe.stats["registration_rejected"] >= 0.5 * len(res), "the test needs refused matches"
    assert all(r.degenerate for r in res if r.rejected), "a refused sweep is flagged"
    # refused 10 times in a row while the prior holds the pose: the map starts over there
    rebuilt = [i for i, r in enumerate(res) if r.map_rebuilt]
    assert rebuilt and pipe.stats["map_rebuilt_after_rejections"] == len(rebuilt)
    assert all(res[i].rejected for i in rebuilt) and min(np.diff(rebuilt), default=10) >= 10
    # (with the bare IMU prediction kept on refused sweeps this reaches 3.5 m)
    assert np.max(np.linalg.norm(d, axis=1)) <= 6 * sig, f"error up to {np.max(np.linalg.norm(d, axis=1)):.2f} m"

    pipe2 = LioPipeline(_config(traj, **cfg))
    res2, truth2 = synth.run_pipeline(pipe2, world, traj, 0.3, 6.0, n_cols=400, imu_kwargs=imu)
    assert not any(r.map_rebuilt for r in res2), "no map rebuild without an external pose to anchor it"
    d2 = np.array([r.T_map_body[:3, 3] for r in res2]) - np.array(truth2)[:, :3, 3]
    assert np.linalg.norm(d2[-1, :2]) >= 2 * np.linalg.norm(d[-1, :2]), "the external pose made no difference"


@pytest.mark.parametrize("axes", ["degenerate", "xy_yaw"])
def test_prior_axes_decide_who_holds_x_y_over_structure(axes):
    # over clutter the LiDAR constrains every axis; the autopilot's position is 0.5 m off in x
    # (a GNSS bias). "degenerate": the LiDAR holds x/y, the bias is ignored; "xy_yaw": the LIO
    # frame follows the autopilot in x/y (and yaw) while the LiDAR still holds the height.

    from services.mapping.lio.registration import RegistrationConfig

    traj = synth.Trajectory(t_hover=0.5, t_end=4.0, z0=8.0, z_end=5.0, dx=2.0, dy=1.0, yaw_end=0.3)
    world = synth.cluttered_world(seed=1)
    bias, sig = np.array([0.5, 0.0, 0.0]), 0.2

    def prior(pipe, t_ns):
        R, p = traj.pose(t_ns * 1e-9)
        pipe.add_prior(t_ns, p + bias, rot_to_quat_xyzw(R), np.diag([sig**2] * 3 + [np.radians(2.0) ** 2] * 3))

    pipe = LioPipeline(_config(traj, registration=RegistrationConfig(prior_axes=axes)))
    res, truth = synth.run_pipeline(pipe, world, traj, 0.3, 4.5, n_cols=400, prior_fn=prior)
    d = np.array([r.T_map_body[:3, 3] for r in res]) - np.array(truth)[:, :3, 3]
    late = d[len(d) // 2:]
    assert len(res) >= 30 and pipe.stats["registration_rejected"] == 0
    assert np.max(np.abs(late[:, 2])) <= 0.1, f"height error up to {np.max(np.abs(late[:, 2])):.3f} m"
    if axes == "degenerate":
        assert np.max(np.abs(late[:, 0])) <= 0.15, f"x follows the biased prior: {np.max(np.abs(late[:, 0])):.2f} m"
    else:
        assert np.all(np.abs(late[:, 0] - bias[0]) <= 0.15), f"x does not follow the prior: {late[:, 0].round(2)}"
        assert np.max(np.abs(late[:, 1])) <= 0.15
        assert all(r.prior_used and {"x", "y", "rot_z"} <= set(r.degenerate_axes) for r in res[1:])


@pytest.mark.parametrize("from_prior", [True, False])
def test_a_restart_in_flight_starts_at_the_external_pose(from_prior):
    # the mapping service restarted while the vehicle descends at 1-2 m/s, 8 m up, east of the
    # take-off and yawed, with the service's prior settings (x, y, yaw held by the autopilot's
    # pose). With init_from_prior the new LIO starts where the autopilot says (velocity from its
    # recent track) and maps in its frame; without, at (0, 0, 0) yaw 0, the map 8 m off.

    from services.mapping.lio.registration import RegistrationConfig

    traj = synth.Trajectory(t_hover=0.5, t_end=6.5, z0=10.0, z_end=4.0, dx=6.0, dy=2.0, yaw_end=0.8)
    world = synth.cluttered_world(seed=1)
    rng = np.random.default_rng(3)

    def prior(pipe, t_ns):
        R, p = traj.pose(t_ns * 1e-9)
        pipe.add_prior(t_ns, p + 0.05 * rng.standard_normal(3), rot_to_quat_xyzw(R),
                       np.diag([0.2**2] * 3 + [np.radians(2.0) ** 2] * 3))

    pipe = LioPipeline(LioConfig(T_body_lidar=synth.T_BODY_LIDAR, init_from_prior=from_prior,
                                 registration=RegistrationConfig(prior_axes="xy_yaw")))
    for t in np.arange(2.4, 3.0, 0.1):  # the autopilot's telemetry before the restart
        prior(pipe, int(t * 1e9))
    res, truth = synth.run_pipeline(pipe, world, traj, 3.0, 5.0, n_cols=400, prior_fn=prior, t_imu0=2.8)
    truth = np.array(truth)
    assert len(res) >= 15
    d = np.array([r.T_map_body[:3, 3] for r in res]) - truth[:, :3, 3]
    if from_prior:
        assert pipe.stats["initialised_from_prior"] == 1
        assert np.linalg.norm(d[0]) <= 0.35, f"first pose {np.linalg.norm(d[0]):.2f} m from the truth"
        xy = np.linalg.norm(d[:, :2], axis=1)
        assert np.max(xy) <= 0.5, f"x/y error up to {np.max(xy):.2f} m in the 2 s after the restart"
        assert np.max(np.abs(d[:, 2])) <= 0.3, f"height error up to {np.max(np.abs(d[:, 2])):.2f} m"
        yaw = np.array([np.arctan2(r.T_map_body[1, 0], r.T_map_body[0, 0]) for r in res])
        assert np.max(np.abs(yaw - np.arctan2(truth[:, 1, 0], truth[:, 0, 0]))) <= np.radians(3.0)
    else:
        assert pipe.stats["initialised_from_prior"] == 0
        assert np.linalg.norm(d[0]) >= 5.0, "without the prior the restart starts a frame at the origin"


def test_a_reset_of_the_state_in_flight_waits_for_the_external_pose():
    # reset(keep_state=False) in flight (the mapping service after take-off): with init_from_prior
    # the LIO does not start again at the configured initial pose (the take-off's) while no
    # external pose has come; it starts at the first one, tilted as the vehicle is
    from services.mapping.lio.registration import RegistrationConfig

    traj = synth.Trajectory(t_hover=0.5, t_end=6.5, z0=10.0, z_end=4.0, dx=6.0, dy=2.0, yaw_end=0.8)
    world = synth.cluttered_world(seed=1)

    def prior(pipe, t_ns):
        R, p = traj.pose(t_ns * 1e-9)
        pipe.add_prior(t_ns, p, rot_to_quat_xyzw(R), np.diag([0.05**2] * 3 + [np.radians(2.0) ** 2] * 3))

    pipe = LioPipeline(LioConfig(T_body_lidar=synth.T_BODY_LIDAR, init_from_prior=True,
                                 registration=RegistrationConfig(prior_axes="xy_yaw")))
    res, _ = synth.run_pipeline(pipe, world, traj, 1.0, 2.0, n_cols=400, prior_fn=prior, t_imu0=0.8)
    assert res and pipe.initialized
    pipe.reset(keep_state=False)
    res, _ = synth.run_pipeline(pipe, world, traj, 2.0, 2.6, n_cols=400, t_imu0=1.95)
    assert not res and not pipe.initialized and pipe.stats["restart_waiting_for_prior"] >= 3
    res, truth = synth.run_pipeline(pipe, world, traj, 2.6, 3.6, n_cols=400, prior_fn=prior, t_imu0=2.61)
    assert len(res) >= 6 and pipe.stats["initialised_from_prior"] == 2
    d = np.array([r.T_map_body[:3, 3] for r in res]) - np.array(truth)[:, :3, 3]
    assert np.max(np.linalg.norm(d, axis=1)) <= 0.35, d.round(2)
    tilt = [np.degrees(np.linalg.norm(so3_log(r.T_map_body[:3, :3] @ T[:3, :3].T)[:2]))
            for r, T in zip(res, truth, strict=True)]
    assert max(tilt) < 1.0, np.round(tilt, 2)


def test_the_external_pose_is_interpolated_to_the_sweep_time():
    # Telemetry arrives at its own rate (6-10 Hz) and sweeps are registered late, so the newest
    # pose may be 0.2 s after the sweep: 0.4 m at 2 m/s. The pose used is the one at the sweep's
    # reference time, between the entries either side of it.
    pipe = LioPipeline(LioConfig())
    cov = np.diag([0.04] * 3 + [1e-3] * 3)
    R1 = so3_exp(np.array([0.0, 0.0, 0.2]))
    assert pipe.add_prior(1_000_000_000, [0.0, 0.0, 5.0], [0, 0, 0, 1], cov)
    assert pipe.add_prior(1_150_000_000, [0.3, -0.6, 5.0], rot_to_quat_xyzw(R1), cov)
    pr = pipe._current_prior(1_050_000_000)
    np.testing.assert_allclose(pr.p_map_m, [0.1, -0.2, 5.0], atol=1e-9)
    np.testing.assert_allclose(so3_log(pr.R_map_body), [0.0, 0.0, 0.2 / 3], atol=1e-9)
    # outside the entries: the nearest within prior_max_age_ns, else none
    np.testing.assert_allclose(pipe._current_prior(1_300_000_000).p_map_m, [0.3, -0.6, 5.0])
    np.testing.assert_allclose(pipe._current_prior(900_000_000).p_map_m, [0.0, 0.0, 5.0])
    assert pipe._current_prior(1_400_000_000) is None and pipe._current_prior(700_000_000) is None
    # a gap wider than the age on one side: the near entry alone
    assert pipe.add_prior(1_700_000_000, [3.0, 0.0, 5.0], [0, 0, 0, 1], cov)
    np.testing.assert_allclose(pipe._current_prior(1_200_000_000).p_map_m, [0.3, -0.6, 5.0])


@pytest.mark.parametrize("tilt_std_deg", [0.0, 0.1])
def test_the_autopilot_attitude_holds_the_tilt_an_accelerometer_bias_gives(tilt_std_deg):
    # a take-off from 0.3 m to 8 m over clutter with the accelerometer 0.14 m/s^2 off level (0.84
    # deg of tilt if taken for gravity) and the autopilot's attitude right. The LiDAR sees roll and
    # pitch only against the map, and the map is built in the filter's frame from its first sweep:
    # without the autopilot's tilt (lio.prior_tilt_std_deg 0) the LIO stays ~0.9 deg off the whole
    # climb, 14 cm for ground seen from 10 m; with it, well under that
    from services.mapping.lio.registration import RegistrationConfig

    traj = synth.Trajectory(t_hover=1.0, t_end=5.0, z0=0.3, z_end=8.0, dx=1.0, dy=0.5, yaw_end=0.2)
    world = synth.cluttered_world(seed=1)

    def prior(pipe, t_ns):
        R, p = traj.pose(t_ns * 1e-9)
        pipe.add_prior(t_ns, p, rot_to_quat_xyzw(R), np.diag([0.05**2] * 2 + [0.2**2] + [np.radians(2.0) ** 2] * 3))

    reg = RegistrationConfig(prior_axes="xy_yaw", prior_tilt_std_rad=np.radians(tilt_std_deg))
    pipe = LioPipeline(_config(traj, init_from_prior=True, registration=reg))
    res, truth = synth.run_pipeline(pipe, world, traj, 0.5, 5.5, n_cols=400, prior_fn=prior,
                                    imu_kwargs=dict(accel_bias=(0.12, -0.08, 0.03)))
    assert len(res) >= 45 and pipe.stats["registration_rejected"] == 0
    tilt = np.array([np.degrees(np.linalg.norm(so3_log(r.T_map_body[:3, :3] @ T[:3, :3].T)[:2]))
                     for r, T in zip(res, truth, strict=True)])
    late = tilt[len(tilt) // 2:]  # the climb's second half, 4-8 m up
    if tilt_std_deg == 0:
        assert np.min(late) >= 0.6, f"the bias did not tilt the LIO: {late.round(2)} deg (the test is void)"
    else:
        assert np.max(late) <= 0.35, f"LIO tilt {late.round(2)} deg with the autopilot's attitude held"
