"""The air the simulated aircraft fly in: steady wind with shear, Dryden turbulence, density.

Everything is vectorised over a leading vehicle dimension N, so one `Atmosphere` serves one
aircraft in SITL or a thousand in a Monte Carlo batch. The class holds state (filter states
and random streams) but does no I/O and reads no clock: times come in as ``dt_s`` and the
randomness from the `numpy.random.Generator` passed in.

Conventions
-----------
- ``alt_m`` for wind, shear and turbulence is height above ground level, m (positive up; for
  a NED frame with its origin on the ground it is ``-pos_ned_m[:, 2]``). ``density`` takes
  geometric altitude above mean sea level, m.
- Steady wind is a NED vector, m/s, the velocity *of the air* (a wind from the west is
  ``(0, +V, 0)``). Gusts are returned along the body axes u, v, w (x forward, y right,
  z down), m/s, as in Beard & McLain, *Small Unmanned Aircraft*, 2nd ed., section 4.4.

Shear
-----
Power law on the horizontal wind, V(h) = V_ref (h / h_ref)^p with h clamped to at least
``SHEAR_MIN_ALT_M`` (1 m) so the profile stays finite at and below the ground; the down
component of ``wind_ned_mps`` is kept uniform (a vertical wind is not a boundary-layer
profile). p = 1/7 is the usual neutral-stability exponent.

Dryden turbulence
-----------------
Filters after Beard & McLain section 4.4 (see docs/aerosonde.md), with a = Va / L:
H_u(s) = σ_u √(2a/π) / (s + a),  H_v(s) = σ_v √(3a/π) (s + a/√3) / (s + a)²,  H_w likewise.
Each filter is integrated in dimensionless "distance" s = a·t (Taylor's frozen turbulence:
the aircraft flies Va·dt metres through a field of scale L per step), normalised to unit
variance and multiplied by σ at the output. In these coordinates the process does not
depend on Va or L, so a change of airspeed or altitude never disturbs the variance, and the
discretisation is *exact* (matrix exponential and the integrated noise covariance, closed
form; a power series for small steps where the closed form cancels): there is no stability
limit in dt_s. u is the exact first-order Gauss-Markov update; v and w use the two-state
realisation (s + 1/√3)/(s + 1)² = 1/(s + 1) + (1/√3 − 1)/(s + 1)². Filters start from their
stationary distribution, so statistics hold from the first step. Va is clamped to at least
``VA_MIN_MPS`` (5 m/s): the frozen-field model has no meaning near zero airspeed.

Scale lengths L and intensities σ vary with height h above ground, after MIL-F-8785C
(section 3.7, Figs. 10 and 11; as also implemented in JSBSim's FGWinds "Milspec" model):

- Low altitude, h ≤ 304.8 m (1000 ft): L_w = h, L_u = L_v ∝ h / (0.177 + 0.000823 h_ft)^1.2,
  σ_w constant (the spec's 0.1·W20), σ_u = σ_v ∝ σ_w / (0.177 + 0.000823 h_ft)^0.4. The
  proportionality constants are set so that at 50 m the model gives exactly the Beard &
  McLain table in docs/aerosonde.md (L_u 200 m, σ_u 1.06/2.12 m/s, σ_w 0.70/1.40 m/s
  for light/moderate); the raw spec forms would give 202 m and a σ_u/σ_w ratio 5 % higher.
- Medium altitude, h ≥ 600 m: L_u = L_v = L_w = 533.4 m (1750 ft, spec section 3.7.2.1);
  σ = 1.5 / 3.0 m/s for light / moderate (Beard & McLain table at 600 m). The spec starts
  this regime at 2000 ft (609.6 m); it is taken from 600 m so the table point holds.
  Intensities are held constant above 600 m (the spec's chart falls off slowly above a few
  km, far above this project's flights).
- Between 304.8 m and 600 m every L and σ is interpolated linearly in h, as the spec does.
- Below 3.048 m (10 ft) the parameters are those at 10 ft (the spec's forms end there).
- SEVERE: at low altitude the spec's W20 = 45 kt against 15 kt for light, so 3× the light
  values (σ_w 2.1, σ_u 3.18 m/s at 50 m); at medium altitude the spec's 10⁻⁵ probability of
  exceedance curve (MIL-F-8785C Fig. 7) at 2000 ft, 18.275 ft/s = 5.570 m/s.

Random streams
--------------
Given one Generator, the constructor splits it with ``Generator.spawn(n)``: aircraft i draws
only from child i. (A sequence of n Generators may be passed instead; aircraft i then uses
element i as is.) Each child fills blocks of ``NOISE_BLOCK_STEPS`` × 5 standard normals; the
first row of the first block sets the stationary initial state, every later row drives one
step (u: 1 normal, v: 2, w: 2). The block size is fixed, so aircraft i sees the same numbers
whether it is stepped alone or with others, and a seeded run repeats exactly. Drawing in
blocks keeps the per-step cost of 1000 independent streams far below one Python call each.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum

import numba
import numpy as np
import numpy.typing as npt

from .jit_cache import keep_fresh

FloatArray = npt.NDArray[np.float64]

RHO_BEARD_KG_M3 = 1.2682
"""Constant air density of the Beard & McLain Aerosonde code, kg/m^3 (docs/aerosonde.md)."""

# International Standard Atmosphere, troposphere and lower stratosphere (ISO 2533:1975,
# identical to the U.S. Standard Atmosphere 1976 below 20 km).
ISA_T0_K = 288.15
ISA_P0_PA = 101325.0
ISA_LAPSE_K_PER_M = 0.0065
ISA_R_J_PER_KG_K = 287.05287
ISA_G0_MPS2 = 9.80665
ISA_TROPOPAUSE_M = 11000.0
ISA_EARTH_RADIUS_M = 6356766.0  # for geometric -> geopotential altitude, U.S. Std. Atm. 1976

SHEAR_MIN_ALT_M = 1.0
"""Heights below this are treated as this in the shear power law, m."""
VA_MIN_MPS = 5.0
"""Airspeeds below this are treated as this in the Dryden filters, m/s."""
NOISE_BLOCK_STEPS = 128
"""Steps of white noise drawn per stream at a time (fixed: it defines the stream layout)."""

_FT_M = 0.3048
_LOW_TOP_M = 1000.0 * _FT_M  # top of the MIL-F-8785C low-altitude forms, 304.8 m
_MED_BOTTOM_M = 600.0  # start of the constant medium-altitude values (table point)
_TURB_MIN_ALT_M = 10.0 * _FT_M  # spec forms end at 10 ft
_L_MED_M = 1750.0 * _FT_M  # 533.4 m
_REF_ALT_M = 50.0  # low-altitude anchor of the Beard & McLain table
_L_U_REF_M = 200.0


def _mil_low_shape_l(h_m: float) -> float:
    """MIL-F-8785C low-altitude L_u, m, at h_m: h / (0.177 + 0.000823 h_ft)^1.2."""
    return h_m / (0.177 + 0.000823 * h_m / _FT_M) ** 1.2


def _mil_low_shape_sigma(h_m: float) -> float:
    """MIL-F-8785C low-altitude ratio σ_u / σ_w = 1 / (0.177 + 0.000823 h_ft)^0.4."""
    return 1.0 / (0.177 + 0.000823 * h_m / _FT_M) ** 0.4


_K_L = _L_U_REF_M / _mil_low_shape_l(_REF_ALT_M)
_SHAPE_SIGMA_REF = _mil_low_shape_sigma(_REF_ALT_M)

# Index by turbulence level 0 none, 1 light, 2 moderate, 3 severe. Values in m/s.
_SIGMA_W_LOW_MPS = np.array([0.0, 0.7, 1.4, 2.1])
_SIGMA_U_REF_MPS = np.array([0.0, 1.06, 2.12, 3.18])  # σ_u at 50 m
_SIGMA_MED_MPS = np.array([0.0, 1.5, 3.0, 18.275 * _FT_M])


class Turbulence(Enum):
    """Dryden turbulence intensity (MIL-F-8785C light / moderate / severe)."""

    NONE = "none"
    LIGHT = "light"
    MODERATE = "moderate"
    SEVERE = "severe"


_LEVEL_INDEX = {
    Turbulence.NONE: 0,
    Turbulence.LIGHT: 1,
    Turbulence.MODERATE: 2,
    Turbulence.SEVERE: 3,
}


@dataclass(frozen=True)
class AtmosphereConfig:
    """What the air does: steady wind, its shear, turbulence level, density model.

    ``wind_ned_mps`` is the air velocity in NED at height ``shear_ref_alt_m`` above ground
    (everywhere, when ``shear_exponent`` is 0). ``isa_density`` False keeps the Beard &
    McLain constant 1.2682 kg/m^3; True uses the ISA troposphere/stratosphere.
    """

    wind_ned_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    shear_exponent: float = 0.0
    shear_ref_alt_m: float = 1000.0
    turbulence: Turbulence = Turbulence.NONE
    isa_density: bool = False

    def __post_init__(self) -> None:
        wind = tuple(self.wind_ned_mps)
        if len(wind) != 3 or not all(math.isfinite(float(c)) for c in wind):
            raise ValueError(
                f"AtmosphereConfig.wind_ned_mps must be 3 finite numbers (north, east, down "
                f"m/s), got {self.wind_ned_mps!r}"
            )
        object.__setattr__(self, "wind_ned_mps", tuple(float(c) for c in wind))
        if not (math.isfinite(self.shear_exponent) and 0.0 <= self.shear_exponent <= 1.0):
            raise ValueError(
                f"AtmosphereConfig.shear_exponent must be in [0, 1] (1/7 is typical), "
                f"got {self.shear_exponent!r}"
            )
        if not (math.isfinite(self.shear_ref_alt_m) and self.shear_ref_alt_m >= SHEAR_MIN_ALT_M):
            raise ValueError(
                f"AtmosphereConfig.shear_ref_alt_m must be a height >= {SHEAR_MIN_ALT_M} m "
                f"above ground, got {self.shear_ref_alt_m!r}"
            )
        if not isinstance(self.turbulence, Turbulence):
            try:
                object.__setattr__(self, "turbulence", Turbulence(self.turbulence))
            except ValueError:
                names = ", ".join(t.value for t in Turbulence)
                raise ValueError(
                    f"AtmosphereConfig.turbulence must be one of {names}, got {self.turbulence!r}"
                ) from None


@dataclass(frozen=True)
class DrydenParameters:
    """Dryden scale lengths (m) and standard deviations (m/s) per aircraft, arrays of shape (N,)."""

    l_u_m: FloatArray
    l_v_m: FloatArray
    l_w_m: FloatArray
    sigma_u_mps: FloatArray
    sigma_v_mps: FloatArray
    sigma_w_mps: FloatArray


# ----------------------------------------------------------------------------- kernels


@numba.njit(cache=True)
def _scales(h_m: float, level: int) -> tuple[float, float, float, float]:
    """L_uv, L_w (m), σ_uv, σ_w (m/s) at height h_m above ground for turbulence level."""
    h = max(h_m, _TURB_MIN_ALT_M)
    sig_w_low = _SIGMA_W_LOW_MPS[level]
    sig_med = _SIGMA_MED_MPS[level]
    if h >= _MED_BOTTOM_M:
        return _L_MED_M, _L_MED_M, sig_med, sig_med
    hl = min(h, _LOW_TOP_M)
    base = 0.177 + 0.000823 * hl / _FT_M
    l_uv = _K_L * hl / base**1.2
    l_w = hl
    sig_uv = _SIGMA_U_REF_MPS[level] / base**0.4 / _SHAPE_SIGMA_REF
    sig_w = sig_w_low
    if h > _LOW_TOP_M:
        f = (h - _LOW_TOP_M) / (_MED_BOTTOM_M - _LOW_TOP_M)
        l_uv += f * (_L_MED_M - l_uv)
        l_w += f * (_L_MED_M - l_w)
        sig_uv += f * (sig_med - sig_uv)
        sig_w += f * (sig_med - sig_w)
    return l_uv, l_w, sig_uv, sig_w


@numba.njit(cache=True)
def _scales_batch(alt_m: FloatArray, level: int, out: FloatArray) -> None:
    for i in range(alt_m.shape[0]):
        l_uv, l_w, s_uv, s_w = _scales(alt_m[i], level)
        out[0, i] = l_uv
        out[1, i] = l_uv
        out[2, i] = l_w
        out[3, i] = s_uv
        out[4, i] = s_uv
        out[5, i] = s_w


@numba.njit(cache=True)
def _second_order_noise(d: float) -> tuple[float, float, float]:
    """Cholesky factor (l11, l21, l22) of the noise covariance of (1/(s+1), 1/(s+1)²) over d.

    Q_mn = ∫_0^d s^(m+n) e^(-2s) ds for the state pair driven by unit white noise.
    """
    if d < 0.1:
        # Power series: Q_k = Σ_j (-2)^j / j! · d^(j+k+1) / (j+k+1), summed until the terms
        # fall below double precision (at most 12 for d < 0.1); it avoids the cancellation
        # of the closed form at small d.
        q0 = 0.0
        q1 = 0.0
        q2 = 0.0
        c = 1.0
        dp = d
        for j in range(12):
            q0 += c * dp / (j + 1)
            q1 += c * dp * d / (j + 2)
            q2 += c * dp * d * d / (j + 3)
            c *= -2.0 / (j + 1)
            dp *= d
            if abs(c) * dp < 1e-17 * d:
                break
    else:
        e = math.exp(-2.0 * d)
        q0 = 0.5 * (1.0 - e)
        q1 = 0.25 * (1.0 - e * (1.0 + 2.0 * d))
        q2 = 0.25 * (1.0 - e * (1.0 + 2.0 * d + 2.0 * d * d))
    l11 = math.sqrt(q0)
    l21 = q1 / l11
    l22 = math.sqrt(max(q2 - l21 * l21, 0.0))
    return l11, l21, l22


_SQRT3 = math.sqrt(3.0)
_R_VW = 1.0 / math.sqrt(3.0) - 1.0
# Cholesky factor of the stationary covariance [[1/2, 1/4], [1/4, 1/4]] of the v/w states.
_P_L11 = math.sqrt(0.5)
_P_L21 = 0.25 / math.sqrt(0.5)
_P_L22 = math.sqrt(0.25 - _P_L21 * _P_L21)


@numba.njit(cache=True)
def _init_states(noise_row: FloatArray, state: FloatArray) -> None:
    """Stationary initial state from 5 standard normals per aircraft (rows of noise_row)."""
    for i in range(state.shape[0]):
        n = noise_row[i]
        state[i, 0] = n[0]
        state[i, 1] = _P_L11 * n[1]
        state[i, 2] = _P_L21 * n[1] + _P_L22 * n[2]
        state[i, 3] = _P_L11 * n[3]
        state[i, 4] = _P_L21 * n[3] + _P_L22 * n[4]


@numba.njit(cache=True)
def _second_order_step(x1: float, x2: float, d: float, n1: float, n2: float) -> tuple[float, float]:
    l11, l21, l22 = _second_order_noise(d)
    phi = math.exp(-d)
    y1 = phi * x1 + l11 * n1
    y2 = phi * (d * x1 + x2) + l21 * n1 + l22 * n2
    return y1, y2


@numba.njit(cache=True)
def _dryden_step(
    alt_m: FloatArray,
    airspeed_mps: FloatArray,
    level: int,
    dt_s: float,
    state: FloatArray,
    noise: FloatArray,
    cursor: int,
    out: FloatArray,
) -> None:
    """Advance all filters one step and write body-axis gusts (N, 3), m/s, into out."""
    for i in range(state.shape[0]):
        l_uv, l_w, s_uv, s_w = _scales(alt_m[i], level)
        va = max(airspeed_mps[i], VA_MIN_MPS)
        n = noise[i, cursor]
        # u: exact unit-variance first-order Gauss-Markov step over d = Va dt / L.
        d_uv = va * dt_s / l_uv
        phi = math.exp(-d_uv)
        xu = phi * state[i, 0] + math.sqrt(1.0 - phi * phi) * n[0]
        state[i, 0] = xu
        v1, v2 = _second_order_step(state[i, 1], state[i, 2], d_uv, n[1], n[2])
        state[i, 1] = v1
        state[i, 2] = v2
        w1, w2 = _second_order_step(state[i, 3], state[i, 4], va * dt_s / l_w, n[3], n[4])
        state[i, 3] = w1
        state[i, 4] = w2
        out[i, 0] = s_uv * xu
        out[i, 1] = s_uv * _SQRT3 * (v1 + _R_VW * v2)
        out[i, 2] = s_w * _SQRT3 * (w1 + _R_VW * w2)


_ISA_RHO0_KG_M3 = ISA_P0_PA / (ISA_R_J_PER_KG_K * ISA_T0_K)
_ISA_EXPONENT = ISA_G0_MPS2 / (ISA_LAPSE_K_PER_M * ISA_R_J_PER_KG_K) - 1.0
_ISA_T11_K = ISA_T0_K - ISA_LAPSE_K_PER_M * ISA_TROPOPAUSE_M


@numba.njit(cache=True)
def _isa_kernel(alt_m: FloatArray, out: FloatArray) -> None:
    """ISA density, kg/m^3, at geometric altitudes alt_m, m (flat arrays)."""
    for i in range(alt_m.shape[0]):
        h = ISA_EARTH_RADIUS_M * alt_m[i] / (ISA_EARTH_RADIUS_M + alt_m[i])
        ht = min(h, ISA_TROPOPAUSE_M)
        rho = _ISA_RHO0_KG_M3 * ((ISA_T0_K - ISA_LAPSE_K_PER_M * ht) / ISA_T0_K) ** _ISA_EXPONENT
        if h > ISA_TROPOPAUSE_M:
            rho *= math.exp(-ISA_G0_MPS2 * (h - ISA_TROPOPAUSE_M) / (ISA_R_J_PER_KG_K * _ISA_T11_K))
        out[i] = rho


@numba.njit(cache=True)
def _shear_kernel(
    alt_m: FloatArray, wind_ned_mps: FloatArray, exponent: float, ref_alt_m: float, out: FloatArray
) -> None:
    """Power-law sheared wind (N, 3), NED m/s, at heights alt_m above ground, m."""
    for i in range(alt_m.shape[0]):
        f = (max(alt_m[i], SHEAR_MIN_ALT_M) / ref_alt_m) ** exponent
        out[i, 0] = wind_ned_mps[0] * f
        out[i, 1] = wind_ned_mps[1] * f
        out[i, 2] = wind_ned_mps[2]


# ----------------------------------------------------------------------------- public API


def _as_vector(x: npt.ArrayLike, n: int, what: str) -> FloatArray:
    arr = np.ascontiguousarray(x, dtype=np.float64)
    if arr.shape != (n,):
        raise ValueError(f"{what} must have shape ({n},) (one value per aircraft), got {arr.shape}")
    return arr


def _read_only(arr: FloatArray) -> FloatArray:
    arr.flags.writeable = False
    return arr


def dryden_parameters(alt_m: npt.ArrayLike, turbulence: Turbulence) -> DrydenParameters:
    """Dryden scale lengths and intensities at heights ``alt_m`` above ground, m (shape (N,))."""
    h = np.ascontiguousarray(alt_m, dtype=np.float64)
    if h.ndim != 1:
        raise ValueError(f"alt_m must be one-dimensional (N,), got shape {h.shape}")
    out = np.empty((6, h.shape[0]))
    _scales_batch(h, _LEVEL_INDEX[Turbulence(turbulence)], out)
    return DrydenParameters(out[0], out[1], out[2], out[3], out[4], out[5])


def isa_density(alt_m: npt.ArrayLike) -> FloatArray:
    """ISA air density, kg/m^3, at geometric altitudes above mean sea level ``alt_m``, m.

    Troposphere: ρ = ρ0 (T/T0)^(g0/(L R) − 1) with T = T0 − L H, H the geopotential
    altitude r0 h / (r0 + h); isothermal above 11 km (valid to 20 km). Any array shape.
    """
    h = np.ascontiguousarray(alt_m, dtype=np.float64)
    out = np.empty(h.shape)
    _isa_kernel(h.reshape(-1), out.reshape(-1))
    return out


class Atmosphere:
    """Wind, shear, Dryden gusts and density for N aircraft stepped together at ``dt_s``.

    ``rng`` is split into one independent stream per aircraft (see the module docstring), or
    is a sequence of N Generators used as given. Arrays returned for a calm or uniform
    atmosphere are cached and read-only; copy them before writing.
    """

    def __init__(
        self,
        config: AtmosphereConfig,
        n: int,
        rng: np.random.Generator | Sequence[np.random.Generator],
        dt_s: float,
    ) -> None:
        if not isinstance(config, AtmosphereConfig):
            raise TypeError(f"config must be an AtmosphereConfig, got {type(config).__name__}")
        if isinstance(n, bool) or int(n) != n or n < 1:
            raise ValueError(f"n (number of aircraft) must be an integer >= 1, got {n!r}")
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"dt_s (time step, s) must be finite and > 0, got {dt_s!r}")
        self.config = config
        self.n = int(n)
        self.dt_s = float(dt_s)
        if isinstance(rng, np.random.Generator):
            streams = list(rng.spawn(self.n))
        else:
            streams = list(rng)
            if len(streams) != self.n or not all(
                isinstance(g, np.random.Generator) for g in streams
            ):
                raise ValueError(
                    f"rng must be a numpy Generator or a sequence of {self.n} Generators "
                    f"(one per aircraft), got {len(streams)} items"
                )
        self._streams = streams
        self._stream_states = [g.bit_generator.state for g in streams]
        self._level = _LEVEL_INDEX[config.turbulence]
        self._shape_n = (self.n,)

        wind = np.array(config.wind_ned_mps, dtype=np.float64)
        self._wind_ned_mps = wind
        self._uniform_wind = _read_only(np.tile(wind, (self.n, 1)))
        self._zeros = _read_only(np.zeros((self.n, 3)))
        self._rho_const = _read_only(np.full(self.n, RHO_BEARD_KG_M3))

        self._state = np.zeros((self.n, 5))
        self._noise = np.empty((self.n, NOISE_BLOCK_STEPS, 5))
        self._cursor = NOISE_BLOCK_STEPS
        if self._level:
            self._init_turbulence()

    def _refill(self) -> None:
        for i, g in enumerate(self._streams):
            g.standard_normal(out=self._noise[i])
        self._cursor = 0

    def _init_turbulence(self) -> None:
        self._refill()
        _init_states(self._noise[:, 0, :], self._state)
        self._cursor = 1

    def reset(self) -> None:
        """Return to the state just after construction: same streams, same gusts again."""
        for g, st in zip(self._streams, self._stream_states, strict=True):
            g.bit_generator.state = st
        self._state[:] = 0.0
        self._cursor = NOISE_BLOCK_STEPS
        if self._level:
            self._init_turbulence()

    def steady_wind_ned(self, alt_m: npt.ArrayLike) -> FloatArray:
        """Steady wind, NED m/s, shape (N, 3), at heights ``alt_m`` above ground, m, shape (N,)."""
        if self.config.shear_exponent == 0.0:
            if np.shape(alt_m) != self._shape_n:
                raise ValueError(
                    f"alt_m must have shape ({self.n},) (one value per aircraft), "
                    f"got {np.shape(alt_m)}"
                )
            return self._uniform_wind
        h = _as_vector(alt_m, self.n, "alt_m")
        out = np.empty((self.n, 3))
        _shear_kernel(
            h, self._wind_ned_mps, self.config.shear_exponent, self.config.shear_ref_alt_m, out
        )
        return out

    def step_gusts(self, alt_m: npt.ArrayLike, airspeed_mps: npt.ArrayLike) -> FloatArray:
        """Advance the Dryden filters by dt_s; gusts along body u, v, w, m/s, shape (N, 3).

        ``alt_m`` is height above ground, m, and ``airspeed_mps`` the airspeed, m/s, both (N,).
        """
        if not self._level:
            if np.shape(alt_m) != self._shape_n or np.shape(airspeed_mps) != self._shape_n:
                raise ValueError(
                    f"alt_m and airspeed_mps must have shape ({self.n},) (one value per "
                    f"aircraft), got {np.shape(alt_m)} and {np.shape(airspeed_mps)}"
                )
            return self._zeros
        h = _as_vector(alt_m, self.n, "alt_m")
        va = _as_vector(airspeed_mps, self.n, "airspeed_mps")
        if self._cursor >= NOISE_BLOCK_STEPS:
            self._refill()
        out = np.empty((self.n, 3))
        _dryden_step(h, va, self._level, self.dt_s, self._state, self._noise, self._cursor, out)
        self._cursor += 1
        return out

    def density(self, alt_m: npt.ArrayLike) -> FloatArray:
        """Air density, kg/m^3, shape (N,), at altitudes above mean sea level ``alt_m``, m."""
        if not self.config.isa_density:
            if np.shape(alt_m) != self._shape_n:
                raise ValueError(
                    f"alt_m must have shape ({self.n},) (one value per aircraft), "
                    f"got {np.shape(alt_m)}"
                )
            return self._rho_const
        out = np.empty(self.n)
        _isa_kernel(_as_vector(alt_m, self.n, "alt_m"), out)
        return out


keep_fresh(globals())  # `jit_cache`: recompile when a source this module imports changed
