"""`python -m tools.splithost`: the split-host rig from a shell (as root, Linux).

    up        make the namespaces, start the router, simulator and services in them; print where
              the logs are. Everything keeps running until `down`.
    down      stop everything and delete the namespaces.
    fault N   inject a fault into the running rig (`fault list` names them with what to expect).
    status    what runs where, link states, the last flight phase.
    run-loop  one closed-loop landing across the namespaces (needs the trained models).

Links are the secure deploy configs (deploy/zenoh/secure: mutual TLS, the router's access
control by certificate) with a CA and host certificates made for the run; `--plain` uses the
plain-TCP ones. State lives in the run folder (`--run-dir`, default out/splithost): rig.json,
logs/, events/, config/, zenoh/ (the deploy configs adapted to the rig's addresses) and tls/.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import time
from pathlib import Path
from typing import Any

from . import netns
from .faults import FAULTS
from .rig import MODELS, REPO, Rig, RigError, RigOptions, missing_models

log = logging.getLogger(__name__)

DEFAULT_RUN = REPO / "out" / "splithost"


def _out(text: str = "") -> None:
    sys.stdout.write(text + "\n")
    sys.stdout.flush()


def _kv(items: list[str]) -> dict[str, Any]:
    """KEY=VALUE pairs, values parsed as JSON where they can be (numbers, true/false)."""
    out: dict[str, Any] = {}
    for it in items:
        k, sep, v = it.partition("=")
        if not sep:
            raise SystemExit(f"splithost: {it!r} is not KEY=VALUE")
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    return out


def _models_message(missing: list[Path]) -> str:
    names = ", ".join(str(p.relative_to(REPO) if p.is_relative_to(REPO) else p) for p in missing)
    return (f"splithost: model file(s) missing: {names}. Train them first (README.md, 'Models': "
            "tools.train.seg_train / track_train, then seg_eval --update-model)")


def _options(args: argparse.Namespace) -> RigOptions:
    vision: dict[str, Any] = {"preview": {"rate_hz": 1.0}}
    if args.vision_model:
        vision["segmentation"] = {"model": str(Path(args.vision_model).resolve())}
    trackers = [MODELS / "siammask_template.onnx", MODELS / "siammask_search.onnx"]
    if args.no_tracker or not all(p.is_file() for p in trackers):
        if not args.no_tracker:
            _out("note: tracker models missing, tracker disabled (vision tracker.enabled = false)")
        vision["tracker"] = {"enabled": False}
    return RigOptions(run_dir=Path(args.run_dir).resolve(), vehicle=args.vehicle, scenario=args.scenario,
                      seed=args.seed, mission=_kv(args.mission), vision=vision, dashboard=args.dashboard,
                      secure=not args.plain, ground_role=args.ground_role)


def _print_where(rig: Rig) -> None:
    t = rig.topo
    py = rig.opts.python
    _out(f"rig up: {', '.join(t.namespaces)}")
    for ln in t.links:
        _out(f"  {ln.name}: {t.ns(ln.a)} {ln.a_addr} ({ln.a_if}) <-> {t.ns(ln.b)} {ln.b_addr} ({ln.b_if})")
    for n, p in rig.procs.items():
        _out(f"  {n:<13} {p.ns:<10} pid {p.pid}  log {p.log}")
    _out(f"logs:    {rig.run_dir / 'logs'}")
    _out(f"events:  {rig.run_dir / 'events'} (what the observers saw, JSON lines)")
    _out(f"configs: {rig.run_dir / 'config'}, {rig.run_dir / 'zenoh'}")
    _out("watch:   ip netns exec " + f"{t.ns('gcs')} {py} -m services.runtime.cli status --zenoh-config "
         f"{rig.configs['zenoh-ground']}")
    _out(f"faults:  python -m tools.splithost fault list --run-dir {rig.run_dir}")
    _out(f"stop:    python -m tools.splithost down --run-dir {rig.run_dir}")


def cmd_up(args: argparse.Namespace) -> int:
    opts = _options(args)
    seg = Path(opts.vision.get("segmentation", {}).get("model", MODELS / "fastscnn_sim.onnx"))
    if not seg.is_file():
        _out(_models_message([seg]) + "; or pass --vision-model FILE")
        return 2
    rig = Rig(opts)
    try:
        rig.up(wait_s=args.wait)
    except (RigError, netns.NetnsError) as e:
        _out(f"splithost: {e}")
        rig.down()
        return 1
    _print_where(rig)
    return 0


def cmd_down(args: argparse.Namespace) -> int:
    run = Path(args.run_dir).resolve()
    try:
        rig = Rig.load(run)
    except RigError:
        rig = Rig(RigOptions(run_dir=run))  # no state: at least the namespaces go
    rig.down()
    _out(f"rig down: {', '.join(rig.topo.namespaces)} deleted")
    return 0


def cmd_fault(args: argparse.Namespace) -> int:
    if args.name == "list":
        for f in FAULTS.values():
            _out(f"{f.name:<16} {f.expectation}")
        return 0
    fault = FAULTS.get(args.name)
    if fault is None:
        _out(f"splithost: unknown fault {args.name!r}; choose from: list, {', '.join(FAULTS)}")
        return 2
    try:
        rig = Rig.load(Path(args.run_dir).resolve())
        fault.apply(rig)
    except (RigError, netns.NetnsError) as e:
        _out(f"splithost: {e}")
        return 1
    _out(f"{fault.name}: done. Expect: {fault.expectation}")
    return 0


def cmd_status(args: argparse.Namespace) -> int:
    try:
        rig = Rig.load(Path(args.run_dir).resolve())
    except RigError as e:
        _out(f"splithost: {e}")
        return 1
    present = set(netns.list_namespaces())
    for ns in rig.topo.namespaces:
        _out(f"{ns}: {'present' if ns in present else 'MISSING'}")
    if all(ns in present for ns in rig.topo.namespaces):
        for ln in rig.topo.links:
            states = [f"{rig.topo.ns(r)}:{netns.link_state(rig.topo, ln.name, r)}"
                      for r in (ln.a, ln.b)]
            _out(f"link {ln.name}: {' '.join(states)}")
    for n, p in rig.procs.items():
        _out(f"{n:<13} {'running' if rig.running(n) else 'stopped'} (pid {p.pid}, starts {p.starts})")
    st = rig.events["cmp"].last_state()
    if st:
        _out(f"flight: {st['phase']} ({st['reason']}), mission time {st['mission_time_s']:.0f} s")
    return 0


def cmd_run_loop(args: argparse.Namespace) -> int:
    """One closed loop with each service in its own namespace; like tools.closed_loop, watched
    from the compute host's observer, ended by DISARMED, FAILED or the time limit."""
    missing = missing_models()
    if missing:
        _out(_models_message(missing))
        return 2
    opts = RigOptions(run_dir=Path(args.run_dir).resolve(), vehicle="sim", scenario=args.scenario, seed=args.seed,
                      observers=("cmp", "gcs"), secure=not args.plain, mission=_kv(args.mission),
                      prefix=args.prefix)
    rig = Rig(opts)
    stop = {"why": None}

    def on_signal(signum, _frame) -> None:
        stop["why"] = signal.Signals(signum).name

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    t0 = time.monotonic()
    outcome, printed = "timeout", 0
    try:
        rig.up(wait_s=120.0)
        _print_where(rig)
        ev = rig.events["cmp"]
        while time.monotonic() - t0 < args.timeout and stop["why"] is None:
            time.sleep(0.5)
            phases = ev.phases()
            for t, ph, why in phases[printed:]:
                _out(f"[{t - t0:6.1f} s] {ph:<9} {why}")
            printed = len(phases)
            last = phases[-1][1] if phases else None
            dead = [n for n in rig.procs if not rig.running(n)]
            if dead:
                outcome = f"failed: exited {', '.join(dead)}"
                break
            if last in ("DISARMED", "FAILED"):
                outcome = "landed" if last == "DISARMED" and ev.all("touchdown") else last.lower()
                break
        if stop["why"]:
            outcome = f"stopped ({stop['why']})"
    except (RigError, netns.NetnsError) as e:
        outcome = f"failed: {e}"
    finally:
        rig.down()
        for s, h in old.items():
            signal.signal(s, h)
    td = rig.events["cmp"].all("touchdown")
    res = {"outcome": outcome, "duration_s": round(time.monotonic() - t0, 1),
           "phases": [(round(t - t0, 2), p, r) for t, p, r in rig.events["cmp"].phases()],
           "touchdown": td[-1] if td else None,
           "ground_saw_states": len(rig.events["gcs"].all("state"))}
    (rig.run_dir / "result.json").write_text(json.dumps(res, indent=2))
    _out(f"outcome: {outcome}; touchdown: {td[-1] if td else None}; result {rig.run_dir / 'result.json'}")
    return 0 if outcome == "landed" else 1


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m tools.splithost", description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n", 2)[2])
    sub = p.add_subparsers(dest="command", required=True)

    def run_dir(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--run-dir", default=str(DEFAULT_RUN), help=f"run folder (default {DEFAULT_RUN})")

    def links(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--plain", action="store_true",
                        help="plain TCP links (deploy/zenoh/*.json5) instead of the secure configs (mutual TLS "
                             "and the router's access control, certificates made in <run>/tls)")

    u = sub.add_parser("up", help="create the namespaces and start everything")
    run_dir(u)
    u.add_argument("--vehicle", choices=("sim", "standalone"), default="sim",
                   help="sim: `lars sim` (camera, LiDAR, autopilot); standalone: the MAVLink vehicle only")
    u.add_argument("--scenario", default="default")
    u.add_argument("--seed", type=int)
    u.add_argument("--vision-model", help="segmentation ONNX (default services/vision/models/fastscnn_sim.onnx)")
    u.add_argument("--no-tracker", action="store_true", help="run vision without the tracker")
    u.add_argument("--dashboard", action="store_true", help="also `lars ground` in the ground namespace")
    u.add_argument("--mission", action="append", default=[], metavar="KEY=VALUE", help="mission override (repeatable)")
    u.add_argument("--wait", type=float, default=90.0, help="seconds to wait for the services to be alive")
    u.add_argument("--ground-role", choices=("operator", "observer"), default="operator",
                   help="the ground station's certificate (secure links)")
    links(u)
    u.set_defaults(func=cmd_up)
    d = sub.add_parser("down", help="stop everything, delete the namespaces")
    run_dir(d)
    d.set_defaults(func=cmd_down)
    f = sub.add_parser("fault", help="inject a fault (`fault list` for the names)")
    f.add_argument("name", help="list, " + ", ".join(FAULTS))
    run_dir(f)
    f.set_defaults(func=cmd_fault)
    s = sub.add_parser("status", help="what runs where")
    run_dir(s)
    s.set_defaults(func=cmd_status)
    r = sub.add_parser("run-loop", help="one closed-loop landing across the namespaces")
    run_dir(r)
    r.add_argument("--scenario", default="default")
    r.add_argument("--seed", type=int)
    r.add_argument("--timeout", type=float, default=420.0)
    r.add_argument("--mission", action="append", default=[], metavar="KEY=VALUE", help="mission override (repeatable)")
    r.add_argument("--prefix", default="lars", help="namespace name prefix (lars or lars-*)")
    links(r)
    r.set_defaults(func=cmd_run_loop)
    return p


def main(argv: list[str] | None = None) -> int:
    from services.runtime.service import setup_logging

    args = build_parser().parse_args(argv)
    setup_logging("INFO", "splithost")
    if args.command != "fault" or args.name != "list":
        ok, why = (True, "") if args.command == "run-loop" and missing_models() else netns.available()
        if not ok:
            _out(f"splithost: {why}")
            return 2
    return int(args.func(args) or 0)
