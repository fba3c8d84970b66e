"""`swarm-sim`: swarm simulation.

`sitl SCENARIO` flies a formation with real processes (sim-autopilot + swarm-companion per UAV,
MAVLink and Zenoh between them); `run SCENARIO` flies it in one process on the same decision
and autopilot code (`engine.py`), tens of times faster than real time, for studies. Both print
the same summary and write the same JSON report.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import os
import signal
import sys
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..cli import endpoint_arg, field_modes_arg, join_negative_lists, number_list_arg, seed_arg
from ..extras import missing_extra

if TYPE_CHECKING:
    from .scenario import Scenario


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
        f" m, max {_fmt(f['shape_error_max_m'])} m; farthest from its slot once reached"
        f" {_fmt(f.get('slot_error_max_since_reached_m'))} m; held {_fmt(f.get('held_s'))} s"
        f" from {_fmt(f.get('first_held_s'))} s, broke {f.get('breaks', '-')} times",
        f"separation: min {_fmt(report['min_separation_m'])} m, {report['collisions']} collisions"
        f" (< {report['collision_radius_m']:g} m), {report['near_misses']} near misses"
        f" (< {report['near_miss_m']:g} m); gathering min {_fmt(g['min_separation_m'])} m"
        f" {g['collisions']}/{g['near_misses']}, holding min {_fmt(h['min_separation_m'])} m"
        f" {h['collisions']}/{h['near_misses']}",
    ]
    lost = {v["id"]: v["lost_at_s"] for v in report["vehicles"] if v.get("lost_at_s") is not None}
    if lost:
        r = report.get("replanned")
        after = (
            f"; the V of the rest behind UAV {r['leader_id']} from {r['from_s']:.1f} s: slot error"
            f" rms {_fmt(r['slot_error_rms_m'])} m, max {_fmt(r['slot_error_max_m'])} m"
            if r
            else ""
        )
        lines.append("lost: " + ", ".join(f"UAV {u} at {t:.2f} s" for u, t in lost.items()) + after)
    lines += [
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


def _missing_extras(*needs: tuple[str, str, bool]) -> int | None:
    """Exit code 2 after a one-line message naming the first extra that is needed and not
    installed, each need being (extra, what needs it, whether it is needed); None when all
    are there."""
    for extra, needing, needed in needs:
        message = missing_extra(extra, needing) if needed else None
        if message is not None:
            print(f"swarm-sim: error: {message}", file=sys.stderr)
            return 2
    return None


def _add_scenarios_option(p: argparse.ArgumentParser, wanted: str) -> None:
    """--scenarios DIR (default mission_files/scenarios); ``wanted`` says which files."""
    p.add_argument(
        "--scenarios",
        type=Path,
        default=Path("mission_files/scenarios"),
        metavar="DIR",
        help=f"where {wanted} (default mission_files/scenarios)",
    )


def _load_checked(
    path: Path,
    what: str,
    plot_flag: str,
    want_plot: bool,
    overrides: dict[str, Any] | None = None,
    guidance: dict[str, Any] | None = None,
) -> Any:
    """The scenario at ``path`` (with ``overrides`` of its fields), or the exit code 2 after a
    one-line message: the sim extra (and the plot extra when ``want_plot``) missing, or a bad
    scenario file."""
    missing = _missing_extras(("sim", what, True), ("plot", plot_flag, want_plot))
    if missing is not None:
        return missing
    import dataclasses

    from swarm_companion.guidance_config import GuidanceSpecError

    from .scenario import ScenarioError, load_scenario  # needs the simulator (checked above)

    try:
        sc = dataclasses.replace(load_scenario(path), **(overrides or {}))
        if guidance:  # --guidance: laid over the scenario's, as a [guidance] table
            spec = sc.formation.guidance.merged(guidance, "--guidance")
            sc = dataclasses.replace(sc, formation=dataclasses.replace(sc.formation, guidance=spec))
        return sc
    except (ScenarioError, GuidanceSpecError) as e:
        print(f"swarm-sim: error: {e}", file=sys.stderr)
        return 2


_FAULT_FLAGS = (  # flag, fault kind (= its argparse dest), metavar, help
    ("--kill", "kill", "UAV@T", "lose UAV at T simulated s after START: SIGKILL its autopilot "
     "and companion (repeatable)"),
    ("--kill-companion", "kill_companion", "UAV@T", "SIGKILL UAV's companion at T (repeatable)"),
    ("--restart-companion", "restart_companion", "UAV@T", "start a new companion for UAV at T "
     "(repeatable)"),
    ("--freeze", "freeze", "UAV@T:DURATION", "stop UAV's companion (SIGSTOP) at T for DURATION "
     "s, then continue it: alive but silent (repeatable)"),
    ("--partition", "partition", "UAV@T:DURATION", "cut UAV's Zenoh links at T for DURATION s "
     "(its companion's fault layer) (repeatable)"),
)  # fmt: skip


def _add_speedup_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--speedup",
        type=float,
        default=None,
        help="simulated s per wall s (default: the scenario's)",
    )


def _check_speedup(p: argparse.ArgumentParser, speedup: float | None) -> None:
    if speedup is not None and not 0.1 <= speedup <= 50:
        p.error(f"--speedup must be within 0.1..50, got {speedup}")


def _fly_processes(fly: Callable[[], Any]) -> tuple[Any, int | None]:
    """``fly()``'s result, or None and the exit code after a one-line message: 130 on Ctrl-C
    (every process stopped), 1 on a run that failed."""
    try:
        return fly(), None
    except KeyboardInterrupt:
        print("swarm-sim: interrupted; every process stopped", file=sys.stderr)
        return None, 130
    except RuntimeError as e:
        print(f"swarm-sim: error: {e}", file=sys.stderr)
        return None, 1


def run_sitl(argv: Sequence[str]) -> int:
    p = argparse.ArgumentParser(
        prog="swarm-sim sitl",
        description="Fly a scenario with real sim-autopilot and swarm-companion processes.",
    )
    p.add_argument("scenario", type=Path)
    _add_speedup_option(p)
    p.add_argument("--duration-s", type=float, default=None, help="simulated seconds after START")
    p.add_argument("--report", type=Path, help="write the JSON run report here")
    p.add_argument("--plot", type=Path, metavar="DIR", help="write plots into DIR")
    p.add_argument(
        "--tlog", type=Path, metavar="DIR", help="write a MAVLink tlog per vehicle into DIR"
    )
    p.add_argument("--logs", type=Path, metavar="DIR", help="keep the processes' logs in DIR")
    p.add_argument(
        "--gcs",
        type=endpoint_arg(("udp", "udpout")),
        action="append",
        default=[],
        metavar="udp:HOST:PORT",
        help="also stream every vehicle's MAVLink to this ground station and take its commands, "
        "e.g. udp:127.0.0.1:14550 for QGroundControl (repeatable)",
    )
    _add_guidance_option(p)
    _add_fault_options(p)
    for side, what in (
        ("zenoh", "of the neighbours' states it receives (each link apart)"),
        ("mavlink", "of its MAVLink frames in and out"),
    ):
        p.add_argument(
            f"--{side}-loss",
            metavar="P[:BURST]",
            help=f"every companion loses a share P {what}, in bursts of BURST on the mean "
            "(default 1)",
        )
    p.add_argument(
        "--state-timeout-s",
        type=float,
        metavar="S",
        help="every companion's --state-timeout-s (default: the daemon's, 0.5 s)",
    )
    p.add_argument(
        "--signing",
        action="store_true",
        help="MAVLink 2 signing: a key per vehicle (in the log directory); every autopilot "
        "requires signing, and its companion and the harness sign with its key",
    )
    p.add_argument(
        "--zenoh-tls",
        action="store_true",
        help="Zenoh with mutual TLS and access control: a CA and a certificate per UAV (in the "
        "log directory, with openssl) and each companion's configuration",
    )
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    _check_speedup(p, a.speedup)
    if a.state_timeout_s is not None and not (
        math.isfinite(a.state_timeout_s) and a.state_timeout_s > 0
    ):
        p.error(f"--state-timeout-s must be a positive number of seconds, got {a.state_timeout_s}")
    if a.duration_s is not None and not a.duration_s > 0:
        p.error(f"--duration-s must be positive, got {a.duration_s}")
    sc = _load_checked(
        a.scenario,
        "swarm-sim sitl",
        "--plot",
        a.plot is not None,
        guidance=_guidance_overlay(p, a.guidance),
    )
    if isinstance(sc, int):
        return sc
    faults = _faults_given(p, a)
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
        gcs=tuple(a.gcs),
        faults=faults,
        zenoh_loss=a.zenoh_loss,
        mavlink_loss=a.mavlink_loss,
        state_timeout_s=a.state_timeout_s,
        signing=a.signing,
        zenoh_tls=a.zenoh_tls,
    )
    try:
        run = SitlRun(sc, opts)  # checks the faults against the run, and the losses
    except ValueError as e:
        p.error(str(e))
    report, rc = _fly_processes(run.run)
    if rc is not None:
        return rc
    print(_summary(report))
    if a.report:
        print(f"report: {a.report}")
    failed = [ev for ev in report["events"] if ev["kind"] == "tlog_failed"]
    for ev in failed:
        print(f"swarm-sim: error: UAV {ev['uav']}'s tlog stopped: {ev['detail']}", file=sys.stderr)
    return 1 if failed else 0


def run_soak(argv: Sequence[str]) -> int:
    p = argparse.ArgumentParser(
        prog="swarm-sim soak",
        description="Fly a scenario in SITL for hours of simulated time and sample every "
        "autopilot's and companion's memory and CPU as it flies.",
    )
    p.add_argument("scenario", type=Path)
    p.add_argument("--hours", type=float, default=8.0, help="simulated hours (default 8)")
    _add_speedup_option(p)
    p.add_argument(
        "--sample-s", type=float, default=60.0, help="simulated s between samples (default 60)"
    )
    p.add_argument(
        "--warmup-s",
        type=float,
        default=600.0,
        help="simulated s before the memory growth is counted (default 600)",
    )
    p.add_argument("--json", type=Path, metavar="FILE", help="write the soak's figures here")
    p.add_argument("--plot", type=Path, metavar="DIR", help="write soak.png into DIR")
    p.add_argument("--logs", type=Path, metavar="DIR", help="keep the processes' logs in DIR")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    if not (math.isfinite(a.hours) and 0 < a.hours <= 48):
        p.error(f"--hours must be within 0..48, got {a.hours}")
    _check_speedup(p, a.speedup)
    duration = a.hours * 3600.0
    if not (math.isfinite(a.sample_s) and 1.0 <= a.sample_s <= duration / 2):
        p.error(f"--sample-s must be within 1..{duration / 2:g} (half the run), got {a.sample_s}")
    if not (math.isfinite(a.warmup_s) and 0.0 <= a.warmup_s < duration):
        p.error(f"--warmup-s must be within 0..{duration:g} (the run), got {a.warmup_s}")
    sc = _load_checked(a.scenario, "swarm-sim soak", "--plot", a.plot is not None)
    if isinstance(sc, int):
        return sc
    from .sitl import SitlOptions, SitlRun, atomic_write
    from .soak import plot, soak, table

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    run = SitlRun(
        sc,
        SitlOptions(
            speedup=a.speedup,
            duration_s=duration,
            log_dir=a.logs,
            progress=not a.no_progress,
        ),
    )
    result, rc = _fly_processes(lambda: soak(run, a.sample_s, a.warmup_s))
    if rc is not None:
        return rc
    print(table(result))
    if a.json:
        import json

        atomic_write(a.json, json.dumps(result, indent=1))
        print(f"wrote {a.json}")
    if a.plot:
        print(f"wrote {plot(result, a.plot)}")
    return 0


def _add_environment_options(p: argparse.ArgumentParser, seed_help: str) -> None:
    """--turbulence, --gusts, --wind-ned-mps, --seed, --field-modes: the scenario's
    [environment] replaced from the command line (`_environment_overrides`)."""
    p.add_argument("--turbulence", choices=("none", "light", "moderate", "severe"), default=None)
    p.add_argument(
        "--gusts",
        choices=("field", "streams"),
        default=None,
        help="one turbulence field for the swarm (default) or independent streams (stress)",
    )
    p.add_argument(
        "--wind-ned-mps",
        type=number_list_arg(3, "N,E,D"),
        default=None,
        metavar="N,E,D",
        help="steady wind velocity, NED, m/s",
    )
    p.add_argument("--seed", type=seed_arg, default=None, help=seed_help)
    p.add_argument(
        "--field-modes",
        type=field_modes_arg,
        default=None,
        metavar="M",
        help="Fourier modes of the turbulence field (default: the scenario's, 1024)",
    )


def _environment_overrides(a: argparse.Namespace, with_seed: bool = True) -> dict[str, Any]:
    """`_add_environment_options`' values as `Scenario` fields (None: not given; the seed
    left out unless ``with_seed``)."""
    given = {
        "turbulence": a.turbulence,
        "gusts": a.gusts,
        "seed": a.seed if with_seed else None,
        "wind_ned_mps": a.wind_ned_mps,
        "field_modes": a.field_modes,
    }
    return {k: v for k, v in given.items() if v is not None}


def _add_fault_options(p: argparse.ArgumentParser) -> None:
    for flag, kind, form, text in _FAULT_FLAGS:
        p.add_argument(flag, dest=kind, action="append", default=[], metavar=form, help=text)


def _faults_given(p: argparse.ArgumentParser, a: argparse.Namespace) -> tuple[Any, ...]:
    """The faults of the command line's fault flags (`_add_fault_options`); exits with the
    parser's error for a bad one."""
    from .faults import FaultError, parse_fault_arg

    try:
        return tuple(
            parse_fault_arg(flag, kind, v)
            for flag, kind, _, _ in _FAULT_FLAGS
            for v in getattr(a, kind)
        )
    except FaultError as e:
        p.error(str(e))


_RADIUS_HELP = (
    "the report's convergence radius (default: 5 m in calm air and light turbulence, "
    "10 m in moderate and severe, by the turbulence flown)"
)


def _converge_radius_m(given: float | None, sc: Scenario) -> float:
    """The convergence radius asked for, else the one of the turbulence the scenario flies."""
    from .metrics import CONVERGE_RADIUS_BY_TURBULENCE_M

    return given if given is not None else CONVERGE_RADIUS_BY_TURBULENCE_M[sc.turbulence]


def run_inprocess(argv: Sequence[str]) -> int:
    p = argparse.ArgumentParser(
        prog="swarm-sim run",
        description="Fly a scenario in one process on the companions' and autopilots' own code.",
    )
    p.add_argument("scenario", type=Path)
    p.add_argument("--duration-s", type=float, default=None, help="simulated seconds after START")
    _add_environment_options(p, seed_help="turbulence seed")
    p.add_argument(
        "--converge-radius-m",
        type=float,
        default=None,
        help=_RADIUS_HELP,
    )
    p.add_argument("--report", type=Path, help="write the JSON run report here")
    p.add_argument("--plot", type=Path, metavar="DIR", help="write plots into DIR")
    _add_guidance_option(p)
    _add_fault_options(p)
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(join_negative_lists(argv))
    if a.duration_s is not None and not a.duration_s > 0:
        p.error(f"--duration-s must be positive, got {a.duration_s}")
    if a.converge_radius_m is not None and not a.converge_radius_m > 0:
        p.error(f"--converge-radius-m must be positive, got {a.converge_radius_m}")
    sc = _load_checked(
        a.scenario,
        "swarm-sim run",
        "--plot",
        a.plot is not None,
        _environment_overrides(a),
        _guidance_overlay(p, a.guidance),
    )
    if isinstance(sc, int):
        return sc
    faults = _faults_given(p, a)
    from .engine import EngineOptions, InProcessRun
    from .faults import FaultError
    from .sitl import atomic_write

    try:
        run = InProcessRun(
            sc,
            EngineOptions(
                duration_s=a.duration_s,
                converge_radius_m=_converge_radius_m(a.converge_radius_m, sc),
                progress=not a.no_progress,
                faults=faults,
            ),
        )
    except FaultError as e:  # a fault on no such UAV, or after the run's end
        p.error(str(e))
    try:
        report = run.run()
    except KeyboardInterrupt:
        print("swarm-sim: interrupted", file=sys.stderr)
        return 130
    print(_summary(report))
    if a.report:
        import json

        from .trackfile import save_tracks, tracks_path

        if run.tracks is not None:  # for swarm-sim plot REPORT
            where = tracks_path(a.report)
            save_tracks(where, run.tracks, sc.formation)
            report["tracks_file"] = where.name
        atomic_write(a.report, json.dumps(report, indent=2))
        print(f"report: {a.report}")
    if a.plot is not None and run.tracks is not None:
        from .plots import plot_run

        plot_run(run.tracks, sc.formation, report, a.plot, sc.name)
    return 0


def run_batch(argv: Sequence[str]) -> int:
    p = argparse.ArgumentParser(
        prog="swarm-sim batch",
        description="Fly R runs of a scenario at once, every aircraft of every run in one array "
        "(the autopilots' kernels and the companions' array code). Run k flies turbulence seed "
        "S + k.",
    )
    p.add_argument("scenario", type=Path)
    p.add_argument("--runs", type=int, default=10, help="runs (default 10)")
    p.add_argument("--duration-s", type=float, default=None, help="simulated seconds after START")
    _add_environment_options(p, seed_help="seed S of run 0 (default: the scenario's)")
    p.add_argument(
        "--latency-cycles", type=int, default=1, help="state delivery delay, companion cycles"
    )
    p.add_argument(
        "--loss",
        type=float,
        default=0.0,
        help="probability that a state is lost on its way to each follower (default 0)",
    )
    p.add_argument(
        "--converge-radius-m",
        type=float,
        default=None,
        help=_RADIUS_HELP,
    )
    p.add_argument("--report", type=Path, help="write the JSON of every run's report here")
    p.add_argument(
        "--plot",
        type=Path,
        metavar="DIR",
        help="draw every run's tracks and errors (at 5 Hz) into DIR as <scenario>_run<k>_*.png",
    )
    _add_guidance_option(p)
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(join_negative_lists(argv))
    if not 1 <= a.runs <= 100_000:
        p.error(f"--runs must be within 1..100000, got {a.runs}")
    if a.duration_s is not None and not a.duration_s > 0:
        p.error(f"--duration-s must be positive, got {a.duration_s}")
    if not 0 <= a.latency_cycles <= 50:
        p.error(f"--latency-cycles must be within 0..50, got {a.latency_cycles}")
    if not 0.0 <= a.loss <= 1.0:  # NaN fails too
        p.error(f"--loss must be within 0..1, got {a.loss}")
    if a.converge_radius_m is not None and not a.converge_radius_m > 0:
        p.error(f"--converge-radius-m must be positive, got {a.converge_radius_m}")
    sc = _load_checked(
        a.scenario,
        "swarm-sim batch",
        "--plot",
        False,
        _environment_overrides(a, with_seed=False),
        _guidance_overlay(p, a.guidance),
    )
    if isinstance(sc, int):
        return sc
    import dataclasses
    import json

    from .batch import BatchOptions, BatchRun
    from .sitl import atomic_write

    seed0 = sc.seed if a.seed is None else a.seed
    runs = [dataclasses.replace(sc, seed=seed0 + k) for k in range(a.runs)]
    batch = BatchRun(
        runs,
        BatchOptions(
            duration_s=a.duration_s,
            latency_cycles=a.latency_cycles,
            loss=a.loss,
            converge_radius_m=_converge_radius_m(a.converge_radius_m, sc),
            progress=not a.no_progress,
        ),
    )
    try:
        reports = batch.run()
    except KeyboardInterrupt:
        print("swarm-sim: interrupted", file=sys.stderr)
        return 130
    steps = batch.aircraft_steps / batch.wall_time_s
    print(_batch_table(reports))
    print(
        f"{a.runs} runs x {len(sc.ids)} UAVs x {batch.duration_s:g} s in {batch.wall_time_s:.1f} s:"
        f" {steps:,.0f} aircraft-steps/s"
    )
    if a.report:
        doc = {
            "scenario": sc.name,
            "runs": a.runs,
            "seed": seed0,
            "seeds": [seed0 + k for k in range(a.runs)],
            "duration_s": batch.duration_s,
            "wall_time_s": round(batch.wall_time_s, 3),
            "aircraft_steps_per_s": round(steps),
            "reports": reports,
        }
        atomic_write(a.report, json.dumps(doc, indent=2))
        print(f"report: {a.report}")
    if a.plot is not None:
        from .plots import plot_run

        for k, (report, tracks) in enumerate(zip(reports, batch.tracks, strict=True)):
            plot_run(tracks, sc.formation, report, a.plot, f"{sc.name}_run{k}")
        print(f"plots: {a.plot}/{sc.name}_run<k>_tracks.png, _errors.png")
    return 0


def _batch_table(reports: Sequence[dict[str, Any]]) -> str:
    """One line per run: seed, convergence, slot rms and max, the farthest from its slot once
    reached, how long the V held and how often it broke, separation, collisions."""
    lines = [
        f"{'run':>4}{'seed':>8}{'conv s':>8}{'rms m':>7}{'max m':>7}{'since m':>8}"
        f"{'held s':>8}{'breaks':>7}{'min sep m':>10}{'coll':>5}{'near':>5}"
    ]
    for k, r in enumerate(reports):
        f = r["formation"]
        lines.append(
            f"{k:>4}{r['seed']:>8}{_fmt(f['convergence_time_s']):>8}"
            f"{_fmt(f['slot_error_rms_m']):>7}{_fmt(f['slot_error_max_m']):>7}"
            f"{_fmt(f['slot_error_max_since_reached_m']):>8}"
            f"{_fmt(f['held_s']):>8}{f['breaks']:>7}"
            f"{_fmt(r['min_separation_m']):>10}{r['collisions']:>5}{r['near_misses']:>5}"
        )
    return "\n".join(lines)


def _number_list(
    p: argparse.ArgumentParser, flag: str, text: str, lo: float, hi: float, whole: bool = False
) -> list[float]:
    """``text`` as comma-separated numbers within ``lo..hi`` (whole numbers when ``whole``), or
    exit 2 naming ``flag``."""
    try:
        values = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        values = []
    kind = "whole numbers" if whole else "numbers"
    if not values or not all(
        math.isfinite(v) and lo <= v <= hi and (not whole or v == int(v)) for v in values
    ):
        p.error(
            f"{flag} must be a comma-separated list of {kind} within {lo:g}..{hi:g}, got {text!r}"
        )
    return values


def run_envelope(argv: Sequence[str]) -> int:
    p = argparse.ArgumentParser(
        prog="swarm-sim envelope",
        description="Fly a scenario over wind speed x direction x turbulence (in-process) and "
        "print where the V forms and holds.",
    )
    p.add_argument("scenario", type=Path)
    p.add_argument("--wind-mps", default="0,5,10", help="wind speeds, m/s (default 0,5,10)")
    p.add_argument(
        "--wind-from-deg",
        default="0,90,180,270",
        help="directions the wind blows from, deg (0 north, 90 east; default 0,90,180,270)",
    )
    p.add_argument(
        "--turbulence", default="none,light,moderate", help="levels (default none,light,moderate)"
    )
    p.add_argument("--seeds", default="1", help="turbulence seeds per cell (default 1)")
    p.add_argument("--duration-s", type=float, default=300.0, help="simulated s per flight")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="processes")
    p.add_argument("--out", type=Path, metavar="DIR", help="write envelope.json and envelope.png")
    a = p.parse_args(list(argv))
    winds = _number_list(p, "--wind-mps", a.wind_mps, 0.0, 30.0)
    dirs = _number_list(p, "--wind-from-deg", a.wind_from_deg, 0.0, 360.0)
    seeds = [int(x) for x in _number_list(p, "--seeds", a.seeds, 0, 2**31 - 1, whole=True)]
    turbs = [t.strip() for t in a.turbulence.split(",") if t.strip()]
    known = ("none", "light", "moderate", "severe")
    if not turbs or any(t not in known for t in turbs):
        p.error(
            f"--turbulence must be a comma-separated list of {', '.join(known)}, got {a.turbulence!r}"
        )
    if not a.duration_s > 0:
        p.error(f"--duration-s must be positive, got {a.duration_s}")
    if a.workers < 1:
        p.error(f"--workers must be >= 1, got {a.workers}")
    sc = _load_checked(a.scenario, "swarm-sim envelope", "--out", a.out is not None)
    if isinstance(sc, int):
        return sc
    from . import envelope

    try:
        flights = envelope.run_grid(sc, winds, dirs, turbs, seeds, a.duration_s, a.workers)
    except KeyboardInterrupt:
        print("swarm-sim: interrupted", file=sys.stderr)
        return 130
    rows = envelope.summarise(flights)
    print(f"envelope of {sc.name}: {len(flights)} flights of {a.duration_s:g} s")
    print(envelope.table(rows))
    if a.out is not None:
        import json

        from .sitl import atomic_write

        atomic_write(
            a.out / "envelope.json", json.dumps({"cells": rows, "flights": flights}, indent=2)
        )
        envelope.plot(rows, a.out / "envelope.png", sc.name)
        print(f"wrote {a.out / 'envelope.json'} and {a.out / 'envelope.png'}")
    return 0


def _name_list(p: argparse.ArgumentParser, flag: str, text: str, known: Sequence[str]) -> list[str]:
    """``text`` as a comma-separated list of distinct names from ``known``, or exit 2."""
    names = [x.strip() for x in text.split(",") if x.strip()]
    if not names or any(n not in known for n in names) or len(set(names)) != len(names):
        p.error(
            f"{flag} must be a comma-separated list of distinct names from {', '.join(known)},"
            f" got {text!r}"
        )
    return names


def _add_guidance_option(p: argparse.ArgumentParser) -> None:
    """`--guidance KEY=VALUE` (repeatable), read by `_guidance_overlay`."""
    p.add_argument(
        "--guidance",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="laid over the formation's guidance, e.g. law=pn or join.layer_m=10 (repeatable)",
    )


def _guidance_overlay(p: argparse.ArgumentParser, items: Sequence[str]) -> dict[str, Any]:
    """``KEY=VALUE`` items as a nested [guidance] table (``join.layer_m=10`` ->
    ``{"join": {"layer_m": 10}}``); a value is read as TOML (a number, true/false, a quoted
    string), else taken as a bare string. Exit 2 on an item without ``=`` or a key clash."""
    import tomllib

    table: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        parts = [k.strip() for k in key.split(".")]
        if not sep or not all(parts) or len(parts) > 2:
            p.error(f"--guidance must be KEY=VALUE or TABLE.KEY=VALUE, got {item!r}")
        try:
            value: Any = tomllib.loads(f"v = {text.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = text.strip()
        node = table
        for k in parts[:-1]:
            node = node.setdefault(k, {})
            if not isinstance(node, dict):
                p.error(f"--guidance {item!r}: {k!r} is already a value, not a table")
        if isinstance(node.get(parts[-1]), dict):
            p.error(f"--guidance {item!r}: {parts[-1]!r} is a table, not a value")
        node[parts[-1]] = value
    return table


def _add_study_options(p: argparse.ArgumentParser) -> None:
    """--workers, --scheduler, --json, --no-progress: how a study of many flights is flown."""
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="processes")
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="fly the runs on a Dask distributed cluster (tcp://host:8786; the cluster extra)",
    )
    p.add_argument("--json", type=Path, metavar="FILE", help="write the study's JSON here")
    p.add_argument("--no-progress", action="store_true")


def _fly_study(
    p: argparse.ArgumentParser,
    a: argparse.Namespace,
    name: str,
    n: int,
    fly: Callable[[Callable[[dict[str, Any]], None] | None], list[dict[str, Any]]],
) -> tuple[list[dict[str, Any]], float] | int:
    """Fly a study's ``n`` runs with a progress bar: (results, wall s), or an exit code with
    the reason printed (a missing extra, a bad scenario or guidance key, no scheduler)."""
    if a.workers < 1:
        p.error(f"--workers must be >= 1, got {a.workers}")
    missing = _missing_extras(
        ("sim", f"swarm-sim {name}", True),
        ("plot", "--plot", getattr(a, "plot", None) is not None),
        ("cluster", "--scheduler", a.scheduler is not None),
    )
    if missing is not None:
        return missing
    import time

    from swarm_companion.guidance_config import GuidanceSpecError

    from .scenario import ScenarioError
    from .sitl import progress_bar

    bar = progress_bar(n, not a.no_progress, name, unit="runs")
    t0 = time.perf_counter()
    try:
        results = fly((lambda r: bar.update(1)) if bar else None)
    except (ScenarioError, GuidanceSpecError) as e:
        print(f"swarm-sim: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # the scheduler cannot be reached (distributed raises OSError)
        print(f"swarm-sim: error: --scheduler {a.scheduler}: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("swarm-sim: interrupted", file=sys.stderr)
        return 130
    finally:
        if bar is not None:
            bar.close()
    return results, time.perf_counter() - t0


def _finish_study(
    a: argparse.Namespace,
    results: list[dict[str, Any]],
    wall: float,
    duration_s: float,
    figures: dict[str, Any],
    settings: dict[str, Any],
) -> None:
    """A study's last lines (runs, wall time, where, aircraft-steps/s) and its JSON: the
    ``figures``, the settings with the scheduler, the timing and every run."""
    import json

    from .sitl import atomic_write
    from .studies import aircraft_steps_per_s

    rate = aircraft_steps_per_s(results, duration_s, wall)
    where = f"the cluster at {a.scheduler}" if a.scheduler else f"{a.workers} workers"
    print(f"{len(results)} runs in {wall:.0f} s on {where} ({rate:.0f} aircraft steps/s)")
    if a.json is not None:
        doc = {
            **figures,
            "settings": {**settings, "scheduler": a.scheduler},
            "wall_time_s": wall,
            "aircraft_steps_per_s": rate,
            "runs": results,
        }
        atomic_write(a.json, json.dumps(doc, indent=2))
        print(f"wrote {a.json}")


def _add_study_field_modes(p: argparse.ArgumentParser) -> None:
    """--field-modes of a study (`montecarlo.STUDY_FIELD_MODES` by default)."""
    from .montecarlo import STUDY_FIELD_MODES

    p.add_argument(
        "--field-modes",
        type=field_modes_arg,
        default=STUDY_FIELD_MODES,
        metavar="M",
        help=f"Fourier modes of each run's turbulence field (default {STUDY_FIELD_MODES}; "
        "SITL uses 1024)",
    )


def run_montecarlo(argv: Sequence[str]) -> int:
    from .montecarlo import KNOWN_VARIANTS, MANEUVERS, VARIANTS

    p = argparse.ArgumentParser(
        prog="swarm-sim montecarlo",
        description="The paper's Table 5: collisions under prioritized and leader tracking, over "
        "runs with dispersed initial conditions (in-process flights, paired by run).",
    )
    p.add_argument("--runs", type=int, default=100, help="runs per cell (default 100)")
    p.add_argument("--seed", type=seed_arg, default=1, help="study seed (default 1)")
    p.add_argument("--maneuvers", default=",".join(MANEUVERS), help="default: all four")
    p.add_argument(
        "--variants",
        default=",".join(VARIANTS),
        help=f"some of {','.join(KNOWN_VARIANTS)} (+guard: the separation guard on; "
        "default: priority,leader)",
    )
    p.add_argument("--duration-s", type=float, default=240.0, help="simulated s per run")
    _add_study_field_modes(p)
    p.add_argument("--turbulence", choices=("none", "light", "moderate", "severe"), default="light")
    p.add_argument("--collision-m", type=float, default=3.0, help="collision distance, m")
    p.add_argument("--near-miss-m", type=float, default=10.0, help="near-miss distance, m")
    p.add_argument("--along-sd-m", type=float, default=150.0, help="start dispersion along, m")
    p.add_argument("--cross-sd-m", type=float, default=150.0, help="start dispersion across, m")
    p.add_argument("--alt-sd-m", type=float, default=10.0, help="start dispersion in height, m")
    p.add_argument(
        "--heading-spread-deg", type=float, default=60.0, help="start heading +- spread, deg"
    )
    p.add_argument(
        "--no-permute", action="store_true", help="keep each follower on its Table 4 start"
    )
    _add_scenarios_option(p, "the maneuvers' scenarios are")
    _add_guidance_option(p)
    _add_study_options(p)
    p.add_argument("--plot", type=Path, metavar="DIR", help="write the separation plot into DIR")
    a = p.parse_args(list(argv))
    from .montecarlo import Dispersion, Settings

    try:
        settings = Settings(
            runs=a.runs,
            seed=a.seed,
            maneuvers=tuple(_name_list(p, "--maneuvers", a.maneuvers, tuple(MANEUVERS))),
            variants=tuple(_name_list(p, "--variants", a.variants, KNOWN_VARIANTS)),
            duration_s=a.duration_s,
            turbulence=a.turbulence,
            field_modes=a.field_modes,
            collision_m=a.collision_m,
            near_miss_m=a.near_miss_m,
            dispersion=Dispersion(
                a.along_sd_m, a.cross_sd_m, a.alt_sd_m, a.heading_spread_deg, not a.no_permute
            ),
            guidance=_guidance_overlay(p, a.guidance),
        )
        settings.check()
    except ValueError as e:
        p.error(str(e))
    from . import montecarlo

    n = len(settings.maneuvers) * len(settings.variants) * settings.runs
    flown = _fly_study(
        p,
        a,
        "montecarlo",
        n,
        lambda on_result: montecarlo.run_study(
            settings, a.scenarios, a.workers, on_result, scheduler=a.scheduler
        ),
    )
    if isinstance(flown, int):
        return flown
    results, wall = flown
    cells, tests = montecarlo.summarise(results, settings.collision_m, settings.near_miss_m)
    print(montecarlo.table(cells, tests, settings))
    _finish_study(
        a,
        results,
        wall,
        settings.duration_s,
        {"cells": cells, "paired_tests": tests},
        montecarlo.settings_dict(settings),
    )
    if a.plot is not None:
        out = a.plot / "montecarlo_min_separation.png"
        montecarlo.plot(results, settings, out)
        print(f"wrote {out}")
    return 0


def run_sensitivity(argv: Sequence[str]) -> int:
    from .sensitivity import LAWS, TABLES

    p = argparse.ArgumentParser(
        prog="swarm-sim sensitivity",
        description="The paper's Tables 1-3: PID, NGL, PN and PP with noise on their "
        "coefficients, on the measured distance and on the measured position of the frontal "
        "UAV (batch-engine flights of the v2_formed pair, paired by run).",
    )
    p.add_argument("--runs", type=int, default=100, help="runs per cell (default 100)")
    p.add_argument("--seed", type=seed_arg, default=1, help="study seed (default 1)")
    p.add_argument("--laws", default=",".join(LAWS), help="default: pid,ngl,pn,pp")
    p.add_argument("--tables", default=",".join(TABLES), help="default: all three")
    p.add_argument("--noise-pct", default="5,10,20,30", help="noise SDs, %% (default 5,10,20,30)")
    p.add_argument("--duration-s", type=float, default=60.0, help="simulated s per run")
    p.add_argument("--settle-s", type=float, default=20.0, help="figures from this time on, s")
    p.add_argument("--turbulence", choices=("none", "light", "moderate", "severe"), default="light")
    _add_study_field_modes(p)
    p.add_argument("--fov-h-deg", type=float, default=120.0, help="camera width, deg")
    p.add_argument("--fov-v-deg", type=float, default=70.0, help="camera height, deg")
    _add_scenarios_option(p, "v2_formed.toml is")
    _add_guidance_option(p)
    _add_study_options(p)
    a = p.parse_args(list(argv))
    from . import sensitivity

    try:
        settings = sensitivity.Settings(
            runs=a.runs,
            seed=a.seed,
            laws=tuple(_name_list(p, "--laws", a.laws, LAWS)),
            tables=tuple(_name_list(p, "--tables", a.tables, TABLES)),
            noise_pct=tuple(_number_list(p, "--noise-pct", a.noise_pct, 0.0, 100.0)),
            duration_s=a.duration_s,
            settle_s=a.settle_s,
            turbulence=a.turbulence,
            field_modes=a.field_modes,
            fov_h_deg=a.fov_h_deg,
            fov_v_deg=a.fov_v_deg,
            guidance=_guidance_overlay(p, a.guidance),
        )
        settings.check()
    except ValueError as e:
        p.error(str(e))
    n = len(sensitivity.tasks(settings, ""))
    flown = _fly_study(
        p,
        a,
        "sensitivity",
        n,
        lambda on_result: sensitivity.run_study(
            settings, a.scenarios, a.workers, on_result, scheduler=a.scheduler
        ),
    )
    if isinstance(flown, int):
        return flown
    results, wall = flown
    tables = sensitivity.summarise(results, settings)
    print(sensitivity.table_text(tables, settings))
    _finish_study(
        a,
        results,
        wall,
        settings.duration_s,
        {"tables": tables},
        sensitivity.settings_dict(settings),
    )
    return 0


def run_tracking(argv: Sequence[str]) -> int:
    from .tracking import LAWS, SHAPES

    p = argparse.ArgumentParser(
        prog="swarm-sim tracking",
        description="The paper's Figs. 7-8: each guidance law's answer to a cross-track step "
        "while following a virtual target along a straight line or a circle (in-process).",
    )
    p.add_argument("shape", choices=SHAPES)
    p.add_argument("--laws", default=",".join(LAWS), help="default: pid,ngl,pn,pp")
    p.add_argument("--speed-mps", type=float, default=20.0, help="the target's speed, m/s")
    p.add_argument("--radius-m", type=float, default=500.0, help="the circle's radius, m")
    p.add_argument("--step-m", type=float, default=10.0, help="start offset, m, + to the right")
    p.add_argument("--trail-m", type=float, default=30.0, help="slot distance behind, m")
    p.add_argument("--band-m", type=float, default=1.0, help="settled within this, m")
    p.add_argument("--duration-s", type=float, default=60.0, help="simulated s per law")
    p.add_argument("--json", type=Path, metavar="FILE", help="write the figures here")
    p.add_argument("--plot", type=Path, metavar="DIR", help="write tracking_<shape>.png here")
    a = p.parse_args(list(argv))
    from . import tracking

    try:
        settings = tracking.TrackSettings(
            shape=a.shape,
            laws=tuple(_name_list(p, "--laws", a.laws, LAWS)),
            speed_mps=a.speed_mps,
            radius_m=a.radius_m,
            step_m=a.step_m,
            trail_m=a.trail_m,
            band_m=a.band_m,
            duration_s=a.duration_s,
        )
        settings.check()
    except ValueError as e:
        p.error(str(e))
    missing = _missing_extras(
        ("sim", "swarm-sim tracking", True), ("plot", "--plot", a.plot is not None)
    )
    if missing is not None:
        return missing
    import json

    from .sitl import atomic_write

    results = tracking.run(settings)
    print(tracking.summary(results, settings))
    if a.json is not None:
        atomic_write(a.json, json.dumps(tracking.to_json(results, settings), indent=2))
        print(f"wrote {a.json}")
    if a.plot is not None:
        out = a.plot / f"tracking_{a.shape}.png"
        tracking.plot(results, settings, out)
        print(f"wrote {out}")
    return 0


def run_bench(argv: Sequence[str]) -> int:
    p = argparse.ArgumentParser(
        prog="swarm-sim bench",
        description="The project's speed in one run: one aircraft, fleets of 1 to 10 000, the "
        "in-process engine with guidance, the companion's latency and CPU, the largest SITL "
        "swarm that holds real time here, JSBSim beside them.",
    )
    p.add_argument("--json", type=Path, metavar="FILE", help="write the figures here")
    p.add_argument("--quick", action="store_true", help="short measurements (a smoke run)")
    p.add_argument("--no-sitl", action="store_true", help="skip the SITL probe")
    p.add_argument("--no-companion", action="store_true", help="skip the companion bench")
    _add_scenarios_option(p, "v5_straight_east.toml and v9_straight_east.toml are")
    a = p.parse_args(list(argv))
    missing = _missing_extras(("sim", "swarm-sim bench", True))
    if missing is not None:
        return missing
    for name in ("v5_straight_east", "v9_straight_east"):
        if not (a.scenarios / f"{name}.toml").is_file():
            print(f"swarm-sim: error: --scenarios {a.scenarios}: no {name}.toml", file=sys.stderr)
            return 2
    import json

    from . import bench
    from .sitl import atomic_write

    try:
        figures = bench.run(
            a.scenarios, a.quick, with_sitl=not a.no_sitl, with_companion=not a.no_companion
        )
    except (RuntimeError, TimeoutError, OSError) as e:
        print(f"swarm-sim: error: bench: {e}", file=sys.stderr)
        return 1
    print(bench.summary(figures))
    if a.json is not None:
        atomic_write(a.json, json.dumps(figures, indent=2))
        print(f"wrote {a.json}")
    return 0


def run_plot(argv: Sequence[str]) -> int:
    p = argparse.ArgumentParser(
        prog="swarm-sim plot",
        description="The figures of a saved run (a report written by swarm-sim sitl or run "
        "with --report, and the tracks file beside it).",
    )
    p.add_argument("report", type=Path)
    p.add_argument("--out", type=Path, metavar="DIR", help="default: the report's folder")
    a = p.parse_args(list(argv))
    missing = _missing_extras(("plot", "swarm-sim plot", True))
    if missing is not None:
        return missing
    import json

    from .trackfile import TrackFileError, load_tracks

    try:
        report = json.loads(a.report.read_text())
    except OSError as e:
        print(f"swarm-sim: error: {a.report}: cannot read ({e.strerror or e})", file=sys.stderr)
        return 2
    except json.JSONDecodeError as e:
        print(f"swarm-sim: error: {a.report}: not a JSON run report ({e})", file=sys.stderr)
        return 2
    name = report.get("tracks_file") if isinstance(report, dict) else None
    if not isinstance(name, str) or not name:
        print(
            f"swarm-sim: error: {a.report}: no tracks_file (a report written by swarm-sim "
            "sitl or run with --report names one)",
            file=sys.stderr,
        )
        return 2
    try:
        tracks, formation = load_tracks(a.report.parent / name)
    except TrackFileError as e:
        print(f"swarm-sim: error: {e}", file=sys.stderr)
        return 2
    from .plots import plot_run

    out = a.out if a.out is not None else a.report.parent
    title = str(report.get("scenario") or a.report.stem)
    for path in plot_run(tracks, formation, report, out, title):
        print(f"wrote {path}")
    return 0


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the program is, so that whatever Ctrl-C stops and cleans up
    (processes, worker pools, temporary files) is stopped and cleaned up the same way."""


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[list[int]]:
    """SIGTERM raises `Terminated` once (a second one during the clean-up is ignored); the
    list yielded holds the signal once it came. A no-op off the main thread."""
    got: list[int] = []

    def handler(signum: int, frame: Any) -> None:
        if not got:
            got.append(signum)
            raise Terminated

    try:
        old = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread: leave the signal alone
        yield got
        return
    try:
        yield got
    finally:
        signal.signal(signal.SIGTERM, old)


def main(argv: Sequence[str] | None = None) -> int:
    """`swarm-sim`: exit 0 on success, 1 on a failed run or a file that cannot be written, 2
    on bad input, 130 on Ctrl-C and 143 on SIGTERM (every child process stopped first)."""
    with _sigterm_as_interrupt() as got:
        try:
            rc = _dispatch(argv)
        except KeyboardInterrupt:
            print("swarm-sim: interrupted", file=sys.stderr)
            rc = 130
        except OSError as e:  # a write that failed: a full disk, a read-only directory
            where = f"{e.filename}: " if e.filename else ""
            print(f"swarm-sim: error: {where}{e.strerror or e}", file=sys.stderr)
            rc = 1
    return 143 if got and rc == 130 else rc


def _dispatch(argv: Sequence[str] | None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help"):
        print(
            "usage: swarm-sim sitl SCENARIO [--speedup K] [--duration-s S] [--report FILE] [--plot DIR] [--tlog DIR]\n"
            "                 [--kill UAV@T] [--kill-companion UAV@T] [--restart-companion UAV@T]\n"
            "                 [--freeze UAV@T:S] [--partition UAV@T:S] [--zenoh-loss P[:B]] [--mavlink-loss P[:B]]\n"
            "       swarm-sim run SCENARIO [--duration-s S] [--turbulence L] [--gusts field|streams]\n"
            "                 [--wind-ned-mps N,E,D] [--seed S] [--report FILE] [--plot DIR]\n"
            "       swarm-sim batch SCENARIO [--runs N] [--seed S] [--duration-s S] [--report FILE]\n"
            "       swarm-sim envelope SCENARIO [--wind-mps 0,5,10] [--wind-from-deg 0,90,180,270]\n"
            "                 [--turbulence none,light,moderate] [--seeds 1] [--out DIR]\n"
            "       swarm-sim montecarlo [--runs 100] [--maneuvers cruise,climb,turn,helical]\n"
            "                 [--variants priority,leader] [--seed S] [--json FILE] [--plot DIR]\n"
            "       swarm-sim sensitivity [--runs 100] [--laws pid,ngl,pn,pp]\n"
            "                 [--tables control_parameter,distance,leader_location] [--json FILE]\n"
            "       swarm-sim tracking line|circle [--laws pid,ngl,pn,pp] [--json FILE] [--plot DIR]\n"
            "       swarm-sim bench [--json FILE] [--quick] [--no-sitl] [--no-companion]\n"
            "       swarm-sim plot REPORT [--out DIR]\n"
            "       swarm-sim soak SCENARIO [--hours 8] [--speedup K] [--sample-s 60] [--json FILE] [--plot DIR]"
        )
        return 0 if args else 2
    if args[0] == "sitl":
        return run_sitl(args[1:])
    if args[0] == "run":
        return run_inprocess(args[1:])
    if args[0] == "batch":
        return run_batch(args[1:])
    if args[0] == "envelope":
        return run_envelope(args[1:])
    if args[0] == "montecarlo":
        return run_montecarlo(args[1:])
    if args[0] == "sensitivity":
        return run_sensitivity(args[1:])
    if args[0] == "tracking":
        return run_tracking(args[1:])
    if args[0] == "bench":
        return run_bench(args[1:])
    if args[0] == "plot":
        return run_plot(args[1:])
    if args[0] == "soak":
        return run_soak(args[1:])
    print(
        f"swarm-sim: error: unknown subcommand {args[0]!r} (known: sitl, run, batch, envelope, "
        "montecarlo, sensitivity, tracking, bench, plot, soak)",
        file=sys.stderr,
    )
    return 2


if __name__ == "__main__":
    sys.exit(main())
