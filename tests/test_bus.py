"""SwarmBus over loopback Zenoh: exact counts, drops by reason, presence, formation, cmd, echo.

Every test opens its own sessions on free TCP ports with multicast scouting off, waits on
events with bounded timeouts, and closes everything in ``with`` blocks.
"""

from __future__ import annotations

import io
import math
import queue
import re
import struct
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st_
from numpy.testing import assert_allclose

from swarm_companion.bus import BusError, DropReason, SwarmBus, parse_uav_chunk, state_key
from swarm_companion.echo import EchoCursor, format_state_line, run_echo
from swarm_companion.state import (
    HealthFlags,
    PayloadReason,
    Role,
    StatusMessage,
    VehicleState,
    encode_state,
    encode_status,
)
from swarm_companion.zenoh_config import load_config, make_config

pytestmark = pytest.mark.timeout(60)

DEPLOY = Path(__file__).resolve().parents[1] / "deploy" / "zenoh"
WAIT_S = 5.0


def st(uav_id: int, seq: int, **kw: object) -> VehicleState:
    fields: dict[str, object] = dict(
        uav_id=uav_id,
        seq=seq,
        time_s=10.0 + 0.02 * seq,
        lat_deg=47.3977419 + 1e-6 * seq,
        lon_deg=8.5455938,
        alt_m=500.0,
        vel_ned_mps=(20.0, 0.0, -0.5),
        q_body_to_ned=(1.0, 0.0, 0.0, 0.0),
        omega_body_radps=(0.0, 0.0, 0.0),
        airspeed_mps=20.5,
        armed=True,
        mode=10,
        role=Role.LEADER,
    )
    fields.update(kw)
    return VehicleState(**fields)  # type: ignore[arg-type]


def put(raw: zenoh.Session, key: str, data: bytes) -> None:
    """A raw put that waits for queue space instead of dropping, so bursts arrive whole."""
    raw.put(key, data, congestion_control=zenoh.CongestionControl.BLOCK)


def put_until_seen(raw: zenoh.Session, bus: SwarmBus, uav_id: int, first_seq: int) -> int:
    """Put states of ``uav_id`` with rising seq from a raw session until ``bus`` holds one.

    Waits on the bus's update event, at most WAIT_S. Returns the last seq put.
    """
    seq = first_seq
    deadline = time.monotonic() + WAIT_S
    while True:
        put(raw, state_key("t", uav_id), encode_state(st(uav_id, seq)))
        if bus.wait_for_update(0.05) and uav_id in bus.latest():
            return seq
        assert time.monotonic() < deadline, f"uav {uav_id}'s states never reached the bus"
        seq += 1


def wait_until(pred: Callable[[], bool], bus: SwarmBus, timeout_s: float = WAIT_S) -> bool:
    """Wait on the bus's update event until ``pred()`` holds or the timeout runs out."""
    deadline = time.monotonic() + timeout_s
    while not pred():
        left = deadline - time.monotonic()
        if left <= 0.0:
            return False
        bus.wait_for_update(min(left, 0.2))
    return True


@pytest.fixture
def endpoint(free_tcp_port: Callable[[], int]) -> str:
    return f"tcp/127.0.0.1:{free_tcp_port()}"


@pytest.fixture
def endpoint_b(free_tcp_port: Callable[[], int]) -> str:
    """Where bus B listens, for raw injector sessions: one direct link, so puts stay in order."""
    return f"tcp/127.0.0.1:{free_tcp_port()}"


@pytest.fixture
def pair(endpoint: str, endpoint_b: str) -> Iterator[tuple[SwarmBus, SwarmBus]]:
    """Bus of uav 1 (listening) and bus of uav 2 (connecting to it), each seeing the other."""
    with (
        SwarmBus("t", 1, make_config(listen=[endpoint])) as a,
        SwarmBus("t", 2, make_config(listen=[endpoint_b], connect=[endpoint])) as b,
    ):
        assert a.wait_for_peer(2, timeout_s=WAIT_S)
        assert b.wait_for_peer(1, timeout_s=WAIT_S)
        yield a, b


@pytest.fixture
def injector(
    pair: tuple[SwarmBus, SwarmBus], endpoint_b: str
) -> Iterator[tuple[zenoh.Session, Callable[[], None]]]:
    """A raw Zenoh session that can put any bytes, and a barrier: after ``sync()`` returns, B
    has processed everything the injector put before it (same link, same priority, in order)."""
    _, b = pair
    with zenoh.open(make_config(connect=[endpoint_b])) as raw:
        seq = [0]

        def probe_seen(first: int) -> bool:
            snap = b.latest()
            return 200 in snap and snap[200][0].seq >= first

        def sync() -> None:
            # uav 200 is a probe: once B holds one of the probes sent now, it has processed
            # everything put before them (one link, one priority: delivery is in order)
            first = seq[0]
            deadline = time.monotonic() + WAIT_S
            while not probe_seen(first):
                assert time.monotonic() < deadline, "injector: B never saw the probe"
                put(raw, state_key("t", 200), encode_state(st(200, seq[0])))
                seq[0] += 1
                b.wait_for_update(0.05)

        sync()
        yield raw, sync


# ---- states --------------------------------------------------------------------------------


def test_hundred_states_arrive_all_in_order_and_latest_is_the_last(
    pair: tuple[SwarmBus, SwarmBus],
) -> None:
    a, b = pair
    # Paced like the daemon (the next state after the previous one landed), not a burst: the
    # state publisher uses CongestionControl.DROP, so a burst faster than the link may lose
    # states at the sender by design (a latest-value stream must not stall the 50 Hz loop).
    # The receive side has no ring: every state is decoded in the callback, none is dropped.
    for seq in range(100):
        assert a.publish_state(st(1, seq))

        def landed(s: int = seq) -> bool:
            return b.counters().states_accepted == s + 1

        assert wait_until(landed, b)
    c = b.counters()
    assert c.states_accepted == 100
    assert c.states_dropped == 0
    assert a.counters().states_tx == 100
    snap = b.latest()
    assert set(snap) == {1}
    state, rx_time_s = snap[1]
    assert state.seq == 99
    assert_allclose(state.lat_deg, 47.3977419 + 99e-6, rtol=0, atol=1e-12)
    assert abs(rx_time_s - time.monotonic()) < WAIT_S
    assert a.latest() == {}  # own states are never delivered back


def test_wake_on_lets_only_the_given_neighbours_end_the_wait(
    pair: tuple[SwarmBus, SwarmBus],
    injector: tuple[zenoh.Session, Callable[[], None]],
) -> None:
    a, b = pair
    raw, sync = injector
    b.wake_on([1])
    b.wait_for_update(0.0)  # clear what the fixtures' states released
    accepted = b.counters().states_accepted
    put(raw, state_key("t", 7), encode_state(st(7, 0)))
    sync()  # (its probe states, from UAV 200, wake nobody either)
    assert b.latest()[7][0].seq == 0  # accepted and kept ...
    assert b.counters().states_accepted >= accepted + 2  # UAV 7's state and a probe
    assert b.wait_for_update(0.0) is False  # ... but it released no waiter
    assert a.publish_state(st(1, 0))
    assert b.wait_for_update(WAIT_S) is True  # the frontal UAV's state does
    assert b.wait_for_update(0.0) is False  # once
    b.wake_on(None)  # every neighbour again
    put(raw, state_key("t", 7), encode_state(st(7, 1)))
    assert b.wait_for_update(WAIT_S) is True
    assert b.latest()[7][0].seq == 1
    b.wake_on(())  # nobody (a leader): only deadlines end the wait
    b.wait_for_update(0.0)
    put(raw, state_key("t", 7), encode_state(st(7, 2)))
    sync()
    assert b.latest()[7][0].seq == 2
    assert b.wait_for_update(0.0) is False


def test_receive_time_comes_from_the_clock_passed_in(endpoint: str) -> None:
    fake_now = [1234.5]
    with (
        SwarmBus("t", 1, make_config(listen=[endpoint])) as a,
        SwarmBus("t", 2, make_config(connect=[endpoint]), clock=lambda: fake_now[0]) as b,
    ):
        assert a.wait_for_peer(2, timeout_s=WAIT_S)
        a.publish_state(st(1, 0))
        assert wait_until(lambda: 1 in b.latest(), b)
        assert b.latest()[1][1] == 1234.5


def test_wait_for_update_times_out_without_data(pair: tuple[SwarmBus, SwarmBus]) -> None:
    _, b = pair
    b.wait_for_update(0.0)
    t0 = time.monotonic()
    assert b.wait_for_update(0.05) is False
    assert 0.04 <= time.monotonic() - t0 < 1.0


def test_malformed_payloads_are_counted_by_reason_and_never_crash(
    pair: tuple[SwarmBus, SwarmBus],
    injector: tuple[zenoh.Session, Callable[[], None]],
) -> None:
    _, b = pair
    raw, sync = injector
    good = encode_state(st(7, 1000))
    key7 = state_key("t", 7)

    def patched(offset: int, fmt: str, *values: object) -> bytes:
        buf = bytearray(good)
        struct.pack_into(fmt, buf, offset, *values)
        return bytes(buf)

    bad: list[tuple[str, bytes, int]] = [
        (key7, b"", 1),
        (key7, b"SW", 1),
        (key7, b"XX" + good[2:], 2),
        (key7, patched(2, "<B", 2), 3),
        (key7, encode_status(StatusMessage(7, 0, 1.0)), 1),
        (key7, good + b"\x00\x00", 1),
        (key7, patched(4, "<H", 0), 1),
        (key7, patched(20, "<d", math.nan), 2),
        (key7, patched(44, "<f", math.inf), 1),
        (key7, patched(20, "<d", 91.0), 1),
        (key7, patched(52, "<4f", 0.5, 0.0, 0.0, 0.0), 1),
        (key7, encode_state(st(8, 5)), 2),  # key says 7, payload says 8
        ("t/not/a/state", good, 1),  # another key entirely: never reaches the bus
        ("swarm/t/uav/007/state", good, 1),
        ("swarm/t/uav/abc/state", good, 1),
        ("swarm/t/uav/0/state", good, 1),
        (state_key("t", 2), encode_state(st(2, 1)), 1),  # B's own id from elsewhere
    ]
    for key, data, times in bad:
        for _ in range(times):
            put(raw, key, data)
    put(raw, key7, good)  # accepted
    put(raw, key7, good)  # duplicate
    put(raw, key7, encode_state(st(7, 999)))  # older
    put(raw, key7, encode_state(st(7, 1001)))  # accepted
    sync()

    c = b.counters()
    assert c.payload_errors == {
        PayloadReason.TOO_SHORT: 2,
        PayloadReason.BAD_MAGIC: 2,
        PayloadReason.WRONG_VERSION: 3,
        PayloadReason.WRONG_KIND: 1,
        PayloadReason.BAD_LENGTH: 1,
        PayloadReason.BAD_ID: 1,
        PayloadReason.NON_FINITE: 3,
        PayloadReason.IMPOSSIBLE: 2,
        PayloadReason.BAD_FIELD: 0,
    }
    assert c.drops == {
        DropReason.BAD_KEY: 3,
        DropReason.KEY_MISMATCH: 2,
        DropReason.DUPLICATE_SEQ: 1,
        DropReason.OLD_SEQ: 1,
        DropReason.SEQ_JUMP: 0,
        DropReason.IMPLAUSIBLE: 0,
        DropReason.TOO_MANY_PEERS: 0,
        DropReason.CALLBACK_ERROR: 0,
    }
    assert c.states_dropped == 15 + 7
    assert c.own_id_seen == 1
    snap = b.latest()
    assert snap[7][0].seq == 1001
    assert set(snap) == {7, 200}


class _FakeSample:
    """Stands in for zenoh.Sample when feeding the receive callback directly (no network)."""

    kind = zenoh.SampleKind.PUT

    def __init__(self, key: str, data: bytes) -> None:
        self.key_expr = key
        self._data = data
        self.payload = self

    def to_bytes(self) -> bytes:
        return self._data


_VALID = encode_state(st(5, 1))


@settings(max_examples=400, deadline=None)
@given(
    st_.lists(
        st_.tuples(
            st_.sampled_from(["5", "6", "2", "05", "x", "70000"]),
            st_.one_of(
                st_.binary(max_size=120),
                st_.builds(
                    lambda i, b: _VALID[:i] + b + _VALID[i + len(b) :],
                    st_.integers(0, 87),
                    st_.binary(min_size=1, max_size=4),
                ),
            ),
        ),
        max_size=40,
    )
)
def test_every_fed_payload_is_accepted_or_counted_exactly_once(
    feed: list[tuple[str, bytes]],
) -> None:
    bus = SwarmBus("t", 2, clock=lambda: 0.0)  # never opened: the callback alone
    for chunk, data in feed:
        bus._on_state_sample(_FakeSample(f"swarm/t/uav/{chunk}/state", data))  # type: ignore[arg-type]
    c = bus.counters()
    assert c.drops[DropReason.CALLBACK_ERROR] == 0
    assert c.states_accepted + c.states_dropped + c.own_id_seen == len(feed)


def test_restarted_peer_is_resynchronised_after_a_run_of_old_seqs(endpoint_b: str) -> None:
    with (
        SwarmBus("t", 2, make_config(listen=[endpoint_b]), seq_resync_after=5) as b,
        zenoh.open(make_config(connect=[endpoint_b])) as raw,
    ):
        key = state_key("t", 9)
        put_until_seen(raw, b, 9, 50_000)  # rising seq: no warm-up put counts as stale
        for seq in range(5):  # a peer that restarted at seq 0 without its token going away
            put(raw, key, encode_state(st(9, seq)))
        put(raw, key, encode_state(st(9, 5)))
        assert wait_until(lambda: b.latest()[9][0].seq == 5, b)
        c = b.counters()
        assert c.drops[DropReason.OLD_SEQ] == 4
        assert c.seq_resyncs == 1


def test_a_spoofed_state_ahead_or_away_is_dropped_and_cannot_lock_out_the_genuine_stream(
    endpoint_b: str,
) -> None:
    """Each spoof is newer than the genuine stream's last state, and put just before the
    genuine stream's next one: each is dropped by its reason, every genuine state taken."""
    with (
        SwarmBus("t", 2, make_config(listen=[endpoint_b])) as b,
        zenoh.open(make_config(connect=[endpoint_b])) as raw,
    ):
        key = state_key("t", 9)
        g = put_until_seen(raw, b, 9, 100)
        accepted0 = b.counters().states_accepted
        spoofs: list[Callable[[int], VehicleState]] = [
            lambda n: st(9, n + 1_000_000),  # its sequence a million ahead
            lambda n: st(9, n, lat_deg=47.45),  # 5.8 km away at once
            lambda n: st(9, n, alt_m=2000.0),  # 1500 m up at once
            lambda n: st(9, n, vel_ned_mps=(80.0, 0.0, 0.0)),  # 60 m/s faster at once
            lambda n: st(9, n, time_s=1e6),  # its clock days ahead
        ]
        for spoof in spoofs:
            put(raw, key, encode_state(spoof(g + 1)))
            g += 1
            put(raw, key, encode_state(st(9, g)))
        assert wait_until(lambda: b.latest()[9][0].seq == g, b)
        c = b.counters()
        assert c.states_accepted - accepted0 == len(spoofs)  # every genuine state
        assert (c.drops[DropReason.SEQ_JUMP], c.drops[DropReason.IMPLAUSIBLE]) == (1, 4)
        assert (c.drops[DropReason.OLD_SEQ], c.drops[DropReason.DUPLICATE_SEQ]) == (0, 0)
        assert c.seq_resyncs == 0


def test_a_stream_that_alone_goes_on_from_elsewhere_is_taken_after_the_resync_run(
    endpoint_b: str,
) -> None:
    with (
        SwarmBus("t", 2, make_config(listen=[endpoint_b]), seq_resync_after=5) as b,
        zenoh.open(make_config(connect=[endpoint_b])) as raw,
    ):
        g = put_until_seen(raw, b, 9, 100)
        for n in range(g + 1, g + 7):  # 5.8 km north, consecutive: its first four refused
            put(raw, state_key("t", 9), encode_state(st(9, n, lat_deg=47.45 + 1e-6 * n)))
        assert wait_until(lambda: b.latest()[9][0].seq == g + 6, b)
        c = b.counters()
        assert (c.drops[DropReason.IMPLAUSIBLE], c.seq_resyncs) == (4, 1)


def test_peer_table_is_bounded(endpoint: str, endpoint_b: str) -> None:
    with (
        SwarmBus("t", 1, make_config(listen=[endpoint])) as a,
        SwarmBus("t", 2, make_config(listen=[endpoint_b], connect=[endpoint]), max_peers=2) as b,
    ):
        assert a.wait_for_peer(2, timeout_s=WAIT_S)
        a.publish_state(st(1, 0))
        assert wait_until(lambda: 1 in b.latest(), b)
        with zenoh.open(make_config(connect=[endpoint_b])) as raw:
            last = put_until_seen(raw, b, 3, 0)
            put(raw, state_key("t", 4), encode_state(st(4, 0)))
            put(raw, state_key("t", 3), encode_state(st(3, last + 40)))
            assert wait_until(lambda: b.latest()[3][0].seq == last + 40, b)
        assert set(b.latest()) == {1, 3}
        assert b.counters().drops[DropReason.TOO_MANY_PEERS] == 1


def test_publish_rejects_invalid_own_state_without_raising(pair: tuple[SwarmBus, SwarmBus]) -> None:
    a, _ = pair
    assert a.publish_state(st(1, 0, vel_ned_mps=(math.nan, 0.0, 0.0))) is False
    assert a.publish_state(st(1, 1, lat_deg=95.0)) is False
    c = a.counters()
    assert (c.tx_rejected, c.states_tx) == (2, 0)
    with pytest.raises(ValueError, match="state of uav 5 published on the bus of uav 1"):
        a.publish_state(st(5, 0))


def test_status_round_trip(pair: tuple[SwarmBus, SwarmBus]) -> None:
    a, b = pair
    m = StatusMessage(
        uav_id=2,
        seq=4,
        time_s=12.5,
        role=Role.FOLLOWER,
        frontal_id=1,
        slot_error_m=2.5,
        mode=15,
        health=HealthFlags.MAVLINK_OK | HealthFlags.SETPOINTS_ACTIVE,
        states_rx=600,
        states_dropped=2,
        setpoints_tx=599,
        peers_alive=1,
    )
    assert b.publish_status(m)
    deadline = time.monotonic() + WAIT_S
    while 2 not in a.latest_status():
        assert time.monotonic() < deadline
        a.wait_for_update(0.02)
    got, _ = a.latest_status()[2]
    assert got == m
    assert a.counters().status_accepted == 1


# ---- presence ------------------------------------------------------------------------------


def test_presence_history_alive_then_gone_within_bound(endpoint: str) -> None:
    with SwarmBus("t", 1, make_config(listen=[endpoint])) as a:
        with SwarmBus("t", 2, make_config(connect=[endpoint])) as b:
            # B opened after A: history=True reports the token that was already there
            assert b.wait_for_peer(1, timeout_s=WAIT_S)
            assert b.drain_presence() == [(1, True)]
            assert a.wait_for_peer(2, timeout_s=WAIT_S)
            assert a.alive_peers() == frozenset({2})
            t0 = time.monotonic()
        assert a.wait_for_peer(2, alive=False, timeout_s=WAIT_S)
        gone_after_s = time.monotonic() - t0
        assert gone_after_s < 1.0
        assert a.drain_presence() == [(2, True), (2, False)]
        assert a.drain_presence() == []
        assert a.alive_peers() == frozenset()


def _deliver(sender: SwarmBus, receiver: SwarmBus, state: VehicleState) -> None:
    """Publish ``state`` until ``receiver`` holds it: the state stream drops rather than
    queues when its link is busy (2 runs of 25 lost one of three states on a loaded
    machine), and a state that never arrived may be sent again without being a duplicate."""

    def arrived() -> bool:
        snap = receiver.latest()
        return state.uav_id in snap and snap[state.uav_id][0].seq == state.seq

    for _ in range(5):
        sender.publish_state(state)
        if wait_until(arrived, receiver, timeout_s=1.0):
            return
    raise AssertionError(f"state seq {state.seq} of UAV {state.uav_id} never arrived")


def test_rejoined_peer_is_accepted_from_seq_zero(endpoint: str) -> None:
    with SwarmBus("t", 1, make_config(listen=[endpoint])) as a:
        for round_ in range(2):
            with SwarmBus("t", 2, make_config(connect=[endpoint])) as b:
                assert b.wait_for_peer(1, timeout_s=WAIT_S)
                assert a.wait_for_peer(2, timeout_s=WAIT_S)
                for seq in range(3):  # 10, 11, 12 and then, rejoined, 0, 1, 2
                    _deliver(b, a, st(2, seq + (0 if round_ else 10)))
            assert a.wait_for_peer(2, alive=False, timeout_s=WAIT_S)
        assert a.counters().drops[DropReason.OLD_SEQ] == 0
        assert a.counters().states_accepted == 6


# ---- formation and commands ----------------------------------------------------------------


def test_formation_answers_late_joiner_and_pushes_updates(endpoint: str) -> None:
    plan = b"[formation]\nswarm = 't'\n" + bytes(range(256)) * 40
    with SwarmBus("t", 1, make_config(listen=[endpoint])) as a:
        a.serve_formation(plan)
        with SwarmBus("t", 2, make_config(connect=[endpoint])) as late:
            assert late.wait_for_peer(1, timeout_s=WAIT_S)
            assert late.get_formation(timeout_s=WAIT_S) == plan
            pushed: queue.Queue[bytes] = queue.Queue()
            late.on_formation(pushed.put)
            assert a.wait_for_peer(2, timeout_s=WAIT_S)
            # the subscriber is declared after the token: wait until A routes to it
            v2 = b"v2"
            deadline = time.monotonic() + WAIT_S
            got = b""
            while got != v2:
                assert time.monotonic() < deadline
                a.serve_formation(v2)
                try:
                    got = pushed.get(timeout=0.1)
                except queue.Empty:
                    continue
            assert late.get_formation(timeout_s=WAIT_S) == v2
        assert a.counters().formation_queries == 2


def test_get_formation_without_server_returns_none(pair: tuple[SwarmBus, SwarmBus]) -> None:
    _, b = pair
    assert b.get_formation(timeout_s=0.3) is None
    with pytest.raises(ValueError, match="timeout_s must be a positive"):
        b.get_formation(timeout_s=0.0)


def test_cmd_round_trip_and_limits(pair: tuple[SwarmBus, SwarmBus]) -> None:
    a, b = pair
    sent = [b"start", b"\x00\x01binary", b"x" * 1000]
    for c in sent:
        a.publish_cmd(c)
    got: list[bytes] = []
    deadline = time.monotonic() + WAIT_S
    while len(got) < 3 and time.monotonic() < deadline:
        b.wait_for_cmd(0.2)
        got += b.drain_cmds()
    assert got == sent
    assert a.drain_cmds() == []  # own commands do not come back
    assert (a.counters().cmds_tx, b.counters().cmds_rx) == (3, 3)
    with pytest.raises(ValueError, match="command of 65537 bytes exceeds 65536"):
        a.publish_cmd(b"x" * 65537)


# ---- construction and configuration --------------------------------------------------------


@pytest.mark.parametrize(
    ("swarm", "uav_id", "message"),
    [
        ("a/b", 1, "must be one Zenoh key chunk: no /"),
        ("a*", 1, r"no \*"),
        ("", 1, "non-empty string"),
        ("ok", 0, r"uav id 0 outside 1\.\.65535"),
        ("ok", 70000, r"uav id 70000 outside"),
        ("ok", True, "uav id must be an int"),
    ],
)
def test_bad_bus_arguments_are_named(swarm: str, uav_id: int, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        SwarmBus(swarm, uav_id)


def test_make_config_validates_and_sets_keys() -> None:
    conf = make_config("client", connect=["tcp/10.0.0.1:7447"], scouting=True)
    assert conf.get_json("mode") == '"client"'
    assert conf.get_json("connect/endpoints") == '["tcp/10.0.0.1:7447"]'
    assert conf.get_json("scouting/multicast/enabled") == "true"
    with pytest.raises(ValueError, match="mode must be 'peer' or 'client', got 'router'"):
        make_config("router")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"listen endpoint '127\.0\.0\.1:7447' is not a locator"):
        make_config(listen=["127.0.0.1:7447"])


def test_parse_uav_chunk() -> None:
    assert [parse_uav_chunk(c) for c in ("1", "65535", "0", "007", "65536", "-1", "١", "*")] == [
        1,
        65535,
        None,
        None,
        None,
        None,
        None,
        None,
    ]


@pytest.mark.parametrize(
    ("name", "mode", "multicast"),
    [
        ("peer-loopback", '"peer"', "false"),
        ("peer-mesh", '"peer"', "true"),
        ("client", '"client"', "false"),
    ],
)
def test_deploy_configs_load_with_and_without_tls(
    name: str, mode: str, multicast: str, tmp_path: Path
) -> None:
    path = DEPLOY / f"{name}.json5"
    conf = load_config(path)
    assert conf.get_json("mode") == mode
    assert conf.get_json("scouting/multicast/enabled") == multicast
    text = path.read_text()
    if "TLS-BEGIN" in text:
        # the commented TLS section must be valid once uncommented
        lines = text.splitlines()
        begin = next(i for i, ln in enumerate(lines) if ln.strip() == "// TLS-BEGIN")
        end = next(i for i, ln in enumerate(lines) if ln.strip() == "// TLS-END")
        block = [re.sub(r"^(\s*)// ", r"\1", ln) for ln in lines[begin + 1 : end]]
        assert len(block) >= 5
        tls_path = tmp_path / f"{name}-tls.json5"
        tls_path.write_text("\n".join(lines[:begin] + block + lines[end + 1 :]))
        tls_conf = load_config(tls_path)
        assert tls_conf.get_json("transport/link/tls/root_ca_certificate") == (
            '"/etc/swarm-companion/keys/ca.pem"'
        )
        assert tls_conf.get_json("transport/link/tls/enable_mtls") == "true"


def test_loopback_config_file_meshes_three_buses_from_one_file(
    tmp_path: Path, free_tcp_port: Callable[[], int]
) -> None:
    # the real file with its rendezvous port 7447 moved to a free one, so runs can overlap
    text = (DEPLOY / "peer-loopback.json5").read_text()
    assert text.count("tcp/127.0.0.1:7447") == 2
    conf_path = tmp_path / "loopback.json5"
    conf_path.write_text(text.replace(":7447", f":{free_tcp_port()}"))
    with (
        SwarmBus("loopfile", 1, conf_path) as a,
        SwarmBus("loopfile", 2, conf_path) as b,
        SwarmBus("loopfile", 3, conf_path) as c,
    ):
        for bus, others in ((a, (2, 3)), (b, (1, 3)), (c, (1, 2))):
            for other in others:
                assert bus.wait_for_peer(other, timeout_s=WAIT_S)
        # b and c reach each other through gossip, not through a's port
        c.publish_state(st(3, 0))
        assert wait_until(lambda: 3 in b.latest(), b)


def test_load_config_errors_name_the_file(tmp_path: Path) -> None:
    missing = tmp_path / "nope.json5"
    with pytest.raises(FileNotFoundError, match=r"nope\.json5' does not exist"):
        load_config(missing)
    broken = tmp_path / "broken.json5"
    broken.write_text('{ mode: "peer", bogus_key: 1 }')
    with pytest.raises(ValueError, match=r"broken\.json5' is not valid"):
        load_config(broken)
    with pytest.raises(FileNotFoundError):
        SwarmBus("t", 1, missing).open()


def test_closed_and_observer_buses_refuse_publishing(endpoint: str) -> None:
    bus = SwarmBus("t", 1, make_config(listen=[endpoint]))
    with pytest.raises(BusError, match="bus is not open"):
        bus.publish_state(st(1, 0))
    with SwarmBus("t", None, make_config(listen=[endpoint])) as obs:
        with pytest.raises(BusError, match="observer bus"):
            obs.publish_state(st(1, 0))
    assert not obs.is_open
    obs.close()  # idempotent


def test_open_failure_on_busy_port_is_a_clear_error(endpoint: str) -> None:
    with SwarmBus("t", 1, make_config(listen=[endpoint])):
        with pytest.raises(BusError, match=r"cannot open Zenoh session for swarm 't' \(uav 2\)"):
            SwarmBus("t", 2, make_config(listen=[endpoint])).open()


# ---- echo ----------------------------------------------------------------------------------


def test_format_state_line_exact() -> None:
    s = st(3, 42, vel_ned_mps=(0.0, 15.0, 0.0), alt_m=512.25)
    assert format_state_line(s) == (
        "uav=3 seq=42 t=10.840 lat=47.3977839 lon=8.5455938 alt=512.25 spd=15.00 crs=090.0"
    )
    assert format_state_line(s, skipped=2).endswith(" skipped=2")


def test_echo_cursor_skips_seen_and_counts_skipped() -> None:
    cur = EchoCursor()
    assert cur.new_states({1: (st(1, 5), 0.0)}) == [(st(1, 5), 0)]
    assert cur.new_states({1: (st(1, 5), 0.0)}) == []
    out = cur.new_states({1: (st(1, 9), 0.0), 2: (st(2, 0), 0.0)})
    assert [(s.uav_id, s.seq, k) for s, k in out] == [(1, 9, 3), (2, 0, 0)]


def test_run_echo_prints_count_lines_then_returns(endpoint: str) -> None:
    out = io.StringIO()
    result: list[int] = []
    with SwarmBus("t", 4, make_config(listen=[endpoint])) as pub:
        th = threading.Thread(
            target=lambda: result.append(
                run_echo("t", make_config(connect=[endpoint]), out=out, count=5, timeout_s=20.0)
            )
        )
        th.start()
        seq = 0
        # publish at about 100 Hz until the echo has printed its 5 lines; bounded
        deadline = time.monotonic() + 20.0
        while th.is_alive() and time.monotonic() < deadline:
            pub.publish_state(st(4, seq))
            seq += 1
            th.join(timeout=0.01)
        th.join(timeout=WAIT_S)
    assert result == [5]
    lines = [ln for ln in out.getvalue().splitlines() if not ln.startswith("#")]
    assert len(lines) == 5
    seqs = [int(re.search(r"seq=(\d+)", ln).group(1)) for ln in lines]  # type: ignore[union-attr]
    assert seqs == sorted(seqs) and len(set(seqs)) == 5
    assert all(ln.startswith("uav=4 ") and "alt=500.00 spd=20.00 crs=000.0" in ln for ln in lines)


def test_run_echo_times_out_with_nothing_to_print(endpoint: str) -> None:
    out = io.StringIO()
    t0 = time.monotonic()
    n = run_echo("quiet", make_config(listen=[endpoint]), out=out, timeout_s=0.3)
    assert n == 0
    assert 0.25 <= time.monotonic() - t0 < 5.0
    assert out.getvalue() == ""


def test_keep_thread_state_keeps_python_state_between_zenoh_callbacks(endpoint: str) -> None:
    """Without it, every sample on Zenoh's thread gets a fresh Python thread state: a
    thread-local set in one callback is gone in the next. With it, each thread keeps one."""
    from swarm_companion.bus import keep_thread_state
    from swarm_companion.zenoh_config import make_config

    local = threading.local()
    seen: list[tuple[int, bool]] = []
    done = threading.Semaphore(0)

    def on_sample(_s: zenoh.Sample) -> None:
        keep_thread_state()
        seen.append((threading.get_ident(), getattr(local, "mark", False)))
        local.mark = True
        done.release()

    with (
        zenoh.open(make_config(listen=[endpoint])) as a,
        zenoh.open(make_config(connect=[endpoint])) as b,
    ):
        sub = b.declare_subscriber("t/keep", zenoh.handlers.Callback(on_sample, indirect=False))
        pub = a.declare_publisher("t/keep")
        deadline = time.monotonic() + 5.0
        while not seen and time.monotonic() < deadline:  # until the route exists
            pub.put(b"x")
            done.acquire(timeout=0.05)
        seen.clear()
        for _ in range(20):
            pub.put(b"x")
            assert done.acquire(timeout=2.0)
        sub.undeclare()
    threads = {tid for tid, _ in seen}
    assert len(seen) == 20
    # only a thread's first callback since the warm-up could have missed its mark
    assert sum(not marked for _, marked in seen) <= len(threads)
    assert sum(marked for _, marked in seen) >= 20 - len(threads)
