"""Evaluation of the LiDAR-inertial odometry on simulated flights with ground truth.

Runs our LIO core (services/mapping/lio) and, on the same sweeps and IMU samples, rko-lio,
KISS-ICP and GenZ-ICP (when installed), over the flights of tools/bench/flights.py: a 30 m -> 1 m
descent, a level 1 m/s approach, a hover, a yaw turn and an aggressive figure-eight over cluttered
worlds, and the descent, approach and hover over flat ground only (where x, y and yaw are not
observable from the LiDAR; ours also runs with an autopilot-like pose prior there). Then a
10-minute survey flight (streamed, not cached) measures the RSS of our pipeline over time.

Metrics: ATE and RPE (services.mapping.lio.metrics) with no alignment except the known initial pose
(``align="initial"`` on the first registered sweep), final and max position error, the share of the
true height change recovered, and the time of the registration call per sweep (median, p90), on one
thread: OMP/OpenBLAS/MKL threads are set to 1 before numpy loads and every baseline runs with its
thread count set to 1. The pose of every method is compared with the truth at the sweep end (the
latest point's time), the reference time of ours and of rko-lio.

Usage:
    python -m tools.bench.eval_lio [--cache data/lio_eval] [--flights NAME ...] [--methods ours ...]
        [--memory-minutes 10] [--json out.json]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import gc  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from services.mapping.lio import LioConfig, LioPipeline, ate, rpe  # noqa: E402
from services.mapping.lio.geometry import rot_to_quat_xyzw, so3_exp, so3_log  # noqa: E402
from tools.bench.flights import FLIGHTS, Flight, FlightSpec, load_or_render, render_flight  # noqa: E402

logger = logging.getLogger(__name__)

METHODS = ("ours", "ours+prior", "rko_lio", "kiss_icp", "genz_icp")
SWEEP_END_NS = 99_944_443  # offset of the last column of a 10 Hz, 1800-column sweep
IMU_LOOKAHEAD_NS = 5_000_000  # IMU samples up to this much after the sweep end are available


class MethodUnavailable(RuntimeError):
    """A baseline package is not installed or cannot run here (the reason is reported)."""


@dataclass
class RunResult:
    method: str
    flight: str
    stamps_ns: np.ndarray  # (K,) pose times (IMU clock)
    T_est: np.ndarray  # (K,4,4) estimated T_map_body
    ms: np.ndarray  # (K,) registration time per sweep
    n_sweeps: int
    n_failed: int = 0
    notes: list[str] = field(default_factory=list)
    prior_T: np.ndarray | None = None  # (K,4,4) the prior given (ours+prior)


# ------------------------------------------------------------------------------------ helpers
def _T(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    return T


def _sweep_end(stamp: int, t_off: np.ndarray) -> int:
    return int(stamp) + int(t_off.max())


class _ImuFeeder:
    """Hands IMU samples to a method up to a time, in order."""

    def __init__(self, fl: Flight, add) -> None:
        self.fl, self.add, self.k = fl, add, 0

    def until(self, t_ns: int) -> None:
        fl = self.fl
        while self.k < fl.imu_stamp_ns.size and fl.imu_stamp_ns[self.k] <= t_ns:
            self.add(int(fl.imu_stamp_ns[self.k]), fl.imu_gyro[self.k], fl.imu_accel[self.k])
            self.k += 1


class _StdoutToStderr:
    """Sends file descriptor 1 to stderr while a baseline runs: their C++ cores log to stdout,
    which carries the markdown report."""

    def __enter__(self) -> None:
        sys.stdout.flush()
        self._saved = os.dup(1)
        os.dup2(2, 1)

    def __exit__(self, *exc) -> None:
        sys.stdout.flush()
        os.dup2(self._saved, 1)
        os.close(self._saved)


# ------------------------------------------------------------------------------------ methods
OURS_OVERRIDES: dict[str, float] = {}  # LioConfig fields set by --ours-set (a candidate tuning)


def run_ours(fl: Flight, prior: bool = False, prior_seed: int = 0, on_sweep=None) -> RunResult:
    """Our LioPipeline; with ``prior`` an autopilot-like pose (GNSS position with a random-walk
    drift and white noise, attitude with a few degrees of yaw error) is added at every sweep end."""
    p0, R0 = fl.initial_pose()
    cfg = LioConfig(
        T_body_lidar=fl.T_body_lidar,
        initial_position_m=tuple(float(v) for v in p0),
        initial_quat_xyzw=tuple(float(v) for v in rot_to_quat_xyzw(R0)),
    )
    for k, v in OURS_OVERRIDES.items():
        if not hasattr(cfg, k):
            raise ValueError(f"--ours-set: LioConfig has no field {k!r}")
        setattr(cfg, k, type(getattr(cfg, k))(v))
    pipe = LioPipeline(cfg)
    feed = _ImuFeeder(fl, pipe.add_imu)
    pri = _Prior(fl, prior_seed) if prior else None
    stamps, Ts, ms, pts = [], [], [], []
    n_fail = 0
    for i, (st, xyz, toff, ring) in enumerate(fl.sweeps()):
        t_end = _sweep_end(st, toff)
        feed.until(t_end + IMU_LOOKAHEAD_NS)
        if pri is not None:
            pts.append(pri.add_to(pipe, t_end))
        t0 = time.perf_counter()
        res = pipe.register_sweep(st, xyz, toff, ring)
        ms.append((time.perf_counter() - t0) * 1e3)
        if res is None:
            n_fail += 1
            if pri is not None:
                pts.pop()
        else:
            stamps.append(res.stamp_ns)
            Ts.append(res.T_map_body)
        if on_sweep is not None:
            on_sweep(i, pipe, res)
    tag = "".join(f",{k}={v:g}" for k, v in OURS_OVERRIDES.items())
    tag = f"[{tag[1:]}]" if tag else ""
    out = RunResult(("ours+prior" if prior else "ours") + tag, fl.spec.name, np.asarray(stamps, np.int64),
                    np.asarray(Ts).reshape(-1, 4, 4), np.asarray(ms), fl.n_sweeps, n_fail)
    drops = {k: v for k, v in pipe.stats.items() if k.startswith("dropped_") or k in ("degenerate_sweeps",
                                                                                      "registration_rejected")}
    if drops:
        out.notes.append(", ".join(f"{k}={v}" for k, v in sorted(drops.items())))
    if pri is not None:
        out.prior_T = np.asarray(pts).reshape(-1, 4, 4)
    return out


class _Prior:
    """Autopilot-like pose: GNSS position (white 0.3 m horizontal / 0.5 m vertical, random-walk drift
    0.02 m/sqrt(s)), attitude (white 0.3 deg tilt, 2 deg yaw bias + 0.5 deg white), at 10 Hz."""

    SIG_XY, SIG_Z, RW = 0.3, 0.5, 0.02
    SIG_TILT, YAW_BIAS, SIG_YAW = math.radians(0.3), math.radians(2.0), math.radians(0.5)

    def __init__(self, fl: Flight, seed: int) -> None:
        self.fl = fl
        self.rng = np.random.default_rng(1000 + seed)
        self.drift = np.zeros(3)
        self.last_ns: int | None = None
        self.cov = np.diag([self.SIG_XY**2] * 2 + [self.SIG_Z**2] + [self.SIG_TILT**2] * 2
                           + [(self.YAW_BIAS + self.SIG_YAW) ** 2])

    def add_to(self, pipe: LioPipeline, t_ns: int) -> np.ndarray:
        T = self.fl.truth_T(np.array([t_ns]))[0]
        dt = 0.1 if self.last_ns is None else (t_ns - self.last_ns) * 1e-9
        self.last_ns = t_ns
        self.drift += self.rng.standard_normal(3) * self.RW * math.sqrt(dt)
        p = T[:3, 3] + self.drift + self.rng.standard_normal(3) * [self.SIG_XY, self.SIG_XY, self.SIG_Z]
        rv = np.array([*(self.rng.standard_normal(2) * self.SIG_TILT),
                       self.YAW_BIAS + self.rng.standard_normal() * self.SIG_YAW])
        R = so3_exp(rv) @ T[:3, :3]
        pipe.add_prior(t_ns, p, rot_to_quat_xyzw(R), self.cov)
        return _T(R, p)


def _body_from_sensor(fl: Flight, P_lidar0_lidar: np.ndarray) -> np.ndarray:
    """Sensor odometry (T_lidar0_lidar) -> T_map_body with the known initial pose."""
    p0, R0 = fl.initial_pose()
    T_bl = fl.T_body_lidar
    return _T(R0, p0) @ T_bl @ P_lidar0_lidar @ np.linalg.inv(T_bl)


def run_kiss(fl: Flight) -> RunResult:
    """KISS-ICP 1.x with its default config for a 100 m sensor (voxel = max_range / 100, deskew on,
    per-point times normalised to [0, 1] over the sweep), one thread."""
    try:
        from kiss_icp.config import load_config
        from kiss_icp.kiss_icp import KissICP
    except ImportError as e:
        raise MethodUnavailable(f"kiss-icp not importable ({e}); pip install kiss-icp") from e
    cfg = load_config(None)
    cfg.data.max_range, cfg.data.min_range, cfg.data.deskew = 100.0, 0.5, True
    cfg.registration.max_num_threads = 1
    odo = KissICP(cfg)
    return _run_frame_odometry("kiss_icp", fl, odo.register_frame, lambda: odo.last_pose)


def run_genz(fl: Flight) -> RunResult:
    """GenZ-ICP with its default config (voxel 0.3 m, planarity 0.2), deskew on with normalised
    per-point times."""
    try:
        from genz_icp.config import GenZConfig
        from genz_icp.genz_icp import GenZICP
    except ImportError as e:
        raise MethodUnavailable(f"genz-icp not importable ({e}); pip install genz-icp") from e
    cfg = GenZConfig()
    cfg.data.max_range, cfg.data.min_range, cfg.data.deskew = 100.0, 0.5, True
    cfg.registration.max_num_threads = 1
    odo = GenZICP(cfg)
    return _run_frame_odometry("genz_icp", fl, odo.register_frame, lambda: odo.last_pose)


def _run_frame_odometry(name: str, fl: Flight, register, pose) -> RunResult:
    stamps, Ts, ms = [], [], []
    n_fail = 0
    for st, xyz, toff, _ring in fl.sweeps():
        pts = xyz.astype(np.float64)
        tn = toff.astype(np.float64)
        tn = (tn - tn.min()) / max(float(tn.max() - tn.min()), 1.0)
        t0 = time.perf_counter()
        try:
            register(pts, tn)
        except (RuntimeError, ValueError) as e:  # a core error: count the sweep as failed
            n_fail += 1
            logger.warning("%s failed on %s sweep %d: %s", name, fl.spec.name, st, e)
            continue
        ms.append((time.perf_counter() - t0) * 1e3)
        stamps.append(_sweep_end(st, toff))
        Ts.append(_body_from_sensor(fl, np.asarray(pose(), np.float64)))
    return RunResult(name, fl.spec.name, np.asarray(stamps, np.int64), np.asarray(Ts).reshape(-1, 4, 4),
                     np.asarray(ms), fl.n_sweeps, n_fail)


def run_rko(fl: Flight) -> RunResult:
    """rko-lio (Python bindings of its C++ core): default config, deskew on, one thread,
    double_downsample off (its docs advise it for sparse sensors), initialisation on the first two
    (static) sweeps; extrinsics lidar->base = T_body_lidar, imu->base = identity."""
    try:
        from rko_lio.config import LIOConfig
        from rko_lio.lio import LIO
    except ImportError as e:
        raise MethodUnavailable(f"rko-lio not importable ({e}); pip install rko-lio") from e
    cfg = LIOConfig(deskew=True, max_num_threads=1, double_downsample=False, initialization_phase=True)
    lio = LIO(cfg)
    T_bl = np.ascontiguousarray(fl.T_body_lidar, np.float64)
    eye = np.eye(4)
    feed = _ImuFeeder(fl, lambda t, g, a: lio.add_imu_measurement(a, g, t, extrinsic_imu2base=eye))
    stamps, Ts, ms = [], [], []
    n_fail, first_err = 0, None
    for st, xyz, toff, _ring in fl.sweeps():
        t_abs = int(st) + toff.astype(np.int64)
        t_end = int(t_abs.max())
        feed.until(t_end + IMU_LOOKAHEAD_NS)
        t0 = time.perf_counter()
        try:
            lio.register_scan(xyz.astype(np.float64), t_abs, extrinsic_lidar2base=T_bl,
                              start_time_ns=int(st), end_time_ns=t_end)
        except (RuntimeError, ValueError) as e:
            n_fail += 1
            first_err = first_err or str(e)
            continue
        ms.append((time.perf_counter() - t0) * 1e3)
        stamps.append(t_end)
        Ts.append(np.asarray(lio.pose(), np.float64))
    out = RunResult("rko_lio", fl.spec.name, np.asarray(stamps, np.int64), np.asarray(Ts).reshape(-1, 4, 4),
                    np.asarray(ms), fl.n_sweeps, n_fail)
    if first_err:
        out.notes.append(f"first error: {first_err}")
    return out


RUNNERS = {
    "ours": lambda fl: run_ours(fl),
    "ours+prior": lambda fl: run_ours(fl, prior=True),
    "rko_lio": run_rko,
    "kiss_icp": run_kiss,
    "genz_icp": run_genz,
}


# ------------------------------------------------------------------------------------ metrics
def evaluate(res: RunResult, fl: Flight) -> dict:
    """Metrics of one run (NaN where the run produced fewer than 2 poses)."""
    out: dict = {
        "method": res.method, "flight": res.flight, "n_sweeps": res.n_sweeps, "n_poses": int(res.stamps_ns.size),
        "n_failed": res.n_failed, "notes": res.notes,
    }
    if res.ms.size:
        out["ms_median"] = float(np.median(res.ms[1:] if res.ms.size > 1 else res.ms))
        out["ms_p90"] = float(np.percentile(res.ms[1:] if res.ms.size > 1 else res.ms, 90))
    if res.stamps_ns.size < 12:
        out["ate_m"] = float("nan")
        return out
    T_gt = fl.truth_T(res.stamps_ns)
    T_est = res.T_est
    e = ate(T_est, T_gt, align="initial")
    r = rpe(T_est, T_gt, delta=10)
    A = T_gt[0] @ np.linalg.inv(T_est[0])
    Ta = np.einsum("ij,njk->nik", A, T_est)
    d = Ta[:, :3, 3] - T_gt[:, :3, 3]
    dz_true = T_gt[-1, 2, 3] - T_gt[0, 2, 3]
    yaw_err = np.array([so3_log(g[:3, :3].T @ a[:3, :3])[2] for a, g in zip(Ta, T_gt, strict=True)])
    out.update(
        ate_m=e.rmse_m, max_m=e.max_m, ate_rot_deg=math.degrees(e.rot_rmse_rad),
        rpe_1s_m=r.rmse_m, rpe_1s_deg=math.degrees(r.rot_rmse_rad),
        final_m=float(np.linalg.norm(d[-1])),
        ate_xy_m=float(np.sqrt(np.mean(np.sum(d[:, :2] ** 2, axis=1)))),
        ate_z_m=float(np.sqrt(np.mean(d[:, 2] ** 2))), max_z_m=float(np.abs(d[:, 2]).max()),
        yaw_rmse_deg=math.degrees(float(np.sqrt(np.mean(yaw_err**2)))),
        z_recovered=float((Ta[-1, 2, 3] - Ta[0, 2, 3]) / dz_true) if abs(dz_true) > 1.0 else None,
    )
    if res.prior_T is not None and res.prior_T.shape[0] == T_gt.shape[0]:
        dp = res.prior_T[:, :3, 3] - T_gt[:, :3, 3]
        yp = np.array([so3_log(g[:3, :3].T @ a[:3, :3])[2] for a, g in zip(res.prior_T, T_gt, strict=True)])
        out.update(prior_ate_xy_m=float(np.sqrt(np.mean(np.sum(dp[:, :2] ** 2, axis=1)))),
                   prior_ate_z_m=float(np.sqrt(np.mean(dp[:, 2] ** 2))),
                   prior_yaw_rmse_deg=math.degrees(float(np.sqrt(np.mean(yp**2)))))
    return out


def _rss_mb() -> float:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def memory_run(minutes: float, cache_world: str = "default", progress: Path | None = None) -> dict:
    """RSS of our pipeline over a long survey flight (sweeps rendered as they are consumed); with
    ``progress`` each sample is also appended to that JSON-lines file as it is taken."""
    spec = FlightSpec(f"survey_{minutes:g}min", cache_world, "survey", 60.0 * minutes + 1.5, seed=11)
    fl = render_flight(spec, stream=True)
    samples: list[tuple[float, float, int]] = []
    gc.collect()
    rss0 = _rss_mb()

    def on_sweep(i, pipe, res):
        if i % 50 == 0:
            samples.append((i / 10.0, _rss_mb(), int(pipe.map.n)))
            if progress is not None:
                with open(progress, "a") as f:
                    Tg = fl.truth_T(np.array([res.stamp_ns]))[0] if res is not None else None
                    err = float(np.linalg.norm(res.T_map_body[:3, 3] - Tg[:3, 3])) if res is not None else None
                    f.write(json.dumps({"t_s": samples[-1][0], "rss_mb": samples[-1][1],
                                        "map_voxels": samples[-1][2], "pos_err_m": err}) + "\n")

    res = run_ours(fl, on_sweep=on_sweep)
    m = evaluate(res, fl)
    s = np.asarray(samples)
    warm = s[:, 0] >= 60.0
    t_w, rss_w = s[warm, 0], s[warm, 1]
    slope = float(np.polyfit(t_w / 60.0, rss_w, 1)[0]) if t_w.size > 2 else float("nan")
    return {
        "flight": spec.name, "duration_s": spec.duration_s, "rss_before_mb": rss0,
        "rss_at_60s_mb": float(rss_w[0]) if rss_w.size else float("nan"),
        "rss_end_mb": float(s[-1, 1]), "rss_max_mb": float(s[:, 1].max()),
        "rss_slope_after_60s_mb_per_min": slope, "map_voxels_end": int(s[-1, 2]),
        "map_voxels_max": int(s[:, 2].max()), "ate_m": m.get("ate_m"), "ms_median": m.get("ms_median"),
        "ms_p90": m.get("ms_p90"), "n_failed": res.n_failed,
        "series": [{"t_s": float(a), "rss_mb": float(b), "map_voxels": int(c)} for a, b, c in samples],
    }


# ------------------------------------------------------------------------------------ report
def _f(v, nd=2) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.{nd}f}"


def markdown(rows: list[dict], mem: dict | None, skipped: dict[str, str]) -> str:
    head = ("| flight | method | poses/sweeps | ATE m | max m | final m | ATE xy m | ATE z m | yaw deg | "
            "RPE 1s m | z recov % | ms med | ms p90 |")
    lines = [head, "|" + "|".join(["---"] * 13) + "|"]
    for r in rows:
        zr = r.get("z_recovered")
        lines.append(
            f"| {r['flight']} | {r['method']} | {r['n_poses']}/{r['n_sweeps']} | {_f(r.get('ate_m'), 3)} | "
            f"{_f(r.get('max_m'), 3)} | {_f(r.get('final_m'), 3)} | {_f(r.get('ate_xy_m'), 3)} | "
            f"{_f(r.get('ate_z_m'), 3)} | {_f(r.get('yaw_rmse_deg'))} | {_f(r.get('rpe_1s_m'), 3)} | "
            f"{_f(None if zr is None else 100 * zr, 1)} | {_f(r.get('ms_median'), 1)} | {_f(r.get('ms_p90'), 1)} |"
        )
    pri = [r for r in rows if "prior_ate_xy_m" in r]
    if pri:
        lines += ["", "Prior alone (autopilot-like pose given to ours+prior), same stamps:", "",
                  "| flight | prior ATE xy m | prior ATE z m | prior yaw deg | ours+prior ATE xy m | ATE z m | yaw deg |",
                  "|---|---|---|---|---|---|---|"]
        for r in pri:
            lines.append(f"| {r['flight']} | {_f(r['prior_ate_xy_m'], 3)} | {_f(r['prior_ate_z_m'], 3)} | "
                         f"{_f(r['prior_yaw_rmse_deg'])} | {_f(r.get('ate_xy_m'), 3)} | {_f(r.get('ate_z_m'), 3)} | "
                         f"{_f(r.get('yaw_rmse_deg'))} |")
    notes = [f"- {r['flight']} / {r['method']}: {'; '.join(r['notes'])}" for r in rows if r.get("notes")]
    if notes:
        lines += ["", "Notes:"] + notes
    if mem:
        lines += ["", f"Memory, ours, {mem['flight']} ({mem['duration_s']:.0f} s survey, 2.3 m/s over new ground): "
                  f"RSS {mem['rss_at_60s_mb']:.0f} MB at 60 s, {mem['rss_end_mb']:.0f} MB at the end, max "
                  f"{mem['rss_max_mb']:.0f} MB, slope after 60 s {mem['rss_slope_after_60s_mb_per_min']:+.2f} MB/min; "
                  f"map voxels {mem['map_voxels_end']} at the end (max {mem['map_voxels_max']}); "
                  f"ATE {_f(mem['ate_m'], 3)} m, {_f(mem['ms_median'], 1)} ms/sweep median."]
    for k, v in skipped.items():
        lines.append(f"- {k} skipped: {v}")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cache", type=Path, default=Path("data/lio_eval"), help="rendered flights (npz)")
    ap.add_argument("--no-cache", action="store_true")
    ap.add_argument("--flights", nargs="*", default=list(FLIGHTS), help=f"any of {', '.join(FLIGHTS)}")
    ap.add_argument("--methods", nargs="*", default=list(METHODS), help=f"any of {', '.join(METHODS)}")
    ap.add_argument("--memory-minutes", type=float, default=10.0, help="0 to skip the memory flight")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--ours-set", nargs="*", default=[], metavar="FIELD=VALUE",
                    help="LioConfig overrides for ours (a candidate tuning), e.g. voxel_m=2.0")
    ap.add_argument("--spec", type=str, default=None, help="a JSON FlightSpec instead of --flights (tests)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    for m in args.methods:
        if m not in RUNNERS:
            ap.error(f"unknown method {m!r}; choose from {', '.join(METHODS)}")
    OURS_OVERRIDES.clear()
    for kv in args.ours_set:
        k, _, v = kv.partition("=")
        if not hasattr(LioConfig(), k) or not v:
            ap.error(f"--ours-set {kv!r}: not FIELD=VALUE of a LioConfig field")
        OURS_OVERRIDES[k] = float(v)
    if args.spec:
        specs = [FlightSpec(**json.loads(args.spec))]
    else:
        bad = [f for f in args.flights if f not in FLIGHTS]
        if bad:
            ap.error(f"unknown flight(s) {bad}; choose from {', '.join(FLIGHTS)}")
        specs = [FLIGHTS[f] for f in args.flights]
    rows: list[dict] = []
    skipped: dict[str, str] = {}
    t_all = time.perf_counter()

    def report(mem: dict | None, partial: bool) -> dict:
        return {
            "command": "python -m tools.bench.eval_lio " + " ".join(argv if argv is not None else sys.argv[1:]),
            "partial": partial,
            "machine": {"platform": platform.platform(), "python": platform.python_version(),
                        "cpus": os.cpu_count(), "loadavg_end": os.getloadavg()},
            "threads": {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")},
            "ours_overrides": dict(OURS_OVERRIDES),
            "flights": {s.name: s.__dict__ for s in specs},
            "results": rows, "memory": mem, "skipped": skipped, "wall_s": time.perf_counter() - t_all,
        }

    def write(rep: dict) -> None:
        if args.json:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(rep, indent=1, default=float))

    for spec in specs:
        fl = load_or_render(spec, None if args.no_cache else args.cache)
        for m in args.methods:
            if m in skipped:
                continue
            if m == "ours+prior" and spec.world != "flat":
                continue
            try:
                with _StdoutToStderr():
                    res = RUNNERS[m](fl)
                    gc.collect()  # the baselines' destructors print their profiles here
            except MethodUnavailable as e:
                skipped[m] = str(e)
                continue
            row = evaluate(res, fl)
            rows.append(row)
            logger.info("%s %s ATE %s", spec.name, m, row.get("ate_m"))
            sys.stderr.write(f"# {spec.name:22s} {m:10s} ATE {_f(row.get('ate_m'), 3)} m  "
                             f"{_f(row.get('ms_median'), 1)} ms\n")
            sys.stderr.flush()
        del fl
        write(report(None, partial=True))
    prog = args.json.with_suffix(".mem.jsonl") if args.json else None
    mem = memory_run(args.memory_minutes, progress=prog) if args.memory_minutes > 0 and "ours" in args.methods else None
    write(report(mem, partial=False))
    sys.stdout.write(markdown(rows, mem, skipped))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
