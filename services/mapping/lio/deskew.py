"""Motion compensation of a sweep with the IMU-propagated trajectory.

Every point is moved into the body frame at the sweep's *reference time*, which in this package is
the **end** of the sweep (time of its latest point), the time the odometry result is stamped with.
Inside one IMU step the rotation is first order, ``R_k exp(w dt) ~ R_k (I + dt [w]x)`` (error below
1e-5 rad for 1 rad/s and a 5 ms step).
"""

from __future__ import annotations

import numpy as np

from .geometry import cross_rows
from .imu import NS, ImuTrajectory


def deskew(
    pts_body: np.ndarray,
    t_pts_ns: np.ndarray,
    traj: ImuTrajectory,
    R_ref: np.ndarray,
    p_ref: np.ndarray,
) -> np.ndarray:
    """Points expressed in the body frame at the reference time (the end of ``traj``).

    Args:
        pts_body: (N,3) float64, m, body frame at each point's own capture time.
        t_pts_ns: (N,) int64, ns, capture time of each point (IMU clock). Sorted input is faster.
        traj: motion over the sweep from :func:`imu.propagate`; times before its first segment are
            extrapolated with the first segment's inputs.
        R_ref, p_ref: (3,3), (3,) predicted ``R_map_body`` / ``p_map_m`` at the reference time.
    Returns:
        (N,3) float64, m, body frame at the reference time.
    """
    Rt = R_ref.T
    A = np.einsum("ij,kjl->kil", Rt, traj.R)  # R_ref^T R_k, (S,3,3)
    b = (traj.p - p_ref) @ Rt.T  # R_ref^T (p_k - p_ref)
    vv = traj.v @ Rt.T
    aa = traj.a @ Rt.T
    t_rel = (t_pts_ns - traj.t0_ns).astype(np.float64) * NS
    k = np.searchsorted(traj.t_s, t_rel, side="right") - 1
    np.clip(k, 0, traj.t_s.size - 1, out=k)
    n = pts_body.shape[0]
    out = np.empty((n, 3))
    if n > 1 and bool(np.all(k[1:] >= k[:-1])):
        # time-ordered sweep: contiguous runs per IMU step, one small matmul each
        brk = np.flatnonzero(k[1:] != k[:-1]) + 1
        starts = np.concatenate([[0], brk])
        ends = np.concatenate([brk, [n]])
        for s, e in zip(starts, ends, strict=True):
            j = k[s]
            dt = (t_rel[s:e] - traj.t_s[j])[:, None]
            p = pts_body[s:e]
            q = p + dt * cross_rows(np.broadcast_to(traj.w[j], p.shape), p)
            out[s:e] = q @ A[j].T + b[j] + vv[j] * dt + (0.5 * dt * dt) * aa[j]
        return out
    dt = (t_rel - traj.t_s[k])[:, None]
    q = pts_body + dt * cross_rows(traj.w[k], pts_body)
    At = A.transpose(0, 2, 1).reshape(-1, 9)[k]  # row j*3+i holds A[i, j]
    out = At[:, 0:3] * q[:, 0:1] + At[:, 3:6] * q[:, 1:2] + At[:, 6:9] * q[:, 2:3]
    out += b[k] + vv[k] * dt + 0.5 * aa[k] * dt * dt
    return out
