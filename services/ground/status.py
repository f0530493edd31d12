"""`lars status`: a terminal view of every service of a vehicle, its mission phase and best site.

    lars status [--connect tcp/HOST:7447 | --zenoh-config FILE] [--vehicle uav1]
                [--once] [--watch SECONDS] [--wait SECONDS]

It listens for `--wait` seconds (health comes at 1 Hz), then prints one snapshot; `--once`
exits after it (status 0 when anything of the vehicle was heard, 1 when nothing was, 2 when
the bus cannot be reached), otherwise the view refreshes every `--watch` seconds until Ctrl-C.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from datetime import datetime
from typing import Any

from shared_schema.classes import CLASSES

from .view import VehicleView, add_bus_args, best_site, settings_from_args

log = logging.getLogger(__name__)

CLEAR = "\x1b[H\x1b[2J"


def _duration(s: float | None) -> str:
    if s is None:
        return "-"
    if s < 90:
        return f"{s:.0f} s"
    if s < 5400:
        return f"{s / 60:.1f} min"
    return f"{s / 3600:.1f} h"


def _rates(rates: dict[str, float], top: int = 3) -> str:
    items = sorted(rates.items(), key=lambda kv: -kv[1])
    text = " ".join(f"{k} {v:.1f}" for k, v in items[:top])
    return (text + (f" +{len(items) - top}" if len(items) > top else "")) or "-"


def _vec(v: Any, digits: int = 1) -> str:
    return "(" + ", ".join(f"{float(x):.{digits}f}" for x in v) + ")"


def render(view: VehicleView) -> str:
    """The status text: header with phase and reason, best landing site, one row per service."""
    lines = [f"LARS {view.keys.vehicle_id}   {datetime.now().strftime('%Y-%m-%d %H:%M:%S')}"]
    r = view.latest("state")
    if r is None:
        lines.append("phase: - (no flight/state received)")
    else:
        fs = r.msg
        extra = "   AWAITING APPROVAL" if fs.awaiting_approval else ""
        prev = f" from {fs.previous_phase}" if fs.previous_phase else ""
        lines.append(f"phase: {fs.phase}{prev} for {fs.phase_time_s:.1f} s, mission {_duration(fs.mission_time_s)}"
                     f" ({time.monotonic() - r.t_mono:.1f} s ago){extra}")
        lines.append(f"reason: {fs.reason or '-'}")
        if fs.target_m is not None:
            lines.append(f"target: {_vec(fs.target_m)} m")
    sites = view.msg("sites")
    best = best_site(sites)
    if best is not None:
        name = CLASSES[best.class_id].name if 0 <= best.class_id < len(CLASSES) else str(best.class_id)
        lines.append(f"best site: {_vec(best.position_m)} m score {best.score:.2f} {name}, "
                     f"slope {best.slope_rad * 57.2958:.1f} deg, sigma_z {best.sigma_z_m:.3f} m "
                     f"({len(sites.sites)} sites)")
    elif sites is not None:
        lines.append(f"best site: none ({sites.no_site_reason or 'no site found'})")
    else:
        lines.append("best site: - (no mapping/landing_sites received)")
    hz = view.latest("hazard")
    if hz is not None:
        lines.append(f"last hazard: {hz.msg.kind} at {_vec(hz.msg.position_m)} m on the site {_vec(hz.msg.site_m)} m "
                     f"({hz.msg.n_points} points, {time.monotonic() - hz.t_mono:.0f} s ago)")
    tel = view.msg("telemetry")
    if tel is not None:
        batt = f", battery {tel.battery_remaining * 100:.0f} %" if tel.battery_remaining is not None else ""
        lines.append(f"vehicle: {_vec(tel.position_m)} m, {tel.landed_state}, {tel.flight_mode}"
                     f"{', armed' if tel.armed else ''}{batt}")
    lines.append("")
    rows = view.services()
    head = ("SERVICE", "ALIVE", "STATE", "UPTIME", "HEALTH", "DROPS", "RATES (Hz)", "LAST ERROR")
    table = [head]
    for s in rows:
        alive = "alive" if s["alive"] else ("GONE" + (f" {s['gone_for_s']:.0f}s" if s["gone_for_s"] is not None else ""))
        table.append((s["service"], alive, s["state"] or "-", _duration(s["uptime_s"]),
                      f"{s['health_age_s']:.1f}s ago" if s["health_age_s"] is not None else "-",
                      str(s["drops_total"]), _rates(s["rates_hz"]), (s["last_error"] or "-")[:80]))
    if not rows:
        lines.append("no service seen (no alive/* token, no health/* message)")
    else:
        widths = [max(len(row[i]) for row in table) for i in range(len(head) - 1)]
        for row in table:
            lines.append("  ".join(c.ljust(w) for c, w in zip(row[:-1], widths, strict=True)) + "  " + row[-1])
    return "\n".join(lines) + "\n"


def heard_anything(view: VehicleView) -> bool:
    return bool(view.services()) or any(view.latest(n) is not None for n in ("state", "sites", "telemetry"))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lars status", description="terminal status of every service of a vehicle")
    add_bus_args(p)
    p.add_argument("--once", action="store_true", help="print one snapshot and exit (for scripts)")
    p.add_argument("--watch", type=float, default=1.0, metavar="SECONDS", help="refresh period (default 1 s)")
    p.add_argument("--wait", type=float, default=2.5, metavar="SECONDS",
                   help="listen this long before the first snapshot (default 2.5 s; health comes at 1 Hz)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.watch <= 0 or args.wait < 0:
        log.error("--watch must be > 0 and --wait >= 0")
        return 2
    # the view itself shows services coming and going; keep stderr for problems
    logging.getLogger("services.runtime.liveliness").setLevel(logging.WARNING)
    try:
        view = VehicleView.open(settings_from_args(args), args.vehicle, retry_s=5.0)
    except Exception as e:  # BusError, bad vehicle id
        log.error("cannot join the bus: %s", e)
        return 2
    out = sys.stdout
    try:
        time.sleep(args.wait)
        if args.once:
            out.write(render(view))
            out.flush()
            return 0 if heard_anything(view) else 1
        while True:
            out.write((CLEAR if out.isatty() else "\n") + render(view))
            out.flush()
            time.sleep(args.watch)
    except KeyboardInterrupt:
        return 0
    finally:
        view.close()
