"""Time per sweep of the LIO pipeline on ~57,600-point synthetic sweeps, one core.

Run: .venv/bin/python tests/services/mapping/lio/bench_lio.py [n_sweeps]
(sets OMP/OpenBLAS/MKL threads to 1 before numpy loads). Not a test: prints numbers.
"""

import os
import sys
import time

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[var] = "1"
sys.path.insert(0, os.path.dirname(__file__))
sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "..", ".."))

import lio_synth as synth  # noqa: E402
import numpy as np  # noqa: E402

from services.mapping.lio import LioConfig, LioPipeline  # noqa: E402


def main(n_sweeps: int = 40) -> None:
    traj = synth.Trajectory(t_hover=0.5, t_end=6.5)
    world = synth.cluttered_world(seed=1)
    # long max range so that every ray returns: 1800 columns x 32 rings = 57,600 points
    pipe = LioPipeline(
        LioConfig(
            T_body_lidar=synth.T_BODY_LIDAR, initial_position_m=tuple(traj.pose(0.0)[1]), max_range_m=1000.0
        )
    )
    sweeps = [
        synth.lidar_sweep(world, traj, 0.3 + 0.1 * i, n_cols=1800, seed=i, max_range=1000.0)
        for i in range(n_sweeps)
    ]
    ts, gy, ac = synth.imu_samples(traj, 0.0, 0.3 + 0.1 * n_sweeps + 0.2)
    k, times, npts = 0, [], []
    for s in sweeps:
        te = s.stamp_ns + int(s.t_offset_ns.max())
        while k < ts.size and ts[k] <= te + 5_000_000:
            pipe.add_imu(int(ts[k]), gy[k], ac[k])
            k += 1
        t0 = time.perf_counter()
        res = pipe.register_sweep(s.stamp_ns, s.xyz, s.t_offset_ns, s.ring)
        times.append(time.perf_counter() - t0)
        npts.append(s.xyz.shape[0])
        assert res is not None
    t = np.array(times[1:]) * 1e3  # the first sweep only builds the map
    out = [
        f"points/sweep {int(np.mean(npts))}, sweeps {t.size}, map voxels {pipe.map.n}",
        f"ms/sweep: median {np.median(t):.1f}  mean {t.mean():.1f}  p90 {np.percentile(t, 90):.1f}  max {t.max():.1f}",
    ]
    sys.stdout.write("\n".join(out) + "\n")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 40)
