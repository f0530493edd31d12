"""The ground station's view of one vehicle: the newest message of every topic it shows.

One Zenoh session, one subscription per topic. Zenoh's callback only decodes (done by `Bus`)
and stores the newest message with its arrival time, plus a bounded trajectory of positions;
everything heavier (JSON conversion, map downsampling) happens when a reader asks for it.
Shared by the web dashboard (`server.py`) and the terminal view (`status.py`).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import threading
import time
from collections import deque
from typing import Any

import numpy as np

from services.runtime import Bus, LivelinessWatcher, Stats, ZenohSettings, open_session
from shared_schema import Keys
from shared_schema import keys as K
from shared_schema.classes import CLASSES
from shared_schema.codec import Message
from shared_schema.messages import Health, LandingSite, LandingSites, MapSnapshot

log = logging.getLogger(__name__)

# topics shown, by the short name the browser uses
TOPICS: dict[str, K.Topic] = {
    "state": K.FLIGHT_STATE,
    "telemetry": K.FLIGHT_TELEMETRY,
    "odometry": K.MAPPING_ODOMETRY,
    "map": K.MAPPING_MAP,
    "sites": K.MAPPING_SITES,
    "hazard": K.MAPPING_HAZARDS,
    "preview": K.VISION_PREVIEW,
    "track": K.VISION_TRACK,
    "candidates": K.VISION_CANDIDATES,
}

TRAJECTORY_MAX = 3000  # positions kept per source
TRAJECTORY_STEP_M = 0.05  # a new trajectory point only after moving this far


class GroundError(RuntimeError):
    """The ground station cannot do what was asked (bad arguments, bus not reachable)."""


def add_bus_args(p: argparse.ArgumentParser) -> None:
    """`--connect` / `--zenoh-config` / `--vehicle`, shared by `lars ground` and `lars status`."""
    g = p.add_mutually_exclusive_group()
    g.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="router endpoint, e.g. tcp/127.0.0.1:7447 (repeatable; default tcp/127.0.0.1:7447)")
    g.add_argument("--zenoh-config", metavar="FILE",
                   help="a full Zenoh JSON5 client config (e.g. deploy/zenoh/secure/ground-operator.json5)")
    p.add_argument("--vehicle", default="uav1", help="vehicle id (key expressions under uav/<id>/)")


def settings_from_args(args: argparse.Namespace) -> ZenohSettings:
    if args.zenoh_config:
        return ZenohSettings(mode="client", config_file=args.zenoh_config, lease_ms=3000)
    return ZenohSettings(mode="client", connect=args.connect or ["tcp/127.0.0.1:7447"], lease_ms=3000)


@dataclasses.dataclass
class Received:
    msg: Any
    t_mono: float  # arrival, time.monotonic()
    seq: int  # how many of this topic arrived so far


def jsonable(value: Any) -> Any:
    """A message (or part of one) as plain JSON values: arrays to lists, non-finite floats to
    None, bytes to their length (the preview JPEG has its own endpoint)."""
    if isinstance(value, Message):
        return {f.name: jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, np.ndarray):
        if value.dtype.kind == "f":
            return [jsonable(v) for v in value.tolist()] if not np.isfinite(value).all() else value.tolist()
        return value.tolist()
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, (np.floating,)):
        return jsonable(float(value))
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (bytes, bytearray, memoryview)):
        return {"bytes": len(value)}
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    return value


def downsample_map(snap: MapSnapshot, max_points: int = 20000, grid: int = 400) -> dict[str, Any]:
    """Top-down view of a map snapshot: one point per grid cell (the most confident one), at
    most `max_points`. Returns x_m, y_m, z_m (map frame, cm-rounded) and label lists."""
    pts = np.asarray(snap.points, dtype=np.float64)
    labels = np.asarray(snap.labels)
    conf = np.asarray(snap.confidence)
    n_in = len(pts)
    out: dict[str, Any] = {"stamp_ns": snap.stamp_ns, "voxel_size_m": snap.voxel_size_m, "n_points": n_in}
    if n_in == 0:
        out.update(cell_m=snap.voxel_size_m, x_m=[], y_m=[], z_m=[], label=[], bounds=None)
        return out
    lo, hi = pts[:, :2].min(axis=0), pts[:, :2].max(axis=0)
    extent = float(max(hi - lo)) if len(pts) else 0.0
    cell = max(float(snap.voxel_size_m), extent / grid, 1e-3)
    ij = np.floor((pts[:, :2] - lo) / cell).astype(np.int64)
    key = ij[:, 0] * (grid + 2) + ij[:, 1]
    order = np.argsort(-conf, kind="stable")  # most confident first, so unique picks it
    _, first = np.unique(key[order], return_index=True)
    keep = order[first]
    if len(keep) > max_points:
        keep = keep[np.linspace(0, len(keep) - 1, max_points).astype(np.int64)]
    p = np.round(pts[keep], 2)
    out.update(cell_m=cell, x_m=p[:, 0].tolist(), y_m=p[:, 1].tolist(), z_m=p[:, 2].tolist(),
               label=labels[keep].astype(int).tolist(),
               bounds=[float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])])
    return out


def class_table() -> list[dict[str, Any]]:
    return [{"index": c.index, "name": c.name, "landable": c.landable, "rgb": list(c.rgb)} for c in CLASSES]


def best_site(sites: LandingSites | None) -> LandingSite | None:
    if sites is None or not sites.sites:
        return None
    return max(sites.sites, key=lambda s: s.score)


class VehicleView:
    """Newest message per topic, health per service and liveliness of one vehicle."""

    def __init__(self, session: Any, keys: Keys, own_session: bool = False) -> None:
        self.session, self.keys = session, keys
        self._own_session = own_session
        self.stats = Stats()
        self.bus = Bus(session, keys, self.stats)
        self._cv = threading.Condition()
        self.version = 0  # bumped on every stored message; readers wait on it
        self._latest: dict[str, Received] = {}
        self._health: dict[str, Received] = {}
        self._traj: dict[str, deque[tuple[float, float, float]]] = {
            "telemetry": deque(maxlen=TRAJECTORY_MAX), "odometry": deque(maxlen=TRAJECTORY_MAX)}
        self._alive_since: dict[str, float] = {}
        self._gone_at: dict[str, float] = {}
        self.watcher = LivelinessWatcher(session, keys, self._on_alive)
        for name, topic in TOPICS.items():
            self.bus.subscribe(topic, self._sink(name))
        self.bus.subscribe_raw(keys.health("*"), Health, self._on_health, name="health")
        self.started = time.monotonic()

    @classmethod
    def open(cls, settings: ZenohSettings, vehicle_id: str, retry_s: float = 10.0) -> VehicleView:
        session = open_session(settings, retry_s=retry_s)
        return cls(session, Keys(vehicle_id), own_session=True)

    # ---- Zenoh callbacks: store and return, never block ----
    def _sink(self, name: str):
        def put(msg: Any) -> None:
            now = time.monotonic()
            with self._cv:
                prev = self._latest.get(name)
                self._latest[name] = Received(msg, now, (prev.seq if prev else 0) + 1)
                if name in self._traj:
                    self._add_traj(self._traj[name], msg.position_m)
                self.version += 1
                self._cv.notify_all()
        return put

    @staticmethod
    def _add_traj(traj: deque, position_m: np.ndarray) -> None:
        p = (float(position_m[0]), float(position_m[1]), float(position_m[2]))
        if not all(math.isfinite(v) for v in p):
            return
        if traj and math.dist(traj[-1], p) < TRAJECTORY_STEP_M:
            return
        traj.append(p)

    def _on_health(self, h: Health) -> None:
        now = time.monotonic()
        with self._cv:
            prev = self._health.get(h.service)
            self._health[h.service] = Received(h, now, (prev.seq if prev else 0) + 1)
            self.version += 1
            self._cv.notify_all()

    def _on_alive(self, service: str, up: bool) -> None:
        now = time.monotonic()
        with self._cv:
            if up:
                self._alive_since[service] = now
                self._gone_at.pop(service, None)
            else:
                self._alive_since.pop(service, None)
                self._gone_at[service] = now
            self.version += 1
            self._cv.notify_all()

    # ---- readers ----
    def wait_change(self, version: int, timeout_s: float) -> int:
        """Block until something newer than `version` arrived (or timeout); returns the version."""
        with self._cv:
            self._cv.wait_for(lambda: self.version != version, timeout_s)
            return self.version

    def wake(self) -> None:
        """Release every `wait_change` now (used when shutting down)."""
        with self._cv:
            self.version += 1
            self._cv.notify_all()

    def latest(self, name: str) -> Received | None:
        with self._cv:
            return self._latest.get(name)

    def msg(self, name: str) -> Any:
        r = self.latest(name)
        return r.msg if r else None

    def trajectory(self, name: str) -> list[tuple[float, float, float]]:
        with self._cv:
            return list(self._traj[name])

    def services(self) -> list[dict[str, Any]]:
        """One row per service seen by liveliness or health, sorted by name."""
        now = time.monotonic()
        with self._cv:
            health = dict(self._health)
            alive_since = dict(self._alive_since)
            gone_at = dict(self._gone_at)
        rows = []
        for name in sorted(set(health) | set(alive_since) | set(gone_at)):
            r = health.get(name)
            h: Health | None = r.msg if r else None
            rows.append({
                "service": name,
                "alive": name in alive_since,
                "gone_for_s": round(now - gone_at[name], 1) if name in gone_at else None,
                "state": h.state if h else None,
                "uptime_s": jsonable(h.uptime_s) if h else None,
                "health_age_s": round(now - r.t_mono, 2) if r else None,
                "rates_hz": jsonable(h.rates_hz) if h else {},
                "drops": dict(h.drops) if h else {},
                "drops_total": int(sum(h.drops.values())) if h else 0,
                "counters": dict(h.counters) if h else {},
                "last_error": h.last_error if h else None,
                "pid": h.pid if h else None,
                "host": h.host if h else None,
            })
        return rows

    def snapshot(self) -> dict[str, Any]:
        """Everything small the dashboard shows, as JSON values (no map points, no JPEG)."""
        now = time.monotonic()
        out: dict[str, Any] = {"vehicle": self.keys.vehicle_id, "version": self.version}
        for name in ("state", "telemetry", "odometry", "track", "candidates", "sites", "hazard"):
            r = self.latest(name)
            out[name] = None if r is None else {**jsonable(r.msg), "age_s": round(now - r.t_mono, 2), "seq": r.seq}
        best = best_site(self.msg("sites"))
        out["best_site"] = jsonable(best) if best is not None else None
        for name in ("preview", "map"):
            r = self.latest(name)
            out[name] = None if r is None else {"seq": r.seq, "age_s": round(now - r.t_mono, 2),
                                                 "stamp_ns": r.msg.stamp_ns,
                                                 **({"width": r.msg.width, "height": r.msg.height}
                                                    if name == "preview" else {"n_points": len(r.msg.points)})}
        out["services"] = self.services()
        _, drops, last_error = self.stats.snapshot()
        out["link"] = {"rates_hz": jsonable(self.stats.rates_hz()), "drops": drops, "last_error": last_error}
        return out

    def close(self) -> None:
        self.watcher.close()
        self.bus.close()
        if self._own_session:
            try:
                self.session.close()
            except Exception:  # already closed
                log.debug("session close failed", exc_info=True)
