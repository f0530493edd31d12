"""tools/soak.py's verdict on sampled health and memory (the 10-minute run itself is a
benchmark, BENCHMARKS.md), and its memory reading on a real process tree."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import time

import pytest

from tools.soak import (
    POLICY_DROPS,
    cpu_seconds,
    markdown,
    memory_bytes,
    process_tree_cpu,
    process_tree_memory,
    verdict,
)


@contextlib.contextmanager
def _child(code: str, ready, timeout_s: float = 20.0):
    """A Python child running `code`, yielded once ready(pid) holds (or after timeout_s); killed
    and reaped on the way out."""
    child = subprocess.Popen([sys.executable, "-c", code])
    try:
        deadline = time.monotonic() + timeout_s
        while not ready(child.pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        yield child
    finally:
        child.kill()
        child.wait()


def _s(t, rss, drops=None, rate=10.0):
    return {"t": t, "rss": rss, "rates": {"vision": {"rx:sensors/camera/image": rate}},
            "drops": {"mapping": drops or {}}, "counters": {}}


def test_verdict_measures_growth_after_warm_up_and_flags_drops_beyond_the_policy():
    mb = 2**20
    samples = [_s(0, {"vision": 100 * mb}), _s(30, {"vision": 400 * mb}),  # start-up growth: ignored
               _s(60, {"vision": 500 * mb}, {"stale_sweep": 3}, 9.0),
               _s(120, {"vision": 510 * mb}, {"stale_sweep": 9, "lio:points_dropped_range": 500}, 10.0),
               _s(180, {"vision": 515 * mb}, {"stale_sweep": 12, "lio:points_dropped_range": 900}, 11.0)]
    v = verdict(samples, warmup_s=60)
    assert v["memory"]["vision"]["growth"] == pytest.approx(0.03) and v["memory_ok"]
    assert v["drops"] == {"mapping": {"stale_sweep": 9, "lio:points_dropped_range": 900}} and v["drops_ok"]
    r = v["rates"]["vision"]["rx:sensors/camera/image"]
    assert (r["median"], r["min"], r["max"]) == (10.0, 9.0, 11.0) and r["cv"] == pytest.approx(0.082, abs=1e-3)
    samples[-1]["rss"]["vision"] = 530 * mb  # +6%
    samples[-1]["drops"]["mapping"]["decode:sensors/lidar/points"] = 2
    v = verdict(samples, warmup_s=60)
    assert not v["memory_ok"] and not v["drops_ok"]
    assert v["drops_beyond_policy"] == {"mapping": {"decode:sensors/lidar/points": 2}}
    assert "stale_frame" in POLICY_DROPS
    with pytest.raises(ValueError, match="run longer"):
        verdict(samples[:3], warmup_s=60)


def test_memory_of_a_process_and_its_children():
    def rss(pid):
        m = memory_bytes(pid)
        return None if m is None else m["rss"]

    def tree_rss(pid):
        m = process_tree_memory(pid)
        return None if m is None else m["rss"]

    assert rss(os.getpid()) > 10 * 2**20
    code = "import time; b = bytearray(80 * 2**20); time.sleep(30)"
    with _child(code, lambda pid: (rss(pid) or 0) >= 80 * 2**20) as child:
        assert tree_rss(os.getpid()) >= rss(os.getpid()) + 80 * 2**20
    assert rss(child.pid) is None and tree_rss(child.pid) is None


def test_verdict_reports_the_late_slope_and_the_map_sizes():
    # a step then flat (the late slope ~0) against a steady leak of 2 MB/min; the mapping
    # service's map gauges are carried from the first sample after the warm-up to the last
    mb = 2**20
    step = [_s(t, {"mapping": (300 if t < 200 else 380) * mb, "leaky": (200 + 2 * t / 60) * mb})
            for t in range(0, 601, 20)]
    for s in step:
        s["counters"] = {"mapping": {"semantic_voxels": 1000 + s["t"], "semantic_capacity": 2048 if s["t"] < 200 else 4096,
                                     "sweeps_registered": s["t"] * 10}}
    v = verdict(step, warmup_s=120)
    assert v["memory"]["mapping"]["growth"] == pytest.approx(380 / 300 - 1, abs=1e-3) and not v["memory_ok"]
    assert v["memory"]["mapping"]["late_mb_per_min"] == pytest.approx(0.0, abs=1e-6)
    assert v["memory"]["leaky"]["late_mb_per_min"] == pytest.approx(2.0, abs=1e-3)
    assert v["map_sizes"] == {"mapping": {"semantic_voxels": [1120, 1600], "semantic_capacity": [2048, 4096]}}
    from tools.soak import markdown

    text = markdown(v)
    assert "+0.00" in text and "+2.00" in text and "semantic_capacity 2048 -> 4096" in text


def test_private_and_shared_memory_of_a_process():
    # a child that holds 40 MB of its own and maps 24 MB of a /dev/shm file: the shared pages
    # count in its RSS and in `shm`, not in `private`
    code = ("import mmap, os, time\n"
            "own = bytearray(40 * 2**20)\n"
            "fd = os.open('/dev/shm/lars-soak-test-%d' % os.getpid(), os.O_RDWR | os.O_CREAT)\n"
            "os.ftruncate(fd, 24 * 2**20)\n"
            "m = mmap.mmap(fd, 24 * 2**20)\n"
            "m[:] = b'x' * (24 * 2**20)\n"
            "print('ready', flush=True)\n"
            "time.sleep(30)\n")
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "ready"
        m = memory_bytes(child.pid)
        mb = 2**20
        assert 24 * mb <= m["shm"] <= 25 * mb, m
        assert m["private"] >= 40 * mb and m["private"] < m["rss"] - 23 * mb, m
        assert process_tree_memory(child.pid)["shm"] == m["shm"]  # no children: itself
    finally:
        child.kill()
        child.wait()
        os.unlink(f"/dev/shm/lars-soak-test-{child.pid}")
    assert memory_bytes(child.pid) is None


def test_the_verdict_judges_private_memory_by_window_medians():
    # RSS swings with a search's phase and steps when a shared pool is mapped; private memory is
    # flat: the verdict passes on private memory and still reports the RSS ends
    mb = 2**20
    samples = []
    for t in range(0, 601, 5):
        swing = 60 * mb if (t // 5) % 3 == 0 else 0
        shm = (32 if t < 300 else 64) * mb
        s = _s(t, {"mapping": 300 * mb + swing + shm})
        s["private"] = {"mapping": 300 * mb + swing}
        s["shm"] = {"mapping": shm}
        samples.append(s)
    v = verdict(samples, warmup_s=120)
    m = v["memory"]["mapping"]
    assert v["memory_judged_on"] == "private" and v["memory_ok"], m
    assert m["private_growth"] == pytest.approx(0.0, abs=1e-9) and m["shm_start_mb"] == 32 and m["shm_end_mb"] == 64
    assert m["growth"] > 0.05, "the RSS ends are still reported"
    for s in samples:  # a real leak of private memory fails
        s["private"]["mapping"] += int(s["t"] * 0.1 * mb)
    v = verdict(samples, warmup_s=120)
    assert not v["memory_ok"] and v["memory"]["mapping"]["private_growth"] > 0.05
    from tools.soak import markdown

    assert "private memory, window medians" in markdown(v)


def test_cpu_time_of_a_busy_child_counts_in_its_parents_tree():
    code = "import time\nt = time.time()\nwhile time.time() - t < 30: pass"
    with _child(code, lambda pid: (cpu_seconds(pid) or 0.0) >= 1.0) as child:
        busy = cpu_seconds(child.pid)
        assert busy is not None and busy >= 1.0  # a spinning loop: about a second per second
        # the parent's tree holds its own time and the child's (read after the child's)
        assert process_tree_cpu(os.getpid()) >= cpu_seconds(os.getpid()) + busy - 0.05
    assert cpu_seconds(child.pid) is None and process_tree_cpu(child.pid) is None


def test_the_verdict_gives_each_processs_share_of_a_core():
    mb = 2**20
    samples = [dict(_s(t, {"vision": 100 * mb}), cpu_s={"vision": c, "sim": 2 * c}) for t, c in
               ((0, 0.0), (60, 10.0), (120, 40.0), (180, 70.0))]
    v = verdict(samples, warmup_s=60)
    assert v["cpu_cores"] == {"vision": pytest.approx(0.5), "sim": pytest.approx(1.0)}
    for t, smp in zip((0, 60, 120, 180), samples, strict=True):  # frames skipped, IMU samples taken
        smp["counters"] = {"sim": {"camera_frames_skipped": 5 + (t > 60) * 3, "render_camera_ms_p50": 40},
                           "mapping": {"lio:imu": 200 * t}}
    rt = verdict(samples, warmup_s=60)["realtime"]
    assert rt == {"sim:camera_frames_skipped": 3, "mapping:lio:imu_samples_per_s": 200.0}
    assert "sim:camera_frames_skipped 3" in markdown(verdict(samples, warmup_s=60))
    samples[-1]["cpu_s"]["sim"] = None  # gone at the end: no share
    assert "sim" not in verdict(samples, warmup_s=60)["cpu_cores"]
