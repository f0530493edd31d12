"""`monitor`: watches every service of a vehicle (liveliness and health) and logs changes.

The terminal status view and the ground station build on the same two subscriptions.
"""

from __future__ import annotations

import logging
import time

from shared_schema.messages import Health

from .bus import Bus
from .config import ServiceConfig
from .liveliness import LivelinessWatcher
from .queues import Fifo
from .service import Service

log = logging.getLogger(__name__)


class MonitorConfig(ServiceConfig):
    pass


class MonitorService(Service):
    name = "monitor"
    config_class = MonitorConfig

    def setup(self, bus: Bus) -> None:
        self.health: dict[str, Health] = {}
        self.events: Fifo[tuple[str, bool]] = Fifo(1000)
        self.health_q: Fifo[Health] = Fifo(1000)
        self.watcher = LivelinessWatcher(bus.session, self.keys, lambda s, up: self.events.put((s, up)))
        bus.subscribe_raw(self.keys.health("*"), Health, self.health_q.put, name="health")

    def step(self, timeout_s: float) -> None:
        ev = self.events.take(timeout_s)
        while ev is not None:
            service, up = ev
            log.info("%s %s", service, "UP" if up else "GONE")
            ev = self.events.take(0)
        for h in self.health_q.drain():
            self.health[h.service] = h

    def table(self) -> list[dict]:
        alive = self.watcher.alive()
        names = sorted(alive | set(self.health))
        now = time.time_ns()
        rows = []
        for n in names:
            h = self.health.get(n)
            rows.append({"service": n, "alive": n in alive, "state": h.state if h else "?",
                         "age_s": (now - h.stamp_ns) / 1e9 if h else None,
                         "drops": sum(h.drops.values()) if h else 0,
                         "last_error": h.last_error if h else None})
        return rows

    def teardown(self) -> None:
        self.watcher.close()
