"""Trajectory error metrics for odometry evaluation (ATE, RPE).

Estimate and ground truth are given as matched lists of poses (same stamps). Both start at the same
origin, so no least-squares alignment is done: ``align="none"`` compares them as they are, and
``align="initial"`` first maps the estimate through ``T_gt[0] @ inv(T_est[0])`` (the known initial
pose), which removes only the initial offset. No scale or SE(3) fit over the whole trajectory is
done, so drift is not hidden.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import inv_T, so3_log


@dataclass
class TrajectoryError:
    """Errors in m and rad (translation RMSE/max, rotation RMSE/max)."""

    rmse_m: float
    max_m: float
    rot_rmse_rad: float
    rot_max_rad: float
    n: int


def _stack(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"poses must be (N,4,4), got {T.shape}")
    return T


def _align(T_est: np.ndarray, T_gt: np.ndarray, align: str) -> np.ndarray:
    if align == "none":
        return T_est
    if align == "initial":
        A = T_gt[0] @ inv_T(T_est[0])
        return np.einsum("ij,njk->nik", A, T_est)
    raise ValueError(f"align must be 'none' or 'initial', got {align!r}")


def ate(T_est: np.ndarray, T_gt: np.ndarray, align: str = "none") -> TrajectoryError:
    """Absolute trajectory error.

    Args:
        T_est: (N,4,4) estimated ``T_map_body``.
        T_gt: (N,4,4) ground-truth ``T_map_body`` at the same stamps.
        align: "none" or "initial" (see module doc).
    """
    T_est, T_gt = _stack(T_est), _stack(T_gt)
    if T_est.shape != T_gt.shape or T_est.shape[0] == 0:
        raise ValueError(f"need matched non-empty pose lists, got {T_est.shape} vs {T_gt.shape}")
    T_est = _align(T_est, T_gt, align)
    dp = np.linalg.norm(T_est[:, :3, 3] - T_gt[:, :3, 3], axis=1)
    dr = np.array(
        [np.linalg.norm(so3_log(g[:3, :3].T @ e[:3, :3])) for e, g in zip(T_est, T_gt, strict=True)]
    )
    return TrajectoryError(
        float(np.sqrt(np.mean(dp**2))),
        float(dp.max()),
        float(np.sqrt(np.mean(dr**2))),
        float(dr.max()),
        dp.size,
    )


def rpe(T_est: np.ndarray, T_gt: np.ndarray, delta: int = 1) -> TrajectoryError:
    """Relative pose error over pose pairs ``delta`` steps apart (no alignment needed).

    Args:
        T_est: (N,4,4) estimated ``T_map_body``.
        T_gt: (N,4,4) ground truth at the same stamps.
        delta: step between the poses of a pair (>= 1).
    """
    T_est, T_gt = _stack(T_est), _stack(T_gt)
    if T_est.shape != T_gt.shape or T_est.shape[0] <= delta or delta < 1:
        raise ValueError(f"need matched pose lists longer than delta={delta}")
    dp, dr = [], []
    for i in range(T_est.shape[0] - delta):
        Re = inv_T(T_est[i]) @ T_est[i + delta]
        Rg = inv_T(T_gt[i]) @ T_gt[i + delta]
        E = inv_T(Rg) @ Re
        dp.append(np.linalg.norm(E[:3, 3]))
        dr.append(np.linalg.norm(so3_log(E[:3, :3])))
    dp_a, dr_a = np.asarray(dp), np.asarray(dr)
    return TrajectoryError(
        float(np.sqrt(np.mean(dp_a**2))),
        float(dp_a.max()),
        float(np.sqrt(np.mean(dr_a**2))),
        float(dr_a.max()),
        dp_a.size,
    )
