"""Guidance core against hand-worked numbers: virtual leader, pursuit laws, speed loop."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from swarm_companion.control import body_rates_from_euler_rates
from swarm_companion.frames import euler_to_quat
from swarm_companion.guidance import (
    AttitudeCoordination,
    CoordinationState,
    GuidanceConfig,
    GuidanceState,
    JoinRules,
    SlotFrame,
    SpeedLoop,
    SpeedLoopState,
    aim_point_ned,
    along_track_error_m,
    along_track_rate_mps,
    cross_track_distance_m,
    euler_rates_from_body_rates,
    guidance_step,
    slot_velocity_ned,
    virtual_leader_ned,
)
from swarm_companion.kinematics import KinematicState
from swarm_companion.laws import (
    GuidanceLaw,
    LawState,
    NonlinearGuidance,
    ProportionalNavigation,
    PurePursuit,
    SlotPid,
    law_accel_floats,
    pure_pursuit_accel,
)

DEG = math.pi / 180.0


def state(
    pos: list[float],
    vel: list[float],
    roll_deg: float = 0.0,
    pitch_deg: float = 0.0,
    yaw_deg: float = 0.0,
    airspeed: float | None = None,
    omega: list[float] | None = None,
) -> KinematicState:
    speed = float(np.linalg.norm(vel)) if airspeed is None else airspeed
    return KinematicState(
        pos_ned_m=np.array(pos, dtype=float),
        vel_ned_mps=np.array(vel, dtype=float),
        q_body_to_ned=euler_to_quat(roll_deg * DEG, pitch_deg * DEG, yaw_deg * DEG),
        airspeed_mps=np.array(speed),
        omega_body_radps=None if omega is None else np.array(omega, dtype=float),
    )


# --------------------------------------------------------------------------- pure pursuit


def test_pp_target_ahead_left_turns_left_with_hand_magnitude() -> None:
    # V along +x (north); target 100 m ahead, 100 m left (west, -y): λ = 45°.
    a = pure_pursuit_accel([0, 0, 0], [20, 0, 0], [100, -100, 0], gain_per_s=1.5)
    # |a| = N |V| sin λ = 1.5 · 20 · sin 45° = 21.2132 m/s², toward the left (-y)
    assert_allclose(a, [0.0, -21.213203, 0.0], atol=1e-6)
    assert abs(float(a @ np.array([20.0, 0, 0]))) < 1e-12


def test_pp_is_the_negation_of_eq15_as_printed() -> None:
    rel = np.array([80.0, 35.0, -12.0])
    vel = np.array([18.0, -4.0, 1.0])
    n = 2.0
    printed = n * np.cross(np.cross(rel, vel), vel) / (np.linalg.norm(vel) * np.linalg.norm(rel))
    ours = pure_pursuit_accel([0, 0, 0], vel, rel, gain_per_s=n)
    assert_allclose(ours, -printed, rtol=1e-12)


def test_pp_vertical_target_above_gives_upward_accel() -> None:
    # 100 m ahead, 100 m above (z = -100): 45° up, a = 1.5·20·0.7071 upward (-z)
    a = pure_pursuit_accel([0, 0, 0], [20, 0, 0], [100, 0, -100], gain_per_s=1.5)
    assert_allclose(a, [0.0, 0.0, -21.213203], atol=1e-6)


def test_pp_perpendicular_and_magnitude_random_batch() -> None:
    rng = np.random.default_rng(11)
    pos = rng.normal(0, 100, (400, 3))
    vel = rng.normal(0, 15, (400, 3))
    tgt = rng.normal(0, 300, (400, 3))
    a = pure_pursuit_accel(pos, vel, tgt, gain_per_s=0.8)
    assert a.shape == (400, 3)
    speed = np.linalg.norm(vel, axis=1)
    los = tgt - pos
    cos_l = np.sum(los * vel, axis=1) / (np.linalg.norm(los, axis=1) * speed)
    sin_l = np.sqrt(1.0 - cos_l**2)
    expected = 0.8 * speed * np.where(cos_l < 0, 1.0, sin_l)
    assert_allclose(np.sum(a * vel, axis=1) / speed, 0.0, atol=1e-9)
    assert_allclose(np.linalg.norm(a, axis=1), expected, rtol=1e-9)
    # in front, toward the target side
    front = cos_l >= 0
    assert np.all(np.sum(a * los, axis=1)[front] >= -1e-9)
    # behind, toward the target's side along down x V, and in V's vertical plane toward the
    # sight line's slope: up when its elevation is above the flight path, down when below
    rear = ~front & (np.hypot(vel[:, 0], vel[:, 1]) > 1e-6)
    assert 100 < rear.sum() < 300
    right = np.cross([0.0, 0.0, 1.0], vel)
    right /= np.linalg.norm(right, axis=1)[:, None]
    up = np.cross(right, vel / speed[:, None])
    elevation = np.arctan2(-los[:, 2], np.hypot(los[:, 0], los[:, 1]))
    gamma = np.arctan2(-vel[:, 2], np.hypot(vel[:, 0], vel[:, 1]))
    side = np.sign(np.sum(los * right, axis=1))
    assert np.all((np.sum(a * right, axis=1) * side)[rear] >= -1e-9)
    assert_allclose(
        np.sum(a * up, axis=1)[rear], (0.8 * speed * np.sin(elevation - gamma))[rear], atol=1e-9
    )
    # the batch equals the per-vehicle path
    single = np.array(
        [pure_pursuit_accel(p, v, t, 0.8) for p, v, t in zip(pos, vel, tgt, strict=True)]
    )
    assert_allclose(a, single, rtol=1e-12, atol=1e-12)


def test_pp_singular_cases_are_finite_and_sign_stable() -> None:
    # zero range
    assert_allclose(pure_pursuit_accel([5, 5, 5], [20, 0, 0], [5, 5, 5]), [0, 0, 0])
    # zero speed
    assert_allclose(pure_pursuit_accel([0, 0, 0], [0, 0, 0], [100, 50, 0]), [0, 0, 0])
    # dead behind: full N|V| to the right of V (north -> east)
    assert_allclose(pure_pursuit_accel([0, 0, 0], [20, 0, 0], [-100, 0, 0], 1.5), [0, 30, 0])
    # heading east, dead behind: right is south
    assert_allclose(
        pure_pursuit_accel([0, 0, 0], [0, 20, 0], [0, -100, 0], 1.5), [-30, 0, 0], atol=1e-12
    )
    # just left of dead behind: full magnitude, to the left, no flip to the right
    a = pure_pursuit_accel([0, 0, 0], [20, 0, 0], [-100, -1e-6, 0], 1.5)
    assert_allclose(a, [0, -30, 0], atol=1e-9)
    # rear hemisphere at 135° left: full N|V| = 30 toward the left
    assert_allclose(
        pure_pursuit_accel([0, 0, 0], [20, 0, 0], [-100, -100, 0], 1.5), [0, -30, 0], atol=1e-9
    )
    # behind, to the left and a little below (200 m back, 30 m left, 20 m down, heading north,
    # level): the sight line's elevation sin e = -20/203.22 = -0.09841, so N|V| = 30 of which
    # 30 x 0.09841 = 2.952 m/s2 down and 30 x cos e = 29.854 to the left. (Along perp =
    # (0, -30, 20)/|..| the full 30 would be 16.6 m/s2 down.)
    assert_allclose(
        pure_pursuit_accel([0, 0, 0], [20, 0, 0], [-200, -30, 20], 1.5),
        [0.0, -29.854, 2.952],
        atol=1e-3,
    )
    # nose 26 deg down, the target dead behind at its height: along perp, 30 straight "down
    # and back" (-13.15, 0, 26.96), the start of a half loop. Sideways instead: sin(0 - (-26
    # deg)) = 0.4384 of 30 (13.15) along V's upward normal (sin 26, 0, -cos 26) = (5.765, 0,
    # -11.82), and 30 cos 26 = 26.96 to the right (east)
    c, s = math.cos(math.radians(26.0)), math.sin(math.radians(26.0))
    assert_allclose(
        pure_pursuit_accel([0, 0, 0], [20 * c, 0, 20 * s], [-300, 0, 0], 1.5),
        [5.765, 26.96, -11.82],
        atol=1e-2,
    )
    # vertical velocity, target straight below: falls back to north, finite
    a = pure_pursuit_accel([0, 0, 0], [0, 0, -10], [0, 0, 50], 1.0)
    assert_allclose(a, [10, 0, 0])
    # dead ahead: nothing to correct
    assert_allclose(pure_pursuit_accel([0, 0, 0], [20, 0, 0], [100, 0, 0]), [0, 0, 0])
    assert np.all(
        np.isfinite(pure_pursuit_accel(np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((3, 3))))
    )


def test_pp_rejects_bad_input_with_names() -> None:
    with pytest.raises(ValueError, match="target_ned_m"):
        pure_pursuit_accel([0, 0, 0], [1, 0, 0], [math.nan, 0, 0])
    with pytest.raises(ValueError, match="gain_per_s"):
        pure_pursuit_accel([0, 0, 0], [1, 0, 0], [1, 0, 0], gain_per_s=-1.0)
    with pytest.raises(ValueError, match="vel_ned_mps"):
        pure_pursuit_accel([0, 0, 0], [1, 0], [1, 0, 0])


# --------------------------------------------------------------------------- virtual leader


def test_slot_heading_frame_yaw_east_in_bank() -> None:
    frontal = state([100, 200, -50], [0, 20, 0], roll_deg=30, pitch_deg=5, yaw_deg=90)
    slot = virtual_leader_ned(frontal, [-30, 30, 0], SlotFrame.HEADING)
    # heading east: behind is west (-y), right is south (-x); level, bank and pitch ignored
    assert_allclose(slot, [100 - 30, 200 - 30, -50], atol=1e-9)


def test_slot_body_frame_in_a_30_degree_bank_drops_15_m() -> None:
    frontal = state([0, 0, -100], [20, 0, 0], roll_deg=30)
    slot = virtual_leader_ned(frontal, [-30, 30, 0], SlotFrame.BODY)
    # Rx(30°)·[-30, 30, 0] = [-30, 30 cos 30°, 30 sin 30°] = [-30, 25.981, 15] (15 m lower)
    assert_allclose(slot, [-30, 25.980762, -100 + 15], atol=1e-6)
    level = virtual_leader_ned(frontal, [-30, 30, 0])
    assert_allclose(level, [-30, 30, -100], atol=1e-9)


def test_slot_body_frame_in_a_10_degree_climb() -> None:
    frontal = state([0, 0, 0], [19.696, 0, -3.473], pitch_deg=10)
    slot = virtual_leader_ned(frontal, [-30, 30, 0], SlotFrame.BODY)
    # Ry(10°)·[-30, 30, 0] = [-30 cos 10°, 30, 30 sin 10°] = [-29.544, 30, 5.209]: behind and below
    assert_allclose(slot, [-29.544233, 30, 5.209445], atol=1e-6)


def test_slot_course_frame_in_crosswind() -> None:
    frontal = state([0, 0, 0], [20, 5, 0], yaw_deg=0)
    course = math.atan2(5, 20)
    slot = virtual_leader_ned(frontal, [-30, 0, 0], SlotFrame.COURSE)
    assert_allclose(slot, [-30 * math.cos(course), -30 * math.sin(course), 0], atol=1e-9)
    # hovering (no ground speed): falls back to the heading
    still = state([0, 0, 0], [0.1, 0, 0], yaw_deg=90)
    assert_allclose(
        virtual_leader_ned(still, [-30, 0, 0], SlotFrame.COURSE), [0, -30, 0], atol=1e-9
    )


def test_slot_velocity_in_a_4km_turn() -> None:
    omega = 20.0 / 4000.0  # yaw rate of a level 4 km turn at 20 m/s
    bank = math.atan(20.0 * omega / 9.81)
    rates = body_rates_from_euler_rates(bank, 0.0, [0.0, 0.0, omega])
    frontal = state([0, 0, 0], [20, 0, 0], roll_deg=bank / DEG, airspeed=20.0, omega=list(rates))
    v = slot_velocity_ned(frontal, [-30, 30, 0])
    # ω × r with r = [-30, 30, 0]: (-ω·30, ω·(-30)) = (-0.15, -0.15)
    assert_allclose(v, [19.85, -0.15, 0.0], atol=1e-9)
    ff = SpeedLoop().feedforward_airspeed_mps(frontal, v)
    assert_allclose(ff, 20.0 + math.hypot(19.85, 0.15) - 20.0, atol=1e-9)
    # without body rates no rotation term
    no_rates = state([0, 0, 0], [20, 0, 0])
    assert_allclose(slot_velocity_ned(no_rates, [-30, 30, 0]), [20, 0, 0])


def test_aim_point_and_along_track_error() -> None:
    assert_allclose(aim_point_ned([10, 20, -5], [20, 0, -1], 2.0), [50, 20, -7])
    assert_allclose(aim_point_ned([10, 20, -5], [20, 0, -1], 0.0), [10, 20, -5])
    with pytest.raises(ValueError, match="lead_time_s"):
        aim_point_ned([0, 0, 0], [1, 0, 0], -1.0)
    # 10 m behind and 7 m to the side of a slot on a north track
    assert_allclose(along_track_error_m([0, 7, 0], [10, 0, 0], [20, 0, 0]), 10.0)
    assert_allclose(along_track_error_m([15, 0, 0], [10, 0, 0], [20, 0, 0]), -5.0)
    assert_allclose(along_track_error_m([0, 0, 0], [10, 0, 0], [0, 0, 3]), 0.0)
    assert_allclose(along_track_rate_mps([18, 3, 0], [20, 0, 0]), 2.0)


def test_euler_rates_from_body_rates_hand_values() -> None:
    assert_allclose(euler_rates_from_body_rates(0.0, 0.0, [0.1, 0.2, 0.3]), [0.1, 0.2, 0.3])
    # roll 90°: q drives yaw, r drives -pitch
    assert_allclose(
        euler_rates_from_body_rates(math.pi / 2, 0.0, [0, 0.2, 0.3]), [0, -0.3, 0.2], atol=1e-12
    )
    rng = np.random.default_rng(5)
    roll, pitch = rng.uniform(-1, 1, 50), rng.uniform(-1.2, 1.2, 50)
    w = rng.normal(0, 0.5, (50, 3))
    back = body_rates_from_euler_rates(roll, pitch, euler_rates_from_body_rates(roll, pitch, w))
    assert_allclose(back, w, atol=1e-12)
    assert np.all(np.isfinite(euler_rates_from_body_rates(0.3, math.pi / 2, [0.1, 0.1, 0.1])))


# --------------------------------------------------------------------------- comparison laws

OWN = state([0, 0, 0], [20, 0, 0])


def test_pn_hand_case_turns_toward_target_drift() -> None:
    frontal = state([100, 0, 0], [20, 2, 0])
    law = ProportionalNavigation(nav_gain=3.0, pursuit_gain_per_s=0.5)
    a, st = law.accel_ned(OWN, np.array([100.0, 0, 0]), frontal, 0.02, LawState.zeros())
    # Ω = R×Ṙ/|R|² = [0,0,200]/1e4 = 0.02 rad/s; N'·Ω×V = 3·[0, 0.4, 0]; pursuit term 0 dead ahead
    assert_allclose(a, [0, 1.2, 0], atol=1e-12)
    assert_allclose(st.integral_m_s, 0.0)
    # zero range: finite, and the pursuit term vanishes too
    a0, _ = law.accel_ned(OWN, np.zeros(3), frontal, 0.02, LawState.zeros())
    assert np.all(np.isfinite(a0))
    assert_allclose(a0, 0.0)


def test_ngl_hand_cases() -> None:
    frontal = state([40, 40, 0], [20, 0, 0])
    law = NonlinearGuidance(l1_min_m=20.0)
    # L1 = 40√2, η = 45°: a = 2·400/(40√2)·sin 45° = 10 m/s² to the right (+y)
    a, _ = law.accel_ned(OWN, np.array([40.0, 40, 0]), frontal, 0.02, LawState.zeros())
    assert_allclose(a, [0, 10, 0], atol=1e-9)
    # inside the L1 floor: L1 = 20, a = 800/20 · sin 45° = 28.284
    a, _ = law.accel_ned(OWN, np.array([10.0, 10, 0]), frontal, 0.02, LawState.zeros())
    assert_allclose(a, [0, 28.284271, 0], atol=1e-6)


def test_pid_hand_case_and_integral_clamp() -> None:
    frontal = state([100, 10, -5], [20, 1, 0])
    law = SlotPid(kp_per_s2=0.09, ki_per_s3=0.005, kd_per_s=0.42, integral_limit_m_s=200.0)
    st0 = LawState(integral_m_s=np.array([1.0, 2.0, 3.0]))
    a, st = law.accel_ned(OWN, np.array([100.0, 10, -5]), frontal, 0.1, st0)
    # integral = [1+10, 2+1, 3-0.5]; a = 0.09·e + 0.005·I + 0.42·[0,1,0], along-V part removed
    assert_allclose(st.integral_m_s, [11.0, 3.0, 2.5])
    assert_allclose(a, [0.0, 0.9 + 0.015 + 0.42, -0.45 + 0.0125], atol=1e-12)
    for _ in range(100):
        _, st = law.accel_ned(OWN, np.array([100.0, 10, -5]), frontal, 0.1, st)
    assert_allclose(st.integral_m_s, [200.0, 103.0, -47.5])


def test_the_float_forms_of_the_laws_give_the_hand_cases() -> None:
    """`law_accel_floats` (the daemon's per-cycle path) on the hand cases above."""
    o, v = (0.0, 0.0, 0.0), (20.0, 0.0, 0.0)
    z = (0.0, 0.0, 0.0)
    pn = ProportionalNavigation(nav_gain=3.0, pursuit_gain_per_s=0.5)
    a, i = law_accel_floats(pn, o, v, (20.0, 2.0, 0.0), (100.0, 0.0, 0.0), 0.02, z)
    assert_allclose(a, [0, 1.2, 0], atol=1e-12)
    assert i == z
    assert law_accel_floats(pn, o, v, (20.0, 2.0, 0.0), z, 0.02, z)[0] == (0.0, 0.0, 0.0)
    ngl = NonlinearGuidance(l1_min_m=20.0)
    assert_allclose(law_accel_floats(ngl, o, v, v, (40.0, 40.0, 0.0), 0.02, z)[0], [0, 10, 0])
    a, _ = law_accel_floats(ngl, o, v, v, (10.0, 10.0, 0.0), 0.02, z)
    assert_allclose(a, [0, 28.284271, 0], atol=1e-6)
    pid = SlotPid(kp_per_s2=0.09, ki_per_s3=0.005, kd_per_s=0.42, integral_limit_m_s=200.0)
    a, i = law_accel_floats(pid, o, v, (20.0, 1.0, 0.0), (100.0, 10.0, -5.0), 0.1, (1.0, 2.0, 3.0))
    assert_allclose(i, [11.0, 3.0, 2.5])
    assert_allclose(a, [0.0, 0.9 + 0.015 + 0.42, -0.45 + 0.0125], atol=1e-12)
    for _ in range(100):
        _, i = law_accel_floats(pid, o, v, (20.0, 1.0, 0.0), (100.0, 10.0, -5.0), 0.1, i)
    assert_allclose(i, [200.0, 103.0, -47.5])
    with pytest.raises(TypeError, match="no float form"):
        law_accel_floats(object(), o, v, v, o, 0.02, z)


@pytest.mark.parametrize(
    "law", [PurePursuit(), ProportionalNavigation(), NonlinearGuidance(), SlotPid()]
)
def test_the_float_forms_agree_with_the_array_laws_anywhere(law: GuidanceLaw) -> None:
    """Random geometry, near-zero ranges and speeds included: the two codes agree."""
    rng = np.random.default_rng(7)
    q = np.array([1.0, 0.0, 0.0, 0.0])
    for _ in range(500):
        pos, vel, fv = rng.normal(0, 50, 3), rng.normal(0, 12, 3), rng.normal(0, 12, 3)
        aim = pos + rng.normal(0, 30, 3) * rng.choice([1.0, 1e-2, 1e-4])
        if rng.random() < 0.05:
            vel = rng.normal(0, 1e-4, 3)
        integral = rng.normal(0, 5, 3)
        a, st = law.accel_ned(
            KinematicState(pos, vel, q, np.array(20.0)),
            aim,
            KinematicState(aim, fv, q, np.array(20.0)),
            0.02,
            LawState(integral_m_s=integral),
        )
        af, i_f = law_accel_floats(
            law, tuple(pos), tuple(vel), tuple(fv), tuple(aim), 0.02, tuple(integral)
        )
        assert_allclose(af, a, rtol=1e-9, atol=1e-9)
        assert_allclose(i_f, st.integral_m_s, rtol=1e-12, atol=1e-12)


def test_all_laws_share_the_protocol_and_stay_perpendicular() -> None:
    laws: list[GuidanceLaw] = [
        PurePursuit(),
        ProportionalNavigation(),
        NonlinearGuidance(),
        SlotPid(),
    ]
    assert [law.name for law in laws] == ["PP", "PN", "NGL", "PID"]
    rng = np.random.default_rng(2)
    own = KinematicState(
        pos_ned_m=rng.normal(0, 50, (20, 3)),
        vel_ned_mps=rng.normal(0, 10, (20, 3)) + np.array([18.0, 0, 0]),
        q_body_to_ned=np.tile([1.0, 0, 0, 0], (20, 1)),
        airspeed_mps=np.full(20, 20.0),
    )
    frontal = KinematicState(
        pos_ned_m=rng.normal(100, 50, (20, 3)),
        vel_ned_mps=np.tile([20.0, 0, 0], (20, 1)),
        q_body_to_ned=np.tile([1.0, 0, 0, 0], (20, 1)),
        airspeed_mps=np.full(20, 20.0),
    )
    for law in laws:
        a, st = law.accel_ned(own, frontal.pos_ned_m, frontal, 0.02, LawState.zeros((20,)))
        assert a.shape == (20, 3)
        along = np.sum(a * own.vel_ned_mps, axis=1) / np.linalg.norm(own.vel_ned_mps, axis=1)
        assert_allclose(along, 0.0, atol=1e-9)
        assert st.integral_m_s.shape == (20, 3)


# --------------------------------------------------------------------------- speed loop


def test_speed_loop_hand_case_and_saturation() -> None:
    loop = SpeedLoop(kp_per_s=0.3, kd=0.5, ki_per_s2=0.01, integral_zone_m=10.0)
    cmd, st = loop.command(4.0, -1.0, 20.0, 0.1, SpeedLoopState.zeros())
    # 20 + 0.3·4 − 0.5·1 = 20.7, integral 0.4 m·s → +0.004
    assert_allclose(st.integral_m_s, 0.4)
    assert_allclose(cmd, 20.704)
    # far behind: maximum; far ahead: minimum; at the slot: the frontal airspeed
    cmd, st = loop.command(
        np.array([500.0, -500.0, 0.0]), 0.0, 20.0, 0.1, SpeedLoopState.zeros((3,))
    )
    assert_allclose(cmd, [36.0, 15.0, 20.0])
    assert_allclose(st.integral_m_s, [0.0, 0.0, 0.0])  # outside the integral zone


def test_far_abeam_the_cross_track_floor_keeps_the_speed_up() -> None:
    # own at the origin, slot 100 m north and 50 m east, the slot's track north: 100 along, 50 across
    assert_allclose(along_track_error_m([0, 0, 0], [100, 50, -7], [20, 0, 0]), 100.0)
    assert_allclose(cross_track_distance_m([0, 0, 0], [100, 50, -7], [20, 0, 0]), 50.0)
    assert_allclose(cross_track_distance_m([0, 0, 0], [3, 4, 0], [0, 0, -1]), 5.0)  # no track
    loop = SpeedLoop()  # floor 15 + 0.3·(c − 50) m/s beyond 50 m
    z = SpeedLoopState.zeros((4,))
    # 500 m ahead along the track: alone that says "minimum"; abeam by 40, 80, 100, 1000 m
    cmd, _ = loop.command(-500.0, 0.0, 20.0, 0.1, z, np.array([40.0, 80.0, 100.0, 1000.0]))
    assert_allclose(cmd, [15.0, 15.0 + 9.0, 15.0 + 15.0, 36.0])
    # close to the slot the floor is far below the along-track command: no effect
    cmd, _ = loop.command(2.0, -1.0, 20.0, 0.1, SpeedLoopState.zeros(), 45.0)
    assert_allclose(cmd, 20.0 + 0.6 * 2.0 - 1.2 * 1.0 + 0.01 * 2.0 * 0.1)


def test_speed_loop_anti_windup() -> None:
    loop = SpeedLoop()
    st = SpeedLoopState.zeros()
    # 9 m behind a frontal UAV already at 35 m/s: the command saturates at 36 m/s
    for _ in range(1000):
        cmd, st = loop.command(9.0, 0.0, 35.0, 0.1, st)
        assert float(cmd) == 36.0
    assert float(st.integral_m_s) == 0.0
    # the error reverses: the command leaves saturation at once (no stored windup)
    cmd, st = loop.command(-1.0, 0.0, 35.0, 0.1, st)
    assert_allclose(cmd, 35.0 - 0.6 - 0.001)
    # a steady 2.5 m error integrates only until the command saturates (21.5 + 0.01·I = 36),
    # 1.25 m·s a step
    st = SpeedLoopState.zeros()
    for _ in range(3000):
        cmd, st = loop.command(2.5, 0.0, 20.0, 0.5, st)
    assert 1450.0 <= float(st.integral_m_s) <= 1451.25
    assert float(cmd) == 36.0


def test_the_integral_learns_the_steady_offset_not_the_join() -> None:
    # a follower closes on its slot, overshoots and comes back: 1 s at each error (m). Only the
    # samples within the 3 m zone count: 2.5 - 2.5 = 0 m·s. The former 10 m zone also took
    # the join's 10, 5, 3.5 and the overshoot's -4, -8: 6.5 m·s, which then held the follower
    # behind its slot until it unwound
    errors = [10.0, 5.0, 3.5, 2.5, -2.5, -4.0, -8.0]
    for loop, want in ((SpeedLoop(), 0.0), (SpeedLoop(integral_zone_m=10.0), 6.5)):
        st = SpeedLoopState.zeros()
        for e in errors:
            _, st = loop.command(e, 0.0, 20.0, 1.0, st)
        assert_allclose(st.integral_m_s, want, atol=1e-12)
    # the edge: 2.9 m counts, 3.1 m does not
    _, st = SpeedLoop().command(2.9, 0.0, 20.0, 1.0, SpeedLoopState.zeros())
    assert_allclose(st.integral_m_s, 2.9)
    _, st = SpeedLoop().command(3.1, 0.0, 20.0, 1.0, SpeedLoopState.zeros())
    assert_allclose(st.integral_m_s, 0.0)


def test_speed_loop_rejects_bad_config_and_input() -> None:
    with pytest.raises(ValueError, match="min_airspeed_mps"):
        SpeedLoop(min_airspeed_mps=30.0, max_airspeed_mps=20.0)
    with pytest.raises(ValueError, match="finite"):
        SpeedLoop().command(math.nan, 0.0, 20.0, 0.1, SpeedLoopState.zeros())


# --------------------------------------------------------------------------- coordination


def test_coordination_hand_values_and_off_switch() -> None:
    coord = AttitudeCoordination(
        tau_roll_s=1.0, tau_pitch_s=2.0, tau_yaw_s=4.0, rate_filter_tau_s=0.2, enabled=True
    )
    own = state([0, 0, 0], [20, 0, 0], roll_deg=0, yaw_deg=-179)
    frontal = state([0, 0, 0], [20, 0, 0], roll_deg=10, pitch_deg=4, yaw_deg=179, omega=[0, 0, 0])
    cmd, st = coord.command(own, frontal, 0.02, CoordinationState.zeros())
    # roll 10°/1 s, pitch 4°/2 s, yaw the short way round: −2°/4 s
    assert_allclose(cmd, [10 * DEG, 2 * DEG, -0.5 * DEG], atol=1e-9)
    assert_allclose(st.frontal_euler_rate_radps, 0.0)
    # a steady frontal yaw rate of 0.1 rad/s through the 0.2 s filter for one 0.2 s step
    level = state([0, 0, 0], [20, 0, 0], omega=[0, 0, 0.1])
    _, st = coord.command(level, level, 0.2, CoordinationState.zeros())
    assert_allclose(st.frontal_euler_rate_radps, [0, 0, 0.1 * (1 - math.exp(-1))], atol=1e-12)
    off = AttitudeCoordination()  # off by default: no command, the filter still runs
    cmd, st = off.command(own, frontal, 0.02, CoordinationState.zeros())
    assert_allclose(cmd, 0.0)
    _, st = off.command(level, level, 0.2, CoordinationState.zeros())
    assert_allclose(st.frontal_euler_rate_radps, [0, 0, 0.1 * (1 - math.exp(-1))], atol=1e-12)
    with pytest.raises(ValueError, match="time constant"):
        AttitudeCoordination(tau_yaw_s=0.0)


# --------------------------------------------------------------------------- one step, batch


def test_guidance_step_hand_case_and_batch_equals_single() -> None:
    frontal = state([1000, 0, -100], [20, 0, 0], airspeed=20.0, omega=[0, 0, 0])
    own = state([960, 30, -100], [20, 0, 0])
    out, st = guidance_step(
        own, frontal, [-30, 30, 0], GuidanceConfig(), GuidanceState.zeros(), 0.02
    )
    assert_allclose(out.slot_ned_m, [970, 30, -100])
    assert_allclose(out.aim_ned_m, [1010, 30, -100])
    assert_allclose(out.along_error_m, 10.0)
    assert_allclose(out.slot_error_m, 10.0)
    # own wind 0 (ground velocity = airspeed along the heading): feed-forward |v_slot| = 20
    # (10 m is outside the 3 m integral zone: no integral term)
    assert_allclose(out.airspeed_cmd_mps, 20.0 + 0.6 * 10.0)
    assert_allclose(out.accel_ned_mps2, 0.0, atol=1e-12)  # aim dead ahead
    assert_allclose(st.speed.integral_m_s, 0.0)
    # a batch of three followers equals three single calls
    rng = np.random.default_rng(9)
    pos = rng.normal(0, 100, (3, 3))
    vel = np.array([[20.0, 1, 0], [18, -2, 0.5], [22, 0, -1]])
    q = euler_to_quat([0.1, -0.2, 0.0], [0.05, 0.0, 0.1], [0.05, -0.1, 0.0])
    own_b = KinematicState(pos, vel, q, np.array([20.0, 18.0, 22.0]))
    fr_b = KinematicState(
        pos + 80.0, np.tile([20.0, 0, 0], (3, 1)), q, np.full(3, 20.0), np.full((3, 3), 0.01)
    )
    offsets = np.array([[-30.0, 30, 0], [-30, -30, 0], [-60, 60, 0]])
    out_b, _ = guidance_step(
        own_b, fr_b, offsets, GuidanceConfig(), GuidanceState.zeros((3,)), 0.02
    )
    for i in range(3):
        own_i = KinematicState(pos[i], vel[i], q[i], own_b.airspeed_mps[i])
        fr_i = KinematicState(
            pos[i] + 80.0, np.array([20.0, 0, 0]), q[i], np.array(20.0), np.full(3, 0.01)
        )
        out_i, _ = guidance_step(
            own_i, fr_i, offsets[i], GuidanceConfig(), GuidanceState.zeros(), 0.02
        )
        assert_allclose(out_b.accel_ned_mps2[i], out_i.accel_ned_mps2, rtol=1e-12, atol=1e-12)
        assert_allclose(out_b.airspeed_cmd_mps[i], out_i.airspeed_cmd_mps, rtol=1e-12)
        assert_allclose(out_b.euler_rate_cmd_radps[i], out_i.euler_rate_cmd_radps, atol=1e-12)


def test_kinematic_state_validation_names_the_field() -> None:
    with pytest.raises(ValueError, match="pos_ned_m"):
        state([math.nan, 0, 0], [20, 0, 0])
    with pytest.raises(ValueError, match="q_body_to_ned"):
        KinematicState(np.zeros(3), np.zeros(3), np.zeros(4), np.array(20.0))
    with pytest.raises(ValueError, match="airspeed_mps"):
        KinematicState(np.zeros(3), np.zeros(3), np.array([1.0, 0, 0, 0]), np.array(-1.0))
    with pytest.raises(ValueError, match="batch shape"):
        KinematicState(
            np.zeros((2, 3)), np.zeros((3, 3)), np.tile([1.0, 0, 0, 0], (2, 1)), np.zeros(2)
        )


def test_wind_feedforward_hand_values() -> None:
    loop = SpeedLoop()
    # heading east at 18 m/s airspeed over the ground at 20 m/s east: a 2 m/s tailwind; the slot
    # moves east at 20 m/s, so 18 m/s of airspeed keeps the follower with it
    own = state([0, 0, -100], [0, 20, 0], airspeed=18.0, yaw_deg=90.0)
    frontal = state([30, 30, -100], [0, 20, 0], airspeed=25.0, yaw_deg=90.0)
    assert_allclose(loop.feedforward_airspeed_mps(frontal, [0, 20, 0], own), 18.0)
    # crabbing: heading east at 20 m/s, drifting north at 3 m/s (a 3 m/s wind from the south);
    # to move east at 20 m/s it needs the air velocity (-3, 20): 20.224 m/s
    own = state([0, 0, -100], [3, 20, 0], airspeed=20.0, yaw_deg=90.0)
    assert_allclose(loop.feedforward_airspeed_mps(frontal, [0, 20, 0], own), math.hypot(3, 20))
    # off (or no own state): the frontal's airspeed plus the slot's extra ground speed
    off = SpeedLoop(wind_feedforward=False)
    assert_allclose(off.feedforward_airspeed_mps(frontal, [0, 21, 0], own), 26.0)
    assert_allclose(loop.feedforward_airspeed_mps(frontal, [0, 21, 0]), 26.0)


def test_join_rules_hand_values() -> None:
    from swarm_companion.frames import euler_to_unit_quat
    from swarm_companion.guidance import JoinRules, widened_offset
    from swarm_companion.kinematics import scalar_kinematics

    def frontal_at_origin(vel: tuple[float, float, float], yaw_rad: float):  # type: ignore[no-untyped-def]
        q = euler_to_unit_quat(0.0, 0.0, yaw_rad)
        return scalar_kinematics((0.0, 0.0, 0.0), vel, q, 20.0, None)

    north = frontal_at_origin((20.0, 0.0, 0.0), 0.0)
    east = frontal_at_origin((0.0, 20.0, 0.0), math.pi / 2)
    rules = JoinRules()
    # frontal at the origin flying north; slot 30 m behind and 30 m left
    # 12 m ahead of the slot (x = -18): 7 m past the 5 m margin -> 7 m further out, to the left
    assert widened_offset(
        (-18.0, -30.0, 0.0), north, SlotFrame.COURSE, (-30.0, -30.0, 0.0), rules
    ) == (
        -30.0,
        -37.0,
        0.0,
    )
    # a right-hand slot moves right; far ahead the widening stops at 30 m
    assert (
        widened_offset((100.0, 30.0, 0.0), north, SlotFrame.COURSE, (-30.0, 30.0, 0.0), rules)[1]
        == 60.0
    )
    # behind or within the margin: unchanged; flying east the along axis is east
    assert (
        widened_offset((-40.0, 30.0, 0.0), north, SlotFrame.COURSE, (-30.0, 30.0, 0.0), rules)[1]
        == 30.0
    )
    # flying east: the follower 12 m east of its slot's x (x = -18 along east) -> 7 m out
    assert (
        widened_offset((30.0, -18.0, 0.0), east, SlotFrame.COURSE, (-30.0, 30.0, 0.0), rules)[1]
        == 37.0
    )
    # the heading frame takes the yaw: crabbing east with the nose north, the axis is north
    crab = frontal_at_origin((0.0, 20.0, 0.0), 0.0)
    assert (
        widened_offset((-18.0, -30.0, 0.0), crab, SlotFrame.HEADING, (-30.0, -30.0, 0.0), rules)[1]
        == -37.0
    )
    assert (
        widened_offset((-18.0, -30.0, 0.0), crab, SlotFrame.COURSE, (-30.0, -30.0, 0.0), rules)[1]
        == -30.0
    )
    off = JoinRules(widen_per_m=0.0)
    assert widened_offset((100.0, 30.0, 0.0), north, SlotFrame.COURSE, (-30.0, 30.0, 0.0), off) == (
        -30.0,
        30.0,
        0.0,
    )
    # the intercept carrot: 100 m abeam of a slot moving north at 20 m/s -> the carrot
    # 1.5 * 100 = 150 m ahead of the slot (7.5 s), not 40 m (2 s): intercept atan(100/150)
    frontal = state([1000, 0, -100], [20, 0, 0], airspeed=20.0, omega=[0, 0, 0])
    cfg = GuidanceConfig(join=JoinRules(intercept_ratio=1.5))
    zero = GuidanceState.zeros()
    out, _ = guidance_step(
        state([970, -130, -100], [20, 0, 0]), frontal, [-30, -30, 0], cfg, zero, 0.02
    )
    assert_allclose(out.slot_ned_m, [970, -30, -100])
    assert_allclose(out.aim_ned_m, [970 + 150, -30, -100])
    # 20 m abeam: 1.5 * 20 = 30 m < 40 m, the 2 s carrot stands
    out, _ = guidance_step(
        state([970, -50, -100], [20, 0, 0]), frontal, [-30, -30, 0], cfg, zero, 0.02
    )
    assert_allclose(out.aim_ned_m, [970 + 40, -30, -100])
    # off by default: 100 m abeam, the carrot stays 2 s ahead
    out, _ = guidance_step(
        state([970, -130, -100], [20, 0, 0]), frontal, [-30, -30, 0], GuidanceConfig(), zero, 0.02
    )
    assert_allclose(out.aim_ned_m, [970 + 40, -30, -100])


def test_braking_curve_hand_values() -> None:
    """Behind and closing, the command never asks for a closing speed that drag cannot stop.

    Kp 0.6, Kd 1.2, brake 0.5 m/s², feed-forward 20 m/s. 50 m behind closing at 12 m/s
    (rate −12): the linear law says 20 + 30 − 14.4 = 35.6 m/s; the curve allows a closing
    speed of √(2·0.5·50) = 7.07 m/s, so the cap is 20 + 7.07 + 1.2·(7.07 − 12) = 21.16 m/s.
    """
    loop = SpeedLoop(ki_per_s2=0.0, brake_mps2=0.5)
    assert SpeedLoop().brake_mps2 == 1.0  # the default: the idle deceleration at 20 m/s
    z = SpeedLoopState.zeros()
    cmd, _ = loop.command(50.0, -12.0, 20.0, 0.1, z)
    c = math.sqrt(50.0)
    assert_allclose(cmd, 20.0 + c + 1.2 * (c - 12.0))
    # closing at 5 m/s, slower than the curve: it may speed up to the curve's 7.07 m/s, no
    # further (20 + 7.07 + 1.2·2.07 = 29.56, below the linear 20 + 30 − 6 = 44)
    cmd, _ = loop.command(50.0, -5.0, 20.0, 0.1, z)
    assert_allclose(cmd, 20.0 + c + 1.2 * (c - 5.0))
    # 500 m behind the curve allows 22.4 m/s of closing: the top speed, as before
    cmd, _ = loop.command(500.0, -5.0, 20.0, 0.1, z)
    assert_allclose(cmd, 36.0)
    # near the slot the curve (√(2·0.5·4) = 2 m/s) is above the linear law: no effect
    cmd, _ = loop.command(4.0, -1.0, 20.0, 0.1, z)
    assert_allclose(cmd, 20.0 + 0.6 * 4.0 - 1.2)
    # ahead of the slot the curve does not apply; 0 turns it off
    cmd, _ = loop.command(-10.0, 3.0, 20.0, 0.1, z)
    assert_allclose(cmd, 20.0 - 6.0 + 3.6)
    cmd, _ = SpeedLoop(ki_per_s2=0.0, brake_mps2=0.0).command(50.0, -12.0, 20.0, 0.1, z)
    assert_allclose(cmd, 35.6)
    with pytest.raises(ValueError, match="brake_mps2"):
        SpeedLoop(brake_mps2=-1.0)


def test_the_carrot_stays_ahead_of_a_follower_past_its_slot() -> None:
    """Frontal at (1000, 0) flying north at 20 m/s, slot 30 m behind and 30 m left, so at
    (970, −30); the 2 s carrot is 40 m ahead of it. A follower 60 m past its slot (x = 1030,
    on the slot's line) would see that carrot 20 m *behind* it and turn round: with
    ``carrot_ahead`` the carrot moves 60 m further, 40 m ahead of the follower."""
    frontal = state([1000, 0, -100], [20, 0, 0], airspeed=20.0, omega=[0, 0, 0])
    own = state([1030, -30, -100], [20, 0, 0])
    zero = GuidanceState.zeros()
    for frame in (SlotFrame.COURSE, SlotFrame.FORMATION):
        out, _ = guidance_step(own, frontal, [-30, -30, 0], GuidanceConfig(slot_frame=frame),
                               zero, 0.02)  # fmt: skip
        assert_allclose(out.slot_ned_m, [970, -30, -100])
        assert_allclose(out.aim_ned_m, [970 + 40 + 60, -30, -100])
        assert_allclose(out.accel_ned_mps2, [0, 0, 0], atol=1e-9)  # straight on, not round
    off = GuidanceConfig(join=JoinRules(carrot_ahead=False))
    out, _ = guidance_step(own, frontal, [-30, -30, 0], off, zero, 0.02)
    assert_allclose(out.aim_ned_m, [1010, -30, -100])
    # behind its slot the carrot is the 2 s one
    out, _ = guidance_step(state([900, -30, -100], [20, 0, 0]), frontal, [-30, -30, 0],
                           GuidanceConfig(), zero, 0.02)  # fmt: skip
    assert_allclose(out.aim_ned_m, [1010, -30, -100])
    # the float path (the daemon's) agrees with the array path
    from swarm_companion.guidance import follower_guidance_floats
    from swarm_companion.kinematics import scalar_of

    g = follower_guidance_floats(
        scalar_of(own), scalar_of(frontal), (-30.0, -30.0, 0.0), GuidanceConfig(), 0.0,
        (0.0, 0.0, 0.0), 0.02,
    )  # fmt: skip
    assert_allclose(g.aim_ned_m, [1070, -30, -100])


def test_join_layers_hand_values() -> None:
    from swarm_companion.frames import euler_to_unit_quat
    from swarm_companion.guidance import JoinRules, layered_offset
    from swarm_companion.kinematics import scalar_kinematics

    q = euler_to_unit_quat(0.0, 0.0, math.pi / 2)
    east = scalar_kinematics((0.0, 0.0, -1000.0), (0.0, 20.0, 0.0), q, 20.0, None)
    rules = JoinRules(layer_m=10.0, layer_far_m=300.0, layer_near_m=60.0)
    slot = (-30.0, 30.0, 25.0)  # frontal flying east: the slot 30 m west, 30 m south, 25 m below
    # the slot is at north -30, east -30; the follower 400 m west of it: the whole layer
    assert layered_offset((-30.0, -430.0, 0.0), east, SlotFrame.COURSE, slot, rules, 3) == (
        -30.0,
        30.0,
        25.0 - 30.0,
    )
    # 180 m from the slot (north 150, east 90: a 3-4-5 triangle from it): half the layer
    assert layered_offset(
        (-30.0 + 108.0, -30.0 + 144.0, 0.0), east, SlotFrame.COURSE, slot, rules, 2
    ) == pytest.approx((-30.0, 30.0, 25.0 - 10.0))
    # within the near distance, and the leader (rank 0), and the rule off: unchanged
    assert layered_offset((-30.0, -80.0, 0.0), east, SlotFrame.COURSE, slot, rules, 4) == slot
    assert layered_offset((-30.0, -430.0, 0.0), east, SlotFrame.COURSE, slot, rules, 0) == slot
    off = JoinRules(layer_m=0.0)
    assert layered_offset((-30.0, -430.0, 0.0), east, SlotFrame.COURSE, slot, off, 3) == slot
    with pytest.raises(ValueError, match="layer_far_m"):
        JoinRules(layer_m=10.0, layer_far_m=50.0, layer_near_m=60.0)
    with pytest.raises(ValueError, match="layer_m"):
        JoinRules(layer_m=-1.0)
