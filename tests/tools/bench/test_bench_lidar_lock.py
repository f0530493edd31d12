"""tools/bench/bench_lidar_lock.py: a rendered FINAL descent, the LIO with a walking prior, the lock."""

from __future__ import annotations

from tools.bench.bench_lidar_lock import markdown, run_flight


def test_the_lock_takes_most_of_the_walk_out_on_a_rendered_descent():
    """Random world 2 (BENCHMARKS.md: 1.1 cm mean where the walk is 6.7 cm): every sweep of the
    descent measured, the lock's error under a third of the walk it measures, and flight's
    position taken with it nearer the truth at the end than without it."""
    r = run_flight("random:2", seed=11)
    assert r["sweeps"] >= 200 and r["measured"] >= 0.9 * r["sweeps"], r["why"]
    assert r["walk_mean_m"] > 0.05, r["walk_mean_m"]  # the case is not trivial
    assert r["lock_err_mean_m"] < 0.03 and r["lock_err_mean_m"] < r["walk_mean_m"] / 3, (r["lock_err_mean_m"], r["walk_mean_m"])
    assert r["flown_err_end_m"] < 0.5 * r["flown_err_without_end_m"], (r["flown_err_end_m"], r["flown_err_without_end_m"])
    assert "| final, random:2 | " in markdown([r])
