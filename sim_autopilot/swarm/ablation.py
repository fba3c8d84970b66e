"""The guidance's real-air measures side by side: the guidance before them, then each added in turn.

    python -m sim_autopilot.swarm.ablation [SCENARIO] [--turbulence light] [--seeds 1,2,3]
        [--duration-s 330] [--after-s 200] [--workers 2] [--rows K,K,...]

Each row flies the scenario in-process (`engine.InProcessRun`) in the shared turbulence field
with some of today's defaults taken back: the ``[guidance]`` tables of the row are laid over
the formation's, the rows before the throttle change fly the controller's old gains, the
rows before the pitch change its old ±20° limits, every row before the last two the speed
integral's old 10 m zone, and every row before the last no speed priority for a follower
that has overshot (`ThrottleGains.speed_priority_ahead_m`). It prints, per row and seed, the slot error
of every follower after ``--after-s`` (rms and max; the slot at its frontal UAV's position,
turned by the leader's course, `SlotFrame.FORMATION`, the same yardstick for every row), the
closest approach of any two UAVs over the whole run, and for the first row the leader's
heading and course spread (what made the course frames the default). docs/guidance.md keeps
the tables this prints, in light and in moderate turbulence.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np

from swarm_companion.control import ControlLimits, SetpointController, ThrottleGains
from swarm_companion.guidance import SlotFrame

from . import metrics
from .engine import EngineOptions, InProcessRun
from .scenario import load_scenario

_PITCH_20 = ControlLimits(pitch_min_rad=math.radians(-20.0), pitch_max_rad=math.radians(20.0))
_NO_PRIORITY = ThrottleGains(speed_priority_ahead_m=math.inf)
OLD_CONTROLLER = SetpointController(
    limits=dataclasses.replace(_PITCH_20, thrust_rate_max_per_s=0.5),
    gains=dataclasses.replace(
        _NO_PRIORITY,
        kp_per_mps=0.1,
        ki_per_m=0.02,
        climb_ff_per_rad=0.0,
        energy_trade_rad_per_mps=0.0,
    ),
)
"""The throttle loop before the real-air work: 0.1 per m/s, no climb share, no energy trade,
no speed priority, and pitch within ±20°."""
PITCH_20_CONTROLLER = SetpointController(limits=_PITCH_20, gains=_NO_PRIORITY)
"""Today's throttle loop with the pitch limits of before (±20°), without the speed priority."""
NO_PRIORITY_CONTROLLER = SetpointController(gains=_NO_PRIORITY)
"""Today's controller without the speed priority of a follower that has overshot."""

_ZONE_10 = {"integral_zone_m": 10.0}
_OLD_SPEED = {"wind_feedforward": False, "kp_per_s": 0.3, "kd": 0.5, "brake_mps2": 0.0, **_ZONE_10}
_NO_BRAKE = {"brake_mps2": 0.0, **_ZONE_10}
_NO_LAYER = {"layer_m": 0.0}
_NO_WIDEN = {"widen_per_m": 0.0, "carrot_ahead": False, **_NO_LAYER}
_NO_CARROT = {"carrot_ahead": False, **_NO_LAYER}
_COURSE = {"slot_frame": "course"}
ROWS: tuple[tuple[str, dict[str, Any], SetpointController | None], ...] = (
    (
        "before: heading frame, yaw rate, frontal airspeed, throttle 0.1",
        {
            "slot_frame": "heading",
            "reference": {"bandwidth_radps": 0.0},
            "speed": _OLD_SPEED,
            "join": _NO_WIDEN,
        },
        OLD_CONTROLLER,
    ),
    (
        "+ course frame",
        {**_COURSE, "reference": {"bandwidth_radps": 0.0}, "speed": _OLD_SPEED, "join": _NO_WIDEN},
        OLD_CONTROLLER,
    ),
    (
        "+ course rate (reference filter)",
        {**_COURSE, "speed": _OLD_SPEED, "join": _NO_WIDEN},
        OLD_CONTROLLER,
    ),
    (
        "+ wind feed-forward, Kp 0.6, Kd 1.2",
        {**_COURSE, "speed": _NO_BRAKE, "join": _NO_WIDEN},
        OLD_CONTROLLER,
    ),
    (
        "+ throttle 0.8, climb share, energy trade",
        {**_COURSE, "speed": _NO_BRAKE, "join": _NO_WIDEN},
        PITCH_20_CONTROLLER,
    ),
    (
        "+ overshoot rule (widen)",
        {**_COURSE, "speed": _NO_BRAKE, "join": _NO_CARROT},
        PITCH_20_CONTROLLER,
    ),
    (
        "+ pitch limits 25 deg",
        {**_COURSE, "speed": _NO_BRAKE, "join": _NO_CARROT},
        NO_PRIORITY_CONTROLLER,
    ),
    (
        "+ braking curve",
        {**_COURSE, "speed": _ZONE_10, "join": _NO_CARROT},
        NO_PRIORITY_CONTROLLER,
    ),
    (
        "+ carrot ahead of a follower past its slot",
        {**_COURSE, "speed": _ZONE_10, "join": _NO_LAYER},
        NO_PRIORITY_CONTROLLER,
    ),
    ("+ formation frame", {"speed": _ZONE_10, "join": _NO_LAYER}, NO_PRIORITY_CONTROLLER),
    ("+ join layers", {"speed": _ZONE_10}, NO_PRIORITY_CONTROLLER),
    ("+ speed integral within 3 m", {}, NO_PRIORITY_CONTROLLER),
    ("+ speed priority past 10 m ahead (the defaults)", {}, None),
)
"""(label, [guidance] laid over the formation's, every companion's controller (None: the
default one))."""


def fly_row(
    scenario: str, row: int, turbulence: str, seed: int, duration_s: float, after_s: float
) -> dict[str, Any]:
    label, table, controller = ROWS[row]
    sc = load_scenario(scenario)
    sc = dataclasses.replace(
        sc,
        turbulence=turbulence,
        seed=seed,
        gusts="field",
        formation=dataclasses.replace(
            sc.formation, guidance=sc.formation.guidance.merged(table, f"row {row}")
        ),
    )
    opts = EngineOptions(duration_s=duration_s, controller=controller)
    run = InProcessRun(sc, opts)
    report = run.run()
    tracks = run.tracks
    assert tracks is not None
    errors = metrics.slot_errors(tracks, sc.formation, SlotFrame.FORMATION)
    late = tracks.t_s >= after_s
    err = np.concatenate([e[late] for e in errors.values()])
    leader = tracks.index(sc.formation.leader_id)
    v = tracks.vel_ned_mps[leader, late]
    course = np.unwrap(np.arctan2(v[:, 1], v[:, 0]))
    return {
        "row": row,
        "label": label,
        "seed": seed,
        "slot_rms_m": float(np.sqrt(np.mean(err**2))),
        "slot_max_m": float(err.max()),
        "min_separation_m": report["min_separation_m"],
        "leader_heading_std_deg": float(np.degrees(np.std(tracks.yaw_rad[leader, late]))),
        "leader_course_std_deg": float(np.degrees(np.std(course))),
    }


def _fly(args: tuple[str, int, str, int, float, float]) -> dict[str, Any]:
    return fly_row(*args)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_autopilot.swarm.ablation")
    p.add_argument("scenario", nargs="?", default="mission_files/scenarios/v5_straight_east.toml")
    p.add_argument("--turbulence", choices=("none", "light", "moderate", "severe"), default="light")
    p.add_argument("--seeds", default="1,2,3")
    p.add_argument("--duration-s", type=float, default=330.0)
    p.add_argument("--after-s", type=float, default=200.0)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument(
        "--rows", metavar="K,K,...", help="fly only these rows (0: the first; default: all)"
    )
    a = p.parse_args(argv)
    rows = list(range(len(ROWS)))
    if a.rows is not None:
        from .cli import _number_list

        rows = [int(r) for r in _number_list(p, "--rows", a.rows, 0, len(ROWS) - 1, whole=True)]
    try:
        seeds = [int(x) for x in a.seeds.split(",")]
    except ValueError:
        p.error(f"--seeds must be comma-separated whole numbers, got {a.seeds!r}")
    if not a.duration_s > 0.0:
        p.error(f"--duration-s must be positive, got {a.duration_s}")
    if not 0.0 <= a.after_s < a.duration_s:
        p.error(f"--after-s must be within 0..--duration-s, got {a.after_s}")
    if a.workers < 1:
        p.error(f"--workers must be >= 1, got {a.workers}")
    tasks = [(a.scenario, r, a.turbulence, s, a.duration_s, a.after_s) for r in rows for s in seeds]
    with ProcessPoolExecutor(max_workers=a.workers) as pool:
        for out in pool.map(_fly, tasks):
            extra = ""
            if out["row"] == 0:
                extra = (
                    f"  leader heading std {out['leader_heading_std_deg']:.2f} deg,"
                    f" course std {out['leader_course_std_deg']:.2f} deg"
                )
            print(
                f"{out['label']:<64} seed {out['seed']}: slot rms {out['slot_rms_m']:5.2f} m,"
                f" max {out['slot_max_m']:5.1f} m, min separation"
                f" {out['min_separation_m']:5.1f} m{extra}",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
