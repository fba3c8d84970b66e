"""`swarm-sim`: swarm simulation. `sitl SCENARIO` flies a formation with real processes."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..extras import missing_extra


def _summary(report: dict[str, Any]) -> str:
    f = report["formation"]
    g, h = report["gathering"], report["holding"]
    lines = [
        f"scenario {report['scenario']}: {report['sim_time_s']:.0f} s simulated in"
        f" {report['wall_time_s']:.0f} s (x{report['realtime_factor']});"
        f" guidance {f['guidance']['law'] if f.get('guidance') else '-'}",
        f"formation converged: {f['converged']} at {_fmt(f['convergence_time_s'])} s"
        f" (lower bound {_fmt(f['convergence_bound_s'])} s, ratio {_fmt(f['convergence_ratio'])});"
        f" slot error after: rms {_fmt(f['slot_error_rms_m'])} m, p95 {_fmt(f['slot_error_p95_m'])}"
        f" m, max {_fmt(f['slot_error_max_m'])} m; shape error rms {_fmt(f['shape_error_rms_m'])}"
        f" m, max {_fmt(f['shape_error_max_m'])} m",
        f"separation: min {_fmt(report['min_separation_m'])} m, {report['collisions']} collisions"
        f" (< {report['collision_radius_m']:g} m), {report['near_misses']} near misses"
        f" (< {report['near_miss_m']:g} m); gathering min {_fmt(g['min_separation_m'])} m"
        f" {g['collisions']}/{g['near_misses']}, holding min {_fmt(h['min_separation_m'])} m"
        f" {h['collisions']}/{h['near_misses']}",
        "",
        f"{'uav':>4} {'role':<9}{'frontal':>8}{'conv s':>8}{'bound s':>8}{'ratio':>7}"
        f"{'rms m':>7}{'shape m':>8}{'sp Hz':>7}{'min 1s':>7}{'gap s':>7}{'missed':>7}",
    ]
    for v in report["vehicles"]:
        lines.append(
            f"{v['id']:>4} {v['role']:<9}{_fmt(v.get('frontal_id')):>8}"
            f"{_fmt(v.get('convergence_time_s')):>8}{_fmt(v.get('convergence_bound_s')):>8}"
            f"{_fmt(v.get('convergence_ratio')):>7}{_fmt(v.get('slot_error_rms_m')):>7}"
            f"{_fmt(v.get('shape_error_rms_m')):>8}{_fmt(v.get('setpoint_rate_hz')):>7}"
            f"{_fmt(v.get('setpoint_rate_min_1s_hz')):>7}{_fmt(v.get('setpoint_gap_max_s')):>7}"
            f"{_fmt(v.get('setpoint_deadline_misses')):>7}"
        )
    return "\n".join(lines)


def _fmt(v: object) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1 else f"{v:.1f}"
    return str(v)


def run_sitl(argv: Sequence[str]) -> int:
    p = argparse.ArgumentParser(
        prog="swarm-sim sitl",
        description="Fly a scenario with real sim-autopilot and swarm-companion processes.",
    )
    p.add_argument("scenario", type=Path)
    p.add_argument(
        "--speedup",
        type=float,
        default=None,
        help="simulated s per wall s (default: the scenario's)",
    )
    p.add_argument("--duration-s", type=float, default=None, help="simulated seconds after START")
    p.add_argument("--report", type=Path, help="write the JSON run report here")
    p.add_argument("--plot", type=Path, metavar="DIR", help="write plots into DIR")
    p.add_argument(
        "--tlog", type=Path, metavar="DIR", help="write a MAVLink tlog per vehicle into DIR"
    )
    p.add_argument("--logs", type=Path, metavar="DIR", help="keep the processes' logs in DIR")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    if a.speedup is not None and not 0.1 <= a.speedup <= 50:
        p.error(f"--speedup must be within 0.1..50, got {a.speedup}")
    if a.duration_s is not None and not a.duration_s > 0:
        p.error(f"--duration-s must be positive, got {a.duration_s}")
    for extra, what, needed in (
        ("sim", "swarm-sim sitl", True),
        ("plot", "--plot", a.plot is not None),
    ):
        message = missing_extra(extra, what) if needed else None
        if message is not None:
            print(f"swarm-sim: error: {message}", file=sys.stderr)
            return 2
    from .scenario import ScenarioError, load_scenario  # needs the simulator (checked above)

    try:
        sc = load_scenario(a.scenario)
    except ScenarioError as e:
        print(f"swarm-sim: error: {e}", file=sys.stderr)
        return 2
    from .sitl import SitlOptions, SitlRun

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    opts = SitlOptions(
        speedup=a.speedup,
        duration_s=a.duration_s,
        report=a.report,
        plot_dir=a.plot,
        tlog_dir=a.tlog,
        log_dir=a.logs,
        progress=not a.no_progress,
    )
    try:
        report = SitlRun(sc, opts).run()
    except KeyboardInterrupt:
        print("swarm-sim: interrupted; every process stopped", file=sys.stderr)
        return 130
    except RuntimeError as e:
        print(f"swarm-sim: error: {e}", file=sys.stderr)
        return 1
    print(_summary(report))
    if a.report:
        print(f"report: {a.report}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help"):
        print(
            "usage: swarm-sim sitl SCENARIO [--speedup K] [--duration-s S] [--report FILE] [--plot DIR] [--tlog DIR]"
        )
        return 0 if args else 2
    if args[0] == "sitl":
        return run_sitl(args[1:])
    print(f"swarm-sim: error: unknown subcommand {args[0]!r} (known: sitl)", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
