"""The sim-autopilot MAVLink endpoint, seen from pymavlink ground stations over real UDP,
plus in-process checks of the protocol core (rates, chunking, type_mask).

One `sim-autopilot` process (system id 7, speed-up 10) serves the `sitl` tests; tests that
change its state (params, mission, mode) put back what they need. The CLI's argument handling
and the SIGTERM exit run their own processes.
"""

from __future__ import annotations

import contextlib
import math
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pymap3d
import pytest
from mavlink_helpers import (
    Gcs,
    encode,
    free_udp_port,
    sim_autopilot,
    sim_autopilot_cmd,
    stop_process,
)
from numpy.testing import assert_allclose

from sim_autopilot.cli import (
    join_negative_lists,
    resolve_endpoint,
    serve_parser,
    vehicle_config,
)
from sim_autopilot.cli import main as cli_main
from sim_autopilot.mav import datagrams, mavlink, mavutil
from sim_autopilot.mavlink_vehicle import MavlinkVehicle, only_reads
from sim_autopilot.mission import MissionItem
from sim_autopilot.mission_protocol import item_from_message
from sim_autopilot.modes import FlightMode
from sim_autopilot.params import PARAM_SPECS, ParamStore
from sim_autopilot.vehicle import SimVehicle, VehicleConfig

SYSID = 7
SPEEDUP = 10.0
HOME = (-35.0, 149.0, 600.0)
START_ENU = (100.0, -200.0, 500.0)  # east, north, altitude above home (paper Table 4 order)


class Sitl:
    def __init__(self, port: int, out_sock: socket.socket, proc: subprocess.Popen[bytes]):
        self.port = port
        self.out_sock = out_sock
        self.proc = proc


@pytest.fixture(scope="module")
def sitl(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Sitl]:
    with _sitl_at(SPEEDUP, tmp_path_factory) as s:
        yield s


@contextlib.contextmanager
def _sitl_at(speedup: float, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Sitl]:
    port = free_udp_port()
    out_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        out_sock.bind(("127.0.0.1", 0))
        out_port = out_sock.getsockname()[1]
        log = tmp_path_factory.mktemp("sitl") / "sim-autopilot.log"
        args = [
            "--sysid", str(SYSID),
            "--out", f"udp:127.0.0.1:{out_port}",
            "--home", ",".join(map(str, HOME)),
            "--start", ",".join(map(str, START_ENU)),
            "--heading-deg", "90",
            "--airspeed-mps", "20",
        ]  # fmt: skip
        with sim_autopilot(port, args, log, speedup=speedup) as proc:
            with Gcs(port, target=SYSID, proc=proc) as probe:
                probe.connect()  # fail fast, with the log, if the process did not start
            yield Sitl(port, out_sock, proc)
            assert proc.poll() is None, log.read_text()
    finally:
        out_sock.close()


@pytest.fixture
def gcs(sitl: Sitl) -> Iterator[Gcs]:
    with Gcs(sitl.port, target=SYSID, proc=sitl.proc) as g:
        g.connect()
        yield g


GUIDED_SPEEDUP = 2.0
"""The speed-up of the GUIDED stream test: its 1 s GUIDED timeout is 0.5 s of wall time, so only
a stall that long of the test's own process ends GUIDED (at 10, a 0.1 s stall on a loaded
machine once did, and the roll never came)."""


@pytest.fixture
def guided_gcs(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Gcs]:
    """A ground station of a vehicle of its own at `GUIDED_SPEEDUP`."""
    with _sitl_at(GUIDED_SPEEDUP, tmp_path_factory) as s:
        with Gcs(s.port, target=SYSID, proc=s.proc) as g:
            g.connect()
            yield g


@pytest.mark.process
def test_heartbeat_is_fixed_wing_ardupilot_with_named_modes(gcs: Gcs) -> None:
    hb = gcs.wait("HEARTBEAT", pred=lambda m: m.get_srcSystem() == SYSID)
    assert (hb.type, hb.autopilot) == (mavlink.MAV_TYPE_FIXED_WING, 3)
    assert hb.get_srcComponent() == 1
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert mavutil.mode_string_v10(hb) == FlightMode(hb.custom_mode).name
    names = mavutil.mode_mapping_bynumber(mavlink.MAV_TYPE_FIXED_WING)
    for mode in FlightMode:
        assert names[int(mode)] == mode.name


@pytest.mark.process
def test_start_position_maps_east_north_alt_to_ned(gcs: Gcs) -> None:
    lp = gcs.wait("LOCAL_POSITION_NED")
    t_s = lp.time_boot_ms / 1000.0
    east, north, alt = START_ENU
    # the trimmed aircraft flies east at 20 m/s; allow the small transient of a 6-DOF start
    assert_allclose([lp.x, lp.y - 20.0 * t_s, lp.z], [north, east, -alt], atol=0.5 + 0.3 * t_s)
    gp = gcs.wait("GLOBAL_POSITION_INT")
    assert gp.relative_alt == pytest.approx(alt * 1000.0, abs=3000)
    assert gp.alt == pytest.approx((HOME[2] + alt) * 1000.0, abs=3000)
    assert gp.lat * 1e-7 == pytest.approx(HOME[0] + north / 111_000.0, abs=2e-4)


@pytest.mark.process
def test_arm_mode_and_refusals(gcs: Gcs) -> None:
    c = mavlink
    assert gcs.command(c.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == c.MAV_RESULT_ACCEPTED
    guided = gcs.command(c.MAV_CMD_DO_SET_MODE, 1, FlightMode.GUIDED)
    assert guided.result == c.MAV_RESULT_FAILED  # GUIDED while disarmed
    assert gcs.command(c.MAV_CMD_DO_SET_MODE, 1, 99).result == c.MAV_RESULT_DENIED
    assert gcs.command(c.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == c.MAV_RESULT_ACCEPTED
    hb = gcs.wait("HEARTBEAT", pred=lambda m: m.base_mode & c.MAV_MODE_FLAG_SAFETY_ARMED)
    assert hb.system_status == c.MAV_STATE_ACTIVE
    # legacy SET_MODE: ArduPilot answers with COMMAND_ACK(command=11)
    gcs.mav.set_mode_send(SYSID, c.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, FlightMode.LOITER)
    ack = gcs.wait("COMMAND_ACK", pred=lambda m: m.command == c.MAVLINK_MSG_ID_SET_MODE)
    assert ack.result == c.MAV_RESULT_ACCEPTED
    hb = gcs.wait("HEARTBEAT", pred=lambda m: m.custom_mode == FlightMode.LOITER)
    assert hb.base_mode & c.MAV_MODE_FLAG_GUIDED_ENABLED
    ack = gcs.command(c.MAV_CMD_DO_CHANGE_SPEED, 0, 22.0, -1)
    assert ack.result == c.MAV_RESULT_ACCEPTED
    assert gcs.command(c.MAV_CMD_DO_CHANGE_SPEED, 0, 99.0, -1).result == c.MAV_RESULT_DENIED
    assert gcs.command(c.MAV_CMD_NAV_RETURN_TO_LAUNCH).result == c.MAV_RESULT_ACCEPTED
    gcs.wait("HEARTBEAT", pred=lambda m: m.custom_mode == FlightMode.RTL)
    assert gcs.command(c.MAV_CMD_DO_SET_MODE, 1, FlightMode.CRUISE).result == 0
    assert gcs.command(c.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == c.MAV_RESULT_ACCEPTED


def _items(alt_m: float) -> list[MissionItem]:
    lat, lon = round(HOME[0] * 1e7), round(HOME[1] * 1e7)
    return [
        MissionItem(seq=0, frame=0, command=16, current=0, x=lat, y=lon, z=HOME[2]),
        MissionItem(seq=1, frame=6, command=16, x=lat, y=lon + 40_000, z=alt_m),
        MissionItem(seq=2, frame=6, command=178, param1=0, param2=22.0, param3=-1),
        MissionItem(seq=3, frame=6, command=18, param1=2, param3=120.0, x=lat, y=lon, z=alt_m),
        MissionItem(seq=4, frame=6, command=17, param3=-150.0, x=lat + 10_000, y=lon, z=alt_m),
    ]


def _upload(gcs: Gcs, items: list[MissionItem]) -> Any:
    """Upload over MISSION_ITEM_INT answering the vehicle's requests; returns MISSION_ACK."""
    gcs.mav.mission_count_send(SYSID, 1, len(items), 0)
    while True:
        m = gcs.wait(["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"])
        if m.get_type() == "MISSION_ACK":
            return m
        it = items[m.seq]
        gcs.mav.mission_item_int_send(
            SYSID, 1, it.seq, it.frame, it.command, it.current, it.autocontinue,
            it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z, 0,
        )  # fmt: skip


def _download(gcs: Gcs) -> list[MissionItem]:
    gcs.mav.mission_request_list_send(SYSID, 1, 0)
    n = gcs.wait("MISSION_COUNT").count
    out: list[MissionItem] = []
    for k in range(n):
        gcs.mav.mission_request_int_send(SYSID, 1, k, 0)
        m = gcs.wait("MISSION_ITEM_INT", pred=lambda m: m.seq == len(out))
        item = item_from_message(m)[0]
        assert item is not None
        out.append(item)
    gcs.mav.mission_ack_send(SYSID, 1, 0, 0)
    return out


@pytest.mark.process
def test_mission_round_trip_clear_and_set_current(gcs: Gcs) -> None:
    items = _items(450.0)
    ack = _upload(gcs, items)
    assert (ack.type, ack.target_system, ack.target_component) == (0, 255, 190)
    assert _download(gcs) == items
    gcs.mav.mission_set_current_send(SYSID, 1, 3)
    assert gcs.wait("MISSION_CURRENT", pred=lambda m: m.seq == 3).total == 4
    gcs.mav.mission_clear_all_send(SYSID, 1, 0)
    assert gcs.wait("MISSION_ACK").type == 0
    assert _download(gcs) == []


@pytest.mark.process
def test_bad_item_gets_ack_code_and_old_mission_stays(gcs: Gcs) -> None:
    good = _items(300.0)
    assert _upload(gcs, good).type == 0
    bad = _items(310.0)
    bad[3] = MissionItem(**{**vars(bad[3]), "param1": 0.0})  # LOITER_TURNS with 0 turns
    ack = _upload(gcs, bad)
    assert ack.type == mavlink.MAV_MISSION_INVALID_PARAM1
    text = gcs.wait("STATUSTEXT", pred=lambda m: "mission rejected" in m.text)
    assert "turns" in text.text
    bad[3] = MissionItem(**{**vars(good[3]), "command": 31010})
    assert _upload(gcs, bad).type == mavlink.MAV_MISSION_UNSUPPORTED
    assert _download(gcs) == good
    gcs.mav.mission_count_send(SYSID, 1, 2, 1)  # a fence upload
    ack = gcs.wait("MISSION_ACK")
    assert (ack.type, ack.mission_type) == (mavlink.MAV_MISSION_UNSUPPORTED, 1)
    gcs.mav.mission_request_list_send(SYSID, 1, 2)  # rally points
    cnt = gcs.wait("MISSION_COUNT")
    assert (cnt.count, cnt.mission_type) == (0, 2)


def _param_values(gcs: Gcs, n_expected: int) -> dict[str, Any]:
    got: dict[str, Any] = {}
    while len(got) < n_expected:
        m = gcs.wait("PARAM_VALUE", timeout_s=10.0)
        got[m.param_id] = m
    return got


@pytest.mark.process
def test_param_list_read_set_and_range_check(gcs: Gcs) -> None:
    store = ParamStore()
    gcs.mav.param_request_list_send(SYSID, 1)
    got = _param_values(gcs, len(store))
    assert sorted(got) == sorted(s.name for s in PARAM_SPECS)
    assert {m.param_count for m in got.values()} == {len(store)}
    assert sorted(m.param_index for m in got.values()) == list(range(len(store)))
    assert got["GUIDED_TIMEOUT_S"].param_value == pytest.approx(1.0)

    gcs.mav.param_request_read_send(SYSID, 1, b"NAV_ROLL_DEG", -1)
    m = gcs.wait("PARAM_VALUE", pred=lambda m: m.param_id == "NAV_ROLL_DEG")
    assert m.param_value == pytest.approx(30.0)
    gcs.mav.param_request_read_send(SYSID, 1, b"", store.index("WP_RADIUS_M"))
    m = gcs.wait("PARAM_VALUE", pred=lambda m: m.param_index == store.index("WP_RADIUS_M"))
    assert m.param_id == "WP_RADIUS_M"

    gcs.mav.param_set_send(SYSID, 1, b"WP_RADIUS_M", 80.0, mavlink.MAV_PARAM_TYPE_REAL32)
    m = gcs.wait("PARAM_VALUE", pred=lambda m: m.param_id == "WP_RADIUS_M")
    assert m.param_value == pytest.approx(80.0)
    before = gcs.sys_status().errors_count3
    gcs.mav.param_set_send(SYSID, 1, b"WP_RADIUS_M", 5000.0, mavlink.MAV_PARAM_TYPE_REAL32)
    m = gcs.wait("PARAM_VALUE", pred=lambda m: m.param_id == "WP_RADIUS_M")
    assert m.param_value == pytest.approx(80.0)  # unchanged
    why = gcs.wait("STATUSTEXT", pred=lambda m: "WP_RADIUS_M" in m.text)
    assert "outside" in why.text and why.severity == mavlink.MAV_SEVERITY_WARNING
    gcs.mav.param_set_send(SYSID, 1, b"WP_RADIUS_M", math.nan, mavlink.MAV_PARAM_TYPE_REAL32)
    m = gcs.wait("PARAM_VALUE", pred=lambda m: m.param_id == "WP_RADIUS_M")
    assert m.param_value == pytest.approx(80.0)
    gcs.wait("SYS_STATUS", pred=lambda m: m.errors_count3 == before + 2)
    gcs.mav.param_set_send(SYSID, 1, b"WP_RADIUS_M", 50.0, mavlink.MAV_PARAM_TYPE_REAL32)
    gcs.wait("PARAM_VALUE", pred=lambda m: m.param_id == "WP_RADIUS_M" and m.param_value == 50)


def _rate_hz(msgs: list[Any]) -> float:
    t = np.array([m.time_boot_ms for m in msgs], dtype=float) / 1000.0
    return (len(t) - 1) / (t[-1] - t[0])


@pytest.mark.process
def test_set_message_interval_rates_in_simulated_time(gcs: Gcs) -> None:
    c = mavlink
    ack = gcs.command(c.MAV_CMD_SET_MESSAGE_INTERVAL, c.MAVLINK_MSG_ID_SCALED_IMU, 20_000)
    assert ack.result == c.MAV_RESULT_ACCEPTED
    ack = gcs.command(c.MAV_CMD_SET_MESSAGE_INTERVAL, c.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 10_000)
    assert ack.result == c.MAV_RESULT_ACCEPTED
    gcs.wait("SCALED_IMU")
    imu = gcs.collect("SCALED_IMU", 4.0)
    assert len(imu) == pytest.approx(200, rel=0.1)
    assert _rate_hz(imu) == pytest.approx(50.0, rel=0.1)
    lp = gcs.collect("LOCAL_POSITION_NED", 2.0)
    assert _rate_hz(lp) == pytest.approx(100.0, rel=0.1)
    mi = gcs.command(c.MAV_CMD_GET_MESSAGE_INTERVAL, c.MAVLINK_MSG_ID_SCALED_IMU)
    assert mi.result == 0
    assert gcs.wait("MESSAGE_INTERVAL").interval_us == 20_000
    # -1 turns a message off, 0 restores its default (SR_POSITION_HZ = 50)
    assert gcs.command(c.MAV_CMD_SET_MESSAGE_INTERVAL, c.MAVLINK_MSG_ID_SCALED_IMU, -1).result == 0
    gcs.sim_time_ms()
    assert gcs.collect("SCALED_IMU", 1.0) == []
    ack = gcs.command(c.MAV_CMD_SET_MESSAGE_INTERVAL, c.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 0)
    assert ack.result == 0
    gcs.sim_time_ms()
    assert _rate_hz(gcs.collect("LOCAL_POSITION_NED", 2.0)) == pytest.approx(50.0, rel=0.1)
    ack = gcs.command(c.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 20_000)
    assert ack.result == c.MAV_RESULT_DENIED


@pytest.mark.process
def test_request_message_and_unsupported_commands(gcs: Gcs) -> None:
    c = mavlink
    ack = gcs.command(c.MAV_CMD_REQUEST_MESSAGE, c.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack.result == c.MAV_RESULT_ACCEPTED
    av = gcs.wait("AUTOPILOT_VERSION")
    for cap in (
        c.MAV_PROTOCOL_CAPABILITY_MAVLINK2,
        c.MAV_PROTOCOL_CAPABILITY_MISSION_INT,
        c.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
        c.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET,
    ):
        assert av.capabilities & cap
    assert gcs.command(c.MAV_CMD_REQUEST_MESSAGE, c.MAVLINK_MSG_ID_HOME_POSITION).result == 0
    home = gcs.wait("HOME_POSITION")
    assert (home.latitude, home.longitude, home.altitude) == (-350000000, 1490000000, 600000)
    assert gcs.command(c.MAV_CMD_NAV_TAKEOFF).result == c.MAV_RESULT_UNSUPPORTED
    assert gcs.command(c.MAV_CMD_DO_SET_SERVO, 1, 1500).result == c.MAV_RESULT_UNSUPPORTED
    gcs.mav.command_int_send(SYSID, 1, 0, c.MAV_CMD_DO_REPOSITION, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    ack = gcs.wait("COMMAND_ACK", pred=lambda m: m.command == c.MAV_CMD_DO_REPOSITION)
    assert ack.result == c.MAV_RESULT_DENIED  # (0, 0): no position, as ArduPilot answers
    gcs.mav.command_int_send(
        SYSID, 1, 0, c.MAV_CMD_REQUEST_MESSAGE, 0, 0, c.MAVLINK_MSG_ID_SYSTEM_TIME, 0, 0, 0, 0, 0, 0
    )
    ack = gcs.wait("COMMAND_ACK", pred=lambda m: m.command == c.MAV_CMD_REQUEST_MESSAGE)
    assert ack.result == c.MAV_RESULT_ACCEPTED


@pytest.mark.process
def test_timesync_and_system_time_are_simulated_time(gcs: Gcs) -> None:
    gcs.mav.timesync_send(0, 123456789)
    ts = gcs.wait("TIMESYNC", pred=lambda m: m.ts1 == 123456789)
    boot_ms = gcs.sim_time_ms()
    assert ts.tc1 / 1e6 == pytest.approx(boot_ms, abs=1000.0)  # within 1 s of simulated time
    st = gcs.wait("SYSTEM_TIME")
    assert st.time_boot_ms == pytest.approx(gcs.last_boot_ms, abs=1100)
    assert st.time_unix_usec > 1.6e15  # a unix epoch in microseconds (after 2020)


@pytest.mark.process
def test_two_clients_and_out_destination_all_get_telemetry(sitl: Sitl, gcs: Gcs) -> None:
    with Gcs(sitl.port, sysid=254, compid=191, target=SYSID) as second:
        second.connect()
        a = gcs.wait("ATTITUDE").time_boot_ms
        b = second.wait("ATTITUDE").time_boot_ms
        assert abs(a - b) < 5000
        # each one's request is answered to both
        second.mav.param_request_read_send(SYSID, 1, b"ARSPD_CRUISE", -1)
        assert second.wait("PARAM_VALUE").param_id == "ARSPD_CRUISE"
        assert gcs.wait("PARAM_VALUE").param_id == "ARSPD_CRUISE"
    parser = mavlink.MAVLink(None, 0, 0)
    sitl.out_sock.settimeout(5.0)
    kinds: set[str] = set()
    deadline = time.monotonic() + 10.0
    while not {"HEARTBEAT", "ATTITUDE"} <= kinds and time.monotonic() < deadline:
        data = sitl.out_sock.recv(65535)
        for m in parser.parse_buffer(data) or []:
            assert m.get_srcSystem() == SYSID
            kinds.add(m.get_type())
    assert {"HEARTBEAT", "ATTITUDE"} <= kinds


@pytest.mark.process
def test_guided_attitude_stream_then_timeout_to_loiter(guided_gcs: Gcs) -> None:
    """The GUIDED acceptance check through the endpoint: 50 Hz SET_ATTITUDE_TARGET for 20 deg bank and
    thrust 0.7 gives ATTITUDE roll within 2 deg of 20 within 3 s of simulated time; when the
    stream stops the mode is LOITER within GUIDED_TIMEOUT_S (1 s) + 0.2 s."""
    gcs = guided_gcs
    c = mavlink
    assert gcs.command(c.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0
    bank = math.radians(20.0)
    q = [math.cos(bank / 2), math.sin(bank / 2), 0.0, 0.0]
    mask = 0b00000111  # body rates ignored: attitude + thrust

    def setpoint() -> None:
        gcs.mav.set_attitude_target_send(gcs.last_boot_ms, SYSID, 1, mask, q, 0, 0, 0, 0.7)

    setpoint()  # a first setpoint, then GUIDED (as a companion would)
    assert gcs.command(c.MAV_CMD_DO_SET_MODE, 1, FlightMode.GUIDED).result == 0
    t0 = gcs.sim_time_ms()
    t_within: int | None = None
    rolls = []
    while gcs.last_boot_ms < t0 + 5000:  # one setpoint per ATTITUDE: 50 Hz simulated
        setpoint()
        att = gcs.wait("ATTITUDE")
        rolls.append(math.degrees(att.roll))
        if t_within is None and abs(rolls[-1] - 20.0) < 2.0:
            t_within = att.time_boot_ms
    assert t_within is not None and t_within - t0 <= 3000
    assert rolls[-1] == pytest.approx(20.0, abs=2.0)
    t_stop = gcs.last_boot_ms  # the last setpoint went out at about this simulated time
    hb = gcs.wait("HEARTBEAT", pred=lambda m: m.custom_mode != FlightMode.GUIDED)
    assert hb.custom_mode == FlightMode.LOITER
    t_loiter = gcs.sim_time_ms()  # the ATTITUDE right after the mode-change heartbeat
    assert 800 <= t_loiter - t_stop <= 1200 + 100  # 100 ms: a UDP hop and a stream period
    assert gcs.command(c.MAV_CMD_DO_SET_MODE, 1, FlightMode.CRUISE).result == 0
    assert gcs.command(c.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == 0


def test_resolve_endpoint_instance_shortcut() -> None:
    assert resolve_endpoint(None, None, None) == (1, ("127.0.0.1", 14560))
    assert resolve_endpoint(3, None, None) == (4, ("127.0.0.1", 14590))
    assert resolve_endpoint(3, 9, None) == (9, ("127.0.0.1", 14590))
    assert resolve_endpoint(3, None, ("0.0.0.0", 15000)) == (4, ("0.0.0.0", 15000))


def test_start_argument_is_east_north_alt() -> None:
    argv = join_negative_lists(["--start", "100,-200,500", "--home", "-35,149,600"])
    assert argv == ["--start", "100,-200,500", "--home=-35,149,600"]
    args = serve_parser().parse_args(argv)
    cfg = vehicle_config(args)
    assert cfg.start_ned_m == (-200.0, 100.0, -500.0)
    assert (cfg.home_lat_deg, cfg.home_lon_deg, cfg.home_alt_m) == (-35.0, 149.0, 600.0)


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--start", "1,2"], "--start"),
        (["--home", "91,0,0"], "--home"),
        (["--mavlink", "tcp:127.0.0.1:5760"], "--mavlink"),
        (["--mavlink", "udpin:127.0.0.1:70000"], "--mavlink"),
        (["--speedup", "0"], "--speedup"),
        (["--sysid", "300"], "--sysid"),
        (["--turbulence", "gale"], "--turbulence"),
        (["--wind-ned-mps", "1,nan,0"], "--wind-ned-mps"),
        (["--params", "/nonexistent/params.toml"], "--params"),
        (["trim", "--airspeed-mps", "-3"], "--airspeed-mps"),
    ],
)
def test_bad_arguments_exit_2_with_one_message(
    args: list[str], needle: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        cli_main(args)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    errors = [ln for ln in err.splitlines() if "error:" in ln]
    assert len(errors) == 1 and needle in errors[0], err


def test_bad_argument_exit_status_of_the_process() -> None:
    res = subprocess.run(
        [*sim_autopilot_cmd(), "--home", "-35,149"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 2
    assert "argument --home: expected LAT,LON,ALT_M, got '-35,149'" in res.stderr


@pytest.mark.process
def test_params_file_is_loaded(tmp_path: Path) -> None:
    good = tmp_path / "p.toml"
    good.write_text("[params]\nWP_RADIUS_M = 75.0\n")
    bad = tmp_path / "bad.toml"
    bad.write_text("WP_RADIUS_M = 99999\n")
    res = subprocess.run(
        [sys.executable, "-m", "sim_autopilot.cli", "--params", str(bad)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 2 and "WP_RADIUS_M" in res.stderr
    port = free_udp_port()
    with (
        sim_autopilot(port, ["--params", str(good)], tmp_path / "log.txt") as proc,
        Gcs(port) as g,
    ):
        g.connect()
        g.mav.param_request_read_send(1, 1, b"WP_RADIUS_M", -1)
        assert g.wait("PARAM_VALUE").param_value == pytest.approx(75.0)
        assert proc.poll() is None


@pytest.mark.process
def test_sigterm_exits_zero_and_releases_the_port(tmp_path: Path) -> None:
    port = free_udp_port()
    log = tmp_path / "log.txt"
    with open(log, "wb") as f:
        proc = subprocess.Popen(
            [*sim_autopilot_cmd(), "--mavlink", f"udpin:127.0.0.1:{port}", "--speedup", "5"],
            stdout=f,
            stderr=subprocess.STDOUT,
        )
        try:
            with Gcs(port) as g:
                g.connect()
            t0 = time.monotonic()
            rc = stop_process(proc, timeout_s=10.0)
            assert rc == 0, log.read_text()
            assert time.monotonic() - t0 < 5.0
        finally:
            stop_process(proc)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", port))  # the server closed its socket
    assert "stopped at" in log.read_text()


# --- the protocol core in-process (no sockets) ---------------------------------------------


@pytest.fixture
def core() -> MavlinkVehicle:
    return MavlinkVehicle(SimVehicle(VehicleConfig()), SYSID)


def _run(core: MavlinkVehicle, sim_s: float) -> dict[str, int]:
    counts: dict[str, int] = {}
    for _ in range(round(sim_s / core.vehicle.dt_s)):
        for m in core.step():
            counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
    return counts


def _send(core: MavlinkVehicle, msg: Any) -> list[Any]:
    return core.receive(encode(msg))


def test_default_rates_follow_sr_params_and_layers(core: MavlinkVehicle) -> None:
    n = _run(core, 10.0)  # t = 0.01 .. 10.00 s holds both ends: 1 Hz gives 11 messages
    assert (n["HEARTBEAT"], n["ATTITUDE"], n["GLOBAL_POSITION_INT"], n["VFR_HUD"]) == (
        11,
        501,
        501,
        101,
    )
    assert "SCALED_IMU" not in n and "HOME_POSITION" not in n
    _send(core, mavlink.MAVLink_param_set_message(SYSID, 1, b"SR_POSITION_HZ", 20.0, 9))
    # legacy REQUEST_DATA_STREAM sets group rates ...
    _send(core, mavlink.MAVLink_request_data_stream_message(SYSID, 1, 10, 4, 1))  # EXTRA1
    # ... and SET_MESSAGE_INTERVAL for one message wins over its group
    _send(
        core,
        mavlink.MAVLink_command_long_message(
            SYSID, 1, 511, 0, mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, 40_000, 0, 0, 0, 0, 0
        ),
    )
    n = _run(core, 10.0)
    assert n["GLOBAL_POSITION_INT"] == pytest.approx(200, abs=1)
    assert n["ATTITUDE"] == pytest.approx(40, abs=1)
    assert n["ATTITUDE_QUATERNION"] == pytest.approx(250, abs=1)
    _send(core, mavlink.MAVLink_request_data_stream_message(SYSID, 1, 0, 0, 0))  # ALL off
    n = _run(core, 5.0)
    assert "ATTITUDE" not in n and "SYS_STATUS" not in n
    assert n["ATTITUDE_QUATERNION"] == pytest.approx(125, abs=1)
    assert n["HEARTBEAT"] == 5  # never part of a data stream


def test_messages_at_one_rate_go_out_in_the_same_step(core: MavlinkVehicle) -> None:
    """As ArduPilot's buckets: streams set to one interval at different times share a phase,
    so one step's messages leave in one datagram (see `datagrams`)."""
    ids = (
        mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
        mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
        mavlink.MAVLINK_MSG_ID_VFR_HUD,
    )
    for msg_id in ids:
        _send(
            core,
            mavlink.MAVLink_command_long_message(SYSID, 1, 511, 0, msg_id, 40_000, 0, 0, 0, 0, 0),
        )
        _run(core, 0.01)  # the next request comes one step later: another phase
    steps: dict[str, list[int]] = {
        m: [] for m in ("ATTITUDE_QUATERNION", "GLOBAL_POSITION_INT", "VFR_HUD")
    }
    for i in range(100):  # 1 s at dt 0.01
        for m in core.step():
            if m.get_type() in steps:
                steps[m.get_type()].append(i)
    assert len(steps["ATTITUDE_QUATERNION"]) == 25  # 25 Hz: a rate none of them had
    assert steps["ATTITUDE_QUATERNION"] == steps["GLOBAL_POSITION_INT"] == steps["VFR_HUD"]


def test_datagrams_join_whole_frames_up_to_the_limit() -> None:
    frames = [bytes([0xFD]) + bytes(n - 1) for n in (40, 50, 60, 280, 30)]
    out = list(datagrams(frames, max_bytes=150))
    assert [len(d) for d in out] == [150, 280, 30]
    assert b"".join(out) == b"".join(frames)  # nothing lost, nothing reordered, no frame cut
    assert list(datagrams([], max_bytes=150)) == []
    assert [len(d) for d in datagrams(frames)] == [460]  # the default: one datagram


def test_long_statustext_is_chunked(core: MavlinkVehicle) -> None:
    text = "x" * 45 + " " + "y" * 60 + " end"
    chunks = core.statustext(text)
    assert [m.chunk_seq for m in chunks] == [0, 1, 2]
    assert len({m.id for m in chunks}) == 1 and chunks[0].id != 0
    assert "".join(_text(m) for m in chunks) == text
    (short,) = core.statustext("hello")
    assert (short.id, _text(short)) == (0, "hello")


def _text(m: Any) -> str:
    t = m.text
    return t.decode() if isinstance(t, bytes) else str(t)


@pytest.mark.parametrize(
    ("mask", "expect"),
    [
        (0, ("q", [0.1, 0.2, 0.3], 0.6)),
        (0b00000111, ("q", None, 0.6)),
        (0b00000001, ("q", [0.0, 0.2, 0.3], 0.6)),
        (0b01000111, ("q", None, None)),
        (0b10000000, (None, [0.1, 0.2, 0.3], 0.6)),
    ],
)
def test_set_attitude_target_type_mask_split(
    core: MavlinkVehicle, monkeypatch: pytest.MonkeyPatch, mask: int, expect: tuple[Any, ...]
) -> None:
    calls: list[tuple[Any, ...]] = []

    def record(q: Any, r: Any, t: Any) -> bool:
        calls.append((q, r, t))
        return True

    monkeypatch.setattr(core.vehicle, "set_attitude_target", record)
    q = [0.9659258, 0.258819, 0.0, 0.0]
    msg = mavlink.MAVLink_set_attitude_target_message(0, SYSID, 1, mask, q, 0.1, 0.2, 0.3, 0.6)
    assert _send(core, msg) == []
    ((q_got, rates_got, thrust_got),) = calls
    assert (q_got is None) == (expect[0] is None)
    if q_got is not None:
        assert_allclose(q_got, q, rtol=1e-6)
    if expect[1] is None:
        assert rates_got is None
    else:
        assert_allclose(rates_got, expect[1], rtol=1e-6)
    assert thrust_got == (None if expect[2] is None else pytest.approx(expect[2]))


def test_heartbeat_flags_follow_mode_and_arming(core: MavlinkVehicle) -> None:
    def hb() -> Any:
        _run(core, 0.01)
        ack, m = _send(core, _req(mavlink.MAVLINK_MSG_ID_HEARTBEAT))
        assert (ack.get_type(), ack.result, m.get_type()) == ("COMMAND_ACK", 0, "HEARTBEAT")
        return m

    m = hb()
    assert (m.custom_mode, m.system_status) == (FlightMode.CRUISE, mavlink.MAV_STATE_STANDBY)
    assert m.base_mode == (
        mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
    )
    core.vehicle.arm(True)
    core.vehicle.set_mode(FlightMode.LOITER)
    m = hb()
    assert m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert m.base_mode & mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
    assert (m.custom_mode, m.system_status) == (FlightMode.LOITER, mavlink.MAV_STATE_ACTIVE)


def _req(msg_id: int) -> Any:
    return mavlink.MAVLink_command_long_message(SYSID, 1, 512, 0, msg_id, 0, 0, 0, 0, 0, 0)


def test_a_handler_bug_is_counted_not_raised(
    core: MavlinkVehicle, monkeypatch: pytest.MonkeyPatch
) -> None:
    def broken(armed: bool) -> bool:
        raise RuntimeError("simulated bug")

    monkeypatch.setattr(core.vehicle, "arm", broken)
    arm = mavlink.MAVLink_command_long_message(SYSID, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    assert _send(core, arm) == []
    assert core.counters.handler_errors == 1
    (pv,) = _send(core, mavlink.MAVLink_param_request_read_message(SYSID, 1, b"THR_MIN", -1))
    assert pv.param_value == 0.0


def _reposition(
    core: MavlinkVehicle,
    lat: float,
    lon: float,
    z: float,
    frame: int = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    flags: float = 0.0,
    ccw: float = 0.0,
) -> int:
    msg = mavlink.MAVLink_command_int_message(
        SYSID, 1, frame, mavlink.MAV_CMD_DO_REPOSITION, 0, 0, -1.0, flags, 0.0, ccw,
        round(lat * 1e7), round(lon * 1e7), z,
    )  # fmt: skip
    (ack,) = _send(core, msg)
    assert (ack.get_type(), ack.command) == ("COMMAND_ACK", mavlink.MAV_CMD_DO_REPOSITION)
    return int(ack.result)


def test_do_reposition_moves_the_guided_waypoint_as_arduplane(core: MavlinkVehicle) -> None:
    """COMMAND_INT DO_REPOSITION: FAILED outside GUIDED (unless it asks for the mode change),
    DENIED for bad positions and frames (each counted), ACCEPTED in GUIDED; the point is 500 m
    north of home and 150 m up, above home (relative frames) or above sea level (global)."""
    v, c = core.vehicle, core.vehicle.config
    lat, lon, _ = pymap3d.ned2geodetic(500.0, 0.0, 0.0, c.home_lat_deg, c.home_lon_deg, 0.0)
    assert _reposition(core, lat, lon, 150.0) == mavlink.MAV_RESULT_FAILED  # not armed, CRUISE
    v.arm(True)
    assert _reposition(core, lat, lon, 150.0) == mavlink.MAV_RESULT_FAILED  # armed, CRUISE
    assert v.mode == FlightMode.CRUISE
    rejected = core.counters.rejected_values
    for bad in (
        {"lat": 91.0},
        {"lon": 181.0},
        {"lat": 0.0, "lon": 0.0},
        {"z": math.nan},
        {"z": 90000.0},
        {"frame": mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT},
        {"frame": mavlink.MAV_FRAME_LOCAL_NED},
    ):
        args = {"lat": lat, "lon": lon, "z": 150.0, **bad}
        frame = int(args.pop("frame", mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT))
        assert _reposition(core, frame=frame, **args) == mavlink.MAV_RESULT_DENIED, bad
    assert core.counters.rejected_values == rejected + 7
    # the change-mode flag enters GUIDED first
    flag = mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
    assert _reposition(core, lat, lon, 150.0, flags=flag) == mavlink.MAV_RESULT_ACCEPTED
    assert v.mode == FlightMode.GUIDED
    n, e, d = v.guided_waypoint_ned
    assert (n, e, d) == pytest.approx((500.0, 0.0, -150.0), abs=0.02)
    # in GUIDED, the absolute frame: 150 m above home is home's altitude + 150 m
    z_amsl = c.home_alt_m + 150.0
    ok = _reposition(core, lat, lon, z_amsl, frame=mavlink.MAV_FRAME_GLOBAL, ccw=1.0)
    assert ok == mavlink.MAV_RESULT_ACCEPTED
    assert v.guided_waypoint_ned == pytest.approx((500.0, 0.0, -150.0), abs=0.02)
    assert v._guided_wp_dir == -1.0  # param4 non-zero: counter-clockwise


def test_unsigned_reposition_is_refused_on_a_signing_autopilot() -> None:
    """DO_REPOSITION changes where the aircraft goes: with signing required, it is not one of
    the reads an unsigned frame may make."""
    msg = mavlink.MAVLink_command_int_message(
        SYSID, 1, 6, mavlink.MAV_CMD_DO_REPOSITION, 0, 0, -1, 0, 0, 0, 1, 1, 100.0
    )
    assert not only_reads(msg)
