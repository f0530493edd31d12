"""The split-host rig: the real services in the namespaces of netns.py, configured from deploy/.

    compute (<prefix>-cmp): router (listening on 10.77.1.1, 10.77.2.1 and 127.0.0.1), mapping,
                            flight, the simulator or the standalone MAVLink vehicle (MAVLink
                            over the namespace's loopback), an observer (tools.splithost.observe)
    vision  (<prefix>-vis): vision, a client of the router at 10.77.1.1:7447
    ground  (<prefix>-gcs): an observer and/or `lars ground`, clients of 10.77.2.1:7447

Each process is `ip netns exec <ns> <venv>/bin/python -m services.runtime.cli run <service>
--config <run>/config/<service>.toml`, the same command a systemd unit runs; the Zenoh part of
each config is a deploy/zenoh/*.json5 file adapted to the rig's addresses and written into
`<run>/zenoh/`. Service configs come from tools.closed_loop.write_configs (the trial's configs),
with the rig's overrides. Logs go to `<run>/logs/<name>.log`, the observers' events to
`<run>/events/<cmp|gcs>.jsonl`, and `<run>/rig.json` records what runs where (pids), so a later
`python -m tools.splithost fault ...` or `down` finds it.
"""

from __future__ import annotations

import json
import logging
import os
import re
import signal
import subprocess
import sys
import time
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

from . import netns
from .netns import Topology

log = logging.getLogger(__name__)

REPO = Path(__file__).resolve().parents[2]
DEPLOY_ZENOH = REPO / "deploy" / "zenoh"
DEPLOY_TLS_DIR = "/etc/lars/tls/"  # where the deploy configs expect the certificates
MODELS = REPO / "services" / "vision" / "models"
ZENOH_PORT = 7447
MAVLINK_PORT = 14540  # each namespace has its own loopback: fixed ports never collide

# process name -> host role (namespace)
ROLE_OF = {"router": "cmp", "mapping": "cmp", "flight": "cmp", "sim": "cmp", "vehicle": "cmp", "observer-cmp": "cmp",
           "vision": "vis", "observer-gcs": "gcs", "ground": "gcs"}
# start order: the router first, observers before the services so they see every token appear
START_ORDER = ("router", "observer-cmp", "observer-gcs", "sim", "vehicle", "mapping", "flight", "vision", "ground")


class RigError(RuntimeError):
    """The rig cannot be set up or a process of it misbehaves (the message says which)."""


@dataclass
class RigOptions:
    run_dir: Path
    prefix: str = "lars"
    vehicle_id: str = "uav1"
    # "sim": `lars sim` (camera, LiDAR, IMU and the autopilot); "standalone": only the MAVLink
    # vehicle (tools.sim.mavlink_vehicle, flat ground, no sensors): much lighter
    vehicle: str = "sim"
    services: tuple[str, ...] = ("vision", "mapping", "flight")
    observers: tuple[str, ...] = ("cmp", "gcs")  # where to run tools.splithost.observe
    dashboard: bool = False  # `lars ground` in the ground namespace (http://127.0.0.1:8080 there)
    scenario: str = "default"  # name or TOML file (the simulator's world; calibration for mapping)
    seed: int | None = None
    mission: dict[str, Any] = field(default_factory=dict)  # over tools.closed_loop.DEMO_MISSION
    vision: dict[str, Any] = field(default_factory=dict)  # tables merged over the trial's vision config
    mapping: dict[str, Any] = field(default_factory=dict)
    flight: dict[str, Any] = field(default_factory=dict)  # other FlightConfig keys (tick_hz, state_rate_hz)
    sim: dict[str, Any] = field(default_factory=dict)  # other SimConfig keys
    env: dict[str, str] = field(default_factory=dict)  # extra environment for every process
    python: str = sys.executable
    # the deploy/zenoh/secure configs (mutual TLS on every link, the router's access control by
    # certificate CN) with a CA and host certificates made for this run; False: plain TCP
    secure: bool = True
    ground_role: str = "operator"  # the ground station's certificate: operator or observer

    def __post_init__(self) -> None:
        self.run_dir = Path(self.run_dir)
        if self.vehicle not in ("sim", "standalone"):
            raise ValueError(f"vehicle {self.vehicle!r}: 'sim' or 'standalone'")
        bad = set(self.services) - {"vision", "mapping", "flight"}
        if bad:
            raise ValueError(f"services {sorted(bad)}: choose from vision, mapping, flight")
        if self.ground_role not in ("operator", "observer"):
            raise ValueError(f"ground_role {self.ground_role!r}: 'operator' or 'observer'")


# ---- configs --------------------------------------------------------------------------------------

_ENDPOINTS = re.compile(r"(?P<head>\b(?P<kind>listen|connect)\s*:\s*\{\s*endpoints\s*:\s*)\[[^\]]*\]")


def adapt_zenoh_config(src: Path, dst: Path, kind: str, endpoints: list[str], tls_dir: Path | None = None) -> Path:
    """Copy a deploy/zenoh JSON5 file with its `listen` or `connect` endpoints replaced (and, with
    `tls_dir`, its certificate paths moved from /etc/lars/tls to there), and check with Zenoh's
    own parser that the copy says exactly that."""
    import zenoh

    text = src.read_text()
    n = 0

    def repl(m: re.Match) -> str:
        nonlocal n
        if m.group("kind") != kind:
            return m.group(0)
        n += 1
        return m.group("head") + json.dumps(endpoints)

    out = _ENDPOINTS.sub(repl, text)
    if n != 1:
        raise RigError(f"{src}: expected one `{kind}: {{ endpoints: [...] }}` entry, found {n}")
    if tls_dir is not None:
        if DEPLOY_TLS_DIR not in out:
            raise RigError(f"{src}: no certificate path under {DEPLOY_TLS_DIR} to move to {tls_dir}")
        out = out.replace(DEPLOY_TLS_DIR, f"{tls_dir}/")
    header = f"// adapted by tools/splithost from {src.relative_to(REPO) if src.is_relative_to(REPO) else src}\n"
    dst.write_text(header + out)
    cfg = zenoh.Config.from_file(str(dst))
    got = json.loads(cfg.get_json(f"{kind}/endpoints"))
    if got != endpoints:
        raise RigError(f"{dst}: {kind}/endpoints reads back as {got}, not {endpoints}")
    if tls_dir is not None:
        ca = json.loads(cfg.get_json("transport/link/tls/root_ca_certificate"))
        if not (ca and Path(ca).is_file()):
            raise RigError(f"{dst}: root_ca_certificate {ca!r} is not a file")
    return dst


def make_certificates(out: Path, topo: Topology) -> Path:
    """A CA and the four deploy hosts' certificates (tools.certs) for this rig: the router's
    (`compute`) names the addresses its clients dial (the two link addresses; loopback always)."""
    from tools import certs

    sans = [f"compute={topo.addr('inter', 'cmp')}", f"compute={topo.addr('radio', 'cmp')}"]
    certs.generate(out, certs.parse_hosts(certs.DEFAULT_HOSTS, sans), force=True)
    return out


def write_zenoh_configs(out: Path, topo: Topology, deploy_dir: Path = DEPLOY_ZENOH, tls_dir: Path | None = None,
                        ground_role: str = "operator") -> dict[str, Path]:
    """The four deploy configs adapted to the rig: router on the compute host listening on both
    link addresses and loopback; vision -> 10.77.1.1; compute clients -> loopback; ground ->
    10.77.2.1. Plain TCP (deploy/zenoh/*.json5) without `tls_dir`; with it the secure variants
    (deploy/zenoh/secure/*.json5: mutual TLS, the router's access control) using the
    certificates in `tls_dir`, the ground station as `ground_role`. Returns {router, vision,
    compute, ground: path}."""
    out.mkdir(parents=True, exist_ok=True)
    inter, radio = topo.addr("inter", "cmp"), topo.addr("radio", "cmp")
    secure = tls_dir is not None
    proto = "tls" if secure else "tcp"
    ep = lambda host: f"{proto}/{host}:{ZENOH_PORT}"  # noqa: E731
    src = deploy_dir / "secure" if secure else deploy_dir
    ground = f"ground-{ground_role}.json5" if secure else "ground-client.json5"
    plan = {
        "router": ("router.json5", "listen", [ep(inter), ep(radio), ep("127.0.0.1")]),
        "vision": ("vision-client.json5", "connect", [ep(inter)]),
        "compute": ("compute-client.json5", "connect", [ep("127.0.0.1")]),
        "ground": (ground, "connect", [ep(radio)]),
    }
    return {name: adapt_zenoh_config(src / f, out / f, kind, eps, tls_dir) for name, (f, kind, eps) in plan.items()}


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def write_service_configs(opts: RigOptions, zenoh_files: dict[str, Path]) -> dict[str, Path]:
    """tools.closed_loop.write_configs for the trial's sim/vision/mapping/flight configs, then
    the rig's changes: Zenoh from the adapted JSON5 files, MAVLink on the compute host's
    loopback, the rig's overrides. Also the router's config. Returns {name: path}."""
    from services.runtime.config import dump_toml
    from tools.closed_loop import TrialOptions, write_configs

    trial = TrialOptions(scenario=opts.scenario, seed=opts.seed, vehicle_id=opts.vehicle_id, mission=opts.mission,
                         vision=opts.vision, mapping=opts.mapping, print_phases=False)
    files = write_configs(opts.run_dir, trial, f"tcp/127.0.0.1:{ZENOH_PORT}", MAVLINK_PORT)
    zen = {"sim": "compute", "mapping": "compute", "flight": "compute", "vision": "vision"}
    for name, path in files.items():
        data = tomllib.loads(path.read_text())
        data["zenoh"] = {"config_file": str(zenoh_files[zen[name]])}
        if name == "flight":
            data["vehicle"] = {**data.get("vehicle", {}), "connection_url": f"udpin://127.0.0.1:{MAVLINK_PORT}"}
            data = _merge(data, opts.flight)
        if name == "sim":
            data = _merge(data, {"mavlink_host": "127.0.0.1", "mavlink_port": MAVLINK_PORT, **opts.sim})
        path.write_text(dump_toml(data))
    router = opts.run_dir / "config" / "router.toml"
    router.write_text(dump_toml({"vehicle_id": opts.vehicle_id, "zenoh": {"config_file": str(zenoh_files["router"])}}))
    return {**files, "router": router}


def missing_models(vision_cfg: Path | None = None) -> list[Path]:
    """Model files the vision config names that do not exist (the shipped ones by default)."""
    seg, trk = MODELS / "fastscnn_sim.onnx", [MODELS / "siammask_template.onnx", MODELS / "siammask_search.onnx"]
    tracker_on = True
    if vision_cfg is not None and vision_cfg.exists():
        d = tomllib.loads(vision_cfg.read_text())
        seg = Path(d.get("segmentation", {}).get("model", seg))
        t = d.get("tracker", {})
        tracker_on = t.get("enabled", True)
        trk = [Path(t.get("template_model", trk[0])), Path(t.get("search_model", trk[1]))]
    return [p for p in [seg, *(trk if tracker_on else [])] if not p.is_file()]


# ---- observer events ----------------------------------------------------------------------------


class Events:
    """Reads an observer's JSON-lines file (tools.splithost.observe)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)

    def all(self, kind: str | None = None, since: float | None = None) -> list[dict[str, Any]]:
        if not self.path.exists():
            return []
        out = []
        for line in self.path.read_text().splitlines():
            try:
                e = json.loads(line)
            except json.JSONDecodeError:  # a line being written
                continue
            if (kind is None or e["kind"] == kind) and (since is None or e["t"] >= since):
                out.append(e)
        return out

    def wait(self, pred: Callable[[dict[str, Any]], bool], timeout_s: float, kind: str | None = None,
             since: float | None = None, poll_s: float = 0.05) -> dict[str, Any] | None:
        """The first event (of `kind`, at or after `since`) for which pred holds, or None after timeout_s."""
        deadline = time.monotonic() + timeout_s
        while True:
            for e in self.all(kind, since):
                if pred(e):
                    return e
            if time.monotonic() >= deadline:
                return None
            time.sleep(poll_s)

    def phases(self, since: float | None = None) -> list[tuple[float, str, str]]:
        """(t, phase, reason) at each phase change seen (consecutive duplicates folded)."""
        out: list[tuple[float, str, str]] = []
        for e in self.all("state", since):
            if not out or out[-1][1] != e["phase"]:
                out.append((e["t"], e["phase"], e["reason"]))
        return out

    def last_state(self) -> dict[str, Any] | None:
        s = self.all("state")
        return s[-1] if s else None

    def alive(self, service: str, since: float | None = None) -> bool | None:
        """The latest liveliness seen for `service` (None: never seen)."""
        ev = [e for e in self.all("alive", since) if e["service"] == service]
        return ev[-1]["up"] if ev else None


# ---- the rig ------------------------------------------------------------------------------------


@dataclass
class Proc:
    name: str
    ns: str
    argv: list[str]
    log: str
    pid: int | None = None
    starts: int = 0


class Rig:
    """Namespaces + processes. Use as a context manager (down() on exit), or `up()` then, from
    another invocation, `Rig.load(run_dir)` to inject faults or take it down."""

    def __init__(self, opts: RigOptions) -> None:
        self.opts = opts
        self.topo = Topology(opts.prefix)
        self.run_dir = opts.run_dir
        self.procs: dict[str, Proc] = {}
        self._popen: dict[str, subprocess.Popen] = {}
        self.events = {role: Events(self.run_dir / "events" / f"{role}.jsonl") for role in ("cmp", "gcs")}
        self.configs: dict[str, Path] = {}

    # ---- state file (for the CLI's separate invocations) ----
    @property
    def state_file(self) -> Path:
        return self.run_dir / "rig.json"

    def save(self) -> None:
        opts = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(self.opts).items()}
        self.state_file.write_text(json.dumps({"options": opts, "procs": {n: asdict(p) for n, p in self.procs.items()},
                                               "configs": {k: str(v) for k, v in self.configs.items()}}, indent=2))

    @classmethod
    def load(cls, run_dir: Path) -> Rig:
        path = Path(run_dir) / "rig.json"
        if not path.exists():
            raise RigError(f"no rig state in {run_dir} (was `up` run with this --run-dir?)")
        d = json.loads(path.read_text())
        o = d["options"]
        o["run_dir"] = Path(o["run_dir"])
        for k in ("services", "observers"):
            o[k] = tuple(o[k])
        rig = cls(RigOptions(**o))
        rig.procs = {n: Proc(**p) for n, p in d["procs"].items()}
        rig.configs = {k: Path(v) for k, v in d["configs"].items()}
        return rig

    # ---- lifecycle ----
    def __enter__(self) -> Rig:
        try:
            self.up()
        except BaseException:
            self.down()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.down()

    def prepare(self) -> None:
        """Stale namespaces away, fresh namespaces, configs written (nothing started yet)."""
        ok, why = netns.available(self.opts.prefix)
        if not ok:
            raise RigError(why)
        for d in ("logs", "events", "config", "zenoh"):
            (self.run_dir / d).mkdir(parents=True, exist_ok=True)
        for f in (self.run_dir / "events").glob("*.jsonl"):
            f.unlink()
        netns.delete_stale(self.topo)
        netns.create(self.topo)
        tls = make_certificates(self.run_dir / "tls", self.topo) if self.opts.secure else None
        zen = write_zenoh_configs(self.run_dir / "zenoh", self.topo, tls_dir=tls, ground_role=self.opts.ground_role)
        self.configs = {**write_service_configs(self.opts, zen), **{f"zenoh-{k}": v for k, v in zen.items()}}
        self._define_procs()
        self.save()

    def up(self, wait_s: float = 60.0, defer: tuple[str, ...] = ()) -> None:
        """prepare(), then start every process in order (but those in `defer`, for the caller to
        start later with start()) and wait until the started services are alive."""
        self.prepare()
        for name in START_ORDER:
            if name in self.procs and name not in defer:
                self.start(name)
                if name == "router":
                    self.wait_listening("cmp", ZENOH_PORT, timeout_s=20.0)
        want = [s for s in ("vision", "mapping", "flight") if s in self.procs and s not in defer]
        if self.opts.observers:
            self.wait_alive(want, timeout_s=wait_s)
        log.info("rig up in %s: %s", self.run_dir, ", ".join(f"{n}@{p.ns}" for n, p in self.procs.items()))

    def _define_procs(self) -> None:
        py = self.opts.python
        cli = [py, "-m", "services.runtime.cli"]
        cfg, out = self.configs, str(self.run_dir / "config")
        specs: dict[str, list[str]] = {"router": [*cli, "run", "router", "--config", str(cfg["router"])]}
        for role in self.opts.observers:
            z = cfg["zenoh-compute"] if role == "cmp" else cfg["zenoh-ground"]
            specs[f"observer-{role}"] = [py, "-m", "tools.splithost.observe", "--zenoh-config", str(z), "--vehicle",
                                         self.opts.vehicle_id, "--out", str(self.events[role].path)]
        if self.opts.vehicle == "sim":
            specs["sim"] = [*cli, "sim", "--config", str(cfg["sim"]), "--scenario", self.opts.scenario]
        else:
            specs["vehicle"] = [py, "-m", "tools.sim.mavlink_vehicle", "--target-port", str(MAVLINK_PORT),
                                "--perfect-gnss", "--param", "MPC_TKO_SPEED=3.0"]
        for s in self.opts.services:
            specs[s] = [*cli, "run", s, "--config", str(cfg[s]), "--write-config", out]
        if self.opts.dashboard:
            specs["ground"] = [*cli, "ground", "--zenoh-config", str(cfg["zenoh-ground"]), "--vehicle",
                               self.opts.vehicle_id, "--role", self.opts.ground_role, "--http", "127.0.0.1:8080"]
        self.procs = {n: Proc(n, self.topo.ns(ROLE_OF[n]), argv, str(self.run_dir / "logs" / f"{n}.log"))
                      for n, argv in specs.items()}

    def _env(self) -> dict[str, str]:
        env = dict(os.environ)
        env["PYTHONPATH"] = str(REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        for k in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
            env.pop(k, None)
        env.update(self.opts.env)
        return env

    def start(self, name: str) -> int:
        """Start (or start again) process `name` in its namespace; returns its pid."""
        p = self.procs[name]
        if p.pid is not None and self.running(name):
            raise RigError(f"{name} is already running (pid {p.pid})")
        p.starts += 1
        with open(p.log, "a") as f:
            f.write(f"\n==== splithost: start #{p.starts} of {name} in {p.ns} at {time.strftime('%H:%M:%S')} ====\n")
            f.flush()
            pop = subprocess.Popen(netns.exec_argv(p.ns, p.argv), cwd=str(REPO), env=self._env(), stdout=f,
                                   stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True)
        self._popen[name] = pop
        p.pid = pop.pid
        self.save()
        log.info("started %s in %s (pid %d)", name, p.ns, pop.pid)
        return pop.pid

    def running(self, name: str) -> bool:
        p = self.procs.get(name)
        if p is None or p.pid is None:
            return False
        pop = self._popen.get(name)
        if pop is not None and pop.pid == p.pid:
            return pop.poll() is None
        return netns._exists(p.pid)

    def send_signal(self, name: str, sig: int) -> None:
        p = self.procs[name]
        if not self.running(name):
            raise RigError(f"{name} is not running")
        os.kill(p.pid, sig)

    def stop(self, name: str, sig: int = signal.SIGINT, timeout_s: float = 15.0) -> int | None:
        """Signal `name` and wait for it to exit (SIGKILL after timeout_s); returns its exit code."""
        if not self.running(name):
            return None
        self.send_signal(name, sig)
        return self.wait_exit(name, timeout_s, kill=True)

    def wait_exit(self, name: str, timeout_s: float, kill: bool = False) -> int | None:
        p = self.procs[name]
        pop = self._popen.get(name)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if pop is not None and pop.pid == p.pid:
                rc = pop.poll()
                if rc is not None:
                    return rc
            elif not netns._exists(p.pid):
                return None
            time.sleep(0.05)
        if kill:
            log.warning("%s (pid %d) did not exit in %.0f s: SIGKILL", name, p.pid, timeout_s)
            try:
                os.kill(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            if pop is not None:
                return pop.wait(5)
        return None

    def down(self) -> None:
        """Stop every process (SIGINT, then SIGKILL), delete the namespaces."""
        for name in reversed(START_ORDER):
            if name in self.procs and self.running(name):
                try:
                    self.send_signal(name, signal.SIGINT)
                except (RigError, ProcessLookupError):
                    pass
        for name in reversed(START_ORDER):
            if name in self.procs and self.procs[name].pid is not None:
                self.wait_exit(name, 15.0, kill=True)
        netns.destroy(self.topo)
        if self.run_dir.exists() and self.procs:
            self.save()
        log.info("rig down (%s)", ", ".join(self.topo.namespaces))

    # ---- waiting ----
    def wait_listening(self, role: str, port: int, timeout_s: float) -> None:
        """Until a TCP socket listens on `port` in the namespace of `role` (reads its /proc/net/tcp)."""
        ns = self.topo.ns(role)
        deadline = time.monotonic() + timeout_s
        want = f":{port:04X} "
        while time.monotonic() < deadline:
            r = subprocess.run(netns.exec_argv(ns, ["cat", "/proc/net/tcp"]), capture_output=True, text=True)
            if any(want in line and line.split()[3] == "0A" for line in r.stdout.splitlines()[1:]):
                return
            if "router" in self.procs and not self.running("router"):
                raise RigError(f"the router exited; see {self.procs['router'].log}")
            time.sleep(0.1)
        raise RigError(f"nothing listens on port {port} in {ns} after {timeout_s} s; see {self.run_dir / 'logs'}")

    def wait_alive(self, services: list[str], timeout_s: float, role: str = "cmp", since: float | None = None) -> None:
        """Until the observer in `role` saw each service's liveliness token (after `since`)."""
        ev = self.events[role]
        deadline = time.monotonic() + timeout_s
        while True:
            missing = [s for s in services if ev.alive(s, since) is not True]
            if not missing:
                return
            dead = [n for n in self.procs if self.procs[n].pid is not None and not self.running(n)]
            if dead:
                raise RigError(f"process(es) exited: {', '.join(dead)}; see {self.run_dir / 'logs'}")
            if time.monotonic() >= deadline:
                raise RigError(f"not alive after {timeout_s:.0f} s: {', '.join(missing)}; see {self.run_dir / 'logs'}")
            time.sleep(0.1)

    def log_tail(self, name: str, n: int = 40) -> str:
        p = self.procs.get(name)
        if p is None or not Path(p.log).exists():
            return ""
        return "\n".join(Path(p.log).read_text(errors="replace").splitlines()[-n:])
