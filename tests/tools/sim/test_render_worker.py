"""The simulator's render processes (tools/sim/render_worker.py): a worker builds the same world
from the same scenario and seed and renders exactly what the main process would; walkers sent
at run time reach it; a scenario that does not build is reported; a dead worker says so."""

from __future__ import annotations

import os
import signal
import threading
import time

import numpy as np
import pytest

from shared_schema import decode_as
from shared_schema import messages as msg
from tools.sim.camera import Camera
from tools.sim.lidar import Lidar
from tools.sim.render_worker import RenderWorker, WorkerSpec, render_message
from tools.sim.scenario import load_scenario
from tools.sim.world import SimWorld

pytestmark = pytest.mark.timeout(180)

SMALL = """name = "render_worker"
seed = 5

[world]
size_m = 60.0
resolution_m = 0.5
base_class = "grass"

[camera]
width = 160
height = 96

[lidar]
n_beams = 16
n_columns = 360

[[features]]
type = "pad"
center_m = [4.0, 0.0]
size_m = [8.0, 8.0]
"""


class _Inbox:
    def __init__(self) -> None:
        self.items: list[tuple[bytes, float]] = []
        self.errors: list[str] = []
        self.cv = threading.Condition()

    def on_message(self, data: bytes, ms: float) -> None:
        with self.cv:
            self.items.append((data, ms))
            self.cv.notify_all()

    def on_error(self, text: str) -> None:
        self.errors.append(text)

    def wait(self, n: int, timeout_s: float = 30.0) -> list[tuple[bytes, float]]:
        with self.cv:
            assert self.cv.wait_for(lambda: len(self.items) >= n, timeout_s), (
                f"{len(self.items)} of {n} messages; errors {self.errors}")
            return list(self.items)


@pytest.fixture(scope="module")
def scenario_file(tmp_path_factory):
    p = tmp_path_factory.mktemp("scn") / "small.toml"
    p.write_text(SMALL)
    return str(p)


def _pose(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def test_the_worker_renders_what_the_main_process_would(scenario_file):
    scn = load_scenario(scenario_file).resolved()
    world = SimWorld.from_scenario(scn)
    cam, lidar = Camera.from_config(scn.camera, seed=scn.seed), Lidar.from_config(scn.lidar, seed=scn.seed)
    T_cam = _pose(2.0, 1.0, 12.0) @ cam.T_body_camera
    T_lid = np.broadcast_to(_pose(2.0, 1.0, 6.0) @ lidar.T_body_lidar, (lidar.n_columns, 4, 4)).copy()
    boxes = {k: _Inbox() for k in ("camera", "lidar")}
    workers = {k: RenderWorker(WorkerSpec(k, scenario_file, None), boxes[k].on_message, boxes[k].on_error)
               for k in boxes}
    try:
        for w in workers.values():
            w.wait_ready(120)
        assert workers["camera"].submit(111, 3.25, T_cam, 7) and workers["lidar"].submit(222, 3.25, T_lid, 9)
        cam_msg = decode_as(msg.CameraImage, boxes["camera"].wait(1)[0][0])
        lid_msg = decode_as(msg.PointCloud, boxes["lidar"].wait(1)[0][0])
    finally:
        for w in workers.values():
            w.stop()
    # bit-identical to the in-process render of the same job (same world, seed, noise stream)
    ref_cam = render_message("camera", cam, world, 111, 3.25, T_cam, 7)
    ref_lid = render_message("lidar", lidar, world, 222, 3.25, T_lid, 9)
    assert (cam_msg.stamp_ns, cam_msg.seq) == (111, 7) and (lid_msg.stamp_ns, lid_msg.seq) == (222, 9)
    np.testing.assert_array_equal(cam_msg.data, ref_cam.data)
    np.testing.assert_array_equal(lid_msg.xyz, ref_lid.xyz)
    np.testing.assert_array_equal(lid_msg.ring, ref_lid.ring)
    assert lid_msg.xyz.shape[0] > 1000 and cam_msg.data.std() > 5
    for w in workers.values():
        assert not w.alive, "a stopped worker is still running"


def test_a_walker_sent_at_run_time_reaches_the_worker(scenario_file):
    box = _Inbox()
    w = RenderWorker(WorkerSpec("lidar", scenario_file, None), box.on_message, box.on_error)
    lidar = Lidar.from_config(load_scenario(scenario_file).resolved().lidar)
    T = np.broadcast_to(_pose(0.0, 0.0, 4.0) @ lidar.T_body_lidar, (lidar.n_columns, 4, 4)).copy()

    def near_person(data: bytes) -> int:
        xyz = decode_as(msg.PointCloud, data).xyz.astype(float)
        p = xyz @ T[0][:3, :3].T + T[0][:3, 3]
        return int(((np.hypot(p[:, 0] - 2.0, p[:, 1]) <= 0.4) & (p[:, 2] > 0.5)).sum())

    try:
        w.wait_ready(120)
        assert w.submit(1, 1.0, T, 1)
        before = near_person(box.wait(1)[0][0])
        # a person standing at (2, 0) from t = 0 on (a two-point path ending there)
        assert w.add_walker(np.array([[2.0, -0.5], [2.0, 0.0]]), 1.0, 0.0, 1.8)
        assert w.submit(2, 5.0, T, 2)
        after = near_person(box.wait(2)[1][0])
    finally:
        w.stop()
    assert before == 0 and after >= 5, f"returns on the person: before {before}, after {after}"


def test_a_scenario_that_does_not_build_is_reported(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(SMALL.replace('base_class = "grass"', 'base_class = "lava"'))
    box = _Inbox()
    w = RenderWorker(WorkerSpec("camera", str(bad), None), box.on_message, box.on_error)
    try:
        with pytest.raises(RuntimeError, match="failed to start"):
            w.wait_ready(60)
        assert not w.submit(1, 0.0, np.eye(4), 1), "a job was sent to a worker that never started"
    finally:
        w.stop()
    assert box.errors and "lava" in box.errors[0], box.errors


def test_a_killed_worker_is_reported_dead(scenario_file):
    box = _Inbox()
    w = RenderWorker(WorkerSpec("camera", scenario_file, None), box.on_message, box.on_error)
    try:
        w.wait_ready(120)
        assert w.alive
        os.kill(w.pid, signal.SIGKILL)
        deadline = time.monotonic() + 5
        while w.alive and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not w.alive
        assert not w.submit(1, 0.0, np.eye(4), 1)
    finally:
        w.stop()
