"""Hostile input to the MAVLink endpoint: garbage, corrupted and truncated frames, NaN and
out-of-range values, frames for other systems. Nothing may crash it or change its state, and
each kind of bad input is counted exactly.

In-process tests drive the protocol core with a seeded Generator and with hypothesis; one
test sends the same kinds of datagrams to a real `sim-autopilot` and reads the counts back
from SYS_STATUS.
"""

from __future__ import annotations

import math
import socket
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mavlink_helpers import Gcs, decode, encode, free_udp_port, sim_autopilot

from sim_autopilot.mav import mavlink
from sim_autopilot.mavlink_vehicle import MavlinkVehicle
from sim_autopilot.mission import MissionItem
from sim_autopilot.modes import FlightMode
from sim_autopilot.vehicle import SimVehicle, VehicleConfig

SYSID = 3
SEED = 20190601


@pytest.fixture(scope="module")
def vehicle() -> SimVehicle:
    return SimVehicle(VehicleConfig())


@pytest.fixture
def core(vehicle: SimVehicle) -> MavlinkVehicle:
    c = MavlinkVehicle(vehicle, SYSID)
    for _ in range(3):
        c.step()
    return c


def _param_set(name: str, value: float, target: int = SYSID) -> Any:
    return mavlink.MAVLink_param_set_message(
        target, 1, name.encode(), value, mavlink.MAV_PARAM_TYPE_REAL32
    )


def _valid_frames() -> list[bytes]:
    """Frames that would change state if they arrived intact (so corruption must be caught)."""
    return [
        encode(_param_set("WP_RADIUS_M", 123.0)),
        encode(_param_set("NAV_ROLL_DEG", 40.0)),
        encode(
            mavlink.MAVLink_command_long_message(
                SYSID, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
            )
        ),
        encode(mavlink.MAVLink_mission_clear_all_message(SYSID, 1, 0)),
        encode(mavlink.MAVLink_set_mode_message(SYSID, 1, FlightMode.LOITER)),
    ]


def _state(core: MavlinkVehicle) -> tuple[Any, ...]:
    v = core.vehicle
    return (
        tuple(v.params[n] for n in v.params),
        v.mode,
        v.armed,
        tuple(v.mission_items()),
        v.mission_current,
    )


def _seed_mission(core: MavlinkVehicle) -> None:
    lat, lon = (
        round(core.vehicle.config.home_lat_deg * 1e7),
        round(core.vehicle.config.home_lon_deg * 1e7),
    )
    core.vehicle.set_mission(
        [
            MissionItem(seq=0, frame=0, command=16, x=lat, y=lon),
            MissionItem(seq=1, frame=6, command=16, x=lat, y=lon + 50_000, z=900.0),
        ]
    )


def corrupt(frame: bytes, rng: np.random.Generator) -> bytes:
    """Change one byte of a frame to a different value."""
    buf = bytearray(frame)
    i = int(rng.integers(0, len(buf)))
    buf[i] = (buf[i] + int(rng.integers(1, 256))) % 256
    return bytes(buf)


def truncate(frame: bytes, rng: np.random.Generator) -> bytes:
    return frame[: int(rng.integers(1, len(frame)))]


def garbage(rng: np.random.Generator) -> bytes:
    """Random bytes with no MAVLink start marker, so they cannot hold a frame."""
    data = rng.integers(0, 256, size=int(rng.integers(1, 300)), dtype=np.uint8)
    data[(data == 0xFD) | (data == 0xFE)] = 0x55
    return data.tobytes()


def test_corrupted_truncated_and_garbage_datagrams_are_counted_exactly(
    core: MavlinkVehicle,
) -> None:
    rng = np.random.default_rng(SEED)
    _seed_mission(core)
    before = _state(core)
    frames = _valid_frames()
    bad: list[bytes] = []
    for _ in range(200):
        f = frames[int(rng.integers(0, len(frames)))]
        bad.append(corrupt(f, rng))
        bad.append(truncate(f, rng))
        bad.append(garbage(rng))
    c0 = core.counters.rx_bad_datagrams
    for data in bad:
        out = core.receive(data)
        assert out == []
    assert core.counters.rx_bad_datagrams - c0 == len(bad) == 600
    assert core.counters.rx_frames == 0
    assert _state(core) == before
    # still answers
    (pv,) = core.receive(encode(mavlink.MAVLink_param_request_read_message(SYSID, 1, b"", 0)))
    assert pv.get_type() == "PARAM_VALUE" and pv.param_index == 0


def test_good_frame_after_a_truncated_one_is_not_swallowed(core: MavlinkVehicle) -> None:
    req = encode(mavlink.MAVLink_param_request_read_message(SYSID, 1, b"THR_MAX", -1))
    assert core.receive(req[:7]) == []
    (pv,) = core.receive(req)
    assert pv.param_id == b"THR_MAX" or pv.param_id == "THR_MAX"
    # a datagram holding garbage, a good frame and a truncated frame: one bad datagram,
    # one answered frame
    c0 = core.counters.rx_bad_datagrams
    out = core.receive(b"\x01\x02\x03" + req + req[:9])
    assert [m.get_type() for m in out] == ["PARAM_VALUE"]
    assert core.counters.rx_bad_datagrams - c0 == 1
    assert core.counters.rx_bad_frames >= 2


def test_frames_for_other_systems_are_ignored_and_counted(core: MavlinkVehicle) -> None:
    before = _state(core)
    other = [
        encode(_param_set("WP_RADIUS_M", 222.0, target=SYSID + 1)),
        encode(
            mavlink.MAVLink_command_long_message(
                99, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
            )
        ),
        encode(mavlink.MAVLink_mission_clear_all_message(42, 1, 0)),
        encode(  # right system, another component (a camera, say)
            mavlink.MAVLink_command_long_message(
                SYSID, 100, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
            )
        ),
        encode(
            mavlink.MAVLink_set_attitude_target_message(0, 200, 1, 0, [1.0, 0, 0, 0], 0, 0, 0, 0.5)
        ),
    ]
    c0 = core.counters.rx_other_target
    for _ in range(7):
        for f in other:
            assert core.receive(f) == []
    assert core.counters.rx_other_target - c0 == 35
    assert _state(core) == before


def test_nan_and_out_of_range_setpoints_params_and_commands(core: MavlinkVehicle) -> None:
    v = core.vehicle
    before = _state(core)
    sp0 = v.counters.rejected_setpoints
    bad_setpoints = [
        ([math.nan, 0, 0, 0], 0.5, 0b111),
        ([1.0, 0, 0, 0], 1.5, 0b111),  # thrust above 1
        ([1.0, 0, 0, 0], math.inf, 0b111),
        ([0.0, 0, 0, 0], 0.5, 0b111),  # not a rotation
        ([1.0, 0, 0, 0], math.nan, 0b111),
    ]
    for q, thrust, mask in bad_setpoints:
        msg = mavlink.MAVLink_set_attitude_target_message(0, SYSID, 1, mask, q, 0, 0, 0, thrust)
        assert core.receive(encode(msg)) == []
    nan_rates = mavlink.MAVLink_set_attitude_target_message(
        0, SYSID, 1, 0b10000000, [1.0, 0, 0, 0], math.nan, 0.0, 0.0, 0.5
    )
    assert core.receive(encode(nan_rates)) == []
    assert v.counters.rejected_setpoints - sp0 == 6

    p0 = core.counters.rejected_params
    for name, value in [
        ("WP_RADIUS_M", math.nan),
        ("WP_RADIUS_M", 1e9),
        ("THR_MAX", -1.0),
        ("NO_SUCH_PARAM", 1.0),
        ("GUIDED_TIMEOUT_S", math.inf),
    ]:
        out = core.receive(encode(_param_set(name, value)))
        kinds = [m.get_type() for m in out]
        assert kinds[-1] == "STATUSTEXT"
        if name in v.params:
            assert kinds[0] == "PARAM_VALUE"
            assert out[0].param_value == pytest.approx(v.params[name])
    assert core.counters.rejected_params - p0 == 5

    r0 = core.counters.rejected_values
    for cmd, params in [
        (mavlink.MAV_CMD_DO_CHANGE_SPEED, (0, math.nan, -1)),
        (mavlink.MAV_CMD_DO_CHANGE_SPEED, (0, 500.0, -1)),
        (mavlink.MAV_CMD_DO_SET_MODE, (1, math.nan)),
        (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (math.nan,)),
        (mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (30, math.nan)),
        (mavlink.MAV_CMD_REQUEST_MESSAGE, (math.inf,)),
    ]:
        p = [*params, *([0.0] * (7 - len(params)))]
        msg = mavlink.MAVLink_command_long_message(SYSID, 1, cmd, 0, *p)
        (ack,) = core.receive(encode(msg))
        assert (ack.command, ack.result) == (cmd, mavlink.MAV_RESULT_DENIED)
    assert core.counters.rejected_values - r0 == 6
    assert _state(core) == before


@settings(
    max_examples=300,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(data=st.binary(min_size=0, max_size=600))
def test_arbitrary_bytes_never_raise_and_leave_state(core: MavlinkVehicle, data: bytes) -> None:
    before = _state(core)
    n0, bad0 = core.counters.rx_datagrams, core.counters.rx_bad_datagrams
    out = core.receive(data)
    assert isinstance(out, list)
    assert core.counters.rx_datagrams == n0 + 1
    assert core.counters.rx_bad_datagrams - bad0 in (0, 1)
    assert _state(core) == before or core.counters.rx_frames > 0


@settings(max_examples=200, deadline=None)
@given(
    q=st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32), min_size=4, max_size=4),
    thrust=st.floats(allow_nan=True, allow_infinity=True, width=32),
    mask=st.integers(0, 255),
)
def test_any_attitude_target_never_raises_and_bad_ones_are_counted(
    vehicle: SimVehicle, q: list[float], thrust: float, mask: int
) -> None:
    core = MavlinkVehicle(vehicle, SYSID)
    frame = encode(
        mavlink.MAVLink_set_attitude_target_message(0, SYSID, 1, mask, q, 0, 0, 0, thrust)
    )
    sent = decode(frame)  # the float32 values the endpoint really receives
    r0 = vehicle.counters.rejected_setpoints
    assert core.receive(frame) == []
    rejected = vehicle.counters.rejected_setpoints - r0
    assert rejected in (0, 1)
    q_used, thrust_used = not mask & 128, not mask & 64
    bad_q = q_used and not all(math.isfinite(c) for c in sent.q)
    bad_thrust = thrust_used and not (math.isfinite(sent.thrust) and 0 <= sent.thrust <= 1)
    if bad_q or bad_thrust:
        assert rejected == 1


# --- the same, against a real process ------------------------------------------------------


@pytest.fixture
def sitl_port(tmp_path: Path) -> Iterator[tuple[int, Callable[[], Any]]]:
    port = free_udp_port()
    with sim_autopilot(port, ["--sysid", str(SYSID)], tmp_path / "log.txt") as proc:
        yield port, proc.poll


@pytest.mark.process
def test_process_survives_fuzz_and_reports_exact_counts(
    sitl_port: tuple[int, Callable[[], Any]],
) -> None:
    port, poll = sitl_port
    rng = np.random.default_rng(SEED + 1)
    frames = _valid_frames()
    n_each = 40
    bad = [corrupt(frames[int(rng.integers(0, len(frames)))], rng) for _ in range(n_each)]
    bad += [truncate(frames[int(rng.integers(0, len(frames)))], rng) for _ in range(n_each)]
    bad += [garbage(rng) for _ in range(n_each)]
    other = [encode(_param_set("WP_RADIUS_M", 99.0, target=SYSID + 1))] * n_each
    nan_setpoints = [
        encode(
            mavlink.MAVLink_set_attitude_target_message(
                0, SYSID, 1, 0, [math.nan, 0, 0, 0], 0, 0, 0, 0.5
            )
        )
    ] * n_each
    nan_params = [encode(_param_set("WP_RADIUS_M", math.nan))] * n_each
    with (
        Gcs(port, target=SYSID) as gcs,
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw,
    ):
        gcs.connect()
        s0 = gcs.sys_status()
        assert (s0.errors_comm, s0.errors_count1, s0.errors_count2, s0.errors_count3) == (
            0,
            0,
            0,
            0,
        )
        batches = [bad, other, nan_setpoints, nan_params]
        for i in range(max(len(b) for b in batches)):
            for b in batches:
                if i < len(b):
                    raw.sendto(b[i], ("127.0.0.1", port))
            if i % 10 == 9:
                gcs.wait("ATTITUDE")  # pace the burst by the server's own output

        def counted(m: Any) -> bool:
            return (m.errors_comm, m.errors_count1, m.errors_count2, m.errors_count3) == (
                3 * n_each,
                n_each,
                n_each,
                n_each,
            )

        s1 = gcs.wait("SYS_STATUS", timeout_s=20.0, pred=counted)
        assert s1.drop_rate_comm > 0
        report = gcs.wait("STATUSTEXT", timeout_s=20.0, pred=lambda m: "dropped" in m.text)
        assert report.severity == mavlink.MAV_SEVERITY_WARNING
        gcs.mav.param_request_read_send(SYSID, 1, b"WP_RADIUS_M", -1)
        pv = gcs.wait("PARAM_VALUE")
        assert pv.param_value == pytest.approx(50.0)  # no bad frame changed it
        hb = gcs.wait("HEARTBEAT", pred=lambda m: m.get_srcSystem() == SYSID)
        assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert poll() is None
