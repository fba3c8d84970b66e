"""`swarm-companion bench`: the daemon's latency and CPU, and the state codec's cost.

- `run_bench` (`swarm_companion.bench.runner`): a real daemon between a fake autopilot
  (`swarm_companion.bench.fake_autopilot`) and a neighbour putting states on Zenoh; its
  latency from put to setpoint, the bare Zenoh hop beside it (`swarm_companion.bench.hop`),
  and its CPU from ``/proc`` (`swarm_companion.bench.procstat`);
- `run_codec_bench` (`swarm_companion.bench.codec`): the state codec, warm and cold.

Speed is measured here, never in tests: the figures move with the host, their ratios less.
"""

from __future__ import annotations

from .codec import run_codec_bench
from .fake_autopilot import FakeAutopilot
from .geometry import FOLLOWER_ID, FRONTAL_ID, HOME, BenchGeometry
from .procstat import daemon_cpu_seconds, percentiles_ms, thread_cpu_seconds
from .runner import (
    BOUND_CPU_PERCENT,
    BOUND_DAEMON_ADDED_P50_MS,
    BOUND_DAEMON_ADDED_P99_MS,
    MAX_NEIGHBOURS,
    compare_signing,
    run_bench,
)

__all__ = [
    "BOUND_CPU_PERCENT",
    "BOUND_DAEMON_ADDED_P50_MS",
    "BOUND_DAEMON_ADDED_P99_MS",
    "FOLLOWER_ID",
    "FRONTAL_ID",
    "HOME",
    "MAX_NEIGHBOURS",
    "BenchGeometry",
    "FakeAutopilot",
    "compare_signing",
    "daemon_cpu_seconds",
    "percentiles_ms",
    "run_bench",
    "run_codec_bench",
    "thread_cpu_seconds",
]
