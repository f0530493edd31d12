"""Service lifecycle shared by every process: session, liveliness, health, signals, systemd.

A service subclasses `Service`, declares its publishers and subscribers in `setup()` and does
one bounded piece of work per `step()`; the base class runs the loop:

    open session -> declare alive token -> setup() -> READY=1 ->
    loop { step(); health at 1 Hz; WATCHDOG=1 } -> teardown() -> close session

SIGINT and SIGTERM end the loop; the session is closed within 2 s.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import sys
import threading
import time
from pathlib import Path
from typing import ClassVar

import zenoh

from shared_schema import Keys
from shared_schema.messages import Health

from .bus import Bus, open_session
from .config import ServiceConfig, write_resolved
from .liveliness import declare_alive
from .memtrace import MemTrace
from .sdnotify import Watchdog, notify
from .stats import Stats

log = logging.getLogger(__name__)

HEALTH_TOPIC_SUFFIX = "health"


class _StderrHandler(logging.StreamHandler):
    """A StreamHandler on whatever sys.stderr is when a record is written, not when the handler
    was made (a replaced or closed stderr, e.g. pytest's per-test capture, made every later log
    line from a bus thread a "Logging error: I/O operation on closed file")."""

    @property
    def stream(self):  # type: ignore[override]
        return sys.stderr

    @stream.setter
    def stream(self, _value) -> None:
        pass


def setup_logging(level: str = "INFO", service: str = "lars") -> None:
    root = logging.getLogger()
    if getattr(root, "_lars_configured", False):
        root.setLevel(level)
        return
    handler = _StderrHandler()
    handler.setFormatter(logging.Formatter(f"%(asctime)s {service}[%(process)d] %(levelname)s %(name)s: %(message)s"))
    root.handlers[:] = [handler]
    root.setLevel(level)
    root._lars_configured = True  # type: ignore[attr-defined]


class Service:
    name: ClassVar[str] = "service"
    config_class: ClassVar[type[ServiceConfig]] = ServiceConfig
    step_timeout_s: ClassVar[float] = 0.1

    def __init__(self, config: ServiceConfig, session: zenoh.Session | None = None,
                 output_dir: str | Path | None = None) -> None:
        self.config = config
        self.keys = Keys(config.vehicle_id)
        self.stats = Stats()
        self.stop_event = threading.Event()
        self._own_session = session is None
        self._session = session
        self._output_dir = Path(output_dir) if output_dir else None
        self.bus: Bus | None = None
        self.started_ns = time.monotonic_ns()
        self.state = "starting"
        self._next_health = 0.0
        self._token = None
        self._health_pub = None

    # ---- to override ----
    def setup(self, bus: Bus) -> None:
        """Declare publishers and subscribers."""

    def step(self, timeout_s: float) -> None:
        """One bounded unit of work; block at most timeout_s waiting for input."""
        self.stop_event.wait(timeout_s)

    def teardown(self) -> None:
        """Release what setup() made (the session is closed by the base class)."""

    def health_state(self) -> str:
        return "ok"

    # ---- lifecycle ----
    def request_stop(self, *_args) -> None:
        self.stop_event.set()

    def install_signal_handlers(self) -> None:
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, self.request_stop)
            signal.signal(signal.SIGTERM, self.request_stop)

    def open(self) -> Bus:
        if self._session is None:
            self._session = open_session(self.config.zenoh)
        self.bus = Bus(self._session, self.keys, self.stats)
        self._health_pub = self._session.declare_publisher(self.keys.health(self.name))
        if self._output_dir is not None:
            write_resolved(self.config, self._output_dir / f"{self.name}.resolved.toml")
        self.setup(self.bus)
        # alive means ready: peers see the token only once setup() has succeeded
        self._token = declare_alive(self._session, self.keys, self.name)
        return self.bus

    def publish_health(self) -> Health:
        counters, drops, last_error = self.stats.snapshot()
        h = Health(stamp_ns=time.time_ns(), service=self.name, state=self.state,
                   uptime_s=(time.monotonic_ns() - self.started_ns) / 1e9, rates_hz=self.stats.rates_hz(),
                   counters=counters, drops=drops, last_error=last_error, pid=os.getpid(), host=socket.gethostname())
        if self._health_pub is not None:
            self._health_pub.put(h.encode())
        return h

    def close(self) -> None:
        self.state = "stopping"
        try:
            self.teardown()
        except Exception:
            log.exception("%s teardown failed", self.name)
        if self.bus is not None:
            self.bus.close()
        for ent in (self._token, self._health_pub):
            try:
                if ent is not None:
                    ent.undeclare()
            except Exception:
                pass
        if self._own_session and self._session is not None:
            self._session.close()
        self._session = None

    def run(self) -> int:
        """Run until stopped. Returns the process exit code."""
        self.install_signal_handlers()
        watchdog = Watchdog()
        try:
            self.open()
        except Exception:
            log.exception("%s failed to start", self.name)
            self.close()
            return 1
        self.state = "ok"
        notify("READY=1")
        log.info("%s up (vehicle %s)", self.name, self.config.vehicle_id)
        self._memtrace = MemTrace.from_env(self.name)
        try:
            while not self.stop_event.is_set():
                try:
                    self.step(self.step_timeout_s)
                except Exception as e:  # a step error is reported, the service goes on
                    self.stats.drop("step_error", repr(e))
                    log.exception("%s step failed", self.name)
                    time.sleep(0.05)
                self.tick_housekeeping(watchdog)
        finally:
            notify("STOPPING=1")
            self.close()
            log.info("%s stopped", self.name)
        return 0

    def tick_housekeeping(self, watchdog: Watchdog) -> None:
        now = time.monotonic()
        if now >= self._next_health:
            self.state = self.health_state()
            try:
                self.publish_health()
            except Exception as e:
                log.warning("health publish failed: %s", e)
            self._next_health = now + self.config.health_period_s
            mt = getattr(self, "_memtrace", None)
            if mt is not None:
                mt.tick(now)
        watchdog.kick()
