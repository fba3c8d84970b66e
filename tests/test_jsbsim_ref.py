"""JSBSim reference: the trimmed c172p flies level for 10 s; the step rate is steps over the clock."""

from __future__ import annotations

import math
from typing import Any

import pytest
from numpy.testing import assert_allclose

from sim_autopilot import jsbsim_ref
from sim_autopilot.jsbsim_ref import (
    CRUISE_ALT_MSL_M,
    CRUISE_VC_KTS,
    DT_S,
    jsbsim_fly,
    jsbsim_steps_per_s,
)

KT_MPS = 1852.0 / 3600.0


def test_c172p_stays_in_trimmed_cruise_for_10_s() -> None:
    s = jsbsim_fly(10.0)
    assert_allclose(s["sim_time_s"], 10.0, atol=0.011)
    # Hands-off from a trim: altitude within 10 m, airspeed within 5 kt of 90 kt, wings level.
    assert_allclose(s["alt_msl_m"], CRUISE_ALT_MSL_M, atol=10.0)
    assert s["alt_agl_m"] > 500.0
    assert_allclose(s["airspeed_cal_mps"], CRUISE_VC_KTS * KT_MPS, atol=5.0 * KT_MPS)
    assert 40.0 < s["airspeed_true_mps"] < 55.0
    assert abs(s["climb_rate_mps"]) < 1.0
    assert abs(s["bank_rad"]) < math.radians(5.0)
    assert abs(s["pitch_rad"]) < math.radians(10.0)
    assert 0.3 < s["throttle"] < 1.0
    assert s["engine_rpm"] > 1500.0


def test_zero_seconds_is_the_trim_point_and_jsbsim_is_silent(
    capfd: pytest.CaptureFixture[str],
) -> None:
    capfd.readouterr()
    s = jsbsim_fly(0.0)
    out, err = capfd.readouterr()  # file-descriptor level: catches C++ output too
    assert (out, err) == ("", "")
    assert s["sim_time_s"] == 0.0
    assert_allclose(s["alt_msl_m"], CRUISE_ALT_MSL_M, atol=0.5)
    assert_allclose(s["airspeed_cal_mps"], CRUISE_VC_KTS * KT_MPS, atol=0.05)


class _Clock:
    """A `time` stand-in whose `perf_counter` reads a value the test sets."""

    def __init__(self, start_s: float) -> None:
        self.now_s = start_s
        self.reads = 0

    def perf_counter(self) -> float:
        self.reads += 1
        return self.now_s


# ticks that are powers of two from a start of 1024 s: every clock value is exact, so is the rate
@pytest.mark.parametrize(("n_steps", "tick_s", "rate"), [(2000, 2.0**-12, 4096.0), (7, 0.5, 2.0)])
def test_steps_per_second_is_the_step_count_over_the_clock_interval(
    monkeypatch: pytest.MonkeyPatch, n_steps: int, tick_s: float, rate: float
) -> None:
    """The real c172p steps; the module's clock advances ``tick_s`` per run() call, so the
    interval the function measures is n_steps * tick_s and the rate must be 1 / tick_s,
    whatever this machine's speed. A step too many or too few, or a clock read in the wrong
    place, moves it off."""
    clock = _Clock(1024.0)
    made: list[Any] = []
    trim_end_s: list[float] = []
    real_trimmed = jsbsim_ref._trimmed_c172p

    class _Timed:
        def __init__(self, fdm: Any) -> None:
            self.fdm = fdm
            self.runs = 0

        def run(self) -> bool:
            self.runs += 1
            clock.now_s += tick_s
            return bool(self.fdm.run())

    def trimmed() -> _Timed:
        timed = _Timed(real_trimmed())
        made.append(timed)
        trim_end_s.append(float(timed.fdm["simulation/sim-time-sec"]))
        return timed

    monkeypatch.setattr(jsbsim_ref, "time", clock)
    monkeypatch.setattr(jsbsim_ref, "_trimmed_c172p", trimmed)
    got = jsbsim_steps_per_s(n_steps)
    assert len(made) == 1 and made[0].runs == n_steps
    assert clock.reads == 2  # once before the first step, once after the last
    assert got == rate
    # the timed calls were the model's steps: n_steps x dt of simulated time since the trim
    flown_s = float(made[0].fdm["simulation/sim-time-sec"]) - trim_end_s[0]
    assert_allclose(flown_s, n_steps * DT_S, rtol=0, atol=1e-9)


def test_bad_arguments_are_named() -> None:
    with pytest.raises(ValueError, match="n_steps"):
        jsbsim_steps_per_s(0)
    with pytest.raises(ValueError, match="seconds"):
        jsbsim_fly(float("nan"))
