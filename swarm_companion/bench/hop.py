"""The bare Zenoh hops the daemon's latency is measured against.

- `measure_bare_hop`: a put, a subscriber callback on Zenoh's receive thread, a
  `threading.Event` wake-up, two sessions in one process (no process switch);
- `measure_bus_hop`: the same through two `SwarmBus` objects;
- `measure_cross_process_hop`: a put here, a bare Python subscriber in a child process
  (`swarm_companion.bench.echo_subscriber`) answering each sample with one UDP datagram, as
  the daemon answers a state with a setpoint; the child's CPU too.
"""

from __future__ import annotations

import os
import socket
import statistics
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh

from swarm_companion.bus import BusError, SwarmBus, keep_thread_state
from swarm_companion.state import VehicleState
from swarm_companion.zenoh_config import make_config

from .procstat import daemon_cpu_seconds, percentiles_ms


def free_tcp_port() -> int:
    """A loopback TCP port that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def child_env() -> dict[str, str]:
    """A child's environment: ours, MAVLink 2, and this package findable (after PYTHONPATH)."""
    env = dict(os.environ)
    env["MAVLINK20"] = "1"
    root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = os.pathsep.join(p for p in (env.get("PYTHONPATH"), root) if p)
    return env


@dataclass(frozen=True)
class HopLatency:
    """Loopback hop latency percentiles [ms] over ``n`` samples."""

    p50_ms: float
    p99_ms: float
    n: int


def _percentiles(samples_s: list[float]) -> HopLatency:
    qs = statistics.quantiles(samples_s, n=100, method="inclusive")
    return HopLatency(p50_ms=qs[49] * 1e3, p99_ms=qs[98] * 1e3, n=len(samples_s))


def measure_bare_hop(port: int, n: int = 2000) -> HopLatency:
    """A bare Zenoh put → subscriber callback → `threading.Event` wake, two loopback sessions."""
    if n < 2:
        raise ValueError(f"need at least 2 samples, got {n}")
    ev = threading.Event()
    endpoint = f"tcp/127.0.0.1:{port}"
    with (
        zenoh.open(make_config(listen=[endpoint])) as a,
        zenoh.open(make_config(connect=[endpoint])) as b,
    ):
        # delivered on Zenoh's receive thread, as the daemon's states are (indirect=False)
        def on_sample(_s: zenoh.Sample) -> None:
            keep_thread_state()  # as the daemon's callbacks do
            ev.set()

        sub = b.declare_subscriber("bench/hop", zenoh.handlers.Callback(on_sample, indirect=False))
        pub = a.declare_publisher("bench/hop", express=True)
        samples: list[float] = []
        payload = bytes(88)
        # warm up until the route exists; bounded
        deadline = time.monotonic() + 5.0
        while not ev.is_set() and time.monotonic() < deadline:
            pub.put(payload)
            ev.wait(0.01)
        if not ev.is_set():
            raise BusError("bare hop benchmark: no sample arrived within 5 s")
        for _ in range(n):
            ev.clear()
            t0 = time.perf_counter()
            pub.put(payload)
            if not ev.wait(1.0):
                raise BusError("bare hop benchmark: a sample was lost")
            samples.append(time.perf_counter() - t0)
        sub.undeclare()
        pub.undeclare()
    return _percentiles(samples)


def measure_bus_hop(port: int, n: int = 2000) -> HopLatency:
    """`SwarmBus.publish_state` on one bus → `wait_for_update` wakes on another, loopback."""
    if n < 2:
        raise ValueError(f"need at least 2 samples, got {n}")
    endpoint = f"tcp/127.0.0.1:{port}"
    with (
        SwarmBus("bench", 1, make_config(listen=[endpoint])) as a,
        SwarmBus("bench", 2, make_config(connect=[endpoint])) as b,
    ):
        if not a.wait_for_peer(2, timeout_s=5.0):
            raise BusError("bus hop benchmark: the two buses did not see each other in 5 s")
        samples: list[float] = []
        for seq in range(n):
            s = VehicleState(
                uav_id=1,
                seq=seq,
                time_s=seq * 0.02,
                lat_deg=47.0,
                lon_deg=8.0,
                alt_m=500.0,
                vel_ned_mps=(20.0, 0.0, 0.0),
                q_body_to_ned=(1.0, 0.0, 0.0, 0.0),
                omega_body_radps=(0.0, 0.0, 0.0),
                airspeed_mps=20.0,
            )
            b.wait_for_update(0.0)  # clear
            t0 = time.perf_counter()
            a.publish_state(s)
            if not b.wait_for_update(1.0):
                raise BusError("bus hop benchmark: a state was lost")
            samples.append(time.perf_counter() - t0)
    return _percentiles(samples)


def measure_cross_process_hop(
    n: int, python: str = sys.executable, cpu: int | None = None
) -> tuple[dict[str, float], float | None]:
    """A bare Zenoh hop between two processes, as the daemon's: put here, a bare Python
    subscriber in a child process answers each sample with one UDP datagram (as the daemon
    answers a state with SET_ATTITUDE_TARGET); put -> datagram back, p50/p99 ms. Also the
    child's CPU over the measured puts, % of one core (None without /proc): the floor any
    Python process receiving 50 Zenoh samples a second and answering each pays here. ``cpu``:
    the one CPU the child runs on, as ``swarm-companion --cpu`` (None: any)."""
    zport = free_tcp_port()
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", 0))
    udp.settimeout(1.0)
    uport = udp.getsockname()[1]
    cpu_arg = str(-1 if cpu is None else cpu)
    child = subprocess.Popen(
        [python, "-m", "swarm_companion.bench.echo_subscriber", str(zport), str(uport), cpu_arg],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        env=child_env(),
    )
    try:
        with zenoh.open(make_config(listen=[f"tcp/127.0.0.1:{zport}"])) as session:
            pub = session.declare_publisher("bench/xhop", express=True)
            assert child.stdout is not None
            if child.stdout.readline().strip() != b"ready":
                raise RuntimeError("bench: the echo subscriber did not start")
            payload = bytes(88)
            deadline = time.monotonic() + 10.0
            while True:  # until the route exists
                pub.put(payload)
                try:
                    udp.recv(16)
                    break
                except TimeoutError:
                    if time.monotonic() > deadline:
                        raise RuntimeError(
                            "bench: no echo from the subscriber within 10 s"
                        ) from None
            samples = []
            cpu0, w0 = daemon_cpu_seconds(child.pid), time.perf_counter()
            for _ in range(n):
                time.sleep(0.02)  # 50 Hz, as the daemon's states arrive
                t0 = time.perf_counter()
                pub.put(payload)
                udp.recv(16)
                samples.append(time.perf_counter() - t0)
            cpu1, w1 = daemon_cpu_seconds(child.pid), time.perf_counter()
            pub.undeclare()
        pct = None if cpu0 is None or cpu1 is None else round(100.0 * (cpu1 - cpu0) / (w1 - w0), 2)
        return percentiles_ms(samples), pct
    finally:
        udp.close()
        if child.stdin is not None:
            child.stdin.close()
        try:
            child.wait(timeout=10)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()


def bare_hop(n: int, attempts: int = 3) -> dict[str, float]:
    """`measure_bare_hop` on a free port, p50 and p99 in ms; a port race or a lost sample is
    measured again, up to ``attempts`` times (a bad ``n`` is not: ValueError at once)."""
    if n < 2:
        raise ValueError(f"need at least 2 samples, got {n}")
    last: Exception | None = None
    for _ in range(attempts):
        try:
            hop = measure_bare_hop(free_tcp_port(), n)
            return {"p50": round(hop.p50_ms, 4), "p99": round(hop.p99_ms, 4)}
        except (BusError, RuntimeError, OSError) as e:  # a port race or a lost sample
            last = e
    raise RuntimeError(f"bench: bare Zenoh hop measurement failed {attempts} times: {last}")
