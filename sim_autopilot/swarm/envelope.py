"""`swarm-sim envelope`: where a formation can be flown, over wind speed × direction × turbulence.

Every cell of the grid is one flight of the batch engine (`batch.BatchRun`) of the same
scenario with its environment replaced: a steady wind of the given speed blowing *from* the given
direction (meteorological convention: 0° from the north, 90° from the east), the given
turbulence level in the shared field, and each of the given seeds. A cell reports, over its
seeds, the worst of each figure: the slot error rms after convergence (None when the V never
formed), the maximum, the closest approach of any two UAVs over the whole run and the
convergence time, with the count of seeds in which the V formed. The flights of one
turbulence level (one convergence radius) are flown together, in as many batches as there are
workers (`concurrent.futures` processes); a flight's figures do not depend on its batch.

The table is printed; ``--out DIR`` writes ``envelope.json`` (every flight's figures) and, with
the plot extra, ``envelope.png`` (one panel per turbulence level: slot rms by wind speed and
direction, the minimum separation written in each cell).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from .batch import BatchOptions, BatchRun
from .metrics import CONVERGE_RADIUS_BY_TURBULENCE_M
from .scenario import Scenario, load_scenario
from .studies import worker_threads


@dataclass(frozen=True)
class Cell:
    wind_mps: float
    wind_from_deg: float
    turbulence: str
    seed: int


def wind_ned(speed_mps: float, from_deg: float) -> tuple[float, float, float]:
    """The air's velocity, NED m/s, of a wind of ``speed_mps`` blowing from ``from_deg``."""
    a = math.radians(from_deg)
    n, e = -speed_mps * math.cos(a), -speed_mps * math.sin(a)
    return (n + 0.0, e + 0.0, 0.0)  # (+0.0: no negative zeros in the report)


def _flown(sc: Scenario, cell: Cell) -> Scenario:
    return dataclasses.replace(
        sc,
        wind_ned_mps=wind_ned(cell.wind_mps, cell.wind_from_deg),
        turbulence=cell.turbulence,
        seed=cell.seed,
        gusts="field",
    )


def fly_cells(sc: Scenario, cells: Sequence[Cell], duration_s: float) -> list[dict[str, Any]]:
    """Flights of ``sc`` in each cell's air (those of one turbulence level in one batch);
    their figures as JSON-ready dicts, in the order of ``cells``."""
    out: dict[int, dict[str, Any]] = {}
    for turb in dict.fromkeys(c.turbulence for c in cells):
        idx = [k for k, c in enumerate(cells) if c.turbulence == turb]
        radius = CONVERGE_RADIUS_BY_TURBULENCE_M[turb]
        runs = [_flown(sc, cells[k]) for k in idx]
        opts = BatchOptions(duration_s=duration_s, converge_radius_m=radius, track_hz=0.0)
        for k, rep in zip(idx, BatchRun(runs, opts).run(), strict=True):
            f = rep["formation"]
            out[k] = {
                **dataclasses.asdict(cells[k]),
                "converge_radius_m": radius,
                "converged": bool(f["converged"]),
                "convergence_time_s": f["convergence_time_s"],
                "convergence_bound_s": f["convergence_bound_s"],
                "slot_error_rms_m": f["slot_error_rms_m"],
                "slot_error_max_m": f["slot_error_max_m"],
                "min_separation_m": rep["min_separation_m"],
                "collisions": rep["collisions"],
                "near_misses": rep["near_misses"],
            }
    return [out[k] for k in range(len(cells))]


def fly_cell(sc: Scenario, cell: Cell, duration_s: float) -> dict[str, Any]:
    """One flight of ``sc`` in the cell's air; its figures as a JSON-ready dict."""
    return fly_cells(sc, [cell], duration_s)[0]


@functools.lru_cache(maxsize=4)
def _load(path: str) -> Scenario:
    return load_scenario(path)


def _task(args: tuple[str, tuple[Cell, ...], float]) -> list[dict[str, Any]]:
    path, cells, duration_s = args
    return fly_cells(_load(path), cells, duration_s)


def run_grid(
    sc: Scenario,
    winds_mps: Sequence[float],
    from_degs: Sequence[float],
    turbulences: Sequence[str],
    seeds: Sequence[int],
    duration_s: float,
    workers: int,
) -> list[dict[str, Any]]:
    """Every flight of the grid (calm air is flown once per turbulence and seed, not per
    direction), in a stable order. Worker processes read the scenario again from its file."""
    cells: list[Cell] = []
    for turb in turbulences:
        for w in winds_mps:
            for d in from_degs if w > 0.0 else from_degs[:1]:
                cells.extend(Cell(float(w), float(d), turb, int(s)) for s in seeds)
    if workers <= 1 or len(cells) == 1:
        return fly_cells(sc, cells, duration_s)
    size = math.ceil(len(cells) / workers)
    parts = [tuple(cells[k : k + size]) for k in range(0, len(cells), size)]
    tasks = [(str(sc.path), part, duration_s) for part in parts]
    with ProcessPoolExecutor(
        max_workers=workers,
        mp_context=get_context("spawn"),
        initializer=worker_threads,
        initargs=(max(1, (os.cpu_count() or 1) // workers),),
    ) as pool:
        return [r for part in pool.map(_task, tasks) for r in part]


def summarise(flights: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per cell (wind, direction, turbulence): the worst figures over its seeds."""
    rows: dict[tuple[float, float, str], list[dict[str, Any]]] = {}
    for fl in flights:
        rows.setdefault((fl["wind_mps"], fl["wind_from_deg"], fl["turbulence"]), []).append(fl)
    out = []
    for (w, d, turb), fls in rows.items():
        formed = [f for f in fls if f["converged"]]
        out.append(
            {
                "wind_mps": w,
                "wind_from_deg": d,
                "turbulence": turb,
                "seeds": len(fls),
                "formed": len(formed),
                "slot_error_rms_m": max(f["slot_error_rms_m"] for f in formed) if formed else None,
                "convergence_time_s": max(f["convergence_time_s"] for f in formed)
                if formed
                else None,
                "min_separation_m": min(f["min_separation_m"] for f in fls),
                "collisions": sum(f["collisions"] for f in fls),
            }
        )
    return out


def table(rows: list[dict[str, Any]]) -> str:
    def fmt(v: object, spec: str) -> str:
        width = int(spec.split(".")[0])
        return f"{'-':>{width}}" if v is None else format(v, spec)

    lines = [
        f"{'turbulence':<10} {'wind m/s':>8} {'from deg':>8} {'formed':>7} {'rms m':>6} "
        f"{'conv s':>7} {'min sep m':>9} {'coll':>5}"
    ]
    for r in rows:
        lines.append(
            f"{r['turbulence']:<10} {r['wind_mps']:>8g} {r['wind_from_deg']:>8g} "
            f"{r['formed']:>3}/{r['seeds']:<3} {fmt(r['slot_error_rms_m'], '6.2f')} "
            f"{fmt(r['convergence_time_s'], '7.1f')} {r['min_separation_m']:>9.1f} "
            f"{r['collisions']:>5}"
        )
    return "\n".join(lines)


def plot(rows: list[dict[str, Any]], path: Path, title: str) -> None:
    """One panel per turbulence level: slot rms by wind speed (rows) and direction (columns)."""
    from .plots import pyplot, save_png

    plt = pyplot()
    import numpy as np

    turbs = list(dict.fromkeys(r["turbulence"] for r in rows))
    winds = sorted({r["wind_mps"] for r in rows})
    dirs = sorted({r["wind_from_deg"] for r in rows})
    fig, axes = plt.subplots(1, len(turbs), figsize=(4.2 * len(turbs), 3.6), squeeze=False)
    for ax, turb in zip(axes[0], turbs, strict=True):
        grid = np.full((len(winds), len(dirs)), np.nan)
        for r in rows:
            if r["turbulence"] != turb:
                continue
            i = winds.index(r["wind_mps"])
            cols = range(len(dirs)) if r["wind_mps"] == 0.0 else [dirs.index(r["wind_from_deg"])]
            for j in cols:
                grid[i, j] = np.nan if r["slot_error_rms_m"] is None else r["slot_error_rms_m"]
                ax.text(
                    j,
                    i,
                    f"{r['min_separation_m']:.0f} m" + ("" if r["formed"] else "\nno V"),
                    ha="center",
                    va="center",
                    fontsize=7,
                )
        im = ax.imshow(grid, origin="lower", cmap="viridis_r", vmin=0.0, vmax=3.0, aspect="auto")
        ax.set_xticks(range(len(dirs)), [f"{d:g}" for d in dirs])
        ax.set_yticks(range(len(winds)), [f"{w:g}" for w in winds])
        ax.set_xlabel("wind from, deg")
        ax.set_ylabel("wind, m/s")
        ax.set_title("calm air" if turb == "none" else f"{turb} turbulence")
        fig.colorbar(im, ax=ax, label="slot rms, m (blank: no V)")
    fig.suptitle(f"{title}: slot rms (colour) and closest approach (text)")
    fig.tight_layout()
    save_png(fig, path)
