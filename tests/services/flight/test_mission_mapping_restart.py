"""No landing on stale data after a mapping restart, checked on the pure mission core.

A restarted mapping service starts a new LIO map whose origin is wherever the vehicle was at the
restart, so sites of the old map are in a frame that no longer exists. The split-host rig (tests/tools/splithost) shows
the mission holds while mapping is gone and takes only new sites afterwards in SEARCH/MAP/SELECT
(test_faults.py); this checks the one path that keeps a site across the restart: battery low
lands at `_best_known`.
"""

from __future__ import annotations

import numpy as np

from services.flight import mission as mi


def _airborne_in_search() -> mi.Mission:
    m = mi.Mission(mi.MissionConfig(require_vision=False, takeoff_alt_m=3.0, search_alt_m=6.0, map_alt_m=4.0,
                                    map_min_alt_m=3.0))
    m.handle(mi.ServiceAlive(0.0, "mapping", True))
    m.handle(mi.Telemetry(0.0, np.zeros(3), np.zeros(3), 0.0, False, False, True, 0.9))
    for t in np.arange(0.1, 2.0, 0.1):
        m.handle(mi.Telemetry(float(t), np.array([0.0, 0.0, 6.0]), np.zeros(3), 0.0, True, True, False, 0.9))
        m.handle(mi.Tick(float(t)))
    assert m.phase == "SEARCH", m.phase
    return m


def test_battery_low_after_mapping_restart_does_not_land_at_an_old_site():
    m = _airborne_in_search()
    m.handle(mi.LandingSites(2.0, [mi.Site(np.array([5.0, 5.0, 0.0]), 0.9)]))  # a site of the old map
    m.handle(mi.ServiceAlive(2.1, "mapping", False))
    assert m.phase == "HOLD"
    m.handle(mi.ServiceAlive(2.5, "mapping", True))  # restarted: a new, empty map in a new frame
    assert m.phase == "SEARCH"
    m.handle(mi.Telemetry(3.0, np.array([0.0, 0.0, 6.0]), np.zeros(3), 0.0, True, True, False, 0.2))
    st = m.state()
    assert st.phase == "FINAL", st.phase
    assert st.target_map is None, f"battery-low landing at {st.target_map}, a site of the map lost at the restart"


def test_battery_low_without_restart_lands_at_the_best_known_site():
    """The same path without a restart: the best known site is used."""
    m = _airborne_in_search()
    m.handle(mi.LandingSites(2.0, [mi.Site(np.array([5.0, 5.0, 0.0]), 0.9)]))
    m.handle(mi.Telemetry(3.0, np.array([0.0, 0.0, 6.0]), np.zeros(3), 0.0, True, True, False, 0.2))
    st = m.state()
    assert st.phase == "FINAL" and st.target_map is not None and np.allclose(st.target_map, [5.0, 5.0, 0.0]), st
