"""deploy/config/*.toml: each example loads with its service's own config class (unknown keys are
rejected there), and names the Zenoh file install.sh puts next to it."""

from __future__ import annotations

from pathlib import Path

import pytest

from services.runtime import load_config

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
ZENOH_FILE = {"router": "router", "mapping": "compute-client", "flight": "compute-client",
              "vision": "vision-client", "monitor": "ground"}


@pytest.mark.parametrize("name", sorted(ZENOH_FILE))
def test_example_config_loads_with_its_service(name):
    from services.runtime.cli import service_class

    try:
        cls = service_class(name)
    except SystemExit as e:  # the service (or its extra) is not part of this build yet
        pytest.skip(str(e))
    cfg = load_config(DEPLOY / "config" / f"{name}.toml", cls.config_class)
    assert cfg.zenoh.config_file == f"/etc/lars/zenoh/{ZENOH_FILE[name]}.json5"
    assert cfg.vehicle_id == "uav1"
