"""The closed-loop trial's measure of where the chosen site truly is (tools/closed_loop.py _Watch)."""

import numpy as np
from scipy.spatial.transform import Rotation

from shared_schema import messages as msg
from tools.closed_loop import _Watch


def _odometry(stamp_ns, p, R):
    return msg.Odometry(stamp_ns=stamp_ns, frame_id="map", child_frame_id="body", position_m=np.asarray(p, float),
                        quat_xyzw=Rotation.from_matrix(R).as_quat(), velocity_mps=np.zeros(3),
                        angular_velocity_radps=np.zeros(3), covariance=np.eye(6) * 1e-4, degenerate=False,
                        degenerate_axes=[], n_features=500)


def test_the_chosen_site_is_the_ground_seen_through_the_lio_pose_attitude_too():
    """A LIO 0.7 deg tilted about x and 5 cm off, hovering 10 m over the site: the map puts the
    ground under it 12 cm off in y, and the site truly lies back there, where the position's
    offset alone says it lies where the map put it."""
    w = _Watch()
    truth_p, tilt = np.array([3.0, -2.0, 10.0]), np.radians(0.7)
    R_lio = Rotation.from_rotvec([tilt, 0.0, 0.0]).as_matrix()
    p_lio = truth_p + np.array([0.05, 0.0, 0.0])
    for k in range(20):
        st = 1_000_000_000 + k * 100_000_000
        w.add_truth(msg.SimTruth(st + 3_000_000, truth_p, np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]), np.zeros(3)))
        w.add_odometry(_odometry(st, p_lio, R_lio))
    ground = np.array([3.0, -2.0, 0.0])  # the ground truly under the vehicle
    site_map = p_lio + R_lio @ (ground - truth_p)  # where the tilted LIO maps it
    assert abs(site_map[1] - ground[1] - 10.0 * np.sin(tilt)) < 1e-3  # 12 cm off in y
    seen = w.site_in_world(site_map, 0, 10_000_000_000)
    assert np.allclose(seen, ground, atol=1e-6), seen
    pos_only = site_map + w.lio_to_world_offset(0, 10_000_000_000)
    assert abs(np.hypot(*(pos_only - ground)[:2]) - 0.122) < 0.002, pos_only
    assert w.site_in_world(site_map, 20_000_000_000, 30_000_000_000) is None, "none in the window"
