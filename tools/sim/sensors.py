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
