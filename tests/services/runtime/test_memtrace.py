"""The opt-in tracemalloc report (LARS_TRACEMALLOC) names the line whose allocations grew."""

from __future__ import annotations

import logging
import time
import tracemalloc

import numpy as np
import pytest

from services.runtime.memtrace import MemTrace, parse


@pytest.mark.parametrize("value, service, period", [
    (None, "vision", None),
    ("", "vision", None),
    ("30", "vision", 30.0),
    ("vision:30", "vision", 30.0),
    ("mapping, vision:15", "vision", 15.0),
    ("mapping:30", "vision", None),
    ("vision:soon", "vision", None),  # refused with a warning, not a crash
    ("vision:0", "vision", None),
])
def test_the_variable_names_the_services_and_the_period(value, service, period):
    assert parse(value, service) == period


def test_a_report_names_the_line_that_grew(caplog):
    kept = []
    try:
        mt = MemTrace("test", period_s=10.0)
        assert mt.tick(now=time.monotonic()) is None, "no report before the period"
        mt._next = 0.0
        kept.append(np.ones(5_000_000 // 8))  # 5 MB, held across the report
        with caplog.at_level(logging.INFO, logger="services.runtime.memtrace"):
            diffs = mt.tick(now=1.0)
        assert diffs, "no report after the period"
        top = diffs[0]
        assert top.size_diff >= 4.9e6, top
        assert any(f.filename == __file__ for f in top.traceback), top.traceback
        assert "test_memtrace.py" in caplog.text and "growth since the last report" in caplog.text
        assert mt.tick(now=2.0) is None, "the next report waits for the period"
    finally:
        tracemalloc.stop()
