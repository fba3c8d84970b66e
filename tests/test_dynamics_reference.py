"""The 6-DOF model against the book code's published check values (docs/aerosonde.md)."""

from __future__ import annotations

import math

import numpy as np
from numpy.testing import assert_allclose

from sim_autopilot.aerosonde import DEFAULT
from sim_autopilot.dynamics import (
    AUX_THRUST,
    AUX_TORQUE,
    E0,
    E3,
    N_AUX,
    PD,
    PN,
    forces_moments_py,
    initial_state,
    step_batch,
)
from sim_autopilot.trim import compute_trim


def test_chapter4_forces_moments_and_propeller() -> None:
    x = initial_state(0.0, 0.0, 0.0, 25.0, 0.0)
    fm, aux = forces_moments_py(x, np.array([-0.2, 0.0, 0.005, 0.5]))
    assert_allclose(aux[AUX_THRUST], -12.4307, atol=1e-4)
    assert_allclose(aux[AUX_TORQUE], -0.49880, atol=1e-5)
    assert_allclose(fm[:3], [-12.1097, 0.20707, 63.4437], atol=1e-4)
    assert_allclose(fm[3:], [0.50637, 8.75643, -0.21775], atol=1e-5)


def test_level_trim_at_25mps_matches_published_point() -> None:
    t = compute_trim(25.0)
    assert t.residual < 1e-9
    assert_allclose(t.alpha_rad, 0.0500, atol=2e-4)
    assert_allclose(t.pitch_rad, t.alpha_rad, atol=1e-9)
    assert abs(t.elevator_rad - (-0.1248)) < 3e-4
    assert abs(t.throttle - 0.6768) < 1e-3
    assert_allclose(t.aileron_rad, 0.0018, atol=1e-4)
    assert_allclose(t.rudder_rad, -0.0003, atol=1e-4)


def test_trim_throttle_across_speed_range() -> None:
    assert_allclose(compute_trim(20.0).throttle, 0.555, atol=1e-3)
    assert_allclose(compute_trim(36.0).throttle, 0.965, atol=1e-3)


def test_coordinated_turn_trim_bank_matches_kinematics() -> None:
    va, radius = 20.0, 400.0
    t = compute_trim(va, radius)
    # coordinated turn: tan(phi) = V^2 / (g R), to within the pitch-attitude coupling (2 %)
    assert_allclose(t.bank_rad, math.atan(va**2 / (9.81 * radius)), atol=3e-3)
    assert t.residual < 1e-9


def _fly_trim(seconds: float, n: int = 1) -> np.ndarray:
    t = compute_trim(25.0)
    xs = np.tile(t.state, (n, 1))
    xs[:, PD] = -1000.0
    act = np.tile(t.controls, (n, 1))
    cmd = act.copy()
    zeros = np.zeros((n, 3))
    rho = np.full(n, DEFAULT.rho_kgpm3)
    work = np.zeros((n, 6, 13))
    aux = np.zeros((n, N_AUX))
    prm = DEFAULT.pack()
    for _ in range(round(seconds / 0.01)):
        step_batch(xs, act, cmd, zeros, zeros, rho, prm, 0.01, work, aux)
    return xs


def test_trimmed_aircraft_flies_straight_and_level_open_loop() -> None:
    xs = _fly_trim(5.0)
    assert_allclose(xs[0, PN], 125.0, atol=0.05)  # 5 s at 25 m/s
    assert_allclose(xs[0, PD], -1000.0, atol=0.05)
    assert_allclose(np.linalg.norm(xs[0, E0 : E3 + 1]), 1.0, atol=1e-12)


def test_batch_of_n_equals_each_stepped_alone() -> None:
    rng = np.random.default_rng(7)
    n = 6
    t = compute_trim(22.0)
    xs = np.tile(t.state, (n, 1)) + rng.normal(0, 0.02, (n, 13))
    act = np.tile(t.controls, (n, 1))
    cmd = act + rng.normal(0, 0.05, (n, 4))
    wind = rng.normal(0, 2, (n, 3))
    gust = rng.normal(0, 1, (n, 3))
    rho = np.full(n, DEFAULT.rho_kgpm3)
    prm = DEFAULT.pack()
    xb, ab = xs.copy(), act.copy()
    for _ in range(50):
        step_batch(
            xb, ab, cmd, wind, gust, rho, prm, 0.01, np.zeros((n, 6, 13)), np.zeros((n, N_AUX))
        )
    for k in range(n):
        x1, a1 = xs[k : k + 1].copy(), act[k : k + 1].copy()
        for _ in range(50):
            step_batch(
                x1,
                a1,
                cmd[k : k + 1],
                wind[k : k + 1],
                gust[k : k + 1],
                rho[k : k + 1],
                prm,
                0.01,
                np.zeros((1, 6, 13)),
                np.zeros((1, N_AUX)),
            )
        assert_allclose(xb[k], x1[0], rtol=0, atol=1e-12)
        assert_allclose(ab[k], a1[0], rtol=0, atol=1e-12)
