"""The simulator's sensors in one place: camera, LiDAR and IMU (see camera.py, lidar.py, imu.py).

    from tools.sim.sensors import Camera, Lidar, Imu, sensors_from_scenario
    cam, lidar, imu = sensors_from_scenario(scenario)

All three are pure and deterministic: a camera frame or LiDAR sweep is a function of
(world, pose, stamp_ns, seed); the IMU is stateful (bias random walk) with a seeded Generator.
"""

from __future__ import annotations

from .camera import Camera, CameraError, CameraFrame, CameraInfo, mount_to_T_body_camera
from .imu import Imu, ImuError, ImuSamples, truth_from_poses
from .lidar import Lidar, LidarError, LidarSweep, mount_to_T_body_lidar
from .scenario import Scenario

__all__ = [
    "Camera", "CameraError", "CameraFrame", "CameraInfo", "Imu", "ImuError", "ImuSamples", "Lidar", "LidarError",
    "LidarSweep", "mount_to_T_body_camera", "mount_to_T_body_lidar", "sensors_from_scenario", "truth_from_poses",
]


def sensors_from_scenario(scenario: Scenario) -> tuple[Camera, Lidar, Imu]:
    """Camera, LiDAR and IMU configured by the scenario's [camera], [lidar], [imu] tables,
    each with its own noise stream derived from the scenario seed."""
    s = scenario.seed
    return (Camera.from_config(scenario.camera, seed=s), Lidar.from_config(scenario.lidar, seed=s),
            Imu.from_config(scenario.imu, seed=s))


def bench(scenario_name: str = "default", repeat: int = 7, sizes: tuple[tuple[int, int], ...] = ()) -> dict:
    """Time world build, camera frames, LiDAR sweeps and IMU batches (20 samples) on this machine.

    Returns {name: (wall_min_ms, wall_median_ms, cpu_median_ms)}; CPU time counts all threads.
    """
    import time

    import numpy as np

    from .scenario import load_scenario
    from .world import SimWorld, make_pose

    def timed(fn, n: int) -> tuple[float, float, float]:
        wall, cpu = [], []
        for k in range(n):
            t0, c0 = time.perf_counter(), time.process_time()
            fn(k)
            wall.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
        return (1e3 * min(wall), 1e3 * float(np.median(wall)), 1e3 * float(np.median(cpu)))

    out: dict[str, tuple[float, float, float]] = {}
    scn = load_scenario(scenario_name)
    holder: dict[str, SimWorld] = {}
    out["world build"] = timed(lambda k: holder.__setitem__("w", SimWorld(scn)), 1)
    w = holder["w"]
    cam, lidar, imu = sensors_from_scenario(scn)
    x, y = scn.start.x_m + 15.0, scn.start.y_m + 10.0
    z = float(np.nan_to_num(w.height_at(x, y)))
    T_body = make_pose((x, y, z + 30.0), (0.03, -0.02, 0.4))
    out["first cast (BVH build)"] = timed(lambda k: w.cast(np.array([[x, y, z + 30.0]]), np.array([[0, 0, -1.0]])), 1)
    cams = [cam] + [Camera(wd, ht, seed=scn.seed) for wd, ht in sizes]
    for c in cams:
        c.render(w, T_body @ c.T_body_camera)  # warm the shadow cache
        name = f"camera frame {c.info.width}x{c.info.height}"
        out[name] = timed(lambda k, c=c: c.render(w, T_body @ c.T_body_camera, stamp_ns=k), repeat)
    for alt in (5.0, 30.0):
        Tl = make_pose((x, y, z + alt), (0.03, -0.02, 0.4)) @ lidar.T_body_lidar
        n_pts = len(lidar.render(w, Tl, 0))
        out[f"lidar sweep at {alt:.0f} m ({n_pts} pts)"] = timed(lambda k, Tl=Tl: lidar.render(w, Tl, k), repeat)
    R = np.broadcast_to(np.eye(3), (20, 3, 3))
    zeros = np.zeros((20, 3))
    out["imu batch of 20"] = timed(
        lambda k: imu.sample(imu.sample_times((k + 1) * 10**8, (k + 2) * 10**8), R, zeros, zeros), repeat * 10)
    return out


def main(argv: list[str] | None = None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python -m tools.sim.sensors", description="time the simulated sensors")
    p.add_argument("--scenario", default="default")
    p.add_argument("--repeat", type=int, default=7)
    p.add_argument("--size", action="append", default=[], help="extra camera size WxH to time, e.g. 848x480")
    a = p.parse_args(argv)
    sizes = tuple(tuple(int(v) for v in s.lower().split("x")) for s in a.size)
    res = bench(a.scenario, a.repeat, sizes)
    print(f"{'item':40s} {'wall min ms':>12s} {'wall med ms':>12s} {'cpu med ms':>11s}")  # noqa: T201
    for k, (mn, md, cpu) in res.items():
        print(f"{k:40s} {mn:12.3f} {md:12.3f} {cpu:11.3f}")  # noqa: T201
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
