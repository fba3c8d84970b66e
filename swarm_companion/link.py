"""The companion's MAVLink adapter: own autopilot state in, GUIDED and attitude setpoints out.

`AutopilotLink` is the only place in `swarm_companion` that does MAVLink I/O for the daemon.
It opens any pymavlink connection string (``udpout:HOST:PORT``, ``udpin:HOST:PORT``,
``tcp:HOST:PORT``, or a serial device such as ``/dev/ttyACM0`` with a baud rate), talks as
the onboard computer of its own vehicle (source system = the autopilot's system id, as
ArduPilot expects of companions; component 191, MAV_COMP_ID_ONBOARD_COMPUTER) and:

- sends HEARTBEAT at 1 Hz (wall clock) as MAV_TYPE_ONBOARD_CONTROLLER / MAV_AUTOPILOT_INVALID;
- waits (bounded) for the autopilot's HEARTBEAT (component 1) and learns whether it is
  ArduPilot or PX4, which decides the mode numbers (`swarm_companion.modes`);
- asks for its streams with MAV_CMD_SET_MESSAGE_INTERVAL and checks every COMMAND_ACK;
- keeps the latest `OwnState`, assembled by one background reader thread that blocks in
  select() on the connection and a wake-up pipe (no polling), under a lock; on UDP links the
  control-rate messages (ATTITUDE_QUATERNION, GLOBAL_POSITION_INT, VFR_HUD) are decoded by
  `swarm_companion.mavfast` and everything else by pymavlink (see that module for why);
- arms, changes mode (COMMAND_LONG MAV_CMD_DO_SET_MODE, ACK awaited with a bounded timeout and
  retries per the MAVLink command protocol) and streams SET_ATTITUDE_TARGET;
- notices an operator take-over: once the companion has put the autopilot in GUIDED (ArduPlane)
  or OFFBOARD (PX4), a HEARTBEAT in any other mode stops `send_attitude_target` (it returns
  False and counts the setpoint as suppressed) and queues a `ModeEvent` for the daemon.

The records it hands out (`LinkConfig`, `OwnState`, `ModeEvent`, `LinkCounters`) are in
`swarm_companion.link_types`; the autopilot-clock estimate in `swarm_companion.clock`.

Timeouts in this module (heartbeat wait, COMMAND_ACK wait, `wait_autopilot_time`'s guard) are
in wall seconds: they bound a round trip over the transport, which does not get faster with the
simulator's speed-up, so they never expire early at a high speed-up.

A peer's bad frame never raises: bad CRC / bad prefix frames, unknown message ids, frames from
other systems or components and messages with non-finite values are dropped and counted in
`LinkCounters`.
"""

from __future__ import annotations

import logging
import math
import os
import select
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from types import MappingProxyType, TracebackType
from typing import Any

import numpy as np

from swarm_companion import signing
from swarm_companion.link_state import Engagement, LinkState, PendingCommand
from swarm_companion.link_types import (
    CommandResult,
    LinkConfig,
    LinkCounters,
    LinkError,
    ModeEvent,
    OwnState,
    SetpointError,
    attitude_type_mask,
    check_setpoint,
)
from swarm_companion.mav import mavlink, mavutil
from swarm_companion.mavfast import (
    FastDecoder,
    FastMessage,
    control_rate_decoder,
    encode_set_attitude_target,
)
from swarm_companion.modes import (
    AutopilotKind,
    FlightMode,
    set_mode_params,
)

log = logging.getLogger("swarm_companion.link")

_TIME_BOOT_WRAP_MS = 1 << 32


# --------------------------------------------------------------------------------------------
# The adapter
# --------------------------------------------------------------------------------------------


STREAM_REQUEST_ROUNDS = 3
"""How many times `open` makes a stream request whose every resend went unanswered."""


class AutopilotLink:
    """MAVLink link from the companion to its own flight controller (a context manager).

    ``with AutopilotLink(LinkConfig("udpout:127.0.0.1:14560")) as link:`` opens the
    connection, waits for the autopilot, requests the streams and waits for the first state;
    leaving the block (or `close()`) stops the reader thread and closes the connection on
    every path. All public methods are thread-safe. `clock` is the local monotonic clock in
    seconds (receive times and the autopilot-clock estimate are on it). `on_position`, if
    given, is called on the reader thread with the new `OwnState` after every
    GLOBAL_POSITION_INT; it must not block.
    """

    def __init__(
        self,
        config: LinkConfig,
        clock: Callable[[], float] = time.monotonic,
        on_position: Callable[[OwnState], None] | None = None,
        drop: Callable[[], bool] | None = None,
    ) -> None:
        self.config = config
        self._now = clock
        # (the daemon publishes its state from there without waking its loop)
        self._on_position = on_position
        self._drop = drop  # the fault layer's MAVLink-in loss: True drops the frame read
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._send_lock = threading.Lock()
        self._command_lock = threading.Lock()
        self._stop = threading.Event()
        self._conn: Any = None
        self._thread: threading.Thread | None = None
        self._wake_r = -1
        self._wake_w = -1
        self._closed = False
        self._s = LinkState(config)  # guarded by _lock
        self._stream_results: dict[int, CommandResult] = {}
        # counters, guarded by _lock
        self._rx_errors = 0
        self._heartbeats_sent = 0
        self._setpoints_sent = 0
        self._setpoints_suppressed = 0
        self._setpoints_rejected = 0
        self._command_results: Counter[str] = Counter()
        self._signing: signing.SignatureCheck | None = None  # set by open() with a key

    # --- lifetime -----------------------------------------------------------------------------
    def __enter__(self) -> AutopilotLink:
        """Open the link (unless `open()` was already called) and return it."""
        return self if self.is_open else self.open()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def open(self) -> AutopilotLink:
        """Connect, wait for the autopilot, request the streams, wait for the first state.

        Raises LinkError (after closing everything) when the connection cannot be opened, no
        HEARTBEAT comes from (system_id, autopilot_component_id) within heartbeat_timeout_s,
        the autopilot is neither ArduPilot nor PX4, a stream request is refused (with
        strict_streams), or the state does not arrive within ready_timeout_s.
        """
        if self._conn is not None or self._closed:
            raise LinkError("AutopilotLink.open(): a link can be opened once")
        cfg = self.config
        try:
            self._conn = mavutil.mavlink_connection(
                cfg.connection,
                baud=cfg.baud,
                source_system=cfg.system_id,
                source_component=cfg.component_id,
            )
        except Exception as e:  # pymavlink raises OSError, ValueError, SerialException, ...
            self._closed = True
            raise LinkError(f"cannot open MAVLink connection {cfg.connection!r}: {e}") from e
        if cfg.signing_key is not None:
            # ArduPilot's rule on a signing channel: nothing unsigned is taken from it
            self._signing = signing.install(
                self._conn.mav,
                cfg.signing_key,
                accept_unsigned=lambda _msg_id: False,
                link_id=cfg.signing_link_id,
            )
        try:
            self._wake_r, self._wake_w = os.pipe()
            os.set_blocking(self._wake_r, False)
            os.set_blocking(self._wake_w, False)
            self._thread = threading.Thread(
                target=self._reader, name=f"mavlink-link-{cfg.system_id}", daemon=True
            )
            self._thread.start()
            self._await_heartbeat()
            self._request_streams()
            self._await_ready()
        except BaseException:
            self.close()
            raise
        log.info(
            "link up on %s: %s autopilot, system %d, mode %s",
            cfg.connection,
            self.autopilot_kind.value,
            cfg.system_id,
            self.mode().name,
        )
        return self

    def close(self) -> None:
        """Stop the reader thread and close the connection (idempotent, never raises)."""
        self._closed = True
        self._stop.set()
        if self._wake_w >= 0:
            try:
                os.write(self._wake_w, b"x")
            except OSError:
                pass
        thread, self._thread = self._thread, None
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=5.0)
            if thread.is_alive():  # cannot happen unless the transport hangs in a syscall
                log.error("MAVLink reader thread did not stop within 5 s")
        conn, self._conn = self._conn, None
        if conn is not None:
            try:
                conn.close()
            except Exception as e:
                log.warning("closing %s: %s", self.config.connection, e)
        for fd in (self._wake_r, self._wake_w):
            if fd >= 0:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._wake_r = self._wake_w = -1
        with self._cond:
            self._cond.notify_all()

    @property
    def is_open(self) -> bool:
        return self._conn is not None and not self._closed

    def _await_heartbeat(self) -> None:
        cfg = self.config
        with self._cond:
            ok = self._cond.wait_for(
                lambda: (
                    self._s.kind is not None
                    or self._s.unsupported_autopilot is not None
                    or self._stop.is_set()
                ),
                timeout=cfg.heartbeat_timeout_s,
            )
            unsupported = self._s.unsupported_autopilot
        if unsupported is not None:
            raise LinkError(
                f"autopilot on {cfg.connection!r} (system {cfg.system_id}) reports"
                f" MAV_AUTOPILOT {unsupported}; only ArduPilot (3) and PX4 (12) are supported"
            )
        if not ok or self._s.kind is None:
            hint = ""
            if self._signing is not None and self._signing.counters.refused:
                c = self._signing.counters
                hint = (
                    f"; signing refused {c.refused} frames ({c.unsigned_refused} unsigned,"
                    f" {c.bad_signature} with a bad signature): does the autopilot sign with"
                    " this key?"
                )
            raise LinkError(
                f"no HEARTBEAT from system {cfg.system_id} component"
                f" {cfg.autopilot_component_id} on {cfg.connection!r}"
                f" within {cfg.heartbeat_timeout_s:g} s{hint}"
            )

    def _request_streams(self) -> None:
        failed = []
        for msg_id, hz in self.config.streams_hz.items():
            interval_us = 1e6 / hz if hz > 0 else -1.0
            # each request with its own resends; on a lossy link (a radio, the fault layer)
            # every one of them may be lost, so the whole request is made again
            for _ in range(STREAM_REQUEST_ROUNDS):
                result = self.command_long(
                    mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, interval_us)
                )
                if result is not CommandResult.TIMEOUT:
                    break
            with self._lock:
                self._stream_results[msg_id] = result
            if result is not CommandResult.ACCEPTED:
                failed.append(f"{_msg_name(msg_id)}: {result.name}")
        if failed:
            text = "SET_MESSAGE_INTERVAL not accepted for " + ", ".join(failed)
            if self.config.strict_streams:
                raise LinkError(f"{text} (on {self.config.connection!r})")
            log.warning(text)

    def _await_ready(self) -> None:
        cfg = self.config
        with self._cond:
            ok = self._cond.wait_for(
                lambda: (
                    self._stop.is_set()
                    or (
                        self._s.clock.locked
                        and not math.isnan(self._s.f["attitude_rx_s"])
                        and not math.isnan(self._s.f["global_rx_s"])
                    )
                ),
                timeout=cfg.ready_timeout_s,
            )
        if not ok or self._stop.is_set():
            raise LinkError(
                f"no ATTITUDE_QUATERNION and GLOBAL_POSITION_INT stream from system"
                f" {cfg.system_id} on {cfg.connection!r} within {cfg.ready_timeout_s:g} s"
            )

    # --- the reader thread ----------------------------------------------------------------------
    def _reader(self) -> None:
        conn = self._conn
        next_heartbeat = self._now()
        # one MAVLink frame per datagram: the 50 Hz streams skip pymavlink's parser
        fast = control_rate_decoder(self._signing) if isinstance(conn, mavutil.mavudp) else None
        while not self._stop.is_set():
            now = self._now()
            if now >= next_heartbeat:
                self._send_heartbeat()
                next_heartbeat = max(next_heartbeat + self.config.heartbeat_period_s, now)
            batch: list[tuple[Any, float]] = []
            more = False
            positions = self.position_count
            try:
                if fast is not None:
                    more = self._read_datagrams(conn, fast, batch)
                else:
                    for _ in range(64):
                        msg = conn.recv_msg()
                        if msg is None:
                            break
                        batch.append((msg, self._now()))
                    more = len(batch) == 64
            except Exception as e:  # the transport or decoder failed: count, back off, go on
                with self._lock:
                    self._rx_errors += 1
                    errors = self._rx_errors
                if errors == 1 or errors % 100 == 0:
                    log.warning("MAVLink receive error #%d on %s: %s", errors, conn.address, e)
                self._stop.wait(0.1)
                continue
            if batch and self._drop is not None:
                batch = [item for item in batch if not self._drop()]
            if batch:
                with self._cond:
                    for msg, rx_s in batch:
                        self._s.handle(msg, rx_s)
                    self._cond.notify_all()
                if self._on_position is not None and self.position_count != positions:
                    state = self.own_state()
                    if state is not None:
                        try:
                            self._on_position(state)
                        except Exception:  # a failing hook must not stop the reader
                            log.exception("on_position hook failed")
                if more:
                    continue  # more may be waiting: read on before sleeping
            wait_s = max(next_heartbeat - self._now(), 0.0)
            fd = conn.fd
            if fd is None:  # a transport without a file descriptor: nothing to select on
                self._stop.wait(min(wait_s, 0.005))
                continue
            try:
                readable, _, _ = select.select([fd, self._wake_r], [], [], wait_s)
            except (OSError, ValueError):
                self._stop.wait(0.1)  # fd closed under us (serial unplugged): retry slowly
                continue
            if self._wake_r in readable:
                try:
                    os.read(self._wake_r, 64)
                except OSError:
                    pass

    def _read_datagrams(self, conn: Any, fast: FastDecoder, batch: list[tuple[Any, float]]) -> bool:
        """Read up to 64 waiting datagrams into ``batch``: the control-rate messages through
        ``fast``, everything else through pymavlink exactly as ``recv_msg`` would. True when
        it stopped at the limit (more may be waiting)."""
        mav = conn.mav
        # udpout: nothing of mavudp.recv's client bookkeeping applies, read the socket itself
        port = conn.port if not (conn.udp_server or conn.broadcast) else None
        for _ in range(64):
            if port is None:
                data = conn.recv()
            else:
                try:
                    data = port.recv(65535)
                except (BlockingIOError, InterruptedError, ConnectionRefusedError):
                    data = b""  # (mavudp.recv's answer to EAGAIN and ECONNREFUSED)
            if not data:
                return False
            now = self._now()
            for part in fast.parts(data) if mav.buf_len() == 0 else (data,):
                if type(part) is FastMessage:
                    batch.append((part, now))
                    continue
                if conn.first_byte:
                    conn.auto_mavlink_version(part)
                    mav = conn.mav
                for m in mav.parse_buffer(part) or ():
                    conn.post_message(m)
                    batch.append((m, now))
        return True

    def _send_heartbeat(self) -> None:
        msg = mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
            mavlink.MAV_AUTOPILOT_INVALID,
            0,
            0,
            mavlink.MAV_STATE_ACTIVE,
            3,
        )
        if self._send(msg):
            with self._lock:
                self._heartbeats_sent += 1

    def _send(self, msg: Any) -> bool:
        conn = self._conn
        if conn is None or self._closed:
            return False
        with self._send_lock:
            if self._signing is not None:
                signing.refresh_timestamp(conn.mav)
            try:
                conn.mav.send(msg)
            except Exception as e:  # a full buffer or a dead port must not kill the caller
                log.debug("send %s failed: %s", msg.get_type(), e)
                return False
        return True

    def _send_frame(self, build: Callable[[Any], bytes | None]) -> bool | None:
        """Write the frame ``build(mav)`` makes, as ``mav.send`` would (sequence number and
        counters): True if written, False if the link is closed or the write failed, None
        (nothing written) when ``build`` returns None and pymavlink must build the message."""
        conn = self._conn
        if conn is None or self._closed:
            return False
        with self._send_lock:
            mav = conn.mav
            if self._signing is not None:
                signing.refresh_timestamp(mav)
            frame = build(mav)
            if frame is None:
                return None
            try:
                conn.write(frame)
            except Exception as e:  # a full buffer or a dead port must not kill the caller
                log.debug("send of a %d-byte frame failed: %s", len(frame), e)
                return False
            mav.seq = (mav.seq + 1) % 256
            mav.total_packets_sent += 1
            mav.total_bytes_sent += len(frame)
        return True

    # --- reading ----------------------------------------------------------------------------------
    @property
    def position_count(self) -> int:
        """GLOBAL_POSITION_INT reports folded in so far (read without the lock)."""
        return self._s.position_count

    @property
    def autopilot_kind(self) -> AutopilotKind:
        """ArduPilot or PX4, learned from the first HEARTBEAT (LinkError before that)."""
        kind = self._s.kind
        if kind is None:
            raise LinkError("the autopilot type is not known yet: no HEARTBEAT received")
        return kind

    def own_state(self) -> OwnState | None:
        """The latest state; None until HEARTBEAT, attitude and position have all arrived."""
        with self._lock:
            return self._s.own_state()

    def mode(self) -> FlightMode:
        """The autopilot's mode from its latest HEARTBEAT (OTHER before the first)."""
        with self._lock:
            mode: FlightMode = self._s.f["mode"]
            return mode

    @property
    def engaged(self) -> bool:
        """True while the autopilot flies our setpoints (GUIDED/OFFBOARD after our request)."""
        with self._lock:
            return self._s.engagement is Engagement.ENGAGED

    @property
    def taken_over(self) -> bool:
        """True after the autopilot left GUIDED/OFFBOARD; cleared by `request_guided()`."""
        with self._lock:
            return self._s.engagement is Engagement.RELEASED

    def counters(self) -> LinkCounters:
        with self._lock:
            return LinkCounters(
                rx_by_type=MappingProxyType(dict(self._s.rx_by_type)),
                rx_bad_frames=self._s.rx_bad_frames,
                rx_unknown=self._s.rx_unknown,
                rx_other_source=self._s.rx_other_source,
                rx_bad_values=self._s.rx_bad_values,
                rx_errors=self._rx_errors,
                heartbeats_sent=self._heartbeats_sent,
                setpoints_sent=self._setpoints_sent,
                setpoints_suppressed=self._setpoints_suppressed,
                setpoints_rejected=self._setpoints_rejected,
                command_results=MappingProxyType(dict(self._command_results)),
                events_dropped=self._s.events_dropped,
                clock_resets=self._s.clock.resets,
                rx_signing_refused=0 if self._signing is None else self._signing.counters.refused,
            )

    def stream_results(self) -> Mapping[int, CommandResult]:
        """The ACK result of each SET_MESSAGE_INTERVAL request made by `open()`."""
        with self._lock:
            return MappingProxyType(dict(self._stream_results))

    def message_rates_hz(self) -> Mapping[str, float]:
        """Measured rate of each autopilot message type, per autopilot second.

        From the messages' own time_boot_ms where they carry one (VFR_HUD does not: its
        receive times are mapped onto the autopilot clock).
        """
        with self._lock:
            return MappingProxyType({k: m.rate_hz() for k, m in self._s.meters.items()})

    def drain_events(self) -> list[ModeEvent]:
        """Every queued `ModeEvent`, oldest first; the queue is left empty."""
        if not self._s.events:  # the per-cycle case; a deque's length is read atomically
            return []
        with self._lock:
            out = list(self._s.events)
            self._s.events.clear()
            return out

    def wait_event(self, timeout_s: float) -> bool:
        """Block until a `ModeEvent` is queued (True) or `timeout_s` wall seconds pass."""
        with self._cond:
            return self._cond.wait_for(
                lambda: bool(self._s.events) or self._stop.is_set(), timeout=timeout_s
            ) and bool(self._s.events)

    def wait_state(
        self, predicate: Callable[[OwnState], bool], timeout_s: float
    ) -> OwnState | None:
        """Block until the latest `OwnState` satisfies `predicate`; None after `timeout_s` wall s.

        The predicate runs on the reader's updates with the link's lock held: keep it short.
        """
        found: list[OwnState] = []

        def check() -> bool:
            if self._stop.is_set():
                return True
            st = self._s.own_state()
            if st is not None and predicate(st):
                found.append(st)
                return True
            return False

        with self._cond:
            self._cond.wait_for(check, timeout=timeout_s)
        return found[0] if found else None

    def wait_mode(self, mode: FlightMode, timeout_s: float) -> bool:
        """Block until a HEARTBEAT reports `mode` (True) or `timeout_s` wall seconds pass."""
        with self._cond:
            return self._cond.wait_for(
                lambda: self._s.f["mode"] is mode or self._stop.is_set(), timeout=timeout_s
            ) and (self._s.f["mode"] is mode)

    # --- the autopilot's clock ----------------------------------------------------------------
    def autopilot_time_s(self) -> float:
        """The autopilot's time now, s since its boot (NaN before the first time stamp)."""
        return self.autopilot_time_at(self._now())

    def autopilot_time_at(self, local_s: float) -> float:
        """The autopilot's time at local monotonic time `local_s`, s."""
        with self._lock:
            return self._s.clock.estimate(local_s)

    def clock_rate(self) -> float:
        """Estimated autopilot seconds per local second (the simulator's speed-up)."""
        with self._lock:
            return self._s.clock.rate

    def wait_autopilot_time(self, t_s: float, timeout_s: float) -> bool:
        """Sleep until the autopilot's clock reaches `t_s` (True), at most `timeout_s` wall s.

        Sleeps the wall time the estimate says is left, (t_s - now) / rate, and re-checks
        (the rate estimate may move meanwhile); returns False on timeout or `close()`.
        """
        deadline = self._now() + timeout_s
        while True:
            now = self._now()
            with self._lock:
                est, rate = self._s.clock.estimate(now), self._s.clock.rate
            if est >= t_s:
                return True
            left = deadline - now
            if left <= 0 or self._stop.is_set():
                return False
            if math.isnan(est):  # no time stamp yet: wait for the reader
                with self._cond:
                    self._cond.wait(timeout=left)
                continue
            self._stop.wait(min((t_s - est) / max(rate, 1e-3), left))

    # --- commands -----------------------------------------------------------------------------
    def command_long(
        self,
        command: int,
        params: Sequence[float],
        timeout_s: float | None = None,
    ) -> CommandResult:
        """Send COMMAND_LONG to the autopilot and wait for its COMMAND_ACK.

        `params` are param1..param7 (missing ones are 0). Each attempt waits `timeout_s`
        (default ack_timeout_s) wall seconds; unanswered attempts are resent with the
        confirmation field counting up, command_retries times. After IN_PROGRESS the final
        answer is awaited for in_progress_timeout_s. One command is in flight at a time.
        """
        cfg = self.config
        if len(params) > 7:
            raise ValueError(f"COMMAND_LONG takes 7 parameters, got {len(params)}")
        p = [float(v) for v in params] + [0.0] * (7 - len(params))

        def build(attempt: int) -> Any:
            return mavlink.MAVLink_command_long_message(
                cfg.system_id, cfg.autopilot_component_id, int(command), min(attempt, 255), *p
            )

        return self._command(int(command), build, timeout_s, cfg.command_retries)

    def command_int(
        self,
        command: int,
        frame: int,
        params: Sequence[float],
        x: int,
        y: int,
        z: float,
        timeout_s: float | None = None,
        retries: int | None = None,
        warn: bool = True,
    ) -> CommandResult:
        """Send COMMAND_INT (a command with a position: x, y in degE7, z in m in `frame`) and
        wait for its COMMAND_ACK, as `command_long` (COMMAND_INT has no confirmation field, so
        a resend is the same frame again); `params` are param1..param4."""
        cfg = self.config
        if len(params) > 4:
            raise ValueError(f"COMMAND_INT takes 4 parameters, got {len(params)}")
        p = [float(v) for v in params] + [0.0] * (4 - len(params))

        def build(_attempt: int) -> Any:
            return mavlink.MAVLink_command_int_message(
                cfg.system_id,
                cfg.autopilot_component_id,
                int(frame),
                int(command),
                0,
                0,
                *p,
                int(x),
                int(y),
                float(z),
            )

        n = cfg.command_retries if retries is None else retries
        return self._command(int(command), build, timeout_s, n, warn)

    def reposition(
        self, lat_deg: float, lon_deg: float, alt_amsl_m: float, timeout_s: float | None = None
    ) -> CommandResult:
        """MAV_CMD_DO_REPOSITION in GUIDED: move the autopilot's guided waypoint (ArduPlane
        flies there once no attitude setpoint holds), altitude above mean sea level; sent
        once, without resends and without a warning in the log (the caller repeats it and
        judges the answer)."""
        return self.command_int(
            mavlink.MAV_CMD_DO_REPOSITION,
            mavlink.MAV_FRAME_GLOBAL,
            (-1.0, 0.0, 0.0, 0.0),  # default speed, no mode change, default radius, clockwise
            round(lat_deg * 1e7),
            round(lon_deg * 1e7),
            alt_amsl_m,
            timeout_s,
            retries=0,
            warn=False,
        )

    def _command(
        self,
        command: int,
        build: Callable[[int], Any],
        timeout_s: float | None,
        retries: int,
        warn: bool = True,
    ) -> CommandResult:
        cfg = self.config
        ack_timeout = cfg.ack_timeout_s if timeout_s is None else timeout_s
        with self._command_lock:
            pending = PendingCommand(command)
            with self._lock:
                self._s.pending = pending
            try:
                result = CommandResult.TIMEOUT
                for attempt in range(retries + 1):
                    if not self._send(build(attempt)):
                        break
                    with self._cond:
                        self._cond.wait_for(
                            lambda: (
                                pending.result is not None
                                or pending.in_progress
                                or self._stop.is_set()
                            ),
                            timeout=ack_timeout,
                        )
                        if pending.in_progress and pending.result is None:
                            self._cond.wait_for(
                                lambda: pending.result is not None or self._stop.is_set(),
                                timeout=cfg.in_progress_timeout_s,
                            )
                        if pending.result is not None:
                            result = pending.result
                            break
                        if pending.in_progress or self._stop.is_set():
                            break
            finally:
                with self._lock:
                    self._s.pending = None
                    self._command_results[f"{_cmd_name(int(command))}:{result.name}"] += 1
        if warn and result is not CommandResult.ACCEPTED:
            log.warning("%s -> %s", _cmd_name(int(command)), result.name)
        return result

    def arm(self, armed: bool, timeout_s: float | None = None) -> CommandResult:
        """Arm (True) or disarm (False) with MAV_CMD_COMPONENT_ARM_DISARM."""
        return self.command_long(
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0 if armed else 0.0,), timeout_s
        )

    def set_mode(self, mode: FlightMode, timeout_s: float | None = None) -> CommandResult:
        """Command a flight mode with MAV_CMD_DO_SET_MODE, numbered for this autopilot.

        Asking for GUIDED arms the take-over watch: once a HEARTBEAT shows GUIDED (OFFBOARD on
        PX4), leaving it suppresses setpoints. PX4 only enters OFFBOARD while setpoints are
        already streaming (above 2 Hz), so start `send_attitude_target` first there. Asking
        for any other mode ends the engagement without a take-over (the companion chose to
        leave; its setpoints are not suppressed, and the autopilot ignores them outside
        GUIDED). A refused or unanswered command leaves the engagement as it was.
        Raises ValueError for a mode this autopilot does not have.
        """
        params = set_mode_params(self.autopilot_kind, mode)
        target = Engagement.REQUESTED if mode is FlightMode.GUIDED else Engagement.IDLE
        with self._lock:
            before, self._s.engagement = self._s.engagement, target
        result = self.command_long(mavlink.MAV_CMD_DO_SET_MODE, params, timeout_s)
        if result is not CommandResult.ACCEPTED:
            with self._lock:
                if self._s.engagement is target:
                    self._s.engagement = before
        return result

    def request_guided(self, timeout_s: float = 3.0) -> CommandResult:
        """Put the autopilot in GUIDED (OFFBOARD) and wait until its HEARTBEAT confirms it.

        Returns ACCEPTED once engaged; the refusal if the command was refused; TIMEOUT if it
        was accepted but no HEARTBEAT in GUIDED came within `timeout_s` wall seconds (the
        request stays armed: a later GUIDED heartbeat still engages).
        """
        result = self.set_mode(FlightMode.GUIDED)
        if result is not CommandResult.ACCEPTED:
            return result
        with self._cond:
            engaged = self._cond.wait_for(
                lambda: self._s.engagement is Engagement.ENGAGED or self._stop.is_set(),
                timeout=timeout_s,
            )
            engaged = engaged and self._s.engagement is Engagement.ENGAGED
        return CommandResult.ACCEPTED if engaged else CommandResult.TIMEOUT

    def send_attitude_target(
        self,
        q_body_to_ned: Sequence[float] | np.ndarray,
        thrust: float | None,
        body_rates: Sequence[float] | np.ndarray | None = None,
    ) -> bool:
        """Send one SET_ATTITUDE_TARGET; True if it went out.

        `q_body_to_ned` [w, x, y, z] is the attitude to hold (ArduPlane and PX4 fixed-wing
        take roll and pitch from it), `thrust` the throttle 0..1 or None to hold airspeed
        (type_mask bit 64: the autopilot's own speed loop), `body_rates` optional
        (p, q, r) rad/s feed-forward (type_mask bits 1|2|4 set when None). time_boot_ms is
        on the autopilot's clock. Returns False, and counts it, when the values are not a
        valid setpoint (NaN, inf, thrust outside 0..1, ...; see `check_setpoint`) or when the
        operator took over after GUIDED (until `request_guided()` is called again).
        """
        try:
            q, thr, rates = check_setpoint(q_body_to_ned, thrust, body_rates)
        except SetpointError as e:
            with self._lock:
                self._setpoints_rejected += 1
                n = self._setpoints_rejected
            if n == 1 or n % 1000 == 0:
                log.warning("setpoint #%d rejected: %s", n, e)
            return False
        now = self._now()
        with self._lock:
            if self._s.engagement is Engagement.RELEASED:
                self._setpoints_suppressed += 1
                return False
            t_ap = self._s.clock.estimate(now)
        cfg = self.config
        time_boot_ms = 0 if math.isnan(t_ap) else round(t_ap * 1000.0) % _TIME_BOOT_WRAP_MS
        r = rates if rates is not None else (0.0, 0.0, 0.0)
        mask = attitude_type_mask(rates is not None, thr is not None)
        thr = 0.0 if thr is None else thr
        sent = self._send_frame(
            lambda mav: encode_set_attitude_target(
                mav, time_boot_ms, cfg.system_id, cfg.autopilot_component_id, mask, q, r, thr
            )
        )
        if sent is None:  # MAVLink 1: pymavlink builds it
            sent = self._send(
                mavlink.MAVLink_set_attitude_target_message(
                    time_boot_ms, cfg.system_id, cfg.autopilot_component_id, mask, q, *r, thr
                )
            )
        if not sent:
            return False
        with self._lock:
            self._setpoints_sent += 1
        return True


def _enum_name(prefix: str, value: int) -> str:
    enums: Iterable[tuple[int, Any]] = mavlink.enums.get(prefix, {}).items()
    for k, entry in enums:
        if k == value:
            return str(entry.name)
    return f"{prefix}_{value}"


def _cmd_name(command: int) -> str:
    return _enum_name("MAV_CMD", command)


def _msg_name(msg_id: int) -> str:
    cls = mavlink.mavlink_map.get(msg_id)
    return str(cls.msgname) if cls is not None else f"message {msg_id}"
