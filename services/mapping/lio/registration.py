"""Point-to-plane scan-to-map registration fused with the IMU prediction (iterated error-state KF).

The update minimises, over the 15-dim error state ``dx = [dtheta_map, dp, dv, dbg, dba]``::

    |x [-] x_pred|^2_{P_pred^-1}  +  sum_i rho(r_i / sigma)  (+ |pose [-] prior|^2_{W} in degenerate dirs)

with point-to-plane residuals ``r_i = n_i . (R p_i + t - c_i)`` (paper eq. 3 with the plane taken from
the map voxel), a robust kernel by iteratively reweighted Gauss-Newton, starting from the IMU
prediction. The IMU prediction enters as a prior factor whose weight is the propagated covariance, so
the directions the LiDAR does not see keep the prediction. Degeneracy (Zhang, Kaess, Singh 2016): the
6x6 LiDAR information ``J^T W J`` (rotation scaled by the mean lever arm so both blocks are in metres,
normalised by the summed weights) is eigen-decomposed; directions whose eigenvalue is below
``degeneracy_ratio`` are degenerate and the LiDAR update is projected onto the well-constrained
eigen-subspace (solution remapping). An external pose prior (autopilot estimate), when given, is
applied only in the degenerate subspace.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from .geometry import cross_rows, so3_log
from .imu import NavState
from .voxel_map import VoxelMap

logger = logging.getLogger(__name__)

AXIS_NAMES = ("rot_x", "rot_y", "rot_z", "x", "y", "z")


@dataclass
class RegistrationConfig:
    """Gauss-Newton / IESKF settings."""

    max_iterations: int = 5
    convergence_rot_rad: float = 2e-4
    convergence_pos_m: float = 2e-3
    sigma_m: float = 0.05
    kernel: str = "cauchy"  # "cauchy" or "huber"
    kernel_scale_m: float = 0.1
    max_residual_m: float = 0.5
    degeneracy_ratio: float = 2e-3
    min_residuals: int = 30
    max_correction_m: float = 1.5
    max_correction_rad: float = 0.2
    # where an external pose (the autopilot's) is given, which axes it holds:
    # "degenerate": only those the LiDAR does not constrain (eigen-subspace below degeneracy_ratio);
    # "xy_yaw": x, y and yaw always (the LiDAR keeps z, roll, pitch and what else it constrains).
    # Over gently rolling ground the LiDAR "constrains" x/y just above the threshold, with the
    # confidence of thousands of correlated residuals: the LIO frame wandered 2 m from the
    # autopilot's in a climb and 0.6 m while a site was mapped (closed-loop trace), and the
    # landing missed the mapped site by as much.
    prior_axes: str = "degenerate"
    # where an external pose is given, its roll and pitch (the gravity direction) hold the state's
    # with this standard deviation (rad) on every update, whatever the LiDAR sees (0: not). The
    # LiDAR sees roll and pitch only against the map, and a map built in a tilted frame keeps the
    # tilt: the accelerometer's bias tilts a freshly started filter by bias / g, which the
    # autopilot, estimating that bias with GNSS, does not (closed loop default 123: 0.55 deg from
    # the restart after the takeoff to the touchdown, ground seen from 10 m 9.6 cm off)
    prior_tilt_std_rad: float = 0.0

    def __post_init__(self) -> None:
        if self.prior_axes not in PRIOR_AXES:
            raise ValueError(f"RegistrationConfig.prior_axes: {self.prior_axes!r} not in {PRIOR_AXES}")
        if not self.prior_tilt_std_rad >= 0:
            raise ValueError(f"RegistrationConfig.prior_tilt_std_rad: must be >= 0, not {self.prior_tilt_std_rad}")


PRIOR_AXES = ("degenerate", "xy_yaw")
# error-state order [rot_x, rot_y, rot_z, x, y, z]: what the LiDAR keeps under "xy_yaw"
_LIDAR_KEEPS_XY_YAW = np.diag([1.0, 1.0, 0.0, 0.0, 0.0, 1.0])


@dataclass
class PosePrior:
    """External pose estimate: ``R_map_body`` (3,3), ``p_map_m`` (3,), information (6,6) over
    ``[dtheta_map (rad), dp (m)]``."""

    R_map_body: np.ndarray
    p_map_m: np.ndarray
    information: np.ndarray


@dataclass
class UpdateResult:
    state: NavState
    P: np.ndarray
    degenerate: bool
    degenerate_axes: tuple[str, ...]
    eigenvalues: np.ndarray
    n_residuals: int
    rms_m: float
    iterations: int
    rejected: bool
    prior_used: bool


def robust_weights(r: np.ndarray, kernel: str, scale: float) -> np.ndarray:
    """IRLS weights of residuals ``r`` (N,) m for a Cauchy or Huber kernel of width ``scale`` m."""
    if kernel == "huber":
        a = np.abs(r)
        return np.where(a <= scale, 1.0, scale / np.maximum(a, 1e-12))
    return 1.0 / (1.0 + (r / scale) ** 2)


def _error(x: NavState, ref: NavState) -> np.ndarray:
    return np.concatenate(
        [
            so3_log(x.R_map_body @ ref.R_map_body.T),
            x.p_map_m - ref.p_map_m,
            x.v_map_m_s - ref.v_map_m_s,
            x.bg_rad_s - ref.bg_rad_s,
            x.ba_m_s2 - ref.ba_m_s2,
        ]
    )


def _prior_only_update(pred: NavState, Pinv: np.ndarray, prior: PosePrior) -> tuple[NavState, np.ndarray]:
    """One Kalman update of the predicted state with the external pose alone (all 6 axes)."""
    e = np.concatenate([so3_log(pred.R_map_body @ prior.R_map_body.T), pred.p_map_m - prior.p_map_m])
    A = Pinv.copy()
    A[:6, :6] += prior.information
    b = np.zeros(A.shape[0])
    b[:6] = -(prior.information @ e)
    x = pred.boxplus(np.linalg.solve(A, b))
    P = np.linalg.inv(A)
    return x, 0.5 * (P + P.T)


def iterated_update(
    pred: NavState,
    P_pred: np.ndarray,
    feats_body: np.ndarray,
    vmap: VoxelMap,
    cfg: RegistrationConfig,
    prior: PosePrior | None = None,
) -> UpdateResult:
    """Fuse plane features with the IMU prediction.

    Args:
        pred: IMU-predicted state at the sweep reference time.
        P_pred: (15,15) predicted error-state covariance.
        feats_body: (N,3) float64, m, deskewed feature points in the body frame at the reference time.
        vmap: the local map (planes), map frame.
        prior: optional external pose, applied in degenerate directions (and, with
            cfg.prior_axes "xy_yaw", on x, y and yaw whatever the LiDAR sees).
    """
    x = pred.copy()
    Pinv = np.linalg.inv(P_pred)
    A = Pinv.copy()
    n_used = 0
    rms = float("nan")
    lam = np.zeros(6)
    deg = np.ones(6, bool)
    Qd_s = np.eye(6)
    n_iter = 0
    S = np.eye(6)
    Sinv = np.eye(6)
    for it in range(1, cfg.max_iterations + 1):
        n_iter = it
        R, p = x.R_map_body, x.p_map_m
        pw = feats_body @ R.T + p
        nrm, cen, valid = vmap.match_planes(pw, cfg.max_residual_m)
        n_used = int(valid.sum())
        H = np.zeros((6, 6))
        g = np.zeros(6)
        if n_used >= cfg.min_residuals:
            nv, pv = nrm[valid], pw[valid]
            r = np.einsum("ni,ni->n", nv, pv - cen[valid])
            a = pv - p
            J = np.concatenate([cross_rows(a, nv), nv], axis=1)
            w = robust_weights(r, cfg.kernel, cfg.kernel_scale_m) / cfg.sigma_m**2
            Jw = J * w[:, None]
            H = J.T @ Jw
            g = Jw.T @ r
            rms = float(np.sqrt(np.mean(r**2)))
            L = max(float(np.sqrt(np.mean(np.einsum("ni,ni->n", a, a)))), 1.0)
            S = np.diag([1.0 / L] * 3 + [1.0] * 3)
            Sinv = np.diag([L] * 3 + [1.0] * 3)
            Hs = S @ H @ S
            if prior is not None and cfg.prior_axes == "xy_yaw":  # those axes are left to the prior
                Hs = _LIDAR_KEEPS_XY_YAW @ Hs @ _LIDAR_KEEPS_XY_YAW
            lam, V = np.linalg.eigh(Hs / float(w.sum()))
            deg = lam < cfg.degeneracy_ratio
            Vg = V[:, ~deg]
            Pg = Vg @ Vg.T
            Qd_s = np.eye(6) - Pg
            H = Sinv @ (Pg @ Hs @ Pg) @ Sinv
            g = Sinv @ (Pg @ (S @ g))
        else:
            deg = np.ones(6, bool)
            Qd_s = np.eye(6)
        dx_tot = _error(x, pred)
        A = Pinv.copy()
        b = -(Pinv @ dx_tot)
        A[:6, :6] += H
        b[:6] -= g
        tilt = prior is not None and cfg.prior_tilt_std_rad > 0
        if prior is not None and (np.any(deg) or tilt):
            e = np.concatenate([so3_log(x.R_map_body @ prior.R_map_body.T), x.p_map_m - prior.p_map_m])
            W = prior.information.copy()
            if tilt:  # roll and pitch held below, not twice
                W[0:2, :] = 0.0
                W[:, 0:2] = 0.0
                A[0:2, 0:2] += np.eye(2) / cfg.prior_tilt_std_rad**2
                b[0:2] -= e[0:2] / cfg.prior_tilt_std_rad**2
            if np.any(deg):
                Ws = S @ W @ S
                Wp = Sinv @ (Qd_s @ Ws @ Qd_s) @ Sinv
                A[:6, :6] += Wp
                b[:6] -= Wp @ e
        dx = np.linalg.solve(A, b)
        x = x.boxplus(dx)
        if n_used < cfg.min_residuals and prior is None:
            break
        if (
            np.linalg.norm(dx[0:3]) < cfg.convergence_rot_rad
            and np.linalg.norm(dx[3:6]) < cfg.convergence_pos_m
        ):
            break
    P = np.linalg.inv(A)
    P = 0.5 * (P + P.T)
    corr = _error(x, pred)
    rejected = bool(
        np.linalg.norm(corr[3:6]) > cfg.max_correction_m or np.linalg.norm(corr[0:3]) > cfg.max_correction_rad
    )
    if rejected:
        # The map match is not believed. Keeping the bare IMU prediction would let an IMU-only
        # drift run away for good (every later match is then "too large" as well); the external
        # pose, when there is one, is fused on all six axes instead and pulls the state back.
        logger.warning(
            "registration correction too large (%.2f m, %.3f rad): kept the IMU prediction%s",
            np.linalg.norm(corr[3:6]),
            np.linalg.norm(corr[0:3]),
            " fused with the external pose" if prior is not None else "",
        )
        x, P = pred.copy(), P_pred.copy()
        if prior is not None:
            x, P = _prior_only_update(pred, Pinv, prior)
        deg = np.ones(6, bool)
        Qd_s = np.eye(6)
    axes = tuple(AXIS_NAMES[i] for i in range(6) if Qd_s[i, i] > 0.5) if np.any(deg) else ()
    return UpdateResult(
        state=x,
        P=P,
        degenerate=bool(np.any(deg)),
        degenerate_axes=axes,
        eigenvalues=lam,
        n_residuals=n_used,
        rms_m=rms,
        iterations=n_iter,
        rejected=rejected,
        prior_used=prior is not None and bool(np.any(deg)),
    )
