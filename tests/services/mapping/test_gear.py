"""Landing-gear stability model (services/mapping/gear.py).

T is defined in gear.py: resting plane = upper convex hull facet of the contact points
above the centre (worst of several), T = mass * g * com_height * sin(tilt).
"""

from __future__ import annotations

import numpy as np
import pytest

from services.mapping.gear import (
    GRAVITY_M_S2,
    GearConfig,
    evaluate_gear,
    resting_tilt,
    rotate_contacts,
    tipping_torque_from_tilt,
)


def _grid_disc(radius_m: float = 0.7, step_m: float = 0.03) -> np.ndarray:
    g = np.arange(-radius_m, radius_m + 1e-9, step_m)
    x, y = np.meshgrid(g, g, indexing="ij")
    keep = np.hypot(x, y) <= radius_m
    return np.c_[x[keep], y[keep]]


def _site(z_fn, noise_m: float = 0.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    xy = _grid_disc()
    rng = np.random.default_rng(seed)
    z = z_fn(xy[:, 0], xy[:, 1]) + rng.normal(0, noise_m, xy.shape[0]) if noise_m else z_fn(xy[:, 0], xy[:, 1])
    pts = np.c_[xy, z][None]
    return pts, np.ones(pts.shape[:2], dtype=bool)


def _ridge(height_m: float, half_width_m: float = 0.05):
    return lambda x, y: np.where(np.abs(y) <= half_width_m, height_m, 0.0)


def test_eight_headings_four_contact_cases() -> None:
    rect = GearConfig(kind="legs", leg_half_length_m=0.3, leg_half_width_m=0.25)
    assert rect.yaws_rad.size == 8
    assert rect.distinct_yaw_index.tolist() == [0, 1, 2, 3], "rectangle: 8 headings, 4 contact cases"
    skids = GearConfig(kind="skids")
    assert skids.distinct_yaw_index.tolist() == [0, 1, 2, 3]
    square = GearConfig(kind="legs", leg_half_length_m=0.25, leg_half_width_m=0.25)
    assert square.distinct_yaw_index.tolist() == [0, 1]


def test_level_and_uniform_slope() -> None:
    gear = GearConfig()
    pts, valid = _site(lambda x, y: np.zeros_like(x))
    torque, _, all_t = evaluate_gear(gear, pts, valid)
    assert np.all(all_t < 1e-6), f"level ground torque {all_t}"
    theta = np.radians(6.0)
    pts, valid = _site(lambda x, y: np.tan(theta) * (0.8 * x + 0.6 * y))
    _, _, all_t = evaluate_gear(gear, pts, valid)
    want = gear.mass_kg * GRAVITY_M_S2 * gear.com_height_m * np.sin(theta)
    # Contact heights come from a 3 cm point grid: allow a small sampling error.
    assert np.allclose(all_t, want, rtol=0.08), f"slope torque {all_t} N m, want {want:.3f} for every heading"


def test_legs_prefer_heading_along_ridge() -> None:
    gear = GearConfig(kind="legs", leg_half_length_m=0.3, leg_half_width_m=0.25, foot_radius_m=0.1)
    h = 0.06
    pts, valid = _site(_ridge(h))
    torque, yaw, all_t = evaluate_gear(gear, pts, valid)
    deg = np.degrees(gear.yaws_rad)
    aligned = np.isin(np.round(deg) % 90, [0])
    assert np.all(all_t[0, aligned] < 1e-6), f"feet off the ridge must rest level: {all_t[0]}"
    # At 45 deg two opposite feet stand on the ridge; the vehicle rocks about that diagonal
    # onto a third foot 0.384 m from it (geometry of the 0.6 x 0.5 m stance).
    f = rotate_contacts(gear.contacts_body, np.array([np.pi / 4]))[0]
    u = f[1] / np.linalg.norm(f[1])
    d = abs(u[0] * f[0][1] - u[1] * f[0][0])
    want = tipping_torque_from_tilt(gear, np.arctan(h / d))
    assert abs(all_t[0, 1] - want) < 0.05 * want, f"T at 45 deg {all_t[0, 1]:.3f} N m, want {want:.3f}"
    assert np.isclose(np.degrees(yaw[0]) % 90, 0.0), f"best heading {np.degrees(yaw[0])} deg"
    assert torque[0] < all_t[0, 1]


def test_legs_prefer_heading_along_ditch() -> None:
    gear = GearConfig(kind="legs", leg_half_length_m=0.3, leg_half_width_m=0.25, foot_radius_m=0.1)
    pts, valid = _site(_ridge(-0.08, 0.13), noise_m=0.005, seed=1)  # wider than a foot
    _, yaw, all_t = evaluate_gear(gear, pts, valid)
    assert all_t[0, 0] < 0.3 * all_t[0, 1], f"T at 0 deg {all_t[0, 0]:.3f} N m vs 45 deg {all_t[0, 1]:.3f}"
    assert np.isclose(np.degrees(yaw[0]) % 90, 0.0), f"best heading {np.degrees(yaw[0])} deg"


def test_skids_along_centre_ridge_across_ditch_under_a_skid() -> None:
    gear = GearConfig(kind="skids", skid_length_m=0.8, skid_separation_m=0.5, skid_samples=5, foot_radius_m=0.1)
    # A ridge under the centre: skids parallel to it stand on flat ground either side; across
    # it they see-saw on it.
    pts, valid = _site(_ridge(0.06), noise_m=0.005, seed=2)
    _, yaw, all_t = evaluate_gear(gear, pts, valid)
    along, across = all_t[0, 0], all_t[0, 2]
    assert along < 0.3 * across, f"ridge: T along {along:.3f} N m should be well below across {across:.3f}"
    assert np.isclose(np.degrees(yaw[0]) % 180, 0.0), f"ridge: best heading {np.degrees(yaw[0])} deg"
    # A ditch where one skid would run: along it that skid drops in (tilt ~9 deg); across
    # it both skids bridge the ditch.
    ditch = lambda x, y: np.where(np.abs(y - 0.25) <= 0.15, -0.08, 0.0)  # noqa: E731
    pts, valid = _site(ditch, noise_m=0.005, seed=3)
    _, yaw, all_t = evaluate_gear(gear, pts, valid)
    along, across = all_t[0, 0], all_t[0, 2]
    want_along = tipping_torque_from_tilt(gear, np.arctan(0.08 / 0.5))
    assert abs(along - want_along) < 0.15 * want_along, f"ditch: T along {along:.3f}, want ~{want_along:.3f}"
    assert across < 0.3 * along, f"ditch: T across {across:.3f} N m should be well below along {along:.3f}"
    # Across (90) or diagonal (45, 135) both bridge; running along it (0, 180) must lose.
    assert not np.isclose(np.degrees(yaw[0]) % 180, 0.0), f"ditch: best heading {np.degrees(yaw[0])} deg"


def test_resting_plane_is_supporting_not_three_highest() -> None:
    """Heights where the plane through the three highest feet would cut below the fourth."""
    gear = GearConfig(kind="legs", leg_half_length_m=0.3, leg_half_width_m=0.3)
    feet = gear.contacts_body[None]  # (1,4,2): (+,+), (+,-), (-,-), (-,+)
    heights = np.array([[[0.05, 0.10, 0.05, 0.01]]])
    tilt = resting_tilt(feet, heights, gear.triples)[0, 0]
    # Diagonal 1-3 is higher at the centre (0.055 m) than diagonal 0-2 (0.05 m), so the gear
    # rests on feet 1, 3 and one of 0 / 2 (equal by symmetry): normal (0.024, -0.03, 0.36).
    want = np.arctan(np.hypot(0.024, 0.03) / 0.36)
    assert abs(tilt - want) < 1e-5, f"tilt {np.degrees(tilt):.3f} deg, want {np.degrees(want):.3f}"
    # The plane through the three highest feet (0, 1, 2) would leave foot 3 above it.
    three_highest = np.arctan(np.hypot(0.05 / 0.6, 0.05 / 0.6))
    assert abs(tilt - three_highest) > np.radians(0.5)


def test_missing_points_fall_back_to_plane() -> None:
    gear = GearConfig()
    pts = np.zeros((1, 5, 3))
    valid = np.zeros((1, 5), dtype=bool)
    n = np.array([[np.sin(np.radians(4.0)), 0.0, np.cos(np.radians(4.0))]])
    torque, _, all_t = evaluate_gear(gear, pts, valid, plane_normal=n)
    want = tipping_torque_from_tilt(gear, np.radians(4.0))
    assert np.allclose(all_t, want, rtol=1e-3), f"fallback torque {all_t}, want {want:.3f}"


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="kind"):
        GearConfig(kind="wheels")
    with pytest.raises(ValueError, match="mass_kg"):
        GearConfig(mass_kg=0)
