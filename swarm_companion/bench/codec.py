"""`swarm-companion bench --codec`: the state codec's cost per call, warm and cold."""

from __future__ import annotations

import math
import statistics
import threading
import time
from collections.abc import Callable
from typing import Any

from swarm_companion.state import VehicleState, decode_state, encode_state, encode_state_values

from .geometry import BenchGeometry


def check_count(what: str, value: object, minimum: int) -> None:
    """ValueError naming ``what`` unless ``value`` is an integer (not a bool) >= ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{what} must be an integer >= {minimum}, got {value!r}")


def run_codec_bench(calls: int = 20000, rounds: int = 200, gap_s: float = 0.02) -> dict[str, Any]:
    """The state codec's per-call cost, warm and cold, in this process (``bench --codec``).

    Three paths on the bench's frontal state: ``decode_state`` (every neighbour state), and the
    own state's encoding from the link's values both ways, ``encode_state(VehicleState(...))``
    (build, then encode) and ``encode_state_values`` (what the daemon does), side by side.
    ``warm_us``: the mean over ``calls`` calls in a row. ``cold_us``: the median over
    ``rounds`` single calls, each after ``gap_s`` of sleep, as the daemon calls them 50 times
    a second, when other work has had the caches meanwhile; the three paths take turns.
    ``own_state_ratio``: the values path over the build-then-encode path, warm and cold.
    """
    check_count("codec bench calls", calls, 1)
    check_count("codec bench rounds", rounds, 1)
    if not (math.isfinite(gap_s) and 0.0 <= gap_s <= 1.0):
        raise ValueError(f"codec bench gap_s must be within 0..1 s, got {gap_s!r}")
    s = BenchGeometry().frontal_state(7, 12.5)
    payload = encode_state(s)
    values = (s.uav_id, s.seq, s.time_s, s.lat_deg, s.lon_deg, s.alt_m, s.vel_ned_mps)
    more = (s.q_body_to_ned, s.omega_body_radps, s.airspeed_mps, s.armed, s.mode, s.role)
    paths: dict[str, Callable[[], object]] = {
        "decode_state": lambda: decode_state(payload),
        "encode_state(VehicleState(...))": lambda: encode_state(VehicleState(*values, *more)),
        "encode_state_values": lambda: encode_state_values(*values, *more),
    }
    clock = time.perf_counter
    idle = threading.Event()  # never set: an interruptible sleep
    warm: dict[str, float] = {}
    for name, fn in paths.items():
        fn()
        t0 = clock()
        for _ in range(calls):
            fn()
        warm[name] = (clock() - t0) / calls * 1e6
    singles: dict[str, list[float]] = {name: [] for name in paths}
    for _ in range(rounds):  # the paths take turns, so the host's drift meets them alike
        for name, fn in paths.items():
            idle.wait(gap_s)
            t0 = clock()
            fn()
            singles[name].append(clock() - t0)
    cold = {name: statistics.median(v) * 1e6 for name, v in singles.items()}
    old, new = "encode_state(VehicleState(...))", "encode_state_values"
    return {
        "warm_us": {k: round(v, 3) for k, v in warm.items()},
        "cold_us": {k: round(v, 2) for k, v in cold.items()},
        "own_state_ratio": {
            "warm": round(warm[new] / warm[old], 3),
            "cold": round(cold[new] / cold[old], 3),
        },
        "calls": calls,
        "rounds": rounds,
        "gap_s": gap_s,
    }
