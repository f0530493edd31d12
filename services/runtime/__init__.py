"""The shared service runtime: config, Zenoh session, typed bus, lifecycle, health, systemd."""

from .bus import Bus, BusError, Publisher, open_session, zenoh_config
from .config import ConfigError, ServiceConfig, StrictModel, ZenohSettings, load_config, write_resolved
from .liveliness import LivelinessWatcher, declare_alive
from .queues import Cached, Fifo, Latest, StaleDataError
from .service import Service, setup_logging
from .stats import Stats

__all__ = [
    "Bus", "BusError", "Cached", "ConfigError", "Fifo", "Latest", "LivelinessWatcher", "Publisher", "Service",
    "ServiceConfig", "StaleDataError", "Stats", "StrictModel", "ZenohSettings", "declare_alive", "load_config",
    "open_session", "setup_logging", "write_resolved", "zenoh_config",
]
