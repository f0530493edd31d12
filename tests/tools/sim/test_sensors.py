"""Camera, LiDAR and IMU against analytic answers, plus determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared_schema.classes import GRASS, PAVED, VEGETATION, WATER
from tools.sim.camera import Camera, CameraError, mount_to_T_body_camera
from tools.sim.imu import Imu, ImuError, truth_from_poses
from tools.sim.lidar import Lidar, LidarError
from tools.sim.scenario import MountConfig, parse_scenario
from tools.sim.sensors import sensors_from_scenario
from tools.sim.world import SimWorld, make_pose

G = 9.80665


# ---------------------------------------------------------------------------------------------
# LiDAR
# ---------------------------------------------------------------------------------------------
def _analytic_flat_hits(lidar: Lidar, T_map_lidar: np.ndarray, half_m: float) -> np.ndarray:
    """(C,B) bool: which beams hit the z = 0 square |x|,|y| <= half_m, and (C,B) ranges."""
    R, o = T_map_lidar[:3, :3], T_map_lidar[:3, 3]
    d = lidar.dirs_lidar.astype(np.float64) @ R.T
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d[..., 2] < 0, -o[2] / d[..., 2], np.inf)
        p = o + d * t[..., None]
    hit = np.isfinite(t) & (np.abs(p[..., 0]) < half_m) & (np.abs(p[..., 1]) < half_m)
    hit &= (t >= lidar.range_min_m) & (t <= lidar.range_max_m)
    return hit, t


def test_lidar_flat_world_matches_analytic_answer(flat_world):
    lidar = Lidar(seed=4)
    T_map_body = make_pose((1.0, -2.0, 10.1), (0.0, 0.0, 0.3))
    T_map_lidar = T_map_body @ lidar.T_body_lidar
    assert abs(T_map_lidar[2, 3] - 10.0) < 1e-9 and T_map_lidar[2, 2] < -0.999, "dome must point down"
    sweep = lidar.render(flat_world, T_map_lidar, stamp_ns=123)
    hit, t_true = _analytic_flat_hits(lidar, T_map_lidar, flat_world.size_m / 2)
    expected = int(hit.sum())
    assert abs(len(sweep) - expected) <= 0.002 * expected, f"{len(sweep)} points, analytic {expected}"
    # dtypes and frames
    assert sweep.xyz_m.dtype == np.float32 and sweep.xyz_m.shape == (len(sweep), 3)
    assert sweep.intensity.dtype == np.float32 and sweep.ring.dtype == np.uint16
    assert sweep.time_offset_s.dtype == np.float32
    # field of view: elevations of each ring equal the beam table, azimuths cover 360 deg
    r = np.linalg.norm(sweep.xyz_m, axis=1)
    el = np.degrees(np.arcsin(np.clip(sweep.xyz_m[:, 2] / r, -1, 1)))
    beam_el = np.degrees(lidar.elevations_rad)[sweep.ring]
    assert np.abs(el - beam_el).max() <= 0.01, "point elevations differ from the beam table"
    assert el.max() == pytest.approx(90.0, abs=0.01) and el.min() >= 0.0
    az = np.degrees(np.arctan2(sweep.xyz_m[:, 1], sweep.xyz_m[:, 0])) % 360
    assert np.histogram(az, bins=36, range=(0, 360))[0].min() > 0, "azimuth coverage has gaps"
    # ranges against the analytic ranges: unbiased, ~3 cm noise
    err = r - t_true[sweep.column, sweep.ring]
    assert abs(err.mean()) <= 0.003, f"range bias {err.mean():.4f} m"
    assert 0.025 <= err.std() <= 0.035, f"range noise std {err.std():.4f} m, configured 0.03"
    # per-point times: column k fires at k/(C*rate)
    assert sweep.time_offset_s.min() == 0.0 and sweep.time_offset_s.max() < 0.1
    assert np.allclose(sweep.time_offset_s, sweep.column / (lidar.n_columns * lidar.rate_hz), atol=1e-6)
    assert (np.diff(sweep.time_offset_s) >= 0).all(), "points not in firing order"
    assert (sweep.label == GRASS).all()


def test_lidar_full_sweep_has_about_57600_points_when_all_rays_hit():
    lidar = Lidar()
    assert lidar.n_beams * lidar.n_columns == 57_600
    # over a large flat world from low height nearly all downward beams hit (the 0 deg beam cannot)
    w = SimWorld(parse_scenario({"world": {"size_m": 400.0, "resolution_m": 1.0, "relief_m": 0.0,
                                           "patch_fraction": 0.0}}))
    sweep = lidar.render(w, make_pose((0, 0, 1.5), (math.pi, 0, 0)), 0)
    hit, _ = _analytic_flat_hits(lidar, make_pose((0, 0, 1.5), (math.pi, 0, 0)), 200.0)
    assert len(sweep) == pytest.approx(hit.sum(), rel=0.002)
    assert len(sweep) >= 57_600 - 2 * lidar.n_columns, f"only {len(sweep)} of 57600 rays returned"


def test_lidar_moving_sweep_is_distorted_and_deskews(flat_world):
    lidar = Lidar(seed=2)
    v = np.array([8.0, 0.0, 0.0])
    pitch_rate = 0.6  # rad/s

    def pose_at(t_ns: int) -> np.ndarray:
        s = t_ns * 1e-9
        return make_pose(np.array([0.0, 0.0, 12.0]) + v * s, (0.0, pitch_rate * s, 0.2)) @ lidar.T_body_lidar

    moving = lidar.render(flat_world, pose_at, stamp_ns=0)
    static = lidar.render(flat_world, pose_at(0), stamp_ns=0)
    # naive: every point through the sweep-start pose; deskewed: through its own firing pose
    poses = np.stack([pose_at(int(t)) for t in lidar.column_times_ns(0)])

    def to_map(sweep, per_point: bool) -> np.ndarray:
        P = poses[sweep.column] if per_point else np.broadcast_to(poses[0], (len(sweep), 4, 4))
        return np.einsum("nij,nj->ni", P[:, :3, :3], sweep.xyz_m.astype(np.float64)) + P[:, :3, 3]

    naive = to_map(moving, per_point=False)
    deskewed = to_map(moving, per_point=True)
    z_naive = np.sqrt(np.mean(naive[:, 2] ** 2))
    z_desk = np.sqrt(np.mean(deskewed[:, 2] ** 2))
    z_static = np.sqrt(np.mean(to_map(static, per_point=False)[:, 2] ** 2))
    assert z_desk <= 0.05, f"deskewed sweep off the ground by {z_desk:.3f} m rms"
    assert z_static <= 0.05, f"static sweep off the ground by {z_static:.3f} m rms"
    assert z_naive >= 10 * z_desk, f"moving sweep not distorted: naive {z_naive:.3f} vs deskewed {z_desk:.3f} m"
    # the naive error grows with the time into the sweep (motion distortion, not noise)
    early = moving.time_offset_s < 0.02
    late = moving.time_offset_s > 0.08
    e_early = np.abs(naive[early] - deskewed[early]).mean()
    e_late = np.abs(naive[late] - deskewed[late]).mean()
    assert e_late >= 3 * e_early, f"distortion early {e_early:.3f} m, late {e_late:.3f} m"
    # an array of per-column poses gives the same sweep as the callable, and so do body poses
    again = lidar.render(flat_world, poses, stamp_ns=0)
    assert again.xyz_m.tobytes() == moving.xyz_m.tobytes()
    from_body = lidar.render_from_body(flat_world, lambda t: pose_at(t) @ np.linalg.inv(lidar.T_body_lidar), 0)
    assert len(from_body) == len(moving)
    assert np.abs(from_body.xyz_m - moving.xyz_m).max() <= 1e-3, "body-pose sweep differs from lidar-pose sweep"


def test_lidar_rejects_bad_poses(flat_world):
    lidar = Lidar(n_columns=90)
    with pytest.raises(LidarError):
        lidar.render(flat_world, np.eye(3))
    bad = np.eye(4)
    bad[0, 3] = np.nan
    with pytest.raises(LidarError):
        lidar.render(flat_world, bad)


def test_lidar_sees_water_rarely(test_world, layout):
    lidar = Lidar(seed=1)
    wx, wy = layout["water"]
    z = float(test_world.height_at(wx, wy)) + 6.0
    sweep = lidar.render(test_world, make_pose((wx, wy, z), (math.pi, 0, 0)), 0)
    hit, _ = _analytic_flat_hits(lidar, make_pose((0, 0, 6.0), (math.pi, 0, 0)), 5.0)  # beams into a 10 m box
    n_water = int((sweep.label == WATER).sum())
    assert n_water <= 0.15 * hit.sum(), f"{n_water} water returns of ~{hit.sum()} beams on water"


# ---------------------------------------------------------------------------------------------
# camera
# ---------------------------------------------------------------------------------------------
def _project(cam: Camera, T_map_camera: np.ndarray, p_map: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    T_cm = np.linalg.inv(T_map_camera)
    pc = p_map @ T_cm[:3, :3].T + T_cm[:3, 3]
    uv, inside = cam.info.project(pc)
    return uv, inside, pc


def test_camera_defaults_like_d435_colour():
    cam = Camera()
    h, v = cam.fov_deg
    assert abs(h - 69.0) < 0.1 and 40.0 <= v <= 46.0, f"fov {h:.1f} x {v:.1f} deg"
    assert cam.info.K.shape == (3, 3) and cam.info.D.shape == (5,)
    # nadir mount: the optical axis is body -z, image up is body forward
    R = cam.T_body_camera[:3, :3]
    assert np.allclose(R[:, 2], [0, 0, -1]) and np.allclose(R[:, 1], [-1, 0, 0])
    assert abs(np.linalg.det(R) - 1) < 1e-9
    tilted = mount_to_T_body_camera(MountConfig(rpy_deg=(0.0, -20.0, 0.0)))
    assert tilted[0, 2] > 0.3, "pitch -20 deg should tilt the view forward"


def test_camera_labels_match_the_world_at_projected_points(test_world, layout):
    w = test_world
    cam = Camera(640, 384, seed=1)
    T_map_body = make_pose((-2.0, -4.0, 50.0), (0.04, -0.06, 0.35))
    T_map_camera = T_map_body @ cam.T_body_camera
    frame = cam.render(w, T_map_camera, stamp_ns=0)
    assert frame.rgb.shape == (384, 640, 3) and frame.rgb.dtype == np.uint8
    assert frame.labels.shape == (384, 640) and frame.labels.dtype == np.uint8
    tree = w.objects[[o.kind for o in w.objects].index("tree")]
    checks = {
        "pad": (np.array([*layout["pad"], float(w.height_at(*layout["pad"]))]), PAVED),
        "water": (np.array([*layout["water"], float(w.height_at(*layout["water"]))]), WATER),
        "tree top": (np.array([*tree.center_xy, tree.top_z - 0.05]), VEGETATION),
    }
    for name, (p, cls) in checks.items():
        uv, inside, pc = _project(cam, T_map_camera, p[None])
        assert inside[0], f"{name} not in view at {uv[0]}"
        u, v = np.rint(uv[0]).astype(int)
        assert frame.labels[v, u] == cls, f"{name}: label {frame.labels[v, u]} at pixel ({u},{v}), expected {cls}"
        if name != "tree top":
            assert abs(frame.depth_m[v, u] - pc[0, 2]) <= 0.1, f"{name}: depth {frame.depth_m[v, u]} vs {pc[0, 2]}"
            assert np.linalg.norm(frame.points_m[v, u] - p) <= 0.15, f"{name}: hit point {frame.points_m[v, u]}"


def test_camera_with_distortion_labels_projected_points(test_world, layout):
    w = test_world
    D = np.array([-0.12, 0.03, 0.0, 0.0, 0.0])
    cam = Camera(320, 192, D=D, seed=1)
    T_map_camera = make_pose((layout["pad"][0] + 8.0, layout["pad"][1] + 10.0, 30.0), (0, 0, 0)) @ cam.T_body_camera
    frame = cam.render(w, T_map_camera)
    p = np.array([[*layout["pad"], float(w.height_at(*layout["pad"]))]])
    uv, inside, pc = _project(cam, T_map_camera, p)
    assert inside[0]
    ideal = cam.info.K @ (pc[0] / pc[0, 2])
    assert np.linalg.norm(ideal[:2] - uv[0]) > 2.0, "distortion should move an off-centre point"
    u, v = np.rint(uv[0]).astype(int)
    assert frame.labels[v, u] == PAVED


def test_camera_textures_distinguish_classes_with_variation(test_world, layout):
    cam = Camera(320, 192, seed=1)
    T = make_pose((layout["pad"][0], layout["pad"][1], 14.0), (0, 0, 0)) @ cam.T_body_camera
    f = cam.render(test_world, T)
    rgb = f.rgb.reshape(-1, 3).astype(float)
    lab = f.labels.ravel()
    paved, grass = rgb[lab == PAVED], rgb[lab == GRASS]
    assert len(paved) > 1000 and len(grass) > 1000
    gap = np.abs(paved.mean(0) - grass.mean(0)).max()
    assert gap >= 20, f"paved and grass mean colours only {gap:.1f} apart"
    assert paved.std(0).min() >= 3 and grass.std(0).min() >= 3, "textures have no variation"
    # lighting changes the image (brightness variation) but not the labels
    from tools.sim.scenario import LightingConfig

    dim = cam.render(test_world, T, lighting=LightingConfig(brightness=0.6, sun_elevation_deg=30.0))
    assert dim.rgb.mean() < f.rgb.mean() - 10
    assert (dim.labels == f.labels).all()


def test_camera_rejects_bad_pose(test_world):
    cam = Camera(64, 48)
    for bad in (np.full((4, 4), np.nan), np.eye(3)):
        with pytest.raises(CameraError):
            cam.render(test_world, bad)
        with pytest.raises(CameraError):
            cam.render_rgb(test_world, bad)


def test_the_published_image_is_the_rendered_frames(test_world, layout):
    # render_rgb (what the simulator publishes) is render's image, without the truth images:
    # the same pixels over the pad, the water and the tree, at a tilt
    cam = Camera(160, 96, seed=5)
    for (x, y), h in ((layout["pad"], 12.0), (layout["water"], 20.0), (layout["tree"], 15.0)):
        T = make_pose((x, y, h), (0.05, -0.04, 0.7)) @ cam.T_body_camera
        fr = cam.render(test_world, T, stamp_ns=123)
        assert np.array_equal(cam.render_rgb(test_world, T, stamp_ns=123), fr.rgb)
        assert fr.rgb.std() > 5  # an image, not a blank


# ---------------------------------------------------------------------------------------------
# IMU
# ---------------------------------------------------------------------------------------------
def _rest(imu: Imu, n: int, R: np.ndarray | None = None, omega=(0.0, 0.0, 0.0)):
    R = np.eye(3) if R is None else R
    t = imu.sample_times(0, n * imu.period_ns)
    return imu.sample(t, np.broadcast_to(R, (n, 3, 3)), np.broadcast_to(omega, (n, 3)), np.zeros((n, 3)))


def test_imu_at_rest_reads_gravity_up_and_no_rotation():
    imu = Imu(seed=7)
    s = _rest(imu, 2000)  # 10 s at 200 Hz
    assert len(s) == 2000 and np.all(np.diff(s.stamp_ns) == 5_000_000)
    mean_a, mean_g = s.accel_mps2.mean(0), s.gyro_radps.mean(0)
    # turn-on bias std 0.02 m/s^2 and 1e-3 rad/s, random walk over 10 s, white noise / sqrt(N)
    err_a = np.abs(mean_a - [0, 0, G]).max()
    err_g = np.abs(mean_g).max()
    assert err_a <= 0.12, f"accel at rest off gravity by {err_a:.4f} m/s^2 (mean {mean_a})"
    assert err_g <= 0.006, f"gyro at rest reads {mean_g} rad/s"
    # white noise std = density * sqrt(rate)
    sa = np.std(np.diff(s.accel_mps2, axis=0), axis=0) / math.sqrt(2)
    sg = np.std(np.diff(s.gyro_radps, axis=0), axis=0) / math.sqrt(2)
    assert np.allclose(sa, 4.0e-3 * math.sqrt(200), rtol=0.15), f"accel noise {sa}"
    assert np.allclose(sg, 3.39e-4 * math.sqrt(200), rtol=0.15), f"gyro noise {sg}"


def test_imu_tilted_and_rotating():
    imu = Imu(seed=1, accel_bias_init_mps2=0.0, gyro_bias_init_radps=0.0)
    R = make_pose(rpy_rad=(math.radians(30), 0, 0))[:3, :3]
    s = _rest(imu, 400, R, omega=(0.0, 0.0, 1.0))
    expect = R.T @ np.array([0, 0, G])
    assert np.abs(s.accel_mps2.mean(0) - expect).max() <= 0.02, f"{s.accel_mps2.mean(0)} vs {expect}"
    assert abs(s.gyro_radps.mean(0)[2] - 1.0) <= 0.002
    # accelerating at 2 m/s^2 east, level: body x reads +2
    s2 = imu.sample(imu.sample_times(400 * imu.period_ns, 600 * imu.period_ns), np.eye(3), np.zeros(3), [2.0, 0, 0])
    assert abs(s2.accel_mps2[:, 0].mean() - 2.0) <= 0.02


def test_imu_is_deterministic_and_checks_input():
    a, b, c = Imu(seed=3), Imu(seed=3), Imu(seed=4)
    sa, sb, sc = _rest(a, 20), _rest(b, 20), _rest(c, 20)
    assert sa.accel_mps2.tobytes() == sb.accel_mps2.tobytes() and sa.gyro_radps.tobytes() == sb.gyro_radps.tobytes()
    assert sa.accel_mps2.tobytes() != sc.accel_mps2.tobytes()
    with pytest.raises(ImuError):  # time going backwards after the last call
        a.sample(0, np.eye(3), np.zeros(3), np.zeros(3))
    with pytest.raises(ImuError):
        Imu().sample([1, 2], np.eye(3), [np.nan, 0, 0], np.zeros(3))


def test_truth_from_poses_on_a_circle():
    r, wz = 10.0, 0.5
    t = np.arange(0, 400) * 5_000_000
    s = t * 1e-9
    poses = np.stack([make_pose((r * math.cos(wz * x), r * math.sin(wz * x), 5.0), (0, 0, wz * x + math.pi / 2))
                      for x in s])
    R, omega, acc = truth_from_poses(t, poses)
    mid = slice(2, -2)
    assert np.allclose(omega[mid], [0, 0, wz], atol=1e-6)
    assert np.allclose(np.linalg.norm(acc[mid, :2], axis=1), r * wz * wz, rtol=1e-3)
    imu = Imu(seed=0, accel_bias_init_mps2=0, gyro_bias_init_radps=0)
    out = imu.sample(t, R, omega, acc)
    # body-x is along the velocity, body-y points to the centre: centripetal on +y
    assert abs(out.accel_mps2[mid, 1].mean() - r * wz * wz) <= 0.02


# ---------------------------------------------------------------------------------------------
# determinism across builds
# ---------------------------------------------------------------------------------------------
def test_same_scenario_and_seed_give_identical_sensor_data(world_dicts):
    make, _ = world_dicts

    def run(seed: int):
        scn = parse_scenario(make(size_m=40.0, seed=seed), overrides={"camera": {"width": 160, "height": 96},
                                                                      "lidar": {"n_columns": 360}})
        w = SimWorld(scn)
        cam, lidar, imu = sensors_from_scenario(scn)
        T = make_pose((3.0, 2.0, 20.0), (0.05, 0.02, 0.7))
        f = cam.render(w, T @ cam.T_body_camera, stamp_ns=1_000_000)
        s = lidar.render(w, T @ lidar.T_body_lidar, stamp_ns=1_000_000)
        i = _rest(imu, 20)
        return f.rgb.tobytes() + f.labels.tobytes(), s.xyz_m.tobytes() + s.intensity.tobytes(), i.accel_mps2.tobytes()

    a, b, c = run(5), run(5), run(6)
    assert a[0] == b[0], "camera frames differ for the same scenario and seed"
    assert a[1] == b[1], "LiDAR sweeps differ for the same scenario and seed"
    assert a[2] == b[2], "IMU samples differ for the same scenario and seed"
    assert a[0] != c[0] and a[1] != c[1] and a[2] != c[2], "a different seed gave identical data"
