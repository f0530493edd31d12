"""Liveliness: each service declares `alive/<service>`; a watcher reports peers coming and going.

With the default lease (1000 ms, keep-alive every 250 ms) a peer whose host or link dies is
declared gone within about 1 s; a killed process closes its TCP socket and the router drops
its token at once. Either way the watcher sees the DELETE well inside 2 s.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Callable

import zenoh

from shared_schema import Keys

log = logging.getLogger(__name__)


def declare_alive(session: zenoh.Session, keys: Keys, service: str) -> zenoh.LivelinessToken:
    return session.liveliness().declare_token(keys.alive(service))


class LivelinessWatcher:
    """Tracks which services of a vehicle are alive. `on_change(service, alive)` runs on
    Zenoh's thread and must not block. `ground_stations=True` watches the ground stations'
    tokens (`gcs/alive/<station>`) instead of the services'."""

    def __init__(self, session: zenoh.Session, keys: Keys,
                 on_change: Callable[[str, bool], None] | None = None, ground_stations: bool = False) -> None:
        self._keys = keys
        self._name_of = keys.station_of_gcs_alive_key if ground_stations else keys.service_of_alive_key
        self._what = "ground station" if ground_stations else "service"
        self._cv = threading.Condition()
        self._alive: dict[str, float] = {}
        self._on_change = on_change
        self.events: list[tuple[float, str, bool]] = []
        key = keys.gcs_alive("*") if ground_stations else keys.alive("*")
        self._sub = session.liveliness().declare_subscriber(key, self._on_sample, history=True)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        service = self._name_of(str(sample.key_expr))
        if service is None:
            return
        up = sample.kind == zenoh.SampleKind.PUT
        now = time.monotonic()
        with self._cv:
            if up:
                self._alive[service] = now
            else:
                self._alive.pop(service, None)
            self.events.append((now, service, up))
            self._cv.notify_all()
        log.info("%s %s %s", self._what, service, "appeared" if up else "gone")
        if self._on_change is not None:
            try:
                self._on_change(service, up)
            except Exception:
                log.exception("liveliness callback failed")

    def alive(self) -> set[str]:
        with self._cv:
            return set(self._alive)

    def is_alive(self, service: str) -> bool:
        with self._cv:
            return service in self._alive

    def wait_for(self, service: str, alive: bool = True, timeout_s: float = 5.0) -> bool:
        with self._cv:
            return self._cv.wait_for(lambda: (service in self._alive) == alive, timeout_s)

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:
            pass
