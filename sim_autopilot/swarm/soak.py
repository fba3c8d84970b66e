"""`swarm-sim soak`: a long SITL flight, each process's memory and CPU sampled as it flies.

A soak flies a scenario in SITL (`sitl.SitlRun`, real processes) for hours of simulated time
at a high speed-up, and samples every autopilot's and companion's resident memory (VmRSS of
``/proc/PID/status``) and CPU time (utime + stime of ``/proc/PID/stat``) every ``sample_s``
simulated seconds, on a thread of its own. After the flight it gives, per process, the memory
at the end of the warm-up and at the end (and so the growth in between), the largest, the
mean and largest CPU share; per follower, the setpoint rate its autopilot received in each
sample window (from the autopilot's own setpoint log); per autopilot, the last
``time_boot_ms`` it stamped (MAVLink's 32-bit millisecond clock wraps after 49.7 days); and
the companions' drop counters at the end, in which a sequence number that wrapped and was
taken for an old one would show.

CPU time is read by the companion bench's `swarm_companion.bench.procstat.daemon_cpu_seconds`.
The pure parts (`read_rss_mb`, `summarise`, `window_rates`) are tested on hand-made files and
series.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from swarm_companion.bench.procstat import daemon_cpu_seconds

from .sitl import SitlRun


def read_rss_mb(status_text: str) -> float | None:
    """Resident memory from the text of ``/proc/PID/status`` (the ``VmRSS:  N kB`` line, kB
    of 1024 bytes), MiB; None without one."""
    for line in status_text.splitlines():
        if line.startswith("VmRSS:"):
            parts = line.split()
            if len(parts) >= 2 and parts[1].isdigit():
                return int(parts[1]) / 1024.0
    return None


@dataclass
class Series:
    """One process's samples: simulated time (s), wall time (s), RSS (MiB), CPU time (s)."""

    sim_s: list[float] = field(default_factory=list)
    wall_s: list[float] = field(default_factory=list)
    rss_mb: list[float] = field(default_factory=list)
    cpu_s: list[float] = field(default_factory=list)


def summarise(s: Series, warmup_s: float) -> dict[str, Any]:
    """A process's figures: ``rss_warm_mb`` (the first sample at or after ``warmup_s``
    simulated s), ``rss_end_mb`` (the last), ``growth_mb`` (end − warm), ``rss_max_mb``;
    ``cpu_mean_pct`` (CPU time over wall time from the warm-up sample to the last, as a share
    of one core) and ``cpu_max_pct`` (the largest over one sample interval after warm-up).
    None for figures the samples cannot give."""
    sim = np.asarray(s.sim_s)
    k = int(np.searchsorted(sim, warmup_s)) if sim.size else 0
    out: dict[str, Any] = {
        "samples": len(s.sim_s),
        "rss_warm_mb": None,
        "rss_end_mb": None,
        "growth_mb": None,
        "rss_max_mb": max(s.rss_mb) if s.rss_mb else None,
        "cpu_mean_pct": None,
        "cpu_max_pct": None,
    }
    if k >= len(s.sim_s):
        return out
    out["rss_warm_mb"] = s.rss_mb[k]
    out["rss_end_mb"] = s.rss_mb[-1]
    out["growth_mb"] = s.rss_mb[-1] - s.rss_mb[k]
    wall = np.asarray(s.wall_s[k:])
    cpu = np.asarray(s.cpu_s[k:])
    if wall.size >= 2 and wall[-1] > wall[0]:
        out["cpu_mean_pct"] = 100.0 * (cpu[-1] - cpu[0]) / (wall[-1] - wall[0])
        dw = np.diff(wall)
        ok = dw > 0
        if ok.any():
            out["cpu_max_pct"] = float(100.0 * (np.diff(cpu)[ok] / dw[ok]).max())
    return out


def window_rates(arrivals_s: np.ndarray, start_s: float, end_s: float, window_s: float) -> list:
    """Setpoints received per second in each whole window of ``window_s`` from ``start_s`` to
    ``end_s`` (the arrivals counted in [a, a + w)), Hz."""
    if not (window_s > 0 and end_s > start_s):
        return []
    n = math.floor((end_s - start_s) / window_s + 1e-9)
    edges = start_s + window_s * np.arange(n + 1)
    counts, _ = np.histogram(arrivals_s, bins=edges)
    return (counts / window_s).tolist()


class Sampler(threading.Thread):
    """Samples every process of a `SitlRun` each ``sample_s`` simulated seconds (the furthest
    autopilot's boot clock) until `stop`."""

    def __init__(self, run: SitlRun, sample_s: float, poll_wall_s: float = 0.2) -> None:
        super().__init__(name="soak-sampler", daemon=True)
        self.run_ = run
        self.sample_s = sample_s
        self.poll_wall_s = poll_wall_s
        self.series: dict[str, Series] = {}
        self._halt = threading.Event()
        self.errors = 0

    def stop(self) -> None:
        self._halt.set()
        self.join(timeout=5.0)

    def _sim_now(self) -> float:
        boots = [r.last_boot_s for r in list(self.run_._recorders.values())]
        boots = [b for b in boots if math.isfinite(b)]
        return max(boots) if boots else -math.inf

    def run(self) -> None:
        last = -math.inf
        while not self._halt.wait(self.poll_wall_s):
            now = self._sim_now()
            if not math.isfinite(now) or now - last < self.sample_s:
                continue
            last = now
            wall = time.monotonic()
            for proc in list(self.run_._procs):
                if proc.popen.poll() is not None:
                    continue
                pid = proc.popen.pid
                try:
                    rss = read_rss_mb(Path(f"/proc/{pid}/status").read_text())
                except OSError:  # it ended since the poll above
                    self.errors += 1
                    continue
                cpu = daemon_cpu_seconds(pid)
                if rss is None or cpu is None:
                    self.errors += 1
                    continue
                s = self.series.setdefault(proc.name, Series())
                s.sim_s.append(now)
                s.wall_s.append(wall)
                s.rss_mb.append(rss)
                s.cpu_s.append(cpu)


def soak(run: SitlRun, sample_s: float, warmup_s: float) -> dict[str, Any]:
    """Fly ``run`` with a `Sampler` beside it; the soak's figures (module docstring), the run
    report under ``report``."""
    sampler = Sampler(run, sample_s)
    sampler.start()
    try:
        report = run.run()
    finally:
        sampler.stop()
    # the processes' clocks: simulated s since their autopilot booted; the warm-up and the
    # windows count from the first sample
    t0 = min((s.sim_s[0] for s in sampler.series.values() if s.sim_s), default=0.0)
    procs = {}
    for name, s in sorted(sampler.series.items()):
        rel = Series([t - t0 for t in s.sim_s], s.wall_s, s.rss_mb, s.cpu_s)
        procs[name] = {"summary": summarise(rel, warmup_s), "samples": _rows(rel)}
    rates = {}
    for uid, arr in run.arrivals.items():
        if arr.size:
            r = window_rates(arr, 0.0, float(report["sim_time_s"]), sample_s)
            after = r[int(warmup_s // sample_s) :] or r
            rates[str(uid)] = {
                "min_hz": min(after) if after else None,
                "mean_hz": float(np.mean(after)) if after else None,
                "max_hz": max(after) if after else None,
                "per_window_hz": r,
            }
    boot_ms = {
        str(uid): round(rec.last_boot_s * 1000.0)
        for uid, rec in run._recorders.items()
        if math.isfinite(rec.last_boot_s)
    }
    drops = {
        str(uid): {k: c[k] for k in ("states_received", "bus_drops", "seq_resyncs") if k in c}
        for uid, c in run.daemon_counters.items()
    }
    return {
        "scenario": run.sc.name,
        "sim_time_s": report["sim_time_s"],
        "wall_time_s": report["wall_time_s"],
        "speedup": run.speedup,
        "sample_s": sample_s,
        "warmup_s": warmup_s,
        "processes": procs,
        "setpoint_rate": rates,
        "time_boot_ms_end": boot_ms,
        "time_boot_ms_wraps_after_days": 2**32 / 1000.0 / 86400.0,
        "companion_counters": drops,
        "sampler_errors": sampler.errors,
        "report": report,
    }


def _rows(s: Series) -> list[list[float]]:
    """[simulated s, RSS MiB, CPU % of one core over the interval before] per sample."""
    out = []
    for k in range(len(s.sim_s)):
        pct = math.nan
        if k and s.wall_s[k] > s.wall_s[k - 1]:
            pct = 100.0 * (s.cpu_s[k] - s.cpu_s[k - 1]) / (s.wall_s[k] - s.wall_s[k - 1])
        out.append([round(s.sim_s[k], 1), round(s.rss_mb[k], 2), round(pct, 2)])
    return out


def table(result: dict[str, Any]) -> str:
    """The soak's figures as the command prints them."""
    lines = [
        f"soak of {result['scenario']}: {result['sim_time_s'] / 3600.0:.2f} simulated h in "
        f"{result['wall_time_s'] / 60.0:.1f} min (x{result['speedup']:g}); samples every "
        f"{result['sample_s']:g} s, warm-up {result['warmup_s']:g} s",
        f"{'process':<14}{'samples':>8}{'RSS warm MiB':>14}{'end MiB':>9}{'growth MiB':>12}"
        f"{'max MiB':>9}{'CPU mean %':>12}{'CPU max %':>11}",
    ]
    for name, p in result["processes"].items():
        s = p["summary"]
        lines.append(
            f"{name:<14}{s['samples']:>8}{_f(s['rss_warm_mb']):>14}{_f(s['rss_end_mb']):>9}"
            f"{_f(s['growth_mb']):>12}{_f(s['rss_max_mb']):>9}{_f(s['cpu_mean_pct']):>12}"
            f"{_f(s['cpu_max_pct']):>11}"
        )
    for uid, r in result["setpoint_rate"].items():
        lines.append(
            f"UAV {uid} setpoints at its autopilot, per {result['sample_s']:g} s window after "
            f"warm-up: min {_f(r['min_hz'])} Hz, mean {_f(r['mean_hz'])} Hz, max {_f(r['max_hz'])} Hz"
        )
    boots = ", ".join(f"UAV {u} {ms} ms" for u, ms in result["time_boot_ms_end"].items())
    lines.append(
        f"time_boot_ms at the end: {boots} (the 32-bit field wraps after "
        f"{result['time_boot_ms_wraps_after_days']:.1f} days)"
    )
    return "\n".join(lines)


def _f(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f}"


def plot(result: dict[str, Any], out_dir: Path) -> Path:
    """Memory and CPU over simulated time, one line per process: ``soak.png`` in ``out_dir``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_m, ax_c) = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    for name, p in result["processes"].items():
        rows = np.asarray(p["samples"], dtype=float).reshape(-1, 3)
        if not rows.size:
            continue
        h = rows[:, 0] / 3600.0
        ax_m.plot(h, rows[:, 1], label=name)
        ax_c.plot(h, rows[:, 2], label=name)
    ax_m.set_ylabel("resident memory, MiB")
    ax_c.set_ylabel("CPU, % of one core")
    ax_c.set_xlabel("simulated time, h")
    ax_m.axvline(result["warmup_s"] / 3600.0, color="grey", lw=0.8, ls="--")
    ax_m.legend(fontsize=8, ncol=2)
    ax_m.set_title(f"soak of {result['scenario']} at x{result['speedup']:g}")
    fig.tight_layout()
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "soak.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
