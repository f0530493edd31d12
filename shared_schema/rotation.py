"""The one quaternion helper every service and the simulator share (xyzw order, as on the bus).

Messages carry attitudes as `quat_xyzw` (x, y, z, w), the rotation a <- b (map <- body for a
pose): `v_a = R v_b`. numpy only, so the vision side can use it without the mapping package.
"""

from __future__ import annotations

import numpy as np


def quat_xyzw_to_rot(q) -> np.ndarray:
    """Rotation matrix (3, 3) float64 of a quaternion (4,) in xyzw order, normalised here.

    Raises ValueError on a zero, nearly zero or non-finite quaternion (it has no rotation).
    """
    x, y, z, w = (float(v) for v in np.asarray(q, dtype=np.float64).reshape(4))
    n = x * x + y * y + z * z + w * w
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"quaternion {q!r} has no rotation")
    s = 2.0 / n
    return np.array([
        [1 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w)],
        [s * (x * y + z * w), 1 - s * (x * x + z * z), s * (y * z - x * w)],
        [s * (x * z - y * w), s * (y * z + x * w), 1 - s * (x * x + y * y)],
    ])
