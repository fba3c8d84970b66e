"""Mission transfers: the state machines on a fake clock, and the driver against a real sim-autopilot."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from swarm_companion.gcs.mission_client import (
    ClearTransfer,
    DownloadTransfer,
    FailureKind,
    LinkIds,
    MissionClient,
    TransferState,
    TransferTimeouts,
    UploadTransfer,
    item_to_message,
    open_connection,
)
from swarm_companion.gcs.mission_file import (
    Mission,
    load_mission,
    mission_differences,
    paper_mission,
)
from swarm_companion.mav import mavlink

MISSIONS = Path(__file__).resolve().parents[1] / "mission_files" / "missions"
SQUARE = load_mission(MISSIONS / "square_4wp.waypoints")  # 7 items
IDS = LinkIds()
_parser = mavlink.MAVLink(None, 0, 0)


def wire(msg: Any, src: tuple[int, int] = (1, 1)) -> Any:
    """msg as it arrives from system/component `src`: packed and parsed back."""
    packed = msg.pack(mavlink.MAVLink(None, *src))
    (out,) = _parser.parse_buffer(packed)
    return out


def request(seq: int, src: tuple[int, int] = (1, 1), target: int = 255) -> Any:
    return wire(mavlink.MAVLink_mission_request_int_message(target, 190, seq, 0), src)


def ack(code: int, src: tuple[int, int] = (1, 1)) -> Any:
    return wire(mavlink.MAVLink_mission_ack_message(255, 190, code, 0), src)


def kinds(msgs: list[Any]) -> list[str]:
    return [m.get_type() for m in msgs]


# --- upload -----------------------------------------------------------------------------------


def test_upload_happy_path() -> None:
    up = UploadTransfer(SQUARE)
    (count,) = up.start(0.0)
    assert (count.get_type(), count.count, count.target_system, count.target_component) == (
        "MISSION_COUNT",
        7,
        1,
        1,
    )
    for seq in range(7):
        (item,) = up.on_message(request(seq), 0.01 * seq)
        assert item.get_type() == "MISSION_ITEM_INT"
        src = SQUARE.items[seq]
        assert (item.seq, item.command, item.frame, item.x, item.y) == (
            seq,
            src.command,
            src.frame,
            src.lat_dege7,
            src.lon_dege7,
        )
        assert item.z == pytest.approx(src.alt_m, abs=1e-3)
    assert up.state is TransferState.WAIT_REQUEST
    assert up.on_message(ack(0), 0.1) == []
    out = up.outcome()
    assert out.ok and out.retries == 0 and out.ignored == 0 and out.failure is None


def test_upload_lost_count_is_resent_at_1500_ms() -> None:
    up = UploadTransfer(SQUARE)
    up.start(10.0)
    assert up.on_tick(11.499) == []
    assert kinds(up.on_tick(11.5)) == ["MISSION_COUNT"]
    assert up.deadline_s == pytest.approx(13.0)
    up.on_message(request(0), 11.6)
    assert up.outcome().retries == 1


def test_upload_lost_item_request_is_retried() -> None:
    up = UploadTransfer(SQUARE)
    up.start(0.0)
    up.on_message(request(0), 0.1)  # item 0 sent; the vehicle's request for item 1 is lost
    (again,) = up.on_tick(1.6)  # 1.5 s later: resend item 0, the last thing sent
    assert (again.get_type(), again.seq) == ("MISSION_ITEM_INT", 0)
    (dup,) = up.on_message(request(0), 1.61)  # the vehicle asks for 0 again: answered again
    assert dup.seq == 0
    for seq in range(1, 7):
        (item,) = up.on_message(request(seq), 1.7)
        assert item.seq == seq
    up.on_message(ack(0), 1.8)
    out = up.outcome()
    assert out.ok and out.retries == 1


def test_upload_lost_ack_then_vehicle_acks_again() -> None:
    up = UploadTransfer(SQUARE)
    up.start(0.0)
    for seq in range(7):
        up.on_message(request(seq), 0.1)
    (last,) = up.on_tick(1.6)  # the ACK never came: the last item goes again
    assert last.seq == 6
    assert up.state is TransferState.WAIT_REQUEST
    up.on_message(ack(0), 1.65)  # the vehicle answers the duplicate with its ACK
    assert up.outcome().ok and up.outcome().retries == 1


def test_upload_nack_reports_error_code_and_item() -> None:
    up = UploadTransfer(SQUARE)
    up.start(0.0)
    up.on_message(request(0), 0.1)
    up.on_message(request(1), 0.2)
    up.on_message(ack(12), 0.3)  # MAV_MISSION_INVALID_PARAM7
    out = up.outcome()
    assert (out.state, out.failure, out.result_code) == (
        TransferState.FAILED,
        FailureKind.REJECTED,
        12,
    )
    assert out.reason == "vehicle rejected the mission at item 1: MAV_MISSION_INVALID_PARAM7 (12)"
    assert up.on_tick(100.0) == [] and up.on_message(request(2), 100.0) == []


def test_upload_times_out_after_five_retries() -> None:
    up = UploadTransfer(SQUARE)
    up.start(0.0)
    sent = []
    t = 0.0
    while not up.terminal and t < 60.0:
        t = round(t + 0.05, 2)
        sent += up.on_tick(t)
    assert kinds(sent) == ["MISSION_COUNT"] * 5 + ["MISSION_ACK"]
    assert sent[-1].type == 15  # MAV_MISSION_OPERATION_CANCELLED tells the vehicle
    assert t == pytest.approx(6 * 1.5)
    out = up.outcome()
    assert (out.failure, out.retries) == (FailureKind.TIMEOUT, 5)
    assert out.reason == "no MISSION_REQUEST answering MISSION_COUNT after 5 retries"


def test_upload_retry_budget_resets_on_progress() -> None:
    up = UploadTransfer(SQUARE, timeouts=TransferTimeouts(max_retries=2))
    up.start(0.0)
    up.on_tick(1.5)
    up.on_tick(3.0)  # two retries used
    up.on_message(request(0), 3.1)  # progress: a fresh budget for the next wait
    up.on_tick(4.6)
    up.on_tick(6.1)
    assert not up.terminal
    up.on_tick(7.6)
    out = up.outcome()
    assert out.failure is FailureKind.TIMEOUT and out.retries == 4
    assert out.reason == "no request for item 1 after sending item 0 (2 retries)"


def test_upload_ignores_other_senders_and_stale_messages() -> None:
    up = UploadTransfer(SQUARE)
    up.start(0.0)
    assert up.on_message(request(0, src=(2, 1)), 0.1) == []  # another vehicle
    assert up.on_message(request(0, target=254), 0.1) == []  # for another ground station
    assert up.on_message(request(9), 0.1) == []  # no item 9
    assert up.on_message(ack(0), 0.1) == []  # an ACK before any request: left over
    assert up.outcome().ignored == 4 and up.state is TransferState.WAIT_REQUEST


def test_upload_premature_accept_is_a_protocol_error() -> None:
    up = UploadTransfer(SQUARE)
    up.start(0.0)
    up.on_message(request(0), 0.1)
    up.on_message(request(1), 0.1)
    up.on_message(ack(0), 0.2)
    out = up.outcome()
    assert out.failure is FailureKind.PROTOCOL
    assert out.reason == "vehicle accepted the mission after only 2 of 7 items"


def test_upload_answers_legacy_request_with_mission_item_in_degrees() -> None:
    up = UploadTransfer(SQUARE)
    up.start(0.0)
    (item,) = up.on_message(wire(mavlink.MAVLink_mission_request_message(255, 190, 2, 0)), 0.1)
    assert item.get_type() == "MISSION_ITEM"
    assert item.x == pytest.approx(SQUARE.items[2].lat_deg, abs=1e-6)
    assert item.y == pytest.approx(SQUARE.items[2].lon_deg, abs=1e-5)


# --- download ----------------------------------------------------------------------------------


def vehicle_item(seq: int, legacy: bool = False) -> Any:
    return wire(
        item_to_message(SQUARE.items[seq], LinkIds(target_system=255, target_component=190), legacy)
    )


def count(n: int) -> Any:
    return wire(mavlink.MAVLink_mission_count_message(255, 190, n, 0))


def test_download_happy_path_with_a_legacy_item() -> None:
    dl = DownloadTransfer()
    assert kinds(dl.start(0.0)) == ["MISSION_REQUEST_LIST"]
    (req,) = dl.on_message(count(7), 0.1)
    assert (req.get_type(), req.seq) == ("MISSION_REQUEST_INT", 0)
    for seq in range(7):
        out = dl.on_message(vehicle_item(seq, legacy=seq == 3), 0.1 + 0.01 * seq)
        if seq < 6:
            assert [(m.get_type(), m.seq) for m in out] == [("MISSION_REQUEST_INT", seq + 1)]
    assert kinds(out) == ["MISSION_ACK"] and out[0].type == 0
    res = dl.outcome()
    assert res.ok and res.items is not None
    assert (
        mission_differences(SQUARE.items[:3] + SQUARE.items[4:], res.items[:3] + res.items[4:])
        == []
    )
    # the legacy item carries degrees as float32: 2^-16 deg steps at 149 deg, about 0.8 m
    got, want = res.items[3], SQUARE.items[3]
    assert abs(got.lat_dege7 - want.lat_dege7) <= 20
    assert abs(got.lon_dege7 - want.lon_dege7) <= 80
    assert (got.command, got.frame, got.alt_m) == (want.command, want.frame, want.alt_m)


def test_download_empty_mission() -> None:
    dl = DownloadTransfer()
    dl.start(0.0)
    out = dl.on_message(count(0), 0.1)
    assert kinds(out) == ["MISSION_ACK"]
    assert dl.outcome().ok and dl.outcome().items == ()


def test_download_lost_item_retried_every_250_ms_then_fails() -> None:
    dl = DownloadTransfer()
    dl.start(0.0)
    dl.on_message(count(7), 0.0)
    dl.on_message(vehicle_item(0), 0.05)  # asks for item 1 at t = 0.05
    assert dl.on_tick(0.29) == []
    (again,) = dl.on_tick(0.30)
    assert (again.get_type(), again.seq) == ("MISSION_REQUEST_INT", 1)
    assert dl.on_message(vehicle_item(0), 0.31) == []  # a duplicate of item 0: ignored
    t, sent = 0.30, []
    while not dl.terminal:
        t = round(t + 0.01, 2)
        sent += dl.on_tick(t)
    assert kinds(sent) == ["MISSION_REQUEST_INT"] * 4 + ["MISSION_ACK"]
    assert t == pytest.approx(0.30 + 5 * 0.25)
    out = dl.outcome()
    assert (out.failure, out.retries, out.ignored, out.items) == (FailureKind.TIMEOUT, 5, 1, None)
    assert out.reason == "no item 1 of 7 after 5 retries"


def test_download_duplicate_count_after_resent_request_list() -> None:
    dl = DownloadTransfer()
    dl.start(0.0)
    assert kinds(dl.on_tick(1.5)) == ["MISSION_REQUEST_LIST"]
    dl.on_message(count(7), 1.51)
    assert dl.on_message(count(7), 1.52) == []  # the answer to the first REQUEST_LIST
    assert dl.state is TransferState.WAIT_ITEM and dl.outcome().ignored == 1


def test_download_nack() -> None:
    dl = DownloadTransfer()
    dl.start(0.0)
    dl.on_message(count(7), 0.0)
    dl.on_message(ack(13), 0.1)  # MAV_MISSION_INVALID_SEQUENCE
    out = dl.outcome()
    assert (out.failure, out.result_code) == (FailureKind.REJECTED, 13)
    assert out.reason == "vehicle refused the download: MAV_MISSION_INVALID_SEQUENCE (13)"


# --- clear -------------------------------------------------------------------------------------


def test_clear_lost_ack_is_retried() -> None:
    cl = ClearTransfer()
    assert kinds(cl.start(0.0)) == ["MISSION_CLEAR_ALL"]
    assert kinds(cl.on_tick(1.5)) == ["MISSION_CLEAR_ALL"]
    cl.on_message(ack(0), 1.6)
    assert cl.outcome().ok and cl.outcome().retries == 1


def test_clear_denied() -> None:
    cl = ClearTransfer()
    cl.start(0.0)
    cl.on_message(ack(14), 0.1)
    out = cl.outcome()
    assert (out.failure, out.result_code) == (FailureKind.REJECTED, 14)
    assert "MAV_MISSION_DENIED (14)" in out.reason


def test_abort_and_start_twice() -> None:
    cl = ClearTransfer()
    assert cl.abort("stop") == []  # never started: nothing to tell the vehicle
    up = UploadTransfer(SQUARE)
    up.start(0.0)
    with pytest.raises(RuntimeError, match="already started"):
        up.start(0.0)
    (cancel,) = up.abort("gave up after 3 s")
    assert (cancel.get_type(), cancel.type) == ("MISSION_ACK", 15)
    assert up.outcome().reason == "gave up after 3 s"


def test_bad_timeouts_and_items() -> None:
    with pytest.raises(ValueError, match="item_s must be > 0"):
        TransferTimeouts(item_s=0.0)
    with pytest.raises(ValueError, match="upload item at index 1 has seq 2"):
        UploadTransfer([SQUARE.items[0], SQUARE.items[2]])


# --- the driver against a real sim-autopilot -----------------------------------------------------


@pytest.fixture
def sim(free_udp_port: Callable[[], int], tmp_path: Path) -> Iterator[int]:
    """A sim-autopilot (system 1) on a free port at speedup 10; yields the port."""
    port = free_udp_port()
    with open(tmp_path / "sim.log", "wb") as log:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "sim_autopilot.cli",
                "--mavlink",
                f"udpin:127.0.0.1:{port}",
                "--speedup",
                "10",
            ],
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        try:
            yield port
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10)


@pytest.fixture
def client(sim: int) -> Iterator[MissionClient]:
    conn = open_connection(f"udpout:127.0.0.1:{sim}")
    try:
        c = MissionClient(conn)
        assert c.wait_vehicle(30.0), "sim-autopilot did not answer within 30 s"
        yield c
    finally:
        conn.close()


@pytest.mark.process
def test_upload_then_download_equals(client: MissionClient) -> None:
    for mission in (SQUARE, paper_mission("helical")):
        up = client.upload(mission, 10.0)
        assert up.ok, up.reason
        down = client.download(10.0)
        assert down.ok and down.items is not None
        assert len(down.items) == len(mission)
        assert mission_differences(mission, down.items, include_home=True) == []


@pytest.mark.process
def test_clear_leaves_no_items(client: MissionClient) -> None:
    assert client.upload(SQUARE, 10.0).ok
    assert client.clear(10.0).ok
    down = client.download(10.0)
    assert down.ok and down.items == ()


@pytest.mark.process
def test_bad_item_gets_the_vehicles_code_and_old_mission_stays(client: MissionClient) -> None:
    assert client.upload(SQUARE, 10.0).ok
    bad = list(paper_mission("straight_east").items)
    bad[2] = dataclasses.replace(bad[2], alt_m=30000.0)  # above the autopilot's 20 km limit
    out = client.upload(Mission(tuple(bad)), 10.0)
    assert (out.state, out.failure, out.result_code) == (
        TransferState.FAILED,
        FailureKind.REJECTED,
        12,
    )
    assert out.reason.startswith(
        "vehicle rejected the mission at item 2: MAV_MISSION_INVALID_PARAM7 (12)"
    )
    assert "vehicle says: mission rejected: item 2: altitude" in out.reason
    down = client.download(10.0)
    assert down.ok and down.items is not None
    assert mission_differences(SQUARE, down.items) == []


def test_wait_vehicle_times_out_without_a_vehicle(free_udp_port: Callable[[], int]) -> None:
    now = [0.0]

    def clock() -> float:
        return now[0]

    class Silent:
        """A connection on which nothing arrives; each wait advances the fake clock."""

        def __init__(self) -> None:
            self.sent: list[str] = []
            self.mav = self

        def heartbeat_send(self, *args: Any) -> None:
            self.sent.append("HEARTBEAT")

        def recv_match(self, blocking: bool = True, timeout: float = 0.0, **kw: Any) -> None:
            now[0] += timeout

    conn = Silent()
    assert MissionClient(conn, clock=clock).wait_vehicle(3.5) is False
    assert now[0] == pytest.approx(3.5)
    assert conn.sent == ["HEARTBEAT"] * 4  # at 0, 1, 2 and 3 s
