"""The shipped Zenoh configs parse, keep scouting off, and a router started from its file serves clients."""

import json
import re
import time
from pathlib import Path

import pytest
import zenoh

from services.runtime import Bus, Fifo, ZenohSettings, open_session
from shared_schema import Keys
from shared_schema.keys import FLIGHT_STATE
from shared_schema.messages import FlightState

DEPLOY = Path(__file__).resolve().parents[3] / "deploy" / "zenoh"
FILES = sorted(DEPLOY.glob("*.json5")) + sorted((DEPLOY / "secure").glob("*.json5"))


@pytest.mark.parametrize("path", FILES, ids=[str(p.relative_to(DEPLOY)) for p in FILES])
def test_config_parses_with_multicast_off(path):
    cfg = zenoh.Config.from_file(str(path))
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("transport/link/tx/lease")) <= 3000
    # Zenoh's own default is on; ours is off (services/runtime/config.py ZenohSettings.shared_memory)
    assert json.loads(cfg.get_json("transport/shared_memory/enabled")) is False


def test_inline_settings_turn_zenoh_shared_memory_off_unless_asked():
    from services.runtime.bus import zenoh_config

    assert json.loads(zenoh.Config().get_json("transport/shared_memory/enabled")) is True, "Zenoh's default changed"
    assert json.loads(zenoh_config(ZenohSettings()).get_json("transport/shared_memory/enabled")) is False
    assert json.loads(zenoh_config(ZenohSettings(shared_memory=True)).get_json("transport/shared_memory/enabled")) is True


def test_router_file_with_loopback_port(tmp_path):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    text = (DEPLOY / "router.json5").read_text()
    text = re.sub(r"tcp/0\.0\.0\.0:7447", f"tcp/127.0.0.1:{port}", text)
    f = tmp_path / "router.json5"
    f.write_text(text)
    router = open_session(ZenohSettings(config_file=str(f)))
    try:
        client = ZenohSettings(mode="client", connect=[f"tcp/127.0.0.1:{port}"])
        with open_session(client) as a, open_session(client) as b:
            keys = Keys("d1")
            got = Fifo()
            Bus(b, keys).subscribe(FLIGHT_STATE, got.put)
            pub = Bus(a, keys).publisher(FLIGHT_STATE)
            time.sleep(0.3)
            pub.put(FlightState(1, "SEARCH", None, "test", 0.0, 0.0, None))
            msg = got.take(5.0)
            assert msg is not None and msg.phase == "SEARCH"
    finally:
        router.close()
