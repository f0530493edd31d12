"""`lars ground`: the ground-station web dashboard, served locally over HTTP (stdlib only).

    lars ground [--connect tcp/HOST:7447 | --zenoh-config FILE] [--vehicle uav1]
                [--http 127.0.0.1:8080] [--role observer|operator] [--operator NAME]

Endpoints (all read the newest data of `VehicleView`, nothing is queued):
    GET  /                  the dashboard (static/index.html, app.js, style.css)
    GET  /api/config        role, vehicle, commands, class table
    GET  /api/state         phase, pose, track, sites, health of every service (JSON)
    GET  /api/map           the semantic map downsampled for a top-down view, sites, trajectories
    GET  /preview.jpg       the newest vision preview JPEG (404 until one arrived)
    GET  /events            Server-Sent Events: the /api/state JSON each time it changes (<= 5 Hz)
    POST /api/command/<cmd> operator only (403 for an observer): puts an OperatorCommand on
                            gcs/command/<cmd>. Needs `Content-Type: application/json` (so a
                            foreign web page cannot post it with a plain form).
"""

from __future__ import annotations

import argparse
import getpass
import json
import logging
import os
import re
import signal
import threading
import time
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

from shared_schema.messages import COMMANDS, OperatorCommand

from .view import GroundError, VehicleView, add_bus_args, class_table, downsample_map, settings_from_args

log = logging.getLogger(__name__)

STATIC = Path(__file__).resolve().parent / "static"
STATIC_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                ".css": "text/css; charset=utf-8"}
BUTTONS = ("abort", "hold", "approve", "reject", "return", "land_now", "resume")
ROLES = ("observer", "operator")
SSE_MIN_PERIOD_S = 0.2
SSE_KEEPALIVE_S = 5.0
MAX_BODY = 4096


class Dashboard:
    """The web side of the ground station: a `VehicleView`, a role and the command publisher."""

    def __init__(self, view: VehicleView, role: str = "observer", operator: str = "gcs",
                 map_points: int = 20000) -> None:
        if role not in ROLES:
            raise GroundError(f"role {role!r}: choose observer or operator")
        self.view, self.role, self.operator = view, role, operator
        self.map_points = map_points
        self.stop = threading.Event()
        self._lock = threading.Lock()
        self._map_cache: tuple[int, dict[str, Any]] | None = None  # (map seq, downsampled)
        self._request_id = int(time.time() * 1000) % 1_000_000_000  # distinct across restarts
        self.commands_sent = 0
        self.commands_refused = 0

    def config(self) -> dict[str, Any]:
        return {"role": self.role, "vehicle": self.view.keys.vehicle_id, "operator": self.operator,
                "buttons": list(BUTTONS) if self.role == "operator" else [], "classes": class_table()}

    def state(self) -> dict[str, Any]:
        out = self.view.snapshot()
        out["role"] = self.role
        out["commands"] = {"sent": self.commands_sent, "refused": self.commands_refused}
        return out

    def map(self, have: int | None = None) -> dict[str, Any]:
        """Downsampled map (omitted, `unchanged`, when the caller already has map number `have`),
        landing sites, the flight state's target and both trajectories."""
        r = self.view.latest("map")
        if r is None:
            snap: dict[str, Any] | None = None
        elif have == r.seq:
            snap = {"seq": r.seq, "unchanged": True}
        else:
            with self._lock:
                cached = self._map_cache
            if cached is not None and cached[0] == r.seq:
                snap = cached[1]
            else:
                snap = {"seq": r.seq, **downsample_map(r.msg, self.map_points)}
                with self._lock:
                    self._map_cache = (r.seq, snap)
        sites = self.view.msg("sites")
        state = self.view.msg("state")
        return {
            "map": snap,
            "sites": [{"position_m": s.position_m.tolist(), "score": float(s.score), "class_id": s.class_id,
                       "yaw_rad": float(s.yaw_rad)} for s in (sites.sites if sites else [])],
            "target_m": state.target_m.tolist() if state is not None and state.target_m is not None else None,
            "trajectory": {"telemetry": self.view.trajectory("telemetry"),
                           "odometry": self.view.trajectory("odometry")},
        }

    def refused(self) -> None:
        with self._lock:
            self.commands_refused += 1

    def command(self, command: str) -> OperatorCommand:
        """Put an OperatorCommand on gcs/command/<command>. The caller checked the role."""
        if command not in COMMANDS:
            raise KeyError(command)
        with self._lock:
            self._request_id += 1
            rid = self._request_id
        msg = OperatorCommand(stamp_ns=time.time_ns(), command=command, operator=self.operator, request_id=rid)
        self.view.session.put(self.view.keys.gcs_command(command), msg.encode())
        with self._lock:
            self.commands_sent += 1
        log.info("operator %s: sent %s (request %d)", self.operator, command, rid)
        return msg


class Handler(BaseHTTPRequestHandler):
    server_version = "lars-ground/1"
    dashboard: Dashboard  # set on the subclass made by make_server

    def log_message(self, fmt: str, *args: Any) -> None:  # route http.server's access log to logging
        log.debug("%s %s", self.address_string(), fmt % args)

    # ---- helpers ----
    def _send(self, status: int, body: bytes, ctype: str, extra: dict[str, str] | None = None) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        for k, v in (extra or {}).items():
            self.send_header(k, v)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, status: int, obj: Any) -> None:
        self._send(status, json.dumps(obj, allow_nan=False, separators=(",", ":")).encode(),
                   "application/json")

    def _error(self, status: HTTPStatus, text: str) -> None:
        self._json(status, {"ok": False, "error": text})

    # ---- GET ----
    def do_GET(self) -> None:  # noqa: N802 (http.server's name)
        path = urlsplit(self.path).path
        d = self.dashboard
        try:
            if path in ("/", "/index.html"):
                self._static("index.html")
            elif path.startswith("/static/"):
                self._static(path[len("/static/"):])
            elif path == "/api/config":
                self._json(200, d.config())
            elif path == "/api/state":
                self._json(200, d.state())
            elif path == "/api/map":
                have = parse_qs(urlsplit(self.path).query).get("have", [""])[0]
                self._json(200, d.map(int(have) if have.lstrip("-").isdigit() else None))
            elif path == "/preview.jpg":
                r = d.view.latest("preview")
                if r is None:
                    self._error(HTTPStatus.NOT_FOUND, "no preview received yet")
                else:
                    self._send(200, bytes(r.msg.jpeg), "image/jpeg", {"X-Preview-Seq": str(r.seq)})
            elif path == "/events":
                self._events()
            else:
                self._error(HTTPStatus.NOT_FOUND, f"no such page {path}")
        except (BrokenPipeError, ConnectionResetError):
            log.debug("client %s went away", self.address_string())

    do_HEAD = do_GET

    def _static(self, name: str) -> None:
        f = (STATIC / name).resolve()
        if f.parent != STATIC or f.suffix not in STATIC_TYPES or not f.is_file():
            self._error(HTTPStatus.NOT_FOUND, f"no such file {name}")
            return
        self._send(200, f.read_bytes(), STATIC_TYPES[f.suffix])

    def _events(self) -> None:
        """SSE: one `data:` line of state JSON per change, rate-limited; a comment as keep-alive."""
        d = self.dashboard
        self.send_response(200)
        self.send_header("Content-Type", "text/event-stream")
        self.send_header("Cache-Control", "no-store")
        self.send_header("Connection", "keep-alive")
        self.end_headers()
        self.close_connection = True
        version, last_sent = -1, time.monotonic()
        while not d.stop.is_set():
            t0 = time.monotonic()
            new = d.view.wait_change(version, SSE_KEEPALIVE_S)
            if new != version:
                version = new
                data = json.dumps(d.state(), allow_nan=False, separators=(",", ":"))
                self.wfile.write(f"event: state\ndata: {data}\n\n".encode())
                self.wfile.flush()
                last_sent = time.monotonic()
                d.stop.wait(max(0.0, SSE_MIN_PERIOD_S - (last_sent - t0)))
            elif time.monotonic() - last_sent >= SSE_KEEPALIVE_S:
                self.wfile.write(b": keep-alive\n\n")
                self.wfile.flush()
                last_sent = time.monotonic()

    # ---- POST ----
    def do_POST(self) -> None:  # noqa: N802
        path = urlsplit(self.path).path
        d = self.dashboard
        try:
            if not path.startswith("/api/command/"):
                self._error(HTTPStatus.NOT_FOUND, f"no such endpoint {path}")
                return
            command = path[len("/api/command/"):]
            if d.role != "operator":
                d.refused()
                log.warning("refused %s from %s: this ground station is an observer", command, self.address_string())
                self._error(HTTPStatus.FORBIDDEN, "observer role: commands are not allowed")
                return
            length = int(self.headers.get("Content-Length") or 0)
            if length > MAX_BODY:
                self._error(HTTPStatus.REQUEST_ENTITY_TOO_LARGE, "body too large")
                return
            body = self.rfile.read(length) if length > 0 else b""
            ctype = (self.headers.get("Content-Type") or "").split(";")[0].strip().lower()
            if ctype != "application/json":
                d.refused()
                self._error(HTTPStatus.UNSUPPORTED_MEDIA_TYPE, "commands need Content-Type: application/json")
                return
            origin = self.headers.get("Origin")
            if origin and urlsplit(origin).netloc != self.headers.get("Host"):
                d.refused()
                self._error(HTTPStatus.FORBIDDEN, f"cross-origin command from {origin} refused")
                return
            if body:
                try:
                    json.loads(body)
                except ValueError:
                    d.refused()
                    self._error(HTTPStatus.BAD_REQUEST, "body is not JSON")
                    return
            if command not in COMMANDS:
                d.refused()
                self._error(HTTPStatus.NOT_FOUND, f"unknown command {command!r}; one of {', '.join(COMMANDS)}")
                return
            try:
                msg = d.command(command)
            except Exception as e:  # zenoh put failed (session closed)
                log.error("command %s could not be sent: %s", command, e)
                self._error(HTTPStatus.SERVICE_UNAVAILABLE, f"bus error: {e}")
                return
            self._json(200, {"ok": True, "command": msg.command, "request_id": msg.request_id,
                             "operator": msg.operator, "key": d.view.keys.gcs_command(command)})
        except ValueError:
            self._error(HTTPStatus.BAD_REQUEST, "bad Content-Length")
        except (BrokenPipeError, ConnectionResetError):
            log.debug("client %s went away", self.address_string())


def parse_http(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host:
        raise GroundError(f"--http {text!r}: expected HOST:PORT, e.g. 127.0.0.1:8080")
    try:
        p = int(port)
    except ValueError as e:
        raise GroundError(f"--http {text!r}: port {port!r} is not a number") from e
    if not 0 <= p <= 65535:
        raise GroundError(f"--http {text!r}: port out of range")
    return host.strip("[]"), p


def make_server(dashboard: Dashboard, host: str = "127.0.0.1", port: int = 8080) -> ThreadingHTTPServer:
    handler = type("BoundHandler", (Handler,), {"dashboard": dashboard})
    srv = ThreadingHTTPServer((host, port), handler)
    srv.daemon_threads = True
    return srv


def station_name(role: str, operator: str, pid: int | None = None) -> str:
    """The ground station's liveliness name: role, operator and process id, as a key chunk."""
    op = re.sub(r"[^A-Za-z0-9_-]", "_", operator)[:40] or "gcs"
    return f"{role}-{op}-{os.getpid() if pid is None else pid}"


class GroundStation:
    """View + dashboard + HTTP server, started in a background thread (used by tests and main).
    While it runs it holds a liveliness token `gcs/alive/<station_name>`: the vehicle's flight
    service counts the ground stations by it (mission.gcs_lost_action)."""

    def __init__(self, view: VehicleView, role: str, host: str, port: int, operator: str = "gcs") -> None:
        self.view = view
        self.dashboard = Dashboard(view, role, operator)
        self.httpd = make_server(self.dashboard, host, port)
        self.thread = threading.Thread(target=self.httpd.serve_forever, name="ground-http", daemon=True)
        self.station = station_name(role, operator)
        self._token = None

    @property
    def url(self) -> str:
        host, port = self.httpd.server_address[:2]
        return f"http://{host}:{port}"

    def start(self) -> GroundStation:
        self._token = self.view.session.liveliness().declare_token(self.view.keys.gcs_alive(self.station))
        self.thread.start()
        log.info("ground station (%s) for %s at %s", self.dashboard.role, self.view.keys.vehicle_id, self.url)
        return self

    def close(self) -> None:
        self.dashboard.stop.set()
        self.view.wake()  # SSE streams see the stop at once
        self.httpd.shutdown()
        self.httpd.server_close()
        self.thread.join(2.0)
        if self._token is not None:
            try:
                self._token.undeclare()
            except Exception:  # the session is already closed
                log.debug("token undeclare failed", exc_info=True)
            self._token = None
        self.view.close()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lars ground", description="ground-station web dashboard")
    add_bus_args(p)
    p.add_argument("--http", default="127.0.0.1:8080", metavar="HOST:PORT",
                   help="where to serve the dashboard (default 127.0.0.1:8080, loopback only)")
    p.add_argument("--role", choices=ROLES, default="observer",
                   help="observer: view only; operator: command buttons (default observer)")
    p.add_argument("--operator", default=None, help="operator name put in commands (default: the login name)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        host, port = parse_http(args.http)
        operator = args.operator or _login()
        view = VehicleView.open(settings_from_args(args), args.vehicle)
    except GroundError as e:
        log.error("%s", e)
        return 2
    except Exception as e:  # BusError, bad vehicle id
        log.error("cannot join the bus: %s", e)
        return 2
    try:
        gs = GroundStation(view, args.role, host, port, operator)
    except OSError as e:
        view.close()
        log.error("cannot serve on %s:%d: %s", host, port, e)
        return 2
    if host not in ("127.0.0.1", "localhost", "::1"):
        log.warning("serving on %s: reachable from other hosts (no authentication)", host)
    stop = threading.Event()
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, lambda *_: stop.set())
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
    gs.start()
    try:
        while not stop.wait(0.5) and gs.thread.is_alive():
            pass
    finally:
        log.info("stopping")
        gs.close()
    return 0


def _login() -> str:
    try:
        return getpass.getuser()
    except Exception:  # no login name in a container
        return "gcs"
