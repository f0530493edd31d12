"""Where a service's Python memory grows: an opt-in tracemalloc log for soak and field debugging.

    LARS_TRACEMALLOC=60            every service logs its top allocation growth every 60 s
    LARS_TRACEMALLOC=vision:30     only the vision service, every 30 s (names comma-separated)

Each report lists the source lines whose allocations grew most since the previous report (numpy
arrays are traced; native allocations of onnxruntime, Zenoh or OpenCV are not, so a resident
growth that does not show here is native). Tracing slows allocation: for diagnosis only.
"""

from __future__ import annotations

import logging
import os
import time
import tracemalloc

log = logging.getLogger(__name__)

ENV = "LARS_TRACEMALLOC"


def parse(value: str | None, service: str) -> float | None:
    """The report period (s) for `service` from the variable's value; None: not traced."""
    if not value:
        return None
    names, _, period = value.rpartition(":")
    if names and service not in {n.strip() for n in names.split(",")}:
        return None
    try:
        p = float(period)
    except ValueError:
        log.warning("%s=%r: expected [SERVICE,...:]PERIOD_S; not tracing", ENV, value)
        return None
    if not p > 0:
        log.warning("%s=%r: the period must be > 0; not tracing", ENV, value)
        return None
    return p


class MemTrace:
    """Started by the service loop when the variable names this service; `tick()` reports."""

    def __init__(self, service: str, period_s: float, top: int = 10, frames: int = 4) -> None:
        self.service, self.period_s, self.top = service, period_s, top
        if not tracemalloc.is_tracing():
            tracemalloc.start(frames)
        self._prev = tracemalloc.take_snapshot()
        self._next = time.monotonic() + period_s
        log.warning("%s: tracemalloc on (%s), reporting every %.0f s", service, ENV, period_s)

    @classmethod
    def from_env(cls, service: str) -> MemTrace | None:
        p = parse(os.environ.get(ENV), service)
        return None if p is None else cls(service, p)

    def tick(self, now: float | None = None) -> list[tracemalloc.StatisticDiff] | None:
        now = time.monotonic() if now is None else now
        if now < self._next:
            return None
        self._next = now + self.period_s
        snap = tracemalloc.take_snapshot().filter_traces([tracemalloc.Filter(False, tracemalloc.__file__)])
        diffs = snap.compare_to(self._prev, "traceback")[: self.top]
        self._prev = snap
        traced, peak = tracemalloc.get_traced_memory()
        log.info("%s: traced %.1f MB (peak %.1f MB); growth since the last report:", self.service, traced / 1e6,
                 peak / 1e6)
        for d in diffs:
            where = " <- ".join(f"{f.filename}:{f.lineno}" for f in d.traceback[:3])
            log.info("  %+9.1f kB in %6d blocks (%+d): %s", d.size_diff / 1e3, d.count, d.count_diff, where)
        return diffs

