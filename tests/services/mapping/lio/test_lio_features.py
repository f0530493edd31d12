"""Curvature (eq. 2) along rings: plane points kept, box edges rejected."""

import lio_synth as synth
import numpy as np

from services.mapping.lio.features import ring_curvature, ring_order, select_plane_features, voxel_subsample


def _edge_distance(world, pts):
    """Distance (m) of each world point to the nearest box edge or box footprint (inf if none near)."""
    d_best = np.full(pts.shape[0], np.inf)
    for lo, hi in world.boxes:
        d6 = np.concatenate([pts - lo, hi - pts], axis=1)  # distances to the 6 face planes (inside >= 0)
        inside = np.all(d6 > -0.05, axis=1)
        d_edge = np.sort(np.abs(d6), axis=1)[:, 1]  # a surface point: 2nd nearest face plane = edge
        d_best = np.where(inside, np.minimum(d_best, d_edge), d_best)
        # ground points next to the box foot (concave edge)
        dx = np.maximum(np.maximum(lo[0] - pts[:, 0], pts[:, 0] - hi[0]), 0)
        dy = np.maximum(np.maximum(lo[1] - pts[:, 1], pts[:, 1] - hi[1]), 0)
        foot = np.hypot(dx, dy)
        on_ground = pts[:, 2] < 0.02
        d_best = np.where(on_ground, np.minimum(d_best, foot), d_best)
    return d_best


def test_curvature_of_even_line_is_zero_and_step_is_large():
    x = np.stack([np.linspace(1, 3, 40), np.full(40, 2.0), np.zeros(40)], 1)
    ring = np.zeros(40, np.uint16)
    c = ring_curvature(x, ring, 5)
    assert np.all(np.isinf(c[:5])) and np.all(np.isinf(c[-5:])), "window ends must be invalid"
    assert np.nanmax(c[5:-5]) < 1e-9, f"collinear evenly spaced points have curvature {np.nanmax(c[5:-5])}"
    x[20:, 1] += 0.5  # depth step
    c = ring_curvature(x, ring, 5)
    assert c[20] > 0.05 and c[19] > 0.05, f"step curvature too small: {c[19]:.3f}, {c[20]:.3f}"
    ring[20:] = 1  # neighbours on another ring are not neighbours
    assert np.isinf(ring_curvature(x, ring, 5)[17]), "window crossing a ring boundary must be invalid"


def test_plane_features_avoid_box_edges():
    world = synth.World(
        [
            (np.array([2.0, -1.5, 0.0]), np.array([4.0, 1.5, 1.5])),
            (np.array([-5.0, -4.0, 0.0]), np.array([-2.0, -1.0, 2.5])),
        ]
    )
    traj = synth.Hover(z=5.0)
    sw = synth.lidar_sweep(world, traj, 0.0, n_cols=1800, range_sigma=0.005, max_range=40.0)
    order = ring_order(sw.ring, sw.t_offset_ns)
    assert order is not None, "column-major sweep must be reordered by ring"
    xyz, ring, wp = sw.xyz[order].astype(float), sw.ring[order], sw.world_pts[order]
    assert np.all(np.diff(ring.astype(int)) >= 0)
    c = ring_curvature(xyz, ring, 5)
    sel = select_plane_features(xyz, c, 0.02, 0.5, 2000, np.random.default_rng(0))
    d = _edge_distance(world, wp)
    near = d < 0.05  # within 5 cm of a box edge (convex, or the concave foot)
    finite = np.isfinite(c)
    base = near[finite].mean()
    frac_sel = near[sel].mean()
    assert 1000 <= sel.size <= 2000, f"{sel.size} features"
    assert base > 0.01, f"test scene has too few edge points ({base:.3f})"
    assert frac_sel <= min(0.4 * base, 0.01), (
        f"{frac_sel:.3%} of features at box edges vs {base:.3%} of all points"
    )
    # the sharpest points are at box edges or next to a depth discontinuity along the ring
    r = np.linalg.norm(xyz, axis=1)
    jump = np.zeros(r.size, bool)
    for k in range(-5, 6):
        jump |= np.abs(np.roll(r, k) - r) > 0.3
    top = np.argsort(np.where(finite, c, -1))[-200:]
    assert (near | jump)[top].mean() >= 0.9, (
        f"only {(near | jump)[top].mean():.0%} of the sharpest points are edges"
    )
    # features lie on box faces too, not only on the ground
    assert np.count_nonzero(sw.box_hit[order][sel]) >= 20, "no features on the boxes"


def test_voxel_subsample_one_per_voxel():
    rng = np.random.default_rng(1)
    pts = rng.uniform(0, 10, (20000, 3))
    idx = voxel_subsample(pts, 1.0)
    keys = np.floor(pts[idx]).astype(int)
    n_unique = np.unique(keys, axis=0).shape[0]
    assert n_unique == idx.size, "two picks in one voxel"
    assert idx.size >= 0.97 * 1000, f"only {idx.size} of 1000 voxels represented"
