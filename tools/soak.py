"""Soak: the whole system for N minutes at its steady load (issue 9).

    python -m tools.soak [--minutes 10] [--warmup-s 120] [--scenario default] [--out out/soak] [--render process]

The router, the simulator, vision, mapping and flight run as processes (tools.closed_loop); the
vehicle takes off and flies a long search pattern at search altitude for the whole run (no
candidate is ever big enough), so every service keeps working: the simulator renders, vision
segments every frame, mapping registers every sweep and searches sites, flight streams
setpoints. Every `--sample-s` the tool reads each process's resident memory (/proc/PID/smaps),
its CPU time (/proc/PID/stat, children included) and the last health message of each service.

Verdict, after the warm-up:
- memory: each process's RSS at the end within 5% of its RSS at the end of the warm-up;
- drops: none beyond the newest-frame policy (POLICY_DROPS: a frame or sweep replaced by a
  newer one before it was processed, and the LiDAR points the range filter removes);
- rates: per service topic, the median and the spread (min, max, coefficient of variation) of
  the health rates sampled after the warm-up;
- CPU: each process's mean share of one core over the window (what each service costs, and
  whether the host had any left: the cores' sum against os.cpu_count()).
Writes `<out>/soak.json` and prints a markdown summary (BENCHMARKS.md). Exit 0 when memory and
drops pass, 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger("soak")

# drops that are the newest-frame policy or a sensor filter, not lost data
POLICY_DROPS = ("stale_frame", "stale_sweep", "lio:points_dropped_range", "lio:points_dropped_nonfinite")
MEMORY_GROWTH_LIMIT = 0.05

# no candidate is ever big enough: the vehicle flies a small, slow search pattern at search
# altitude for the whole run (a 20 m lawnmower with 5 m legs at 0.15 m/s: ~120 m, 13 minutes),
# over ground the sensors saw in the warm-up, so the map stops growing and what grows is a leak
# (a 120 m pattern grew mapping's RSS by 80% over new ground: the map, bounded by max_voxels)
SOAK_MISSION = {"candidate_min_area_m2": 1e9, "candidate_min_area_px": 10**9, "search_extent_m": 20.0,
                "search_leg_m": 5.0, "max_xy_speed_m_s": 0.15, "search_timeout_s": 1e6}

def soak_battery_mah(total_s: float) -> float:
    """The simulated battery for a soak of total_s: the default 5000 mAh reaches the mission's
    25% low-battery landing after ~620 s of this search (sessions 9-11), which ends the steady
    load; twice what the run needs, as a tethered or swapped-battery test would give."""
    return 5000.0 * max(1.0, 2.0 * total_s / 620.0)


def memory_bytes(pid: int) -> dict[str, int] | None:
    """A process's memory from /proc/PID/smaps, bytes: `rss`; `private` (its own pages:
    Private_Clean + Private_Dirty outside /dev/shm); `shm` (resident pages of /dev/shm mappings: Zenoh's
    shared-memory pools, which every process on the host that receives from a pool maps, so
    they count in each one's RSS but exist once). None when it is gone."""
    try:
        text = Path(f"/proc/{pid}/smaps").read_text()
    except OSError:
        return None
    out = {"rss": 0, "private": 0, "shm": 0}
    in_shm = False
    for line in text.splitlines():
        head = line.split(None, 1)[0] if line else ""
        if head.endswith(":"):
            key = head[:-1]
            if key in ("Rss", "Private_Clean", "Private_Dirty"):
                kb = int(line.split()[1]) * 1024
                if key == "Rss":
                    out["rss"] += kb
                    if in_shm:
                        out["shm"] += kb
                elif not in_shm:  # a pool's pages touched by this process alone count as its "Private"
                    out["private"] += kb
        elif "-" in head:  # a mapping's header: "start-end perms offset dev inode [path]"
            parts = line.split(None, 5)
            in_shm = len(parts) > 5 and parts[5].startswith("/dev/shm/")
    return out


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU time (s) of a process, all its threads, from /proc/PID/stat; None when
    it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text.rsplit(")", 1)[1].split()  # after "pid (comm)": state is field 3, utime 14, stime 15
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def process_tree_cpu(pid: int) -> float | None:
    """`cpu_seconds` of a process and its (living) children, summed."""
    own = cpu_seconds(pid)
    if own is None:
        return None
    return own + sum(cpu_seconds(c) or 0.0 for c in _children(pid))


def process_tree_memory(pid: int) -> dict[str, int] | None:
    """`memory_bytes` of a process and its children, summed."""
    own = memory_bytes(pid)
    if own is None:
        return None
    for child in _children(pid):
        for k, v in (memory_bytes(child) or {}).items():
            own[k] += v
    return own


def _children(pid: int) -> list[int]:
    out = []
    try:
        for tid in os.listdir(f"/proc/{pid}/task"):
            text = Path(f"/proc/{pid}/task/{tid}/children").read_text().split()
            out += [int(c) for c in text]
    except OSError:
        return out
    return out


@dataclass
class Sampler:
    sample_s: float
    samples: list[dict[str, Any]] = field(default_factory=list)
    _next: float = 0.0

    def __call__(self, t: float, procs, health) -> None:
        if t < self._next:
            return
        self._next = t + self.sample_s
        mem = {name: process_tree_memory(p.pid) for name, p in procs.items()}
        self.samples.append({
            "t": round(t, 1),
            "rss": {name: None if m is None else m["rss"] for name, m in mem.items()},
            "private": {name: None if m is None else m["private"] for name, m in mem.items()},
            "shm": {name: None if m is None else m["shm"] for name, m in mem.items()},
            "cpu_s": {name: process_tree_cpu(p.pid) for name, p in procs.items()},
            "rates": {name: dict(h.rates_hz) for name, h in health.items()},
            "drops": {name: dict(h.drops) for name, h in health.items()},
            "counters": {name: dict(h.counters) for name, h in health.items()},
        })


def verdict(samples: list[dict[str, Any]], warmup_s: float) -> dict[str, Any]:
    """Memory growth, drops beyond the policy and rate statistics after `warmup_s`."""
    after = [s for s in samples if s["t"] >= warmup_s]
    if len(after) < 2:
        raise ValueError(f"{len(after)} samples after the {warmup_s} s warm-up: run longer")
    first, last = after[0], after[-1]
    memory = {}
    for name, r0 in first["rss"].items():
        r1 = last["rss"].get(name)
        if r0 and r1:
            memory[name] = {"start_mb": round(r0 / 2**20, 1), "end_mb": round(r1 / 2**20, 1),
                            "growth": round(r1 / r0 - 1.0, 4)}
    drops: dict[str, dict[str, int]] = {}
    for name, d1 in last["drops"].items():
        d0 = first["drops"].get(name, {})
        grown = {k: v - d0.get(k, 0) for k, v in d1.items() if v - d0.get(k, 0) > 0}
        if grown:
            drops[name] = grown
    bad_drops = {n: {k: v for k, v in d.items() if k not in POLICY_DROPS} for n, d in drops.items()}
    bad_drops = {n: d for n, d in bad_drops.items() if d}
    rates: dict[str, dict[str, dict[str, float]]] = {}
    for name in last["rates"]:
        topics = sorted({k for s in after for k in s["rates"].get(name, {})})
        for topic in topics:
            v = np.array([s["rates"].get(name, {}).get(topic, np.nan) for s in after], float)
            v = v[np.isfinite(v)]
            if v.size == 0 or not np.any(v > 0):
                continue
            rates.setdefault(name, {})[topic] = {
                "median": round(float(np.median(v)), 2), "min": round(float(v.min()), 2),
                "max": round(float(v.max()), 2), "cv": round(float(v.std() / max(v.mean(), 1e-9)), 3)}
    # the growth's shape: the rate over the window's second half (a leak keeps its slope, a
    # plateau after a step goes flat) and the mapping service's map sizes (its arrays double
    # when full, a step in RSS that is data held, bounded by the map's own limits)
    late = [s for s in after if s["t"] >= (first["t"] + last["t"]) / 2]
    for name, m in memory.items():
        t = np.array([s["t"] for s in late if s["rss"].get(name)], float)
        r = np.array([s["rss"][name] for s in late if s["rss"].get(name)], float) / 2**20
        m["late_mb_per_min"] = round(float(np.polyfit(t, r, 1)[0]) * 60, 2) if t.size >= 3 else None
    gauges = {}
    for name, c1 in last["counters"].items():
        c0 = first["counters"].get(name, {})
        g = {k: [c0.get(k), v] for k, v in c1.items() if k.endswith(("_voxels", "_capacity"))}
        if g:
            gauges[name] = g
    # The criterion, where the samples have it: private memory (RSS less shared pages: Zenoh's
    # shared-memory pools mapped from /dev/shm, which grow when a pool adds a segment; 16 MB of
    # the vision service's ~28 MB step in every soak was a new 16 MB pool segment mapped at
    # ~150 s, session 12), as the median of the window's first and last `edge_s`
    # (mapping's RSS swings 20% with the phase of its 2 Hz site search: two single samples
    # measure that phase, not growth). RSS at the two ends is reported as before.
    edge_s = min(60.0, (last["t"] - first["t"]) / 3)
    head = [s for s in after if s["t"] <= first["t"] + edge_s]
    tail = [s for s in after if s["t"] >= last["t"] - edge_s]
    judged_on = "rss"
    for name, m in memory.items():
        p0 = [s["private"][name] for s in head if s.get("private", {}).get(name)]
        p1 = [s["private"][name] for s in tail if s.get("private", {}).get(name)]
        if p0 and p1:
            judged_on = "private"
            a, b = float(np.median(p0)), float(np.median(p1))
            m.update(private_start_mb=round(a / 2**20, 1), private_end_mb=round(b / 2**20, 1),
                     private_growth=round(b / a - 1.0, 4))
        h0 = [s["shm"][name] for s in head if s.get("shm", {}).get(name) is not None]
        h1 = [s["shm"][name] for s in tail if s.get("shm", {}).get(name) is not None]
        if h0 and h1:
            m.update(shm_start_mb=round(float(np.median(h0)) / 2**20, 1), shm_end_mb=round(float(np.median(h1)) / 2**20, 1))
    # real time: the simulator's frames and sweeps skipped over the window (a main-loop step
    # late by a period or more skips to the newest) or superseded (a render still busy with the
    # last when the next was due), and the IMU samples mapping's LIO took per second (the
    # simulator's 200 Hz arrives batched)
    realtime: dict[str, float] = {}
    for name, c1 in last["counters"].items():
        c0 = first["counters"].get(name, {})
        for k, v in c1.items():
            if k.endswith(("_skipped", "_superseded")):
                realtime[f"{name}:{k}"] = v - c0.get(k, 0)
        if "lio:imu" in c1 and last["t"] > first["t"]:
            realtime[f"{name}:lio:imu_samples_per_s"] = round((c1["lio:imu"] - c0.get("lio:imu", 0)) / (last["t"] - first["t"]), 1)
    # CPU: each process's mean share of one core over the window
    cpu = {}
    for name, c0 in first.get("cpu_s", {}).items():
        c1 = last.get("cpu_s", {}).get(name)
        if c0 is not None and c1 is not None and last["t"] > first["t"]:
            cpu[name] = round((c1 - c0) / (last["t"] - first["t"]), 3)
    key = "private_growth" if judged_on == "private" else "growth"
    mem_ok = all(m.get(key, m["growth"]) < MEMORY_GROWTH_LIMIT for m in memory.values())
    return {"warmup_s": warmup_s, "window_s": round(last["t"] - first["t"], 1), "memory": memory,
            "memory_ok": mem_ok, "memory_judged_on": judged_on, "edge_s": round(edge_s, 1), "map_sizes": gauges, "drops": drops, "drops_beyond_policy": bad_drops, "drops_ok": not bad_drops,
            "rates": rates, "cpu_cores": cpu, "realtime": realtime}


def markdown(v: dict[str, Any]) -> str:
    lines = [f"Window: {v['window_s']} s after a {v['warmup_s']:.0f} s warm-up.", "",
             "| process | RSS after warm-up MB | RSS at end MB | growth | second half MB/min "
             f"| private MB, median of the first / last {v.get('edge_s', 60):.0f} s | private growth | Zenoh pools mapped MB |",
             "|---|---|---|---|---|---|---|---|"]
    for name, m in v["memory"].items():
        slope = m.get("late_mb_per_min")
        priv = (f"{m['private_start_mb']} / {m['private_end_mb']} | {100 * m['private_growth']:+.1f}%"
                if "private_growth" in m else "- | -")
        shm = f"{m['shm_start_mb']} -> {m['shm_end_mb']}" if "shm_end_mb" in m else "-"
        lines.append(f"| {name} | {m['start_mb']} | {m['end_mb']} | {100 * m['growth']:+.1f}% | "
                     f"{'-' if slope is None else f'{slope:+.2f}'} | {priv} | {shm} |")
    for name, g in v.get("map_sizes", {}).items():
        lines.append("")
        lines.append(f"{name} map sizes (after warm-up -> end): "
                     + ", ".join(f"{k} {a} -> {b}" for k, (a, b) in sorted(g.items())))
    if v.get("realtime"):
        lines += ["", "Real time over the window: " + ", ".join(f"{k} {x}" for k, x in v["realtime"].items())]
    if v.get("cpu_cores"):
        lines += ["", f"CPU over the window, cores (of {os.cpu_count()}): "
                  + ", ".join(f"{n} {c:.2f}" for n, c in v["cpu_cores"].items())
                  + f"; sum {sum(v['cpu_cores'].values()):.2f}"]
    lines += ["", "| service | topic | median Hz | min | max | CV |", "|---|---|---|---|---|---|"]
    for name, topics in v["rates"].items():
        for topic, r in topics.items():
            lines.append(f"| {name} | {topic} | {r['median']} | {r['min']} | {r['max']} | {r['cv']} |")
    lines += ["", f"Drops in the window: {json.dumps(v['drops'])}",
              f"Beyond the newest-frame policy: {json.dumps(v['drops_beyond_policy']) or 'none'}",
              f"Memory {'PASS' if v['memory_ok'] else 'FAIL'} (< {100 * MEMORY_GROWTH_LIMIT:.0f}% growth of "
              f"{'private memory, window medians' if v.get('memory_judged_on') == 'private' else 'RSS'}), "
              f"drops {'PASS' if v['drops_ok'] else 'FAIL'}"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from tools.closed_loop import TrialOptions, run_trial

    p = argparse.ArgumentParser(prog="python -m tools.soak", description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=10.0)
    p.add_argument("--warmup-s", type=float, default=120.0)
    p.add_argument("--sample-s", type=float, default=5.0)
    p.add_argument("--scenario", default="default")
    p.add_argument("--seed", type=int)
    p.add_argument("--out", default="out/soak")
    p.add_argument("--render", choices=("thread", "process"), default="thread",
                   help="the simulator's camera/LiDAR rendering (SimConfig.render)")
    p.add_argument("--mapping", type=json.loads, default={}, metavar="JSON",
                   help='overrides of the mapping config tables, e.g. \'{"fusion": {"max_voxels": 300000}}\' '
                        "(a map that fills within the warm-up: what grows after it is not the map)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s soak %(levelname)s %(message)s")
    out = Path(args.out)
    sampler = Sampler(args.sample_s)
    t0 = time.time()
    total_s = args.warmup_s + 60 * args.minutes
    res = run_trial(out / "run", TrialOptions(scenario=args.scenario, seed=args.seed, mission=SOAK_MISSION,
                                             timeout_s=total_s, print_phases=True,
                                             sim={"render": args.render,
                                                  "vehicle": {"battery_capacity_mah": soak_battery_mah(total_s)}},
                                             mapping=args.mapping, on_poll=sampler))
    phases = [ph for _, ph, _ in res.phases]
    if res.outcome != "timeout" or "SEARCH" not in phases:
        log.error("the soak flight did not stay up searching: %s, phases %s", res.outcome, phases)
        v = None
    else:
        v = verdict(sampler.samples, args.warmup_s)
    report = {"command": " ".join(["python -m tools.soak", *(argv if argv is not None else sys.argv[1:])]),
              "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t0)), "machine": platform.processor()
              or platform.machine(), "cpus": os.cpu_count(), "outcome": res.outcome, "phases": res.phases,
              "verdict": v, "samples": sampler.samples}
    out.mkdir(parents=True, exist_ok=True)
    (out / "soak.json").write_text(json.dumps(report, indent=1))
    if v is None:
        return 1
    sys.stdout.write(markdown(v) + "\n")
    return 0 if v["memory_ok"] and v["drops_ok"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
