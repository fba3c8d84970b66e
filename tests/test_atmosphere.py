"""Atmosphere model: Dryden statistics, altitude tables, streams, shear and density values."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
from numpy.testing import assert_allclose, assert_array_equal

from sim_autopilot.atmosphere import (
    NOISE_BLOCK_STEPS,
    VA_MIN_MPS,
    Atmosphere,
    AtmosphereConfig,
    Turbulence,
    _second_order_noise,
    dryden_parameters,
    isa_density,
)

DT_S = 0.01


def _run(atm: Atmosphere, alt_m: np.ndarray, va_mps: np.ndarray, steps: int) -> np.ndarray:
    """Gust history, shape (steps, N, 3)."""
    out = np.empty((steps, atm.n, 3))
    for k in range(steps):
        out[k] = atm.step_gusts(alt_m, va_mps)
    return out


# ----------------------------------------------------------------------------- parameters

# docs/aerosonde.md (Beard & McLain table): L_u = L_v, L_w in m; σ_u = σ_v, σ_w in m/s.
TABLE = [
    (50.0, Turbulence.LIGHT, 200.0, 50.0, 1.06, 0.7),
    (50.0, Turbulence.MODERATE, 200.0, 50.0, 2.12, 1.4),
    (600.0, Turbulence.LIGHT, 533.0, 533.0, 1.5, 1.5),
    (600.0, Turbulence.MODERATE, 533.0, 533.0, 3.0, 3.0),
]


@pytest.mark.parametrize(("alt_m", "level", "l_uv", "l_w", "s_uv", "s_w"), TABLE)
def test_parameters_reproduce_reference_table(
    alt_m: float, level: Turbulence, l_uv: float, l_w: float, s_uv: float, s_w: float
) -> None:
    p = dryden_parameters(np.array([alt_m]), level)
    # The table rounds 1750 ft = 533.4 m to 533.
    assert_allclose([p.l_u_m[0], p.l_v_m[0], p.l_w_m[0]], [l_uv, l_uv, l_w], atol=0.5)
    assert_allclose(
        [p.sigma_u_mps[0], p.sigma_v_mps[0], p.sigma_w_mps[0]], [s_uv, s_uv, s_w], rtol=1e-12
    )


def test_severe_and_altitude_profile() -> None:
    alt = np.array([50.0, 600.0, 2000.0, 0.0, 3.048, 304.8, 452.4])
    p = dryden_parameters(alt, Turbulence.SEVERE)
    # Severe: 3x light at low altitude (W20 45 kt vs 15 kt), MIL-F-8785C Fig. 7 1e-5 curve at
    # 2000 ft (18.275 ft/s) at medium altitude, constant above.
    assert_allclose(p.sigma_u_mps[:3], [3.18, 5.5702, 5.5702], atol=1e-4)
    assert_allclose(p.sigma_w_mps[:3], [2.1, 5.5702, 5.5702], atol=1e-4)
    # Clamped at 10 ft: ground equals 3.048 m; L_w = h there.
    assert_allclose(p.l_w_m[3:5], [3.048, 3.048], rtol=1e-12)
    assert p.l_u_m[3] == p.l_u_m[4]
    # At the top of the low-altitude forms L_w = h; halfway to 600 m it is halfway to 533.4 m.
    assert_allclose(p.l_w_m[5], 304.8, rtol=1e-12)
    assert_allclose(p.l_w_m[6], 0.5 * (304.8 + 533.4), rtol=1e-12)
    # Continuity across both regime borders (a jump would show as a > 1e-6 relative step).
    edges = np.array([304.8 - 1e-7, 304.8 + 1e-7, 600.0 - 1e-7, 600.0 + 1e-7])
    q = dryden_parameters(edges, Turbulence.MODERATE)
    for arr in (q.l_u_m, q.l_w_m, q.sigma_u_mps, q.sigma_w_mps):
        assert_allclose(arr[0], arr[1], rtol=1e-6)
        assert_allclose(arr[2], arr[3], rtol=1e-6)
    none = dryden_parameters(alt, Turbulence.NONE)
    assert_array_equal(none.sigma_u_mps, np.zeros(7))


@pytest.mark.parametrize("d", [1e-5, 1e-3, 0.05, 0.0999, 0.1, 0.5, 3.0])
def test_second_order_noise_matches_van_loan(d: float) -> None:
    # Exact discrete noise covariance of x1' = -x1 + n, x2' = x1 - x2 over a step d (Van Loan).
    a = np.array([[-1.0, 0.0], [1.0, -1.0]])
    bq = np.array([[1.0, 0.0], [0.0, 0.0]])
    m = np.block([[-a, bq], [np.zeros((2, 2)), a.T]]) * d
    em = scipy.linalg.expm(m)
    phi = em[2:, 2:].T
    q = phi @ em[:2, 2:]
    l11, l21, l22 = _second_order_noise(d)
    chol = np.array([[l11, 0.0], [l21, l22]])
    assert_allclose(chol @ chol.T, q, rtol=1e-9, atol=1e-22)


# ----------------------------------------------------------------------------- statistics


@pytest.mark.parametrize("level", [Turbulence.LIGHT, Turbulence.MODERATE])
def test_gust_standard_deviation_at_600m(level: Turbulence) -> None:
    # 2000 aircraft x 40 s at 25 m/s, filters start stationary. With correlation time
    # L/Va = 21.3 s the standard error of each σ estimate is about 1.0 %, so 4 % is 4 SE;
    # a wrong gain (√2, √π, Va/L scaling) moves σ by 25 % or more.
    n, steps = 2000, 4000
    atm = Atmosphere(AtmosphereConfig(turbulence=level), n, np.random.default_rng(11), DT_S)
    alt, va = np.full(n, 600.0), np.full(n, 25.0)
    sumsq = np.zeros(3)
    for _ in range(steps):
        g = atm.step_gusts(alt, va)
        sumsq += np.einsum("ij,ij->j", g, g)
    std = np.sqrt(sumsq / (n * steps))
    sigma = {Turbulence.LIGHT: 1.5, Turbulence.MODERATE: 3.0}[level]
    assert_allclose(std, [sigma, sigma, sigma], rtol=0.04)


def test_gust_standard_deviation_at_50m_light() -> None:
    # L_w = 50 m: correlation time 2 s, so 20 s x 1000 aircraft gives σ_w to about 0.5 %;
    # u, v (L = 200 m, 8 s) to about 1 %. Window 3 %.
    n, steps = 1000, 2000
    atm = Atmosphere(
        AtmosphereConfig(turbulence=Turbulence.LIGHT), n, np.random.default_rng(5), DT_S
    )
    hist = _run(atm, np.full(n, 50.0), np.full(n, 25.0), steps)
    assert_allclose(hist.std(axis=(0, 1)), [1.06, 1.06, 0.7], rtol=0.03)


def test_autocorrelation_at_one_scale_length() -> None:
    # Stationary start, so ρ(τ) = E[g(0) g(τ)] / σ² over 4000 independent aircraft
    # (standard error ≤ 0.016). Dryden: ρ_u(τ) = e^(−a τ), ρ_v(τ) = (1 − a τ / 2) e^(−a τ),
    # a = Va / L. At 50 m, Va 25 m/s: L_u = L_v = 200 m (8 s), L_w = 50 m (2 s).
    n = 4000
    atm = Atmosphere(
        AtmosphereConfig(turbulence=Turbulence.MODERATE), n, np.random.default_rng(3), DT_S
    )
    alt, va = np.full(n, 50.0), np.full(n, 25.0)
    first = atm.step_gusts(alt, va)
    keep: dict[int, np.ndarray] = {}
    for k in range(1, 1601):
        g = atm.step_gusts(alt, va)
        if k in (200, 800, 1600):
            keep[k] = g

    def rho(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return (a * b).mean(axis=0) / np.sqrt((a * a).mean(axis=0) * (b * b).mean(axis=0))

    r800 = rho(first, keep[800])  # u, v at one L/Va; w at four L_w/Va
    r200 = rho(first, keep[200])  # w at one L_w/Va
    r1600 = rho(first, keep[1600])  # v at two L/Va: zero crossing of the Dryden v correlation
    assert_allclose(r800[0], math.exp(-1.0), atol=0.05)
    assert_allclose(r800[1], 0.5 * math.exp(-1.0), atol=0.05)
    assert_allclose(r200[2], 0.5 * math.exp(-1.0), atol=0.05)
    assert_allclose(r800[2], (1 - 2.0) * math.exp(-4.0), atol=0.05)
    assert_allclose(r1600[0], math.exp(-2.0), atol=0.05)
    assert_allclose(r1600[1], 0.0, atol=0.05)


# ----------------------------------------------------------------------------- streams


def test_seeded_runs_repeat_and_reset_replays() -> None:
    cfg = AtmosphereConfig(turbulence=Turbulence.LIGHT)
    alt, va = np.array([80.0, 700.0, 400.0]), np.array([20.0, 25.0, 30.0])
    a = _run(Atmosphere(cfg, 3, np.random.default_rng(42), DT_S), alt, va, 300)
    atm_b = Atmosphere(cfg, 3, np.random.default_rng(42), DT_S)
    b = _run(atm_b, alt, va, 300)
    assert_array_equal(a, b)
    atm_b.reset()
    assert_array_equal(_run(atm_b, alt, va, 300), a)
    c = _run(Atmosphere(cfg, 3, np.random.default_rng(43), DT_S), alt, va, 300)
    assert np.abs(a - c).max() > 0.1


def test_batch_equals_each_aircraft_alone() -> None:
    # Aircraft i of a batch built from Generator G draws from G.spawn(n)[i]; run 2.5 noise
    # blocks so the block refills are covered, with different heights and airspeeds
    # (one below the Va clamp, one above 600 m, one in the interpolation band).
    cfg = AtmosphereConfig(turbulence=Turbulence.MODERATE)
    n, steps = 4, NOISE_BLOCK_STEPS * 5 // 2
    alt = np.array([30.0, 200.0, 450.0, 800.0])
    va = np.array([15.0, 22.0, 30.0, 2.0])
    batch = _run(Atmosphere(cfg, n, np.random.default_rng(7), DT_S), alt, va, steps)
    children = np.random.default_rng(7).spawn(n)
    for i in range(n):
        alone = Atmosphere(cfg, 1, [children[i]], DT_S)
        assert_array_equal(_run(alone, alt[i : i + 1], va[i : i + 1], steps)[:, 0], batch[:, i])
    # Independent streams: no two aircraft see the same gusts.
    assert np.abs(batch[:, 0] - batch[:, 1]).max() > 0.1


def test_airspeed_is_clamped_to_minimum() -> None:
    cfg = AtmosphereConfig(turbulence=Turbulence.LIGHT)
    alt = np.array([100.0])
    slow = _run(Atmosphere(cfg, 1, np.random.default_rng(9), DT_S), alt, np.array([0.0]), 50)
    at_min = _run(
        Atmosphere(cfg, 1, np.random.default_rng(9), DT_S), alt, np.array([VA_MIN_MPS]), 50
    )
    assert_array_equal(slow, at_min)


def test_none_returns_exact_zeros() -> None:
    atm = Atmosphere(AtmosphereConfig(), 5, np.random.default_rng(1), DT_S)
    g = atm.step_gusts(np.full(5, 100.0), np.full(5, 25.0))
    assert g.shape == (5, 3)
    assert_array_equal(g, np.zeros((5, 3)))
    assert not g.flags.writeable
    assert atm.step_gusts(np.full(5, 100.0), np.full(5, 25.0)) is g


# ----------------------------------------------------------------------------- wind, density


def test_shear_profile_values() -> None:
    cfg = AtmosphereConfig(wind_ned_mps=(10.0, -4.0, 1.0), shear_exponent=1 / 7)
    atm = Atmosphere(cfg, 5, np.random.default_rng(0), DT_S)
    w = atm.steady_wind_ned(np.array([1000.0, 100.0, 1.0, 0.0, -5.0]))
    f100 = 0.1 ** (1 / 7)  # 0.719686
    f1 = 0.001 ** (1 / 7)  # 0.372759, clamp at 1 m
    assert_allclose(w[:, 0], [10.0, 10 * f100, 10 * f1, 10 * f1, 10 * f1], rtol=1e-12)
    assert_allclose(w[:, 1], [-4.0, -4 * f100, -4 * f1, -4 * f1, -4 * f1], rtol=1e-12)
    assert_allclose(w[:, 2], np.ones(5), rtol=0)
    assert_allclose(w[1, 0], 7.19686, atol=1e-5)
    uniform = Atmosphere(
        AtmosphereConfig(wind_ned_mps=(3.0, 4.0, 0.0)), 2, np.random.default_rng(0), DT_S
    )
    assert_array_equal(uniform.steady_wind_ned(np.array([5.0, 3000.0])), [[3, 4, 0], [3, 4, 0]])


def test_density_values() -> None:
    # ISA (U.S. Standard Atmosphere 1976 tables, geometric altitude).
    assert_allclose(
        isa_density(np.array([0.0, 1000.0, 5000.0])), [1.225, 1.1117, 0.7364], atol=1e-4
    )
    isa = Atmosphere(AtmosphereConfig(isa_density=True), 2, np.random.default_rng(0), DT_S)
    assert_allclose(isa.density(np.array([0.0, 5000.0])), [1.225, 0.7364], atol=1e-4)
    const = Atmosphere(AtmosphereConfig(), 2, np.random.default_rng(0), DT_S)
    assert_array_equal(const.density(np.array([0.0, 5000.0])), [1.2682, 1.2682])


# ----------------------------------------------------------------------------- bad input


def test_bad_input_is_named() -> None:
    with pytest.raises(ValueError, match="turbulence must be one of"):
        AtmosphereConfig(turbulence="stormy")  # type: ignore[arg-type]
    assert AtmosphereConfig(turbulence="light").turbulence is Turbulence.LIGHT  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="shear_exponent"):
        AtmosphereConfig(shear_exponent=-0.1)
    with pytest.raises(ValueError, match="wind_ned_mps"):
        AtmosphereConfig(wind_ned_mps=(1.0, float("nan"), 0.0))
    with pytest.raises(ValueError, match="dt_s"):
        Atmosphere(AtmosphereConfig(), 1, np.random.default_rng(0), 0.0)
    with pytest.raises(ValueError, match="sequence of 3 Generators"):
        Atmosphere(AtmosphereConfig(), 3, [np.random.default_rng(0)], DT_S)
    atm = Atmosphere(
        AtmosphereConfig(turbulence=Turbulence.LIGHT), 3, np.random.default_rng(0), DT_S
    )
    with pytest.raises(ValueError, match=r"airspeed_mps must have shape \(3,\)"):
        atm.step_gusts(np.zeros(3), np.zeros(2))
    with pytest.raises(ValueError, match=r"alt_m must have shape \(3,\)"):
        atm.steady_wind_ned(np.zeros((3, 1)))
