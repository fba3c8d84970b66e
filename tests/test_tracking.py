"""swarm-sim tracking (Figs. 7-8): the settling time and the geometry by hand, the laws' step
responses in flight, and the command."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from sim_autopilot.swarm import tracking as tk
from sim_autopilot.swarm.cli import main


def test_settling_time_on_hand_made_errors() -> None:
    t = np.arange(7, dtype=float)
    e = np.array([10.0, 5.0, 2.0, 0.5, -1.2, 0.8, 0.3])
    assert tk.settling_time_s(t, e, 1.0) == 5.0  # last outside at t = 4 (-1.2)
    assert tk.settling_time_s(t, e, 1.3) == 3.0
    assert tk.settling_time_s(t, e, 20.0) == 0.0  # inside from the first sample
    assert tk.settling_time_s(t, np.array([5, 0, 0, 0, 0, 0, 2.0]), 1.0) is None  # out at the end
    assert tk.settling_time_s(t, np.array([3, 1, 1, 1, 1, 1, 1.0]), 1.0) == 1.0  # on the band: in


def test_the_circle_target_by_hand() -> None:
    s = tk.TrackSettings(shape="circle", radius_m=500.0, speed_mps=20.0, altitude_m=1000.0)
    quarter = (math.pi / 2) * 500.0 / 20.0  # a quarter turn, clockwise from heading east
    pos, vel, bank, yaw, rate = tk.Target(s).at(quarter)
    assert pos == pytest.approx([-500.0, 500.0, -1000.0])
    assert vel == pytest.approx([-20.0, 0.0, 0.0], abs=1e-9)  # heading south
    assert yaw == pytest.approx(math.pi)
    assert rate == pytest.approx(0.04)
    assert math.degrees(bank) == pytest.approx(math.degrees(math.atan(400.0 / (9.80665 * 500))))
    # the slot, 30 m behind on the chord, runs on a circle of radius sqrt(500^2 + 30^2)
    r_slot = math.hypot(500.0, 30.0)
    on = np.array([-500.0 + r_slot, 0.0, -1000.0])
    assert tk.Target(s).slot_path_error_m(on) == pytest.approx(0.0, abs=1e-9)
    assert tk.Target(s).slot_path_error_m(on - [4.0, 0, 0]) == pytest.approx(4.0)  # inside


@pytest.mark.parametrize("shape", tk.SHAPES)
def test_the_follower_starts_the_step_to_the_right_of_its_slot(shape: str) -> None:
    s = tk.TrackSettings(shape=shape, step_m=10.0)
    p, heading = tk.start_ned(s)
    assert heading == pytest.approx(math.pi / 2)
    assert float(tk.Target(s).slot_path_error_m(p)) == pytest.approx(10.0)
    if shape == "line":
        assert p == pytest.approx([-10.0, -30.0, -1000.0])  # 10 m south of a line flown east


def test_pure_pursuit_settles_first_and_pn_later_on_a_line() -> None:
    s = tk.TrackSettings(shape="line", laws=("pp", "pn"), duration_s=30.0)
    pp, pn = tk.run(s)
    # measured: PP 4.0 s with 0.04 m overshoot, PN 17.9 s (its pursuit bias is 0.5 1/s)
    assert pp["settling_time_s"] is not None and pp["settling_time_s"] <= 8.0
    assert pp["overshoot_m"] < 1.0
    assert pn["settling_time_s"] is not None
    assert pn["settling_time_s"] >= pp["settling_time_s"] + 5.0
    assert abs(pp["error_m"][0] - 10.0) < 0.5  # the step as flown


def test_the_command_prints_writes_and_plots(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "t.json"
    rc = main(
        [
            "tracking",
            "circle",
            "--laws",
            "ngl",
            "--duration-s",
            "20",
            "--json",
            str(out),
            "--plot",
            str(tmp_path),
        ]
    )
    assert rc == 0
    text = capsys.readouterr().out
    assert "circle of radius 500 m" in text and "NGL" in text
    doc = json.loads(out.read_text())
    assert doc["settings"]["shape"] == "circle" and doc["settings"]["radius_m"] == 500.0
    (law,) = doc["laws"]
    assert law["law"] == "ngl" and 2.0 <= law["settling_time_s"] <= 8.0  # measured 4.1 s
    assert (tmp_path / "tracking_circle.png").stat().st_size > 10_000


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (["square"], "invalid choice"),
        (["line", "--laws", "pp,lqr"], "--laws"),
        (["circle", "--radius-m", "10"], "radius_m"),
        (["line", "--band-m", "0"], "band_m"),
    ],
)
def test_bad_arguments_are_named_with_exit_2(
    args: list[str], match: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as e:
        main(["tracking", *args])
    assert e.value.code == 2
    assert match in capsys.readouterr().err
