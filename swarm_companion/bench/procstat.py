"""CPU seconds of a process and its threads from ``/proc``, and latency percentiles."""

from __future__ import annotations

import os
import statistics
from pathlib import Path


def percentiles_ms(samples_s: list[float]) -> dict[str, float]:
    """p50 and p99 in milliseconds (inclusive method, as `swarm_companion.bus`)."""
    if len(samples_s) < 2:
        raise ValueError(f"need at least 2 samples for percentiles, got {len(samples_s)}")
    qs = statistics.quantiles(samples_s, n=100, method="inclusive")
    return {"p50": round(qs[49] * 1e3, 4), "p99": round(qs[98] * 1e3, 4)}


def _stat_cpu_seconds(stat_path: Path) -> tuple[str, float] | None:
    """(command name, utime + stime in seconds) from a ``/proc`` stat file; None if unreadable."""
    try:
        text = stat_path.read_text()
    except OSError:
        return None
    # "pid (comm) state ...": after the parenthesised name, utime and stime are fields 14, 15
    comm = text[text.index("(") + 1 : text.rindex(")")]
    fields = text[text.rindex(")") + 2 :].split()
    return comm, (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def daemon_cpu_seconds(pid: int) -> float | None:
    """utime + stime of process ``pid`` in seconds from ``/proc/<pid>/stat``; None without /proc."""
    got = _stat_cpu_seconds(Path(f"/proc/{pid}/stat"))
    return None if got is None else got[1]


_ZENOH_THREADS = ("app-", "acc-", "tx-", "rx-", "net-")  # Zenoh's runtime thread names


def thread_cpu_seconds(pid: int) -> dict[str, float] | None:
    """CPU seconds of process ``pid`` by thread group: ``main`` (the Python main thread),
    ``zenoh`` (Zenoh's runtime threads, which also run the subscriber callbacks) and ``other``
    (the MAVLink reader and the mode worker). None without /proc."""
    try:
        tids = sorted(os.listdir(f"/proc/{pid}/task"))
    except OSError:
        return None
    out = {"main": 0.0, "zenoh": 0.0, "other": 0.0}
    for tid in tids:
        got = _stat_cpu_seconds(Path(f"/proc/{pid}/task/{tid}/stat"))
        if got is None:
            continue  # the thread ended meanwhile
        comm, cpu_s = got
        group = (
            "main" if tid == str(pid) else "zenoh" if comm.startswith(_ZENOH_THREADS) else "other"
        )
        out[group] += cpu_s
    return out
