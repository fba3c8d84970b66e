"""`swarm-sim bench`: the project's speed in one place, every figure measured in one run.

- ``single_aircraft``: one `SimVehicle` (mode logic, autopilot, actuators, RK4 at 100 Hz, no
  I/O), calm and in moderate turbulence (`sim_autopilot.bench`), one core;
- ``fleet``: aircraft-steps per second of the array kernels (physics and autopilot, no
  guidance) for N = 1 ... 10 000 aircraft; from `autopilot.PARALLEL_MIN_N` aircraft on the
  kernel runs on numba's threads (``cores``);
- ``inprocess``: aircraft-steps per second of the in-process engine with guidance (five
  autopilots and five companions, `engine.InProcessRun`, light turbulence), one core: what a
  `swarm-sim montecarlo` or `sensitivity` run costs;
- ``batch``: aircraft-steps per second of `swarm-sim batch` (the same flight, in calm air and
  in light turbulence, for 1 ... 400 runs of five UAVs at once: the kernels on numba's threads,
  the companions' array code on one);
- ``companion``: the daemon's latency and CPU (`swarm-companion bench`), the daemon pinned to
  one core;
- ``sitl``: the largest swarm of real processes that holds real time here, a bounded probe:
  the V of 5, then of 9, flown at speed-up 1; a swarm holds when every follower's fewest
  setpoints in any second stay at or above 90 % of the 50 Hz rate;
- ``jsbsim_steps_per_s``: JSBSim's c172p in the same run, one core (the `bench` extra).

Each block says how many cores it used. Ratios between figures of one run are what carries
over between machines; the absolute numbers are this machine's.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

FLEET_SIZES = (1, 10, 100, 1000, 10_000)
SITL_PROBE = ("v5_straight_east", "v9_straight_east")
HOLD_SHARE = 0.9  # of the 50 Hz setpoint rate, in every second


def _threads() -> int:
    import numba

    return int(numba.get_num_threads())


def fleet(measured: dict[str, int], quick: bool) -> dict[str, Any]:
    """The fleet block: ``measured`` (the simulator bench's fleet sizes, aircraft-steps/s by
    N) and the sizes of `FLEET_SIZES` it does not cover, measured here the same way."""
    from ..autopilot import PARALLEL_MIN_N
    from ..bench import batch_steps_per_s

    work = 40_000 if quick else 400_000
    rates = {
        str(n): measured.get(str(n)) or round(batch_steps_per_s(n, work, 1 if quick else 3))
        for n in FLEET_SIZES
    }
    cores = {str(n): (_threads() if n >= PARALLEL_MIN_N else 1) for n in FLEET_SIZES}
    return {"aircraft_steps_per_s": rates, "cores": cores, "guidance": False}


def inprocess(scenarios: Path, quick: bool) -> dict[str, Any]:
    import dataclasses

    from .engine import EngineOptions, InProcessRun
    from .scenario import load_scenario

    sc = dataclasses.replace(
        load_scenario(scenarios / "v5_straight_east.toml"), turbulence="light", seed=1
    )
    sim_s = 10.0 if quick else 60.0
    InProcessRun(sc, EngineOptions(duration_s=1.0)).run()  # warm the compiled kernels
    t0 = time.perf_counter()
    InProcessRun(sc, EngineOptions(duration_s=sim_s)).run()
    wall = time.perf_counter() - t0
    steps = len(sc.uavs) * sim_s * 100.0
    return {
        "aircraft_steps_per_s": round(steps / wall),
        "realtime_factor": round(sim_s / wall, 1),
        "aircraft": len(sc.uavs),
        "scenario": sc.name,
        "turbulence": "light",
        "cores": 1,
        "guidance": True,
    }


def companion(quick: bool) -> dict[str, Any]:
    from swarm_companion.bench import run_bench

    out = run_bench(samples=150 if quick else 1500, neighbours=4)
    return {**out, "cores": 1}


def sitl(scenarios: Path, quick: bool) -> dict[str, Any]:
    """Fly the probe's swarms at speed-up 1 until one does not hold real time."""
    from .scenario import load_scenario
    from .sitl import SitlOptions, SitlRun

    duration = 10.0 if quick else 30.0
    flown: dict[str, Any] = {}
    largest = 0
    for name in SITL_PROBE:
        sc = load_scenario(scenarios / f"{name}.toml")
        rep = SitlRun(sc, SitlOptions(speedup=1.0, duration_s=duration, progress=False)).run()
        worst = min(
            (v.get("setpoint_rate_min_1s_hz") or 0.0)
            for v in rep["vehicles"]
            if v["id"] != sc.formation.leader_id
        )
        holds = worst >= HOLD_SHARE * 50.0
        flown[str(len(sc.uavs))] = {
            "scenario": name,
            "setpoint_rate_min_1s_hz_worst": worst,
            "holds_real_time": holds,
        }
        if not holds:
            break
        largest = len(sc.uavs)
    return {
        "probe": flown,
        "largest_swarm_holding_real_time": largest,
        "duration_s": duration,
        "cores": os.cpu_count(),
    }


BATCH_RUNS = (1, 10, 100, 400, 2000)


def batch(scenarios: Path, quick: bool) -> dict[str, Any]:
    """The batch block: `batch.BatchRun` of `v5_straight_east` (calm, and light turbulence in
    the shared field) for each of `BATCH_RUNS` runs, aircraft-steps/s by aircraft count."""
    import dataclasses

    from .batch import BatchOptions, BatchRun
    from .scenario import load_scenario

    base = load_scenario(scenarios / "v5_straight_east.toml")
    sizes = BATCH_RUNS[:3] if quick else BATCH_RUNS
    sim_s = 2.0 if quick else 10.0
    out: dict[str, dict[str, int]] = {}
    for turbulence in ("none", "light"):
        flights = [dataclasses.replace(base, turbulence=turbulence, seed=k + 1) for k in range(2)]
        BatchRun(flights, BatchOptions(duration_s=0.1)).run()  # warm the compiled kernels
        rates: dict[str, int] = {}
        for runs in sizes:
            flights = [
                dataclasses.replace(base, turbulence=turbulence, seed=k + 1) for k in range(runs)
            ]
            b = BatchRun(flights, BatchOptions(duration_s=sim_s))
            b.run()
            rates[str(runs * len(base.uavs))] = round(b.aircraft_steps / b.wall_time_s)
        out[turbulence] = rates
    return {
        "aircraft_steps_per_s": out,
        "scenario": base.name,
        "cores": _threads(),
        "guidance": True,
    }


def run(
    scenarios: Path, quick: bool = False, with_sitl: bool = True, with_companion: bool = True
) -> dict[str, Any]:
    from ..bench import run_bench

    sim = run_bench(quick)
    out: dict[str, Any] = {
        "machine": {"cpu_count": os.cpu_count(), "numba_threads": _threads()},
        "single_aircraft": {
            "realtime_factor": sim["single_realtime_factor"],
            "realtime_factor_moderate": sim["single_realtime_factor_moderate"],
            "moderate_over_calm": sim["moderate_over_calm"],
            "cores": 1,
        },
        "fleet": fleet(sim["batch_steps_per_s"], quick),
        "inprocess": inprocess(scenarios, quick),
        "batch": batch(scenarios, quick),
        "jsbsim_steps_per_s": sim.get("jsbsim_steps_per_s"),
    }
    if out["jsbsim_steps_per_s"]:
        out["inprocess_over_jsbsim"] = round(
            out["inprocess"]["aircraft_steps_per_s"] / out["jsbsim_steps_per_s"], 3
        )
    elif "jsbsim_error" in sim:
        out["jsbsim_error"] = sim["jsbsim_error"]
    if with_companion:
        out["companion"] = companion(quick)
    if with_sitl:
        out["sitl"] = sitl(scenarios, quick)
    out["quick"] = quick
    return out


def summary(b: dict[str, Any]) -> str:
    lines = [
        f"single aircraft: {b['single_aircraft']['realtime_factor']:.0f}x real time (1 core)",
        "fleet, physics and autopilot: "
        + ", ".join(
            f"N={n}: {v / 1e6:.2f} M/s ({b['fleet']['cores'][n]} cores)"
            for n, v in b["fleet"]["aircraft_steps_per_s"].items()
        ),
        f"in-process engine with guidance: {b['inprocess']['aircraft_steps_per_s']} "
        f"aircraft-steps/s ({b['inprocess']['realtime_factor']}x real time for "
        f"{b['inprocess']['aircraft']} UAVs, 1 core)",
    ]
    if b.get("batch"):
        for turbulence, rates in b["batch"]["aircraft_steps_per_s"].items():
            lines.append(
                f"batch engine with guidance ({turbulence}): "
                + ", ".join(f"N={n}: {v / 1e6:.3f} M/s" for n, v in rates.items())
                + f" ({b['batch']['cores']} cores)"
            )
    if b.get("jsbsim_steps_per_s"):
        lines.append(f"JSBSim c172p: {b['jsbsim_steps_per_s']} steps/s (1 core)")
    c = b.get("companion")
    if c:
        lat = c["latency_ms"]
        lines.append(
            f"companion (4 neighbours): latency p50/p99 {lat['p50']}/{lat['p99']} ms, "
            f"CPU {c['cpu_percent_at_50hz']} % of one core"
        )
    s = b.get("sitl")
    if s:
        lines.append(
            f"SITL: the largest swarm holding real time here is {s['largest_swarm_holding_real_time']}"
            f" UAVs (probe: {', '.join(s['probe'])})"
        )
    return "\n".join(lines)
