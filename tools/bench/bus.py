"""Bus benchmark: encode + publish + receive + decode through the in-process router on loopback.

For a 640x480 uint8 label mask, a 60,000-point cloud and one IMU sample: codec cost beside the
floor (`msgpack.packb` of the raw array bytes, and its unpack), then end-to-end latency p50/p99
and messages/s through a real router, each with our codec and with the floor payload, in the
same run.

    python -m tools.bench.bus [--n 2000] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import threading
import time

import msgpack
import numpy as np

from services.runtime import ZenohSettings, open_session
from shared_schema import decode
from shared_schema import messages as m


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def payloads():
    rng = np.random.default_rng(0)
    info = m.CameraInfo(640, 480, np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]), np.zeros(5))
    labels = rng.integers(0, 11, (480, 640), dtype=np.uint8)
    mask = m.LabelMask.from_labels(labels, stamp_ns=1, seq=1, info=info, class_digest="x", model="bench", compress=False)
    n = 60_000
    xyz = rng.normal(size=(n, 3)).astype(np.float32)
    cloud = m.PointCloud(1, 1, "lidar", xyz, rng.random(n, dtype=np.float32),
                         rng.integers(0, 10**8, n).astype(np.int32), rng.integers(0, 32, n).astype(np.uint16))
    imu = m.ImuBatch("imu", np.array([1], "i8"), rng.normal(size=(1, 3)), rng.normal(size=(1, 3)))
    raw = {
        "mask_640x480_u8": labels.tobytes(),
        "cloud_60k": xyz.tobytes() + cloud.intensity.tobytes() + cloud.t_offset_ns.tobytes() + cloud.ring.tobytes(),
        "imu_1": imu.stamp_ns.tobytes() + imu.gyro_radps.tobytes() + imu.accel_mps2.tobytes(),
    }
    return {"mask_640x480_u8": mask, "cloud_60k": cloud, "imu_1": imu}, raw


def _time(fn, n):
    """Best of 7 batches, in microseconds per call: the least disturbed estimate on a shared machine."""
    import timeit

    batch = max(1, n // 7)
    return min(timeit.repeat(fn, number=batch, repeat=7)) / batch * 1e6


def codec_cost(msgs, raw, n):
    rows = {}
    for name, msg in msgs.items():
        wire = msg.encode()
        ours = _time(lambda msg=msg: decode(msg.encode()), n)
        fl = raw[name]
        floor = _time(lambda fl=fl: np.frombuffer(msgpack.unpackb(msgpack.packb(fl)), np.uint8), n)
        rows[name] = {"bytes": len(wire), "codec_us": ours, "floor_us": floor, "ratio": ours / floor}
    return rows


def e2e(msgs, raw, n, warmup=50):
    ep = f"tcp/127.0.0.1:{_free_port()}"
    router = open_session(ZenohSettings(mode="router", connect=[], listen=[ep]))
    a = open_session(ZenohSettings(mode="client", connect=[ep]))
    b = open_session(ZenohSettings(mode="client", connect=[ep]))
    out = {}
    try:
        for name, msg in msgs.items():
            for variant in ("ours", "floor"):
                key = f"bench/{name}/{variant}"
                lat: list[int] = []
                done = threading.Event()
                state = {"t0": 0}

                def on_sample(s, variant=variant, lat=lat, state=state, done=done):
                    data = s.payload.to_bytes()
                    if variant == "ours":
                        decode(data)
                    else:
                        np.frombuffer(msgpack.unpackb(data), np.uint8)
                    lat.append(time.perf_counter_ns() - state["t0"])
                    done.set()

                sub = b.declare_subscriber(key, on_sample)
                pub = a.declare_publisher(key)
                time.sleep(0.3)
                fl = raw[name]
                # latency: one message in flight at a time
                for i in range(n + warmup):
                    done.clear()
                    state["t0"] = time.perf_counter_ns()
                    pub.put(msg.encode() if variant == "ours" else msgpack.packb(fl))
                    if not done.wait(2.0):
                        raise RuntimeError(f"{key}: message {i} lost")
                lat = lat[warmup:]
                # throughput: back to back for ~1 s
                count0 = len(lat)
                t_start = time.perf_counter()
                sent = 0
                while time.perf_counter() - t_start < 1.0:
                    pub.put(msg.encode() if variant == "ours" else msgpack.packb(fl))
                    sent += 1
                deadline = time.perf_counter() + 3
                while len(lat) - count0 < sent and time.perf_counter() < deadline:
                    time.sleep(0.005)
                elapsed = time.perf_counter() - t_start
                q = np.percentile(np.array(lat[:count0]) / 1e6, [50, 99])
                out[(name, variant)] = {"p50_ms": float(q[0]), "p99_ms": float(q[1]),
                                        "msgs_per_s": (len(lat) - count0) / elapsed, "sent": sent,
                                        "received": len(lat) - count0}
                sub.undeclare()
                pub.undeclare()
    finally:
        a.close()
        b.close()
        router.close()
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--n", type=int, default=2000, help="latency samples per payload")
    p.add_argument("--json", help="write results here")
    args = p.parse_args(argv)
    msgs, raw = payloads()
    cc = codec_cost(msgs, raw, max(200, args.n // 4))
    lat = e2e(msgs, raw, args.n)
    lines = [f"machine: {platform.machine()} {platform.processor() or ''} cores={__import__('os').cpu_count()} "
             f"python={platform.python_version()}", "",
             "| payload | wire bytes | codec enc+dec us | floor us | ratio |", "|---|---|---|---|---|"]
    for name, r in cc.items():
        lines.append(f"| {name} | {r['bytes']} | {r['codec_us']:.1f} | {r['floor_us']:.1f} | {r['ratio']:.2f} |")
    lines += ["", "| payload | codec | p50 ms | p99 ms | msgs/s |", "|---|---|---|---|---|"]
    for (name, variant), r in lat.items():
        lines.append(f"| {name} | {variant} | {r['p50_ms']:.3f} | {r['p99_ms']:.3f} | {r['msgs_per_s']:.0f} |")
    report = "\n".join(lines)
    print(report)  # noqa: T201 - a benchmark's report
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"codec": cc, "e2e": {f"{k[0]}/{k[1]}": v for k, v in lat.items()}}, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
