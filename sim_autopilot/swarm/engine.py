"""`swarm-sim run`: a formation flight in one process, on the companions' own decision code.

The SITL harness (`sitl.py`) proves the product: real processes, MAVLink and Zenoh. This engine
answers the questions that need many flights (a guidance change judged in turbulence, a map of
the wind and turbulence in which the V holds): the same `SimVehicle` (6-DOF model, atmosphere,
autopilot and its mode logic) and the same `CompanionCore` (hierarchy, guidance, control) that
`sim-autopilot` and `swarm-companion` run, joined by function calls instead of sockets.

What stands in for the wire, per companion cycle (``rate_hz``, 50 Hz as the daemons):
- every autopilot's state becomes the `VehicleState` its companion would publish (lat/lon at
  the 1e-7 degree and the velocity at the cm/s of GLOBAL_POSITION_INT), delivered to every
  core ``latency_cycles`` cycles later (one cycle by default: the daemons' state is at least
  one stream period old when it is used);
- each core's `Decision` acts at once: a mode wish becomes arm + mode change (what the
  daemon's mode worker asks over MAVLink), a setpoint becomes the SET_ATTITUDE_TARGET fields
  handed to `SimVehicle.set_attitude_target`.
The autopilots step at their own 100 Hz between cycles. START is given at t = 0 (the SITL run
flies a few seconds in CRUISE before it; the report's clock starts at START in both).

The report is the SITL report (`metrics.build_report`), ``mode`` "inprocess".

Faults (`faults.py`: the scenario's ``[[fault]]`` tables and `EngineOptions.faults`) are
injected as the SITL harness does to processes, at the first cycle at or after their time: a
UAV killed stops (its vehicle is no longer stepped and is dead in the tracks from then) and
its core with it; a companion killed stops its core alone, so its autopilot falls back when
the setpoints stop; a restarted companion is a new core, with no START (it joins a swarm
that is flying); a frozen one is not stepped and publishes nothing, then resumes; a
partitioned one neither sends nor receives states. A core that ends takes its liveliness
token with it (every other core is told at once); a frozen or partitioned one does not. The
autopilots get the SITL harness's failsafe settings (`sitl.failsafe_params`). With faults, the
cores' events go into the report's ``events`` as in SITL.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np

from swarm_companion.companion import CompanionCore, Decision, OwnSample
from swarm_companion.control import SetpointController
from swarm_companion.escape import GuidedEscape, escape_point
from swarm_companion.frames import GeoOrigin
from swarm_companion.modes import WISH_TO_MODE
from swarm_companion.state import Role, VehicleState

from ..mission import items_from_plan
from ..modes import FlightMode
from ..params import ParamStore
from ..vehicle import SimVehicle, VehicleConfig, VehicleSnapshot
from .faults import Fault, check_faults, core_event
from .metrics import Tracks, build_report
from .scenario import Scenario, top_speed_mps
from .sitl import failsafe_params, progress_bar, promoted_at

DEFAULT_RATE_HZ = 50.0
"""The companions' cycle rate (the daemon's default `--rate-hz`)."""


@dataclass(frozen=True)
class EngineOptions:
    duration_s: float | None = None  # default: the scenario's
    rate_hz: float = DEFAULT_RATE_HZ
    latency_cycles: int = 1  # state delivery delay, companion cycles
    converge_radius_m: float | None = None  # default: the report's (5 m)
    collision_radius_m: float | None = None  # default: the report's (3 m)
    near_miss_m: float | None = None  # default: the report's (10 m)
    progress: bool = False
    # every companion's setpoint controller, for studies (None: as the daemon, the stock one
    # with the [guidance.throttle] gains of each companion's guidance)
    controller: SetpointController | None = None
    # per UAV, a [guidance] table laid over the formation's (the companion's own overrides)
    guidance_per_uav: Mapping[int, Mapping[str, Any]] = field(default_factory=dict)
    # what the followers measure of their peers (None: the states as sent)
    peer_noise: PeerNoise | None = None
    # faults injected besides the scenario's own (`faults.py`)
    faults: tuple[Fault, ...] = ()


@dataclass(frozen=True)
class PeerNoise:
    """Measurement errors on the peer states a follower receives, drawn per delivered state.

    The paper's Tables 2 and 3 put noise on what a follower senses of its frontal UAV (a
    camera's range and bearing). Here the error is laid on each peer state as it reaches a
    follower, relative to the follower's own reported position, so every law meets the same
    error: the measured line of sight is R·(1 + ``distance_sd``·z₀) + ``position_sd_m``·(z₁,
    z₂, z₃) with R the true one (NED, m) and z ~ N(0, 1) drawn from ``default_rng(seed)``;
    four variates per state and receiver whatever the SDs, so one option does not reshuffle
    the other. `perturbed_los` is the formula.
    """

    distance_sd: float = 0.0  # relative SD of the measured range (0.1: 10 %)
    position_sd_m: float = 0.0  # SD of the error on each NED axis of the position, m
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("distance_sd", "position_sd_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"PeerNoise.{name} must be finite and >= 0, got {v!r}")


def perturbed_los(
    los_ned_m: tuple[float, float, float], z: np.ndarray, noise: PeerNoise
) -> tuple[float, float, float]:
    """The measured line of sight (NED, m) for the true one and four N(0, 1) variates ``z``:
    the range scaled by 1 + distance_sd·z[0], then position_sd_m·z[1:4] added."""
    k = 1.0 + noise.distance_sd * float(z[0])
    s = noise.position_sd_m
    return (
        los_ned_m[0] * k + s * float(z[1]),
        los_ned_m[1] * k + s * float(z[2]),
        los_ned_m[2] * k + s * float(z[3]),
    )


@dataclass
class _Log:
    t: list[float] = field(default_factory=list)
    pos: list[np.ndarray] = field(default_factory=list)
    vel: list[np.ndarray] = field(default_factory=list)
    euler: list[np.ndarray] = field(default_factory=list)
    va: list[np.ndarray] = field(default_factory=list)
    mode: list[np.ndarray] = field(default_factory=list)


def vehicle_config(sc: Scenario, uid: int) -> VehicleConfig:
    """The `VehicleConfig` `swarm-sim sitl` gives autopilot `uid` (by its command line)."""
    u = sc.start_of(uid)
    east, north, alt = u.start_enu_m
    return VehicleConfig(
        home_lat_deg=sc.home[0],
        home_lon_deg=sc.home[1],
        home_alt_m=sc.home[2],
        start_ned_m=(north, east, -alt),
        heading_deg=u.heading_deg,
        airspeed_mps=u.airspeed_mps,
        wind_ned_mps=sc.wind_ned_mps,
        turbulence=sc.turbulence,
        gusts=sc.gusts,
        seed=sc.turbulence_seed(uid),
        field_ref_alt_m=sc.field_ref_alt_m if sc.gusts == "field" else None,
        field_modes=sc.field_modes,
    )


class ReportOptions(Protocol):
    """What `flight_report` reads of an engine's options."""

    @property
    def rate_hz(self) -> float: ...
    @property
    def converge_radius_m(self) -> float | None: ...
    @property
    def collision_radius_m(self) -> float | None: ...
    @property
    def near_miss_m(self) -> float | None: ...


def report_radii(options: ReportOptions) -> dict[str, Any]:
    """The radii an engine's options set (the report's defaults where they are None)."""
    kw: dict[str, Any] = {}
    for name in ("converge_radius_m", "collision_radius_m", "near_miss_m"):
        value = getattr(options, name)
        if value is not None:
            kw[name] = value
    return kw


def environment(sc: Scenario) -> dict[str, Any]:
    """The report's ``environment``: the air the scenario flies in."""
    return {
        "wind_ned_mps": list(sc.wind_ned_mps),
        "turbulence": sc.turbulence,
        "gusts": sc.gusts,
    }


def flight_report(
    sc: Scenario,
    tracks: Tracks,
    options: ReportOptions,
    *,
    mode: str,
    wall_time_s: float,
    arrivals_s: dict[int, np.ndarray],
    guidance_per_uav: dict[int, dict[str, Any]],
    events: list[dict[str, Any]] | None = None,
    guided_until_s: dict[int, float] | None = None,
) -> dict[str, Any]:
    """The run report of an in-process flight (`metrics.build_report` with the scenario's
    top speed, guidance and the options' radii), plus the ``environment`` flown."""
    spec = sc.formation.guidance
    report = build_report(
        tracks,
        sc.formation,
        scenario=sc.name,
        mode=mode,
        seed=sc.seed,
        wall_time_s=wall_time_s,
        top_speed_mps=top_speed_mps(sc),
        slot_frame=spec.slot_frame,
        setpoint_arrivals_s=arrivals_s,
        setpoint_period_s=1.0 / options.rate_hz,
        guidance=spec.describe(),
        per_vehicle={u: {"guidance": g} for u, g in guidance_per_uav.items()},
        events=events,
        guided_until_s=guided_until_s,
        **report_radii(options),
    )
    report["environment"] = environment(sc)
    return report


def own_sample(s: VehicleSnapshot, armed: bool, mode: int) -> OwnSample:
    """What a companion hears of its own autopilot, quantised as GLOBAL_POSITION_INT sends it."""
    q = s.q_body_to_ned
    w = s.omega_body_radps
    v = s.vel_ned_mps
    return OwnSample(
        time_s=s.time_s,
        lat_deg=round(s.lat_deg * 1e7) * 1e-7,
        lon_deg=round(s.lon_deg * 1e7) * 1e-7,
        alt_m=round(s.alt_amsl_m * 1e3) * 1e-3,
        vel_ned_mps=(round(v[0] * 100) / 100, round(v[1] * 100) / 100, round(v[2] * 100) / 100),
        q_body_to_ned=(float(q[0]), float(q[1]), float(q[2]), float(q[3])),
        omega_body_radps=(float(w[0]), float(w[1]), float(w[2])),
        airspeed_mps=s.airspeed_mps,
        armed=armed,
        mode=mode,
    )


def _state(uid: int, seq: int, o: OwnSample, role: Role) -> VehicleState:
    return VehicleState(
        uav_id=uid,
        seq=seq,
        time_s=o.time_s,
        lat_deg=o.lat_deg,
        lon_deg=o.lon_deg,
        alt_m=o.alt_m,
        vel_ned_mps=o.vel_ned_mps,
        q_body_to_ned=o.q_body_to_ned,
        omega_body_radps=o.omega_body_radps,
        airspeed_mps=o.airspeed_mps,
        armed=o.armed,
        mode=o.mode,
        role=role,
    )


def apply_wish(v: SimVehicle, d: Decision) -> None:
    """A decision's mode wish as the daemon's mode worker acts on it: arm, then the mode."""
    target = WISH_TO_MODE.get(d.mode_wish)
    if target is None:
        return
    mode = FlightMode[target.name]
    if v.mode == mode:
        return
    if mode in (FlightMode.GUIDED, FlightMode.AUTO) and not v.armed:
        v.arm(True)
    if not v.set_mode(mode) and mode is FlightMode.AUTO:
        v.set_mode(FlightMode.CRUISE)  # no mission: hold course (as the daemon does)


def keep_escape(
    v: SimVehicle, core: CompanionCore, d: Decision, own: OwnSample, rule: GuidedEscape
) -> None:
    """The daemon's escape point (`swarm_companion.escape`), kept as its mode worker keeps it:
    an engaged follower in GUIDED moves the guided waypoint there. Skipped for an autopilot
    that never flies the guided waypoint (FS_GUIDED_ACT 0: same flight)."""
    if not (d.engaged and d.role is Role.FOLLOWER and v.mode == FlightMode.GUIDED):
        return
    rank = core.rank
    if rank is None or v.params["FS_GUIDED_ACT"] < 0.5:
        return
    point = escape_point(
        own.lat_deg, own.lon_deg, own.alt_m, own.vel_ned_mps, rank, core.fallback.layer_m, rule
    )
    if point is not None:
        lat, lon, alt_amsl = point
        v.reposition(lat, lon, alt_amsl - v.config.home_alt_m, False)


@dataclass
class _Cut:
    """What the faults have done so far (`InProcessRun._inject`)."""

    dead: dict[int, float] = field(default_factory=dict)  # killed UAVs: when, s
    down: set[int] = field(default_factory=set)  # UAVs without a companion
    frozen: set[int] = field(default_factory=set)
    partitioned: set[int] = field(default_factory=set)


class InProcessRun:
    """One formation flight of a scenario in this process; `run()` returns the report dict."""

    def __init__(self, scenario: Scenario, options: EngineOptions | None = None) -> None:
        self.sc = scenario
        self.opt = options or EngineOptions()
        if not (math.isfinite(self.opt.rate_hz) and 1.0 <= self.opt.rate_hz <= 100.0):
            raise ValueError(f"rate_hz must be within 1..100, got {self.opt.rate_hz}")
        if self.opt.latency_cycles < 0:
            raise ValueError(f"latency_cycles must be >= 0, got {self.opt.latency_cycles}")
        self.duration_s = float(self.opt.duration_s or scenario.duration_s)
        self.faults = check_faults(
            "swarm-sim run", (*scenario.faults, *self.opt.faults), scenario.ids, self.duration_s
        )
        items = items_from_plan(scenario.mission.items)
        self.vehicles: dict[int, SimVehicle] = {}
        self.cores: dict[int, CompanionCore] = {}
        for uid in scenario.ids:
            p = ParamStore()
            p.update(failsafe_params(scenario, uid))
            p.update(scenario.params_for(uid))
            v = SimVehicle(vehicle_config(scenario, uid), params=p)
            v.set_mission(items)
            self.vehicles[uid] = v
            self.cores[uid] = self._core(uid, autostart=True)
        dt = next(iter(self.vehicles.values())).dt_s
        steps = (1.0 / self.opt.rate_hz) / dt
        if abs(steps - round(steps)) > 1e-6:
            raise ValueError(
                f"rate_hz {self.opt.rate_hz} must divide the autopilot rate {1.0 / dt:g} Hz"
            )
        self._steps_per_cycle = round(steps)
        self.tracks: Tracks | None = None
        noise = self.opt.peer_noise
        self._noise_rng = np.random.default_rng(noise.seed) if noise is not None else None
        self._origin = GeoOrigin(*scenario.home)
        self._followers = frozenset(scenario.formation.slots)

    def _measured(self, s: VehicleState, own: tuple[float, float, float]) -> VehicleState:
        """Peer state ``s`` as a follower measures it (`PeerNoise`), relative to its own fix
        ``own`` (NED at home, m)."""
        noise, rng = self.opt.peer_noise, self._noise_rng
        assert noise is not None and rng is not None
        z = rng.standard_normal(4)
        o = self._origin
        peer = o.point_to_ned(s.lat_deg, s.lon_deg, s.alt_m)
        los = perturbed_los((peer[0] - own[0], peer[1] - own[1], peer[2] - own[2]), z, noise)
        lat, lon, alt = o.point_to_geodetic(own[0] + los[0], own[1] + los[1], own[2] + los[2])
        return replace(s, lat_deg=lat, lon_deg=lon, alt_m=alt)

    def _inject(self, action: str, uid: int, t: float, cut: _Cut) -> None:
        """One fault action at cycle time ``t`` (`faults.Fault.actions`)."""
        others = [u for u in self.sc.ids if u != uid and u not in cut.down]
        if action in ("kill", "kill_companion"):
            cut.down.add(uid)
            if action == "kill":
                cut.dead[uid] = t
            for u in others:  # its liveliness token goes with its session
                self.cores[u].on_presence(uid, False, t)
        elif action == "start_companion":
            cut.down.discard(uid)
            self.cores[uid] = self._core(uid, autostart=False)
            for u in others:
                self.cores[u].on_presence(uid, True, t)
        elif action == "freeze":
            cut.frozen.add(uid)
        elif action == "thaw":
            cut.frozen.discard(uid)
            self.cores[uid].resume(t)
        elif action == "partition":
            cut.partitioned.add(uid)
        elif action == "heal":
            cut.partitioned.discard(uid)

    def _core(self, uid: int, autostart: bool) -> CompanionCore:
        return CompanionCore(
            uid,
            self.sc.formation,
            controller=self.opt.controller,
            autostart=autostart,
            guidance_overrides=self.opt.guidance_per_uav.get(uid),
        )

    def run(self) -> dict[str, Any]:
        sc = self.sc
        ids = sc.ids
        n_cycles = math.floor(self.duration_s * self.opt.rate_hz + 1e-9) + 1
        log = _Log()
        arrivals: dict[int, list[float]] = {u: [] for u in ids}
        queue: deque[list[VehicleState]] = deque()
        seq = 0
        pending = deque(sorted(a for f in self.faults for a in f.actions()))
        cut = _Cut()
        events: list[dict[str, Any]] = []
        escape, next_escape = GuidedEscape(), dict.fromkeys(ids, 0.0)
        wall0 = time.perf_counter()
        bar = progress_bar(self.duration_s, self.opt.progress, "in-process flight")
        try:
            for cycle in range(n_cycles):
                if cycle:
                    for u, v in self.vehicles.items():
                        if u not in cut.dead:
                            v.step(self._steps_per_cycle)
                t = cycle / self.opt.rate_hz
                while pending and pending[0][0] <= t + 1e-9:
                    _, action, uid = pending.popleft()
                    self._inject(action, uid, t, cut)
                    events.append({"t_s": round(t, 2), "kind": action, "uav": uid, "detail": ""})
                snaps = {u: self.vehicles[u].snapshot() for u in ids}
                owns = {
                    u: own_sample(snaps[u], self.vehicles[u].armed, int(self.vehicles[u].mode))
                    for u in ids
                }
                seq += 1
                states = []
                for u in ids:
                    if u in cut.down or u in cut.frozen:
                        continue  # no companion to publish it
                    a = self.cores[u].monitor.own()
                    states.append(_state(u, seq, owns[u], a.role if a else Role.UNKNOWN))
                queue.append(states)
                delivered = queue.popleft() if len(queue) > self.opt.latency_cycles else []
                for u in ids:
                    if u in cut.down or u in cut.frozen:
                        continue
                    core = self.cores[u]
                    core.on_own(owns[u])
                    fix = None
                    if self._noise_rng is not None and u in self._followers:
                        o = owns[u]
                        fix = self._origin.point_to_ned(o.lat_deg, o.lon_deg, o.alt_m)
                    for s in delivered:
                        if cut.partitioned and (
                            u in cut.partitioned or s.uav_id in cut.partitioned
                        ):
                            continue
                        if s.uav_id in cut.down:
                            continue  # it ended after it sent this: its token went first
                        if fix is not None and s.uav_id != u:
                            s = self._measured(s, fix)
                        core.on_peer_state(s, t)
                    d = core.step(t)
                    if self.faults:
                        for e in core.take_events():
                            converted = core_event(e)
                            if converted is not None:
                                kind, detail = converted
                                events.append(
                                    {"t_s": round(float(e["t_s"]), 3), "kind": kind, "uav": u,
                                     "detail": detail}
                                )  # fmt: skip
                    v = self.vehicles[u]
                    apply_wish(v, d)
                    if t >= next_escape[u]:  # once a period, tried or not, as the daemon
                        next_escape[u] = t + escape.period_s
                        keep_escape(v, core, d, owns[u], escape)
                    if d.setpoint is not None:
                        sp = d.setpoint
                        if v.set_attitude_target(sp.q_body_to_ned, sp.body_rates_radps, sp.thrust):
                            arrivals[u].append(t)
                log.t.append(t)
                log.pos.append(np.array([snaps[u].pos_ned_m for u in ids]))
                log.vel.append(np.array([snaps[u].vel_ned_mps for u in ids]))
                log.euler.append(
                    np.array(
                        [(snaps[u].roll_rad, snaps[u].pitch_rad, snaps[u].yaw_rad) for u in ids]
                    )
                )
                log.va.append(np.array([snaps[u].airspeed_mps for u in ids]))
                log.mode.append(np.array([int(self.vehicles[u].mode) for u in ids]))
                if bar is not None and cycle % int(self.opt.rate_hz) == 0:
                    bar.update(1.0 if cycle else 0.0)
        finally:
            if bar is not None:
                bar.close()
        wall = time.perf_counter() - wall0
        euler = np.unwrap(np.stack(log.euler, axis=1), axis=1)  # (N, T, 3)
        t_s = np.array(log.t)
        alive = None
        if cut.dead:  # dead from the cycle it was killed at
            alive = np.array([t_s < cut.dead.get(u, math.inf) for u in ids])
        tracks = Tracks(
            ids=ids,
            t_s=t_s,
            pos_ned_m=np.stack(log.pos, axis=1),
            vel_ned_mps=np.stack(log.vel, axis=1),
            yaw_rad=euler[:, :, 2],
            airspeed_mps=np.stack(log.va, axis=1),
            mode=np.stack(log.mode, axis=1),
            roll_rad=euler[:, :, 0],
            pitch_rad=euler[:, :, 1],
            alive=alive,
        )
        self.tracks = tracks
        report = flight_report(
            sc,
            tracks,
            self.opt,
            mode="inprocess",
            wall_time_s=wall,
            arrivals_s={u: np.array(a) for u, a in arrivals.items()},
            guidance_per_uav={u: self.cores[u].guidance_spec.describe() for u in ids},
            events=events if self.faults else None,
            guided_until_s=promoted_at(events) if self.faults else None,
        )
        cores = self.cores.values()
        report["guard"] = {
            "enabled": any(c.guidance.guard.enabled for c in cores),
            "yields": sum(c.counters.guard_yields for c in cores),
            "yield_s": round(sum(c.counters.guard_yield_s for c in cores), 3),
        }
        return report
