"""Camera-LiDAR semantic fusion (the paper's section 4.4): project points into a labelled
mask, take each visible point's pixel label, and accumulate label evidence per map voxel.

Pure numpy/scipy: arrays in, arrays out; no I/O, no clocks.

Projection model (OpenCV): a point ``p`` is moved into the camera frame with
``T_camera_x`` (x right, y down, z forward), normalised to ``(x/z, y/z)``, distorted with
the five-coefficient Brown model ``(k1, k2, p1, p2, k3)`` and mapped through ``K``. The
pixel ``(col, row)`` covering a projection ``(u, v)`` is ``(floor(u + 0.5), floor(v + 0.5))``
(OpenCV puts pixel centres on integer coordinates).

Occlusion: a z-buffer over square cells of ``occlusion_cell_px`` pixels. A point is visible
when its depth is at most ``min_depth_nearby * (1 + occlusion_rel_tol) + occlusion_abs_tol_m``,
where ``min_depth_nearby`` is the smallest depth in its cell and the ``occlusion_radius_cells``
ring of cells around it. Points hidden behind nearer points therefore stay unlabelled.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from shared_schema.classes import NUM_CLASSES

log = logging.getLogger(__name__)

UNLABELLED = -1


class FusionInputError(ValueError):
    """An array given to the fusion core has the wrong shape or type."""


@dataclass(frozen=True)
class OcclusionConfig:
    """Z-buffer settings for `project_points` / `label_points`."""

    enabled: bool = True
    cell_px: int = 2  # z-buffer cell edge, pixels
    radius_cells: int = 1  # 1 -> 3x3 cell neighbourhood
    abs_tol_m: float = 0.15  # depth slack, metres
    rel_tol: float = 0.02  # depth slack, fraction of the nearest depth

    def __post_init__(self) -> None:
        if self.cell_px < 1:
            raise ValueError(f"OcclusionConfig.cell_px must be >= 1, got {self.cell_px}")
        if self.radius_cells < 0:
            raise ValueError(f"OcclusionConfig.radius_cells must be >= 0, got {self.radius_cells}")
        if self.abs_tol_m < 0 or self.rel_tol < 0:
            raise ValueError("OcclusionConfig tolerances must be >= 0")


def _as_points(points: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise FusionInputError(f"{name} must have shape (N, 3), got {arr.shape}")
    return arr


def _transform(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Apply a (4,4) or per-point (N,4,4) rigid transform to (N,3) points."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape == (4, 4):
        return points @ T[:3, :3].T + T[:3, 3]
    if T.ndim == 3 and T.shape[1:] == (4, 4) and T.shape[0] == points.shape[0]:
        return np.einsum("nij,nj->ni", T[:, :3, :3], points) + T[:, :3, 3]
    raise FusionInputError(f"transform must be (4,4) or (N,4,4) with N={points.shape[0]}, got {T.shape}")


def distort_normalised(xn: np.ndarray, yn: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """OpenCV Brown distortion of normalised coordinates.

    xn, yn: (N,) float64, x/z and y/z in the camera frame.
    dist: (5,) float64, (k1, k2, p1, p2, k3); shorter arrays are zero-padded.
    Returns (xd, yd, monotonic): distorted coordinates and a (N,) bool that is False where
    the radial model folds back on itself (d(r * radial)/dr <= 0); such projections are
    meaningless and are treated as invalid.
    """
    d = np.zeros(5)
    dist = np.asarray(dist, dtype=np.float64).ravel()
    if dist.size > 5:
        raise FusionInputError(f"dist must have at most 5 coefficients (k1 k2 p1 p2 k3), got {dist.size}")
    d[: dist.size] = dist
    k1, k2, p1, p2, k3 = d
    r2 = xn * xn + yn * yn
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xy = xn * yn
    xd = xn * radial + 2.0 * p1 * xy + p2 * (r2 + 2.0 * xn * xn)
    yd = yn * radial + p1 * (r2 + 2.0 * yn * yn) + 2.0 * p2 * xy
    monotonic = (1.0 + r2 * (3.0 * k1 + r2 * (5.0 * k2 + r2 * 7.0 * k3))) > 0.0
    return xd, yd, monotonic


def project_points(
    points_lidar: np.ndarray,
    T_camera_lidar: np.ndarray,
    K: np.ndarray,
    dist: np.ndarray | None,
    width: int,
    height: int,
    *,
    min_depth_m: float = 0.1,
    occlusion: OcclusionConfig | None = OcclusionConfig(),
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Project points into the image, with a z-buffer occlusion test.

    points_lidar: (N,3) float, metres, source frame (lidar, or map when the transform is
        T_camera_map). Non-finite rows come back invalid.
    T_camera_lidar: (4,4) float, or (N,4,4) one transform per point (for motion within a
        sweep), takes source-frame points into the OpenCV camera frame.
    K: (3,3) float, camera matrix in pixels.
    dist: (5,) float, OpenCV (k1, k2, p1, p2, k3), or None for no distortion.
    width, height: image size in pixels.
    Returns uv (N,2) float64 pixels (NaN where the point is behind the camera),
    depth (N,) float64 metres along the optical axis, and valid (N,) bool: in front of the
    camera (depth > min_depth_m), inside the image and, when `occlusion` is given and
    enabled, not hidden behind a nearer point.
    """
    pts = _as_points(points_lidar, "points_lidar")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise FusionInputError(f"K must be (3,3), got {K.shape}")
    if width <= 0 or height <= 0:
        raise FusionInputError(f"image size must be positive, got {width}x{height}")
    n = pts.shape[0]
    uv = np.full((n, 2), np.nan)
    if n == 0:
        return uv, np.zeros(0), np.zeros(0, dtype=bool)
    pc = _transform(pts, T_camera_lidar)
    depth = pc[:, 2].copy()
    finite = np.isfinite(pc).all(axis=1)
    front = finite & (depth > min_depth_m)
    valid = front.copy()
    with np.errstate(invalid="ignore", divide="ignore"):
        xn = np.where(front, pc[:, 0] / np.where(front, depth, 1.0), 0.0)
        yn = np.where(front, pc[:, 1] / np.where(front, depth, 1.0), 0.0)
    if dist is not None and np.any(np.asarray(dist) != 0):
        xd, yd, mono = distort_normalised(xn, yn, dist)
        valid &= mono
    else:
        xd, yd = xn, yn
    u = K[0, 0] * xd + K[0, 1] * yd + K[0, 2]
    v = K[1, 1] * yd + K[1, 2]
    uv[front, 0] = u[front]
    uv[front, 1] = v[front]
    valid &= (u >= -0.5) & (u < width - 0.5) & (v >= -0.5) & (v < height - 0.5)
    if occlusion is not None and occlusion.enabled and valid.any():
        valid &= _visible(uv, depth, valid, width, height, occlusion)
    return uv, depth, valid


def _visible(
    uv: np.ndarray, depth: np.ndarray, valid: np.ndarray, width: int, height: int, occ: OcclusionConfig
) -> np.ndarray:
    """Z-buffer test over cells of occ.cell_px pixels; returns (N,) bool (False where not valid)."""
    idx = np.flatnonzero(valid)
    cw = (width + occ.cell_px - 1) // occ.cell_px
    ch = (height + occ.cell_px - 1) // occ.cell_px
    col = np.clip(np.floor(uv[idx, 0] + 0.5).astype(np.int64) // occ.cell_px, 0, cw - 1)
    row = np.clip(np.floor(uv[idx, 1] + 0.5).astype(np.int64) // occ.cell_px, 0, ch - 1)
    cell = row * cw + col
    zbuf = np.full(ch * cw, np.inf)
    np.minimum.at(zbuf, cell, depth[idx])
    if occ.radius_cells > 0:
        size = 2 * occ.radius_cells + 1
        zbuf = ndimage.minimum_filter(zbuf.reshape(ch, cw), size=size, mode="nearest").ravel()
    near = zbuf[cell]
    out = np.zeros(valid.shape[0], dtype=bool)
    out[idx] = depth[idx] <= near * (1.0 + occ.rel_tol) + occ.abs_tol_m
    return out


def label_points(
    points_map: np.ndarray,
    T_camera_map: np.ndarray | Callable[[np.ndarray], np.ndarray],
    K: np.ndarray,
    dist: np.ndarray | None,
    mask: np.ndarray,
    *,
    point_stamps_ns: np.ndarray | None = None,
    min_depth_m: float = 0.1,
    occlusion: OcclusionConfig | None = OcclusionConfig(),
    num_classes: int = NUM_CLASSES,
) -> np.ndarray:
    """Label each point with the mask pixel it projects onto.

    points_map: (N,3) float, metres, map frame (or any frame T_camera_map maps from).
    T_camera_map: (4,4) float, or (N,4,4) per point, takes points into the camera frame;
        or a callable pose_at(stamps_ns (N,) int64) -> (N,4,4) used with point_stamps_ns.
    K: (3,3) float pixels. dist: (5,) OpenCV distortion or None.
    mask: (H,W) uint8 class indices (values >= num_classes, e.g. 255 "ignore", give -1).
    point_stamps_ns: (N,) int64 capture time per point, ns; only with a callable pose.
    Returns labels (N,) int16: the class index, or -1 (UNLABELLED) for points behind the
    camera, outside the image, occluded, non-finite, or on an ignore pixel.
    """
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise FusionInputError(f"mask must be (H, W), got {mask.shape}")
    pts = _as_points(points_map, "points_map")
    if callable(T_camera_map):
        if point_stamps_ns is None:
            raise FusionInputError("a pose function needs point_stamps_ns")
        stamps = np.asarray(point_stamps_ns, dtype=np.int64)
        if stamps.shape != (pts.shape[0],):
            raise FusionInputError(f"point_stamps_ns must be ({pts.shape[0]},), got {stamps.shape}")
        T = np.asarray(T_camera_map(stamps), dtype=np.float64)
    else:
        T = np.asarray(T_camera_map, dtype=np.float64)
    h, w = mask.shape
    uv, _, valid = project_points(pts, T, K, dist, w, h, min_depth_m=min_depth_m, occlusion=occlusion)
    labels = np.full(pts.shape[0], UNLABELLED, dtype=np.int16)
    if valid.any():
        col = np.clip(np.floor(uv[valid, 0] + 0.5).astype(np.int64), 0, w - 1)
        row = np.clip(np.floor(uv[valid, 1] + 0.5).astype(np.int64), 0, h - 1)
        lab = mask[row, col].astype(np.int64)
        lab[(lab < 0) | (lab >= num_classes)] = UNLABELLED
        labels[valid] = lab.astype(np.int16)
    return labels


# ---------------------------------------------------------------------------------------
# Per-voxel label evidence
# ---------------------------------------------------------------------------------------

_KEY_BITS = 21
_KEY_OFFSET = 1 << (_KEY_BITS - 1)
_KEY_MASK = (1 << _KEY_BITS) - 1


def _pack_keys(ijk: np.ndarray) -> np.ndarray:
    """(N,3) int64 voxel indices in [-2^20, 2^20) -> (N,) int64 keys."""
    u = (ijk + _KEY_OFFSET) & _KEY_MASK
    return (u[:, 0] << (2 * _KEY_BITS)) | (u[:, 1] << _KEY_BITS) | u[:, 2]


class SemanticVoxelMap:
    """A hashed voxel grid holding, per voxel, a centroid, label evidence and counts.

    Storage is a set of parallel arrays (one row per voxel, in insertion order) plus a
    sorted key index used with np.searchsorted, so `integrate` is vectorised end to end.

    Per voxel:
    - centroid of the points that fell in it (a running mean whose weight is capped at
      `max_points_per_voxel`, so it follows a changing surface);
    - evidence (NUM_CLASSES,) float32: each `integrate` call adds one vote per observed
      voxel, split over the labels of that call's points in the voxel (so one frame is one
      vote, however dense); the total is capped at `max_evidence` by rescaling, so old
      evidence can still be outvoted;
    - n_obs: the number of calls that brought a labelled point; n_points: points seen.

    Memory is bounded: when more than `max_voxels` voxels exist, the voxels farthest from
    `centre_xyz` (the last `integrate` call's, or the centroid of its points) are dropped down
    to `keep_fraction * max_voxels`.
    """

    def __init__(
        self,
        voxel_size_m: float = 0.15,
        *,
        max_voxels: int = 2_000_000,
        num_classes: int = NUM_CLASSES,
        max_points_per_voxel: int = 20,
        max_evidence: float = 20.0,
        keep_fraction: float = 0.9,
    ) -> None:
        if not voxel_size_m > 0:
            raise ValueError(f"voxel_size_m must be > 0, got {voxel_size_m}")
        if max_voxels < 1:
            raise ValueError(f"max_voxels must be >= 1, got {max_voxels}")
        if not 0 < keep_fraction <= 1:
            raise ValueError(f"keep_fraction must be in (0, 1], got {keep_fraction}")
        self.voxel_size_m = float(voxel_size_m)
        self.max_voxels = int(max_voxels)
        self.num_classes = int(num_classes)
        self.max_points_per_voxel = float(max_points_per_voxel)
        self.max_evidence = float(max_evidence)
        self.keep_fraction = float(keep_fraction)
        self.n_dropped_nonfinite = 0
        self.n_evicted = 0
        self._size = 0
        cap = 1024
        self._keys = np.zeros(cap, dtype=np.int64)
        self._centroid = np.zeros((cap, 3), dtype=np.float64)
        self._weight = np.zeros(cap, dtype=np.float32)
        self._evidence = np.zeros((cap, self.num_classes), dtype=np.float32)
        self._n_obs = np.zeros(cap, dtype=np.int32)
        self._n_points = np.zeros(cap, dtype=np.int64)
        self._sorted_keys = np.zeros(0, dtype=np.int64)
        self._sorted_slots = np.zeros(0, dtype=np.int64)

    def __len__(self) -> int:
        return self._size

    @property
    def capacity(self) -> int:
        """Voxels the arrays hold room for (they double when full and never shrink)."""
        return int(self._keys.shape[0])

    def _grow(self, need: int) -> None:
        cap = self._keys.shape[0]
        if need <= cap:
            return
        new = max(need, 2 * cap)
        for name in ("_keys", "_centroid", "_weight", "_evidence", "_n_obs", "_n_points"):
            old = getattr(self, name)
            arr = np.zeros((new,) + old.shape[1:], dtype=old.dtype)
            arr[: self._size] = old[: self._size]
            setattr(self, name, arr)

    def integrate(
        self, points_map: np.ndarray, labels: np.ndarray, *, centre_xyz: np.ndarray | None = None
    ) -> None:
        """Add one frame of labelled points.

        points_map: (N,3) float, metres, map frame. Non-finite rows are dropped and counted.
        labels: (N,) int, class index or -1 (unlabelled: geometry only, no evidence).
        centre_xyz: (3,) float, metres, map frame; where to keep voxels when memory is full
            (default: the mean of this call's points).
        """
        pts = _as_points(points_map, "points_map")
        lab = np.asarray(labels).astype(np.int64, copy=False).ravel()
        if lab.shape[0] != pts.shape[0]:
            raise FusionInputError(f"labels must be ({pts.shape[0]},), got {lab.shape}")
        finite = np.isfinite(pts).all(axis=1)
        if not finite.all():
            self.n_dropped_nonfinite += int((~finite).sum())
            pts, lab = pts[finite], lab[finite]
        if pts.shape[0] == 0:
            return
        lab = np.where((lab >= 0) & (lab < self.num_classes), lab, -1)
        ijk = np.floor(pts / self.voxel_size_m).astype(np.int64)
        ok = (np.abs(ijk) < _KEY_OFFSET).all(axis=1)
        if not ok.all():
            self.n_dropped_nonfinite += int((~ok).sum())
            pts, lab, ijk = pts[ok], lab[ok], ijk[ok]
        keys = _pack_keys(ijk)
        ukeys, inv = np.unique(keys, return_inverse=True)
        inv = inv.ravel()
        nu = ukeys.shape[0]
        # Per-voxel sums for this frame.
        cnt = np.bincount(inv, minlength=nu).astype(np.float64)
        psum = np.stack([np.bincount(inv, weights=pts[:, k], minlength=nu) for k in range(3)], axis=1)
        labelled = lab >= 0
        votes = np.bincount(
            inv[labelled] * self.num_classes + lab[labelled], minlength=nu * self.num_classes
        ).reshape(nu, self.num_classes)
        vote_total = votes.sum(axis=1)
        has_vote = vote_total > 0
        frame_ev = np.zeros((nu, self.num_classes), dtype=np.float32)
        frame_ev[has_vote] = votes[has_vote] / vote_total[has_vote, None]
        # Find existing voxels, append new ones.
        slots = self._lookup(ukeys)
        new = slots < 0
        n_new = int(new.sum())
        if n_new:
            self._grow(self._size + n_new)
            new_slots = np.arange(self._size, self._size + n_new)
            slots[new] = new_slots
            self._keys[new_slots] = ukeys[new]
            self._size += n_new
            pos = np.searchsorted(self._sorted_keys, ukeys[new])
            self._sorted_keys = np.insert(self._sorted_keys, pos, ukeys[new])
            self._sorted_slots = np.insert(self._sorted_slots, pos, new_slots)
        # Running-mean centroid with a capped weight.
        w_old = self._weight[slots].astype(np.float64)
        w_new = w_old + cnt
        self._centroid[slots] = (self._centroid[slots] * w_old[:, None] + psum) / w_new[:, None]
        self._weight[slots] = np.minimum(w_new, self.max_points_per_voxel)
        self._n_points[slots] += cnt.astype(np.int64)
        # Evidence: one vote per voxel per frame, total capped.
        ev = self._evidence[slots] + frame_ev
        tot = ev.sum(axis=1)
        over = tot > self.max_evidence
        ev[over] *= (self.max_evidence / tot[over])[:, None]
        self._evidence[slots] = ev
        self._n_obs[slots] += has_vote.astype(np.int32)
        if self._size > self.max_voxels:
            centre = pts.mean(axis=0) if centre_xyz is None else np.asarray(centre_xyz, dtype=np.float64)
            self._evict(centre)

    def _lookup(self, ukeys: np.ndarray) -> np.ndarray:
        """Slots of keys (sorted, unique) in the map, -1 where absent."""
        out = np.full(ukeys.shape[0], -1, dtype=np.int64)
        if self._sorted_keys.shape[0] == 0:
            return out
        pos = np.searchsorted(self._sorted_keys, ukeys)
        pos_c = np.minimum(pos, self._sorted_keys.shape[0] - 1)
        hit = self._sorted_keys[pos_c] == ukeys
        out[hit] = self._sorted_slots[pos_c[hit]]
        return out

    def _evict(self, centre: np.ndarray) -> None:
        keep_n = max(1, int(self.keep_fraction * self.max_voxels))
        d2 = ((self._centroid[: self._size] - centre) ** 2).sum(axis=1)
        keep = np.sort(np.argpartition(d2, keep_n - 1)[:keep_n])
        self.n_evicted += self._size - keep_n
        log.debug("voxel map full: evicting %d voxels", self._size - keep_n)
        for name in ("_keys", "_centroid", "_weight", "_evidence", "_n_obs", "_n_points"):
            arr = getattr(self, name)
            arr[:keep_n] = arr[keep]
        self._size = keep_n
        order = np.argsort(self._keys[:keep_n])
        self._sorted_keys = self._keys[:keep_n][order]
        self._sorted_slots = order.astype(np.int64)

    # -- queries (all (M, ...) in insertion order of the surviving voxels) --

    def points(self) -> np.ndarray:
        """(M,3) float64 voxel centroids, metres, map frame."""
        return self._centroid[: self._size].copy()

    def evidence(self) -> np.ndarray:
        """(M, num_classes) float32 raw (capped) vote totals."""
        return self._evidence[: self._size].copy()

    def observation_count(self) -> np.ndarray:
        """(M,) int32 number of integrate calls that brought a labelled point to the voxel."""
        return self._n_obs[: self._size].copy()

    def point_count(self) -> np.ndarray:
        """(M,) int64 number of points that fell into the voxel."""
        return self._n_points[: self._size].copy()

    def label_distribution(self) -> np.ndarray:
        """(M, num_classes) float32 normalised evidence; all zeros where never labelled."""
        ev = self._evidence[: self._size]
        tot = ev.sum(axis=1, keepdims=True)
        return np.divide(ev, tot, out=np.zeros_like(ev), where=tot > 0)

    def best_label(self) -> np.ndarray:
        """(M,) int16 argmax class, -1 where the voxel has no label evidence."""
        ev = self._evidence[: self._size]
        best = ev.argmax(axis=1).astype(np.int16)
        best[ev.sum(axis=1) <= 0] = UNLABELLED
        return best

    def confidence(self) -> np.ndarray:
        """(M,) float32 share of the evidence held by the best label, in [0, 1]; 0 if none."""
        dist = self.label_distribution()
        return dist.max(axis=1) if dist.shape[0] else np.zeros(0, dtype=np.float32)
