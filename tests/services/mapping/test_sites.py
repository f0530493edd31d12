"""Landing-site search (services/mapping/sites.py) on synthetic clouds with 1.5 cm noise (the
search gets voxel centroids, whose noise in eval_sites' maps is ~0.7-1.4 cm).

Default config: candidate radius 0.7 m, max slope 8 deg, max sigma_z 3 cm, 3 cells over 5 cm
bumps, rough area 15% within 2 m, obstacle clearance 0.3 m in a 1.0 m descent cylinder, edge
margin 0.7 m.
"""

from __future__ import annotations

import math
import tracemalloc

import numpy as np
import pytest

from services.mapping import sites as sites_module
from services.mapping.sites import (
    NO_SITE_ALL_REJECTED,
    NO_SITE_EMPTY,
    NO_SITE_NO_FINITE,
    NO_SITE_NO_LANDABLE,
    NO_SITE_UNLABELLED,
    PASSED,
    REASONS,
    SiteSearchConfig,
    evaluate_candidates,
    search_sites,
)
from shared_schema.classes import BUILDING, GRASS, OBSTACLE, PAVED, VEGETATION, WATER

NOISE_M = 0.015
DENSITY = 150.0  # points per m^2


def cloud(x0, x1, y0, y1, z_fn=None, label=PAVED, density=DENSITY, noise=NOISE_M, seed=0):
    """Uniform random xy in a rectangle, z = z_fn(x, y) + gaussian noise; returns (pts, labels)."""
    rng = np.random.default_rng(seed)
    n = int((x1 - x0) * (y1 - y0) * density)
    xy = np.c_[rng.uniform(x0, x1, n), rng.uniform(y0, y1, n)]
    z = np.zeros(n) if z_fn is None else z_fn(xy[:, 0], xy[:, 1])
    pts = np.c_[xy, z + rng.normal(0, noise, n)]
    return pts, np.full(n, label, dtype=np.int64)


def merge(*parts):
    return np.concatenate([p for p, _ in parts]), np.concatenate([lab for _, lab in parts])


def reason_at(pts, labels, xy, cls=PAVED, cfg=None):
    ev = evaluate_candidates(pts, labels, cls, np.array([xy], dtype=float), cfg)
    r = int(ev.reason[0])
    return ("passed" if r == PASSED else REASONS[r]), ev


def test_flat_disc_passes():
    pts, lab = cloud(-3, 3, -3, 3, seed=1)
    name, ev = reason_at(pts, lab, (0.0, 0.0))
    assert name == "passed", f"flat paved rejected: {name}"
    assert 0.005 < ev.sigma_z_m[0] < 0.045, f"sigma_z {ev.sigma_z_m[0]:.4f} m for 3 cm noise"
    assert math.degrees(ev.alpha_rad[0]) < 2.0, f"slope {math.degrees(ev.alpha_rad[0]):.2f} deg on a level plane"
    assert abs(ev.centre_xyz[0, 2]) < 0.02, f"site height {ev.centre_xyz[0, 2]:.3f} m, want 0"
    res = search_sites(pts, lab)
    assert res.best is not None and res.no_site is None, f"no site on a flat 6x6 m pad: {res.rejected}"
    assert res.class_index == PAVED and res.best.class_name == "paved"
    x, y, z = res.best.position_m
    assert max(abs(x), abs(y)) <= 3 - 0.7 + 0.2, f"site {x:.2f},{y:.2f} too close to the pad edge"
    assert res.best.edge_distance_m >= 0.7
    assert np.isfinite(res.best.score) and res.best.score > 0
    assert len(res.sites) > 1, "a 6x6 m pad holds several separated sites"
    xy = np.array([s.position_m[:2] for s in res.sites])
    d = np.hypot(*(xy[:, None] - xy[None]).transpose(2, 0, 1))[np.triu_indices(len(xy), 1)]
    assert d.min() >= 0.7 - 1e-9, f"top-k sites only {d.min():.2f} m apart"
    scores = [s.score for s in res.sites]
    assert scores == sorted(scores, reverse=True)
    assert res.rejected["near_edge"] > 0, "candidates on the pad border should fail near_edge"


def test_slope_15_deg_fails_slope():
    k = math.tan(math.radians(15))
    pts, lab = cloud(-3, 3, -3, 3, lambda x, y: k * x, seed=2)
    name, ev = reason_at(pts, lab, (0.0, 0.0))
    assert name == "slope", f"15 deg slope failed for {name}"
    assert abs(math.degrees(ev.alpha_rad[0]) - 15) < 1.5, f"slope measured {math.degrees(ev.alpha_rad[0]):.2f} deg"
    res = search_sites(pts, lab)
    assert res.best is None and res.no_site == NO_SITE_ALL_REJECTED
    assert res.rejected["slope"] > 0.5 * res.n_candidates, f"rejections {res.rejected}"
    # 5 deg is within the 8 deg limit.
    k5 = math.tan(math.radians(5))
    pts5, lab5 = cloud(-3, 3, -3, 3, lambda x, y: k5 * y, seed=3)
    assert reason_at(pts5, lab5, (0.0, 0.0))[0] == "passed"


def test_step_10cm_fails_rough_and_without_the_roughness_tests_unstable():
    """A 10 cm step leaves +-5 cm about the best plane through the disc: rough by the
    simulator's truth (3 cm), and on the bump test's limit (5 cm, 3 cells), so the defaults
    reject it as rough or, where noise keeps the cells under it, unstable. With the roughness limits
    widened to let it through (bumps 10 cm, sigma_z 5 cm, no rough-area test), the gear model
    still rejects it: whatever the heading, feet stand on both levels and the vehicle rests
    tilted by ~atan(0.1 / 0.55) ~ 10 deg, over the 8 deg limit. A 25 cm step is plainly rough."""
    pts, lab = cloud(-3, 3, -3, 3, lambda x, y: np.where(x > 0, 0.10, 0.0), seed=4)
    name, ev = reason_at(pts, lab, (0.0, 0.0))
    assert name in ("rough", "unstable"), f"10 cm step failed for {name} (largest residual {ev.max_residual_m[0]:.3f})"
    cfg = SiteSearchConfig(max_sigma_z_m=0.05, bump_height_m=0.10, rough_area_radius_m=0.0)
    name, ev = reason_at(pts, lab, (0.0, 0.0), cfg=cfg)
    assert name == "unstable", f"10 cm step failed for {name} (sigma {ev.sigma_z_m[0]:.3f}, inliers {ev.inlier_ratio[0]:.2f})"
    assert ev.torque_nm[0] > cfg.torque_limit_nm
    for side in (-2.0, 2.0):
        assert reason_at(pts, lab, (side, 0.0))[0] == "passed", f"flat side at x={side} rejected"
    res = search_sites(pts, lab, config=cfg)
    assert res.rejected["unstable"] > 0, f"rejections {res.rejected}"
    # No site whose gear footprint (reach 0.51 m) straddles the step.
    assert all(abs(s.position_m[0]) > cfg.gear.reach_m - 0.13 for s in res.sites), "a site across the step"
    pts, lab = cloud(-3, 3, -3, 3, lambda x, y: np.where(x > 0, 0.25, 0.0), seed=4)
    name, ev = reason_at(pts, lab, (0.0, 0.0))
    assert name == "rough", f"25 cm step failed for {name} (sigma {ev.sigma_z_m[0]:.3f})"


def test_rock_15cm_fails_rough():
    def rock(x, y):
        return np.where(np.hypot(x - 0.2, y + 0.1) < 0.2, 0.15, 0.0)

    pts, lab = cloud(-3, 3, -3, 3, rock, seed=5)
    name, ev = reason_at(pts, lab, (0.0, 0.0))
    assert name == "rough", f"15 cm rock failed for {name} (sigma {ev.sigma_z_m[0]:.3f})"
    assert 0.11 < ev.max_residual_m[0] < 0.17, f"largest residual {ev.max_residual_m[0]:.3f} m over a 15 cm rock"
    flat, ev = reason_at(pts, lab, (2.0, 1.5))
    assert flat == "passed", "flat ground beside the rock rejected"
    assert ev.max_residual_m[0] < 0.06, f"largest residual {ev.max_residual_m[0]:.3f} m on flat ground"
    res = search_sites(pts, lab)
    assert res.rejected["rough"] > 0
    for s in res.sites:
        assert math.hypot(s.position_m[0] - 0.2, s.position_m[1] + 0.1) > 0.7 + 0.2, f"site on the rock {s.position_m}"


def rubble(rocks_xy, height=0.08, radius=0.2):
    """z_fn: flat ground with domes of `height` and `radius` at rocks_xy."""
    rocks_xy = np.asarray(rocks_xy, dtype=float).reshape(-1, 2)

    def z(x, y):
        out = np.zeros_like(x)
        for rx, ry in rocks_xy:
            d = np.hypot(x - rx, y - ry)
            out = np.maximum(out, height * np.sqrt(np.clip(1.0 - (d / radius) ** 2, 0.0, 1.0)))
        return out

    return z


def test_clearing_in_rubble_fails_rough_area_but_a_lone_rock_nearby_does_not():
    # 10 cm rocks on a 1.2 m lattice over a 10 x 10 m yard, except a clearing of 1.3 m round the
    # origin: the site's own disc (0.7 m) holds no rock, so the disc tests pass it, but most of
    # the discs round it are rough (rough_paved's rubble, where a chance smooth-looking disc
    # was chosen and was rough in truth). Without the rough-area test it passes.
    g = np.arange(-4.8, 4.81, 1.2)
    rocks = np.array([(x, y) for x in g for y in g if math.hypot(x, y) > 1.3])
    pts, lab = cloud(-5, 5, -5, 5, rubble(rocks, height=0.10, radius=0.25), seed=41)
    name, ev = reason_at(pts, lab, (0.0, 0.0))
    assert name == "rough_area", f"clearing in rubble failed for {name} (rough share {ev.rough_area_fraction[0]:.2f})"
    assert ev.rough_area_fraction[0] > 2 * SiteSearchConfig().rough_area_max_fraction
    assert ev.max_residual_m[0] < 0.05, f"the case needs a clear disc, residual {ev.max_residual_m[0]:.3f} m"
    off = SiteSearchConfig(rough_area_radius_m=0.0)
    assert reason_at(pts, lab, (0.0, 0.0), cfg=off)[0] == "passed"
    res = search_sites(pts, lab)
    assert res.best is None and res.rejected["rough_area"] > 0, f"a site in the rubble: {res.best} {res.rejected}"
    # one rock 2.6 m off on a smooth yard: the site is not in a rough area
    pts, lab = cloud(-5, 5, -5, 5, rubble([(2.6, 0.0)]), seed=42)
    name, ev = reason_at(pts, lab, (0.0, 0.0))
    assert name == "passed", f"site 2.6 m from one rock failed for {name} (rough share {ev.rough_area_fraction[0]:.2f})"
    assert 0.0 < ev.rough_area_fraction[0] <= SiteSearchConfig().rough_area_max_fraction
    assert reason_at(pts, lab, (2.6, 0.0))[0] == "rough", "the rock itself"


def test_rough_area_probes_do_not_depend_on_the_candidates_asked():
    # the re-test of one site (flight's target) sees the probes the full search saw
    g = np.arange(-4.8, 4.81, 1.2)
    rocks = np.array([(x, y) for x in g for y in g if x > 0.5])
    pts, lab = cloud(-5, 5, -5, 5, rubble(rocks), seed=43)
    xy = np.array([[x, y] for x in np.arange(-3.0, 0.01, 0.5) for y in np.arange(-2.0, 2.01, 0.5)])
    many = evaluate_candidates(pts, lab, PAVED, xy)
    for k in range(0, len(xy), 7):
        one = evaluate_candidates(pts, lab, PAVED, xy[k:k + 1])
        assert one.reason[0] == many.reason[k]
        if not np.isnan(many.rough_area_fraction[k]):
            assert one.rough_area_fraction[0] == pytest.approx(float(many.rough_area_fraction[k]))
    fr = many.rough_area_fraction
    assert np.nanmax(fr) > 0.15 and np.nanmin(fr) == 0.0, "the case needs sites on both sides of the rubble edge"



def mixed_yard(seed=44):
    """A 24 x 24 m paved yard: rubble in one corner, a 12 deg ramp, a box, grass round it."""
    g = np.arange(4.0, 11.0, 1.1)
    rocks = np.array([(x, y) for x in g for y in g])
    ramp = math.tan(math.radians(12))

    def z(x, y):
        return rubble(rocks)(x, y) + np.where(x < -6, ramp * (-6 - x), 0.0)

    return merge(cloud(-12, 12, -12, 12, z, seed=seed), box(-2, 0, -2, 0, 1.5, seed=seed + 1),
                 cloud(-14, 14, 12, 14, label=GRASS, seed=seed + 2))


def test_candidates_evaluated_in_chunks_measure_as_in_one(monkeypatch):
    pts, lab = mixed_yard()
    whole = evaluate_candidates(pts, lab, PAVED)  # ~2,300 candidates: more than one chunk of 2048
    assert whole.reason.size > sites_module._CHUNK
    monkeypatch.setattr(sites_module, "_CHUNK", 97)
    parts = evaluate_candidates(pts, lab, PAVED)
    counts = whole.counts()
    assert (whole.reason == PASSED).any() and all(counts[k] > 0 for k in ("rough", "slope", "obstacle", "rough_area")), counts
    # the RANSAC hypotheses are drawn per chunk, so the inlier ratios may differ by a hair
    # where a disc's plane is marginal; every deterministic measurement is the same
    np.testing.assert_array_equal(parts.reason, whole.reason)
    for name in ("n_points", "sigma_z_m", "max_residual_m", "rough_area_fraction", "edge_distance_m", "drop_m"):
        np.testing.assert_array_equal(getattr(parts, name), getattr(whole, name), err_msg=name)
    for name in ("alpha_rad", "torque_nm", "obstacle_height_m", "score"):
        np.testing.assert_allclose(getattr(parts, name), getattr(whole, name), rtol=1e-3, atol=1e-4,
                                   equal_nan=True, err_msg=name)


def test_search_memory_is_bounded_by_the_chunk_not_the_map(monkeypatch):
    # a 70 x 70 m map of level grass: ~19,600 candidates, all tested to the last step; the
    # discs of all of them at once were ~0.5 GB (session 14: a 300k-point, 80 m map peaked at
    # 698 MB in one chunk and 108 MB in chunks of 2048)
    rng = np.random.default_rng(45)
    n = 200_000
    xy = rng.uniform(-35, 35, (n, 2))
    pts = np.c_[xy, 0.3 * np.sin(xy[:, 0] / 9) + rng.normal(0, 0.008, n)]
    lab = np.full(n, GRASS, dtype=np.int64)

    def peak(chunk):
        monkeypatch.setattr(sites_module, "_CHUNK", chunk)
        tracemalloc.start()
        try:
            res = search_sites(pts, lab)
            return tracemalloc.get_traced_memory()[1], res
        finally:
            tracemalloc.stop()

    chunked, res = peak(2048)
    one, res1 = peak(10**9)
    assert res.best is not None and res.n_candidates > 15_000
    assert res.best.position_m == pytest.approx(res1.best.position_m, abs=1e-9)
    assert chunked < 0.35 * one, f"peak {chunked / 1e6:.0f} MB in chunks vs {one / 1e6:.0f} MB in one"

def test_water_without_or_with_few_points_fails_too_few():
    # A 2 m wide water channel through a paved area: no echoes at all ...
    left = cloud(-4, -1, -3, 3, seed=6)
    right = cloud(1, 4, -3, 3, seed=7)
    pts, lab = merge(left, right)
    name, _ = reason_at(pts, lab, (0.0, 0.0))
    assert name == "too_few_points", f"empty water channel failed for {name}"
    res = search_sites(pts, lab)
    assert res.rejected["too_few_points"] + res.rejected["near_edge"] > 0
    assert all(abs(s.position_m[0]) > 1 + 0.7 - 0.1 for s in res.sites), "a site over the water"
    # ... or a few echoes the segmentation mislabelled as paved. A disc half over them reaches
    # the density on its dense half: the sparse ground must end the region (near_edge). Before
    # session 14, 1-3 of the five sites lay within 0.6 m of the water's edge in 5 of these 6
    # seeds with the rough-area test off, and in 3 of 6 with it on; this test's one seed passed.
    for seed in range(8, 14):
        sparse = cloud(-1, 1, -3, 3, density=8.0, seed=seed)
        pts2, lab2 = merge(left, right, sparse)
        name, ev = reason_at(pts2, lab2, (0.0, 0.0))
        assert name == "too_few_points", f"sparse water failed for {name} (density {ev.density_per_m2[0]:.1f}/m^2)"
        for cfg in (None, SiteSearchConfig(rough_area_radius_m=0.0)):
            res2 = search_sites(pts2, lab2, config=cfg)
            assert len(res2.sites) >= 3, f"seed {seed}: the paved sides hold sites"
            over = [s.position_m[:2] for s in res2.sites if abs(s.position_m[0]) <= 1 + 0.7 - 0.1]
            assert not over, f"seed {seed}, {cfg}: sites over or beside sparse water at {over}"


def test_priority_falls_through_to_grass():
    k = math.tan(math.radians(15))
    paved = cloud(-4, 0, -3, 3, lambda x, y: k * y, label=PAVED, seed=9)
    grass = cloud(0, 4, -3, 3, label=GRASS, seed=10)
    pts, lab = merge(paved, grass)
    res = search_sites(pts, lab)
    assert res.class_index == GRASS, f"chose {res.class_index}, paved rejections {res.rejected_per_class.get(PAVED)}"
    assert res.classes_searched == [PAVED, GRASS]
    assert res.rejected_per_class[PAVED]["slope"] > 0
    assert all(s.position_m[0] > 0 for s in res.sites)
    # With a flat paved area, paved wins although grass is available.
    paved_flat = cloud(-4, 0, -3, 3, label=PAVED, seed=9)
    res2 = search_sites(*merge(paved_flat, grass))
    assert res2.class_index == PAVED and res2.classes_searched == [PAVED]


def test_obstacle_above_site_rejects_it():
    ground = cloud(-3, 3, -3, 3, seed=11)
    # An overhanging branch 1.5 m up, 0.5 m from the centre, that the camera did not label:
    # only the descent-cylinder test can see it (any class, any height).
    rng = np.random.default_rng(12)
    branch = np.c_[rng.uniform(0.4, 0.6, 30), rng.uniform(-0.1, 0.1, 30), rng.uniform(1.4, 1.6, 30)]
    pts = np.concatenate([ground[0], branch])
    lab = np.concatenate([ground[1], np.full(30, -1)])
    name, ev = reason_at(pts, lab, (0.0, 0.0))
    assert name == "obstacle", f"branch over the site failed for {name}"
    assert 1.3 < ev.obstacle_height_m[0] < 1.7, f"obstacle height {ev.obstacle_height_m[0]:.2f} m"
    assert ev.edge_distance_m[0] >= 0.7, "the unlabelled branch does not end the region"
    # labelled vegetation, its cell is not paved: the region's edge (a lookup, tested first)
    lab_v = np.concatenate([ground[1], np.full(30, VEGETATION)])
    name, ev = reason_at(pts, lab_v, (0.0, 0.0))
    assert name == "near_edge" and ev.edge_distance_m[0] < 0.7, f"labelled branch over the site failed for {name}"
    assert reason_at(*ground, (0.0, 0.0))[0] == "passed"
    assert reason_at(pts, lab, (-2.0, 0.0))[0] == "passed", "a site 2.5 m from the branch rejected"
    # A person standing on the pad (labelled paved by mistake) is an obstacle too.
    person = np.c_[rng.uniform(-0.2, 0.2, 200), rng.uniform(0.3, 0.6, 200), rng.uniform(0, 1.7, 200)]
    pts2 = np.concatenate([ground[0], person])
    lab2 = np.concatenate([ground[1], np.full(200, PAVED)])
    assert reason_at(pts2, lab2, (0.0, -0.2))[0] in ("obstacle", "rough"), "mislabelled person not rejected"


def test_near_edge_rejected():
    paved = cloud(-3, 0, -3, 3, label=PAVED, seed=13)
    grass = cloud(0, 3, -3, 3, label=GRASS, seed=14)
    pts, lab = merge(paved, grass)
    name, ev = reason_at(pts, lab, (-0.4, 0.0))
    assert name == "near_edge", f"site 0.4 m from the grass border failed for {name}"
    assert ev.edge_distance_m[0] < 0.7
    name, ev = reason_at(pts, lab, (-1.5, 0.0))
    assert name == "passed", f"site 1.5 m inside the paved area rejected: {name}"
    assert abs(ev.edge_distance_m[0] - 1.5) < 0.3, f"edge distance {ev.edge_distance_m[0]:.2f} m, want ~1.5"
    # Unobserved space (the end of the map) is an edge too.
    name, _ = reason_at(pts, lab, (-2.7, 0.0))
    assert name == "near_edge", f"site 0.3 m from unobserved space failed for {name}"
    # A non-landable object inside the region is an edge as well.
    rng = np.random.default_rng(15)
    crate = np.c_[rng.uniform(-1.7, -1.3, 100), rng.uniform(-0.2, 0.2, 100), rng.uniform(0, 0.2, 100)]
    pts3 = np.concatenate([pts, crate])
    lab3 = np.concatenate([lab, np.full(100, OBSTACLE)])
    assert reason_at(pts3, lab3, (-1.5, 0.6))[0] == "near_edge"
    # The other landable class ends the region only when configured so.
    cfg = SiteSearchConfig(other_landable_is_edge=False)
    assert reason_at(pts, lab, (-0.4, 0.0), cfg=cfg)[0] == "passed"


def test_unlabelled_points_do_not_cut_the_region_but_unobserved_ground_is_an_edge():
    # a camera-covered pad whose cells hold twice as many LiDAR-only (unlabelled) points as
    # labelled ones: unlabelled points are no evidence of another class (the split-host rig's
    # 14 m pad gave only near_edge rejections when they counted against the region)
    paved = cloud(-3, 3, -3, 3, label=PAVED, seed=21)
    lidar_only = cloud(-3, 3, -3, 3, label=-1, density=2 * DENSITY, seed=22)
    pts, lab = merge(paved, lidar_only)
    name, ev = reason_at(pts, lab, (0.0, 0.0))
    assert name == "passed", f"pad centre rejected for {name} (edge {ev.edge_distance_m[0]:.2f} m)"
    assert abs(ev.edge_distance_m[0] - 3.0) < 0.3, f"edge distance {ev.edge_distance_m[0]:.2f} m, want ~3 (the pad's)"
    # the same LiDAR-only ground beyond the camera's view (x > 3) is unobserved: an edge
    beyond = cloud(3, 6, -3, 3, label=-1, density=2 * DENSITY, seed=23)
    pts2, lab2 = merge((pts, lab), beyond)
    name, ev = reason_at(pts2, lab2, (2.6, 0.0))
    assert name == "near_edge", f"0.4 m from ground the camera never saw: {name}"
    # and a cell's share is of its labelled points: grass in the majority ends the pad there
    grass = cloud(1.5, 3, -3, 3, label=GRASS, density=2 * DENSITY, seed=24)
    pts3, lab3 = merge((pts, lab), grass)
    assert reason_at(pts3, lab3, (1.1, 0.0))[0] == "near_edge"


def test_gear_heading_along_ridge_in_search():
    ridge = lambda x, y: np.where(np.abs(y) < 0.05, 0.06, 0.0)  # noqa: E731
    pts, lab = cloud(-2, 2, -2, 2, ridge, noise=0.01, density=400, seed=16)
    name, ev = reason_at(pts, lab, (0.0, 0.0))
    assert name == "passed", f"6 cm ridge site rejected: {name}"
    assert round(math.degrees(ev.yaw_rad[0])) % 90 == 0, f"heading {math.degrees(ev.yaw_rad[0]):.0f} deg crosses the ridge"


def test_bad_inputs_give_no_site_with_reason():
    res = search_sites(np.zeros((0, 3)), np.zeros(0, dtype=int))
    assert res.best is None and res.no_site == NO_SITE_EMPTY
    nan = np.full((50, 3), np.nan)
    res = search_sites(nan, np.full(50, PAVED))
    assert res.no_site == NO_SITE_NO_FINITE and res.n_dropped_nonfinite == 50
    pts, lab = cloud(-3, 3, -3, 3, seed=17)
    res = search_sites(pts, np.full(lab.shape, -1))
    assert res.no_site == NO_SITE_UNLABELLED
    res = search_sites(pts, np.full(lab.shape, WATER))
    assert res.no_site == NO_SITE_NO_LANDABLE
    # NaN rows and junk labels mixed into a good map are dropped and counted; a site is found.
    bad = pts.copy()
    bad[::20, 1] = np.nan
    lab2 = lab.copy()
    lab2[1::20] = 99
    res = search_sites(bad, lab2)
    assert res.best is not None, f"good map with some NaN rows: {res.no_site} {res.rejected}"
    assert res.n_dropped_nonfinite == len(bad[::20]) and res.n_bad_labels == len(lab2[1::20])
    # Label probabilities instead of labels.
    prob = np.zeros((len(lab), 11))
    prob[:, PAVED] = 0.9
    prob[:, GRASS] = 0.1
    res = search_sites(pts, prob)
    assert res.class_index == PAVED
    # Low confidence makes points unlabelled.
    res = search_sites(pts, lab, confidences=np.full(len(lab), 0.2), config=SiteSearchConfig(min_label_confidence=0.5))
    assert res.no_site == NO_SITE_UNLABELLED
    with pytest.raises(ValueError):
        search_sites(pts, lab[:-1])


def test_config_from_dict_rejects_unknown_keys():
    cfg = SiteSearchConfig.from_dict({"footprint_radius_m": 0.6, "gear": {"kind": "skids"}})
    assert cfg.candidate_radius_m == pytest.approx(0.8) and cfg.gear.kind == "skids"
    with pytest.raises(ValueError, match="footprint_radius"):
        SiteSearchConfig.from_dict({"footprint_radius": 0.6})
    with pytest.raises(ValueError, match="max_slope_deg"):
        SiteSearchConfig(max_slope_deg=0)
    with pytest.raises(ValueError, match="min_drop_sectors"):
        SiteSearchConfig(min_drop_sectors=9)
    with pytest.raises(ValueError, match="drop_radius_m"):
        SiteSearchConfig(drop_radius_m=-1.0)
    assert SiteSearchConfig.from_dict({"drop_height_m": math.inf}).drop_height_m == math.inf


def test_target_is_retested_whatever_its_rank_or_class():
    # A grass site chosen earlier stays reported once a paved area (higher priority) and
    # better-ranked sites appear: the landing is checked on the site it is flying to.
    grass = cloud(0, 4, -3, 3, label=GRASS, seed=10)
    paved = cloud(-6, -1, -3, 3, label=PAVED, seed=9)
    pts, lab = merge(paved, grass)
    cfg = SiteSearchConfig(top_k=1)
    target = np.array([2.0, 0.3, 0.0])
    res = search_sites(pts, lab, config=cfg, target=(target, GRASS))
    assert res.class_index == PAVED and all(s.class_name == "paved" for s in res.sites)
    assert res.target is not None, f"grass target not re-tested: {res.target_reason}"
    assert res.target_reason is None and res.target.class_name == "grass"
    np.testing.assert_allclose(res.target.position_m[:2], target[:2], atol=1e-9)  # itself passes: unchanged
    assert abs(res.target.position_m[2]) < 0.02 and res.target.score > 0


def test_target_moves_to_nearest_passing_candidate_or_fails_with_its_reason():
    pts, lab = cloud(-3, 3, -3, 3, seed=1)
    # 0.3 m inside the pad edge fails near_edge; the nearest passing centre lies inward, within 1 m
    res = search_sites(pts, lab, target=((2.7, 0.0), PAVED), target_radius_m=1.0)
    assert res.target is not None
    x, y, _ = res.target.position_m
    assert 1.5 <= x <= 2.3 + 1e-9 and abs(y) <= 1.0, f"moved to {x:.2f},{y:.2f}"
    assert res.target_reason == "near_edge", "the target's own failed test is reported"
    # a 15 deg ramp under the target: no passing candidate nearby, and the reason is its own test
    k = math.tan(math.radians(15))
    ramp = cloud(-3, 3, -3, 3, lambda x, y: k * x, seed=2)
    res = search_sites(*ramp, target=((0.0, 0.0), PAVED), target_radius_m=1.0)
    assert res.target is None and res.target_reason == "slope"
    # the target's class has no points at all
    res = search_sites(pts, lab, target=((0.0, 0.0), GRASS))
    assert res.target is None and res.target_reason == "too_few_points"
    with pytest.raises(ValueError, match="target"):
        search_sites(pts, lab, target=((np.nan, 0.0), PAVED))


def test_target_retest_has_hysteresis_on_noise_limits_only():
    # A 5.8 cm mound under a low-noise map leaves ~5.3 cm residuals on its cells: over the
    # 5 cm bump limit for a new site, inside it for a chosen one (relax 1.25 -> 6.25 cm); a
    # real 15 cm rock under the target still fails.
    def mound(x, y):
        return np.where(np.hypot(x, y) < 0.2, 0.058, 0.0)

    marginal = cloud(-3, 3, -3, 3, mound, noise=0.005, seed=21)
    name, ev = reason_at(*marginal, (0.0, 0.0))
    assert name == "rough", f"the case needs a marginal rough site, got {name} residual {ev.max_residual_m[0]:.3f}"
    assert ev.max_residual_m[0] < 0.0625, f"residual {ev.max_residual_m[0]:.3f} m is not marginal"
    strict = search_sites(*marginal, target=((0.0, 0.0), PAVED), target_radius_m=0.0)
    relaxed = search_sites(*marginal, target=((0.0, 0.0), PAVED), target_radius_m=0.0, target_relax=1.25)
    assert strict.target is None and strict.target_reason == "rough"
    assert relaxed.target is not None and relaxed.target_reason is None, relaxed.target_reason

    def rock(x, y):
        return np.where(np.hypot(x, y) < 0.25, 0.15, 0.0)

    rocky = cloud(-3, 3, -3, 3, rock, seed=5)
    res = search_sites(*rocky, target=((0.0, 0.0), PAVED), target_radius_m=0.0, target_relax=1.25)
    assert res.target is None and res.target_reason == "rough"
    with pytest.raises(ValueError, match="target_relax"):
        search_sites(*rocky, target=((0.0, 0.0), PAVED), target_relax=0.5)


def test_target_retest_may_use_the_edge_margin_but_not_the_footprint():
    pts, lab = cloud(-3, 3, -3, 3, seed=1)
    cfg = SiteSearchConfig()  # candidate radius 0.7 = footprint 0.5 + margin 0.2; edge limit 0.7
    at = (2.6, 0.0)  # edge distance 0.5 m (0.2 m cells): a new site fails near_edge, a chosen one passes
    assert reason_at(pts, lab, at, cfg=cfg)[0] == "near_edge"
    res = search_sites(pts, lab, config=cfg, target=(at, PAVED), target_radius_m=0.0, target_relax=1.25)
    assert res.target is not None, res.target_reason
    at = (2.85, 0.0)  # edge distance under the 0.5 m footprint itself: fails even when chosen
    res = search_sites(pts, lab, config=cfg, target=(at, PAVED), target_radius_m=0.0, target_relax=1.25)
    assert res.target is None and res.target_reason == "near_edge"


def test_target_retest_keeps_a_region_that_close_views_relabel_as_another_landable_class():
    # A chosen paved site 0.35 m from where close views call the ground sand (landable): a new
    # site there fails near_edge; the chosen one passes its re-test. Water there still fails it.
    from shared_schema.classes import SAND

    paved = cloud(-3, 0, -3, 3, label=PAVED, seed=31)
    for other, want in ((SAND, None), (WATER, "near_edge")):
        pts, lab = merge(paved, cloud(0, 3, -3, 3, label=other, seed=32))
        assert reason_at(pts, lab, (-0.35, 0.0))[0] == "near_edge"
        res = search_sites(pts, lab, target=((-0.35, 0.0), PAVED), target_radius_m=0.0, target_relax=1.25)
        got = res.target_reason if res.target is None else None
        assert got == want, f"next to {other}: re-test gave {got}, want {want}"


def box(x0, x1, y0, y1, height, top=PAVED, wall=None, density=DENSITY, seed=0):
    """A closed box standing on z = 0: its roof (label `top`) and, when `wall` is a label, its
    four walls (as the LiDAR sees them from the side)."""
    roof = cloud(x0, x1, y0, y1, lambda x, y: np.full_like(x, height), label=top, density=density, seed=seed)
    if wall is None:
        return roof
    rng = np.random.default_rng(seed + 1)
    parts = [roof]
    for (ax, ay), (bx, by) in (((x0, y0), (x1, y0)), ((x1, y0), (x1, y1)), ((x1, y1), (x0, y1)), ((x0, y1), (x0, y0))):
        n = int(math.hypot(bx - ax, by - ay) * height * density / 2)
        t = rng.uniform(0, 1, n)
        pts = np.c_[ax + t * (bx - ax), ay + t * (by - ay), rng.uniform(0, height, n)]
        parts.append((pts, np.full(n, wall, dtype=np.int64)))
    return merge(*parts)


def ground_around(x0, x1, y0, y1, holes, label=GRASS, density=60.0, seed=0, z_fn=None):
    """Ground over a rectangle, without the points under the boxes `holes` [(x0, x1, y0, y1)]."""
    pts, lab = cloud(x0, x1, y0, y1, z_fn, label=label, density=density, seed=seed)
    keep = np.ones(len(pts), dtype=bool)
    for hx0, hx1, hy0, hy1 in holes:
        keep &= ~((pts[:, 0] > hx0) & (pts[:, 0] < hx1) & (pts[:, 1] > hy0) & (pts[:, 1] < hy1))
    return pts[keep], lab[keep]


def test_flat_roof_labelled_paved_is_elevated_and_grass_beside_it_wins():
    # A 10 x 10 m building 4 m tall whose flat roof the camera calls paved, on grass: flat and
    # level to every other test, and paved outranks grass. Without the walls (the LiDAR saw
    # only the roof and the ground) and with them (labelled building).
    for walls in (None, BUILDING):
        pts, lab = merge(ground_around(-15, 15, -15, 15, [(-5, 5, -5, 5)], seed=31),
                         box(-5, 5, -5, 5, 4.0, wall=walls, seed=32))
        name, ev = reason_at(pts, lab, (0.0, 0.0))
        assert name == "elevated", f"roof centre (walls {walls}) failed for {name}"
        assert 3.8 < ev.drop_m[0] < 4.2, f"roof stands {ev.drop_m[0]:.2f} m above the ground, want 4"
        assert ev.drop_sectors[0] == 8, f"ground below in {ev.drop_sectors[0]} of 8 sectors round the roof"
        off = SiteSearchConfig(drop_height_m=math.inf)
        assert reason_at(pts, lab, (0.0, 0.0), cfg=off)[0] == "passed", "without the test the roof passes"
        res = search_sites(pts, lab)
        assert res.rejected["elevated"] > 0
        assert res.best is not None and res.class_index == GRASS, f"best {res.best} of class {res.class_index}"
        for s in res.sites:
            x, y, z = s.position_m
            assert max(abs(x), abs(y)) > 5.0 and abs(z) < 0.1, f"site {s.position_m} on the roof"


def test_car_roof_is_elevated_but_the_ground_beside_the_car_is_not():
    # a car (4.5 x 1.8 x 1.5 m) whose roof is labelled paved, on a paved yard
    pts, lab = merge(ground_around(-10, 10, -10, 10, [(-2.25, 2.25, -0.9, 0.9)], label=PAVED, seed=33),
                     box(-2.25, 2.25, -0.9, 0.9, 1.5, seed=34))
    cfg = SiteSearchConfig(footprint_radius_m=0.4, margin_m=0.1)  # a small vehicle fits the roof
    name, ev = reason_at(pts, lab, (0.0, 0.0), cfg=cfg)
    assert name == "elevated", f"car roof failed for {name}"
    assert 1.3 < ev.drop_m[0] < 1.7
    assert ev.drop_sectors[0] == 8
    # the yard 3 m from the car: the car is above it, nothing below
    name, ev = reason_at(pts, lab, (0.0, 3.0), cfg=cfg)
    assert name == "passed", f"yard beside the car rejected: {name}"
    assert not ev.drop_m[0] > 0.3, f"{ev.drop_m[0]:.2f} m of drop seen from the yard"


def test_smooth_hill_top_is_ground_but_a_terrace_over_a_drop_is_not():
    # a flat-topped mound 3 m high, its flanks 20 deg: one surface, so its top is no roof
    k = math.tan(math.radians(20))
    mound = lambda x, y: np.clip(3.0 - k * (np.hypot(x, y) - 3.0), 0.0, 3.0)  # noqa: E731
    pts, lab = cloud(-15, 15, -15, 15, mound, label=PAVED, density=60.0, seed=35)
    name, ev = reason_at(pts, lab, (0.0, 0.0))
    assert name == "passed", f"hill top rejected: {name}"
    assert np.isnan(ev.drop_m[0]), "the hill is one surface: no other surface below it"
    # a paved terrace whose ground beyond x = 5 lies 2 m lower, behind a long retaining wall:
    # the drop fills at most 4 of the 8 sectors round a site 5 m from it, a roof's all 8
    terrace = lambda x, y: np.where(x > 5, -2.0, 0.0)  # noqa: E731
    pts, lab = cloud(-15, 15, -10, 10, terrace, label=PAVED, density=60.0, seed=36)
    name, ev = reason_at(pts, lab, (0.0, 0.0))
    assert name == "passed", f"terrace 5 m from its wall rejected: {name}"
    assert 1 <= ev.drop_sectors[0] <= 4 and 1.9 < ev.drop_m[0] < 2.2, (ev.drop_sectors[0], ev.drop_m[0])
    one_side = SiteSearchConfig(min_drop_sectors=1)
    assert reason_at(pts, lab, (0.0, 0.0), cfg=one_side)[0] == "elevated", "the drop is within reach"
    # a 0.5 m step (a loading dock) is under drop_height_m: not elevated
    dock = lambda x, y: np.where(x > 5, -0.5, 0.0)  # noqa: E731
    pts, lab = cloud(-15, 15, -10, 10, dock, label=PAVED, density=60.0, seed=37)
    assert reason_at(pts, lab, (2.0, 0.0))[0] == "passed"
