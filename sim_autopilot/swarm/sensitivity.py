"""`swarm-sim sensitivity`: the paper's Tables 1-3, four guidance laws under noise.

Haghighi et al. (JATM 2019, Tables 1-3) compare PID, NGL, PN and PP when noise of 5 to 30 % is
put on the laws' control coefficients (Table 1), on the measured distance to the frontal UAV
(Table 2) and on its measured location (Table 3), and report a tracking error in % (Tables
1-2) and the share of the run the leader is out of the camera's view (Table 3). Their Eq. 24,
(X̄ − σ_X̂)/X̄ × 100, gives 100 % at zero noise and falls as the noise grows, the opposite of
the tables, and the paper gives no field of view, run, or scenario. The reading and choices
made here (the README, "Tables 1-3: the laws under noise"):

- the flight: `v2_formed`, a leader flying its mission east and one follower starting in its
  slot (30 m behind, 30 m to the side), ``duration_s`` long; the figures are taken after
  ``settle_s``;
- X, a run's tracking error: the follower's rms distance to its slot (m, the run report's
  slot definition). Tables 1-2 give, per law and noise level, 100·(X̄_σ − X̄_0)/X̄_0: by how
  much the mean over the runs grows over the same law's noise-free runs (0 at zero noise, by
  definition), beside X̄ itself in metres;
- Table 1: every numeric coefficient of the law's ``[guidance.<law>]`` table except clamps
  (PP ``gain_per_s``; PN ``nav_gain``, ``pursuit_gain_per_s``; NGL ``l1_min_m``; PID
  ``kp_per_s2``, ``ki_per_s3``, ``kd_per_s``) and the carrot's ``lead_time_s`` (which sets
  NGL's L1 and PP's and PN's look-ahead) multiplied by 1 + σ·z, z ~ N(0, 1), one draw per run
  and follower, the factor floored at 0.1 so that no coefficient changes sign;
- Table 2: the range of every peer state a follower receives scaled by 1 + σ·z, per sample
  (`engine.PeerNoise.distance_sd`);
- Table 3: every peer state's position moved by N(0, (σ·d)²) on each NED axis, per sample,
  with d the nominal distance to the frontal UAV (the slot offset's length, 42.4 m), and the
  metric the share of samples in which the true frontal UAV is outside a nose camera's view
  (``fov_h_deg`` × ``fov_v_deg``, `metrics.frontal_out_of_view`), with a 0 % row, and
  beside it the SD of the frontal UAV's azimuth in that camera (`metrics.frontal_in_camera`:
  how much the nose swings about the line of sight);
- the air: light turbulence (``turbulence``), one shared field of ``field_modes`` Fourier
  modes (256, as `swarm-sim montecarlo`'s);
- run k draws its turbulence seed, its coefficient variates and its sensor-noise stream from
  ``SeedSequence(S, spawn_key=(k,))``: every law and noise level of run k flies the same air
  and the same variates (paired), and run k gives the same figures whatever the runs, the
  workers or the order.

The runs are flown in the batch engine (`batch.BatchRun`), ``CHUNK_FLIGHTS`` flights at most
to a batch (every task of a few runs): each follower there has its own law and coefficients
(`follow_kernel`'s configuration rows) and its own measurement errors.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .montecarlo import STUDY_FIELD_MODES
from .studies import check_field_modes, load, run_chunks

if TYPE_CHECKING:
    from .engine import PeerNoise
    from .scenario import Scenario

LAWS = ("pid", "ngl", "pn", "pp")
"""The laws, in the paper's column order (the ``law`` key of ``[guidance]``)."""

TABLES = ("control_parameter", "distance", "leader_location")
"""Where the noise goes: the laws' coefficients, the measured range, the measured position."""

NOISE_FREE = "none"
"""The task table of the noise-free runs every table shares."""

SCENARIO = "v2_formed"
"""The pair the study flies (in the scenarios directory)."""

CLAMPS = frozenset({"integral_limit_m_s"})
"""Law parameters that are limits, not coefficients: Table 1 leaves them alone."""

VARIATES_PER_FOLLOWER = 8
"""Coefficient variates drawn per follower and run, whatever the law (the first ones used)."""

MIN_FACTOR = 0.1
"""Table 1's noisy factor 1 + σ·z is floored here: no coefficient changes sign."""

PAPER: dict[str, dict[float, dict[str, float]]] = {
    "control_parameter": {
        5: {"pid": 3.01, "ngl": 1.61, "pn": 1.78, "pp": 1.92},
        10: {"pid": 6.33, "ngl": 4.15, "pn": 4.23, "pp": 4.62},
        20: {"pid": 12.89, "ngl": 9.86, "pn": 8.65, "pp": 9.11},
        30: {"pid": 21.25, "ngl": 13.14, "pn": 12.19, "pp": 12.68},
    },
    "distance": {
        5: {"pid": 8.32, "ngl": 6.41, "pn": 6.81, "pp": 7.09},
        10: {"pid": 15.14, "ngl": 10.07, "pn": 10.95, "pp": 11.39},
        20: {"pid": 17.32, "ngl": 15.68, "pn": 14.32, "pp": 14.53},
        30: {"pid": 28.23, "ngl": 19.52, "pn": 18.11, "pp": 18.49},
    },
    "leader_location": {
        5: {"pid": 21.26, "ngl": 17.14, "pn": 18.15, "pp": 9.64},
        10: {"pid": 23.34, "ngl": 20.87, "pn": 22.45, "pp": 11.81},
        20: {"pid": 31.58, "ngl": 25.41, "pn": 24.18, "pp": 15.12},
        30: {"pid": 45.14, "ngl": 31.57, "pn": 29.62, "pp": 19.04},
    },
}
"""Haghighi et al. 2019, Tables 1-3: tracking error % (1, 2) and leader missing % (3)."""

METRICS = {
    "control_parameter": "tracking error: mean rms slot error over the noise-free runs' mean, %",
    "distance": "tracking error: mean rms slot error over the noise-free runs' mean, %",
    "leader_location": "leader missing: share of samples the frontal UAV is out of view, %",
}


@dataclass(frozen=True)
class Settings:
    runs: int = 100
    seed: int = 1
    laws: tuple[str, ...] = LAWS
    tables: tuple[str, ...] = TABLES
    noise_pct: tuple[float, ...] = (5.0, 10.0, 20.0, 30.0)
    duration_s: float = 60.0
    settle_s: float = 20.0
    turbulence: str = "light"
    field_modes: int = STUDY_FIELD_MODES
    fov_h_deg: float = 120.0
    fov_v_deg: float = 70.0
    # laid over the formation's guidance before the law is chosen (a [guidance] table)
    guidance: Mapping[str, Any] = field(default_factory=dict)

    def check(self) -> None:
        if self.runs < 1:
            raise ValueError(f"runs must be >= 1, got {self.runs}")
        for what, got, known in (("laws", self.laws, LAWS), ("tables", self.tables, TABLES)):
            bad = [x for x in got if x not in known]
            if bad or not got or len(set(got)) != len(got):
                raise ValueError(
                    f"{what} must be distinct names among {', '.join(known)}, got {list(got)}"
                )
        if not self.noise_pct or any(
            not (math.isfinite(x) and 0.0 < x <= 100.0) for x in self.noise_pct
        ):
            raise ValueError(f"noise_pct must be levels within (0, 100] %, got {self.noise_pct}")
        if len(set(self.noise_pct)) != len(self.noise_pct):
            raise ValueError(f"noise_pct must not repeat, got {list(self.noise_pct)}")
        if not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ValueError(f"duration_s must be positive, got {self.duration_s}")
        if not (math.isfinite(self.settle_s) and 0.0 <= self.settle_s < self.duration_s):
            raise ValueError(
                f"settle_s must be within 0 .. duration_s ({self.duration_s:g}), "
                f"got {self.settle_s}"
            )
        if self.turbulence not in ("none", "light", "moderate", "severe"):
            raise ValueError(
                f"turbulence must be none, light, moderate or severe, got {self.turbulence!r}"
            )
        check_field_modes(self.field_modes)
        for name in ("fov_h_deg", "fov_v_deg"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 < v <= 360.0):
                raise ValueError(f"{name} must be within (0, 360] degrees, got {v}")


@dataclass(frozen=True)
class Task:
    table: str  # one of TABLES, or NOISE_FREE
    noise_pct: float  # 0 for NOISE_FREE
    law: str
    run: int
    scenario_path: str


@dataclass(frozen=True)
class RunDraw:
    """Run k's random inputs (all drawn whatever the task needs)."""

    turbulence_seed: int
    coefficient_z: dict[int, np.ndarray]  # per follower, VARIATES_PER_FOLLOWER N(0, 1)
    noise_seed: int


def run_draw(sc: Scenario, seed: int, k: int) -> RunDraw:
    ss = np.random.SeedSequence(seed, spawn_key=(k,))
    turb_ss, coef_ss, noise_ss = ss.spawn(3)
    rng = np.random.default_rng(coef_ss)
    z = {fid: rng.standard_normal(VARIATES_PER_FOLLOWER) for fid in sorted(sc.formation.slots)}
    return RunDraw(
        int(turb_ss.generate_state(1)[0] & 0x7FFFFFFF),
        z,
        int(noise_ss.generate_state(1)[0] & 0x7FFFFFFF),
    )


def coefficients(spec_description: Mapping[str, Any]) -> list[tuple[str | None, str, float]]:
    """The coefficients Table 1 puts noise on, in a fixed order: (table, key, nominal value)
    for the law's own parameters (table = the law's name) and then the carrot's lead time
    (table None: a top-level key), from a `GuidanceSpec.describe()`."""
    law = spec_description["law"]
    out: list[tuple[str | None, str, float]] = [
        (law, k, float(v))
        for k, v in spec_description["law_params"].items()
        if k not in CLAMPS and isinstance(v, int | float) and not isinstance(v, bool)
    ]
    out.append((None, "lead_time_s", float(spec_description["lead_time_s"])))
    if len(out) > VARIATES_PER_FOLLOWER:
        raise ValueError(f"law {law}: more than {VARIATES_PER_FOLLOWER} coefficients")
    return out


def noisy_coefficients(
    spec_description: Mapping[str, Any], z: np.ndarray, sd: float
) -> dict[str, Any]:
    """A ``[guidance]`` table with each coefficient times max(MIN_FACTOR, 1 + sd·z[i])."""
    table: dict[str, Any] = {}
    for i, (sub, key, nominal) in enumerate(coefficients(spec_description)):
        value = nominal * max(MIN_FACTOR, 1.0 + sd * float(z[i]))
        if sub is None:
            table[key] = value
        else:
            table.setdefault(sub, {})[key] = value
    return table


def law_scenario(sc: Scenario, law: str, guidance: Mapping[str, Any]) -> Scenario:
    spec = sc.formation.guidance.merged(guidance, "--guidance").merged({"law": law}, "law")
    return dataclasses.replace(sc, formation=dataclasses.replace(sc.formation, guidance=spec))


@dataclass(frozen=True)
class Chunk:
    """Every task of runs ``runs`` (`kinds`), flown together in one `batch.BatchRun`."""

    runs: tuple[int, ...]
    scenario_path: str


def kinds(settings: Settings) -> list[tuple[str, float, str]]:
    """The (table, noise %, law) of a run's tasks, in the order of `tasks`."""
    out = [(NOISE_FREE, 0.0, law) for law in settings.laws]
    for table in settings.tables:
        for pct in settings.noise_pct:
            out.extend((table, pct, law) for law in settings.laws)
    return out


def flight(
    base: Scenario, task: Task, d: RunDraw, settings: Settings
) -> tuple[Scenario, dict[int, dict[str, Any]], PeerNoise | None]:
    """What task ``task`` flies: its scenario (the law, the air of its run), each follower's
    ``[guidance]`` table (Table 1) and the followers' measurement errors (Tables 2-3)."""
    from .engine import PeerNoise

    sc = law_scenario(base, task.law, settings.guidance)
    sc = dataclasses.replace(
        sc,
        turbulence=settings.turbulence,
        gusts="field",
        seed=d.turbulence_seed,
        field_modes=settings.field_modes,
    )
    sd = task.noise_pct / 100.0
    per_uav: dict[int, dict[str, Any]] = {}
    noise: PeerNoise | None = None
    if task.table == "control_parameter":
        described = sc.formation.guidance.describe()
        per_uav = {fid: noisy_coefficients(described, z, sd) for fid, z in d.coefficient_z.items()}
    elif task.table == "distance":
        noise = PeerNoise(distance_sd=sd, seed=d.noise_seed)
    elif task.table == "leader_location":
        noise = PeerNoise(position_sd_m=sd * nominal_distance_m(sc), seed=d.noise_seed)
    return sc, per_uav, noise


def fly_chunk(chunk: Chunk, settings: Settings, scenario: Scenario | None = None) -> dict[str, Any]:
    """A chunk's flights in the batch engine: ``{"results": [...]}``, one JSON-ready dict per
    task, in the order of `tasks` within each run; ``scenario`` is the pair's, already read
    (None: read from its path). A run's figures do not depend on the chunk it is flown in."""
    from .batch import BatchOptions, BatchRun
    from .online import Window

    base = scenario if scenario is not None else load(chunk.scenario_path)
    todo: list[tuple[Task, RunDraw]] = []
    flights, per_uav, noise = [], [], []
    for k in chunk.runs:
        d = run_draw(base, settings.seed, k)
        for table, pct, law in kinds(settings):
            task = Task(table, pct, law, k, chunk.scenario_path)
            sc, g, nz = flight(base, task, d, settings)
            todo.append((task, d))
            flights.append(sc)
            per_uav.append(g)
            noise.append(nz)
    t0 = time.perf_counter()
    run = BatchRun(
        flights,
        BatchOptions(duration_s=settings.duration_s, track_hz=0.0),
        guidance_per_uav=per_uav,
        peer_noise=noise,
        window=Window(settings.settle_s, settings.fov_h_deg, settings.fov_v_deg),
    )
    reports = run.run()
    share = (time.perf_counter() - t0) / len(flights)
    out = []
    for (task, d), sc, rep, seen in zip(todo, flights, reports, run.window_figures, strict=True):
        per = list(seen.values())  # per follower, from settle_s on
        out.append(
            {
                "table": task.table,
                "noise_pct": task.noise_pct,
                "law": task.law,
                "run": task.run,
                "turbulence_seed": d.turbulence_seed,
                "slot_error_rms_m": float(np.mean([w["slot_error_rms_m"] for w in per])),
                "slot_error_max_m": max(w["slot_error_max_m"] for w in per),
                "out_of_view_pct": float(100.0 * np.mean([w["out_of_view_share"] for w in per])),
                "frontal_azimuth_sd_deg": float(
                    np.mean([math.degrees(w["frontal_azimuth_sd_rad"]) for w in per])
                ),
                "min_separation_m": rep["min_separation_m"],
                "aircraft": len(sc.uavs),
                "wall_time_s": share,
            }
        )
    return {"results": out}


CHUNK_FLIGHTS = 312
"""Flights per batch at most (whole runs: 6 runs of the default study's 52 tasks, 624
aircraft)."""


def chunks(settings: Settings, scenario_path: str, workers: int) -> list[Chunk]:
    """The study's runs cut into chunks of whole runs: at most ``CHUNK_FLIGHTS`` flights each,
    and at least as many chunks as ``workers`` when there are runs enough."""
    per_run = len(kinds(settings))
    size = max(1, min(CHUNK_FLIGHTS // per_run, math.ceil(settings.runs / max(1, workers))))
    return [
        Chunk(tuple(range(lo, min(settings.runs, lo + size))), scenario_path)
        for lo in range(0, settings.runs, size)
    ]


def nominal_distance_m(sc: Scenario) -> float:
    """The mean length of the followers' slot offsets (the distance to the frontal UAV), m."""
    return float(np.mean([math.hypot(*s.offset_frd_m) for s in sc.formation.slots.values()]))


def tasks(settings: Settings, scenario_path: str) -> list[Task]:
    """The noise-free runs of every law, then every (table, level, law, run), runs inner."""
    out = [
        Task(NOISE_FREE, 0.0, law, k, scenario_path)
        for law in settings.laws
        for k in range(settings.runs)
    ]
    for table in settings.tables:
        for pct in settings.noise_pct:
            for law in settings.laws:
                out.extend(Task(table, pct, law, k, scenario_path) for k in range(settings.runs))
    return out


def run_study(
    settings: Settings,
    scenarios_dir: Path,
    workers: int = 1,
    on_result: Callable[[dict[str, Any]], None] | None = None,
    scheduler: str | None = None,
) -> list[dict[str, Any]]:
    """Fly every run (`studies.run_tasks`, a chunk of runs per batch); the results in the
    order of `tasks`. The scenario and the guidance overlay are checked before any flight."""
    settings.check()
    path = str(scenarios_dir / f"{SCENARIO}.toml")
    sc = load(path)
    for law in settings.laws:
        law_scenario(sc, law, settings.guidance)
    flown = run_chunks(
        fly_chunk,
        chunks(settings, path, workers),
        settings,
        {path: sc},
        workers,
        on_result,
        scheduler,
    )
    by_key = {(r["table"], float(r["noise_pct"]), r["law"], r["run"]): r for r in flown}
    return [by_key[(t.table, float(t.noise_pct), t.law, t.run)] for t in tasks(settings, path)]


def relative_increase_pct(mean_noisy: float, mean_free: float) -> float:
    """100·(X̄_σ − X̄_0)/X̄_0: how much the noisy mean exceeds the noise-free one, %."""
    if not mean_free > 0.0:
        raise ValueError(f"the noise-free mean must be > 0, got {mean_free}")
    return 100.0 * (mean_noisy - mean_free) / mean_free


def summarise(results: Sequence[dict[str, Any]], settings: Settings) -> list[dict[str, Any]]:
    """One table per noise target: rows of noise_pct (0 first) with one value per law (the
    table's metric), the mean and SD of the runs' rms slot error (m), the mean out-of-view
    share (%), and the paper's values beside."""
    cells: dict[tuple[str, float, str], list[dict[str, Any]]] = {}
    for r in results:
        cells.setdefault((r["table"], float(r["noise_pct"]), r["law"]), []).append(r)

    def mean(key: tuple[str, float, str], what: str) -> float:
        return float(np.mean([r[what] for r in cells[key]]))

    def sd(key: tuple[str, float, str], what: str) -> float:
        xs = [r[what] for r in cells[key]]
        return float(np.std(xs, ddof=1)) if len(xs) > 1 else 0.0

    out = []
    for table in settings.tables:
        rows = []
        for pct in (0.0, *settings.noise_pct):
            source = NOISE_FREE if pct == 0.0 else table
            row: dict[str, Any] = {"noise_pct": pct}
            for law in settings.laws:
                key = (source, pct, law)
                if table == "leader_location":
                    row[law] = mean(key, "out_of_view_pct")
                else:
                    free = mean((NOISE_FREE, 0.0, law), "slot_error_rms_m")
                    row[law] = relative_increase_pct(mean(key, "slot_error_rms_m"), free)
            row["slot_error_rms_m"] = {
                law: mean((source, pct, law), "slot_error_rms_m") for law in settings.laws
            }
            row["slot_error_rms_sd_m"] = {
                law: sd((source, pct, law), "slot_error_rms_m") for law in settings.laws
            }
            row["out_of_view_pct"] = {
                law: mean((source, pct, law), "out_of_view_pct") for law in settings.laws
            }
            row["frontal_azimuth_sd_deg"] = {
                law: mean((source, pct, law), "frontal_azimuth_sd_deg") for law in settings.laws
            }
            row["runs"] = len(cells[(source, pct, settings.laws[0])])
            row["paper"] = PAPER[table].get(pct)
            rows.append(row)
        out.append({"name": table, "metric": METRICS[table], "rows": rows})
    return out


_TITLES = {
    "control_parameter": "Table 1: noise on the laws' coefficients",
    "distance": "Table 2: noise on the measured distance",
    "leader_location": "Table 3: noise on the frontal UAV's measured position",
}


def table_text(tables: Sequence[dict[str, Any]], settings: Settings) -> str:
    """The tables as printed: per row the value per law, the paper's beside, the rms in m."""
    laws = settings.laws
    lines = [
        f"{settings.runs} runs per cell, {settings.duration_s:g} s each (figures after "
        f"{settings.settle_s:g} s), {settings.turbulence} turbulence, seed {settings.seed}; "
        f"camera {settings.fov_h_deg:g} x {settings.fov_v_deg:g} deg"
    ]
    for t in tables:
        unit = "leader missing %" if t["name"] == "leader_location" else "tracking error %"
        lines.append("")
        extra = "; SD of its azimuth in the camera, deg" if t["name"] == "leader_location" else ""
        lines.append(f"{_TITLES[t['name']]} ({unit}; paper in brackets; rms slot error m{extra})")
        head = "".join(f"{law.upper():>16}" for law in laws)
        head = f"{'noise %':>8}{head}   rms m: " + " ".join(f"{x:>6}" for x in laws)
        if t["name"] == "leader_location":
            head += "   az SD: " + " ".join(f"{x:>5}" for x in laws)
        lines.append(head)
        for row in t["rows"]:
            paper = row["paper"] or {}
            vals = "".join(
                f"{row[law]:>9.2f}" + (f" [{paper[law]:>5.2f}]" if law in paper else " " * 8)
                for law in laws
            )
            rms = " ".join(f"{row['slot_error_rms_m'][law]:>6.2f}" for law in laws)
            line = f"{row['noise_pct']:>8g}{vals}          {rms}"
            if t["name"] == "leader_location":
                line += " " * 10 + " ".join(
                    f"{row['frontal_azimuth_sd_deg'][law]:>5.1f}" for law in laws
                )
            lines.append(line)
    return "\n".join(lines)


def settings_dict(s: Settings) -> dict[str, Any]:
    d = dataclasses.asdict(s)
    for key in ("laws", "tables", "noise_pct"):
        d[key] = list(getattr(s, key))
    d["guidance"] = dict(s.guidance)
    d["scenario"] = SCENARIO
    return d
