"""A scenario's autopilot parameters per UAV (`[[uav]] params`, laid over `[params]`): read,
checked, and given to the simulated autopilot of that UAV alone, in the in-process engine, the
batch engine and the SITL processes' parameter files."""

from __future__ import annotations

from pathlib import Path

import pytest

from sim_autopilot.swarm.batch import BatchOptions, BatchRun
from sim_autopilot.swarm.engine import EngineOptions, InProcessRun
from sim_autopilot.swarm.scenario import ScenarioError, load_scenario
from sim_autopilot.swarm.sitl import SitlOptions, SitlRun

SCEN = Path(__file__).resolve().parent.parent / "mission_files" / "scenarios"


def _copy(tmp_path: Path, name: str, uav1_extra: str, params: str = "") -> Path:
    """Scenario ``name`` in tmp_path (mission and formation made absolute), with
    ``uav1_extra`` added to its first [[uav]] table and ``params`` as its [params] body."""
    src = SCEN / f"{name}.toml"
    text = src.read_text()
    for key in ("mission", "formation"):
        if f'{key} = "' not in text:
            continue
        rel = text.split(f'{key} = "', 1)[1].split('"', 1)[0]
        text = text.replace(f'{key} = "{rel}"', f'{key} = "{(src.parent / rel).resolve()}"')
    head, first, rest = text.partition("[[uav]]")
    if "[params]" in head:
        head = head.split("[params]", 1)[0]
    if params:
        head += f"[params]\n{params}\n\n"
    body, sep, tail = rest.partition("[[uav]]")
    p = tmp_path / "s.toml"
    p.write_text(f"{head}{first}{body.rstrip()}\n{uav1_extra}\n\n{sep}{tail}")
    return p


def test_a_uavs_own_parameters_lie_over_the_scenarios(tmp_path: Path) -> None:
    path = _copy(
        tmp_path,
        "v2_formed",
        "params = { THR_MIN = 0.45, THR_MAX = 0.9 }",
        params="ARSPD_CRUISE = 22.0\nTHR_MAX = 0.95",
    )
    sc = load_scenario(path)
    lead, other = sc.ids
    assert sc.params_for(lead) == {"ARSPD_CRUISE": 22.0, "THR_MAX": 0.9, "THR_MIN": 0.45}
    assert sc.params_for(other) == {"ARSPD_CRUISE": 22.0, "THR_MAX": 0.95}
    # the in-process engine's and the batch engine's autopilots are given them
    run = InProcessRun(sc, EngineOptions(duration_s=1.0))
    v1, v2 = run.vehicles[lead].params, run.vehicles[other].params
    assert (v1["THR_MIN"], v1["THR_MAX"], v1["ARSPD_CRUISE"]) == (0.45, 0.9, 22.0)
    assert (v2["THR_MIN"], v2["THR_MAX"], v2["ARSPD_CRUISE"]) == (0.0, 0.95, 22.0)
    batch = BatchRun([sc, sc], BatchOptions(duration_s=1.0))
    thr = [(v.params["THR_MIN"], v.params["THR_MAX"]) for v in batch.vehicles]
    assert thr == [(0.45, 0.9), (0.0, 0.95)] * 2
    # and the SITL processes' parameter files
    sitl = SitlRun(sc, SitlOptions())
    assert (sitl.params_of(lead)["THR_MIN"], sitl.params_of(lead)["THR_MAX"]) == (0.45, 0.9)
    assert "THR_MIN" not in sitl.params_of(other) and sitl.params_of(other)["THR_MAX"] == 0.95


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ("params = 3", "uav #1: params must be a table of autopilot parameters"),
        ("params = { THR_FLOOR = 0.4 }", "uav #1: params: "),
        ('params = { THR_MIN = "low" }', "uav #1: params: "),
        ("params = { THR_MIN = 2.0 }", "uav #1: params: "),
        (
            "params = { THR_MIN = 0.6, THR_MAX = 0.5 }",
            "uav #1 (id 1): THR_MIN 0.6 must be below THR_MAX 0.5",
        ),
    ],
)
def test_bad_uav_parameters_are_refused_naming_the_uav(
    tmp_path: Path, extra: str, message: str
) -> None:
    path = _copy(tmp_path, "v2_formed", extra)
    with pytest.raises(ScenarioError) as e:
        load_scenario(path)
    assert str(e.value).startswith(f"{path}: {message}")


def test_a_band_against_the_scenarios_own_ceiling_is_refused(tmp_path: Path) -> None:
    # the UAV's floor against the scenario's ceiling: the merged values are checked
    path = _copy(tmp_path, "v2_formed", "params = { THR_MIN = 0.8 }", params="THR_MAX = 0.7")
    with pytest.raises(ScenarioError) as e:
        load_scenario(path)
    assert str(e.value) == f"{path}: uav #1 (id 1): THR_MIN 0.8 must be below THR_MAX 0.7"
