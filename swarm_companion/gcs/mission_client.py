"""Ground-station side of the MAVLink mission protocol: socket-free transfers and a thin driver.

`UploadTransfer`, `DownloadTransfer` and `ClearTransfer` are state machines with no I/O and no
clock: `start(now_s)`, `on_message(msg, now_s)` and `on_tick(now_s)` each return the MAVLink
messages to send; `now_s` is whatever clock the caller uses (wall time in `swarm-gcs`, a fake
clock in tests). They end in DONE or FAILED with a `TransferOutcome` saying why.

Flows (mavlink.io/en/services/mission.html):
  upload:   MISSION_COUNT -> the vehicle asks MISSION_REQUEST_INT(seq) (or the legacy
            MISSION_REQUEST) -> we answer MISSION_ITEM_INT (MISSION_ITEM) -> ... -> MISSION_ACK;
  download: MISSION_REQUEST_LIST -> MISSION_COUNT -> MISSION_REQUEST_INT(seq) each ->
            MISSION_ITEM_INT -> we end with MISSION_ACK(ACCEPTED);
  clear:    MISSION_CLEAR_ALL -> MISSION_ACK.
Timeouts are the spec's: 1.5 s for a reply to COUNT / REQUEST_LIST / CLEAR_ALL and for the
vehicle's next request during an upload, 0.25 s per item during a download, each message
resent at most 5 times before the transfer fails. Only mission_type MISSION (0) is handled.

`MissionClient` drives a transfer over a pymavlink `mavutil` connection (ground station ids
255 / 190 by default) with the wall clock, and waits for the vehicle's HEARTBEAT first.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

from swarm_companion.mav import mavlink

from .mission_file import POSITION_FRAMES, Mission, MissionItem

MISSION_TYPE_MISSION = 0
MAV_MISSION_ACCEPTED = 0
MAV_MISSION_OPERATION_CANCELLED = 15
GCS_SYSTEM_ID = 255
GCS_COMPONENT_ID = 190  # MAV_COMP_ID_MISSIONPLANNER
AUTOPILOT_COMPONENT_ID = 1


class TransferKind(Enum):
    UPLOAD = "upload"
    DOWNLOAD = "download"
    CLEAR = "clear"


class TransferState(Enum):
    """Where a transfer is; DONE and FAILED are terminal."""

    NOT_STARTED = "not_started"
    WAIT_REQUEST = "wait_request"  # upload: waiting for the vehicle's next request or its ACK
    WAIT_COUNT = "wait_count"  # download: REQUEST_LIST sent
    WAIT_ITEM = "wait_item"  # download: REQUEST_INT sent
    WAIT_ACK = "wait_ack"  # clear: CLEAR_ALL sent
    DONE = "done"
    FAILED = "failed"


class FailureKind(Enum):
    """Why a transfer failed."""

    TIMEOUT = "timeout"  # no answer after all retries (or the driver's overall deadline)
    REJECTED = "rejected"  # the vehicle answered MISSION_ACK with an error code
    PROTOCOL = "protocol"  # the vehicle broke the protocol (e.g. accepted before the last item)


@dataclass(frozen=True)
class TransferTimeouts:
    """Seconds of the caller's clock, and how many times one message is resent."""

    default_s: float = 1.5
    item_s: float = 0.25
    max_retries: int = 5

    def __post_init__(self) -> None:
        for name in ("default_s", "item_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"TransferTimeouts.{name} must be > 0 s, got {v}")
        if self.max_retries < 0:
            raise ValueError(f"TransferTimeouts.max_retries must be >= 0, got {self.max_retries}")


@dataclass(frozen=True)
class LinkIds:
    """MAVLink ids of the two ends: ours (the ground station) and the vehicle's autopilot."""

    target_system: int = 1
    target_component: int = AUTOPILOT_COMPONENT_ID  # 0 = any component of target_system
    own_system: int = GCS_SYSTEM_ID
    own_component: int = GCS_COMPONENT_ID


@dataclass(frozen=True)
class TransferOutcome:
    """How a transfer ended (or where it is, if not terminal)."""

    kind: TransferKind
    state: TransferState
    failure: FailureKind | None = None
    result_code: int | None = None  # MAV_MISSION_RESULT of a rejecting MISSION_ACK
    reason: str = ""
    items: tuple[MissionItem, ...] | None = None  # downloads: what the vehicle holds
    retries: int = 0  # messages resent after a timeout, over the whole transfer
    ignored: int = 0  # messages that did not fit the transfer (stale, other sender, bad seq)

    @property
    def ok(self) -> bool:
        return self.state is TransferState.DONE


def result_name(code: int) -> str:
    """'MAV_MISSION_INVALID_PARAM7 (12)' for a MAV_MISSION_RESULT code."""
    entry = mavlink.enums.get("MAV_MISSION_RESULT", {}).get(code)
    name = entry.name if entry is not None else "unknown result"
    return f"{name} ({code})"


def item_to_message(item: MissionItem, ids: LinkIds, legacy: bool = False) -> Any:
    """MISSION_ITEM_INT for `item` addressed to the vehicle (MISSION_ITEM in degrees if legacy)."""
    if legacy:
        scale = 1e-7 if item.frame in POSITION_FRAMES else 1.0
        return mavlink.MAVLink_mission_item_message(
            ids.target_system, ids.target_component, item.seq, item.frame, item.command,
            item.current, item.autocontinue, item.param1, item.param2, item.param3,
            item.param4, item.lat_dege7 * scale, item.lon_dege7 * scale, item.alt_m,
            MISSION_TYPE_MISSION,
        )  # fmt: skip
    return mavlink.MAVLink_mission_item_int_message(
        ids.target_system, ids.target_component, item.seq, item.frame, item.command,
        item.current, item.autocontinue, item.param1, item.param2, item.param3, item.param4,
        item.lat_dege7, item.lon_dege7, item.alt_m, MISSION_TYPE_MISSION,
    )  # fmt: skip


def item_from_message(msg: Any) -> MissionItem | None:
    """A MissionItem from MISSION_ITEM_INT or MISSION_ITEM (degrees -> degE7 in global frames);
    None if the legacy x/y are not finite or do not fit degE7."""
    x, y = msg.x, msg.y
    if msg.get_type() == "MISSION_ITEM":
        if not (math.isfinite(x) and math.isfinite(y)):
            return None
        scale = 1e7 if msg.frame in POSITION_FRAMES else 1.0
        x, y = round(x * scale), round(y * scale)
        if not (-(2**31) <= x < 2**31 and -(2**31) <= y < 2**31):
            return None
    return MissionItem(
        seq=int(msg.seq),
        command=int(msg.command),
        frame=int(msg.frame),
        param1=float(msg.param1),
        param2=float(msg.param2),
        param3=float(msg.param3),
        param4=float(msg.param4),
        lat_dege7=int(x),
        lon_dege7=int(y),
        alt_m=float(msg.z),
        current=int(msg.current),
        autocontinue=int(msg.autocontinue),
    )


@dataclass
class _Progress:
    state: TransferState = TransferState.NOT_STARTED
    deadline_s: float = math.inf
    retries: int = 0  # resends of the message now awaiting an answer
    retries_total: int = 0
    ignored: int = 0
    last_sent: list[Any] = field(default_factory=list)
    failure: FailureKind | None = None
    result_code: int | None = None
    reason: str = ""


class _Transfer:
    """What the three transfers share: addressing, filtering, resend-on-timeout, outcome."""

    kind: TransferKind
    _HANDLED: frozenset[str] = frozenset()

    def __init__(self, ids: LinkIds, timeouts: TransferTimeouts) -> None:
        self.ids = ids
        self.timeouts = timeouts
        self._p = _Progress()

    # --- public -----------------------------------------------------------------------
    @property
    def state(self) -> TransferState:
        return self._p.state

    @property
    def terminal(self) -> bool:
        return self._p.state in (TransferState.DONE, TransferState.FAILED)

    @property
    def deadline_s(self) -> float:
        """When on_tick next has work to do (inf when terminal or not started)."""
        return math.inf if self.terminal else self._p.deadline_s

    def start(self, now_s: float) -> list[Any]:
        """The first message(s); call once."""
        if self._p.state is not TransferState.NOT_STARTED:
            raise RuntimeError(f"{self.kind.value} transfer already started")
        return self._start(now_s)

    def on_message(self, msg: Any, now_s: float) -> list[Any]:
        """Handle one received message; anything not for this transfer is ignored (counted)."""
        if self.terminal or self._p.state is TransferState.NOT_STARTED:
            return []
        kind = msg.get_type()
        if kind not in self._HANDLED:
            return []
        if not self._from_vehicle(msg) or int(getattr(msg, "mission_type", 0)) != 0:
            self._p.ignored += 1
            return []
        if kind == "MISSION_ACK":
            return self._on_ack(int(msg.type), now_s)
        return self._on(msg, kind, now_s)

    def on_tick(self, now_s: float) -> list[Any]:
        """Resend the pending message if its answer is overdue; fail after max_retries."""
        p = self._p
        if self.terminal or p.state is TransferState.NOT_STARTED or now_s < p.deadline_s:
            return []
        if p.retries >= self.timeouts.max_retries:
            self._fail(FailureKind.TIMEOUT, self._timeout_reason())
            return [self._ack(MAV_MISSION_OPERATION_CANCELLED)]
        p.retries += 1
        p.retries_total += 1
        p.deadline_s = now_s + self._wait_s()
        return list(p.last_sent)

    def abort(self, reason: str) -> list[Any]:
        """Give up now (the driver's overall deadline); tells the vehicle the transfer is off."""
        if self.terminal:
            return []
        started = self._p.state is not TransferState.NOT_STARTED
        self._fail(FailureKind.TIMEOUT, reason)
        return [self._ack(MAV_MISSION_OPERATION_CANCELLED)] if started else []

    def outcome(self) -> TransferOutcome:
        p = self._p
        return TransferOutcome(
            kind=self.kind,
            state=p.state,
            failure=p.failure,
            result_code=p.result_code,
            reason=p.reason,
            items=self._items(),
            retries=p.retries_total,
            ignored=p.ignored,
        )

    # --- for subclasses -----------------------------------------------------------------
    def _start(self, now_s: float) -> list[Any]:
        raise NotImplementedError

    def _on(self, msg: Any, kind: str, now_s: float) -> list[Any]:
        return []

    def _on_ack(self, code: int, now_s: float) -> list[Any]:
        if code == MAV_MISSION_ACCEPTED:
            self._p.ignored += 1
            return []
        self._fail(
            FailureKind.REJECTED,
            f"vehicle refused the {self.kind.value}: {result_name(code)}",
            code,
        )
        return []

    def _wait_s(self) -> float:
        return self.timeouts.default_s

    def _timeout_reason(self) -> str:
        return f"no answer after {self.timeouts.max_retries} retries"

    def _items(self) -> tuple[MissionItem, ...] | None:
        return None

    def _send(
        self, msgs: list[Any], state: TransferState, now_s: float, progress: bool
    ) -> list[Any]:
        """Send msgs, remember them for resending, arm the timeout (retries reset on progress)."""
        p = self._p
        p.state = state
        p.last_sent = msgs
        if progress:
            p.retries = 0
        p.deadline_s = now_s + self._wait_s()
        return list(msgs)

    def _done(self) -> None:
        self._p.state = TransferState.DONE

    def _fail(self, failure: FailureKind, reason: str, code: int | None = None) -> None:
        p = self._p
        p.state, p.failure, p.reason, p.result_code = TransferState.FAILED, failure, reason, code

    def _ack(self, code: int) -> Any:
        return mavlink.MAVLink_mission_ack_message(
            self.ids.target_system, self.ids.target_component, code, MISSION_TYPE_MISSION
        )

    def _from_vehicle(self, msg: Any) -> bool:
        ids = self.ids
        if msg.get_srcSystem() != ids.target_system:
            return False
        if ids.target_component not in (0, msg.get_srcComponent()):
            return False
        tsys = getattr(msg, "target_system", 0)
        tcomp = getattr(msg, "target_component", 0)
        return tsys in (0, ids.own_system) and tcomp in (0, ids.own_component)


class UploadTransfer(_Transfer):
    """Send `items` (seq 0 = home) to the vehicle; DONE when it answers MISSION_ACK(ACCEPTED)
    after being given the last item."""

    kind = TransferKind.UPLOAD
    _HANDLED = frozenset({"MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"})

    def __init__(
        self,
        items: Mission | Sequence[MissionItem],
        ids: LinkIds | None = None,
        timeouts: TransferTimeouts | None = None,
    ) -> None:
        super().__init__(ids or LinkIds(), timeouts or TransferTimeouts())
        self.items = tuple(items.items if isinstance(items, Mission) else items)
        for i, it in enumerate(self.items):
            if it.seq != i:
                raise ValueError(f"upload item at index {i} has seq {it.seq}")
        self.highest_sent = -1  # highest seq given to the vehicle so far
        self.requests = 0

    def _start(self, now_s: float) -> list[Any]:
        count = mavlink.MAVLink_mission_count_message(
            self.ids.target_system, self.ids.target_component, len(self.items), MISSION_TYPE_MISSION
        )
        return self._send([count], TransferState.WAIT_REQUEST, now_s, progress=True)

    def _on(self, msg: Any, kind: str, now_s: float) -> list[Any]:
        seq = int(msg.seq)
        if not 0 <= seq < len(self.items):
            self._p.ignored += 1  # e.g. a stale request from an earlier transfer
            return []
        self.requests += 1
        progress = seq > self.highest_sent
        self.highest_sent = max(self.highest_sent, seq)
        reply = item_to_message(self.items[seq], self.ids, legacy=kind == "MISSION_REQUEST")
        return self._send([reply], TransferState.WAIT_REQUEST, now_s, progress)

    def _on_ack(self, code: int, now_s: float) -> list[Any]:
        n = len(self.items)
        if code != MAV_MISSION_ACCEPTED:
            at = f" at item {self.highest_sent}" if self.highest_sent >= 0 else ""
            self._fail(
                FailureKind.REJECTED,
                f"vehicle rejected the mission{at}: {result_name(code)}",
                code,
            )
        elif n == 0 or self.highest_sent == n - 1:
            self._done()
        elif self.highest_sent < 0:
            self._p.ignored += 1  # an ACK left over from an earlier exchange: keep waiting
        else:
            self._fail(
                FailureKind.PROTOCOL,
                f"vehicle accepted the mission after only {self.highest_sent + 1} of {n} items",
            )
        return []

    def _timeout_reason(self) -> str:
        r = self.timeouts.max_retries
        if self.highest_sent < 0:
            return f"no MISSION_REQUEST answering MISSION_COUNT after {r} retries"
        nxt = self.highest_sent + 1
        wanted = "MISSION_ACK" if nxt == len(self.items) else f"request for item {nxt}"
        return f"no {wanted} after sending item {self.highest_sent} ({r} retries)"


class DownloadTransfer(_Transfer):
    """Read the vehicle's mission; DONE with `outcome().items` once every item arrived."""

    kind = TransferKind.DOWNLOAD
    _HANDLED = frozenset({"MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_ACK"})

    def __init__(
        self, ids: LinkIds | None = None, timeouts: TransferTimeouts | None = None
    ) -> None:
        super().__init__(ids or LinkIds(), timeouts or TransferTimeouts())
        self.count: int | None = None
        self.received: list[MissionItem] = []

    def _start(self, now_s: float) -> list[Any]:
        req = mavlink.MAVLink_mission_request_list_message(
            self.ids.target_system, self.ids.target_component, MISSION_TYPE_MISSION
        )
        return self._send([req], TransferState.WAIT_COUNT, now_s, progress=True)

    def _wait_s(self) -> float:
        return self.timeouts.item_s if self.count else self.timeouts.default_s

    def _request(self, now_s: float) -> list[Any]:
        req = mavlink.MAVLink_mission_request_int_message(
            self.ids.target_system,
            self.ids.target_component,
            len(self.received),
            MISSION_TYPE_MISSION,
        )
        return self._send([req], TransferState.WAIT_ITEM, now_s, progress=True)

    def _on(self, msg: Any, kind: str, now_s: float) -> list[Any]:
        p = self._p
        if kind == "MISSION_COUNT":
            if p.state is not TransferState.WAIT_COUNT:
                p.ignored += 1  # a second answer to a resent REQUEST_LIST
                return []
            self.count = int(msg.count)
            if self.count == 0:
                self._done()
                return [self._ack(MAV_MISSION_ACCEPTED)]
            return self._request(now_s)
        if p.state is not TransferState.WAIT_ITEM or int(msg.seq) != len(self.received):
            p.ignored += 1  # a duplicate or an item we did not ask for yet
            return []
        item = item_from_message(msg)
        if item is None:
            self._fail(FailureKind.PROTOCOL, f"item {int(msg.seq)}: position is not finite")
            return [self._ack(mavlink.MAV_MISSION_ERROR)]
        self.received.append(item)
        if len(self.received) == self.count:
            self._done()
            return [self._ack(MAV_MISSION_ACCEPTED)]
        return self._request(now_s)

    def _timeout_reason(self) -> str:
        r = self.timeouts.max_retries
        if self.count is None:
            return f"no MISSION_COUNT answering MISSION_REQUEST_LIST after {r} retries"
        return f"no item {len(self.received)} of {self.count} after {r} retries"

    def _items(self) -> tuple[MissionItem, ...] | None:
        return tuple(self.received) if self._p.state is TransferState.DONE else None


class ClearTransfer(_Transfer):
    """Delete the vehicle's mission; DONE on MISSION_ACK(ACCEPTED)."""

    kind = TransferKind.CLEAR
    _HANDLED = frozenset({"MISSION_ACK"})

    def __init__(
        self, ids: LinkIds | None = None, timeouts: TransferTimeouts | None = None
    ) -> None:
        super().__init__(ids or LinkIds(), timeouts or TransferTimeouts())

    def _start(self, now_s: float) -> list[Any]:
        msg = mavlink.MAVLink_mission_clear_all_message(
            self.ids.target_system, self.ids.target_component, MISSION_TYPE_MISSION
        )
        return self._send([msg], TransferState.WAIT_ACK, now_s, progress=True)

    def _on_ack(self, code: int, now_s: float) -> list[Any]:
        if code == MAV_MISSION_ACCEPTED:
            self._done()
            return []
        return super()._on_ack(code, now_s)

    def _timeout_reason(self) -> str:
        return (
            f"no MISSION_ACK answering MISSION_CLEAR_ALL after {self.timeouts.max_retries} retries"
        )


Transfer = UploadTransfer | DownloadTransfer | ClearTransfer


# --- the blocking driver --------------------------------------------------------------------


class MissionClient:
    """Runs transfers over a pymavlink connection (anything with .mav.send and .recv_match).

    The connection's own source ids should be the ground station's (255 / 190): open it
    with `open_connection`. Time is `clock()` (monotonic wall time by default).
    """

    HEARTBEAT_PERIOD_S = 1.0

    def __init__(
        self,
        conn: Any,
        ids: LinkIds | None = None,
        timeouts: TransferTimeouts | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.conn = conn
        self.ids = ids or LinkIds()
        self.timeouts = timeouts or TransferTimeouts()
        self.clock = clock
        self._next_heartbeat_s = -math.inf
        self.vehicle_texts: list[str] = []  # STATUSTEXTs from the vehicle during transfers

    def _heartbeat(self, now_s: float) -> None:
        """Our GCS HEARTBEAT at 1 Hz: also how a udpout peer learns our address."""
        if now_s >= self._next_heartbeat_s:
            self._next_heartbeat_s = now_s + self.HEARTBEAT_PERIOD_S
            self.conn.mav.heartbeat_send(
                mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE
            )

    def wait_vehicle(self, timeout_s: float) -> bool:
        """Wait (at most timeout_s) to hear the target system; True if it spoke.

        Any message from it counts (a HEARTBEAT comes only once a second); meanwhile our own
        HEARTBEAT goes out once a second so that a vehicle that waits for us learns our address.
        """
        end = self.clock() + timeout_s
        while True:
            now = self.clock()
            if now >= end:
                return False
            self._heartbeat(now)
            wait = max(1e-3, min(end, self._next_heartbeat_s) - now)
            msg = self.conn.recv_match(blocking=True, timeout=wait)
            if (
                msg is not None
                and msg.get_type() != "BAD_DATA"
                and msg.get_srcSystem() == self.ids.target_system
            ):
                return True

    def run(self, transfer: Transfer, timeout_s: float) -> TransferOutcome:
        """Run one transfer to its end, or abort it after timeout_s."""
        end = self.clock() + timeout_s
        self._send(transfer.start(self.clock()))
        while not transfer.terminal:
            now = self.clock()
            if now >= end:
                self._send(transfer.abort(f"gave up after {timeout_s:g} s"))
                break
            self._heartbeat(now)
            wait = max(1e-3, min(transfer.deadline_s, end, self._next_heartbeat_s) - now)
            msg = self.conn.recv_match(blocking=True, timeout=wait)
            now = self.clock()
            if msg is not None:
                self._note(msg)
                self._send(transfer.on_message(msg, now))
            self._send(transfer.on_tick(now))
        out = transfer.outcome()
        if out.failure is FailureKind.REJECTED:
            out = self._with_vehicle_text(out)
        return out

    def upload(self, mission: Mission | Sequence[MissionItem], timeout_s: float) -> TransferOutcome:
        return self.run(UploadTransfer(mission, self.ids, self.timeouts), timeout_s)

    def download(self, timeout_s: float) -> TransferOutcome:
        return self.run(DownloadTransfer(self.ids, self.timeouts), timeout_s)

    def clear(self, timeout_s: float) -> TransferOutcome:
        return self.run(ClearTransfer(self.ids, self.timeouts), timeout_s)

    def _send(self, msgs: list[Any]) -> None:
        for m in msgs:
            self.conn.mav.send(m)

    def _note(self, msg: Any) -> None:
        if msg.get_type() == "STATUSTEXT" and msg.get_srcSystem() == self.ids.target_system:
            text = msg.text
            if isinstance(text, bytes):
                text = text.decode("utf-8", "replace")
            self.vehicle_texts.append(str(text).rstrip("\x00"))

    def _with_vehicle_text(self, out: TransferOutcome, wait_s: float = 0.3) -> TransferOutcome:
        """Append the vehicle's explanation (a STATUSTEXT sent right after its NACK), if any
        arrives within wait_s."""
        start = len(self.vehicle_texts)
        end = self.clock() + wait_s
        while len(self.vehicle_texts) == start:
            left = end - self.clock()
            if left <= 0:
                return out
            msg = self.conn.recv_match(type="STATUSTEXT", blocking=True, timeout=left)
            if msg is not None:
                self._note(msg)
        text = self.vehicle_texts[-1]
        return TransferOutcome(
            kind=out.kind,
            state=out.state,
            failure=out.failure,
            result_code=out.result_code,
            reason=f"{out.reason} (vehicle says: {text})",
            items=out.items,
            retries=out.retries,
            ignored=out.ignored,
        )


def open_connection(
    conn: str,
    baud: int = 57600,
    own_system: int = GCS_SYSTEM_ID,
    own_component: int = GCS_COMPONENT_ID,
) -> Any:
    """A pymavlink connection for `conn` (udpin:/udpout:/tcp:/serial device) with our ids."""
    from swarm_companion.mav import mavutil

    return mavutil.mavlink_connection(
        conn, baud=baud, source_system=own_system, source_component=own_component
    )
