"""`swarm-sim montecarlo`: the paper's Table 5, collisions under prioritized and leader tracking.

Haghighi et al. (JATM 2019, Table 5) report the probability of a collision over many runs "in
a variety of initial conditions" for four maneuvers, with every follower tracking its frontal
UAV (prioritized) or the leader alone: 1.31/3.63/4.22/5.94 % against 9.73/15.41/19.10/21.84 %
for cruise, climb, turn and helical. The paper gives neither the distribution of the initial
conditions, nor the collision distance, nor the run length; the choices made here are in the
README ("Table 5: collisions by tracking mode") and every one is an option.

One run k of a study (seed S):
- draws its initial conditions from ``SeedSequence(S, spawn_key=(k,))``: the followers' start
  points of the maneuver's scenario (paper Table 4) permuted at random, each moved along and
  across the leader's start heading and in height by Gaussian offsets, each start heading
  turned by a uniform offset; the leader starts where its scenario says;
- draws its turbulence seed from the same sequence (one shared field, the level of
  ``turbulence``);
- flies every (maneuver, variant) of the study from these same draws: the variants are paired
  (the same starts, the same air), and so are the maneuvers;
- is one flight in the batch engine (`batch.BatchRun`: runs of one maneuver are flown
  together in chunks, `fly_chunk`), whose report gives the closest approach of any two UAVs
  over the whole run and the collision episodes (a pair closer than the collision distance);
  the one-run engine (`engine.InProcessRun`) flies a run to the same figures up to rounding
  (tests/test_batch.py). So run k of seed S gives the same figures whatever the number of runs, the worker
  count or the order the runs are flown in.

A cell (maneuver, variant) reports the share of runs with a collision and its 95 % Wilson
interval, the share with a near miss, percentiles of the runs' minimum separations and the
collision episodes per run. Per maneuver, the paired exact McNemar test compares the variants
on the runs where exactly one of them collided.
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

from .studies import check_field_modes, load, run_chunks

if TYPE_CHECKING:  # the simulator is imported where a flight needs it (the sim extra)
    from .scenario import Scenario, UavStart

MANEUVERS: dict[str, str] = {
    "cruise": "v5_straight_east",
    "climb": "v5_climb_east",
    "turn": "v5_level_turn",
    "helical": "v5_helical",
}
"""The paper's maneuvers and the scenario (in the scenarios directory) each one flies."""

VARIANTS = ("priority", "leader")
"""Tracking modes: every follower on its frontal UAV (the paper's) or on the leader."""

KNOWN_VARIANTS = (*VARIANTS, "priority+guard", "leader+guard")
"""Every variant a study can fly: a tracking mode, alone or with the separation guard on
(`swarm_companion.guard`, at its default settings)."""

PAPER_TABLE5_PCT: dict[str, dict[str, float]] = {
    "cruise": {"priority": 1.31, "leader": 9.73},
    "climb": {"priority": 3.63, "leader": 15.41},
    "turn": {"priority": 4.22, "leader": 19.10},
    "helical": {"priority": 5.94, "leader": 21.84},
}
"""Collision probability, %, Haghighi et al. 2019, Table 5."""


@dataclass(frozen=True)
class Dispersion:
    """How run k's initial conditions are drawn around the scenario's."""

    along_sd_m: float = 150.0  # each follower's start, along the leader's start heading
    cross_sd_m: float = 150.0  # ... and across it
    alt_sd_m: float = 10.0  # ... and in height
    heading_spread_deg: float = 60.0  # start heading: the scenario's + uniform(-spread, spread)
    permute: bool = True  # the followers' start points permuted at random

    def check(self) -> None:
        for name in ("along_sd_m", "cross_sd_m", "alt_sd_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 2000.0):
                raise ValueError(f"{name} must be within 0..2000 m, got {v}")
        if not (math.isfinite(self.heading_spread_deg) and 0.0 <= self.heading_spread_deg <= 180):
            raise ValueError(
                f"heading_spread_deg must be within 0..180, got {self.heading_spread_deg}"
            )


STUDY_FIELD_MODES = 256
"""The turbulence field's Fourier modes in a study (1024 elsewhere): README, "Table 5"."""


@dataclass(frozen=True)
class Settings:
    runs: int = 100
    seed: int = 1
    maneuvers: tuple[str, ...] = tuple(MANEUVERS)
    variants: tuple[str, ...] = VARIANTS
    duration_s: float = 240.0
    turbulence: str = "light"
    collision_m: float = 3.0
    near_miss_m: float = 10.0
    dispersion: Dispersion = Dispersion()
    # laid over every scenario's guidance (the format of a scenario's [guidance] table)
    guidance: Mapping[str, Any] = field(default_factory=dict)
    field_modes: int = STUDY_FIELD_MODES  # Fourier modes of each run's turbulence field

    def check(self) -> None:
        check_field_modes(self.field_modes)
        if self.runs < 1:
            raise ValueError(f"runs must be >= 1, got {self.runs}")
        unknown = [m for m in self.maneuvers if m not in MANEUVERS]
        if unknown or not self.maneuvers:
            raise ValueError(
                f"maneuvers must be some of {', '.join(MANEUVERS)}, got {list(self.maneuvers)}"
            )
        bad = [v for v in self.variants if v not in KNOWN_VARIANTS]
        if bad or not self.variants:
            raise ValueError(
                f"variants must be some of {', '.join(KNOWN_VARIANTS)}, got {list(self.variants)}"
            )
        if len(set(self.maneuvers)) != len(self.maneuvers) or len(set(self.variants)) != len(
            self.variants
        ):
            raise ValueError("maneuvers and variants must not repeat")
        if not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ValueError(f"duration_s must be positive, got {self.duration_s}")
        if self.turbulence not in ("none", "light", "moderate", "severe"):
            raise ValueError(
                f"turbulence must be none, light, moderate or severe, got {self.turbulence!r}"
            )
        if not (0.0 < self.collision_m < self.near_miss_m):
            raise ValueError(
                f"need 0 < collision distance < near-miss distance, got {self.collision_m} and "
                f"{self.near_miss_m} m"
            )
        self.dispersion.check()


@dataclass(frozen=True)
class Draw:
    """Run k's initial conditions: each follower's start and the turbulence seed."""

    starts: tuple[UavStart, ...]  # the leader's first, as in the scenario
    turbulence_seed: int


def draw(sc: Scenario, seed: int, k: int, disp: Dispersion) -> Draw:
    """Run ``k``'s initial conditions for scenario ``sc`` (its leader first, then followers).

    Every variate is drawn whatever the options (a zero SD gives a zero offset), so changing
    one option does not reshuffle the others."""
    from .scenario import UavStart

    ss = np.random.SeedSequence(seed, spawn_key=(k,))
    ic_ss, turb_ss = ss.spawn(2)
    rng = np.random.default_rng(ic_ss)
    leader, followers = sc.uavs[0], sc.uavs[1:]
    n = len(followers)
    order = rng.permutation(n)
    offsets = rng.standard_normal((n, 3))
    turns = rng.uniform(-1.0, 1.0, n)
    if not disp.permute:
        order = np.arange(n)
    psi = math.radians(leader.heading_deg)  # compass: 0 north, 90 east
    along = np.array([math.sin(psi), math.cos(psi)])  # (east, north)
    right = np.array([math.cos(psi), -math.sin(psi)])
    starts = [leader]
    for i, f in enumerate(followers):
        base = followers[int(order[i])]
        e, nn, alt = base.start_enu_m
        d = disp.along_sd_m * offsets[i, 0] * along + disp.cross_sd_m * offsets[i, 1] * right
        heading = (base.heading_deg + disp.heading_spread_deg * turns[i]) % 360.0
        starts.append(
            UavStart(
                f.uav_id,
                (float(e + d[0]), float(nn + d[1]), float(alt + disp.alt_sd_m * offsets[i, 2])),
                float(heading),
                base.airspeed_mps,
            )
        )
    return Draw(tuple(starts), int(turb_ss.generate_state(1)[0] & 0x7FFFFFFF))


def run_scenario(
    sc: Scenario,
    variant: str,
    d: Draw,
    turbulence: str,
    guidance: Mapping[str, Any] | None = None,
    field_modes: int = STUDY_FIELD_MODES,
) -> Scenario:
    """The scenario run k flies: its starts, its air, the variant's tracking mode and the
    ``guidance`` table laid over the formation's (`GuidanceSpec.merged`)."""
    formation = sc.formation
    if guidance:
        spec = formation.guidance.merged(guidance, "--guidance")
        formation = dataclasses.replace(formation, guidance=spec)
    tracking, _, extra = variant.partition("+")
    if extra == "guard":
        spec = formation.guidance.merged({"guard": {"enabled": True}}, variant)
        formation = dataclasses.replace(formation, guidance=spec)
    if tracking == "leader":
        formation = formation.to_leader_tracking()
    return dataclasses.replace(
        sc,
        uavs=d.starts,
        formation=formation,
        turbulence=turbulence,
        gusts="field",
        seed=d.turbulence_seed,
        wind_ned_mps=(0.0, 0.0, 0.0),
        field_modes=field_modes,
    )


@dataclass(frozen=True)
class Task:
    maneuver: str
    variant: str
    run: int
    scenario_path: str


def _result(task: Task, d: Draw, rep: dict[str, Any], aircraft: int, wall_s: float) -> dict:
    f = rep["formation"]
    near = rep["closest_approach"] or {}
    t_conv = f["convergence_time_s"]
    return {
        "maneuver": task.maneuver,
        "variant": task.variant,
        "run": task.run,
        "turbulence_seed": d.turbulence_seed,
        "min_separation_m": rep["min_separation_m"],
        "closest_pair": [near["uav"], near["other"]] if near else None,
        "closest_t_s": near.get("t_s"),
        "closest_phase": None
        if not near
        else "holding"
        if t_conv is not None and near["t_s"] >= t_conv
        else "gathering",
        "collision_episodes": rep["collisions"],
        "guard_yields": rep.get("guard", {}).get("yields", 0),
        "near_miss_episodes": rep["near_misses"],
        "converged": bool(f["converged"]),
        "convergence_time_s": f["convergence_time_s"],
        "aircraft": aircraft,
        "wall_time_s": wall_s,
    }


@dataclass(frozen=True)
class Chunk:
    """Runs of one maneuver flown together in one `batch.BatchRun` (every variant of each)."""

    maneuver: str
    runs: tuple[int, ...]
    variants: tuple[str, ...]
    scenario_path: str


def fly_chunk(chunk: Chunk, settings: Settings, scenario: Scenario | None = None) -> dict:
    """A chunk's runs in the batch engine: ``{"results": [...]}``, one dict per (run, variant)
    (`_result`), in the order of `tasks`; ``scenario`` is the chunk's, already read (a Dask
    worker need not see the scenario files), None reads it from its path. A run's figures do not depend on the chunk it
    is flown in."""
    from .batch import BatchOptions, BatchRun

    sc = scenario if scenario is not None else load(chunk.scenario_path)
    todo: list[tuple[Task, Draw]] = []
    flights = []
    for k in chunk.runs:
        d = draw(sc, settings.seed, k, settings.dispersion)
        for v in chunk.variants:
            todo.append((Task(chunk.maneuver, v, k, chunk.scenario_path), d))
            flights.append(
                run_scenario(sc, v, d, settings.turbulence, settings.guidance, settings.field_modes)
            )
    opts = BatchOptions(
        duration_s=settings.duration_s,
        collision_radius_m=settings.collision_m,
        near_miss_m=settings.near_miss_m,
        track_hz=0.0,  # the reports are all the study reads
    )
    t0 = time.perf_counter()
    reports = BatchRun(flights, opts).run()
    share = (time.perf_counter() - t0) / len(flights)
    return {
        "results": [
            _result(t, d, rep, len(sc.uavs), share)
            for (t, d), rep in zip(todo, reports, strict=True)
        ]
    }


def chunks(settings: Settings, scenarios_dir: Path, workers: int) -> list[Chunk]:
    """The study's runs cut into chunks: per maneuver, at most ``CHUNK_RUNS`` runs, and at
    least as many chunks as ``workers`` when there are runs enough."""
    out: list[Chunk] = []
    size = max(1, min(CHUNK_RUNS, math.ceil(settings.runs / max(1, workers))))
    for m in settings.maneuvers:
        path = str(scenarios_dir / f"{MANEUVERS[m]}.toml")
        for lo in range(0, settings.runs, size):
            runs = tuple(range(lo, min(settings.runs, lo + size)))
            out.append(Chunk(m, runs, tuple(settings.variants), path))
    return out


CHUNK_RUNS = 25
"""Runs per batch at most (x variants x UAVs aircraft: 250 for the paper's study)."""


def tasks(settings: Settings, scenarios_dir: Path) -> list[Task]:
    """Every run of the study in a stable order (maneuver, run, variant: pairs side by side)."""
    out: list[Task] = []
    for m in settings.maneuvers:
        path = str(scenarios_dir / f"{MANEUVERS[m]}.toml")
        for k in range(settings.runs):
            out.extend(Task(m, v, k, path) for v in settings.variants)
    return out


def run_study(
    settings: Settings,
    scenarios_dir: Path,
    workers: int = 1,
    on_result: Callable[[dict[str, Any]], None] | None = None,
    scheduler: str | None = None,
) -> list[dict[str, Any]]:
    """Fly every run (`studies.run_chunks`: here, in ``workers`` local processes or on the Dask
    cluster at ``scheduler``); the results in the order of `tasks`."""
    settings.check()
    todo = tasks(settings, scenarios_dir)
    # a missing or bad scenario, or a --guidance key its formation refuses, fails here,
    # before any flight (ScenarioError, GuidanceSpecError)
    scenarios = {path: load(path) for path in sorted({t.scenario_path for t in todo})}
    for sc in scenarios.values():
        sc.formation.guidance.merged(settings.guidance, "--guidance")
    flown = run_chunks(
        fly_chunk,
        chunks(settings, scenarios_dir, workers),
        settings,
        scenarios,
        workers,
        on_result,
        scheduler,
    )
    by_key = {(r["maneuver"], r["run"], r["variant"]): r for r in flown}
    return [by_key[(t.maneuver, t.run, t.variant)] for t in todo]


def wilson_pct(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """The Wilson score interval of k successes in n trials, in %."""
    from scipy.stats import binomtest

    ci = binomtest(k, n).proportion_ci(confidence_level=level, method="wilson")
    return (100.0 * float(ci.low), 100.0 * float(ci.high))


def mcnemar_exact_p(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value: of the b + c discordant pairs, b went one way."""
    if b + c == 0:
        return 1.0
    from scipy.stats import binomtest

    return float(binomtest(min(b, c), b + c, 0.5).pvalue)


TAIL_SHARE = 0.1
"""The closest share of a cell's runs whose closest pairs are counted (`tail_closest_pairs`)."""


def cell(runs: Sequence[dict[str, Any]], collision_m: float, near_miss_m: float) -> dict[str, Any]:
    """A cell's figures from its runs (all of one maneuver and variant); ``tail_closest_pairs``
    counts the pairs ("a-b") that came closest in the ``tail_runs`` runs (`TAIL_SHARE` of
    them, ties in run order) of the smallest minimum separation."""
    n = len(runs)
    seps = np.array([r["min_separation_m"] for r in runs], dtype=float)
    collided = int(np.sum(seps < collision_m))
    near = int(np.sum(seps < near_miss_m))
    lo, hi = wilson_pct(collided, n)
    p01, p05, p50 = (float(x) for x in np.percentile(seps, [1.0, 5.0, 50.0]))
    # who came closest in the closest tenth of the runs, and when
    tail = [runs[k] for k in np.argsort(seps, kind="stable")[: math.ceil(TAIL_SHARE * n)]]
    pairs: dict[str, int] = {}
    for r in tail:
        if r.get("closest_pair"):
            key = "-".join(str(u) for u in r["closest_pair"])
            pairs[key] = pairs.get(key, 0) + 1
    phases = [r.get("closest_phase") for r in runs]
    return {
        "maneuver": runs[0]["maneuver"],
        "variant": runs[0]["variant"],
        "runs": n,
        "collision_runs": collided,
        "collision_probability_pct": 100.0 * collided / n,
        "collision_probability_ci95_pct": [lo, hi],
        "near_miss_runs": near,
        "near_miss_probability_pct": 100.0 * near / n,
        "min_separation_m_p01": p01,
        "min_separation_m_p05": p05,
        "min_separation_m_p50": p50,
        "collision_episodes_per_run": float(np.mean([r["collision_episodes"] for r in runs])),
        "tail_runs": len(tail),
        "tail_closest_pairs": dict(sorted(pairs.items(), key=lambda kv: (-kv[1], kv[0]))),
        "tail_in_gathering": sum(r.get("closest_phase") == "gathering" for r in tail),
        "closest_in_gathering_pct": 100.0 * phases.count("gathering") / n,
        "converged_runs": sum(bool(r["converged"]) for r in runs),
        "paper_collision_probability_pct": PAPER_TABLE5_PCT[runs[0]["maneuver"]].get(
            runs[0]["variant"]
        ),
    }


def summarise(
    results: Sequence[dict[str, Any]], collision_m: float, near_miss_m: float
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """(cells, paired tests): one cell per (maneuver, variant) in the order first seen; one
    McNemar test per maneuver flown in both variants, on the runs flown in both."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in results:
        groups.setdefault((r["maneuver"], r["variant"]), []).append(r)
    cells = [cell(rs, collision_m, near_miss_m) for rs in groups.values()]
    tests = []
    for m in dict.fromkeys(r["maneuver"] for r in results):
        pri = {r["run"]: r for r in groups.get((m, "priority"), [])}
        lead = {r["run"]: r for r in groups.get((m, "leader"), [])}
        both = sorted(set(pri) & set(lead))
        if not both:
            continue
        p_coll = [pri[k]["min_separation_m"] < collision_m for k in both]
        l_coll = [lead[k]["min_separation_m"] < collision_m for k in both]
        b = sum(p and not q for p, q in zip(p_coll, l_coll, strict=True))
        c = sum(q and not p for p, q in zip(p_coll, l_coll, strict=True))
        tests.append(
            {
                "maneuver": m,
                "pairs": len(both),
                "priority_only": b,
                "leader_only": c,
                "both": sum(p and q for p, q in zip(p_coll, l_coll, strict=True)),
                "mcnemar_exact_p": mcnemar_exact_p(b, c),
            }
        )
    return cells, tests


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f}"


def table(cells: Sequence[dict[str, Any]], tests: Sequence[dict[str, Any]], s: Settings) -> str:
    lines = [
        f"Table 5: runs with a pair closer than {s.collision_m:g} m (collision) and "
        f"{s.near_miss_m:g} m (near miss); {s.duration_s:g} s per run, "
        f"{s.turbulence} turbulence, seed {s.seed}",
        f"{'maneuver':<9}{'variant':<16}{'runs':>5}{'collision %':>13}{'95% CI':>16}"
        f"{'paper %':>9}{'near miss %':>13}{'min sep p01/p05/p50 m':>24}{'coll/run':>10}",
    ]
    for c in cells:
        lo, hi = c["collision_probability_ci95_pct"]
        lines.append(
            f"{c['maneuver']:<9}{c['variant']:<16}{c['runs']:>5}"
            f"{c['collision_probability_pct']:>13.2f}{f'[{lo:.1f}, {hi:.1f}]':>16}"
            f"{_pct(c['paper_collision_probability_pct']):>9}{c['near_miss_probability_pct']:>13.2f}"
            f"{c['min_separation_m_p01']:>10.1f}/{c['min_separation_m_p05']:.1f}"
            f"/{c['min_separation_m_p50']:.1f}{c['collision_episodes_per_run']:>10.3f}"
        )
    lines.append(
        f"who came closest in the {100 * TAIL_SHARE:g} % closest runs (pair x runs; how many of "
        "them in the gathering), and the share of all runs closest in the gathering:"
    )
    for c in cells:
        pairs = ", ".join(f"{p} x{k}" for p, k in c["tail_closest_pairs"].items())
        lines.append(
            f"  {c['maneuver']:<9}{c['variant']:<16}{pairs or '-'} "
            f"({c['tail_in_gathering']} of {c['tail_runs']}); all runs "
            f"{c['closest_in_gathering_pct']:.0f} %"
        )
    for t in tests:
        lines.append(
            f"paired (exact McNemar), {t['maneuver']}: {t['pairs']} pairs, collided under "
            f"priority only {t['priority_only']}, leader only {t['leader_only']}, both "
            f"{t['both']}; p = {t['mcnemar_exact_p']:.3g}"
        )
    return "\n".join(lines)


def settings_dict(s: Settings) -> dict[str, Any]:
    d = dataclasses.asdict(s)
    d["maneuvers"] = list(s.maneuvers)
    d["variants"] = list(s.variants)
    d["guidance"] = dict(s.guidance)
    d["scenarios"] = {m: MANEUVERS[m] for m in s.maneuvers}
    return d


def plot(results: Sequence[dict[str, Any]], s: Settings, path: Path) -> None:
    """One panel per maneuver: the distribution (ECDF) of the runs' minimum separation, one
    line per variant, the collision and near-miss distances marked."""
    from .plots import pyplot, save_png

    plt = pyplot()

    ms = list(dict.fromkeys(r["maneuver"] for r in results))
    cols = min(2, len(ms))
    rows = math.ceil(len(ms) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5.0 * cols, 3.3 * rows), squeeze=False)
    top = max(r["min_separation_m"] for r in results) * 1.05
    for ax, m in zip(axes.flat, ms, strict=False):
        for v in s.variants:
            seps = np.sort(
                [r["min_separation_m"] for r in results if r["maneuver"] == m and r["variant"] == v]
            )
            if len(seps) == 0:
                continue
            ax.step(seps, np.arange(1, len(seps) + 1) / len(seps), where="post", label=v)
        for x, ls, what in ((s.collision_m, "-", "collision"), (s.near_miss_m, "--", "near miss")):
            ax.axvline(x, color="0.4", lw=0.8, ls=ls, label=f"{what} {x:g} m")
        ax.set_xlim(0.0, max(top, 2.0 * s.near_miss_m))
        ax.set_ylim(0.0, 1.02)
        ax.set_xlabel("closest approach of any two UAVs in the run, m")
        ax.set_ylabel("share of runs at or below")
        ax.set_title(m)
        ax.legend(fontsize=7, loc="upper left")
    for ax in list(axes.flat)[len(ms) :]:
        ax.set_visible(False)
    fig.suptitle(f"Minimum separation per run ({s.runs} runs per cell, seed {s.seed})")
    fig.tight_layout()
    save_png(fig, path)
