"""Zenoh session and typed publish/subscribe over the shared schema.

A subscriber callback runs on Zenoh's thread: it copies the payload, decodes it (the codec
is zero-copy and never blocks) and hands the message to the service's own queue. A sample
that fails to decode is dropped, counted and logged once per kind.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any, Callable, Generic, TypeVar

import zenoh

from shared_schema import Keys, Message, SchemaError, Topic, decode_as

from .config import ZenohSettings
from .stats import Stats

log = logging.getLogger(__name__)

M = TypeVar("M", bound=Message)


class BusError(ConnectionError):
    """The Zenoh session could not be opened or configured."""


def zenoh_config(settings: ZenohSettings) -> zenoh.Config:
    """JSON5 file if given, else the inline settings; multicast scouting is always off unless the file says otherwise."""
    try:
        if settings.config_file:
            path = Path(settings.config_file)
            if not path.is_file():
                raise BusError(f"zenoh config file {path} does not exist")
            return zenoh.Config.from_file(str(path))
        cfg = zenoh.Config()
        cfg.insert_json5("mode", json.dumps(settings.mode))
        cfg.insert_json5("connect/endpoints", json.dumps(settings.connect if settings.mode != "router" else []))
        if settings.listen or settings.mode == "router":
            cfg.insert_json5("listen/endpoints", json.dumps(settings.listen))
        cfg.insert_json5("scouting/multicast/enabled", "false")
        cfg.insert_json5("scouting/gossip/enabled", "false" if settings.mode == "client" else "true")
        cfg.insert_json5("transport/link/tx/lease", str(settings.lease_ms))
        cfg.insert_json5("transport/link/tx/keep_alive", str(settings.keep_alive))
        cfg.insert_json5("transport/shared_memory/enabled", json.dumps(settings.shared_memory))
        if settings.mode == "client":
            # a client fails fast when its router is not there yet; we retry ourselves
            cfg.insert_json5("connect/timeout_ms", "2000")
        return cfg
    except BusError:
        raise
    except Exception as e:  # zenoh raises ZError for bad JSON5 / keys
        raise BusError(f"bad zenoh configuration: {e}") from e


def open_session(settings: ZenohSettings, retry_s: float = 10.0) -> zenoh.Session:
    """Open a session, retrying until `retry_s` while the router is not reachable yet."""
    cfg_err: Exception | None = None
    deadline = time.monotonic() + retry_s
    while True:
        try:
            return zenoh.open(zenoh_config(settings))
        except BusError:
            raise
        except Exception as e:  # ZError: router not reachable yet
            cfg_err = e
            if time.monotonic() >= deadline:
                raise BusError(f"cannot open zenoh session ({settings.mode} -> {settings.connect}): {cfg_err}") from e
            time.sleep(0.2)


PRIORITIES = {"real_time": zenoh.Priority.REAL_TIME, "data_high": zenoh.Priority.DATA_HIGH,
              "data": zenoh.Priority.DATA, "data_low": zenoh.Priority.DATA_LOW,
              "background": zenoh.Priority.BACKGROUND}


class Publisher(Generic[M]):
    """Typed publisher: checks the message type, encodes with the schema, counts."""

    def __init__(self, session: zenoh.Session, key: str, topic: Topic, stats: Stats, express: bool = False,
                 priority: str | None = None) -> None:
        self.key, self.topic, self._stats = key, topic, stats
        self._pub = session.declare_publisher(key, express=express, priority=PRIORITIES[priority or "data"])

    def put(self, msg: M) -> int:
        if not isinstance(msg, self.topic.msg):
            raise TypeError(f"{self.key} carries {self.topic.msg.__name__}, not {type(msg).__name__}")
        data = msg.encode()
        self._pub.put(data)
        self._stats.tick(f"tx:{self.topic.suffix}")
        return len(data)

    def put_encoded(self, data: bytes) -> int:
        """Publish a message this program encoded elsewhere (e.g. in a worker process of its
        own) with `Message.encode()` for this topic: no type check, counted like put()."""
        self._pub.put(data)
        self._stats.tick(f"tx:{self.topic.suffix}")
        return len(data)

    def undeclare(self) -> None:
        self._pub.undeclare()


class Bus:
    """The service's view of Zenoh: keys of its vehicle, typed publishers and subscribers."""

    def __init__(self, session: zenoh.Session, keys: Keys, stats: Stats | None = None) -> None:
        self.session, self.keys = session, keys
        self.stats = stats or Stats()
        self._subs: list[Any] = []

    def publisher(self, topic: Topic, express: bool = False, priority: str | None = None) -> Publisher:
        """priority: one of PRIORITIES (Zenoh keeps one queue per priority on every link, so a
        small high-priority stream is not queued behind a bulk one); None: Zenoh's default (data)."""
        return Publisher(self.session, self.keys.topic(topic), topic, self.stats, express=express, priority=priority)

    def subscribe(self, topic: Topic, sink: Callable[[Any], None], key: str | None = None,
                  with_key: bool = False) -> Any:
        """Decode every sample on `topic` and pass it to `sink` (a queue's put). `sink` must not block."""
        return self.subscribe_raw(key or self.keys.topic(topic), topic.msg, sink, with_key, topic.suffix)

    def subscribe_raw(self, key: str, msg_cls: type[Message], sink: Callable[[Any], None],
                      with_key: bool = False, name: str | None = None) -> Any:
        name = name or key
        stats = self.stats

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                msg = decode_as(msg_cls, sample.payload.to_bytes())
            except SchemaError as e:
                stats.drop(f"decode:{name}", str(e))
                return
            stats.tick(f"rx:{name}")
            try:
                sink((str(sample.key_expr), msg) if with_key else msg)
            except Exception as e:  # a sink must never kill Zenoh's thread
                stats.drop(f"sink:{name}", repr(e))

        sub = self.session.declare_subscriber(key, on_sample)
        self._subs.append(sub)
        return sub

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:  # already closed with the session
                pass
        self._subs.clear()
