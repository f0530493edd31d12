"""Hypothesis strategies that build any registered message, and a deep equality check."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import assume
from hypothesis import strategies as st

from shared_schema import SchemaError
from shared_schema import messages as m
from shared_schema.classes import NUM_CLASSES
from shared_schema.codec import _Spec

SMALL_DIM = 5


def _array_strategy(spec: _Spec, dims: dict[str, int]):
    a = spec.arr
    shape = []
    for s in a.shape:
        if isinstance(s, int):
            shape.append(s)
        elif isinstance(s, str):
            shape.append(dims[s])
        else:
            shape.append(None)

    def build(draw):
        concrete = tuple(d if d is not None else draw(st.integers(0, SMALL_DIM)) for d in shape)
        dt = np.dtype(a.dtype)
        n = math.prod(concrete)
        if dt.kind == "f":
            elems = st.floats(allow_nan=not a.finite, allow_infinity=not a.finite, width=dt.itemsize * 8)
        elif dt.kind == "b":
            elems = st.booleans()
        else:
            info = np.iinfo(dt)
            elems = st.integers(int(info.min), int(info.max))
        vals = draw(st.lists(elems, min_size=n, max_size=n))
        return np.array(vals, dtype=dt).reshape(concrete)

    return st.composite(lambda draw: build(draw))()


def _value_strategy(spec: _Spec, dims: dict[str, int]):
    k = spec.kind
    if k == "int":
        s = st.integers(-(2**63), 2**63 - 1)
    elif k == "float":
        s = st.floats(allow_nan=not spec.finite, allow_infinity=not spec.finite)
    elif k == "bool":
        s = st.booleans()
    elif k == "str":
        s = st.sampled_from(spec.one_of) if spec.one_of else st.text(max_size=20)
    elif k == "bytes":
        s = st.binary(max_size=64)
    elif k == "array":
        s = _array_strategy(spec, dims)
    elif k == "msg":
        s = message_strategy(spec.msg)
    elif k == "list":
        s = st.lists(_value_strategy(spec.item, {}), max_size=3)
    elif k == "dict":
        s = st.dictionaries(st.text(max_size=10), _value_strategy(spec.item, {}), max_size=4)
    else:  # pragma: no cover
        raise AssertionError(k)
    return st.one_of(st.none(), s) if spec.optional else s


def _unit_quat():
    return st.tuples(*[st.floats(-1, 1)] * 4).filter(lambda q: np.linalg.norm(q) > 0.1).map(
        lambda q: np.asarray(q) / np.linalg.norm(q))


@st.composite
def _generic(draw, cls):
    dims = {"N": draw(st.integers(0, SMALL_DIM))}
    kwargs = {name: draw(_value_strategy(spec, dims)) for name, spec in cls._SPEC}
    if cls is m.CameraInfo:
        kwargs["width"] = draw(st.integers(1, 4096))
        kwargs["height"] = draw(st.integers(1, 4096))
    if cls is m.ImuBatch:
        n = draw(st.integers(1, SMALL_DIM))
        kwargs["stamp_ns"] = np.array(draw(st.lists(st.integers(0, 2**62), min_size=n, max_size=n)), "<i8")
        kwargs["gyro_radps"] = np.array(draw(st.lists(st.floats(-10, 10), min_size=3 * n, max_size=3 * n))).reshape(n, 3)
        kwargs["accel_mps2"] = np.array(draw(st.lists(st.floats(-50, 50), min_size=3 * n, max_size=3 * n))).reshape(n, 3)
    if "stamp_ns" in kwargs and isinstance(kwargs["stamp_ns"], int):
        kwargs["stamp_ns"] = draw(st.integers(0, 2**62))
    if cls is m.Candidate:
        kwargs["class_id"] = draw(st.integers(0, NUM_CLASSES - 1))
    if cls is m.Odometry:
        kwargs["quat_xyzw"] = draw(_unit_quat())
    if cls is m.CameraImage:
        info = kwargs["info"]
        if kwargs["encoding"] == "jpeg":
            kwargs["data"], kwargs["jpeg"] = None, draw(st.binary(min_size=1, max_size=64))
        else:
            info = m.CameraInfo(draw(st.integers(1, 6)), draw(st.integers(1, 6)), info.K, info.dist)
            c = 3 if kwargs["encoding"] == "rgb8" else 1
            kwargs["info"], kwargs["jpeg"] = info, None
            kwargs["data"] = np.frombuffer(draw(st.binary(min_size=info.width * info.height * c,
                                                          max_size=info.width * info.height * c)),
                                           np.uint8).reshape(info.height, info.width, c)
    if cls is m.LabelMask:
        info = m.CameraInfo(draw(st.integers(1, 8)), draw(st.integers(1, 8)), kwargs["info"].K, kwargs["info"].dist)
        labels = np.array(draw(st.lists(st.integers(0, NUM_CLASSES - 1), min_size=info.width * info.height,
                                        max_size=info.width * info.height)), np.uint8).reshape(info.height, info.width)
        return m.LabelMask.from_labels(labels, stamp_ns=kwargs["stamp_ns"], seq=kwargs["seq"], info=info,
                                       class_digest=kwargs["class_digest"], model=kwargs["model"],
                                       compress=draw(st.booleans()),
                                       valid_depth_m=draw(st.none() | st.tuples(st.floats(0, 50), st.floats(50, 1e3))))
    if cls is m.SimWalker:
        n = draw(st.integers(2, SMALL_DIM))
        kwargs["path_m"] = np.array(draw(st.lists(st.floats(-1e4, 1e4), min_size=2 * n, max_size=2 * n))).reshape(n, 2)
        kwargs["speed_mps"] = draw(st.floats(0.1, 20.0))
        kwargs["start_in_s"] = draw(st.floats(0.0, 3600.0))
        kwargs["height_m"] = draw(st.floats(0.31, 2.5))
    if cls is m.Hazard:
        kwargs["radius_m"] = draw(st.floats(0.0, 100.0))
        kwargs["n_points"] = draw(st.integers(0, 2**31))
    if cls is m.GroundLock and kwargs["state"] == "LOCKED":
        kwargs["offset_h"] = np.array(draw(st.lists(st.floats(-10, 10), min_size=2, max_size=2)))
        kwargs["scale"] = draw(st.floats(0.01, 100.0))
        kwargs["anchor_stamp_ns"] = draw(st.integers(0, 2**62))
    obj = cls(**kwargs)
    if hasattr(obj, "validate"):
        try:
            obj.validate()
        except SchemaError:
            assume(False)
    return obj


def message_strategy(cls):
    return _generic(cls)


def assert_same(a, b, path="msg"):
    assert type(a) is type(b), f"{path}: {type(a)} != {type(b)}"
    if isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape, f"{path}: {a.dtype}{a.shape} vs {b.dtype}{b.shape}"
        assert np.array_equal(a, b, equal_nan=a.dtype.kind == "f"), f"{path}: array values differ"
    elif isinstance(a, float):
        assert (math.isnan(a) and math.isnan(b)) or a == b, f"{path}: {a} != {b}"
    elif isinstance(a, list):
        assert len(a) == len(b), f"{path}: list length"
        for i, (x, y) in enumerate(zip(a, b, strict=False)):
            assert_same(x, y, f"{path}[{i}]")
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), f"{path}: dict keys"
        for k in a:
            assert_same(a[k], b[k], f"{path}.{k}")
    elif hasattr(a, "_SPEC"):
        for name, _ in a._SPEC:
            assert_same(getattr(a, name), getattr(b, name), f"{path}.{name}")
    else:
        assert a == b, f"{path}: {a!r} != {b!r}"


