"""`lars`: one command line for every process of the system.

    lars run vision --config /etc/lars/vision.toml     a service (vision, mapping, flight, monitor, router)
    lars router [--listen tcp/0.0.0.0:7447]            the Zenoh router, in-process
    lars config mapping --config FILE                  validate a config and print it resolved
    lars sim --scenario default --seed 1               the simulator (tools/sim)
    lars sim-dataset ...                               render training data (tools/sim)
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from typing import Callable

from .config import ConfigError, dump_toml, load_config
from .service import Service, setup_logging

log = logging.getLogger(__name__)

# service name -> "module:Class"; imported only when run, so each host needs only its extras
SERVICES: dict[str, str] = {
    "router": "services.runtime.router:RouterService",
    "monitor": "services.runtime.monitor:MonitorService",
    "vision": "services.vision.service:VisionService",
    "mapping": "services.mapping.service:MappingService",
    "flight": "services.flight.service:FlightService",
}

# sub-command -> "module:function(argv) -> int" for tools that live outside services/
TOOLS: dict[str, tuple[str, str]] = {
    "sim": ("tools.sim.runner:main", "the real-time simulator"),
    "sim-dataset": ("tools.sim.dataset:main", "render labelled images and tracking sequences"),
    "survey": ("tools.survey:main", "landing-site search on a point-cloud file"),
    "ground": ("services.ground.server:main", "the ground-station web dashboard"),
    "status": ("services.ground.status:main", "a terminal status view of every service"),
    "demo": ("tools.demo:main", "the closed-loop demo on one machine"),
    "certs": ("tools.certs:main", "make a CA and per-host TLS certificates"),
    "record": ("tools.record:record_main", "record key expressions to MCAP"),
    "replay": ("tools.record:replay_main", "replay an MCAP recording into the bus"),
    "eval-tracker": ("tools.eval_tracker:main", "tracker success/precision against baselines"),
}

HINTS = {
    "vision": "pip install '.[vision]'",
    "mapping": "pip install '.[compute]'",
    "flight": "pip install '.[compute]'",
    "sim": "pip install '.[sim]'",
}


def _load(path: str, what: str) -> Callable:
    mod_name, attr = path.split(":")
    try:
        mod = importlib.import_module(mod_name)
    except ModuleNotFoundError as e:
        if e.name and (e.name == mod_name or mod_name.startswith(e.name + ".")):
            raise SystemExit(f"lars: {what} is not part of this build yet ({mod_name} missing)") from e
        hint = HINTS.get(what, "pip install the matching extra")
        raise SystemExit(f"lars: {what} needs the Python package '{e.name}': {hint}") from e
    return getattr(mod, attr)


def service_class(name: str) -> type[Service]:
    if name not in SERVICES:
        raise SystemExit(f"lars: unknown service {name!r}; choose from {', '.join(SERVICES)}")
    return _load(SERVICES[name], name)


def _cmd_run(args: argparse.Namespace) -> int:
    cls = service_class(args.service)
    try:
        cfg = load_config(args.config, cls.config_class)
    except ConfigError as e:
        log.error("%s", e)
        return 2
    setup_logging(cfg.log_level, args.service)
    return cls(cfg, output_dir=args.write_config).run()


def _cmd_router(args: argparse.Namespace) -> int:
    cls = service_class("router")
    overrides = {"zenoh": {"listen": args.listen}} if args.listen else None
    try:
        cfg = load_config(args.config, cls.config_class, overrides)
    except ConfigError as e:
        log.error("%s", e)
        return 2
    setup_logging(cfg.log_level, "router")
    return cls(cfg).run()


def _cmd_config(args: argparse.Namespace) -> int:
    cls = service_class(args.service)
    try:
        cfg = load_config(args.config, cls.config_class)
    except ConfigError as e:
        sys.stderr.write(f"{e}\n")
        return 2
    sys.stdout.write(dump_toml(cfg.model_dump(mode="json")))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lars", description="Landing-area recognition system for UAVs")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run a service")
    r.add_argument("service", choices=sorted(SERVICES))
    r.add_argument("--config", help="TOML config file (defaults when omitted)")
    r.add_argument("--write-config", metavar="DIR", help="write the resolved config into DIR")
    r.set_defaults(func=_cmd_run)
    ro = sub.add_parser("router", help="run the Zenoh router in-process")
    ro.add_argument("--config")
    ro.add_argument("--listen", action="append", help="endpoint to listen on (repeatable)")
    ro.set_defaults(func=_cmd_router)
    c = sub.add_parser("config", help="validate a service config and print it resolved")
    c.add_argument("service", choices=sorted(SERVICES))
    c.add_argument("--config")
    c.set_defaults(func=_cmd_config)
    for name, (_, help_text) in TOOLS.items():
        t = sub.add_parser(name, help=help_text, add_help=False)
        t.set_defaults(func=None, tool=name)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in TOOLS:
        setup_logging("INFO", argv[0])
        return int(_load(TOOLS[argv[0]][0], argv[0])(argv[1:]) or 0)
    setup_logging("INFO", "lars")
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
