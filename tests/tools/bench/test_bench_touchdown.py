"""The touchdown benchmark flies the mission's setpoint law on the simulator's multirotor."""

import dataclasses

import numpy as np

from services.flight.mission import MissionConfig
from tools.bench.bench_touchdown import touchdown


def test_the_touchdown_lead_lands_closer_in_gusts():
    # the same six gusty touchdowns from 0.8 m with the site as the setpoint and led at gain 2:
    # every one reaches the ground in a few seconds, and the lead takes at least a quarter off the
    # walk-free error (the bench's 24 seeds: 0.111 -> 0.066 m)
    runs = {g: [touchdown(s, dataclasses.replace(MissionConfig(), touchdown_xy_gain=g), burn_s=8.0)
                for s in range(6)] for g in (0.0, 2.0)}
    for g, rs in runs.items():
        assert all(0.5 < r["time_s"] < 4.0 for r in rs), (g, rs)
    plain = np.mean([r["walk_free_m"] for r in runs[0.0]])
    led = np.mean([r["walk_free_m"] for r in runs[2.0]])
    assert 0.03 < plain < 0.3, plain  # the gusts do move it
    assert led < 0.75 * plain, (led, plain)
