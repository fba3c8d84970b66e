"""Autopilot loops and modes on the full nonlinear model, in simulated time."""

from __future__ import annotations

import math

import numpy as np
import pymap3d
import pytest
from numpy.testing import assert_allclose

from sim_autopilot import autopilot as ap
from sim_autopilot.mission import MavCmd, MissionItem, nav_item
from sim_autopilot.modes import FlightMode
from sim_autopilot.params import ParamStore
from sim_autopilot.rotation import euler_to_quat
from sim_autopilot.vehicle import EventKind, SimVehicle, VehicleConfig

CFG = VehicleConfig(start_ned_m=(0.0, 0.0, -1000.0), heading_deg=90.0, airspeed_mps=20.0)


def _mission(
    points_ned: list[tuple[float, float, float]], cmds: list[MissionItem] | None = None
) -> list[MissionItem]:
    """Home + one NAV_WAYPOINT per local (north, east, alt above home) point."""
    items = [nav_item(0, MavCmd.NAV_WAYPOINT, CFG.home_lat_deg, CFG.home_lon_deg, 0.0)]
    for n, e, alt in points_ned:
        lat, lon, _ = pymap3d.ned2geodetic(
            n, e, 0.0, CFG.home_lat_deg, CFG.home_lon_deg, CFG.home_alt_m
        )
        items.append(nav_item(len(items), MavCmd.NAV_WAYPOINT, float(lat), float(lon), alt))
    return items


def _reached(events: list) -> list[int]:
    return [e.seq for e in events if e.kind == EventKind.ITEM_REACHED]


def test_transfer_coefficients_match_book_at_25mps() -> None:
    c = ap.transfer_coefficients(25.0)
    assert_allclose(
        [c.a_phi1, c.a_phi2, c.a_theta1, c.a_theta2, c.a_theta3],
        [22.629, 130.884, 5.295, 99.947, -36.112],
        atol=2e-3,
    )


def test_parameter_defaults_are_the_trim_model_design() -> None:
    p = ParamStore()
    for name, value in ap.design(20.0).gains.items():
        assert p[name] == value, name


@pytest.mark.parametrize("bank_deg", [30.0, -30.0])
def test_roll_step_settles_within_2pct_in_3s_with_small_overshoot(bank_deg: float) -> None:
    v = SimVehicle(CFG)
    v.arm(True)
    assert v.set_mode(FlightMode.GUIDED)
    q = euler_to_quat(math.radians(bank_deg), 0.1, 0.0)
    t, roll = [], []
    for _ in range(250):  # 5 s at 50 Hz
        assert v.set_attitude_target(q, None, None)
        v.step(2)
        s = v.snapshot()
        t.append(s.time_s)
        roll.append(math.degrees(s.roll_rad))
    r = np.array(roll) * math.copysign(1.0, bank_deg)
    outside = np.nonzero(np.abs(r - abs(bank_deg)) > 0.02 * abs(bank_deg))[0]
    settle_s = t[outside[-1] + 1] if len(outside) else 0.0
    assert settle_s < 3.0
    assert r.max() < 1.10 * abs(bank_deg)


def test_altitude_step_of_50m() -> None:
    v = SimVehicle(CFG)
    v.step(100)
    rate = v.params["CLIMB_RATE_MPS"]
    v._hold_alt_m = 1050.0
    v._cmd[0, ap.C_ALT] = 1050.0
    alt, va = [], []
    for _ in range(int((50.0 / rate + 20.0) / 0.1)):
        v.step(10)
        s = v.snapshot()
        alt.append(s.alt_rel_m)
        va.append(s.airspeed_mps)
    a = np.array(alt)
    first_in = int(np.argmax(np.abs(a - 1050.0) < 1.0)) * 0.1
    assert first_in < 50.0 / rate + 5.0
    assert a.max() < 1052.0
    assert abs(a[-1] - 1050.0) < 0.2
    assert min(va) > 19.0


def test_airspeed_step_of_5mps() -> None:
    v = SimVehicle(CFG)
    v.step(100)
    assert v.change_speed(25.0)
    va, alt = [], []
    for _ in range(150):
        v.step(10)
        s = v.snapshot()
        va.append(s.airspeed_mps)
        alt.append(s.alt_rel_m)
    a = np.array(va)
    first_in = int(np.argmax(np.abs(a - 25.0) < 0.25)) * 0.1
    assert first_in < 5.0
    assert a.max() < 25.5
    assert abs(a[-1] - 25.0) < 0.05
    assert max(abs(h - 1000.0) for h in alt) < 2.0


def test_guided_bank_20_thrust_07_then_timeout_to_loiter() -> None:
    v = SimVehicle(CFG)
    v.arm(True)
    assert v.set_mode(FlightMode.GUIDED)
    q = euler_to_quat(math.radians(20.0), 0.05, 0.0)
    t0 = v.time_s
    first_within = None
    t_last = t0
    for _ in range(200):  # 4 s at 50 Hz
        t_last = v.time_s
        assert v.set_attitude_target(q, None, 0.7)
        v.step(2)
        s = v.snapshot()
        if first_within is None and abs(math.degrees(s.roll_rad) - 20.0) < 2.0:
            first_within = s.time_s - t0
    assert first_within is not None and first_within < 3.0
    assert abs(math.degrees(v.snapshot().roll_rad) - 20.0) < 2.0
    assert v.snapshot().throttle == pytest.approx(0.7, abs=1e-9)
    v.drain_events()
    while v.mode == FlightMode.GUIDED and v.time_s - t_last < 5.0:
        v.step()
    assert v.mode == FlightMode.LOITER
    timeout = v.params["GUIDED_TIMEOUT_S"]
    assert timeout <= v.time_s - t_last <= timeout + 0.2
    texts = [e.text for e in v.drain_events() if e.kind == EventKind.STATUSTEXT]
    assert any("LOITER" in t for t in texts)


def test_a_lost_guided_stream_loiters_fs_guided_alt_m_higher() -> None:
    """FS_GUIDED_ALT_M = 30: the LOITER the lost stream leads to holds 30 m above the height
    the aircraft had then, and the aircraft climbs to it (CLIMB_RATE_MPS, 2 m/s: 15 s)."""
    p = ParamStore()
    p.update({"FS_GUIDED_ALT_M": 30.0})
    v = SimVehicle(CFG, params=p)
    v.arm(True)
    assert v.set_mode(FlightMode.GUIDED)
    q = euler_to_quat(0.0, 0.05, 0.0)
    for _ in range(50):  # 1 s of level setpoints
        assert v.set_attitude_target(q, None, 0.6)
        v.step(2)
    t_last = v.time_s
    while v.mode == FlightMode.GUIDED:
        v.step()
    s0 = v.snapshot()
    h0, t0 = s0.alt_rel_m, v.time_s
    n0, e0 = s0.pos_ned_m[0], s0.pos_ned_m[1]
    assert v.mode == FlightMode.LOITER and v.time_s - t_last <= v.params["GUIDED_TIMEOUT_S"] + 0.2
    assert v._hold_alt_m == pytest.approx(h0 + 30.0, abs=0.5)
    # straight on while it climbs: off the line of its course at loss by under 5 m, until
    # it is within 1.5 m of the height (the ramp takes 28.5 m / 2 m/s = 14.25 s to get there,
    # less what it was climbing at the loss; at 20 m/s some 280 m)
    cn, ce = math.cos(s0.course_rad), math.sin(s0.course_rad)
    while v.snapshot().alt_rel_m < h0 + 30.0 - 1.5:
        s = v.snapshot()
        assert abs(-(s.pos_ned_m[0] - n0) * ce + (s.pos_ned_m[1] - e0) * cn) < 5.0
        assert v.time_s - t0 < 15.0 + 10.0 + 0.1  # the climb's time is up at the latest
        v.step(5)
    t_up, s_up = v.time_s, v.snapshot()
    assert 13.5 <= t_up - t0
    assert (s_up.pos_ned_m[0] - n0) * cn + (s_up.pos_ned_m[1] - e0) * ce > 0.9 * 20.0 * 13.5
    # then it circles round where the climb ended (WP_LOITER_RAD 100 m): a full turn in 60 s
    # (2 pi 100 m at 20 m/s: 31 s), never further than the circle's diameter and a margin
    turned, last = 0.0, s_up.course_rad
    while v.time_s - t_up < 60.0:
        v.step(5)
        s = v.snapshot()
        turned += (s.course_rad - last + math.pi) % (2 * math.pi) - math.pi
        last = s.course_rad
        far = math.hypot(s.pos_ned_m[0] - s_up.pos_ned_m[0], s.pos_ned_m[1] - s_up.pos_ned_m[1])
        assert far < 2 * 100.0 + 30.0
    assert abs(turned) > 2 * math.pi
    assert v.snapshot().alt_rel_m == pytest.approx(h0 + 30.0, abs=3.0)
    # the default (0): at the height it had
    w = SimVehicle(CFG)
    w.arm(True)
    assert w.set_mode(FlightMode.GUIDED)
    assert w.set_attitude_target(q, None, 0.6)
    while w.mode == FlightMode.GUIDED:
        w.step()
    assert w._hold_alt_m == pytest.approx(w.snapshot().alt_rel_m, abs=0.5)


def test_fs_guided_act_1_stays_in_guided_and_flies_to_the_repositioned_guided_waypoint() -> None:
    """FS_GUIDED_ACT = 1, as ArduPlane: when the setpoints stop the aircraft stays in GUIDED
    and flies to the guided waypoint last set by DO_REPOSITION, here 600 m straight ahead
    (east) and 40 m up. The climb (40 m at 2 m/s: 20 s) is done before the point is reached
    (600 m at 20 m/s: 30 s), on the straight line there; from two loiter radii off it, it
    circles round it at WP_LOITER_RAD (100 m). Setpoints that come back take the aircraft again."""
    p = ParamStore()
    p.update({"FS_GUIDED_ACT": 1.0})
    v = SimVehicle(CFG, params=p)
    v.arm(True)
    assert not v.reposition(CFG.home_lat_deg, CFG.home_lon_deg, 1000.0, False)  # not GUIDED
    assert v.set_mode(FlightMode.GUIDED)
    q = euler_to_quat(0.0, 0.05, 0.0)
    for _ in range(50):  # 1 s of level setpoints
        assert v.set_attitude_target(q, None, 0.6)
        v.step(2)
    s0 = v.snapshot()
    n0, e0, h0 = s0.pos_ned_m[0], s0.pos_ned_m[1], s0.alt_rel_m
    wp_n, wp_e = n0, e0 + 600.0
    lat, lon, _ = pymap3d.ned2geodetic(
        wp_n, wp_e, 0.0, CFG.home_lat_deg, CFG.home_lon_deg, CFG.home_alt_m
    )
    assert v.reposition(float(lat), float(lon), h0 + 40.0, False)
    assert v.guided_waypoint_ned == pytest.approx((wp_n, wp_e, -(h0 + 40.0)), abs=0.01)
    v.drain_events()
    t_last = v.time_s
    while v.time_s - t_last < v.params["GUIDED_TIMEOUT_S"] + 0.1:
        v.step()
    texts = [e.text for e in v.drain_events()]
    assert texts == ["GUIDED setpoints lost: flying to the guided waypoint"]
    # straight at the point, climbing, until two loiter radii short of it (400 m: 20 s):
    # within 1 m of the line there (measured 0.4 m), and nearly up (the ramp starts from the
    # height at the timeout, a metre below h0: 37.2 m measured)
    while math.hypot(v.snapshot().pos_ned_m[0] - wp_n, v.snapshot().pos_ned_m[1] - wp_e) > 205.0:
        s = v.snapshot()
        assert abs(s.pos_ned_m[0] - n0) < 1.0
        assert v.time_s - t_last < 22.0
        v.step(5)
    assert v.snapshot().alt_rel_m == pytest.approx(h0 + 40.0, abs=3.5)
    # round the point: a full turn within 60 s, never further than where the circle began
    turned, last, t_round = 0.0, v.snapshot().course_rad, v.time_s
    while v.time_s - t_round < 60.0:
        v.step(5)
        s = v.snapshot()
        turned += (s.course_rad - last + math.pi) % (2 * math.pi) - math.pi
        last = s.course_rad
        assert math.hypot(s.pos_ned_m[0] - wp_n, s.pos_ned_m[1] - wp_e) < 2 * 100.0 + 10.0
    assert abs(turned) > 2 * math.pi
    r = math.hypot(v.snapshot().pos_ned_m[0] - wp_n, v.snapshot().pos_ned_m[1] - wp_e)
    assert r == pytest.approx(100.0, abs=15.0)
    assert v.mode == FlightMode.GUIDED and not any(
        e.kind == EventKind.MODE_CHANGED for e in v.drain_events()
    )
    # setpoints again: wings level within 3 s
    for _ in range(150):
        assert v.set_attitude_target(euler_to_quat(0.0, 0.05, 0.0), None, 0.6)
        v.step(2)
    assert abs(v.snapshot().roll_rad) < math.radians(3.0)


def test_fs_guided_act_1_without_setpoints_loiters_round_where_guided_began() -> None:
    """ArduPlane sets the guided waypoint where GUIDED is entered: with no setpoint at all,
    the aircraft circles round that point at its height."""
    p = ParamStore()
    p.update({"FS_GUIDED_ACT": 1.0})
    v = SimVehicle(CFG, params=p)
    v.arm(True)
    v.step(50)
    assert v.set_mode(FlightMode.GUIDED)
    s0 = v.snapshot()
    assert v.guided_waypoint_ned == pytest.approx(tuple(s0.pos_ned_m), abs=0.01)
    while v.time_s < 90.0:
        v.step(5)
        s = v.snapshot()
        far = math.hypot(s.pos_ned_m[0] - s0.pos_ned_m[0], s.pos_ned_m[1] - s0.pos_ned_m[1])
        assert far < 2 * 100.0 + 30.0
    assert v.mode == FlightMode.GUIDED
    assert v.snapshot().alt_rel_m == pytest.approx(s0.alt_rel_m, abs=3.0)


def test_guided_and_auto_need_arming() -> None:
    v = SimVehicle(CFG)
    v.set_mission(_mission([(0.0, 500.0, 1000.0)]))
    assert not v.set_mode(FlightMode.GUIDED)
    assert not v.set_mode(FlightMode.AUTO)
    assert v.mode == FlightMode.CRUISE
    v.arm(True)
    assert v.set_mode(FlightMode.AUTO)


def test_non_finite_or_bad_setpoints_are_rejected_and_counted() -> None:
    v = SimVehicle(CFG)
    assert not v.set_attitude_target([math.nan, 0, 0, 0], None, 0.5)
    assert not v.set_attitude_target([1, 0, 0, 0], None, 1.5)
    assert not v.set_attitude_target([0.1, 0, 0, 0], None, 0.5)  # not a unit quaternion
    assert not v.set_attitude_target(None, [math.inf, 0, 0], None)
    assert not v.set_attitude_target(None, None, None)
    assert v.counters.rejected_setpoints == 5


def test_cruise_holds_heading_and_altitude() -> None:
    v = SimVehicle(CFG)
    v.step(6000)
    s = v.snapshot()
    assert abs(s.alt_rel_m - 1000.0) < 0.5
    assert abs(math.degrees(s.course_rad) - 90.0) < 0.5
    assert abs(s.pos_ned_m[0]) < 2.0
    assert_allclose(s.pos_ned_m[1], 1200.0, rtol=2e-3)


def test_auto_straight_line_mission_cross_track_and_items_reached() -> None:
    v = SimVehicle(CFG)
    # a square-ish route starting off the first leg by 150 m
    pts = [
        (150.0, 1500.0, 1000.0),
        (150.0, 3000.0, 1020.0),
        (-1350.0, 3000.0, 1020.0),
        (-1350.0, 1500.0, 1000.0),
    ]
    v.set_mission(_mission(pts))
    v.arm(True)
    assert v.set_mode(FlightMode.AUTO)
    reached: list[int] = []
    xtrack: list[float] = []
    while len(reached) < 4 and v.time_s < 600.0:
        v.step(10)
        reached += _reached(v.drain_events())
        s = v.snapshot()
        if v.mission_current == 2 and 1800.0 < s.pos_ned_m[1] < 2800.0:
            xtrack.append(abs(s.pos_ned_m[0] - 150.0))  # second leg runs east along n = 150
    assert reached == [1, 2, 3, 4]
    assert xtrack and max(xtrack) < 2.0


def test_auto_loiter_turns_orbit_with_climb_is_a_helix() -> None:
    params = ParamStore()
    params.set("CLIMB_RATE_MPS", 0.5)
    v = SimVehicle(CFG, params)
    lat, lon, _ = pymap3d.ned2geodetic(0.0, 1000.0, 0.0, CFG.home_lat_deg, CFG.home_lon_deg, 0.0)
    items = _mission([])
    items.append(
        nav_item(
            1, MavCmd.NAV_LOITER_TURNS, float(lat), float(lon), 1100.0, param1=2.0, param3=400.0
        )
    )
    v.set_mission(items)
    v.arm(True)
    assert v.set_mode(FlightMode.AUTO)
    radius_err: list[float] = []
    climb: list[float] = []
    reached: list[int] = []
    while not reached and v.time_s < 600.0:
        v.step(10)
        reached += _reached(v.drain_events())
        s = v.snapshot()
        d = math.hypot(s.pos_ned_m[0] - 0.0, s.pos_ned_m[1] - 1000.0)
        if v.time_s > 120.0:
            radius_err.append(abs(d - 400.0))
            if 1010.0 < s.alt_rel_m < 1090.0:
                climb.append(s.climb_mps)
    assert reached == [1]
    assert max(radius_err) < 3.0
    assert len(climb) > 500
    assert_allclose(np.mean(climb), 0.5, atol=0.02)
    assert abs(v.snapshot().alt_rel_m - 1100.0) < 1.0
    # two turns of 2π·400 m at ~20 m/s plus the run-in: about 250-300 s
    assert 220.0 < v.time_s < 330.0


@pytest.mark.parametrize(
    ("x", "expected"),
    [(11.0, 0.2), (12.0, 0.2), (13.0, 0.25), (14.0, 0.3), (15.5, 0.45), (16.0, 0.5), (17.0, 0.5)],
)
def test_the_throttle_table_lookup_interpolates_and_clamps_by_hand(
    x: float, expected: float
) -> None:
    """`autopilot._interp` (the compiled loop's `np.interp`) on a three-point table: clamped
    below 12 and above 16, linear between the knots, exact at them; and numpy's own answer."""
    xp, fp = np.array([12.0, 14.0, 16.0]), np.array([0.2, 0.3, 0.5])
    assert ap._interp(x, xp, fp) == pytest.approx(expected, abs=1e-15)
    assert ap._interp(x, xp, fp) == np.interp(x, xp, fp)
