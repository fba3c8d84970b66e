"""Tests of the companion's MAVLink adapter (`swarm_companion.link`).

Three layers: the pure parts (mode numbers, setpoint checks, the clock estimator) on
hand-made numbers; a scripted fake PX4 on a loopback UDP socket (bad frames, decoy ACKs,
exact message contents); and real `sim-autopilot` processes at a speed-up, where every wait
is on a condition or on the autopilot's clock with a bounded timeout.
"""

from __future__ import annotations

import math
import queue
import select
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
from numpy.testing import assert_allclose

from swarm_companion import frames
from swarm_companion.clock import ClockEstimator, RateMeter
from swarm_companion.link import AutopilotLink
from swarm_companion.link_types import (
    IGNORE_BODY_RATES,
    CommandResult,
    LinkConfig,
    LinkError,
    ModeEventKind,
    SetpointError,
    attitude_type_mask,
    check_setpoint,
)
from swarm_companion.mav import mavlink, mavutil
from swarm_companion.modes import (
    AutopilotKind,
    FlightMode,
    decode_mode,
    px4_custom_mode,
    set_mode_params,
)

SIM_SPEEDUP = 5.0
LINK_THREAD_PREFIX = "mavlink-link"


def _link_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith(LINK_THREAD_PREFIX)]


# ------------------------------------------------------------------------------------------------
# Pure parts
# ------------------------------------------------------------------------------------------------


def test_arduplane_mode_numbers() -> None:
    expected = {
        FlightMode.GUIDED: 15,
        FlightMode.AUTO: 10,
        FlightMode.LOITER: 12,
        FlightMode.RTL: 11,
        FlightMode.CRUISE: 7,
    }
    for mode, number in expected.items():
        assert set_mode_params(AutopilotKind.ARDUPILOT, mode) == (1.0, float(number), 0.0)
        assert decode_mode(AutopilotKind.ARDUPILOT, number) is mode
    assert decode_mode(AutopilotKind.ARDUPILOT, 5) is FlightMode.OTHER  # FBWA


def test_px4_mode_numbers() -> None:
    # custom_mode = main << 16 | sub << 24 (px4_custom_mode.h)
    assert px4_custom_mode(6, 0) == 393216
    assert px4_custom_mode(4, 4) == 67371008
    assert set_mode_params(AutopilotKind.PX4, FlightMode.GUIDED) == (1.0, 6.0, 0.0)
    assert set_mode_params(AutopilotKind.PX4, FlightMode.AUTO) == (1.0, 4.0, 4.0)
    assert set_mode_params(AutopilotKind.PX4, FlightMode.LOITER) == (1.0, 4.0, 3.0)
    assert set_mode_params(AutopilotKind.PX4, FlightMode.RTL) == (1.0, 4.0, 5.0)
    assert decode_mode(AutopilotKind.PX4, 393216) is FlightMode.GUIDED
    assert decode_mode(AutopilotKind.PX4, px4_custom_mode(4, 3)) is FlightMode.LOITER
    assert decode_mode(AutopilotKind.PX4, px4_custom_mode(4, 5)) is FlightMode.RTL
    assert decode_mode(AutopilotKind.PX4, px4_custom_mode(4, 2)) is FlightMode.OTHER  # takeoff
    with pytest.raises(ValueError, match="CRUISE cannot be commanded on a px4"):
        set_mode_params(AutopilotKind.PX4, FlightMode.CRUISE)


def test_setpoint_check_and_type_mask() -> None:
    q, thrust, rates = check_setpoint([1.2, 0.0, 0.0, 0.0], 0.5, None)
    assert q == (1.0, 0.0, 0.0, 0.0)
    assert (thrust, rates) == (0.5, None)
    with pytest.raises(SetpointError, match="q_body_to_ned is not finite"):
        check_setpoint([math.nan, 0.0, 0.0, 1.0], 0.5, None)
    with pytest.raises(SetpointError, match=r"thrust 1\.2 outside 0\.\.1"):
        check_setpoint([1.0, 0.0, 0.0, 0.0], 1.2, None)
    with pytest.raises(SetpointError, match="thrust is not a finite"):
        check_setpoint([1.0, 0.0, 0.0, 0.0], math.inf, None)
    with pytest.raises(SetpointError, match="body_rates is not finite"):
        check_setpoint([1.0, 0.0, 0.0, 0.0], 0.5, [0.0, math.nan, 0.0])
    with pytest.raises(SetpointError, match="4 components"):
        check_setpoint([1.0, 0.0, 0.0], 0.5, None)
    with pytest.raises(SetpointError, match=r"norm 0\.1 is not near 1"):
        check_setpoint([0.1, 0.0, 0.0, 0.0], 0.5, None)
    assert attitude_type_mask(False) == IGNORE_BODY_RATES == 1 | 2 | 4
    assert attitude_type_mask(True) == 0


@pytest.mark.parametrize("rate", [1.0, 10.0, 0.5])
def test_clock_estimator_recovers_rate_and_offset(rate: float) -> None:
    rng = np.random.default_rng(7)
    clock = ClockEstimator(window_s=2.0)
    t0_local, t0_ap = 1000.0, 42.0
    for k in range(600):  # 150 Hz of stamps for 4 s of local time, 0..2 ms latency
        local = t0_local + k / 150.0
        stamp = t0_ap + rate * local - rate * t0_local  # autopilot time when it was sent
        clock.add(local + float(rng.uniform(0.0, 0.002)), stamp)
    assert clock.locked
    assert_allclose(clock.rate, rate, rtol=5e-3)
    local_now = t0_local + 4.0
    true_now = t0_ap + rate * 4.0
    # the upper envelope leaves at most the smallest latency (< 2 ms local) as a bias
    assert abs(clock.estimate(local_now) - true_now) <= rate * 0.002 + 1e-6


def test_clock_estimator_before_lock_and_after_jump() -> None:
    clock = ClockEstimator(min_span_s=0.2)
    assert math.isnan(clock.estimate(0.0))
    clock.add(10.0, 5.0)
    clock.add(10.05, 5.5)  # 10x, but only 0.05 s of span: rate assumed 1
    assert not clock.locked
    assert clock.rate == 1.0
    assert_allclose(clock.estimate(10.15), 5.5 + 0.1)
    assert clock.add(10.06, 0.1) is True  # autopilot rebooted: time went back 5.4 s
    assert clock.resets == 1
    assert len(clock) == 1
    assert_allclose(clock.estimate(10.16), 0.2)


def _locked_at_10x(clock: ClockEstimator, n: int = 50) -> tuple[float, float]:
    """Feed ``n`` samples 20 ms apart at 10 autopilot s per local s; the last (local, ap)."""
    for k in range(n):
        clock.add(100.0 + 0.02 * k, 5.0 + 0.2 * k)
    assert clock.locked and clock.rate == pytest.approx(10.0, rel=1e-9)
    return 100.0 + 0.02 * (n - 1), 5.0 + 0.2 * (n - 1)


def test_clock_estimator_rides_out_a_held_up_reader() -> None:
    # at a speed-up of 10 the reader is held up for 150 ms, then reads the 7 datagrams that
    # waited, all at once: their stamps lag the line by up to 1.4 s, yet nothing restarted
    clock = ClockEstimator()
    last_l, last_a = _locked_at_10x(clock)
    resume = last_l + 0.15
    for k in range(1, 8):
        assert clock.add(resume + 1e-5 * k, last_a + 0.2 * k) is False
    assert clock.resets == 0
    # the freshest of them is on the line again: the estimate holds, to a step (0.1 s of
    # autopilot time at 10x: it was sent 10 ms before the reader woke)
    truth = last_a + 10.0 * (resume - last_l)
    assert abs(clock.estimate(resume) - truth) <= 0.101  # (+ the 70 us the reads took)
    assert clock.rate == pytest.approx(10.0, rel=1e-9)


def test_clock_estimator_restarts_when_the_lag_lasts_and_keeps_the_rate() -> None:
    clock = ClockEstimator(reset_confirm_s=0.05)
    last_l, last_a = _locked_at_10x(clock)
    # the simulator pauses for 0.5 s (it sends nothing), then goes on from where it stopped:
    # its stamps lag the line by 5 s, and still do 0.05 s later, so the estimate restarts
    resume = last_l + 0.5
    restarted = [k for k in range(8) if clock.add(resume + 0.02 * k, last_a + 0.2 * (k + 1))]
    assert restarted == [3]  # the first sample 0.05 s after the lag began (0.06 s)
    assert clock.resets == 1
    # the rate measured before the pause stands until it is measured again
    t = resume + 0.02 * 7
    assert not clock.locked
    assert clock.rate == pytest.approx(10.0, rel=1e-9)
    assert clock.estimate(t + 0.01) == pytest.approx(last_a + 0.2 * 8 + 0.1, abs=1e-9)


def test_clock_estimator_restarts_at_once_on_a_reboot_or_a_leap() -> None:
    clock = ClockEstimator()
    last_l, _ = _locked_at_10x(clock)
    assert clock.add(last_l + 0.02, 0.05) is True  # time went back: a reboot
    assert clock.resets == 1 and len(clock) == 1
    assert clock.rate == pytest.approx(10.0, rel=1e-9)  # (a rebooted SITL keeps its speed-up)
    clock2 = ClockEstimator()
    last_l, last_a = _locked_at_10x(clock2)
    assert clock2.add(last_l + 0.02, last_a + 100.0) is True  # a leap ahead
    assert clock2.resets == 1


def test_clock_estimator_takes_a_repeated_pair_once() -> None:
    # the frames of one datagram carry the same (receive, autopilot) times: feeding each
    # pair twice, a reboot jump among them, gives what feeding it once gives
    once, twice = ClockEstimator(min_span_s=0.2), ClockEstimator(min_span_s=0.2)
    pairs = [(10.0 + 0.02 * k, 5.0 + 0.02 * k) for k in range(30)] + [(10.6, 0.1), (10.62, 0.12)]
    for local, ap in pairs:
        assert once.add(local, ap) == twice.add(local, ap)
        assert twice.add(local, ap) is False
    assert (
        (once.resets, len(once), once.rate) == (twice.resets, len(twice), twice.rate) == (1, 2, 1.0)
    )
    assert once.estimate(10.7) == twice.estimate(10.7)


def test_rate_meter() -> None:
    meter = RateMeter(n=64)
    assert math.isnan(meter.rate_hz())
    for k in range(100):
        meter.add(3.0 + 0.02 * k)
    assert_allclose(meter.rate_hz(), 50.0, rtol=1e-9)


def test_config_errors_name_the_field() -> None:
    with pytest.raises(ValueError, match=r"LinkConfig.system_id: expected an integer 1..255"):
        LinkConfig("udpout:127.0.0.1:1", system_id=0)
    with pytest.raises(ValueError, match=r"LinkConfig.ack_timeout_s"):
        LinkConfig("udpout:127.0.0.1:1", ack_timeout_s=math.nan)
    with pytest.raises(ValueError, match=r"streams_hz\[74\]"):
        LinkConfig("udpout:127.0.0.1:1", streams_hz={74: math.inf})
    with pytest.raises(ValueError, match=r"LinkConfig\.connection"):
        LinkConfig("")


def test_unopenable_connection_is_a_link_error() -> None:
    link = AutopilotLink(LinkConfig("/nonexistent/ttyCOMPANION", baud=921600))
    with pytest.raises(LinkError, match=r"cannot open MAVLink connection '/nonexistent/ttyC"):
        link.open()
    assert not link.is_open
    assert _link_threads() == []


def test_silent_port_times_out_and_cleans_up(free_udp_port: Callable[[], int]) -> None:
    port = free_udp_port()
    cfg = LinkConfig(f"udpout:127.0.0.1:{port}", heartbeat_timeout_s=0.3)
    t0 = time.monotonic()
    with pytest.raises(LinkError, match=r"no HEARTBEAT from system 1 component 1 .* 0.3 s"):
        AutopilotLink(cfg).open()
    assert 0.3 <= time.monotonic() - t0 < 3.0
    assert _link_threads() == []


# ------------------------------------------------------------------------------------------------
# A scripted fake PX4 on loopback UDP
# ------------------------------------------------------------------------------------------------


class FakePX4:
    """A scripted autopilot: streams attitude/position at 50 Hz wall, answers COMMAND_LONG.

    `results` maps a command id to the MAV_RESULT to answer with (None: stay silent);
    DO_SET_MODE, when accepted, switches the reported custom mode. Everything received is
    put on `rx` (a queue of decoded messages).
    """

    def __init__(self, sysid: int = 1) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = int(self.sock.getsockname()[1])
        self.sysid = sysid
        self._packer = mavlink.MAVLink(None, sysid, 1)
        self._parser = mavlink.MAVLink(None, 0, 0)
        self._parser.robust_parsing = True
        self.peer: tuple[str, int] | None = None
        self.rx: queue.Queue[Any] = queue.Queue()
        self.results: dict[int, int | None] = {}
        self.decoy_ack = False
        self.custom_mode = px4_custom_mode(4, 4)  # AUTO.MISSION
        self.q = [1.0, 0.0, 0.0, 0.0]
        self._t0 = time.monotonic()
        self._stop = threading.Event()
        self._pause = threading.Event()  # set: no telemetry of its own
        self._paused = threading.Event()  # the telemetry loop saw it
        self._lock = threading.Lock()
        self._threads = [
            threading.Thread(target=self._recv_loop, name="fake-px4-rx"),
            threading.Thread(target=self._stream_loop, name="fake-px4-tx"),
        ]
        for t in self._threads:
            t.start()

    def time_boot_ms(self) -> int:
        return int((time.monotonic() - self._t0) * 1000.0)

    def send(self, msg: Any, srcsys: int | None = None) -> None:
        with self._lock:
            packer = self._packer if srcsys is None else mavlink.MAVLink(None, srcsys, 1)
            buf = msg.pack(packer)
            self._packer.seq = (self._packer.seq + 1) % 256
            peer = self.peer
        if peer is not None:
            self.sock.sendto(buf, peer)

    def pause_telemetry(self) -> None:
        """Stop the 50 Hz telemetry; returns once the last of it has been sent."""
        self._pause.set()
        assert self._paused.wait(2.0), "fake PX4: telemetry did not pause"

    def send_raw(self, data: bytes) -> None:
        assert self.peer is not None
        self.sock.sendto(data, self.peer)

    def heartbeat(self) -> None:
        self.send(
            mavlink.MAVLink_heartbeat_message(
                mavlink.MAV_TYPE_FIXED_WING,
                mavlink.MAV_AUTOPILOT_PX4,
                mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED,
                self.custom_mode,
                mavlink.MAV_STATE_ACTIVE,
                3,
            )
        )

    def _stream_loop(self) -> None:
        k = 0
        while not self._stop.wait(0.02):  # the fake's own 50 Hz telemetry tick
            if self._pause.is_set():
                self._paused.set()
                continue
            if self.peer is None:
                continue
            tb = self.time_boot_ms()
            if k % 10 == 0:
                self.heartbeat()
            w, x, y, z = self.q
            self.send(mavlink.MAVLink_attitude_quaternion_message(tb, w, x, y, z, 0.0, 0.0, 0.0))
            self.send(
                mavlink.MAVLink_global_position_int_message(
                    tb, -353632608, 1491676573, 1000000, 100000, 2000, 0, 0, 9000
                )
            )
            k += 1

    def _recv_loop(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.sock], [], [], 0.5)
            if not ready or self._stop.is_set():
                continue
            data, addr = self.sock.recvfrom(65535)
            self.peer = addr
            rx_s = time.monotonic()
            for m in self._parser.parse_buffer(data) or []:
                m.rx_s = rx_s
                self.rx.put(m)
                if m.get_type() == "COMMAND_LONG":
                    self._answer(m)

    def _answer(self, m: Any) -> None:
        result = self.results.get(int(m.command), mavlink.MAV_RESULT_ACCEPTED)
        if result is None:
            return
        if self.decoy_ack:  # an ACK for a ground station first: must not be taken as ours
            self.send(
                mavlink.MAVLink_command_ack_message(
                    m.command, mavlink.MAV_RESULT_DENIED, 0, 0, 255, 190
                )
            )
        self.send(
            mavlink.MAVLink_command_ack_message(
                m.command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()
            )
        )
        if m.command == mavlink.MAV_CMD_DO_SET_MODE and result == mavlink.MAV_RESULT_ACCEPTED:
            self.custom_mode = px4_custom_mode(int(m.param2), int(m.param3))
            self.heartbeat()

    def expect(self, mtype: str, timeout_s: float = 2.0) -> Any:
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"fake PX4: no {mtype} within {timeout_s} s")
            try:
                m = self.rx.get(timeout=left)
            except queue.Empty:
                continue
            if m.get_type() == mtype:
                return m

    def drain(self, mtype: str) -> list[Any]:
        out: list[Any] = []
        while True:
            try:
                m = self.rx.get_nowait()
            except queue.Empty:
                return out
            if m.get_type() == mtype:
                out.append(m)

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=5.0)
        self.sock.close()


@pytest.fixture
def fake_px4() -> Iterator[FakePX4]:
    fake = FakePX4()
    try:
        yield fake
    finally:
        fake.close()


def _open(cfg: LinkConfig) -> AutopilotLink:
    return AutopilotLink(cfg).open()


def test_fake_px4_heartbeat_modes_setpoints(fake_px4: FakePX4) -> None:
    fake = fake_px4
    cfg = LinkConfig(f"udpout:127.0.0.1:{fake.port}", heartbeat_timeout_s=5.0)
    with AutopilotLink(cfg) as link:
        hb = fake.expect("HEARTBEAT")
        assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 191)
        assert (hb.type, hb.autopilot) == (18, mavlink.MAV_AUTOPILOT_INVALID)
        assert link.autopilot_kind is AutopilotKind.PX4
        assert link.mode() is FlightMode.AUTO
        assert set(link.stream_results().values()) == {CommandResult.ACCEPTED}
        fake.drain("COMMAND_LONG")

        fake.decoy_ack = True
        assert link.set_mode(FlightMode.LOITER) is CommandResult.ACCEPTED
        cmd = fake.expect("COMMAND_LONG")
        assert (cmd.command, cmd.param1, cmd.param2, cmd.param3) == (176, 1.0, 4.0, 3.0)
        assert (cmd.target_system, cmd.target_component) == (1, 1)
        assert link.wait_mode(FlightMode.LOITER, 2.0)

        # PX4 wants the setpoint stream before OFFBOARD: sending before the request works
        assert link.send_attitude_target([1.0, 0.0, 0.0, 0.0], 0.4) is True
        assert link.request_guided() is CommandResult.ACCEPTED
        assert link.engaged
        assert fake.custom_mode == px4_custom_mode(6, 0)
        kinds = [e.kind for e in link.drain_events()]
        assert kinds == [ModeEventKind.CHANGED, ModeEventKind.ENGAGED]

        fake.drain("SET_ATTITUDE_TARGET")
        q = frames.euler_to_quat(math.radians(20.0), math.radians(5.0), 0.0)
        assert link.send_attitude_target(q, 0.55) is True
        sat = fake.expect("SET_ATTITUDE_TARGET")
        assert sat.type_mask == 7
        assert_allclose(sat.q, q, atol=1e-6)
        assert_allclose(sat.thrust, 0.55, atol=1e-6)
        assert (sat.target_system, sat.target_component) == (1, 1)
        # on the autopilot's time base: within 60 ms of the fake's clock (50 Hz stamps)
        assert abs(sat.time_boot_ms - fake.time_boot_ms()) <= 60
        assert link.send_attitude_target(q, 0.5, body_rates=[0.1, 0.0, -0.2]) is True
        sat = fake.expect("SET_ATTITUDE_TARGET")
        assert sat.type_mask == 0
        assert_allclose([sat.body_roll_rate, sat.body_yaw_rate], [0.1, -0.2], atol=1e-6)
        # no thrust: "hold airspeed", the ignore-thrust bit and a zero thrust field
        assert link.send_attitude_target(q, None) is True
        sat = fake.expect("SET_ATTITUDE_TARGET")
        assert (sat.type_mask, sat.thrust) == (7 | 64, 0.0)

        assert link.send_attitude_target([math.nan, 0.0, 0.0, 1.0], 0.5) is False
        assert link.send_attitude_target(q, 1.5) is False

        # the operator switches to AUTO.LOITER: the next setpoint is suppressed
        fake.custom_mode = px4_custom_mode(4, 3)
        fake.heartbeat()
        assert link.wait_event(2.0)
        (ev,) = link.drain_events()
        assert (ev.kind, ev.mode, ev.previous_mode) == (
            ModeEventKind.TAKEOVER,
            FlightMode.LOITER,
            FlightMode.GUIDED,
        )
        assert link.taken_over
        assert link.send_attitude_target(q, 0.5) is False
        c = link.counters()
        assert (c.setpoints_sent, c.setpoints_rejected, c.setpoints_suppressed) == (4, 2, 1)
        assert c.command_results["MAV_CMD_DO_SET_MODE:ACCEPTED"] == 2
        assert c.command_results["MAV_CMD_SET_MESSAGE_INTERVAL:ACCEPTED"] == 4
        assert fake.drain("SET_ATTITUDE_TARGET") == []
        # the companion's HEARTBEAT period: 1 s of wall time
        first = fake.expect("HEARTBEAT", 2.0)
        second = fake.expect("HEARTBEAT", 2.0)
        assert_allclose(second.rx_s - first.rx_s, 1.0, atol=0.1)
        assert (second.type, second.autopilot) == (18, mavlink.MAV_AUTOPILOT_INVALID)


def test_fake_bad_input_is_counted_not_fatal(fake_px4: FakePX4) -> None:
    fake = fake_px4
    with _open(LinkConfig(f"udpout:127.0.0.1:{fake.port}")) as link:
        before = link.counters()
        good = mavlink.MAVLink_attitude_quaternion_message(1, 1.0, 0.0, 0.0, 0.0, 0, 0, 0)
        frame = bytearray(good.pack(mavlink.MAVLink(None, 1, 1)))
        frame[-1] ^= 0xFF  # break the CRC
        fake.send_raw(bytes(frame))
        fake.send_raw(b"\xfd\x10\x00\x00" + bytes(range(40)))  # garbage after a v2 magic
        # one valid frame from another system, one NaN attitude from the autopilot
        fake.send(mavlink.MAVLink_attitude_quaternion_message(5, 1, 0, 0, 0, 0, 0, 0), srcsys=7)
        nan_q = mavlink.MAVLink_attitude_quaternion_message(5, math.nan, 0, 0, 0, 0, 0, 0)
        fake.send(nan_q)
        # the link lives on: wait for 0.3 s of fresh autopilot time to arrive after that
        t = link.autopilot_time_s()
        assert link.wait_autopilot_time(t + 0.3, 3.0)
        s0 = link.own_state()
        assert s0 is not None
        assert link.wait_autopilot_time(t + 0.5, 3.0)
        s1 = link.own_state()
        assert s1 is not None and s1.attitude_rx_s > s0.attitude_rx_s
        c = link.counters()
        assert c.rx_bad_frames - before.rx_bad_frames >= 2
        assert c.rx_other_source - before.rx_other_source == 1
        assert c.rx_bad_values - before.rx_bad_values == 1
        assert c.rx_errors == 0
        assert all(math.isfinite(v) for v in s1.q_body_to_ned)


def test_many_frames_in_one_datagram_are_each_read(fake_px4: FakePX4) -> None:
    """ArduPilot's SITL packs a loop's frames into one datagram: every frame counts, in order,
    whether the fast decoder or pymavlink reads it."""
    fake = fake_px4
    with _open(LinkConfig(f"udpout:127.0.0.1:{fake.port}")) as link:
        assert link.wait_state(lambda st: True, 3.0) is not None
        fake.pause_telemetry()  # from here on the datagram below is the last one
        before = link.counters()
        me, other = mavlink.MAVLink(None, 1, 1), mavlink.MAVLink(None, 7, 1)
        tb = fake.time_boot_ms()
        bad = bytearray(
            mavlink.MAVLink_attitude_quaternion_message(tb, 1, 0, 0, 0, 0, 0, 0).pack(me)
        )
        bad[-1] ^= 0xFF
        q = (0.9238795, 0.3826834, 0.0, 0.0)  # 45 deg of roll
        frames = [
            mavlink.MAVLink_attitude_quaternion_message(tb, 1, 0, 0, 0, 0, 0, 0).pack(other),
            bytes(bad),
            mavlink.MAVLink_attitude_quaternion_message(tb, *q, 0.1, 0.2, 0.3).pack(me),
            mavlink.MAVLink_global_position_int_message(
                tb, -350000000, 1490000000, 900000, 100000, 100, 200, -300, 9000
            ).pack(me),
            mavlink.MAVLink_vfr_hud_message(23.5, 24.0, 90, 55, 900.0, 3.0).pack(me),
        ]
        fake.send_raw(b"".join(bytes(f) for f in frames))
        s = link.wait_state(lambda st: st.lat_deg == -35.0 and st.airspeed_mps == 23.5, 3.0)
        assert s is not None
        assert s.q_body_to_ned == pytest.approx(q, abs=1e-6)
        assert s.omega_body_radps == pytest.approx((0.1, 0.2, 0.3), abs=1e-6)
        assert s.vel_ned_mps == pytest.approx((1.0, 2.0, -3.0))
        c = link.counters()  # (the fake's telemetry has neither)
        assert c.rx_other_source - before.rx_other_source == 1
        assert c.rx_bad_frames - before.rx_bad_frames == 1


def test_fake_autopilot_time_jumps_restart_the_clock(fake_px4: FakePX4) -> None:
    fake = fake_px4
    with _open(LinkConfig(f"udpout:127.0.0.1:{fake.port}")) as link:
        assert link.counters().clock_resets == 0
        fake._t0 -= 100.0  # autopilot time leaps 100 s ahead (a paused, resumed simulator)
        s = link.wait_state(lambda s: s.time_boot_s > 50.0, 2.0)
        assert s is not None
        assert link.counters().clock_resets == 1
        assert_allclose(link.autopilot_time_s(), fake.time_boot_ms() * 1e-3, atol=0.05)
        fake._t0 = time.monotonic()  # the autopilot rebooted: its time starts again from 0
        s = link.wait_state(lambda s: s.time_boot_s < 1.0, 2.0)
        assert s is not None
        assert link.counters().clock_resets == 2
        assert_allclose(link.autopilot_time_s(), fake.time_boot_ms() * 1e-3, atol=0.05)


def test_fake_command_timeout_retries(fake_px4: FakePX4) -> None:
    fake = fake_px4
    cfg = LinkConfig(f"udpout:127.0.0.1:{fake.port}", ack_timeout_s=0.1, command_retries=3)
    with _open(cfg) as link:
        fake.drain("COMMAND_LONG")
        fake.results[mavlink.MAV_CMD_COMPONENT_ARM_DISARM] = None
        t0 = time.monotonic()
        assert link.arm(True) is CommandResult.TIMEOUT
        assert 0.4 <= time.monotonic() - t0 < 2.0
        sent = fake.drain("COMMAND_LONG")
        assert [m.confirmation for m in sent] == [0, 1, 2, 3]
        assert link.counters().command_results["MAV_CMD_COMPONENT_ARM_DISARM:TIMEOUT"] == 1
        fake.results[mavlink.MAV_CMD_COMPONENT_ARM_DISARM] = mavlink.MAV_RESULT_DENIED
        assert link.arm(True) is CommandResult.DENIED


# ------------------------------------------------------------------------------------------------
# Against real sim-autopilot processes
# ------------------------------------------------------------------------------------------------


@pytest.fixture
def start_sim(free_udp_port: Callable[[], int]) -> Iterator[Callable[..., int]]:
    """Start `sim-autopilot` on a free port; returns the port once it listens."""
    procs: list[subprocess.Popen[str]] = []
    drains: list[threading.Thread] = []

    def start(speedup: float = SIM_SPEEDUP, *extra: str) -> int:
        port = free_udp_port()
        cmd = [
            sys.executable,
            "-m",
            "sim_autopilot.cli",
            "--mavlink",
            f"udpin:127.0.0.1:{port}",
            "--speedup",
            str(speedup),
            *extra,
        ]
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        procs.append(proc)
        lines: queue.Queue[str | None] = queue.Queue()

        def drain() -> None:
            assert proc.stderr is not None
            for line in proc.stderr:
                lines.put(line)
            lines.put(None)

        th = threading.Thread(target=drain, name="sim-stderr", daemon=True)
        th.start()
        drains.append(th)
        deadline = time.monotonic() + 60.0
        while True:
            line = lines.get(timeout=max(deadline - time.monotonic(), 0.01))
            if line is None:
                raise AssertionError(f"sim-autopilot exited early: {proc.wait()}")
            if "listening on udp" in line:
                return port

    try:
        yield start
    finally:
        for proc in procs:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        for th in drains:
            th.join(timeout=5)
        for proc in procs:
            if proc.stderr is not None:
                proc.stderr.close()


@pytest.fixture
def sim_link(start_sim: Callable[..., int]) -> Iterator[AutopilotLink]:
    port = start_sim(SIM_SPEEDUP)
    link = AutopilotLink(LinkConfig(f"udpout:127.0.0.1:{port}"))
    link.open()
    try:
        yield link
    finally:
        link.close()


def _roll_deg(link: AutopilotLink) -> float:
    s = link.own_state()
    assert s is not None
    roll, _, _ = frames.quat_to_euler(s.q_body_to_ned)
    return math.degrees(float(roll))


def _stream(link: AutopilotLink, q: np.ndarray, thrust: float, duration_s: float) -> int:
    """Send one setpoint every 0.02 s of autopilot time for `duration_s`; the count sent."""
    t0 = link.autopilot_time_s()
    sent = 0
    n = round(duration_s / 0.02)
    for k in range(1, n + 1):
        assert link.wait_autopilot_time(t0 + 0.02 * k, 2.0)
        sent += link.send_attitude_target(q, thrust)
    return sent


def _engage(link: AutopilotLink) -> None:
    assert link.arm(True) is CommandResult.ACCEPTED
    assert link.request_guided() is CommandResult.ACCEPTED
    assert link.engaged and link.mode() is FlightMode.GUIDED


@pytest.mark.process
def test_sim_heartbeat_type_and_stream_rates(sim_link: AutopilotLink) -> None:
    link = sim_link
    assert link.autopilot_kind is AutopilotKind.ARDUPILOT
    assert link.mode() is FlightMode.CRUISE
    s = link.own_state()
    assert s is not None and not s.armed and s.custom_mode == 7
    assert dict(link.stream_results()) == {
        mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: CommandResult.ACCEPTED,
        mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: CommandResult.ACCEPTED,
        mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: CommandResult.ACCEPTED,
        mavlink.MAVLINK_MSG_ID_VFR_HUD: CommandResult.ACCEPTED,
    }
    # 2 s of autopilot time so the rate meters (64 stamps) hold only post-request messages
    assert link.wait_autopilot_time(link.autopilot_time_s() + 2.0, 5.0)
    rates = link.message_rates_hz()
    for name in ("ATTITUDE_QUATERNION", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "VFR_HUD"):
        assert_allclose(rates[name], 50.0, rtol=0.10, err_msg=name)
    assert_allclose(rates["HEARTBEAT"], 1.0, rtol=0.25)
    # the sim's default start: 1000 m above home, 20 m/s, heading 90 deg (east)
    s = link.own_state()
    assert s is not None
    assert_allclose(s.alt_rel_m, 1000.0, atol=5.0)
    assert_allclose(s.airspeed_mps, 20.0, atol=1.0)
    assert_allclose(s.vel_ned_mps, [0.0, 20.0, 0.0], atol=1.0)
    assert_allclose(link.clock_rate(), SIM_SPEEDUP, rtol=0.03)
    c = link.counters()
    assert c.rx_bad_frames == c.rx_unknown == c.rx_bad_values == c.rx_errors == 0
    assert c.heartbeats_sent >= 1


@pytest.mark.process
def test_sim_guided_bank_20_deg(sim_link: AutopilotLink) -> None:
    link = sim_link
    _engage(link)
    (ev,) = link.drain_events()
    assert (ev.kind, ev.mode, ev.previous_mode) == (
        ModeEventKind.ENGAGED,
        FlightMode.GUIDED,
        FlightMode.CRUISE,
    )
    s = link.own_state()
    assert s is not None
    _, _, yaw = frames.quat_to_euler(s.q_body_to_ned)
    q = frames.euler_to_quat(math.radians(20.0), math.radians(3.0), float(yaw))
    assert _stream(link, q, 0.6, 3.0) == 150
    assert abs(_roll_deg(link) - 20.0) <= 2.0
    assert link.mode() is FlightMode.GUIDED
    assert link.counters().setpoints_sent == 150
    # the companion itself leaving GUIDED is a plain mode change, not a take-over
    assert link.set_mode(FlightMode.LOITER) is CommandResult.ACCEPTED
    assert link.wait_event(2.0)
    (ev,) = link.drain_events()
    assert (ev.kind, ev.mode) == (ModeEventKind.CHANGED, FlightMode.LOITER)
    assert not link.taken_over and not link.engaged
    assert link.send_attitude_target(q, 0.6) is True


@pytest.mark.process
def test_sim_operator_takeover(sim_link: AutopilotLink, start_sim: Callable[..., int]) -> None:
    link = sim_link
    _engage(link)
    assert [e.kind for e in link.drain_events()] == [ModeEventKind.ENGAGED]
    q = frames.euler_to_quat(math.radians(10.0), 0.0, math.radians(90.0))
    assert _stream(link, q, 0.6, 0.5) == 25
    port = int(link.config.connection.rsplit(":", 1)[1])
    operator = mavutil.mavlink_connection(
        f"udpout:127.0.0.1:{port}", source_system=255, source_component=190
    )
    try:
        mode_args = set_mode_params(AutopilotKind.ARDUPILOT, FlightMode.LOITER)
        operator.mav.command_long_send(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, *mode_args, 0, 0, 0, 0)
        t_cmd = time.monotonic()
        assert link.wait_event(2.0), "no ModeEvent within 2 s of the operator's command"
        took_s = time.monotonic() - t_cmd
        ack = operator.recv_match(type="COMMAND_ACK", blocking=True, timeout=2.0)
        assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED
    finally:
        operator.close()
    assert took_s < 1.0
    (ev,) = link.drain_events()
    assert (ev.kind, ev.mode, ev.custom_mode) == (ModeEventKind.TAKEOVER, FlightMode.LOITER, 12)
    assert link.taken_over and not link.engaged
    assert link.send_attitude_target(q, 0.6) is False
    c = link.counters()
    assert (c.setpoints_sent, c.setpoints_suppressed) == (25, 1)
    # the operator's ACK (addressed to 255/190) was not counted as an answer to us
    assert sum(c.command_results.values()) == 4 + 2
    # asking again re-engages, and setpoints flow again
    assert link.request_guided() is CommandResult.ACCEPTED
    assert link.send_attitude_target(q, 0.6) is True


@pytest.mark.process
def test_sim_guided_timeout_falls_back_to_loiter(sim_link: AutopilotLink) -> None:
    from sim_autopilot.params import PARAM_SPECS  # the simulator's default, for the bound

    timeout_s = next(p.default for p in PARAM_SPECS if p.name == "GUIDED_TIMEOUT_S")
    link = sim_link
    _engage(link)
    link.drain_events()
    q = frames.euler_to_quat(0.0, math.radians(2.0), math.radians(90.0))
    assert _stream(link, q, 0.6, 1.0) == 50
    # both ends on the autopilot's own stamps: the newest one when the last setpoint left,
    # and the newest one before the HEARTBEAT that reported LOITER (50 Hz: 20 ms apart)
    s = link.own_state()
    assert s is not None
    t_last = s.time_boot_s
    assert link.wait_event(timeout_s / link.clock_rate() + 3.0)
    (ev,) = link.drain_events()
    assert (ev.kind, ev.mode) == (ModeEventKind.TAKEOVER, FlightMode.LOITER)
    assert timeout_s - 0.03 <= ev.time_boot_s - t_last <= timeout_s + 0.2
    assert abs(ev.autopilot_time_s - ev.time_boot_s) <= 0.1


def _timesync_probe(
    sock: socket.socket, port: int, ts1: int, timeout_s: float
) -> tuple[int, float, float]:
    """Send TIMESYNC(tc1=0, ts1); (the reply's tc1 in ns, local send time, local receive time)."""
    packer = mavlink.MAVLink(None, 255, 190)
    parser = mavlink.MAVLink(None, 0, 0)
    buf = mavlink.MAVLink_timesync_message(0, ts1).pack(packer)
    t_send = time.monotonic()
    sock.sendto(buf, ("127.0.0.1", port))
    deadline = t_send + timeout_s
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise AssertionError("no TIMESYNC reply")
        ready, _, _ = select.select([sock], [], [], left)
        if not ready:
            continue
        data = sock.recv(65535)
        t_rx = time.monotonic()
        # cheap filter: MAVLink 2 frame whose message id (bytes 7..9) is TIMESYNC (111)
        if len(data) < 10 or data[0] != 0xFD or int.from_bytes(data[7:10], "little") != 111:
            continue
        msgs = parser.parse_buffer(data) or []
        for m in msgs:
            if m.get_type() == "TIMESYNC" and m.ts1 == ts1 and m.tc1 != 0:
                return int(m.tc1), t_send, t_rx


@pytest.mark.process
@pytest.mark.parametrize("speedup", [1.0, 10.0])
def test_sim_autopilot_time_tracks_time_boot(start_sim: Callable[..., int], speedup: float) -> None:
    """autopilot_time_s() against TIMESYNC replies (tc1 = the simulator's time, ns).

    Stated tolerance, in autopilot time, over 20 probes 50 ms (wall) apart: at least 16 have
    -2 ms - k (3 ms + h) <= estimate - tc1 <= 10 ms + 2 ms + k (3 ms + h), and all 20 are
    within 10 ms + 2 ms + k (60 ms + h), with k the speed-up and h half the probe's round trip
    in wall seconds (the reference is only known to within that). 10 ms is one simulation
    step: tc1 is the time of the last step taken, while the estimate runs on continuously
    between steps. 3 ms is the wall-clock scheduling jitter allowed to the simulator process
    on a loaded 2-core machine (a straight-line clock cannot predict it; at speed-up 10 it is
    worth 30 ms of autopilot time); 60 ms bounds a rare descheduling of either process. The
    median error must stay within 10 ms + k (1 ms + median h); the estimated rate within 5 %
    of the rate the probes measure; and the estimate at a message's arrival is never more
    than 2 ms + k * 2 ms before that message's own time_boot_ms.
    """
    port = start_sim(speedup)
    with _open(LinkConfig(f"udpout:127.0.0.1:{port}")) as link:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 0))
        errors, mids, refs, halves, tight = [], [], [], [], 0
        assert link.wait_autopilot_time(link.autopilot_time_s() + 0.5 * speedup, 5.0)  # warm up
        try:
            for k in range(20):
                assert link.wait_autopilot_time(link.autopilot_time_s() + 0.05 * speedup, 2.0)
                tc1_ns, t_send, t_rx = _timesync_probe(sock, port, 1000 + k, 2.0)
                mid, half_rtt = 0.5 * (t_send + t_rx), 0.5 * (t_rx - t_send)
                err = link.autopilot_time_at(mid) - tc1_ns * 1e-9
                errors.append(err)
                mids.append(mid)
                refs.append(tc1_ns * 1e-9)
                halves.append(half_rtt)
                slack = 0.002 + speedup * (0.003 + half_rtt)
                tight += -slack <= err <= 0.010 + slack
                assert abs(err) <= 0.012 + speedup * (0.060 + half_rtt), (k, err, half_rtt)
                st = link.own_state()
                assert st is not None
                lead = link.autopilot_time_at(st.attitude_rx_s) - st.attitude_time_boot_s
                assert lead >= -0.002 - 0.002 * speedup, (k, lead)
            rate_estimated = link.clock_rate()
        finally:
            sock.close()
    rate_measured = float(np.polyfit(mids, refs, 1)[0])
    assert_allclose(rate_estimated, rate_measured, rtol=0.05)
    assert_allclose(rate_measured, speedup, rtol=0.25)  # the simulator runs near its speed-up
    assert tight >= 16, np.round(np.array(errors) * 1e3, 1)
    assert abs(float(np.median(errors))) <= 0.010 + speedup * (0.001 + float(np.median(halves)))
    print(
        f"speedup {speedup}: rate {rate_estimated:.3f} (probes {rate_measured:.3f}),",
        "clock error ms",
        np.round(np.array(errors) * 1e3, 1),
    )


@pytest.mark.process
def test_close_stops_thread_and_wakes_waiters(start_sim: Callable[..., int]) -> None:
    port = start_sim(SIM_SPEEDUP)
    before = set(threading.enumerate())
    link = _open(LinkConfig(f"udpout:127.0.0.1:{port}"))
    assert len(_link_threads()) == 1
    woke: list[bool] = []
    waiter = threading.Thread(
        target=lambda: woke.append(link.wait_autopilot_time(link.autopilot_time_s() + 1e6, 30.0)),
        name="test-waiter",
    )
    waiter.start()
    t0 = time.monotonic()
    link.close()
    waiter.join(timeout=5.0)
    assert woke == [False] and time.monotonic() - t0 < 2.0
    link.close()  # idempotent
    assert not link.is_open
    assert _link_threads() == []
    left = [t for t in set(threading.enumerate()) - before if t.name != "sim-stderr"]
    assert left == []
    assert link.send_attitude_target([1.0, 0.0, 0.0, 0.0], 0.5) is False
