"""Bounded local voxel map with a cached plane per voxel (vectorised numpy hash grid).

Each voxel keeps at most ``max_points_per_voxel`` points (first come, first kept) and a plane fitted
to them (centroid, unit normal, eigenvalues). Voxel keys are the integer voxel coordinates packed to
int64; lookups use ``np.searchsorted`` on a sorted key array rebuilt after each update. Voxels whose
centre is farther than ``radius_m`` from the vehicle are evicted, so memory is bounded by the radius.
"""

from __future__ import annotations

import logging

import numpy as np

logger = logging.getLogger(__name__)

_OFF = 1 << 20
_NEIGHBOURS = np.array(
    [[0, 0, 0], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.int64
)


def pack_keys(ijk: np.ndarray) -> np.ndarray:
    """int64 keys of integer voxel coordinates ``ijk`` (..., 3) (21 bits per axis)."""
    return ((ijk[..., 0] + _OFF) << 42) | ((ijk[..., 1] + _OFF) << 21) | (ijk[..., 2] + _OFF)


class VoxelMap:
    """Local map of planes.

    Args:
        voxel_m: voxel edge length, m.
        max_points_per_voxel: cap K of points stored per voxel.
        radius_m: voxels with centres farther than this from the vehicle are evicted.
        plane_min_points: points needed before a voxel's plane is used.
        plane_max_thickness_m: largest RMS distance of the voxel points to their plane.
        plane_min_spread_m: smallest RMS spread along the plane's second axis (rejects lines).
    """

    def __init__(
        self,
        voxel_m: float = 1.0,
        max_points_per_voxel: int = 20,
        radius_m: float = 80.0,
        plane_min_points: int = 6,
        plane_max_thickness_m: float = 0.05,
        plane_min_spread_m: float = 0.08,
    ) -> None:
        self.voxel_m = float(voxel_m)
        self.K = int(max_points_per_voxel)
        self.radius_m = float(radius_m)
        self.plane_min_points = int(plane_min_points)
        self.plane_max_thickness_m = float(plane_max_thickness_m)
        self.plane_min_spread_m = float(plane_min_spread_m)
        self.clear()

    # ------------------------------------------------------------------ state
    def clear(self) -> None:
        cap = 1024
        self.n = 0
        self.keys = np.zeros(cap, np.int64)
        self.pts = np.zeros((cap, self.K, 3), np.float32)
        self.count = np.zeros(cap, np.int32)
        self.centroid = np.zeros((cap, 3))
        self.normal = np.zeros((cap, 3))
        self.plane_ok = np.zeros(cap, bool)
        self._sorted_keys = np.zeros(0, np.int64)
        self._sorted_rows = np.zeros(0, np.int64)

    def __len__(self) -> int:
        return self.n

    @property
    def capacity(self) -> int:
        """Voxels the arrays hold room for (they double when full and never shrink)."""
        return int(self.keys.shape[0])

    def _grow(self, need: int) -> None:
        cap = self.keys.shape[0]
        if need <= cap:
            return
        new = max(need, 2 * cap)
        for name in ("keys", "pts", "count", "centroid", "normal", "plane_ok"):
            old = getattr(self, name)
            arr = np.zeros((new,) + old.shape[1:], old.dtype)
            arr[: self.n] = old[: self.n]
            setattr(self, name, arr)

    def _reindex(self) -> None:
        order = np.argsort(self.keys[: self.n], kind="stable")
        self._sorted_keys = self.keys[: self.n][order]
        self._sorted_rows = order.astype(np.int64)

    def _find(self, keys: np.ndarray) -> np.ndarray:
        """Rows of ``keys`` (any shape), -1 where absent."""
        sk = self._sorted_keys
        if sk.size == 0:
            return np.full(keys.shape, -1, np.int64)
        pos = np.searchsorted(sk, keys)
        np.clip(pos, 0, sk.size - 1, out=pos)
        hit = sk[pos] == keys
        return np.where(hit, self._sorted_rows[pos], -1)

    # ----------------------------------------------------------------- update
    def insert(self, pts_map: np.ndarray) -> int:
        """Add points; returns how many were stored.

        Args:
            pts_map: (M,3) float, m, map frame. Pass them in random order: each voxel keeps the first
                ``K`` that fall in it.
        """
        if pts_map.shape[0] == 0:
            return 0
        ijk = np.floor(pts_map / self.voxel_m).astype(np.int64)
        keys = pack_keys(ijk)
        rows0 = self._find(keys)
        open_ = (rows0 < 0) | (self.count[np.maximum(rows0, 0)] < self.K)
        if not np.all(open_):  # skip points of full voxels before sorting
            pts_map, keys = pts_map[open_], keys[open_]
            if keys.size == 0:
                return 0
        order = np.argsort(keys, kind="stable")
        ks = keys[order]
        brk = np.flatnonzero(ks[1:] != ks[:-1]) + 1
        starts = np.concatenate([[0], brk])
        uniq = ks[starts]
        group = np.repeat(np.arange(starts.size), np.diff(np.concatenate([starts, [ks.size]])))
        rank = np.arange(ks.size) - starts[group]
        rows_u = self._find(uniq)
        new = rows_u < 0
        n_new = int(new.sum())
        if n_new:
            self._grow(self.n + n_new)
            rows_u[new] = np.arange(self.n, self.n + n_new)
            self.keys[self.n : self.n + n_new] = uniq[new]
            self.count[self.n : self.n + n_new] = 0
            self.plane_ok[self.n : self.n + n_new] = False
            self.n += n_new
        rows = rows_u[group]
        slot = self.count[rows] + rank
        keep = slot < self.K
        if not np.any(keep):
            if n_new:
                self._reindex()
            return 0
        r, s = rows[keep], slot[keep]
        self.pts[r, s] = pts_map[order[keep]]
        touched = np.unique(r)
        self.count[touched] = np.minimum(
            self.count[touched] + np.bincount(r, minlength=self.n)[touched].astype(np.int32), self.K
        )
        self._fit_planes(touched)
        if n_new:
            self._reindex()
        return int(keep.sum())

    def _fit_planes(self, rows: np.ndarray) -> None:
        cnt = self.count[rows]
        ok = cnt >= self.plane_min_points
        self.plane_ok[rows[~ok]] = False
        rows = rows[ok]
        cnt = cnt[ok].astype(np.float64)
        if rows.size == 0:
            return
        P = self.pts[rows].astype(np.float64)  # (R,K,3)
        mask = (np.arange(self.K)[None, :] < cnt[:, None]).astype(np.float64)
        c = np.einsum("rk,rki->ri", mask, P) / cnt[:, None]
        D = (P - c[:, None, :]) * mask[:, :, None]
        C = np.einsum("rki,rkj->rij", D, D) / cnt[:, None, None]
        evals, evecs = np.linalg.eigh(C)
        self.centroid[rows] = c
        self.normal[rows] = evecs[:, :, 0]
        self.plane_ok[rows] = (evals[:, 0] < self.plane_max_thickness_m**2) & (
            evals[:, 1] > self.plane_min_spread_m**2
        )

    def evict(self, center_m: np.ndarray) -> int:
        """Drop voxels farther than ``radius_m`` from ``center_m`` (3,) map frame; returns how many."""
        if self.n == 0:
            return 0
        ijk = self._unpack(self.keys[: self.n])
        centres = (ijk + 0.5) * self.voxel_m
        far = np.sum((centres - center_m) ** 2, axis=1) > self.radius_m**2
        n_far = int(far.sum())
        if n_far == 0:
            return 0
        keep = np.flatnonzero(~far)
        m = keep.size
        for name in ("keys", "pts", "count", "centroid", "normal", "plane_ok"):
            arr = getattr(self, name)
            arr[:m] = arr[keep]
        self.n = m
        self._reindex()
        return n_far

    @staticmethod
    def _unpack(keys: np.ndarray) -> np.ndarray:
        m = (1 << 21) - 1
        return np.stack([(keys >> 42) & m, (keys >> 21) & m, keys & m], axis=1) - _OFF

    # ----------------------------------------------------------------- query
    def match_planes(
        self, pts_map: np.ndarray, max_dist_m: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Nearest usable plane for each point among its voxel and the 6 face neighbours.

        Args:
            pts_map: (N,3) float64, m, map frame.
            max_dist_m: largest point-to-plane distance accepted.
        Returns:
            ``(normal (N,3), centroid (N,3), valid (N,) bool)``; the signed residual is
            ``normal . (p - centroid)`` (paper eq. 3 with the plane from the map points).
        """
        n = pts_map.shape[0]
        if n == 0 or self.n == 0:
            return np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(n, bool)
        ijk = np.floor(pts_map / self.voxel_m).astype(np.int64)
        keys = pack_keys(ijk[:, None, :] + _NEIGHBOURS[None, :, :])  # (N,7)
        rows = self._find(keys)
        found = rows >= 0
        rows_c = np.where(found, rows, 0)
        usable = found & self.plane_ok[rows_c]
        nrm = self.normal[rows_c]  # (N,7,3)
        cen = self.centroid[rows_c]
        delta = pts_map[:, None, :] - cen
        d = np.abs(np.einsum("nki,nki->nk", nrm, delta))
        # the point must lie near the voxel's points, not just near the infinite plane
        near = np.einsum("nki,nki->nk", delta, delta) < (1.0 * self.voxel_m) ** 2
        d = np.where(usable & near, d, np.inf)
        best = np.argmin(d, axis=1)
        ar = np.arange(n)
        dbest = d[ar, best]
        valid = dbest < max_dist_m
        return nrm[ar, best], cen[ar, best], valid

    def own_planes(self, pts_map: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The usable plane of each point's own voxel (one lookup, not ``match_planes``' seven).

        Returns ``(normal (N,3), usable (N,) bool)``; normals are zero where not usable."""
        n = pts_map.shape[0]
        if n == 0 or self.n == 0:
            return np.zeros((n, 3)), np.zeros(n, bool)
        rows = self._find(pack_keys(np.floor(pts_map / self.voxel_m).astype(np.int64)))
        rows_c = np.maximum(rows, 0)
        usable = (rows >= 0) & self.plane_ok[rows_c]
        return np.where(usable[:, None], self.normal[rows_c], 0.0), usable

    def points(self) -> np.ndarray:
        """All stored points, (M,3) float32, m, map frame."""
        if self.n == 0:
            return np.zeros((0, 3), np.float32)
        mask = np.arange(self.K)[None, :] < self.count[: self.n, None]
        return self.pts[: self.n][mask]
