"""`sim-autopilot bench`: simulator speed, measured side by side with JSBSim in one run.

Figures: the single-aircraft real-time factor (SimVehicle: mode logic, autopilot, actuators,
RK4 at 100 Hz, no I/O), the same in moderate turbulence from the shared field and from
independent Dryden streams (and each as a share of the calm-air figure, measured in the same
run), aircraft-steps per second for fleets of N = 1, 10, 100, 1000 (the array kernels the
Monte Carlo engine uses), and JSBSim's c172p steps per second as the reference. Compilation is warmed up before timing; each figure is the best of a few repeats,
since this 2-core machine is shared and noisy.
"""

from __future__ import annotations

import time
from typing import Any

from .fleet import Fleet
from .vehicle import SimVehicle, VehicleConfig

FLEET_SIZES = (1, 10, 100, 1000)


def _best_rate(fn: Any, work_units: float, repeats: int) -> float:
    best = 0.0
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        dt = time.perf_counter() - t0
        best = max(best, work_units / dt)
    return best


def single_realtime_factor(
    sim_seconds: float = 60.0, repeats: int = 3, config: VehicleConfig | None = None
) -> float:
    v = SimVehicle(config or VehicleConfig())
    v.step(10)  # compile / warm caches
    steps = round(sim_seconds / v.dt_s)
    return _best_rate(lambda: v.step(steps), sim_seconds, repeats)


def batch_steps_per_s(n: int, aircraft_steps: int = 400_000, repeats: int = 3) -> float:
    f = Fleet.spread(n)
    f.step(2)
    steps = max(20, aircraft_steps // n)
    return _best_rate(lambda: f.step(steps), float(n * steps), repeats)


def run_bench(quick: bool = False) -> dict[str, Any]:
    """The `bench --json` object; `quick` shortens every measurement (for smoke runs)."""
    scale = 0.1 if quick else 1.0
    repeats = 1 if quick else 3
    calm = single_realtime_factor(60.0 * scale, repeats)
    gusty = {
        gusts: single_realtime_factor(
            60.0 * scale, repeats, VehicleConfig(turbulence="moderate", gusts=gusts, seed=1)
        )
        for gusts in ("field", "streams")
    }
    out: dict[str, Any] = {
        "single_realtime_factor": round(calm, 1),
        "single_realtime_factor_moderate": {g: round(x, 1) for g, x in gusty.items()},
        "moderate_over_calm": {g: round(x / calm, 2) for g, x in gusty.items()},
        "batch_steps_per_s": {
            str(n): round(batch_steps_per_s(n, int(400_000 * scale), repeats)) for n in FLEET_SIZES
        },
    }
    try:
        from .jsbsim_ref import jsbsim_steps_per_s

        js = max(jsbsim_steps_per_s(int(20_000 * scale)) for _ in range(repeats))
        out["jsbsim_steps_per_s"] = round(js)
        out["batch_1000_over_jsbsim"] = round(out["batch_steps_per_s"]["1000"] / js, 2)
        out["single_over_jsbsim"] = round(out["single_realtime_factor"] * 100.0 / js, 2)
    except ImportError as e:  # jsbsim is in the `bench` extra
        out["jsbsim_steps_per_s"] = None
        out["jsbsim_error"] = f"jsbsim not installed ({e}); pip install '.[bench]'"
    out["dt_s"] = 0.01
    return out
