"""Hand-off from Zenoh's callback threads to a service's own thread.

`Latest` keeps only the newest item (real-time inputs: frames, sweeps, poses) and counts what
it overwrote; `Fifo` keeps a bounded backlog (commands, IMU) and counts what overflowed.
Neither ever blocks the producer.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Generic, TypeVar

T = TypeVar("T")


class Latest(Generic[T]):
    def __init__(self) -> None:
        self._cv = threading.Condition()
        self._item: T | None = None
        self._has = False
        self.dropped = 0  # items overwritten before anyone took them
        self.received = 0

    def put(self, item: T) -> None:
        with self._cv:
            if self._has:
                self.dropped += 1
            self._item, self._has = item, True
            self.received += 1
            self._cv.notify()

    def take(self, timeout_s: float | None = None) -> T | None:
        """The newest item, or None after timeout_s."""
        with self._cv:
            if not self._has and not self._cv.wait_for(lambda: self._has, timeout_s):
                return None
            item, self._item, self._has = self._item, None, False
            return item

    def peek(self) -> T | None:
        with self._cv:
            return self._item if self._has else None


class Fifo(Generic[T]):
    def __init__(self, maxlen: int = 1000) -> None:
        self._cv = threading.Condition()
        self._q: deque[T] = deque()
        self._maxlen = maxlen
        self.dropped = 0
        self.received = 0

    def put(self, item: T) -> None:
        with self._cv:
            if len(self._q) >= self._maxlen:
                self._q.popleft()
                self.dropped += 1
            self._q.append(item)
            self.received += 1
            self._cv.notify()

    def take(self, timeout_s: float | None = None) -> T | None:
        with self._cv:
            if not self._q and not self._cv.wait_for(lambda: bool(self._q), timeout_s):
                return None
            return self._q.popleft()

    def drain(self) -> list[T]:
        with self._cv:
            items = list(self._q)
            self._q.clear()
            return items

    def __len__(self) -> int:
        with self._cv:
            return len(self._q)


class Cached(Generic[T]):
    """The last value seen with its arrival time; `latest(max_age_ns)` raises rather than hand back stale data."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._item: T | None = None
        self._t_ns = 0

    def put(self, item: T) -> None:
        with self._lock:
            self._item, self._t_ns = item, time.monotonic_ns()

    def latest(self, max_age_ns: int | None = None) -> T:
        with self._lock:
            if self._item is None:
                raise StaleDataError("nothing received yet")
            age = time.monotonic_ns() - self._t_ns
            if max_age_ns is not None and age > max_age_ns:
                raise StaleDataError(f"last value is {age / 1e9:.2f} s old (limit {max_age_ns / 1e9:.2f} s)")
            return self._item

    def get(self, max_age_ns: int | None = None) -> T | None:
        try:
            return self.latest(max_age_ns)
        except StaleDataError:
            return None


class StaleDataError(RuntimeError):
    """The newest data is older than the caller allows (or there is none)."""
