"""Counters, drop counts and message rates of one service, read by its health report."""

from __future__ import annotations

import logging
import threading
import time
from collections import defaultdict, deque
from collections.abc import Callable, Mapping

log = logging.getLogger(__name__)


class Stats:
    """Thread-safe counters. `drop(kind, ...)` counts and logs the first of each kind."""

    def __init__(self, rate_window_s: float = 2.0) -> None:
        self._lock = threading.Lock()
        self.counters: dict[str, int] = defaultdict(int)
        self.drops: dict[str, int] = defaultdict(int)
        self._events: dict[str, deque[float]] = defaultdict(deque)
        self._window = rate_window_s
        self.last_error: str | None = None

    def count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self.counters[name] += n

    def count_new(self, prefix: str, totals: Mapping[str, int], seen: dict[str, int],
                  is_drop: Callable[[str], bool] | None = None) -> None:
        """Running totals a core keeps by name, into counters ``prefix + name``: what each grew
        by since ``seen`` (updated in place); names ``is_drop`` picks go to the drops instead."""
        for k, v in list(totals.items()):
            d = int(v) - seen.get(k, 0)
            if d > 0:
                if is_drop is not None and is_drop(k):
                    self.drop(prefix + k, n=d)
                else:
                    self.count(prefix + k, d)
            seen[k] = int(v)

    def set(self, name: str, value: int) -> None:
        """A gauge: the counter `name` is `value` now (a size, not a count of events)."""
        with self._lock:
            self.counters[name] = int(value)

    def tick(self, topic: str) -> None:
        """One message on `topic` (sent or received); feeds rates_hz()."""
        now = time.monotonic()
        with self._lock:
            q = self._events[topic]
            q.append(now)
            while q and now - q[0] > self._window:
                q.popleft()

    def drop(self, kind: str, detail: str = "", n: int = 1) -> None:
        with self._lock:
            first = self.drops[kind] == 0
            self.drops[kind] += n
            if detail:
                self.last_error = f"{kind}: {detail}"
        if first:
            log.warning("dropped %s%s (logged once per kind; see health drops)", kind, f": {detail}" if detail else "")

    def error(self, text: str) -> None:
        with self._lock:
            self.last_error = text

    def rates_hz(self) -> dict[str, float]:
        now = time.monotonic()
        out = {}
        with self._lock:
            for topic, q in self._events.items():
                while q and now - q[0] > self._window:
                    q.popleft()
                out[topic] = len(q) / self._window
        return out

    def snapshot(self) -> tuple[dict[str, int], dict[str, int], str | None]:
        with self._lock:
            return dict(self.counters), dict(self.drops), self.last_error
