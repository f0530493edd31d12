"""Sensor calibration shared by both onboard hosts: extrinsics and the LiDAR-IMU time offset.

One TOML file (deploy/calibration/*.toml). Transforms are 4x4 row-major matrices named for what
they map: `T_body_lidar` takes lidar-frame points into the body frame (FLU). Camera intrinsics
travel with every image and mask (CameraInfo), so they are not repeated here.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pydantic import Field, field_validator

from .config import StrictModel, load_config

Matrix4 = list[list[float]]

_EYE = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]


def _check_rigid(v: Matrix4) -> Matrix4:
    T = np.asarray(v, float)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError("must be a finite 4x4 matrix")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-5) or abs(np.linalg.det(R) - 1.0) > 1e-5:
        raise ValueError("rotation part is not orthonormal with det +1")
    if not np.allclose(T[3], [0, 0, 0, 1]):
        raise ValueError("last row must be [0, 0, 0, 1]")
    return v


class Calibration(StrictModel):
    T_body_camera: Matrix4 = Field(default_factory=lambda: [r[:] for r in _EYE])
    T_body_lidar: Matrix4 = Field(default_factory=lambda: [r[:] for r in _EYE])
    T_body_imu: Matrix4 = Field(default_factory=lambda: [r[:] for r in _EYE])
    time_offset_lidar_to_imu_ns: int = 0  # t_imu = t_lidar + offset
    source: str = ""

    _v = field_validator("T_body_camera", "T_body_lidar", "T_body_imu")(_check_rigid)

    def matrix(self, name: str) -> np.ndarray:
        return np.asarray(getattr(self, name), float)


def load_calibration(path: str | Path) -> Calibration:
    return load_config(path, Calibration)
