"""Voxel plane map: planes fitted, lookups right, memory bounded."""

import numpy as np

from services.mapping.lio.voxel_map import VoxelMap


def _ground(rng, cx, cy, n=20000, half=10.0, sigma=0.01):
    xy = rng.uniform(-half, half, (n, 2)) + [cx, cy]
    return np.column_stack([xy, sigma * rng.standard_normal(n)])


def test_planes_and_matching_on_ground_and_wall():
    rng = np.random.default_rng(0)
    vm = VoxelMap(voxel_m=1.0, max_points_per_voxel=20)
    wall = np.column_stack([np.full(5000, 5.3), rng.uniform(-5, 5, 5000), rng.uniform(0.2, 3, 5000)])
    pts = np.vstack([_ground(rng, 0, 0), wall])
    vm.insert(pts[rng.permutation(pts.shape[0])])
    assert vm.count[: vm.n].max() <= 20
    ok = vm.plane_ok[: vm.n]
    nz = np.abs(vm.normal[: vm.n][ok, 2])
    assert ok.mean() > 0.8, f"only {ok.mean():.0%} of voxels have a plane"
    assert np.mean((nz > 0.99) | (nz < 0.05)) > 0.98, "plane normals not vertical/horizontal"
    q = np.array([[1.2, 3.4, 0.07], [5.25, 0.5, 1.5], [50.0, 50.0, 0.0]])
    n, c, valid = vm.match_planes(q, 0.5)
    assert valid.tolist() == [True, True, False]
    r = np.einsum("ni,ni->n", n, q - c)
    assert abs(abs(r[0]) - 0.07) < 0.01, f"ground residual {r[0]:.3f}, expected 0.07"
    assert abs(abs(r[1]) - 0.05) < 0.01, f"wall residual {r[1]:.3f}, expected 0.05"


def test_points_of_one_ring_line_do_not_make_a_plane():
    vm = VoxelMap(voxel_m=1.0)
    line = np.column_stack([np.linspace(0.05, 0.95, 30), np.full(30, 0.5), np.zeros(30)])
    vm.insert(line)
    assert not vm.plane_ok[: vm.n].any(), "collinear points accepted as a plane"



def _ring_lines(rng, gaps_m, n_per_line=10, sigma=0.03):
    """Points of LiDAR rings crossing one 2 m ground voxel along x, at y = 0.8 + gap (3 cm noise)."""
    out = []
    for g in gaps_m:
        x = rng.uniform(0.05, 1.95, n_per_line)
        out.append(np.column_stack([x, np.full(n_per_line, 0.8 + g), 1.0 + sigma * rng.standard_normal(n_per_line)]))
    return np.vstack(out)


def test_ring_lines_close_together_do_not_make_a_plane_but_rings_apart_do():
    """A descending LiDAR lays the same ring a little further in on every sweep: a 2 m voxel fills
    with lines a few cm to decimetres apart, whose fitted normal tilts by the range noise over the
    gap (3 cm over 0.3 m: several degrees) and gives the registration a false horizontal pull. In
    the evaluation (tools/bench/eval_lio.py, random world 7) such planes drove a 30 m descent 77 m
    sideways. Rings of the same sweep lie metres apart and make a plane with a vertical normal."""
    rng = np.random.default_rng(3)
    vm = VoxelMap(voxel_m=2.0, plane_max_thickness_m=0.08, plane_min_spread_m=0.2, max_points_per_voxel=20)
    vm.insert(_ring_lines(rng, [0.0, 0.1, 0.3]))  # one ring, three sweeps: spread ~0.12 m RMS
    assert vm.n == 1 and not vm.plane_ok[0], "lines 0.1-0.3 m apart accepted as a plane"
    vm = VoxelMap(voxel_m=2.0, plane_max_thickness_m=0.08, plane_min_spread_m=0.2, max_points_per_voxel=20)
    vm.insert(_ring_lines(rng, [0.0, 1.0]))  # two rings 1 m apart: spread 0.5 m
    assert vm.n == 1 and vm.plane_ok[0], "two rings 1 m apart not accepted as a plane"
    assert abs(vm.normal[0, 2]) > np.cos(np.radians(5.0)), f"normal {vm.normal[0]} not vertical"


def test_eviction_bounds_memory_while_flying():
    rng = np.random.default_rng(1)
    vm = VoxelMap(voxel_m=1.0, max_points_per_voxel=10, radius_m=20.0)
    for k in range(30):  # 300 m straight flight, 10 m per step
        cx = 10.0 * k
        vm.insert(_ground(rng, cx, 0.0, n=8000, half=25.0))
        vm.evict(np.array([cx, 0.0, 0.0]))
        centres = (vm._unpack(vm.keys[: vm.n]) + 0.5) * vm.voxel_m
        assert np.all(np.linalg.norm(centres - [cx, 0, 0], axis=1) <= 20.0 + 1e-9)
    # bounded by the disc of radius 20 m (ground, 1 m voxels, +-1 layer): ~1257 per layer
    assert vm.n <= 3 * np.pi * 20.0**2, f"{vm.n} voxels kept"
    assert vm.points().shape[0] <= vm.n * 10
