"""`swarm-sim batch`: many formation flights at once, every aircraft of every run in one array.

`engine.InProcessRun` flies one run with one `SimVehicle` and one `CompanionCore` per UAV,
stepped one by one in Python. This engine flies R runs of a scenario together, on the same
code with the per-vehicle Python loop taken out:

- **Aircraft.** One `SimVehicle` is built per UAV and run (trim, mission, parameters and air
  exactly as `sim-autopilot` builds them); their arrays (state, actuators, autopilot memory,
  commands, path) are then stacked into one array per kind, and each vehicle keeps a view of
  its row. The autopilot and 6-DOF kernels (`autopilot.fleet_step_parallel`, both cores) step
  every row at once at 100 Hz. A leader's AUTO sequencing (`SimVehicle._mode_logic`) still runs
  per leader, writing into its rows, wherever it can change something (`_leaders_step`: a
  leader on a waypoint leg is checked in numpy until it nears the waypoint); mode changes go
  through the vehicles' own `arm` and `set_mode`.
- **Air.** Independent Dryden streams: one `Atmosphere` over all the vehicles of a run
  group, fed by each vehicle's own generator (the same streams as the vehicle alone). A
  shared field: each run's `TurbulenceField` modes, evaluated for every aircraft in one
  compiled kernel (`_field_gusts`). Wind, shear and density as in `SimVehicle.step`.
- **Companions.** Every follower of every run in one array: with pure pursuit and the stock
  controller in the compiled kernel `follow_kernel.follow_step`, otherwise in
  `swarm_companion.follow_batch.FollowerBatch` (the companion's guidance, law and controller
  in numpy array form). Both restate the daemon's float path and are checked against
  `CompanionCore` cycle by cycle in the tests. A follower's frontal UAV and slot come from the
  formation's hierarchy (`hierarchy.assignment`, all UAVs alive, fixed for the batch).
- **Transport.** As in `engine`: states published every companion cycle (50 Hz), quantised
  as GLOBAL_POSITION_INT sends them (here in local NED: 1 cm in position, 1 mm in height,
  1 cm/s in velocity), delivered ``latency_cycles`` cycles later, each lost on its way to
  each follower with probability ``loss``; a setpoint acts at once. A follower carries its
  frontal's last state along its velocity, sends nothing once it is older than the state
  timeout, and its autopilot leaves GUIDED on the GUIDED timeout.
  The engagement sequence is the cores': at t = 0 the leader is armed and put in AUTO; each
  follower is armed and put in GUIDED at its first cycle with its neighbours' states.

Every run's report has `metrics.build_report`'s fields, ``mode`` "batch" (plus ``transport``
and ``environment``, as the in-process report), measured while the runs fly by
`online.OnlineMetrics` at every companion cycle; tracks are kept only for plots, every
``rate_hz / track_hz``-th cycle. Each run is independent of the others in the batch: a run
gives the same report in a batch of 1 as of 100.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numba
import numpy as np

from swarm_companion.control import SetpointController
from swarm_companion.follow_batch import FollowerBatch, PeerArrays
from swarm_companion.guard import GuardState, SeparationGuard, guard_step, layer_share
from swarm_companion.guidance_config import GuidanceSpec
from swarm_companion.hierarchy import DEFAULT_STATE_TIMEOUT_S, assignment
from swarm_companion.state import Role

from .. import autopilot as ap
from ..atmosphere import Atmosphere, AtmosphereConfig, Turbulence, _scales
from ..dynamics import AUX_VA, E0, E3, PD, PN, P, R, U, W
from ..jit_cache import keep_fresh
from ..mission import MavCmd, items_from_plan
from ..modes import FlightMode
from ..params import ParamStore
from ..turbulence_field import _LEVEL_INDEX, _unit_at
from ..vehicle import SimVehicle
from . import follow_kernel
from .engine import (
    DEFAULT_RATE_HZ,
    PeerNoise,
    environment,
    report_radii,
    vehicle_config,
)
from .metrics import Tracks
from .online import OnlineMetrics, RunPlan, Window
from .scenario import Scenario, top_speed_mps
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
    # every follower's controller (None: the stock one with its guidance's [guidance.throttle])
    controller: SetpointController | None = None
    # each published state is lost on its way to each follower with this probability
    loss: float = 0.0
    # the followers' cycle compiled (`follow_kernel`) where it applies (pure pursuit and the
    # stock controller); False: the companion's numpy array code (`FollowerBatch`) always
    compiled: bool = True
    # tracks kept for plots (`BatchRun.tracks`) at this rate, a divisor of rate_hz; 0: none
    track_hz: float = 5.0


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


@numba.njit(cache=True, parallel=True)
def _publish(x: np.ndarray, aux: np.ndarray, out: np.ndarray, vel: np.ndarray) -> None:
    """Every vehicle's state as published, in `follow_kernel` rows (quantised as
    GLOBAL_POSITION_INT: 1 cm, 1 mm in height, 1 cm/s), and its true NED velocity ``vel``."""
    for i in numba.prange(x.shape[0]):
        e0, e1, e2, e3 = x[i, E0], x[i, E0 + 1], x[i, E0 + 2], x[i, E3]
        u, v, w = x[i, U], x[i, U + 1], x[i, W]
        vn = (
            (e1 * e1 + e0 * e0 - e2 * e2 - e3 * e3) * u
            + 2 * (e1 * e2 - e3 * e0) * v
            + 2 * (e1 * e3 + e2 * e0) * w
        )
        ve = (
            2 * (e1 * e2 + e3 * e0) * u
            + (e2 * e2 + e0 * e0 - e1 * e1 - e3 * e3) * v
            + 2 * (e2 * e3 - e1 * e0) * w
        )
        vd = (
            2 * (e1 * e3 - e2 * e0) * u
            + 2 * (e2 * e3 + e1 * e0) * v
            + (e3 * e3 + e0 * e0 - e1 * e1 - e2 * e2) * w
        )
        vel[i, 0], vel[i, 1], vel[i, 2] = vn, ve, vd
        out[i, 0] = np.rint(x[i, PN] * 100.0) / 100.0
        out[i, 1] = np.rint(x[i, PN + 1] * 100.0) / 100.0
        out[i, 2] = np.rint(x[i, PD] * 1000.0) / 1000.0
        out[i, 3] = np.rint(vn * 100.0) / 100.0
        out[i, 4] = np.rint(ve * 100.0) / 100.0
        out[i, 5] = np.rint(vd * 100.0) / 100.0
        out[i, 6], out[i, 7], out[i, 8], out[i, 9] = e0, e1, e2, e3
        out[i, 10], out[i, 11], out[i, 12] = x[i, P], x[i, P + 1], x[i, R]
        out[i, 13] = aux[i, AUX_VA]
        out[i, 14] = math.atan2(2.0 * (e0 * e1 + e2 * e3), e0 * e0 + e3 * e3 - e1 * e1 - e2 * e2)
        out[i, 15] = math.asin(min(max(2.0 * (e0 * e2 - e1 * e3), -1.0), 1.0))
        out[i, 16] = math.atan2(2.0 * (e0 * e3 + e1 * e2), e0 * e0 + e1 * e1 - e2 * e2 - e3 * e3)


@numba.njit(cache=True)
def _write_commands(
    cmd: np.ndarray,
    rows: np.ndarray,
    active: np.ndarray,
    roll: np.ndarray,
    pitch: np.ndarray,
    thrust: np.ndarray,
    rates: np.ndarray,
    bank_limit: np.ndarray,
    ok: np.ndarray,
) -> int:
    """The ``active`` followers' setpoints into their autopilots: `SimVehicle.
    set_attitude_target`'s checks (finite angles, thrust < 0 (none) or <= 1, body rates NaN
    (none) or finite within 10 rad/s), then `_guided_logic`'s command (``ok``: the taken
    ones); returns how many active followers' setpoints were refused."""
    refused = 0
    for k in range(rows.shape[0]):
        good = math.isfinite(roll[k]) and math.isfinite(pitch[k]) and thrust[k] <= 1.0
        if not math.isnan(rates[k, 0]):
            for j in range(3):
                if not (math.isfinite(rates[k, j]) and abs(rates[k, j]) <= 10.0):
                    good = False
        if active[k] and not good:
            refused += 1
        ok[k] = good and active[k]
        if not ok[k]:
            continue
        c = cmd[rows[k]]
        c[ap.C_KIND] = ap.KIND_ATTITUDE
        c[ap.C_BANK_LIMIT] = bank_limit[k]
        c[ap.C_ROLL] = roll[k]
        c[ap.C_PITCH] = pitch[k]
        c[ap.C_RATE_MODE] = 0.0
        if math.isnan(rates[k, 0]):
            c[ap.C_ROLL_RATE] = 0.0
            c[ap.C_PITCH_RATE] = 0.0
        else:
            c[ap.C_ROLL_RATE] = rates[k, 0]
            c[ap.C_PITCH_RATE] = rates[k, 1]
        c[ap.C_THRUST] = thrust[k]
    return refused


@dataclass
class _AirGroup:
    """Vehicles (``idx``) that share one `Atmosphere` (their air's configuration)."""

    idx: np.ndarray
    atm: Atmosphere
    field: bool  # gusts from the runs' shared fields, not the streams


class BatchRun:
    """R runs flown together; `run()` returns their reports, in the order of ``scenarios``,
    and keeps their `tracks` (at ``BatchOptions.track_hz``; none at 0) and, given a
    ``window`` (`online.Window`), each run's `window_figures` (per follower).

    Every scenario must have the same UAV ids (the runs of one study: starts, seeds, air,
    tracking mode, guidance and autopilot parameters may differ) and, unless ``duration_s``
    is given, the same duration. Per run, optionally: ``guidance_per_uav``, a ``[guidance]`` table per UAV laid
    over the formation's (as `engine.EngineOptions.guidance_per_uav`), and ``peer_noise``,
    the followers' measurement errors (`engine.PeerNoise`, drawn per delivered state from the
    run's own ``default_rng(seed)``: each cycle, follower by follower, four variates for its
    frontal UAV's state and, where the acting leader is another UAV, four for the leader's;
    for a pair, the in-process engine's draws). Followers that fly different guidance need
    the compiled path (`follow_kernel`)."""

    # the stacked per-vehicle arrays (rows in vehicle order; each `SimVehicle` views its row)
    _x: np.ndarray
    _act: np.ndarray
    _act_cmd: np.ndarray
    _ap: np.ndarray
    _cmd: np.ndarray
    _path: np.ndarray
    _work: np.ndarray
    _aux: np.ndarray
    _gains: np.ndarray  # each vehicle's autopilot gains and limits (its scenario's parameters)

    def __init__(
        self,
        scenarios: Sequence[Scenario],
        options: BatchOptions | None = None,
        *,
        guidance_per_uav: Sequence[Mapping[int, Mapping[str, Any]]] | None = None,
        peer_noise: Sequence[PeerNoise | None] | None = None,
        window: Window | None = None,
    ) -> None:
        if not scenarios:
            raise ValueError("BatchRun: no scenarios")
        self.opt = opt = options or BatchOptions()
        if not (math.isfinite(opt.rate_hz) and 1.0 <= opt.rate_hz <= 100.0):
            raise ValueError(f"rate_hz must be within 1..100, got {opt.rate_hz}")
        if opt.latency_cycles < 0:
            raise ValueError(f"latency_cycles must be >= 0, got {opt.latency_cycles}")
        if not (math.isfinite(opt.loss) and 0.0 <= opt.loss <= 1.0):
            raise ValueError(f"loss must be within 0..1, got {opt.loss}")
        stride = opt.rate_hz / opt.track_hz if opt.track_hz > 0 else 1.0
        if not (opt.track_hz == 0 or (opt.track_hz > 0 and abs(stride - round(stride)) < 1e-9)):
            raise ValueError(
                f"track_hz must be 0 or divide rate_hz ({opt.rate_hz:g}), got {opt.track_hz}"
            )
        self._track_stride = round(stride) if opt.track_hz > 0 else 0
        self.window = window
        self.scenarios = list(scenarios)
        first = self.scenarios[0]
        self.ids = first.ids
        for sc in self.scenarios[1:]:
            if sc.ids != self.ids:
                raise ValueError(f"BatchRun: UAV ids {sc.ids} of {sc.name} differ from {self.ids}")
        for what, given in (("guidance_per_uav", guidance_per_uav), ("peer_noise", peer_noise)):
            if given is not None and len(given) != len(self.scenarios):
                raise ValueError(
                    f"BatchRun: {what} has {len(given)} entries for {len(self.scenarios)} runs"
                )
        # every UAV's guidance: the formation's with its run's table for it laid over
        overrides = guidance_per_uav or [{}] * len(self.scenarios)
        self._specs = [
            {
                uid: sc.formation.guidance.merged(ovr.get(uid, {}), f"[guidance] of UAV {uid}")
                for uid in sc.ids
            }
            for sc, ovr in zip(self.scenarios, overrides, strict=True)
        ]
        self._noise = list(peer_noise) if peer_noise is not None else [None] * len(scenarios)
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
                p.update(sc.params_for(uid))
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
        for name in ("_x", "_act", "_act_cmd", "_ap", "_cmd", "_path", "_work", "_aux", "_gains"):
            stacked = np.concatenate([getattr(v, name) for v in vs])
            setattr(self, name, stacked)
            for i, v in enumerate(vs):
                setattr(v, name, stacked[i : i + 1])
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
        places = []  # each follower's frontal UAV's place in the leader's frame
        for r, sc in enumerate(self.scenarios):
            a = assignment(sc.formation, sc.ids)
            order = list(a.uavs)
            place_of = a.positions_leader_frd_m()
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
                places.append(place_of[ua.frontal_id])
                ranks.append(order.index(uid))
                far.append(ua.frontal_id != a.leader_id)
        if len(leaders) != self.n_runs:
            raise ValueError("BatchRun: every run must have exactly one leader")
        self._leaders = np.array(leaders, dtype=np.int64)
        self._lp_python = np.ones(len(leaders), dtype=bool)
        self._lp_wp = np.zeros(len(leaders), dtype=bool)
        self._lp_target = np.zeros((len(leaders), 2))
        self._lp_radius = np.zeros(len(leaders))
        # the leaders' modes as `_leaders_step` last saw them (only Python changes them)
        self._leader_modes = np.array([int(vs[i].mode) for i in leaders], dtype=np.int16)
        self._followers = np.array(followers, dtype=np.int64)
        self._frontal = np.array(frontal, dtype=np.int64)
        self._leader_of = np.array(leader_of, dtype=np.int64)
        self._offsets = np.array(offsets, dtype=np.float64).reshape(-1, 3)
        self._far = np.array(far, dtype=bool)
        self._places = np.array(places, dtype=np.float64).reshape(-1, 3)
        self._bank_limit = np.array([math.radians(vs[i].params["LIM_ROLL_DEG"]) for i in followers])
        self._ranks = np.array(ranks, dtype=np.float64)
        self._layer_ranks = self._ranks  # the ranks the join layers are flown at this cycle
        # each follower's guidance (one config object per distinct choice)
        specs = [self._specs[i // n_uav][self.ids[i % n_uav]] for i in followers]
        configs = {spec: spec.config() for spec in dict.fromkeys(specs)}

        # each choice's controller: the options' for every follower, or its own throttle gains
        def controller_of(spec: GuidanceSpec) -> SetpointController:
            return opt.controller if opt.controller is not None else spec.controller()

        controllers = {spec: controller_of(spec) for spec in configs}
        self._kernel_p: np.ndarray | None = None
        if opt.compiled and all(
            follow_kernel.supports(g, controllers[spec]) for spec, g in configs.items()
        ):
            rows = {spec: follow_kernel.pack(g, controllers[spec]) for spec, g in configs.items()}
            self._kernel_p = np.array([rows[spec] for spec in specs]).reshape(
                -1, follow_kernel.P_COLS
            )
            self._kernel_mem = np.zeros((len(followers), follow_kernel.MEM_COLS))
            self._kernel_out = np.zeros((len(followers), follow_kernel.OUT_COLS))
        elif len(configs) > 1:
            raise ValueError(
                "BatchRun: followers flying different guidance need the compiled path "
                "(the float laws and the stock controller, BatchOptions.compiled)"
            )
        # the separation guard: on per follower; every follower that flies it, one setting
        guards = {configs[spec].guard for spec in specs}
        on_guards = {g for g in guards if g.enabled}
        if len(on_guards) > 1:
            raise ValueError("BatchRun: followers fly different separation-guard settings")
        self._guard = next(iter(on_guards)) if on_guards else SeparationGuard()
        self._guard_on = np.array([configs[spec].guard.enabled for spec in specs], dtype=bool)
        vehicle_rank = np.zeros(n)
        vehicle_rank[self._followers] = self._ranks
        run_of_f = self._followers // n_uav
        self._guard_peers = np.array(
            [
                [r * n_uav + j for j in range(n_uav) if r * n_uav + j != i]
                for i, r in zip(self._followers, run_of_f, strict=True)
            ],
            dtype=np.int64,
        ).reshape(len(followers), n_uav - 1)
        self._guard_peer_rank = vehicle_rank[self._guard_peers]
        self._run_of_follower = run_of_f
        self._guard_state = GuardState.zeros(len(followers))
        self.guard_yields = np.zeros(self.n_runs, dtype=np.int64)  # per run: yields begun
        self.guard_yield_s = np.zeros(self.n_runs)  # ... and follower-seconds spent yielding
        guidance = next(iter(configs.values())) if configs else first.formation.guidance.config()
        controller = (
            next(iter(controllers.values()))
            if controllers
            else controller_of(first.formation.guidance)
        )
        self.companions = FollowerBatch(guidance, controller, self._ranks, self._far, self._places)
        self.compiled = self._kernel_p is not None
        # measurement noise: per follower its run's SDs, per noisy run its generator
        # rows of a cycle's variates: per noisy run, its followers' frontal and leader draws
        per_run = len(followers) // self.n_runs
        f_row, l_row, start = [], [], 0
        self._noise_rows: list[tuple[int, int, PeerNoise]] = []  # (first row, rows, noise)
        for r in range(self.n_runs):
            lo = start
            for k in range(r * per_run, (r + 1) * per_run):
                f_row.append(start)
                l_row.append(start + 1 if far[k] else start)
                start += 2 if far[k] else 1
            nz = self._noise[r]
            if nz is not None:
                self._noise_rows.append((lo, start - lo, nz))
        self._noise_f = np.array(f_row, dtype=np.int64)
        self._noise_l = np.array(l_row, dtype=np.int64)
        self._noise_n = start
        self._noise_range_sd = np.array(
            [(nz.distance_sd if (nz := self._noise[i // n_uav]) else 0.0) for i in followers]
        )
        self._noise_pos_sd = np.array(
            [(nz.position_sd_m if (nz := self._noise[i // n_uav]) else 0.0) for i in followers]
        )
        self.tracks: list[Tracks] = []
        self.window_figures: list[dict[int, dict[str, float]]] = []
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

    def _states(self) -> tuple[np.ndarray, np.ndarray]:
        """Every vehicle's published state (`follow_kernel` rows) and its true NED velocity."""
        n = self._x.shape[0]
        out = np.empty((n, follow_kernel.STATE_COLS))
        vel = np.empty((n, 3))
        _publish(self._x, self._aux, out, vel)
        return out, vel

    def _leader_plan(self, k: int) -> None:
        """Leader ``k``'s current item as the fast path needs it (`_leaders_step`): whether
        its per-step logic can be skipped until a waypoint is reached, and that waypoint."""
        v = self.vehicles[int(self._leaders[k])]
        self._lp_python[k] = True
        if v.mode != FlightMode.AUTO:
            self._lp_python[k] = False  # CRUISE, LOITER, RTL: nothing to sequence per step
            self._lp_wp[k] = False
            return
        if v._auto.complete or v.mission_current >= len(v._mission):
            self._lp_python[k] = self._lp_wp[k] = False
            return
        it = v._mission[v.mission_current]
        tgt = v._targets.get(it.seq)
        if tgt is None or it.command == MavCmd.NAV_LOITER_UNLIM:
            self._lp_python[k] = self._lp_wp[k] = False  # `_auto_logic` returns at once
            return
        if it.command == MavCmd.NAV_WAYPOINT:
            self._lp_python[k] = False
            self._lp_wp[k] = True
            self._lp_target[k] = (tgt.n_m, tgt.e_m)
            self._lp_radius[k] = it.param2 if it.param2 > 0 else v.params["WP_RADIUS_M"]
            return
        self._lp_wp[k] = False  # a loiter counting turns or time: every step in Python

    def _leaders_step(self, t_s: float) -> None:
        """The leaders' `SimVehicle._mode_logic` for this step, run in Python only where it
        can change something: a leader on a waypoint leg is checked here (the same test,
        with a margin of 1e-9, so that Python decides every case at the edge)."""
        lx = self._x[self._leaders]
        dn = lx[:, PN] - self._lp_target[:, 0]
        de = lx[:, PN + 1] - self._lp_target[:, 1]
        path = self._path[self._leaders]
        near = (np.hypot(dn, de) <= self._lp_radius + 1e-9) | (
            dn * path[:, ap.PA_QN] + de * path[:, ap.PA_QE] > -1e-9
        )
        for k in np.flatnonzero(self._lp_python | (self._lp_wp & near)):
            v = self.vehicles[int(self._leaders[k])]
            v.time_s = t_s
            before = (v.mission_current, v.mode, v.airspeed_target_mps)
            v._mode_logic()
            self._leader_modes[k] = int(v.mode)
            self._leader_plan(int(k))
            if (v.mission_current, v.mode, v.airspeed_target_mps) != before:
                # `_mode_logic` sets the airspeed command before it sequences: the next
                # step's call passes on a new target, as in `SimVehicle.step`
                self._lp_python[k] = True

    def _engage(self, v: SimVehicle, mode: FlightMode) -> None:
        """A mode wish as the daemon's mode worker acts on it (`engine.apply_wish`)."""
        if v.mode == mode:
            return
        if not v.armed:
            v.arm(True)
        if not v.set_mode(mode) and mode is FlightMode.AUTO:
            v.set_mode(FlightMode.CRUISE)

    def _follow(
        self,
        own: np.ndarray,
        frontal: np.ndarray,
        leader: np.ndarray,
        dt_s: float,
        active: np.ndarray,
        leader_ok: np.ndarray,
        offsets: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Every follower's cycle on state rows, to its slot ``offsets`` (B, 3): (roll,
        pitch, thrust (< 0: none), body rates (NaN: none))."""
        b = own.shape[0]
        if self._kernel_p is None:
            self.companions.ranks = self._layer_ranks
            out = self.companions.step(
                _peers(own),
                _peers(frontal),
                _peers(leader),
                offsets,
                dt_s,
                active=active,
                leader_ok=leader_ok,
            )
            sp = out.setpoint
            thrust = np.full(b, -1.0) if sp.thrust is None else sp.thrust
            rates = np.full((b, 3), np.nan) if sp.body_rates_radps is None else sp.body_rates_radps
            return sp.roll_rad, sp.pitch_rad, thrust, rates
        o = self._kernel_out
        follow_kernel.follow_step(
            self._kernel_p,
            own,
            frontal,
            leader,
            offsets,
            self._layer_ranks,
            self._far,
            active,
            leader_ok,
            self._places,
            dt_s,
            self._kernel_mem,
            o,
        )
        return o[:, 0], o[:, 1], o[:, 2], o[:, 3:6]

    def _guarded(
        self, t_s: float, states: np.ndarray, delivered: np.ndarray, dt_s: float
    ) -> np.ndarray:
        """The followers' slot offsets with the separation guard's yields (`swarm_companion.
        guard`): each follower against every other UAV of its run, as last delivered."""
        own = states[self._followers]
        peers = delivered[self._guard_peers]
        st = self._guard_state
        out = guard_step(
            self._guard,
            st,
            t_s,
            dt_s,
            own[:, 0:3],
            own[:, 3:6],
            self._ranks,
            peers[..., 0:3],
            peers[..., 3:6],
            self._guard_peer_rank,
            np.ones(self._guard_peers.shape, dtype=bool),
            enabled=self._guard_on,
        )
        np.add.at(self.guard_yields, self._run_of_follower[out.started], 1)
        np.add.at(self.guard_yield_s, self._run_of_follower[out.yielding], dt_s)
        offsets = self._offsets.copy()
        offsets[:, 2] += out.offset_down_m
        # a follower yielding down gives up its join layer as far as it yields
        # (`swarm_companion.guard.layer_share`): the layer would lift it back up
        self._layer_ranks = self._ranks * layer_share(self._guard, out.offset_down_m)
        return offsets

    def _command(
        self,
        sp: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
        active: np.ndarray,
    ) -> np.ndarray:
        """The ``active`` followers' setpoints into their autopilots (`SimVehicle.
        set_attitude_target`'s checks, then `_guided_logic`'s command); which were taken."""
        roll, pitch, thrust, rates = sp
        ok = np.empty(len(active), dtype=bool)
        self.rejected_setpoints += _write_commands(
            self._cmd, self._followers, active, roll, pitch, thrust, rates, self._bank_limit, ok
        )
        return ok

    def run(self) -> list[dict[str, Any]]:
        opt = self.opt
        vs = self.vehicles
        n = len(vs)
        n_cycles = math.floor(self.duration_s * opt.rate_hz + 1e-9) + 1
        if n_cycles < 2:
            raise ValueError(
                f"BatchRun: a duration of {self.duration_s:g} s is under one companion cycle "
                f"({1.0 / opt.rate_hz:g} s)"
            )
        dt_cycle = 1.0 / opt.rate_hz
        n_uav = len(self.ids)
        metrics = OnlineMetrics(
            [
                RunPlan(
                    sc.formation,
                    tuple(range(r * n_uav, (r + 1) * n_uav)),
                    self.ids,
                    sc.formation.guidance.slot_frame,
                    top_speed_mps(sc),
                )
                for r, sc in enumerate(self.scenarios)
            ],
            n,
            setpoint_period_s=dt_cycle,
            window=self.window,
            **report_radii(opt),
        )
        self.metrics = metrics
        # the tracks kept for plots, every `stride`-th cycle, cycle-major
        stride = self._track_stride
        n_keep = (n_cycles - 1) // stride + 1 if stride else 0
        pos_log = np.empty((n_keep, n, 3))
        vel_log = np.empty((n_keep, n, 3))
        eul_log = np.empty((n_keep, n, 3))
        va_log = np.empty((n_keep, n))
        mode_log = np.empty((n_keep, n), dtype=np.int16)
        modes = np.array([int(v.mode) for v in vs], dtype=np.int16)
        got_rows = np.zeros(n, dtype=bool)
        leaders = [vs[i] for i in self._leaders]
        queue: deque[np.ndarray] = deque()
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
        noise_rngs = [(lo, n, np.random.default_rng(nz.seed)) for lo, n, nz in self._noise_rows]
        noise_z = np.zeros((self._noise_n, 4))
        last_f: np.ndarray | None = None
        last_l: np.ndarray | None = None
        rx_f = np.full(b, -np.inf)
        rx_l = np.full(b, -np.inf)
        self.frontal_states_received = np.zeros(b, dtype=np.int64)
        self.deliveries = 0
        failed = np.zeros(b, dtype=bool)  # left GUIDED on its setpoint timeout
        every = np.ones(b, dtype=bool)
        last_sp = np.full(b, np.inf)
        guided_timeout = np.array([vs[i].params["GUIDED_TIMEOUT_S"] for i in self._followers])
        kernel = ap.fleet_step_parallel if n >= ap.PARALLEL_MIN_N else ap.fleet_step
        guarding = bool(self._guard_on.any())
        t_phys = 0.0
        wall0 = time.perf_counter()
        bar = progress_bar(self.duration_s, opt.progress, f"batch of {self.n_runs} runs")
        try:
            for cycle in range(n_cycles):
                if cycle:
                    for _ in range(self._steps_per_cycle):
                        self._leaders_step(t_phys)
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
                states, true_vel = self._states()
                queue.append(states)
                delivered = queue.popleft() if len(queue) > opt.latency_cycles else None
                if cycle == 0:
                    for j, v in enumerate(leaders):
                        v.time_s = t_phys
                        self._engage(v, FlightMode.AUTO)
                        self._leader_plan(j)
                        self._leader_modes[j] = int(v.mode)
                if delivered is not None:
                    fr = delivered[self._frontal]
                    ld = delivered[self._leader_of]
                    if noise_rngs:
                        for lo, n_rows, g in noise_rngs:
                            noise_z[lo : lo + n_rows] = g.standard_normal((n_rows, 4))
                        own_pos = states[self._followers, 0:3]
                        fr_m = self._measured(fr, own_pos, noise_z[self._noise_f])
                        ld = np.where(
                            self._far[:, None],
                            self._measured(ld, own_pos, noise_z[self._noise_l]),
                            fr_m,
                        )
                        fr = fr_m
                    if loss_rngs:  # two draws per follower and cycle, whatever the options
                        draws = np.concatenate([g.random((per_run, 2)) for g in loss_rngs])
                        got_f = draws[:, 0] >= opt.loss
                        got_l = np.where(self._far, draws[:, 1] >= opt.loss, got_f)
                        last_f = fr if last_f is None else _merge(got_f, fr, last_f)
                        last_l = ld if last_l is None else _merge(got_l, ld, last_l)
                        rx_f = np.where(got_f, t, rx_f)
                        rx_l = np.where(got_l, t, rx_l)
                    else:  # every state arrives: the last ones are this cycle's, of age 0
                        got_f = got_l = every
                        last_f, last_l = fr, ld
                        rx_f.fill(t)
                        rx_l.fill(t)
                    self.deliveries += 1
                    self.frontal_states_received += got_f
                    joining = got_f & ~engaged & ~failed
                    for k in np.flatnonzero(joining):  # it hears its frontal UAV
                        i = self._followers[k]
                        vs[i].time_s = t_phys
                        self._engage(vs[i], FlightMode.GUIDED)
                        modes[i] = int(vs[i].mode)
                    last_sp = np.where(joining, t, last_sp)
                    engaged |= joining
                    if loss_rngs:
                        age_f, age_l = t - rx_f, t - rx_l
                        active = engaged & (age_f <= timeout)
                        aged_f = _aged(last_f, np.clip(age_f, 0.0, timeout))
                        aged_l = _aged(last_l, np.clip(age_l, 0.0, timeout))
                        leader_ok = age_l <= timeout
                    else:
                        active, aged_f, aged_l, leader_ok = engaged.copy(), last_f, last_l, every
                    offsets = self._offsets
                    if guarding:
                        offsets = self._guarded(t, states, delivered, dt_cycle)
                    sp = self._follow(
                        states[self._followers],
                        aged_f,
                        aged_l,
                        dt_cycle,
                        active,
                        leader_ok,
                        offsets,
                    )
                    sent = self._command(sp, active)
                    got_rows[self._followers] = sent
                    last_sp = np.where(sent, t, last_sp)
                    # the autopilot's GUIDED timeout (checked per cycle here, per step there)
                    for k in np.flatnonzero(engaged & (t - last_sp > guided_timeout)):
                        v = vs[self._followers[k]]
                        v.time_s = t_phys
                        if v.mode == FlightMode.GUIDED:
                            v.guided_lost()
                        modes[self._followers[k]] = int(v.mode)
                        failed[k] = True
                        engaged[k] = False  # the core sees its autopilot leave GUIDED
                modes[self._leaders] = self._leader_modes
                pos = self._x[:, PN : PD + 1]
                metrics.update(t, pos, true_vel, states[:, 14:17], modes, got_rows)
                got_rows.fill(False)
                if stride and cycle % stride == 0:
                    c = cycle // stride
                    pos_log[c] = pos
                    vel_log[c] = true_vel
                    eul_log[c] = states[:, 14:17]
                    va_log[c] = states[:, 13]
                    mode_log[c] = modes
                if bar is not None and cycle % int(opt.rate_hz) == 0:
                    bar.update(1.0 if cycle else 0.0)
        finally:
            if bar is not None:
                bar.close()
        wall = time.perf_counter() - wall0
        self.wall_time_s = wall
        self.aircraft_steps = n * (n_cycles - 1) * self._steps_per_cycle
        t_keep = np.arange(n_keep) * (stride * dt_cycle)
        follower_pos = {int(i): k for k, i in enumerate(self._followers)}
        reports = []
        for r, sc in enumerate(self.scenarios):
            sl = slice(r * n_uav, (r + 1) * n_uav)
            if stride:
                self.tracks.append(
                    self._kept(sl, t_keep, pos_log, vel_log, eul_log, va_log, mode_log)
                )
            if self.window is not None:
                self.window_figures.append(metrics.window_figures(r))
            heard = {
                str(uid): int(self.frontal_states_received[follower_pos[r * n_uav + j]])
                for j, uid in enumerate(self.ids)
                if r * n_uav + j in follower_pos
            }
            nz = self._noise[r]
            report = metrics.report(
                r,
                scenario=sc.name,
                mode="batch",
                seed=sc.seed,
                wall_time_s=wall / self.n_runs,
                guidance=sc.formation.guidance.describe(),
                per_vehicle={
                    uid: {"guidance": spec.describe()} for uid, spec in self._specs[r].items()
                },
            )
            report["environment"] = environment(sc)
            g_on = bool(self._guard_on[self._run_of_follower == r].any())
            report["guard"] = {
                "enabled": g_on,
                "yields": int(self.guard_yields[r]),
                "yield_s": round(float(self.guard_yield_s[r]), 3),
            }
            report["transport"] = {
                "latency_cycles": opt.latency_cycles,
                "loss": opt.loss,
                "states_delivered": self.deliveries,
                "frontal_states_received": heard,
                "peer_noise": None
                if nz is None
                else {
                    "distance_sd": nz.distance_sd,
                    "position_sd_m": nz.position_sd_m,
                    "seed": nz.seed,
                },
            }
            reports.append(report)
        return reports

    def _kept(
        self,
        sl: slice,
        t_s: np.ndarray,
        pos_log: np.ndarray,
        vel_log: np.ndarray,
        eul_log: np.ndarray,
        va_log: np.ndarray,
        mode_log: np.ndarray,
    ) -> Tracks:
        """One run's kept tracks (vehicles ``sl`` of the cycle-major logs)."""
        euler = np.unwrap(np.ascontiguousarray(eul_log[:, sl].transpose(1, 0, 2)), axis=1)
        return Tracks(
            ids=self.ids,
            t_s=t_s,
            pos_ned_m=np.ascontiguousarray(pos_log[:, sl].transpose(1, 0, 2)),
            vel_ned_mps=np.ascontiguousarray(vel_log[:, sl].transpose(1, 0, 2)),
            yaw_rad=euler[:, :, 2],
            airspeed_mps=np.ascontiguousarray(va_log[:, sl].T),
            mode=np.ascontiguousarray(mode_log[:, sl].T, np.int64),
            roll_rad=euler[:, :, 0],
            pitch_rad=euler[:, :, 1],
        )

    def _measured(self, s: np.ndarray, own_pos: np.ndarray, z: np.ndarray) -> np.ndarray:
        """State rows as the followers measure them (`engine.perturbed_los` from each one's
        own position ``own_pos`` (B, 3), with variates ``z`` (B, 4))."""
        out = s.copy()
        k = 1.0 + self._noise_range_sd * z[:, 0]
        out[:, 0:3] = (
            own_pos + (s[:, 0:3] - own_pos) * k[:, None] + self._noise_pos_sd[:, None] * z[:, 1:4]
        )
        return out


def _merge(got: np.ndarray, new: np.ndarray, old: np.ndarray) -> np.ndarray:
    """The state rows of ``new`` that arrived (``got``), the last ones of ``old`` elsewhere."""
    if got.all():
        return new
    return np.where(got[:, None], new, old)


def _aged(s: np.ndarray, age_s: np.ndarray) -> np.ndarray:
    """State rows carried along their velocity by their receive age (`CompanionCore.
    _peer_kinematics`: at most the state timeout)."""
    if not np.any(age_s):
        return s
    out = s.copy()
    out[:, 0:3] += s[:, 3:6] * age_s[:, None]
    return out


def _peers(s: np.ndarray) -> PeerArrays:
    """State rows as `PeerArrays` (views)."""
    return PeerArrays(
        pos=s[:, 0:3],
        vel=s[:, 3:6],
        q=s[:, 6:10],
        omega=s[:, 10:13],
        airspeed=s[:, 13],
        euler=s[:, 14:17],
    )


keep_fresh(globals())  # `jit_cache`: recompile when a source this module imports changed
