"""JSBSim reference: the trimmed c172p flies level for 10 s, and the step timer returns a rate."""

from __future__ import annotations

import math

import pytest
from numpy.testing import assert_allclose

from sim_autopilot.jsbsim_ref import CRUISE_ALT_MSL_M, CRUISE_VC_KTS, jsbsim_fly, jsbsim_steps_per_s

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


def test_steps_per_second_is_a_plausible_rate() -> None:
    rate = jsbsim_steps_per_s(2000)
    # A c172p step costs microseconds to a millisecond on any machine this runs on.
    assert 1e3 < rate < 1e7


def test_bad_arguments_are_named() -> None:
    with pytest.raises(ValueError, match="n_steps"):
        jsbsim_steps_per_s(0)
    with pytest.raises(ValueError, match="seconds"):
        jsbsim_fly(float("nan"))
