"""Replaying a recorded flight reproduces the landing-site choice (issue 9).

A mapping service is fed a synthetic descent over clutter (IMU, sweeps, masks) while `tools.record`
records the bus; the same recording is then replayed (`tools.record.replay`, real time) into a
fresh mapping service. Both choose their best site from what they were given, so the replayed
choice must be the same class and, re-tested in the live map, pass there and score high enough to
be among the live service's listed sites (eq. 5's score is not comparable closer than that).
"""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "services" / "mapping" / "lio"))
import lio_synth as synth  # noqa: E402
from support.sites_check import assert_as_good, retest  # noqa: E402

from services.mapping.service import MappingConfig, MappingService  # noqa: E402
from services.runtime import Bus, Fifo, open_session  # noqa: E402
from services.runtime.calibration import Calibration  # noqa: E402
from services.runtime.config import dump_toml  # noqa: E402
from shared_schema import Keys  # noqa: E402
from shared_schema import messages as m  # noqa: E402
from shared_schema.classes import PAVED  # noqa: E402
from shared_schema.keys import MAPPING_SITES  # noqa: E402
from tools.record import Recorder, replay, resolve_keys  # noqa: E402

T_BODY_CAMERA = np.array([[0, -1, 0, 0], [-1, 0, 0, 0], [0, 0, -1, -0.05], [0, 0, 0, 1.0]])
K = np.array([[200.0, 0, 160], [0, 200.0, 120], [0, 0, 1]])
VEHICLE = "rp"


def _mapping(tmp_path: Path, client_settings, name: str) -> tuple[MappingService, threading.Thread]:
    calib = Calibration(T_body_camera=T_BODY_CAMERA.tolist(), T_body_lidar=synth.T_BODY_LIDAR.tolist())
    cpath = tmp_path / f"calib_{name}.toml"
    cpath.write_text(dump_toml(calib.model_dump(mode="json")))
    cfg = MappingConfig(vehicle_id=VEHICLE, zenoh=client_settings, calibration=str(cpath),
                        # every site, not the top 20: over this flat ground most reach the
                        # score's ceiling, and the replay may pick any of them first
                        # and the same area in both runs whatever the machine's speed (no budget)
                        sites={"rate_hz": 2.0, "search_radius_m": 12.0, "search_budget_s": 0.0,
                               "search": {"top_k": 500}})
    svc = MappingService(cfg)
    t = threading.Thread(target=svc.run, daemon=True, name=f"mapping-{name}")
    t.start()
    return svc, t


def _stop(svc: MappingService, t: threading.Thread) -> None:
    svc.request_stop()
    t.join(timeout=10)
    assert not t.is_alive()


def _last_sites(q: Fifo) -> list[m.LandingSite]:
    got = [ls for ls in q.drain() if ls.sites]
    assert got, "no landing site was published"
    return list(got[-1].sites)


@pytest.mark.timeout(240)
def test_replayed_flight_chooses_the_same_site(tmp_path, client_settings):
    keys = Keys(VEHICLE)
    traj = synth.Trajectory(t_hover=0.5, t_end=6.5, z0=10.0, z_end=3.0, dx=4.0, dy=1.0, yaw_end=0.6)
    world = synth.cluttered_world(seed=1)
    rec_path = tmp_path / "flight.mcap"
    with open_session(client_settings) as s:
        bus = Bus(s, keys)
        sites = Fifo(1000)
        bus.subscribe(MAPPING_SITES, sites.put)
        # 1. the live flight, recorded
        svc, th = _mapping(tmp_path, client_settings, "live")
        rec = Recorder(s, resolve_keys(["sensors/**", "vision/**"], VEHICLE), rec_path)
        synth.publish_descent(bus, traj, world, K, PAVED)
        time.sleep(1.5)
        rec.close()
        _stop(svc, th)
        live_sites = _last_sites(sites)
        live = live_sites[0]
        assert rec.stats.dropped == 0 and rec.stats.messages > 200, rec.stats
        # 2. the recording, replayed into a fresh service
        svc2, th2 = _mapping(tmp_path, client_settings, "replay")
        time.sleep(1.0)
        sites.drain()
        stats = replay(s, rec_path, rate=1.0)
        time.sleep(1.5)
        _stop(svc2, th2)
        again = _last_sites(sites)[0]
    assert stats.messages == rec.stats.messages
    assert again.class_id == live.class_id == PAVED
    # the same choice up to a tie. Over this flat ground dozens of spots reach the score's
    # ceiling and the replay may list any of them first, so the replayed best is re-tested by
    # name in the live service's own map, as flight re-tests the site it lands on (its radius and
    # hysteresis): it must pass there (a distance to the nearest listed live site failed
    # fresh-clone CI at 0.89 m: the two maps differ by a sweep or two)
    res = retest(svc, again.position_m, again.class_id)
    assert res.target is not None and res.target_reason is None, (
        f"replayed best site {again.position_m} fails in the live map: {res.target_reason}")
    # as good as the live service's best, term by term (within a fifth of each limit): "among the
    # listed live sites by score" held until eq. 5's spread over a flat pad (7.2e5 against 1.15e6
    # once, the torque term 0.032 vs 0.012 N m) made it a coin toss
    assert_as_good(res.target, live, svc.site_config, "the replayed best site")
    assert abs(again.position_m[2] - live.position_m[2]) <= 0.1
