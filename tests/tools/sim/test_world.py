"""Scenario parsing and the world's ground truth (heights, classes, safe sites, walkers)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared_schema.classes import LANDABLE, PAVED, PERSON, WATER
from tools.sim.scenario import SCENARIO_DIR, ScenarioError, available_scenarios, load_scenario, parse_scenario
from tools.sim.world import Reason, SimWorld

# ---------------------------------------------------------------------------------------------
# scenario files
# ---------------------------------------------------------------------------------------------
REQUIRED = {"default", "pad_beside_trees", "water_near_paved", "sloped_ramp", "rough_paved", "no_safe_site", "random"}


def test_shipped_scenarios_load_by_name_and_path():
    names = set(available_scenarios())
    assert REQUIRED <= names, f"missing scenario files: {REQUIRED - names}"
    for name in sorted(REQUIRED):
        scn = load_scenario(name)
        assert scn.name == name
        assert load_scenario(SCENARIO_DIR / f"{name}.toml") == scn, f"{name}: path and name load differently"
    assert load_scenario("default", seed=99).seed == 99


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("[world]\nsise_m = 60.0\n", "world.sise_m"),  # unknown key
        ("[world]\nsize_m = 'big'\n", "world.size_m"),  # wrong type
        ("seed = -3\n", "seed"),  # out of range
        ("[[features]]\ntype = 'pad'\ncenter_m = [0.0, 0.0]\nsize_m = [4.0, 4.0]\ncolour = 'red'\n", "features[0].colour"),
        ("[[features]]\ntype = 'ramp'\ncenter_m = [0.0, 0.0]\nsize_m = [4.0, 4.0]\n", "features[0].slope_deg"),
        ("[[features]]\ntype = 'pad'\ncenter_m = [0.0, 0.0]\nsize_m = [4.0, 4.0]\nclass = 'lava'\n", "features[0].class"),
        ("[[features]]\ntype = 'spaceship'\n", "features[0]"),
        ("[camera]\nwidth = 640\nfov = 3\n", "camera.fov"),
        ("[lidar]\nn_beams = 'many'\n", "lidar.n_beams"),
    ],
)
def test_malformed_scenario_names_the_key(tmp_path, text, key):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ScenarioError) as ei:
        load_scenario(p)
    assert key in str(ei.value), f"error does not name {key!r}: {ei.value}"
    assert isinstance(ei.value, ValueError)


def test_bad_toml_and_unknown_name(tmp_path):
    p = tmp_path / "broken.toml"
    p.write_text("[world\nsize_m = 3\n")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(p)
    with pytest.raises(ScenarioError, match="no scenario named"):
        load_scenario("no_such_world")


def test_overrides_are_validated_too():
    scn = load_scenario("default", overrides={"world": {"size_m": 60.0}})
    assert scn.world.size_m == 60.0
    with pytest.raises(ScenarioError, match="world.size_mm"):
        load_scenario("default", overrides={"world": {"size_mm": 60.0}})


def test_random_kind_depends_on_seed_and_resolves_reproducibly():
    a = load_scenario("random", seed=1, overrides={"world": {"size_m": 80.0}})
    b = load_scenario("random", seed=2, overrides={"world": {"size_m": 80.0}})
    ra, rb = a.resolved(), b.resolved()
    assert ra.kind == "fixed" and len(ra.features) > 0
    assert ra.to_dict()["features"] != rb.to_dict()["features"], "different seeds gave the same random features"
    # the resolved scenario, written out and read back, is the same scenario
    again = parse_scenario(ra.to_dict())
    assert again == ra, "resolved scenario does not round-trip through its dict"


# ---------------------------------------------------------------------------------------------
# terrain queries
# ---------------------------------------------------------------------------------------------
def test_terrain_size_and_resolution(test_world):
    w = test_world
    assert w.size_m == pytest.approx(60.0)
    assert w.resolution_m <= 0.25 + 1e-9
    assert w.heights.shape == (w.n + 1, w.n + 1) and w.classes.shape == (w.n, w.n)


def test_class_and_height_queries_vectorised(test_world, layout):
    w = test_world
    xs = np.array([layout["pad"][0], layout["water"][0], 1e6, np.nan])
    ys = np.array([layout["pad"][1], layout["water"][1], 0.0, 0.0])
    cls = w.class_at(xs, ys)
    assert cls.shape == (4,) and cls.dtype == np.uint8
    assert cls[0] == PAVED, f"pad centre class {cls[0]}"
    assert cls[1] == WATER, f"water centre class {cls[1]}"
    assert cls[2] == 0 and cls[3] == 0, "outside / NaN must be void"
    h = w.height_at(xs, ys)
    assert np.isfinite(h[:2]).all() and np.isnan(h[2:]).all()
    # 2-D input keeps its shape; the pad is flat
    gx, gy = np.meshgrid(np.linspace(-3, 3, 7) + layout["pad"][0], np.linspace(-3, 3, 5) + layout["pad"][1])
    hp = w.height_at(gx, gy)
    assert hp.shape == (5, 7)
    assert np.ptp(hp) <= 1e-9, f"pad not flat: height spread {np.ptp(hp):.4f} m"


def test_height_at_matches_the_ray_cast_mesh(test_world):
    rng = np.random.default_rng(0)
    xy = rng.uniform(-29, 29, (500, 2))
    o = np.column_stack([xy, np.full(len(xy), 50.0)])
    hits = test_world.cast(o, np.tile([0.0, 0.0, -1.0], (len(xy), 1)))
    terrain = hits.geometry == 1
    z_cast = 50.0 - hits.t_m[terrain]
    z_q = test_world.height_at(xy[terrain, 0], xy[terrain, 1])
    err = np.abs(z_cast - z_q).max()
    assert err <= 2e-3, f"height_at differs from the mesh by {err:.4f} m"
    cls_cast = hits.class_id[terrain]
    assert (cls_cast == test_world.class_at(xy[terrain, 0], xy[terrain, 1])).mean() >= 0.99


def test_the_surface_ceiling_bounds_the_top_surface_and_hugs_open_ground(test_world):
    """The physics skips the exact (ray-cast) ground while the gear is over the ceiling: it must
    never be under the surface, objects included, and be near it on open ground."""
    from tools.sim.runner import ground_ceiling_fn, ground_height_fn

    w = test_world
    rng = np.random.default_rng(4)
    xy = [rng.uniform(-31, 31, (4000, 2))]  # the whole world and a little past its edge
    for o in w.objects:  # densely over and round every object (tree crown, car, rocks)
        lo, hi = o.footprint_xy.min(0) - 0.5, o.footprint_xy.max(0) + 0.5
        xy.append(rng.uniform(lo, hi, (300, 2)))
    xy = np.concatenate(xy)
    ground, ceiling = ground_height_fn(w), ground_ceiling_fn(w)
    z = np.array([ground(x, y) for x, y in xy])
    c = np.array([ceiling(x, y) for x, y in xy])
    assert np.isfinite(z).all()
    walker = ~np.isfinite(c)  # near the walker's standing place: no bound, the exact ground
    xy0 = w.walkers[0].pose_at(0)[0]
    assert (np.hypot(*(xy[walker] - xy0).T) < 1.0).all()
    assert (c[~walker] >= z[~walker]).all(), f"{(c[~walker] < z[~walker]).sum()} points above the ceiling"
    open_ground = np.array([w.surface_ceiling_at(x, y) for x, y in xy[:4000]]) - z[:4000] < 0.05
    assert open_ground.mean() > 0.8  # most cells: within 5 cm of the ground (not a loose box)


# ---------------------------------------------------------------------------------------------
# safe landing ground truth
# ---------------------------------------------------------------------------------------------
def test_is_safe_landing_cases(test_world, layout):
    w = test_world
    ok, why = w.is_safe_landing(*layout["pad"], footprint_radius_m=1.0)
    assert ok, f"pad centre should be safe: {why}"
    ok, why = w.is_safe_landing(*layout["water"], footprint_radius_m=1.0)
    assert not ok and why == "not_landable: water", why
    ok, why = w.is_safe_landing(*layout["ramp"], footprint_radius_m=1.0)
    assert not ok and why.startswith("slope"), why
    slope = float(why.split()[1])
    assert abs(slope - 20.0) <= 1.0, f"ramp slope measured {slope} deg, built 20 deg"
    ok, why = w.is_safe_landing(*layout["rough"], footprint_radius_m=1.0)
    assert not ok and why.startswith("rough"), why
    ok, why = w.is_safe_landing(*layout["tree"], footprint_radius_m=1.0)
    assert not ok and why == "obstructed: vegetation", why
    # beside the tree crown (radius 3 m) but under it at 1.5 m from the trunk
    ok, why = w.is_safe_landing(layout["tree"][0] + 1.5, layout["tree"][1], footprint_radius_m=0.5)
    assert not ok and "vegetation" in why, why
    ok, why = w.is_safe_landing(29.8, 0.0, footprint_radius_m=1.0)
    assert not ok and why == "out_of_bounds", why


def test_footprint_radius_matters_near_water(test_world, layout):
    """A site 1 m outside the water's edge is safe for a small footprint, not for a large one."""
    w = test_world
    wx, wy = layout["water"]
    # 7 m from the water centre (radius 6 m): safe for r=0.5, unsafe for r=2 (touches water)
    x = wx + 7.0
    ok_small, why_small = w.is_safe_landing(x, wy, footprint_radius_m=0.5)
    ok_big, why_big = w.is_safe_landing(x, wy, footprint_radius_m=2.0)
    assert ok_small, why_small
    assert not ok_big and "water" in why_big, why_big


def test_safe_map_agrees_with_point_queries(test_world, layout):
    w = test_world
    sm = w.safe_map(resolution_m=1.0, footprint_radius_m=1.0)
    xs, ys = sm.centers()
    rng = np.random.default_rng(1)
    for _ in range(60):
        iy, ix = rng.integers(0, len(ys)), rng.integers(0, len(xs))
        ok, why = w.is_safe_landing(xs[ix], ys[iy], footprint_radius_m=1.0)
        assert ok == bool(sm.safe[iy, ix]), f"map and query disagree at ({xs[ix]}, {ys[iy]}): {why}"
    assert sm.is_safe(*layout["pad"]), "pad centre not safe in the map"
    assert not sm.is_safe(*layout["water"])
    best = sm.largest_area_center()
    assert best is not None
    ok, why = w.is_safe_landing(best[0], best[1], footprint_radius_m=1.0)
    assert ok, f"largest safe area centre {best} is not safe: {why}"
    areas = sm.areas()
    assert areas[0][2] >= areas[-1][2]


def test_walker_moves_and_blocks_sites(test_world):
    w = test_world
    walker = w.walkers[0]
    xy0, _ = walker.pose_at(0)
    xy5, yaw5 = walker.pose_at(5_000_000_000)
    assert np.allclose(xy0, [0.0, 20.0])
    assert np.allclose(xy5, [10.0, 20.0], atol=1e-6), f"walker at 5 s: {xy5} (2 m/s along x)"
    assert abs(yaw5) < 1e-9
    # ping-pong: at 15 s (30 m walked) it is back at x = 10 heading -x
    xy15, yaw15 = walker.pose_at(15_000_000_000)
    assert np.allclose(xy15, [10.0, 20.0], atol=1e-6) and abs(abs(yaw15) - math.pi) < 1e-9
    ok, why = w.is_safe_landing(10.0, 20.0, footprint_radius_m=1.0, t_ns=5_000_000_000)
    assert not ok and why == "obstructed: person", why
    ok, why = w.is_safe_landing(10.0, 20.0, footprint_radius_m=1.0, t_ns=0)
    assert ok, f"walker is 10 m away at t=0, site should be safe: {why}"
    # seen from above at 5 s
    hits = w.cast(np.array([[10.0, 20.0, 30.0]]), np.array([[0.0, 0.0, -1.0]]), t_ns=5_000_000_000)
    assert hits.class_id[0] == PERSON
    top = 30.0 - hits.t_m[0]
    expected = float(w.height_at(10.0, 20.0)) + walker.height_m
    assert abs(top - expected) <= 0.01, f"walker top at {top:.3f} m, expected {expected:.3f} m"


def test_walker_added_at_run_time_walks_once_and_stands(test_world):
    w = test_world
    n0 = len(w.walkers)
    old = w.walkers
    walker = w.add_walker(np.array([[0.0, 0.0], [4.0, 0.0]]), 2.0, start_s=10.0)
    try:
        assert len(w.walkers) == n0 + 1 and len(old) == n0, "the list a render thread holds must not change"
        assert np.allclose(walker.pose_at(5_000_000_000)[0], [0.0, 0.0]), "moved before its start"
        assert np.allclose(walker.pose_at(11_000_000_000)[0], [2.0, 0.0], atol=1e-6)
        for t in (12, 20, 100):  # walked the 4 m path once, then stands at its end
            assert np.allclose(walker.pose_at(t * 1_000_000_000)[0], [4.0, 0.0], atol=1e-6), t
        ok, why = w.is_safe_landing(4.0, 0.0, footprint_radius_m=1.0, t_ns=30_000_000_000)
        assert not ok and why == "obstructed: person", why
    finally:
        w.walkers = old


def test_world_is_deterministic(world_dicts):
    make, _ = world_dicts
    a = SimWorld(parse_scenario(make(size_m=40.0, seed=5)))
    b = SimWorld(parse_scenario(make(size_m=40.0, seed=5)))
    c = SimWorld(parse_scenario(make(size_m=40.0, seed=6)))
    assert a.heights.tobytes() == b.heights.tobytes()
    assert a.classes.tobytes() == b.classes.tobytes()
    assert a._obj_verts.tobytes() == b._obj_verts.tobytes()
    assert a.heights.tobytes() != c.heights.tobytes(), "different seeds gave identical terrain"


# ---------------------------------------------------------------------------------------------
# shipped adversarial worlds (built at reduced cost where possible)
# ---------------------------------------------------------------------------------------------
def test_no_safe_site_world_has_nothing_safe_in_the_search_area():
    w = SimWorld(load_scenario("no_safe_site"))
    sm = w.safe_map(resolution_m=0.5, search_only=True)
    assert sm.safe.sum() == 0, f"{sm.safe.sum()} safe cells, first at {sm.largest_area_center()}"
    # but the start pad outside the search area is safe
    ok, why = w.is_safe_landing(w.scenario.start.x_m, w.scenario.start.y_m)
    assert ok, why


def test_default_world_pad_is_safe_and_near_the_start():
    w = SimWorld(load_scenario("default"))
    ok, why = w.is_safe_landing(24.0, 16.0)
    assert ok, why
    assert w.class_at(0.0, 0.0) != PAVED, "the pad must not be under the start"
    assert 200.0 <= w.size_m and w.resolution_m <= 0.25
    assert 2 * w.n * w.n >= 1_280_000


@pytest.mark.parametrize(
    ("name", "bad_xy", "bad_class", "reason", "good_xy"),
    [
        ("water_near_paved", (10.0, 20.0), WATER, Reason.NOT_LANDABLE, (10.0, 1.0)),
        ("sloped_ramp", (15.0, 0.0), PAVED, Reason.SLOPE, (15.0, -20.0)),
        ("rough_paved", (15.0, 0.0), PAVED, Reason.ROUGH, (10.0, -20.0)),
        ("pad_beside_trees", (15.0, 10.0), PAVED, Reason.OBSTRUCTED, (18.0, 10.0)),
    ],
)
def test_adversarial_worlds(name, bad_xy, bad_class, reason, good_xy):
    """Each adversarial world has a trap that looks landable from above and a safe pad."""
    w = SimWorld(load_scenario(name))
    c = w.evaluate_sites(np.array([bad_xy[0], good_xy[0]]), np.array([bad_xy[1], good_xy[1]]))
    assert int(w.class_at(*bad_xy)) == bad_class, f"{name}: terrain class at the trap is {w.class_at(*bad_xy)}"
    assert Reason(int(c.reason[0])) == reason, f"{name} at {bad_xy}: {Reason(int(c.reason[0])).name}"
    assert c.safe[1], f"{name}: pad at {good_xy} not safe: {Reason(int(c.reason[1])).name}"
    assert int(w.class_at(*good_xy)) in LANDABLE


@pytest.mark.parametrize("name", [n for n in available_scenarios() if n != "no_safe_site"])
def test_every_shipped_scenario_builds_with_a_safe_site(name):
    """(no_safe_site has its own test above.)"""
    w = SimWorld(load_scenario(name))
    sm = w.safe_map(resolution_m=1.0, search_only=True)
    best = sm.largest_area_center()
    assert best is not None and best[2] >= 4.0, f"{name}: no safe area in the search disk"
    assert w.is_safe_landing(best[0], best[1])[0]


def test_class_edges_follow_the_feature_shape_to_a_few_cm():
    """A pad rotated 17 deg: points 10 cm inside / outside its edges get the right class."""

    def build(supersample: int) -> SimWorld:
        return SimWorld(parse_scenario({
            "world": {"size_m": 30.0, "relief_m": 0.0, "patch_fraction": 0.0, "label_supersample": supersample},
            "features": [{"type": "pad", "center_m": [0.3, -0.2], "size_m": [10.0, 6.0], "yaw_deg": 17.0}],
        }))

    c, s = math.cos(math.radians(17.0)), math.sin(math.radians(17.0))
    t = np.linspace(-0.45, 0.45, 200)
    pts_in, pts_out = [], []
    for (u0, v0, du, dv, half) in ((5.0, 0.0, 0.0, 1.0, 3.0), (0.0, 3.0, 1.0, 0.0, 5.0)):
        for sign in (1.0, -1.0):
            for off, bucket in ((-0.1, pts_in), (0.1, pts_out)):
                u = sign * (u0 + off * (du == 0)) + du * t * 2 * half
                v = sign * (v0 + off * (dv == 0)) + dv * t * 2 * half
                bucket.append(np.stack([0.3 + c * u - s * v, -0.2 + s * u + c * v], axis=1))
    pin, pout = np.concatenate(pts_in), np.concatenate(pts_out)
    fine = build(4)
    assert fine.label_resolution_m <= 0.0625 + 1e-9
    wrong_in = (fine.class_at(pin[:, 0], pin[:, 1]) != PAVED).sum()
    wrong_out = (fine.class_at(pout[:, 0], pout[:, 1]) == PAVED).sum()
    assert wrong_in == 0 and wrong_out == 0, f"{wrong_in} inside and {wrong_out} outside points misclassified"
    coarse = build(1)
    wrong_coarse = (coarse.class_at(pin[:, 0], pin[:, 1]) != PAVED).sum() + (
        coarse.class_at(pout[:, 0], pout[:, 1]) == PAVED).sum()
    assert wrong_coarse > 0, "the check cannot tell a 0.25 m raster from a fine one"
    # and the pad itself is a safe site
    assert fine.is_safe_landing(0.3, -0.2)[0]
