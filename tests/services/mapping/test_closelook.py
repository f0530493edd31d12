"""services/mapping/closelook.py: the chosen site judged from the descent's own sweeps."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ground_synth import ring_sweep  # noqa: E402

from services.mapping.closelook import CloseLook, CloseLookConfig, judge, level_sweep  # noqa: E402
from services.mapping.service import MappingConfig  # noqa: E402

SITE = np.array([3.0, -2.0, 0.4])
CFG = CloseLookConfig()  # the defaults the mapping service ships
DESCENT_M = np.arange(4.4, 1.55, -0.1)  # a sweep per 0.1 m: half the sweeps of 0.5 m/s at 10 Hz


def _descend(look: CloseLook, rng, heights=DESCENT_M, **kw):
    """Feed one sweep per height; returns [(height, state)] after each."""
    out = []
    for h in heights:
        kw2 = dict(kw)
        kw2.setdefault("pose_dz_m", float(rng.uniform(-0.06, 0.06)))
        kw2.setdefault("pose_tilt_deg", float(rng.uniform(-0.5, 0.5)))
        kw2.setdefault("offset_xy", tuple(rng.normal(0, 0.1, 2)))
        pts, sensor = ring_sweep(SITE, float(h), rng, **kw2)
        out.append((float(h), look.add_sweep(pts, sensor, SITE).state))
    return out


def test_flat_ground_under_sweep_pose_errors_is_smooth():
    """Each sweep is levelled on its own: +-6 cm of height and +-0.5 deg of tilt between sweeps
    (more than a 4.5 cm bump) must not add up to roughness."""
    rng = np.random.default_rng(1)
    look = CloseLook(CFG)
    states = _descend(look, rng)
    v = look.verdict_for(SITE)
    assert v.state == "smooth" and v.bump_cells == 0, v
    assert v.max_residual_m < 0.03 and v.coverage >= 0.5, v
    assert dict(states)[4.4] in ("smooth", "unseen") and states[3][1] == "smooth", states
    # the look's record over the whole descent, and its end once the vehicle is below the band
    assert look.judged == len(DESCENT_M) and look.peak_cells < CFG.bump_min_cells, (look.peak_cells, look.peak_residual_m)
    assert not look.finished
    _descend(look, rng, heights=[1.3])
    assert look.finished and look.judged == len(DESCENT_M)


@pytest.mark.parametrize("rock_h", [0.06, 0.12, -0.07])
def test_a_rock_or_a_hole_under_the_footprint_is_rough_early(rock_h):
    """The simulator's rocks: 5-15 cm high, 0.15-0.4 m wide; holes -0.6x. The world allows 3 cm.
    Seen before the vehicle is down to 3.5 m, so flight can abort with height to spare."""
    rng = np.random.default_rng(2)
    look = CloseLook(CFG)
    rock = (SITE[0] + 0.5, SITE[1] - 0.3, rock_h, 0.2)
    states = _descend(look, rng, rock=rock)
    first = next((h for h, s in states if s == "rough"), None)
    assert first is not None and first >= 3.5, states
    v = look.verdict_for(SITE)
    assert v.state == "rough" and v.bump_cells >= 2 and v.max_residual_m > 0.045, v
    assert "rough" in v.describe()


def test_a_rock_outside_the_disc_or_a_ramp_is_not_rough():
    rng = np.random.default_rng(3)
    far = CloseLook(CFG)
    _descend(far, rng, rock=(SITE[0] + 1.7, SITE[1], 0.12, 0.2))  # the disc is 1.2 m
    assert far.verdict_for(SITE).state == "smooth", far.verdict_for(SITE)
    ramp = CloseLook(CFG)
    _descend(ramp, rng, slope_deg=8.0)  # the search's slope limit
    v = ramp.verdict_for(SITE)
    assert v.state == "smooth" and v.max_residual_m < 0.03, v


def test_judge_counts_cells_alike_for_a_disc_and_for_points_spread_far():
    # level_sweep's discs are counted over their bounding box; residuals spread over kilometres
    # (not from level_sweep) take the sorting path: the cells' verdict must not depend on which
    rng = np.random.default_rng(3)
    xy = rng.uniform(-1.1, 1.1, (30000, 2))  # ~60 returns per 0.1 m cell
    r = rng.normal(0.0, 0.01, len(xy))
    r[(xy[:, 0] >= 0.3) & (xy[:, 0] < 0.5) & (xy[:, 1] >= 0.0) & (xy[:, 1] < 0.2)] += 0.08  # a rock on 4 cells
    disc = [np.column_stack([xy, r])]
    v = judge(disc, CFG)
    assert v.state == "rough" and v.bump_cells == 4 and v.max_residual_m > 0.07, v
    far = [np.vstack([disc[0], [[5000.0, -5000.0, 0.0]] * CFG.min_cell_points])]  # one far, flat cell
    w = judge(far, CFG)
    assert (w.state, w.bump_cells, w.max_residual_m) == (v.state, v.bump_cells, v.max_residual_m), (v, w)


def test_only_the_height_band_is_judged():
    """Above max_height_m the rings are too far apart; below min_height_m the legs crowd the view."""
    rng = np.random.default_rng(4)
    look = CloseLook(CFG)
    rock = (SITE[0] + 0.3, SITE[1], 0.12, 0.3)
    _descend(look, rng, heights=[8.0, 6.0, 5.0, 1.2, 0.8], rock=rock)
    v = look.verdict_for(SITE)
    assert v.state == "unseen" and v.sweeps == 0, v


def test_rough_holds_for_its_site_and_a_new_site_starts_over():
    rng = np.random.default_rng(5)
    look = CloseLook(CFG)
    _descend(look, rng, heights=[4.0, 3.9, 3.8], rock=(SITE[0], SITE[1] + 0.4, 0.1, 0.25))
    assert look.verdict_for(SITE).state == "rough"
    _descend(look, rng, heights=np.arange(3.7, 1.55, -0.1))  # the rock no longer in view: still rough
    assert look.verdict_for(SITE).state == "rough"
    assert look.verdict_for(SITE + [0.4, 0, 0]).state == "rough"  # a refinement of the same site
    assert look.verdict_for(SITE + [1.0, 0, 0]) is None  # another site: no verdict on it
    other = SITE + [1.0, 0.0, 0.0]
    pts, sensor = ring_sweep(other, 3.0, rng)
    v = look.add_sweep(pts, sensor, other)
    assert v.state in ("unseen", "smooth") and v.sweeps == 1, v
    assert look.judged == 1 and look.peak_cells <= 1, "the new site's record started over"
    look.reset()
    assert look.verdict_for(other) is None


def test_bad_sweeps_are_not_judged_and_do_not_raise():
    rng = np.random.default_rng(6)
    look = CloseLook(CFG)
    sensor = SITE + [0, 0, 3.0]
    assert look.add_sweep(np.zeros((0, 3)), sensor, SITE).state == "unseen"
    assert look.add_sweep(np.full((500, 3), np.nan), sensor, SITE).state == "unseen"
    assert look.add_sweep(SITE[None, :] + rng.normal(0, 0.01, (10, 3)), sensor, SITE).sweeps == 0
    pts, sensor = ring_sweep(SITE, 3.0, rng)
    pts[::7] = np.nan
    v = look.add_sweep(pts, sensor, SITE)
    assert v.sweeps == 1 and v.state != "rough", v
    assert look.add_sweep(pts, sensor, np.array([np.nan, 0, 0])) == v  # no site: nothing changes
    assert level_sweep(pts, SITE + [20.0, 0, 0], CFG) is None  # no returns on the disc
    assert judge([], CFG).state == "unseen"


def test_config_is_checked_at_load():
    with pytest.raises(ValueError, match="min_height_m"):
        CloseLookConfig(min_height_m=5.0, max_height_m=4.0)
    with pytest.raises(ValueError, match="cell_m"):
        CloseLookConfig(cell_m=0.0)
    with pytest.raises(ValidationError, match="min_height_m"):
        MappingConfig(close_look={"min_height_m": 5.0, "max_height_m": 4.0})
    c = MappingConfig().close_look
    assert c.core(1.2).radius_m == 1.2 and c.core(1.2).min_cell_points == 16
    assert MappingConfig(close_look={"radius_m": 0.9}).close_look.core(1.2).radius_m == 0.9


def test_the_simulators_rubble_is_rough_and_its_pad_smooth():
    """The simulator's LiDAR (its Bpearl, range noise, mount) over rough_paved's rubble and its pad,
    with LIO-sized pose errors per sweep (the close look's bench descent)."""
    from tools.bench.bench_closelook import descend
    from tools.sim.scenario import load_scenario
    from tools.sim.world import Reason, SimWorld

    scn = load_scenario("rough_paved")
    world = SimWorld(scn)
    rng = np.random.default_rng(7)
    spots = {"rubble": (15.0, 0.0), "pad": (10.0, -20.0)}
    c = world.evaluate_sites(np.array([v[0] for v in spots.values()]), np.array([v[1] for v in spots.values()]))
    assert Reason(int(c.reason[0])) == Reason.ROUGH and c.safe[1]
    verdicts = {name: descend(world, scn, np.array(xy), CFG, rng, step_m=0.2)[0] for name, xy in spots.items()}
    assert verdicts["rubble"].state == "rough", verdicts
    assert verdicts["pad"].state == "smooth" and verdicts["pad"].max_residual_m < 0.035, verdicts
    assert math.isfinite(verdicts["pad"].coverage) and verdicts["pad"].coverage >= 0.5
