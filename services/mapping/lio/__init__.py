"""LiDAR-inertial odometry core (paper section 4.3): pure numpy, no I/O.

``LioPipeline.register_sweep`` runs: IMU propagation -> deskew -> ring-curvature plane features
(eq. 2) -> point-to-plane (eq. 3) iterated error-state update against a bounded voxel map, with
degeneracy detection -> map update.
"""

from .imu import ImuNoise, NavState
from .metrics import TrajectoryError, ate, rpe
from .pipeline import LioConfig, LioPipeline, OdometryResult
from .registration import RegistrationConfig

__all__ = [
    "ImuNoise",
    "LioConfig",
    "LioPipeline",
    "NavState",
    "OdometryResult",
    "RegistrationConfig",
    "TrajectoryError",
    "ate",
    "rpe",
]
