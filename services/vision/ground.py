"""Where a pixel lies on the ground: the camera's attitude taken out of the visual-servo offset.

The tracker's `offset_m` scales the pixel offset by the altitude over the focal length, which is
right only for a camera looking straight down. A multirotor tilts to move (5 deg of pitch at 30 m
moves that estimate by 2.6 m, and the tilt follows the commanded velocity, so a servo loop on it
oscillates). Here the pixel's ray is rotated by the camera attitude at capture and intersected
with level ground `height_m` below the camera.

Frames: map ENU (z up); camera optical (x right, y down, z forward); R_map_camera maps camera
vectors to map vectors.
"""

from __future__ import annotations

import bisect
import threading
from collections import deque

import cv2
import numpy as np

from shared_schema.rotation import quat_xyzw_to_rot


def ground_offset_map(center_px, K, R_map_camera: np.ndarray, height_m: float,
                      max_off_nadir_deg: float = 75.0) -> np.ndarray | None:
    """(2,) m: the ground point seen at `center_px` minus the camera's nadir point, map x/y.

    center_px: (u, v) pixel; K: 3x3 intrinsics; height_m: camera height above the ground (> 0).
    None when the ray does not reach the ground within `max_off_nadir_deg` of straight down.
    """
    K = np.asarray(K, dtype=np.float64)
    u, v = (float(c) for c in center_px)
    if not (np.isfinite(u) and np.isfinite(v) and np.isfinite(height_m) and height_m > 0):
        return None
    ray_c = np.array([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], 1.0])
    ray_m = np.asarray(R_map_camera, dtype=np.float64) @ ray_c
    down = -ray_m[2] / np.linalg.norm(ray_m)
    if not down > np.cos(np.radians(max_off_nadir_deg)):
        return None
    return ray_m[:2] * (height_m / -ray_m[2])


class AttitudeHistory:
    """Recent body attitudes (stamp_ns, R_map_body) from telemetry; the one nearest a capture."""

    def __init__(self, maxlen: int = 100) -> None:
        self._lock = threading.Lock()
        self._items: deque[tuple[int, np.ndarray]] = deque(maxlen=maxlen)

    def add(self, stamp_ns: int, quat_xyzw) -> None:
        R = quat_xyzw_to_rot(quat_xyzw)  # raises on a zero or non-finite quaternion
        with self._lock:
            if self._items and stamp_ns < self._items[-1][0]:
                return  # out of order: keep the history sorted
            self._items.append((int(stamp_ns), R))

    def interpolated(self, stamp_ns: int, max_gap_ns: int) -> np.ndarray | None:
        """The attitude at stamp_ns between the two samples around it (both within max_gap_ns),
        by constant rate from the earlier; else the nearest within max_gap_ns, else None.
        Telemetry comes at ~10 Hz: in a gusty descent the body turns 0.5 deg in the 50 ms to the
        nearest sample, 7 cm on the ground from 8 m."""
        with self._lock:
            items = list(self._items)
        stamps = [t for t, _ in items]
        i = bisect.bisect_left(stamps, stamp_ns)
        if 0 < i < len(items):
            (t0, R0), (t1, R1) = items[i - 1], items[i]
            if stamp_ns - t0 <= max_gap_ns and t1 - stamp_ns <= max_gap_ns and t1 > t0:
                rvec, _ = cv2.Rodrigues(R0.T @ R1)
                step, _ = cv2.Rodrigues(rvec * ((stamp_ns - t0) / (t1 - t0)))
                return R0 @ step
        return self.at(stamp_ns, max_gap_ns)

    def at(self, stamp_ns: int, max_gap_ns: int) -> np.ndarray | None:
        with self._lock:
            items = list(self._items)
        if not items:
            return None
        stamps = [t for t, _ in items]
        i = bisect.bisect_left(stamps, stamp_ns)
        best = min((j for j in (i - 1, i) if 0 <= j < len(items)), key=lambda j: abs(stamps[j] - stamp_ns))
        return items[best][1] if abs(stamps[best] - stamp_ns) <= max_gap_ns else None
