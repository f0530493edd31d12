"""services/mapping/lidarlock.py: the autopilot's walk since the site was chosen, seen by the LiDAR."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.mapping.lidarlock import LidarLock, LidarLockConfig
from tools.bench.flights import flat_scenario
from tools.sim.lidar import Lidar
from tools.sim.scenario import load_scenario
from tools.sim.world import SimWorld, make_pose


@pytest.fixture(scope="module")
def default_world():
    scn = load_scenario("default").resolved()
    return scn, SimWorld.from_scenario(scn)


@pytest.fixture(scope="module")
def flat_world():
    scn = flat_scenario(size_m=120.0).resolved()
    return scn, SimWorld.from_scenario(scn)


def _sweep(world, lidar, xy, h, walk, yaw_err, rng, k):
    """One sweep rendered at the true pose, placed in the map at the pose the autopilot believes
    (off by ``walk`` (3,) m and ``yaw_err`` rad): what the LIO holding x, y and yaw to it does."""
    g = float(world.height_at(xy[0], xy[1]))
    yaw = 0.3
    T = make_pose((xy[0], xy[1], g + h), (*np.radians(rng.normal(0.0, 1.0, 2)), yaw))
    sweep = lidar.render_from_body(world, T, k * 100_000_000)
    T_est = make_pose(T[:3, 3] + walk, (0.0, 0.0, 0.0))
    T_est[:3, :3] = make_pose((0, 0, 0), (0.0, 0.0, yaw_err))[:3, :3] @ T[:3, :3]
    T_map = T_est @ lidar.T_body_lidar
    return sweep.xyz_m.astype(np.float64) @ T_map[:3, :3].T + T_map[:3, 3], T_est[:3, 3]


def _fly(world, scn, walks, heights, yaw_errs, seed=0, per_height=1):
    """Remember 10 sweeps at 10 m with the first walk, then measure ``per_height`` sweeps 0.1 s
    apart at each later entry; returns the lock and the last fix at each height."""
    rng = np.random.default_rng(seed)
    lidar = Lidar.from_config(scn.lidar, seed=seed)
    xy = np.array([scn.start.x_m, scn.start.y_m])
    lock = LidarLock(LidarLockConfig(), seed=seed)
    for k in range(10):
        pts, pos = _sweep(world, lidar, xy, 10.0, walks[0], yaw_errs[0], rng, k)
        lock.remember(k * 100_000_000, pts, pos)
    assert lock.start() and lock.active
    fixes = []
    k = 10
    for w, h, ye in zip(walks[1:], heights, yaw_errs[1:], strict=True):
        for _ in range(per_height):
            k += 1
            pts, pos = _sweep(world, lidar, xy, h, w, ye, rng, k)
            f = lock.add_sweep(k * 100_000_000, pts, pos)
        fixes.append(f)
    return lock, fixes


def test_the_walk_round_structure_is_measured(default_world):
    """The default world's start (trees, cars, buildings within the LiDAR's range): the estimate
    walks 12 cm and turns 0.2 deg from the reference over a descent from 9 m to 1.5 m; three
    sweeps at each of 7 heights, and the lock must put the last of them back within 3 cm and
    within three of its own standard deviations (the walk itself is 4-12 cm off)."""
    scn, world = default_world
    rng = np.random.default_rng(5)
    n = 8
    steps = rng.normal(0.0, 0.02 * math.sqrt(0.5), (n, 3))
    walks = np.cumsum(steps, axis=0) + np.array([0.05, -0.03, 0.0])
    walks[1:, :2] += np.linspace(0.0, 0.1, n - 1)[:, None] * np.array([1.0, -0.6])  # a steady part
    heights = np.linspace(9.0, 1.5, n - 1)
    yaw_errs = np.radians(np.linspace(0.0, 0.2, n))
    lock, fixes = _fly(world, scn, walks, heights, yaw_errs, per_height=3)
    for f, w, h in zip(fixes, walks[1:], heights, strict=True):
        truth = (walks[0] - w)[:2]  # what moves the sweep (and the vehicle) back onto the reference
        assert f.measured, (h, f.why, f.information_per_m)
        err = np.hypot(*(f.offset_m - truth))
        assert err < 0.03 and err < 3 * f.std_m, (h, f.offset_m, truth, f.std_m)
        assert f.std_m < 0.05, f
    assert np.hypot(*(walks[0] - walks[-1])[:2]) > 0.08  # the case is not trivial
    assert lock.counts["measured"] == 3 * len(fixes)


def test_flat_open_ground_is_unobservable(flat_world):
    """Grass with 3 cm of relief and nothing upright: no offset, every sweep counted unobservable."""
    scn, world = flat_world
    walks = np.array([[0.0, 0.0, 0.0]] + [[0.05 * k, 0.0, 0.0] for k in range(1, 4)])
    lock, fixes = _fly(world, scn, walks, [8.0, 5.0, 2.0], np.zeros(4))
    assert all(not f.measured and f.why == "unobservable" and f.offset_m is None for f in fixes), fixes
    assert all(math.isinf(f.std_m) for f in fixes)
    assert lock.counts["unobservable"] == 3


# ---- synthetic scenes ------------------------------------------------------------------------
def _scene(rng, n_ground=20000):
    """Ground at z = 0 and four walls 12-20 m round the origin, sampled with 1 cm noise."""
    g = np.column_stack([rng.uniform(-30, 30, (n_ground, 2)), np.zeros(n_ground)])
    walls = []
    for cx, cy, nx, ny in ((15, 0, 1, 0), (-12, 3, 1, 0), (2, 18, 0, 1), (-4, -20, 0, 1)):
        t = rng.uniform(-6, 6, 1500)
        z = rng.uniform(0, 5, 1500)
        walls.append(np.column_stack([cx + t * ny, cy + t * nx, z]))
    pts = np.concatenate([g, *walls])
    return pts + rng.normal(0.0, 0.01, pts.shape)


def _started(rng):
    lock = LidarLock(LidarLockConfig(), seed=1)
    for k in range(5):
        lock.remember(k * 100_000_000, _scene(rng), np.array([0.0, 0.0, 8.0]))
    assert lock.start()
    return lock


def test_a_jump_is_gated_and_a_far_offset_refused():
    rng = np.random.default_rng(3)
    lock = _started(rng)
    pos = np.array([0.0, 0.0, 8.0])
    t = 10 * 100_000_000
    for _ in range(5):  # steady 4 cm: taken
        t += 100_000_000
        f = lock.add_sweep(t, _scene(rng) + [0.04, 0.0, 0.0], pos)
        assert f.measured and abs(f.offset_m[0] + 0.04) < 0.01 and abs(f.offset_m[1]) < 0.01, f
    t += 100_000_000
    f = lock.add_sweep(t, _scene(rng) + [0.29, 0.0, 0.0], pos)  # 25 cm in 0.1 s: not the walk
    assert not f.measured and f.why == "gated" and abs(f.offset_m[0] + 0.04) < 0.01, f
    lock2 = _started(rng)
    f = lock2.add_sweep(t, _scene(rng) + [0.0, 0.9, 0.0], pos)  # beyond the match distance and max_offset_m
    assert not f.measured and f.offset_m is None, f


def test_bad_input_is_dropped_and_counted():
    rng = np.random.default_rng(4)
    lock = LidarLock(LidarLockConfig())
    with pytest.raises(RuntimeError):
        lock.add_sweep(0, _scene(rng), np.zeros(3))
    assert not lock.start() and lock.counts["no_reference"] == 1  # nothing remembered
    lock.remember(0, np.zeros((0, 3)), np.zeros(3))
    lock.remember(0, np.zeros((5, 2)), np.zeros(3))
    lock.remember(0, _scene(rng), np.array([np.nan, 0.0, 8.0]))
    lock.remember(0, _scene(rng), np.array([0.0, 0.0, 8.0]), np.array([0.4, 0.0, 0.0]))  # crossing: smeared
    assert not lock.start()
    lock = _started(rng)
    f = lock.add_sweep(10**9, np.zeros((0, 3)), np.zeros(3))
    assert not f.measured and f.why == "empty"
    pts = _scene(rng)
    pts[::7] = np.nan
    f = lock.add_sweep(2 * 10**9, pts, np.array([0.0, 0.0, 8.0]))
    assert f.measured and np.hypot(*f.offset_m) < 0.01, f  # the finite points still measure
    lock.clear()
    assert not lock.active and not lock.start()  # the remembered sweeps are gone with the frame


def test_the_reference_builds_on_its_own_thread_and_a_stop_drops_it():
    rng = np.random.default_rng(6)
    lock = LidarLock(LidarLockConfig(), seed=2)
    for k in range(20):
        lock.remember(k * 100_000_000, _scene(rng, n_ground=40000), np.array([0.0, 0.0, 8.0]))
    assert lock.start(wait=False) and lock.active
    f = lock.add_sweep(3 * 10**9, _scene(rng), np.array([0.0, 0.0, 8.0]))
    assert not lock.ready and not f.measured and f.why == "building", "asked at once: still building"
    lock._building.join(timeout=30)
    assert lock.ready
    f = lock.add_sweep(4 * 10**9, _scene(rng), np.array([0.0, 0.0, 8.0]))
    assert f.measured and np.hypot(*f.offset_m) < 0.01, f
    assert lock.start(wait=False)
    th = lock._building
    lock.stop()  # FINAL left while building
    th.join(timeout=30)
    assert not lock.active and not lock.ready and lock.ref is None, "a build that ends after a stop is dropped"


def test_sweeps_from_far_off_or_high_above_are_not_measured_and_crossings_counted():
    """A FINAL that climbs to transit, or reaches a far site: the view is another one; a sweep
    taken while crossing sideways is not measured either (the filter only predicts)."""
    rng = np.random.default_rng(7)
    lock = _started(rng)
    t = 10**9
    for pos, why in (((0.0, 0.0, 8.0), ""), ((3.0, 0.0, 8.0), "out_of_reference"), ((0.0, 0.0, 10.5), "out_of_reference"),
                     ((1.5, 1.5, 9.5), ""), ((0.0, 0.0, 1.0), "")):
        t += 100_000_000
        f = lock.add_sweep(t, _scene(rng), np.array(pos))
        assert f.why == why and f.measured == (why == ""), (pos, f)
        before = f
    assert lock.counts["out_of_reference"] == 2
    f = lock.add_sweep(t + 100_000_000, _scene(rng), np.array([0.0, 0.0, 8.0]), np.array([0.3, 0.2, -0.5]))
    assert not f.measured and f.why == "moving" and lock.counts["moving"] == 1, f  # 0.36 m/s sideways
    assert f.std_m > before.std_m, "the walk grows while it is not measured"
    f = lock.add_sweep(t + 200_000_000, _scene(rng), np.array([0.0, 0.0, 8.0]), np.array([0.1, 0.1, -0.5]))
    assert f.measured and lock.counts["moving"] == 1, f  # descending is not moving sideways



def test_slow_out_of_reach_a_new_chain_is_anchored_and_measures_from_its_own_zero():
    """A FINAL onto a site 8 m off (past max_distance_m): out there, slow for reanchor_s (1 s),
    the sweeps become a new reference (chain 1), and the sweeps after it are measured against
    it: the walk since then (3 cm), not the 4 cm walked before it. A sweep taken moving restarts
    the wait."""
    rng = np.random.default_rng(11)
    lock = _started(rng)
    far = np.array([8.0, 0.0, 8.0])
    t = 10 * 100_000_000
    f = lock.add_sweep(t, _scene(rng), np.array([0.0, 0.0, 8.0]))
    assert f.measured and f.chain == 0, f
    for _ in range(8):  # arriving: slow, out of reach
        t += 100_000_000
        f = lock.add_sweep(t, _scene(rng) + [0.04, 0.0, 0.0], far, np.array([0.1, 0.0, -0.3]))
        assert f.why == "out_of_reference" and f.chain == 0, f
    t += 100_000_000
    lock.add_sweep(t, _scene(rng) + [0.04, 0.0, 0.0], far, np.array([0.5, 0.0, 0.0]))  # a last push: moving
    assert not lock.counts["reanchored"]
    for k in range(11):  # 1 s of slow sweeps from here (8 before the push would have made 1.7 s)
        assert not lock.counts["reanchored"], k
        t += 100_000_000
        f = lock.add_sweep(t, _scene(rng) + [0.04, 0.0, 0.0], far, np.array([0.0, 0.1, -0.3]))
    assert lock.counts["reanchored"] == 1 and f.chain == 0, (lock.counts, f)
    lock._building.join(timeout=30)
    for _ in range(5):
        t += 100_000_000
        f = lock.add_sweep(t, _scene(rng) + [0.07, 0.0, 0.0], far, np.array([0.0, 0.0, -0.3]))
        assert f.measured and f.chain == 1, f
        assert abs(f.offset_m[0] + 0.03) < 0.01 and abs(f.offset_m[1]) < 0.01, f
    assert np.allclose(lock.ref_xyz, far) and lock.counts["reanchored"] == 1
    lock.stop()
    assert lock.chain == 0 and not lock.active

