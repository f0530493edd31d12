"""A bus observer for the rig: runs inside one namespace and appends what it sees to a JSON-lines file.

    python -m tools.splithost.observe --zenoh-config ground-client.json5 --vehicle uav1 --out gcs.jsonl

One line per event, each with `t` (time.monotonic() of this machine: namespaces share the
clock, so the rig compares it with the times it injected faults) and `kind`:
`state` (every flight/state), `alive` (liveliness tokens appearing/going), `map`
(mapping/map: stamp, point count), `sites` (mapping/landing_sites: stamp, map stamp, count),
`telemetry` (at most 2 Hz: position, armed, in_air), `touchdown` (sim/touchdown, the
simulator's truth: only the rig's evaluation reads it), `health` (service, state, pid, at most
1 Hz per service) and `ready` once its subscribers are declared. It only listens; it never
puts anything on the bus.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import threading
import time
from pathlib import Path

log = logging.getLogger(__name__)


class JsonLines:
    """Thread-safe appender; each line is flushed at once so a reader sees it."""

    def __init__(self, path: Path) -> None:
        self._f = open(path, "a", buffering=1)  # noqa: SIM115 - closed in close()
        self._lock = threading.Lock()

    def write(self, kind: str, **fields) -> None:
        line = json.dumps({"t": time.monotonic(), "kind": kind, **fields})
        with self._lock:
            self._f.write(line + "\n")

    def close(self) -> None:
        with self._lock:
            self._f.close()


def observe(settings, vehicle_id: str, out: Path, stop: threading.Event) -> None:
    from services.runtime import LivelinessWatcher, open_session
    from shared_schema import Keys, decode_as
    from shared_schema import messages as msg
    from shared_schema.keys import FLIGHT_STATE, FLIGHT_TELEMETRY, MAPPING_MAP, MAPPING_SITES, SIM_TOUCHDOWN

    keys = Keys(vehicle_id)
    w = JsonLines(out)
    last: dict[str, float] = {}

    def every(name: str, period_s: float) -> bool:
        now = time.monotonic()
        if now - last.get(name, 0.0) < period_s:
            return False
        last[name] = now
        return True

    def sub(session, key: str, cls, fn):
        def cb(sample):
            try:
                m = decode_as(cls, sample.payload.to_bytes())
            except Exception as e:  # the observer records, it never breaks on one sample
                w.write("bad_sample", key=str(sample.key_expr), error=str(e))
                return
            fn(m)

        return session.declare_subscriber(key, cb)

    session = open_session(settings, retry_s=30.0)
    try:
        subs = [
            sub(session, keys.topic(FLIGHT_STATE), msg.FlightState, lambda m: w.write(
                "state", stamp_ns=m.stamp_ns, phase=m.phase, previous=m.previous_phase, reason=m.reason,
                phase_time_s=m.phase_time_s, mission_time_s=m.mission_time_s,
                target=None if m.target_m is None else [float(v) for v in m.target_m])),
            sub(session, keys.topic(FLIGHT_TELEMETRY), msg.Telemetry, lambda m: every("tel", 0.5) and w.write(
                "telemetry", stamp_ns=m.stamp_ns, position=[float(v) for v in m.position_m], armed=m.armed,
                in_air=m.in_air)),
            sub(session, keys.topic(MAPPING_MAP), msg.MapSnapshot, lambda m: w.write(
                "map", stamp_ns=m.stamp_ns, n_points=int(len(m.points)))),
            sub(session, keys.topic(MAPPING_SITES), msg.LandingSites, lambda m: w.write(
                "sites", stamp_ns=m.stamp_ns, map_stamp_ns=m.map_stamp_ns, n_sites=len(m.sites),
                n_map_points=m.n_map_points, no_site_reason=m.no_site_reason,
                rejected={k: int(v) for k, v in m.rejected.items() if v})),
            sub(session, keys.topic(SIM_TOUCHDOWN), msg.SimTouchdown, lambda m: w.write(
                "touchdown", position=[float(v) for v in m.position_m], safe=bool(m.safe), reason=m.reason,
                vertical_speed_mps=float(m.vertical_speed_mps))),
            sub(session, keys.health("*"), msg.Health, lambda m: every(f"h:{m.service}", 1.0) and w.write(
                "health", service=m.service, state=m.state, pid=m.pid, uptime_s=m.uptime_s)),
        ]
        watcher = LivelinessWatcher(session, keys, lambda s, up: w.write("alive", service=s, up=up))
        w.write("ready")
        log.info("observing %s into %s", keys.prefix, out)
        stop.wait()
        watcher.close()
        for s in subs:
            s.undeclare()
    finally:
        session.close()
        w.close()


def main(argv: list[str] | None = None) -> int:
    from services.runtime import ZenohSettings
    from services.runtime.service import setup_logging

    p = argparse.ArgumentParser(prog="python -m tools.splithost.observe", description=__doc__.splitlines()[0])
    p.add_argument("--zenoh-config", required=True, help="Zenoh JSON5 client config")
    p.add_argument("--vehicle", default="uav1")
    p.add_argument("--out", required=True, help="JSON-lines file to append to")
    args = p.parse_args(argv)
    setup_logging("INFO", "observe")
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    observe(ZenohSettings(config_file=args.zenoh_config), args.vehicle, Path(args.out), stop)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
