"""The escape point (`swarm_companion.escape`), worked by hand.

Distances on the ground are checked against the WGS-84 radii of curvature at the point's
latitude, written out here: the meridian radius M = a(1 - e²)/(1 - e² sin²φ)^1.5 for a step
north, the prime-vertical radius N = a/(1 - e² sin²φ)^0.5 times cos φ for a step east.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest

from swarm_companion.daemon import DaemonCounters, _ModeWorker
from swarm_companion.escape import GuidedEscape, escape_point
from swarm_companion.link_types import CommandResult
from swarm_companion.modes import AutopilotKind, FlightMode

A, E2 = 6378137.0, 6.69437999014e-3  # WGS-84 semi-major axis (m) and first eccentricity squared
LAT, LON, ALT = -35.363262, 149.165237, 584.0


def radii(lat_deg: float) -> tuple[float, float]:
    s2 = math.sin(math.radians(lat_deg)) ** 2
    m = A * (1.0 - E2) / (1.0 - E2 * s2) ** 1.5
    n = A / math.sqrt(1.0 - E2 * s2)
    return m, n


def test_north_at_20_mps_rank_2_is_800_m_ahead_and_40_m_up() -> None:
    # raise 2 × 20 = 40 m; climb 40 / 2 = 20 s, then 10 s more: 30 s at 20 m/s = 600 m, and
    # two loiter radii (2 × 100 m) for the turn onto the circle
    lat, lon, alt = escape_point(LAT, LON, ALT, (20.0, 0.0, 0.0), 2, 20.0, GuidedEscape())
    m, _ = radii(LAT)
    assert math.radians(lat - LAT) * m == pytest.approx(800.0, abs=0.05)
    assert lon == pytest.approx(LON, abs=1e-12)
    assert alt == ALT + 40.0


def test_east_at_25_mps_rank_1_is_560_m_ahead_and_20_m_up() -> None:
    # raise 20 m: 10 s of climb and 10 s more, 20 s at 25 m/s = 500 m, and 2 × 30 m for an
    # autopilot loitering at 30 m; the climb rate of the aircraft's own velocity (here 1 m/s
    # up) plays no part
    rule = GuidedEscape(loiter_radius_m=30.0)
    lat, lon, alt = escape_point(LAT, LON, ALT, (0.0, 25.0, -1.0), 1, 20.0, rule)
    _, n = radii(LAT)
    east = math.radians(lon - LON) * n * math.cos(math.radians(LAT))
    assert east == pytest.approx(560.0, abs=0.05)
    # 560 m east along the tangent plane: the latitude moves by the plane's curvature only
    assert abs(lat - LAT) < 1e-5
    assert alt == ALT + 20.0


def test_south_west_course_and_rule_settings() -> None:
    rule = GuidedEscape(climb_mps=4.0, margin_s=5.0, loiter_radius_m=0.0)
    # 3-4-5 ground velocity, 15 m/s south-west-ish; rank 3, layer 10: 30 m at 4 m/s = 7.5 s,
    # then 5 s: 12.5 s at 15 m/s = 187.5 m, below the 200 m floor, so 200 m: 120 m S, 160 m W
    lat, lon, alt = escape_point(LAT, LON, ALT, (-9.0, -12.0, 0.0), 3, 10.0, rule)
    m, n = radii(LAT)
    assert math.radians(lat - LAT) * m == pytest.approx(-120.0, abs=0.05)
    assert math.radians(lon - LON) * n * math.cos(math.radians(LAT)) == pytest.approx(
        -160.0, abs=0.05
    )
    assert alt == ALT + 30.0
    assert rule.ahead_m(15.0, 30.0) == 200.0
    assert GuidedEscape(min_ahead_m=0.0).ahead_m(15.0, 30.0) == 15.0 * 25.0 + 200.0


@pytest.mark.parametrize(
    ("vel", "rank", "pos"),
    [
        ((20.0, 0.0, 0.0), 0, (LAT, LON, ALT)),  # the leader: no escape point
        ((2.9, 0.0, 0.0), 1, (LAT, LON, ALT)),  # too slow to know the course
        ((math.nan, 0.0, 0.0), 1, (LAT, LON, ALT)),
        ((20.0, 0.0, 0.0), 1, (LAT, LON, math.nan)),
        ((20.0, 0.0, 0.0), 1, (math.inf, LON, ALT)),
    ],
)
def test_no_point_without_a_course_a_position_or_a_follower(
    vel: tuple[float, float, float], rank: int, pos: tuple[float, float, float]
) -> None:
    assert escape_point(*pos, vel, rank, 20.0, GuidedEscape()) is None


def test_three_mps_is_enough() -> None:
    got = escape_point(LAT, LON, ALT, (3.0, 0.0, 0.0), 1, 20.0, GuidedEscape())
    assert got is not None
    m, _ = radii(LAT)
    # 3 × 20 + 2 × 100 = 260 m
    assert math.radians(got[0] - LAT) * m == pytest.approx(260.0, abs=0.05)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"period_s": 0.0},
        {"climb_mps": 0.0},
        {"margin_s": -1.0},
        {"min_ahead_m": math.nan},
        {"period_s": math.inf},
        {"loiter_radius_m": -5.0},
    ],
)
def test_bad_settings_are_refused(kwargs: dict[str, float]) -> None:
    with pytest.raises(ValueError, match="GuidedEscape"):
        GuidedEscape(**kwargs)


# --- the daemon's sender (`daemon._ModeWorker`), against a stand-in link ---------------------


class _Link:
    """What `_ModeWorker._send_escape` reads of an `AutopilotLink`, and its DO_REPOSITIONs."""

    def __init__(self, kind: AutopilotKind, answer: CommandResult) -> None:
        self.autopilot_kind = kind
        self.engaged = True
        self.answer = answer
        self.sent: list[tuple[float, float, float]] = []
        self._mode = FlightMode.GUIDED

    def mode(self) -> FlightMode:
        return self._mode

    def own_state(self) -> SimpleNamespace:
        return SimpleNamespace(lat_deg=LAT, lon_deg=LON, alt_amsl_m=ALT, vel_ned_mps=(20.0, 0, 0))

    def reposition(self, lat: float, lon: float, alt: float) -> CommandResult:
        self.sent.append((lat, lon, alt))
        return self.answer


def _worker(link: _Link) -> tuple[_ModeWorker, DaemonCounters]:
    counters = DaemonCounters()
    return _ModeWorker(link, counters, GuidedEscape(), 20.0), counters  # type: ignore[arg-type]


def test_the_worker_sends_the_escape_point_to_ardupilot_only_while_engaged_in_guided() -> None:
    link = _Link(AutopilotKind.ARDUPILOT, CommandResult.ACCEPTED)
    w, counters = _worker(link)
    w._send_escape(1)
    ((lat, lon, alt),) = link.sent
    m, _ = radii(LAT)
    assert math.radians(lat - LAT) * m == pytest.approx(600.0, abs=0.05)  # 400 + 200 m north
    assert (lon, alt) == (pytest.approx(LON, abs=1e-12), ALT + 20.0)
    link.engaged = False  # an operator's mode, or the request not yet confirmed
    w._send_escape(1)
    link.engaged, link._mode = True, FlightMode.LOITER
    w._send_escape(1)
    link._mode = FlightMode.GUIDED
    w._send_escape(0)  # the leader: no point
    assert len(link.sent) == 1 and counters.escape_points == {"ACCEPTED": 1}
    px4 = _Link(AutopilotKind.PX4, CommandResult.ACCEPTED)  # Hold would end Offboard
    _worker(px4)[0]._send_escape(1)
    assert px4.sent == []


def test_an_autopilot_without_do_reposition_is_asked_once() -> None:
    link = _Link(AutopilotKind.ARDUPILOT, CommandResult.UNSUPPORTED)
    w, counters = _worker(link)
    for _ in range(3):
        w._send_escape(2)
    assert len(link.sent) == 1 and counters.escape_points == {"UNSUPPORTED": 1}
    busy = _Link(AutopilotKind.ARDUPILOT, CommandResult.FAILED)  # e.g. out of GUIDED a moment
    w, counters = _worker(busy)
    for _ in range(3):
        w._send_escape(2)
    assert len(busy.sent) == 3 and counters.escape_points == {"FAILED": 3}


def test_a_restarted_companion_adopts_a_guided_autopilot_once() -> None:
    """Beside an autopilot already in GUIDED (ArduPlane stays there when the setpoints stop)
    the worker asks for GUIDED all the same, to arm the link's take-over watch; not once the
    link is engaged, nor after an operator took the aircraft, nor for other modes."""
    link = _Link(AutopilotKind.ARDUPILOT, CommandResult.ACCEPTED)
    link.engaged = False
    link.taken_over = False  # type: ignore[attr-defined]
    w, _ = _worker(link)
    assert w._adopt(FlightMode.GUIDED)
    assert not w._adopt(FlightMode.AUTO)
    link.engaged = True
    assert not w._adopt(FlightMode.GUIDED)
    link.engaged, link.taken_over = False, True  # type: ignore[attr-defined]
    assert not w._adopt(FlightMode.GUIDED)
