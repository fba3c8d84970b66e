"""Server side of the MAVLink mission protocol as socket-free state machines.

`MissionProtocol.on_message(msg, now_s)` takes one decoded message and returns the messages
to send; `on_tick(now_s)` resends requests whose timeout expired and abandons transfers that
ran out of retries. Nothing here reads a clock or touches a socket: `now_s` is the caller's
time (the simulated time in `sim-autopilot`, so every timeout scales with the speed-up).

Behaviour follows the MAVLink mission protocol (mavlink.io/en/services/mission.html):
upload MISSION_COUNT -> MISSION_REQUEST_INT(seq) ... -> MISSION_ACK; download
MISSION_REQUEST_LIST -> MISSION_COUNT, then MISSION_ITEM_INT per request; MISSION_CLEAR_ALL
-> MISSION_ACK; MISSION_SET_CURRENT -> the vehicle's MISSION_CURRENT (or a STATUSTEXT on
failure). The spec's recommended timeouts are 1500 ms (default) and 250 ms (mission items)
with at most 5 retries. Unlike ArduPilot, an upload is atomic: the stored mission changes
only when the last item has been accepted, so a failed or abandoned upload leaves the old
mission in place (as the spec asks). The legacy MISSION_ITEM / MISSION_REQUEST pair is
accepted; a peer that uploads with MISSION_ITEM is asked with MISSION_REQUEST from then on,
and a MISSION_REQUEST is answered with MISSION_ITEM. Only mission_type MISSION (0) is stored.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum, IntEnum
from typing import Any, Protocol

from .mav import MAVLinkMessage, mavlink
from .mission import (
    MAX_MISSION_ITEMS,
    POSITION_FRAMES,
    MissionItem,
    MissionResult,
    validate_item,
)

INT32_MIN = -(2**31)
INT32_MAX = 2**31 - 1


class MissionType(IntEnum):
    """MAV_MISSION_TYPE values."""

    MISSION = 0
    FENCE = 1
    RALLY = 2
    ALL = 255


class TransferState(Enum):
    """What the mission endpoint is doing with one peer at the moment."""

    IDLE = "idle"
    RECEIVING = "receiving"  # an upload from a ground station is in progress
    SENDING = "sending"  # a download to a ground station is in progress


class MissionStore(Protocol):
    """What the protocol needs of the vehicle: read, replace, and pick the current item."""

    def mission_items(self) -> list[MissionItem]: ...

    def set_mission(self, items: Sequence[MissionItem]) -> None: ...

    def set_mission_current(self, seq: int) -> bool: ...


@dataclass(frozen=True)
class MissionTimeouts:
    """Timeouts in seconds of the caller's clock, and the retry limit (spec recommendations)."""

    default_s: float = 1.5
    item_s: float = 0.25
    max_retries: int = 5


@dataclass
class MissionCounters:
    """What happened, for SYS_STATUS / logs and for tests."""

    uploads_accepted: int = 0
    uploads_rejected: int = 0  # an item failed validation, or the count was refused
    uploads_timed_out: int = 0
    uploads_denied: int = 0  # another peer was already uploading
    requests_resent: int = 0
    items_out_of_sequence: int = 0
    items_unexpected: int = 0  # an item with no upload in progress
    downloads_started: int = 0
    items_sent: int = 0
    bad_requests: int = 0  # a download request for a seq that does not exist
    clears: int = 0


Peer = tuple[int, int]
"""(system id, component id) of the other end of a transfer."""


def item_from_message(msg: Any) -> tuple[MissionItem | None, MissionResult, str]:
    """Turn a MISSION_ITEM_INT or MISSION_ITEM into a MissionItem.

    For MISSION_ITEM in a global frame, x/y are degrees and become degE7 integers; in other
    frames they are rounded to integers. Returns (item, ACCEPTED, "") or (None, code, why).
    """
    x_raw, y_raw = msg.x, msg.y
    if msg.get_type() == "MISSION_ITEM":
        for v, code, name in (
            (x_raw, MissionResult.INVALID_PARAM5_X, "x"),
            (y_raw, MissionResult.INVALID_PARAM6_Y, "y"),
        ):
            if not math.isfinite(v):
                return None, code, f"item {msg.seq}: {name} is not finite"
        scale = 1e7 if msg.frame in POSITION_FRAMES else 1.0
        x, y = round(x_raw * scale), round(y_raw * scale)
        if not INT32_MIN <= x <= INT32_MAX:
            return None, MissionResult.INVALID_PARAM5_X, f"item {msg.seq}: x out of range"
        if not INT32_MIN <= y <= INT32_MAX:
            return None, MissionResult.INVALID_PARAM6_Y, f"item {msg.seq}: y out of range"
    else:
        x, y = int(x_raw), int(y_raw)
    item = MissionItem(
        seq=int(msg.seq),
        frame=int(msg.frame),
        command=int(msg.command),
        current=int(msg.current),
        autocontinue=int(msg.autocontinue),
        param1=float(msg.param1),
        param2=float(msg.param2),
        param3=float(msg.param3),
        param4=float(msg.param4),
        x=x,
        y=y,
        z=float(msg.z),
    )
    return item, MissionResult.ACCEPTED, ""


def item_to_message(item: MissionItem, peer: Peer, legacy: bool) -> MAVLinkMessage:
    """MISSION_ITEM_INT for `item` addressed to `peer` (MISSION_ITEM with degrees if legacy)."""
    if legacy:
        scale = 1e-7 if item.frame in POSITION_FRAMES else 1.0
        return mavlink.MAVLink_mission_item_message(
            peer[0], peer[1], item.seq, item.frame, item.command, item.current,
            item.autocontinue, item.param1, item.param2, item.param3, item.param4,
            item.x * scale, item.y * scale, item.z, MissionType.MISSION,
        )  # fmt: skip
    return mavlink.MAVLink_mission_item_int_message(
        peer[0], peer[1], item.seq, item.frame, item.command, item.current,
        item.autocontinue, item.param1, item.param2, item.param3, item.param4,
        item.x, item.y, item.z, MissionType.MISSION,
    )  # fmt: skip


def _ack(peer: Peer, result: int, mission_type: int = MissionType.MISSION) -> MAVLinkMessage:
    return mavlink.MAVLink_mission_ack_message(peer[0], peer[1], int(result), int(mission_type))


def _statustext(text: str, severity: int) -> MAVLinkMessage:
    return mavlink.MAVLink_statustext_message(severity, text[:50].encode(), 0, 0)


class UploadOutcome(Enum):
    IN_PROGRESS = "in_progress"
    COMPLETE = "complete"
    FAILED = "failed"


class MissionUpload:
    """One upload from one peer: asks for items in order, validates each, with retries.

    The items collected are handed out only on COMPLETE; nothing is stored before that.
    """

    def __init__(
        self,
        peer: Peer,
        count: int,
        now_s: float,
        timeouts: MissionTimeouts,
        legacy: bool = False,
    ) -> None:
        self.peer = peer
        self.count = count
        self.timeouts = timeouts
        self.legacy = legacy
        self.items: list[MissionItem] = []
        self.outcome = UploadOutcome.IN_PROGRESS
        self.result = MissionResult.ACCEPTED
        self.reason = ""
        self.retries = 0
        self.deadline_s = now_s + timeouts.item_s
        self.out_of_sequence = 0
        self.resent = 0

    @property
    def expected_seq(self) -> int:
        return len(self.items)

    def request(self) -> MAVLinkMessage:
        """The request for the next item (MISSION_REQUEST_INT, or MISSION_REQUEST if legacy)."""
        cls = (
            mavlink.MAVLink_mission_request_message
            if self.legacy
            else mavlink.MAVLink_mission_request_int_message
        )
        return cls(self.peer[0], self.peer[1], self.expected_seq, MissionType.MISSION)

    def on_item(self, msg: Any, now_s: float) -> list[MAVLinkMessage]:
        """Handle a MISSION_ITEM(_INT) from the uploading peer."""
        if self.outcome is not UploadOutcome.IN_PROGRESS:
            return []
        self.legacy = msg.get_type() == "MISSION_ITEM"
        seq = int(msg.seq)
        if seq != self.expected_seq:
            self.out_of_sequence += 1
            if seq < self.expected_seq:
                return []  # a duplicate of an item we already have: our retry crossed it
            self._rearm(now_s)
            return [self.request()]  # skipped ahead: ask again for the one we need
        item, code, why = item_from_message(msg)
        if item is not None:
            code, why = validate_item(item, self.count)
        if code is not MissionResult.ACCEPTED or item is None:
            self.outcome, self.result, self.reason = UploadOutcome.FAILED, code, why
            return [_ack(self.peer, code)]
        self.items.append(item)
        if len(self.items) == self.count:
            self.outcome = UploadOutcome.COMPLETE
            return [_ack(self.peer, MissionResult.ACCEPTED)]
        self.retries = 0
        self._rearm(now_s)
        return [self.request()]

    def on_tick(self, now_s: float) -> list[MAVLinkMessage]:
        """Resend the pending request if its timeout expired; give up after max_retries."""
        if self.outcome is not UploadOutcome.IN_PROGRESS or now_s < self.deadline_s:
            return []
        if self.retries >= self.timeouts.max_retries:
            self.outcome = UploadOutcome.FAILED
            self.result = MissionResult.OPERATION_CANCELLED
            self.reason = f"upload timed out waiting for item {self.expected_seq}"
            return [_ack(self.peer, MissionResult.OPERATION_CANCELLED)]
        self.retries += 1
        self.resent += 1
        self._rearm(now_s)
        return [self.request()]

    def _rearm(self, now_s: float) -> None:
        self.deadline_s = now_s + self.timeouts.item_s


class MissionDownload:
    """One download to one peer: a snapshot of the mission served on request.

    The snapshot taken at MISSION_REQUEST_LIST is what every item request is answered from,
    so an upload by someone else mid-download cannot mix two missions. It expires after the
    default timeout with no request from the peer, or on the peer's MISSION_ACK.
    """

    def __init__(
        self, peer: Peer, items: Sequence[MissionItem], now_s: float, timeouts: MissionTimeouts
    ) -> None:
        self.peer = peer
        self.items = list(items)
        self.timeouts = timeouts
        self.deadline_s = now_s + timeouts.default_s
        self.done = False

    def on_request(self, seq: int, legacy: bool, now_s: float) -> MAVLinkMessage | None:
        """The item for a MISSION_REQUEST(_INT), or None if seq is not in the snapshot."""
        self.deadline_s = now_s + self.timeouts.default_s
        if not 0 <= seq < len(self.items):
            return None
        return item_to_message(self.items[seq], self.peer, legacy)

    def expired(self, now_s: float) -> bool:
        return self.done or now_s >= self.deadline_s


class MissionProtocol:
    """The mission endpoint of one vehicle: uploads, downloads, clear and set-current.

    One upload at a time (a second peer starting one is answered MAV_MISSION_DENIED; the same
    peer sending MISSION_COUNT again restarts its upload); any number of downloads.
    """

    HANDLED = frozenset(
        {
            "MISSION_COUNT",
            "MISSION_ITEM",
            "MISSION_ITEM_INT",
            "MISSION_REQUEST_LIST",
            "MISSION_REQUEST",
            "MISSION_REQUEST_INT",
            "MISSION_ACK",
            "MISSION_CLEAR_ALL",
            "MISSION_SET_CURRENT",
        }
    )

    def __init__(self, store: MissionStore, timeouts: MissionTimeouts | None = None) -> None:
        self.store = store
        self.timeouts = timeouts if timeouts is not None else MissionTimeouts()
        self.upload: MissionUpload | None = None
        self.downloads: dict[Peer, MissionDownload] = {}
        self.counters = MissionCounters()
        self.last_error = ""

    def state(self, peer: Peer | None = None) -> TransferState:
        """RECEIVING if an upload is in progress (from `peer`, if given), SENDING if a
        download to `peer` (or to anyone) is open, else IDLE."""
        if self.upload is not None and (peer is None or self.upload.peer == peer):
            return TransferState.RECEIVING
        if (peer is None and self.downloads) or (peer is not None and peer in self.downloads):
            return TransferState.SENDING
        return TransferState.IDLE

    def on_message(self, msg: Any, now_s: float) -> list[MAVLinkMessage]:
        """Handle one mission-protocol message already addressed to this vehicle."""
        kind = msg.get_type()
        peer: Peer = (int(msg.get_srcSystem()), int(msg.get_srcComponent()))
        if kind == "MISSION_COUNT":
            return self._on_count(msg, peer, now_s)
        if kind in ("MISSION_ITEM", "MISSION_ITEM_INT"):
            return self._on_item(msg, peer, now_s)
        if kind == "MISSION_REQUEST_LIST":
            return self._on_request_list(msg, peer, now_s)
        if kind in ("MISSION_REQUEST", "MISSION_REQUEST_INT"):
            return self._on_request(msg, peer, now_s)
        if kind == "MISSION_ACK":
            dl = self.downloads.pop(peer, None)
            if dl is not None:
                dl.done = True
            return []
        if kind == "MISSION_CLEAR_ALL":
            return self._on_clear(msg, peer)
        if kind == "MISSION_SET_CURRENT":
            seq = int(msg.seq)
            if self.store.set_mission_current(seq):
                return []  # the vehicle reports the change as MISSION_CURRENT
            n = len(self.store.mission_items())
            return [_statustext(f"set current {seq} refused: mission has {n} items", 4)]
        return []

    def on_tick(self, now_s: float) -> list[MAVLinkMessage]:
        """Resend overdue upload requests, drop uploads out of retries and idle downloads."""
        out: list[MAVLinkMessage] = []
        up = self.upload
        if up is not None:
            before = up.resent
            out += up.on_tick(now_s)
            self.counters.requests_resent += up.resent - before
            if up.outcome is UploadOutcome.FAILED:
                self.counters.uploads_timed_out += 1
                self.last_error = up.reason
                self.upload = None
        for peer in [p for p, d in self.downloads.items() if d.expired(now_s)]:
            del self.downloads[peer]
        return out

    # --- handlers ---------------------------------------------------------------------------
    def _on_count(self, msg: Any, peer: Peer, now_s: float) -> list[MAVLinkMessage]:
        mtype = int(getattr(msg, "mission_type", 0))
        if mtype != MissionType.MISSION:
            self.counters.uploads_rejected += 1
            return [_ack(peer, MissionResult.UNSUPPORTED, mtype)]
        if self.upload is not None and self.upload.peer != peer:
            self.counters.uploads_denied += 1
            return [_ack(peer, MissionResult.DENIED)]
        count = int(msg.count)
        if count > MAX_MISSION_ITEMS:
            self.upload = None
            self.counters.uploads_rejected += 1
            self.last_error = f"mission of {count} items exceeds {MAX_MISSION_ITEMS}"
            return [_ack(peer, MissionResult.NO_SPACE)]
        if count == 0:  # the spec: uploading an empty mission is the same as clearing it
            self.upload = None
            self.store.set_mission([])
            self.counters.uploads_accepted += 1
            return [_ack(peer, MissionResult.ACCEPTED)]
        self.upload = MissionUpload(peer, count, now_s, self.timeouts)
        return [self.upload.request()]

    def _on_item(self, msg: Any, peer: Peer, now_s: float) -> list[MAVLinkMessage]:
        up = self.upload
        if int(getattr(msg, "mission_type", 0)) != MissionType.MISSION:
            self.counters.items_unexpected += 1
            return []
        if up is None or up.peer != peer:
            self.counters.items_unexpected += 1
            return []
        before = up.out_of_sequence
        out = up.on_item(msg, now_s)
        self.counters.items_out_of_sequence += up.out_of_sequence - before
        if up.outcome is UploadOutcome.COMPLETE:
            self.store.set_mission(up.items)
            self.counters.uploads_accepted += 1
            self.upload = None
        elif up.outcome is UploadOutcome.FAILED:
            self.counters.uploads_rejected += 1
            self.last_error = up.reason
            self.upload = None
            out.append(_statustext(f"mission rejected: {up.reason}", 4))
        return out

    def _on_request_list(self, msg: Any, peer: Peer, now_s: float) -> list[MAVLinkMessage]:
        mtype = int(getattr(msg, "mission_type", 0))
        if mtype != MissionType.MISSION:
            return [mavlink.MAVLink_mission_count_message(peer[0], peer[1], 0, mtype)]
        items = self.store.mission_items()
        self.counters.downloads_started += 1
        self.downloads[peer] = MissionDownload(peer, items, now_s, self.timeouts)
        return [mavlink.MAVLink_mission_count_message(peer[0], peer[1], len(items), mtype)]

    def _on_request(self, msg: Any, peer: Peer, now_s: float) -> list[MAVLinkMessage]:
        mtype = int(getattr(msg, "mission_type", 0))
        if mtype != MissionType.MISSION:
            self.counters.bad_requests += 1
            return [_ack(peer, MissionResult.UNSUPPORTED, mtype)]
        dl = self.downloads.get(peer)
        if dl is None:  # a request outside a listed download: serve the current mission
            dl = MissionDownload(peer, self.store.mission_items(), now_s, self.timeouts)
            self.downloads[peer] = dl
        legacy = msg.get_type() == "MISSION_REQUEST"
        reply = dl.on_request(int(msg.seq), legacy, now_s)
        if reply is None:
            self.counters.bad_requests += 1
            return [_ack(peer, MissionResult.INVALID_SEQUENCE)]
        self.counters.items_sent += 1
        return [reply]

    def _on_clear(self, msg: Any, peer: Peer) -> list[MAVLinkMessage]:
        mtype = int(getattr(msg, "mission_type", 0))
        out: list[MAVLinkMessage] = []
        if mtype in (MissionType.MISSION, MissionType.ALL):
            if self.upload is not None:
                if self.upload.peer != peer:
                    out.append(_ack(self.upload.peer, MissionResult.OPERATION_CANCELLED))
                self.upload = None
            self.store.set_mission([])
            self.counters.clears += 1
        # fence and rally plans are not stored, so clearing them trivially succeeds
        out.append(_ack(peer, MissionResult.ACCEPTED, mtype))
        return out
