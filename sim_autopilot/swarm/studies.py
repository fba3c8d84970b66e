"""Running a study's flights: in this process, in local worker processes, or on Dask.

`swarm-sim montecarlo` and `swarm-sim sensitivity` are both lists of independent in-process
flights (tasks) whose results are JSON-ready dicts. This module flies such a list and hands the
results back in the order of the tasks, whatever runs them:
- one worker: here, one after the other;
- ``workers`` > 1: a `ProcessPoolExecutor` of that many processes on this machine;
- ``scheduler`` (a Dask distributed scheduler's address, ``tcp://host:8786``; the ``cluster``
  extra): one Dask task per flight on that cluster's workers, the scenarios scattered to them
  once (a worker needs this package and its ``sim`` extra, not the scenario files).
A task's result depends only on the task and the settings (its seeds come from them), so the
three ways give the same results.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from typing import TYPE_CHECKING, Any, Protocol, TypeVar

if TYPE_CHECKING:  # the simulator is imported where a flight needs it (the sim extra)
    from .scenario import Scenario

CONNECT_TIMEOUT_S = 10.0
"""How long to try to reach a Dask scheduler before giving up."""

PHYSICS_HZ = 100.0
"""The autopilot's rate (for the aircraft-steps figure)."""


class HasScenario(Protocol):
    """A task: it names the scenario file it flies."""

    @property
    def scenario_path(self) -> str: ...


T = TypeVar("T", bound=HasScenario)
S = TypeVar("S")
Result = dict[str, Any]


@functools.lru_cache(maxsize=8)
def load(path: str) -> Scenario:
    """A scenario file, read once per process."""
    from .scenario import load_scenario

    return load_scenario(path)


def check_field_modes(n: object) -> None:
    """A study's ``field_modes``: an integer >= 32, else ValueError naming it."""
    if isinstance(n, bool) or not (isinstance(n, int) and n >= 32):
        raise ValueError(f"field_modes must be an integer >= 32, got {n!r}")


def _fly_packed(args: tuple[Callable[..., Result], Any, Any]) -> Result:
    fn, task, settings = args
    return fn(task, settings, None)


def worker_threads(n: int) -> None:
    """A worker process's numba thread count (its share of the machine's cores)."""
    import numba

    numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))  # type: ignore[attr-defined]


def run_tasks(
    fly: Callable[[T, S, Scenario | None], Result],
    todo: Sequence[T],
    settings: S,
    scenarios: Mapping[str, Scenario],
    workers: int = 1,
    on_result: Callable[[Result], None] | None = None,
    scheduler: str | None = None,
) -> list[Result]:
    """``fly(task, settings, scenario)`` for every task, in the order of ``todo``.

    ``fly`` must be a module-level function (it travels to worker processes by name); given
    None for the scenario it reads the task's file itself (`load`). ``scenarios`` maps every
    task's scenario path to the scenario, already read and checked by the caller."""
    if scheduler is not None:
        return _run_on_dask(scheduler, fly, todo, settings, scenarios, on_result)
    results: Iterable[Result]
    if workers <= 1:
        results = (fly(t, settings, scenarios[t.scenario_path]) for t in todo)
        return _collect(results, on_result)
    # spawned, not forked: the batch engine's kernels run on OpenMP threads, which a fork
    # cannot carry into the child; and each worker gets its share of the cores' threads
    threads = max(1, (os.cpu_count() or 1) // workers)
    pool = ProcessPoolExecutor(
        max_workers=workers,
        mp_context=get_context("spawn"),
        initializer=worker_threads,
        initargs=(threads,),
    )
    try:
        results = pool.map(_fly_packed, [(fly, t, settings) for t in todo])
        out = _collect(results, on_result)
    except BaseException:
        # Ctrl-C, SIGTERM or a failed task: the workers are stopped now, not after their
        # chunks (a pool's own shutdown waits for the running ones)
        workers_now = list(getattr(pool, "_processes", {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for proc in workers_now:
            proc.terminate()
        for proc in workers_now:
            proc.join(timeout=5.0)
        raise
    pool.shutdown(wait=True)
    return out


def run_chunks(
    fly_chunk: Callable[[T, S, Scenario | None], Result],
    todo: Sequence[T],
    settings: S,
    scenarios: Mapping[str, Scenario],
    workers: int = 1,
    on_result: Callable[[Result], None] | None = None,
    scheduler: str | None = None,
) -> list[Result]:
    """`run_tasks` for chunks of runs: ``fly_chunk`` returns ``{"results": [...]}``; the
    results of every chunk, in order, each handed to ``on_result`` as its chunk ends."""
    each = None
    if on_result is not None:
        report = on_result

        def each(chunk_result: Result) -> None:
            for r in chunk_result["results"]:
                report(r)

    parts = run_tasks(fly_chunk, todo, settings, scenarios, workers, each, scheduler)
    return [r for p in parts for r in p["results"]]


def _run_on_dask(
    address: str,
    fly: Callable[[T, S, Scenario | None], Result],
    todo: Sequence[T],
    settings: S,
    scenarios: Mapping[str, Scenario],
    on_result: Callable[[Result], None] | None,
) -> list[Result]:
    from distributed import Client

    with Client(address, set_as_default=False, timeout=CONNECT_TIMEOUT_S) as client:
        shipped = {p: client.scatter(sc, broadcast=True) for p, sc in scenarios.items()}
        futures = [
            client.submit(fly, t, settings, shipped[t.scenario_path], pure=False) for t in todo
        ]
        try:
            return _collect((f.result() for f in futures), on_result)
        finally:
            client.cancel(futures)


def _collect(results: Iterable[Result], on_result: Callable[[Result], None] | None) -> list[Result]:
    out: list[Result] = []
    for r in results:
        out.append(r)
        if on_result is not None:
            on_result(r)
    return out


def aircraft_steps_per_s(results: Sequence[Result], duration_s: float, wall_s: float) -> float:
    """Autopilot steps (one aircraft, one 100 Hz physics step) per wall second of a study whose
    results each give their ``aircraft``."""
    steps = sum(r["aircraft"] for r in results) * duration_s * PHYSICS_HZ
    return steps / wall_s if wall_s > 0 else float("inf")
