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
