"""`make demo`: run the whole system on one machine and report what happened.

Starts an in-process Zenoh router, then every part of the system that this build has
(simulator, vision, mapping, flight) as its own process, exactly as systemd would start
them, watches their liveliness and health, and writes an output folder. Parts that do not
exist yet are named plainly instead of being faked.

    python -m tools.demo [--seconds 20] [--out out/demo]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from services.runtime import LivelinessWatcher, ZenohSettings, open_session, setup_logging
from services.runtime.config import dump_toml
from shared_schema import Keys, decode_as
from shared_schema.messages import Health

log = logging.getLogger("demo")

# (name, module that must exist, command after `lars`)
PARTS = [
    ("sim", "tools.sim.runner", ["sim", "--scenario", "default", "--seed", "1"]),
    ("vision", "services.vision.service", ["run", "vision"]),
    ("mapping", "services.mapping.service", ["run", "mapping"]),
    ("flight", "services.flight.service", ["run", "flight"]),
]


def _exists(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:
        return False


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=15.0, help="how long to watch the running system")
    p.add_argument("--out", default="out/demo", help="output folder")
    p.add_argument("--vehicle", default="uav1")
    args = p.parse_args(argv)
    setup_logging("INFO", "demo")
    out = Path(args.out)
    (out / "logs").mkdir(parents=True, exist_ok=True)
    (out / "config").mkdir(parents=True, exist_ok=True)
    keys = Keys(args.vehicle)
    endpoint = f"tcp/127.0.0.1:{_free_port()}"

    present = [(n, mod, cmd) for n, mod, cmd in PARTS if _exists(mod)]
    missing = [n for n, mod, _ in PARTS if not _exists(mod)]
    log.info("parts in this build: %s", ", ".join(n for n, _, _ in present) or "none")
    if missing:
        log.info("not built yet (the closed loop needs them): %s", ", ".join(missing))

    router = open_session(ZenohSettings(mode="router", connect=[], listen=[endpoint]))
    procs: dict[str, subprocess.Popen] = {}
    health: dict[str, Health] = {}
    try:
        watcher = LivelinessWatcher(router, keys)
        router.declare_subscriber(keys.health("*"), lambda s: health.__setitem__(
            str(s.key_expr).rsplit("/", 1)[-1], decode_as(Health, s.payload.to_bytes())))
        env = dict(os.environ)
        for name, _, cmd in [("monitor", "", ["run", "monitor"])] + present:
            cfg = out / "config" / f"{name}.toml"
            cfg.write_text(dump_toml({"vehicle_id": args.vehicle, "zenoh": {"connect": [endpoint]}}))
            full = [sys.executable, "-m", "services.runtime.cli", *cmd]
            if cmd[0] == "run":
                full += ["--config", str(cfg), "--write-config", str(out / "config")]
            logf = open(out / "logs" / f"{name}.log", "w")  # noqa: SIM115 - closed with the process
            procs[name] = subprocess.Popen(full, env=env, stdout=logf, stderr=subprocess.STDOUT)
            log.info("started %s (pid %d)", name, procs[name].pid)
        t_end = time.monotonic() + args.seconds
        seen: set[str] = set()
        while time.monotonic() < t_end:
            alive = watcher.alive()
            for s in sorted(alive - seen):
                log.info("%s is up", s)
            for s in sorted(seen - alive):
                log.warning("%s went away", s)
            seen = alive
            for name, pr in procs.items():
                if pr.poll() is not None and name not in getattr(main, "_reported", set()):
                    log.error("%s exited with code %s (see %s)", name, pr.returncode, out / "logs" / f"{name}.log")
                    main._reported = getattr(main, "_reported", set()) | {name}  # type: ignore[attr-defined]
            time.sleep(0.5)
        summary = {
            "parts_running": sorted(seen),
            "parts_missing": missing,
            "health": {k: {"state": h.state, "uptime_s": round(h.uptime_s, 1), "drops": h.drops,
                           "rates_hz": h.rates_hz} for k, h in health.items()},
            "result": "closed loop not available yet" if missing else "see flight log",
        }
        (out / "summary.json").write_text(json.dumps(summary, indent=2))
        log.info("services seen alive: %s", ", ".join(sorted(seen)) or "none")
        for k, h in sorted(health.items()):
            log.info("health %-8s %s, up %.1f s, drops %s", k, h.state, h.uptime_s, h.drops or "none")
        if missing:
            log.info("RESULT: no landing was flown: %s not built yet. Summary in %s", ", ".join(missing),
                     out / "summary.json")
        watcher.close()
        return 0
    finally:
        for pr in procs.values():
            if pr.poll() is None:
                pr.send_signal(signal.SIGINT)
        for pr in procs.values():
            try:
                pr.wait(timeout=5)
            except subprocess.TimeoutExpired:
                pr.kill()
        router.close()


if __name__ == "__main__":
    raise SystemExit(main())
