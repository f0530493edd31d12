"""The per-sweep watch over the site being landed on: new things on it are intrusions, what stood
there when the watch began is not."""

from __future__ import annotations

import numpy as np
import pytest

from services.mapping.hazards import HazardConfig, SiteWatch
from shared_schema.classes import GRASS, PAVED, PERSON

SITE = np.array([10.0, -4.0, 0.3])


def ground(rng, radius=3.0, n=4000, z=SITE[2], noise=0.03):
    r = radius * np.sqrt(rng.random(n))
    a = rng.uniform(0, 2 * np.pi, n)
    return np.stack([SITE[0] + r * np.cos(a), SITE[1] + r * np.sin(a), z + rng.normal(0, noise, n)], axis=1)


def column(rng, xy, height=1.75, half=0.2, n=60, base=SITE[2]):
    """Returns off an upright box (a person, a bush) standing at xy, from its base to height."""
    return np.stack([xy[0] + rng.uniform(-half, half, n), xy[1] + rng.uniform(-half, half, n),
                     base + rng.uniform(0.0, height, n)], axis=1)


VEHICLE = SITE + np.array([0.0, 0.0, 4.0])


def test_a_person_walking_onto_the_site_is_an_intrusion_and_a_bush_already_there_is_not():
    rng = np.random.default_rng(0)
    bush = column(rng, SITE[:2] + [1.5, 0.0], height=1.0)
    watch = SiteWatch(SITE, np.concatenate([ground(rng), bush]))
    # the next sweep: ground, the bush again (moved by LiDAR noise), nothing else
    sweep = np.concatenate([ground(rng, n=2000), column(rng, SITE[:2] + [1.5, 0.02], height=1.0, n=40)])
    assert watch.check(sweep, None, VEHICLE) is None, "the bush beside the site was there when it was chosen"
    # a person 1.2 m from the centre, on the other side
    person = column(rng, SITE[:2] + [-1.2, 0.3], n=50)
    labels = np.concatenate([np.full(len(sweep), PAVED), np.full(len(person), PERSON)])
    hit = watch.check(np.concatenate([sweep, person]), labels, VEHICLE)
    assert hit is not None and hit.kind == "person"
    assert 28 <= hit.n_points <= 44, hit.n_points  # the returns above 0.5 m of the 1.75 m person (~36 of 50)
    assert np.hypot(*(hit.position_m[:2] - (SITE[:2] + [-1.2, 0.3]))) < 0.1
    assert hit.position_m[2] == pytest.approx(SITE[2])
    assert 0.9 < hit.distance_m < 1.3 and 0.1 < hit.radius_m < 0.35
    # unlabelled (the camera did not see it, or the model does not know people): an obstacle
    assert watch.check(np.concatenate([sweep, person]), None, VEHICLE).kind == "obstacle"


@pytest.mark.parametrize("case", ["grass", "outside", "few", "own_gear", "nan"])
def test_what_is_not_an_intrusion(case):
    rng = np.random.default_rng(1)
    watch = SiteWatch(SITE, ground(rng))
    sweep = ground(rng, n=2000)
    if case == "grass":  # tall grass and the LIO's z wander: under min_height_m
        extra = column(rng, SITE[:2] + [0.5, 0.5], height=0.45)
    elif case == "outside":  # a person 2.5 m away: outside the watched disc
        extra = column(rng, SITE[:2] + [2.5, 0.0])
    elif case == "few":  # four stray returns
        extra = column(rng, SITE[:2] + [0.5, 0.0], n=4, base=SITE[2] + 0.8, height=0.5)
    elif case == "own_gear":  # returns off the vehicle's own legs, 0.3 m below it, low over the site
        veh = SITE + np.array([0.0, 0.0, 1.0])
        extra = veh + rng.normal(0, 0.1, (30, 3)) - [0, 0, 0.3]
        assert watch.check(np.concatenate([sweep, extra]), None, veh) is None
        return
    else:  # non-finite rows are ignored, whatever else is in the sweep
        extra = np.full((50, 3), np.nan)
    assert watch.check(np.concatenate([sweep, extra]), None, VEHICLE) is None, case


def box(rng, lo, hi, n=400, base=SITE[2], height=1.5):
    """Returns off the top and sides of a parked car: an x-y box from lo to hi, `height` tall."""
    p = np.stack([rng.uniform(lo[0], hi[0], n), rng.uniform(lo[1], hi[1], n), base + rng.uniform(0, height, n)], 1)
    p[: n // 2, 2] = base + height  # half on its roof
    return p


@pytest.mark.parametrize("shift_m", [0.0, 0.3, 0.45])
def test_a_parked_car_just_outside_the_disc_is_static_when_a_sweep_brings_it_in(shift_m):
    """Evaluation, default 120: a car 2.2 m from the site (outside the 2 m disc in the map) came in
    at 1.9 m in one sweep registered ~0.3 m off during the FINAL transit at 30 m, and the landing
    was aborted. What stood just outside the disc is static too, within the slack of a sweep's pose
    error; a person walking in beside that car is still new."""
    rng = np.random.default_rng(4)
    lo, hi = SITE[:2] + [2.2, -1.0], SITE[:2] + [4.0, 1.0]
    watch = SiteWatch(SITE, np.concatenate([ground(rng, radius=4.5, n=8000), box(rng, lo, hi)]))
    moved = np.array([shift_m, 0.0])  # the sweep's registration error, towards the site
    sweep = np.concatenate([ground(rng, n=2000), box(rng, lo - moved, hi - moved, n=300)])
    assert watch.check(sweep, None, VEHICLE) is None, f"the parked car, {shift_m} m off, taken for an intrusion"
    person = column(rng, SITE[:2] + [1.2, 0.0], n=50)  # 1 m in front of the car
    hit = watch.check(np.concatenate([sweep, person]), None, VEHICLE)
    assert hit is not None and 1.0 < hit.distance_m < 1.3 and hit.n_points >= 25, hit


def test_without_the_static_margin_the_shifted_car_is_an_intrusion():
    """The control: the record of the disc alone with one cell of slack (the old watch) takes the
    car for an intrusion, so the test above shows the margin at work."""
    rng = np.random.default_rng(4)
    lo, hi = SITE[:2] + [2.2, -1.0], SITE[:2] + [4.0, 1.0]
    watch = SiteWatch(SITE, np.concatenate([ground(rng, radius=4.5, n=8000), box(rng, lo, hi)]),
                      HazardConfig(static_margin_m=0.0, static_slack_m=0.25))
    sweep = np.concatenate([ground(rng, n=2000), box(rng, lo - [0.3, 0], hi - [0.3, 0], n=300)])
    hit = watch.check(sweep, None, VEHICLE)
    assert hit is not None and 1.85 < hit.distance_m < 2.0, hit


def test_bad_config_and_site_are_refused():
    with pytest.raises(ValueError):
        HazardConfig(min_points=0)
    with pytest.raises(ValueError):
        HazardConfig(radius_m=0)
    with pytest.raises(ValueError):
        HazardConfig(static_slack_m=-0.1)
    with pytest.raises(ValueError):
        SiteWatch(np.array([np.nan, 0, 0]), np.zeros((0, 3)))


def test_the_watch_needs_no_map_and_then_everything_tall_is_new():
    rng = np.random.default_rng(2)
    watch = SiteWatch(SITE, np.zeros((0, 3)))
    hit = watch.check(np.concatenate([ground(rng), column(rng, SITE[:2])]), np.full(4060, GRASS), VEHICLE)
    assert hit is not None and hit.kind == "obstacle" and hit.distance_m < 0.3


def test_the_watch_follows_the_site_as_the_retest_moves_it():
    # The re-test moves the target 1.4 m east as the map fills. The watched disc follows it: a
    # person 1.7 m east of the new centre (3.1 m from where the watch began, outside its first
    # disc) is an intrusion at once; a bush 3.2 m from the first centre (beyond the static
    # record's 3 m without follow_m; 1.9 m from the new one) was in the map when the watch
    # began and is not. (Session 14: the disc stayed
    # where the watch began and a walker was reported ~1 s late, 1 m inside the moved site.)
    rng = np.random.default_rng(4)
    cfg = HazardConfig(follow_m=1.5)
    bush_xy = SITE[:2] + [3.2, 0.5]
    watch = SiteWatch(SITE, np.concatenate([ground(rng, radius=5.0, n=9000), column(rng, bush_xy, height=1.0)]), cfg)
    moved = SITE + np.array([1.4, 0.0, 0.02])
    sweep = np.concatenate([ground(rng, radius=5.0, n=5000), column(rng, bush_xy + [0.03, 0.0], height=1.0, n=40)])
    person = column(rng, moved[:2] + [1.7, -0.4], n=50)
    assert watch.check(np.concatenate([sweep, person]), None, VEHICLE) is None, "the first disc does not reach it"
    assert watch.move(moved)
    assert watch.check(sweep, None, VEHICLE) is None, "the bush was there when the watch began"
    hit = watch.check(np.concatenate([sweep, person]), None, VEHICLE)
    assert hit is not None and 1.3 < hit.distance_m < 1.8, hit
    assert hit.position_m[2] == pytest.approx(moved[2])
    # farther than follow_m from where it began, or not finite: a new watch is needed
    assert not watch.move(SITE + np.array([1.6, 0.0, 0.0]))  # and the watch stays where it was
    assert not watch.move(np.array([np.nan, 0.0, 0.0]))
    assert np.allclose(watch.site, moved)
    with pytest.raises(ValueError):
        HazardConfig(follow_m=-1.0)
