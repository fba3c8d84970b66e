"""swarm-sim montecarlo (Table 5): the draws, the statistics on hand-worked cases, the command."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from sim_autopilot.swarm import montecarlo as mc
from sim_autopilot.swarm.cli import main
from sim_autopilot.swarm.scenario import load_scenario

SCEN = Path(__file__).resolve().parent.parent / "mission_files" / "scenarios"
Z = 1.959963984540054  # the 97.5 % normal quantile


def test_wilson_interval_matches_the_hand_worked_formula() -> None:
    # 0 of 10: centre = half-width = (z^2/2n) / (1 + z^2/n) = 0.19208/1.38415 = 0.13877
    lo, hi = mc.wilson_pct(0, 10)
    assert lo == pytest.approx(0.0, abs=1e-9)
    assert hi == pytest.approx(27.75, abs=0.01)
    # 5 of 10: 0.5 +- z sqrt(0.025 + z^2/400) / 1.38415 = 0.5 +- 0.26342
    lo, hi = mc.wilson_pct(5, 10)
    assert (lo, hi) == pytest.approx((23.66, 76.34), abs=0.01)
    # 1 of 4 by the formula written out
    n, p = 4, 0.25
    c = (p + Z * Z / (2 * n)) / (1 + Z * Z / n)
    h = Z * math.sqrt(p * (1 - p) / n + Z * Z / (4 * n * n)) / (1 + Z * Z / n)
    assert mc.wilson_pct(1, 4) == pytest.approx((100 * (c - h), 100 * (c + h)), abs=1e-6)


def test_exact_mcnemar_on_hand_worked_counts() -> None:
    assert mc.mcnemar_exact_p(0, 6) == pytest.approx(2 * 0.5**6)  # 0.03125
    assert mc.mcnemar_exact_p(2, 8) == pytest.approx(2 * (1 + 10 + 45) / 1024)  # 0.109375
    assert mc.mcnemar_exact_p(0, 5) == pytest.approx(0.0625)
    assert mc.mcnemar_exact_p(3, 3) == pytest.approx(1.0)
    assert mc.mcnemar_exact_p(0, 0) == 1.0  # no discordant pair: no evidence either way


def _run(
    man: str,
    var: str,
    k: int,
    sep: float,
    episodes: int = 0,
    pair: tuple[int, int] = (1, 2),
    phase: str = "gathering",
) -> dict[str, Any]:
    return {
        "maneuver": man,
        "variant": var,
        "run": k,
        "min_separation_m": sep,
        "collision_episodes": episodes,
        "converged": True,
        "closest_pair": list(pair),
        "closest_phase": phase,
    }


def test_a_cell_counts_runs_below_the_distances_and_takes_percentiles() -> None:
    runs = [
        _run("cruise", "priority", 0, 2.0, 2),
        _run("cruise", "priority", 1, 5.0),
        _run("cruise", "priority", 2, 12.0),
        _run("cruise", "priority", 3, 40.0),
        _run("cruise", "priority", 4, 3.0),  # exactly the collision distance: not closer
    ]
    c = mc.cell(runs, 3.0, 10.0)
    assert c["runs"] == 5
    assert c["collision_runs"] == 1 and c["collision_probability_pct"] == pytest.approx(20.0)
    assert c["near_miss_runs"] == 3 and c["near_miss_probability_pct"] == pytest.approx(60.0)
    # sorted 2, 3, 5, 12, 40; linear percentiles at positions 0.04, 0.2 and 2
    assert c["min_separation_m_p01"] == pytest.approx(2.04)
    assert c["min_separation_m_p05"] == pytest.approx(2.2)
    assert c["min_separation_m_p50"] == pytest.approx(5.0)
    assert c["collision_episodes_per_run"] == pytest.approx(0.4)
    assert c["collision_probability_ci95_pct"] == pytest.approx(list(mc.wilson_pct(1, 5)))
    assert c["paper_collision_probability_pct"] == 1.31
    # the closest tenth of 5 runs is ceil(0.5) = 1 run: the 2 m one, pair 1-2; all gathering
    assert (c["tail_runs"], c["tail_closest_pairs"], c["tail_in_gathering"]) == (1, {"1-2": 1}, 1)
    assert c["closest_in_gathering_pct"] == 100.0


def test_the_tail_counts_the_closest_pairs_of_the_closest_tenth() -> None:
    # 20 runs: separations 20, 19, .., 1 m; the closest two (1 and 2 m, runs 19 and 18) came
    # closest as 2-4 and 4-5; the others as 1-2; runs 0..4 came closest while holding
    runs = [
        _run(
            "turn",
            "priority",
            k,
            20.0 - k,
            pair=(2, 4) if k == 19 else (4, 5) if k == 18 else (1, 2),
            phase="holding" if k < 5 else "gathering",
        )
        for k in range(20)
    ]
    c = mc.cell(runs, 3.0, 10.0)
    assert (c["tail_runs"], c["tail_closest_pairs"]) == (2, {"2-4": 1, "4-5": 1})
    assert c["tail_in_gathering"] == 2
    assert c["closest_in_gathering_pct"] == 75.0


def test_the_paired_test_counts_the_discordant_runs() -> None:
    pri = [1.0, 2.0, 30.0, 30.0, 30.0, 30.0, 30.0, 30.0]  # runs 0 and 1 collide
    lead = [1.5, 30.0, 2.0, 2.5, 1.0, 0.5, 2.9, 30.0]  # runs 0, 2..6 collide
    runs = [_run("turn", "priority", k, s) for k, s in enumerate(pri)]
    runs += [_run("turn", "leader", k, s) for k, s in enumerate(lead)]
    cells, tests = mc.summarise(runs, 3.0, 10.0)
    assert [(c["variant"], c["collision_runs"]) for c in cells] == [("priority", 2), ("leader", 6)]
    assert tests == [
        {
            "maneuver": "turn",
            "pairs": 8,
            "priority_only": 1,
            "leader_only": 5,
            "both": 1,
            "mcnemar_exact_p": pytest.approx(2 * (1 + 6) / 64),
        }
    ]


def test_without_dispersion_every_run_starts_from_table_4() -> None:
    sc = load_scenario(SCEN / "v5_straight_east.toml")
    still = mc.Dispersion(0.0, 0.0, 0.0, 0.0, permute=False)
    for k in (0, 7):
        d = mc.draw(sc, 1, k, still)
        assert d.starts == sc.uavs
    # permuted only: the followers' start points are Table 4's, in another order
    shuffled = mc.Dispersion(0.0, 0.0, 0.0, 0.0, permute=True)
    seen = set()
    for k in range(30):
        d = mc.draw(sc, 1, k, shuffled)
        assert d.starts[0] == sc.uavs[0]  # the leader where its scenario says
        assert [u.uav_id for u in d.starts] == [1, 2, 3, 4, 5]
        points = [u.start_enu_m for u in d.starts[1:]]
        assert sorted(points) == sorted(u.start_enu_m for u in sc.uavs[1:])
        seen.add(tuple(points))
    assert len(seen) > 10  # 24 orders possible


def test_the_offsets_have_the_spread_asked_for_and_run_k_is_always_the_same() -> None:
    sc = load_scenario(SCEN / "v5_straight_east.toml")  # the leader heads east
    disp = mc.Dispersion(150.0, 60.0, 10.0, 45.0, permute=False)
    along, cross, up, turn = [], [], [], []
    for k in range(400):
        d = mc.draw(sc, 3, k, disp)
        for u, base in zip(d.starts[1:], sc.uavs[1:], strict=True):
            along.append(u.start_enu_m[0] - base.start_enu_m[0])  # east
            cross.append(base.start_enu_m[1] - u.start_enu_m[1])  # right of east: south
            up.append(u.start_enu_m[2] - base.start_enu_m[2])
            turn.append((u.heading_deg - base.heading_deg + 180.0) % 360.0 - 180.0)
    # 1600 samples: the sample SD is within 4 % of the true one (about 2.3 standard errors)
    assert np.std(along) == pytest.approx(150.0, rel=0.04)
    assert np.std(cross) == pytest.approx(60.0, rel=0.04)
    assert np.std(up) == pytest.approx(10.0, rel=0.04)
    assert max(np.abs(turn)) <= 45.0 and max(np.abs(turn)) > 44.0
    assert np.std(turn) == pytest.approx(45.0 / math.sqrt(3.0), rel=0.04)  # uniform +-45
    assert abs(np.mean(along)) < 15.0 and abs(np.mean(cross)) < 6.0
    a, b = mc.draw(sc, 3, 5, disp), mc.draw(sc, 3, 5, disp)
    assert a == b
    assert mc.draw(sc, 4, 5, disp) != a and mc.draw(sc, 3, 6, disp) != a


def test_the_variants_share_starts_and_air() -> None:
    sc = load_scenario(SCEN / "v5_level_turn.toml")
    d = mc.draw(sc, 1, 2, mc.Dispersion())
    pri = mc.run_scenario(sc, "priority", d, "light")
    lead = mc.run_scenario(sc, "leader", d, "light")
    assert pri.uavs == lead.uavs == d.starts
    assert pri.seed == lead.seed == d.turbulence_seed and pri.gusts == "field"
    assert pri.field_modes == lead.field_modes == mc.STUDY_FIELD_MODES == 256
    assert pri.formation.tracking.value == "priority" and lead.formation.tracking.value == "leader"
    assert {s.frontal_id for s in lead.formation.slots.values()} == {1}


def test_the_study_is_the_same_whatever_the_worker_count(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out1, out2 = tmp_path / "w1.json", tmp_path / "w2.json"
    common = ["--runs", "2", "--maneuvers", "cruise", "--duration-s", "40", "--no-progress"]
    common += ["--scenarios", str(SCEN)]
    assert main(["montecarlo", *common, "--workers", "1", "--json", str(out1)]) == 0
    text = capsys.readouterr().out
    assert "cruise   priority            2" in text and "paper %" in text
    assert main(["montecarlo", *common, "--workers", "2", "--json", str(out2)]) == 0
    a, b = json.loads(out1.read_text()), json.loads(out2.read_text())
    assert a["cells"] == b["cells"] and a["paired_tests"] == b["paired_tests"]
    drop = ("wall_time_s",)
    assert [{k: v for k, v in r.items() if k not in drop} for r in a["runs"]] == [
        {k: v for k, v in r.items() if k not in drop} for r in b["runs"]
    ]
    assert [(r["variant"], r["run"]) for r in a["runs"]] == [
        ("priority", 0),
        ("leader", 0),
        ("priority", 1),
        ("leader", 1),
    ]
    assert a["settings"]["runs"] == 2 and a["settings"]["dispersion"]["along_sd_m"] == 150.0
    assert a["settings"]["field_modes"] == 256  # a study's fields (README, "Table 5")
    assert a["aircraft_steps_per_s"] > 0 and a["wall_time_s"] > 0
    cell = a["cells"][0]
    assert cell["runs"] == 2 and 0.0 <= cell["collision_probability_pct"] <= 100.0


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--runs", "0"], "runs must be >= 1"),
        (["--maneuvers", "cruise,loop"], "--maneuvers must be"),
        (["--variants", "leader,leader"], "--variants must be"),
        (["--collision-m", "12"], "collision distance < near-miss distance"),
        (["--heading-spread-deg", "200"], "heading_spread_deg must be within 0..180"),
        (["--workers", "0"], "--workers must be >= 1"),
        (["--field-modes", "8"], "field modes must be an integer >= 32, got '8'"),
    ],
)
def test_bad_options_are_refused_by_name(
    args: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as e:
        main(["montecarlo", *args])
    assert e.value.code == 2
    assert message in capsys.readouterr().err


def test_a_missing_scenario_directory_is_named(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = main(["montecarlo", "--runs", "1", "--maneuvers", "turn", "--scenarios", str(tmp_path)])
    assert rc == 2
    err = capsys.readouterr().err
    assert str(tmp_path / "v5_level_turn.toml") in err


def test_guidance_items_become_a_guidance_table(capsys: pytest.CaptureFixture[str]) -> None:
    import argparse

    from sim_autopilot.swarm.cli import _guidance_overlay

    p = argparse.ArgumentParser()
    table = _guidance_overlay(
        p, ["law=pn", "join.layer_m=10", "join.carrot_ahead=false", "lead_time_s=1.5"]
    )
    assert table == {
        "law": "pn",
        "join": {"layer_m": 10, "carrot_ahead": False},
        "lead_time_s": 1.5,
    }
    sc = load_scenario(SCEN / "v5_straight_east.toml")
    d = mc.draw(sc, 1, 0, mc.Dispersion())
    flown = mc.run_scenario(sc, "leader", d, "light", table).formation.guidance.config()
    assert flown.join.layer_m == 10.0 and flown.join.carrot_ahead is False
    assert flown.lead_time_s == 1.5
    for bad in (["join"], ["a.b.c=1"], ["join=1", "join.layer_m=2"]):
        with pytest.raises(SystemExit):
            _guidance_overlay(p, bad)
    rc = main(["montecarlo", "--scenarios", str(SCEN), "--guidance", "join.layer_x=3"])
    assert rc == 2 and "unknown key 'layer_x'" in capsys.readouterr().err


def test_a_dask_cluster_flies_the_same_runs(tmp_path: Path, dask_scheduler: str) -> None:
    common = ["montecarlo", "--runs", "1", "--maneuvers", "turn", "--duration-s", "30"]
    common += ["--scenarios", str(SCEN), "--no-progress"]
    here, there = tmp_path / "local.json", tmp_path / "dask.json"
    assert main([*common, "--workers", "1", "--json", str(here)]) == 0
    assert main([*common, "--scheduler", dask_scheduler, "--json", str(there)]) == 0
    a, b = json.loads(here.read_text()), json.loads(there.read_text())
    assert a["settings"]["scheduler"] is None
    assert b["settings"]["scheduler"] == dask_scheduler
    assert a["cells"] == b["cells"]
    strip = [{k: v for k, v in r.items() if k != "wall_time_s"} for r in a["runs"]]
    assert strip == [{k: v for k, v in r.items() if k != "wall_time_s"} for r in b["runs"]]


def test_an_unreachable_scheduler_is_named(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import socket

    from sim_autopilot.swarm import studies

    monkeypatch.setattr(studies, "CONNECT_TIMEOUT_S", 1.0)  # 10 s for a real cluster

    with socket.socket() as s:  # a free port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    rc = main(
        [
            "montecarlo",
            "--runs",
            "1",
            "--scenarios",
            str(SCEN),
            "--no-progress",
            "--scheduler",
            f"tcp://127.0.0.1:{port}",
        ]
    )
    assert rc == 1
    assert f"--scheduler tcp://127.0.0.1:{port}" in capsys.readouterr().err
