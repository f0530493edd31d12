"""Projection, occlusion and per-voxel label fusion (services/mapping/fusion.py)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from services.mapping.fusion import (
    FusionInputError,
    OcclusionConfig,
    SemanticVoxelMap,
    label_points,
    project_points,
)
from shared_schema.classes import GRASS, PAVED, WATER

W, H = 640, 480
K = np.array([[500.0, 0.0, 320.0], [0.0, 510.0, 240.0], [0.0, 0.0, 1.0]])


def _rot(rx: float, ry: float, rz: float) -> np.ndarray:
    return cv2.Rodrigues(np.array([rx, ry, rz]))[0]


def _T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _lidar_points_in_view(rng: np.random.Generator, T_camera_lidar: np.ndarray, n: int) -> np.ndarray:
    """Points that lie in front of the camera, expressed in the lidar frame."""
    pc = np.c_[rng.uniform(-3, 3, n), rng.uniform(-2, 2, n), rng.uniform(2, 12, n)]
    T_lidar_camera = np.linalg.inv(T_camera_lidar)
    return pc @ T_lidar_camera[:3, :3].T + T_lidar_camera[:3, 3]


@pytest.mark.parametrize(
    "dist",
    [np.zeros(5), np.array([-0.28, 0.07, 0.001, -0.0015, -0.01])],
    ids=["pinhole", "distorted"],
)
def test_projection_matches_opencv(dist: np.ndarray) -> None:
    rng = np.random.default_rng(1)
    T = _T(_rot(0.1, -0.2, 0.05), np.array([0.05, -0.1, 0.2]))
    pts = _lidar_points_in_view(rng, T, 500)
    uv, depth, valid = project_points(pts, T, K, dist, W, H, occlusion=None)
    rvec = cv2.Rodrigues(T[:3, :3])[0]
    ref, _ = cv2.projectPoints(pts, rvec, T[:3, 3], K, dist)
    ref = ref.reshape(-1, 2)
    err = np.abs(uv - ref).max()
    assert err < 1e-6, f"max pixel error vs cv2.projectPoints {err} px"
    exp_depth = (pts @ T[:3, :3].T + T[:3, 3])[:, 2]
    assert np.allclose(depth, exp_depth, atol=1e-9), "depth is not the camera-frame z"
    inside = (ref[:, 0] >= -0.5) & (ref[:, 0] < W - 0.5) & (ref[:, 1] >= -0.5) & (ref[:, 1] < H - 0.5)
    assert np.array_equal(valid, inside), f"{(valid != inside).sum()} points with the wrong in-image flag"
    assert 50 < valid.sum() < 500, "the test should have points both inside and outside the image"


def test_known_pixels_behind_and_outside() -> None:
    T = np.eye(4)
    pts = np.array(
        [
            [0.0, 0.0, 5.0],  # principal point
            [1.0, 0.5, 10.0],  # u = 320 + 500 * 0.1, v = 240 + 510 * 0.05
            [0.0, 0.0, -5.0],  # behind the camera
            [0.0, 0.0, 0.05],  # closer than min depth
            [10.0, 0.0, 5.0],  # right of the image
            [np.nan, 0.0, 5.0],
        ]
    )
    uv, _, valid = project_points(pts, T, K, None, W, H, occlusion=None)
    assert np.allclose(uv[0], [320.0, 240.0]) and np.allclose(uv[1], [370.0, 265.5]), f"uv {uv[:2]}"
    assert valid.tolist() == [True, True, False, False, False, False], f"valid flags {valid.tolist()}"


def test_occluded_point_stays_unlabelled() -> None:
    T = np.eye(4)
    near = np.array([0.3, -0.2, 4.0])
    far = near * 2.5  # the same ray, 6 m further
    side = np.array([-1.0, 0.5, 10.0])  # alone in its pixel, far away: visible
    pts = np.stack([near, far, side])
    mask = np.full((H, W), PAVED, dtype=np.uint8)
    labels = label_points(pts, T, K, None, mask)
    assert labels.tolist() == [PAVED, -1, PAVED], f"labels with occlusion {labels.tolist()}"
    labels_no_occ = label_points(pts, T, K, None, mask, occlusion=None)
    assert labels_no_occ.tolist() == [PAVED, PAVED, PAVED], "without the z-buffer all points take a label"
    # A point just behind the nearest (same surface) is within tolerance: still visible.
    same_surface = near * (1 + 0.01)
    lab2 = label_points(np.stack([near, same_surface]), T, K, None, mask, occlusion=OcclusionConfig())
    assert lab2.tolist() == [PAVED, PAVED], "a point 4 cm behind on the same surface must stay visible"


def test_label_lookup_per_point_pose_and_ignore() -> None:
    rng = np.random.default_rng(3)
    T = _T(_rot(0.0, 0.1, 0.0), np.array([0.0, 0.0, 0.5]))
    pts = _lidar_points_in_view(rng, T, 300)
    mask = np.full((H, W), GRASS, dtype=np.uint8)
    mask[:, : W // 2] = PAVED
    mask[:40, :] = 255  # ignore band
    labels = label_points(pts, T, K, None, mask, occlusion=None)
    uv, _, valid = project_points(pts, T, K, None, W, H, occlusion=None)
    col = np.floor(uv[:, 0] + 0.5)
    row = np.floor(uv[:, 1] + 0.5)
    exp = np.where(col < W // 2, PAVED, GRASS)
    exp = np.where(row < 40, -1, exp)
    exp = np.where(valid, exp, -1)
    assert np.array_equal(labels, exp), f"{(labels != exp).sum()} points with a wrong label"
    assert labels.dtype == np.int16
    per_point = np.repeat(T[None], pts.shape[0], axis=0)
    assert np.array_equal(label_points(pts, per_point, K, None, mask, occlusion=None), labels)
    stamps = np.arange(pts.shape[0], dtype=np.int64) * 1000

    def pose_at(stamps_ns: np.ndarray) -> np.ndarray:
        return np.repeat(T[None], stamps_ns.shape[0], axis=0)

    via_fn = label_points(pts, pose_at, K, None, mask, point_stamps_ns=stamps, occlusion=None)
    assert np.array_equal(via_fn, labels)
    with pytest.raises(FusionInputError):
        label_points(pts, per_point[:5], K, None, mask)


def test_per_point_pose_moves_points() -> None:
    """A per-point transform applies to its own point only."""
    pts = np.array([[0.0, 0.0, 5.0], [0.0, 0.0, 5.0]])
    T0 = np.eye(4)
    T1 = np.eye(4)
    T1[0, 3] = 1.0  # shifts the second point 1 m right -> +100 px at 5 m
    uv, _, _ = project_points(pts, np.stack([T0, T1]), K, None, W, H, occlusion=None)
    assert abs((uv[1, 0] - uv[0, 0]) - 100.0) < 1e-9, f"per-point shift {uv[1, 0] - uv[0, 0]} px, want 100"


def _patch(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.c_[rng.uniform(0, 2, n), rng.uniform(0, 2, n), rng.normal(0, 0.03, n)]


def test_wrong_frame_is_outvoted() -> None:
    rng = np.random.default_rng(4)
    vmap = SemanticVoxelMap(voxel_size_m=0.2)
    vmap.integrate(_patch(rng, 4000), np.full(4000, WATER))  # one wrong frame
    for _ in range(2):
        vmap.integrate(_patch(rng, 4000), np.full(4000, PAVED))
    best = vmap.best_label()
    conf = vmap.confidence()
    assert len(vmap) > 50
    frac_paved = np.mean(best == PAVED)
    assert frac_paved > 0.97, f"only {frac_paved:.1%} voxels voted paved after 2 paved frames vs 1 water"
    both = vmap.observation_count() == 3
    assert both.sum() > 50
    assert np.allclose(conf[both], 2 / 3, atol=0.02), f"confidence {conf[both].mean():.3f}, want 2/3"
    dist = vmap.label_distribution()
    assert np.allclose(dist.sum(axis=1)[both], 1.0, atol=1e-5)
    # Unlabelled points add geometry only.
    n_before = vmap.observation_count().copy()
    vmap.integrate(_patch(rng, 1000), np.full(1000, -1))
    assert np.array_equal(vmap.observation_count()[: n_before.size], n_before)


def test_voxel_centroids_and_nan_rows() -> None:
    pts = np.array([[0.05, 0.05, 0.05], [0.15, 0.15, 0.15], [np.nan, 0, 0], [1.05, 1.05, 1.05]])
    vmap = SemanticVoxelMap(voxel_size_m=0.2)
    vmap.integrate(pts, np.array([PAVED, PAVED, GRASS, GRASS]))
    assert len(vmap) == 2 and vmap.n_dropped_nonfinite == 1
    p = vmap.points()
    order = np.argsort(p[:, 0])
    assert np.allclose(p[order[0]], [0.1, 0.1, 0.1]) and np.allclose(p[order[1]], [1.05, 1.05, 1.05])
    assert vmap.point_count()[order].tolist() == [2, 1]
    assert vmap.best_label()[order].tolist() == [PAVED, GRASS]


def test_bounded_memory_keeps_nearest() -> None:
    vmap = SemanticVoxelMap(voxel_size_m=1.0, max_voxels=100, keep_fraction=0.9)
    xs = np.arange(1000, dtype=np.float64) + 0.5
    pts = np.c_[xs, np.full(1000, 0.5), np.full(1000, 0.5)]
    vmap.integrate(pts, np.full(1000, PAVED), centre_xyz=np.array([0.0, 0.0, 0.0]))
    assert len(vmap) == 90, f"{len(vmap)} voxels kept, want 90"
    assert vmap.points()[:, 0].max() < 90.0, "eviction kept voxels far from the centre"
    # Lookups still work after eviction: re-integrating a kept voxel does not duplicate it.
    vmap.integrate(pts[:10], np.full(10, GRASS), centre_xyz=np.zeros(3))
    assert len(vmap) == 90
    assert (vmap.observation_count() == 2).sum() == 10


def test_integrate_60k_points_keeps_one_voxel_per_cell() -> None:
    """60k points per call (a sweep) integrate into the right voxels; speed is benchmarked, not asserted."""
    rng = np.random.default_rng(5)
    vmap = SemanticVoxelMap(voxel_size_m=0.15)
    pts = np.c_[rng.uniform(-20, 20, 60_000), rng.uniform(-20, 20, 60_000), rng.normal(0, 0.05, 60_000)]
    labels = rng.integers(0, 11, 60_000)
    vmap.integrate(pts, labels)
    n_voxels = len(np.unique(np.floor(pts / 0.15).astype(np.int64), axis=0))
    assert len(vmap) == n_voxels, f"{len(vmap)} voxels for {n_voxels} occupied cells"
    vmap.integrate(pts, labels)  # the same cells again: no new voxels, evidence grows
    assert len(vmap) == n_voxels
    assert np.all(vmap.observation_count() >= 2), "a re-observed voxel did not count the second frame"
