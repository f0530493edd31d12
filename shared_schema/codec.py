"""Message definition and the msgpack codec.

A message is a dataclass declared with `@message("tag", version)`. Its annotations are the
schema: plain `int`, `float`, `str`, `bool`, `bytes`, nested message classes, `list[Msg]`,
`dict[str, int|float|str]`, `X | None`, and `Annotated[...]` with `Arr(...)` for numpy
arrays, `OneOf(...)` for enumerated strings and `NonFinite` for floats that may be NaN/inf.

Wire format (msgpack map): `{"_t": tag, "_v": version, <field>: <value>, ...}`. A numpy
array travels as `{"dtype": "<f4", "shape": [...], "data": <bin>}` and decodes without a
copy (`np.frombuffer`; the array is then read-only). Nested messages are maps of their
fields.

Decoding contract: anything wrong (truncated bytes, an unknown type or version, a missing
or extra field, a wrong type, dtype or shape, a non-finite number where none is allowed)
raises `SchemaError` naming the field. Nothing else escapes `decode`.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass
from typing import Annotated, Any, ClassVar, TypeVar, get_args, get_origin, get_type_hints

import msgpack
import numpy as np

__all__ = [
    "Arr",
    "Message",
    "NonFinite",
    "OneOf",
    "SchemaError",
    "decode",
    "decode_as",
    "encode",
    "message",
    "registry",
]

INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1
ALLOWED_DTYPES = frozenset({"|u1", "|i1", "|b1", "<u2", "<i2", "<u4", "<i4", "<u8", "<i8", "<f4", "<f8"})


class SchemaError(ValueError):
    """Bytes that are not a valid message of a known type and version; names the field."""


@dataclass(frozen=True)
class Arr:
    """Array field: exact dtype (numpy str, e.g. '<f4'), shape of ints, None (any) or
    symbols ('N') that must agree across fields of one message; finite=True rejects NaN/inf."""

    dtype: str
    shape: tuple[int | str | None, ...]
    finite: bool = True


@dataclass(frozen=True)
class OneOf:
    """String field restricted to these values."""

    values: tuple[str, ...]

    def __init__(self, *values: str) -> None:
        object.__setattr__(self, "values", tuple(values))


class _NonFinite:
    """Marker: a float field that may hold NaN or infinity."""


NonFinite = _NonFinite()

M = TypeVar("M", bound="Message")


class Message:
    """Base of all messages; subclasses are made by `@message`."""

    TYPE: ClassVar[str]
    VERSION: ClassVar[int]
    _SPEC: ClassVar[tuple[tuple[str, Any], ...]]

    def encode(self) -> bytes:
        return encode(self)

    @classmethod
    def decode(cls: type[M], data: bytes | bytearray | memoryview) -> M:
        return decode_as(cls, data)


_REGISTRY: dict[str, type[Message]] = {}


def registry() -> dict[str, type[Message]]:
    """Tag -> message class for every declared message."""
    return dict(_REGISTRY)


# ---- field specs ----------------------------------------------------------------------------


@dataclass(frozen=True)
class _Spec:
    kind: str  # int float str bool bytes array msg list dict
    optional: bool = False
    arr: Arr | None = None
    one_of: tuple[str, ...] | None = None
    finite: bool = True
    msg: type[Message] | None = None
    item: _Spec | None = None  # list items, dict values


def _spec_for(tp: Any) -> _Spec:
    origin = get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        if len(args) != 1 or len(get_args(tp)) != 2:
            raise TypeError(f"only `X | None` unions are supported, not {tp}")
        return dataclasses.replace(_spec_for(args[0]), optional=True)
    if origin is Annotated:
        base, *meta = get_args(tp)
        arrs = [m for m in meta if isinstance(m, Arr)]
        if base is np.ndarray:
            if len(arrs) != 1:
                raise TypeError("arrays need exactly one Arr(...)")
            spec = _Spec("array")
        else:
            spec = _spec_for(base)
        for m in meta:
            if isinstance(m, Arr):
                if m.dtype not in ALLOWED_DTYPES:
                    raise TypeError(f"dtype {m.dtype} not allowed")
                spec = dataclasses.replace(spec, kind="array", arr=m)
            elif isinstance(m, OneOf):
                spec = dataclasses.replace(spec, one_of=m.values)
            elif m is NonFinite:
                spec = dataclasses.replace(spec, finite=False)
        return spec
    if origin is list:
        (item,) = get_args(tp)
        return _Spec("list", item=_spec_for(item))
    if origin is dict:
        key, val = get_args(tp)
        if key is not str:
            raise TypeError("dict keys must be str")
        return _Spec("dict", item=_spec_for(val))
    if tp is np.ndarray:
        raise TypeError("arrays need Annotated[np.ndarray, Arr(...)]")
    if isinstance(tp, type) and issubclass(tp, Message):
        return _Spec("msg", msg=tp)
    names = {int: "int", float: "float", str: "str", bool: "bool", bytes: "bytes"}
    if tp in names:
        return _Spec(names[tp])
    raise TypeError(f"unsupported field type {tp!r}")


def message(tag: str, version: int = 1):
    """Class decorator: make a dataclass message with a type tag and schema version."""

    def wrap(cls):
        cls = dataclass(cls)
        if not issubclass(cls, Message):
            raise TypeError(f"{cls.__name__} must subclass Message")
        hints = get_type_hints(cls, include_extras=True)
        cls.TYPE = tag
        cls.VERSION = version
        cls._SPEC = tuple((f.name, _spec_for(hints[f.name])) for f in dataclasses.fields(cls))
        if tag in _REGISTRY and _REGISTRY[tag] is not cls:
            raise TypeError(f"message tag {tag!r} declared twice")
        _REGISTRY[tag] = cls
        return cls

    return wrap


# ---- encoding -------------------------------------------------------------------------------


def _enc(spec: _Spec, value: Any, path: str) -> Any:
    if value is None:
        if not spec.optional:
            raise SchemaError(f"{path}: required field is None")
        return None
    k = spec.kind
    if k == "array":
        a = spec.arr
        arr = np.asarray(value)
        if arr.dtype.str != a.dtype:
            arr = arr.astype(np.dtype(a.dtype))
        arr = np.ascontiguousarray(arr)
        # memoryview avoids one copy; msgpack packs buffers as bin.
        data = memoryview(arr).cast("B") if arr.size else b""
        return {"dtype": a.dtype, "shape": list(arr.shape), "data": data}
    if k == "msg":
        return _enc_fields(spec.msg, value, path)
    if k == "list":
        return [_enc(spec.item, v, f"{path}[{i}]") for i, v in enumerate(value)]
    if k == "dict":
        return {str(key): _enc(spec.item, v, f"{path}.{key}") for key, v in value.items()}
    if k == "float":
        return float(value)
    if k == "int":
        return int(value)
    if k == "bool":
        return bool(value)
    if k == "bytes":
        return bytes(value) if not isinstance(value, (bytes, memoryview)) else value
    return value


def _enc_fields(cls: type[Message], obj: Any, path: str) -> dict[str, Any]:
    if not isinstance(obj, cls):
        raise SchemaError(f"{path}: expected {cls.__name__}, got {type(obj).__name__}")
    out = {}
    for name, spec in cls._SPEC:
        value = getattr(obj, name)
        if value is None or spec.kind in ("array", "msg", "list", "dict"):
            out[name] = _enc(spec, value, f"{path}.{name}")
        else:
            out[name] = _SCALAR[spec.kind](value)
    return out


_SCALAR = {"float": float, "int": int, "bool": bool, "str": str,
           "bytes": lambda v: v if isinstance(v, (bytes, memoryview)) else bytes(v)}


def encode(msg: Message) -> bytes:
    """Message -> msgpack bytes. Raises SchemaError if a value cannot be represented."""
    cls = type(msg)
    body = _enc_fields(cls, msg, cls.TYPE)
    body["_t"] = cls.TYPE
    body["_v"] = cls.VERSION
    try:
        return msgpack.packb(body, use_bin_type=True)
    except (OverflowError, TypeError, ValueError) as e:
        raise SchemaError(f"{cls.TYPE}: cannot encode: {e}") from e


# ---- decoding -------------------------------------------------------------------------------


class _At(SchemaError):
    """A field error on its way up; each level prepends its name, the top raises SchemaError."""

    def __init__(self, path: str, what: str) -> None:
        super().__init__(f"{path}: {what}")
        self.path, self.what = path, what


def _fail(what: str) -> _At:
    return _At("", what)


def _wrap(e: _At, name: str) -> _At:
    return _At(f"{name}{'.' if e.path and not e.path.startswith('[') else ''}{e.path}", e.what)


def _dec(spec: _Spec, v: Any, dims: dict[str, int]) -> Any:
    # Paths are only built on error (exceptions carry them up), keeping the good path cheap.
    if v is None:
        if spec.optional:
            return None
        raise _fail("required field is null")
    k = spec.kind
    if k == "int":
        if type(v) is not int:
            raise _fail(f"expected int, got {type(v).__name__}")
        if not INT64_MIN <= v <= INT64_MAX:
            raise _fail("int out of int64 range")
        return v
    if k == "float":
        if type(v) is int:
            v = float(v)
        if type(v) is not float:
            raise _fail(f"expected float, got {type(v).__name__}")
        if spec.finite and not math.isfinite(v):
            raise _fail(f"non-finite value {v}")
        return v
    if k == "bool":
        if type(v) is not bool:
            raise _fail(f"expected bool, got {type(v).__name__}")
        return v
    if k == "str":
        if type(v) is not str:
            raise _fail(f"expected str, got {type(v).__name__}")
        if spec.one_of is not None and v not in spec.one_of:
            raise _fail(f"{v!r} is not one of {spec.one_of}")
        return v
    if k == "bytes":
        if type(v) is not bytes:
            raise _fail(f"expected bytes, got {type(v).__name__}")
        return v
    if k == "array":
        return _dec_array(spec.arr, v, dims)
    if k == "msg":
        return _dec_fields(spec.msg, v)
    if k == "list":
        if type(v) is not list:
            raise _fail(f"expected list, got {type(v).__name__}")
        out = []
        for i, x in enumerate(v):
            try:
                out.append(_dec(spec.item, x, {}))
            except _At as e:
                raise _wrap(e, f"[{i}]") from None
        return out
    if k == "dict":
        if type(v) is not dict:
            raise _fail(f"expected map, got {type(v).__name__}")
        out = {}
        for key, x in v.items():
            if type(key) is not str:
                raise _fail(f"map key {key!r} is not a string")
            try:
                out[key] = _dec(spec.item, x, {})
            except _At as e:
                raise _wrap(e, key) from None
        return out
    raise _fail(f"unsupported kind {k}")  # pragma: no cover


_DTYPES = {name: np.dtype(name) for name in ALLOWED_DTYPES}


def _dec_array(a: Arr, v: Any, dims: dict[str, int]) -> np.ndarray:
    if type(v) is not dict or len(v) != 3:
        raise _fail("expected an array map with dtype, shape, data")
    try:
        dtype, shape, data = v["dtype"], v["shape"], v["data"]
    except KeyError:
        raise _fail("expected an array map with dtype, shape, data") from None
    if dtype != a.dtype:
        raise _fail(f"dtype {dtype!r}, expected {a.dtype!r}")
    if type(shape) is not list or len(shape) != len(a.shape):
        raise _fail(f"shape {shape!r}, expected {len(a.shape)} dims")
    n = 1
    for i, (got, want) in enumerate(zip(shape, a.shape, strict=False)):
        if type(got) is not int or got < 0:
            raise _fail(f"bad shape {shape!r}")
        if want is not None:
            if type(want) is int:
                if got != want:
                    raise _fail(f"shape {shape}, dim {i} must be {want}")
            elif dims.setdefault(want, got) != got:
                raise _fail(f"shape {shape}, dim {i} ({want}) must be {dims[want]}")
        n *= got
    if type(data) is not bytes:
        raise _fail("array data must be bytes")
    dt = _DTYPES[dtype]
    if len(data) != n * dt.itemsize:
        raise _fail(f"{len(data)} bytes for shape {shape} of {dtype}")
    arr = np.frombuffer(data, dtype=dt).reshape(shape)
    if n and dt.kind == "f" and a.finite:
        if n <= 16:
            if not all(map(math.isfinite, arr.ravel().tolist())):
                raise _fail("non-finite values")
        elif not np.isfinite(arr).all():
            raise _fail("non-finite values")
    elif n and dt.kind == "b" and np.frombuffer(data, dtype=np.uint8).max() > 1:
        raise _fail("bool array holds values other than 0 and 1")
    return arr


def _dec_fields(cls: type[Message], v: Any, skip: int = 0) -> Message:
    if type(v) is not dict:
        raise _fail(f"expected map, got {type(v).__name__}")
    spec = cls._SPEC
    if len(v) != len(spec) + skip:
        names = {n for n, _ in spec}
        extra = set(v) - names - ({"_t", "_v"} if skip else set())
        if extra:
            raise _fail(f"unknown field(s) {sorted(map(str, extra))}")
    dims: dict[str, int] = {}
    kwargs = {}
    for name, fspec in spec:
        try:
            val = v[name]
        except KeyError:
            raise _At(name, "missing field") from None
        try:
            kwargs[name] = _dec(fspec, val, dims)
        except _At as e:
            raise _wrap(e, name) from None
    obj = cls(**kwargs)
    check = getattr(obj, "validate", None)
    if check is not None:
        try:
            check()
        except _At:
            raise
        except SchemaError as e:  # validate() names its own field
            raise _fail(str(e)) from None
    return obj


def _unpack(data: bytes | bytearray | memoryview) -> dict[str, Any]:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise SchemaError(f"expected bytes, got {type(data).__name__}")
    try:
        obj = msgpack.unpackb(data, raw=False, use_list=True, strict_map_key=True)
    except Exception as e:  # msgpack raises several types (ExtraData, ValueError, ...)
        raise SchemaError(f"not a valid msgpack message: {type(e).__name__}: {e}") from e
    if type(obj) is not dict:
        raise SchemaError(f"top level is {type(obj).__name__}, expected map")
    return obj


def _check_header(obj: dict[str, Any]) -> type[Message]:
    tag, ver = obj.get("_t"), obj.get("_v")
    if type(tag) is not str:
        raise SchemaError("_t: missing or not a string type tag")
    cls = _REGISTRY.get(tag)
    if cls is None:
        raise SchemaError(f"_t: unknown message type {tag!r}")
    if type(ver) is not int or ver != cls.VERSION:
        raise SchemaError(f"_v: {tag} version {ver!r} not supported (this build reads {cls.VERSION})")
    return cls


def decode(data: bytes | bytearray | memoryview) -> Message:
    """msgpack bytes -> the message they hold, of any registered type."""
    obj = _unpack(data)
    return _dec_fields_safe(_check_header(obj), obj)


def decode_as(cls: type[M], data: bytes | bytearray | memoryview) -> M:
    """Decode and require a given message type."""
    obj = _unpack(data)
    got = _check_header(obj)
    if got is not cls:
        raise SchemaError(f"_t: expected {cls.TYPE!r}, got {got.TYPE!r}")
    return _dec_fields_safe(cls, obj)


def _dec_fields_safe(cls: type[M], obj: dict[str, Any]) -> M:
    # The contract is SchemaError only; anything else from our own code is wrapped.
    try:
        return _dec_fields(cls, obj, skip=2)  # type: ignore[return-value]
    except _At as e:
        raise SchemaError(f"{cls.TYPE}{'.' if e.path and not e.path.startswith('[') else ''}{e.path}: {e.what}") from None
    except SchemaError as e:
        raise SchemaError(f"{cls.TYPE}: {e}") from None
    except Exception as e:
        raise SchemaError(f"{cls.TYPE}: {type(e).__name__}: {e}") from e
