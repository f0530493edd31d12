"""services/runtime/stats.py: running totals of a core into a service's health counters."""

from __future__ import annotations

from services.runtime.stats import Stats


def test_count_new_adds_what_each_total_grew_by_and_routes_drops():
    st, seen = Stats(), {}
    st.count_new("lio:", {"sweeps": 3, "dropped_nan": 2}, seen, lambda k: k.startswith("dropped_"))
    st.count_new("lio:", {"sweeps": 5, "dropped_nan": 2, "rebuilds": 1}, seen, lambda k: k.startswith("dropped_"))
    assert st.counters["lio:sweeps"] == 5 and st.counters["lio:rebuilds"] == 1
    assert st.drops["lio:dropped_nan"] == 2 and "lio:dropped_nan" not in st.counters
    assert seen == {"sweeps": 5, "dropped_nan": 2, "rebuilds": 1}
    st.count_new("lio:", {"sweeps": 1}, seen)  # the core started over: nothing subtracted, counted from there
    st.count_new("lio:", {"sweeps": 4}, seen)
    assert st.counters["lio:sweeps"] == 8
