"""Fixtures for the split-host rig: skip without network namespaces; rig options for the tests."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# A mission that stays airborne in SEARCH: no candidate is ever big enough, the search pattern
# is long (slow legs), failsafe timeouts are set per test.
SEARCH_ONLY_MISSION = {
    "takeoff_alt_m": 3.0, "search_alt_m": 6.0, "map_alt_m": 4.0, "map_min_alt_m": 3.0,
    "candidate_min_area_m2": 1e9, "candidate_min_area_px": 10**9,
    "search_extent_m": 24.0, "search_leg_m": 8.0, "max_xy_speed_m_s": 1.0,
}

SMALL_WORLD = """name = "splithost"
description = "small world for the split-host rig tests: a paved pad beside the start, grass around"
seed = 3

[world]
size_m = 80.0
resolution_m = 0.5
base_class = "grass"
relief_m = 0.2
relief_wavelength_m = 40.0
patch_fraction = 0.0

[camera]
width = 160
height = 96
rate_hz = 2.0

[lidar]
n_beams = 24
n_columns = 450
rate_hz = 5.0

[[features]]
type = "pad"
center_m = [5.0, 3.0]
size_m = [14.0, 14.0]
"""


@pytest.fixture(scope="session")
def netns_ok():
    """Skip (with the reason) where this process cannot make network namespaces."""
    from tools.splithost import netns

    ok, why = netns.available()
    if not ok:
        pytest.skip(f"split-host rig needs network namespaces: {why}")
    return True


@pytest.fixture(scope="session")
def toy_model(tmp_path_factory) -> Path:
    """The shipped segmentation model if there is one, else the rule-based toy model (96x160)."""
    from tools.splithost.rig import MODELS

    shipped = MODELS / "fastscnn_sim.onnx"
    if shipped.is_file():
        return shipped
    from support.toy_models import bright_is_paved_model

    return bright_is_paved_model(tmp_path_factory.mktemp("models") / "toy_bright.onnx", 96, 160)


@pytest.fixture
def rig_options(tmp_path, toy_model):
    """RigOptions factory: a per-test namespace prefix (lars-t<pid>), the toy model, no tracker,
    one onnxruntime/BLAS thread per process (CPU is scarce)."""
    from tools.splithost.rig import RigOptions

    def make(mission: dict | None = None, **kw) -> RigOptions:
        vision = {"segmentation": {"model": str(toy_model), "intra_op_threads": 1},
                  "tracker": {"enabled": False}, "preview": {"rate_hz": 0.0}}
        kw.setdefault("vehicle", "standalone")
        kw.setdefault("observers", ("cmp",))
        return RigOptions(run_dir=tmp_path / "rig", prefix=f"lars-t{os.getpid()}",
                          mission={**SEARCH_ONLY_MISSION, **(mission or {})}, vision=vision,
                          env={"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}, **kw)

    return make


@pytest.fixture
def small_world(tmp_path) -> Path:
    p = tmp_path / "small_world.toml"
    p.write_text(SMALL_WORLD)
    return p
