"""Plane features from the local curvature along each ring (paper eq. 2).

``c_i = | sum_{j in M, j != i} (X_i - X_j) | / (|M| * |X_i|)`` with ``M`` the ``half_window`` points
before and after ``i`` on the same ring (ordered by firing time). Low ``c``: plane point; high: edge.
"""

from __future__ import annotations

import numpy as np


def ring_order(ring: np.ndarray, t_offset_ns: np.ndarray) -> np.ndarray | None:
    """Permutation sorting points by (ring, time), or None if already sorted that way.

    Args:
        ring: (N,) integer ring index (< 65536).
        t_offset_ns: (N,) int64 ns, time offset from sweep start (>= 0).
    """
    if ring.size < 2:
        return None
    r = ring.astype(np.uint16, copy=False)
    if bool(np.all(t_offset_ns[1:] >= t_offset_ns[:-1])):
        # time-ordered input (as sensors send it): a stable radix sort on the ring keeps time order
        if bool(np.all(r[1:] >= r[:-1])):
            return None
        return np.argsort(r, kind="stable")
    key = (ring.astype(np.int64) << 40) | (t_offset_ns.astype(np.int64) & ((1 << 40) - 1))
    if bool(np.all(key[1:] >= key[:-1])):
        return None
    return np.argsort(key, kind="stable")


def ring_curvature(xyz: np.ndarray, ring: np.ndarray, half_window: int = 5) -> np.ndarray:
    """Curvature (eq. 2) of every point of a ring-ordered sweep.

    Args:
        xyz: (N,3) float, m, sensor frame, sorted by (ring, firing time).
        ring: (N,) integer ring index, same order.
        half_window: neighbours on each side; ``|M| = 2 * half_window``.
    Returns:
        (N,) float64, dimensionless; ``inf`` where the window leaves the ring or the sweep.
    """
    n = xyz.shape[0]
    h = int(half_window)
    c = np.full(n, np.inf)
    if n < 2 * h + 1:
        return c
    X = xyz.astype(np.float64, copy=False)
    cs = np.empty((n + 1, 3))
    cs[0] = 0.0
    np.cumsum(X, axis=0, out=cs[1:])
    m = n - 2 * h  # centres i = h .. n-h-1, as slices
    Xi = X[h : n - h]
    diff = (2 * h + 1) * Xi - (cs[2 * h + 1 : n + 1] - cs[0:m])  # = sum_j (X_i - X_j), j != i
    num = np.sqrt(np.einsum("ni,ni->n", diff, diff))
    rng = np.sqrt(np.einsum("ni,ni->n", Xi, Xi))
    same = (ring[0:m] == ring[h : n - h]) & (ring[2 * h : n] == ring[h : n - h])
    val = num / (2 * h * np.maximum(rng, 1e-6))
    val[~same] = np.inf
    c[h : n - h] = val
    return c


_HASH_MUL = np.uint64(0x9E3779B97F4A7C15)


def voxel_subsample(pts: np.ndarray, voxel_m: float) -> np.ndarray:
    """Indices of (about) one point per occupied voxel, without sorting.

    Voxel keys are hashed into a table of >= 4N slots; the last point written to a slot wins. Two
    voxels sharing a slot (rare) keep one point between them, which is harmless for subsampling.

    Args:
        pts: (N,3) float, m, any frame.
    Returns:
        (M,) int64 indices into ``pts``, increasing.
    """
    n = pts.shape[0]
    if n == 0:
        return np.zeros(0, np.int64)
    ijk = np.floor(pts * (1.0 / voxel_m)).astype(np.int64)
    key = ((ijk[:, 0] + (1 << 20)) << 42) | ((ijk[:, 1] + (1 << 20)) << 21) | (ijk[:, 2] + (1 << 20))
    bits = max(int(np.ceil(np.log2(4 * n))), 4)
    h = ((key.astype(np.uint64) * _HASH_MUL) >> np.uint64(64 - bits)).astype(np.int64)
    table = np.empty(1 << bits, np.int64)  # only slots written below are read
    idx = np.arange(n)
    table[h] = idx
    return np.flatnonzero(table[h] == idx)


def select_plane_features(
    xyz: np.ndarray,
    curvature: np.ndarray,
    curvature_max: float,
    voxel_m: float,
    max_features: int,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """Indices of low-curvature points, spread evenly in space, at most ``max_features``.

    Args:
        xyz: (N,3) float, m, the frame used for the spatial spread (body frame here).
        curvature: (N,) float64 from :func:`ring_curvature`.
    """
    cand = np.flatnonzero(curvature < curvature_max)
    if cand.size == 0:
        return cand
    sel = cand[voxel_subsample(xyz[cand], voxel_m)]
    if sel.size > max_features:
        rng = rng or np.random.default_rng(0)
        sel = rng.choice(sel, size=max_features, replace=False)
    return np.sort(sel)


def select_edge_features(curvature: np.ndarray, curvature_min: float) -> np.ndarray:
    """Indices of high-curvature (edge) points; optional, not used by the registration."""
    return np.flatnonzero(np.isfinite(curvature) & (curvature > curvature_min))
