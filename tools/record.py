"""Record bus traffic to MCAP and replay it into the bus; JSON schemas of every message type.

    python -m tools.record record --out flight1.mcap [--keys sensors/** vision/**] [--duration 60]
    python -m tools.record replay flight1.mcap [--rate 1.0 | --fast] [--keys sensors/**] [--loop]
    python -m tools.record info flight1.mcap
    python -m tools.record export-schemas DIR

The file: one MCAP channel per key expression (topic = the full key, e.g. `uav/uav1/sensors/imu`),
message encoding `msgpack` (the payload bytes exactly as they were on the bus), one schema per
message type: name = the type tag (`imu_batch`), encoding `jsonschema`, data = the JSON schema
of the decoded msgpack map derived from the message spec (`export-schemas` writes the same
schemas as files). Numpy arrays appear in it as `{dtype, shape, data}` with `data` as bytes;
bytes fields are `contentEncoding: base64`, as Foxglove expects them in JSON. A sample whose
type cannot be read is still recorded, on a channel without schema. Note: Foxglove cannot
decode msgpack payloads itself; the schemas tell it (and anyone else) the structure.
Log time = receive time at the recorder (wall clock, ns); publish time = the message's
`stamp_ns` (first stamp of a batch) when it has one, else the receive time.

Keys: a key that does not start with `uav/` is relative to the vehicle (`--vehicle`, default
uav1). Default keys: sensors/**, vision/**, mapping/**, flight/**.

Replay republishes every message on its recorded key with the recorded spacing of log times
divided by `--rate` (or back to back with `--fast`); `--remap-vehicle ID` moves `uav/<old>/`
to `uav/<ID>/`. A recording that was not finished (process killed: no MCAP footer) or is
corrupt gives a clear error (exit code 2); `--salvage` replays the readable part of it.
"""

from __future__ import annotations

import argparse
import base64
import json
import logging
import os
import queue
import signal
import struct
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import msgpack

from shared_schema import Message, registry

log = logging.getLogger(__name__)

DEFAULT_KEYS = ("sensors/**", "vision/**", "mapping/**", "flight/**")
MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = "jsonschema"
PROFILE = "lars"


class RecordingError(ValueError):
    """An MCAP file that cannot be read (truncated, corrupt, not MCAP) or bad record/replay arguments."""


def _mcap():
    try:
        from mcap import exceptions, reader, writer
    except ModuleNotFoundError as e:
        raise SystemExit("record/replay needs the 'mcap' package: pip install '.[record]'") from e
    return reader, writer, exceptions


# ---- JSON schemas from the message specs ------------------------------------------------------


def _field_schema(spec: Any) -> dict[str, Any]:
    k = spec.kind
    if k == "int":
        s: dict[str, Any] = {"type": "integer"}
    elif k == "float":
        s = {"type": "number"}
    elif k == "bool":
        s = {"type": "boolean"}
    elif k == "str":
        s = {"type": "string"}
        if spec.one_of is not None:
            s["enum"] = list(spec.one_of)
    elif k == "bytes":
        s = {"type": "string", "contentEncoding": "base64"}
    elif k == "array":
        a = spec.arr
        dims = [{"type": "integer", "minimum": 0} | ({"const": d} if isinstance(d, int) else {}) for d in a.shape]
        s = {"type": "object", "description": f"numpy array {a.dtype} shape {list(a.shape)}, little-endian C order",
             "properties": {"dtype": {"const": a.dtype},
                            "shape": {"type": "array", "prefixItems": dims, "items": False,
                                      "minItems": len(dims), "maxItems": len(dims)},
                            "data": {"type": "string", "contentEncoding": "base64"}},
             "required": ["dtype", "shape", "data"], "additionalProperties": False}
    elif k == "msg":
        s = _body_schema(spec.msg)
    elif k == "list":
        s = {"type": "array", "items": _field_schema(spec.item)}
    elif k == "dict":
        s = {"type": "object", "additionalProperties": _field_schema(spec.item)}
    else:  # pragma: no cover - the codec knows no other kinds
        raise TypeError(f"unsupported field kind {k}")
    if spec.optional:
        s = {"anyOf": [s, {"type": "null"}]}
    return s


def _body_schema(cls: type[Message]) -> dict[str, Any]:
    props = {name: _field_schema(spec) for name, spec in cls._SPEC}
    out: dict[str, Any] = {"type": "object", "title": cls.TYPE, "properties": props,
                           "required": list(props), "additionalProperties": False}
    doc = (cls.__doc__ or "").strip()
    if doc and not doc.startswith(cls.__name__ + "("):  # skip dataclass's generated signature
        out["description"] = " ".join(doc.split())
    return out


def json_schema(cls: type[Message]) -> dict[str, Any]:
    """JSON schema (2020-12) of the msgpack map a message of `cls` travels as."""
    s = _body_schema(cls)
    s["properties"] = {"_t": {"const": cls.TYPE}, "_v": {"const": cls.VERSION}, **s["properties"]}
    s["required"] = ["_t", "_v", *s["required"]]
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "$id": f"lars:{cls.TYPE}:v{cls.VERSION}", **s}


def export_schemas(out: str | Path) -> list[Path]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for tag, cls in sorted(registry().items()):
        p = out / f"{tag}.json"
        p.write_text(json.dumps(json_schema(cls), indent=2) + "\n")
        paths.append(p)
    return paths


def to_json_value(obj: Any) -> Any:
    """A decoded msgpack object with bytes as base64 strings: what the JSON schemas describe."""
    if isinstance(obj, (bytes, bytearray, memoryview)):
        return base64.b64encode(bytes(obj)).decode()
    if isinstance(obj, dict):
        return {k: to_json_value(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [to_json_value(v) for v in obj]
    return obj


# ---- peeking at a payload ---------------------------------------------------------------------


def peek(data: bytes) -> tuple[str | None, int | None]:
    """(type tag, stamp_ns) of a payload without building its arrays; (None, None) if unreadable.
    A batch's stamp_ns array gives its first stamp."""
    try:
        u = msgpack.Unpacker(raw=False, max_buffer_size=max(len(data), 1024))
        u.feed(data)
        tag = stamp = None
        for _ in range(u.read_map_header()):
            key = u.unpack()
            if key == "_t":
                tag = u.unpack()
            elif key == "stamp_ns":
                v = u.unpack()
                if type(v) is int:
                    stamp = v
                elif isinstance(v, dict) and v.get("dtype") == "<i8" and len(v.get("data", b"")) >= 8:
                    stamp = struct.unpack_from("<q", v["data"])[0]
            else:
                u.skip()
        if not isinstance(tag, str):
            tag = None
        if stamp is not None and not 0 <= stamp < 2**64:
            stamp = None
        return tag, stamp
    except Exception:  # any malformed payload: record it without a type
        return None, None


# ---- key expressions --------------------------------------------------------------------------


def resolve_keys(keys: list[str] | tuple[str, ...], vehicle_id: str) -> list[str]:
    import zenoh

    out = []
    for k in keys:
        k = k.strip()
        full = k if k.startswith("uav/") else f"uav/{vehicle_id}/{k.lstrip('/')}"
        try:
            zenoh.KeyExpr.autocanonize(full)
        except Exception as e:
            raise RecordingError(f"bad key expression {k!r}: {e}") from e
        out.append(str(zenoh.KeyExpr.autocanonize(full)))
    if not out:
        raise RecordingError("no key expressions given")
    return out


def _matches(key: str, filters: list[str] | None) -> bool:
    if not filters:
        return True
    import zenoh

    ke = zenoh.KeyExpr(key)
    return any(zenoh.KeyExpr(f).includes(ke) for f in filters)


# ---- recording --------------------------------------------------------------------------------


@dataclass
class RecordStats:
    messages: int = 0
    bytes: int = 0
    dropped: int = 0
    untyped: int = 0
    per_key: dict[str, int] = field(default_factory=dict)


class Recorder:
    """Subscribes to key expressions and writes every sample to an MCAP file.

    Zenoh's callback only copies the payload and the receive time into a bounded queue; one
    writer thread owns the file. A full queue drops (counted), it never blocks the bus."""

    def __init__(self, session: Any, keys: list[str], out: str | Path, metadata: dict[str, str] | None = None,
                 queue_size: int = 20_000, chunk_size: int = 1 << 20) -> None:
        _, writer_mod, _ = _mcap()
        self.path = Path(out)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.keys = list(keys)
        self.stats = RecordStats()
        self._q: queue.Queue = queue.Queue(maxsize=queue_size)
        self._file = open(self.path, "wb")
        self._writer = writer_mod.Writer(self._file, chunk_size=chunk_size,
                                         compression=writer_mod.CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library="lars tools.record")
        meta = {"keys": ",".join(self.keys), "started_ns": str(time.time_ns()), "host": os.uname().nodename}
        self._writer.add_metadata("lars.recording", {**meta, **(metadata or {})})
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._thread.start()
        self._subs = [session.declare_subscriber(k, self._on_sample) for k in self.keys]
        self._closed = False

    def _on_sample(self, sample: Any) -> None:
        item = (str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())
        try:
            self._q.put_nowait(item)
        except queue.Full:
            self.stats.dropped += 1

    def _channel(self, key: str, tag: str | None) -> int:
        cid = self._channels.get(key)
        if cid is not None:
            return cid
        schema_id = 0
        cls = registry().get(tag) if tag else None
        if cls is not None:
            schema_id = self._schemas.get(tag, 0)
            if not schema_id:
                schema_id = self._writer.register_schema(tag, SCHEMA_ENCODING, json.dumps(json_schema(cls)).encode())
                self._schemas[tag] = schema_id
        cid = self._writer.register_channel(key, MESSAGE_ENCODING, schema_id,
                                            {"type": tag or "", "version": str(cls.VERSION) if cls else ""})
        self._channels[key] = cid
        return cid

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            key, data, log_ns = item
            try:
                tag, stamp = peek(data)
                cid = self._channel(key, tag)
                seq = self._seq.get(cid, 0)
                self._seq[cid] = seq + 1
                self._writer.add_message(cid, log_time=log_ns, data=data,
                                         publish_time=stamp if stamp is not None else log_ns, sequence=seq)
            except Exception:
                log.exception("cannot write a sample of %s; dropped", key)
                self.stats.dropped += 1
                continue
            s = self.stats
            s.messages += 1
            s.bytes += len(data)
            s.untyped += tag is None or tag not in registry()
            s.per_key[key] = s.per_key.get(key, 0) + 1

    def close(self) -> RecordStats:
        """Stop subscribing, write what is queued and finish the file (summary + footer)."""
        if self._closed:
            return self.stats
        self._closed = True
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:
                pass
        self._q.put(None)
        self._thread.join()
        self._writer.finish()
        self._file.close()
        return self.stats

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ---- reading ----------------------------------------------------------------------------------


@dataclass
class Recorded:
    key: str
    data: bytes
    log_time_ns: int
    publish_time_ns: int
    schema: str | None


def read_messages(path: str | Path, keys: list[str] | None = None, salvage: bool = False) -> Iterator[Recorded]:
    """Messages of a recording in file order (= receive order). Raises RecordingError for a file
    that is not a finished, intact MCAP; with salvage=True yields what is readable and stops there."""
    reader_mod, _, exc_mod = _mcap()
    path = Path(path)
    try:
        f = open(path, "rb")
    except OSError as e:
        raise RecordingError(f"{path}: cannot open: {e.strerror or e}") from e
    n = 0
    with f:
        if not salvage:
            _check_magic(f, path)
        try:
            if salvage:
                reader = reader_mod.NonSeekingReader(f, validate_crcs=True)
            else:
                reader = reader_mod.SeekingReader(f, validate_crcs=True)
                reader.get_summary()  # reads the footer: fails at once on a truncated file
            for schema, channel, msg in reader.iter_messages(log_time_order=False):
                if not _matches(channel.topic, keys):
                    continue
                n += 1
                yield Recorded(channel.topic, msg.data, msg.log_time, msg.publish_time,
                               schema.name if schema is not None and schema.id else None)
        except RecordingError:
            raise
        except (exc_mod.McapError, EOFError, struct.error, ValueError, KeyError, IndexError, OSError) as e:
            what = _describe(e, path)
            if salvage:
                log.warning("%s: stopped after %d readable messages: %s", path, n, what)
                return
            raise RecordingError(f"{path}: {what} (after {n} messages); replay --salvage plays the readable part") \
                from e
        except Exception as e:  # decompression libraries raise their own types on corrupt chunks
            if salvage:
                log.warning("%s: stopped after %d readable messages: %s: %s", path, n, type(e).__name__, e)
                return
            raise RecordingError(f"{path}: corrupt recording ({type(e).__name__}: {e}) (after {n} messages); "
                                 "replay --salvage plays the readable part") from e


MCAP_MAGIC = b"\x89MCAP0\r\n"


def _check_magic(f: Any, path: Path) -> None:
    size = os.fstat(f.fileno()).st_size
    head = f.read(len(MCAP_MAGIC))
    if head != MCAP_MAGIC:
        raise RecordingError(f"{path}: not an MCAP file ({size} bytes, no MCAP magic at the start)")
    f.seek(max(0, size - len(MCAP_MAGIC)))
    if size < 2 * len(MCAP_MAGIC) or f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
        raise RecordingError(f"{path}: truncated or unfinished recording ({size} bytes, no MCAP footer; "
                             "was the recorder killed?); replay --salvage plays the readable part")
    f.seek(0)


def _describe(e: Exception, path: Path) -> str:
    name = type(e).__name__
    size = path.stat().st_size if path.exists() else 0
    if name in ("InvalidMagic",):
        return f"not an MCAP file or truncated ({size} bytes, no valid magic/footer): {e}"
    if name in ("EndOfFile", "EOFError") or isinstance(e, struct.error):
        return f"truncated: the file ends in the middle of a record ({size} bytes); was the recorder killed?"
    return f"corrupt or unfinished recording ({name}: {e})"


def summary(path: str | Path) -> dict[str, Any]:
    """Per-key message counts and types, time span; reads every message (checks CRCs)."""
    per_key: dict[str, dict[str, Any]] = {}
    first = last = None
    for m in read_messages(path):
        d = per_key.setdefault(m.key, {"type": m.schema, "messages": 0, "bytes": 0})
        d["messages"] += 1
        d["bytes"] += len(m.data)
        first = m.log_time_ns if first is None else min(first, m.log_time_ns)
        last = m.log_time_ns if last is None else max(last, m.log_time_ns)
    return {"keys": per_key, "messages": sum(d["messages"] for d in per_key.values()),
            "duration_s": (last - first) / 1e9 if first is not None else 0.0}


# ---- replay -----------------------------------------------------------------------------------


@dataclass
class ReplayStats:
    messages: int = 0
    loops: int = 0
    wall_s: float = 0.0
    max_late_s: float = 0.0  # how far behind the schedule a message went out, at worst


def replay(session: Any, path: str | Path, rate: float | None = 1.0, keys: list[str] | None = None,
           loops: int | None = 1, stop: threading.Event | None = None, remap_vehicle: str | None = None,
           salvage: bool = False, settle_s: float = 0.5, until_s: float | None = None) -> ReplayStats:
    """Publish a recording into the bus. rate None = as fast as possible; loops None = forever.
    until_s: only the messages logged up to this many seconds after the recording's first
    message (of those replayed), e.g. a flight up to the moment its site was chosen.

    The schedule: message i goes out at start + (log_time_i - log_time_0) / rate; a message that
    is due already goes out at once (the player never skips). `settle_s` gives subscribers time
    to see the new publishers before the first message."""
    if rate is not None and not rate > 0:
        raise RecordingError(f"rate must be > 0, not {rate}")
    stop = stop or threading.Event()
    stats = ReplayStats()
    # read (and check) the whole file before publishing anything unless salvaging
    msgs = list(read_messages(path, keys, salvage=salvage))
    if msgs and until_s is not None:
        end = msgs[0].log_time_ns + int(until_s * 1e9)
        msgs = [m for m in msgs if m.log_time_ns <= end]
    if not msgs:
        log.warning("%s: nothing to replay%s", path, f" on {keys}" if keys else "")
        return stats
    pubs: dict[str, Any] = {}
    for m in msgs:
        key = _remap(m.key, remap_vehicle)
        if key not in pubs:
            import zenoh

            # a replay never drops: block on a full queue rather than lose recorded messages
            pubs[key] = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    if settle_s > 0:
        stop.wait(settle_s)
    t_start = time.monotonic()
    try:
        while not stop.is_set() and (loops is None or stats.loops < loops):
            t0, base = time.monotonic(), msgs[0].log_time_ns
            prev = base
            offset_ns = 0
            for m in msgs:
                if stop.is_set():
                    break
                offset_ns += max(0, m.log_time_ns - prev)  # a wall-clock step back never rewinds
                prev = m.log_time_ns
                if rate is not None:
                    due = t0 + offset_ns / 1e9 / rate
                    wait = due - time.monotonic()
                    if wait > 0 and stop.wait(wait):
                        break
                    stats.max_late_s = max(stats.max_late_s, time.monotonic() - due)
                pubs[_remap(m.key, remap_vehicle)].put(m.data)
                stats.messages += 1
            else:
                stats.loops += 1
                continue
            break
    finally:
        stats.wall_s = time.monotonic() - t_start
        for p in pubs.values():
            try:
                p.undeclare()
            except Exception:
                pass
    return stats


def _remap(key: str, vehicle: str | None) -> str:
    if vehicle is None or not key.startswith("uav/"):
        return key
    parts = key.split("/", 2)
    return f"uav/{vehicle}/{parts[2]}" if len(parts) == 3 else key


# ---- command line -----------------------------------------------------------------------------


def _bus_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="router endpoint (repeatable); default tcp/127.0.0.1:7447")
    p.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 file (e.g. deploy/zenoh/secure/...)")
    p.add_argument("--vehicle", default="uav1", help="vehicle id for relative keys (default uav1)")


def _open(args: argparse.Namespace):
    from services.runtime import ZenohSettings, open_session

    if args.zenoh_config:
        settings = ZenohSettings(config_file=args.zenoh_config)
    else:
        settings = ZenohSettings(mode="client", connect=args.connect or ["tcp/127.0.0.1:7447"])
    return open_session(settings)


def _stop_on_signals() -> threading.Event:
    ev = threading.Event()
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, lambda *_: ev.set())
        signal.signal(signal.SIGTERM, lambda *_: ev.set())
    return ev


def _cmd_record(args: argparse.Namespace) -> int:
    keys = resolve_keys(args.keys or list(DEFAULT_KEYS), args.vehicle)
    if args.duration is not None and args.duration <= 0:
        raise RecordingError("--duration must be > 0")
    if Path(args.out).exists() and not args.force:
        raise RecordingError(f"{args.out} exists (use --force to overwrite)")
    stop = _stop_on_signals()
    session = _open(args)
    try:
        rec = Recorder(session, keys, args.out, {"vehicle_id": args.vehicle})
        log.info("recording %s to %s%s", ", ".join(keys), args.out,
                 f" for {args.duration} s" if args.duration else " until Ctrl-C")
        try:
            stop.wait(args.duration)
        finally:
            st = rec.close()
    finally:
        session.close()
    log.info("%d messages (%d bytes) on %d keys; %d dropped, %d of unknown type",
             st.messages, st.bytes, len(st.per_key), st.dropped, st.untyped)
    sys.stdout.write(json.dumps({"out": args.out, "messages": st.messages, "dropped": st.dropped,
                                 "keys": st.per_key}) + "\n")
    return 0


def _cmd_replay(args: argparse.Namespace) -> int:
    if args.fast:
        rate = None
    else:
        rate = args.rate
        if not rate > 0:
            raise RecordingError("--rate must be > 0")
    keys = resolve_keys(args.keys, args.vehicle) if args.keys else None
    if not Path(args.file).is_file():
        raise RecordingError(f"{args.file}: no such file")
    # check the file before joining the bus
    if not args.salvage:
        for _ in read_messages(args.file, keys):
            pass
    stop = _stop_on_signals()
    session = _open(args)
    try:
        st = replay(session, args.file, rate=rate, keys=keys, loops=None if args.loop else 1, stop=stop,
                    remap_vehicle=args.remap_vehicle, salvage=args.salvage, until_s=args.until)
        if not stop.is_set():
            # let the last messages leave before the session closes: a fast replay on a loaded
            # machine lost its tail when the process exited at once (fresh-clone CI)
            time.sleep(0.5)
    finally:
        session.close()
    log.info("replayed %d messages in %.2f s (%d loops, at worst %.1f ms behind)",
             st.messages, st.wall_s, st.loops, st.max_late_s * 1e3)
    sys.stdout.write(json.dumps({"messages": st.messages, "loops": st.loops, "wall_s": round(st.wall_s, 3)}) + "\n")
    return 0


def _cmd_info(args: argparse.Namespace) -> int:
    sys.stdout.write(json.dumps(summary(args.file), indent=2) + "\n")
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    paths = export_schemas(args.dir)
    log.info("wrote %d schemas to %s", len(paths), args.dir)
    sys.stdout.write("".join(f"{p}\n" for p in paths))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lars-record", description="record and replay the bus (MCAP)")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("record", help="record key expressions to an MCAP file")
    r.add_argument("--out", required=True, help="MCAP file to write")
    r.add_argument("--keys", nargs="+", help=f"key expressions (relative to uav/<vehicle>/ unless they start "
                                             f"with uav/); default {' '.join(DEFAULT_KEYS)}")
    r.add_argument("--duration", type=float, help="seconds to record (default: until Ctrl-C)")
    r.add_argument("--force", action="store_true", help="overwrite --out")
    _bus_args(r)
    r.set_defaults(func=_cmd_record)
    pl = sub.add_parser("replay", help="republish an MCAP recording into the bus")
    pl.add_argument("file")
    speed = pl.add_mutually_exclusive_group()
    speed.add_argument("--rate", type=float, default=1.0, help="speed factor (default 1.0 = recorded rate)")
    speed.add_argument("--fast", action="store_true", help="as fast as possible")
    pl.add_argument("--keys", nargs="+", help="only these key expressions")
    pl.add_argument("--loop", action="store_true", help="start over at the end until Ctrl-C")
    pl.add_argument("--remap-vehicle", metavar="ID", help="publish uav/<old>/... as uav/<ID>/...")
    pl.add_argument("--salvage", action="store_true", help="replay the readable part of a damaged file")
    pl.add_argument("--until", type=float, metavar="S",
                    help="only the first S seconds (from the first replayed message)")
    _bus_args(pl)
    pl.set_defaults(func=_cmd_replay)
    i = sub.add_parser("info", help="keys, types, counts and time span of a recording")
    i.add_argument("file")
    i.set_defaults(func=_cmd_info)
    e = sub.add_parser("export-schemas", help="write the JSON schema of every message type into DIR")
    e.add_argument("dir")
    e.set_defaults(func=_cmd_export)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except RecordingError as e:
        sys.stderr.write(f"lars record: {e}\n")
        return 2
    except ConnectionError as e:  # BusError: no router
        sys.stderr.write(f"lars record: {e}\n")
        return 3


def record_main(argv: list[str] | None = None) -> int:
    """`lars record ...` (same as `main(['record', ...])`)."""
    return main(["record", *(sys.argv[1:] if argv is None else argv)])


def replay_main(argv: list[str] | None = None) -> int:
    """`lars replay FILE ...`."""
    return main(["replay", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    raise SystemExit(main())
