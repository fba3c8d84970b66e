"""A minimal ArduPlane on a loopback UDP socket: the autopilot the benchmarked daemon talks to."""

from __future__ import annotations

import queue
import socket
import threading
import time
from collections.abc import Callable
from types import TracebackType
from typing import Any

from swarm_companion import signing
from swarm_companion.mav import datagrams, mavlink

from .geometry import HOME, BenchGeometry


class FakeAutopilot:
    """A minimal ArduPlane on a loopback UDP socket, for the daemon's ``udpout:`` link.

    Binds 127.0.0.1 on a port the OS picks (`port`), learns the daemon's address from its
    first datagram, then streams the four state messages at ``rate_hz`` and a HEARTBEAT every
    ``heartbeat_period_s`` (and at once after a mode change). COMMAND_LONG gets COMMAND_ACK
    ACCEPTED; MAV_CMD_DO_SET_MODE sets the custom mode, MAV_CMD_COMPONENT_ARM_DISARM the armed
    flag. COMMAND_INT is acknowledged ACCEPTED too; each MAV_CMD_DO_REPOSITION's point
    (arrival on this autopilot's clock, lat, lon in degrees, altitude as sent, frame) is kept
    in ``repositions``. Each SET_ATTITUDE_TARGET's arrival time (``clock``, s) goes to a queue read with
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
        signing_key: bytes | None = None,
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
        # with a key: every frame sent signed, only signed frames taken (ArduPilot's rule)
        self.signing: signing.SignatureCheck | None = None
        if signing_key is not None:
            signing.enable_outgoing(self._tx_mav, signing_key)
            self.signing = signing.install(
                self._rx_mav, signing_key, accept_unsigned=lambda _msg_id: False
            )
        self._setpoints: queue.SimpleQueue[float] = queue.SimpleQueue()
        self._lock = threading.Lock()
        self.custom_mode = 0  # MANUAL until the companion asks for GUIDED
        self.armed = False
        self._mode_changed = threading.Event()
        self.setpoints_rx = 0
        self.commands_rx = 0
        self.repositions: list[tuple[float, float, float, float, int]] = []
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
            if self.signing is not None:
                signing.refresh_timestamp(self._tx_mav)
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
        elif kind == "COMMAND_INT":
            with self._lock:
                self.commands_rx += 1
                if m.command == mavlink.MAV_CMD_DO_REPOSITION:
                    point = (m.x / 1e7, m.y / 1e7, float(m.z), int(m.frame))
                    self.repositions.append((self.time_boot_s(t_rx), *point))
            self._send(
                mavlink.MAVLink_command_ack_message(
                    m.command,
                    mavlink.MAV_RESULT_ACCEPTED,
                    target_system=m.get_srcSystem(),
                    target_component=m.get_srcComponent(),
                )
            )
        elif kind == "BAD_DATA" and getattr(m, "reason", "") != "Invalid signature":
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
        lat, lon, alt = HOME.point_to_geodetic(n, e, d)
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
