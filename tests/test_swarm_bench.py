"""swarm-sim bench: the figures' structure, the cores each block says it used, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from sim_autopilot.autopilot import PARALLEL_MIN_N
from sim_autopilot.swarm.cli import main

SCEN = Path(__file__).resolve().parent.parent / "mission_files" / "scenarios"


def test_a_quick_bench_gives_every_block_with_its_cores(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "bench.json"
    rc = main(
        ["bench", "--quick", "--no-sitl", "--no-companion", "--scenarios", str(SCEN),
         "--json", str(out)]
    )  # fmt: skip
    assert rc == 0
    b = json.loads(out.read_text())
    threads = b["machine"]["numba_threads"]
    assert b["fleet"]["cores"] == {
        n: (threads if int(n) >= PARALLEL_MIN_N else 1) for n in ("1", "10", "100", "1000", "10000")
    }
    assert b["fleet"]["guidance"] is False and b["inprocess"]["guidance"] is True
    assert min(b["fleet"]["aircraft_steps_per_s"].values()) > 0
    assert b["inprocess"]["aircraft"] == 5 and b["inprocess"]["cores"] == 1
    assert b["single_aircraft"]["cores"] == 1 and b["single_aircraft"]["realtime_factor"] > 0
    if b["jsbsim_steps_per_s"]:
        assert b["inprocess_over_jsbsim"] == round(
            b["inprocess"]["aircraft_steps_per_s"] / b["jsbsim_steps_per_s"], 3
        )
    assert b["batch"]["guidance"] is True and b["batch"]["cores"] == threads
    for rates in b["batch"]["aircraft_steps_per_s"].values():  # quick: 1, 10, 100 runs of 5
        assert list(rates) == ["5", "50", "500"] and min(rates.values()) > 0
    assert set(b["batch"]["aircraft_steps_per_s"]) == {"none", "light"}
    assert "sitl" not in b and "companion" not in b and b["quick"] is True
    text = capsys.readouterr().out
    assert "in-process engine with guidance" in text and "N=10000" in text
    assert "batch engine with guidance (light)" in text


def test_bench_names_missing_scenarios_with_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["bench", "--quick", "--scenarios", str(tmp_path)]) == 2
    assert "no v5_straight_east.toml" in capsys.readouterr().err
