"""Tilt-free ground offsets for the approach servo (services/vision/ground.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.vision.ground import AttitudeHistory, ground_offset_map
from shared_schema.rotation import quat_xyzw_to_rot

# the simulator's nadir camera: optical z = body -z, image x = body -y, image y = body -x
R_BODY_CAMERA = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
K = np.array([[300.0, 0.0, 212.0], [0.0, 300.0, 120.0], [0.0, 0.0, 1.0]])


def quat(roll, pitch, yaw):
    cr, sr, cp, sp, cy, sy = (f(a / 2) for a in (roll, pitch, yaw) for f in (math.cos, math.sin))
    return np.array([sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy,
                     cr * cp * cy + sr * sp * sy])


def project(ground_off_xy, h, R_map_body):
    """Pixel of the ground point ground_off_xy (map, from the nadir point) seen from height h."""
    p_map = np.array([ground_off_xy[0], ground_off_xy[1], -h])
    p_cam = (R_map_body @ R_BODY_CAMERA).T @ p_map
    uvw = K @ p_cam
    return uvw[:2] / uvw[2]


def test_quaternion_matches_euler_rotation():
    R = quat_xyzw_to_rot(quat(0.0, 0.0, math.pi / 2))
    np.testing.assert_allclose(R @ [1.0, 0, 0], [0, 1.0, 0], atol=1e-12)  # body x -> north at yaw 90 deg
    R = quat_xyzw_to_rot(quat(0.1, -0.2, 0.7))
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    with pytest.raises(ValueError):
        quat_xyzw_to_rot([0, 0, 0, 0])


@pytest.mark.parametrize("rpy_deg", [(0, 0, 0), (0, 10, 0), (-8, 6, 35), (5, -12, -120)])
def test_ground_offset_recovers_the_ground_point_under_tilt(rpy_deg):
    R = quat_xyzw_to_rot(quat(*np.radians(rpy_deg)))
    h, truth = 30.0, np.array([3.0, -1.5])
    px = project(truth, h, R)
    got = ground_offset_map(px, K, R @ R_BODY_CAMERA, h)
    np.testing.assert_allclose(got, truth, atol=1e-9)
    if rpy_deg[1] == 10:  # what the nadir approximation (offset_px * h / f) makes of a 10 deg pitch
        naive_err = abs(h * math.tan(math.radians(10)))
        assert naive_err > 5.0, "the case this module exists for: metres of servo error"


def test_ground_offset_refuses_rays_that_miss_the_ground():
    R = quat_xyzw_to_rot(quat(0.0, math.radians(80), 0.0))  # camera looks almost at the horizon
    assert ground_offset_map((212.0, 120.0), K, R @ R_BODY_CAMERA, 30.0) is None
    assert ground_offset_map((212.0, 120.0), K, R_BODY_CAMERA, float("nan")) is None
    assert ground_offset_map((212.0, 120.0), K, R_BODY_CAMERA, 0.0) is None
    np.testing.assert_allclose(ground_offset_map((212.0, 120.0), K, R_BODY_CAMERA, 10.0), [0.0, 0.0], atol=1e-12)


def test_attitude_history_picks_nearest_within_gap():
    h = AttitudeHistory()
    h.add(1_000_000_000, quat(0, 0, 0.0))
    h.add(1_100_000_000, quat(0, 0, 1.0))
    h.add(1_050_000_000, quat(0, 0, 2.0))  # out of order: ignored
    R = h.at(1_090_000_000, max_gap_ns=50_000_000)
    np.testing.assert_allclose(R, quat_xyzw_to_rot(quat(0, 0, 1.0)))
    np.testing.assert_allclose(h.at(1_020_000_000, 50_000_000), quat_xyzw_to_rot(quat(0, 0, 0.0)))
    assert h.at(2_000_000_000, 50_000_000) is None
    assert AttitudeHistory().at(0, 10) is None


def test_attitude_history_interpolates_between_samples():
    # a turn about z at a constant rate: the attitude 30 ms after a sample is 30% of the way
    h = AttitudeHistory()
    h.add(1_000_000_000, quat(0.1, 0, 0.0))
    h.add(1_100_000_000, quat(0.1, 0, 0.2))
    R = h.interpolated(1_030_000_000, max_gap_ns=150_000_000)
    np.testing.assert_allclose(R, quat_xyzw_to_rot(quat(0.1, 0, 0.06)), atol=2e-3)
    nearest = h.at(1_030_000_000, 150_000_000)
    assert np.abs(R - nearest).max() > 0.03, "nearest would be the first sample"
    # outside the samples or across a gap: the nearest within the gap, else None
    np.testing.assert_allclose(h.interpolated(1_120_000_000, 50_000_000), quat_xyzw_to_rot(quat(0.1, 0, 0.2)))
    np.testing.assert_allclose(h.interpolated(1_030_000_000, 40_000_000), quat_xyzw_to_rot(quat(0.1, 0, 0.0)))
    assert h.interpolated(2_000_000_000, 50_000_000) is None
