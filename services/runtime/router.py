"""The Zenoh router as a service: an in-process router session (no zenohd binary needed)."""

from __future__ import annotations

from pydantic import Field

from .config import ServiceConfig, ZenohSettings
from .service import Service


def _router_zenoh() -> ZenohSettings:
    return ZenohSettings(mode="router", connect=[], listen=["tcp/127.0.0.1:7447"])


class RouterConfig(ServiceConfig):
    zenoh: ZenohSettings = Field(default_factory=_router_zenoh)


class RouterService(Service):
    name = "router"
    config_class = RouterConfig
    step_timeout_s = 0.5
