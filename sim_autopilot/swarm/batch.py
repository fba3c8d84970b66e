"""`swarm-sim batch`: many formation flights at once, every aircraft of every run in one array.

`engine.InProcessRun` flies one run with one `SimVehicle` and one `CompanionCore` per UAV,
stepped one by one in Python. This engine flies R runs of a scenario together, on the same
code with the per-vehicle Python loop taken out:

- **Aircraft.** One `SimVehicle` is built per UAV and run (trim, mission, parameters and air
  exactly as `sim-autopilot` builds them); their arrays (state, actuators, autopilot memory,
  commands, path) are then stacked into one array per kind, and each vehicle keeps a view of
  its row. The autopilot and 6-DOF kernels (`autopilot.fleet_step_parallel`, both cores) step
  every row at once at 100 Hz. A leader's AUTO sequencing (`SimVehicle._mode_logic`) still runs
  per leader, writing into its rows; mode changes go through the vehicles' own `arm` and
  `set_mode`.
- **Air.** Independent Dryden streams: one `Atmosphere` over all the vehicles of a run
  group, fed by each vehicle's own generator (the same streams as the vehicle alone). A
  shared field: each run's `TurbulenceField` modes, evaluated for every aircraft in one
  compiled kernel (`_field_gusts`). Wind, shear and density as in `SimVehicle.step`.
- **Companions.** Every follower of every run in one `swarm_companion.follow_batch.
  FollowerBatch`: the companion's guidance, law and controller in array form (the same
  equations as the daemon's float path, checked against them in the tests). Its frontal UAV
  and slot come from the formation's hierarchy (`hierarchy.assignment`, all UAVs alive).
- **Transport.** As in `engine`: states published every companion cycle (50 Hz), quantised
  as GLOBAL_POSITION_INT sends them (here in local NED: 1 cm in position, 1 mm in height,
  1 cm/s in velocity), delivered ``latency_cycles`` cycles later; a setpoint acts at once.
  The engagement sequence is the cores': at t = 0 the leader is armed and put in AUTO; each
  follower is armed and put in GUIDED at its first cycle with its neighbours' states.

Every run's report is `metrics.build_report`'s, ``mode`` "batch", the same fields as the
SITL and in-process reports; the tracks are kept at the companion rate (float32) and the
report is built per run at the end. Each run is independent of the others in the batch: a
run gives the same report in a batch of 1 as of 100.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numba
import numpy as np

from swarm_companion.control import SetpointController
from swarm_companion.follow_batch import FollowerBatch, PeerArrays
from swarm_companion.hierarchy import DEFAULT_STATE_TIMEOUT_S, assignment
from swarm_companion.state import Role

from .. import autopilot as ap
from ..atmosphere import Atmosphere, AtmosphereConfig, Turbulence, _scales
from ..dynamics import AUX_VA, E0, E3, PD, PN, P, R, U, W
from ..mission import items_from_plan
from ..modes import FlightMode
from ..params import ParamStore
from ..turbulence_field import _LEVEL_INDEX, _unit_at
from ..vehicle import SimVehicle
from .engine import DEFAULT_RATE_HZ, vehicle_config
from .metrics import Tracks, build_report
from .scenario import Scenario
from .sitl import progress_bar


@dataclass(frozen=True)
class BatchOptions:
    duration_s: float | None = None  # default: the scenarios' (all equal)
    rate_hz: float = DEFAULT_RATE_HZ
    latency_cycles: int = 1
    converge_radius_m: float | None = None
    collision_radius_m: float | None = None
    near_miss_m: float | None = None
    progress: bool = False
    controller: SetpointController | None = None
    # each published state is lost on its way to each follower with this probability
    loss: float = 0.0


LOSS_STREAM = 0x1055
"""The spawn key of a run's loss draws: ``SeedSequence(run seed, spawn_key=(LOSS_STREAM,))``."""


@numba.njit(cache=True, parallel=True)
def _field_gusts(
    modes: np.ndarray,  # (runs, M, 7)
    run_of: np.ndarray,  # (N,) int
    x: np.ndarray,  # (N, N_STATE)
    alt_agl: np.ndarray,  # (N,)
    t_s: float,
    wind: np.ndarray,  # (runs, 3) the wind that carries each run's field
    level: np.ndarray,  # (runs,) int
    out: np.ndarray,  # (N, 3) body-axis gusts
) -> None:
    """`TurbulenceField.gust_ned` of each aircraft's run, rotated into body axes."""
    for i in numba.prange(x.shape[0]):
        r = run_of[i]
        _, _, s_h, s_w = _scales(alt_agl[i], level[r])
        u0, u1, u2 = _unit_at(
            modes[r],
            x[i, PN] - wind[r, 0] * t_s,
            x[i, PN + 1] - wind[r, 1] * t_s,
            x[i, PD] - wind[r, 2] * t_s,
        )
        n, e, d = s_h * u0, s_h * u1, s_w * u2
        e0, e1, e2, e3 = x[i, E0], x[i, E0 + 1], x[i, E0 + 2], x[i, E3]
        out[i, 0] = (
            (e1 * e1 + e0 * e0 - e2 * e2 - e3 * e3) * n
            + 2 * (e1 * e2 + e3 * e0) * e
            + 2 * (e1 * e3 - e2 * e0) * d
        )
        out[i, 1] = (
            2 * (e1 * e2 - e3 * e0) * n
            + (e2 * e2 + e0 * e0 - e1 * e1 - e3 * e3) * e
            + 2 * (e2 * e3 + e1 * e0) * d
        )
        out[i, 2] = (
            2 * (e1 * e3 + e2 * e0) * n
            + 2 * (e2 * e3 - e1 * e0) * e
            + (e3 * e3 + e0 * e0 - e1 * e1 - e2 * e2) * d
        )


def _body_to_ned(q: np.ndarray, uvw: np.ndarray) -> np.ndarray:
    e0, e1, e2, e3 = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    u, v, w = uvw[:, 0], uvw[:, 1], uvw[:, 2]
    return np.stack(
        (
            (e1 * e1 + e0 * e0 - e2 * e2 - e3 * e3) * u
            + 2 * (e1 * e2 - e3 * e0) * v
            + 2 * (e1 * e3 + e2 * e0) * w,
            2 * (e1 * e2 + e3 * e0) * u
            + (e2 * e2 + e0 * e0 - e1 * e1 - e3 * e3) * v
            + 2 * (e2 * e3 - e1 * e0) * w,
            2 * (e1 * e3 - e2 * e0) * u
            + 2 * (e2 * e3 + e1 * e0) * v
            + (e3 * e3 + e0 * e0 - e1 * e1 - e2 * e2) * w,
        ),
        axis=1,
    )


def _euler(q: np.ndarray) -> np.ndarray:
    """`rotation.quat_to_euler` of (N, 4) quaternions: (N, 3) roll, pitch, yaw."""
    e0, e1, e2, e3 = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    roll = np.arctan2(2.0 * (e0 * e1 + e2 * e3), e0 * e0 + e3 * e3 - e1 * e1 - e2 * e2)
    pitch = np.arcsin(np.clip(2.0 * (e0 * e2 - e1 * e3), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (e0 * e3 + e1 * e2), e0 * e0 + e1 * e1 - e2 * e2 - e3 * e3)
    return np.stack((roll, pitch, yaw), axis=1)


@dataclass
class _AirGroup:
    """Vehicles (``idx``) that share one `Atmosphere` (their air's configuration)."""

    idx: np.ndarray
    atm: Atmosphere
    field: bool  # gusts from the runs' shared fields, not the streams


class BatchRun:
    """R runs flown together; `run()` returns their reports, in the order of ``scenarios``.

    Every scenario must have the same UAV ids and guidance (the runs of one study: starts,
    seeds, air and tracking mode may differ) and, unless ``duration_s`` is given, the same
    duration."""

    # the stacked per-vehicle arrays (rows in vehicle order; each `SimVehicle` views its row)
    _x: np.ndarray
    _act: np.ndarray
    _act_cmd: np.ndarray
    _ap: np.ndarray
    _cmd: np.ndarray
    _path: np.ndarray
    _work: np.ndarray
    _aux: np.ndarray

    def __init__(self, scenarios: Sequence[Scenario], options: BatchOptions | None = None) -> None:
        if not scenarios:
            raise ValueError("BatchRun: no scenarios")
        self.opt = opt = options or BatchOptions()
        if not (math.isfinite(opt.rate_hz) and 1.0 <= opt.rate_hz <= 100.0):
            raise ValueError(f"rate_hz must be within 1..100, got {opt.rate_hz}")
        if opt.latency_cycles < 0:
            raise ValueError(f"latency_cycles must be >= 0, got {opt.latency_cycles}")
        if not (math.isfinite(opt.loss) and 0.0 <= opt.loss <= 1.0):
            raise ValueError(f"loss must be within 0..1, got {opt.loss}")
        self.scenarios = list(scenarios)
        first = self.scenarios[0]
        self.ids = first.ids
        for sc in self.scenarios[1:]:
            if sc.ids != self.ids:
                raise ValueError(f"BatchRun: UAV ids {sc.ids} of {sc.name} differ from {self.ids}")
            if sc.formation.guidance != first.formation.guidance:
                raise ValueError(f"BatchRun: the guidance of {sc.name} differs from {first.name}'s")
        durations = {sc.duration_s for sc in self.scenarios}
        if opt.duration_s is None and len(durations) > 1:
            raise ValueError(f"BatchRun: the scenarios' durations differ ({sorted(durations)})")
        self.duration_s = float(opt.duration_s or first.duration_s)
        n_uav = len(self.ids)
        self.n_runs = len(self.scenarios)
        self.vehicles: list[SimVehicle] = []
        for sc in self.scenarios:
            items = items_from_plan(sc.mission.items)
            for uid in sc.ids:
                p = ParamStore()
                p.update(dict(sc.params))
                v = SimVehicle(vehicle_config(sc, uid), params=p)
                v.set_mission(items)
                self.vehicles.append(v)
        vs = self.vehicles
        n = len(vs)
        self.dt_s = vs[0].dt_s
        steps = (1.0 / opt.rate_hz) / self.dt_s
        if abs(steps - round(steps)) > 1e-6:
            raise ValueError(f"rate_hz {opt.rate_hz} must divide the autopilot rate")
        self._steps_per_cycle = round(steps)
        # one array per kind, each vehicle keeping a view of its row
        for name in ("_x", "_act", "_act_cmd", "_ap", "_cmd", "_path", "_work", "_aux"):
            stacked = np.concatenate([getattr(v, name) for v in vs])
            setattr(self, name, stacked)
            for i, v in enumerate(vs):
                setattr(v, name, stacked[i : i + 1])
        self._gains = vs[0]._gains
        if any(not np.array_equal(v._gains, self._gains) for v in vs):
            raise ValueError("BatchRun: the scenarios' autopilot parameters differ")
        self._thr_table = vs[0]._thr_table
        self._prm = vs[0]._prm
        self._wind = np.concatenate([np.asarray(v._wind, dtype=float) for v in vs])
        self._gust = np.zeros((n, 3))
        self._rho = np.concatenate([np.asarray(v._rho, dtype=float) for v in vs])
        self._home_alt = np.array([v.config.home_alt_m for v in vs])
        self._run_of = np.repeat(np.arange(self.n_runs), n_uav)
        self._air = self._air_groups()
        self._modes = np.zeros((self.n_runs, 1, 7))
        self._field_wind = np.zeros((self.n_runs, 3))
        self._field_level = np.zeros(self.n_runs, dtype=np.int64)
        fields = [vs[r * n_uav].turbulence_field for r in range(self.n_runs)]
        if any(f is not None for f in fields):
            m = max(f.n_modes for f in fields if f is not None)
            self._modes = np.zeros((self.n_runs, m, 7))
            for r, f in enumerate(fields):
                if f is not None:
                    self._modes[r, : f.n_modes] = f.modes
                    self._field_wind[r] = f.wind_ned_mps
                    self._field_level[r] = _LEVEL_INDEX[f.turbulence]
        # the hierarchy: who follows whom, with which slot (every UAV alive)
        leaders, followers, frontal, leader_of, offsets, ranks, far = [], [], [], [], [], [], []
        for r, sc in enumerate(self.scenarios):
            a = assignment(sc.formation, sc.ids)
            order = list(a.uavs)
            base = r * n_uav
            index = {uid: base + j for j, uid in enumerate(sc.ids)}
            for uid in sc.ids:
                ua = a.get(uid)
                if ua is None:
                    raise ValueError(f"BatchRun: UAV {uid} of {sc.name} has no place in its plan")
                if ua.role is Role.LEADER:
                    leaders.append(index[uid])
                    continue
                assert ua.frontal_id is not None and a.leader_id is not None
                followers.append(index[uid])
                frontal.append(index[ua.frontal_id])
                leader_of.append(index[a.leader_id])
                offsets.append(ua.offset_frd_m)
                ranks.append(order.index(uid))
                far.append(ua.frontal_id != a.leader_id)
        if len(leaders) != self.n_runs:
            raise ValueError("BatchRun: every run must have exactly one leader")
        self._leaders = np.array(leaders, dtype=np.int64)
        self._followers = np.array(followers, dtype=np.int64)
        self._frontal = np.array(frontal, dtype=np.int64)
        self._leader_of = np.array(leader_of, dtype=np.int64)
        self._offsets = np.array(offsets, dtype=np.float64).reshape(-1, 3)
        self._far = np.array(far, dtype=bool)
        self._bank_limit = np.array([math.radians(vs[i].params["LIM_ROLL_DEG"]) for i in followers])
        self.companions = FollowerBatch(
            first.formation.guidance.config(),
            opt.controller if opt.controller is not None else SetpointController(),
            np.array(ranks, dtype=np.float64),
            np.array(far, dtype=bool),
        )
        self.rejected_setpoints = 0

    def _air_groups(self) -> list[_AirGroup]:
        """Vehicles grouped by the configuration of their air (one `Atmosphere` each)."""
        groups: dict[tuple[Any, ...], list[int]] = {}
        for i, v in enumerate(self.vehicles):
            c = v.config
            key = (
                tuple(c.wind_ned_mps),
                str(Turbulence(c.turbulence).value),
                c.shear_exponent,
                c.shear_ref_alt_m,
                c.isa_density,
                v.turbulence_field is not None,
            )
            groups.setdefault(key, []).append(i)
        out = []
        for key, members in groups.items():
            v0 = self.vehicles[members[0]]
            if not (v0.atmosphere._level or v0.config.shear_exponent or v0.config.isa_density):
                continue  # calm, uniform: the wind and density set at construction hold
            c = v0.config
            cfg = AtmosphereConfig(
                wind_ned_mps=tuple(c.wind_ned_mps),  # type: ignore[arg-type]
                shear_exponent=c.shear_exponent,
                shear_ref_alt_m=c.shear_ref_alt_m,
                turbulence=Turbulence(c.turbulence),
                isa_density=c.isa_density,
            )
            # each vehicle's own stream, as `SimVehicle` spawns it from its seed
            rngs = [
                np.random.default_rng(self.vehicles[i].config.seed).spawn(1)[0] for i in members
            ]
            atm = Atmosphere(cfg, len(members), rngs, self.dt_s)
            out.append(_AirGroup(np.array(members), atm, bool(key[5])))
        return out

    def _step_air(self, t_s: float) -> None:
        x = self._x
        for g in self._air:
            i = g.idx
            agl = -x[i, PD]
            self._wind[i] = g.atm.steady_wind_ned(agl)
            if g.field:
                if g.atm._level:
                    out = np.empty((len(i), 3))
                    _field_gusts(
                        self._modes,
                        self._run_of[i],
                        np.ascontiguousarray(x[i]),
                        agl,
                        t_s,
                        self._field_wind,
                        self._field_level,
                        out,
                    )
                    self._gust[i] = out
            else:
                self._gust[i] = g.atm.step_gusts(agl, self._aux[i, AUX_VA])
            self._rho[i] = g.atm.density(self._home_alt[i] - x[i, PD])

    def _states(self) -> PeerArrays:
        """Every vehicle's state as published (quantised as GLOBAL_POSITION_INT)."""
        x = self._x
        q = x[:, E0 : E3 + 1].copy()
        vel = _body_to_ned(q, x[:, U : W + 1])
        pos = x[:, PN : PD + 1].copy()
        pos[:, :2] = np.round(pos[:, :2] * 100.0) / 100.0
        pos[:, 2] = np.round(pos[:, 2] * 1000.0) / 1000.0
        return PeerArrays(
            pos=pos,
            vel=np.round(vel * 100.0) / 100.0,
            q=q,
            omega=x[:, P : R + 1].copy(),
            airspeed=self._aux[:, AUX_VA].copy(),
            euler=_euler(q),
        )

    def _engage(self, v: SimVehicle, mode: FlightMode) -> None:
        """A mode wish as the daemon's mode worker acts on it (`engine.apply_wish`)."""
        if v.mode == mode:
            return
        if not v.armed:
            v.arm(True)
        if not v.set_mode(mode) and mode is FlightMode.AUTO:
            v.set_mode(FlightMode.CRUISE)

    def _command(
        self, out_sp: Any, t_s: float, arrivals: list[list[float]], active: np.ndarray
    ) -> np.ndarray:
        """The ``active`` followers' setpoints into their autopilots (`SimVehicle.
        set_attitude_target`'s checks, then `_guided_logic`'s command); which were taken."""
        sp = out_sp.setpoint
        roll, pitch = sp.roll_rad, sp.pitch_rad
        thrust = sp.thrust
        rates = sp.body_rates_radps
        ok = np.isfinite(roll) & np.isfinite(pitch)
        if thrust is not None:
            ok &= np.isfinite(thrust) & (thrust >= 0.0) & (thrust <= 1.0)
        if rates is not None:
            ok &= np.all(np.isfinite(rates), axis=1) & (np.max(np.abs(rates), axis=1) <= 10.0)
        self.rejected_setpoints += int(np.count_nonzero(~ok & active))
        ok &= active
        rows = self._followers[ok]
        cmd = self._cmd
        cmd[rows, ap.C_KIND] = ap.KIND_ATTITUDE
        cmd[rows, ap.C_BANK_LIMIT] = self._bank_limit[ok]
        cmd[rows, ap.C_ROLL] = roll[ok]
        cmd[rows, ap.C_PITCH] = pitch[ok]
        cmd[rows, ap.C_RATE_MODE] = 0.0
        if rates is not None:
            cmd[rows, ap.C_ROLL_RATE] = rates[ok, 0]
            cmd[rows, ap.C_PITCH_RATE] = rates[ok, 1]
        else:
            cmd[rows, ap.C_ROLL_RATE] = 0.0
            cmd[rows, ap.C_PITCH_RATE] = 0.0
        cmd[rows, ap.C_THRUST] = -1.0 if thrust is None else thrust[ok]
        for k in np.flatnonzero(ok):
            arrivals[k].append(t_s)
        return ok

    def run(self) -> list[dict[str, Any]]:
        opt = self.opt
        vs = self.vehicles
        n = len(vs)
        n_cycles = math.floor(self.duration_s * opt.rate_hz + 1e-9) + 1
        dt_cycle = 1.0 / opt.rate_hz
        pos_log = np.empty((n, n_cycles, 3), dtype=np.float32)
        vel_log = np.empty((n, n_cycles, 3), dtype=np.float32)
        eul_log = np.empty((n, n_cycles, 3), dtype=np.float64)
        va_log = np.empty((n, n_cycles), dtype=np.float32)
        mode_log = np.empty((n, n_cycles), dtype=np.int16)
        modes = np.array([int(v.mode) for v in vs], dtype=np.int16)
        arrivals: list[list[float]] = [[] for _ in self._followers]
        leaders = [vs[i] for i in self._leaders]
        queue: deque[PeerArrays] = deque()
        b = len(self._followers)
        engaged = np.zeros(b, dtype=bool)
        timeout = DEFAULT_STATE_TIMEOUT_S
        per_run = b // self.n_runs
        loss_rngs = (
            [
                np.random.default_rng(np.random.SeedSequence(sc.seed, spawn_key=(LOSS_STREAM,)))
                for sc in self.scenarios
            ]
            if opt.loss > 0.0
            else []
        )
        last_f: PeerArrays | None = None
        last_l: PeerArrays | None = None
        rx_f = np.full(b, -np.inf)
        rx_l = np.full(b, -np.inf)
        self.frontal_states_received = np.zeros(b, dtype=np.int64)
        self.deliveries = 0
        failed = np.zeros(b, dtype=bool)  # left GUIDED on its setpoint timeout
        last_sp = np.full(b, np.inf)
        guided_timeout = np.array([vs[i].params["GUIDED_TIMEOUT_S"] for i in self._followers])
        kernel = ap.fleet_step_parallel if n >= ap.PARALLEL_MIN_N else ap.fleet_step
        t_phys = 0.0
        wall0 = time.perf_counter()
        bar = progress_bar(self.duration_s, opt.progress, f"batch of {self.n_runs} runs")
        try:
            for cycle in range(n_cycles):
                if cycle:
                    for _ in range(self._steps_per_cycle):
                        for v in leaders:
                            v.time_s = t_phys
                            v._mode_logic()
                        if self._air:
                            self._step_air(t_phys)
                        kernel(
                            self._x,
                            self._act,
                            self._ap,
                            self._cmd,
                            self._path,
                            self._gains,
                            self._thr_table,
                            self._prm,
                            self._wind,
                            self._gust,
                            self._rho,
                            self.dt_s,
                            self._work,
                            self._aux,
                            self._act_cmd,
                        )
                        t_phys += self.dt_s
                t = cycle * dt_cycle
                for v in leaders:
                    v.time_s = t_phys
                states = self._states()
                queue.append(states)
                delivered = queue.popleft() if len(queue) > opt.latency_cycles else None
                if cycle == 0:
                    for v in leaders:
                        self._engage(v, FlightMode.AUTO)
                if delivered is not None:
                    fr = _rows(delivered, self._frontal)
                    ld = _rows(delivered, self._leader_of)
                    if loss_rngs:  # two draws per follower and cycle, whatever the options
                        draws = np.concatenate([g.random((per_run, 2)) for g in loss_rngs])
                        got_f = draws[:, 0] >= opt.loss
                        got_l = np.where(self._far, draws[:, 1] >= opt.loss, got_f)
                    else:
                        got_f = got_l = np.ones(b, dtype=bool)
                    self.deliveries += 1
                    self.frontal_states_received += got_f
                    last_f = fr if last_f is None else _merge(got_f, fr, last_f)
                    last_l = ld if last_l is None else _merge(got_l, ld, last_l)
                    rx_f = np.where(got_f, t, rx_f)
                    rx_l = np.where(got_l, t, rx_l)
                    joining = got_f & ~engaged & ~failed
                    for k in np.flatnonzero(joining):  # it hears its frontal UAV
                        i = self._followers[k]
                        vs[i].time_s = t_phys
                        self._engage(vs[i], FlightMode.GUIDED)
                        modes[i] = int(vs[i].mode)
                    last_sp = np.where(joining, t, last_sp)
                    engaged |= joining
                    age_f, age_l = t - rx_f, t - rx_l
                    active = engaged & (age_f <= timeout)
                    out = self.companions.step(
                        _rows(states, self._followers),
                        _aged(last_f, np.clip(age_f, 0.0, timeout)),
                        _aged(last_l, np.clip(age_l, 0.0, timeout)),
                        self._offsets,
                        dt_cycle,
                        active=active,
                        leader_ok=age_l <= timeout,
                    )
                    sent = self._command(out, t, arrivals, active)
                    last_sp = np.where(sent, t, last_sp)
                    # the autopilot's GUIDED timeout (checked per cycle here, per step there)
                    for k in np.flatnonzero(engaged & (t - last_sp > guided_timeout)):
                        v = vs[self._followers[k]]
                        v.time_s = t_phys
                        if v.mode == FlightMode.GUIDED:
                            v._set_mode_internal(
                                FlightMode.LOITER, "GUIDED setpoints lost", severity=4
                            )
                        modes[self._followers[k]] = int(v.mode)
                        failed[k] = True
                        engaged[k] = False  # the core sees its autopilot leave GUIDED
                for i in self._leaders:
                    modes[i] = int(vs[i].mode)
                pos_log[:, cycle] = self._x[:, PN : PD + 1]
                vel_log[:, cycle] = states.vel
                eul_log[:, cycle] = states.euler
                va_log[:, cycle] = states.airspeed
                mode_log[:, cycle] = modes
                if bar is not None and cycle % int(opt.rate_hz) == 0:
                    bar.update(1.0 if cycle else 0.0)
        finally:
            if bar is not None:
                bar.close()
        wall = time.perf_counter() - wall0
        self.wall_time_s = wall
        self.aircraft_steps = n * (n_cycles - 1) * self._steps_per_cycle
        t_s = np.arange(n_cycles) * dt_cycle
        n_uav = len(self.ids)
        follower_pos = {int(i): k for k, i in enumerate(self._followers)}
        reports = []
        for r, sc in enumerate(self.scenarios):
            sl = slice(r * n_uav, (r + 1) * n_uav)
            euler = np.unwrap(eul_log[sl], axis=1)
            tracks = Tracks(
                ids=self.ids,
                t_s=t_s,
                pos_ned_m=pos_log[sl].astype(np.float64),
                vel_ned_mps=vel_log[sl].astype(np.float64),
                yaw_rad=euler[:, :, 2],
                airspeed_mps=va_log[sl].astype(np.float64),
                mode=mode_log[sl].astype(np.int64),
                roll_rad=euler[:, :, 0],
                pitch_rad=euler[:, :, 1],
            )
            arr = {}
            heard = {}
            for j, uid in enumerate(self.ids):
                fk = follower_pos.get(r * n_uav + j)
                arr[uid] = np.array(arrivals[fk]) if fk is not None else np.array([])
                if fk is not None:
                    heard[str(uid)] = int(self.frontal_states_received[fk])
            transport = {
                "latency_cycles": opt.latency_cycles,
                "loss": opt.loss,
                "states_delivered": self.deliveries,
                "frontal_states_received": heard,
            }
            reports.append(self._report(sc, tracks, arr, wall / self.n_runs, transport))
        return reports

    def _report(
        self,
        sc: Scenario,
        tracks: Tracks,
        arrivals: dict[int, np.ndarray],
        wall_s: float,
        transport: dict[str, Any],
    ) -> dict[str, Any]:
        top_airspeed = sc.params.get("ARSPD_MAX", ParamStore()["ARSPD_MAX"])
        spec = sc.formation.guidance
        kw: dict[str, Any] = {}
        for name in ("converge_radius_m", "collision_radius_m", "near_miss_m"):
            value = getattr(self.opt, name)
            if value is not None:
                kw[name] = value
        report = build_report(
            tracks,
            sc.formation,
            scenario=sc.name,
            mode="batch",
            seed=sc.seed,
            wall_time_s=wall_s,
            top_speed_mps=top_airspeed + math.hypot(*sc.wind_ned_mps),
            slot_frame=spec.slot_frame,
            setpoint_arrivals_s=arrivals,
            setpoint_period_s=1.0 / self.opt.rate_hz,
            guidance=spec.describe(),
            per_vehicle={u: {"guidance": spec.describe()} for u in sc.ids},
            **kw,
        )
        report["environment"] = {
            "wind_ned_mps": list(sc.wind_ned_mps),
            "turbulence": sc.turbulence,
            "gusts": sc.gusts,
        }
        report["transport"] = transport
        return report


def _merge(got: np.ndarray, new: PeerArrays, old: PeerArrays) -> PeerArrays:
    """The rows of ``new`` that arrived (``got``), the last ones of ``old`` elsewhere."""
    g1, g2 = got, got[:, None]
    return PeerArrays(
        pos=np.where(g2, new.pos, old.pos),
        vel=np.where(g2, new.vel, old.vel),
        q=np.where(g2, new.q, old.q),
        omega=np.where(g2, new.omega, old.omega),
        airspeed=np.where(g1, new.airspeed, old.airspeed),
        euler=np.where(g2, new.euler, old.euler),
    )


def _aged(s: PeerArrays, age_s: np.ndarray) -> PeerArrays:
    """States carried along their velocity by their receive age (`CompanionCore.
    _peer_kinematics`: at most the state timeout)."""
    if not np.any(age_s):
        return s
    return dataclasses.replace(s, pos=s.pos + s.vel * age_s[:, None])


def _rows(s: PeerArrays, idx: np.ndarray) -> PeerArrays:
    return PeerArrays(
        pos=s.pos[idx],
        vel=s.vel[idx],
        q=s.q[idx],
        omega=s.omega[idx],
        airspeed=s.airspeed[idx],
        euler=s.euler[idx],
    )
