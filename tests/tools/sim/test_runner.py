"""The real-time simulator as a process: sensors on the bus, consistent stamps, truth on sim/**."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from support.net import free_port

from services.runtime import Bus, LivelinessWatcher, open_session
from shared_schema import Keys
from shared_schema import messages as msg
from shared_schema.keys import CAMERA_IMAGE, IMU, LIDAR_POINTS, SIM_TRUTH, SIM_WALKER
from shared_schema.rotation import quat_xyzw_to_rot
from tools.sim.runner import TruthBuffer, calibration_for
from tools.sim.scenario import load_scenario


def test_truth_buffer_interpolates_position_and_attitude():
    from types import SimpleNamespace

    buf = TruthBuffer(seconds=1.0, rate_hz=100.0)
    for i in range(300):  # wraps around the ring
        t = i * 0.01
        yaw = 0.5 * t
        buf.add(SimpleNamespace(time_s=t, position_map_m=np.array([t, 2 * t, 0.0]), velocity_map_m_s=np.array([1, 2, 0.0]),
                                accel_map_m_s2=np.zeros(3), quat_map_body_xyzw=np.array([0, 0, np.sin(yaw / 2), np.cos(yaw / 2)]),
                                omega_body_rad_s=np.array([0, 0, 0.5])))
    p, q, v, a, w = buf.sample(np.array([2.505, 2.9]))
    assert np.allclose(p[0], [2.505, 5.01, 0], atol=1e-9), p[0]
    yaw = 2 * np.arctan2(q[:, 2], q[:, 3])
    assert np.allclose(yaw, [0.5 * 2.505, 0.5 * 2.9], atol=1e-4), yaw


def test_sim_process_publishes_sensors_in_real_time(tmp_path, client_settings, router_endpoint, subprocess_env):
    keys = Keys("simt")
    got = {"cam": [], "lidar": [], "imu": [], "truth": []}
    with open_session(client_settings) as s:
        bus = Bus(s, keys)
        bus.subscribe(CAMERA_IMAGE, lambda m: got["cam"].append((time.time_ns(), m)))
        bus.subscribe(LIDAR_POINTS, lambda m: got["lidar"].append((time.time_ns(), m.stamp_ns, m.xyz.shape[0],
                                                                     int(m.t_offset_ns.max()), int(m.ring.max()))))
        sweeps: list = []
        bus.subscribe(LIDAR_POINTS, sweeps.append)
        bus.subscribe(IMU, lambda m: got["imu"].append(m))
        bus.subscribe(SIM_TRUTH, lambda m: got["truth"].append(m))
        health: list = []
        bus.subscribe_raw(keys.health("sim"), msg.Health, health.append)
        watcher = LivelinessWatcher(s, keys)
        proc = subprocess.Popen([sys.executable, "-m", "services.runtime.cli", "sim", "--scenario", "default", "--seed", "3",
                                 "--vehicle-id", "simt", "--connect", router_endpoint, "--mavlink-port", str(free_port()),
                                 "--render", "process"],
                                env=subprocess_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            assert watcher.wait_for("sim", True, timeout_s=60), "sim never came up"
            deadline = time.monotonic() + 30
            while not (got["imu"] and got["lidar"] and got["cam"]) and time.monotonic() < deadline:
                time.sleep(0.1)
            for v in got.values():
                v.clear()
            t0 = time.monotonic()
            time.sleep(6.0)
            dt = time.monotonic() - t0
            imu_window, lidar_window = list(got["imu"]), list(got["lidar"])  # normal running; faults come below
            # a person sent on sim/walker walks 2 m towards a spot 3 m east of the vehicle and stops
            before = list(sweeps[-5:])
            walker = bus.publisher(SIM_WALKER)
            time.sleep(1.0)  # the new publisher learns of the simulator's subscription
            walker.put(msg.SimWalker(time.time_ns(), np.array([[3.0, -2.0], [3.0, 0.0]]), 2.0))
            time.sleep(3.0)
            person = list(sweeps[-5:])
            # the LiDAR's render process killed: the simulator starts another and sweeps go on
            pid = health[-1].counters.get("render_pid:lidar") if health else None
            assert pid and pid != proc.pid, f"no LiDAR render process in health: {health[-1:]}"
            os.kill(pid, signal.SIGKILL)
            t_kill = time.time_ns()
            time.sleep(1.0)
            n_kill = len(sweeps)
            deadline = time.monotonic() + 60
            while len(sweeps) < n_kill + 3 and time.monotonic() < deadline:
                time.sleep(0.2)
            after_kill = [sw for sw in sweeps[n_kill:] if sw.stamp_ns > t_kill]
            time.sleep(1.5)
            restarted = health[-1].counters
        finally:
            proc.send_signal(signal.SIGINT)
            out, _ = proc.communicate(timeout=15)
        watcher.close()
    assert proc.returncode == 0, out[-3000:]
    # IMU: every sample, in order, at 200 Hz
    st = np.concatenate([m.stamp_ns for m in imu_window])
    assert np.all(np.diff(st) > 0), "IMU stamps not strictly increasing"
    rate = (len(st) - 1) / ((st[-1] - st[0]) / 1e9)
    assert abs(rate - 200) < 2, f"IMU at {rate:.1f} Hz"
    acc = np.concatenate([m.accel_mps2 for m in imu_window])
    assert abs(np.median(acc[:, 2]) - 9.81) < 0.1, "IMU at rest on the ground does not read gravity"
    # camera and LiDAR keep coming (their real-time rates are benchmarked, not asserted here: this
    # machine is shared and a loaded CPU slows ray casting)
    assert len(got["cam"]) >= 3, f"{len(got['cam'])} frames in {dt:.1f} s"
    assert len(got["lidar"]) >= 3, f"{len(got['lidar'])} sweeps in {dt:.1f} s"
    cam_seq = [m.seq for _, m in got["cam"]]
    assert cam_seq == sorted(cam_seq) and len(set(cam_seq)) == len(cam_seq), "camera frames out of order or repeated"
    # a sweep covers ~100 ms, uses all 32 rings, and its stamp is the sweep start on the IMU clock
    _, stamp, n, tmax, rmax = lidar_window[-1]
    assert n > 10_000 and rmax == 31, (n, rmax)
    assert 90e6 <= tmax <= 100e6, f"last point {tmax / 1e6:.1f} ms after the sweep start"
    assert st[0] - 2e9 < stamp < st[-1] + 1e9, "LiDAR and IMU stamps are not on one clock"
    frame = got["cam"][-1][1]
    assert frame.data.shape == (frame.info.height, frame.info.width, 3) and frame.data.std() > 5
    # the person stands where it was sent: the LiDAR (a downward dome 0.1 m above the ground,
    # which reaches the bare ground only within ~2 m) now has returns there, on the person
    tr = got["truth"][-1]
    T_bl = calibration_for(load_scenario("default", seed=3).resolved()).matrix("T_body_lidar")
    R = quat_xyzw_to_rot(tr.quat_xyzw)

    def returns_at_person(sws):
        n = []
        for sw in sws:
            p = (np.asarray(sw.xyz, float) @ T_bl[:3, :3].T + T_bl[:3, 3]) @ R.T + tr.position_m
            n.append(int((np.hypot(p[:, 0] - 3.0, p[:, 1]) <= 0.5).sum()))
        return n

    n_before, n_after = returns_at_person(before), returns_at_person(person)
    assert max(n_before) <= 2 and min(n_after) >= 10, f"returns at (3, 0) per sweep: before {n_before}, after {n_after}"
    assert len(after_kill) >= 3, f"{len(after_kill)} sweeps after the LiDAR render process was killed"
    assert restarted.get("render_process_restarts:lidar") == 1 and restarted.get("render_pid:lidar") != pid, restarted
    # truth: the vehicle sits still on the ground
    z = np.array([m.position_m[2] for m in got["truth"]])
    assert len(z) > 5 and np.ptp(z) < 0.01, f"{len(z)} truth messages, vehicle moved on the ground by {np.ptp(z)} m"


def test_shipped_sim_calibration_matches_the_simulated_mounts():
    from services.runtime.calibration import load_calibration
    from tools.sim.runner import calibration_for
    from tools.sim.scenario import load_scenario

    shipped = load_calibration(Path(__file__).resolve().parents[3] / "deploy" / "calibration" / "sim_uav.toml")
    truth = calibration_for(load_scenario("default"))
    for name in ("T_body_camera", "T_body_lidar", "T_body_imu"):
        assert np.allclose(shipped.matrix(name), truth.matrix(name), atol=1e-9), name


def test_the_ground_goes_on_beyond_the_worlds_edge(tmp_path):
    # A vehicle that flies off the terrain must not stop the physics: the ground there is the
    # edge's height (an evaluation flight followed a road to y = 100 m, the ground came back NaN
    # and every physics step raised from then on).
    from tools.sim.runner import ground_height_fn
    from tools.sim.vehicle import MultirotorSim
    from tools.sim.world import SimWorld

    p = tmp_path / "edge.toml"
    p.write_text('name = "edge"\nseed = 2\n[world]\nsize_m = 40.0\nresolution_m = 0.5\nbase_class = "grass"\n'
                 'relief_m = 0.5\nrelief_wavelength_m = 20.0\n')
    world = SimWorld.from_scenario(load_scenario(str(p)).resolved())
    ground = ground_height_fn(world)
    x1, y1 = world.x0 + world.size_m, world.y0 + world.size_m
    z_edge = ground(x1 - 0.01, 3.0)
    assert np.isfinite(z_edge) and np.isnan(float(np.asarray(world.height_at(x1 + 5.0, 3.0)).reshape(-1)[0]))
    assert abs(ground(x1 + 30.0, 3.0) - z_edge) < 0.02 and np.isfinite(ground(world.x0 - 9.0, y1 + 9.0))
    sim = MultirotorSim(ground, initial_xy_map_m=(x1 + 20.0, 0.0))
    for _ in range(50):
        sim.step(0.004)
    assert np.all(np.isfinite(sim.truth().position_map_m))
