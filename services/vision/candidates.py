"""Landing-area candidates: connected regions of landable classes in a label image.

Steps of :func:`extract_candidates`:

1. for each landable class (``shared_schema.classes.LANDING_PRIORITY``) take its binary
   mask, optionally cleaned by a morphological opening (``open_kernel_px``);
2. label its 8-connected regions with ``cv2.connectedComponentsWithStats`` and drop those
   under ``min_area_px``;
3. per region: pixel area, centroid, bounding box, the outer contour, its rotated rectangle
   (``cv2.minAreaRect``) and compactness = area / rotated-rectangle area (in (0, 1]; 1 for a
   filled rectangle, pi/4 for a disc; the rectangle's area is floored at the pixel area, as
   minAreaRect runs over pixel centres and is one pixel short per side);
4. ground area when intrinsics and altitude are known: a nadir camera at altitude ``h`` over
   flat ground sees ``(h / fx) * (h / fy)`` m^2 per pixel, so ``area_m2 = area_px * h^2 / (fx fy)``;
   the centroid's ground offset from the optical axis is ``((u - cx) h / fx, (v - cy) h / fy)``
   in metres, camera frame (x right, y down in the image);
5. score and sort.

Score (in [0, 1], higher is better)::

    score = w_class * class_term + w_area * area_term + w_compact * compactness
    class_term = 1 - rank / len(LANDING_PRIORITY)   # paved 1, hard_land 0.75, grass 0.5, sand 0.25
    area_term  = a / (a + a_ref)                      # saturating; 0.5 at a = a_ref
    a, a_ref   = area_m2, ref_area_m2 when the ground area is known,
                 else area_px / image_px, ref_area_frac

with default weights (0.5, 0.3, 0.2), ``ref_area_m2`` = 25 (a 5 m x 5 m patch) and
``ref_area_frac`` = 0.02. Class comes first, as the paper ranks terrain, but a large, compact
grass field can beat a sliver of pavement. Candidates are sorted by score, then class rank,
larger area, centroid row and column (a total order, so the output is deterministic), and
``id`` is the position in that order: stable within a frame, not across frames (tracking
across frames is the tracker's job).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np

from shared_schema.classes import CLASS_NAMES, LANDING_PRIORITY, priority_rank

logger = logging.getLogger(__name__)


class CandidateInputError(ValueError):
    """Labels, intrinsics or altitude that cannot be used."""


@dataclass(frozen=True)
class Candidate:
    """One connected landable region of a label image (pixel coordinates: x right, y down)."""

    id: int
    class_index: int
    class_name: str
    area_px: int
    area_m2: float | None  # ground area, nadir flat-ground model; None without K and altitude
    centroid_px: tuple[float, float]  # (x, y)
    bbox_xywh: tuple[int, int, int, int]
    rotated_rect: tuple[tuple[float, float], tuple[float, float], float]  # ((cx, cy), (w, h), angle_deg)
    compactness: float  # area / rotated-rectangle area, (0, 1]
    score: float
    centroid_offset_m: tuple[float, float] | None = None  # ground offset from the optical axis, camera x/y

    def to_dict(self) -> dict:
        return {
            "id": self.id,
            "class_index": self.class_index,
            "class_name": self.class_name,
            "area_px": self.area_px,
            "area_m2": self.area_m2,
            "centroid_px": list(self.centroid_px),
            "bbox_xywh": list(self.bbox_xywh),
            "rotated_rect": [list(self.rotated_rect[0]), list(self.rotated_rect[1]), self.rotated_rect[2]],
            "compactness": self.compactness,
            "score": self.score,
            "centroid_offset_m": None if self.centroid_offset_m is None else list(self.centroid_offset_m),
        }


def ground_pixel_area_m2(K: np.ndarray, altitude_m: float) -> float:
    """Ground area of one pixel (m^2) for a nadir camera at altitude_m over flat ground.

    K: float (3, 3) camera intrinsics, pixels. altitude_m: height above ground, metres.
    """
    fx, fy = float(K[0, 0]), float(K[1, 1])
    return (altitude_m / fx) * (altitude_m / fy)


def _check_inputs(labels, K, altitude_m) -> np.ndarray | None:
    if not isinstance(labels, np.ndarray) or labels.ndim != 2:
        raise CandidateInputError(
            f"labels must be a 2-D array, got {getattr(labels, 'shape', type(labels).__name__)}"
        )
    if labels.size == 0:
        raise CandidateInputError("labels image is empty")
    if labels.dtype != np.uint8:
        raise CandidateInputError(f"labels must be uint8, got {labels.dtype}")
    if K is None or altitude_m is None:
        return None
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise CandidateInputError(
            f"K must be a finite (3, 3) intrinsics matrix with fx, fy > 0, got {K.tolist()}"
        )
    if not np.isfinite(altitude_m) or altitude_m <= 0:
        raise CandidateInputError(f"altitude_m must be positive and finite, got {altitude_m}")
    return K


def extract_candidates(
    labels: np.ndarray,
    K: np.ndarray | None = None,
    altitude_m: float | None = None,
    min_area_px: int = 64,
    *,
    landable: tuple[int, ...] = LANDING_PRIORITY,
    open_kernel_px: int = 3,
    max_candidates: int | None = None,
    weights: tuple[float, float, float] = (0.5, 0.3, 0.2),
    ref_area_m2: float = 25.0,
    ref_area_frac: float = 0.02,
    min_area_m2: float | None = None,
    max_pixels: int | None = None,
) -> list[Candidate]:
    """Connected landable regions of a label image as scored candidates, best first.

    labels: uint8 (H, W), class indices of shared_schema.classes.
    K: float (3, 3) intrinsics of the camera that took the image (pixels), or None.
    altitude_m: camera height above ground (m, nadir view assumed), or None.
    min_area_px: regions smaller than this (pixels, after the opening) are dropped.
    landable: class indices to consider (default the landable classes).
    open_kernel_px: side of the square opening kernel; 0 or 1 disables the opening.
    max_candidates: keep at most this many (best first).
    weights: (w_class, w_area, w_compact) of the score (see the module docstring).
    min_area_m2: with K and altitude, regions under this ground area are dropped too.
    max_pixels: a larger label image is searched at every s-th row and column (s the smallest
        integer that brings it under this), the opening kernel shrunk to match (the largest odd
        width under open_kernel_px / s: none at s = 2), and the regions scaled back to
        full-resolution pixels (area x s^2, positions and sizes x s): the connected regions are
        most of the cost.
    """
    K = _check_inputs(labels, K, altitude_m)
    h, w = labels.shape
    s = 1
    if max_pixels is not None and labels.size > max_pixels > 0:
        s = int(math.ceil(math.sqrt(labels.size / max_pixels)))
        while (-(-h // s)) * (-(-w // s)) > max_pixels:
            s += 1
        labels = labels[::s, ::s]
        # an odd kernel (an even one shifts the opened region by a pixel), at most 1/s as wide
        k = max(1, open_kernel_px // s)
        open_kernel_px = k if k % 2 else k - 1
    px_m2 = ground_pixel_area_m2(K, altitude_m) if K is not None else None
    kernel = np.ones((open_kernel_px, open_kernel_px), np.uint8) if open_kernel_px > 1 else None
    n_prio = len(LANDING_PRIORITY)
    w_class, w_area, w_compact = weights
    found: list[dict] = []
    for cls in landable:
        mask = (labels == cls).astype(np.uint8)
        if kernel is not None:
            mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, kernel)
        if not mask.any():
            continue
        n, comp, stats, centroids = cv2.connectedComponentsWithStats(mask, connectivity=8)
        for j in range(1, n):
            area_s = int(stats[j, cv2.CC_STAT_AREA])
            area = area_s * s * s
            if area < min_area_px:
                continue
            area_m2 = area * px_m2 if px_m2 is not None else None
            if min_area_m2 is not None and area_m2 is not None and area_m2 < min_area_m2:
                continue
            x, y, bw, bh = (
                int(stats[j, k])
                for k in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH, cv2.CC_STAT_HEIGHT)
            )
            region = (comp[y : y + bh, x : x + bw] == j).astype(np.uint8)
            contours, _ = cv2.findContours(region, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            pts = np.concatenate(contours, axis=0).reshape(-1, 2).astype(np.float32) + np.float32([x, y])
            (rcx, rcy), (rw, rh), angle = cv2.minAreaRect(pts)
            # minAreaRect spans pixel centres: add one pixel per side for the covered extent
            rect_area = max((rw + 1.0) * (rh + 1.0), float(area_s))
            compactness = float(area_s) / rect_area
            # sample (u, v) of the subsampled mask is pixel (s u, s v) of the full one
            cx, cy = s * float(centroids[j, 0]), s * float(centroids[j, 1])
            if s > 1:  # back to full-resolution pixels
                x, y, bw, bh = x * s, y * s, min(bw * s, w - x * s), min(bh * s, h - y * s)
                rcx, rcy, rw, rh = s * rcx, s * rcy, (rw + 1.0) * s - 1.0, (rh + 1.0) * s - 1.0
            rank = priority_rank(cls)
            class_term = max(0.0, 1.0 - rank / n_prio)
            if area_m2 is not None:
                area_term = area_m2 / (area_m2 + ref_area_m2)
            else:
                frac = area / float(h * w)
                area_term = frac / (frac + ref_area_frac)
            score = w_class * class_term + w_area * area_term + w_compact * compactness
            offset = None
            if K is not None:
                offset = (
                    (cx - float(K[0, 2])) * altitude_m / float(K[0, 0]),
                    (cy - float(K[1, 2])) * altitude_m / float(K[1, 1]),
                )
            found.append(
                dict(
                    class_index=int(cls),
                    class_name=CLASS_NAMES[cls],
                    area_px=area,
                    area_m2=area_m2,
                    centroid_px=(cx, cy),
                    bbox_xywh=(x, y, bw, bh),
                    rotated_rect=((float(rcx), float(rcy)), (float(rw), float(rh)), float(angle)),
                    compactness=compactness,
                    score=float(score),
                    centroid_offset_m=offset,
                    _rank=rank,
                )
            )
    found.sort(
        key=lambda c: (-c["score"], c["_rank"], -c["area_px"], c["centroid_px"][1], c["centroid_px"][0])
    )
    if max_candidates is not None:
        found = found[: max(0, int(max_candidates))]
    out = []
    for i, c in enumerate(found):
        c.pop("_rank")
        out.append(Candidate(id=i, **c))
    return out
