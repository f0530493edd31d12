"""The transit corridor's top: what stands along the way from the vehicle to a site (transit.py)."""

from __future__ import annotations

import numpy as np
import pytest

from services.mapping.transit import CorridorConfig, corridor_tops


def _ground(x0=-10.0, x1=30.0, y0=-10.0, y1=10.0, step=0.25, z=0.0) -> np.ndarray:
    x, y = np.meshgrid(np.arange(x0, x1, step), np.arange(y0, y1, step), indexing="ij")
    return np.column_stack([x.ravel(), y.ravel(), np.full(x.size, z)])


def _box(cx, cy, half, height, step=0.25) -> np.ndarray:
    """A column of points `half` m either side of (cx, cy) up to `height` m: a tree, a car."""
    x, y, z = np.meshgrid(np.arange(cx - half, cx + half + 1e-9, step), np.arange(cy - half, cy + half + 1e-9, step),
                          np.arange(0.0, height + 1e-9, step), indexing="ij")
    return np.column_stack([x.ravel(), y.ravel(), z.ravel()])


START = np.array([0.0, 0.0, 8.0])


@pytest.mark.parametrize("where, expect_top", [
    ((10.0, 2.0), 6.0),  # beside the path, 2 m off it (within the 3 m half-width)
    ((22.0, 0.0), 6.0),  # 2 m beyond the site, in the disc around the far end
    ((10.0, 6.0), 0.0),  # 6 m off the path: not on the way
    ((-5.0, 0.0), 0.0),  # 5 m behind the vehicle
])
def test_the_top_is_the_highest_mapped_point_within_the_corridor(where, expect_top):
    pts = np.vstack([_ground(), _box(*where, half=0.5, height=6.0)])
    (c,) = corridor_tops(pts, START, np.array([[20.0, 0.0, 0.0]]))
    assert c.coverage == pytest.approx(1.0)
    assert c.top_m == pytest.approx(expect_top, abs=1e-9)


def test_a_corridor_with_a_hole_in_the_map_has_no_top():
    pts = _ground()
    hole = (np.abs(pts[:, 0] - 10.0) < 3.0) & (np.abs(pts[:, 1]) < 4.0)  # never seen (behind a wall)
    cfg = CorridorConfig()
    (c,) = corridor_tops(pts[~hole], START, np.array([[20.0, 0.0, 0.0]]), cfg)
    assert c.top_m is None and 0.5 < c.coverage < cfg.min_coverage
    # the same hole beside a site in the other direction does not matter
    (c2,) = corridor_tops(pts[~hole], START, np.array([[0.0, -5.0, 0.0]]), cfg)
    assert c2.top_m == pytest.approx(0.0) and c2.coverage == pytest.approx(1.0)


def test_several_sites_and_bad_points():
    pts = np.vstack([_ground(), _box(10.0, 0.0, 0.5, 4.0), [[np.nan, 0.0, 99.0], [10.0, 0.0, np.inf]]])
    got = corridor_tops(pts, START[:2], np.array([[20.0, 0.0, 0.0], [0.0, 8.0, 0.0], [0.0, 0.0, 0.0]]))
    assert [c.top_m for c in got] == pytest.approx([4.0, 0.0, 0.0])  # the site under the vehicle: its disc
    assert corridor_tops(pts, START, np.zeros((0, 3))) == []
    with pytest.raises(ValueError):
        corridor_tops(pts, [np.nan, 0.0], np.array([[1.0, 0.0]]))
    with pytest.raises(ValueError):
        CorridorConfig(min_coverage=0.0)


def test_an_empty_map_has_no_top():
    (c,) = corridor_tops(np.zeros((0, 3)), START, np.array([[20.0, 0.0, 0.0]]))
    assert c.top_m is None and c.coverage == 0.0


def test_sites_carry_their_corridor_and_a_bad_pose_leaves_them_without_one():
    from services.mapping.service import sites_message
    from services.mapping.sites import SiteSearchConfig, search_sites
    from shared_schema.classes import PAVED

    rng = np.random.default_rng(3)
    n = 16 * 16 * 60
    pts = np.c_[rng.uniform(-8, 8, n), rng.uniform(-8, 8, n), rng.normal(0, 0.01, n)]
    # many sites (their scores on one flat pad are equal to noise), so that some are inner
    res = search_sites(pts, np.full(n, PAVED), config=SiteSearchConfig(top_k=40))
    assert res.sites, res.rejected
    ok = sites_message(res, 1, 1, points=pts, from_m=np.array([0.0, 0.0, 8.0]))
    assert ok.transit_from_m is not None
    # a site whose corridor stays on the pad has the ground for its top; near the pad's edge the
    # corridor runs off the map and has none
    inner = [s for s in ok.sites if np.max(np.abs(s.position_m[:2])) < 8 - 3 - 1.5]
    assert inner and all(s.transit_top_m is not None and abs(s.transit_top_m) < 0.1 for s in inner)
    bad = sites_message(res, 1, 1, points=pts, from_m=np.array([np.nan, 0.0, 8.0]))  # no pose: sites kept
    assert len(bad.sites) == len(ok.sites) and bad.transit_from_m is None
    assert all(s.transit_top_m is None for s in bad.sites)
