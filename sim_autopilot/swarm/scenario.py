"""Scenario files: leader mission + formation + initial conditions + environment + duration.

A scenario is a TOML file (paths inside it are relative to the file)::

    name = "v5_helical"
    description = "..."
    mission = "../missions/helical.plan"      # QGC .plan or QGC WPL 110 (.waypoints)
    formation = "../formations/v5.toml"       # a formation file, or a [formation] table:
    # [formation]  swarm = "alpha", spacing_back_m = 30, spacing_side_m = 30, tracking = "priority"
    #              (a V generated for however many [[uav]] entries there are)
    duration_s = 400                          # simulated seconds of formation flight
    speedup = 4                               # default for `swarm-sim sitl`
    home = [-35.363262, 149.165237, 0.0]      # optional; WGS-84 deg, deg, m AMSL

    [environment]                             # optional
    wind_ned_mps = [0.0, 0.0, 0.0]
    turbulence = "none"                       # none | light | moderate | severe
    gusts = "field"                           # field: one Dryden field the swarm flies through
                                              # (every UAV gets `seed`); streams: independent
                                              # filters per UAV (seed·1000 + id)
    seed = 1
    field_modes = 1024                        # the field's Fourier modes (>= 32; fewer: faster)

    [params]                                  # optional autopilot parameters for every UAV
    CLIMB_RATE_MPS = 0.5

    [guidance]                                # optional: laid over the formation's [guidance]
    law = "pn"                                # (format: swarm_companion.guidance_config)

    [[uav]]                                   # one per aircraft, in priority order
    id = 1
    start_enu_m = [0.0, 0.0, 1025.0]          # East, North, altitude above home (paper Table 4)
    heading_deg = 90.0                        # 90 = East (the paper's ψ = 0 along X = East)
    airspeed_mps = 20.0
    params = { THR_MIN = 0.45, THR_MAX = 0.9 }  # optional: this UAV's own, over [params]

    [[fault]]                                 # optional, any number: `faults.py`
    kind = "kill"                             # kill | kill_companion | restart_companion | freeze
    uav = 3
    at_s = 40.0                               # simulated s after START

Errors name the file, the key and the reason (`ScenarioError`).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from swarm_companion.formation import Formation, FormationError, TrackingMode, v_formation
from swarm_companion.formation import load as load_formation
from swarm_companion.gcs.mission_file import Mission, MissionFileError, load_mission
from swarm_companion.guidance_config import GuidanceSpecError

from ..atmosphere import Turbulence
from ..params import ParamError, ParamStore
from .faults import Fault, FaultError, check_faults, fault_from_table

DEFAULT_HOME = (-35.363262, 149.165237, 0.0)


class ScenarioError(ValueError):
    """A scenario file that cannot be used; the message names file, key and reason."""


@dataclass(frozen=True)
class UavStart:
    uav_id: int
    start_enu_m: tuple[float, float, float]
    heading_deg: float
    airspeed_mps: float
    params: dict[str, float] = field(default_factory=dict)  # over the scenario's [params]


@dataclass(frozen=True)
class Scenario:
    name: str
    path: Path
    mission: Mission
    mission_path: Path
    formation: Formation
    uavs: tuple[UavStart, ...]
    duration_s: float
    speedup: float
    home: tuple[float, float, float]
    wind_ned_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    turbulence: str = "none"
    gusts: str = "field"
    seed: int = 1
    params: dict[str, float] = field(default_factory=dict)
    field_modes: int = 1024  # Fourier modes of the shared turbulence field
    description: str = ""
    faults: tuple[Fault, ...] = ()  # in time order

    @property
    def ids(self) -> tuple[int, ...]:
        return tuple(u.uav_id for u in self.uavs)

    def start_of(self, uav_id: int) -> UavStart:
        return next(u for u in self.uavs if u.uav_id == uav_id)

    def params_for(self, uav_id: int) -> dict[str, float]:
        """The autopilot parameters of UAV ``uav_id``: the scenario's ``[params]`` with its
        own ``params`` laid over them."""
        return {**self.params, **self.start_of(uav_id).params}

    def turbulence_seed(self, uav_id: int) -> int:
        """The seed UAV ``uav_id``'s simulator is given: the scenario's seed for one shared
        field (``gusts = "field"``), ``seed·1000 + id`` for independent streams."""
        return self.seed if self.gusts == "field" else self.seed * 1000 + uav_id

    @property
    def field_ref_alt_m(self) -> float:
        """The height whose length scale the shared field takes: the leader's start height
        above home, m (the same for every aircraft, so that they share the field)."""
        return self.uavs[0].start_enu_m[2]


def _num(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _vec(src: str, key: str, v: Any, n: int) -> tuple[float, ...]:
    if not isinstance(v, list) or len(v) != n or not all(_num(x) for x in v):
        raise ScenarioError(f"{src}: {key} must be a list of {n} finite numbers, got {v!r}")
    return tuple(float(x) for x in v)


def load_scenario(path: str | Path) -> Scenario:
    """Read and check a scenario file (and the mission and formation it names)."""
    p = Path(path)
    src = str(p)
    try:
        doc = tomllib.loads(p.read_text())
    except OSError as e:
        raise ScenarioError(f"{src}: cannot read: {e.strerror}") from None
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{src}: not valid TOML: {e}") from None
    known = {
        "name",
        "description",
        "mission",
        "formation",
        "duration_s",
        "speedup",
        "home",
        "environment",
        "params",
        "guidance",
        "uav",
        "fault",
    }
    for k in doc:
        if k not in known:
            raise ScenarioError(f"{src}: unknown key {k!r} (known: {', '.join(sorted(known))})")
    base = p.parent
    name = doc.get("name", p.stem)
    if not isinstance(name, str) or not name:
        raise ScenarioError(f"{src}: name must be a non-empty string")
    # --- mission
    mrel = doc.get("mission")
    if not isinstance(mrel, str):
        raise ScenarioError(f"{src}: mission must be a path (string) to a .plan or .waypoints file")
    mpath = (base / mrel).resolve()
    try:
        mission = load_mission(mpath)
    except MissionFileError as e:
        raise ScenarioError(f"{src}: mission: {e}") from None
    # --- uavs
    raw_uavs = doc.get("uav")
    if not isinstance(raw_uavs, list) or not raw_uavs:
        raise ScenarioError(f"{src}: needs at least one [[uav]] table")
    uavs: list[UavStart] = []
    for i, u in enumerate(raw_uavs, start=1):
        where = f"{src}: uav #{i}"
        if not isinstance(u, dict):
            raise ScenarioError(f"{where}: must be a table")
        for k in u:
            if k not in ("id", "start_enu_m", "heading_deg", "airspeed_mps", "params"):
                raise ScenarioError(f"{where}: unknown key {k!r}")
        uid = u.get("id", i)
        if isinstance(uid, bool) or not isinstance(uid, int) or not 1 <= uid <= 250:
            raise ScenarioError(
                f"{where}: id must be an integer 1..250 (a MAVLink system id), got {uid!r}"
            )
        start = _vec(where, "start_enu_m", u.get("start_enu_m"), 3)
        hdg = u.get("heading_deg", 90.0)
        va = u.get("airspeed_mps", 20.0)
        if not _num(hdg):
            raise ScenarioError(f"{where}: heading_deg must be a finite number")
        if not _num(va) or not 12.0 <= va <= 36.0:
            raise ScenarioError(f"{where}: airspeed_mps must be within 12..36, got {va!r}")
        if start[2] < 50.0:
            raise ScenarioError(f"{where}: start altitude {start[2]} m is below 50 m above home")
        own = u.get("params", {})
        if not isinstance(own, dict):
            raise ScenarioError(f"{where}: params must be a table of autopilot parameters")
        try:
            own = {k: float(v) for k, v in own.items()}
        except (TypeError, ValueError) as e:
            raise ScenarioError(f"{where}: params: {e}") from None
        uavs.append(UavStart(uid, (start[0], start[1], start[2]), float(hdg), float(va), own))
    ids = [u.uav_id for u in uavs]
    if len(set(ids)) != len(ids):
        raise ScenarioError(f"{src}: duplicate uav ids in {ids}")
    # --- formation
    fdef = doc.get("formation")
    try:
        if isinstance(fdef, str):
            formation = load_formation((base / fdef).resolve())
        elif isinstance(fdef, dict):
            for k in fdef:
                if k not in ("swarm", "spacing_back_m", "spacing_side_m", "tracking"):
                    raise ScenarioError(f"{src}: formation: unknown key {k!r}")
            tracking = TrackingMode(fdef.get("tracking", "priority"))
            formation = v_formation(
                len(uavs),
                float(fdef.get("spacing_back_m", 30.0)),
                float(fdef.get("spacing_side_m", 30.0)),
                str(fdef.get("swarm", "alpha")),
                tracking,
                ids=ids,
            )
        else:
            raise ScenarioError(f"{src}: formation must be a file path or a [formation] table")
    except FormationError as e:
        raise ScenarioError(f"{src}: formation: {e}") from None
    except ValueError as e:
        if isinstance(e, ScenarioError):
            raise
        raise ScenarioError(f"{src}: formation: {e}") from None
    if "guidance" in doc:
        try:
            spec = formation.guidance.merged(doc["guidance"], "guidance")
        except GuidanceSpecError as e:
            raise ScenarioError(f"{src}: {e}") from None
        formation = dataclasses.replace(formation, guidance=spec)
    if set(formation.priority) != set(ids):
        raise ScenarioError(
            f"{src}: formation UAVs {sorted(formation.priority)} differ from the [[uav]] ids {sorted(ids)}"
        )
    # --- numbers
    duration = doc.get("duration_s", 300.0)
    speedup = doc.get("speedup", 4.0)
    if not _num(duration) or not duration > 0:
        raise ScenarioError(f"{src}: duration_s must be a positive number")
    if not _num(speedup) or not 0.1 <= speedup <= 50:
        raise ScenarioError(f"{src}: speedup must be within 0.1..50")
    home = _vec(src, "home", doc.get("home", list(DEFAULT_HOME)), 3)
    env = doc.get("environment", {})
    if not isinstance(env, dict):
        raise ScenarioError(f"{src}: [environment] must be a table")
    for k in env:
        if k not in ("wind_ned_mps", "turbulence", "gusts", "seed", "field_modes"):
            raise ScenarioError(f"{src}: environment: unknown key {k!r}")
    wind = _vec(src, "environment.wind_ned_mps", env.get("wind_ned_mps", [0.0, 0.0, 0.0]), 3)
    turb = env.get("turbulence", "none")
    try:
        Turbulence(turb)
    except ValueError:
        raise ScenarioError(
            f"{src}: environment.turbulence must be none/light/moderate/severe, got {turb!r}"
        ) from None
    gusts = env.get("gusts", "field")
    if gusts not in ("field", "streams"):
        raise ScenarioError(f"{src}: environment.gusts must be field/streams, got {gusts!r}")
    seed = env.get("seed", 1)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ScenarioError(f"{src}: environment.seed must be an integer >= 0, got {seed!r}")
    modes = env.get("field_modes", 1024)
    if isinstance(modes, bool) or not isinstance(modes, int) or modes < 32:
        raise ScenarioError(
            f"{src}: environment.field_modes must be an integer >= 32, got {modes!r}"
        )
    params = doc.get("params", {})
    if not isinstance(params, dict):
        raise ScenarioError(f"{src}: [params] must be a table")
    try:
        params = {k: float(v) for k, v in params.items()}
        ParamStore().update(params)
    except (ParamError, TypeError, ValueError) as e:
        raise ScenarioError(f"{src}: params: {e}") from None
    # each UAV's own parameters, checked as its autopilot will hold them: over [params]
    for i, u in enumerate(uavs, start=1):
        merged = ParamStore()
        merged.update(params)
        try:
            merged.update(u.params)
        except ParamError as e:
            raise ScenarioError(f"{src}: uav #{i}: params: {e}") from None
        if not merged["THR_MIN"] < merged["THR_MAX"]:
            raise ScenarioError(
                f"{src}: uav #{i} (id {u.uav_id}): THR_MIN {merged['THR_MIN']:g} must be below"
                f" THR_MAX {merged['THR_MAX']:g}"
            )
    raw_faults = doc.get("fault", [])
    if not isinstance(raw_faults, list):
        raise ScenarioError(f"{src}: fault must be [[fault]] tables")
    try:
        faults = check_faults(
            src,
            (fault_from_table(f"{src}: fault #{i}", t) for i, t in enumerate(raw_faults, 1)),
            ids,
            float(duration),
        )
    except FaultError as e:
        raise ScenarioError(str(e)) from None
    return Scenario(
        name=name,
        path=p,
        mission=mission,
        mission_path=mpath,
        formation=formation,
        uavs=tuple(uavs),
        duration_s=float(duration),
        speedup=float(speedup),
        home=(home[0], home[1], home[2]),
        wind_ned_mps=(wind[0], wind[1], wind[2]),
        turbulence=str(turb),
        gusts=str(gusts),
        seed=seed,
        field_modes=modes,
        params=params,
        description=str(doc.get("description", "")),
        faults=faults,
    )


def top_speed_mps(sc: Scenario) -> float:
    """The scenario's top ground speed for `metrics.convergence_bound_s`: its top airspeed
    (ARSPD_MAX) plus the steady wind's speed (gusts average out over a join of a minute or
    more)."""
    return sc.params.get("ARSPD_MAX", ParamStore()["ARSPD_MAX"]) + math.hypot(*sc.wind_ned_mps)
