"""Trim of the Aerosonde model: steady level flight, climb, or coordinated turn (Beard ch. 5).

Unknowns: α, β, φ, θ and the four controls; equations: zero body accelerations and zero body
angular accelerations with the body rates of a steady turn of radius R, zero sideslip
(coordinated), and a climb rate Va·sin γ. Solved with scipy's Levenberg-Marquardt to machine
precision, so the result is the converged trim (the book's published point is not fully
converged; see docs/aerosonde.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from .aerosonde import DEFAULT, AerosondeParams
from .dynamics import E0, E3, N_AUX, N_STATE, P, Q, R, U, V, W, derivatives
from .rotation import euler_to_quat


@dataclass(frozen=True)
class Trim:
    airspeed_mps: float
    turn_radius_m: float
    climb_angle_rad: float
    alpha_rad: float
    beta_rad: float
    bank_rad: float
    pitch_rad: float
    elevator_rad: float
    aileron_rad: float
    rudder_rad: float
    throttle: float
    residual: float
    state: np.ndarray  # body-frame state at heading 0, position 0

    @property
    def controls(self) -> np.ndarray:
        return np.array([self.elevator_rad, self.aileron_rad, self.rudder_rad, self.throttle])


def _state(z: np.ndarray, va: float, radius_m: float, gamma: float) -> np.ndarray:
    alpha, beta, phi, theta = z[0], z[1], z[2], z[3]
    x = np.zeros(N_STATE)
    x[U] = va * math.cos(alpha) * math.cos(beta)
    x[V] = va * math.sin(beta)
    x[W] = va * math.sin(alpha) * math.cos(beta)
    x[E0 : E3 + 1] = euler_to_quat(phi, theta, 0.0)
    psi_dot = 0.0 if math.isinf(radius_m) else va * math.cos(gamma) / radius_m
    x[P] = -psi_dot * math.sin(theta)
    x[Q] = psi_dot * math.sin(phi) * math.cos(theta)
    x[R] = psi_dot * math.cos(phi) * math.cos(theta)
    return x


def compute_trim(
    airspeed_mps: float,
    turn_radius_m: float = math.inf,
    climb_angle_rad: float = 0.0,
    params: AerosondeParams = DEFAULT,
) -> Trim:
    """Trim at airspeed; turn_radius_m > 0 turns right, < 0 left, inf is straight."""
    if not (math.isfinite(airspeed_mps) and airspeed_mps > 0):
        raise ValueError(f"airspeed_mps must be a positive number, got {airspeed_mps}")
    if turn_radius_m == 0 or math.isnan(turn_radius_m):
        raise ValueError(f"turn_radius_m must be non-zero (inf for straight), got {turn_radius_m}")
    if not (math.isfinite(climb_angle_rad) and abs(climb_angle_rad) < math.radians(30)):
        raise ValueError(f"climb angle must be within ±30°, got {math.degrees(climb_angle_rad)}°")
    prm = params.pack()
    rho = params.rho_kgpm3
    zeros3 = np.zeros(3)
    xdot = np.zeros(N_STATE)
    fm = np.zeros(6)
    aux = np.zeros(N_AUX)
    va, gam = airspeed_mps, climb_angle_rad

    def residual(z: np.ndarray) -> np.ndarray:
        x = _state(z, va, turn_radius_m, gam)
        derivatives(x, z[4:8].copy(), zeros3, zeros3, rho, prm, xdot, fm, aux)
        return np.array(
            [
                xdot[U],
                xdot[V],
                xdot[W],
                xdot[P],
                xdot[Q],
                xdot[R],
                z[1] * 10.0,  # coordinated: zero sideslip
                xdot[2] + va * math.sin(gam),  # pd_dot = -climb rate
            ]
        )

    z0 = np.array([0.05, 0.0, 0.0, 0.05 + gam, -0.12, 0.0, 0.0, 0.6])
    sol = least_squares(
        residual, z0, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=5000
    )
    z = sol.x
    res = float(np.linalg.norm(residual(z)))
    return Trim(
        airspeed_mps=va,
        turn_radius_m=turn_radius_m,
        climb_angle_rad=gam,
        alpha_rad=float(z[0]),
        beta_rad=float(z[1]),
        bank_rad=float(z[2]),
        pitch_rad=float(z[3]),
        elevator_rad=float(z[4]),
        aileron_rad=float(z[5]),
        rudder_rad=float(z[6]),
        throttle=float(z[7]),
        residual=res,
        state=_state(z, va, turn_radius_m, gam),
    )


def trim_report(
    airspeed_mps: float, turn_radius_m: float = math.inf, climb_angle_deg: float = 0.0
) -> dict[str, float]:
    """The `sim-autopilot trim --json` object."""
    t = compute_trim(airspeed_mps, turn_radius_m, math.radians(climb_angle_deg))
    return {
        "airspeed_mps": t.airspeed_mps,
        "turn_radius_m": t.turn_radius_m if math.isfinite(t.turn_radius_m) else None,  # type: ignore[dict-item]
        "climb_angle_deg": climb_angle_deg,
        "alpha_rad": t.alpha_rad,
        "beta_rad": t.beta_rad,
        "bank_rad": t.bank_rad,
        "pitch_rad": t.pitch_rad,
        "elevator_rad": t.elevator_rad,
        "aileron_rad": t.aileron_rad,
        "rudder_rad": t.rudder_rad,
        "throttle": t.throttle,
        "residual": t.residual,
    }
