"""`swarm-sim batch`: many runs in one array, on the autopilots' kernels and the companions'
array code, against the one-run in-process engine (`swarm-sim run`), whose vehicles and
companion cores are the SITL processes' own objects (tests/test_sitl_maneuvers.py checks the
batch against the real processes)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import pytest

from sim_autopilot.swarm.batch import BatchOptions, BatchRun
from sim_autopilot.swarm.cli import _fmt, main
from sim_autopilot.swarm.engine import EngineOptions, InProcessRun
from sim_autopilot.swarm.scenario import load_scenario

SCENARIOS = Path(__file__).resolve().parent.parent / "mission_files" / "scenarios"


def _figures(r: dict[str, Any]) -> dict[str, Any]:
    return {
        "min_separation_m": r["min_separation_m"],
        "collisions": r["collisions"],
        "near_misses": r["near_misses"],
        "vehicles": [
            (
                v["id"],
                v["convergence_time_s"],
                v["slot_error_rms_m"],
                v["slot_error_max_m"],
                v["setpoints_received"],
                v["guided_from_s"],
            )
            for v in r["vehicles"]
        ],
    }


@pytest.mark.parametrize("gusts", ["field", "streams"])
def test_the_batch_flies_as_the_in_process_engine_in_light_turbulence(gusts: str) -> None:
    """The V's gathering in light turbulence (120 s of `v5_straight_east_light`): each
    follower's convergence time within 0.2 s, slot rms and max within 2 %, the closest approach
    within 0.1 m, the same setpoint counts. (The two differ only in rounding: the companions'
    array code against their float code, and the published states quantised in NED here, in
    latitude and longitude there.)"""
    sc = dataclasses.replace(load_scenario(SCENARIOS / "v5_straight_east_light.toml"), gusts=gusts)
    one = InProcessRun(sc, EngineOptions(duration_s=120.0)).run()
    (mine,) = BatchRun([sc], BatchOptions(duration_s=120.0)).run()
    assert mine["mode"] == "batch"
    assert set(mine) == set(one) | {"transport"}  # the same fields, and the transport model
    assert mine["transport"]["loss"] == 0.0 and mine["transport"]["latency_cycles"] == 1
    assert mine["min_separation_m"] == pytest.approx(one["min_separation_m"], abs=0.1)
    assert mine["collisions"] == one["collisions"] == 0
    converged = 0
    for a, b in zip(one["vehicles"], mine["vehicles"], strict=True):
        assert a["id"] == b["id"] and a["role"] == b["role"]
        assert a["setpoints_received"] == b["setpoints_received"]
        assert a["guided_from_s"] == b["guided_from_s"]
        if a["convergence_time_s"] is None:
            assert b["convergence_time_s"] is None
            continue
        converged += 1
        assert b["convergence_time_s"] == pytest.approx(a["convergence_time_s"], abs=0.2)
        assert b["slot_error_rms_m"] == pytest.approx(a["slot_error_rms_m"], rel=0.02)
        assert b["slot_error_max_m"] == pytest.approx(a["slot_error_max_m"], rel=0.02)
    assert converged >= 1  # the comparison saw at least one follower in its slot


def test_the_compiled_followers_fly_as_the_companions_array_code() -> None:
    """The same batch with the followers' cycle compiled (`follow_kernel`, the default for
    pure pursuit) and on the companion's numpy array code (`FollowerBatch`): the figures
    agree to rounding (slot rms within 1e-4 m over 150 s of gathering in light turbulence)."""
    sc = load_scenario(SCENARIOS / "v5_straight_east_light.toml")
    fast = BatchRun([sc], BatchOptions(duration_s=150.0))
    slow = BatchRun([sc], BatchOptions(duration_s=150.0, compiled=False))
    assert fast.compiled and not slow.compiled
    (a,), (b,) = fast.run(), slow.run()
    assert a["min_separation_m"] == pytest.approx(b["min_separation_m"], abs=1e-3)
    held = 0
    for va, vb in zip(a["vehicles"], b["vehicles"], strict=True):
        assert va["convergence_time_s"] == vb["convergence_time_s"]
        assert va["setpoints_received"] == vb["setpoints_received"]
        if va["slot_error_rms_m"] is not None:
            held += 1
            assert va["slot_error_rms_m"] == pytest.approx(vb["slot_error_rms_m"], abs=1e-4)
    assert held >= 1


def test_a_run_gives_the_same_report_whatever_the_batch() -> None:
    """Run 2 of a batch of three and the same run alone: the same figures, to the bit."""
    sc = load_scenario(SCENARIOS / "v2_formed.toml")
    runs = [dataclasses.replace(sc, turbulence="light", seed=7 + k) for k in range(3)]
    opts = BatchOptions(duration_s=30.0)
    three = BatchRun(runs, opts).run()
    (alone,) = BatchRun(runs[2:], opts).run()
    assert _figures(three[2]) == _figures(alone)
    assert three[2]["seed"] == alone["seed"] == 9
    assert _figures(three[0]) != _figures(three[1])  # different air, different flights


def test_a_batch_refuses_runs_it_cannot_fly_together() -> None:
    v2 = load_scenario(SCENARIOS / "v2_formed.toml")
    v5 = load_scenario(SCENARIOS / "v5_straight_east.toml")
    with pytest.raises(ValueError, match="UAV ids"):
        BatchRun([v2, v5])
    with pytest.raises(ValueError, match="durations differ"):
        BatchRun([v2, dataclasses.replace(v2, duration_s=30.0)])
    with pytest.raises(ValueError, match="no scenarios"):
        BatchRun([])
    with pytest.raises(ValueError, match="rate_hz"):
        BatchRun([v2], BatchOptions(rate_hz=0.5))


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--runs", "0"], "--runs must be within 1..100000, got 0"),
        (["--duration-s", "-1"], "--duration-s must be positive"),
        (["--latency-cycles", "99"], "--latency-cycles must be within 0..50"),
        (["--seed", "x"], "--seed"),
    ],
)
def test_swarm_sim_batch_refuses_bad_arguments_naming_them(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as e:
        main(["batch", str(SCENARIOS / "v2_formed.toml"), *argv])
    assert e.value.code == 2
    assert message in capsys.readouterr().err


def test_swarm_sim_batch_names_a_missing_scenario(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["batch", str(tmp_path / "nope.toml")]) == 2
    assert "nope.toml" in capsys.readouterr().err


def test_swarm_sim_batch_prints_each_run_and_writes_the_reports(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "batch.json"
    argv = ["batch", str(SCENARIOS / "v2_formed.toml"), "--runs", "3", "--seed", "40"]
    argv += ["--turbulence", "light", "--duration-s", "20", "--report", str(out), "--no-progress"]
    assert main(argv) == 0
    text = capsys.readouterr().out
    rows = [line.split() for line in text.splitlines() if line.strip()[:1].isdigit()]
    assert [r[:2] for r in rows[:3]] == [["0", "40"], ["1", "41"], ["2", "42"]]
    assert "3 runs x 2 UAVs x 20 s" in text
    doc = json.loads(out.read_text())
    assert (doc["runs"], doc["seeds"], doc["duration_s"]) == (3, [40, 41, 42], 20.0)
    assert [r["seed"] for r in doc["reports"]] == [40, 41, 42]
    assert all(r["mode"] == "batch" and r["sim_time_s"] == 20.0 for r in doc["reports"])
    assert doc["aircraft_steps_per_s"] > 0
    # the farthest from its slot once reached, as the report has it (it starts formed)
    assert "since m" in text
    for row, rep in zip(rows[:3], doc["reports"], strict=True):
        since = rep["formation"]["slot_error_max_since_reached_m"]
        assert since is not None and row[5] == _fmt(since)
        # how long the V held and how often it broke: a run converged at 0 s held all 20 s
        # without a break (seeds 40 and 41); seed 42's follower is 5.7 m off near the end
        f = rep["formation"]
        assert (row[6], row[7]) == (_fmt(f["held_s"]), str(f["breaks"]))
        if f["convergence_time_s"] == 0.0:
            assert (f["first_held_s"], f["held_s"], f["breaks"]) == (0.0, 20.0, 0)
    assert [r["formation"]["breaks"] for r in doc["reports"]] == [0, 0, 1]


def test_swarm_sim_batch_plots_every_run_from_its_kept_tracks(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["batch", str(SCENARIOS / "v2_formed.toml"), "--runs", "2", "--duration-s", "10"]
    assert main([*argv, "--plot", str(tmp_path), "--no-progress"]) == 0
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == [
        f"v2_formed_run{k}_{kind}.png" for k in (0, 1) for kind in ("errors", "tracks")
    ]
    assert all((tmp_path / n).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for n in names)
    assert "plots:" in capsys.readouterr().out


def test_the_kept_tracks_are_every_tenth_cycle_of_the_flight() -> None:
    """At the default 5 Hz a 10 s run keeps 51 samples, 0.2 s apart; at 50 Hz all 501, and
    the 5 Hz ones are every tenth of them (the same flight)."""
    sc = load_scenario(SCENARIOS / "v2_formed.toml")
    five = BatchRun([sc], BatchOptions(duration_s=10.0))
    five.run()
    every = BatchRun([sc], BatchOptions(duration_s=10.0, track_hz=50.0))
    every.run()
    (a,), (b,) = five.tracks, every.tracks
    assert len(a.t_s) == 51 and a.t_s[1] == pytest.approx(0.2)
    assert len(b.t_s) == 501
    assert (a.pos_ned_m == b.pos_ned_m[:, ::10]).all()
    none = BatchRun([sc], BatchOptions(duration_s=10.0, track_hz=0.0))
    none.run()
    assert none.tracks == []
    with pytest.raises(ValueError, match="track_hz must be 0 or divide rate_hz"):
        BatchRun([sc], BatchOptions(track_hz=7.0))
    with pytest.raises(ValueError, match="under one companion cycle"):
        BatchRun([sc], BatchOptions(duration_s=0.01)).run()


def test_merge_and_age_carry_the_last_states_along_their_velocity() -> None:
    """Hand-worked: of two followers only the first hears its frontal this cycle; the second
    keeps the state it had, carried 0.1 s along its velocity (20 m/s north: 2 m)."""
    import numpy as np

    from sim_autopilot.swarm.batch import _aged, _merge

    def rows(n0: float, v: float) -> np.ndarray:
        s = np.zeros((2, 17))  # pos, vel, q, omega, airspeed, euler
        s[:, 0] = [n0, n0 + 50.0]
        s[:, 2] = -1000.0
        s[:, 3] = v
        s[:, 6] = 1.0
        s[:, 13] = v
        return s

    old, new = rows(0.0, 20.0), rows(7.0, 21.0)
    m = _merge(np.array([True, False]), new, old)
    assert m[:, 0].tolist() == [7.0, 50.0] and m[:, 13].tolist() == [21.0, 20.0]
    aged = _aged(m, np.array([0.0, 0.1]))
    assert aged[:, 0].tolist() == [7.0, 52.0]
    assert aged[:, 1:3].tolist() == [[0.0, -1000.0], [0.0, -1000.0]]
    assert m[:, 0].tolist() == [7.0, 50.0]  # the kept state itself is not moved


def _expected_setpoints(seed: int, loss: float, cycles: int) -> tuple[int, int, bool]:
    """Worked out from the loss draws alone (`batch.LOSS_STREAM`, two per cycle, the first
    for the frontal state): (frontal states heard, setpoints sent, GUIDED timeout fired) for
    a pair, the states delivered from cycle 1 on (one cycle of latency), a setpoint sent at a
    cycle whose frontal state is at most 0.5 s old, and the autopilot leaving GUIDED when
    1 s passes without one."""
    import numpy as np

    from sim_autopilot.swarm.batch import LOSS_STREAM

    g = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(LOSS_STREAM,)))
    heard = sent = 0
    rx = last = None
    timed_out = False
    for c in range(1, cycles):
        t = c * (1.0 / 50.0)
        got = g.random((1, 2))[0, 0] >= loss
        heard += bool(got)
        if got:
            rx = t
            last = t if last is None else last
        if rx is None or last is None or timed_out:
            continue
        if t - rx <= 0.5:
            sent += 1
            last = t
        elif t - last > 1.0:
            timed_out = True  # in LOITER from now on: states still heard, no setpoint
    return heard, sent, timed_out


@pytest.mark.parametrize("loss", [0.3, 0.97])
def test_lost_states_cost_the_setpoints_worked_out_from_the_draws(loss: float) -> None:
    """A pair for 40 s with each state lost with probability ``loss``: the frontal states
    heard, the setpoints sent, and whether the autopilot's GUIDED timeout fired are the
    counts worked out from the draws by hand (`_expected_setpoints`). At 30 % loss every
    cycle from the first state heard on sends (no 25-cycle silence) and the follower holds its
    slot; at 97 % the
    silences pass the 0.5 s state timeout (no setpoint) and then the 1 s GUIDED timeout."""
    sc = dataclasses.replace(load_scenario(SCENARIOS / "v2_formed.toml"), seed=3)
    (r,) = BatchRun([sc], BatchOptions(duration_s=40.0, loss=loss)).run()
    heard, sent, timed_out = _expected_setpoints(3, loss, 40 * 50 + 1)
    follower = r["vehicles"][1]
    assert r["transport"]["frontal_states_received"] == {"2": heard}
    assert r["transport"]["states_delivered"] == 40 * 50
    assert follower["setpoints_received"] == sent
    assert (follower["failsafes"] > 0) == timed_out
    if loss == 0.3:
        assert sent > 40 * 50 - 10 and not timed_out  # every cycle from its first state on
        assert 0.62 * 2000 < heard < 0.78 * 2000
        assert follower["slot_error_rms_m"] < 1.5
    else:
        assert sent < heard * 30 and timed_out  # silences stopped the setpoints


def test_a_follower_that_hears_nothing_never_leaves_cruise() -> None:
    sc = load_scenario(SCENARIOS / "v2_formed.toml")
    (r,) = BatchRun([sc], BatchOptions(duration_s=10.0, loss=1.0)).run()
    f = r["vehicles"][1]
    assert f["guided_from_s"] is None and f["setpoints_received"] is None  # never in GUIDED
    assert r["transport"]["frontal_states_received"] == {"2": 0}


# the three other laws, each with its own noise: what `swarm-sim sensitivity` puts in a batch
_STUDY_RUNS = [
    ({2: {"law": "pid", "pid": {"kp_per_s2": 0.12, "kd_per_s": 0.35}}}, None),
    ({2: {"law": "pn", "pn": {"nav_gain": 3.4}}}, {"distance_sd": 0.1, "seed": 5}),
    ({2: {"law": "ngl", "ngl": {"l1_min_m": 25.0}}}, {"position_sd_m": 6.0, "seed": 6}),
]


def test_runs_of_other_laws_and_noise_fly_as_the_in_process_engine() -> None:
    """Three runs of a pair in one batch, each with another law and coefficients for its
    follower and its own measurement noise, against the same three flown one by one in the
    in-process engine (the companion cores), with the same noise draws (a pair's are the
    engine's: four variates per delivered state). The two differ in rounding only (the
    follower's own fix to 1 cm in NED here, to 1e-7 degree there), which a noisy loop carries
    further: the quiet run's follower stays within 5 cm of the engine's for the 30 s, the
    noisy ones within 0.5 m for the first 10 s; the rms distance to the slot agrees within
    2 % (quiet) and 10 % (noisy; over 8 noisy pairs the ratio spread ±8 % about a mean of
    +0.4 %, no bias); the same setpoint counts, the closest approach within 0.2 m, and the
    guidance each UAV flew in its report."""
    import numpy as np

    from sim_autopilot.swarm.engine import PeerNoise
    from sim_autopilot.swarm.metrics import slot_errors

    def rms(tracks: Any, sc: Any) -> float:
        (e,) = slot_errors(tracks, sc.formation, sc.formation.guidance.slot_frame).values()
        return float(np.sqrt(np.mean(e * e)))

    base = load_scenario(SCENARIOS / "v2_formed.toml")
    scs = [dataclasses.replace(base, turbulence="light", seed=20 + k) for k in range(3)]
    guidance = [g for g, _ in _STUDY_RUNS]
    noise = [PeerNoise(**n) if n else None for _, n in _STUDY_RUNS]
    batch = BatchRun(
        scs,
        BatchOptions(duration_s=30.0, track_hz=50.0),
        guidance_per_uav=guidance,
        peer_noise=noise,
    )
    assert batch.compiled
    mine = batch.run()
    assert len(batch.tracks) == 3
    errors = []
    for sc, g, nz, b, tracks in zip(scs, guidance, noise, mine, batch.tracks, strict=True):
        one = InProcessRun(sc, EngineOptions(duration_s=30.0, guidance_per_uav=g, peer_noise=nz))
        a = one.run()
        assert one.tracks is not None
        fa, fb = a["vehicles"][1], b["vehicles"][1]
        assert fb["guidance"] == fa["guidance"] and fb["guidance"]["law"] == g[2]["law"]
        assert fb["setpoints_received"] == fa["setpoints_received"] == 1500
        assert b["min_separation_m"] == pytest.approx(a["min_separation_m"], abs=0.2)
        here, there = rms(tracks, sc), rms(one.tracks, sc)
        assert here == pytest.approx(there, rel=0.02 if nz is None else 0.10)
        apart = np.linalg.norm(tracks.pos_ned_m[1] - one.tracks.pos_ned_m[1], axis=1)
        if nz is None:
            assert apart.max() < 0.05
        else:
            assert apart[: 10 * 50 + 1].max() < 0.5
        errors.append(here)
        noted = b["transport"]["peer_noise"]
        assert noted is None if nz is None else noted["seed"] == nz.seed
    # 10 % range noise (PN) and 6 m per axis on a 42 m line of sight (NGL) against none (PID)
    assert errors[1] > 2.0 * errors[0] and errors[2] > 2.0 * errors[0], errors


def test_the_measured_state_is_the_line_of_sight_worked_by_hand() -> None:
    """`BatchRun._measured` (`engine.perturbed_los`): own fix (0, 0, -100), frontal at
    (30, 40, -100) (a 50 m line of sight), z = (1, 0.5, 0, -2), range SD 10 %, position SD
    2 m: the range grows by 10 % to (33, 44, 0), then (+1, 0, -4) m: (34, 44, -104). The
    velocity and attitude rows are untouched."""
    import numpy as np

    from sim_autopilot.swarm.engine import PeerNoise

    sc = load_scenario(SCENARIOS / "v2_formed.toml")
    run = BatchRun([sc], BatchOptions(duration_s=1.0), peer_noise=[PeerNoise(0.1, 2.0, seed=1)])
    s = np.zeros((1, 17))
    s[0, 0:3] = (30.0, 40.0, -100.0)
    s[0, 3:6] = (20.0, 1.0, 0.0)
    s[0, 6] = 1.0
    got = run._measured(s, np.array([[0.0, 0.0, -100.0]]), np.array([[1.0, 0.5, 0.0, -2.0]]))
    assert got[0, 0:3].tolist() == pytest.approx([34.0, 44.0, -104.0], abs=1e-12)
    assert got[0, 3:].tolist() == s[0, 3:].tolist()


def test_a_batch_refuses_mixed_guidance_without_the_compiled_path() -> None:
    sc = load_scenario(SCENARIOS / "v2_formed.toml")
    two = [sc, dataclasses.replace(sc, seed=2)]
    mixed = [{}, {2: {"law": "pn"}}]
    with pytest.raises(ValueError, match="different guidance need the compiled path"):
        BatchRun(two, BatchOptions(compiled=False), guidance_per_uav=mixed)
    with pytest.raises(ValueError, match="guidance_per_uav has 1 entries for 2 runs"):
        BatchRun(two, guidance_per_uav=[{}])
    with pytest.raises(ValueError, match="unknown key"):
        BatchRun([sc], guidance_per_uav=[{2: {"pp": {"gain": 2.0}}}])
    assert BatchRun(two, guidance_per_uav=mixed).compiled  # the kernel flies both


def test_maneuvers_of_different_autopilot_parameters_share_a_batch() -> None:
    """The helical turn (its own CLIMB_RATE_MPS, 0.5 m/s) and the level turn in one batch,
    each aircraft on its own scenario's gains (a row of the fleet kernel's per vehicle): each
    run's figures are those of the run alone, to the bit."""
    helical = load_scenario(SCENARIOS / "v5_helical.toml")
    level = load_scenario(SCENARIOS / "v5_level_turn.toml")
    assert dict(helical.params).get("CLIMB_RATE_MPS") == 0.5
    assert "CLIMB_RATE_MPS" not in dict(level.params)
    opts = BatchOptions(duration_s=40.0)
    both = BatchRun([helical, level], opts)
    together = both.run()
    for sc, rep in zip((helical, level), together, strict=True):
        (alone,) = BatchRun([sc], opts).run()
        assert _figures(rep) == _figures(alone)
    assert both._gains.shape[0] == 10 and not (both._gains[0] == both._gains[5]).all()


@pytest.mark.parametrize(
    ("command", "extra", "radius_m"),
    [
        ("batch", ["--turbulence", "moderate"], 10.0),
        ("batch", ["--turbulence", "severe"], 10.0),
        ("batch", ["--turbulence", "light"], 5.0),
        ("batch", [], 5.0),  # the scenario's own air: calm
        ("batch", ["--turbulence", "moderate", "--converge-radius-m", "7"], 7.0),
        ("run", ["--turbulence", "moderate"], 10.0),
        ("run", ["--turbulence", "light"], 5.0),
        ("run", ["--converge-radius-m", "7"], 7.0),
    ],
)
def test_the_convergence_radius_follows_the_turbulence_flown_unless_given(
    command: str, extra: list[str], radius_m: float, tmp_path: Path
) -> None:
    """5 m in calm air and light turbulence, 10 m in moderate and severe (the floors of
    formation flight in real air), what --converge-radius-m gives otherwise."""
    out = tmp_path / "r.json"
    argv = [command, str(SCENARIOS / "v2_formed.toml"), "--duration-s", "2", *extra]
    assert main([*argv, "--report", str(out), "--no-progress"]) == 0
    doc = json.loads(out.read_text())
    reports = doc["reports"] if command == "batch" else [doc]
    assert [r["formation"]["converge_radius_m"] for r in reports] == [radius_m] * len(reports)


def test_a_throttle_table_is_flown_by_both_engines_alike() -> None:
    """A follower's ``[guidance.throttle]`` (0.05 throttle per m/s, a sixteenth of the stock
    gain, no integral, no climb's share of thrust) reaches the compiled batch kernel as it
    reaches the companion core: two runs of a pair in light turbulence in one batch, one with
    the stock gains and one with the table, each against the in-process engine flying the
    same; the follower within 5 cm of the engine's for the 30 s. The table changes the flight:
    the two batch runs' followers come more than 3 m apart. A third run filters the measured
    angle of the pitch command (``alpha_filter_tau_s`` 1 s), which both engines fly alike too."""
    import numpy as np

    base = load_scenario(SCENARIOS / "v2_formed.toml")
    scs = [dataclasses.replace(base, turbulence="light", seed=20) for _ in range(3)]
    soft = {2: {"throttle": {"kp_per_mps": 0.05, "ki_per_m": 0.0, "climb_ff_per_rad": 0.0}}}
    filtered = {2: {"throttle": {"alpha_filter_tau_s": 1.0}}}
    guidance: list[dict[int, dict[str, Any]]] = [{}, soft, filtered]
    batch = BatchRun(scs, BatchOptions(duration_s=30.0, track_hz=50.0), guidance_per_uav=guidance)
    assert batch.compiled
    mine = batch.run()
    for sc, g, b, tracks in zip(scs, guidance, mine, batch.tracks, strict=True):
        one = InProcessRun(sc, EngineOptions(duration_s=30.0, guidance_per_uav=g))
        a = one.run()
        assert one.tracks is not None
        kp = b["vehicles"][1]["guidance"]["throttle"]["kp_per_mps"]
        assert kp == a["vehicles"][1]["guidance"]["throttle"]["kp_per_mps"]
        assert kp == (0.05 if g is soft else 0.8)
        apart = np.linalg.norm(tracks.pos_ned_m[1] - one.tracks.pos_ned_m[1], axis=1)
        assert apart.max() < 0.05
    stock, soft_tracks, filtered_tracks = batch.tracks
    gap = np.linalg.norm(stock.pos_ned_m[1] - soft_tracks.pos_ned_m[1], axis=1)
    assert gap.max() > 3.0  # 6.6 m
    gap = np.linalg.norm(stock.pos_ned_m[1] - filtered_tracks.pos_ned_m[1], axis=1)
    assert gap.max() > 0.3  # 0.70 m
