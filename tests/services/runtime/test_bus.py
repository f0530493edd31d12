"""Real Zenoh sessions through an in-process router on loopback."""

from __future__ import annotations

import time

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from support.strategies import assert_same, message_strategy

from services.runtime import Bus, Fifo, Latest, Stats, open_session
from shared_schema import TOPICS, Keys
from shared_schema import messages as m


def _wait(pred, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


def test_every_topic_message_travels_intact(client_settings):
    keys = Keys("t1")
    a, b = open_session(client_settings), open_session(client_settings)
    try:
        tx, rx = Bus(a, keys), Bus(b, keys)
        inbox: dict[str, Fifo] = {}
        for t in TOPICS:
            inbox[t.suffix] = Fifo()
            rx.subscribe(t, inbox[t.suffix].put)
        pubs = {t.suffix: tx.publisher(t) for t in TOPICS}
        time.sleep(0.3)  # declarations propagate through the router

        @settings(max_examples=3, deadline=None, suppress_health_check=list(HealthCheck))
        @given(data=st.data())
        def round(data):
            for t in TOPICS:
                msg = data.draw(message_strategy(t.msg))
                pubs[t.suffix].put(msg)
                got = inbox[t.suffix].take(timeout_s=5.0)
                assert got is not None, f"{t.suffix}: nothing received"
                assert_same(msg, got, t.suffix)

        round()
        assert rx.stats.snapshot()[1] == {}, "decode drops on valid traffic"
    finally:
        a.close()
        b.close()


def test_malformed_samples_are_dropped_and_counted(client_settings):
    keys = Keys("t2")
    a, b = open_session(client_settings), open_session(client_settings)
    try:
        stats = Stats()
        rx = Bus(b, keys, stats)
        got = Fifo()
        topic = next(t for t in TOPICS if t.suffix == "sensors/imu")
        rx.subscribe(topic, got.put)
        time.sleep(0.3)
        key = keys.topic(topic)
        a.put(key, b"\x93garbage")
        a.put(key, m.OperatorCommand(1, "abort", "x", 1).encode())  # wrong type on this key
        good = m.ImuBatch("imu", np.array([5], "i8"), np.zeros((1, 3)), np.ones((1, 3)))
        a.put(key, good.encode())
        item = got.take(timeout_s=5.0)
        assert item is not None and item.stamp_ns[0] == 5
        assert _wait(lambda: stats.snapshot()[1].get("decode:sensors/imu") == 2), stats.snapshot()
        assert got.take(timeout_s=0.2) is None, "a bad sample reached the service queue"
    finally:
        a.close()
        b.close()


def test_latest_keeps_newest_and_counts_drops():
    q: Latest[int] = Latest()
    for i in range(5):
        q.put(i)
    assert q.take(0) == 4 and q.dropped == 4
    assert q.take(0.01) is None
    f: Fifo[int] = Fifo(maxlen=3)
    for i in range(5):
        f.put(i)
    assert f.drain() == [2, 3, 4] and f.dropped == 2


def test_a_publisher_priority_reaches_the_subscriber(client_settings):
    import zenoh

    from shared_schema.keys import IMU

    keys = Keys("pr")
    got = Fifo(10)
    with open_session(client_settings) as s:
        bus = Bus(s, keys)
        sub = s.declare_subscriber(keys.topic(IMU), lambda smp: got.put(smp.priority))
        pub_hi, pub_def = bus.publisher(IMU, priority="data_high"), bus.publisher(IMU)
        time.sleep(0.5)
        msg = m.ImuBatch(frame_id="imu", stamp_ns=np.array([1], np.int64), gyro_radps=np.zeros((1, 3)),
                         accel_mps2=np.zeros((1, 3)))
        pub_hi.put(msg)
        pub_def.put(msg)
        seen = [got.take(2.0), got.take(2.0)]
        sub.undeclare()
    assert seen == [zenoh.Priority.DATA_HIGH, zenoh.Priority.DATA], seen
