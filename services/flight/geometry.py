"""Frame conversions for the flight service (pure numpy, no I/O).

Frames
------
- ``map``: local level, x east, y north, z up (ENU), the project-wide frame. ``body``: FLU.
- Local NED (MAVLink / PX4 / MAVSDK): x north, y east, z down, same origin as ``map``:
  ``ned = (map_y, map_x, -map_z)``. The conversion is its own inverse. Body FRD:
  ``frd = (flu_x, -flu_y, -flu_z)``.
- Yaw: map yaw is from east, counter-clockwise; NED yaw (heading) is from north, clockwise:
  ``yaw_ned = pi/2 - yaw_map`` (and back the same way). Yaw rates change sign.
- Camera (OpenCV, nadir mount, image top = body forward): camera x (right) = body -y,
  camera y (down) = body -x; see ``R_BODYXY_CAMXY_NADIR``.

Only the vehicle adapter uses the NED helpers; the mission core stays in ``map``.
"""

from __future__ import annotations

import math

import numpy as np

_T_NED_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
_T_FLU_FRD = np.diag([1.0, -1.0, -1.0])

# Ground-plane part of the nadir camera mount: body (x fwd, y left) <- camera (x right, y down).
R_BODYXY_CAMXY_NADIR = np.array([[0.0, -1.0], [-1.0, 0.0]])


def wrap_pi(angle_rad: float) -> float:
    """Angle wrapped to [-pi, pi)."""
    return (float(angle_rad) + math.pi) % (2.0 * math.pi) - math.pi


def enu_to_ned(v_map: np.ndarray) -> np.ndarray:
    """Vector or position, shape (3,), map ENU -> local NED (same origin)."""
    v = np.asarray(v_map, dtype=float)
    return np.array([v[1], v[0], -v[2]])


def ned_to_enu(v_ned: np.ndarray) -> np.ndarray:
    """Vector or position, shape (3,), local NED -> map ENU (same origin)."""
    v = np.asarray(v_ned, dtype=float)
    return np.array([v[1], v[0], -v[2]])


def yaw_enu_to_ned(yaw_map_rad: float) -> float:
    """Map yaw (from east, CCW, rad) -> NED heading (from north, CW, rad), wrapped to [-pi, pi)."""
    return wrap_pi(math.pi / 2.0 - yaw_map_rad)


def yaw_ned_to_enu(yaw_ned_rad: float) -> float:
    """NED heading (from north, CW, rad) -> map yaw (from east, CCW, rad), wrapped to [-pi, pi)."""
    return wrap_pi(math.pi / 2.0 - yaw_ned_rad)


def quat_wxyz_to_rotmat(w: float, x: float, y: float, z: float) -> np.ndarray:
    """Rotation matrix (3, 3) of a quaternion (normalised here)."""
    q = np.array([w, x, y, z], dtype=float)
    n = float(np.linalg.norm(q))
    if not math.isfinite(n) or n < 1e-9:
        raise ValueError(f"quaternion {q} has no usable norm")
    w, x, y, z = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotmat_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w), shape (4,), of a rotation matrix (3, 3); w >= 0."""
    R = np.asarray(R, dtype=float)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        w, x, y, z = 0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        w, x, y, z = (R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        w, x, y, z = (R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s
    else:
        s = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        w, x, y, z = (R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s
    q = np.array([x, y, z, w])
    q /= np.linalg.norm(q)
    return q if q[3] >= 0 else -q


def quat_ned_frd_to_map_flu_xyzw(w: float, x: float, y: float, z: float) -> np.ndarray:
    """Attitude NED <- body FRD (quaternion w, x, y, z, MAVLink order) -> map <- body FLU
    as a quaternion (x, y, z, w), shape (4,)."""
    R_ned_frd = quat_wxyz_to_rotmat(w, x, y, z)
    R_map_flu = _T_NED_ENU.T @ R_ned_frd @ _T_FLU_FRD
    return rotmat_to_quat_xyzw(R_map_flu)


def yaw_of_quat_xyzw(q_xyzw: np.ndarray) -> float:
    """Map yaw (rad, from east, CCW) of the body x axis of a map <- body FLU quaternion (x,y,z,w)."""
    x, y, z, w = (float(v) for v in q_xyzw)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def rot2(yaw_rad: float) -> np.ndarray:
    """2-D rotation (2, 2) by ``yaw_rad`` (CCW): body xy -> map xy for a body with that map yaw."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s], [s, c]])


def camera_offset_to_map(
    offset_cam_xy_m: np.ndarray, yaw_map_rad: float, R_bodyxy_camxy: np.ndarray = R_BODYXY_CAMXY_NADIR
) -> np.ndarray:
    """Ground offset in camera axes (x right, y down; shape (2,), m) -> map xy offset (2,), m.

    Assumes a level vehicle (the camera looks straight down); ``R_bodyxy_camxy`` (2, 2) is the
    ground-plane part of the camera mount.
    """
    off = np.asarray(offset_cam_xy_m, dtype=float)
    return rot2(yaw_map_rad) @ (np.asarray(R_bodyxy_camxy, dtype=float) @ off)


def clip_norm(v: np.ndarray, max_norm: float) -> np.ndarray:
    """``v`` scaled down so its Euclidean norm is at most ``max_norm`` (direction kept)."""
    v = np.asarray(v, dtype=float)
    n = float(np.linalg.norm(v))
    if n > max_norm > 0.0:
        return v * (max_norm / n)
    if max_norm <= 0.0:
        return np.zeros_like(v)
    return v.copy()


def clip_velocity_map(
    v_map: np.ndarray, max_xy_m_s: float, max_up_m_s: float, max_down_m_s: float
) -> np.ndarray:
    """Velocity (3,), m/s, map: horizontal norm clipped to ``max_xy_m_s`` (direction kept),
    vertical to [-max_down_m_s, max_up_m_s]."""
    v = np.asarray(v_map, dtype=float)
    out = np.empty(3)
    out[:2] = clip_norm(v[:2], max_xy_m_s)
    out[2] = min(max(float(v[2]), -max_down_m_s), max_up_m_s)
    return out


def segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Distance from point p to the segment a-b (any dimension; a == b is a point)."""
    p, a, b = (np.asarray(v, dtype=float) for v in (p, a, b))
    ab = b - a
    den = float(ab @ ab)
    u = 0.0 if den <= 0.0 else min(1.0, max(0.0, float((p - a) @ ab) / den))
    return float(np.linalg.norm(p - (a + u * ab)))
