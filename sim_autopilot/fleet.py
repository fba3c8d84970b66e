"""N aircraft as arrays (leading vehicle dimension), stepped by the same compiled kernels as SITL.

`SimVehicle` is the one-aircraft view with modes and MAVLink-facing commands; `Fleet` is the
bare array form that benchmarks and the Monte Carlo engine drive directly: fill `cmd`/`path`,
call `step()`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from . import autopilot as ap
from .aerosonde import DEFAULT, AerosondeParams
from .dynamics import E0, E3, N_AUX, N_STATE, PD, PN, forces_moments
from .params import ParamStore
from .rotation import euler_to_quat
from .trim import compute_trim


class Fleet:
    """State, actuators, autopilot memory and commands of N aircraft, in calm air by default."""

    def __init__(
        self,
        start_ned_m: np.ndarray,
        heading_rad: np.ndarray,
        airspeed_mps: float,
        params: ParamStore | None = None,
        aero: AerosondeParams = DEFAULT,
        dt_s: float = 0.01,
    ) -> None:
        start = np.asarray(start_ned_m, dtype=float)
        n = start.shape[0]
        self.n = n
        self.dt_s = dt_s
        self.aero = aero
        self.params = params if params is not None else ParamStore()
        self.prm = aero.pack()
        self.gains = ap.gain_vector(self.params)
        self._gain_rows = np.tile(self.gains, (n, 1))  # the kernel's: a row per aircraft
        self.thr_table = ap.throttle_table(aero)
        trim = compute_trim(airspeed_mps, params=aero)
        self.x = np.tile(trim.state, (n, 1))
        hdg = np.broadcast_to(np.asarray(heading_rad, dtype=float), (n,))
        for k in range(n):
            self.x[k, E0 : E3 + 1] = euler_to_quat(0.0, trim.pitch_rad, float(hdg[k]))
        self.x[:, PN : PD + 1] = start
        self.act = np.tile(trim.controls, (n, 1))
        self.act_cmd = self.act.copy()
        self.ap = np.zeros((n, ap.N_AP))
        self.cmd = np.zeros((n, ap.N_CMD))
        self.cmd[:, ap.C_KIND] = ap.KIND_NAV
        self.cmd[:, ap.C_COURSE] = hdg
        self.cmd[:, ap.C_ALT] = -start[:, 2]
        self.cmd[:, ap.C_AIRSPEED] = airspeed_mps
        self.cmd[:, ap.C_BANK_LIMIT] = math.radians(self.params["NAV_ROLL_DEG"])
        self.path = np.zeros((n, ap.N_PATH))
        self.wind_ned = np.zeros((n, 3))
        self.gust_body = np.zeros((n, 3))
        self.rho = np.full(n, aero.rho_kgpm3)
        self.work = np.zeros((n, 6, N_STATE))
        self.aux = np.zeros((n, N_AUX))
        fm = np.zeros(6)
        for k in range(n):
            forces_moments(
                self.x[k],
                self.act[k],
                self.wind_ned[k],
                self.gust_body[k],
                self.rho[k],
                self.prm,
                fm,
                self.aux[k],
            )
        self.time_s = 0.0

    def step(self, n_steps: int = 1) -> None:
        kernel = ap.fleet_step_parallel if self.n >= ap.PARALLEL_MIN_N else ap.fleet_step
        for _ in range(n_steps):
            kernel(
                self.x,
                self.act,
                self.ap,
                self.cmd,
                self.path,
                self._gain_rows,
                self.thr_table,
                self.prm,
                self.wind_ned,
                self.gust_body,
                self.rho,
                self.dt_s,
                self.work,
                self.aux,
                self.act_cmd,
            )
            self.time_s += self.dt_s

    @classmethod
    def spread(
        cls,
        n: int,
        airspeed_mps: float = 20.0,
        spacing_m: float = 50.0,
        headings_rad: Sequence[float] | None = None,
    ) -> Fleet:
        """N aircraft in a line abreast at 1000 m, heading east (for benchmarks and tests)."""
        start = np.zeros((n, 3))
        start[:, 0] = np.arange(n) * spacing_m
        start[:, 2] = -1000.0
        hdg = (
            np.full(n, math.pi / 2)
            if headings_rad is None
            else np.asarray(headings_rad, dtype=float)
        )
        return cls(start, hdg, airspeed_mps)
