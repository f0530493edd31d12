"""`make demo`: the whole system on one machine, one closed-loop landing on the default world.

In-process Zenoh router, the simulator on the default scenario, vision, mapping and flight as
their own processes. Prints each phase change and the result (touchdown distance to the
chosen site and to the true centre of the safe area, the safety verdict, the time taken) and
writes an output folder: resolved configs, logs, result.json and topdown.png.

    python -m tools.demo [--scenario default] [--seed N] [--out out/demo] [--timeout 420]
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from services.runtime import setup_logging
from services.vision.service import SegmentationConfig, TrackerSettings

log = logging.getLogger("demo")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="default")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--out", default="out/demo")
    p.add_argument("--timeout", type=float, default=420.0)
    p.add_argument("--wind", type=float, nargs=3, default=(0.0, 0.0, 0.0))
    p.add_argument("--gust", type=float, default=0.0)
    p.add_argument("--intruder", type=float, default=None, metavar="H",
                   help="send a person walking through the site when the vehicle is H m above it in FINAL")
    args = p.parse_args(argv)
    setup_logging("INFO", "demo")
    missing = [m for m in (SegmentationConfig().model, TrackerSettings().template_model, TrackerSettings().search_model)
               if not Path(m).is_file()]
    if missing:
        log.error("the shipped models are missing: %s (train them: see README, 'Models')", ", ".join(missing))
        return 1
    from tools.closed_loop import TrialOptions, run_trial

    opts = TrialOptions(scenario=args.scenario, seed=args.seed, timeout_s=args.timeout, wind_mps=tuple(args.wind),
                        gust_std_mps=args.gust, intruder_at_height_m=args.intruder)
    log.info("closed loop on scenario %s (seed %s); output in %s", args.scenario, args.seed, args.out)
    res = run_trial(args.out, opts)
    log.info("RESULT: %s", res.summary())
    for phase, dt in res.phase_durations_s.items():
        log.info("  %-9s %6.1f s", phase, dt)
    log.info("output: %s (result.json, topdown.png, config/, logs/)", args.out)
    sys.stdout.write(res.summary() + "\n")
    return 0 if res.outcome == "landed" and res.touchdown_safe else 3


if __name__ == "__main__":
    raise SystemExit(main())
