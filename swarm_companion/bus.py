"""Zenoh adapter of the swarm: own state and status out, neighbours' states and presence in.

`SwarmBus` is the only place in the companion that touches Zenoh. Key expressions, with
``<swarm>`` one key chunk (no ``/``, ``*``, ``$``, ``?``, ``#``) and ``<id>`` a decimal UAV id:

=================================  ===============================================================
key expression                     content
=================================  ===============================================================
``swarm/<swarm>/uav/<id>/state``   `VehicleState`, binary v1 (see `swarm_companion.state`), ≥ 20 Hz
``swarm/<swarm>/uav/<id>/status``  `StatusMessage`, binary v1, 2 Hz
``swarm/<swarm>/uav/<id>``         liveliness token, declared while the daemon's bus is open
``swarm/<swarm>/formation``        the formation plan, opaque bytes; a queryable for late joiners
``swarm/<swarm>/cmd``              small commands, opaque bytes
=================================  ===============================================================

Threads: Zenoh delivers samples on its own threads. The callbacks here only decode (about 7 µs
for a state on this project's reference machine), check and store under a short lock, then set
an event; they never block or call back into Zenoh. Formation queries are answered by one
small thread of the bus that reads them from a bounded channel. Receive times come from a
monotonic clock passed in (``time.monotonic`` by default), in seconds.

Drops: every rejected neighbour state is counted, by `PayloadReason` for the payload checks
and by `DropReason` for what the bus itself refuses (key/payload id mismatch, malformed key,
duplicate or old sequence number, too many peers). Nothing a peer sends raises in this process.
"""

from __future__ import annotations

import ctypes
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from types import TracebackType
from typing import Any, Self

import zenoh

from swarm_companion.plausibility import Verdict, judge
from swarm_companion.state import (
    UAV_ID_MAX,
    UAV_ID_MIN,
    PayloadError,
    PayloadReason,
    StatusMessage,
    VehicleState,
    decode_state,
    decode_status,
    encode_state,
    encode_status,
    seq_newer,
)
from swarm_companion.zenoh_config import ConfigSource, resolve_config

MAX_CMD_BYTES = 64 * 1024
MAX_FORMATION_BYTES = 1024 * 1024
_FORBIDDEN_IN_CHUNK = set("/*$?#")


class BusError(RuntimeError):
    """The Zenoh session could not be opened, or the bus was used while closed."""


class DropReason(StrEnum):
    """Why the bus refused a neighbour state that decoded fine (or had an unusable key)."""

    BAD_KEY = "bad_key"
    """The id chunk of the key is not a canonical decimal UAV id."""
    KEY_MISMATCH = "key_mismatch"
    """The payload's uav_id differs from the id in its key."""
    DUPLICATE_SEQ = "duplicate_seq"
    OLD_SEQ = "old_seq"
    """The sequence number is behind the last accepted one (out of order)."""
    SEQ_JUMP = "seq_jump"
    """The sequence number runs further ahead than the sender could have sent since."""
    IMPLAUSIBLE = "implausible"
    """Beyond the aircraft's performance since its last state (`swarm_companion.plausibility`):
    its clock, position, altitude or velocity jumped."""
    TOO_MANY_PEERS = "too_many_peers"
    CALLBACK_ERROR = "callback_error"
    """An unexpected error inside the receive callback (a bug); the sample is dropped."""


# ---------------------------------------------------------------------------------------------
# keys


_PUT = zenoh.SampleKind.PUT

_kept_thread_states: set[int] = set()
_gil_state_ensure = ctypes.pythonapi.PyGILState_Ensure
_gil_state_ensure.restype = ctypes.c_int


def keep_thread_state() -> None:
    """Call first in a callback that Zenoh runs on its own threads (``indirect=False``).

    zenoh-python's binding (pyo3) enters Python from Zenoh's threads with
    ``PyGILState_Ensure`` and leaves with ``PyGILState_Release``, so each sample creates and
    deletes a Python thread state, with a fresh frame stack: one page fault and some 20-40 us
    of CPU per sample on this project's test machine. One extra ``PyGILState_Ensure``, never
    released, keeps each such thread's state for the life of the process (CPython deletes it
    at exit). The GIL is still released after every callback: the binding's own release
    does that. Costs one set lookup per callback after the first.
    """
    tid = threading.get_ident()
    if tid not in _kept_thread_states:
        _kept_thread_states.add(tid)
        _gil_state_ensure()


def check_swarm_name(swarm: str) -> str:
    """Return ``swarm`` if it is usable as one key chunk, else raise ValueError saying why."""
    if not isinstance(swarm, str) or not swarm:
        raise ValueError(f"swarm name must be a non-empty string, got {swarm!r}")
    bad = sorted(_FORBIDDEN_IN_CHUNK.intersection(swarm))
    if bad or swarm != swarm.strip():
        raise ValueError(
            f"swarm name {swarm!r} must be one Zenoh key chunk: no {' '.join(bad) or 'spaces'}"
        )
    return swarm


def check_uav_id(uav_id: int) -> int:
    """Return ``uav_id`` if it is a valid UAV id (1..65535), else raise ValueError."""
    if isinstance(uav_id, bool) or not isinstance(uav_id, int):
        raise ValueError(f"uav id must be an int, got {uav_id!r}")
    if not (UAV_ID_MIN <= uav_id <= UAV_ID_MAX):
        raise ValueError(f"uav id {uav_id} outside {UAV_ID_MIN}..{UAV_ID_MAX}")
    return uav_id


def state_key(swarm: str, uav_id: int) -> str:
    """Key expression of a vehicle's state topic."""
    return f"swarm/{swarm}/uav/{uav_id}/state"


def declare_state_publisher(session: zenoh.Session, swarm: str, uav_id: int) -> zenoh.Publisher:
    """The publisher of a vehicle's state stream, as every vehicle declares it: express (no
    batching delay), interactive-high priority, dropped rather than blocking when congested
    (the next state supersedes it)."""
    return session.declare_publisher(
        state_key(swarm, uav_id),
        congestion_control=zenoh.CongestionControl.DROP,
        priority=zenoh.Priority.INTERACTIVE_HIGH,
        express=True,
    )


def status_key(swarm: str, uav_id: int) -> str:
    """Key expression of a vehicle's status topic."""
    return f"swarm/{swarm}/uav/{uav_id}/status"


def presence_key(swarm: str, uav_id: int) -> str:
    """Key expression of a vehicle's liveliness token."""
    return f"swarm/{swarm}/uav/{uav_id}"


def formation_key(swarm: str) -> str:
    """Key expression of the formation plan (put and queryable)."""
    return f"swarm/{swarm}/formation"


def cmd_key(swarm: str) -> str:
    """Key expression of the command channel."""
    return f"swarm/{swarm}/cmd"


def parse_uav_chunk(chunk: str) -> int | None:
    """The UAV id written as key chunk ``chunk``, or None unless it is canonical decimal."""
    if not chunk.isascii() or not chunk.isdigit() or (len(chunk) > 1 and chunk[0] == "0"):
        return None
    value = int(chunk)
    return value if UAV_ID_MIN <= value <= UAV_ID_MAX else None


# ---------------------------------------------------------------------------------------------
# counters


@dataclass(frozen=True)
class BusCounters:
    """A snapshot of the bus's traffic counters (counts since the bus was created)."""

    states_accepted: int = 0
    payload_errors: Mapping[PayloadReason, int] = field(default_factory=dict)
    """Neighbour states rejected by the codec, by reason."""
    drops: Mapping[DropReason, int] = field(default_factory=dict)
    """Neighbour states refused by the bus, by reason."""
    seq_resyncs: int = 0
    """Peers whose sequence restarted (e.g. a restarted daemon) and were re-synchronised."""
    own_id_seen: int = 0
    """States from another session using this bus's own uav id (a misconfiguration)."""
    states_tx: int = 0
    status_tx: int = 0
    tx_rejected: int = 0
    """Own states/statuses not sent because they failed the codec's checks."""
    status_accepted: int = 0
    status_dropped: int = 0
    presence_events: int = 0
    presence_overflow: int = 0
    presence_bad_key: int = 0
    cmds_rx: int = 0
    cmds_tx: int = 0
    cmd_overflow: int = 0
    oversize_dropped: int = 0
    formation_rx: int = 0
    formation_queries: int = 0

    @property
    def states_dropped(self) -> int:
        """All refused neighbour states, codec and bus reasons together."""
        return sum(self.payload_errors.values()) + sum(self.drops.values())


@dataclass
class _Peer:
    state: VehicleState
    rx_time_s: float
    last_seq: int | None
    stale_run: int = 0


# ---------------------------------------------------------------------------------------------
# the bus


class SwarmBus:
    """One vehicle's (or an observer's) connection to the swarm over Zenoh.

    ``uav_id=None`` makes an observer (ground tools, ``swarm-companion echo``): it declares no
    token and publishes no state, and sees every vehicle. Use as a context manager, or call
    `open` and `close` (close is idempotent and also runs when `open` fails half-way).

    Parameters: ``swarm`` the swarm name; ``config`` a `zenoh.Config`, a JSON5 file path, or
    None for Zenoh's defaults; ``clock`` a monotonic clock in seconds for receive times;
    ``max_peers`` bounds the per-peer tables; ``presence_queue_len`` and ``cmd_queue_len``
    bound the queues the daemon drains (overflow drops the newest event and is counted);
    ``seq_resync_after`` consecutive refused states from one peer (old or duplicate sequence
    numbers, a sequence number too far ahead, a state beyond the aircraft's performance since
    the last accepted one: `swarm_companion.plausibility`) are taken as a restart and the last
    accepted; one accepted state in between starts the count again, so a spoofed state cannot
    lock the genuine stream out.
    """

    def __init__(
        self,
        swarm: str,
        uav_id: int | None,
        config: ConfigSource = None,
        *,
        clock: Callable[[], float] = time.monotonic,
        max_peers: int = 256,
        presence_queue_len: int = 256,
        cmd_queue_len: int = 64,
        seq_resync_after: int = 25,
        receive_drop: Callable[[int], bool] | None = None,
    ) -> None:
        """``receive_drop(uav_id)``: a fault layer's say on each state sample as it arrives
        (True: lost on the way, as if never received); called on Zenoh's thread."""
        self.swarm = check_swarm_name(swarm)
        self.uav_id = None if uav_id is None else check_uav_id(uav_id)
        for name, value in (
            ("max_peers", max_peers),
            ("presence_queue_len", presence_queue_len),
            ("cmd_queue_len", cmd_queue_len),
            ("seq_resync_after", seq_resync_after),
        ):
            if value < 1:
                raise ValueError(f"{name} must be ≥ 1, got {value}")
        self._config_source = config
        self._clock = clock
        self._max_peers = max_peers
        self._presence_queue_len = presence_queue_len
        self._cmd_queue_len = cmd_queue_len
        self._resync_after = seq_resync_after
        self._receive_drop = receive_drop

        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        # a binary semaphore, released on every accepted neighbour state: the waiter wakes
        # straight from the C lock (an Event would run a Condition's Python code twice a cycle)
        self._update = threading.Lock()
        self._update.acquire()
        # the neighbours whose states release it (None: every neighbour), see `wake_on`
        self._wake_ids: frozenset[int] | None = None
        # bumped on every accepted neighbour state: a loop compares it to skip `latest()`
        self.state_version = 0
        self._cmd_event = threading.Event()
        self._peers: dict[int, _Peer] = {}
        self._status: dict[int, tuple[StatusMessage, float]] = {}
        self._alive: set[int] = set()
        self._presence: deque[tuple[int, bool]] = deque()
        self._cmds: deque[bytes] = deque()
        self._formation: bytes | None = None
        self._c: dict[str, int] = {}
        self._payload_errors = dict.fromkeys(PayloadReason, 0)
        self._drops = dict.fromkeys(DropReason, 0)
        # state key -> the UAV id it names (None: not a canonical id), parsed once per key;
        # bounded, so a peer inventing keys costs a parse each, never memory
        self._key_ids: dict[str, int | None] = {}

        self._session: zenoh.Session | None = None
        self._entities: list[Any] = []
        self._state_pub: zenoh.Publisher | None = None
        self._status_pub: zenoh.Publisher | None = None
        self._cmd_pub: zenoh.Publisher | None = None
        self._queryable: Any = None
        self._serve_thread: threading.Thread | None = None

    # -- lifetime --------------------------------------------------------------------------

    def __enter__(self) -> Self:
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    @property
    def is_open(self) -> bool:
        """Whether the Zenoh session is open."""
        return self._session is not None

    def open(self) -> None:
        """Open the session, declare subscribers and publishers, then the liveliness token.

        Subscribers come before the token, so a peer that sees this vehicle's token has
        already been told about its subscriptions.
        """
        if self._session is not None:
            raise BusError("bus is already open")
        conf = resolve_config(self._config_source)
        try:
            self._session = zenoh.open(conf)
        except zenoh.ZError as exc:
            who = "observer" if self.uav_id is None else f"uav {self.uav_id}"
            raise BusError(
                f"cannot open Zenoh session for swarm {self.swarm!r} ({who}): {exc}"
            ) from exc
        try:
            self._declare_all(self._session)
        except BaseException:
            self.close()
            raise

    def _declare_all(self, session: zenoh.Session) -> None:
        s = self.swarm
        remote = zenoh.Locality.REMOTE
        # States and status run their (short, non-blocking) callbacks on Zenoh's receive
        # thread itself (indirect=False): the default hands each sample to a Python thread
        # first, one more wake-up per sample, 50 times a second per neighbour.
        self._entities.append(
            session.declare_subscriber(
                f"swarm/{s}/uav/*/state",
                zenoh.handlers.Callback(self._on_state_sample, indirect=False),
                allowed_origin=remote,
            )
        )
        self._entities.append(
            session.declare_subscriber(
                f"swarm/{s}/uav/*/status",
                zenoh.handlers.Callback(self._on_status_sample, indirect=False),
                allowed_origin=remote,
            )
        )
        self._entities.append(
            session.declare_subscriber(cmd_key(s), self._on_cmd_sample, allowed_origin=remote)
        )
        self._entities.append(
            session.liveliness().declare_subscriber(
                f"swarm/{s}/uav/*", self._on_presence_sample, history=True
            )
        )
        self._cmd_pub = session.declare_publisher(
            cmd_key(s), congestion_control=zenoh.CongestionControl.BLOCK
        )
        self._entities.append(self._cmd_pub)
        if self.uav_id is not None:
            self._state_pub = declare_state_publisher(session, s, self.uav_id)
            self._entities.append(self._state_pub)
            self._status_pub = session.declare_publisher(
                status_key(s, self.uav_id),
                congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.DATA,
            )
            self._entities.append(self._status_pub)
            self._entities.append(session.liveliness().declare_token(presence_key(s, self.uav_id)))

    def close(self) -> None:
        """Undeclare everything (token first, so peers see this vehicle go) and close."""
        session, self._session = self._session, None
        if session is None:
            return
        # Never hold self._lock here: undeclaring waits for running callbacks, which take it.
        for entity in reversed(self._entities):
            try:
                entity.undeclare()
            except (zenoh.ZError, RuntimeError):
                pass
        self._entities.clear()
        self._state_pub = self._status_pub = self._cmd_pub = None
        queryable, self._queryable = self._queryable, None
        if queryable is not None:
            try:
                queryable.undeclare()
            except (zenoh.ZError, RuntimeError):
                pass
        thread, self._serve_thread = self._serve_thread, None
        if thread is not None:
            thread.join(timeout=5.0)
        try:
            session.close()
        except zenoh.ZError:
            pass

    @property
    def session(self) -> zenoh.Session:
        """The open Zenoh session (BusError when the bus is closed), for a tool that declares
        entities of its own beside the bus's: the bench puts more neighbours' states on it.
        Closing the bus closes it."""
        return self._require_session()

    def _require_session(self) -> zenoh.Session:
        if self._session is None:
            raise BusError("bus is not open")
        return self._session

    # -- counters --------------------------------------------------------------------------

    def _count(self, name: str, n: int = 1) -> None:
        # caller holds self._lock
        self._c[name] = self._c.get(name, 0) + n

    def counters(self) -> BusCounters:
        """A consistent snapshot of all counters."""
        with self._lock:
            return BusCounters(
                payload_errors=dict(self._payload_errors),
                drops=dict(self._drops),
                **self._c,
            )

    # -- publishing ------------------------------------------------------------------------

    def publish_state(self, s: VehicleState) -> bool:
        """Put the own state on ``swarm/<swarm>/uav/<id>/state`` (express, drop if congested).

        Returns False, and counts ``tx_rejected``, when the state fails the codec's checks (a
        NaN from the autopilot, say); raises ValueError if ``s.uav_id`` is not this bus's id.
        """
        return self._publish_own(
            self._state_pub, "state", s.uav_id, lambda: encode_state(s), "states_tx"
        )

    def publish_state_payload(self, encode: Callable[[], bytes]) -> bool:
        """`publish_state` of the payload ``encode()`` returns: for a caller that encodes the
        own state from its values (`state.encode_state_values`) without building it. ``encode``
        raises `PayloadError` for an invalid state (counted, False) and must encode this bus's
        own id."""
        return self._publish_own(self._state_pub, "state", self.uav_id, encode, "states_tx")

    def publish_status(self, m: StatusMessage) -> bool:
        """Put the own status on ``swarm/<swarm>/uav/<id>/status``; False if it is invalid."""
        return self._publish_own(
            self._status_pub, "status", m.uav_id, lambda: encode_status(m), "status_tx"
        )

    def _publish_own(
        self,
        pub: zenoh.Publisher | None,
        what: str,
        uav_id: int | None,
        encode: Callable[[], bytes],
        counter: str,
    ) -> bool:
        """Encode and put one of this vehicle's own payloads, counting it under ``counter``;
        False (counted as ``tx_rejected``) if it is invalid."""
        if pub is None:
            self._require_session()
            raise BusError(f"an observer bus (uav_id=None) cannot publish {what}")
        if uav_id != self.uav_id:
            raise ValueError(f"{what} of uav {uav_id} published on the bus of uav {self.uav_id}")
        try:
            data = encode()
        except PayloadError:
            with self._lock:
                self._count("tx_rejected")
            return False
        self._put(pub, data)
        with self._lock:
            self._count(counter)
        return True

    def publish_cmd(self, data: bytes) -> None:
        """Put a command (opaque bytes, ≤ 64 KiB) on ``swarm/<swarm>/cmd``, reliably."""
        if len(data) > MAX_CMD_BYTES:
            raise ValueError(f"command of {len(data)} bytes exceeds {MAX_CMD_BYTES}")
        self._require_session()
        pub = self._cmd_pub
        assert pub is not None
        self._put(pub, bytes(data))
        with self._lock:
            self._count("cmds_tx")

    @staticmethod
    def _put(pub: zenoh.Publisher, data: bytes) -> None:
        try:
            pub.put(data)
        except zenoh.ZError as exc:
            raise BusError(f"put on {pub.key_expr} failed (bus closing?): {exc}") from exc

    # -- receiving states ------------------------------------------------------------------

    def _on_state_sample(self, sample: zenoh.Sample) -> None:
        # Runs on a Zenoh thread: decode, check, store, signal. Never raises, never blocks
        # beyond the short lock.
        try:
            keep_thread_state()
            now_s = self._clock()
            if sample.kind != _PUT:
                return
            key = str(sample.key_expr)
            try:
                key_id = self._key_ids[key]
            except KeyError:
                key_id = parse_uav_chunk(key.split("/")[3])
                if len(self._key_ids) < 4 * self._max_peers:
                    self._key_ids[key] = key_id
            if key_id is None:
                with self._lock:
                    self._drops[DropReason.BAD_KEY] += 1
                return
            if self._receive_drop is not None and self._receive_drop(key_id):
                return  # lost on the link (the fault layer counts it)
            try:
                s = decode_state(sample.payload.to_bytes())
            except PayloadError as exc:
                with self._lock:
                    self._payload_errors[exc.reason] += 1
                return
            with self._lock:
                if s.uav_id != key_id:
                    self._drops[DropReason.KEY_MISMATCH] += 1
                    return
                if s.uav_id == self.uav_id:
                    self._count("own_id_seen")
                    return
                if not self._store_state(s, now_s):
                    return
                self._count("states_accepted")
            wake = self._wake_ids
            if (wake is None or s.uav_id in wake) and self._update.locked():
                try:
                    self._update.release()
                except RuntimeError:
                    pass  # another callback released it first: one wake-up is enough
        except Exception:
            with self._lock:
                self._drops[DropReason.CALLBACK_ERROR] += 1

    def _store_state(self, s: VehicleState, now_s: float) -> bool:
        # caller holds self._lock
        peer = self._peers.get(s.uav_id)
        if peer is None:
            if len(self._peers) >= self._max_peers:
                self._drops[DropReason.TOO_MANY_PEERS] += 1
                return False
            self._peers[s.uav_id] = _Peer(s, now_s, s.seq)
            self.state_version += 1
            return True
        reason: DropReason | None = None
        if peer.last_seq is None:
            pass  # a peer that restarted (its token went and came back): a new stream
        elif not seq_newer(s.seq, peer.last_seq):
            reason = DropReason.DUPLICATE_SEQ if s.seq == peer.last_seq else DropReason.OLD_SEQ
        else:
            verdict = judge(peer.state, peer.rx_time_s, s, now_s)
            if verdict is Verdict.SEQ_JUMP:
                reason = DropReason.SEQ_JUMP
            elif verdict is not None:
                reason = DropReason.IMPLAUSIBLE
        if reason is not None:
            # while the accepted stream goes on, each of its states ends such a run: only a
            # stream that alone goes on (a real restart, a real jump) reaches the resync
            peer.stale_run += 1
            if peer.stale_run < self._resync_after:
                self._drops[reason] += 1
                return False
            self._count("seq_resyncs")
        peer.state, peer.rx_time_s, peer.last_seq, peer.stale_run = s, now_s, s.seq, 0
        self.state_version += 1
        return True

    def latest(self) -> dict[int, tuple[VehicleState, float]]:
        """Newest accepted state of every neighbour seen, with its receive time [s, clock].

        A neighbour that went away keeps its last entry (with its old receive time); the
        presence events and the receive time tell the caller it is stale.
        """
        with self._lock:
            return {uid: (p.state, p.rx_time_s) for uid, p in self._peers.items()}

    def wake_on(self, uav_ids: Iterable[int] | None) -> None:
        """Let only these neighbours' states end `wait_for_update` (None: every neighbour's).

        The others' states are still accepted, counted and kept for `latest` (and bump
        `state_version`); they just wake nobody. A follower's loop waits for its frontal UAV
        only: in a swarm of five, the other three neighbours' 150 states a second would
        otherwise wake it three times a cycle for nothing it must answer at once.
        """
        self._wake_ids = None if uav_ids is None else frozenset(uav_ids)

    def wait_for_update(self, timeout_s: float) -> bool:
        """Block up to ``timeout_s`` for a neighbour state accepted since the last call.

        True if one arrived (read it with `latest`), False on timeout. Only the neighbours
        given to `wake_on` count, when it was given a set.
        """
        if timeout_s > 0.0:
            return self._update.acquire(timeout=timeout_s)
        return self._update.acquire(blocking=False)

    # -- status ----------------------------------------------------------------------------

    def _on_status_sample(self, sample: zenoh.Sample) -> None:
        try:
            keep_thread_state()
            now_s = self._clock()
            if sample.kind != _PUT:
                return
            key_id = parse_uav_chunk(str(sample.key_expr).split("/")[3])
            try:
                m = decode_status(sample.payload.to_bytes())
            except PayloadError:
                m = None
            with self._lock:
                if m is None or key_id is None or m.uav_id != key_id:
                    self._count("status_dropped")
                    return
                if m.uav_id not in self._status and len(self._status) >= self._max_peers:
                    self._count("status_dropped")
                    return
                self._status[m.uav_id] = (m, now_s)
                self._count("status_accepted")
        except Exception:
            with self._lock:
                self._count("status_dropped")

    def latest_status(self) -> dict[int, tuple[StatusMessage, float]]:
        """Newest status of every neighbour, with its receive time [s, clock]."""
        with self._lock:
            return dict(self._status)

    # -- presence --------------------------------------------------------------------------

    def _on_presence_sample(self, sample: zenoh.Sample) -> None:
        try:
            parts = str(sample.key_expr).split("/")
            uid = parse_uav_chunk(parts[3]) if len(parts) == 4 else None
            alive = sample.kind == _PUT
            with self._cond:
                if uid is None:
                    self._count("presence_bad_key")
                    return
                if uid == self.uav_id:
                    return
                if alive:
                    self._alive.add(uid)
                else:
                    self._alive.discard(uid)
                    peer = self._peers.get(uid)
                    if peer is not None:
                        peer.last_seq = None  # a restarted peer may start again from seq 0
                self._count("presence_events")
                if len(self._presence) >= self._presence_queue_len:
                    self._count("presence_overflow")
                else:
                    self._presence.append((uid, alive))
                self._cond.notify_all()
        except Exception:
            with self._lock:
                self._count("presence_bad_key")

    def drain_presence(self) -> list[tuple[int, bool]]:
        """Presence events since the last call, oldest first: (uav_id, alive)."""
        if not self._presence:  # the per-cycle case; a deque's length is read atomically
            return []
        with self._lock:
            events = list(self._presence)
            self._presence.clear()
            return events

    def alive_peers(self) -> frozenset[int]:
        """UAV ids whose liveliness token is currently present (own id excluded)."""
        with self._lock:
            return frozenset(self._alive)

    def wait_for_peer(self, uav_id: int, alive: bool = True, timeout_s: float = 5.0) -> bool:
        """Block up to ``timeout_s`` until ``uav_id``'s token is present (or gone, alive=False)."""
        with self._cond:
            return self._cond.wait_for(lambda: (uav_id in self._alive) == alive, timeout_s)

    # -- commands --------------------------------------------------------------------------

    def _on_cmd_sample(self, sample: zenoh.Sample) -> None:
        try:
            if sample.kind != _PUT:
                return
            data = sample.payload.to_bytes()
            with self._lock:
                if len(data) > MAX_CMD_BYTES:
                    self._count("oversize_dropped")
                elif len(self._cmds) >= self._cmd_queue_len:
                    self._count("cmd_overflow")
                else:
                    self._cmds.append(data)
                    self._count("cmds_rx")
            self._cmd_event.set()
        except Exception:
            with self._lock:
                self._count("cmd_overflow")

    def wait_for_cmd(self, timeout_s: float) -> bool:
        """Block up to ``timeout_s`` for a command received since the last call; True if one came."""
        got = self._cmd_event.wait(max(0.0, timeout_s))
        self._cmd_event.clear()
        return got

    def drain_cmds(self) -> list[bytes]:
        """Commands received since the last call, oldest first (own commands excluded)."""
        if not self._cmds:
            return []
        with self._lock:
            cmds = list(self._cmds)
            self._cmds.clear()
            return cmds

    # -- formation -------------------------------------------------------------------------

    def serve_formation(self, data: bytes) -> None:
        """Publish the formation plan (opaque bytes, ≤ 1 MiB) and answer queries for it.

        The first call declares a queryable on ``swarm/<swarm>/formation`` served by a small
        thread of the bus; every call replaces the plan it answers with and puts it once for
        the subscribers already listening.
        """
        if len(data) > MAX_FORMATION_BYTES:
            raise ValueError(f"formation of {len(data)} bytes exceeds {MAX_FORMATION_BYTES}")
        session = self._require_session()
        with self._lock:
            self._formation = bytes(data)
        if self._queryable is None:
            queryable = session.declare_queryable(
                formation_key(self.swarm), zenoh.handlers.FifoChannel(16)
            )
            self._queryable = queryable
            thread = threading.Thread(
                target=self._serve_queries,
                args=(queryable.handler,),
                name=f"swarm-bus-formation-{self.swarm}",
                daemon=True,
            )
            self._serve_thread = thread
            thread.start()
        session.put(
            formation_key(self.swarm), bytes(data), congestion_control=zenoh.CongestionControl.BLOCK
        )

    def _serve_queries(self, handler: Any) -> None:
        key = formation_key(self.swarm)
        while True:
            try:
                query = handler.recv()
            except zenoh.ZError:
                return  # the queryable was undeclared: the channel is closed
            try:
                with query:
                    with self._lock:
                        data = self._formation
                        self._count("formation_queries")
                    if data is not None:
                        query.reply(key, data)
            except (zenoh.ZError, RuntimeError):
                continue

    def on_formation(self, callback: Callable[[bytes], None]) -> None:
        """Call ``callback(plan_bytes)`` for every formation plan put on the swarm.

        The callback runs on a Zenoh thread: it must return quickly and not call the bus
        (hand the bytes to a queue). Its exceptions are swallowed; oversize plans are dropped.
        """
        session = self._require_session()

        def _on_sample(sample: zenoh.Sample) -> None:
            try:
                if sample.kind != _PUT:
                    return
                data = sample.payload.to_bytes()
                with self._lock:
                    if len(data) > MAX_FORMATION_BYTES:
                        self._count("oversize_dropped")
                        return
                    self._count("formation_rx")
                callback(data)
            except Exception:
                return

        self._entities.append(session.declare_subscriber(formation_key(self.swarm), _on_sample))

    def get_formation(self, timeout_s: float = 2.0) -> bytes | None:
        """Ask the swarm's formation queryable for the plan; None if nobody answers in time."""
        session = self._require_session()
        if not (timeout_s > 0.0 and math.isfinite(timeout_s)):
            raise ValueError(f"timeout_s must be a positive number of seconds, got {timeout_s}")
        for reply in session.get(formation_key(self.swarm), timeout=timeout_s):
            ok = reply.ok
            if ok is None:
                continue
            data = ok.payload.to_bytes()
            if len(data) <= MAX_FORMATION_BYTES:
                return data
        return None
