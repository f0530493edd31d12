"""SO(3)/SE(3) helpers used by the LIO core (numpy, float64).

Rotation perturbations in this package are *global* (left): ``R = exp(dtheta) @ R_hat`` with
``dtheta`` in the map frame, rotating about the vehicle's own position.
"""

from __future__ import annotations

import numpy as np

from shared_schema.rotation import quat_xyzw_to_rot  # noqa: F401 (re-exported for the LIO core)

_EPS = 1e-12


def skew(v: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrix of a 3-vector: ``skew(a) @ b == cross(a, b)``."""
    x, y, z = float(v[0]), float(v[1]), float(v[2])
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def cross_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (N,3) arrays (faster than ``np.cross`` for small rows)."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape), dtype=np.result_type(a, b))
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def so3_exp(phi: np.ndarray) -> np.ndarray:
    """Rotation matrix (3,3) of a rotation vector ``phi`` (3,) in rad (Rodrigues)."""
    phi = np.asarray(phi, dtype=np.float64)
    theta = float(np.linalg.norm(phi))
    K = skew(phi)
    if theta < 1e-8:
        return np.eye(3) + K + 0.5 * K @ K
    return np.eye(3) + (np.sin(theta) / theta) * K + ((1.0 - np.cos(theta)) / theta**2) * (K @ K)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) in rad of a rotation matrix (3,3); inverse of :func:`so3_exp`."""
    R = np.asarray(R, dtype=np.float64)
    c = np.clip((np.trace(R) - 1.0) * 0.5, -1.0, 1.0)
    theta = float(np.arccos(c))
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if theta < 1e-6:
        return 0.5 * w
    if np.pi - theta < 1e-4:
        # near pi: axis from the symmetric part
        A = 0.5 * (R + np.eye(3))
        axis = np.sqrt(np.clip(np.diag(A), 0.0, None))
        k = int(np.argmax(axis))
        axis[k] = max(axis[k], _EPS)
        for j in range(3):
            if j != k:
                axis[j] = A[k, j] / axis[k]
        axis /= np.linalg.norm(axis)
        if np.dot(axis, w) < 0:
            axis = -axis
        return theta * axis
    return theta / (2.0 * np.sin(theta)) * w


def rot_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Quaternion ``quat_xyzw`` (4,), w >= 0, of a rotation matrix (3,3)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array([(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s])
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(max(1.0 + R[i, i] - R[j, j] - R[k, k], _EPS))
        q = np.zeros(4)
        q[i] = 0.25 * s
        q[j] = (R[j, i] + R[i, j]) / s
        q[k] = (R[k, i] + R[i, k]) / s
        q[3] = (R[k, j] - R[j, k]) / s
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Homogeneous transform (4,4) from rotation (3,3) and translation (3,)."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def inv_T(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (4,4)."""
    R = T[:3, :3]
    return make_T(R.T, -R.T @ T[:3, 3])


def rot_from_gravity(up_body: np.ndarray, yaw_rad: float = 0.0) -> np.ndarray:
    """``R_map_body`` (3,3) whose map z axis is ``up_body`` (3,) (body-frame up direction), given yaw.

    The yaw is the heading of the body x axis projected on the map x-y plane.
    """
    u = np.asarray(up_body, dtype=np.float64)
    u = u / max(float(np.linalg.norm(u)), _EPS)
    # rotation taking body vector u onto map z (minimal rotation), then yaw about map z
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(u, z)
    s = float(np.linalg.norm(axis))
    c = float(np.dot(u, z))
    if s < 1e-9:
        R0 = np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    else:
        R0 = so3_exp(axis / s * np.arctan2(s, c))
    x_map = R0[:, 0]
    yaw0 = float(np.arctan2(x_map[1], x_map[0]))
    return so3_exp(np.array([0.0, 0.0, yaw_rad - yaw0])) @ R0
