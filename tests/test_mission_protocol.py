"""Mission protocol state machines with a fake store and a fake clock (no sockets)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import pytest
from mavlink_helpers import wire

from sim_autopilot.mav import mavlink
from sim_autopilot.mission import MissionItem, MissionResult
from sim_autopilot.mission_protocol import (
    MissionProtocol,
    MissionTimeouts,
    TransferState,
    item_from_message,
)

GCS = (255, 190)
OTHER = (254, 191)
LAT0, LON0 = -353632620, 1491652370


class FakeStore:
    def __init__(self) -> None:
        self.items: list[MissionItem] = []
        self.current = 0
        self.set_calls = 0

    def mission_items(self) -> list[MissionItem]:
        return list(self.items)

    def set_mission(self, items: Sequence[MissionItem]) -> None:
        self.items = list(items)
        self.set_calls += 1

    def set_mission_current(self, seq: int) -> bool:
        if not 1 <= seq < len(self.items):
            return False
        self.current = seq
        return True


def mission(n_waypoints: int, alt_m: float = 100.0) -> list[MissionItem]:
    home = MissionItem(seq=0, frame=0, command=16, current=1, x=LAT0, y=LON0, z=0.0)
    wps = [
        MissionItem(seq=i, frame=6, command=16, x=LAT0, y=LON0 + 30_000 * i, z=alt_m)
        for i in range(1, n_waypoints + 1)
    ]
    return [home, *wps]


def item_msg(it: MissionItem, src: tuple[int, int] = GCS) -> Any:
    return wire(
        mavlink.MAVLink_mission_item_int_message(
            1, 1, it.seq, it.frame, it.command, it.current, it.autocontinue,
            it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z, 0,
        ),
        src,
    )  # fmt: skip


def count_msg(n: int, src: tuple[int, int] = GCS, mission_type: int = 0) -> Any:
    return wire(mavlink.MAVLink_mission_count_message(1, 1, n, mission_type), src)


def types(out: Sequence[Any]) -> list[str]:
    return [m.get_type() for m in out]


def upload(proto: MissionProtocol, items: Sequence[MissionItem], t0: float = 0.0) -> Any:
    """Run a whole upload; returns the final MISSION_ACK."""
    out = proto.on_message(count_msg(len(items)), t0)
    for k, it in enumerate(items):
        assert types(out) == ["MISSION_REQUEST_INT"] and out[0].seq == k
        out = proto.on_message(item_msg(it), t0 + 0.01 * (k + 1))
    assert types(out) == ["MISSION_ACK"]
    return out[0]


def test_upload_stores_exact_items_and_acks_accepted() -> None:
    store = FakeStore()
    proto = MissionProtocol(store)
    items = mission(3)
    ack = upload(proto, items)
    assert ack.type == MissionResult.ACCEPTED
    assert (ack.target_system, ack.target_component) == GCS
    assert store.items == items
    assert store.set_calls == 1
    assert proto.state() is TransferState.IDLE
    assert proto.counters.uploads_accepted == 1


def test_requests_are_addressed_to_the_uploader() -> None:
    proto = MissionProtocol(FakeStore())
    (req,) = proto.on_message(count_msg(2), 0.0)
    assert (req.target_system, req.target_component, req.seq, req.mission_type) == (
        255,
        190,
        0,
        0,
    )


@pytest.mark.parametrize(
    ("bad", "code"),
    [
        (dict(command=31000), MissionResult.UNSUPPORTED),
        (dict(param1=math.nan), MissionResult.INVALID_PARAM1),
        (dict(x=950_000_000), MissionResult.INVALID_PARAM5_X),
        (dict(frame=1), MissionResult.UNSUPPORTED_FRAME),
        (dict(z=50_000.0), MissionResult.INVALID_PARAM7),
    ],
)
def test_bad_item_gets_its_code_and_old_mission_stays(bad: dict[str, Any], code: int) -> None:
    store = FakeStore()
    proto = MissionProtocol(store)
    old = mission(2)
    upload(proto, old)
    new = mission(3, alt_m=200.0)
    proto.on_message(count_msg(len(new)), 1.0)
    proto.on_message(item_msg(new[0]), 1.01)
    proto.on_message(item_msg(new[1]), 1.02)
    broken = MissionItem(**{**vars(new[2]), **bad})
    out = proto.on_message(item_msg(broken), 1.03)
    assert types(out) == ["MISSION_ACK", "STATUSTEXT"]
    assert out[0].type == code
    assert store.items == old
    assert proto.state() is TransferState.IDLE
    assert proto.counters.uploads_rejected == 1
    # the rest of the broken upload is ignored
    assert proto.on_message(item_msg(new[3]), 1.04) == []
    assert proto.counters.items_unexpected == 1


def test_request_is_resent_every_250ms_then_upload_cancelled() -> None:
    store = FakeStore()
    old = mission(1)
    store.items = list(old)
    proto = MissionProtocol(store)
    proto.on_message(count_msg(3), 10.0)
    assert proto.on_tick(10.249) == []
    resent_at = []
    t = 10.0
    while proto.state() is TransferState.RECEIVING and t < 20.0:
        t = round(t + 0.001, 6)
        out = proto.on_tick(t)
        if types(out) == ["MISSION_REQUEST_INT"]:
            assert out[0].seq == 0
            resent_at.append(t)
        elif out:
            assert types(out) == ["MISSION_ACK"]
            assert out[0].type == MissionResult.OPERATION_CANCELLED
            cancelled_at = t
    assert resent_at == pytest.approx([10.25, 10.5, 10.75, 11.0, 11.25])
    assert cancelled_at == pytest.approx(11.5)
    assert proto.counters.requests_resent == 5
    assert proto.counters.uploads_timed_out == 1
    assert store.items == old
    assert store.set_calls == 0


def test_progress_restarts_the_retry_budget() -> None:
    proto = MissionProtocol(FakeStore())
    items = mission(2)
    proto.on_message(count_msg(3), 0.0)
    for t in (0.25, 0.5, 0.75, 1.0):
        assert types(proto.on_tick(t)) == ["MISSION_REQUEST_INT"]
    (req,) = proto.on_message(item_msg(items[0]), 1.1)
    assert req.seq == 1
    assert proto.on_tick(1.34) == []
    for t in (1.35, 1.6, 1.85, 2.1, 2.35):
        out = proto.on_tick(t)
        assert types(out) == ["MISSION_REQUEST_INT"] and out[0].seq == 1
    assert types(proto.on_tick(2.6)) == ["MISSION_ACK"]


def test_custom_timeouts_are_honoured() -> None:
    proto = MissionProtocol(FakeStore(), MissionTimeouts(item_s=1.0, max_retries=1))
    proto.on_message(count_msg(2), 0.0)
    assert proto.on_tick(0.99) == []
    assert types(proto.on_tick(1.0)) == ["MISSION_REQUEST_INT"]
    assert types(proto.on_tick(2.0)) == ["MISSION_ACK"]


def test_duplicate_item_is_dropped_and_skipped_item_re_requests() -> None:
    store = FakeStore()
    proto = MissionProtocol(store)
    items = mission(3)
    proto.on_message(count_msg(4), 0.0)
    proto.on_message(item_msg(items[0]), 0.1)
    proto.on_message(item_msg(items[1]), 0.2)
    assert proto.on_message(item_msg(items[1]), 0.3) == []  # duplicate: our retry crossed it
    out = proto.on_message(item_msg(items[3]), 0.4)  # skipped ahead
    assert types(out) == ["MISSION_REQUEST_INT"] and out[0].seq == 2
    assert proto.counters.items_out_of_sequence == 2
    proto.on_message(item_msg(items[2]), 0.5)
    (ack,) = proto.on_message(item_msg(items[3]), 0.6)
    assert ack.type == MissionResult.ACCEPTED
    assert store.items == items


def test_legacy_mission_item_upload_converts_degrees_and_switches_requests() -> None:
    store = FakeStore()
    proto = MissionProtocol(store)
    proto.on_message(count_msg(2), 0.0)
    out: list[Any] = []
    for seq, (lat, lon, alt) in enumerate([(-35.363262, 149.165237, 0.0), (-35.36, 149.17, 120.0)]):
        msg = mavlink.MAVLink_mission_item_message(
            1, 1, seq, 3, 16, 0, 1, 0.0, 0.0, 0.0, 0.0, lat, lon, alt, 0
        )
        out = proto.on_message(wire(msg), 0.1 * (seq + 1))
        if seq == 0:
            assert types(out) == ["MISSION_REQUEST"]  # the peer spoke legacy: so do we
    assert types(out) == ["MISSION_ACK"] and out[0].type == MissionResult.ACCEPTED
    # MISSION_ITEM carries float32 degrees (about 1e-6 deg resolution at these magnitudes);
    # the stored integers are exactly those float32 values times 1e7, rounded
    f32 = [np.float32(v) for v in (-35.363262, 149.165237, -35.36, 149.17)]
    assert [(it.x, it.y, it.z) for it in store.items] == [
        (round(float(f32[0]) * 1e7), round(float(f32[1]) * 1e7), 0.0),
        (round(float(f32[2]) * 1e7), round(float(f32[3]) * 1e7), 120.0),
    ]
    assert abs(store.items[1].x - (-353600000)) < 20


def test_legacy_item_with_nan_latitude_is_invalid_param5() -> None:
    nan_item = mavlink.MAVLink_mission_item_message(
        1, 1, 0, 3, 16, 0, 1, 0.0, 0.0, 0.0, 0.0, math.nan, 149.0, 10.0, 0
    )
    item, code, why = item_from_message(wire(nan_item))
    assert item is None and code == MissionResult.INVALID_PARAM5_X and "x" in why


def test_download_returns_exact_items_and_rejects_bad_seq() -> None:
    store = FakeStore()
    items = mission(3)
    store.items = list(items)
    proto = MissionProtocol(store)
    (cnt,) = proto.on_message(wire(mavlink.MAVLink_mission_request_list_message(1, 1, 0)), 0.0)
    assert cnt.get_type() == "MISSION_COUNT" and cnt.count == 4
    assert proto.state(GCS) is TransferState.SENDING
    got = []
    for k in range(4):
        req = wire(mavlink.MAVLink_mission_request_int_message(1, 1, k, 0))
        (m,) = proto.on_message(req, 0.1 * k)
        assert m.get_type() == "MISSION_ITEM_INT"
        got.append(item_from_message(m)[0])
    assert got == items
    (nack,) = proto.on_message(wire(mavlink.MAVLink_mission_request_int_message(1, 1, 4, 0)), 0.5)
    assert nack.get_type() == "MISSION_ACK" and nack.type == MissionResult.INVALID_SEQUENCE
    assert proto.on_message(wire(mavlink.MAVLink_mission_ack_message(1, 1, 0, 0)), 0.6) == []
    assert proto.state(GCS) is TransferState.IDLE


def test_legacy_request_is_answered_with_mission_item_in_degrees() -> None:
    store = FakeStore()
    store.items = mission(1)
    proto = MissionProtocol(store)
    (m,) = proto.on_message(wire(mavlink.MAVLink_mission_request_message(1, 1, 1, 0)), 0.0)
    assert m.get_type() == "MISSION_ITEM"
    assert m.x == pytest.approx(-35.363262, abs=1e-6)
    assert m.y == pytest.approx(149.168237, abs=1e-6)


def test_download_serves_its_snapshot_while_someone_else_uploads() -> None:
    store = FakeStore()
    old = mission(2)
    store.items = list(old)
    proto = MissionProtocol(store)
    proto.on_message(wire(mavlink.MAVLink_mission_request_list_message(1, 1, 0)), 0.0)
    new = mission(2, alt_m=300.0)
    out = proto.on_message(count_msg(3, src=OTHER), 0.1)
    for it in new:
        out = proto.on_message(item_msg(it, src=OTHER), 0.2)
    assert out[0].type == MissionResult.ACCEPTED and store.items == new
    (m,) = proto.on_message(wire(mavlink.MAVLink_mission_request_int_message(1, 1, 2, 0)), 0.3)
    assert m.z == 100.0  # still the mission that was listed


def test_download_state_expires_after_default_timeout() -> None:
    proto = MissionProtocol(FakeStore())
    proto.on_message(wire(mavlink.MAVLink_mission_request_list_message(1, 1, 0)), 5.0)
    proto.on_tick(6.49)
    assert proto.state(GCS) is TransferState.SENDING
    proto.on_tick(6.5)
    assert proto.state(GCS) is TransferState.IDLE


def test_second_uploader_is_denied_and_first_continues() -> None:
    store = FakeStore()
    proto = MissionProtocol(store)
    items = mission(1)
    proto.on_message(count_msg(2), 0.0)
    (deny,) = proto.on_message(count_msg(5, src=OTHER), 0.05)
    assert deny.type == MissionResult.DENIED and deny.target_system == OTHER[0]
    proto.on_message(item_msg(items[0]), 0.1)
    (ack,) = proto.on_message(item_msg(items[1]), 0.2)
    assert ack.type == MissionResult.ACCEPTED and store.items == items
    assert proto.counters.uploads_denied == 1


def test_same_peer_count_again_restarts_upload() -> None:
    store = FakeStore()
    proto = MissionProtocol(store)
    items = mission(2)
    proto.on_message(count_msg(5), 0.0)
    proto.on_message(item_msg(items[0]), 0.1)
    (req,) = proto.on_message(count_msg(3), 0.2)
    assert req.seq == 0
    ack = upload(proto, items, t0=0.3)
    assert ack.type == MissionResult.ACCEPTED and len(store.items) == 3


def test_count_zero_clears_and_too_many_is_no_space() -> None:
    store = FakeStore()
    store.items = mission(2)
    proto = MissionProtocol(store)
    (ack,) = proto.on_message(count_msg(0), 0.0)
    assert ack.type == MissionResult.ACCEPTED and store.items == []
    store.items = mission(2)
    (ack,) = proto.on_message(count_msg(701), 0.0)
    assert ack.type == MissionResult.NO_SPACE and len(store.items) == 3


def test_fence_and_rally_are_empty_and_uploads_unsupported() -> None:
    store = FakeStore()
    store.items = mission(2)
    proto = MissionProtocol(store)
    for mtype in (1, 2):
        rl = wire(mavlink.MAVLink_mission_request_list_message(1, 1, mtype))
        (cnt,) = proto.on_message(rl, 0.0)
        assert (cnt.count, cnt.mission_type) == (0, mtype)
        (ack,) = proto.on_message(count_msg(3, mission_type=mtype), 0.0)
        assert (ack.type, ack.mission_type) == (MissionResult.UNSUPPORTED, mtype)
        clear = wire(mavlink.MAVLink_mission_clear_all_message(1, 1, mtype))
        (ack,) = proto.on_message(clear, 0.0)
        assert ack.type == MissionResult.ACCEPTED
    assert len(store.items) == 3


def test_clear_all_empties_mission_and_cancels_upload() -> None:
    store = FakeStore()
    store.items = mission(2)
    proto = MissionProtocol(store)
    proto.on_message(count_msg(4, src=OTHER), 0.0)
    out = proto.on_message(wire(mavlink.MAVLink_mission_clear_all_message(1, 1, 0)), 0.1)
    assert [(m.type, m.target_system) for m in out] == [
        (MissionResult.OPERATION_CANCELLED, OTHER[0]),
        (MissionResult.ACCEPTED, GCS[0]),
    ]
    assert store.items == [] and proto.state() is TransferState.IDLE


def test_set_current_ok_is_silent_and_bad_gets_statustext() -> None:
    store = FakeStore()
    store.items = mission(3)
    proto = MissionProtocol(store)
    assert proto.on_message(wire(mavlink.MAVLink_mission_set_current_message(1, 1, 2)), 0.0) == []
    assert store.current == 2
    out = proto.on_message(wire(mavlink.MAVLink_mission_set_current_message(1, 1, 9)), 0.0)
    assert types(out) == ["STATUSTEXT"] and b"9" in out[0].text.encode()
    assert store.current == 2
