"""Small, fast worlds with known features for the simulator's world/sensor/dataset tests."""

from __future__ import annotations

import pytest

from tools.sim.scenario import Scenario, parse_scenario
from tools.sim.world import SimWorld

# feature places in the test world (map frame, metres)
PAD_XY = (8.0, 6.0)
WATER_XY = (-14.0, -12.0)
RAMP_XY = (-12.0, 12.0)
ROUGH_XY = (14.0, -12.0)
TREE_XY = (-2.0, -16.0)
WALKER_PATH = [(0.0, 20.0), (20.0, 20.0)]


def make_test_world_dict(size_m: float = 60.0, seed: int = 11) -> dict:
    """A 60 m world: flat-ish grass, a pad, water, a steep paved ramp, a rough paved patch,
    a tree, a car and a walker."""
    return {
        "name": "test_world",
        "seed": seed,
        "world": {"size_m": size_m, "relief_m": 0.2, "relief_wavelength_m": 40.0, "patch_fraction": 0.0},
        "search": {"radius_m": 28.0},
        "features": [
            {"type": "pad", "center_m": list(PAD_XY), "size_m": [8.0, 8.0]},
            {"type": "water", "center_m": list(WATER_XY), "radius_m": 6.0},
            {"type": "ramp", "center_m": list(RAMP_XY), "size_m": [12.0, 6.0], "slope_deg": 20.0, "class": "paved"},
            {"type": "rough", "center_m": list(ROUGH_XY), "size_m": [8.0, 8.0], "bumps_per_m2": 2.0, "kerbs": 2},
            {"type": "tree", "position_m": list(TREE_XY), "height_m": 9.0, "crown_radius_m": 3.0},
            {"type": "car", "center_m": [20.0, 8.0], "yaw_deg": 30.0},
            {"type": "walker", "path_m": [list(p) for p in WALKER_PATH], "speed_mps": 2.0},
        ],
    }


def flat_world_dict(size_m: float = 60.0, seed: int = 3) -> dict:
    """A perfectly flat, featureless grass world (z = 0 everywhere)."""
    return {"name": "flat", "seed": seed,
            "world": {"size_m": size_m, "relief_m": 0.0, "patch_fraction": 0.0}, "features": []}


@pytest.fixture(scope="session")
def test_scenario() -> Scenario:
    return parse_scenario(make_test_world_dict())


@pytest.fixture(scope="session")
def test_world(test_scenario: Scenario) -> SimWorld:
    return SimWorld(test_scenario)


@pytest.fixture(scope="session")
def flat_world() -> SimWorld:
    return SimWorld(parse_scenario(flat_world_dict()))


@pytest.fixture(scope="session")
def layout() -> dict:
    """Where the test world's features are (map, metres)."""
    return {"pad": PAD_XY, "water": WATER_XY, "ramp": RAMP_XY, "rough": ROUGH_XY, "tree": TREE_XY,
            "walker_path": WALKER_PATH}


@pytest.fixture(scope="session")
def world_dicts():
    """Builders of scenario dicts: (test world, flat world)."""
    return make_test_world_dict, flat_world_dict
