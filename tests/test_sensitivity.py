"""swarm-sim sensitivity (Tables 1-3): the noise models, the camera metric and the reading on
hand-worked cases, the study's determinism, and the command."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from sim_autopilot.swarm import sensitivity as sen
from sim_autopilot.swarm.cli import main
from sim_autopilot.swarm.engine import EngineOptions, InProcessRun, PeerNoise, perturbed_los
from sim_autopilot.swarm.metrics import Tracks, frontal_in_camera, frontal_out_of_view
from sim_autopilot.swarm.scenario import load_scenario
from swarm_companion.formation import v_formation

SCEN = Path(__file__).resolve().parent.parent / "mission_files" / "scenarios"


# --------------------------------------------------------------------------- noise models


def test_the_measured_line_of_sight_on_hand_values() -> None:
    noise = PeerNoise(distance_sd=0.2, position_sd_m=3.0)
    z = np.array([0.5, 1.0, -2.0, 0.25])
    # range x (1 + 0.2 x 0.5) = 1.1, then 3 m x (1, -2, 0.25)
    assert perturbed_los((30.0, -30.0, 0.0), z, noise) == pytest.approx((36.0, -39.0, 0.75))
    assert perturbed_los((30.0, -30.0, 5.0), z, PeerNoise()) == (30.0, -30.0, 5.0)


@pytest.mark.parametrize("field", ["distance_sd", "position_sd_m"])
def test_peer_noise_refuses_negative_or_infinite_sds(field: str) -> None:
    for bad in (-0.1, math.inf, math.nan):
        with pytest.raises(ValueError, match=field):
            PeerNoise(**{field: bad})


def test_law_coefficients_and_their_noisy_values_by_hand() -> None:
    pid = {
        "law": "pid",
        "law_params": {
            "kp_per_s2": 0.09,
            "ki_per_s3": 0.005,
            "kd_per_s": 0.42,
            "integral_limit_m_s": 200.0,
        },
        "lead_time_s": 2.0,
    }
    assert sen.coefficients(pid) == [
        ("pid", "kp_per_s2", 0.09),
        ("pid", "ki_per_s3", 0.005),
        ("pid", "kd_per_s", 0.42),
        (None, "lead_time_s", 2.0),
    ]  # the integral clamp is a limit, not a coefficient
    z = np.array([1.0, -1.0, 0.5, 2.0, 9.0, 9.0, 9.0, 9.0])
    table = sen.noisy_coefficients(pid, z, 0.1)
    assert table["pid"] == pytest.approx(
        {"kp_per_s2": 0.099, "ki_per_s3": 0.0045, "kd_per_s": 0.441}
    )
    assert table["lead_time_s"] == pytest.approx(2.4)
    # a factor 1 + 0.3 x (-20) = -5 is floored at 0.1: no coefficient changes sign
    pp = {"law": "pp", "law_params": {"gain_per_s": 1.5}, "lead_time_s": 2.0}
    floored = sen.noisy_coefficients(pp, np.array([-20.0, 0.0]), 0.3)
    assert floored["pp"] == pytest.approx({"gain_per_s": 0.15})
    assert floored["lead_time_s"] == pytest.approx(2.0)


def test_the_reading_of_eq_24_on_hand_values() -> None:
    assert sen.relative_increase_pct(1.5, 1.0) == pytest.approx(50.0)
    assert sen.relative_increase_pct(0.9, 1.2) == pytest.approx(-25.0)
    assert sen.relative_increase_pct(2.0, 2.0) == 0.0
    with pytest.raises(ValueError, match="noise-free mean"):
        sen.relative_increase_pct(1.0, 0.0)


def test_run_draws_depend_on_the_seed_and_the_run_only() -> None:
    sc = load_scenario(SCEN / "v2_formed.toml")
    a, b = sen.run_draw(sc, 1, 3), sen.run_draw(sc, 1, 3)
    assert a.turbulence_seed == b.turbulence_seed and a.noise_seed == b.noise_seed
    assert np.array_equal(a.coefficient_z[2], b.coefficient_z[2])
    c = sen.run_draw(sc, 1, 4)
    assert c.turbulence_seed != a.turbulence_seed
    assert not np.array_equal(c.coefficient_z[2], a.coefficient_z[2])
    assert sen.run_draw(sc, 2, 3).noise_seed != a.noise_seed


# --------------------------------------------------------------------------- the camera


def _pair(
    own_ned: list[list[float]], frontal_ned: list[list[float]], euler_deg: list[list[float]]
) -> tuple[Tracks, Any]:
    """Two UAVs: 1 the frontal, 2 the follower with the given attitudes (roll, pitch, yaw)."""
    n = len(own_ned)
    pos = np.array([frontal_ned, own_ned], dtype=float)
    e = np.radians(np.array(euler_deg, dtype=float))
    zeros = np.zeros((2, n))
    tracks = Tracks(
        ids=(1, 2),
        t_s=np.arange(n, dtype=float),
        pos_ned_m=pos,
        vel_ned_mps=np.zeros((2, n, 3)),
        yaw_rad=np.array([zeros[0], e[:, 2]]),
        airspeed_mps=zeros + 20.0,
        mode=zeros.astype(int),
        roll_rad=np.array([zeros[0], e[:, 0]]),
        pitch_rad=np.array([zeros[0], e[:, 1]]),
    )
    return tracks, v_formation(2, 30.0, 30.0, "alpha")


@pytest.mark.parametrize(
    ("frontal", "euler", "fov", "hidden"),
    [
        ((30.0, 30.0, 0.0), (0, 0, 0), (120, 70), False),  # 45 deg right of the nose
        ((30.0, 30.0, 0.0), (0, 0, 0), (80, 70), True),  # 45 > 80/2
        ((30.0, 30.0, 0.0), (0, 0, -20), (120, 70), True),  # yawed 20 left: 65 > 60
        ((30.0, 30.0, 0.0), (0, 0, 20), (60, 70), False),  # yawed 20 right: 25 < 30
        ((30.0, 0.0, -30.0), (0, 0, 0), (120, 70), True),  # 45 deg above: > 35
        ((30.0, 0.0, -30.0), (0, 30, 0), (120, 70), False),  # nose 30 up: 15 deg above
        ((30.0, 30.0, 0.0), (90, 0, 0), (120, 70), True),  # rolled 90 right: 45 deg "up"
        ((30.0, 30.0, 0.0), (90, 0, 0), (120, 100), False),  # ... inside a taller view
        ((-30.0, 0.0, 0.0), (0, 0, 0), (350, 170), True),  # behind
        ((-30.0, 0.0, 0.0), (0, 0, 0), (360, 170), False),
    ],
)
def test_the_frontal_uav_in_and_out_of_a_nose_camera(
    frontal: tuple[float, float, float],
    euler: tuple[float, float, float],
    fov: tuple[float, float],
    hidden: bool,
) -> None:
    tracks, formation = _pair([[0.0, 0.0, 0.0]], [list(frontal)], [list(euler)])
    mask = frontal_out_of_view(tracks, formation, *fov)[2]
    assert mask.tolist() == [hidden]


def test_the_out_of_view_mask_follows_the_samples() -> None:
    own = [[0.0, 0.0, 0.0]] * 4
    frontal = [[30.0, 30.0, 0.0], [30.0, -30.0, 0.0], [-5.0, 30.0, 0.0], [30.0, 10.0, 0.0]]
    euler = [[0, 0, 0]] * 4
    tracks, formation = _pair(own, frontal, euler)
    # 45 right, 45 left, 99.5 right (behind the beam), 18.4 right
    assert frontal_out_of_view(tracks, formation, 120, 70)[2].tolist() == [
        False,
        False,
        True,
        False,
    ]
    assert frontal_out_of_view(tracks, formation, 60, 70)[2].tolist() == [True, True, True, False]
    # the azimuths themselves: atan2(30, 30), atan2(-30, 30), atan2(30, -5), atan2(10, 30)
    az, el = frontal_in_camera(tracks, formation)[2]
    assert np.degrees(az).tolist() == pytest.approx([45.0, -45.0, 99.4623, 18.4349], abs=1e-4)
    assert el.tolist() == [0.0, 0.0, 0.0, 0.0]


def test_the_camera_needs_attitudes_and_a_real_field_of_view() -> None:
    tracks, formation = _pair([[0.0, 0.0, 0.0]], [[30.0, 30.0, 0.0]], [[0, 0, 0]])
    with pytest.raises(ValueError, match="fov_h_deg"):
        frontal_out_of_view(tracks, formation, 0.0, 70)
    with pytest.raises(ValueError, match="fov_v_deg"):
        frontal_out_of_view(tracks, formation, 120, 400)
    bare = Tracks(
        ids=tracks.ids,
        t_s=tracks.t_s,
        pos_ned_m=tracks.pos_ned_m,
        vel_ned_mps=tracks.vel_ned_mps,
        yaw_rad=tracks.yaw_rad,
        airspeed_mps=tracks.airspeed_mps,
        mode=tracks.mode,
    )
    with pytest.raises(ValueError, match="roll_rad"):
        frontal_out_of_view(bare, formation, 120, 70)


# --------------------------------------------------------------------------- the tables


def _result(table: str, pct: float, law: str, k: int, rms: float, oov: float) -> dict[str, Any]:
    return {
        "table": table,
        "noise_pct": pct,
        "law": law,
        "run": k,
        "slot_error_rms_m": rms,
        "out_of_view_pct": oov,
        "frontal_azimuth_sd_deg": oov / 10.0,
    }


def test_the_tables_from_hand_made_runs() -> None:
    s = sen.Settings(runs=2, laws=("pid", "pp"), noise_pct=(10.0,))
    results = [
        _result("none", 0.0, "pid", 0, 1.0, 0.0),
        _result("none", 0.0, "pid", 1, 3.0, 10.0),  # mean 2 m, 5 % hidden
        _result("none", 0.0, "pp", 0, 1.0, 0.0),
        _result("none", 0.0, "pp", 1, 1.0, 0.0),  # mean 1 m
        _result("control_parameter", 10.0, "pid", 0, 2.0, 0.0),
        _result("control_parameter", 10.0, "pid", 1, 3.0, 0.0),  # 2.5 m: +25 %
        _result("control_parameter", 10.0, "pp", 0, 1.0, 0.0),
        _result("control_parameter", 10.0, "pp", 1, 1.2, 0.0),  # 1.1 m: +10 %
        _result("distance", 10.0, "pid", 0, 4.0, 0.0),
        _result("distance", 10.0, "pid", 1, 4.0, 0.0),  # +100 %
        _result("distance", 10.0, "pp", 0, 0.5, 0.0),
        _result("distance", 10.0, "pp", 1, 0.5, 0.0),  # -50 %
        _result("leader_location", 10.0, "pid", 0, 5.0, 30.0),
        _result("leader_location", 10.0, "pid", 1, 5.0, 50.0),  # 40 % hidden
        _result("leader_location", 10.0, "pp", 0, 2.0, 0.0),
        _result("leader_location", 10.0, "pp", 1, 2.0, 20.0),  # 10 % hidden
    ]
    tables = {t["name"]: t for t in sen.summarise(results, s)}
    assert list(tables) == list(sen.TABLES)
    t1 = tables["control_parameter"]["rows"]
    assert [r["noise_pct"] for r in t1] == [0.0, 10.0]
    assert (t1[0]["pid"], t1[0]["pp"]) == (0.0, 0.0)
    assert t1[1]["pid"] == pytest.approx(25.0) and t1[1]["pp"] == pytest.approx(10.0)
    assert t1[1]["slot_error_rms_m"] == pytest.approx({"pid": 2.5, "pp": 1.1})
    assert t1[0]["slot_error_rms_sd_m"]["pid"] == pytest.approx(math.sqrt(2.0))
    assert t1[1]["paper"] == {"pid": 6.33, "ngl": 4.15, "pn": 4.23, "pp": 4.62}
    assert t1[0]["paper"] is None and t1[1]["runs"] == 2
    t2 = tables["distance"]["rows"]
    assert t2[1]["pid"] == pytest.approx(100.0) and t2[1]["pp"] == pytest.approx(-50.0)
    t3 = tables["leader_location"]["rows"]
    assert (t3[0]["pid"], t3[0]["pp"]) == pytest.approx((5.0, 0.0))  # the 0 % row
    assert (t3[1]["pid"], t3[1]["pp"]) == pytest.approx((40.0, 10.0))
    assert t3[1]["frontal_azimuth_sd_deg"] == pytest.approx({"pid": 4.0, "pp": 1.0})
    assert "leader missing" in tables["leader_location"]["metric"]


def test_settings_refuse_what_cannot_be_flown() -> None:
    for bad, match in (
        ({"runs": 0}, "runs"),
        ({"laws": ("pp", "xx")}, "laws"),
        ({"laws": ("pp", "pp")}, "laws"),
        ({"tables": ()}, "tables"),
        ({"noise_pct": (0.0,)}, "noise_pct"),
        ({"noise_pct": (10.0, 10.0)}, "noise_pct"),
        ({"settle_s": 60.0}, "settle_s"),
        ({"turbulence": "gale"}, "turbulence"),
        ({"fov_v_deg": 0.0}, "fov_v_deg"),
    ):
        with pytest.raises(ValueError, match=match):
            sen.Settings(**bad).check()


# --------------------------------------------------------------------------- flights


def test_each_follower_flies_its_own_guidance_overrides() -> None:
    sc = load_scenario(SCEN / "v2_formed.toml")
    rep = InProcessRun(
        sc,
        EngineOptions(duration_s=2.0, guidance_per_uav={2: {"pp": {"gain_per_s": 0.7}}}),
    ).run()
    gains = {v["id"]: v["guidance"]["law_params"]["gain_per_s"] for v in rep["vehicles"]}
    assert gains == {1: 1.5, 2: 0.7}


def test_range_noise_worsens_tracking_and_runs_repeat_whatever_the_workers() -> None:
    s = sen.Settings(
        runs=1,
        laws=("pp",),
        tables=("distance",),
        noise_pct=(30.0,),
        duration_s=40.0,
        settle_s=10.0,
        turbulence="none",
    )
    one = sen.run_study(s, SCEN, workers=1)
    two = sen.run_study(s, SCEN, workers=2)
    strip = [{k: v for k, v in r.items() if k != "wall_time_s"} for r in one]
    assert strip == [{k: v for k, v in r.items() if k != "wall_time_s"} for r in two]
    free, noisy = one
    assert (free["table"], noisy["table"]) == ("none", "distance")
    # calm air, in the slot from the start: about 0.5 m; 30 % range noise (12.7 m SD per
    # sample on 42 m) about 1.8 m in a 60 s run
    assert free["slot_error_rms_m"] < 1.0
    assert noisy["slot_error_rms_m"] > 1.5 * free["slot_error_rms_m"]
    assert free["out_of_view_pct"] == 0.0


def test_the_command_writes_the_tables_beside_the_paper(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "sens.json"
    rc = main(
        [
            "sensitivity",
            "--runs",
            "1",
            "--laws",
            "pp",
            "--tables",
            "leader_location",
            "--noise-pct",
            "30",
            "--duration-s",
            "12",
            "--settle-s",
            "2",
            "--turbulence",
            "none",
            "--workers",
            "1",
            "--no-progress",
            "--scenarios",
            str(SCEN),
            "--json",
            str(out),
        ]
    )
    assert rc == 0
    text = capsys.readouterr().out
    assert "Table 3: noise on the frontal UAV's measured position" in text
    assert "[19.04]" in text
    doc = json.loads(out.read_text())
    assert [t["name"] for t in doc["tables"]] == ["leader_location"]
    rows = doc["tables"][0]["rows"]
    assert [r["noise_pct"] for r in rows] == [0.0, 30.0]
    assert rows[1]["paper"]["pp"] == 19.04 and rows[0]["paper"] is None
    assert set(rows[1]) >= {"pp", "slot_error_rms_m", "out_of_view_pct", "runs"}
    assert len(doc["runs"]) == 2 and doc["settings"]["scenario"] == "v2_formed"
    assert doc["aircraft_steps_per_s"] > 0


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (["--laws", "pp,lqr"], "--laws"),
        (["--tables", "wind"], "--tables"),
        (["--noise-pct", "0"], "noise_pct"),
        (["--noise-pct", "5,x"], "--noise-pct"),
        (["--settle-s", "70"], "settle_s"),
        (["--guidance", "pp.gain=2"], "unknown key"),
    ],
)
def test_bad_arguments_are_named_with_exit_2(
    args: list[str], match: str, capsys: pytest.CaptureFixture[str]
) -> None:
    rc: int | str | None
    try:
        rc = main(["sensitivity", "--runs", "1", "--no-progress", "--scenarios", str(SCEN), *args])
    except SystemExit as e:
        rc = e.code
    assert rc == 2
    assert match in capsys.readouterr().err


def test_a_dask_cluster_flies_the_same_tables(tmp_path: Path, dask_scheduler: str) -> None:
    common = ["sensitivity", "--runs", "1", "--laws", "pp,pn", "--tables", "distance"]
    common += ["--noise-pct", "30", "--duration-s", "10", "--settle-s", "2"]
    common += ["--scenarios", str(SCEN), "--no-progress"]
    here, there = tmp_path / "local.json", tmp_path / "dask.json"
    assert main([*common, "--workers", "1", "--json", str(here)]) == 0
    assert main([*common, "--scheduler", dask_scheduler, "--json", str(there)]) == 0
    a, b = json.loads(here.read_text()), json.loads(there.read_text())
    assert a["tables"] == b["tables"]
    strip = [{k: v for k, v in r.items() if k != "wall_time_s"} for r in a["runs"]]
    assert strip == [{k: v for k, v in r.items() if k != "wall_time_s"} for r in b["runs"]]
    assert len(strip) == 4 and b["settings"]["scheduler"] == dask_scheduler
