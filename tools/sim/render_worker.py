"""The simulator's camera and LiDAR, each rendered in its own process.

The simulator's main loop (physics, MAVLink, IMU) must keep real time. With the renders on
threads of the same interpreter it did not: numpy shading holds the GIL between Open3D's casts,
and with the whole system running on 2 cores the main loop ran at ~6 iterations/s. Here each
sensor gets a process (`multiprocessing`, spawn) that builds the same world from the same
scenario and seed, renders the jobs the main loop sends it (the newest one; older ones are
superseded and counted) and sends back the encoded bus message, which the main process
publishes. Walkers sent at run time are forwarded, so every copy of the world has them.

Wire protocol (one duplex pipe per worker, pickled tuples):
    parent -> worker: ("job", stamp_ns, sim_t_s, poses, seq) | ("walker", path, speed, start_s,
                      height) | ("stop",)
    worker -> parent: ("ready", build_s) | ("msg", data, render_ms, superseded) |
                      ("error", text) | ("failed", text)  (start-up failed; the worker exits)
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)

KINDS = ("camera", "lidar")


@dataclass(frozen=True)
class WorkerSpec:
    kind: str  # camera | lidar
    scenario: str
    seed: int | None
    camera_jpeg: bool = False
    log_level: str = "INFO"


def _send(conn, item: tuple) -> bool:
    """Send on a pipe end; False when the other side is gone (broken pipe, closed)."""
    try:
        conn.send(item)
        return True
    except (OSError, EOFError, ValueError):
        return False


class RenderWorker:
    """One sensor's render process, seen from the simulator's main process.

    on_message(data, render_ms) is called on this object's reader thread for every rendered
    message (already encoded); on_error(text) for a failed render. submit() and add_walker()
    never raise: a worker that died is reported by `alive` and restarted by the caller."""

    def __init__(self, spec: WorkerSpec, on_message: Callable[[bytes, float], None],
                 on_error: Callable[[str], None] | None = None) -> None:
        if spec.kind not in KINDS:
            raise ValueError(f"render worker kind {spec.kind!r}: one of {KINDS}")
        self.spec = spec
        self._on_message, self._on_error = on_message, on_error or (lambda text: None)
        ctx = mp.get_context("spawn")  # no fork: the parent runs Zenoh and MAVLink threads
        self._conn, child = ctx.Pipe(duplex=True)
        self._proc = ctx.Process(target=_worker_main, args=(spec, child), name=f"sim-render-{spec.kind}", daemon=True)
        self._ready = threading.Event()
        self._failed: str | None = None
        self._send_lock = threading.Lock()
        self.superseded = 0
        self.rendered = 0
        self.build_s: float | None = None
        self._proc.start()
        child.close()
        self._reader = threading.Thread(target=self._read, name=f"render-rx-{spec.kind}", daemon=True)
        self._reader.start()

    @property
    def alive(self) -> bool:
        return self._proc.is_alive() and self._failed is None

    @property
    def pid(self) -> int | None:
        return self._proc.pid

    def wait_ready(self, timeout_s: float) -> None:
        """Until the worker has built its world; raises RuntimeError if it failed or timed out."""
        deadline = time.monotonic() + timeout_s
        while not self._ready.wait(0.1):
            if self._failed is not None or not self._proc.is_alive():
                raise RuntimeError(f"{self.spec.kind} render worker failed to start: "
                                   f"{self._failed or f'exit code {self._proc.exitcode}'}")
            if time.monotonic() > deadline:
                raise RuntimeError(f"{self.spec.kind} render worker not ready after {timeout_s:.0f} s")

    def submit(self, stamp_ns: int, sim_t_s: float, poses: np.ndarray, seq: int) -> bool:
        """Send a job; False (nothing sent) before the worker is ready or after it died: a job
        sent while it still builds its world would sit in the pipe and block the sender."""
        if not self._ready.is_set():
            return False
        return self._send(("job", int(stamp_ns), float(sim_t_s), np.ascontiguousarray(poses), int(seq)))

    def add_walker(self, path_xy: np.ndarray, speed_mps: float, start_s: float, height_m: float) -> bool:
        """Queued in the pipe even before the worker is ready (small), applied in order."""
        return self._send(("walker", np.asarray(path_xy, float), float(speed_mps), float(start_s), float(height_m)))

    def stop(self, timeout_s: float = 3.0) -> None:
        self._send(("stop",))
        self._proc.join(timeout_s)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(1.0)
        self._conn.close()
        self._reader.join(1.0)

    def _send(self, item: tuple) -> bool:
        if not self._proc.is_alive():
            return False
        with self._send_lock:
            return _send(self._conn, item)

    def _read(self) -> None:
        while True:
            try:
                item = self._conn.recv()
            except (EOFError, OSError, ValueError):
                return
            tag = item[0]
            if tag == "msg":
                _, data, ms, superseded = item
                self.rendered += 1
                self.superseded += superseded
                try:
                    self._on_message(data, ms)
                except Exception as e:  # publishing failed: report, keep reading
                    self._on_error(f"publish: {e!r}")
            elif tag == "ready":
                self.build_s = float(item[1])
                self._ready.set()
            elif tag == "error":
                self._on_error(str(item[1]))
            elif tag == "failed":
                self._failed = str(item[1])
                self._on_error(self._failed)


# ---- the worker process ---------------------------------------------------------------------

def _worker_main(spec: WorkerSpec, conn) -> None:
    # Ctrl-C in a terminal and systemd's KillSignal reach the whole process group: the worker
    # ends when its parent says so or its pipe closes, never half-way through on SIGINT
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    from services.runtime import setup_logging

    setup_logging(spec.log_level, f"sim-render-{spec.kind}")
    try:
        render = _Renderer(spec)
    except Exception as e:  # a scenario that does not build: the parent says why and stops
        log.exception("%s render worker could not start", spec.kind)
        conn.send(("failed", repr(e)))
        return
    conn.send(("ready", render.build_s))
    render.serve(conn)


class _Renderer:
    def __init__(self, spec: WorkerSpec) -> None:
        from .camera import Camera
        from .lidar import Lidar
        from .scenario import load_scenario
        from .world import SimWorld

        t0 = time.perf_counter()
        self.spec = spec
        scn = load_scenario(spec.scenario, seed=spec.seed).resolved()
        self.world = SimWorld.from_scenario(scn)
        self.sensor = Camera.from_config(scn.camera, seed=scn.seed) if spec.kind == "camera" else \
            Lidar.from_config(scn.lidar, seed=scn.seed)
        self.build_s = time.perf_counter() - t0
        self._job = None
        self._cv = threading.Condition()
        self._stop = False
        self._superseded = 0

    def serve(self, conn) -> None:
        rx = threading.Thread(target=self._receive, args=(conn,), name="render-jobs", daemon=True)
        rx.start()
        while True:
            with self._cv:
                self._cv.wait_for(lambda: self._job is not None or self._stop, 0.5)
                if self._stop:
                    return
                job, self._job = self._job, None
                superseded, self._superseded = self._superseded, 0
            if job is None:
                continue
            _, stamp_ns, sim_t_s, poses, seq = job
            t0 = time.perf_counter()
            try:
                data = self._render(stamp_ns, sim_t_s, poses, seq)
            except Exception as e:  # a failed render is a dropped frame, not a dead sensor
                log.exception("%s render failed", self.spec.kind)
                if not _send(conn, ("error", f"render: {e!r}")):
                    return
                continue
            if not _send(conn, ("msg", data, (time.perf_counter() - t0) * 1e3, superseded)):
                return

    def _receive(self, conn) -> None:
        while True:
            try:
                item = conn.recv()
            except (EOFError, OSError, ValueError):
                item = ("stop",)
            tag = item[0]
            if tag == "job":
                with self._cv:
                    if self._job is not None:
                        self._superseded += 1
                    self._job = item
                    self._cv.notify()
            elif tag == "walker":
                _, path, speed, start_s, height = item
                self.world.add_walker(path, speed, start_s, height)
            else:
                with self._cv:
                    self._stop = True
                    self._cv.notify()
                return

    def _render(self, stamp_ns: int, sim_t_s: float, poses: np.ndarray, seq: int) -> bytes:
        return render_message(self.spec.kind, self.sensor, self.world, stamp_ns, sim_t_s, poses, seq,
                              self.spec.camera_jpeg).encode()


def render_message(kind: str, sensor, world, stamp_ns: int, sim_t_s: float, poses: np.ndarray, seq: int,
                   camera_jpeg: bool = False):
    """Render one camera frame (poses: (4,4) T_map_camera) or LiDAR sweep (poses: (C,4,4)
    T_map_lidar per column) and return its bus message (CameraImage or PointCloud)."""
    from shared_schema import messages as msg

    # the scene (walkers, noise streams) runs on physics time, as the touchdown verdict does;
    # the message carries the wall-clock stamp of that moment (SimService.stamp)
    scene_ns = int(round(sim_t_s * 1e9))
    if kind == "camera":
        rgb = sensor.render_rgb(world, poses, stamp_ns=scene_ns)
        ci = sensor.info
        info = msg.CameraInfo(ci.width, ci.height, np.asarray(ci.K, float), np.asarray(ci.D, float), ci.frame_id)
        if camera_jpeg:
            import cv2

            ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])
            if not ok:
                raise RuntimeError("JPEG encoding failed")
            return msg.CameraImage(stamp_ns, seq, "jpeg", None, jpg.tobytes(), info)
        return msg.CameraImage(stamp_ns, seq, "rgb8", rgb, None, info)
    sw = sensor.render(world, poses, stamp_ns=scene_ns)
    t_off = np.round(sw.time_offset_s.astype(np.float64) * 1e9).astype(np.int32)
    return msg.PointCloud(stamp_ns, seq, sw.frame_id, sw.xyz_m.astype(np.float32), sw.intensity.astype(np.float32),
                          t_off, sw.ring.astype(np.uint16))
