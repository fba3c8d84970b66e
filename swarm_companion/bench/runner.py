"""The daemon benchmark: the daemon's latency from a neighbour's Zenoh put to its setpoint, and CPU.

One run sets up, on loopback:

- a fake autopilot in this process (`FakeAutopilot`): a UDP socket that answers like a
  minimal ArduPlane (HEARTBEAT, COMMAND_ACK for stream intervals, arming and mode changes),
  streams ATTITUDE_QUATERNION, GLOBAL_POSITION_INT, LOCAL_POSITION_NED and VFR_HUD at the rates
  the daemon asks for with SET_MESSAGE_INTERVAL (50 Hz until asked), one tick's messages in one
  datagram as ArduPilot's SITL sends them, and time-stamps every SET_ATTITUDE_TARGET the moment
  its datagram is read;
- a real ``swarm-companion`` process, the follower (UAV 2), with a two-UAV formation file in a
  temporary directory, talking MAVLink to the fake autopilot and Zenoh to this process;
- this process as the frontal UAV (UAV 1): a `SwarmBus` that puts a `VehicleState` 50 times a
  second, 30 m ahead and 30 m to the left of the follower's slot geometry.

For each put the bench records t0 just before `SwarmBus.publish_state` and the arrival time of
the next SET_ATTITUDE_TARGET. The daemon steps as soon as its frontal UAV's state arrives and
its deadline fallback only fires after 1.5 periods without one, so at 50 Hz puts each setpoint
is the one the put caused; the result reports the number of puts and of setpoints so that can
be checked. The put period is stretched by one autopilot period over the run, so every phase
between the neighbour's puts and the autopilot's own 50 Hz stream is sampled alike.

In the same run, with the daemon still running, `measure_cross_process_hop` times the bare
Zenoh hop the daemon's path is built on: a put here, a bare Python subscriber in a child
process that answers each sample with one UDP datagram, as the daemon answers with its
SET_ATTITUDE_TARGET (``zenoh_hop_ms``). The bare subscriber takes its samples on Zenoh's
receive thread (``indirect=False``), as the daemon does, so the difference is the daemon's own
work and not a delivery mode; its CPU over those puts is reported too
(``bare_subscriber_cpu_percent``: the floor for any Python process answering 50 Zenoh samples
a second on this machine, measured side by side with the daemon). ``daemon_added_ms`` is
latency minus that hop, percentile by percentile: what the daemon itself adds (bounded at
0.5 ms at p50 and 2 ms at p99). `measure_bare_hop`, two sessions in one process woken by an
Event, is reported too (``zenoh_hop_in_process_ms``): it leaves out the process switch a
real neighbour costs. The daemon's CPU is its utime + stime from ``/proc/<pid>/stat`` over the
measured window, in % of one core (bound: <= 5 %), and split by thread group from
``/proc/<pid>/task/*/stat`` (``cpu_percent_by_thread``: main loop, Zenoh's threads, others).

``cpu_ratio_to_bare_subscriber`` is the daemon's CPU over the bare subscriber's: the host's
load moves both, their ratio much less.

With ``neighbours`` > 1 (``--neighbours``) more UAVs put their states at the same rate, spread
over each period, as the rest of a swarm does: UAVs 3, 4, ... in a line behind the follower,
with the formation file to match. The latency is still the frontal UAV's; the CPU is the
daemon's with every stream coming in (``states_received`` in ``daemon_counters`` counts them,
``loops`` its wake-ups: it wakes for its frontal UAV's states only).

As deployed (``deploy/companion.toml``'s ``cpu``), the daemon runs on one CPU: the last one
this process may use, given with ``--cpu``; the bare subscriber runs on the same one, so the two
are compared on the same terms. ``daemon_cpus`` reports the CPUs the running daemon may use;
``pin=False`` (``--no-pin``) leaves both free to run anywhere.

Every socket, session, child process and the temporary directory is closed on every path.
Times are this process's `time.perf_counter` (CLOCK_MONOTONIC on Linux), in seconds inside
and milliseconds in the result.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import closing, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from swarm_companion import signing
from swarm_companion.bus import BusError, SwarmBus, declare_state_publisher
from swarm_companion.state import encode_state
from swarm_companion.zenoh_config import make_config

from .codec import check_count
from .fake_autopilot import FakeAutopilot
from .geometry import FOLLOWER_ID, FRONTAL_ID, BenchGeometry
from .hop import bare_hop, child_env, free_tcp_port, measure_cross_process_hop
from .procstat import daemon_cpu_seconds, percentiles_ms, thread_cpu_seconds

BOUND_DAEMON_ADDED_P50_MS = 0.5
"""The daemon's latency bound: at most 0.5 ms added at p50 to a bare Zenoh hop."""
BOUND_DAEMON_ADDED_P99_MS = 2.0
"""... and at most 2 ms at p99."""
BOUND_CPU_PERCENT = 5.0
"""The daemon's CPU bound: at most 5 % of one core at 50 Hz."""

MAX_NEIGHBOURS = 8
"""The most neighbours `run_bench` puts states for (a swarm of nine)."""
_STOPPED_PREFIX = "stopped: "


def _open_listening_bus(swarm: str, attempts: int = 5) -> tuple[SwarmBus, int]:
    """The frontal UAV's open bus, listening on a free loopback TCP port (retried if taken).

    The caller owns the open bus and must close it.
    """
    last: Exception | None = None
    for _ in range(attempts):
        port = free_tcp_port()
        bus = SwarmBus(swarm, FRONTAL_ID, make_config(listen=[f"tcp/127.0.0.1:{port}"]))
        try:
            bus.open()  # closes what it opened when it fails
            return bus, port
        except BusError as e:  # the port was taken between probing and listening
            last = e
    raise BusError(f"bench: could not listen on a free loopback port: {last}")


@contextmanager
def _daemon(cmd: list[str], cwd: Path, log_path: Path) -> Iterator[subprocess.Popen[bytes]]:
    """Run the daemon; SIGTERM (then SIGKILL after 10 s) on leaving, whatever happened."""
    with log_path.open("wb") as log_file:
        proc = subprocess.Popen(
            cmd, cwd=cwd, env=child_env(), stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL, stderr=log_file,
        )  # fmt: skip
        try:
            yield proc
        finally:
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout=10.0)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(timeout=10.0)


def _log_tail(log_path: Path, lines: int = 15) -> str:
    try:
        text = log_path.read_text(errors="replace")
    except OSError:
        return "(no log)"
    return "\n".join(text.splitlines()[-lines:]) or "(empty log)"


def _daemon_counters(log_path: Path) -> dict[str, Any] | None:
    """The daemon's final counters from its JSON log's ``stopped: {...}`` line, if any."""
    try:
        lines = log_path.read_text(errors="replace").splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        try:
            msg = json.loads(line).get("msg", "")
            if isinstance(msg, str) and msg.startswith(_STOPPED_PREFIX):
                counters = json.loads(msg[len(_STOPPED_PREFIX) :])
                return counters if isinstance(counters, dict) else None
        except (ValueError, AttributeError):
            continue
    return None


def _check_alive(proc: subprocess.Popen[bytes], log_path: Path, what: str) -> None:
    code = proc.poll()
    if code is not None:
        raise RuntimeError(
            f"bench: swarm-companion exited with code {code} {what}; its log ends:\n"
            f"{_log_tail(log_path)}"
        )


# --------------------------------------------------------------------------- the benchmark


def run_bench(
    samples: int = 1500,
    *,
    warmup: int = 100,
    rate_hz: float = 50.0,
    startup_timeout_s: float = 60.0,
    python: str = sys.executable,
    pin: bool = True,
    neighbours: int = 1,
    guard: bool = False,
    signing_on: bool = False,
) -> dict[str, Any]:
    """Run the latency + CPU benchmark (see the module docstring) and return its JSON object.

    ``neighbours``: how many UAVs put states at ``rate_hz``: the frontal UAV and, beyond one,
    UAVs 3, 4, ... behind the follower (a swarm of ``neighbours + 1``; the latency is the
    frontal UAV's, the CPU the daemon's with all of them). ``guard``: the daemon flies with
    the separation guard on (it checks every neighbour each cycle). ``signing_on``: MAVLink 2
    signing between the daemon and the fake autopilot, one key for both (`compare_signing`
    runs the bench without it and with it, one after the other).

    ``samples`` measured puts after ``warmup`` unmeasured ones, at ``rate_hz`` (the daemon's
    setpoint rate too); ``startup_timeout_s`` wall seconds for the daemon's first setpoint;
    ``python`` the interpreter that runs ``-m swarm_companion.cli``. Raises ValueError for bad
    arguments and RuntimeError when the daemon fails (with the end of its log).
    """
    check_count("bench samples", samples, 2)
    check_count("bench warmup", warmup, 0)
    if not (math.isfinite(rate_hz) and 1.0 <= rate_hz <= 400.0):
        raise ValueError(f"bench rate_hz must be within 1..400, got {rate_hz!r}")
    if not (math.isfinite(startup_timeout_s) and startup_timeout_s > 0.0):
        raise ValueError(f"bench startup_timeout_s must be > 0, got {startup_timeout_s!r}")
    if isinstance(neighbours, bool) or not isinstance(neighbours, int):
        raise ValueError(f"bench neighbours must be an integer within 1..{MAX_NEIGHBOURS}")
    if not 1 <= neighbours <= MAX_NEIGHBOURS:
        raise ValueError(f"bench neighbours must be within 1..{MAX_NEIGHBOURS}, got {neighbours}")

    # as deployed (deploy/companion.toml `cpu`): the daemon on one CPU, the last this may use
    cpu = max(os.sched_getaffinity(0)) if pin else None
    geometry = BenchGeometry()
    swarm = f"bench{os.getpid()}"
    period = 1.0 / rate_hz
    with tempfile.TemporaryDirectory(prefix="swarm-bench-") as tmp:
        tmp_dir = Path(tmp)
        formation = tmp_dir / "formation.toml"
        formation.write_text(geometry.formation_toml(swarm, neighbours, guard))
        log_path = tmp_dir / "daemon.log"
        key_path = tmp_dir / "uav.key"
        key = signing.write_key(key_path) if signing_on else None
        with FakeAutopilot(FOLLOWER_ID, geometry, rate_hz=50.0, signing_key=key) as ap:
            bus, zenoh_port = _open_listening_bus(swarm)
            with closing(bus):
                cmd = [
                    python, "-m", "swarm_companion.cli",
                    "--uav-id", str(FOLLOWER_ID), "--swarm", swarm,
                    "--mavlink", f"udpout:127.0.0.1:{ap.port}",
                    "--zenoh-connect", f"tcp/127.0.0.1:{zenoh_port}",
                    "--formation", str(formation), "--rate-hz", str(rate_hz),
                    "--autostart", "--log-level", "INFO", "--log-format", "json",
                ]  # fmt: skip
                if cpu is not None:
                    cmd += ["--cpu", str(cpu)]
                if signing_on:
                    cmd += ["--signing-key", str(key_path)]
                with _daemon(cmd, tmp_dir, log_path) as proc:
                    seq = _await_first_setpoint(
                        bus, ap, proc, log_path, geometry, period, startup_timeout_s
                    )
                    daemon_cpus = sorted(os.sched_getaffinity(proc.pid))  # as it runs
                    others = [  # declared as the daemons declare theirs
                        (uav_id, declare_state_publisher(bus.session, swarm, uav_id))
                        for uav_id in range(FOLLOWER_ID + 1, FOLLOWER_ID + neighbours)
                    ]
                    try:
                        m = _measure(
                            bus, ap, proc, log_path, geometry, period, warmup, samples, seq, others
                        )
                    finally:
                        for _, pub in others:
                            pub.undeclare()
                    hop_in = bare_hop(max(samples, 2))
                    hop, hop_cpu = measure_cross_process_hop(max(samples, 2), python, cpu)
                    _check_alive(proc, log_path, "during the hop measurement")
                counters = _daemon_counters(log_path)
            refused = None if ap.signing is None else ap.signing.counters.refused
    result = _result(m, hop, counters, rate_hz, warmup)
    result["signing"] = signing_on
    result["autopilot_signing_refused"] = refused  # the daemon's frames the autopilot refused
    result["zenoh_hop_in_process_ms"] = hop_in
    result["bare_subscriber_cpu_percent"] = hop_cpu
    daemon_pct = result["cpu_percent_at_50hz"]
    # side by side in one run: the host's load moves both figures, much less their ratio
    result["cpu_ratio_to_bare_subscriber"] = (
        round(daemon_pct / hop_cpu, 2) if daemon_pct is not None and hop_cpu else None
    )
    result["daemon_cpus"] = daemon_cpus  # the CPUs the daemon may run on (one when pinned)
    result["neighbours"] = neighbours
    result["guard"] = guard
    return result


def compare_signing(**kwargs: Any) -> dict[str, Any]:
    """`run_bench` without signing, then with it, one after the other: both results and the
    signed figures over the unsigned ones (latency percentiles and the daemon's CPU)."""
    unsigned = run_bench(**kwargs, signing_on=False)
    signed = run_bench(**kwargs, signing_on=True)

    def ratio(a: float | None, b: float | None) -> float | None:
        return None if a is None or not b else round(a / b, 3)

    return {
        "unsigned": unsigned,
        "signed": signed,
        "signed_over_unsigned": {
            "latency_p50": ratio(signed["latency_ms"]["p50"], unsigned["latency_ms"]["p50"]),
            "latency_p99": ratio(signed["latency_ms"]["p99"], unsigned["latency_ms"]["p99"]),
            "cpu": ratio(signed["cpu_percent_at_50hz"], unsigned["cpu_percent_at_50hz"]),
        },
    }


def _await_first_setpoint(
    bus: SwarmBus,
    ap: FakeAutopilot,
    proc: subprocess.Popen[bytes],
    log_path: Path,
    geometry: BenchGeometry,
    period: float,
    timeout_s: float,
) -> int:
    """Put frontal states at the bench rate until the daemon answers; the next sequence number."""
    deadline = time.perf_counter() + timeout_s
    seq = 0
    while time.perf_counter() < deadline:
        _check_alive(proc, log_path, "before its first setpoint")
        seq += 1
        t0 = time.perf_counter()
        bus.publish_state(geometry.frontal_state(seq, ap.time_boot_s(t0)))
        if ap.next_setpoint_after(t0, period) is not None:
            return seq + 1
    raise RuntimeError(
        f"bench: no SET_ATTITUDE_TARGET from swarm-companion within {timeout_s:g} s "
        f"(autopilot link {'up' if ap.connected else 'never contacted'}); its log ends:\n"
        f"{_log_tail(log_path)}"
    )


@dataclass
class _Measurement:
    latency_s: list[float]
    puts: int
    lost: int
    setpoints: int
    window_s: float
    cpu_s: float | None
    cpu_by_thread_s: dict[str, float] | None


def _measure(
    bus: SwarmBus,
    ap: FakeAutopilot,
    proc: subprocess.Popen[bytes],
    log_path: Path,
    geometry: BenchGeometry,
    period: float,
    warmup: int,
    samples: int,
    first_seq: int,
    others: Sequence[tuple[int, zenoh.Publisher]] = (),
) -> _Measurement:
    """Paced puts; each one's latency to the next setpoint, the setpoint count and daemon CPU.

    After each of the frontal UAV's puts (and its setpoint), every UAV of ``others`` puts its
    state too, spread evenly over the rest of the period, as a swarm's neighbours put theirs
    at phases of their own.
    """
    total = warmup + samples
    # the put period is stretched so the puts drift by one autopilot period over the run
    step = period + (1.0 / ap.rate_hz) / total
    wait_s = max(0.5, 10.0 * period)
    idle = threading.Event()  # never set: a bounded, interruptible pacing wait
    latency: list[float] = []
    lost = 0
    cpu0: float | None = None
    threads0: dict[str, float] | None = None
    t_window0 = sp0 = 0.0
    t_base = time.perf_counter() + period
    for i in range(total):
        if i == warmup:
            cpu0 = daemon_cpu_seconds(proc.pid)
            threads0 = thread_cpu_seconds(proc.pid)
            t_window0 = time.perf_counter()
            sp0 = ap.setpoints_rx
        t_put = t_base + i * step
        now = time.perf_counter()
        if now < t_put:
            idle.wait(t_put - now)
        elif now > t_put + period:  # fell behind (a long stall): re-base the schedule
            t_base = now - i * step
        ap.drain_setpoints()
        state = geometry.frontal_state(first_seq + i, ap.time_boot_s())
        t0 = time.perf_counter()
        bus.publish_state(state)
        t1 = ap.next_setpoint_after(t0, wait_s)
        if t1 is None:
            _check_alive(proc, log_path, "during the measurement")
            if i >= warmup:
                lost += 1
        elif i >= warmup:
            latency.append(t1 - t0)
        for j, (uav_id, pub) in enumerate(others, start=1):
            t_other = t_put + j * step / (len(others) + 1)
            now = time.perf_counter()
            if now < t_other:
                idle.wait(t_other - now)
            pub.put(encode_state(geometry.neighbour_state(uav_id, first_seq + i, ap.time_boot_s())))
    t_window1 = time.perf_counter()
    cpu1 = daemon_cpu_seconds(proc.pid)
    threads1 = thread_cpu_seconds(proc.pid)
    cpu_s = None if cpu0 is None or cpu1 is None else cpu1 - cpu0
    by_thread = None
    if threads0 is not None and threads1 is not None:
        by_thread = {k: threads1[k] - threads0[k] for k in threads1}
    return _Measurement(
        latency_s=latency,
        puts=samples,
        lost=lost,
        setpoints=int(ap.setpoints_rx - sp0),
        window_s=t_window1 - t_window0,
        cpu_s=cpu_s,
        cpu_by_thread_s=by_thread,
    )


def _result(
    m: _Measurement,
    hop: dict[str, float],
    counters: dict[str, Any] | None,
    rate_hz: float,
    warmup: int,
) -> dict[str, Any]:
    if len(m.latency_s) < 2:
        raise RuntimeError(
            f"bench: only {len(m.latency_s)} of {m.puts} puts got a setpoint ({m.lost} lost)"
        )
    lat = percentiles_ms(m.latency_s)
    added = {k: round(lat[k] - hop[k], 4) for k in ("p50", "p99")}
    cpu = None if m.cpu_s is None else round(100.0 * m.cpu_s / m.window_s, 2)
    within = added["p50"] <= BOUND_DAEMON_ADDED_P50_MS and added["p99"] <= BOUND_DAEMON_ADDED_P99_MS
    if cpu is not None:
        within = within and cpu <= BOUND_CPU_PERCENT
    return {
        "latency_ms": lat,
        "zenoh_hop_ms": hop,
        "daemon_added_ms": added,
        "cpu_percent_at_50hz": cpu,
        "cpu_percent_by_thread": None
        if m.cpu_by_thread_s is None
        else {k: round(100.0 * v / m.window_s, 2) for k, v in m.cpu_by_thread_s.items()},
        "setpoint_rate_hz": round(m.setpoints / m.window_s, 2),
        "rate_hz": rate_hz,
        "samples": {
            "puts": m.puts,
            "latency": len(m.latency_s),
            "lost": m.lost,
            "setpoints": m.setpoints,
            "warmup": warmup,
            "window_s": round(m.window_s, 3),
        },
        "bounds": {
            "daemon_added_p50_ms": BOUND_DAEMON_ADDED_P50_MS,
            "daemon_added_p99_ms": BOUND_DAEMON_ADDED_P99_MS,
            "cpu_percent": BOUND_CPU_PERCENT,
        },
        "within_bounds": within,
        "daemon_counters": counters,
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "cpu_count": os.cpu_count(),
    }
