"""One turbulence field for a whole run: frozen Dryden turbulence as a sum of random Fourier modes.

`atmosphere.Atmosphere` gives every aircraft its own Dryden filter stream, so two aircraft
flying 42 m apart meet unrelated gusts. Real turbulence is one velocity field the swarm flies
through; at 1000 m (L = 533.4 m) aircraft a wingspan or a formation slot apart meet strongly
correlated gusts. Each `sim-autopilot` is its own process, so the field here is a pure
function of (seed, parameters, position, time) that every process evaluates by itself:
build a `TurbulenceField` with the same arguments anywhere and it gives the same numbers.

Conventions
-----------
- Positions are NED, m, relative to the run's common home (every aircraft of a run must use
  the same home for the field to be shared). Heights above ground ``alt_agl_m`` are m,
  positive up. Times are s of simulated time since the start of the run; processes started
  a fraction of a second apart see the field shifted by wind × offset, a few metres at most,
  negligible against L.
- Gusts are the velocity of the air relative to the steady wind, NED m/s (rotate them into
  body axes for `dynamics`, which takes body-axis gusts).

The unit field
--------------
u(ξ) = Σ_j a_j cos(k_j · ξ + φ_j), j = 1 .. M, a sum of M Fourier modes of a homogeneous,
isotropic, divergence-free random velocity field with the Dryden (von Kármán family, exponent
4) energy spectrum, σ = 1:

    E(k) = (8/π) σ² L (kL)^4 / (1 + (kL)²)³,   ∫_0^∞ E dk = 3σ²/2 = <u·u>/2,

whose longitudinal and lateral correlations are f(r) = exp(−r/L) and
g(r) = (1 − r/(2L)) exp(−r/L): along its direction of flight an aircraft sees exactly the
MIL-F-8785C Dryden u spectrum, across it the Dryden v/w form.

Mode j (all drawn from ``numpy.random.default_rng(seed)``, see "Random draws" below):

- magnitude κ_j = k_j L in shell j of M shells equally spaced in ln κ over
  [``KAPPA_MIN``, ``KAPPA_MAX``] = [1e-2, 3000] (log-uniform inside the shell). Below 1e-2
  lies 3e-11 of the energy, above 3000 0.06 % (scales under L/3000, 0.18 m at 1000 m). The
  top is well above what an aircraft resolves because the correlation at small r depends on
  it: with 300 as the top, 0.6 % of the energy is missing and the realised f(42 m) comes out
  0.929 instead of 0.924 (the structure function 1 − f is 7 % short);
- direction k̂_j uniform on the sphere; unit direction e_j ⟂ k̂_j, uniform on the circle
  in that plane (so each mode, and the sum, is divergence free);
- phase φ_j uniform on [0, 2π);
- amplitude A_j = 2 sqrt(E_j), E_j = ∫_shell E dκ (closed form; E(κ_j) Δκ_j to first order),
  so that Σ_j A_j²/2 = 2 Σ_j E_j = <u·u> = 3σ² up to the energy outside the shells.

The realisation is then normalised per NED component: a_jc = A_j e_jc / s_c with
s_c² = Σ_j A_j² e_jc² / 2, so that each component's spatial variance (the average of u_c²
over all space, exact for a sum of distinct modes) is exactly 1. This removes the
realisation's random split of energy between components (a few % for M ≈ 1000) and the
truncation loss; scaling the components separately breaks exact solenoidality by the same
few %, which no aircraft can feel.

The realised spatial correlation of the unit field is exact and known mode by mode:
<u_a(ξ) u_b(ξ + r)> = Σ_j a_ja a_jb cos(k_j · r) / 2 (`TurbulenceField.realised_correlation`).
For one seed it scatters about the ensemble f and g (standard deviation over seeds, one
component): 0.005-0.01 at r = 42 m, 0.04-0.05 at r = L (see tests/test_turbulence_field.py).

Sampling the field
------------------
Taylor's frozen turbulence: the air mass moves with the steady wind W (NED m/s,
``wind_ned_mps``, the wind at the shear reference height when there is shear: one frozen
field cannot shear), so an aircraft at p at time t samples the unit field at
ξ = p − W t. The gust is then

    (σ_h u_N(ξ), σ_h u_E(ξ), σ_w u_D(ξ)),

σ_h = σ_u = σ_v and σ_w the MIL-F-8785C intensities of `atmosphere` at the aircraft's *local*
height above ground (so an aircraft that climbs sees the intensity change at once, with the
same underlying pattern).

Scale length
------------
L is fixed for a field: L = L_u at ``ref_alt_m`` (from the tables in `atmosphere`). At
``ref_alt_m`` ≥ 600 m this is 533.4 m for all three components and the field is exactly the
isotropic medium-altitude MIL-F-8785C model. At low altitude the spec has L_w = h < L_u: the
vertical gust should decorrelate faster than the horizontal ones; one isotropic field cannot
represent that, and here L_w = L_u. Neither does L follow an aircraft that changes height
(only σ does); use `atmosphere` streams (``gusts = "streams"``) when those matter.

Random draws
------------
One call ``default_rng(seed).random((5, M))``: row 0 places κ inside its shell, row 1 is
cos θ of k̂ (mapped to [−1, 1]), row 2 its azimuth, row 3 the angle of e in the plane ⟂ k̂,
row 4 the phase. The layout is fixed, so a seed means one field for a given M and L.

Cost
----
One cosine per mode and point: at the default M = 1024, `gust_ned` takes about 11 µs per
call (Python call included) and `gust_ned_many` about 10 µs per point, measured on the
development machine (2-core Xeon, no SVML); a `SimVehicle` step with the field costs about
23 µs against 7 µs with streams. Cost is linear in M.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numba
import numpy as np
import numpy.typing as npt

from .atmosphere import _LEVEL_INDEX, Turbulence, _scales
from .jit_cache import keep_fresh

FloatArray = npt.NDArray[np.float64]

KAPPA_MIN = 1e-2
"""Smallest dimensionless wavenumber κ = kL of the mode shells."""
KAPPA_MAX = 3000.0
"""Largest dimensionless wavenumber κ = kL of the mode shells."""
DEFAULT_N_MODES = 1024
"""Modes of a field unless told otherwise (about 11 µs per sample)."""
MIN_N_MODES = 32
"""Fewer modes cannot cover the 5.5 decades of the spectrum."""

# mode table columns: wavevector (1/m, NED), phase (rad), amplitude (unit field, NED)
_KN, _KE, _KD, _PHI, _AN, _AE, _AD = range(7)


def dryden_energy_spectrum(kappa: npt.ArrayLike) -> FloatArray:
    """Dimensionless Dryden energy spectrum E(κ) = (8/π) κ^4 / (1 + κ²)³ for σ = 1.

    E(k) dk = E(κ) dκ with κ = kL; ∫_0^∞ E(κ) dκ = 3/2.
    """
    k = np.asarray(kappa, dtype=np.float64)
    return np.asarray((8.0 / math.pi) * k**4 / (1.0 + k * k) ** 3)


def dryden_energy_cumulative(kappa: npt.ArrayLike) -> FloatArray:
    """∫_0^κ E(κ') dκ' (σ = 1): (8/π)[(3/8) atan κ − (5/8) κ/(1+κ²) + κ/(4(1+κ²)²)]."""
    k = np.asarray(kappa, dtype=np.float64)
    if np.any(np.isinf(k)):
        raise ValueError("dryden_energy_cumulative: kappa must be finite (the total is 3/2)")
    q = 1.0 + k * k
    return np.asarray((8.0 / math.pi) * (0.375 * np.arctan(k) - 0.625 * k / q + 0.25 * k / (q * q)))


# ----------------------------------------------------------------------------- kernels


@numba.njit(cache=True)
def _unit_at(modes: FloatArray, x: float, y: float, z: float) -> tuple[float, float, float]:
    """Unit field (NED, σ = 1) at air-mass point (x, y, z), m."""
    s0 = 0.0
    s1 = 0.0
    s2 = 0.0
    for j in range(modes.shape[0]):
        m = modes[j]
        c = math.cos(m[_KN] * x + m[_KE] * y + m[_KD] * z + m[_PHI])
        s0 += m[_AN] * c
        s1 += m[_AE] * c
        s2 += m[_AD] * c
    return s0, s1, s2


@numba.njit(cache=True)
def _unit_kernel(modes: FloatArray, xi: FloatArray, out: FloatArray) -> None:
    for i in range(xi.shape[0]):
        u0, u1, u2 = _unit_at(modes, xi[i, 0], xi[i, 1], xi[i, 2])
        out[i, 0] = u0
        out[i, 1] = u1
        out[i, 2] = u2


@numba.njit(cache=True)
def _gust_kernel(
    modes: FloatArray,
    pos: FloatArray,
    alt: FloatArray,
    t: FloatArray,
    wind: FloatArray,
    level: int,
    out: FloatArray,
) -> None:
    """Gusts (N, 3), NED m/s, at positions pos (N, 3), heights alt (N,), times t (N,)."""
    for i in range(pos.shape[0]):
        _, _, s_h, s_w = _scales(alt[i], level)
        ti = t[i]
        u0, u1, u2 = _unit_at(
            modes, pos[i, 0] - wind[0] * ti, pos[i, 1] - wind[1] * ti, pos[i, 2] - wind[2] * ti
        )
        out[i, 0] = s_h * u0
        out[i, 1] = s_h * u1
        out[i, 2] = s_w * u2


@numba.njit(cache=True)
def _correlation_kernel(modes: FloatArray, r: FloatArray, out: FloatArray) -> None:
    """Realised correlation tensors (N, 3, 3) of the unit field at separations r (N, 3)."""
    for i in range(r.shape[0]):
        for a in range(3):
            for b in range(3):
                out[i, a, b] = 0.0
        for j in range(modes.shape[0]):
            m = modes[j]
            c = 0.5 * math.cos(m[_KN] * r[i, 0] + m[_KE] * r[i, 1] + m[_KD] * r[i, 2])
            for a in range(3):
                for b in range(3):
                    out[i, a, b] += m[_AN + a] * m[_AN + b] * c


# ----------------------------------------------------------------------------- public API


def _points(x: npt.ArrayLike, what: str) -> FloatArray:
    arr = np.ascontiguousarray(x, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{what} must have shape (N, 3) (north, east, down m), got {arr.shape}")
    return arr


def _per_point(x: npt.ArrayLike, n: int, what: str) -> FloatArray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim == 0:
        return np.full(n, float(arr))
    arr = np.ascontiguousarray(arr)
    if arr.shape != (n,):
        raise ValueError(
            f"{what} must be a number or have shape ({n},) (one per point), got {arr.shape}"
        )
    return arr


class TurbulenceField:
    """A frozen Dryden turbulence field shared by every aircraft of a run (module docstring).

    ``turbulence`` sets the intensities (σ from the MIL-F-8785C tables at each aircraft's
    height; `Turbulence.NONE` gives zeros), ``seed`` the realisation, ``ref_alt_m`` (m above
    ground) the scale length L = L_u(ref_alt_m), ``wind_ned_mps`` the steady wind that carries
    the field, ``n_modes`` the number M of Fourier modes. Same arguments, same field, in any
    process.
    """

    def __init__(
        self,
        turbulence: Turbulence | str,
        seed: int,
        ref_alt_m: float,
        wind_ned_mps: Sequence[float] | npt.ArrayLike = (0.0, 0.0, 0.0),
        n_modes: int = DEFAULT_N_MODES,
    ) -> None:
        try:
            self.turbulence = Turbulence(turbulence)
        except ValueError:
            names = ", ".join(t.value for t in Turbulence)
            raise ValueError(
                f"TurbulenceField: turbulence must be one of {names}, got {turbulence!r}"
            ) from None
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise ValueError(f"TurbulenceField: seed must be an integer >= 0, got {seed!r}")
        if not (isinstance(ref_alt_m, int | float) and math.isfinite(ref_alt_m) and ref_alt_m >= 0):
            raise ValueError(
                f"TurbulenceField: ref_alt_m (reference height above ground for the scale "
                f"length, m) must be a finite number >= 0, got {ref_alt_m!r}"
            )
        wind = np.array(wind_ned_mps, dtype=np.float64).reshape(-1)
        if wind.shape != (3,) or not np.all(np.isfinite(wind)):
            raise ValueError(
                f"TurbulenceField: wind_ned_mps must be 3 finite numbers (north, east, down "
                f"m/s), got {wind_ned_mps!r}"
            )
        if isinstance(n_modes, bool) or not isinstance(n_modes, int | np.integer):
            raise ValueError(f"TurbulenceField: n_modes must be an integer, got {n_modes!r}")
        if n_modes < MIN_N_MODES:
            raise ValueError(
                f"TurbulenceField: n_modes must be >= {MIN_N_MODES} (the spectrum spans "
                f"{KAPPA_MIN:g}..{KAPPA_MAX:g} in kL), got {n_modes}"
            )
        self.seed = int(seed)
        self.ref_alt_m = float(ref_alt_m)
        self.n_modes = int(n_modes)
        self.wind_ned_mps = wind
        self.wind_ned_mps.flags.writeable = False
        self._level = _LEVEL_INDEX[self.turbulence]
        self.length_m = float(_scales(self.ref_alt_m, 1)[0])
        """Scale length L, m: L_u at ref_alt_m (the same for every intensity level)."""
        self._modes = self._build_modes()
        self._pos1 = np.empty((1, 3))
        self._alt1 = np.empty(1)
        self._t1 = np.empty(1)

    def _build_modes(self) -> FloatArray:
        m = self.n_modes
        draws = np.random.default_rng(self.seed).random((5, m))
        edges = np.geomspace(KAPPA_MIN, KAPPA_MAX, m + 1)
        lo, hi = edges[:-1], edges[1:]
        kappa = lo * (hi / lo) ** draws[0]
        shell_energy = dryden_energy_cumulative(hi) - dryden_energy_cumulative(lo)
        amp = 2.0 * np.sqrt(shell_energy)
        # k̂ uniform on the sphere
        cos_t = 2.0 * draws[1] - 1.0
        sin_t = np.sqrt(np.maximum(0.0, 1.0 - cos_t * cos_t))
        az = 2.0 * math.pi * draws[2]
        khat = np.stack([sin_t * np.cos(az), sin_t * np.sin(az), cos_t], axis=1)
        # an orthonormal pair (b1, b2) ⟂ k̂: b1 = (−sin az, cos az, 0), b2 = k̂ × b1
        b1 = np.stack([-np.sin(az), np.cos(az), np.zeros(m)], axis=1)
        b2 = np.cross(khat, b1)
        psi = 2.0 * math.pi * draws[3]
        e = np.cos(psi)[:, None] * b1 + np.sin(psi)[:, None] * b2
        a = amp[:, None] * e
        comp_var = 0.5 * np.sum(a * a, axis=0)
        a /= np.sqrt(comp_var)[None, :]
        modes = np.empty((m, 7))
        modes[:, _KN : _KD + 1] = (kappa / self.length_m)[:, None] * khat
        modes[:, _PHI] = 2.0 * math.pi * draws[4]
        modes[:, _AN : _AD + 1] = a
        modes.flags.writeable = False
        return modes

    @property
    def modes(self) -> FloatArray:
        """The mode table (M, 7), read-only: k_N, k_E, k_D (1/m), φ (rad), a_N, a_E, a_D."""
        return self._modes

    def unit_field(self, xi_ned_m: npt.ArrayLike) -> FloatArray:
        """The unit field (σ = 1, NED, shape (N, 3)) at air-mass points ``xi_ned_m`` (N, 3), m.

        No advection and no intensity: ξ = p − W t is for the caller to form.
        """
        xi = _points(xi_ned_m, "xi_ned_m")
        out = np.empty(xi.shape)
        _unit_kernel(self._modes, xi, out)
        return out

    def gust_ned(self, pos_ned_m: npt.ArrayLike, alt_agl_m: float, t_s: float) -> FloatArray:
        """Gust, NED m/s, shape (3,), at NED position ``pos_ned_m`` (3,), m, time ``t_s``, s.

        ``alt_agl_m`` (m above ground) sets σ_h, σ_w; it is not taken from the position so
        that a home above ground, or terrain, can be accounted for by the caller.
        """
        p = np.asarray(pos_ned_m, dtype=np.float64)
        if p.shape != (3,):
            raise ValueError(f"pos_ned_m must have shape (3,) (north, east, down m), got {p.shape}")
        self._pos1[0] = p
        self._alt1[0] = alt_agl_m
        self._t1[0] = t_s
        out = np.empty((1, 3))
        _gust_kernel(
            self._modes, self._pos1, self._alt1, self._t1, self.wind_ned_mps, self._level, out
        )
        return out[0]

    def gust_ned_many(
        self, pos_ned_m: npt.ArrayLike, alt_agl_m: npt.ArrayLike, t_s: npt.ArrayLike
    ) -> FloatArray:
        """Gusts, NED m/s, shape (N, 3), at positions (N, 3), m; heights and times (N,) or scalars."""
        p = _points(pos_ned_m, "pos_ned_m")
        n = p.shape[0]
        alt = _per_point(alt_agl_m, n, "alt_agl_m")
        t = _per_point(t_s, n, "t_s")
        out = np.empty((n, 3))
        _gust_kernel(self._modes, p, alt, t, self.wind_ned_mps, self._level, out)
        return out

    def realised_correlation(self, r_ned_m: npt.ArrayLike) -> FloatArray:
        """Exact spatial correlation of this realisation's unit field, shape (N, 3, 3).

        Element [i, a, b] is the average over all ξ of u_a(ξ) u_b(ξ + r_i), r_i (N, 3) in m:
        Σ_j a_ja a_jb cos(k_j · r_i) / 2. At r = 0 the diagonal is exactly 1.
        """
        r = _points(r_ned_m, "r_ned_m")
        out = np.empty((r.shape[0], 3, 3))
        _correlation_kernel(self._modes, r, out)
        return out


keep_fresh(globals())  # `jit_cache`: recompile when a source this module imports changed
