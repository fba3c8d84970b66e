"""The frontal-reference filter (swarm_companion.reference) on hand-worked cases."""

from __future__ import annotations

import math

import pytest

from swarm_companion.frames import euler_to_unit_quat
from swarm_companion.kinematics import ScalarKinematics, scalar_kinematics
from swarm_companion.reference import ReferenceFilter, ReferenceState, reference_step

Q_EAST = euler_to_unit_quat(0.0, 0.0, math.pi / 2)


def frontal(
    vel: tuple[float, float, float], pos: tuple[float, float, float] = (0.0, 0.0, -1000.0)
) -> ScalarKinematics:
    return scalar_kinematics(pos, vel, Q_EAST, 20.0, (0.3, -0.2, 0.4))


def run(cfg: ReferenceFilter, vel_at, t_end: float, dt: float = 0.02):  # type: ignore[no-untyped-def]
    state: ReferenceState | None = None
    out = None
    n = round(t_end / dt)
    for k in range(n + 1):
        out, state = reference_step(frontal(vel_at(k * dt)), state, cfg, dt)
    return out, state


def test_constant_velocity_passes_unchanged_and_the_rates_are_the_course_rate() -> None:
    out, state = run(ReferenceFilter(), lambda t: (0.0, 20.0, -1.0), 10.0)
    assert out is not None and state is not None
    assert out.vel_ned_mps == pytest.approx((0.0, 20.0, -1.0), abs=1e-12)
    assert out.pos_ned_m == (0.0, 0.0, -1000.0)  # the position is never filtered
    # the gust-noisy body rates (0.3, -0.2, 0.4) are replaced by those of a zero course rate
    assert out.omega_body_radps == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)
    assert out.q_body_to_ned == Q_EAST and out.airspeed_mps == 20.0


def test_velocity_step_response_is_the_critically_damped_tracker() -> None:
    # a 1 m/s step north at t = 0 through v' = a + 2ω r, a' = ω² r (ω = 2 rad/s):
    # v(t) = 1 − e^(−ωt)(1 − ωt): 1.0 exactly at t = 1/ω = 0.5 s, 1 + e^(−2) = 1.1353 at 1 s
    cfg = ReferenceFilter(bandwidth_radps=2.0)
    state = ReferenceState((0.0, 20.0, 0.0), (0.0, 0.0, 0.0))
    t = 0.0
    seen = {}
    for _ in range(50):
        t += 0.02
        out, state = reference_step(frontal((1.0, 20.0, 0.0)), state, cfg, 0.02)
        seen[round(t, 2)] = out.vel_ned_mps[0]
    assert seen[0.5] == pytest.approx(1.0, abs=0.01)
    assert seen[1.0] == pytest.approx(1.0 + math.exp(-2.0), abs=0.01)
    assert seen[0.1] == pytest.approx(1.0 - math.exp(-0.2) * (1.0 - 0.2), abs=0.01)


def test_a_steady_turn_is_tracked_without_lag_and_gives_its_course_rate() -> None:
    # 20 m/s turning right at 0.05 rad/s (R = 400 m): the error transfer s²/(s+ω)² leaves
    # |v̂ − v| = 20·0.05²/(2² + 0.05²) = 0.0125 m/s, plus at most the 0.02 s sample hold's
    # half-sample delay, 0.01 s · 20 · 0.05 = 0.01 m/s; the course rate is the turn rate
    w_turn = 0.05

    def vel(t: float) -> tuple[float, float, float]:
        c = w_turn * t
        return (20.0 * math.cos(c), 20.0 * math.sin(c), 0.0)

    out, _ = run(ReferenceFilter(bandwidth_radps=2.0), vel, 20.0)
    assert out is not None
    err = math.dist(out.vel_ned_mps, vel(20.0))
    assert 0.0125 - 0.01 <= err <= 0.0125 + 0.01
    cp = 1.0  # level: the pure-turn body rates are (0, 0, ψ')
    assert out.omega_body_radps[2] == pytest.approx(w_turn * cp, abs=2e-4)


def test_off_returns_the_frontal_as_measured_and_bad_settings_are_refused() -> None:
    f = frontal((0.0, 20.0, 0.0))
    out, state = reference_step(f, None, ReferenceFilter(bandwidth_radps=0.0), 0.02)
    assert out is f and state is None
    with pytest.raises(ValueError, match=r"bandwidth_radps must be within 0\.\.20"):
        ReferenceFilter(bandwidth_radps=-1.0)
    with pytest.raises(ValueError, match=r"bandwidth_radps must be within 0\.\.20"):
        ReferenceFilter(bandwidth_radps=math.nan)
    with pytest.raises(ValueError, match="dt_s must be finite and > 0"):
        reference_step(f, None, ReferenceFilter(), 0.0)


def test_on_leader_course_projects_the_frontal_onto_the_formation_track() -> None:
    """Leader flying east (filtered v̂ = (0, 20, 0)) and turning right at 0.01 rad/s (â =
    (−0.2, 0, 0): (v × a)_down / |v|² = (0·0 − 20·(−0.2))/400 = 0.01). A frontal UAV weaving
    30° left of that track at 20 m/s, climbing 1 m/s: it makes good 20·cos 30° = 17.32 m/s
    east; its 10 m/s across the track is dropped, its climb kept; its rates are a turn at the
    leader's course rate (for its own level attitude: r = 0.01)."""
    from swarm_companion.reference import on_leader_course

    c30, s30 = math.cos(math.radians(30.0)), math.sin(math.radians(30.0))
    weaving = scalar_kinematics(
        (5.0, 6.0, -1000.0), (20.0 * s30, 20.0 * c30, -1.0), Q_EAST, 21.0, (0.3, -0.2, 0.4)
    )
    leader = ReferenceState((0.0, 20.0, 0.0), (-0.2, 0.0, 0.0))
    out = on_leader_course(weaving, leader)
    assert out.vel_ned_mps == pytest.approx((0.0, 20.0 * c30, -1.0), abs=1e-12)
    assert out.pos_ned_m == (5.0, 6.0, -1000.0)
    assert out.airspeed_mps == 21.0 and out.q_body_to_ned == weaving.q_body_to_ned
    assert out.omega_body_radps == pytest.approx((0.0, 0.0, 0.01), abs=1e-12)
    # a leader without a course (hovering in a headwind, < 1 m/s): the frontal unchanged
    assert on_leader_course(weaving, ReferenceState((0.3, 0.4, 0.0), (0.0, 0.0, 0.0))) == weaving


def test_the_frontals_place_in_the_v_gives_the_velocity_when_asked() -> None:
    """`ReferenceFilter.leader_velocity`: the velocity is that of the frontal's place in the V,
    not its own. Leader north at 20 m/s, climbing 1 m/s (v̂ = (20, 0, −1)), turning right at
    0.1 rad/s (â = (0, 2, 0): (20·2 − 0·0)/400 = 0.1). A place 30 m left of it (y = −30) is
    outside the turn: 20 + 0.1·30 = 23 m/s along the track; 30 m right, inside: 20 − 3 =
    17 m/s; 40 m behind on the axis: 20 m/s. The vertical is the leader's climb (−1 down),
    whatever the frontal's own (+2 down: sinking in a downdraft, 26 m/s east-north-east)."""
    from swarm_companion.reference import on_leader_course

    frontal = scalar_kinematics((1.0, 2.0, -990.0), (10.0, 24.0, 2.0), Q_EAST, 25.0, (0.0,) * 3)
    leader = ReferenceState((20.0, 0.0, -1.0), (0.0, 2.0, 0.0))
    for place, along in (((-40.0, -30.0, 0.0), 23.0), ((-40.0, 30.0, 0.0), 17.0),
                         ((-40.0, 0.0, 5.0), 20.0)):  # fmt: skip
        out = on_leader_course(frontal, leader, place)
        assert out.vel_ned_mps == pytest.approx((along, 0.0, -1.0), abs=1e-12)
        assert out.pos_ned_m == (1.0, 2.0, -990.0)  # anchored where the frontal is
    assert ReferenceFilter().leader_velocity  # on by default
