"""Round trip of every message (property-based) and the decoding contract under fuzzing."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from support.strategies import assert_same, message_strategy

from shared_schema import SchemaError, decode, decode_as, encode, registry
from shared_schema import messages as m

ALL = sorted(registry().items())


@pytest.mark.parametrize("tag,cls", ALL, ids=[t for t, _ in ALL])
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(data=st.data())
def test_round_trip_every_message(tag, cls, data):
    msg = data.draw(message_strategy(cls))
    wire = encode(msg)
    back = decode(wire)
    assert_same(msg, back, tag)
    assert_same(msg, decode_as(cls, wire), tag)


def test_every_declared_message_is_covered():
    # Every key expression's message type must be registered (and so round-trip tested above).
    from shared_schema.keys import TOPICS

    tags = set(registry())
    for t in TOPICS:
        assert t.msg.TYPE in tags, t


def _valid_samples() -> list[bytes]:
    rng = np.random.default_rng(0)
    info = m.CameraInfo(8, 6, np.eye(3), np.zeros(5))
    out = [
        m.PointCloud(1, 2, "lidar", rng.normal(size=(7, 3)).astype("f4"), np.ones(7, "f4"),
                     np.arange(7, dtype="i4"), np.arange(7, dtype="u2")).encode(),
        m.ImuBatch("imu", np.array([1, 2], "i8"), np.zeros((2, 3)), np.ones((2, 3))).encode(),
        m.LabelMask.from_labels(rng.integers(0, 11, (6, 8), dtype=np.uint8), stamp_ns=3, seq=1, info=info,
                                class_digest="d", model="x").encode(),
        m.CameraImage(5, 1, "rgb8", rng.integers(0, 255, (6, 8, 3), dtype=np.uint8), None, info).encode(),
        m.Odometry(1, "map", "body", np.zeros(3), np.array([0, 0, 0, 1.0]), np.zeros(3), np.zeros(3),
                   np.eye(6), True, ["x", "y"], 100).encode(),
        m.LandingSites(1, 1, [m.LandingSite(np.zeros(3), 1, 2.0, 0.01, 0.02, 0.3, 0.0, 50, 1.0)],
                       {"slope": 3}, None, 1000).encode(),
        m.OperatorCommand(1, "abort", "op", 7).encode(),
        m.Health(1, "vision", "ok", 1.0, {"a": 1.0}, {"b": 2}, {"c": 3}, None, 1, "h").encode(),
    ]
    return out


def test_fuzz_random_and_mutated_bytes_raise_only_schema_error():
    rng = np.random.default_rng(1234)
    seeds = _valid_samples()
    n_ok = n_err = 0
    for i in range(12_000):
        kind = i % 4
        if kind == 0:
            data = rng.integers(0, 256, rng.integers(0, 200), dtype=np.uint8).tobytes()
        else:
            base = bytearray(seeds[i % len(seeds)])
            if kind == 1:  # truncate
                data = bytes(base[: rng.integers(0, len(base))])
            elif kind == 2:  # flip bytes
                for _ in range(rng.integers(1, 6)):
                    base[rng.integers(0, len(base))] = rng.integers(0, 256)
                data = bytes(base)
            else:  # splice random bytes in
                pos = rng.integers(0, len(base))
                data = bytes(base[:pos] + rng.integers(0, 256, rng.integers(1, 8), dtype=np.uint8).tobytes() + base[pos:])
        try:
            msg = decode(data)
            if isinstance(msg, m.LabelMask):
                msg.labels()
            n_ok += 1
        except SchemaError:
            n_err += 1
        # any other exception propagates and fails the test
    assert n_ok + n_err == 12_000
    assert n_err > 10_000, f"only {n_err} rejected: mutations too gentle to test the contract"


def _raw(msg) -> dict:
    return msgpack.unpackb(encode(msg), raw=False)


def _pack(d: dict) -> bytes:
    return msgpack.packb(d, use_bin_type=True)


@pytest.fixture
def cloud():
    return m.PointCloud(1, 2, "lidar", np.zeros((4, 3), "f4"), np.zeros(4, "f4"), np.zeros(4, "i4"), np.zeros(4, "u2"))


@pytest.mark.parametrize(
    "mutate,needle",
    [
        (lambda d: d.pop("seq"), "seq: missing"),
        (lambda d: d.__setitem__("extra", 1), "unknown field"),
        (lambda d: d.__setitem__("_t", "nope"), "unknown message type"),
        (lambda d: d.__setitem__("_v", 99), "version 99"),
        (lambda d: d.__setitem__("seq", "2"), "seq: expected int"),
        (lambda d: d["xyz"].__setitem__("dtype", "<f8"), "xyz: dtype"),
        (lambda d: d["xyz"].__setitem__("shape", [4, 2]), "xyz: shape"),
        (lambda d: d["ring"].__setitem__("shape", [3]), "ring: shape"),
        (lambda d: d["ring"].__setitem__("data", b"\x00" * 3), "ring: 3 bytes"),
    ],
)
def test_bad_fields_name_the_field(cloud, mutate, needle):
    d = _raw(cloud)
    mutate(d)
    with pytest.raises(SchemaError, match=needle):
        decode(_pack(d))


def test_non_finite_rejected_where_not_allowed():
    odo = m.Odometry(1, "map", "body", np.array([np.nan, 0, 0]), np.array([0, 0, 0, 1.0]), np.zeros(3),
                     np.zeros(3), np.eye(6), False, [], 10)
    with pytest.raises(SchemaError, match="position_m: non-finite"):
        decode(encode(odo))
    tele_d = _raw(m.OperatorCommand(1, "abort", "op", 1))
    tele_d["stamp_ns"] = float("nan")
    with pytest.raises(SchemaError, match="stamp_ns: expected int"):
        decode(_pack(tele_d))


def test_odometry_lock_fields_round_trip_and_an_offset_needs_its_std():
    args = (1, "map", "body", np.zeros(3), np.array([0, 0, 0, 1.0]), np.zeros(3), np.zeros(3), np.eye(6), False, [], 10)
    back = decode(encode(m.Odometry(*args, lock_offset_m=np.array([0.03, -0.01]), lock_std_m=0.012, lock_chain=2)))
    assert np.allclose(back.lock_offset_m, [0.03, -0.01]) and back.lock_std_m == 0.012 and back.lock_chain == 2
    with pytest.raises(SchemaError, match="lock_chain"):
        decode(encode(m.Odometry(*args, lock_offset_m=np.zeros(2), lock_std_m=0.01, lock_chain=-1)))
    assert decode(encode(m.Odometry(*args))).lock_offset_m is None  # older senders: no lock
    for std in (None, 0.0, -1.0):
        with pytest.raises(SchemaError, match="lock_std_m"):
            decode(encode(m.Odometry(*args, lock_offset_m=np.zeros(2), lock_std_m=std)))
    with pytest.raises(SchemaError, match="lock_offset_m: non-finite"):
        decode(encode(m.Odometry(*args, lock_offset_m=np.array([np.inf, 0.0]), lock_std_m=0.01)))


def test_arrays_decode_without_copy():
    xyz = np.random.default_rng(0).normal(size=(60_000, 3)).astype("f4")
    wire = m.PointCloud(1, 1, "lidar", xyz, np.zeros(60_000, "f4"), np.zeros(60_000, "i4"),
                        np.zeros(60_000, "u2")).encode()
    back = decode(wire)
    assert not back.xyz.flags.owndata, "xyz was copied on decode"
    assert not back.xyz.flags.writeable
    assert np.array_equal(back.xyz, xyz)


def test_corrupt_mask_payload_raises_schema_error():
    info = m.CameraInfo(4, 4, np.eye(3), np.zeros(5))
    lm = m.LabelMask.from_labels(np.zeros((4, 4), np.uint8), stamp_ns=1, seq=1, info=info, class_digest="d", model="x")
    bad = m.LabelMask(**{**lm.__dict__, "data": b"\x78\x01garbage"})
    with pytest.raises(SchemaError, match="corrupt zlib"):
        bad.labels()
    big = m.LabelMask.from_labels(np.full((4, 4), 200, np.uint8), stamp_ns=1, seq=1, info=info, class_digest="d", model="x")
    with pytest.raises(SchemaError, match="outside the class table"):
        big.labels()
