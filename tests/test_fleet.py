"""`Fleet`: N aircraft stepped together equal each aircraft stepped alone, below and above the
size (`PARALLEL_MIN_N`) from which the vehicle loop runs on the parallel kernel.

The fleets fly 3 s of simulated time with every aircraft different: start, heading, speed and
body rates, wind, gusts and air density, and one of five command kinds (course/altitude/airspeed
hold, straight-line path, orbit, attitude with throttle, attitude from rate commands). Each
aircraft's arrays are copied into a fleet of one before the big fleet steps, and that fleet of
one is stepped the same number of steps.

The comparison is exact. Both kernels run `_advance_one` for aircraft k on row k of each
array and on nothing else; the loop order (serial, or spread over threads by `prange`) changes
which aircraft is computed when, never the operations of one aircraft; and the kernels are
compiled without fastmath, so those operations are IEEE-exact and the same in both. Any
difference, even in the last bit, is cross-talk between aircraft or a different arithmetic.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from sim_autopilot import autopilot as ap
from sim_autopilot.dynamics import PD, PE, PN, P, R, U
from sim_autopilot.fleet import Fleet

STEPS = 300  # 3 s at dt 0.01 s
_ARRAYS = (
    "x",
    "act",
    "act_cmd",
    "ap",
    "cmd",
    "path",
    "wind_ned",
    "gust_body",
    "rho",
    "aux",
    "work",
)
_COMPARED = ("x", "act", "act_cmd", "ap", "aux")  # what a step writes


def _varied_fleet(n: int, seed: int) -> Fleet:
    """N different aircraft with different commands, in different air."""
    rng = np.random.default_rng(seed)
    start = np.column_stack(
        [
            rng.uniform(-3000.0, 3000.0, n),
            rng.uniform(-3000.0, 3000.0, n),
            -rng.uniform(300, 2000, n),
        ]
    )
    heading = rng.uniform(-math.pi, math.pi, n)
    f = Fleet(start, heading, 22.0)
    # the states themselves: faster or slower than trim, rolling, pitching and yawing
    f.x[:, U] += rng.uniform(-3.0, 5.0, n)
    f.x[:, P : R + 1] += rng.normal(0.0, 0.05, (n, 3))
    f.wind_ned[:] = rng.uniform(-6.0, 6.0, (n, 3)) * np.array([1.0, 1.0, 0.2])
    f.gust_body[:] = rng.normal(0.0, 0.7, (n, 3))
    f.rho[:] = rng.uniform(1.0, 1.25, n)
    # the commands, one of five kinds in turn
    cmd, path = f.cmd, f.path
    cmd[:, ap.C_COURSE] = heading + rng.uniform(-1.5, 1.5, n)
    cmd[:, ap.C_ALT] = -start[:, 2] + rng.uniform(-60.0, 60.0, n)
    cmd[:, ap.C_AIRSPEED] = rng.uniform(15.0, 32.0, n)
    kind = np.arange(n) % 5
    line, orbit, attitude, rates = kind == 1, kind == 2, kind == 3, kind == 4
    direction = rng.uniform(-math.pi, math.pi, n)
    path[line, ap.PA_KIND] = ap.PATH_LINE
    path[line, ap.PA_N] = start[line, 0] + rng.uniform(-200.0, 200.0, int(line.sum()))
    path[line, ap.PA_E] = start[line, 1] + rng.uniform(-200.0, 200.0, int(line.sum()))
    path[line, ap.PA_QN] = np.cos(direction[line])
    path[line, ap.PA_QE] = np.sin(direction[line])
    path[orbit, ap.PA_KIND] = ap.PATH_ORBIT
    path[orbit, ap.PA_N] = start[orbit, 0] + rng.uniform(-300.0, 300.0, int(orbit.sum()))
    path[orbit, ap.PA_E] = start[orbit, 1] + rng.uniform(-300.0, 300.0, int(orbit.sum()))
    path[orbit, ap.PA_RHO] = rng.uniform(100.0, 400.0, int(orbit.sum()))
    path[orbit, ap.PA_DIR] = rng.choice([-1.0, 1.0], int(orbit.sum()))
    for sel in (attitude, rates):
        m = int(sel.sum())
        cmd[sel, ap.C_KIND] = ap.KIND_ATTITUDE
        cmd[sel, ap.C_ROLL] = rng.uniform(-0.6, 0.6, m)
        cmd[sel, ap.C_PITCH] = rng.uniform(-0.1, 0.15, m)
        cmd[sel, ap.C_THRUST] = np.where(rng.random(m) < 0.5, rng.uniform(0.2, 0.9, m), -1.0)
        cmd[sel, ap.C_ROLL_RATE] = rng.uniform(-0.2, 0.2, m)
        cmd[sel, ap.C_PITCH_RATE] = rng.uniform(-0.05, 0.05, m)
    cmd[rates, ap.C_RATE_MODE] = 1.0
    return f


def _alone(f: Fleet, k: int, template: Fleet) -> Fleet:
    """Aircraft k of ``f`` as a fleet of one: a copy of the one-aircraft ``template`` (built
    once: a Fleet's constructor solves a trim per throttle-table entry) holding every array's
    row k, copied."""
    one = copy.deepcopy(template)
    for name in _ARRAYS:
        setattr(one, name, getattr(f, name)[k : k + 1].copy())
    return one


@pytest.fixture
def kernel_calls(monkeypatch: pytest.MonkeyPatch) -> dict[str, int]:
    """Counts of `Fleet.step`'s kernel calls, by kernel (it looks them up at every call)."""
    calls = {"fleet_step": 0, "fleet_step_parallel": 0}

    def counting(name: str) -> Callable[..., None]:
        kernel = getattr(ap, name)

        def call(*args: Any) -> None:
            calls[name] += 1
            kernel(*args)

        return call

    for name in calls:
        monkeypatch.setattr(ap, name, counting(name))
    return calls


def test_the_parallel_kernel_starts_at_64_aircraft() -> None:
    assert ap.PARALLEL_MIN_N == 64


@pytest.mark.parametrize(
    ("n", "kernel"),
    [
        (10, "fleet_step"),
        (63, "fleet_step"),  # one below the threshold
        (64, "fleet_step_parallel"),  # the threshold
        (65, "fleet_step_parallel"),  # the threads' shares are uneven
        (256, "fleet_step_parallel"),
    ],
)
def test_n_aircraft_stepped_together_equal_each_stepped_alone(
    n: int, kernel: str, kernel_calls: dict[str, int]
) -> None:
    fleet = _varied_fleet(n, seed=n)
    start = fleet.x.copy()
    template = Fleet(np.zeros((1, 3)), np.zeros(1), 22.0)
    assert (template.n, template.dt_s, template.time_s) == (1, fleet.dt_s, 0.0)
    for name in ("gains", "prm", "thr_table"):  # the same aircraft and autopilot parameters
        np.testing.assert_array_equal(getattr(template, name), getattr(fleet, name))
    singles = [_alone(fleet, k, template) for k in range(n)]
    fleet.step(STEPS)
    # the fleet ran on the kernel its size calls for, once per step; the singles on the serial one
    assert kernel_calls == {
        "fleet_step": (0 if kernel == "fleet_step_parallel" else STEPS),
        "fleet_step_parallel": (STEPS if kernel == "fleet_step_parallel" else 0),
    }
    for one in singles:
        one.step(STEPS)
    assert kernel_calls["fleet_step"] == n * STEPS + (STEPS if kernel == "fleet_step" else 0)
    assert fleet.time_s == pytest.approx(STEPS * fleet.dt_s, abs=1e-9)
    for name in _COMPARED:
        together = getattr(fleet, name)
        alone = np.concatenate([getattr(one, name) for one in singles])
        assert together.shape == alone.shape
        diff = np.abs(together - alone)
        assert float(diff.max()) == 0.0, (name, np.unravel_index(int(diff.argmax()), diff.shape))
    # and the comparison is not between look-alikes: every aircraft flew, airborne and finite,
    # somewhere of its own
    x = fleet.x
    assert np.isfinite(x).all()
    moved = np.hypot(x[:, PN] - start[:, PN], x[:, PE] - start[:, PE])
    assert (moved > 10.0).all() and (moved < 150.0).all()  # 3 s at 15-37 m/s, winds to 8 m/s
    assert (-x[:, PD] > 200.0).all()
    assert len({tuple(np.round(row, 6)) for row in x}) == n
