import pytest

from services.runtime.config import ConfigError, ServiceConfig, load_config, write_resolved
from services.runtime.router import RouterConfig


def test_defaults_and_round_trip(tmp_path):
    cfg = load_config(None, ServiceConfig)
    assert cfg.zenoh.mode == "client" and cfg.zenoh.lease_ms == 1000
    p = write_resolved(RouterConfig(vehicle_id="v7"), tmp_path / "router.resolved.toml")
    back = load_config(p, RouterConfig)
    assert back == RouterConfig(vehicle_id="v7")


@pytest.mark.parametrize(
    "text,needle",
    [
        ("vehicl_id = 'x'\n", "unknown key 'vehicl_id'"),
        ("[zenoh]\nlease = 10\n", "unknown key 'zenoh.lease'"),
        ("[zenoh]\nlease_ms = 'fast'\n", "key 'zenoh.lease_ms'"),
        ("[zenoh]\nlease_ms = 5\n", "key 'zenoh.lease_ms'"),
        ("vehicle_id = 'a/b'\n", "key 'vehicle_id'"),
        ("vehicle_id = \n", "not valid TOML"),
    ],
)
def test_bad_config_names_the_key(tmp_path, text, needle):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=needle):
        load_config(p, ServiceConfig)


def test_missing_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="no such config file"):
        load_config(tmp_path / "nope.toml", ServiceConfig)
