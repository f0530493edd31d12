"""tools/record.py: record a real bus to MCAP, replay it into another session, schemas, damaged files."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import jsonschema
import msgpack
import numpy as np
import pytest
from mcap.reader import make_reader

from services.runtime import open_session
from shared_schema import Keys, registry
from shared_schema.keys import FLIGHT_STATE, IMU, LIDAR_POINTS, MAPPING_ODOMETRY, VISION_CANDIDATES
from shared_schema.messages import (
    Candidate,
    Candidates,
    FlightState,
    ImuBatch,
    Odometry,
    PointCloud,
    RotatedRect,
)
from tools import record

REPO = Path(__file__).resolve().parents[2]
KEYS = Keys("t1")
GAPS_MS = [30, 70, 15, 110, 45, 5, 60]  # irregular on purpose: the replay must keep each gap
N_MSGS = 21
TIMING_TOL_S = 0.060  # scheduling jitter on a shared, loaded 2-core machine (20 ms held when it was quiet)


def _cloud(i: int, n: int = 600) -> PointCloud:
    rng = np.random.default_rng(i)
    return PointCloud(time.time_ns(), i, "lidar", rng.normal(size=(n, 3)).astype("<f4"),
                      rng.random(n, dtype=np.float32), np.arange(n, dtype="<i4") * 100, (np.arange(n) % 32).astype("<u2"))


def _sample(i: int) -> tuple[str, bytes]:
    """Message i of the test stream: five types on five keys, each with its own stamp."""
    t = time.time_ns()
    kind = i % 5
    if kind == 0:
        return KEYS.topic(IMU), ImuBatch("imu", t + np.arange(5, dtype=np.int64) * 2_500_000,
                                         np.full((5, 3), 0.01 * i), np.tile([0, 0, 9.81], (5, 1))).encode()
    if kind == 1:
        return KEYS.topic(LIDAR_POINTS), _cloud(i).encode()
    if kind == 2:
        return KEYS.topic(FLIGHT_STATE), FlightState(t, "SEARCH", "TAKEOFF", f"step {i}", 0.1 * i, 1.0 * i,
                                                     np.array([1.0, 2.0, -3.0])).encode()
    if kind == 3:
        cand = Candidate(id=i, class_id=1, area_px=400, area_m2=None, centroid_px=np.array([10.0, 20.0]),
                         bbox_xywh=np.array([0, 0, 20, 20], dtype="<i4"), rect=RotatedRect(10, 20, 20, 20, 0),
                         compactness=0.9, score=0.5)
        return KEYS.topic(VISION_CANDIDATES), Candidates(t, i, 640, 480, 30.0, [cand]).encode()
    return KEYS.topic(MAPPING_ODOMETRY), Odometry(t, "map", "body", np.zeros(3), np.array([0, 0, 0, 1.0]),
                                                  np.zeros(3), np.zeros(3), np.eye(6), False, [], 100 + i).encode()


def _stamp(data: bytes) -> int:
    obj = msgpack.unpackb(data)
    s = obj["stamp_ns"]
    return s if isinstance(s, int) else int(np.frombuffer(s["data"], "<i8")[0])


def _publish(session, n: int = N_MSGS) -> list[tuple[str, bytes]]:
    pubs: dict[str, object] = {}
    sent = []
    for i in range(n):
        key, data = _sample(i)
        if key not in pubs:
            pubs[key] = session.declare_publisher(key)
        pubs[key].put(data)
        sent.append((key, data))
        time.sleep(GAPS_MS[i % len(GAPS_MS)] / 1e3)
    return sent


def _record(client_settings, path: Path, **kw) -> list[tuple[str, bytes]]:
    with open_session(client_settings) as pub, open_session(client_settings) as sub:
        rec = record.Recorder(sub, record.resolve_keys(list(record.DEFAULT_KEYS), "t1"), path, **kw)
        try:
            time.sleep(0.3)
            sent = _publish(pub)
            time.sleep(0.2)
        finally:
            stats = rec.close()
    assert stats.messages == len(sent) and stats.dropped == 0, stats
    return sent


class Sink:
    """Subscriber that keeps (key, bytes, arrival monotonic s)."""

    def __init__(self, session, key: str = "uav/**") -> None:
        self.items: list[tuple[str, bytes, float]] = []
        self.lock = threading.Lock()
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, s) -> None:
        t = time.monotonic()
        with self.lock:
            self.items.append((str(s.key_expr), s.payload.to_bytes(), t))

    def wait(self, n: int, timeout_s: float) -> list[tuple[str, bytes, float]]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and len(self.items) < n:
            time.sleep(0.01)
        with self.lock:
            return list(self.items)


@pytest.fixture
def recording(client_settings, tmp_path):
    path = tmp_path / "rec.mcap"
    sent = _record(client_settings, path)
    return path, sent


def test_recording_holds_bytes_types_schemas_and_times(recording):
    path, sent = recording
    with open(path, "rb") as f:
        reader = make_reader(f)
        rows = list(reader.iter_messages(log_time_order=False))
        summary = reader.get_summary()
    _assert_in_order([(c.topic, m.data) for _, c, m in rows], sent, [_stamp(d) for _, d in sent], "recording")
    tags = {"imu_batch", "point_cloud", "flight_state", "candidates", "odometry"}
    assert {s.name for s in summary.schemas.values()} == tags
    for s in summary.schemas.values():
        assert s.encoding == "jsonschema"
        assert json.loads(s.data) == record.json_schema(registry()[s.name])
    for ch in summary.channels.values():
        assert ch.message_encoding == "msgpack"
    log_times = [m.log_time for _, _, m in rows]
    assert log_times == sorted(log_times)
    for _schema, ch, m in rows:
        assert m.publish_time == _stamp(m.data), f"{ch.topic}: publish time is not the message stamp"
        lag_s = (m.log_time - m.publish_time) / 1e9
        assert 0 <= lag_s < 0.5, f"{ch.topic}: receive time {lag_s:.3f} s after the stamp"
    # the recorded spacing follows the publisher's sleeps
    gaps = np.diff(log_times) / 1e9
    want = np.array([GAPS_MS[i % len(GAPS_MS)] for i in range(len(sent) - 1)]) / 1e3
    # (receive times on a shared 2-core machine: the median holds tight, a single gap may be a
    # scheduling hiccup late; fresh-clone CI once saw 25.4 ms on the first gap)
    err = np.abs(gaps - want)
    assert np.median(err) < 0.01 and err.max() < 0.06, f"recorded gaps off by {np.median(err):.3f} s median, {err.max():.3f} s max"


def _assert_in_order(got: list[tuple[str, bytes]], want: list[tuple[str, bytes]], times_ns: list[int],
                     what: str) -> np.ndarray:
    """got holds exactly the messages of want, each key's in want's order; two messages on
    different keys may swap only when want's times put them within TIMING_TOL_S. Zenoh orders
    each link, and fresh-clone CI under the full suite once saw a 5 ms-apart odometry and IMU
    pair on two keys arrive swapped (not reproduced in 12 quiet runs). Returns got's index into
    want per message."""
    where = {item: i for i, item in enumerate(want)}
    assert len(where) == len(want), "test stream messages must be distinct"
    idx = np.array([where.get(item, -1) for item in got])
    missing = sorted(set(range(len(want))) - set(idx.tolist()))
    assert len(got) == len(want) and not missing and (idx >= 0).all(), (
        f"{what}: {len(got)} messages for {len(want)}; missing {missing}, unknown {int((idx < 0).sum())}")
    for key in {k for k, _ in want}:
        mine = idx[[k == key for k, _ in got]]
        assert (np.diff(mine) > 0).all(), f"{what}: {key} out of order: {mine.tolist()}"
    t = np.asarray(times_ns, dtype=np.int64)
    for a in range(len(idx)):
        for b in range(a + 1, len(idx)):
            if idx[a] > idx[b]:
                gap_s = (t[idx[a]] - t[idx[b]]) / 1e9
                assert gap_s <= TIMING_TOL_S, (
                    f"{what}: message {idx[a]} arrived before message {idx[b]}, which preceded it by {gap_s * 1e3:.0f} ms")
    return idx


def _replay_into(client_settings, path: Path, **kw) -> tuple[list[tuple[str, bytes, float]], record.ReplayStats]:
    with open_session(client_settings) as player, open_session(client_settings) as listener:
        sink = Sink(listener)
        time.sleep(0.3)
        stats = record.replay(player, path, settle_s=0.3, **kw)
        n = stats.messages
        return sink.wait(n, 5.0), stats


def _recorded(path: Path) -> list[record.Recorded]:
    return list(record.read_messages(path))


@pytest.mark.parametrize("rate", [1.0, 4.0])
def test_replay_keeps_bytes_and_timing(client_settings, recording, rate):
    path, sent = recording
    got, stats = _replay_into(client_settings, path, rate=rate)
    assert stats.messages == len(sent) and stats.loops == 1
    rec = _recorded(path)
    idx = _assert_in_order([(k, d) for k, d, _ in got], [(m.key, m.data) for m in rec],
                           [m.log_time_ns for m in rec], f"replay at {rate}x")
    rec_t = np.array([m.log_time_ns for m in rec]) / 1e9
    arr_t = np.empty(len(got))
    arr_t[idx] = [t for _, _, t in got]  # arrival times in the recording's order
    err = np.abs(np.diff(arr_t) - np.diff(rec_t) / rate)
    # the median holds the replay's pacing; one gap may take a scheduling hiccup on a shared
    # 2-core machine (fresh-clone CI saw 74 ms on the first gap at 4x)
    assert np.median(err) <= 0.005 and err.max() <= 2.5 * TIMING_TOL_S, (  # a burst at 4x: ~11 ms median
        f"rate {rate}: inter-arrival off by {np.median(err) * 1e3:.1f} ms median, {err.max() * 1e3:.1f} ms max "
        f"(gap {err.argmax()})")
    span, want = arr_t[-1] - arr_t[0], (rec_t[-1] - rec_t[0]) / rate
    assert abs(span - want) <= TIMING_TOL_S, f"rate {rate}: replay took {span:.3f} s, recording/rate {want:.3f} s"


def test_fast_filtered_remapped_looped_replay(client_settings, recording):
    path, sent = recording
    rec_span = (_recorded(path)[-1].log_time_ns - _recorded(path)[0].log_time_ns) / 1e9
    only = record.resolve_keys(["sensors/**"], "t1")
    with open_session(client_settings) as player, open_session(client_settings) as listener:
        sink = Sink(listener, "uav/t9/**")
        old = Sink(listener, "uav/t1/**")
        time.sleep(0.3)
        t0 = time.monotonic()
        stats = record.replay(player, path, rate=None, keys=only, loops=2, remap_vehicle="t9", settle_s=0.3)
        took = time.monotonic() - t0 - 0.3
        want = [(k.replace("uav/t1/", "uav/t9/"), d) for k, d in sent if "/sensors/" in k] * 2
        got = sink.wait(len(want), 5.0)
    assert stats.loops == 2 and stats.messages == len(want)
    assert [(k, d) for k, d, _ in got] == want
    assert old.items == [], "remapped replay still published on the old vehicle's keys"
    assert took < rec_span / 4, f"--fast took {took:.3f} s for a {rec_span:.3f} s recording"


def test_replay_until_publishes_only_the_first_seconds(client_settings, recording):
    path, sent = recording
    rec = _recorded(path)
    cut_s = (rec[len(rec) // 2].log_time_ns - rec[0].log_time_ns) / 1e9
    want = [(r.key, r.data) for r in rec if r.log_time_ns - rec[0].log_time_ns <= cut_s * 1e9]
    assert 0 < len(want) < len(rec), "the cut must fall inside the recording"
    with open_session(client_settings) as player, open_session(client_settings) as listener:
        sink = Sink(listener, "uav/t1/**")
        time.sleep(0.3)
        stats = record.replay(player, path, rate=None, until_s=cut_s, settle_s=0.3)
        sink.wait(len(want), 5.0)
        time.sleep(0.3)
    assert stats.messages == len(want), (stats.messages, len(want))
    assert [(k, d) for k, d, _ in sink.items] == want


def test_replay_stops_on_event(client_settings, recording):
    path, _ = recording
    stop = threading.Event()
    threading.Timer(0.6, stop.set).start()
    with open_session(client_settings) as player:
        t0 = time.monotonic()
        stats = record.replay(player, path, rate=0.2, loops=None, stop=stop, settle_s=0.0)
    assert time.monotonic() - t0 < 1.5 and stats.loops == 0 and 0 < stats.messages < N_MSGS


def test_bad_rate_is_refused(tmp_path, capsys):
    with pytest.raises(record.RecordingError, match="rate"):
        record.replay(None, tmp_path / "any.mcap", rate=0.0)
    assert record.main(["replay", str(tmp_path / "any.mcap"), "--rate", "-1"]) == 2
    assert "--rate must be > 0" in capsys.readouterr().err


# ---- damaged files ---------------------------------------------------------------------------


@pytest.fixture
def chunked(client_settings, tmp_path):
    """A recording in many small chunks, so a cut leaves whole chunks before it."""
    path = tmp_path / "chunked.mcap"
    return path, _record(client_settings, path, chunk_size=8 * 1024)


def test_truncated_file_gives_clear_error_and_salvage_reads_prefix(chunked, tmp_path, capsys):
    path, sent = chunked
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    with pytest.raises(record.RecordingError, match="truncated"):
        list(record.read_messages(cut))
    assert record.main(["replay", str(cut), "--connect", "tcp/127.0.0.1:1"]) == 2
    err = capsys.readouterr().err
    assert "truncated" in err and "--salvage" in err and "Traceback" not in err
    salvaged = list(record.read_messages(cut, salvage=True))
    assert 0 < len(salvaged) < len(sent), f"salvaged {len(salvaged)} of {len(sent)}"
    assert [(m.key, m.data) for m in salvaged] == sent[: len(salvaged)]


def test_corrupt_chunk_is_detected(chunked, tmp_path):
    path, _ = chunked
    data = bytearray(path.read_bytes())
    mid = len(data) // 3
    data[mid: mid + 64] = bytes(64)  # zero a stretch inside the compressed chunks
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(record.RecordingError) as e:
        list(record.read_messages(bad))
    assert str(bad) in str(e.value)


@pytest.mark.parametrize("content", [b"", b"hello, not an mcap file at all", b"\x89MCAP0\r\n"])
def test_not_mcap_gives_clear_error(tmp_path, capsys, content):
    f = tmp_path / "x.mcap"
    f.write_bytes(content)
    with pytest.raises(record.RecordingError):
        list(record.read_messages(f))
    assert record.main(["info", str(f)]) == 2
    assert "lars record:" in capsys.readouterr().err


def test_missing_file_and_bad_keys(tmp_path, capsys):
    assert record.main(["replay", str(tmp_path / "none.mcap")]) == 2
    assert "no such file" in capsys.readouterr().err
    with pytest.raises(record.RecordingError, match="key expression"):
        record.resolve_keys(["sensors/a#b"], "t1")


# ---- schemas ---------------------------------------------------------------------------------


def test_exported_schemas_validate_real_messages_and_reject_wrong_ones(tmp_path, capsys):
    assert record.main(["export-schemas", str(tmp_path)]) == 0
    files = {p.stem: json.loads(p.read_text()) for p in tmp_path.glob("*.json")}
    assert set(files) == set(registry())
    for tag, schema in files.items():
        jsonschema.Draft202012Validator.check_schema(schema)
        assert schema["title"] == tag
        assert set(schema["required"]) == {"_t", "_v", *(n for n, _ in registry()[tag]._SPEC)}
    for i in range(5):
        _, data = _sample(i)
        obj = record.to_json_value(msgpack.unpackb(data))
        jsonschema.validate(obj, files[obj["_t"]])
        bad = dict(obj)
        bad.pop(next(k for k in obj if not k.startswith("_")))
        with pytest.raises(jsonschema.ValidationError):
            jsonschema.validate(bad, files[obj["_t"]])
    state = record.to_json_value(msgpack.unpackb(_sample(2)[1]))
    state["phase"] = "CRUISING"
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(state, files["flight_state"])
    cloud = record.to_json_value(msgpack.unpackb(_sample(1)[1]))
    cloud["xyz"]["shape"] = [600, 4]
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(cloud, files["point_cloud"])


def test_peek_reads_type_and_stamp_and_survives_garbage():
    key, data = _sample(0)
    assert record.peek(data) == ("imu_batch", _stamp(data))
    assert record.peek(_sample(2)[1])[0] == "flight_state"
    assert record.peek(b"\xc1garbage") == (None, None)
    assert record.peek(msgpack.packb([1, 2])) == (None, None)


# ---- the command line as a real process --------------------------------------------------------


def test_cli_record_until_sigint_then_replay_fast(router_endpoint, client_settings, tmp_path, subprocess_env):
    out = tmp_path / "cli.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "tools.record", "record", "--out", str(out), "--vehicle", "t1",
                             "--connect", router_endpoint, "--keys", "sensors/**", "flight/**"],
                            cwd=REPO, env=subprocess_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sent = []
    try:
        with open_session(client_settings) as pub:
            deadline = time.monotonic() + 3.0
            i = 0
            while time.monotonic() < deadline:
                key, data = _sample(i % 5)
                pub.put(key, data)
                sent.append((key, data))
                i += 1
                time.sleep(0.02)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr
    report = json.loads(stdout.strip().splitlines()[-1])
    recorded = _recorded(out)  # a finished file: footer and summary written on SIGINT
    assert report["messages"] == len(recorded) > 10
    wanted = [s for s in sent if "/sensors/" in s[0] or "/flight/" in s[0]]
    pairs = [(m.key, m.data) for m in recorded]
    start = wanted.index(pairs[0])
    assert pairs == wanted[start: start + len(pairs)], "the CLI recording is not a contiguous part of what was sent"

    with open_session(client_settings) as listener:
        sink = Sink(listener)
        time.sleep(0.2)
        r = subprocess.run([sys.executable, "-m", "tools.record", "replay", str(out), "--fast", "--connect",
                            router_endpoint], cwd=REPO, env=subprocess_env, capture_output=True, text=True, timeout=20)
        assert r.returncode == 0, r.stderr
        got = sink.wait(len(pairs), 10.0)
    assert [(k, d) for k, d, _ in got] == pairs
