"""Bad input is dropped and counted, never crashes, and the pipeline recovers."""

import lio_synth as synth
import numpy as np

from services.mapping.lio import LioConfig, LioPipeline

TOL_M = 0.08  # recovery tolerance after bad input (m)


class Feeder:
    def __init__(self, traj, t_end=12.0):
        self.traj = traj
        self.world = synth.cluttered_world(seed=1, keep_out=((-3, 6), (-3, 3)))
        self.ts, self.gy, self.ac = synth.imu_samples(traj, 0.0, t_end, seed=3)
        self.k = 0
        self.pipe = LioPipeline(
            LioConfig(T_body_lidar=synth.T_BODY_LIDAR, initial_position_m=tuple(traj.pose(0.0)[1]))
        )

    def imu_until(self, t_s, skip_from_s=None):
        while self.k < self.ts.size and self.ts[self.k] <= t_s * 1e9:
            if skip_from_s is None or self.ts[self.k] < skip_from_s * 1e9:
                self.pipe.add_imu(int(self.ts[self.k]), self.gy[self.k], self.ac[self.k])
            self.k += 1

    def sweep(self, t_s):
        return synth.lidar_sweep(self.world, self.traj, t_s, n_cols=500, seed=int(t_s * 100))

    def good(self, t_s, msg=""):
        sw = self.sweep(t_s)
        self.imu_until(t_s + 0.105)
        res = self.pipe.register_sweep(sw.stamp_ns, sw.xyz, sw.t_offset_ns, sw.ring)
        assert res is not None, f"good sweep at {t_s:.1f} s dropped {msg}: {dict(self.pipe.stats)}"
        err = np.linalg.norm(res.T_map_body[:3, 3] - self.traj.pose(res.stamp_ns * 1e-9)[1])
        assert err <= TOL_M, f"sweep at {t_s:.1f} s {msg}: position error {err:.3f} m"
        return res


def test_bad_input_dropped_counted_and_recovered():
    traj = synth.Hover(z=6.0, vx=0.4, t_hover=0.5, t_end=10.5)
    f = Feeder(traj)
    p, st = f.pipe, f.pipe.stats
    # no IMU yet: cannot initialise
    sw = f.sweep(0.0)
    assert p.register_sweep(sw.stamp_ns, sw.xyz, sw.t_offset_ns, sw.ring) is None
    assert st["dropped_not_initialized"] == 1
    for i in range(3):
        f.good(0.3 + 0.1 * i)
    # empty sweep, wrong shapes
    assert (
        p.register_sweep(
            int(0.6e9), np.zeros((0, 3), np.float32), np.zeros(0, np.int64), np.zeros(0, np.uint16)
        )
        is None
    )
    assert st["dropped_empty"] == 1
    assert p.register_sweep(int(0.6e9), np.zeros((10, 2)), np.zeros(10), np.zeros(10)) is None
    assert p.register_sweep(int(0.6e9), sw.xyz, sw.t_offset_ns[:-1], sw.ring) is None
    assert st["dropped_bad_shape"] == 2
    # NaN / inf / out-of-range points are dropped, the sweep is used
    sw = f.sweep(0.6)
    xyz = sw.xyz.copy()
    n = xyz.shape[0]
    xyz[0:n:10] = np.nan
    xyz[1:n:50, 2] = np.inf
    xyz[2:n:40] *= 1e4  # far beyond max range
    xyz[3:n:40] *= 1e-3  # closer than min range
    n_nonfinite = len(range(0, n, 10)) + len([i for i in range(1, n, 50) if i % 10 != 0])
    f.imu_until(0.705)
    res = p.register_sweep(sw.stamp_ns, xyz, sw.t_offset_ns.astype(np.float64), sw.ring)
    assert res is not None, dict(st)
    assert st["points_dropped_nonfinite"] == n_nonfinite, (st["points_dropped_nonfinite"], n_nonfinite)
    assert st["points_dropped_range"] == len(range(2, n, 40)) + len(range(3, n, 40))
    assert np.all(np.isfinite(res.points_map))
    # the same sweep again (time going backwards) and all-NaN sweeps
    assert p.register_sweep(sw.stamp_ns, sw.xyz, sw.t_offset_ns, sw.ring) is None
    assert st["dropped_time_backwards"] == 1
    sw = f.sweep(0.7)
    assert p.register_sweep(sw.stamp_ns, np.full_like(sw.xyz, np.nan), sw.t_offset_ns, sw.ring) is None
    assert st["dropped_too_few_points"] == 1
    # IMU going backwards / non-finite / wrong shape
    f.imu_until(0.805)
    last = int(f.ts[f.k - 1])
    assert not p.add_imu(last - 1_000_000, np.zeros(3), np.array([0, 0, 9.81]))
    assert not p.add_imu(last + 1, np.array([np.nan, 0, 0]), np.zeros(3))
    assert not p.add_imu(last + 2, np.zeros(2), np.zeros(3))
    assert st["dropped_imu_time_backwards"] == 1 and st["dropped_imu_nonfinite"] == 1
    assert st["dropped_imu_bad_shape"] == 1
    for i in range(3):
        f.good(0.8 + 0.1 * i, "after bad input")
    # a 150 ms hole in the IMU stream: propagated with the held sample and flagged
    f.imu_until(1.1 + 0.105, skip_from_s=0.95)
    sw = f.sweep(1.1)
    res = p.register_sweep(sw.stamp_ns, sw.xyz, sw.t_offset_ns, sw.ring)
    assert res is not None and res.imu_gap, "IMU gap not flagged"
    assert st["imu_gaps"] >= 1
    assert np.linalg.norm(res.T_map_body[:3, 3] - traj.pose(res.stamp_ns * 1e-9)[1]) <= TOL_M
    # IMU silent for a second: sweeps dropped as stale, then recovery when it returns
    f.imu_until(1.25)
    f.imu_until(2.4, skip_from_s=1.25)
    sw = f.sweep(2.3)
    assert p.register_sweep(sw.stamp_ns, sw.xyz, sw.t_offset_ns, sw.ring) is None
    assert st["dropped_imu_stale"] == 1
    for i in range(5):
        f.good(2.4 + 0.1 * i, "after IMU outage")
    # reset keeping the state: new map, continues at once
    n_map = p.map_points().shape[0]
    p.reset(keep_state=True)
    assert p.map_points().shape[0] == 0 and n_map > 0
    for i in range(3):
        f.good(2.9 + 0.1 * i, "after reset(keep_state=True)")
    assert p.map_points().shape[0] > 0
    ok_before = st["sweeps_ok"]
    assert ok_before >= 14
    assert st["sweeps"] == ok_before + st["sweeps_dropped"], dict(st)
    assert st["sweeps_dropped"] == 7, dict(st)  # not_init, empty, 2 bad_shape, backwards, too_few, stale


def test_full_reset_needs_a_new_static_start():
    traj = synth.Hover(z=6.0, vx=0.0, t_hover=20.0, t_end=30.0)  # stays still
    f = Feeder(traj)
    for i in range(3):
        f.good(0.3 + 0.1 * i)
    f.pipe.reset()
    assert f.pipe.map_points().shape[0] == 0 and f.pipe.state is None
    sw = f.sweep(0.7)
    f.imu_until(0.75)  # only 50 ms of IMU since the reset: not enough for the static init
    assert f.pipe.register_sweep(sw.stamp_ns, sw.xyz, sw.t_offset_ns, sw.ring) is None
    assert f.pipe.stats["dropped_not_initialized"] == 1
    for i in range(3):
        f.good(1.0 + 0.1 * i, "after full reset")
    assert f.pipe.stats["initialised"] == 2


def test_prior_input_checked():
    f = Feeder(synth.Hover())
    p = f.pipe
    assert p.add_prior(1, [0, 0, 6], [0, 0, 0, 1], np.eye(6) * 0.1)
    assert not p.add_prior(2, [0, np.nan, 6], [0, 0, 0, 1], np.eye(6))
    assert not p.add_prior(3, [0, 0, 6], [0, 0, 0, 0], np.eye(6))
    assert not p.add_prior(4, [0, 0, 6], [0, 0, 0, 1], np.zeros((6, 6)))  # singular
    assert not p.add_prior(0, [0, 0, 6], [0, 0, 0, 1], np.eye(6))  # older than the last one
    assert p.stats["dropped_prior_bad"] == 3 and p.stats["dropped_prior_time_backwards"] == 1
