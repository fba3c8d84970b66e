"""The in-process engine (sim_autopilot.swarm.engine): the daemons' decision code and the
simulated autopilots joined by function calls, judged on the run report."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from sim_autopilot.swarm.engine import EngineOptions, InProcessRun
from sim_autopilot.swarm.scenario import load_scenario

SCEN = Path(__file__).resolve().parent.parent / "mission_files" / "scenarios"


def fly(name: str, duration_s: float, **env: object) -> tuple[dict, InProcessRun]:  # type: ignore[type-arg]
    sc = dataclasses.replace(load_scenario(SCEN / f"{name}.toml"), **env)  # type: ignore[arg-type]
    run = InProcessRun(sc, EngineOptions(duration_s=duration_s))
    return run.run(), run


def test_calm_air_straight_east_forms_the_v_near_its_lower_bound() -> None:
    rep, _ = fly("v5_straight_east", 200.0)
    f = rep["formation"]
    assert rep["mode"] == "inprocess"
    assert f["converged"] is True
    assert f["convergence_time_s"] <= 1.5 * f["convergence_bound_s"]
    assert f["slot_error_rms_m"] <= 0.8
    assert (rep["collisions"], rep["near_misses"]) == (0, 0)
    assert rep["min_separation_m"] >= 30.0
    for v in rep["vehicles"]:
        if v["role"] == "follower":
            assert v["setpoint_rate_hz"] == pytest.approx(50.0, abs=0.5)
            assert v["setpoint_deadline_misses"] == 0


def test_light_turbulence_in_the_shared_field_holds_the_v() -> None:
    rep, _ = fly("v5_straight_east", 240.0, turbulence="light", seed=3)
    f = rep["formation"]
    assert rep["environment"] == {
        "wind_ned_mps": [0.0, 0.0, 0.0],
        "turbulence": "light",
        "gusts": "field",
    }
    assert f["converged"] is True
    assert f["convergence_time_s"] <= 1.5 * f["convergence_bound_s"] + 60.0
    assert f["slot_error_rms_m"] <= 1.5
    assert rep["collisions"] == 0 and rep["min_separation_m"] >= 10.0


def test_a_run_repeats_exactly() -> None:
    _, a = fly("v5_straight_east", 30.0, turbulence="light", seed=5)
    _, b = fly("v5_straight_east", 30.0, turbulence="light", seed=5)
    assert a.tracks is not None and b.tracks is not None
    assert np.array_equal(a.tracks.pos_ned_m, b.tracks.pos_ned_m)
    _, c = fly("v5_straight_east", 30.0, turbulence="light", seed=6)
    assert c.tracks is not None
    assert not np.array_equal(a.tracks.pos_ned_m, c.tracks.pos_ned_m)


def test_bad_options_are_refused_with_the_reason() -> None:
    sc = load_scenario(SCEN / "v5_straight_east.toml")
    with pytest.raises(ValueError, match=r"rate_hz must be within 1\.\.100"):
        InProcessRun(sc, EngineOptions(rate_hz=0.0))
    with pytest.raises(ValueError, match="must divide the autopilot rate 100 Hz"):
        InProcessRun(sc, EngineOptions(rate_hz=30.0))
    with pytest.raises(ValueError, match="latency_cycles must be >= 0"):
        InProcessRun(sc, EngineOptions(latency_cycles=-1))


def test_swarm_sim_run_refuses_bad_arguments_naming_them(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    from sim_autopilot.swarm.cli import main

    scen = str(SCEN / "v5_straight_east.toml")
    for argv, message in (
        (["run", scen, "--wind-ned-mps=0,x,0"], "--wind-ned-mps: expected N,E,D, got '0,x,0'"),
        (["run", scen, "--seed", "-1"], "--seed: seed must be an integer >= 0, got '-1'"),
        (["run", scen, "--duration-s", "0"], "--duration-s must be positive"),
        (["run", scen, "--gusts", "eddies"], "invalid choice: 'eddies'"),
        (["sitl", scen, "--gcs", "tcp:127.0.0.1:14550"], "expected udp:HOST:PORT"),
        (["sitl", scen, "--gcs", "udp:127.0.0.1:0"], "must be 1..65535"),
    ):
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 2
        assert message in capsys.readouterr().err
    assert main(["run", str(tmp_path / "missing.toml")]) == 2
    assert "missing.toml: cannot read" in capsys.readouterr().err


def test_swarm_sim_run_prints_the_summary_and_writes_the_report(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    import json

    from sim_autopilot.swarm.cli import main

    out = tmp_path / "r.json"
    scen = str(SCEN / "v5_straight_east.toml")
    assert main(["run", scen, "--duration-s", "20", "--report", str(out), "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "scenario v5_straight_east: 20 s simulated" in text
    rep = json.loads(out.read_text())
    assert rep["mode"] == "inprocess" and rep["sim_time_s"] == pytest.approx(20.0, abs=0.05)


def test_a_study_can_give_every_companion_its_controller() -> None:
    from sim_autopilot.swarm.ablation import OLD_CONTROLLER, ROWS

    sc = load_scenario(SCEN / "v5_straight_east.toml")
    run = InProcessRun(sc, EngineOptions(controller=OLD_CONTROLLER))
    assert all(core.controller is OLD_CONTROLLER for core in run.cores.values())
    assert OLD_CONTROLLER.gains.kp_per_mps == 0.1 and OLD_CONTROLLER.gains.climb_ff_per_rad == 0.0
    default = InProcessRun(sc)
    assert default.cores[2].controller.gains.kp_per_mps == 0.8
    # the first row of the side-by-side takes every real-air measure back
    before = sc.formation.guidance.merged(ROWS[0][1]).config()
    assert before.slot_frame.value == "heading" and before.reference.bandwidth_radps == 0.0
    assert before.speed_loop.wind_feedforward is False and before.join.widen_per_m == 0.0
    assert before.speed_loop.brake_mps2 == 0.0 and before.join.carrot_ahead is False
    assert before.join.layer_m == 0.0 and before.speed_loop.integral_zone_m == 10.0
    # every row before the last two flies the former 10 m integral zone, every row before
    # the last no speed priority
    for _, table, _ in ROWS[:-2]:
        assert sc.formation.guidance.merged(table).config().speed_loop.integral_zone_m == 10.0
    assert sc.formation.guidance.merged(ROWS[-2][1]).config().speed_loop.integral_zone_m == 3.0
    for _, _, controller in ROWS[:-1]:
        assert controller is not None and controller.gains.speed_priority_ahead_m == math.inf
    assert ROWS[0][2] is OLD_CONTROLLER and OLD_CONTROLLER.limits.pitch_max_rad < 0.35
    # the last row is today's defaults
    assert ROWS[-1][1] == {} and ROWS[-1][2] is None
    assert default.cores[2].controller.gains.speed_priority_ahead_m == 10.0


def test_swarm_sim_run_lays_guidance_over_the_scenario(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import json

    from sim_autopilot.swarm.cli import main

    scen = str(SCEN / "v2_join.toml")
    flown = []
    for extra in (["--guidance", "join.layer_m=0"], []):
        out = tmp_path / f"r{len(flown)}.json"
        argv = ["run", scen, "--duration-s", "5", "--no-progress", "--report", str(out), *extra]
        assert main(argv) == 0
        flown.append(json.loads(out.read_text())["formation"]["guidance"]["join"]["layer_m"])
    assert flown == [0.0, 10.0]
    assert main(["run", scen, "--guidance", "join.layer_x=1"]) == 2
    assert "unknown key 'layer_x'" in capsys.readouterr().err


@pytest.mark.parametrize("rows", ["99", "x", "-1"])
def test_the_side_by_side_refuses_a_row_it_does_not_have(
    rows: str, capsys: pytest.CaptureFixture[str]
) -> None:
    from sim_autopilot.swarm.ablation import main

    with pytest.raises(SystemExit) as e:
        main(["--rows", rows])
    assert e.value.code == 2
    assert "--rows must be" in capsys.readouterr().err
