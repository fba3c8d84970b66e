"""The single-vehicle scalar paths of frames, guidance and control equal the array paths.

Each case runs the same inputs once unbatched (the scalar `math` path) and once as a batch of
one (the numpy path) and compares every output and every piece of memory; the geodetic
conversion is compared with pymap3d over a 10 km box.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pymap3d
import pytest
from numpy.testing import assert_allclose

from swarm_companion import control, guidance
from swarm_companion.control import ControlState, SetpointController, ThrustMode
from swarm_companion.frames import (
    GeoOrigin,
    dcm_to_euler,
    euler_to_dcm,
    euler_to_quat,
    heading_dcm,
    quat_normalize,
    quat_to_dcm,
)
from swarm_companion.guidance import (
    AttitudeCoordination,
    GuidanceConfig,
    GuidanceOutput,
    GuidanceState,
    JoinRules,
    SlotFrame,
    guidance_step,
)
from swarm_companion.kinematics import KinematicState
from swarm_companion.laws import (
    GuidanceLaw,
    LawState,
    NonlinearGuidance,
    ProportionalNavigation,
    PurePursuit,
    SlotPid,
)

RTOL = ATOL = 1e-11  # round-off only: the two paths evaluate the same formulas


def _close(actual: Any, desired: Any, name: str = "") -> None:
    assert_allclose(actual, desired, rtol=RTOL, atol=ATOL, err_msg=name)


def _random_state(rng: np.random.Generator, with_omega: bool) -> KinematicState:
    vel = rng.normal(0.0, 4.0, 3) + rng.choice([-1.0, 1.0]) * np.array([20.0, 0.0, 0.0])
    q = euler_to_quat(rng.uniform(-0.8, 0.8), rng.uniform(-0.4, 0.4), rng.uniform(-3.1, 3.1))
    return KinematicState(
        pos_ned_m=rng.normal(0.0, 80.0, 3),
        vel_ned_mps=vel,
        q_body_to_ned=q * rng.uniform(0.9, 1.1),  # a slightly denormalised wire value
        airspeed_mps=np.array(rng.uniform(14.0, 38.0)),
        omega_body_radps=rng.normal(0.0, 0.2, 3) if with_omega else None,
    )


def _as_batch(s: KinematicState) -> KinematicState:
    return KinematicState(
        s.pos_ned_m[None],
        s.vel_ned_mps[None],
        s.q_body_to_ned[None],
        s.airspeed_mps[None],
        None if s.omega_body_radps is None else s.omega_body_radps[None],
    )


def _batch_state(g: GuidanceState) -> GuidanceState:
    return GuidanceState(
        law=LawState(g.law.integral_m_s[None]),
        speed=guidance.SpeedLoopState(np.asarray(g.speed.integral_m_s)[None]),
        coordination=guidance.CoordinationState(g.coordination.frontal_euler_rate_radps[None]),
    )


def _compare_outputs(single: GuidanceOutput, batch: GuidanceOutput) -> None:
    for name in GuidanceOutput.__dataclass_fields__:
        a = np.asarray(getattr(single, name))
        b = np.asarray(getattr(batch, name))[0]
        assert a.shape == b.shape, name
        _close(a, b, name)


def _count_calls(monkeypatch: pytest.MonkeyPatch, module: Any, name: str) -> list[int]:
    calls = [0]
    original: Callable[..., Any] = getattr(module, name)

    def spy(*args: Any, **kwargs: Any) -> Any:
        calls[0] += 1
        return original(*args, **kwargs)

    monkeypatch.setattr(module, name, spy)
    return calls


LAWS: list[GuidanceLaw] = [
    PurePursuit(),
    PurePursuit(gain_per_s=0.7),
    ProportionalNavigation(),
    NonlinearGuidance(),
    SlotPid(),
]


@pytest.mark.parametrize("law", LAWS, ids=lambda law: f"{law.name}")
@pytest.mark.parametrize("frame", list(SlotFrame), ids=lambda f: f.value)
def test_guidance_single_equals_batch_of_one(
    law: GuidanceLaw, frame: SlotFrame, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls = _count_calls(monkeypatch, guidance, "_guidance_step_single")
    rng = np.random.default_rng(11)
    n_steps = 0
    for case in range(40):
        coordination = AttitudeCoordination(enabled=case % 4 != 3)
        config = GuidanceConfig(
            law=law, slot_frame=frame, lead_time_s=[2.0, 0.0, 1.3][case % 3],
            coordination=coordination,
        )  # fmt: skip
        g_single = GuidanceState.zeros()
        g_batch = GuidanceState.zeros((1,))
        offset = np.array([-30.0, rng.choice([-30.0, 30.0]), rng.normal(0.0, 3.0)])
        for _ in range(5):  # a few steps so the memories (integrals, filters) evolve
            own = _random_state(rng, with_omega=case % 2 == 0)
            frontal = _random_state(rng, with_omega=case % 5 != 1)
            dt = float(rng.uniform(0.005, 0.05))
            out_s, g_single = guidance_step(own, frontal, offset, config, g_single, dt)
            out_b, g_batch = guidance_step(
                _as_batch(own), _as_batch(frontal), offset[None], config, g_batch, dt
            )
            _compare_outputs(out_s, out_b)
            _close(g_single.law.integral_m_s, g_batch.law.integral_m_s[0])
            _close(g_single.speed.integral_m_s, g_batch.speed.integral_m_s[0])
            _close(
                g_single.coordination.frontal_euler_rate_radps,
                g_batch.coordination.frontal_euler_rate_radps[0],
            )
            n_steps += 1
    # every unbatched call took the scalar path, no batched one did
    assert calls[0] == n_steps == 200


def _fixed(pos: list[float], vel: list[float], yaw: float = 0.0) -> KinematicState:
    return KinematicState(
        np.array(pos), np.array(vel), euler_to_quat(0.0, 0.0, yaw), np.array(20.0), np.zeros(3)
    )


@pytest.mark.parametrize(
    ("own", "expect_accel"),
    [
        # sitting on the carrot: zero range gives zero acceleration
        (_fixed([40.0, -30.0, -100.0], [20.0, 0.0, 0.0]), [0.0, 0.0, 0.0]),
        # zero speed: zero acceleration
        (_fixed([0.0, 0.0, -100.0], [0.0, 0.0, 0.0]), [0.0, 0.0, 0.0]),
        # carrot dead behind: full N|V| = 30 m/s² to the right of V (east for V north)
        (_fixed([100.0, -30.0, -100.0], [20.0, 0.0, 0.0]), [0.0, 30.0, 0.0]),
        # carrot dead behind a vertical V (straight down): north
        (_fixed([40.0, -30.0, -150.0], [0.0, 0.0, -20.0]), [30.0, 0.0, 0.0]),
    ],
    ids=["zero-range", "zero-speed", "dead-behind", "vertical-behind"],
)
def test_guidance_singular_cases_single_equals_batch(
    own: KinematicState, expect_accel: list[float]
) -> None:
    frontal = _fixed([0.0, 0.0, -100.0], [20.0, 0.0, 0.0])
    offset = np.array([0.0, -30.0, 0.0])  # slot (0, -30, -100), carrot 40 m north of it
    # the carrot fixed at 2 s (no intercept, and not moved ahead of a follower past its slot)
    config = GuidanceConfig(join=JoinRules(intercept_ratio=0.0, carrot_ahead=False))
    out_s, _ = guidance_step(own, frontal, offset, config, GuidanceState.zeros(), 0.02)
    out_b, _ = guidance_step(
        _as_batch(own), _as_batch(frontal), offset[None], config, GuidanceState.zeros((1,)), 0.02
    )
    _compare_outputs(out_s, out_b)
    assert_allclose(out_s.aim_ned_m, [40.0, -30.0, -100.0], atol=1e-12)
    assert_allclose(out_s.accel_ned_mps2, expect_accel, atol=1e-9)


def test_guidance_single_rejects_bad_input_like_the_array_path() -> None:
    own = _fixed([0.0, 0.0, -100.0], [20.0, 0.0, 0.0])
    frontal = _fixed([30.0, 0.0, -100.0], [20.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="slot_offset_m: every entry must be finite"):
        guidance_step(
            own, frontal, [math.nan, 0.0, 0.0], GuidanceConfig(), GuidanceState.zeros(), 0.02
        )
    with pytest.raises(ValueError, match="lead_time_s"):
        guidance_step(
            own, frontal, [-30.0, 0.0, 0.0], GuidanceConfig(lead_time_s=-1.0),
            GuidanceState.zeros(), 0.02,
        )  # fmt: skip
    with pytest.raises(ValueError, match="dt_s"):
        guidance_step(
            own, frontal, [-30.0, 0.0, 0.0], GuidanceConfig(), GuidanceState.zeros(), -1.0
        )
    with pytest.raises(ValueError, match="gain_per_s"):
        guidance_step(
            own, frontal, [-30.0, 0.0, 0.0], GuidanceConfig(law=PurePursuit(gain_per_s=-1.0)),
            GuidanceState.zeros(), 0.02,
        )  # fmt: skip


def _batch_control(c: ControlState) -> ControlState:
    return ControlState(
        bank_rad=np.asarray(c.bank_rad)[None],
        pitch_rad=np.asarray(c.pitch_rad)[None],
        thrust=np.asarray(c.thrust)[None],
        airspeed_integral_m=np.asarray(c.airspeed_integral_m)[None],
    )


@pytest.mark.parametrize("mode", list(ThrustMode), ids=lambda m: m.value)
def test_control_single_equals_batch_of_one(
    mode: ThrustMode, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls = _count_calls(monkeypatch, SetpointController, "_step_single")
    ctrl = SetpointController(thrust_mode=mode)
    rng = np.random.default_rng(5)
    n_steps = 0
    for case in range(60):
        own = _random_state(rng, with_omega=False)
        if case % 10 == 9:  # standing still: the bank falls back to east, no dgamma
            own = KinematicState(own.pos_ned_m, np.zeros(3), own.q_body_to_ned, np.array(0.0))
        c_single = ControlState.initial(own, thrust=None if case % 2 else rng.uniform(0, 1))
        c_batch = _batch_control(c_single)
        for _ in range(4):
            accel = rng.normal(0.0, 6.0, 3)
            v_cmd = float(rng.uniform(10.0, 40.0))
            dt = float(rng.uniform(0.005, 0.1))
            ff = None if case % 3 == 0 else float(rng.normal(0.0, 0.1))
            gamma = None if case % 4 == 0 else float(rng.normal(0.0, 0.1))
            rates = None if case % 5 == 0 else rng.normal(0.0, 0.3, 3)
            sp_s, c_single = ctrl.step(
                accel, own, v_cmd, dt, c_single,
                turn_rate_ff_radps=ff, gamma_ref_rad=gamma, euler_rate_cmd_radps=rates,
            )  # fmt: skip
            sp_b, c_batch = ctrl.step(
                accel[None], _as_batch(own), np.array([v_cmd]), dt, c_batch,
                turn_rate_ff_radps=None if ff is None else np.array([ff]),
                gamma_ref_rad=None if gamma is None else np.array([gamma]),
                euler_rate_cmd_radps=None if rates is None else rates[None],
            )  # fmt: skip
            n_steps += 1
            assert sp_s.type_mask == sp_b.type_mask
            for name in ("q_body_to_ned", "roll_rad", "pitch_rad", "yaw_rad", "airspeed_cmd_mps"):
                a, b = np.asarray(getattr(sp_s, name)), np.asarray(getattr(sp_b, name))[0]
                assert a.shape == b.shape, name
                _close(a, b, name)
            for name in ("thrust", "body_rates_radps"):
                a_opt, b_opt = getattr(sp_s, name), getattr(sp_b, name)
                assert (a_opt is None) == (b_opt is None), name
                if a_opt is not None:
                    _close(a_opt, b_opt[0], name)
            for name in ControlState.__dataclass_fields__:
                a, b = np.asarray(getattr(c_single, name)), np.asarray(getattr(c_batch, name))[0]
                _close(a, b, name)
    assert calls[0] == n_steps == 240


def test_control_single_rejects_non_finite_like_the_array_path() -> None:
    own = _fixed([0.0, 0.0, 0.0], [20.0, 0.0, 0.0])
    st = ControlState.initial(own)
    with pytest.raises(ValueError, match="accel_ned_mps2 and airspeed_cmd_mps must be finite"):
        SetpointController().step([0.0, math.inf, 0.0], own, 20.0, 0.02, st)
    with pytest.raises(ValueError, match="accel_ned_mps2 and airspeed_cmd_mps must be finite"):
        SetpointController().step([0.0, 0.0, 0.0], own, math.nan, 0.02, st)


@pytest.mark.parametrize("v", [5.0, 20.0, 22.5, 25.0, 30.0, 36.0, 50.0])
def test_scalar_trim_throttle_equals_the_table_interpolation(v: float) -> None:
    assert_allclose(control._trim_throttle_single(v), control.trim_throttle(v), rtol=1e-14)


def test_frames_single_equals_batch_of_one() -> None:
    rng = np.random.default_rng(2)
    for _ in range(300):
        q = rng.normal(0.0, 1.0, 4)
        _close(quat_normalize(q), quat_normalize(q[None])[0])
        _close(quat_to_dcm(q), quat_to_dcm(q[None])[0])
        roll, pitch, yaw = rng.uniform(-3.1, 3.1), rng.uniform(-1.5, 1.5), rng.uniform(-3.1, 3.1)
        _close(euler_to_quat(roll, pitch, yaw), euler_to_quat([roll], [pitch], [yaw])[0])
        _close(heading_dcm(yaw), heading_dcm(np.array([yaw]))[0])
        dcm = quat_to_dcm(q)
        single, batch = dcm_to_euler(dcm), dcm_to_euler(dcm[None])
        for a, b in zip(single, batch, strict=True):
            assert np.shape(a) == ()
            _close(a, b[0])
    # gimbal lock: both paths report roll 0 and the whole vertical rotation as yaw
    locked = euler_to_dcm(0.4, math.pi / 2, 1.0)
    single, batch = dcm_to_euler(locked), dcm_to_euler(locked[None])
    assert float(single[0]) == float(batch[0][0]) == 0.0
    assert_allclose(single[2], batch[2][0], atol=1e-12)
    with pytest.raises(ValueError, match="norm above 1e-9"):
        quat_to_dcm([0.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="finite"):
        quat_normalize([1.0, math.nan, 0.0, 0.0])


@pytest.mark.parametrize(
    ("lat0", "lon0", "alt0"),
    [(-35.363262, 149.165237, 0.0), (46.5, 6.6, 400.0), (78.2, -15.6, 10.0), (0.0, 179.99, 0.0)],
)
def test_scalar_to_ned_matches_pymap3d_to_a_micrometre_over_10km(
    lat0: float, lon0: float, alt0: float
) -> None:
    origin = GeoOrigin(lat0, lon0, alt0)
    rng = np.random.default_rng(8)
    ned = np.column_stack(
        [
            rng.uniform(-10_000, 10_000, 300),
            rng.uniform(-10_000, 10_000, 300),
            rng.uniform(-2_000, 300, 300),
        ]
    )
    lat, lon, alt = pymap3d.ned2geodetic(ned[:, 0], ned[:, 1], ned[:, 2], lat0, lon0, alt0)
    worst = 0.0
    for i in range(ned.shape[0]):
        point = origin.to_ned(float(lat[i]), float(lon[i]), float(alt[i]))  # the scalar path
        n, e, d = pymap3d.geodetic2ned(lat[i], lon[i], alt[i], lat0, lon0, alt0)
        assert point.shape == (3,)
        worst = max(worst, float(np.max(np.abs(point - np.array([n, e, d])))))
        # numpy scalars and 0-d arrays take the same path
        assert_allclose(origin.to_ned(lat[i], np.array(lon[i]), alt[i]), point, rtol=0, atol=0)
    assert worst < 1e-6
    # the array path (pymap3d) gives the same batch
    assert_allclose(origin.to_ned(lat, lon, alt), ned, atol=1e-6)


def test_scalar_to_ned_rejects_bad_points() -> None:
    origin = GeoOrigin(47.0, 8.0, 500.0)
    with pytest.raises(ValueError, match="lat_deg, lon_deg and alt_m must be finite"):
        origin.to_ned(47.0, math.inf, 500.0)
    with pytest.raises(ValueError, match=r"lat_deg must be in \[-90, 90\]"):
        origin.to_ned(91.0, 8.0, 500.0)
    assert_allclose(origin.to_ned(47.0, 8.0, 600.0), [0.0, 0.0, -100.0], atol=1e-8)
