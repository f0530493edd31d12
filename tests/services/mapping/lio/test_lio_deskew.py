"""Deskewing with the IMU-propagated motion removes the distortion of a moving sweep."""

import lio_synth as synth
import numpy as np

from services.mapping.lio.deskew import deskew
from services.mapping.lio.imu import ImuNoise, NavState, propagate


def test_deskew_fast_motion_sweep_matches_truth_within_2cm():
    # 5 m/s sideways and 1 rad/s yaw: 0.5 m and 0.1 rad of motion during the 0.1 s sweep
    traj = synth.ConstantMotion(p0=(0.0, 0.0, 6.0), v=(5.0, 1.0, -0.5), yaw_rate=1.0)
    world = synth.cluttered_world(seed=3, keep_out=((-1, 1), (-1, 1)))
    t0 = 1.0
    sw = synth.lidar_sweep(world, traj, t0, n_cols=600, range_sigma=0.0, max_range=40.0)
    t_pts = sw.stamp_ns + sw.t_offset_ns
    t_ref = int(t_pts.max())
    ts, gy, ac = synth.imu_samples(
        traj, 0.9, 1.2, gyro_bias=(0, 0, 0), accel_bias=(0, 0, 0), gyro_sigma=0.0, accel_sigma=0.0
    )
    R0, p0 = traj.pose(t0)
    st = NavState(sw.stamp_ns, R0, p0, np.asarray(traj.v, float))
    pred, _, tr, _ = propagate(st, np.eye(15) * 1e-6, ts, gy, ac, t_ref, ImuNoise(), synth.G)
    R_ref, p_ref = traj.pose(t_ref * 1e-9)
    # the IMU prediction of the reference pose itself is right
    assert np.linalg.norm(pred.p_map_m - p_ref) < 2e-3, f"predicted position off by {pred.p_map_m - p_ref} m"

    pts_b = sw.xyz.astype(float) @ synth.T_BODY_LIDAR[:3, :3].T + synth.T_BODY_LIDAR[:3, 3]
    out = deskew(pts_b, t_pts, tr, pred.R_map_body, pred.p_map_m)
    truth = (sw.world_pts - p_ref) @ R_ref  # true points in the body frame at t_ref
    err = np.linalg.norm(out - truth, axis=1)
    raw = np.linalg.norm(pts_b - truth, axis=1)
    assert np.percentile(err, 99) <= 0.02, f"deskewed points off by p99 {np.percentile(err, 99):.3f} m"
    assert np.median(raw) >= 0.3, f"raw sweep should be distorted, median only {np.median(raw):.3f} m"
    # the same with a shuffled point order (gather path instead of contiguous time runs)
    perm = np.random.default_rng(0).permutation(pts_b.shape[0])
    out2 = deskew(pts_b[perm], t_pts[perm], tr, pred.R_map_body, pred.p_map_m)
    assert np.allclose(out2, out[perm], atol=1e-9), "shuffled order changed the deskewed points"
