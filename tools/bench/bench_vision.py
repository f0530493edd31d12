"""Segmentation speed: bare onnxruntime session, the vision service path, and torch eager, side by
side in one run, at 512x1024, 1024x2048 and the shipped model's size; plus camera-to-mask latency
through the real service on a real bus.

    python -m tools.bench.bench_vision [--threads 2] [--n 20] [--json out.json]

Timing uses Fast-SCNN with the shipped model's weights exported at each size (the weights do not
change the inference cost, but they do change what follows it: random weights give a speckled
mask whose candidates and compression cost differ from a real one), on a simulator frame (the
default world from 30 m) resized to each size. "service path" is what the vision service does per
frame outside the camera: decode the CameraImage from bytes, resize, infer, resize back,
candidates, LabelMask (zlib), encode. The bare session and the service path run interleaved,
call by call, so that the machine's load falls on both alike.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np


def _best(fn, n: int) -> list[float]:
    fn()  # warm-up
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def _interleaved(fns: dict, n: int) -> dict[str, list[float]]:
    """Times (ms) of each function, called in turn n times after one warm-up call each."""
    out: dict[str, list[float]] = {k: [] for k in fns}
    for fn in fns.values():
        fn()
    for _ in range(n):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            out[k].append((time.perf_counter() - t0) * 1e3)
    return out


def sim_frame() -> np.ndarray:
    """A 424x240 frame of the default world from 30 m (what the shipped model was trained on)."""
    from tools.sim.camera import Camera
    from tools.sim.dataset import _load, body_pose
    from tools.sim.world import SimWorld

    scn = _load("default", 1, {})
    world = SimWorld(scn)
    cam = Camera.from_config(scn.camera, seed=1)
    T = body_pose(10.0, 5.0, 30.0 + float(world.height_at(10.0, 5.0)), 0.3, 0.0, 0.0) @ cam.T_body_camera
    return cam.render(world, T, stamp_ns=1).rgb


def bench_size(h: int, w: int, n: int, threads: int, tmp: Path, service_config: Any,
               frame: np.ndarray | None = None, weights: str | None = None) -> dict:
    """service_config: the vision service's SegmentationConfig, whose candidate settings the
    service path uses."""
    import cv2
    import onnxruntime as ort
    import torch

    from services.vision.candidates import extract_candidates
    from services.vision.segmenter import Segmenter
    from shared_schema import decode_as
    from shared_schema import messages as m
    from shared_schema.classes import class_table_digest
    from tools.train.export import export_onnx
    from tools.train.fastscnn import FastSCNN

    torch.manual_seed(0)
    net = FastSCNN().eval()
    if weights:
        from tools.train.export import load_onnx_weights

        load_onnx_weights(net, weights)
    path = tmp / f"fs_{h}x{w}.onnx"
    export_onnx(net, path, (h, w), model_version="bench")
    if frame is None:
        img = np.random.default_rng(0).integers(0, 256, (h, w, 3), dtype=np.uint8)
    else:
        img = np.ascontiguousarray(cv2.resize(frame, (w, h), interpolation=cv2.INTER_LINEAR))
    # bare session: the graph alone on a model-size uint8 frame
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    feed = {sess.get_inputs()[0].name: img[None]}
    # service path
    seg = Segmenter(path, intra_op_threads=threads)
    K = np.array([[w * 0.72, 0, w / 2], [0, w * 0.72, h / 2], [0, 0, 1.0]])
    info = m.CameraInfo(w, h, K, np.zeros(5))
    wire = m.CameraImage(1, 1, "rgb8", img, None, info).encode()
    digest = class_table_digest()
    sc = service_config

    def service_path():
        frame = decode_as(m.CameraImage, wire)
        labels = seg.segment(frame.data)
        extract_candidates(labels, K, 30.0, min_area_px=sc.min_area_px, max_candidates=sc.max_candidates,
                           max_pixels=sc.candidates_max_pixels)
        m.LabelMask.from_labels(labels, stamp_ns=1, seq=1, info=info, class_digest=digest, model="b").encode()

    times = _interleaved({"bare": lambda: sess.run(None, feed), "service": service_path}, n)
    bare, svc = times["bare"], times["service"]
    # torch eager (float input, normalised, argmax)
    torch.set_num_threads(threads)
    x = torch.from_numpy(img).permute(2, 0, 1)[None].float() / 255.0

    def eager():
        with torch.no_grad():
            net(x).argmax(1)

    te = _best(eager, max(3, n // 2))
    med = {k: float(np.median(v)) for k, v in (("bare", bare), ("service", svc), ("torch", te))}
    return {"size": f"{h}x{w}", **{f"{k}_ms": v for k, v in med.items()},
            "service_overhead": med["service"] / med["bare"] - 1.0, "fps_bare": 1e3 / med["bare"]}


def latency_through_service(n: int, threads: int, model: str) -> dict:
    """Camera frame published -> mask received, through a router and the running vision service."""
    from services.runtime import Bus, Fifo, ZenohSettings, open_session
    from services.vision.service import VisionConfig, VisionService
    from shared_schema import Keys
    from shared_schema import messages as m
    from shared_schema.keys import CAMERA_IMAGE, VISION_MASK
    from tools.closed_loop import free_port

    ep = f"tcp/127.0.0.1:{free_port()}"
    router = open_session(ZenohSettings(mode="router", connect=[], listen=[ep]))
    cfg = VisionConfig(vehicle_id="bench", zenoh=ZenohSettings(connect=[ep]),
                       segmentation={"model": model, "intra_op_threads": threads}, tracker={"enabled": False},
                       preview={"rate_hz": 0.0})
    svc = VisionService(cfg)
    th = threading.Thread(target=svc.run, daemon=True)
    th.start()
    lat = []
    try:
        with open_session(ZenohSettings(connect=[ep])) as s:
            bus = Bus(s, Keys("bench"))
            got = Fifo()
            bus.subscribe(VISION_MASK, got.put)
            pub = bus.publisher(CAMERA_IMAGE)
            w, h = 424, 240
            K = np.array([[308.5, 0, 212], [0, 308.5, 120], [0, 0, 1.0]])
            img = np.random.default_rng(1).integers(0, 256, (h, w, 3), dtype=np.uint8)
            deadline = time.monotonic() + 30
            while got.take(0.5) is None and time.monotonic() < deadline:
                pub.put(m.CameraImage(time.time_ns(), 0, "rgb8", img, None, m.CameraInfo(w, h, K, np.zeros(5))))
            for i in range(n):
                t0 = time.time_ns()
                pub.put(m.CameraImage(t0, i + 1, "rgb8", img, None, m.CameraInfo(w, h, K, np.zeros(5))))
                mk = got.take(5.0)
                if mk is not None:
                    lat.append((time.time_ns() - mk.stamp_ns) / 1e6)
                time.sleep(0.1)  # camera at 10 Hz
    finally:
        svc.request_stop()
        th.join(timeout=5)
        router.close()
    q = np.percentile(lat, [50, 99]) if lat else [float("nan")] * 2
    return {"camera_to_mask_p50_ms": float(q[0]), "camera_to_mask_p99_ms": float(q[1]), "frames": len(lat)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--n", type=int, default=20)
    p.add_argument("--json")
    args = p.parse_args(argv)
    from services.vision.segmenter import read_model_metadata
    from services.vision.service import SegmentationConfig

    service_config = SegmentationConfig()  # the service's defaults
    model = service_config.model
    sizes = [(512, 1024), (1024, 2048)]
    if Path(model).is_file():
        hw = json.loads(read_model_metadata(model)["input_size_hw"])
        sizes.insert(0, (int(hw[0]), int(hw[1])))
    rows = []
    shipped = Path(model).is_file()
    frame = sim_frame()
    with tempfile.TemporaryDirectory() as d:
        for h, w in sizes:
            rows.append(bench_size(h, w, args.n if h < 1024 else max(5, args.n // 4), args.threads, Path(d),
                                   service_config, frame=frame, weights=model if shipped else None))
    lat = latency_through_service(100, args.threads, model) if Path(model).is_file() else None
    out = [f"machine: {platform.machine()} {os.cpu_count()} cores, python {platform.python_version()}, "
           f"onnxruntime CPU, {args.threads} threads; load {os.getloadavg()[0]:.1f}; "
           f"{'shipped weights' if shipped else 'random weights'}, a simulator frame; medians",
           "", "| input | bare ORT ms | service path ms | overhead | torch eager ms | fps (bare) |",
           "|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['size']} | {r['bare_ms']:.1f} | {r['service_ms']:.1f} | {100 * r['service_overhead']:+.0f}% | "
                   f"{r['torch_ms']:.1f} | {r['fps_bare']:.1f} |")
    if lat:
        out.append(f"\ncamera-to-mask latency through the running service (424x240 frames at 10 Hz): "
                   f"p50 {lat['camera_to_mask_p50_ms']:.1f} ms, p99 {lat['camera_to_mask_p99_ms']:.1f} ms "
                   f"({lat['frames']} frames)")
    sys.stdout.write("\n".join(out) + "\n")
    if args.json:
        Path(args.json).write_text(json.dumps({"sizes": rows, "latency": lat}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
