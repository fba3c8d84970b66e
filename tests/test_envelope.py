"""swarm-sim envelope: the grid of in-process flights, its summary and its command line."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from sim_autopilot.swarm import envelope
from sim_autopilot.swarm.cli import main
from sim_autopilot.swarm.scenario import load_scenario

SCEN = Path(__file__).resolve().parent.parent / "mission_files" / "scenarios"


def test_wind_from_a_direction_is_the_air_moving_the_other_way() -> None:
    assert envelope.wind_ned(10.0, 0.0) == pytest.approx((-10.0, 0.0, 0.0))  # from the north
    assert envelope.wind_ned(5.0, 90.0) == pytest.approx((0.0, -5.0, 0.0))  # from the east
    h = 7.0 / math.sqrt(2.0)
    assert envelope.wind_ned(7.0, 225.0) == pytest.approx((h, h, 0.0))  # from the south-west
    assert envelope.wind_ned(0.0, 180.0) == (0.0, 0.0, 0.0)


def _flight(w: float, d: float, seed: int, conv: bool, rms: float, sep: float) -> dict:  # type: ignore[type-arg]
    return {
        "wind_mps": w,
        "wind_from_deg": d,
        "turbulence": "light",
        "seed": seed,
        "converged": conv,
        "convergence_time_s": 150.0 + seed if conv else None,
        "slot_error_rms_m": rms if conv else None,
        "min_separation_m": sep,
        "collisions": 1 if sep < 3.0 else 0,
    }


def test_a_cell_reports_the_worst_of_its_seeds() -> None:
    rows = envelope.summarise(
        [
            _flight(5.0, 90.0, 1, True, 0.8, 40.0),
            _flight(5.0, 90.0, 2, True, 1.4, 31.0),
            _flight(5.0, 90.0, 3, False, 0.0, 2.5),
            _flight(10.0, 90.0, 1, False, 0.0, 12.0),
        ]
    )
    assert rows[0] == {
        "wind_mps": 5.0,
        "wind_from_deg": 90.0,
        "turbulence": "light",
        "seeds": 3,
        "formed": 2,
        "slot_error_rms_m": 1.4,
        "convergence_time_s": 152.0,
        "min_separation_m": 2.5,
        "collisions": 1,
    }
    assert rows[1]["formed"] == 0 and rows[1]["slot_error_rms_m"] is None
    text = envelope.table(rows)
    assert "  2/3 " in text and "   -" in text


def test_the_grid_flies_calm_air_once_and_each_flight_as_alone() -> None:
    sc = load_scenario(SCEN / "v5_straight_east.toml")
    flights = envelope.run_grid(sc, [0.0, 6.0], [90.0, 270.0], ["none"], [1], 20.0, workers=2)
    assert [(f["wind_mps"], f["wind_from_deg"]) for f in flights] == [
        (0.0, 90.0),
        (6.0, 90.0),
        (6.0, 270.0),
    ]
    alone = envelope.fly_cell(sc, envelope.Cell(6.0, 270.0, "none", 1), 20.0)
    assert flights[2] == alone  # a worker process flies it as this process does
    assert flights[1]["min_separation_m"] != flights[2]["min_separation_m"]  # the wind matters


def test_the_command_prints_the_table_and_writes_json_and_png(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    scen = str(SCEN / "v5_straight_east.toml")
    argv = ["envelope", scen, "--wind-mps", "0", "--turbulence", "none", "--duration-s", "10"]
    assert main([*argv, "--workers", "1", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "envelope of v5_straight_east: 1 flights of 10 s" in out
    doc = json.loads((tmp_path / "envelope.json").read_text())
    assert len(doc["cells"]) == 1 and len(doc["flights"]) == 1
    assert (tmp_path / "envelope.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            ["--wind-mps", "5,x"],
            "--wind-mps must be a comma-separated list of numbers within 0..30",
        ),
        (["--wind-from-deg", "400"], "--wind-from-deg must be a comma-separated list"),
        (["--turbulence", "gale"], "--turbulence must be a comma-separated list of none, light"),
        (["--seeds", "1.5"], "--seeds must be a comma-separated list of whole numbers"),
        (["--workers", "0"], "--workers must be >= 1"),
    ],
)
def test_bad_arguments_exit_2_naming_the_flag(
    args: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as e:
        main(["envelope", str(SCEN / "v5_straight_east.toml"), *args])
    assert e.value.code == 2
    assert message in capsys.readouterr().err
