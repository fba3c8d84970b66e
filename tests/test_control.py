"""Acceleration -> setpoint against hand-worked numbers, and a point-mass closed loop."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from swarm_companion.control import (
    ALPHA_MAX_RAD,
    ALPHA_MIN_RAD,
    ControlLimits,
    ControlState,
    ScalarControlState,
    SetpointController,
    ThrottleGains,
    ThrustMode,
    bank_from_lateral_accel,
    body_rates_from_euler_rates,
    flight_path_angle_rad,
    pitch_from_vertical_accel,
    rate_limit,
    trim_throttle,
)
from swarm_companion.frames import euler_to_quat
from swarm_companion.guidance import GuidanceConfig, GuidanceState, guidance_step
from swarm_companion.kinematics import KinematicState

DEG = math.pi / 180.0
G = 9.81


def own_state(
    vel: list[float],
    roll: float = 0.0,
    pitch: float = 0.0,
    yaw: float = 0.0,
    airspeed: float = 20.0,
) -> KinematicState:
    return KinematicState(
        pos_ned_m=np.zeros(3),
        vel_ned_mps=np.array(vel, dtype=float),
        q_body_to_ned=euler_to_quat(roll, pitch, yaw),
        airspeed_mps=np.array(airspeed),
    )


def test_bank_from_lateral_accel_hand_values() -> None:
    # a_lat = g to the right of a north track: 45° right wing down
    assert_allclose(bank_from_lateral_accel([0, G, 0], [20, 0, 0]), math.pi / 4)
    assert_allclose(bank_from_lateral_accel([0, -G, 0], [20, 0, 0]), -math.pi / 4)
    # heading east, right is south
    assert_allclose(bank_from_lateral_accel([-G, 0, 0], [0, 20, 0]), math.pi / 4)
    # vertical and along-track parts do not bank
    assert_allclose(bank_from_lateral_accel([5, 0, -3], [20, 0, 0]), 0.0)
    # feed-forward of a 4 km turn at 20 m/s: atan(20 · 0.005 / 9.81)
    assert_allclose(bank_from_lateral_accel([0, 0, 0], [20, 0, 0], 0.005), math.atan(0.1 / G))
    # climbing: only the horizontal speed enters the centripetal term
    assert_allclose(bank_from_lateral_accel([0, 0, 0], [20, 0, -5], 0.005), math.atan(0.1 / G))
    # not moving: finite
    assert np.isfinite(bank_from_lateral_accel([0, 3, 0], [0, 0, 0]))


def test_pitch_from_vertical_accel_hand_values() -> None:
    # 2 m/s² up at 20 m/s over τ = 1 s: Δγ = 0.1 rad; plus γ_ref 0.02 and α 0.05
    assert_allclose(pitch_from_vertical_accel([0, 0, -2], [20, 0, 0], 0.02, 0.05, 1.0), 0.17)
    assert_allclose(pitch_from_vertical_accel([0, 0, 2], [20, 0, 0], 0.0, 0.0, 1.0), -0.1)
    assert_allclose(pitch_from_vertical_accel([0, 0, -2], [0, 0, 0], 0.0, 0.05, 1.0), 0.05)
    assert_allclose(flight_path_angle_rad([20, 0, -20]), math.pi / 4)


def test_trim_throttle_table() -> None:
    assert_allclose(trim_throttle([20.0, 25.0, 36.0]), [0.555, 0.6768, 0.965])
    assert_allclose(trim_throttle(22.5), (0.555 + 0.6768) / 2)
    assert_allclose(trim_throttle([10.0, 40.0]), [0.555, 0.965])


def test_rate_limit_steps() -> None:
    assert_allclose(rate_limit(0.0, 1.0, 0.5, 0.1), 0.05)
    assert_allclose(rate_limit(0.0, -1.0, 0.5, 0.1), -0.05)
    assert_allclose(rate_limit(0.0, 0.01, 0.5, 0.1), 0.01)


def test_body_rates_inverse_hand_value() -> None:
    # level, wings level: Euler rates are body rates
    assert_allclose(body_rates_from_euler_rates(0.0, 0.0, [0.1, 0.2, 0.3]), [0.1, 0.2, 0.3])
    # a coordinated level turn at 30° bank, 0.1 rad/s: q = ψ̇ sin φ, r = ψ̇ cos φ
    assert_allclose(
        body_rates_from_euler_rates(30 * DEG, 0.0, [0, 0, 0.1]), [0, 0.05, 0.1 * math.cos(30 * DEG)]
    )


def test_bank_limit_and_rate_limit_step_count() -> None:
    ctrl = SetpointController()
    own = own_state([20, 0, 0])
    st = ControlState.initial(own)
    banks = []
    for _ in range(60):
        sp, st = ctrl.step([0, 3 * G, 0], own, 20.0, 0.02, st)
        banks.append(float(sp.roll_rad))
    steps = np.diff([0.0, *banks])
    # 45°/s · 0.02 s = 0.9° per step until the 35° limit, reached on step ceil(35/0.9) = 39
    assert_allclose(steps[:38], 0.9 * DEG, rtol=1e-9)
    assert_allclose(banks[38:], 35 * DEG, rtol=1e-12)
    assert banks[37] < 35 * DEG
    assert_allclose(sp.q_body_to_ned, euler_to_quat(35 * DEG, 0.0, 0.0), atol=1e-12)


def test_pitch_target_limit_and_rate() -> None:
    ctrl = SetpointController()
    # level flight at α = 0.05 rad: 2 m/s² up → target 0.05 + 0.1 = 0.15 rad
    own = own_state([20, 0, 0], pitch=0.05)
    st = ControlState.initial(own)
    sp, st = ctrl.step([0, 0, -2], own, 20.0, 0.02, st)
    assert_allclose(sp.pitch_rad, 0.05 + 15 * DEG * 0.02)
    for _ in range(200):
        sp, st = ctrl.step([0, 0, -2], own, 20.0, 0.02, st)
    assert_allclose(sp.pitch_rad, 0.15)
    for _ in range(200):
        sp, st = ctrl.step([0, 0, -50], own, 20.0, 0.02, st)
    assert_allclose(sp.pitch_rad, 25 * DEG)  # the sim autopilot's LIM_PITCH_MAX
    for _ in range(300):
        sp, st = ctrl.step([0, 0, 50], own, 20.0, 0.02, st)
    assert_allclose(sp.pitch_rad, -25 * DEG)


def test_thrust_pi_feedforward_rate_limit_and_anti_windup() -> None:
    ctrl = SetpointController(
        limits=ControlLimits(thrust_rate_max_per_s=0.5),
        gains=ThrottleGains(kp_per_mps=0.1, ki_per_m=0.02),
    )
    own = own_state([25, 0, 0], airspeed=25.0)
    st = ControlState.initial(own)
    assert_allclose(st.thrust, 0.6768)
    # on speed: trim throttle, nothing to integrate
    sp, st = ctrl.step([0, 0, 0], own, 25.0, 0.02, st)
    assert sp.thrust is not None
    assert_allclose(sp.thrust, 0.6768)
    # 2 m/s short of a 27 m/s command: target trim(27) + 0.2 + 0.02·(2·0.02); rate 0.5/s
    sp, st = ctrl.step([0, 0, 0], own, 27.0, 0.02, st)
    assert sp.thrust is not None
    assert_allclose(sp.thrust, 0.6768 + 0.01)
    for _ in range(30):
        sp, st = ctrl.step([0, 0, 0], own, 27.0, 0.02, st)
    target = float(trim_throttle(27.0)) + 0.2 + 0.02 * float(st.airspeed_integral_m)
    assert sp.thrust is not None
    assert_allclose(sp.thrust, target, rtol=1e-9)
    assert_allclose(st.airspeed_integral_m, 2.0 * 0.02 * 31)
    assert 0.9 < float(sp.thrust) < 1.0  # settled below saturation, past the rate limit
    # a big error saturates at 1.0 and freezes the integral
    frozen = None
    for _ in range(300):
        sp, st = ctrl.step([0, 0, 0], own, 36.0, 0.02, st)
        if sp.thrust is not None and float(sp.thrust) == 1.0 and frozen is None:
            frozen = float(st.airspeed_integral_m)
    assert sp.thrust is not None
    assert float(sp.thrust) == 1.0
    assert frozen is not None
    assert_allclose(st.airspeed_integral_m, frozen)


def test_airspeed_mode_hands_speed_through_and_type_mask() -> None:
    ctrl = SetpointController(thrust_mode=ThrustMode.AIRSPEED)
    own = own_state([20, 0, 0])
    st = ControlState.initial(own)
    sp, st = ctrl.step([0, 2, 0], own, 27.0, 0.02, st)
    assert sp.thrust is None
    assert_allclose(sp.airspeed_cmd_mps, 27.0)
    assert sp.type_mask == 1 | 2 | 4 | 64
    sp, st = ctrl.step([0, 2, 0], own, 27.0, 0.02, st, euler_rate_cmd_radps=[0.0, 0.0, 0.1])
    assert sp.type_mask == 64
    assert sp.body_rates_radps is not None
    assert_allclose(
        sp.body_rates_radps, body_rates_from_euler_rates(sp.roll_rad, sp.pitch_rad, [0, 0, 0.1])
    )
    thr = SetpointController().step([0, 0, 0], own, 20.0, 0.02, ControlState.initial(own))[0]
    assert thr.type_mask == 1 | 2 | 4


def test_limits_and_inputs_are_checked() -> None:
    with pytest.raises(ValueError, match="bank_max_rad"):
        ControlLimits(bank_max_rad=2.0)
    with pytest.raises(ValueError, match="thrust"):
        ControlLimits(thrust_min=0.8, thrust_max=0.5)
    own = own_state([20, 0, 0])
    with pytest.raises(ValueError, match="accel_ned_mps2"):
        SetpointController().step([math.nan, 0, 0], own, 20.0, 0.02, ControlState.initial(own))


def test_controller_batch_equals_single() -> None:
    rng = np.random.default_rng(4)
    n = 5
    vel = rng.normal(0, 3, (n, 3)) + np.array([20.0, 0, 0])
    own = KinematicState(
        np.zeros((n, 3)),
        vel,
        euler_to_quat(rng.uniform(-0.3, 0.3, n), rng.uniform(-0.1, 0.1, n), rng.uniform(-3, 3, n)),
        np.linalg.norm(vel, axis=1),
    )
    accel = rng.normal(0, 4, (n, 3))
    v_cmd = rng.uniform(16, 34, n)
    ctrl = SetpointController()
    sp_b, st_b = ctrl.step(
        accel, own, v_cmd, 0.02, ControlState.initial(own), turn_rate_ff_radps=np.full(n, 0.01)
    )
    for i in range(n):
        own_i = KinematicState(own.pos_ned_m[i], vel[i], own.q_body_to_ned[i], own.airspeed_mps[i])
        sp_i, st_i = ctrl.step(
            accel[i], own_i, v_cmd[i], 0.02, ControlState.initial(own_i), turn_rate_ff_radps=0.01
        )
        assert_allclose(sp_b.q_body_to_ned[i], sp_i.q_body_to_ned, atol=1e-12)
        assert sp_b.thrust is not None and sp_i.thrust is not None
        assert_allclose(sp_b.thrust[i], sp_i.thrust, atol=1e-12)
        assert_allclose(st_b.airspeed_integral_m[i], st_i.airspeed_integral_m, atol=1e-12)


# --------------------------------------------------------------------------- closed loop

ALPHA_RAD = 0.05  # point-mass angle of attack, about the Aerosonde's trim α (docs/aerosonde.md)
ROLL_LAG_S = 0.4  # first-order bank response, as in the point-mass study of docs/guidance.md
GAMMA_LAG_S = 0.5
THRUST_ACCEL_MPS2 = 4.0  # dV/dt per unit of throttle above trim: a crude propulsion model


def _plant_trim(v: np.ndarray) -> np.ndarray:
    return np.asarray(trim_throttle(v) + np.where(v > 36.0, (v - 36.0) * 0.026, 0.0))


def _leader(t_s: float, radius_m: np.ndarray) -> KinematicState:
    """Leader at 20 m/s, 100 m up, north; radius inf = straight, else a right turn."""
    v = 20.0
    omega = np.where(np.isinf(radius_m), 0.0, v / np.where(np.isinf(radius_m), 1.0, radius_m))
    psi = omega * t_s
    safe_r = np.where(np.isinf(radius_m), 1.0, radius_m)
    north = np.where(omega == 0.0, v * t_s, safe_r * np.sin(psi))
    east = np.where(omega == 0.0, 0.0, safe_r * (1.0 - np.cos(psi)))
    n = radius_m.shape[0]
    bank = np.arctan(v * omega / G)
    return KinematicState(
        pos_ned_m=np.stack([north, east, np.full(n, -100.0)], axis=-1),
        vel_ned_mps=np.stack([v * np.cos(psi), v * np.sin(psi), np.zeros(n)], axis=-1),
        q_body_to_ned=euler_to_quat(bank, ALPHA_RAD, psi),
        airspeed_mps=np.full(n, v),
        omega_body_radps=body_rates_from_euler_rates(
            bank, ALPHA_RAD, np.stack([0 * psi, 0 * psi, omega], -1)
        ),
    )


def test_point_mass_converges_and_holds_the_slot_straight_and_in_a_4km_turn() -> None:
    """From 500 m behind, 200 m aside and 20 m low, join a 30 m x 30 m slot and hold it.

    Vehicles 0, 1: carrot 2 s (the default), straight and R = 4 km right turn.
    Vehicles 2, 3: the same, pursuing the slot itself (lead 0): the weave of docs/guidance.md.
    """
    dt, t_end = 0.04, 300.0
    radius = np.array([np.inf, 4000.0, np.inf, 4000.0])
    n = radius.size
    offset = np.array([-30.0, 30.0, 0.0])
    pos = np.tile([-500.0, 200.0, -80.0], (n, 1))
    psi, gamma, speed, bank = np.zeros(n), np.zeros(n), np.full(n, 20.0), np.zeros(n)
    groups = [
        (slice(0, 2), GuidanceConfig(lead_time_s=2.0)),
        (slice(2, 4), GuidanceConfig(lead_time_s=0.0)),
    ]
    g_states = [GuidanceState.zeros((2,)), GuidanceState.zeros((2,))]
    ctrl = SetpointController()
    c_state: ControlState | None = None
    steps = round(t_end / dt)
    err = np.empty((steps, n))
    airspeed_log = np.empty((steps, n))
    bank_cmd_log = np.empty((steps, n))
    min_sep = np.full(n, np.inf)
    for k in range(steps):
        leader = _leader(k * dt, radius)
        vel = np.stack(
            [
                speed * np.cos(gamma) * np.cos(psi),
                speed * np.cos(gamma) * np.sin(psi),
                -speed * np.sin(gamma),
            ],
            -1,
        )
        own = KinematicState(pos, vel, euler_to_quat(bank, gamma + ALPHA_RAD, psi), speed.copy())
        if c_state is None:
            c_state = ControlState.initial(own)
        accel = np.empty((n, 3))
        v_cmd = np.empty(n)
        turn_ff = np.empty(n)
        for gi, (sl, cfg) in enumerate(groups):
            own_g = KinematicState(pos[sl], vel[sl], own.q_body_to_ned[sl], speed[sl])
            lead_g = KinematicState(
                leader.pos_ned_m[sl],
                leader.vel_ned_mps[sl],
                leader.q_body_to_ned[sl],
                leader.airspeed_mps[sl],
                None if leader.omega_body_radps is None else leader.omega_body_radps[sl],
            )
            out, g_states[gi] = guidance_step(own_g, lead_g, offset, cfg, g_states[gi], dt)
            accel[sl], v_cmd[sl], turn_ff[sl] = (
                out.accel_ned_mps2,
                out.airspeed_cmd_mps,
                out.turn_rate_ff_radps,
            )
            err[k, sl] = out.slot_error_m
        sp, c_state = ctrl.step(
            accel, own, v_cmd, dt, c_state,
            turn_rate_ff_radps=turn_ff,
            gamma_ref_rad=flight_path_angle_rad(leader.vel_ned_mps),
        )  # fmt: skip
        assert sp.thrust is not None
        airspeed_log[k] = speed
        bank_cmd_log[k] = sp.roll_rad
        min_sep = np.minimum(min_sep, np.linalg.norm(pos - leader.pos_ned_m, axis=1))
        # point-mass plant: lagged bank and flight path, throttle drives airspeed
        bank = bank + (sp.roll_rad - bank) * dt / ROLL_LAG_S
        gamma = gamma + (sp.pitch_rad - ALPHA_RAD - gamma) * dt / GAMMA_LAG_S
        speed = (
            speed + (THRUST_ACCEL_MPS2 * (sp.thrust - _plant_trim(speed)) - G * np.sin(gamma)) * dt
        )
        psi = psi + G * np.tan(bank) / speed * dt
        pos = pos + vel * dt

    t = np.arange(steps) * dt
    hold = t >= 150.0
    rms = np.sqrt(np.mean(err[hold] ** 2, axis=0))
    # carrot: holds the slot well inside the requirement (1 m straight, 2 m in the turn)
    assert rms[0] < 1.0
    assert rms[1] < 2.0
    assert np.max(err[hold, :2]) < 2.0
    # converged (last time outside 5 m) after the lower bound and before 90 s. The bound: a
    # straight dash at 36 m/s from (-500, 200, -80) to the slot (20 t - 30, 30, -100), within
    # 5 m: |(470 + 20 t, -170, -20)| - 5 = 36 t, i.e. 896 t² - 18440 t - 250175 = 0, t = 29.9 s
    last_out = np.array([t[np.nonzero(err[:, i] > 5.0)[0][-1]] for i in range(2)])
    assert np.all((last_out > 29.9) & (last_out < 90.0)), last_out
    # it closed at nearly top speed (the braking curve of SpeedLoop.brake_mps2 turns it down
    # before 36 m/s is reached) and never beyond the 36 m/s limit by more than the lag
    assert np.all(np.max(airspeed_log[:, :2], axis=0) > 34.5)
    assert np.all(np.max(airspeed_log[:, :2], axis=0) < 36.5)
    # setpoints stayed within the bank limit and its rate limit
    assert np.max(np.abs(bank_cmd_log)) <= 35 * DEG + 1e-12
    assert np.max(np.abs(np.diff(bank_cmd_log, axis=0))) <= 45 * DEG * dt + 1e-12
    # the join never came close to the leader
    assert np.all(min_sep[:2] > 25.0)
    # pursuing the slot itself weaves (docs/guidance.md: 8-10 m): far worse than the carrot
    assert np.all(rms[2:] > 3.0)
    assert np.all(np.isfinite(err))


@pytest.mark.parametrize("scalar", [True, False])
def test_climb_feedforward_and_energy_trade_hand_values(scalar: bool) -> None:
    """Hand-worked: the weight's share of thrust in a commanded climb, and the pitch-up that
    takes an overspeed once the throttle is at its minimum (no rate limits in the way)."""
    lim = ControlLimits(thrust_rate_max_per_s=100.0, pitch_rate_max_radps=100.0)
    gains = ThrottleGains(kp_per_mps=0.8, ki_per_m=0.0, climb_ff_per_rad=2.2)
    ctrl = SetpointController(limits=lim, gains=gains)

    def step(
        vel: list[float], airspeed: float, v_cmd: float, accel: list[float]
    ) -> tuple[float, float]:
        own = own_state(vel, airspeed=airspeed)
        st = ControlState.initial(own)
        if scalar:
            sp, _ = ctrl.step_floats(
                tuple(accel), own.scalar(), v_cmd, 0.02, ScalarControlState.initial(own.scalar())
            )
            return float(sp.thrust), float(sp.pitch_rad)  # type: ignore[arg-type]
        spa, _ = ctrl.step(accel, own, v_cmd, 0.02, st)
        return float(spa.thrust), float(spa.pitch_rad)  # type: ignore[arg-type]

    # level at 20 m/s, on speed, 1 m/s² up commanded: Δγ = a·τ/V = 1·1/20 = 0.05 rad,
    # thrust = trim(20) 0.555 + 2.2·0.05 = 0.665; pitch = γ 0.05 (alpha 0 in this state)
    thrust, pitch = step([20, 0, 0], 20.0, 20.0, [0, 0, -1.0])
    assert_allclose(thrust, 0.555 + 2.2 * 0.05, atol=1e-9)
    assert_allclose(pitch, 0.05, atol=1e-9)
    # 3 m/s too fast, level: raw thrust 0.555 − 0.8·3 < 0 → minimum; the excess beyond the
    # 0.5 m/s margin, 2.5 m/s, raises the pitch by 0.05·2.5 = 0.125 rad
    thrust, pitch = step([23, 0, 0], 23.0, 20.0, [0, 0, 0])
    assert thrust == 0.0
    assert_allclose(pitch, 0.05 * 2.5, atol=1e-9)
    # 0.4 m/s too fast: throttle still above its minimum (0.555 − 0.32) → no trade
    thrust, pitch = step([20.4, 0, 0], 20.4, 20.0, [0, 0, 0])
    assert_allclose(thrust, 0.555 - 0.8 * 0.4, atol=1e-9)
    assert_allclose(pitch, 0.0, atol=1e-12)


@pytest.mark.parametrize("scalar", [True, False])
def test_the_pitch_command_keeps_the_nose_down_through_an_updraft(scalar: bool) -> None:
    """Hand-worked: level inertial flight at 25 m/s (γ = 0) on speed, nothing commanded, the
    nose held at θ below the flight path by an updraft (θ − γ = θ). The pitch target is
    γ_ref + α = θ while α = θ stays within `ALPHA_MIN_RAD`..`ALPHA_MAX_RAD` (−20°..15°),
    and the nearer bound beyond them. With the old floor of −5° a follower holding level
    at −14° was commanded −5°: the updraft took it up."""
    lim = ControlLimits(pitch_rate_max_radps=100.0)
    ctrl = SetpointController(limits=lim, gains=ThrottleGains(ki_per_m=0.0))

    def pitch_cmd(theta_deg: float) -> float:
        own = own_state([25.0, 0, 0], pitch=theta_deg * DEG, airspeed=25.0)
        if scalar:
            sp, _ = ctrl.step_floats(
                (0.0, 0.0, 0.0), own.scalar(), 25.0, 0.02,
                ScalarControlState.initial(own.scalar()), gamma_ref_rad=0.0,
            )  # fmt: skip
            return float(sp.pitch_rad) / DEG
        spa, _ = ctrl.step([0.0, 0.0, 0.0], own, 25.0, 0.02, ControlState.initial(own),
                           gamma_ref_rad=np.array(0.0))  # fmt: skip
        return float(spa.pitch_rad) / DEG

    assert ALPHA_MIN_RAD == pytest.approx(-20.0 * DEG) and ALPHA_MAX_RAD == pytest.approx(15 * DEG)
    assert pitch_cmd(-14.0) == pytest.approx(-14.0, abs=1e-9)  # about 7 m/s of updraft
    assert pitch_cmd(-3.0) == pytest.approx(-3.0, abs=1e-9)
    assert pitch_cmd(-24.0) == pytest.approx(-20.0, abs=1e-9)  # beyond the floor: the floor
    assert pitch_cmd(12.0) == pytest.approx(12.0, abs=1e-9)
    assert pitch_cmd(20.0) == pytest.approx(15.0, abs=1e-9)  # beyond the ceiling: the ceiling


@pytest.mark.parametrize("scalar", [True, False])
def test_the_measured_angle_is_low_passed_when_asked(scalar: bool) -> None:
    """Hand-worked: `ThrottleGains.alpha_filter_tau_s`. Level inertial flight at 25 m/s on
    speed, nothing commanded, so the pitch target is the angle θ − γ = θ as the filter gives
    it. The first cycle takes the reading as it is (5°); then the nose is at 15°, and with
    τ = 1 s and cycles of 0.1 s the angle moves a tenth of the way each cycle: 6°, then 6.9°,
    the measured value itself where the filter is off (τ = 0, the default)."""
    lim = ControlLimits(pitch_rate_max_radps=100.0)

    def targets(tau_s: float) -> list[float]:
        ctrl = SetpointController(
            limits=lim, gains=ThrottleGains(ki_per_m=0.0, alpha_filter_tau_s=tau_s)
        )
        first = own_state([25.0, 0, 0], pitch=5.0 * DEG, airspeed=25.0)
        s_state = ScalarControlState.initial(first.scalar())
        a_state = ControlState.initial(first)
        out = []
        for theta in (5.0, 15.0, 15.0):
            own = own_state([25.0, 0, 0], pitch=theta * DEG, airspeed=25.0)
            if scalar:
                sp, s_state = ctrl.step_floats(
                    (0.0, 0.0, 0.0), own.scalar(), 25.0, 0.1, s_state, gamma_ref_rad=0.0
                )
                out.append(float(sp.pitch_rad) / DEG)
            else:
                spa, a_state = ctrl.step(
                    [0.0, 0.0, 0.0], own, 25.0, 0.1, a_state, gamma_ref_rad=np.array(0.0)
                )
                out.append(float(spa.pitch_rad) / DEG)
        return out

    assert ThrottleGains().alpha_filter_tau_s == 0.0
    assert targets(1.0) == pytest.approx([5.0, 6.0, 6.9], abs=1e-9)
    assert targets(0.0) == pytest.approx([5.0, 15.0, 15.0], abs=1e-9)
    assert targets(0.05) == pytest.approx([5.0, 15.0, 15.0], abs=1e-9)  # dt > τ: no memory
    with pytest.raises(ValueError, match="alpha_filter_tau_s"):
        ThrottleGains(alpha_filter_tau_s=-1.0)


@pytest.mark.parametrize("scalar", [True, False])
def test_a_follower_far_past_its_slot_at_idle_does_not_dive_for_height(scalar: bool) -> None:
    """Hand-worked: the speed priority of `ThrottleGains.speed_priority_ahead_m` (10 m). 3 m/s
    too fast at 23 m/s, the guidance asking for 1 m/s² down (a slot below): Δγ = −1·1/23 =
    −0.0434783 rad, and the energy trade adds 0.05·2.5 = 0.125 rad (the throttle at 0)."""
    lim = ControlLimits(thrust_rate_max_per_s=100.0, pitch_rate_max_radps=100.0)
    ctrl = SetpointController(limits=lim, gains=ThrottleGains(ki_per_m=0.0))

    def step(airspeed: float, a_down: float, along: float | None) -> tuple[float, float]:
        own = own_state([airspeed, 0, 0], airspeed=airspeed)
        accel = [0.0, 0.0, a_down]
        if scalar:
            sp, _ = ctrl.step_floats(
                (0.0, 0.0, a_down), own.scalar(), 20.0, 0.02,
                ScalarControlState.initial(own.scalar()), along_error_m=along,
            )  # fmt: skip
            return float(sp.thrust), float(sp.pitch_rad)  # type: ignore[arg-type]
        spa, _ = ctrl.step(
            accel, own, 20.0, 0.02, ControlState.initial(own),
            along_error_m=None if along is None else np.array(along),
        )  # fmt: skip
        return float(spa.thrust), float(spa.pitch_rad)  # type: ignore[arg-type]

    dgamma = -1.0 / 23.0
    # no along-track error given, or 5 m ahead, or exactly 10 m ahead: height keeps priority
    for along in (None, -5.0, -10.0):
        thrust, pitch = step(23.0, 1.0, along)
        assert thrust == 0.0
        assert_allclose(pitch, dgamma + 0.125, atol=1e-9)
    # 11 m ahead: the descent is dropped, the trade alone is left
    thrust, pitch = step(23.0, 1.0, -11.0)
    assert thrust == 0.0
    assert_allclose(pitch, 0.125, atol=1e-9)
    # a climb is kept: 1 m/s² up at 11 m ahead
    _, pitch = step(23.0, -1.0, -11.0)
    assert_allclose(pitch, -dgamma + 0.125, atol=1e-9)
    # not trading (0.4 m/s fast, throttle 0.555 − 0.32 − 2.2/20.4 > 0): it descends as asked
    thrust, pitch = step(20.4, 1.0, -50.0)
    assert_allclose(thrust, 0.555 - 0.8 * 0.4 - 2.2 / 20.4, atol=1e-9)
    assert_allclose(pitch, -1.0 / 20.4, atol=1e-9)
    # behind its slot (along > 0) nothing changes
    _, pitch = step(23.0, 1.0, 30.0)
    assert_allclose(pitch, dgamma + 0.125, atol=1e-9)


@pytest.mark.parametrize("bad", [-1.0, math.nan])
def test_a_negative_or_nan_speed_priority_setting_is_refused(bad: float) -> None:
    with pytest.raises(ValueError, match="speed_priority_ahead_m must be >= 0"):
        ThrottleGains(speed_priority_ahead_m=bad)
    with pytest.raises(ValueError, match="speed_priority_tau_s must be finite and > 0"):
        ThrottleGains(speed_priority_tau_s=bad)
    with pytest.raises(ValueError, match="speed_priority_tau_s"):
        ThrottleGains(speed_priority_tau_s=0.0)


@pytest.mark.parametrize("scalar", [True, False])
def test_the_speed_priority_reads_the_along_track_error_low_passed(scalar: bool) -> None:
    """Hand-worked: the filter of `ThrottleGains.speed_priority_tau_s` (1 s). From 0 m, a
    steady −20 m at 0.02 s steps: after n steps −20·(1 − 0.98ⁿ), −9.938 m at n = 34 (the
    descent kept), −10.139 m at n = 35 (dropped). A single noisy −50 m sample moves it 1 m."""
    lim = ControlLimits(thrust_rate_max_per_s=100.0, pitch_rate_max_radps=100.0)
    ctrl = SetpointController(limits=lim, gains=ThrottleGains(ki_per_m=0.0))
    own = own_state([23.0, 0, 0], airspeed=23.0)
    dgamma = -1.0 / 23.0
    s_state = ScalarControlState.initial(own.scalar())._replace(along_filtered_m=0.0)
    a_state = dataclasses.replace(ControlState.initial(own), along_filtered_m=np.array(0.0))

    def step(along: float) -> tuple[float, float]:
        nonlocal s_state, a_state
        if scalar:
            sp, s_state = ctrl.step_floats(
                (0.0, 0.0, 1.0), own.scalar(), 20.0, 0.02, s_state, along_error_m=along
            )
            return float(sp.pitch_rad), s_state.along_filtered_m
        spa, a_state = ctrl.step(
            [0.0, 0.0, 1.0], own, 20.0, 0.02, a_state, along_error_m=np.array(along)
        )
        return float(spa.pitch_rad), float(a_state.along_filtered_m)

    pitch, filt = step(-50.0)  # one outlier: 0 + (−50 − 0)·0.02
    assert_allclose(filt, -1.0, atol=1e-12)
    assert_allclose(pitch, dgamma + 0.125, atol=1e-9)
    s_state = s_state._replace(along_filtered_m=0.0)
    a_state = dataclasses.replace(a_state, along_filtered_m=np.array(0.0))
    for n in range(1, 36):
        pitch, filt = step(-20.0)
        assert_allclose(filt, -20.0 * (1.0 - 0.98**n), atol=1e-9)
        if n <= 34:
            assert_allclose(pitch, dgamma + 0.125, atol=1e-9)
    assert_allclose(pitch, 0.125, atol=1e-9)  # n = 35: below −10 m
    # no state yet (NaN): the first error is taken as it is
    fresh = ScalarControlState.initial(own.scalar())
    assert math.isnan(fresh.along_filtered_m)
    _, nxt = ctrl.step_floats((0.0, 0.0, 1.0), own.scalar(), 20.0, 0.02, fresh, along_error_m=-11.0)
    assert nxt.along_filtered_m == -11.0
