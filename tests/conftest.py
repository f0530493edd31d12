"""Shared test setup: tests/ on sys.path for the `support` helpers, a free-port helper, a router fixture."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent
REPO = TESTS.parent
if str(TESTS) not in sys.path:
    sys.path.insert(0, str(TESTS))


from support.net import free_port  # noqa: E402  (tests/ is on sys.path from here on)


@pytest.fixture
def router_endpoint():
    """A real in-process Zenoh router on a free loopback port; yields its endpoint."""
    from services.runtime import ZenohSettings, open_session

    ep = f"tcp/127.0.0.1:{free_port()}"
    session = open_session(ZenohSettings(mode="router", connect=[], listen=[ep]))
    try:
        yield ep
    finally:
        session.close()


@pytest.fixture
def client_settings(router_endpoint):
    from services.runtime import ZenohSettings

    return ZenohSettings(mode="client", connect=[router_endpoint])


@pytest.fixture
def subprocess_env():
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env.pop("NOTIFY_SOCKET", None)
    env.pop("WATCHDOG_USEC", None)
    return env
