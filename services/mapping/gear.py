"""Landing-gear stability model (the paper's section 4.5, the T of eq. 5).

The vehicle is tried in `n_yaw` headings (default 8: 0, 45, ..., 315 deg). Headings that
map the gear's contact set onto itself give the same contact case and are evaluated once:
a rectangular 4-leg stance or a pair of skids has 180 deg symmetry, so 8 headings give 4
distinct contact cases (the paper's "eight possible landing directions ... four possible
contact situations"); a square stance gives 2.

Definition of T, per candidate site and heading (all in the map frame, z up, relative to
the site centre c):

1. Contact points. The gear's contact points (4 feet, or `skid_samples` points along each
   skid) are rotated by the heading about c. The contact height of each is the highest
   surface point within `foot_radius_m` of it in xy (the foot rests on the highest thing
   under it); where no surface point is that close, the fitted site plane's height there.
2. Resting plane. The rigid gear settles on the upper convex hull of the contact points:
   the resting plane is a plane through three contact points with every other contact on
   or below it and the centre c (below the centre of mass) inside that triangle in xy.
   Where several such planes exist (c on a shared edge: the vehicle can rock between
   them), the most tilted one is taken (worst case). For 4 legs this is usually the plane
   through the 3 highest feet, but not always: that plane can leave the 4th foot above it.
3. Torque. With tilt theta of the resting plane and the centre of mass `com_height_m`
   above the contact plane along its normal, the centre of mass sits
   com_height_m * sin(theta) horizontally from the contact centre, so gravity exerts
   T = mass_kg * g * com_height_m * sin(theta)   [N m]
   about it. T = 0 when all contacts are coplanar and level; smaller T = more stable.

The best heading is the one with the smallest T.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import cached_property

import numpy as np

GRAVITY_M_S2 = 9.80665


@dataclass(frozen=True)
class GearConfig:
    """Landing-gear geometry and mass properties, body frame FLU (x forward, y left)."""

    kind: str = "legs"  # "legs": 4 feet at (+-half_length, +-half_width); "skids": 2 skids along x
    leg_half_length_m: float = 0.30
    leg_half_width_m: float = 0.25
    skid_length_m: float = 0.80
    skid_separation_m: float = 0.50
    skid_samples: int = 5  # contact points per skid, evenly spaced end to end
    foot_radius_m: float = 0.12  # xy radius searched for the surface under a contact point
    mass_kg: float = 3.0
    com_height_m: float = 0.25  # centre of mass above the contact plane
    n_yaw: int = 8
    max_tilt_deg: float = 8.0  # resting tilt that sets the default torque limit

    def __post_init__(self) -> None:
        if self.kind not in ("legs", "skids"):
            raise ValueError(f"GearConfig.kind must be 'legs' or 'skids', got {self.kind!r}")
        for name in (
            "leg_half_length_m",
            "leg_half_width_m",
            "skid_length_m",
            "skid_separation_m",
            "foot_radius_m",
            "mass_kg",
            "com_height_m",
        ):
            if not getattr(self, name) > 0:
                raise ValueError(f"GearConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.skid_samples < 2:
            raise ValueError(f"GearConfig.skid_samples must be >= 2, got {self.skid_samples}")
        if self.n_yaw < 1:
            raise ValueError(f"GearConfig.n_yaw must be >= 1, got {self.n_yaw}")
        if not 0 < self.max_tilt_deg < 90:
            raise ValueError(f"GearConfig.max_tilt_deg must be in (0, 90), got {self.max_tilt_deg}")

    @cached_property
    def contacts_body(self) -> np.ndarray:
        """(F,2) float64 contact points in the body xy plane, metres."""
        if self.kind == "legs":
            hx, hy = self.leg_half_length_m, self.leg_half_width_m
            return np.array([[hx, hy], [hx, -hy], [-hx, -hy], [-hx, hy]], dtype=np.float64)
        xs = np.linspace(-self.skid_length_m / 2, self.skid_length_m / 2, self.skid_samples)
        ys = np.full_like(xs, self.skid_separation_m / 2)
        return np.concatenate([np.stack([xs, ys], 1), np.stack([xs, -ys], 1)])

    @property
    def reach_m(self) -> float:
        """Largest xy distance from the centre touched by a contact search, metres."""
        return float(np.hypot(*self.contacts_body.T).max() + self.foot_radius_m)

    @property
    def max_torque_nm(self) -> float:
        """Torque limit that corresponds to resting at max_tilt_deg."""
        return tipping_torque_from_tilt(self, np.radians(self.max_tilt_deg))

    @cached_property
    def yaws_rad(self) -> np.ndarray:
        """(n_yaw,) float64 headings tried, radians."""
        return np.arange(self.n_yaw) * (2 * np.pi / self.n_yaw)

    @cached_property
    def distinct_yaw_index(self) -> np.ndarray:
        """(Y,) int indices into yaws_rad of headings giving distinct contact cases."""
        feet = rotate_contacts(self.contacts_body, self.yaws_rad)
        keep: list[int] = []
        for i in range(feet.shape[0]):
            same = False
            for j in keep:
                d = np.linalg.norm(feet[i][:, None, :] - feet[j][None, :, :], axis=2)
                if np.all(d.min(axis=1) < 1e-9):
                    same = True
                    break
            if not same:
                keep.append(i)
        return np.array(keep, dtype=np.int64)

    @cached_property
    def yaw_case(self) -> np.ndarray:
        """(n_yaw,) int: for each heading, its position in distinct_yaw_index."""
        feet = rotate_contacts(self.contacts_body, self.yaws_rad)
        idx = self.distinct_yaw_index
        case = np.zeros(self.n_yaw, dtype=np.int64)
        for i in range(self.n_yaw):
            for k, j in enumerate(idx):
                d = np.linalg.norm(feet[i][:, None, :] - feet[j][None, :, :], axis=2)
                if np.all(d.min(axis=1) < 1e-9):
                    case[i] = k
                    break
        return case

    @cached_property
    def triples(self) -> np.ndarray:
        """(P,3) int index triples of contact points that can span a resting plane."""
        return np.array(list(itertools.combinations(range(self.contacts_body.shape[0]), 3)), dtype=np.int64)


def tipping_torque_from_tilt(gear: GearConfig, tilt_rad: np.ndarray | float) -> np.ndarray | float:
    """T = mass * g * com_height * sin(tilt), N m (see the module docstring)."""
    return gear.mass_kg * GRAVITY_M_S2 * gear.com_height_m * np.sin(tilt_rad)


def rotate_contacts(contacts_xy: np.ndarray, yaws_rad: np.ndarray) -> np.ndarray:
    """contacts_xy (F,2) metres body frame, yaws_rad (Y,) -> (Y,F,2) metres, site frame."""
    c, s = np.cos(yaws_rad), np.sin(yaws_rad)
    R = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (Y,2,2)
    return np.einsum("yij,fj->yfi", R, contacts_xy)


def contact_heights(
    points_rel: np.ndarray,
    valid: np.ndarray,
    feet_xy: np.ndarray,
    foot_radius_m: float,
    plane_normal: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Surface height under each contact point, for many sites at once.

    points_rel: (C,S,3) float, metres, map-frame axes, relative to each site centre
        (padding rows allowed where valid is False).
    valid: (C,S) bool, which rows of points_rel are real points.
    feet_xy: (Y,F,2) float, metres, contact positions relative to the centre per heading.
    plane_normal: (C,3) float unit normals (z > 0) of the site plane through the centre,
        used where no point lies within foot_radius_m; None: height 0 there.
    Returns heights (C,Y,F) float32 metres, and supported (C,Y,F) bool (a point was found).
    """
    pts = np.asarray(points_rel, dtype=np.float32)
    C, S, _ = pts.shape
    Y, F, _ = feet_xy.shape
    feet = feet_xy.reshape(Y * F, 2).astype(np.float32)
    dx = pts[:, None, :, 0] - feet[None, :, 0, None]  # (C, Y*F, S)
    dy = pts[:, None, :, 1] - feet[None, :, 1, None]
    near = (dx * dx + dy * dy <= np.float32(foot_radius_m**2)) & valid[:, None, :]
    z = np.where(near, pts[:, None, :, 2], np.float32(-np.inf))
    h = z.max(axis=2)
    supported = near.any(axis=2)
    if plane_normal is not None:
        n = np.asarray(plane_normal, dtype=np.float32)
        nz = np.where(np.abs(n[:, 2]) > 1e-6, n[:, 2], np.float32(1.0))
        plane_h = -(n[:, None, 0] * feet[None, :, 0] + n[:, None, 1] * feet[None, :, 1]) / nz[:, None]
    else:
        plane_h = np.zeros((C, Y * F), dtype=np.float32)
    h = np.where(supported, h, plane_h)
    return h.reshape(C, Y, F), supported.reshape(C, Y, F)


def resting_tilt(feet_xy: np.ndarray, heights: np.ndarray, triples: np.ndarray) -> np.ndarray:
    """Tilt of the resting plane (module docstring, step 2), radians.

    feet_xy: (Y,F,2) float metres; heights: (C,Y,F) float metres; triples: (P,3) int.
    Returns (C,Y) float32 tilt in [0, pi/2).
    """
    h = np.asarray(heights, dtype=np.float64)
    C, Y, F = h.shape
    xy = np.broadcast_to(feet_xy[None], (C, Y, F, 2))
    q = np.concatenate([xy, h[..., None]], axis=-1)  # (C,Y,F,3)
    a, b, c = (q[:, :, triples[:, k], :] for k in range(3))  # (C,Y,P,3)
    n = np.cross(b - a, c - a)
    flip = np.where(n[..., 2] < 0, -1.0, 1.0)
    n = n * flip[..., None]
    norm = np.linalg.norm(n, axis=-1)
    scale = np.linalg.norm(b - a, axis=-1) * np.linalg.norm(c - a, axis=-1) + 1e-12
    proper = n[..., 2] > 1e-6 * scale  # not collinear in xy
    n = n / np.where(norm > 0, norm, 1.0)[..., None]
    # Every contact on or below the plane.
    rel = q[:, :, None, :, :] - a[:, :, :, None, :]  # (C,Y,P,F,3)
    height_above = np.einsum("cypfk,cypk->cypf", rel, n)
    below = (height_above <= 1e-6).all(axis=-1)
    # Centre (0,0) inside the xy triangle (barycentric, with a small tolerance).
    ax, ay = a[..., 0], a[..., 1]
    bx, by = b[..., 0], b[..., 1]
    cx, cy = c[..., 0], c[..., 1]
    det = (by - cy) * (ax - cx) + (cx - bx) * (ay - cy)
    det_s = np.where(np.abs(det) > 1e-12, det, 1.0)
    l1 = ((by - cy) * (0 - cx) + (cx - bx) * (0 - cy)) / det_s
    l2 = ((cy - ay) * (0 - cx) + (ax - cx) * (0 - cy)) / det_s
    l3 = 1.0 - l1 - l2
    inside = (l1 >= -1e-6) & (l2 >= -1e-6) & (l3 >= -1e-6)
    ok = proper & below & inside
    tilt = np.arccos(np.clip(n[..., 2], -1.0, 1.0))
    best = np.where(ok, tilt, -1.0).max(axis=-1)  # (C,Y)
    # Numerical fallback (should not happen): least-squares plane through the contacts.
    miss = best < 0
    if miss.any():
        A = np.concatenate([feet_xy, np.ones((Y, F, 1))], axis=-1)  # (Y,F,3)
        pinv = np.linalg.pinv(A)  # (Y,3,F)
        coef = np.einsum("ykf,cyf->cyk", pinv, h)
        ls_tilt = np.arctan(np.hypot(coef[..., 0], coef[..., 1]))
        best = np.where(miss, ls_tilt, best)
    return best.astype(np.float32)


def torque_from_heights(gear: GearConfig, heights: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Best heading and tipping torque from contact heights.

    heights: (C, Yd, F) float, metres, surface height under each contact point for the
        distinct headings gear.yaws_rad[gear.distinct_yaw_index] (contact order as
        gear.contacts_body), relative to any common reference per candidate.
    Returns torque_nm (C,) float32 at the best heading, yaw_rad (C,) float32 of the best
    heading (the first of equal ones) and torque_all_nm (C, n_yaw) float32.
    """
    idx = gear.distinct_yaw_index
    yaws = gear.yaws_rad
    h = np.asarray(heights)
    C = h.shape[0]
    if C == 0:
        return np.zeros(0, np.float32), np.zeros(0, np.float32), np.zeros((0, yaws.size), np.float32)
    feet = rotate_contacts(gear.contacts_body, yaws[idx])
    P, F = gear.triples.shape[0], feet.shape[1]
    chunk = max(1, int(2_000_000 // (idx.size * P * F)))
    torque_d = np.empty((C, idx.size), dtype=np.float32)
    for s0 in range(0, C, chunk):  # bounded memory: (chunk, Y, P, F, 3) intermediates
        sl = slice(s0, s0 + chunk)
        torque_d[sl] = tipping_torque_from_tilt(gear, resting_tilt(feet, h[sl], gear.triples))
    best = torque_d.argmin(axis=1)
    return torque_d[np.arange(C), best], yaws[idx][best].astype(np.float32), torque_d[:, gear.yaw_case]


def evaluate_gear(
    gear: GearConfig,
    points_rel: np.ndarray,
    valid: np.ndarray,
    plane_normal: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Best heading and its tipping torque for many candidate sites, from their points.

    points_rel: (C,S,3) float, metres, map-frame axes relative to each site centre.
    valid: (C,S) bool real rows of points_rel.
    plane_normal: (C,3) float unit normals of the fitted site planes through the centre
        (fallback heights where no point is near a contact).
    Returns torque_nm (C,) float32 at the best heading, yaw_rad (C,) float32 best heading
    (the first of equal ones), and torque_all_nm (C, n_yaw) float32 for every heading.
    """
    C = points_rel.shape[0]
    if C == 0:
        return torque_from_heights(gear, np.zeros((0, gear.distinct_yaw_index.size, gear.contacts_body.shape[0])))
    # Only points in the annulus swept by the contact search areas can matter: compact.
    pts = np.asarray(points_rel, dtype=np.float32)
    rc = np.hypot(gear.contacts_body[:, 0], gear.contacts_body[:, 1])
    rad2 = pts[..., 0] ** 2 + pts[..., 1] ** 2
    lo = max(rc.min() - gear.foot_radius_m, 0.0)
    hi = rc.max() + gear.foot_radius_m
    use = np.asarray(valid, dtype=bool) & (rad2 >= np.float32(lo * lo)) & (rad2 <= np.float32(hi * hi))
    k = max(int(use.sum(axis=1).max()), 1)
    order = np.argsort(~use, axis=1, kind="stable")[:, :k]
    pts = np.take_along_axis(pts, order[..., None], axis=1)
    use = np.take_along_axis(use, order, axis=1)
    feet = rotate_contacts(gear.contacts_body, gear.yaws_rad[gear.distinct_yaw_index])
    h, _ = contact_heights(pts, use, feet, gear.foot_radius_m, plane_normal)
    return torque_from_heights(gear, h)
