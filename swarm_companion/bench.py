"""`swarm-companion bench`: the daemon's latency from a neighbour's Zenoh put to its setpoint, and CPU.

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
latency minus that hop, percentile by percentile: what the daemon itself adds (issue 3 bounds
it: <= 0.5 ms at p50 and <= 2 ms at p99). `swarm_companion.bus.measure_bare_hop`, two sessions in one process woken by
an Event, is reported too (``zenoh_hop_in_process_ms``): it leaves out the process switch a
real neighbour costs. The daemon's CPU is its utime + stime from ``/proc/<pid>/stat`` over the
measured window, in % of one core (bound: <= 5 %), and split by thread group from
``/proc/<pid>/task/*/stat`` (``cpu_percent_by_thread``: main loop, Zenoh's threads, others).

``cpu_ratio_to_bare_subscriber`` is the daemon's CPU over the bare subscriber's: the host's
load moves both (on this project's VM the same code measured 3.6 to 7.4 %, the bare subscriber
0.8 to 1.5 %), their ratio much less.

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
import queue
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import closing, contextmanager
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import zenoh

from sim_autopilot.geo import LocalGeo
from sim_autopilot.mav import datagrams

from .bus import BusError, SwarmBus, declare_state_publisher, make_config, measure_bare_hop
from .formation import Formation, Slot
from .frames import GeoOrigin
from .mav import mavlink
from .state import Role, VehicleState, decode_state, encode_state, encode_state_values

__all__ = [
    "BOUND_CPU_PERCENT",
    "BOUND_DAEMON_ADDED_P50_MS",
    "BOUND_DAEMON_ADDED_P99_MS",
    "BenchGeometry",
    "FakeAutopilot",
    "daemon_cpu_seconds",
    "percentiles_ms",
    "run_bench",
]

BOUND_DAEMON_ADDED_P50_MS = 0.5
"""Issue 3: the daemon adds at most 0.5 ms at p50 to a bare Zenoh hop."""
BOUND_DAEMON_ADDED_P99_MS = 2.0
"""Issue 3: ... and at most 2 ms at p99."""
BOUND_CPU_PERCENT = 5.0
"""Issue 3: one daemon uses at most 5 % of one core at 50 Hz."""

FOLLOWER_ID = 2
FRONTAL_ID = 1
HOME = GeoOrigin(-35.363262, 149.165237, 0.0)  # ArduPilot's SITL home (CMAC), as sim-autopilot
# the harness converts with the simulator's plain-float WGS-84 code, not pymap3d's arrays: its
# own work shares the two cores and the caches with the daemon it measures, so keep it small
_HOME_GEO = LocalGeo(HOME.lat_deg, HOME.lon_deg, HOME.alt_m)
MODE_GUIDED = 15  # ArduPlane custom modes (mode.h)
MODE_AUTO = 10
MAX_NEIGHBOURS = 8
"""The most neighbours `run_bench` puts states for (a swarm of nine)."""
_STOPPED_PREFIX = "stopped: "


# --------------------------------------------------------------------------- geometry


@dataclass(frozen=True)
class BenchGeometry:
    """Straight and level flight east at ``speed_mps``, the follower ``behind_m`` behind its slot.

    NED at `HOME`, metres; time ``t_s`` on the fake autopilot's clock. The frontal UAV flies
    at north ``slot_side_m``; with the slot offset ``(-slot_back_m, slot_side_m, 0)`` (behind
    and right, heading east: right is south) the slot is on north 0, where the follower flies.
    """

    speed_mps: float = 20.0
    alt_m: float = 100.0
    slot_back_m: float = 30.0
    slot_side_m: float = 30.0
    behind_m: float = 5.0

    def formation_toml(self, swarm: str, neighbours: int = 1) -> str:
        """The formation file of this geometry: the frontal UAV, the follower and, for
        ``neighbours`` > 1, UAVs 3, 4, ... in a line behind it, each in the same slot behind
        and right of the one before (a swarm of ``neighbours + 1``)."""
        ids = tuple(range(FRONTAL_ID, FOLLOWER_ID + neighbours))
        offset = (-self.slot_back_m, self.slot_side_m, 0.0)
        slots = {u: Slot(u, frontal, offset) for u, frontal in zip(ids[1:], ids, strict=False)}
        return Formation(swarm, ids, slots).to_toml()

    def follower_ned_m(self, t_s: float) -> tuple[float, float, float]:
        return (0.0, self.speed_mps * t_s - self.behind_m, -self.alt_m)

    def frontal_ned_m(self, t_s: float) -> tuple[float, float, float]:
        return (self.slot_side_m, self.speed_mps * t_s + self.slot_back_m, -self.alt_m)

    @property
    def vel_ned_mps(self) -> tuple[float, float, float]:
        return (0.0, self.speed_mps, 0.0)

    @property
    def q_body_to_ned(self) -> tuple[float, float, float, float]:
        """Heading east (yaw 90°), wings level: ``[w, x, y, z]``."""
        half = math.pi / 4.0
        return (math.cos(half), 0.0, 0.0, math.sin(half))

    def neighbour_ned_m(self, uav_id: int, t_s: float) -> tuple[float, float, float]:
        """Where UAV ``uav_id`` flies: in its slot, ``uav_id - 1`` rows behind the frontal UAV
        (1 is the frontal UAV itself; 2's slot is where the follower should be)."""
        n, e, d = self.frontal_ned_m(t_s)
        rows = uav_id - FRONTAL_ID
        return (n - rows * self.slot_side_m, e - rows * self.slot_back_m, d)

    def frontal_state(self, seq: int, t_s: float) -> VehicleState:
        """The frontal UAV's state at ``t_s`` as it travels on Zenoh."""
        return self.neighbour_state(FRONTAL_ID, seq, t_s)

    def neighbour_state(self, uav_id: int, seq: int, t_s: float) -> VehicleState:
        """UAV ``uav_id``'s state at ``t_s``, at `neighbour_ned_m`: the frontal UAV's for 1."""
        lat, lon, alt = _HOME_GEO.ned_to_geodetic(*self.neighbour_ned_m(uav_id, t_s))
        return VehicleState(
            uav_id=uav_id,
            seq=seq % (1 << 32),
            time_s=t_s,
            lat_deg=float(lat),
            lon_deg=float(lon),
            alt_m=float(alt),
            vel_ned_mps=self.vel_ned_mps,
            q_body_to_ned=self.q_body_to_ned,
            omega_body_radps=(0.0, 0.0, 0.0),
            airspeed_mps=self.speed_mps,
            armed=True,
            mode=MODE_AUTO if uav_id == FRONTAL_ID else MODE_GUIDED,
            role=Role.LEADER if uav_id == FRONTAL_ID else Role.FOLLOWER,
        )


# --------------------------------------------------------------------------- fake autopilot


class FakeAutopilot:
    """A minimal ArduPlane on a loopback UDP socket, for the daemon's ``udpout:`` link.

    Binds 127.0.0.1 on a port the OS picks (`port`), learns the daemon's address from its
    first datagram, then streams the four state messages at ``rate_hz`` and a HEARTBEAT every
    ``heartbeat_period_s`` (and at once after a mode change). COMMAND_LONG gets COMMAND_ACK
    ACCEPTED; MAV_CMD_DO_SET_MODE sets the custom mode, MAV_CMD_COMPONENT_ARM_DISARM the armed
    flag. Each SET_ATTITUDE_TARGET's arrival time (``clock``, s) goes to a queue read with
    `next_setpoint_after`. Bad datagrams are counted, never raised. A context manager; `close`
    stops both threads and closes the socket.
    """

    def __init__(
        self,
        system_id: int,
        geometry: BenchGeometry,
        rate_hz: float = 50.0,
        heartbeat_period_s: float = 1.0,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        if not 0.0 < rate_hz <= 400.0:
            raise ValueError(f"FakeAutopilot rate_hz must be in (0, 400], got {rate_hz}")
        self.system_id = system_id
        self.geometry = geometry
        self.rate_hz = rate_hz
        self.heartbeat_period_s = heartbeat_period_s
        self.stream_hz: dict[int, float] = {}  # SET_MESSAGE_INTERVAL requests, Hz (0 = off)
        self._tick = 0
        self._clock = clock
        self._boot_s = clock()
        self._sock: socket.socket | None = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind(("127.0.0.1", 0))
            self._sock.settimeout(0.05)
        except BaseException:
            self._sock.close()
            raise
        self.port: int = int(self._sock.getsockname()[1])
        self._peer: tuple[str, int] | None = None
        self._peer_event = threading.Event()
        self._stop = threading.Event()
        self._tx_lock = threading.Lock()
        self._tx_mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=1)
        self._rx_mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=1)
        self._rx_mav.robust_parsing = True
        self._setpoints: queue.SimpleQueue[float] = queue.SimpleQueue()
        self._lock = threading.Lock()
        self.custom_mode = 0  # MANUAL until the companion asks for GUIDED
        self.armed = False
        self._mode_changed = threading.Event()
        self.setpoints_rx = 0
        self.commands_rx = 0
        self.bad_datagrams = 0
        self._threads = [
            threading.Thread(target=self._rx_loop, name="fake-ap-rx", daemon=True),
            threading.Thread(target=self._tx_loop, name="fake-ap-tx", daemon=True),
        ]
        for t in self._threads:
            t.start()

    def __enter__(self) -> FakeAutopilot:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:
        """Stop both threads and close the socket (idempotent)."""
        self._stop.set()
        self._mode_changed.set()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=2.0)
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()

    def time_boot_s(self, now_s: float | None = None) -> float:
        """This autopilot's clock: seconds since it was created."""
        return (self._clock() if now_s is None else now_s) - self._boot_s

    @property
    def connected(self) -> bool:
        return self._peer_event.is_set()

    def next_setpoint_after(self, t0_s: float, timeout_s: float) -> float | None:
        """Arrival time of the first SET_ATTITUDE_TARGET read after ``t0_s``; None on timeout.

        Arrivals stamped before ``t0_s`` (a setpoint already in flight) are discarded.
        """
        deadline = self._clock() + timeout_s
        while True:
            left = deadline - self._clock()
            if left <= 0.0:
                return None
            try:
                t = self._setpoints.get(timeout=left)
            except queue.Empty:
                return None
            if t >= t0_s:
                return t

    def drain_setpoints(self) -> int:
        """Discard queued setpoint arrivals; how many there were."""
        n = 0
        while True:
            try:
                self._setpoints.get_nowait()
            except queue.Empty:
                return n
            n += 1

    # -- threads -------------------------------------------------------------------------------

    def _send(self, *msgs: Any) -> None:
        """The messages in as few datagrams as fit, as ArduPilot's SITL sends one loop's."""
        sock, peer = self._sock, self._peer
        if sock is None or peer is None:
            return
        with self._tx_lock:
            for data in datagrams(bytes(m.pack(self._tx_mav)) for m in msgs):
                try:
                    sock.sendto(data, peer)
                except OSError:
                    pass  # the daemon went away; its next datagram (if any) re-learns the peer

    def _rx_loop(self) -> None:
        sock = self._sock
        assert sock is not None
        while not self._stop.is_set():
            try:
                data, addr = sock.recvfrom(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            t_rx = self._clock()
            if self._peer != addr:
                self._peer = addr
                self._peer_event.set()
            try:
                msgs = self._rx_mav.parse_buffer(data) or []
            except Exception:  # a malformed datagram must not stop the autopilot
                self.bad_datagrams += 1
                continue
            for m in msgs:
                self._on_message(m, t_rx)

    def _on_message(self, m: Any, t_rx: float) -> None:
        kind = m.get_type()
        if kind == "SET_ATTITUDE_TARGET":
            with self._lock:
                self.setpoints_rx += 1
            self._setpoints.put(t_rx)
        elif kind == "COMMAND_LONG":
            with self._lock:
                self.commands_rx += 1
            if m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
                # honoured as ArduPilot and PX4 do: the daemon gets the streams it asks for
                with self._lock:
                    self.stream_hz[int(m.param1)] = 1e6 / m.param2 if m.param2 > 0 else 0.0
            elif m.command == mavlink.MAV_CMD_DO_SET_MODE:
                self.custom_mode = int(m.param2)
                self._mode_changed.set()
            elif m.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
                self.armed = m.param1 > 0.5
                self._mode_changed.set()
            self._send(
                mavlink.MAVLink_command_ack_message(
                    m.command,
                    mavlink.MAV_RESULT_ACCEPTED,
                    target_system=m.get_srcSystem(),
                    target_component=m.get_srcComponent(),
                )
            )
        elif kind == "BAD_DATA":
            self.bad_datagrams += 1

    def _heartbeat(self) -> Any:
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        return mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_FIXED_WING,
            mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
            base,
            self.custom_mode,
            mavlink.MAV_STATE_ACTIVE,
            3,
        )

    def _state_messages(self, t_boot_s: float) -> list[Any]:
        g = self.geometry
        ms = int(t_boot_s * 1000.0) & 0xFFFFFFFF
        n, e, d = g.follower_ned_m(t_boot_s)
        lat, lon, alt = _HOME_GEO.ned_to_geodetic(n, e, d)
        vn, ve, vd = g.vel_ned_mps
        w, x, y, z = g.q_body_to_ned
        self._tick += 1
        msgs = [
            mavlink.MAVLink_attitude_quaternion_message(ms, w, x, y, z, 0.0, 0.0, 0.0),
            mavlink.MAVLink_global_position_int_message(
                ms,
                round(float(lat) * 1e7),
                round(float(lon) * 1e7),
                round(float(alt) * 1e3),
                round(-d * 1e3),
                round(vn * 100.0),
                round(ve * 100.0),
                round(vd * 100.0),
                9000,
            ),
            mavlink.MAVLink_local_position_ned_message(ms, n, e, d, vn, ve, vd),
            mavlink.MAVLink_vfr_hud_message(g.speed_mps, g.speed_mps, 90, 55, -d, -vd),
        ]
        with self._lock:
            rates = {m.get_msgId(): self.stream_hz.get(m.get_msgId(), self.rate_hz) for m in msgs}
        out = []
        for m in msgs:
            hz = rates[m.get_msgId()]
            if hz > 0 and self._tick % max(1, round(self.rate_hz / hz)) == 0:
                out.append(m)
        return out

    def _tx_loop(self) -> None:
        period = 1.0 / self.rate_hz
        while not self._stop.is_set() and not self._peer_event.wait(0.05):
            pass
        next_state = self._clock()
        next_heartbeat = next_state
        while not self._stop.is_set():
            now = self._clock()
            if self._mode_changed.is_set() or now >= next_heartbeat:
                self._mode_changed.clear()
                self._send(self._heartbeat())
                next_heartbeat = now + self.heartbeat_period_s
            if now >= next_state:
                self._send(*self._state_messages(self.time_boot_s(now)))
                next_state += period
                if next_state < now:  # fell behind (a stall): keep the rate, skip the backlog
                    next_state = now + period
            wait = min(next_state, next_heartbeat) - self._clock()
            if wait > 0.0:
                self._mode_changed.wait(wait)


# --------------------------------------------------------------------------- helpers


# --------------------------------------------------------------------------- codec


def _check_count(what: str, value: object, minimum: int) -> None:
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
    _check_count("codec bench calls", calls, 1)
    _check_count("codec bench rounds", rounds, 1)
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


def _free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _open_listening_bus(swarm: str, attempts: int = 5) -> tuple[SwarmBus, int]:
    """The frontal UAV's open bus, listening on a free loopback TCP port (retried if taken).

    The caller owns the open bus and must close it.
    """
    last: Exception | None = None
    for _ in range(attempts):
        port = _free_tcp_port()
        bus = SwarmBus(swarm, FRONTAL_ID, make_config(listen=[f"tcp/127.0.0.1:{port}"]))
        try:
            bus.open()  # closes what it opened when it fails
            return bus, port
        except BusError as e:  # the port was taken between probing and listening
            last = e
    raise BusError(f"bench: could not listen on a free loopback port: {last}")


_ECHO_CHILD = """
import socket, sys, zenoh
from swarm_companion.bus import keep_thread_state, make_config
from swarm_companion.cli import pin_to_cpu
zport, uport, cpu = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
if cpu >= 0:
    pin_to_cpu(cpu)  # as the daemon is pinned: side by side on the same terms
sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
def answer(smp):
    keep_thread_state()  # as the daemon's callbacks do
    sock.sendto(b"x", ("127.0.0.1", uport))
with zenoh.open(make_config(connect=[f"tcp/127.0.0.1:{zport}"])) as s:
    sub = s.declare_subscriber("bench/xhop", zenoh.handlers.Callback(answer, indirect=False))
    print("ready", flush=True)
    sys.stdin.read()
sock.close()
"""


def measure_cross_process_hop(
    n: int, python: str = sys.executable, cpu: int | None = None
) -> tuple[dict[str, float], float | None]:
    """A bare Zenoh hop between two processes, as the daemon's: put here, a bare Python
    subscriber in a child process answers each sample with one UDP datagram (as the daemon
    answers a state with SET_ATTITUDE_TARGET); put -> datagram back, p50/p99 ms. Also the
    child's CPU over the measured puts, % of one core (None without /proc): the floor any
    Python process receiving 50 Zenoh samples a second and answering each pays here. ``cpu``:
    the one CPU the child runs on, as ``swarm-companion --cpu`` (None: any)."""
    zport = _free_tcp_port()
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", 0))
    udp.settimeout(1.0)
    uport = udp.getsockname()[1]
    child = subprocess.Popen(
        [python, "-c", _ECHO_CHILD, str(zport), str(uport), str(-1 if cpu is None else cpu)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        env=_daemon_env(),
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


def _bare_hop(n: int, attempts: int = 3) -> dict[str, float]:
    last: Exception | None = None
    for _ in range(attempts):
        try:
            hop = measure_bare_hop(_free_tcp_port(), n)
            return {"p50": round(hop.p50_ms, 4), "p99": round(hop.p99_ms, 4)}
        except Exception as e:  # a port race or a lost sample: measure again
            last = e
    raise RuntimeError(f"bench: bare Zenoh hop measurement failed {attempts} times: {last}")


def _daemon_env() -> dict[str, str]:
    """The child's environment: ours, MAVLink 2, and this package findable (after PYTHONPATH)."""
    env = dict(os.environ)
    env["MAVLINK20"] = "1"
    root = str(Path(__file__).resolve().parents[1])
    env["PYTHONPATH"] = os.pathsep.join(p for p in (env.get("PYTHONPATH"), root) if p)
    return env


@contextmanager
def _daemon(cmd: list[str], cwd: Path, log_path: Path) -> Iterator[subprocess.Popen[bytes]]:
    """Run the daemon; SIGTERM (then SIGKILL after 10 s) on leaving, whatever happened."""
    with log_path.open("wb") as log_file:
        proc = subprocess.Popen(
            cmd, cwd=cwd, env=_daemon_env(), stdin=subprocess.DEVNULL,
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
) -> dict[str, Any]:
    """Run the latency + CPU benchmark (see the module docstring) and return its JSON object.

    ``neighbours``: how many UAVs put states at ``rate_hz``: the frontal UAV and, beyond one,
    UAVs 3, 4, ... behind the follower (a swarm of ``neighbours + 1``; the latency is the
    frontal UAV's, the CPU the daemon's with all of them).

    ``samples`` measured puts after ``warmup`` unmeasured ones, at ``rate_hz`` (the daemon's
    setpoint rate too); ``startup_timeout_s`` wall seconds for the daemon's first setpoint;
    ``python`` the interpreter that runs ``-m swarm_companion.cli``. Raises ValueError for bad
    arguments and RuntimeError when the daemon fails (with the end of its log).
    """
    _check_count("bench samples", samples, 2)
    _check_count("bench warmup", warmup, 0)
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
        formation.write_text(geometry.formation_toml(swarm, neighbours))
        log_path = tmp_dir / "daemon.log"
        with FakeAutopilot(FOLLOWER_ID, geometry, rate_hz=50.0) as ap:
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
                    hop_in = _bare_hop(max(samples, 2))
                    hop, hop_cpu = measure_cross_process_hop(max(samples, 2), python, cpu)
                    _check_alive(proc, log_path, "during the hop measurement")
                counters = _daemon_counters(log_path)
    result = _result(m, hop, counters, rate_hz, warmup)
    result["zenoh_hop_in_process_ms"] = hop_in
    result["bare_subscriber_cpu_percent"] = hop_cpu
    daemon_pct = result["cpu_percent_at_50hz"]
    # side by side in one run: the host's load moves both figures, much less their ratio
    result["cpu_ratio_to_bare_subscriber"] = (
        round(daemon_pct / hop_cpu, 2) if daemon_pct is not None and hop_cpu else None
    )
    result["daemon_cpus"] = daemon_cpus  # the CPUs the daemon may run on (one when pinned)
    result["neighbours"] = neighbours
    return result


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
