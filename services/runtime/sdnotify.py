"""systemd notification (sd_notify) over NOTIFY_SOCKET, without a library.

READY=1 once the session is up; WATCHDOG=1 from the service's main loop (no pinger thread,
so a stuck loop is caught) when systemd set WATCHDOG_USEC for this process.
"""

from __future__ import annotations

import logging
import os
import socket

log = logging.getLogger(__name__)


def notify(state: str) -> bool:
    """Send one state string (e.g. 'READY=1'); False when not run under systemd."""
    addr = os.environ.get("NOTIFY_SOCKET")
    if not addr:
        return False
    if addr.startswith("@"):
        addr = "\0" + addr[1:]
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as s:
            s.connect(addr)
            s.sendall(state.encode())
        return True
    except OSError as e:
        log.warning("sd_notify %r failed: %s", state, e)
        return False


def watchdog_period_s() -> float | None:
    """Half the systemd watchdog timeout, or None when no watchdog applies to this process."""
    usec = os.environ.get("WATCHDOG_USEC")
    pid = os.environ.get("WATCHDOG_PID")
    if not usec:
        return None
    if pid and pid.isdigit() and int(pid) != os.getpid():
        return None
    try:
        v = int(usec)
    except ValueError:
        log.warning("ignoring malformed WATCHDOG_USEC=%r", usec)
        return None
    return v / 2e6 if v > 0 else None


class Watchdog:
    """Call `kick()` from the main loop; it sends WATCHDOG=1 at most every half-period."""

    def __init__(self, clock=None) -> None:
        import time

        self._clock = clock or time.monotonic
        self.period_s = watchdog_period_s()
        self._last = float("-inf")
        self.sent = 0

    def kick(self) -> None:
        if self.period_s is None:
            return
        now = self._clock()
        if now - self._last >= self.period_s:
            if notify("WATCHDOG=1"):
                self.sent += 1
            self._last = now
