"""Smoke test of the LIO evaluation: our LIO only, a 5 s hover over a small world, no cache."""

import json

import numpy as np

from tools.bench import eval_lio
from tools.bench.flights import FlightSpec, load_or_render, render_flight

SPEC = {"name": "smoke_hover", "world": "default", "manoeuvre": "hover", "duration_s": 5.0, "seed": 1,
        "world_size_m": 40.0}


def test_flight_truth_is_consistent_with_imu_and_sweeps():
    fl = render_flight(FlightSpec(**{**SPEC, "duration_s": 2.5}))
    assert fl.n_sweeps >= 20, f"only {fl.n_sweeps} sweeps in 2.5 s at 10 Hz"
    st, xyz, toff, ring = fl.sweep(fl.n_sweeps - 1)
    assert xyz.shape[0] > 20000 and xyz.dtype == np.float32, f"sweep of {xyz.shape} {xyz.dtype}"
    assert toff.min() >= 0 and toff.max() < 100_000_000, f"offsets {toff.min()}..{toff.max()} ns"
    # static start: the accelerometer reads +g on body z, the gyro about zero
    rest = fl.imu_stamp_ns < 900_000_000
    f = fl.imu_accel[rest].mean(axis=0)
    assert abs(f[2] - 9.80665) < 0.1 and np.abs(f[:2]).max() < 0.1, f"mean specific force at rest {f}"
    # the truth poses put the sweep's ground points on the terrain: median height error ~ noise
    T = fl.truth_T(st + toff.astype(np.int64)) @ fl.T_body_lidar
    z_map = np.einsum("nj,nj->n", T[:, 2, :3], xyz.astype(np.float64)) + T[:, 2, 3]
    below = z_map - fl.traj.origin_m[2]
    assert np.median(below) < -9.0, f"points not below the vehicle (median {np.median(below):.2f} m)"


def test_eval_ours_on_short_hover(tmp_path, capsys):
    out = tmp_path / "r.json"
    rc = eval_lio.main(["--spec", json.dumps(SPEC), "--methods", "ours", "--memory-minutes", "0",
                        "--no-cache", "--json", str(out)])
    assert rc == 0
    md = capsys.readouterr().out
    assert "| smoke_hover | ours |" in md, f"no table row for the flight in:\n{md}"
    rep = json.loads(out.read_text())
    assert rep["threads"]["OMP_NUM_THREADS"] == "1", rep["threads"]
    (row,) = rep["results"]
    for key in ("ate_m", "max_m", "final_m", "rpe_1s_m", "ms_median", "ms_p90", "n_poses", "n_sweeps"):
        assert key in row, f"missing {key} in {sorted(row)}"
    assert row["n_poses"] >= row["n_sweeps"] - 3, f"{row['n_poses']} poses of {row['n_sweeps']} sweeps"
    assert row["ate_m"] < 0.3, f"ATE {row['ate_m']:.3f} m on a 5 s hover"
    assert 0 < row["ms_median"] < 2000, f"median {row['ms_median']} ms per sweep"


def test_a_flight_over_a_site_and_the_final_yaw_turn():
    """FlightSpec.site_m moves the flight to that point (map frame, from the start along its
    yaw); final_yaw turns 90 degrees early in the descent; wind_drag_m_s2 leans the vehicle; a
    spec without them keeps its key."""
    from tools.bench.flights import build_trajectory
    from tools.sim.scenario import load_scenario
    from tools.sim.world import SimWorld

    scn = load_scenario("default").resolved()
    world = SimWorld.from_scenario(scn)
    base = dict(name="f", world="default", duration_s=26.0, seed=1)
    t0 = build_trajectory(FlightSpec(**base, manoeuvre="final"), world, scn)
    t1 = build_trajectory(FlightSpec(**base, manoeuvre="final_yaw", site_m=(-4.4, -18.6)), world, scn)
    yaw0 = np.radians(scn.start.yaw_deg)
    moved = np.array([np.cos(yaw0) * -4.4 - np.sin(yaw0) * -18.6, np.sin(yaw0) * -4.4 + np.cos(yaw0) * -18.6])
    assert np.allclose(t1.origin_m[:2] - t0.origin_m[:2], moved)
    ground = float(np.asarray(world.height_at(*t1.origin_m[:2])).reshape(-1)[0])
    assert abs(t1.origin_m[2] - ground - 10.0) < 1e-9, "10 m over the site's own ground"
    R = t1.rotation(np.array([0.5, 26.0]))
    turned = np.degrees(np.arctan2(R[1, 1, 0], R[1, 0, 0]) - np.arctan2(R[0, 1, 0], R[0, 0, 0]))
    assert abs(((turned + 180) % 360) - 180 - 90.0) < 1.0, turned
    # a wind's drag leans the vehicle against it on the same path (~5 deg for 0.9 m/s^2)
    tw = build_trajectory(FlightSpec(**base, manoeuvre="final", wind_drag_m_s2=(0.8, -0.4)), world, scn)
    tt = np.array([0.5, 12.0])
    assert np.allclose(tw.position(tt), t0.position(tt))
    tilt = np.degrees(np.arccos(tw.rotation(tt)[:, 2, 2]))
    assert np.all((tilt > 3.0) & (tilt < 9.0)), tilt
    assert np.degrees(np.arccos(t0.rotation(np.array([0.5]))[0, 2, 2])) < 0.5
    assert FlightSpec(**base, manoeuvre="final").key() != FlightSpec(**base, manoeuvre="final", site_m=(1.0, 0.0)).key()
    # the key of a flight at the start is the one it had before site_m (the renders cached stay valid)
    assert FlightSpec("final_default", "default", "final", 26.0, seed=11).key() == "final_default-fc361e1fb6"


def test_a_cached_flight_has_the_truth_it_was_rendered_with(tmp_path):
    """A flight read back from the cache gives the truth of its render, the wind's lean included
    (the cache once rebuilt the trajectory without the drag: upright truth for leaning sensors)."""
    spec = FlightSpec(**{**SPEC, "duration_s": 1.0}, wind_drag_m_s2=(1.6, -0.8))
    rendered = load_or_render(spec, tmp_path)
    cached = load_or_render(spec, tmp_path)
    assert cached.meta.get("cached") and not rendered.meta.get("cached")
    st = np.array([0, 300_000_000, 900_000_000])
    assert np.allclose(cached.truth_T(st), rendered.truth_T(st), atol=1e-12)
    assert np.degrees(np.arccos(cached.truth_T(st)[:, 2, 2])).min() > 5.0, "the lean of 1.8 m/s^2"
