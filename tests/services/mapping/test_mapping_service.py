"""The mapping service on a real bus, fed a synthetic descent (IMU + sweeps + masks) with known truth."""

from __future__ import annotations

import contextlib
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent / "lio"))
sys.path.insert(0, str(Path(__file__).resolve().parent))
import ground_synth  # noqa: E402
import lio_synth as synth  # noqa: E402

from services.mapping.lio import LioPipeline  # noqa: E402
from services.mapping.service import (  # noqa: E402
    LioSettings,
    MappingConfig,
    MappingService,
    SitesSettings,
    next_search_radius,
)
from services.runtime import Bus, Fifo, open_session  # noqa: E402
from services.runtime.calibration import Calibration  # noqa: E402
from services.runtime.config import dump_toml  # noqa: E402
from shared_schema import Keys  # noqa: E402
from shared_schema import messages as m  # noqa: E402
from shared_schema.classes import GRASS, PAVED, SAND  # noqa: E402
from shared_schema.keys import (  # noqa: E402
    FLIGHT_STATE,
    MAPPING_HAZARDS,
    MAPPING_MAP,
    MAPPING_ODOMETRY,
    MAPPING_SITES,
)

# nadir camera: optical axis = body -z, image top = body forward
T_BODY_CAMERA = np.array([[0, -1, 0, 0], [-1, 0, 0, 0], [0, 0, -1, -0.05], [0, 0, 0, 1.0]])
K = np.array([[200.0, 0, 160], [0, 200.0, 120], [0, 0, 1]])


def _config(tmp_path, client_settings) -> MappingConfig:
    calib = Calibration(T_body_camera=T_BODY_CAMERA.tolist(), T_body_lidar=synth.T_BODY_LIDAR.tolist())
    cpath = tmp_path / "calib.toml"
    cpath.write_text(dump_toml(calib.model_dump(mode="json")))
    return MappingConfig(vehicle_id="mp", zenoh=client_settings, calibration=str(cpath),
                         sites={"rate_hz": 4.0, "search_radius_m": 12.0}, snapshot={"rate_hz": 2.0})


@pytest.fixture
def mapping(tmp_path, client_settings):
    svc = MappingService(_config(tmp_path, client_settings))
    t = threading.Thread(target=svc.run, daemon=True)
    t.start()
    yield svc
    svc.request_stop()
    t.join(timeout=10)
    assert not t.is_alive()


@contextlib.contextmanager
def _flight_states(bus, phase):
    """flight/state at 5 Hz, as the flight service sends it, in the phase ``phase()`` says."""
    pub_state = bus.publisher(FLIGHT_STATE)
    stop = threading.Event()

    def state():
        while not stop.is_set():
            pub_state.put(m.FlightState(time.time_ns(), phase(), "SELECT", "test", 1.0, 10.0, np.zeros(3),
                                        target_class_id=PAVED))
            stop.wait(0.2)

    th = threading.Thread(target=state, daemon=True)
    th.start()
    try:
        yield
    finally:
        stop.set()
        th.join(timeout=2)


def _box_to_segment_m(lo, hi, a, b) -> float:
    """Horizontal distance from an axis-aligned box's footprint to the segment a-b (sampled, 5 cm)."""
    x, y = np.meshgrid(np.arange(lo[0], hi[0] + 0.05, 0.05), np.arange(lo[1], hi[1] + 0.05, 0.05))
    q = np.column_stack([x.ravel(), y.ravel()])
    d = b - a
    t = np.clip((q - a) @ d / max(float(d @ d), 1e-12), 0.0, 1.0)
    return float(np.min(np.linalg.norm(q - (a + t[:, None] * d), axis=1)))


def test_descent_gives_odometry_map_and_a_site(mapping, client_settings):
    keys = Keys("mp")
    traj = synth.Trajectory(t_hover=0.5, t_end=6.5, z0=10.0, z_end=3.0, dx=4.0, dy=1.0, yaw_end=0.6)
    world = synth.cluttered_world(seed=1)
    with open_session(client_settings) as s:
        bus = Bus(s, keys)
        odo, sites, maps = Fifo(1000), Fifo(1000), Fifo(100)
        bus.subscribe(MAPPING_ODOMETRY, odo.put)
        bus.subscribe(MAPPING_SITES, sites.put)
        bus.subscribe(MAPPING_MAP, maps.put)
        # below 4.5 m the masks turn to sand, as the shipped model does out of its training range:
        # the masks say that range starts at 5 m (valid_depth_m), so they must stay out of the map
        synth.publish_descent(bus, traj, world, K, PAVED, corrupt_at=30, label_below=(4.5, SAND))
        time.sleep(1.5)
        odos = odo.drain()
        assert len(odos) >= 55, f"{len(odos)} odometry messages for 67 sweeps; drops {mapping.stats.snapshot()[1]}"
        # the map frame's origin is the start pose: compare displacements
        t = np.array([o.stamp_ns for o in odos]) / 1e9
        est = np.array([o.position_m for o in odos])
        _, p_true = traj.pose(t)
        _, p0 = traj.pose(np.array([0.0]))
        err = np.linalg.norm((est - est[0]) - (p_true - p_true[0]), axis=1)
        assert np.sqrt(np.mean(err ** 2)) <= 0.15, f"ATE {np.sqrt(np.mean(err ** 2)):.3f} m, max {err.max():.3f} m"
        drops = mapping.stats.snapshot()[1]
        assert any(k.startswith("lio:") for k in drops), f"bad sweep not counted: {drops}"
        sl = sites.drain()
        assert sl, "no landing_sites message"
        last = sl[-1]
        assert last.sites, f"no site: {last.no_site_reason}, rejected {last.rejected}"
        best = last.sites[0]
        assert best.class_id == PAVED
        ground_z_map = -p0[0, 2] + est[0, 2]  # ground at truth z = 0
        assert abs(best.position_m[2] - ground_z_map) < 0.15, f"site z {best.position_m[2]:.2f}, ground {ground_z_map:.2f}"
        xy_world = best.position_m[:2] - est[0, :2] + p0[0, :2]
        for lo, hi in world.boxes:  # not on or beside a box
            dx = max(lo[0] - xy_world[0], 0, xy_world[0] - hi[0])
            dy = max(lo[1] - xy_world[1], 0, xy_world[1] - hi[1])
            assert np.hypot(dx, dy) > 0.5, f"site {xy_world} within 0.5 m of a box {lo}..{hi}"
        # its transit corridor starts at the vehicle and tops out at the tallest thing beside the
        # way (the truth's boxes within the corridor's half-width, cells included), in map heights
        frm = np.asarray(last.transit_from_m)
        assert np.min(np.linalg.norm(est - frm, axis=1)) < 0.3, f"corridor starts at {frm}, not on the track"
        assert best.transit_top_m is not None, "the corridor over the mapped descent has no top"
        a, b = frm[:2] - est[0, :2] + p0[0, :2], xy_world
        hw = mapping.config.sites.corridor_half_width_m
        reach = hw + mapping.config.sites.corridor_cell_m * 1.5  # a cell on the corridor's edge
        d = [(_box_to_segment_m(lo, hi, a, b), float(hi[2])) for lo, hi in world.boxes]
        top = best.transit_top_m - ground_z_map
        assert top <= max([0.0] + [h for dist, h in d if dist <= reach]) + 0.3, (top, d)
        assert top >= max([0.0] + [h for dist, h in d if dist <= hw]) - 0.3, (top, d)
        snaps = maps.drain()
        assert snaps and snaps[-1].points.shape[0] > 1000
        seen = snaps[-1].confidence > 0  # voxels the camera saw (its footprint is far smaller than the LiDAR's)
        assert seen.sum() > 500, f"only {seen.sum()} labelled voxels"
        assert (snaps[-1].labels[seen] == PAVED).mean() > 0.99, (
            f"labelled voxels do not carry the high masks' label: {np.bincount(snaps[-1].labels[seen])}")
        under = seen & (np.linalg.norm(snaps[-1].points[:, :2] - est[-1, :2], axis=1) <= 1.5)
        assert under.sum() >= 30 and (snaps[-1].labels[under] == PAVED).mean() > 0.95, (
            f"the ground under the end of the descent took the close masks' label: "
            f"{np.bincount(snaps[-1].labels[under], minlength=SAND + 1)}")
        counts = mapping.stats.snapshot()[0]
        assert counts.get("sweeps_unlabelled_too_close", 0) >= 10, f"close masks not refused: {counts}"
        # the map sizes are health gauges (the soak reads them), each within its capacity
        for name in ("lio_map", "semantic"):
            n, cap = counts.get(f"{name}_voxels", 0), counts.get(f"{name}_capacity", 0)
            assert 0 < n <= cap, f"{name}: {n} voxels, capacity {cap}"
        assert counts["semantic_voxels"] > 1000, counts
        # the site flight lands on is re-tested by name (flight/state target), even off the list
        pub_state = bus.publisher(FLIGHT_STATE)

        def retest(target, cls):
            fs = m.FlightState(time.time_ns(), "FINAL", "SELECT", "test", 1.0, 10.0, np.asarray(target, float),
                               target_class_id=cls)
            deadline = time.monotonic() + 8
            while time.monotonic() < deadline:
                pub_state.put(fs)
                for ls in sites.drain():
                    if ls.target_query_m is not None and np.allclose(ls.target_query_m, target):
                        return ls
                time.sleep(0.1)
            raise AssertionError(f"no landing_sites re-testing {target}")

        ls = retest(best.position_m, PAVED)
        assert ls.target is not None, f"the best site fails its re-test: {ls.target_reason}"
        assert np.linalg.norm(ls.target.position_m[:2] - best.position_m[:2]) <= 1.0 + 1e-9
        assert abs(ls.target.position_m[2] - best.position_m[2]) < 0.1 and ls.target.class_id == PAVED
        ls = retest(best.position_m, GRASS)  # no grass in this map
        assert ls.target is None and ls.target_reason == "too_few_points"
        # the close look (closelook.py): a rock under the site in the FINAL sweeps from 3 m fails
        # the re-test, though the map from higher up passes it
        site = np.asarray(best.position_m, float)
        fs = m.FlightState(time.time_ns(), "FINAL", "SELECT", "test", 1.0, 10.0, site, target_class_id=PAVED)
        deadline = time.monotonic() + 5
        while mapping._phase() != "FINAL" and time.monotonic() < deadline:
            pub_state.put(fs)
            time.sleep(0.05)
        rng = np.random.default_rng(0)
        for h in (3.2, 3.1, 3.0):
            pts, sensor = ground_synth.ring_sweep(site, h, rng, rock=(site[0] + 0.4, site[1], 0.1, 0.25))
            mapping._look(pts, sensor)  # as _process does with each registered sweep
        assert mapping.stats.snapshot()[0].get("close_look_rough") == 1
        ls = retest(best.position_m, PAVED)
        assert ls.target is None and ls.target_reason.startswith("close look rough"), ls.target_reason
        # reset on operator command
        s.put(keys.gcs_command("reset_map"), m.OperatorCommand(time.time_ns(), "reset_map", "test", 1).encode())
        deadline = time.monotonic() + 5
        while mapping.stats.snapshot()[0].get("map_resets", 0) < 1 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert mapping.stats.snapshot()[0].get("map_resets") == 1
        assert mapping.close_look.verdict_for(site) is None, "the close look outlived the map it was in"


def test_the_closest_fused_view_comes_from_the_masks_model_unless_configured():
    from services.mapping.service import min_label_depth
    from shared_schema import decode_as

    info = m.CameraInfo(4, 4, K, np.zeros(5))
    mk = lambda rng: m.LabelMask.from_labels(np.zeros((4, 4), np.uint8), stamp_ns=1, seq=1, info=info,  # noqa: E731
                                             class_digest="x", model="x", valid_depth_m=rng)
    assert min_label_depth(mk((5.0, 60.0)), None) == 5.0  # the model's training views
    assert min_label_depth(mk((12.0, 90.0)), None) == 12.0
    assert min_label_depth(mk(None), None) == 0.0  # the model does not say: every mask is fused
    assert min_label_depth(mk((5.0, 60.0)), 3.0) == 3.0 and min_label_depth(mk((5.0, 60.0)), 0.0) == 0.0
    with pytest.raises(m.SchemaError, match="valid_depth_m"):
        decode_as(m.LabelMask, m.LabelMask(**{**mk((5.0, 60.0)).__dict__, "valid_depth_m": np.array([9.0, 2.0])}).encode())


@pytest.mark.parametrize("phase", ["FINAL", "MAP"])
def test_the_final_descent_keeps_the_labels_of_the_mapping_altitude(mapping, client_settings, phase):
    """The shipped model calls the pad a building from 5-7 m, inside its 5-60 m training range.
    In FINAL those masks (from under fusion.final_min_label_depth_m, 8 m) must not relabel the
    ground under the vehicle; in any other phase they are fused as before."""
    from shared_schema.classes import BUILDING

    keys = Keys("mp")
    traj = synth.Trajectory(t_hover=0.5, t_end=6.5, z0=10.0, z_end=4.0, dx=1.0, dy=0.5, yaw_end=0.2)
    world = synth.cluttered_world(seed=2)
    with open_session(client_settings) as s:
        bus = Bus(s, keys)
        maps = Fifo(100)
        bus.subscribe(MAPPING_MAP, maps.put)
        with _flight_states(bus, lambda: phase):
            synth.publish_descent(bus, traj, world, K, PAVED, label_below=(7.5, BUILDING))
            time.sleep(1.5)
        snaps = maps.drain()
        assert snaps, "no map snapshot"
        snap = snaps[-1]
        end = traj.pose(np.array([6.5]))[1][0]
        start = traj.pose(np.array([0.0]))[1][0]
        odo_end = mapping._last_odo.position_m  # map frame: origin at the start pose
        under = (snap.confidence > 0) & (np.linalg.norm(snap.points[:, :2] - odo_end[:2], axis=1) <= 1.5)
        assert under.sum() >= 30, f"{under.sum()} labelled voxels under the vehicle (moved {end - start})"
        building = float((snap.labels[under] == BUILDING).mean())
        counts = mapping.stats.snapshot()[0]
        if phase == "FINAL":
            assert building < 0.05, f"{building:.0%} of the ground under the final descent took the low masks' label"
            assert counts.get("sweeps_unlabelled_final", 0) >= 15, counts
        else:
            assert building > 0.15, f"only {building:.0%} building: the test does not show the low masks fused"
            assert counts.get("sweeps_unlabelled_final", 0) == 0, counts



def test_the_lio_plane_spread_reaches_the_pipeline(mapping):
    """`lio.plane_min_spread_m` (default 0.2 m: ring lines laid a little apart on successive sweeps
    of a descent are not planes) is what the service's LIO map fits planes with."""
    deadline = time.monotonic() + 10.0
    while not hasattr(mapping, "lio") and time.monotonic() < deadline:
        time.sleep(0.05)
    assert mapping.lio.map.plane_min_spread_m == 0.2
    cfg = mapping.config.model_copy(update={"lio": LioSettings(plane_min_spread_m=0.12)})
    svc = MappingService(cfg)
    svc.calib = mapping.calib
    assert LioPipeline(svc._lio_config()).map.plane_min_spread_m == 0.12
    with pytest.raises(ValueError):
        LioSettings(plane_min_spread_m=0.0)


def test_a_stop_lets_the_site_search_in_flight_publish_before_the_session_closes(tmp_path, client_settings,
                                                                                 monkeypatch):
    """A stop (SIGINT from systemd, a test's request_stop) that comes while a site search runs:
    the search finishes and its sites reach the bus, instead of a put on the closed session being
    logged as a failed search (seen at the end of the replay test)."""
    import services.mapping.service as ms

    real, running = ms.search_sites, threading.Event()

    def slow_search(*a, **kw):  # a search over a big map, on a loaded machine
        running.set()
        time.sleep(1.5)
        return real(*a, **kw)

    monkeypatch.setattr(ms, "search_sites", slow_search)
    svc = MappingService(_config(tmp_path, client_settings))
    th = threading.Thread(target=svc.run, daemon=True)
    th.start()
    traj = synth.Trajectory(t_hover=0.5, t_end=3.0, z0=10.0, z_end=8.0)
    with open_session(client_settings) as s:
        bus = Bus(s, Keys("mp"))
        sites = Fifo(100)
        bus.subscribe(MAPPING_SITES, sites.put)
        synth.publish_descent(bus, traj, synth.cluttered_world(seed=3), K, PAVED, t1=3.0)
        running.clear()
        assert running.wait(10), f"no site search ran: {svc.stats.snapshot()}"
        before = svc.stats.snapshot()[0].get("site_searches", 0)
        sites.drain()
        svc.request_stop()  # 1.5 s before the search in flight ends
        th.join(timeout=15)
        assert not th.is_alive()
        time.sleep(0.5)
        counts, drops, _ = svc.stats.snapshot()
        assert counts.get("site_searches", 0) == before + 1, counts
        assert "site_search_error" not in drops and "site_search_cut_by_stop" not in counts, (counts, drops)
        assert sites.drain(), "the search in flight at the stop published nothing"


def test_a_site_given_up_is_watched_a_while_longer(mapping, client_settings):
    """A person walks into the site being landed on and on through it; the landing is given up
    (flight's target goes) at 1 s. The watch goes on for hazards.linger_s (10 s), so flight sees
    them walk on (its mission reads the heading from the sightings), then stops."""
    deadline = time.monotonic() + 10.0
    while not hasattr(mapping, "pub_hazard") and time.monotonic() < deadline:
        time.sleep(0.05)
    assert mapping.config.hazards.linger_s == 10.0
    site = np.array([5.0, 0.0, 0.0])
    target = [(site, PAVED)]
    mapping._target = lambda: target[0]  # as from flight/state; no sweeps reach the service here
    g = np.arange(-6.0, 6.01, 0.25)
    ground = np.array([(site[0] + x, y, 0.0) for x in g for y in g])
    rng = np.random.default_rng(3)

    def person(xy):
        a, r, z = rng.uniform(0, 2 * np.pi, 60), rng.uniform(0, 0.2, 60), rng.uniform(0.2, 1.7, 60)
        return np.c_[xy[0] + r * np.cos(a), xy[1] + r * np.sin(a), z]

    keys = Keys("mp")
    got = Fifo(256)
    with open_session(client_settings) as s:
        bus = Bus(s, keys)
        bus.subscribe(MAPPING_HAZARDS, got.put)
        time.sleep(0.5)
        t0 = time.time_ns()
        walked = []
        for k in range(40):  # 4 s at 10 sweeps/s, walking +y at 1.3 m/s from 2.5 m before the site
            t = 0.1 * k
            if t >= 1.0:
                target[0] = None  # aborted: flight has no target any more
            xy = site[:2] + np.array([0.0, -2.5 + 1.3 * t])
            walked.append((t, xy))
            pts = np.vstack([ground, person(xy)])
            mapping._watch_site(pts, np.full(len(pts), -1, np.int16), np.array([0.0, 0.0, 8.0]), t0 + int(t * 1e9))
        # 11.5 s after the start (10.5 s after the abort) someone stands on it again: not watched
        pts = np.vstack([ground, person(site[:2])])
        mapping._watch_site(pts, np.full(len(pts), -1, np.int16), np.array([0.0, 0.0, 8.0]), t0 + int(11.5e9))
        deadline = time.monotonic() + 5.0
        seen = []
        while time.monotonic() < deadline:
            seen.extend(got.drain())
            time.sleep(0.1)
    ts = np.array([(h.stamp_ns - t0) / 1e9 for h in seen])
    assert ts.size >= 20, f"{ts.size} hazards"
    assert (ts >= 1.0).sum() >= 15, f"after the abort: {np.sort(ts)}"  # inside 2 m from 0.15 s to ~3.2 s
    assert ts.max() < 11.0, "watched past linger_s"
    for h, t in zip(seen, ts, strict=True):
        assert np.allclose(h.site_m, site), h.site_m
        xy = dict((round(tw, 1), p) for tw, p in walked)[round(float(t), 1)]
        assert np.linalg.norm(h.position_m[:2] - xy) < 0.2, (t, h.position_m, xy)


def test_the_search_radius_keeps_a_big_maps_search_within_its_budget():
    """A search's cost grows with the area searched: on a map where 30 m round cost 0.46 s
    (soak i), the radius settles where a search takes the 0.3 s budget, grows back to 30 m
    when the map is cheap again, and never goes under the floor."""
    s = SitesSettings()
    assert (s.search_radius_m, s.search_budget_s, s.min_search_radius_m) == (30.0, 0.3, 10.0)
    r, cost = s.search_radius_m, lambda r: 0.46 * (r / 30.0) ** 2
    for _ in range(12):
        r = next_search_radius(r, cost(r), s)
    assert 23.0 < r < 25.5 and abs(cost(r) - 0.3) < 0.03, (r, cost(r))
    for _ in range(8):  # the map thinned out (a reset): quick searches, back to the full radius
        r = next_search_radius(r, 0.02, s)
    assert r == 30.0
    for _ in range(20):
        r = next_search_radius(r, 5.0, s)
    assert r == 10.0, "floor"
    assert next_search_radius(12.0, 5.0, SitesSettings(search_budget_s=0.0)) == 30.0, "no budget: fixed radius"
    assert next_search_radius(12.0, float("nan"), s) == 30.0
    with pytest.raises(ValueError):
        SitesSettings(search_radius_m=8.0)  # under the 10 m floor


def test_the_lidar_lock_measures_in_final_from_the_sweeps_before_it(mapping, client_settings):
    """Flight in MAP for the first 3 s of a descent over boxes, then FINAL with a HOLD in it: the
    odometry carries no lock before FINAL and one after, built from the sweeps of the 3 s before
    (lidar_lock: started once, not again after the HOLD) and measured on every sweep. The LIO here holds no prior; its frame moves a few
    cm against the truth on its own (6 cm over the reference sweeps themselves, so the reference
    is their blend), and the lock must follow that move within 4 cm. The lock's accuracy against
    rendered sweeps is test_lidarlock's; this is the service's wiring."""
    keys = Keys("mp")
    traj = synth.Trajectory(t_hover=0.5, t_end=6.5, z0=10.0, z_end=3.0, dx=0.5, dy=0.15, yaw_end=0.2)  # 0.16 m/s sideways at most
    world = synth.cluttered_world(seed=3)
    with open_session(client_settings) as s:
        bus = Bus(s, keys)
        odo = Fifo(1000)
        bus.subscribe(MAPPING_ODOMETRY, odo.put)
        t_final = time.monotonic() + 1.0 + 3.3  # publish_descent waits 1 s, then 10 sweeps/s

        def phase():  # MAP, FINAL, a HOLD in FINAL (the lock goes on through it), FINAL
            dt = time.monotonic() - t_final
            return "MAP" if dt < 0 else "HOLD" if 1.0 <= dt < 1.6 else "FINAL"

        with _flight_states(bus, phase):
            synth.publish_descent(bus, traj, world, K, PAVED)
            time.sleep(1.0)
        odos = odo.drain()
    locked = [o for o in odos if o.lock_offset_m is not None]
    first = next(i for i, o in enumerate(odos) if o.lock_offset_m is not None)
    # MAP's sweeps came first and were remembered (how many depends on how far the service lags
    # the wall clock FINAL starts by), then every sweep is locked
    counts = mapping.stats.snapshot()[0]
    assert first >= 5 and all(o.lock_offset_m is not None for o in odos[first:]), (first, {k: v for k, v in counts.items() if k.startswith("lidar_lock")}, [o.lock_offset_m is not None for o in odos[first:]])
    assert len(locked) >= 20, f"{len(locked)} of {len(odos)} sweeps locked"
    # the LIO's error against the truth (the map frame's origin is the start pose, yaw 0 as the
    # truth's): what the lock should add is its mean over the reference sweeps less its own now
    t = np.array([o.stamp_ns for o in odos]) / 1e9
    est = np.array([o.position_m for o in odos])
    _, p_true = traj.pose(t)
    err = (est - est[0]) - (p_true - p_true[0])
    t_ref = t[first]
    ref = err[(t >= t_ref - 3.0) & (t < t_ref)].mean(axis=0)
    truth = (ref - err[first:])[:, :2]
    off = np.array([o.lock_offset_m for o in locked])
    assert np.max(np.hypot(*(off - truth).T)) < 0.04, np.column_stack([off, truth]).round(3)
    assert all(0 < o.lock_std_m < 0.05 for o in locked[5:])
    assert counts.get("lidar_lock:started") == 1 and counts.get("lidar_lock:measured", 0) >= 20, counts
    assert not counts.get("lidar_lock:no_reference"), counts


def test_the_lio_starts_over_from_the_autopilot_when_the_takeoff_ends(mapping, client_settings):
    """Flight in TAKEOFF for the first 2 s, then SEARCH, the autopilot's pose on flight/telemetry:
    once, when TAKEOFF ends, the LIO starts over (map cleared, navigation state from the
    autopilot's pose, see LioSettings.restart_after_takeoff) and goes on in the same frame;
    SEARCH going on does not start it again."""
    keys = Keys("mp")
    traj = synth.Trajectory(t_hover=0.5, t_end=6.5, z0=10.0, z_end=6.0, dx=2.0, dy=0.5, yaw_end=0.3)
    world = synth.cluttered_world(seed=3)
    with open_session(client_settings) as s:
        bus = Bus(s, keys)
        odo = Fifo(1000)
        bus.subscribe(MAPPING_ODOMETRY, odo.put)
        t_search = time.monotonic() + 1.0 + 2.0  # publish_descent waits 1 s, then 10 sweeps/s

        def phase():
            return "TAKEOFF" if time.monotonic() < t_search else "SEARCH"

        with _flight_states(bus, phase):
            synth.publish_descent(bus, traj, world, K, PAVED, telemetry=True)
            time.sleep(1.0)
        odos = odo.drain()
    counts = mapping.stats.snapshot()[0]
    assert counts.get("lio_restarted_after_takeoff") == 1 and counts.get("map_resets") == 1, counts
    assert counts.get("lio:initialised") == 2 and counts.get("lio:initialised_from_prior") == 2, counts
    t = np.array([o.stamp_ns for o in odos]) / 1e9
    assert (t < 2.3).sum() >= 10 and (t > 3.5).sum() >= 25, t.round(1)  # before and after it
    _, p_true = traj.pose(t)
    err = np.linalg.norm(np.array([o.position_m for o in odos]) - p_true, axis=1)
    assert err.max() < 0.3, np.column_stack([t, err]).round(2)  # the same frame throughout
