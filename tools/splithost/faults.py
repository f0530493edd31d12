"""Faults the rig injects, each with what the system is expected to do about it.

Each function acts on a running `Rig` and returns the time it acted (time.monotonic(), the
clock the observers stamp their events with), so a test can measure the reaction.
"""

from __future__ import annotations

import logging
import signal
import time
from dataclasses import dataclass
from typing import Callable

from .rig import Rig, RigError

log = logging.getLogger(__name__)


def link_down(rig: Rig, link: str = "inter", role: str = "vis") -> float:
    """`ip link set <veth> down` on `role`'s side of `link` (the peer loses carrier too)."""
    t = time.monotonic()
    _set(rig, link, role, False)
    return t


def link_up(rig: Rig, link: str = "inter", role: str = "vis") -> float:
    t = time.monotonic()
    _set(rig, link, role, True)
    return t


def _set(rig: Rig, link: str, role: str, up: bool) -> None:
    from . import netns

    netns.set_link(rig.topo, link, role, up)


def kill(rig: Rig, service: str, sig: int = signal.SIGKILL) -> float:
    """Send `sig` (SIGKILL: no clean-up, the kernel closes its sockets) and reap it."""
    if not rig.running(service):
        raise RigError(f"{service} is not running")
    t = time.monotonic()
    rig.send_signal(service, sig)
    rig.wait_exit(service, 10.0, kill=True)
    log.info("%s killed with %s", service, signal.Signals(sig).name)
    return t


def start(rig: Rig, service: str) -> float:
    t = time.monotonic()
    rig.start(service)
    return t


def restart(rig: Rig, service: str, sig: int = signal.SIGKILL) -> float:
    """Kill `service` (SIGKILL by default: a crash) and start it again at once; returns the start time."""
    if rig.running(service):
        kill(rig, service, sig)
    return start(rig, service)


@dataclass(frozen=True)
class Fault:
    name: str
    apply: Callable[[Rig], float]
    expectation: str


FAULTS: dict[str, Fault] = {f.name: f for f in (
    Fault("link-down", lambda r: link_down(r, "inter", "vis"),
          "vision's session times out (lease 1 s): flight sees vision gone within ~1-2 s and HOLDs "
          "(vision_lost); after mission.vision_lost_timeout_s still gone it climbs and searches again"),
    Fault("link-up", lambda r: link_up(r, "inter", "vis"),
          "vision's client reconnects, its liveliness token reappears (ServiceAlive(vision, True)) and the "
          "mission resumes the phase the hold interrupted"),
    Fault("gcs-down", lambda r: link_down(r, "radio", "gcs"),
          "the ground station stops receiving; onboard nothing changes: the mission goes on, no failsafe"),
    Fault("gcs-up", lambda r: link_up(r, "radio", "gcs"),
          "the ground station reconnects and sees flight/state again"),
    Fault("kill-vision", lambda r: kill(r, "vision"),
          "SIGKILL: the router drops vision's token at once; flight HOLDs within 1 s"),
    Fault("start-vision", lambda r: start(r, "vision"),
          "vision comes up again, its token reappears and the mission resumes"),
    Fault("restart-vision", lambda r: restart(r, "vision"),
          "a crash and a restart: HOLD within 1 s, resume once vision is alive again"),
    Fault("kill-mapping", lambda r: kill(r, "mapping"),
          "flight HOLDs (mapping_lost); after mission.mapping_lost_timeout_s it lands in place or returns "
          "(mission.mapping_lost_action); it never flies FINAL to a site of the lost map"),
    Fault("start-mapping", lambda r: start(r, "mapping"),
          "mapping comes up with an empty map: map snapshots start small and grow, landing sites come from the new map"),
    Fault("restart-mapping", lambda r: restart(r, "mapping"),
          "HOLD (mapping_lost) while it is gone, resume once it is back; the map is rebuilt from scratch"),
)}
