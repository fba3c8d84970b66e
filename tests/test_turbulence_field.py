"""Shared turbulence field: variance, spatial correlation, 1-D spectrum, seeds, advection, wiring.

Reference values, L = 533.4 m (MIL-F-8785C medium altitude), σ = 1 unless said:
longitudinal f(r) = exp(−r/L), lateral g(r) = (1 − r/(2L)) exp(−r/L):
f(42) = exp(−0.078740) = 0.924280, g(42) = 0.960630 · 0.924280 = 0.887891,
f(L) = e⁻¹ = 0.367879, g(L) = e⁻¹/2 = 0.183940.
One-sided 1-D spectra along a line, spatial frequency Ω (rad/m), ∫_0^∞ Φ dΩ = σ²:
Φ_long(Ω) = σ² (2L/π) / (1 + (LΩ)²), Φ_lat(Ω) = σ² (L/π) (1 + 3(LΩ)²) / (1 + (LΩ)²)²;
their integrals over LΩ in [x1, x2]: (2/π)[atan x] and (1/π)[2 atan x − x/(1 + x²)].

Tolerances come from the realisation spread of an M = 1024 field, measured over 200-300
seeds while writing these tests (quoted where used): one seed's exact realised correlation
scatters about the ensemble f, g; the sampled estimates scatter about the realised values.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal
from scipy.signal import welch

from sim_autopilot.atmosphere import Atmosphere, AtmosphereConfig, Turbulence
from sim_autopilot.cli import join_negative_lists, serve_parser, vehicle_config
from sim_autopilot.dynamics import AUX_VA, E0, E3, PD, PN
from sim_autopilot.swarm.scenario import ScenarioError, load_scenario
from sim_autopilot.swarm.sitl import SitlOptions, SitlRun
from sim_autopilot.turbulence_field import (
    TurbulenceField,
    dryden_energy_cumulative,
    dryden_energy_spectrum,
)
from sim_autopilot.vehicle import SimVehicle, VehicleConfig

L_M = 533.4
F42, G42 = 0.924280, 0.887891
FL, GL = 0.367879, 0.183940
SCENARIO = (
    Path(__file__).resolve().parents[1] / "mission_files" / "scenarios" / "v5_straight_east.toml"
)


def _field(seed: int = 1, turbulence: Turbulence = Turbulence.LIGHT) -> TurbulenceField:
    return TurbulenceField(turbulence, seed, 1000.0)


def test_hand_worked_reference_values() -> None:
    assert_allclose(
        [math.exp(-42 / L_M), (1 - 42 / (2 * L_M)) * math.exp(-42 / L_M)], [F42, G42], atol=1e-6
    )
    # ∫E dκ = 3/2 (closed form) and the closed form agrees with the spectrum it integrates.
    assert_allclose(dryden_energy_cumulative(1e12), 1.5, rtol=1e-9)
    k = np.linspace(0.0, 50.0, 200001)
    e = dryden_energy_spectrum(k)
    trapz = float(np.sum(0.5 * (e[1:] + e[:-1]) * np.diff(k)))
    assert_allclose(trapz, dryden_energy_cumulative(50.0), rtol=1e-8)
    f = _field()
    assert f.length_m == pytest.approx(L_M, abs=1e-9)
    # normalisation: each component's spatial variance is exactly 1, modes are solenoidal
    # before the per-component scaling (k · a is small: within the scaling's few %).
    r0 = f.realised_correlation(np.zeros((1, 3)))[0]
    assert_allclose(np.diag(r0), [1.0, 1.0, 1.0], rtol=1e-12)
    m = f.modes
    kk = m[:, 0:3] / np.linalg.norm(m[:, 0:3], axis=1)[:, None]
    aa = m[:, 4:7] / np.linalg.norm(m[:, 4:7], axis=1)[:, None]
    assert float(np.max(np.abs(np.sum(kk * aa, axis=1)))) < 0.1


def test_one_point_variance_on_long_lines() -> None:
    # 60 lines of 500 L (20 along each axis, offsets ≫ L apart), samples L/2 apart, light at
    # 1000 m: σ = 1.5 m/s on every component. Sampling error of a variance over length X of
    # an exp(−r/L) process: sqrt(2L/X); X = 60 × 500 L per component → 0.8 % in variance,
    # 0.4 % in σ (measured seed-to-seed: 0.6 % in σ). 2 % in σ is 3-5 standard errors; a
    # missing 1/2 in Σ A²/2 or 3σ² for σ² moves σ by 41 % or 73 %.
    rng = np.random.default_rng(0)
    s = np.arange(1000) * (L_M / 2)
    pts = []
    for axis in range(3):
        for _ in range(20):
            p = np.tile(rng.uniform(-5e3, 5e3, 3), (s.size, 1))
            p[:, axis] += s
            pts.append(p)
    pos = np.concatenate(pts)
    g = _field().gust_ned_many(pos, 1000.0, 0.0)
    assert_allclose(g.std(axis=0), [1.5, 1.5, 1.5], rtol=0.02)
    # low altitude: σ_h, σ_w from the tables at the local height (50 m: 1.06 and 0.70 m/s)
    # with the same unit pattern, so exactly the ratio of the intensities.
    g50 = _field().gust_ned_many(pos[:5000], 50.0, 0.0)
    g1000 = _field().gust_ned_many(pos[:5000], 1000.0, 0.0)
    assert_allclose(g50, g1000 * np.array([1.06, 1.06, 0.70]) / 1.5, rtol=1e-12, atol=1e-12)
    assert_array_equal(_field(turbulence=Turbulence.NONE).gust_ned_many(pos[:10], 1000.0, 0.0), 0.0)


def _pair_correlation(f: TurbulenceField, r: float, n: int = 20000) -> tuple[float, float]:
    """(longitudinal, lateral) correlation coefficients from n random point pairs r apart,
    averaged over the 3 longitudinal and 6 lateral (component, direction) combinations."""
    rng = np.random.default_rng(123)
    base = rng.uniform(-2e4, 2e4, (n, 3))
    u0 = f.unit_field(base)
    lon, lat = [], []
    for axis in range(3):
        shift = np.zeros(3)
        shift[axis] = r
        u1 = f.unit_field(base + shift)
        for c in range(3):
            rho = np.sum(u0[:, c] * u1[:, c]) / math.sqrt(
                np.sum(u0[:, c] ** 2) * np.sum(u1[:, c] ** 2)
            )
            (lon if c == axis else lat).append(rho)
    return float(np.mean(lon)), float(np.mean(lat))


def _realised(f: TurbulenceField, r: float) -> tuple[float, float]:
    t = f.realised_correlation(np.eye(3) * r)
    lon = np.mean([t[a, a, a] for a in range(3)])
    lat = np.mean([t[a, c, c] for a in range(3) for c in range(3) if c != a])
    return float(lon), float(lat)


@pytest.mark.parametrize(
    ("r", "f_ref", "g_ref", "tol_f", "tol_g"),
    # Realisation spread (one seed, the 3/6 combinations averaged, 200 seeds): at 42 m
    # 0.0025 (f) and 0.0015 (g); at L 0.025 and 0.014. Tolerances are 4 of those. A wrong
    # scale length (L/2 or 2L) moves f(L) to 0.14 or 0.61; lateral taken for longitudinal
    # moves g(L) by 0.18; a spectrum cut at kL = 300 moves f(42) to 0.929 (> 0.010 away).
    [(42.0, F42, G42, 0.010, 0.006), (L_M, FL, GL, 0.10, 0.056)],
)
def test_correlation_at_distance(
    r: float, f_ref: float, g_ref: float, tol_f: float, tol_g: float
) -> None:
    f = _field(seed=1)
    lon, lat = _pair_correlation(f, r)
    rl, rt = _realised(f, r)
    # sampled vs this realisation's exact function: standard error (1 − ρ²)/sqrt(20000)
    # per combination, ≤ 0.007 at r = L and ≤ 0.0011 at 42 m; averaged over 3 or 6.
    assert lon == pytest.approx(rl, abs=0.012 if r > 100 else 0.002)
    assert lat == pytest.approx(rt, abs=0.012 if r > 100 else 0.002)
    assert lon == pytest.approx(f_ref, abs=tol_f)
    assert lat == pytest.approx(g_ref, abs=tol_g)


def test_gust_difference_42m_apart_vs_independent_streams() -> None:
    # var(u(p) − u(p + r)) = 2σ²(1 − ρ): for 42 m along the flight direction (longitudinal)
    # 2 · 2.25 · (1 − 0.9243) = 0.341 m²/s², across it (lateral) 2 · 2.25 · 0.1121 = 0.504;
    # two independent Dryden streams give 2σ² = 4.5. Light, 1000 m, σ = 1.5 m/s.
    rng = np.random.default_rng(9)
    n = 20000
    base = rng.uniform(-2e4, 2e4, (n, 3))
    f = _field(seed=1)
    d = f.gust_ned_many(base, 1000.0, 0.0) - f.gust_ned_many(
        base + np.array([42.0, 0.0, 0.0]), 1000.0, 0.0
    )
    var = (d * d).mean(axis=0)
    # ±15 %: the realisation spread of 1 − f(42) (0.0025/0.076 = 3 %, one component ~7 %) and
    # sampling (χ² with 20000 dof, 1 %).
    assert var[0] == pytest.approx(2 * 2.25 * (1 - F42), rel=0.15)
    assert var[1:] == pytest.approx([2 * 2.25 * (1 - G42)] * 2, rel=0.15)
    atm = Atmosphere(
        AtmosphereConfig(turbulence=Turbulence.LIGHT), 2, np.random.default_rng(4), 0.01
    )
    sumsq = np.zeros(3)
    steps = 20000
    alt, va = np.full(2, 1000.0), np.full(2, 25.0)
    for _ in range(steps):
        g = atm.step_gusts(alt, va)
        sumsq += (g[0] - g[1]) ** 2
    # 200 s at 25 m/s is 9.4 L per stream: a variance to about sqrt(2/9.4) = 46 % each, the
    # three components together to about 27 %; the field's 0.34-0.50 is 9× below 4.5.
    assert sumsq.mean() / steps == pytest.approx(4.5, rel=0.6)
    assert var.max() < 0.2 * sumsq.mean() / steps


def _dl(x: np.ndarray) -> np.ndarray:
    return (2.0 / math.pi) * np.arctan(x)


def _dt(x: np.ndarray) -> np.ndarray:
    return (1.0 / math.pi) * (2.0 * np.arctan(x) - x / (1.0 + x * x))


EDGES = np.array([0.0, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0])


def test_ensemble_line_spectrum_is_dryden() -> None:
    # A mode puts a_c²/2 at spatial frequency |k · d| along a line of direction d, so the
    # band energies of a realisation are exact sums over modes. Averaged over 300 seeds and
    # the three axes they must give the Dryden 1-D band integrals. One seed's scatter is
    # 7 % (bands above LΩ = 0.3) to 23 % (lowest band): standard errors 0.4 % and 1.3 %;
    # tolerances 2 % and 5 %. A k^-5/3-free spectrum with the wrong exponent or a lateral
    # form used for the longitudinal changes the band shares by 25 % or more.
    lon = np.zeros(len(EDGES) - 1)
    lat = np.zeros(len(EDGES) - 1)
    seeds = 300
    for seed in range(seeds):
        m = TurbulenceField(Turbulence.LIGHT, seed, 1000.0).modes
        k, a = m[:, 0:3] * L_M, m[:, 4:7]
        for d in range(3):
            idx = np.digitize(np.abs(k[:, d]), EDGES) - 1
            lon += np.bincount(idx, weights=0.5 * a[:, d] ** 2, minlength=EDGES.size)[:-1]
            lat += np.bincount(idx, weights=0.5 * a[:, (d + 1) % 3] ** 2, minlength=EDGES.size)[:-1]
    lon /= 3 * seeds
    lat /= 3 * seeds
    tol = np.array([0.05, 0.05, 0.02, 0.02, 0.02, 0.02])
    assert np.all(np.abs(lon / np.diff(_dl(EDGES)) - 1) < tol), lon / np.diff(_dl(EDGES))
    assert np.all(np.abs(lat / np.diff(_dt(EDGES)) - 1) < tol), lat / np.diff(_dt(EDGES))


def test_welch_spectrum_along_a_line() -> None:
    # Samples L/8 apart along each axis, 2^15 per line (4096 L), Welch with Hann segments of
    # 1024 samples (128 L, bins ΔLΩ = 0.049), one-sided: S(ν) in (m/s)²/(cycles/m), so
    # Φ(Ω) = S(Ω/2π)/(2π). The longitudinal component of each axis, averaged over the three.
    # (a) Band power (Σ S Δν) against this realisation's exact mode band energies, each
    # mode's |k · d| folded about the Nyquist frequency LΩ = 8π as sampling does (unfolded,
    # aliasing adds 4 % to the top band). Measured over 8 seeds: within 4.5 % in the lowest
    # band (15 bins: leakage of a few strong lines across its edges), 3 % above; so 6 %, 4 %.
    # (b) Band means against σ²(2L/π)/(1 + (LΩ)²): the realisation spread of one seed is 7 %
    # per band (three axes averaged), so 30 %; the flat low-frequency plateau (2L/π) and the
    # (LΩ)^-2 fall above LΩ = 1 are both checked: a scale length off by 2 misses by 100 %.
    f = _field(seed=2)
    dx = L_M / 8
    n = 2**15
    bands = [(0.3, 1.0), (1.0, 3.0), (3.0, 10.0)]
    mean_ratio = np.zeros(len(bands))
    power = np.zeros(len(bands))
    exact = np.zeros(len(bands))
    m = f.modes
    for axis in range(3):
        p = np.zeros((n, 3))
        p[:, axis] = np.arange(n) * dx
        nu, s = welch(f.unit_field(p)[:, axis], fs=1.0 / dx, nperseg=1024)
        x = 2 * math.pi * nu * L_M
        phi = s / (2 * math.pi)
        dryden = (2 * L_M / math.pi) / (1 + x * x)
        nyq = math.pi * L_M / dx
        proj = np.abs((np.abs(m[:, axis] * L_M) + nyq) % (2 * nyq) - nyq)
        for b, (lo, hi) in enumerate(bands):
            sel = (x >= lo) & (x < hi)
            mean_ratio[b] += phi[sel].mean() / dryden[sel].mean() / 3
            power[b] += np.sum(s[sel]) * (nu[1] - nu[0])
            ins = (proj >= x[sel][0] - 0.5 * (x[1] - x[0])) & (
                proj < x[sel][-1] + 0.5 * (x[1] - x[0])
            )
            exact[b] += np.sum(0.5 * m[ins, 4 + axis] ** 2)
    assert np.all(np.abs(power / exact - 1) < [0.06, 0.04, 0.04]), power / exact
    assert_allclose(mean_ratio, 1.0, atol=0.3)


def test_same_seed_same_field_other_seed_other_field_and_advection() -> None:
    wind = (6.0, -8.0, 0.5)
    a = TurbulenceField("moderate", 17, 1000.0, wind)
    b = TurbulenceField(Turbulence.MODERATE, 17, 1000.0, np.array(wind))  # another "process"
    c = TurbulenceField(Turbulence.MODERATE, 18, 1000.0, wind)
    rng = np.random.default_rng(5)
    pos = rng.uniform(-3000, 3000, (500, 3))
    t = rng.uniform(0, 600, 500)
    ga = a.gust_ned_many(pos, 1000.0, t)
    assert_array_equal(ga, b.gust_ned_many(pos, 1000.0, t))
    gc = c.gust_ned_many(pos, 1000.0, t)
    assert np.corrcoef(ga[:, 0], gc[:, 0])[0, 1] < 0.2
    assert float(np.abs(ga - gc).mean()) > 1.0  # σ = 3 m/s: independent fields differ by ~3.4
    # frozen air carried by the wind: gust at (p + W t, t) equals the gust at (p, 0)
    moved = a.gust_ned_many(pos + np.outer(t, wind), 1000.0, t)
    assert_allclose(moved, a.gust_ned_many(pos, 1000.0, 0.0), atol=1e-9)
    # one point equals the vectorised form
    assert_array_equal(a.gust_ned(pos[3], 1000.0, t[3]), ga[3])


def test_bad_input_is_named() -> None:
    with pytest.raises(ValueError, match="turbulence must be one of"):
        TurbulenceField("gale", 1, 1000.0)
    with pytest.raises(ValueError, match="seed must be an integer >= 0"):
        TurbulenceField("light", -1, 1000.0)
    with pytest.raises(ValueError, match="ref_alt_m"):
        TurbulenceField("light", 1, math.nan)
    with pytest.raises(ValueError, match="wind_ned_mps must be 3 finite"):
        TurbulenceField("light", 1, 1000.0, (1.0, 2.0))
    with pytest.raises(ValueError, match="n_modes must be >= 32"):
        TurbulenceField("light", 1, 1000.0, n_modes=8)
    f = _field()
    with pytest.raises(ValueError, match=r"pos_ned_m must have shape \(3,\)"):
        f.gust_ned(np.zeros(2), 1000.0, 0.0)
    with pytest.raises(ValueError, match=r"alt_agl_m must be a number or have shape \(4,\)"):
        f.gust_ned_many(np.zeros((4, 3)), np.zeros(3), 0.0)
    with pytest.raises(ValueError, match=r"pos_ned_m must have shape \(N, 3\)"):
        f.gust_ned_many(np.zeros((4, 2)), 1000.0, 0.0)
    with pytest.raises(ValueError, match=r"VehicleConfig\.gusts must be one of field, streams"):
        VehicleConfig(gusts="filters")
    with pytest.raises(ValueError, match="field_ref_alt_m"):
        VehicleConfig(field_ref_alt_m=-5.0)


# ----------------------------------------------------------------------------- wiring


def _fly_pair(gusts: str, seeds: tuple[int, int], duration_s: float) -> np.ndarray:
    """Body-axis gusts (steps, 2, 3) of two aircraft flying north side by side 42 m apart."""
    vs = [
        SimVehicle(
            VehicleConfig(
                start_ned_m=(0.0, east, -1000.0),
                heading_deg=0.0,
                airspeed_mps=25.0,
                turbulence="light",
                seed=seed,
                gusts=gusts,
            )
        )
        for east, seed in zip((0.0, 42.0), seeds, strict=True)
    ]
    n = round(duration_s / 0.01)
    out = np.empty((n, 2, 3))
    for k in range(n):
        for i, v in enumerate(vs):
            v.step()
            out[k, i] = v.gust_body_mps
    return out


def test_vehicles_in_one_field_meet_correlated_gusts() -> None:
    # var(g_a − g_b) / (var g_a + var g_b) = 1 − ρ: about 0.1 for neighbours 42 m apart in one
    # field (g(42) = 0.89 across, f(42) = 0.92 along; the pair drifts some ten metres apart
    # along track in 200 s), 1 for independent streams. 200 s at 25 m/s is 9.4 L of air:
    # the streams' ratio is uncertain by about ±0.3 per component, ±0.2 over the three.
    field = _fly_pair("field", (7, 7), 200.0)
    streams = _fly_pair("streams", (7, 8), 200.0)

    def ratio(g: np.ndarray) -> float:
        d = g[:, 0] - g[:, 1]
        return float(d.var(axis=0).sum() / (g[:, 0].var(axis=0) + g[:, 1].var(axis=0)).sum())

    assert ratio(field) < 0.3
    assert ratio(streams) > 0.6
    # the field's gust is the NED field rotated into body axes: σ about 1.5 m/s either way
    assert 1.0 < float(field.std(axis=(0, 1)).mean()) < 2.0


def test_streams_are_unchanged_and_field_uses_the_field() -> None:
    # gusts="streams": exactly the Atmosphere stream of default_rng(seed) fed with the
    # aircraft's height and airspeed before each step, as before the field existed.
    v = SimVehicle(VehicleConfig(turbulence="light", seed=3, gusts="streams"))
    assert v.turbulence_field is None
    atm = Atmosphere(
        AtmosphereConfig(turbulence=Turbulence.LIGHT), 1, np.random.default_rng(3), 0.01
    )
    for _ in range(50):
        alt, va = np.array([-v._x[0, PD]]), np.array([v._aux[0, AUX_VA]])
        v.step()
        assert_array_equal(v.gust_body_mps, atm.step_gusts(alt, va)[0])
    # gusts="field": the field at the aircraft's NED position and time, rotated body = Rᵀ ned
    f = SimVehicle(VehicleConfig(turbulence="light", seed=3, gusts="field"))
    assert f.turbulence_field is not None
    assert f.turbulence_field.length_m == pytest.approx(L_M)
    f.step(20)
    q = f._x[0, E0 : E3 + 1].copy()
    pos = f._x[0, PN : PD + 1].copy()
    t = f.time_s
    f.step()
    ned = f.turbulence_field.gust_ned(pos, -pos[2], t)
    e0, e1, e2, e3 = q
    rot = np.array(
        [
            [e0**2 + e1**2 - e2**2 - e3**2, 2 * (e1 * e2 - e0 * e3), 2 * (e1 * e3 + e0 * e2)],
            [2 * (e1 * e2 + e0 * e3), e0**2 - e1**2 + e2**2 - e3**2, 2 * (e2 * e3 - e0 * e1)],
            [2 * (e1 * e3 - e0 * e2), 2 * (e2 * e3 + e0 * e1), e0**2 - e1**2 - e2**2 + e3**2],
        ]
    )
    assert_allclose(f.gust_body_mps, rot.T @ ned, atol=1e-12)
    assert float(np.linalg.norm(ned)) > 0.0


def _scenario_copy(tmp_path: Path, env_line: str) -> Path:
    """The stock scenario in tmp_path (mission and formation made absolute), plus env_line."""
    text = SCENARIO.read_text()
    for key in ("mission", "formation"):
        rel = text.split(f'{key} = "', 1)[1].split('"', 1)[0]
        text = text.replace(f'{key} = "{rel}"', f'{key} = "{(SCENARIO.parent / rel).resolve()}"')
    text = text.replace("[environment]\n", "[environment]\n" + env_line + "\n", 1)
    p = tmp_path / "scenario.toml"
    p.write_text(text)
    return p


def test_scenario_gusts_key(tmp_path: Path) -> None:
    assert load_scenario(SCENARIO).gusts == "field"
    assert load_scenario(_scenario_copy(tmp_path, 'gusts = "streams"')).gusts == "streams"
    bad = _scenario_copy(tmp_path, 'gusts = "eddies"')
    with pytest.raises(ScenarioError) as e:
        load_scenario(bad)
    assert str(e.value) == f"{bad}: environment.gusts must be field/streams, got 'eddies'"


def test_sitl_argv_seeds() -> None:
    sc = load_scenario(SCENARIO)
    run = SitlRun(sc, SitlOptions())
    leader_alt = sc.uavs[0].start_enu_m[2]

    def opt(argv: list[str], name: str) -> str:
        return argv[argv.index(name) + 1]

    argvs = [run._sim_argv(uid, Path("p.toml")) for uid in sc.ids]
    assert {opt(a, "--seed") for a in argvs} == {str(sc.seed)}
    assert {opt(a, "--gusts") for a in argvs} == {"field"}
    assert {float(opt(a, "--turbulence-ref-alt-m")) for a in argvs} == {leader_alt}

    run_s = SitlRun(dataclasses.replace(sc, gusts="streams"), SitlOptions())
    argvs = [run_s._sim_argv(uid, Path("p.toml")) for uid in sc.ids]
    assert [opt(a, "--seed") for a in argvs] == [str(sc.seed * 1000 + uid) for uid in sc.ids]
    assert all("--turbulence-ref-alt-m" not in a for a in argvs)
    # and the server parses what SITL passes
    args = serve_parser().parse_args(
        join_negative_lists(run._sim_argv(sc.ids[1], Path("p.toml"))[3:])
    )
    cfg = vehicle_config(args)
    assert (cfg.gusts, cfg.seed, cfg.field_ref_alt_m) == ("field", sc.seed, leader_alt)
    assert cfg.field_modes == 1024
    # a scenario's field_modes reaches every simulator, which builds its field with them
    few = SitlRun(dataclasses.replace(sc, field_modes=256), SitlOptions())
    argvs = [few._sim_argv(uid, Path("p.toml")) for uid in sc.ids]
    assert {opt(a, "--field-modes") for a in argvs} == {"256"}
    cfg = vehicle_config(serve_parser().parse_args(join_negative_lists(argvs[1][3:])))
    assert cfg.field_modes == 256
    v = SimVehicle(dataclasses.replace(cfg, turbulence="light"))
    assert v.turbulence_field is not None and v.turbulence_field.n_modes == 256


def test_field_modes_are_checked_where_they_are_given(tmp_path: Path) -> None:
    from sim_autopilot import cli
    from sim_autopilot import turbulence_field as tf

    # the command line restates the field's numbers (it loads without the simulator)
    assert (cli.DEFAULT_N_MODES, cli.MIN_N_MODES) == (tf.DEFAULT_N_MODES, tf.MIN_N_MODES)
    assert load_scenario(SCENARIO).field_modes == 1024
    assert load_scenario(_scenario_copy(tmp_path, "field_modes = 64")).field_modes == 64
    bad = _scenario_copy(tmp_path, "field_modes = 16")
    with pytest.raises(ScenarioError) as e:
        load_scenario(bad)
    assert str(e.value) == f"{bad}: environment.field_modes must be an integer >= 32, got 16"
    with pytest.raises(SystemExit):
        serve_parser().parse_args(["--field-modes", "31"])
    with pytest.raises(ValueError, match="field_modes must be an integer >= 32"):
        VehicleConfig(field_modes=8)
